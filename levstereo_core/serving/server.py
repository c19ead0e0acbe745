"""The fusion server: everything between incoming messages and a disparity, without ROS.

A :class:`FusionServer` takes serialized event packets (per camera), camera models, LiDAR hint maps and requests
for a disparity at ``t_d``, and hands each served result to a ``publish`` callback. Inside:

- **ingest** (a thread of its own): the packet inboxes are drained in batches → parse → decode
  (``packets.PacketStream``) → clock sync (one ``ClockSync`` for the hardware-synchronised pair; histories stay in
  sensor time) → rectify → ``EventHistory``. Ingestion never waits for inference.
- **requests** (``request_queue.RequestQueue``): a request waits (at most ``wait_for_events_ms``) until both
  streams have passed ``t_d`` without holding up the requests whose data are there; the inference thread serves
  them with :meth:`FusionServer.serve`: ``window_from_history`` on both histories, then ``FusionPipeline.run``
  with the latest scan at or before ``t_d`` (``ScanBuffer``), exactly what ``levstereo eval`` runs offline.
- **one reset policy** (:meth:`FusionServer.reset`, :data:`RESET_SCOPES`): whenever time goes back (a looping
  bag, a restarted camera or driver, a clock reset, a new sensor size) the histories, watermarks, scans and
  pending requests start over; what detected the jump keeps what it knows to be current.
- **refusals with their real cause** (:class:`Refusal`, key + reason): no camera info, no events yet on a side,
  no clock sync, ``t_d`` too far ahead or before the history; a request pushed out of a full queue is refused
  for what it was still waiting for, and "inference cannot keep up" only when its data were there.
- **diagnostics**: counters (one per refusal / fallback reason), rates, timings (:meth:`FusionServer.diagnostics`).
- **one plan** (``levstereo_core.plan.FusionPlan``) and its backbone, swapped whole by :meth:`set_plan`: a request
  uses the plan that was current when it started.

Threads and locks live here; a node only converts messages and calls these methods.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from levstereo_core.config import ConfigError, param
from levstereo_core.lidar.geometry import HintMap
from levstereo_core.events.history import HistoryConfig
from levstereo_core.pipeline import FusionPipeline, FusionResult, RequestRejected, ScanBuffer, window_from_history
from levstereo_core.plan import FusionPlan
from levstereo_core.serving.counters import Counters, Problems, RollingStats
from levstereo_core.serving.ingest import Camera, CameraModel, history_counts
from levstereo_core.serving.request_queue import Request, RequestQueue
from levstereo_core.serving.warmup import warm_up_kernels
from levstereo_core.events.timesync import ClockSync, TimeSyncConfig

SIDES = ("left", "right")


@dataclass(frozen=True)
class ServerConfig:
    """The server's settings (node parameters of the same names, at the node's root)."""

    serve_on_scan: bool = param(False, "also serve a request at the time t_z of every new LiDAR scan")
    wait_for_events_ms: float = param(250.0, "a request waits at most this long (wall) for both streams to pass t_d")
    scan_wait_ms: float = param(0.0, "a request also waits at most this long (wall) for a scan at or after t_d, so "
                                "that the latest scan at or before t_d is known (0: use what has arrived)")
    max_lead_ms: float = param(1000.0, "refuse a t_d more than this ahead of the newest packet of either stream")
    request_queue: int = param(2, "pending requests; when full the oldest is refused (inference cannot keep up), "
                               "so the lag stays bounded by about (request_queue + 1) inference times")
    time_jump_threshold_ns: int = param(1_000_000_000, "stamps stepping back by more than this reset the histories")
    rectify_events: bool = param(True, "rectify events with the camera infos' K, D, R, P (identity maps skipped)")
    scan_buffer: int = param(16, "LiDAR scans kept to pick the latest at or before t_d")
    inbox_capacity: int = param(1000, "packets per camera waiting for the ingest thread; beyond, best-effort "
                                "streams drop the oldest (counted), reliable streams hold the publisher back")
    ingest_batch: int = param(64, "packets per camera decoded together when ingestion is behind")
    ingest_coalesce_ms: float = param(5.0, "the ingest thread, woken by a packet, waits this long (wall) for more "
                                      "before decoding them together: per packet, a batch of a few costs about "
                                      "half the interpreter time of one alone, and events reach the histories "
                                      "at most this much later (0: decode each packet at once)")
    warn_period_s: float = param(5.0, "a repeated warning is logged at most once per this many seconds")
    warm_up: bool = param(True, "run one tiny request at start-up so the numba kernels are loaded before serving")
    inference_nice: int = param(0, "nice increment of the inference thread (and the work-sharing helper thread "
                                "it starts): > 0 favours ingestion when the CPU is short, at the cost of request latency "
                                "(measured here: batched ingestion keeps up at 0, and 10 halves the served rate)")


@dataclass(frozen=True)
class Served:
    """A served request: the result, the calibration it was computed with, its t_d (ROS time)."""

    result: FusionResult
    calibration: object
    t_d: int
    source: str = ""


@dataclass(frozen=True)
class Refusal:
    """A request that was not served: ``key`` (counted as ``refused_<key>``) and the reason in words."""

    t_d: int
    key: str
    reason: str


# What starts over on a reset, by cause: (the packet streams' decoders, the clock sync). Histories, watermarks,
# scans and pending requests always do. A cause that detected the jump itself keeps what it knows is current:
# the clock sync that saw sensor time go back has restarted already; a history that restarted by itself kept
# the new events, and the streams' decoders (whose packets were fine) keep their state.
RESET_SCOPES = {
    "stream": (True, True),  # packet stamps jumped back / a driver restarted
    "clock": (True, True),  # the node's clock jumped back
    "size": (True, True),  # the sensor size changed
    "sensor_time": (True, False),  # the clock sync saw sensor time go back
    "history": (False, False),  # one history saw its events go back in time
}


@dataclass(frozen=True)
class DiagnosticsReport:
    warn: bool
    message: str
    values: list  # (key, value text)


class FusionServer:
    """See the module docstring. ``parse_packet(raw) -> fields`` (``packets.PacketStream`` input, raising on a bad
    message), ``publish(result, calibration, t_d)`` gets each served result (inference thread), ``now_ns()`` is
    the node's clock (ROS time), ``alive()`` is False once the process is shutting down."""

    def __init__(self, config: ServerConfig, plan: FusionPlan, backbone, *, parse_packet: Callable,
                 publish: Callable | None = None, now_ns: Callable[[], int] = time.time_ns,
                 history_config: HistoryConfig | None = None, timesync_config: TimeSyncConfig | None = None,
                 lossless: bool = False, scans_expected: bool = True, log=None,
                 alive: Callable[[], bool] = lambda: True):
        self.config = config
        self.log = log or logging.getLogger("levstereo.serving")
        self.counters = Counters()
        for key in ("timer_ticks_missed", "diagnostics_ticks_missed", "duplicate_packets"):
            self.counters.add(key, 0)  # reported from the start, 0 until it happens
        self.problem = Problems(self.counters, self.log, config.warn_period_s)
        self._parse, self._publish, self._now_ns, self._alive = parse_packet, publish, now_ns, alive
        self._lossless, self._scans_expected = lossless, scans_expected
        self._plan, self._backbone = plan, backbone
        self._state = threading.RLock()  # cameras, sync, calibration, plan, pipeline, scans
        self._cams = {side: Camera(side, history_config or HistoryConfig(), config.time_jump_threshold_ns)
                      for side in SIDES}
        self._sync = ClockSync(timesync_config or TimeSyncConfig())
        self._calibration = None
        self._pipeline: FusionPipeline | None = None
        self._scans = ScanBuffer(config.scan_buffer)
        self._last_scan_t: int | None = None
        self._requests = RequestQueue(config.request_queue, wait_for_events_s=config.wait_for_events_ms / 1e3,
                                      scan_wait_s=config.scan_wait_ms / 1e3)
        # guards the requests; notified on every new request and whenever data arrive (a waiting request may be
        # servable now). Lock order: _state before _cv, never the other way round.
        self._cv = threading.Condition()
        self._inbox = {side: deque(maxlen=max(1, config.inbox_capacity)) for side in SIDES}
        self._inbox_cv = threading.Condition()
        self._overflow_reported = 0
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._prepared: tuple | None = None  # (backbone, height, width) of the last preparation
        self.latency_ms, self.inference_ms, self.lag_ms = RollingStats(), RollingStats(), RollingStats()
        # where the inference time goes: "window" (slicing both histories) and the pipeline's stages, in their order
        self.stage_ms: dict[str, RollingStats] = {}
        self._last_served: dict = {}
        self._last_counts: dict = {}
        self._diag_wall = time.monotonic()
        self._threads = [threading.Thread(target=self._work, name="inference", daemon=True),
                         threading.Thread(target=self._ingest_loop, name="ingest", daemon=True)]

    # ------------------------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    @property
    def ready(self) -> bool:
        return self._ready.is_set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set() or not self._alive()

    @property
    def plan(self) -> FusionPlan:
        return self._plan

    @property
    def backbone(self):
        return self._backbone

    def close(self) -> str:
        """Stop the threads; a one-line summary of the run."""
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        with self._inbox_cv:
            self._inbox_cv.notify_all()
        for thread, timeout in zip(self._threads, (10.0, 5.0)):
            if thread.is_alive():
                thread.join(timeout=timeout)
        c = self.counters.snapshot()
        _, inf50, inf99 = self.inference_ms.summary()
        _, lat50, lat99 = self.latency_ms.summary()
        stages = ", ".join(f"{stage} {stats.summary()[1]:.1f}" for stage, stats in list(self.stage_ms.items()))
        return (f"served {c.get('requests_served', 0)} requests, refused {c.get('requests_refused', 0)}, "
                f"fallbacks {c.get('fallbacks', 0)}; inference p50 {inf50:.0f} ms p99 {inf99:.0f} ms, request "
                f"latency p50 {lat50:.0f} ms p99 {lat99:.0f} ms; packets lost {c.get('seq_gaps', 0)}, scans "
                f"{c.get('scans', 0)}" + (f"; inference stages p50 (ms): {stages}" if stages else ""))

    def timer_failed(self, exc: BaseException) -> bool:
        """A timer's callback failed: True (stop the timer) at shutdown, else it is counted and the timer goes on."""
        if self.stopping:
            return True
        self.problem("timer_errors", f"timer callback failed: {exc!r}")
        return False

    def set_plan(self, plan: FusionPlan, backbone) -> None:
        """Swap in a new plan and its backbone at once: the next request uses them, a running one finishes with
        the old ones. Raises ConfigError (nothing swapped) when the pipeline cannot be built for the calibration."""
        with self._state:
            pipeline = None
            if self._calibration is not None:
                pipeline = self._make_pipeline(plan, backbone, self._calibration)
            self._plan, self._backbone, self._pipeline = plan, backbone, pipeline or self._pipeline
        self.log.info(f"plan now: {plan.describe()}")

    def _make_pipeline(self, plan, backbone, calib) -> FusionPipeline:
        try:
            return FusionPipeline(plan, calib.height, calib.width, backbone)
        except (ValueError, ConfigError) as exc:
            raise ConfigError(f"cannot build the fusion pipeline: {exc}") from exc

    # ------------------------------------------------------------------------------------------- reset
    def reset(self, reason: str, cause: str = "stream", *, keep=None) -> None:
        """Start over after time went backwards (the one reset policy; ``cause`` is a key of RESET_SCOPES,
        ``keep`` a camera whose history already restarted with its new events)."""
        streams, sync = RESET_SCOPES[cause]
        with self._state:
            for cam in self._cams.values():
                if cam is not keep:
                    cam.history.reset()
                    cam.watermark_ns = None
                if streams:
                    cam.stream.reset()
            if sync:
                self._sync.reset()
            self._scans.clear()
            self._last_scan_t = None
            with self._cv:
                dropped = self._requests.clear()
        self.counters.add("time_resets")
        self.problem.reasons["time_resets"] = f"histories reset: {reason}"
        for request in dropped:
            self._count_refusal(Refusal(request.t_d, "reset", f"the histories were reset ({reason})"), log=False)
        self.log.warning(f"histories reset: {reason}")

    # ------------------------------------------------------------------------------------------- ingest
    def packet(self, side: str, raw) -> None:
        """A serialized packet of one camera (executor callback): queued for the ingest thread, never decoded here."""
        box = self._inbox[side]
        with self._inbox_cv:
            if len(box) >= box.maxlen:
                if self._lossless:
                    # reliable streams: wait for room, so DDS holds the packets back and the publisher is paced
                    while len(box) >= box.maxlen and not self._stop.is_set():
                        self._inbox_cv.wait(timeout=0.1)
                else:
                    self.counters.add("inbox_overflow")  # the oldest packet is dropped: the ingest thread is behind
            box.append(raw)
            self._inbox_cv.notify_all()

    def _ingest_loop(self) -> None:
        """Ingest thread: drain the inboxes in batches → parse → decode (runs) → clock sync → rectify → history."""
        batch = max(1, self.config.ingest_batch)
        coalesce_s = max(0.0, self.config.ingest_coalesce_ms) / 1000.0
        while not self._stop.is_set():
            with self._inbox_cv:
                if not any(self._inbox.values()):
                    self._inbox_cv.wait(timeout=0.1)
                    continue
                coalesce = coalesce_s and max(len(box) for box in self._inbox.values()) < batch
            if coalesce:
                # a plain sleep, not a wait on the inbox: the callbacks append meanwhile without waking this thread
                self._stop.wait(coalesce_s)
            with self._inbox_cv:
                batches = {side: [box.popleft() for _ in range(min(len(box), batch))]
                           for side, box in self._inbox.items()}
                self._inbox_cv.notify_all()  # room again (a reliable-stream callback may be waiting)
            if self.counters.get("inbox_overflow") > self._overflow_reported:
                self._overflow_reported = self.counters.get("inbox_overflow")
                self.problem("inbox_overflows", "ingestion is behind the packet rate: oldest packets dropped "
                                                f"({self._overflow_reported} so far)")
            for side, raws in batches.items():
                if raws:
                    try:
                        self.ingest(side, raws)
                    except Exception as exc:  # a bad batch must never stop ingestion
                        self.problem("ingest_errors", f"{side}: packets dropped: {exc!r}", len(raws))
            self._data_arrived()

    def _parse_all(self, side: str, raws: list) -> list:
        fields = []
        for raw in raws:
            try:
                fields.append(self._parse(raw))
            except Exception as exc:  # noqa: BLE001 - an undecodable message is counted, never fatal
                self.problem("malformed_messages", f"{side}: undecodable EventPacket message dropped: {exc}")
        return fields

    def ingest(self, side: str, raws: list) -> None:
        """Ingest a batch of one camera's serialized packets now (the ingest thread's work; tests call it)."""
        cam = self._cams[side]
        fields = self._parse_all(side, raws)
        with self._state:
            expected = cam.model.size if cam.model is not None else None
            runs = cam.stream.accept_batch(fields, expected)
        for run in runs:
            if run.reset:
                self.reset(run.reset_reason, "stream")
            for key, text, amount in run.problems:
                self.problem(key, text, amount)
            self.counters.add(f"packets_{side}", run.packets + run.refused + run.duplicates)
            if run.refused:
                self.counters.add("packets_refused", run.refused)
            if run.packets and cam.rectify_error:
                self.problem("unrectifiable_packets", cam.rectify_error + "; packets dropped", run.packets)
            elif run.packets:
                self._store(side, cam, run)

    def _store(self, side: str, cam: Camera, run) -> None:
        events = run.events
        with self._state:
            newest = run.last_stamp_ns  # ROS time: a packet, even an empty one, says the stream got that far
            if len(run.first_events):
                update = self._sync.observe_packet(run.first_stamp_ns, run.first_events, side)
                if update.reset:
                    self.reset(f"{side}: sensor time went back (camera restarted or recording looped)",
                               "sensor_time")
                elif not update.accepted:
                    self.counters.add("timesync_outliers")
                # the run's last event in ROS time, from its first packet's stamp (no per-packet conversion)
                newest = max(newest, run.first_stamp_ns + run.last_event_offset_ns)
            if cam.rectifier is not None and len(events):
                events = cam.rectifier.rectify(events)
            before = history_counts(cam.history)
            if len(events) and cam.history.append(events).reset:
                # this history saw time go back by itself (and kept the new events): everything else starts over
                self.reset(f"{side} events went back in time", "history", keep=cam)
            after = history_counts(cam.history)
            cam.watermark_ns = newest if cam.watermark_ns is None else max(cam.watermark_ns, newest)
            cam.events_since += len(events)
            cam.events_total += len(events)
            cam.packets_since += run.packets
        if after["late"] > before["late"]:
            self.counters.add("late_packets")
        dropped = after["dropped"] - before["dropped"]
        if dropped:
            self.problem("late_events_dropped", f"{side}: {dropped} late events older than the history horizon "
                                                f"dropped", dropped)

    def camera_info(self, side: str, info) -> None:
        """A camera info (any object with CameraInfo's fields) of one side: its size checks the packets, and it
        rectifies the events (when not rectified already)."""
        model = info if isinstance(info, CameraModel) else CameraModel.of(info)
        with self._state:
            changed, error = self._cams[side].set_model(model, self.config.rectify_events)
        if changed and error:
            self.problem("bad_camera_info", error + "; its events are dropped")

    def set_calibration(self, calib) -> None:
        """The rectified pair's calibration (``StereoCalibration``) changed: a new pipeline; a new sensor size
        starts the histories over."""
        with self._state:
            old = self._calibration
            size_changed = old is None or (old.width, old.height) != (calib.width, calib.height)
            self._calibration = calib
            try:
                self._pipeline = self._make_pipeline(self._plan, self._backbone, calib)
            except ConfigError as exc:
                self.problem("config_errors", str(exc))
                self._pipeline = None
                return
            if size_changed and any(len(c.history) for c in self._cams.values()):
                self.reset(f"sensor size is now {calib.width}x{calib.height}", "size")
        self.log.info(f"calibration {calib.width}x{calib.height}, f = {calib.focal:.2f} px, "
                      f"b = {calib.baseline:.4f} m")

    @property
    def calibration(self):
        return self._calibration

    def streams_passed(self, t_d: int) -> bool:
        """Whether both streams have data up to ``t_d`` (ROS time): what a waiting request waits for."""
        marks = [c.watermark_ns for c in self._cams.values()]
        return all(m is not None and m >= t_d for m in marks)

    def add_hint_image(self, disparity, t_z: int, encoding: str = "") -> None:
        """A LiDAR hint image (H, W disparity, 0 = none) taken at ``t_z`` (ROS time)."""
        if disparity.ndim != 2:
            self.problem("bad_hints", f"hint image skipped: encoding {encoding} is not single-channel")
            return
        calib = self._calibration
        if calib is not None and disparity.shape != (calib.height, calib.width):
            self.problem("resolution_mismatch", f"hint image is {disparity.shape[1]}x{disparity.shape[0]} but the "
                                                f"camera info says {calib.width}x{calib.height}; skipped")
            return
        bad = ~np.isfinite(disparity) | (disparity < 0)
        if bad.any():
            self.problem("non_finite_hints", f"hint image has {int(bad.sum())} NaN/inf/negative pixels; "
                                             "treated as no hint")
            disparity = np.where(bad, 0, disparity)
        self.add_scan(HintMap(disparity=disparity.astype(np.float32), t_z=int(t_z)))

    def add_scan(self, hints: HintMap) -> None:
        """A LiDAR scan as a hint map (``t_z`` in ROS time)."""
        with self._state:
            if self._last_scan_t is not None and hints.t_z < self._last_scan_t - self.config.time_jump_threshold_ns:
                self._scans.clear()
                self.problem("scan_time_resets", f"LiDAR scan time jumped back by "
                                                 f"{(self._last_scan_t - hints.t_z) / 1e9:.3f} s; scans cleared")
            self._last_scan_t = hints.t_z
            self._scans.add(hints)
        self.counters.add("scans")
        self._data_arrived()
        if self.config.serve_on_scan:
            self.request(hints.t_z, "scan")

    # ------------------------------------------------------------------------------------------- requests
    def request(self, t_d: int, source: str) -> None:
        """Ask for a disparity at ``t_d`` (ROS time); served by the inference thread once its data are there."""
        with self._cv:
            old = self._requests.push(Request(int(t_d), source, time.monotonic()))
            self.counters.add(f"requests_{source}")
            self._cv.notify_all()
        if old is not None:
            self._count_refusal(self._evicted(old))

    def _evicted(self, request: Request) -> Refusal:
        """Why a request pushed out of the full queue was not served: what it was still waiting for, or — only
        when its data were all there — that inference cannot keep up."""
        with self._state:
            refusal = self._check(request.t_d)
            if refusal is not None:
                return refusal
            lead = request.t_d - min(c.watermark_ns for c in self._cams.values())
            need_scan = self._needs_scan() and self.config.scan_wait_ms > 0
            no_scan = need_scan and (self._last_scan_t is None or self._last_scan_t < request.t_d)
        if lead > 0:
            slow = [c.side for c in self._cams.values() if c.watermark_ns < request.t_d]
            return Refusal(request.t_d, "waiting_for_events", f"still waiting for events: the {' and '.join(slow)} "
                           f"stream{'s' if len(slow) > 1 else ''} had not passed t_d ({lead / 1e6:.1f} ms behind) "
                           "when newer requests filled the queue")
        if no_scan:
            return Refusal(request.t_d, "waiting_for_scan", "still waiting for a LiDAR scan at or after t_d when "
                                                            "newer requests filled the queue")
        return Refusal(request.t_d, "queue_full", "request queue full: inference cannot keep up with the request rate")

    def _needs_scan(self) -> bool:
        return self._plan.method != "none" and self._scans_expected

    def _count_refusal(self, refusal: Refusal, log: bool = True) -> None:
        self.counters.add("requests_refused")
        text = f"request t_d = {refusal.t_d / 1e9:.6f} s not served: {refusal.reason}"
        if log:
            self.problem(f"refused_{refusal.key}", text)
        else:
            self.counters.add(f"refused_{refusal.key}")
            self.problem.reasons[f"refused_{refusal.key}"] = text

    def _data_arrived(self) -> None:
        """Wake the worker when a request waits for data (not otherwise: batches arrive at kHz rates)."""
        if len(self._requests):
            with self._cv:
                self._cv.notify_all()

    def _next_request(self):
        """The next request to act on (``request_queue.Decision``), waiting for one at most 0.1 s (None).

        Reads the watermarks without ``_state`` (lock order: _state before _cv); a stale value only delays or
        hastens a request's wait, and serving checks everything again under ``_state``."""
        need_scan = self._needs_scan()
        with self._cv:
            marks = [c.watermark_ns for c in self._cams.values()]
            decision = self._requests.next(time.monotonic(), marks, self._last_scan_t, need_scan)
            if decision.request is None:
                self._cv.wait(timeout=min(0.1, decision.wait_s) if len(self._requests) else 0.1)
                return None
            return decision

    def _work(self) -> None:
        # Lower this thread's scheduling priority before the warm-up starts the work-sharing helper thread
        # (levstereo_core.worksharing; threads inherit it): when CPU is short, packets are ingested first and
        # requests wait, never the other way round.
        if self.config.inference_nice > 0 and hasattr(os, "setpriority"):
            try:
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), int(self.config.inference_nice))
            except OSError as exc:
                self.log.warning(f"could not lower the inference thread's priority: {exc}")
        if self.config.warm_up:
            self.warm_up()
        self._ready.set()
        self.log.info("ready to serve requests")
        while not self._stop.is_set():
            self._prepare_backbone()
            decision = self._next_request()
            if decision is None:
                continue
            request = decision.request
            try:
                outcome = self.serve(request.t_d, request.source, request.arrival)
                if isinstance(outcome, Served) and self._publish is not None:
                    self._publish(outcome.result, outcome.calibration, outcome.t_d)
                    self._served(outcome, request.arrival)
            except Exception as exc:  # one bad request must never stop the service
                if self.stopping:
                    break  # shutting down: the publishers are gone
                self.counters.add("inference_errors")
                self.problem.reasons["inference_errors"] = f"request t_d = {request.t_d} failed: {exc!r}"
                self.log.error(self.problem.reasons["inference_errors"])

    def warm_up(self) -> None:
        self._timed(lambda: warm_up_kernels(self._plan, self._backbone), "warm-up done",
                    "warm-up failed (requests will compile on first use)")

    def _prepare_backbone(self) -> None:
        """Let the backbone get ready for the calibrated size before the first request needs it (lite with
        ``compile`` compiles its network here); on the inference thread, once per backbone and size."""
        calib, backbone = self._calibration, self._backbone
        prepare = getattr(backbone, "prepare", None)
        if calib is None or prepare is None or self._prepared == (backbone, calib.height, calib.width):
            return
        self._prepared = (backbone, calib.height, calib.width)
        size = f"{calib.width}x{calib.height}"
        self._timed(lambda: prepare(calib.height, calib.width), f"backbone prepared for {size}",
                    f"preparing the backbone for {size} failed")

    def _timed(self, run: Callable[[], object], done: str, failed: str) -> None:
        """``run()``, then an info line ``done in S s``, or a warning ``failed: error`` (serving goes on)."""
        t0 = time.perf_counter()
        try:
            run()
        except Exception as exc:
            self.log.warning(f"{failed}: {exc!r}")
            return
        self.log.info(f"{done} in {time.perf_counter() - t0:.2f} s")

    # ------------------------------------------------------------------------------------------- serving
    def _check(self, t_d: int) -> Refusal | None:
        """Why a request at ``t_d`` cannot be served from the data there (None: it can). Under ``_state``."""
        if self._pipeline is None:
            missing = [s for s, c in self._cams.items() if c.model is None]
            if self._calibration is not None:
                return Refusal(t_d, "config_error", self.problem.reasons.get("config_errors", "no pipeline"))
            return Refusal(t_d, "no_calibration", "no camera info yet" + (f" ({', '.join(missing)})" if missing
                                                                          else " pair that fits"))
        empty = [s for s, c in self._cams.items() if len(c.history) == 0]
        if empty:
            counts = ", ".join(f"{s} {len(c.history)}" for s, c in self._cams.items())
            return Refusal(t_d, "no_events", f"no events yet on {' and '.join(empty)} ({counts})")
        lead = t_d - min(c.watermark_ns for c in self._cams.values())
        if lead > self.config.max_lead_ms * 1e6:
            return Refusal(t_d, "future", f"t_d is {lead / 1e6:.1f} ms ahead of the newest packet (more than "
                                          f"max_lead_ms {self.config.max_lead_ms:g})")
        if not self._sync.is_locked:  # events stored, but no packet paired its stamp with an event yet
            return Refusal(t_d, "no_clock_sync", "no clock sync yet: no packet with events has been paired with its "
                                                 "stamp")
        oldest = max(c.history.span()[0] for c in self._cams.values())
        t_d_sensor = int(self._sync.to_sensor(t_d))
        if t_d_sensor <= oldest:
            return Refusal(t_d, "before_history", f"t_d is {(oldest - t_d_sensor) / 1e6:.1f} ms before the oldest "
                                                  "event kept (history start)")
        return None

    def serve(self, t_d: int, source: str = "direct", arrival: float | None = None) -> Served | Refusal:
        """Serve one request now with the data there: a :class:`Served` result or a :class:`Refusal` (counted
        and logged). ``arrival`` (monotonic s) is when it was asked for, for the latency statistics."""
        with self._state:
            refusal = self._check(t_d)
            if refusal is not None:
                self._count_refusal(refusal)
                return refusal
            pipeline, calib = self._pipeline, self._calibration
            t0 = time.perf_counter()
            # histories and the pipeline work in sensor time; t_d and t_z arrive in ROS time
            t_d_sensor = int(self._sync.to_sensor(t_d))
            # views; the history never overwrites a slice that is still referenced
            left = window_from_history(self._cams["left"].history, t_d_sensor, pipeline.config)
            right = window_from_history(self._cams["right"].history, t_d_sensor, pipeline.config)
            window_ms = (time.perf_counter() - t0) * 1e3
            scan = self._scans.latest_at(t_d)
            hints = None if scan is None else HintMap(disparity=scan.disparity,
                                                      t_z=int(self._sync.to_sensor(scan.t_z)))
        try:
            result = pipeline.run(left, right, hints, t_d_sensor)
        except RequestRejected as exc:
            refusal = Refusal(t_d, exc.key, str(exc))
            self._count_refusal(refusal)
            return refusal
        self.inference_ms.add((time.perf_counter() - t0) * 1e3)
        self._add_stage_times({"window": window_ms, **result.timings_ms})
        if result.fallback_reason:
            self.problem("fallbacks", f"t_d = {t_d / 1e9:.6f} s served without LiDAR ({result.method_requested} "
                                      f"→ none): {result.fallback_reason}")
            self.counters.add(f"fallbacks_{result.fallback_key or 'other'}")
        served = Served(result, calib, t_d, source)
        if self._publish is None or arrival is None:
            self._served(served, arrival)
        return served

    def _add_stage_times(self, timings_ms: dict[str, float]) -> None:
        for stage, ms in timings_ms.items():
            if stage != "total":
                self.stage_ms.setdefault(stage, RollingStats()).add(ms)

    def _served(self, served: Served, arrival: float | None) -> None:
        self.counters.add("requests_served")
        if arrival is not None:
            self.latency_ms.add((time.monotonic() - arrival) * 1e3)
        self.lag_ms.add((self._now_ns() - served.t_d) / 1e6)
        r = served.result
        self._last_served = {"t_d": served.t_d, "method": r.method_applied, "requested": r.method_requested,
                             "scan_age_ns": r.scan_age_ns, "events": (r.events_left, r.events_right),
                             "source": served.source}

    # ------------------------------------------------------------------------------------------- diagnostics
    def diagnostics(self) -> DiagnosticsReport:
        """Rates since the last report, history state, timings, every counter, and each problem counted since
        the last report with its newest reason."""
        now_wall = time.monotonic()
        elapsed = max(1e-6, now_wall - self._diag_wall)
        self._diag_wall = now_wall
        counters = self.counters.snapshot()
        values: list[tuple[str, str]] = []
        with self._state:
            for side, cam in self._cams.items():
                h = cam.history
                counts = history_counts(h)
                bounds = h.span()
                span = (bounds[1] - bounds[0]) / 1e9 if bounds else 0.0
                values += [(f"event_rate_{side}_ev_per_s", f"{cam.events_since / elapsed:.0f}"),
                           (f"packet_rate_{side}_hz", f"{cam.packets_since / elapsed:.1f}"),
                           (f"history_events_{side}", str(len(h))),
                           (f"history_span_{side}_s", f"{span:.3f}"),
                           (f"late_events_dropped_{side}", str(counts["dropped"])),
                           (f"late_events_inserted_{side}", str(counts["late"])),
                           (f"evicted_events_{side}", str(counts["evicted"]))]
                cam.events_since = cam.packets_since = 0
            scan = self._scans.latest_at(2**62) if len(self._scans) else None
            plan = self._plan
        scan_age = (self._now_ns() - scan.t_z) / 1e6 if scan is not None else float("nan")
        for name, stats in (("request_latency_ms", self.latency_ms), ("inference_ms", self.inference_ms),
                            ("request_lag_ms", self.lag_ms)):
            last, p50, p99 = stats.summary()
            values += [(f"{name}_last", f"{last:.1f}"), (f"{name}_p50", f"{p50:.1f}"), (f"{name}_p99", f"{p99:.1f}")]
        for stage, stats in list(self.stage_ms.items()):
            _, p50, p99 = stats.summary()
            values += [(f"stage_{stage}_ms_p50", f"{p50:.1f}"), (f"stage_{stage}_ms_p99", f"{p99:.1f}")]
        values.append(("scan_age_ms", f"{scan_age:.1f}"))
        values += [("fusion_method", plan.method), ("fusion_representation", plan.fusion.representation),
                   ("backbone", plan.backbone)]
        if self._last_served:
            age = self._last_served["scan_age_ns"]
            values += [("last_method_applied", self._last_served["method"]),
                       ("last_method_requested", self._last_served["requested"]),
                       ("last_scan_age_ms", "nan" if age is None else f"{age / 1e6:.1f}")]
        for key in sorted(counters):
            values.append((key, str(counters[key])))
        # every problem counted since the last report (each key problem() counts, resets, errors), with its reason
        reasons = dict(self.problem.reasons)
        problems = []
        for key in sorted(set(reasons) | {"requests_refused", "time_resets", "inference_errors", "bad_clouds"}):
            if counters.get(key, 0) > self._last_counts.get(key, 0):
                problems.append(key)
                if key in reasons:
                    values.append((f"reason_{key}", reasons[key]))
        self._last_counts = counters
        warn = bool(problems)
        if not self.ready:
            problems.insert(0, "warming up")
        message = ("problems since last report: " + ", ".join(problems)) if problems else "serving"
        return DiagnosticsReport(warn, message, values)
