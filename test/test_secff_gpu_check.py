"""scripts/gpu_check.py: its no-CUDA exit, and its device comparison exercised on cpu vs cpu."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "gpu_check.py"


@pytest.fixture(scope="module")
def gpu_check():
    # one torch thread: on the shared 2-core machine two OpenMP threads can stall each other for minutes
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    yield module
    torch.set_num_threads(before)


def test_without_cuda_it_says_so_and_exits_0(gpu_check, monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gpu_check.main([]) == 0
    assert "no CUDA device available" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["secff", "lite"])
def test_comparison_passes_for_equal_weights_and_catches_different_ones(gpu_check, name):
    a = gpu_check.build(name, "cpu", seed=0)
    b = gpu_check.build(name, "cpu", seed=0)
    b.network.load_state_dict(a.network.state_dict())
    left, right, gt = gpu_check.synthetic_batch(a.in_channels, 24, 48, batch=2)
    stacks = (left[0].numpy(), right[0].numpy())
    same = gpu_check.compare_backbones(a, b, left, right, gt, predict_inputs=stacks)
    assert same["ok"], same["failures"]
    assert max(same["pyramid_max_abs"]) == 0.0 and same["predict_max_abs"] == 0.0 and same["grad_worst"][1] == 0.0
    other = gpu_check.build(name, "cpu", seed=1)  # other weights: the comparison must notice
    with torch.no_grad():
        for p in other.network.parameters():  # seeded inits may leave zero-initialised layers equal: perturb all
            p.add_(0.05 * torch.randn_like(p))
    differ = gpu_check.compare_backbones(a, other, left, right, gt, predict_inputs=stacks)
    assert not differ["ok"] and differ["failures"]


def test_training_steps_lower_the_loss_on_the_synthetic_batch(gpu_check):
    backbone = gpu_check.build("lite", "cpu")
    left, right, gt = gpu_check.synthetic_batch(backbone.in_channels, 48, 96, batch=2)
    result = gpu_check.train_steps(backbone, left, right, gt, steps=4, lr=2e-3)
    assert len(result["losses"]) == 4 and result["ok"], result["losses"]


def test_the_compiled_lite_check_compares_with_the_uncompiled_network(gpu_check):
    eager = gpu_check.build("lite", "cpu")
    left, right, _ = gpu_check.synthetic_batch(eager.in_channels, 24, 48, batch=1)
    report = gpu_check.check_compiled_lite(eager, left[0].numpy(), right[0].numpy(), repeat=2)
    assert report["compiled"] and report["ok"] and report["max_abs_px"] <= 1e-3, report
    assert report["predict_ms"] > 0
