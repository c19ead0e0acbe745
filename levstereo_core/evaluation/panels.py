"""Qualitative panels per chosen frame: events, LiDAR hints, baseline, each method, ground truth (1PE on each)."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from levstereo_core.evaluation.runner import FrameOutcome
from levstereo_core.pipeline import FusionConfig
from levstereo_core.visualize import colorize_disparity, event_image, save_panel


def dilate_hints(hints: np.ndarray, size: int = 3) -> np.ndarray:
    """Sparse hints grown to ``size``×``size`` blobs so they are visible in a picture (max wins)."""
    import cv2

    return cv2.dilate(hints.astype(np.float32), np.ones((size, size), np.uint8))


class PanelCollector:
    """Collects predictions of one representation for the chosen frames during a grid run (first seed only)."""

    def __init__(self, source, base_config: FusionConfig, representation: str, frame_indices: Sequence[int]):
        self.source = source
        self.base_config = base_config
        self.representation = representation
        self.frame_indices = set(int(i) for i in frame_indices)
        self._frames: dict[int, object] = {}
        self._predictions: dict[tuple[int, str], tuple[np.ndarray, float]] = {}

    def on_frame(self, representation: str, method: str, outcome: FrameOutcome) -> None:
        idx = outcome.frame.index
        if representation != self.representation or idx not in self.frame_indices:
            return
        if (idx, method) in self._predictions or outcome.disparity is None:
            return
        self._frames[idx] = outcome.frame
        self._predictions[(idx, method)] = (outcome.disparity, float(outcome.errors["1PE"]))

    def save(self, folder: Path, methods: Sequence[str]) -> list[Path]:
        written = []
        for idx, frame in sorted(self._frames.items()):
            gt = frame.gt
            top = float(gt[gt > 0].max()) if np.any(gt > 0) else 1.0
            left = (frame.source or self.source).window("left", frame.t_d, self.base_config)
            tiles = [("events (left)", event_image(left, self.source.height, self.source.width))]
            if frame.hints is not None:
                tiles.append((f"LiDAR hints ({frame.hints.num_hints} px)",
                              colorize_disparity(dilate_hints(frame.hints.disparity), top)))
            for method in methods:
                if (idx, method) in self._predictions:
                    disp, one_pe = self._predictions[(idx, method)]
                    tiles.append((f"{method}: 1PE {one_pe:.1f} %", colorize_disparity(disp, top)))
            tiles.append(("ground truth", colorize_disparity(gt, top)))
            written.append(save_panel(folder / f"{self.representation}_frame{idx:05d}.png", tiles))
        return written
