"""The representation registry and ``build``: names, channel counts, parameters, input contract, empty input."""
from __future__ import annotations

import numpy as np
import pytest

from levstereo_core import representations as reps
from levstereo_core.events import Events
from levstereo_core.representations import RepresentationInputError, UnknownRepresentationError

H, W = 8, 16  # multiples of 8 so the concentration net runs without padding

EXPECTED_CHANNELS = {
    "histogram": 2, "mdes": 12, "concentration": 1, "voxelgrid": 12,
    "tore": 12, "timesurface": 12, "ergo12": 12, "tencode": 3,
}


def events_from(rows) -> Events:
    """rows of (x, y, t_us, p) -> Events with t in ns."""
    x, y, t, p = zip(*rows) if rows else ((), (), (), ())
    return Events(x=np.array(x), y=np.array(y), t=np.array(t, np.int64) * 1000, p=np.array(p))


def random_window(rng, n=200, height=H, width=W) -> Events:
    t = np.sort(rng.integers(0, 20_000, n)) * 1000 + 5_000_000_000
    return Events(x=rng.integers(0, width, n), y=rng.integers(0, height, n), t=t, p=rng.integers(0, 2, n))


def test_names_and_channels():
    assert reps.names() == list(EXPECTED_CHANNELS)
    for name, c in EXPECTED_CHANNELS.items():
        assert reps.channels(name) == c


@pytest.mark.parametrize("name", list(EXPECTED_CHANNELS))
def test_build_shape_dtype_and_finite(name, rng):
    stack = reps.build(name, random_window(rng), H, W)
    assert stack.shape == (EXPECTED_CHANNELS[name], H, W)
    assert stack.dtype == np.float32
    assert np.isfinite(stack).all()


@pytest.mark.parametrize("name", list(EXPECTED_CHANNELS))
def test_empty_window_is_the_official_empty_stack(name):
    stack = reps.build(name, Events.empty(), H, W)
    assert stack.shape == (EXPECTED_CHANNELS[name], H, W)
    assert stack.dtype == np.float32
    expected = 1.0 if name == "tore" else 0.0  # TORE normalised: all ones (official make_empty_stack)
    assert np.array_equal(stack, np.full_like(stack, expected))


def test_empty_tore_not_normalised_is_the_empty_value():
    stack = reps.build("tore", Events.empty(), H, W, normalize=False)
    assert np.array_equal(stack, np.full_like(stack, np.float32(np.log(500e6 + 1) - np.log(151))))


def test_only_voxelgrid_uses_percentile_range():
    assert [n for n in reps.names() if reps.uses_percentile_range(n)] == ["voxelgrid"]


def test_pad_value_is_zero():
    assert reps.PAD_VALUE == 0.0


def test_unknown_name():
    with pytest.raises(UnknownRepresentationError, match="unknown representation 'voxel'"):
        reps.build("voxel", Events.empty(), H, W)
    with pytest.raises(UnknownRepresentationError):
        reps.channels("nope")


def test_params_are_config_fields_and_checked(rng):
    ev = random_window(rng)
    raw = reps.build("histogram", ev, H, W, normalize=False)
    assert raw.max() > 1  # counts, not scaled
    assert reps.build("mdes", ev, H, W, stack_size=10).shape == (10, H, W)
    assert reps.build("tore", ev, H, W, depth=3).shape == (6, H, W)
    assert reps.build("timesurface", ev, H, W, instants=4).shape == (8, H, W)
    assert reps.build("voxelgrid", ev, H, W, bins=5).shape == (5, H, W)
    with pytest.raises(RepresentationInputError, match="unknown HistogramConfig field"):
        reps.build("histogram", ev, H, W, normalise=True)
    with pytest.raises(RepresentationInputError, match="expected a bool"):
        reps.build("tencode", ev, H, W, normalize="maybe")
    with pytest.raises(RepresentationInputError, match="depth"):
        reps.build("tore", ev, H, W, depth=0)


