"""Nominal tracking system, error system E, learning-filter synthesis and certificate."""

from __future__ import annotations

import json
import math

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavkit.config import ConfigError, from_mapping
from companion.control import certificate as cert_mod
from companion.control.certificate import CertificateThresholds, certify, design_feedforward, error_sequence
from companion.control.profile import DisturbanceProfile
from companion.control.learning import (
    LearningFilter,
    TrackingLoop,
    error_system,
    error_system_paper,
    feedback_response,
    flight_tracking_loop,
    freq_response,
    linearised_z_controller,
    nominal_plant,
    predicted_error,
    simulate,
)
from companion.control.lti import hinf_norm_slycot
from companion.control.synthesis import SynthesisParams

M_KG = 1.2
TS_S = 0.01


# --------------------------------------------------------------------------- fixtures
def delay_q() -> tuple:
    """The paper's Q = z^-1."""
    return (np.zeros((1, 1)), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))


def double_difference_d() -> tuple:
    """D = (m/Ts^2)(1 - z^-1)^2, states [z(k-1), z(k-2)]."""
    k = M_KG / TS_S**2
    return (np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[1.0], [0.0]]), np.array([[-2 * k, k]]), np.array([[k]]))


def lowpass_q(a: float = 0.9) -> control.TransferFunction:
    """Q = z^-1 ((1 - a)/(1 - a z^-1))^2 (unit DC gain, strictly proper)."""
    den = np.polymul(np.polymul([1, -a], [1, -a]), [1, 0])
    return control.tf([(1 - a) ** 2], den, TS_S)


def lowpass_d(a: float = 0.9) -> control.TransferFunction:
    """D = (m/Ts^2)(1 - z^-1)^2 ((1 - a)/(1 - a z^-1))^2, matched to :func:`lowpass_q`."""
    k = M_KG / TS_S**2
    return control.tf(np.polymul([k, -2 * k, k], [(1 - a) ** 2]), np.polymul([1, -a], [1, -a]), TS_S)


def pd_controller_siso() -> control.StateSpace:
    """A dynamic SISO C on e_z only: m (kp e + kd (e(k) - e(k-1)) / Ts)."""
    kp, kd = 1.0, 1.0
    # state x = e(k-1): x+ = e; u = m (kp + kd/Ts) e - m kd/Ts x
    return control.ss([[0.0]], [[1.0]], [[-M_KG * kd / TS_S]], [[M_KG * (kp + kd / TS_S)]], TS_S)


def make_loop(kind: str) -> TrackingLoop:
    plant = nominal_plant(M_KG, TS_S)
    if kind == "delay":
        return TrackingLoop.build(plant=plant, controller=linearised_z_controller(M_KG, 1.0, 1.0, TS_S),
                                  q_filter=delay_q(), plant_inverse=double_difference_d(), ts_s=TS_S)
    if kind == "lowpass":
        return TrackingLoop.build(plant=plant, controller=linearised_z_controller(M_KG, 1.0, 1.0, TS_S),
                                  q_filter=lowpass_q(), plant_inverse=lowpass_d(), ts_s=TS_S)
    if kind == "siso_pd":
        return TrackingLoop.build(plant=plant, controller=pd_controller_siso(), q_filter=lowpass_q(),
                                  plant_inverse=lowpass_d(), ts_s=TS_S)
    if kind == "flight":
        return flight_tracking_loop()
    raise AssertionError(kind)


def random_filter(seed: int, taps: int, lookahead: int = 0) -> LearningFilter:
    rng = np.random.default_rng(seed)
    return LearningFilter(taps=tuple(float(x) for x in rng.normal(0.0, 50.0, taps)),
                          lookahead_steps=lookahead, ts_s=TS_S)


@pytest.fixture(scope="module")
def box_dp() -> np.ndarray:
    return DisturbanceProfile().box_force_n(0.5, n_samples=1100)


@pytest.fixture(scope="module")
def causal_plan(box_dp):
    return design_feedforward(box_dp, flight_tracking_loop(), params=SynthesisParams(kind="causal"))


@pytest.fixture(scope="module")
def lookahead_plan(box_dp):
    return design_feedforward(box_dp, flight_tracking_loop(), params=SynthesisParams(kind="lookahead"))


OMEGA = np.geomspace(1e-4, math.pi, 300)


