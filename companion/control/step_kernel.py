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

from companion.control.baseline import backstep_kernel
from companion.control.compensators import _ALIGN, _BAD_INPUT, _C_RAW, _dob_compensator_step, liftoff_kernel
from companion.control.thrust import thrust_command_kernel
from companion.frames import euler_to_quat_kernel, q_sandwich_kernel, quat_to_euler_kernel
from mavkit.jit import kernel

__all__ = ["pack_params", "pack_reference", "accept_kernel", "front_kernel", "back_kernel", "cdob_sample_kernel",
           "N_PARAMS", "N_REF", "N_OUT", "N_SCREEN"]

# Parameters (float64; flags as 0.0/1.0).
(P_KP_XY, P_KD_XY, P_KP_Z, P_KD_Z, P_MIN_ACCEL_UP, P_MAX_ACCEL_UP, P_MAX_TILT, P_MASS, P_G, P_HOVER, P_N_PER_NORM,
 P_THRUST_LO, P_THRUST_HI, P_TILT_COMPENSATION, P_USE_LIFTOFF, P_LIFT_RAMP, P_LIFT_MARGIN, P_LIFT_MAX_FRACTION,
 P_LIFT_STILL, P_LIFT_FADE, P_WEIGHT, P_MAX_POS, P_MAX_SPEED, P_QUAT_TOL, P_MAX_REF_OFFSET, P_MAX_GAP, P_MAX_ACCEL,
 P_RESYNC, P_TS, P_MIN_HEIGHT, N_PARAMS) = range(31)
# The sample screen's state (ControlPipeline._screen_state): the last accepted sample and the
# candidate of a stream that moved on (time jump or implausible change).
(S_STARTED, S_LAST_T, S_LAST_Z, S_LAST_VZ, S_CANDIDATE, S_CAND_T, S_CAND_Z, S_CAND_VZ, S_CONSISTENT,
 N_SCREEN) = range(10)
# What _accept says of a sample: accepted (OK, or OK_RESYNC: a stream accepted again), refused
# by the checks (the reasons of ControlPipeline, REFUSED_REFERENCE: the reference object's own),
# or dropped by the screen.
(OK, OK_RESYNC, REFUSED_NON_FINITE, REFUSED_POSITION, REFUSED_VELOCITY, REFUSED_QUATERNION, REFUSED_REFERENCE,
 REFUSED_REFERENCE_FAR, DROPPED_DUPLICATE, DROPPED_REORDERED, DROPPED_TIME_JUMP, DROPPED_IMPLAUSIBLE) = range(12)
FIRST_REFUSED, FIRST_DROPPED = REFUSED_NON_FINITE, DROPPED_DUPLICATE
#: The compensator's flags (DobCompensator.end) ride above the sample code in cdob_sample_kernel's result.
FLAG_SHIFT = 8
# Reference: position, velocity, acceleration (paper frame), yaw.
R_POS, R_VEL, R_ACC, R_YAW, N_REF = 0, 3, 6, 9, 10
# Outputs.
(O_U_BAR, O_PHI, O_THETA, O_EX, O_EY, O_EZ, O_EVX, O_EVY, O_EVZ, O_TILT_LIMITED, O_ACCEL_LIMITED, O_Z, O_VZ,
 O_CORRECTION, O_ASSIST, O_U1, O_THRUST32, O_SW, O_SX, O_SY, O_SZ, O_THRUST_N, O_U_APPLIED, O_THRUST_SATURATED,
 O_TILT_FACTOR, O_DT, O_ACTIVE, O_SAMPLE, N_OUT) = range(29)
N_OUT += 9  # O_SAMPLE holds the ten float32-rounded sample values (pn, pe, pd, vn, ve, vd, qw, qx, qy, qz)


