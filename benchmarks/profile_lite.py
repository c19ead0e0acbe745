"""Where the lite network's forward time goes: ``torch.profiler`` over a few 480×640 forwards, per operator and
input shape, in ms per forward (self CPU time, all threads).

    python benchmarks/profile_lite.py [--representation mdes] [--width full|half] [--threads N] [--forwards 10]
        [--rows 25]

Random stacks (30 % non-zero values) with the shipped baseline weights of the representation, under inference
mode; the median wall time of unprofiled forwards comes first. The profiler inflates some operators: at half width
on one thread it put the two input layout copies (``aten::copy_``) at 13 ms each, and the same copy timed alone
took 4 ms (docs/lite.md, "Memory layout").
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from levstereo_core.backbones import make_backbone
from levstereo_core.backbones.nn.lite_net import LITE_WIDTHS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--representation", default="mdes")
    parser.add_argument("--width", default="full", choices=tuple(LITE_WIDTHS))
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--forwards", type=int, default=10)
    parser.add_argument("--rows", type=int, default=25)
    args = parser.parse_args()
    backbone = make_backbone("lite", representation=args.representation, weights="baseline", width=args.width,
                             num_threads=args.threads)
    network = backbone.network.eval()
    rng = np.random.default_rng(0)
    stacks = [np.where(rng.random((backbone.in_channels, 480, 640)) < 0.3,
                       rng.random((backbone.in_channels, 480, 640)), 0).astype(np.float32) for _ in range(2)]
    left, right = (torch.from_numpy(s)[None] for s in stacks)
    with torch.inference_mode():
        for _ in range(3):
            network(left, right)
        walls = []
        for _ in range(args.forwards):
            t0 = time.perf_counter()
            network(left, right)
            walls.append(time.perf_counter() - t0)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for _ in range(args.forwards):
                network(left, right)
    print(f"lite {args.representation} 480x640, width {args.width}, torch {torch.get_num_threads()} threads: forward "
          f"wall median {np.median(walls) * 1e3:.1f} ms (unprofiled)")
    events = sorted(prof.key_averages(group_by_input_shape=True), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events) / args.forwards / 1e3
    print(f"self CPU per forward, all operators: {total:.1f} ms\n| operator | ms per forward | calls per forward | "
          "input shapes |\n|---|---:|---:|---|")
    for e in events[:args.rows]:
        print(f"| {e.key} | {e.self_cpu_time_total / args.forwards / 1e3:.2f} | {e.count // args.forwards} | "
              f"{str(e.input_shapes)[:90]} |")


if __name__ == "__main__":
    main()
