"""Sustained load on fusion_node (issue 8): two event streams at a high rate for a long time, in real time.

``python -m benchmarks.nodes_load_ros [--duration 60] [--rate 20e6] [-p NAME=VALUE ...]`` prints one JSON
object; ``levstereo bench nodes`` runs it through :mod:`benchmarks.nodes_load` (in a process
of its own).

The scene is the node benchmarks' (:mod:`benchmarks.nodes_ros`): a random-dot slanted plane at 640×480 seen
by both cameras, published as 1 ms ``mono`` packets stamped with the wall clock (a live driver), plus 10 Hz hint
images, into a fusion_node with default parameters (``bth``, 10 Hz timer at t_d = now, best-effort streams).
Measured from outside the node, as a user would:

- request lag: receipt time of each DisparityImage − its t_d (p50 / p99, and medians of the first and last
  third: a lag that grows means the node falls behind);
- packets: published per camera; received (the node's ``packets_*`` counters); lost in transport (``seq_gaps``
  − ``seq_gaps_filled``); dropped inside the node (``inbox_overflow``: the ingest thread was behind);
- requests: made by the node's timer (against ``rate_hz`` × duration), served, refused (by reason, from the
  node's log);
- memory: fusion_node's RSS (sampled every 0.2 s) at one third, at the end and its peak, against the bound
  the configuration sets on top of the RSS of a node that has served requests at this resolution (a 3 s warm
  phase at 0.5 Mev/s, histories nearly empty): both histories (``history.capacity × (1 + headroom)`` slots of
  13 bytes per camera) twice — a history compacting while a request holds its slice moves to a fresh buffer —,
  the queues (``event_queue_depth`` + ``inbox_capacity`` packets per camera), the ingest thread's batches
  (``ingest_batch`` packets per camera, raw and decoded) and two Fast DDS shared-memory segments (the
  publisher's, read, and the node's own). Not in the bound: the allocator's slack (freed memory it keeps).
- the diagnostics timer runs on the node's executor, which a packet flood delays: counts are read from a
  report taken once the node has caught up (two successive reports with the same packet counts).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.nodes_ros import PacketTemplate, prepare_run
from benchmarks.random_dots import H, W, hint_image, random_dot_events
from benchmarks.launch import NodeProcess, Peer

EVENT_BYTES = 13  # one history slot: x, y uint16, t int64, p int8
MONO_BYTES = 8  # one mono event word
TEMPLATES = 50  # distinct packets per camera, re-based in time
WARM_RATE = 500_000  # events/s per camera in the warm phase
SHM_SEGMENT_BYTES = 64 * 2**20  # config/fastdds_shm.xml


def _node_parameter_defaults() -> dict:
    from levstereo_core.events.history import HistoryConfig
    from levstereo_core.serving import ServerConfig
    from levstereo_ros.fusion_node import FusionNodeConfig

    h, n, s = HistoryConfig(), FusionNodeConfig(), ServerConfig()
    return {"history.capacity": h.capacity, "history.headroom": h.headroom, "inbox_capacity": s.inbox_capacity,
            "event_queue_depth": n.event_queue_depth, "ingest_batch": s.ingest_batch}


def _timer_default() -> float:
    from levstereo_ros.fusion_node import FusionNodeConfig

    return FusionNodeConfig().rate_hz


def memory_bound_bytes(params: dict, events_per_packet: int) -> dict:
    """What the configuration lets fusion_node hold beyond the memory of a node serving requests (bytes, by
    part). Not counted: the allocator's slack (freed memory it keeps for reuse)."""
    p = {**_node_parameter_defaults(), **params}
    packet_bytes = events_per_packet * MONO_BYTES
    history = 2 * int(p["history.capacity"] * (1 + p["history.headroom"])) * EVENT_BYTES
    # a history compacting while a request still holds its slice moves to a fresh buffer and leaves the old
    # one to the slice (levstereo_core.events.history): two buffers per camera at the most, the second one transient
    queues = 2 * (int(p["inbox_capacity"]) + int(p["event_queue_depth"])) * packet_bytes
    # the ingest thread takes up to ingest_batch packets per camera off the inbox and decodes them (decoded
    # events, then the run's concatenation) before they enter the history
    batches = 2 * int(p["ingest_batch"]) * (packet_bytes + 2 * events_per_packet * EVENT_BYTES)
    # shared memory mapped by the node: the publisher's segment it reads, its own it writes results into
    return {"histories": history, "history_fresh_buffers": history, "queues": queues, "ingest_batches": batches,
            "transport": 2 * SHM_SEGMENT_BYTES}


def _refusals(log: str) -> dict:
    """Refused requests by reason (the node's throttled warnings say how many were suppressed)."""
    out: dict[str, int] = {}
    for m in re.finditer(r"not served: ([^\n]*?)(?: \((\d+) similar suppressed\))?\n", log):
        reason = re.sub(r"[\d.]+ ms", "N ms", m.group(1))
        reason = re.sub(r"\(left \d+, right \d+\)", "(left N, right N)", reason)
        out[reason] = out.get(reason, 0) + 1 + int(m.group(2) or 0)
    return out


