"""Where lite's errors are, against classical on the same frames: the share of pixels per error band, how often
classical is within 1 px where lite is not, and the 1PE / 2PE of a per-pixel combination of the two.

    python benchmarks/lite_errors.py BAG [--representation mdes] [--methods vsh bth] [--agree-px 1 2 3 5]

For every method, the shipped lite model retrained with it (``weights = auto``) and classical with BTH run
through the evaluation pipeline (the one of ``levstereo eval``, SBN 500 000 events) on every GT frame of ``BAG``.
Errors are over the valid GT pixels; a pixel without a prediction counts as an error (the official protocol).
The combination takes classical's value where it has one within ``--agree-px`` of lite's, else lite's: an upper
reference for what a finer refinement of lite could gain, at the cost of running both matchers.
"""
from __future__ import annotations

import argparse

import numpy as np

from levstereo_core.backbones import make_backbone
from levstereo_core.evaluation.metrics import valid_gt_mask
from levstereo_core.evaluation.runner import evaluate_cell
from levstereo_core.evaluation.sources import open_source
from levstereo_core.pipeline import FusionConfig

BANDS_PX = (1.0, 2.0, 3.0)


def absolute_errors(disparity: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """|prediction − GT| over the valid GT pixels, ``inf`` where there is no prediction (0)."""
    return np.where(disparity > 0, np.abs(disparity - gt), np.inf)[valid_gt_mask(gt)]


def combine(lite: np.ndarray, classical: np.ndarray, agree_px: float) -> np.ndarray:
    """Classical's disparity where it has one within ``agree_px`` of lite's, lite's elsewhere."""
    return np.where((classical > 0) & (np.abs(classical - lite) <= agree_px), classical, lite)


def predictions(source, representation: str, method: str, backbone) -> list[tuple[np.ndarray, np.ndarray]]:
    """(disparity, GT) of every frame ``evaluate_cell`` serves."""
    out: list[tuple[np.ndarray, np.ndarray]] = []
    evaluate_cell(source, list(source.frames()), representation, method, backbone,
                  base_config=FusionConfig(num_events=500_000),
                  on_frame=lambda o: out.append((o.disparity, o.frame.gt)))
    return out


def shares(errors: np.ndarray) -> str:
    over = ", ".join(f"> {t:g} px {100 * np.mean(errors > t):.2f} %" for t in BANDS_PX)
    return f"{over}; in (1, 2] px {100 * np.mean((errors > 1) & (errors <= 2)):.2f} %"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag")
    parser.add_argument("--representation", default="mdes")
    parser.add_argument("--methods", nargs="+", default=["vsh", "bth"])
    parser.add_argument("--agree-px", nargs="+", type=float, default=[1.0, 2.0, 3.0, 5.0])
    args = parser.parse_args()
    source = open_source(args.bag)
    classical = predictions(source, args.representation, "bth",
                            make_backbone("classical", max_disparity=192))
    e_classical = np.concatenate([absolute_errors(d, g) for d, g in classical])
    print(f"classical + BTH: {shares(e_classical)}; no prediction {100 * np.mean(np.isinf(e_classical)):.2f} %")
    for method in args.methods:
        backbone = make_backbone("lite", representation=args.representation, fusion_method=method)
        lite = predictions(source, args.representation, method, backbone)
        if len(lite) != len(classical):
            raise SystemExit(f"lite + {method} served {len(lite)} frames, classical {len(classical)}")
        e_lite = np.concatenate([absolute_errors(d, g) for d, g in lite])
        print(f"lite {backbone.weights_path.name} + {method}: {shares(e_lite)}; no prediction "
              f"{100 * np.mean(np.isinf(e_lite)):.2f} %")
        off = (e_lite > 1) & (e_lite <= 2)
        print(f"  where lite is off by (1, 2] px, classical is within 1 px at "
              f"{100 * np.mean(e_classical[off] <= 1):.1f} % and has no prediction at "
              f"{100 * np.mean(np.isinf(e_classical[off])):.1f} %")
        for agree in args.agree_px:
            e = np.concatenate([absolute_errors(combine(dl, dc, agree), g)
                                for (dl, g), (dc, _) in zip(lite, classical)])
            print(f"  combined (classical where within {agree:g} px of lite): 1PE {100 * np.mean(e > 1):.2f} %, "
                  f"2PE {100 * np.mean(e > 2):.2f} %")


if __name__ == "__main__":
    main()
