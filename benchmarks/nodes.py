"""Node benchmarks: request → publish latency of fusion_node at 640×480 and a real-time replay of two 5 Mev/s
streams (lag, lost packets, peak RSS).

The ROS side lives in :mod:`benchmarks.nodes_ros` and runs in a subprocess (rclpy and DDS stay out of the ``levstereo bench`` process),
so this needs the workspace environment (``. scripts/env.sh``; ``make bench`` sources it).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

from pathlib import Path

import yaml

from benchmarks.timing import BenchResult

SHM_PROFILE = Path(__file__).resolve().parents[1] / "config" / "fastdds_shm.xml"


def parse_params(pairs: list[str]) -> dict:
    """``-p NAME=VALUE`` options of the node benchmarks → {NAME: VALUE}, each value read as YAML (as ``ros2 param``
    reads it)."""
    return {name: yaml.safe_load(value) for name, value in (pair.split("=", 1) for pair in pairs)}


def summary_count(summary: str, name: str) -> int:
    """A count from fusion_node's shutdown summary ("served 151 requests, ..., packets lost 0, scans 200; ..."), or
    -1 when the summary does not have it."""
    found = re.search(rf"\b{name} (\d+)", summary)
    return int(found.group(1)) if found else -1


def run_json_subprocess(cmd: list[str], what: str, timeout_s: float) -> dict:
    """Run a ROS-side benchmark command (loopback DDS, the 64 MiB shared-memory profile) and return the last JSON
    line it prints; a failure raises with the tail of its output."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    if SHM_PROFILE.exists():  # the throughput benchmarks measure 64 MiB shared memory, whatever env.sh exports
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(SHM_PROFILE)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{what} failed (status {proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return json.loads(lines[-1])


def _run(scenario: str, quick: bool, timeout_s: float, params: dict | None = None) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.nodes_ros", scenario] + (["--quick"] if quick else [])
    for name, value in (params or {}).items():
        cmd += ["-p", f"{name}={value}"]
    return run_json_subprocess(cmd, f"node benchmark {scenario!r}", timeout_s)


LITE_REALTIME = {"backbone": "lite", "rate_hz": 20.0}
"""The real-time target of the lite backbone: BTH with lite at a 20 Hz request rate (issue 12 §1)."""
LITE_REALTIME_COMPILED = {**LITE_REALTIME, "lite.compile": True}


def run(quick: bool) -> list[BenchResult]:
    results: list[BenchResult] = []
    try:
        lat = _run("latency", quick, 900)
    except (RuntimeError, subprocess.TimeoutExpired, FileNotFoundError) as exc:
        return [BenchResult("fusion_node benchmarks", float("nan"), "", note=f"could not run: {exc}"[:300])]
    note = f"classical, BTH, SBN 500k, 640x480, {lat['n']} requests, load average {os.getloadavg()[0]:.1f}"
    results.append(BenchResult("fusion_node request->publish latency p50", lat["p50_ms"], "ms", note=note))
    results.append(BenchResult("fusion_node request->publish latency p99", lat["p99_ms"], "ms", target=400.0,
                               note=note))
    load = os.getloadavg()
    rt = _run("realtime", quick, 900)
    note = (f"2 x 5 Mev/s, 1 ms packets, {rt['duration_s']:.0f} s, {rt['disparities']} disparities from the "
            f"10 Hz timer, Fast DDS 64 MiB shared memory")
    results.append(BenchResult("real-time replay: request lag, first third (median)", rt["lag_first_third_ms"],
                               "ms", note=note))
    results.append(BenchResult("real-time replay: request lag, last third (median)", rt["lag_last_third_ms"],
                               "ms", note="no growing lag: compare with the first third"))
    results.append(BenchResult("real-time replay: packets lost", float(rt["packets_lost"]), "packets",
                               note=f"of {2 * rt['packets_published_per_camera']} published"))
    results.append(BenchResult("real-time replay: fusion_node peak RSS", rt["peak_rss_mb"], "MiB",
                               note="history capacity 4M events per camera"))
    results.append(BenchResult("real-time replay: fusion_node CPU", rt["node_cpu_cores"], "cores",
                               note=f"served {rt['disparities']} requests; load average before the run "
                                    f"{load[0]:.1f} (other processes share the machine)"))
    for label, params in (("lite", LITE_REALTIME), ("lite, lite.compile", LITE_REALTIME_COMPILED)):
        load = os.getloadavg()
        lite = _run("realtime", quick, 900, params)
        fused = lite["disparities"] - max(0, lite["fallbacks"])  # served without LiDAR: not lite + BTH
        note = (f"lite + BTH, 2 x 5 Mev/s, 640x480, timer {params['rate_hz']:g} Hz for {lite['duration_s']:.0f} s; "
                f"{lite['disparities']} served, {lite['fallbacks']} of them without LiDAR (not counted), "
                f"{lite['scans']} hint images received; load average before the run {load[0]:.1f}")
        results.append(BenchResult(f"real-time replay, {label}: disparities served per second with BTH",
                                   fused / lite["duration_s"], "1/s", target=15.0, higher_is_better=True, note=note))
        results.append(BenchResult(f"real-time replay, {label}: request latency p99", lite["lag_p99_ms"], "ms",
                                   target=150.0, note=f"t_d to publish, {lite['disparities']} disparities"))
        results.append(BenchResult(f"real-time replay, {label}: packets lost", float(lite["packets_lost"]),
                                   "packets", note=f"of {2 * lite['packets_published_per_camera']} published"))
    return results
