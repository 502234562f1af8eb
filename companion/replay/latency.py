"""Response times of a flight's setpoints, read from the companion's own ``flight.tlog``.

The companion records every packet it reads or sends, stamped with the wall clock at that
moment. For each SET_ATTITUDE_TARGET it sent, the response time is its stamp minus the stamp of the
newest LOCAL_POSITION_NED it had read before it: decoding, the control step, encoding and the
send, plus any time the companion's process was not scheduled in between. Gaps in the telemetry
itself (the vehicle, the link or a descheduled simulator) are not the companion's and do not
appear here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavkit.tlog import frame_records

__all__ = ["SetpointTiming", "setpoint_timing"]


@dataclass(frozen=True)
class SetpointTiming:
    """What :func:`setpoint_timing` found.

    Attributes
    ----------
    telemetry_samples : int
        LOCAL_POSITION_NED packets read from the autopilot (system 1, component 1).
    answered_samples : int
        Of those, how many were answered by a setpoint before the next sample was read.
    time_boot_ms : numpy.ndarray
        Vehicle time of each answered sample, ms.
    response_ms : numpy.ndarray
        Response time of each answer, ms.
    """

    telemetry_samples: int
    answered_samples: int
    time_boot_ms: np.ndarray
    response_ms: np.ndarray


def setpoint_timing(tlog_path: str | Path) -> SetpointTiming:
    """Pair each setpoint with the telemetry sample it answered (see the module docstring)."""
    data = Path(tlog_path).read_bytes()
    mav = mavlink.MAVLink(None)
    warnings: list[str] = []
    n_samples = 0
    pending: tuple[int, int] | None = None  # (stamp_us, time_boot_ms) of the newest unanswered sample
    t_ms: list[int] = []
    resp_ms: list[float] = []
    for pos, end, msgid, sysid, compid in frame_records(data, warnings, mav):
        if msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED and sysid == 1 and compid == 1:
            try:
                msg = mav.decode(bytearray(data[pos + 8:end]))
            except Exception:  # pymavlink raises several types on a damaged packet: skip it
                continue
            n_samples += 1
            pending = (int.from_bytes(data[pos:pos + 8], "big"), int(msg.time_boot_ms))
        elif msgid == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET and pending is not None:
            t_ms.append(pending[1])
            resp_ms.append((int.from_bytes(data[pos:pos + 8], "big") - pending[0]) / 1000.0)
            pending = None
    return SetpointTiming(n_samples, len(resp_ms), np.asarray(t_ms, dtype=np.int64), np.asarray(resp_ms))
