"""Airborne segments: where a log holds flight worth estimating from (pure, no I/O).

A segment is a span where the vehicle is armed and its land detector says it is in the air
(take-off and landing count as in the air). Without land-detector data the armed spans are
used, with a warning. Spans shorter than ``min_duration_s`` are listed as rejected with the
reason: a land detector flickering for a second during a ground run-up is not a flight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.replay.logdata import Series

__all__ = ["Segment", "SegmentParams", "airborne_segments", "state_at"]


@dataclass(frozen=True)
class SegmentParams:
    """How airborne segments are found.

    Attributes
    ----------
    min_duration_s : float
        Shortest span accepted as a flight. Default 2.0, range [0, 600], s.
    trim_start_s : float
        Time dropped after take-off is detected (ground effect, spool-up). Default 0.0,
        range [0, 60], s.
    trim_end_s : float
        Time dropped before landing is detected. Default 0.0, range [0, 60], s.
    """

    min_duration_s: float = 2.0
    trim_start_s: float = 0.0
    trim_end_s: float = 0.0

    def __post_init__(self) -> None:
        for name, hi in (("min_duration_s", 600.0), ("trim_start_s", 60.0), ("trim_end_s", 60.0)):
            value = getattr(self, name)
            if not (0.0 <= value <= hi):
                raise ValueError(f"{name} must be in [0, {hi:g}] s, got {value!r}")


@dataclass(frozen=True)
class Segment:
    """A span of the log's clock.

    Attributes
    ----------
    t_start_s, t_end_s : float
        Start and end on the log's own clock, seconds.
    reason : str
        ``""`` for an accepted segment; otherwise why it was rejected.
    """

    t_start_s: float
    t_end_s: float
    reason: str = ""

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


def state_at(series: Series, t_s: np.ndarray, *, before: float = 0.0) -> np.ndarray:
    """Zero-order hold of a state series at times ``t_s`` (``before`` ahead of its first sample)."""
    if len(series) == 0:
        return np.full(np.shape(t_s), before)
    idx = np.searchsorted(series.t_s, t_s, side="right") - 1
    out = series.value[np.clip(idx, 0, None)].astype(np.float64)
    out[idx < 0] = before
    return out


def _spans(t: np.ndarray, on: np.ndarray, t_end_s: float) -> list[tuple[float, float]]:
    spans, start = [], None
    for ti, oi in zip(t, on):
        if oi and start is None:
            start = float(ti)
        elif not oi and start is not None:
            spans.append((start, float(ti)))
            start = None
    if start is not None:
        spans.append((start, max(start, t_end_s)))
    return spans


def airborne_segments(armed: Series, in_air: Series | None, t_end_s: float,
                      params: SegmentParams | None = None) -> tuple[list[Segment], list[Segment], list[str]]:
    """Find the airborne spans.

    Parameters
    ----------
    armed : Series
        Armed state changes (1 armed, 0 disarmed).
    in_air : Series or None
        Land-detector changes (1 in the air, 0 landed); None if the log has none.
    t_end_s : float
        End of the log's clock: a span still open there ends there.
    params : SegmentParams, optional

    Returns
    -------
    accepted : list of Segment
    rejected : list of Segment
        Spans that were armed and in the air but too short (``reason`` says so).
    notes : list of str
        Statements about how the segments were found (for the report).
    """
    params = params or SegmentParams()
    notes: list[str] = []
    if len(armed) == 0:
        return [], [], ["no armed-state information in the log: nothing treated as airborne"]
    if in_air is None:
        notes.append("no land-detector state in the log: armed spans are treated as airborne")
        t = armed.t_s
        on = armed.value > 0.5
    else:
        t = np.union1d(armed.t_s, in_air.t_s)
        on = (state_at(armed, t) > 0.5) & (state_at(in_air, t) > 0.5)
    accepted, rejected = [], []
    for t0, t1 in _spans(t, on, t_end_s):
        a, b = t0 + params.trim_start_s, t1 - params.trim_end_s
        if b - a < params.min_duration_s:
            rejected.append(Segment(t0, t1, f"armed and in the air for only {t1 - t0:.2f} s "
                                             f"(minimum {params.min_duration_s:g} s)"))
        else:
            accepted.append(Segment(a, b))
    return accepted, rejected, notes
