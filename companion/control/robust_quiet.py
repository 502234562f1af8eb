"""The robust feed-forward's quiet steps, compiled (numba), for flights stepped in a compiled loop.

Most steps of a flight with :class:`~companion.control.robust.RobustFeedforward` decide nothing:
the hover before the grasp command (the grasp detector calibrates), the wait for the onset after
it (the armed detector fits its templates and finds nothing yet), the steps between the
refits after the onset's detection and through the transient (the record grows, the monitor
compares and finds the hypothesis sound), the settled carry (the release detectors calibrate,
the carried load is averaged), the wait for the release's onset after its command (both release
detectors armed, neither finding it yet), the steps after the release's refits (a cut's monitor finding
it sound included), and every step once the
hypothesis is dropped or the grasp was missed. There the feed-forward's value is a read of its
arrays (the ideal under the hypothesis plus the correction) and its observation a few running
sums. This module runs exactly those steps on a packed copy of the object's state, value for
value (the residual, calibration, detector and monitor arithmetic are
:func:`companion.control.sync.residual_math`, :func:`~companion.control.sync.calibration_math`,
:func:`~companion.control.sync.glr_kernel` and :func:`~companion.control.sync.harm_kernel`, the
very functions the classes call), and gives
every other step back to the object (a refit, a detection, a monitor that rejects, a release):

* :func:`pack` copies the state into a float array when the object is in a quiet phase at a step
  (else None); :func:`absorb` writes what the compiled steps changed back into the object;
* :func:`quiet_value` is :meth:`RobustFeedforward.value` on the packed state;
* :func:`quiet_observe` is :meth:`RobustFeedforward.observe` of a valid output when the step is
  quiet, and otherwise changes nothing and returns False: the caller then hands that step's
  output to the object's own ``observe``.

A phase holds between the grasp and release commands: a caller starts a new stretch (a new
:func:`pack`) at each of those steps, and :func:`in_phase` says when a step is outside the
packed phase. The dispatch mirrors ``observe`` (``_carry``, ``_after_release``, ``_monitor``):
a change there must be made here too; ``tests/lab/test_compiled_loop.py`` flies robust flights
compiled and in Python and compares every bit.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from companion.control.robust import RobustFeedforward
from companion.control.sync import Detection, calibration_math, glr_kernel, harm_kernel, residual_math
from mavkit.jit import kernel

__all__ = ["Seen", "absorb", "buffers", "in_phase", "is_quiet", "pack", "quiet_observe", "quiet_value"]

_residual = kernel(residual_math)
_calibration = kernel(calibration_math)

# Phases (Q_PHASE): nothing to do (no grasp, dropped or missed); the hover before the grasp;
# the settled carry; after the release's decisions; between the refits after the onset's detection;
# waiting for the onset with the grasp detector armed (the plan held until its evidence); waiting
# for the release's onset with the release detectors armed.
INERT, PRE, CARRY, POST, ADAPT, DETECT, RELEASE = 0, 1, 2, 3, 4, 5, 6
# Packed state: the phase, the last step's time and (g, r) (NaN: None), the residual's state,
# per detector (grasp, release ramp, release step) its calibration, the carry's average, the
# monitor's and the release's bounds, the counts of values the stretch appended, the pending step,
# the release monitor's start in the record and in the load hypothesis and its noise, the
# missed-grasp step and the release window's end.
(Q_PHASE, Q_LAST_T, Q_LAST_G, Q_LAST_R, Q_RT, Q_RVZ, Q_RLAG, Q_RSENT, Q_MASS, Q_TAU, Q_WEIGHT,
 Q_SETTLED, Q_SETTLE_SUM, Q_SETTLE_N, Q_SETTLE_TARGET, Q_BIAS, Q_MON_ON, Q_MON_SKIP, Q_ONSET_SPAN, Q_DET_REFIT,
 Q_REL_PENDING, Q_KIND_PLAN, Q_REL_UNTIL, Q_NEXT_REL, Q_REL_ONSET_SPAN, Q_N_REL, Q_STEP_MEAN, Q_FIRST,
 Q_N_REL_OUT, Q_PEND_T, Q_PEND_VZ, Q_PEND_UA, Q_PEND_ACTIVE, Q_PEND_VALUE, Q_NEXT_REFIT, Q_K0, Q_SIGMA, Q_TOL,
 Q_THRESHOLD, Q_HARM, Q_N_RES, Q_N_RES0, Q_REL_J0, Q_REL_K, Q_REL_SIGMA, Q_MISSED, Q_REL_WINDOW, Q_DET) = range(48)
# Per detector, from Q_DET + N_D * index: its calibration, and armed, its history's start and
# length, its settings, its last fit (OnsetDetector.update's ``best``) and whether it is armed.
(D_N, D_MEAN, D_VAR, D_FLOOR, D_N_OUT, D_PRE, D_NHIST, D_NHIST0, D_LOOKBACK, D_WINDOW, D_FIT, D_SIG2, D_THRESHOLD,
 D_MIN_SCALE, D_MAX_SCALE, D_STRETCHES, D_BEST_SET, D_BEST_STAT, D_BEST_ONSET, D_BEST_SCALE, D_BEST_WHICH, D_BEST_N,
 D_ARMED, N_D) = range(24)
N_Q = Q_DET + 3 * N_D


class Seen(NamedTuple):
    """What ``RobustFeedforward.observe`` reads of a ``ControlOutput`` (a valid one)."""

    valid: bool
    vz_m_s: float
    u_applied_n: float
    observer_active: bool


def _phase(ff: RobustFeedforward, g: int | None, r: int | None) -> int:
    """The quiet phase of ``ff`` at a step with these (steps since grasp, since release), or -1."""
    if g is None or not ff.present or ff.faded_at is not None:
        return INERT
    if g < 0:
        return PRE
    if r is None:
        if ff._scaled:
            return CARRY
        if ff._detected_at is not None and not ff.grasp_pending:
            return ADAPT
        return DETECT if ff._detected_at is None and ff.grasp_pending and ff.detector.armed and not ff.late else -1
    if ff.release_detected:
        return POST
    dets = ff._rel_detectors.values()
    return RELEASE if ff._rel_armed and ff._ramp_hit is None and all(d.detection is None for d in dets) else -1


def _steps(k: int, k_grasp: int, k_release: int) -> tuple[int | None, int | None]:
    """(g, r) at flight step ``k`` as the in-process loop asks them (None: no such command yet)."""
    return (k - k_grasp if k_grasp >= 0 else None), (k - k_release if 0 <= k_release <= k else None)


def is_quiet(ff: Any, k: int, k_grasp: int, k_release: int) -> bool:
    """Whether ``ff`` (any feed-forward) is a robust one in a quiet phase at flight step ``k``, away
    from the grasp and release commands (where a stretch must not start)."""
    if not isinstance(ff, RobustFeedforward) or k == k_grasp or k == k_release:
        return False
    return _phase(ff, *_steps(k, k_grasp, k_release)) >= 0


def pack(ff: Any, k: int, k_grasp: int, k_release: int) -> np.ndarray | None:
    """The packed state of ``ff`` for a stretch starting at flight step ``k`` (None if not quiet there)."""
    if not is_quiet(ff, k, k_grasp, k_release):
        return None
    g, r = _steps(k, k_grasp, k_release)
    p = ff.p
    q = np.zeros(N_Q)
    q[Q_PHASE] = _phase(ff, g, r)
    q[Q_LAST_T] = ff._t
    q[Q_LAST_G] = math.nan if ff._g is None else ff._g
    q[Q_LAST_R] = math.nan if ff._r is None else ff._r
    res = ff.residual
    q[Q_RT] = math.nan if res._t is None else res._t
    q[Q_RVZ], q[Q_RLAG], q[Q_RSENT] = res._vz, res._thrust_n, res._sent_n
    q[Q_MASS], q[Q_TAU], q[Q_WEIGHT] = res.mass_kg, res.tau_s, res.weight_n
    for i, det in enumerate(_detectors(ff)):
        b = Q_DET + N_D * i
        q[b + D_N], q[b + D_MEAN], q[b + D_VAR], q[b + D_FLOOR] = det._n_cal, det._mean, det._var, det.weight_floor
        s = det.params
        q[b + D_PRE] = getattr(det, "_pre", 0)
        q[b + D_NHIST] = q[b + D_NHIST0] = len(det._history)
        q[b + D_LOOKBACK], q[b + D_WINDOW], q[b + D_FIT] = det._lookback, det._window, det._fit
        q[b + D_SIG2], q[b + D_THRESHOLD], q[b + D_MIN_SCALE] = det.sigma_n ** 2, s.threshold, s.min_scale
        q[b + D_MAX_SCALE] = math.nan if s.max_scale is None else s.max_scale
        q[b + D_STRETCHES], q[b + D_ARMED] = len(s.stretches), 1.0 if det.armed else 0.0
    span = ff.stretch * ff.transient_steps + ff._step(p.settle_s)
    q[Q_SETTLED] = ff.onset + ff.stretch * ff.transient_steps + ff._step(p.settle_s)
    q[Q_SETTLE_SUM], q[Q_SETTLE_N], q[Q_SETTLE_TARGET] = ff._settle_sum, ff._settle_n, ff._step(p.carry_average_s)
    q[Q_BIAS] = ff._bias_n
    q[Q_MON_ON] = 1.0 if p.monitor else 0.0
    q[Q_MON_SKIP] = 1.0 if (ff._detected_at is None and not ff.late or ff.grasp_pending) else 0.0
    q[Q_ONSET_SPAN] = ff.onset + span
    q[Q_DET_REFIT] = -math.inf if ff._detected_at is None else ff._detected_at + ff._step(p.refit_every_s)
    q[Q_REL_PENDING] = 1.0 if ff.release_pending else 0.0
    q[Q_KIND_PLAN] = 1.0 if ff.release_kind == "plan" else 0.0
    q[Q_REL_UNTIL], q[Q_NEXT_REL] = ff._rel_refit_until, ff._next_rel_refit
    q[Q_REL_ONSET_SPAN] = ff.release_onset + span
    q[Q_N_REL] = len(ff._rel_res)
    q[Q_STEP_MEAN] = ff._rel_detectors["step"].mean_n
    q[Q_FIRST] = ff._first
    q[Q_NEXT_REFIT] = ff._next_refit
    q[Q_K0] = max(ff.onset, 0)
    q[Q_SIGMA], q[Q_TOL], q[Q_THRESHOLD] = ff.detector.sigma_n, p.monitor_tolerance, p.monitor_threshold
    q[Q_HARM] = ff.harm
    q[Q_N_RES] = q[Q_N_RES0] = len(ff._res)
    q[Q_REL_J0] = j0 = max(ff.release_onset, 0)
    q[Q_REL_K] = (ff._g_rel if ff._g_rel is not None else ff.carry_steps) + j0
    q[Q_REL_SIGMA] = ff._rel_detectors["step"].sigma_n
    q[Q_MISSED], q[Q_REL_WINDOW] = ff._missed, ff._step(p.release_window_s)
    return q


def buffers(ff: RobustFeedforward, steps: int) -> tuple[np.ndarray, ...]:
    """``(cal, rel, res, hist, templates, energies)``: where a stretch of at most ``steps`` steps
    appends the values it calibrates (per detector), records since the release and since the
    grasp, and the armed detectors' histories (a row each; these three holding what they hold so
    far); and the detectors' template and energy rows (zero-padded to one shape)."""
    res = np.empty(len(ff._res) + 2 * steps)
    res[: len(ff._res)] = ff._res
    rel = np.empty(len(ff._rel_res) + steps)
    rel[: len(ff._rel_res)] = ff._rel_res
    dets = _detectors(ff)
    hist = np.empty((3, max(len(d._history) for d in dets) + steps))
    rows = max(d._template_rows.shape[0] for d in dets)
    cols = max(d._template_rows.shape[1] for d in dets)
    templates, energies = np.zeros((3, rows, cols)), np.zeros((3, rows, cols))
    for i, d in enumerate(dets):
        hist[i, : len(d._history)] = d._history
        s, n = d._template_rows.shape
        templates[i, :s, :n], energies[i, :s, :n] = d._template_rows, d._energy_rows
    return np.empty((3, steps)), rel, res, hist, templates, energies


