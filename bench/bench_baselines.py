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
``cdob`` variant: the widest Q bandwidth (0.1 Hz steps) whose no-box thrust noise stays <= 2 %.

Run ``python -m bench.bench_baselines`` (prints the table, writes ``bench/results/baselines.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

NAME = "baselines"
GRASP_S, RELEASE_S, DURATION_S = 5.0, 15.0, 20.0


def measure(mode: str, seed: int = 1, *, noise: bool = True) -> dict:
    """The figures of one mode (see the module docstring)."""
    from companion.control.pipeline import config_for_mode
    from companion.report import box_induced_peak, thrust_noise_pct
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import SensorNoise, StubParams

    cfg = config_for_mode(mode)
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


def nobox_thrust_noise_pct(mode: str, q_bandwidth_hz: float, seed: int = 1) -> float:
    """Steady no-box hover thrust noise (% of hover) of ``mode`` with its DOB's Q at ``q_bandwidth_hz``."""
    from companion.control.pipeline import MODE_DOB, config_for_mode
    from companion.report import thrust_noise_pct
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    cfg = config_for_mode(mode, dob=dataclasses.replace(MODE_DOB[mode], q_bandwidth_hz=q_bandwidth_hz))
    r = simulate_payload_hover(cfg, StubParams(), seed, duration_s=GRASP_S + 2.0, t_grasp_s=None, t_release_s=None)
    return thrust_noise_pct(r.t_s, r.thrust_norm, GRASP_S)


def widest_q_bandwidth_hz(mode: str, budget_pct: float = 2.0, *, seed: int = 1, lo_hz: float = 0.1,
                          hi_hz: float = 8.0, step_hz: float = 0.1) -> tuple[float, float]:
    """The rule of :data:`companion.control.pipeline.MODE_DOB`: the widest Q bandwidth (``step_hz``
    grid) whose no-box thrust noise stays <= ``budget_pct``; bisection (the noise grows with the
    bandwidth). Returns (bandwidth Hz, its noise %); (lo_hz, noise) when even lo_hz exceeds it."""
    grid = np.round(np.arange(lo_hz, hi_hz + 1e-9, step_hz), 3)
    a, b = 0, grid.size - 1
    noise = {}
    def ok(i: int) -> bool:
        noise[i] = nobox_thrust_noise_pct(mode, float(grid[i]), seed)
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
            bw, pct = widest_q_bandwidth_hz(mode, seed=args.seed)
            print(f"{mode:12s} widest Q meeting 2 %: {bw:.1f} Hz (thrust noise {pct:.2f} %)", flush=True)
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
