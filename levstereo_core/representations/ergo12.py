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

Algorithm: one forward pass over the events fills a 64-byte record per hit pixel with exactly what the
twelve triplets need (last OFF / ON index and counts over w0, last OFF index and occupancy of w1, OFF
occupancy and ordered ON sums of w2, ordered OFF sums of w3, counts of w6). The suffix windows w4 and w5 need
only "last event" facts, and the last event of a suffix is the pixel's last event when its index lies in
the suffix. torch_scatter's ``max`` of times is the last event's time because times never decrease. A sweep
over the hit pixels in raster order then computes the values: the nine channels whose values are float32
numbers (flags, counts, times) are written raw and scaled in place once their range is known; ch0, ch1 and
ch6 (float64 means and variances) are computed again and written scaled by a second sweep.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from levstereo_core.config import param
from levstereo_core.events import Events
from levstereo_core.jit import kernel
from levstereo_core.representations._common import (
    RepresentationInputError,
    check_window,
    halving_suffix_starts,
    relative_us,
    scratch,
    zeroed_scratch,
)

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


@dataclass(frozen=True)
class ERGO12Config:
    normalize: bool = param(True, "min-max scale each channel to [0, 1] (official: True)")


def window_bounds(n: int) -> list[tuple[int, int]]:
    """``[start, end)`` of the seven SBN windows w0..w6 for ``n`` events."""
    third = n // 3
    starts = halving_suffix_starts(n, 4)
    return [(0, n), (0, third), (third, 2 * third), (2 * third, 3 * third)] + [(int(s), n) for s in starts[1:]]


@kernel
def _normalised_times(t, ts):
    """float32 ``t_s`` per event into ``ts``: float32(t_us) / float32(T1_us − T0_us) (official float32)."""
    n = t.shape[0]
    t0 = t[0]
    duration = np.float32(relative_us(t[n - 1], t0))
    if duration == 0:
        ts[:] = 0.0
        return
    for i in range(n):
        ts[i] = np.float32(relative_us(t[i], t0)) / duration


# Per-pixel record: one 64-byte row of 8 float64 (= 16 int32 through an int32 view), so that every update of
# an event touches one cache line. int32 columns (indices are −1 when there is no such event):
_LAST_OFF, _LAST_ON = 0, 1  # w0: index of the last OFF / ON event
_N_OFF, _N_ON = 2, 3  # w0: OFF / ON counts
_W1_LAST_OFF = 4  # w1: index of the last OFF event
_FLAGS = 5  # bit 0: an event in w1; bit 1: an OFF event in w2
_W2_N_ON, _W3_N_OFF = 6, 7  # w2 ON count, w3 OFF count
_W6_N_OFF, _W6_N_ON = 8, 9  # w6 OFF / ON counts
# float64 columns (int32 columns 10..15): sums in event order
_W2_SUM_ON, _W3_SUM_OFF, _W3_SQ_OFF = 5, 6, 7
RECORD_FLOATS = 8

_EXACT_IN_FLOAT32 = (2, 3, 4, 5, 7, 8, 9, 10, 11)
"""Channels whose raw values are float32 numbers (flags, counts below 2^24, float32 times): written raw
while sweeping, then scaled in place over the whole plane."""


@kernel
def _accumulate(x, y, p, ts, width, record, seen, pixel):
    """Forward pass: per-pixel record of every hit pixel; returns the hit pixels in raster order.

    ``record`` (H·W, 8) float64 is uninitialised on entry (a row is cleared when its pixel is first hit);
    ``seen`` uint8 per pixel is all zeros on entry and on return; ``pixel`` receives the hit pixels.
    """
    n = x.shape[0]
    npix = seen.shape[0]
    third = n // 3
    half = n // 2
    st6 = half + half // 2 + (half // 2) // 2  # start of w6 (halving rule)
    rec = record.view(np.int32)
    # One loop per region of the window (no region tests per event); the polarity-dependent updates are
    # branch-free: multiplying a time by 1 or 0 and adding 0.0 leave the ordered sums exact.
    for i in range(third):  # w1
        k, q = _hit(x, y, p, i, width, record, rec, seen)
        off = 1 - q
        rec[k, _FLAGS] |= 1
        rec[k, _W1_LAST_OFF] = i if off else rec[k, _W1_LAST_OFF]
        _count_w6(rec, k, q, i, st6)
    for i in range(third, 2 * third):  # w2
        k, q = _hit(x, y, p, i, width, record, rec, seen)
        rec[k, _FLAGS] |= 2 * (1 - q)
        rec[k, _W2_N_ON] += q
        record[k, _W2_SUM_ON] += np.float64(ts[i]) * np.float64(q)
        _count_w6(rec, k, q, i, st6)
    for i in range(2 * third, 3 * third):  # w3
        k, q = _hit(x, y, p, i, width, record, rec, seen)
        off = np.float64(1 - q)
        v = np.float64(ts[i])
        rec[k, _W3_N_OFF] += 1 - q
        record[k, _W3_SUM_OFF] += v * off
        record[k, _W3_SQ_OFF] += (v * v) * off
        _count_w6(rec, k, q, i, st6)
    for i in range(3 * third, n):  # the last n − 3m events belong to no third
        k, q = _hit(x, y, p, i, width, record, rec, seen)
        _count_w6(rec, k, q, i, st6)
    # Hit pixels in raster order, so the sweeps below stream through the records and the planes.
    m = 0
    for k in range(npix):
        if seen[k]:
            seen[k] = 0
            pixel[m] = k
            m += 1
    return m


