"""PX4's vertical acceleration at every EKF step, rebuilt from the logged IMU stream.

PX4's ``mc_hover_thrust_estimator`` runs on every ``vehicle_local_position`` publication, i.e.
at EKF2's filter rate (one step every ``N`` IMU samples, PX4's ``ImuDownSampler`` with
EKF2_PREDICT_US; ``N`` is read from the log, see :func:`_stride_from_anchors`), and reads ``az``. Flight controllers usually log the
local position at 10 Hz, ten times fewer samples than the module fused; on a vehicle with strong
vibration each logged ``az`` is an aliased snapshot and a replay on them drifts from PX4.

``sensor_combined`` is often logged at the full IMU rate. EKF2's output predictor forms ``az``
from the newest IMU sample of the step (bias-corrected specific force rotated to NED plus
gravity)::

    az = (R(q) (f_body - b_accel))_z + g

with ``f_body`` ``sensor_combined.accelerometer_m_s2``, ``b_accel``
``estimator_sensor_bias.accel_bias`` of the selected EKF instance and ``q`` the
``vehicle_attitude`` quaternion (interpolated to the IMU sample). :func:`imu_accel_steps`
rebuilds that ``az`` at every EKF step:

* the steps' IMU samples are located exactly: each logged local-position ``timestamp_sample``
  is the timestamp of the IMU sample it came from (an *anchor*); between two anchors the steps
  are every ``N``-th IMU sample after the first one. The phase matters: on a vibrating vehicle
  consecutive IMU samples alternate in sign, and the wrong phase biases the estimate;
* IMU samples the logger dropped are recognised from the timestamp gaps; a step on one of them
  is skipped (the replay then predicts over one longer step), except at an anchor, which keeps
  its logged ``az``;
* the rebuilt ``az`` is checked against the logged ``az`` at the anchors; a reconstruction that
  does not reproduce them (another IMU, another EKF instance, another firmware formula) is
  refused with the reason.

Everything here reads the log's inputs only, never PX4's ``hover_thrust_estimate``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.frames import quat_to_rotation_matrix

__all__ = ["ANCHOR_CHECK_MAX_M_S2", "ImuAccelSteps", "ImuReconstructionError", "imu_accel_steps"]

#: Largest median |rebuilt az - logged az| at the anchors for the reconstruction to be used, m/s^2.
ANCHOR_CHECK_MAX_M_S2 = 0.05
#: Smallest share of logged local-position samples that must sit on a logged IMU sample (else the
#: local positions' ``timestamp_sample`` is not an IMU time, or the IMU stream is not EKF2's).
ANCHOR_SHARE_MIN = 0.5
#: Smallest number of such samples (for a meaningful check of the rebuilt ``az``).
ANCHORS_MIN = 20
#: Share of anchor intervals that must be whole multiples of the inferred EKF step.
STRIDE_SHARE_MIN = 0.95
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
        ``N``: IMU samples per EKF step.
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

    @property
    def rate_hz(self) -> float:
        """Median rate of the rebuilt steps, Hz."""
        dt = np.diff(self.t_s)
        dt = dt[dt > 0]
        return float(1.0 / np.median(dt)) if dt.size else 0.0


def _stride_from_anchors(dv: np.ndarray, ekf2_predict_us: float, imu_dt_s: float) -> int:
    """IMU samples per EKF step, ``N``.

    PX4's ``ImuDownSampler`` sets ``N = max(roundf(EKF2_PREDICT_US / imu_dt), 1)`` with ``imu_dt``
    its running average (so ``10 ms / 4 ms`` may round either way). Every logged local position
    sits on an EKF step, so the IMU-sample intervals between them are multiples of ``N``: the
    parameter's ``N`` is taken when it divides (almost) all of them, else its neighbour that does
    (the larger first).
    """
    dv = dv[dv > 0]
    if dv.size == 0:
        raise ImuReconstructionError("fewer than two distinct logged local-position samples")
    target_s = min(max(float(ekf2_predict_us), 1000.0), 100000.0) * 1e-6
    n0 = max(int(np.floor(target_s / imu_dt_s + 0.5)), 1)
    for n in (n0, n0 + 1, n0 - 1):
        if n >= 1 and np.mean(dv % n == 0) >= STRIDE_SHARE_MIN:
            return n
    raise ImuReconstructionError(f"the logged local-position samples are not every {n0} (+-1) IMU samples "
                                 f"(EKF2_PREDICT_US {ekf2_predict_us:.0f} us, IMU at {1.0 / imu_dt_s:.0f} Hz)")


def _unwrapped_quats(q: np.ndarray) -> np.ndarray:
    """Flip quaternions onto the hemisphere of their predecessor (``q`` and ``-q`` are the same)."""
    out = q.copy()
    for k in range(1, out.shape[0]):
        if float(np.dot(out[k], out[k - 1])) < 0.0:
            out[k] = -out[k]
    return out


def _virtual_imu_index(t_imu_s: np.ndarray, imu_dt_s: float) -> np.ndarray:
    """IMU sample number of each logged IMU sample, counting the ones the logger dropped."""
    steps = np.maximum(np.rint(np.diff(t_imu_s) / imu_dt_s), 1).astype(np.int64)
    return np.concatenate([[0], np.cumsum(steps)])


def imu_accel_steps(*, imu_t_s: np.ndarray, accel_body_m_s2: np.ndarray, att_t_s: np.ndarray, att_q_wxyz: np.ndarray,
                    bias_t_s: np.ndarray | None, accel_bias_m_s2: np.ndarray | None, lpos_sample_t_s: np.ndarray,
                    lpos_az_m_s2: np.ndarray, ekf2_predict_us: float) -> ImuAccelSteps:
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
        ``estimator_sensor_bias`` sample times (s) and accelerometer biases (m/s^2); None: zero bias.
    lpos_sample_t_s, lpos_az_m_s2 : ndarray
        The logged local positions' ``timestamp_sample`` (s) and ``az`` (m/s^2).
    ekf2_predict_us : float
        EKF2_PREDICT_US, us (PX4's default 10000).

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
    stride = _stride_from_anchors(np.diff(v_lp), ekf2_predict_us, imu_dt)
    # specific force -> NED acceleration at every logged IMU sample
    q = _unwrapped_quats(np.asarray(att_q_wxyz, dtype=np.float64))
    q_imu = np.stack([np.interp(t_imu, att_t_s, q[:, i]) for i in range(4)], axis=1)
    f = np.asarray(accel_body_m_s2, dtype=np.float64)
    if bias_t_s is not None and accel_bias_m_s2 is not None and len(bias_t_s):
        f = f - np.stack([np.interp(t_imu, bias_t_s, accel_bias_m_s2[:, i]) for i in range(3)], axis=1)
    r = quat_to_rotation_matrix(q_imu)
    az_imu = np.einsum("kj,kj->k", r[:, 2, :], f) + _PX4_ONE_G_M_S2
    pos_of_vidx = {int(v): k for k, v in enumerate(vidx)}
    k_lp = np.array([pos_of_vidx.get(int(v), -1) for v in v_lp])
    matched = k_lp >= 0
    check = float(np.median(np.abs(az_imu[k_lp[matched]] - lp_az[matched])))
    if not check <= ANCHOR_CHECK_MAX_M_S2:
        raise ImuReconstructionError(f"the rebuilt az differs from the logged az by {check:.3f} m/s^2 (median) at the "
                                     f"logged samples (limit {ANCHOR_CHECK_MAX_M_S2}): not EKF2's formula/IMU here")
    # the EKF steps: each anchor, then every stride-th IMU sample after it up to the next anchor;
    # an anchor whose IMU sample the logger dropped keeps its logged az, another dropped step is skipped
    t_out: list[float] = []
    az_out: list[float] = []
    for n, v_a in enumerate(v_lp):
        t_out.append(float(t_lp[n]))
        az_out.append(float(lp_az[n]))
        v_end = int(v_lp[n + 1]) if n + 1 < v_lp.size else int(v_a) + 1
        for v in range(int(v_a) + stride, v_end, stride):
            k = pos_of_vidx.get(v)
            if k is not None:
                t_out.append(float(t_imu[k]))
                az_out.append(float(az_imu[k]))
    return ImuAccelSteps(t_s=np.asarray(t_out), accel_z_ned_m_s2=np.asarray(az_out), imu_steps_per_ekf_step=stride,
                         imu_rate_hz=1.0 / imu_dt, anchors=int(v_lp.size), anchors_on_logged_imu=int(matched.sum()),
                         anchor_median_abs_diff_m_s2=check, dropped_imu_samples=int(vidx[-1] + 1 - t_imu.shape[0]))
