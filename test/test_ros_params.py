"""ROS parameters generated from the core's config dataclasses, and the generated config/*.yaml files."""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from levstereo_core.config import ConfigError, field_specs, param, to_mapping
from ros_harness import private_domain

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Example:
    count: int = param(3, "an integer")
    ratio: float = param(0.5, "a float")
    name: str = param("bth", "a choice", choices=("bth", "none"))
    flag: bool = param(True, "a bool")
    sizes: tuple[int, ...] = param((1, 2), "integers")
    matrix: tuple[float, ...] = param((), "an empty float list")


@pytest.fixture(scope="module")
def context():
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=private_domain(__name__))
    yield ctx
    rclpy.try_shutdown(context=ctx)


@contextmanager
def _node(context, overrides: dict):
    """A node with these parameter overrides, destroyed when the block ends."""
    import rclpy
    from rclpy.parameter import Parameter

    params = [Parameter(k, value=v) for k, v in overrides.items()]
    node = rclpy.create_node("params_test", context=context, parameter_overrides=params)
    try:
        yield node
    finally:
        node.destroy_node()


def test_defaults_descriptions_and_read_back(context):
    from levstereo_ros.params import declare_and_read

    with _node(context, {}) as node:
        cfg = declare_and_read(node, "ex", Example)
        assert cfg == Example()
        desc = node.describe_parameter("ex.name")
        assert "a choice" in desc.description and "bth, none" in desc.description and desc.read_only
        assert node.describe_parameter("ex.matrix").type == 8  # PARAMETER_DOUBLE_ARRAY, declared without value


def test_overrides_are_typed_and_checked(context):
    from levstereo_ros.params import declare_and_read

    with _node(context, {"ex.count": 7, "ex.ratio": 2.5, "ex.name": "none", "ex.flag": False,
                         "ex.sizes": [4, 5, 6], "ex.matrix": [1.0, 0.0]}) as node:
        cfg = declare_and_read(node, "ex", Example)
        assert cfg == Example(count=7, ratio=2.5, name="none", flag=False, sizes=(4, 5, 6), matrix=(1.0, 0.0))
    with _node(context, {"ex.name": "vsh"}) as node:
        with pytest.raises(ConfigError, match=r"ex\.\*.*'vsh' is not one of"):
            declare_and_read(node, "ex", Example)


def test_integer_overrides_of_double_parameters_are_taken_and_other_type_mismatches_named(context):
    from levstereo_ros.params import declare_and_read

    with _node(context, {"ex.ratio": 2, "ex.matrix": [1, 0]}) as node:  # what `-p ex.ratio:=2` gives
        cfg = declare_and_read(node, "ex", Example)
        assert cfg == Example(ratio=2.0, matrix=(1.0, 0.0))
        assert node.get_parameter("ex.ratio").type_.name == "DOUBLE"
    with _node(context, {"ex.count": "seven"}) as node:
        with pytest.raises(ConfigError, match=r"parameter ex\.count: expected integer, got string 'seven'"):
            declare_and_read(node, "ex", Example)


@pytest.mark.parametrize("node_name", ["fusion_node", "lidar_node", "replay_node", "evaluator_node"])
def test_config_files_are_generated_from_the_dataclasses(node_name):
    from levstereo_ros.parameter_files import NODES, default_file_text
    from levstereo_ros.params import Section

    path = REPO / "config" / f"{node_name}.yaml"
    values = yaml.safe_load(path.read_text())[node_name]["ros__parameters"]
    # values, not comments: a changed default must not stay pinned by a stale file (descriptions may drift)
    assert values == yaml.safe_load(default_file_text(node_name))[node_name]["ros__parameters"], \
        f"{path} is stale: run `python -m levstereo_ros.parameter_files`"
    expected = {}
    for prefix, config_type, exclude, *_ in (Section(*s) for s in NODES[node_name]()):
        for name, _t, default, _d, _c in field_specs(config_type):
            if name in exclude:  # derived by the fusion plan: not a parameter
                continue
            key = f"{prefix}.{name}" if prefix else name
            if default is not None:
                expected[key] = list(default) if isinstance(default, tuple) else default
    assert values == expected


def test_scenario_files_only_use_declared_parameters():
    from levstereo_ros.parameter_files import NODES

    declared = {}
    for node_name, sections in NODES.items():
        declared[node_name] = {(f"{p}.{n}" if p else n) for p, t, *_ in sections() for n, *_ in field_specs(t)}
    declared["fusion_node"] |= {f"secff.{n}" for n, *_ in field_specs(
        __import__("levstereo_core.backbones", fromlist=["x"]).backbone_config_type("secff"))}
    for path in sorted((REPO / "config").glob("demo_*.yaml")):
        data = yaml.safe_load(path.read_text())
        for node_name, body in data.items():
            assert node_name in declared, f"{path.name}: unknown node {node_name}"
            unknown = set(body["ros__parameters"]) - declared[node_name] - {"use_sim_time"}
            assert not unknown, f"{path.name}: {node_name} has no parameter(s) {sorted(unknown)}"


def test_fusion_node_parameters_map_onto_the_core_configs(context):
    """The node's sections cover FusionConfig, HistoryConfig, BTHConfig, VSHConfig and the backbone's config."""
    from levstereo_core.fusion import BTHConfig, VSHConfig
    from levstereo_core.events.history import HistoryConfig
    from levstereo_core.pipeline import FusionConfig
    from levstereo_ros.parameter_files import fusion_sections
    from levstereo_ros.params import declare_and_read

    sections = dict((t, p) for p, t, *_ in fusion_sections())
    for config_type in (FusionConfig, HistoryConfig, BTHConfig, VSHConfig):
        assert config_type in sections
    with _node(context, {"fusion.method": "vsh", "fusion.num_events": 1234, "history.capacity": 99,
                         "bth.num_slots": 6, "vsh.alpha": 0.25}) as node:
        configs = {t: declare_and_read(node, p, t) for t, p in sections.items()}
        assert configs[FusionConfig] == FusionConfig(method="vsh", num_events=1234)
        assert configs[HistoryConfig].capacity == 99
        assert configs[BTHConfig].num_slots == 6 and configs[VSHConfig].alpha == 0.25
        assert to_mapping(configs[VSHConfig])["patch_size"] == VSHConfig().patch_size
