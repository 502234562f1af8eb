"""Delivery mission state machine: phases, actions and abort paths (pure, vehicle time)."""

import math

import pytest

from mavkit.config import ConfigError, from_mapping
from companion.mission import Action, DeliveryMission, MissionConfig, Phase, min_jerk


def _fly_to_offboard(m: DeliveryMission, t: float = 0.0) -> float:
    acts = m.step(t, (0.0, 0.0, 0.0), armed=False, offboard=False, on_ground=True)
    assert acts == [Action.ARM]
    assert m.action_done(Action.ARM, True, t + 0.1) == []
    # the offboard request waits for the pre-stream (0.3 s of vehicle time)
    assert m.step(t + 0.2, (0.0, 0.0, 0.0), armed=True, offboard=False, on_ground=True) == []
    acts = m.step(t + 0.45, (0.0, 0.0, 0.0), armed=True, offboard=False, on_ground=True)
    assert acts == [Action.START_OFFBOARD]
    m.action_done(Action.START_OFFBOARD, True, t + 0.5)
    return t + 0.5


def test_nominal_mission_issues_actions_in_order_on_vehicle_time():
    # GIVEN a mission with default timings
    m = DeliveryMission()
    t0 = _fly_to_offboard(m, 10.0)
    assert m.phase is Phase.TAKEOFF and m.flying
    seen = []
    # WHEN it is stepped every 10 ms at the reference position until touchdown
    t = t0
    while not m.finished and t < t0 + 40:
        ref = m.reference(t).pos_m
        acts = m.step(t, ref, armed=True, offboard=True, on_ground=ref[2] <= 0.0)
        for a in acts:
            seen.append((a, round(m.mission_time_s(t), 2)))
            if a is Action.DISARM:
                m.action_done(a, True, t)
        if m.phase is Phase.PLAN_READY and m.mission_time_s(t) >= 3.8:
            m.plan_done(t, "certified plan")  # the planner answers 0.3 s into the hover
        if m.phase is Phase.DISARM:
            m.step(t + 0.01, ref, armed=False, offboard=True, on_ground=True)
        t += 0.01
    # THEN capture, grab, release, disarm come in order at their mission times and it ends DONE
    assert [a for a, _ in seen] == [Action.CAPTURE, Action.GRAB, Action.RELEASE, Action.DISARM]
    times = dict(seen)
    assert times[Action.GRAB] == pytest.approx(5.0, abs=0.011)
    assert times[Action.RELEASE] == pytest.approx(15.0, abs=0.011)
    assert times[Action.CAPTURE] == pytest.approx(3.5, abs=0.011)
    assert m.phase is Phase.DONE and m.schedule_shift_s == 0.0


def _hover_until(m: DeliveryMission, t: float, t_end: float) -> tuple[float, list]:
    acts = []
    while m.mission_time_s(t) < t_end:
        acts += m.step(t, m.reference(t).pos_m, armed=True, offboard=True, on_ground=False)
        t += 0.01
    return t, acts


def test_mission_hovers_in_plan_ready_until_the_plan_comes_then_shifts_the_schedule():
    # GIVEN a mission in the air
    m = DeliveryMission()
    t = _fly_to_offboard(m)
    # WHEN the planner has not answered by the grasp time (it answers at 9.0 s of mission time)
    t, acts = _hover_until(m, t, 9.0)
    # THEN it never grasped: it hovers in PLAN_READY at the target
    assert acts == [Action.CAPTURE] and m.phase is Phase.PLAN_READY
    assert m.reference(t).pos_m == m.config.target_enu_m
    m.plan_done(t, "no plan: conventional DOB")
    # THEN the grasp comes plan_lead_s (1 s) after the plan, and release and landing move with it
    assert m.schedule_shift_s == pytest.approx(9.0 + 1.0 - 5.0, abs=0.02)
    t, acts = _hover_until(m, t, 9.9)
    assert acts == [] and m.phase is Phase.HOVER
    t, acts = _hover_until(m, t, 10.1)
    assert acts == [Action.GRAB] and m.phase is Phase.CARRY
    assert m.release_at_s == pytest.approx(20.0, abs=0.02)
    assert any("plan: no plan" in e for _, e in m.events)


def test_takeoff_reference_is_smooth_and_reaches_target():
    # GIVEN a mission started at the origin
    m = DeliveryMission()
    t0 = _fly_to_offboard(m)
    # WHEN sampling the reference
    r0, rmid, rend = m.reference(t0), m.reference(t0 + 1.5), m.reference(t0 + 3.0)
    # THEN it starts at rest at the origin, is halfway at mid-time, and ends at the target at rest
    assert r0.pos_m == pytest.approx((0, 0, 0)) and r0.vel_m_s == pytest.approx((0, 0, 0))
    assert rmid.pos_m == pytest.approx((0.5, 0.5, 0.5))
    assert rend.pos_m == pytest.approx((1, 1, 1)) and rend.vel_m_s == pytest.approx((0, 0, 0), abs=1e-9)


