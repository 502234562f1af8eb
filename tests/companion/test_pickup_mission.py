"""The pickup mission's state machine on synthetic telemetry: grab waiting, lift, touchdown, refusal."""

from __future__ import annotations

import math

import pytest

from companion.mission import Action, MissionConfig, Phase
from companion.pickup import PickupConfig, PickupMission

DT = 0.01


class Run:
    """Steps a PickupMission as the flight loop does: the vehicle follows the reference exactly and
    sends ``thrust(t, phase)``; actions are acknowledged ``ack_after_s`` after they start."""

    def __init__(self, pickup: PickupConfig | None = None, *, ack_after_s: float = 0.0, thrust=None) -> None:
        self.m = PickupMission(MissionConfig(), pickup or PickupConfig())
        self.t = 0.0
        self.ack_after_s = ack_after_s
        self.thrust = thrust or (lambda t, phase: 0.5)
        self.pending: list[tuple[float, Action]] = []
        self.started: list[tuple[float, Action]] = []
        self.armed, self.offboard = False, False
        self.load_cell_kg = None   # a load cell's reading per phase (kg), or none

    def z_offset_m(self, t_vehicle_s: float) -> float:
        """The vehicle's height off the reference (m; here none: it follows exactly)."""
        return 0.0

    def _start(self, actions, now):
        for a in actions:
            self.started.append((self.m.mission_time_s(now), a))
            if a is Action.CAPTURE:
                self.m.plan_done(now)
                continue
            self.pending.append((now + (self.ack_after_s if a in (Action.GRAB, Action.RELEASE) else 0.0), a))

    def until(self, stop, limit_s: float = 60.0) -> None:
        m = self.m
        while not stop(self) and self.t < limit_s:
            now = self.t
            for due, a in [p for p in self.pending if p[0] <= now]:
                self.pending.remove((due, a))
                if a is Action.ARM:
                    self.armed = True
                if a is Action.START_OFFBOARD:
                    self.offboard = True
                if a is Action.DISARM:
                    self.armed = False
                self._start(m.action_done(a, True, now), now)
            pos = m.reference(now).pos_m if m.t0_vehicle_s is not None else (0.0, 0.0, 0.0)
            if m.t0_vehicle_s is not None:
                pos = (pos[0], pos[1], pos[2] + self.z_offset_m(now))
            if self.load_cell_kg is not None:
                m.observe_load_cell(self.load_cell_kg(m.phase))
            self._start(m.step(now, pos, armed=self.armed, offboard=self.offboard,
                               on_ground=m.phase is Phase.DISARM), now)
            if m.flying:
                m.observe_control(now, self.thrust(m.mission_time_s(now), m.phase), True)
            self.t = round(self.t + DT, 9)


def test_grab_waits_for_the_final_ack_and_the_jaws_then_pulls_and_lifts():
    # GIVEN PX4-style acks 1.0 s after the grab and jaws counted closed after 0.8 s
    run = Run(PickupConfig(jaw_close_s=0.8, pull_s=0.5), ack_after_s=1.0)
    run.until(lambda r: r.m.phase is Phase.PULL)
    m = run.m
    # THEN the pull starts with the ack (1.0 s after the grab), not with the jaws' 0.8 s
    assert m.times["pull"] - m.times["grab"] == pytest.approx(1.0, abs=2 * DT)
    run.until(lambda r: r.m.phase is Phase.LIFT)
    assert m.times["lift"] - m.times["pull"] == pytest.approx(0.5, abs=2 * DT)
    # AND the lift rises lift_height_m on a min-jerk profile of 1.875 h / v
    t0 = run.t
    run.until(lambda r: r.t >= t0 + m.pickup.lift_duration_s / 2)
    assert m.reference(run.t).pos_m[2] == pytest.approx(1.25, abs=0.01)
    assert m.reference(run.t).vel_m_s[2] == pytest.approx(0.5, abs=0.01)


def test_set_down_detects_touchdown_from_the_thrust_and_delivers():
    # GIVEN a carried box whose weight the thrust shows until the descent reaches the drop shelf
    def thrust(t, phase):
        if phase is Phase.PLACE and run.m.reference(run.t).pos_m[2] < 1.0:
            return 0.5  # the shelf carries the box: the vehicle's own hover thrust
        return 0.7 if run.m.times["lift"] < t else 0.5

    run = Run(thrust=thrust)
    run.until(lambda r: r.m.finished)
    m = run.m
    # THEN touchdown came from the thrust, 0.5 s after it fell under 0.9 of the hover's, then the
    # release, the climb, the landing: delivered
    assert m.touchdown_how == "touchdown (thrust)"
    assert m.final_outcome(crashed=False) == "delivered"
    assert [a for _, a in run.started].count(Action.RELEASE) == 1
    assert m.times["climb"] > m.times["release"] > m.times["place"]


