"""A signed real-time mission under unsigned hostile traffic, judged from the stub's truth.

A separate pymavlink process plays the attacker while the box is carried: forced disarms,
DO_SET_MODE (AUTO.LAND) and PARAM_SET at the stub's port, spoofed HEARTBEAT / LOCAL_POSITION_NED /
ATTITUDE "from system 1" at the companion's port, all unsigned. From its own socket (a
stranger) they must be dropped by the peer lock; with a forged UDP source port (the partner's
own address, sent through a raw IP_HDRINCL socket, which needs root / CAP_NET_RAW) they pass the
peer lock and must be dropped by the signature check. Both ends count what they dropped.
"""

from __future__ import annotations

import asyncio
import csv
import json
import logging
import signal
import sys
from pathlib import Path

import pytest

from companion.control.pipeline import config_for_mode
from companion.flight import FlightOptions, fly, write_flight_outputs
from lab.udpflight import StubSettings
from mavkit.signing import read_key_file, write_key_file
from sitl_stub.launch import StubProcess, free_udp_port
from test_hostile import _stub_stats

BOX_KG = 0.5
#: Requirement: once in the air, the vehicle never sinks below this height (truth, m).
MIN_AIRBORNE_ALT_M = 0.8

#: The attacker: ``python -c HOSTILE stub_port companion_port start_s stop_s``; prints its counts
#: as JSON. Sends ~20 bursts/s from ``start_s`` to ``stop_s`` (seconds after its own start).
HOSTILE = r'''
import json, socket, struct, sys, time
from pymavlink.dialects.v20 import common as ml

stub_port, companion_port, start_s, stop_s = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
gcs, fc = ml.MAVLink(None, 255, 190), ml.MAVLink(None, 1, 1)

def packets_for_stub():
    return [ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
            ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6, 0, 0, 0, 0),
            ml.MAVLink_param_set_message(1, 1, b"MPC_THR_HOVER", 0.05, ml.MAV_PARAM_TYPE_REAL32)]

def packets_for_companion(t_ms):
    return [ml.MAVLink_heartbeat_message(2, ml.MAV_AUTOPILOT_PX4, 0, 1 << 16, 3, 3),
            ml.MAVLink_local_position_ned_message(t_ms, 0.0, 0.0, -9.0, 0.0, 0.0, 3.0),
            ml.MAVLink_attitude_message(t_ms, 1.2, -1.2, 0.0, 0.0, 0.0, 0.0)]

def pack(codec, msg):
    buf = bytes(msg.pack(codec))
    codec.seq = (codec.seq + 1) & 0xFF
    return buf

lo = socket.inet_aton("127.0.0.1")
try:
    raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)  # implies IP_HDRINCL
except OSError:
    raw = None

def forge(src_port, dst_port, payload):
    n = 8 + len(payload)
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + n, 0, 0x4000, 64, socket.IPPROTO_UDP, 0, lo, lo)
    raw.sendto(ip + struct.pack("!HHHH", src_port, dst_port, n, 0) + payload, ("127.0.0.1", 0))

counts = {"raw_permitted": raw is not None, "stranger_to_stub": 0, "stranger_to_companion": 0,
          "forged_to_stub": 0, "forged_to_companion": 0}
stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0 = time.monotonic()
time.sleep(start_s)
t_ms = 1
while time.monotonic() - t0 < stop_s:
    t_ms += 50
    for msg in packets_for_stub():
        buf = pack(gcs, msg)
        stranger.sendto(buf, ("127.0.0.1", stub_port)); counts["stranger_to_stub"] += 1
        if raw is not None:
            forge(companion_port, stub_port, buf); counts["forged_to_stub"] += 1
    for msg in packets_for_companion(t_ms):
        buf = pack(fc, msg)
        stranger.sendto(buf, ("127.0.0.1", companion_port)); counts["stranger_to_companion"] += 1
        if raw is not None:
            forge(stub_port, companion_port, buf); counts["forged_to_companion"] += 1
    time.sleep(0.05)
print(json.dumps(counts))
'''


