"""Link soak: the delivery mission over a degraded link, seed after seed, judged from the stub's truth.

The acceptance of "the link holds" (real-time flights, 0.5 kg box, ``cdob``): with 30 % loss,
20 ms latency and 5 ms jitter in both directions the mission completes with no crash, the true
height never goes below 0.8 m after take-off (from the end of the take-off to the start of the
descent) and the flight exits 0, on 10 of 10 seeds. Also flown, on fewer seeds: 80 ms jitter and
20 % duplication (real time), 20 % duplication in lockstep. Each flight is a real stub process
(``sitl_stub/launch.py``) and the companion's real flight loop over real UDP
(``lab/udpflight.py``), with the stub's fault flags ``--loss/--latency-ms/--jitter-ms/--duplicate``.

Usage::

    python -m bench.bench_link_soak            # 10 seeds of the acceptance case + the others
    python -m bench.bench_link_soak --quick    # 2 seeds
    python -m bench.bench_link_soak --seeds 100001-100008 --case jitter   # fresh seeds, one case
    python -m bench.run link_soak

Prints one row per flight (seed, outcome, min true height, touchdown speed, exit code) and the
summary rows; writes ``bench/results/link_soak_detail.json`` (per flight) and, through
``bench.run`` or ``__main__``, ``bench/results/link_soak.json`` (summary).
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import logging
import math
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from bench.common import Row, print_table, write_json
from companion.control.pipeline import config_for_mode
from companion.flight import FlightOptions
from lab.udpflight import StubSettings, fly_against_stub

__all__ = ["CASES", "FlightOutcome", "run", "soak"]

_LOG = logging.getLogger(__name__)
HERE = Path(__file__).resolve().parent
BOX_KG = 0.5
#: The acceptance's floor for the true height between take-off and descent, m.
MIN_HEIGHT_M = 0.8
#: A touchdown faster than this (truth) is reported as hard, m/s.
MAX_TOUCHDOWN_M_S = 1.0

#: (name, lockstep, stub fault flags, seeds in full, seeds in --quick).
CASES: tuple[tuple[str, bool, tuple[str, ...], tuple[int, ...], tuple[int, ...]], ...] = (
    ("loss 30% + 20 ms + 5 ms jitter", False, ("--loss", "0.3", "--latency-ms", "20", "--jitter-ms", "5"),
     tuple(range(1, 11)), (1, 2)),
    ("jitter 80 ms", False, ("--jitter-ms", "80"), (1, 2, 3, 7, 8), (7,)),
    ("duplication 20%", False, ("--duplicate", "0.2"), (1, 2, 7), (7,)),
    ("duplication 20%, lockstep", True, ("--duplicate", "0.2"), (1, 2, 3, 4, 5, 6, 7, 8), (2, 5)),
)


@dataclass(frozen=True)
class FlightOutcome:
    """One soak flight, judged from the stub's truth."""

    case: str
    seed: int
    phase: str
    reason: str
    exit_code: int
    crashed: bool
    min_height_m: float
    touchdown_m_s: float
    setpoints_sent: int
    setpoints_held: int
    stream_samples: int
    stream_setpoints: int
    wall_s: float
    delivered: bool = False
    problems: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """Completed, no crash, height floor held, soft touchdown, exit 0."""
        return (self.phase == "done" and not self.crashed and self.exit_code == 0
                and self.min_height_m >= MIN_HEIGHT_M and self.touchdown_m_s < MAX_TOUCHDOWN_M_S)


def _event_time(events: list[tuple[float, str]], text: str) -> float | None:
    return next((t for t, e in events if text in e), None)


def _judge_truth(path: Path, after_s: float | None, until_s: float | None) -> tuple[bool, float, float]:
    """(crashed, min true height in [after_s, until_s], touchdown speed) from the truth CSV."""
    try:
        with path.open() as fh:
            rows = [r for r in csv.DictReader(fh) if None not in r.values() and r["crashed"] in ("0", "1")]
    except OSError:
        return False, math.nan, math.nan
    t = [float(r["t_s"]) for r in rows]
    z = [-float(r["pos_d_m"]) for r in rows]
    crashed = any(r["crashed"] == "1" for r in rows)
    lo = after_s if after_s is not None else math.inf
    hi = until_s if until_s is not None else (t[-1] if t else 0.0)
    window = [h for ti, h in zip(t, z) if lo <= ti <= hi]
    min_h = min(window) if window else math.nan
    touchdown = 0.0
    airborne = next((i for i, h in enumerate(z) if h > 0.5), None)
    if airborne is not None:
        ground = next((i for i in range(airborne, len(z)) if z[i] < 0.005), len(z))
        touchdown = max((float(rows[i]["vel_d_m_s"]) for i in range(airborne, ground) if z[i] < 0.05), default=0.0)
    return crashed, min_h, touchdown


async def _fly_one(case: str, lockstep: bool, faults: tuple[str, ...], seed: int, work: Path) -> FlightOutcome:
    truth = work / f"truth_{len(list(work.iterdir()))}_{seed}.csv"
    stub = StubSettings(lockstep=lockstep, seed=seed, payload_mass_kg=BOX_KG, extra_args=faults)
    options = FlightOptions(mode="cdob", pipeline=config_for_mode("cdob"), wall_timeout_s=120.0)
    t0 = time.monotonic()
    result, _log = await fly_against_stub(options, stub, truth_csv=truth)
    wall = time.monotonic() - t0
    crashed, min_h, touchdown = _judge_truth(truth, _event_time(result.events, "takeoff -> hover"),
                                             _event_time(result.events, "-> land"))
    st = result.stats
    return FlightOutcome(case, seed, result.phase, result.reason, result.exit_code, crashed or result.crashed,
                         min_h, touchdown, int(st.get("setpoints_sent", 0)), int(st.get("setpoints_held", 0)),
                         int(st.get("stream_samples", 0)), int(st.get("stream_setpoints", 0)), wall,
                         bool(result.metrics.get("delivered")),
                         tuple(e for _t, e in result.events if "failed" in e or "refused" in e))