def dense_response(sys: control.StateSpace, omega: np.ndarray) -> np.ndarray:
    """C (zI - A)^-1 B + D by dense solves (slycot's Hessenberg evaluation is less accurate on the
    paper's realisation, ~1e-5 relative, which would blur the comparison)."""
    a, b, c, d = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    eye = np.eye(a.shape[0])
    return np.array([(c @ np.linalg.solve(np.exp(1j * w) * eye - a, b) + d)[0, 0] for w in omega])


# --------------------------------------------------------------------------- nominal system
def test_predicted_error_is_zero_before_the_grasp_and_the_box_makes_the_drone_dip(box_dp):
    # GIVEN a box disturbance that starts at sample 100 (1 s of hover first)
    loop = make_loop("flight")
    d_p = np.concatenate([np.zeros(100), box_dp])
    # WHEN the nominal tracking system runs on it
    e_p = predicted_error(loop, d_p)
    # THEN nothing happens before the grasp, and the box (negative force) makes z drop: e_p = r - z > 0
    assert np.all(e_p[:101] == 0.0)
    first_big = np.flatnonzero(np.abs(e_p) > 1e-3 * np.abs(e_p).max())[0]
    assert e_p[first_big] > 0.0
    # AND the DOB rejects the held box: e_p is back near zero before the release
    assert abs(e_p[100 + 900]) < 0.05 * np.abs(e_p).max()


def test_flight_loop_uses_the_flight_blocks():
    # GIVEN the pipeline's own DOB and baseline
    from companion.control.pipeline import ControlPipeline

    pipe = ControlPipeline()
    loop = flight_tracking_loop()
    # THEN Q, D and C are exactly the flight matrices
    for got, want in ((loop.q_filter, pipe.dob.q_filter()), (loop.plant_inverse, pipe.dob.plant_inverse()),
                      (loop.controller, pipe.baseline.z_channel().controller_matrices())):
        for g, w in zip((got.A, got.B, got.C, got.D), want):
            np.testing.assert_array_equal(np.asarray(g).reshape(np.shape(w)), w)


def test_feedforward_bypasses_the_dob_but_the_disturbance_does_not():
    # GIVEN the nominal loop with a DOB whose Q has unit DC gain
    loop = make_loop("lowpass")
    cl = loop.closed_loop()
    # WHEN comparing the DC gains from w (disturbance) and from d_f (feed-forward) to e
    dc = np.asarray(cl.dcgain())
    # THEN a constant disturbance leaves no error (DOB) while a constant d_f acts through C only
    assert abs(dc[0, 0]) < 1e-6
    assert dc[0, 1] == pytest.approx(1.0 / M_KG, rel=1e-6)


# --------------------------------------------------------------------------- python-control as the reference
def python_control_system(loop: TrackingLoop, filt: LearningFilter | None) -> control.StateSpace:
    """The nominal loop (``filt`` None: inputs [w, df], outputs [e, u]) or ``E_p`` for ``filt``, built
    by python-control's ``interconnect`` from the same blocks and signal names."""
    ts = loop.ts_s

    def named(sys, inputs, outputs, name):
        return control.ss(sys.A, sys.B, sys.C, sys.D, ts, inputs=inputs, outputs=outputs, name=name)

    nz = loop.plant.noutputs
    blocks = [
        named(loop.plant, ["f"] if loop.plant.ninputs == 1 else ["u", "w"], ["z", "vz"][:nz], "G"),
        named(loop.controller, ["e", "ev"][: loop.controller.ninputs], ["ubar"], "C"),
        named(loop.q_filter, ["u"], ["beta"], "Q"),
        named(loop.plant_inverse, [loop.dob_input], ["alpha"], "D"),
        control.summing_junction(["ubar", "-alpha", "beta", "-df"], "u", dt=ts, name="sum_u"),
        control.summing_junction(["-z"], "e", dt=ts, name="neg_z"),
    ]
    if loop.plant.ninputs == 1:
        blocks.append(control.summing_junction(["u", "w"], "f", dt=ts, name="sum_f"))
    if nz >= 2:
        blocks.append(control.summing_junction(["-vz"], "ev", dt=ts, name="neg_vz"))
    if filt is None:
        return control.interconnect(blocks, inplist=["w", "df"], outlist=["e", "u"], check_unused=False, dt=ts)
    part = filt.causal_part()
    blocks += [named(part, ["ep"], ["df", "ep_delayed"], "L"),
               control.summing_junction(["ep_delayed", "e"], "e_total", dt=ts, name="sum_e")]
    return control.interconnect(blocks, inplist=["ep"], outlist=["e_total"], check_unused=False, dt=ts)


