"""levstereo_core.worksharing: one helper thread per process for both levels.

Call level (run_concurrently): every call runs exactly once, errors reach the caller after started calls finish.
Unit level (shared passes): every unit claimed exactly once from two threads, results independent of which thread
ran which unit, no waiting for a helper that is busy, a failing helper reported, the back-off on a machine where
the helper does not get a core, gated passes. Both: one helper thread, one switch, one affinity rule, one fork
handler."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time

import numba
import numpy as np
import pytest

from levstereo_core import worksharing
from levstereo_core.events import Events
from levstereo_core.hallucination import BTHConfig, bth, vsh
from levstereo_core.worksharing import fetch_add, run_concurrently


# ---------------------------------------------------------------------------------------------------- call level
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


# ---------------------------------------------------------------------------------------------------- unit level
@numba.njit(nogil=True)
def _mark_units(control, n_units, marks):
    done = 0
    while True:
        u = worksharing.claim(control, n_units)
        if u < 0:
            break
        marks[u] += 1
        worksharing.finished(control)
        done += 1
    return done


@numba.njit(nogil=True)
def _add_many(counter, n):
    for _ in range(n):
        fetch_add(counter, 0, 1)


@pytest.fixture
def helper_on():
    before = worksharing.enabled()
    worksharing.set_enabled(True)
    yield
    worksharing.set_enabled(before)


def test_fetch_add_is_atomic_and_every_unit_is_claimed_once():
    counter = np.zeros(1, np.int64)
    threads = [threading.Thread(target=_add_many, args=(counter, 2_000_000)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counter[0] == 4_000_000  # a plain += from two threads loses increments
    n = 3_000_000
    control, marks = worksharing.new_control(), np.zeros(n, np.int32)
    done = [0, 0]

    def work(k):
        done[k] = _mark_units(control, n, marks)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert (marks == 1).all() and control[1] == n and sum(done) == n


def _streams(rng, n=130_000, width=320, height=240):
    def one(n):
        t = np.sort(rng.integers(0, 20_000_000, n)).astype(np.int64)
        return Events(x=rng.integers(0, width, n), y=rng.integers(0, height, n), t=t, p=rng.integers(0, 2, n))

    hints = np.zeros((height, width), np.float32)
    idx = rng.choice(height * width, 900, replace=False)
    hints.reshape(-1)[idx] = rng.uniform(1, 40, 900).astype(np.float32)
    return one(n), one(n - 7_000), hints


def _helper_goes_first(monkeypatch):
    """Make the shared passes start on the helper: the caller joins a posted pass only once the helper has claimed
    a unit of it (or after 2 s: a gated pass the helper gave up waiting for), so both threads really share the
    passes; the back-off is off (a slow CI machine must not turn the helper away). Returns, per pass, (the
    kernel's name, at most the units left to the caller, units)."""
    real_join = worksharing.join
    record = []

    def join(job, kernel_, args, control, n_units):
        if job is not None:
            deadline = time.monotonic() + 2.0
            while control[0] == 0 and time.monotonic() < deadline:
                time.sleep(1e-4)
        before = int(control[0])
        real_join(job, kernel_, args, control, n_units)
        record.append((kernel_.__name__, max(n_units - before, 0), n_units))

    monkeypatch.setattr(worksharing, "join", join)
    monkeypatch.setattr(worksharing, "_learn", lambda shared_well: None)
    return record


def test_shared_passes_give_the_single_thread_results(rng, monkeypatch, helper_on):
    left, right, hints = _streams(rng)
    cfg = BTHConfig(parallel_merge=True)
    stacks = rng.uniform(-1, 1, (2, 12, 240, 320)).astype(np.float32)
    worksharing.set_enabled(False)
    ref_bth = bth(left, right, hints, t_z=0, config=cfg, rng=np.random.default_rng(3))
    ref_vsh = vsh(stacks[0], stacks[1], hints, rng=np.random.default_rng(3))
    worksharing.set_enabled(True)
    record = _helper_goes_first(monkeypatch)
    for _ in range(3):
        out = bth(left, right, hints, t_z=0, config=cfg, rng=np.random.default_rng(3))
        assert out[0].equals(ref_bth[0]) and out[1].equals(ref_bth[1])
        out_l, out_r = vsh(stacks[0], stacks[1], hints, rng=np.random.default_rng(3))
        np.testing.assert_array_equal(out_l, ref_vsh[0])
        np.testing.assert_array_equal(out_r, ref_vsh[1])
        work = stacks.copy()
        vsh(work[0], work[1], hints, rng=np.random.default_rng(3), inplace=True)
        np.testing.assert_array_equal(work[0], ref_vsh[0])
        np.testing.assert_array_equal(work[1], ref_vsh[1])
    # per round: BTH's 2 merge passes, then range + sweep for each VSH call; the helper did units of each kind
    names = [name for name, _, _ in record]
    assert len(record) == 18 and all(names.count(kind) == 6 for kind in ("_merge_pass", "_range_pass", "_scan_pass"))
    for kind in ("_merge_pass", "_range_pass", "_scan_pass"):
        assert any(mine < total for name, mine, total in record if name == kind), record


def test_caller_does_not_wait_for_a_busy_helper(rng, helper_on):
    left, right, hints = _streams(rng)
    cfg = BTHConfig(parallel_merge=True)
    stacks = rng.uniform(-1, 1, (2, 12, 240, 320)).astype(np.float32)
    worksharing.set_enabled(False)
    ref_bth = bth(left, right, hints, t_z=0, config=cfg, rng=np.random.default_rng(4))
    ref_vsh = vsh(stacks[0], stacks[1], hints, rng=np.random.default_rng(4))
    worksharing.set_enabled(True)
    release = threading.Event()
    blocker = worksharing.post(lambda: release.wait(20.0), ())  # the helper is stuck in another job
    try:
        t0 = time.perf_counter()
        out = bth(left, right, hints, t_z=0, config=cfg, rng=np.random.default_rng(4))
        out_l, out_r = vsh(stacks[0], stacks[1], hints, rng=np.random.default_rng(4))
        elapsed = time.perf_counter() - t0
        assert not blocker.done.is_set()
    finally:
        release.set()
    blocker.done.wait(20.0)
    assert elapsed < 5.0  # ~10 ms of work: the caller did every unit itself instead of waiting 20 s
    assert out[0].equals(ref_bth[0]) and out[1].equals(ref_bth[1])
    np.testing.assert_array_equal(out_l, ref_vsh[0])
    np.testing.assert_array_equal(out_r, ref_vsh[1])


def test_a_failing_helper_is_reported(helper_on):
    n = 4
    control = worksharing.new_control()
    claimed = threading.Event()

    def failing(control, n_units):  # claims a unit, then fails before finishing it
        control[0] += 1
        claimed.set()
        raise MemoryError("helper out of memory")

    def caller(control, n_units):  # does the rest
        mine = 0
        while control[0] < n_units:
            control[0] += 1
            control[1] += 1
            mine += 1
        return mine

    job = worksharing.post(failing, (control, n))
    assert claimed.wait(10.0)
    with pytest.raises(RuntimeError, match="helper thread failed") as info:
        worksharing.join(job, caller, (control, n), control, n)
    assert isinstance(info.value.__cause__, MemoryError)


def test_back_off_when_the_helper_gets_no_core(helper_on):
    n = 64

    def caller(control, n_units):  # takes every unit before the helper can start
        control[0] = control[1] = n_units
        return n_units

    def one_pass():
        control = worksharing.new_control()
        job = worksharing.post(caller, (control, n))
        worksharing.join(job, caller, (control, n), control, n)
        if job is not None:
            assert job.done.wait(10.0)  # the helper ran it after all (nothing left), the queue is empty again
        return job is not None

    # a pass the helper could not share makes the next 4 run alone, the next miss 8, ...
    assert [one_pass() for _ in range(6)] == [True, False, False, False, False, True]
    assert [one_pass() for _ in range(9)] == [False] * 8 + [True]
    worksharing.set_enabled(True)  # resets the back-off
    assert one_pass()


@numba.njit(nogil=True)
def _gated_copy(control, n_units, src, dst):
    done = 0
    if not worksharing.wait_open(control):
        return done
    while True:
        u = worksharing.claim(control, n_units)
        if u < 0:
            break
        dst[u] = src[u] + 1
        worksharing.finished(control)
        done += 1
    return done


@numba.njit(nogil=True)
def _fill_and_open(src, control):
    for i in range(src.shape[0]):
        src[i] = 3 * i
    worksharing.open_gate(control)


def test_a_gated_pass_waits_for_its_inputs(helper_on):
    n = 50_000
    src = np.zeros(n, np.int64)
    dst = np.zeros(n, np.int64)
    control = worksharing.new_control(gated=True)
    job = worksharing.post(_gated_copy, (control, n, src, dst))  # posted before its input exists
    time.sleep(0.001)  # the helper is at the gate, spinning
    assert control[0] == 0
    _fill_and_open(src, control)
    worksharing.join(job, _gated_copy, (control, n, src, dst), control, n)
    np.testing.assert_array_equal(dst, 3 * np.arange(n) + 1)
    # a gate that stays closed: the waiting thread gives up (after ~2 ms) and does nothing
    closed = worksharing.new_control(gated=True)
    t0 = time.perf_counter()
    assert _gated_copy(closed, 10, src, dst) == 0 and closed[0] == 0
    assert time.perf_counter() - t0 < 5.0


# ---------------------------------------------------------------------------------------------------- one helper
def _helper_threads():
    return [t for t in threading.enumerate() if t.name == "levstereo-helper"]


def _wait_until_the_helper_is_idle():
    deadline = time.monotonic() + 5.0
    while worksharing._queue is not None and worksharing._queue.qsize() and time.monotonic() < deadline:
        time.sleep(1e-3)


def _first_waits_for_second(record, patience_s=5.0):
    """Two calls for run_concurrently: the caller takes the first, which waits until the second has started on
    another thread (the helper) — or gives up after ``patience_s``, when the caller then runs the second."""
    started = threading.Event()

    def first():
        record.append(("first", threading.current_thread()))
        started.wait(patience_s)

    def second():
        record.append(("second", threading.current_thread()))
        started.set()

    return [first, second]


def test_one_helper_thread_serves_both_levels(helper_on):
    _wait_until_the_helper_is_idle()
    record = []
    run_concurrently(_first_waits_for_second(record))
    job = worksharing.post(lambda: record.append(("pass", threading.current_thread())), ())
    assert job is not None and job.done.wait(5.0)
    threads = dict(record)
    helpers = _helper_threads()
    assert len(helpers) == 1  # one helper per process, whichever API started it
    assert threads["first"] is threading.current_thread()
    assert threads["second"] is helpers[0] and threads["pass"] is helpers[0]


def test_the_switch_turns_the_helper_off_for_both_levels():
    before = worksharing.enabled()
    worksharing.set_enabled(False)
    try:
        assert not worksharing.enabled()
        record = []
        run_concurrently(_first_waits_for_second(record, patience_s=0.2))  # a helper would take the second
        assert [name for name, _ in record] == ["first", "second"]
        assert all(thread is threading.current_thread() for _, thread in record)
        assert worksharing.post(lambda: None, ()) is None
        control = worksharing.new_control()
        marks = np.zeros(20, np.int32)
        worksharing.run_pass(_mark_units, (control, 20, marks), control, 20)  # the caller alone does every unit
        assert (marks == 1).all() and control[1] == 20
    finally:
        worksharing.set_enabled(before)


def test_no_helper_where_the_process_may_use_one_core():
    script = textwrap.dedent("""
        import os, threading
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        from levstereo_core import worksharing
        assert not worksharing.enabled()
        ran_on = []
        worksharing.run_concurrently([lambda: ran_on.append(threading.current_thread()) for _ in range(3)])
        assert ran_on == [threading.current_thread()] * 3, ran_on
        assert worksharing.post(lambda: None, ()) is None
        assert not any(t.name == "levstereo-helper" for t in threading.enumerate())
        print("one core: no helper")
    """)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-c", script], cwd=root, env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "one core: no helper"


def test_a_forked_child_starts_its_own_helper_for_both_levels(helper_on):
    run_concurrently(_first_waits_for_second([]))  # the parent's helper exists at the fork
    assert len(_helper_threads()) == 1
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: report, then leave without running pytest's teardown
        verdict = "child failed"
        try:
            os.close(read_end)
            record = []
            run_concurrently(_first_waits_for_second(record))
            job = worksharing.post(lambda: record.append(("pass", threading.current_thread())), ())
            served = job is not None and job.done.wait(5.0)
            threads, helpers = dict(record), _helper_threads()
            verdict = repr((served, len(helpers), threads["first"] is threading.current_thread(),
                            bool(helpers) and threads["second"] is helpers[0],
                            bool(helpers) and threads.get("pass") is helpers[0]))
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            verdict = f"child raised {exc!r}"
        finally:
            os.write(write_end, verdict.encode())
            os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end) as pipe:
        verdict = pipe.read()
    os.waitpid(pid, 0)
    # served, one helper in the child, the caller ran the first call, the child's helper the second and the pass
    assert verdict == repr((True, 1, True, True, True))