def _detectors(ff: RobustFeedforward) -> tuple:
    return ff.detector, ff._rel_detectors["ramp"], ff._rel_detectors["step"]


def absorb(ff: RobustFeedforward, q: np.ndarray, cal: np.ndarray, rel: np.ndarray, res_buf: np.ndarray,
           hist: np.ndarray, stepped: bool) -> None:
    """Write what a compiled stretch changed in ``q`` (and the values it appended to the
    :func:`buffers`) back into ``ff``; ``stepped``: whether the stretch flew any step."""
    if not stepped:
        return
    ff._t = float(q[Q_LAST_T])
    ff._g = None if math.isnan(q[Q_LAST_G]) else int(q[Q_LAST_G])
    ff._r = None if math.isnan(q[Q_LAST_R]) else int(q[Q_LAST_R])
    res = ff.residual
    res._t = None if math.isnan(q[Q_RT]) else float(q[Q_RT])
    res._vz, res._thrust_n, res._sent_n = float(q[Q_RVZ]), float(q[Q_RLAG]), float(q[Q_RSENT])
    for i, det in enumerate(_detectors(ff)):
        b = Q_DET + N_D * i
        det._n_cal, det._mean, det._var = int(q[b + D_N]), float(q[b + D_MEAN]), float(q[b + D_VAR])
        n = int(q[b + D_N_OUT])
        if n:
            h = det._history
            h.extend(cal[i, :n].tolist())
            del h[: max(0, len(h) - det._lookback)]
    ff._settle_sum, ff._settle_n = float(q[Q_SETTLE_SUM]), int(q[Q_SETTLE_N])
    n, end = int(q[Q_N_REL_OUT]), int(q[Q_N_REL])
    if n:
        ff._rel_res.extend(rel[end - n:end].tolist())
    n0, n = int(q[Q_N_RES0]), int(q[Q_N_RES])
    if n > n0:
        ff._res.extend(res_buf[n0:n].tolist())
    ff.harm = float(q[Q_HARM])
    for i, det in enumerate(_detectors(ff)):  # the armed detectors' histories and last fits (update's)
        b = Q_DET + N_D * i
        n0, n = int(q[b + D_NHIST0]), int(q[b + D_NHIST])
        if n > n0:
            det._history.extend(hist[i, n0:n].tolist())
        if q[b + D_BEST_SET] != 0.0:
            pre = int(q[b + D_PRE])
            det.best = Detection(onset_step=int(q[b + D_BEST_ONSET]) - pre,
                                 detected_step=int(q[b + D_BEST_N]) - pre - 1, scale=float(q[b + D_BEST_SCALE]),
                                 stretch=float(det.params.stretches[int(q[b + D_BEST_WHICH])]),
                                 statistic=float(q[b + D_BEST_STAT]))


