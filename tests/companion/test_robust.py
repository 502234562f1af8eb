"""The robust feed-forward (companion.control.robust) flown in process on the stub's simulator."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from companion.control.certificate import design_feedforward
from companion.control.learning import flight_tracking_loop
from companion.control.synthesis import SynthesisParams
from companion.control.pipeline import PipelineConfig
from companion.control.profile import DisturbanceProfile
from companion.control.robust import RobustFeedforward, RobustParams
from companion.idob import PlanFeedforward
from lab.inprocess import simulate_payload_hover

CFG = PipelineConfig()


LOOP = flight_tracking_loop(CFG, actuator_time_constant_s=CFG.vehicle.motor_time_constant_s)


@pytest.fixture(scope="module")
def plan():
    loop = LOOP
    d_p = DisturbanceProfile().box_force_n(0.5, ts_s=loop.ts_s, t_carry_s=10.0)
    return design_feedforward(d_p, loop, params=SynthesisParams(kind="lookahead"))


def robust(plan):
    return RobustFeedforward(plan, 1000, loop=LOOP, mass_kg=CFG.vehicle.mass_kg,
                             motor_time_constant_s=CFG.vehicle.motor_time_constant_s)


def grasp_peak(res, nobox):
    t = res.t_s
    return float(np.max(np.abs(res.e_z_m - nobox.e_z_m)[(t >= 5) & (t < 15)]))


def test_missed_grasp_cancels_the_plan(plan, caplog):
    # GIVEN the plan for a 0.5 kg box, and a grasp that picks up nothing
    nobox = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0)
    ff = robust(plan)
    with caplog.at_level(logging.WARNING):
        res = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0, feedforward=ff)
    sched = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0, feedforward=PlanFeedforward(plan, 1000))
    # THEN the miss is declared, nothing is flown once the correction (1.5 s after missed_s) is over,
    # and the plan-induced peak is below the scheduled plan's (which flies the whole plan for nothing)
    assert ff.missed and "missed grasp" in caplog.text
    t = res.t_s
    assert np.all(res.d_f_n[t >= 5.0 + 0.8 + 1.5 + 0.02] == 0.0)
    assert grasp_peak(res, nobox) < 0.7 * grasp_peak(sched, nobox)


def test_matched_world_flies_the_scheduled_plan(plan):
    # GIVEN the matched world (0.5 kg, no onset delay)
    nobox = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0)
    ff = robust(plan)
    rob = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.5, feedforward=ff)
    sched = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.5, feedforward=PlanFeedforward(plan, 1000))
    # THEN the robust feed-forward is within 1.5x of the scheduled plan's peak (goal of the issue)
    assert grasp_peak(rob, nobox) <= 1.5 * grasp_peak(sched, nobox)


def test_late_onset_is_aligned_and_beats_the_scheduled_plan(plan):
    # GIVEN a load that starts 0.4 s after the grasp command
    nobox = simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0)
    late = dict(seed=1, payload_mass_kg=0.5, load_delay_s=0.4)
    ff = robust(plan)
    rob = simulate_payload_hover(CFG, feedforward=ff, **late)
    sched = simulate_payload_hover(CFG, feedforward=PlanFeedforward(plan, 1000), **late)
    # THEN the onset is found near 40 steps and the robust plan's box-induced peak is at most half
    # the scheduled one's
    assert ff.summary()["grasp_onset_steps"] == pytest.approx(40, abs=8)
    assert grasp_peak(rob, nobox) < 0.5 * grasp_peak(sched, nobox)


def test_rejects_a_carry_outside_the_plan(plan):
    with pytest.raises(ValueError, match="carry_steps"):
        RobustFeedforward(plan, 10**6, loop=LOOP, mass_kg=1.2, motor_time_constant_s=0.03)
    with pytest.raises(Exception, match="robust.missed_s"):
        RobustParams(missed_s=-1.0)