def assert_same_realisation(got, want, rtol: float = 1e-12) -> None:
    for g, w in zip((got.A, got.B, got.C, got.D), (want.A, want.B, want.C, want.D)):
        w = np.asarray(w)
        np.testing.assert_allclose(g, w, rtol=0, atol=rtol * max(np.abs(w).max(), 1.0))


@pytest.mark.parametrize("loop_kind", ["delay", "lowpass", "siso_pd", "flight", "flight_lag"])
@pytest.mark.parametrize("seed,taps,lookahead", [(0, 1, 0), (8, 30, 0), (9, 60, 30)])
def test_the_loop_and_error_system_are_python_controls_interconnection(loop_kind, seed, taps, lookahead):
    # GIVEN a loop (with the motor lag in G_n for "flight_lag") and a causal or look-ahead filter
    loop = (flight_tracking_loop(actuator_time_constant_s=0.03) if loop_kind == "flight_lag"
            else make_loop(loop_kind))
    filt = random_filter(seed, taps, lookahead)
    # WHEN the nominal loop and E_p are built here and by python-control's interconnect
    cl, e_sys = loop.closed_loop(), error_system(loop, filt)
    cl_ref, e_ref = python_control_system(loop, None), python_control_system(loop, filt)
    # THEN they are the same realisations (same states in the same order) to rounding
    assert_same_realisation(cl, cl_ref)
    assert_same_realisation(e_sys, e_ref)
    # AND the same frequency responses on a dense grid (Laub's evaluation turns the realisations'
    # last-bit differences into ~1e-8 of the peak on the flight loop), and the same value at z = -1
    omega = np.geomspace(1e-5, math.pi, 500)
    want = np.asarray(e_ref.frequency_response(omega / TS_S).complex).reshape(-1)
    np.testing.assert_allclose(freq_response(e_sys, omega), want, rtol=0, atol=1e-7 * np.abs(want).max())
    t_want = np.asarray(control.ss(*(np.asarray(m) for m in (cl_ref.A, cl_ref.B[:, 1:], cl_ref.C[:1], cl_ref.D[:1, 1:])),
                                   TS_S).frequency_response(omega / TS_S).complex).reshape(-1)
    np.testing.assert_allclose(freq_response(feedback_response(loop), omega), t_want, rtol=0,
                               atol=1e-7 * np.abs(t_want).max())
    assert complex(e_sys(-1.0)) == pytest.approx(complex(np.asarray(e_ref(-1.0)).reshape(-1)[0]), abs=1e-7)


@pytest.mark.parametrize("seed,taps,lookahead", [(10, 40, 20), (11, 60, 0)])
def test_the_slycot_norm_is_python_controls_linfnorm(seed, taps, lookahead):
    # GIVEN the flight loop's error system for a filter with small random taps (a stable E)
    loop = flight_tracking_loop(actuator_time_constant_s=0.03)
    rng = np.random.default_rng(seed)
    filt = LearningFilter(taps=tuple(float(x) for x in rng.normal(0.0, 0.5, taps)), lookahead_steps=lookahead,
                          ts_s=loop.ts_s)
    e_sys = error_system(loop, filt)
    # WHEN its H-infinity norm is taken here and by control.linfnorm
    gamma, w_peak = hinf_norm_slycot(e_sys)
    g_ref, f_ref = control.linfnorm(python_control_system(loop, filt))
    # THEN the same norm, at the same frequency (rad/sample here, rad/s there; a flat peak, located
    # to about 1e-6 of it)
    assert gamma == pytest.approx(float(g_ref), rel=1e-9)
    assert w_peak == pytest.approx(float(f_ref) * loop.ts_s, rel=1e-4)


