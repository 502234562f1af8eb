"""MAVLink ``.tlog`` source: the records of any autopilot reduced to :class:`LogData`.

A ``.tlog`` is a sequence of records, each an 8-byte big-endian microsecond stamp followed by one
raw MAVLink packet (see :mod:`mavkit.tlog`). This reader frames the records itself and
hands only the packets it needs to pymavlink's decoder (which checks the CRC): HEARTBEAT,
ATTITUDE, LOCAL_POSITION_NED, EXTENDED_SYS_STATE, ATTITUDE_TARGET and PARAM_VALUE (the hover-thrust
parameter, PX4 ``MPC_THR_HOVER`` or ArduPilot ``MOT_THST_HOVER``) from the vehicle, and
SET_ATTITUDE_TARGET and COMMAND_LONG sent to it. Every other message is counted and skipped
without decoding, which is why replay reads a log faster than a plain ``recv_match`` loop.

Damaged files are read as far as possible: a record whose framing or CRC is wrong is dropped,
the reader resynchronises on the next record whose packet decodes, and a truncated tail is
ignored, each with a warning in :attr:`LogData.warnings`.

Time is the vehicle's own clock (``time_boot_ms / 1000``). Messages that carry no time
(HEARTBEAT, EXTENDED_SYS_STATE, the companion's setpoints) take the vehicle time of the latest
timed vehicle message before them.
"""

from __future__ import annotations

import logging
import math
import struct
from pathlib import Path
from typing import Iterator

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.replay.logdata import ControlStep, LogData, ReplayError, make_series

from mavkit.tlog import frame_records, looks_like_tlog

__all__ = ["AUTOPILOT_NAMES", "frame_records", "looks_like_tlog", "read_tlog"]

_LOG = logging.getLogger(__name__)
_STAMP = struct.Struct(">Q")

_ID_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_ID_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
_ID_LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_ID_SAT = mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
_ID_AT = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
_ID_CMD = mavlink.MAVLINK_MSG_ID_COMMAND_LONG
_ID_ESS = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
_ID_PARAM = mavlink.MAVLINK_MSG_ID_PARAM_VALUE
_WANTED = frozenset((_ID_HEARTBEAT, _ID_ATTITUDE, _ID_LPN, _ID_SAT, _ID_AT, _ID_CMD, _ID_ESS, _ID_PARAM))

#: Hover-thrust parameters by autopilot (a ground station's parameter download puts them in the log).
_HOVER_PARAMS = ("MPC_THR_HOVER", "MOT_THST_HOVER")

_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6
_MAV_TYPE_ONBOARD_CONTROLLER = 18
_COMP_AUTOPILOT = 1
_ARMED_FLAG = 128
_IGNORE_THRUST_BIT = 64
_CMD_DO_GRIPPER = 211
_EVENT_DEDUP_S = 1.5

#: MAV_AUTOPILOT values the report names.
AUTOPILOT_NAMES = {12: "PX4", 3: "ArduPilot", 0: "generic", 4: "OpenPilot", 13: "SMACCMPilot"}

#: How many recent LOCAL_POSITION_NED samples a setpoint may answer.
_PAIRING_DEPTH = 8



