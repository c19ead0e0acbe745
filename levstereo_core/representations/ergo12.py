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
def _window_stats(x, y, p, ts, start, end, width, slot):
    """Compact statistics of the pixels hit by events ``[start, end)``.

    ``slot`` (int32, one per pixel, all 0 on entry and on return) maps a pixel to 1 + its row in the result.
    Returns ``pixel`` (flat index), ``count`` (2, m) per polarity (row 0 OFF, 1 ON), ``last`` (2, m) index of the
    last OFF / ON event (−1: none), ``total`` and ``squares`` (2, m) float64 ordered sums of ``t_s`` and ``t_s²``.
    """
    size = min(slot.shape[0], end - start)
    pixel = np.empty(size, np.int64)
    count = np.zeros((2, size), np.int64)
    last = np.full((2, size), -1, np.int64)
    total = np.zeros((2, size), np.float64)
    squares = np.zeros((2, size), np.float64)
    m = 0
    for i in range(start, end):
        k = np.int64(y[i]) * width + np.int64(x[i])
        r = slot[k] - 1
        if r < 0:
            r = m
            m += 1
            slot[k] = m
            pixel[r] = k
        q = np.int64(p[i])
        v = np.float64(ts[i])
        count[q, r] += 1
        last[q, r] = i
        total[q, r] += v
        squares[q, r] += v * v
    for r in range(m):
        slot[pixel[r]] = 0
    return pixel[:m], count[:, :m], last[:, :m], total[:, :m], squares[:, :m]


# Function / aggregation codes for the kernel.
_F = {name: code for code, name in enumerate(FUNCTIONS)}
_A = {name: code for code, name in enumerate(AGGREGATIONS)}


@kernel
def _channel_values(function, aggregation, count, last, total, squares, ts, min_index):
    """float64 value per compact pixel of one triplet (``min_index``: events before it are outside a suffix
    window, used only for triplets decided by the last event)."""
    m = count.shape[1]
    out = np.zeros(m, np.float64)
    for r in range(m):
        last_off = last[0, r] if last[0, r] >= min_index else -1
        last_on = last[1, r] if last[1, r] >= min_index else -1
        n_off = np.float64(count[0, r])
        n_on = np.float64(count[1, r])
        v = 0.0
        if function == 0:  # timestamp (only max is used: the last event's time; times are non-decreasing)
            i = max(last_off, last_on)
            v = np.float64(ts[i]) if i >= 0 else 0.0
        elif function == 1 or function == 2:  # timestamp_pos / timestamp_neg
            q = 1 if function == 1 else 0
            c = n_on if q == 1 else n_off
            i = last_on if q == 1 else last_off
            if aggregation == 2:  # max
                v = np.float64(ts[i]) if i >= 0 else 0.0
            elif c > 0:
                mean = total[q, r] / c
                if aggregation == 0:
                    v = total[q, r]
                elif aggregation == 1:
                    v = mean
                else:  # variance: mean(t²) − mean(t)²
                    v = squares[q, r] / c - mean * mean
        elif function == 3:  # polarity ±1: sums of ±1 are exact integers
            c = n_on + n_off
            s = n_on - n_off
            if aggregation == 0:
                v = s
            elif c > 0:
                if aggregation == 1:
                    v = s / c
                elif aggregation == 2:
                    v = 1.0 if n_on > 0 else -1.0
                else:  # mean(p²) = c / c = 1
                    mean = s / c
                    v = c / c - mean * mean
        else:  # count, count_pos, count_neg
            if function == 4:
                c = n_on + n_off
                present = last_on >= 0 or last_off >= 0
            elif function == 5:
                c = n_on
                present = last_on >= 0
            else:
                c = n_off
                present = last_off >= 0
            if aggregation == 0:
                v = c
            elif present:  # mean and max of ones
                v = 1.0 if aggregation != 3 else 0.0
        out[r] = v
    return out


@kernel
def _write_channel(channel, pixel, values, normalize):
    """Write one channel (all zeros on entry) from compact values; min–max over the whole image if asked."""
    npix = channel.shape[0]
    if not normalize:
        for r in range(pixel.shape[0]):
            channel[pixel[r]] = np.float32(values[r])
        return
    low = 0.0 if pixel.shape[0] < npix else np.inf  # pixels without events hold 0
    top = 0.0 if pixel.shape[0] < npix else -np.inf
    for r in range(values.shape[0]):
        low = min(low, values[r])
        top = max(top, values[r])
    span = top - low
    zero = (0.0 - low) / span if span > 0 else 0.0 - low
    if zero != 0.0:
        channel[:] = np.float32(zero)
    for r in range(pixel.shape[0]):
        v = values[r] - low
        channel[pixel[r]] = np.float32(v / span if span > 0 else v)


def to_ergo12(events: Events, height: int, width: int, config: ERGO12Config = ERGO12Config()) -> np.ndarray:
    """(12, height, width) float32: the ERGO-12 channels of :data:`CHANNEL_TRIPLETS`."""
    window = check_window(events, height, width)
    out = np.zeros((CHANNELS, int(height) * int(width)), np.float32)
    if window.n == 0:
        return out.reshape(CHANNELS, height, width)
    x, y, p = events.x, events.y, events.p
    ts = _normalised_times(events.t)
    bounds = window_bounds(window.n)
    slot = np.zeros(int(height) * int(width), np.int32)
    stats: dict[int, tuple] = {}

    def window_stats(w: int) -> tuple:
        if w not in stats:
            start, end = bounds[w]
            stats[w] = _window_stats(x, y, p, ts, start, end, int(width), slot)
        return stats[w]

    for channel, (w, function, aggregation) in enumerate(CHANNEL_TRIPLETS):
        min_index = 0
        source = w
        if w >= 4 and (function, aggregation) in _LAST_EVENT_ONLY:
            source, min_index = 0, bounds[w][0]  # the last event of a suffix window is the pixel's last event
        pixel, count, last, total, squares = window_stats(source)
        values = _channel_values(_F[function], _A[aggregation], count, last, total, squares, ts, min_index)
        _write_channel(out[channel], pixel, values, bool(config.normalize))
    return out.reshape(CHANNELS, height, width)