# --------------------------------------------------------------------------- error system
@pytest.mark.parametrize("loop_kind", ["delay", "lowpass", "siso_pd", "flight"])
@pytest.mark.parametrize("seed,taps", [(0, 1), (1, 3), (2, 12)])
def test_interconnection_matches_the_paper_closed_form(loop_kind, seed, taps):
    # GIVEN a loop and a causal filter
    loop = make_loop(loop_kind)
    filt = random_filter(seed, taps)
    # WHEN E is built by interconnection and by the paper's formula
    e_ic = error_system(loop, filt)
    e_paper = error_system_paper(loop, filt)
    # THEN they are the same system up to a similarity transform: same order, same response
    assert e_ic.nstates == e_paper.nstates
    r_ic, r_paper = dense_response(e_ic, OMEGA), dense_response(e_paper, OMEGA)
    tol = 1e-8 * np.abs(r_paper).max()
    np.testing.assert_allclose(r_ic, r_paper, rtol=0, atol=tol)
    # AND both equal 1 + T L
    l_resp = np.polyval(np.array(filt.taps)[::-1], np.exp(-1j * OMEGA))
    np.testing.assert_allclose(r_ic, 1 + freq_response(feedback_response(loop), OMEGA) * l_resp, rtol=0, atol=tol)
    # AND the same poles: compared through the characteristic polynomial (repeated poles of Q and of
    # the FIR's shift register are ill-conditioned as roots, not as coefficients)
    np.testing.assert_allclose(np.poly(np.asarray(e_ic.A)), np.poly(np.asarray(e_paper.A)), atol=1e-7)


def test_paper_closed_form_rejects_a_lookahead_filter():
    with pytest.raises(ValueError, match="causal L"):
        error_system_paper(make_loop("delay"), random_filter(0, 4, lookahead=2))


@pytest.mark.parametrize("loop_kind", ["delay", "lowpass", "flight"])
@pytest.mark.parametrize("seed,taps,lookahead", [(3, 1, 0), (4, 8, 0), (5, 8, 4), (6, 30, 15)])
def test_e_at_minus_one_is_one_for_any_filter(loop_kind, seed, taps, lookahead):
    # GIVEN any filter (random taps, causal or look-ahead)
    loop = make_loop(loop_kind)
    filt = random_filter(seed, taps, lookahead)
    # WHEN E (or z^-p E) is evaluated at z = -1
    value = complex(error_system(loop, filt)(-1.0)) * (-1.0) ** lookahead
    # THEN E(-1) = 1: the sampling zero of the double integrator, whatever L is
    assert value.real == pytest.approx(1.0, abs=1e-8)
    assert abs(value.imag) < 1e-8


def test_lookahead_error_system_matches_the_time_shifted_filter(box_dp):
    # GIVEN a look-ahead filter and e_p
    loop = make_loop("delay")
    filt = random_filter(7, 10, lookahead=5)
    e_p = predicted_error(loop, box_dp)
    # WHEN the feed-forward d_f(k) = sum_j l_j e_p(k + p - j) is applied to the nominal loop with w = d_p
    first, d_f = filt.apply(e_p)
    n = d_f.size
    w = np.concatenate([np.zeros(-first), box_dp, np.zeros(n + first - box_dp.size)])
    e_direct = simulate(loop.closed_loop(), np.column_stack([w, d_f]))[:, 0]
    # THEN it reproduces the error system's prediction sample for sample
    np.testing.assert_allclose(error_sequence(error_system(loop, filt), filt, e_p), e_direct, atol=1e-9)


# --------------------------------------------------------------------------- synthesis and certificate
@pytest.mark.parametrize("kind", ["causal", "lookahead"])
def test_the_cutting_planes_reach_the_whole_programmes_optimum(monkeypatch, box_dp, kind):
    # GIVEN the linear programmes of a synthesis as the flights make it (the loop with the motor lag,
    # 60 taps: companion.idob.synthesis_params), nothing solved before. (On the lag-free loop the
    # look-ahead's in-band optimum, about 2e-8, is within HiGHS's tolerances: there the cutting
    # planes find another optimal point of the same bound; docs/benchmarks.md.)
    from scipy.optimize import linprog

    from companion.control import synthesis

    monkeypatch.setattr(synthesis, "_SOLVED", type(synthesis._SOLVED)())
    programmes = []
    solve = synthesis._linprog_rows

    def recorded(*args):
        res = solve(*args)
        programmes.append((args, res))
        return res

    monkeypatch.setattr(synthesis, "_linprog_rows", recorded)
    loop = flight_tracking_loop(actuator_time_constant_s=0.03)
    params = (SynthesisParams(kind="causal", taps=60, gamma_cap=1.24, band_slack=1.0, energy_fraction=0.995)
              if kind == "causal" else SynthesisParams(kind=kind, taps=60))
    synthesis.synthesize_filter(loop, predicted_error(loop, box_dp), params)
    assert len(programmes) >= 2
    for (cost, a_ub, b_ub, bounds, start), res in programmes:
        # WHEN each is solved on all its rows
        whole = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
        # THEN the cutting planes found a point feasible for every row (within HiGHS's primal
        # feasibility tolerance, 1e-7, as the whole programme's own solution), with the same optimum
        # to that tolerance (the objective is a bound in those rows)
        assert res.status == 0 and whole.status == 0 and start.sum() < a_ub.shape[0] / 4
        assert np.max(a_ub @ res.x - b_ub) <= 1e-7
        assert res.fun == pytest.approx(whole.fun, rel=1e-8, abs=1e-7)


