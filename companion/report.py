"""Flight records, metrics and figures.

A :class:`FlightRecord` is the per-control-step history of one flight (what ``signals.csv``
holds). Metrics follow the paper's scenario: z error in the paper frame (ENU, z up), the grasp
window [5, 7] s and the release window [15, 17] s of mission time (both configurable through the
mission's grasp/release times). Figures are written with matplotlib's Agg backend.
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import numpy as np

__all__ = [
    "COLUMNS", "StepRecord", "FlightRecord", "FlightRecorder", "box_induced_peak", "box_induced_peaks", "flight_metrics",
    "thrust_noise_pct",
    "all_event_times", "event_times", "zoom_limits", "jsonable", "plot_flight", "plot_comparison", "plot_event_windows",
    "read_signals_csv",
]

_LOG = logging.getLogger(__name__)

class StepRecord(NamedTuple):
    """One control step as recorded in ``signals.csv`` (paper frame: ENU, z up; SI units).

    The CSV's columns are these fields, in this order (:data:`COLUMNS`).
    """

    time_s: float
    t_mission_s: float
    phase: str
    ref_x_m: float
    ref_y_m: float
    ref_z_m: float
    x_m: float
    y_m: float
    z_m: float
    vx_m_s: float
    vy_m_s: float
    vz_m_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    u_bar_n: float
    d_hat_n: float
    d_f_n: float
    u1_n: float
    thrust_norm: float
    hover_thrust_norm: float
    e_z_m: float
    valid: float
    az_m_s2: float = math.nan
    dropped: float = 0.0


#: Columns of ``signals.csv``, in order: the fields of :class:`StepRecord`.
COLUMNS: tuple[str, ...] = StepRecord._fields
_NUMERIC = tuple(c for c in COLUMNS if c != "phase")
_INDEX = {name: i for i, name in enumerate(COLUMNS)}
@dataclass
class FlightRecord:
    """Arrays of one flight, one entry per control step (see :data:`COLUMNS`)."""

    data: dict[str, np.ndarray]
    phase: list[str] = field(default_factory=list)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def __len__(self) -> int:
        return len(self.phase)


class FlightRecorder:
    """Accumulates rows during a flight; cheap per step (one tuple append)."""

    def __init__(self) -> None:
        self._rows: list[tuple] = []

    def append(self, row: StepRecord) -> None:
        """Append one :class:`StepRecord`.

        Raises
        ------
        TypeError
            If ``row`` is not a StepRecord (positional tuples are no longer accepted).
        """
        if not isinstance(row, StepRecord):
            raise TypeError(f"FlightRecorder.append needs a StepRecord, got {type(row).__name__}")
        self._rows.append(row)

    def __len__(self) -> int:
        return len(self._rows)

    def record(self) -> FlightRecord:
        if not self._rows:
            return FlightRecord({c: np.zeros(0) for c in _NUMERIC}, [])
        cols = list(zip(*self._rows))
        data = {name: np.asarray(cols[_INDEX[name]], dtype=float) for name in _NUMERIC}
        return FlightRecord(data, [str(p) for p in cols[_INDEX["phase"]]])

    def write_csv(self, path: Path) -> None:
        """Write ``signals.csv`` with full float precision (``repr``)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(COLUMNS)
            for row in self._rows:
                writer.writerow([v if isinstance(v, str) else repr(float(v)) for v in row])


def read_signals_csv(path: str | Path) -> FlightRecord:
    """Read a ``signals.csv`` written by :class:`FlightRecorder`.

    Raises
    ------
    ValueError
        If the file lacks required columns.
    """
    path = Path(path)
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in ("time_s", "t_mission_s", "z_m", "e_z_m", "d_hat_n") if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not a flight signals file (missing columns {', '.join(missing)})")
        rows = list(reader)
    data = {c: np.array([float(r[c]) for r in rows]) for c in _NUMERIC if c in (rows[0] if rows else {})}
    return FlightRecord(data, [r.get("phase", "") for r in rows])


def _window_peak(t: np.ndarray, e: np.ndarray, lo: float, hi: float) -> float:
    sel = (t >= lo) & (t <= hi) & np.isfinite(e)
    return float(np.max(np.abs(e[sel]))) if np.any(sel) else math.nan


