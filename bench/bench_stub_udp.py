"""The stub over real UDP in lockstep: a scripted 20 s closed-loop flight, wall time and memory.

A pymavlink client (:class:`sitl_stub.launch.LockstepDriver`) drives a ``sitl-stub --lockstep``
process at 100 Hz: each period it reads LOCAL_POSITION_NED, computes thrust with a simple
altitude PD(+I) to 1 m, and sends SET_ATTITUDE_TARGET, which advances the stub 10 ms. The box is
grabbed at 5 s and released at 15 s. Figures:

* wall time of the 20 s flight (goal <= 1 s), median over runs, with PX4's default streams and
  with the client trimming the streams it does not use (MAVLink SET_MESSAGE_INTERVAL -1);
* median and 99th percentile of one period's round trip (setpoint out, telemetry back), and
  2000 x the median: what the flight costs without scheduling stalls (the machine is shared;
  its load average is reported alongside);
* stub process RSS at the end of the flight (goal < 150 MB);
* altitude error at the end (checks the flight was real).
"""

from __future__ import annotations

import os
import statistics
import time

import psutil
from pymavlink.dialects.v20 import common as mav

from bench.common import Row, percentile
from sitl_stub.launch import LockstepDriver, StubProcess, free_udp_port

BENCH = "stub_udp"
_UNUSED = (mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
           mav.MAVLINK_MSG_ID_ATTITUDE_TARGET, mav.MAVLINK_MSG_ID_TIMESYNC)


def _flight(duration_s: float, trim_streams: bool) -> dict:
    bind, peer = free_udp_port(), free_udp_port()
    args = ["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--lockstep",
            "--lockstep-idle-s", "5", "--seed", "1"]
    with StubProcess(args) as stub:
        d = LockstepDriver(peer)
        try:
            if trim_streams:
                for msg_id in _UNUSED:
                    d.set_interval(msg_id, -1)
            for _ in range(10):
                d.step(thrust=0.0)
            assert d.command(176, 29, 6, 0) == mav.MAV_RESULT_ACCEPTED
            assert d.command(400, 1) == mav.MAV_RESULT_ACCEPTED
            n = int(round(duration_s / 0.01))
            lp = d.latest["LOCAL_POSITION_NED"]
            integral = 0.0
            rtt = []
            t0 = time.perf_counter()
            for k in range(n):
                if k == int(n * 0.25):
                    d.command(211, 1, 1)
                elif k == int(n * 0.75):
                    d.command(211, 1, 0)
                err = lp.z + 1.0
                integral += 0.01 * err
                thrust = min(1.0, max(0.0, 0.5 + 0.25 * err + 0.2 * lp.vz + 0.25 * integral))
                ts = time.perf_counter()
                lp = d.step(thrust=thrust)
                rtt.append(time.perf_counter() - ts)
            wall = time.perf_counter() - t0
            rss = psutil.Process(stub.pid).memory_info().rss
        finally:
            d.close()
    return {"wall_s": wall, "rtt_s": rtt, "rss_mb": rss / 2**20, "alt_err_m": abs(-lp.z - 1.0)}


def run(quick: bool) -> list[Row]:
    """Measure the figures listed in the module docstring."""
    duration_s = 5.0 if quick else 20.0
    repeats = 1 if quick else 3
    scale = 20.0 / duration_s
    rows: list[Row] = []
    for trim in (False, True):
        label = "client-trimmed streams" if trim else "PX4 default streams"
        runs = [_flight(duration_s, trim) for _ in range(repeats)]
        wall20 = statistics.median(r["wall_s"] for r in runs) * scale
        rtts = [x for r in runs for x in r["rtt_s"]]
        rows.append(Row(BENCH, f"wall time of a 20 s lockstep flight ({label}, median of {repeats})",
                        wall20, "s", "<= 1.0", wall20 <= 1.0))
        rows.append(Row(BENCH, f"period round trip median ({label})", statistics.median(rtts) * 1e6, "us"))
        rows.append(Row(BENCH, f"20 s flight at the median round trip ({label})", statistics.median(rtts) * 2000, "s"))
        rows.append(Row(BENCH, f"period round trip p99 ({label})", percentile(rtts, 99) * 1e6, "us"))
        rss = max(r["rss_mb"] for r in runs)
        rows.append(Row(BENCH, f"stub RSS after the flight ({label})", rss, "MB", "< 150", rss < 150.0))
        rows.append(Row(BENCH, f"final altitude error ({label})", max(r["alt_err_m"] for r in runs), "m"))
    rows.append(Row(BENCH, "1-minute load average during the runs", os.getloadavg()[0], "procs"))
    return rows


if __name__ == "__main__":
    from bench.common import print_table

    print_table(run(quick=False))
