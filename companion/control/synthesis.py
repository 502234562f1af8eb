"""Learning-filter synthesis: an FIR ``L`` fitted by linear programming on a frequency grid.

The filter minimises the error system's gain over the band that holds the predicted error's
energy (see :mod:`companion.control.learning` for the tracking loop and the error system, and
:mod:`companion.control.certificate` for what is certified about the result).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog

from mavkit.config import ConfigError
from companion.control import lti
from companion.control.learning import (LearningFilter, TrackingLoop, dense_grid, energy_band, feedback_response,
                                        freq_response)

__all__ = ["SynthesisParams", "synthesize_filter"]

log = logging.getLogger(__name__)

#: Filters already synthesised in this process, by the programme's content (grid, loop response on
#: it and on the check grid, settings): profiles of one shape but another scale (the box classes'
#: d_out) have the same energy band and so the same programme; a campaign solved it once per
#: class (0.85 s each). Bounded; the filters are frozen, so sharing one is safe.
_SOLVED = lti.DigestMemo(32)


@dataclass(frozen=True)
class SynthesisParams:
    """Learning-filter synthesis settings.

    Attributes
    ----------
    taps : int
        FIR taps N, default 40, range 2..200 (with the default DOB, e_p's band reaches about
        1.1 Hz; 30 taps leave an in-band |E| near 0.04, 40 taps near 0.02).
    lookahead_steps : int or None
        Look-ahead p in samples, default None: 0 for ``kind="causal"`` and ``taps // 2``
        for ``kind="lookahead"``; range 0..taps.
    kind : {"causal", "lookahead"}
        Filter kind, default "causal".
    energy_fraction : float
        Fraction of ``e_p``'s energy defining the band, default 0.999, range (0, 1).
    gamma_cap : float
        Bound imposed on ``|E|`` outside the band, default 1.2, range >= 1.
    band_points : int
        Frequency grid points inside the band, default 160.
    out_points : int
        Frequency grid points outside the band, default 240.
    polygon_sides : int
        Sides of the polygon approximating ``|.|`` in the band (twice as many outside),
        default 16, >= 4.
    band_slack : float
        The second stage minimises the out-of-band peak while keeping the in-band bound
        within ``band_slack`` times the first stage's optimum; default 1.1, >= 1.
    rank_tolerance : float
        Relative singular-value cut of the tap basis (bounds the taps' size), default 1e-7.
    repair_rounds : int
        Re-solves with the dense grid's violations of the cap added, default 2, range 0..10.
    """

    taps: int = 40
    lookahead_steps: int | None = None
    kind: str = "causal"
    energy_fraction: float = 0.999
    gamma_cap: float = 1.2
    band_points: int = 160
    out_points: int = 240
    polygon_sides: int = 16
    band_slack: float = 1.1
    rank_tolerance: float = 1e-7
    repair_rounds: int = 2

    def __post_init__(self) -> None:
        if self.kind not in ("causal", "lookahead"):
            raise ConfigError(f"kind must be 'causal' or 'lookahead', got {self.kind!r}")
        if not 2 <= self.taps <= 200:
            raise ConfigError(f"taps must be in 2..200, got {self.taps}")
        if self.lookahead_steps is not None and not 0 <= self.lookahead_steps <= self.taps:
            raise ConfigError(f"lookahead_steps must be in 0..taps, got {self.lookahead_steps}")
        if self.kind == "causal" and self.lookahead_steps:
            raise ConfigError("a causal filter has lookahead_steps = 0")
        if not 0.0 < self.energy_fraction < 1.0:
            raise ConfigError(f"energy_fraction must be in (0, 1), got {self.energy_fraction}")
        if self.gamma_cap < 1.0:
            raise ConfigError("gamma_cap must be >= 1 (|E(-1)| = 1 for every L)")
        if self.band_points < 8 or self.out_points < 8 or self.polygon_sides < 4:
            raise ConfigError("band_points, out_points >= 8 and polygon_sides >= 4")
        if self.band_slack < 1.0 or not 0.0 < self.rank_tolerance < 1.0:
            raise ConfigError("band_slack must be >= 1 and rank_tolerance in (0, 1)")
        if not 0 <= self.repair_rounds <= 10:
            raise ConfigError(f"repair_rounds must be in 0..10, got {self.repair_rounds}")

    @property
    def lookahead(self) -> int:
        """The look-ahead actually used, samples."""
        if self.lookahead_steps is not None:
            return self.lookahead_steps
        return self.taps // 2 if self.kind == "lookahead" else 0



def _grid(w_lo: float, w_hi: float, params: SynthesisParams) -> tuple[np.ndarray, np.ndarray]:
    band = np.linspace(w_lo, w_hi, params.band_points)
    n_below = max(params.out_points // 6, 4) if w_lo > 0 else 0
    below = np.linspace(0.0, w_lo, n_below, endpoint=False) if n_below else np.zeros(0)
    above = np.geomspace(w_hi, math.pi, params.out_points - n_below + 1)[1:]
    return band, np.concatenate([below, above])


def _polygon_rows(a: np.ndarray, sides: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``R`` and offsets ``c`` with ``Re(e^-j theta (1 + a y)) = c + R y`` for ``sides`` angles."""
    rot = np.exp(-2j * math.pi * np.arange(sides) / sides)
    rows = (rot[None, :, None] * a[:, None, :]).real.reshape(-1, a.shape[1])
    offsets = np.broadcast_to(rot.real[None, :], (a.shape[0], sides)).reshape(-1)
    return rows, offsets


def _fir_response(omega: np.ndarray, taps: int, lookahead: int) -> np.ndarray:
    """``z^p z^-j`` at ``z = e^{j omega}``: rows are frequencies, columns taps."""
    return np.exp(1j * omega[:, None] * (lookahead - np.arange(taps)[None, :]))


def _sparse_sides(points: int, sides: int) -> np.ndarray:
    """Mask of every fourth side of every other one of ``points`` consecutive ``sides``-gons
    (the rows of :func:`_polygon_rows`): where :func:`_linprog_rows` starts."""
    side = np.arange(sides) % max(sides // 4, 1) == 0
    return (np.arange(points)[:, None] % 2 == 0) & side[None, :]


def _near_largest(values: np.ndarray, sides: int, fraction: float = 0.05) -> np.ndarray:
    """Mask of each ``sides``-gon's rows whose ``values`` are within ``fraction`` of the polygon's
    largest magnitude from its largest value (``values`` in :func:`_polygon_rows`' order)."""
    v = values.reshape(-1, sides)
    return (v >= v.max(axis=1, keepdims=True) - fraction * np.abs(v).max(axis=1, keepdims=True)).ravel()


def _linprog_rows(cost: np.ndarray, a_ub: np.ndarray, b_ub: np.ndarray, bounds: list, start: np.ndarray) -> Any:
    """``min cost @ x`` subject to ``a_ub @ x <= b_ub`` and ``bounds``, by cutting planes.

    The programme is first solved on the rows ``start`` selects (:func:`_sparse_sides`), then
    the rows the solution violates (beyond 1e-9) are added and it is solved again, until it
    violates none: the solution is then feasible for the whole programme, and optimal for it
    (it is optimal for a relaxation of it). A fifth of the rows or fewer reach HiGHS, in 1-5
    solves that take a fifth to a third of the whole programme's time. Should a reduced programme
    fail (unbounded on too few rows), the whole programme is solved. Returns scipy's
    ``OptimizeResult`` (``status`` 0 on success).
    """
    active = np.asarray(start, dtype=bool).reshape(-1).copy()
    while True:
        res = linprog(cost, A_ub=a_ub[active], b_ub=b_ub[active], bounds=bounds, method="highs")
        if res.status != 0:
            log.debug("synthesis: the reduced programme (%d rows) failed (%s); solving all %d rows",
                      int(active.sum()), res.message, active.size)
            return linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
        violated = (a_ub @ res.x - b_ub > 1e-9) & ~active
        if not violated.any():
            return res
        active |= violated


def _solve_on_grid(t_resp: np.ndarray, omega: np.ndarray, nb: int, params: SynthesisParams) -> tuple[np.ndarray, float]:
    """Both LP stages on one grid (the first ``nb`` points are the band); returns taps and t."""
    a = t_resp[:, None] * _fir_response(omega, params.taps, params.lookahead)
    # Over a narrow low-frequency band the delay basis z^-j is nearly collinear
    # (condition number ~1e17); solve in orthonormal coordinates of the grid
    # responses instead, dropping directions that do not move E on the grid.
    _, sv, vt = np.linalg.svd(np.vstack([a.real, a.imag]), full_matrices=False)
    keep = sv > sv[0] * params.rank_tolerance
    basis = vt[keep].T / sv[keep]                      # taps = basis @ y
    a = a @ basis
    n_var = basis.shape[1]
    m = params.polygon_sides
    free = [(None, None)] * n_var
    # Stage 1: the smallest in-band bound t with |E| <= gamma_cap outside the band (the cap
    # only needs to be safe here: M-gon outside, tightened by cos(pi/M)).
    rows_b, rc_b = _polygon_rows(a[:nb], m)
    rows_o, rc_o = _polygon_rows(a[nb:], m)
    res = _linprog_rows(np.r_[np.zeros(n_var), 1.0],
                        np.block([[rows_b, -np.ones((rows_b.shape[0], 1))], [rows_o, np.zeros((rows_o.shape[0], 1))]]),
                        np.r_[-rc_b, params.gamma_cap * math.cos(math.pi / m) - rc_o], [*free, (0, None)],
                        _sparse_sides(omega.size, m))
    if res.status != 0:
        raise ValueError(f"learning-filter synthesis failed: {res.message}")
    t_band = float(res.x[-1])
    # Stage 2: the smallest out-of-band peak (2M-gon) keeping the in-band bound within band_slack
    # (M/2-gon: a relaxed bound, its polygon error is part of the slack).
    # The cutting planes start from the sparse sides and each polygon's sides that are (nearly) the
    # largest at stage 1's solution: where |E| will bind, so that 1-3 solves remain instead of 4-5.
    mb = max(m // 2, 4)
    rows_b, rc_b = _polygon_rows(a[:nb], mb)
    rows_o, rc_o = _polygon_rows(a[nb:], 2 * m)
    y1 = res.x[:-1]
    start = np.r_[_sparse_sides(nb, mb).ravel() | _near_largest(rc_b + rows_b @ y1, mb),
                  _sparse_sides(omega.size - nb, 2 * m).ravel() | _near_largest(rc_o + rows_o @ y1, 2 * m)]
    cap = params.gamma_cap * math.cos(math.pi / (2 * m))
    res2 = _linprog_rows(np.r_[np.zeros(n_var), 1.0],
                         np.block([[rows_b, np.zeros((rows_b.shape[0], 1))], [rows_o, -np.ones((rows_o.shape[0], 1))]]),
                         np.r_[params.band_slack * t_band + 1e-9 - rc_b, -rc_o], [*free, (0, cap)], start)
    if res2.status == 0:
        res = res2
    else:
        log.warning("learning-filter synthesis: second stage failed (%s); keeping the first", res2.message)
    return basis @ res.x[:-1], t_band


def synthesize_filter(loop: TrackingLoop, e_p_m: np.ndarray, params: SynthesisParams) -> LearningFilter:
    """Fit the FIR taps of ``L`` by linear programming.

    Stage 1 minimises ``t`` subject to ``|E(e^jw)| <= t`` on a grid over ``e_p``'s energy
    band and ``|E(e^jw)| <= gamma_cap`` on a grid outside it; stage 2 minimises the
    out-of-band peak with the in-band bound relaxed to ``band_slack * t``.  ``|.|`` is
    replaced by an outer polygon (the cap is tightened by ``cos(pi/M)`` so that it holds
    on the grid).  The result is then checked on a dense grid; frequencies where
    ``|E|`` still exceeds the cap between grid points are added and the programme is
    solved again (at most ``repair_rounds`` times). An identical programme is solved once per
    process (the same filter object is returned).

    Raises
    ------
    ValueError
        If ``e_p`` is zero, or if the programme has no solution.
    """
    ts = loop.ts_s
    f_lo, f_hi = energy_band(e_p_m, params.energy_fraction, ts)
    w_lo, w_hi = 2 * math.pi * f_lo * ts, max(2 * math.pi * f_hi * ts, 1e-4)
    band, out = _grid(w_lo, w_hi, params)
    t_sys = feedback_response(loop)
    omega = np.concatenate([band, out])
    t_resp = freq_response(t_sys, omega)
    check = dense_grid()
    check = check[(check < w_lo) | (check > w_hi)]
    t_check = freq_response(t_sys, check)
    key = lti.digest(ts, params, omega, t_resp, t_check)  # everything the programme depends on
    known = _SOLVED.get(key)
    if known is not None:
        return known
    for round_ in range(params.repair_rounds + 1):
        taps, t_band = _solve_on_grid(t_resp, omega, band.size, params)
        mag = np.abs(1.0 + t_check * (_fir_response(check, params.taps, params.lookahead) @ taps))
        over = np.flatnonzero(mag > params.gamma_cap * (1.0 + 1e-3))
        if over.size == 0 or round_ == params.repair_rounds:
            break
        # the worst point of every run of consecutive violations
        runs = np.split(over, np.flatnonzero(np.diff(over) > 1) + 1)
        worst = np.array([r[np.argmax(mag[r])] for r in runs])
        log.debug("synthesis: |E| up to %.4f off the grid; adding %d frequencies", mag.max(), worst.size)
        omega = np.concatenate([omega, check[worst]])
        t_resp = np.concatenate([t_resp, t_check[worst]])
    log.debug("synthesised %s filter: %d taps, p=%d, in-band bound %.4g", params.kind, params.taps,
              params.lookahead, t_band)
    filt = LearningFilter(taps=tuple(float(v) for v in taps), lookahead_steps=params.lookahead, ts_s=ts)
    return _SOLVED.put(key, filt)

