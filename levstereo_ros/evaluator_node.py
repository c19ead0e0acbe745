"""evaluator_node: score published disparities against ground truth, online.

Each ``stereo_msgs/DisparityImage`` on ``disparity`` is matched to the ``sensor_msgs/Image`` (32FC1) on
``disparity/gt`` with the nearest stamp within ``tolerance_ns``; each ground-truth frame is scored at most
once. Errors come from ``levstereo_core.metrics`` (1PE/2PE/3PE/MAE/RMSE over valid GT pixels, averaged over
frames as the official protocol does). A running summary is logged every ``summary_every`` frames; on
shutdown one CSV row per scored frame and a JSON summary are written (paths by parameter).

With ``request_at_gt`` the node also publishes a request (``std_msgs/Header``, stamp = the GT time) on
``disparity/request`` for every ground-truth frame, so a fusion_node serves exactly the evaluated times.
"""
from __future__ import annotations

import bisect
import csv
import json
import math
import os
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from levstereo_core.config import param
from levstereo_core.metrics import METRIC_NAMES, MetricsAccumulator, disparity_errors, prediction_density
from levstereo_ros import qos
from levstereo_ros.conversions import ConversionError, disparity_from_msg, stamp_to_ns
from levstereo_ros.params import as_dict, declare_and_read
from levstereo_ros.runtime import Counters, Throttle, run


@dataclass(frozen=True)
class EvaluatorConfig:
    """Matching and output settings of evaluator_node."""

    tolerance_ns: int = param(5_000_000, "a prediction matches the GT frame with the nearest stamp within this")
    summary_every: int = param(10, "log the running means every this many scored frames (0: never)")
    csv_path: str = param("", "per-frame CSV written on shutdown (empty: none)")
    json_path: str = param("", "JSON summary written on shutdown (empty: none)")
    max_disparity: float = param(0.0, "ignore GT pixels with gt >= this (0: off, the official protocol)")
    only_predicted: bool = param(False, "score only pixels with a prediction (not the official protocol)")
    request_at_gt: bool = param(False, "publish a request (std_msgs/Header) on disparity/request per GT frame")
    max_buffered: int = param(200, "ground-truth frames and unmatched predictions kept while waiting")
    label: str = param("", "free text copied into the JSON summary (e.g. the fusion method under test)")


CSV_COLUMNS = ("gt_stamp_ns", "pred_stamp_ns", "dt_ms", *METRIC_NAMES, "density")


