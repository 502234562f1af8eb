"""A pymavlink client flies a full delivery against a real stub process over real UDP (lockstep)."""

from __future__ import annotations

import random
import statistics

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from sitl_stub.autopilot import Mode, decode_custom_mode
from sitl_stub.launch import LockstepDriver, StubProcess, free_udp_port

LOCAL_POSITION_NED = 32


class AltitudePid:
    """The client's thrust-only altitude loop (NED z, normalised thrust around 0.5)."""

    def __init__(self) -> None:
        self.integral = 0.0

    def __call__(self, z_ref: float, lp) -> float:
        err = lp.z - z_ref                      # positive: too low
        self.integral += err * 0.01
        thrust = 0.5 + 0.25 * err + 0.2 * lp.vz + 0.25 * self.integral
        return min(1.0, max(0.0, thrust))


def _mode(hb) -> tuple[int, int]:
    return decode_custom_mode(hb.custom_mode)


def _armed(hb) -> bool:
    return bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def _fly(d: LockstepDriver, pid: AltitudePid, z_ref: float, n: int) -> list[tuple[float, float]]:
    """``n`` lockstep periods at ``z_ref``; returns (altitude_m, thrust) per period."""
    out = []
    lp = d.latest["LOCAL_POSITION_NED"]
    for _ in range(n):
        thrust = pid(z_ref, lp)
        lp = d.step(thrust=thrust)
        out.append((-lp.z, thrust))
    return out


