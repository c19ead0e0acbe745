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
data pass. The percentiles are ``np.percentile``'s bit for bit but found by selection, not sorting: a strided
sample places a narrow value bracket around each percentile, one vectorised pass counts the values below the
brackets and copies the few inside, and the order statistics come from those (checked against the exact counts;
an input the sample misjudges takes the exact gather-and-partition path). The two views are independent calls
(``worksharing.run_concurrently``).

Official bugs fixed here (docs/spec/official_code.md §8.8): without splatting the official bounds check tests ``x −
floor(D) + dx`` but writes/reads ``x − round(D) + dx``, which can be column −1 (numba wraps it to the last column): we
test the column we use. In the occluded+splatting branch the official code reads ``x − ceil(D) + dx`` unchecked: when it
is outside we use the in-image neighbour only. The official right update for occluded points, ``(0·r + 1·R)(1−f) +
R·f``, is ``R`` up to rounding; we leave ``R`` exactly unchanged. Random values come from the passed Generator (the
official code uses the unseeded numba RNG).

Speed: two passes over the stacks, both memory-bound, each a list of independent calls that
``worksharing.run_concurrently`` shares with a helper thread when a core is free (on a busy machine the calling
thread does everything, bit-identically). The min/max pass (fused with the copies unless ``inplace``) runs over
the int32 bit patterns in parts of 4 MiB, in the same round as the call that extracts the hints, tests their
occlusion and draws the random values. The sweep is one call per channel group — channels never interact and
within a channel the hints keep the official order, so any split gives the official bits — with an unrolled path
for the default interior 3×3 patch. ``FusionPipeline`` hallucinates in place (it owns the freshly built stacks):
no copies.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np

from levstereo_core import worksharing
from levstereo_core._intrinsics import prefetch
from levstereo_core.config import ConfigError, param
from levstereo_core.lidar.geometry import HintMap, hint_points
from levstereo_core.buffers import OUTPUT_POOL
from levstereo_core.jit import kernel, kernel_with
from levstereo_core.fusion.occlusion import visible_hints
from levstereo_core.worksharing import run_concurrently

__all__ = ["VSHConfig", "VSHError", "vsh", "value_range"]


_RANGE_PART = 1 << 20  # float32 values per call of the min/max pass (4 MiB): few calls, balanced over two threads
_SWEEP_CALLS = 4  # channel groups of the sweep: independent calls, balanced over two threads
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
# back to int32 (numba widens int32 arithmetic to int64, which halves the vector lanes; docs/performance.md), so
# the pass runs at the memory bandwidth.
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
def _gather_nonzero(src, step, out):
    """Copy the non-zero values among ``src[::step]`` (1-D float32) into ``out``; returns how many."""
    n = 0
    for i in range(0, src.shape[0], step):
        v = src[i]
        out[n] = v
        n += v != 0  # branch-free: overwritten unless non-zero
    return n


def _percentile_ranks(n: int, q: float) -> tuple[float, int, int]:
    """numpy's 'linear' percentile ``q`` of ``n`` sorted values: (virtual index, lower rank, upper rank)."""
    virtual = (n - 1) * (float(q) / 100.0)
    lower = min(max(int(np.floor(virtual)), 0), n - 1)
    return virtual, lower, min(lower + 1, n - 1)


def _lerp(a, b, virtual: float, lower: int) -> float:
    """numpy's ``_lerp`` between the order statistics ``a <= b`` (float32): the difference in float32, the
    interpolation in float64, bit-identical to ``np.percentile``."""
    t = virtual - lower
    diff = float(b - a)
    return float(b) - diff * (1.0 - t) if t >= 0.5 else float(a) + diff * t


def _percentiles(values: np.ndarray, qs) -> list[float]:
    """``np.percentile(values, qs)`` for float32 ``values`` without NaN (method 'linear'; bit-identical), with one
    in-place partition at the (up to four) order statistics needed instead of numpy's copies (``values`` is
    reordered)."""
    ranks = [_percentile_ranks(values.shape[0], q) for q in qs]
    values.partition(sorted({r for _, lower, upper in ranks for r in (lower, upper)}))
    return [_lerp(values[lower], values[upper], virtual, lower) for virtual, lower, upper in ranks]


