"""The demo's pickup runs (``companion demo --scenario pickup`` or ``both``): every mode over UDP.

For each seed and mode a lockstep stub in the pickup scenario (``sitl-stub --scenario pickup``, a
0.5 kg box on its 0.7 m shelf, a stiff jaw, PX4's gripper acks) is started as its own process and
``companion fly --scenario pickup`` flies it; each feedback loop also flies with an empty gripper
(the jaws closing on nothing) for the box-induced figure. ``idob`` flies the predicted pull
(:class:`companion.pickup_pull.PredictedPull`, with the demo photo's predicted mass). Every mode's
grab holds the measured height (``grab_hold = "measured"``, as in the pickup campaigns). Writes
``DIR/pickup/report.md`` (the table and the pickup figure: height and thrust against time per mode,
phases shaded, the box's lift-off marked) and each flight's folder.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.control.pipeline import config_for_mode
from companion.flight import FlightOptions, write_flight_outputs
from companion.pickup import PickupConfig
from companion.report import jsonable
from lab.pickup import box_induced_peak_m
from lab.udpflight import StubSettings, fly_against_stub

__all__ = ["PICKUP_DEMO_MODES", "run_pickup_demo"]

_LOG = logging.getLogger(__name__)

#: The modes the pickup demo flies (of the demo's modes).
PICKUP_DEMO_MODES = ("cdob", "hte", "indi", "idob")


def _truth_times(truth_csv: Path, offset_s: float) -> dict:
    """Lift-off (mission time) and touchdown speed from a pickup stub's truth CSV."""
    try:
        t = np.genfromtxt(truth_csv, delimiter=",", names=True)
        last = t[-1]
        return {"lift_off_mission_s": float(last["lift_off_s"]) - offset_s,
                "box_touchdown_speed_m_s": float(last["box_touchdown_speed_m_s"])}
    except (OSError, ValueError, IndexError):
        return {"lift_off_mission_s": math.nan, "box_touchdown_speed_m_s": math.nan}


async def _fly(run_dir: Path, mode: str, seed: int, *, empty: bool, capture=None, jobs: asyncio.Semaphore) -> dict:
    async with jobs:
        run_dir.mkdir(parents=True, exist_ok=True)
        params = run_dir / "stub_params.toml"
        params.write_text("[pickup]\nmissed_grasp = true\n" if empty else "")
        flight_mode = "idob" if mode == "idob" else mode
        pipeline = config_for_mode("idob" if mode == "idob" else mode)
        options = FlightOptions(mode=flight_mode, pipeline=pipeline, scenario="pickup",
                                pickup=PickupConfig(missed_load_fraction=0.0 if empty else 0.3,
                                                    grab_hold="measured"),
                                tlog_path=str(run_dir / "flight.tlog"))
        stub = StubSettings(seed=seed, params_toml=str(params),
                            extra_args=("--scenario", "pickup", "--gripper-ack", "px4"))
        truth_csv = run_dir / "truth.csv"
        result, _ = await fly_against_stub(options, stub, capture=capture, truth_csv=truth_csv)
        write_flight_outputs(result, run_dir, figures=False, title=run_dir.name)
        rec = result.record
        offset = float(np.nanmedian(rec["time_s"] - rec["t_mission_s"])) if len(rec) else 0.0
        return {"result": result, **_truth_times(truth_csv, offset)}


