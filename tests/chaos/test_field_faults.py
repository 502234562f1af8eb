"""Faults a field flight meets, flown against the real-time stub and judged from its truth.

A relay on loopback stands between the stub and the companion (both talk to it as to each
other, so it *is* the peer address each side locked onto) and forges packets from there: a
LOCAL_POSITION_NED 10 s in the past or the future, a forced disarm, a HEARTBEAT in POSCTL. This is
what a spoofer on an unsigned link can do. Each flight is bounded by the mission itself, the stub's
``--duration-s`` or the flight's wall timeout.
"""

from __future__ import annotations

import asyncio
import dataclasses

import pytest
from pymavlink.dialects.v20 import common as ml

from companion.control.pipeline import config_for_mode
from companion.flight import FlightOptions, FlightResult, fly
from lab.udpflight import StubSettings
from sitl_stub.launch import StubProcess, free_udp_port
from test_link_chaos import BOX_KG, _fly, _truth

#: Vehicle-time budget from a forced disarm to the flight's end (the requirement).
DISARM_END_BUDGET_S = 1.0


class _Relay(asyncio.DatagramProtocol):
    """Forwards datagrams between the stub and the companion and forges packets in either direction."""

    def __init__(self, companion_port: int) -> None:
        self.companion = ("127.0.0.1", companion_port)
        self.stub_addr: tuple | None = None
        self.to_companion: asyncio.DatagramTransport | None = None   # its address is the "stub" the companion hears
        self.to_stub: asyncio.DatagramTransport | None = None        # its address is the "companion" the stub hears
        self.parser = ml.MAVLink(None)
        self.parser.robust_parsing = True
        self.uplink = ml.MAVLink(None)
        self.uplink.robust_parsing = True
        self.forger = ml.MAVLink(None, srcSystem=1, srcComponent=1)
        self.last_position: ml.MAVLink_local_position_ned_message | None = None
        self.grab_vehicle_ms: int | None = None
        self.withhold_positions = False
        self.withhold_all = False

    # the side that faces the stub
    def stub_datagram(self, data: bytes, addr: tuple) -> None:
        self.stub_addr = addr
        positions = 0
        for m in self.parser.parse_buffer(data) or []:
            if m.get_type() == "LOCAL_POSITION_NED":
                self.last_position = m
                positions += 1
        if not (positions and self.withhold_positions) and not self.withhold_all:
            self.to_companion.sendto(data, self.companion)

    # the side that faces the companion
    def companion_datagram(self, data: bytes) -> None:
        for m in self.uplink.parse_buffer(data) or []:
            if (m.get_type() == "COMMAND_LONG" and m.command == ml.MAV_CMD_DO_GRIPPER and m.param2 == 1
                    and self.grab_vehicle_ms is None and self.last_position is not None):
                self.grab_vehicle_ms = self.last_position.time_boot_ms
        if self.stub_addr is not None:
            self.to_stub.sendto(data, self.stub_addr)

    def forge_to_companion(self, msg) -> None:
        self.to_companion.sendto(bytes(msg.pack(self.forger)), self.companion)
        self.forger.seq = (self.forger.seq + 1) & 0xFF

    def forge_to_stub(self, msg) -> None:
        codec = ml.MAVLink(None, srcSystem=1, srcComponent=191)
        self.to_stub.sendto(bytes(msg.pack(codec)), self.stub_addr)

    async def carrying_for(self, vehicle_s: float) -> int:
        """Wait until ``vehicle_s`` of vehicle time after the grab command; the vehicle time then, ms."""
        while True:
            p = self.last_position
            if self.grab_vehicle_ms is not None and p is not None and p.time_boot_ms >= self.grab_vehicle_ms + 1000 * vehicle_s:
                return p.time_boot_ms
            await asyncio.sleep(0.01)


class _Side(asyncio.DatagramProtocol):
    def __init__(self, handler) -> None:
        self.handler = handler

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.handler(data, addr)


async def _fly_relayed(tmp_path, stub: StubSettings, during, **opts) -> tuple[FlightResult, dict, str, _Relay]:
    """Fly the cdob mission through the relay; ``during(relay)`` runs alongside."""
    loop = asyncio.get_running_loop()
    stub_port, relay_port, companion_port = free_udp_port(), free_udp_port(), free_udp_port()
    relay = _Relay(companion_port)
    relay.to_companion, _ = await loop.create_datagram_endpoint(
        lambda: _Side(lambda d, _a: relay.companion_datagram(d)), local_addr=("127.0.0.1", 0))
    relay.to_stub, _ = await loop.create_datagram_endpoint(
        lambda: _Side(relay.stub_datagram), local_addr=("127.0.0.1", relay_port))
    truth = tmp_path / "truth.csv"
    args = stub.args(stub_port, relay_port) + ["--truth-csv", str(truth)]
    options = FlightOptions(mode="cdob", pipeline=config_for_mode("cdob"),
                            connect_url=f"udpin:127.0.0.1:{companion_port}", wall_timeout_s=120.0, **opts)
    proc = StubProcess(args).start()
    side = asyncio.create_task(during(relay))
    try:
        result = await fly(options)
    finally:
        side.cancel()
        await asyncio.gather(side, return_exceptions=True)
        log = proc.stderr_text()
        proc.stop()
        proc.cleanup()
        relay.to_companion.close()
        relay.to_stub.close()
    return result, _truth(truth), log, relay


