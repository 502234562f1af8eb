"""The stub's inner loop: the paper's backstepping attitude laws u2..u4, thrust model, mixer.

Setpoint: a quaternion (w, x, y, z) NED -> FRD, converted once to Z-Y-X Euler angles
``(phi*, theta*, psi*)``, and ``thrust_norm`` in [0, 1] mapped linearly to newtons:
``thrust_n = thrust_norm * 4 * max_thrust_per_rotor_n``.

Torque laws (paper Sec. 4, written for the FRD Euler angles of :mod:`sitl_stub.dynamics`)::

    e1 = phi - phi*          x2* = phi*' - k1 e1      e2 = phi' - x2*
    u2 = (phi*'' - k1 e1' - k2 e2 - c1 theta' psi') / c4

and likewise u3 (k3, k4, c2, c5) for pitch and u4 (k5, k6, c3, c6) for yaw, with the yaw
error wrapped to [-pi, pi). The setpoint is piecewise constant between messages, so its
derivatives are taken as zero: ``phi*' = phi*'' = 0`` and ``e1' = phi'``. The closed loop per
axis is then ``e1'' + (k1 + k2) e1' + k1 k2 e1 = 0`` (before motor lag and saturation).

One addition to the paper: the virtual rate ``x2* = -k1 e1`` is limited to PX4's maximum
rates (``MC_ROLLRATE_MAX``/``MC_PITCHRATE_MAX`` 220 deg/s, ``MC_YAWRATE_MAX`` 60 deg/s by
default); while it is limited its derivative is zero and the law reduces to rate tracking.
Without the limit a large yaw step (rotor drag torque is small, so yaw saturates) overshoots by
about 14 %; with it, large steps approach at the maximum rate and settle without overshoot.
Small steps never reach the limit and follow the paper's law exactly.

The loop reads the true state at the physics rate (PX4's runs on its own attitude estimate,
whose error is far smaller than the position-loop errors this product studies).

Mixer: the inverse of the rotor mixing with a saturation priority. Total thrust is kept
first (clipped to [0, 4 F_max]), then roll and pitch (clipped to what the rotors can give
around that thrust; the plus layout puts roll on rotors 2/4 and pitch on 1/3, so clipping each
is exact), and yaw is sacrificed first: it is limited to the range that keeps every rotor in
[0, F_max].
"""

from __future__ import annotations

import math

import numpy as np

from mavkit.jit import kernel
from sitl_stub.dynamics import (
    P_ARM,
    P_FMAX,
    P_JX,
    P_JY,
    P_JZ,
    P_KAPPA,
    PITCH,
    PITCH_RATE,
    ROLL,
    ROLL_RATE,
    YAW,
    YAW_RATE,
)
from sitl_stub.params import AttitudeGains

__all__ = [
    "pack_gains",
    "quat_to_euler",
    "euler_to_quat",
    "attitude_torques",
    "mix",
    "control",
]

# Setpoint array layout: roll, pitch, yaw (rad), total thrust (N).
SP_ROLL, SP_PITCH, SP_YAW, SP_THRUST = 0, 1, 2, 3
N_SETPOINT = 4


G_RP_RATE_MAX, G_YAW_RATE_MAX = 6, 7


def pack_gains(g: AttitudeGains) -> np.ndarray:
    """Gains k1..k6 and the two rate limits as a float64 array."""
    return np.array([g.k1, g.k2, g.k3, g.k4, g.k5, g.k6, g.max_roll_pitch_rate_rad_s, g.max_yaw_rate_rad_s],
                    dtype=np.float64)


def _quat_to_euler_math(w, x, y, z):
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _euler_to_quat_math(roll, pitch, yaw):
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


#: The same conversions compiled for kernels (identical arithmetic).
quat_to_euler_kernel = kernel(_quat_to_euler_math)
euler_to_quat_kernel = kernel(_euler_to_quat_math)


