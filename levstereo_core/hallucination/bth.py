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

Speed by design: hints are extracted once and occlusion is tested on the hint list; the counts of fictitious
events per slot and view come first (O(1) per copy), and with them and one binary search per slot (the cuts)
every slot block's final position in the merged stream. Each stream then gets ONE O(N + M) pass without any
intermediate array: the fictitious events are written straight into the output (their slot times as one fill
per block) and every real event is copied once, shifted by the blocks before it, the sortedness check fused
into the timestamp copy (:class:`_Merge`). The pass is cut into independent work units (the two views'
fictitious events, 64 K real events each) that the calling thread shares with a helper thread when
``parallel_merge`` is set and a core is free (``worksharing``: on a busy machine the caller simply does all units,
it never waits for a thread that did not start); then the real events up to the first slot time — about half
of them — are copied while the hints are still being tested. The output buffers are recycled (``_pool``), so
the merge does not pay a page fault per 4 KiB of output. Results are bit-identical whichever thread copies what.

There is no fused "stack from the merged stream" path: it would have to be written once per representation
(in ``representations``, not here), and all it could save is the merge itself, which already runs at the
memcpy floor of the two streams (see ``bench.hallucination``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from levstereo_core import worksharing
from levstereo_core.config import ConfigError, param
from levstereo_core.events import Events
from levstereo_core.geometry import HintMap, hint_points
from levstereo_core.hallucination._pool import OUTPUT_POOL
from levstereo_core.jit import kernel
from levstereo_core.occlusion import visible_hints
from levstereo_core.worksharing import claim, fetch_add, finished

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
    # Measured (bench.hallucination): 1.4–1.6 ms instead of 2.0 ms per stereo pair on the idle 2-core machine,
    # and on a busy machine no worse than one thread (the caller never waits for a helper that did not start).
    parallel_merge: bool = param(True, "share the merge with a helper thread when a core is free (same result; "
                                 "1.4–1.6 ms instead of 2.0 ms on the idle 2-core machine, no loss on a busy one)")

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
def _write_view(xs, ys, ds, slots, copies, slot_r, slot_t, splat, half, height, width, pol, right_view,
                block_start, block_count, ox, oy, ot, op):
    """Write one view's fictitious events straight into the merged output, slot ``s`` from ``block_start[s]`` on
    (the slot blocks' final positions, ``block_count[s]`` events each). Hints, copies and patch pixels in the
    official order; the right view skips the patch pixels whose column is outside the image."""
    for s in range(slot_t.shape[0]):  # a block shares its slot's time: one fill instead of a store per event
        ot[block_start[s]:block_start[s] + block_count[s]] = slot_t[s]
    cursor = block_start.copy()
    per_copy = np.int64(pol.shape[1] > 1)  # 0 = pattern shared by the copies, else one per copy
    per_pixel = np.int64(pol.shape[2] > 1)  # 0 = one polarity per patch, else one per patch pixel
    side = 2 * half + 1
    for i in range(xs.shape[0]):
        x = np.int64(xs[i])
        y = np.int64(ys[i])
        d = np.float64(ds[i])
        f = d - np.floor(d)
        s = slots[i]
        K = np.int64(copies[i])
        c = cursor[s]  # in a register for the whole hint
        y_lo = max(y - half, 0)
        y_hi = min(y + half, height - 1)
        x_lo = max(x - half, 0)
        x_hi = min(x + half, width - 1)
        for k in range(K):
            shift = x - _right_column(x, d, f, splat, k, K, slot_r[s]) if right_view else 0
            # patch columns whose column in this view, lx − shift, is inside the image
            a = max(x_lo, shift)
            b = min(x_hi, width - 1 + shift)
            pk = pol[i, k * per_copy]
            for ly in range(y_lo, y_hi + 1):
                row = (ly - y + half) * side - x + half
                for lx in range(a, b + 1):
                    ox[c] = lx - shift
                    oy[c] = ly
                    op[c] = pk[(row + lx) * per_pixel]
                    c += 1
        cursor[s] = c


@kernel
def _slot_cuts(real_t, start, slot_t, cuts):
    """cuts[s] = first index >= ``start`` of ``real_t`` with ``t > τ_s`` (binary searches; non-decreasing even
    for unsorted input, so the merge stays in bounds before the sortedness error is raised)."""
    lo_bound = start
    for s in range(slot_t.shape[0]):
        lo = lo_bound
        hi = real_t.shape[0]
        tau = slot_t[s]
        while lo < hi:
            mid = (lo + hi) >> 1
            if real_t[mid] <= tau:
                lo = mid + 1
            else:
                hi = mid
        cuts[s] = lo
        lo_bound = lo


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
def _copy_block(src, lo, hi, out, dst):
    """out[dst:dst + hi − lo] = src[lo:hi] (zero-based views: vectorised)."""
    a = src[lo:hi]
    b = out[dst:dst + hi - lo]
    for i in range(hi - lo):
        b[i] = a[i]


@kernel
def _copy_real(rx, ry, rt, rp, start, cuts, off, lo, hi, ox, oy, ot, op):
    """Copy the real events ``lo <= i < hi`` (``i >= start``) to their merged positions: real segment ``k``
    (between the cuts of slots k − 1 and k) is shifted by the ``off[k]`` fictitious events of the slots before it
    (``off`` has one entry per slot and a last one). Returns the number of time decreases among them (0 = sorted)."""
    n_slots = off.shape[0] - 1
    decreases = 0
    seg_lo = start
    for k in range(n_slots + 1):
        seg_hi = cuts[k] if k < n_slots else rt.shape[0]
        a = max(seg_lo, lo)
        b = min(seg_hi, hi)
        if a < b:
            dst = a - start + off[k]
            decreases += _copy_counting(rt, a, b, start, ot, dst)
            _copy_block(rx, a, b, ox, dst)
            _copy_block(ry, a, b, oy, dst)
            _copy_block(rp, a, b, op, dst)
        seg_lo = seg_hi
    return decreases


@kernel
def _layout(xs, ys, ds, slots, copies, slot_t, t_minus, length, splat, half, height, width, keep_total, left_t,
            right_t, slot_r, plan):
    """Everything the merge needs to know, in one call: the slots' normalised times ``slot_r`` and the ``plan``
    rows (int64, B + 1 columns): 0/1 fictitious events per slot (left/right), 2/3 the exclusive prefix sums (the
    shift of each real segment; last = total), 4/5 the cuts, 6/7 where each slot's block starts in the output.
    With ``keep_total`` as many of the oldest real events as there are fictitious ones are dropped. Returns the
    first real event kept in each stream."""
    n_slots = slot_t.shape[0]
    for s in range(n_slots):
        slot_r[s] = np.float64(slot_t[s] - t_minus) / np.float64(length) if length > 0 else 1.0
    plan[:] = 0
    _count_events(xs, ys, ds, slots, copies, slot_r, splat, half, height, width, plan[0], plan[1])
    for v in range(2):
        for s in range(n_slots):
            plan[2 + v, s + 1] = plan[2 + v, s] + plan[v, s]
    start_l = min(plan[2, n_slots], left_t.shape[0]) if keep_total else 0
    start_r = min(plan[3, n_slots], right_t.shape[0]) if keep_total else 0
    _slot_cuts(left_t, start_l, slot_t, plan[4])
    _slot_cuts(right_t, start_r, slot_t, plan[5])
    for s in range(n_slots):
        plan[6, s] = plan[4, s] - start_l + plan[2, s]
        plan[7, s] = plan[5, s] - start_r + plan[3, s]
    return start_l, start_r


@kernel
def _merge_pass(control, n_units, chunk, fake, xs, ys, ds, slots, copies, slot_r, slot_t, splat, half, height,
                width, pol, l_x, l_y, l_t, l_p, l_start, l_lo, l_hi, l_cuts, l_off, l_blocks, l_counts, lo_x, lo_y,
                lo_t, lo_p, r_x, r_y, r_t, r_p, r_start, r_lo, r_hi, r_cuts, r_off, r_blocks, r_counts, ro_x, ro_y,
                ro_t, ro_p, decreases):
    """(Part of) the merge of both streams as a shared pass (``worksharing``). With ``fake``, units 0 / 1 write the left
    / right fictitious events; the other units copy ``chunk`` real events each of ``[l_lo, l_hi)`` (left, first)
    and ``[r_lo, r_hi)`` (right). Every unit writes its own output range and depends on nothing another unit
    writes, so the result does not depend on which thread ran it. ``decreases[v]`` counts time decreases.
    Returns the number of units this thread did."""
    n_fake = 2 if fake else 0
    n_left = (l_hi - l_lo + chunk - 1) // chunk
    done = 0
    while True:
        u = claim(control, n_units)
        if u < 0:
            break
        if u < n_fake:
            if u == 0:
                _write_view(xs, ys, ds, slots, copies, slot_r, slot_t, splat, half, height, width, pol, False,
                            l_blocks, l_counts, lo_x, lo_y, lo_t, lo_p)
            else:
                _write_view(xs, ys, ds, slots, copies, slot_r, slot_t, splat, half, height, width, pol, True,
                            r_blocks, r_counts, ro_x, ro_y, ro_t, ro_p)
        elif u - n_fake < n_left:
            lo = l_lo + (u - n_fake) * chunk
            n = _copy_real(l_x, l_y, l_t, l_p, l_start, l_cuts, l_off, lo, min(lo + chunk, l_hi),
                           lo_x, lo_y, lo_t, lo_p)
            if n:
                fetch_add(decreases, 0, n)
        else:
            lo = r_lo + (u - n_fake - n_left) * chunk
            n = _copy_real(r_x, r_y, r_t, r_p, r_start, r_cuts, r_off, lo, min(lo + chunk, r_hi),
                           ro_x, ro_y, ro_t, ro_p)
            if n:
                fetch_add(decreases, 1, n)
        finished(control)
        done += 1
    return done


# ---------------------------------------------------------------------------------------------- API
def _unpack_hints(hints, t_z):
    if isinstance(hints, HintMap):
        return hints.disparity, (hints.t_z if t_z is None else int(t_z))
    disparity = np.asarray(hints)
    if disparity.ndim != 2:
        raise BTHError(f"hints must be an (H, W) disparity map or a HintMap, got shape {disparity.shape}")
    return disparity, (None if t_z is None else int(t_z))


_PARALLEL_MIN_EVENTS = 200_000  # below this the merge is too short for a second thread to pay off
_CHUNK = 65_536  # real events per work unit of the merge (~50 µs): fine enough to balance two threads
_FIELDS = (np.uint16, np.uint16, np.int64, np.int8)
_NO_HINTS = (np.empty(0, np.int32), np.empty(0, np.int32), np.empty(0, np.float32), np.empty(0, np.int64),
             np.empty(0, np.int32), np.empty(0, np.float64), np.empty(0, np.int64), 0, 0, 1, 1,
             np.empty((0, 1, 1), np.int8))  # typed like the real hint arguments (one compiled signature)


def _output(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Uninitialised x, y, t, p arrays for ``n`` merged events (one recycled buffer)."""
    return OUTPUT_POOL.fields(n, _FIELDS)


def _unsorted_error(real: Events, start: int, side: str) -> BTHError:
    t = real.t[start:]
    first = start + 1 + int(np.flatnonzero(t[1:] < t[:-1])[0])
    return BTHError(f"the {side} event stream is not time-sorted (time decreases at index {first}: "
                    f"{int(real.t[first - 1])} ns -> {int(real.t[first])} ns); BTH needs sorted input")


class _Merge:
    """The merge of the fictitious events into both streams, by design one O(N + M) pass per stream with no
    intermediate arrays: block ``s`` goes after the real events with ``t <= τ_s`` (the cuts), so once the per-slot
    counts are known every block's final position is too; the fictitious events are written straight into the
    outputs and every real event is copied once, shifted by the blocks before it (:func:`_layout`,
    :func:`_merge_pass`).

    On two threads (``share``), real segment 0 — the real events up to the first slot time, about half of them in
    repeated mode — is copied first (pass A): it lands at the start of the outputs whatever the hints are, so with
    ``count_mode="add"`` the helper thread starts on it as soon as the slot times are known, into outputs sized
    for the most fictitious events the hints can give, while the calling thread tests the occlusions and draws
    the random numbers. :meth:`finish` then runs the fictitious blocks and the remaining real events (pass B).
    """

    def __init__(self, left: Events, right: Events, times: np.ndarray, keep_total: bool, max_fake: int,
                 share: bool):
        self.left, self.right, self.times = left, right, times
        self.keep_total, self.share = keep_total, share
        self.decreases = np.zeros(2, dtype=np.int64)
        # the early pass needs outputs allocated before the counts: only while that bound stays modest
        self.early = share and not keep_total and max_fake <= min(len(left), len(right))
        if not self.early:
            return
        self.outs = (_output(len(left) + max_fake), _output(len(right) + max_fake))
        head_l = int(np.searchsorted(left.t, times[0], side="right"))  # = the first cut (sorted input)
        head_r = int(np.searchsorted(right.t, times[0], side="right"))
        self.heads = (head_l, head_r)
        self.units_a = -(-head_l // _CHUNK) + -(-head_r // _CHUNK)
        self.control_a = worksharing.new_control()
        zeros = np.zeros(times.shape[0] + 1, dtype=np.int64)  # segment 0 is shifted by no block
        self.args_a = (self.control_a, self.units_a, _CHUNK, False, *_NO_HINTS,
                       left.x, left.y, left.t, left.p, 0, 0, head_l, zeros, zeros, zeros, zeros, *self.outs[0],
                       right.x, right.y, right.t, right.p, 0, 0, head_r, zeros, zeros, zeros, zeros, *self.outs[1],
                       self.decreases)
        self.job_a = worksharing.post(_merge_pass, self.args_a)

    def abandon(self) -> None:
        """No fictitious event after all: stop pass A (the helper may finish the unit it is on)."""
        if self.early:
            self.control_a[0] = self.units_a  # whoever claims next finds nothing left

    def finish(self, xs, ys, ds, slots, copies, pol, t_minus: int, length: int, splat: int, half: int,
               height: int, width: int) -> tuple[Events, Events]:
        left, right, times = self.left, self.right, self.times
        n_slots = times.shape[0]
        slot_r = np.empty(n_slots, dtype=np.float64)
        plan = np.empty((8, n_slots + 1), dtype=np.int64)
        start_l, start_r = _layout(xs, ys, ds, slots, copies, times, t_minus, length, splat, half, height, width,
                                   self.keep_total, left.t, right.t, slot_r, plan)
        count_l, count_r, off_l, off_r, cuts_l, cuts_r, blocks_l, blocks_r = plan
        n_l = len(left) - start_l + int(off_l[n_slots])
        n_r = len(right) - start_r + int(off_r[n_slots])
        if self.early:
            out_l, out_r = self.outs
            lo_l, lo_r = self.heads  # segment 0 is pass A's
        else:
            out_l, out_r = _output(n_l), _output(n_r)
            lo_l, lo_r = start_l, start_r
        n_units = 2 + -(-(len(left) - lo_l) // _CHUNK) + -(-(len(right) - lo_r) // _CHUNK)
        control = worksharing.new_control()
        args = (control, n_units, _CHUNK, True, xs, ys, ds, slots, copies, slot_r, times, splat, half, height,
                width, pol, left.x, left.y, left.t, left.p, start_l, lo_l, len(left), cuts_l, off_l, blocks_l,
                count_l, *out_l, right.x, right.y, right.t, right.p, start_r, lo_r, len(right), cuts_r, off_r,
                blocks_r, count_r, *out_r, self.decreases)
        if self.share:
            job = worksharing.post(_merge_pass, args)  # the helper moves on to it after pass A
            if self.early:
                worksharing.join(self.job_a, _merge_pass, self.args_a, self.control_a, self.units_a)
            worksharing.join(job, _merge_pass, args, control, n_units)
        else:
            _merge_pass(*args)
        if self.decreases[0]:
            raise _unsorted_error(left, start_l, "left")
        if self.decreases[1]:
            raise _unsorted_error(right, start_r, "right")
        if self.early:
            out_l = [a[:n_l] for a in out_l]
            out_r = [a[:n_r] for a in out_r]
        return (Events(x=out_l[0], y=out_l[1], t=out_l[2], p=out_l[3]),
                Events(x=out_r[0], y=out_r[1], t=out_r[2], p=out_r[3]))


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
    if xs.shape[0] == 0:  # nothing to hallucinate: the inputs are returned as they are (batches are immutable)
        return left, right
    # the slot times need only the streams, and with them the merge can start (see _Merge)
    try:
        if config.mode == "repeated":
            times, t_minus, t_plus = _repeated_times(config, t_z, left, right)
        else:
            tau, t_minus, t_plus = _single_time(config, t_z, left, right)
            times = np.array([tau], dtype=np.int64)
        timing_error = None
    except BTHError as exc:  # raised below unless every hint turns out occluded (then the inputs come back)
        timing_error = exc
    rank = None
    merge = None
    if timing_error is None:
        # counting sort by slot requires slot times in increasing order: relabel slots by time rank if needed
        if times.shape[0] > 1 and np.any(times[1:] < times[:-1]):
            order = np.argsort(times, kind="stable")
            rank = np.empty_like(order)
            rank[order] = np.arange(order.shape[0])
            times = times[order]
        max_fake = xs.shape[0] * (config.copies_max or config.copies) * config.patch_size ** 2
        share = config.parallel_merge and len(left) + len(right) >= _PARALLEL_MIN_EVENTS
        merge = _Merge(left, right, times, config.count_mode == "keep_total", max_fake, share)

    if config.mask_occlusions:
        keep = visible_hints(xs, ys, ds, height, width)
        if not keep.all():
            xs, ys, ds = xs[keep], ys[keep], ds[keep]
    n_pts = xs.shape[0]
    if n_pts == 0:
        if merge is not None:
            merge.abandon()
        return left, right
    if timing_error is not None:
        raise timing_error

    if config.mode == "repeated":
        slots = rng.integers(0, config.num_slots, size=n_pts, dtype=np.int64)
        if rank is not None:
            slots = rank[slots]
    else:
        slots = np.zeros(n_pts, dtype=np.int64)
    if config.copies_max:
        copies = rng.integers(config.copies, config.copies_max + 1, size=n_pts, dtype=np.int32)
    else:
        copies = np.full(n_pts, config.copies, dtype=np.int32)
    max_copies = config.copies_max or config.copies
    area = config.patch_size * config.patch_size
    pol_shape = (n_pts, 1 if config.uniform_polarities else max(max_copies, 1), 1 if config.uniform_patch else area)
    pol = rng.integers(0, 2, size=pol_shape, dtype=np.int8)
    return merge.finish(xs, ys, ds, slots, copies, pol, t_minus, t_plus - t_minus, _SPLAT[config.splatting],
                        (config.patch_size - 1) // 2, height, width)
