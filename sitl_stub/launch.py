"""Start the stub as a real process (``python -m sitl_stub ...``) and stop it again.

Used by tests, benchmarks and ``companion demo``::

    port, peer = free_udp_port(), free_udp_port()
    with StubProcess(["--bind", f"127.0.0.1:{port}", "--connect", f"udpout:127.0.0.1:{peer}", "--lockstep"]) as stub:
        ...  # talk MAVLink to 127.0.0.1:port, or listen on peer
"""

from __future__ import annotations

import asyncio
import collections
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Mapping, Sequence

__all__ = ["LockstepDriver", "StubProcess", "StubProcessError", "free_udp_port"]

_READY_MARK = "sitl-stub listening on"


class StubProcessError(RuntimeError):
    """The stub process did not start, or died; the message carries its stderr."""


#: Ports this process handed out last: the OS may pick a port it has just freed again, and two
#: ports asked one after the other (a stub's and its peer's) must differ.
_RECENT_PORTS: collections.deque[int] = collections.deque(maxlen=64)
_PORTS_LOCK = threading.Lock()


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago on ``host`` (the OS picks it), and not one of the
    last 64 this function returned in this process.

    Raises
    ------
    OSError
        If the OS keeps offering recently returned ports (100 tries).
    """
    with _PORTS_LOCK:
        for _ in range(100):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind((host, 0))
                port = int(s.getsockname()[1])
            if port not in _RECENT_PORTS:
                _RECENT_PORTS.append(port)
                return port
    raise OSError(f"no fresh UDP port on {host}: the OS offered only recently used ones")


class StubProcess:
    """The stub running in its own process; a sync and async context manager.

    Parameters
    ----------
    args : sequence of str
        Command-line arguments of ``sitl-stub`` (see ``sitl-stub --help``).
    env : mapping, optional
        Extra environment variables for the child.
    start_timeout_s : float
        How long to wait for the stub's start line. Default 60 (the first run may compile the
        physics kernels).
    """

    def __init__(self, args: Sequence[str], *, env: Mapping[str, str] | None = None,
                 start_timeout_s: float = 60.0) -> None:
        if isinstance(args, (str, bytes)):
            raise TypeError("args must be a list of strings, not one string")
        self.args = [str(a) for a in args]
        self.env = dict(os.environ, **(env or {}))
        self.start_timeout_s = float(start_timeout_s)
        self._proc: subprocess.Popen | None = None
        self._stderr_file = None

    @property
    def pid(self) -> int:
        if self._proc is None:
            raise StubProcessError("the stub is not running")
        return self._proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self._proc is None else self._proc.poll()

    def stderr_text(self) -> str:
        """Everything the stub wrote to stderr so far."""
        if self._stderr_file is None:
            return ""
        return Path(self._stderr_file.name).read_text(errors="replace")

    def start(self) -> "StubProcess":
        """Start the process and wait until it has bound its socket.

        Raises
        ------
        StubProcessError
            If it exits or does not report readiness within ``start_timeout_s``.
        """
        self._stderr_file = tempfile.NamedTemporaryFile(prefix="sitl-stub-", suffix=".log", delete=False)
        self._proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", *self.args], env=self.env,
                                      stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      stderr=self._stderr_file)
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            if _READY_MARK in self.stderr_text():
                return self
            if self._proc.poll() is not None:
                raise StubProcessError(f"sitl-stub exited with code {self._proc.returncode} at start: "
                                       f"{self.stderr_text().strip()}")
            time.sleep(0.02)
        self.stop()
        raise StubProcessError(f"sitl-stub did not start within {self.start_timeout_s} s: {self.stderr_text().strip()}")

    def wait(self, timeout_s: float) -> int:
        """Wait for the process to exit by itself (e.g. ``--duration-s``); returns its exit code."""
        if self._proc is None:
            raise StubProcessError("the stub is not running")
        try:
            return self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise StubProcessError(f"sitl-stub still running after {timeout_s} s") from None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGINT, then kill after ``timeout_s``; returns the exit code. Safe to call twice."""
        proc = self._proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout_s)
        return proc.returncode

    def cleanup(self) -> None:
        """Remove the stderr capture file."""
        if self._stderr_file is not None:
            self._stderr_file.close()
            try:
                os.unlink(self._stderr_file.name)
            except OSError:
                pass
            self._stderr_file = None

    def _finish(self, failed: bool) -> None:
        died = self._proc is not None and self._proc.poll() is not None and self._proc.returncode not in (0, None)
        text = self.stderr_text()
        code = self.stop()
        self.cleanup()
        if died and not failed:
            raise StubProcessError(f"sitl-stub died with code {code}: {text.strip()[-4000:]}")

    def __enter__(self) -> "StubProcess":
        return self.start()

    def __exit__(self, exc_type, exc, tb) -> None:
        self._finish(exc_type is not None)

    async def __aenter__(self) -> "StubProcess":
        await asyncio.get_running_loop().run_in_executor(None, self.start)
        return self

    async def __aexit__(self, exc_type, exc, tb) -> None:
        await asyncio.get_running_loop().run_in_executor(None, self._finish, exc_type is not None)


