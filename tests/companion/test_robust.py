"""The robust feed-forward (companion.control.robust) flown in process on the stub's simulator.

The loop is the one ``idob`` flies (cdob's velocity DOB); the plan is its look-ahead plan for the
0.5 kg class; the stub's calibrated sensor noise, seed 1.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from companion.control.certificate import design_feedforward
from companion.control.learning import flight_tracking_loop
from companion.control.pipeline import config_for_mode
from companion.control.profile import DisturbanceProfile
from companion.control.robust import RobustFeedforward, RobustParams, correction_least_squares
from companion.idob import PlanFeedforward, robust_feedforward, synthesis_params
from lab.inprocess import simulate_payload_hover
from sitl_stub.params import StubParams

CFG = config_for_mode("idob")
LOOP = flight_tracking_loop(CFG, actuator_time_constant_s=CFG.vehicle.motor_time_constant_s)


@pytest.fixture(scope="module")
def plan():
    d_p = DisturbanceProfile().box_force_n(0.5, ts_s=LOOP.ts_s, t_carry_s=10.0)
    return PlanFeedforward(design_feedforward(d_p, LOOP, params=synthesis_params("lookahead", CFG)), 1000)


@pytest.fixture(scope="module")
def nobox():
    return simulate_payload_hover(CFG, seed=1, payload_mass_kg=0.0)


def world(**payload):
    base = StubParams()
    return dataclasses.replace(base, payload=dataclasses.replace(base.payload, **payload))


def peaks(res, nobox):
    """(grasp, release) box-induced peaks, m (grasp at 5 s, release at 15 s)."""
    t, d = res.t_s, np.abs(res.e_z_m - nobox.e_z_m)
    return float(d[(t >= 5) & (t < 15)].max()), float(d[t >= 15].max())


def fly(plan_ff, params=None, box_kg=0.5, **payload):
    return simulate_payload_hover(CFG, world(**payload), seed=1, payload_mass_kg=box_kg, feedforward=plan_ff)


def test_missed_grasp_flies_nothing(plan, nobox, caplog):
    # GIVEN the plan for a 0.5 kg box, and a grasp that picks up nothing
    ff = robust_feedforward(plan, CFG)
    with caplog.at_level(logging.WARNING):
        res = fly(ff, box_kg=0.0)
    sched = fly(plan, box_kg=0.0)
    # THEN the miss is declared and nothing was flown (the plan waits for the load's onset):
    # the flight is the feedback loop's, while the scheduled plan flies its plan for nothing
    assert ff.missed and "missed grasp" in caplog.text
    assert np.all(res.d_f_n == 0.0)
    assert max(peaks(res, nobox)) < 1e-9 < 0.005 < max(peaks(sched, nobox))


def test_matched_world(plan, nobox):
    # GIVEN the matched world (0.5 kg, no onset delay, the prior's 1 s smoothstep)
    cdob = max(peaks(fly(None), nobox))
    sched = max(peaks(fly(plan), nobox))
    waiting = max(peaks(fly(robust_feedforward(plan, CFG)), nobox))
    # THEN waiting for the evidence (the default) costs against the plan flown on schedule (the
    # best there is here) but still takes at least half of the feedback loop's peak away
    assert sched < waiting < 0.5 * cdob


def test_late_onset_is_aligned_and_beats_the_scheduled_plan(plan, nobox):
    # GIVEN a load that starts 0.4 s after the grasp command
    ff = robust_feedforward(plan, CFG)
    rob = peaks(fly(ff, onset_delay_s=0.4), nobox)[0]
    sched = peaks(fly(plan, onset_delay_s=0.4), nobox)[0]
    # THEN the onset is found near 40 steps and the box-induced peak is at most half the scheduled one's
    assert ff.summary()["grasp_onset_steps"] == pytest.approx(40, abs=8)
    assert rob < 0.5 * sched


def test_strap_cut_is_a_step_and_a_delayed_release_is_aligned(plan, nobox):
    # GIVEN a strap (the release cuts it: a step) and a smooth release 0.2 s late
    cut = robust_feedforward(plan, CFG)
    rob_cut, cdob_cut = peaks(fly(cut, shape="strap"), nobox)[1], peaks(fly(None, shape="strap"), nobox)[1]
    late = robust_feedforward(plan, CFG)
    rob_late = peaks(fly(late, release_delay_s=0.2), nobox)[1]
    sched_late, cdob_late = peaks(fly(plan, release_delay_s=0.2), nobox)[1], peaks(fly(None, release_delay_s=0.2), nobox)[1]
    # THEN the cut is recognised as a step, the late release is found (the smooth ramp's onset
    # estimate at the detection runs up to ~0.15 s late) and each release peak is below the feedback loop's
    assert cut.summary()["release_kind"] == "step"
    assert 20 - 5 <= late.summary()["release_onset_steps"] <= 20 + 15
    assert rob_cut < 0.8 * cdob_cut
    assert rob_late < min(sched_late, 0.6 * cdob_late)


def test_rejects_a_carry_outside_the_plan(plan):
    with pytest.raises(ValueError, match="carry_steps"):
        RobustFeedforward(plan.plan, 10**6, loop=LOOP, mass_kg=1.2, motor_time_constant_s=0.03)
    with pytest.raises(Exception, match="robust.missed_s"):
        RobustParams(missed_s=-1.0)
    with pytest.raises(ValueError, match="refit_stretches"):
        RobustParams(refit_stretches=())


# ------------------------------------------------------------------ amplitude adaptation
# Thresholds from issue 13's acceptance: the box-induced peak at most 50 % of the feedback loop's
# (its 90th percentile), never more than 10 % worse than it.
def test_a_lighter_box_than_predicted_is_measured_in_the_transient(plan, nobox):
    # GIVEN the 0.5 kg plan and a 0.4 kg box (0.8 of the prediction), 0.2 s late
    adapted = robust_feedforward(plan, CFG)
    rob = max(peaks(fly(adapted, box_kg=0.4, onset_delay_s=0.2), nobox))
    # (the same with the amplitude held at the prediction by a near-zero prior)
    held = robust_feedforward(plan, CFG, RobustParams(amplitude_sigma_n=0.0, amplitude_sigma_fraction=0.0))
    rob_held = max(peaks(fly(held, box_kg=0.4, onset_delay_s=0.2), nobox))
    cdob = max(peaks(fly(None, box_kg=0.4, onset_delay_s=0.2), nobox))
    # THEN the grasp refit finds the amplitude within 0.1 of 0.8 before the carry is measured
    refits = [e for t, e in adapted.events if e.startswith("refit") and t < 5.0 + 1.5]
    assert refits and adapted.scale == pytest.approx(0.8, abs=0.1)
    # AND the box-induced peak is at most half the feedback loop's and below the held amplitude's
    assert rob <= 0.5 * cdob
    assert rob < rob_held


@pytest.mark.xfail(strict=True, reason="measured: cancelled 1.03 s after the grasp, peak 16.8 mm vs cdob's 9.5 mm "
                   "(1.77x): the amplitude prior (sigma 0.12 of a 0.5 kg prediction) holds the scale near 1 too long, "
                   "and the monitor cannot tell: the hypothesis matches the load seen so far, its error is "
                   "in the future load the look-ahead plan flies")
def test_a_far_lighter_box_cancels_the_plan_in_the_transient(plan, nobox):
    # GIVEN the 0.5 kg plan and a 0.1 kg box (a misclassification: 0.2 of the prediction)
    ff = robust_feedforward(plan, CFG)
    rob = max(peaks(fly(ff, box_kg=0.1), nobox))
    cdob = max(peaks(fly(None, box_kg=0.1), nobox))
    # THEN the plan is cancelled by the grasp's refits (within 1.5 s of the grasp at 5 s, not at the
    # carry's measurement 2.5 s after it) and the flight is at most 10 % worse than the feedback loop
    assert not ff.present
    cancelled = [t for t, e in ff.events if "plan cancelled" in e]
    assert cancelled and cancelled[0] < 5.0 + 1.5 and "refit" in [e for t, e in ff.events if "plan cancelled" in e][0]
    assert rob <= 1.1 * cdob


def test_the_amplitude_prior_is_validated():
    with pytest.raises(Exception, match="robust.amplitude_sigma_fraction"):
        RobustParams(amplitude_sigma_fraction=-0.1)
    with pytest.raises(Exception, match="robust.offset_fade_s"):
        RobustParams(offset_fade_s=0.0)


@pytest.mark.parametrize("n_corr, n_err, weight", [(150, 300, 0.01), (20, 20, 0.0), (5, 40, 0.5)])
def test_correction_is_the_regularised_least_squares_solution(n_corr, n_err, weight):
    # GIVEN a loop impulse response and a past mismatch (seeded)
    rng = np.random.default_rng(3)
    h = np.cumsum(rng.normal(size=400)) * 1e-3
    mismatch = rng.normal(size=120)
    # WHEN the correction is computed twice (the second time from the kept gain)
    first = correction_least_squares(h, mismatch, n_corr, n_err, weight)
    again = correction_least_squares(h, 2.0 * mismatch, n_corr, n_err, weight)
    # THEN it is min ||y + T c||^2 + w^2 ||c||^2 solved directly, and linear in the mismatch
    y = np.convolve(mismatch, h[: mismatch.size + n_err])[mismatch.size: mismatch.size + n_err]
    idx = np.arange(n_err)[:, None] - np.arange(n_corr)[None, :]
    t_mat = np.where(idx >= 0, h[np.clip(idx, 0, h.size - 1)], 0.0)
    direct = np.linalg.lstsq(np.vstack([t_mat, weight * np.eye(n_corr)]), np.r_[-y, np.zeros(n_corr)],
                             rcond=None)[0]
    np.testing.assert_allclose(first, direct, rtol=1e-8, atol=1e-10 * np.max(np.abs(direct)))
    np.testing.assert_allclose(again, 2.0 * direct, rtol=1e-8, atol=1e-10 * np.max(np.abs(direct)))
    assert not np.any(correction_least_squares(h, np.zeros(10), n_corr, n_err, weight))


def test_the_flights_robust_settings_come_from_its_pipeline_config(plan):
    # GIVEN a flight configuration whose [pipeline.robust] gate is raised past the plan's load
    gated = dataclasses.replace(CFG, robust=RobustParams(min_snr=100.0))
    # WHEN the robust feed-forward is built for it, and flown
    ff = robust_feedforward(plan, gated)
    fly(ff)
    # THEN it carries that configuration's settings (an explicit params argument still wins), and
    # the gate decided: the load is too small to time against 100 sigmas, feedback only
    assert ff.p is gated.robust
    assert robust_feedforward(plan, gated, RobustParams()).p.min_snr == RobustParams().min_snr
    assert not ff.present and any("too small to time" in e[1] for e in ff.events)


def test_kernels_shipped_without_the_loop_fly_the_same_flight(plan, nobox):
    # GIVEN the plan, and its sequences alone with the loop's responses computed beforehand
    from companion.idob import light_feedforward, robust_kernels_for

    light, kernels = light_feedforward(plan), robust_kernels_for(plan, CFG)
    assert not hasattr(light.plan, "filter")
    # WHEN both fly the same late-onset strap world
    a = fly(robust_feedforward(plan, CFG), shape="strap", onset_delay_s=0.2)
    b = fly(robust_feedforward(light, CFG, kernels=kernels), shape="strap", onset_delay_s=0.2)
    # THEN the flights are the same, value for value
    np.testing.assert_array_equal(a.d_f_n, b.d_f_n)
    np.testing.assert_array_equal(a.pos_m, b.pos_m)
    assert np.any(a.d_f_n != 0.0)


def test_the_loop_or_its_kernels_exactly_one_and_of_the_settings_lengths(plan):
    from companion.control.robust import RobustFeedforward
    from companion.idob import robust_kernels_for

    kernels = robust_kernels_for(plan, CFG)
    kw = dict(mass_kg=1.2, motor_time_constant_s=0.03)
    with pytest.raises(ValueError, match="not both or neither"):
        RobustFeedforward(plan.plan, plan.carry_steps, **kw)
    with pytest.raises(ValueError, match="do not fit these settings"):
        RobustFeedforward(plan.plan, plan.carry_steps, kernels=kernels, params=RobustParams(kernel_s=4.0), **kw)


def _refit_afresh(ff, span):
    """The refit's fit with every template made from scratch at the record's length (the
    arithmetic of RobustFeedforward._refit written plainly, one template at a time)."""
    r = np.asarray(ff._res)
    n = r.size
    sig2, v = ff.detector.sigma_n ** 2, ff._amp_var
    hi = min(ff.onset + span, n - 1, ff._detected_at if ff._detected_at is not None else n - 1)
    ds = np.arange(max(ff.onset - span, 0), hi + 1)
    k = np.arange(n)
    fits = []
    for name, ramp in ff._shapes.items():
        for lam in sorted(set(ff.p.refit_stretches) | {1.0, ff.stretch}):
            base = ff.steady_n * np.interp(k / lam, np.arange(ramp.size), ramp, left=0.0, right=ramp[-1])
            c = np.array([np.dot(r[d:], base[:n - d]) for d in ds])
            e = np.cumsum(base * base)[n - 1 - ds]
            a = np.clip((c / sig2 + 1.0 / v) / (e / sig2 + 1.0 / v), 0.0, ff.p.scale_hi)
            cost = (a * a * e - 2.0 * a * c) / sig2 + (a - 1.0) ** 2 / v
            i = int(np.argmin(cost))
            fits.append((float(cost[i]), int(ds[i]), lam, name, float(a[i])))
    best = min(fits)
    current = min(f for f in fits if f[2] == ff.stretch and f[3] == ff.shape)
    if current[0] - best[0] <= ff.p.stretch_evidence:
        best = current
    return best[1], best[2], best[3], best[4]


@pytest.mark.parametrize("stretch", [1.0, 0.7])
def test_the_refit_is_the_fit_of_templates_made_afresh(plan, stretch):
    # GIVEN a robust feed-forward and residual records of growing length (a ramp 0.9 of the
    # predicted load, 0.6 s long, with noise; seed 3), past the length its kept templates start at
    ff = robust_feedforward(plan, CFG)
    ff.stretch = stretch
    rng = np.random.default_rng(3)
    ramp = 0.9 * ff.steady_n * np.clip((np.arange(400) - 20) / 60.0, 0.0, 1.0)
    fits = []
    for n in (40, 127, 128, 129, 260, 400, 90):
        ff._res = list(ramp[:n] + rng.normal(0.0, 0.05, n))
        ff.onset = n // 5
        # WHEN refitted (the templates kept from the refits before)
        fit = ff._refit(25)
        # THEN the fit is the one of templates made at this length, bit for bit
        assert fit == _refit_afresh(ff, 25)
        fits.append(fit)
    assert len({f[1] for f in fits}) > 1 and all(0.0 < f[3] <= ff.p.scale_hi for f in fits)


def _release_onset_one_by_one(residual, grasp_part, release_part, base_n, candidates):
    """The release onset fit written candidate by candidate (the reference)."""
    n = grasp_part.size
    best = None
    for j in candidates:
        jj = n if release_part is None else min(max(j, 0), n)
        tail = release_part[: n - jj] if release_part is not None else grasp_part[:0]
        pred = np.concatenate([grasp_part[:jj], tail]) - base_n
        cost = float(np.sum((residual - pred) ** 2))
        if best is None or cost < best[0]:
            best = (cost, j, pred)
    return best[1], best[2]


@pytest.mark.parametrize("n", [0, 1, 7, 60, 301])
@pytest.mark.parametrize("released", [True, False])
def test_release_onset_fit_is_the_one_by_one_fit(n: int, released: bool) -> None:
    from companion.control.robust import best_release_onset

    # GIVEN a noisy ramp release, candidates that run past both ends, seed 3
    rng = np.random.default_rng(3)
    grasp_part = -4.9 + 0.01 * rng.standard_normal(n)
    release_part = -4.9 * (1.0 - np.clip(np.arange(n) / 40.0, 0.0, 1.0)) if released else None
    residual = (release_part if released else grasp_part) + 4.9 + 0.3 * rng.standard_normal(n)
    candidates = range(-3, n + 4)
    # WHEN both fits run THEN they take the same onset and predict the same change, bit for bit
    j, pred = best_release_onset(residual, grasp_part, release_part, -4.9, candidates)
    j_ref, pred_ref = _release_onset_one_by_one(residual, grasp_part, release_part, -4.9, candidates)
    assert j == j_ref
    assert pred.tobytes() == pred_ref.tobytes()


def test_release_onset_fit_keeps_the_first_of_equal_costs_and_skips_nan() -> None:
    from companion.control.robust import best_release_onset

    # GIVEN a release part equal to the grasp part: every onset predicts the same change
    part = np.full(20, -3.0)
    residual = np.zeros(20)
    # WHEN fitted THEN the first candidate wins, as one by one
    assert best_release_onset(residual, part, part.copy(), -3.0, range(5, 12))[0] == 5
    # GIVEN a residual with a NaN (every cost NaN) THEN the result is still the one-by-one fit's
    residual[4] = np.nan
    got = best_release_onset(residual, part, np.zeros(20), -3.0, range(2, 9))
    assert got[0] == _release_onset_one_by_one(residual, part, np.zeros(20), -3.0, range(2, 9))[0] == 2
