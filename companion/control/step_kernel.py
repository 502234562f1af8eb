"""The numeric core of one accepted control step, compiled (numba), shared by every compensator.

:class:`~companion.control.pipeline.ControlPipeline` keeps the checks that produce reasons and
the bookkeeping of what was sent in Python, and hands the arithmetic of an accepted sample to
these kernels (the same source, in the same order, as the components'
own float functions, which the Python classes call: :func:`companion.frames.quat_to_euler_float`,
:func:`companion.control.baseline.backstep_math`, :func:`companion.control.thrust.thrust_command_math`,
:func:`companion.control.compensators.liftoff_math`):

* :func:`front_kernel`: the sample (NED/FRD, after the float32 round trip) in the paper frame and
  the position loop (``u_bar``, ``phi*``, ``theta*``, the tracking errors);
* :func:`back_kernel`: the lift-off assist, ``u1 = u_bar - correction + assist - d_f``, the thrust
  model and the setpoint quaternion, both rounded to float32 as MAVLink carries them;
* :func:`cdob_step_kernel`: the two with the conventional DOB's step between them
  (:class:`~companion.control.compensators.DobCompensator`), one call per sample. The other
  compensators are stepped in Python between the two kernels.

Everything is float64 arrays and floats: ``params`` (layout ``P_*``, built once per pipeline by
:func:`pack_params`), the reference ``ref`` (``R_*``) and the outputs ``out`` (``O_*``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.control.baseline import backstep_kernel
from companion.control.compensators import _ALIGN, _BAD_INPUT, _C_RAW, _dob_compensator_step, liftoff_kernel
from companion.control.thrust import thrust_command_kernel
from companion.frames import euler_to_quat_kernel, q_sandwich_kernel, quat_to_euler_kernel

__all__ = ["pack_params", "pack_reference", "front_kernel", "back_kernel", "cdob_step_kernel", "N_PARAMS", "N_REF",
           "N_OUT"]

# Parameters (float64; flags as 0.0/1.0).
(P_KP_XY, P_KD_XY, P_KP_Z, P_KD_Z, P_MIN_ACCEL_UP, P_MAX_ACCEL_UP, P_MAX_TILT, P_MASS, P_G, P_HOVER, P_N_PER_NORM,
 P_THRUST_LO, P_THRUST_HI, P_TILT_COMPENSATION, P_USE_LIFTOFF, P_LIFT_RAMP, P_LIFT_MARGIN, P_LIFT_MAX_FRACTION,
 P_LIFT_STILL, P_LIFT_FADE, P_WEIGHT, N_PARAMS) = range(22)
# Reference: position, velocity, acceleration (paper frame), yaw.
R_POS, R_VEL, R_ACC, R_YAW, N_REF = 0, 3, 6, 9, 10
# Outputs.
(O_U_BAR, O_PHI, O_THETA, O_EX, O_EY, O_EZ, O_EVX, O_EVY, O_EVZ, O_TILT_LIMITED, O_ACCEL_LIMITED, O_Z, O_VZ,
 O_CORRECTION, O_ASSIST, O_U1, O_THRUST32, O_SW, O_SX, O_SY, O_SZ, O_THRUST_N, O_U_APPLIED, O_THRUST_SATURATED,
 N_OUT) = range(25)


def pack_params(baseline: object, thrust_model: object, liftoff: object, *, tilt_compensation: bool,
                use_liftoff: bool) -> np.ndarray:
    """The ``P_*`` array of a pipeline's position loop, thrust model and lift-off assist."""
    b, lp = baseline.params, liftoff.params  # type: ignore[attr-defined]
    p = np.zeros(N_PARAMS)
    p[P_KP_XY], p[P_KD_XY], p[P_KP_Z], p[P_KD_Z] = b.kp_xy_1_s2, b.kd_xy_1_s, b.kp_z_1_s2, b.kd_z_1_s
    p[P_MIN_ACCEL_UP], p[P_MAX_ACCEL_UP], p[P_MAX_TILT] = b.min_accel_up_m_s2, b.max_accel_up_m_s2, b.max_tilt_rad
    p[P_MASS], p[P_G] = baseline.mass_kg, baseline.gravity_m_s2  # type: ignore[attr-defined]
    tm = thrust_model
    if (tm.mass_kg, tm.gravity_m_s2) != (p[P_MASS], p[P_G]):  # type: ignore[attr-defined]
        raise ValueError("the thrust model and the position loop must share the vehicle's mass and gravity")
    p[P_HOVER], p[P_N_PER_NORM] = tm.hover_thrust_norm, tm.newtons_per_norm  # type: ignore[attr-defined]
    p[P_THRUST_LO], p[P_THRUST_HI] = tm.limits.min_thrust_norm, tm.limits.max_thrust_norm  # type: ignore[attr-defined]
    p[P_TILT_COMPENSATION] = 1.0 if tilt_compensation else 0.0
    p[P_USE_LIFTOFF] = 1.0 if use_liftoff else 0.0
    p[P_LIFT_RAMP], p[P_LIFT_MARGIN], p[P_LIFT_MAX_FRACTION] = lp.ramp_n_s, lp.margin_m, lp.max_fraction
    p[P_LIFT_STILL], p[P_LIFT_FADE], p[P_WEIGHT] = lp.still_speed_m_s, lp.fade_s, liftoff.weight_n  # type: ignore[attr-defined]
    return p