def test_full_delivery_flight_lockstep(start_stub):
    # GIVEN a lockstep stub and a pymavlink client listening where the stub speaks first
    stub = start_stub("--lockstep", "--seed", "11", "--payload-mass-kg", "0.5")
    d = LockstepDriver(stub.peer_port)
    try:
        # THEN it reads heartbeat, position, attitude and landed state before anything moves
        hb = d.recv("HEARTBEAT")
        assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4)
        assert _mode(hb) == Mode.POSCTL and not _armed(hb)
        lp = d.recv("LOCAL_POSITION_NED")
        assert abs(lp.z) < 0.05
        att = d.recv("ATTITUDE")
        assert abs(att.roll) < 0.05 and abs(att.pitch) < 0.05
        assert d.recv("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        assert d.recv("GLOBAL_POSITION_INT").lat == pytest.approx(47.397742e7, abs=100)

        # WHEN it asks for 100 Hz local position and pre-streams setpoints THEN time advances 10 ms each
        assert d.set_interval(LOCAL_POSITION_NED, 10_000) == mav.MAV_RESULT_ACCEPTED
        times = [d.step(thrust=0.0).time_boot_ms for _ in range(20)]
        assert all(b - a == 10 for a, b in zip(times, times[1:]))

        # WHEN it starts offboard and arms THEN the heartbeat shows both at once
        assert d.command(176, 29, 6, 0) == mav.MAV_RESULT_ACCEPTED
        assert _mode(d.recv("HEARTBEAT", lambda m: _mode(m) == Mode.OFFBOARD)) == Mode.OFFBOARD
        assert d.command(400, 1) == mav.MAV_RESULT_ACCEPTED
        hb = d.recv("HEARTBEAT", _armed)
        assert hb.system_status == mav.MAV_STATE_ACTIVE

        # WHEN it climbs to 1.5 m and hovers on thrust THEN it is there, in the air
        pid = AltitudePid()
        _fly(d, pid, -1.5, 500)
        hover = _fly(d, pid, -1.5, 200)
        assert statistics.mean(a for a, _ in hover) == pytest.approx(1.5, abs=0.05)
        assert d.recv("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_IN_AIR
        thrust_empty = statistics.mean(t for _, t in hover[-100:])

        # WHEN it grabs the box THEN STATUSTEXT says so, the vehicle sags, and more thrust holds it
        assert d.command(211, 1, 1) == mav.MAV_RESULT_ACCEPTED
        loaded = _fly(d, pid, -1.5, 800)
        assert any("Gripper: grabbing" in t for _, t in d.texts)
        sag_m = 1.5 - min(a for a, _ in loaded)
        thrust_loaded = statistics.mean(t for _, t in loaded[-100:])
        assert sag_m > 0.03
        assert thrust_loaded - thrust_empty == pytest.approx(0.5 * 0.5 / 1.2, abs=0.04)
        assert statistics.mean(a for a, _ in loaded[-100:]) == pytest.approx(1.5, abs=0.05)

        # WHEN it releases THEN the thrust goes back to the empty-vehicle value
        assert d.command(211, 1, 0) == mav.MAV_RESULT_ACCEPTED
        empty_again = _fly(d, pid, -1.5, 800)
        assert any("Gripper: releasing" in t for _, t in d.texts)
        assert statistics.mean(t for _, t in empty_again[-100:]) == pytest.approx(thrust_empty, abs=0.02)

        # WHEN it descends THEN the stub reports landing, then ground
        z_ref, lp = -1.5, d.latest["LOCAL_POSITION_NED"]
        states = set()
        for _ in range(1000):
            z_ref = min(z_ref + 0.004, 0.3)
            lp = d.step(thrust=pid(z_ref, lp))
            states.add(d.latest["EXTENDED_SYS_STATE"].landed_state)
            if d.latest["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_ON_GROUND:
                break
        assert mav.MAV_LANDED_STATE_ON_GROUND in states
        for _ in range(10):
            d.step(thrust=0.0)

        # WHEN it stops offboard (POSCTL) and disarms THEN both are ACCEPTED and shown
        assert d.command(176, 29, 3, 0) == mav.MAV_RESULT_ACCEPTED
        assert d.command(400, 0) == mav.MAV_RESULT_ACCEPTED
        hb = d.recv("HEARTBEAT", lambda m: not _armed(m))
        assert _mode(hb) == Mode.POSCTL and hb.system_status == mav.MAV_STATE_STANDBY
    finally:
        d.close()


def _scripted_run(tmp_path, name: str, seed: int) -> tuple[bytes, list]:
    bind, peer = free_udp_port(), free_udp_port()
    tlog = tmp_path / f"{name}.tlog"
    args = ["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--lockstep",
            "--lockstep-idle-s", "30", "--seed", str(seed), "--tlog", str(tlog)]
    seen = []
    with StubProcess(args):
        d = LockstepDriver(peer)
        try:
            assert d.set_interval(LOCAL_POSITION_NED, 10_000) == mav.MAV_RESULT_ACCEPTED
            for _ in range(10):
                d.step(thrust=0.0)
            assert d.command(176, 29, 6, 0) == mav.MAV_RESULT_ACCEPTED
            assert d.command(400, 1) == mav.MAV_RESULT_ACCEPTED
            pid = AltitudePid()
            for k in range(300):
                if k == 150:
                    assert d.command(211, 1, 1) == mav.MAV_RESULT_ACCEPTED
                lp = d.step(thrust=pid(-1.0, d.latest["LOCAL_POSITION_NED"]))
                seen.append((lp.time_boot_ms, lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz))
                att = d.latest["ATTITUDE"]
                seen.append((att.time_boot_ms, att.roll, att.pitch, att.yaw, att.rollspeed))
        finally:
            d.close()
    return tlog.read_bytes(), seen


def test_lockstep_runs_are_repeatable_for_a_seed(tmp_path):
    # GIVEN two stub processes with seed 5 driven by the same deterministic script
    tlog_a, seen_a = _scripted_run(tmp_path, "a", 5)
    tlog_b, seen_b = _scripted_run(tmp_path, "b", 5)
    # THEN the telemetry sequences and the whole tlogs (sim-time stamps) are identical
    assert len(seen_a) == 600 and seen_a == seen_b
    assert len(tlog_a) > 10_000 and tlog_a == tlog_b
    # AND a different seed gives different (noisy) telemetry
    _tlog_c, seen_c = _scripted_run(tmp_path, "c", 6)
    assert seen_c != seen_a


def test_ping_echo_and_params_over_udp(start_stub):
    # GIVEN a real-time stub
    stub = start_stub("--seed", "2")
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{stub.peer_port}", source_system=250, source_component=1)
    try:
        assert conn.wait_heartbeat(timeout=10) is not None
        # WHEN a broadcast PING arrives THEN it is echoed back addressed to the sender
        conn.mav.ping_send(123456, 77, 0, 0)
        ping = conn.recv_match(type="PING", blocking=True, timeout=5)
        assert (ping.time_usec, ping.seq, ping.target_system, ping.target_component) == (123456, 77, 250, 1)
        # WHEN a parameter is read by name THEN PX4's name, type and default come back
        conn.mav.param_request_read_send(1, 1, b"COM_DISARM_LAND", -1)
        pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert pv.param_id == "COM_DISARM_LAND" and pv.param_value == pytest.approx(2.0)
        # WHEN AUTOPILOT_VERSION is requested THEN it carries the capability bits, then an ACK
        conn.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
        ver = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=5)
        need = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
        assert ver.capabilities & need == need
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert (ack.command, ack.result) == (512, mav.MAV_RESULT_ACCEPTED)
    finally:
        conn.close()


def test_instance_offset_ports():
    # GIVEN an unusual instance number WHEN the stub starts with --instance N
    n = random.Random().randrange(300, 900)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + n}")
    try:
        with StubProcess(["--instance", str(n)]) as stub:
            # THEN it speaks first to 14540+N from 14580+N
            hb = conn.wait_heartbeat(timeout=10)
            assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_PX4
            assert "udp 0.0.0.0:%d" % (14580 + n) in stub.stderr_text()
    finally:
        conn.close()


def test_duration_truth_csv_and_tlog_readable(tmp_path):
    # GIVEN a real-time stub asked to run 1.5 s of simulated time with truth and tlog recording
    truth, tlog = tmp_path / "truth.csv", tmp_path / "out.tlog"
    bind, peer = free_udp_port(), free_udp_port()
    proc = StubProcess(["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--duration-s", "1.5",
                        "--truth-csv", str(truth), "--tlog", str(tlog)])
    proc.start()
    try:
        # WHEN it runs THEN it exits by itself with code 0
        assert proc.wait(30) == 0
    finally:
        proc.stop()
        proc.cleanup()
    # THEN the truth has one row per 10 ms with the documented columns, vehicle resting on the floor
    rows = truth.read_text().strip().splitlines()
    assert rows[0].split(",")[:4] == ["t_s", "pos_n_m", "pos_e_m", "pos_d_m"] and rows[0].endswith("crashed")
    times = [float(r.split(",")[0]) for r in rows[1:]]
    assert len(times) == 150 and times[0] == pytest.approx(0.01) and times[-1] == pytest.approx(1.5)
    assert all(abs(float(r.split(",")[3])) < 1e-3 for r in rows[1:])
    # AND pymavlink reads the tlog back: heartbeats and attitude at PX4's rates
    log = mavutil.mavlink_connection(str(tlog))
    counts: dict[str, int] = {}
    while (msg := log.recv_match()) is not None:
        counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    # (each stream is anchored at t = 0; its t = 0 sample goes out with the first period)
    assert counts["HEARTBEAT"] == 2 and counts["ATTITUDE"] == 150 and counts["ATTITUDE_QUATERNION"] == 76
    assert counts["LOCAL_POSITION_NED"] == 46 and counts["EXTENDED_SYS_STATE"] == 8


def test_companion_sharing_system_id_1_is_served(start_stub):
    # GIVEN a companion computer that shares system id 1 (component 195, as MAVSDK's companion type)
    stub = start_stub()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{stub.peer_port}", source_system=1, source_component=195)
    try:
        assert conn.wait_heartbeat(timeout=10) is not None
        # WHEN it arms THEN the stub does not drop it as its own echo: ACCEPTED, addressed to 1/195
        conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
        assert ack is not None and (ack.command, ack.result) == (400, mav.MAV_RESULT_ACCEPTED)
        assert (ack.target_system, ack.target_component) == (1, 195)
    finally:
        conn.close()
