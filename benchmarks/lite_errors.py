"""Where lite's errors are, against classical on the same frames: the share of pixels per error band, how often
classical is within 1 px where lite is not, and the 1PE / 2PE of a per-pixel combination of the two.

    python benchmarks/lite_errors.py BAG [--representation mdes] [--methods vsh bth] [--agree-px 1 2 3 5]

For every method, the shipped lite model retrained with it (``weights = auto``) and classical with BTH run
through the evaluation pipeline (the one of ``levstereo eval``, SBN 500 000 events) on every GT frame of ``BAG``.
Errors are over the valid GT pixels; a pixel without a prediction counts as an error (the official protocol).
The combination takes classical's value where it has one within ``--agree-px`` of lite's, else lite's: an upper
reference for what a finer refinement of lite could gain, at the cost of running both matchers. The regional share
is the part of lite's 1–2 px errors that lie where the mean signed error over a ``REGION_PX`` square exceeds
``REGIONAL_OFFSET_PX``: offsets of whole surfaces rather than pixel noise.
"""
from __future__ import annotations

import argparse

import numpy as np
from scipy.ndimage import uniform_filter

from levstereo_core.backbones import make_backbone
from levstereo_core.evaluation.metrics import valid_gt_mask
from levstereo_core.evaluation.runner import evaluate_cell
from levstereo_core.evaluation.sources import open_source
from levstereo_core.pipeline import FusionConfig

BANDS_PX = (1.0, 2.0, 3.0)
REGION_PX = 15
REGIONAL_OFFSET_PX = 0.8


def absolute_errors(disparity: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """|prediction − GT| over the valid GT pixels, ``inf`` where there is no prediction (0)."""
    return np.where(disparity > 0, np.abs(disparity - gt), np.inf)[valid_gt_mask(gt)]


def regional_band_errors(disparity: np.ndarray, gt: np.ndarray) -> tuple[int, int]:
    """(pixels off by (1, 2] px, those of them where the mean signed error of the valid GT pixels of the
    ``REGION_PX`` square around them exceeds ``REGIONAL_OFFSET_PX``). Pixels without a prediction are left out."""
    valid = valid_gt_mask(gt) & (disparity > 0)
    signed = np.where(valid, disparity - gt, 0.0)
    band = valid & (np.abs(signed) > 1) & (np.abs(signed) <= 2)
    weight = uniform_filter(valid.astype(np.float64), REGION_PX, mode="constant")
    mean = uniform_filter(signed.astype(np.float64), REGION_PX, mode="constant") / np.maximum(weight, 1e-12)
    return int(band.sum()), int((band & (np.abs(mean) > REGIONAL_OFFSET_PX)).sum())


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
        band, regional = np.sum([regional_band_errors(d, g) for d, g in lite], axis=0)
        print(f"  of those off by (1, 2] px, {100 * regional / max(band, 1):.1f} % lie where the mean signed error "
              f"over {REGION_PX} x {REGION_PX} px exceeds {REGIONAL_OFFSET_PX:g} px")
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
