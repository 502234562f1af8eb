"""A PX4 session for a companion computer: heartbeat, telemetry, commands, offboard, link watch.

:class:`Px4Session` sits on one :class:`~companion.mavlink.transport.MavlinkTransport`. It
introduces itself as an onboard controller (HEARTBEAT type MAV_TYPE_ONBOARD_CONTROLLER,
autopilot MAV_AUTOPILOT_INVALID, 1 Hz) sharing the vehicle's system id, waits for the PX4
autopilot (HEARTBEAT from component 1 with autopilot MAV_AUTOPILOT_PX4), keeps typed vehicle
state, and delivers one :class:`~companion.mavlink.messages.TelemetrySample` per
LOCAL_POSITION_NED (with the latest attitude) to callbacks, called inside the read handler so
that a control law can answer with a setpoint at once, and to an async iterator.

Safety behaviour
----------------
Failsafe detection (the vehicle left OFFBOARD without being asked), link loss (no packet from the
autopilot for ``link_loss_timeout_s``), a lost autopilot (``autopilot_lost_s`` of silence) and
the reconnect policy (``hold`` default, ``land``, ``resume`` with the operator's permission;
offboard is never resumed blindly) are decided by the sans-I/O
:class:`~companion.mavlink.supervisor.OffboardSupervisor`; this class carries out its actions.

Peer discipline
---------------
The first PX4 HEARTBEAT from ``(autopilot_system_id, autopilot_component_id)`` identifies the
autopilot and locks the link onto its address: datagrams from anyone else are dropped (counted
in ``stats.rx_foreign_dropped``, as are packets from other ids). A LOCAL_POSITION_NED whose
vehicle time is out of the stream (:class:`~companion.mavlink.stream_clock.StreamClock`: more than
``max_time_lead_s`` ahead of what the fastest delivery and the wall clock explain, or more than
``max_time_lag_s`` behind the newest sample) is dropped (``stats.rx_time_jumps``) unless
``time_resync_samples`` such samples in a row agree with each other (``stats.rx_time_resyncs``):
one forged sample, in the past or the future, costs only itself. With ``signing_key`` every packet is signed and unsigned, wrongly
signed or replayed packets are dropped (``stats.rx_unsigned_dropped``).

Commands
--------
COMMAND_LONG is resent with backoff within ``command_total_s``; for arm, disarm and mode
changes a HEARTBEAT showing the requested state counts as success when the ACK was lost (the
command methods are in :class:`~companion.mavlink.vehicle_commands.VehicleCommands`).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math
from typing import AsyncIterator, Callable

from pymavlink.dialects.v20 import common as mavlink2

from companion.mavlink.messages import (
    AttitudeSample, CommandRejected, CommandTimeout, ConnectTimeout, Failsafe, FlightMode, LandedState,
    LinkLost, OffboardError, ReconnectPolicy, SessionClosed, SessionConfig, SessionError, SessionEvent, SessionStats, StatusText,
    SysStatus, TelemetrySample, VehicleState, decode_px4_mode,
)
from companion.mavlink.commands import CommandChannel
from companion.mavlink.fanout import Fanout
from companion.mavlink.stream_clock import StreamClock
from companion.mavlink.timesync import RoundTripEstimator
from companion.mavlink.supervisor import (
    Closed, Emit, Heartbeat, OffboardSupervisor,
    OperatorAllows, Received, RequestMode, RequestOffboard, SetpointSent, Tick,
)
from companion.mavlink.transport import MavlinkTransport, open_transport
from companion.mavlink.vehicle_commands import VehicleCommands

__all__ = [
    "CommandRejected", "CommandTimeout", "ConnectTimeout", "OffboardError", "Px4Session",
    "ReconnectPolicy", "SessionClosed", "SessionConfig", "SessionError", "SessionStats",
]

_LOG = logging.getLogger(__name__)

_ML = mavlink2
_MSG_HEARTBEAT = _ML.MAVLINK_MSG_ID_HEARTBEAT
_MSG_LOCAL_POSITION_NED = _ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_MSG_ATTITUDE = _ML.MAVLINK_MSG_ID_ATTITUDE
_MSG_ATTITUDE_QUATERNION = _ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_MSG_COMMAND_ACK = _ML.MAVLINK_MSG_ID_COMMAND_ACK
_MSG_EXTENDED_SYS_STATE = _ML.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
_MSG_SYS_STATUS = _ML.MAVLINK_MSG_ID_SYS_STATUS
_MSG_STATUSTEXT = _ML.MAVLINK_MSG_ID_STATUSTEXT
_MSG_TIMESYNC = _ML.MAVLINK_MSG_ID_TIMESYNC
_MSG_WINCH_STATUS = _ML.MAVLINK_MSG_ID_WINCH_STATUS
_MSG_PARAM_VALUE = _ML.MAVLINK_MSG_ID_PARAM_VALUE
#: A supervision timer that fires this much later than due means this process did not run
#: (a stall of its own): the queued datagrams are read before the silence is judged.
_LATE_TIMER_S = 0.2
_IGNORE_BODY_RATES = 1 | 2 | 4
_STATUSTEXT_LEVEL = {0: logging.CRITICAL, 1: logging.CRITICAL, 2: logging.CRITICAL, 3: logging.ERROR,
                     4: logging.WARNING, 5: logging.INFO, 6: logging.INFO, 7: logging.DEBUG}


TelemetryCallback = Callable[[TelemetrySample], None]
EventCallback = Callable[[SessionEvent], None]


class Px4Session(VehicleCommands):
    """A companion computer's session with one PX4 autopilot.

    Parameters
    ----------
    config : SessionConfig, optional
        Defaults to ``SessionConfig()``.

    Examples
    --------
    >>> async def fly(url):                                   # doctest: +SKIP
    ...     async with Px4Session(SessionConfig(url=url)) as s:
    ...         await s.wait_ready()
    ...         await s.set_message_interval(32, 100.0)      # LOCAL_POSITION_NED
    ...         s.add_telemetry_callback(lambda t: s.send_attitude_target(t.time_boot_ms, q, 0.5))
    ...         await s.arm()
    ...         await asyncio.sleep(0.2)                    # stream before asking
    ...         await s.start_offboard()
    """

    def __init__(self, config: SessionConfig | None = None) -> None:
        self.config = config or SessionConfig()
        self.state = VehicleState()
        self._stats = SessionStats()
        self.statustexts: collections.deque[StatusText] = collections.deque(maxlen=self.config.statustext_keep)
        self._transport: MavlinkTransport | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._ready: asyncio.Future | None = None
        self._commands: CommandChannel | None = None
        self._mode_waiters: list[tuple[FlightMode, asyncio.Future]] = []
        self._telemetry: Fanout[TelemetrySample] = Fanout("telemetry", self.config.telemetry_queue_len,
                                                          always_queue=False)
        self._events: Fanout[SessionEvent] = Fanout("event", self.config.event_queue_len, always_queue=True)
        self._closed = False
        self._sup = OffboardSupervisor(self.config)
        self._timer: asyncio.TimerHandle | None = None
        self._timer_due_s = math.inf
        self._param_waiters: dict[str, list[asyncio.Future]] = {}
        self._foreign_ids = 0
        self._timesync = RoundTripEstimator(self.config.timesync)
        self._clock = StreamClock(self.config.max_time_lead_s, self.config.max_time_lag_s,
                                  self.config.time_resync_samples)

    # ================================================================== lifecycle
    async def start(self) -> None:
        """Open the link and start the heartbeat (does not wait for the autopilot).

        Raises
        ------
        companion.mavlink.transport.TransportError, mavkit.url.UrlError
            If the link cannot be opened.
        """
        if self._transport is not None:
            return
        self._loop = asyncio.get_running_loop()
        cfg = self.config
        self._ready = self._loop.create_future()
        self._transport = await open_transport(
            cfg.url, self._on_message, source_system=cfg.system_id, source_component=cfg.component_id,
            tlog_path=cfg.tlog_path or None, signing_key=cfg.signing_key, signing_link_id=cfg.signing_link_id)
        self._commands = CommandChannel(cfg, self._transport, self._stats)
        self._tasks.append(self._loop.create_task(self._heartbeat_loop(), name="px4-session-heartbeat"))
        if cfg.timesync.rate_hz > 0:
            self._tasks.append(self._loop.create_task(self._timesync_loop(), name="px4-session-timesync"))

    async def wait_ready(self, timeout_s: float | None = None) -> VehicleState:
        """Wait for the autopilot's first HEARTBEAT.

        Raises
        ------
        ConnectTimeout
            With the link's receive counters, if none arrives within ``timeout_s``
            (default ``config.connect_timeout_s``).
        """
        if self._transport is None or self._ready is None:
            raise SessionError("session not started: call start() first")
        timeout_s = self.config.connect_timeout_s if timeout_s is None else timeout_s
        try:
            await asyncio.wait_for(asyncio.shield(self._ready), timeout_s)
        except TimeoutError:
            st = self._transport.stats
            raise ConnectTimeout(
                f"no PX4 autopilot heartbeat on {self._transport.url} within {timeout_s:g} s "
                f"(received {st.rx_packets} packets, {st.rx_bad_packets} malformed)") from None
        return self.state

    async def wait_for(self, predicate: Callable[[VehicleState], bool], timeout_s: float, *,
                       poll_s: float = 0.02) -> bool:
        """Wait until ``predicate(self.state)`` holds (checked every ``poll_s``); False on timeout.

        For example ``await s.wait_for(lambda st: st.landed_state == LandedState.ON_GROUND, 30.0)``.
        """
        deadline = self._loop.time() + timeout_s if self._loop else 0.0
        while not predicate(self.state):
            if self._closed or self._loop is None or self._loop.time() >= deadline:
                return False
            await asyncio.sleep(poll_s)
        return True

    async def connect(self, timeout_s: float | None = None) -> VehicleState:
        """:meth:`start` then :meth:`wait_ready`."""
        await self.start()
        return await self.wait_ready(timeout_s)

    async def close(self) -> None:
        """Stop the heartbeat, fail pending waits with :class:`SessionClosed`, close the link and tlog."""
        if self._closed:
            return
        self._closed = True
        self._sup.step(self._loop.time() if self._loop else 0.0, Closed())
        tasks = list(self._tasks)  # done-callbacks remove finished tasks from the list
        for task in tasks:
            task.cancel()
        for task in tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        if self._timer is not None:
            self._timer.cancel()
        err = SessionClosed("session closed")
        if self._commands is not None:
            self._commands.close()
        for _, fut in self._mode_waiters:
            if not fut.done():
                fut.set_exception(err)
        if self._ready is not None and not self._ready.done():
            self._ready.set_exception(err)
            self._ready.exception()  # mark retrieved
        self._telemetry.close()
        self._events.close()
        if self._transport is not None:
            await self._transport.close()

    async def __aenter__(self) -> "Px4Session":
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def transport(self) -> MavlinkTransport:
        if self._transport is None:
            raise SessionError("session not started")
        return self._transport

    @property
    def stats(self) -> SessionStats:
        """The session's counters, with the link's drops (foreign peers, bad signatures) folded in."""
        if self._transport is not None:
            ls = self._transport.stats
            self._stats.rx_foreign_dropped = self._foreign_ids + ls.rx_foreign_peer
            self._stats.rx_unsigned_dropped = ls.rx_signature_rejected
        self._stats.timesync_answered = self._timesync.answered
        self._stats.rx_time_resyncs = self._clock.resyncs
        self._stats.timesync_rejected = self._timesync.rejected
        return self._stats

    @property
    def tlog_error(self) -> str:
        """The tlog's write error (``""``: none); the link and the flight go on without the file."""
        return self._transport.tlog_error if self._transport is not None else ""

    @property
    def round_trip_s(self) -> float:
        """The link's round trip in vehicle time (s): a sample's age when what answers it arrives
        (the median of recent TIMESYNC exchanges; :mod:`companion.mavlink.timesync`); NaN until measured."""
        return self._timesync.round_trip_s

    @property
    def commanding(self) -> bool:
        """True while setpoints are sent (False after a failsafe, a link loss, or close)."""
        return self._sup.commanding

    @property
    def suspended_reason(self) -> str:
        """Why commanding is stopped (``""`` if it is not)."""
        return self._sup.suspended

    @property
    def link_lost(self) -> bool:
        return self._sup.link_lost

    @property
    def autopilot_lost(self) -> bool:
        """True once the autopilot was silent for ``config.autopilot_lost_s`` (final)."""
        return self._sup.autopilot_lost

    @property
    def offboard_active(self) -> bool:
        """True between a confirmed :meth:`start_offboard` and leaving OFFBOARD."""
        return self._sup.offboard_active

    def allow_commanding(self) -> None:
        """The operator's decision to send setpoints again after a failsafe or link loss.

        It does not change the flight mode; call :meth:`start_offboard` for that.
        """
        if self._closed:
            return
        try:
            self._drive(self._loop.time(), OperatorAllows())
        except ValueError as exc:
            raise SessionError(str(exc)) from None

    def set_link_loss_timeout(self, timeout_s: float) -> None:
        """Change ``link_loss_timeout_s`` (e.g. to the autopilot's ``COM_OF_LOSS_T``); ``autopilot_lost_s``
        is raised to it if lower."""
        cfg = dataclasses.replace(self.config, link_loss_timeout_s=float(timeout_s),
                                  autopilot_lost_s=max(self.config.autopilot_lost_s, float(timeout_s)))
        self.config = cfg
        self._sup.config = cfg

    async def read_param(self, name: str, timeout_s: float = 0.5, attempts: int = 3) -> float | None:
        """The autopilot's parameter ``name`` (PARAM_REQUEST_READ; the float field of PARAM_VALUE), or
        None if no answer came in ``attempts`` tries of ``timeout_s`` each."""
        if self._transport is None or self._closed:
            return None
        cfg = self.config
        for _ in range(attempts):
            fut = self._loop.create_future()
            self._param_waiters.setdefault(name, []).append(fut)
            self._transport.send(self._transport.mav.param_request_read_encode(
                cfg.autopilot_system_id, cfg.autopilot_component_id, name.encode("ascii"), -1))
            try:
                return await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                continue
        return None

    # ================================================================== subscriptions
    def add_telemetry_callback(self, callback: TelemetryCallback) -> None:
        """Call ``callback(sample)`` for every LOCAL_POSITION_NED, inside the read handler.

        Keep it short (it delays reading); exceptions are logged and swallowed.
        """
        self._telemetry.callbacks.append(callback)

    def remove_telemetry_callback(self, callback: TelemetryCallback) -> None:
        self._telemetry.callbacks.remove(callback)

    def add_event_callback(self, callback: EventCallback) -> None:
        """Call ``callback(event)`` for every session event (synchronously)."""
        self._events.callbacks.append(callback)

    def telemetry(self) -> AsyncIterator[TelemetrySample]:
        """Telemetry samples as an async iterator (ends when the session closes).

        One consumer at a time: a new call ends the previous iterator. Samples are queued from
        the moment iteration starts (capacity ``config.telemetry_queue_len``; when the consumer
        falls behind, the oldest sample is dropped and ``stats.telemetry_queue_overflows`` counts it).
        """
        self._events_started()
        return self._telemetry.iterate()

    def events(self) -> AsyncIterator[SessionEvent]:
        """Session events as an async iterator (one consumer; ends when the session closes)."""
        return self._events_started().iterate()

    async def next_event(self, timeout_s: float) -> SessionEvent | None:
        """The next event from the queue, or None after ``timeout_s`` (or when closed)."""
        return await self._events_started().next(timeout_s)

    def _events_started(self) -> Fanout[SessionEvent]:
        if self._transport is None:
            raise SessionError("session not started")
        return self._events

    def _emit(self, event: SessionEvent) -> None:
        _LOG.info("event: %s", event)
        self._events.publish(event)

    # ================================================================== receiving
    def _on_message(self, msg: mavlink2.MAVLink_message) -> None:
        cfg = self.config
        hdr = msg._header
        if hdr.srcSystem != cfg.autopilot_system_id or hdr.srcComponent != cfg.autopilot_component_id:
            self._foreign_ids += 1
            return
        mid = hdr.msgId
        now = self._loop.time()  # monotonic
        if mid == _MSG_HEARTBEAT:
            self._on_heartbeat(msg, now)
            return
        if not self.state.heartbeats:  # nothing but the autopilot's HEARTBEAT identifies it
            return
        if mid == _MSG_LOCAL_POSITION_NED:
            if not self._plausible_time(msg.time_boot_ms, now):
                return
            self._drive(now, Received())
            self._on_position(msg, now)
            return
        self._drive(now, Received())
        if mid == _MSG_ATTITUDE:
            self.state.attitude = AttitudeSample(msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw,
                                                 msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        elif mid == _MSG_ATTITUDE_QUATERNION:
            self.state.q_ned_frd = (msg.q1, msg.q2, msg.q3, msg.q4)
            self.state.q_time_boot_ms = msg.time_boot_ms
        elif mid == _MSG_COMMAND_ACK:
            self._commands.on_ack(msg)
        elif mid == _MSG_TIMESYNC:
            self._on_timesync(msg, now)
        elif mid == _MSG_PARAM_VALUE:
            name = msg.param_id if isinstance(msg.param_id, str) else bytes(msg.param_id).decode("ascii", "replace")
            for fut in self._param_waiters.pop(name.rstrip("\x00"), []):
                if not fut.done():
                    fut.set_result(float(msg.param_value))
        elif mid == _MSG_EXTENDED_SYS_STATE:
            try:
                self.state.landed_state = LandedState(msg.landed_state)
            except ValueError:
                self.state.landed_state = LandedState.UNDEFINED
        elif mid == _MSG_SYS_STATUS:
            self.state.sys_status = SysStatus(msg.onboard_control_sensors_present, msg.onboard_control_sensors_enabled,
                                              msg.onboard_control_sensors_health, msg.load,
                                              msg.voltage_battery, msg.battery_remaining)
        elif mid == _MSG_WINCH_STATUS:  # a load-sensing airframe's line tension, kg (NaN: not measured)
            if math.isfinite(msg.tension) and 0.0 <= msg.tension < 1000.0:
                self.state.winch_tension_kg = float(msg.tension)
        elif mid == _MSG_STATUSTEXT:
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            text = text.rstrip("\x00")
            self.statustexts.append(StatusText(msg.severity, text, now))
            _LOG.log(_STATUSTEXT_LEVEL.get(msg.severity, logging.INFO), "autopilot: %s", text)

    def _on_timesync(self, msg: mavlink2.MAVLink_message, now: float) -> None:
        if msg.tc1 == 0:  # the autopilot's own request: answer it, as PX4's peers do
            self._transport.send(self._transport.mav.timesync_encode(int(now * 1e9), msg.ts1))
            return
        self._timesync.on_answer(msg.tc1, msg.ts1, now)

    def _plausible_time(self, time_boot_ms: int, now: float) -> bool:
        """Drop a position out of the stream's consensus on vehicle time (a forgery, or a stream that
        moved on: accepted after ``time_resync_samples`` consistent ones)."""
        if self._clock.accept(time_boot_ms, now):
            return True
        self._stats.rx_time_jumps = self._clock.dropped
        n = self._clock.dropped
        if n == 1 or n % 100 == 0:
            last = self.state.last_position
            jump_s = math.nan if last is None else (int(time_boot_ms) - last.time_boot_ms) / 1000.0
            _LOG.warning("LOCAL_POSITION_NED dropped: time_boot_ms %+.3g s from the stream's (%d so far)", jump_s, n)
        return False

    def _on_position(self, msg: mavlink2.MAVLink_message, now: float) -> None:
        st = self.state
        sample = TelemetrySample(msg.time_boot_ms, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                                 st.attitude, st.q_ned_frd, st.q_time_boot_ms, now)
        st.last_position = sample
        self._stats.telemetry_samples += 1
        self._telemetry.publish(sample)
        self._stats.telemetry_queue_overflows = self._telemetry.overflows

    def _on_heartbeat(self, msg: mavlink2.MAVLink_message, now: float) -> None:
        cfg = self.config
        if cfg.require_px4 and msg.autopilot != _ML.MAV_AUTOPILOT_PX4:
            if self.state.heartbeats == 0:
                _LOG.warning("component %d.%d is not a PX4 autopilot (autopilot=%d); ignored",
                             cfg.autopilot_system_id, cfg.autopilot_component_id, msg.autopilot)
            self._foreign_ids += 1
            return
        st = self.state
        if st.heartbeats == 0:  # identified: from now on only this peer is heard (and answered)
            self._transport.lock_peer()
        st.heartbeats += 1
        st.armed = bool(msg.base_mode & _ML.MAV_MODE_FLAG_SAFETY_ARMED)
        st.system_status = msg.system_status
        st.mode = decode_px4_mode(msg.custom_mode)
        self._drive(now, Heartbeat(st.mode, msg.system_status))
        if self._ready is not None and not self._ready.done():
            self._ready.set_result(True)
        for wanted, fut in self._mode_waiters:
            if wanted == st.mode and not fut.done():
                fut.set_result(True)
        self._commands.on_state(st)

    # ================================================================== supervision
    def _drive(self, now: float, event: object) -> None:
        """Step the supervisor and carry out its actions; keep its timer armed."""
        for action in self._sup.step(now, event):
            if isinstance(action, Emit):
                ev = action.event
                if isinstance(ev, LinkLost):
                    self._stats.link_losses += 1
                elif isinstance(ev, Failsafe):
                    self._stats.failsafes += 1
                self._emit(ev)
            elif isinstance(action, RequestMode):
                self._spawn(self.set_mode(action.mode), action.why)
            elif isinstance(action, RequestOffboard):
                self._spawn(self.start_offboard(), "reconnect-resume")
        self.state.connected = self.state.heartbeats > 0 and not self._sup.link_lost
        deadline = self._sup.next_deadline_s
        if self._closed or deadline == math.inf:
            return
        timer = self._timer
        if timer is None or timer.cancelled() or deadline < timer.when():
            if timer is not None:
                timer.cancel()
            self._timer_due_s = deadline
            self._timer = self._loop.call_at(deadline, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        now = self._loop.time()
        if now - self._timer_due_s > _LATE_TIMER_S:
            # this process did not run (its own stall): read what queued meanwhile, then judge
            self._timer_due_s = now + 0.05
            self._timer = self._loop.call_at(self._timer_due_s, self._on_timer)
            return
        self._drive(now, Tick())

    def _spawn(self, coro, name: str) -> None:
        task = self._loop.create_task(coro, name=f"px4-session-{name}")
        self._tasks.append(task)

        def done(t: asyncio.Task) -> None:
            if t in self._tasks:
                self._tasks.remove(t)
            if not t.cancelled() and t.exception() is not None:
                _LOG.error("%s failed: %s", name, t.exception())

        task.add_done_callback(done)

    # ================================================================== sending
    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.config.heartbeat_rate_hz
        mav = self._transport.mav
        while True:
            self._transport.send(mav.heartbeat_encode(_ML.MAV_TYPE_ONBOARD_CONTROLLER, _ML.MAV_AUTOPILOT_INVALID,
                                                      0, 0, _ML.MAV_STATE_ACTIVE))
            await asyncio.sleep(period)

    async def _timesync_loop(self) -> None:
        """TIMESYNC requests paced by vehicle time, sent on a wall-clock poll measured from the
        stream's newest sample (never on a sample's arrival: :mod:`companion.mavlink.timesync`)."""
        period = 1.0 / self.config.timesync.poll_hz
        mav = self._transport.mav
        while True:
            ts1 = self._timesync.poll(self._loop.time(), self._clock.newest_s)
            if ts1 is not None:
                self._transport.send(mav.timesync_encode(0, ts1))
            await asyncio.sleep(period)

    def send_attitude_target(self, time_boot_ms: int, q_ned_frd: tuple[float, float, float, float],
                             thrust_norm: float) -> bool:
        """Send one SET_ATTITUDE_TARGET (attitude + thrust, body rates ignored) without blocking.

        Parameters
        ----------
        time_boot_ms : int
            Vehicle time the setpoint belongs to (the telemetry time it answers), >= 0.
        q_ned_frd : 4 floats
            Attitude setpoint ``(w, x, y, z)`` rotating NED into FRD; unit norm (within 1e-3;
            it is renormalised before sending).
        thrust_norm : float
            Collective thrust in [0, 1].

        Returns
        -------
        bool
            True if sent. False if commanding is stopped (failsafe, link loss, closed: counted in
            ``stats.setpoints_dropped``) or the setpoint is invalid (NaN, non-unit quaternion,
            thrust outside [0, 1]: logged and counted in ``stats.setpoints_rejected``).
        """
        if not self._sup.commanding or self._transport is None:
            self._stats.setpoints_dropped += 1
            return False
        try:
            w, x, y, z = (float(v) for v in q_ned_frd)
            thrust = float(thrust_norm)
            t_ms = int(time_boot_ms)
        except (TypeError, ValueError):
            return self._reject("setpoint is not (time_boot_ms, 4 quaternion floats, thrust)")
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if not (abs(norm - 1.0) <= 1e-3):  # also catches NaN
            return self._reject(f"quaternion norm {norm!r} is not 1")
        if not (0.0 <= thrust <= 1.0):
            return self._reject(f"thrust_norm {thrust!r} is outside [0, 1]")
        if t_ms < 0:
            return self._reject(f"time_boot_ms {t_ms} is negative")
        cfg = self.config
        # a quaternion that is unit to float precision goes out unchanged (bit-exact log replay)
        q_send = (w, x, y, z) if abs(norm - 1.0) <= 1e-6 else (w / norm, x / norm, y / norm, z / norm)
        msg = self._transport.mav.set_attitude_target_encode(
            t_ms & 0xFFFFFFFF, cfg.autopilot_system_id, cfg.autopilot_component_id, _IGNORE_BODY_RATES,
            q_send, 0.0, 0.0, 0.0, thrust)
        if not self._transport.send(msg):
            self._stats.setpoints_dropped += 1
            return False
        self._stats.setpoints_sent += 1
        self._drive(self._loop.time(), SetpointSent())
        return True

    def _reject(self, why: str) -> bool:
        self._stats.setpoints_rejected += 1
        n = self._stats.setpoints_rejected
        if n == 1 or n % 100 == 0:
            _LOG.warning("setpoint rejected (%d so far): %s", n, why)
        return False
