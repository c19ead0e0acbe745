"""Back-in-Time Hallucination (BTH): fictitious raw events inserted into both event streams.

For every visible LiDAR hint ``(x, y, D)`` and each of its ``K`` copies, a ``patch × patch`` block of events is
written at ``(x + dx, y + dy)`` in the left stream and at ``(x_c + dx, y + dy)`` in the right stream, with the same
timestamp and polarity in both (``x_c = x − round(D)`` without splatting, round half to even as the official
numba ``round``). A patch pixel outside the left image gives no event; one whose right column is outside the
image gives a left-only event (the official "known left-side occlusion").

Modes (:class:`BTHConfig`, defaults = the paper's evaluation scripts, official ``h-mdes``):

* ``repeated`` (paper "BTH"): B = 12 slots over the conservative window ``[t−, t+]`` (``t− = max`` of the two
  first timestamps, ``t+ = min`` of the two last), slot times ``t_b = t− + (2^b − 1)/2^b · (t+ − t−)``,
  b = 1 … B, rounded to the nearest ns (half to even); every hint goes to one uniformly random slot.
  ``official_timing=True`` reproduces the code instead of the paper formula: slots 1 … B−1 shifted by −1 µs and
  the last slot exactly at ``t+`` (spec §8.2).
* ``single`` (paper "BTH single", official ``h-naive``): every hint at one time τ: the scan time ``t_z``
  (``single_time="scan"``) or the requested time = the end of the window ``t+`` (``"window_end"``, the official
  ``max``), minus 1 µs with ``official_timing``. τ is clamped to ``t+``.

Stale scans (``t_z < t_d``). Single mode places the block at ``t_z`` (the paper: the fictitious events are as
old as the scan that produced them). If ``t_z < t−`` the block is prepended before all real events
(``stale_scan="prepend"``, the official behaviour, spec §2.6: it stretches the window) or clamped to ``t−``
(``"clamp"``). Repeated mode — our documented choice — follows the official code by default and ignores the scan
age (``repeated_stale="ignore"``: the slots always span ``[t−, t+]``, spec §2.7, so BTH numbers are comparable
across offsets); ``"until_scan"`` instead spans ``[t−, min(t+, max(t_z, t−))]`` so no fictitious event is newer
than its scan (a scan older than the window collapses all slots to ``t−``).

Where we differ from the official code (intentionally, the paper's intent):

* the merge is sorted: each fictitious block goes *after* every real event with ``t <= τ`` (the official
  insertion index is one too early and leaves the stream locally unsorted, spec §8.4);
* all randomness comes from the passed ``numpy.random.Generator`` (the official slot map and polarities use the
  unseeded numba RNG, spec §8.11); draws: slots, then per-point copy counts (if a range), then polarities;
* with ``uniform_polarities=False`` each copy draws fresh polarities, as the official code; with True (default)
  the same pattern is reused for all K copies, so the K copies are exact duplicates (spec §8.3).

Speed by design: hints are extracted once, occlusion is tested on the hint list, all fictitious events of all
slots are generated in one numba pass directly into slot order (a counting sort: slot times are increasing),
and each stream gets ONE O(N + M) merge made of 2B + 1 contiguous block copies (binary search per slot), the
sortedness check fused into the timestamp copy. The two merges are independent and memory-bound; with
``parallel_merge`` the right one runs on a second thread (off by default: measured a marginal gain with a free
core and a clear loss on an oversubscribed machine). The output buffers are recycled
(``_pool``) so the merge does not pay a page fault per 4 KiB of output. There is no fused "stack from merged
stream" path: the materialised merge is already memory-bandwidth bound, and a fused path would have to be
written once per representation.
"""
from __future__ import annotations

import concurrent.futures
import os
import threading
from dataclasses import dataclass

import numpy as np

from levstereo_core.config import ConfigError, param
from levstereo_core.events import Events
from levstereo_core.geometry import HintMap, hint_points
from levstereo_core.hallucination._pool import OUTPUT_POOL
from levstereo_core.jit import kernel
from levstereo_core.occlusion import visible_hints

__all__ = ["BTHConfig", "BTHError", "bth", "slot_times", "window"]

_SPLAT = {"none": 0, "spatial": 1, "temporal": 2}