@pytest.mark.parametrize("s", [0.0, 0.25, 0.5, 0.9, 1.0])
def test_min_jerk_derivatives_match_finite_differences(s):
    h = 1e-6
    p, dp, ddp = min_jerk(s)
    if 0 < s < 1:
        assert dp == pytest.approx((min_jerk(s + h)[0] - min_jerk(s - h)[0]) / (2 * h), rel=1e-4, abs=1e-6)
        assert ddp == pytest.approx((min_jerk(s + h)[1] - min_jerk(s - h)[1]) / (2 * h), rel=1e-4, abs=1e-5)
    assert 0.0 <= p <= 1.0


def test_autopilot_leaving_offboard_hands_back():
    # GIVEN a mission in flight
    m = DeliveryMission()
    t = _fly_to_offboard(m)
    m.step(t + 1, (0.3, 0.3, 0.3), armed=True, offboard=True, on_ground=False)
    # WHEN telemetry shows the autopilot left OFFBOARD
    acts = m.step(t + 1.01, (0.3, 0.3, 0.3), armed=True, offboard=False, on_ground=False)
    # THEN the mission hands back and stops commanding
    assert acts == [] and m.phase is Phase.HANDED_BACK and not m.flying and m.finished


def test_geofence_breach_requests_autopilot_land():
    m = DeliveryMission()
    t = _fly_to_offboard(m)
    acts = m.step(t + 4, (9.0, 1.0, 1.0), armed=True, offboard=True, on_ground=False)
    assert acts == [Action.REQUEST_LAND] and m.phase is Phase.ABORT_LAND
    m.action_done(Action.REQUEST_LAND, True, t + 4.1)
    assert m.phase is Phase.HANDED_BACK and "geofence" in m.reason


def test_non_finite_position_aborts():
    m = DeliveryMission()
    t = _fly_to_offboard(m)
    acts = m.step(t + 4, (math.nan, 1.0, 1.0), armed=True, offboard=True, on_ground=False)
    assert acts == [Action.REQUEST_LAND]


def test_repeated_invalid_control_aborts_but_single_glitch_does_not():
    m = DeliveryMission(MissionConfig(max_invalid_steps=3))
    t = _fly_to_offboard(m)
    assert m.control_valid(False, t, "nan") == []
    assert m.control_valid(True, t) == []
    assert m.control_valid(False, t) == [] and m.control_valid(False, t) == []
    assert m.control_valid(False, t, "nan") == [Action.REQUEST_LAND]


def test_unplanned_ground_contact_is_a_crash():
    # GIVEN the paper's case 1: the drone sinks to the floor after the grasp
    m = DeliveryMission()
    t = _fly_to_offboard(m)
    # WHEN the altitude reaches the floor while carrying
    acts = m.step(t + 7, (1.0, 1.0, 0.0), armed=True, offboard=True, on_ground=True)
    # THEN it is a crash and the motors are cut
    assert m.phase is Phase.CRASHED and acts == [Action.DISARM]


def test_link_loss_then_restore_without_resume_hands_back():
    m = DeliveryMission()
    t = _fly_to_offboard(m)
    m.link_lost(t + 2)
    assert m.phase is Phase.LINK_LOST and not m.flying
    m.link_restored(t + 4, resumed=False)
    assert m.phase is Phase.HANDED_BACK


def test_arming_refused_fails_mission():
    m = DeliveryMission()
    m.step(0.0, (0, 0, 0), armed=False, offboard=False, on_ground=True)
    m.action_done(Action.ARM, False, 0.1, "TEMPORARILY_REJECTED")
    assert m.phase is Phase.FAILED and "arming refused" in m.reason


@pytest.mark.parametrize("bad, match", [
    ({"grasp_time_s": 20.0}, "grasp_time_s"),
    ({"landing_speed_m_s": 0.0}, "landing_speed"),
    ({"nonsense": 1}, "unknown key"),
    ({"geofence_radius_m": -1.0}, "geofence_radius_m"),
    ({"geofence_radius_m": 0.0}, "geofence_radius_m"),
    ({"ready_timeout_s": -5.0}, "ready_timeout_s"),
    ({"geofence_max_alt_m": 0.5}, "geofence_max_alt_m"),
    ({"plan_lead_s": -1.0}, "plan_lead_s"),
    ({"max_invalid_steps": 0}, "max_invalid_steps"),
])
def test_mission_config_rejects_bad_values(bad, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(MissionConfig, bad)
