"""ClockSync: sensor→ROS offset from packet stamps under simulated delay, jitter, drift, resets and clock steps."""
from __future__ import annotations

import numpy as np
import pytest

from levstereo_core.events import Events
from levstereo_core.events.timesync import ClockSync, TimeSyncConfig

OFFSET = 1_700_000_000_000_000_000  # sensor clock starts near 0, host clock near 2023 (ns since epoch)
MS = 1_000_000


def simulate(rng, n, *, period=MS, t0=14_000 * MS, drift_ppm=0.0, min_delay=300_000, mean_jitter=2 * MS,
             spike_every=0):
    """Sensor times of n packets and their stamps = offset + sensor*(1+drift) + min_delay + Exp(jitter)."""
    sensor = t0 + period * np.arange(n, dtype=np.int64)
    delay = min_delay + rng.exponential(mean_jitter, n).astype(np.int64)
    if spike_every:
        delay[::spike_every] += 80 * MS  # host stalls
    stamps = OFFSET + sensor + np.rint((sensor - t0) * drift_ppm * 1e-6).astype(np.int64) + delay
    return sensor, stamps


def test_offset_is_the_lower_envelope_under_jitter(rng):
    sync = ClockSync()
    sensor, stamps = simulate(rng, 3000, spike_every=97)
    for s, t in zip(stamps, sensor):
        u = sync.observe(int(s), int(t))
        assert u.accepted and not u.reset
    true = OFFSET + 300_000  # offset + minimum delay
    assert 0 <= sync.offset_ns - true < 20_000  # within 20 µs of the lower envelope
    assert abs(sync.drift_ppm) < 20.0
    t = int(sensor[-1])
    assert abs(sync.to_ros(t) - (t + true)) < 20_000
    assert sync.stats.accepted == 3000 and sync.stats.rejected == 0


def test_the_fit_is_redone_only_when_a_bucket_changes(rng):
    """A sample that does not lower its bucket's minimum leaves the buckets, and so the fit, as they were: the
    estimate is the same sample for sample as with a refit after every sample (the ingest thread's per-packet cost)."""
    sensor, stamps = simulate(rng, 3000, drift_ppm=50.0, spike_every=97)
    lazy, eager = ClockSync(), ClockSync()
    fits = {"lazy": 0}
    lazy_fit = lazy._fit

    def counted():
        fits["lazy"] += 1
        lazy_fit()

    lazy._fit = counted
    for s, t in zip(stamps, sensor):
        a = lazy.observe(int(s), int(t))
        b = eager.observe(int(s), int(t))
        eager._fit()  # the old behaviour: a refit after every accepted sample
        assert (a.accepted, a.offset_ns) == (b.accepted, b.offset_ns)
        assert (lazy.offset_at(int(t)), lazy.drift_ppm) == (eager.offset_at(int(t)), eager.drift_ppm)
    assert fits["lazy"] < len(sensor) / 10


def test_drift_is_tracked(rng):
    sync = ClockSync(TimeSyncConfig(window_ns=2000 * MS, buckets=8))
    sensor, stamps = simulate(rng, 6000, drift_ppm=100.0, mean_jitter=MS)
    for s, t in zip(stamps, sensor):
        sync.observe(int(s), int(t))
    assert abs(sync.drift_ppm - 100.0) < 5.0
    t_end = int(sensor[-1])
    truth = OFFSET + 300_000 + round((t_end - sensor[0]) * 100e-6)
    assert abs(sync.offset_at(t_end) - truth) < 10_000
    # a window minimum without the drift fit would lag by up to 100 ppm x 2 s = 200 µs
    plain = ClockSync(TimeSyncConfig(window_ns=2000 * MS, buckets=2))
    for s, t in zip(stamps, sensor):
        plain.observe(int(s), int(t))
    assert abs(plain.offset_at(t_end) - truth) > abs(sync.offset_at(t_end) - truth)


def test_drift_is_clamped(rng):
    sync = ClockSync(TimeSyncConfig(max_drift_ppm=50.0))
    sensor, stamps = simulate(rng, 4000, drift_ppm=300.0, mean_jitter=100_000)
    for s, t in zip(stamps, sensor):
        sync.observe(int(s), int(t))
    assert sync.drift_ppm == pytest.approx(50.0)


def test_to_ros_and_to_sensor_are_inverse_for_scalars_and_arrays(rng):
    sync = ClockSync()
    sensor, stamps = simulate(rng, 2000, drift_ppm=-40.0)
    for s, t in zip(stamps, sensor):
        sync.observe(int(s), int(t))
    ts = np.array([sensor[0], sensor[-1], sensor[-1] + 10**9], dtype=np.int64)
    ros = sync.to_ros(ts)
    assert ros.dtype == np.int64
    assert np.abs(sync.to_sensor(ros) - ts).max() <= 1
    assert sync.to_ros(int(ts[1])) == int(ros[1])
    assert abs(sync.to_sensor(int(ros[1])) - int(ts[1])) <= 1


