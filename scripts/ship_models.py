"""Copy the trained lite runs into the repository with their provenance.

    python scripts/ship_models.py RUNS_DIR levstereo_core/models/lite [--merge] [--final] [--command TEXT]

For every run ``RUNS_DIR/NAME/best.pth`` (``--final``: ``final.pth``) it writes ``NAME.pth`` (weights only, no
optimizer state) and one ``provenance.json``: per model the data (recordings and simulator seeds), the training
settings, the commit the code was at, the validation metrics of every epoch and of the shipped epoch. NAME is the
shipped model's name, ``<representation>_<variant>`` or, at half width, ``<representation>_<variant>_half``
(``levstereo_core.backbones.lite.shipped_name``).

``--merge`` keeps the existing ``provenance.json`` and replaces a model only when its run's best validation 1PE is
lower than the shipped one's (on the same validation recordings); each replaced entry records its own commit and
``--command``. A run whose weights are already shipped byte for byte keeps its entry, so shipping an OUT again
after training one more of its models leaves the provenance of the others as it was.

``--final`` ships each run's final weights, the end of its learning-rate schedule, instead of the epoch with the
lowest validation 1PE, and with ``--merge`` replaces the shipped model whatever its validation 1PE. On the 38
validation frames of the shipped models the 1PE moved by up to 2.3 points from one of the last epochs to the next,
where the learning rate is near zero, so picking the lowest one mostly picks noise (docs/training.md).
"""
from __future__ import annotations

import argparse
import filecmp
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=True).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _seeds(paths: list[str]) -> list[int]:
    return [int(m.group(1)) for p in paths if (m := re.search(r"seed(\d+)$", str(p)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path)
    parser.add_argument("target", type=Path)
    parser.add_argument("--merge", action="store_true")
    parser.add_argument("--final", action="store_true", help="ship final.pth instead of the best validation epoch")
    parser.add_argument("--command", default="bash scripts/train_models.sh")
    args = parser.parse_args()
    runs, target = args.runs, args.target
    target.mkdir(parents=True, exist_ok=True)
    shipped = target / "provenance.json"
    if args.merge and shipped.is_file():
        provenance = json.loads(shipped.read_text())
    else:
        provenance = {"commit": _commit(), "command": args.command, "models": {}}
    weights = "final.pth" if args.final else "best.pth"
    for run in sorted(p for p in runs.iterdir() if (p / weights).is_file()):
        config = json.loads((run / "config.json").read_text())
        summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
        epochs = summary.get("epochs", [])
        validated = [e for e in epochs if e.get("validation") and e["epoch"] > 0]
        if args.final:
            chosen = max(validated, key=lambda e: e["epoch"], default=None)
            if chosen is not None and chosen["epoch"] != max(e["epoch"] for e in epochs):
                raise SystemExit(f"{run.name}: the final epoch was not validated; ship it with its validation")
        else:
            chosen = min(validated, key=lambda e: e["validation"]["1PE"], default=None)
        old = provenance["models"].get(run.name) if args.merge else None
        shipped_file = target / f"{run.name}.pth"
        if old is not None and shipped_file.is_file() and filecmp.cmp(run / weights, shipped_file, shallow=False):
            print(f"{run.name}: already shipped, entry kept")
            continue
        keep_shipped = old is not None and not args.final and (
            chosen is None or bool(old.get("validation") and old["validation"]["1PE"] <= chosen["validation"]["1PE"]))
        if keep_shipped:
            print(f"{run.name}: kept the shipped model (validation 1PE {old['validation']['1PE']:.2f}; this run: "
                  f"{chosen['validation']['1PE'] if chosen else 'none':.5})")
            continue
        shutil.copyfile(run / weights, target / f"{run.name}.pth")
        settings = config["config"]
        provenance["models"][run.name] = {
            "file": f"{run.name}.pth",
            "representation": settings["representation"],
            "trained_with": settings["fusion"],
            "initialised_from": settings.get("init_checkpoint") or "seeded init",
            "train_seeds": _seeds(config["train_data"]),
            "val_seeds": _seeds(config["val_data"]),
            "train_frames": config["train_frames"],
            "val_frames": config["val_frames"],
            "settings": settings,
            "torch": config.get("torch"),
            "shipped_epoch": chosen["epoch"] if chosen else None,
            "selection": "final epoch" if args.final else "lowest validation 1PE",
            "validation": chosen["validation"] if chosen else None,
            "validation_per_epoch": {e["epoch"]: e["validation"] for e in epochs if e.get("validation")},
            "train_seconds": sum(e.get("seconds", 0.0) for e in epochs),
            **({"commit": _commit(), "command": args.command, "replaced": old} if args.merge else {}),
        }
        print(f"{run.name}: epoch {provenance['models'][run.name]['shipped_epoch']}, "
              f"val {provenance['models'][run.name]['validation']}")
    (target / "provenance.json").write_text(json.dumps(provenance, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
