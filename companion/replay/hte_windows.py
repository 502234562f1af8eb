"""The stretches of a log that test a hover-thrust estimator hardest: its longest hover and its
fastest thrust change, both inside the span where PX4's own estimate is valid.

A long hover shows what accumulates (an estimate that drifts from PX4's while PX4's stays
flat); a fast thrust change shows what lags (the thrust, the acceleration or the step times out
of step with what PX4 fused). Pure functions on a :class:`companion.replay.hte_feed.HteFeed`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["HOVER_SPEED_XY_MAX_M_S", "HOVER_VZ_MAX_M_S", "HteWindow", "THRUST_RATE_SPAN_S", "fastest_thrust_change",
           "longest_hover"]

#: Largest |vz| of a hover, m/s.
HOVER_VZ_MAX_M_S = 0.3
#: Largest horizontal speed of a hover, m/s.
HOVER_SPEED_XY_MAX_M_S = 0.5
#: Span over which the thrust rate is measured, s (the change from one end to the other).
THRUST_RATE_SPAN_S = 0.2
#: Half width of the window around the fastest thrust change, s.
CHANGE_HALF_WIDTH_S = 1.0
#: Longest gap in PX4's valid estimate inside one window, s.
_MAX_GAP_S = 0.5


@dataclass(frozen=True)
class HteWindow:
    """A stretch of a log.

    Attributes
    ----------
    t_start_s, t_end_s : float
        Bounds on the log clock, s.
    kind : str
        ``"longest hover"`` or ``"fastest thrust change"``.
    thrust_rate_1_s : float
        Largest |vertical thrust change| / :data:`THRUST_RATE_SPAN_S` inside it, normalised thrust / s.
    """

    t_start_s: float
    t_end_s: float
    kind: str
    thrust_rate_1_s: float

    @property
    def duration_s(self) -> float:
        """Length, s."""
        return self.t_end_s - self.t_start_s


def _valid_span(feed) -> tuple[float, float]:
    ok = feed.px4_valid & np.isfinite(feed.px4_hover_thrust_norm)
    if not ok.any():
        raise ValueError(f"{feed.path}: PX4's estimate is never valid: no window to pick")
    t = feed.px4_t_s[ok]
    return float(t[0]), float(t[-1])


def _thrust_rate(feed) -> np.ndarray:
    """|vertical thrust change over the last THRUST_RATE_SPAN_S| / span at every feed row."""
    t, thr = feed.t_s, feed.thrust_up_norm
    j = np.clip(np.searchsorted(t, t - THRUST_RATE_SPAN_S), 0, None)
    rate = np.abs(thr - thr[j]) / THRUST_RATE_SPAN_S
    return np.where(np.isfinite(rate), rate, 0.0)


def longest_hover(feed) -> HteWindow | None:
    """The longest stretch inside PX4's valid span with |vz| <= :data:`HOVER_VZ_MAX_M_S` and a
    horizontal speed <= :data:`HOVER_SPEED_XY_MAX_M_S` throughout (feed rows at most 0.5 s apart);
    None when the vehicle never hovers there (a climb-out log).

    Raises
    ------
    ValueError
        If PX4's estimate is never valid.
    """
    lo, hi = _valid_span(feed)
    t = feed.t_s
    calm = ((np.abs(feed.vz_ned_m_s) <= HOVER_VZ_MAX_M_S) & (np.hypot(feed.vx_m_s, feed.vy_m_s) <= HOVER_SPEED_XY_MAX_M_S)
            & (t >= lo) & (t <= hi))
    best = (0.0, -1, -1)
    start = -1
    for k in range(t.shape[0] + 1):
        inside = k < t.shape[0] and calm[k] and (start < 0 or t[k] - t[k - 1] <= _MAX_GAP_S)
        if inside and start < 0:
            start = k
        elif not inside and start >= 0:
            if t[k - 1] - t[start] > best[0]:
                best = (float(t[k - 1] - t[start]), start, k - 1)
            start = k if k < t.shape[0] and calm[k] else -1
    if best[1] < 0:
        return None
    i0, i1 = best[1], best[2]
    rate = _thrust_rate(feed)[i0:i1 + 1]
    return HteWindow(float(t[i0]), float(t[i1]), "longest hover", float(rate.max()))


def fastest_thrust_change(feed) -> HteWindow:
    """:data:`CHANGE_HALF_WIDTH_S` either side of the fastest vertical thrust change inside PX4's
    valid span (clipped to that span).

    Raises
    ------
    ValueError
        If PX4's estimate is never valid.
    """
    lo, hi = _valid_span(feed)
    t = feed.t_s
    rate = _thrust_rate(feed)
    inside = (t >= lo + THRUST_RATE_SPAN_S) & (t <= hi)
    if not inside.any():
        raise ValueError(f"{feed.path}: PX4's valid span is shorter than {THRUST_RATE_SPAN_S} s")
    k = int(np.flatnonzero(inside)[np.argmax(rate[inside])])
    t_mid = float(t[k]) - 0.5 * THRUST_RATE_SPAN_S
    return HteWindow(max(lo, t_mid - CHANGE_HALF_WIDTH_S), min(hi, t_mid + CHANGE_HALF_WIDTH_S),
                     "fastest thrust change", float(rate[k]))
