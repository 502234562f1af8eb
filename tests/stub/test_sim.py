"""The Simulator API: determinism, estimator noise, input validation, parameter loading."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavkit.config import ConfigError
from sitl_stub import dynamics as dyn
from sitl_stub.attitude import control, euler_to_quat, pack_gains
from sitl_stub.params import (
    DEFAULT_TOML_PATH,
    AttitudeGains,
    SensorNoise,
    StubParams,
    load_stub_params,
)
from sitl_stub.sensors import EstimatorNoise
from sitl_stub.sim import Simulator, run_bare_benchmark

LEVEL = (1.0, 0.0, 0.0, 0.0)


def fly_script(sim: Simulator) -> list[np.ndarray]:
    """A fixed call sequence: take off, tilt, grab, release; records truth and estimates."""
    out = []
    sim.set_armed(True)
    for k in range(300):
        t = k * 0.01
        roll = math.radians(5.0) if 1.0 < t < 1.5 else 0.0
        sim.set_attitude_target(euler_to_quat(roll, 0.0, 0.1 * t), 0.6 if t < 1.0 else 0.52)
        if k == 150:
            sim.grab(0.3)
        if k == 250:
            sim.release()
        sim.step(0.01)
        est = sim.measure()
        out.append(np.concatenate([sim.state_vector(), est.pos_ned_m, est.vel_ned_m_s, est.q_ned_frd,
                                   est.euler_rad, est.omega_frd_rad_s, est.accel_ned_m_s2]))
    return out


# --------------------------------------------------------------------------- determinism
def test_same_seed_and_inputs_give_bit_identical_runs():
    # GIVEN two simulators with the same parameters and seed
    a, b = Simulator(StubParams(), seed=11), Simulator(StubParams(), seed=11)
    # WHEN driven by the same call sequence
    ra, rb = fly_script(a), fly_script(b)
    # THEN every state and estimate is bit-identical
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x, y)
    assert a.time_s == b.time_s == pytest.approx(3.0)


def test_different_seed_changes_only_the_noise():
    # GIVEN two simulators with different seeds
    ra = fly_script(Simulator(StubParams(), seed=1))
    rb = fly_script(Simulator(StubParams(), seed=2))
    n = dyn.N_STATE
    # THEN the true states are identical (noise does not feed back) but the estimates differ
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x[:n], y[:n])
    assert not np.array_equal(ra[-1][n:], rb[-1][n:])


def test_arming_restarts_the_noise_sequence_from_the_seed():
    # GIVEN two simulators with the same seed, one left on the ground for 1.37 s (sampled every
    # 10 ms, as a stub does while the client connects) before it is armed
    early, late = Simulator(StubParams(), seed=4), Simulator(StubParams(), seed=4)
    for _ in range(137):
        late.step(0.01)
        late.measure()
    # WHEN both are armed and their noise errors are sampled over the same 2 s after arming
    errors = []
    for sim in (early, late):
        sim.set_armed(True)
        rows = []
        for _ in range(200):
            sim.step(0.01)
            est, tru = sim.measure(), sim.truth()
            rows.append(np.subtract(est.pos_ned_m, tru.pos_ned_m))
        errors.append(np.array(rows))
    # THEN the errors after arming are the same sequence (the time before arming does not shift it)
    np.testing.assert_allclose(errors[0], errors[1], rtol=0, atol=1e-12)
    # AND re-arming an armed vehicle does not restart it
    early.set_armed(True)
    early.step(0.01)
    assert not np.allclose(np.subtract(early.measure().pos_ned_m, early.truth().pos_ned_m), errors[0][0])


def test_none_preset_returns_the_truth_exactly():
    # GIVEN the noise-free preset
    sim = Simulator(StubParams(sensors=SensorNoise.none()), seed=5)
    fly_script(sim)
    # WHEN an estimate is taken THEN it equals the truth
    est, tru = sim.measure(), sim.truth()
    for field in ("pos_ned_m", "vel_ned_m_s", "accel_ned_m_s2", "q_ned_frd", "euler_rad", "omega_frd_rad_s"):
        np.testing.assert_array_equal(getattr(est, field), getattr(tru, field))


def test_compiled_loop_equals_its_parts_run_one_by_one():
    # GIVEN a simulator and the same physics composed from the individual kernels
    params = StubParams(sensors=SensorNoise.none())
    sim = Simulator(params, seed=0)
    sim.set_armed(True)
    q = euler_to_quat(0.1, -0.05, 0.2)
    sim.set_attitude_target(q, 0.55)
    sim.place((0.0, 0.0, -10.0))
    x = sim.state_vector()
    pp, gains = dyn.pack_airframe(params.airframe), pack_gains(params.attitude_gains)
    sp = np.array([0.1, -0.05, 0.2, 0.55 * params.airframe.max_total_thrust_n])
    f_cmd, work = np.zeros(4), [np.zeros(dyn.N_STATE) for _ in range(5)]
    # WHEN both advance 50 physics steps
    sim.step(0.05)
    for _ in range(50):
        control(x, sp, gains, pp, True, f_cmd)
        dyn.rk4_step(x, f_cmd, 0.0, 0.0, pp, 0.001, *work)
    # THEN they agree (this also catches a stale compiled cache of the loop)
    np.testing.assert_allclose(sim.state_vector(), x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("sensors", [SensorNoise(), SensorNoise.none()], ids=["noise", "no-noise"])
@pytest.mark.parametrize("period_s", [0.01, 0.0125, 0.0004])
def test_flying_a_period_in_one_call_equals_the_three_calls(sensors, period_s):
    # GIVEN two simulators in the same state, one driven by set_attitude_target + step +
    # measure_array, the other by fly_period (some periods holding the setpoint, one fractional)
    a, b = Simulator(StubParams(sensors=sensors), seed=3), Simulator(StubParams(sensors=sensors), seed=3)
    for sim in (a, b):
        sim.set_armed(True)
        sim.place((0.0, 0.0, -1.0))
    for k in range(200):
        t = k * period_s
        q = None if k % 7 == 3 else euler_to_quat(math.radians(4.0) * math.sin(t), 0.02, 0.1 * t)
        thrust = 0.5 + 0.05 * math.cos(3.0 * t)
        if k == 60:
            a.grab(0.4)
            b.grab(0.4)
        # WHEN each advances one period
        if q is not None:
            a.set_attitude_target(q, thrust)
        a.step(period_s)
        est_a = a.measure_array().copy()
        est_b = b.fly_period(q, thrust if q is not None else None, period_s).copy()
        # THEN the states and the estimates are bit-identical, and so is the time
        np.testing.assert_array_equal(est_a, est_b)
        np.testing.assert_array_equal(a.state_vector(), b.state_vector())
        assert a.time_s == b.time_s and a.attitude_target == b.attitude_target


@pytest.mark.parametrize("q, thrust, duration, match", [
    ((2.0, 0.0, 0.0, 0.0), 0.5, 0.01, "norm"),
    (LEVEL, 1.5, 0.01, r"\[0, 1\]"),
    (LEVEL, 0.5, -0.01, "duration_s"),
])
def test_flying_a_period_with_bad_input_changes_nothing(q, thrust, duration, match):
    # GIVEN a simulator holding a setpoint
    sim = Simulator(StubParams(), seed=0)
    sim.set_attitude_target(LEVEL, 0.4)
    x = sim.state_vector()
    # WHEN a period is flown with a bad setpoint or duration THEN it raises and nothing changed
    with pytest.raises(ValueError, match=match):
        sim.fly_period(q, thrust, duration)
    assert sim.attitude_target == (LEVEL, 0.4) and sim.time_s == 0.0
    np.testing.assert_array_equal(sim.state_vector(), x)


# --------------------------------------------------------------------------- noise model
@pytest.mark.parametrize("sigma, tau", [(0.003, 1.0), (0.015, 0.2)])
def test_gauss_markov_errors_have_the_documented_sigma_and_correlation(sigma, tau):
    # GIVEN the estimator noise with one channel group configured
    noise = EstimatorNoise(SensorNoise(pos_sigma_m=sigma, pos_tau_s=tau), seed=7)
    dt = 0.5 * tau
    # WHEN sampled many times at spacing dt
    samples = np.array([noise.advance_to(k * dt)[0:3].copy() for k in range(20000)])
    # THEN the stationary std is sigma and the lag-1 correlation is exp(-dt / tau)
    assert samples.std(axis=0) == pytest.approx([sigma] * 3, rel=0.05)
    lag1 = [np.corrcoef(samples[:-1, i], samples[1:, i])[0, 1] for i in range(3)]
    assert lag1 == pytest.approx([math.exp(-0.5)] * 3, abs=0.03)


def test_noise_coefficients_are_the_c_librarys_exp_whatever_numpys_simd_gives():
    # GIVEN the default estimator noise and intervals where NumPy's vectorised exp (CPU-dependent)
    # and the C library's differ in the last bit, where this machine has any
    noise = EstimatorNoise(SensorNoise(), seed=1)
    taus = noise._tau.tolist()
    intervals = [0.001 * k for k in range(1, 400)]
    differing = [dt for dt in intervals if any(float(np.exp(-dt / t)) != math.exp(-dt / t) for t in taus)]
    # WHEN the step coefficients are computed THEN a is exp(-dt / tau) as the C library (and the
    # kernels) compute it, bit for bit, so flights do not depend on NumPy's build or the CPU
    for dt in differing[:20] or intervals[:5]:
        a, b = noise.coefficients(dt)
        assert a.tolist() == [math.exp(-dt / t) for t in taus]
        np.testing.assert_array_equal(b, noise._sigma * np.sqrt(1.0 - a * a))


def test_repeated_estimate_at_the_same_time_is_the_same():
    # GIVEN a simulator WHEN two estimates are taken without stepping THEN they are equal
    sim = Simulator(StubParams(), seed=3)
    a, b = sim.measure(), sim.measure()
    np.testing.assert_array_equal(a.pos_ned_m, b.pos_ned_m)
    sim.step(0.1)
    assert not np.array_equal(sim.measure().pos_ned_m, a.pos_ned_m)


def test_attitude_estimate_is_a_unit_quaternion_near_the_truth():
    # GIVEN a tilted hovering vehicle with default noise
    sim = Simulator(StubParams(), seed=9)
    sim.set_armed(True)
    sim.set_attitude_target(euler_to_quat(0.2, -0.1, 1.0), 0.5)
    sim.place((0.0, 0.0, -50.0), euler_rad=(0.2, -0.1, 1.0))
    errs = []
    for _ in range(200):
        sim.step(0.01)
        est, tru = sim.measure(), sim.truth()
        assert np.linalg.norm(est.q_ned_frd) == pytest.approx(1.0, abs=1e-12)
        errs.append(2.0 * math.acos(min(1.0, abs(float(est.q_ned_frd @ tru.q_ned_frd)))))
    # THEN the angular error is of the configured size (0.2 deg per axis: ~0.3 deg total), never large
    assert 0.05 < math.degrees(np.sqrt(np.mean(np.square(errs)))) < 1.0
    assert math.degrees(max(errs)) < 2.0


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("q, thrust, match", [
    ((1.0, 0.0, 0.0), 0.5, "4 finite"),
    ((float("nan"), 0.0, 0.0, 0.0), 0.5, "4 finite"),
    ((2.0, 0.0, 0.0, 0.0), 0.5, "norm"),
    (LEVEL, 1.5, r"\[0, 1\]"),
    (LEVEL, -0.1, r"\[0, 1\]"),
    (LEVEL, float("nan"), r"\[0, 1\]"),
    ("abcd", 0.5, "bad attitude setpoint"),
])
def test_bad_setpoint_is_rejected_and_the_previous_one_kept(q, thrust, match):
    # GIVEN a simulator holding a valid setpoint
    sim = Simulator(StubParams(), seed=0)
    sim.set_attitude_target(LEVEL, 0.4)
    # WHEN given a bad one THEN it raises a clear error and keeps the old setpoint
    with pytest.raises(ValueError, match=match):
        sim.set_attitude_target(q, thrust)
    assert sim.attitude_target == (LEVEL, 0.4)


@pytest.mark.parametrize("duration", [-0.01, float("nan"), float("inf")])
def test_bad_step_duration_is_rejected(duration):
    sim = Simulator(StubParams(), seed=0)
    with pytest.raises(ValueError, match="duration_s"):
        sim.step(duration)
    assert sim.time_s == 0.0


def test_fractional_steps_accumulate_on_the_physics_grid():
    # GIVEN half-step requests WHEN accumulated THEN time advances in whole physics steps
    sim = Simulator(StubParams(), seed=0)
    sim.step(0.0005)
    assert sim.time_s == 0.0
    sim.step(0.0005)
    assert sim.time_s == pytest.approx(0.001)
    for _ in range(1000):
        sim.step(0.01)
    assert sim.time_s == pytest.approx(10.001, abs=1e-12)


@pytest.mark.parametrize("mass", [-0.1, float("nan")])
def test_bad_payload_mass_is_rejected(mass):
    sim = Simulator(StubParams(), seed=0)
    with pytest.raises(ValueError, match="payload_mass_kg"):
        sim.grab(mass)
    assert not sim.payload_attached and sim.payload_force_n == 0.0


@pytest.mark.parametrize("seed", [1.5, "1", True])
def test_seed_must_be_an_integer(seed):
    with pytest.raises(TypeError, match="seed"):
        Simulator(StubParams(), seed=seed)


# --------------------------------------------------------------------------- parameters
def test_default_toml_lists_exactly_the_defaults():
    # GIVEN the shipped template WHEN loaded THEN it equals the dataclass defaults
    assert load_stub_params(DEFAULT_TOML_PATH) == StubParams() == load_stub_params(None)


def test_toml_overrides_nested_and_top_level_values(tmp_path):
    path = tmp_path / "stub.toml"
    path.write_text("com_of_loss_t_s = 0.5\n[airframe]\nmass_kg = 1.5\n[sensors]\nenabled = false\n")
    p = load_stub_params(path)
    assert p.com_of_loss_t_s == 0.5 and p.airframe.mass_kg == 1.5 and not p.sensors.enabled
    assert p.airframe.hover_thrust_norm == pytest.approx(1.5 * 9.81 / 23.544)


@pytest.mark.parametrize("text, match", [
    ("bogus = 1\n", "unknown key.*bogus.*accepted"),
    ("[airframe]\nmass = 1.0\n", "unknown key.*airframe.mass"),
    ("[sensors]\npos_sigma = 0.1\n", "unknown key.*sensors.pos_sigma"),
    ("[airframe]\nmass_kg = -1.0\n", "mass_kg"),
    ("[airframe]\ninertia_kg_m2 = [1.0, 1.0]\n", "inertia_kg_m2"),
    ("com_obl_rc_act = 9\n", "COM_OBL_RC_ACT"),
    ("lockstep_period_s = 0.0105\n", "multiple of the physics step"),
    ("[sim]\nphysics_rate_hz = 'fast'\n", "expected a number"),
    ("[airframe\n", "not valid TOML"),
])
def test_bad_toml_is_rejected_with_a_clear_message(tmp_path, text, match):
    path = tmp_path / "stub.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_stub_params(path)


def test_missing_toml_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_stub_params(tmp_path / "nope.toml")


def test_unknown_keyword_argument_is_rejected():
    with pytest.raises(TypeError):
        AttitudeGains(k7=1.0)


# --------------------------------------------------------------------------- benchmark entry
def test_bare_benchmark_flies_its_closed_hover():
    # GIVEN the benchmark scenario WHEN run briefly THEN it holds about 5 m without crashing
    out = run_bare_benchmark(2.0)
    assert out["sim_s"] == pytest.approx(2.0) and out["physics_steps"] == 2000
    assert out["rtf"] > 0.0 and not out["crashed"]
    assert out["final_alt_m"] == pytest.approx(5.0, abs=0.5)


def test_a_deep_copy_flies_on_like_the_original_and_independently():
    # GIVEN a noisy simulator flown for 1 s with a box grabbed (fixed seed)
    import copy

    sim = Simulator(StubParams(), seed=9)
    sim.set_armed(True)
    sim.set_attitude_target((1.0, 0.0, 0.0, 0.0), 0.6)
    for _ in range(100):
        sim.step(0.01)
        sim.measure_array()
    sim.grab(0.3)
    # WHEN it is deep-copied and both fly the same 0.5 s
    twin = copy.deepcopy(sim)
    rows = []
    for s in (sim, twin):
        est = []
        for _ in range(50):
            s.step(0.01)
            est.append(s.measure_array().copy())
        rows.append(np.array(est))
    # THEN the copy's estimates and state are the original's, value for value
    np.testing.assert_array_equal(rows[0], rows[1])
    np.testing.assert_array_equal(sim.state_vector(), twin.state_vector())
    # AND stepping the copy leaves the original (and its estimate) where it was
    before, est_before = sim.state_vector(), sim.measure_array().copy()
    twin.set_attitude_target((1.0, 0.0, 0.0, 0.0), 0.9)
    twin.step(0.2)
    np.testing.assert_array_equal(sim.state_vector(), before)
    assert not np.array_equal(twin.measure_array()[:3], est_before[:3])
