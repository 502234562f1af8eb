"""Px4Session against real autopilot processes over real UDP.

Two peers are used:

* a small pymavlink autopilot written here (run as ``python test_session.py --port P ...``) that
  can misbehave on purpose: lose ACKs, answer IN_PROGRESS, go silent, send garbage;
* the project's SITL stub (``sitl_stub.launch.StubProcess``), the PX4 stand-in, for the full
  handshake, the stub's own offboard-loss failsafe, link loss and the reconnect policy.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from mavkit.config import ConfigError, from_mapping
from companion.mavlink.transport import TransportError
from mavkit.url import UrlError
from companion.mavlink.messages import (
    PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_OFFBOARD, PX4_POSCTL, Failsafe, LinkLost, LinkRestored,
    ModeChanged, decode_px4_mode, encode_px4_mode,
)
from companion.mavlink.session import (
    CommandRejected, CommandTimeout, ConnectTimeout, OffboardError, Px4Session, ReconnectPolicy,
    SessionConfig, SessionError,
)

LEVEL_Q = (1.0, 0.0, 0.0, 0.0)


# ====================================================================== the test autopilot process
def _peer_main(argv: list[str]) -> int:
    """A PX4-like autopilot on one UDP socket (blocking pymavlink code: it is not the product)."""
    from pymavlink.dialects.v20 import common as ml

    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True, help="companion's udpin port (we send first)")
    ap.add_argument("--summary", type=Path, required=True)
    ap.add_argument("--drop-acks", type=int, default=0, help="ignore the first N copies of each command")
    ap.add_argument("--lose-acks", action="store_true", help="act on commands but never send the ACK")
    ap.add_argument("--gripper-in-progress", action="store_true")
    ap.add_argument("--garbage", action="store_true", help="send a garbage datagram before each packet burst")
    ap.add_argument("--silence-at-s", type=float, default=-1.0, help="go silent this long after offboard")
    ap.add_argument("--silence-for-s", type=float, default=0.0)
    ap.add_argument("--no-heartbeat-after-silence-s", type=float, default=0.0,
                    help="after the silence, send telemetry but no HEARTBEAT for this long")
    ap.add_argument("--offboard-loss-s", type=float, default=1.0)
    ap.add_argument("--hide-mode-s", type=float, default=0.0,
                    help="after a mode change no periodic HEARTBEAT for this long (lost on the link); "
                         "one requested with MAV_CMD_REQUEST_MESSAGE is sent")
    ap.add_argument("--autopilot", type=int, default=ml.MAV_AUTOPILOT_PX4)
    args = ap.parse_args(argv)

    mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.robust_parsing = True
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    dest = ("127.0.0.1", args.port)
    summary = {"companion_heartbeats": [], "commands": [], "setpoints": 0, "intervals": {},
               "offboard_requests": 0, "bad": 0, "heartbeat_requests": 0}
    stop = False

    def on_term(*_a: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    mode = (3, 0)
    armed = False
    status = 3
    t0 = time.monotonic()
    last_sp = -1e9
    sp_count_window: list[float] = []
    pos_period = 1 / 50.0
    next_pos = next_hb = t0
    copies: dict[tuple[int, int], int] = {}
    grip_done_at = None
    offboard_at = None

    def send(msg) -> None:
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        try:
            sock.sendto(buf, dest)
        except OSError:
            pass

    def ack(cmd: int, result: int, progress: int = 0, tsys: int = 0, tcomp: int = 0) -> None:
        send(mav.command_ack_encode(cmd, result, progress, 0, tsys, tcomp))

    while True:
        exiting = stop  # one more pass after SIGTERM drains what was sent before it
        now = time.monotonic()
        silent = (offboard_at is not None and args.silence_at_s >= 0
                  and offboard_at + args.silence_at_s <= now < offboard_at + args.silence_at_s + args.silence_for_s)
        try:
            while True:
                data, addr = sock.recvfrom(4096)
                dest = addr
                if silent:
                    continue
                for m in mav.parse_buffer(data) or []:
                    t = m.get_type()
                    if t == "BAD_DATA":
                        summary["bad"] += 1
                    elif t == "HEARTBEAT":
                        summary["companion_heartbeats"].append([m.get_srcSystem(), m.get_srcComponent(), m.type, m.autopilot])
                    elif t == "SET_ATTITUDE_TARGET":
                        summary["setpoints"] += 1
                        last_sp = now
                        sp_count_window.append(now)
                    elif t == "COMMAND_LONG":
                        if m.target_system != 1 or m.target_component not in (0, 1):
                            continue
                        key = (m.command, int(m.param1 * 1000 + m.param2))
                        copies[key] = copies.get(key, 0) + 1
                        summary["commands"].append([m.command, m.confirmation, m.param1, m.param2, m.param3])
                        if copies[key] <= args.drop_acks:
                            continue
                        src = (m.get_srcSystem(), m.get_srcComponent())
                        res = ml.MAV_RESULT_ACCEPTED
                        if m.command == ml.MAV_CMD_COMPONENT_ARM_DISARM:
                            armed = m.param1 > 0.5
                        elif m.command == ml.MAV_CMD_DO_SET_MODE:
                            want = (int(m.param2), int(m.param3) if int(m.param2) == 4 else 0)
                            recent = [s for s in sp_count_window if now - s < 0.5]
                            if want == (6, 0):
                                summary["offboard_requests"] += 1
                                if len(recent) < 2 or now - last_sp > args.offboard_loss_s:
                                    res = ml.MAV_RESULT_TEMPORARILY_REJECTED
                            if res == ml.MAV_RESULT_ACCEPTED:
                                mode = want
                                status = 4 if armed else 3
                                offboard_at = now if want == (6, 0) and offboard_at is None else offboard_at
                                next_hb = now + args.hide_mode_s  # publish the new mode at once
                        elif m.command == ml.MAV_CMD_SET_MESSAGE_INTERVAL:
                            summary["intervals"][str(int(m.param1))] = m.param2
                            if int(m.param1) == ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED and m.param2 > 0:
                                pos_period = m.param2 * 1e-6
                        elif m.command == ml.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == 0:
                            summary["heartbeat_requests"] += 1
                            send(mav.heartbeat_encode(2, args.autopilot, 1 | (128 if armed else 0),
                                                      mode[0] << 16 | mode[1] << 24, status))
                        elif m.command == ml.MAV_CMD_DO_GRIPPER:
                            if args.gripper_in_progress:
                                ack(m.command, ml.MAV_RESULT_IN_PROGRESS, 10, *src)
                                grip_done_at = (now + 0.3, src)
                                continue
                        else:
                            res = ml.MAV_RESULT_UNSUPPORTED
                        if not args.lose_acks:
                            ack(m.command, res, 0, *src)
        except BlockingIOError:
            pass
        sp_count_window = [s for s in sp_count_window if now - s < 1.0]
        if mode == (6, 0) and now - last_sp > args.offboard_loss_s:
            mode, status = (4, 3), 5
            send(mav.statustext_encode(4, b"Failsafe enabled: No offboard"))
            next_hb = now
        if grip_done_at is not None and now >= grip_done_at[0]:
            ack(ml.MAV_CMD_DO_GRIPPER, ml.MAV_RESULT_ACCEPTED, 100, *grip_done_at[1])
            grip_done_at = None
        if not silent:
            if args.garbage and now >= next_pos:
                sock.sendto(b"\xfd\x09garbage-not-mavlink" + os.urandom(8), dest)
            hb_paused = (offboard_at is not None and args.silence_at_s >= 0
                         and 0 <= now - (offboard_at + args.silence_at_s + args.silence_for_s)
                         < args.no_heartbeat_after_silence_s)
            if now >= next_hb and not hb_paused:
                base = 1 | (128 if armed else 0)
                send(mav.heartbeat_encode(2, args.autopilot, base, mode[0] << 16 | mode[1] << 24, status))
                send(mav.extended_sys_state_encode(0, 1))
                next_hb = now + 1.0
            if now >= next_pos:
                tb = int((now - t0) * 1000)
                send(mav.attitude_encode(tb, 0.01, -0.02, 0.3, 0.0, 0.0, 0.0))
                send(mav.local_position_ned_encode(tb, 0.1, 0.2, -0.3, 0.0, 0.0, 0.0))
                next_pos = now + pos_period
        if exiting:
            break
        time.sleep(0.001)
    args.summary.write_text(json.dumps(summary))
    return 0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Peer:
    """Runs the test autopilot as a real process; ``summary()`` returns what it saw."""

    def __init__(self, tmp_path: Path, *extra: str) -> None:
        self.port = _free_udp_port()
        self.summary_path = tmp_path / f"peer-{self.port}.json"
        self.proc = subprocess.Popen([sys.executable, __file__, "--port", str(self.port),
                                      "--summary", str(self.summary_path), *extra])

    def summary(self) -> dict:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=10)
        return json.loads(self.summary_path.read_text())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def peer_factory(tmp_path):
    peers: list[_Peer] = []

    def make(*extra: str) -> _Peer:
        p = _Peer(tmp_path, *extra)
        peers.append(p)
        return p

    yield make
    for p in peers:
        p.close()


def _config(port: int, **kw) -> SessionConfig:
    return SessionConfig(url=f"udpin:127.0.0.1:{port}", **kw)


async def _stream(session: Px4Session, stop: asyncio.Event, period_s: float = 0.01) -> None:
    t_ms = 0
    while not stop.is_set():
        session.send_attitude_target(t_ms, LEVEL_Q, 0.5)
        t_ms += 10
        await asyncio.sleep(period_s)


async def _wait_for_event(session: Px4Session, kind: type, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        ev = await session.next_event(deadline - time.monotonic())
        if ev is None:
            break
        seen.append(ev)
        if isinstance(ev, kind):
            return ev, seen
    raise AssertionError(f"no {kind.__name__} within {timeout_s} s; saw {seen}")


# ====================================================================== pure pieces
@pytest.mark.parametrize("main,sub,name", [(3, 0, "POSCTL"), (6, 0, "OFFBOARD"), (4, 3, "AUTO.LOITER"),
                                           (4, 6, "AUTO.LAND"), (99, 0, "UNKNOWN(99.0)")])
def test_px4_mode_round_trip(main, sub, name):
    # GIVEN a PX4 main/sub mode WHEN encoded into custom_mode and decoded THEN it is unchanged and named
    from companion.mavlink.messages import FlightMode
    mode = FlightMode(main, sub)
    assert decode_px4_mode(encode_px4_mode(mode)) == mode
    assert mode.name == name


def test_decode_ignores_sub_mode_outside_auto():
    # GIVEN a custom_mode with a sub-mode byte but a non-AUTO main mode THEN the sub-mode is dropped
    assert decode_px4_mode(6 << 16 | 3 << 24) == PX4_OFFBOARD


@pytest.mark.parametrize("kw,match", [
    ({"component_id": 0}, "component_id"),
    ({"link_loss_timeout_s": 0.0}, "link_loss_timeout_s"),
    ({"command_attempts": 0}, "command_attempts"),
    ({"heartbeat_rate_hz": -1.0}, "heartbeat_rate_hz"),
])
def test_session_config_rejects_bad_values(kw, match):
    # GIVEN an out-of-range setting WHEN the config is built THEN it is refused with the field named
    with pytest.raises(ValueError, match=match):
        SessionConfig(**kw)


def test_session_config_from_mapping():
    # GIVEN a TOML-like mapping with a nested reconnect policy THEN it loads; an unknown key is refused
    cfg = from_mapping(SessionConfig, {"component_id": 195, "reconnect": {"action": "land"}})
    assert cfg.component_id == 195 and cfg.reconnect == ReconnectPolicy(action="land")
    with pytest.raises(ConfigError, match="unknown key"):
        from_mapping(SessionConfig, {"link_loss_s": 1.0})
    with pytest.raises(ConfigError, match="resume"):
        from_mapping(SessionConfig, {"reconnect": {"action": "fly-away"}})


# ====================================================================== against the test autopilot
async def test_connect_heartbeat_and_telemetry(peer_factory, tmp_path):
    # GIVEN the test autopilot sending first to our udpin port
    peer = peer_factory()
    async with Px4Session(_config(peer.port, component_id=195, heartbeat_rate_hz=5.0)) as s:
        # WHEN the session waits for it and reads telemetry samples
        state = await s.wait_ready(10.0)
        samples = []
        async for sample in s.telemetry():
            samples.append(sample)
            if len(samples) == 5 and s.state.attitude is not None:
                break
        await asyncio.sleep(0.5)
    summary = peer.summary()
    # THEN the vehicle state is decoded and samples carry position and the latest attitude
    assert state.mode == PX4_POSCTL and not state.armed
    assert samples[-1].pos_ned_m == pytest.approx((0.1, 0.2, -0.3))
    assert samples[-1].attitude is not None and samples[-1].attitude.yaw_rad == pytest.approx(0.3)
    assert [a.time_boot_ms for a in samples] == sorted(a.time_boot_ms for a in samples)
    assert s.state.landed_state == 1
    # AND the autopilot saw our heartbeat as an onboard controller on system 1, component 195
    assert summary["companion_heartbeats"], "no companion heartbeat reached the autopilot"
    assert all(hb == [1, 195, 18, 8] for hb in summary["companion_heartbeats"])


@pytest.mark.parametrize("url,error,match", [
    ("serial:/dev/does-not-exist:57600", TransportError, "cannot open serial port"),
    ("carrier-pigeon:1", UrlError, "unknown scheme"),
])
async def test_session_on_a_link_that_cannot_open(url, error, match):
    # GIVEN a session on a link that does not exist WHEN started THEN a clear error; close stays safe
    s = Px4Session(SessionConfig(url=url))
    with pytest.raises(error, match=match):
        await s.start()
    await s.close()
    assert s.send_attitude_target(0, LEVEL_Q, 0.5) is False

async def test_no_autopilot_gives_connect_timeout():
    # GIVEN nobody on the other side WHEN waiting for the autopilot THEN a clear ConnectTimeout
    async with Px4Session(_config(_free_udp_port())) as s:
        with pytest.raises(ConnectTimeout, match="no PX4 autopilot heartbeat"):
            await s.wait_ready(0.3)


async def test_non_px4_autopilot_is_not_accepted(peer_factory):
    # GIVEN an autopilot announcing ArduPilot (3) WHEN waiting THEN the session does not call it ready
    peer = peer_factory("--autopilot", "3")
    async with Px4Session(_config(peer.port)) as s:
        # (the peer is heard first: on a loaded machine its process can take seconds to start)
        deadline = time.monotonic() + 30.0
        while s.transport.stats.rx_packets == 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        assert s.transport.stats.rx_packets > 0
        with pytest.raises(ConnectTimeout):
            await s.wait_ready(1.5)


@pytest.mark.parametrize("drop,attempts_expected", [(0, 1), (2, 3)])
async def test_command_retries_until_acked(peer_factory, drop, attempts_expected):
    # GIVEN an autopilot that ignores the first `drop` copies of each command
    peer = peer_factory("--drop-acks", str(drop))
    async with Px4Session(_config(peer.port, command_timeout_s=0.2)) as s:
        await s.wait_ready(10.0)
        # WHEN we set a message interval
        ack = await s.set_message_interval(32, 100.0)
    summary = peer.summary()
    # THEN it is acked after the expected number of sends, with increasing confirmation numbers
    assert ack.accepted and ack.attempts == attempts_expected
    confirmations = [c[1] for c in summary["commands"] if c[0] == 511]
    assert confirmations == list(range(attempts_expected))
    assert summary["intervals"]["32"] == pytest.approx(10000.0)


async def test_command_timeout_after_all_attempts(peer_factory):
    # GIVEN an autopilot that never answers the first 5 copies WHEN commanding with 3 attempts
    peer = peer_factory("--drop-acks", "5")
    async with Px4Session(_config(peer.port, command_timeout_s=0.1, command_attempts=3)) as s:
        await s.wait_ready(10.0)
        # THEN CommandTimeout names the command and the attempts
        with pytest.raises(CommandTimeout, match="SET_MESSAGE_INTERVAL: no ack after 3"):
            await s.set_message_interval(32, 100.0, required=True)


async def test_arming_is_resent_steadily_past_the_generic_attempts(peer_factory):
    # GIVEN an autopilot that ignores the first 5 copies of each command, and a session whose
    # generic schedule would give up after 3 sends
    peer = peer_factory("--drop-acks", "5")
    async with Px4Session(_config(peer.port, command_timeout_s=0.1, command_attempts=3)) as s:
        await s.wait_ready(10.0)
        # WHEN arming (a command the mission cannot go on without)
        ack = await s.arm()
    # THEN it is resent on its own steady schedule until the 6th copy is acked
    assert ack.accepted and ack.attempts == 6
    assert [c[1] for c in peer.summary()["commands"] if c[0] == 400] == list(range(6))


async def test_unsupported_command_is_rejected(peer_factory):
    # GIVEN the autopilot answers UNSUPPORTED to unknown commands THEN command_checked raises with the result
    peer = peer_factory()
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        with pytest.raises(CommandRejected, match="UNSUPPORTED") as info:
            await s.command_checked(31000, 1.0)
        assert info.value.ack.result == 3


async def test_gripper_in_progress_then_accepted(peer_factory):
    # GIVEN a PX4-faithful gripper: IN_PROGRESS, then ACCEPTED 0.3 s later (longer than one retry period)
    peer = peer_factory("--gripper-in-progress")
    async with Px4Session(_config(peer.port, command_timeout_s=0.1)) as s:
        await s.wait_ready(10.0)
        # WHEN we grab
        ack = await s.send_gripper(True)
    summary = peer.summary()
    # THEN the final ACCEPTED is returned and the command was not resent after IN_PROGRESS
    assert ack.accepted and ack.progress == 100
    grips = [c for c in summary["commands"] if c[0] == 211]
    assert len(grips) == 1 and grips[0][3] == 1.0


async def test_gripper_is_resent_steadily_while_its_acks_are_lost(peer_factory):
    # GIVEN an autopilot that ignores the first 12 copies of each command (its ACKs lost on a lossy
    # link; DO_GRIPPER has no HEARTBEAT state to confirm it from)
    peer = peer_factory("--drop-acks", "12")
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        # WHEN we grab
        ack = await s.send_gripper(True)
    # THEN the 13th copy is answered within the 5 s command bound: the gripper is resent at a steady
    # cadence (a backoff of x1.5 reaches only 8 sends in 5 s)
    assert ack.accepted and ack.attempts == 13
    grips = [c for c in peer.summary()["commands"] if c[0] == 211]
    assert len(grips) == 13


@pytest.mark.parametrize("q,thrust", [((math.nan, 0, 0, 0), 0.5), ((1.0, 0.5, 0, 0), 0.5),
                                      (LEVEL_Q, 1.5), (LEVEL_Q, -0.1), (LEVEL_Q, math.inf), ((1, 0, 0), 0.5)])
async def test_invalid_setpoints_are_rejected_not_sent(peer_factory, q, thrust):
    # GIVEN a connected session WHEN asked to send an invalid setpoint THEN it is refused and counted
    peer = peer_factory()
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        assert s.send_attitude_target(100, q, thrust) is False
        assert s.stats.setpoints_rejected == 1 and s.stats.setpoints_sent == 0
        assert s.send_attitude_target(100, LEVEL_Q, 0.5) is True
    assert peer.summary()["setpoints"] == 1


async def test_offboard_needs_a_stream_first(peer_factory):
    # GIVEN a connected session that has not streamed WHEN starting offboard THEN OffboardError, no request sent
    peer = peer_factory()
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        with pytest.raises(OffboardError, match="stream setpoints"):
            await s.start_offboard()
    assert peer.summary()["offboard_requests"] == 0


async def test_mode_change_requests_a_heartbeat_when_they_are_lost(peer_factory):
    # GIVEN an autopilot whose HEARTBEATs after a mode change are lost for 10 s (a lossy link)
    peer = peer_factory("--hide-mode-s", "10")
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        # WHEN a mode change is acknowledged THEN the session asks for a HEARTBEAT and confirms the
        # mode within mode_confirm_timeout_s (3 s) instead of refusing it
        await s.set_mode(PX4_AUTO_LOITER)
        assert s.state.mode == PX4_AUTO_LOITER
    assert peer.summary()["heartbeat_requests"] >= 1


async def test_offboard_handshake_and_failsafe(peer_factory):
    # GIVEN an armed vehicle and a 100 Hz setpoint stream
    peer = peer_factory()
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        await s.arm()
        stop = asyncio.Event()
        streamer = asyncio.create_task(_stream(s, stop))
        await asyncio.sleep(0.3)
        # WHEN offboard is started
        await s.start_offboard()
        # THEN HEARTBEAT confirms it
        assert s.state.mode == PX4_OFFBOARD and s.offboard_active
        ev, _ = await _wait_for_event(s, ModeChanged, 2.0)
        assert ev.new == PX4_OFFBOARD and ev.requested
        # WHEN the stream stops (the autopilot's offboard-loss failsafe fires after 1 s)
        stop.set()
        await streamer
        fs, _ = await _wait_for_event(s, Failsafe, 5.0)
        # THEN a Failsafe is reported, commanding stops and setpoints are no longer sent
        assert fs.old == PX4_OFFBOARD and fs.new == PX4_AUTO_LOITER and fs.system_status == 5
        assert not s.commanding and not s.offboard_active
        assert s.send_attitude_target(0, LEVEL_Q, 0.5) is False
        assert any("No offboard" in t.text for t in s.statustexts)
        # AND the operator may allow commanding again, explicitly
        s.allow_commanding()
        assert s.send_attitude_target(0, LEVEL_Q, 0.5) is True


@pytest.mark.parametrize("policy,action,final_mode,offboard_requests", [
    (ReconnectPolicy(), "hold", PX4_AUTO_LOITER, 1),
    (ReconnectPolicy(action="land"), "land", PX4_AUTO_LAND, 1),
    (ReconnectPolicy(action="resume", operator_allows_resume=False), "hold", PX4_AUTO_LOITER, 1),
    (ReconnectPolicy(action="resume", operator_allows_resume=True, resume_after_setpoints=20), "resume",
     PX4_OFFBOARD, 2),
], ids=["hold", "land", "resume-not-allowed", "resume-allowed"])
async def test_link_loss_and_reconnect_policy(peer_factory, policy, action, final_mode, offboard_requests):
    # GIVEN an autopilot that goes silent 0.5 s after offboard starts, for 1.5 s (its failsafe fires meanwhile)
    peer = peer_factory("--silence-at-s", "0.5", "--silence-for-s", "1.5")
    async with Px4Session(_config(peer.port, reconnect=policy)) as s:
        await s.wait_ready(10.0)
        await s.arm()
        stop = asyncio.Event()
        streamer = asyncio.create_task(_stream(s, stop))
        await asyncio.sleep(0.3)
        await s.start_offboard()
        # WHEN the link goes quiet
        lost, _ = await _wait_for_event(s, LinkLost, 3.0)
        # THEN LinkLost is reported with offboard active, and setpoints stop
        assert lost.was_offboard and lost.silence_s >= 0.5
        assert not s.commanding
        sent_at_loss = s.stats.setpoints_sent
        await asyncio.sleep(0.2)
        assert s.stats.setpoints_sent == sent_at_loss
        # WHEN it returns THEN the policy decides, and offboard is re-entered only if allowed
        restored, seen = await _wait_for_event(s, LinkRestored, 5.0)
        assert restored.action.split()[0] == action
        deadline = time.monotonic() + 4.0
        while time.monotonic() < deadline and s.state.mode != final_mode:
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        stop.set()
        await streamer
        assert s.state.mode == final_mode
    assert peer.summary()["offboard_requests"] == offboard_requests


async def test_reconnect_policy_acts_without_a_fresh_heartbeat(peer_factory):
    # GIVEN an autopilot that, after a 1 s silence, sends telemetry but no HEARTBEAT for 3 s
    peer = peer_factory("--silence-at-s", "0.5", "--silence-for-s", "1.0", "--no-heartbeat-after-silence-s", "3")
    async with Px4Session(_config(peer.port, reconnect_heartbeat_wait_s=0.5, mode_confirm_timeout_s=0.5)) as s:
        await s.wait_ready(10.0)
        stop = asyncio.Event()
        streamer = asyncio.create_task(_stream(s, stop))
        await asyncio.sleep(0.3)
        await s.start_offboard()
        await _wait_for_event(s, LinkLost, 3.0)
        heartbeats_at_loss = s.state.heartbeats
        # WHEN the link returns THEN the policy acts after reconnect_heartbeat_wait_s on the last known mode
        restored, _ = await _wait_for_event(s, LinkRestored, 3.0)
        assert s.state.heartbeats == heartbeats_at_loss
        assert restored.mode == PX4_OFFBOARD and restored.action == "hold: commanded AUTO.LOITER"
        stop.set()
        await streamer
        assert not s.commanding

async def test_garbage_from_the_peer_is_counted_and_survived(peer_factory):
    # GIVEN an autopilot that sends a garbage datagram with every telemetry burst
    peer = peer_factory("--garbage")
    async with Px4Session(_config(peer.port)) as s:
        # WHEN connecting and reading telemetry THEN all works and the garbage is counted
        await s.wait_ready(10.0)
        n = 0
        async for _ in s.telemetry():
            n += 1
            if n == 10:
                break
        assert s.transport.stats.rx_bad_packets >= 10
        ack = await s.set_message_interval(30, 50.0)
        assert ack.accepted



async def test_link_closed_under_the_session_is_reported_not_crashed(peer_factory):
    # GIVEN a connected session
    peer = peer_factory()
    async with Px4Session(_config(peer.port, command_timeout_s=0.1)) as s:
        await s.wait_ready(10.0)
        events = []
        s.add_event_callback(events.append)
        # WHEN its socket is closed underneath it
        await s.transport.close()
        lost, _ = await _wait_for_event(s, LinkLost, 3.0)
        # THEN link loss is reported (to the queue and the callback), setpoints are dropped,
        # and commands fail at once with a clear error
        assert events and events[0] == lost and not s.commanding
        assert s.send_attitude_target(0, LEVEL_Q, 0.5) is False
        with pytest.raises(SessionError, match="is closed"):
            await s.arm()


async def test_wait_for_a_vehicle_state(peer_factory):
    # GIVEN a connected, disarmed vehicle WHEN waiting for "armed" after arming THEN it is seen in HEARTBEAT;
    # a condition that never holds times out with False
    peer = peer_factory()
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        assert await s.wait_for(lambda st: st.armed, 0.2) is False
        await s.arm()
        assert await s.wait_for(lambda st: st.armed, 3.0) is True
        await s.disarm()
        assert await s.wait_for(lambda st: not st.armed, 3.0) is True

# ====================================================================== against the SITL stub
@contextlib.asynccontextmanager
async def _stub_session(tmp_path: Path, *stub_args: str, **cfg_kw):
    """The real stub process on free ports, speaking first to our udpin port, and a ready session."""
    from sitl_stub.launch import StubProcess, free_udp_port

    bind, peer = free_udp_port(), free_udp_port()
    args = ["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--seed", "3", *stub_args]
    async with StubProcess(args) as stub:
        cfg = SessionConfig(url=f"udpin:127.0.0.1:{peer}", tlog_path=str(tmp_path / "companion.tlog"), **cfg_kw)
        async with Px4Session(cfg) as session:
            await session.wait_ready(30.0)
            yield stub, session


async def _arm_stream_offboard(s: Px4Session) -> Callable:
    """100 Hz streams, arm, answer every position with a level hover setpoint, enter OFFBOARD."""
    await s.set_message_interval(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100.0)
    await s.set_message_interval(mavlink2.MAVLINK_MSG_ID_ATTITUDE, 100.0)
    await s.arm()

    def answer(sample) -> None:
        s.send_attitude_target(sample.time_boot_ms, LEVEL_Q, 0.5)

    s.add_telemetry_callback(answer)
    deadline = time.monotonic() + 10.0
    while s.stats.setpoints_sent < 20 and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    await s.start_offboard()
    return answer


def _tlog_messages(path: Path, kind: str) -> list:
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (m := log.recv_match(type=kind)) is not None:
        out.append(m)
    return out


@pytest.mark.parametrize("clock,link_loss_timeout_s", [([], 0.5), (["--lockstep"], 2.0)], ids=["realtime", "lockstep"])
async def test_stub_handshake_stream_and_failsafe(tmp_path, clock, link_loss_timeout_s):
    # GIVEN the SITL stub (real time, or lockstep: silent for up to 1 s while it waits for setpoints,
    # so the link-loss timeout must be longer) and a ready session
    async with _stub_session(tmp_path, *clock, link_loss_timeout_s=link_loss_timeout_s) as (_stub, s):
        assert s.state.mode == PX4_POSCTL and not s.state.armed
        # WHEN we ask for 100 Hz telemetry, arm, stream and start offboard
        answer = await _arm_stream_offboard(s)
        # THEN HEARTBEAT confirms OFFBOARD, armed
        assert s.state.mode == PX4_OFFBOARD and s.state.armed and s.offboard_active
        samples = []
        async for sample in s.telemetry():
            samples.append(sample)
            if len(samples) == 100:
                break
        steps = [b.time_boot_ms - a.time_boot_ms for a, b in zip(samples, samples[1:])]
        assert all(step > 0 for step in steps) and statistics.median(steps) == 10
        assert samples[-1].attitude is not None
        grab = await s.send_gripper(True)
        assert grab.accepted
        # WHEN we stop streaming (the stub's offboard-loss failsafe after COM_OF_LOSS_T)
        s.remove_telemetry_callback(answer)
        fs, seen = await _wait_for_event(s, Failsafe, 10.0)
        # THEN the autopilot-initiated mode change is reported and commanding stops
        assert fs.old == PX4_OFFBOARD and fs.new != PX4_OFFBOARD
        assert any(isinstance(e, ModeChanged) and not e.requested and e.new == fs.new for e in seen)
        assert not s.commanding and s.send_attitude_target(0, LEVEL_Q, 0.5) is False
        assert s.stats.link_losses == 0
    # AND the companion's tlog holds our attitude setpoints with body rates ignored
    targets = _tlog_messages(tmp_path / "companion.tlog", "SET_ATTITUDE_TARGET")
    assert len(targets) >= 100 and {t.type_mask for t in targets} == {7}
    assert {(t.target_system, t.target_component) for t in targets} == {(1, 1)}


@pytest.mark.parametrize("cut", ["stub-cut", "sigstop"])
async def test_stub_link_loss_and_default_policy(tmp_path, cut):
    # GIVEN offboard flight against the real-time stub, the link cut for 2 s a little later
    stub_args = ["--cut-at-s", "6", "--cut-for-s", "2"] if cut == "stub-cut" else []
    async with _stub_session(tmp_path, *stub_args) as (stub, s):
        await _arm_stream_offboard(s)
        # WHEN the link dies (the stub's own cut, or the stub process frozen with SIGSTOP)
        if cut == "sigstop":
            await asyncio.sleep(0.5)
            os.kill(stub.pid, signal.SIGSTOP)
            try:
                lost, _ = await _wait_for_event(s, LinkLost, 5.0)
                sent_at_loss = s.stats.setpoints_sent
                await asyncio.sleep(2.0)
            finally:
                os.kill(stub.pid, signal.SIGCONT)
        else:
            lost, _ = await _wait_for_event(s, LinkLost, 15.0)
            sent_at_loss = s.stats.setpoints_sent
        # THEN LinkLost is reported during offboard and commanding stops
        assert lost.was_offboard and lost.silence_s >= s.config.link_loss_timeout_s
        assert not s.commanding
        # WHEN the link returns THEN the default policy holds: offboard is not re-entered
        restored, _ = await _wait_for_event(s, LinkRestored, 10.0)
        assert restored.action.startswith("hold") and restored.outage_s >= 1.0
        assert s.stats.setpoints_sent == sent_at_loss
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and s.state.mode == PX4_OFFBOARD:
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.5)  # a chance for a wrong resume to show
        assert s.state.mode != PX4_OFFBOARD and not s.offboard_active and not s.commanding
    # AND the tlog shows a single OFFBOARD request: the one of the handshake
    set_modes = [m for m in _tlog_messages(tmp_path / "companion.tlog", "COMMAND_LONG")
                 if m.command == 176 and m.param2 == 6.0 and m.get_srcComponent() == 191]
    assert {m.confirmation for m in set_modes} == {0}



@pytest.mark.parametrize("gripper_ack", ["immediate", "px4"])
async def test_stub_gripper_acks(tmp_path, gripper_ack):
    # GIVEN the stub acking DO_GRIPPER at once, or as real PX4 (IN_PROGRESS, then ACCEPTED when done)
    async with _stub_session(tmp_path, "--gripper-ack", gripper_ack, command_timeout_s=0.2) as (_stub, s):
        # WHEN we grab and release THEN both end ACCEPTED, each sent once (no resend after IN_PROGRESS)
        grab = await s.send_gripper(True)
        release = await s.send_gripper(False)
        assert grab.accepted and release.accepted and grab.attempts == 1 and release.attempts == 1
    grips = [m for m in _tlog_messages(tmp_path / "companion.tlog", "COMMAND_LONG") if m.command == 211]
    assert [m.param2 for m in grips] == [1.0, 0.0]
    acks = [m.result for m in _tlog_messages(tmp_path / "companion.tlog", "COMMAND_ACK") if m.command == 211]
    assert (5 in acks) == (gripper_ack == "px4") and acks.count(0) == 2

if __name__ == "__main__":
    raise SystemExit(_peer_main(sys.argv[1:]))


# ====================================================================== lossy links and strangers
async def test_lost_acks_are_confirmed_by_heartbeat_state(peer_factory):
    # GIVEN an autopilot that acts on every command but whose ACKs are all lost
    peer = peer_factory("--lose-acks")
    async with Px4Session(_config(peer.port, command_timeout_s=0.2)) as s:
        await s.wait_ready(10.0)
        # WHEN arming and switching to AUTO.LOITER
        arm = await s.arm()
        mode = await s.set_mode(PX4_AUTO_LOITER)
        # THEN both succeed because HEARTBEAT shows the requested state, and that is counted
        assert arm.accepted and mode.accepted and s.state.armed and s.state.mode == PX4_AUTO_LOITER
        assert s.stats.commands_confirmed_by_state == 2
        # AND SET_MESSAGE_INTERVAL without an ACK is a warning, not an error (the default stream flows)
        assert await s.set_message_interval(32, 50.0) is None
        assert s.stats.message_interval_failures == 1
        with pytest.raises(CommandTimeout, match="SET_MESSAGE_INTERVAL"):
            await s.set_message_interval(32, 50.0, required=True)


async def test_retries_back_off_within_the_total_bound(peer_factory):
    # GIVEN an autopilot that never answers WHEN a command is sent with the defaults
    peer = peer_factory("--drop-acks", "100")
    async with Px4Session(_config(peer.port, command_timeout_s=0.5, command_total_s=5.0)) as s:
        await s.wait_ready(10.0)
        with pytest.raises(CommandTimeout) as info:
            await s.command_checked(31010, 1.0)
    # THEN it was resent with growing waits (0.5, 0.75, 1.125, 1.69 s, then what is left of the 5 s):
    # 5 sends on an idle machine, never more than 5 (8 would fit with fixed 0.5 s waits), never fewer than 3
    sends = [c for c in peer.summary()["commands"] if c[0] == 31010]
    assert 3 <= len(sends) <= 5
    assert f"after {len(sends)} attempt(s)" in str(info.value)
    assert [c[1] for c in sends] == list(range(len(sends)))


async def test_a_strangers_heartbeat_does_not_steal_the_link(peer_factory):
    # GIVEN a session locked onto its autopilot
    peer = peer_factory()
    async with Px4Session(_config(peer.port)) as s:
        await s.wait_ready(10.0)
        locked = s.transport.peer
        mode = s.state.mode
        # WHEN a stranger sends PX4 HEARTBEATs as system 1 claiming AUTO.LAND and armed
        codec = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            for _ in range(20):
                hb = codec.heartbeat_encode(2, mavlink2.MAV_AUTOPILOT_PX4, 129, 4 << 16 | 6 << 24, 4)
                stranger.sendto(hb.pack(codec), ("127.0.0.1", peer.port))
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)
        # THEN the state still comes from the autopilot, replies still go to it, the drops are counted
        assert s.state.mode == mode and not s.state.armed
        assert s.transport.peer == locked
        assert s.stats.rx_foreign_dropped >= 20
