"""Failsafes and refusals of a real stub process, measured on vehicle time from its telemetry."""

from __future__ import annotations

import math
import struct
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from sitl_stub.autopilot import Mode, decode_custom_mode
from sitl_stub.launch import LockstepDriver

LOCAL_POSITION_NED = 32


def _mode(hb) -> tuple[int, int]:
    return decode_custom_mode(hb.custom_mode)


def _armed(hb) -> bool:
    return bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def _set_param(d: LockstepDriver, name: bytes, value: float, ptype: int) -> float:
    wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if ptype == mav.MAV_PARAM_TYPE_INT32 else value
    d.mav.param_set_send(1, 1, name, wire, ptype)
    pv = d.recv("PARAM_VALUE", lambda m: m.param_id == name.decode())
    if ptype == mav.MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", pv.param_value))[0]
    return pv.param_value


def _climb(d: LockstepDriver, z_ref: float, n: int):
    lp = d.latest["LOCAL_POSITION_NED"]
    integral = 0.0
    for _ in range(n):
        err = lp.z - z_ref
        integral += 0.01 * err
        lp = d.step(thrust=min(1.0, max(0.0, 0.5 + 0.25 * err + 0.2 * lp.vz + 0.25 * integral)))
    return lp


@pytest.mark.parametrize("action, loss_t_s, expected", [(0, 1.0, Mode.POSCTL), (4, 1.0, Mode.AUTO_LAND),
                                                         (5, 0.5, Mode.AUTO_LOITER)])
