"""Event synchronisation: when did the box's load actually start (and stop) acting?

Pure math, no I/O. The feed-forward plan is indexed from the grasp command, but the load comes
on when the gripper has closed and the box has left the shelf: tens to hundreds of milliseconds
later, and sometimes never (a missed grasp). This module finds the actual onset from what the
control loop already has, the measured vertical velocity and the thrust it sent:

* :class:`ForceResidual` turns them into the external vertical force the vehicle feels,
  ``r(k) = m (vz(k) - vz(k-1)) / dt - (T(k-1) - m g)``, where ``T`` is the sent thrust passed
  through the motors' first-order lag. Its mean absorbs the thrust-model mismatch (estimated
  in the hover before the grasp); a box adds its (negative) weight.
* :class:`OnsetDetector` is a generalised likelihood-ratio test for a *known shape with unknown
  onset, amplitude and time scale*: the predicted load profile ``g`` (newtons, from the plan),
  shifted to every candidate onset in its window and stretched by a few factors. For each
  template the least-squares amplitude is ``s = <r~, g> / <g, g>`` and the statistic is
  ``<r~, g>^2 / (sigma^2 <g, g>)``; the detector fires when the largest statistic of the right
  sign passes ``threshold``. ``sigma`` is the residual's standard deviation, estimated online in
  the hover before the detector is armed. The best template is the onset estimate, its amplitude
  the load's scale relative to the prediction (the same fit keeps refining after detection).

Why a matched template and not a step CUSUM: a box lifted off a shelf comes on smoothly (zero
slope at the onset), so the force in the first 40 ms is a fraction of a percent of the weight;
what can be estimated well is *when the ramp started*, looking back once the ramp is visible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavkit.config import check_ranges, param
from mavkit.constants import GRAVITY_M_S2
from mavkit.jit import kernel

__all__ = ["Detection", "ForceResidual", "OnsetDetector", "SyncParams", "calibration_math", "residual_math",
           "feedforward_harm", "glr_kernel", "harm_kernel", "threshold_for_false_alarm_rate", "warm_kernels"]


@dataclass(frozen=True)
class SyncParams:
    """Settings of the onset detector.

    Attributes
    ----------
    threshold : float
        GLR statistic (a chi-square with one degree of freedom per template under no load) that
        declares an onset. Default 30, range [4, 1000]; the bench (``bench/bench_onset.py``)
        measures the false-alarm rate it gives.
    min_scale : float
        Smallest amplitude, as a fraction of the predicted load, that counts as the load. Default
        0.3, range [0, 1].
    max_scale : float or None
        Largest amplitude, as a fraction of the predicted load (None: unbounded, the classic GLR).
        With a bound the amplitude of every template is the least-squares one clipped to
        ``[min_scale, max_scale]`` and the statistic is the likelihood ratio at that amplitude,
        ``(2 s <r~, g> - s^2 <g, g>) / sigma^2``. Early in a smooth ramp a late onset with a huge
        amplitude fits as well as the true onset with the true one; bounding the amplitude to
        what the prediction allows pins the onset estimate down. Default None, range [1, 1000].
    lookback_s : float
        Candidate onsets range from ``lookback_s`` before arming. Default 0.05 s, range [0, 1].
    window_s : float
        Candidate onsets range up to this long after arming (the armed window). Default 0.8 s,
        range (0, 5].
    fit_s : float
        Residual history kept for the fit after the earliest candidate onset, s. Default 2.0,
        range (0, 10].
    calibration_tau_s : float
        Time constant of the running mean and variance of the residual before arming, s.
        Default 2.0, range (0, 60].
    min_sigma_n : float
        Floor of the residual's standard deviation, N. Default 0.05, range (0, 10].
    stretches : tuple of float
        Time-scale factors tried (1 = the predicted transient). Default (1.0,): early in a smooth
        ramp, amplitude and time scale are not separately identifiable (``s / lambda^2``).
    """

    threshold: float = param(30.0, "1", 4.0, 1000.0)
    min_scale: float = param(0.3, "1", 0.0, 1.0)
    max_scale: float | None = param(None, "1", 1.0, 1000.0)
    lookback_s: float = param(0.05, "s", 0.0, 1.0)
    window_s: float = param(0.8, "s", 0.0, 5.0, lo_open=True)
    fit_s: float = param(2.0, "s", 0.0, 10.0, lo_open=True)
    calibration_tau_s: float = param(2.0, "s", 0.0, 60.0, lo_open=True)
    min_sigma_n: float = param(0.05, "N", 0.0, 10.0, lo_open=True)
    stretches: tuple[float, ...] = (1.0,)

    def __post_init__(self) -> None:
        check_ranges(self, prefix="sync.")
        if not self.stretches or not all(0.2 <= s <= 5.0 for s in self.stretches):
            raise ValueError("sync.stretches must be a non-empty tuple of factors in [0.2, 5]")


def threshold_for_false_alarm_rate(false_alarms_per_10_min: float, params: SyncParams | None = None,
                                   ts_s: float = 0.01) -> float:
    """GLR threshold for a target false-alarm rate in hover without a load (the documented rule).

    Each armed window lasts ``lookback_s + window_s`` and tests ``N = (lookback + window steps + 1)
    * len(stretches)`` templates, each statistic chi-square with one degree of freedom under no
    load (white Gaussian residual). A rate of ``R`` false alarms per 10 minutes of armed hover is
    ``alpha = R (lookback_s + window_s) / 600`` per window; a Bonferroni split gives each template
    ``alpha / N``, so the threshold is the chi-square(1) upper quantile at ``alpha / N``. It is an
    upper bound on the rate when the residual is white (the templates overlap, so the true rate is
    lower); ``bench/bench_onset.py`` measures the real one, coloured noise and gusts included.
    """
    from scipy.stats import chi2

    p = params if params is not None else SyncParams()
    if not (math.isfinite(false_alarms_per_10_min) and false_alarms_per_10_min > 0 and ts_s > 0):
        raise ValueError(f"need a false-alarm rate > 0 and ts_s > 0, got {false_alarms_per_10_min}, {ts_s}")
    span_s = p.lookback_s + p.window_s
    n_templates = (int(round(span_s / ts_s)) + 1) * len(p.stretches)
    alpha = min(false_alarms_per_10_min * span_s / 600.0, 0.5)
    return float(chi2.isf(alpha / n_templates, 1))


def residual_math(t_prev_s: float, vz_prev_m_s: float, lagged_n: float, sent_n: float, time_s: float,
                  vz_m_s: float, mass_kg: float, tau_s: float, weight_n: float) -> tuple[float, float]:
    """One period of :class:`ForceResidual` on floats (``time_s > t_prev_s``, every input finite).

    ``lagged_n`` is the motors' lagged thrust and ``sent_n`` the thrust sent at the previous step
    (N). Returns ``(residual N over the period, lagged thrust N at its end)``. The class and the
    compiled quiet steps of :mod:`companion.control.robust_quiet` both run this source.
    """
    dt = time_s - t_prev_s
    a = math.exp(-dt / tau_s) if tau_s > 0 else 0.0
    # mean lagged thrust over the period (exact for a first-order lag and a held input)
    frac = (1.0 - a) * tau_s / dt if tau_s > 0 else 1.0
    mean_thrust = sent_n + (lagged_n - sent_n) * frac
    lagged = sent_n + (lagged_n - sent_n) * a
    return mass_kg * (vz_m_s - vz_prev_m_s) / dt - (mean_thrust - weight_n), lagged


def calibration_math(n_cal: int, mean_n: float, var_n2: float, residual_n: float,
                     weight_floor: float) -> tuple[float, float]:
    """:meth:`OnsetDetector.calibrate`'s running mean (N) and variance (N^2) after its ``n_cal``-th
    sample (``residual_n``, finite); the weight is ``max(1 / n_cal, weight_floor)``."""
    w = max(1.0 / n_cal, weight_floor)
    d = residual_n - mean_n
    return mean_n + w * d, (1.0 - w) * (var_n2 + w * d * d)


class ForceResidual:
    """The external vertical force the vehicle feels, from velocity and the thrust sent.

    Parameters
    ----------
    mass_kg : float
        The companion's vehicle mass, kg (> 0).
    motor_time_constant_s : float
        First-order motor lag, s (>= 0).
    gravity_m_s2 : float
        g, m/s^2.
    """

    def __init__(self, mass_kg: float, motor_time_constant_s: float, gravity_m_s2: float = GRAVITY_M_S2) -> None:
        if not (math.isfinite(mass_kg) and mass_kg > 0 and motor_time_constant_s >= 0):
            raise ValueError(f"need mass_kg > 0 and motor_time_constant_s >= 0, got {mass_kg}, {motor_time_constant_s}")
        self.mass_kg = float(mass_kg)
        self.tau_s = float(motor_time_constant_s)
        self.weight_n = self.mass_kg * gravity_m_s2
        self._t: float | None = None
        self._vz = 0.0
        self._thrust_n = self.weight_n      # lagged thrust, N
        self._sent_n = self.weight_n        # last thrust sent (held over the period)

    def update(self, time_s: float, vz_m_s: float, thrust_sent_n: float) -> float | None:
        """Feed one control step (``thrust_sent_n``: vertical thrust sent *at* this step).

        Returns the residual force (N, z up) over the period that just ended, or None on the
        first call or a bad sample (non-finite, non-increasing time).
        """
        if not (math.isfinite(time_s) and math.isfinite(vz_m_s) and math.isfinite(thrust_sent_n)):
            return None
        out = None
        if self._t is not None and time_s > self._t:
            out, self._thrust_n = residual_math(self._t, self._vz, self._thrust_n, self._sent_n, time_s, vz_m_s,
                                                self.mass_kg, self.tau_s, self.weight_n)
        elif self._t is not None:
            return None
        self._t, self._vz, self._sent_n = float(time_s), float(vz_m_s), float(thrust_sent_n)
        return out


@dataclass(frozen=True)
class Detection:
    """An onset found by :class:`OnsetDetector`.

    Attributes
    ----------
    onset_step : int
        Estimated onset, control steps after arming (may be negative, down to the lookback).
    detected_step : int
        Step (after arming) at which the statistic passed the threshold.
    scale : float
        Least-squares amplitude relative to the predicted load.
    stretch : float
        Time-scale factor of the best template.
    statistic : float
        GLR statistic of the best template.
    """

    onset_step: int
    detected_step: int
    scale: float
    stretch: float
    statistic: float


class OnsetDetector:
    """GLR detector of a known load shape (see the module docstring).

    Parameters
    ----------
    profile_n : array_like
        The predicted change of the external force from its onset (N, z up; a grasp is negative,
        a release positive), sampled at ``ts_s`` and long enough to reach its final value.
    ts_s : float
        Control period, s.
    params : SyncParams, optional
    """

    def __init__(self, profile_n: np.ndarray, ts_s: float, params: SyncParams | None = None) -> None:
        prof = np.asarray(profile_n, dtype=float).reshape(-1)
        if prof.size < 2 or not np.all(np.isfinite(prof)) or not np.any(prof):
            raise ValueError("profile_n must hold at least 2 finite samples, not all zero")
        if not (math.isfinite(ts_s) and ts_s > 0):
            raise ValueError(f"ts_s must be > 0, got {ts_s}")
        self.params = params if params is not None else SyncParams()
        self.ts_s = float(ts_s)
        self.profile_n = prof
        self.sign = 1.0 if prof[np.argmax(np.abs(prof))] > 0 else -1.0
        p = self.params
        self._lookback = int(round(p.lookback_s / ts_s))
        self._window = int(round(p.window_s / ts_s))
        self._fit = int(round(p.fit_s / ts_s))
        # templates[s][j] = the stretched profile j samples after the onset
        idx = np.arange(self._fit + self._lookback + self._window + 1)
        #: The templates and their running energies as rows (one per stretch), for :func:`glr_kernel`.
        self._template_rows = np.array([np.interp(idx / lam, np.arange(prof.size), prof, right=prof[-1])
                                        for lam in p.stretches])
        self._energy_rows = np.cumsum(self._template_rows * self._template_rows, axis=1)
        #: Smallest weight of a calibration sample (``ts_s / calibration_tau_s``).
        self.weight_floor = self.ts_s / p.calibration_tau_s
        self._mean = 0.0
        self._var = 0.0
        self._n_cal = 0
        self._history: list[float] = []
        self.armed = False
        self.detection: Detection | None = None
        self.best: Detection | None = None

    # ------------------------------------------------------------------ calibration
    @property
    def sigma_n(self) -> float:
        """Standard deviation of the residual estimated so far (floored), N."""
        return max(math.sqrt(self._var), self.params.min_sigma_n)

    @property
    def mean_n(self) -> float:
        """Mean of the residual before arming (the thrust-model bias plus any carried load), N."""
        return self._mean

    def calibrate(self, residual_n: float) -> None:
        """Feed one residual sample while not armed (running mean and variance)."""
        if not math.isfinite(residual_n):
            return
        self._n_cal += 1
        self._mean, self._var = calibration_math(self._n_cal, self._mean, self._var, residual_n, self.weight_floor)
        self._history.append(residual_n)
        del self._history[: max(0, len(self._history) - self._lookback)]

    # ------------------------------------------------------------------ detection
    def arm(self) -> None:
        """Start looking for the onset (the history of the last ``lookback_s`` is kept)."""
        self.armed = True
        self.detection = None
        self.best = None
        self._history = self._history[-self._lookback:] if self._lookback else []
        self._pre = len(self._history)

    def disarm(self) -> None:
        """Stop looking (keeps the last detection); calibration resumes."""
        self.armed = False
        self._history = []

    @property
    def steps_armed(self) -> int:
        """Control steps since :meth:`arm`."""
        return len(self._history) - self._pre if self.armed else 0

    def update(self, residual_n: float) -> Detection | None:
        """Feed one residual sample; returns the detection at the step it is made (else None).

        After the detection, :attr:`best` keeps being refitted with the data that follows.
        """
        if not self.armed:
            self.calibrate(residual_n)
            return None
        if not math.isfinite(residual_n):
            residual_n = self._mean
        self._history.append(residual_n)
        n = len(self._history)
        first = self._pre - self._lookback               # candidate onsets, as history indices
        last = self._pre + min(self.steps_armed - 1, self._window)
        if n - first > self._fit + self._lookback + self._window:
            return None                                   # beyond the fit span: freeze
        p = self.params
        max_scale = math.nan if p.max_scale is None else p.max_scale
        stat, onset, scale, which = glr_kernel(np.asarray(self._history), self._mean, self.sigma_n ** 2,
                                               max(first, 0), last, self._template_rows, self._energy_rows,
                                               p.min_scale, max_scale)
        lam = float(p.stretches[which])
        cand = Detection(onset_step=onset - self._pre, detected_step=self.steps_armed - 1, scale=scale,
                         stretch=lam, statistic=stat)
        self.best = cand
        if self.detection is None and stat > self.params.threshold and scale >= self.params.min_scale:
            self.detection = cand
            return cand
        return None


def feedforward_harm(change_n: np.ndarray, predicted_n: np.ndarray, sigma_n: float, tolerance: float = 1.0) -> float:
    """Standardised evidence that a feed-forward's hypothesis leaves too much error (the monitor's statistic).

    Over a transient, ``c(k)`` is the measured change of the external force since it began (the
    force residual minus its level then) and ``p(k)`` the change the feed-forward's hypothesis
    predicts. The feed-forward leaves the innovation ``c - p`` to the feedback loop, the feedback
    baseline (no feed-forward) all of ``c``; the plan inverts the nominal loop, so their squared
    innovations compare as the errors they fly. The hypothesis is *too far* when its squared
    innovation exceeds ``tolerance`` times the baseline's (``tolerance`` 1: the feed-forward adds
    error; 0.5: it removes less than about 30 % of the baseline's error, about what the
    re-plans' corrections and the loop's lag eat). With white residual noise of standard
    deviation ``sigma`` over ``N`` samples, the bias-corrected difference

        ``D = sum (c - p)^2 - tolerance * sum c^2 - (1 - tolerance) N sigma^2``

    has mean ``sum (c* - p)^2 - tolerance * sum c*^2`` (``c*`` the noise-free change) and standard
    deviation ``sqrt(4 sigma^2 sum ((1 - tolerance) c - p)^2 + 2 N (1 - tolerance)^2 sigma^4)``;
    returned is ``D`` over that standard deviation (0 when nothing is predicted): a few units
    (3: one-sided Gaussian tail 1.3e-3 at one look) is evidence. The sums run from the
    hypothesised start of the transient, so an onset estimated a few steps off is weighed against
    the whole ramp seen so far, not against its latest samples.

    Parameters
    ----------
    change_n, predicted_n : (K,) array
        Measured and predicted changes, N.
    sigma_n : float
        Standard deviation of the residual's noise, N (> 0).
    tolerance : float
        Fraction of the baseline's squared innovation the hypothesis may leave, [0, 1]. Default 1.
    """
    c = np.ascontiguousarray(change_n, dtype=float).reshape(-1)
    p = np.ascontiguousarray(predicted_n, dtype=float).reshape(-1)
    if c.size != p.size:
        raise ValueError(f"change_n and predicted_n differ in length ({c.size}, {p.size})")
    return float(harm_kernel(c, p, float(sigma_n), float(tolerance)))


def warm_kernels() -> None:
    """Compile (or load from numba's cache) this module's kernel now: a cold compile takes about
    0.5 s, once per install; a live flight must not pay it in its control loop (the companion
    calls this before take-off, :class:`~companion.control.robust.RobustFeedforward` when built)."""
    harm_kernel(np.zeros(1), np.ones(1), 1.0, 1.0)
    glr_kernel(np.zeros(2), 0.0, 1.0, 0, 1, np.ones((1, 3)), np.ones((1, 3)), 0.3, math.nan)


@kernel
def glr_kernel(history, mean_n, sig2, first, last, templates, energies, min_scale, max_scale):  # pragma: no cover
    """The best template of :meth:`OnsetDetector.update`: ``(statistic, onset index in the
    history, amplitude, stretch index)`` over the candidate onsets ``first .. last`` (history
    indices) and the template rows (``max_scale`` NaN: no amplitude bound). The correlation of
    each candidate, ``sum_j (history[onset + j] - mean) g[j]``, is summed in index order; the
    one implementation, which the Python detector and the robust layer's compiled quiet steps
    (:mod:`companion.control.robust_quiet`) both call."""
    n = history.shape[0]
    best_stat, best_onset, best_scale, best_which = -math.inf, first, 0.0, -1
    for s in range(templates.shape[0]):
        s_stat, s_onset, s_scale = -math.inf, first, 0.0
        for onset in range(first, last + 1):
            c = 0.0
            for j in range(n - onset):
                c += (history[onset + j] - mean_n) * templates[s, j]
            e = energies[s, n - onset - 1]
            ok = e > 0
            safe_e = e if ok else 1.0
            if math.isnan(max_scale):
                stat = c * c / (sig2 * safe_e) if ok and c > 0 else 0.0
                scale = c / e if ok else 0.0
            else:  # the likelihood ratio at the amplitude clipped to the allowed range
                scale = min(max(c / safe_e, min_scale), max_scale)
                stat = (2.0 * scale * c - scale * scale * e) / sig2 if ok else 0.0
            if stat > s_stat:  # the first of equal maxima, as np.argmax
                s_stat, s_onset, s_scale = stat, onset, scale
        if best_which < 0 or s_stat > best_stat:
            best_stat, best_onset, best_scale, best_which = s_stat, s_onset, s_scale, s
    return best_stat, best_onset, best_scale, best_which


@kernel
def harm_kernel(c, p, sigma_n, tolerance):  # pragma: no cover - compiled
    """:func:`feedforward_harm` on two float64 arrays of one length (sums in index order): the
    one implementation, which the robust layer's Python steps and its compiled quiet steps
    (:mod:`companion.control.robust_quiet`) both call."""
    acts = False
    for i in range(p.shape[0]):
        if p[i] != 0.0:
            acts = True
            break
    if not (acts and sigma_n > 0 and 0.0 <= tolerance <= 1.0):
        return 0.0
    s2, q = sigma_n * sigma_n, 1.0 - tolerance
    sum_e2 = 0.0   # sum (c - p)^2
    sum_c2 = 0.0   # sum c^2
    sum_q2 = 0.0   # sum (q c - p)^2
    for i in range(c.shape[0]):
        e = c[i] - p[i]
        sum_e2 += e * e
        sum_c2 += c[i] * c[i]
        f = q * c[i] - p[i]
        sum_q2 += f * f
    n = c.shape[0]
    d = (sum_e2 - tolerance * sum_c2) - q * n * s2
    var = 4.0 * s2 * sum_q2 + 2.0 * n * q * q * s2 * s2
    return d / math.sqrt(var) if var > 0 else 0.0
