"""A stall of the companion's event loop in the hover: the queued telemetry skipped or flown.

Real-time stub, ``cdob``, 0.5 kg box, seed 6. The flight's capture hook blocks the event loop for
the stall's length (as a slow import in the flight process once did), then flies on without a
plan. Each stall is flown with the lateness screen on (the default ``max_sample_lateness_s``,
0.1 s) and off (0), side by side. Judged from the companion's record (peak height error after
the grasp, thrust noise) and counted samples skipped. The goal, side by side: with the screen,
the stall leaves less thrust noise than without it. The peak error after a long stall is mostly
the climb on the held setpoint during the stall, which no companion can act on, and varies from
run to run (it is reported, not judged).

Usage::

    python -m bench.bench_loop_stall           # stalls 0, 0.3, 0.7 s
    python -m bench.bench_loop_stall --quick   # 0.7 s only
    python -m bench.run loop_stall
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from pathlib import Path

from bench.common import Row, print_table, write_json

BENCH = "loop_stall"
HERE = Path(__file__).resolve().parent


def _fly(stall_s: float, lateness_s: float) -> dict:
    from companion.control.pipeline import config_for_mode
    from companion.flight import FlightOptions
    from lab.udpflight import StubSettings, fly_against_stub

    async def capture():
        time.sleep(stall_s)  # blocking on purpose: the loop stalls
        return None

    options = FlightOptions(mode="cdob", pipeline=config_for_mode("cdob"), max_sample_lateness_s=lateness_s)
    r = asyncio.run(fly_against_stub(options, StubSettings(lockstep=False, seed=6, payload_mass_kg=0.5),
                                     capture=capture))[0]
    return {"ok": r.phase == "done" and not r.crashed, "peak_mm": 1000.0 * r.metrics["peak_err_grasp_m"],
            "noise_pct": r.metrics["thrust_noise_pct"], "skipped": r.stats["late_samples_skipped"]}


def run(quick: bool = False) -> list[Row]:
    """Entry point of ``bench.run``."""
    rows = []
    for stall_s in ((0.7,) if quick else (0.0, 0.3, 0.7)):
        on, off = _fly(stall_s, 0.1), _fly(stall_s, 0.0)
        name = f"stall {stall_s:.1f} s"
        rows.append(Row(BENCH, f"{name}: peak error after grasp, screen on", on["peak_mm"], "mm"))
        rows.append(Row(BENCH, "  (screen off)", off["peak_mm"], "mm"))
        rows.append(Row(BENCH, f"{name}: thrust noise, screen on", on["noise_pct"], "%"))
        rows.append(Row(BENCH, "  (screen off)", off["noise_pct"], "%"))
        ratio = on["noise_pct"] / off["noise_pct"]
        rows.append(Row(BENCH, f"{name}: thrust noise on / off", ratio, "x", "<= 1" if stall_s else "",
                        ratio <= 1.0 if stall_s else None))
        rows.append(Row(BENCH, f"{name}: samples skipped (screen on)", on["skipped"], ""))
        both = on["ok"] and off["ok"]
        rows.append(Row(BENCH, f"{name}: both delivered, no crash", float(both), "", "1", both))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_loop_stall", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="the 0.7 s stall only")
    parser.add_argument("--json", type=Path, default=HERE / "results" / f"{BENCH}.json", help="JSON path")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    rows = run(quick=args.quick)
    print_table(rows)
    write_json(rows, args.json)
    return 0 if all(r.ok is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