def pending(q: np.ndarray) -> tuple[float, Seen]:
    """The time (s) and output of the step a compiled stretch left to ``observe``."""
    return float(q[Q_PEND_T]), Seen(True, float(q[Q_PEND_VZ]), float(q[Q_PEND_UA]), bool(q[Q_PEND_ACTIVE]))


@kernel
def in_phase(q, has_g, g, r):  # pragma: no cover - compiled
    """Whether a step with these (g, r) (``r`` < 0: none) belongs to the packed phase."""
    phase = q[Q_PHASE]
    if phase == PRE:
        return has_g and g < 0
    if phase == CARRY or phase == ADAPT or phase == DETECT:
        return r < 0
    if phase == POST or phase == RELEASE:
        return r > 0
    return True


@kernel
def quiet_value(q, ideal, corr, flown, has_g, g, r):  # pragma: no cover - compiled
    """``RobustFeedforward.value(g, r)`` (N) on the packed state (``has_g`` False: g None; r < 0: None)."""
    q[Q_LAST_G] = g if has_g else math.nan
    q[Q_LAST_R] = r if r >= 0 else math.nan
    if not has_g or g < q[Q_FIRST]:
        return 0.0
    j = g - int(q[Q_FIRST])
    out = ideal[j] if 0 <= j < ideal.shape[0] else 0.0
    if j < corr.shape[0]:
        out += corr[j]
    if j < flown.shape[0]:
        flown[j] = out
    return out


