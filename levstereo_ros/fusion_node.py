"""fusion_node: LiDAR-event stereo fusion online — a disparity at any requested time t_d.

Inputs: ``events/left``, ``events/right`` (event_camera_msgs/EventPacket, mono or evt3), the camera-info pair
``camera/left/camera_info``, ``camera/right/camera_info``, and LiDAR hints — the 32FC1 hint images of lidar_node
on ``lidar/hints`` (``hints_source: hints``, the default) or the raw ``lidar/points`` + ``/tf_static``
(``hints_source: points``). Requests: a timer at ``rate_hz`` (t_d = now, on the node clock, so
``use_sim_time`` gives recording time), ``disparity/request`` (std_msgs/Header, stamp = t_d), and optionally
every scan (``serve_on_scan``). Outputs: ``disparity`` (stereo_msgs/DisparityImage, stamp = t_d),
``disparity/image`` (32FC1), ``disparity/image_color`` (rgb8), and ``/diagnostics``.

The node declares parameters, converts messages and delegates to ``levstereo_core.serving.FusionServer``
(ingest, request queue, serving with ``levstereo_core.pipeline`` as ``levstereo eval`` does, refusals, resets,
diagnostics); ``levstereo_core.plan.resolve_plan`` resolves the configuration once. Parameters marked "can be set
at run time" (``fusion.*``, ``bth.*``, ``vsh.*``, ``backbone``, ``<backbone>.*``, ``rate_hz``) apply from the next
request (a new plan swapped in whole) or are refused with the reason. The steady-clock timers (diagnostics, and
requests unless ``use_sim_time``) run in threads of their own; every timer counts the ticks it missed.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from event_camera_msgs.msg import EventPacket
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType, JumpThreshold
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage
from tf2_msgs.msg import TFMessage

from levstereo_core.backbones import BACKBONE_NAMES
from levstereo_core.config import ConfigError, param
from levstereo_core.plan import make_plan_backbone, resolve_plan
from levstereo_core.serving import FusionServer, warm_up_kernels  # noqa: F401 (re-exported)
from levstereo_core.serving import make_rectifier as _make_rectifier  # noqa: F401 (a CameraInfo's rectifier)
from levstereo_core.visualize import colorize_disparity
from levstereo_ros import qos
from levstereo_ros.conversions import (ConversionError, array_to_image, cloud_fields, image_to_array,
                                       make_disparity_image, packet_fields, parse_event_packet, stamp_to_ns)
from levstereo_ros.depth_output import DepthOutput
from levstereo_ros.hints import HintError, HintProjector
from levstereo_ros.matched_subscription import lidar_subscription
from levstereo_ros.params import LiveParameters, declare_section
from levstereo_ros.runtime import run
from levstereo_ros.timers import ThreadTimer, missed_ticks, reporting_timer


@dataclass(frozen=True)
class FusionNodeConfig:
    """fusion_node's own settings (the server's are ``levstereo_core.serving.ServerConfig``)."""

    rate_hz: float = param(10.0, "serve a disparity at t_d = now this often, on the node clock (0: no timer)")
    hints_source: str = param("hints", "hints = lidar_node's hint images; points = project lidar/points here; "
                              "none = no LiDAR", choices=("hints", "points", "none"))
    backbone: str = param("classical", "stereo backbone (its settings: <backbone>.*); set at run time, it declares the "
                          "new backbone's parameters and loads it (a learned network takes seconds)",
                          choices=BACKBONE_NAMES)
    frame_id: str = param("", "frame_id of the outputs (empty: the left camera info's)")
    stream_reliability: str = param("best_effort", "QoS reliability of the event and camera-info subscriptions: "
                                    "best_effort = sensor data, matches any publisher; reliable = lossless from a "
                                    "reliable publisher (replay_node)", choices=qos.STREAM_RELIABILITY)
    lidar_reliability: str = param("matched", "QoS reliability of the LiDAR subscription: matched = reliable while "
                                   "every publisher offers it, else best effort (which loses large messages under "
                                   "load); best_effort; reliable", choices=qos.LIDAR_RELIABILITY)
    event_queue_depth: int = param(qos.EVENT_QUEUE_DEPTH, "subscription queue of each event topic")
    diagnostics_period_s: float = param(1.0, "period of /diagnostics")
    gil_switch_interval_ms: float = param(0.5, "Python's thread switch interval (sys.setswitchinterval): short, so "
                                          "the executor thread taking packets never waits long behind the "
                                          "inference and ingest threads for the interpreter lock")


def _parse(raw):
    try:
        return parse_event_packet(raw)
    except ConversionError:  # not the CDR layout this parser reads (another rmw, big endian): let rclpy do it
        return packet_fields(deserialize_message(raw, EventPacket))


class FusionNode(Node):
    def __init__(self):
        super().__init__("fusion_node")
        from levstereo_ros.parameter_files import fusion_sections

        node_cfg = declare_section(self, fusion_sections()[0])  # the node's own settings choose the backbone
        sections = fusion_sections(node_cfg.backbone)
        configs = [node_cfg] + [declare_section(self, section) for section in sections[1:]]
        self.cfg, server_cfg, self.fusion_config, history, timesync, bth, vsh, backbone_cfg, hints = configs
        self.log = self.get_logger()
        if self.cfg.gil_switch_interval_ms > 0:
            sys.setswitchinterval(self.cfg.gil_switch_interval_ms / 1e3)
        plan = resolve_plan(self.fusion_config, bth=bth, vsh=vsh, backbone=self.cfg.backbone,
                            backbone_config=backbone_cfg)
        self.projector = HintProjector(hints)
        self._frame = ""
        self.server = FusionServer(server_cfg, plan, make_plan_backbone(plan), parse_packet=_parse,
                                   publish=self._publish, now_ns=lambda: self.get_clock().now().nanoseconds,
                                   history_config=history, timesync_config=timesync, log=self.log,
                                   lossless=self.cfg.stream_reliability == "reliable",
                                   scans_expected=self.cfg.hints_source != "none", alive=lambda: self.context.ok())
        self.problem = self.server.problem
        live = {s.prefix: c for s, c in zip(sections, configs) if s.live and s.prefix}
        self._live = LiveParameters(self, {"": self.cfg, **live}, self._apply_parameters,
                                    exclude={s.prefix: s.exclude for s in sections if s.prefix in live})

        # ---- ROS interfaces
        ev_qos = qos.stream_qos(self.cfg.stream_reliability, self.cfg.event_queue_depth)
        info_qos = qos.stream_qos(self.cfg.stream_reliability, 5)
        self._misc, lidar = MutuallyExclusiveCallbackGroup(), MutuallyExclusiveCallbackGroup()
        for side in ("left", "right"):
            # raw: the serialized bytes go straight to the ingest thread (no message object per packet)
            self.create_subscription(EventPacket, f"events/{side}", lambda m, s=side: self.server.packet(s, m),
                                     ev_qos, callback_group=MutuallyExclusiveCallbackGroup(), raw=True)
            self.create_subscription(CameraInfo, f"camera/{side}/camera_info",
                                     lambda m, s=side: self._on_camera_info(s, m), info_qos, callback_group=self._misc)
        if self.cfg.hints_source != "none":  # with lossless streams, a matched LiDAR subscription starts reliable
            self._lidar_sub = lidar_subscription(self, self.cfg.lidar_reliability, *(
                (Image, "lidar/hints", self._on_hint_image) if self.cfg.hints_source == "hints" else
                (PointCloud2, "lidar/points", self._on_points)), callback_group=lidar,
                start_reliable=self.cfg.stream_reliability == "reliable")
        if self.cfg.hints_source == "points":
            self.create_subscription(TFMessage, "/tf_static", self._on_tf_static, qos.tf_static_qos(),
                                     callback_group=self._misc)
        # disparity/request is offered once the server is warm: a requester that waits for its subscriber (as
        # evaluator_node does) then never has requests queued behind the warm-up, where a full queue refuses them
        self._offer_timer = self.create_timer(0.05, self._offer_requests, callback_group=self._misc,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._pub_disp = self.create_publisher(DisparityImage, "disparity", qos.result_qos(10))
        self._pub_image = self.create_publisher(Image, "disparity/image", qos.result_qos(10))
        self._pub_color = self.create_publisher(Image, "disparity/image_color", qos.result_qos(10))
        self._depth_out = DepthOutput(self, self.server.counters)  # depth, points2: computed only while subscribed
        self._pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", qos.result_qos(10))
        # Steady-clock timers run in threads of their own (levstereo_ros/timers.py); the request timer on a simulated
        # clock stays on the executor, which also delivers /clock. Every timer counts the ticks it missed.
        self._request_timer = None
        self._ros_timer_next_due: int | None = None
        self._diag_timer = reporting_timer("diagnostics", self.cfg.diagnostics_period_s, self._publish_diagnostics,
                                           self.problem, "diagnostics_ticks_missed", self.server.timer_failed)
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-max(
                1, server_cfg.time_jump_threshold_ns)), on_clock_change=False), post_callback=self._on_clock_jump)
        self.server.start()
        self._set_rate(self.cfg.rate_hz)
        self._diag_timer.start()
        self.log.info(f"{plan.describe()}; hints from {self.cfg.hints_source}; timer {self.cfg.rate_hz} Hz")

    # ------------------------------------------------------------------------------------------- parameters
    def _apply_parameters(self, sections: dict) -> None:
        """A ``ros2 param set`` of live parameters: a new plan (and backbone) swapped in whole, or ConfigError."""
        cfg, fusion, bth, vsh = sections[""], sections["fusion"], sections["bth"], sections["vsh"]
        if cfg.rate_hz < 0:
            raise ConfigError(f"rate_hz must be >= 0, got {cfg.rate_hz}")
        if cfg.backbone not in sections:  # another backbone: its parameters from now on
            from levstereo_ros.parameter_files import backbone_section

            try:
                sections[cfg.backbone] = declare_section(self, section := backbone_section(cfg.backbone))
            except ImportError as exc:
                raise ConfigError(f"backbone {cfg.backbone!r} cannot be loaded: {exc}") from exc
            self._live.exclude_fields(cfg.backbone, section.exclude)
        plan = resolve_plan(fusion, bth=bth, vsh=vsh, backbone=cfg.backbone, backbone_config=sections[cfg.backbone])
        old = self.server.plan
        try:
            same = (plan.backbone, plan.backbone_config) == (old.backbone, old.backbone_config)
            backbone = self.server.backbone if same else make_plan_backbone(plan)
        except (ValueError, TypeError, OSError, ImportError, RuntimeError) as exc:
            raise ConfigError(f"cannot build the {plan.backbone} backbone: {exc}") from exc
        if plan != old:
            self.server.set_plan(plan, backbone)
        if cfg.rate_hz != self.cfg.rate_hz:
            self._set_rate(cfg.rate_hz)
        self.cfg, self.fusion_config = cfg, fusion

    def _set_rate(self, rate_hz: float) -> None:
        """(Re)start the request timer at ``rate_hz`` (0: none)."""
        old, self._request_timer = self._request_timer, None
        if isinstance(old, ThreadTimer):
            old.stop()
        elif old is not None:
            self.destroy_timer(old)
        self._ros_timer_next_due = None
        if rate_hz <= 0:
            return
        if self.get_parameter("use_sim_time").value:
            self._request_timer = self.create_timer(1.0 / rate_hz, self._on_ros_timer, callback_group=self._misc)
        else:
            self._request_timer = reporting_timer("request", 1.0 / rate_hz, self._on_timer, self.problem,
                                                  "timer_ticks_missed", self.server.timer_failed).start()

    def _offer_requests(self) -> None:
        if self.server.ready and not self._offer_timer.is_canceled():
            self._offer_timer.cancel()
            self.create_subscription(Header, "disparity/request", lambda m: self.server.request(
                stamp_to_ns(m.stamp), "topic"), qos.request_qos(), callback_group=self._misc)

    # ------------------------------------------------------------------------------------------- inputs
    def _on_camera_info(self, side: str, msg: CameraInfo) -> None:
        if side == "left":
            self._frame = msg.header.frame_id
        self.server.camera_info(side, msg)
        try:
            changed = self.projector.set_camera_info(side, msg)
        except ConversionError as exc:
            self.problem("bad_camera_info", f"camera info pair refused: {exc}")
            return
        if changed:
            self.server.set_calibration(self.projector.calibration)

    def _on_tf_static(self, msg: TFMessage) -> None:
        try:
            self.projector.add_tf_static(msg)
        except ConversionError as exc:
            self.problem("bad_transforms", f"/tf_static: {exc}")

    def _on_hint_image(self, msg: Image) -> None:
        try:
            disparity = image_to_array(msg)
        except ConversionError as exc:
            self.problem("bad_hints", f"hint image skipped: {exc}")
            return
        self.server.add_hint_image(disparity, stamp_to_ns(msg.header.stamp), msg.encoding)

    def _on_points(self, msg: PointCloud2) -> None:
        try:
            hints, n_total, n_bad = self.projector.project(cloud_fields(msg))
        except HintError as exc:
            self.server.counters.add("bad_clouds")
            self.problem(f"scans_skipped_{exc.key}", f"scan skipped: {exc}")
            return
        if n_bad:
            self.problem("non_finite_points", f"scan has {n_bad} of {n_total} points with NaN/inf; dropped", n_bad)
        self.server.add_scan(hints)

    def _on_timer(self) -> None:
        now = self.get_clock().now().nanoseconds
        if now > 0 and self.server.ready:  # else use_sim_time and no /clock yet, or still warming up
            self.server.request(now, "timer")

    def _on_ros_timer(self) -> None:
        """The request timer on the simulated clock (an rclpy timer): counts the ticks rcl skipped, from the next
        due times it reports (a jump of the simulated clock beyond the reset threshold is no missed tick)."""
        timer = self._request_timer
        if timer is not None and not isinstance(timer, ThreadTimer):
            next_due = self.get_clock().now().nanoseconds + int(timer.time_until_next_call() or 0)
            period = int(1e9 / self.cfg.rate_hz)
            missed = missed_ticks(self._ros_timer_next_due, next_due, period,
                                  max_gap_ns=self.server.config.time_jump_threshold_ns)
            self._ros_timer_next_due = next_due
            if missed:
                self.problem("timer_ticks_missed", f"request timer: {missed} tick(s) of {period / 1e6:.0f} ms "
                                                   "(simulated clock) missed: the executor is behind", missed)
        self._on_timer()

    def _on_clock_jump(self, jump) -> None:
        if jump.delta.nanoseconds < 0:
            self.server.reset(f"the clock jumped back by {-jump.delta.nanoseconds / 1e9:.3f} s", "clock")

    # ------------------------------------------------------------------------------------------- outputs
    def _publish(self, result, calib, t_d: int) -> None:
        """A served result (inference thread): the disparity outputs."""
        frame = self.cfg.frame_id or self._frame
        disparity, max_disparity = result.disparity, float(self.server.backbone.max_disparity)
        msg = make_disparity_image(disparity, stamp_ns=t_d, frame_id=frame, focal=calib.focal,
                                   baseline=calib.baseline, max_disparity=max_disparity)
        self._pub_disp.publish(msg)
        self._pub_image.publish(msg.image)
        if self._pub_color.get_subscription_count() > 0:
            rgb = colorize_disparity(disparity, max_disparity)
            self._pub_color.publish(array_to_image(rgb, encoding="rgb8", stamp_ns=t_d, frame_id=frame))
        self._depth_out.publish(msg, calib)

    def _publish_diagnostics(self) -> None:
        report = self.server.diagnostics()
        status = DiagnosticStatus(level=DiagnosticStatus.WARN if report.warn else DiagnosticStatus.OK,
                                  name=f"{self.get_name()}: fusion", hardware_id=self.get_name(),
                                  message=report.message, values=[KeyValue(key=k, value=v) for k, v in report.values])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._pub_diag.publish(array)

    def close(self) -> None:
        for timer in (self._request_timer, self._diag_timer):
            if isinstance(timer, ThreadTimer):
                timer.stop()
        print(f"[fusion_node] {self.server.close()}", flush=True)


def main(args=None) -> int:
    return run(FusionNode, args, num_threads=4)


if __name__ == "__main__":
    raise SystemExit(main())
