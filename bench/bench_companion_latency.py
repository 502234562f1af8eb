"""Telemetry-to-setpoint latency of ``Px4Session`` against the real-time SITL stub, and the companion's RSS.

For every LOCAL_POSITION_NED the stub streams at 100 Hz, a trivial control law answers with a
level hover SET_ATTITUDE_TARGET. Latency is ``perf_counter_ns()`` right after the setpoint's
``sendto`` returned, minus ``MavlinkTransport.last_rx_ns`` (taken when the datagram was read,
before decoding): decoding, the session's dispatch, the control law, encoding and the send.
Two ways of consuming telemetry are measured side by side in one run:

* ``callback``: :meth:`Px4Session.add_telemetry_callback` (inside the read handler);
* ``iterator``: a task iterating :meth:`Px4Session.telemetry` (one more event-loop hop);
* ``callback, SCHED_FIFO``: the callback path with this process at real-time priority (as a
  companion's control process should run), when the OS permits it.

The figures start when this process reads the datagram: the kernel's wake-up delay before the
read is not included. For that, the stub's own tlog gives the round trip seen by the vehicle
(LOCAL_POSITION_NED written -> the setpoint carrying its ``time_boot_ms`` decoded, wall clock),
which also includes both kernels' delivery and the stub's own read delay (information only).

Usage: ``python -m bench.run companion_latency [--quick]``.
"""

from __future__ import annotations

import asyncio
import logging
import tempfile
import time
from pathlib import Path

import psutil

from bench.common import Row, percentile
from companion.mavlink.transport import set_realtime_priority

BENCH = "companion_latency"
_LEVEL_Q = (1.0, 0.0, 0.0, 0.0)
_WARMUP_SAMPLES = 50
_GOAL_P99_MS = 2.0

_LOG = logging.getLogger(__name__)


async def _measure(phase_s: float, stub_tlog: Path) -> dict[str, list[float] | float]:
    from pymavlink.dialects.v20 import common as ml

    from companion.mavlink.session import Px4Session, SessionConfig
    from sitl_stub.launch import StubProcess, free_udp_port

    bind, peer = free_udp_port(), free_udp_port()
    stub_args = ["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--seed", "1",
                 "--tlog", str(stub_tlog)]
    results: dict[str, list[float] | float] = {}
    windows: dict[str, tuple[float, float]] = {}  # phase -> wall-clock span, to sort the stub's records
    async with StubProcess(stub_args):
        async with Px4Session(SessionConfig(url=f"udpin:127.0.0.1:{peer}")) as s:
            await s.wait_ready(30.0)
            await s.set_message_interval(ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100.0)
            await s.set_message_interval(ml.MAVLINK_MSG_ID_ATTITUDE, 100.0)
            transport = s.transport
            perf_ns = time.perf_counter_ns
            latencies: list[float] = []

            def control(sample) -> None:
                s.send_attitude_target(sample.time_boot_ms, _LEVEL_Q, 0.5)
                latencies.append((perf_ns() - transport.last_rx_ns) * 1e-6)

            s.add_telemetry_callback(control)
            await s.arm()
            await asyncio.sleep(0.3)
            await s.start_offboard()
            await asyncio.sleep(0.5)  # warm-up
            latencies.clear()
            t0, w0 = time.monotonic(), time.time()
            await asyncio.sleep(phase_s)
            rate_hz = len(latencies) / (time.monotonic() - t0)
            results["callback"] = latencies
            windows["callback"] = (w0, time.time())
            if set_realtime_priority(True):
                latencies = []
                w0 = time.time()
                await asyncio.sleep(phase_s)
                set_realtime_priority(False)
                results["callback, SCHED_FIFO"] = latencies
                windows["callback, SCHED_FIFO"] = (w0, time.time())
            s.remove_telemetry_callback(control)

            iterator_ms: list[float] = []
            deadline = time.monotonic() + phase_s
            w0 = time.time()
            async for sample in s.telemetry():
                s.send_attitude_target(sample.time_boot_ms, _LEVEL_Q, 0.5)
                iterator_ms.append((perf_ns() - transport.last_rx_ns) * 1e-6)
                if time.monotonic() > deadline:
                    break
            windows["iterator"] = (w0, time.time())
            results["iterator"] = iterator_ms[_WARMUP_SAMPLES:]
            results["rate_hz"] = rate_hz
            results["rss_mb"] = psutil.Process().memory_info().rss / 2**20
            results["dropped"] = float(s.stats.setpoints_dropped + s.stats.setpoints_rejected)
            results["failsafes"] = float(s.stats.failsafes + s.stats.link_losses)
    for phase, rtt in _stub_round_trips(stub_tlog, windows).items():
        results[f"stub round trip, {phase}"] = rtt
    return results


