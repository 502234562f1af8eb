"""Replay one log: find the airborne segments, run the estimators, compare, summarise.

:func:`replay_log` is the whole replay as one call (no files written); :func:`write_report`
writes ``replay.json`` and the plots; :func:`summary_text` is the short text for the terminal.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavkit.config import replace_checked
from companion.control.pipeline import ControlPipeline, PipelineConfig
from companion.control.thrust import ThrustModel
from companion.replay.estimate import (MAX_SAMPLE_GAP_S, EstimateTrace, run_dob_resampled, run_dob_steps, run_hte, run_hte_steps,
                                      smooth_zero_phase)
from companion.replay.hte_feed import compare_with_px4 as compare_hte_with_px4
from companion.replay.hte_feed import read_hte_feed, run_hte_feed
from companion.replay.logdata import LogData, ReplayError
from companion.replay.segments import Segment, SegmentParams, airborne_segments
from companion.replay.sources import FlightSignals, open_log

__all__ = ["ESTIMATORS", "SMOOTH_HZ", "ReplayOptions", "ReplayResult", "replay_log", "summary_text", "write_report"]

_LOG = logging.getLogger(__name__)

#: Estimators replay can run, best first.
ESTIMATORS = ("cdob", "hte")
#: Largest relative deviation of a recording's step interval from the control period for its
#: steps to be fed one for one (otherwise the log is resampled onto the control period).
_STEP_PERIOD_TOLERANCE = 0.05
#: Default cut-off of the offline zero-phase smoothing of the DOB's hover-thrust estimate, Hz.
#: A forward-backward Butterworth's kernel has negative side lobes: it starts reacting to a grasp
#: before it, and rings after the box's ramp. On the true hover thrust alone (the stub's 1 s
#: smoothstep box ramp, 0.5 -> 0.708) that method error is 0.75 % of the hover thrust 1-2 s before
#: the grasp at 0.5 Hz, 0.04 % at 0.75 Hz; higher cut-offs pass the flown DOB's noise on the
#: calibrated sensor noise. Measured on `companion fly --dob cdob` seeds 1-5 (replay of each),
#: worst |smoothed - true| / true over [grab-2, grab-1] s and [grab+transient+0.5 s, release-1 s]:
#: 0.5 Hz 1.07 %, 0.75 Hz 0.44 %, 1.0 Hz 0.85 %, 1.5 Hz 1.46 %.
SMOOTH_HZ = 0.75


@dataclass(frozen=True)
class ReplayOptions:
    """What to replay and with which vehicle model.

    Attributes
    ----------
    mass_kg : float or None
        Vehicle mass. When given, disturbance estimates are also reported in newtons. Range
        (0, 100], kg. Default None (the DOB then uses the flight configuration's nominal mass;
        its hover-thrust output does not depend on the mass).
    hover_thrust_norm : float or None
        Hover-thrust parameter of the thrust model (normalised). Default None: the log's
        ``MPC_THR_HOVER`` when it has one, else the flight configuration's. Range (0, 1).
    estimators : tuple of str
        Any of :data:`ESTIMATORS`. Default both.
    smooth_hz : float
        Cut-off of the zero-phase low pass applied offline to the DOB's hover-thrust estimate
        (0: off). Default :data:`SMOOTH_HZ`, range [0, 10], Hz.
    segments : SegmentParams
        How airborne spans are found.
    config : PipelineConfig
        The flight's control configuration (DOB, HTE, vehicle model, control period): the
        estimators are built exactly as :class:`ControlPipeline` builds them. Default: the
        flight defaults.
    """

    mass_kg: float | None = None
    hover_thrust_norm: float | None = None
    estimators: tuple[str, ...] = ESTIMATORS
    smooth_hz: float = SMOOTH_HZ
    segments: SegmentParams = field(default_factory=SegmentParams)
    config: PipelineConfig = field(default_factory=PipelineConfig)

    def __post_init__(self) -> None:
        if self.mass_kg is not None and not (0.0 < self.mass_kg <= 100.0):
            raise ValueError(f"mass_kg must be in (0, 100] kg, got {self.mass_kg!r}")
        if self.hover_thrust_norm is not None and not (0.0 < self.hover_thrust_norm < 1.0):
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {self.hover_thrust_norm!r}")
        if not (0.0 <= self.smooth_hz <= 10.0):
            raise ValueError(f"smooth_hz must be in [0, 10] Hz, got {self.smooth_hz!r}")
        unknown = [e for e in self.estimators if e not in ESTIMATORS]
        if unknown or not self.estimators:
            raise ValueError(f"unknown estimator(s) {', '.join(unknown) or '(none given)'}; "
                             f"choose from {', '.join(ESTIMATORS)}")


@dataclass
class ReplayResult:
    """Everything replay found and computed for one log."""

    log: LogData
    options: ReplayOptions
    segments: list[Segment]
    rejected: list[Segment]
    notes: list[str]
    traces: dict[str, list[EstimateTrace]]
    hover_thrust_norm_param: float
    mass_kg: float
    mass_known: bool
    live_comparison: dict | None = None
    px4_comparison: dict[str, dict] = field(default_factory=dict)
    cannot: list[str] = field(default_factory=list)
    px4_hte: dict | None = None

    @property
    def best(self) -> str | None:
        """The best estimator that produced output (cdob before hte)."""
        for name in ESTIMATORS:
            if any(len(tr.t_s) for tr in self.traces.get(name, [])):
                return name
        return None

    def joined(self, name: str) -> EstimateTrace:
        """One estimator's traces over all segments, concatenated."""
        parts = self.traces.get(name, [])
        if not parts:
            return EstimateTrace(np.zeros(0), np.zeros(0))
        d = [p.d_hat_n for p in parts if p.d_hat_n is not None]
        v = [p.valid for p in parts if p.valid is not None]
        sm = [p.smoothed_norm for p in parts if p.smoothed_norm is not None]
        return EstimateTrace(np.concatenate([p.t_s for p in parts]),
                             np.concatenate([p.hover_thrust_norm for p in parts]),
                             d_hat_n=np.concatenate(d) if d else None, valid=np.concatenate(v) if v else None,
                             smoothed_norm=np.concatenate(sm) if len(sm) == len(parts) else None)

    def primary(self, name: str) -> np.ndarray:
        """The estimate reported for ``name``: the smoothed one where it exists."""
        tr = self.joined(name)
        return tr.smoothed_norm if tr.smoothed_norm is not None else tr.hover_thrust_norm


def _pipeline_steps(log: LogData, signals: FlightSignals | None) -> list:
    """The recorded setpoints that came out of the control pipeline.

    With the live loop's ``signals.csv``: exactly the steps it recorded as valid (matched on the
    vehicle time of the sample each answers). Otherwise every setpoint with thrust: a zero-thrust,
    level setpoint is the proof-of-life stream sent before take-off, not a control step (the
    pipeline never sends less than its minimum thrust).
    """
    if signals is not None and signals.time_s.size:
        ok = np.isfinite(signals.time_s)
        if signals.valid is not None:
            ok &= signals.valid > 0.5
        wanted = {int(round(t * 1000.0)) for t in signals.time_s[ok]}
        return [s for s in log.steps if int(round(s.t_s * 1000.0)) in wanted]
    return [s for s in log.steps if s.thrust_norm > 0.0]


#: File in a ``companion fly`` folder holding the flight's PipelineConfig as JSON, when written.
FLIGHT_CONFIG = "pipeline.json"


def _flight_config(folder: Path, log: LogData) -> PipelineConfig | None:
    """The flight's own control configuration from ``DIR/pipeline.json`` (None if absent)."""
    from mavkit.config import ConfigError, from_mapping

    path = folder / FLIGHT_CONFIG
    if not path.is_file():
        return None
    try:
        return from_mapping(PipelineConfig, json.loads(path.read_text()))
    except (OSError, ValueError, ConfigError) as exc:
        log.warnings.append(f"{path}: not a usable pipeline configuration ({exc}); defaults used")
        return None


def _flight_mode(folder: Path) -> str:
    """The compensator a ``companion fly`` flight flew with (``metrics.json`` ``mode``), or ``""``."""
    try:
        mode = json.loads((folder / "metrics.json").read_text()).get("mode", "")
    except (OSError, ValueError, AttributeError):
        return ""
    return mode if isinstance(mode, str) else ""


