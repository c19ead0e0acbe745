"""Evaluate fusion methods × representations on a bag or a DSEC / M3ED sequence (the paper's experiments).

Writes ``table.md`` / ``table.csv`` (one row per representation, 1PE/2PE/MAE per method, best and second best
marked, average rank), ``offsets.csv`` / ``offsets.png`` (the time-misaligned LiDAR sweep) and
``panels/*.png`` (qualitative panels) under ``--out``.

Learned backbones (``lite``, ``secff``) get the paper's two protocols (``--protocol``, default both), each in a
folder of its own with the files above, plus ``tables.md`` putting them side by side per representation:

* ``pretrained/`` — the baseline weights (trained without fusion) with every fusion applied at test time;
* ``retrained/`` — for each method the weights trained with that fusion (baseline → the baseline model,
  vsh → the VSH model, bth and bth_single → the BTH model); methods without such weights are left out.

lite takes its shipped weights (``levstereo_core/models/lite/``) or ``--checkpoint-dir`` holding
``<representation>_<baseline|bth|vsh>.pth``; secff takes ``--checkpoint-dir`` with the same names (or
``<representation>.pth`` / ``--checkpoint`` for the pre-trained protocol alone).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from levstereo_core.backbones import BACKBONE_NAMES, make_backbone
from levstereo_core.backbones.checkpoint import CheckpointError
from levstereo_core.backbones.nn.lite_net import LITE_WIDTHS
from levstereo_core.evaluation import offsets as offsets_mod
from levstereo_core.evaluation.panels import PanelCollector
from levstereo_core.evaluation.runner import (DEFAULT_METHODS, LEARNED_ONLY_METHODS, evaluate_grid,
                                              pipeline_method, select_frames)
from levstereo_core.evaluation.sources import SourceError, open_sources
from levstereo_core.evaluation.tables import side_by_side, to_csv, to_markdown
from levstereo_core.pipeline import REPRESENTATION_NAMES, FusionConfig, network_fusion

DEFAULT_OFFSETS_MS = (3, 13, 32, 61, 100)
OFFSET_METHODS = ("baseline", "guided", "vsh", "bth", "bth_single")  # baseline: the no-LiDAR reference


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", nargs="+", help="rosbag2 (mcap/sqlite3), DSEC sequence folder(s) or M3ED "
                        "sequence(s); several are evaluated as one set (metrics averaged over all their frames)")
    parser.add_argument("--backbone", choices=BACKBONE_NAMES, default="classical")
    parser.add_argument("--checkpoint", help="secff / lite: one (baseline) checkpoint for every representation")
    parser.add_argument("--checkpoint-dir", help="secff / lite: a folder with <representation>_<variant>.pth "
                        "(variant: baseline, bth, vsh) or <representation>.pth per representation")
    parser.add_argument("--lite-width", choices=tuple(LITE_WIDTHS), default="full",
                        help="lite: network width of the shipped weights (half: <representation>_<variant>_half.pth)")
    parser.add_argument("--protocol", choices=PROTOCOLS, default="both",
                        help="learned backbones: pretrained (baseline weights + test-time fusion), retrained "
                             "(weights trained with each fusion) or both (default)")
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
    parser.add_argument("--through-server", action="store_true",
                        help="bags only: request every frame from a FusionServer fed the bag's messages in order "
                             "(fusion_node's path: raw packets, online clock sync, bounded histories), so frames "
                             "are refused for the node's reasons (summary.json: refused_requests); no offset sweep")
    parser.add_argument("--max-disparity", type=int, default=192)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--out", required=True, help="output folder")


def _frame_range(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    start, _, stop = text.partition(":")
    return int(start or 0), int(stop) if stop else 1 << 62


PROTOCOLS = ("both", "pretrained", "retrained")
RETRAINED_VARIANT = {"baseline": "baseline", "vsh": "vsh", "bth": "bth", "bth_single": "bth"}
"""Retrained protocol: the weights each table method uses (bth_single is served by the model trained with BTH)."""


def weights_variant(protocol: str, method: str) -> str:
    """Which trained model a (protocol, table method) cell uses: the baseline in the pre-trained protocol."""
    return "baseline" if protocol == "pretrained" else RETRAINED_VARIANT[method]


def _checkpoint_for(args, representation: str, variant: str) -> str:
    """The checkpoint file of a learned backbone's cell ('' = lite's shipped weights)."""
    if args.checkpoint_dir:
        folder = Path(args.checkpoint_dir)
        named = folder / f"{representation}_{variant}.pth"
        if named.is_file() or variant != "baseline":
            return str(named)
        return str(folder / f"{representation}.pth")
    if args.checkpoint and variant == "baseline":
        return args.checkpoint
    if args.backbone == "lite":
        return ""
    raise SourceError(f"--backbone {args.backbone}: no {variant} weights for {representation} (give --checkpoint-dir "
                      f"with {representation}_{variant}.pth)")


def backbone_factory(args, protocol: str = "pretrained"):
    """``(representation, method) -> backbone``; one classical matcher serves every cell."""
    if args.backbone == "classical":
        shared = make_backbone("classical", max_disparity=args.max_disparity)
        return lambda representation, method: shared

    cache: dict = {}

    def make(representation: str, method: str):
        fusion = network_fusion(pipeline_method(method))
        variant = weights_variant(protocol, method)
        checkpoint = _checkpoint_for(args, representation, variant)
        key = (representation, fusion, variant, checkpoint)
        if key not in cache:
            extra = {"weights": variant, "width": args.lite_width} if args.backbone == "lite" else {}
            cache[key] = make_backbone(args.backbone, representation=representation, fusion=fusion,
                                       checkpoint=checkpoint, max_disparity=args.max_disparity, **extra)
        return cache[key]

    return make


def _progress(total: int, desc: str, disable: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=disable, file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    methods = args.methods or list(DEFAULT_METHODS)
    if args.backbone == "classical" and any(m in LEARNED_ONLY_METHODS for m in methods):
        print(f"levstereo eval: {', '.join(LEARNED_ONLY_METHODS)} need a trained learned model "
              "(--backbone secff|lite with Concat weights)", file=sys.stderr)
        return 2
    try:
        source = open_sources(args.source)
    except (SourceError, OSError, ValueError) as exc:
        print(f"levstereo eval: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = replace(FusionConfig(), num_events=args.num_events)
    frame_range = _frame_range(args.frames)
    frames = select_frames(source.frames(0), frame_range)
    if not frames:
        print(f"levstereo eval: {source.name}: no frame with ground truth in the chosen range", file=sys.stderr)
        return 2
    if args.backbone == "classical":
        protocols = [("", methods)]
    else:
        wanted = ("pretrained", "retrained") if args.protocol == "both" else (args.protocol,)
        protocols = [(p, methods if p == "pretrained" else [m for m in methods if m in RETRAINED_VARIANT])
                     for p in wanted]
    results = {}
    try:
        for protocol, protocol_methods in protocols:
            results[protocol] = _evaluate(args, source, base, frames, frame_range, protocol, protocol_methods,
                                          out / protocol if protocol else out)
    except (CheckpointError, SourceError) as exc:
        print(f"levstereo eval: {exc}", file=sys.stderr)
        return 2
    if len(results) > 1:
        blocks = [(p, results[p][0], results[p][1]) for p, _ in protocols]
        (out / "tables.md").write_text(side_by_side(blocks, args.representations))
        print((out / "tables.md").read_text())
    return 0


def _evaluate(args, source, base, frames, frame_range, protocol: str, methods: list[str], out: Path):
    """One table (+ sweep, panels, summary) into ``out``; returns (cells, methods)."""
    out.mkdir(parents=True, exist_ok=True)
    make = backbone_factory(args, protocol or "pretrained")
    label = f"{protocol} table" if protocol else "table"
    panel_rep = args.representations[0]
    panels = PanelCollector(source, base, panel_rep, args.panel_frames if args.panel_frames is not None
                            else [frames[len(frames) // 2].index])
    total = len(args.representations) * len(methods) * len(frames) * len(args.seeds)
    with _progress(total, label, args.no_progress) as bar:
        grid = evaluate_grid(source, make, args.representations, methods, base_config=base,
                             frame_range=frame_range, seeds=args.seeds, on_frame=panels.on_frame, progress=bar,
                             through_server=args.through_server)
    (out / "table.md").write_text(to_markdown(grid.cells, args.representations, methods))
    (out / "table.csv").write_text(to_csv(grid.cells))
    written = panels.save(out / "panels", methods)

    sweep_rows = []
    # the retrained protocol sweeps only the methods it has weights for
    offset_methods = [m for m in args.offset_methods if protocol != "retrained" or m in RETRAINED_VARIANT]
    if args.offsets_ms and offset_methods and args.through_server:
        print("levstereo eval: no offset sweep through the server (it always fuses the latest scan at or before "
              "t_d; the sweep picks a scan per offset)", file=sys.stderr)
    elif args.offsets_ms and offset_methods:
        rep = args.offset_representation or panel_rep
        try:
            sweep_rows = offsets_mod.sweep(source, make, rep, offset_methods, args.offsets_ms, base_config=base,
                                           frame_range=frame_range, seeds=args.seeds,
                                           progress_factory=lambda n, d: _progress(n, d, args.no_progress))
        except SourceError as exc:
            print(f"levstereo eval: offset sweep skipped: {exc}", file=sys.stderr)
        offsets_mod.write_csv(out / "offsets.csv", sweep_rows)
        if sweep_rows:
            offsets_mod.plot(out / "offsets.png", sweep_rows,
                             title=f"{', '.join(Path(p).name for p in args.source)} — {rep} {protocol}".strip())
    summary = {
        "sources": [str(p) for p in args.source], "backbone": args.backbone, "protocol": protocol or None,
        "frames": len(frames), "seeds": args.seeds,
        "weights": {f"{r}/{m}": _weights_name(make(r, m)) for r in args.representations for m in methods},
        "skipped_requests": {f"{r}/{m}": n for (r, m), n in grid.skipped.items() if n},
        "through_server": bool(args.through_server),
        "refused_requests": {f"{r}/{m}": keys for (r, m), keys in grid.refusals.items() if keys},
        "panels": [str(p) for p in written],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print((f"## {protocol}\n\n" if protocol else "") + (out / "table.md").read_text())
    for (r, m), keys in grid.refusals.items():
        if keys:
            print(f"{r}/{m}: refused through the server: " + ", ".join(f"{k} {n}" for k, n in keys.items()))
    if sweep_rows:
        print((out / "offsets.csv").read_text())
    return grid.cells, methods


def _weights_name(backbone) -> str | None:
    path = getattr(backbone, "weights_path", None) or getattr(getattr(backbone, "checkpoint", None), "path", None)
    return str(path) if path else None
