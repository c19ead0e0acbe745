"""The official occlusion heuristic for LiDAR hints (docs/spec/official_code.md §3), with its exact constants.

A hint that the right camera cannot see (hidden behind a closer object once the scan is re-projected into the
right view) would hallucinate wrong content there. The heuristic, as the official ``occlusion_heuristic``:

1. forward-warp the hints to the right view, ``x_r = x − round(d)`` (round half to even), keeping the largest
   disparity per right pixel (the foreground wins a collision; hints with ``x_r`` outside ``[0, W)`` are lost);
2. in the right view, a background hint ``q`` near a foreground hint ``p`` (``Ω[q] < Ω[p]``) is rejected if
   ``(Ω[p] − Ω[q]) − l·(g·|dx| + (1 − g)·|dy|) > th`` for ``q = p + (dy, dx)``, ``dx ∈ [−rx//2, rx//2]`` and the
   official **asymmetric** ``dy ∈ [−ry//2 − 1, ry//2]`` — with the defaults rx = 9, ry = 7: dx ∈ [−4, 4],
   dy ∈ [−4, 3]; l = 2, g = 0.4375 and th = 1 (the threshold the caller passes; the inner default 1.1 is unused);
3. un-warp: a left hint is kept (mask 0) iff it won its right pixel and that pixel was not rejected.

The mask is 1 (occluded / rejected) everywhere else, including non-hint pixels. The arithmetic follows the
official float32/float64 mix (the disparity difference in float32, the distance term in float64) so the
decisions are identical on the same input.

:func:`visible_hints` is the same test on a list of hint points (no full-image scans), used by BTH and VSH;
:func:`occlusion_heuristic` returns the official full-image mask.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from levstereo_core.config import ConfigError, param
from levstereo_core.lidar.geometry import hint_points
from levstereo_core.jit import kernel

__all__ = ["OcclusionConfig", "occlusion_heuristic", "visible_hints"]


@dataclass(frozen=True)
class OcclusionConfig:
    """Parameters of the official occlusion heuristic (defaults = the official call)."""

    window_x: int = param(9, "horizontal window size rx; offsets dx in [-rx//2, rx//2]")
    window_y: int = param(7, "vertical window size ry; offsets dy in [-ry//2 - 1, ry//2] (official asymmetry)")
    slope: float = param(2.0, "l: disparity drop allowed per unit of weighted distance")
    weight_x: float = param(0.4375, "g: weight of |dx| in the distance (|dy| gets 1 - g)")
    threshold: float = param(1.0, "th: rejection threshold on the disparity excess (official call passes 1)")


_BLOCK_SHIFT = 4  # the occupancy grid has one flag per 16 pixels of a row


class Scratch(NamedTuple):
    """The occlusion test's per-thread grids (see :func:`_visible`)."""

    omega: np.ndarray  # (H, W) float32: the warped hints' disparities (the right-view z-buffer)
    owner: np.ndarray  # (H, W) int32: which hint holds each warped pixel
    blocks: np.ndarray  # (H, ceil(W / 16)) uint8: 1 where 16 pixels of a row hold a warped hint


