"""The stub's own flight controller for the modes it flies itself (Position/Hold, Land).

:class:`HoldController` is PX4's position hold and land, simplified (cascaded P position -> PI
velocity -> thrust vector -> attitude); :class:`HoverThrustWindow` estimates the thrust that
balances the weight from the last second of flight, for a bumpless switch out of offboard.
Pure: no I/O, no clock (the autopilot passes the period).
"""

from __future__ import annotations

import collections
import math

from sitl_stub.param_protocol import ParamTable

__all__ = ["HoldController", "HoverThrustWindow"]


def _yaw_of(q: tuple[float, float, float, float]) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _quat_from_axes(zb: tuple[float, float, float], yaw_rad: float) -> tuple[float, float, float, float]:
    """Attitude (w, x, y, z, NED -> FRD) whose body z axis is ``zb`` (unit, NED) with heading ``yaw_rad``."""
    xc = (math.cos(yaw_rad), math.sin(yaw_rad), 0.0)
    yb = (zb[1] * xc[2] - zb[2] * xc[1], zb[2] * xc[0] - zb[0] * xc[2], zb[0] * xc[1] - zb[1] * xc[0])
    n = math.sqrt(yb[0] ** 2 + yb[1] ** 2 + yb[2] ** 2) or 1.0
    yb = (yb[0] / n, yb[1] / n, yb[2] / n)
    xb = (yb[1] * zb[2] - yb[2] * zb[1], yb[2] * zb[0] - yb[0] * zb[2], yb[0] * zb[1] - yb[1] * zb[0])
    # rotation matrix with body axes as columns: R = [xb yb zb]
    r00, r10, r20 = xb
    r01, r11, r21 = yb
    r02, r12, r22 = zb
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    if q[0] < 0.0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return q


class HoverThrustWindow:
    """The thrust that balances the vehicle's weight, from the last ``window_s`` of flight.

    Over a window the vertical velocity changes by ``dv = g W - g/h * sum(T cos(tilt) dt)`` (NED,
    thrust ``T`` normalised so that ``h`` hovers), hence ``h = g sum(T cos dt) / (g W - dv)``:
    an average over the window, insensitive to one odd setpoint and to a payload (its weight is
    in ``dv``). When the window is short or the vehicle was nearly in free fall (ill-conditioned)
    the last well-conditioned estimate is used, else the configured hover thrust.
    """

    def __init__(self, gravity_m_s2: float, window_s: float = 1.0) -> None:
        self.g = gravity_m_s2
        self.window_s = window_s
        self._samples: collections.deque = collections.deque()   # (t_s, vz_m_s, lift over the period before)
        self._lift = 0.0
        self._good: float | None = None

    def reset(self) -> None:
        self._samples.clear()
        self._lift = 0.0
        self._good = None

    def add(self, t_s: float, vz_m_s: float, thrust_norm: float, q_ned_frd) -> None:
        """One control period: time, vertical velocity (NED) now, thrust applied over the period before."""
        _w, x, y, _z = (float(v) for v in q_ned_frd)
        lift = 0.0
        if self._samples:
            lift = max(0.0, thrust_norm) * (1.0 - 2.0 * (x * x + y * y)) * (t_s - self._samples[-1][0])
        self._samples.append((t_s, vz_m_s, lift))
        self._lift += lift
        while t_s - self._samples[0][0] > self.window_s:
            self._lift -= self._samples.popleft()[2]
        h = self._window()
        if h is not None:
            self._good = h

    def _window(self) -> float | None:
        s = self._samples
        span = s[-1][0] - s[0][0]
        if len(s) < 3 or span < 0.3 * self.window_s:
            return None
        lift = self._lift - s[0][2]
        denom = self.g * span - (s[-1][1] - s[0][1])
        if denom < 0.3 * self.g * span or lift <= 0.0:
            return None
        return min(0.9, max(0.1, self.g * lift / denom))

    def estimate(self, fallback: float) -> float:
        """Hover thrust now (``fallback`` before any well-conditioned window)."""
        return self._good if self._good is not None else fallback


