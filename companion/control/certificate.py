"""Certificate of a learning filter, and the feed-forward plan the flight uses.

Pure math, no I/O.  See :mod:`companion.control.learning` for the signals and signs.

Why not the paper's condition
-----------------------------
The paper asks for ``sup |E| < 1`` outside the unit disc.  That cannot hold: a causal
``E`` has a direct term ``D_E = 1`` (``|E| -> 1`` as ``|z| -> infinity``), and the ZOH
double integrator has a sampling zero at ``z = -1``, so ``E(-1) = 1`` for *every* ``L``.
(A look-ahead ``E`` is not causal, and with a modelled actuator lag the sampling zeros
move; ``E(-1)`` and ``gamma`` are then reported as they are, see :func:`paper_condition_note`.)  The certificate therefore states what can be shown
and what matters for the flight:

* ``E`` is stable (largest ``|eig(A_E)|`` < 1);
* ``gamma = ||E||_inf`` is modest (default <= 1.25), by slycot's ``ab13dd``
  (:func:`companion.control.lti.hinf_norm_slycot`) and independently by a dense frequency grid with local refinement
  (the two must agree within 1e-3; if slycot fails the grid value is used and the
  certificate says so);
* ``|E| <= epsilon`` (default 0.05) over the band holding ``energy_fraction`` (99.9 %) of
  ``e_p``'s energy;
* the time-domain ratio ``||e|| / ||e_p||`` obtained by running ``E`` on the actual ``e_p``
  (default <= 0.05).

Feed-forward indexing
---------------------
One plan covers the grasp *and* the release: ``d_p`` is one sequence whose sample 0 is
the control step at which the grasp command is sent (zero before it, the box's weight
while carried, back to zero after the release).  ``FeedforwardPlan.d_f_n[i]`` is the
feed-forward for control step ``first_step + i`` on that same index; a look-ahead filter
starts ``first_step = -p`` steps *before* the grasp command (it anticipates).  Outside the
plan the feed-forward is zero (:meth:`FeedforwardPlan.feedforward_at`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # optional: only a speed-up
    threadpool_limits = None

from mavkit.config import ConfigError
from companion.control.learning import (
    LearningFilter,
    TrackingLoop,
    dense_grid,
    energy_band,
    error_system,
    feedback_response,
    _tail_padding,
    freq_response,
    predicted_error,
    simulate,
)
from companion.control.lti import DigestMemo, StateSpace, digest, hinf_norm_slycot
from companion.control.plan_sequence import PlanSequence
from companion.control.synthesis import SynthesisParams, synthesize_filter

log = logging.getLogger(__name__)

__all__ = [
    "Certificate",
    "CertificateThresholds",
    "FeedforwardPlan",
    "certify",
    "design_feedforward",
    "error_sequence",
    "hinf_norm",
    "paper_condition_note",
    "wrong_prediction_bound",
]

CERTIFIED = ("Certified instead: E stable, |E| <= in-band bound over the band holding e_p's energy, "
             "gamma modest, and the predicted ||e||/||e_p|| on the actual e_p.")


def paper_condition_note(causal: bool, e_at_minus_one: float, gamma: float) -> str:
    """Why the paper's ``gamma < 1`` is, or is not, the criterion for this ``E``."""
    reasons = []
    if causal:
        reasons.append("E has direct term D_E = 1, so by the maximum modulus principle ||E||_inf >= |E(inf)| = 1")
    if abs(e_at_minus_one - 1.0) < 1e-6:
        reasons.append("E(-1) = 1 for every L (sampling zero of the ZOH double integrator at z = -1)")
    if reasons:
        return "The paper's condition gamma < 1 cannot hold: " + "; ".join(reasons) + ". " + CERTIFIED
    return (f"gamma = {gamma:.4f}: the paper's condition gamma < 1 {'holds' if gamma < 1 else 'fails'} on the "
            "unit circle for this look-ahead filter (E is not causal, so D_E = 1 does not bound it). " + CERTIFIED)


GAMMA_AGREEMENT = 1e-3


@dataclass(frozen=True)
class CertificateThresholds:
    """Pass/fail thresholds.

    Attributes
    ----------
    gamma_max : float
        Largest accepted ``||E||_inf``. Default 1.25, range >= 1.
    in_band_max_abs_e : float
        Largest accepted ``|E|`` over ``e_p``'s energy band. Default 0.05, range (0, 1].
    ratio_max : float
        Largest accepted predicted ``||e|| / ||e_p||``. Default 0.05, range (0, 1].
    """

    gamma_max: float = 1.25
    in_band_max_abs_e: float = 0.05
    ratio_max: float = 0.05

    def __post_init__(self) -> None:
        if self.gamma_max < 1.0:
            raise ConfigError("gamma_max must be >= 1 (|E(-1)| = 1 for every L)")
        if not (0.0 < self.in_band_max_abs_e <= 1.0 and 0.0 < self.ratio_max <= 1.0):
            raise ConfigError("in_band_max_abs_e and ratio_max must be in (0, 1]")


