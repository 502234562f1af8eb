"""Replay throughput against a bare pymavlink ``recv_match`` loop over the same ``.tlog``.

The file is a companion flight's worth of traffic with the stub's stream mix at the control
rate (per second: ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED and the companion's
SET_ATTITUDE_TARGET at 100 Hz, GLOBAL_POSITION_INT 50 Hz, TIMESYNC and ATTITUDE_TARGET 10 Hz,
SYS_STATUS and EXTENDED_SYS_STATE 5 Hz, HEARTBEAT both ways 1 Hz), armed and in the air for
all but the first and last second, with a box grabbed half way.

``replay`` is the whole of :func:`companion.replay.run.replay_log` (read, segments, the DOB and
the HTE over every control step, smoothing), without writing files. Both loops run side by
side in one process; figures are medians of repeated runs.
"""

from __future__ import annotations

import math
import statistics
import tempfile
from pathlib import Path

from bench.common import Row, median_time_s

NAME = "replay"


def write_flight_tlog(path: Path, duration_s: float) -> int:
    """Write the benchmark flight; returns the number of messages."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from mavkit.tlog import TlogWriter

    veh = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    comp = mav.MAVLink(None, srcSystem=1, srcComponent=195)
    t0_us = 1_765_000_000_000_000
    steps = int(duration_s * 100)
    count = 0
    with TlogWriter(path) as w:
        def put(codec, msg, stamp):
            nonlocal count
            w.write(msg.pack(codec), stamp)
            count += 1

        for k in range(steps):
            t = k / 100.0
            ms = k * 10
            stamp = t0_us + ms * 1000
            air = 1.0 <= t < duration_s - 1.0
            box = t >= duration_s / 2
            z = -1.0 - 0.01 * math.sin(2.0 * t) if air else 0.0
            thrust = (0.5 * (1.7 / 1.2 if box else 1.0)) if air else 0.05
            if k % 100 == 0:
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if 0.5 <= t else 0)
                put(veh, veh.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, 6 << 16, 4), stamp)
                put(comp, comp.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4),
                    stamp)
            if k % 20 == 0:
                put(veh, veh.extended_sys_state_encode(0, 2 if air else 1), stamp)
                put(veh, veh.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0), stamp)
            if k % 10 == 0:
                put(veh, veh.timesync_encode(0, stamp * 1000), stamp)
                put(veh, veh.attitude_target_encode(ms, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, thrust), stamp)
            if k % 2 == 0:
                put(veh, veh.global_position_int_encode(ms, 473977420, 85455940, 488000, int(-z * 1000), 0, 0, 0, 0),
                    stamp)
            put(veh, veh.attitude_encode(ms, 0.001, -0.002, 1.57, 0.0, 0.0, 0.0), stamp)
            put(veh, veh.attitude_quaternion_encode(ms, 0.7071, 0.0, 0.0, 0.7071, 0.0, 0.0, 0.0, [0, 0, 0, 0]), stamp)
            put(veh, veh.local_position_ned_encode(ms, 1.0, 1.0, z, 0.0, 0.0, 0.0), stamp + 100)
            put(comp, comp.set_attitude_target_encode(ms, 1, 1, 7, [0.7071, 0.0, 0.0, 0.7071], 0, 0, 0, thrust),
                stamp + 300)
    return count


def _bare(path: Path) -> int:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path))
    n = 0
    while conn.recv_match() is not None:
        n += 1
    conn.close()
    return n


def run(quick: bool) -> list[Row]:
    """Measure; returns the rows."""
    from companion.replay.run import replay_log

    duration_s = 20.0 if quick else 60.0
    repeats = 3 if quick else 7
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "flight.tlog"
        total = write_flight_tlog(path, duration_s)
        bare_n = _bare(path)
        result = replay_log(path)
        replay_n = result.log.total_messages
        if bare_n != total or replay_n != total:
            raise RuntimeError(f"message counts differ: written {total}, recv_match {bare_n}, replay {replay_n}")
        # interleaved, so that both see the same machine load
        bare_times, replay_times = [], []
        for _ in range(repeats):
            bare_times.append(median_time_s(lambda: _bare(path), repeats=1, warmup=0))
            replay_times.append(median_time_s(lambda: replay_log(path), repeats=1, warmup=0))
        t_bare, t_replay = statistics.median(bare_times), statistics.median(replay_times)
    bare_rate = total / t_bare
    replay_rate = total / t_replay
    ratio = replay_rate / bare_rate
    steps = sum(len(tr.t_s) for tr in result.traces.get("cdob", []))
    return [
        Row(NAME, "messages in the file", float(total), "msg"),
        Row(NAME, "control steps estimated", float(steps), "steps"),
        Row(NAME, "bare pymavlink recv_match", bare_rate, "msg/s"),
        Row(NAME, "replay (read + cdob + hte)", replay_rate, "msg/s", ">= 20000", replay_rate >= 20000.0),
        Row(NAME, "replay / bare recv_match", ratio, "x", ">= 0.8", ratio >= 0.8),
    ]


if __name__ == "__main__":
    from bench.common import print_table

    print_table(run(quick=True))