class BTHError(ValueError):
    """BTH cannot run on this input (empty streams for a windowed mode, missing scan time, bad hints)."""


@dataclass(frozen=True)
class BTHConfig:
    """Back-in-Time Hallucination settings (defaults = the paper's evaluation: official ``h-mdes``)."""

    mode: str = param("repeated", "repeated = paper BTH (B slots back in time); single = one timestamp",
                      choices=("repeated", "single"))
    num_slots: int = param(12, "B: number of injection slots in repeated mode")
    copies: int = param(2, "K: fictitious copies per hint and patch pixel (minimum of the range if copies_max)")
    copies_max: int = param(0, "0 = always K copies; else K per hint uniform in [copies, copies_max] (official 'a:b')")
    patch_size: int = param(3, "odd patch side around each hint (1, 3, 5 ...)")
    uniform_patch: bool = param(False, "one polarity for the whole patch instead of one per patch pixel")
    uniform_polarities: bool = param(True, "reuse a hint's polarity pattern for all its copies")
    mask_occlusions: bool = param(True, "drop hints rejected by the occlusion heuristic")
    splatting: str = param("none", "sub-pixel disparity: none = round; spatial = split copies over floor/ceil "
                           "columns; temporal = choose floor/ceil per slot time", choices=("none", "spatial", "temporal"))
    single_time: str = param("scan", "single mode timestamp: scan = t_z; window_end = the requested time t+",
                             choices=("scan", "window_end"))
    stale_scan: str = param("prepend", "single mode with t_z < t-: prepend the block at t_z (official) or clamp "
                            "it to t-", choices=("prepend", "clamp"))
    repeated_stale: str = param("ignore", "repeated mode and scan age: ignore (official, slots over [t-, t+]) or "
                                "until_scan (slots over [t-, min(t+, t_z)])", choices=("ignore", "until_scan"))
    official_timing: bool = param(False, "official code timing: slots 1..B-1 and single mode shifted by "
                                  "-official_shift_ns, last slot at t+ (paper formula otherwise)")
    official_shift_ns: int = param(1000, "the official -1 us shift, in ns")
    count_mode: str = param("add", "add = fictitious events on top of the N real ones (official); keep_total = "
                            "drop as many of the oldest real events per stream", choices=("add", "keep_total"))
    parallel_merge: bool = param(False, "merge the right stream on a second thread for large streams (same "
                                 "result; measured: marginal gain with a free core, a loss on a busy machine)")

    def __post_init__(self) -> None:
        if self.num_slots < 1:
            raise ConfigError(f"BTHConfig.num_slots must be >= 1, got {self.num_slots}")
        if self.num_slots > 62:
            raise ConfigError(f"BTHConfig.num_slots must be <= 62 (2^b in int64), got {self.num_slots}")
        if self.copies < 0:
            raise ConfigError(f"BTHConfig.copies must be >= 0, got {self.copies}")
        if self.copies_max and self.copies_max < self.copies:
            raise ConfigError(f"BTHConfig.copies_max {self.copies_max} < copies {self.copies}")
        if self.patch_size < 1 or self.patch_size % 2 == 0:
            raise ConfigError(f"BTHConfig.patch_size must be odd and >= 1, got {self.patch_size}")
        for name, choices in (("mode", ("repeated", "single")), ("splatting", tuple(_SPLAT)),
                              ("single_time", ("scan", "window_end")), ("stale_scan", ("prepend", "clamp")),
                              ("repeated_stale", ("ignore", "until_scan")), ("count_mode", ("add", "keep_total"))):
            if getattr(self, name) not in choices:
                raise ConfigError(f"BTHConfig.{name}: {getattr(self, name)!r} is not one of {choices}")
        if self.official_shift_ns < 0:
            raise ConfigError(f"BTHConfig.official_shift_ns must be >= 0, got {self.official_shift_ns}")


# ---------------------------------------------------------------------------------------------- timing
def _round_half_even_ratio(num: int, den: int) -> int:
    q, r = divmod(num, den)
    if 2 * r > den or (2 * r == den and q % 2 == 1):
        q += 1
    return q


