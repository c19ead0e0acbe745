"""Run a few independent ``nogil`` kernel calls on the calling thread and one helper thread.

Why not ``numba.prange``: an OpenMP region ends at a barrier that waits for every worker thread. On the
2-core machine, with another process busy on the second core, the worker gets the core only now and then and
the barrier (spinning meanwhile) made the prange kernels 1.5–3× slower than the same work on one thread.
Here the calling thread claims calls one by one and runs every call the helper has not started yet, so a
busy helper costs nothing: the result is never much later than running the calls in turn, and with a free
second core the calls overlap.

The calls must be independent (they may run in any order, two at a time) and should release the GIL
(``levstereo_core.jit.kernel`` is ``nogil``). Order them largest first: the calling thread takes the first.
"""
from __future__ import annotations

import os
import queue
import threading
from typing import Callable, Sequence


class _Job:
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

    def help(self) -> None:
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


class _Helper:
    """One daemon thread that helps with offered jobs (a job finished meanwhile costs it one claim)."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[_Job] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._serve, name="levstereo-kernel-helper", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            self._jobs.get().help()

    def offer(self, job: _Job) -> None:
        self._jobs.put(job)


_helper: _Helper | None = None
_helper_lock = threading.Lock()


def _get_helper() -> _Helper:
    global _helper
    with _helper_lock:
        if _helper is None:
            _helper = _Helper()
        return _helper


def _forget_helper_after_fork() -> None:
    # A forked child has no helper thread; it starts its own on first use (the lock may be held: renew it).
    global _helper, _helper_lock
    _helper = None
    _helper_lock = threading.Lock()


os.register_at_fork(after_in_child=_forget_helper_after_fork)


def run_concurrently(calls: Sequence[Callable[[], object]], *, use_helper: bool = True) -> None:
    """Run ``calls`` (independent, GIL-releasing) on this thread and the helper thread; return when all are
    done. An exception of any call is raised here, after every started call has finished. ``use_helper=False``
    runs them in turn on this thread."""
    if len(calls) == 0:
        return
    job = _Job(calls)
    if len(calls) > 1 and use_helper:
        _get_helper().offer(job)
    job.run()
