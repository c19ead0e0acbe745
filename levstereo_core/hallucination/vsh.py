"""Virtual Stack Hallucination (VSH): identical random patterns blended into the left and right stacks.

For every LiDAR hint ``(x, y, D)`` (row-major scan, later points blend over earlier ones) and every channel, a
random value ``r ~ U[S−, S+)`` (one per point and channel with ``uniform_patch``, else one per patch pixel too)
is blended into the ``patch × patch`` neighbourhood, ``α`` = ``alpha``:

* left ``(x+dx, y+dy)``: ``L ← α·r + (1 − α)·L``;
* right, without splatting, column ``x − round(D) + dx``: ``R ← α·r + (1 − α)·R``;
* right, with splatting (``f = D − floor(D)``), columns ``x − floor(D) + dx`` and ``x − ceil(D) + dx``:
  ``R ← (α·r + (1 − α)·R)·(1 − f) + R·f`` and ``R ← (α·r + (1 − α)·R)·f + R·(1 − f)``
  (i.e. ``R ← R + α(1 − f)(r − R)`` and ``R ← R + α f (r − R)``; the second is skipped if out of the image);
* occluded hint (occlusion heuristic): the right view is left unchanged and the left gets the right content at
  the match, ``L ← α·R_match + (1 − α)·L`` with ``R_match = (1 − f)·R[floor col] + f·R[ceil col]`` (splatting) or
  ``R[round col]``;
* right column outside the image (known left-side occlusion): left only, ``L ← α·r + (1 − α)·L``.

Value range: ``"minmax"`` = min/max over both whole stacks (official, all representations except the voxel grid),
``"percentile"`` = min of the two views' 5th and max of their 95th percentiles of the non-zero values (official,
voxel grid; see ``levstereo_core.representations.uses_percentile_range``). A view without non-zero values is
ignored; if neither has any, the min/max rule is used (the official code would crash). ``fixed_range`` skips the
data pass.

Official bugs fixed here (spec §8.8): without splatting the official bounds check tests ``x − floor(D) + dx`` but
writes/reads ``x − round(D) + dx``, which can be column −1 (numba wraps it to the last column): we test the column
we use. In the occluded+splatting branch the official code reads ``x − ceil(D) + dx`` unchecked: when it is outside
we use the in-image neighbour only. The official right update for occluded points, ``(0·r + 1·R)(1−f) + R·f``, is
``R`` up to rounding; we leave ``R`` exactly unchanged. Random values come from the passed Generator (the
official code uses the unseeded numba RNG).

Speed: two passes over the stacks, both memory-bound and shared with a helper thread when a core is free
(``worksharing``; on a busy machine the calling thread does everything, bit-identically). The min/max pass (fused
with the copies unless ``inplace``) runs in 256 KiB units over the int32 bit patterns, and starts on the helper
while the calling thread extracts the hints, tests their occlusion and draws the random values. The sweep takes
one channel per unit — channels never interact and within a channel the hints keep the official order, so any
split gives the official bits — with an unrolled path for the default interior 3×3 patch and prefetches a few
hints ahead; it is posted gated (``worksharing.new_control(gated=True)``) so the helper moves on to it without going
back to sleep. ``FusionPipeline`` hallucinates in place (it owns the freshly built stacks): no copies.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from levstereo_core import worksharing
from levstereo_core._intrinsics import prefetch
from levstereo_core.config import ConfigError, param
from levstereo_core.geometry import HintMap, hint_points
from levstereo_core.hallucination._pool import OUTPUT_POOL
from levstereo_core.jit import kernel, kernel_with
from levstereo_core.occlusion import visible_hints
from levstereo_core.worksharing import claim, finished, open_gate, wait_open

__all__ = ["VSHConfig", "VSHError", "vsh", "value_range"]


_RANGE_CHUNK = 1 << 16  # float32 values per unit of the min/max pass (256 KiB): balances two threads
_NO_KEYS = np.zeros(1, dtype=np.int32)


class VSHError(ValueError):
    """VSH cannot run on this input (shape mismatch between stacks and hints)."""


@dataclass(frozen=True)
class VSHConfig:
    """Virtual Stack Hallucination settings (defaults = the paper's evaluation scripts)."""

    patch_size: int = param(3, "odd patch side around each hint")
    uniform_patch: bool = param(True, "one random value per hint and channel (else one per patch pixel)")
    alpha: float = param(0.5, "blending factor: new = alpha * pattern + (1 - alpha) * old")
    splatting: bool = param(True, "split the right-view write over the floor/ceil columns of the disparity")
    mask_occlusions: bool = param(True, "occluded hints copy right content into the left instead of a pattern")
    value_range: str = param("minmax", "value range: minmax of both stacks, or percentile of non-zero values "
                            "(voxel grids)", choices=("minmax", "percentile"))
    percentile_low: float = param(5.0, "lower percentile of the percentile rule")
    percentile_high: float = param(95.0, "upper percentile of the percentile rule")
    fixed_range: tuple[float, ...] = param((), "(low, high) to use instead of a data-driven range; () = data")

    def __post_init__(self) -> None:
        if self.patch_size < 1 or self.patch_size % 2 == 0:
            raise ConfigError(f"VSHConfig.patch_size must be odd and >= 1, got {self.patch_size}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ConfigError(f"VSHConfig.alpha must be in [0, 1], got {self.alpha}")
        if self.value_range not in ("minmax", "percentile"):
            raise ConfigError(f"VSHConfig.value_range: {self.value_range!r} is not 'minmax' or 'percentile'")
        if len(self.fixed_range) not in (0, 2):
            raise ConfigError(f"VSHConfig.fixed_range must be () or (low, high), got {self.fixed_range}")
        if not 0.0 <= self.percentile_low <= self.percentile_high <= 100.0:
            raise ConfigError("VSHConfig percentiles must satisfy 0 <= low <= high <= 100")


# ---------------------------------------------------------------------------------------------- range
# Min/max over float32 values via a monotone int32 key (k = b ^ ((b >> 31) & 0x7fffffff) orders the bit
# patterns like the floats): integer min/max reductions vectorise, float ones do not in numba. Every step is cast
# back to int32 (numba widens int32 arithmetic to int64, which halves the vector lanes: measured 17 vs 28 GB/s),
# so the pass runs at the memory bandwidth.
@kernel
def _minmax_keys(src, lo_index, hi_index, dst, copy):
    """The (min, max) keys of ``src[lo_index:hi_index]`` (int32 view of float32 data); with ``copy`` it is also
    copied into ``dst`` on the way (one pass)."""
    lo = np.int32(0x7FFFFFFF)
    hi = np.int32(-0x80000000)
    a = src[lo_index:hi_index]
    if copy:
        out = dst[lo_index:hi_index]
        for i in range(a.shape[0]):
            b = a[i]
            out[i] = b
            k = np.int32(b ^ (np.int32(b >> 31) & np.int32(0x7FFFFFFF)))
            lo = min(lo, k)
            hi = max(hi, k)
    else:
        for i in range(a.shape[0]):
            b = a[i]
            k = np.int32(b ^ (np.int32(b >> 31) & np.int32(0x7FFFFFFF)))
            lo = min(lo, k)
            hi = max(hi, k)
    return lo, hi


@kernel
def _range_pass(control, n_units, src_l, src_r, dst_l, dst_r, copy, lo_keys, hi_keys):
    """Shared pass (``worksharing``) over both stacks (flat int32 views): units ``u < n_units // 2`` are chunks of the
    left stack, the others of the right one; unit ``u`` stores its (min, max) keys at ``u`` (and copies its chunk
    with ``copy``). Returns the number of units this thread did."""
    per_stack = n_units // 2
    n = src_l.shape[0]
    done = 0
    while True:
        u = claim(control, n_units)
        if u < 0:
            break
        k = u % per_stack
        a = n * k // per_stack
        b = n * (k + 1) // per_stack
        if u < per_stack:
            lo, hi = _minmax_keys(src_l, a, b, dst_l, copy)
        else:
            lo, hi = _minmax_keys(src_r, a, b, dst_r, copy)
        lo_keys[u] = lo
        hi_keys[u] = hi
        finished(control)
        done += 1
    return done


@kernel
def _gather_nonzero(src, out):
    """Copy the non-zero values of a 1-D float32 array into ``out``; returns how many."""
    n = 0
    for i in range(src.shape[0]):
        v = src[i]
        out[n] = v
        n += v != 0  # branch-free: overwritten unless non-zero
    return n


def _percentiles(values: np.ndarray, qs) -> list[float]:
    """``np.percentile(values, qs)`` for float32 ``values`` without NaN (method 'linear'; bit-identical), with one
    in-place partition at the (up to four) order statistics needed instead of numpy's copies (``values`` is
    reordered)."""
    n = values.shape[0]
    virtual = [(n - 1) * (float(q) / 100.0) for q in qs]
    prev = [min(max(int(np.floor(v)), 0), n - 1) for v in virtual]
    nxt = [min(p + 1, n - 1) for p in prev]
    values.partition(sorted(set(prev + nxt)))
    out = []
    for v, p, q in zip(virtual, prev, nxt):
        # numpy's _lerp: the difference in the array's dtype (float32), the interpolation in float64
        a, b, t = values[p], values[q], v - p
        diff = float(b - a)
        out.append(float(b) - diff * (1.0 - t) if t >= 0.5 else float(a) + diff * t)
    return out


def _nonzero_percentiles(stack: np.ndarray, low: float, high: float):
    flat = np.ascontiguousarray(stack, dtype=np.float32).reshape(-1)
    buf = np.empty(flat.shape[0] + 1, dtype=np.float32)
    n = _gather_nonzero(flat, buf)
    if n == 0:
        return None
    lo, hi = _percentiles(buf[:n], (low, high))
    return lo, hi


def value_range(left_stack: np.ndarray, right_stack: np.ndarray, config: VSHConfig | None = None) -> tuple[float, float]:
    """The range [S−, S+) of the random values for a pair of stacks (see the module docstring)."""
    config = config or VSHConfig()
    if config.fixed_range:
        return float(config.fixed_range[0]), float(config.fixed_range[1])
    if config.value_range == "percentile":
        ranges = [r for r in (_nonzero_percentiles(s, config.percentile_low, config.percentile_high)
                              for s in (left_stack, right_stack)) if r is not None]
        if ranges:
            return min(r[0] for r in ranges), max(r[1] for r in ranges)
    return (float(min(np.min(left_stack), np.min(right_stack))),
            float(max(np.max(left_stack), np.max(right_stack))))


# ---------------------------------------------------------------------------------------------- kernel
@kernel_with(inline="always")  # inlined into the loops below: one call per hint and channel would dominate
def _blend_hint(left, right, i, j, x, y, dval, occ, values, per_pixel, alpha, splatting, half):
    """Blend hint ``i`` into channel ``j`` of ``left``/``right`` ((C, H, W) float32; indexed directly, no views).

    Within a patch row the column order matters (splatted right-view writes of neighbouring patch columns
    overlap); it is the official left-to-right order. Arithmetic in float64, stored as float32, like the
    official numba code.
    """
    height, width = left.shape[1], left.shape[2]
    side = 2 * half + 1
    beta = 1.0 - alpha
    d = np.int64(np.rint(dval))
    d0 = np.int64(np.floor(dval))
    d1 = np.int64(np.ceil(dval))
    f = dval - d0
    g = 1.0 - f
    y_lo = max(y - half, 0)
    y_hi = min(y + half, height - 1)
    x_lo = max(x - half, 0)
    x_hi = min(x + half, width - 1)
    # the right column whose bounds decide the case; fix of the official bug: without splatting the official
    # code checks x − floor(D) + dx but writes x − round(D) + dx (possibly column −1)
    shift = d0 if splatting else d
    for ly in range(y_lo, y_hi + 1):
        base = (ly - y + half) * side - x + half
        for lx in range(x_lo, x_hi + 1):
            r = values[i, j, base + lx if per_pixel else 0]
            main = lx - shift
            inside = main >= 0 and main <= width - 1
            if not inside or not occ:
                # left pattern (also for a match outside the right image: known left-side occlusion)
                left[j, ly, lx] = r * alpha + left[j, ly, lx] * beta
                if not inside:
                    continue
                if splatting:
                    old = np.float64(right[j, ly, main])
                    right[j, ly, main] = (r * alpha + old * beta) * g + old * f
                    c1 = lx - d1  # <= main <= W − 1
                    if c1 >= 0:
                        old = np.float64(right[j, ly, c1])
                        right[j, ly, c1] = (r * alpha + old * beta) * f + old * g
                else:
                    right[j, ly, main] = r * alpha + right[j, ly, main] * beta
            else:
                # occluded: right unchanged, left takes the right-view content at the match
                if splatting:
                    r0 = np.float64(right[j, ly, main])
                    c1 = lx - d1
                    # fix: the official code reads column x − ceil(D) + dx unchecked (can be −1)
                    r1 = np.float64(right[j, ly, c1]) if c1 >= 0 else r0
                    match = r0 * g + r1 * f
                else:
                    match = np.float64(right[j, ly, main])
                left[j, ly, lx] = match * alpha + left[j, ly, lx] * beta


@kernel
def _key_float(key):
    """The float32 value (as float64) whose monotone int32 key is ``key``."""
    bits = np.empty(1, dtype=np.int32)
    bits[0] = np.int32(key ^ (np.int32(key >> 31) & np.int32(0x7FFFFFFF)))
    return np.float64(bits.view(np.float32)[0])


@kernel
def _prepare_sweep(lo_keys, hi_keys, per_stack, s_lo, s_hi, values, control):
    """Between the range pass and the sweep, in one call: the value range — from the units' keys when
    ``per_stack > 0`` (Python's ``min``/``max`` of the two views' floats), else the given ``s_lo``/``s_hi`` — and
    the random values scaled in place to ``u·(S+ − S−) + S−`` (the same two float64 operations as numpy's); then
    it opens the sweep's gate (``control``). Returns (S−, S+)."""
    if per_stack > 0:
        lo_a, lo_b = lo_keys[0], lo_keys[per_stack]
        hi_a, hi_b = hi_keys[0], hi_keys[per_stack]
        for u in range(1, per_stack):
            lo_a = min(lo_a, lo_keys[u])
            lo_b = min(lo_b, lo_keys[per_stack + u])
            hi_a = max(hi_a, hi_keys[u])
            hi_b = max(hi_b, hi_keys[per_stack + u])
        a, b = _key_float(lo_a), _key_float(lo_b)
        s_lo = b if b < a else a  # Python's min(a, b)
        a, b = _key_float(hi_a), _key_float(hi_b)
        s_hi = b if b > a else a  # Python's max(a, b)
    span = s_hi - s_lo
    flat = values.reshape(values.size)
    for k in range(flat.shape[0]):
        flat[k] = flat[k] * span + s_lo
    open_gate(control)
    return s_lo, s_hi


_PREFETCH_AHEAD = 8  # hints: the patch rows of hint i + 8 are requested while hint i is blended


@kernel
def _scan_pass(control, n_units, left, right, xs, ys, ds, occluded, values, alpha, splatting, half):
    """Blend all hints into ``left``/``right`` (C, H, W) float32 in place, as a shared pass (``worksharing``) whose unit
    ``j`` is channel ``j``; ``values`` (n, C, 1 or P²) float64, scaled by :func:`_prepare_sweep`, which opens the
    gate of the gated ``control``. Returns the number of units this thread did.

    Channels never interact and within a channel the hints keep the official (row-major) order, so the result is
    bit for bit the official hint-by-hint, channel-by-channel scan whichever thread sweeps which channel. The
    sweep is bound by instructions and by cache misses about equally, so the rows of a hint a few places ahead
    are prefetched, and the default case — a 3×3 patch with one value, fully inside the image, whose splatted
    columns ``x − floor(D) + dx`` and ``x − ceil(D) + dx = x − floor(D) + dx − 1`` (fractional D) are inside too —
    is written out here (measured 1.3× the speed of the general loop; as an inlined function it lost most of
    that). It performs the general loop's float64 operations on the same values in the same order per pixel, so
    it gives the same bits: of a patch row's four right pixels ``q … q + 3`` (from column ``x − ceil(D) − 1``),
    ``q`` takes the ceil-column (f) write of the first patch column, ``q + 1`` and ``q + 2`` the floor-column (g)
    write of one patch column then the f write of the next, ``q + 3`` the g write of the last, and no other write
    of the hint touches them in between.
    """
    channels, height, width = left.shape
    plane = height * width
    L = left.reshape(channels * plane)
    R = right.reshape(channels * plane)
    per_pixel = values.shape[2] > 1
    unrolled = half == 1 and splatting and not per_pixel
    beta = 1.0 - alpha
    n = xs.shape[0]
    done = 0
    if not wait_open(control):
        return done
    while True:
        j = claim(control, n_units)
        if j < 0:
            break
        base = j * plane
        for i in range(n):
            if i + _PREFETCH_AHEAD < n:
                k = i + _PREFETCH_AHEAD
                yk = np.int64(ys[k])
                xk = np.int64(xs[k])
                xr = xk - np.int64(ds[k]) - 1
                for ly in range(max(yk - 1, 0), min(yk + 1, height - 1) + 1):
                    prefetch(L, base + ly * width + xk)
                    if xr >= 0:
                        prefetch(R, base + ly * width + xr)
            x = np.int64(xs[i])
            y = np.int64(ys[i])
            dval = np.float64(ds[i])
            occ = occluded[i]
            if unrolled:
                d0 = np.int64(np.floor(dval))
                if (np.int64(np.ceil(dval)) == d0 + 1 and y >= 1 and y <= height - 2 and x >= 1
                        and x <= width - 2 and x - 2 - d0 >= 0):
                    f = dval - d0
                    g = 1.0 - f
                    if occ:  # right unchanged, the left takes the splatted right content at its match
                        for ly in range(y - 1, y + 2):
                            p = base + ly * width + x - 1
                            q = base + ly * width + x - 2 - d0
                            o0 = np.float64(R[q])
                            o1 = np.float64(R[q + 1])
                            o2 = np.float64(R[q + 2])
                            o3 = np.float64(R[q + 3])
                            L[p] = (o1 * g + o0 * f) * alpha + L[p] * beta
                            L[p + 1] = (o2 * g + o1 * f) * alpha + L[p + 1] * beta
                            L[p + 2] = (o3 * g + o2 * f) * alpha + L[p + 2] * beta
                    else:
                        ra = values[i, j, 0] * alpha
                        for ly in range(y - 1, y + 2):
                            p = base + ly * width + x - 1
                            q = base + ly * width + x - 2 - d0
                            L[p] = ra + L[p] * beta
                            L[p + 1] = ra + L[p + 1] * beta
                            L[p + 2] = ra + L[p + 2] * beta
                            o0 = np.float64(R[q])
                            o1 = np.float64(R[q + 1])
                            o2 = np.float64(R[q + 2])
                            o3 = np.float64(R[q + 3])
                            t1 = np.float64(np.float32((ra + o1 * beta) * g + o1 * f))
                            t2 = np.float64(np.float32((ra + o2 * beta) * g + o2 * f))
                            R[q] = (ra + o0 * beta) * f + o0 * g
                            R[q + 1] = (ra + t1 * beta) * f + t1 * g
                            R[q + 2] = (ra + t2 * beta) * f + t2 * g
                            R[q + 3] = (ra + o3 * beta) * g + o3 * f
                    continue
            _blend_hint(left, right, i, j, x, y, dval, occ, values, per_pixel, alpha, splatting, half)
        finished(control)
        done += 1
    return done


# ---------------------------------------------------------------------------------------------- API
def _as_chw(stack: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(stack)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise VSHError(f"{name} must be a (C, H, W) or (H, W) stack, got shape {arr.shape}")
    return arr


def vsh(left_stack: np.ndarray, right_stack: np.ndarray, hints, *, config: VSHConfig | None = None,
        rng: np.random.Generator | None = None, inplace: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Virtual Stack Hallucination on a pair of stacks.

    Args:
        left_stack, right_stack: (C, H, W) (or (H, W)) stacks of the same shape; any float dtype.
        hints: (H, W) left-view disparity (0 = no hint; NaN/inf ignored) or a :class:`HintMap`.
        config: :class:`VSHConfig` (default: the paper's 3×3 uniform patches, α = 0.5, splatting, occlusions).
        rng: the generator of the random values (default ``numpy.random.default_rng(0)``: deterministic).
            The values are drawn as ``rng.random((n_hints, C, 1 or patch²)) · (S+ − S−) + S−`` with the hints in
            row-major order.
        inplace: write into the given stacks (C-contiguous float32) instead of copies — for pipelines that own
            freshly built stacks; saves the two copies.

    Returns:
        float32 ``(left, right)`` stacks of the input shape: new arrays (the inputs are not modified), or the
        inputs themselves with ``inplace``.
    """
    config = config or VSHConfig()
    rng = np.random.default_rng(0) if rng is None else rng
    disparity = hints.disparity if isinstance(hints, HintMap) else np.asarray(hints)
    squeeze = np.ndim(left_stack) == 2
    left_in = _as_chw(left_stack, "left_stack")
    right_in = _as_chw(right_stack, "right_stack")
    if left_in.shape != right_in.shape:
        raise VSHError(f"left and right stacks differ in shape: {left_in.shape} vs {right_in.shape}")
    channels, height, width = left_in.shape
    if disparity.ndim != 2 or disparity.shape != (height, width):
        raise VSHError(f"hints of shape {disparity.shape} do not match the stacks' (H, W) = {(height, width)}")

    if left_in.size == 0:  # no channels (or pixels): nothing to hallucinate
        out = (left_in.astype(np.float32), right_in.astype(np.float32))
        return (out[0][0], out[1][0]) if squeeze else out
    need_minmax = not config.fixed_range and config.value_range == "minmax"
    fast = all(a.dtype == np.float32 and a.flags.c_contiguous for a in (left_in, right_in))
    if inplace:
        if not fast:
            raise VSHError("inplace=True needs C-contiguous float32 stacks")
        if np.may_share_memory(left_in, right_in):
            raise VSHError("inplace=True needs two separate stacks; left_stack and right_stack share memory")
        left, right, copy = left_in, right_in, False
    elif fast:  # copies into recycled buffers, fused with the min/max pass
        left = OUTPUT_POOL.array(left_in.shape, np.float32)
        right = OUTPUT_POOL.array(right_in.shape, np.float32)
        copy = True
    else:
        left = np.ascontiguousarray(left_in, dtype=np.float32)
        right = np.ascontiguousarray(right_in, dtype=np.float32)
        if left is left_in or right is right_in:  # no conversion happened: still copy (never write the inputs)
            left, right = left.copy(), right.copy()
        copy = False
    # The min/max (and copy) pass over both stacks starts on the helper thread while this one extracts the
    # hints; both threads then share what is left of it.
    range_job = None
    if need_minmax or copy:
        per_stack = max(1, -(-left.size // _RANGE_CHUNK))
        range_units = 2 * per_stack
        range_control = worksharing.new_control()
        lo_keys = np.empty(range_units, dtype=np.int32)
        hi_keys = np.empty(range_units, dtype=np.int32)
        src_l, src_r = (left_in, right_in) if copy else (left, right)
        range_args = (range_control, range_units, src_l.reshape(-1).view(np.int32),
                      src_r.reshape(-1).view(np.int32), left.reshape(-1).view(np.int32),
                      right.reshape(-1).view(np.int32), copy, lo_keys, hi_keys)
        range_job = worksharing.post(_range_pass, range_args)

    xs, ys, ds = hint_points(disparity)
    n_pts = xs.shape[0]
    if n_pts:
        # the sweep is posted now, gated: the helper goes on to it after the range pass and starts as soon as
        # _prepare_sweep has written its inputs, without a wake-up in between
        area = config.patch_size * config.patch_size
        values = np.empty((n_pts, channels, 1 if config.uniform_patch else area), dtype=np.float64)
        occluded = np.zeros(n_pts, dtype=np.bool_)
        scan_control = worksharing.new_control(gated=True)
        scan_args = (scan_control, channels, left, right, xs, ys, ds, occluded, values, float(config.alpha),
                     bool(config.splatting), (config.patch_size - 1) // 2)
        scan_job = worksharing.post(_scan_pass, scan_args)
        try:
            if config.mask_occlusions:
                np.logical_not(visible_hints(xs, ys, ds, height, width), out=occluded)
            rng.random(out=values)
            if need_minmax or copy:
                worksharing.join(range_job, _range_pass, range_args, range_control, range_units)
            if need_minmax:
                s_lo = s_hi = 0.0  # from the keys
            else:
                s_lo, s_hi = value_range(left, right, config)
            _prepare_sweep(lo_keys if need_minmax else _NO_KEYS, hi_keys if need_minmax else _NO_KEYS,
                           per_stack if need_minmax else 0, float(s_lo), float(s_hi), values, scan_control)
        except BaseException:
            scan_control[0] = channels  # nothing for the helper to do ...
            scan_control[2] = 1  # ... and no reason to wait
            raise
        worksharing.join(scan_job, _scan_pass, scan_args, scan_control, channels)
    elif need_minmax or copy:
        worksharing.join(range_job, _range_pass, range_args, range_control, range_units)
    if squeeze:
        return left[0], right[0]
    return left, right
