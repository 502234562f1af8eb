"""The telemetry-driven flight loop: session + mission + control pipeline + recording.

One control step runs per LOCAL_POSITION_NED sample, inside the session's read handler, on
vehicle time (``time_boot_ms``): the same code path in lockstep simulation, in real time and
against a real PX4. Commands (arm, offboard, gripper, disarm, land) run as asyncio tasks while
the setpoint stream goes on, so the offboard handshake sees a live stream.

Feed-forward (the image-based DOB's ``d_f``) is supplied by a :class:`Feedforward`: its value
at each control step is indexed by the number of control steps since the grab command was
actually sent (and since the release command was sent), so a late grasp does not misalign it.

The plan is made in the mission's PLAN_READY phase, hovering before the grasp approach: the
capture hook runs as an asyncio task (its heavy work in another process) while the setpoint
stream goes on, bounded by ``plan_timeout_s`` of wall time. The stream never pauses, so a
lockstep simulator, a real-time one and a real vehicle fly the same code.

Setpoint stream (:class:`~companion.setpoint_stream.SetpointStream`): one setpoint per telemetry
sample not answered before; a dropped or unusable sample gets the last valid output, held; a
duplicated datagram gets none.

Ending: a signal (SIGINT, SIGTERM) requests the safe action and ends the flight; a lost
autopilot ends it after ``link_lost_grace_s``; after a hand-back the vehicle is watched until it
is landed and disarmed (bounded), so a crash after the hand-back is still reported.
"""

from __future__ import annotations

import asyncio
import logging
import math
import signal
import time
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable, Protocol

import numpy as np

from companion import end_cause, frames
from mavkit.config import check_ranges, param
from companion.control.pipeline import MODES, ControlPipeline, PipelineConfig, VehicleSample
from companion.mavlink.messages import (
    PX4_OFFBOARD, AutopilotLost, Failsafe, LandedState, LinkLost, LinkRestored, SessionEvent, TelemetrySample,
)
from companion.end_cause import StallWatch
from companion.mavlink.session import Px4Session, ReconnectPolicy, SessionConfig, SessionError
from companion.mission import Action, DeliveryMission, MissionConfig, Phase
from companion.pickup import PickupConfig, PickupMission
from companion.pickup_metrics import pickup_flight_metrics
from companion.report import FlightRecord, FlightRecorder, StepRecord, flight_metrics
from companion.handback import hand_back, read_offboard_loss
from companion.outputs import write_flight_outputs
from companion.sample_lateness import LatenessScreen
from companion.setpoint_stream import SetpointStream

__all__ = ["CaptureHook", "Feedforward", "FlightOptions", "FlightResult", "SIGNAL_EXIT", "fly", "write_flight_outputs"]

_LOG = logging.getLogger(__name__)

#: MAVLink message ids whose rate the loop sets.
_MSG_LOCAL_POSITION_NED = 32
_MSG_ATTITUDE = 30
_MSG_ATTITUDE_QUATERNION = 31
_MSG_EXTENDED_SYS_STATE = 245


class Feedforward(Protocol):
    """A precomputed feed-forward force ``d_f`` (N, paper sign, z up).

    The flight loop calls :meth:`value` once per control step. An object that also has a method
    ``observe(time_s, output)`` receives each step's time (the sample's, s) and
    :class:`~companion.control.pipeline.ControlOutput` right after the step (an adaptive
    feed-forward may use it); it must not block.
    """

    def value(self, steps_since_grasp: int | None, steps_since_release: int | None) -> float:
        """``d_f`` at this control step.

        ``steps_since_grasp`` is negative before the grasp (steps to the scheduled grasp time) and
        ``None`` before the plan was ready; ``steps_since_release`` is ``None`` until the release
        command is sent.
        """


#: ``capture()`` is started when the mission enters PLAN_READY (hovering, before the grasp
#: approach); it returns a Feedforward, or None to fly the conventional DOB (the hook logs why).
#: It must not block the event loop: heavy work belongs in another process.
CaptureHook = Callable[[], Awaitable["Feedforward | None"]]

#: Exit status of a flight ended by a signal (the shell's convention, 128 + signal number).
SIGNAL_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


