"""Timers of the nodes (levstereo_ros.timers): missed ticks counted with rcl's skipping rule, a thread timer that
the executor cannot delay."""
from __future__ import annotations

import threading
import time

import pytest

from levstereo_ros.timers import ThreadTimer, missed_ticks, skip_missed

MS = 1_000_000


def test_skip_missed_follows_rcl():
    # due at 100, the period 10: at 100..109 nothing is missed; at 135 the ticks of 100, 110, 120, 130 get one call
    assert skip_missed(100.0, 100.0, 10.0) == (0, 100.0)
    assert skip_missed(100.0, 109.9, 10.0) == (0, 100.0)
    assert skip_missed(100.0, 135.0, 10.0) == (3, 130.0)


def test_missed_ticks_from_the_due_times_rcl_reports():
    p = 100 * MS
    assert missed_ticks(None, 1000 * MS, p) == 0  # the first callback
    assert missed_ticks(1000 * MS, 1100 * MS, p) == 0  # on time
    assert missed_ticks(1000 * MS, 1400 * MS, p) == 3  # three periods skipped
    assert missed_ticks(1000 * MS, 1400 * MS + 20_000, p) == 3  # µs between reading the clock and the timer
    assert missed_ticks(1400 * MS, 400 * MS, p) == 0  # the clock went back
    assert missed_ticks(1000 * MS, 9000 * MS, p, max_gap_ns=1000 * MS) == 0  # a simulated clock jumping ahead
    assert missed_ticks(1000 * MS, 1900 * MS, p, max_gap_ns=1000 * MS) == 8


def test_thread_timer_counts_the_ticks_a_slow_callback_made_it_miss():
    calls, missed = [], []
    slow = threading.Event()

    def callback():
        calls.append(time.monotonic())
        if len(calls) == 3:
            slow.set()
            time.sleep(0.29)  # 5.8 periods of 50 ms

    timer = ThreadTimer("test-timer", 0.05, callback, on_missed=lambda n, late: missed.append((n, late))).start()
    try:
        assert slow.wait(5)
        deadline = time.monotonic() + 5
        while len(calls) < 7 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        timer.stop()
    # ticks due at +50, +100, +150 ms (the slow one), then 200 … 400 came while it slept: one call serves them
    assert missed and missed[0][0] in (4, 5), missed  # 5 when the machine delays the third call itself
    assert timer.missed == sum(n for n, _ in missed)
    assert 0.2 <= missed[0][1] <= 0.35, missed
    # the late call serves the tick due at +400 ms; then back on the 50 ms phase (+450, +500, …)
    assert calls[4] - calls[3] < 0.05
    gaps = [b - a for a, b in zip(calls[4:], calls[5:])]
    assert all(g == pytest.approx(0.05, abs=0.035) for g in gaps), gaps


def test_thread_timer_survives_a_failing_callback_unless_told_to_stop():
    errors, n = [], [0]

    def callback():
        n[0] += 1
        raise RuntimeError(f"call {n[0]}")

    timer = ThreadTimer("failing", 0.01, callback, on_error=lambda exc: (errors.append(str(exc)), len(errors) >= 3)[1])
    timer.start()
    timer._thread.join(5)
    assert not timer._thread.is_alive() and errors == ["call 1", "call 2", "call 3"]
    with pytest.raises(ValueError, match="period must be positive"):
        ThreadTimer("bad", 0.0, lambda: None)
