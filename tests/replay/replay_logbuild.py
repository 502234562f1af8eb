"""Writers of real ``.tlog`` files for the replay tests (pymavlink packets, TlogWriter records)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavkit.tlog import TlogWriter

PX4 = mavlink.MAV_AUTOPILOT_PX4
ARDUPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
T0_US = 1_765_000_000_000_000  # wall-clock stamp of the first record


@dataclass(frozen=True)
class Hover:
    """A synthetic flight: armed at ``arm_s``, airborne from ``takeoff_s`` to ``land_s``."""

    duration_s: float = 12.0
    arm_s: float = 1.0
    takeoff_s: float = 2.0
    land_s: float = 11.0
    rate_hz: float = 100.0
    hover_thrust: float = 0.5
    with_companion: bool = True
    with_landed_state: bool = True
    autopilot: int = PX4
    hover_param: tuple[str, float] | None = None  # a PARAM_VALUE the vehicle sends at the start
    stamp_scale: float = 1.0  # recording stamps per second of vehicle time (< 1: lockstep, faster than real time)


def write_hover_tlog(path: Path, spec: Hover = Hover()) -> Path:
    """Write a flight's worth of vehicle telemetry (and companion setpoints when asked)."""
    veh = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    comp = mavlink.MAVLink(None, srcSystem=1, srcComponent=195)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    steps = int(spec.duration_s * spec.rate_hz)
    with TlogWriter(path) as w:
        for k in range(steps):
            t = k / spec.rate_hz
            ms = int(round(t * 1000))
            stamp = T0_US + int(round(t * 1e6 * spec.stamp_scale))
            armed = spec.arm_s <= t < spec.land_s + 0.5
            air = spec.takeoff_s <= t < spec.land_s
            z = -1.0 if air else 0.0
            if k == 0 and spec.hover_param is not None:
                name, value = spec.hover_param
                w.write(veh.param_value_encode(name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32, 900, 1).pack(veh),
                        stamp)
            if k % int(spec.rate_hz) == 0:
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
                w.write(veh.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, spec.autopilot, base, 6 << 16,
                                             4 if armed else 3).pack(veh), stamp)
                w.write(gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs), stamp)
                if spec.autopilot == ARDUPILOT:
                    w.write(veh.ahrs_encode(0, 0, 0, 0, 0, 0, 0).pack(veh), stamp)
                    w.write(veh.vfr_hud_encode(0, 0, 0, int(100 * spec.hover_thrust) if air else 0, -z, 0).pack(veh), stamp)
            if k % int(spec.rate_hz / 5) == 0:
                if spec.with_landed_state:
                    w.write(veh.extended_sys_state_encode(0, 2 if air else 1).pack(veh), stamp)
                w.write(veh.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0).pack(veh), stamp)
            w.write(veh.attitude_encode(ms, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0).pack(veh), stamp)
            w.write(veh.local_position_ned_encode(ms, 0.0, 0.0, z, 0.0, 0.0, 0.0).pack(veh), stamp + 10)
            thrust = spec.hover_thrust if air else 0.0
            if spec.with_companion and armed:
                w.write(comp.set_attitude_target_encode(ms, 1, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0,
                                                        thrust).pack(comp), stamp + 20)
            elif k % 10 == 0:
                w.write(veh.attitude_target_encode(ms, 0b111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, thrust).pack(veh),
                        stamp + 20)
            if spec.with_companion and abs(t - 5.0) < 1e-9:
                for _ in range(2):  # a client's retry
                    w.write(comp.command_long_encode(1, 1, mavlink.MAV_CMD_DO_GRIPPER, 0, 1, 1, 0, 0, 0, 0, 0).pack(comp),
                            stamp + 30)
    return path
