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


def main(argv: list[str] | None = None) -> int:
    """Print the table and write the JSON."""
    from companion.control.pipeline import MODES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", nargs="*", default=[m for m in MODES if m != "idob"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="bench/results/baselines.json")
    args = ap.parse_args(argv)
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