def test_config_object_is_accepted(rng):
    ev = random_window(rng)
    cfg = reps.make_config("voxelgrid", normalize=True)
    assert type(cfg) is reps.config_type("voxelgrid")
    assert np.array_equal(reps.build("voxelgrid", ev, H, W, config=cfg), reps.build("voxelgrid", ev, H, W, normalize=True))
    with pytest.raises(RepresentationInputError, match="must be a VoxelGridConfig"):
        reps.build("voxelgrid", ev, H, W, config=reps.make_config("tore"))
    with pytest.raises(RepresentationInputError, match="not both"):
        reps.build("voxelgrid", ev, H, W, config=cfg, bins=3)


@pytest.mark.parametrize("name", list(EXPECTED_CHANNELS))
def test_unsorted_window_is_rejected(name):
    ev = events_from([(0, 0, 10, 1), (1, 1, 5, 0), (2, 2, 20, 1)])
    with pytest.raises(RepresentationInputError, match=r"time decreases at 1 places \(first between index 0 and 1"):
        reps.build(name, ev, H, W)


@pytest.mark.parametrize("name", list(EXPECTED_CHANNELS))
def test_events_outside_the_sensor_are_rejected(name):
    ev = events_from([(0, 0, 10, 1), (W, 1, 11, 0), (3, H + 2, 12, 1)])
    with pytest.raises(RepresentationInputError, match=r"2 events lie outside the 16x8 sensor \(first at index 1: x=16"):
        reps.build(name, ev, H, W)
    # Dropping them first (as the official rectification does) is the documented remedy.
    assert reps.build(name, ev.inside(W, H), H, W).shape[1:] == (H, W)


def test_bad_polarity_and_bad_size_are_rejected():
    ev = Events(x=np.array([1]), y=np.array([1]), t=np.array([5]), p=np.array([2], np.int8))
    with pytest.raises(RepresentationInputError, match="polarity outside"):
        reps.build("histogram", ev, H, W)
    with pytest.raises(RepresentationInputError, match="sensor size must be positive"):
        reps.build("histogram", Events.empty(), 0, W)
    with pytest.raises(RepresentationInputError, match="expected a levstereo_core.events.Events"):
        reps.build("histogram", np.zeros((3, 4)), H, W)


@pytest.mark.parametrize("name", [n for n in EXPECTED_CHANNELS if n != "concentration"])
def test_single_event_is_finite_and_local(name):
    ev = events_from([(5, 3, 1234, 1)])
    stack = reps.build(name, ev, H, W)
    assert np.isfinite(stack).all()
    # Only the event pixel differs from the value at a far pixel, except for TORE / time surface where the
    # whole image carries "no event" values; the event pixel always differs somewhere.
    assert np.any(stack[:, 3, 5] != stack[:, 0, 0])


def test_zeroed_scratch_is_cleared_after_an_error():
    from levstereo_core.representations._common import zeroed_scratch

    with zeroed_scratch("test.flags", 10, np.uint8) as buf:
        assert not buf.any()
    with pytest.raises(RuntimeError):
        with zeroed_scratch("test.flags", 10, np.uint8) as buf:
            buf[3] = 7  # a kernel that failed half-way
            raise RuntimeError("boom")
    with zeroed_scratch("test.flags", 4, np.uint8) as small:
        assert not small.any()
        small[1] = 1  # violates the contract on purpose: only a failure triggers the clearing
    with zeroed_scratch("test.flags", 20, np.uint8) as bigger:  # a bigger request gets a fresh, zeroed buffer
        assert not bigger.any()


def test_concurrent_builds_do_not_share_scratch(rng):
    import threading

    windows = [random_window(rng, 3000) for _ in range(4)]
    expected = {(name, i): reps.build(name, ev, H, W) for name in ("ergo12", "tore") for i, ev in enumerate(windows)}
    results = {}

    def work(i):
        for _ in range(3):
            for name in ("ergo12", "tore"):
                results[(name, i)] = reps.build(name, windows[i], H, W)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert all(np.array_equal(results[key], expected[key]) for key in expected)
