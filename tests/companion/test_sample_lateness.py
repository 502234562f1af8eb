"""The lateness screen: samples queued behind a stall of the companion's loop are not controlled with."""

from __future__ import annotations

import math
import random

import pytest

from companion.sample_lateness import LatenessScreen

PERIOD_S = 0.01


def _stream(screen, rng, t0_s, n, *, latency_s=0.005, jitter_s=0.02, speed=1.0, skew_s=100.0):
    """``n`` samples from vehicle time ``t0_s`` at 100 Hz, decoded after latency plus uniform jitter
    (decode order kept). Returns the late flags and the last (vehicle, decode) times."""
    flags, last_decode = [], -1.0
    for k in range(n):
        v = t0_s + k * PERIOD_S
        d = max(skew_s + v / speed + latency_s + rng.uniform(0.0, jitter_s), last_decode)
        last_decode = d
        flags.append(screen.is_late(v, d))
    return flags, (v, last_decode)


def test_jittery_real_time_stream_has_no_late_samples():
    # GIVEN a real-time stream with up to 20 ms of jitter (seed 1)
    screen, rng = LatenessScreen(), random.Random(1)
    # WHEN 60 s of it is screened
    flags, _ = _stream(screen, rng, 0.0, 6000)
    # THEN the screen acts (the clock runs in real time) and no sample is late
    assert screen.real_time
    assert not any(flags)


@pytest.mark.parametrize("spacing_s", [3e-4, 2e-3])
def test_after_a_stall_only_the_newest_queued_samples_are_controlled(spacing_s):
    # GIVEN 5 s of a real-time stream, then a 0.7 s stall of the companion's loop
    screen, rng = LatenessScreen(max_lateness_s=0.1), random.Random(2)
    _, (v_last, d_last) = _stream(screen, rng, 0.0, 500, jitter_s=0.002)
    resume = d_last + 0.7
    # WHEN the 70 samples queued meanwhile are decoded `spacing_s` apart after it (2 ms: a
    # drain longer than resume_after_s, still faster than real time)
    flags = [screen.is_late(v_last + (k + 1) * PERIOD_S, resume + k * spacing_s) for k in range(70)]
    # THEN all but those of the last 0.1 s are late, and the stream after them is controlled
    for k, late in enumerate(flags):
        behind_s = (resume + k * spacing_s - d_last) - (k + 1) * PERIOD_S  # how late it is decoded
        if abs(behind_s - 0.1) > 0.02:  # (the jitter before the stall blurs the boundary)
            assert late == (behind_s > 0.1), (k, behind_s)
    assert sum(flags) >= 55
    # (the stream goes on at its usual latency; what was sent during the drain is not modelled)
    v_fresh = v_last + PERIOD_S * math.ceil((resume + 70 * spacing_s - d_last) / PERIOD_S)
    fresh, _ = _stream(screen, rng, v_fresh, 300, jitter_s=0.002)
    assert not any(fresh)
    assert screen.rebaselines == 0


def test_a_link_that_got_slower_for_good_is_followed_within_the_resume_time():
    # GIVEN a real-time stream whose latency grows from 5 ms to 300 ms at once, for good
    screen, rng = LatenessScreen(max_lateness_s=0.1, resume_after_s=0.1), random.Random(3)
    _, (v_last, _) = _stream(screen, rng, 0.0, 500, jitter_s=0.002)
    # WHEN the slower stream is screened for 5 s
    flags, _ = _stream(screen, rng, v_last + PERIOD_S, 500, latency_s=0.3, jitter_s=0.002)
    # THEN about resume_after_s of samples is held, once, then none
    assert 5 <= sum(flags) <= 15 and not any(flags[20:])
    assert screen.rebaselines == 1


@pytest.mark.parametrize("speed", [0.55, 3.0])
def test_a_lockstep_clock_is_never_screened(speed):
    # GIVEN a simulator in lockstep, its clock at `speed` times real time, with a 0.5 s hiccup
    screen, rng = LatenessScreen(), random.Random(4)
    flags, (v, d) = _stream(screen, rng, 0.0, 1000, speed=speed, jitter_s=0.001)
    after = [screen.is_late(v + (k + 1) * PERIOD_S, d + 0.5 + k * 1e-4) for k in range(5)]
    # THEN no sample is late, and the screen says why: the vehicle clock does not run in real time
    assert not screen.real_time
    assert not any(flags) and not any(after)


def test_clock_drift_never_adds_up_to_lateness():
    # GIVEN a vehicle clock 200 ppm slower than the companion's (far beyond a crystal's)
    screen, rng = LatenessScreen(), random.Random(5)
    # WHEN 20 minutes are screened
    flags, _ = _stream(screen, rng, 0.0, 120_000, speed=1.0 - 2e-4, jitter_s=0.005)
    # THEN nothing is late
    assert not any(flags)


def test_reordered_duplicated_and_non_finite_samples_are_passed_to_the_pipeline():
    # GIVEN a real-time stream
    screen, rng = LatenessScreen(), random.Random(6)
    _, (v, d) = _stream(screen, rng, 0.0, 300, jitter_s=0.002)
    # WHEN a sample repeats, one goes back in time, and one has no time
    # THEN none is late (the pipeline's own screen counts them), and the stream goes on
    assert not screen.is_late(v, d + 0.5)
    assert not screen.is_late(v - 0.2, d + 0.5)
    assert not screen.is_late(float("nan"), d + 0.5)
    assert not screen.is_late(v + PERIOD_S, d + 0.51)


def test_zero_turns_the_screen_off():
    # GIVEN a screen with max_lateness_s = 0 WHEN a stall's queue is decoded THEN nothing is late
    screen, rng = LatenessScreen(max_lateness_s=0.0), random.Random(7)
    _, (v, d) = _stream(screen, rng, 0.0, 300, jitter_s=0.002)
    assert not any(screen.is_late(v + (k + 1) * PERIOD_S, d + 1.0) for k in range(50))


@pytest.mark.parametrize("max_lateness_s", [0.0, 0.1])
def test_the_longest_silence_of_the_stream_is_kept_screen_on_or_off(max_lateness_s):
    # GIVEN a real-time stream with at most 2 ms of jitter (seed 8)
    screen, rng = LatenessScreen(max_lateness_s=max_lateness_s), random.Random(8)
    _, (v, d) = _stream(screen, rng, 0.0, 300, jitter_s=0.002)
    assert 0.0 < screen.longest_decode_gap_s < 0.013  # one period, give or take the jitter
    # WHEN the companion is silent for 0.7 s, then decodes the queue
    for k in range(70):
        screen.is_late(v + (k + 1) * PERIOD_S, d + 0.7 + k * 1e-4)
    # THEN the longest gap between two decoded samples is that silence
    assert screen.longest_decode_gap_s == pytest.approx(0.7)


@pytest.mark.parametrize("kwargs, match", [
    ({"max_lateness_s": -0.1}, "max_lateness_s"),
    ({"max_lateness_s": float("nan")}, "max_lateness_s"),
    ({"resume_after_s": 0.0}, "resume_after_s"),
    ({"rate_tolerance": 1.0}, "rate_tolerance"),
    ({"clock_slack": True}, "clock_slack"),
])
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LatenessScreen(**kwargs)


def test_unknown_settings_are_refused():
    with pytest.raises(TypeError):
        LatenessScreen(max_late=0.1)  # type: ignore[call-arg]