@dataclass(frozen=True)
class FlightOptions:
    """Settings of one flight.

    Attributes
    ----------
    connect_url : str
        MAVLink link (default ``udpin:0.0.0.0:14540``, where PX4 SITL and the stub speak first).
    mode : str
        Label of the compensator: ``none``, ``cdob``, ``hte`` or ``idob`` (metrics key ``mode``).
    pipeline : PipelineConfig
        Control law; its ``observer`` must match ``mode`` (``idob`` flies ``cdob`` + feed-forward).
    mission : MissionConfig
    control_rate_hz : float
        Telemetry rate requested for LOCAL_POSITION_NED and attitude, Hz. Default 100.
    reconnect : ReconnectPolicy
        What to do when the link returns after a loss.
    tlog_path : str
        Record every packet here (``""``: none).
    connect_timeout_s : float
        Wall-clock wait for the autopilot's heartbeat, s. Default 15, range (0, 3600].
    wall_timeout_s : float
        Give up (and hand back to the autopilot) after this much wall time, s. Default 300,
        range (0, 86400].
    plan_timeout_s : float
        Wall-clock bound of the PLAN_READY hover (photograph, predict, synthesise), s; without a
        certified plan by then the conventional DOB flies. Wall time, not vehicle time: a
        lockstep simulator's vehicle time runs as fast as setpoints flow and says nothing about
        how long the planner took; on a real vehicle the two agree. Default 10, range (0, 60]
        (the look-ahead plan takes about 1.7 s on an idle 2-core machine, 3-5 s against a
        lockstep simulator, whose free-running loop competes with the planner for the CPU).
    link_loss_timeout_s : float
        Silence of the autopilot that counts as link loss, s. Default 0: the autopilot's own
        offboard-loss time ``COM_OF_LOSS_T``, read from the vehicle (PARAM_REQUEST_READ; 1 s if it
        does not answer), so that a cut the autopilot rides out in OFFBOARD does not end the
        mission: through the gap the held setpoint goes on streaming. Range [0, 60].
    link_lost_grace_s : float
        After a link loss, wall time to wait for the link to come back before the flight ends
        (the autopilot's own failsafe flies the vehicle), s. Default 2.5 (3 s in all with the
        0.5 s detection), range [0, 60].
    max_sample_lateness_s : float
        A telemetry sample decoded this much later than the link's fastest delivery (after a
        stall of this process's event loop) is answered with the held setpoint, not controlled
        with (:mod:`companion.sample_lateness`; only while the vehicle's clock runs in real time).
        0 turns it off. Default 0.1, range [0, 10], s.
    handback_watch_s : float
        After handing the vehicle back (failsafe, link cut, geofence...), keep watching its
        telemetry until it is landed and disarmed, the autopilot is lost or the operator ends it
        (SIGINT, SIGTERM), so that a later crash is reported and a vehicle left hovering (with the
        box, maybe) is not left unwatched (:mod:`companion.handback`); at most this wall time, s.
        Default 0: no bound but the flight's ``wall_timeout_s``. Range [0, 86400].
    signing_key : bytes
        MAVLink 2 signing secret (32 bytes, ``b""``: unsigned link); never logged.
    safe_action : {"hold", "land"}
        What an interrupted flight (SIGINT, SIGTERM) requests from the autopilot. Default ``hold``
        (AUTO.LOITER).
    scenario : {"paper", "pickup"}
        ``paper`` (default): the paper's clock-driven mission (:class:`DeliveryMission`);
        ``pickup``: take the box off its shelf, carry it, set it down or drop it
        (:class:`companion.pickup.PickupMission`; ``mission.target_enu_m`` is the pick point).
    pickup : PickupConfig
        The pickup mission's settings (``scenario = "pickup"`` only).
    """

    connect_url: str = "udpin:0.0.0.0:14540"
    mode: str = "cdob"
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    control_rate_hz: float = param(100.0, "Hz", 1.0, 1000.0)
    reconnect: ReconnectPolicy = field(default_factory=ReconnectPolicy)
    tlog_path: str = ""
    connect_timeout_s: float = param(15.0, "s", 0.0, 3600.0, lo_open=True)
    wall_timeout_s: float = param(300.0, "s", 0.0, 86400.0, lo_open=True)
    plan_timeout_s: float = param(10.0, "s", 0.0, 60.0, lo_open=True)
    signing_key: bytes = field(default=b"", repr=False)
    link_loss_timeout_s: float = param(0.0, "s", 0.0, 60.0)
    link_lost_grace_s: float = param(2.5, "s", 0.0, 60.0)
    max_sample_lateness_s: float = param(0.1, "s", 0.0, 10.0)
    handback_watch_s: float = param(0.0, "s", 0.0, 86400.0)
    safe_action: str = "hold"
    scenario: str = "paper"
    pickup: PickupConfig = field(default_factory=PickupConfig)

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.scenario not in ("paper", "pickup"):
            raise ValueError(f"scenario must be paper or pickup, got {self.scenario!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        expected = "cdob" if self.mode.startswith(("cdob", "idob")) else self.mode
        if self.pipeline.observer != expected:
            raise ValueError(f"mode {self.mode!r} needs pipeline.observer={expected!r}, got {self.pipeline.observer!r}")
        if self.safe_action not in ("hold", "land"):
            raise ValueError(f"safe_action must be hold or land, got {self.safe_action!r}")


@dataclass
class FlightResult:
    """What a flight produced.

    ``reason`` is the sentence that says how the flight ended; ``end_reason`` its code (an
    :mod:`companion.end_cause` value such as ``external_disarm``, or the final phase), which is
    the ``reason`` of ``metrics.json`` and ``events.json`` (the sentence is their ``reason_detail``).
    """

    record: FlightRecord
    recorder: FlightRecorder
    metrics: dict
    phase: str
    reason: str
    crashed: bool
    events: list[tuple[float, str]]
    statustexts: list[str]
    feedforward_used: bool
    grasp_sent_s: float | None
    release_sent_s: float | None
    stats: dict
    pipeline: PipelineConfig | None = None
    signal: int | None = None
    end_reason: str = ""

    @property
    def exit_code(self) -> int:
        """0 for a delivered mission; 128 + signal when interrupted; 1 otherwise (crash included)."""
        if self.signal is not None:
            return SIGNAL_EXIT.get(self.signal, 128 + int(self.signal))
        return 0 if self.metrics.get("delivered") else 1


class _Flight:
    """State of one running flight (the callbacks close over it)."""

    def __init__(self, session: Px4Session, options: FlightOptions, capture: CaptureHook | None) -> None:
        self.session = session
        self.opt = options
        if options.scenario == "pickup":
            v = options.pipeline.vehicle
            self.mission: DeliveryMission = PickupMission(options.mission, options.pickup, vehicle_mass_kg=v.mass_kg,
                                                          hover_thrust_norm=v.hover_thrust_norm,
                                                          motor_time_constant_s=v.motor_time_constant_s)
        else:
            self.mission = DeliveryMission(options.mission)
        self.pickup = options.scenario == "pickup"
        self.pipeline = ControlPipeline(options.pipeline)
        self.recorder = FlightRecorder()
        self.capture_hook = capture
        self.capture_task: asyncio.Task | None = None
        self.capture_started_monotonic: float | None = None
        self.plan_outcome = "not started"
        self.plan_wait_wall_s: float | None = None
        self.feedforward: Feedforward | None = None
        self.observe = None
        self.step_index = 0
        self.grasp_step: int | None = None
        self.release_step: int | None = None
        self.grasp_sent_s: float | None = None
        self.release_sent_s: float | None = None
        self.grab_ok: bool | None = None
        self.release_ok: bool | None = None
        self.tasks: set[asyncio.Task] = set()
        self.done = asyncio.Event()
        self.last_t_s = 0.0
        self.invalid_logged = 0
        self.round_trip_s = math.nan  # the link round trip last given to the pipeline (s, vehicle time)
        self.link_lost_monotonic: float | None = None
        self.signal: int | None = None
        self.hard_touchdown = ""
        self.stream = SetpointStream(self._send)
        self.lateness = LatenessScreen(options.max_sample_lateness_s)
        self.cause = ""                         # end_cause code, once the flight's end is named
        self.link_cause: tuple[str, str] | None = None   # what a link loss was (link or own stall)
        self.stall = StallWatch()
        self.offboard_loss_s = 1.0              # the autopilot's COM_OF_LOSS_T (read at the start)
        self.offboard_loss_read = False
        self.watch: dict[str, Any] = {}         # the watch after hand-back (companion.handback)
        self.keepalives = 0                     # held setpoints streamed through telemetry gaps
        self.tlog_stop_seen = False             # the tlog's write error is in the events
        self.last_setpoint_monotonic = -math.inf

    @property
    def box_attached(self) -> bool:
        """The grab was acknowledged and no release was: the box hangs from the vehicle."""
        return bool(self.grab_ok) and not self.release_ok

    def _send(self, time_boot_ms: int, q_ned_frd, thrust_norm: float) -> bool:
        sent = self.session.send_attitude_target(time_boot_ms, q_ned_frd, thrust_norm)
        if sent:
            self.last_setpoint_monotonic = time.monotonic()
        return sent

    def end(self, cause: str, detail: str, phase: Phase = Phase.FAILED) -> None:
        """End the flight now for a named ``cause`` (an :mod:`companion.end_cause` code)."""
        if not self.mission.finished:
            self.mission._go(phase, self.last_t_s, f"{cause}: {detail}")
            self.cause = self.cause or cause
        self.done.set()

    def _check_disarmed(self) -> bool:
        """A vehicle disarmed while the companion flies it was disarmed by someone else: end at once."""
        m = self.mission
        if not (m.flying or m.phase is Phase.LINK_LOST) or self.session.state.armed:
            return False
        said = next((t.text for t in reversed(self.session.statustexts) if "disarm" in t.text.lower()), "")
        self.end(end_cause.EXTERNAL_DISARM, f"the vehicle was disarmed by someone else in {m.phase.value}"
                 + (f" ({said})" if said else ""))
        return True

    # ------------------------------------------------------------------ telemetry
    def on_sample(self, s: TelemetrySample) -> None:
        try:
            self._step(s)
        except Exception:  # a bug must not kill the read handler: hand back, say why
            _LOG.exception("control step failed; handing back to the autopilot")
            self.end(end_cause.INTERNAL_ERROR, "internal error in the control step")

    def _attitude(self, s: TelemetrySample) -> tuple[float, float, float, float] | None:
        if s.q_ned_frd is not None:
            return s.q_ned_frd
        if s.attitude is not None:
            a = s.attitude
            return frames.euler_to_quat_float(a.roll_rad, a.pitch_rad, a.yaw_rad)
        return None

    def _step(self, s: TelemetrySample) -> None:
        t = s.time_boot_ms / 1000.0
        self.last_t_s = t
        q = self._attitude(s)
        if q is None or self.done.is_set() or self._check_disarmed():
            return  # no attitude yet / the flight is over: stop commanding
        late = self.lateness.is_late(t, s.received_monotonic_s)
        st = self.session.state
        pos_enu = frames.ned_to_enu_float(*s.pos_ned_m)
        m = self.mission
        if self.pickup and st.winch_tension_kg is not None:  # a load cell: the mission's load rules read it
            m.observe_load_cell(st.winch_tension_kg)
        actions = m.step(t, pos_enu, armed=st.armed, offboard=st.mode == PX4_OFFBOARD,
                         on_ground=st.landed_state == LandedState.ON_GROUND)
        self._check_plan(t)
        fresh = self.stream.fresh(s.time_boot_ms, streaming=m.flying or m.idle_stream)
        if m.flying:
            ref = m.reference(t)
            d_f = 0.0
            if self.feedforward is not None:
                if self.grasp_step is None:  # before the grasp: steps to the scheduled grasp (look-ahead plans)
                    to_grasp = round((m.mission_time_s(t) - m.grasp_at_s) / self.opt.pipeline.sample_time_s)
                    g = min(to_grasp, -1)
                else:
                    g = self.step_index - self.grasp_step
                r = None if self.release_step is None else self.step_index - self.release_step
                d_f = self.feedforward.value(g, r)
                pull = getattr(self.feedforward, "pull_force_n", None) if self.pickup else None
                if pull is not None:  # how this mode pulls (companion.pickup.PullPlan)
                    d_f += pull(m.phase, m.time_in_phase_s(t), m)
            rtt = self.session.round_trip_s
            if rtt != self.round_trip_s and math.isfinite(rtt):  # the observers pair samples with what was flown
                self.round_trip_s = rtt
                self.pipeline.set_link_delay(rtt)
            if late:  # queued behind a stall of this loop: what the vehicle flies is the held setpoint
                out = self.pipeline.skip(t, "late sample (decoded after a stall)")
            else:
                out = self.pipeline.step(t, VehicleSample(tuple(s.pos_ned_m), tuple(s.vel_ned_m_s), tuple(q)), ref, d_f)
            if not out.dropped:  # dropped samples (stale, reordered, time jumps) are not controller failures
                actions += m.control_valid(out.valid, t, out.reason)
            m.observe_control(t, out.thrust_norm, out.valid)
            if out.valid:
                self.stream.control(s.time_boot_ms, out.q_ned_frd, out.thrust_norm)
            elif fresh:  # keep the stream going: hold the last valid output
                self.stream.hold(s.time_boot_ms)
            if self.observe is not None:  # after the setpoint is out: a re-plan (up to ~9 ms) delays nothing
                self.observe(t, out)
            if not out.valid and not out.dropped and self.invalid_logged < 5:
                self.invalid_logged += 1
                _LOG.warning("t=%.2f s: control output invalid (%s); %s", t, out.reason,
                             "last valid setpoint held" if self.stream.held is not None else "no setpoint sent")
            v = frames.ned_to_enu_float(*s.vel_ned_m_s)
            roll, pitch, yaw = frames.quat_to_euler_float(*frames.q_ned_frd_to_enu_flu(q))
            self.recorder.append(StepRecord(
                t, m.mission_time_s(t), m.phase.value, *ref.pos_m, *pos_enu, *v,
                float(roll), float(pitch), float(yaw), out.u_bar_n, out.d_hat_n, out.d_f_n, out.u1_n, out.thrust_norm,
                out.hover_thrust_norm, out.e_z_m, 1.0 if out.valid else 0.0, out.az_m_s2, 1.0 if out.dropped else 0.0))
        elif m.idle_stream and fresh:
            # proof of life for the offboard handshake: level attitude at the current heading, no thrust
            yaw_ned = s.attitude.yaw_rad if s.attitude is not None else 0.0
            self.stream.answer(s.time_boot_ms, frames.euler_to_quat_float(0.0, 0.0, yaw_ned), 0.0)
        self.step_index += 1
        for a in actions:
            self._start(a, t)
        if m.finished:
            self.done.set()

    # ------------------------------------------------------------------ the plan
    def _check_plan(self, t: float) -> None:
        """Leave PLAN_READY once the planner answered, or after ``plan_timeout_s`` of wall time."""
        m = self.mission
        if m.phase is not Phase.PLAN_READY or self.capture_task is None:
            return
        task = self.capture_task
        waited = time.monotonic() - (self.capture_started_monotonic or time.monotonic())
        if task.done():
            self.plan_wait_wall_s = waited
            try:
                self.feedforward = task.result()
                self.plan_outcome = "certified plan" if self.feedforward is not None else "no plan (see image_dob)"
            except Exception as exc:  # the hook failed: fall back, say so
                self.plan_outcome = f"planner failed: {exc}"
                _LOG.warning("plan failed (%s): flying the conventional DOB", exc)
            self.observe = getattr(self.feedforward, "observe", None)
            mass = getattr(self.feedforward, "mass_kg", None) if self.pickup else None
            if mass is not None:  # the pull plan's prediction: the mission's refusal and missed-grasp rules use it
                m.set_prediction(mass)
                declared = getattr(self.feedforward, "label_declared_kg", None)
                if declared is not None:  # the label read: checked against the load once the box hangs
                    m.set_label(declared, fallback_mass_kg=getattr(self.feedforward, "label_fallback_kg", None))
        elif waited >= self.opt.plan_timeout_s:
            self.plan_wait_wall_s = waited
            task.cancel()
            self.plan_outcome = f"no plan within {self.opt.plan_timeout_s:g} s (wall clock): conventional DOB"
            _LOG.warning("plan not ready %.1f s after the capture: flying the conventional DOB", waited)
        else:
            return
        _LOG.info("plan ready after %.2f s (wall): %s", self.plan_wait_wall_s, self.plan_outcome)
        m.plan_done(t, self.plan_outcome)

    # ------------------------------------------------------------------ actions
    def _start(self, action: Action, t: float) -> None:
        if action is Action.CAPTURE:
            if self.capture_hook is None:
                self.plan_outcome = "none needed"
                self.plan_wait_wall_s = 0.0
                self.mission.plan_done(t)
            else:
                self.capture_started_monotonic = time.monotonic()
                self.capture_task = asyncio.get_running_loop().create_task(self.capture_hook())
            return
        if action is Action.GRAB:
            self.grasp_step = self.step_index
            self.grasp_sent_s = t
        if action is Action.RELEASE:
            self.release_step = self.step_index
            self.release_sent_s = t
        self._spawn(self._run_action(action))

    def _spawn(self, coro) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)

    async def _run_action(self, action: Action) -> None:
        s = self.session
        ok, detail = True, ""
        try:
            if action is Action.ARM:
                ack = await s.arm()
            elif action is Action.START_OFFBOARD:
                ack = await s.start_offboard()
            elif action is Action.GRAB:
                ack = await s.send_gripper(True)
            elif action is Action.RELEASE:
                ack = await s.send_gripper(False)
            elif action is Action.DISARM:
                ack = await s.disarm(force=self.mission.phase is Phase.CRASHED)
            elif action is Action.REQUEST_LAND:
                ack = await s.land()
            else:
                return
            ok = ack.accepted
            detail = f"result {ack.result}"
        except SessionError as exc:
            ok, detail = False, str(exc)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # never let a command kill the loop
            ok, detail = False, f"{type(exc).__name__}: {exc}"
        if not ok:
            _LOG.warning("%s failed: %s", action.value, detail)
        if action is Action.GRAB:
            self.grab_ok = ok
        elif action is Action.RELEASE:
            self.release_ok = ok
        for follow in self.mission.action_done(action, ok, self.last_t_s, detail):
            self._start(follow, self.last_t_s)
        if self.mission.finished:
            self.done.set()

    # ------------------------------------------------------------------ events
    def on_event(self, event: SessionEvent) -> None:
        now = time.monotonic()
        if isinstance(event, LinkLost):
            stall_s = self.stall.recent_s(now)
            if stall_s >= 0.5 * event.silence_s:
                self.link_cause = (end_cause.COMPANION_STALL, f"the companion's own process stalled for {stall_s:.2f} s "
                                   f"(its own clock), not the link")
            else:
                self.link_cause = (end_cause.LINK_LOST, f"no packet from the autopilot for {event.silence_s:.2f} s")
            _LOG.error("link lost (%.2f s of silence; %s); commanding stopped", event.silence_s, self.link_cause[1])
            self.link_lost_monotonic = now
            self.mission.link_lost(self.last_t_s)
        elif isinstance(event, LinkRestored):
            _LOG.warning("link restored after %.2f s; policy action: %s", event.outage_s, event.action)
            self.link_lost_monotonic = None
            self.mission.link_restored(self.last_t_s, resumed=event.action == "resume")
            if self.mission.finished and self.link_cause is not None:
                self.cause = self.cause or self.link_cause[0]
        elif isinstance(event, Failsafe):
            _LOG.error("autopilot failsafe: %s -> %s (%s)", event.old, event.new, event.reason)
            self._offboard_taken(event, now)
        elif isinstance(event, AutopilotLost):
            self._autopilot_lost(event.silence_s)
        if self.mission.finished:
            self.done.set()

    def _offboard_taken(self, event: Failsafe, now: float) -> None:
        """OFFBOARD was left without the companion asking: name who took it, end the flight."""
        m = self.mission
        if m.finished or not (m.flying or m.phase is Phase.LINK_LOST):
            return
        if m.phase is Phase.LINK_LOST and self.link_cause is not None:  # the failsafe the link loss caused
            cause, detail = self.link_cause
            self.end(cause, f"{detail}; the autopilot failed safe to {event.new.name}", Phase.HANDED_BACK)
            return
        recent = [t.text for t in self.session.statustexts if now - t.received_monotonic_s <= 2.0]
        cause, detail = end_cause.mode_loss_cause(
            event.new.name, own_stall_s=self.stall.recent_s(now), setpoint_gap_s=now - self.last_setpoint_monotonic,
            offboard_loss_s=self.offboard_loss_s, system_status=event.system_status,
            failsafe_text=next((t for t in reversed(recent) if "failsafe" in t.lower()), ""))
        _LOG.error("offboard lost: %s (%s)", detail, cause)
        self.end(cause, detail, Phase.HANDED_BACK)

    def _autopilot_lost(self, silence_s: float) -> None:
        if not self.mission.finished:
            _LOG.error("autopilot lost: no packet for %.1f s; the flight ends (its failsafe flies)", silence_s)
            self.end(end_cause.AUTOPILOT_LOST, f"autopilot lost ({silence_s:.1f} s of silence)")
        self.done.set()

    def on_signal(self, signum: int) -> None:
        if self.signal is not None:
            return
        self.signal = signum
        name = signal.Signals(signum).name
        _LOG.warning("%s: stopping the flight (%s requested)", name, self.opt.safe_action)
        self.end(end_cause.INTERRUPTED, f"interrupted by {name}")

    def _keep_alive(self, now: float) -> None:
        """Through a telemetry gap, keep streaming the held setpoint (the autopilot stays in OFFBOARD
        for a gap shorter than its COM_OF_LOSS_T; the session stops commanding after it). Only while
        the vehicle's clock runs in real time: a lockstep simulator's clock waits for setpoints.
        Never past COM_OF_LOSS_T without a position: a held thrust flown blind for longer (the
        positions lost while other messages still arrive) is worse than the autopilot's failsafe."""
        last = self.session.state.last_position
        if not (self.mission.flying and self.session.commanding and self.lateness.real_time) or last is None:
            return
        after_s = min(0.2, self.offboard_loss_s / 4.0)
        gap_s = now - last.received_monotonic_s
        if after_s <= gap_s < self.offboard_loss_s and now - self.last_setpoint_monotonic >= after_s / 2.0:
            if self.stream.hold(last.time_boot_ms):
                self.keepalives += 1

    async def supervise(self) -> None:
        """Wall-clock watchdogs: the plan's timeout when telemetry is sparse, the lost-link grace."""
        while True:  # until cancelled: the stall watch goes on through the watch after hand-back
            await asyncio.sleep(self.stall.period_s)
            stalled_s = self.stall.tick(time.monotonic())
            if stalled_s:
                _LOG.warning("the companion's own process stalled for %.2f s (its own clock)", stalled_s)
                self.mission.events.append((self.last_t_s, f"companion stalled {stalled_s:.2f} s (own clock)"))
            if not self.tlog_stop_seen and self.session.tlog_error:
                self.tlog_stop_seen = True  # the recording stopped; the flight goes on
                self.mission.events.append((self.last_t_s, f"flight.tlog stopped: {self.session.tlog_error} "
                                                            f"(the flight goes on)"))
            if self.done.is_set() or self._check_disarmed():
                continue
            if not stalled_s:  # after a stall of this loop, the queued telemetry is read first
                self._keep_alive(time.monotonic())
            if self.mission.phase is Phase.PLAN_READY:
                self._check_plan(self.last_t_s)
            lost = self.link_lost_monotonic
            if lost is not None and time.monotonic() - lost >= self.opt.link_lost_grace_s:
                self._autopilot_lost(self.opt.link_loss_timeout_s + time.monotonic() - lost)


