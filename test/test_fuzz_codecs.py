"""Fuzzing the mono and evt3 decoders: any payload, any sensor size, strict or not, decode or decode_until.

Properties (see levstereo_core.bench.fuzz for the shared checker): nothing but :class:`CodecError` (strict:
:class:`MalformedPayloadError`) is raised, with a message; decoded events lie inside the sensor with valid dtypes
and polarities; the counters add up (every complete word is an event or a counted drop); each case is fast.
"""
from __future__ import annotations

import array

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from levstereo_core.codecs import CodecError, MalformedPayloadError, make_decoder, make_encoder
from levstereo_core.events import Events

# ---------------------------------------------------------------------------------------------- regressions


def test_non_contiguous_memoryview_and_ragged_lists_are_clear_codec_errors():
    dec = make_decoder("mono", 100, 100)
    word = (np.uint64(5) << np.uint64(32)) | (np.uint64(7) << np.uint64(48)) | np.uint64(42)
    doubled = np.repeat(np.frombuffer(np.array([word], "<u8").tobytes(), np.uint8), 2)
    ev = dec.decode(memoryview(doubled.tobytes())[::2], 1000)  # was BufferError: every other byte = the word
    assert ev.x.tolist() == [5] and ev.y.tolist() == [7] and ev.t.tolist() == [1042]
    for bad in ([[1, 2], [3]], [1, "a"], [[1, 2], [3, 4]], [256], [-1]):
        with pytest.raises(CodecError, match="integers 0..255"):  # was a bare numpy ValueError for ragged lists
            dec.decode(bad, 0)
    assert len(dec.decode(array.array("B", bytes(8)), 0)) == 1


def test_evt3_decode_until_accepts_any_integer_limit():
    enc = make_encoder("evt3", 64, 48)
    payload = enc.encode(Events(x=[1, 2], y=[3, 3], t=[5_000, 9_000], p=[1, 0]))
    at_zero = make_decoder("evt3", 64, 48).decode_until(payload, 0, 0)
    for limit in (-2**70, -2**63 - 1):  # was OverflowError converting the limit to int64
        res = make_decoder("evt3", 64, 48).decode_until(payload, 0, limit)
        # as upstream, the time found by the start-up scan is not checked against the limit: behaves as limit 0
        assert res.events.t.tolist() == at_zero.events.t.tolist() == [5_000]
        assert (res.reached_limit, res.next_time, res.consumed) == (True, 9_000, at_zero.consumed)
    res = make_decoder("evt3", 64, 48).decode_until(payload, 0, 2**70)
    assert res.events.t.tolist() == [5_000, 9_000] and not res.reached_limit
    mono = make_decoder("mono", 64, 48)
    assert len(mono.decode_until(make_encoder("mono", 64, 48).encode(Events(x=[1], y=[1], t=[7], p=[1])), 7,
                                 -2**70).events) == 0