def slot_times(t_minus: int, t_plus: int, num_slots: int = 12, *, official: bool = False,
               shift_ns: int = 1000) -> np.ndarray:
    """Repeated-injection slot times (int64 ns), non-decreasing.

    Paper: ``t_b = t− + round((2^b − 1)/2^b · (t+ − t−))`` for b = 1 … B (round half to even, exact integers).
    ``official``: the same for b = 1 … B−1 minus ``shift_ns``, and ``t_B = t+``.
    """
    t_minus, t_plus = int(t_minus), int(t_plus)
    length = t_plus - t_minus
    if length < 0:
        raise BTHError(f"empty window: t+ {t_plus} < t- {t_minus}")
    out = np.empty(num_slots, dtype=np.int64)
    for b in range(1, num_slots + 1):
        t = t_minus + _round_half_even_ratio(length * ((1 << b) - 1), 1 << b)
        if official:
            t = t_plus if b == num_slots else t - int(shift_ns)
        out[b - 1] = t
    return out


def window(left: Events, right: Events) -> tuple[int, int]:
    """The conservative common range ``(t−, t+)`` of two non-empty sorted streams."""
    if len(left) == 0 or len(right) == 0:
        raise BTHError(
            f"BTH needs events in both streams to define its window (left has {len(left)}, right {len(right)})"
        )
    t_minus = max(int(left.t[0]), int(right.t[0]))
    t_plus = min(int(left.t[-1]), int(right.t[-1]))
    if t_plus < t_minus:
        raise BTHError(f"the two streams do not overlap in time (t- = {t_minus} ns > t+ = {t_plus} ns)")
    return t_minus, t_plus


def _single_time(config: BTHConfig, t_z: int | None, left: Events, right: Events) -> tuple[int, int, int]:
    """(τ, t−, t+) for single mode."""
    shift = config.official_shift_ns if config.official_timing else 0
    if config.single_time == "window_end":
        t_minus, t_plus = window(left, right)
        return t_plus - shift, t_minus, t_plus
    if t_z is None:
        raise BTHError("single mode with single_time='scan' needs the scan time t_z")
    tau = int(t_z) - shift
    if len(left) and len(right):
        t_minus, t_plus = window(left, right)
    else:  # one stream empty: no window to clamp to, the block is simply the stream content at t_z
        t_minus = t_plus = tau
    tau = min(tau, t_plus)
    if tau < t_minus and config.stale_scan == "clamp":
        tau = t_minus
    return tau, t_minus, t_plus


def _repeated_times(config: BTHConfig, t_z: int | None, left: Events, right: Events):
    t_minus, t_plus = window(left, right)
    hi = t_plus
    if config.repeated_stale == "until_scan":
        if t_z is None:
            raise BTHError("repeated_stale='until_scan' needs the scan time t_z")
        hi = min(t_plus, max(int(t_z), t_minus))
    times = slot_times(t_minus, hi, config.num_slots, official=config.official_timing,
                       shift_ns=config.official_shift_ns)
    return times, t_minus, t_plus


# ---------------------------------------------------------------------------------------------- kernels
@kernel
def _right_column(x, d, f, splat, k, copies, r):
    """Right-view centre column for copy ``k`` of a hint (see the splatting modes)."""
    d_round = np.int64(np.rint(d))
    if splat == 0:
        return x - d_round
    d0 = np.int64(np.floor(d))
    d1 = np.int64(np.ceil(d))
    if splat == 1:  # spatial: the first K0 copies at floor, the K1 = round(f·K) others at ceil
        k1 = np.int64(np.rint(f * copies))
        return x - d0 if k < copies - k1 else x - d1
    # temporal: all copies of this slot at one neighbour, chosen by the slot's normalised time r
    if 1.0 - f >= f:
        return x - d1 if r < f else x - d0
    return x - d0 if r < 1.0 - f else x - d1


