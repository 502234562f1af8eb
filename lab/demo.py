"""The demo engine behind ``companion demo`` (see :mod:`companion.commands.demo`).

Every flight is a real stub process and a real MAVLink session over UDP; flights are flown
``jobs`` at a time (each stub runs lockstep, so concurrency does not change any result).
"""

from __future__ import annotations

import asyncio
import csv
import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from companion.control.pipeline import config_for_mode, PipelineConfig, VehicleModel
from companion.flight import FlightOptions, FlightResult, write_flight_outputs
from companion.report import (FlightRecord, box_induced_peaks, format_cell, jsonable, plot_comparison,
                              plot_event_windows)
from lab.modes import DEMO_MODES, ROBUST_DEMO_MODES
from lab.udpflight import StubSettings, fly_against_stub
from mavkit.signing import read_key_file

__all__ = ["DEMO_MODES", "DemoRun", "DemoSettings", "run_demo"]

_LOG = logging.getLogger(__name__)

NOMINAL_MASS_KG = VehicleModel().mass_kg
CLASS_MASS_STEP_KG = 0.1
N_CLASSES = 5



@dataclass(frozen=True)
class DemoSettings:
    """What the demo flies (see ``companion demo --help``)."""

    out_dir: Path
    seeds: tuple[int, ...] = (1,)
    box_mass_kg: float = 0.5
    sensor_noise: str = "default"
    vehicle_mass_scale: float = 1.0
    filter_kind: str = "lookahead"
    modes: tuple[str, ...] = DEMO_MODES
    jobs: int = 2
    weights: Path | None = None
    figures: bool = True
    progress: Callable[[str], None] | None = None
    signing_key_file: Path | None = None
    #: ``paper`` (the paper's clock-driven runs), ``pickup`` (the pickup runs of
    #: :mod:`lab.pickup_demo`, in ``out_dir/pickup``) or ``both``.
    scenario: str = "paper"

    def __post_init__(self) -> None:
        if self.scenario not in ("paper", "pickup", "both"):
            raise ValueError(f"scenario must be paper, pickup or both, got {self.scenario!r}")
        bad = [m for m in self.modes if m not in DEMO_MODES]
        if bad:
            raise ValueError(f"unknown mode(s) {', '.join(bad)}; choose from {', '.join(DEMO_MODES)}")
        if not self.seeds:
            raise ValueError("at least one seed is needed")
        if not 0.0 <= self.box_mass_kg <= 2.0:
            raise ValueError("box_mass_kg must be in [0, 2]")
        if not 0.5 <= self.vehicle_mass_scale <= 2.0:
            raise ValueError("vehicle_mass_scale must be in [0.5, 2]")
        if not 1 <= self.jobs <= 8:
            raise ValueError("jobs must be in 1..8")


@dataclass
class DemoRun:
    """One flight of the demo."""

    name: str
    mode: str
    seed: int
    box: bool
    force_class: int | None = None
    result: FlightResult | None = None
    plan_summary: dict | None = None
    truth: tuple[np.ndarray, np.ndarray] | None = None
    feedforward: Any = None


def true_class(box_mass_kg: float) -> int:
    """The weight class of a box (mass_kg = 0.1 k), clipped to 1..5."""
    return int(min(max(round(box_mass_kg / CLASS_MASS_STEP_KG), 1), N_CLASSES))


def _plan_cache(photo: Path, settings: DemoSettings, pipeline: PipelineConfig, carry_s: float,
                keys: set[tuple[int | None, str]]):
    """Capture hooks sharing one prediction + synthesis per (forced class, filter) (same photo every seed).

    The plans are made before any flight (no planner competes with a running control loop), so
    each flight's PLAN_READY hover ends on the next control step and every lockstep flight is
    repeatable; the flight code is the one ``companion fly`` runs.
    """
    from companion.idob import load_predictor, plan_from_image, robust_feedforward

    predictor = load_predictor(settings.weights, carry_s)
    cache = {key: plan_from_image([photo], predictor=predictor, pipeline_config=pipeline, carry_s=carry_s,
                                  force_class=key[0], filter_kind=key[1]) for key in sorted(keys, key=str)}

    def hook_for(force_class: int | None, filter_kind: str, run: DemoRun):
        async def capture():
            plan = cache[(force_class, filter_kind)]
            run.plan_summary = plan.summary
            ff = plan.feedforward
            if ff is not None and run.mode in ROBUST_DEMO_MODES:  # fresh per flight: it keeps the evidence
                ff = robust_feedforward(ff, pipeline)
            run.feedforward = ff
            return ff
        return capture

    return hook_for


