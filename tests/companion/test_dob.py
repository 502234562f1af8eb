"""Conventional DOB: delay and low-pass Q, matrices vs transfer functions, estimates, noise figure."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest
import scipy.signal

from mavkit.config import ConfigError, from_mapping
from companion.control.dob import ConventionalDob, DobParams, nominal_plant_zoh

M, TS, G = 1.2, 0.01, 9.81
LOWPASS = [
    DobParams(),
    DobParams(q_kind="binomial", q_order=3, q_type=1, q_bandwidth_hz=2.0, q_nyquist_zeros=0),
    DobParams(q_kind="binomial", q_order=3, q_type=2, q_bandwidth_hz=1.5),
    DobParams(q_kind="butterworth", q_order=4, q_type=3, q_bandwidth_hz=1.0, q_nyquist_zeros=2),
]


def freq_points(n=60):
    # From 0.5 rad/s: below it, evaluating G_zoh's double pole at z = 1 loses digits.
    w = np.logspace(math.log10(0.5), math.log10(0.99 * math.pi / TS), n)
    return w, np.exp(1j * w * TS)


def response(abcd, z):
    """``C (z I - A)^-1 B + D`` of a SISO state space by a direct solve at each point of ``z``.

    (python-control's ``__call__`` on these 6-state realisations loses about 1e-6 relative near
    z = 1 with some slycot builds; a plain solve keeps 1e-10.)
    """
    a, b, c, d = (np.asarray(m, dtype=float) for m in abcd)
    eye = np.eye(a.shape[0])
    return np.array([complex((c @ np.linalg.solve(zi * eye - a, b))[0, 0] + d[0, 0]) for zi in np.atleast_1d(z)])


def plant_step(x, f_net_n):
    """Exact ZOH step of 1/(m s^2) with the net force held over the period."""
    a, b, _, _ = nominal_plant_zoh(M, TS)
    return a @ x + b[:, 0] * f_net_n


def test_delay_q_matrices_are_the_papers():
    # GIVEN the paper's DOB WHEN its matrices are read THEN Q = [0, 1, 1, 0] and D = (m/Ts^2)(1 - z^-1)^2
    dob = ConventionalDob(DobParams(q_kind="delay"), mass_kg=M, sample_time_s=TS)
    assert [float(m[0, 0]) for m in dob.q_filter()] == [0.0, 1.0, 1.0, 0.0]
    num, den = scipy.signal.ss2tf(*dob.plant_inverse())
    assert np.allclose(num[0], M / TS**2 * np.array([1.0, -2.0, 1.0]))
    assert np.allclose(den, [1.0, 0.0, 0.0])


def test_delay_q_recovers_constant_input_disturbance_in_two_steps():
    # GIVEN the exact ZOH plant, a constant applied force and a constant input disturbance of -4.9 N
    dob = ConventionalDob(DobParams(q_kind="delay", d_hat_min_n=-50, d_hat_max_n=50), mass_kg=M, sample_time_s=TS)
    x = np.array([1.0, 0.0])
    dob.reset(1.0, 0.0)
    u = M * G + 2.0
    d = -4.9
    est = [dob.update(1.0, M * G)]  # steady hover until now; from here on d acts and u is held
    for _ in range(6):
        x = plant_step(x, u - M * G + d)
        est.append(dob.update(float(x[0]), u))
    # THEN the estimate is 0 before and equals d two steps after the disturbance appeared
    assert est[0] == pytest.approx(0.0, abs=1e-9)
    assert abs(est[1] - d) > 0.5
    assert np.allclose(est[2:], d, atol=1e-6)


@pytest.mark.parametrize("params", LOWPASS, ids=lambda p: f"{p.q_kind}-n{p.q_order}-t{p.q_type}-r{p.q_nyquist_zeros}")
def test_lowpass_matrices_match_their_transfer_functions(params):
    # GIVEN a low-pass DOB and, independently, G_zoh = c2d(1/(m s^2)) from python-control
    dob = ConventionalDob(params, mass_kg=M, sample_time_s=TS)
    g = ct.c2d(ct.tf([1.0], [M, 0.0, 0.0]), TS, method="zoh")
    w, z = freq_points()
    qz = response(dob.q_filter(), z)
    # THEN D G_zoh = Q at every frequency (D is Q times the exact plant inverse)
    dg = response(dob.plant_inverse(), z) * np.array([complex(g(zi)) for zi in z])
    assert np.allclose(dg, qz, rtol=1e-6, atol=1e-9)
    # AND Q has unit DC gain, no direct term, and 1 - Q vanishes like w^q_type at DC
    aq, bq, cq, _ = dob.q_filter()
    assert float((cq @ np.linalg.solve(np.eye(aq.shape[0]) - aq, bq))[0, 0]) == pytest.approx(1.0, abs=1e-12)
    assert dob.q_filter()[3][0, 0] == 0.0
    wl = np.logspace(-1.5, -0.5, 8)
    lo = np.abs(1.0 - response(dob.q_filter(), np.exp(1j * wl * TS)))
    slope = np.polyfit(np.log(wl), np.log(lo), 1)[0]
    assert slope == pytest.approx(params.q_type, abs=0.1)
    # AND Q has zeros at z = -1 (1 + nyquist zeros), so D is stable and bounded at Nyquist
    assert abs(response(dob.q_filter(), -1.0)[0]) < 1e-9
    assert np.all(np.abs(np.linalg.eigvals(dob.plant_inverse()[0])) < 1.0)
    # AND Q's poles are the prototype's poles mapped by exp(s Ts)
    wc = 2 * math.pi * params.q_bandwidth_hz
    if params.q_kind == "binomial":
        proto = np.full(params.q_order, -wc, dtype=complex)
    else:
        proto = scipy.signal.butter(params.q_order, wc, analog=True, output="zpk")[1]
    poles = np.linalg.eigvals(dob.q_filter()[0])
    poles = poles[np.abs(poles) > 1e-9]  # the others are the delay line's
    assert np.allclose(np.sort_complex(poles), np.sort_complex(np.exp(proto * TS)), atol=2e-3)


@pytest.mark.parametrize(("order", "q_type"), [(2, 2), (3, 3), (4, 3)])
def test_velocity_q_may_have_type_equal_to_its_order(order, q_type):
    # GIVEN a velocity DOB whose Q has as many zeros of 1 - Q at DC as poles (allowed: the plant
    # from force to velocity has relative degree 1, so m s Q stays proper)
    params = DobParams(plant_input="velocity", q_order=order, q_type=q_type, q_bandwidth_hz=1.2)
    dob = ConventionalDob(params, mass_kg=M, sample_time_s=TS)
    _, z = freq_points()
    # THEN D G_zoh,vel = Q at every frequency, with G_zoh,vel = (Ts/m)/(z - 1) the ZOH velocity plant
    dg = response(dob.plant_inverse(), z) * (TS / M) / (z - 1.0)
    assert np.allclose(dg, response(dob.q_filter(), z), rtol=1e-6, atol=1e-9)
    # AND 1 - Q vanishes like w^q_type at DC, and D is stable
    wl = np.logspace(-1.5, -0.5, 8)
    slope = np.polyfit(np.log(wl), np.log(np.abs(1.0 - response(dob.q_filter(), np.exp(1j * wl * TS)))), 1)[0]
    assert slope == pytest.approx(q_type, abs=0.1)
    assert np.all(np.abs(np.linalg.eigvals(dob.plant_inverse()[0])) < 1.0)


@pytest.mark.parametrize("params", [DobParams(q_kind="delay", d_hat_min_n=-50, d_hat_max_n=50), *LOWPASS[:3]])
def test_steady_state_estimate_equals_disturbance_in_closed_loop(params):
    # GIVEN the nominal plant under a PD hover loop with DOB compensation and a constant d
    dob = ConventionalDob(params, mass_kg=M, sample_time_s=TS)
    x = np.array([1.0, 0.0])
    dob.reset(1.0, 0.0)
    u_prev = M * G
    d = -3.0
    for _ in range(2000):
        d_hat = dob.update(float(x[0]), u_prev)
        u = M * (G + 4.0 * (1.0 - x[0]) - 3.0 * x[1]) - d_hat
        x = plant_step(x, u - M * G + d)
        u_prev = u
    # THEN d_hat -> d and the height returns to the reference
    assert d_hat == pytest.approx(d, abs=1e-6)
    assert x[0] == pytest.approx(1.0, abs=1e-6)


def test_clamp_and_saturation_flag():
    # GIVEN a DOB clamped to +-2 N WHEN a large disturbance is seen THEN d_hat stops at the clamp
    dob = ConventionalDob(DobParams(d_hat_min_n=-2.0, d_hat_max_n=2.0), mass_kg=M, sample_time_s=TS)
    x = np.array([1.0, 0.0])
    dob.reset(1.0)
    for _ in range(500):
        d_hat = dob.update(float(x[0]), M * G)
        x = plant_step(x, -6.0)
    assert d_hat == -2.0 and dob.saturated and dob.last_raw_n < -2.0


@pytest.mark.parametrize("params", [DobParams(), DobParams(q_kind="delay")])
def test_bumpless_reset_to_given_estimate(params):
    # GIVEN a reset to steady hover at 2 m with d_hat = -4 N
    dob = ConventionalDob(params)
    dob.reset(2.0, -4.0)
    # WHEN fed that steady hover THEN the estimate starts and stays at -4 N
    est = [dob.update(2.0, dob.steady_input_n(-4.0)) for _ in range(50)]
    assert np.allclose(est, -4.0, atol=1e-9)


@pytest.mark.parametrize("params", [DobParams(), DobParams(q_kind="delay")])
def test_bumpless_reset_on_a_climb(params):
    # GIVEN a reset at 2 m with d_hat = -4 N while the height ramps at 0.3 m/s
    dob = ConventionalDob(params)
    dob.reset(2.0, -4.0, rate_per_s=0.3)
    # WHEN the ramp goes on (an unforced climb) THEN the estimate starts and stays at -4 N
    est = [dob.update(2.0 + 0.3 * dob.sample_time_s * (k + 1), dob.steady_input_n(-4.0)) for k in range(50)]
    assert np.allclose(est, -4.0, atol=1e-6)
    with pytest.raises(ValueError, match="rate_per_s"):
        dob.reset(2.0, 0.0, rate_per_s=math.inf)


def test_align_estimate_glides_instead_of_jumping():
    # GIVEN a DOB whose raw estimate is -4 N in steady state
    dob = ConventionalDob()
    dob.reset(1.0, -4.0)
    dob.update(1.0, dob.steady_input_n(-4.0))
    # WHEN aligned to 0 N THEN it reads 0 now and returns to -4 N smoothly with Q's dynamics
    dob.align_estimate(0.0)
    assert dob.last_d_hat_n == 0.0
    est = np.array([dob.update(1.0, dob.steady_input_n(-4.0)) for _ in range(600)])
    assert abs(est[0]) < 1.0
    assert est[-1] == pytest.approx(-4.0, abs=1e-3)


def test_replay_is_bit_exact():
    # GIVEN a recorded (z, u_applied) sequence from a noisy run
    rng = np.random.default_rng(5)
    zs = 1.0 + np.cumsum(rng.normal(0, 1e-3, 3000))
    us = M * G + rng.normal(0, 0.5, 3000)
    runs = []
    for _ in range(2):
        dob = ConventionalDob()
        dob.reset(float(zs[0]))
        runs.append([dob.update(float(z), float(u)) for z, u in zip(zs, us)])
    # WHEN replayed THEN every estimate is identical
    assert runs[0] == runs[1]


@pytest.mark.parametrize("bad", [(math.nan, 1.0), (1.0, math.inf)])
def test_non_finite_input_is_refused_and_state_kept(bad):
    # GIVEN a running DOB WHEN fed a NaN THEN a clear error and the next good sample gives the same as without it
    a, b = ConventionalDob(), ConventionalDob()
    for dob in (a, b):
        dob.reset(1.0)
        dob.update(1.0, M * G + 1.0)
    with pytest.raises(ValueError, match="finite"):
        a.update(*bad)
    assert a.update(1.001, M * G) == b.update(1.001, M * G)


@pytest.mark.parametrize(
    ("mapping", "match"),
    [
        ({"q_order": 1}, "q_order"),
        ({"q_order": 3, "q_type": 3}, "q_type"),
        ({"plant_input": "velocity", "q_order": 2, "q_type": 3}, "q_type"),
        ({"q_kind": "chebyshev"}, "q_kind"),
        ({"d_hat_min_n": 5.0, "d_hat_max_n": 1.0}, "d_hat_min_n"),
        ({"bandwidth": 3.0}, "unknown key"),
    ],
)
def test_bad_parameters_are_refused(mapping, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(DobParams, mapping)


def test_default_q_hover_noise_under_two_percent_with_stub_noise():
    # GIVEN the default pipeline (conventional DOB, default Q) hovering on the stub with its
    # default sensor noise (seeded), no payload
    from lab.inprocess import simulate_payload_hover

    res = simulate_payload_hover(seed=11, duration_s=20.0, t_grasp_s=None, t_release_s=None)
    hover_n = M * G
    # WHEN the thrust command's spread is measured after the first 2 s
    noise_pct = 100.0 * float(np.std(res.u1_n[200:])) / hover_n
    # THEN it is under 2 % of hover thrust (measured: about 1.7 %)
    assert noise_pct < 2.0
    # AND the paper's delay Q would be far noisier on the same flight (why it is not the default)
    from companion.control.pipeline import PipelineConfig

    delay = simulate_payload_hover(PipelineConfig(dob=DobParams(q_kind="delay")), seed=11, duration_s=3.0,
                                   t_grasp_s=None, t_release_s=None)
    assert 100.0 * float(np.std(delay.u1_n[100:])) / hover_n > 10 * noise_pct


@pytest.mark.parametrize("order", [1, 2, 3, 4, 6])
def test_butterworth_poles_are_scipys(order):
    # GIVEN an order and a cut-off WHEN the poles are computed without scipy.signal
    from companion.control.dob import butterworth_poles

    wc = 2.0 * math.pi * 3.7
    _, expected, _ = scipy.signal.butter(order, wc, analog=True, output="zpk")
    # THEN they are SciPy's, value for value (the DOB designed before and after is the same)
    np.testing.assert_array_equal(butterworth_poles(order, wc), expected)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_iir_realisation_is_scipys_controllable_form(n):
    # GIVEN random coefficient lists in powers of w = 1/z, with A(0) = 1 (fixed seed)
    from companion.control.dob import _iir

    rng = np.random.default_rng(3)
    den = np.r_[1.0, rng.normal(size=n)]
    num = rng.normal(size=n + 1)
    # WHEN realised THEN the matrices equal scipy.signal.tf2ss's exactly
    for mine, ref in zip(_iir(num, den), scipy.signal.tf2ss(num, den)):
        assert mine.shape == ref.shape
        np.testing.assert_array_equal(mine, ref)


def test_dob_module_does_not_import_scipy_signal():
    # GIVEN a fresh interpreter WHEN the flight code is imported THEN scipy.signal is not loaded
    import subprocess
    import sys

    code = ("import sys; from lab.inprocess import simulate_payload_hover; simulate_payload_hover(duration_s=0.05); "
            "print('scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
