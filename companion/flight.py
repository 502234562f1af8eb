"""The telemetry-driven flight loop: session + mission + control pipeline + recording.

One control step runs per LOCAL_POSITION_NED sample, inside the session's read handler, on
vehicle time (``time_boot_ms``): the same code path in lockstep simulation, in real time and
against a real PX4. Commands (arm, offboard, gripper, disarm, land) run as asyncio tasks while
the setpoint stream goes on, so the offboard handshake sees a live stream.

Feed-forward (the image-based DOB's ``d_f``) is supplied by a :class:`Feedforward`: its value
at each control step is indexed by the number of control steps since the grab command was
actually sent (and since the release command was sent), so a late grasp does not misalign it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Awaitable, Callable, Protocol

from companion import frames
from mavkit.config import to_mapping
from companion.control.pipeline import ControlPipeline, PipelineConfig, VehicleSample
from companion.mavlink.messages import (
    PX4_OFFBOARD, Failsafe, LandedState, LinkLost, LinkRestored, SessionEvent, TelemetrySample,
)
from companion.mavlink.session import Px4Session, ReconnectPolicy, SessionConfig, SessionError
from companion.mission import Action, DeliveryMission, MissionConfig, Phase
from companion.report import FlightRecord, FlightRecorder, flight_metrics, jsonable

__all__ = ["Feedforward", "FlightOptions", "FlightResult", "fly", "write_flight_outputs"]

_LOG = logging.getLogger(__name__)

#: MAVLink message ids whose rate the loop sets.
_MSG_LOCAL_POSITION_NED = 32
_MSG_ATTITUDE = 30
_MSG_ATTITUDE_QUATERNION = 31
_MSG_EXTENDED_SYS_STATE = 245


class Feedforward(Protocol):
    """A precomputed feed-forward force ``d_f`` (N, paper sign, z up)."""

    def value(self, steps_since_grasp: int | None, steps_since_release: int | None) -> float:
        """``d_f`` at this control step.

        ``steps_since_grasp`` is negative before the grasp (steps to the planned grasp time) and
        ``None`` before the capture finished; ``steps_since_release`` is ``None`` until the release
        command is sent.
        """


#: ``capture()`` runs in the image-capture slot; it returns a Feedforward, or None to fly the
#: conventional DOB (the hook logs why).
CaptureHook = Callable[[], Awaitable["Feedforward | None"]]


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
        Wall-clock wait for the autopilot's heartbeat. Default 15.
    wall_timeout_s : float
        Give up (and hand back to the autopilot) after this much wall time. Default 300.
    capture_wait_s : float
        How long the grasp may wait for the capture hook (wall time) before flying without
        feed-forward. Default 3.
    pause_for_capture : bool
        Lockstep simulators only: hold the setpoint stream (so simulated time stands still) while
        the capture, prediction and synthesis run, making the flight repeatable whatever the
        machine's speed. Never use it with a real vehicle. Default False.
    link_loss_timeout_s : float
        Silence of the autopilot that counts as link loss, s. Default 0.5. With
        ``pause_for_capture`` it must exceed the capture's wall time.
    """

    connect_url: str = "udpin:0.0.0.0:14540"
    mode: str = "cdob"
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    control_rate_hz: float = 100.0
    reconnect: ReconnectPolicy = field(default_factory=ReconnectPolicy)
    tlog_path: str = ""
    connect_timeout_s: float = 15.0
    wall_timeout_s: float = 300.0
    capture_wait_s: float = 3.0
    pause_for_capture: bool = False
    link_loss_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        if self.mode not in ("none", "cdob", "hte", "idob"):
            raise ValueError(f"mode must be none, cdob, hte or idob, got {self.mode!r}")
        expected = "cdob" if self.mode == "idob" else self.mode
        if self.pipeline.observer != expected:
            raise ValueError(f"mode {self.mode!r} needs pipeline.observer={expected!r}, got {self.pipeline.observer!r}")
        if not 1.0 <= self.control_rate_hz <= 1000.0:
            raise ValueError("control_rate_hz must be in [1, 1000]")


