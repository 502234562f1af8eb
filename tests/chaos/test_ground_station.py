"""The stub as a ground station sees it: SYS_STATUS bits, AUTOPILOT_VERSION, FTP, mission list.

A pymavlink client plays the ground station (system 255) over real UDP; MAVProxy itself is run
when it is installed (the test skips otherwise).
"""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ml

from sitl_stub.param_protocol import FTP_ERR_UNKNOWN_COMMAND, FTP_OPCODE_NAK
from sitl_stub.launch import StubProcess, free_udp_port

_FTP_OPEN_FILE_RO = 4


@pytest.fixture(params=["paper", "pickup"])
def gcs(request):
    """A running stub (the paper's scenario, then the pickup's) and a pymavlink ground station
    listening where the stub speaks first."""
    stub_port, gcs_port = free_udp_port(), free_udp_port()
    with StubProcess(["--bind", f"127.0.0.1:{stub_port}", "--connect", f"udpout:127.0.0.1:{gcs_port}",
                      "--scenario", request.param]):
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
        try:
            assert conn.wait_heartbeat(timeout=10) is not None
            yield conn
        finally:
            conn.close()


def _recv(conn, kind: str, predicate=lambda m: True, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(type=kind, blocking=True, timeout=0.5)
        if m is not None and predicate(m):
            return m
    return None


def test_sys_status_reports_no_unhealthy_subsystem(gcs):
    # GIVEN the stub's SYS_STATUS WHEN a ground station reads the bits
    st = _recv(gcs, "SYS_STATUS")
    assert st is not None
    present, enabled, health = (st.onboard_control_sensors_present, st.onboard_control_sensors_enabled,
                                st.onboard_control_sensors_health)
    # THEN every present and enabled subsystem is healthy, the geofence (absent) is not reported as failing
    # (MAVProxy's fence module says "fence breach" when that health bit is clear), and enabled <= present
    assert present & enabled & ~health == 0
    assert enabled & ~present == 0
    assert health & ml.MAV_SYS_STATUS_GEOFENCE
    assert not present & ml.MAV_SYS_STATUS_GEOFENCE


def test_capabilities_match_what_the_stub_implements(gcs):
    # GIVEN a capabilities request WHEN AUTOPILOT_VERSION arrives
    gcs.mav.command_long_send(1, 1, ml.MAV_CMD_REQUEST_MESSAGE, 0, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    av = _recv(gcs, "AUTOPILOT_VERSION")
    assert av is not None
    # THEN FTP is not claimed (the stub has no file system); MAVLink 2 and attitude targets are
    assert not av.capabilities & ml.MAV_PROTOCOL_CAPABILITY_FTP
    assert av.capabilities & ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & ml.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET


def test_ftp_request_gets_a_nak_not_silence(gcs):
    # GIVEN an FTP OpenFileRO of PX4's parameter file (what ground stations try first)
    path = b"@PARAM/param.pck"
    header = struct.pack("<HBBBBBBI", 7, 0, _FTP_OPEN_FILE_RO, len(path), 0, 0, 0, 0)
    payload = header + path + bytes(251 - len(header) - len(path))
    gcs.mav.file_transfer_protocol_send(0, 1, 1, list(payload))
    # WHEN the answer comes THEN it is a NAK to that opcode, next sequence, "unknown command"
    ans = _recv(gcs, "FILE_TRANSFER_PROTOCOL")
    assert ans is not None
    data = bytes(ans.payload)
    seq, _session, opcode, size, req_opcode = struct.unpack("<HBBBB", data[:6])
    assert (seq, opcode, size, req_opcode) == (8, FTP_OPCODE_NAK, 1, _FTP_OPEN_FILE_RO)
    assert data[12] == FTP_ERR_UNKNOWN_COMMAND
    assert ans.target_system == 255 and ans.target_component == 190


def test_mission_list_is_an_empty_count(gcs):
    # GIVEN a mission download request WHEN answered THEN MISSION_COUNT 0 to the requester
    gcs.mav.mission_request_list_send(1, 1, 0)
    count = _recv(gcs, "MISSION_COUNT")
    assert count is not None and count.count == 0 and count.target_system == 255


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper", "pickup"])
def test_mavproxy_reports_no_fence_breach(tmp_path, scenario):
    # GIVEN MAVProxy (skipped when it is not installed) connected to a running stub for 8 s
    exe = shutil.which("mavproxy.py")
    if exe is None:
        pytest.skip("MAVProxy is not installed")
    stub_port, gcs_port = free_udp_port(), free_udp_port()
    with StubProcess(["--bind", f"127.0.0.1:{stub_port}", "--connect", f"udpout:127.0.0.1:{gcs_port}",
                      "--scenario", scenario]):
        proc = subprocess.Popen([sys.executable, exe, f"--master=udpin:127.0.0.1:{gcs_port}", "--non-interactive",
                                 "--state-basedir", str(tmp_path), "--default-modules", "fence,param,link"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
        try:
            out, _ = proc.communicate(timeout=8)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    # THEN it saw the vehicle and did not announce a fence breach
    assert "fence breach" not in out.lower()
    assert "Detected vehicle" in out or "online system 1" in out, out[-2000:]
