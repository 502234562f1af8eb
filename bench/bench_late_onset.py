"""A late onset over a real-time UDP link against the same world in-process, for ``idob`` and ``cdob``.

The world: the stub's default airframe and noise with a 0.5 kg box whose load starts building
``ONSET_S`` = 0.3 s after the grasp command (``[payload] onset_delay_s``; the release on time),
written to one parameter file that both the stub process (``--params``) and the in-process
simulator (``sitl_stub.params.load_stub_params``) read. ``idob`` flies the robust feed-forward of
the plan the companion builds for a class-5 box (CNN photo -> mass -> d_out -> LSTM -> d_p ->
look-ahead synthesis, class forced to 5 so the plan does not depend on the classifier), the same
plan object in both transports; ``cdob`` flies the feedback loop alone; the no-box baseline is
cdob's loop without a box.

* UDP: the delivery mission (take-off, grasp at 5 s, release at 15 s, landing) against a freshly
  started real-time stub process (``lab.udpflight``), judged from the stub's ``--truth-csv``
  (the simulated truth, put on mission time), one flight per run: box with cdob, box with idob,
  no box.
* In-process: ``lab.inprocess.simulate_payload_hover`` with the same take-off, events, seed and
  world (the load delay comes from the world's ``onset_delay_s``, not from ``load_delay_s``, which
  would delay the release too).

Figure: the box-induced peak ``max |z(t) - z_nobox(t)|`` over ``[grasp, release + 2 s]`` (mission
time, the same window as the campaign), and the ratio idob / cdob per transport. The "same result"
(:func:`same_result`): both transports have idob below cdob, and their idob / cdob ratios differ
by at most :data:`RATIO_TOLERANCE` = 0.25 (the issue's target median: the feed-forward leaves at
most 25 % of the baseline's peak; a transport difference smaller than that does not change the
result). Real time adds up to a control period of link latency each way (the onset then lands
later against the grasp command by that much) and a different noise realisation (the companion's
steps no longer fall on the stub's steps), so the two never agree exactly.

Usage::

    python -m bench.run late_onset            # seeds 3 and 11
    python -m bench.run late_onset --quick    # seed 3

Real-time flights: about 25 s of wall time each, three per seed. Writes
``bench/results/late_onset_detail.json`` and keeps the truth CSVs in ``bench/results/late_onset_flights/``.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import Row

__all__ = ["BOX_KG", "ONSET_S", "RATIO_TOLERANCE", "fly_inprocess", "fly_udp", "late_onset_plan", "same_result",
           "write_world"]

NAME = "late_onset"
HERE = Path(__file__).resolve().parent
#: The box's onset after the grasp command, s; its true mass, kg; the weight class the plan is for.
ONSET_S, BOX_KG, BOX_CLASS = 0.3, 0.5, 5
#: Largest difference of the idob / cdob peak ratios between the transports that is still "the same result".
RATIO_TOLERANCE = 0.25
#: Window after the release command the box-induced peak spans, s (as the campaign's).
RELEASE_WINDOW_S = 2.0


def write_world(folder: Path, onset_s: float = ONSET_S) -> Path:
    """The stub parameter file of the world (``[payload] onset_delay_s``); returns its path."""
    path = Path(folder) / "late_onset.toml"
    path.write_text(f"[payload]\nonset_delay_s = {float(onset_s)!r}\n")
    return path


def late_onset_plan(pipeline_config: Any, carry_s: float, *, seed: int = 1) -> Any:
    """The companion's plan for a class-5 box (the full chain on a rendered photo; class forced).

    Returns a :class:`companion.idob.PlanFeedforward`.

    Raises
    ------
    RuntimeError
        If the chain refuses to plan (certificate failed).
    """
    from companion.idob import load_predictor, plan_from_frames
    from models.training.boxes import render_box

    predictor = load_predictor(None, carry_s)
    got = plan_from_frames([render_box(BOX_CLASS, seed=seed)], source=f"rendered class {BOX_CLASS}",
                           predictor=predictor, pipeline_config=pipeline_config, carry_s=carry_s,
                           force_class=BOX_CLASS, min_confidence=0.0, filter_kind="lookahead")
    if got.feedforward is None:
        raise RuntimeError(f"no plan: {got.reason}")
    return got.feedforward


def _truth_z(path: Path, rec: Any) -> tuple[np.ndarray, np.ndarray, bool]:
    """(mission time s, true height m, crashed) from the stub's truth CSV and the flight record."""
    with Path(path).open() as fh:
        rows = [r for r in csv.DictReader(fh) if None not in r.values()]
    t = np.array([float(r["t_s"]) for r in rows])
    z = np.array([-float(r["pos_d_m"]) for r in rows])
    crashed = any(r["crashed"] == "1" for r in rows)
    offset = float(np.nanmedian(rec["time_s"] - rec["t_mission_s"]))
    return t - offset, z, crashed


