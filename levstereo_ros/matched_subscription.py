"""A subscription whose reliability follows its publishers (fusion_node's LiDAR input, ``lidar_reliability: matched``).

A best-effort reader matches every publisher, but a large message (a 640 × 480 float32 hint image is 1.2 MB, a
64-line point cloud about as much) travels in many fragments, and under CPU load the reader loses some: the whole
message is then gone. Measured with the node benchmark (docs/reliability_nodes.md, "LiDAR input under load"): 65 % of
the 10 Hz hint images lost while lite served requests at 20 Hz, and 40 % of the requests fell back to no fusion. A
reliable reader has lost fragments sent again, but it does not match a best-effort publisher at all. So this
subscription starts best effort and, once a second (steady clock), looks at the topic's publishers: while every
one of them offers reliable it subscribes reliably, otherwise best effort; each switch is logged. A message
published while the subscription is being replaced can be missed (one at most, at a switch).
"""
from __future__ import annotations

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.qos import QoSProfile, ReliabilityPolicy

from levstereo_ros import qos

__all__ = ["MatchedReliabilitySubscription", "lidar_subscription", "matched_reliability"]


def matched_reliability(offered) -> ReliabilityPolicy | None:
    """The reliability to subscribe with, given the publishers' offered reliabilities: reliable when there are
    publishers and all offer it, best effort when any does not, None (keep the current one) without publishers."""
    offered = list(offered)
    if not offered:
        return None
    return ReliabilityPolicy.RELIABLE if all(r == ReliabilityPolicy.RELIABLE for r in offered) \
        else ReliabilityPolicy.BEST_EFFORT


class MatchedReliabilitySubscription:
    """``node.create_subscription(msg_type, topic, callback, …)`` with the reliability of :func:`matched_reliability`:
    ``best_effort`` and ``reliable`` are the QoS profiles of the two cases; it starts with the one ``start_reliable``
    names, until the first check finds publishers."""

    def __init__(self, node, msg_type, topic: str, callback, *, best_effort: QoSProfile, reliable: QoSProfile,
                 callback_group=None, start_reliable: bool = False, period_s: float = 1.0):
        self._node = node
        self._args = (msg_type, topic, callback)
        self._profiles = {ReliabilityPolicy.BEST_EFFORT: best_effort, ReliabilityPolicy.RELIABLE: reliable}
        self._group = callback_group
        self.topic = node.resolve_topic_name(topic)
        self.reliability = ReliabilityPolicy.RELIABLE if start_reliable else ReliabilityPolicy.BEST_EFFORT
        self.switches = 0
        self.subscription = self._subscribe()
        self._timer = node.create_timer(period_s, self.check, callback_group=MutuallyExclusiveCallbackGroup(),
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _subscribe(self):
        return self._node.create_subscription(*self._args, self._profiles[self.reliability],
                                              callback_group=self._group)

    def check(self) -> None:
        """Subscribe again if the publishers now call for the other reliability."""
        wanted = matched_reliability(info.qos_profile.reliability
                                     for info in self._node.get_publishers_info_by_topic(self.topic))
        if wanted is None or wanted == self.reliability:
            return
        self._node.destroy_subscription(self.subscription)
        self.reliability = wanted
        self.subscription = self._subscribe()
        self.switches += 1
        how = "every publisher offers reliable" if wanted == ReliabilityPolicy.RELIABLE \
            else "a publisher is best effort"
        self._node.get_logger().info(f"{self.topic}: {how}; subscribed {wanted.name.lower()}")


def lidar_subscription(node, reliability: str, msg_type, topic: str, callback, *, callback_group=None,
                       start_reliable: bool = False):
    """fusion_node's LiDAR subscription for ``lidar_reliability`` (``qos.LIDAR_RELIABILITY``): a
    :class:`MatchedReliabilitySubscription` for ``matched`` (starting reliable with ``start_reliable``: the node's
    lossless ``stream_reliability: reliable``), else a plain one (keep last 5 best effort, or reliable and keep all
    as the other streams' ``reliable``)."""
    best_effort, reliable = qos.sensor_qos(5), qos.stream_qos("reliable")
    if reliability == "matched":
        return MatchedReliabilitySubscription(node, msg_type, topic, callback, best_effort=best_effort,
                                              reliable=reliable, callback_group=callback_group,
                                              start_reliable=start_reliable)
    profile = reliable if reliability == "reliable" else best_effort
    return node.create_subscription(msg_type, topic, callback, profile, callback_group=callback_group)
