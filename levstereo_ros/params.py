"""ROS parameters generated from the core's config dataclasses, so every default lives in one place.

Each field of a config dataclass (see ``levstereo_core.config``) becomes one read-only ROS parameter
``<prefix>.<field>`` with the field's description (and allowed values) in its descriptor; after start-up the
values are read back into the dataclass with ``levstereo_core.config.from_mapping``, which checks types and
choices. Parameter files (``config/*.yaml``) therefore use the same names::

    fusion_node:
      ros__parameters:
        fusion.method: bth
        history.capacity_events: 4000000
"""
from __future__ import annotations

import dataclasses
import typing
from typing import Any, Iterable, NamedTuple

from levstereo_core.config import ConfigError, field_specs, from_mapping, to_mapping

try:  # rclpy is only needed to declare/read; the pure helpers below work without it (docs, yaml generation)
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType
    from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
    from rclpy.parameter import Parameter
except ImportError:  # pragma: no cover - levstereo_ros always runs with rclpy
    ParameterDescriptor = ParameterType = Parameter = None  # type: ignore[assignment]
    ParameterUninitializedException = InvalidParameterTypeException = Exception  # type: ignore[assignment,misc]


def _strip_optional(typ: Any) -> tuple[Any, bool]:
    if typing.get_origin(typ) is typing.Union or type(typ).__name__ == "UnionType":
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return typ, False


def ros_type_of(typ: Any) -> "Parameter.Type":
    """The ROS parameter type of a config field type (bool/int/float/str and tuples or lists of them)."""
    typ, _ = _strip_optional(typ)
    origin = typing.get_origin(typ)
    scalar = {bool: "BOOL", int: "INTEGER", float: "DOUBLE", str: "STRING"}
    if origin in (tuple, list):
        args = [a for a in typing.get_args(typ) if a is not Ellipsis]
        inner = args[0] if args else float
        if inner not in scalar:
            raise ConfigError(f"unsupported element type {inner!r} for a ROS array parameter")
        return getattr(Parameter.Type, scalar[inner] + "_ARRAY")
    if typ not in scalar:
        raise ConfigError(f"unsupported config field type {typ!r} for a ROS parameter")
    return getattr(Parameter.Type, scalar[typ])


def _ros_value(value: Any) -> Any:
    """A dataclass default as a ROS parameter value (tuples become lists)."""
    if isinstance(value, tuple):
        return list(value)
    return value


def describe(description: str, choices: tuple | None, default: Any) -> str:
    text = description or ""
    if choices:
        text += f" (one of: {', '.join(map(str, choices))})"
    return text


def _name(prefix: str, field: str) -> str:
    return f"{prefix}.{field}" if prefix else field


READ_ONLY = "fixed at start-up"


class Section(NamedTuple):
    """One block of a node's parameters: ``<prefix>.<field>`` for each field of ``config_type`` but ``exclude``.
    ``live``: True when every field may be set at run time, or the names of those that may; the others say
    ``read_only`` (why not) in their descriptions."""

    prefix: str
    config_type: type
    exclude: tuple = ()
    live: bool | tuple = False
    read_only: str = READ_ONLY
    reasons: tuple = ()  # (field, why it is read-only) where a field has a reason of its own

    def is_live(self, name: str) -> bool:
        return self.live is True or (isinstance(self.live, tuple) and name in self.live)


def declare_section(node, section) -> Any:
    """Declare a section's parameters (live ones writable) and read them back into its config."""
    section = Section(*section)
    names = [spec[0] for spec in field_specs(section.config_type) if spec[0] not in section.exclude]
    reasons = dict(section.reasons)
    groups: dict = {}
    for name in names:  # declared in groups of one read-only reason (None: live)
        groups.setdefault(None if section.is_live(name) else reasons.get(name, section.read_only), []).append(name)
    for why, group in groups.items():
        declare_config(node, section.prefix, section.config_type, read_only=why,
                       exclude=[n for n in names if n not in group]
                       + list(section.exclude))
    return read_config(node, section.prefix, section.config_type, exclude=section.exclude)


def _fields(config_type: type, exclude: Iterable[str] = ()):
    return [spec for spec in field_specs(config_type) if spec[0] not in set(exclude)]