def bench_load(duration_s: float, rate: float, log_dir: Path, domain: int, params: dict | None = None,
               packet_ms: int = 1, warm_s: float = 3.0) -> dict:
    """Run the benchmark once (a fusion_node process in ``domain``, its log under ``log_dir``); the results."""
    import psutil
    from diagnostic_msgs.msg import DiagnosticArray
    from event_camera_msgs.msg import EventPacket
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from stereo_msgs.msg import DisparityImage

    from levstereo_core.lidar.calibration import StereoCalibration
    from levstereo_core.events.codecs import make_encoder
    from levstereo_core.events import Events
    from levstereo_ros import qos
    from benchmarks.random_dots import B, F
    from levstereo_ros.conversions import array_to_image, make_camera_info, stamp_to_ns

    params = {"fusion.method": "bth", **(params or {})}
    per_packet = int(round(rate * packet_ms / 1000))
    packet_ns = packet_ms * 1_000_000
    rng = np.random.default_rng(2)
    peer = Peer(domain, "bench_load")
    lags: list[tuple[float, float]] = []  # (monotonic receipt time, lag ms)

    def on_disparity(msg):
        lags.append((time.monotonic(), (time.time_ns() - stamp_to_ns(msg.header.stamp)) / 1e6))

    reports: list[dict] = []  # every diagnostics report of the node, in arrival order

    def on_diag(msg):
        for st in msg.status:
            if st.name.startswith("fusion_load:"):
                reports.append({v.key: v.value for v in st.values})

    def settled_report(timeout_s: float = 20.0) -> dict:
        """A report after the node has caught up: its diagnostics timer runs on the executor, which a packet
        flood delays, and the inbox may still be draining — wait for two successive reports with the same
        packet counts."""
        n0 = len(reports)
        deadline = time.monotonic() + timeout_s
        key = lambda r: (r.get("packets_left"), r.get("packets_right"))  # noqa: E731
        while time.monotonic() < deadline:
            new = reports[n0:]
            if len(new) >= 2 and key(new[-1]) == key(new[-2]):
                return dict(new[-1])
            time.sleep(0.1)
        return dict(reports[-1]) if reports else {}

    rel = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
    peer.node.create_subscription(DisparityImage, "/disparity", on_disparity, rel)
    peer.node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, rel)
    pubs = {s: peer.publisher(EventPacket, f"/events/{s}", qos.stream_publisher_qos(qos.EVENT_QUEUE_DEPTH))
            for s in ("left", "right")}
    hints = peer.publisher(Image, "/lidar/hints", qos.result_qos(5))
    calib = StereoCalibration.from_focal_baseline(W, H, F, B)
    for side in ("left", "right"):
        pub = peer.publisher(CameraInfo, f"/camera/{side}/camera_info", qos.result_qos(5))
        info = make_camera_info(calib, side, frame_id=f"camera_{side}")
        peer.repeat(pub, lambda m=info: m, 0.2)
    def make_templates(n_events: int) -> dict:
        out: dict[str, list] = {"left": [], "right": []}
        enc = {s: make_encoder("mono", W, H) for s in out}
        for _ in range(TEMPLATES):
            left, right = random_dot_events(rng, int(n_events * 1.15) + 16, 0, packet_ns)
            for side, ev in (("left", left[:n_events]), ("right", right[:n_events])):
                ev = Events(x=ev.x, y=ev.y, t=ev.t - ev.t[0], p=ev.p)  # mono: t = time_base + dt
                out[side].append(PacketTemplate(enc[side].encode(ev)))
        return out

    load_templates = make_templates(per_packet)
    warm_templates = make_templates(max(1, int(round(WARM_RATE * packet_ms / 1000))))
    node = NodeProcess("fusion_node", domain, log_dir, node_name="fusion_load", params=params)
    proc = psutil.Process(node.proc.pid)
    rss: list[tuple[float, int]] = []
    offset = 77_000_000_000  # ROS time = sensor time + offset
    seq = [0]
    behind = [0]

    def stream(templates: dict, seconds: float, t0: float, sample_rss: bool) -> None:
        """Publish in real time for ``seconds``: packet k's window ends k packets after the start."""
        start, wall0 = time.monotonic(), time.time_ns()
        k = 0
        next_hint = next_rss = 0.0
        while True:
            elapsed = time.monotonic() - start
            if elapsed >= seconds:
                break
            due = int(elapsed * 1000 / packet_ms)
            behind[0] = max(behind[0], due - k)
            while k <= due:  # the packets whose window is over (a live driver publishes at the window's end)
                stamp = wall0 + k * packet_ns
                for side in ("left", "right"):
                    pubs[side].publish(templates[side][k % TEMPLATES].packet(stamp, seq[0], stamp - offset))
                k += 1
                seq[0] += 1
            if elapsed >= next_hint:
                hints.publish(array_to_image(hint_image(rng), stamp_ns=wall0 + due * packet_ns))
                next_hint += 0.1
            if sample_rss and elapsed >= next_rss:
                try:
                    rss.append((time.monotonic() - t0, proc.memory_info().rss))
                except psutil.Error:
                    pass
                next_rss += 0.2
            time.sleep(0.0002)

    try:
        node.wait_for_log("ready to serve", 300)
        node.wait_for_log(f"calibration {W}x{H}", 60)
        for pub in pubs.values():
            peer.wait_for_subscribers(pub, 1)
        rss_idle = proc.memory_info().rss
        # warm phase at a low rate: requests at full resolution have run (their working memory is in the
        # baseline) while the histories hold few events
        stream(warm_templates, warm_s, time.monotonic(), False)
        peer.wait_for(lambda: len(lags) >= 2, 60, "disparities in the warm phase")
        rss_serving = proc.memory_info().rss
        served_warm = len(lags)
        at_start = settled_report()  # the load's counts start from it
        log_at_start = len(node.log)
        behind[0] = 0
        start = time.monotonic()
        cpu0 = sum(proc.cpu_times()[:2])
        seq0 = seq[0]
        stream(load_templates, duration_s, start, True)
        published = seq[0] - seq0
        cpu = (sum(proc.cpu_times()[:2]) - cpu0) / (time.monotonic() - start)
        final = settled_report()
        node.assert_clean_exit()
    finally:
        if node.running():
            node.stop()
        peer.close()
    lags = lags[served_warm:]
    behind_max = behind[0]
    lag_all = [lag for _, lag in lags]
    t_lags = [(t - start, lag) for t, lag in lags]
    third = duration_s / 3
    first = [lag for t, lag in t_lags if t < third]
    last = [lag for t, lag in t_lags if t >= 2 * third]
    rss_values = [v for _, v in rss] or [0]
    bound = memory_bound_bytes(params, per_packet)
    def count(key: str) -> int:  # during the load phase
        return int(final.get(key, 0)) - int(at_start.get(key, 0))

    mb = 2**20
    return {
        "duration_s": duration_s, "params": params, "events_per_s_per_camera": per_packet * 1000 / packet_ms,
        "packet_ms": packet_ms, "packets_published_per_camera": published,
        "publisher_max_behind_packets": behind_max,
        "packets_received": {s: count(f"packets_{s}") for s in ("left", "right")},
        # a packet dropped from the inbox is also a gap in the seq numbers the ingest thread sees
        "packets_lost_in_transport": count("seq_gaps") - count("seq_gaps_filled") - count("inbox_overflow"),
        "packets_dropped_in_node": count("inbox_overflow"),
        "disparities": len(lags), "requests_timer": count("requests_timer"),
        "timer_rate_hz": float(params.get("rate_hz", _timer_default())),
        "requests_served": count("requests_served"),
        "requests_refused": count("requests_refused"), "refusals": _refusals(node.log[log_at_start:]),
        "lag_p50_ms": float(np.percentile(lag_all, 50)) if lag_all else float("nan"),
        "lag_p99_ms": float(np.percentile(lag_all, 99)) if lag_all else float("nan"),
        "lag_first_third_ms": float(np.median(first)) if first else float("nan"),
        "lag_last_third_ms": float(np.median(last)) if last else float("nan"),
        "rss_idle_mb": rss_idle / mb, "rss_serving_mb": rss_serving / mb, "peak_rss_mb": max(rss_values) / mb,
        "rss_one_third_mb": next((v for t, v in rss if t >= third), rss_values[-1]) / mb,
        "rss_end_mb": rss_values[-1] / mb,
        "rss_series_mb": [round(v / mb) for t, v in rss[::5]],  # every second
        "rss_bound_mb": (rss_serving + sum(bound.values())) / mb, "rss_bound_parts_mb": {k: v / mb for k, v in bound.items()},
        "history_events": {s: int(final.get(f"history_events_{s}", 0)) for s in ("left", "right")},
        "node_cpu_cores": cpu, "load_average": os.getloadavg()[0],
        "node_summary": next((l for l in node.log.splitlines() if "[fusion_node] served" in l), ""),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of streaming")
    parser.add_argument("--rate", type=float, default=20e6, help="events per second per camera")
    parser.add_argument("--packet-ms", type=int, default=1, help="packet period (ms)")
    parser.add_argument("--log-dir", default=None)
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE",
                        help="extra fusion_node parameter (YAML value), e.g. -p history.capacity=2000000")
    args = parser.parse_args(argv)
    log_dir, domain, extra = prepare_run(args, "levstereo_load")
    result = bench_load(args.duration, args.rate, log_dir, domain, extra, args.packet_ms)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
