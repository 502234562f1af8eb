"""The stub process's exit: a stop request racing its own end still exits cleanly."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from sitl_stub.launch import free_udp_port


def test_a_sigint_arriving_as_the_stub_ends_on_its_own_exits_cleanly():
    # GIVEN a stub that stops by itself after 0.3 s of simulated (real) time
    port, remote = free_udp_port(), free_udp_port()
    proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--duration-s", "0.3", "--bind", f"127.0.0.1:{port}",
                             "--connect", f"udpout:127.0.0.1:{remote}"], stderr=subprocess.PIPE, text=True)
    try:
        # WHEN it has logged its stop and a SIGINT (a harness stopping it) comes 0.1 s later, while
        # the process is exiting (it takes about 0.45 s here; before the fix this exited with -2)
        deadline = time.monotonic() + 60.0
        for line in proc.stderr:
            if "sitl-stub stopped" in line:
                time.sleep(0.1)
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
                break
            assert time.monotonic() < deadline, "the stub never stopped"
        code = proc.wait(30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10.0)
    # THEN the exit is the clean one, not death by SIGINT
    assert code == 0


def test_free_udp_port_never_hands_out_a_port_it_just_returned(monkeypatch):
    # GIVEN an OS that offers the same ephemeral port twice in a row, then another
    import socket as socket_module

    from sitl_stub import launch

    offered = iter([47001, 47001, 47002])

    class FakeSocket:
        def __init__(self, *args):
            self._port = None

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def bind(self, address):
            self._port = next(offered)

        def getsockname(self):
            return ("127.0.0.1", self._port)

    monkeypatch.setattr(launch, "_RECENT_PORTS", launch.collections.deque(maxlen=64))
    monkeypatch.setattr(socket_module, "socket", FakeSocket)
    # WHEN a stub's port and its peer's are asked one after the other
    first, second = launch.free_udp_port(), launch.free_udp_port()
    # THEN they differ (the repeated offer is skipped)
    assert (first, second) == (47001, 47002)