class LockstepDriver:
    """A minimal pymavlink client that drives a ``--lockstep`` stub one control period at a time.

    Each :meth:`step` sends one SET_ATTITUDE_TARGET and returns the telemetry of the new
    simulated time (LOCAL_POSITION_NED is switched to 100 Hz so that every period has one).

    Parameters
    ----------
    listen_port : int
        The port the stub sends to (its ``--connect`` destination); bound on 127.0.0.1.
    timeout_s : float
        Wall-time limit for each expected reply. Default 5.
    """

    def __init__(self, listen_port: int, *, timeout_s: float = 5.0, source_system: int = 255) -> None:
        from pymavlink import mavutil

        self._mavutil = mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{listen_port}", source_system=source_system,
                                               source_component=190)
        self.timeout_s = float(timeout_s)
        self.mav = self.conn.mav
        self.texts: list[tuple[int, str]] = []      # (time_boot_ms of the latest telemetry, text)
        self.heartbeats: list[tuple[int, object]] = []
        self.latest: dict[str, object] = {}
        self.time_boot_ms = 0
        hb = self.conn.wait_heartbeat(timeout=self.timeout_s)
        if hb is None:
            raise StubProcessError(f"no heartbeat from the stub on port {listen_port} within {timeout_s} s")
        self._note(hb)
        self.conn.target_system, self.conn.target_component = 1, 1
        if self.set_interval(32, 10_000) != 0:  # LOCAL_POSITION_NED at 100 Hz: one per period
            raise StubProcessError("the stub refused a 100 Hz LOCAL_POSITION_NED stream")

    def _note(self, msg) -> None:
        kind = msg.get_type()
        self.latest[kind] = msg
        if hasattr(msg, "time_boot_ms") and kind in ("ATTITUDE", "LOCAL_POSITION_NED"):
            self.time_boot_ms = max(self.time_boot_ms, int(msg.time_boot_ms))
        if kind == "STATUSTEXT":
            self.texts.append((self.time_boot_ms, msg.text))
        elif kind == "HEARTBEAT":
            self.heartbeats.append((self.time_boot_ms, msg))

    def recv(self, kind: str, predicate=None, timeout_s: float | None = None):
        """The next message of type ``kind`` (satisfying ``predicate``), noting everything on the way."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise StubProcessError(f"no {kind} within the timeout")
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.5))
            if msg is None:
                continue
            self._note(msg)
            if msg.get_type() == kind and (predicate is None or predicate(msg)):
                return msg

    def command(self, command: int, *params: float) -> int:
        """COMMAND_LONG to the autopilot; returns the final ACK result (skipping IN_PROGRESS)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, command, 0, *p)
        ack = self.recv("COMMAND_ACK", lambda m: m.command == command and m.result != 5)
        return int(ack.result)

    def set_interval(self, msg_id: int, interval_us: float) -> int:
        return self.command(511, msg_id, interval_us)

    def send_setpoint(self, q=(1.0, 0.0, 0.0, 0.0), thrust: float = 0.0, type_mask: int = 7) -> None:
        self.mav.set_attitude_target_send(self.time_boot_ms, 1, 1, type_mask, list(q), 0.0, 0.0, 0.0, thrust)

    def step(self, q=(1.0, 0.0, 0.0, 0.0), thrust: float = 0.0, period_ms: int = 10):
        """Send one setpoint; return the LOCAL_POSITION_NED of the next period."""
        expected = self.time_boot_ms + period_ms
        self.send_setpoint(q, thrust)
        return self.recv("LOCAL_POSITION_NED", lambda m: m.time_boot_ms >= expected)

    def close(self) -> None:
        self.conn.close()
