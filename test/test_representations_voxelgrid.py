"""Voxel grid: known answers and an exact comparison with a reference of the official numpy 1.21 arithmetic."""
from __future__ import annotations

import numpy as np
import pytest

from levstereo_core import representations as reps
from levstereo_core.events import Events


def events_from(rows) -> Events:
    x, y, t, p = zip(*rows)
    return Events(x=np.array(x), y=np.array(y), t=np.array(t, np.int64) * 1000, p=np.array(p))


def random_window(rng, n, height, width, span_us) -> Events:
    t = np.sort(rng.integers(0, span_us, n)) * 1000 + 7_000_000_000
    return Events(x=rng.integers(0, width, n), y=rng.integers(0, height, n), t=t, p=rng.integers(0, 2, n))


def reference_voxel_grid(ev, height, width, bins=12, normalize=False):
    """``VoxelGridEventStacking`` with numpy 1.21 casting made explicit (float32 ``τ``, float64 weights,
    ``np.add.at`` of float64 into float32: left contributions first, then right ones)."""
    x = ev.x.astype(np.int64)
    y = ev.y.astype(np.int64)
    p = (2 * ev.p.astype(np.int8) - 1).astype(np.int8)
    t = (ev.t - ev.t[0]) // 1000
    interval = np.float32(t.max() - t.min())
    t_s = ((t.astype(np.float32) - np.float32(0)) / interval) * np.float32(bins - 1)
    assert t_s.dtype == np.float32
    int_t_s = t_s.astype(np.int64)
    dec = t_s.astype(np.float64) - int_t_s
    grid = np.zeros(bins * height * width, np.float32)
    ok = int_t_s < bins
    np.add.at(grid, (x + y * width + int_t_s * width * height)[ok], (p * (1.0 - dec))[ok])
    ok = int_t_s + 1 < bins
    np.add.at(grid, (x + y * width + (int_t_s + 1) * width * height)[ok], (p * dec)[ok])
    grid = grid.reshape(bins, height, width)
    if normalize:
        low = grid.min(axis=(1, 2), keepdims=True)
        span = grid.max(axis=(1, 2), keepdims=True) - low
        with np.errstate(invalid="ignore", divide="ignore"):
            grid = np.where(span > 0, ((grid - low) / span) * np.float32(2) - np.float32(1), np.float32(0))
    return grid.astype(np.float32)


def test_known_bilinear_split():
    # t = 0, 500, 1000 µs -> τ = 0, 5.5, 11
    ev = events_from([(0, 0, 0, 1), (1, 0, 500, 1), (2, 0, 1000, 0)])
    out = reps.build("voxelgrid", ev, 1, 3)
    expected = np.zeros((12, 1, 3), np.float32)
    expected[0, 0, 0] = 1.0
    expected[5, 0, 1] = 0.5
    expected[6, 0, 1] = 0.5
    expected[11, 0, 2] = -1.0  # OFF at the end: all weight in the last bin, nothing beyond it
    assert np.array_equal(out, expected)


def test_opposite_events_cancel_to_positive_zero():
    ev = events_from([(0, 0, 0, 1), (0, 0, 0, 0), (1, 0, 100, 1)])
    out = reps.build("voxelgrid", ev, 1, 2)
    assert out[0, 0, 0] == 0.0 and not np.signbit(out[0, 0, 0])


def test_single_event_goes_wholly_into_bin_zero():
    out = reps.build("voxelgrid", events_from([(1, 1, 3, 0)]), 2, 2)
    assert out[0, 1, 1] == -1.0 and np.count_nonzero(out) == 1


@pytest.mark.parametrize("normalize", [False, True])
def test_matches_reference(rng, normalize):
    for n, h, w, span in [(2, 1, 2, 10), (40, 3, 4, 997), (3000, 6, 7, 50_000), (20_000, 2, 3, 33_333)]:
        ev = random_window(rng, n, h, w, span)
        got = reps.build("voxelgrid", ev, h, w, normalize=normalize)
        assert np.array_equal(got, reference_voxel_grid(ev, h, w, normalize=normalize))


def test_other_bin_counts(rng):
    ev = random_window(rng, 500, 4, 4, 12_345)
    for bins in (1, 2, 5):
        assert np.array_equal(reps.build("voxelgrid", ev, 4, 4, bins=bins), reference_voxel_grid(ev, 4, 4, bins=bins))


def test_microseconds_not_nanoseconds_set_the_float32_rounding():
    # 16 777 217 µs is not a float32; the official code rounds the µs value, and so must we.
    ev = events_from([(0, 0, 0, 1), (1, 0, 16_777_217, 1), (0, 0, 33_554_430, 0)])
    assert np.array_equal(reps.build("voxelgrid", ev, 1, 2), reference_voxel_grid(ev, 1, 2))
