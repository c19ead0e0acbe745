"""Evaluate fusion methods × representations on a bag or a DSEC / M3ED sequence (the paper's experiments).

Writes ``table.md`` / ``table.csv`` (one row per representation, 1PE/2PE/MAE per method, best and second best
marked, average rank), ``offsets.csv`` / ``offsets.png`` (the time-misaligned LiDAR sweep) and
``panels/*.png`` (qualitative panels) under ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from levstereo_core.evaluation import offsets as offsets_mod
from levstereo_core.evaluation.panels import PanelCollector
from levstereo_core.evaluation.runner import (DEFAULT_METHODS, LEARNED_ONLY_METHODS, evaluate_grid,
                                              pipeline_method, select_frames)
from levstereo_core.evaluation.sources import SourceError, open_sources
from levstereo_core.evaluation.tables import to_csv, to_markdown
from levstereo_core.pipeline import REPRESENTATION_NAMES, FusionConfig, network_fusion

DEFAULT_OFFSETS_MS = (3, 13, 32, 61, 100)
OFFSET_METHODS = ("baseline", "guided", "vsh", "bth", "bth_single")  # baseline: the no-LiDAR reference


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", nargs="+", help="rosbag2 (mcap/sqlite3), DSEC sequence folder(s) or M3ED "
                        "sequence(s); several are evaluated as one set (metrics averaged over all their frames)")
    parser.add_argument("--backbone", choices=("classical", "secff"), default="classical")
    parser.add_argument("--checkpoint", help="secff: one checkpoint for every representation")
    parser.add_argument("--checkpoint-dir", help="secff: a folder with <representation>.pth per representation")
    parser.add_argument("--representations", nargs="+", default=list(REPRESENTATION_NAMES),
                        choices=REPRESENTATION_NAMES, metavar="REPR")
    parser.add_argument("--methods", nargs="+", default=None,
                        help=f"table methods (default: {' '.join(DEFAULT_METHODS)}; concat and guided_concat "
                             "need a trained secff model)")
    parser.add_argument("--offsets-ms", nargs="*", type=float, default=list(DEFAULT_OFFSETS_MS),
                        help="LiDAR time offsets of the sweep (empty: no sweep)")
    parser.add_argument("--offset-methods", nargs="+", default=list(OFFSET_METHODS))
    parser.add_argument("--offset-representation", default=None,
                        help="representation of the sweep (default: the first of --representations)")
    parser.add_argument("--frames", default=None, help="frame index range START:STOP (default: all)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[42])
    parser.add_argument("--num-events", type=int, default=FusionConfig().num_events, help="SBN events per camera")
    parser.add_argument("--panel-frames", nargs="*", type=int, default=None,
                        help="frame indices to draw qualitative panels for (default: the middle frame)")
    parser.add_argument("--max-disparity", type=int, default=192)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--out", required=True, help="output folder")


def _frame_range(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    start, _, stop = text.partition(":")
    return int(start or 0), int(stop) if stop else 1 << 62


def backbone_factory(args):
    """``(representation, method) -> backbone``; one classical matcher serves every cell."""
    from levstereo_core.backbones import make_backbone

    if args.backbone == "classical":
        shared = make_backbone("classical", max_disparity=args.max_disparity)
        return lambda representation, method: shared

    cache: dict = {}

    def make(representation: str, method: str):
        fusion = network_fusion(pipeline_method(method))
        checkpoint = args.checkpoint
        if args.checkpoint_dir:
            checkpoint = str(Path(args.checkpoint_dir) / f"{representation}.pth")
        key = (representation, fusion, checkpoint)
        if key not in cache:
            cache[key] = make_backbone("secff", representation=representation, fusion=fusion,
                                       checkpoint=checkpoint, max_disparity=args.max_disparity)
        return cache[key]

    return make


def _progress(total: int, desc: str, disable: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=disable, file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    methods = args.methods or list(DEFAULT_METHODS)
    if args.backbone == "classical" and any(m in LEARNED_ONLY_METHODS for m in methods):
        print(f"levstereo eval: {', '.join(LEARNED_ONLY_METHODS)} need a trained secff model "
              "(--backbone secff --checkpoint ...)", file=sys.stderr)
        return 2
    try:
        source = open_sources(args.source)
    except (SourceError, OSError, ValueError) as exc:
        print(f"levstereo eval: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = replace(FusionConfig(), num_events=args.num_events)
    make = backbone_factory(args)
    frame_range = _frame_range(args.frames)
    frames = select_frames(source.frames(0), frame_range)
    if not frames:
        print(f"levstereo eval: {source.name}: no frame with ground truth in the chosen range", file=sys.stderr)
        return 2

    panel_rep = args.representations[0]
    panels = PanelCollector(source, base, panel_rep, args.panel_frames if args.panel_frames is not None
                            else [frames[len(frames) // 2].index])
    total = len(args.representations) * len(methods) * len(frames) * len(args.seeds)
    with _progress(total, "table", args.no_progress) as bar:
        grid = evaluate_grid(source, make, args.representations, methods, base_config=base,
                             frame_range=frame_range, seeds=args.seeds, on_frame=panels.on_frame, progress=bar)
    (out / "table.md").write_text(to_markdown(grid.cells, args.representations, methods))
    (out / "table.csv").write_text(to_csv(grid.cells))
    written = panels.save(out / "panels", methods)

    sweep_rows = []
    if args.offsets_ms:
        rep = args.offset_representation or panel_rep
        try:
            sweep_rows = offsets_mod.sweep(source, make, rep, args.offset_methods, args.offsets_ms, base_config=base,
                                           frame_range=frame_range, seeds=args.seeds,
                                           progress_factory=lambda n, d: _progress(n, d, args.no_progress))
        except SourceError as exc:
            print(f"levstereo eval: offset sweep skipped: {exc}", file=sys.stderr)
        offsets_mod.write_csv(out / "offsets.csv", sweep_rows)
        if sweep_rows:
            offsets_mod.plot(out / "offsets.png", sweep_rows,
                             title=f"{', '.join(Path(p).name for p in args.source)} — {rep}")
    summary = {
        "sources": [str(p) for p in args.source], "backbone": args.backbone, "frames": len(frames), "seeds": args.seeds,
        "skipped_requests": {f"{r}/{m}": n for (r, m), n in grid.skipped.items() if n},
        "panels": [str(p) for p in written],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print((out / "table.md").read_text())
    if sweep_rows:
        print((out / "offsets.csv").read_text())
    return 0
