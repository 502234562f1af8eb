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


def test_a_sigkilled_stub_keeps_its_truth_csv_up_to_the_last_moments(tmp_path):
    # GIVEN a real-time stub writing its truth CSV, and a listener decoding its telemetry
    import csv
    import os
    import socket

    from pymavlink.dialects.v20 import common as mav

    from sitl_stub.launch import StubProcess

    truth = tmp_path / "truth.csv"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.2)
        listen_port = sock.getsockname()[1]
        stub = StubProcess(["--seed", "1", "--bind", f"127.0.0.1:{free_udp_port()}", "--connect",
                            f"udpout:127.0.0.1:{listen_port}", "--truth-csv", str(truth)]).start()
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        last_ms = 0
        try:
            # WHEN 3 s of vehicle time have been received, and the stub is killed (no chance to flush)
            while last_ms < 3000:
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "LOCAL_POSITION_NED":
                        last_ms = max(last_ms, msg.time_boot_ms)
            os.kill(stub.pid, signal.SIGKILL)
        finally:
            stub.stop()
            stub.cleanup()
    # THEN the truth CSV holds the vehicle's time up to within 0.5 s of the last sample it sent
    # (it lost the last ~5 s when it was only flushed at exit)
    rows = [r for r in csv.DictReader(truth.open()) if None not in r.values()]
    assert rows and float(rows[-1]["t_s"]) >= last_ms / 1000.0 - 0.5, (rows[-1]["t_s"] if rows else None, last_ms)
