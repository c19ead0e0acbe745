"""The package itself: ament layout after colcon build, package.xml, the core's independence from ROS, the CLI."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NODES = ("fusion_node", "lidar_node", "replay_node", "evaluator_node")


def test_package_xml_is_format_3_with_real_dependencies():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "levstereo_ros"
    assert root.find("export/build_type").text == "ament_python"
    deps = {e.text for e in root if e.tag.endswith("depend")}
    for needed in ("rclpy", "sensor_msgs", "stereo_msgs", "std_msgs", "diagnostic_msgs", "event_camera_msgs",
                   "tf2_msgs", "rosgraph_msgs"):
        assert needed in deps, f"package.xml does not declare {needed}"


def _prefix() -> Path:
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        return Path(get_package_prefix("levstereo_ros"))
    except PackageNotFoundError:
        pytest.skip("levstereo_ros is not colcon-built here (run `make setup` and source scripts/env.sh)")


def test_colcon_install_has_ros2_run_layout():
    prefix = _prefix()
    assert (prefix / "share/ament_index/resource_index/packages/levstereo_ros").is_file()
    assert (prefix / "share/levstereo_ros/package.xml").is_file()
    for node in NODES:
        exe = prefix / "lib/levstereo_ros" / node
        assert exe.is_file() and os.access(exe, os.X_OK), f"{exe} missing: `ros2 run levstereo_ros {node}` would fail"
    shipped = {p.name for p in (prefix / "share/levstereo_ros/config").glob("*.yaml")}
    assert {p.name for p in (REPO / "config").glob("*.yaml")} <= shipped


def test_interface_packages_import():
    event_camera_msgs = pytest.importorskip("event_camera_msgs.msg")
    tf2_msgs = pytest.importorskip("tf2_msgs.msg")
    packet = event_camera_msgs.EventPacket()
    assert [n for n in packet.get_fields_and_field_types()] == [
        "header", "height", "width", "seq", "time_base", "encoding", "is_bigendian", "events"]
    assert "transforms" in tf2_msgs.TFMessage().get_fields_and_field_types()


def test_core_never_imports_rclpy():
    offenders = []
    for path in (REPO / "levstereo_core").rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            if any(n == "rclpy" or n.startswith("rclpy.") for n in names):
                offenders.append(str(path.relative_to(REPO)))
    assert not offenders, f"levstereo_core must stay ROS-free: {offenders}"


def test_pins_live_in_one_place():
    lines = [l.split("#")[0].strip() for l in (REPO / "requirements.txt").read_text().splitlines()]
    reqs = [l for l in lines if l]
    assert "torch==2.13.0" in reqs
    names = [l.split("==")[0].split("<")[0].split("[")[0].lower() for l in reqs]
    assert len(names) == len(set(names)), "a requirement is listed twice"
    setup_text = (REPO / "scripts/setup.sh").read_text()
    assert "requirements.txt" in setup_text and "pip install" in setup_text


def test_levstereo_cli_lists_its_tools():
    out = subprocess.run([sys.executable, "-m", "levstereo_core", "--help"], capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert "bench" in out.stdout
