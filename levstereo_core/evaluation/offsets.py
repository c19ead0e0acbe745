"""The time-misaligned LiDAR sweep: 1PE of each method when the scan is ``offset`` older than ``t_d``."""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Sequence

from levstereo_core.evaluation.runner import evaluate_cell, select_frames
from levstereo_core.evaluation.sources import FrameSource, SourceError
from levstereo_core.pipeline import FusionConfig


@dataclass(frozen=True)
class OffsetRow:
    method: str
    offset_ms: float
    one_pe: float
    frames: int


def sweep(source: FrameSource, make_backbone_for: Callable[[str, str], object], representation: str,
          methods: Sequence[str], offsets_ms: Sequence[float], *, base_config: FusionConfig,
          frame_range=None, seeds=(42,), progress_factory=None) -> list[OffsetRow]:
    """One row per (method, offset). Offsets without any frame are reported with NaN and 0 frames."""
    # Stale scans are the point of the sweep: never discard them for their age.
    config = replace(base_config, max_scan_age_ns=max(base_config.max_scan_age_ns,
                                                      int(max(offsets_ms, default=0) * 1e6) + 1))
    rows: list[OffsetRow] = []
    for offset_ms in offsets_ms:
        frames = select_frames(source.frames(int(round(offset_ms * 1e6))), frame_range)
        if not frames:
            rows.extend(OffsetRow(m, float(offset_ms), math.nan, 0) for m in methods)
            continue
        for method in methods:
            bar = progress_factory(len(frames) * len(seeds), f"offset {offset_ms:g} ms {method}") \
                if progress_factory else None
            try:
                means, count, _ = evaluate_cell(source, frames, representation, method,
                                                make_backbone_for(representation, method), base_config=config,
                                                seeds=seeds, progress=bar)
            finally:
                if bar is not None:
                    bar.close()
            rows.append(OffsetRow(method, float(offset_ms), float(means["1PE"]), count))
    if all(r.frames == 0 for r in rows):
        raise SourceError("no frame has a LiDAR scan at any of the requested offsets")
    return rows


def write_csv(path: Path, rows: Sequence[OffsetRow]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(["method", "offset_ms", "1PE", "frames"])
        for r in rows:
            writer.writerow([r.method, f"{r.offset_ms:g}", f"{r.one_pe:.4f}", r.frames])


def plot(path: Path, rows: Sequence[OffsetRow], *, title: str = "") -> None:
    """1PE against the LiDAR offset, one line per method (like the paper's offset figures)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for method in dict.fromkeys(r.method for r in rows):
        pts = sorted((r.offset_ms, r.one_pe) for r in rows if r.method == method and r.frames)
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=method)
    ax.set_xlabel("LiDAR time offset (ms)")
    ax.set_ylabel("1PE (%)")
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