def _read_truth(path: Path, rec: FlightRecord) -> tuple[np.ndarray, np.ndarray] | None:
    """Actual box disturbance (paper sign, N) on mission time, from the stub's truth CSV."""
    try:
        with path.open() as fh:
            rows = list(csv.DictReader(fh))
    except OSError:
        return None
    if not rows or len(rec) == 0:
        return None
    t = np.array([float(r["t_s"]) for r in rows])
    f = np.array([-float(r["payload_force_n"]) for r in rows])
    offset = float(np.nanmedian(rec["time_s"] - rec["t_mission_s"]))
    return t - offset, f


def _progress(settings: DemoSettings, text: str) -> None:
    _LOG.info("%s", text)
    if settings.progress is not None:
        settings.progress(text)


async def _fly_all(settings: DemoSettings, runs: list[DemoRun], photo: Path | None) -> None:
    out = settings.out_dir
    # A vehicle heavier than the model: the companion keeps its 1.2 kg model and hover-thrust
    # parameter (so its newtons are the motors' newtons); the DOB absorbs the extra weight.
    vehicle = VehicleModel()
    pipeline_by_mode = {m: config_for_mode("idob" if m.startswith("idob") else m, PipelineConfig(vehicle=vehicle))
                        for m in DEMO_MODES}
    base = FlightOptions()
    signing_args: tuple[str, ...] = ()
    if settings.signing_key_file is not None:  # both ends sign with the same key
        base = dataclasses.replace(base, signing_key=read_key_file(settings.signing_key_file))
        signing_args = ("--signing-key", str(settings.signing_key_file))
    carry_s = base.mission.release_time_s - base.mission.grasp_time_s
    hook_for = None
    keys = {(r.force_class, "causal" if r.mode == "idob-causal" else settings.filter_kind)
            for r in runs if r.mode.startswith("idob")}
    if photo is not None and keys:
        _progress(settings, f"predicting the box and synthesising {len(keys)} learning filter(s)")
        hook_for = _plan_cache(photo, settings, pipeline_by_mode["idob"], carry_s, keys)
    params_toml = ""
    if settings.vehicle_mass_scale != 1.0:
        params_toml = str(out / "stub_params.toml")
        Path(params_toml).write_text(f"[airframe]\nmass_kg = {NOMINAL_MASS_KG * settings.vehicle_mass_scale!r}\n")
    sem = asyncio.Semaphore(settings.jobs)
    started = [0]

    async def one(run: DemoRun) -> None:
        async with sem:
            started[0] += 1
            _progress(settings, f"flight {started[0]} of {len(runs)}: {run.name}")
            run_dir = out / "flights" / run.name
            run_dir.mkdir(parents=True, exist_ok=True)
            mode = "idob" if run.mode.startswith("idob") else run.mode
            opts = dataclasses.replace(base, mode=mode, pipeline=pipeline_by_mode[run.mode],
                                       tlog_path=str(run_dir / "flight.tlog"))
            stub = StubSettings(seed=run.seed, payload_mass_kg=settings.box_mass_kg if run.box else 0.0,
                                sensor_noise=settings.sensor_noise, params_toml=params_toml,
                                extra_args=signing_args)
            kind = "causal" if run.mode == "idob-causal" else settings.filter_kind
            capture = hook_for(run.force_class, kind, run) if (hook_for and mode == "idob") else None
            truth_csv = run_dir / "truth.csv"
            result, _log = await fly_against_stub(opts, stub, capture=capture, truth_csv=truth_csv)
            run.result = result
            run.truth = _read_truth(truth_csv, result.record)
            write_flight_outputs(result, run_dir, figures=False, title=run.name)  # the demo draws its own
            _LOG.info("%s: %s", run.name, result.phase)

    await asyncio.gather(*(one(r) for r in runs))


def _fmt(v: Any, digits: int = 4) -> str:
    return format_cell(v, digits, fixed=True)