def flight_metrics(rec: FlightRecord, *, mode: str, crashed: bool, grasp_time_s: float = 5.0,
                   release_time_s: float = 15.0, window_s: float = 2.0, takeoff_duration_s: float = 3.0,
                   land_time_s: float = 18.0, nobox: FlightRecord | None = None) -> dict:
    """The ``companion fly`` metrics.

    Keys: ``mode``, ``crashed``, ``min_z_m`` (lowest altitude between the end of take-off and the
    start of the descent), ``peak_err_grasp_m`` / ``peak_err_release_m`` (max |e_z| over
    [t_grasp, t_grasp + window] and [t_release, t_release + window]), ``rms_err_m`` (RMS of e_z over
    the same span as ``min_z_m``), ``samples``, ``duration_s``, ``thrust_noise_pct`` (std of the
    normalised thrust over the 2 s before the grasp, % of its mean) and, when ``nobox`` is given,
    ``box_peak_m`` (peak |e_z - e_z_nobox| over the carry and release window
    [t_grasp, t_release + 3 s], :func:`box_induced_peak`).
    """
    t = rec["t_mission_s"] if len(rec) else np.zeros(0)
    e = rec["e_z_m"] if len(rec) else np.zeros(0)
    z = rec["z_m"] if len(rec) else np.zeros(0)
    span = (t >= takeoff_duration_s) & (t <= land_time_s) & np.isfinite(z)
    min_z = float(np.min(z[span])) if np.any(span) else math.nan
    err_span = span & np.isfinite(e)  # invalid rows (no setpoint) carry NaN errors: skip them
    rms = float(np.sqrt(np.mean(e[err_span] ** 2))) if np.any(err_span) else math.nan
    return {
        "mode": mode,
        "crashed": bool(crashed),
        "min_z_m": min_z,
        "peak_err_grasp_m": _window_peak(t, e, grasp_time_s, grasp_time_s + window_s),
        "peak_err_release_m": _window_peak(t, e, release_time_s, release_time_s + window_s),
        "rms_err_m": rms,
        "samples": int(len(rec)),
        "duration_s": float(t[np.isfinite(t)].max()) if np.any(np.isfinite(t)) else 0.0,
        "thrust_noise_pct": thrust_noise_pct(t, rec["thrust_norm"], grasp_time_s) if len(rec) else math.nan,
        **({} if nobox is None or not len(rec) else {"box_peak_m": box_induced_peak(
            t, e, nobox["t_mission_s"], nobox["e_z_m"], grasp_time_s=grasp_time_s, release_time_s=release_time_s)}),
    }


def thrust_noise_pct(t_s: np.ndarray, thrust_norm: np.ndarray, grasp_time_s: float, *, window_s: float = 2.0) -> float:
    """Std of the normalised thrust over the ``window_s`` before the grasp, as % of its mean.

    The steady no-box hover's thrust noise (what the sensor noise costs through the compensator).
    NaN if the window holds fewer than 10 finite samples.
    """
    t, th = np.asarray(t_s, float), np.asarray(thrust_norm, float)
    sel = (t >= grasp_time_s - window_s) & (t < grasp_time_s) & np.isfinite(th)
    if np.count_nonzero(sel) < 10:
        return math.nan
    mean = float(np.mean(th[sel]))
    return 100.0 * float(np.std(th[sel])) / mean if mean > 0 else math.nan


def box_induced_peak(t_s: np.ndarray, e_z_m: np.ndarray, t_nobox_s: np.ndarray, e_z_nobox_m: np.ndarray, *,
                     grasp_time_s: float = 5.0, release_time_s: float = 15.0, settle_s: float = 3.0) -> float:
    """Peak of |e_z - e_z_nobox| over the whole carry and release window
    ``[t_grasp, t_release + settle_s]`` (the no-box run interpolated onto this run's time)."""
    t, tn = np.asarray(t_s, float), np.asarray(t_nobox_s, float)
    ok = np.isfinite(tn) & np.isfinite(np.asarray(e_z_nobox_m, float))
    if not np.any(ok) or t.size == 0:
        return math.nan
    e_nobox = np.interp(t, tn[ok], np.asarray(e_z_nobox_m, float)[ok], left=np.nan, right=np.nan)
    return _window_peak(t, np.asarray(e_z_m, float) - e_nobox, grasp_time_s, release_time_s + settle_s)