def quat_to_euler(q) -> tuple[float, float, float]:
    """Z-Y-X Euler angles (roll, pitch, yaw) in rad of a unit quaternion (w, x, y, z) NED -> FRD."""
    w, x, y, z = (float(v) for v in q)
    return _quat_to_euler_math(w, x, y, z)


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) NED -> FRD from Z-Y-X Euler angles in rad."""
    return _euler_to_quat_math(float(roll_rad), float(pitch_rad), float(yaw_rad))


@kernel
def _wrap_pi(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@kernel
def attitude_torques(x, sp, gains, pp):
    """Backstepping laws: returns ``(u2, u3, u4)`` (N, N, N m) for state ``x`` and setpoint ``sp``."""
    jx = pp[P_JX]
    jy = pp[P_JY]
    jz = pp[P_JZ]
    d = pp[P_ARM]
    c1 = (jy - jz) / jx
    c2 = (jz - jx) / jy
    c3 = (jx - jy) / jz
    c4 = d / jx
    c5 = d / jy
    c6 = 1.0 / jz
    p = x[ROLL_RATE]
    q = x[PITCH_RATE]
    r = x[YAW_RATE]
    k1, k2, k3, k4, k5, k6 = gains[0], gains[1], gains[2], gains[3], gains[4], gains[5]
    rp_max = gains[G_RP_RATE_MAX]
    y_max = gains[G_YAW_RATE_MAX]
    u2 = (_desired_accel(x[ROLL] - sp[SP_ROLL], p, k1, k2, rp_max) - c1 * q * r) / c4
    u3 = (_desired_accel(x[PITCH] - sp[SP_PITCH], q, k3, k4, rp_max) - c2 * p * r) / c5
    u4 = (_desired_accel(_wrap_pi(x[YAW] - sp[SP_YAW]), r, k5, k6, y_max) - c3 * p * q) / c6
    return u2, u3, u4


@kernel
def _desired_accel(e_a, rate, ka, kb, rate_max):
    # Virtual rate x* = -ka e_a, limited to +-rate_max; desired acceleration x*' - kb (rate - x*).
    # Unlimited: x*' = -ka e_a' = -ka rate (constant setpoint). Limited: x* is constant, x*' = 0.
    v = -ka * e_a
    if v > rate_max:
        return -kb * (rate - rate_max)
    if v < -rate_max:
        return -kb * (rate + rate_max)
    return -ka * rate - kb * (rate - v)


@kernel
def mix(thrust_n, u2, u3, u4, pp, f_cmd):
    """Per-rotor thrust commands (N) into ``f_cmd`` with the saturation priority of the module doc."""
    fmax = pp[P_FMAX]
    t4 = min(max(thrust_n, 0.0), 4.0 * fmax) / 4.0
    head = min(t4, fmax - t4)
    rx = min(max(0.5 * u2, -head), head)
    ry = min(max(0.5 * u3, -head), head)
    a1 = t4 + ry
    a2 = t4 + rx
    a3 = t4 - ry
    a4 = t4 - rx
    # Rotors 2 and 4 take +y, 1 and 3 take -y (y = u4 / (4 kappa)).
    y_hi = min(min(fmax - a2, fmax - a4), min(a1, a3))
    y_lo = max(max(-a2, -a4), max(a1 - fmax, a3 - fmax))
    y = u4 / (4.0 * pp[P_KAPPA])
    if y_hi < y_lo:
        y = 0.0
    else:
        y = min(max(y, y_lo), y_hi)
    f_cmd[0] = min(max(a1 - y, 0.0), fmax)
    f_cmd[1] = min(max(a2 + y, 0.0), fmax)
    f_cmd[2] = min(max(a3 - y, 0.0), fmax)
    f_cmd[3] = min(max(a4 + y, 0.0), fmax)


@kernel
def control(x, sp, gains, pp, armed, f_cmd):
    """One attitude-loop update: rotor commands for ``x`` and setpoint ``sp``; zero if disarmed."""
    if not armed:
        for i in range(4):
            f_cmd[i] = 0.0
        return
    u2, u3, u4 = attitude_torques(x, sp, gains, pp)
    mix(sp[SP_THRUST], u2, u3, u4, pp, f_cmd)
