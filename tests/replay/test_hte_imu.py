"""The IMU reconstruction of PX4's ``vehicle_local_position.az`` at EKF rate (synthetic streams).

A vibrating vehicle whose accelerometer alternates sign from one IMU sample to the next is the
case that matters: the EKF steps must land on exactly the IMU samples PX4's EKF used (the
logged local positions' ``timestamp_sample`` fixes that phase), else the rebuilt ``az`` is biased.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.frames import euler_to_quat, quat_to_rotation_matrix
from companion.replay.hte_imu import ImuReconstructionError, imu_accel_steps

G = 9.80665
IMU_DT_S = 0.005  # 200 Hz IMU, EKF2_PREDICT_US 10 ms -> one EKF step every 2 IMU samples
LOG_EVERY = 20  # local position logged every 20 IMU samples (10 Hz)


def _stream(n: int = 2000, seed: int = 7):
    rng = np.random.default_rng(seed)
    t = 100.0 + IMU_DT_S * np.arange(n)
    vib = 6.0 * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # +-6 m/s^2, alternating each sample
    az_true = vib + 0.3 * np.sin(2 * np.pi * 0.5 * (t - t[0])) + rng.normal(0.0, 0.2, n)
    roll, pitch, yaw = 0.15 * np.sin(t), 0.1 * np.cos(0.7 * t), 0.3 + 0.0 * t
    q = euler_to_quat(roll, pitch, yaw)
    r = quat_to_rotation_matrix(q)
    bias = np.array([0.05, -0.03, 0.2])
    a_ned = np.stack([0.1 * np.ones(n), -0.2 * np.ones(n), az_true], axis=1)
    f_ned = a_ned - np.array([0.0, 0.0, G])
    f_body = np.einsum("kji,kj->ki", r, f_ned) + bias  # R^T (a - g) + bias
    anchors = np.arange(0, n, LOG_EVERY)
    return t, f_body, q, bias, az_true, anchors


def _run(t, f_body, q, bias, lp_t, lp_az):
    return imu_accel_steps(imu_t_s=t, accel_body_m_s2=f_body, att_t_s=t, att_q_wxyz=q, bias_t_s=t[[0, -1]],
                           accel_bias_m_s2=np.stack([bias, bias]), lpos_sample_t_s=lp_t, lpos_az_m_s2=lp_az,
                           ekf2_predict_us=10000)


def test_steps_land_on_the_ekf_imu_samples():
    # GIVEN: a 200 Hz vibrating IMU stream, the local position logged at 10 Hz on even samples
    t, f, q, bias, az_true, anchors = _stream()
    # WHEN: az is rebuilt at EKF rate
    steps = _run(t, f, q, bias, t[anchors], az_true[anchors])
    # THEN: one step every 2 IMU samples, on the anchors' phase, with the true NED az
    assert steps.imu_steps_per_ekf_step == 2
    assert steps.rate_hz == pytest.approx(100.0, rel=1e-6)
    idx = np.rint((steps.t_s - t[0]) / IMU_DT_S).astype(int)
    np.testing.assert_array_equal(idx, np.arange(0, anchors[-1] + 1, 2))
    np.testing.assert_allclose(steps.accel_z_ned_m_s2, az_true[idx], atol=1e-9)
    assert steps.anchor_median_abs_diff_m_s2 < 1e-9 and steps.dropped_imu_samples == 0


def test_dropped_imu_samples_keep_the_phase():
    # GIVEN: the logger dropped some IMU samples (one of them an anchor's)
    t, f, q, bias, az_true, anchors = _stream()
    dropped = np.array([41, 86, 87, 300, 555])  # 300 is an anchor
    keep = np.setdiff1d(np.arange(t.size), dropped)
    # WHEN: az is rebuilt from what was logged
    steps = _run(t[keep], f[keep], q[keep], bias, t[anchors], az_true[anchors])
    # THEN: the steps stay on even samples, the dropped anchor keeps its logged az, other dropped steps are skipped
    idx = np.rint((steps.t_s - t[0]) / IMU_DT_S).astype(int)
    expected = np.setdiff1d(np.arange(0, anchors[-1] + 1, 2), [86])
    np.testing.assert_array_equal(idx, expected)
    np.testing.assert_allclose(steps.accel_z_ned_m_s2, az_true[idx], atol=1e-9)
    assert steps.dropped_imu_samples == dropped.size and steps.anchors_on_logged_imu == anchors.size - 1


def test_the_wrong_phase_would_bias_the_acceleration():
    # GIVEN: the same stream WHEN the odd samples are taken instead (what a guessed grid may do)
    t, f, q, bias, az_true, anchors = _stream()
    steps = _run(t, f, q, bias, t[anchors], az_true[anchors])
    # THEN: the difference is the vibration amplitude: why the anchors' phase is used
    assert abs(np.mean(az_true[1::2]) - np.mean(steps.accel_z_ned_m_s2)) > 10.0


def test_a_logged_az_from_another_formula_is_refused():
    # GIVEN: logged az that the IMU stream does not reproduce (another IMU or another formula)
    t, f, q, bias, az_true, anchors = _stream()
    # WHEN/THEN: the reconstruction is refused with the measured mismatch
    with pytest.raises(ImuReconstructionError, match="differs from the logged az by 1.000"):
        _run(t, f, q, bias, t[anchors], az_true[anchors] + 1.0)


def test_sample_times_off_the_imu_stream_are_refused():
    # GIVEN: local-position sample times that are not IMU sample times
    t, f, q, bias, az_true, anchors = _stream()
    # WHEN/THEN: the EKF steps cannot be located
    with pytest.raises(ImuReconstructionError, match="cannot be located"):
        _run(t, f, q, bias, t[anchors] + 0.0021, az_true[anchors])


# --- PX4's IMU down-sampler (where the EKF steps fall) ----------------------------------------

def _px4_like_steps(dts_s, n_steps_max=10**9):
    """The steps the model closes on its own from sample 0 (an anchor at 0 and one at the end)."""
    from companion.replay.hte_imu import ekf_step_samples

    steps, share = ekf_step_samples(dts_s, np.array([0, dts_s.size - 1]), 10000)
    return steps, share


def test_downsampler_model_steps_every_two_samples_at_200_hz():
    # GIVEN: a 200 Hz IMU (5 ms) and EKF2_PREDICT_US 10 ms
    dts = np.full(401, 0.005)
    # WHEN: the EKF steps are modelled THEN every second sample closes a step
    steps, _ = _px4_like_steps(dts)
    assert np.all(np.diff(steps)[:-1] == 2)


def test_downsampler_model_follows_a_jittering_250_hz_imu():
    # GIVEN: a 250 Hz IMU whose timing jitters around 4 ms (a 10 ms target is 2.5 samples)
    rng = np.random.default_rng(3)
    dts = 0.004 + rng.uniform(-8e-6, 8e-6, 5001)
    # WHEN: the EKF steps are modelled
    steps, _ = _px4_like_steps(dts)
    gaps = np.diff(steps)[:-1]
    # THEN: steps of 2 and 3 samples both occur (N = roundf(10 ms / running mean dt) flips with
    # the jitter) and the mean rate stays near PX4's 100 Hz target (8 ms and 12 ms steps)
    assert set(np.unique(gaps)) == {2, 3}
    assert 80.0 <= 1.0 / (np.mean(gaps) * 0.004) <= 125.0


def test_anchors_the_model_cannot_reach_are_refused():
    # GIVEN: the 200 Hz stream, its local position logged on odd samples 3 apart (not EKF steps of 2)
    t, f, q, bias, az_true, anchors = _stream()
    odd = np.arange(1, t.size, 21)
    # WHEN/THEN: the reconstruction is refused, naming the down-sampler model
    with pytest.raises(ImuReconstructionError, match="down-sampler model closes a step at only"):
        _run(t, f, q, bias, t[odd], az_true[odd])


def test_a_missing_accelerometer_bias_is_taken_from_the_anchors():
    # GIVEN: the stream with a 0.2 m/s^2 vertical bias in the body accelerometer and no logged bias
    t, f, q, bias, az_true, anchors = _stream()
    # WHEN: az is rebuilt without the bias topic
    steps = imu_accel_steps(imu_t_s=t, accel_body_m_s2=f, att_t_s=t, att_q_wxyz=q, bias_t_s=None, accel_bias_m_s2=None,
                            lpos_sample_t_s=t[anchors], lpos_az_m_s2=az_true[anchors], ekf2_predict_us=10000)
    # THEN: the offset of the logged az at the anchors removes it between them too
    idx = np.rint((steps.t_s - t[0]) / IMU_DT_S).astype(int)
    assert np.max(np.abs(steps.accel_z_ned_m_s2 - az_true[idx])) < 0.02


def test_vz_follows_the_integrated_acceleration_between_logged_samples():
    from companion.replay.hte_imu import velocity_between_anchors

    # GIVEN: a vertical velocity with a fast 0.1 s pulse between two 10 Hz logged samples, and the
    # integral of its acceleration (what the full-rate IMU gives) at 100 Hz steps
    t = np.arange(0.0, 1.0001, 0.01)
    vz = 0.5 * np.exp(-((t - 0.55) / 0.03) ** 2)
    integral = vz - vz[0] + 3.0  # any offset: only its changes count
    t_logged = np.arange(0.0, 1.0001, 0.1)
    v_logged = np.interp(t_logged, t, vz)
    # WHEN: vz is rebuilt at the steps
    rebuilt = velocity_between_anchors(t, integral, t_logged, v_logged)
    # THEN: it passes through the logged samples and follows the pulse they miss
    np.testing.assert_allclose(np.interp(t_logged, t, rebuilt), v_logged, atol=1e-12)
    assert np.max(np.abs(rebuilt - vz)) < 1e-9
    assert np.max(np.abs(np.interp(t, t_logged, v_logged) - vz)) > 0.3  # linear interpolation misses it


def test_az_formed_as_the_step_mean_is_recognised_on_a_vibrating_vehicle():
    # GIVEN: the vibrating 200 Hz stream (+-6 m/s^2 alternating each sample) logged by a firmware
    # that publishes az as the mean over each 2-sample EKF step (PX4 v1.17), not its newest sample
    t, f, q, bias, az_true, anchors = _stream()
    step_mean = 0.5 * (az_true + np.roll(az_true, 1))
    # WHEN: az is rebuilt
    steps = _run(t, f, q, bias, t[anchors], step_mean[anchors])
    # THEN: the step mean is found and reproduced at every step (the vibration averages out);
    # the newest-sample formula would be 6 m/s^2 off
    assert steps.az_formula == "step_mean"
    idx = np.rint((steps.t_s - t[0]) / IMU_DT_S).astype(int)
    np.testing.assert_allclose(steps.accel_z_ned_m_s2[1:], step_mean[idx[1:]], atol=1e-9)
    assert np.median(np.abs(az_true[idx] - step_mean[idx])) > 5.0


def test_az_formed_from_the_newest_sample_is_recognised():
    # GIVEN: the same stream logged with az from the newest IMU sample of each step (PX4 v1.15)
    t, f, q, bias, az_true, anchors = _stream()
    # WHEN/THEN: that formula is found
    assert _run(t, f, q, bias, t[anchors], az_true[anchors]).az_formula == "newest"
