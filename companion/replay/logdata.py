"""What a log source hands to the estimators: timestamped series on the log's own clock.

Every source (MAVLink ``.tlog``, PX4 ``.ulg``, a ``companion fly`` record) is reduced to the
same :class:`LogData`: a handful of :class:`Series` (time in seconds on the vehicle's clock,
values in SI units, NED sign conventions as the autopilot published them), the armed and
landed state, the autopilot's own hover-thrust estimate when it logged one, payload events,
and an inventory of everything else the file held (so that a log with nothing to estimate can
say what it *did* contain).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["ControlStep", "LogData", "ReplayError", "Series", "empty_series", "make_series"]


class ReplayError(ValueError):
    """A log cannot be read or replayed (the message says which file and why)."""


@dataclass(frozen=True)
class Series:
    """Samples of one signal.

    Attributes
    ----------
    t_s : ndarray of float64
        Sample times on the log's own clock (vehicle time since boot), seconds, ascending.
    value : ndarray of float64
        The samples, same length as ``t_s``.
    """

    t_s: np.ndarray
    value: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def window(self, t0_s: float, t1_s: float) -> "Series":
        """The samples with ``t0_s <= t_s <= t1_s``."""
        lo = int(np.searchsorted(self.t_s, t0_s, side="left"))
        hi = int(np.searchsorted(self.t_s, t1_s, side="right"))
        return Series(self.t_s[lo:hi], self.value[lo:hi])


def empty_series() -> Series:
    """A series with no samples."""
    return Series(np.zeros(0), np.zeros(0))


def make_series(t_s: list[float] | np.ndarray, value: list[float] | np.ndarray) -> Series:
    """A :class:`Series` from two equal-length sequences, sorted by time (stable); samples with a
    non-finite time or value are dropped (a NaN in a log is a missing sample)."""
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(value, dtype=np.float64)
    finite = np.isfinite(t) & np.isfinite(v)
    if not finite.all():
        t, v = t[finite], v[finite]
    if t.shape[0] and np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
    return Series(t, v)


@dataclass(frozen=True)
class ControlStep:
    """One step of a companion control loop as it went over the link.

    Attributes
    ----------
    t_s : float
        Vehicle time of the telemetry that triggered the step, seconds.
    z_ned_m : float
        The ``LOCAL_POSITION_NED.z`` the loop read (float32 as transmitted), metres, NED.
    thrust_norm : float
        The ``SET_ATTITUDE_TARGET.thrust`` the loop sent in answer (float32 as transmitted), 0..1.
    tilt_factor : float
        ``R33 = 1 - 2 (qx^2 + qy^2)`` of the setpoint quaternion sent (``cos(roll) cos(pitch)``):
        the share of the commanded thrust that points up.
    vz_ned_m_s : float
        The ``LOCAL_POSITION_NED.vz`` of the same sample, m/s, NED.
    speed_xy_m_s : float
        Horizontal speed of the same sample, m/s.
    """

    t_s: float
    z_ned_m: float
    thrust_norm: float
    tilt_factor: float = 1.0
    vz_ned_m_s: float = 0.0
    speed_xy_m_s: float = 0.0


@dataclass
class LogData:
    """Everything the estimators and the report need from one log.

    Attributes
    ----------
    path : Path
        The file (or flight-record folder) read.
    format : str
        ``"tlog"``, ``"ulog"`` or ``"flight"`` (a ``companion fly`` output folder).
    autopilot : str
        ``"PX4"``, ``"ArduPilot"``, another MAVLink autopilot name, or ``"unknown"``.
    z_ned_m, vz_ned_m_s, az_ned_m_s2 : Series
        Local position z, its rate and acceleration as the autopilot's estimator published them
        (NED, down positive). ``az_ned_m_s2`` is empty when the log has no acceleration.
    tilt_cos : Series
        ``cos(roll) cos(pitch)``: the share of body thrust that points up.
    thrust_norm : Series
        Collective thrust setpoint, normalised 0..1.
    thrust_source : str
        Where ``thrust_norm`` came from (message or topic name), ``""`` when none.
    armed : Series
        1.0 armed, 0.0 disarmed, at each change report.
    in_air : Series or None
        1.0 in the air (also take-off and landing), 0.0 on the ground; None when the log has no
        land-detector state.
    px4_hover_thrust : Series
        The autopilot's own hover-thrust estimate (PX4 ``hover_thrust_estimate``), when valid.
    hover_thrust_param_norm : float or None
        The autopilot's hover-thrust parameter (PX4 ``MPC_THR_HOVER``) when logged.
    events : list of (float, str)
        Payload and mode events (``"grab"``, ``"release"``...), vehicle time in seconds.
    steps : list of ControlStep
        The companion's control steps (telemetry z paired with the setpoint sent in answer), in
        link order; empty for logs not written by the companion.
    message_counts : dict of str to int
        Inventory: how many of each message/topic the file held (all of them, used or not).
    duration_s : float
        Span of the vehicle clock covered by the log, seconds.
    warnings : list of str
        What was skipped or doubtful (corrupt records, missing topics...).
    """

    path: Path
    format: str
    autopilot: str = "unknown"
    z_ned_m: Series = field(default_factory=empty_series)
    vz_ned_m_s: Series = field(default_factory=empty_series)
    az_ned_m_s2: Series = field(default_factory=empty_series)
    tilt_cos: Series = field(default_factory=empty_series)
    thrust_norm: Series = field(default_factory=empty_series)
    thrust_source: str = ""
    armed: Series = field(default_factory=empty_series)
    in_air: Series | None = None
    px4_hover_thrust: Series = field(default_factory=empty_series)
    hover_thrust_param_norm: float | None = None
    events: list[tuple[float, str]] = field(default_factory=list)
    steps: list[ControlStep] = field(default_factory=list)
    message_counts: dict[str, int] = field(default_factory=dict)
    t_first_s: float = float("nan")
    t_last_s: float = float("nan")
    warnings: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        if not (np.isfinite(self.t_first_s) and np.isfinite(self.t_last_s)):
            return 0.0
        return max(0.0, self.t_last_s - self.t_first_s)

    @property
    def total_messages(self) -> int:
        return int(sum(self.message_counts.values()))
