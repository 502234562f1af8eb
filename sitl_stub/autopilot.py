"""PX4's personality as a pure state machine: modes, arming, offboard, failsafes, commands, params.

No sockets, no clocks: every method takes the simulated time ``now_s`` and returns the MAVLink
messages to send (pymavlink message objects, encoded by :mod:`sitl_stub.server`). The behaviour
copies PX4 as described in ``docs/px4.md``:

* custom_mode ``main << 16 | sub << 24``; base_mode flags as PX4's ``get_mavlink_mode_state``;
* boot disarmed in POSCTL; arming refused after a crash; disarm refused in the air unless
  forced (param2 21196); a same-state request is ACCEPTED; a refusal is TEMPORARILY_REJECTED;
* OFFBOARD entry only while setpoints arrive faster than 2 Hz and the newest is younger than
  ``COM_OF_LOSS_T``; offboard loss switches to the ``COM_OBL_RC_ACT`` mode, which the stub then
  flies itself (:class:`HoldController`: position hold, or land at ``MPC_LAND_SPEED``);
* auto-disarm ``COM_DISARM_PRFLT`` after arming without take-off, ``COM_DISARM_LAND`` after
  landing; landed state ground / takeoff / air / landing;
* duplicated commands (client retries) are answered again without acting twice.

The parameter protocol (bytewise int32 encoding, as PX4) lives in
:class:`sitl_stub.param_protocol.ParamTable`, the stub's own hold/land controller in
:mod:`sitl_stub.hold`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable, Literal, Protocol

from pymavlink.dialects.v20 import common as mav

from sitl_stub.hold import HoldController, HoverThrustWindow
from sitl_stub.param_protocol import ParamTable, ftp_nak
from sitl_stub.params import ObLossAction, StubParams

__all__ = [
    "Autopilot", "AutopilotOptions", "Mode", "ParamTable", "LandedState",
    "encode_custom_mode", "decode_custom_mode", "FORCE_MAGIC", "HoldController",
]

_LOG = logging.getLogger(__name__)

FORCE_MAGIC = 21196
_MIN_SETPOINT_RATE_HZ = 2.0
_QUAT_TOLERANCE = 1e-3


class Mode:
    """Flight modes as (main, sub) custom-mode pairs (PX4 ``px4_custom_mode``)."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_READY = (4, 1)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    ACRO = (5, 0)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    NAMES = {MANUAL: "MANUAL", ALTCTL: "ALTCTL", POSCTL: "POSCTL", AUTO_READY: "AUTO_READY",
             AUTO_TAKEOFF: "AUTO_TAKEOFF", AUTO_LOITER: "HOLD", AUTO_MISSION: "MISSION",
             AUTO_RTL: "RTL", AUTO_LAND: "LAND", ACRO: "ACRO", OFFBOARD: "OFFBOARD",
             STABILIZED: "STABILIZED"}
    #: Modes the stub flies with its own position-hold controller (no RC: sticks centred).
    HOLDING = frozenset({MANUAL, ALTCTL, POSCTL, STABILIZED, AUTO_LOITER})
    #: Modes the stub cannot fly; a request is DENIED.
    UNFLOWN = frozenset({AUTO_READY, AUTO_TAKEOFF, AUTO_MISSION, AUTO_RTL, ACRO})


class LandedState:
    """MAV_LANDED_STATE values."""

    ON_GROUND = mav.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mav.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mav.MAV_LANDED_STATE_TAKEOFF
    LANDING = mav.MAV_LANDED_STATE_LANDING


