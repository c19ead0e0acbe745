"""The lite backbone: the backbone contract for every representation and fusion, the network's pieces against
plain references, checkpoints that are refused when they do not fit, training that learns, and the shipped
weights against the classical matcher on the sample bag."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from levstereo_core.backbones import make_backbone
from levstereo_core.backbones import lite as lite_module
from levstereo_core.backbones.checkpoint import CheckpointError
from levstereo_core.backbones.secff import REPRESENTATION_CHANNELS
from levstereo_core.config import ConfigError
from levstereo_core.fusion.inputs import warp_hints_to_right
from levstereo_core.backbones.nn.lite_net import (_CHANNEL_PLAN, LiteStereoNet, channel_scales, convex_upsample,
                                                  narrowed_state_dict, warp_hints_to_right_torch)
from levstereo_core.training.config import TrainConfig
from levstereo_core.training.loop import Trainer, TrainingError

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def _stacks(channels: int, h: int, w: int, seed: int = 0, shift: int = 5):
    rng = np.random.default_rng(seed)
    left = (rng.random((channels, h, w)) < 0.2).astype(np.float32) * rng.random((channels, h, w)).astype(np.float32)
    right = np.zeros_like(left)
    right[:, :, :-shift] = left[:, :, shift:]
    return left, right


# --------------------------------------------------------------------------------------------- contract
@pytest.mark.parametrize("representation", sorted(REPRESENTATION_CHANNELS))
def test_every_representation_gives_an_hw_float32_disparity(representation):
    backbone = make_backbone("lite", representation=representation, weights="none", device="cpu")
    channels = REPRESENTATION_CHANNELS[representation]
    left, right = _stacks(channels, 45, 70)  # not multiples of 8: padded, then cropped back
    out = backbone.predict(left, right)
    assert out.shape == (45, 70) and out.dtype == np.float32
    assert np.isfinite(out).all() and (out >= 0).all()


def test_bad_stacks_and_settings_are_refused():
    backbone = make_backbone("lite", representation="histogram", weights="none", device="cpu")
    left, right = _stacks(2, 16, 16)
    with pytest.raises(ValueError, match="has 1 channels but the 'histogram' lite network expects 2"):
        backbone.predict(left[:1], right[:1])
    with pytest.raises(ValueError, match="NaN"):
        backbone.predict(np.full_like(left, np.nan), right)
    with pytest.raises(ValueError, match="differ in shape"):
        backbone.predict(left, right[:, :8])
    with pytest.raises(ConfigError, match="multiple of 8"):
        make_backbone("lite", max_disparity=100, weights="none")
    with pytest.raises(ConfigError, match="weights"):
        make_backbone("lite", weights="best")


@pytest.mark.parametrize("fusion", ["guided", "concat", "guided_concat"])
def test_in_network_fusions_use_the_hints(fusion):
    backbone = make_backbone("lite", representation="mdes", fusion=fusion, weights="none", device="cpu", seed=1)
    left, right = _stacks(12, 32, 64)
    hints = np.zeros((32, 64), np.float32)
    hints[::4, ::3] = 5.0
    without = backbone.predict(left, right, np.zeros_like(hints))
    with_hints = backbone.predict(left, right, hints)
    assert not np.array_equal(without, with_hints)
    plain = make_backbone("lite", representation="mdes", weights="none", device="cpu", seed=1)
    # fusion none ignores hints
    np.testing.assert_array_equal(plain.predict(left, right, hints), plain.predict(left, right))


# --------------------------------------------------------------------------------------------- pieces
def test_torch_hint_warp_equals_the_numpy_one():
    rng = np.random.default_rng(3)
    hints = np.where(rng.random((20, 40)) < 0.2, rng.uniform(0.5, 30, (20, 40)), 0).astype(np.float32)
    hints[5, 10] = 10.5  # ties: both round half to even
    hints[6, 12], hints[6, 13] = 4.0, 5.0  # two hints landing on one right pixel: the larger disparity wins
    expected = warp_hints_to_right(hints)
    got = warp_hints_to_right_torch(torch.from_numpy(hints)[None, None])[0, 0].numpy()
    np.testing.assert_array_equal(got, expected)


def test_inference_stem_with_folded_scales_equals_the_training_stem():
    net = LiteStereoNet(12)
    x = torch.rand(2, 12, 32, 48) * torch.tensor([0.0, 1, 5, 100, 1e-3, 2, 3, 4, 5, 6, 7, 8]).view(1, 12, 1, 1)
    with torch.no_grad():
        folded = net.tower.stem(x, False)
    with torch.enable_grad():
        scaled = net.tower.stem(x, False).detach()
    torch.testing.assert_close(folded, scaled, rtol=1e-5, atol=1e-5)
    scales = channel_scales(x)
    assert scales[0, 0] == 1.0  # an empty channel is left as it is
    rms = x[0, 3].pow(2).mean().sqrt()
    torch.testing.assert_close(scales[0, 3], 1 / rms)


def test_compiled_predict_equals_the_uncompiled_one():
    left, right = _stacks(12, 24, 48)
    eager = make_backbone("lite", representation="mdes", weights="baseline", device="cpu")
    compiled = make_backbone("lite", representation="mdes", weights="baseline", device="cpu", compile=True)
    compiled.prepare(24, 48)
    assert compiled.compiled and compiled._compiled is not None
    np.testing.assert_allclose(compiled.predict(left, right), eager.predict(left, right), atol=1e-4)


def test_a_failed_compile_is_logged_and_predict_runs_uncompiled(monkeypatch, caplog):
    def broken_compile(module, **kwargs):
        def call(*args):
            raise RuntimeError("no C++ compiler")
        return call

    monkeypatch.setattr(torch, "compile", broken_compile)
    left, right = _stacks(12, 16, 32)
    backbone = make_backbone("lite", representation="mdes", weights="baseline", device="cpu", compile=True)
    with caplog.at_level("WARNING", logger="levstereo.lite"):
        disparity = backbone.predict(left, right)
    assert not backbone.compiled and backbone.compile_failed
    assert "no C++ compiler" in caplog.text and "uncompiled" in caplog.text
    eager = make_backbone("lite", representation="mdes", weights="baseline", device="cpu")
    np.testing.assert_array_equal(disparity, eager.predict(left, right))
    with pytest.raises(ValueError, match="channels"):  # bad input still raises, compiled or not
        backbone.predict(left[:3], right[:3])


def test_convex_upsampling_of_a_constant_map_is_that_map_times_the_factor():
    disparity = torch.full((1, 5, 7), 3.0)
    mask = torch.randn(1, 16 * 9, 5, 7)
    up = convex_upsample(disparity, mask, 4)
    assert up.shape == (1, 20, 28)
    # interior: a convex combination of equal values; the border mixes in the zero padding
    torch.testing.assert_close(up[:, 4:-4, 4:-4], torch.full((1, 12, 20), 12.0))


def test_reference_convex_upsampling():
    torch.manual_seed(0)
    disparity = torch.rand(1, 3, 4) * 10
    mask = torch.randn(1, 9 * 4, 3, 4)
    got = convex_upsample(disparity, mask, 2)
    padded = torch.nn.functional.pad(disparity[0] * 2, (1, 1, 1, 1))
    weights = torch.softmax(mask[0].view(9, 2, 2, 3, 4), dim=0)
    expected = torch.zeros(6, 8)
    for y in range(3):
        for x in range(4):
            patch = padded[y:y + 3, x:x + 3].reshape(9)
            for i in range(2):
                for j in range(2):
                    expected[2 * y + i, 2 * x + j] = (weights[:, i, j, y, x] * patch).sum()
    torch.testing.assert_close(got[0], expected)


# --------------------------------------------------------------------------------------------- width
@pytest.mark.parametrize("fusion,concentration", [("none", False), ("concat", False), ("none", True)])
def test_narrowing_covers_every_convolution_and_keeps_the_strongest_channels(fusion, concentration):
    torch.manual_seed(0)
    full = LiteStereoNet(12, max_disparity=48, fusion=fusion, concentration=concentration)
    half = LiteStereoNet(12, max_disparity=48, fusion=fusion, concentration=concentration, width="half")
    convolutions = {name[:-len(".weight")] for name, value in full.state_dict().items()
                    if value.dim() == 4 and not name.startswith("concentration_net")}
    assert convolutions == {name for name, *_ in _CHANNEL_PLAN}
    count = lambda net: sum(p.numel() for n, p in net.named_parameters() if not n.startswith("concentration_net"))  # noqa: E731
    assert count(half) < 0.35 * count(full)
    state = full.state_dict()
    narrowed = narrowed_state_dict(state, half)
    half.load_state_dict(narrowed)  # every shape fits
    # the stem keeps the 8 of its 16 filters of largest norm, with all input channels
    norms = state["tower.down2.0.weight"].flatten(1).norm(dim=1)
    kept = torch.sort(torch.topk(norms, 8).indices).values
    torch.testing.assert_close(narrowed["tower.down2.0.weight"], state["tower.down2.0.weight"][kept])
    # the next convolution reads exactly those channels
    torch.testing.assert_close(narrowed["tower.down4.0.weight"].shape[1], 8)
    x = torch.rand(1, 12, 48, 64)
    assert [tuple(d.shape) for d in half(x, x)] == [(1, 6, 8), (1, 12, 16), (1, 48, 64)]


def test_a_half_width_checkpoint_is_refused_by_a_full_width_backbone_and_picked_by_name(monkeypatch, tmp_path):
    half = make_backbone("lite", representation="mdes", weights="none", width="half", device="cpu")
    path = half.save(tmp_path / "half.pth")
    loaded = make_backbone("lite", representation="mdes", checkpoint=str(path), width="half", device="cpu")
    left, right = _stacks(12, 24, 40)
    np.testing.assert_array_equal(loaded.predict(left, right), half.predict(left, right))
    with pytest.raises(CheckpointError, match="network width 'half'.*'full'"):
        make_backbone("lite", representation="mdes", checkpoint=str(path))
    with pytest.raises(ConfigError, match="width"):
        make_backbone("lite", representation="mdes", weights="none", width="quarter")
    monkeypatch.setattr(lite_module, "MODELS_DIR", tmp_path)
    half.save(tmp_path / "mdes_bth_half.pth")
    make_backbone("lite", representation="mdes", weights="none", device="cpu").save(tmp_path / "mdes_baseline.pth")
    pick = lambda **kw: lite_module.select_weights(lite_module.LiteConfig(representation="mdes", **kw)).name  # noqa: E731
    assert pick(weights="auto", fusion_method="bth", width="half") == "mdes_bth_half.pth"
    assert pick(weights="auto", fusion_method="bth") == "mdes_baseline.pth"  # no full-width bth model here
    with pytest.raises(CheckpointError, match="mdes_vsh_half.pth .*at width 'half'.*mdes: bth"):
        pick(weights="vsh", width="half")


# --------------------------------------------------------------------------------------------- checkpoints
def test_checkpoints_for_another_network_representation_or_fusion_are_refused(tmp_path):
    backbone = make_backbone("lite", representation="mdes", weights="none", device="cpu")
    path = backbone.save(tmp_path / "mdes.pth", levstereo={"training": {"fusion": "bth"}})
    loaded = make_backbone("lite", representation="mdes", checkpoint=str(path), device="cpu")
    assert loaded.trained_with == "bth"
    left, right = _stacks(12, 24, 40)
    np.testing.assert_array_equal(loaded.predict(left, right), backbone.predict(left, right))
    with pytest.raises(CheckpointError, match="representation 'mdes'.*'voxelgrid'"):
        make_backbone("lite", representation="voxelgrid", checkpoint=str(path))
    with pytest.raises(CheckpointError, match="in-network fusion 'no LiDAR input'.*'LiDAR input'"):
        make_backbone("lite", representation="mdes", fusion="concat", checkpoint=str(path))
    make_backbone("lite", representation="mdes", fusion="guided", checkpoint=str(path))  # Guided has no weights
    with pytest.raises(CheckpointError, match="not an SE-CFF network"):
        make_backbone("secff", representation="mdes", checkpoint=str(path))
    secff = make_backbone("secff", representation="mdes", device="cpu")
    secff_path = secff.save(tmp_path / "secff.pth")
    with pytest.raises(CheckpointError, match="not a lite network"):
        make_backbone("lite", representation="mdes", checkpoint=str(secff_path))


def test_missing_shipped_weights_name_what_is_shipped(monkeypatch, tmp_path):
    monkeypatch.setattr(lite_module, "MODELS_DIR", tmp_path)
    with pytest.raises(CheckpointError, match="no shipped lite weights tore_baseline.pth"):
        make_backbone("lite", representation="tore", weights="baseline")
    backbone = make_backbone("lite", representation="mdes", weights="none", device="cpu")
    backbone.save(tmp_path / "mdes_baseline.pth")
    backbone.save(tmp_path / "mdes_bth.pth")
    pick = lambda **kw: lite_module.select_weights(lite_module.LiteConfig(representation="mdes", **kw)).name  # noqa: E731
    assert pick(weights="auto", fusion_method="bth") == "mdes_bth.pth"
    assert pick(weights="auto", fusion_method="bth_single") == "mdes_bth.pth"
    assert pick(weights="auto", fusion_method="vsh") == "mdes_baseline.pth"  # no vsh model: the baseline
    assert pick(weights="auto", fusion_method="none") == "mdes_baseline.pth"


# --------------------------------------------------------------------------------------------- training
def test_training_lite_learns(tmp_path):
    from levstereo_core.cli import main
    from levstereo_core.evaluation.sources import open_source

    bag = tmp_path / "bag"
    assert main(["synth", str(bag), "--width", "96", "--height", "72", "--focal-px", "90", "--duration", "1.5",
                 "--seed", "3", "--quiet"]) == 0
    source = open_source(bag)
    config = TrainConfig(backbone="lite", batch_size=2, crop_height=32, crop_width=64, num_events=4000,
                         num_workers=0, warmup_epochs=0.0, cycle_epochs=2.0, schedule_unit="step",
                         learning_rate=3e-3, max_steps_per_epoch=8, epochs=2, log_every=1000, max_disparity=48,
                         validate_untrained=True, validate_every=2, checkpoint_every=2)
    trainer = Trainer(config, [source], tmp_path / "run", val_sources=[source], frame_range=(0, 12),
                      val_frame_range=(12, 14), log=None)
    result = trainer.fit()
    losses = result.step_losses
    assert np.mean(losses[-3:]) < 0.6 * np.mean(losses[:3]), losses
    untrained, trained = result.epochs[0].validation, result.epochs[-1].validation
    assert trained["MAE"] < 0.5 * untrained["MAE"], (untrained, trained)
    loaded = make_backbone("lite", checkpoint=str(tmp_path / "run" / "final.pth"), max_disparity=48, device="cpu")
    prepared, _ = trainer.val_dataset.prepare(0)
    np.testing.assert_array_equal(loaded.predict(prepared.left_stack, prepared.right_stack),
                                  trainer.backbone.predict(prepared.left_stack, prepared.right_stack))
    with pytest.raises(CheckpointError, match="holds 'lite' weights; this run trains 'secff'"):
        Trainer(TrainConfig(batch_size=2, crop_height=24, crop_width=48, num_events=4000, num_workers=0,
                            init_checkpoint=str(tmp_path / "run" / "final.pth")),
                [source], tmp_path / "other", frame_range=(0, 12), log=None)
    # weights of another representation: refused, unless the transfer is asked for (same channel count)
    transfer = dict(backbone="lite", representation="voxelgrid", batch_size=2, crop_height=32, crop_width=64,
                    num_events=4000, num_workers=0, max_disparity=48,
                    init_checkpoint=str(tmp_path / "run" / "final.pth"))
    with pytest.raises(CheckpointError, match="trained on 'mdes', not 'voxelgrid'.*--init-other-representation"):
        Trainer(TrainConfig(**transfer), [source], tmp_path / "voxel", frame_range=(0, 12), log=None)
    moved = Trainer(TrainConfig(**transfer, init_other_representation=True), [source], tmp_path / "voxel",
                    frame_range=(0, 12), log=None)
    moved_state = moved.backbone.network.state_dict()
    for name, value in trainer.backbone.network.state_dict().items():
        torch.testing.assert_close(moved_state[name], value, rtol=0, atol=0)
    # a half-width run starts from the full-width weights narrowed; it cannot resume a full-width run
    narrow = dict(backbone="lite", batch_size=2, crop_height=32, crop_width=64, num_events=4000, num_workers=0,
                  max_disparity=48, lite_width="half")
    narrowed = Trainer(TrainConfig(**narrow, init_checkpoint=str(tmp_path / "run" / "final.pth")), [source],
                       tmp_path / "half", frame_range=(0, 12), log=None)
    expected = narrowed_state_dict(trainer.backbone.network.state_dict(), narrowed.network)
    for name, value in narrowed.network.state_dict().items():
        torch.testing.assert_close(value, expected[name], rtol=0, atol=0)
    with pytest.raises(TrainingError, match="lite width 'full', this run uses 'half'"):
        Trainer(TrainConfig(**narrow), [source], tmp_path / "half2", frame_range=(0, 12),
                log=None).resume(tmp_path / "run" / "last.pth")
    with pytest.raises(CheckpointError, match="narrower than this run's 'full'"):
        Trainer(TrainConfig(**{**narrow, "lite_width": "full"}, init_checkpoint=str(narrowed.backbone.save(
            tmp_path / "half.pth"))), [source], tmp_path / "wide", frame_range=(0, 12), log=None)
    with pytest.raises(ConfigError, match="lite_width 'half' applies to the lite backbone only"):
        TrainConfig(lite_width="half")


# --------------------------------------------------------------------------------------------- evaluation
def test_eval_gives_the_pretrained_and_the_retrained_tables(tmp_path, capsys):
    import json

    from levstereo_core.cli import main

    bag = tmp_path / "bag"
    assert main(["synth", str(bag), "--width", "96", "--height", "72", "--focal-px", "90", "--duration", "1.2",
                 "--seed", "5", "--quiet", "--gt-offsets-ms", "13"]) == 0
    weights = tmp_path / "weights"
    for seed, variant in enumerate(("baseline", "bth", "vsh")):
        make_backbone("lite", representation="mdes", weights="none", seed=seed, max_disparity=48).save(
            weights / f"mdes_{variant}.pth", levstereo={"training": {"fusion": variant.replace("baseline", "none")}})
    out = tmp_path / "eval"
    assert main(["eval", str(bag), "--backbone", "lite", "--checkpoint-dir", str(weights), "--max-disparity", "48",
                 "--representations", "mdes", "--num-events", "4000", "--offsets-ms", "13", "--no-progress",
                 "--frames", "6:9", "--out", str(out)]) == 0
    pre = json.loads((out / "pretrained" / "summary.json").read_text())
    re_ = json.loads((out / "retrained" / "summary.json").read_text())
    assert {Path(p).name for p in pre["weights"].values()} == {"mdes_baseline.pth"}
    assert {k: Path(v).name for k, v in re_["weights"].items()} == {
        "mdes/baseline": "mdes_baseline.pth", "mdes/vsh": "mdes_vsh.pth", "mdes/bth": "mdes_bth.pth",
        "mdes/bth_single": "mdes_bth.pth"}
    tables = (out / "tables.md").read_text()
    assert "pretrained: guided" in tables and "retrained: bth_single" in tables and "| retrained: guided" not in tables
    for protocol in ("pretrained", "retrained"):
        assert (out / protocol / "table.md").is_file()
        rows = (out / protocol / "offsets.csv").read_text().splitlines()
        assert rows[0] == "method,offset_ms,1PE,frames" and len(rows) > 2
    # the retrained cells differ from the pre-trained ones where the weights differ
    pre_rows = {r.split(",")[1]: r for r in (out / "pretrained" / "table.csv").read_text().splitlines()[1:]}
    re_rows = {r.split(",")[1]: r for r in (out / "retrained" / "table.csv").read_text().splitlines()[1:]}
    assert pre_rows["baseline"] == re_rows["baseline"] and pre_rows["bth"] != re_rows["bth"]
    capsys.readouterr()
    assert main(["eval", str(bag), "--backbone", "secff", "--protocol", "retrained", "--representations", "mdes",
                 "--no-progress", "--out", str(tmp_path / "x")]) == 2
    assert "no baseline weights for mdes" in capsys.readouterr().err


def test_the_error_analysis_counts_missing_predictions_and_combines_where_the_two_agree():
    from benchmarks.lite_errors import absolute_errors, combine

    gt = np.array([[10.0, 10.0, 0.0, 20.0]], np.float32)
    lite = np.array([[11.5, 9.8, 5.0, 20.0]], np.float32)
    classical = np.array([[10.2, 0.0, 5.0, 26.0]], np.float32)
    np.testing.assert_allclose(absolute_errors(classical, gt), [0.2, np.inf, 6.0], rtol=1e-6)
    np.testing.assert_allclose(combine(lite, classical, 2.0), [[10.2, 9.8, 5.0, 20.0]])


def test_the_error_analysis_tells_a_surface_offset_from_pixel_noise():
    from benchmarks.lite_errors import regional_band_errors

    gt = np.full((40, 60), 30.0, np.float32)
    offset = gt + 1.5  # a whole surface 1.5 px off
    assert regional_band_errors(offset, gt) == (40 * 60, 40 * 60)
    noisy = gt.copy()
    noisy[::4, ::4] += 1.5  # isolated pixels off by 1.5 px, the rest exact: the local mean stays near 0
    noisy[::4, 2::4] -= 1.5
    band, regional = regional_band_errors(noisy, gt)
    assert band == noisy[::4, ::4].size + noisy[::4, 2::4].size and regional == 0
