"""The consensus screen on vehicle time: one forged sample costs only itself; a real jump is followed."""

from __future__ import annotations

import math
import random

import pytest

from companion.mavlink.stream_clock import StreamClock


def _real_time(clock: StreamClock, t0_ms: int, n: int, *, wall0_s: float, delay_s: float = 0.005,
               jitter_s: float = 0.0, rng: random.Random | None = None) -> list[bool]:
    """``n`` samples at 100 Hz received in real time after a link delay (plus jitter)."""
    out = []
    for i in range(n):
        extra = rng.uniform(0.0, jitter_s) if rng else 0.0
        out.append(clock.accept(t0_ms + 10 * i, wall0_s + 0.01 * i + delay_s + extra))
    return out


@pytest.mark.parametrize("forged_offset_ms", [-10_000, -2_000, 2_000, 10_000, 4_000_000_000])
def test_one_forged_sample_costs_only_itself(forged_offset_ms):
    # GIVEN a real-time stream at 100 Hz
    clock = StreamClock()
    assert all(_real_time(clock, 50_000, 100, wall0_s=100.0))
    # WHEN one sample far in the past or the future arrives between two genuine ones
    assert not clock.accept(51_000 + forged_offset_ms, 101.0)
    # THEN it is dropped, and every genuine sample after it is accepted
    assert all(_real_time(clock, 51_000, 500, wall0_s=101.0))
    assert clock.dropped == 1 and clock.resyncs == 0


def test_a_forgery_every_other_sample_never_moves_the_stream():
    # GIVEN a real-time stream WHEN a forger interleaves a sample 10 s in the past after each genuine one
    clock = StreamClock()
    genuine, forged = [], []
    for i in range(300):
        genuine.append(clock.accept(50_000 + 10 * i, 100.0 + 0.01 * i))
        forged.append(clock.accept(40_000 + 10 * i, 100.0 + 0.01 * i + 0.001))
    # THEN every genuine sample is accepted, every forged one dropped
    assert all(genuine) and not any(forged)


@pytest.mark.parametrize("jump_ms", [-60_000, 30_000])
def test_a_stream_that_really_jumped_is_followed_after_the_resync_samples(jump_ms):
    # GIVEN a real-time stream WHEN the autopilot's clock jumps (a reboot: back; a reset: forward) for good
    clock = StreamClock(resync_samples=3)
    assert all(_real_time(clock, 80_000, 50, wall0_s=10.0))
    after = _real_time(clock, 80_500 + jump_ms, 50, wall0_s=10.5)
    # THEN the first two samples of the new stream are dropped and the rest accepted
    assert after[:2] == [False, False] and all(after[2:])
    assert clock.resyncs == 1
    # AND the stream's newest vehicle time is the new stream's
    assert clock.newest_s == pytest.approx((80_500 + jump_ms + 490) / 1000.0)


def test_a_lockstep_stream_faster_than_the_wall_clock_is_in_the_stream():
    # GIVEN a lockstep simulator: 10 ms of vehicle time per sample, 1 ms of wall time
    clock = StreamClock()
    accepted = [clock.accept(10 * i, 5.0 + 0.001 * i) for i in range(2000)]
    # THEN every sample is accepted (20 s of vehicle time in 2 s of wall time)
    assert all(accepted)


def test_jitter_reordering_and_a_link_cut_stay_in_the_stream():
    # GIVEN 80 ms of jitter (reordered deliveries), then a 2 s cut, then the stream again
    rng = random.Random(4)
    clock = StreamClock()
    before = _real_time(clock, 1_000, 500, wall0_s=0.0, jitter_s=0.08, rng=rng)
    after = _real_time(clock, 8_000, 500, wall0_s=7.0, jitter_s=0.08, rng=rng)
    # THEN nothing is dropped, and the newest vehicle time is the newest sample's, not the last to arrive
    assert all(before) and all(after)
    assert clock.newest_s == pytest.approx(12.99)
    assert math.isnan(StreamClock().newest_s)


def test_a_sample_just_ahead_of_the_fastest_delivery_is_dropped():
    # GIVEN a real-time stream WHEN a sample 0.3 s ahead of what the wall clock explains arrives
    clock = StreamClock(max_lead_s=0.1)
    _real_time(clock, 1_000, 100, wall0_s=0.0)
    # THEN it is out of the stream (a lead of 0.05 s is within the tolerance)
    assert not clock.accept(2_000 + 300, 1.0 + 0.005)
    assert clock.accept(2_000 + 50, 1.0 + 0.005)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="max_lead_s"):
        StreamClock(max_lead_s=0.0)
    with pytest.raises(ValueError, match="resync_samples"):
        StreamClock(resync_samples=0)
