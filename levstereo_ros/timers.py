"""Periodic callbacks of the nodes that must not be starved by packet callbacks, and their missed ticks.

rclpy timers run on the executor: under a packet flood their callbacks queue behind thousands of packet
callbacks (and wait for the interpreter lock they hold), so a 10 Hz timer fires a few times a second and the
ticks it misses are skipped silently (rcl fires once for all the periods that passed and keeps its phase).

- :class:`ThreadTimer` — a callback every ``period_s`` of the steady clock in a thread of its own: the executor's
  backlog cannot delay it. Ticks it still misses (its own callback ran longer than a period, or the process
  got no CPU) are skipped the way rcl skips them and reported to ``on_missed``.
- :func:`reporting_timer` — a :class:`ThreadTimer` whose missed ticks become a node's counted, logged problem.
- :func:`missed_ticks` — the same count for an rclpy timer (the one on a simulated clock stays on the
  executor, which also delivers that clock), from the next due times rcl reports in two successive callbacks.
"""
from __future__ import annotations

import threading
import time
from typing import Callable


def skip_missed(next_due: float, now: float, period: float) -> tuple[int, float]:
    """rcl's rule for a late timer: the ticks due at ``next_due``, ``next_due + period``, … up to ``now`` get one
    callback. Returns (ticks missed, the due time that callback serves). ``next_due <= now``."""
    missed = int((now - next_due) // period) if period > 0 else 0
    return max(0, missed), next_due + max(0, missed) * period


def missed_ticks(previous_next_due_ns: int | None, next_due_ns: int, period_ns: int,
                 max_gap_ns: int | None = None) -> int:
    """Ticks an rclpy timer skipped between two callbacks, from the next due time in each (``now +
    timer.time_until_next_call()`` read in the callback; rcl keeps these on the timer's phase). 0 for the first
    callback, after the clock went back, or for a gap over ``max_gap_ns`` (a simulated clock jumping ahead:
    no tick was due in real time)."""
    if previous_next_due_ns is None or period_ns <= 0:
        return 0
    gap = next_due_ns - previous_next_due_ns
    if gap <= 0 or (max_gap_ns is not None and gap > max_gap_ns):
        return 0
    return max(0, int(round(gap / period_ns)) - 1)


class ThreadTimer:
    """Call ``callback()`` every ``period_s`` (steady clock) in a daemon thread, until :meth:`stop`.

    ``on_missed(n, late_s)`` is called (before the callback) when ``n`` ticks were skipped because the previous
    callback or the process was late by ``late_s``. An exception in the callback is passed to ``on_error``: the
    timer goes on, unless ``on_error`` returns True (e.g. the node is shutting down). Without ``on_error`` an
    exception stops the timer.
    """

    def __init__(self, name: str, period_s: float, callback: Callable[[], None], *,
                 on_missed: Callable[[int, float], None] | None = None,
                 on_error: Callable[[BaseException], bool] | None = None):
        if period_s <= 0:
            raise ValueError(f"timer {name!r}: period must be positive, got {period_s}")
        self.name = name
        self.period_s = float(period_s)
        self.callback = callback
        self.on_missed = on_missed
        self.on_error = on_error
        self.ticks = 0  # callbacks made
        self.missed = 0  # ticks skipped
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> "ThreadTimer":
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def _run(self) -> None:
        period = self.period_s
        next_due = time.monotonic() + period
        while not self._stop.wait(max(0.0, next_due - time.monotonic())):
            now = time.monotonic()
            missed, due = skip_missed(next_due, now, period)
            if missed:
                self.missed += missed
                if self.on_missed is not None:
                    self.on_missed(missed, now - next_due)
            try:
                self.callback()
            except Exception as exc:  # noqa: BLE001 - a timer keeps ticking unless told to stop
                if self.on_error is None or self.on_error(exc):
                    return
            self.ticks += 1
            next_due = due + period


def reporting_timer(what: str, period_s: float, callback: Callable[[], None], problem, missed_key: str,
                    on_error: Callable[[BaseException], bool]) -> ThreadTimer:
    """A steady-clock timer ``<what>-timer`` on a thread of its own whose missed ticks are reported as
    ``problem(missed_key, text, n)`` (a node's counted, throttled warning)."""
    def report(n: int, late_s: float) -> None:
        problem(missed_key, f"{what} timer: {n} tick(s) of {period_s * 1e3:.0f} ms missed (the callback came "
                            f"{late_s * 1e3:.0f} ms late: the process is short of CPU or the callback is slow)", n)

    return ThreadTimer(f"{what}-timer", period_s, callback, on_missed=report, on_error=on_error)
