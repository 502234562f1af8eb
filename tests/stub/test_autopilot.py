"""The PX4 personality as a pure state machine: modes, arming, commands, setpoints, params, failsafes."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as mav

from sitl_stub.autopilot import FORCE_MAGIC, Autopilot, AutopilotOptions, LandedState, Mode, decode_custom_mode, encode_custom_mode
from sitl_stub.params import StubParams
from sitl_stub.sim import Simulator

PERIOD_S = 0.01


class Harness:
    """Simulator + autopilot advanced the way the server does it (control, step, update)."""

    def __init__(self, wire, options: AutopilotOptions | None = None, **params) -> None:
        self.params = StubParams(**params)
        self.sim = Simulator(self.params, seed=3)
        self.ap = Autopilot(self.sim, self.params, options)
        self.wire = wire
        self.texts: list[str] = []

    def _collect(self, out: list) -> list:
        self.texts += [m.text for m in out if m.get_type() == "STATUSTEXT"]
        return out

    def send(self, msg) -> list:
        return self._collect(self.ap.handle(self.wire(msg), self.sim.time_s))

    def command(self, command: int, *p: float, target=(1, 1)) -> list:
        p = list(p) + [0.0] * (7 - len(p))
        return self.send(mav.MAVLink_command_long_message(target[0], target[1], command, 0, *p))

    def ack(self, command: int, *p: float) -> int:
        acks = [m for m in self.command(command, *p) if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        return acks[0].result

    def setpoint(self, thrust=0.0, q=(1.0, 0.0, 0.0, 0.0), type_mask=7, rates=(0.0, 0.0, 0.0)) -> list:
        return self.send(mav.MAVLink_set_attitude_target_message(0, 1, 1, type_mask, list(q), *rates, thrust))

    def tick(self, n: int = 1) -> list:
        out = []
        for _ in range(n):
            self.ap.control(self.sim.time_s)
            self.sim.step(PERIOD_S)
            out += self.ap.update(self.sim.time_s)
        return self._collect(out)

    def stream(self, n: int, thrust=0.0) -> None:
        for _ in range(n):
            self.setpoint(thrust)
            self.tick()

    def fly_to(self, alt_m: float, n: int = 300) -> None:
        """Offboard climb on a simple altitude PD (thrust only)."""
        for _ in range(n):
            t = self.sim.truth()
            err = (-alt_m) - t.pos_ned_m[2]
            self.setpoint(min(1.0, max(0.0, 0.5 - 0.2 * err + 0.15 * t.vel_ned_m_s[2])))
            self.tick()

    def offboard_airborne(self, alt_m: float = 1.5) -> None:
        self.stream(5)
        assert self.ack(176, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
        assert self.ack(400, 1) == mav.MAV_RESULT_ACCEPTED
        self.fly_to(alt_m)


@pytest.fixture
def h(wire):
    return Harness(wire)


@pytest.mark.parametrize("mode, word", [(Mode.POSCTL, 3 << 16), (Mode.OFFBOARD, 6 << 16),
                                        (Mode.AUTO_LOITER, 4 << 16 | 3 << 24), (Mode.AUTO_LAND, 4 << 16 | 6 << 24),
                                        (Mode.STABILIZED, 7 << 16)])
def test_custom_mode_encoding_matches_px4(mode, word):
    # GIVEN a PX4 mode WHEN encoded THEN main << 16 | sub << 24, and it decodes back
    assert encode_custom_mode(mode) == word
    assert decode_custom_mode(word) == mode


def test_boots_disarmed_in_posctl_with_standby_heartbeat(h):
    # GIVEN a fresh autopilot WHEN its heartbeat is built
    hb = h.ap.heartbeat()
    # THEN quadrotor/PX4, POSCTL, custom-mode bit, not armed, standby
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4)
    assert decode_custom_mode(hb.custom_mode) == Mode.POSCTL
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mav.MAV_STATE_STANDBY
    assert h.ap.landed_state == LandedState.ON_GROUND


def test_arm_is_idempotent_and_sets_armed_flag(h):
    # GIVEN a disarmed vehicle WHEN ARM is sent twice (a client retry)
    first, second = h.ack(400, 1), h.ack(400, 1)
    # THEN both are ACCEPTED, the vehicle is armed and active, and it announced it once
    assert first == second == mav.MAV_RESULT_ACCEPTED
    hb = h.ap.heartbeat()
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mav.MAV_STATE_ACTIVE
    assert h.texts.count("Armed by external command") == 1
    # AND disarming on the ground works, twice too
    assert h.ack(400, 0) == h.ack(400, 0) == mav.MAV_RESULT_ACCEPTED
    assert not h.ap.armed and h.texts.count("Disarmed by external command") == 1


def test_ack_goes_to_the_sender_and_other_targets_are_ignored(h):
    # GIVEN a ground station (255/190) WHEN it sends an unknown command THEN UNSUPPORTED, addressed to it
    ack = [m for m in h.command(12345) if m.get_type() == "COMMAND_ACK"][0]
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    # WHEN a command names another system or component THEN nothing answers and nothing changes
    assert h.command(400, 1, target=(2, 1)) == [] and h.command(400, 1, target=(1, 50)) == []
    assert not h.ap.armed


@pytest.mark.parametrize("command, params", [
    (400, (math.nan, math.nan)), (176, (1.0, math.nan, math.nan)), (176, (math.nan, 6.0, 0.0)),
    (511, (math.nan, math.nan)), (512, (math.nan,)), (211, (math.nan, math.nan)), (410, (math.nan,) * 7),
])
def test_nan_parameters_are_answered_not_crashed(h, command, params):
    # GIVEN MAVSDK-style NaNs in unused (or used) parameters WHEN the command arrives
    result = h.ack(command, *params)
    # THEN a definite refusal or acceptance comes back and the vehicle stays disarmed in POSCTL
    assert result in (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED,
                      mav.MAV_RESULT_TEMPORARILY_REJECTED)
    assert not h.ap.armed and h.ap.mode == Mode.POSCTL


def test_offboard_needs_a_fresh_fast_stream(h):
    # GIVEN no setpoints WHEN OFFBOARD is requested THEN TEMPORARILY_REJECTED
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    # GIVEN setpoints at 1.25 Hz (slower than PX4's 2 Hz) THEN still rejected
    for _ in range(3):
        h.setpoint()
        h.tick(80)
    h.setpoint()
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    # GIVEN one setpoint 0.6 s old THEN rejected too
    h.tick(60)
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    # GIVEN a 100 Hz stream THEN accepted (disarmed is fine) and the mode really changes
    h.tick(120)
    h.stream(5)
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    assert h.ap.mode == Mode.OFFBOARD
    # GIVEN the stream stopped longer than COM_OF_LOSS_T ago WHEN re-entering after leaving THEN rejected
    assert h.ack(176, 1, 4, 3) == mav.MAV_RESULT_ACCEPTED
    h.tick(120)
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    # GIVEN a single fresh setpoint opening a new stream (MAVSDK: set once, then start) THEN accepted
    h.setpoint()
    h.tick(5)
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED


def test_set_mode_requires_custom_mode_bit(h):
    # GIVEN base_mode without the custom-mode flag WHEN switching to HOLD THEN DENIED, no change
    assert h.ack(176, 0, 4, 3) == mav.MAV_RESULT_DENIED and h.ap.mode == Mode.POSCTL
    # GIVEN pymavlink's base_mode 29 THEN accepted
    assert h.ack(176, 29, 4, 3) == mav.MAV_RESULT_ACCEPTED and h.ap.mode == Mode.AUTO_LOITER


def test_disarm_in_the_air_refused_unless_forced(h):
    # GIVEN a vehicle flying in offboard
    h.offboard_airborne()
    assert h.ap.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF)
    # WHEN a plain disarm arrives THEN TEMPORARILY_REJECTED and still armed
    assert h.ack(400, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED and h.ap.armed
    # WHEN forced with 21196 THEN ACCEPTED and disarmed
    assert h.ack(400, 0, FORCE_MAGIC) == mav.MAV_RESULT_ACCEPTED and not h.ap.armed


@pytest.mark.parametrize("kwargs", [
    dict(q=(math.nan, 0.0, 0.0, 0.0)), dict(q=(0.9, 0.0, 0.0, 0.0)), dict(q=(1.0, 0.1, 0.0, 0.0)),
    dict(thrust=1.5), dict(thrust=-0.1), dict(thrust=math.nan), dict(thrust=math.inf),
    dict(type_mask=128),  # attitude ignored, body rates wanted: not flown by the stub
    dict(type_mask=0, rates=(math.nan, 0.0, 0.0)),
])
def test_bad_setpoints_are_rejected_counted_and_not_proof_of_life(h, kwargs):
    # GIVEN a fresh autopilot WHEN one invalid setpoint arrives
    h.setpoint(**kwargs)
    # THEN it is counted as rejected, not as a valid setpoint, and OFFBOARD is still refused
    assert h.ap.rejected_setpoints == 1 and h.ap.valid_setpoints == 0
    assert h.ap.last_setpoint_s == -math.inf
    assert any("Setpoint rejected" in t for t in h.texts)


@pytest.mark.parametrize("kwargs", [dict(thrust=math.nan, type_mask=7 | 64), dict(q=(0.0, 0.0, 0.0, 0.0), type_mask=255),
                                    dict(q=(0.7071068, 0.0, 0.0, 0.7071068), thrust=1.0)])
def test_valid_setpoints_refresh_proof_of_life(h, kwargs):
    # GIVEN fields masked out (or a valid 90 deg yaw) WHEN the setpoint arrives THEN it counts as valid
    h.setpoint(**kwargs)
    assert h.ap.valid_setpoints == 1 and h.ap.rejected_setpoints == 0
    assert h.ap.last_setpoint_s == h.sim.time_s


def test_gripper_grab_release_idempotent(h):
    # GIVEN the default immediate acking WHEN GRAB is sent twice
    assert h.ack(211, 1, 1) == h.ack(211, 1, 1) == mav.MAV_RESULT_ACCEPTED
    # THEN the box is attached once (one announcement, one transient)
    assert h.sim.payload_attached and h.texts.count("Gripper: grabbing") == 1
    h.tick(200)
    assert h.sim.payload_force_n == pytest.approx(0.5 * 9.81, rel=1e-6)
    # WHEN RELEASE THEN detached, and an unknown action is DENIED
    assert h.ack(211, 1, 0) == mav.MAV_RESULT_ACCEPTED and not h.sim.payload_attached
    assert h.ack(211, 1, 7) == mav.MAV_RESULT_DENIED


def test_gripper_px4_acking_in_progress_then_accepted(wire):
    # GIVEN PX4-faithful gripper acks WHEN GRAB arrives
    h = Harness(wire, AutopilotOptions(gripper_ack="px4", payload_mass_kg=0.3))
    out = h.command(211, 1, 1)
    # THEN IN_PROGRESS at once ...
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [mav.MAV_RESULT_IN_PROGRESS]
    # ... and ACCEPTED, addressed to the requester, once actuation ends (0.5 s)
    acks = []
    for _ in range(60):
        h.ap.control(h.sim.time_s)
        acks += [m for m in h.ap.update(h.sim.time_s) + h.ap._take() if m.get_type() == "COMMAND_ACK"]
        h.sim.step(PERIOD_S)
    assert [(a.result, a.target_system) for a in acks] == [(mav.MAV_RESULT_ACCEPTED, 255)]
    h.tick(150)
    assert h.sim.payload_force_n == pytest.approx(0.3 * 9.81, rel=1e-6)


def _param_values(out):
    return {m.param_id: m for m in out if m.get_type() == "PARAM_VALUE"}


def test_param_list_read_set_with_px4_types(h):
    # GIVEN the parameter table WHEN listed THEN PX4 names, count and types
    values = _param_values(h.send(mav.MAVLink_param_request_list_message(1, 1)))
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND", "COM_DISARM_PRFLT", "MPC_THR_HOVER"} <= set(values)
    assert all(v.param_count == len(values) for v in values.values())
    assert values["COM_OF_LOSS_T"].param_type == mav.MAV_PARAM_TYPE_REAL32
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert values["COM_OBL_RC_ACT"].param_type == mav.MAV_PARAM_TYPE_INT32
    # WHEN a float is set THEN PARAM_VALUE echoes it and the behaviour uses it
    out = _param_values(h.send(mav.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.5, mav.MAV_PARAM_TYPE_REAL32)))
    assert out["COM_OF_LOSS_T"].param_value == pytest.approx(0.5) and h.ap.params.com_of_loss_t_s == 0.5
    # WHEN an int32 is set bytewise (as MAVSDK does for PX4) THEN it decodes to the integer
    wire_4 = struct.unpack("<f", struct.pack("<i", 4))[0]
    out = _param_values(h.send(mav.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", wire_4, mav.MAV_PARAM_TYPE_INT32)))
    assert struct.unpack("<i", struct.pack("<f", out["COM_OBL_RC_ACT"].param_value))[0] == 4
    assert h.ap.params.com_obl_rc_act == 4
    # AND it reads back by name and by index
    by_name = _param_values(h.send(mav.MAVLink_param_request_read_message(1, 1, b"COM_OBL_RC_ACT", -1)))
    assert by_name["COM_OBL_RC_ACT"].param_index == h.ap.params.index_of("COM_OBL_RC_ACT")


@pytest.mark.parametrize("name, value", [(b"COM_OF_LOSS_T", math.nan), (b"COM_OF_LOSS_T", -3.0), (b"MPC_THR_HOVER", 0.95)])
def test_bad_param_values_are_refused(h, name, value):
    # GIVEN a NaN or out-of-range value WHEN set THEN the old value is kept and echoed, with a warning
    before = _param_values(h.send(mav.MAVLink_param_request_read_message(1, 1, name, -1)))[name.decode()].param_value
    out = _param_values(h.send(mav.MAVLink_param_set_message(1, 1, name, value, mav.MAV_PARAM_TYPE_REAL32)))
    assert out[name.decode()].param_value == before
    assert any(t.startswith("Param rejected") for t in h.texts)


def test_preflight_auto_disarm_after_com_disarm_prflt(h):
    # GIVEN an armed vehicle that never takes off
    assert h.ack(400, 1) == mav.MAV_RESULT_ACCEPTED
    # WHEN 9.9 s pass THEN still armed; WHEN 10.1 s THEN disarmed by the preflight rule
    h.tick(990)
    assert h.ap.armed
    h.tick(20)
    assert not h.ap.armed and "Disarmed by auto preflight disarming" in h.texts


@pytest.mark.parametrize("action, mode", [(0, Mode.POSCTL), (4, Mode.AUTO_LAND), (5, Mode.AUTO_LOITER)])
def test_offboard_loss_switches_after_com_of_loss_t(wire, action, mode):
    # GIVEN offboard flight with COM_OBL_RC_ACT = action
    h = Harness(wire, com_obl_rc_act=action)
    h.offboard_airborne()
    t_last = h.sim.time_s
    h.setpoint(0.5)
    # WHEN the stream stops THEN OFFBOARD holds until COM_OF_LOSS_T, then the action's mode, critical status
    steps = 0
    while h.ap.mode == Mode.OFFBOARD:
        h.tick()
        steps += 1
        assert steps < 200
    assert h.ap.mode == mode
    assert h.sim.time_s - t_last == pytest.approx(1.0, abs=0.011 + 1e-9)
    assert h.ap.system_status == mav.MAV_STATE_CRITICAL
    assert "Failsafe activated: no offboard signal" in h.texts


def test_land_mode_descends_near_land_speed_then_disarms(h):
    # GIVEN a vehicle at 1.5 m WHEN LAND is commanded
    h.offboard_airborne(1.5)
    assert h.ack(176, 1, 4, 6) == mav.MAV_RESULT_ACCEPTED
    speeds = []
    for _ in range(1200):
        h.tick()
        t = h.sim.truth()
        if -t.pos_ned_m[2] < 1.0 and not t.on_ground:
            speeds.append(t.vel_ned_m_s[2])
        if not h.ap.armed:
            break
    # THEN it descends at about MPC_LAND_SPEED (0.7 m/s), touches down without a crash, and disarms
    assert speeds and sum(speeds) / len(speeds) == pytest.approx(0.7, abs=0.1)
    assert not h.sim.crashed and not h.ap.armed
    assert "Disarmed by landing" in h.texts


def test_position_hold_holds_altitude_with_a_payload(wire):
    # GIVEN a vehicle hovering at 1.5 m in POSCTL (the stub's own controller)
    h = Harness(wire)
    h.offboard_airborne(1.5)
    assert h.ack(176, 1, 3, 0) == mav.MAV_RESULT_ACCEPTED
    h.tick(300)
    alt0 = -h.sim.truth().pos_ned_m[2]
    # WHEN a 0.5 kg box is grabbed and 6 s pass THEN the integrator recovers the altitude
    assert h.ack(211, 1, 1) == mav.MAV_RESULT_ACCEPTED
    h.tick(600)
    assert -h.sim.truth().pos_ned_m[2] == pytest.approx(alt0, abs=0.1)
    assert h.ap.applied_thrust == pytest.approx(0.5 * 1.7 / 1.2, abs=0.03)


def test_offboard_position_setpoints_are_flown(h):
    # GIVEN a stream of SET_POSITION_TARGET_LOCAL_NED to (1, -0.5, -1.2) m NED with yaw 0.3 rad
    def send():
        return h.send(mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000 & ~1024, 1.0, -0.5, -1.2,
            0, 0, 0, 0, 0, 0, 0.3, 0))
    for _ in range(5):
        send()
        h.tick()
    # WHEN offboard is entered and the vehicle armed, and 6 s pass
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    assert h.ack(400, 1) == mav.MAV_RESULT_ACCEPTED
    for _ in range(600):
        send()
        h.tick()
    # THEN it is at the target with the heading, and no setpoint was rejected
    t = h.sim.truth()
    assert t.pos_ned_m == pytest.approx([1.0, -0.5, -1.2], abs=0.05)
    assert t.euler_rad[2] == pytest.approx(0.3, abs=0.02)
    assert h.ap.rejected_setpoints == 0


@pytest.mark.parametrize("frame, mask, xyz", [(mav.MAV_FRAME_BODY_NED, 0, (0.0, 0.0, -1.0)),
                                              (mav.MAV_FRAME_LOCAL_NED, 0b111, (0.0, 0.0, -1.0)),
                                              (mav.MAV_FRAME_LOCAL_NED, 0, (math.nan, 0.0, -1.0))])
def test_unflown_position_setpoints_are_rejected(h, frame, mask, xyz):
    # GIVEN a body-frame, velocity-only or NaN position setpoint WHEN it arrives THEN rejected and counted
    h.send(mav.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask | 1024, *xyz, 0, 0, 0, 0, 0, 0, 0, 0))
    assert h.ap.rejected_setpoints == 1 and h.ap.valid_setpoints == 0


def test_failsafe_hold_with_payload_is_bumpless(wire):
    # GIVEN offboard hover at 1.5 m carrying a 0.5 kg box, on a PI thrust loop
    h = Harness(wire)
    h.offboard_airborne(1.5)
    assert h.ack(211, 1, 1) == mav.MAV_RESULT_ACCEPTED
    integral = 0.0
    for _ in range(800):
        t = h.sim.truth()
        err = -1.5 - t.pos_ned_m[2]
        integral += 0.01 * err
        h.setpoint(min(1.0, max(0.0, 0.5 - 0.25 * err + 0.2 * t.vel_ned_m_s[2] - 0.3 * integral)))
        h.tick()
    alt0 = -h.sim.truth().pos_ned_m[2]
    # WHEN the stream stops and Position hold takes over
    lowest = alt0
    for _ in range(300):
        h.tick()
        lowest = min(lowest, -h.sim.truth().pos_ned_m[2])
    # THEN it takes over from the thrust in use: the box does not make it sag
    assert h.ap.mode == Mode.POSCTL
    assert alt0 - lowest < 0.05


def test_offboard_loss_while_disarmed_leaves_offboard_without_critical_state(h):
    # GIVEN a disarmed vehicle in OFFBOARD WHEN its stream stops THEN POSCTL, standby (not critical)
    h.stream(5)
    assert h.ack(176, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    h.tick(110)
    assert h.ap.mode == Mode.POSCTL and h.ap.system_status == mav.MAV_STATE_STANDBY


def _hover_with_box(h: Harness, alt_m: float = 1.5) -> None:
    """Offboard hover at ``alt_m`` carrying a 0.5 kg box, on a PI thrust loop."""
    h.offboard_airborne(alt_m)
    assert h.ack(211, 1, 1) == mav.MAV_RESULT_ACCEPTED
    integral = 0.0
    for _ in range(800):
        t = h.sim.truth()
        err = -alt_m - t.pos_ned_m[2]
        integral += 0.01 * err
        h.setpoint(min(1.0, max(0.0, 0.5 - 0.25 * err + 0.2 * t.vel_ned_m_s[2] - 0.3 * integral)))
        h.tick()


def _touchdown_speed(h: Harness, max_ticks: int) -> float | None:
    """Tick until disarmed; the downward speed at the first ground contact (None if none)."""
    speed = None
    for _ in range(max_ticks):
        before = h.sim.truth()
        h.tick()
        if speed is None and h.sim.truth().on_ground and not before.on_ground:
            speed = before.vel_ned_m_s[2]
        if not h.ap.armed:
            break
    return speed


@pytest.mark.parametrize("handover", ["land", "hold"])
@pytest.mark.parametrize("last_s", [0.01, 0.2])
@pytest.mark.parametrize("last_thrust", [0.0, 0.24, 0.5, 0.75, 1.0])
def test_handover_from_any_last_setpoint_touches_down_below_crash_speed(wire, last_thrust, last_s, handover):
    # GIVEN offboard hover with a 0.5 kg box (hover thrust ~0.7), then a last setpoint held for
    # last_s (which leaves the vehicle climbing or sinking at up to ~2 m/s)
    h = Harness(wire)
    _hover_with_box(h)
    for _ in range(round(last_s / PERIOD_S)):
        h.setpoint(last_thrust)
        h.tick()
    vz0 = h.sim.truth().vel_ned_m_s[2]
    # WHEN the stub's own controller takes over: Land directly, or Hold for 3 s and then Land
    if handover == "hold":
        assert h.ack(176, 1, 4, 3) == mav.MAV_RESULT_ACCEPTED
        lowest = math.inf
        for _ in range(300):
            h.tick()
            lowest = min(lowest, -h.sim.truth().pos_ned_m[2])
        assert lowest > 0.3, f"hold sank to {lowest:.2f} m (vz at hand-over {vz0:.2f} m/s)"
    assert h.ack(176, 1, 4, 6) == mav.MAV_RESULT_ACCEPTED
    speed = _touchdown_speed(h, 2000)
    # THEN it touches down below the crash speed, without a crash, and disarms
    crash_speed = h.params.airframe.crash_speed_m_s
    assert speed is not None and speed < crash_speed, f"touchdown {speed} m/s (vz at hand-over {vz0:.2f} m/s)"
    assert not h.sim.crashed and not h.ap.armed


def test_hover_estimate_ignores_the_last_instantaneous_setpoint(wire):
    # GIVEN a hover with a 0.5 kg box WHEN one last setpoint of 0.24 is applied
    h = Harness(wire)
    _hover_with_box(h)
    h.setpoint(0.24)
    h.tick()
    # THEN the hover estimate is still the box-carrying thrust (0.5 * 1.7 / 1.2), within 5 %
    assert h.ap.hover.estimate(0.5) == pytest.approx(0.5 * 1.7 / 1.2, rel=0.05)
