"""Hover-thrust estimator: PX4 defaults, slow convergence after a payload step, gating, range, validity."""

from __future__ import annotations

import numpy as np
import pytest

from mavkit.config import ConfigError, from_mapping
from companion.control.hte import HoverThrustEstimator, HteParams

G = 9.80665
DT = 0.01


def fly(hte: HoverThrustEstimator, true_hover, seconds: float, seed: int = 0, accel_sigma: float = 0.3):
    """Steady hover: the thrust applied equals the true hover thrust, the measured accel is noise."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(int(round(seconds / DT))):
        status = hte.update(DT, true_hover, rng.normal(0.0, accel_sigma))
        out.append(status)
    return out


def test_px4_default_parameters():
    # GIVEN the defaults WHEN read THEN they are PX4's HTE_* defaults
    p = HteParams()
    assert (p.ht_noise_1_s, p.acc_gate_sd, p.ht_err_init_norm, p.thr_range_norm, p.vxy_thr_m_s, p.vz_thr_m_s) == (
        0.0036, 3.0, 0.1, 0.2, 10.0, 2.0)


@pytest.mark.parametrize("new_hover", [0.6, 0.42])
def test_follows_a_payload_step_in_ten_to_twenty_seconds(new_hover):
    # GIVEN an estimator converged in hover at 0.5
    hte = HoverThrustEstimator(hover_thrust_norm=0.5)
    before = fly(hte, 0.5, 15.0, seed=1)
    assert before[-1].hover_thrust_norm == pytest.approx(0.5, abs=0.005) and before[-1].valid
    # WHEN the hover thrust steps (a box grabbed or dropped) and the vehicle holds hover
    after = fly(hte, new_hover, 60.0, seed=2)
    est = np.array([s.hover_thrust_norm for s in after])
    frac = (est - 0.5) / (new_hover - 0.5)
    # THEN it is slow: under half-way after 5 s, past half-way by 25 s, within 10 % after 60 s
    assert frac[int(5.0 / DT)] < 0.5
    assert frac[int(25.0 / DT)] > 0.5
    assert frac[-1] > 0.9
    # AND the estimate never overshoots much
    assert frac.max() < 1.1


def test_outlier_is_rejected():
    # GIVEN a converged estimator
    hte = HoverThrustEstimator()
    fly(hte, 0.5, 15.0)
    before = hte.hover_thrust_norm
    # WHEN one absurd acceleration arrives THEN it fails the gate and the estimate does not move
    status = hte.update(DT, 0.5, 40.0)
    assert status.innov_test_ratio > 1.0 and not status.fused
    assert hte.hover_thrust_norm == before


def test_estimate_stays_in_px4_range():
    # GIVEN MPC_THR_HOVER 0.5 and HTE_THR_RANGE 0.2 WHEN the real hover thrust is 0.85
    hte = HoverThrustEstimator(hover_thrust_norm=0.5)
    fly(hte, 0.85, 120.0)
    # THEN the estimate saturates at 0.7
    assert hte.hover_thrust_norm == pytest.approx(0.7)


@pytest.mark.parametrize("dt", [0.0, 0.0005, 1.5, float("nan")])
def test_bad_time_step_is_skipped(dt):
    # GIVEN an estimator WHEN a sample comes with an implausible dt THEN nothing changes
    hte = HoverThrustEstimator()
    status = hte.update(dt, 0.7, 3.0)
    assert not status.fused and status.hover_thrust_norm == 0.5 and status.hover_thrust_var == pytest.approx(0.01)


def test_validity_needs_confidence_and_hysteresis():
    # GIVEN a fresh estimator (1-sigma 0.1) WHEN fed steady hover
    hte = HoverThrustEstimator()
    statuses = fly(hte, 0.5, 10.0)
    valid = np.array([s.valid for s in statuses])
    var = np.array([s.hover_thrust_var for s in statuses])
    # THEN it starts invalid and turns valid 2 s after its variance first dropped below 0.001
    assert not valid[0] and valid[-1]
    first_confident = int(np.argmax(var < 0.001))
    first_valid = int(np.argmax(valid))
    assert first_valid - first_confident == pytest.approx(2.0 / DT, abs=2)


def test_fast_vertical_motion_is_deweighted():
    # GIVEN two converged estimators WHEN one biased sample comes at rest and at 6 m/s climb
    a, b = HoverThrustEstimator(), HoverThrustEstimator()
    fly(a, 0.5, 15.0)
    fly(b, 0.5, 15.0)
    start = a.hover_thrust_norm
    assert b.hover_thrust_norm == start
    sa = a.update(DT, 0.5, 1.0)
    sb = b.update(DT, 0.5, 1.0, vel_up_m_s=6.0)
    # THEN the fast one has the larger innovation variance and moves less
    assert sb.innov_var > sa.innov_var
    assert 0.0 < abs(b.hover_thrust_norm - start) < abs(a.hover_thrust_norm - start)


@pytest.mark.parametrize(("mapping", "match"), [({"acc_gate_sd": 0.5}, "acc_gate_sd"), ({"ht_noise": 1.0}, "unknown key")])
def test_bad_parameters_are_refused(mapping, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(HteParams, mapping)
