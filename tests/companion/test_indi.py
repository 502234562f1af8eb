"""Vertical INDI: synchronised filters, thrust noise on the stub's calibrated noise, parameter checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavkit.config import ConfigError, from_mapping
from companion.control.compensators import StepInput
from companion.control.indi import IndiCompensator, IndiParams

M, G, TAU_MOTOR = 1.2, 9.81, 0.03


def step_input(t_s: float, dt_s: float, az: float, u_applied: float, *, first: bool = False) -> StepInput:
    return StepInput(time_s=t_s, dt_s=dt_s, z_m=1.0, vz_m_s=0.0, az_m_s2=az, speed_xy_m_s=0.0,
                     u_applied_n=u_applied, thrust_up_norm=0.5, e_z_m=0.0, e_vz_m_s=0.0, active=True, first=first)


def test_synchronised_filters_cancel_a_constant_disturbance_while_the_thrust_moves():
    # GIVEN an INDI on the IMU acceleration of a vehicle whose motors lag the command as the model
    # says (first order, 30 ms), a constant disturbance of -4.9 N (a 0.5 kg box) and a commanded
    # force that steps by +-3 N every 0.3 s, sampled with a jittered interval (5-15 ms)
    indi = IndiCompensator(IndiParams(accel_source="imu", filter_cutoff_hz=5.0), mass_kg=M, gravity_m_s2=G,
                           motor_time_constant_s=TAU_MOTOR)
    rng = np.random.default_rng(3)
    d = -4.9
    f_motor = M * G - d  # the vehicle already hovers against d when the filters start
    u_cmd = f_motor
    t = 0.0
    indi.update(step_input(t, 0.01, 0.0, u_cmd, first=True))
    est, times = [], []
    for k in range(1, 600):
        dt = float(rng.uniform(0.005, 0.015))
        t += dt
        f_motor += (1.0 - math.exp(-dt / TAU_MOTOR)) * (u_cmd - f_motor)
        az = (f_motor + d - M * G) / M
        est.append(indi.update(step_input(t, dt, az, u_cmd)).d_hat_n)
        times.append(t)
        if k % 30 == 0:
            u_cmd = M * G - d + (3.0 if (k // 30) % 2 else -3.0)
    # WHEN the estimate is read at every sample once the start-up transient (the filters start at
    # the no-disturbance hover) has decayed
    est, times = np.asarray(est), np.asarray(times)
    # THEN it equals the disturbance throughout, thrust steps included: they appear identically in
    # both filtered branches (the same H after the same motor model), so they cancel
    assert np.max(np.abs(est[times > 1.5] - d)) < 1e-6


def test_desynchronised_filters_would_not_cancel_the_thrust_steps():
    # GIVEN the same flight fed with a motor model that is wrong (no lag while the motors lag 30 ms)
    indi = IndiCompensator(IndiParams(accel_source="imu", filter_cutoff_hz=5.0), mass_kg=M, gravity_m_s2=G,
                           motor_time_constant_s=0.0)
    f_motor = u_cmd = M * G
    indi.update(step_input(0.0, 0.01, 0.0, u_cmd, first=True))
    est = []
    for k in range(1, 300):
        f_motor += (1.0 - math.exp(-0.01 / TAU_MOTOR)) * (u_cmd - f_motor)
        est.append(indi.update(step_input(0.01 * k, 0.01, (f_motor - M * G) / M, u_cmd)).d_hat_n)
        if k % 30 == 0:
            u_cmd = M * G + (3.0 if (k // 30) % 2 else -3.0)
    # THEN the estimate shows the thrust steps although there is no disturbance (why the model matters)
    assert np.max(np.abs(est)) > 0.3


def test_indi_hover_thrust_noise_is_within_two_percent_on_the_stub_default_noise():
    # GIVEN the indi mode hovering in-process on the stub's default (calibrated) sensor noise, seed 1
    from companion.control.pipeline import config_for_mode
    from companion.report import thrust_noise_pct
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    r = simulate_payload_hover(config_for_mode("indi"), StubParams(), 1, duration_s=7.0, t_grasp_s=None,
                               t_release_s=None)
    # WHEN the thrust's spread over the 2 s before t = 5 s is measured
    pct = thrust_noise_pct(r.t_s, r.thrust_norm, 5.0)
    # THEN it stays within the 2 % budget of the requirement and the vehicle did not crash
    assert not r.crashed
    assert pct <= 2.0


def test_indi_carries_the_box_without_crash():
    # GIVEN the indi mode on the calibrated noise WHEN the 0.5 kg box is grabbed at 5 s and released at 15 s
    from companion.control.pipeline import config_for_mode
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    r = simulate_payload_hover(config_for_mode("indi"), StubParams(), 1, duration_s=20.0)
    # THEN it never touches the ground and ends near the 1 m reference
    assert not r.crashed
    assert np.min(r.pos_m[r.t_s >= 5.0, 2]) > 0.5
    assert abs(r.pos_m[-1, 2] - 1.0) < 0.1


@pytest.mark.parametrize(
    ("mapping", "match"),
    [
        ({"filter_cutoff_hz": 0.0}, "filter_cutoff_hz"),
        ({"filter_cutoff_hz": 80.0}, "filter_cutoff_hz"),
        ({"d_hat_limit_n": -1.0}, "d_hat_limit_n"),
        ({"accel_source": "gps"}, "accel_source"),
        ({"cutoff": 3.0}, "unknown key"),
    ],
)
def test_bad_parameters_are_refused(mapping, match):
    # GIVEN / WHEN / THEN out-of-range or unknown parameters give a one-line error
    with pytest.raises(ConfigError, match=match):
        from_mapping(IndiParams, mapping)