def run_pickup_demo(out: Path, seeds: tuple[int, ...], modes: tuple[str, ...], *, hook_for=None, jobs: int = 2,
                    figures: bool = True) -> dict:
    """Fly the pickup runs and write ``out/report.md``; returns ``{"rows", "table", "ok"}``.

    ``hook_for(mode, seed)`` gives an image mode's capture hook (None: that mode is skipped).
    """
    from lab.pickup_report import pickup_figure

    modes = tuple(m for m in modes if m in PICKUP_DEMO_MODES and (m != "idob" or hook_for is not None))
    out.mkdir(parents=True, exist_ok=True)

    async def all_runs() -> dict:
        sem = asyncio.Semaphore(jobs)
        tasks = {}
        for seed in seeds:
            for mode in modes:
                capture = hook_for(mode, seed) if mode == "idob" else None
                tasks[(mode, seed, False)] = _fly(out / f"{mode}-seed{seed}", mode, seed, empty=False,
                                                  capture=capture, jobs=sem)
            for fb in sorted({"cdob" if m == "idob" else m for m in modes}):
                tasks[(fb, seed, True)] = _fly(out / f"{fb}-empty-seed{seed}", fb, seed, empty=True, jobs=sem)
        done = await asyncio.gather(*tasks.values())
        return dict(zip(tasks, done))

    flown = asyncio.run(all_runs())
    rows, first = [], []
    for (mode, seed, empty), r in flown.items():
        if empty:
            continue
        m = r["result"].metrics
        ref = flown.get(("cdob" if mode == "idob" else mode, seed, True))
        bi = (box_induced_peak_m(r["result"].record, ref["result"].record, m, PickupConfig().lift_duration_s)
              if ref else math.nan)
        row = {"mode": mode, "seed": seed, "outcome": m["outcome"], "exit_code": r["result"].exit_code,
               **{k: m.get(k) for k in ("pickup_duration_s", "total_peak_pickup_m", "total_peak_place_m",
                                        "saturated_s", "saturated_place_s", "thrust_noise_pct", "grab_mission_s",
                                        "lift_mission_s")},
               "box_induced_peak_m": bi, "lift_off_mission_s": r["lift_off_mission_s"],
               "box_touchdown_speed_m_s": r["box_touchdown_speed_m_s"]}
        rows.append(row)
        if seed == seeds[0]:
            rec = r["result"].record
            first.append({**row, "lift_speed_m_s": m["lift_speed_m_s"],
                          "signals": {"t_mission_s": rec["t_mission_s"].tolist(), "ref_z_m": rec["ref_z_m"].tolist(),
                                      "z_m": rec["z_m"].tolist(), "thrust_norm": rec["thrust_norm"].tolist(),
                                      "phase": list(rec.phase)}})
    table = _table(rows)
    parts = ["# Pickup demo", "", "Each mode takes a 0.5 kg box off a 0.7 m shelf (stiff jaw, PX4's gripper acks), "
             "lifts it 0.5 m at 0.5 m/s, carries it 1 m and sets it down; over UDP against lockstep stubs. Heights "
             "are the companion's estimates (total) and their difference to the empty-gripper run (box-induced).",
             "", table]
    if figures and first:
        parts += ["", f"![pickup]({pickup_figure(first, out, estimated=True).name})"]
    (out / "report.md").write_text("\n".join(parts) + "\n")
    (out / "metrics.json").write_text(json.dumps(jsonable({"runs": rows}), indent=2))
    return {"rows": rows, "table": table, "ok": all(r["outcome"] == "delivered" for r in rows if r["mode"] == "cdob")}


def _mm(v: Any) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{1000 * v:.1f}"


def _table(rows: list[dict]) -> str:
    lines = ["| mode | seed | outcome | pickup time (s) | total peak pickup (mm) | box-induced (mm) | "
             "total peak place (mm) | saturated lift / place (s) | box touchdown (m/s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['mode']} | {r['seed']} | {r['outcome']} | "
                     f"{r['pickup_duration_s'] if r['pickup_duration_s'] is not None else float('nan'):.2f} | "
                     f"{_mm(r['total_peak_pickup_m'])} | {_mm(r['box_induced_peak_m'])} | "
                     f"{_mm(r['total_peak_place_m'])} | {r['saturated_s']:.2f} / {r['saturated_place_s']:.2f} | "
                     f"{r['box_touchdown_speed_m_s']:.2f} |")
    return "\n".join(lines)