def test_shared_offset_for_a_synchronised_stereo_pair(rng):
    sync = ClockSync()
    sensor, stamps_l = simulate(rng, 2000)
    _, stamps_r = simulate(rng, 2000, min_delay=500_000)
    for sl, sr, t in zip(stamps_l, stamps_r, sensor):
        assert sync.observe(int(sl), int(t), "left").accepted
        assert sync.observe(int(sr), int(t) + 3000, "right").accepted
    # one offset: the lower envelope over both cameras (the left camera's smaller delay)
    assert 0 <= sync.offset_ns - (OFFSET + 300_000) < 20_000


def test_reset_of_the_sensor_clock_is_reported_and_relocks(rng):
    sync = ClockSync()
    sensor, stamps = simulate(rng, 1000)
    for s, t in zip(stamps, sensor):
        sync.observe(int(s), int(t))
    # camera restarts: sensor time back to ~0 while host time goes on
    host_now = int(stamps[-1]) + 5 * MS
    u = sync.observe(host_now, 1000)
    assert u.reset and u.relocked and u.accepted
    assert sync.stats.resets == 1
    for k in range(1, 500):
        u = sync.observe(host_now + k * MS + 300_000, 1000 + k * MS)
        assert u.accepted and not u.reset
    assert abs(sync.to_ros(1000 + 499 * MS) - (host_now + 499 * MS)) < 400_000


def test_stereo_reset_second_camera_joins_the_new_epoch():
    sync = ClockSync()
    for k in range(200):
        sync.observe(OFFSET + 5_000 * MS + k * MS, 5_000 * MS + k * MS, "left")
        sync.observe(OFFSET + 5_000 * MS + k * MS, 5_000 * MS + k * MS, "right")
    base = OFFSET + 5_200 * MS
    u = sync.observe(base, 0, "left")
    assert u.reset and u.relocked
    # the right camera still sends a packet of the old epoch: rejected, not a relock
    u = sync.observe(base + MS, 5_200 * MS, "right")
    assert not u.accepted and not u.reset
    # then its clock resets too: reported for it, and it agrees with the new estimate (no second relock)
    u = sync.observe(base + 2 * MS, 2 * MS, "right")
    assert u.reset and u.accepted and not u.relocked
    assert sync.stats.resets == 2 and sync.stats.relocks == 1
    assert sync.to_ros(2 * MS) == base + 2 * MS


def test_host_clock_step_relocks_after_a_run_of_outliers():
    cfg = TimeSyncConfig(relock_after=5)
    sync = ClockSync(cfg)
    for k in range(100):
        sync.observe(OFFSET + k * MS, k * MS)
    step = 3_000 * MS  # NTP steps the host clock by +3 s
    results = [sync.observe(OFFSET + step + k * MS, k * MS) for k in range(100, 106)]
    assert [r.accepted for r in results] == [False] * 4 + [True, True]
    assert results[4].relocked and not results[4].reset
    assert sync.offset_ns == OFFSET + step


def test_single_outlier_is_rejected_and_ignored():
    sync = ClockSync()
    for k in range(50):
        sync.observe(OFFSET + k * MS + 100_000, k * MS)
    u = sync.observe(OFFSET + 50 * MS - 900 * MS, 50 * MS)  # a stamp 0.9 s in the past
    assert not u.accepted
    assert sync.offset_ns == OFFSET + 100_000


def test_observe_packet_uses_the_first_event_time():
    sync = ClockSync()
    ev = Events(x=np.array([1, 2]), y=np.array([0, 0]), t=np.array([7_000, 9_000]), p=np.array([1, 0]))
    u = sync.observe_packet(OFFSET + 8_000, ev)
    assert u.accepted and u.offset_ns == OFFSET + 1_000
    assert sync.observe_packet(OFFSET, Events.empty()) is None


def test_before_any_sample():
    sync = ClockSync()
    assert not sync.is_locked and sync.offset_ns is None
    with pytest.raises(RuntimeError, match="no samples"):
        sync.to_ros(5)


def test_config_validation():
    with pytest.raises(ValueError):
        TimeSyncConfig(buckets=0)
    with pytest.raises(ValueError):
        TimeSyncConfig(reset_threshold_ns=0)


def test_real_evt3_bag_stamps(testbags_dir):
    """On the upstream evt3 recording every packet's stamp lies at or after the mapped time of its first event
    (delays are positive), and within a few ms of it."""
    from rosbags.highlevel import AnyReader

    from levstereo_core.events.codecs import make_decoder
    from levstereo_core.data.msgdefs import typestore

    with AnyReader([testbags_dir / "test_data_evt3_trigger"], default_typestore=typestore()) as reader:
        msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
    dec = make_decoder("evt3", 1280, 720)
    sync = ClockSync()
    pairs = []
    for m in msgs:
        events = dec.decode(m.events, m.time_base)
        stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        if len(events):
            u = sync.observe_packet(stamp, events, "left")
            assert u.accepted and not u.reset
            assert stamp - sync.to_ros(int(events.t[0])) >= 0  # causal: never ahead of the stamp
            pairs.append((stamp, int(events.t[0])))
    residual = np.array([s - sync.to_ros(t) for s, t in pairs])
    assert residual.min() >= 0 and residual.max() < 5 * MS and np.median(residual) < 1 * MS
