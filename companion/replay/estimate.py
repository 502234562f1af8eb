"""Run the flight estimators over a log: the same classes as live flight, on the log's clock.

Two estimators, both the project's own flight code:

``cdob``
    :class:`companion.control.dob.ConventionalDob`. Its estimate ``d_hat`` (N, z up; a hanging
    box is negative) is also expressed as the normalised hover thrust it implies,
    ``hover = newtons_to_norm(m g - d_hat)`` with the thrust model of the flight.
``hte``
    :class:`companion.control.hte.HoverThrustEstimator`, the PX4-style one-state Kalman filter.

Two ways of feeding them:

* a ``companion fly`` recording holds the exact control steps (each telemetry z paired with the
  setpoint sent in answer): these are fed one for one, exactly as the live loop fed them, so the
  replayed ``d_hat`` is the live one to the last bit;
* any other log (PX4 ULog, a ground-station tlog, another autopilot) is resampled onto the DOB's
  control period within each airborne segment: height interpolated linearly, thrust held
  (zero-order hold, as the vehicle holds a setpoint). The HTE runs at the log's own
  local-position rate, as PX4's does.

Pure functions, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.control.compensators import DobCompensator, StepInput
from companion.control.dob import ConventionalDob, DobParams, cdob_step
from companion.control.hte import HoverThrustEstimator, HteParams
from companion.control.thrust import ThrustModel
from companion.replay.logdata import ControlStep, Series
from companion.replay.segments import Segment

__all__ = ["EstimateTrace", "accel_from_velocity", "cdob_step", "hover_from_d_hat", "run_dob_resampled", "run_dob_steps", "run_hte",
           "run_hte_steps", "smooth_zero_phase"]


@dataclass(frozen=True)
class EstimateTrace:
    """One estimator's output over one segment.

    Attributes
    ----------
    t_s : ndarray
        Log clock, s.
    hover_thrust_norm : ndarray
        The estimate as normalised hover thrust.
    d_hat_n : ndarray or None
        The DOB estimate in newtons (cdob only).
    valid : ndarray of bool or None
        The HTE's validity flag (hte only).
    smoothed_norm : ndarray or None
        ``hover_thrust_norm`` through a zero-phase low pass (see :func:`smooth_zero_phase`).
    """

    t_s: np.ndarray
    hover_thrust_norm: np.ndarray
    d_hat_n: np.ndarray | None = None
    valid: np.ndarray | None = None
    smoothed_norm: np.ndarray | None = None


def hover_from_d_hat(d_hat_n: np.ndarray, model: ThrustModel) -> np.ndarray:
    """Normalised hover thrust implied by a DOB estimate: ``newtons_to_norm(m g - d_hat)``."""
    return (model.hover_thrust_n - np.asarray(d_hat_n, dtype=np.float64)) / model.newtons_per_norm


def _interp(series: Series, t: np.ndarray, default: float) -> np.ndarray:
    if len(series) == 0:
        return np.full(t.shape, default)
    return np.interp(t, series.t_s, series.value)


def _hold(series: Series, t: np.ndarray) -> np.ndarray:
    idx = np.clip(np.searchsorted(series.t_s, t, side="right") - 1, 0, None)
    return series.value[idx]


def smooth_zero_phase(trace: EstimateTrace, cutoff_hz: float) -> EstimateTrace:
    """Add a zero-phase (forward-backward) low-passed copy of the hover-thrust estimate.

    Only possible offline: each sample is smoothed with the samples after it as well as those
    before it, so the smoothed estimate has no lag (the DOB's own output lags by Q's group
    delay) and much less noise. A 2nd-order Butterworth run forwards and backwards
    (``scipy.signal.sosfiltfilt``) at the trace's median sample rate; a trace too short for
    the filter, or a cut-off at or above 0.45 of its sample rate, is returned unsmoothed.
    """
    import scipy.signal

    t, h = trace.t_s, trace.hover_thrust_norm
    smoothed = h.copy()
    if t.shape[0] > 2:
        dt = np.diff(t)
        fs = 1.0 / float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.0
        sos = scipy.signal.butter(2, cutoff_hz, fs=fs, output="sos") if 0 < cutoff_hz < 0.45 * fs else None
        if sos is not None and t.shape[0] > 3 * (2 * sos.shape[0] + 1):
            smoothed = scipy.signal.sosfiltfilt(sos, h)
    return EstimateTrace(t, h, d_hat_n=trace.d_hat_n, valid=trace.valid, smoothed_norm=smoothed)


def run_dob_steps(steps: list[ControlStep], dob: ConventionalDob, model: ThrustModel, *,
                  min_height_m: float) -> EstimateTrace:
    """Feed recorded control steps to the DOB one for one, as the live loop did.

    Step ``k`` pairs the height the loop read with the setpoint it sent in answer; the live
    loop's :class:`~companion.control.compensators.DobCompensator` (same fixed-rate core on the
    steps' vehicle time) gets ``(z_k, u_{k-1})`` with ``u = norm_to_newtons(thrust) * R33(q)`` of the setpoint as
    transmitted (float32), the first step resets the DOB in hover at the first height, and the
    compensator counts as in the loop at or above ``min_height_m`` (paper frame).

    Returns
    -------
    EstimateTrace
        ``d_hat_n`` is what the loop used (0 while out of the loop); ``hover_thrust_norm`` is
        computed from the DOB's own estimate, which runs throughout.
    """
    n = len(steps)
    t = np.empty(n)
    used = np.empty(n)
    raw = np.empty(n)
    comp = DobCompensator(dob=dob, max_bridge_s=MAX_SAMPLE_GAP_S)  # the live loop's feed and clock
    u_prev = dob.weight_n
    prev_t = math.nan
    for k, step in enumerate(steps):
        z_up = -step.z_ned_m
        dt = step.t_s - prev_t if k else dob.sample_time_s
        out = comp.update(StepInput(step.t_s, dt, z_up, -step.vz_ned_m_s, math.nan, step.speed_xy_m_s, u_prev,
                                    math.nan, 0.0, 0.0, z_up >= min_height_m, k == 0))
        raw[k], used[k] = comp.raw_estimate_n, out.d_hat_n
        t[k] = prev_t = step.t_s
        u_prev = model.norm_to_newtons(step.thrust_norm) * step.tilt_factor
    return EstimateTrace(t, hover_from_d_hat(raw, model), d_hat_n=used)


#: Longest gap in the height samples the DOB's resampling bridges by interpolation, s. Longer
#: gaps (logger drop-outs, damaged timestamps) split a segment; the DOB restarts after them.
MAX_SAMPLE_GAP_S = 0.5


def run_dob_resampled(z_ned_m: Series, thrust_norm: Series, tilt_cos: Series, segment: Segment,
                      dob: ConventionalDob, model: ThrustModel) -> list[EstimateTrace]:
    """Run the DOB on a uniform grid at its control period over one segment.

    The feed is the height: a DOB on another plant input is replaced by the paper's height DOB
    (:class:`~companion.control.dob.DobParams` defaults). Returns one trace per stretch of the
    segment without a gap longer than
    :data:`MAX_SAMPLE_GAP_S` in the height samples (usually one).
    """
    if dob.params.plant_input != "height":  # this feed has the height only: the paper's height DOB
        dob = ConventionalDob(DobParams(), mass_kg=dob.mass_kg, sample_time_s=dob.sample_time_s,
                              gravity_m_s2=dob.gravity_m_s2)
    ts = dob.sample_time_s
    z = z_ned_m.window(segment.t_start_s, segment.t_end_s)
    if len(z) < 2 or len(thrust_norm) == 0:
        return []
    breaks = np.flatnonzero(np.diff(z.t_s) > MAX_SAMPLE_GAP_S)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(z) - 1]])
    out = []
    for i0, i1 in zip(starts, ends):
        lo = max(float(z.t_s[i0]), float(thrust_norm.t_s[0]))
        hi = float(z.t_s[i1])
        if hi - lo < 2 * ts:
            continue
        t = lo + ts * np.arange(int(math.floor((hi - lo) / ts)) + 1)
        z_up = -np.interp(t, z.t_s[i0:i1 + 1], z.value[i0:i1 + 1])
        u = model.norm_to_newtons(1.0) * _hold(thrust_norm, t) * _interp(tilt_cos, t, 1.0)
        d = np.empty(t.shape[0])
        dob.reset(float(z_up[0]), 0.0)
        u_prev = dob.steady_input_n(0.0)
        update = dob.update
        for k in range(t.shape[0]):
            d[k] = update(float(z_up[k]), u_prev)
            u_prev = float(u[k])
        out.append(EstimateTrace(t, hover_from_d_hat(d, model), d_hat_n=d))
    return out


def run_hte_steps(steps: list[ControlStep], hte: HoverThrustEstimator, *, sample_time_s: float,
                  accel_lpf_hz: float, min_height_m: float) -> EstimateTrace:
    """Feed recorded control steps to the HTE as the live loop's ``hte`` mode feeds it.

    Per step: the vertical acceleration from the velocity difference since the previous step
    through a first-order low pass at ``accel_lpf_hz``; the vertical normalised thrust of the
    setpoint sent at the previous step (thrust times ``R33`` of its quaternion); fused only while
    the height is at or above ``min_height_m``.
    """
    n = len(steps)
    t = np.empty(n)
    out = np.empty(n)
    valid = np.zeros(n, dtype=bool)
    acc = 0.0
    prev_vz_up = 0.0
    prev_t = 0.0
    prev_thrust = hte.hover_thrust_param_norm
    prev_tilt = 1.0
    for k, step in enumerate(steps):
        vz_up = -step.vz_ned_m_s
        dt = step.t_s - prev_t if k else sample_time_s
        a_raw = (vz_up - prev_vz_up) / dt if k and dt > 0 else 0.0
        acc += (1.0 - math.exp(-2.0 * math.pi * accel_lpf_hz * dt)) * (a_raw - acc)
        if -step.z_ned_m >= min_height_m:
            hte.update(dt, prev_thrust * prev_tilt, acc, vel_up_m_s=vz_up, speed_xy_m_s=step.speed_xy_m_s)
        t[k], out[k], valid[k] = step.t_s, hte.hover_thrust_norm, hte.valid
        prev_vz_up, prev_t, prev_thrust, prev_tilt = vz_up, step.t_s, step.thrust_norm, step.tilt_factor
    return EstimateTrace(t, out, valid=valid)


def accel_from_velocity(t_s: np.ndarray, vz_up_m_s: np.ndarray, lpf_hz: float) -> np.ndarray:
    """Vertical acceleration from velocity differences through a first-order low pass.

    The same derivation as the live loop's HTE feed (``hte_accel_lpf_hz``), for logs whose local
    position carries no acceleration (MAVLink ``LOCAL_POSITION_NED``).
    """
    out = np.zeros(t_s.shape[0])
    acc = 0.0
    for k in range(1, t_s.shape[0]):
        dt = float(t_s[k] - t_s[k - 1])
        if dt <= 0.0:
            out[k] = acc
            continue
        a_raw = float(vz_up_m_s[k] - vz_up_m_s[k - 1]) / dt
        acc += (1.0 - math.exp(-2.0 * math.pi * lpf_hz * dt)) * (a_raw - acc)
        out[k] = acc
    return out


def run_hte(z_ned_m: Series, vz_ned_m_s: Series, az_ned_m_s2: Series, thrust_norm: Series, tilt_cos: Series,
            segment: Segment, params: HteParams, *, hover_thrust_norm: float, accel_lpf_hz: float) -> EstimateTrace:
    """Run the HTE at the local-position rate over one segment.

    The acceleration is the autopilot estimator's own ``az`` where the log has it (ULog, as PX4's
    estimator uses), else derived from the vertical velocity by :func:`accel_from_velocity`. The
    thrust is the setpoint in force at each sample times ``cos(roll) cos(pitch)``.
    """
    pos = vz_ned_m_s.window(segment.t_start_s, segment.t_end_s)
    if len(pos) < 3 or len(thrust_norm) == 0:
        return EstimateTrace(np.zeros(0), np.zeros(0), valid=np.zeros(0, dtype=bool))
    t = pos.t_s
    vz_up = -pos.value
    if len(az_ned_m_s2):
        acc_up = -np.interp(t, az_ned_m_s2.t_s, az_ned_m_s2.value)
    else:
        acc_up = accel_from_velocity(t, vz_up, accel_lpf_hz)
    thr = _hold(thrust_norm, t) * _interp(tilt_cos, t, 1.0)
    hte = HoverThrustEstimator(params, hover_thrust_norm=hover_thrust_norm)
    out = np.empty(t.shape[0])
    valid = np.zeros(t.shape[0], dtype=bool)
    out[0] = hte.hover_thrust_norm
    for k in range(1, t.shape[0]):
        status = hte.update(float(t[k] - t[k - 1]), float(thr[k]), float(acc_up[k]), vel_up_m_s=float(vz_up[k]))
        out[k] = status.hover_thrust_norm
        valid[k] = status.valid
    return EstimateTrace(t, out, valid=valid)