def _forged_position(relay: _Relay, shift_ms: int) -> ml.MAVLink_local_position_ned_message:
    p = relay.last_position
    return ml.MAVLink_local_position_ned_message((p.time_boot_ms + shift_ms) % 2**32, p.x, p.y, p.z, p.vx, p.vy, p.vz)


@pytest.mark.slow
async def test_forged_past_and_future_samples_cost_one_sample_each_and_the_mission_completes(tmp_path):
    # GIVEN a real-time flight on an unsigned link carrying the box
    async def forge(relay: _Relay) -> None:
        await relay.carrying_for(2.0)
        # WHEN a LOCAL_POSITION_NED 10 s in the past comes from the stub's own address, then one 10 s ahead
        relay.forge_to_companion(_forged_position(relay, -10_000))
        await relay.carrying_for(4.0)
        relay.forge_to_companion(_forged_position(relay, +10_000))

    result, truth, _log, relay = await _fly_relayed(tmp_path, StubSettings(lockstep=False, seed=3, payload_mass_kg=BOX_KG),
                                                   forge)
    # THEN exactly the two forged samples were dropped, and the mission completed without a failsafe
    assert relay.grab_vehicle_ms is not None
    st = result.stats
    assert st["rx_time_jumps"] == 2 and st["rx_time_resyncs"] == 0, st
    assert result.phase == "done" and result.metrics["delivered"], (result.phase, result.reason)
    assert st["failsafes"] == 0
    assert not truth["crashed"] and truth["final_alt_m"] < 0.05


def _end_event(result: FlightResult, code: str) -> float:
    """Vehicle time (s) of the mission event that ended the flight with ``code``."""
    return next(t for t, text in result.events if f": {code}:" in text)


@pytest.mark.slow
async def test_forced_disarm_ends_the_flight_as_external_disarm_within_a_second(tmp_path):
    # GIVEN a real-time flight on an unsigned link carrying the box
    sent_at_ms: list[int] = []

    async def disarm(relay: _Relay) -> None:
        sent_at_ms.append(await relay.carrying_for(2.0))
        # WHEN a forced MAV_CMD_COMPONENT_ARM_DISARM (21196) reaches the stub from the companion's address
        relay.forge_to_stub(ml.MAVLink_command_long_message(1, 1, ml.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                            0.0, 21196.0, 0, 0, 0, 0, 0))

    stub = StubSettings(lockstep=False, seed=5, payload_mass_kg=BOX_KG, extra_args=("--duration-s", "60"))
    result, _truth_, _log, _relay = await _fly_relayed(tmp_path, stub, disarm)
    # THEN the flight ends named external_disarm (metrics and events), within 1 s of vehicle time
    assert result.end_reason == "external_disarm" and result.metrics["reason"] == "external_disarm", result.reason
    assert result.phase == "failed" and "unplanned ground contact" not in result.reason
    assert _end_event(result, "external_disarm") - sent_at_ms[0] / 1000.0 <= DISARM_END_BUDGET_S
    assert result.exit_code == 1


@pytest.mark.soak  # over 20 s; the forced disarm's test covers an external end in the default run
@pytest.mark.slow
async def test_spoofed_posctl_heartbeat_is_named_a_mode_change_by_someone_else(tmp_path):
    # GIVEN a real-time flight carrying the box
    async def spoof(relay: _Relay) -> None:
        await relay.carrying_for(2.0)
        # WHEN a HEARTBEAT in POSCTL comes from the stub's address (the vehicle itself stays in OFFBOARD)
        relay.forge_to_companion(ml.MAVLink_heartbeat_message(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_PX4, 129,
                                                              3 << 16, ml.MAV_STATE_ACTIVE, 3))

    stub = StubSettings(lockstep=False, seed=6, payload_mass_kg=BOX_KG, extra_args=("--duration-s", "45"))
    result, truth, _log, _relay = await _fly_relayed(tmp_path, stub, spoof)
    # THEN the flight ends named external_mode_change, and the vehicle (its own failsafe) did not crash
    assert result.end_reason == "external_mode_change", result.reason
    assert "POSCTL" in result.reason
    assert not truth["crashed"]