@kernel
def _count_events(xs, ys, ds, slots, copies, slot_r, splat, half, height, width, count_l, count_r):
    """Per-slot event counts of both views, in O(1) per copy (interval intersections, no per-event loop)."""
    for i in range(xs.shape[0]):
        x = np.int64(xs[i])
        y = np.int64(ys[i])
        d = np.float64(ds[i])
        f = d - np.floor(d)
        s = slots[i]
        K = np.int64(copies[i])
        rows = min(y + half, height - 1) - max(y - half, 0) + 1
        lx_lo = max(x - half, 0)
        lx_hi = min(x + half, width - 1)
        n_l = 0
        n_r = 0
        for k in range(K):
            xc = _right_column(x, d, f, splat, k, K, slot_r[s])
            n_l += rows * (lx_hi - lx_lo + 1)
            # left columns whose right column lx − (x − xc) is inside [0, W − 1]
            lo = max(lx_lo, x - xc)
            hi = min(lx_hi, x - xc + width - 1)
            if hi >= lo:
                n_r += rows * (hi - lo + 1)
        count_l[s] += n_l
        count_r[s] += n_r


@kernel
def _write_events(xs, ys, ds, slots, copies, slot_r, slot_t, splat, half, height, width, pol,
                  cur_l, cur_r, lx_out, ly_out, lt_out, lp_out, rx_out, ry_out, rt_out, rp_out):
    """Write every fictitious event at its slot's cursor (cursors start at the slot offsets)."""
    pa = pol.shape[1]  # 1 = pattern shared by the copies, else one per copy
    pb = pol.shape[2]  # 1 = one polarity per patch, else one per patch pixel
    side = 2 * half + 1
    for i in range(xs.shape[0]):
        x = np.int64(xs[i])
        y = np.int64(ys[i])
        d = np.float64(ds[i])
        f = d - np.floor(d)
        s = slots[i]
        t = slot_t[s]
        K = np.int64(copies[i])
        cl = cur_l[s]  # cursors in registers for the whole hint (no store/load chain per event)
        cr = cur_r[s]
        y_lo = max(y - half, 0)
        y_hi = min(y + half, height - 1)
        x_lo = max(x - half, 0)
        x_hi = min(x + half, width - 1)
        for k in range(K):
            xc = _right_column(x, d, f, splat, k, K, slot_r[s])
            ka = k if pa > 1 else 0
            for ly in range(y_lo, y_hi + 1):
                row = (ly - y + half) * side - x + half
                for lx in range(x_lo, x_hi + 1):
                    p = pol[i, ka, row + lx if pb > 1 else 0]
                    lx_out[cl] = lx
                    ly_out[cl] = ly
                    lt_out[cl] = t
                    lp_out[cl] = p
                    cl += 1
                    rx = xc + lx - x
                    if rx >= 0 and rx <= width - 1:
                        rx_out[cr] = rx
                        ry_out[cr] = ly
                        rt_out[cr] = t
                        rp_out[cr] = p
                        cr += 1
        cur_l[s] = cl
        cur_r[s] = cr


@kernel
def _copy_counting(real_t, lo, hi, start, out_t, dst):
    """out_t[dst:dst + hi − lo] = real_t[lo:hi]; returns how many real_t[i] < real_t[i − 1] for start < i < hi.

    Written with zero-based views and the previous value carried in a register: this form vectorises and runs at
    memcpy speed (an offset-indexed loop measured ~1.7× slower).
    """
    if hi <= lo:
        return 0
    src = real_t[lo:hi]
    out = out_t[dst:dst + hi - lo]
    prev = real_t[lo - 1] if lo > start else real_t[lo]
    decreases = 0
    for i in range(hi - lo):
        v = src[i]
        out[i] = v
        decreases += v < prev
        prev = v
    return decreases


@kernel
def _merge_times(real_t, start, fake_t, slot_t, slot_off, out_t, cuts):
    """The timestamp part of the merge of ``real_t[start:]`` with the slot blocks, fused with its sortedness check.

    ``cuts[s]`` receives the first index of ``real_t`` with ``t > τ_s`` (binary search; meaningful only for
    sorted input). Returns the number of time decreases in ``real_t[start:]`` (0 = sorted).
    """
    n_real = real_t.shape[0]
    decreases = 0
    src = start
    dst = 0
    for s in range(slot_t.shape[0]):
        lo = src
        hi = n_real
        tau = slot_t[s]
        while lo < hi:
            mid = (lo + hi) >> 1
            if real_t[mid] <= tau:
                lo = mid + 1
            else:
                hi = mid
        cuts[s] = lo
        decreases += _copy_counting(real_t, src, lo, start, out_t, dst)
        dst += lo - src
        src = lo
        a = slot_off[s]
        b = slot_off[s + 1]
        out_t[dst:dst + b - a] = fake_t[a:b]
        dst += b - a
    decreases += _copy_counting(real_t, src, n_real, start, out_t, dst)
    return decreases