@kernel
def _calibrate(q, cal, i, x):  # pragma: no cover - compiled
    """``OnsetDetector.calibrate(x)`` of detector ``i``; the value kept for its history."""
    if not math.isfinite(x):
        return
    b = Q_DET + N_D * i
    n = q[b + D_N] + 1.0
    q[b + D_N] = n
    q[b + D_MEAN], q[b + D_VAR] = _calibration(n, q[b + D_MEAN], q[b + D_VAR], x, q[b + D_FLOOR])
    m = int(q[b + D_N_OUT])
    cal[i, m] = x
    q[b + D_N_OUT] = m + 1


@kernel
def _grasp_monitor(q, res_buf, n_res, load, g, x):  # pragma: no cover - compiled
    """``RobustFeedforward._monitor`` in the grasp's branch, tentatively: ``(sound, record length,
    statistic or NaN if none was computed)``; ``sound`` False: the hypothesis would be dropped."""
    if q[Q_MON_ON] == 0.0 or q[Q_MON_SKIP] != 0.0:
        return True, n_res, math.nan
    if g > q[Q_ONSET_SPAN] or g < q[Q_DET_REFIT]:
        return True, n_res, math.nan
    if n_res <= g:  # the refits are over: the record goes on
        res_buf[n_res] = x
        n_res += 1
    k0 = int(q[Q_K0])
    hi = min(g + 1, n_res)
    lo = min(k0, hi)
    m = hi - lo                                       # _res[k0:g + 1]
    n = min(m, max(min(k0 + m, load.shape[0]) - k0, 0))  # load[k0:k0 + m]
    h = harm_kernel(res_buf[lo:lo + n], load[k0:k0 + n], q[Q_SIGMA], q[Q_TOL])
    return not h > q[Q_THRESHOLD], n_res, h