def run_demo(settings: DemoSettings) -> dict:
    """Fly every run, write the report, metrics and figures; returns a summary dict."""
    t0 = time.perf_counter()
    if settings.scenario == "pickup":
        part = _pickup_part(settings)
        return {"table": part["table"], "metrics": {"pickup": part["rows"]}, "ok": part["ok"], "t0": t0}
    summary = _run_paper(settings, t0)
    if settings.scenario == "both":
        part = _pickup_part(settings)
        summary["table"] += "\n\npickup (" + str(settings.out_dir / "pickup" / "report.md") + "):\n" + part["table"]
        summary["ok"] = summary["ok"] and part["ok"]
    return summary


def _pickup_part(settings: DemoSettings) -> dict:
    """The pickup runs (:mod:`lab.pickup_demo`) in ``out_dir/pickup``."""
    from lab.pickup_demo import run_pickup_demo

    out = settings.out_dir / "pickup"
    hook = None
    if "idob" in settings.modes:
        import cv2

        from models.training.boxes import render_box

        out.mkdir(parents=True, exist_ok=True)
        photo = out / "box.png"
        if not cv2.imwrite(str(photo), render_box(true_class(0.5), seed=int(settings.seeds[0]) + 1000)):
            raise RuntimeError(f"could not write {photo}")
        _progress(settings, "pickup: predicting the box and synthesising the learning filter")
        base = FlightOptions()
        carry_s = base.mission.release_time_s - base.mission.grasp_time_s
        plans = _plan_cache(photo, settings, config_for_mode("idob"), carry_s, {(None, settings.filter_kind)})

        def hook(mode: str, seed: int):
            """idob's capture in the pickup: the photo's prediction flies the predicted pull."""
            from companion.pickup_pull import PredictedPull

            run = DemoRun(f"{mode}-pickup-seed{seed}", mode, seed, True)
            inner = plans(None, settings.filter_kind, run)

            async def capture():
                await inner()
                summary = run.plan_summary or {}
                if "fallback" in summary or "flown_mass_kg" not in summary:
                    return None
                return PredictedPull(float(summary["flown_mass_kg"]), config_for_mode("idob"))
            return capture
    _progress(settings, "pickup runs")
    return run_pickup_demo(out, settings.seeds, settings.modes, hook_for=hook, jobs=settings.jobs,
                           figures=settings.figures)


