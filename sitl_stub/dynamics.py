"""The paper's 12-state quadrotor model in NED/FRD, with rotor lag, ground contact and RK4.

State vector (paper order, Sec. 4, x_1..x_12, then the four rotor thrusts)::

    0 roll phi      1 roll rate phi'      2 pitch theta   3 pitch rate theta'
    4 yaw psi       5 yaw rate psi'       6 north x       7 north speed x'
    8 east y        9 east speed y'      10 down z       11 down speed z'
    12..15 rotor thrusts F_1..F_4 (N)

Euler angles are PX4's (Z-Y-X, yaw-pitch-roll) of the FRD body in NED.

Equations (the paper's, corrected and written in NED/FRD)::

    phi''   = c1 theta' psi' + c4 u2        c1 = (Jy - Jz)/Jx   c4 = d/Jx
    theta'' = c2 phi'   psi' + c5 u3        c2 = (Jz - Jx)/Jy   c5 = d/Jy
    psi''   = c3 phi' theta' + c6 u4        c3 = (Jx - Jy)/Jz   c6 = 1/Jz
    m_t x'' = -u1 (cos phi sin theta cos psi + sin phi sin psi) - c_d x'
    m_t y'' = -u1 (cos phi sin theta sin psi - sin phi cos psi) - c_d y'
    m_t z'' = -u1 cos phi cos theta + m g + f_ext - c_d z'
    F_i'    = (F_cmd,i - F_i) / tau_motor

with the mixing (rotors 1 front, 2 left, 3 back, 4 right; u1 N, u2 and u3 N, u4 N m)::

    u1 = F1 + F2 + F3 + F4
    u2 = F2 - F4                     (roll torque d u2)
    u3 = F1 - F3                     (pitch torque d u3)
    u4 = kappa (-F1 + F2 - F3 + F4)  (yaw torque; kappa = k_M / k_F)

Relation to the paper: its mixing matrix with ``F_i = k_F omega_i^2`` gives the same rows in
its z-up frame; FRD's y and z axes point opposite to FLU's, which flips the signs of the pitch
and yaw rows. The paper's translational equations are the third column of the Z-Y-X rotation
times thrust; with thrust along -z_FRD and gravity along +z_NED they become the lines above
(corrections of the paper's typos, see docs/architecture.md: ``cos phi cos theta`` multiplies ``u1/m`` only, and the y line
ends in ``sin phi cos psi``). The paper's ``c6 = d/Jz`` would multiply a yaw *torque* by a
length; the stub uses ``c6 = 1/Jz`` so that ``u4`` is the torque ``k_M sum(+-omega^2)``.
``m_t = m`` unless the payload's mass is added to the vehicle's inertia; ``f_ext`` is the box
force (N, down positive). Like the paper, the rotational equations take Euler rates as the
body rates (the Beard model); body rates for telemetry are derived from them kinematically.

Ground: the floor is z = 0. On the floor the vehicle rests level, at rest, with friction
holding it, until its thrust exceeds its weight plus the box force. Touching the floor while
moving down faster than ``crash_speed_m_s`` marks it crashed (sticky).

All kernels are compiled with :data:`mavkit.jit.kernel` (numba, cached, IEEE division) over
float64 arrays; :func:`derivative_reference` is an independent plain-numpy version used by the tests.
"""

from __future__ import annotations

import math

import numpy as np

from mavkit.jit import kernel
from sitl_stub.params import AirframeParams

__all__ = [
    "N_STATE",
    "pack_airframe",
    "derivative",
    "rk4_step",
    "ground_contact",
    "derivative_reference",
    "euler_rates_to_body_rates",
]

# State indices.
ROLL, ROLL_RATE, PITCH, PITCH_RATE, YAW, YAW_RATE = 0, 1, 2, 3, 4, 5
POS_N, VEL_N, POS_E, VEL_E, POS_D, VEL_D = 6, 7, 8, 9, 10, 11
ROTOR0 = 12
N_STATE = 16

# Indices into the packed airframe array.
P_MASS, P_JX, P_JY, P_JZ, P_ARM, P_KAPPA, P_TAU, P_DRAG, P_G, P_FMAX, P_CRASH = range(11)
N_AIRFRAME = 11


def pack_airframe(a: AirframeParams) -> np.ndarray:
    """The airframe as the float64 array the kernels read (indices ``P_*``)."""
    out = np.zeros(N_AIRFRAME)
    out[P_MASS] = a.mass_kg
    out[P_JX], out[P_JY], out[P_JZ] = a.inertia_kg_m2
    out[P_ARM] = a.arm_length_m
    out[P_KAPPA] = a.yaw_moment_per_thrust_m
    out[P_TAU] = a.motor_time_constant_s
    out[P_DRAG] = a.linear_drag_n_s_per_m
    out[P_G] = a.gravity_m_s2
    out[P_FMAX] = a.max_thrust_per_rotor_n
    out[P_CRASH] = a.crash_speed_m_s
    return out


