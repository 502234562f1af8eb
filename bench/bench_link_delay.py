"""Link delay: the conventional DOB with and without pairing samples with what the vehicle flew.

In-process (``lab.inprocess.simulate_payload_hover``, 0.5 kg box, ``cdob``), the link delayed by
whole control periods: fixed round trips of 20-160 ms, uniform jitter of 0-120 ms each way (so
packets are reordered), and both. For each case, the peak height error after take-off is given
for three pairings of the DOB's input force: the previous command (``link_delay_s = 0``, what
flew before), the shipped rule (``max(0, RTT - link_delay_free_s)``, RTT the 25th percentile of
the case's round-trip distribution, what the session's TIMESYNC estimate converges to) and the full
mean round trip. The rule is judged by a figure that survives noise: on every case
it must not crash and must be within 25 % of the better of the other two (or under 60 mm).

Usage::

    python -m bench.run link_delay            # all cases, seeds 1-2
    python -m bench.run link_delay --quick    # four cases, seed 1

Prints one line per case and writes ``bench/results/link_delay_detail.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bench.common import Row
from companion.control.pipeline import PipelineConfig, config_for_mode
from lab.inprocess import simulate_payload_hover

__all__ = ["CASES", "run"]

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