def _box_induced_peak(t: np.ndarray, z: np.ndarray, t0: np.ndarray, z0: np.ndarray, lo: float, hi: float) -> float:
    sel = (t >= lo) & (t <= hi)
    ref = np.interp(t[sel], t0, z0, left=np.nan, right=np.nan)
    d = np.abs(z[sel] - ref)
    return float(np.nanmax(d)) if np.any(np.isfinite(d)) else math.nan


def fly_udp(plan: Any, world_toml: Path, out_dir: Path, *, seed: int) -> dict:
    """The three real-time UDP flights (cdob, idob, no box) of one seed; figures from the truth.

    Returns ``{"cdob_peak_m", "idob_peak_m", "ratio", "phases": {run: phase}, "crashed": {run: bool},
    "min_z_m": {run: m}, "<run>_grasp_sent_s", "<run>_release_sent_s" (mission time), "robust": idob's
    robust summary}``; the window of each run starts at its own grasp command.
    """
    from companion.control.pipeline import config_for_mode
    from companion.flight import FlightOptions
    from companion.idob import robust_feedforward
    from lab.udpflight import StubSettings, fly_against_stub

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs: dict[str, dict] = {}
    robust_box: dict = {}
    for name, mode, mass in (("nobox", "cdob", 0.0), ("cdob", "cdob", BOX_KG), ("idob", "idob", BOX_KG)):
        cfg = config_for_mode(mode)

        async def capture(cfg=cfg):
            robust_box["ff"] = robust_feedforward(plan, cfg)  # fresh per flight: it keeps the evidence
            return robust_box["ff"]
        stub = StubSettings(lockstep=False, seed=seed, payload_mass_kg=mass, params_toml=str(world_toml))
        truth = out_dir / f"{name}_truth.csv"
        result, _log = asyncio.run(fly_against_stub(FlightOptions(mode=mode, pipeline=cfg), stub,
                                                    capture=capture if mode == "idob" else None, truth_csv=truth))
        t, z, crashed = _truth_z(truth, result.record)
        runs[name] = {"t": t, "z": z, "crashed": crashed or bool(result.crashed), "phase": result.phase,
                      "grasp": result.grasp_sent_s, "release": result.release_sent_s}
    out: dict = {"phases": {k: v["phase"] for k, v in runs.items()},
                 "crashed": {k: v["crashed"] for k, v in runs.items()}, "min_z_m": {}}
    for name in ("cdob", "idob"):
        r, base = runs[name], runs["nobox"]
        out[f"{name}_grasp_sent_s"], out[f"{name}_release_sent_s"] = r["grasp"], r["release"]
        if r["grasp"] is not None and r["release"] is not None:  # the lowest true height of the carry
            sel = (r["t"] >= r["grasp"]) & (r["t"] <= r["release"] + RELEASE_WINDOW_S)
            out["min_z_m"][name] = float(np.min(r["z"][sel]))
        out[f"{name}_peak_m"] = math.nan if r["grasp"] is None or r["release"] is None else _box_induced_peak(
            r["t"], r["z"], base["t"], base["z"], r["grasp"], r["release"] + RELEASE_WINDOW_S)
    out["ratio"] = out["idob_peak_m"] / out["cdob_peak_m"] if out["cdob_peak_m"] > 0 else math.nan
    out["robust"] = robust_box["ff"].summary() if "ff" in robust_box else None
    return out