def pack_params(baseline: object, thrust_model: object, liftoff: object, safety: object, *, sample_time_s: float,
                observer_min_height_m: float, tilt_compensation: bool, use_liftoff: bool) -> np.ndarray:
    """The ``P_*`` array of a pipeline's checks, position loop, thrust model and lift-off assist."""
    b, lp, lim = baseline.params, liftoff.params, safety  # type: ignore[attr-defined]
    p = np.zeros(N_PARAMS)
    p[P_MAX_POS], p[P_MAX_SPEED], p[P_QUAT_TOL] = lim.max_abs_position_m, lim.max_speed_m_s, lim.quat_norm_tolerance
    p[P_MAX_REF_OFFSET], p[P_MAX_GAP], p[P_MAX_ACCEL] = lim.max_reference_offset_m, lim.max_sample_gap_s, lim.max_accel_m_s2
    p[P_RESYNC], p[P_TS], p[P_MIN_HEIGHT] = lim.resync_samples, sample_time_s, observer_min_height_m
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


@kernel
def _f32(x):  # pragma: no cover - compiled
    """``x`` rounded to float32 and back (round to nearest, as MAVLink's float fields)."""
    return np.float64(np.float32(x))


@kernel
def _plausible(p, dt, dz, dvz):  # pragma: no cover - compiled
    return abs(dz) <= p[P_MAX_SPEED] * dt + 0.2 and abs(dvz) <= p[P_MAX_ACCEL] * dt + 0.5


@kernel
def _accept(p, st, r, o, t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, reference_ok):  # pragma: no cover - compiled
    """Check a sample (ControlPipeline's module docstring, step 1), round it to float32 into
    ``o[O_SAMPLE:]`` and screen it against the accepted stream (``st``). Returns the sample code."""
    # One sum detects any NaN or infinity (huge finite values are refused below anyway).
    if not math.isfinite(t + pn + pe + pd + vn + ve + vd + qw + qx + qy + qz):
        if not (math.isfinite(t) and math.isfinite(pn) and math.isfinite(pe) and math.isfinite(pd)
                and math.isfinite(vn) and math.isfinite(ve) and math.isfinite(vd) and math.isfinite(qw)
                and math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz)):
            return REFUSED_NON_FINITE
    pmax, vmax = p[P_MAX_POS], p[P_MAX_SPEED]
    if abs(pn) > pmax or abs(pe) > pmax or abs(pd) > pmax:
        return REFUSED_POSITION
    if abs(vn) > vmax or abs(ve) > vmax or abs(vd) > vmax:
        return REFUSED_VELOCITY
    if abs(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) - 1.0) > p[P_QUAT_TOL]:
        return REFUSED_QUATERNION
    if not reference_ok:
        return REFUSED_REFERENCE
    rmax = p[P_MAX_REF_OFFSET]
    if abs(r[R_POS] - pe) > rmax or abs(r[R_POS + 1] - pn) > rmax or abs(r[R_POS + 2] + pd) > rmax:
        return REFUSED_REFERENCE_FAR
    vals = (pn, pe, pd, vn, ve, vd, qw, qx, qy, qz)
    for i in range(10):
        o[O_SAMPLE + i] = _f32(vals[i])
    if st[S_STARTED] == 0.0:
        return OK
    z, vz = -o[O_SAMPLE + 2], -o[O_SAMPLE + 5]
    dt = t - st[S_LAST_T]
    if dt == 0.0:
        return DROPPED_DUPLICATE
    if dt < 0.0:
        return DROPPED_REORDERED
    kind = OK
    if dt > p[P_MAX_GAP]:
        kind = DROPPED_TIME_JUMP
    elif not _plausible(p, dt, z - st[S_LAST_Z], vz - st[S_LAST_VZ]):
        kind = DROPPED_IMPLAUSIBLE
    if kind == OK:
        st[S_CANDIDATE] = 0.0
        st[S_CONSISTENT] = 0.0
        return OK
    # A stream that moved on: accept it after resync_samples consistent samples in a row.
    dtc = t - st[S_CAND_T]
    if (st[S_CANDIDATE] != 0.0 and 0.0 < dtc <= p[P_MAX_GAP]
            and _plausible(p, dtc, z - st[S_CAND_Z], vz - st[S_CAND_VZ])):
        st[S_CONSISTENT] += 1.0
    else:
        st[S_CONSISTENT] = 1.0
    st[S_CANDIDATE], st[S_CAND_T], st[S_CAND_Z], st[S_CAND_VZ] = 1.0, t, z, vz
    if st[S_CONSISTENT] >= p[P_RESYNC]:
        st[S_CANDIDATE] = 0.0
        st[S_CONSISTENT] = 0.0
        return OK_RESYNC
    return kind


