"""The ROS side of the node benchmarks (``levstereo bench nodes`` runs it in a subprocess of its own).

``python -m benchmarks.nodes_ros latency|realtime [--quick]`` prints one JSON object:

- ``latency``: fusion_node at 640×480 (classical backbone, BTH, SBN 500 000 events) is fed a random-dot stereo
  stream (a slanted plane, 2 Mev/s per camera) and hint images, then serves one request at a time; the
  latency is the wall time from publishing the request (std_msgs/Header) to receiving its DisparityImage.
- ``realtime``: two 5 Mev/s streams (1 ms mono packets of 5 000 events, stamped with the wall clock) are
  published in real time to a fusion_node with default parameters (10 Hz timer, best-effort streams, hint
  images at 10 Hz); reported: request lag (receipt time − t_d) over the first and last third of the run,
  requests served / refused, those served without LiDAR (``fallbacks``), the hint images received (``scans``),
  packets lost, and the node's peak RSS (sampled with psutil).
"""
from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import time
from pathlib import Path

import numpy as np
import psutil
from event_camera_msgs.msg import EventPacket
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from levstereo_core.lidar.calibration import StereoCalibration
from levstereo_core.events.codecs import make_encoder
from levstereo_core.events import Events
from levstereo_ros import qos
from levstereo_ros.conversions import array_to_image, make_camera_info, make_event_packet, ns_to_stamp, stamp_to_ns
from benchmarks.launch import NodeProcess, Peer, reserve_domain
from benchmarks.nodes import parse_params, summary_count
from benchmarks.random_dots import B, F, H, W, hint_image, random_dot_events