async def _until(coro, stop: asyncio.Event):
    """Run ``coro`` unless ``stop`` is set first (then cancel it and return None)."""
    task = asyncio.ensure_future(coro)
    stopper = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stopper.cancel()
    if task.done():
        return task.result()
    task.cancel()
    return None


async def fly(options: FlightOptions, *, capture: CaptureHook | None = None,
              handle_signals: bool = False, progress: Callable[[FlightResult], None] | None = None) -> FlightResult:
    """Fly the delivery mission once; returns the record and metrics (never raises on flight faults).

    Parameters
    ----------
    options : FlightOptions
    capture : CaptureHook, optional
        Started in the PLAN_READY hover; None: no plan (the conventional DOB).
    handle_signals : bool
        Take SIGINT and SIGTERM (main thread only): the flight stops, requests
        ``options.safe_action``, and :attr:`FlightResult.signal` says which signal ended it.
    progress : callable, optional
        Called with the result so far while the handed-back vehicle is watched (every 2 s), to keep
        the outputs current; it must not raise.

    Raises
    ------
    companion.mavlink.session.ConnectTimeout
        If no autopilot answers within ``options.connect_timeout_s``.
    """
    cfg = SessionConfig(url=options.connect_url, tlog_path=options.tlog_path, reconnect=options.reconnect,
                        link_loss_timeout_s=options.link_loss_timeout_s or 1.0, signing_key=options.signing_key)
    started = time.monotonic()
    session = Px4Session(cfg)
    flight = _Flight(session, options, capture)
    loop = asyncio.get_running_loop()
    signals = (signal.SIGINT, signal.SIGTERM) if handle_signals else ()
    for sig in signals:
        loop.add_signal_handler(sig, flight.on_signal, sig)
    supervisor: asyncio.Task | None = None
    try:
        await session.start()
        ready = await _until(session.wait_ready(options.connect_timeout_s), flight.done)
        if ready is not None:
            for msg_id in (_MSG_LOCAL_POSITION_NED, _MSG_ATTITUDE, _MSG_ATTITUDE_QUATERNION):
                await session.set_message_interval(msg_id, options.control_rate_hz)
            await session.set_message_interval(_MSG_EXTENDED_SYS_STATE, 10.0)
            await read_offboard_loss(flight, session, options.link_loss_timeout_s)
            session.add_event_callback(flight.on_event)
            session.add_telemetry_callback(flight.on_sample)
            supervisor = loop.create_task(flight.supervise())
            # Start the setpoint stream at once (level, zero thrust: harmless on the ground). A
            # lockstep simulator starts its clock on the first setpoint, and the stream is then
            # sustained by telemetry, one setpoint per sample: it never pauses.
            last = session.state.last_position
            flight.stream.answer(last.time_boot_ms if last else 0, (1.0, 0.0, 0.0, 0.0), 0.0)
            try:
                await asyncio.wait_for(flight.done.wait(), options.wall_timeout_s)
            except TimeoutError:
                _LOG.error("flight did not finish within %.0f s of wall time; handing back", options.wall_timeout_s)
                flight.end(end_cause.WALL_TIMEOUT, f"no end within {options.wall_timeout_s:g} s of wall time")
            session.remove_telemetry_callback(flight.on_sample)
            report = None if progress is None else (lambda: progress(_result(flight, session, options)))
            await hand_back(flight, session, options, started + options.wall_timeout_s, report)
        for task in list(flight.tasks) + ([flight.capture_task] if flight.capture_task else []):
            task.cancel()
    finally:
        if supervisor is not None:
            supervisor.cancel()
        for sig in signals:
            loop.remove_signal_handler(sig)
        await session.close()
    return _result(flight, session, options)


