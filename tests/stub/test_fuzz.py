"""Whatever a peer sends, the stub neither crashes nor stops answering (property tests)."""

from __future__ import annotations

import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from sitl_stub.params import StubParams
from sitl_stub.server import ServerConfig, StubEndpoint

_CODEC = mav.MAVLink(None, srcSystem=255, srcComponent=190)
_floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
_u8 = st.integers(0, 255)

_valid_messages = st.one_of(
    st.builds(lambda tc, c, p: mav.MAVLink_command_long_message(tc[0], tc[1], c, 0, *p),
              st.tuples(st.sampled_from([0, 1, 2]), st.sampled_from([0, 1, 5])),
              st.one_of(st.sampled_from([400, 176, 511, 512, 520, 410, 211, 21, 22]), st.integers(0, 65535)),
              st.lists(_floats, min_size=7, max_size=7)),
    st.builds(lambda c, p, xy, z: mav.MAVLink_command_int_message(1, 1, 0, c, 0, 0, *p, *xy, z),
              st.sampled_from([400, 176, 211, 512, 1]), st.lists(_floats, min_size=4, max_size=4),
              st.tuples(st.integers(-2**31, 2**31 - 1), st.integers(-2**31, 2**31 - 1)), _floats),
    st.builds(lambda m, q, r, t: mav.MAVLink_set_attitude_target_message(0, 1, 1, m, q, *r, t),
              _u8, st.lists(_floats, min_size=4, max_size=4), st.lists(_floats, min_size=3, max_size=3), _floats),
    st.builds(lambda n, v, t: mav.MAVLink_param_set_message(1, 1, n, v, t),
              st.sampled_from([b"COM_OF_LOSS_T", b"COM_OBL_RC_ACT", b"NOPE", b"MPC_THR_HOVER", b""]), _floats, _u8),
    st.builds(lambda n, i: mav.MAVLink_param_request_read_message(1, 1, n, i),
              st.binary(max_size=16), st.integers(-32768, 32767)),
    st.builds(lambda b, c: mav.MAVLink_set_mode_message(1, b, c), _u8, st.integers(0, 2**32 - 1)),
    st.builds(lambda a, b: mav.MAVLink_timesync_message(a, b), st.integers(-2**63, 2**63 - 1),
              st.integers(-2**63, 2**63 - 1)),
    st.just(mav.MAVLink_param_request_list_message(1, 1)),
    st.just(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)),
)


def _pack(msg) -> bytes:
    return bytes(msg.pack(_CODEC))


@st.composite
def _datagrams(draw) -> bytes:
    kind = draw(st.sampled_from(["valid", "flip", "truncate", "crc", "random", "concat", "v1"]))
    if kind == "random":
        return draw(st.binary(min_size=0, max_size=300))
    packet = bytearray(_pack(draw(_valid_messages)))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(packet) - 1))
            packet[i] ^= 1 << draw(st.integers(0, 7))
    elif kind == "truncate":
        packet = packet[:draw(st.integers(0, len(packet) - 1))]
    elif kind == "crc":
        packet[-1] ^= 0xFF
    elif kind == "concat":
        packet += _pack(draw(_valid_messages)) + draw(st.binary(max_size=20))
    elif kind == "v1":
        packet[0] = 0xFE  # a MAVLink 2 body behind a MAVLink 1 marker
    return bytes(packet)


class _Wire:
    def __init__(self) -> None:
        self.codec = mav.MAVLink(None)
        self.codec.robust_parsing = True
        self.sent: list = []

    def __call__(self, packet: bytes, _delay_s: float) -> None:
        self.sent += [m for m in (self.codec.parse_buffer(packet) or []) if m.get_type() != "BAD_DATA"]


@pytest.fixture(scope="module")
def endpoint_and_wire():
    wire = _Wire()
    return StubEndpoint(ServerConfig(seed=1), StubParams(), transmit=wire), wire


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(datagrams=st.lists(_datagrams(), min_size=1, max_size=5))
def test_packet_handler_survives_anything_and_still_answers(endpoint_and_wire, datagrams):
    ep, wire = endpoint_and_wire
    # GIVEN arbitrary, corrupted and hostile datagrams WHEN the endpoint receives them and ticks
    for data in datagrams:
        ep.receive(data)
        ep.tick()
    # THEN nothing raised, no handler failed, and a PING still gets its echo
    assert ep.stats["handler_errors"] == 0
    wire.sent.clear()
    assert ep.receive(_pack(mav.MAVLink_ping_message(42, 7, 0, 0))) == 1
    assert any(m.get_type() == "PING" and m.time_usec == 42 and m.target_system == 255 for m in wire.sent)