def soak(quick: bool = False, cases: tuple = CASES, seeds: tuple[int, ...] | None = None) -> list[FlightOutcome]:
    """Fly every case on its seeds (sequentially: the machine is shared); print one line per flight.

    ``seeds`` replaces every case's own seeds (for a measurement on seeds no tuning looked at).
    """
    out: list[FlightOutcome] = []
    header = f"{'case':32s} {'seed':>4s}  {'outcome':9s} {'min h m':>7s} {'touch m/s':>9s} {'exit':>4s}  ok"
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory(prefix="link_soak_") as tmp:
        for name, lockstep, faults, case_seeds, quick_seeds in cases:
            for seed in seeds if seeds is not None else (quick_seeds if quick else case_seeds):
                f = asyncio.run(_fly_one(name, lockstep, faults, seed, Path(tmp)))
                out.append(f)
                print(f"{name:32s} {seed:4d}  {f.phase:9s} {f.min_height_m:7.3f} {f.touchdown_m_s:9.2f} "
                      f"{f.exit_code:4d}  {'yes' if f.ok else 'NO'}"
                      + ("" if f.phase == "done" else f"  ({f.reason})")
                      + ("" if not f.problems else f"  [{'; '.join(f.problems)}]"), flush=True)
    return out


def _rows(flights: list[FlightOutcome]) -> list[Row]:
    rows: list[Row] = []
    for name, *_ in CASES:
        fl = [f for f in flights if f.case == name]
        if not fl:
            continue
        n_ok = sum(f.ok for f in fl)
        rows.append(Row("link_soak", f"{name}: seeds passed", n_ok, f"of {len(fl)}", f"= {len(fl)}", n_ok == len(fl)))
        rows.append(Row("link_soak", f"{name}: min true height", min(f.min_height_m for f in fl), "m",
                        f">= {MIN_HEIGHT_M}", min(f.min_height_m for f in fl) >= MIN_HEIGHT_M))
        heights = sorted(f.min_height_m for f in fl)
        rows.append(Row("link_soak", f"{name}: min true height, median of {len(fl)} seeds",
                        heights[len(heights) // 2] if len(heights) % 2 else
                        0.5 * (heights[len(heights) // 2 - 1] + heights[len(heights) // 2]), "m", "", None))
        rows.append(Row("link_soak", f"{name}: min true height, highest seed", heights[-1], "m", "", None))
        rows.append(Row("link_soak", f"{name}: max touchdown", max(f.touchdown_m_s for f in fl), "m/s",
                        f"< {MAX_TOUCHDOWN_M_S}", max(f.touchdown_m_s for f in fl) < MAX_TOUCHDOWN_M_S))
        answered = min(f.stream_setpoints / f.stream_samples for f in fl if f.stream_samples) if fl else math.nan
        rows.append(Row("link_soak", f"{name}: samples answered (worst)", 100.0 * answered, "%", ">= 99",
                        answered >= 0.99))
    return rows


def _seed_range(text: str) -> tuple[int, ...]:
    """``"A-B"`` (inclusive) or ``"A,B,C"`` as seeds; argparse's type."""
    try:
        if "-" in text:
            lo, hi = (int(x) for x in text.split("-", 1))
            if hi < lo:
                raise ValueError
            return tuple(range(lo, hi + 1))
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must be A-B or A,B,C (integers), got {text!r}") from None


def run(quick: bool = False, *, seeds: tuple[int, ...] | None = None, case: str | None = None) -> list[Row]:
    """Entry point of ``bench.run``: fly the soak, write the per-flight JSON, return the summary rows.

    ``case`` keeps the cases whose name contains it; ``seeds`` replaces their seeds.
    """
    cases = tuple(c for c in CASES if case is None or case in c[0])
    if not cases:
        raise ValueError(f"no case matches {case!r}; cases: {', '.join(c[0] for c in CASES)}")
    flights = soak(quick, cases, seeds)
    detail = HERE / "results" / "link_soak_detail.json"
    detail.parent.mkdir(parents=True, exist_ok=True)
    detail.write_text(json.dumps({"quick": quick, "seeds": seeds, "case": case,
                                  "flights": [dict(asdict(f), ok=f.ok) for f in flights]}, indent=2))
    return _rows(flights)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_link_soak", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="2 seeds of the acceptance case, 1-2 of the others")
    parser.add_argument("--seeds", type=_seed_range, default=None,
                        help="seeds for every case instead of their own: A-B or A,B,C (fresh seeds for a measurement)")
    parser.add_argument("--case", default=None, help="only the cases whose name contains this text (e.g. jitter)")
    parser.add_argument("--json", type=Path, default=HERE / "results" / "link_soak.json", help="summary JSON path")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    try:
        rows = run(quick=args.quick, seeds=args.seeds, case=args.case)
    except ValueError as exc:
        parser.error(str(exc))
    print()
    print_table(rows)
    write_json(rows, args.json)
    return 0 if all(r.ok is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
