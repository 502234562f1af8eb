"""Backstepping position loop: the paper's law as the regulator case, convergence, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mavkit.config import ConfigError, from_mapping
from companion.control.baseline import BacksteppingPositionController, BaselineParams, PaperState, Reference

M, G = 1.2, 9.81


@given(
    st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    st.tuples(*[st.floats(-0.5, 0.5)] * 3),
)
def test_regulator_case_is_the_papers_law(pos, vel):
    # GIVEN the default gains (kp = kd = 1), a zero reference and zero yaw
    ctl = BacksteppingPositionController(BaselineParams(max_tilt_rad=1.2), mass_kg=M, gravity_m_s2=G)
    cmd = ctl.step(PaperState(pos, vel, 0.0, 0.0, 0.0), Reference((0.0, 0.0, 0.0)))
    # THEN u1 = m (g - x11 - x12), phi* = (x9 + x10)/(g - x11 - x12), theta* = -(x7 + x8)/(g - x11 - x12)
    den = G - pos[2] - vel[2]
    assert cmd.u_bar_n == pytest.approx(M * den)
    assert cmd.roll_sp_rad == pytest.approx((pos[1] + vel[1]) / den)
    assert cmd.pitch_sp_rad == pytest.approx(-(pos[0] + vel[0]) / den)
    assert cmd.yaw_sp_rad == 0.0


def simulate(ctl: BacksteppingPositionController, ref: Reference, x0, v0, yaw, steps=3000, dt=0.01):
    """Point mass with the corrected translational dynamics; attitude follows the setpoint at once."""
    x, v = np.array(x0, float), np.array(v0, float)
    for _ in range(steps):
        cmd = ctl.step(PaperState(tuple(x), tuple(v), 0.0, 0.0, yaw), ref)
        phi, th, psi = cmd.roll_sp_rad, cmd.pitch_sp_rad, yaw
        u1 = cmd.u_bar_n / (math.cos(phi) * math.cos(th))
        a = (u1 / M) * np.array([
            math.cos(phi) * math.sin(th) * math.cos(psi) + math.sin(phi) * math.sin(psi),
            math.cos(phi) * math.sin(th) * math.sin(psi) - math.sin(phi) * math.cos(psi),
            math.cos(phi) * math.cos(th),
        ]) - np.array([0.0, 0.0, G])
        v = v + a * dt
        x = x + v * dt
    return x, v


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.0])
@pytest.mark.parametrize("gains", [(1.0, 1.0), (4.0, 3.0)])
def test_closed_loop_converges_to_reference(yaw, gains):
    # GIVEN a double integrator with the corrected dynamics, a yaw and a reference 1 m away on each axis
    kp, kd = gains
    ctl = BacksteppingPositionController(BaselineParams(kp_z_1_s2=kp, kd_z_1_s=kd, kp_xy_1_s2=kp, kd_xy_1_s=kd))
    ref = Reference((1.0, 1.0, 1.0), yaw_rad=yaw)
    # WHEN flown for 30 s
    x, v = simulate(ctl, ref, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), yaw)
    # THEN it sits on the reference
    assert np.allclose(x, [1.0, 1.0, 1.0], atol=2e-3)
    assert np.allclose(v, 0.0, atol=2e-3)


def test_tracks_a_moving_reference_with_feedforward():
    # GIVEN a reference moving at constant velocity with matching feed-forward
    ctl = BacksteppingPositionController()
    x = np.array([0.0, 0.0, 1.0])
    v = np.array([0.5, 0.0, 0.2])
    t = 0.0
    for _ in range(500):
        ref = Reference((0.5 * t, 0.0, 1.0 + 0.2 * t), (0.5, 0.0, 0.2), yaw_rad=0.0)
        cmd = ctl.step(PaperState(tuple(x), tuple(v), 0.0, 0.0, 0.0), ref)
        # small-angle plant, exactly the model the law inverts
        a = np.array([cmd.u_bar_n / M * cmd.pitch_sp_rad, -cmd.u_bar_n / M * cmd.roll_sp_rad, cmd.u_bar_n / M - G])
        v = v + a * 0.01
        x = x + v * 0.01
        t += 0.01
    # THEN the error stays at zero (starting on the trajectory)
    assert np.allclose(x, [0.5 * t, 0.0, 1.0 + 0.2 * t], atol=1e-3)


@given(
    st.tuples(*[st.floats(-500.0, 500.0)] * 3),
    st.tuples(*[st.floats(-50.0, 50.0)] * 3),
    st.floats(-math.pi, math.pi),
    st.tuples(*[st.floats(-20.0, 20.0)] * 3),
)
def test_limits_hold_for_any_state(pos, vel, yaw, acc):
    # GIVEN any state and reference acceleration
    p = BaselineParams()
    ctl = BacksteppingPositionController(p)
    cmd = ctl.step(PaperState(pos, vel, 0.0, 0.0, yaw), Reference((0.0, 0.0, 1.0), accel_m_s2=acc))
    # THEN the tilt norm and u_bar/m stay within the limits, and the thrust axis tilt too
    assert math.hypot(cmd.roll_sp_rad, cmd.pitch_sp_rad) <= p.max_tilt_rad + 1e-12
    assert math.acos(math.cos(cmd.roll_sp_rad) * math.cos(cmd.pitch_sp_rad)) <= p.max_tilt_rad + 1e-12
    assert p.min_accel_up_m_s2 * M - 1e-9 <= cmd.u_bar_n <= p.max_accel_up_m_s2 * M + 1e-9
    assert all(math.isfinite(v) for v in (cmd.u_bar_n, cmd.roll_sp_rad, cmd.pitch_sp_rad))


def test_limit_flags():
    # GIVEN a state far below and beside the reference WHEN stepped THEN both limits are reported active
    cmd = BacksteppingPositionController().step(PaperState((50.0, 0.0, -50.0), (0.0, 0.0, 0.0), 0.0, 0.0, 0.0),
                                                Reference((0.0, 0.0, 0.0)))
    assert cmd.tilt_limited and cmd.accel_limited
    # AND the tilt points back towards the reference (-x needs negative paper pitch)
    assert cmd.pitch_sp_rad < 0.0


def test_z_channel_description():
    # GIVEN the default controller WHEN its z channel is described
    zc = BacksteppingPositionController(mass_kg=1.5).z_channel()
    a, b, c, d = zc.controller_matrices()
    # THEN it is a static gain m [kp, kd] on [e_z, e_vz] with the paper's poles (s^2 + s + 1)
    assert a.shape == (0, 0) and b.shape == (0, 2) and c.shape == (1, 0)
    assert np.array_equal(d, [[1.5, 1.5]])
    assert np.allclose(sorted(zc.closed_loop_poles().imag), [-math.sqrt(3) / 2, math.sqrt(3) / 2])


@pytest.mark.parametrize(
    ("mapping", "match"),
    [
        ({"kp_z_1_s2": 0.0}, "kp_z_1_s2"),
        ({"max_tilt_rad": 2.0}, "max_tilt_rad"),
        ({"min_accel_up_m_s2": 30.0}, "min_accel_up_m_s2"),
        ({"kp_z": 1.0}, "unknown key"),
    ],
)
def test_bad_parameters_are_refused(mapping, match):
    # GIVEN an invalid parameter table WHEN loaded THEN a ConfigError names the problem
    with pytest.raises(ConfigError, match=match):
        from_mapping(BaselineParams, mapping)


def test_bad_mass_is_refused():
    with pytest.raises(ValueError, match="mass_kg"):
        BacksteppingPositionController(mass_kg=-1.0)
