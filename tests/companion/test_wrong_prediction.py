"""The certificate for a wrong prediction (companion.control.certificate.wrong_prediction_bound)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.certificate import design_feedforward, wrong_prediction_bound
from companion.control.learning import flight_tracking_loop
from companion.control.synthesis import SynthesisParams
from companion.control.pipeline import config_for_mode
from companion.control.profile import DisturbanceProfile
from companion.idob import PlanFeedforward
from lab.inprocess import simulate_payload_hover

CFG = config_for_mode("idob")  # the loop the image-based DOB flies (its plans are synthesised on it)
LOOP = flight_tracking_loop(CFG, actuator_time_constant_s=CFG.vehicle.motor_time_constant_s)
PROF = DisturbanceProfile()


@pytest.fixture(scope="module")
def plan():
    d_p = PROF.box_force_n(0.5, ts_s=LOOP.ts_s, t_carry_s=10.0)
    return design_feedforward(d_p, LOOP, params=SynthesisParams(kind="lookahead"))


def test_matched_prediction_adds_nothing(plan):
    # GIVEN no prediction error THEN the plan only removes error (added < 0, peak ~ the plan's own e)
    w = wrong_prediction_bound(plan, LOOP, PROF, 0.5, carry_s=10.0, mass_fraction=0.0, onset_shift_s=0.0,
                               transient_fraction=0.0, points=2)
    assert w["worst_added_m"] < 0 and w["worst_peak_with_m"] < 0.005


def test_late_onset_bound_matches_a_flight(plan):
    # GIVEN onsets up to 0.4 s late
    w = wrong_prediction_bound(plan, LOOP, PROF, 0.5, carry_s=10.0, mass_fraction=0.0, onset_shift_s=0.4,
                               transient_fraction=0.0, points=3)
    # WHEN the worst member (0.4 s, load and release both late) is flown on the stub's nonlinear dynamics
    nobox = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0)
    res = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.5, load_delay_s=0.4,
                                 feedforward=PlanFeedforward(plan, 1000))
    peak = float(np.max(np.abs(res.e_z_m - nobox.e_z_m)))
    # THEN the plan makes it worse than no plan (added > 0) and the bound predicts the flown peak within 15 %
    assert w["worst_added_m"] > 0
    assert peak == pytest.approx(w["worst_peak_with_m"], rel=0.15)


def test_rejects_bad_bounds(plan):
    with pytest.raises(ValueError, match="mass_fraction"):
        wrong_prediction_bound(plan, LOOP, PROF, 0.5, carry_s=10.0, mass_fraction=1.5)