def test_causal_certificate_meets_the_acceptance_thresholds(causal_plan):
    c = causal_plan.certificate
    assert c.filter_kind == "causal" and c.lookahead_steps == 0
    assert c.stable and c.max_abs_eig < 1.0
    assert c.gamma <= 1.25
    assert c.in_band_max_abs_e <= 0.05
    assert c.predicted_ratio <= 0.05
    assert c.passed and c.failures == ()
    # the two H-infinity computations agree
    assert c.gamma_slycot is not None and abs(c.gamma_slycot - c.gamma_grid) <= 1e-3


def test_lookahead_filter_beats_the_causal_one(causal_plan, lookahead_plan):
    c, la = causal_plan.certificate, lookahead_plan.certificate
    assert la.passed
    assert la.gamma <= 1.02
    assert la.predicted_ratio < 0.1 * c.predicted_ratio
    assert lookahead_plan.first_step == -la.lookahead_steps < 0


@pytest.mark.parametrize("plan_name", ["causal_plan", "lookahead_plan"])
def test_certificate_states_the_in_band_bound_not_gamma_below_one(plan_name, request):
    c = request.getfixturevalue(plan_name).certificate
    # THEN E(-1) = 1 and gamma >= 1: the paper's gamma < 1 is impossible, and the note says so
    assert c.e_at_minus_one == pytest.approx(1.0, abs=1e-8)
    assert c.gamma >= 1.0 - 1e-9
    assert "gamma < 1 cannot hold" in c.note and "in-band" in c.note
    # AND the band holds e_p's energy below ~1-2 Hz
    assert 0.0 <= c.band_low_hz < c.band_high_hz < 5.0


def test_plan_reproduces_the_predicted_error_in_the_nominal_loop(causal_plan):
    # GIVEN the plan's d_f on the grasp-indexed steps
    loop = flight_tracking_loop()
    n = len(causal_plan.d_p_n)
    d_f = causal_plan.feedforward_window(0, n)
    # WHEN the nominal loop flies d_p with it
    e = simulate(loop.closed_loop(), np.column_stack([np.asarray(causal_plan.d_p_n), d_f]))[:, 0]
    # THEN the error is the certificate's prediction, far below e_p
    np.testing.assert_allclose(e, np.asarray(causal_plan.e_m)[:n], atol=1e-9)
    ratio = np.linalg.norm(e) / np.linalg.norm(causal_plan.e_p_m)
    assert ratio == pytest.approx(causal_plan.certificate.predicted_ratio, rel=1e-6)


def test_feedforward_indexing(lookahead_plan):
    p = lookahead_plan
    assert p.feedforward_at(p.first_step - 1) == 0.0
    assert p.feedforward_at(p.last_step + 1) == 0.0
    assert p.feedforward_at(p.first_step) == p.d_f_n[0]
    assert p.feedforward_at(0) == p.d_f_n[-p.first_step]
    window = p.feedforward_window(p.first_step - 3, 6)
    np.testing.assert_array_equal(window, [0.0, 0.0, 0.0, *p.d_f_n[:3]])
    # the grasp-side feed-forward pushes up (d_f negative, like the box) during the grasp transient
    assert min(p.d_f_n[: 150 - p.first_step]) < -0.05


def test_certificate_json_round_trip(causal_plan):
    data = json.loads(causal_plan.certificate.to_json())
    assert data["passed"] is True
    assert data["thresholds"] == {"gamma_max": 1.25, "in_band_max_abs_e": 0.05, "ratio_max": 0.05}
    assert data["e_at_minus_one"] == pytest.approx(1.0)
    plan = json.loads(json.dumps(causal_plan.to_dict()))
    assert plan["first_step"] == 0 and len(plan["d_f_n"]) == len(causal_plan.d_f_n)