@dataclass
class FlightResult:
    """What a flight produced."""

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


class _Flight:
    """State of one running flight (the callbacks close over it)."""

    def __init__(self, session: Px4Session, options: FlightOptions, capture: CaptureHook | None) -> None:
        self.session = session
        self.opt = options
        self.mission = DeliveryMission(options.mission)
        self.pipeline = ControlPipeline(options.pipeline)
        self.recorder = FlightRecorder()
        self.capture_hook = capture
        self.capture_task: asyncio.Task | None = None
        self.feedforward: Feedforward | None = None
        self.step_index = 0
        self.grasp_step: int | None = None
        self.release_step: int | None = None
        self.grasp_sent_s: float | None = None
        self.release_sent_s: float | None = None
        self.grab_waiting_since: float | None = None
        self.tasks: set[asyncio.Task] = set()
        self.done = asyncio.Event()
        self.crash_reported = False
        self.last_t_s = 0.0
        self.invalid_logged = 0
        self.paused = False
        self.capture_started_monotonic = 0.0
        self.capture_collected = False

    # ------------------------------------------------------------------ telemetry
    def on_sample(self, s: TelemetrySample) -> None:
        try:
            self._step(s)
        except Exception:  # a bug must not kill the read handler: hand back, say why
            _LOG.exception("control step failed; handing back to the autopilot")
            self.mission._go(Phase.FAILED, self.last_t_s, "internal error in the control step")
            self.done.set()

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
        if q is None:
            return  # no attitude yet
        st = self.session.state
        pos_enu = frames.ned_to_enu_float(*s.pos_ned_m)
        m = self.mission
        if self.paused:
            return  # lockstep capture pause: time stands still until the capture is done
        actions = m.step(t, pos_enu, armed=st.armed, offboard=st.mode == PX4_OFFBOARD,
                         on_ground=st.landed_state == LandedState.ON_GROUND)
        if Action.CAPTURE in actions and self.opt.pause_for_capture and self.capture_hook is not None:
            actions.remove(Action.CAPTURE)
            self._start_capture()
            self.paused = True
            self.capture_task.add_done_callback(lambda _t: self._resume(s, q, pos_enu, actions))
            return
        self._control(s, t, q, pos_enu, actions)

    def _resume(self, s: TelemetrySample, q, pos_enu, actions: list[Action]) -> None:
        self.paused = False
        try:
            self._control(s, s.time_boot_ms / 1000.0, q, pos_enu, actions)
        except Exception:
            _LOG.exception("control step failed; handing back to the autopilot")
            self.mission._go(Phase.FAILED, self.last_t_s, "internal error in the control step")
            self.done.set()

    def _control(self, s: TelemetrySample, t: float, q, pos_enu, actions: list[Action]) -> None:
        m = self.mission
        self._collect_capture()
        if m.flying:
            ref = m.reference(t)
            d_f = 0.0
            if self.feedforward is not None:
                if self.grasp_step is None:  # before the grasp: steps to the planned grasp (look-ahead plans)
                    to_grasp = round((m.mission_time_s(t) - m.config.grasp_time_s) / self.opt.pipeline.sample_time_s)
                    g = min(to_grasp, -1)
                else:
                    g = self.step_index - self.grasp_step
                r = None if self.release_step is None else self.step_index - self.release_step
                d_f = self.feedforward.value(g, r)
            out = self.pipeline.step(t, VehicleSample(tuple(s.pos_ned_m), tuple(s.vel_ned_m_s), tuple(q)), ref, d_f)
            actions += m.control_valid(out.valid, t, out.reason)
            if out.valid:
                self.session.send_attitude_target(s.time_boot_ms, out.q_ned_frd, out.thrust_norm)
            elif self.invalid_logged < 5:
                self.invalid_logged += 1
                _LOG.warning("t=%.2f s: no setpoint sent (%s)", t, out.reason)
            v = frames.ned_to_enu_float(*s.vel_ned_m_s)
            roll, pitch, yaw = frames.quat_to_euler_float(*frames.q_ned_frd_to_enu_flu(q))
            self.recorder.append((
                t, m.mission_time_s(t), m.phase.value, *ref.pos_m, *pos_enu, *v,
                float(roll), float(pitch), float(yaw), out.u_bar_n, out.d_hat_n, out.d_f_n, out.u1_n, out.thrust_norm, out.hover_thrust_norm, out.e_z_m,
                1.0 if out.valid else 0.0))
        elif m.idle_stream:
            # proof of life for the offboard handshake: level attitude at the current heading, no thrust
            yaw_ned = s.attitude.yaw_rad if s.attitude is not None else 0.0
            self.session.send_attitude_target(s.time_boot_ms, frames.euler_to_quat_float(0.0, 0.0, yaw_ned), 0.0)
        self.step_index += 1
        for a in actions:
            self._start(a, t)
        self._maybe_send_grab(t)
        if m.finished:
            self.done.set()

    # ------------------------------------------------------------------ actions
    def _start(self, action: Action, t: float) -> None:
        if action is Action.GRAB:
            self.grab_waiting_since = time.monotonic()
            return
        if action is Action.CAPTURE:
            if self.capture_hook is not None:
                self._start_capture()
            return
        if action is Action.RELEASE:
            self.release_step = self.step_index
            self.release_sent_s = t
        self._spawn(self._run_action(action))

    def _collect_capture(self) -> None:
        """Take the capture's feed-forward once the hook has finished (None: conventional DOB)."""
        task = self.capture_task
        if task is None or self.capture_collected or not task.done():
            return
        self.capture_collected = True
        if task.cancelled():
            return
        try:
            self.feedforward = task.result()
        except Exception as exc:  # the hook failed: fall back, say so
            _LOG.warning("capture failed (%s): falling back to the conventional DOB", exc)
            self.feedforward = None

    def _start_capture(self) -> None:
        self.capture_started_monotonic = time.monotonic()
        self.capture_task = asyncio.get_running_loop().create_task(self.capture_hook())

    def _maybe_send_grab(self, t: float) -> None:
        """Send the grab once the capture (if any) is done, or after ``capture_wait_s``."""
        if self.grab_waiting_since is None:
            return
        task = self.capture_task
        if task is not None and not task.done():
            if time.monotonic() - self.grab_waiting_since < self.opt.capture_wait_s:
                return
            _LOG.warning("capture/prediction not ready %.1f s after the grasp time: grasping with the "
                         "conventional DOB only", self.opt.capture_wait_s)
            task.cancel()
        self._collect_capture()
        self.grab_waiting_since = None
        self.grasp_step = self.step_index
        self.grasp_sent_s = t
        self._spawn(self._run_action(Action.GRAB))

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
        for follow in self.mission.action_done(action, ok, self.last_t_s, detail):
            self._start(follow, self.last_t_s)
        if self.mission.finished:
            self.done.set()

    # ------------------------------------------------------------------ events
    def on_event(self, event: SessionEvent) -> None:
        if isinstance(event, LinkLost):
            _LOG.error("link lost (%.2f s of silence); commanding stopped", event.silence_s)
            self.mission.link_lost(self.last_t_s)
        elif isinstance(event, LinkRestored):
            _LOG.warning("link restored after %.2f s; policy action: %s", event.outage_s, event.action)
            self.mission.link_restored(self.last_t_s, resumed=event.action == "resume")
        elif isinstance(event, Failsafe):
            _LOG.error("autopilot failsafe: %s -> %s (%s)", event.old, event.new, event.reason)
        if self.mission.finished:
            self.done.set()