class PacketTemplate:
    """A serialized EventPacket whose stamp, seq and time_base are patched in place (fast raw publishing)."""

    def __init__(self, payload: bytes, encoding: str = "mono", frame_id: str = "camera"):
        self.raw = bytearray(serialize_message(make_event_packet(payload, encoding=encoding, width=W, height=H,
                                                                 stamp_ns=1, seq=0, time_base=0,
                                                                 frame_id=frame_id)))
        # stamp at 4; seq/time_base follow frame_id and height/width, 8-aligned relative to the CDR data start
        (n,) = struct.unpack_from("<I", self.raw, 12)
        pos = 16 + n
        pos += (-(pos - 4)) % 4 + 8
        self.seq_at = pos + (-(pos - 4)) % 8

    def packet(self, stamp_ns: int, seq: int, time_base: int) -> bytes:
        struct.pack_into("<iI", self.raw, 4, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
        struct.pack_into("<QQ", self.raw, self.seq_at, seq, time_base)
        return bytes(self.raw)


def _calibration_infos():
    calib = StereoCalibration.from_focal_baseline(W, H, F, B)
    return {s: make_camera_info(calib, s, frame_id=f"camera_{s}") for s in ("left", "right")}


def _setup(peer, stream_qos):
    pubs = {"left": peer.publisher(EventPacket, "/events/left", stream_qos),
            "right": peer.publisher(EventPacket, "/events/right", stream_qos),
            "hints": peer.publisher(Image, "/lidar/hints", qos.result_qos(5)),
            "request": peer.publisher(Header, "/disparity/request", qos.result_qos(50))}
    infos = _calibration_infos()
    for side in ("left", "right"):
        pub = peer.publisher(CameraInfo, f"/camera/{side}/camera_info", qos.result_qos(5))
        peer.repeat(pub, lambda s=side: infos[s], 0.2)
    return pubs


def bench_latency(quick: bool, log_dir: Path, domain: int, extra_params: dict | None = None) -> dict:
    rng = np.random.default_rng(0)
    peer = Peer(domain, "bench_latency")
    got: dict[int, float] = {}
    peer.node.create_subscription(DisparityImage, "/disparity",
                                  lambda m: got.setdefault(stamp_to_ns(m.header.stamp), time.perf_counter()),
                                  QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    pubs = _setup(peer, qos.stream_publisher_qos(0))
    node = NodeProcess("fusion_node", domain, log_dir, node_name="fusion_latency", params={
        "rate_hz": 0.0, "stream_reliability": "reliable", "fusion.method": "bth", **(extra_params or {})})
    try:
        node.wait_for_log("ready to serve", 300)
        node.wait_for_log("calibration 640x480", 60)
        enc = {s: make_encoder("evt3", W, H) for s in ("left", "right")}
        t_sensor0, offset = 1_000_000_000, 5_000_000_000
        packets = 600 if not quick else 400  # 1 ms each, 2 000 events per camera
        for k in range(packets):
            left, right = random_dot_events(rng, 2200, t_sensor0 + k * 1_000_000, 1_000_000)
            for side, ev in (("left", left), ("right", right)):
                payload = enc[side].encode(ev)
                pubs[side].publish(make_event_packet(payload, encoding="evt3", width=W, height=H,
                                                     stamp_ns=int(ev.t[0]) + offset, seq=k))
            if k in (packets // 2, packets * 3 // 4, packets * 9 // 10):
                pubs["hints"].publish(array_to_image(hint_image(rng), stamp_ns=t_sensor0 + offset + k * 1_000_000))
            if k % 50 == 0:
                time.sleep(0.01)
        end = t_sensor0 + offset + packets * 1_000_000
        n = 8 if quick else 30
        times = np.linspace(end - 200_000_000, end - 2_000_000, n).astype(np.int64)
        # a first request loads the 640x480 buffers; it is not timed
        warm = int(end - 300_000_000)
        pubs["request"].publish(Header(stamp=ns_to_stamp(warm)))
        peer.wait_for(lambda: warm in got, 120, "warm-up disparity")
        latencies = []
        for t_d in times:
            t0 = time.perf_counter()
            pubs["request"].publish(Header(stamp=ns_to_stamp(int(t_d))))
            peer.wait_for(lambda: int(t_d) in got, 60, f"disparity at {t_d}", interval=0.001)
            latencies.append((got[int(t_d)] - t0) * 1e3)
        node.assert_clean_exit()
        line = next((l for l in node.log.splitlines() if "[fusion_node] served" in l), "")
        return {"p50_ms": float(np.percentile(latencies, 50)), "p99_ms": float(np.percentile(latencies, 99)),
                "n": len(latencies), "node_summary": line}
    finally:
        if node.running():
            node.stop()
        peer.close()


def bench_realtime(quick: bool, log_dir: Path, domain: int, extra_params: dict | None = None) -> dict:
    duration_s = 5.0 if quick else 20.0
    rate = 5_000_000  # events per second per camera
    per_packet = rate // 1000
    rng = np.random.default_rng(1)
    peer = Peer(domain, "bench_realtime")
    lags: list[tuple[float, float]] = []  # (wall time, lag ms)

    def on_disparity(msg):
        now = time.time_ns()
        lags.append((time.monotonic(), (now - stamp_to_ns(msg.header.stamp)) / 1e6))

    peer.node.create_subscription(DisparityImage, "/disparity", on_disparity,
                                  QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    pubs = _setup(peer, qos.stream_publisher_qos(qos.EVENT_QUEUE_DEPTH))
    # 100 distinct 1 ms packets per camera, re-based in time: mono stores t = time_base + dt
    templates = {"left": [], "right": []}
    enc = {s: make_encoder("mono", W, H) for s in ("left", "right")}
    for k in range(100):
        left, right = random_dot_events(rng, int(per_packet * 1.12), 0, 1_000_000)
        for side, ev in (("left", left[:per_packet]), ("right", right[:per_packet])):
            ev = Events(x=ev.x, y=ev.y, t=ev.t - ev.t[0], p=ev.p)
            templates[side].append(PacketTemplate(enc[side].encode(ev)))
    node = NodeProcess("fusion_node", domain, log_dir, node_name="fusion_realtime",
                       params={"fusion.method": "bth", **(extra_params or {})})
    proc = psutil.Process(node.proc.pid)
    peak_rss = 0
    try:
        node.wait_for_log("ready to serve", 300)
        node.wait_for_log("calibration 640x480", 60)
        if (extra_params or {}).get("backbone") == "lite":  # lite.compile compiles here: the replay starts after
            node.wait_for_log("backbone prepared for 640x480", 300)
        offset = 123_000_000_000  # ROS time = sensor time + offset
        cpu0 = sum(proc.cpu_times()[:2])
        start = time.monotonic()
        wall0 = time.time_ns()
        k = 0
        next_hint = 0
        next_rss = 0.0
        while True:
            elapsed = time.monotonic() - start
            if elapsed >= duration_s:
                break
            due = int(elapsed * 1000)
            while k <= due:
                stamp = wall0 + k * 1_000_000
                for side in ("left", "right"):
                    pubs[side].publish(templates[side][k % 100].packet(stamp, k, stamp - offset))
                k += 1
            if elapsed >= next_hint:
                pubs["hints"].publish(array_to_image(hint_image(rng), stamp_ns=wall0 + due * 1_000_000))
                next_hint += 0.1
            if elapsed >= next_rss:
                try:
                    peak_rss = max(peak_rss, proc.memory_info().rss)
                except psutil.Error:
                    pass
                next_rss += 0.2
            time.sleep(0.0005)
        published = k
        cpu_fraction = (sum(proc.cpu_times()[:2]) - cpu0) / (time.monotonic() - start)
        time.sleep(1.0)
        diag_line = node.log
        node.assert_clean_exit()
        summary = next((l for l in node.log.splitlines() if "[fusion_node] served" in l), "")
        t_lags = [(t - start, lag) for t, lag in lags]
        third = duration_s / 3
        first = [lag for t, lag in t_lags if t < third]
        last = [lag for t, lag in t_lags if t >= 2 * third]
        del diag_line
        return {"duration_s": duration_s, "packets_published_per_camera": published,
                "events_per_s_per_camera": rate, "disparities": len(lags),
                "lag_first_third_ms": float(np.median(first)) if first else float("nan"),
                "lag_last_third_ms": float(np.median(last)) if last else float("nan"),
                "lag_p99_ms": float(np.percentile([l for _, l in t_lags], 99)) if t_lags else float("nan"),
                "packets_lost": summary_count(summary, "packets lost"), "peak_rss_mb": peak_rss / 2**20,
                "node_cpu_cores": cpu_fraction,
                # served without LiDAR (no fusion applied: no scan, or a stale one), and hint images received
                "fallbacks": summary_count(summary, "fallbacks"), "scans": summary_count(summary, "scans"),
                "node_summary": summary}
    finally:
        if node.running():
            node.stop()
        peer.close()


def prepare_run(args, name: str) -> tuple[Path, int, dict]:
    """What every benchmark run needs: its log folder (``--log-dir`` or ``$TMPDIR/<name>_<pid>``), a ROS domain
    (``ROS_DOMAIN_ID`` when set, else one reserved machine-wide so no other run shares it) and the extra
    fusion_node parameters of ``-p NAME=VALUE`` (YAML values)."""
    log_dir = Path(args.log_dir or Path(os.environ.get("TMPDIR", "/tmp")) / f"{name}_{os.getpid()}")
    log_dir.mkdir(parents=True, exist_ok=True)
    domain = int(os.environ.get("ROS_DOMAIN_ID", 0)) or reserve_domain(name)
    return log_dir, domain, parse_params(args.param)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=("latency", "realtime"))
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--log-dir", default=None)
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE",
                        help="extra fusion_node parameter (YAML value), e.g. -p inference_nice=0")
    args = parser.parse_args(argv)
    log_dir, domain, extra = prepare_run(args, "levstereo_bench")
    if args.scenario == "latency":
        result = bench_latency(args.quick, log_dir, domain, extra)
    else:
        result = bench_realtime(args.quick, log_dir, domain, extra)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