@dataclass(frozen=True)
class Certificate:
    """What was shown about ``E`` for one filter and one ``e_p`` (JSON-serialisable).

    Attributes
    ----------
    filter_kind : str
        ``"causal"`` or ``"lookahead"``.
    taps, lookahead_steps : int
        FIR length and look-ahead (samples).
    ts_s : float
        Sample time, s.
    e_states : int
        States of the realisation of ``E`` (``z^-p E`` for a look-ahead filter).
    max_abs_eig : float
        Largest ``|eig(A_E)|``; ``stable`` is ``max_abs_eig < 1``.
    gamma : float
        The H-infinity norm used for pass/fail (``gamma_slycot`` when it agrees with the grid,
        the larger of the two otherwise, the grid value if slycot failed).
    gamma_slycot : float or None
        slycot ``ab13dd`` (:func:`companion.control.lti.hinf_norm_slycot`); None if it failed.
    gamma_grid : float
        Peak of ``|E|`` over the dense grid after local refinement.
    gamma_method : str
        How ``gamma`` was obtained (says so when slycot failed or disagreed).
    gamma_peak_hz : float
        Frequency of the peak, Hz.
    band_low_hz, band_high_hz : float
        The band holding ``band_energy_fraction`` of ``e_p``'s energy, Hz.
    band_energy_fraction : float
        E.g. 0.999.
    in_band_max_abs_e : float
        Largest ``|E|`` over that band (dense grid).
    e_p_norm_m, e_norm_m : float
        2-norms of ``e_p`` and of the predicted ``e`` (m).
    predicted_ratio : float
        ``e_norm_m / e_p_norm_m``.
    e_at_minus_one : float
        ``E(-1)`` (real part; 1 for every L with the double-integrator ``G_n``).
    e_at_dc_abs : float
        ``|E(1)|``.
    thresholds : CertificateThresholds
    passed : bool
    failures : tuple of str
        One line per failed check (empty when ``passed``).
    synthesis_time_s : float
        Wall time of synthesis plus certificate, s (filled by :func:`design_feedforward`; 0 from
        :func:`certify` alone).
    note : str
        Why the paper's ``gamma < 1`` is not the criterion (or, for a look-ahead filter on a
        plant without the sampling zero at -1, whether it holds).
    """

    filter_kind: str
    taps: int
    lookahead_steps: int
    ts_s: float
    e_states: int
    max_abs_eig: float
    stable: bool
    gamma: float
    gamma_slycot: float | None
    gamma_grid: float
    gamma_method: str
    gamma_peak_hz: float
    band_low_hz: float
    band_high_hz: float
    band_energy_fraction: float
    in_band_max_abs_e: float
    e_p_norm_m: float
    e_norm_m: float
    predicted_ratio: float
    e_at_minus_one: float
    e_at_dc_abs: float
    thresholds: CertificateThresholds
    passed: bool
    failures: tuple[str, ...]
    synthesis_time_s: float
    note: str

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready mapping (non-finite numbers, e.g. gamma of an unstable E, become None)."""
        out = dataclasses.asdict(self)
        out["failures"] = list(self.failures)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}

    def to_json(self) -> str:
        """Strict JSON text (indent 2)."""
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)


def _grid_peak(sys: StateSpace, omega: np.ndarray) -> tuple[float, float]:
    """Peak of ``|sys|`` over ``omega`` (rad/sample) refined locally around the best grid points."""
    mag = np.abs(freq_response(sys, omega))
    best_val, best_w = float(mag.max()), float(omega[int(mag.argmax())])
    for i in np.argsort(mag)[-3:]:
        lo, hi = omega[max(i - 1, 0)], omega[min(i + 1, omega.size - 1)]
        if hi <= lo:
            continue
        res = minimize_scalar(lambda w: -abs(freq_response(sys, np.array([w]))[0]), bounds=(lo, hi),
                              method="bounded", options={"xatol": 1e-10})
        if -res.fun > best_val:
            best_val, best_w = float(-res.fun), float(res.x)
    return best_val, best_w


#: Norms already computed in this process, by system: the box classes' plans share one filter
#: (:func:`~companion.control.synthesis.synthesize_filter`), hence one ``E`` (bounded).
_NORMS = DigestMemo(32)


def hinf_norm(sys: StateSpace) -> tuple[float, float | None, float, str, float]:
    """``(gamma, gamma_slycot, gamma_grid, method, peak_rad_per_sample)`` of a stable SISO system.

    Computed once per system per process (memoised by its matrices).
    """
    key = digest(sys)
    norm = _NORMS.get(key)
    return norm if norm is not None else _NORMS.put(key, _hinf_norm(sys))


def _hinf_norm(sys: StateSpace) -> tuple[float, float | None, float, str, float]:
    gamma_grid, w_grid = _grid_peak(sys, dense_grid())
    try:
        g_sly, w_sly = hinf_norm_slycot(sys)
        if not math.isfinite(g_sly):
            raise ValueError("non-finite result")
    except Exception as exc:  # slycot raises its own error classes
        log.warning("slycot H-infinity norm failed (%s); using the grid", exc)
        return gamma_grid, None, gamma_grid, f"grid only (slycot ab13dd failed: {exc})", w_grid
    if abs(g_sly - gamma_grid) <= GAMMA_AGREEMENT:
        w = w_sly if math.isfinite(w_sly) else w_grid
        return g_sly, g_sly, gamma_grid, "slycot ab13dd, grid agrees within 1e-3", w
    log.warning("H-infinity norm: slycot %.6g and grid %.6g disagree; keeping the larger", g_sly, gamma_grid)
    gamma = max(g_sly, gamma_grid)
    return gamma, g_sly, gamma_grid, "max of slycot and grid (they disagree by more than 1e-3)", w_grid


def error_sequence(e_sys: StateSpace, filt: LearningFilter, e_p_m: np.ndarray, *,
                   tail: str = "zero") -> np.ndarray:
    """Predicted ``e`` from step ``-p`` to the end of ``e_p``: ``E_p`` run on ``e_p`` padded by ``p``.

    ``tail`` is how ``e_p`` continues past its end, as in :meth:`LearningFilter.apply`
    (``"zero"`` or ``"hold"``: use the same as the plan).
    """
    e_p = np.asarray(e_p_m, dtype=float)
    return simulate(e_sys, np.concatenate([e_p, _tail_padding(e_p, filt.lookahead_steps, tail)]))


def certify(loop: TrackingLoop, filt: LearningFilter, e_p_m: np.ndarray, *,
            energy_fraction: float = 0.999,
            thresholds: CertificateThresholds | None = None,
            e_sys: StateSpace | None = None, tail: str = "zero") -> Certificate:
    """Build ``E`` for ``filt`` (unless given as ``e_sys``) and check it against ``e_p``.

    See the module docstring for what is checked. ``tail`` is how ``e_p`` continues past its
    end (see :func:`error_sequence`).
    """
    thr = thresholds if thresholds is not None else CertificateThresholds()
    ts = loop.ts_s
    e_p = np.asarray(e_p_m, dtype=float)
    if e_sys is None:
        e_sys = error_system(loop, filt)
    eigs = np.linalg.eigvals(np.asarray(e_sys.A)) if e_sys.nstates else np.zeros(0)
    max_eig = float(np.max(np.abs(eigs))) if eigs.size else 0.0
    stable = max_eig < 1.0
    f_lo, f_hi = energy_band(e_p, energy_fraction, ts)
    band = np.linspace(2 * math.pi * f_lo * ts, 2 * math.pi * f_hi * ts, 2000)
    in_band = float(np.max(np.abs(freq_response(e_sys, band))))
    e = error_sequence(e_sys, filt, e_p, tail=tail)
    n_ep, n_e = float(np.linalg.norm(e_p)), float(np.linalg.norm(e))
    ratio = n_e / n_ep
    p = filt.lookahead_steps
    e_m1 = complex(e_sys(-1.0)) * (-1.0) ** p
    e_dc = abs(complex(e_sys(1.0)))
    if stable:
        gamma, g_sly, g_grid, method, w_peak = hinf_norm(e_sys)
    else:
        gamma, g_sly, g_grid, method, w_peak = math.inf, None, math.inf, "not computed: E unstable", 0.0
    failures = []
    if not stable:
        failures.append(f"E unstable: max |eig| = {max_eig:.6f} >= 1")
    if not gamma <= thr.gamma_max:
        failures.append(f"gamma = {gamma:.4f} > {thr.gamma_max}")
    if not in_band <= thr.in_band_max_abs_e:
        failures.append(f"in-band max |E| = {in_band:.4f} > {thr.in_band_max_abs_e}")
    if not ratio <= thr.ratio_max:
        failures.append(f"predicted ||e||/||e_p|| = {ratio:.4f} > {thr.ratio_max}")
    return Certificate(
        filter_kind=filt.kind, taps=len(filt.taps), lookahead_steps=p, ts_s=ts, e_states=e_sys.nstates,
        max_abs_eig=max_eig, stable=stable, gamma=float(gamma), gamma_slycot=g_sly, gamma_grid=float(g_grid),
        gamma_method=method, gamma_peak_hz=float(w_peak / (2 * math.pi * ts)), band_low_hz=f_lo,
        band_high_hz=f_hi, band_energy_fraction=energy_fraction, in_band_max_abs_e=in_band,
        e_p_norm_m=n_ep, e_norm_m=n_e, predicted_ratio=ratio, e_at_minus_one=float(e_m1.real),
        e_at_dc_abs=float(e_dc), thresholds=thr, passed=not failures, failures=tuple(failures),
        synthesis_time_s=0.0, note=paper_condition_note(p == 0, float(e_m1.real), float(gamma)),
    )


@dataclass(frozen=True)
class FeedforwardPlan(PlanSequence):
    """The feed-forward for one delivery (grasp through release) and its certificate.

    A :class:`~companion.control.plan_sequence.PlanSequence` (``ts_s``, ``first_step``,
    ``d_f_n``, ``d_p_n``: what flying it needs, :meth:`sequence`) plus its synthesis.

    Attributes
    ----------
    ts_s, first_step, d_f_n, d_p_n
        See :class:`~companion.control.plan_sequence.PlanSequence`.
    e_p_m : tuple of float
        The predicted error of the nominal tracking system (m, from step 0).
    e_m : tuple of float
        The predicted error with the feed-forward (m, from step ``first_step``).
    filter : LearningFilter
    certificate : Certificate
    """

    e_p_m: tuple[float, ...]
    e_m: tuple[float, ...]
    filter: LearningFilter
    certificate: Certificate

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping."""
        return {"ts_s": self.ts_s, "first_step": self.first_step, "d_f_n": list(self.d_f_n),
                "d_p_n": list(self.d_p_n), "e_p_m": list(self.e_p_m), "e_m": list(self.e_m),
                "filter": self.filter.to_dict(), "certificate": self.certificate.to_dict()}


