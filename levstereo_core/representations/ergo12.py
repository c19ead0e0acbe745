"""ERGO-12 (12 channels; Zubić et al., "From Chaos Comes Order", ICCV 2023; spec A7, ``ERGO12EventStacking``).

Each channel aggregates one event *function* per pixel over one count *window* of the window:

* windows (SBN, n events, ``m = n // 3``): w0 all; w1 ``[0, m)``, w2 ``[m, 2m)``, w3 ``[2m, 3m)`` (the last
  ``n − 3m`` events are in none of the thirds); w4, w5, w6 the most recent ≈ n/2, n/4, n/8 (the halving
  suffixes of MDES);
* functions: ``timestamp`` (normalised time ``t_s``), ``timestamp_pos`` / ``timestamp_neg`` (only ON / OFF
  events), ``polarity`` (±1), ``count``, ``count_pos``, ``count_neg`` (1 per selected event);
* aggregations with torch_scatter semantics, 0 at pixels without a selected event: ``sum``, ``mean``
  (sum / count), ``max``, ``variance`` (mean of squares minus squared mean).

The 12 (window, function, aggregation) triplets are :data:`CHANNEL_TRIPLETS` (the active list of the ERS
code, which eventvppstereo uses). With ``normalize`` (official) each channel is min–max scaled to [0, 1];
a channel with zero range is only shifted (``v − min``, i.e. zeros), as the guarded official code does.

Exactness (official: ``t_s = float32(t_us) / (T1 − T0)`` in float32 under numpy 1.21, then float64 for
everything else, torch_scatter sums in event order): ``t_s`` is computed in float32 from **microseconds**
(the kernel converts explicitly), the sums run in float64 in event order per pixel and polarity, squares are
``t_s · t_s``. Zero duration (official 0/0 = NaN): ``t_s = 0``.

Algorithm: per window one forward pass builds compact per-pixel statistics of the hit pixels (ON/OFF counts,
last ON/OFF index, ordered float64 sums of ``t_s`` and ``t_s²`` per polarity), from which every triplet
follows; for the suffix windows w4 and w5 only "last event" facts are needed, and the last event of a suffix
is the pixel's last event when its index is inside the suffix, so they reuse w0. Only hit pixels are
visited when writing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from levstereo_core.config import param
from levstereo_core.events import Events
from levstereo_core.jit import kernel
from levstereo_core.representations._common import check_window, halving_suffix_starts, relative_us

CHANNELS = 12

FUNCTIONS = ("timestamp", "timestamp_pos", "timestamp_neg", "polarity", "count", "count_pos", "count_neg")
AGGREGATIONS = ("sum", "mean", "max", "variance")

CHANNEL_TRIPLETS: tuple[tuple[int, str, str], ...] = (
    (0, "polarity", "variance"),
    (3, "timestamp_neg", "variance"),
    (2, "count_neg", "mean"),
    (6, "polarity", "sum"),
    (5, "count_pos", "mean"),
    (6, "count", "sum"),
    (2, "timestamp_pos", "mean"),
    (5, "count_neg", "mean"),
    (1, "timestamp_neg", "max"),
    (0, "timestamp_pos", "max"),
    (4, "timestamp", "max"),
    (1, "count", "mean"),
)
"""(window, function, aggregation) of channels 0..11."""

_LAST_EVENT_ONLY = {("timestamp", "max"), ("timestamp_pos", "max"), ("timestamp_neg", "max"),
                    ("count", "mean"), ("count_pos", "mean"), ("count_neg", "mean")}
"""Triplets decided by the pixel's last (ON / OFF) event in the window alone."""


@dataclass(frozen=True)
class ERGO12Config:
    normalize: bool = param(True, "min-max scale each channel to [0, 1] (official: True)")


def window_bounds(n: int) -> list[tuple[int, int]]:
    """``[start, end)`` of the seven SBN windows w0..w6 for ``n`` events."""
    third = n // 3
    starts = halving_suffix_starts(n, 4)
    return [(0, n), (0, third), (third, 2 * third), (2 * third, 3 * third)] + [(int(s), n) for s in starts[1:]]


@kernel
def _normalised_times(t):
    """float32 ``t_s`` per event: float32(t_us) / float32(T1_us − T0_us) (official float32 arithmetic)."""
    n = t.shape[0]
    t0 = t[0]
    duration = np.float32(relative_us(t[n - 1], t0))
    ts = np.zeros(n, np.float32)
    if duration == 0:
        return ts
    for i in range(n):
        ts[i] = np.float32(relative_us(t[i], t0)) / duration
    return ts