@kernel
def _release_monitor(q, rel, load, r, x):  # pragma: no cover - compiled
    """``RobustFeedforward._monitor`` in the branch of a release taken for a cut, tentatively (the
    record since the release held in ``rel``, ``x`` its value at this step if the step appends
    one): ``(sound, statistic)``; ``sound`` False: the monitor would reject the cut."""
    n_rel = int(q[Q_N_REL])
    if n_rel <= r:
        rel[n_rel] = x   # tentative: committed (counted) only if the step is quiet
        n_rel += 1
    j0 = int(q[Q_REL_J0])
    k_rel = int(q[Q_REL_K])
    m = max(n_rel - j0, 0)                                # _rel_res[j0:]
    n = min(m, max(min(k_rel + m, load.shape[0]) - k_rel, 0))  # load[k_rel:k_rel + m]
    base = load[max(k_rel - 1, 0)]
    predicted = np.empty(n)
    for i in range(n):
        predicted[i] = load[k_rel + i] - base
    h = harm_kernel(rel[j0:j0 + n], predicted, q[Q_REL_SIGMA], q[Q_TOL])
    return not h > q[Q_THRESHOLD], h


@kernel
def _detector_update(q, i, hist, tpl, energy, x):  # pragma: no cover - compiled
    """``OnsetDetector.update(x)`` of armed detector ``i``, tentatively (nothing in ``q`` changes):
    ``(detected, history length, fitted, statistic, onset, amplitude, stretch index)``; ``fitted``
    False once the history is past the fit span (the detector frozen)."""
    b = Q_DET + N_D * i
    mean = q[b + D_MEAN]
    if not math.isfinite(x):
        x = mean
    n = int(q[b + D_NHIST])
    hist[i, n] = x
    n += 1
    pre = int(q[b + D_PRE])
    lookback = int(q[b + D_LOOKBACK])
    window = int(q[b + D_WINDOW])
    first = pre - lookback
    last = pre + min(n - pre - 1, window)
    fitted = not n - first > int(q[b + D_FIT]) + lookback + window
    stat, onset, scale, which = 0.0, 0, 0.0, 0
    detected = False
    if fitted:
        rows = int(q[b + D_STRETCHES])
        stat, onset, scale, which = glr_kernel(hist[i, :n], mean, q[b + D_SIG2], max(first, 0), last, tpl[i, :rows],
                                               energy[i, :rows], q[b + D_MIN_SCALE], q[b + D_MAX_SCALE])
        detected = stat > q[b + D_THRESHOLD] and scale >= q[b + D_MIN_SCALE]
    return detected, n, fitted, stat, onset, scale, which