def test_corrupt_packets_are_counted(endpoint_and_wire):
    ep, _ = endpoint_and_wire
    # GIVEN a packet with a wrong CRC and an unknown message id WHEN received
    bad_before, unknown_before = ep.stats["bad"], ep.stats["unknown"]
    packet = bytearray(_pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
    packet[-1] ^= 0x55
    assert ep.receive(bytes(packet)) == 0
    unknown = bytearray(_pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
    unknown[7:10] = (60001).to_bytes(3, "little")  # an id no dialect defines (CRC is then unknowable)
    ep.receive(bytes(unknown))
    # THEN each is counted, not acted on
    assert ep.stats["bad"] >= bad_before + 1
    assert ep.stats["bad"] + ep.stats["unknown"] >= bad_before + unknown_before + 2


@pytest.fixture(scope="module")
def running_stub():
    from sitl_stub.launch import StubProcess, free_udp_port

    bind, peer = free_udp_port(), free_udp_port()
    proc = StubProcess(["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}"])
    proc.start()
    yield proc, bind, peer
    proc.stop()
    proc.cleanup()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(datagrams=st.lists(_datagrams(), min_size=5, max_size=40))
def test_running_stub_survives_fuzzed_udp(running_stub, datagrams):
    proc, bind, peer = running_stub
    # GIVEN a running stub process WHEN a burst of fuzzed datagrams hits its socket (from its
    # partner's address: the stub locks onto the first partner that sends a valid packet)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", peer))
        for data in datagrams:
            s.sendto(data, ("127.0.0.1", bind))
    # THEN it is still alive
    assert proc.returncode is None


def test_running_stub_answers_after_fuzz(running_stub):
    proc, bind, peer = running_stub
    # GIVEN the stub after the fuzz bursts (the previous test) WHEN its partner pings it
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{peer}", source_system=200)
    try:
        conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        conn.mav.ping_send(99, 1, 0, 0)
        deadline = time.monotonic() + 10
        ping = hb = None
        while time.monotonic() < deadline and (ping is None or hb is None):
            msg = conn.recv_match(blocking=True, timeout=0.5)
            if msg is not None and msg.get_type() == "PING" and msg.time_usec == 99:
                ping = msg
            elif msg is not None and msg.get_type() == "HEARTBEAT":
                hb = msg
                conn.mav.ping_send(99, 1, 0, 0)
        # THEN it echoes the ping and keeps its heartbeat, and it logged no handler crash
        assert ping is not None and hb is not None
        assert proc.returncode is None
        assert "error handling" not in proc.stderr_text()
    finally:
        conn.close()


def _cli(*args: str, timeout_s: float = 60.0):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "sitl_stub", *args], capture_output=True, text=True, timeout=timeout_s)


@pytest.mark.parametrize("args, message", [
    (["--loss", "1.5"], "not a probability"),
    (["--latency-ms", "-3"], "must be a finite number >= 0"),
    (["--connect", "udpin:0.0.0.0:14540"], "use udpout"),
    (["--connect", "serial:/dev/ttyS0"], "use udpout"),
    (["--bind", "localhost:99999"], "out of range"),
    (["--instance", "-1"], "outside 0..1000"),
    (["--sensor-noise", "loud"], "invalid choice"),
    (["--no-such-flag"], "unrecognized arguments"),
    (["--seed", "-1"], "must be an integer in [0, 2**63)"),
    (["--cut-for-s", "2"], "needs --cut-at-s"),
    (["--params", "/nonexistent/stub.toml"], "config file not found"),
])
def test_cli_bad_flags_give_one_line_error(args, message):
    # GIVEN a bad flag WHEN sitl-stub starts THEN exit code 2 and a single "error: ..." line, no traceback
    result = _cli(*args)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0]


def test_cli_bad_params_file_names_the_key(tmp_path):
    # GIVEN a TOML file with an unknown key WHEN passed with --params THEN the key is named
    bad = tmp_path / "stub.toml"
    bad.write_text("com_of_loss_t_s = 1.0\nwarp_drive = true\n")
    result = _cli("--params", str(bad))
    assert result.returncode == 2 and "warp_drive" in result.stderr and "Traceback" not in result.stderr


def test_cli_port_in_use_is_a_runtime_error():
    # GIVEN a UDP port already bound by someone else WHEN the stub binds it THEN exit 1 with one error line
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        result = _cli("--bind", f"127.0.0.1:{port}", "--duration-s", "1")
    error_lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert result.returncode == 1 and len(error_lines) == 1 and "could not open UDP" in error_lines[0]
    assert "Traceback" not in result.stderr


def test_cli_help_documents_every_flag():
    # GIVEN the CLI WHEN --help THEN every flag of the stub is listed
    text = _cli("--help").stdout
    for flag in ("--lockstep", "--lockstep-idle-s", "--seed", "--params", "--payload-mass-kg", "--payload-transient-s",
                 "--sensor-noise", "--connect", "--bind", "--tlog", "--truth-csv", "--loss", "--latency-ms",
                 "--jitter-ms", "--duplicate", "--cut-at-s", "--cut-for-s", "--instance", "--gripper-ack",
                 "--duration-s", "--replay", "--speed", "-v", "bench"):
        assert flag in text