@kernel
def _snapshot(state, rows, into, b):
    """Copy the first ``rows`` rows of ``state`` (4, size) into ``into[b]`` (``into`` is (B, 4, size))."""
    for c in range(4):
        into[b, c, :rows] = state[c, :rows]


# state rows: last OFF index, last ON index (−1: none), OFF count, ON count
_LAST_OFF, _LAST_ON, _N_OFF, _N_ON = 0, 1, 2, 3


@kernel
def _ergo12_kernel(x, y, p, ts, height, width, normalize, out):
    """All twelve channels into ``out`` (12, H·W) float32, all zeros on entry, from one forward pass."""
    n = x.shape[0]
    npix = height * width
    third = n // 3
    half = n // 2
    st4 = half  # suffix windows w4, w5, w6 (halving rule)
    st5 = st4 + half // 2
    st6 = st5 + (half // 2) // 2
    # Pixels get compact rows in first-touch order, so "touched before event b" == "row < rows_at[b]".
    size = min(npix, n)
    slot = np.zeros(npix, np.int32)
    pixel = np.empty(size, np.int64)
    state = np.empty((4, size), np.int32)
    on_sum_w2 = np.zeros(size, np.float64)  # ch6: Σ t_s of ON events in w2, in event order
    off_sum_w3 = np.zeros(size, np.float64)  # ch1: Σ t_s and Σ t_s² of OFF events in w3
    off_sq_w3 = np.zeros(size, np.float64)
    # Snapshots of `state` taken just before events m, 2m, 3m and st6.
    bounds = np.array([third, 2 * third, 3 * third, st6], np.int64)
    snap = np.empty((4, 4, size), np.int32)  # only rows < rows_at[b] are ever read
    rows_at = np.zeros(4, np.int64)
    taken = np.zeros(4, np.bool_)
    rows = 0
    upcoming = bounds.min()
    for i in range(n):
        if i == upcoming:  # the boundaries are not sorted (st6 may lie before 3m)
            for b in range(4):
                if bounds[b] == i:
                    _snapshot(state, rows, snap, b)
                    rows_at[b] = rows
                    taken[b] = True
            upcoming = n
            for b in range(4):
                if not taken[b]:
                    upcoming = min(upcoming, bounds[b])
        k = np.int64(y[i]) * width + np.int64(x[i])
        r = slot[k] - 1
        if r < 0:
            r = rows
            rows += 1
            slot[k] = rows
            pixel[r] = k
            state[_LAST_OFF, r] = -1
            state[_LAST_ON, r] = -1
            state[_N_OFF, r] = 0
            state[_N_ON, r] = 0
        on = p[i] == 1
        q = np.int64(p[i])
        state[_LAST_OFF + q, r] = i
        state[_N_OFF + q, r] += 1
        if third <= i < 2 * third:
            if on:
                on_sum_w2[r] += np.float64(ts[i])
        elif 2 * third <= i < 3 * third:
            if not on:
                v = np.float64(ts[i])
                off_sum_w3[r] += v
                off_sq_w3[r] += v * v
    for b in range(4):
        if not taken[b]:  # boundary at n
            _snapshot(state, rows, snap, b)
            rows_at[b] = rows

    # Per-row channel values (float64, as the official code), then scaling and scattered writes.
    last_off = state[_LAST_OFF, :rows]
    last_on = state[_LAST_ON, :rows]
    n_off = state[_N_OFF, :rows]
    n_on = state[_N_ON, :rows]
    v = np.empty(rows, np.float64)
    full = rows == npix
    # ch0 (w0, polarity, variance): mean(p²) − mean(p)² with mean(p²) = c / c
    for r in range(rows):
        c = np.float64(n_on[r] + n_off[r])
        mean = np.float64(n_on[r] - n_off[r]) / c
        v[r] = c / c - mean * mean
    _scale_and_write(out[0], pixel, v, rows, full, normalize)
    # ch1 (w3, timestamp_neg, variance)
    for r in range(rows):
        c = np.float64(_before(snap, 2, _N_OFF, r, rows_at, 0) - _before(snap, 1, _N_OFF, r, rows_at, 0))
        mean = off_sum_w3[r] / c if c > 0 else 0.0
        v[r] = off_sq_w3[r] / c - mean * mean if c > 0 else 0.0
    _scale_and_write(out[1], pixel, v, rows, full, normalize)
    # ch2 (w2, count_neg, mean): an OFF event in [m, 2m), i.e. the last OFF before 2m is at m or later
    for r in range(rows):
        v[r] = 1.0 if _before(snap, 1, _LAST_OFF, r, rows_at, -1) >= third else 0.0
    _scale_and_write(out[2], pixel, v, rows, full, normalize)
    # ch3 (w6, polarity, sum) and ch5 (w6, count, sum): counts since st6
    for r in range(rows):
        v[r] = np.float64((n_on[r] - _before(snap, 3, _N_ON, r, rows_at, 0))
                          - (n_off[r] - _before(snap, 3, _N_OFF, r, rows_at, 0)))
    _scale_and_write(out[3], pixel, v, rows, full, normalize)
    for r in range(rows):
        v[r] = np.float64((n_on[r] - _before(snap, 3, _N_ON, r, rows_at, 0))
                          + (n_off[r] - _before(snap, 3, _N_OFF, r, rows_at, 0)))
    _scale_and_write(out[5], pixel, v, rows, full, normalize)
    # ch4 / ch7 (w5, count_pos / count_neg, mean): the pixel's last ON / OFF event lies in the suffix
    for r in range(rows):
        v[r] = 1.0 if last_on[r] >= st5 else 0.0
    _scale_and_write(out[4], pixel, v, rows, full, normalize)
    for r in range(rows):
        v[r] = 1.0 if last_off[r] >= st5 else 0.0
    _scale_and_write(out[7], pixel, v, rows, full, normalize)
    # ch6 (w2, timestamp_pos, mean)
    for r in range(rows):
        c = np.float64(_before(snap, 1, _N_ON, r, rows_at, 0) - _before(snap, 0, _N_ON, r, rows_at, 0))
        v[r] = on_sum_w2[r] / c if c > 0 else 0.0
    _scale_and_write(out[6], pixel, v, rows, full, normalize)
    # ch8 (w1, timestamp_neg, max): times are non-decreasing, so the max is the last OFF event's time
    for r in range(rows):
        i = _before(snap, 0, _LAST_OFF, r, rows_at, -1)
        v[r] = np.float64(ts[i]) if i >= 0 else 0.0
    _scale_and_write(out[8], pixel, v, rows, full, normalize)
    # ch9 (w0, timestamp_pos, max)
    for r in range(rows):
        v[r] = np.float64(ts[last_on[r]]) if last_on[r] >= 0 else 0.0
    _scale_and_write(out[9], pixel, v, rows, full, normalize)
    # ch10 (w4, timestamp, max)
    for r in range(rows):
        i = max(last_on[r], last_off[r])
        v[r] = np.float64(ts[i]) if i >= st4 else 0.0
    _scale_and_write(out[10], pixel, v, rows, full, normalize)
    # ch11 (w1, count, mean): touched before event m
    for r in range(rows):
        v[r] = 1.0 if r < rows_at[0] else 0.0
    _scale_and_write(out[11], pixel, v, rows, full, normalize)


@kernel
def _scale_and_write(plane, pixel, v, rows, full, normalize):
    """Write compact values into a channel that is all zeros on entry; min–max over the whole image (pixels
    without events hold 0) when ``normalize``, ``v − min`` for a zero range (the guarded official rule)."""
    if not normalize:
        for r in range(rows):
            plane[pixel[r]] = np.float32(v[r])
        return
    low = 0.0 if not full else np.inf
    top = 0.0 if not full else -np.inf
    for r in range(rows):
        low = min(low, v[r])
        top = max(top, v[r])
    span = top - low
    if span > 0:
        zero = (0.0 - low) / span
        if zero != 0.0:
            plane[:] = np.float32(zero)
        for r in range(rows):
            plane[pixel[r]] = np.float32((v[r] - low) / span)
    else:
        if low != 0.0:
            plane[:] = np.float32(0.0 - low)
        for r in range(rows):
            plane[pixel[r]] = np.float32(v[r] - low)


@kernel
def _before(snap, b, column, r, rows_at, missing):
    """``state[column, r]`` as it was just before boundary ``b`` (``missing`` if the row did not exist yet)."""
    return np.int64(snap[b, column, r]) if r < rows_at[b] else np.int64(missing)


def to_ergo12(events: Events, height: int, width: int, config: ERGO12Config = ERGO12Config()) -> np.ndarray:
    """(12, height, width) float32: the ERGO-12 channels of :data:`CHANNEL_TRIPLETS`."""
    window = check_window(events, height, width)
    if window.n == 0:
        return np.zeros((CHANNELS, height, width), np.float32)
    out = np.zeros((CHANNELS, int(height) * int(width)), np.float32)
    ts = _normalised_times(events.t)
    _ergo12_kernel(events.x, events.y, events.p, ts, int(height), int(width), bool(config.normalize), out)
    return out.reshape(CHANNELS, height, width)
