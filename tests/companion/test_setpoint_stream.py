"""The flight loop's setpoint stream policy (companion.setpoint_stream): one setpoint per new sample."""

from __future__ import annotations

import pytest

from companion.setpoint_stream import SetpointStream

LEVEL = (1.0, 0.0, 0.0, 0.0)
TILTED = (0.9950042, 0.0998334, 0.0, 0.0)


def _stream() -> tuple[SetpointStream, list]:
    wire: list = []
    return SetpointStream(lambda t, q, thr: wire.append((t, q, thr)) or True), wire


def test_a_dropped_sample_gets_the_held_output_and_a_duplicate_gets_none():
    # GIVEN a stream that answered the sample of t = 100 ms with a valid output
    stream, wire = _stream()
    assert stream.fresh(100, streaming=True)
    stream.control(100, TILTED, 0.6)
    # WHEN the same datagram comes again THEN it is not fresh and nothing is sent
    assert not stream.fresh(100, streaming=True)
    # WHEN an older (reordered) sample arrives and the pipeline drops it THEN the held output goes out
    assert stream.fresh(90, streaming=True)
    assert stream.hold(90)
    assert wire == [(100, TILTED, 0.6), (90, TILTED, 0.6)]
    assert stream.stats() == {"setpoints_held": 1, "duplicate_samples_unanswered": 1,
                              "stream_samples": 2, "stream_setpoints": 2}


def test_nothing_is_held_before_a_valid_output():
    # GIVEN a fresh stream WHEN a sample has no valid output THEN no setpoint is invented
    stream, wire = _stream()
    assert stream.fresh(10, streaming=True)
    assert not stream.hold(10)
    assert wire == [] and stream.held is None


def test_one_setpoint_per_sample_however_often_it_is_repeated():
    # GIVEN 100 samples each delivered three times (duplication on the link)
    stream, wire = _stream()
    for t in range(0, 1000, 10):
        for _copy in range(3):
            if stream.fresh(t, streaming=True):
                stream.control(t, LEVEL, 0.5)
    # THEN exactly one setpoint answered each sample, in order
    assert [w[0] for w in wire] == list(range(0, 1000, 10))
    assert stream.duplicates == 200


def test_memory_must_be_positive():
    with pytest.raises(ValueError, match="memory must be >= 1"):
        SetpointStream(lambda *_a: True, memory=0)
