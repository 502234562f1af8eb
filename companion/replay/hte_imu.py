"""PX4's vertical acceleration at every EKF step, rebuilt from the logged IMU stream.

PX4's ``mc_hover_thrust_estimator`` runs on every ``vehicle_local_position`` publication, i.e.
at EKF2's filter rate (one step every ``N`` IMU samples, PX4's ``ImuDownSampler`` with
EKF2_PREDICT_US, see :func:`ekf_step_samples`), and reads ``az``. Flight controllers usually log the
local position at 10 Hz, ten times fewer samples than the module fused; on a vehicle with strong
vibration each logged ``az`` is an aliased snapshot and a replay on them drifts from PX4.

``sensor_combined`` is often logged at the full IMU rate. EKF2's output predictor forms ``az``
from the newest IMU sample of the step (bias-corrected specific force rotated to NED plus
gravity)::

    az = (R(q) (f_body - b_accel))_z + g

with ``f_body`` ``sensor_combined.accelerometer_m_s2``, ``b_accel``
``estimator_sensor_bias.accel_bias`` of the selected EKF instance (a log without that topic:
the slowly varying offset of the logged ``az`` from the rebuilt one at the anchors, which is
the bias's vertical part) and ``q`` the ``vehicle_attitude`` quaternion (interpolated to the
IMU sample). :func:`imu_accel_steps`
rebuilds that ``az`` at every EKF step:

* the steps' IMU samples are located exactly: each logged local-position ``timestamp_sample``
  is the timestamp of the IMU sample it came from (an *anchor*); from each anchor to the next,
  the steps are where PX4's ``ImuDownSampler`` closes an accumulation (:func:`ekf_step_samples`:
  ``N = max(roundf(EKF2_PREDICT_US / avg_dt), 1)`` recomputed after every step from a running
  average of the gyro integration times, so a 250 Hz IMU with a 10 ms target alternates 2- and
  3-sample steps as its timing jitters). The phase matters: on a vibrating vehicle consecutive
  IMU samples alternate in sign, and the wrong phase biases the estimate;
* IMU samples the logger dropped are recognised from the timestamp gaps; a step on one of them
  is skipped (the replay then predicts over one longer step), except at an anchor, which keeps
  its logged ``az``;
* the rebuilt ``az`` is checked against the logged ``az`` at the anchors; a reconstruction that
  does not reproduce them (another IMU, another EKF instance, another firmware formula) is
  refused with the reason.

Everything here reads the log's inputs only, never PX4's ``hover_thrust_estimate``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.frames import quat_to_rotation_matrix

__all__ = ["ANCHOR_CHECK_MAX_M_S2", "AZ_FORMULAS", "ImuAccelSteps", "ImuReconstructionError", "ekf_step_samples", "imu_accel_steps",
           "quats_at", "step_rate_hz", "velocity_between_anchors"]

#: Largest median |rebuilt az - logged az| at the anchors for the reconstruction to be used, m/s^2.
ANCHOR_CHECK_MAX_M_S2 = 0.05
#: Smallest share of logged local-position samples that must sit on a logged IMU sample (else the
#: local positions' ``timestamp_sample`` is not an IMU time, or the IMU stream is not EKF2's).
ANCHOR_SHARE_MIN = 0.5
#: Smallest number of such samples (for a meaningful check of the rebuilt ``az``).
ANCHORS_MIN = 20
#: Share of anchors at which the model of PX4's IMU down-sampler must close a step on its own.
STEP_MODEL_SHARE_MIN = 0.95
#: Largest |median offset| of the logged az from the rebuilt one taken for an unlogged accelerometer
#: bias, m/s^2 (EKF2_ABL_LIM, the EKF's accelerometer bias limit, defaults to 0.4).
ACCEL_BIAS_MAX_M_S2 = 0.4
#: Anchors in the running median that rebuilds an unlogged accelerometer bias from the offsets.
ANCHOR_OFFSET_WINDOW = 21
_PX4_ONE_G_M_S2 = 9.80665  # PX4's CONSTANTS_ONE_G (EKF2's gravity)


class ImuReconstructionError(ValueError):
    """The log does not allow rebuilding ``az`` at EKF rate (the message says why)."""


@dataclass(frozen=True)
class ImuAccelSteps:
    """``az`` at every EKF step rebuilt from the IMU stream.

    Attributes
    ----------
    t_s : ndarray
        IMU sample time of each EKF step, s (the local position's ``timestamp_sample``).
    accel_z_ned_m_s2 : ndarray
        Rebuilt ``vehicle_local_position.az`` (NED, down positive), m/s^2.
    imu_steps_per_ekf_step : int
        ``N``: IMU samples per EKF step (the median; PX4's down-sampler may vary it step by step).
    step_model_hit_share : float
        Share of logged local positions on which the down-sampler model closed a step by itself.
    unseen_step_t_s : ndarray
        Times (s) of EKF steps whose IMU sample the logger dropped (PX4 fused an ``az`` the log
        does not hold; a replay predicts over them without fusing).
    vz_integral_m_s : ndarray
        The rebuilt az integrated over every logged IMU sample, at each step, m/s (its changes
        between two steps are the velocity change; see :func:`velocity_between_anchors`).
    az_formula : str
        Key of :data:`AZ_FORMULAS`: how EKF2 formed the logged ``az`` from the IMU samples (the
        one that reproduces it at the anchors).
    imu_rate_hz : float
        Median rate of the IMU stream, Hz.
    anchors : int
        Logged local-position samples (each starts an EKF step at its own time and ``az``).
    anchors_on_logged_imu : int
        Those whose IMU sample is in the log (where the rebuilt ``az`` was checked).
    anchor_median_abs_diff_m_s2 : float
        Median |rebuilt az - logged az| at the anchors, m/s^2.
    dropped_imu_samples : int
        IMU samples missing from the log (recognised from timestamp gaps).
    """

    t_s: np.ndarray
    accel_z_ned_m_s2: np.ndarray
    imu_steps_per_ekf_step: int
    imu_rate_hz: float
    anchors: int
    anchors_on_logged_imu: int
    anchor_median_abs_diff_m_s2: float
    dropped_imu_samples: int
    step_model_hit_share: float = 1.0
    unseen_step_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    vz_integral_m_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    az_formula: str = "newest"

    @property
    def rate_hz(self) -> float:
        """Mean rate of the rebuilt steps, Hz (gaps over 3 median steps left out)."""
        return step_rate_hz(self.t_s)


#: PX4's initial running average of the gyro integration time in ``ImuDownSampler``, s.
_DOWNSAMPLER_DT_AVG_INIT_S = 0.005


def _roundf(x: np.float32) -> int:
    """C's ``roundf`` (halves away from zero) of a non-negative float."""
    return int(np.floor(float(x) + 0.5))


def ekf_step_samples(imu_dt_s: np.ndarray, anchors: np.ndarray, ekf2_predict_us: float) -> tuple[np.ndarray, float]:
    """IMU sample numbers at which EKF2's filter steps, and the share of anchors the model hits.

    A float32 model of PX4's ``ImuDownSampler`` (v1.14 on): a running average
    ``avg = 0.9 avg + 0.1 dt`` of the gyro integration times; after every step it resets with
    ``N = max(roundf(target / avg), 1)``, ``target`` EKF2_PREDICT_US (clamped to [1, 100] ms),
    and closes the next step when ``N`` samples are in and their summed ``dt`` exceeds
    ``max((N - 1) avg, avg / 2)``, or when the summed ``dt`` exceeds ``N avg``. An anchor (a
    logged local position, which sits on a step by construction) always closes a step and
    resynchronises the model.

    Parameters
    ----------
    imu_dt_s : ndarray, shape (n,)
        Gyro integration time of every IMU sample (``sensor_combined.gyro_integral_dt``), s,
        including the samples the logger dropped (their ``dt`` estimated).
    anchors : ndarray of int
        Sample numbers (into ``imu_dt_s``) of the logged local positions, increasing.
    ekf2_predict_us : float
        EKF2_PREDICT_US, us.

    Returns
    -------
    steps : ndarray of int
        Sample numbers of the EKF steps from the first anchor to the last, increasing.
    anchor_hit_share : float
        Share of anchors after the first at which the model closed a step on its own.
    """
    f32 = np.float32
    target = f32(min(max(float(ekf2_predict_us), 1000.0), 100000.0) * 1e-6)
    dts = np.asarray(imu_dt_s, dtype=np.float32)
    anchors = np.asarray(anchors, dtype=np.int64)
    if anchors.size < 2:
        raise ImuReconstructionError("fewer than two distinct logged local-position samples")
    avg = f32(_DOWNSAMPLER_DT_AVG_INIT_S)
    for d in dts[:anchors[0] + 1]:  # the running average over the samples before the first step
        avg = f32(0.9) * avg + f32(0.1) * d
    is_anchor = np.zeros(dts.shape[0], dtype=bool)
    is_anchor[anchors] = True
    steps = [int(anchors[0])]
    hits = 0
    n_req, dt_max, dt_min = 1, f32(0.0), f32(0.0)
    count, acc = 0, f32(0.0)

    def reset() -> tuple[int, np.float32, np.float32]:
        n = max(_roundf(target / avg), 1)
        return n, f32(n) * avg, max(avg * f32(n - 1), avg * f32(0.5))

    n_req, dt_max, dt_min = reset()
    for v in range(int(anchors[0]) + 1, int(anchors[-1]) + 1):
        d = dts[v]
        avg = f32(0.9) * avg + f32(0.1) * d
        acc = f32(acc + d)
        count += 1
        closes = (count >= n_req and acc > dt_min) or acc > dt_max
        if is_anchor[v]:
            hits += bool(closes)
            closes = True
        if closes:
            steps.append(v)
            count, acc = 0, f32(0.0)
            n_req, dt_max, dt_min = reset()
    return np.asarray(steps, dtype=np.int64), hits / float(anchors.size - 1)


#: How EKF2 forms ``vehicle_local_position.az`` from the IMU samples, as found in the logs: up to
#: v1.15 from the newest sample of the step (the output predictor's last delta velocity), in v1.17
#: as the mean over the step's samples (its delta velocity over its dt); the rebuild takes the one
#: that reproduces the logged ``az`` (v1.17 HITL: median |diff| 0.0140 newest, 0.0005 mean).
AZ_FORMULAS = {"newest": "newest IMU sample of the EKF step", "step_mean": "mean over the EKF step's IMU samples"}


def _step_accels(az_imu: np.ndarray, vidx: np.ndarray, dts: np.ndarray, step_v: np.ndarray) -> dict[str, np.ndarray]:
    """Each step's ``az`` by every formula of :data:`AZ_FORMULAS` (NaN where its samples were dropped)."""
    n = int(vidx[-1]) + 1
    newest = np.full(n, np.nan)
    newest[vidx] = az_imu
    weighted = np.zeros(n)
    weight = np.zeros(n)
    weighted[vidx] = az_imu * dts[vidx]
    weight[vidx] = dts[vidx]
    cum_a = np.concatenate([[0.0], np.cumsum(weighted)])
    cum_w = np.concatenate([[0.0], np.cumsum(weight)])
    first = int(step_v[1] - step_v[0]) if step_v.size > 1 else 1
    prev = np.concatenate([[max(int(step_v[0]) - first, -1)], step_v[:-1]])
    dw = cum_w[step_v + 1] - cum_w[prev + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(dw > 0, (cum_a[step_v + 1] - cum_a[prev + 1]) / dw, np.nan)
    return {"newest": newest[step_v], "step_mean": mean}


def _running_median(x: np.ndarray, window: int) -> np.ndarray:
    """Centred running median over ``window`` samples (odd; shorter at the ends)."""
    half = window // 2
    return np.array([np.median(x[max(0, k - half):k + half + 1]) for k in range(x.shape[0])])


def _unwrapped_quats(q: np.ndarray) -> np.ndarray:
    """Flip quaternions onto the hemisphere of their predecessor (``q`` and ``-q`` are the same)."""
    out = q.copy()
    for k in range(1, out.shape[0]):
        if float(np.dot(out[k], out[k - 1])) < 0.0:
            out[k] = -out[k]
    return out


def velocity_between_anchors(t_s: np.ndarray, velocity_integral_m_s: np.ndarray, t_anchor_s: np.ndarray,
                             v_anchor_m_s: np.ndarray) -> np.ndarray:
    """A velocity at every step from its logged samples and the integrated acceleration.

    Linear interpolation between the logged samples plus what the integrated acceleration
    (``velocity_integral_m_s``, at the steps) adds beyond its own linear interpolation: the result
    passes through every logged sample and follows the acceleration in between.
    """
    t = np.asarray(t_s, dtype=np.float64)
    integral = np.asarray(velocity_integral_m_s, dtype=np.float64)
    at_anchor = np.interp(t_anchor_s, t, integral)
    return np.interp(t, t_anchor_s, v_anchor_m_s) + integral - np.interp(t, t_anchor_s, at_anchor)


def quats_at(t_src_s: np.ndarray, q_wxyz: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Quaternions (w, x, y, z) interpolated to ``t_s``: component-wise between neighbours put on
    one hemisphere, then normalised (held at the ends)."""
    q = _unwrapped_quats(np.asarray(q_wxyz, dtype=np.float64))
    out = np.stack([np.interp(t_s, t_src_s, q[:, i]) for i in range(4)], axis=-1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _virtual_imu_index(t_imu_s: np.ndarray, imu_dt_s: float) -> np.ndarray:
    """IMU sample number of each logged IMU sample, counting the ones the logger dropped."""
    steps = np.maximum(np.rint(np.diff(t_imu_s) / imu_dt_s), 1).astype(np.int64)
    return np.concatenate([[0], np.cumsum(steps)])


def step_rate_hz(t_s: np.ndarray) -> float:
    """Mean rate of a stream of steps, Hz: 1 / mean interval, leaving out gaps over 3 median intervals
    (a median alone says 83 Hz for PX4's alternating 8 / 12 ms steps)."""
    dt = np.diff(np.asarray(t_s, dtype=np.float64))
    dt = dt[dt > 0]
    if not dt.size:
        return 0.0
    dt = dt[dt <= 3.0 * np.median(dt)]
    return float(1.0 / np.mean(dt))


def _virtual_dt(t_imu_s: np.ndarray, vidx: np.ndarray, imu_dt_s: float,
                integral_dt_s: np.ndarray | None) -> np.ndarray:
    """Integration time of every IMU sample (numbered by ``vidx``, dropped ones included).

    A logged sample has its own ``integral_dt_s`` (without it, its share of the timestamp gap
    before it); the samples the logger dropped share what their gap leaves.
    """
    gap = np.diff(t_imu_s)
    span = np.diff(vidx)
    dts = np.full(int(vidx[-1]) + 1, imu_dt_s)
    dts[1:] = np.repeat(gap / span, span)  # every sample of a gap: its even share
    if integral_dt_s is not None:
        own = np.asarray(integral_dt_s, dtype=np.float64)
        dts[vidx] = own
        for g in np.flatnonzero(span > 1):  # samples vidx[g]+1 .. vidx[g+1]-1 were dropped
            m = int(span[g] - 1)
            dts[vidx[g] + 1:vidx[g + 1]] = max(float(gap[g]) - float(own[g + 1]), 0.0) / m
    return dts


def imu_accel_steps(*, imu_t_s: np.ndarray, accel_body_m_s2: np.ndarray, att_t_s: np.ndarray, att_q_wxyz: np.ndarray,
                    bias_t_s: np.ndarray | None, accel_bias_m_s2: np.ndarray | None, lpos_sample_t_s: np.ndarray,
                    lpos_az_m_s2: np.ndarray, ekf2_predict_us: float,
                    imu_integral_dt_s: np.ndarray | None = None) -> ImuAccelSteps:
    """Rebuild ``vehicle_local_position.az`` at every EKF step (see the module docstring).

    Parameters
    ----------
    imu_t_s : ndarray, shape (n,)
        ``sensor_combined.timestamp``, s, increasing.
    accel_body_m_s2 : ndarray, shape (n, 3)
        ``sensor_combined.accelerometer_m_s2`` (body FRD specific force), m/s^2.
    att_t_s, att_q_wxyz : ndarray, shapes (m,), (m, 4)
        ``vehicle_attitude`` sample times (s) and quaternions (w, x, y, z; body to NED).
    bias_t_s, accel_bias_m_s2 : ndarray or None, shapes (k,), (k, 3)
        ``estimator_sensor_bias`` sample times (s) and accelerometer biases (m/s^2). None (a log
        without that topic): the vertical bias is taken from the offsets of the logged ``az``
        from the rebuilt one at the anchors (running median, up to :data:`ACCEL_BIAS_MAX_M_S2`).
    lpos_sample_t_s, lpos_az_m_s2 : ndarray
        The logged local positions' ``timestamp_sample`` (s) and ``az`` (m/s^2).
    ekf2_predict_us : float
        EKF2_PREDICT_US, us (PX4's default 10000).
    imu_integral_dt_s : ndarray, shape (n,), optional
        ``sensor_combined.gyro_integral_dt`` (s), what PX4's down-sampler averages; default the
        timestamp differences.

    Raises
    ------
    ImuReconstructionError
        When the log cannot locate the EKF steps on the IMU stream or the rebuilt ``az`` does
        not reproduce the logged one.
    """
    t_imu = np.asarray(imu_t_s, dtype=np.float64)
    if t_imu.shape[0] < 10 or np.any(np.diff(t_imu) <= 0):
        raise ImuReconstructionError("sensor_combined has fewer than 10 samples or non-increasing timestamps")
    imu_dt = float(np.median(np.diff(t_imu)))
    vidx = _virtual_imu_index(t_imu, imu_dt)
    # anchors: the logged local positions, each stamped with the time of the IMU sample it came from
    t_lp = np.asarray(lpos_sample_t_s, dtype=np.float64)
    lp_az = np.asarray(lpos_az_m_s2, dtype=np.float64)
    keep = np.isfinite(t_lp) & (t_lp >= t_imu[0]) & (t_lp <= t_imu[-1])
    t_lp, lp_az = t_lp[keep], lp_az[keep]
    j = np.clip(np.searchsorted(t_imu, t_lp), 0, t_imu.shape[0] - 1)
    jm = np.clip(j - 1, 0, None)
    j = np.where(np.abs(t_imu[jm] - t_lp) < np.abs(t_imu[j] - t_lp), jm, j)
    on_imu = np.abs(t_imu[j] - t_lp) < 1e-6
    share = float(np.mean(on_imu)) if t_lp.size else 0.0
    if on_imu.sum() < ANCHORS_MIN or share < ANCHOR_SHARE_MIN:
        raise ImuReconstructionError(f"{int(on_imu.sum())} local-position samples ({share:.0%}) sit on a logged IMU "
                                     f"sample (need {ANCHORS_MIN} and {ANCHOR_SHARE_MIN:.0%}): the EKF steps cannot "
                                     "be located")
    # IMU sample number of every anchor (also of those whose IMU sample the logger dropped)
    v_lp = vidx[j] + np.rint((t_lp - t_imu[j]) / imu_dt).astype(np.int64)
    v_lp, first = np.unique(v_lp, return_index=True)
    t_lp, lp_az = t_lp[first], lp_az[first]
    dts = _virtual_dt(t_imu, vidx, imu_dt, imu_integral_dt_s)
    step_v, hit_share = ekf_step_samples(dts, v_lp, ekf2_predict_us)
    if hit_share < STEP_MODEL_SHARE_MIN:
        raise ImuReconstructionError(f"PX4's IMU down-sampler model closes a step at only {hit_share:.0%} of the logged "
                                     f"local-position samples (need {STEP_MODEL_SHARE_MIN:.0%}; EKF2_PREDICT_US "
                                     f"{ekf2_predict_us:.0f} us, IMU at {1.0 / imu_dt:.0f} Hz)")
    # specific force -> NED acceleration at every logged IMU sample
    q_imu = quats_at(att_t_s, att_q_wxyz, t_imu)
    f = np.asarray(accel_body_m_s2, dtype=np.float64)
    if bias_t_s is not None and accel_bias_m_s2 is not None and len(bias_t_s):
        f = f - np.stack([np.interp(t_imu, bias_t_s, accel_bias_m_s2[:, i]) for i in range(3)], axis=1)
    r = quat_to_rotation_matrix(q_imu)
    az_imu = np.einsum("kj,kj->k", r[:, 2, :], f) + _PX4_ONE_G_M_S2
    pos_of_vidx = {int(v): k for k, v in enumerate(vidx)}
    at_anchor = np.searchsorted(step_v, v_lp)  # every anchor closes a step
    candidates = _step_accels(az_imu, vidx, dts, step_v)
    fits = {}
    for name, series in candidates.items():
        res = lp_az - series[at_anchor]
        good = np.isfinite(res)
        fits[name] = (float(np.median(np.abs(res[good] - np.median(res[good])))) if good.sum() >= ANCHORS_MIN
                      else np.inf, res, good)
    formula = min(fits, key=lambda name: fits[name][0])
    _, residual, matched = fits[formula]
    residual = residual[matched]
    check = float(np.median(np.abs(residual)))
    bias_from_anchors = bias_t_s is None or accel_bias_m_s2 is None or not len(bias_t_s)
    if bias_from_anchors and abs(float(np.median(residual))) <= ACCEL_BIAS_MAX_M_S2:
        # no logged accelerometer bias: its vertical part is the slowly varying offset of the
        # logged az from the rebuilt one at the anchors (a running median over them)
        offset = _running_median(residual, ANCHOR_OFFSET_WINDOW)
        az_imu = az_imu + np.interp(t_imu, t_lp[matched], offset)
        check = float(np.median(np.abs(residual - offset)))
        candidates = _step_accels(az_imu, vidx, dts, step_v)
    if not check <= ANCHOR_CHECK_MAX_M_S2:
        raise ImuReconstructionError(f"the rebuilt az differs from the logged az by {check:.3f} m/s^2 (median) at the "
                                     f"logged samples (limit {ANCHOR_CHECK_MAX_M_S2}; best of: "
                                     f"{', '.join(AZ_FORMULAS.values())}): not EKF2's formula/IMU here")
    az_step = candidates[formula]
    # the EKF steps; an anchor keeps its logged time and az (also when the logger dropped its IMU
    # samples), another step whose IMU samples were dropped has no az (its time is kept apart)
    anchor_of_v = {int(v): n for n, v in enumerate(v_lp)}
    t_out: list[float] = []
    az_out: list[float] = []
    t_blind: list[float] = []
    for i, v in enumerate(step_v):
        n = anchor_of_v.get(int(v))
        k = pos_of_vidx.get(int(v))
        if n is not None:
            t_out.append(float(t_lp[n]))
            az_out.append(float(lp_az[n]))
        elif k is not None and np.isfinite(az_step[i]):
            t_out.append(float(t_imu[k]))
            az_out.append(float(az_step[i]))
        else:
            t_blind.append(float(np.interp(v, vidx, t_imu)))
    stride = int(np.median(np.diff(step_v))) if step_v.size > 1 else 1
    # vz as EKF2's output predictor integrates it: every logged IMU sample's az over its dt
    dv = np.concatenate([[0.0], np.cumsum(az_imu[1:] * np.diff(t_imu))])
    vz_integral = np.interp(np.asarray(t_out), t_imu, dv)
    return ImuAccelSteps(t_s=np.asarray(t_out), accel_z_ned_m_s2=np.asarray(az_out), imu_steps_per_ekf_step=stride,
                         imu_rate_hz=1.0 / imu_dt, anchors=int(v_lp.size), anchors_on_logged_imu=int(matched.sum()),
                         anchor_median_abs_diff_m_s2=check, dropped_imu_samples=int(vidx[-1] + 1 - t_imu.shape[0]),
                         step_model_hit_share=hit_share, unseen_step_t_s=np.asarray(t_blind),
                         vz_integral_m_s=vz_integral, az_formula=formula)