def _exact_nonzero_percentiles(flat: np.ndarray, low: float, high: float) -> tuple[float, float] | None:
    """The (low, high) percentiles of the non-zero values of ``flat`` (1-D float32) by gathering them all and one
    partition (the reference the fast path falls back to); None without non-zero values."""
    buf = np.empty(flat.shape[0] + 1, dtype=np.float32)
    n = _gather_nonzero(flat, 1, buf)
    if n == 0:
        return None
    lo, hi = _percentiles(buf[:n], (low, high))
    return lo, hi


_SELECT_CHUNK = 4096  # values per chunk of the bracket pass: its membership bytes stay in the L1 cache
_BYTE_LSB = np.uint64(0x0101010101010101)  # the lowest bit of each byte of a 64-bit word


@kernel
def _lowest_set_byte(word):
    """The index (0–7) of the lowest non-zero byte of ``word`` (uint64, not zero) whose value uses bits 0–1
    only: the count of the bytes wholly below its lowest set bit (a multiply adds up their marker bits). Byte
    ``k`` of a uint8 array viewed as uint64 is bits ``8k … 8k + 7`` on little-endian machines (x86-64, aarch64:
    every ROS 2 tier-1 platform)."""
    lowest_bit = word & (~word + np.uint64(1))
    below = (lowest_bit - np.uint64(1)) >> np.uint64(1)
    return np.int64(((below & _BYTE_LSB) * _BYTE_LSB) >> np.uint64(56))