class EvaluatorNode(Node):
    def __init__(self):
        super().__init__("evaluator_node")
        self.config: EvaluatorConfig = declare_and_read(self, "evaluator", EvaluatorConfig)
        cfg = self.config
        self.counters = Counters()
        self.throttle = Throttle(5.0)
        self.accumulator = MetricsAccumulator(max_disparity=cfg.max_disparity or None,
                                              only_predicted=cfg.only_predicted)
        self.rows: list[dict] = []
        self._lock = threading.Lock()
        self._gt_stamps: list[int] = []  # sorted
        self._gt: dict[int, np.ndarray] = {}
        self._scored_gt: deque[int] = deque(maxlen=max(1, cfg.max_buffered) * 4)
        self._pending: deque[tuple[int, np.ndarray]] = deque()
        group = MutuallyExclusiveCallbackGroup()
        self.create_subscription(DisparityImage, "disparity", self._on_disparity, qos.result_qos(20),
                                 callback_group=group)
        self.create_subscription(Image, "disparity/gt", self._on_gt, qos.result_qos(20), callback_group=group)
        self._request_pub = self.create_publisher(Header, "disparity/request", qos.result_qos(20)) \
            if cfg.request_at_gt else None
        self.get_logger().info(f"evaluating with {as_dict(cfg)}")

    # ------------------------------------------------------------------------------------------- input
    def _on_gt(self, msg: Image) -> None:
        try:
            gt = disparity_from_msg(msg)
        except ConversionError as exc:
            self._bad("gt", f"ground truth frame skipped: {exc}")
            return
        t = stamp_to_ns(msg.header.stamp)
        with self._lock:
            if t in self._gt or t in self._scored_gt:
                self.counters.add("duplicate_gt")
            else:
                bisect.insort(self._gt_stamps, t)
                self._gt[t] = gt
                self.counters.add("gt_frames")
                while len(self._gt_stamps) > max(1, self.config.max_buffered):
                    old = self._gt_stamps.pop(0)
                    del self._gt[old]
                    self.counters.add("gt_unmatched")
        if self._request_pub is not None:
            self._request_pub.publish(Header(stamp=msg.header.stamp, frame_id=msg.header.frame_id))
        self._match_pending()

    def _on_disparity(self, msg: DisparityImage) -> None:
        try:
            pred = disparity_from_msg(msg)
        except ConversionError as exc:
            self._bad("disparity", f"disparity skipped: {exc}")
            return
        t = stamp_to_ns(msg.header.stamp)
        self.counters.add("predictions")
        with self._lock:
            self._pending.append((t, pred))
            while len(self._pending) > max(1, self.config.max_buffered):
                self._pending.popleft()
                self.counters.add("predictions_unmatched")
        self._match_pending()

    def _bad(self, key: str, text: str) -> None:
        self.counters.add(f"bad_{key}")
        if self.throttle(key):
            self.get_logger().warning(text)

    # ------------------------------------------------------------------------------------------- matching
    def _nearest_gt(self, t: int) -> int | None:
        i = bisect.bisect_left(self._gt_stamps, t)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(self._gt_stamps):
                s = self._gt_stamps[j]
                if abs(s - t) <= self.config.tolerance_ns and (best is None or abs(s - t) < abs(best - t)):
                    best = s
        return best

    def _match_pending(self) -> None:
        scored = []
        with self._lock:
            keep: deque = deque()
            newest_gt = self._gt_stamps[-1] if self._gt_stamps else None
            while self._pending:
                t, pred = self._pending.popleft()
                s = self._nearest_gt(t)
                if s is not None:
                    scored.append((s, t, pred, self._gt.pop(s)))
                    self._gt_stamps.remove(s)
                    self._scored_gt.append(s)
                elif any(abs(g - t) <= self.config.tolerance_ns for g in self._scored_gt):
                    self.counters.add("predictions_duplicate")  # its GT frame was already scored
                elif newest_gt is not None and newest_gt > t + 10 * self.config.tolerance_ns + 1_000_000_000:
                    self.counters.add("predictions_unmatched")  # GT arrives in time order; none will come now
                else:
                    keep.append((t, pred))
            self._pending = keep
        for s, t, pred, gt in scored:
            self._score(s, t, pred, gt)

    def _score(self, gt_stamp: int, pred_stamp: int, pred: np.ndarray, gt: np.ndarray) -> None:
        if pred.shape != gt.shape:
            self._bad("shape", f"prediction {pred.shape} and ground truth {gt.shape} differ in size; frame skipped")
            return
        errors = disparity_errors(pred, gt, max_disparity=self.config.max_disparity or None,
                                  only_predicted=self.config.only_predicted)
        counted = self.accumulator.add_errors(errors)
        row = {"gt_stamp_ns": gt_stamp, "pred_stamp_ns": pred_stamp, "dt_ms": (pred_stamp - gt_stamp) / 1e6,
               **errors, "density": prediction_density(pred, gt)}
        with self._lock:
            self.rows.append(row)
        if not counted:
            self.counters.add("frames_without_gt")
            return
        n = self.accumulator.count
        every = self.config.summary_every
        if every > 0 and n % every == 0:
            self.get_logger().info(f"{n} frames: {self.summary_text()}")

    # ------------------------------------------------------------------------------------------- output
    def summary_text(self) -> str:
        mean = self.accumulator.mean()
        return "  ".join(f"{k} {mean[k]:.3f}" for k in ("1PE", "2PE", "MAE"))

    def summary(self) -> dict:
        mean = self.accumulator.mean()
        counters = self.counters.snapshot()
        with self._lock:
            unmatched_gt = counters.get("gt_unmatched", 0) + len(self._gt_stamps)
            unmatched_pred = counters.get("predictions_unmatched", 0) + len(self._pending)
        return {
            "label": self.config.label,
            "frames": self.accumulator.count,
            "frames_without_gt": self.accumulator.skipped,
            "mean": {k: (None if math.isnan(v) else v) for k, v in mean.items()},
            "predictions": counters.get("predictions", 0),
            "gt_frames": counters.get("gt_frames", 0),
            "unmatched_predictions": unmatched_pred,
            "unmatched_gt": unmatched_gt,
            "duplicate_predictions": counters.get("predictions_duplicate", 0),
            "bad_messages": {k[4:]: v for k, v in counters.items() if k.startswith("bad_")},
            "tolerance_ms": self.config.tolerance_ns / 1e6,
            "averaging": "mean of per-frame metrics over frames with valid GT (official protocol)",
        }

    def write_outputs(self) -> None:
        cfg = self.config
        if cfg.csv_path:
            os.makedirs(os.path.dirname(os.path.abspath(cfg.csv_path)), exist_ok=True)
            with self._lock:
                rows = sorted(self.rows, key=lambda r: r["gt_stamp_ns"])
            tmp = cfg.csv_path + ".tmp"
            with open(tmp, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
                writer.writeheader()
                for row in rows:
                    writer.writerow({k: row[k] for k in CSV_COLUMNS})
            os.replace(tmp, cfg.csv_path)
        if cfg.json_path:
            os.makedirs(os.path.dirname(os.path.abspath(cfg.json_path)), exist_ok=True)
            tmp = cfg.json_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(self.summary(), f, indent=2)
            os.replace(tmp, cfg.json_path)

    def close(self) -> None:
        self._match_pending()
        self.write_outputs()
        # Printed, not logged: after SIGINT the ROS context (and its logging) may already be shut down.
        print(f"[evaluator_node] final: {self.accumulator.count} frames: {self.summary_text()}"
              + (f"; wrote {self.config.csv_path}" if self.config.csv_path else "")
              + (f" and {self.config.json_path}" if self.config.json_path else ""), flush=True)


def main(args=None) -> int:
    return run(EvaluatorNode, args, num_threads=2)


if __name__ == "__main__":
    raise SystemExit(main())
