"""Telemetry the stub publishes: message builders and a stream scheduler on simulated time.

Pure (no I/O). :class:`Telemetry` builds each message from the autopilot state and the latest
estimate; :class:`StreamScheduler` decides, tick by tick, which streams are due. Intervals are
kept in integer microseconds of simulated time, so the schedule is exact and repeatable; a
stream is sent at most once per tick (the tick is the control period, 0.01 s).

Defaults are PX4's onboard-link rates (``docs/px4.md``); ``MAV_CMD_SET_MESSAGE_INTERVAL``
changes any of them (interval ``-1`` off, ``0`` back to the default).
"""

from __future__ import annotations

import math
from typing import Callable

from pymavlink.dialects.v20 import common as mav

__all__ = ["StreamScheduler", "Telemetry", "DEFAULT_INTERVALS_US", "HOME_LAT_DEG", "HOME_LON_DEG", "HOME_ALT_M"]

HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
_EARTH_RADIUS_M = 6378137.0

#: PX4 onboard-link default intervals (us); -1 means off by default but available.
DEFAULT_INTERVALS_US: dict[int, int] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000,
    mav.MAVLINK_MSG_ID_ATTITUDE: 10_000,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 20_000,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 33_333,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 20_000,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 200_000,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 200_000,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 2_000_000,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 2_000_000,
    mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: 100_000,
    mav.MAVLINK_MSG_ID_TIMESYNC: 100_000,
    mav.MAVLINK_MSG_ID_NAMED_VALUE_INT: 1_000_000,   # "SP_REJ": rejected setpoints so far
    mav.MAVLINK_MSG_ID_HIGHRES_IMU: -1,
}

_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS
            | mav.MAV_SYS_STATUS_SENSOR_BATTERY | mav.MAV_SYS_STATUS_PREARM_CHECK)

CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
# MISSION_INT as PX4 (the stub stores no mission: MISSION_REQUEST_LIST gets an empty count). FTP is
# not claimed (FILE_TRANSFER_PROTOCOL requests get a NAK, as PX4 gives for unsupported opcodes). Subsystems not present are not reported unhealthy
# (a ground station reads a clear GEOFENCE health bit as a fence breach).
_HEALTH_OF_ABSENT = mav.MAV_SYS_STATUS_GEOFENCE
_FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255   # "1.14.0 official"


class StreamScheduler:
    """Which streams are due in each tick of simulated time.

    Parameters
    ----------
    defaults_us : dict of int to int, optional
        Message id -> default interval in microseconds (-1 off). Default :data:`DEFAULT_INTERVALS_US`.
    """

    def __init__(self, defaults_us: dict[int, int] | None = None) -> None:
        self.defaults_us = dict(DEFAULT_INTERVALS_US if defaults_us is None else defaults_us)
        self.interval_us = dict(self.defaults_us)
        self.next_due_us = {k: 0 for k in self.interval_us}
        self._now_us = 0
        self._rebuild()

    def _rebuild(self) -> None:
        self._active = [(k, v) for k, v in self.interval_us.items() if v > 0]

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``-1`` off, ``0`` default, ``> 0`` that interval. False if
        unknown, and for HEARTBEAT, whose interval PX4 refuses to change (its mavlink receiver
        answers FAILED): a client cannot silence the link's proof of life."""
        if msg_id not in self.defaults_us or not math.isfinite(interval_us) or msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return False
        if interval_us == 0:
            value = self.defaults_us[msg_id]
        elif interval_us < 0:
            value = -1
        else:
            value = max(1, int(interval_us))
        self.interval_us[msg_id] = value
        self.next_due_us[msg_id] = self._now_us + max(value, 0)
        self._rebuild()
        return True

    def due(self, now_us: int) -> list[int]:
        """Message ids due at ``now_us`` (each at most once), advancing their schedules."""
        self._now_us = now_us
        out = []
        nxt = self.next_due_us
        for msg_id, interval in self._active:
            if nxt[msg_id] <= now_us:
                out.append(msg_id)
                n = nxt[msg_id] + interval
                nxt[msg_id] = n if n > now_us else now_us + interval
        return out


def _clamp_i16(v: float) -> int:
    return max(-32767, min(32767, int(round(v))))


