"""run_concurrently: every call runs exactly once, errors reach the caller after started calls finish."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from levstereo_core.worksharing import run_concurrently


def test_every_call_runs_once():
    for count in (0, 1, 2, 5, 17):
        seen = []
        lock = threading.Lock()

        def record(i):
            with lock:
                seen.append(i)

        run_concurrently([lambda i=i: record(i) for i in range(count)])
        assert sorted(seen) == list(range(count))


def test_results_are_written_before_return():
    out = np.zeros(8)

    def fill(i):
        time.sleep(0.002 * (i % 3))
        out[i] = i + 1

    run_concurrently([lambda i=i: fill(i) for i in range(8)])
    assert out.tolist() == [1, 2, 3, 4, 5, 6, 7, 8]


def test_the_caller_runs_what_the_helper_has_not_started():
    # A helper busy with a long call: the caller goes on with the rest instead of waiting for it.
    release = threading.Event()
    runners = []

    def slow():
        runners.append(threading.current_thread().name)
        release.wait(5)

    def quick(i):
        runners.append(threading.current_thread().name)

    blocker = threading.Thread(target=lambda: run_concurrently([lambda: time.sleep(0.05), slow]))
    blocker.start()
    time.sleep(0.01)
    try:
        start = time.perf_counter()
        run_concurrently([lambda i=i: quick(i) for i in range(4)])
        assert time.perf_counter() - start < 2.0
    finally:
        release.set()
        blocker.join(5)
    assert not blocker.is_alive()


def test_an_error_is_raised_after_the_other_calls_finish():
    finished = []

    def fail():
        raise ValueError("boom")

    def slow():
        time.sleep(0.05)
        finished.append(True)

    for order, expected in (([fail, slow], ([], [True])), ([slow, fail], ([True],))):
        finished.clear()
        with pytest.raises(ValueError, match="boom"):
            run_concurrently(order)
        # a call that had started is complete when the error arrives; none starts afterwards
        assert finished in expected
        at_raise = list(finished)
        time.sleep(0.08)
        assert finished == at_raise


def test_concurrent_callers():
    results = {}

    def caller(tag):
        out = np.zeros(6)
        run_concurrently([lambda i=i: out.__setitem__(i, tag * 10 + i) for i in range(6)])
        results[tag] = out.tolist()

    threads = [threading.Thread(target=caller, args=(tag,)) for tag in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(5)
    assert results == {tag: [tag * 10 + i for i in range(6)] for tag in range(4)}