def fly_inprocess(plan: Any, world_toml: Path, *, seed: int, t_grasp_s: float = 5.0, t_release_s: float = 15.0,
                  takeoff_s: float = 3.0, duration_s: float = 18.0) -> dict:
    """The same three flights in-process (``lab.inprocess``); ``{"cdob_peak_m", "idob_peak_m", "ratio",
    "crashed": {run: bool}}``."""
    from companion.control.pipeline import config_for_mode
    from companion.idob import robust_feedforward
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import load_stub_params

    params = load_stub_params(world_toml)
    kw = dict(duration_s=duration_s, t_grasp_s=t_grasp_s, t_release_s=t_release_s, takeoff_s=takeoff_s)
    cfg = config_for_mode("cdob")
    res = {"nobox": simulate_payload_hover(cfg, params, seed, payload_mass_kg=0.0, **kw),
           "cdob": simulate_payload_hover(cfg, params, seed, payload_mass_kg=BOX_KG, **kw),
           "idob": simulate_payload_hover(config_for_mode("idob"), params, seed, payload_mass_kg=BOX_KG,
                                          feedforward=robust_feedforward(plan, config_for_mode("idob")), **kw)}
    base = res["nobox"]
    out: dict = {"crashed": {k: bool(r.crashed) for k, r in res.items()}}
    for name in ("cdob", "idob"):
        r = res[name]
        out[f"{name}_peak_m"] = _box_induced_peak(r.t_s, r.pos_m[:, 2], base.t_s, base.pos_m[:, 2], t_grasp_s,
                                                  t_release_s + RELEASE_WINDOW_S)
    out["ratio"] = out["idob_peak_m"] / out["cdob_peak_m"] if out["cdob_peak_m"] > 0 else math.nan
    return out


def same_result(udp: dict, inproc: dict, tolerance: float = RATIO_TOLERANCE) -> tuple[bool, str]:
    """Whether the UDP flight shows the in-process result (see the module docstring), and why not."""
    why = []
    if any(udp["crashed"].values()) or any(p != "done" for p in udp["phases"].values()):
        why.append(f"UDP flights {udp['phases']}, crashed {udp['crashed']}")
    if any(inproc["crashed"].values()):
        why.append(f"in-process crashed {inproc['crashed']}")
    for label, d in (("UDP", udp), ("in-process", inproc)):
        if not d["idob_peak_m"] < d["cdob_peak_m"]:
            why.append(f"{label}: idob {1000 * d['idob_peak_m']:.1f} mm not below cdob "
                       f"{1000 * d['cdob_peak_m']:.1f} mm")
    if not abs(udp["ratio"] - inproc["ratio"]) <= tolerance:
        why.append(f"idob / cdob ratio {udp['ratio']:.3f} (UDP) vs {inproc['ratio']:.3f} (in-process): "
                   f"differ by more than {tolerance}")
    return not why, "; ".join(why)


def run(quick: bool = False) -> list[Row]:
    """Entry point of ``bench.run``."""
    from companion.control.pipeline import config_for_mode
    from companion.mission import MissionConfig

    m = MissionConfig()
    plan = late_onset_plan(config_for_mode("idob"), m.release_time_s - m.grasp_time_s)
    seeds = (3,) if quick else (3, 11)
    rows, detail = [], []
    print(f"{'seed':>4s} {'transport':10s} {'cdob mm':>8s} {'idob mm':>8s} {'idob/cdob':>9s}")
    flights = HERE / "results" / f"{NAME}_flights"  # the truth CSVs are kept, to look at
    flights.mkdir(parents=True, exist_ok=True)
    world = write_world(flights)
    for seed in seeds:
        inproc = fly_inprocess(plan, world, seed=seed, t_grasp_s=m.grasp_time_s, t_release_s=m.release_time_s,
                               takeoff_s=m.takeoff_duration_s)
        udp = fly_udp(plan, world, flights / f"seed{seed}", seed=seed)
        ok, why = same_result(udp, inproc)
        for label, d in (("udp", udp), ("in-process", inproc)):
            print(f"{seed:4d} {label:10s} {1000 * d['cdob_peak_m']:8.2f} {1000 * d['idob_peak_m']:8.2f} "
                  f"{d['ratio']:9.3f}", flush=True)
            rows += [Row(NAME, f"seed {seed} {label}: cdob box-induced peak", 1000 * d["cdob_peak_m"], "mm"),
                     Row(NAME, f"seed {seed} {label}: idob box-induced peak", 1000 * d["idob_peak_m"], "mm"),
                     Row(NAME, f"seed {seed} {label}: idob / cdob", d["ratio"], "x", "< 1", d["ratio"] < 1.0)]
        rows.append(Row(NAME, f"seed {seed}: |ratio udp - ratio in-process|", abs(udp["ratio"] - inproc["ratio"]),
                        "", f"<= {RATIO_TOLERANCE}", ok))
        if why:
            print(f"     not the same result: {why}")
        detail.append({"seed": seed, "same_result": ok, "why_not": why, "in_process": inproc,
                       "udp": udp})
    path = HERE / "results" / f"{NAME}_detail.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"onset_s": ONSET_S, "box_kg": BOX_KG, "tolerance": RATIO_TOLERANCE, "runs": detail},
                               indent=2, default=str))
    return rows