def _steps_at_period(log: LogData, steps: list, period_s: float) -> bool:
    """Whether the control steps were taken at the control period (so can be fed one for one)."""
    if len(steps) < 10:
        return False
    t = np.array([s.t_s for s in steps])
    dt = np.diff(t)
    dt = dt[dt > 0]
    if dt.size == 0:
        return False
    ok = abs(float(np.median(dt)) - period_s) <= _STEP_PERIOD_TOLERANCE * period_s
    if not ok and log.format == "flight":
        log.warnings.append(f"control steps every {float(np.median(dt)):.4f} s, not the control period "
                            f"{period_s:g} s: resampled instead of replayed step for step")
    return ok


def _in_segments(t: np.ndarray, segments: list[Segment]) -> np.ndarray:
    keep = np.zeros(t.shape[0], dtype=bool)
    for s in segments:
        keep |= (t >= s.t_start_s) & (t <= s.t_end_s)
    return keep


def _diff_stats(a: np.ndarray, b: np.ndarray) -> dict:
    diff = np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))
    diff = diff[np.isfinite(diff)]
    if diff.size == 0:
        return {"samples": 0, "median_abs_diff": None, "max_abs_diff": None}
    return {"samples": int(diff.size), "median_abs_diff": float(np.median(diff)), "max_abs_diff": float(diff.max())}


def _compare_live(trace: EstimateTrace, signals: FlightSignals, *, replayed: np.ndarray | None = None,
                  live: np.ndarray | None = None) -> dict:
    """Replayed estimate against the live loop's ``signals.csv`` (same steps, same order).

    By default the DOB's ``d_hat`` (N); ``replayed``/``live`` compare other columns instead (the
    ``_n`` suffix of the keys then still names the figure, in the column's unit).
    """
    live_t, live_d = signals.time_s, signals.d_hat_n if live is None else live
    replayed = trace.d_hat_n if replayed is None else replayed
    if signals.valid is not None:
        keep = signals.valid > 0.5
        live_t, live_d = live_t[keep], live_d[keep]
    n = min(len(trace.t_s), len(live_t))
    out = {"replayed_steps": int(len(trace.t_s)), "live_steps": int(len(live_t))}
    if n == 0 or replayed is None:
        out.update(_diff_stats(np.zeros(0), np.zeros(0)))
        out["max_abs_diff_n"] = out.pop("max_abs_diff")
        out["median_abs_diff_n"] = out.pop("median_abs_diff")
        return out
    time_offset = float(np.nanmax(np.abs(trace.t_s[:n] - live_t[:n])))
    out.update(_diff_stats(replayed[:n], live_d[:n]))
    out["max_abs_diff_n"] = out.pop("max_abs_diff")
    out["median_abs_diff_n"] = out.pop("median_abs_diff")
    out["max_time_offset_s"] = time_offset
    return out


def replay_log(path: str | Path, options: ReplayOptions | None = None) -> ReplayResult:
    """Read ``path`` and replay its airborne segments through the estimators.

    Raises
    ------
    ReplayError
        The log cannot be read at all (missing, empty, unknown format, fully damaged).
    """
    options = options or ReplayOptions()
    log, signals = open_log(path)
    base = options.config
    if log.format == "flight" and options.config == PipelineConfig():
        base = _flight_config(Path(path), log) or base
    hover = options.hover_thrust_norm or log.hover_thrust_param_norm or base.vehicle.hover_thrust_norm
    if not (0.0 < hover < 1.0):
        log.warnings.append(f"logged hover thrust {hover!r} out of (0, 1): {base.vehicle.hover_thrust_norm} used")
        hover = base.vehicle.hover_thrust_norm
    mass = options.mass_kg or base.vehicle.mass_kg
    config = replace_checked(base, vehicle=replace_checked(base.vehicle, mass_kg=mass, hover_thrust_norm=hover))
    model = ControlPipeline(config).thrust_model
    t_end = log.t_last_s if math.isfinite(log.t_last_s) else 0.0
    segments, rejected, notes = airborne_segments(log.armed, log.in_air, t_end, options.segments)
    result = ReplayResult(log=log, options=options, segments=segments, rejected=rejected, notes=notes,
                          traces={}, hover_thrust_norm_param=hover, mass_kg=mass,
                          mass_known=options.mass_kg is not None or log.format == "flight")
    if not segments:
        result.cannot.append("no airborne segment: " + (
            "; ".join(s.reason for s in rejected) if rejected else
            "the vehicle was never armed and in the air" if len(log.armed) else "no armed-state information"))
        return result
    if len(log.z_ned_m) == 0:
        result.cannot.append("no local-position height in the log (LOCAL_POSITION_NED / vehicle_local_position)")
    if len(log.thrust_norm) == 0:
        result.cannot.append("no thrust setpoint in the log (SET_ATTITUDE_TARGET / ATTITUDE_TARGET / "
                             "vehicle_thrust_setpoint / actuator_controls_0)")
    if result.cannot:
        return result

    steps = _pipeline_steps(log, signals)
    stepwise = _steps_at_period(log, steps, config.sample_time_s)
    live_mode = _flight_mode(Path(path)) if signals is not None else ""
    if "cdob" in options.estimators:
        _run_cdob(result, config, model, steps if stepwise else None, signals if live_mode != "hte" else None)
    if "hte" in options.estimators:
        _run_hte(result, config, steps if stepwise else None, signals if live_mode == "hte" else None)
    _compare_px4(result)
    return result


