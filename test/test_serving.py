"""The serving core without ROS (levstereo_core.serving.FusionServer): refusals with their real cause, the one reset
policy, plan swaps, the request queue's honest "cannot keep up", diagnostics counters, and the threads end to end.

Packets are ``PacketFields`` here (``parse_packet`` is the identity): the server never sees a ROS
message, only what a node converted."""
from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from levstereo_core.backbones import make_backbone
from levstereo_core.lidar.calibration import StereoCalibration
from levstereo_core.events.codecs import make_encoder
from levstereo_core.events import Events
from levstereo_core.lidar.geometry import HintMap
from levstereo_core.pipeline import FusionConfig
from levstereo_core.plan import resolve_plan
from levstereo_core.serving import RESET_SCOPES, FusionServer, Refusal, Served, ServerConfig
from levstereo_core.serving import PacketFields as Fields  # what a node hands on

W, H, F, B = 64, 48, 50.0, 0.5
PACKET_NS = 5_000_000
T0 = 10_000_000_000


def _info():
    k = [F, 0.0, W / 2, 0.0, F, H / 2, 0.0, 0.0, 1.0]
    return SimpleNamespace(k=k, d=[], r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                           p=[F, 0.0, W / 2, 0.0, 0.0, F, H / 2, 0.0, 0.0, 0.0, 1.0, 0.0], width=W, height=H,
                           distortion_model="plumb_bob")


class Feed:
    """Mono packets of random events for both cameras, stamped with their first event's time."""

    def __init__(self, seed=3):
        self.rng = np.random.default_rng(seed)
        self.enc = {s: make_encoder("mono", W, H) for s in ("left", "right")}
        self.seq = {"left": 0, "right": 0}

    def packet(self, side, t0, n=400):
        t = np.sort(self.rng.integers(t0, t0 + PACKET_NS, n))
        ev = Events(x=self.rng.integers(0, W, n), y=self.rng.integers(0, H, n), t=t, p=self.rng.integers(0, 2, n))
        payload, time_base = self.enc[side].encode_packet(ev)
        self.seq[side] += 1
        return Fields(int(t[0]), side, "mono", W, H, self.seq[side], int(time_base),
                      np.frombuffer(bytes(payload), np.uint8))

    def play(self, server, start, count):
        for k in range(count):
            for side in ("left", "right"):
                server.ingest(side, [self.packet(side, start + k * PACKET_NS)])


def _server(method="none", published=None, **cfg) -> FusionServer:
    plan = resolve_plan(FusionConfig(method=method, num_events=3000), backbone="classical")
    backbone = make_backbone("classical", max_disparity=16)
    publish = None if published is None else (lambda result, calib, t_d: published.append((t_d, result)))
    config = ServerConfig(**{"warm_up": False, "warn_period_s": 0.0, **cfg})
    return FusionServer(config, plan, backbone, parse_packet=lambda raw: raw, publish=publish,
                        now_ns=lambda: T0 + 10**9)


def _calibrate(server):
    for side in ("left", "right"):
        server.camera_info(side, _info())
    server.set_calibration(StereoCalibration.from_focal_baseline(W, H, F, B, cx=W / 2, cy=H / 2))


def test_each_refusal_names_its_real_cause():
    server = _server()
    out = server.serve(T0)
    assert isinstance(out, Refusal) and out.key == "no_calibration" and "no camera info yet (left, right)" in out.reason
    _calibrate(server)
    out = server.serve(T0)
    assert out.key == "no_events" and "no events yet on left and right" in out.reason
    feed = Feed()
    for k in range(4):
        server.ingest("left", [feed.packet("left", T0 + k * PACKET_NS)])
    out = server.serve(T0 + 10 * PACKET_NS)
    assert out.key == "no_events" and "no events yet on right (left " in out.reason
    feed.play(server, T0, 8)
    assert server.serve(T0 + 60 * 10**9).key == "future"
    out = server.serve(T0 - 10**9)
    assert out.key == "before_history" and "before the oldest event kept" in out.reason
    served = server.serve(T0 + 6 * PACKET_NS)
    assert isinstance(served, Served) and served.result.disparity.shape == (H, W)
    counters = server.counters.snapshot()
    for key in ("refused_no_calibration", "refused_no_events", "refused_future", "refused_before_history"):
        assert counters[key] >= 1, key
    assert counters["requests_refused"] == 5 and counters["requests_served"] == 1
    values = dict(server.diagnostics().values)
    assert "no events yet on right" in values["reason_refused_no_events"] and values["fusion_method"] == "none"