@kernel
def _detector_commit(q, i, n, fitted, stat, onset, scale, which):  # pragma: no cover - compiled
    """Commit a quiet :func:`_detector_update` of detector ``i``."""
    b = Q_DET + N_D * i
    q[b + D_NHIST] = n
    if fitted:
        q[b + D_BEST_SET], q[b + D_BEST_STAT], q[b + D_BEST_ONSET], q[b + D_BEST_SCALE] = 1.0, stat, onset, scale
        q[b + D_BEST_WHICH], q[b + D_BEST_N] = which, n


@kernel
def _grasp_detect(q, hist, tpl, energy, g, x):  # pragma: no cover - compiled
    """The armed grasp detector's step and the missed-grasp check (``_grasp`` before the
    detection): True, with the detector's step committed, if the step decides nothing."""
    detected, n, fitted, stat, onset, scale, which = _detector_update(q, 0, hist, tpl, energy, x)
    if detected or g >= q[Q_MISSED]:
        return False  # the onset's detection, or no onset in time: the missed grasp
    _detector_commit(q, 0, n, fitted, stat, onset, scale, which)
    return True


#: :func:`_detector_update`'s result for a detector that is not armed (nothing detected or fitted).
_NOT_ARMED = (False, 0, False, 0.0, 0, 0.0, 0)


@kernel
def _release_detect(q, hist, tpl, energy, r, x):  # pragma: no cover - compiled
    """The armed release detectors' step and the window's end (``_release`` while neither has
    found the onset): True, with both detectors' steps committed, if the step decides nothing."""
    ramp = Q_DET + N_D
    cut = Q_DET + 2 * N_D
    a = _detector_update(q, 1, hist, tpl, energy, x) if q[ramp + D_ARMED] != 0.0 else _NOT_ARMED
    if a[0]:
        return False  # the ramp's onset found
    c = _detector_update(q, 2, hist, tpl, energy, x) if q[cut + D_ARMED] != 0.0 else _NOT_ARMED
    if c[0] or r >= q[Q_REL_WINDOW]:
        return False  # a cut's onset found (judged over the next steps), or the window is over
    if q[ramp + D_ARMED] != 0.0:
        _detector_commit(q, 1, a[1], a[2], a[3], a[4], a[5], a[6])
    if q[cut + D_ARMED] != 0.0:
        _detector_commit(q, 2, c[1], c[2], c[3], c[4], c[5], c[6])
    return True