def box_induced_peaks(rec: FlightRecord, nobox: FlightRecord, *, grasp_time_s: float = 5.0,
                      release_time_s: float = 15.0, window_s: float = 2.0) -> tuple[float, float]:
    """Peaks of |e_z(t) - e_z_nobox(t)| over the grasp and release windows.

    The no-box run is interpolated onto this run's mission time (in lockstep the grids coincide).
    """
    t = rec["t_mission_s"]
    tn = nobox["t_mission_s"]
    ok = np.isfinite(tn)
    if not np.any(ok) or len(t) == 0:
        return math.nan, math.nan
    e_nobox = np.interp(t, tn[ok], nobox["e_z_m"][ok], left=np.nan, right=np.nan)
    diff = rec["e_z_m"] - e_nobox
    return (_window_peak(t, diff, grasp_time_s, grasp_time_s + window_s),
            _window_peak(t, diff, release_time_s, release_time_s + window_s))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_flight(rec: FlightRecord, out_dir: Path, *, title: str = "") -> list[Path]:
    """Write ``z.png`` (altitude and reference) and ``disturbance.png`` (d_hat, d_f) for one flight."""
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    t = rec["t_mission_s"]
    paths = []
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, rec["ref_z_m"], "k--", lw=1, label="reference")
    ax.plot(t, rec["z_m"], lw=1.2, label="z (telemetry)")
    for name, t_ev in event_times(rec).items():
        ax.axvline(t_ev, color="0.4", lw=0.8, ls=":")
        ax.text(t_ev, 1.0, f" {name}", transform=ax.get_xaxis_transform(), fontsize=7, va="top")
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel(SIGNAL_LABELS["z_m"])
    ax.set_title(title or "altitude")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    paths.append(out_dir / "z.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, rec["d_hat_n"], lw=1.2, label="DOB estimate d_hat")
    if np.any(rec["d_f_n"] != 0):
        ax.plot(t, rec["d_f_n"], lw=1.0, label="feed-forward d_f")
        ax.plot(t, rec["d_hat_n"] + rec["d_f_n"], lw=1.0, label="d_hat + d_f")
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel(SIGNAL_LABELS["d_hat_n"])
    ax.set_title((title + ": " if title else "") + "disturbance estimate")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    paths.append(out_dir / "disturbance.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


#: Axis labels of the recorded signals (the paper's frame: x east, y north, z up).
SIGNAL_LABELS = {
    "x_m": "x (east) [m]", "y_m": "y (north) [m]", "z_m": "height z [m]",
    "vx_m_s": "vx (east) [m/s]", "vy_m_s": "vy (north) [m/s]", "vz_m_s": "vz (up) [m/s]",
    "d_hat_n": "disturbance, z up [N]", "d_f_n": "feed-forward, z up [N]", "e_z_m": "height error [m]",
    "thrust_norm": "thrust [0..1]",
}
_REFERENCE = {"x_m": "ref_x_m", "y_m": "ref_y_m", "z_m": "ref_z_m"}


def event_times(rec: FlightRecord) -> dict[str, float]:
    """Mission times of the grasp (the carry starts) and the release (the carry ends), s."""
    t = rec["t_mission_s"]
    out = {}
    for name, phase in (("grasp", "carry"), ("release", "hover_after")):
        idx = next((i for i, p in enumerate(rec.phase) if p == phase), None)
        if idx is not None:
            out[name] = float(t[idx])
    return out


def _longest(records: dict[str, FlightRecord]) -> FlightRecord | None:
    """The record that covers the most mission time (a crashed run stops early)."""
    spans = [(float(r["t_mission_s"][-1] - r["t_mission_s"][0]), i, r) for i, r in enumerate(records.values()) if len(r)]
    return max(spans)[2] if spans else None


def all_event_times(records: Iterable[FlightRecord]) -> dict[str, float]:
    """:func:`event_times` of the first record that has each event (grasp, release)."""
    out: dict[str, float] = {}
    for rec in records:
        if len(rec):
            for name, t_ev in event_times(rec).items():
                out.setdefault(name, t_ev)
    return out


def _mark_events(ax, events: dict[str, float]) -> None:
    for name, t_ev in events.items():
        ax.axvline(t_ev, color="0.4", lw=0.8, ls=":")
        ax.text(t_ev, 1.0, f" {name}", transform=ax.get_xaxis_transform(), fontsize=7, va="top")


def zoom_limits(shown: list[tuple[np.ndarray, np.ndarray]], lo_t: float, hi_t: float,
                min_span: float = 1e-3) -> tuple[float, float] | None:
    """y limits that hold the curves ``(t, y)`` inside ``[lo_t, hi_t]`` with a 10 % margin (None: no data there)."""
    inside = [y[(x >= lo_t) & (x <= hi_t) & np.isfinite(y)] for x, y in shown]
    inside = [v for v in inside if v.size]
    if not inside:
        return None
    lo, hi = min(float(v.min()) for v in inside), max(float(v.max()) for v in inside)
    pad = 0.1 * max(hi - lo, min_span)
    return lo - pad, hi + pad


def _zoom_y(ax, shown: list[tuple[np.ndarray, np.ndarray]], lo_t: float, hi_t: float) -> None:
    limits = zoom_limits(shown, lo_t, hi_t)
    if limits is not None:
        ax.set_ylim(*limits)


def plot_comparison(records: dict[str, FlightRecord], out_path: Path, *, signals: Iterable[str],
                    title: str, ylabel: str = "", truth: tuple[np.ndarray, np.ndarray] | None = None,
                    xlim: tuple[float, float] | None = None, zoom: bool = False) -> Path:
    """One figure, one subplot per signal, one line per labelled record, a legend in every panel.

    Positions get the reference of the record that flew longest (a crashed run's stops early) as
    a dashed line; the grasp and release are marked wherever any record has them; with ``zoom``
    each axis is scaled to the data inside ``xlim``. Labels are in the paper's frame (z up).
    """
    plt = _pyplot()
    signals = list(signals)
    ref_rec = _longest(records)
    events = all_event_times(records.values())
    fig, axes = plt.subplots(len(signals), 1, figsize=(8, 2.6 * len(signals)), sharex=True, squeeze=False)
    for ax, sig in zip(axes[:, 0], signals):
        shown = []
        if truth is not None and sig.startswith("d_"):
            ax.plot(truth[0], truth[1], "k--", lw=1, label="actual disturbance")
            shown.append((truth[0], truth[1]))
        if ref_rec is not None and sig in _REFERENCE:
            ax.plot(ref_rec["t_mission_s"], ref_rec[_REFERENCE[sig]], "k--", lw=0.9, label="reference")
            shown.append((ref_rec["t_mission_s"], ref_rec[_REFERENCE[sig]]))
        for label, rec in records.items():
            ax.plot(rec["t_mission_s"], rec[sig], lw=1.1, label=label)
            shown.append((rec["t_mission_s"], rec[sig]))
        _mark_events(ax, events)
        ax.set_ylabel(SIGNAL_LABELS.get(sig, f"{sig} {ylabel}".strip()))
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
        if xlim:
            ax.set_xlim(*xlim)
            if zoom:
                _zoom_y(ax, shown, *xlim)
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("mission time [s]")
    fig.tight_layout()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path


def plot_event_windows(records: dict[str, FlightRecord], out_path: Path, *, title: str, signal: str = "z_m",
                       before_s: float = 0.5, after_s: float = 3.0,
                       styles: dict[str, dict] | None = None) -> Path:
    """The grasp and the release side by side, each panel zoomed on its window.

    One panel per event (``[t_event - before_s, t_event + after_s]``), its y axis scaled to the
    data inside that window only (a few centimetres around a 1 m hover, so millimetre dips show),
    the reference of the longest record dashed, the event marked, a legend in each panel.
    ``styles`` gives per-label line keyword arguments (e.g. a thin grey no-box run).
    """
    plt = _pyplot()
    styles = styles or {}
    events = all_event_times(records.values())
    ref_rec = _longest(records)
    names = [n for n in ("grasp", "release") if n in events]
    fig, axes = plt.subplots(1, max(len(names), 1), figsize=(10, 3.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        t_ev = events[name]
        lo, hi = t_ev - before_s, t_ev + after_s
        shown = []
        if ref_rec is not None and signal in _REFERENCE:
            ax.plot(ref_rec["t_mission_s"], ref_rec[_REFERENCE[signal]], "k--", lw=0.9, label="reference")
            shown.append((ref_rec["t_mission_s"], ref_rec[_REFERENCE[signal]]))
        for label, rec in records.items():
            ax.plot(rec["t_mission_s"], rec[signal], **{"lw": 1.2, **styles.get(label, {})}, label=label)
            shown.append((rec["t_mission_s"], rec[signal]))
        _mark_events(ax, {name: t_ev})
        ax.set_xlim(lo, hi)
        _zoom_y(ax, shown, lo, hi)
        ax.set_title(f"{name} at {t_ev:.1f} s", fontsize=9)
        ax.set_xlabel("mission time [s]")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    axes[0, 0].set_ylabel(SIGNAL_LABELS.get(signal, signal))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=110)
    plt.close(fig)
    return out_path


def format_cell(v: object, digits: int = 4, *, fixed: bool = False) -> str:
    """A table cell: ``-`` for a missing or non-finite value, yes/no for booleans, floats with
    ``digits`` decimals (``fixed``) or significant digits."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}f}" if fixed else f"{v:.{digits}g}"
    return str(v)


def jsonable(obj):
    """``obj`` with non-finite floats as None and numpy scalars as Python numbers (for JSON)."""
    if isinstance(obj, (np.floating, np.integer)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj
