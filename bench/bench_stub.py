"""Bare SITL-stub simulator speed and memory (no sockets; the UDP figures are in bench_stub_udp).

Figures:

* bare real-time factor: simulated / wall seconds of :func:`sitl_stub.sim.run_bare_benchmark`
  (closed hover with attitude steps; 1 kHz physics, attitude loop, motors, estimator noise;
  one ``measure`` + ``set_attitude_target`` + ``step(0.01)`` per 10 ms, as in lockstep).
  Median of several runs; goal >= 60.
* physics-only real-time factor: one ``step`` call over many seconds (the compiled loop alone).
* cost of one control period and of one ``measure`` call (informational).
* memory: RSS of a fresh process after importing and stepping the simulator, minus a bare
  interpreter's; and the RSS added by 100 more ``Simulator`` instances (informational).
"""

from __future__ import annotations

import statistics
import subprocess
import sys

import psutil

from bench.common import Row, median_time_s
from sitl_stub.params import StubParams
from sitl_stub.sim import Simulator, run_bare_benchmark

BENCH = "stub"

_RSS_PROBE = (
    "import psutil, sys\n"
    "if sys.argv[1] == 'sim':\n"
    "    from sitl_stub.sim import Simulator\n"
    "    s = Simulator(None, 0); s.set_armed(True); s.step(0.1); s.measure(); s.truth()\n"
    "print(psutil.Process().memory_info().rss)\n"
)


def _probe_rss_bytes(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _RSS_PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


def run(quick: bool) -> list[Row]:
    """Measure the figures listed in the module docstring."""
    duration_s = 5.0 if quick else 20.0
    repeats = 3 if quick else 5
    rows: list[Row] = []

    results = [run_bare_benchmark(duration_s) for _ in range(repeats)]
    rtf = statistics.median(r["rtf"] for r in results)
    rows.append(Row(BENCH, f"bare real-time factor (median of {repeats} x {duration_s:g} s)", rtf, "x",
                    ">= 60", rtf >= 60.0))
    rows.append(Row(BENCH, "bare run stayed airborne (no crash)", float(not any(r["crashed"] for r in results)), "bool"))

    sim = Simulator(StubParams(), 0)
    sim.set_armed(True)
    sim.set_attitude_target((1.0, 0.0, 0.0, 0.0), 0.5)
    sim.place((0.0, 0.0, -1e6))
    chunk_s = 2.0 if quick else 10.0
    wall = median_time_s(lambda: sim.step(chunk_s), repeats=repeats)
    rows.append(Row(BENCH, "physics-only real-time factor (one step call)", chunk_s / wall, "x"))

    def period() -> None:
        sim.measure()
        sim.set_attitude_target((1.0, 0.0, 0.0, 0.0), 0.5)
        sim.step(0.01)

    n = 200
    t_period = median_time_s(lambda: [period() for _ in range(n)], repeats=repeats) / n
    rows.append(Row(BENCH, "one 10 ms control period (measure + setpoint + step)", t_period * 1e6, "us"))
    t_measure = median_time_s(lambda: [sim.measure() for _ in range(n)], repeats=repeats) / n
    rows.append(Row(BENCH, "one measure() call (repeated at one time: no noise draws)", t_measure * 1e6, "us"))

    base = _probe_rss_bytes("bare")
    with_sim = _probe_rss_bytes("sim")
    rows.append(Row(BENCH, "process RSS added by the simulator (imports + compiled kernels)",
                    (with_sim - base) / 2**20, "MB"))
    proc = psutil.Process()
    before = proc.memory_info().rss
    keep = [Simulator(StubParams(), i) for i in range(100)]
    for s in keep:
        s.step(0.01)
    after = proc.memory_info().rss
    rows.append(Row(BENCH, "RSS per additional Simulator instance", (after - before) / 100 / 1024, "kB"))
    del keep
    return rows