@kernel
def derivative(x, f_cmd, f_ext_d_n, extra_mass_kg, pp, out):
    """Time derivative of the 16-element state ``x`` into ``out``.

    Parameters
    ----------
    x : float64[16]
        State (module docstring).
    f_cmd : float64[4]
        Rotor thrust commands, N (held over the step).
    f_ext_d_n : float
        External force along NED +z (the box), N.
    extra_mass_kg : float
        Mass added to the translational inertia (0 for the pure external-force model), kg.
    pp : float64[N_AIRFRAME]
        Packed airframe (:func:`pack_airframe`).
    out : float64[16]
        Receives dx/dt.
    """
    jx = pp[P_JX]
    jy = pp[P_JY]
    jz = pp[P_JZ]
    d = pp[P_ARM]
    f1 = x[ROTOR0]
    f2 = x[ROTOR0 + 1]
    f3 = x[ROTOR0 + 2]
    f4 = x[ROTOR0 + 3]
    u1 = f1 + f2 + f3 + f4
    u2 = f2 - f4
    u3 = f1 - f3
    u4 = pp[P_KAPPA] * (-f1 + f2 - f3 + f4)
    p = x[ROLL_RATE]
    q = x[PITCH_RATE]
    r = x[YAW_RATE]
    out[ROLL] = p
    out[ROLL_RATE] = (jy - jz) / jx * q * r + d / jx * u2
    out[PITCH] = q
    out[PITCH_RATE] = (jz - jx) / jy * p * r + d / jy * u3
    out[YAW] = r
    out[YAW_RATE] = (jx - jy) / jz * p * q + u4 / jz
    cphi = math.cos(x[ROLL])
    sphi = math.sin(x[ROLL])
    cth = math.cos(x[PITCH])
    sth = math.sin(x[PITCH])
    cpsi = math.cos(x[YAW])
    spsi = math.sin(x[YAW])
    m = pp[P_MASS]
    mt = m + extra_mass_kg
    cd = pp[P_DRAG]
    out[POS_N] = x[VEL_N]
    out[VEL_N] = (-u1 * (cphi * sth * cpsi + sphi * spsi) - cd * x[VEL_N]) / mt
    out[POS_E] = x[VEL_E]
    out[VEL_E] = (-u1 * (cphi * sth * spsi - sphi * cpsi) - cd * x[VEL_E]) / mt
    out[POS_D] = x[VEL_D]
    out[VEL_D] = (-u1 * cphi * cth + m * pp[P_G] + f_ext_d_n - cd * x[VEL_D]) / mt
    tau = pp[P_TAU]
    for i in range(4):
        out[ROTOR0 + i] = (f_cmd[i] - x[ROTOR0 + i]) / tau if tau > 0.0 else 0.0


@kernel
def rk4_step(x, f_cmd, f_ext_d_n, extra_mass_kg, pp, dt, k1, k2, k3, k4, tmp):
    """Advance ``x`` in place by one classical RK4 step of ``dt`` (inputs held).

    ``k1..k4`` and ``tmp`` are float64[16] work arrays. With a zero motor time constant the
    rotor thrusts jump to the (saturated) commands at the start of the step.
    """
    if pp[P_TAU] <= 0.0:
        for i in range(4):
            x[ROTOR0 + i] = f_cmd[i]
    n = x.shape[0]
    derivative(x, f_cmd, f_ext_d_n, extra_mass_kg, pp, k1)
    for i in range(n):
        tmp[i] = x[i] + 0.5 * dt * k1[i]
    derivative(tmp, f_cmd, f_ext_d_n, extra_mass_kg, pp, k2)
    for i in range(n):
        tmp[i] = x[i] + 0.5 * dt * k2[i]
    derivative(tmp, f_cmd, f_ext_d_n, extra_mass_kg, pp, k3)
    for i in range(n):
        tmp[i] = x[i] + dt * k3[i]
    derivative(tmp, f_cmd, f_ext_d_n, extra_mass_kg, pp, k4)
    for i in range(n):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@kernel
def _rest(x):
    x[ROLL] = 0.0
    x[PITCH] = 0.0
    x[ROLL_RATE] = 0.0
    x[PITCH_RATE] = 0.0
    x[YAW_RATE] = 0.0
    x[VEL_N] = 0.0
    x[VEL_E] = 0.0
    x[VEL_D] = 0.0
    x[POS_D] = 0.0


