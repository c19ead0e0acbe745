"""Work sharing between the calling thread and one helper thread, for the memory-bound hallucination passes.

A *shared pass* is a ``@kernel`` whose first two arguments are a control array (:func:`new_control`) and the
number of work units; it loops ``u = claim(control, n_units)`` until ``u < 0``, does unit ``u`` and calls
``finished(control)``. :func:`post` hands the same call to the helper thread and :func:`join` runs it on the
calling thread too, so whichever thread is free takes the next unit (an atomic fetch-add):

* with a free core both threads work — the merges, the min/max pass and the channel sweeps are memory-bound,
  and a second core doubles the bandwidth available to them;
* on a busy machine, where the helper does not get a core in time, the caller simply does every unit itself.
  It never waits for a thread that has not started (an OpenMP ``prange`` region waits at its barrier for every
  team thread: measured medians of 9–12 ms instead of 0.5 ms with another process on the second core); it only
  waits for a unit the helper is in the middle of (tens of microseconds);
* results never depend on which thread ran a unit: units write disjoint outputs, and the only reductions are
  exact (integer counts, min/max).

Between :func:`post` and :func:`join` the caller may do independent work (VSH extracts the hints while the
helper starts on the value range). A pass may even be posted before its inputs exist (a *gated* control): the
helper moves on to it without going back to sleep and waits, spinning briefly, until the caller opens the gate
from the kernel that writes the inputs. The helper is one daemon thread per process (re-created after a fork), used
only when the machine has two or more cores and :func:`set_enabled` has not turned it off.
"""
from __future__ import annotations

import os
import queue
import threading
import time

import numpy as np

from levstereo_core.hallucination._intrinsics import fetch_add
from levstereo_core.jit import kernel

__all__ = ["claim", "enabled", "finished", "join", "new_control", "open_gate", "post", "run", "set_enabled",
           "wait_open"]


@kernel
def claim(control, n_units):
    """The next unclaimed unit of a shared pass, or −1 when all are taken."""
    unit = fetch_add(control, 0, 1)
    return unit if unit < n_units else -1


@kernel
def finished(control):
    """Count one finished unit."""
    fetch_add(control, 1, 1)


_GATE_SPINS = 1 << 17  # ~2 ms of atomic reads: longer than a caller takes to prepare a pass


@kernel
def wait_open(control):
    """For a pass posted before its inputs are ready: spin until the caller opens the gate (:func:`open_gate`);
    False if it stays closed too long (the caller was held up: then the helper leaves the pass to it)."""
    for _ in range(_GATE_SPINS):
        if fetch_add(control, 2, 0) != 0:
            return True
    return False


@kernel
def open_gate(control):
    """Let the threads waiting in :func:`wait_open` start (the writes before it are visible to them)."""
    fetch_add(control, 2, 1)


def new_control(gated: bool = False) -> np.ndarray:
    """A fresh control array for one shared pass: [next unit to claim, units finished, gate open]. A ``gated``
    pass may be posted before its inputs are written; its kernel starts with :func:`wait_open`."""
    return np.array([0, 0, 0 if gated else 1], dtype=np.int64)


# ---------------------------------------------------------------------------------------------- helper thread
class _Job:
    __slots__ = ("kernel", "args", "done", "error")

    def __init__(self, kernel_, args):
        self.kernel = kernel_
        self.args = args
        self.done = threading.Event()
        self.error: BaseException | None = None


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))  # the cores this process may run on, not the machine's
    except (AttributeError, OSError):
        return os.cpu_count() or 1


_enabled = _cores() >= 2
_lock = threading.Lock()
_queue: queue.SimpleQueue | None = None
_MAX_PENDING = 2  # jobs waiting for a starved helper hold their arrays; beyond this the caller works alone
# Learning from the passes large enough to tell: if the helper took no unit (it did not get a core in time) or
# the caller had to wait long for a unit it was in the middle of (it lost its core), the next passes run on the
# calling thread alone — 4 of them, doubling up to 256 while it keeps happening — so that an oversubscribed
# machine costs at most a stall every few hundred passes; a pass the helper shares well clears the back-off.
_LEARN_MIN_UNITS = 8
_STALL_S = 1e-3
_MAX_BACKOFF = 256
_backoff = 0
_skip = 0


def set_enabled(value: bool) -> None:
    """Turn the helper thread on or off for this process (off = every pass runs on the calling thread)."""
    global _enabled, _backoff, _skip
    _enabled = bool(value)
    _backoff = _skip = 0


def enabled() -> bool:
    """Whether shared passes may use the helper thread."""
    return _enabled


def _learn(shared_well: bool) -> None:
    global _backoff, _skip
    if shared_well:
        _backoff = 0
    else:
        _backoff = min(max(2 * _backoff, 4), _MAX_BACKOFF)
        _skip = _backoff


def _work(jobs: queue.SimpleQueue) -> None:
    while True:
        job = jobs.get()
        try:
            job.kernel(*job.args)
        except BaseException as exc:  # handed to the caller, which waits only for a unit in progress
            job.error = exc
        finally:
            job.done.set()
            job.args = None  # release the arrays now, not when the next job arrives


def _jobs() -> queue.SimpleQueue:
    global _queue
    with _lock:
        if _queue is None:
            jobs = queue.SimpleQueue()
            threading.Thread(target=_work, args=(jobs,), name="levstereo-hallucination-helper", daemon=True).start()
            _queue = jobs
        return _queue


def _after_fork_in_child() -> None:
    global _queue, _lock
    _queue = None  # the helper thread does not exist in the child; a new one starts on first use
    _lock = threading.Lock()


os.register_at_fork(after_in_child=_after_fork_in_child)


def post(kernel_, args: tuple):
    """Offer the shared pass ``kernel_(*args)`` to the helper thread; returns a handle for :func:`join` (None when
    the pass will run on the calling thread alone)."""
    global _skip
    if not _enabled:
        return None
    if _skip > 0:
        _skip -= 1
        return None
    jobs = _jobs()
    if jobs.qsize() >= _MAX_PENDING:
        return None
    job = _Job(kernel_, args)
    jobs.put(job)
    return job


def join(job, kernel_, args: tuple, control: np.ndarray, n_units: int) -> None:
    """Run the caller's share of the pass (all of it without a helper), then wait for a unit the helper is still
    working on, if any. The pass kernel returns how many units the calling thread did."""
    mine = kernel_(*args)
    if job is None:
        return
    stalled = False
    if control[1] < n_units:
        for _ in range(2000):  # the helper is finishing its last unit: a short spin usually sees it
            if control[1] >= n_units:
                break
        else:
            t0 = time.perf_counter()
            job.done.wait()
            stalled = time.perf_counter() - t0 > _STALL_S
            if job.error is not None and control[1] < n_units:
                raise RuntimeError("the hallucination helper thread failed in a shared pass") from job.error
    if n_units >= _LEARN_MIN_UNITS:
        _learn(mine < n_units and not stalled)

def run(kernel_, args: tuple, control: np.ndarray, n_units: int) -> None:
    """:func:`post` then :func:`join`: the pass on both threads."""
    join(post(kernel_, args), kernel_, args, control, n_units)
