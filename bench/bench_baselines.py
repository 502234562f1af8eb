"""Feedback baselines side by side: thrust noise in steady hover, box-induced peak, lowest height.

For each compensator mode, two in-process flights (:func:`lab.inprocess.simulate_payload_hover`,
the stub's default calibrated sensor noise, same seed): one with the 0.5 kg box grabbed at 5 s and
released at 15 s, one without the box. Figures:

* ``thrust_noise_pct``: std of the normalised thrust over the 2 s before the grasp, % of its mean
  (:func:`companion.report.thrust_noise_pct`), of the no-box run;
* ``box_peak_m``: peak of |e_z - e_z_nobox| over the carry and release window [5, 18] s
  (:func:`companion.report.box_induced_peak`);
* ``box_peak_noise_free_m``: the same on noise-free sensors (the deterministic part);
* ``min_z_m``: lowest true height from the grasp to the end, reference 1 m.

``--select`` first applies the rule of :data:`companion.control.pipeline.MODE_DOB` to each
``cdob`` variant (:func:`select_q`): for each Q shape of :func:`rule_shapes` the widest bandwidth
(0.1 Hz steps) whose no-box thrust noise stays <= 2 % on every seed of :data:`RULE_SEEDS`, then
the shape with the smallest box-induced peak; and the same seed-robust rule to the cut-off of
``indi``'s filter (0.5 Hz steps).

Run ``python -m bench.bench_baselines`` (prints the table, writes ``bench/results/baselines.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

NAME = "baselines"
GRASP_S, RELEASE_S, DURATION_S = 5.0, 15.0, 20.0


def measure(mode: str, seed: int = 1, *, noise: bool = True, cfg: object = None) -> dict:
    """The figures of one mode (see the module docstring); ``cfg``: fly this configuration instead."""
    from companion.control.pipeline import config_for_mode
    from companion.report import box_induced_peak, thrust_noise_pct
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import SensorNoise, StubParams

    cfg = config_for_mode(mode) if cfg is None else cfg
    params = StubParams() if noise else dataclasses.replace(StubParams(), sensors=SensorNoise.none())
    box = simulate_payload_hover(cfg, params, seed, duration_s=DURATION_S, t_grasp_s=GRASP_S, t_release_s=RELEASE_S)
    nobox = simulate_payload_hover(cfg, params, seed, duration_s=DURATION_S, t_grasp_s=None, t_release_s=None)
    sel = box.t_s >= GRASP_S
    return {
        "mode": mode,
        "thrust_noise_pct": thrust_noise_pct(nobox.t_s, nobox.thrust_norm, GRASP_S),
        "box_peak_m": box_induced_peak(box.t_s, box.e_z_m, nobox.t_s, nobox.e_z_m, grasp_time_s=GRASP_S,
                                       release_time_s=RELEASE_S),
        "min_z_m": float(np.min(box.pos_m[sel, 2])),
        "crashed": bool(box.crashed or nobox.crashed),
    }


#: Seeds the Q rule must hold on (every one of them, not their mean).
RULE_SEEDS = (1, 2, 3, 4, 5)


def rule_shapes(plant_input: str) -> tuple[tuple[str, int, int, int], ...]:
    """Q shapes the rule compares on ``plant_input``: (pole kind, order n, type, Nyquist zeros) for
    binomial and Butterworth poles, n = 2..6, type 1..:func:`~companion.control.dob.max_q_type`
    (n - 1 on the height, n on the velocity and the acceleration, at most 3), 0 or 1 Nyquist zero."""
    from companion.control.dob import max_q_type

    return tuple((kind, n, k, r) for kind in ("binomial", "butterworth") for n in (2, 3, 4, 5, 6)
                 for k in range(1, max_q_type(n, plant_input) + 1) for r in (0, 1))


def nobox_thrust_noise_pct(mode: str, q_bandwidth_hz: float, seed: int = 1, **dob: object) -> float:
    """Steady no-box hover thrust noise (% of hover) of ``mode`` with its DOB's Q at ``q_bandwidth_hz``
    (``dob``: further :class:`~companion.control.dob.DobParams` fields; for ``indi`` the bandwidth
    is the cut-off of its filter)."""
    from companion.control.indi import IndiParams
    from companion.control.pipeline import MODE_DOB, config_for_mode
    from companion.report import thrust_noise_pct
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    if mode == "indi":
        cfg = config_for_mode(mode, indi=IndiParams(filter_cutoff_hz=q_bandwidth_hz))
    else:
        cfg = config_for_mode(mode, dob=dataclasses.replace(MODE_DOB[mode], q_bandwidth_hz=q_bandwidth_hz, **dob))
    r = simulate_payload_hover(cfg, StubParams(), seed, duration_s=GRASP_S + 2.0, t_grasp_s=None, t_release_s=None)
    return thrust_noise_pct(r.t_s, r.thrust_norm, GRASP_S)


def worst_seed_noise_pct(mode: str, q_bandwidth_hz: float, seeds: tuple[int, ...] = RULE_SEEDS,
                         **dob: object) -> float:
    """The largest no-box thrust noise over ``seeds`` (stops early once one exceeds 2 %)."""
    worst = -math.inf
    for seed in seeds:
        worst = max(worst, nobox_thrust_noise_pct(mode, q_bandwidth_hz, seed, **dob))
        if worst > 2.0:
            break
    return worst


def widest_q_bandwidth_hz(mode: str, budget_pct: float = 2.0, *, seeds: tuple[int, ...] = RULE_SEEDS,
                          lo_hz: float = 0.1, hi_hz: float = 8.0, step_hz: float = 0.1,
                          **dob: object) -> tuple[float, float]:
    """The rule of :data:`companion.control.pipeline.MODE_DOB`: the widest Q bandwidth (``step_hz``
    grid) whose no-box thrust noise stays <= ``budget_pct`` on EVERY seed of ``seeds``; bisection
    (the noise grows with the bandwidth). Returns (bandwidth Hz, its worst-seed noise %);
    (lo_hz, noise) when even lo_hz exceeds the budget (then no bandwidth meets the rule)."""
    grid = np.round(np.arange(lo_hz, hi_hz + 1e-9, step_hz), 3)
    a, b = 0, grid.size - 1
    noise = {}

    def ok(i: int) -> bool:
        noise[i] = worst_seed_noise_pct(mode, float(grid[i]), seeds, **dob)
        return noise[i] <= budget_pct

    if not ok(a):
        return float(grid[a]), noise[a]
    if ok(b):
        return float(grid[b]), noise[b]
    while b - a > 1:
        m = (a + b) // 2
        if ok(m):
            a = m
        else:
            b = m
    return float(grid[a]), noise[a]


def select_q(mode: str, seed: int = 1) -> list[dict]:
    """The whole rule for one ``cdob`` variant: for each shape of :func:`rule_shapes` its widest
    bandwidth meeting 2 % on every seed, then that Q's box-induced peak (``seed``); the rule keeps
    the meeting shape with the smallest peak (first row of the returned list, sorted by peak)."""
    from companion.control.pipeline import MODE_DOB, config_for_mode

    rows = []
    for kind, order, q_type, nyq in rule_shapes(MODE_DOB[mode].plant_input):
        shape = {"q_kind": kind, "q_order": order, "q_type": q_type, "q_nyquist_zeros": nyq}
        bw, pct = widest_q_bandwidth_hz(mode, **shape)
        dob = dataclasses.replace(MODE_DOB[mode], q_bandwidth_hz=bw, **shape)
        fig = measure(mode, seed, cfg=config_for_mode(mode, dob=dob))
        rows.append({**shape, "q_bandwidth_hz": bw, "worst_noise_pct": pct, "meets": pct <= 2.0,
                     "box_peak_m": fig["box_peak_m"], "crashed": fig["crashed"]})
    rows.sort(key=lambda r: (not r["meets"] or r["crashed"], r["box_peak_m"]))
    return rows


def main(argv: list[str] | None = None) -> int:
    """Print the table and write the JSON."""
    from companion.control.pipeline import MODES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", nargs="*", default=[m for m in MODES if m != "idob"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="bench/results/baselines.json")
    ap.add_argument("--select", action="store_true",
                    help="first apply the Q-bandwidth rule (widest Q with no-box thrust noise <= 2 %%) to each cdob variant")
    args = ap.parse_args(argv)
    if args.select:
        for mode in ("cdob-paper", "cdob-vel", "cdob-acc"):
            for r in select_q(mode, args.seed):
                print(f"{mode:12s} {r['q_kind']:11s} order {r['q_order']} type {r['q_type']} nyq {r['q_nyquist_zeros']}: widest Q "
                      f"{r['q_bandwidth_hz']:.1f} Hz, worst seed {r['worst_noise_pct']:.2f} %"
                      f"{'' if r['meets'] else ' (NO bandwidth meets 2 %)'}, box peak {1000 * r['box_peak_m']:.1f} mm"
                      f"{' CRASHED' if r['crashed'] else ''}", flush=True)
        bw, pct = widest_q_bandwidth_hz("indi", lo_hz=0.5, hi_hz=30.0, step_hz=0.5)
        print(f"indi         widest filter cut-off meeting 2 %: {bw:.1f} Hz (worst seed {pct:.2f} %)", flush=True)
    rows = []
    for mode in args.modes:
        r = measure(mode, args.seed)
        r["box_peak_noise_free_m"] = measure(mode, args.seed, noise=False)["box_peak_m"]
        rows.append(r)
        print(f"{mode:12s} thrust_noise {r['thrust_noise_pct']:6.2f} %   box peak {1000 * r['box_peak_m']:7.1f} mm "
              f"(noise-free {1000 * r['box_peak_noise_free_m']:6.1f} mm)   min z {r['min_z_m']:.3f} m"
              f"{'   CRASHED' if r['crashed'] else ''}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