@kernel
def quiet_observe(q, g, r, t, vz, ua, active, cal, rel, res_buf, load, hist, tpl, energy):  # pragma: no cover
    """``RobustFeedforward.observe(t, output)`` of a valid output, if the step is quiet (True);
    else nothing changes and False is returned. ``g`` and ``r`` as :func:`quiet_value`'s (the
    phase's: ``g`` is valid outside the inert phase); ``res_buf`` and ``load`` the record since
    the grasp (:func:`buffers`) and the feed-forward's load hypothesis."""
    # the residual (ForceResidual.update), committed only if the step is quiet
    have = False
    res = 0.0
    lag = q[Q_RLAG]
    update = math.isfinite(t) and math.isfinite(vz) and math.isfinite(ua)
    if update:
        t_prev = q[Q_RT]
        if not math.isnan(t_prev):
            if t > t_prev:
                res, lag = _residual(t_prev, q[Q_RVZ], q[Q_RLAG], q[Q_RSENT], t, vz, q[Q_MASS], q[Q_TAU],
                                     q[Q_WEIGHT])
                have = True
            else:
                update = False
    phase = q[Q_PHASE]
    use = have and active and phase != INERT
    n_res = int(q[Q_N_RES])
    harm = math.nan
    if use and phase == DETECT:    # RobustFeedforward._grasp before the detection (the monitor waits)
        res_buf[n_res] = res - q[Q_BIAS]
        n_res += 1
        if not _grasp_detect(q, hist, tpl, energy, g, res):
            return False         # a detection or the missed grasp; nothing committed
    elif use and phase == ADAPT:   # RobustFeedforward._grasp after the detection, then the monitor
        x = res - q[Q_BIAS]
        res_buf[n_res] = x
        n_res += 1
        if g >= q[Q_NEXT_REFIT]:
            return False         # a refit
        sound, n_res, harm = _grasp_monitor(q, res_buf, n_res, load, g, x)
        if not sound:
            return False         # the monitor drops the hypothesis
    elif use and phase == CARRY:   # RobustFeedforward._carry, then the monitor
        if g >= q[Q_SETTLED] and q[Q_SETTLE_N] < q[Q_SETTLE_TARGET] and q[Q_SETTLE_N] + 1.0 == q[Q_SETTLE_TARGET]:
            return False         # the carried load's average is complete: _carry decides
        sound, n_res, harm = _grasp_monitor(q, res_buf, n_res, load, g, res - q[Q_BIAS])
        if not sound:
            return False
    elif use and phase == RELEASE:  # RobustFeedforward._release before either onset is found
        if not _release_detect(q, hist, tpl, energy, r, res):
            return False
    elif use and phase == POST:
        if q[Q_REL_PENDING] == 0.0:
            if q[Q_KIND_PLAN] != 0.0 and not (r > q[Q_REL_UNTIL] or r < q[Q_NEXT_REL]):
                return False     # a release refit
            if q[Q_MON_ON] != 0.0 and q[Q_MON_SKIP] == 0.0 and q[Q_KIND_PLAN] == 0.0 and not r > q[Q_REL_ONSET_SPAN]:
                sound, harm = _release_monitor(q, rel, load, r, res - q[Q_STEP_MEAN])
                if not sound:
                    return False  # the monitor rejects the cut: a re-plan or the ramp's hypothesis
    # quiet: commit
    if update:
        q[Q_RT], q[Q_RVZ], q[Q_RSENT], q[Q_RLAG] = t, vz, ua, lag
    if not use:
        return True
    q[Q_N_RES] = n_res
    if not math.isnan(harm):
        q[Q_HARM] = harm
    if phase == PRE:
        _calibrate(q, cal, 0, res)
    elif phase == CARRY:
        if g >= q[Q_SETTLED]:
            _calibrate(q, cal, 1, res)
            _calibrate(q, cal, 2, res)
            if q[Q_SETTLE_N] < q[Q_SETTLE_TARGET]:
                q[Q_SETTLE_SUM] += res - q[Q_BIAS]
                q[Q_SETTLE_N] += 1.0
    elif phase == RELEASE:  # the record since the release command (every step here)
        rel[int(q[Q_N_REL])] = res - q[Q_STEP_MEAN]
        q[Q_N_REL_OUT] += 1.0
        q[Q_N_REL] += 1.0
    elif phase == POST:
        if q[Q_REL_PENDING] == 0.0 and q[Q_N_REL] <= r:
            rel[int(q[Q_N_REL])] = res - q[Q_STEP_MEAN]
            q[Q_N_REL_OUT] += 1.0
            q[Q_N_REL] += 1.0
    return True