def declare_config(node, prefix: str, config_type: type, overrides: dict[str, Any] | None = None, *,
                   read_only: str | None = READ_ONLY, exclude: Iterable[str] = ()) -> None:
    """Declare one parameter ``<prefix>.<field>`` (``<field>`` for an empty prefix) per field (but ``exclude``).

    ``read_only``: why the parameters cannot change while the node runs (said in their descriptions), or None
    for parameters a user may set at run time. ``overrides`` replaces dataclass defaults where a node needs a
    different default (rarely; documented by the node). Empty arrays and ``None`` defaults are declared by type
    only, without a value.
    """
    overrides = overrides or {}
    for name, typ, default, description, choices in _fields(config_type, exclude):
        default = overrides.get(name, default)
        ros_type = ros_type_of(typ)
        descriptor = ParameterDescriptor(
            name=_name(prefix, name),
            type=ros_type.value,
            description=describe(description, choices, default) + (f" [read-only: {read_only}]" if read_only
                                                                    else " [can be set at run time]"),
            additional_constraints=f"one of: {', '.join(map(str, choices))}" if choices else "",
            read_only=bool(read_only),
        )
        value = _ros_value(default)
        if value is None or (isinstance(value, list) and not value):
            _declare_typed(node, _name(prefix, name), ros_type, ros_type, descriptor)  # by type, no value
        else:
            if ros_type == Parameter.Type.DOUBLE and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if ros_type == Parameter.Type.DOUBLE_ARRAY:
                value = [float(v) for v in value]
            _declare_typed(node, _name(prefix, name), value, ros_type, descriptor)


def _declare_typed(node, name: str, value: Any, ros_type: "Parameter.Type", descriptor) -> None:
    """Declare ``name`` with ``value`` (or a ``Parameter.Type``: by type only). An integer override of a double
    parameter (``-p rate_hz:=20``) is taken as that double; any other override of the wrong type is a ConfigError
    naming the parameter and both types."""
    try:
        node.declare_parameter(name, value, descriptor)
        return
    except InvalidParameterTypeException:
        # rclpy keeps the command line / yaml overrides only in this attribute; it has no public getter
        override = getattr(node, "_parameter_overrides", {}).get(name)
        if override is None:
            raise
    given = override.type_
    if ros_type == Parameter.Type.DOUBLE and given == Parameter.Type.INTEGER:
        coerced: Any = float(override.value)
    elif ros_type == Parameter.Type.DOUBLE_ARRAY and given == Parameter.Type.INTEGER_ARRAY:
        coerced = [float(v) for v in override.value]
    else:
        raise ConfigError(f"parameter {name}: expected {ros_type.name.lower()}, got {given.name.lower()} "
                          f"{override.value!r}") from None
    node.declare_parameter(name, coerced, descriptor, ignore_override=True)


def read_config(node, prefix: str, config_type: type, overrides: dict[str, Any] | None = None, *,
                exclude: Iterable[str] = ()):
    """The declared parameters ``<prefix>.*`` read back into a ``config_type`` instance (types and choices checked;
    ``exclude``: fields not declared, left at their defaults).

    Raises ``levstereo_core.config.ConfigError`` naming the parameter when a value is invalid.
    """
    overrides = overrides or {}
    values: dict[str, Any] = {}
    for name, typ, default, _description, _choices in _fields(config_type, exclude):
        try:
            value = node.get_parameter(_name(prefix, name)).value
        except ParameterUninitializedException:
            value = overrides.get(name, default)
        if value is None:
            value = overrides.get(name, default)
        if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
            value = list(value)
        values[name] = value
    try:
        return from_mapping(config_type, values)
    except (ConfigError, TypeError, ValueError) as exc:
        raise ConfigError(f"parameter {_name(prefix, '*')}: {exc}") from exc


def declare_and_read(node, prefix: str, config_type: type, overrides: dict[str, Any] | None = None, *,
                     read_only: str | None = READ_ONLY, exclude: Iterable[str] = ()):
    """:func:`declare_config` then :func:`read_config`."""
    declare_config(node, prefix, config_type, overrides, read_only=read_only, exclude=exclude)
    return read_config(node, prefix, config_type, overrides, exclude=exclude)


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, (list, tuple)) or type(value).__name__ == "array" else value


