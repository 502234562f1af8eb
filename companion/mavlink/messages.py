"""Plain data of the PX4 session (no I/O): telemetry views, events, settings, errors.

PX4 flight modes travel in HEARTBEAT ``custom_mode`` as ``main << 16 | sub << 24``
(``px4_custom_mode.h``). :func:`decode_px4_mode` and :func:`encode_px4_mode` convert
between that integer and a :class:`FlightMode`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

from companion.mavlink.timesync import TimesyncParams

__all__ = [
    "AttitudeSample", "AutopilotLost", "CommandAck", "CommandRejected", "CommandTimeout", "ConnectTimeout", "Failsafe",
    "FlightMode", "LandedState", "LinkLost", "LinkRestored", "ModeChanged", "OffboardError",
    "PX4_AUTO_LAND", "PX4_AUTO_LOITER", "PX4_OFFBOARD", "PX4_POSCTL", "ReconnectPolicy",
    "SessionClosed", "SessionConfig", "SessionError", "SessionEvent", "SessionStats", "StatusText",
    "SysStatus", "TelemetrySample", "VehicleState", "decode_px4_mode", "encode_px4_mode",
]
_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
               7: "STABILIZED", 8: "RATTITUDE"}
_AUTO_SUB_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                   8: "FOLLOW_TARGET", 9: "PRECLAND"}


class FlightMode(NamedTuple):
    """A PX4 flight mode: ``main`` (1 MANUAL ... 6 OFFBOARD ...) and ``sub`` (AUTO sub-mode, else 0)."""

    main: int
    sub: int = 0

    @property
    def name(self) -> str:
        """``"OFFBOARD"``, ``"AUTO.LOITER"``, or ``"UNKNOWN(main.sub)"``."""
        main = _MAIN_NAMES.get(self.main)
        if main is None:
            return f"UNKNOWN({self.main}.{self.sub})"
        if self.main == 4:
            return f"AUTO.{_AUTO_SUB_NAMES.get(self.sub, str(self.sub))}"
        return main

    def __str__(self) -> str:
        return self.name


PX4_POSCTL = FlightMode(3, 0)
PX4_OFFBOARD = FlightMode(6, 0)
PX4_AUTO_LOITER = FlightMode(4, 3)
PX4_AUTO_LAND = FlightMode(4, 6)


def decode_px4_mode(custom_mode: int) -> FlightMode:
    """Split HEARTBEAT ``custom_mode`` into PX4 main and sub mode.

    >>> decode_px4_mode(6 << 16)
    FlightMode(main=6, sub=0)
    """
    custom_mode = int(custom_mode)
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    return FlightMode(main, sub if main == 4 else 0)


def encode_px4_mode(mode: FlightMode) -> int:
    """Inverse of :func:`decode_px4_mode`."""
    return (mode.main & 0xFF) << 16 | (mode.sub & 0xFF) << 24


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE from EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """Latest attitude as received.

    Attributes
    ----------
    time_boot_ms : int
        Vehicle time of the ATTITUDE message.
    roll_rad, pitch_rad, yaw_rad : float
        Euler angles (ZYX, NED -> FRD).
    rollspeed_rad_s, pitchspeed_rad_s, yawspeed_rad_s : float
        Body rates (FRD).
    """

    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """One control-loop input: a LOCAL_POSITION_NED with the latest attitude known at that moment.

    Attributes
    ----------
    time_boot_ms : int
        Vehicle time of the position (the clock the control loop runs on).
    pos_ned_m : tuple of 3 float
        Position x, y, z in the local NED frame, metres.
    vel_ned_m_s : tuple of 3 float
        Velocity in the local NED frame, m/s.
    attitude : AttitudeSample or None
        Latest ATTITUDE (None until one arrived).
    q_ned_frd : tuple of 4 float or None
        Latest ATTITUDE_QUATERNION ``(w, x, y, z)`` (None until one arrived).
    q_time_boot_ms : int
        Vehicle time of ``q_ned_frd`` (0 if none).
    received_monotonic_s : float
        ``time.monotonic()`` when the position packet was decoded (for latency measurements only).
    """

    time_boot_ms: int
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    attitude: AttitudeSample | None
    q_ned_frd: tuple[float, float, float, float] | None
    q_time_boot_ms: int
    received_monotonic_s: float


@dataclass(frozen=True, slots=True)
class StatusText:
    """A STATUSTEXT from the autopilot (severity: MAV_SEVERITY, 0 emergency .. 7 debug)."""

    severity: int
    text: str
    received_monotonic_s: float


@dataclass(frozen=True, slots=True)
class SysStatus:
    """The health part of SYS_STATUS (bit fields as MAV_SYS_STATUS_SENSOR)."""

    sensors_present: int
    sensors_enabled: int
    sensors_health: int
    load_permille: int
    battery_voltage_mv: int
    battery_remaining_pct: int


@dataclass(frozen=True, slots=True)
class CommandAck:
    """A COMMAND_ACK matched to the command we sent (result: MAV_RESULT)."""

    command: int
    result: int
    progress: int = 0
    result_param2: int = 0
    attempts: int = 1

    @property
    def accepted(self) -> bool:
        return self.result == 0


@dataclass
class VehicleState:
    """What the session knows of the vehicle (updated in place from telemetry).

    Attributes
    ----------
    connected : bool
        An autopilot HEARTBEAT was seen and the link is not lost.
    armed : bool
        From HEARTBEAT base_mode bit 128.
    mode : FlightMode or None
        From HEARTBEAT custom_mode (None before the first HEARTBEAT).
    system_status : int
        MAV_STATE from HEARTBEAT (3 standby, 4 active, 5 critical ...).
    landed_state : LandedState
        From EXTENDED_SYS_STATE.
    sys_status : SysStatus or None
    attitude : AttitudeSample or None
    q_ned_frd : tuple or None
    last_position : TelemetrySample or None
    heartbeats : int
        Autopilot HEARTBEATs received.
    winch_tension_kg : float or None
        The latest WINCH_STATUS ``tension`` (a load-sensing airframe's line or gripper load, kg);
        None until one arrives (most airframes send none). Readings outside [0, 1000) kg or NaN
        are ignored.

    The STATUSTEXT log is ``Px4Session.statustexts`` (a bounded deque).
    """

    connected: bool = False
    armed: bool = False
    mode: FlightMode | None = None
    system_status: int = 0
    landed_state: LandedState = LandedState.UNDEFINED
    sys_status: SysStatus | None = None
    attitude: AttitudeSample | None = None
    q_ned_frd: tuple[float, float, float, float] | None = None
    q_time_boot_ms: int = 0
    last_position: TelemetrySample | None = None
    heartbeats: int = 0
    winch_tension_kg: float | None = None


# ---------------------------------------------------------------------- events
@dataclass(frozen=True, slots=True)
class LinkLost:
    """No packet from the autopilot for ``silence_s`` (monotonic clock); commanding stopped."""

    silence_s: float
    was_offboard: bool


@dataclass(frozen=True, slots=True)
class LinkRestored:
    """Packets from the autopilot again after ``outage_s``; ``action`` is what the policy did."""

    outage_s: float
    action: str
    mode: FlightMode | None


@dataclass(frozen=True, slots=True)
class ModeChanged:
    """HEARTBEAT shows a new flight mode; ``requested`` is True if this session asked for it."""

    old: FlightMode | None
    new: FlightMode
    requested: bool


@dataclass(frozen=True, slots=True)
class Failsafe:
    """The autopilot left OFFBOARD without being asked (``reason`` says what we saw); commanding stopped."""

    old: FlightMode | None
    new: FlightMode
    system_status: int
    reason: str


@dataclass(frozen=True, slots=True)
class AutopilotLost:
    """No packet from the autopilot for ``silence_s`` (>= ``autopilot_lost_s``): the session gives up on it."""

    silence_s: float


SessionEvent = LinkLost | LinkRestored | ModeChanged | Failsafe | AutopilotLost


# ---------------------------------------------------------------------- settings and errors
class SessionError(RuntimeError):
    """Base class of the session's errors."""


class ConnectTimeout(SessionError):
    """No PX4 autopilot HEARTBEAT within the connect timeout."""


class CommandTimeout(SessionError):
    """A command got no final COMMAND_ACK after all attempts."""


class CommandRejected(SessionError):
    """A command was acknowledged with a result other than ACCEPTED (``ack`` holds it)."""

    def __init__(self, message: str, ack: CommandAck) -> None:
        super().__init__(message)
        self.ack = ack


class OffboardError(SessionError):
    """The offboard handshake could not be done (no setpoint stream, or the mode did not change)."""


class SessionClosed(SessionError):
    """The session was closed while waiting."""


@dataclass(frozen=True)
class ReconnectPolicy:
    """What to do when the link returns after a loss during OFFBOARD (see the module docstring).

    Attributes
    ----------
    action : {"hold", "land", "resume"}
        Default ``"hold"``.
    resume_after_setpoints : int
        ``resume`` only: setpoints to stream after reconnection before re-entering OFFBOARD.
        Default 20 (0.2 s at 100 Hz); range 1..10000.
    operator_allows_resume : bool
        ``resume`` only: the operator's permission; without it ``resume`` acts as ``hold``.
        Default False.
    """

    action: Literal["hold", "land", "resume"] = "hold"
    resume_after_setpoints: int = 20
    operator_allows_resume: bool = False

    def __post_init__(self) -> None:
        if self.action not in ("hold", "land", "resume"):
            raise ValueError(f"action must be hold, land or resume, got {self.action!r}")
        if not 1 <= self.resume_after_setpoints <= 10000:
            raise ValueError(f"resume_after_setpoints must be in 1..10000, got {self.resume_after_setpoints}")


@dataclass(frozen=True)
class SessionConfig:
    """Settings of a :class:`Px4Session` (all times in seconds, monotonic clock).

    Attributes
    ----------
    url : str
        Link, e.g. ``"udpin:0.0.0.0:14540"`` (default, PX4 SITL's offboard link),
        ``"udpout:127.0.0.1:14580"``, ``"serial:/dev/ttyAMA0:921600"``.
    system_id : int
        Our system id; companions share the vehicle's. Default 1, range 1..255.
    component_id : int
        Our component id. Default 191 (MAV_COMP_ID_ONBOARD_COMPUTER); 195 is MAVSDK's. 1..255.
    autopilot_system_id, autopilot_component_id : int
        The autopilot's ids. Default 1 and 1.
    require_px4 : bool
        Accept only an autopilot whose HEARTBEAT says MAV_AUTOPILOT_PX4. Default True.
    heartbeat_rate_hz : float
        Our HEARTBEAT rate. Default 1.0, range (0, 50].
    connect_timeout_s : float
        :meth:`Px4Session.wait_ready` default timeout. Default 10.0.
    command_timeout_s : float
        Wait for a COMMAND_ACK per attempt. Default 0.5.
    command_attempts : int
        Sends of one COMMAND_LONG before giving up (confirmation 0, 1, 2...), within
        ``command_total_s``. Default 8, 1..20.
    in_progress_timeout_s : float
        After an IN_PROGRESS ack, how long to wait for the final ack. Default 10.0.
    mode_confirm_timeout_s : float
        How long a requested mode may take to appear in HEARTBEAT. Default 3.0.
    link_loss_timeout_s : float
        Silence of the autopilot that counts as link loss. Default 0.5, range (0, 60]. Against
        a lockstep simulator, which is silent while it waits for setpoints (the SITL stub: until
        the first setpoint, and for ``--lockstep-idle-s`` after the last one), use more than
        that silence, e.g. 2.0.
    autopilot_lost_s : float
        Total silence after which the autopilot counts as gone (:class:`AutopilotLost`;
        commanding stays stopped). Default 3.0, range [link_loss_timeout_s, 3600].
    max_time_lead_s : float
        A LOCAL_POSITION_NED further ahead than this of what the stream's fastest delivery and the
        wall clock since explain is out of the stream: dropped and counted (``stats.rx_time_jumps``;
        :class:`~companion.mavlink.stream_clock.StreamClock`). Default 0.1, range (0, 60].
    max_time_lag_s : float
        ... or further behind the newest sample than this. Default 1.0, range (0, 3600].
    time_resync_samples : int
        Out-of-stream samples in a row, consistent with each other, that move the stream (a
        reboot, a real clock jump). Default 3, range 1..1000.
    command_total_s : float
        Bound on the retries of one COMMAND_LONG (backoff from ``command_timeout_s``, x1.5 per
        attempt, up to ``command_attempts`` sends). Default 5.0.
    signing_key : bytes
        MAVLink 2 signing secret (32 bytes; ``b""``: no signing). Never logged. Default ``b""``.
    signing_link_id : int
        Our signing link id, 0..255. Default 0.
    reconnect_heartbeat_wait_s : float
        After a link loss, the reconnect policy waits for a fresh HEARTBEAT (the vehicle's mode);
        if none comes within this time it acts on the last known mode. Default 2.0.
    offboard_min_setpoints : int
        Setpoints streamed without a gap before :meth:`Px4Session.start_offboard` may ask for
        OFFBOARD. Default 10, range 1..10000.
    offboard_stream_max_gap_s : float
        A longer gap between setpoints restarts that count (PX4 wants > 2 Hz). Default 0.3.
    telemetry_queue_len, event_queue_len : int
        Capacity of the async iterators' queues; the oldest item is dropped when full.
        Default 256 and 256.
    statustext_keep : int
        STATUSTEXT messages kept in :attr:`Px4Session.statustexts`. Default 200.
    tlog_path : str
        Record every packet sent and received here (``""``: no recording). Default ``""``.
    reconnect : ReconnectPolicy
        Behaviour after a link loss during OFFBOARD. Default ``hold``.
    timesync : TimesyncParams
        TIMESYNC requests measuring the link's round trip (:attr:`Px4Session.round_trip_s`).
        Default 5 Hz of vehicle time, the median of the last 30.
    """

    url: str = "udpin:0.0.0.0:14540"
    system_id: int = 1
    component_id: int = 191
    autopilot_system_id: int = 1
    autopilot_component_id: int = 1
    require_px4: bool = True
    heartbeat_rate_hz: float = 1.0
    connect_timeout_s: float = 10.0
    command_timeout_s: float = 0.5
    command_attempts: int = 8
    in_progress_timeout_s: float = 10.0
    mode_confirm_timeout_s: float = 3.0
    link_loss_timeout_s: float = 0.5
    reconnect_heartbeat_wait_s: float = 2.0
    autopilot_lost_s: float = 3.0
    max_time_lead_s: float = 0.1
    max_time_lag_s: float = 1.0
    time_resync_samples: int = 3
    command_total_s: float = 5.0
    signing_key: bytes = field(default=b"", repr=False)
    signing_link_id: int = 0
    offboard_min_setpoints: int = 10
    offboard_stream_max_gap_s: float = 0.3
    telemetry_queue_len: int = 256
    event_queue_len: int = 256
    statustext_keep: int = 200
    tlog_path: str = ""
    reconnect: ReconnectPolicy = field(default_factory=ReconnectPolicy)
    timesync: TimesyncParams = field(default_factory=TimesyncParams)

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id", "autopilot_system_id", "autopilot_component_id"):
            v = getattr(self, name)
            if not 1 <= v <= 255:
                raise ValueError(f"{name} must be in 1..255, got {v}")
        if not 0.0 < self.heartbeat_rate_hz <= 50.0:
            raise ValueError(f"heartbeat_rate_hz must be in (0, 50], got {self.heartbeat_rate_hz}")
        for name in ("connect_timeout_s", "command_timeout_s", "in_progress_timeout_s",
                     "mode_confirm_timeout_s", "offboard_stream_max_gap_s", "reconnect_heartbeat_wait_s"):
            v = getattr(self, name)
            if not 0.0 < v <= 3600.0:
                raise ValueError(f"{name} must be in (0, 3600] s, got {v}")
        if not 0.0 < self.link_loss_timeout_s <= 60.0:
            raise ValueError(f"link_loss_timeout_s must be in (0, 60] s, got {self.link_loss_timeout_s}")
        if not self.link_loss_timeout_s <= self.autopilot_lost_s <= 3600.0:
            raise ValueError(f"autopilot_lost_s must be in [link_loss_timeout_s, 3600] s, got {self.autopilot_lost_s}")
        for name, hi in (("max_time_lead_s", 60.0), ("max_time_lag_s", 3600.0), ("command_total_s", 3600.0)):
            if not 0.0 < getattr(self, name) <= hi:
                raise ValueError(f"{name} must be in (0, {hi:g}] s, got {getattr(self, name)}")
        if not 1 <= self.time_resync_samples <= 1000:
            raise ValueError(f"time_resync_samples must be in 1..1000, got {self.time_resync_samples}")
        if self.signing_key and len(self.signing_key) != 32:
            raise ValueError(f"signing_key must be 32 bytes, got {len(self.signing_key)}")
        if not 0 <= self.signing_link_id <= 255:
            raise ValueError(f"signing_link_id must be in 0..255, got {self.signing_link_id}")
        if not 1 <= self.command_attempts <= 20:
            raise ValueError(f"command_attempts must be in 1..20, got {self.command_attempts}")
        if not 1 <= self.offboard_min_setpoints <= 10000:
            raise ValueError(f"offboard_min_setpoints must be in 1..10000, got {self.offboard_min_setpoints}")
        for name in ("telemetry_queue_len", "event_queue_len", "statustext_keep"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class SessionStats:
    """Counters of the session (mutable; read only)."""

    setpoints_sent: int = 0
    setpoints_dropped: int = 0
    setpoints_rejected: int = 0
    telemetry_samples: int = 0
    telemetry_queue_overflows: int = 0
    commands_sent: int = 0
    link_losses: int = 0
    failsafes: int = 0
    commands_confirmed_by_state: int = 0
    message_interval_failures: int = 0
    rx_foreign_dropped: int = 0
    rx_time_jumps: int = 0
    rx_time_resyncs: int = 0
    rx_unsigned_dropped: int = 0
    timesync_answered: int = 0
    timesync_rejected: int = 0