def design_feedforward(d_p_n: np.ndarray, loop: TrackingLoop, *,
                       params: SynthesisParams | None = None,
                       thresholds: CertificateThresholds | None = None,
                       tail_s: float = 15.0) -> FeedforwardPlan:
    """Nominal tracking system -> ``e_p`` -> synthesised ``L`` -> ``d_f`` and certificate.

    Parameters
    ----------
    d_p_n : array_like
        Predicted input disturbance, N, z up (box negative), sample 0 at the grasp command,
        zero before it; it should cover the release (one plan per delivery).
    loop : TrackingLoop
        The nominal tracking system (build it from the flight's own blocks with
        :func:`companion.control.learning.flight_tracking_loop`).
    params : SynthesisParams, optional
        Filter kind, taps, look-ahead, grid.
    thresholds : CertificateThresholds, optional
    tail_s : float
        ``d_p`` is extended by holding its last value for this long (s, default 15, >= 0),
        so that ``e_p`` has settled before the plan ends (a truncated ``e_p`` would make
        the filter's output jump).

    Raises
    ------
    ValueError
        For an empty, non-finite or identically zero ``d_p``, or a failed synthesis.
    """
    # The matrices are small (<= ~10^4 x 60): BLAS threads only cost synchronisation here,
    # and on a shared 2-core companion board they double the wall time.
    with threadpool_limits(1) if threadpool_limits is not None else contextlib.nullcontext():
        return _design_feedforward(d_p_n, loop, params, thresholds, tail_s)


