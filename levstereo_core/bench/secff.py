"""Time the SE-CFF backbone per 480×640 stereo pair (untrained, seeded weights; speed does not depend on them).

CPU always (MDES, 12 channels, the network padded to 480×648 as in the official evaluation); also CUDA when a
GPU is present. ``quick`` measures fewer repetitions.
"""
from __future__ import annotations

import os

import numpy as np
import torch

from levstereo_core.backbones.secff import create
from levstereo_core.bench.timing import BenchResult, time_call_ms

HEIGHT, WIDTH = 480, 640


def _stacks(in_channels: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    # MDES-like values in {-1, 0, +1}, ~10 % of the pixels active; right view = left shifted by 12 px
    left = (rng.integers(-1, 2, (in_channels, HEIGHT, WIDTH)) * (rng.random((1, HEIGHT, WIDTH)) < 0.1))
    left = left.astype(np.float32)
    return left, np.roll(left, -12, axis=2)


def _measure(device: str, representation: str, repeat: int, warmup: int, num_threads: int = 0) -> BenchResult:
    before = torch.get_num_threads()
    backbone = create(representation=representation, device=device, num_threads=num_threads)
    try:
        left, right = _stacks(backbone.in_channels)
        ms = time_call_ms(lambda: backbone.predict(left, right), repeat=repeat, warmup=warmup)
        threads = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    note = f"{representation}, untrained, padded 480x648"
    if device == "cpu":
        # the machine is shared: the load average tells how much of the CPU this run actually had
        note += f", {threads} torch thread{'s' if threads > 1 else ''}, load avg {os.getloadavg()[0]:.1f}"
    else:
        note += f", {torch.cuda.get_device_name(0)}"
    return BenchResult(name=f"secff predict 480x640 ({device})", value=ms, unit="ms", note=note)


def run(quick: bool) -> list[BenchResult]:
    repeat, warmup = (2, 1) if quick else (5, 1)
    results = [_measure("cpu", "mdes", repeat, warmup)]
    if not quick:
        results.append(_measure("cpu", "mdes", repeat, warmup, num_threads=1))
        results.append(_measure("cpu", "concentration", repeat, warmup))
    if torch.cuda.is_available():
        results.append(_measure("cuda", "mdes", 5 if quick else 20, 2))
    return results