def _run_paper(settings: DemoSettings, t0: float) -> dict:
    """The paper's runs (every mode with a box and each feedback loop's no-box run)."""
    out = settings.out_dir
    out.mkdir(parents=True, exist_ok=True)
    k_true = true_class(settings.box_mass_kg)
    k_wrong = k_true - 1 if k_true > 1 else k_true + 1
    photo = None
    if any(m.startswith("idob") for m in settings.modes):
        import cv2

        from models.training.boxes import render_box

        photo = out / "box.png"
        if not cv2.imwrite(str(photo), render_box(k_true, seed=int(settings.seeds[0]) + 1000)):
            raise RuntimeError(f"could not write {photo}")
    runs: list[DemoRun] = []
    for seed in settings.seeds:
        for mode in settings.modes:
            force = k_wrong if mode == "idob-misclassified" else None
            runs.append(DemoRun(f"{mode}-seed{seed}", mode, seed, True, force))
        for mode in sorted({"cdob" if m.startswith("idob") else m for m in settings.modes}):
            runs.append(DemoRun(f"{mode}-nobox-seed{seed}", mode, seed, False))
    asyncio.run(_fly_all(settings, runs, photo))

    nobox = {(r.mode, r.seed): r for r in runs if not r.box}
    rows = []
    for r in runs:
        if not r.box or r.result is None:
            continue
        ref = nobox.get(("cdob" if r.mode.startswith("idob") else r.mode, r.seed))
        bg, br = (box_induced_peaks(r.result.record, ref.result.record) if ref and ref.result else (math.nan, math.nan))
        ps = r.plan_summary or {}
        row = {**r.result.metrics, "run": r.name, "mode": r.mode, "seed": r.seed, "true_class": k_true,
               "predicted_class": ps.get("predicted_class"), "flown_class": ps.get("flown_class"),
               "prediction_confidence": ps.get("confidence"),
               "box_induced_peak_grasp_m": bg, "box_induced_peak_release_m": br,
               "feedforward_used": r.result.feedforward_used}
        if ps.get("fallback"):
            row["fallback"] = ps["fallback"]
        if callable(getattr(r.feedforward, "summary", None)):  # the robust feed-forward's hypothesis and events
            row["robust"] = r.feedforward.summary()
        if r.feedforward is not None and ref and ref.result and r.result.grasp_sent_s is not None:
            row["measured_ratio"] = measured_ratio(r.result.record, ref.result.record, r.result.grasp_sent_s,
                                                   np.asarray(r.feedforward.plan.e_p_m))
            row["predicted_ratio"] = (ps.get("certificate") or {}).get("predicted_ratio")
        rows.append(row)
    # ratios against the conventional DOB of the same seed
    cdob = {row["seed"]: row for row in rows if row["mode"] == "cdob"}
    hte = {row["seed"]: row for row in rows if row["mode"] == "hte"}
    for row in rows:
        for ref_name, ref in (("cdob", cdob), ("hte", hte)):
            c = ref.get(row["seed"])
            for w in ("grasp", "release"):
                key = f"box_induced_peak_{w}_m"
                row[f"ratio_to_{ref_name}_{w}"] = (row[key] / c[key]) if c and c[key] and math.isfinite(c[key]) else math.nan
    def _cert(mode: str) -> dict | None:
        return next((r.plan_summary.get("certificate") for r in runs
                     if r.mode == mode and r.plan_summary and r.plan_summary.get("certificate")), None)

    certificate = _cert("idob")
    certificates = {"idob (" + settings.filter_kind + ")": certificate, "idob-causal": _cert("idob-causal")}
    table = _table(rows)
    elapsed = time.perf_counter() - t0
    metrics = {
        "runs": rows,
        "certificate": certificate,
        "certificates": certificates,
        "settings": {"seeds": list(settings.seeds), "box_mass_kg": settings.box_mass_kg, "true_class": k_true,
                     "misclassified_as": k_wrong, "sensor_noise": settings.sensor_noise,
                     "vehicle_mass_scale": settings.vehicle_mass_scale, "filter": settings.filter_kind,
                     "modes": list(settings.modes)},
        "nobox_runs": [{**r.result.metrics, "run": r.name, "seed": r.seed} for r in runs if not r.box and r.result],
        "elapsed_s": elapsed,
    }
    (out / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2))
    figures = _figures(runs, out) if settings.figures else []
    (out / "report.md").write_text(_report_md(settings, table, certificates, figures, rows, elapsed, photo))
    ok = all(r.result is not None for r in runs)
    return {"table": table, "metrics": metrics, "ok": ok, "t0": t0}


def measured_ratio(rec: FlightRecord, nobox: FlightRecord, grasp_sent_s: float, e_p_m: np.ndarray) -> float:
    """``||e|| / ||e_p||`` in flight: the box-induced z error from the grasp command over ``e_p``'s span.

    ``e`` is this run's z error minus the no-box run's, sample by sample (vehicle time);
    ``e_p`` is the nominal tracking system's predicted error the learning filter was designed on.
    """
    t = rec["time_s"]
    k0 = int(np.searchsorted(t, grasp_sent_s - 1e-9))
    n = min(len(e_p_m), len(t) - k0)
    if n <= 10:
        return math.nan
    tn = nobox["t_mission_s"]
    e_nobox = np.interp(rec["t_mission_s"][k0:k0 + n], tn, nobox["e_z_m"])
    e = rec["e_z_m"][k0:k0 + n] - e_nobox
    return float(np.linalg.norm(e) / np.linalg.norm(e_p_m[:n]))


def _table(rows: list[dict]) -> str:
    head = ["run", "pred", "crashed", "min z [m]", "peak grasp [m]", "peak release [m]",
            "box-induced grasp [m]", "box-induced release [m]", "vs CDOB grasp", "vs CDOB release"]
    body = [[r["run"], _fmt(r.get("flown_class")), _fmt(r["crashed"]), _fmt(r["min_z_m"], 3),
             _fmt(r["peak_err_grasp_m"]), _fmt(r["peak_err_release_m"]), _fmt(r["box_induced_peak_grasp_m"]),
             _fmt(r["box_induced_peak_release_m"]), _fmt(r["ratio_to_cdob_grasp"], 3),
             _fmt(r["ratio_to_cdob_release"], 3)] for r in rows]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(b) + " |" for b in body]
    return "\n".join(lines)