def _airborne_alt_m(truth_csv: Path) -> tuple[bool, float, float, float]:
    """The truth's crash flag, and its heights (m) from the first to the last sample at or above the threshold.

    Returns (crashed, lowest over the stretch, lowest away from its first and last second, highest): a
    dip below the threshold anywhere inside the stretch makes the first one fall below it; the
    second says how deep the carry's dip really went (the stretch's ends sit on the threshold).
    """
    rows = [r for r in csv.DictReader(truth_csv.open()) if None not in r.values() and r["crashed"] in ("0", "1")]
    t_s = [float(r["t_s"]) for r in rows]
    alt = [-float(r["pos_d_m"]) for r in rows]
    above = [i for i, a in enumerate(alt) if a >= MIN_AIRBORNE_ALT_M]
    crashed = any(r["crashed"] == "1" for r in rows)
    if not above:
        return crashed, 0.0, 0.0, max(alt, default=0.0)
    first, last = above[0], above[-1]
    inner = [a for t, a in zip(t_s[first:last + 1], alt[first:last + 1]) if t_s[first] + 1.0 <= t <= t_s[last] - 1.0]
    return crashed, min(alt[first:last + 1]), min(inner, default=float("nan")), max(alt)


# a real-time soak: test_hostile.py flies the signed mission and the unsigned drops in the default run
@pytest.mark.soak
async def test_signed_mission_survives_unsigned_hostile_traffic(tmp_path):
    # GIVEN a signed real-time stub and a signed companion flying the cdob mission with a 0.5 kg box
    key_file = write_key_file(tmp_path / "link.key")
    key = read_key_file(key_file)
    stub_port, companion_port = free_udp_port(), free_udp_port()
    truth = tmp_path / "truth.csv"
    stub = StubSettings(lockstep=False, seed=3, payload_mass_kg=BOX_KG, extra_args=("--signing-key", str(key_file)))
    options = FlightOptions(mode="cdob", pipeline=config_for_mode("cdob"), signing_key=key,
                            connect_url=f"udpin:127.0.0.1:{companion_port}", wall_timeout_s=120.0)
    proc = StubProcess(stub.args(stub_port, companion_port) + ["--truth-csv", str(truth)]).start()
    # AND an attacker process that, from 4 s to 22 s after the start (hover, grasp, carry,
    # release), sends unsigned forced disarms, mode and parameter changes, and spoofed telemetry
    attacker = await asyncio.create_subprocess_exec(
        sys.executable, "-c", HOSTILE, str(stub_port), str(companion_port), "4", "22",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        # WHEN the mission is flown
        result = await fly(options)
        out, err = await asyncio.wait_for(attacker.communicate(), timeout=60.0)
    finally:
        if attacker.returncode is None:
            attacker.kill()
            await attacker.wait()
        code = proc.stop()
        log = proc.stderr_text()  # after the stop: the counters are logged at exit
        proc.cleanup()
    assert attacker.returncode == 0, err.decode()
    sent = json.loads(out.decode())
    write_flight_outputs(result, tmp_path / "out", figures=False)
    events = json.loads((tmp_path / "out" / "events.json").read_text())
    stub_stats = _stub_stats(log)
    crashed, lowest_m, inner_lowest_m, highest_m = _airborne_alt_m(truth)
    # THEN no crash, never below 0.8 m once airborne, the mission done, both processes exit 0
    assert result.phase == "done" and result.exit_code == 0, (result.phase, result.reason)
    assert code in (0, None, -signal.SIGTERM), f"stub exited with {code}: {log[-2000:]}"
    assert not crashed and not result.crashed
    assert highest_m > MIN_AIRBORNE_ALT_M and lowest_m >= MIN_AIRBORNE_ALT_M, (lowest_m, highest_m)
    logging.getLogger(__name__).info(
        f"truth: lowest airborne {lowest_m:.3f} m (inner {inner_lowest_m:.3f} m), highest {highest_m:.3f} m; "
        f"sent {sent}; stub {stub_stats}; "
        f"companion {dict((k, v) for k, v in events['stats'].items() if k.startswith('rx_'))}")
    assert "error handling" not in log and "Traceback" not in log
    # AND the attacker's own-socket packets were dropped by the peer locks and counted (most of
    # them at least: loopback may drop datagrams when a receive buffer is full under load)
    assert sent["stranger_to_stub"] > 100 and sent["stranger_to_companion"] > 100
    assert stub_stats["foreign_dropped"] >= 0.5 * sent["stranger_to_stub"], (stub_stats, sent)
    assert events["stats"]["rx_foreign_dropped"] >= 0.5 * sent["stranger_to_companion"], (events["stats"], sent)
    if not sent["raw_permitted"]:
        pytest.skip("raw sockets not permitted here: the forged-source part was not exercised "
                    "(the flight and the peer-lock part above passed)")
    # AND the packets forged from the partner's address passed the peer lock and were dropped,
    # and counted, by the signature check on both ends
    assert stub_stats["signature_rejected"] >= 0.5 * sent["forged_to_stub"], (stub_stats, sent)
    assert events["stats"]["rx_unsigned_dropped"] >= 0.5 * sent["forged_to_companion"], (events["stats"], sent)