def test_the_inference_time_is_broken_into_its_stages():
    """Diagnostics and the closing summary say where a request's inference time went: slicing the histories, then
    each stage of the pipeline in its order."""
    server = _server()
    _calibrate(server)
    Feed().play(server, T0, 8)
    assert isinstance(server.serve(T0 + 6 * PACKET_NS), Served)
    values = dict(server.diagnostics().values)
    stages = [k[len("stage_"):-len("_ms_p50")] for k in values if k.startswith("stage_") and k.endswith("_ms_p50")]
    assert stages == ["window", "bth", "stack", "vsh", "concentration", "backbone"]
    assert all(f"stage_{stage}_ms_p99" in values for stage in stages)
    assert float(values["stage_backbone_ms_p50"]) > 0
    # the stages are parts of the inference time (each value rounded to 0.1 ms)
    assert sum(float(values[f"stage_{stage}_ms_p50"]) for stage in stages) <= float(values["inference_ms_p50"]) + 0.4
    assert "; inference stages p50 (ms): window " in server.close()


def test_the_node_benchmarks_read_the_counts_of_the_shutdown_summary():
    """benchmarks.nodes.summary_count reads what the node benchmarks report (served, fallbacks, hint images) from
    the summary the server writes at shutdown."""
    from benchmarks.nodes import summary_count

    server = _server()
    _calibrate(server)
    Feed().play(server, T0, 8)
    assert isinstance(server.serve(T0 + 6 * PACKET_NS), Served)
    summary = server.close()
    assert (summary_count(summary, "served"), summary_count(summary, "fallbacks")) == (1, 0)
    assert summary_count(summary, "scans") == 0 and summary_count(summary, "packets lost") == 0
    assert summary_count(summary, "no such count") == -1


def test_a_full_queue_blames_inference_only_when_the_data_were_there():
    """Without data the requests that are pushed out of the queue were waiting for the data: that is the reason,
    not "inference cannot keep up" (the worker is not running here, so requests pile up)."""
    server = _server(request_queue=1)
    server.request(T0, "timer")
    server.request(T0 + 1, "timer")  # pushes the first out: no camera info yet
    assert "refused_queue_full" not in server.counters.snapshot()
    assert server.counters.get("refused_no_calibration") == 1
    _calibrate(server)
    server.request(T0 + 2, "timer")
    assert server.counters.get("refused_no_events") == 1
    feed = Feed()
    feed.play(server, T0, 8)
    server.request(T0 + 100 * PACKET_NS, "timer")  # evicts T0 + 2 (before the history)
    assert server.counters.get("refused_before_history") == 1
    server.request(T0 + 101 * PACKET_NS, "timer")  # evicts T0 + 100 packets: the streams have not passed it yet
    assert server.counters.get("refused_waiting_for_events") == 1
    assert "left and right streams had not passed t_d" in server.problem.reasons["refused_waiting_for_events"]
    feed.play(server, T0 + 8 * PACKET_NS, 100)
    server.request(T0 + 102 * PACKET_NS, "timer")  # evicts one whose data are all there: inference is behind
    assert server.counters.get("refused_queue_full") == 1
    assert "inference cannot keep up" in server.problem.reasons["refused_queue_full"]


def test_one_reset_policy():
    assert set(RESET_SCOPES) == {"stream", "clock", "size", "sensor_time", "history"}
    server = _server()
    _calibrate(server)
    feed = Feed()
    feed.play(server, T0, 10)
    server.add_scan(HintMap(np.zeros((H, W), np.float32), T0 + PACKET_NS))
    server.request(T0 + 60 * 10**9, "topic")  # pending while the reset comes
    # the left stream's stamps jump back by 5 s: both histories, scans and pending requests start over
    feed.enc["left"].reset()
    server.ingest("left", [feed.packet("left", T0 - 5 * 10**9)])
    c = server.counters.snapshot()
    assert c["time_resets"] == 1 and c["refused_reset"] == 1
    assert len(server._cams["right"].history) == 0 and len(server._cams["left"].history) > 0
    assert len(server._scans) == 0 and len(server._requests) == 0
    assert "packet stamp jumped back" in server.problem.reasons["time_resets"]
    # a history that saw its own events go back keeps them; the other one starts over
    server2 = _server()
    _calibrate(server2)
    feed2 = Feed()
    feed2.play(server2, T0, 10)
    cam = server2._cams["left"]
    server2.reset("test", "history", keep=cam)
    assert len(cam.history) > 0 and len(server2._cams["right"].history) == 0


