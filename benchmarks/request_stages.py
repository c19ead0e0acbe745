"""Where one fusion_node request's inference time goes, offline: ``FusionPipeline.run`` on the node benchmark's
scene (``benchmarks.random_dots``: 500 000 random-dot events per view at 640×480, 3 000 hints of a scan 30 ms
old), stage by stage, median of ``--requests`` runs after three warm-up runs.

    python benchmarks/request_stages.py [--backbone lite] [--method bth] [--representation mdes] [--threads 1]
        [-p lite.width=half -p lite.compile=true ...]

The stages are those fusion_node reports as ``stage_<stage>_ms_*`` (docs/reliability_nodes.md), without the
history windows: the events come as two ready windows. ``-p NAME=VALUE`` (YAML values) sets fields of the
backbone's config by their node parameter names (``lite.width``), ``--threads`` the torch CPU threads.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from benchmarks.nodes import parse_params
from benchmarks.random_dots import H, W, hint_image, random_dot_events
from levstereo_core.backbones import backbone_config_type
from levstereo_core.config import from_mapping
from levstereo_core.lidar.geometry import HintMap
from levstereo_core.pipeline import FusionConfig, FusionPipeline
from levstereo_core.plan import make_plan_backbone, resolve_plan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backbone", default="lite")
    parser.add_argument("--method", default="bth")
    parser.add_argument("--representation", default="mdes")
    parser.add_argument("--events", type=int, default=500_000, help="events per view")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--requests", type=int, default=15)
    parser.add_argument("-p", dest="param", action="append", default=[], metavar="NAME=VALUE")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(1)
    left, right = random_dot_events(rng, int(args.events * 1.12), 0, 100_000_000)
    left, right = left[-args.events:], right[-args.events:]
    t_d = int(max(left.t[-1], right.t[-1]))
    hints = HintMap(disparity=hint_image(rng), t_z=t_d - 30_000_000)
    fusion = FusionConfig(method=args.method, representation=args.representation, num_events=args.events)
    prefix = f"{args.backbone}."
    settings = {}
    for name, value in parse_params(args.param).items():
        if not name.startswith(prefix):
            raise SystemExit(f"-p {name}: only {prefix}* parameters are taken here")
        settings[name[len(prefix):]] = value
    # the node's path: the plan derives the backbone's representation and fusion from the fusion config
    plan = resolve_plan(fusion, backbone=args.backbone,
                        backbone_config=from_mapping(backbone_config_type(args.backbone), settings))
    backbone = make_plan_backbone(plan)
    pipeline = FusionPipeline(plan, H, W, backbone)
    if hasattr(backbone, "prepare"):
        backbone.prepare(H, W)
    for _ in range(3):
        pipeline.run(left, right, hints, t_d)
    rows = []
    for _ in range(args.requests):
        t0 = time.perf_counter()
        result = pipeline.run(left, right, hints, t_d)
        rows.append({**result.timings_ms, "wall": (time.perf_counter() - t0) * 1e3})
    options = " ".join(args.param) or "its defaults"
    print(f"{args.backbone} ({options}), {args.method}, {args.representation}, {len(left)} + {len(right)} events, "
          f"{H}x{W}, torch {torch.get_num_threads()} threads: medians of {args.requests} requests")
    print("| stage | ms |\n|---|---:|")
    for stage in rows[0]:
        print(f"| {stage} | {np.median([r[stage] for r in rows]):.2f} |")


if __name__ == "__main__":
    main()