def test_tightened_thresholds_fail_with_reasons(causal_plan):
    # GIVEN the causal filter and thresholds it cannot meet
    loop = flight_tracking_loop()
    thr = CertificateThresholds(gamma_max=1.0, in_band_max_abs_e=1e-4, ratio_max=1e-4)
    # WHEN certified
    c = certify(loop, causal_plan.filter, np.asarray(causal_plan.e_p_m), thresholds=thr)
    # THEN it fails and says why, check by check
    assert not c.passed
    assert [f.split(" ")[0] for f in c.failures] == ["gamma", "in-band", "predicted"]


def test_slycot_failure_falls_back_to_the_grid(monkeypatch, causal_plan):
    # GIVEN slycot's norm raising
    def broken(*args, **kwargs):
        raise RuntimeError("ab13dd: simulated failure")

    monkeypatch.setattr(cert_mod, "hinf_norm_slycot", broken)
    monkeypatch.setattr(cert_mod, "_NORMS", type(cert_mod._NORMS)())  # nothing computed before
    # WHEN certified
    c = certify(flight_tracking_loop(), causal_plan.filter, np.asarray(causal_plan.e_p_m))
    # THEN gamma comes from the grid, and the certificate says so
    assert c.gamma_slycot is None
    assert c.gamma == c.gamma_grid == pytest.approx(causal_plan.certificate.gamma, abs=1e-3)
    assert "grid only" in c.gamma_method and "simulated failure" in c.gamma_method


def test_an_unstable_loop_is_reported_not_certified(box_dp):
    # GIVEN a destabilising controller (negative gains)
    loop = TrackingLoop.build(plant=nominal_plant(M_KG, TS_S), controller=linearised_z_controller(M_KG, -1.0, -1.0, TS_S),
                              q_filter=delay_q(), plant_inverse=double_difference_d(), ts_s=TS_S)
    filt = random_filter(0, 4)
    # WHEN certified on a short e_p
    c = certify(loop, filt, np.sin(np.arange(200) * 0.05))
    # THEN it fails on stability, and its JSON stays strict (gamma not computed: null)
    assert not c.stable and not c.passed
    assert c.failures[0].startswith("E unstable")
    assert json.loads(c.to_json())["gamma"] is None


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("d_p,match", [
    (np.array([0.0, np.nan, 1.0]), "finite"),
    (np.zeros(100), "identically zero"),
    (np.array([1.0]), "at least 2"),
])
def test_design_feedforward_rejects_bad_disturbances(d_p, match):
    with pytest.raises(ValueError, match=match):
        design_feedforward(d_p, make_loop("delay"))