def _split(full: EstimateTrace, segments: list[Segment]) -> list[EstimateTrace]:
    """One trace per segment, cut from a trace over the whole log."""
    out = []
    for seg in segments:
        k = (full.t_s >= seg.t_start_s) & (full.t_s <= seg.t_end_s)
        out.append(EstimateTrace(full.t_s[k], full.hover_thrust_norm[k],
                                 d_hat_n=None if full.d_hat_n is None else full.d_hat_n[k],
                                 valid=None if full.valid is None else full.valid[k]))
    return out


def _run_cdob(result: ReplayResult, config: PipelineConfig, model: ThrustModel, steps: list | None,
              signals: FlightSignals | None) -> None:
    """The DOB, step for step when the log holds the control steps, else resampled per segment."""
    log = result.log
    dob = ControlPipeline(config).dob  # built exactly as the live loop builds it
    if steps is not None:
        # the live loop's own sequence, from its first step: the live d_hat depends on all of it
        full = run_dob_steps(steps, dob, model, min_height_m=config.observer_min_height_m)
        if signals is not None:
            result.live_comparison = {**_compare_live(full, signals), "estimator": "cdob"}
        parts = _split(full, result.segments)
    else:
        parts = [p for s in result.segments
                 for p in run_dob_resampled(log.z_ned_m, log.thrust_norm, log.tilt_cos, s, dob, model)]
        if len(parts) > len(result.segments):
            log.warnings.append(f"gaps over {MAX_SAMPLE_GAP_S:g} s in the height samples: the DOB restarted "
                                f"after each ({len(parts)} stretches in {len(result.segments)} segment(s))")
    if result.options.smooth_hz > 0:
        parts = [smooth_zero_phase(p, result.options.smooth_hz) for p in parts]
    result.traces["cdob"] = parts


def _run_hte(result: ReplayResult, config: PipelineConfig, steps: list | None, signals: FlightSignals | None) -> None:
    """The HTE, step for step as the live hte mode feeds it, else at the local-position rate."""
    log, hover = result.log, result.hover_thrust_norm_param
    if steps is None and log.format == "ulog" and _run_px4_hte(result):
        return
    if steps is None:
        result.traces["hte"] = [run_hte(log.z_ned_m, log.vz_ned_m_s, log.az_ned_m_s2, log.thrust_norm, log.tilt_cos,
                                        s, config.hte, hover_thrust_norm=hover, accel_lpf_hz=config.px4_z.accel_lpf_hz)
                                for s in result.segments]
        return
    full = run_hte_steps(steps, ControlPipeline(config).hte, sample_time_s=config.sample_time_s,
                         accel_lpf_hz=config.px4_z.accel_lpf_hz, min_height_m=config.observer_min_height_m)
    if signals is not None and np.isfinite(signals.hover_thrust_norm).any():
        # the hover thrust the live loop used in hte mode: the estimate, taken into the thrust
        # model only while PX4 would call it valid
        last_valid = np.maximum.accumulate(np.where(full.valid, np.arange(len(full.t_s)), -1))
        used = np.where(last_valid >= 0, full.hover_thrust_norm[np.maximum(last_valid, 0)], hover)
        result.live_comparison = {**_compare_live(EstimateTrace(full.t_s, used), signals, replayed=used,
                                                  live=signals.hover_thrust_norm), "estimator": "hte"}
    result.traces["hte"] = _split(full, result.segments)


