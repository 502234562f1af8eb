"""What no weight prediction can beat: the pickup flown with nothing in the jaws, paired with the box.

A feed-forward built from a prediction of the box, however good, can at best remove the box's
effect on the flight: what is left is the vehicle's own error over the same mission (sensor
noise, the lift's tracking, the gust), which the same feedback loop leaves with an empty gripper.
``python -m lab.pickup_floor --world pickup --seed S --n N`` flies, in each of N seeded worlds of a
pickup world file, ``cdob`` once with the box and once with the jaws closing on nothing (the same
world, noise seed and references; the missed rule off so the empty run flies the whole delivery),
and prints over the samples the box run delivered:

* the total pickup peak (peak ``|z - z_ref|`` of the true height from the grab to 2 s after the
  lift) with the box and empty: median and p90;
* the paired ratio empty / box per sample: its median and the fraction of samples at or under
  0.5: the best paired ratio any prediction-based feed-forward could reach against ``cdob``;
* the same for the drops' post-release peak (from the release to 2 s after it).

The empty run is the limit of a perfect cancellation of the box on ``cdob``'s loop; a better loop
for the vehicle itself would lower both runs, the baseline's too. It is a bound on what the
prediction buys, not on what control can do.

Writes ``--json`` (default ``pickup_floor.json`` in the working directory) with every sample's
peaks. Uses the lab's in-process flights (:func:`lab.pickup.fly_pickup`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lab.pickup_campaign import GRAB_HOLD, PAIRED_FLOOR_M

__all__ = ["FloorSample", "fly_floor", "floor_table", "main"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class FloorSample:
    """One world's pair of flights (peaks in m; NaN where the flight has none)."""

    sample: int
    link: str
    delivery: str
    box_mass_kg: float
    box_peak_m: float
    empty_peak_m: float
    box_release_peak_m: float
    empty_release_peak_m: float


def _peak(metrics: dict, key: str) -> float:
    v = metrics.get(key)
    return float(v) if v is not None and math.isfinite(v) else math.nan


def fly_floor(world_path: Path, seed: int, n: int, *, lift_speed_m_s: float = 0.5,
              progress: bool = False) -> list[FloorSample]:
    """Fly ``cdob`` with the box and with an empty gripper in ``n`` worlds; the pairs the box run delivered.

    Raises
    ------
    lab.world.WorldError
        An unreadable or invalid world file.
    ValueError
        ``n`` < 1 or a lift speed outside (0, 3] m/s.
    """
    from companion.control.pipeline import config_for_mode
    from companion.pickup import PickupConfig
    from lab.campaign import _bar, flight_seed
    from lab.pickup import fly_pickup, load_pickup_world, sample_pickup_world, stub_params_for_pickup
    from lab.world import CLASS_MASS_STEP_KG

    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if not (math.isfinite(lift_speed_m_s) and 0.0 < lift_speed_m_s <= 3.0):
        raise ValueError(f"lift speed must be in (0, 3] m/s, got {lift_speed_m_s}")
    dist = load_pickup_world(world_path)
    cfg = config_for_mode("cdob")
    bar = _bar(n, progress)
    out: list[FloorSample] = []
    for i in range(n):
        w = sample_pickup_world(dist, seed, i)
        s = flight_seed(seed, i)
        predicted = CLASS_MASS_STEP_KG * w["box_class"]   # the true class: the mission's rules as a right CNN gives
        runs = {}
        for empty, fraction in ((False, 0.3), (True, 0.0)):
            pickup = PickupConfig(lift_speed_m_s=lift_speed_m_s, delivery=w["delivery"],
                                  missed_load_fraction=fraction, grab_hold=GRAB_HOLD)
            runs[empty], _, _ = fly_pickup(cfg, stub_params_for_pickup(w, empty=empty), s, pickup=pickup,
                                           gripper_ack=w["gripper_ack"], predicted_box_mass_kg=predicted)
        bar.update(1)
        if runs[False]["outcome"] != "delivered":
            continue
        out.append(FloorSample(i, w["link"], w["delivery"], float(w["box_mass_kg"]),
                               _peak(runs[False], "total_peak_pickup_m"), _peak(runs[True], "total_peak_pickup_m"),
                               _peak(runs[False], "total_peak_place_m"), _peak(runs[True], "total_peak_place_m")))
    bar.close()
    return out