class Telemetry:
    """Builds the stub's telemetry from an :class:`~sitl_stub.autopilot.Autopilot` and an estimate.

    Parameters
    ----------
    autopilot : Autopilot
    sample : callable
        ``sample() -> EstimateSample``: the latest estimate (taken once per tick).
    """

    def __init__(self, autopilot, sample: Callable[[], object]) -> None:
        self.autopilot = autopilot
        self._sample = sample
        self._builders: dict[int, Callable[[int], object]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: lambda _ms: autopilot.heartbeat(),
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda _ms: mav.MAVLink_extended_sys_state_message(
                mav.MAV_VTOL_STATE_UNDEFINED, autopilot.landed_state),
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery,
            mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._attitude_target,
            mav.MAVLINK_MSG_ID_TIMESYNC: lambda ms: mav.MAVLink_timesync_message(0, ms * 1_000_000),
            mav.MAVLINK_MSG_ID_NAMED_VALUE_INT: lambda ms: mav.MAVLink_named_value_int_message(
                ms, b"SP_REJ", autopilot.rejected_setpoints),
            mav.MAVLINK_MSG_ID_HIGHRES_IMU: self._highres_imu,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda _ms: self.autopilot_version(),
        }

    def build(self, msg_id: int, time_boot_ms: int):
        """The message ``msg_id`` at ``time_boot_ms``; None if the stub does not publish it."""
        builder = self._builders.get(msg_id)
        return builder(time_boot_ms) if builder is not None else None

    @staticmethod
    def autopilot_version() -> mav.MAVLink_autopilot_version_message:
        return mav.MAVLink_autopilot_version_message(
            CAPABILITIES, _FLIGHT_SW_VERSION, _FLIGHT_SW_VERSION, 0, 0, [0] * 8, [0] * 8, [0] * 8,
            0, 0, 0x5354554201)

    def _attitude(self, ms: int):
        s = self._sample()
        e, w = s.euler_rad, s.omega_frd_rad_s
        return mav.MAVLink_attitude_message(ms, float(e[0]), float(e[1]), float(e[2]),
                                            float(w[0]), float(w[1]), float(w[2]))

    def _attitude_quaternion(self, ms: int):
        s = self._sample()
        q, w = s.q_ned_frd, s.omega_frd_rad_s
        return mav.MAVLink_attitude_quaternion_message(ms, float(q[0]), float(q[1]), float(q[2]), float(q[3]),
                                                       float(w[0]), float(w[1]), float(w[2]))

    def _local_position(self, ms: int):
        s = self._sample()
        p, v = s.pos_ned_m, s.vel_ned_m_s
        return mav.MAVLink_local_position_ned_message(ms, float(p[0]), float(p[1]), float(p[2]),
                                                      float(v[0]), float(v[1]), float(v[2]))

    def _global_position(self, ms: int):
        s = self._sample()
        p, v = s.pos_ned_m, s.vel_ned_m_s
        lat = HOME_LAT_DEG + math.degrees(float(p[0]) / _EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(float(p[1]) / (_EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        hdg = int(round(math.degrees(float(s.euler_rad[2])) * 100.0)) % 36000
        return mav.MAVLink_global_position_int_message(
            ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((HOME_ALT_M - float(p[2])) * 1000.0)),
            int(round(-float(p[2]) * 1000.0)), _clamp_i16(float(v[0]) * 100.0), _clamp_i16(float(v[1]) * 100.0),
            _clamp_i16(float(v[2]) * 100.0), hdg)

    def _battery_remaining(self, ms: int) -> int:
        return max(5, 100 - ms // 36_000)          # 1 % per 36 s of flight-sim time

    def _sys_status(self, ms: int):
        return mav.MAVLink_sys_status_message(_SENSORS, _SENSORS, _SENSORS | _HEALTH_OF_ABSENT, 250, 16_200, -1,
                                              self._battery_remaining(ms), 0, 0, 0, 0, 0, 0)

    def _home(self, ms: int):
        return mav.MAVLink_home_position_message(
            int(round(HOME_LAT_DEG * 1e7)), int(round(HOME_LON_DEG * 1e7)), int(round(HOME_ALT_M * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, ms * 1000)

    def _battery(self, ms: int):
        return mav.MAVLink_battery_status_message(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 32767, [4050] * 4 + [65535] * 6,
            -1, -1, -1, self._battery_remaining(ms))

    def _attitude_target(self, ms: int):
        ap = self.autopilot
        q = ap.applied_q
        return mav.MAVLink_attitude_target_message(ms, ap.setpoint_type_mask if ap.mode_name == "OFFBOARD" else 7,
                                                   [float(v) for v in q], 0.0, 0.0, 0.0, float(ap.applied_thrust))

    def _highres_imu(self, ms: int):
        s = self._sample()
        a, w = s.accel_ned_m_s2, s.omega_frd_rad_s
        f = (float(a[0]), float(a[1]), float(a[2]) - 9.81)   # specific force, NED
        qw, qx, qy, qz = (float(v) for v in s.q_ned_frd)
        # body = R(q)^T * ned, R rotating FRD into NED
        fx = (1 - 2 * (qy * qy + qz * qz)) * f[0] + 2 * (qx * qy + qw * qz) * f[1] + 2 * (qx * qz - qw * qy) * f[2]
        fy = 2 * (qx * qy - qw * qz) * f[0] + (1 - 2 * (qx * qx + qz * qz)) * f[1] + 2 * (qy * qz + qw * qx) * f[2]
        fz = 2 * (qx * qz + qw * qy) * f[0] + 2 * (qy * qz - qw * qx) * f[1] + (1 - 2 * (qx * qx + qy * qy)) * f[2]
        return mav.MAVLink_highres_imu_message(ms * 1000, fx, fy, fz, float(w[0]), float(w[1]), float(w[2]),
                                               0.0, 0.0, 0.0, 1013.25, 0.0, 0.0, 20.0, 0x3F)
