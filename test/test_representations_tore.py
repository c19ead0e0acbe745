"""TORE: known answers and an exact comparison with a slow reference of the official queue code."""
from __future__ import annotations

import math

import numpy as np
import pytest

from levstereo_core import representations as reps
from levstereo_core.events import Events

LOG = np.frompyfunc(math.log, 1, 1)  # libm log, as the kernel (the documented float64-then-float32 log)
LOG151 = np.float32(math.log(151))


def events_from(rows) -> Events:
    x, y, t, p = zip(*rows)
    return Events(x=np.array(x), y=np.array(y), t=np.array(t, np.int64) * 1000, p=np.array(p))


def random_window(rng, n, height, width, span_us) -> Events:
    t = np.sort(rng.integers(0, span_us, n)) * 1000 + 3_000_000_000
    return Events(x=rng.integers(0, width, n), y=rng.integers(0, height, n), t=t, p=rng.integers(0, 2, n))


def scale(age_us: float) -> np.float32:
    """The official per-slot value of one age (float32 pipeline)."""
    a = np.float32(min(np.float32(age_us), np.float32(5e8)))
    v = np.float32(math.log(np.float32(a + np.float32(1)))) - LOG151
    return max(v, np.float32(0))


EMPTY = scale(math.inf)


def reference_tore(ev, height, width, depth=6, normalize=True):
    """``events2ToreFeature`` + ``ToreEventStacking.stack_data``: chronological queues with np.roll.

    Ages are ``(T_s − t) / 1000`` µs from the nanosecond difference (whole µs for microsecond data, where
    this is the official integer age)."""
    p = 2 * ev.p.astype(np.int8) - 1
    sample_time = ev.t[-1]
    queues = {+1: np.full((height, width, depth), np.inf), -1: np.full((height, width, depth), np.inf)}
    for xi, yi, pi, ti in zip(ev.x, ev.y, p, ev.t):
        if ti <= sample_time:
            q = queues[1 if pi > 0 else -1]
            q[yi, xi] = np.roll(q[yi, xi], 1)
            q[yi, xi, 0] = (sample_time - ti) / 1000.0
    tore = np.concatenate([queues[1], queues[-1]], axis=2).astype(np.float32)
    tore[np.isnan(tore)] = 5e8
    tore[tore > 5e8] = 5e8
    tore = LOG((tore + np.float32(1)).astype(np.float64)).astype(np.float64).astype(np.float32)
    tore -= LOG151
    tore[tore < 0] = 0
    rep = np.transpose(tore, (2, 0, 1)).copy()
    if normalize:
        for g in (slice(0, depth), slice(depth, 2 * depth)):
            low, top = rep[g].min(), rep[g].max()
            rep[g] = (rep[g] - low) / (top - low) if top > low else np.float32(1)  # guarded: zero range -> ones
    return rep


def test_known_ages_one_pixel():
    # ON events at pixel (0, 0) at 0, 100, 1000, 20 000 µs; one OFF at (1, 0) at 20 000 µs (the sample time).
    ev = events_from([(0, 0, 0, 1), (0, 0, 100, 1), (0, 0, 1000, 1), (0, 0, 20_000, 1), (1, 0, 20_000, 0)])
    raw = reps.build("tore", ev, 1, 2, normalize=False)
    on = raw[:6, 0, 0]
    assert np.array_equal(on, [scale(0), scale(19_000), scale(19_900), scale(20_000), EMPTY, EMPTY])
    assert on[0] == 0.0 and on[1] == np.float32(math.log(19_001)) - LOG151  # ages < 150 µs clip to 0
    assert np.array_equal(raw[6:, 0, 1], [0, EMPTY, EMPTY, EMPTY, EMPTY, EMPTY])
    assert np.all(raw[:6, 0, 1] == EMPTY) and np.all(raw[6:, 0, 0] == EMPTY)
    scaled = reps.build("tore", ev, 1, 2)
    # ON group: min 0, max EMPTY -> v / EMPTY; OFF group likewise.
    assert np.array_equal(scaled[:6, 0, 0], np.array([v / EMPTY for v in on], np.float32))
    assert np.all(scaled[6:, 0, 0] == 1.0) and scaled[6, 0, 1] == 0.0


def test_queue_keeps_the_six_most_recent():
    rows = [(0, 0, 1000 * i, 1) for i in range(10)]  # ages 9000, 8000, ..., 0 µs
    raw = reps.build("tore", events_from(rows), 1, 1, normalize=False)
    assert np.array_equal(raw[:6, 0, 0], [scale(a) for a in (0, 1000, 2000, 3000, 4000, 5000)])
    assert np.all(raw[6:] == EMPTY)


def test_group_without_events_is_all_ones():
    ev = events_from([(0, 0, 0, 0), (1, 0, 5000, 0)])  # OFF only
    out = reps.build("tore", ev, 1, 2)
    assert np.all(out[:6] == 1.0)
    assert out[6, 0, 1] == 0.0 and out[6, 0, 0] == scale(5000) / EMPTY


def test_single_event():
    out = reps.build("tore", events_from([(0, 0, 77, 1)]), 1, 2)
    assert out[0, 0, 0] == 0.0 and np.count_nonzero(out != 1.0) == 1


def test_ages_are_microseconds():
    # 149 µs old -> 0; 151 µs old -> ln(152) - ln(151) > 0; the last event defines the sample time.
    ev = events_from([(0, 0, 0, 1), (1, 0, 2, 1), (2, 0, 151, 1)])
    raw = reps.build("tore", ev, 1, 3, normalize=False)
    assert raw[0, 0, 1] == 0.0
    assert raw[0, 0, 0] == np.float32(math.log(152)) - LOG151 > 0


@pytest.mark.parametrize("normalize", [True, False])
def test_matches_reference(rng, normalize):
    for n, h, w, span in [(1, 2, 2, 5), (60, 3, 4, 900), (4000, 8, 9, 50_000), (3000, 2, 2, 400)]:
        ev = random_window(rng, n, h, w, span)
        assert np.array_equal(reps.build("tore", ev, h, w, normalize=normalize), reference_tore(ev, h, w, 6, normalize))


def test_every_queue_full_uses_the_data_maximum(rng):
    # 2x2 pixels, thousands of events: no empty slot, so the group maximum is the oldest queued age.
    ev = random_window(rng, 3000, 2, 2, 80_000)
    raw = reps.build("tore", ev, 2, 2, normalize=False)
    assert not np.any(raw == EMPTY)
    out = reps.build("tore", ev, 2, 2)
    assert out[:6].max() == 1.0 and out[6:].max() == 1.0
    assert np.array_equal(out, reference_tore(ev, 2, 2))


def test_depth_parameter(rng):
    ev = random_window(rng, 300, 3, 3, 10_000)
    assert np.array_equal(reps.build("tore", ev, 3, 3, depth=2), reference_tore(ev, 3, 3, depth=2))


def test_age_table_and_sub_microsecond_times(rng):
    # Many events in a short window: the whole-µs age table is used; events off the µs grid take the
    # direct path, and both must agree with the reference.
    ev = random_window(rng, 4000, 5, 6, 3000)
    t = ev.t.copy()
    t[rng.random(len(t)) < 0.2] += 1  # some sub-µs offsets (order is kept: distinct µs steps are >= 1000 ns)
    ev = Events(x=ev.x, y=ev.y, t=np.sort(t), p=ev.p)
    for normalize in (True, False):
        assert np.array_equal(reps.build("tore", ev, 5, 6, normalize=normalize), reference_tore(ev, 5, 6, 6, normalize))
