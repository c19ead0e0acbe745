"""Work sharing of the hallucination passes (levstereo_core.hallucination._share): every unit claimed exactly once
from two threads, results independent of which thread ran which unit, no waiting for a helper that is busy,
a failing helper reported, and the back-off on a machine where the helper does not get a core."""
from __future__ import annotations

import threading
import time

import numba
import numpy as np
import pytest

from levstereo_core.events import Events
from levstereo_core.hallucination import BTHConfig, _share, bth, vsh
from levstereo_core.hallucination._intrinsics import fetch_add


@numba.njit(nogil=True)
def _mark_units(control, n_units, marks):
    done = 0
    while True:
        u = _share.claim(control, n_units)
        if u < 0:
            break
        marks[u] += 1
        _share.finished(control)
        done += 1
    return done


@numba.njit(nogil=True)
def _add_many(counter, n):
    for _ in range(n):
        fetch_add(counter, 0, 1)


@pytest.fixture
def helper_on():
    before = _share.enabled()
    _share.set_enabled(True)
    yield
    _share.set_enabled(before)


def test_fetch_add_is_atomic_and_every_unit_is_claimed_once():
    counter = np.zeros(1, np.int64)
    threads = [threading.Thread(target=_add_many, args=(counter, 2_000_000)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counter[0] == 4_000_000  # a plain += from two threads loses increments
    n = 3_000_000
    control, marks = _share.new_control(), np.zeros(n, np.int32)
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
    real_join = _share.join
    record = []

    def join(job, kernel_, args, control, n_units):
        if job is not None:
            deadline = time.monotonic() + 2.0
            while control[0] == 0 and time.monotonic() < deadline:
                time.sleep(1e-4)
        before = int(control[0])
        real_join(job, kernel_, args, control, n_units)
        record.append((kernel_.__name__, max(n_units - before, 0), n_units))

    monkeypatch.setattr(_share, "join", join)
    monkeypatch.setattr(_share, "_learn", lambda shared_well: None)
    return record


def test_shared_passes_give_the_single_thread_results(rng, monkeypatch, helper_on):
    left, right, hints = _streams(rng)
    cfg = BTHConfig(parallel_merge=True)
    stacks = rng.uniform(-1, 1, (2, 12, 240, 320)).astype(np.float32)
    _share.set_enabled(False)
    ref_bth = bth(left, right, hints, t_z=0, config=cfg, rng=np.random.default_rng(3))
    ref_vsh = vsh(stacks[0], stacks[1], hints, rng=np.random.default_rng(3))
    _share.set_enabled(True)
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
    _share.set_enabled(False)
    ref_bth = bth(left, right, hints, t_z=0, config=cfg, rng=np.random.default_rng(4))
    ref_vsh = vsh(stacks[0], stacks[1], hints, rng=np.random.default_rng(4))
    _share.set_enabled(True)
    release = threading.Event()
    blocker = _share.post(lambda: release.wait(20.0), ())  # the helper is stuck in another job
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
    control = _share.new_control()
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

    job = _share.post(failing, (control, n))
    assert claimed.wait(10.0)
    with pytest.raises(RuntimeError, match="helper thread failed") as info:
        _share.join(job, caller, (control, n), control, n)
    assert isinstance(info.value.__cause__, MemoryError)


def test_back_off_when_the_helper_gets_no_core(helper_on):
    n = 64

    def caller(control, n_units):  # takes every unit before the helper can start
        control[0] = control[1] = n_units
        return n_units

    def one_pass():
        control = _share.new_control()
        job = _share.post(caller, (control, n))
        _share.join(job, caller, (control, n), control, n)
        if job is not None:
            assert job.done.wait(10.0)  # the helper ran it after all (nothing left), the queue is empty again
        return job is not None

    # a pass the helper could not share makes the next 4 run alone, the next miss 8, ...
    assert [one_pass() for _ in range(6)] == [True, False, False, False, False, True]
    assert [one_pass() for _ in range(9)] == [False] * 8 + [True]
    _share.set_enabled(True)  # resets the back-off
    assert one_pass()


@numba.njit(nogil=True)
def _gated_copy(control, n_units, src, dst):
    done = 0
    if not _share.wait_open(control):
        return done
    while True:
        u = _share.claim(control, n_units)
        if u < 0:
            break
        dst[u] = src[u] + 1
        _share.finished(control)
        done += 1
    return done


@numba.njit(nogil=True)
def _fill_and_open(src, control):
    for i in range(src.shape[0]):
        src[i] = 3 * i
    _share.open_gate(control)


def test_a_gated_pass_waits_for_its_inputs(helper_on):
    n = 50_000
    src = np.zeros(n, np.int64)
    dst = np.zeros(n, np.int64)
    control = _share.new_control(gated=True)
    job = _share.post(_gated_copy, (control, n, src, dst))  # posted before its input exists
    time.sleep(0.001)  # the helper is at the gate, spinning
    assert control[0] == 0
    _fill_and_open(src, control)
    _share.join(job, _gated_copy, (control, n, src, dst), control, n)
    np.testing.assert_array_equal(dst, 3 * np.arange(n) + 1)
    # a gate that stays closed: the waiting thread gives up (after ~2 ms) and does nothing
    closed = _share.new_control(gated=True)
    t0 = time.perf_counter()
    assert _gated_copy(closed, 10, src, dst) == 0 and closed[0] == 0
    assert time.perf_counter() - t0 < 5.0


def test_pool_fields_share_one_buffer_and_are_never_reused_while_alive():
    from levstereo_core.hallucination._pool import BufferPool

    pool = BufferPool(max_buffers=4)
    dtypes = (np.uint16, np.uint16, np.int64, np.int8)
    x, y, t, p = pool.fields(300_000, dtypes)  # 3.9 MB: pooled
    assert [a.dtype for a in (x, y, t, p)] == [np.dtype(d) for d in dtypes]
    assert all(a.shape == (300_000,) and a.flags.c_contiguous and a.flags.aligned for a in (x, y, t, p))
    assert t.base is x.base is p.base  # one buffer
    spans = sorted((a.ctypes.data, a.ctypes.data + a.nbytes) for a in (x, y, t, p))
    assert all(end <= start for (_, end), (start, _) in zip(spans, spans[1:]))  # disjoint
    t[:] = 7
    del x, y, p  # t alone keeps the buffer
    x2, y2, t2, p2 = pool.fields(300_000, dtypes)
    assert not np.shares_memory(t, t2) and (t == 7).all()
    first = id(t.base)  # (an id, not a reference: a reference would keep the buffer in use)
    del t
    again = pool.fields(300_000, dtypes)  # the first buffer is free again: reused
    assert id(again[2].base) == first
    small = pool.fields(10, dtypes)  # small batches come from the heap
    assert small[0].base is None