def test_a_box_too_heavy_for_the_margin_is_refused_before_the_grab():
    # GIVEN a 1.2 kg vehicle hovering at 0.5 and a predicted 1.3 kg box (hover 1.04 > 0.9)
    run = Run()
    run.m.set_prediction(1.3)
    run.until(lambda r: r.m.finished)
    # THEN no grab is sent and the outcome is refused
    assert Action.GRAB not in [a for _, a in run.started]
    assert run.m.final_outcome(crashed=False) == "refused"


def test_a_lift_held_at_the_thrust_limit_is_a_snag_and_releases():
    # GIVEN a lift whose thrust sits at full from the pull on (the box will not come)
    run = Run(thrust=lambda t, phase: 1.0 if phase in (Phase.PULL, Phase.LIFT) else 0.5)
    run.until(lambda r: r.m.finished)
    m = run.m
    # THEN the stall releases within the pull, the drone climbs away and lands: snag
    assert m.final_outcome(crashed=False) == "snag"
    assert m.times["release"] - m.times["pull"] == pytest.approx(0.3, abs=3 * DT)
    assert not math.isnan(m.times["climb"])
    assert any("snag: thrust" in text for _, text in m.events)


# ----------------------------------------------------------------------------- the label's check
def _carrying(box_kg: float):
    """Thrust of a 1.2 kg vehicle hovering at 0.5 that carries ``box_kg`` from the lift on."""
    return lambda t, phase: 0.5 * (1.0 + box_kg / 1.2) if phase in (Phase.LIFT, Phase.CARRY) else 0.5


@pytest.mark.parametrize("declared_kg, outcome", [(0.48, "consistent"), (0.45, "consistent"), (0.2, "refused"),
                                                  (0.8, "refused")])
def test_the_label_is_checked_against_the_load_once_the_box_hangs(declared_kg, outcome):
    # GIVEN a 0.48 kg box the thrust shows once lifted, its label declaring declared_kg (the check
    # before lift-off off: its own tests are below)
    run = Run(PickupConfig(label_early=False), thrust=_carrying(0.48))
    run.m.set_prediction(declared_kg)
    run.m.set_label(declared_kg, fallback_mass_kg=0.5)
    assert run.m.label_check_outcome == "not_checked"
    # WHEN the lift has settled
    run.until(lambda r: r.m.phase is Phase.CARRY)
    # THEN the check agrees with a label within max(0.05 kg, 10 %), refuses one more than a class off
    assert run.m.label_check_outcome == outcome
    assert run.m.label_check.measured_mass_kg == pytest.approx(0.48, abs=0.01)
    assert run.m.label_refused is (outcome == "refused")
    # AND a refused label leaves the prediction to the fallback (the CNN's class), the flight goes on
    assert run.m.expected_mass_kg == pytest.approx(0.5 if outcome == "refused" else declared_kg)


def test_a_label_declaring_a_heavy_box_is_refused_rather_than_calling_a_light_box_missed():
    # GIVEN a 0.1 kg box whose label declares 0.5 kg; the CNN said class 1 (0.1 kg)
    run = Run(thrust=_carrying(0.1))
    run.m.set_prediction(0.5)
    run.m.set_label(0.5, fallback_mass_kg=0.1)
    run.until(lambda r: r.m.finished)
    # THEN the label is refused and the missed rule judges against the CNN's 0.1 kg, not the label's
    # 0.5 kg (0.1 < 0.3 x 0.5 would have called the box in the jaws missed): delivered
    assert run.m.label_check_outcome == "refused"
    assert run.m.final_outcome(crashed=False) == "delivered"
    # AND without the label the same flight is called missed (the rule trusts the prediction)
    ref = Run(thrust=_carrying(0.1))
    ref.m.set_prediction(0.5)
    ref.until(lambda r: r.m.finished)
    assert ref.m.final_outcome(crashed=False) == "missed" and ref.m.label_check_outcome == "no_label"