async def fly(options: FlightOptions, *, capture: CaptureHook | None = None) -> FlightResult:
    """Fly the delivery mission once; returns the record and metrics (never raises on flight faults).

    Raises
    ------
    companion.mavlink.session.ConnectTimeout
        If no autopilot answers within ``options.connect_timeout_s``.
    """
    cfg = SessionConfig(url=options.connect_url, tlog_path=options.tlog_path, reconnect=options.reconnect,
                        link_loss_timeout_s=options.link_loss_timeout_s)
    session = Px4Session(cfg)
    flight = _Flight(session, options, capture)
    try:
        await session.start()
        await session.wait_ready(options.connect_timeout_s)
        for msg_id in (_MSG_LOCAL_POSITION_NED, _MSG_ATTITUDE, _MSG_ATTITUDE_QUATERNION):
            await session.set_message_interval(msg_id, options.control_rate_hz)
        await session.set_message_interval(_MSG_EXTENDED_SYS_STATE, 10.0)
        session.add_event_callback(flight.on_event)
        session.add_telemetry_callback(flight.on_sample)
        # Start the setpoint stream at once (level, zero thrust: harmless on the ground). A
        # lockstep simulator starts its clock on the first setpoint, and the stream is then
        # sustained by telemetry, one setpoint per sample.
        last = session.state.last_position
        session.send_attitude_target(last.time_boot_ms if last else 0, (1.0, 0.0, 0.0, 0.0), 0.0)
        try:
            await asyncio.wait_for(flight.done.wait(), options.wall_timeout_s)
        except TimeoutError:
            _LOG.error("flight did not finish within %.0f s of wall time; handing back", options.wall_timeout_s)
            flight.mission._go(Phase.FAILED, flight.last_t_s, "wall-clock timeout")
        session.remove_telemetry_callback(flight.on_sample)
        if flight.mission.phase in (Phase.FAILED, Phase.ABORT_LAND) and session.state.armed \
                and not session.link_lost:
            try:  # hand the vehicle back to the autopilot's landing
                await session.land()
            except SessionError as exc:
                _LOG.error("could not request AUTO.LAND: %s", exc)
        for task in list(flight.tasks):
            task.cancel()
    finally:
        await session.close()
    texts = [t.text for t in session.statustexts]
    crashed = flight.mission.phase is Phase.CRASHED or any("crash" in t.lower() for t in texts)
    rec = flight.recorder.record()
    mc = options.mission
    metrics = flight_metrics(rec, mode=options.mode, crashed=crashed, grasp_time_s=mc.grasp_time_s,
                             release_time_s=mc.release_time_s, takeoff_duration_s=mc.takeoff_duration_s,
                             land_time_s=mc.land_time_s)
    metrics["final_phase"] = flight.mission.phase.value
    metrics["reason"] = flight.mission.reason
    metrics["feedforward_used"] = flight.feedforward is not None
    st = session.stats
    return FlightResult(
        record=rec, recorder=flight.recorder, metrics=metrics, phase=flight.mission.phase.value, reason=flight.mission.reason,
        crashed=crashed, events=list(flight.mission.events), statustexts=texts,
        feedforward_used=flight.feedforward is not None, grasp_sent_s=flight.grasp_sent_s,
        release_sent_s=flight.release_sent_s,
        stats={"setpoints_sent": st.setpoints_sent, "setpoints_dropped": st.setpoints_dropped,
               "telemetry_samples": st.telemetry_samples, "link_losses": st.link_losses,
               "failsafes": st.failsafes},
        pipeline=options.pipeline)


def write_flight_outputs(result: FlightResult, out_dir: Path, *, figures: bool = True, title: str = "") -> None:
    """Write ``signals.csv``, ``metrics.json``, ``events.json`` and the figures for a finished flight."""
    from companion.report import plot_flight

    out_dir.mkdir(parents=True, exist_ok=True)
    result.recorder.write_csv(out_dir / "signals.csv")
    if result.pipeline is not None:  # the control law flown, so that replay rebuilds it exactly
        (out_dir / "pipeline.json").write_text(json.dumps(to_mapping(result.pipeline), indent=2))
    (out_dir / "metrics.json").write_text(json.dumps(jsonable(result.metrics), indent=2))
    (out_dir / "events.json").write_text(json.dumps({
        "phase": result.phase, "reason": result.reason, "events": result.events,
        "statustexts": result.statustexts, "grasp_sent_s": result.grasp_sent_s,
        "release_sent_s": result.release_sent_s, "stats": result.stats}, indent=2))
    if figures and len(result.record):
        plot_flight(result.record, out_dir, title=title or result.metrics.get("mode", ""))

