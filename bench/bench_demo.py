"""The whole ``companion demo`` (default settings, one seed) against its 60 s goal, and per flight.

The demo flies 9 lockstep flights (6 box runs and 3 no-box runs), each against its own stub
process over UDP, two at a time, plus the photo, the prediction and two learning-filter syntheses.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from bench.common import Row

__all__ = ["run"]


def run(quick: bool) -> list[Row]:
    from lab.demo import DemoSettings
    from lab.demo import run_demo

    repeats = 1 if quick else 3
    walls = []
    flights = 0
    for i in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            summary = run_demo(DemoSettings(out_dir=Path(tmp) / "demo"))
            walls.append(time.perf_counter() - t0)
            flights = len(summary["metrics"]["runs"]) + len(summary["metrics"]["nobox_runs"])
    med = statistics.median(walls)
    return [
        Row("demo", "companion demo wall time (median)", med, "s", "<= 60", med <= 60.0),
        Row("demo", "flights per demo", float(flights), "", ""),
        Row("demo", "wall time per flight (2 at a time)", med / max(flights, 1), "s", ""),
    ]