@kernel
def _accepted(p, st, o, t, enabled):  # pragma: no cover - compiled
    """The interval and the observer's activity of an accepted sample into ``o`` (``O_DT``, ``O_ACTIVE``)."""
    first = st[S_STARTED] == 0.0
    o[O_DT] = p[P_TS] if first else t - st[S_LAST_T]
    o[O_ACTIVE] = 1.0 if enabled and -o[O_SAMPLE + 2] >= p[P_MIN_HEIGHT] else 0.0


@kernel
def accept_kernel(p, st, r, o, t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, reference_ok,
                  enabled):  # pragma: no cover - compiled
    """:func:`_accept`, then (if accepted) the interval and the observer's activity; the sample code."""
    code = _accept(p, st, r, o, t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, reference_ok)
    if code < FIRST_REFUSED:
        _accepted(p, st, o, t, enabled)
    return code


@kernel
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


@kernel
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
    o[O_TILT_FACTOR] = tilt_factor
    o[O_THRUST_SATURATED] = 1.0 if clipped != raw else 0.0


@kernel
def front_kernel(p, r, o, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz):  # pragma: no cover - compiled
    """The sample in the paper frame and the position loop into ``o`` (see the module docstring)."""
    _front(p, r, o, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz)


@kernel
def back_kernel(p, r, o, correction_n, hover_thrust_norm, dt_s, active, enabled, liftoff_force_n,
                d_f_n):  # pragma: no cover - compiled
    """From the compensator's correction to the setpoint sent, into ``o`` (after :func:`front_kernel`)."""
    _back(p, r, o, correction_n, hover_thrust_norm, dt_s, active, enabled, liftoff_force_n, d_f_n)


@kernel
def cdob_sample_kernel(p, st, r, o, t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, reference_ok, enabled, az_up,
                       liftoff_force_n, d_f_n, u_applied_prev_n, hover_thrust_norm, c, aq, bq, cq, ad, bd, cd, dd, xq,
                       xd, work, dob_out, weight_n, lo, hi, input_code, ts_s,
                       max_ticks):  # pragma: no cover - compiled
    """One sample of a ``cdob`` pipeline whose compensator has started, in one call: the checks and
    the screen (:func:`accept_kernel`), :func:`front_kernel`, the DOB compensator's step and
    :func:`back_kernel`.

    Returns the sample code; for an accepted sample the DOB step's flags ride above it
    (``code | flags << FLAG_SHIFT``; ``DobCompensator.end`` finishes them in Python). With the
    flag ``_BAD_INPUT`` only the front was computed.
    """
    code = _accept(p, st, r, o, t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, reference_ok)
    if code >= FIRST_REFUSED:
        return code
    _accepted(p, st, o, t, enabled)
    s = O_SAMPLE
    _front(p, r, o, o[s], o[s + 1], o[s + 2], o[s + 3], o[s + 4], o[s + 5], o[s + 6], o[s + 7], o[s + 8], o[s + 9])
    active = o[O_ACTIVE] != 0.0
    dt = o[O_DT]
    flags = _dob_compensator_step(c, aq, bq, cq, ad, bd, cd, dd, xq, xd, work, dob_out, weight_n, lo, hi,
                                  input_code, ts_s, max_ticks, False, t, dt, o[O_Z], o[O_VZ], az_up,
                                  u_applied_prev_n, active)
    if flags & _BAD_INPUT:
        return code | flags << FLAG_SHIFT
    raw = c[_C_RAW]
    if flags & _ALIGN:  # what DobCompensator.end's alignment leaves as the estimate: zero, clamped
        raw = lo if 0.0 < lo else hi if 0.0 > hi else 0.0
    _back(p, r, o, raw if active else 0.0, hover_thrust_norm, dt, active, enabled, liftoff_force_n, d_f_n)
    return code | flags << FLAG_SHIFT