class HoldController:
    """The stub's own position controller for Position/Hold and Land (PX4's behaviour, simplified).

    Cascaded P position -> PI velocity (integral on the vertical axis only, which absorbs a
    payload or a hover-thrust mismatch) -> thrust vector -> attitude and normalised thrust
    with ``MPC_THR_HOVER``. Engaged on the ground it idles (sticks centred, no take-off).
    Landing descends at ``MPC_LAND_SPEED`` holding the horizontal position, and spools down on
    touchdown.

    Attributes
    ----------
    kp_pos_1_s : float
        Position gain, 1/s. kv_1_s : velocity gain, 1/s. ki_1_s2 : vertical integral gain, 1/s^2.
    """

    kp_pos_1_s = 1.0
    kv_1_s = 3.0
    ki_1_s2 = 2.0
    max_speed_xy_m_s = 2.0
    max_speed_z_m_s = 1.0
    gravity_m_s2 = 9.81

    def __init__(self) -> None:
        self.target_ned_m = (0.0, 0.0, 0.0)
        self.yaw_rad = 0.0
        self.landing = False
        self.idle = True
        self.integral_z_m_s2 = 0.0

    def engage(self, est, *, landing: bool, on_ground: bool, thrust_norm: float | None = None,
               hover_thrust_norm: float = 0.5) -> None:
        """Capture the current position and heading as the hold target.

        With ``thrust_norm`` (the thrust applied until now, in flight) the vertical integrator
        starts where that thrust is reproduced, so a payload carried at the switch does not
        make the vehicle sag (bumpless transfer).
        """
        pos = est.pos_ned_m
        self.target_ned_m = (float(pos[0]), float(pos[1]), float(pos[2]))
        self.yaw_rad = _yaw_of(tuple(float(v) for v in est.q_ned_frd))
        self.landing = landing
        self.idle = on_ground
        self.integral_z_m_s2 = 0.0
        if thrust_norm is not None and not on_ground and thrust_norm > 0.0:
            g = self.gravity_m_s2
            self.integral_z_m_s2 = max(-5.0, min(5.0, g * (1.0 - thrust_norm / hover_thrust_norm)))

    def track(self, target_ned_m: tuple[float, float, float], yaw_rad: float | None) -> None:
        """Follow an offboard position setpoint (and heading, unless None)."""
        self.target_ned_m = target_ned_m
        if yaw_rad is not None:
            self.yaw_rad = yaw_rad
        self.landing = False
        self.idle = False

    def update(self, est, params: ParamTable, dt_s: float, *, on_ground: bool) -> tuple[tuple[float, float, float, float], float]:
        """One control period: ``(q_ned_frd, thrust_norm)``."""
        level = _quat_from_axes((0.0, 0.0, 1.0), self.yaw_rad)
        if self.idle or (self.landing and on_ground):
            self.idle = True
            return level, 0.0
        pos = est.pos_ned_m
        vel = est.vel_ned_m_s
        tgt = self.target_ned_m
        vsp = [self.kp_pos_1_s * (tgt[i] - float(pos[i])) for i in range(3)]
        sxy = math.hypot(vsp[0], vsp[1])
        if sxy > self.max_speed_xy_m_s:
            vsp[0] *= self.max_speed_xy_m_s / sxy
            vsp[1] *= self.max_speed_xy_m_s / sxy
        vsp[2] = params.mpc_land_speed_m_s if self.landing else max(-self.max_speed_z_m_s, min(self.max_speed_z_m_s, vsp[2]))
        ev = [vsp[i] - float(vel[i]) for i in range(3)]
        self.integral_z_m_s2 = max(-5.0, min(5.0, self.integral_z_m_s2 + self.ki_1_s2 * ev[2] * dt_s))
        ax, ay = self.kv_1_s * ev[0], self.kv_1_s * ev[1]
        az = self.kv_1_s * ev[2] + self.integral_z_m_s2 - self.gravity_m_s2   # thrust acceleration, NED
        az = min(az, -0.2 * self.gravity_m_s2)
        max_xy = -az * math.tan(math.radians(params.mpc_tiltmax_air_deg))
        hxy = math.hypot(ax, ay)
        if hxy > max_xy:
            ax, ay = ax * max_xy / hxy, ay * max_xy / hxy
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        q = _quat_from_axes((-ax / norm, -ay / norm, -az / norm), self.yaw_rad)
        thrust = min(1.0, max(0.0, norm / self.gravity_m_s2 * params.mpc_thr_hover))
        return q, thrust
