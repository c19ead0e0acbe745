"""How every levstereo node process starts, spins and stops (one node per process).

``run(NodeClass)`` initialises rclpy with its SIGINT/SIGTERM handlers (both shut the context down), spins the
node in a ``MultiThreadedExecutor`` so that ingest callbacks and request callbacks run in parallel, and on the
way out calls the node's ``close()`` (stop worker threads, write result files) before destroying it. A
configuration error at start-up is logged and gives exit status 2; a clean shutdown gives 0.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

from levstereo_core.config import ConfigError


class Throttle:
    """Lets an action through at most once per ``period_s`` per key (throttled warnings), counting the rest."""

    def __init__(self, period_s: float = 5.0):
        self.period_s = float(period_s)
        self._last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, key: str) -> bool:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is None or now - last >= self.period_s:
                self._last[key] = now
                return True
            self.suppressed[key] = self.suppressed.get(key, 0) + 1
            return False


class Counters:
    """Thread-safe named counters (what /diagnostics reports)."""

    def __init__(self) -> None:
        self._values: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, name: str, amount: int = 1) -> int:
        with self._lock:
            value = self._values.get(name, 0) + int(amount)
            self._values[name] = value
            return value

    def get(self, name: str) -> int:
        with self._lock:
            return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


def run(node_factory: Callable[[], "rclpy.node.Node"], args=None, *, num_threads: int = 4) -> int:
    """Create the node, spin it until SIGINT/SIGTERM (or its ``done`` future completes), close it; the exit status."""
    rclpy.init(args=args)
    node = None
    status = 0
    try:
        try:
            node = node_factory()
        except ConfigError as exc:
            rclpy.logging.get_logger("levstereo").error(f"invalid configuration: {exc}")
            return 2
        executor = MultiThreadedExecutor(num_threads=num_threads)
        executor.add_node(node)
        done = getattr(node, "done", None)  # an rclpy Future a node completes when it is finished (replay)
        try:
            if done is not None:
                executor.spin_until_future_complete(done)
            else:
                executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown(timeout_sec=1.0)
        status = int(getattr(node, "exit_status", 0))
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # a failing close must still let the process exit
                    print(f"[levstereo] error while closing {node.get_name()}: {exc!r}", file=sys.stderr)
                    status = status or 1
            node.destroy_node()
        rclpy.try_shutdown()
    return status
