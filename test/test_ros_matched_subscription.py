"""fusion_node's LiDAR subscription with ``lidar_reliability: matched``: reliable while every publisher offers it, best
effort as soon as one does not, and the messages arrive either way (levstereo_ros.matched_subscription)."""
from __future__ import annotations

import os
import time

import pytest

from ros_harness import private_domain

pytestmark = pytest.mark.ros


def test_matched_reliability_rule():
    from rclpy.qos import ReliabilityPolicy as R

    from levstereo_ros.matched_subscription import matched_reliability

    assert matched_reliability([]) is None  # no publisher: keep what there is
    assert matched_reliability([R.RELIABLE, R.RELIABLE]) == R.RELIABLE
    assert matched_reliability([R.RELIABLE, R.BEST_EFFORT]) == R.BEST_EFFORT
    assert matched_reliability([R.BEST_EFFORT]) == R.BEST_EFFORT


@pytest.fixture()
def two_nodes():
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=private_domain(__name__))
    nodes = [rclpy.create_node(name, context=ctx) for name in ("fusion_side", "lidar_side")]
    executor = SingleThreadedExecutor(context=ctx)
    for node in nodes:
        executor.add_node(node)
    yield nodes, executor
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _spin_until(executor, condition, *, each_turn=lambda: None, timeout_s=20.0):
    """Spin until ``condition()``, calling ``each_turn()`` before every check."""
    deadline = time.monotonic() + timeout_s
    while each_turn() or not condition():
        assert time.monotonic() < deadline, "timed out"
        executor.spin_once(timeout_sec=0.05)


def test_the_subscription_follows_its_publishers_reliability(two_nodes):
    from rclpy.qos import ReliabilityPolicy as R
    from std_msgs.msg import Header

    from levstereo_ros import qos
    from levstereo_ros.matched_subscription import lidar_subscription

    (node, peer), executor = two_nodes
    got = []
    sub = lidar_subscription(node, "matched", Header, "lidar/hints", got.append)
    assert sub.reliability == R.BEST_EFFORT and sub.topic == "/lidar/hints"

    reliable = peer.create_publisher(Header, "lidar/hints", qos.result_qos(5))
    _spin_until(executor, lambda: sub.reliability == R.RELIABLE, each_turn=sub.check)
    assert node.get_subscriptions_info_by_topic("/lidar/hints")[0].qos_profile.reliability == R.RELIABLE
    _spin_until(executor, lambda: len(got) > 0, each_turn=lambda: reliable.publish(Header(frame_id="a")))

    best_effort = peer.create_publisher(Header, "lidar/hints", qos.sensor_qos(5))
    _spin_until(executor, lambda: sub.reliability == R.BEST_EFFORT, each_turn=sub.check)
    got.clear()

    def publish_both():
        best_effort.publish(Header(frame_id="b"))
        reliable.publish(Header(frame_id="a"))

    _spin_until(executor, lambda: {m.frame_id for m in got} == {"a", "b"}, each_turn=publish_both)

    peer.destroy_publisher(best_effort)
    _spin_until(executor, lambda: sub.reliability == R.RELIABLE, each_turn=sub.check)
    assert sub.switches == 3


def test_a_lossless_node_starts_reliable_and_still_takes_a_best_effort_publisher(two_nodes):
    from rclpy.qos import ReliabilityPolicy as R
    from std_msgs.msg import Header

    from levstereo_ros import qos
    from levstereo_ros.matched_subscription import lidar_subscription

    (node, peer), executor = two_nodes
    got = []
    sub = lidar_subscription(node, "matched", Header, "lidar/points", got.append, start_reliable=True)
    assert sub.reliability == R.RELIABLE
    best_effort = peer.create_publisher(Header, "lidar/points", qos.sensor_qos(5))
    _spin_until(executor, lambda: sub.reliability == R.BEST_EFFORT, each_turn=sub.check)
    _spin_until(executor, lambda: len(got) > 0, each_turn=lambda: best_effort.publish(Header()))


def test_the_fixed_choices_are_plain_subscriptions(two_nodes):
    from rclpy.qos import ReliabilityPolicy as R
    from std_msgs.msg import Header

    from levstereo_ros.matched_subscription import lidar_subscription

    (node, _), _ = two_nodes
    for choice, expected in (("best_effort", R.BEST_EFFORT), ("reliable", R.RELIABLE)):
        sub = lidar_subscription(node, choice, Header, f"lidar/{choice}", lambda m: None)
        assert sub.qos_profile.reliability == expected
