"""Train the secff backbone with a fusion strategy: ``levstereo train DATA... --fusion F --out DIR``.

DATA are rosbag2 recordings (``levstereo synth`` / ``levstereo convert``), DSEC sequence folders or M3ED
sequences. Every ``TrainConfig`` field is a flag (``--epochs``, ``--batch-size``, ``--lr`` …); defaults are the
paper's protocol. ``--resume`` continues ``OUT/last.pth`` (or the checkpoint named) with the settings stored in
it, overridden only by the flags given (e.g. ``--epochs 30`` to train longer).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from levstereo_core.config import ConfigError, field_specs, from_mapping
from levstereo_core.training.config import TrainConfig

# Short spellings of some fields (the generated --field-name flags work as well).
ALIASES = {"learning_rate": ("--lr",), "num_workers": ("--workers",), "num_threads": ("--threads",)}


def _frame_range(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        lo, hi = int(start or 0), (int(stop) if stop else 1 << 62)
    except ValueError:
        raise argparse.ArgumentTypeError(f"frame range must be START:STOP, got {text!r}") from None
    if lo < 0 or hi <= lo:
        raise argparse.ArgumentTypeError(f"frame range {text!r} is empty or negative")
    return lo, hi


def _crop(text: str) -> tuple[int, int]:
    h, sep, w = text.lower().partition("x")
    try:
        if not sep:
            raise ValueError
        return int(h), int(w)
    except ValueError:
        raise argparse.ArgumentTypeError(f"crop must be HxW (e.g. 432x576), got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", nargs="+", metavar="DATA", help="training recordings: bags, DSEC or M3ED sequences")
    parser.add_argument("--out", required=True, help="output folder (checkpoints, logs)")
    parser.add_argument("--val", nargs="+", default=[], metavar="DATA", help="validation recordings (default: none)")
    parser.add_argument("--frames", type=_frame_range, default=None, metavar="START:STOP",
                        help="train on the frames with index in [START, STOP) of every DATA")
    parser.add_argument("--val-frames", type=_frame_range, default=None, metavar="START:STOP",
                        help="validate on the frames with index in [START, STOP) of every --val DATA")
    parser.add_argument("--crop", type=_crop, default=None, metavar="HxW",
                        help="random crop size (default 432x576; multiples of 12, of 24 for concentration)")
    parser.add_argument("--resume", nargs="?", const="", default=None, metavar="CKPT",
                        help="continue a run: OUT/last.pth, or the checkpoint given")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    group = parser.add_argument_group("training settings (TrainConfig)")
    defaults = TrainConfig()
    for name, typ, default, description, choices in field_specs(TrainConfig):
        flags = (f"--{name.replace('_', '-')}",) + ALIASES.get(name, ())
        help_text = f"{description} (default: {getattr(defaults, name)})"
        if typ is bool:
            group.add_argument(*flags, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            group.add_argument(*flags, dest=name, type=typ, choices=choices, default=None, help=help_text,
                               metavar=None if choices else {int: "N", float: "X"}.get(typ, "VALUE"))


def _explicit_settings(args: argparse.Namespace) -> dict:
    values = {name: getattr(args, name) for name, *_ in field_specs(TrainConfig) if getattr(args, name) is not None}
    if args.crop is not None:
        values["crop_height"], values["crop_width"] = args.crop
    return values


def _stored_settings(path: Path) -> dict:
    """The TrainConfig fields stored in a checkpoint's ``args`` (fields this version does not know are dropped)."""
    from levstereo_core.backbones import load_checkpoint

    stored = load_checkpoint(path).args or {}
    known = {name for name, *_ in field_specs(TrainConfig)}
    return {k: v for k, v in stored.items() if k in known}


def main(args: argparse.Namespace) -> int:
    from levstereo_core.backbones.checkpoint import CheckpointError
    from levstereo_core.evaluation.sources import SourceError, open_source

    out = Path(args.out)
    resume_path = None
    settings: dict = {}
    try:
        if args.resume is not None:
            resume_path = Path(args.resume) if args.resume else out / "last.pth"
            settings.update(_stored_settings(resume_path))
        settings.update(_explicit_settings(args))
        config = from_mapping(TrainConfig, settings)
    except (ConfigError, CheckpointError) as exc:
        print(f"levstereo train: {exc}", file=sys.stderr)
        return 2
    try:
        train_sources = [open_source(p) for p in args.data]
        val_sources = [open_source(p) for p in args.val]
    except (SourceError, OSError, ValueError) as exc:
        print(f"levstereo train: {exc}", file=sys.stderr)
        return 2

    from levstereo_core.training.dataset import TrainingDataError
    from levstereo_core.training.loop import Trainer, TrainingError

    try:
        trainer = Trainer(config, train_sources, out, val_sources=val_sources, frame_range=args.frames,
                          val_frame_range=args.val_frames, progress=not args.no_progress)
        if resume_path is not None:
            trainer.resume(resume_path)
        result = trainer.fit()
    except (TrainingDataError, CheckpointError, ConfigError) as exc:
        print(f"levstereo train: {exc}", file=sys.stderr)
        return 2
    except TrainingError as exc:
        print(f"levstereo train: {exc}", file=sys.stderr)
        return 1
    print(f"{'epoch':>5} {'steps':>5} {'loss':>9} {'1PE':>7} {'2PE':>7} {'MAE':>7}")
    for r in result.epochs:
        v = r.validation or {}
        cells = [f"{v[k]:7.2f}" if k in v else f"{'-':>7}" for k in ("1PE", "2PE")]
        cells.append(f"{v['MAE']:7.3f}" if "MAE" in v else f"{'-':>7}")
        print(f"{r.epoch:5d} {r.steps:5d} {r.loss:9.4f} " + " ".join(cells))
    if result.final_checkpoint is not None:
        print(f"weights: {result.final_checkpoint}  (resumable: {out / 'last.pth'})")
    return 0