def _run_px4_hte(result: ReplayResult) -> bool:
    """PX4's hover-thrust estimator module on a ULog's own inputs (:mod:`companion.replay.hte_feed`).

    Returns False (with a warning) when the log lacks an input the module reads.
    """
    try:
        feed = read_hte_feed(result.log.path)
    except ReplayError as exc:
        result.log.warnings.append(f"PX4 hover-thrust estimator module not replayed: {exc}")
        return False
    if feed.missing:
        result.log.warnings.append("PX4 hover-thrust estimator module not replayed (HTE run without its gating): "
                                   "the log lacks " + ", ".join(feed.missing))
        return False
    rep = run_hte_feed(feed, mpc_thr_hover_norm=result.options.hover_thrust_norm)
    result.traces["hte"] = _split(EstimateTrace(rep.t_s, rep.hover_thrust_norm, valid=rep.valid), result.segments)
    result.px4_hte = {"method": "PX4 mc_hover_thrust_estimator module logic on the logged inputs",
                      "version": feed.version, "thrust_source": feed.thrust_source,
                      "local_position_rate_hz": round(feed.local_position_rate_hz, 2),
                      "params_from_log": list(feed.params_from_log),
                      "px4_comparison": compare_hte_with_px4(feed, rep) if feed.px4_t_s.size else None}
    return True


def _compare_px4(result: ReplayResult) -> None:
    """Median and max |ours - PX4's hover_thrust_estimate| at PX4's samples inside the segments."""
    px4 = result.log.px4_hover_thrust
    if not len(px4):
        return
    keep = _in_segments(px4.t_s, result.segments)
    for name in result.traces:
        tr = result.joined(name)
        if len(tr.t_s) < 2 or not keep.any():
            continue
        t = px4.t_s[keep]
        inside = (t >= tr.t_s[0]) & (t <= tr.t_s[-1])
        ours = np.interp(t[inside], tr.t_s, result.primary(name))
        result.px4_comparison[name] = _diff_stats(ours, px4.value[keep][inside])


def _floats(a: np.ndarray | None) -> list | None:
    if a is None:
        return None
    return [None if not math.isfinite(x) else float(x) for x in np.asarray(a, dtype=np.float64)]


def to_json(result: ReplayResult) -> dict:
    """The content of ``replay.json``."""
    log = result.log
    best = result.best
    estimators = {}
    for name in result.traces:
        tr = result.joined(name)
        entry = {"t_s": _floats(tr.t_s), "hover_thrust_norm": _floats(tr.hover_thrust_norm)}
        if tr.d_hat_n is not None:
            # the thrust that holds the disturbance, normalised (positive for a hanging box)
            entry["disturbance_thrust_norm"] = _floats(-tr.d_hat_n / ThrustModel(
                result.mass_kg, result.hover_thrust_norm_param).newtons_per_norm)
            if result.mass_known:
                entry["d_hat_n"] = _floats(tr.d_hat_n)
        if tr.valid is not None:
            entry["valid"] = [bool(v) for v in tr.valid]
        if tr.smoothed_norm is not None:
            entry["hover_thrust_norm_smoothed"] = _floats(tr.smoothed_norm)
        estimators[name] = entry
    if result.px4_hte is not None and "hte" in estimators:
        estimators["hte"].update(result.px4_hte)
    best_trace = result.joined(best) if best else None
    method = {"cdob": "conventional DOB (the flight code) expressed as hover thrust",
              "hte": "PX4-style hover-thrust estimator (the flight code)"}.get(best or "", "")
    if best_trace is not None and best_trace.smoothed_norm is not None:
        method += f", zero-phase {result.options.smooth_hz:g} Hz low pass (offline)"
    return {
        "log": {
            "path": str(log.path), "format": log.format, "autopilot": log.autopilot,
            "duration_s": log.duration_s, "t_first_s": _floats(np.array([log.t_first_s]))[0],
            "t_last_s": _floats(np.array([log.t_last_s]))[0], "messages": log.total_messages,
            "message_counts": log.message_counts, "thrust_source": log.thrust_source,
            "armed_time_s": armed_time_s(log), "events": [{"t_s": t, "kind": k} for t, k in log.events],
            "warnings": log.warnings,
        },
        "model": {"mass_kg": result.mass_kg if result.mass_known else None,
                  "hover_thrust_param_norm": result.hover_thrust_norm_param,
                  "control_period_s": result.options.config.sample_time_s},
        "segments": [{"t_start_s": s.t_start_s, "t_end_s": s.t_end_s} for s in result.segments],
        "rejected_segments": [{"t_start_s": s.t_start_s, "t_end_s": s.t_end_s, "reason": s.reason}
                              for s in result.rejected],
        "notes": result.notes,
        "cannot_estimate": result.cannot,
        "hover_thrust_estimate": {
            "estimator": best,
            "method": method,
            "t_s": _floats(best_trace.t_s) if best_trace is not None else [],
            "value": _floats(result.primary(best)) if best_trace is not None else [],
        },
        "estimators": estimators,
        "px4_hover_thrust_comparison": result.px4_comparison or None,
        "live_comparison": result.live_comparison,
    }