def read_tlog(path: str | Path, *, data: bytes | None = None) -> LogData:
    """Read a ``.tlog`` file.

    Parameters
    ----------
    path : str or Path
        The file.
    data : bytes, optional
        Its content when already in memory (the path is then only used in messages).

    Returns
    -------
    LogData

    Raises
    ------
    ReplayError
        If the file is missing, empty, or holds no MAVLink record at all.
    """
    path = Path(path)
    if data is None:
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ReplayError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not data:
        raise ReplayError(f"{path}: the file is empty")
    out = LogData(path=path, format="tlog")
    mav = mavlink.MAVLink(None)

    counts: dict[int, int] = {}
    t_pos, z, vz = [], [], []
    t_att, tilt = [], []
    t_thr_sat, thr_sat, t_thr_at, thr_at = [], [], [], []
    t_arm, arm, t_air, air = [], [], [], []
    events: list[tuple[float, str]] = []
    steps: list[ControlStep] = []

    vehicle_sys = -1
    autopilot = -1
    t_now = math.nan
    t_first = math.nan
    recent: list[tuple[int, float, float, float]] = []  # the last few (time_boot_ms, z, vz, |v_xy|) of LPN
    bad_records = 0
    clock_jumps = 0
    hover_param: float | None = None
    last_armed = -1.0
    last_air = -1.0

    framing: list[str] = []
    for pos, end, msgid, src_sys, src_comp in frame_records(data, framing, mav):
        counts[msgid] = counts.get(msgid, 0) + 1
        if msgid not in _WANTED:
            continue
        try:
            msg = mav.decode(bytearray(data[pos + 8:end]))
        except Exception:
            bad_records += 1
            counts[msgid] -= 1
            continue
        from_vehicle = src_comp == _COMP_AUTOPILOT and (vehicle_sys < 0 or src_sys == vehicle_sys)

        if msgid == _ID_LPN or msgid == _ID_ATTITUDE or msgid == _ID_AT:
            if not from_vehicle:
                continue
            t = msg.time_boot_ms / 1000.0
            if t < t_now - 1.0:
                clock_jumps += 1
            t_now = t
            if t_first != t_first:
                t_first = t
            if msgid == _ID_LPN:
                t_pos.append(t)
                z.append(msg.z)
                vz.append(msg.vz)
                recent.append((msg.time_boot_ms, msg.z, msg.vz, math.hypot(msg.vx, msg.vy)))
                if len(recent) > _PAIRING_DEPTH:
                    del recent[0]
            elif msgid == _ID_ATTITUDE:
                t_att.append(t)
                tilt.append(math.cos(msg.roll) * math.cos(msg.pitch))
            elif not (msg.type_mask & _IGNORE_THRUST_BIT):
                t_thr_at.append(t)
                thr_at.append(msg.thrust)
        elif msgid == _ID_HEARTBEAT:
            if vehicle_sys < 0:
                if (src_comp != _COMP_AUTOPILOT or msg.autopilot == _MAV_AUTOPILOT_INVALID
                        or msg.type in (_MAV_TYPE_GCS, _MAV_TYPE_ONBOARD_CONTROLLER)):
                    continue
                vehicle_sys, autopilot = src_sys, msg.autopilot
            elif not from_vehicle:
                continue
            armed = 1.0 if msg.base_mode & _ARMED_FLAG else 0.0
            if armed != last_armed:
                last_armed = armed
                t_arm.append(t_now)
                arm.append(armed)
        elif msgid == _ID_ESS:
            if not from_vehicle or msg.landed_state == 0:
                continue
            state = 1.0 if msg.landed_state in (2, 3, 4) else 0.0
            if state != last_air:
                last_air = state
                t_air.append(t_now)
                air.append(state)
        elif msgid == _ID_SAT:
            if from_vehicle or (vehicle_sys >= 0 and msg.target_system != vehicle_sys):
                continue
            if msg.type_mask & _IGNORE_THRUST_BIT:
                continue
            t_thr_sat.append(t_now)
            thr_sat.append(msg.thrust)
            if recent:
                # the sample this setpoint answers: same time_boot_ms if the sender stamped it so,
                # else the newest one received before it
                ms, z_ned, vz_ned, v_xy = recent[-1]
                for item in reversed(recent):
                    if item[0] == msg.time_boot_ms:
                        ms, z_ned, vz_ned, v_xy = item
                        break
                qx, qy = msg.q[1], msg.q[2]
                if not (math.isfinite(z_ned) and math.isfinite(msg.thrust) and math.isfinite(qx + qy)):
                    continue  # a setpoint the vehicle would reject, or telemetry without a height
                steps.append(ControlStep(ms / 1000.0, z_ned, msg.thrust, 1.0 - 2.0 * (qx * qx + qy * qy),
                                         vz_ned, v_xy))
        elif msgid == _ID_PARAM:
            name = msg.param_id.decode(errors="replace") if isinstance(msg.param_id, bytes) else str(msg.param_id)
            if from_vehicle and name.rstrip("\x00") in _HOVER_PARAMS and 0.0 < msg.param_value < 1.0:
                hover_param = float(msg.param_value)
        elif msgid == _ID_CMD:
            if from_vehicle or msg.command != _CMD_DO_GRIPPER or not math.isfinite(msg.param2):
                continue
            kind = "grab" if msg.param2 >= 0.5 else "release"
            if events and events[-1][1] == kind and t_now - events[-1][0] < _EVENT_DEDUP_S:
                continue  # a client's retry of the same command
            events.append((t_now, kind))

    # samples stamped before the first vehicle time: give them the first vehicle time
    def _fix(ts: list[float]) -> list[float]:
        return [t_first if t != t else t for t in ts]

    t_arm, t_air, t_thr_sat = _fix(t_arm), _fix(t_air), _fix(t_thr_sat)
    events = [(t_first if t != t else t, k) for t, k in events]

    out.warnings.extend(framing)
    if bad_records:
        out.warnings.append(f"{bad_records} damaged record(s) dropped (bad CRC)")
    if clock_jumps:
        out.warnings.append(f"the vehicle clock jumped back {clock_jumps} time(s) (reboot?); samples sorted by time")
    if vehicle_sys < 0:
        out.warnings.append("no autopilot HEARTBEAT: armed state unknown")
    out.autopilot = AUTOPILOT_NAMES.get(autopilot, f"MAV_AUTOPILOT {autopilot}" if autopilot >= 0 else "unknown")
    out.z_ned_m = make_series(t_pos, z)
    out.vz_ned_m_s = make_series(t_pos, vz)
    out.tilt_cos = make_series(t_att, tilt)
    if thr_sat:
        out.thrust_norm, out.thrust_source = make_series(t_thr_sat, thr_sat), "SET_ATTITUDE_TARGET (sent to the vehicle)"
    elif thr_at:
        out.thrust_norm, out.thrust_source = make_series(t_thr_at, thr_at), "ATTITUDE_TARGET (published by the vehicle)"
    out.armed = make_series(t_arm, arm)
    out.in_air = make_series(t_air, air) if t_air else None
    out.events = events
    out.steps = steps
    out.hover_thrust_param_norm = hover_param
    names = {}
    for msgid, count in counts.items():
        cls = mavlink.mavlink_map.get(msgid)
        names[cls.msgname if cls is not None else f"MSG_ID_{msgid}"] = count
    out.message_counts = dict(sorted(names.items()))
    times = [t for t in (t_first, t_now) if t == t]
    all_t = [s[0] for s in (t_pos, t_att, t_thr_at) if s] + [s[-1] for s in (t_pos, t_att, t_thr_at) if s]
    if all_t:
        out.t_first_s, out.t_last_s = min(all_t), max(all_t)
    elif times:
        out.t_first_s, out.t_last_s = min(times), max(times)
    if not any(counts.values()):
        raise ReplayError(f"{path}: no MAVLink message could be decoded: not a .tlog (or fully corrupted)")
    return out
