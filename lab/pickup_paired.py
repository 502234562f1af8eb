"""Paired comparison of a pickup campaign's mode against the best feedback baseline, sample by sample.

``python -m lab.pickup_paired RUN/campaign.json [--mode idob] [--baselines cdob,indi]`` prints (and
``paired_table`` returns) for each lift speed: the baseline (the one of ``baselines`` with the lower
median total pickup peak), and over the samples both delivered (same world, same noise): the
median and p90 of the mode's and the baseline's total pickup peak and their ratios, the fraction
of samples where the mode is worse by more than 10 % above a 2 mm floor (with its 95 % Wilson
interval), the same against the per-sample best of the baselines, the fraction where the mode's
feed-forward acted and the median ratio among those, the drops' post-release peak, pickup time,
saturation, and every mode's outcome counts (crashes, refusals, snags, misses).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from lab.pickup_campaign import wilson_interval

__all__ = ["paired_table", "main"]

_LOG = logging.getLogger(__name__)


def _worse(v: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (v > 1.1 * b) & (v - b > 0.002)


def _finite(*arrays: np.ndarray) -> np.ndarray:
    return np.all([np.isfinite(a) for a in arrays], axis=0)


def _margin(by: dict, min_thrust_margin: float) -> dict:
    """Per mode: the samples whose TRUE box leaves less than the thrust margin at hover, and what was done."""
    from lab.pickup import stub_params_for_pickup

    out = {}
    for m, flights in sorted(by.items()):
        under = refused_under = refused_ok = crashed = saturated_under = 0
        for f in flights.values():
            a = stub_params_for_pickup(f["world"]).airframe
            need = a.hover_thrust_norm * (a.mass_kg + f["world"]["box_mass_kg"]) / a.mass_kg
            bad = need > 1.0 - min_thrust_margin
            under += bad
            refused_under += bad and f["outcome"] == "refused"
            refused_ok += (not bad) and f["outcome"] == "refused"
            crashed += f["outcome"] == "crashed"
            saturated_under += bad and (f.get("saturated_s") or 0.0) > 0.0
        out[m] = {"true_under_margin": under, "refused_of_those": refused_under, "refused_with_margin": refused_ok,
                  "saturated_of_those": saturated_under, "crashed": crashed}
    return out


def paired_table(flights: list[dict], *, mode: str = "idob", baselines: tuple[str, ...] = ("cdob", "indi"),
                 min_thrust_margin: float = 0.1) -> list[dict]:
    """One row per lift speed (module docstring); ``margin``: :func:`_margin` with ``min_thrust_margin``."""
    rows = []
    for speed in sorted({f["lift_speed_m_s"] for f in flights}):
        by = {}
        for f in flights:
            if f["lift_speed_m_s"] == speed:
                by.setdefault(f["mode"], {})[f["sample"]] = f
        if mode not in by or not any(b in by for b in baselines):
            continue
        have = [b for b in baselines if b in by]

        def peaks(m: str, key: str = "total_peak_pickup_m") -> list[float]:
            return [by[m][s].get(key) for s in by[m] if by[m][s]["outcome"] == "delivered"]

        base = min(have, key=lambda b: float(np.nanmedian(np.asarray(peaks(b), float))))
        common = sorted(s for s in by[mode] if all(s in by[b] for b in have)
                        and by[mode][s]["outcome"] == "delivered" and by[base][s]["outcome"] == "delivered")
        v = np.asarray([by[mode][s]["total_peak_pickup_m"] for s in common], float)
        b = np.asarray([by[base][s]["total_peak_pickup_m"] for s in common], float)
        oracle = np.asarray([min(by[x][s]["total_peak_pickup_m"] for x in have) for s in common], float)
        ok = _finite(v, b, oracle)
        v, b, oracle = v[ok], b[ok], oracle[ok]
        common = [s for s, k in zip(common, ok) if k]
        acted = np.asarray([bool((by[mode][s].get("pull") or {}).get("active", by[mode][s].get("feedforward")))
                            for s in common])
        n = len(common)
        k_w, k_o = int(np.count_nonzero(_worse(v, b))), int(np.count_nonzero(_worse(v, oracle)))
        drops = [s for s in common if by[mode][s]["world"]["delivery"] == "drop"]
        dv = np.asarray([by[mode][s]["total_peak_place_m"] for s in drops], float)
        db = np.asarray([by[base][s]["total_peak_place_m"] for s in drops], float)
        dk = _finite(dv, db)
        row = {
            "lift_speed_m_s": speed, "mode": mode, "baseline": base, "n_paired": n,
            "median_mode_m": float(np.median(v)) if n else math.nan,
            "median_baseline_m": float(np.median(b)) if n else math.nan,
            "median_ratio": float(np.median(v / b)) if n else math.nan,
            "p90_mode_m": float(np.percentile(v, 90)) if n else math.nan,
            "p90_baseline_m": float(np.percentile(b, 90)) if n else math.nan,
            "worse_k": k_w, "worse_rate": k_w / n if n else math.nan, "worse_ci95": list(wilson_interval(k_w, n)),
            "worse_than_per_sample_best_k": k_o, "worse_than_per_sample_best_ci95": list(wilson_interval(k_o, n)),
            "acted_k": int(np.count_nonzero(acted)),
            "median_ratio_where_acted": float(np.median(v[acted] / b[acted])) if acted.any() else math.nan,
            "p90_ratio_where_acted": (float(np.percentile(v[acted], 90) / np.percentile(b[acted], 90))
                                      if acted.any() else math.nan),
            "drops_n": int(np.count_nonzero(dk)),
            "drop_post_release_median_mode_m": float(np.median(dv[dk])) if dk.any() else math.nan,
            "drop_post_release_median_baseline_m": float(np.median(db[dk])) if dk.any() else math.nan,
            "drop_post_release_median_ratio": float(np.median(dv[dk] / db[dk])) if dk.any() else math.nan,
            "outcomes": {m: {o: sum(1 for f in by[m].values() if f["outcome"] == o)
                             for o in ("delivered", "refused", "snag", "missed", "crashed", "aborted")}
                         for m in sorted(by)},
        }
        row["margin"] = _margin(by, min_thrust_margin)
        for key in ("pickup_duration_s", "saturated_s"):
            row[f"{key}_median"] = {m: float(np.nanmedian(np.asarray([by[m][s].get(key) for s in common], float)))
                                    for m in sorted(by) if all(s in by[m] for s in common) and common}
        rows.append(row)
    return rows


def _fmt(r: dict) -> str:
    mm = lambda x: f"{1000 * x:.1f}"  # noqa: E731
    lo, hi = r["worse_ci95"]
    return (f"lift {r['lift_speed_m_s']:g} m/s: {r['mode']} vs {r['baseline']} (n={r['n_paired']} paired delivered): "
            f"total pickup peak median {mm(r['median_mode_m'])} vs {mm(r['median_baseline_m'])} mm "
            f"(paired ratio {r['median_ratio']:.3f}), p90 {mm(r['p90_mode_m'])} vs {mm(r['p90_baseline_m'])} mm "
            f"(ratio {r['p90_mode_m'] / r['p90_baseline_m']:.3f}); worse >10 % (2 mm floor) {r['worse_k']}/"
            f"{r['n_paired']} = {100 * r['worse_rate']:.1f} % [95 % CI {100 * lo:.1f}, {100 * hi:.1f}]; vs per-sample "
            f"best {r['worse_than_per_sample_best_k']}; feed-forward acted in {r['acted_k']} (median ratio there "
            f"{r['median_ratio_where_acted']:.3f}, p90 ratio {r['p90_ratio_where_acted']:.3f}); drops n={r['drops_n']}: "
            f"post-release peak median {mm(r['drop_post_release_median_mode_m'])} vs "
            f"{mm(r['drop_post_release_median_baseline_m'])} mm (ratio {r['drop_post_release_median_ratio']:.3f}); "
            f"pickup time median {r['pickup_duration_s_median']}; saturated s median {r['saturated_s_median']}; "
            f"outcomes {r['outcomes']}; thrust margin (true box): {r['margin']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lab.pickup_paired", description=__doc__.split("\n")[0])
    ap.add_argument("campaign", type=Path, help="a pickup campaign's campaign.json")
    ap.add_argument("--mode", default="idob")
    ap.add_argument("--baselines", default="cdob,indi")
    args = ap.parse_args(argv)
    try:
        doc = json.loads(args.campaign.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        print(f"error: {args.campaign}: {exc}", file=sys.stderr)
        return 2
    rows = paired_table(doc.get("flights", []), mode=args.mode,
                        baselines=tuple(b for b in args.baselines.split(",") if b))
    if not rows:
        print(f"error: {args.campaign}: no flights of {args.mode} with a baseline", file=sys.stderr)
        return 2
    for r in rows:
        print(_fmt(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