def encode_custom_mode(mode: tuple[int, int]) -> int:
    """PX4's custom_mode word: ``main << 16 | sub << 24``."""
    return (mode[0] << 16) | (mode[1] << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """Inverse of :func:`encode_custom_mode`: ``(main, sub)``."""
    return ((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


def _mode_flags(mode: tuple[int, int]) -> int:
    f = mav
    if mode[0] in (4, 6):
        return f.MAV_MODE_FLAG_AUTO_ENABLED | f.MAV_MODE_FLAG_STABILIZE_ENABLED | f.MAV_MODE_FLAG_GUIDED_ENABLED
    if mode == Mode.ACRO:
        return f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    return f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | f.MAV_MODE_FLAG_STABILIZE_ENABLED


@dataclass(frozen=True)
class AutopilotOptions:
    """Behaviour switches of the personality that are not PX4 parameters.

    Attributes
    ----------
    gripper_ack : {"immediate", "ardupilot", "px4"}
        ``immediate`` (default) and ``ardupilot``: DO_GRIPPER is ACKed ACCEPTED at once, as
        ArduPilot does (and MAVSDK 4.1's Gripper plugin needs: it hangs on IN_PROGRESS). ``px4``:
        IN_PROGRESS at once, ACCEPTED ``PD_GRIPPER_TO`` of simulated time later
        (``StubParams.pd_gripper_to_s``), as PX4's payload_deliverer: the timer never reads the
        jaws, which close (pickup scenario) on their own time.
    payload_mass_kg : float or None
        Box mass passed to ``Simulator.grab``; None uses ``StubParams.payload.mass_kg``. kg.
    """

    gripper_ack: Literal["immediate", "ardupilot", "px4"] = "immediate"
    payload_mass_kg: float | None = None

    def __post_init__(self) -> None:
        if self.gripper_ack not in ("immediate", "ardupilot", "px4"):
            raise ValueError(f"gripper_ack = {self.gripper_ack!r}: use 'immediate', 'ardupilot' or 'px4'")
        if self.payload_mass_kg is not None and not (0.0 <= self.payload_mass_kg <= 50.0):
            raise ValueError(f"payload_mass_kg = {self.payload_mass_kg!r} is outside [0, 50] kg")


class _Sim(Protocol):  # the part of sitl_stub.sim.Simulator the personality drives
    time_s: float
    landed: bool
    crashed: bool

    def set_armed(self, armed: bool) -> None: ...
    def set_attitude_target(self, q_ned_frd: tuple[float, float, float, float], thrust_norm: float) -> None: ...
    def grab(self, payload_mass_kg: float | None = None) -> None: ...
    def release(self) -> None: ...
    def measure(self): ...


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _as_int(value: float, default: int = -1) -> int:
    """``int(value)`` for finite values; ``default`` for NaN/inf (MAVSDK sends NaN for unused)."""
    return int(value) if math.isfinite(value) else default


class Autopilot:
    """The PX4 personality driving a :class:`sitl_stub.sim.Simulator`.

    Parameters
    ----------
    sim : Simulator
        The vehicle; the personality arms it, sets its attitude target and grabs/releases.
    params : StubParams
        Initial values of the PX4 parameters (COM_OF_LOSS_T ...).
    options : AutopilotOptions, optional
    request_message : callable, optional
        ``request_message(msg_id) -> message or None``: builds one message on demand for
        REQUEST_MESSAGE (512), 520 and 410. Provided by the telemetry side.
    set_message_interval : callable, optional
        ``set_message_interval(msg_id, interval_us) -> bool`` for command 511.
    estimate : callable, optional
        ``estimate() -> EstimateSample``: the state estimate the personality flies on (landed
        detection, position hold), as PX4 flies on its EKF. Default ``sim.measure``.
    """

    def __init__(self, sim: _Sim, params: StubParams, options: AutopilotOptions | None = None, *,
                 request_message: Callable[[int], object] | None = None,
                 set_message_interval: Callable[[int, float], bool] | None = None,
                 estimate: Callable[[], object] | None = None) -> None:
        self.sim = sim
        self._estimate = estimate or sim.measure
        self.stub_params = params
        self.options = options or AutopilotOptions()
        self.params = ParamTable(params)
        self._request_message = request_message or (lambda _id: None)
        self._set_interval = set_message_interval or (lambda _id, _us: False)
        self.mode: tuple[int, int] = Mode.POSCTL
        self.armed = False
        self.failsafe = False
        self.landed_state = LandedState.ON_GROUND
        self.crash_reported = False
        self.gripper_closed = False
        self._gripper_done_s: float | None = None
        self._gripper_requester: tuple[int, int] = (0, 0)
        self._armed_at_s = 0.0
        self._took_off = False
        self._ground_since_s: float | None = 0.0
        self._liftoff_s = 0.0
        # offboard proof of life: times of the newest two valid setpoints (sim time, s)
        self.last_setpoint_s = -math.inf
        self._prev_setpoint_s = -math.inf
        self.setpoint_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.setpoint_thrust = 0.0
        self.setpoint_type_mask = 0
        self.offboard_position = False   # the newest offboard setpoint was a position (flown by HoldController)
        self.valid_setpoints = 0
        self.applied_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self.applied_thrust = 0.0
        self.rejected_setpoints = 0
        self.ignored_setpoints = 0
        self.mode_changed = False   # set on every mode/arming change; the server clears it
        self.hold = HoldController()
        self.hold.gravity_m_s2 = params.airframe.gravity_m_s2
        self.hover = HoverThrustWindow(params.airframe.gravity_m_s2)
        self._pending: list = []

    # ------------------------------------------------------------------ state words
    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(self.mode)

    @property
    def base_mode(self) -> int:
        flags = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _mode_flags(self.mode)
        return flags | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)

    @property
    def system_status(self) -> int:
        if self.failsafe or self.sim.crashed:
            return mav.MAV_STATE_CRITICAL
        return mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY

    @property
    def mode_name(self) -> str:
        return Mode.NAMES.get(self.mode, str(self.mode))

    def heartbeat(self) -> mav.MAVLink_heartbeat_message:
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, self.base_mode,
                                             self.custom_mode, self.system_status, 3)

    # ------------------------------------------------------------------ helpers
    def _text(self, severity: int, text: str) -> None:
        _LOG.debug("statustext: %s", text)
        self._pending.append(mav.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _take(self) -> list:
        out, self._pending = self._pending, []
        return out

    def _offboard_signal_ok(self, now_s: float) -> bool:
        # Faster than 2 Hz: the newest setpoint is younger than 0.5 s (and than COM_OF_LOSS_T) and,
        # unless it opened a new stream (MAVSDK sets one setpoint, then starts), follows the
        # previous one by less than 0.5 s.
        min_period = 1.0 / _MIN_SETPOINT_RATE_HZ
        fresh = now_s - self.last_setpoint_s <= min(self.params.com_of_loss_t_s, min_period)
        fast = self._prev_setpoint_s == -math.inf or self.last_setpoint_s - self._prev_setpoint_s < min_period
        return fresh and fast

    def _set_mode(self, mode: tuple[int, int], now_s: float, *, reason: str = "") -> None:
        if mode == self.mode:
            return
        self.mode = mode
        self.mode_changed = True
        if mode in Mode.HOLDING or mode == Mode.AUTO_LAND:
            # bumpless: start from the thrust that carries the vehicle's weight now (estimated over
            # the last second of flight), not from the last instantaneous setpoint
            self.hold.engage(self._estimate(), landing=(mode == Mode.AUTO_LAND),
                             on_ground=self.landed_state == LandedState.ON_GROUND,
                             thrust_norm=self.hover.estimate(self.params.mpc_thr_hover) if self.armed else None,
                             hover_thrust_norm=self.params.mpc_thr_hover)
        self._text(mav.MAV_SEVERITY_INFO, f"{reason}Switched to {self.mode_name}")

    def _arm(self, now_s: float, how: str) -> None:
        self.armed = True
        self.mode_changed = True
        self._armed_at_s = now_s
        self._took_off = False
        self.sim.set_armed(True)
        if self.mode in Mode.HOLDING or self.mode == Mode.AUTO_LAND:
            self.hold.engage(self._estimate(), landing=self.mode == Mode.AUTO_LAND,
                             on_ground=self.landed_state == LandedState.ON_GROUND)
        self._text(mav.MAV_SEVERITY_INFO, f"Armed by {how}")

    def _disarm(self, how: str) -> None:
        self.armed = False
        self.mode_changed = True
        self.failsafe = False
        self.sim.set_armed(False)
        self._text(mav.MAV_SEVERITY_INFO, f"Disarmed by {how}")

    # ------------------------------------------------------------------ per-tick behaviour
    def control(self, now_s: float) -> None:
        """Before a physics step: fly the stub's own modes and finish gripper actuation."""
        if self._gripper_done_s is not None and now_s >= self._gripper_done_s:
            self._gripper_done_s = None
            sysid, compid = self._gripper_requester
            self._pending.append(mav.MAVLink_command_ack_message(
                mav.MAV_CMD_DO_GRIPPER, mav.MAV_RESULT_ACCEPTED, 100, 0, sysid, compid))
        if not self.armed:
            self.applied_thrust = 0.0
            self.hover.reset()
            return
        est = self._estimate()
        if self.landed_state == LandedState.ON_GROUND:
            self.hover.reset()
        else:
            self.hover.add(now_s, float(est.vel_ned_m_s[2]), self.applied_thrust, est.q_ned_frd)
        if self.mode == Mode.OFFBOARD and not self.offboard_position:
            q, thrust = self.setpoint_q, self.setpoint_thrust
        else:
            q, thrust = self.hold.update(est, self.params, self.stub_params.lockstep_period_s,
                                         on_ground=self.landed_state == LandedState.ON_GROUND)
        self.applied_q, self.applied_thrust = q, thrust
        self.sim.set_attitude_target(q, thrust)

    def update(self, now_s: float) -> list:
        """After a physics step: landed state, failsafe, auto-disarm, crash. Returns messages."""
        sim = self.sim
        est = self._estimate()
        on_ground = bool(sim.landed)
        height_m = -float(est.pos_ned_m[2])
        vz = float(est.vel_ned_m_s[2])
        if on_ground:
            state = LandedState.ON_GROUND
            if self._ground_since_s is None:
                self._ground_since_s = now_s
        else:
            self._ground_since_s = None
            if self.landed_state == LandedState.ON_GROUND:
                self._liftoff_s = now_s
                state = LandedState.TAKEOFF
            elif self.landed_state == LandedState.TAKEOFF and height_m < 0.5 and now_s - self._liftoff_s < 3.0:
                state = LandedState.TAKEOFF
            elif (self.mode == Mode.AUTO_LAND and self.armed) or (vz > 0.3 and height_m < 1.5):
                state = LandedState.LANDING
            else:
                state = LandedState.IN_AIR
            if self.armed:
                self._took_off = True
        self.landed_state = state

        if sim.crashed and not self.crash_reported:
            self.crash_reported = True
            self._text(mav.MAV_SEVERITY_CRITICAL, "Crash detected")
            if self.armed:
                self._disarm("crash detection")
        if self.mode == Mode.OFFBOARD and now_s - self.last_setpoint_s > self.params.com_of_loss_t_s:
            self._offboard_lost(now_s)
        if self.armed:
            p = self.params
            if not self._took_off and p.com_disarm_prflt_s > 0 and now_s - self._armed_at_s > p.com_disarm_prflt_s:
                self._disarm("auto preflight disarming")
            elif (self._took_off and self._ground_since_s is not None and p.com_disarm_land_s > 0
                  and now_s - self._ground_since_s > p.com_disarm_land_s):
                self._disarm("landing")
        return self._take()

    def _offboard_lost(self, now_s: float) -> None:
        act = self.params.com_obl_rc_act
        self.failsafe = self.armed   # disarmed, OFFBOARD is just left (no critical state)
        self._text(mav.MAV_SEVERITY_WARNING, "Failsafe activated: no offboard signal")
        if act in (ObLossAction.TERMINATE, ObLossAction.DISARM):
            self._set_mode(Mode.POSCTL, now_s, reason="Failsafe: ")
            if self.armed:
                self._disarm("failsafe")
            return
        target = {ObLossAction.LAND: Mode.AUTO_LAND, ObLossAction.RETURN: Mode.AUTO_LAND,
                  ObLossAction.HOLD: Mode.AUTO_LOITER, ObLossAction.ALTITUDE: Mode.ALTCTL,
                  ObLossAction.MANUAL: Mode.POSCTL}.get(act, Mode.POSCTL)
        self._set_mode(target, now_s, reason="Failsafe: ")

    # ------------------------------------------------------------------ incoming messages
    def handle(self, msg, now_s: float) -> list:
        """React to one decoded message; returns the messages to send back."""
        kind = msg.get_msgId()
        if kind == mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            self._on_setpoint(msg, now_s)
        elif kind == mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._on_position_setpoint(msg, now_s)
        elif kind == mav.MAVLINK_MSG_ID_COMMAND_LONG:
            self._on_command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                msg.param5, msg.param6, msg.param7), now_s)
        elif kind == mav.MAVLINK_MSG_ID_COMMAND_INT:
            self._on_command(msg, msg.command, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                float(msg.x), float(msg.y), msg.z), now_s)
        elif kind == mav.MAVLINK_MSG_ID_SET_MODE:
            if msg.target_system == self.params.mav_sys_id:
                result = self._request_mode(float(msg.base_mode), *decode_custom_mode(msg.custom_mode), now_s=now_s)
                self._pending.append(self._ack(msg, mav.MAV_CMD_DO_SET_MODE, result))
        elif kind == mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_me(msg.target_system, msg.target_component):
                self._pending.extend(self.params.value_message(i) for i in range(len(self.params)))
        elif kind == mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if self._for_me(msg.target_system, msg.target_component):
                index = self._param_index(msg.param_id, msg.param_index)
                if index is not None:
                    self._pending.append(self.params.value_message(index))
        elif kind == mav.MAVLINK_MSG_ID_PARAM_SET:
            if self._for_me(msg.target_system, msg.target_component):
                self._on_param_set(msg)
        elif kind == mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
            if msg.target_network == 0 and self._for_me(msg.target_system, msg.target_component):
                self._pending.append(ftp_nak(msg, msg.get_srcSystem(), msg.get_srcComponent()))
        elif kind == mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            if self._for_me(msg.target_system, msg.target_component):   # no mission stored: an empty list
                self._pending.append(mav.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))
        return self._take()

    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.params.mav_sys_id) and target_component in (0, 1)

    def _param_index(self, param_id, param_index: int) -> int | None:
        if 0 <= param_index < len(self.params):
            return param_index
        name = param_id.decode("ascii", "replace") if isinstance(param_id, bytes) else str(param_id)
        return self.params.index_of(name.rstrip("\x00"))

    def _on_param_set(self, msg) -> None:
        index = self._param_index(msg.param_id, -1)
        if index is None:
            _LOG.info("PARAM_SET of unknown parameter %r ignored", msg.param_id)
            return
        refusal = self.params.set_from_wire(index, msg.param_value, msg.param_type)
        if refusal is not None:
            self._text(mav.MAV_SEVERITY_WARNING, f"Param rejected: {refusal}"[:50])
        self._pending.append(self.params.value_message(index))

    def _reject_setpoint(self) -> None:
        self.rejected_setpoints += 1
        if self.rejected_setpoints == 1 or self.rejected_setpoints % 100 == 0:
            self._text(mav.MAV_SEVERITY_WARNING, f"Setpoint rejected ({self.rejected_setpoints} total)")

    def _proof_of_life(self, now_s: float) -> None:
        self.valid_setpoints += 1
        if now_s - self.last_setpoint_s > self.params.com_of_loss_t_s:
            self._prev_setpoint_s = -math.inf          # a new stream begins
        elif now_s > self.last_setpoint_s:
            self._prev_setpoint_s = self.last_setpoint_s
        self.last_setpoint_s = now_s

    def _on_position_setpoint(self, msg, now_s: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: position (+ yaw) in MAV_FRAME_LOCAL_NED is flown; velocity-,
        acceleration- and force-only setpoints are not (rejected and counted)."""
        if not (msg.target_system in (0, self.params.mav_sys_id) and msg.target_component in (0, 1)):
            self.ignored_setpoints += 1
            return
        mask = int(msg.type_mask)
        yaw_ignored = bool(mask & mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        if (msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED or mask & 7 or not _finite(msg.x, msg.y, msg.z)
                or (not yaw_ignored and not math.isfinite(msg.yaw))):
            self._reject_setpoint()
            return
        self._proof_of_life(now_s)
        self.offboard_position = True
        self.hold.track((float(msg.x), float(msg.y), float(msg.z)), None if yaw_ignored else float(msg.yaw))

    def _on_setpoint(self, msg, now_s: float) -> None:
        if not (msg.target_system in (0, self.params.mav_sys_id) and msg.target_component in (0, 1)):
            self.ignored_setpoints += 1
            return
        mask = int(msg.type_mask)
        ignore_att = bool(mask & mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
        ignore_thrust = bool(mask & mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)
        rates_ignored = (mask & 7) == 7
        q = tuple(float(v) for v in msg.q)
        thrust = float(msg.thrust)
        valid = True
        if not ignore_att:
            norm = math.sqrt(sum(v * v for v in q)) if _finite(*q) else math.nan
            valid = math.isfinite(norm) and abs(norm - 1.0) <= _QUAT_TOLERANCE
        elif not rates_ignored:
            valid = False  # body-rate control is not flown by the stub
        if not ignore_thrust and not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            valid = False
        if not rates_ignored and not _finite(msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate):
            valid = False
        if not valid:
            self._reject_setpoint()
            return
        self._proof_of_life(now_s)
        self.offboard_position = False
        if not ignore_att:
            norm = math.sqrt(sum(v * v for v in q))
            self.setpoint_q = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
        if not ignore_thrust:
            self.setpoint_thrust = thrust
        self.setpoint_type_mask = mask  # applied by control() before the next physics step

    # ------------------------------------------------------------------ commands
    def _ack(self, msg, command: int, result: int, progress: int = 0):
        return mav.MAVLink_command_ack_message(command, result, progress, 0, msg.get_srcSystem(),
                                               msg.get_srcComponent())

    def _on_command(self, msg, command: int, p: tuple, now_s: float) -> None:
        if msg.target_system != self.params.mav_sys_id and not (
                msg.target_system == 0 and command in (mav.MAV_CMD_REQUEST_MESSAGE,
                                                      mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)):
            return
        if msg.target_component not in (0, 1):
            return
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._cmd_arm(p, now_s)
        elif command == mav.MAV_CMD_DO_SET_MODE:
            result = self._request_mode(p[0], _as_int(p[1], 0), _as_int(p[2], 0), now_s=now_s)
        elif command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = _as_int(p[0])
            ok = msg_id >= 0 and math.isfinite(p[1]) and self._set_interval(msg_id, float(p[1]))
            result = mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED
        elif command in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                         mav.MAV_CMD_GET_HOME_POSITION):
            msg_id = {mav.MAV_CMD_REQUEST_MESSAGE: _as_int(p[0]),
                      mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                      mav.MAV_CMD_GET_HOME_POSITION: mav.MAVLINK_MSG_ID_HOME_POSITION}[command]
            reply = self._request_message(msg_id) if msg_id >= 0 else None
            if reply is not None:
                self._pending.append(reply)
            result = mav.MAV_RESULT_ACCEPTED if reply is not None else mav.MAV_RESULT_DENIED
        elif command == mav.MAV_CMD_DO_GRIPPER:
            self._cmd_gripper(msg, p, now_s)
            return
        else:
            result = mav.MAV_RESULT_UNSUPPORTED
        self._pending.append(self._ack(msg, command, result))

    def _cmd_arm(self, p: tuple, now_s: float) -> int:
        if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
            return mav.MAV_RESULT_DENIED
        want = p[0] == 1.0
        forced = math.isfinite(p[1]) and int(p[1]) == FORCE_MAGIC
        if want == self.armed:
            return mav.MAV_RESULT_ACCEPTED
        if want:
            if self.sim.crashed and not forced:
                self._text(mav.MAV_SEVERITY_CRITICAL, "Arming denied: crash detected")
                return mav.MAV_RESULT_TEMPORARILY_REJECTED
            if self.mode == Mode.OFFBOARD and not self._offboard_signal_ok(now_s) and not forced:
                self._text(mav.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal")
                return mav.MAV_RESULT_TEMPORARILY_REJECTED
            self._arm(now_s, "external command")
            return mav.MAV_RESULT_ACCEPTED
        if self.landed_state != LandedState.ON_GROUND and not forced:
            self._text(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mav.MAV_RESULT_TEMPORARILY_REJECTED
        self._disarm("external command" if not forced else "forced external command")
        return mav.MAV_RESULT_ACCEPTED

    def _request_mode(self, base_mode: float, main: int, sub: int, *, now_s: float) -> int:
        if not math.isfinite(base_mode) or not int(base_mode) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED
        if main == 4 and sub == 0:
            sub = 3  # PX4 treats AUTO without a sub mode as Hold
        mode = (main, sub if main == 4 else 0)
        if mode not in Mode.NAMES:
            return mav.MAV_RESULT_UNSUPPORTED
        if mode == self.mode:
            return mav.MAV_RESULT_ACCEPTED
        if mode in Mode.UNFLOWN:
            self._text(mav.MAV_SEVERITY_WARNING, f"{Mode.NAMES[mode]} is not available in this simulator")
            return mav.MAV_RESULT_DENIED
        if mode == Mode.OFFBOARD and not self._offboard_signal_ok(now_s):
            self._text(mav.MAV_SEVERITY_CRITICAL, "Switching to OFFBOARD denied: no setpoints")
            return mav.MAV_RESULT_TEMPORARILY_REJECTED
        self.failsafe = False
        self._set_mode(mode, now_s)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_gripper(self, msg, p: tuple, now_s: float) -> None:
        action = _as_int(p[1])
        if action not in (mav.GRIPPER_ACTION_RELEASE, mav.GRIPPER_ACTION_GRAB):
            self._pending.append(self._ack(msg, mav.MAV_CMD_DO_GRIPPER, mav.MAV_RESULT_DENIED))
            return
        grab = action == mav.GRIPPER_ACTION_GRAB
        px4 = self.options.gripper_ack == "px4"
        if grab != self.gripper_closed:
            self.gripper_closed = grab
            if grab:
                self.sim.grab(self.options.payload_mass_kg)
                self._text(mav.MAV_SEVERITY_INFO, "Gripper: grabbing")
            else:
                self.sim.release()
                self._text(mav.MAV_SEVERITY_INFO, "Gripper: releasing")
            if px4:
                self._gripper_done_s = now_s + self.params.pd_gripper_to_s
                self._gripper_requester = (msg.get_srcSystem(), msg.get_srcComponent())
        if px4 and self._gripper_done_s is not None:
            self._pending.append(self._ack(msg, mav.MAV_CMD_DO_GRIPPER, mav.MAV_RESULT_IN_PROGRESS))
        else:
            self._pending.append(self._ack(msg, mav.MAV_CMD_DO_GRIPPER, mav.MAV_RESULT_ACCEPTED))