# ---------------------------------------------------------------------------------------------- API
def _unpack_hints(hints, t_z):
    if isinstance(hints, HintMap):
        return hints.disparity, (hints.t_z if t_z is None else int(t_z))
    disparity = np.asarray(hints)
    if disparity.ndim != 2:
        raise BTHError(f"hints must be an (H, W) disparity map or a HintMap, got shape {disparity.shape}")
    return disparity, (None if t_z is None else int(t_z))




_PARALLEL_MIN_EVENTS = 200_000
_MERGE_THREAD: concurrent.futures.ThreadPoolExecutor | None = None
_MERGE_THREAD_LOCK = threading.Lock()


def _merge_thread() -> concurrent.futures.ThreadPoolExecutor | None:
    """The helper thread of ``parallel_merge`` (created on first use; None on a single-core machine)."""
    global _MERGE_THREAD
    if (os.cpu_count() or 1) < 2:
        return None
    with _MERGE_THREAD_LOCK:
        if _MERGE_THREAD is None:
            _MERGE_THREAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="bth-merge")
    return _MERGE_THREAD


def _merge_stream(real: Events, fake, slot_t, slot_off, drop: int, side: str) -> Events:
    """Merge the slot-sorted fictitious events into ``real[drop:]``: each slot's block goes after every real event
    with ``t <= τ`` (the official code inserts one position too early, spec §8.4).

    One O(N + M) pass of 2B + 1 contiguous block copies per field: the timestamps in a numba kernel that also
    checks the sortedness on the way (no extra pass over the stream), x/y/p as numpy slice copies (memcpy).
    """
    fx, fy, ft, fp = fake
    start = min(int(drop), len(real))
    n_out = len(real) - start + ft.shape[0]
    out_t = OUTPUT_POOL.array(n_out, np.int64)
    cuts = np.empty(slot_t.shape[0], dtype=np.int64)
    if _merge_times(real.t, start, ft, slot_t, slot_off, out_t, cuts):
        first = start + 1 + int(np.flatnonzero(real.t[start + 1:] < real.t[start:-1])[0])
        raise BTHError(f"the {side} event stream is not time-sorted (time decreases at index {first}: "
                       f"{int(real.t[first - 1])} ns -> {int(real.t[first])} ns); BTH needs sorted input")
    outs = (OUTPUT_POOL.array(n_out, np.uint16), OUTPUT_POOL.array(n_out, np.uint16), OUTPUT_POOL.array(n_out, np.int8))
    reals = (real.x, real.y, real.p)
    fakes = (fx, fy, fp)
    src = start
    dst = 0
    for s in range(slot_t.shape[0]):
        a, b = int(slot_off[s]), int(slot_off[s + 1])
        cut = int(cuts[s])
        m = cut - src
        for out, arr in zip(outs, reals):
            out[dst:dst + m] = arr[src:cut]
        dst += m
        src = cut
        for out, arr in zip(outs, fakes):
            out[dst:dst + b - a] = arr[a:b]
        dst += b - a
    for out, arr in zip(outs, reals):
        out[dst:] = arr[src:]
    return Events(x=outs[0], y=outs[1], t=out_t, p=outs[2])


