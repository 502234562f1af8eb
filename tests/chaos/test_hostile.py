"""Hostile traffic against both ends: strangers, spoofed telemetry, unsigned and replayed packets.

Real stub processes and real sockets. An attacker that can spoof the partner's UDP source
address is played by sending from the partner's own socket; signing is what must stop it.
"""

from __future__ import annotations

import asyncio
import re
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as ml

from companion.flight import FlightOptions
from companion.control.pipeline import config_for_mode
from companion.mavlink.messages import SessionConfig
from companion.mavlink.session import Px4Session
from lab.udpflight import StubSettings, fly_against_stub
from mavkit.signing import read_key_file, setup_signing, write_key_file
from sitl_stub.launch import StubProcess, free_udp_port

LEVEL_Q = (1.0, 0.0, 0.0, 0.0)


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    return write_key_file(tmp_path / "link.key")


class Client:
    """A scripted ground-station client on one UDP socket; it can send signed or unsigned packets."""

    def __init__(self, stub_port: int, listen_port: int, key: bytes | None, sysid: int = 255) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", listen_port))
        self.sock.settimeout(0.2)
        self.dest = ("127.0.0.1", stub_port)
        self.signed = ml.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.plain = ml.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.rx = ml.MAVLink(None)
        self.rx.robust_parsing = True
        if key is not None:
            setup_signing(self.signed, key)
            setup_signing(self.rx, key)
        self.heartbeat: ml.MAVLink_heartbeat_message | None = None
        self.sent_signed: list[bytes] = []

    def send(self, msg, *, signed: bool = True) -> bytes:
        codec = self.signed if signed else self.plain
        buf = bytes(msg.pack(codec))
        codec.seq = (codec.seq + 1) & 0xFF
        self.sock.sendto(buf, self.dest)
        if signed:
            self.sent_signed.append(buf)
        return buf

    def replay(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.dest)

    def pump(self, seconds: float) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    self.heartbeat = m
                out.append(m)
        return out

    @property
    def armed(self) -> bool:
        return bool(self.heartbeat and self.heartbeat.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)

    def close(self) -> None:
        self.sock.close()


def _stub_stats(log: str) -> dict[str, int]:
    found = re.findall(r"'(\w+)': (\d+)", log.split("sitl-stub stopped", 1)[-1])
    return {k: int(v) for k, v in found}


def _arm_cmd(arm: bool, confirmation: int = 0):
    return ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, confirmation,
                                           1.0 if arm else 0.0, 21196.0, 0, 0, 0, 0, 0)


def test_signed_stub_rejects_unsigned_and_replayed_commands(key_file):
    # GIVEN a signed stub and a signed client that armed it and disarmed it again
    key = read_key_file(key_file)
    stub_port, client_port = free_udp_port(), free_udp_port()
    with StubProcess(["--bind", f"127.0.0.1:{stub_port}", "--connect", f"udpout:127.0.0.1:{client_port}",
                      "--signing-key", str(key_file)]) as stub:
        c = Client(stub_port, client_port, key)
        try:
            c.pump(1.5)
            assert c.heartbeat is not None, "no signed HEARTBEAT from the signed stub"
            arm_packet = c.send(_arm_cmd(True))
            c.pump(0.5)
            assert c.armed
            c.send(_arm_cmd(False))
            c.pump(0.5)
            assert not c.armed
            # WHEN the recorded signed ARM is replayed, and unsigned ARM / DO_SET_MODE / PARAM_SET arrive
            # from the same address (a spoofer)
            for _ in range(3):
                c.replay(arm_packet)
            c.send(_arm_cmd(True), signed=False)
            c.send(ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0), signed=False)
            c.send(ml.MAVLink_param_set_message(1, 1, b"COM_DISARM_LAND", -1.0, ml.MAV_PARAM_TYPE_REAL32),
                   signed=False)
            c.pump(1.0)
            # THEN the vehicle stays disarmed, and a signed ARM still works
            assert not c.armed
            c.send(_arm_cmd(True))
            c.pump(0.5)
            assert c.armed
        finally:
            c.close()
        stub.stop()
        stats = _stub_stats(stub.stderr_text())
    # AND every replayed or unsigned packet was dropped and counted
    assert stats["signature_rejected"] >= 6
    assert key.hex() not in stub.stderr_text()


def test_unsigned_client_gets_nothing_done_on_a_signed_stub(key_file):
    # GIVEN a signed stub WHEN an unsigned client (no key) commands it THEN no ACK ever comes
    stub_port, client_port = free_udp_port(), free_udp_port()
    with StubProcess(["--bind", f"127.0.0.1:{stub_port}", "--connect", f"udpout:127.0.0.1:{client_port}",
                      "--signing-key", str(key_file)]):
        c = Client(stub_port, client_port, None)
        try:
            c.send(_arm_cmd(True), signed=False)
            msgs = c.pump(1.5)
        finally:
            c.close()
    assert not [m for m in msgs if m.get_type() == "COMMAND_ACK"]


