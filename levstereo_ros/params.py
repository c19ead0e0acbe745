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
from typing import Any, Iterable

from levstereo_core.config import ConfigError, field_specs, from_mapping, to_mapping

try:  # rclpy is only needed to declare/read; the pure helpers below work without it (docs, yaml generation)
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType
    from rclpy.exceptions import ParameterUninitializedException
    from rclpy.parameter import Parameter
except ImportError:  # pragma: no cover - levstereo_ros always runs with rclpy
    ParameterDescriptor = ParameterType = Parameter = None  # type: ignore[assignment]
    ParameterUninitializedException = Exception  # type: ignore[assignment,misc]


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


def declare_config(node, prefix: str, config_type: type, overrides: dict[str, Any] | None = None) -> None:
    """Declare one read-only parameter ``<prefix>.<field>`` (``<field>`` for an empty prefix) per field.

    ``overrides`` replaces dataclass defaults where a node needs a different default (rarely; documented by the
    node). Empty arrays and ``None`` defaults are declared by type only, without a value.
    """
    overrides = overrides or {}
    for name, typ, default, description, choices in field_specs(config_type):
        default = overrides.get(name, default)
        ros_type = ros_type_of(typ)
        descriptor = ParameterDescriptor(
            name=_name(prefix, name),
            type=ros_type.value,
            description=describe(description, choices, default),
            additional_constraints=f"one of: {', '.join(map(str, choices))}" if choices else "",
            read_only=True,
        )
        value = _ros_value(default)
        if value is None or (isinstance(value, list) and not value):
            node.declare_parameter(_name(prefix, name), ros_type, descriptor)
        else:
            if ros_type == Parameter.Type.DOUBLE and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if ros_type == Parameter.Type.DOUBLE_ARRAY:
                value = [float(v) for v in value]
            node.declare_parameter(_name(prefix, name), value, descriptor)


def read_config(node, prefix: str, config_type: type, overrides: dict[str, Any] | None = None):
    """The declared parameters ``<prefix>.*`` read back into a ``config_type`` instance (types and choices checked).

    Raises ``levstereo_core.config.ConfigError`` naming the parameter when a value is invalid.
    """
    overrides = overrides or {}
    values: dict[str, Any] = {}
    for name, typ, default, _description, _choices in field_specs(config_type):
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


def declare_and_read(node, prefix: str, config_type: type, overrides: dict[str, Any] | None = None):
    """:func:`declare_config` then :func:`read_config`."""
    declare_config(node, prefix, config_type, overrides)
    return read_config(node, prefix, config_type, overrides)


# --------------------------------------------------------------------------------------------- parameter files
def config_defaults(sections: Iterable[tuple[str, type]], overrides: dict[str, dict] | None = None) -> dict[str, Any]:
    """``{"<prefix>.<field>": default}`` for the given (prefix, config type) sections, in declaration order."""
    overrides = overrides or {}
    out: dict[str, Any] = {}
    for prefix, config_type in sections:
        own = overrides.get(prefix, {})
        for name, _typ, default, _d, _c in field_specs(config_type):
            out[_name(prefix, name)] = _ros_value(own.get(name, default))
    return out


def parameter_file_text(node_name: str, sections: Iterable[tuple[str, type]], *, header: str = "",
                        overrides: dict[str, dict] | None = None) -> str:
    """A ROS 2 parameter file listing every parameter of the sections with its default and description."""
    overrides = overrides or {}
    lines = [f"# {line}".rstrip() for line in header.strip().splitlines()] if header else []
    lines += [f"{node_name}:", "  ros__parameters:"]
    for prefix, config_type in sections:
        lines.append(f"    # --- {_name(prefix, '*') if prefix else 'node settings'}: "
                     f"{config_type.__module__}.{config_type.__name__}")
        own = overrides.get(prefix, {})
        for name, _typ, default, description, choices in field_specs(config_type):
            value = _ros_value(own.get(name, default))
            lines.append(f"    # {describe(description, choices, value)}")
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
