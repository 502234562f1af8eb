"""``sitl-stub --replay`` pacing: a lockstep recording of a 21 s flight played at ``--speed 2``.

The recording is the replay bench's flight (the stub's stream mix at the control rate) with its
wall stamps 100 times faster than its vehicle time, as a lockstep flight records them. The
player paces by the vehicle time (``time_boot_ms``), so the playback should take 21 s / 2 =
10.5 s of wall time whatever the stamps say; measured from the player's start line to its exit,
and as the player's own summary reports it.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.bench_replay import write_flight_tlog
from bench.common import Row

NAME = "playback"
FLIGHT_S = 21.0
SPEED = 2.0


def _compress_stamps(path: Path, factor: float) -> None:
    """Rewrite the recording's wall stamps as a lockstep recording has them (``factor`` times faster)."""
    import struct

    from mavkit.tlog import TlogWriter, frame_records
    from pymavlink.dialects.v20 import ardupilotmega as mav

    data = path.read_bytes()
    stamp = struct.Struct(">Q")
    records = [(stamp.unpack_from(data, pos)[0], data[pos + 8:end])
               for pos, end, *_ in frame_records(data, [], mav.MAVLink(None))]
    t0 = records[0][0]
    with TlogWriter(path) as w:
        for us, raw in records:
            w.write(raw, t0 + int((us - t0) / factor))


def run(quick: bool) -> list[Row]:
    """Play the recording once through the command line; returns the rows."""
    from sitl_stub.launch import free_udp_port

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "lockstep.tlog"
        write_flight_tlog(path, FLIGHT_S)
        _compress_stamps(path, 100.0)
        proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--replay", str(path), "--speed", str(SPEED),
                                 "--bind", f"127.0.0.1:{free_udp_port()}",
                                 "--connect", f"udpout:127.0.0.1:{free_udp_port()}"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = proc.stderr.readline()
        t0 = time.monotonic()
        out, err = proc.communicate(timeout=120)
        wall = time.monotonic() - t0
    if "listening on" not in line or proc.returncode != 0:
        raise RuntimeError(f"playback failed: {line}{err}")
    m = re.search(r"in ([0-9.]+) s wall", out)
    reported = float(m.group(1)) if m else float("nan")
    want = (FLIGHT_S - 0.01) / SPEED  # the last sample is at 20.99 s
    return [
        Row(NAME, f"{FLIGHT_S:g} s lockstep flight at --speed {SPEED:g}: start line to exit", wall, "s",
            f"{want:.2f} +- 5 %", abs(wall / want - 1.0) <= 0.05),
        Row(NAME, "the player's own summary", reported, "s"),
    ]


if __name__ == "__main__":
    from bench.common import print_table

    print_table(run(quick=True))