@kernel
def lifts_off(x, f_ext_d_n, pp):
    """True when the thrust of a level vehicle resting on the floor exceeds its load."""
    u1 = x[ROTOR0] + x[ROTOR0 + 1] + x[ROTOR0 + 2] + x[ROTOR0 + 3]
    return u1 > pp[P_MASS] * pp[P_G] + f_ext_d_n


@kernel
def ground_contact(x, on_ground, pp):
    """Apply the floor after a step; returns ``(on_ground, crashed_now)``.

    A vehicle on the floor is put back at rest (level, z = 0, no speed, yaw kept). A vehicle
    that has passed below the floor touches down; it crashed if it was moving down faster
    than the crash speed.
    """
    if on_ground:
        _rest(x)
        return True, False
    if x[POS_D] >= 0.0:
        crashed = x[VEL_D] > pp[P_CRASH]
        _rest(x)
        return True, crashed
    return False, False


def derivative_reference(x: np.ndarray, f_cmd: np.ndarray, f_ext_d_n: float, extra_mass_kg: float,
                         airframe: AirframeParams) -> np.ndarray:
    """Plain-numpy derivative of the same model (rotation matrix and mixing matrix form).

    Written independently of :func:`derivative` (matrices instead of expanded terms) so the
    tests can check the jitted kernel against it.
    """
    x = np.asarray(x, dtype=np.float64)
    jx, jy, jz = airframe.inertia_kg_m2
    d = airframe.arm_length_m
    kappa = airframe.yaw_moment_per_thrust_m
    mix = np.array([
        [1.0, 1.0, 1.0, 1.0],
        [0.0, 1.0, 0.0, -1.0],
        [1.0, 0.0, -1.0, 0.0],
        [-kappa, kappa, -kappa, kappa],
    ])
    u1, u2, u3, u4 = mix @ x[ROTOR0:ROTOR0 + 4]
    rates = x[[ROLL_RATE, PITCH_RATE, YAW_RATE]]
    gyro = np.array([(jy - jz) / jx * rates[1] * rates[2],
                     (jz - jx) / jy * rates[0] * rates[2],
                     (jx - jy) / jz * rates[0] * rates[1]])
    ang_acc = gyro + np.array([d * u2, d * u3, u4]) / np.array([jx, jy, jz])
    phi, theta, psi = x[ROLL], x[PITCH], x[YAW]
    rz = np.array([[np.cos(psi), -np.sin(psi), 0.0], [np.sin(psi), np.cos(psi), 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[np.cos(theta), 0.0, np.sin(theta)], [0.0, 1.0, 0.0], [-np.sin(theta), 0.0, np.cos(theta)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(phi), -np.sin(phi)], [0.0, np.sin(phi), np.cos(phi)]])
    r_ned_frd = rz @ ry @ rx
    vel = x[[VEL_N, VEL_E, VEL_D]]
    m = airframe.mass_kg
    force = (r_ned_frd @ np.array([0.0, 0.0, -u1]) + np.array([0.0, 0.0, m * airframe.gravity_m_s2 + f_ext_d_n])
             - airframe.linear_drag_n_s_per_m * vel)
    acc = force / (m + extra_mass_kg)
    tau = airframe.motor_time_constant_s
    rotor_dot = (np.asarray(f_cmd) - x[ROTOR0:ROTOR0 + 4]) / tau if tau > 0 else np.zeros(4)
    out = np.empty(N_STATE)
    out[[ROLL, PITCH, YAW]] = rates
    out[[ROLL_RATE, PITCH_RATE, YAW_RATE]] = ang_acc
    out[[POS_N, POS_E, POS_D]] = vel
    out[[VEL_N, VEL_E, VEL_D]] = acc
    out[ROTOR0:] = rotor_dot
    return out


def _body_rates_math(roll, pitch, droll, dpitch, dyaw):
    sphi, cphi = math.sin(roll), math.cos(roll)
    sth, cth = math.sin(pitch), math.cos(pitch)
    return (droll - sth * dyaw,
            cphi * dpitch + sphi * cth * dyaw,
            -sphi * dpitch + cphi * cth * dyaw)


#: The same kinematics compiled for kernels.
body_rates_kernel = kernel(_body_rates_math)


def euler_rates_to_body_rates(roll_rad: float, pitch_rad: float, euler_rates) -> np.ndarray:
    """FRD body rates (p, q, r) from Z-Y-X Euler angle rates (phi', theta', psi'), rad/s."""
    dphi, dth, dpsi = (float(v) for v in euler_rates)
    return np.array(_body_rates_math(float(roll_rad), float(pitch_rad), dphi, dth, dpsi))
