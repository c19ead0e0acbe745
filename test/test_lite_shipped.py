"""The shipped lite weights: present for mdes, histogram and voxel grid (baseline, BTH, VSH) at both widths, small,
with their provenance, trained on training seeds only, and far better than untrained weights on frames of the
sample bag."""
from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import pytest

from levstereo_core.backbones import make_backbone
from levstereo_core.backbones.lite import MODELS_DIR, SHIPPED_VARIANTS, provenance, shipped_name, shipped_path
from levstereo_core.backbones.nn.lite_net import LITE_WIDTHS
from levstereo_core.evaluation.runner import evaluate_cell, select_frames
from levstereo_core.evaluation.sources import open_source
from levstereo_core.pipeline import FusionConfig
from levstereo_core.training.scenes import FIRST_TRAINING_SEED

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_REPRESENTATIONS = ("mdes", "histogram", "voxelgrid")  # at every width


def test_every_model_is_shipped_with_its_provenance():
    models = provenance()["models"]
    total = 0
    for width in LITE_WIDTHS:
        for rep, variant in itertools.product(SHIPPED_REPRESENTATIONS, SHIPPED_VARIANTS):
            path = shipped_path(rep, variant, width)
            assert path.is_file(), path
            total += path.stat().st_size
            entry = models[shipped_name(rep, variant, width)]
            assert entry["representation"] == rep
            assert entry["trained_with"] == ("none" if variant == "baseline" else variant)
            assert entry["settings"].get("lite_width", "full") == width
            assert entry["train_seeds"] and min(entry["train_seeds"] + entry["val_seeds"]) >= FIRST_TRAINING_SEED
            assert entry["validation"]["frames"] > 0
            backbone = make_backbone("lite", representation=rep, weights=variant, width=width, device="cpu")
            assert backbone.trained_with == entry["trained_with"]
    assert total <= 20 * 2**20
    assert sum(p.stat().st_size for p in MODELS_DIR.iterdir()) <= 20 * 2**20


@pytest.mark.usefixtures("single_torch_thread")
@pytest.mark.parametrize("method,width", [("bth", "full"), ("none", "full"), ("bth", "half"), ("none", "half")])
def test_shipped_mdes_weights_on_the_sample_bag(method, width):
    """The shipped weights are far better than untrained ones on frames of the sample bag, and their MAE is below
    the classical matcher's (lite is dense; classical's invalid pixels count as 0). Their 1PE and 2PE are not
    below classical's yet: the README's learned-backbone results give the numbers."""
    source = open_source(ROOT / "bags" / "sample")
    frames = select_frames(source.frames(0), (4, 12))  # the moving part before the static second
    base = replace(FusionConfig(), num_events=125_000)  # the paper's 500 000 at 640x480, scaled to 320x240
    trained = make_backbone("lite", representation="mdes", weights="auto", fusion_method=method, width=width,
                            device="cpu")
    untrained = make_backbone("lite", representation="mdes", weights="none", width=width, device="cpu")
    ours, count, _ = evaluate_cell(source, frames, "mdes", method, trained, base_config=base)
    reference, _, _ = evaluate_cell(source, frames, "mdes", method, untrained, base_config=base)
    assert count == len(frames) >= 6
    # trained at 640x480 (f = 580 px), the models meet the sample bag's half-size disparities here (f = 290 px)
    assert ours["2PE"] < reference["2PE"] - 10, (ours, reference)
    assert ours["MAE"] < 0.5 * reference["MAE"], (ours, reference)
    classical, _, _ = evaluate_cell(source, frames, "mdes", method, make_backbone("classical"), base_config=base)
    assert ours["MAE"] < 0.8 * classical["MAE"], (ours, classical)