def _stub_round_trips(tlog: Path, windows: dict[str, tuple[float, float]]) -> dict[str, list[float]]:
    """From the stub's tlog: LOCAL_POSITION_NED sent -> the setpoint with its time_boot_ms received (ms)."""
    from pymavlink import mavutil

    sent: dict[int, float] = {}
    out: dict[str, list[float]] = {phase: [] for phase in windows}
    log = mavutil.mavlink_connection(str(tlog))
    while (m := log.recv_match(type=["LOCAL_POSITION_NED", "SET_ATTITUDE_TARGET"])) is not None:
        if m.get_type() == "LOCAL_POSITION_NED":
            sent.setdefault(m.time_boot_ms, m._timestamp)
            continue
        t_tx = sent.pop(m.time_boot_ms, None)
        if t_tx is None:
            continue
        for phase, (w0, w1) in windows.items():
            if w0 <= t_tx <= w1:
                out[phase].append((m._timestamp - t_tx) * 1e3)
    return out


def run(quick: bool) -> list[Row]:
    """Measure (3 phases of 3 s when ``quick``, of 15 s otherwise, plus the stub's start-up)."""
    with tempfile.TemporaryDirectory(prefix="bench-companion-") as tmp:
        got = asyncio.run(_measure(3.0 if quick else 15.0, Path(tmp) / "stub.tlog"))
    rows: list[Row] = []
    for path in ("callback", "iterator", "callback, SCHED_FIFO"):
        if path not in got:
            _LOG.warning("SCHED_FIFO not permitted here: real-time priority phase skipped")
            continue
        values = got[path]
        assert isinstance(values, list)
        p50, p99 = percentile(values, 50), percentile(values, 99)
        rows.append(Row(BENCH, f"telemetry->setpoint median ({path})", p50, "ms"))
        rows.append(Row(BENCH, f"telemetry->setpoint p99 ({path})", p99, "ms", f"<= {_GOAL_P99_MS:g}",
                        bool(p99 <= _GOAL_P99_MS)))
        rows.append(Row(BENCH, f"telemetry->setpoint max ({path})", max(values, default=float("nan")), "ms"))
        rows.append(Row(BENCH, f"samples ({path})", float(len(values)), "n"))
    for phase in ("callback", "iterator", "callback, SCHED_FIFO"):
        rtt = got.get(f"stub round trip, {phase}")
        if isinstance(rtt, list) and rtt:
            rows.append(Row(BENCH, f"stub-side round trip median ({phase})", percentile(rtt, 50), "ms"))
            rows.append(Row(BENCH, f"stub-side round trip p99 ({phase})", percentile(rtt, 99), "ms"))
    rows.append(Row(BENCH, "setpoint rate (callback)", float(got["rate_hz"]), "Hz", ">= 90",
                    bool(float(got["rate_hz"]) >= 90.0)))
    rows.append(Row(BENCH, "setpoints dropped or rejected", float(got["dropped"]), "n", "== 0",
                    got["dropped"] == 0))
    rows.append(Row(BENCH, "failsafes + link losses during run", float(got["failsafes"]), "n", "== 0",
                    got["failsafes"] == 0))
    rows.append(Row(BENCH, "companion RSS", float(got["rss_mb"]), "MB"))
    return rows


if __name__ == "__main__":
    from bench.common import print_table

    print_table(run(quick=True))
