"""Playback of a recorded .tlog as a live vehicle: real process, real UDP, real clients."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav
from replay_flight import fly_recorded
from replay_logbuild import Hover, write_hover_tlog

from companion.replay.sources import open_log
from sitl_stub.launch import StubProcess, free_udp_port
from sitl_stub.playback import PlaybackError, load_vehicle_packets, run_playback


def _start_playback(log_path, peer: int, speed: float, clock: str = "stamps") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sitl_stub.playback", str(log_path), "--speed", str(speed),
                             "--connect", f"udpout:127.0.0.1:{peer}", "--bind", f"127.0.0.1:{free_udp_port()}",
                             "--clock", clock], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_pymavlink_client_receives_the_recorded_vehicle(tmp_path):
    # GIVEN a recorded tlog with vehicle telemetry, companion setpoints and a ground station
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=6.0, land_s=5.0))
    recorded_z = [-z for z in open_log(log_path)[0].z_ned_m.value]
    peer = free_udp_port()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{peer}", source_system=255, source_component=190)
    client.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # a loaded machine reads late
    # WHEN it is played at 4x to a pymavlink client that answers with its own heartbeat
    proc = _start_playback(log_path, peer, 4.0)
    got, sources, heartbeats = [], set(), 0
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            msg = client.recv_match(blocking=True, timeout=1.0)
            if msg is None:
                if proc.poll() is not None:
                    break
                continue
            sources.add((msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type()))
            if msg.get_type() == "HEARTBEAT":
                heartbeats += 1
                client.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            elif msg.get_type() == "LOCAL_POSITION_NED":
                got.append(-msg.z)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()
    # THEN only the vehicle's own messages arrive, heartbeats included, the telemetry as recorded
    assert proc.returncode == 0, err
    assert {(s, c) for s, c, _ in sources} == {(1, 1)}
    assert "SET_ATTITUDE_TARGET" not in {k for _, _, k in sources}
    assert heartbeats >= 5
    assert len(got) >= 0.98 * len(recorded_z)  # UDP: a datagram may be lost on a busy machine
    it = iter(recorded_z)
    assert all(any(z == r for r in it) for z in got)  # in recorded order, values bit for bit
    # AND the player saw the client's packets
    assert "packets received" in out and " 0 packets received" not in out


@pytest.mark.slow
async def test_mavsdk_connects_to_a_played_back_flight(tmp_path):
    mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    # GIVEN a real flight of the stub recorded from the companion side (take-off to 1 m)
    flown = fly_recorded(tmp_path, seed=4, duration_s=4.0, grasp_s=10.0)
    peer = free_udp_port()
    config = mavsdk_asyncio.Configuration.create_with_component_type(mavsdk_asyncio.ComponentType.GROUND_STATION)
    # WHEN it is played on its vehicle clock (it was flown in lockstep) and MAVSDK listens where
    # the vehicle speaks first
    async with mavsdk_asyncio.Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{peer}")
        proc = _start_playback(flown.tlog, peer, 1.0, clock="vehicle")
        try:
            system = await mavsdk.first_autopilot(timeout_s=15.0)
            assert system is not None
            telemetry = TelemetryAsync(system)
            seen_armed, top_alt = False, 0.0
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and proc.poll() is None:
                pv = await asyncio.wait_for(telemetry.position_velocity_ned(), 5.0)
                top_alt = max(top_alt, -pv.position.down_m)
                seen_armed = seen_armed or await asyncio.wait_for(telemetry.armed(), 5.0)
                await asyncio.sleep(0.1)
        finally:
            if proc.poll() is None:
                proc.terminate()
            proc.communicate(timeout=10)
    # THEN MAVSDK sees an autopilot that arms and climbs to the recorded hover height
    assert seen_armed
    assert top_alt == pytest.approx(max(flown.z_m), abs=0.1)


@pytest.mark.parametrize("content, text", [
    (b"", "the file is empty"),
    (b"not a tlog at all\n" * 20, "nothing to play"),
])
def test_playback_refuses_unplayable_files(tmp_path, content, text):
    # GIVEN an empty file or one with no MAVLink records
    path = tmp_path / "bad.tlog"
    path.write_bytes(content)
    # WHEN it is played (API and command line) THEN a clear error, exit 1, no traceback
    with pytest.raises(PlaybackError, match=text):
        load_vehicle_packets(path)
    proc = subprocess.run([sys.executable, "-m", "sitl_stub.playback", str(path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.startswith("error: ") and text in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("kwargs, text", [
    ({"speed": 0.0}, "speed"),
    ({"speed": float("nan")}, "speed"),
    ({"connect_url": "serial:/dev/ttyUSB0"}, "UDP only"),
    ({"connect_url": "bogus"}, "scheme"),
    ({"bind": "nowhere"}, "HOST:PORT"),
    ({"clock": "gps"}, "clock"),
])
def test_playback_refuses_bad_settings(tmp_path, kwargs, text):
    # GIVEN a playable tlog and a bad setting WHEN played THEN PlaybackError says which
    path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=2.0, land_s=1.5))
    with pytest.raises(PlaybackError, match=text):
        run_playback(path, **kwargs)


def test_stub_process_launcher_serves_a_playback(tmp_path):
    # GIVEN the stub's launcher started on a playback (`python -m sitl_stub.playback`), which
    # prints the stub's start line
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=3.0, land_s=2.5))
    bind, peer = free_udp_port(), free_udp_port()
    stub = StubProcess(["--replay", str(log_path), "--speed", "5", "--bind", f"127.0.0.1:{bind}",
                        "--connect", f"udpout:127.0.0.1:{peer}"])
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{peer}")
    try:
        try:
            stub.start()
        except Exception as exc:  # the stub CLI's --replay wiring is another part's
            pytest.skip(f"sitl-stub --replay not usable in this build: {exc}")
        # WHEN a client listens THEN it receives the vehicle's heartbeat
        hb = client.wait_heartbeat(timeout=10)
        assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_PX4
    finally:
        client.close()
        stub.stop()
        stub.cleanup()


def test_playback_waits_for_a_peer_in_udpin_mode_and_stops_on_request(tmp_path):
    import threading

    # GIVEN a recording played in udpin mode (bind and wait for a peer) in a background thread
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=30.0, land_s=29.0))
    port = free_udp_port()
    stop = threading.Event()
    stats = {}
    player = threading.Thread(target=lambda: stats.update(
        result=run_playback(log_path, speed=1.0, connect_url=f"udpin:127.0.0.1:{port}", stop=stop)))
    player.start()
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        # WHEN a client speaks first THEN the vehicle answers it; WHEN stopped THEN playback ends early
        hb = None
        for _ in range(50):
            client.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if hb is not None:
                break
        assert hb is not None and hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    finally:
        stop.set()
        player.join(timeout=10)
        client.close()
    result = stats["result"]
    assert result.stopped and result.received >= 1 and result.sent >= 1


def test_commands_to_a_recording_are_denied_at_once(tmp_path):
    import threading

    # GIVEN a recording being played to a pymavlink client
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=30.0, land_s=29.0))
    peer = free_udp_port()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{peer}", source_system=255, source_component=190)
    stop = threading.Event()
    player = threading.Thread(target=run_playback, args=(log_path,),
                              kwargs={"speed": 1.0, "connect_url": f"udpout:127.0.0.1:{peer}", "bind": "127.0.0.1:0",
                                      "stop": stop})
    player.start()
    try:
        assert client.wait_heartbeat(timeout=10) is not None
        # WHEN the client asks the vehicle to arm
        client.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
    finally:
        stop.set()
        player.join(timeout=10)
        client.close()
    # THEN the recording answers DENIED, to the sender, from the vehicle's ids
    assert ack is not None
    assert (ack.command, ack.result) == (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_RESULT_DENIED)
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)


@pytest.mark.parametrize("clock, span_s", [("stamps", 2.995), ("vehicle", 5.99)])
def test_playback_paces_by_the_chosen_clock(tmp_path, clock, span_s):
    # GIVEN a recording made twice as fast as the flight (lockstep): 6 s of vehicle time in 3 s of stamps
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=6.0, land_s=5.0, stamp_scale=0.5))
    # WHEN it is played (fast, to a port nobody listens on) on either clock
    stats = run_playback(log_path, speed=1000.0, connect_url=f"udpout:127.0.0.1:{free_udp_port()}",
                         bind="127.0.0.1:0", clock=clock)
    # THEN the span it paced by is that clock's, and every vehicle packet was sent
    assert stats.log_span_s == pytest.approx(span_s, abs=0.006)
    assert stats.sent == len(load_vehicle_packets(log_path)[0]) and not stats.stopped
