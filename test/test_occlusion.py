"""The official occlusion heuristic: a hand-built occluding scene with a known mask, and a plain 3-pass
reference (written from docs/spec/official_code.md §3) on random maps."""
from __future__ import annotations

import numpy as np

from levstereo_core.lidar.geometry import hint_points
from levstereo_core.fusion.occlusion import OcclusionConfig, occlusion_heuristic, visible_hints


def _reference_mask(d, rx=9, ry=7, l=2, g=0.4375, th=1):
    """Spec §3 step by step on full images (slow, obvious)."""
    h, w = d.shape
    omega = np.zeros_like(d)
    for y in range(h):
        for x in range(w):
            if d[y, x] > 0:
                xr = x - int(np.rint(d[y, x]))
                if 0 <= xr < w and omega[y, xr] < d[y, x]:
                    omega[y, xr] = d[y, x]
    conf = np.zeros((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            if omega[y, x] > 0:
                for dx in range(-(rx // 2), rx // 2 + 1):
                    for dy in range(-(ry // 2) - 1, ry // 2 + 1):
                        qy, qx = y + dy, x + dx
                        if 0 <= qy < h and 0 <= qx < w and 0 < omega[qy, qx] < omega[y, x]:
                            diff = np.float32(omega[y, x] - omega[qy, qx])
                            if float(diff) - l * (g * abs(dx) + (1 - g) * abs(dy)) > th:
                                conf[qy, qx] = 1
            else:
                conf[y, x] = 1
    out = np.ones((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            if omega[y, x] > 0:
                xl = x + int(np.rint(omega[y, x]))
                if 0 <= xl < w:
                    out[y, xl] = conf[y, x]
    return out


def _box_scene():
    """Background plane d = 10 everywhere, a foreground box d = 30 at rows 5..14, columns 40..49."""
    d = np.full((20, 80), 10.0, np.float32)
    d[5:15, 40:50] = 30.0
    return d


def test_box_scene_known_mask():
    d = _box_scene()
    mask = occlusion_heuristic(d)
    expected = np.zeros_like(mask)
    expected[:, :10] = 1  # background projecting left of the right image (x − 10 < 0)
    box_rows = slice(5, 15)
    expected[box_rows, 20:30] = 1  # background hidden behind the box in the right view (z-buffer losers)
    expected[box_rows, 16:20] = 1  # within 4 px left of the box in the right view: rejected by the window
    expected[box_rows, 30:34] = 1  # within 4 px right of it
    # rows above/below the box: the official window is dy ∈ [−4, +3] around each foreground pixel, so rows
    # 1..4 (above) and 15..17 (below) are rejected but not row 18
    expected[1:5, 16:34] = 1
    expected[15:18, 16:34] = 1
    np.testing.assert_array_equal(mask, expected)
    # the box itself and the far background survive
    assert not mask[box_rows, 40:50].any() and not mask[:, 50:].any() and not mask[18, 16:34].any()
    np.testing.assert_array_equal(mask, _reference_mask(d))


def test_truly_occluded_points_are_dropped_by_visible_hints():
    d = _box_scene()
    xs, ys, ds = hint_points(d)
    keep = visible_hints(xs, ys, ds, *d.shape)
    hidden = (ys >= 5) & (ys < 15) & (xs >= 20) & (xs < 30)
    assert hidden.sum() == 100 and not keep[hidden].any()
    box = (ds == 30.0)
    assert keep[box].all()


def test_no_hint_pixels_are_masked_and_threshold_is_strict():
    d = np.zeros((12, 30), np.float32)
    d[6, 20] = 5.0  # foreground, x_r = 15
    d[6, 19] = 4.0  # x_r = 15 as well: collides and loses
    d[6, 18] = 1.0  # x_r = 17, dx = 2, dy = 0: diff 4 − 2·0.875 = 2.25 > 1 → rejected
    d[2, 18] = 4.0  # x_r = 14, dx = −1, dy = −4: diff 1 − 2(0.4375 + 2.25) = −4.375 → kept
    mask = occlusion_heuristic(d)
    assert mask[6, 20] == 0 and mask[6, 19] == 1 and mask[6, 18] == 1 and mask[2, 18] == 0
    assert mask.sum() == d.size - 2
    np.testing.assert_array_equal(mask, _reference_mask(d))
    # a looser threshold keeps the rejected background point
    mask = occlusion_heuristic(d, OcclusionConfig(threshold=2.5))
    assert mask[6, 18] == 0


def test_matches_reference_on_random_maps(rng):
    for density in (0.05, 0.3, 0.9):
        d = np.where(rng.random((24, 40)) < density, rng.uniform(0.5, 25, (24, 40)), 0).astype(np.float32)
        ties = rng.random((24, 40)) < 0.2
        d[ties] = np.round(d[ties] * 2) / 2  # exact .5 disparities: round half to even matters
        np.testing.assert_array_equal(occlusion_heuristic(d), _reference_mask(d))


def test_matches_reference_with_rings_and_wide_windows(rng):
    """LiDAR-like rows of hints across several 16-pixel occupancy blocks, and windows wider than a block."""
    d = np.zeros((30, 100), np.float32)
    for row in range(1, 30, 4):  # rings: every 4th row, hints every 1-3 pixels, depth edges between segments
        cols = np.cumsum(rng.integers(1, 4, 60))
        cols = cols[cols < 100]
        d[row, cols] = np.repeat(rng.uniform(2, 30, 6), -(-cols.size // 6))[:cols.size]
    for rx, ry in ((9, 7), (33, 5), (1, 1)):
        cfg = OcclusionConfig(window_x=rx, window_y=ry)
        np.testing.assert_array_equal(occlusion_heuristic(d, cfg), _reference_mask(d, rx=rx, ry=ry), err_msg=str(rx))


def test_scratch_is_clean_between_calls(rng):
    d1 = np.where(rng.random((24, 40)) < 0.3, rng.uniform(0.5, 25, (24, 40)), 0).astype(np.float32)
    d2 = np.where(rng.random((24, 40)) < 0.3, rng.uniform(0.5, 25, (24, 40)), 0).astype(np.float32)
    first = occlusion_heuristic(d2)
    occlusion_heuristic(d1)
    np.testing.assert_array_equal(occlusion_heuristic(d2), first)
