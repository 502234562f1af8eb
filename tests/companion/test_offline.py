"""Offline closed loop on the stub simulator: the paper's cases, feed-forward, take-off, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.control.dob import DobParams
from companion.control.pipeline import PipelineConfig, config_for_mode
from lab.inprocess import min_jerk, simulate_payload_hover


@pytest.fixture(scope="module")
def cdob_flight():
    return simulate_payload_hover(config_for_mode("cdob"), seed=1)


@pytest.fixture(scope="module")
def paper_flight():
    return simulate_payload_hover(PipelineConfig(observer="cdob"), seed=1)  # the paper's height-inverse DOB


def test_conventional_dob_holds_height_with_half_kilo_box(cdob_flight):
    # GIVEN the conventional DOB `--dob cdob` flies (the variant the 2 % thrust-noise rule picks) at 1 m;
    # a 0.5 kg box grabbed at 5 s, dropped at 15 s
    r = cdob_flight
    # THEN the vehicle neither crashes nor dips below 0.93 m
    assert not r.crashed
    assert r.pos_m[:, 2].min() >= 0.93
    assert r.pos_m[r.k_release:, 2].max() <= 1.08
    # AND the estimate settles on the box's weight while it is carried
    carried = slice(r.k_grasp + 500, r.k_release)
    assert np.mean(r.d_hat_n[carried]) == pytest.approx(-0.5 * 9.81, abs=0.1)
    assert np.max(np.abs(r.d_hat_n[carried] - r.box_force_n[carried])) < 1.0
    assert r.box_force_n[r.k_grasp + 200] == pytest.approx(-0.5 * 9.81, abs=1e-9)


def test_faster_q_trades_noise_for_a_smaller_dip(paper_flight):
    # GIVEN the paper's height-inverse DOB with a Q 0.3 Hz wider than its default WHEN the same flight is flown
    cdob_flight = paper_flight
    base = PipelineConfig(observer="cdob")
    fast = simulate_payload_hover(dataclasses.replace(
        base, dob=dataclasses.replace(base.dob, q_bandwidth_hz=base.dob.q_bandwidth_hz + 0.3)), seed=1)
    hover = slice(100, fast.k_grasp)
    # THEN it dips less but its hover thrust is noisier: the trade-off the rule sits on
    assert fast.pos_m[:, 2].min() > cdob_flight.pos_m[:, 2].min() + 0.005
    assert np.std(fast.u1_n[hover]) > 1.1 * np.std(cdob_flight.u1_n[hover])


def test_without_dob_the_vehicle_descends_far():
    # GIVEN the baseline alone (the paper's case 1) WHEN the box is grabbed
    r = simulate_payload_hover(PipelineConfig(observer="none"), seed=1, duration_s=10.0)
    # THEN it sinks far below the reference (the static error is m_box g / (m kp) = 4 m: it reaches the floor)
    assert r.pos_m[:, 2].min() < 0.3


def test_feedforward_of_half_the_dob_lag_cuts_the_dip(paper_flight):
    # GIVEN a feed-forward of half the conventional DOB's estimation error (d - d_hat) of the same
    # flight, indexed from grasp and release (a crude stand-in for the learning filter)
    base = paper_flight
    n = 300
    lag = base.box_force_n - base.d_hat_n
    ff_g = 0.5 * lag[base.k_grasp:base.k_grasp + n]
    ff_r = 0.5 * lag[base.k_release:base.k_release + n]
    r = simulate_payload_hover(PipelineConfig(observer="cdob"), seed=1, feedforward_grasp_n=ff_g,
                               feedforward_release_n=ff_r)
    # THEN it is applied at exactly the indexed steps and the dip is smaller than without it
    assert np.array_equal(r.d_f_n[r.k_grasp:r.k_grasp + n], ff_g)
    assert r.d_f_n[r.k_grasp - 1] == 0.0 and r.d_f_n[r.k_grasp + n] == 0.0
    assert 1.0 - r.pos_m[:, 2].min() < 1.0 - base.pos_m[:, 2].min()


def test_feedforward_lead_starts_before_the_event():
    # GIVEN a sequence with 10 steps of look-ahead WHEN flown THEN its first value lands 10 steps before the grab
    r = simulate_payload_hover(seed=1, duration_s=2.0, t_grasp_s=1.0, t_release_s=None,
                               feedforward_grasp_n=np.arange(1.0, 21.0) * 0.01, feedforward_lead_steps=10)
    assert r.d_f_n[r.k_grasp - 10] == pytest.approx(0.01) and r.d_f_n[r.k_grasp - 11] == 0.0
    assert r.d_f_n[r.k_grasp + 9] == pytest.approx(0.20) and r.d_f_n[r.k_grasp + 10] == 0.0


def test_same_seed_same_flight_and_other_seed_differs():
    # GIVEN two flights with the same seed and one with another WHEN compared
    a = simulate_payload_hover(seed=4, duration_s=3.0, t_grasp_s=1.0, t_release_s=None)
    b = simulate_payload_hover(seed=4, duration_s=3.0, t_grasp_s=1.0, t_release_s=None)
    c = simulate_payload_hover(seed=5, duration_s=3.0, t_grasp_s=1.0, t_release_s=None)
    # THEN the first two are identical and the third is not
    assert np.array_equal(a.d_hat_n, b.d_hat_n) and np.array_equal(a.pos_m, b.pos_m)
    assert not np.array_equal(a.d_hat_n, c.d_hat_n)


def test_takeoff_reaches_the_hover_point():
    # GIVEN a start on the floor WHEN taking off along a 3 s minimum-jerk profile
    r = simulate_payload_hover(seed=2, takeoff_s=3.0, duration_s=8.0, t_grasp_s=None, t_release_s=None)
    # THEN it is on (1, 1, 1) within 5 cm by 5 s and the DOB switched in without a jump
    assert np.allclose(r.pos_m[500:], [1.0, 1.0, 1.0], atol=0.05)
    assert np.max(np.abs(np.diff(r.d_hat_n))) < 0.5
    assert r.valid.all() and not r.crashed


def test_min_jerk_profile():
    # GIVEN the blend WHEN sampled THEN it starts and ends at rest and is symmetric
    assert min_jerk(-1.0, 2.0) == (0.0, 0.0, 0.0) and min_jerk(3.0, 2.0) == (1.0, 0.0, 0.0)
    s, ds, dds = min_jerk(1.0, 2.0)
    assert s == pytest.approx(0.5) and ds == pytest.approx(15.0 / 16.0) and dds == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"duration_s": -1.0}, "duration_s"),
        ({"reference_m": (1.0, float("nan"), 1.0)}, "reference_m"),
        ({"feedforward_grasp_n": [0.0, float("inf")]}, "feedforward_grasp_n"),
        ({"feedforward_lead_steps": -2}, "feedforward_lead_steps"),
        ({"takeoff_s": 0.0}, "takeoff_s"),
    ],
)
def test_bad_arguments_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        simulate_payload_hover(**kwargs)


class _RecordingFeedforward:
    """A stateful feed-forward that records every call: zero until ``start`` steps from the grasp."""

    def __init__(self, start: int, amplitude_n: float) -> None:
        self.start, self.amplitude_n, self.calls = start, amplitude_n, []

    def value(self, steps_since_grasp, steps_since_release):
        self.calls.append(("value", steps_since_grasp, steps_since_release))
        g = steps_since_grasp
        return 0.0 if g is None or g < self.start else -self.amplitude_n * min(1.0, (g - self.start + 1) / 50.0)

    def observe(self, time_s, output):
        self.calls.append(("observe", time_s, output.d_hat_n, output.thrust_norm))


@pytest.mark.parametrize("links", [{}, {"link_delay_steps": (1, 2), "link_jitter_steps": (1, 0)}])
@pytest.mark.parametrize("starts", [(0, 5), (-10, 0)])
def test_branches_sharing_their_start_fly_exactly_their_own_flights(links, starts):
    # GIVEN a strap box, a gust and noise; a no-box run, a box run without feed-forward and three
    # with stateful feed-forwards: one may act 10 steps before the grasp, one acts after it, one
    # never acts (fixed seed)
    from lab.inprocess import simulate_payload_hovers
    from sitl_stub.params import StubParams

    base = StubParams()
    params = dataclasses.replace(
        base, payload=dataclasses.replace(base.payload, shape="strap", onset_delay_s=0.1),
        wind=dataclasses.replace(base.wind, gust_peak_m_s=0.6, gust_duration_s=1.0, gust_start_s=1.5))
    kw = dict(duration_s=4.0, t_grasp_s=1.0, t_release_s=3.0, **links)
    cfg = config_for_mode("cdob")

    def branches():
        return [(0.0, None), (0.3, None), (0.3, _RecordingFeedforward(starts[0], 1.5)),
                (0.3, _RecordingFeedforward(starts[1], 3.0)), (0.3, _RecordingFeedforward(10**9, 1.0))]

    # WHEN flown together (one common start) and each alone
    together_b, alone_b = branches(), branches()
    together = simulate_payload_hovers(together_b, cfg, params, 3, **kw)
    alone = [simulate_payload_hover(cfg, params, 3, payload_mass_kg=m, feedforward=ff, **kw) for m, ff in alone_b]
    # THEN every signal of every branch is its own flight's, value for value
    for a, b in zip(together, alone):
        for name in ("pos_m", "vel_m_s", "z_meas_m", "d_hat_n", "d_f_n", "u1_n", "thrust_norm", "box_force_n"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    # AND each feed-forward saw exactly the calls of its own flight
    for (_, ff_t), (_, ff_a) in zip(together_b[2:], alone_b[2:]):
        assert ff_t.calls == ff_a.calls
    # AND the branches differ after the grasp (the box and the feed-forwards act)
    assert not np.array_equal(together[0].pos_m, together[1].pos_m)
    assert not np.array_equal(together[1].d_f_n, together[2].d_f_n)
    assert not np.array_equal(together[2].d_f_n, together[3].d_f_n)
    # AND a feed-forward that never acts flies the box run without one, in arrays of its own
    np.testing.assert_array_equal(together[4].pos_m, together[1].pos_m)
    together[4].pos_m[:] = np.nan
    assert np.all(np.isfinite(together[1].pos_m))


def test_branches_refuse_a_shared_feedforward_and_no_branch():
    from lab.inprocess import simulate_payload_hovers

    ff = _RecordingFeedforward(0, 1.0)
    with pytest.raises(ValueError, match="its own feed-forward"):
        simulate_payload_hovers([(0.3, ff), (0.3, ff)], duration_s=1.0)
    with pytest.raises(ValueError, match="at least one"):
        simulate_payload_hovers([], duration_s=1.0)
