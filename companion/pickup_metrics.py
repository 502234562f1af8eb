"""What a pickup flight shows the user: pickup time, the height error of each phase, saturation.

Pure functions of a flight's recorded signals (:class:`companion.report.FlightRecord`, mission
time, z up) and the pickup mission's event times (:attr:`companion.pickup.PickupMission.times`).
The truth-side figures (the box's lift-off, its touchdown speed) and the box-induced peak
(against a no-box flight) are the lab's: the companion cannot see them.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["pickup_duration_s", "phase_peak_m", "saturated_s", "pickup_flight_metrics", "PICKUP_WINDOW_S"]

#: Seconds after the lift's end (or after the release) that a phase's peak still covers.
PICKUP_WINDOW_S = 2.0


def pickup_duration_s(t_s: np.ndarray, e_z_m: np.ndarray, grab_s: float, lift_end_s: float, *,
                      tol_m: float = 0.02, hold_s: float = 0.5) -> float:
    """Grab command to the box held at the carry height: the start of the first stretch after the
    lift's end in which |e_z| < ``tol_m`` for ``hold_s``; NaN if there is none (or no grab)."""
    t, e = np.asarray(t_s, float), np.asarray(e_z_m, float)
    if not (math.isfinite(grab_s) and math.isfinite(lift_end_s)):
        return math.nan
    since = None
    for ti, ei in zip(t, e):
        if ti < lift_end_s:
            continue
        if math.isfinite(ei) and abs(ei) < tol_m:
            if since is None:
                since = ti
            if ti - since >= hold_s:
                return float(since - grab_s)
        else:
            since = None
    return math.nan


def phase_peak_m(t_s: np.ndarray, e_z_m: np.ndarray, lo_s: float, hi_s: float) -> float:
    """Peak |e_z| over mission times [lo_s, hi_s] (NaN if empty or unbounded)."""
    if not (math.isfinite(lo_s) and math.isfinite(hi_s)):
        return math.nan
    t, e = np.asarray(t_s, float), np.asarray(e_z_m, float)
    sel = (t >= lo_s) & (t <= hi_s) & np.isfinite(e)
    return float(np.max(np.abs(e[sel]))) if np.any(sel) else math.nan


def saturated_s(t_s: np.ndarray, thrust_norm: np.ndarray, lo_s: float, hi_s: float, *, min_norm: float,
                max_norm: float, sample_time_s: float) -> float:
    """Time at the thrust limits (within 1e-6 of ``min_norm`` or ``max_norm``) over [lo_s, hi_s], s."""
    t, th = np.asarray(t_s, float), np.asarray(thrust_norm, float)
    sel = (t >= lo_s) & (t <= hi_s) & np.isfinite(th)
    at = (th[sel] >= max_norm - 1e-6) | (th[sel] <= min_norm + 1e-6)
    return float(np.count_nonzero(at)) * sample_time_s


def pickup_flight_metrics(rec, times: dict, *, lift_speed_m_s: float, lift_duration_s: float, delivery: str,
                          min_norm: float, max_norm: float, sample_time_s: float,
                          settle_tol_m: float = 0.02, settle_s: float = 0.5) -> dict:
    """The pickup's metrics of one flight (the companion's side).

    Keys: ``scenario`` ("pickup"), ``lift_speed_m_s``, ``pickup_duration_s`` (NaN unless the mission
    went on to carry the box),
    ``total_peak_pickup_m`` (peak |e_z| from the grab to ``PICKUP_WINDOW_S`` after the lift's
    end), ``total_peak_place_m`` (from the start of the set-down's descent, or the drop's release,
    to ``PICKUP_WINDOW_S`` after the release), ``saturated_s`` and ``saturated_place_s`` (time at
    the thrust limits over the same two windows) and the mission's event times (``*_mission_s``).
    """
    t = rec["t_mission_s"] if len(rec) else np.zeros(0)
    e = rec["e_z_m"] if len(rec) else np.zeros(0)
    th = rec["thrust_norm"] if len(rec) else np.zeros(0)
    grab, lift = times.get("grab", math.nan), times.get("lift", math.nan)
    lift_end = lift + lift_duration_s
    release = times.get("release", math.nan)
    place_start = times.get("place", math.nan) if delivery == "set_down" else release
    out = {
        "scenario": "pickup",
        "lift_speed_m_s": float(lift_speed_m_s),
        # only a lift the mission carried on from (not a snag, a miss or a refusal)
        "pickup_duration_s": pickup_duration_s(t, e, grab, lift_end, tol_m=settle_tol_m, hold_s=settle_s)
        if math.isfinite(times.get("carry", math.nan)) else math.nan,
        "total_peak_pickup_m": phase_peak_m(t, e, grab, lift_end + PICKUP_WINDOW_S),
        "total_peak_place_m": phase_peak_m(t, e, place_start, release + PICKUP_WINDOW_S),
    }
    for key, lo, hi in (("saturated_s", grab, lift_end + PICKUP_WINDOW_S),
                        ("saturated_place_s", place_start, release + PICKUP_WINDOW_S)):
        out[key] = (saturated_s(t, th, lo, hi, min_norm=min_norm, max_norm=max_norm, sample_time_s=sample_time_s)
                    if math.isfinite(lo) and math.isfinite(hi) else math.nan)
    for name, value in times.items():
        out[f"{name}_mission_s"] = value
    return out