@pytest.mark.parametrize("mapping,match", [
    ({"kind": "acausal"}, "kind"),
    ({"taps": 1}, "taps"),
    ({"kind": "causal", "lookahead_steps": 3}, "causal"),
    ({"gamma_cap": 0.9}, "gamma_cap"),
    ({"bogus": 1}, "unknown key"),
])
def test_synthesis_params_are_validated(mapping, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(SynthesisParams, mapping)


def test_tracking_loop_rejects_inconsistent_blocks():
    with pytest.raises(ValueError, match="inconsistent shapes"):
        TrackingLoop.build(plant=nominal_plant(M_KG, TS_S), controller=linearised_z_controller(M_KG, 1, 1, TS_S),
                           q_filter=(np.zeros((1, 1)), np.ones((2, 1)), np.ones((1, 1)), np.zeros((1, 1))),
                           plant_inverse=double_difference_d(), ts_s=TS_S)
    with pytest.raises(ValueError, match="sample time"):
        TrackingLoop.build(plant=nominal_plant(M_KG, 0.02), controller=linearised_z_controller(M_KG, 1, 1, TS_S),
                           q_filter=delay_q(), plant_inverse=double_difference_d(), ts_s=TS_S)


# --------------------------------------------------------------------------- actuator lag in G_n
def test_lagged_plant_error_system_is_one_plus_t_l():
    # GIVEN G_n with a 30 ms motor lag (inputs [u, d]) and a filter
    loop = flight_tracking_loop(actuator_time_constant_s=0.03)
    filt = random_filter(8, 6)
    # WHEN E is built by interconnection
    e_sys = error_system(loop, filt)
    # THEN it is 1 + T L (T from d_f through the motors), and the paper's closed form, which has
    # u and d share G_n's input, refuses this plant
    l_resp = np.polyval(np.array(filt.taps)[::-1], np.exp(-1j * OMEGA))
    t_resp = dense_response(feedback_response(loop), OMEGA)
    np.testing.assert_allclose(dense_response(e_sys, OMEGA), 1 + t_resp * l_resp, rtol=0,
                               atol=1e-8 * np.abs(1 + t_resp * l_resp).max())
    with pytest.raises(ValueError, match="closed form"):
        error_system_paper(loop, filt)


def test_lagged_plant_steady_state_and_lag():
    # GIVEN the lagged plant, WHEN a unit thrust step is applied for 1 s
    g = nominal_plant(M_KG, TS_S, 0.03)
    y = simulate(g, np.column_stack([np.ones(100), np.zeros(100)]))
    # THEN vz ends near t/m minus the lag's 30 ms, and the disturbance input acts without lag
    assert y[-1, 1] == pytest.approx((1.0 - 0.03) / M_KG, rel=0.02)
    y_d = simulate(g, np.column_stack([np.zeros(100), np.ones(100)]))
    assert y_d[-1, 1] == pytest.approx(1.0 / M_KG, rel=0.02)
    with pytest.raises(ValueError, match="actuator_time_constant_s"):
        nominal_plant(M_KG, TS_S, -0.01)


# --------------------------------------------------------------------------- the stub's nonlinear dynamics
@pytest.fixture(scope="module")
def offline_runs(box_dp):
    import dataclasses

    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import SensorNoise, StubParams

    # Noise-free stub: the comparison is about the disturbance response, not sensor noise.
    stub = dataclasses.replace(StubParams(), sensors=SensorNoise.none())
    tau = stub.airframe.motor_time_constant_s
    fly = dict(duration_s=20.0, t_grasp_s=5.0, t_release_s=15.0, payload_mass_kg=0.5)
    base = simulate_payload_hover(None, stub, 0, **fly)
    out = {"base": base}
    for kind in ("causal", "lookahead"):
        plan = design_feedforward(box_dp, flight_tracking_loop(actuator_time_constant_s=tau),
                                  params=SynthesisParams(kind=kind))
        run = simulate_payload_hover(None, stub, 0, feedforward_grasp_n=plan.d_f_n,
                                     feedforward_lead_steps=-plan.first_step, **fly)
        out[kind] = (plan, run)
    return out


def test_nominal_system_predicts_the_stub_flight(offline_runs):
    # GIVEN the conventional-DOB flight of the stub (nonlinear, motors, attitude loop) with a 0.5 kg box
    base = offline_runs["base"]
    plan, _ = offline_runs["causal"]
    k = base.k_grasp
    e_meas = base.e_z_m[k:]
    e_pred = np.asarray(plan.e_p_m)[: e_meas.size]
    # THEN the nominal tracking system (with the motor lag) predicts e_p to a few per cent
    assert np.linalg.norm(e_meas - e_pred) < 0.05 * np.linalg.norm(e_meas)


@pytest.mark.parametrize("kind", ["causal", "lookahead"])
def test_offline_flight_ratio_is_within_a_factor_two_of_the_prediction(offline_runs, kind):
    # GIVEN the plan flown on the stub
    base = offline_runs["base"]
    plan, run = offline_runs[kind]
    window = slice(base.k_grasp + plan.first_step, None)
    # WHEN the measured ||e|| / ||e_p|| is formed from the flights with and without d_f
    measured = np.linalg.norm(run.e_z_m[window]) / np.linalg.norm(base.e_z_m[window])
    predicted = plan.certificate.predicted_ratio
    # THEN it is within a factor 2 of the certificate's prediction, and the dip is mostly gone
    assert predicted / 2 <= measured <= 2 * predicted
    assert np.abs(run.e_z_m[window]).max() < 0.15 * np.abs(base.e_z_m[window]).max()
    assert not run.crashed


def test_paper_condition_note_follows_the_error_system(offline_runs):
    # GIVEN a look-ahead filter on the lagged plant (non-causal E, no sampling zero at -1)
    plan, _ = offline_runs["lookahead"]
    c = plan.certificate
    # THEN E(-1) is not forced to 1, and the note reports the paper's condition as it is
    assert abs(c.e_at_minus_one - 1.0) > 1e-3
    assert "cannot hold" not in c.note
    assert ("holds" if c.gamma < 1 else "fails") in c.note
    # AND for the causal filter on the same plant the direct term still rules gamma < 1 out
    causal, _ = offline_runs["causal"]
    assert "D_E = 1" in causal.certificate.note and causal.certificate.gamma >= 1.0


# --------------------------------------------------------------------------- properties
@settings(max_examples=25, deadline=None, derandomize=True)
@given(taps=st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=1, max_size=16),
       lookahead=st.integers(0, 8))