def _anchored(load_kg: float, *, from_phase: Phase = Phase.PULL):
    """Thrust of a 1.2 kg vehicle hovering at 0.5 holding ``load_kg`` from ``from_phase`` on."""
    order = (Phase.GRAB, Phase.PULL, Phase.LIFT, Phase.CARRY)
    return lambda t, phase: (0.5 * (1.0 + load_kg / 1.2) if phase in order[order.index(from_phase):] else 0.5)


class HeldRun(Run):
    """A Run whose vehicle stays at the pick height through the pull and the lift (the box, or a
    wedge, holds it down) until ``released_s`` into the lift, then follows the reference; plus
    ``bob_m`` of a 4 Hz sine in the grab and the pull."""

    def __init__(self, *args, released_s: float = math.inf, bob_m: float = 0.0, **kw) -> None:
        super().__init__(*args, **kw)
        self.released_s = released_s
        self.bob_m = bob_m

    def z_offset_m(self, t_vehicle_s: float) -> float:
        m = self.m
        if m.phase is Phase.LIFT and m.time_in_phase_s(t_vehicle_s) < self.released_s:
            return m.pick_height_m - m.reference(t_vehicle_s).pos_m[2]
        if m.phase in (Phase.GRAB, Phase.PULL):
            return self.bob_m * math.sin(2.0 * math.pi * 4.0 * t_vehicle_s)
        return 0.0


@pytest.mark.parametrize("declared_kg, refused", [(0.2, True), (0.3, True), (0.38, False), (0.48, False)])
def test_a_load_above_the_label_before_lift_off_refuses_it_there(declared_kg, refused):
    # GIVEN the vehicle held at the pick height through the pull and 0.6 s of the lift while its
    # thrust shows 0.48 kg on the gripper from the pull on (a box still on its shelf can hang no
    # more than its weight on the gripper)
    run = HeldRun(thrust=_anchored(0.48), released_s=0.6)
    run.m.set_label(declared_kg, fallback_mass_kg=0.5)
    # WHEN the lift has settled
    run.until(lambda r: r.m.phase is Phase.CARRY)
    m = run.m
    # THEN a label more than its tolerance plus the early margin (0.05 + 0.05 kg) under the load is
    # refused before the box could have left, in the pull, with the load as a lower bound
    if refused:
        assert m.label_check_outcome == "refused" and m.label_check.bound == "at_least"
        at_s, stage = m.label_check_at
        assert stage == "pull" and at_s < m.times["lift"]
        assert declared_kg + 0.1 < m.label_check.measured_mass_kg <= 0.48 + 1e-9   # the first mean over the bound
        assert any("label refused (pull)" in text for _, text in m.events)
    # AND a label within that is left to the check on the hanging box (which agrees or refuses it
    # by the tolerance alone)
    else:
        assert m.label_check_at[1] == "held" and m.label_check.bound == "value"


def test_the_early_check_ends_with_the_pull():
    # GIVEN a label declaring 0.2 kg and a thrust showing 0.48 kg only from the lift on (the vehicle
    # climbing as the load comes: its thrust also accelerates it and the box)
    run = Run(thrust=_anchored(0.48, from_phase=Phase.LIFT))
    run.m.set_label(0.2, fallback_mass_kg=0.5)
    run.until(lambda r: r.m.phase is Phase.CARRY)
    # THEN no early verdict judged the lift: the hanging box's check refused the label, on its weight
    assert run.m.label_check_at[1] == "held" and run.m.label_check.bound == "value"
    assert run.m.label_check.measured_mass_kg == pytest.approx(0.48, abs=0.01)
    assert run.m.label_check_at[0] > run.m.times["lift"] + run.m.lift_duration_s


def test_the_early_check_does_not_judge_a_vehicle_that_moves():
    # GIVEN the load of test_a_load_above_the_label_before_lift_off_refuses_it_there (0.48 kg from
    # the pull on, a 0.2 kg label) but the vehicle bobbing 8 mm peak to peak at 4 Hz about the pick
    # height through the grab and the pull: its thrust then also accelerates it
    run = HeldRun(thrust=_anchored(0.48), released_s=0.6, bob_m=0.004)
    run.m.set_label(0.2, fallback_mass_kg=0.5)
    run.until(lambda r: r.m.phase is Phase.CARRY)
    # THEN no verdict in the grab or the pull (the hanging check decides)
    assert run.m.label_check_at[1] not in ("grab", "pull")
    # AND with the stillness threshold above the bobbing, the same flight is judged in the pull
    loose = HeldRun(PickupConfig(label_early_still_m=0.009), thrust=_anchored(0.48), released_s=0.6, bob_m=0.004)
    loose.m.set_label(0.2, fallback_mass_kg=0.5)
    loose.until(lambda r: r.m.phase is Phase.CARRY)
    assert loose.m.label_check_at[1] == "pull"