@kernel
def _hit(x, y, p, i, width, record, rec, seen):
    """w0 updates of event ``i`` (last index and count of its polarity), clearing the record on first hit."""
    k = np.int64(y[i]) * width + np.int64(x[i])
    if seen[k] == 0:
        seen[k] = 1
        for c in range(RECORD_FLOATS):
            record[k, c] = 0.0
        rec[k, _LAST_OFF] = -1
        rec[k, _LAST_ON] = -1
        rec[k, _W1_LAST_OFF] = -1
    q = np.int64(p[i])  # 0 OFF, 1 ON
    rec[k, _LAST_OFF + q] = i
    rec[k, _N_OFF + q] += 1
    return k, q


@kernel
def _count_w6(rec, k, q, i, st6):
    if i >= st6:
        rec[k, _W6_N_OFF + q] += 1


@kernel
def _float64_values(rec, record, k):
    """(ch0, ch1, ch6) at hit pixel ``k``: the channels whose values need float64 (official formulas)."""
    # ch0, w0 polarity variance: mean(p²) − mean(p)², with mean(p²) = c / c
    c = np.float64(rec[k, _N_ON] + rec[k, _N_OFF])
    mean = np.float64(rec[k, _N_ON] - rec[k, _N_OFF]) / c
    v0 = c / c - mean * mean
    # ch1, w3 timestamp_neg variance
    c = np.float64(rec[k, _W3_N_OFF])
    v1 = 0.0
    if c > 0:
        mean = record[k, _W3_SUM_OFF] / c
        v1 = record[k, _W3_SQ_OFF] / c - mean * mean
    # ch6, w2 timestamp_pos mean
    c = np.float64(rec[k, _W2_N_ON])
    v6 = record[k, _W2_SUM_ON] / c if c > 0 else 0.0
    return v0, v1, v6


@kernel
def _write_channels(record, pixel, m, ts, n, normalize, out):
    """Values, official per-channel scaling and the writes into ``out`` (12, H·W) float32, zeros on entry.

    Nine channels have float32 values (flags, counts, float32 times): the first sweep writes them raw and a
    vectorised pass scales each plane in place. ch0, ch1 and ch6 need float64 values, recomputed by a second
    sweep once their range is known.
    """
    npix = out.shape[1]
    half = n // 2
    st4 = half  # suffix windows w4, w5 (halving rule)
    st5 = half + half // 2
    rec = record.view(np.int32)
    inf = np.inf
    lo0, hi0, lo1, hi1, lo6, hi6, lo3, hi3 = inf, -inf, inf, -inf, inf, -inf, inf, -inf
    hi5, hi8, hi9, hi10 = -inf, -inf, -inf, -inf
    flags_hi = np.int32(0)  # OR of the four occupancy flags (bits: ch2, ch4, ch7, ch11)
    for r in range(m):
        k = pixel[r]
        v0, v1, v6 = _float64_values(rec, record, k)
        f2 = np.int32((rec[k, _FLAGS] >> 1) & 1)  # w2 count_neg mean
        f4 = np.int32(rec[k, _LAST_ON] >= st5)  # w5 count_pos mean
        f7 = np.int32(rec[k, _LAST_OFF] >= st5)  # w5 count_neg mean
        f11 = np.int32(rec[k, _FLAGS] & 1)  # w1 count mean
        v3 = np.float32(rec[k, _W6_N_ON] - rec[k, _W6_N_OFF])  # w6 polarity sum
        v5 = np.float32(rec[k, _W6_N_ON] + rec[k, _W6_N_OFF])  # w6 count sum
        e = rec[k, _W1_LAST_OFF]  # w1 timestamp_neg max: times are non-decreasing, so the last OFF event
        v8 = ts[e] if e >= 0 else np.float32(0.0)
        e = rec[k, _LAST_ON]  # w0 timestamp_pos max
        v9 = ts[e] if e >= 0 else np.float32(0.0)
        e = max(rec[k, _LAST_ON], rec[k, _LAST_OFF])  # w4 timestamp max
        v10 = ts[e] if e >= st4 else np.float32(0.0)
        out[2, k] = np.float32(f2)
        out[3, k] = v3
        out[4, k] = np.float32(f4)
        out[5, k] = v5
        out[7, k] = np.float32(f7)
        out[8, k] = v8
        out[9, k] = v9
        out[10, k] = v10
        out[11, k] = np.float32(f11)
        lo0 = min(lo0, v0)
        hi0 = max(hi0, v0)
        lo1 = min(lo1, v1)
        hi1 = max(hi1, v1)
        lo6 = min(lo6, v6)
        hi6 = max(hi6, v6)
        lo3 = min(lo3, np.float64(v3))
        hi3 = max(hi3, np.float64(v3))
        hi5 = max(hi5, np.float64(v5))
        hi8 = max(hi8, np.float64(v8))
        hi9 = max(hi9, np.float64(v9))
        hi10 = max(hi10, np.float64(v10))
        flags_hi |= f2 | (f4 << 1) | (f7 << 2) | (f11 << 3)
    low = np.full(CHANNELS, inf)  # minima of the non-negative float32 channels: see below
    top = np.full(CHANNELS, -inf)
    low[0], top[0], low[1], top[1], low[6], top[6], low[3], top[3] = lo0, hi0, lo1, hi1, lo6, hi6, lo3, hi3
    top[5], top[8], top[9], top[10] = hi5, hi8, hi9, hi10
    for bit, c in ((0, 2), (1, 4), (2, 7), (3, 11)):
        top[c] = 1.0 if (flags_hi >> bit) & 1 else 0.0
    # Pixels without events hold 0. The non-negative float32 channels have minimum 0 unless every pixel
    # was hit; only then is their plane scanned.
    if m < npix:
        for c in range(CHANNELS):
            low[c] = min(low[c], 0.0)
            top[c] = max(top[c], 0.0)
    else:
        for c in _EXACT_IN_FLOAT32:
            if c != 3:
                low[c] = _plane_min(out[c])
    if not normalize:
        for r in range(m):
            k = pixel[r]
            v0, v1, v6 = _float64_values(rec, record, k)
            out[0, k] = np.float32(v0)
            out[1, k] = np.float32(v1)
            out[6, k] = np.float32(v6)
        return
    for c in _EXACT_IN_FLOAT32:
        _scale_plane(out[c], low[c], top[c] - low[c])
    spans = top - low
    zeros = np.zeros(CHANNELS)
    for c in (0, 1, 6):
        zeros[c] = (0.0 - low[c]) / spans[c] if spans[c] > 0 else 0.0 - low[c]
        if zeros[c] != 0.0:
            out[c, :] = np.float32(zeros[c])
    for r in range(m):
        k = pixel[r]
        v0, v1, v6 = _float64_values(rec, record, k)
        out[0, k] = _scaled(v0, low[0], spans[0])
        out[1, k] = _scaled(v1, low[1], spans[1])
        out[6, k] = _scaled(v6, low[6], spans[6])


