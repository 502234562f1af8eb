"""The pickup world on the wire: PX4's and ArduPilot's gripper acks, the WINCH_STATUS load cell."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mav

from sitl_stub.autopilot import AutopilotOptions
from sitl_stub.load_cell import LoadCell
from sitl_stub.params import LoadCellParams, StubParams
from tests.stub.test_autopilot import PERIOD_S, Harness


def _acks_over(h: Harness, seconds: float) -> list[tuple[float, int]]:
    out = []
    for _ in range(int(round(seconds / PERIOD_S))):
        h.ap.control(h.sim.time_s)
        out += [(h.sim.time_s, m.result) for m in h.ap.update(h.sim.time_s) + h.ap._take()
                if m.get_type() == "COMMAND_ACK"]
        h.sim.step(PERIOD_S)
    return out


@pytest.mark.parametrize("timeout_s", [0.3, 1.0])
def test_px4_acks_accepted_after_pd_gripper_to_whatever_the_jaws_do(wire, timeout_s):
    # GIVEN the pickup world with PX4's acks, PD_GRIPPER_TO = timeout_s and jaws that close in 0.6 s
    h = Harness(wire, AutopilotOptions(gripper_ack="px4"), scenario="pickup", pd_gripper_to_s=timeout_s,
                pickup=StubParams().pickup.__class__(close_time_s=0.6))
    # WHEN GRAB arrives THEN IN_PROGRESS at once and ACCEPTED PD_GRIPPER_TO later (not at the jaws' 0.6 s)
    first = [m.result for m in h.command(211, 1, 1) if m.get_type() == "COMMAND_ACK"]
    assert first == [mav.MAV_RESULT_IN_PROGRESS]
    acks = _acks_over(h, 1.5)
    assert [r for _, r in acks] == [mav.MAV_RESULT_ACCEPTED]
    assert acks[0][0] == pytest.approx(timeout_s, abs=PERIOD_S + 1e-9)
    # AND PD_GRIPPER_TO is served as a PX4 parameter
    assert h.ap.params.pd_gripper_to_s == timeout_s


def test_ardupilot_acks_accepted_at_once(wire):
    # GIVEN ArduPilot's ack style WHEN GRAB and RELEASE arrive THEN ACCEPTED at once, nothing later
    h = Harness(wire, AutopilotOptions(gripper_ack="ardupilot"), scenario="pickup")
    assert h.ack(211, 1, 1) == mav.MAV_RESULT_ACCEPTED
    assert _acks_over(h, 1.0) == []
    assert h.ack(211, 1, 0) == mav.MAV_RESULT_ACCEPTED


def test_load_cell_reports_the_tension_in_kg_late_and_at_its_rate():
    # GIVEN a load cell at 10 Hz with 0.1 s of delay, fed a tension step of 9.81 N at t = 1 s
    cell = LoadCell(LoadCellParams(enabled=True, rate_hz=10.0, delay_s=0.1), 9.81, seed=0)
    out = []
    for k in range(300):
        t = k * 0.01
        msg = cell.message(t, 9.81 if t >= 1.0 else 0.0)
        if msg is not None:
            out.append((t, msg.tension))
    # THEN one message per 0.1 s, and the step shows 0.1 s late, in kg
    assert len(out) == 30
    assert all(kg == 0.0 for t, kg in out if t < 1.1 - 1e-9)
    assert all(kg == pytest.approx(1.0) for t, kg in out if t >= 1.1 - 1e-9)


def test_load_cell_is_off_by_default():
    # GIVEN the defaults THEN no WINCH_STATUS: most airframes have no load cell
    assert not StubParams().load_cell.enabled