def _design_feedforward(d_p_n: np.ndarray, loop: TrackingLoop, params: SynthesisParams | None,
                        thresholds: CertificateThresholds | None, tail_s: float) -> FeedforwardPlan:
    t0 = time.perf_counter()
    prm = params if params is not None else SynthesisParams()
    d_p = np.asarray(d_p_n, dtype=float).reshape(-1)
    if d_p.size < 2 or not np.all(np.isfinite(d_p)):
        raise ValueError("d_p must hold at least 2 finite samples (N)")
    if not np.any(d_p):
        raise ValueError("d_p is identically zero: nothing to compensate")
    if not (math.isfinite(tail_s) and tail_s >= 0):
        raise ValueError(f"tail_s must be >= 0, got {tail_s}")
    d_p = np.concatenate([d_p, np.full(int(round(tail_s / loop.ts_s)), d_p[-1])])
    e_p = predicted_error(loop, d_p)
    filt = synthesize_filter(loop, e_p, prm)
    e_sys = error_system(loop, filt)
    cert = certify(loop, filt, e_p, energy_fraction=prm.energy_fraction, thresholds=thresholds, e_sys=e_sys,
                   tail="hold")
    # e_p continues past its end at its final value (it has settled to tens of micrometres): a
    # zero-padded end would make the look-ahead taps kick the vehicle at the plan's end.
    first, d_f = filt.apply(e_p, tail="hold")
    e = error_sequence(e_sys, filt, e_p, tail="hold")
    cert = dataclasses.replace(cert, synthesis_time_s=time.perf_counter() - t0)
    log.info("feed-forward plan: %s filter, gamma %.4f, in-band %.4f, ratio %.4f, %s", filt.kind, cert.gamma,
             cert.in_band_max_abs_e, cert.predicted_ratio, "pass" if cert.passed else "FAIL")
    return FeedforwardPlan(ts_s=loop.ts_s, first_step=first, d_f_n=tuple(map(float, d_f)),
                           d_p_n=tuple(map(float, d_p)), e_p_m=tuple(map(float, e_p)), e_m=tuple(map(float, e)),
                           filter=filt, certificate=cert)


