"""What MAVLink 2 signing costs on the telemetry-to-setpoint path of ``Px4Session``.

Two real-time SITL stubs run at once, each with its own ``Px4Session`` in this one event loop:
one link unsigned, the other signed on both ends with the same key. Each session answers every
LOCAL_POSITION_NED (100 Hz) with a level hover SET_ATTITUDE_TARGET from a telemetry callback,
and the latency is measured exactly as in :mod:`bench.bench_companion_latency` (from
``MavlinkTransport.last_rx_ns``, taken when the datagram was read, to right after the
setpoint's ``sendto``): decoding with the signature check, dispatch, the control law, packing
with the signature, and the send. Both links share the same window, machine and load, so the
difference of their percentiles is the cost of signing (goal: p99 difference <= 0.1 ms).

An in-process figure isolates the codec: one SET_ATTITUDE_TARGET packed (and parsed back)
without and with signing, median over many repetitions (information only).

Usage: ``python -m bench.run signing [--quick]``.
"""

from __future__ import annotations

import asyncio
import contextlib
import tempfile
import time
from pathlib import Path

from bench.common import Row, median_time_s, percentile

BENCH = "signing"
_LEVEL_Q = (1.0, 0.0, 0.0, 0.0)
_GOAL_P99_DIFF_MS = 0.1
_LINKS = ("unsigned", "signed")


async def _measure(phase_s: float, key_file: Path, key: bytes) -> dict[str, list[float] | float]:
    from pymavlink.dialects.v20 import common as ml

    from companion.mavlink.session import Px4Session, SessionConfig
    from sitl_stub.launch import StubProcess, free_udp_port

    results: dict[str, list[float] | float] = {}
    async with contextlib.AsyncExitStack() as stack:
        sessions = {}
        for link in _LINKS:
            bind, peer = free_udp_port(), free_udp_port()
            args = ["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--seed", "1"]
            if link == "signed":
                args += ["--signing-key", str(key_file)]
            await stack.enter_async_context(StubProcess(args))
            cfg = SessionConfig(url=f"udpin:127.0.0.1:{peer}", signing_key=key if link == "signed" else b"")
            sessions[link] = await stack.enter_async_context(Px4Session(cfg))
        latencies: dict[str, list[float]] = {link: [] for link in _LINKS}
        perf_ns = time.perf_counter_ns
        for link, s in sessions.items():
            await s.wait_ready(30.0)
            await s.set_message_interval(ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100.0)
            await s.set_message_interval(ml.MAVLINK_MSG_ID_ATTITUDE, 100.0)

            def control(sample, s=s, out=latencies[link]) -> None:
                s.send_attitude_target(sample.time_boot_ms, _LEVEL_Q, 0.5)
                out.append((perf_ns() - s.transport.last_rx_ns) * 1e-6)

            s.add_telemetry_callback(control)
        for s in sessions.values():
            await s.arm()
        await asyncio.sleep(0.3)
        for s in sessions.values():
            await s.start_offboard()
        await asyncio.sleep(0.5)  # warm-up
        for out in latencies.values():
            out.clear()
        await asyncio.sleep(phase_s)
        for link, s in sessions.items():
            results[link] = list(latencies[link])
            st = s.stats
            results[f"dropped {link}"] = float(st.setpoints_dropped + st.setpoints_rejected)
            results[f"failsafes {link}"] = float(st.failsafes + st.link_losses)
            results[f"unsigned dropped {link}"] = float(st.rx_unsigned_dropped)
    return results


def _codec_costs_s(key: bytes) -> dict[str, float]:
    """Median time to pack + parse one SET_ATTITUDE_TARGET, unsigned and signed."""
    from pymavlink.dialects.v20 import common as ml

    from mavkit.signing import setup_signing

    out: dict[str, float] = {}
    for link in _LINKS:
        tx, rx = ml.MAVLink(None, 255, 190), ml.MAVLink(None, 1, 1)
        if link == "signed":
            setup_signing(tx, key, 0)
            setup_signing(rx, key, 0)
        msg = ml.MAVLink_set_attitude_target_message(1, 1, 1, 0b00000111, list(_LEVEL_Q), 0, 0, 0, 0.5)

        def once(tx=tx, rx=rx, msg=msg) -> None:
            for _ in range(200):
                parsed = rx.parse_char(msg.pack(tx, force_mavlink1=False))
                assert parsed is not None and parsed.get_type() == "SET_ATTITUDE_TARGET"

        out[link] = median_time_s(once, repeats=7) / 200
    return out


def run(quick: bool) -> list[Row]:
    """Measure one shared window of 5 s when ``quick``, of 30 s otherwise (plus the stubs' start-up)."""
    from mavkit.signing import read_key_file, write_key_file

    with tempfile.TemporaryDirectory(prefix="bench-signing-") as tmp:
        key_file = write_key_file(Path(tmp) / "link.key")
        key = read_key_file(key_file)
        got = asyncio.run(_measure(5.0 if quick else 30.0, key_file, key))
    rows: list[Row] = []
    p99: dict[str, float] = {}
    for link in _LINKS:
        values = got[link]
        assert isinstance(values, list)
        p99[link] = percentile(values, 99)
        rows.append(Row(BENCH, f"telemetry->setpoint median ({link})", percentile(values, 50), "ms"))
        rows.append(Row(BENCH, f"telemetry->setpoint p99 ({link})", p99[link], "ms"))
        rows.append(Row(BENCH, f"samples ({link})", float(len(values)), "n"))
    median_diff = percentile(got["signed"], 50) - percentile(got["unsigned"], 50)  # type: ignore[arg-type]
    rows.append(Row(BENCH, "signing cost, median (signed - unsigned)", median_diff, "ms"))
    diff = p99["signed"] - p99["unsigned"]
    rows.append(Row(BENCH, "signing cost, p99 (signed - unsigned)", diff, "ms", f"<= {_GOAL_P99_DIFF_MS:g}",
                    bool(diff <= _GOAL_P99_DIFF_MS)))
    for link in _LINKS:
        bad = got[f"dropped {link}"] + got[f"failsafes {link}"] + got[f"unsigned dropped {link}"]
        rows.append(Row(BENCH, f"drops + failsafes ({link})", float(bad), "n", "== 0", bad == 0))
    codec = _codec_costs_s(key)
    for link in _LINKS:
        rows.append(Row(BENCH, f"pack + parse one setpoint in-process ({link})", codec[link] * 1e6, "us"))
    return rows


if __name__ == "__main__":
    from bench.common import print_table

    print_table(run(quick=True))
