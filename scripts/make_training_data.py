"""Simulate the training / validation recordings of the shipped learned models (seeds >= 100 000).

    python scripts/make_training_data.py OUT_DIR --seeds 100000:100020 [--jobs 2]

One bag per seed, ``OUT_DIR/seed<N>``, from ``levstereo_core.training.scenes.training_scene``; a bag that already
exists is kept (reruns resume).
"""
from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from levstereo_core.data.bagio.writer import BagExistsError
from levstereo_core.data.sim.cli import run
from levstereo_core.training.scenes import training_scene


def _seeds(text: str) -> list[int]:
    start, _, stop = text.partition(":")
    return list(range(int(start), int(stop))) if stop else [int(start)]


def _simulate(seed: int, out_dir: Path) -> str:
    bag = out_dir / f"seed{seed}"
    if (bag / "metadata.yaml").exists():
        return f"{bag}: exists"
    try:  # the writer fills a temporary folder and moves it into place when the bag is complete
        summary = run(training_scene(seed), bag)
    except BagExistsError:  # another run finished it meanwhile
        return f"{bag}: exists"
    return f"{bag}: {summary.get('seconds', 0):.0f} s"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seeds", action="append", required=True, help="START:STOP (repeatable)")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    seeds = [s for text in args.seeds for s in _seeds(text)]
    with ProcessPoolExecutor(args.jobs) as pool:
        for line in pool.map(_simulate, seeds, [args.out_dir] * len(seeds)):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