def test_stub_locks_onto_its_first_partner():
    # GIVEN an unsigned stub whose partner spoke first
    stub_port, partner_port, stranger_port = free_udp_port(), free_udp_port(), free_udp_port()
    with StubProcess(["--bind", f"127.0.0.1:{stub_port}", "--connect", f"udpout:127.0.0.1:{partner_port}"]) as stub:
        partner = Client(stub_port, partner_port, None)
        stranger = Client(stub_port, stranger_port, None, sysid=254)
        try:
            partner.send(ml.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), signed=False)
            partner.pump(0.5)
            # WHEN a stranger sends HEARTBEATs and a forced disarm
            for _ in range(5):
                stranger.send(ml.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), signed=False)
            stranger.send(_arm_cmd(False), signed=False)
            got_stranger = stranger.pump(1.0)
            got_partner = partner.pump(1.0)
        finally:
            partner.close()
            stranger.close()
        stub.stop()
        stats = _stub_stats(stub.stderr_text())
    # THEN the stream stays with the partner, the stranger hears nothing, its datagrams are counted
    assert not got_stranger
    assert any(m.get_type() == "HEARTBEAT" for m in got_partner)
    assert stats["foreign_dropped"] >= 6


class FakeAutopilot:
    """A scripted PX4 on one socket, talking to a companion's udpin port (signed when given a key)."""

    def __init__(self, companion_port: int, key: bytes | None) -> None:
        self.client = Client(companion_port, free_udp_port(), key, sysid=1)
        self.client.signed.srcComponent = self.client.plain.srcComponent = 1
        self.t_ms = 1000

    def heartbeat(self, *, signed: bool = True) -> None:
        self.client.send(ml.MAVLink_heartbeat_message(2, ml.MAV_AUTOPILOT_PX4, 0, 3 << 16, 3, 3), signed=signed)

    def position(self, t_ms: int, z: float, *, signed: bool = True) -> bytes:
        return self.client.send(ml.MAVLink_local_position_ned_message(t_ms, 0.0, 0.0, z, 0.0, 0.0, 0.0),
                                signed=signed)


async def _settle(seconds: float) -> None:
    await asyncio.sleep(seconds)


@pytest.mark.parametrize("signed", [False, True])
async def test_session_drops_spoofed_jumps_strangers_and_unsigned(signed, tmp_path):
    # GIVEN a companion session (signed or not) and a scripted autopilot feeding telemetry
    key = read_key_file(write_key_file(tmp_path / "k.key")) if signed else b""
    port = free_udp_port()
    cfg = SessionConfig(url=f"udpin:127.0.0.1:{port}", signing_key=key, link_loss_timeout_s=2.0,
                        autopilot_lost_s=3.0, tlog_path=str(tmp_path / "c.tlog"))
    ap = FakeAutopilot(port, key or None)
    stranger = FakeAutopilot(port, None)
    seen: list[int] = []
    async with Px4Session(cfg) as s:
        s.add_telemetry_callback(lambda t: seen.append(t.time_boot_ms))
        ap.heartbeat()
        await s.wait_ready(3.0)
        replayable = ap.position(1000, -1.0)
        ap.position(1010, -1.0)
        await _settle(0.1)
        # WHEN a 4e9 ms time jump comes from the autopilot's own address (signed: a compromised
        # stream), a stranger sends a spoofed position and HEARTBEAT as system 1, and (signed link)
        # unsigned and replayed positions come from the autopilot's address
        ap.position(4_000_000_000, -5.0)
        stranger.position(1020, -9.0, signed=False)
        stranger.heartbeat(signed=False)
        if signed:
            ap.position(1030, -7.0, signed=False)
            ap.client.replay(replayable)
        ap.position(1040, -1.0)
        await _settle(0.2)
        st = s.stats
    stranger.client.close()
    ap.client.close()
    # THEN only the genuine samples reached the control loop, and each drop was counted
    assert seen == [1000, 1010, 1040]
    assert st.rx_time_jumps == 1
    assert st.rx_foreign_dropped >= 2
    if signed:
        assert st.rx_unsigned_dropped >= 2
    assert key.hex() not in (tmp_path / "c.tlog").read_bytes().hex() or not key


@pytest.mark.slow
def test_signed_mission_completes_with_both_ends_signing(key_file):
    # GIVEN a signed stub and a signed companion flying the cdob mission with a 0.5 kg box
    key = read_key_file(key_file)
    stub = StubSettings(seed=3, payload_mass_kg=0.5, extra_args=("--signing-key", str(key_file)))
    options = FlightOptions(mode="cdob", pipeline=config_for_mode("cdob"), signing_key=key)
    # WHEN it flies
    result, log = asyncio.run(fly_against_stub(options, stub))
    # THEN the mission completes over the signed link and the key is in no log
    assert result.phase == "done" and not result.crashed
    assert result.stats["rx_unsigned_dropped"] == 0
    assert key.hex() not in log
