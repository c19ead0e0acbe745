"""Sensor time → ROS (host) time for an event stream, or for a hardware-synchronised stereo pair.

Decoders return *sensor* time (``levstereo_core.events.codecs``): ``time_base + dt`` for mono, the camera's own
microsecond counter for evt3. The only link to host time is each packet's ``header.stamp``, which the driver
sets when the packet's first data reached the host, so

    header.stamp = sensor_time_of_first_event + offset + delay,     delay >= 0, jittery.

Policy (:class:`ClockSync`):

1. Pair every packet's ``header.stamp`` with the sensor time of its **first** event
   (:meth:`ClockSync.observe_packet`; or :meth:`ClockSync.observe` with any pair you choose) and form the
   sample ``stamp − sensor_time``.
2. Delays are positive, so the best offset estimate is the **lower envelope** of the samples: the samples
   of the last ``window_ns`` of host time are kept as ``buckets`` per-bucket minima. With three or more complete
   buckets a least-squares line through their minima estimates the clock drift (clamped to ``max_drift_ppm``),
   and the line is lowered to pass through the lowest minimum; before that, the offset is the window minimum.
   Old buckets leave the window, so the estimate follows slow drift and recovers from a one-off low sample.
3. ``to_ros(t) = t + offset(t)`` and its inverse ``to_sensor`` (scalars or int64 arrays, exact integer
   arithmetic around a reference point, floats only for the small drift term).
4. **Outliers**: a sample further than ``outlier_threshold_ns`` from the current estimate is rejected (a stall
   of the host, or the other camera of a pair still on its old clock). If one source keeps producing
   inconsistent samples ``relock_after`` times in a row, the estimate restarts from its samples (the host clock
   was stepped, e.g. by NTP) — reported as ``relocked``.
5. **Resets**: a source whose sensor time goes back by more than ``reset_threshold_ns`` (camera restarted, bag
   looped) is reported with ``reset=True`` so the caller resets that camera's
   :class:`~levstereo_core.events.history.EventHistory`. Its sample restarts the estimate unless it already agrees
   with it (the other camera of a synchronised pair reset first).

One :class:`ClockSync` serves a hardware-synchronised stereo pair: both cameras run on one sensor clock, so
feed both streams' packets to the same object (``source="left"``/``"right"``) and use one offset for both.
Unsynchronised cameras need one object each. Methods are thread-safe (one lock), so the two ingest callbacks
may run in different threads.

Recommended use in a node: keep each history in sensor time (no per-event conversion and no re-timing when
the estimate moves) and convert the request time once: ``t_d_sensor = sync.to_sensor(t_d_ros)``.
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from levstereo_core.config import ConfigError, param


@dataclass(frozen=True)
class TimeSyncConfig:
    """How :class:`ClockSync` estimates the sensor→host offset."""

    window_ns: int = param(2_000_000_000, "host-time span of the offset samples kept (ns)")
    buckets: int = param(8, "the window is kept as this many per-bucket minima (drift is fitted through them)")
    max_drift_ppm: float = param(500.0, "clamp on the fitted sensor-vs-host clock drift (parts per million)")
    outlier_threshold_ns: int = param(200_000_000, "samples further than this from the estimate are rejected (ns)")
    relock_after: int = param(20, "consecutive rejected samples of one source after which the estimate restarts")
    reset_threshold_ns: int = param(1_000_000_000, "sensor time going back by more than this is a reset (ns)")

    def __post_init__(self) -> None:
        if self.window_ns <= 0 or self.buckets < 1 or self.window_ns < self.buckets:
            raise ConfigError(f"need window_ns > 0 and 1 <= buckets <= window_ns, got {self.window_ns}, {self.buckets}")
        if self.max_drift_ppm < 0 or self.outlier_threshold_ns <= 0 or self.relock_after < 1:
            raise ConfigError("max_drift_ppm >= 0, outlier_threshold_ns > 0 and relock_after >= 1 are required")
        if self.reset_threshold_ns <= 0:
            raise ConfigError(f"reset_threshold_ns must be positive, got {self.reset_threshold_ns}")


@dataclass(frozen=True)
class SyncUpdate:
    """What one observation did.

    Attributes:
        accepted: the sample entered the estimate.
        reset: this source's sensor time went back by more than ``reset_threshold_ns``: reset its history.
        relocked: the estimate was restarted from this sample (reset, or a run of inconsistent samples).
        offset_ns: the offset estimate at this sample's sensor time after the update (None if none yet).
    """

    accepted: bool
    reset: bool
    relocked: bool
    offset_ns: int | None


@dataclass
class TimeSyncStats:
    observations: int = 0
    accepted: int = 0
    rejected: int = 0
    resets: int = 0
    relocks: int = 0


class ClockSync:
    """Offset estimator between one sensor clock and host (ROS) time (see the module docstring)."""

    def __init__(self, config: TimeSyncConfig | None = None):
        self.config = config or TimeSyncConfig()
        self.stats = TimeSyncStats()
        self._lock = threading.Lock()
        self._bucket_ns = self.config.window_ns // self.config.buckets
        self._clear()
        self._last_sensor: dict[str, int] = {}
        self._streak: dict[str, int] = {}

    # ------------------------------------------------------------------------------------------ state
    def _clear(self) -> None:
        self._buckets: deque[list] = deque()  # [host bucket key, min offset (rel), sensor time at min (rel)]
        self._ref_offset: int | None = None  # integer reference point: offsets and sensor times are relative
        self._ref_sensor = 0
        self._a = 0.0  # fitted offset at _ref_sensor, relative to _ref_offset
        self._b = 0.0  # fitted drift (ns of offset per ns of sensor time)

    def reset(self) -> None:
        """Forget every sample and per-source state."""
        with self._lock:
            self._clear()
            self._last_sensor.clear()
            self._streak.clear()

    @property
    def is_locked(self) -> bool:
        """True once at least one sample has been accepted."""
        return self._ref_offset is not None

    @property
    def drift_ppm(self) -> float:
        """The fitted drift of the offset, in ppm of sensor time (0 until three complete buckets exist)."""
        return self._b * 1e6

    @property
    def offset_ns(self) -> int | None:
        """The offset estimate at the newest sample's sensor time (None before the first sample)."""
        with self._lock:
            if self._ref_offset is None:
                return None
            t = max(self._last_sensor.values())
            return self._offset_at(t)

    def offset_at(self, sensor_time_ns: int) -> int:
        """The offset estimate (ns) at ``sensor_time_ns``."""
        with self._lock:
            self._require_lock()
            return self._offset_at(int(sensor_time_ns))

    def _require_lock(self) -> None:
        if self._ref_offset is None:
            raise RuntimeError("ClockSync has no samples yet: call observe() with a packet stamp first")

    def _offset_at(self, t: int) -> int:
        return self._ref_offset + int(round(self._a + self._b * (t - self._ref_sensor)))

    # ------------------------------------------------------------------------------------------ mapping
    def to_ros(self, sensor_time_ns):
        """Host (ROS) time in ns for sensor time(s) ``sensor_time_ns`` (int or int64 array)."""
        with self._lock:
            self._require_lock()
            if np.ndim(sensor_time_ns) == 0:
                t = int(sensor_time_ns)
                return t + self._offset_at(t)
            t = np.asarray(sensor_time_ns, dtype=np.int64)
            rel = t - np.int64(self._ref_sensor)
            drift = np.rint(self._a + self._b * rel.astype(np.float64)).astype(np.int64)
            return t + np.int64(self._ref_offset) + drift

    def to_sensor(self, ros_time_ns):
        """The inverse of :meth:`to_ros` (int or int64 array), exact to within 1 ns."""
        with self._lock:
            self._require_lock()
            scalar = np.ndim(ros_time_ns) == 0
            r = np.asarray(ros_time_ns, dtype=np.int64)
            # r = t + ref_offset + a + b (t - ref_sensor)  =>  t - ref_sensor = (d - a) / (1 + b)
            d = (r - np.int64(self._ref_offset) - np.int64(self._ref_sensor)).astype(np.float64)
            t = np.int64(self._ref_sensor) + np.rint((d - self._a) / (1.0 + self._b)).astype(np.int64)
            return int(t) if scalar else t

    # ------------------------------------------------------------------------------------------ samples
    def observe_packet(self, stamp_ns: int, events, source: str = "") -> SyncUpdate | None:
        """Pair a packet's ``header.stamp`` (ns) with its first event's sensor time; None for an empty packet."""
        if len(events) == 0:
            return None
        return self.observe(stamp_ns, int(events.t[0]), source)

    def observe(self, stamp_ns: int, sensor_time_ns: int, source: str = "") -> SyncUpdate:
        """Add one (host stamp, sensor time) pair from ``source``; see the module docstring for the rules."""
        stamp = int(stamp_ns)
        sensor = int(sensor_time_ns)
        cfg = self.config
        with self._lock:
            self.stats.observations += 1
            offset = stamp - sensor
            last = self._last_sensor.get(source)
            reset = last is not None and sensor < last - cfg.reset_threshold_ns
            self._last_sensor[source] = sensor if reset or last is None else max(last, sensor)
            consistent = (self._ref_offset is None
                          or abs(offset - self._offset_at(sensor)) <= cfg.outlier_threshold_ns)
            relocked = False
            if reset:
                self.stats.resets += 1
                if not consistent:
                    relocked = True
            elif not consistent:
                streak = self._streak.get(source, 0) + 1
                self._streak[source] = streak
                if streak < cfg.relock_after:
                    self.stats.rejected += 1
                    return SyncUpdate(False, False, False, self._offset_at(sensor))
                relocked = True
            if relocked:
                self.stats.relocks += 1
                self._clear()
                for other in self._last_sensor:
                    self._streak[other] = 0
                # the other sources' sensor times belong to the old clock epoch
                self._last_sensor = {source: sensor}
            self._streak[source] = 0
            self._add(stamp, sensor, offset)
            self.stats.accepted += 1
            return SyncUpdate(True, reset, relocked, self._offset_at(sensor))

    def _add(self, stamp: int, sensor: int, offset: int) -> None:
        if self._ref_offset is None:
            self._ref_offset = offset
            self._ref_sensor = sensor
        rel_o = offset - self._ref_offset
        rel_t = sensor - self._ref_sensor
        key = stamp // self._bucket_ns
        if not self._buckets or key > self._buckets[-1][0]:
            self._buckets.append([key, rel_o, rel_t])
        else:  # same bucket (or a stamp slightly out of order): keep the minimum
            b = self._buckets[-1]
            if rel_o >= b[1]:
                return  # the buckets are unchanged, and so is the fit (a function of them only)
            b[1], b[2] = rel_o, rel_t
        newest = self._buckets[-1][0]
        while self._buckets[0][0] <= newest - self.config.buckets:
            self._buckets.popleft()
        self._fit()

    def _fit(self) -> None:
        o = np.array([b[1] for b in self._buckets], dtype=np.float64)
        t = np.array([b[2] for b in self._buckets], dtype=np.float64)
        slope = 0.0
        # the newest bucket is still filling (its minimum is biased high): fit the drift on complete buckets
        oc, tc = o[:-1], t[:-1]
        if oc.size >= 3 and np.ptp(tc) > 0:
            tc = tc - tc.mean()
            slope = float(np.dot(tc, oc - oc.mean()) / np.dot(tc, tc))
            limit = self.config.max_drift_ppm * 1e-6
            slope = min(max(slope, -limit), limit)
        # the lower support line with that slope: it passes through the lowest minimum
        self._b = slope
        self._a = float(np.min(o - slope * t))
