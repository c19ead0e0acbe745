"""QoS profiles of the levstereo topics, in one place.

- Streams (event packets, point clouds, hint maps, camera infos): *sensor data* — best effort, volatile, keep
  last. A best-effort subscription matches both best-effort and reliable publishers, so the nodes work with
  drivers and with ``replay_node`` alike. Event packets get a deeper queue than the ROS preset (depth 5) because
  a 1 ms packet rate would otherwise drop packets whenever a callback is briefly delayed.
- Results (disparity images, diagnostics, requests, ground truth): reliable, volatile, keep last.
- ``/tf_static``: reliable, transient local, keep last 100 — what tf2's static broadcasters and listeners use,
  so a late-joining node still receives the extrinsic.
- ``/clock``: what rclpy's time source subscribes with (best effort, keep last 1 on Jazzy accepts reliable too).
"""
from __future__ import annotations

from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data)

EVENT_QUEUE_DEPTH = 500  # ~0.5 s of 1 ms packets


def sensor_qos(depth: int = 5) -> QoSProfile:
    """Sensor-data QoS (best effort, volatile, keep last ``depth``)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)


def event_qos(depth: int = EVENT_QUEUE_DEPTH) -> QoSProfile:
    """Sensor-data QoS with a queue deep enough for 1 ms event packets."""
    return sensor_qos(depth)


def result_qos(depth: int = 10) -> QoSProfile:
    """Reliable, volatile, keep last ``depth``: disparity images, diagnostics, requests, ground truth."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def request_qos() -> QoSProfile:
    """Disparity requests: reliable, keep all — a request is never dropped because the node was busy (each is
    answered or refused with a reason; the request queue bounds what is kept past the subscription)."""
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def stream_publisher_qos(depth: int = EVENT_QUEUE_DEPTH) -> QoSProfile:
    """What replay publishes streams with: reliable (matches best-effort and reliable subscribers), keep last
    ``depth`` — or keep all for ``depth`` 0 (lossless: a reliable reader that falls behind slows the publisher)."""
    if depth <= 0:
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return result_qos(depth)


STREAM_RELIABILITY = ("best_effort", "reliable")
LIDAR_RELIABILITY = ("matched", *STREAM_RELIABILITY)  # matched: levstereo_ros.matched_subscription


def stream_qos(reliability: str = "best_effort", depth: int = 5) -> QoSProfile:
    """Subscription QoS of a sensor stream: sensor data (best effort, keep last ``depth``; matches every
    publisher) or reliable + keep all (lossless from a reliable publisher such as replay_node, which a slow
    subscriber then paces; does not match best-effort drivers)."""
    if reliability == "reliable":
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    return sensor_qos(depth)


def tf_static_qos() -> QoSProfile:
    """tf2's static-transform QoS: reliable, transient local, keep last 100."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable + transient local (a late subscriber still gets the last ``depth`` messages)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(1, int(depth)),
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def clock_qos() -> QoSProfile:
    """/clock as rosbag2 publishes it (reliable, keep last 1); rclpy's time source subscribes best effort."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


__all__ = ["request_qos", "sensor_qos", "event_qos", "stream_qos", "STREAM_RELIABILITY", "result_qos", "stream_publisher_qos", "tf_static_qos", "latched_qos",
           "clock_qos", "qos_profile_sensor_data", "EVENT_QUEUE_DEPTH"]
