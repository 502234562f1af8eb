"""The robust image-based feed-forward: the scheduled plan, corrected only when evidence demands.

Pure logic, no I/O. :class:`RobustFeedforward` wraps a
:class:`~companion.control.certificate.FeedforwardPlan` (one sequence from the grasp through
the release, step 0 at the grasp command) and implements the flight loop's ``Feedforward``
protocol (``value(steps_since_grasp, steps_since_release)``) plus ``observe(time_s, output)``,
which the loop calls with every step's :class:`~companion.control.pipeline.ControlOutput`.

Principle
---------
The world is described by a *hypothesis* about the load: grasp onset ``D`` (steps after the
command), time scale ``lambda``, ramp shape (the prior's, linear or exponential) and amplitude
``a`` (refitted in the transient); the carried amplitude ``s`` (measured once the carry has
settled; the difference ``a - s`` the DOB absorbed in the carry is kept through the release and
faded out slowly after it); the release onset ``D_r`` after the release command and its kind (the shape's ramp, or a step: a
strap cut), or no load at all (missed grasp). The plan is linear and time-invariant in the load
(``d_f = taps * e_p``, ``e_p`` the nominal loop's response to the load), so the ideal feed-forward
under a hypothesis is the plan's load -> ``d_f`` impulse response convolved with the
hypothesised load: exact for every onset, stretch, shape and amplitude, no re-synthesis.

By default (``wait_for_evidence``) nothing of the grasp (release) part is flown before its onset
is detected: the onset is unannounced (0-0.4 s after the command in the warehouse world), and a
plan flown on schedule for a load that comes late or never costs more than the correction after
the detection. The hypothesis changes only on evidence, each change a *re-plan*:

* **onset** (``D := D_hat``): the GLR detector (:class:`~companion.control.sync.OnsetDetector`,
  threshold 12) fires;
* **refit** (``D``, ``lambda``, shape, amplitude): every ``refit_every_s`` after the detection
  until ``adapt_fraction`` of the transient, least squares on the residual with the amplitude's
  posterior mode under a prior about the prediction (amplitude and time scale are confounded
  early: the prior holds it there); another stretch or shape only if it lowers the cost by
  ``stretch_evidence`` (hysteresis); an amplitude under ``absent_scale`` cancels the plan;
* **carried load** (``s``): the residual's mean over ``carry_average_s`` once settled (only the
  release uses it: the flown past is not re-judged);
* **release** (``D_r``, kind): two detectors armed at the release command (the shape's release
  ramp, and a step); a step is taken only if it jumped by most of the carried load within
  ``step_max_lag_s`` with the residual still at the carry level before it;
* **release refit** (``D_r``, a ramp only): every ``refit_every_s`` after the release onset's
  detection until ``adapt_fraction`` of the (stretched) transient, the least-squares onset of
  the ramp within 0.25 s of the current one over the residual since the release command (the
  ramp detector's onset estimate runs up to 0.2 s early on a slow linear release);
* **missed** (absent): no onset within ``missed_s`` of the grasp command: nothing more is flown.
* **late** (only with ``wait_for_evidence=False``, the plan flown on schedule): the load seen
  since the command falls behind the plan's (``late_margin_n_steps``, ``late_fraction``).
* **broken** (the monitor, :func:`~companion.control.sync.feedforward_harm`): while a
  hypothesis is committed and adapted (from the grasp's first refit until the carry has settled;
  after a release taken for a cut, until it has settled), the measured change of the force since
  the hypothesised start of the transient is compared with the hypothesised change: when the
  feed-forward's squared innovation exceeds the feedback baseline's (no feed-forward) by more
  than ``monitor_threshold`` standard deviations of that difference's noise, the feed-forward
  is adding error. A cut so rejected is re-hypothesised as the shape's release ramp (onset by
  least squares over the residual since the release command) if the monitor accepts that;
  otherwise the hypothesis is dropped and what was flown is undone like any re-plan's past (the
  correction below brings the feed-forward's own future error to its least-squares minimum:
  back to the feedback baseline, smoothly, the correction being regularised) and nothing more
  is re-planned. Setting ``d_f`` to zero instead is not the baseline: the DOB takes ``d_f`` as
  its own command, the response to what was flown goes on. Not monitored, as measured in the
  warehouse campaign: the detection's own hypothesis before the first refit (a strap's onset
  estimated early looks harmful for a few steps), and a release taken for the ramp (its onset
  estimate is a few steps early on fast ramps; dropping it cost more than it saved).

A gust in the carry triggers nothing: the grasp detector is disarmed after the refits, the
release detectors are armed only at the release command.

A re-plan does not only re-index the future: what was already flown under the old hypothesis
is wrong under the new one, and the tracking loop does not absorb a feed-forward error (the DOB
treats ``d_f`` as its own command). With ``T`` the linear map from ``d_f`` to the height error
(:func:`~companion.control.learning.feedback_response`), the error still to come from the past
mismatch ``Delta(k) = flown(k) - ideal(k)`` is ``y = T Delta`` (free response after now). A
correction ``c`` on the next ``correction_s`` is the regularised least-squares solution of
``min ||y + T c||^2 + w^2 ||c||^2`` over ``error_horizon_s``; the flown feed-forward is
``ideal + c``.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from typing import TYPE_CHECKING, Any, NamedTuple, Sequence

import numpy as np

from companion.control.robust_settings import RobustParams
from companion.control.sync import ForceResidual, OnsetDetector, feedforward_harm, warm_kernels

if TYPE_CHECKING:  # the loop's responses need the synthesis stack (scipy, slycot): imported only where computed
    from companion.control.learning import TrackingLoop

__all__ = ["RobustFeedforward", "RobustKernels", "RobustParams", "best_release_onset", "correction_least_squares",
           "robust_kernels"]

_LOG = logging.getLogger(__name__)


def best_release_onset(residual: np.ndarray, grasp_part: np.ndarray, release_part: np.ndarray | None,
                       base_n: float, candidates: Sequence[int]) -> tuple[int, np.ndarray]:
    """The release onset (of ``candidates``) whose predicted change fits ``residual`` best (least squares).

    Candidate ``j`` predicts ``grasp_part`` for the steps before ``j`` (clipped to ``[0, n]``) and
    ``release_part`` from there, minus ``base_n`` (the load before the command); with no release
    part (None) every candidate predicts ``grasp_part - base_n``. Of equal costs the first
    candidate wins.

    Parameters
    ----------
    residual : numpy.ndarray
        The residual change since the release command, N (``n`` steps).
    grasp_part, release_part : numpy.ndarray
        The hypothesis' load without a release and the release's load from its onset, N (``n`` each).
    base_n : float
        The load the step before the command, N.
    candidates : sequence of int
        Onsets to try, steps after the command (not empty).

    Returns
    -------
    (int, numpy.ndarray)
        The best onset and the change it predicts (``n`` steps, N).
    """
    n = grasp_part.size
    if residual.size == n and len(candidates):
        # every candidate at once; each row's sum is NumPy's pairwise sum over that row, the same
        # as the row's own sum, so the costs are those of one candidate at a time
        onsets = np.asarray(candidates)
        split = np.full(onsets.size, n) if release_part is None else np.clip(onsets, 0, n)
        m = np.arange(n)
        if release_part is None:
            pred = np.broadcast_to(grasp_part, (onsets.size, n)) - base_n
        else:
            pred = np.where(m < split[:, None], grasp_part, release_part[np.maximum(m - split[:, None], 0)]) - base_n
        cost = np.sum((residual - pred) ** 2, axis=1)
        if not np.isnan(cost).any():  # with a NaN, the loop below (its comparisons skip NaN costs)
            i = int(np.argmin(cost))  # the first of equal costs
            return int(onsets[i]), pred[i].copy()
    best = None
    for j in candidates:
        jj = n if release_part is None else min(max(j, 0), n)
        pred = np.concatenate([grasp_part[:jj], release_part[: n - jj] if release_part is not None
                               else grasp_part[:0]]) - base_n
        cost = float(np.sum((residual - pred) ** 2))
        if best is None or cost < best[0]:
            best = (cost, j, pred)
    return best[1], best[2]


def correction_least_squares(h: np.ndarray, mismatch: np.ndarray, n_corr: int, n_err: int,
                             weight: float) -> np.ndarray:
    """The correction that undoes a past feed-forward mismatch through the linear loop ``T``.

    Parameters
    ----------
    h : (N,) array
        Impulse response of ``T`` (``d_f`` -> height error, m/N), ``N >= n_err``.
    mismatch : (M,) array
        ``flown - ideal`` over the past, N, its last sample one step before the correction starts.
    n_corr, n_err : int
        Correction length and error horizon, steps (``n_corr <= n_err``).
    weight : float
        Regularisation ``w`` in ``||y + T c||^2 + w^2 ||c||^2``.

    Returns
    -------
    (n_corr,) array
        The correction ``c``, N, from the step after the mismatch's last sample.
    """
    m = np.asarray(mismatch, dtype=float)
    if m.size == 0 or not np.any(m):
        return np.zeros(n_corr)
    m = m[-h.size:]
    # y[j] = sum_i h[M + j - i] m[i] for j = 0..n_err-1 (the free response after the past)
    full = np.convolve(m, h[: m.size + n_err])
    y = full[m.size: m.size + n_err]
    return -(_correction_gain(h, n_corr, n_err, weight) @ y)


#: Gains of :func:`correction_least_squares` by (h, n_corr, n_err, weight): the problem's matrix is
#: fixed for a loop, so its least-squares solution is a fixed linear map of the free response
#: (a refit is then a product, not a 450 x 150 solve: ~8 ms each, several per flight).
_GAINS: dict[bytes, np.ndarray] = {}
_GAINS_MAX = 16


def _correction_gain(h: np.ndarray, n_corr: int, n_err: int, weight: float) -> np.ndarray:
    """``K`` with ``c = -K y``: the pseudo-inverse of ``[T; w I]``, its first ``n_err`` columns."""
    h = np.ascontiguousarray(h, dtype=float)
    key = repr((n_corr, n_err, float(weight))).encode() + h.tobytes()
    gain = _GAINS.get(key)
    if gain is None:
        idx = np.arange(n_err)[:, None] - np.arange(n_corr)[None, :]
        a = np.where(idx >= 0, h[np.clip(idx, 0, h.size - 1)], 0.0)
        gain = np.linalg.pinv(np.vstack([a, weight * np.eye(n_corr)]))[:, :n_err]
        gain.setflags(write=False)
        if len(_GAINS) >= _GAINS_MAX:
            _GAINS.pop(next(iter(_GAINS)))
        _GAINS[key] = gain
    return gain


@functools.lru_cache(maxsize=8)
def _impulse_response(loop: TrackingLoop, n: int) -> np.ndarray:
    """``T``'s impulse response (``d_f`` -> height error, m/N), ``n`` steps; shared by a loop's flights
    (the loop is compared by identity: callers reuse one loop object per configuration)."""
    from companion.control.learning import feedback_response, simulate

    impulse = np.zeros(n)
    impulse[0] = 1.0
    h = simulate(feedback_response(loop), impulse)
    h.setflags(write=False)
    return h


@functools.lru_cache(maxsize=16)
def _load_to_feedforward(plan: Any, loop: TrackingLoop, n: int) -> np.ndarray:
    """The plan's filter applied to the loop's response to a unit load impulse: load -> ``d_f``, ``n`` steps."""
    from companion.control.learning import predicted_error

    unit = np.zeros(n)
    unit[0] = 1.0
    kernel = plan.filter.apply(predicted_error(loop, unit))[1][:n]
    kernel.setflags(write=False)
    return kernel


class RobustKernels(NamedTuple):
    """The two responses a robust flight needs of its plan and loop (arrays: light to ship to a worker).

    Attributes
    ----------
    impulse_response_m_n : (N,) array
        ``T``'s impulse response, ``d_f`` -> height error (m/N), over the correction's error
        horizon plus 20 s.
    load_to_feedforward : (M,) array
        The plan's map from a unit load impulse to ``d_f`` (N/N), over ``kernel_s``.
    """

    impulse_response_m_n: np.ndarray
    load_to_feedforward: np.ndarray


def _kernel_lengths(ts_s: float, params: RobustParams) -> tuple[int, int]:
    """(impulse response, load -> ``d_f`` kernel) lengths in steps for a period and settings."""
    n_err = max(int(round(params.error_horizon_s / ts_s)), 1)
    return n_err + int(round(20.0 / ts_s)), int(round(params.kernel_s / ts_s))


def robust_kernels(plan: Any, loop: "TrackingLoop", params: RobustParams | None = None) -> RobustKernels:
    """The :class:`RobustKernels` of a plan (a ``FeedforwardPlan``: its filter is used) on its loop.

    Computed once per loop and plan (memoised; the loop is compared by identity). A process that
    is given them (:class:`RobustFeedforward`'s ``kernels``) needs neither the loop nor the plan's
    synthesis objects, nor the synthesis stack (scipy.optimize, slycot).
    """
    p = params if params is not None else RobustParams()
    n_h, n_k = _kernel_lengths(float(plan.ts_s), p)
    return RobustKernels(_impulse_response(loop, n_h), _load_to_feedforward(plan, loop, n_k))


class RobustFeedforward:
    """The plan flown on schedule, re-planned with a correction on evidence (module docstring).

    Parameters
    ----------
    plan : FeedforwardPlan or PlanSequence
        Its sequences (``ts_s``, ``first_step``, ``d_f_n``, ``d_p_n``); a ``FeedforwardPlan`` when
        ``loop`` is given (its filter makes the load -> ``d_f`` map).
    carry_steps : int
        Planned steps from the grasp command to the release command.
    loop : TrackingLoop, optional
        The nominal tracking system the plan was designed on (for ``T`` and the load -> ``d_f`` map).
    kernels : RobustKernels, optional
        Those two responses already computed (:func:`robust_kernels`, with the same ``params``):
        exactly one of ``loop`` and ``kernels``.
    mass_kg : float
        The companion's vehicle mass, kg.
    motor_time_constant_s : float
        The companion's motor lag, s.
    params : RobustParams, optional
    """

    def __init__(self, plan: Any, carry_steps: int, *, loop: "TrackingLoop | None" = None,
                 kernels: RobustKernels | None = None, mass_kg: float, motor_time_constant_s: float,
                 params: RobustParams | None = None) -> None:
        self.plan = plan
        self.p = params if params is not None else RobustParams()
        self.ts_s = float(plan.ts_s)
        self.carry_steps = int(carry_steps)
        d_p = np.asarray(plan.d_p_n, dtype=float)
        if not 0 < self.carry_steps < d_p.size:
            raise ValueError(f"carry_steps {carry_steps} outside the plan's d_p ({d_p.size} samples)")
        if (loop is None) == (kernels is None):
            raise ValueError("give the plan's loop or its kernels (robust_kernels), not both or neither")
        if loop is not None and abs(loop.ts_s - self.ts_s) > 1e-12:
            raise ValueError(f"loop period {loop.ts_s} s differs from the plan's {self.ts_s} s")
        self._d_p = d_p
        self._d_f = np.asarray(plan.d_f_n, dtype=float)
        self._first = int(plan.first_step)
        self.steady_n = float(d_p[self.carry_steps - 1])
        big = np.abs(d_p[: self.carry_steps]) >= 0.999 * abs(self.steady_n)
        self.transient_steps = max(int(np.argmax(big)) if big.any() else self.carry_steps, 1)
        # normalised shapes: the grasp ramp (0 -> 1) and the release ramp (1 -> 0), from the plan's load
        self._grasp_shape = d_p[: self.carry_steps] / self.steady_n
        j = np.arange(self.carry_steps, dtype=float) / self.transient_steps
        #: Ramp shapes (0 -> 1 over the predicted transient) the refit tries: the prior's, and the
        #: two other shapes of a gripper's load (constant rate; first-order, 95 % at the transient).
        self._shapes = {"prior": self._grasp_shape, "linear": np.clip(j, 0.0, 1.0),
                        "exponential": 1.0 - np.exp(-3.0 * j)}
        self.shape = "prior"
        self._templates: dict[tuple[str, float], tuple[np.ndarray, np.ndarray]] = {}  # _template's
        rel = d_p[self.carry_steps:] / self.steady_n
        self._release_shape = rel if rel.size else np.zeros(1)
        step = lambda s: int(round(s / self.ts_s))  # noqa: E731
        self._step = step
        self._missed = step(self.p.missed_s)
        self._tol_onset = step(self.p.onset_tolerance_s)
        self._step_lag = step(self.p.step_max_lag_s)
        self._refit_span = step(0.25)
        self._n_corr, self._n_err = max(step(self.p.correction_s), 1), max(step(self.p.error_horizon_s), 1)
        if kernels is None:
            kernels = robust_kernels(plan, loop, self.p)
        n_h, n_k = _kernel_lengths(self.ts_s, self.p)
        if kernels.impulse_response_m_n.shape != (n_h,) or kernels.load_to_feedforward.shape != (n_k,):
            raise ValueError(f"kernels of {kernels.impulse_response_m_n.shape} and {kernels.load_to_feedforward.shape} "
                             f"samples do not fit these settings ({n_h}, {n_k}): compute them with the same RobustParams")
        self._h = kernels.impulse_response_m_n
        # the plan's map load -> d_f (linear, time-invariant): d_f(k) = (K * load)(k + p)
        self._p = -self._first
        self._kernel = kernels.load_to_feedforward
        self._n = self._d_f.size + self.carry_steps      # bookkeeping length, indexed by step - first
        # the amplitude prior's variance, relative to the prediction (floored: a zero prior would freeze it)
        self._fade_start = self.transient_steps + step(self.p.settle_s)
        self._fade_len = max(step(self.p.offset_fade_s), 1)
        self._amp_var = max(math.hypot(self.p.amplitude_sigma_n / abs(self.steady_n),
                                       self.p.amplitude_sigma_fraction), 1e-3) ** 2
        self.residual = ForceResidual(mass_kg, motor_time_constant_s)
        #: The monitor's last statistic (``feedforward_harm``, standard deviations).
        self.harm = 0.0
        warm_kernels()  # the monitor's statistic is compiled: not at the grasp, in the middle of the loop
        #: First step after the monitor dropped the hypothesis, None while the hypotheses hold.
        self.faded_at: int | None = None
        self.detector = OnsetDetector(d_p[: self.carry_steps], self.ts_s, self.p.sync)
        rel_sync = dataclasses.replace(self.p.sync, window_s=self.p.release_window_s, lookback_s=0.0)
        self._rel_detectors = {
            "ramp": OnsetDetector(-self.steady_n * (1.0 - self._release_shape[: self.carry_steps]), self.ts_s, rel_sync),
            "step": OnsetDetector(np.full(self.transient_steps, -self.steady_n), self.ts_s, rel_sync)}
        # hypothesis: grasp (present, onset, stretch, scale), carried scale, release (onset, kind)
        self.present, self.onset, self.stretch, self.scale = True, 0, 1.0, 1.0
        self.carry_scale: float | None = None
        self.release_onset, self.release_kind = 0, "plan"
        self._g_rel: int | None = None
        self._detected_at: int | None = None
        self._scaled = False
        self._next_refit = 0
        self._settle_sum, self._settle_n = 0.0, 0
        self.late = False
        self.missed = False
        self.release_detected = False
        self._rel_armed = False
        self._ramp_hit: Any = None
        self._rel_res: list[float] = []     # residual minus the carry's mean, from the release command
        self._rel_refit_until = self._next_rel_refit = 0
        self._flown = np.zeros(self._n)
        self._corr = np.zeros(self._n + self._n_corr)
        self.grasp_pending = self.release_pending = bool(self.p.wait_for_evidence)
        self._ideal_arr = self._d_f.copy()              # the plan itself until the first re-plan
        self._load_arr = np.zeros(self._n) if self.grasp_pending else self.load_hypothesis()
        if self.grasp_pending:
            self._ideal_arr[:] = 0.0
        self._g: int | None = None
        self._r: int | None = None
        self._bias_n = 0.0
        self._c_obs = 0.0
        self._c_plan = 0.0
        self._res: list[float] = []         # residual minus the hover bias, from step 0
        self.events: list[tuple[float, str]] = []
        self._t = math.nan

    # ------------------------------------------------------------------ the ideal under the hypothesis
    def _shape(self, arr: np.ndarray, x: np.ndarray, before: float) -> np.ndarray:
        return np.interp(x, np.arange(arr.size), arr, left=before, right=arr[-1])

    def load_hypothesis(self) -> np.ndarray:
        """The load (N, from step 0 after the grasp command) under the current hypothesis."""
        k = np.arange(self._n, dtype=float)
        if not self.present or self.grasp_pending:
            return np.zeros(k.size)
        load = self._grasp_load(k)
        if not self.release_pending:
            k_rel = self._release_step()
            after = k >= k_rel
            load[after] = self._release_load(k[after] - k_rel)
        return load

    def _release_step(self) -> int:
        """The hypothesised release onset, steps after the grasp command."""
        return (self._g_rel if self._g_rel is not None else self.carry_steps) + self.release_onset

    def _grasp_load(self, k: np.ndarray) -> np.ndarray:
        """The grasp ramp's load (N) at steps ``k`` after the grasp command (no release)."""
        return self.scale * self.steady_n * self._shape(self._shapes[self.shape], (k - self.onset) / self.stretch, 0.0)

    def _release_load(self, m: np.ndarray) -> np.ndarray:
        """The load (N) ``m`` steps (float array, >= 0) after the hypothesised release onset."""
        carried = (self.carry_scale if self.carry_scale is not None else self.scale) * self.steady_n
        # the flown grasp level (scale) minus the carried load: the DOB has absorbed that difference
        # in the carry, so it stays in the hypothesis through the release (no step for the DOB to
        # absorb again) and fades out slowly once the release is over
        offset = (self.scale * self.steady_n - carried) * self._shape(
            np.array([1.0, 0.0]), (m - self._fade_start) / self._fade_len, 1.0)
        if self.release_kind == "step":
            return offset
        release = self._release_shape if self.shape == "prior" else 1.0 - self._shapes[self.shape]
        return offset + carried * self._shape(release, m / self.stretch, 1.0)

    def _recompute_ideal(self) -> None:
        self._load_arr = self.load_hypothesis()
        d_f = np.convolve(self._load_arr, self._kernel)[: self._n + self._p]
        self._ideal_arr = d_f[: self._n]

    def _ideal(self, g: int) -> float:
        j = g - self._first
        return float(self._ideal_arr[j]) if 0 <= j < self._ideal_arr.size else 0.0

    # ------------------------------------------------------------------ Feedforward protocol
    def value(self, steps_since_grasp: int | None, steps_since_release: int | None) -> float:
        """``d_f`` (N) at this step (see :class:`companion.flight.Feedforward`)."""
        self._g, self._r = steps_since_grasp, steps_since_release
        g = steps_since_grasp
        if g is None or g < self._first:
            return 0.0
        if steps_since_release is not None and self._g_rel is None:
            self._g_rel = g - steps_since_release
            if self._g_rel != self.carry_steps:
                self._recompute_ideal()
        out = self._ideal(g)
        j = g - self._first
        if j < self._corr.size:
            out += self._corr[j]
        if j < self._flown.size:
            self._flown[j] = out
        return float(out)

    def _replan(self, why: str) -> None:
        """Recompute the ideal and correct for what was flown under the old hypothesis (module docstring)."""
        self._recompute_ideal()
        g = self._g
        j_now = min(g - self._first + 1, self._flown.size)  # first index not yet flown
        mismatch = self._flown[:j_now] - self._ideal_arr[:j_now]
        weight = self.p.correction_weight_m_n if self._r is None else self.p.release_correction_weight_m_n
        c = correction_least_squares(self._h, mismatch, self._n_corr, self._n_err, weight)
        self._corr[j_now:] = 0.0
        end = min(j_now + c.size, self._corr.size)
        self._corr[j_now:end] = c[: end - j_now]
        self.events.append((self._t, f"{why}; correction peak {float(np.max(np.abs(c))) if c.size else 0.0:.2f} N"))
        _LOG.info("robust feed-forward re-plan at step %d: %s", g, why)

    # ------------------------------------------------------------------ measurements
    def observe(self, time_s: float, output: Any) -> None:
        """Feed one step's time (s) and ControlOutput (``vz_m_s``, ``u_applied_n``, ``valid``, ``observer_active``)."""
        self._t = float(time_s)
        if not getattr(output, "valid", False):
            return
        res = self.residual.update(time_s, output.vz_m_s, output.u_applied_n)
        if res is None or not getattr(output, "observer_active", True):
            return
        g = self._g
        if g is None or not self.present or self.faded_at is not None:
            return
        if g < 0:
            self.detector.calibrate(res)
            return
        if self._r is None and not self._scaled:
            self._grasp(g, res)
        elif self._r is None:
            self._carry(g, res)
        elif not self.release_detected:
            self._release(g, res)
        else:
            self._after_release(res)
        if self.p.monitor and self.present:
            self._monitor(g, res)

    def _monitor(self, g: int, res: float) -> None:
        """The monitor's step (module docstring, "broken"): drop the hypothesis when it adds error."""
        if self._detected_at is None and not self.late or self.grasp_pending:
            return
        span = self.stretch * self.transient_steps + self._step(self.p.settle_s)
        if self._r is None:          # the grasp: the change from no load, since the hypothesised onset
            k0 = max(self.onset, 0)
            if g > self.onset + span or (self._detected_at is not None
                                         and g < self._detected_at + self._step(self.p.refit_every_s)):
                return               # settled, or not adapted yet (the first refit judges the detection's onset)
            if len(self._res) <= g:  # the refits are over: keep the record going
                self._res.append(res - self._bias_n)
            change = np.asarray(self._res[k0: g + 1])
            predicted = self._load_arr[k0: k0 + change.size]
            sigma = self.detector.sigma_n
        else:                        # the release taken for a cut: the change from the carried load, since its onset
            if not self.release_detected or self.release_pending or self.release_kind != "step":
                return
            if len(self._rel_res) <= self._r:
                self._rel_res.append(res - self._rel_detectors["step"].mean_n)
            j0 = max(self.release_onset, 0)
            if self._r > self.release_onset + span:
                return
            k_rel = (self._g_rel if self._g_rel is not None else self.carry_steps) + j0
            change = np.asarray(self._rel_res[j0:])
            predicted = self._load_arr[k_rel: k_rel + change.size] - self._load_arr[max(k_rel - 1, 0)]
            sigma = self._rel_detectors["step"].sigma_n
        n = min(change.size, predicted.size)
        self.harm = feedforward_harm(change[:n], predicted[:n], sigma, self.p.monitor_tolerance)
        if self.harm > self.p.monitor_threshold and self._r is not None and self._release_as_ramp():
            return
        if self.harm > self.p.monitor_threshold:
            self.faded_at = g + 1
            self.detector.disarm()
            for d in self._rel_detectors.values():
                d.disarm()
            self.present = False
            self._replan(f"monitor: the hypothesis adds error ({self.harm:.1f} > {self.p.monitor_threshold:g} "
                         f"standard deviations over {n} steps): hypothesis dropped, what was flown undone")

    def _release_onset_fit(self, candidates: range) -> tuple[int, np.ndarray]:
        """Least-squares onset of the current release kind over the residual since the release command.

        Returns the onset (steps after the command) and the change it predicts from the command on.
        """
        c = np.asarray(self._rel_res)
        g_rel = self._g_rel if self._g_rel is not None else self.carry_steps
        # load_hypothesis() at the steps the cost reads, per candidate: the grasp part up to the
        # candidate's onset, then the release part from it; minus the load the step before the command
        k0 = max(g_rel - 1, 0)
        n = max(min(c.size, self._n - g_rel), 0)
        if not self.present or self.grasp_pending:
            before = np.zeros(g_rel + n - k0)
        else:
            before = self._grasp_load(np.arange(k0, g_rel + n, dtype=float))
        no_release = not self.present or self.grasp_pending or self.release_pending
        after = self._release_load(np.arange(n, dtype=float)) if not no_release else None
        return best_release_onset(c, before[g_rel - k0: g_rel - k0 + n], after, float(before[0]), candidates)

    def _release_as_ramp(self) -> bool:
        """A cut the monitor rejects: try the other release hypothesis, the shape's ramp.

        The ramp's onset is the least-squares one over the residual since the release command;
        taken (re-planned) if the monitor does not reject it too. Returns whether it was taken.
        """
        old = self.release_kind
        self.release_kind = "plan"
        j, pred = self._release_onset_fit(range(len(self._rel_res)))
        harm = feedforward_harm(np.asarray(self._rel_res)[j:], pred[j:], self._rel_detectors["step"].sigma_n,
                                self.p.monitor_tolerance)
        if harm > self.p.monitor_threshold:
            self.release_kind = old
            return False
        self.release_onset = j
        self._rel_refit_until = self._r + int(self.p.adapt_fraction * self.stretch * self.transient_steps)
        self._next_rel_refit = self._r + self._step(self.p.refit_every_s)
        self._replan(f"monitor: the cut adds error ({self.harm:.1f} > {self.p.monitor_threshold:g} standard "
                     f"deviations): release re-hypothesised as the ramp, onset {j} steps ({harm:.1f})")
        return True

    def _after_release(self, res: float) -> None:
        """After the release onset's detection: keep the record; refit a ramp's onset (like the grasp's)."""
        if self.release_pending:
            return
        r = self._r
        if len(self._rel_res) <= r:
            self._rel_res.append(res - self._rel_detectors["step"].mean_n)
        if self.release_kind != "plan" or r > self._rel_refit_until or r < self._next_rel_refit:
            return
        self._next_rel_refit = r + self._step(self.p.refit_every_s)
        span = self._refit_span
        j, _ = self._release_onset_fit(range(max(self.release_onset - span, 0),
                                             min(self.release_onset + span, len(self._rel_res) - 1) + 1))
        if abs(j - self.release_onset) > self._tol_onset:
            self.release_onset = j
            self._replan(f"release refit: ramp onset {j} steps after the command")

    def _grasp(self, g: int, res: float) -> None:
        det = self.detector
        if not det.armed and self._detected_at is None:
            det.arm()
            self._bias_n = det.mean_n
            self._res = []
            if abs(self.steady_n) < self.p.min_snr * det.sigma_n:
                det.disarm()
                self.present = False
                self.grasp_pending = False
                self._replan(f"predicted load {abs(self.steady_n):.2f} N below {self.p.min_snr:g} x the residual's "
                             f"noise {det.sigma_n:.2f} N: too small to time, feedback only")
                return
        self._res.append(res - self._bias_n)
        if self._detected_at is None and not self.late and not self.grasp_pending:
            self._c_obs += res - self._bias_n
            self._c_plan += self._d_p[g] if g < self._d_p.size else self.steady_n
            lag = (self._c_obs - self._c_plan) * (1.0 if self.steady_n < 0 else -1.0)  # shortfall
            if lag > max(self.p.late_margin_n_steps, self.p.late_fraction * abs(self._c_plan)):
                self.late = True
                self.onset = g + 1
                self._replan(f"load late: {abs(self._c_obs):.1f} of the planned {abs(self._c_plan):.1f} N*steps "
                             "seen; plan re-indexed from now")
        # after the detection the detector's refined fit is not read (the refits fit the record): not fed
        found = det.update(res) if det.armed and self._detected_at is None else None
        if found is not None:
            self._detected_at = g
            msg = (f"onset detected at step {g}, {found.onset_step} steps after the command, "
                   f"scale {found.scale:.2f}")
            self._next_refit = g + self._step(self.p.refit_every_s)
            if abs(found.onset_step - self.onset) > self._tol_onset or self.late or self.grasp_pending:
                self.grasp_pending = False
                self.onset = max(found.onset_step, 0)
                self._replan(msg)
            else:
                self.events.append((self._t, msg + " (on schedule)"))
        elif self._detected_at is not None and g >= self._next_refit:
            self._next_refit = g + self._step(self.p.refit_every_s)
            # bounded by the detection time (an onset that runs away with the data, a false alarm, must not
            # keep the refits going): the last one comes adapt_fraction of the transient after the detection
            last = g - self._detected_at > self.p.adapt_fraction * self.transient_steps
            d_hat, lam, shape, amp = self._refit(self._refit_span)
            if amp < self.p.absent_scale:  # far less load than predicted: a false alarm, or no box to speak of
                det.disarm()
                self.present = False
                self.missed = True
                self._scaled = True
                self._replan(f"refit: load {amp:.2f} of the predicted, below {self.p.absent_scale:g}: "
                             "plan cancelled")
                return
            scale = min(max(amp, self.p.scale_lo), self.p.scale_hi)
            moved = abs(d_hat - self.onset) > self._tol_onset
            rescaled = abs(scale - self.scale) > self.p.scale_tolerance
            if moved or rescaled or abs(lam - self.stretch) > 1e-9 or shape != self.shape:
                self.stretch, self.shape = lam, shape
                self.onset = d_hat if moved else self.onset
                self.scale = scale if rescaled else self.scale
                self._replan(f"refit: {shape} ramp, stretch {lam:.2f}, onset {d_hat} steps, scale {self.scale:.2f}")
            if last:
                self._scaled = True
                det.disarm()

        if self._detected_at is None and g >= self._missed:
            det.disarm()
            self.present = False
            self.missed = True
            self.grasp_pending = False
            self._replan(f"no load onset within {self.p.missed_s:.2f} s of the grasp command: missed grasp")
            _LOG.warning("robust feed-forward: missed grasp, plan cancelled")

    def _carry(self, g: int, res: float) -> None:
        """Settled carry: measure the carried load (the release's amplitude), calibrate the release detectors."""
        settled = self.onset + self.stretch * self.transient_steps + self._step(self.p.settle_s)
        if g < settled:
            return
        for det in self._rel_detectors.values():
            det.calibrate(res)
        if self._settle_n < self._step(self.p.carry_average_s):
            self._settle_sum += res - self._bias_n
            self._settle_n += 1
            if self._settle_n == self._step(self.p.carry_average_s):
                s_c = self._settle_sum / self._settle_n / self.steady_n
                if s_c < self.p.absent_scale:  # the detection was a false alarm on a missed grasp
                    self.present = False
                    self.missed = True
                    self._replan(f"carried load {s_c:.2f} of the predicted: no box, plan cancelled")
                    return
                self.carry_scale = min(max(s_c, self.p.scale_lo), self.p.scale_hi)
                self._recompute_ideal_future(g)
                self.events.append((self._t, f"carried load {s_c:.2f} of the predicted"))

    def _recompute_ideal_future(self, g: int) -> None:
        """New ideal for the steps not yet flown (the past keeps the old one: nothing to correct)."""
        old = self._ideal_arr.copy()
        self._recompute_ideal()
        j = min(g - self._first + 1, old.size)
        self._ideal_arr[:j] = old[:j]

    def _is_cut(self, found: Any, jump: float = 0.6) -> bool:
        """A step detection is a cut (not a ramp under way) if it came at most ``step_max_lag_s``
        after its onset, the residual since that onset has jumped by most of the carried load and
        the residual before it was still at the carry level."""
        o = max(found.onset_step, 0)
        pre = np.asarray(self._rel_res[max(o - self._step(0.2), 0): o])
        post = np.asarray(self._rel_res[o:])
        size = abs(self.steady_n * (self.carry_scale if self.carry_scale is not None else self.scale))
        jumped = post.size > 0 and float(np.mean(post)) * np.sign(-self.steady_n) > jump * size
        return jumped and (pre.size == 0 or abs(float(np.mean(pre))) < 0.3 * size)

    def _release(self, g: int, res: float) -> None:
        r = self._r
        dets = self._rel_detectors
        self._rel_res.append(res - dets["step"].mean_n)
        if not self._rel_armed:
            self._rel_armed = True
            for d in dets.values():
                d.arm()
        hits = []
        if dets["ramp"].armed and dets["ramp"].update(res) is not None:
            self._ramp_hit = dets["ramp"].detection
        cut = dets["step"]
        pending = False
        if cut.armed:
            cut.update(res)
            first = cut.detection
            if first is not None and len(self._rel_res) - max(cut.best.onset_step, 0) >= 3:
                # decided 3 samples after the onset (one sample is noise); a ramp in progress also
                # fits a step with a recent onset, but late and without the jump: not a cut
                if first.detected_step - first.onset_step <= self._step_lag and self._is_cut(cut.best):
                    hits.append((cut.best.statistic, "step", cut.best))
                else:
                    cut.disarm()
            pending = first is not None and cut.armed and not hits
        if not hits and not pending and self._ramp_hit is not None:
            hits.append((self._ramp_hit.statistic, "ramp", self._ramp_hit))
        if r >= self._step(self.p.release_window_s):
            for d in dets.values():
                d.disarm()
            self.release_detected = True
            self.events.append((self._t, "no release onset detected: release kept on schedule"))
            return
        if not hits:
            return
        _, kind, found = max(hits, key=lambda h: (h[1] == "step", h[0]))
        if kind != "step" and len(self._rel_res) - found.onset_step >= 5 and self._is_cut(found, 0.85):
            # the ramp template fired first on a cut (a stricter test: this path sees every ramp)
            kind = "step"
        self.release_detected = True
        self.release_pending = False
        for d in dets.values():
            d.disarm()
        self.release_onset = max(found.onset_step, 0)
        self._rel_refit_until = r + int(self.p.adapt_fraction * self.stretch * self.transient_steps)
        self._next_rel_refit = r + self._step(self.p.refit_every_s)
        self.release_kind = "step" if kind == "step" else "plan"
        self._replan(f"release onset detected at step {r} after the command: {kind}, onset {found.onset_step} steps")

    def _refit(self, span: int) -> tuple[int, float, str, float]:
        """Least-squares (onset, stretch, shape) and posterior-mode amplitude of the residual since the command.

        Onsets within ``span`` steps of the current one (and not after the detection), the
        stretches ``refit_stretches`` and the ramp shapes are tried. Each template's amplitude
        ``a`` (relative to the prediction) is the mode of its posterior under the Gaussian prior
        ``N(1, v)`` (``amplitude_sigma_*``): ``a = (c / sigma^2 + 1 / v) / (e / sigma^2 + 1 / v)``
        with ``c = <r, g>``, ``e = <g, g>`` (``g`` the template at the predicted amplitude), kept
        in ``[0, scale_hi]``; its cost is ``(a^2 e - 2 a c) / sigma^2 + (a - 1)^2 / v``. Early in
        the transient the prior holds the amplitude at the prediction (amplitude and time scale
        are confounded there), later the data decide. Another stretch or shape than the current
        one is taken only if it lowers the cost by more than ``stretch_evidence`` (no chattering
        between look-alikes).

        Returns
        -------
        (onset steps, stretch, shape name, amplitude relative to the prediction)
        """
        r = np.asarray(self._res)
        n = r.size
        sig2 = self.detector.sigma_n ** 2
        v = self._amp_var
        hi = min(self.onset + span, n - 1, self._detected_at if self._detected_at is not None else n - 1)
        ds = np.arange(max(self.onset - span, 0), hi + 1)  # the onset came before its detection
        combos = [(name, lam) for name in self._shapes
                  for lam in sorted(set(self.p.refit_stretches) | {1.0, self.stretch})]
        c = np.empty((len(combos), ds.size))  # row: <r, template shifted by d>, d in ds
        e = np.empty_like(c)                  # row: the template's energy over the steps it overlaps r
        for row, (name, lam) in enumerate(combos):
            base, energy = self._template(name, lam, n)
            c[row] = np.correlate(r, base, "full")[n - 1 + ds]
            e[row] = energy[n - 1 - ds]
        a = np.clip((c / sig2 + 1.0 / v) / (e / sig2 + 1.0 / v), 0.0, self.p.scale_hi)
        cost = (a * a * e - 2.0 * a * c) / sig2 + (a - 1.0) ** 2 / v
        best_i = np.argmin(cost, axis=1).tolist()
        fits = [(float(cost[row, i]), int(ds[i]), lam, name, float(a[row, i]))
                for row, ((name, lam), i) in enumerate(zip(combos, best_i))]
        best = min(fits)
        # hysteresis: keep the current (stretch, shape) unless another one is clearly better
        current = min(f for f in fits if f[2] == self.stretch and f[3] == self.shape)
        if current[0] - best[0] <= self.p.stretch_evidence:
            best = current
        return best[1], best[2], best[3], best[4]

    def _template(self, name: str, lam: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The refit's template of shape ``name`` at stretch ``lam`` over steps ``0 .. n - 1`` (N, at
        the predicted amplitude) and the running sum of its square (N^2, at least ``n`` long).

        Both are prefixes of arrays kept per (shape, stretch) and extended as the record grows:
        the template is evaluated step by step and the running sum is sequential, so a prefix is
        exactly what the arrays of length ``n`` would be.
        """
        kept = self._templates.get((name, lam))
        if kept is None or kept[0].size < n:
            size = max(n, 2 * kept[0].size if kept is not None else 128)
            base = self.steady_n * self._shape(self._shapes[name], np.arange(size) / lam, 0.0)
            kept = (base, np.cumsum(base * base))
            self._templates[(name, lam)] = kept
        return kept[0][:n], kept[1]

    def summary(self) -> dict:
        """JSON-ready state: the hypothesis and the events."""
        return {"present": self.present, "grasp_onset_steps": self.onset, "scale": self.scale,
                "stretch": self.stretch, "shape": self.shape, "carry_scale": self.carry_scale, "release_onset_steps": self.release_onset,
                "release_kind": self.release_kind, "detected_at_steps": self._detected_at, "late": self.late,
                "missed": self.missed, "faded_at_steps": self.faded_at, "events": list(self.events)}
