"""Helpers for the topic-level tests: node processes, a test-side ROS node, discovery waits.

- :func:`private_domain` — a ROS_DOMAIN_ID of the test module's own (loopback discovery only).
- :class:`NodeProcess`, :class:`Peer` — from :mod:`levstereo_ros.launch` (shared with the demo and the node
  benchmarks): start ``lib/levstereo_ros/<node>`` (what ``ros2 run levstereo_ros <node>`` runs) with parameters
  and remappings in that domain, capture its log, stop it with SIGINT and assert a clean exit; the test's own
  rclpy node with waits on subscriber / publisher counts instead of fixed sleeps.
"""
from __future__ import annotations

import hashlib
import os

from levstereo_ros.launch import REPO, NodeProcess, Peer, node_executable, ros_env  # noqa: F401


def private_domain(module_name: str) -> int:
    """A domain id in [1, 100] from the module name and the process id (parallel runs do not collide)."""
    h = int(hashlib.sha1(module_name.encode()).hexdigest(), 16)
    return 1 + (h + os.getpid() * 7) % 100


def fill_kernel_cache(methods=("bth",)) -> None:
    """Compile (or load) every kernel a fusion_node uses once in the test process, so that the node processes
    started next load them from the on-disk cache instead of each compiling them in parallel."""
    from levstereo_core.backbones import make_backbone
    from levstereo_core.pipeline import FusionConfig
    from levstereo_ros.fusion_node import warm_up_kernels

    backbone = make_backbone("classical", max_disparity=48)
    for method in methods:
        warm_up_kernels(FusionConfig(method=method), backbone)