def test_offboard_loss_switches_to_configured_mode(start_stub, action, loss_t_s, expected):
    # GIVEN a lockstep stub with COM_OBL_RC_ACT and COM_OF_LOSS_T set over the parameter protocol
    stub = start_stub("--lockstep", "--seed", "4")
    d = LockstepDriver(stub.peer_port)
    try:
        assert _set_param(d, b"COM_OBL_RC_ACT", action, mav.MAV_PARAM_TYPE_INT32) == action
        assert _set_param(d, b"COM_OF_LOSS_T", loss_t_s, mav.MAV_PARAM_TYPE_REAL32) == pytest.approx(loss_t_s)
        assert d.set_interval(LOCAL_POSITION_NED, 10_000) == mav.MAV_RESULT_ACCEPTED
        for _ in range(10):
            d.step(thrust=0.0)
        assert d.command(176, 29, 6, 0) == mav.MAV_RESULT_ACCEPTED
        assert d.command(400, 1) == mav.MAV_RESULT_ACCEPTED
        lp = _climb(d, -1.2, 400)
        assert -lp.z == pytest.approx(1.2, abs=0.1)
        # AND disarming in the air is refused while flying
        assert d.command(400, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
        last_rx_ms = lp.time_boot_ms - 10   # the last setpoint was received one period earlier

        # WHEN the setpoint stream stops
        hb = d.recv("HEARTBEAT", lambda m: _mode(m) != Mode.OFFBOARD, timeout_s=15)
        switch_ms = d.recv("ATTITUDE").time_boot_ms

        # THEN after COM_OF_LOSS_T (+-0.1 s of vehicle time) it is in the configured mode, critical
        assert (switch_ms - last_rx_ms) / 1000.0 == pytest.approx(loss_t_s, abs=0.1)
        assert _mode(hb) == expected and _armed(hb)
        assert hb.system_status == mav.MAV_STATE_CRITICAL
        assert any("Failsafe" in t for _, t in d.texts)
        alt_at_switch = -d.recv("LOCAL_POSITION_NED").z
        if expected == Mode.AUTO_LAND:
            # AND Land brings it down without a crash and disarms it
            d.recv("HEARTBEAT", lambda m: not _armed(m), timeout_s=20)
            assert abs(d.latest["LOCAL_POSITION_NED"].z) < 0.05
            assert not any("Crash" in t for _, t in d.texts)
        else:
            # AND Position/Hold keep the altitude for the next simulated second
            t_end = d.time_boot_ms + 1000
            alts = []
            while d.time_boot_ms < t_end:
                alts.append(-d.recv("LOCAL_POSITION_NED").z)
            assert max(abs(a - alt_at_switch) for a in alts) < 0.3
    finally:
        d.close()


def test_bad_setpoints_rejected_counted_and_offboard_refused(start_stub):
    # GIVEN a lockstep stub that has only received invalid setpoints
    stub = start_stub("--lockstep")
    d = LockstepDriver(stub.peer_port)
    try:
        bad = [((math.nan, 0.0, 0.0, 0.0), 0.5), ((0.8, 0.0, 0.0, 0.0), 0.5), ((1.0, 0.0, 0.0, 0.0), 1.7),
               ((1.0, 0.0, 0.0, 0.0), math.nan)]
        for q, thrust in bad:
            d.send_setpoint(q, thrust)
        # WHEN offboard is requested THEN refused: rejected setpoints are no proof of life
        assert d.command(176, 29, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
        # AND the rejection is announced and counted (NAMED_VALUE_INT "SP_REJ", 1 Hz of sim time)
        assert any("Setpoint rejected" in t for _, t in d.texts) or d.recv(
            "STATUSTEXT", lambda m: "Setpoint rejected" in m.text)
        for _ in range(110):
            d.step(thrust=0.0)
        counter = d.latest["NAMED_VALUE_INT"]
        assert counter.name == "SP_REJ" and counter.value == len(bad)
        # WHEN a valid stream follows THEN offboard is granted
        d.step(thrust=0.0)
        assert d.command(176, 29, 6, 0) == mav.MAV_RESULT_ACCEPTED
    finally:
        d.close()


def test_link_cut_triggers_failsafe_and_recovers(start_stub):
    # GIVEN a real-time stub whose link is cut from t = 3 s to t = 5 s of simulated time
    stub = start_stub("--cut-at-s", "3", "--cut-for-s", "2")
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{stub.peer_port}", source_system=255)
    try:
        assert conn.wait_heartbeat(timeout=10) is not None
        conn.target_system, conn.target_component = 1, 1
        modes, times = [], []
        t0 = time.monotonic()
        sent_offboard = False
        while time.monotonic() - t0 < 7.5:
            # a client streaming level setpoints at 50 Hz (on the ground, disarmed, in OFFBOARD)
            conn.mav.set_attitude_target_send(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.0)
            if not sent_offboard and time.monotonic() - t0 > 0.5:
                conn.mav.command_long_send(1, 1, 176, 0, 29, 6, 0, 0, 0, 0, 0)
                sent_offboard = True
            deadline = time.monotonic() + 0.02
            while (msg := conn.recv_match(blocking=True, timeout=max(0.0, deadline - time.monotonic()))) is not None:
                if msg.get_type() == "HEARTBEAT":
                    modes.append((times[-1] if times else 0, _mode(msg)))
                elif msg.get_type() == "ATTITUDE":
                    times.append(msg.time_boot_ms)
        # THEN no telemetry is seen during the cut ...
        gaps = [(a, b) for a, b in zip(times, times[1:]) if b - a > 500]
        assert len(gaps) == 1 and gaps[0][0] <= 3000 <= 5000 <= gaps[0][1] + 20
        # ... OFFBOARD was on before it, and the offboard-loss failsafe took over (POSCTL) after it
        assert any(m == Mode.OFFBOARD and t < 3000 for t, m in modes)
        assert any(m == Mode.POSCTL and t >= 5000 for t, m in modes)
    finally:
        conn.close()


def _listen(port: int):
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    assert conn.recv_match(blocking=True, timeout=10) is not None  # the stub spoke: its address is known
    return conn


def test_duplicated_link_is_handled_idempotently(start_stub):
    # GIVEN every packet duplicated in both directions
    stub = start_stub("--duplicate", "1.0", "--seed", "3")
    conn = _listen(stub.peer_port)
    try:
        # WHEN one ARM command is sent
        conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        acks, armed_texts = [], set()
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            msg = conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            if msg.get_type() == "COMMAND_ACK" and msg.command == 400:
                acks.append(msg.result)
            elif msg.get_type() == "STATUSTEXT" and msg.text.startswith("Armed"):
                armed_texts.add(msg.get_seq())
        # THEN both copies are ACCEPTED (each ACK arriving twice) but the vehicle armed only once
        assert acks == [mav.MAV_RESULT_ACCEPTED] * 4
        assert len(armed_texts) == 1
    finally:
        conn.close()


def test_loss_drops_about_the_configured_share(start_stub):
    # GIVEN 50 % seeded loss WHEN listening for 2 s of ATTITUDE (100 Hz)
    stub = start_stub("--loss", "0.5", "--seed", "8")
    conn = _listen(stub.peer_port)
    try:
        times = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            msg = conn.recv_match(type="ATTITUDE", blocking=True, timeout=0.2)
            if msg is not None:
                times.append(msg.time_boot_ms)
        # THEN roughly half of the samples in the span arrived
        share = len(times) / ((times[-1] - times[0]) / 10 + 1)
        assert 0.35 < share < 0.65
    finally:
        conn.close()


def test_latency_delays_both_directions(start_stub):
    # GIVEN 150 ms one-way latency WHEN a PING is echoed THEN the round trip takes at least 300 ms
    stub = start_stub("--latency-ms", "150", "--jitter-ms", "20")
    conn = _listen(stub.peer_port)
    try:
        t0 = time.monotonic()
        conn.mav.ping_send(5, 5, 0, 0)
        ping = conn.recv_match(type="PING", blocking=True, timeout=5)
        assert ping is not None and ping.time_usec == 5
        assert time.monotonic() - t0 >= 0.3
    finally:
        conn.close()
