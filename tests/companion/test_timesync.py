"""RoundTripEstimator (pure) and the session's TIMESYNC round trip against the real stub over UDP."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from mavkit.config import ConfigError
from companion.mavlink.timesync import RoundTripEstimator, TimesyncParams


def _exchange(est: RoundTripEstimator, sent_s: float, sample_s: float, arrive_vehicle_s: float,
              answered_s: float) -> float | None:
    ts1 = est.request(sent_s, sample_s)
    return est.on_answer(int(arrive_vehicle_s * 1e9), ts1, answered_s)


def test_round_trip_is_vehicle_time_from_the_newest_sample_to_the_request_arrival():
    # GIVEN an estimator needing 3 exchanges, taking the median
    est = RoundTripEstimator(TimesyncParams(min_samples=3, window=5, quantile=0.5))
    # WHEN two exchanges have answered THEN no estimate yet
    assert _exchange(est, 10.0, 100.00, 100.05, 10.09) == pytest.approx(0.05)
    assert _exchange(est, 10.2, 100.20, 100.27, 10.31) == pytest.approx(0.07)
    assert math.isnan(est.round_trip_s)
    # WHEN a third answers (the wall clock's own round trip is irrelevant) THEN the median
    assert _exchange(est, 10.4, 100.40, 100.46, 11.0) == pytest.approx(0.06)
    assert est.round_trip_s == pytest.approx(0.06)
    # AND one late exchange does not move the median far
    _exchange(est, 10.6, 100.60, 100.90, 10.95)
    assert est.round_trip_s == pytest.approx(0.065)
    assert est.answered == 4 and est.rejected == 0


def test_default_estimate_is_the_median_of_a_jittered_distribution():
    # GIVEN round trips 0..150 ms in 10 ms steps (a jittered link) through the default estimator
    est = RoundTripEstimator(TimesyncParams(window=16))
    for i, rtt in enumerate([0.01 * k for k in (9, 2, 14, 5, 0, 11, 7, 3, 15, 1, 12, 6, 8, 4, 13, 10)]):
        _exchange(est, float(i), 100.0 + i, 100.0 + i + rtt, i + 0.2)
    # THEN the estimate is their median (a pairing too short costs far more than one too long)
    assert est.round_trip_s == pytest.approx(0.075)
    # AND a fixed delay is estimated as itself
    fixed = RoundTripEstimator()
    for i in range(5):
        _exchange(fixed, float(i), 10.0 + i, 10.0 + i + 0.08, i + 0.1)
    assert fixed.round_trip_s == pytest.approx(0.08)


def test_lockstep_vehicle_that_waits_shows_no_round_trip():
    # GIVEN a vehicle whose clock stood still while the companion answered (lockstep)
    est = RoundTripEstimator(TimesyncParams(min_samples=1))
    # WHEN the answer's vehicle time equals the sample's (wall clock moved 30 ms)
    assert _exchange(est, 5.0, 50.0, 50.0, 5.03) == 0.0
    # THEN the round trip in vehicle time is zero
    assert est.round_trip_s == 0.0


@pytest.mark.parametrize("attack", ["unknown ts1", "replayed answer", "too late", "vehicle clock behind",
                                    "vehicle clock far ahead"])
def test_forged_replayed_and_late_answers_are_rejected(attack):
    # GIVEN one honest exchange measured
    est = RoundTripEstimator(TimesyncParams(min_samples=1, max_round_trip_s=2.0))
    ts1 = est.request(1.0, 10.0)
    assert est.on_answer(int(10.05e9), ts1, 1.06) == pytest.approx(0.05)
    # WHEN a bad answer arrives
    if attack == "unknown ts1":
        got = est.on_answer(int(10.5e9), 123456789, 1.5)
    elif attack == "replayed answer":
        got = est.on_answer(int(10.05e9), ts1, 1.2)
    else:
        ts1b = est.request(2.0, 11.0)
        tc1, answered = {"too late": (11.1, 4.5), "vehicle clock behind": (10.5, 2.1),
                         "vehicle clock far ahead": (20.0, 2.1)}[attack]
        got = est.on_answer(int(tc1 * 1e9), ts1b, answered)
    # THEN it is not a round trip, it is counted, and the estimate is unchanged
    assert got is None and est.rejected == 1
    assert est.round_trip_s == pytest.approx(0.05)


def test_the_autopilots_own_requests_are_not_answers_and_nothing_is_sent_before_a_sample():
    est = RoundTripEstimator()
    assert est.on_answer(0, 42, 1.0) is None and est.rejected == 0
    assert est.request(1.0, math.nan) is None


def test_old_requests_are_forgotten():
    # GIVEN many unanswered requests over 10 s
    est = RoundTripEstimator(TimesyncParams(max_round_trip_s=1.0))
    for i in range(100):
        est.request(0.1 * i, 0.1 * i)
    # THEN only those within max_round_trip_s are held
    assert len(est._outstanding) <= 11


def test_requests_are_paced_by_vehicle_time_at_most_once_per_poll():
    # GIVEN the default estimator (5 Hz of vehicle time), polled at 50 Hz of wall time
    est = RoundTripEstimator()
    # WHEN the vehicle clock runs with the wall clock for 2 s THEN one request per 0.2 s
    real = [est.poll(0.02 * k, 0.02 * k) for k in range(100)]
    assert sum(ts1 is not None for ts1 in real) == 10
    # WHEN it runs 20 times faster (lockstep) THEN every poll asks, and never more than once
    fast = [est.poll(2.0 + 0.02 * k, 2.0 + 0.4 * k) for k in range(1, 51)]
    assert all(ts1 is not None for ts1 in fast)
    # WHEN the vehicle clock goes back (a reboot) THEN a request is due at once
    assert est.poll(3.1, 0.5) is not None
    # AND nothing is asked before a sample, or when disabled
    assert RoundTripEstimator().poll(0.0, math.nan) is None
    assert RoundTripEstimator(TimesyncParams(rate_hz=0.0)).poll(0.0, 1.0) is None


def _jittered_link(seed: int, jitter_s: float = 0.08, period_s: float = 0.01, n: int = 3000):
    """A seeded real-time link: samples every ``period_s``, each way a uniform delay in [0, jitter_s]
    (reordered); the companion answers the newest sample it holds on each arrival and the vehicle
    flies the setpoint that arrived last. Returns the sample times, their arrival times, the
    arrival order, the newest sample time held after each arrival (in that order), the flown
    setpoint's age at each vehicle period, and uplink delay draws for requests (all s)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * period_s
    arrive = t + rng.uniform(0.0, jitter_s, n)
    order = np.argsort(arrive, kind="stable")
    newest = np.maximum.accumulate(t[order])
    at_vehicle = arrive[order] + rng.uniform(0.0, jitter_s, n)
    flown = np.argsort(at_vehicle, kind="stable")
    ticks = t[200:-200]
    last = np.searchsorted(at_vehicle[flown], ticks, side="right") - 1
    age = ticks - newest[flown][last]
    return t, arrive, order, newest, age, rng.uniform(0.0, jitter_s, n)


