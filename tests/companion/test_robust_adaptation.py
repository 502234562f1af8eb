"""The robust feed-forward's amplitude adaptation (companion.control.robust), flown in process.

The loop is the one ``idob`` flies (cdob's velocity DOB); the plan is its look-ahead plan for the
0.5 kg class; the stub's calibrated sensor noise, seed 1. Thresholds from issue 13's acceptance:
the box-induced peak at most 50 % of the feedback loop's (its 90th percentile), never more than
10 % worse than it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.control.certificate import design_feedforward
from companion.control.learning import flight_tracking_loop
from companion.control.pipeline import config_for_mode
from companion.control.profile import DisturbanceProfile
from companion.control.robust import RobustParams
from companion.idob import PlanFeedforward, robust_feedforward, synthesis_params
from lab.inprocess import simulate_payload_hover
from sitl_stub.params import StubParams

CFG = config_for_mode("idob")
LOOP = flight_tracking_loop(CFG, actuator_time_constant_s=CFG.vehicle.motor_time_constant_s)


@pytest.fixture(scope="module")
def plan():
    d_p = DisturbanceProfile().box_force_n(0.5, ts_s=LOOP.ts_s, t_carry_s=10.0)
    return PlanFeedforward(design_feedforward(d_p, LOOP, params=synthesis_params("lookahead", CFG)), 1000)


@pytest.fixture(scope="module")
def nobox():
    return simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0)


def peak(res, nobox):
    """Box-induced peak over the grasp, carry and release (grasp at 5 s, release at 15 s), m."""
    t, d = res.t_s, np.abs(res.e_z_m - nobox.e_z_m)
    return float(d[t >= 5].max())


def fly(ff, box_kg, **payload):
    base = StubParams()
    stub = dataclasses.replace(base, payload=dataclasses.replace(base.payload, **payload))
    return simulate_payload_hover(CFG, stub, seed=1, payload_mass_kg=box_kg, feedforward=ff)


def test_a_lighter_box_than_predicted_is_measured_in_the_transient(plan, nobox):
    # GIVEN the 0.5 kg plan and a 0.4 kg box (0.8 of the prediction), 0.2 s late
    adapted = robust_feedforward(plan, CFG)
    rob = peak(fly(adapted, 0.4, onset_delay_s=0.2), nobox)
    # (the same with the amplitude held at the prediction by a near-zero prior)
    held = robust_feedforward(plan, CFG, RobustParams(amplitude_sigma_n=0.0, amplitude_sigma_fraction=0.0))
    rob_held = peak(fly(held, 0.4, onset_delay_s=0.2), nobox)
    cdob = peak(fly(None, 0.4, onset_delay_s=0.2), nobox)
    # THEN the grasp refit finds the amplitude within 0.1 of 0.8 before the carry is measured
    refits = [e for t, e in adapted.events if e.startswith("refit") and t < 5.0 + 1.5]
    assert refits and adapted.scale == pytest.approx(0.8, abs=0.1)
    # AND the box-induced peak is at most half the feedback loop's and below the held amplitude's
    assert rob <= 0.5 * cdob
    assert rob < rob_held


@pytest.mark.xfail(strict=True, reason="measured: cancelled 1.03 s after the grasp, peak 16.8 mm vs cdob's 9.5 mm "
                   "(1.77x): the amplitude prior (sigma 0.12 of a 0.5 kg prediction) holds the scale near 1 too long; "
                   "a monitor on the innovation (issue 13 item 3) is missing")
def test_a_far_lighter_box_cancels_the_plan_in_the_transient(plan, nobox):
    # GIVEN the 0.5 kg plan and a 0.1 kg box (a misclassification: 0.2 of the prediction)
    ff = robust_feedforward(plan, CFG)
    rob = peak(fly(ff, 0.1), nobox)
    cdob = peak(fly(None, 0.1), nobox)
    # THEN the plan is cancelled by the grasp's refits (within 1.5 s of the grasp at 5 s, not at the
    # carry's measurement 2.5 s after it) and the flight is at most 10 % worse than the feedback loop
    assert not ff.present
    cancelled = [t for t, e in ff.events if "plan cancelled" in e]
    assert cancelled and cancelled[0] < 5.0 + 1.5 and "refit" in [e for t, e in ff.events if "plan cancelled" in e][0]
    assert rob <= 1.1 * cdob


def test_the_amplitude_prior_is_validated():
    with pytest.raises(Exception, match="robust.amplitude_sigma_fraction"):
        RobustParams(amplitude_sigma_fraction=-0.1)
    with pytest.raises(Exception, match="robust.offset_fade_s"):
        RobustParams(offset_fade_s=0.0)