@kernel
def _scaled(v, low, span):
    """The official (guarded) per-channel scaling of one float64 value, stored as float32."""
    return np.float32((v - low) / span) if span > 0 else np.float32(v - low)


@kernel
def _scale_plane(plane, low, span):
    """``_scaled`` over a whole float32 plane in place (a separate loop, so it vectorises)."""
    if low == 0.0 and (span == 1.0 or span == 0.0):
        return  # (v − 0) / 1 and v − 0 leave every value unchanged (flags; times whose maximum is 1)
    if span > 0:
        for k in range(plane.shape[0]):
            plane[k] = np.float32((np.float64(plane[k]) - low) / span)
    else:
        for k in range(plane.shape[0]):
            plane[k] = np.float32(np.float64(plane[k]) - low)


@kernel
def _plane_min(plane):
    low = np.inf
    for k in range(plane.shape[0]):
        low = min(low, np.float64(plane[k]))
    return low


def _aligned_record(npix: int) -> np.ndarray:
    """Per-thread (H·W, 8) float64 scratch whose rows start on 64-byte cache-line boundaries."""
    raw = scratch("ergo12.record", npix * RECORD_FLOATS * 8 + 64, np.uint8)
    offset = (-raw.ctypes.data) % 64
    return raw[offset:offset + npix * RECORD_FLOATS * 8].view(np.float64).reshape(npix, RECORD_FLOATS)


MAX_EVENTS = 1 << 27
"""Windows up to this size keep every per-pixel count of w6 below 2^24 (exact in float32) and every event
index inside int32."""


def to_ergo12(events: Events, height: int, width: int, config: ERGO12Config = ERGO12Config()) -> np.ndarray:
    """(12, height, width) float32: the ERGO-12 channels of :data:`CHANNEL_TRIPLETS`."""
    window = check_window(events, height, width)
    if window.n == 0:
        return np.zeros((CHANNELS, height, width), np.float32)
    if window.n > MAX_EVENTS:
        raise RepresentationInputError(f"ERGO-12 takes at most {MAX_EVENTS} events per window, got {window.n}")
    npix = int(height) * int(width)
    out = np.zeros((CHANNELS, npix), np.float32)
    record = _aligned_record(npix)
    pixel = scratch("ergo12.pixel", min(npix, window.n), np.int64)
    ts = scratch("ergo12.ts", window.n, np.float32)
    _normalised_times(events.t, ts)
    with zeroed_scratch("ergo12.seen", npix, np.uint8) as seen:
        m = _accumulate(events.x, events.y, events.p, ts, int(width), record, seen, pixel)
    _write_channels(record, pixel, m, ts, window.n, bool(config.normalize), out)
    return out.reshape(CHANNELS, height, width)