def _figures(runs: list[DemoRun], out: Path) -> list[Path]:
    seed0 = runs[0].seed
    by = {r.name: r for r in runs if r.result is not None}
    figs: list[Path] = []
    cd, idb = by.get(f"cdob-seed{seed0}"), by.get(f"idob-seed{seed0}")
    if cd:
        figs.append(plot_comparison({"CDOB d_hat": cd.result.record}, out / "fig_disturbance_cdob.png",
                                    signals=["d_hat_n"], truth=cd.truth,
                                    title="Disturbance estimation with the conventional DOB", xlim=(3, 19)))
    if idb:
        rec = idb.result.record
        total = FlightRecord({**rec.data, "d_hat_n": rec["d_hat_n"] + rec["d_f_n"]}, rec.phase)
        figs.append(plot_comparison({"IDOB d_hat + d_f": total, "IDOB d_hat": rec}, out / "fig_disturbance_idob.png",
                                    signals=["d_hat_n"], truth=idb.truth,
                                    title="Disturbance estimation with the image-based DOB", xlim=(3, 19)))
    compare = {lab: by[n].result.record for lab, n in (("no DOB", f"none-seed{seed0}"), ("PX4 HTE", f"hte-seed{seed0}"),
                                                         ("CDOB", f"cdob-seed{seed0}"), ("IDOB", f"idob-seed{seed0}"))
               if n in by}
    if compare:
        figs.append(plot_comparison(compare, out / "fig_position.png", signals=["x_m", "y_m", "z_m"],
                                    title="Position response (z up)", xlim=(0, 20)))
        figs.append(plot_comparison(compare, out / "fig_velocity.png", signals=["vx_m_s", "vy_m_s", "vz_m_s"],
                                    title="Linear velocity response (z up)", xlim=(0, 20)))
        close = {k: v for k, v in compare.items() if k in ("CDOB", "IDOB")}
        nobox = by.get(f"cdob-nobox-seed{seed0}")
        if nobox is not None:  # the sensor noise's own motion, same seed: what no feed-forward removes
            close["CDOB, no box (same seed)"] = nobox.result.record
        figs.append(plot_event_windows(close, out / "fig_z_cdob_idob.png",
                                       title="Height at the grasp and the release: CDOB vs IDOB",
                                       styles={"CDOB, no box (same seed)": {"color": "0.6", "lw": 0.9}}))
    return figs


#: One line per certificate row of the report (what it is, what passing needs).
CERTIFICATE_ITEMS = {
    "filter_kind": "causal (uses e_p up to now) or lookahead (uses e_p ahead of now: e_p is known before the flight)",
    "taps": "length of the FIR learning filter L (samples)",
    "lookahead_steps": "how many samples ahead of now L reads e_p (0 for the causal filter)",
    "stable": "E = 1 + T L (the error system from e_p to the error left) has every pole inside the unit circle",
    "max_abs_eig": "largest |eigenvalue| of E's state matrix A_E (stable when < 1)",
    "gamma": "H-infinity norm of E, the worst gain over all frequencies, used for pass/fail (<= 1.25)",
    "gamma_slycot": "the same norm from slycot's ab13dd solver",
    "gamma_grid": "the same norm as the peak of |E| over a dense frequency grid (a cross-check of gamma_slycot)",
    "band_low_hz": "lower edge of the band that holds 99.9 % (causal: 99.5 %) of e_p's energy, Hz",
    "band_high_hz": "upper edge of that band, Hz",
    "in_band_max_abs_e": "largest |E| inside that band: the fraction of e_p the plan can leave at worst (<= 0.05)",
    "predicted_ratio": "||e|| / ||e_p|| on the nominal system: the box-induced error predicted to remain (<= 0.05)",
    "e_at_minus_one": "E(-1), E at the Nyquist frequency (1 for any L on the bare double integrator)",
    "passed": "every check above holds: the plan is flown; otherwise the conventional DOB flies alone",
    "synthesis_time_s": "wall time of the linear programme plus the certificate, s",
}

