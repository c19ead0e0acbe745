"""Work sharing between the calling thread and ONE helper thread per process, at two levels.

Why not ``numba.prange`` / OpenMP: a parallel region ends at a barrier that waits for every team thread. On the
2-core machine, with another process busy on the second core, the worker gets the core only now and then and the
barrier (spinning meanwhile) made prange kernels 1.5–3× slower than the same work on one thread (hallucination
passes: medians of 9–12 ms instead of 0.5 ms). Here the calling thread never waits for work the helper has not
started: it does all of it itself, so a busy helper costs nothing, and with a free second core the work overlaps.

* Call level — :func:`run_concurrently`: a few independent ``nogil`` kernel calls (representations, the classical
  backbone's cost blocks and sweeps). Both threads claim whole calls, the caller first (order them largest first).
* Unit level — *shared passes* (the memory-bound hallucination merges, min/max pass and channel sweeps): a
  ``@kernel`` whose first two arguments are a control array (:func:`new_control`) and the number of work units
  loops ``u = claim(control, n_units)`` until ``u < 0``, does unit ``u``, calls ``finished(control)`` and returns
  how many units it did. :func:`post` offers the call to the helper, :func:`join` runs it on the calling thread
  too and waits only for a unit the helper is in the middle of (tens of µs). Between the two the caller may do
  independent work. A *gated* pass may be posted before its inputs exist: its kernel starts with
  :func:`wait_open` (the helper spins briefly instead of going back to sleep) and the caller's kernel that writes
  the inputs ends with :func:`open_gate`.

Results never depend on which thread did what: calls and units write disjoint outputs, and the only reductions
are exact (:func:`fetch_add` counts, integer min/max).

One policy for both levels: the helper is used only where the process may run on two or more cores
(``os.sched_getaffinity``, not the machine's core count) and :func:`set_enabled` has not turned it off; at most
``_MAX_PENDING`` offers wait for it (a starved helper must not pile up work holding its arrays: beyond that the
caller works alone). Shared passes also back off after passes the helper could not share (it got no core in
time, or lost it in the middle of a unit). The helper is a daemon thread started on first use and again in a
forked child (which has no threads but the forking one).
"""
from __future__ import annotations

import os
import queue
import threading
import time
from typing import Callable, Protocol, Sequence

import numpy as np

from levstereo_core._intrinsics import fetch_add
from levstereo_core.jit import kernel

__all__ = ["claim", "enabled", "fetch_add", "finished", "join", "new_control", "open_gate", "post",
           "run_concurrently", "run_pass", "set_enabled", "wait_open"]


# ---------------------------------------------------------------------------------------------- policy
def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))  # the cores this process may run on, not the machine's
    except (AttributeError, OSError):
        return os.cpu_count() or 1


_enabled = _usable_cores() >= 2
_MAX_PENDING = 2


def set_enabled(value: bool) -> None:
    """Turn the helper thread on or off for this process, for both :func:`run_concurrently` and the shared passes
    (off = everything runs on the calling thread). Also clears the shared passes' back-off."""
    global _enabled, _backoff, _skip
    _enabled = bool(value)
    _backoff = _skip = 0


def enabled() -> bool:
    """Whether work may be offered to the helper thread (default: the process may use two or more cores)."""
    return _enabled


# ---------------------------------------------------------------------------------------------- helper thread
class _Task(Protocol):
    def serve(self) -> None:
        """Do the helper's part; never raises (an error is kept for the thread that waits for it)."""


_lock = threading.Lock()
_queue: queue.SimpleQueue[_Task] | None = None


def _serve_forever(tasks: queue.SimpleQueue[_Task]) -> None:
    while True:
        tasks.get().serve()


def _tasks() -> queue.SimpleQueue[_Task]:
    global _queue
    with _lock:
        if _queue is None:
            tasks: queue.SimpleQueue[_Task] = queue.SimpleQueue()
            threading.Thread(target=_serve_forever, args=(tasks,), name="levstereo-helper", daemon=True).start()
            _queue = tasks
        return _queue


def _offer(task: _Task) -> bool:
    """Hand ``task`` to the helper thread; False (nothing handed over) when the policy says no."""
    if not _enabled:
        return False
    tasks = _tasks()
    if tasks.qsize() >= _MAX_PENDING:
        return False
    tasks.put(task)
    return True


def _after_fork_in_child() -> None:
    global _queue, _lock
    _queue = None  # the helper thread does not exist in the child: a new one starts on first use
    _lock = threading.Lock()  # it may have been held by another thread at the fork


os.register_at_fork(after_in_child=_after_fork_in_child)


