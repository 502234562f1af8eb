"""Telemetry-to-setpoint latency of a whole ``companion fly --dob idob`` flight, with one core busy.

A real-time stub and ``companion fly --dob idob --image docs/demo/box.png`` run as two processes,
while a third process keeps one of the two cores busy. During the flight's plan-ready phase the
companion's planner process decodes the photo, runs the CNN and the LSTM and synthesises and
certifies the learning filter: this is the load the control loop must not feel.

Latency is read from the companion's own ``flight.tlog`` (every packet stamped with the wall clock
as it is read or sent): for each SET_ATTITUDE_TARGET, its stamp minus the stamp of the newest
LOCAL_POSITION_NED read before it. The figures are given over the whole offboard flight and over
the plan-ready phase alone (its vehicle-time window taken from ``signals.csv``, mapped to the
wall clock through the telemetry's ``time_boot_ms``). They start when the companion read the
datagram: the kernel's wake-up delay is not included.

Usage: ``python -m bench.run flight_latency [--quick]``.
"""

from __future__ import annotations

import csv
import logging
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.common import Row, percentile

BENCH = "flight_latency"
_GOAL_P99_MS = 2.0
_MAX_PAIR_MS = 20.0  # a setpoint later than this after telemetry answers a later sample (or none)
REPO = Path(__file__).resolve().parents[1]

_LOG = logging.getLogger(__name__)


def _latencies(tlog: Path) -> list[tuple[int, float]]:
    """``(time_boot_ms of the answered telemetry, latency_ms)`` per setpoint."""
    from companion.replay.latency import setpoint_timing

    timing = setpoint_timing(tlog)
    keep = timing.response_ms <= _MAX_PAIR_MS
    return list(zip(timing.time_boot_ms[keep].tolist(), timing.response_ms[keep].tolist()))


def _phase_window_ms(signals: Path, phase: str) -> tuple[float, float] | None:
    with signals.open() as fh:
        t = [float(r["time_s"]) for r in csv.DictReader(fh) if r["phase"] == phase]
    return (min(t) * 1000.0, max(t) * 1000.0) if t else None


def run(quick: bool) -> list[Row]:
    from sitl_stub.launch import free_udp_port

    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fly"
        port = free_udp_port()
        stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--seed", "1", "--bind",
                                 f"127.0.0.1:{free_udp_port()}", "--connect", f"udpout:127.0.0.1:{port}"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            fly = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--connect",
                                  f"udpin://127.0.0.1:{port}", "--dob", "idob", "--image",
                                  str(REPO / "docs" / "demo" / "box.png"), "--out", str(out), "--no-figures"],
                                 cwd=REPO, capture_output=True, text=True, timeout=300)
        finally:
            busy.kill()
            stub.terminate()
            stub.wait(10)
        if not (out / "flight.tlog").exists():
            _LOG.error("companion fly wrote no tlog (exit %s): %s", fly.returncode, fly.stderr[-500:])
            return [Row(BENCH, "flight completed", 0.0, "bool", "1", False)]
        pairs = _latencies(out / "flight.tlog")
        window = _phase_window_ms(out / "signals.csv", "plan_ready")
    everything = [lat for _, lat in pairs]
    planning = [lat for t, lat in pairs if window is not None and window[0] <= t <= window[1]]
    for name, lat in (("whole flight", everything), ("plan-ready phase (planner busy)", planning)):
        if not lat:
            rows.append(Row(BENCH, f"{name}: setpoints", 0.0, "", "> 0", False))
            continue
        p99 = percentile(lat, 99)
        rows += [Row(BENCH, f"{name}: setpoints", float(len(lat)), ""),
                 Row(BENCH, f"{name}: latency median", percentile(lat, 50), "ms"),
                 Row(BENCH, f"{name}: latency p99", p99, "ms", f"<= {_GOAL_P99_MS:g}", p99 <= _GOAL_P99_MS)]
    rows.append(Row(BENCH, "companion fly exit code", float(fly.returncode), "", "0", fly.returncode == 0))
    return rows