class LiveParameters:
    """Parameters a user may set while the node runs (``ros2 param set``), section by section.

    ``sections`` maps a prefix to its current config; a set (one parameter or several at once) is checked and
    applied as a whole: each touched section is rebuilt from its current config and the new values (types and
    choices checked), then ``apply(new_sections)`` — all sections, changed or not — must succeed (it raises
    ``ConfigError`` with the reason to refuse the set; it may add sections it declared). Nothing changes when a set
    is refused. Register it
    after every parameter is declared (rclpy calls the callback for declarations too).
    """

    def __init__(self, node, sections: dict[str, Any], apply, exclude: dict[str, Iterable[str]] | None = None):
        self.sections = dict(sections)
        self._apply = apply
        self._exclude = {k: set(v) for k, v in (exclude or {}).items()}
        node.add_on_set_parameters_callback(self._on_set)

    def exclude_fields(self, prefix: str, names: Iterable[str]) -> None:
        """Fields of a section added later (``apply`` declared it) that are not settings."""
        self._exclude[prefix] = set(names)

    def _split(self, name: str) -> tuple[str, str] | None:
        for prefix in self.sections:
            if prefix and name.startswith(prefix + "."):
                return prefix, name[len(prefix) + 1:]
            if not prefix and "." not in name:
                return prefix, name
        return None

    def _on_set(self, parameters):
        from rcl_interfaces.msg import SetParametersResult

        changes: dict[str, dict[str, Any]] = {}
        for parameter in parameters:
            where = self._split(parameter.name)
            fields = {spec[0] for spec in field_specs(type(self.sections[where[0]]))} if where else set()
            if where is None or where[1] not in fields:
                continue  # not a config field (use_sim_time …): rclpy's own rules apply
            if where[1] in self._exclude.get(where[0], ()):
                return SetParametersResult(successful=False, reason=f"{parameter.name} is derived, not a setting")
            changes.setdefault(where[0], {})[where[1]] = _plain(parameter.value)
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = dict(self.sections)
            for prefix, values in changes.items():
                current = to_mapping(self.sections[prefix])
                current.update(values)
                try:
                    new[prefix] = from_mapping(type(self.sections[prefix]), current)
                except (ConfigError, TypeError, ValueError) as exc:
                    raise ConfigError(f"{_name(prefix, '*')}: {exc}") from exc
            self._apply(new)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.sections = new
        return SetParametersResult(successful=True)


# --------------------------------------------------------------------------------------------- parameter files
def config_defaults(sections: Iterable[tuple[str, type]], overrides: dict[str, dict] | None = None) -> dict[str, Any]:
    """``{"<prefix>.<field>": default}`` for the given (prefix, config type) sections, in declaration order."""
    overrides = overrides or {}
    out: dict[str, Any] = {}
    for prefix, config_type, exclude, *_ in map(lambda s: Section(*s), sections):
        own = overrides.get(prefix, {})
        for name, _typ, default, _d, _c in _fields(config_type, exclude):
            out[_name(prefix, name)] = _ros_value(own.get(name, default))
    return out


def parameter_file_text(node_name: str, sections: Iterable[tuple[str, type]], *, header: str = "",
                        overrides: dict[str, dict] | None = None) -> str:
    """A ROS 2 parameter file listing every parameter of the sections with its default and description."""
    overrides = overrides or {}
    lines = [f"# {line}".rstrip() for line in header.strip().splitlines()] if header else []
    lines += [f"{node_name}:", "  ros__parameters:"]
    for section in map(lambda s: Section(*s), sections):
        prefix, config_type = section.prefix, section.config_type
        lines.append(f"    # --- {_name(prefix, '*') if prefix else 'node settings'}: "
                     f"{config_type.__module__}.{config_type.__name__}")
        if section.exclude:
            lines.append(f"    # (derived, not parameters: {', '.join(_name(prefix, n) for n in section.exclude)})")
        own = overrides.get(prefix, {})
        for name, _typ, default, description, choices in _fields(config_type, section.exclude):
            value = _ros_value(own.get(name, default))
            live = " [can be set at run time]" if section.is_live(name) else ""
            lines.append(f"    # {describe(description, choices, value)}{live}")
            if value is None:
                lines.append(f"    # {_name(prefix, name)}: (unset)")
                continue
            lines.append(f"    {_name(prefix, name)}: {yaml_scalar(value)}")
    return "\n".join(lines) + "\n"


def yaml_scalar(value: Any) -> str:
    """A parameter value as YAML that both PyYAML and ROS's parameter-file parser read back with its type."""
    import json

    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(yaml_scalar(v) for v in value) + "]"
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            return {"nan": ".nan", "inf": ".inf", "-inf": "-.inf"}[repr(value)]
        text = repr(value)
        if "e" in text and "." not in text.split("e")[0]:  # YAML 1.1 floats need a dot: 1e-05 -> 1.0e-05
            mantissa, exponent = text.split("e")
            text = f"{mantissa}.0e{exponent if exponent[0] in '+-' else '+' + exponent}"
        elif "." not in text and "e" not in text and text not in ("inf", "-inf", "nan"):
            text += ".0"
        return text
    return json.dumps(value)


def as_dict(config) -> dict[str, Any]:
    """A config dataclass as a plain dict (for logging a node's effective configuration)."""
    if dataclasses.is_dataclass(config):
        return to_mapping(config)
    return dict(config)