# ---------------------------------------------------------------------------------------------- call level
class _Calls:
    """The calls of one :func:`run_concurrently`, claimed one at a time by either thread."""

    def __init__(self, calls: Sequence[Callable[[], object]]) -> None:
        self._calls = list(calls)
        self._next = 0
        self._helper_running = 0
        self._helper_error: BaseException | None = None
        self._changed = threading.Condition()

    def _claim(self, by_helper: bool) -> Callable[[], object] | None:
        with self._changed:
            if self._next == len(self._calls):
                return None
            call = self._calls[self._next]
            self._next += 1
            self._helper_running += by_helper
            return call

    def serve(self) -> None:
        """Run unclaimed calls on the helper thread; an error is kept for the calling thread."""
        while (call := self._claim(True)) is not None:
            try:
                call()
            except BaseException as exc:  # noqa: BLE001 - handed to the calling thread, which re-raises it
                self._helper_error = self._helper_error or exc
            finally:
                with self._changed:
                    self._helper_running -= 1
                    self._changed.notify_all()

    def run(self) -> None:
        """Run unclaimed calls on the calling thread, then wait for those the helper took."""
        try:
            while (call := self._claim(False)) is not None:
                call()
        finally:
            with self._changed:
                self._next = len(self._calls)  # after an error: the helper starts nothing more
                while self._helper_running:
                    self._changed.wait()
        if self._helper_error is not None:
            raise self._helper_error


def run_concurrently(calls: Sequence[Callable[[], object]], *, use_helper: bool = True) -> None:
    """Run ``calls`` (independent, GIL-releasing; largest first) on this thread and the helper thread; return
    when all are done. An exception of any call is raised here, after every started call has finished (none
    starts afterwards). ``use_helper=False``, or a helper the policy rules out (:func:`enabled`), runs them in
    turn on this thread."""
    if len(calls) == 0:
        return
    job = _Calls(calls)
    if len(calls) > 1 and use_helper:
        _offer(job)
    job.run()


# ---------------------------------------------------------------------------------------------- unit level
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
    """A fresh control array for one shared pass, int64 (3,): [next unit to claim, units finished, gate open].
    A ``gated`` pass may be posted before its inputs are written; its kernel starts with :func:`wait_open`."""
    return np.array([0, 0, 0 if gated else 1], dtype=np.int64)


class _Pass:
    """A shared pass offered to the helper: ``kernel(*args)`` once; ``done`` is set when the helper is through."""

    __slots__ = ("kernel", "args", "done", "error")

    def __init__(self, kernel_, args: tuple) -> None:
        self.kernel = kernel_
        self.args = args
        self.done = threading.Event()
        self.error: BaseException | None = None

    def serve(self) -> None:
        try:
            self.kernel(*self.args)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller, which waits only for a unit in progress
            self.error = exc
        finally:
            self.done.set()
            self.args = None  # release the arrays now, not when the next task arrives


# Learning from the passes large enough to tell: if the helper took no unit (it did not get a core in time) or
# the caller had to wait long for a unit it was in the middle of (it lost its core), the next passes run on the
# calling thread alone — 4 of them, doubling up to 256 while it keeps happening — so that an oversubscribed
# machine costs at most a stall every few hundred passes; a pass the helper shares well clears the back-off.
# (run_concurrently needs none: its calls are few and the caller never waits for one that has not started.)
_LEARN_MIN_UNITS = 8
_STALL_S = 1e-3
_MAX_BACKOFF = 256
_backoff = 0
_skip = 0


def _learn(shared_well: bool) -> None:
    global _backoff, _skip
    if shared_well:
        _backoff = 0
    else:
        _backoff = min(max(2 * _backoff, 4), _MAX_BACKOFF)
        _skip = _backoff


def post(kernel_, args: tuple) -> _Pass | None:
    """Offer the shared pass ``kernel_(*args)`` to the helper thread; returns the handle for :func:`join` (None
    when the pass will run on the calling thread alone: helper off, backing off, or too much pending)."""
    global _skip
    if not _enabled:
        return None
    if _skip > 0:
        _skip -= 1
        return None
    job = _Pass(kernel_, args)
    return job if _offer(job) else None


def join(job: _Pass | None, kernel_, args: tuple, control: np.ndarray, n_units: int) -> None:
    """Run the caller's share of the pass (all of it without a helper), then wait for a unit the helper is still
    working on, if any. The pass kernel returns how many units the calling thread did. Raises RuntimeError
    (from the helper's error) if the helper failed and left units unfinished."""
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
                raise RuntimeError("the worksharing helper thread failed in a shared pass") from job.error
    if n_units >= _LEARN_MIN_UNITS:
        _learn(mine < n_units and not stalled)


def run_pass(kernel_, args: tuple, control: np.ndarray, n_units: int) -> None:
    """:func:`post` then :func:`join`: the shared pass on both threads, nothing in between."""
    join(post(kernel_, args), kernel_, args, control, n_units)