def test_a_plan_swap_applies_from_the_next_request():
    server = _server("none")
    _calibrate(server)
    Feed().play(server, T0, 10)
    first = server.serve(T0 + 9 * PACKET_NS)
    assert first.result.method_requested == "none"
    plan = resolve_plan(FusionConfig(method="vsh", num_events=3000), backbone="classical")
    server.set_plan(plan, server.backbone)
    served = server.serve(T0 + 9 * PACKET_NS)
    assert served.result.method_requested == "vsh" and served.result.fallback_key == "no_scan"
    assert server.counters.get("fallbacks_no_scan") == 1
    assert dict(server.diagnostics().values)["fusion_method"] == "vsh"


def test_threads_serve_requests_and_publish():
    published = []
    server = _server("none", published=published, warm_up=True)
    server.start()
    try:
        deadline = time.monotonic() + 120
        while not server.ready:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        _calibrate(server)
        feed = Feed()
        for k in range(10):
            for side in ("left", "right"):
                server.packet(side, feed.packet(side, T0 + k * PACKET_NS))
        server.request(T0 + 8 * PACKET_NS, "topic")
        while not published:
            assert time.monotonic() < deadline, server.counters.snapshot()
            time.sleep(0.02)
        t_d, result = published[0]
        assert t_d == T0 + 8 * PACKET_NS and result.disparity.shape == (H, W)
        assert server.counters.get("packets_left") == 10 and server.counters.get("requests_served") == 1
    finally:
        summary = server.close()
    assert "served 1 requests" in summary
    assert not any(t.is_alive() for t in threading.enumerate() if t.name in ("inference", "ingest"))


@pytest.mark.parametrize("coalesce_ms", [0.0, 200.0])
def test_the_ingest_thread_decodes_packets_that_arrive_together_in_one_batch(coalesce_ms):
    """Woken by a packet, the ingest thread waits ingest_coalesce_ms for more and decodes them together (fewer,
    larger batches: less interpreter time per packet); with 0 it takes each packet as it comes."""
    server = _server("none", ingest_coalesce_ms=coalesce_ms)
    batches = []
    ingest = server.ingest
    server.ingest = lambda side, raws: (batches.append((side, len(raws))), ingest(side, raws))
    server.start()
    try:
        _calibrate(server)
        feed = Feed()
        server.packet("left", feed.packet("left", T0))
        time.sleep(0.05)  # the thread has woken by now: without coalescing it has taken the first packet alone
        for k in range(1, 4):
            server.packet("left", feed.packet("left", T0 + k * PACKET_NS))
        deadline = time.monotonic() + 30
        while server.counters.get("packets_left") < 4:
            assert time.monotonic() < deadline, batches
            time.sleep(0.01)
    finally:
        server.close()
    if coalesce_ms:
        assert batches == [("left", 4)]
    else:
        assert batches[0] == ("left", 1) and sum(n for _, n in batches) == 4


def test_the_backbone_is_prepared_once_per_size_on_the_inference_thread():
    prepared = []

    class PreparedClassical:
        def __init__(self):
            self.inner = make_backbone("classical", max_disparity=16)

        def predict(self, *args):
            return self.inner.predict(*args)

        def prepare(self, height, width):
            prepared.append((threading.current_thread().name, height, width))

    server = _server("none")
    server.set_plan(server._plan, PreparedClassical())
    server.start()
    try:
        _calibrate(server)
        deadline = time.monotonic() + 60
        while not prepared:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        time.sleep(0.3)  # more turns of the inference loop: no second preparation
    finally:
        server.close()
    assert prepared == [("inference", H, W)]


def test_bad_packets_and_hint_images_are_counted_never_raised():
    server = _server()
    _calibrate(server)
    bad = Fields(T0, "left", "libcaer", W, H, 1, 0, np.zeros(16, np.uint8))
    server.ingest("left", [bad])
    assert server.counters.get("unknown_encoding") == 1

    def broken(raw):
        raise ValueError("not an EventPacket")

    server._parse = broken
    server.ingest("right", [b"junk"])
    assert server.counters.get("malformed_messages") == 1
    server.add_hint_image(np.zeros((H, W, 3), np.float32), T0, "rgb8")
    server.add_hint_image(np.zeros((H + 1, W), np.float32), T0)
    hints = np.zeros((H, W), np.float32)
    hints[0, 0] = np.nan
    server.add_hint_image(hints, T0)
    c = server.counters.snapshot()
    assert c["bad_hints"] == 1 and c["resolution_mismatch"] == 1 and c["non_finite_hints"] == 1 and c["scans"] == 1


@pytest.mark.parametrize("cause", sorted(RESET_SCOPES))
def test_every_reset_cause_clears_the_time_state(cause):
    server = _server()
    _calibrate(server)
    Feed().play(server, T0, 4)
    server.reset("test", cause)
    assert all(c.watermark_ns is None and len(c.history) == 0 for c in server._cams.values())