def _result(flight: _Flight, session: Px4Session, options: FlightOptions) -> FlightResult:
    texts = [t.text for t in session.statustexts]
    m = flight.mission
    crashed = m.phase is Phase.CRASHED or any("crash" in t.lower() for t in texts) or bool(flight.hard_touchdown)
    if flight.hard_touchdown:
        m.events.append((flight.last_t_s, flight.hard_touchdown))
    if flight.box_attached and m.finished and m.phase is not Phase.DONE:
        m.events.append((flight.last_t_s, "the box is still attached to the vehicle (grabbed, never released)"))
    rec = flight.recorder.record()
    mc = options.mission
    if isinstance(m, PickupMission):
        end = float(np.nanmax(rec["t_mission_s"])) if len(rec) else 0.0
        release = m.release_at_s if math.isfinite(m.release_at_s) else end
        land = m.land_at_s if math.isfinite(m.land_at_s) else end
        metrics = flight_metrics(rec, mode=options.mode, crashed=crashed, grasp_time_s=m.grasp_at_s,
                                 release_time_s=release, takeoff_duration_s=mc.takeoff_duration_s, land_time_s=land)
        limits = options.pipeline.thrust_limits
        metrics.update(pickup_flight_metrics(
            rec, m.times, lift_speed_m_s=options.pickup.lift_speed_m_s, lift_duration_s=options.pickup.lift_duration_s,
            delivery=options.pickup.delivery, min_norm=limits.min_thrust_norm, max_norm=limits.max_thrust_norm,
            sample_time_s=options.pipeline.sample_time_s, settle_tol_m=options.pickup.settle_tol_m,
            settle_s=options.pickup.settle_s))
        metrics["outcome"] = m.final_outcome(crashed)
        metrics["touchdown_detected"] = m.touchdown_how
        metrics["label_check"] = m.label_check_record()
    else:
        metrics = flight_metrics(rec, mode=options.mode, crashed=crashed, grasp_time_s=m.grasp_at_s,
                                 release_time_s=m.release_at_s, takeoff_duration_s=mc.takeoff_duration_s,
                                 land_time_s=m.land_at_s)
        metrics["scenario"] = "paper"
    grasped = bool(flight.grab_ok)
    metrics["final_phase"] = m.phase.value
    metrics["grasped"] = grasped
    metrics["delivered"] = grasped and bool(flight.release_ok) and m.phase is Phase.DONE and not crashed
    if isinstance(m, PickupMission):
        metrics["delivered"] = metrics["delivered"] and metrics["outcome"] == "delivered"
    metrics["reason"] = flight.cause or end_cause.cause_of_phase(m.phase.value, metrics["delivered"], crashed)
    metrics["reason_detail"] = m.reason
    metrics["offboard_loss_s"] = flight.offboard_loss_s
    metrics["offboard_loss_read"] = flight.offboard_loss_read
    metrics["box_attached"] = flight.box_attached
    metrics["after_handback"] = dict(flight.watch) or None
    metrics["gap_keepalives"] = flight.keepalives
    metrics["tlog_error"] = session.tlog_error
    metrics["longest_own_stall_s"] = flight.stall.longest_s
    metrics["feedforward_used"] = flight.feedforward is not None
    metrics["plan"] = {"outcome": flight.plan_outcome, "wait_wall_s": flight.plan_wait_wall_s,
                       "ready_mission_s": m.plan_ready_s, "schedule_shift_s": m.schedule_shift_s}
    metrics["link_round_trip_s"] = flight.session.round_trip_s  # vehicle time, TIMESYNC estimate at the end
    metrics["observer_link_delay_s"] = flight.pipeline.link_delay_s
    metrics["grasp_mission_s"] = m.grasp_at_s
    metrics["release_mission_s"] = m.release_at_s
    if flight.signal is not None:
        metrics["interrupted_by"] = signal.Signals(flight.signal).name
    st = session.stats
    return FlightResult(
        record=rec, recorder=flight.recorder, metrics=metrics, phase=m.phase.value, reason=m.reason,
        end_reason=metrics["reason"],
        crashed=crashed, events=list(m.events), statustexts=texts,
        feedforward_used=flight.feedforward is not None, grasp_sent_s=flight.grasp_sent_s,
        release_sent_s=flight.release_sent_s,
        # every session counter (drops of foreign/unsigned packets included) and the stream's own
        stats=dict(vars(st), **flight.stream.stats(), late_samples_skipped=flight.lateness.late,
                   lateness_rebaselines=flight.lateness.rebaselines,
                   longest_sample_gap_wall_s=flight.lateness.longest_decode_gap_s),
        pipeline=options.pipeline, signal=flight.signal)
