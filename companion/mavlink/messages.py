"""Typed views of PX4 telemetry and the session's events (plain data, no I/O).

PX4 flight modes travel in HEARTBEAT ``custom_mode`` as ``main << 16 | sub << 24``
(``px4_custom_mode.h``). :func:`decode_px4_mode` and :func:`encode_px4_mode` convert
between that integer and a :class:`FlightMode`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import NamedTuple

__all__ = [
    "AttitudeSample", "CommandAck", "Failsafe", "FlightMode", "LandedState", "LinkLost",
    "LinkRestored", "ModeChanged", "PX4_AUTO_LAND", "PX4_AUTO_LOITER", "PX4_OFFBOARD",
    "PX4_POSCTL", "SessionEvent", "StatusText", "SysStatus", "TelemetrySample", "VehicleState",
    "decode_px4_mode", "encode_px4_mode",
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
    statustexts: list[StatusText] = field(default_factory=list)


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


SessionEvent = LinkLost | LinkRestored | ModeChanged | Failsafe