@pytest.mark.soak  # over 20 s; the forced disarm's test covers an external end in the default run
@pytest.mark.slow
async def test_a_failsafe_seen_without_telemetry_ends_the_flight_at_once(tmp_path):
    # GIVEN a real-time flight carrying the box
    async def starve(relay: _Relay) -> None:
        await relay.carrying_for(2.0)
        # WHEN every LOCAL_POSITION_NED is withheld from then on (the setpoints stop, the stub fails safe)
        relay.withhold_positions = True

    stub = StubSettings(lockstep=False, seed=7, payload_mass_kg=BOX_KG, extra_args=("--duration-s", "45"))
    result, truth, _log, _relay = await _fly_relayed(tmp_path, stub, starve)
    # THEN the companion, which heard the failsafe, ends named failsafe long before its wall timeout
    # (the stub's 45 s ends the flight otherwise: autopilot_lost)
    assert result.end_reason == "failsafe", (result.end_reason, result.reason)
    assert not truth["crashed"]


@pytest.mark.slow
async def test_a_cut_shorter_than_com_of_loss_t_mid_carry_completes_the_mission(tmp_path):
    # GIVEN a real-time flight whose link is cut both ways for 0.8 s at t = 9 s (carrying the box);
    # the stub's COM_OF_LOSS_T is 1 s, which the companion reads from it
    stub = StubSettings(lockstep=False, seed=4, payload_mass_kg=BOX_KG, extra_args=("--cut-at-s", "9", "--cut-for-s", "0.8"))
    # WHEN it flies
    result, truth, log = await _fly(tmp_path, stub)
    # THEN no link loss was declared, the autopilot never failed safe, and the mission completed
    assert result.metrics["offboard_loss_s"] == 1.0 and result.metrics["offboard_loss_read"]
    assert result.stats["link_losses"] == 0 and result.stats["failsafes"] == 0, result.stats
    assert not any("failsafe" in t.lower() for t in result.statustexts), result.statustexts
    assert result.phase == "done" and result.metrics["delivered"], (result.phase, result.reason)
    assert not truth["crashed"] and truth["final_alt_m"] < 0.05


@pytest.mark.slow
async def test_a_two_second_cut_hands_over_and_reports_the_box_still_attached(tmp_path):
    # GIVEN a real-time flight whose link is cut for 2 s at t = 9 s, carrying the box, policy hold;
    # the stub runs 40 s in all (its hold hovers until then)
    stub = StubSettings(lockstep=False, seed=4, payload_mass_kg=BOX_KG,
                        extra_args=("--cut-at-s", "9", "--cut-for-s", "2", "--duration-s", "40"))
    # WHEN it flies
    result, truth, _log = await _fly(tmp_path, stub)
    # THEN the companion handed over after COM_OF_LOSS_T, did not resume, and watched the hovering
    # vehicle until the stub ended (not 30 s and out), saying the box is still attached
    assert result.phase == "handed_back" and result.end_reason == "link_lost", (result.end_reason, result.reason)
    m = result.metrics
    assert m["box_attached"] is True
    assert any("box is still attached" in text for _t, text in result.events)
    assert m["after_handback"]["watched"] and m["after_handback"]["ended"] == "autopilot lost", m["after_handback"]
    # (truth) the vehicle was still in the air, carrying the box, when the stub stopped
    assert not truth["crashed"] and truth["final_alt_m"] > 0.5


@pytest.mark.soak  # over 20 s; the short cut's test flies the held setpoint in the default run
@pytest.mark.slow
async def test_a_telemetry_gap_keeps_the_held_setpoint_streaming(tmp_path):
    # GIVEN a real-time flight carrying the box
    async def gap(relay: _Relay) -> None:
        await relay.carrying_for(2.0)
        # WHEN the downlink alone goes silent for 0.9 s (the setpoints would still reach the stub)
        relay.withhold_all = True
        await asyncio.sleep(0.9)
        relay.withhold_all = False

    stub = StubSettings(lockstep=False, seed=8, payload_mass_kg=BOX_KG, extra_args=("--duration-s", "60"))
    result, truth, _log, _relay = await _fly_relayed(tmp_path, stub, gap)
    # THEN the held setpoint streamed through the gap, the stub never failed safe, the mission completed
    assert result.metrics["gap_keepalives"] > 0
    assert result.stats["link_losses"] == 0 and result.stats["failsafes"] == 0, result.stats
    assert result.phase == "done" and result.metrics["delivered"], (result.phase, result.reason)
    assert not truth["crashed"]