def _exchanges(sent: np.ndarray, sample: np.ndarray, up: np.ndarray, period_s: float = 0.01) -> np.ndarray:
    """Each exchange's round trip (sent at ``sent`` from ``sample``; the vehicle's clock ticks every period)."""
    est = RoundTripEstimator()
    out = []
    for now, s, u in zip(sent, sample, up):
        ts1 = est.request(float(now), float(s))
        out.append(est.on_answer(int(np.floor((now + u) / period_s) * period_s * 1e9), ts1, float(now + u)))
    return np.array(out, dtype=float)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_requests_at_instants_unrelated_to_arrivals_measure_the_flown_setpoints_age(seed):
    # GIVEN 80 ms of jitter each way (the chaos flight's link) and the flown setpoints' mean age
    t, arrive, order, newest, age, up = _jittered_link(seed)
    flown = float(np.mean(age))
    # WHEN requests go out every 0.2 s on a poll unrelated to the arrivals, from the newest sample
    polls = np.arange(3.0, float(t[-1]) - 3.0, 0.2) + 0.0037
    held = newest[np.searchsorted(arrive[order], polls, side="right") - 1]
    polled = float(np.mean(_exchanges(polls, held, up)))
    # THEN their round trips measure that age, within one period (the resolution of the vehicle
    # clock that answers)
    assert abs(polled - flown) <= 0.0101, (flown, polled)
    # AND sent on the first due sample's arrival instead (the first of several in flight to get
    # through: the one with the shortest delay) they come out short by more than that resolution
    # and half a period more
    due, sent, sample = -math.inf, [], []
    for i in order:
        if t[i] >= due and 3.0 <= t[i] <= t[-1] - 3.0:
            due = t[i] + 0.2
            sent.append(arrive[i])
            sample.append(t[i])
    on_arrival = float(np.mean(_exchanges(np.array(sent), np.array(sample), up)))
    assert on_arrival < flown - 0.015, (flown, on_arrival)


@pytest.mark.parametrize("kwargs, match", [({"rate_hz": -1.0}, "rate_hz"), ({"window": 0}, "window"),
                                           ({"poll_hz": 0.0}, "poll_hz"),
                                           ({"max_round_trip_s": 0.0}, "max_round_trip_s")])
def test_bad_parameters_are_refused(kwargs, match):
    with pytest.raises((ValueError, ConfigError), match=match):
        TimesyncParams(**kwargs)


@pytest.mark.parametrize("latency_ms", [0, 30])
async def test_session_measures_the_stubs_link_round_trip(tmp_path, latency_ms):
    # GIVEN the real-time stub with a fixed one-way latency, over real UDP
    from companion.mavlink.session import Px4Session, SessionConfig
    from sitl_stub.launch import StubProcess, free_udp_port

    bind, peer = free_udp_port(), free_udp_port()
    args = ["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--seed", "3",
            "--latency-ms", str(latency_ms)]
    async with StubProcess(args) as _stub:
        async with Px4Session(SessionConfig(url=f"udpin:127.0.0.1:{peer}")) as s:
            await s.wait_ready(30.0)
            # WHEN the session has run its TIMESYNC exchanges for a while
            deadline = asyncio.get_running_loop().time() + 15.0
            while s.stats.timesync_answered < 8 and asyncio.get_running_loop().time() < deadline:
                await asyncio.sleep(0.1)
            rtt = s.round_trip_s
    # THEN the round trip is at least the two latencies (no estimate can beat the link) and the
    # position stream's period plus scheduling is all it adds (generous: the machine is shared)
    assert s.stats.timesync_answered >= 8
    assert 2 * latency_ms / 1000 - 0.002 <= rtt <= 2 * latency_ms / 1000 + 0.15, rtt