def wrong_prediction_bound(plan: FeedforwardPlan, loop: TrackingLoop, profile: Any, mass_kg: float, *,
                           carry_s: float, mass_fraction: float = 0.1, onset_shift_s: float = 0.4,
                           transient_fraction: float = 0.5, points: int = 5) -> dict[str, Any]:
    """Worst error the plan can cause when the prediction is wrong within a bounded family.

    The true load is ``profile`` with the mass scaled by ``1 + f`` (``|f| <= mass_fraction``), the
    onset (and the release) shifted by ``0..onset_shift_s`` and the transient scaled by ``1 + t``
    (``|t| <= transient_fraction``), on a grid of ``points`` values per axis. For each member the
    linear tracking system gives the height error without the plan (``P d_true``) and with it
    (``P d_true + T d_f``, i.e. ``E`` acting on ``d_true - d_plan`` plus the plan's own residual).

    Returns
    -------
    dict
        ``worst_peak_with_m`` / ``worst_peak_without_m`` (largest peak ``|e|`` over the family),
        ``worst_added_m`` (largest ``peak with - peak without``: what the plan can make worse;
        negative when it helps for every member), the member that attains it, and the bounds.
    """
    import dataclasses as dc

    if not (0 <= mass_fraction < 1 and onset_shift_s >= 0 and 0 <= transient_fraction < 1 and points >= 2):
        raise ValueError("need 0 <= mass_fraction < 1, onset_shift_s >= 0, 0 <= transient_fraction < 1, points >= 2")
    ts = loop.ts_s
    d_f = np.asarray(plan.d_f_n, dtype=float)
    lead = -int(plan.first_step)
    n = d_f.size
    t_resp = feedback_response(loop)
    e_ff = simulate(t_resp, d_f)                      # T d_f from step first_step
    worst = {"worst_peak_with_m": 0.0, "worst_peak_without_m": 0.0, "worst_added_m": -math.inf, "member": None}
    for f in np.linspace(-mass_fraction, mass_fraction, points):
        for shift in np.linspace(0.0, onset_shift_s, points):
            for tf in np.linspace(-transient_fraction, transient_fraction, points):
                prof = dc.replace(profile, onset_delay_s=profile.onset_delay_s + shift,
                                  release_delay_s=profile.release_delay_s + shift,
                                  transient_s=profile.transient_s * (1 + tf))
                d_true = prof.box_force_n(mass_kg * (1 + f), ts_s=ts, t_carry_s=carry_s, n_samples=n - lead)
                e_wo = predicted_error(loop, np.concatenate([np.zeros(lead), d_true]))
                e_w = e_wo + e_ff
                pw, pwo = float(np.max(np.abs(e_w))), float(np.max(np.abs(e_wo)))
                worst["worst_peak_with_m"] = max(worst["worst_peak_with_m"], pw)
                worst["worst_peak_without_m"] = max(worst["worst_peak_without_m"], pwo)
                if pw - pwo > worst["worst_added_m"]:
                    worst["worst_added_m"] = pw - pwo
                    worst["member"] = {"mass_fraction": float(f), "onset_shift_s": float(shift),
                                       "transient_fraction": float(tf), "peak_with_m": pw, "peak_without_m": pwo}
    worst["bounds"] = {"mass_fraction": mass_fraction, "onset_shift_s": onset_shift_s,
                       "transient_fraction": transient_fraction, "points": points}
    return worst