@kernel
def _bracket_pass(flat, low_from, low_to, high_from, high_to, low_values, high_values):
    """One pass over ``flat`` (1-D float32) for the percentile selection: returns (non-zero values, NaNs, values
    ``< low_from``, values ``< high_from``, non-zero values in ``[low_from, low_to]``, non-zero values in
    ``[high_from, high_to]``), and copies the values of the two brackets into ``low_values`` / ``high_values``
    (as many as fit: a count above the capacity means the copy is incomplete).

    Per chunk, one vectorised loop does the counts (int32 reductions) and stores a membership byte per value
    (bit 0: low bracket, bit 1: high bracket); the copy then reads the memberships eight at a time and visits
    only the set bytes of the few words not zero, without branches. Zeros are left out in the copy, not in the
    vectorised loop: a zero test there stops it vectorising, and a bracket holds zero only when a percentile of
    the non-zero values lies next to it (docs/performance.md).
    """
    n = flat.shape[0]
    member = np.zeros(_SELECT_CHUNK, np.uint8)
    words = member.view(np.uint64)
    nonzero = nan = below_low = below_high = 0
    n_low = n_high = 0
    last_low = low_values.shape[0] - 1
    last_high = high_values.shape[0] - 1
    for start in range(0, n, _SELECT_CHUNK):
        m = min(_SELECT_CHUNK, n - start)
        chunk = flat[start:start + m]
        # int32 accumulators, cast at every step: numba widens int32 arithmetic to int64 (half the lanes)
        c_nonzero = c_nan = c_low = c_high = np.int32(0)
        for i in range(m):
            v = chunk[i]
            c_nonzero = np.int32(c_nonzero + np.int32(v != 0))
            c_nan = np.int32(c_nan + np.int32(v != v))
            c_low = np.int32(c_low + np.int32(v < low_from))
            c_high = np.int32(c_high + np.int32(v < high_from))
            member[i] = (np.uint8((v >= low_from) & (v <= low_to))
                         + np.uint8(2) * np.uint8((v >= high_from) & (v <= high_to)))
        nonzero += c_nonzero
        nan += c_nan
        below_low += c_low
        below_high += c_high
        member[m:] = 0  # the last chunk: no stale memberships after it
        for g in range((m + 7) // 8):
            word = words[g]
            while word != 0:
                i = 8 * g + _lowest_set_byte(word)
                word &= ~(np.uint64(0xFF) << np.uint64(8 * (i - 8 * g)))
                v = chunk[i]
                bits = np.int64(member[i]) * np.int64(v != 0)
                # written unconditionally, counted by membership; past the capacity the last slot is reused
                low_values[min(n_low, last_low)] = v
                high_values[min(n_high, last_high)] = v
                n_low += bits & 1
                n_high += bits >> 1
    return nonzero, nan, below_low, below_high, n_low, n_high


_SAMPLE_SIZE = 1 << 16  # strided sample that places the brackets (about 4 MiB of cache lines)
_SAMPLE_MIN_NONZERO = 512  # fewer non-zero values in the sample: the exact path (there are few of them)
_SAMPLE_SIGMAS = 4.0  # bracket half-width in standard errors of a sample quantile


def _sample_bracket(sorted_sample: np.ndarray, q: float) -> tuple[np.float32, np.float32, float]:
    """A value bracket ``[from, to]`` that holds the percentile ``q`` of the population with near certainty (the
    sample quantiles ``q ± 4`` standard errors, widened by one sample value on each side) and the fraction of
    the population expected inside it."""
    m = sorted_sample.shape[0]
    p = float(q) / 100.0
    half = _SAMPLE_SIGMAS * np.sqrt(max(p * (1.0 - p), 1.0 / m) / m)
    i_from = int(np.floor((p - half) * (m - 1))) - 1
    i_to = int(np.ceil((p + half) * (m - 1))) + 1
    lo = sorted_sample[i_from] if i_from >= 0 else np.float32(-np.inf)
    hi = sorted_sample[i_to] if i_to < m else np.float32(np.inf)
    return np.float32(lo), np.float32(hi), (min(i_to, m - 1) - max(i_from, 0) + 1) / m


def _selected_nonzero_percentiles(flat: np.ndarray, low: float, high: float):
    """The (low, high) percentiles of the non-zero values of ``flat`` (1-D float32, NaN-free for this path) by
    selection: a strided sample places a narrow value bracket around each percentile, one pass
    (:func:`_bracket_pass`) counts the values below each bracket and copies the bracket's values, and the order
    statistics come from partitioning those few. The bracket is checked against the exact counts; returns
    ``"exact"`` when the selection cannot decide (too few non-zero values in the sample, NaN, a bracket that
    missed its rank or overflowed: the caller then takes the exact path), None without non-zero values."""
    step = max(1, flat.shape[0] // _SAMPLE_SIZE)
    sample = np.empty(-(-flat.shape[0] // step) + 1, dtype=np.float32)
    sample = sample[:_gather_nonzero(flat, step, sample)]
    if sample.shape[0] < _SAMPLE_MIN_NONZERO or np.isnan(sample).any():
        return "exact"
    sample.sort()
    low_from, low_to, low_share = _sample_bracket(sample, low)
    high_from, high_to, high_share = _sample_bracket(sample, high)
    expected = sample.shape[0] * step  # non-zero values in the population, about
    low_values = np.empty(int(2 * low_share * expected) + 1024, np.float32)
    high_values = np.empty(int(2 * high_share * expected) + 1024, np.float32)
    nonzero, nan, below_low, below_high, n_low, n_high = _bracket_pass(
        flat, low_from, low_to, high_from, high_to, low_values, high_values)
    if nan:
        return "exact"
    if nonzero == 0:
        return None
    zeros = flat.shape[0] - nonzero  # +0.0 and −0.0: below a positive bracket start, not a negative one
    out = []
    for q, start, values_to, below, count, values in ((low, low_from, low_to, below_low, n_low, low_values),
                                                     (high, high_from, high_to, below_high, n_high, high_values)):
        below -= zeros if start > 0 else 0
        virtual, lower, upper = _percentile_ranks(nonzero, q)
        if lower < below or upper >= below + count:
            return "exact"
        if start == values_to:  # a bracket of equal values (ties): no need for the copies
            out.append(_lerp(start, start, virtual, lower))
            continue
        if count > values.shape[0]:
            return "exact"
        inside = values[:count]
        inside.partition(sorted({lower - below, upper - below}))
        out.append(_lerp(inside[lower - below], inside[upper - below], virtual, lower))
    return out[0], out[1]


def _nonzero_percentiles(stack: np.ndarray, low: float, high: float) -> tuple[float, float] | None:
    """``(np.percentile(v, low), np.percentile(v, high))`` of the non-zero values ``v`` of ``stack``, bit for bit;
    None if there are none."""
    flat = np.ascontiguousarray(stack, dtype=np.float32).reshape(-1)
    found = _selected_nonzero_percentiles(flat, low, high) if flat.shape[0] >= 4 * _SAMPLE_SIZE else "exact"
    return _exact_nonzero_percentiles(flat, low, high) if found == "exact" else found


def value_range(left_stack: np.ndarray, right_stack: np.ndarray, config: VSHConfig | None = None) -> tuple[float, float]:
    """The range [S−, S+) of the random values for a pair of stacks (see the module docstring)."""
    config = config or VSHConfig()
    if config.fixed_range:
        return float(config.fixed_range[0]), float(config.fixed_range[1])
    if config.value_range == "percentile":
        found: list = [None, None]
        stacks = (left_stack, right_stack)

        def view(k: int) -> None:
            found[k] = _nonzero_percentiles(stacks[k], config.percentile_low, config.percentile_high)

        run_concurrently([partial(view, 0), partial(view, 1)])
        ranges = [r for r in found if r is not None]
        if ranges:
            return min(r[0] for r in ranges), max(r[1] for r in ranges)
    return (float(min(np.min(left_stack), np.min(right_stack))),
            float(max(np.max(left_stack), np.max(right_stack))))


# ---------------------------------------------------------------------------------------------- kernel
class HintList(NamedTuple):
    """The hints in the official (row-major) order and the occlusion verdict of each."""

    x: np.ndarray  # int32 column
    y: np.ndarray  # int32 row
    d: np.ndarray  # float32 disparity
    occluded: np.ndarray  # bool: the right view is left unchanged, the left takes the right content


class Blend(NamedTuple):
    """How a hint is blended: ``new = alpha · pattern + (1 − alpha) · old``, splatting on or off, patch half-side."""

    alpha: float
    splatting: bool
    half: int


@kernel_with(inline="always")  # inlined into the loops below: one call per hint and channel would dominate
def _blend_hint(left, right, hints, i, j, values, blend):
    """Blend hint ``i`` into channel ``j`` of ``left``/``right`` ((C, H, W) float32; indexed directly, no views)
    with its random values ``values[i, j]`` (one, or one per patch pixel).

    Within a patch row the column order matters (splatted right-view writes of neighbouring patch columns
    overlap); it is the official left-to-right order. Arithmetic in float64, stored as float32, like the
    official numba code.
    """
    height, width = left.shape[1], left.shape[2]
    x = np.int64(hints.x[i])
    y = np.int64(hints.y[i])
    dval = np.float64(hints.d[i])
    occ = hints.occluded[i]
    per_pixel = values.shape[2] > 1
    alpha, splatting, half = blend.alpha, blend.splatting, blend.half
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
def _prepare_sweep(lo_keys, hi_keys, per_stack, s_lo, s_hi, values):
    """Between the range pass and the sweep, in one call: the value range — from the parts' keys when
    ``per_stack > 0`` (Python's ``min``/``max`` of the two views' floats), else the given ``s_lo``/``s_hi`` — and
    the random values scaled in place to ``u·(S+ − S−) + S−`` (the same two float64 operations as numpy's).
    Returns (S−, S+)."""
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
    return s_lo, s_hi


_PREFETCH_AHEAD = 8  # hints: the patch rows of hint i + 8 are requested while hint i is blended


@kernel
def _sweep_channels(left, right, hints, values, blend, first, end):
    """Blend all hints into the channels ``first … end − 1`` of ``left``/``right`` (C, H, W) float32 in place;
    ``values`` (n, C, 1 or P²) float64, scaled by :func:`_prepare_sweep`.

    Channels never interact and within a channel the hints keep the official (row-major) order, so the result is
    bit for bit the official hint-by-hint, channel-by-channel scan whichever thread sweeps which channel group.
    The sweep is bound by instructions and by cache misses about equally, so the rows of a hint a few places
    ahead are prefetched (``_intrinsics.prefetch``, a hint without effect on the results), and the default
    case — a 3×3 patch with one value, fully inside the image, whose splatted columns ``x − floor(D) + dx`` and
    ``x − ceil(D) + dx = x − floor(D) + dx − 1`` (fractional D) are inside too — is written out here (faster than
    the general loop, and than the same code as an inlined function; see docs/performance.md). It performs the general loop's float64 operations on the same values in the same order per pixel, so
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
    alpha = blend.alpha
    unrolled = blend.half == 1 and blend.splatting and not per_pixel
    beta = 1.0 - alpha
    n = hints.x.shape[0]
    for j in range(first, end):
        base = j * plane
        for i in range(n):
            if i + _PREFETCH_AHEAD < n:  # the patch rows of a hint a few places ahead (see the docstring)
                k = i + _PREFETCH_AHEAD
                yk = np.int64(hints.y[k])
                xk = np.int64(hints.x[k])
                xr = xk - np.int64(hints.d[k]) - 1
                for ly in range(max(yk - 1, 0), min(yk + 1, height - 1) + 1):
                    prefetch(L, base + ly * width + xk)
                    if xr >= 0:
                        prefetch(R, base + ly * width + xr)
            x = np.int64(hints.x[i])
            y = np.int64(hints.y[i])
            dval = np.float64(hints.d[i])
            occ = hints.occluded[i]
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
            _blend_hint(left, right, hints, i, j, values, blend)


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
    # One round of independent calls: the min/max (and copy) pass over both stacks in parts, and the hints —
    # extraction, occlusion test, random values — on the GIL-holding side (the calling thread claims it first).
    found: dict = {}

    def prepare_hints() -> None:
        xs, ys, ds = hint_points(disparity)
        occluded = np.zeros(xs.shape[0], dtype=np.bool_)
        if xs.shape[0]:
            if config.mask_occlusions:
                np.logical_not(visible_hints(xs, ys, ds, height, width), out=occluded)
            area = config.patch_size * config.patch_size
            values = np.empty((xs.shape[0], channels, 1 if config.uniform_patch else area), dtype=np.float64)
            rng.random(out=values)
            found["values"] = values
        found["hints"] = HintList(xs, ys, ds, occluded)

    calls = [prepare_hints]
    if need_minmax or copy:
        per_stack = max(1, -(-left.size // _RANGE_PART))
        lo_keys = np.empty(2 * per_stack, dtype=np.int32)
        hi_keys = np.empty(2 * per_stack, dtype=np.int32)
        src_l, src_r = (left_in, right_in) if copy else (left, right)
        flats = ((src_l.reshape(-1).view(np.int32), left.reshape(-1).view(np.int32)),
                 (src_r.reshape(-1).view(np.int32), right.reshape(-1).view(np.int32)))

        def range_part(u: int) -> None:
            src, dst = flats[u // per_stack]
            k = u % per_stack
            lo_keys[u], hi_keys[u] = _minmax_keys(src, src.shape[0] * k // per_stack,
                                                  src.shape[0] * (k + 1) // per_stack, dst, copy)

        calls += [partial(range_part, u) for u in range(2 * per_stack)]
    worksharing.run_concurrently(calls)
    hint_list = found["hints"]
    if hint_list.x.shape[0]:
        values = found["values"]
        if need_minmax:
            _prepare_sweep(lo_keys, hi_keys, per_stack, 0.0, 0.0, values)
        else:
            s_lo, s_hi = value_range(left, right, config)
            _prepare_sweep(_NO_KEYS, _NO_KEYS, 0, float(s_lo), float(s_hi), values)
        blend = Blend(float(config.alpha), bool(config.splatting), (config.patch_size - 1) // 2)
        groups = min(channels, _SWEEP_CALLS)
        worksharing.run_concurrently([
            partial(_sweep_channels, left, right, hint_list, values, blend, channels * g // groups,
                    channels * (g + 1) // groups) for g in range(groups)])
    if squeeze:
        return left[0], right[0]
    return left, right
