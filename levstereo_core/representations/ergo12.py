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


# Columns of the per-pixel integer record (int32; indices are −1 when there is no such event).
_LAST_OFF, _LAST_ON = 0, 1  # w0: index of the last OFF / ON event
_N_OFF, _N_ON = 2, 3  # w0: OFF / ON counts
_W1_LAST_OFF, _W1_ANY = 4, 5  # w1: index of the last OFF event, 1 if any event
_W2_ANY_OFF, _W2_N_ON = 6, 7  # w2: 1 if any OFF event, ON count
_W3_N_OFF = 8  # w3: OFF count
_W6_N_OFF, _W6_N_ON = 9, 10  # w6: OFF / ON counts
_INT_COLUMNS = 11
# Columns of the per-pixel float64 record: sums in event order.
_W2_SUM_ON, _W3_SUM_OFF, _W3_SQ_OFF = 0, 1, 2
_FLOAT_COLUMNS = 3


@kernel
def _ergo12_kernel(x, y, p, ts, height, width, normalize, ints, floats, seen, pixel, values, out):
    """All twelve channels into ``out`` (12, H·W) float32, all zeros on entry.

    One forward pass fills, per pixel, the counts / last indices / ordered sums that the twelve triplets
    need (``ints`` (H·W, 11) int32 and ``floats`` (H·W, 3) float64, uninitialised on entry: a row is
    cleared when its pixel is first hit). Pixel-indexed rows keep events on nearby pixels in nearby memory.
    Scratch: ``seen`` uint8 per pixel (zeros on entry), ``pixel`` int64 and ``values`` (12, ·) float64 with
    room for min(H·W, n) hit pixels.
    """
    n = x.shape[0]
    npix = height * width
    third = n // 3
    half = n // 2
    st4 = half  # suffix windows w4, w5, w6 (halving rule)
    st5 = st4 + half // 2
    st6 = st5 + (half // 2) // 2
    m = 0
    for i in range(n):
        k = np.int64(y[i]) * width + np.int64(x[i])
        if seen[k] == 0:
            seen[k] = 1
            pixel[m] = k
            m += 1
            for col in range(_INT_COLUMNS):
                ints[k, col] = 0
            ints[k, _LAST_OFF] = -1
            ints[k, _LAST_ON] = -1
            ints[k, _W1_LAST_OFF] = -1
            for col in range(_FLOAT_COLUMNS):
                floats[k, col] = 0.0
        q = np.int64(p[i])  # 0 OFF, 1 ON
        ints[k, _LAST_OFF + q] = i
        ints[k, _N_OFF + q] += 1
        if i < third:
            ints[k, _W1_ANY] = 1
            if q == 0:
                ints[k, _W1_LAST_OFF] = i
        elif i < 2 * third:
            if q == 0:
                ints[k, _W2_ANY_OFF] = 1
            else:
                ints[k, _W2_N_ON] += 1
                floats[k, _W2_SUM_ON] += np.float64(ts[i])
        elif i < 3 * third:
            if q == 0:
                v = np.float64(ts[i])
                ints[k, _W3_N_OFF] += 1
                floats[k, _W3_SUM_OFF] += v
                floats[k, _W3_SQ_OFF] += v * v
        if i >= st6:
            ints[k, _W6_N_OFF + q] += 1

    # Visit the hit pixels in raster order, so the record reads and the channel writes below stream
    # through memory instead of jumping in first-hit order.
    m = 0
    for k in range(npix):
        if seen[k]:
            pixel[m] = k
            m += 1
    # One sweep over the records computes all twelve values (float64, as the official code); the records
    # are streamed once, not once per channel.
    for r in range(m):
        k = pixel[r]
        # ch0 (w0, polarity, variance): mean(p²) − mean(p)² with mean(p²) = c / c
        cnt = np.float64(ints[k, _N_ON] + ints[k, _N_OFF])
        mean = np.float64(ints[k, _N_ON] - ints[k, _N_OFF]) / cnt
        values[0, r] = cnt / cnt - mean * mean
        # ch1 (w3, timestamp_neg, variance)
        cnt = np.float64(ints[k, _W3_N_OFF])
        mean = floats[k, _W3_SUM_OFF] / cnt if cnt > 0 else 0.0
        values[1, r] = floats[k, _W3_SQ_OFF] / cnt - mean * mean if cnt > 0 else 0.0
        # ch2 (w2, count_neg, mean): occupancy
        values[2, r] = 1.0 if ints[k, _W2_ANY_OFF] else 0.0
        # ch3 (w6, polarity, sum) and ch5 (w6, count, sum)
        values[3, r] = np.float64(ints[k, _W6_N_ON] - ints[k, _W6_N_OFF])
        values[5, r] = np.float64(ints[k, _W6_N_ON] + ints[k, _W6_N_OFF])
        # ch4 / ch7 (w5, count_pos / count_neg, mean): the pixel's last ON / OFF event lies in the suffix
        values[4, r] = 1.0 if ints[k, _LAST_ON] >= st5 else 0.0
        values[7, r] = 1.0 if ints[k, _LAST_OFF] >= st5 else 0.0
        # ch6 (w2, timestamp_pos, mean)
        cnt = np.float64(ints[k, _W2_N_ON])
        values[6, r] = floats[k, _W2_SUM_ON] / cnt if cnt > 0 else 0.0
        # ch8 (w1, timestamp_neg, max): times are non-decreasing, so the max is the last OFF event's time
        e = ints[k, _W1_LAST_OFF]
        values[8, r] = np.float64(ts[e]) if e >= 0 else 0.0
        # ch9 (w0, timestamp_pos, max)
        e = ints[k, _LAST_ON]
        values[9, r] = np.float64(ts[e]) if e >= 0 else 0.0
        # ch10 (w4, timestamp, max)
        e = max(ints[k, _LAST_ON], ints[k, _LAST_OFF])
        values[10, r] = np.float64(ts[e]) if e >= st4 else 0.0
        # ch11 (w1, count, mean): occupancy
        values[11, r] = 1.0 if ints[k, _W1_ANY] else 0.0
    full = m == npix
    for channel in range(CHANNELS):
        _scale_and_write(out[channel], pixel, values[channel], m, full, normalize)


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


def to_ergo12(events: Events, height: int, width: int, config: ERGO12Config = ERGO12Config()) -> np.ndarray:
    """(12, height, width) float32: the ERGO-12 channels of :data:`CHANNEL_TRIPLETS`."""
    window = check_window(events, height, width)
    if window.n == 0:
        return np.zeros((CHANNELS, height, width), np.float32)
    npix = int(height) * int(width)
    # Large buffers come from numpy (huge-page backed), not from inside the kernel.
    out = np.zeros((CHANNELS, npix), np.float32)
    ints = np.empty((npix, _INT_COLUMNS), np.int32)
    floats = np.empty((npix, _FLOAT_COLUMNS), np.float64)
    capacity = min(npix, window.n)
    seen = np.zeros(npix, np.uint8)
    pixel = np.empty(capacity, np.int64)
    values = np.empty((CHANNELS, capacity), np.float64)
    ts = np.empty(window.n, np.float32)
    _normalised_times(events.t, ts)
    _ergo12_kernel(events.x, events.y, events.p, ts, int(height), int(width), bool(config.normalize),
                   ints, floats, seen, pixel, values, out)
    return out.reshape(CHANNELS, height, width)