def _pair(box: np.ndarray, empty: np.ndarray) -> dict:
    ok = np.isfinite(box) & np.isfinite(empty)
    box, empty = box[ok], empty[ok]
    if not len(box):
        return {"n": 0}
    ratio = empty / np.maximum(box, PAIRED_FLOOR_M)
    return {"n": int(len(box)), "box_median_mm": 1e3 * float(np.median(box)),
            "box_p90_mm": 1e3 * float(np.percentile(box, 90)), "empty_median_mm": 1e3 * float(np.median(empty)),
            "empty_p90_mm": 1e3 * float(np.percentile(empty, 90)), "ratio_median": float(np.median(ratio)),
            "fraction_ratio_at_most_half": float(np.mean(ratio <= 0.5))}


def floor_table(samples: list[FloorSample]) -> dict:
    """The floor's statistics: all samples, per link, and the drops' post-release peak."""
    def arr(rows, name):
        return np.array([getattr(r, name) for r in rows], dtype=float)

    table = {"pickup": _pair(arr(samples, "box_peak_m"), arr(samples, "empty_peak_m"))}
    for link in ("jaw", "strap"):
        rows = [r for r in samples if r.link == link]
        table[f"pickup_{link}"] = _pair(arr(rows, "box_peak_m"), arr(rows, "empty_peak_m"))
    drops = [r for r in samples if r.delivery == "drop"]
    table["drop_release"] = _pair(arr(drops, "box_release_peak_m"), arr(drops, "empty_release_peak_m"))
    return table


def main(argv: list[str] | None = None) -> int:
    """Command line (module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m lab.pickup_floor", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", default="pickup", help="pickup world file or shipped name (default pickup)")
    parser.add_argument("--seed", type=int, default=0, help="campaign seed of the worlds (default 0)")
    parser.add_argument("--n", type=int, default=200, help="worlds (default 200)")
    parser.add_argument("--lift-speed", type=float, default=0.5, help="peak lift speed, m/s (default 0.5)")
    parser.add_argument("--json", type=Path, default=Path("pickup_floor.json"), help="output JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from lab.world import WorldError, resolve_world

    try:
        samples = fly_floor(resolve_world(args.world), args.seed, args.n, lift_speed_m_s=args.lift_speed,
                            progress=not args.no_progress)
    except (WorldError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table = floor_table(samples)
    print(f"world {args.world}, seed {args.seed}, {args.n} worlds, lift {args.lift_speed:g} m/s: cdob with the box "
          f"against the same flight with nothing in the jaws (the box runs delivered: {len(samples)})")
    print("| peak | n | box median / p90 (mm) | empty median / p90 (mm) | paired ratio empty/box, median | "
          "samples a perfect cancellation brings to <= 0.5 |")
    print("|---|---|---|---|---|---|")
    for name, row in table.items():
        if row["n"]:
            print(f"| {name} | {row['n']} | {row['box_median_mm']:.1f} / {row['box_p90_mm']:.1f} | "
                  f"{row['empty_median_mm']:.1f} / {row['empty_p90_mm']:.1f} | {row['ratio_median']:.3f} | "
                  f"{100 * row['fraction_ratio_at_most_half']:.1f} % |")
    doc = {"world": args.world, "seed": args.seed, "n": args.n, "lift_speed_m_s": args.lift_speed, "table": table,
           "samples": [r.__dict__ for r in samples]}
    from lab.campaign import _clean

    try:
        args.json.write_text(json.dumps(_clean(doc), indent=1))
    except OSError as exc:
        print(f"error: cannot write {args.json}: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