def armed_time_s(log: LogData) -> float:
    """Total armed time in the log, s."""
    if len(log.armed) == 0:
        return 0.0
    t_end = log.t_last_s if math.isfinite(log.t_last_s) else float(log.armed.t_s[-1])
    edges = np.append(log.armed.t_s, max(t_end, float(log.armed.t_s[-1])))
    return float(np.sum(np.diff(edges) * (log.armed.value > 0.5)))


def write_report(result: ReplayResult, out_dir: str | Path) -> list[Path]:
    """Write ``replay.json`` and the PNG plots into ``out_dir``; returns the paths written."""
    from companion.replay.plots import plot_replay

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        path = out / "replay.json"
        path.write_text(json.dumps(to_json(result), indent=1, allow_nan=False))
    except OSError as exc:
        raise ReplayError(f"cannot write to {out}: {exc.strerror or exc}") from None
    return [path, *plot_replay(result, out)]


def summary_text(result: ReplayResult) -> str:
    """A few lines for the terminal."""
    log = result.log
    lines = [f"{log.path}: {log.format}, autopilot {log.autopilot}, {log.duration_s:.1f} s, "
             f"{log.total_messages} messages of {len(log.message_counts)} kinds, armed {armed_time_s(log):.1f} s"]
    for w in log.warnings:
        lines.append(f"warning: {w}")
    lines.extend(f"note: {n}" for n in result.notes)
    for s in result.rejected:
        lines.append(f"not a flight: {s.t_start_s:.2f}-{s.t_end_s:.2f} s ({s.reason})")
    lines.append(f"airborne segments: {len(result.segments)}" + "".join(
        f"\n  {s.t_start_s:.2f} - {s.t_end_s:.2f} s ({s.duration_s:.1f} s)" for s in result.segments))
    for c in result.cannot:
        lines.append(f"cannot estimate: {c}")
    if result.cannot:
        lines.append(f"inputs found: height {len(log.z_ned_m)} samples, thrust {len(log.thrust_norm)} samples"
                     f"{' (' + log.thrust_source + ')' if log.thrust_source else ''}, armed-state changes "
                     f"{len(log.armed)}, land detector {'none' if log.in_air is None else len(log.in_air)} changes")
        lines.append(f"the log holds: {', '.join(log.message_counts)}")
    for name in result.traces:
        tr = result.joined(name)
        if len(tr.t_s) == 0:
            lines.append(f"{name}: no output")
            continue
        est = result.primary(name)
        text = f"{name}: {len(tr.t_s)} estimates, hover thrust {np.min(est):.3f} .. {np.max(est):.3f} " \
               f"(last {est[-1]:.3f}{', zero-phase smoothed' if tr.smoothed_norm is not None else ''})"
        if tr.d_hat_n is not None and result.mass_known:
            text += f", d_hat {np.min(tr.d_hat_n):.2f} .. {np.max(tr.d_hat_n):.2f} N"
        lines.append(text)
    for name, cmp in result.px4_comparison.items():
        if cmp["samples"]:
            lines.append(f"{name} vs PX4 hover_thrust_estimate: median |diff| {cmp['median_abs_diff']:.4f}, "
                         f"max {cmp['max_abs_diff']:.4f} ({cmp['samples']} samples)")
    if result.live_comparison is not None and result.live_comparison.get("samples"):
        c = result.live_comparison
        lines.append(f"replayed d_hat ({c['estimator']}) vs live signals.csv: max |diff| {c['max_abs_diff_n']:.3g} N "
                     f"over {c['samples']} steps")
    return "\n".join(lines)
