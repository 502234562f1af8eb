"""Start the stub as a real process (``python -m sitl_stub ...``) and stop it again.

Used by tests, benchmarks and ``companion demo``::

    port, peer = free_udp_port(), free_udp_port()
    with StubProcess(["--bind", f"127.0.0.1:{port}", "--connect", f"udpout:127.0.0.1:{peer}", "--lockstep"]) as stub:
        ...  # talk MAVLink to 127.0.0.1:port, or listen on peer
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Mapping, Sequence

__all__ = ["StubProcess", "StubProcessError", "free_udp_port"]

_READY_MARK = "sitl-stub listening on"


class StubProcessError(RuntimeError):
    """The stub process did not start, or died; the message carries its stderr."""


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago on ``host`` (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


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
