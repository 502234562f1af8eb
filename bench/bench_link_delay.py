"""Link delay: the conventional DOB with and without pairing samples with what the vehicle flew.

In-process (``lab.inprocess.simulate_payload_hover``, 0.5 kg box, ``cdob``), the link delayed by
whole control periods: fixed round trips of 20-160 ms, uniform jitter of 0-120 ms each way (so
packets are reordered), and both. For each case, the peak height error after take-off is given
for three pairings of the DOB's input force: the previous command (``link_delay_s = 0``, what
flew before), the shipped rule (``max(0, RTT - link_delay_free_s)``, RTT the 25th percentile of
the case's round-trip distribution, what the session's TIMESYNC estimate converges to) and the full
mean round trip. The rule is judged by a figure that survives noise: on every case
it must not crash and must be within 25 % of the better of the other two (or under 60 mm).

The session's estimate is no longer that 25th percentile: it is the median of TIMESYNC exchanges
sent at instants unrelated to the samples' arrival (``companion/mavlink/timesync.py``), which over
80 ms of jitter each way measured 40-80 ms in real-time flights. ``--sweep`` shows why an estimate
on the long side is the safe one: it flies one case with the pairing told a range of round trips.

Usage::

    python -m bench.run link_delay            # all cases, seeds 1-2
    python -m bench.run link_delay --quick    # four cases, seed 1
    python -m bench.bench_link_delay --sweep  # 80 ms jitter each way, told 0-100 ms, seeds 1-3

Prints one line per case and writes ``bench/results/link_delay_detail.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bench.common import Row
from companion.control.pipeline import PipelineConfig, config_for_mode
from lab.inprocess import simulate_payload_hover

__all__ = ["CASES", "run", "sweep"]

HERE = Path(__file__).resolve().parent
BOX_KG = 0.5
#: (fixed delay steps (down, up), jitter steps (down, up)), 10 ms steps.
CASES = (((1, 1), (0, 0)), ((2, 2), (0, 0)), ((4, 4), (0, 0)), ((6, 6), (0, 0)), ((8, 8), (0, 0)),
         ((0, 0), (4, 4)), ((0, 0), (8, 8)), ((0, 0), (12, 12)), ((2, 2), (1, 1)), ((4, 4), (4, 4)))
QUICK = (((2, 2), (0, 0)), ((4, 4), (0, 0)), ((0, 0), (8, 8)), ((4, 4), (4, 4)))
#: The rule passes a case if within this factor of the best other pairing, or under this peak.
TOLERANCE, SMALL_M = 1.25, 0.060


def _round_trip_quantile(delay: tuple[int, int], jitter: tuple[int, int], ts: float, q: float) -> float:
    """The ``q`` quantile (s) of the round trip: fixed steps plus two independent uniform integers."""
    down = np.arange(jitter[0] + 1)
    up = np.arange(jitter[1] + 1)
    sums = np.sort((down[:, None] + up[None, :]).ravel())
    return float(ts * (delay[0] + delay[1] + np.quantile(sums, q)))


def _peak(cfg: PipelineConfig, seed: int, delay: tuple[int, int], jitter: tuple[int, int]) -> tuple[float, bool]:
    r = simulate_payload_hover(cfg, seed=seed, duration_s=22.0, payload_mass_kg=BOX_KG,
                               link_delay_steps=delay, link_jitter_steps=jitter)
    return float(np.abs(r.e_z_m[300:]).max()), bool(r.crashed)


def run(quick: bool = False) -> list[Row]:
    """Entry point of ``bench.run``."""
    cases, seeds = (QUICK, (1,)) if quick else (CASES, (1, 2))
    free = PipelineConfig().link_delay_free_s
    detail, n_ok = [], 0
    print(f"{'case':34s} {'mean rtt ms':>11s} {'previous':>10s} {'rule':>10s} {'full rtt':>10s}  ok")
    for delay, jitter in cases:
        ts = PipelineConfig().sample_time_s
        rtt = ts * (delay[0] + delay[1] + 0.5 * (jitter[0] + jitter[1]))
        rtt_q25 = _round_trip_quantile(delay, jitter, ts, 0.25)
        pairings = {"previous": config_for_mode("cdob"),
                    "rule": config_for_mode("cdob", link_delay_s=rtt_q25),
                    "full": config_for_mode("cdob", link_delay_s=rtt, link_delay_free_s=0.0)}
        worst = {}
        for name, cfg in pairings.items():
            runs = [_peak(cfg, seed, delay, jitter) for seed in seeds]
            worst[name] = (max(p for p, _ in runs), any(c for _, c in runs))
        best_other = min(worst["previous"][0] if not worst["previous"][1] else np.inf, worst["full"][0])
        ok = not worst["rule"][1] and (worst["rule"][0] <= TOLERANCE * best_other or worst["rule"][0] < SMALL_M)
        n_ok += ok
        cell = {k: f"{1000 * p:.0f} mm{' CRASH' if c else ''}" for k, (p, c) in worst.items()}
        label = f"delay {delay} + jitter 0..{jitter} steps"
        print(f"{label:34s} {1000 * rtt:11.0f} {cell['previous']:>10s} {cell['rule']:>10s} {cell['full']:>10s}  "
              f"{'yes' if ok else 'NO'}", flush=True)
        detail.append({"delay_steps": delay, "jitter_steps": jitter, "mean_round_trip_s": rtt,
                       "told_round_trip_s": rtt_q25, "ok": ok,
                       **{f"{k}_peak_m": p for k, (p, _) in worst.items()},
                       **{f"{k}_crashed": c for k, (_, c) in worst.items()}})
    out = HERE / "results" / "link_delay_detail.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"quick": quick, "seeds": seeds, "link_delay_free_s": free, "cases": detail}, indent=2))
    crashes_prev = sum(d["previous_crashed"] for d in detail)
    return [Row("link_delay", "cases where the rule is within 25 % of the best (or < 60 mm)", n_ok, f"of {len(detail)}",
                f"= {len(detail)}", n_ok == len(detail)),
            Row("link_delay", "cases crashed by pairing with the previous command", crashes_prev, f"of {len(detail)}"),
            Row("link_delay", "cases crashed by the rule", sum(d["rule_crashed"] for d in detail), f"of {len(detail)}",
                "= 0", not any(d["rule_crashed"] for d in detail))]


def sweep(told_s: tuple[float, ...] = (0.0, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08, 0.10),
          jitter: tuple[int, int] = (8, 8), seeds: tuple[int, ...] = (1, 2, 3)) -> list[dict]:
    """Peak height error of ``cdob`` with the pairing told each round trip in ``told_s`` (s).

    Parameters
    ----------
    told_s : tuple of float, optional
        Round trips the pipeline is told (``link_delay_s``, s, each in [0, 0.5]). Default 0-100 ms.
    jitter : tuple of 2 int, optional
        Jitter each way in control periods (no fixed delay). Default (8, 8): 0-80 ms each way.
    seeds : tuple of int, optional
        Default (1, 2, 3).

    Returns
    -------
    list of dict
        One per told round trip: ``told_s``, ``peaks_m`` (one per seed), ``crashed`` (any seed).
    """
    rows = []
    print(f"jitter 0..{jitter} steps each way; peak height error per seed (X: crashed)")
    for told in told_s:
        runs = [_peak(config_for_mode("cdob", link_delay_s=told), seed, (0, 0), jitter) for seed in seeds]
        rows.append({"told_s": told, "peaks_m": [p for p, _ in runs], "crashed": any(c for _, c in runs)})
        print(f"told {1000 * told:5.0f} ms: " + "  ".join(f"{1000 * p:6.0f} mm{' X' if c else '  '}" for p, c in runs),
              flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_link_delay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="four cases, seed 1")
    parser.add_argument("--sweep", action="store_true", help="the pairing told 0-100 ms over 80 ms of jitter each way")
    args = parser.parse_args(argv)
    if args.sweep:
        sweep()
        return 0
    rows = run(quick=args.quick)
    return 0 if all(r.ok is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