def test_property_e_at_minus_one_and_filter_application(taps, lookahead):
    # GIVEN any FIR and look-ahead on the paper's loop (delay Q, double-difference D)
    loop = make_loop("delay")
    filt = LearningFilter(taps=tuple(taps), lookahead_steps=lookahead, ts_s=TS_S)
    e_sys = error_system(loop, filt)
    # THEN E(-1) = 1
    assert complex(e_sys(-1.0)) * (-1.0) ** lookahead == pytest.approx(1.0, abs=1e-6 * (1 + max(map(abs, taps))))
    # AND applying the filter in time matches its definition d_f(k) = sum_j l_j e_p(k + p - j)
    e_p = np.sin(np.arange(40) * 0.3) * np.exp(-np.arange(40) / 15.0)
    first, d_f = filt.apply(e_p)
    assert first == -lookahead and d_f.size == e_p.size + lookahead
    for i in (0, 7, d_f.size - 1):
        k = i + first
        want = sum(l * (e_p[k + lookahead - j] if 0 <= k + lookahead - j < e_p.size else 0.0)
                   for j, l in enumerate(taps))
        assert d_f[i] == pytest.approx(want, abs=1e-9 * (1 + sum(map(abs, taps))))


# --------------------------------------------------------------------------- the plan's end
@pytest.mark.parametrize("tail", ["hold", "zero"])
def test_lookahead_plan_apply_tail(tail):
    # GIVEN a look-ahead filter and an e_p that has not quite settled at its end
    filt = random_filter(3, 10, lookahead=5)
    e_p = np.full(30, 1e-3)
    # WHEN it is applied with the end zero-padded or held
    _first, d_f = filt.apply(e_p, tail=tail)
    # THEN holding keeps d_f at its steady value to the end; zero padding shows the edge
    steady = sum(filt.taps) * 1e-3
    edge = abs(d_f[-1] - steady)
    assert (edge < 1e-12) if tail == "hold" else (edge > 1e-6)


def test_apply_rejects_an_unknown_tail():
    with pytest.raises(ValueError, match="tail must be 'zero' or 'hold'"):
        random_filter(3, 10, lookahead=5).apply(np.ones(20), tail="mirror")


def test_flight_plan_hovering_long_after_the_grasp_never_kicks():
    # GIVEN the flight's look-ahead plan (motor lag in G_n, as companion fly builds it) for a
    # 0.5 kg box carried 10 s
    from companion.control.pipeline import PipelineConfig
    from companion.idob import PlanFeedforward

    cfg = PipelineConfig()
    loop = flight_tracking_loop(cfg, actuator_time_constant_s=cfg.vehicle.motor_time_constant_s)
    d_p = DisturbanceProfile().box_force_n(0.5, ts_s=loop.ts_s, t_carry_s=10.0)
    plan = design_feedforward(d_p, loop, params=SynthesisParams(kind="lookahead"))
    ff = PlanFeedforward(plan, carry_steps=round(10.0 / loop.ts_s))
    steady_n = float(np.max(np.abs(d_p)))
    # WHEN the vehicle hovers 40 s after the grasp command (the release sent at 10 s)
    carry = round(10.0 / loop.ts_s)
    k = np.arange(-50, round(40.0 / loop.ts_s))
    d_f = np.array([ff.value(int(i), None if i < carry else int(i - carry)) for i in k])
    # THEN |d_f| never exceeds the box's steady weight (plus 5 %), and 5 s after the release it
    # stays below 1 % of it up to 40 s (no kick where the plan ends, ~26 s after the grasp)
    assert np.max(np.abs(d_f)) <= 1.05 * steady_n
    late = d_f[k * loop.ts_s >= 15.0]
    assert np.max(np.abs(late)) < 0.01 * steady_n
    assert plan.last_step * loop.ts_s < 40.0  # the plan really ends inside the window checked