@kernel
def _visible(xs, ys, ds, height, width, rx, ry, slope, gx, threshold, scratch, keep):
    """keep[i] = hint i survives the heuristic.

    ``scratch`` (:class:`Scratch`): ``omega`` (H, W) float32 and ``blocks`` (H, ceil(W / 16)) uint8 must be all
    zero on entry and are all zero again on return (only the warped hint pixels and their blocks are written, and
    cleared at the end); ``owner`` (H, W) int32 needs no initialisation. ``blocks`` flags the 16-pixel pieces of a
    row that hold a warped hint, so the window scan of step 2 skips the rows of a window that hold none (most of
    them: hints are sparse) without reading their pixels; a skipped pixel is zero and could not be rejected, so the
    mask is the same.
    """
    omega, owner, blocks = scratch.omega, scratch.owner, scratch.blocks
    n = xs.shape[0]
    # 1. forward warp with a max z-buffer on disparity
    xr = np.empty(n, dtype=np.int64)
    for i in range(n):
        x_r = xs[i] - np.int64(np.rint(ds[i]))
        xr[i] = x_r
        keep[i] = False
        if x_r >= 0 and x_r <= width - 1:
            y = ys[i]
            if omega[y, x_r] < ds[i]:
                blocks[y, x_r >> _BLOCK_SHIFT] = 1
                omega[y, x_r] = ds[i]
                owner[y, x_r] = i
    # winners: the hint whose value is stored at its right pixel
    for i in range(n):
        x_r = xr[i]
        if x_r >= 0 and x_r <= width - 1 and owner[ys[i], x_r] == i:
            keep[i] = True
    # 2. weighted-window rejection, driven by each foreground winner p. The penalty table holds exactly the
    # official expression l·(g·|dx| + (1 − g)·|dy|), so the comparison below is bit-identical to it.
    hx = rx // 2
    hy = ry // 2
    pen = np.empty((hy + 1 + hy + 1, 2 * hx + 1), dtype=np.float64)
    for dy in range(-hy - 1, hy + 1):
        for dx in range(-hx, hx + 1):
            pen[dy + hy + 1, dx + hx] = slope * (gx * abs(dx) + (1.0 - gx) * abs(dy))
    rejected = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        if not keep[i]:
            continue
        y = ys[i]
        x_r = xr[i]
        fg = omega[y, x_r]
        if np.float64(fg) <= threshold:  # even a zero background could not exceed the threshold
            continue
        y_lo = max(y - hy - 1, 0)
        y_hi = min(y + hy, height - 1)
        x_lo = max(x_r - hx, 0)
        x_hi = min(x_r + hx, width - 1)
        for qy in range(y_lo, y_hi + 1):
            occupied = False
            for b in range(x_lo >> _BLOCK_SHIFT, (x_hi >> _BLOCK_SHIFT) + 1):
                if blocks[qy, b] != 0:
                    occupied = True
                    break
            if not occupied:
                continue
            for qx in range(x_lo, x_hi + 1):
                bg = omega[qy, qx]
                if bg > 0 and bg < fg:
                    diff = np.float32(fg - bg)  # float32 difference, as the official float32 maps give
                    if np.float64(diff) - pen[qy - y + hy + 1, qx - x_r + hx] > threshold:
                        rejected[owner[qy, qx]] = True
    # 3. un-warp: a hint is visible iff it won its right pixel and was not rejected; then clear the scratch
    for i in range(n):
        if keep[i] and rejected[i]:
            keep[i] = False
    for i in range(n):
        x_r = xr[i]
        if x_r >= 0 and x_r <= width - 1:
            omega[ys[i], x_r] = 0.0
            blocks[ys[i], x_r >> _BLOCK_SHIFT] = 0


_scratch = threading.local()


def _scratch_grids(height: int, width: int):
    """Per-thread scratch grids (omega, owner, blocks), reused across calls (the kernel leaves them zeroed)."""
    grids = getattr(_scratch, "grids", None)
    if grids is None or grids.omega.shape != (height, width):
        blocks = np.zeros((height, -(-width >> _BLOCK_SHIFT)), np.uint8)
        grids = Scratch(np.zeros((height, width), np.float32), np.empty((height, width), np.int32), blocks)
        _scratch.grids = grids
    return grids


def _check_config(config: OcclusionConfig) -> OcclusionConfig:
    if config.window_x < 1 or config.window_y < 1:
        raise ConfigError(f"occlusion window must be >= 1, got {config.window_x}x{config.window_y}")
    return config


def visible_hints(xs, ys, ds, height: int, width: int, config: OcclusionConfig | None = None) -> np.ndarray:
    """Which hint points survive the occlusion heuristic.

    Args:
        xs, ys: int32 pixel coordinates of the hints (distinct pixels, e.g. from ``geometry.hint_points``).
        ds: float32 disparities (> 0).
        height, width: size of the hint map.

    Returns:
        (n,) bool, True = visible in the right view (official mask value 0).
    """
    config = _check_config(config or OcclusionConfig())
    xs = np.ascontiguousarray(xs, dtype=np.int32)
    ys = np.ascontiguousarray(ys, dtype=np.int32)
    ds = np.ascontiguousarray(ds, dtype=np.float32)
    keep = np.empty(xs.shape[0], dtype=np.bool_)
    if xs.shape[0] == 0:
        return keep
    grids = _scratch_grids(int(height), int(width))
    _visible(xs, ys, ds, int(height), int(width), int(config.window_x), int(config.window_y),
             float(config.slope), float(config.weight_x), float(config.threshold), grids, keep)
    return keep


def occlusion_heuristic(disparity: np.ndarray, config: OcclusionConfig | None = None) -> np.ndarray:
    """The official occlusion mask of an (H, W) hint map: uint8, **1 = occluded/rejected or no hint**, 0 = keep."""
    disparity = np.asarray(disparity)
    if disparity.ndim != 2:
        raise ValueError(f"hint map must be (H, W), got shape {disparity.shape}")
    height, width = disparity.shape
    xs, ys, ds = hint_points(disparity)
    keep = visible_hints(xs, ys, ds, height, width, config)
    mask = np.ones((height, width), dtype=np.uint8)
    mask[ys[keep], xs[keep]] = 0
    return mask