#: Terms of the report.
GLOSSARY = {
    "e_p": "the height error the nominal tracking system (the companion's model of vehicle, DOB and loop) "
           "predicts the box will cause, before the flight",
    "L": "the learning filter: turns e_p into the feed-forward d_f that cancels it",
    "E": "the error system 1 + T L from e_p to the error that remains with the feed-forward (T: the loop's "
         "response to d_f)",
    "D_E": "E's direct term: 1 for a causal L, so |E| tends to 1 at high frequency and gamma < 1 cannot hold",
    "box-induced error": "|e_z(t) - e_z_nobox(t)|: a box run's height error minus its no-box run's (same seed), "
                         "which removes the take-off transient and most of the sensor noise",
    "d_hat": "the DOB's disturbance estimate, N (z up; a hanging box is negative)",
    "d_f": "the feed-forward the plan adds to the DOB's command, N",
}

#: Why a run's measured ratio differs from the certificate's prediction, by mode.
_MEASURED_VS_PREDICTED = {
    "idob": "the robust feed-forward waits for the load's detected onset (0.1-0.5 s of evidence) and re-times "
            "the plan to it; the certificate predicts the plan flown on schedule, and what the DOB absorbed "
            "before the detection is not the plan's to remove, so measured is well above predicted",
    "idob-misclassified": "the plan of a box one class off: the prediction assumes the right mass, and the "
                          "missing 0.1 kg is left to the DOB (and the wait for the onset, as for idob)",
    "idob-scheduled": "the certified plan on schedule in a world that matches the prior: measured near "
                      "predicted; the gap is what the nominal model leaves out (the stub's thrust curve, "
                      "drag and motor limits, and the sensor noise the no-box run cancels only in part)",
    "idob-causal": "as idob-scheduled, with the causal filter's own certificate",
}


def _report_md(settings: DemoSettings, table: str, certs: dict, figures: list[Path], rows: list[dict],
               elapsed: float, photo: Path | None) -> str:
    lines = ["# Image-based DOB demo", "",
             f"Stub: lockstep, seeds {', '.join(map(str, settings.seeds))}, sensor noise `{settings.sensor_noise}`, "
             f"box {settings.box_mass_kg} kg (class {true_class(settings.box_mass_kg)}), vehicle mass x{settings.vehicle_mass_scale}. "
             f"Grasp at 5 s, release at 15 s (mission time). Box-induced error: |e_z(t) - e_z_nobox(t)| against the "
             f"same mode's no-box flight with the same seed (idob against cdob's). Wall time {elapsed:.1f} s.", "",
             table, ""]
    if photo is not None:
        lines += [f"![the box]({photo.name})", ""]
    shown = {k: v for k, v in certs.items() if v}
    if shown:
        names = list(shown)
        lines += ["## Learning-filter certificates", "", "| item | " + " | ".join(names) + " | what it is |",
                  "|---|" + "---|" * len(names) + "---|"]
        for k, meaning in CERTIFICATE_ITEMS.items():
            cell = meaning.replace("|", "\\|")  # a bar inside a table cell ends it
            lines.append(f"| {k} | " + " | ".join(_fmt(shown[n].get(k), 5) for n in names) + f" | {cell} |")
        lines += ["", next(iter(shown.values())).get("note", ""), ""]
        measured = [r for r in rows if r.get("measured_ratio")]
        if measured:
            lines += ["Measured in flight, ||e|| / ||e_p|| (the box-induced error over the plan against the nominal "
                      "system's predicted error) vs the certificate's prediction, and why they differ:", "",
                      "| run | measured | predicted | why |", "|---|---|---|---|"]
            lines += [f"| {r['run']} | {_fmt(r['measured_ratio'])} | {_fmt(r.get('predicted_ratio'))} | "
                      f"{_MEASURED_VS_PREDICTED.get(r['mode'], '')} |" for r in measured]
            lines.append("")
    fallbacks = [r for r in rows if r.get("fallback")]
    for r in fallbacks:
        lines.append(f"- {r['run']}: {r['fallback']}")
    for f in figures:
        lines += [f"![{f.stem}]({f.name})", ""]
    lines += ["## Glossary", ""] + [f"- **{term}**: {text}" for term, text in GLOSSARY.items()]
    return "\n".join(lines) + "\n"

