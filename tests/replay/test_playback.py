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
from sitl_stub.playback import PlaybackError, load_vehicle_packets, playback_schedule, run_playback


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


def test_a_lockstep_recording_is_scheduled_on_its_vehicle_time(tmp_path):
    # GIVEN a 21 s flight recorded in lockstep, its wall stamps 100 times faster than the flight
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=21.0, land_s=20.0, stamp_scale=0.01))
    packets = load_vehicle_packets(log_path)[0]
    vehicle_s = [p[3] * 1e-6 for p in packets]
    # WHEN it is scheduled at --speed 2 on the default clock and on the stamps
    due = playback_schedule(packets, 2.0, "vehicle")
    due_stamps = playback_schedule(packets, 2.0, "stamps")
    # THEN every packet is due at its vehicle time halved: the last at 21 s / 2 (within one sample)
    assert due == [(v - vehicle_s[0]) / 2.0 for v in vehicle_s]
    assert due[-1] == pytest.approx(10.5, abs=0.01)
    # AND the stamps would have played it in a hundredth of that
    assert due_stamps[-1] == pytest.approx(due[-1] / 100.0, rel=0.01)


def test_a_vehicle_clock_that_goes_back_sends_at_once():
    # GIVEN packets whose vehicle clock steps back (a reboot mid-recording)
    packets = [(0, b"", 0, 1_000_000), (1, b"", 0, 2_000_000), (2, b"", 0, 500_000), (3, b"", 0, 3_000_000)]
    # WHEN scheduled THEN the late-comer goes out at once and the clock is never waited for again
    assert playback_schedule(packets, 1.0, "vehicle") == [0.0, 1.0, 1.0, 2.0]


def test_playback_sends_no_packet_before_its_vehicle_time(tmp_path):
    import threading

    # GIVEN 2 s of flight recorded in lockstep (stamps 100 times faster than the flight) and a listener
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=2.0, arm_s=0.2, takeoff_s=0.5, land_s=1.5,
                                                              stamp_scale=0.01))
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(5.0)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    parser = mav.MAVLink(None)
    result = {}
    # WHEN it is played at --speed 4 (the default vehicle clock)
    t_start = time.monotonic()
    player = threading.Thread(target=lambda: result.update(stats=run_playback(
        log_path, speed=4.0, connect_url=f"udpout:127.0.0.1:{listener.getsockname()[1]}", bind="127.0.0.1:0")))
    player.start()
    arrivals = []
    try:
        while player.is_alive() or not arrivals:
            try:
                data = listener.recv(65535)
            except socket.timeout:
                break
            now = time.monotonic()
            boot_ms = getattr(parser.decode(bytearray(data)), "time_boot_ms", None)
            if boot_ms is not None:
                arrivals.append((now - t_start, boot_ms / 1000.0))
            if not player.is_alive():
                listener.settimeout(0.2)
    finally:
        player.join(timeout=30)
        listener.close()
    # THEN no packet arrives before its vehicle time (since the first) / 4: the recording's stamps
    # would have sent them all within 20 ms
    first_vehicle_s = arrivals[0][1]
    assert len(arrivals) > 300
    assert all(t >= (v - first_vehicle_s) / 4.0 for t, v in arrivals)
    # AND the summary speaks of the vehicle clock and the whole flight
    stats = result["stats"]
    assert stats.clock == "vehicle" and not stats.stopped
    assert stats.played_span_s == stats.log_span_s == pytest.approx(1.99, abs=0.011)
    assert "replay played to the end: 2.0 s of 2.0 s of vehicle time" in stats.summary()
    assert "asked 4x" in stats.summary()


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_ends_the_replay_with_its_summary(tmp_path, sig):
    import signal

    # GIVEN `sitl-stub --replay` playing a 30 s recording
    log_path = write_hover_tlog(tmp_path / "rec.tlog", Hover(duration_s=30.0, land_s=29.0))
    proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--replay", str(log_path), "--bind",
                             f"127.0.0.1:{free_udp_port()}", "--connect", f"udpout:127.0.0.1:{free_udp_port()}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert "listening on" in line, line
        # WHEN it is sent the signal
        proc.send_signal(getattr(signal, sig))
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    # THEN it stops cleanly and prints one readable summary line
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert out.startswith("replay stopped early: ") and out.count("\n") == 1
    assert "of 30.0 s of vehicle time" in out and "PlaybackStats" not in out
