"""Histogram, MDES and Tencode: known answers and an exact comparison with slow references of the official code."""
from __future__ import annotations

import numpy as np
import pytest

from levstereo_core import representations as reps
from levstereo_core.events import Events


def events_from(rows) -> Events:
    """rows of (x, y, t_us, p) -> Events with t in ns."""
    x, y, t, p = zip(*rows)
    return Events(x=np.array(x), y=np.array(y), t=np.array(t, np.int64) * 1000, p=np.array(p))


def random_window(rng, n, height, width, span_us=30_000) -> Events:
    t = np.sort(rng.integers(0, span_us, n)) * 1000 + 1_000_000_000_000
    return Events(x=rng.integers(0, width, n), y=rng.integers(0, height, n), t=t, p=rng.integers(0, 2, n))


def official_inputs(ev: Events):
    """The official ``pre_stack``: int32 coordinates, polarity ±1, relative int64 µs."""
    t_us = (ev.t - ev.t[0]) // 1000
    return ev.x.astype(np.int32), ev.y.astype(np.int32), (2 * ev.p.astype(np.int8) - 1).astype(np.int8), t_us


# ------------------------------------------------------------------------------------------ references
def reference_histogram(ev, height, width, normalize=True):
    x, y, p, _ = official_inputs(ev)
    channels = []
    for mask in (p > 0, p < 0):
        h = np.zeros(height * width, np.float32)
        np.add.at(h, y[mask] * width + x[mask], 1)
        if normalize:
            span = h.max() - h.min()
            h = (h - h.min()) / span if span > 0 else np.zeros_like(h)  # guarded (official: 0/0)
        channels.append(h.reshape(height, width))
    return np.stack(channels)


def reference_mdes(ev, height, width, stack_size=12):
    x, y, p, _ = official_inputs(ev)
    out = np.zeros((stack_size, height * width), np.float32)
    cur = len(x)
    for j in range(stack_size):
        plane = np.zeros(height * width, np.int8)
        for xi, yi, pi in zip(x, y, p):  # sequential put: the last write wins
            plane[yi * width + xi] = pi
        out[j] = plane
        cur //= 2
        x, y, p = x[cur:], y[cur:], p[cur:]
    return out.reshape(stack_size, height, width)


def reference_tencode(ev, height, width, normalize=True):
    x, y, p, t = official_inputs(ev)
    duration = t.max() - t.min()
    t_s = t / duration if duration else np.zeros(len(t))  # official: 0/0 -> NaN; documented: 0
    p01 = (p + 1) / 2
    rep = np.zeros((3, height * width), np.float32)
    for i in range(len(x)):
        k = y[i] * width + x[i]
        rep[0, k] = 255 * p01[i]
        rep[1, k] = 255 * (1 - t_s[i])
        rep[2, k] = 255 * (1 - p01[i])
    if normalize:
        rep = rep / 255
    return rep.reshape(3, height, width)


# ------------------------------------------------------------------------------------------ histogram
def test_histogram_known_counts():
    # ON: 3 at (1, 0), 1 at (2, 1); OFF: 2 at (1, 0)
    ev = events_from([(1, 0, 0, 1), (1, 0, 1, 0), (1, 0, 2, 1), (2, 1, 3, 1), (1, 0, 4, 0), (1, 0, 5, 1)])
    raw = reps.build("histogram", ev, 2, 4, normalize=False)
    expected = np.zeros((2, 2, 4), np.float32)
    expected[0, 0, 1] = 3
    expected[0, 1, 2] = 1
    expected[1, 0, 1] = 2
    assert np.array_equal(raw, expected)
    scaled = reps.build("histogram", ev, 2, 4)
    assert scaled[0, 0, 1] == 1.0 and scaled[0, 1, 2] == np.float32(1) / np.float32(3) and scaled[1, 0, 1] == 1.0
    assert np.count_nonzero(scaled) == 3


def test_histogram_channel_without_events_is_zero():
    ev = events_from([(0, 0, 0, 1), (1, 0, 7, 1)])
    out = reps.build("histogram", ev, 1, 3)
    assert np.array_equal(out, np.array([[[1, 1, 0]], [[0, 0, 0]]], np.float32))


def test_histogram_fully_covered_channel_subtracts_the_minimum():
    # every pixel hit: ON counts 2, 3 -> (2 - 2) / 1, (3 - 2) / 1
    ev = events_from([(0, 0, 0, 1), (1, 0, 1, 1), (0, 0, 2, 1), (1, 0, 3, 1), (1, 0, 4, 1)])
    assert np.array_equal(reps.build("histogram", ev, 1, 2)[0], np.array([[0.0, 1.0]], np.float32))