def pack_reference(reference: object, out: np.ndarray) -> np.ndarray:
    """A :class:`~companion.control.baseline.Reference` into ``out`` (layout ``R_*``); returns ``out``."""
    r = reference
    out[R_POS:R_POS + 3] = r.pos_m  # type: ignore[attr-defined]
    out[R_VEL:R_VEL + 3] = r.vel_m_s  # type: ignore[attr-defined]
    out[R_ACC:R_ACC + 3] = r.accel_m_s2  # type: ignore[attr-defined]
    out[R_YAW] = r.yaw_rad  # type: ignore[attr-defined]
    return out


@njit(cache=True)
def _f32(x):  # pragma: no cover - compiled
    """``x`` rounded to float32 and back (round to nearest, as MAVLink's float fields)."""
    return np.float64(np.float32(x))


@njit(cache=True)
def _front(p, r, o, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz):  # pragma: no cover - compiled
    qnorm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / qnorm, qx / qnorm, qy / qnorm, qz / qnorm
    # Paper frame (the maps of companion.frames, compiled).
    ew, ex_, ey_, ez_ = q_sandwich_kernel(qw, qx, qy, qz)
    roll, pitch, yaw = quat_to_euler_kernel(ew, ex_, ey_, ez_)
    x, y, z = pe, pn, -pd  # frames.ned_to_enu_float
    vx, vy, vz = ve, vn, -vd
    u_bar, phi, theta, ex, ey, ez, evx, evy, evz, tilt_limited, accel_limited = backstep_kernel(
        p[P_KP_XY], p[P_KD_XY], p[P_KP_Z], p[P_KD_Z], p[P_MIN_ACCEL_UP], p[P_MAX_ACCEL_UP], p[P_MAX_TILT], p[P_MASS],
        p[P_G], x, y, z, vx, vy, vz, yaw, r[R_POS], r[R_POS + 1], r[R_POS + 2], r[R_VEL], r[R_VEL + 1], r[R_VEL + 2],
        r[R_ACC], r[R_ACC + 1], r[R_ACC + 2])
    o[O_U_BAR] = u_bar
    o[O_PHI] = phi
    o[O_THETA] = theta
    o[O_EX] = ex
    o[O_EY] = ey
    o[O_EZ] = ez
    o[O_EVX] = evx
    o[O_EVY] = evy
    o[O_EVZ] = evz
    o[O_TILT_LIMITED] = 1.0 if tilt_limited else 0.0
    o[O_ACCEL_LIMITED] = 1.0 if accel_limited else 0.0
    o[O_Z] = z
    o[O_VZ] = vz