def bth(left: Events, right: Events, hints, *, t_z: int | None = None, config: BTHConfig | None = None,
        rng: np.random.Generator | None = None) -> tuple[Events, Events]:
    """Back-in-Time Hallucination on a stereo pair of time-sorted event batches.

    Args:
        left, right: time-sorted :class:`Events` of the rectified left and right cameras.
        hints: (H, W) float32 left-view disparity (0 = no hint; NaN/inf ignored) or a :class:`HintMap`.
        t_z: LiDAR scan time in ns (taken from the HintMap when omitted); needed by single mode "scan".
        config: :class:`BTHConfig` (default: the paper's repeated BTH, B=12, K=2, 3×3).
        rng: the generator for slots and polarities (default ``numpy.random.default_rng(0)``: deterministic).

    Returns:
        ``(left, right)``: new, strictly time-sorted batches = real events (all of them with ``count_mode="add"``)
        merged with the fictitious ones (each block after the real events with the same or earlier time).
    """
    config = config or BTHConfig()
    rng = np.random.default_rng(0) if rng is None else rng
    disparity, t_z = _unpack_hints(hints, t_z)
    height, width = disparity.shape
    if width > 65535 or height > 65535:
        raise BTHError(f"hint map {width}x{height} exceeds the uint16 event coordinate range")

    xs, ys, ds = hint_points(disparity)
    if config.mask_occlusions and xs.shape[0]:
        keep = visible_hints(xs, ys, ds, height, width)
        if not keep.all():
            xs, ys, ds = xs[keep], ys[keep], ds[keep]
    n_pts = xs.shape[0]
    if n_pts == 0:  # nothing to hallucinate: the inputs are returned as they are (batches are immutable)
        return left, right

    if config.mode == "repeated":
        times, t_minus, t_plus = _repeated_times(config, t_z, left, right)
        slots = rng.integers(0, config.num_slots, size=n_pts, dtype=np.int64)
    else:
        tau, t_minus, t_plus = _single_time(config, t_z, left, right)
        times = np.array([tau], dtype=np.int64)
        slots = np.zeros(n_pts, dtype=np.int64)
    # counting sort by slot requires slot times in increasing order: relabel slots by time rank if needed
    if times.shape[0] > 1 and np.any(times[1:] < times[:-1]):
        order = np.argsort(times, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.shape[0])
        times = times[order]
        slots = rank[slots]
    length = t_plus - t_minus
    slot_r = ((times - t_minus) / length) if length > 0 else np.ones(times.shape[0])
    slot_r = np.ascontiguousarray(slot_r, dtype=np.float64)

    if config.copies_max:
        copies = rng.integers(config.copies, config.copies_max + 1, size=n_pts, dtype=np.int32)
        max_copies = config.copies_max
    else:
        copies = np.full(n_pts, config.copies, dtype=np.int32)
        max_copies = config.copies
    area = config.patch_size * config.patch_size
    pol_shape = (n_pts, 1 if config.uniform_polarities else max(max_copies, 1), 1 if config.uniform_patch else area)
    pol = rng.integers(0, 2, size=pol_shape, dtype=np.int8)

    splat = _SPLAT[config.splatting]
    half = (config.patch_size - 1) // 2
    n_slots = times.shape[0]
    count_l = np.zeros(n_slots, dtype=np.int64)
    count_r = np.zeros(n_slots, dtype=np.int64)
    _count_events(xs, ys, ds, slots, copies, slot_r, splat, half, height, width, count_l, count_r)
    off_l = np.zeros(n_slots + 1, dtype=np.int64)
    off_r = np.zeros(n_slots + 1, dtype=np.int64)
    np.cumsum(count_l, out=off_l[1:])
    np.cumsum(count_r, out=off_r[1:])
    m_l, m_r = int(off_l[-1]), int(off_r[-1])
    fake_l = (np.empty(m_l, np.uint16), np.empty(m_l, np.uint16), np.empty(m_l, np.int64), np.empty(m_l, np.int8))
    fake_r = (np.empty(m_r, np.uint16), np.empty(m_r, np.uint16), np.empty(m_r, np.int64), np.empty(m_r, np.int8))
    if m_l:
        _write_events(xs, ys, ds, slots, copies, slot_r, times, splat, half, height, width, pol,
                      off_l[:-1].copy(), off_r[:-1].copy(), *fake_l, *fake_r)

    keep_total = config.count_mode == "keep_total"
    drop_l, drop_r = (m_l, m_r) if keep_total else (0, 0)
    helper = _merge_thread() if config.parallel_merge and len(left) + len(right) >= _PARALLEL_MIN_EVENTS else None
    if helper is not None:
        # the merges are memory-bound and independent: the right one runs on a second core (nogil kernel)
        future = helper.submit(_merge_stream, right, fake_r, times, off_r, drop_r, "right")
        out_left = _merge_stream(left, fake_l, times, off_l, drop_l, "left")
        out_right = future.result()
    else:
        out_left = _merge_stream(left, fake_l, times, off_l, drop_l, "left")
        out_right = _merge_stream(right, fake_r, times, off_r, drop_r, "right")
    return out_left, out_right