@pytest.mark.parametrize("normalize", [True, False])
def test_histogram_matches_reference(rng, normalize):
    for n, h, w in [(1, 3, 4), (50, 5, 7), (3000, 9, 11), (300, 2, 2)]:
        ev = random_window(rng, n, h, w)
        assert np.array_equal(reps.build("histogram", ev, h, w, normalize=normalize), reference_histogram(ev, h, w, normalize))


# ------------------------------------------------------------------------------------------ MDES
def test_mdes_known_windows():
    # n = 4: window 0 = events 0..3, window 1 = 2..3, windows 2..11 = 3 (drops 2, 1, 0, 0, ...)
    a, b, c = (0, 0), (1, 0), (2, 0)
    ev = events_from([(*a, 0, 1), (*b, 1, 0), (*a, 2, 0), (*c, 3, 1)])
    out = reps.build("mdes", ev, 1, 3)
    assert np.array_equal(out[0, 0], [-1, -1, 1])  # last event at a is OFF
    assert np.array_equal(out[1, 0], [-1, 0, 1])  # b's only event left window 1
    for j in range(2, 12):
        assert np.array_equal(out[j, 0], [0, 0, 1])


def test_mdes_single_event_fills_every_channel():
    out = reps.build("mdes", events_from([(1, 1, 5, 0)]), 2, 2)
    assert np.array_equal(out[:, 1, 1], -np.ones(12, np.float32))
    assert np.count_nonzero(out) == 12


def test_mdes_two_events_at_one_pixel_last_write_wins():
    ev = events_from([(0, 0, 0, 1), (0, 0, 0, 0)])  # same time: the later in the array wins
    assert np.array_equal(reps.build("mdes", ev, 1, 1)[:, 0, 0], -np.ones(12, np.float32))


@pytest.mark.parametrize("stack_size", [12, 10, 1])
def test_mdes_matches_reference(rng, stack_size):
    for n, h, w in [(1, 2, 3), (2, 2, 3), (77, 4, 5), (5000, 8, 9)]:
        ev = random_window(rng, n, h, w)
        assert np.array_equal(reps.build("mdes", ev, h, w, stack_size=stack_size), reference_mdes(ev, h, w, stack_size))


# ------------------------------------------------------------------------------------------ Tencode
def test_tencode_known_values():
    # t = 0, 250, 1000 µs -> t_s = 0, 0.25, 1
    ev = events_from([(0, 0, 0, 1), (1, 0, 250, 0), (0, 0, 250, 0), (2, 0, 1000, 1)])
    out = reps.build("tencode", ev, 1, 4)
    g = np.float32(np.float32(255 * 0.75) / np.float32(255))
    assert np.array_equal(out[:, 0, 0], np.array([0, g, 1], np.float32))  # OFF at t_s 0.25 overwrote ON
    assert np.array_equal(out[:, 0, 1], np.array([0, g, 1], np.float32))
    assert np.array_equal(out[:, 0, 2], np.array([1, 0, 0], np.float32))  # newest ON: G = 0
    assert np.array_equal(out[:, 0, 3], np.zeros(3, np.float32))  # no event
    raw = reps.build("tencode", ev, 1, 4, normalize=False)
    assert np.array_equal(raw[:, 0, 0], np.array([0, np.float32(255 * 0.75), 255], np.float32))


def test_tencode_single_event_has_age_zero():
    out = reps.build("tencode", events_from([(0, 0, 42, 1)]), 1, 1)
    assert np.array_equal(out[:, 0, 0], np.array([1, 1, 0], np.float32))


@pytest.mark.parametrize("normalize", [True, False])
def test_tencode_matches_reference(rng, normalize):
    for n, h, w in [(2, 2, 3), (90, 4, 5), (4000, 7, 9)]:
        ev = random_window(rng, n, h, w, span_us=rng.integers(3, 100_000))
        assert np.array_equal(reps.build("tencode", ev, h, w, normalize=normalize), reference_tencode(ev, h, w, normalize))


def test_tencode_nanosecond_times_use_the_exact_ratio():
    # 1 ns, 2 ns, 3 ns: t_s = 0, 0.5, 1 (unit-free ratio, not quantised to µs)
    ev = Events(x=np.array([0, 1, 2]), y=np.zeros(3), t=np.array([1, 2, 3]), p=np.ones(3))
    out = reps.build("tencode", ev, 1, 3)
    assert np.array_equal(out[1, 0], np.array([1, np.float32(np.float32(127.5) / np.float32(255)), 0], np.float32))