@njit(cache=True)
def _back(p, r, o, correction_n, hover_thrust_norm, dt_s, active, enabled, liftoff_force_n,
          d_f_n):  # pragma: no cover - compiled
    assist = 0.0
    if p[P_USE_LIFTOFF] != 0.0:
        assist = liftoff_kernel(liftoff_force_n, dt_s, not active, enabled, r[R_POS + 2] - o[O_Z], o[O_VZ],
                                p[P_LIFT_RAMP], p[P_LIFT_MARGIN], p[P_LIFT_MAX_FRACTION], p[P_LIFT_STILL],
                                p[P_LIFT_FADE], p[P_WEIGHT])
    u1 = o[O_U_BAR] - correction_n + assist - d_f_n
    phi, theta = o[O_PHI], o[O_THETA]
    cos_tilt = math.cos(phi) * math.cos(theta)
    thrust_n_cmd = u1 / cos_tilt if p[P_TILT_COMPENSATION] != 0.0 else u1
    # The thrust model at the compensator's hover thrust (ThrustModel.with_hover_thrust).
    n_per_norm = p[P_N_PER_NORM] if hover_thrust_norm == p[P_HOVER] else p[P_MASS] * p[P_G] / hover_thrust_norm
    clipped, raw = thrust_command_kernel(thrust_n_cmd, n_per_norm, p[P_THRUST_LO], p[P_THRUST_HI])
    # Setpoint quaternion (paper Euler -> ENU/FLU -> NED/FRD), then the float32 round trip.
    qe0, qe1, qe2, qe3 = euler_to_quat_kernel(phi, theta, r[R_YAW])
    sw, sx, sy, sz = q_sandwich_kernel(qe0, qe1, qe2, qe3)
    sn = math.sqrt(sw * sw + sx * sx + sy * sy + sz * sz)
    if sw < 0.0:
        sn = -sn
    thrust32 = _f32(clipped)
    sw, sx, sy, sz = _f32(sw / sn), _f32(sx / sn), _f32(sy / sn), _f32(sz / sn)
    tilt_factor = 1.0 - 2.0 * (sx * sx + sy * sy)  # R33 of the quaternion sent: cos(phi) cos(theta)
    thrust_n = thrust32 * n_per_norm
    o[O_CORRECTION] = correction_n
    o[O_ASSIST] = assist
    o[O_U1] = u1
    o[O_THRUST32] = thrust32
    o[O_SW] = sw
    o[O_SX] = sx
    o[O_SY] = sy
    o[O_SZ] = sz
    o[O_THRUST_N] = thrust_n
    o[O_U_APPLIED] = thrust_n * tilt_factor
    o[O_THRUST_SATURATED] = 1.0 if clipped != raw else 0.0


@njit(cache=True)
def front_kernel(p, r, o, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz):  # pragma: no cover - compiled
    """The sample in the paper frame and the position loop into ``o`` (see the module docstring)."""
    _front(p, r, o, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz)


@njit(cache=True)
def back_kernel(p, r, o, correction_n, hover_thrust_norm, dt_s, active, enabled, liftoff_force_n,
                d_f_n):  # pragma: no cover - compiled
    """From the compensator's correction to the setpoint sent, into ``o`` (after :func:`front_kernel`)."""
    _back(p, r, o, correction_n, hover_thrust_norm, dt_s, active, enabled, liftoff_force_n, d_f_n)


@njit(cache=True)
def cdob_step_kernel(p, r, o, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, az_up, t_s, dt_s, first, active, enabled,
                     liftoff_force_n, d_f_n, u_applied_prev_n, hover_thrust_norm, c, aq, bq, cq, ad, bd, cd, dd, xq,
                     xd, work, dob_out, weight_n, lo, hi, input_code, ts_s, max_ticks):  # pragma: no cover - compiled
    """:func:`front_kernel`, the DOB compensator's step and :func:`back_kernel` in one call.

    Returns the compensator step's flags (``DobCompensator.end`` finishes them in Python); with
    ``_BAD_INPUT`` nothing but the front was computed.
    """
    _front(p, r, o, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz)
    flags = _dob_compensator_step(c, aq, bq, cq, ad, bd, cd, dd, xq, xd, work, dob_out, weight_n, lo, hi,
                                  input_code, ts_s, max_ticks, first, t_s, dt_s, o[O_Z], o[O_VZ], az_up,
                                  u_applied_prev_n, active)
    if flags & _BAD_INPUT:
        return flags
    raw = c[_C_RAW]
    if flags & _ALIGN:  # what DobCompensator.end's alignment leaves as the estimate: zero, clamped
        raw = lo if 0.0 < lo else hi if 0.0 > hi else 0.0
    _back(p, r, o, raw if active else 0.0, hover_thrust_norm, dt_s, active, enabled, liftoff_force_n, d_f_n)
    return flags
