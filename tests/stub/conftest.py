"""Fixtures for the stub's client tests: real stub processes on free UDP ports."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mav

from sitl_stub.launch import StubProcess, free_udp_port


class StubHandle:
    """A started stub and the ports around it."""

    def __init__(self, process: StubProcess, bind_port: int, peer_port: int) -> None:
        self.process = process
        self.bind_port = bind_port
        self.peer_port = peer_port


@pytest.fixture
def start_stub():
    """``start_stub(*args) -> StubHandle``: a stub bound to a free port, talking to another free port."""
    started: list[StubProcess] = []

    def start(*args: str) -> StubHandle:
        bind_port, peer_port = free_udp_port(), free_udp_port()
        proc = StubProcess(["--bind", f"127.0.0.1:{bind_port}", "--connect", f"udpout:127.0.0.1:{peer_port}", *args])
        proc.start()
        started.append(proc)
        return StubHandle(proc, bind_port, peer_port)

    yield start
    for proc in started:
        proc.stop()
        proc.cleanup()


@pytest.fixture
def wire():
    """``wire(msg) -> msg``: encode and decode as a ground station (system 255, component 190), so the
    message carries a real header."""
    codec = mav.MAVLink(None, srcSystem=255, srcComponent=190)

    def roundtrip(msg):
        return codec.decode(bytearray(msg.pack(codec)))

    return roundtrip
