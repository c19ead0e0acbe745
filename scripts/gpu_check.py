#!/usr/bin/env python3
"""GPU check of the learned backbones (secff, lite): CUDA equals CPU, time per 640×480 pair, a few training steps.

    python scripts/gpu_check.py [--out report.json] [--backbones secff lite]

Where CUDA is available, for every backbone (seeded untrained weights, copied from the CPU network to the GPU one):

1. train-mode forward + multi-scale loss + backward on the same batch on the CPU and on CUDA: every pyramid level,
   the loss and every parameter gradient must agree within tolerance (TF32 is switched off for this);
2. ``predict`` on one 640×480 pair on both devices must agree within ``--atol-px``;
3. ``predict`` time per 640×480 pair on CUDA (median of ``--repeat``);
4. ``--steps`` Adam steps on CUDA on one synthetic batch (a constant 12 px shift): the loss must fall.
5. lite only: the same pair through ``compile: true`` (torch.compile; triton on CUDA) must agree with the
   uncompiled network within ``--atol-px``; its compile time and time per pair are reported. A failed compile is
   reported as such (lite then runs uncompiled), not counted as a failure.

Without CUDA it says so and exits 0. Exit status 1 when a check fails. :func:`compare_backbones` is the
device-agnostic comparison (tested on cpu vs cpu in test/test_secff_gpu_check.py).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from levstereo_core.backbones import make_backbone  # noqa: E402
from levstereo_core.backbones.nn.loss import DEFAULT_PYRAMID_WEIGHTS, multiscale_disparity_loss  # noqa: E402

BACKBONES = ("secff", "lite")
SHIFT_PX = 12  # the synthetic right view is the left one shifted by this many pixels: GT disparity 12


def build(name: str, device: str, seed: int = 0, representation: str = "mdes", **config):
    """An untrained, seeded backbone (lite: ``weights="none"``) on ``device``; ``config``: more of its settings."""
    extra = {"weights": "none"} if name == "lite" else {}
    return make_backbone(name, representation=representation, device=device, seed=seed, **extra, **config)


def synthetic_batch(in_channels: int, height: int, width: int, batch: int, seed: int = 0):
    """MDES-like stacks (values in {-1, 0, 1}, ~10 % active), right = left shifted by SHIFT_PX; GT = SHIFT_PX."""
    rng = np.random.default_rng(seed)
    active = rng.random((batch, 1, height, width)) < 0.1
    left = (rng.integers(-1, 2, (batch, in_channels, height, width)) * active).astype(np.float32)
    right = np.roll(left, -SHIFT_PX, axis=3)
    gt = np.full((batch, height, width), float(SHIFT_PX), dtype=np.float32)
    gt[:, :, :SHIFT_PX] = 0  # no match left of the shift
    return torch.from_numpy(left), torch.from_numpy(right), torch.from_numpy(gt)


def _pyramid_weights(backbone):
    return tuple(getattr(backbone, "pyramid_weights", DEFAULT_PYRAMID_WEIGHTS))


def _forward_backward(backbone, left, right, gt):
    backbone.train()
    backbone.network.zero_grad(set_to_none=True)
    device = backbone.device
    pyramid = backbone.forward(left.to(device), right.to(device))
    loss = multiscale_disparity_loss(pyramid, gt.to(device), weights=_pyramid_weights(backbone))
    loss.backward()
    grads = {n: p.grad.detach().cpu() for n, p in backbone.network.named_parameters() if p.grad is not None}
    backbone.eval()
    return [p.detach().cpu() for p in pyramid], float(loss.detach()), grads


def compare_backbones(a, b, left, right, gt, *, rtol: float = 1e-3, atol_px: float = 1e-2,
                      grad_rtol: float = 1e-2, predict_inputs=None) -> dict:
    """Run the same batch through two backbones (e.g. the CPU and the CUDA copy of one network).

    Returns a report: ``pyramid_max_abs`` (px, per level), ``loss`` (both), ``grad_worst`` (the parameter with the
    largest ``max|g_a − g_b| / max|g_a|``), ``predict_max_abs`` (px, when ``predict_inputs`` = (left, right)
    numpy stacks is given) and ``ok`` with ``failures`` (what exceeded its tolerance).
    """
    pa, la, ga = _forward_backward(a, left, right, gt)
    pb, lb, gb = _forward_backward(b, left, right, gt)
    failures = []
    levels = [float((x - y).abs().max()) for x, y in zip(pa, pb)]
    for i, (x, diff) in enumerate(zip(pa, levels)):
        if diff > atol_px + rtol * float(x.abs().max()):
            failures.append(f"pyramid level {i}: max |diff| {diff:.3g} px")
    if abs(la - lb) > rtol * abs(la) + 1e-6:
        failures.append(f"loss {la:.6g} vs {lb:.6g}")
    if set(ga) != set(gb):
        failures.append(f"different parameters got gradients: {sorted(set(ga) ^ set(gb))[:5]}")
    worst_name, worst = "", 0.0
    for name in sorted(set(ga) & set(gb)):
        scale = float(ga[name].abs().max())
        rel = float((ga[name] - gb[name]).abs().max()) / scale if scale > 0 else float(gb[name].abs().max())
        if rel > worst:
            worst_name, worst = name, rel
    if worst > grad_rtol:
        failures.append(f"gradient of {worst_name}: max |diff| = {worst:.3g} × max |grad|")
    report = {"pyramid_max_abs": levels, "loss": [la, lb], "grad_worst": [worst_name, worst]}
    if predict_inputs is not None:
        da, db = a.predict(*predict_inputs), b.predict(*predict_inputs)
        diff = float(np.abs(da - db).max())
        report["predict_max_abs"] = diff
        if diff > atol_px + rtol * float(np.abs(da).max()):
            failures.append(f"predict: max |diff| {diff:.3g} px")
    report["ok"], report["failures"] = not failures, failures
    return report


def time_predict_ms(backbone, left: np.ndarray, right: np.ndarray, repeat: int = 10, warmup: int = 2) -> float:
    """Median wall time of ``predict`` (numpy in, numpy out: includes the transfers and the device sync)."""
    for _ in range(warmup):
        backbone.predict(left, right)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        backbone.predict(left, right)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def check_compiled_lite(eager, left: np.ndarray, right: np.ndarray, *, atol_px: float = 1e-2,
                        repeat: int = 10) -> dict:
    """lite with ``compile: true`` on ``eager``'s device and weights against ``eager`` on one pair: whether it
    compiled (a failure falls back to the uncompiled network, which is reported, not an error), the largest
    disparity difference and the compiled ``predict`` time."""
    compiled = build("lite", str(eager.device), compile=True)
    compiled.network.load_state_dict(eager.network.state_dict())
    t0 = time.perf_counter()
    compiled.prepare(*left.shape[-2:])
    report = {"compile_s": time.perf_counter() - t0, "compiled": compiled.compiled}
    report["max_abs_px"] = float(np.abs(compiled.predict(left, right) - eager.predict(left, right)).max())
    report["predict_ms"] = time_predict_ms(compiled, left, right, repeat=repeat)
    report["ok"] = report["max_abs_px"] <= atol_px
    return report


def train_steps(backbone, left, right, gt, steps: int = 5, lr: float = 1e-3) -> dict:
    """``steps`` Adam steps on one batch; returns the losses and the median step time (ms)."""
    optimizer = torch.optim.Adam(backbone.network.parameters(), lr=lr)
    device = backbone.device
    left, right, gt = left.to(device), right.to(device), gt.to(device)
    backbone.train()
    losses, times = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss = multiscale_disparity_loss(backbone.forward(left, right), gt, weights=_pyramid_weights(backbone))
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))  # float() synchronises the device
        times.append(time.perf_counter() - t0)
    backbone.eval()
    return {"losses": losses, "step_ms": 1e3 * statistics.median(times), "ok": losses[-1] < losses[0]}


def check_backbone(name: str, device: str, args) -> dict:
    cpu = build(name, "cpu")
    gpu = build(name, device)
    gpu.network.load_state_dict(cpu.network.state_dict())
    left, right, gt = synthetic_batch(cpu.in_channels, args.height, args.width, args.batch)
    full_l, full_r, _ = synthetic_batch(cpu.in_channels, 480, 640, 1, seed=1)
    report = {"compare": compare_backbones(cpu, gpu, left, right, gt, atol_px=args.atol_px,
                                           predict_inputs=(full_l[0].numpy(), full_r[0].numpy()))}
    report["predict_ms_640x480"] = time_predict_ms(gpu, full_l[0].numpy(), full_r[0].numpy(), repeat=args.repeat)
    if name == "lite":
        report["compiled"] = check_compiled_lite(gpu, full_l[0].numpy(), full_r[0].numpy(), atol_px=args.atol_px,
                                                 repeat=args.repeat)
    tl, tr, tg = synthetic_batch(cpu.in_channels, args.train_height, args.train_width, args.batch, seed=2)
    report["train"] = train_steps(gpu, tl, tr, tg, steps=args.steps)
    report["ok"] = report["compare"]["ok"] and report["train"]["ok"] and report.get("compiled", {}).get("ok", True)
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backbones", nargs="+", choices=BACKBONES, default=list(BACKBONES))
    parser.add_argument("--device", default="cuda", help="CUDA device to compare with the CPU (default cuda)")
    parser.add_argument("--out", default="", help="also write the report as JSON here")
    parser.add_argument("--height", type=int, default=96, help="height of the forward/backward comparison batch")
    parser.add_argument("--width", type=int, default=144)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--train-height", type=int, default=240)
    parser.add_argument("--train-width", type=int, default=336)
    parser.add_argument("--steps", type=int, default=5, help="training steps on CUDA")
    parser.add_argument("--repeat", type=int, default=10, help="timed predict repetitions")
    parser.add_argument("--atol-px", type=float, default=1e-2, help="disparity tolerance CUDA vs CPU (px)")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device available (torch.cuda.is_available() is False): nothing to check")
        return 0
    # exact float32 on the GPU for the comparison (TF32 would differ from the CPU by ~1e-3 relative)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    reports = {"device": torch.cuda.get_device_name(torch.device(args.device)), "torch": torch.__version__}
    for name in args.backbones:
        reports[name] = check_backbone(name, args.device, args)
        r = reports[name]
        c = r["compare"]
        print(f"{name}: forward max |cuda-cpu| per level {['%.2g' % v for v in c['pyramid_max_abs']]} px, "
              f"loss {c['loss'][0]:.5g}/{c['loss'][1]:.5g}, worst grad {c['grad_worst'][0]} "
              f"{c['grad_worst'][1]:.2g}, predict 640x480 max diff {c['predict_max_abs']:.3g} px; "
              f"{r['predict_ms_640x480']:.1f} ms per pair on {reports['device']}; train steps "
              f"{['%.3g' % v for v in r['train']['losses']]} ({r['train']['step_ms']:.0f} ms/step) "
              f"-> {'OK' if r['ok'] else 'FAILED: ' + '; '.join(c['failures'])}", flush=True)
        if "compiled" in r:
            k = r["compiled"]
            state = "compiled" if k["compiled"] else "compile FAILED, ran uncompiled"
            print(f"{name} with compile: true: {state} in {k['compile_s']:.1f} s, {k['predict_ms']:.1f} ms per pair, "
                  f"max |diff| to uncompiled {k['max_abs_px']:.3g} px -> {'OK' if k['ok'] else 'FAILED'}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(reports, indent=2))
    return 0 if all(reports[n]["ok"] for n in args.backbones) else 1


if __name__ == "__main__":
    sys.exit(main())