def test_a_load_cell_reading_refuses_a_label_before_lift_off():
    # GIVEN a load cell read from before the mission's first step on (0 until the pull, then
    # 0.48 kg), the thrust showing nothing (the cell is what the mission trusts), a 0.2 kg label
    run = HeldRun(released_s=0.6)
    run.load_cell_kg = lambda phase: 0.48 if phase in (Phase.PULL, Phase.LIFT, Phase.CARRY) else 0.0
    run.m.observe_load_cell(0.0)
    run.m.set_label(0.2, fallback_mass_kg=0.5)
    run.until(lambda r: r.m.phase is Phase.CARRY)
    # THEN the cell's delayed reading refused the label in the pull, at the cell's load
    assert run.m.label_check_at[1] == "pull" and run.m.label_check.bound == "at_least"
    assert run.m.label_check.measured_mass_kg == pytest.approx(0.48)
    assert run.m.label_check_at[0] >= run.m.times["pull"] + run.m.pickup.label_early_delay_s - 1e-9


def test_the_mission_refuses_a_bad_motor_model():
    with pytest.raises(Exception, match="motor_time_constant_s"):
        PickupMission(MissionConfig(), PickupConfig(), motor_time_constant_s=-0.01)


def test_a_snag_refuses_a_label_under_the_load_it_held():
    # GIVEN a wedged box: the thrust at full from the pull on, the vehicle held at the pick height;
    # the label declares 0.4 kg (the load held is the wedge's, far above any box)
    run = HeldRun(thrust=lambda t, phase: 1.0 if phase in (Phase.PULL, Phase.LIFT) else 0.5,
                  pickup=PickupConfig(label_early_rise_m=0.5))
    run.m.set_label(0.4, fallback_mass_kg=0.5)
    run.until(lambda r: r.m.finished)
    # THEN the stall released it (snag) and the label was refused on the load held
    assert run.m.final_outcome(crashed=False) == "snag"
    assert run.m.label_check_outcome == "refused" and run.m.label_check.bound == "at_least"
    assert run.m.label_check_at[1] in ("pull", "snag")
    assert run.m.label_check.measured_mass_kg > 0.4 + 0.1


def test_a_pull_plans_lift_off_bound_refuses_a_label_declaring_more():
    # GIVEN a mission in the pull with a 0.45 kg label
    run = Run()
    run.m.set_label(0.45, fallback_mass_kg=0.3)
    run.until(lambda r: r.m.phase is Phase.PULL)
    # WHEN the pull plan reports the box left its shelf at a pull of no more than 0.42 kg: nothing
    # (within the tolerance); then at no more than 0.3 kg: refused, the prediction the CNN's
    run.m.bound_label(0.42)
    assert run.m.label_check is None
    run.m.bound_label(0.3)
    assert run.m.label_check_outcome == "refused" and run.m.label_check.bound == "at_most"
    assert run.m.label_check_at[1] == "lift_off" and run.m.expected_mass_kg == pytest.approx(0.3)
    # AND a later bound or check changes nothing (the first refusal decides)
    run.m.bound_label(0.1)
    assert run.m.label_check.measured_mass_kg == pytest.approx(0.3)
    # AND bad input decides nothing
    other = Run()
    other.m.set_label(0.45)
    other.until(lambda r: r.m.phase is Phase.PULL)
    other.m.bound_label(math.nan)
    assert other.m.label_check is None


def test_a_flight_refused_at_the_grab_never_checks_its_label():
    # GIVEN a label declaring a box too heavy for the margin
    run = Run()
    run.m.set_prediction(1.3)
    run.m.set_label(1.3)
    run.until(lambda r: r.m.finished)
    # THEN refused before the grab; the label was never checked
    assert run.m.final_outcome(crashed=False) == "refused" and run.m.label_check_outcome == "not_checked"


@pytest.mark.parametrize("declared, fallback, match", [(0.0, None, "declared_mass_kg"), (math.nan, None, "declared"),
                                                        (0.3, -0.1, "fallback_mass_kg"),
                                                        (0.3, math.inf, "fallback_mass_kg")])
def test_set_label_refuses_bad_masses(declared, fallback, match):
    with pytest.raises(ValueError, match=match):
        PickupMission(MissionConfig(), PickupConfig()).set_label(declared, fallback_mass_kg=fallback)
