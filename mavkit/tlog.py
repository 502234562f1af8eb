"""The timestamped MAVLink log (``.tlog``) format that pymavlink, MAVProxy and QGroundControl read.

Each record is an 8-byte big-endian unsigned integer (microseconds since the Unix epoch)
followed by one raw MAVLink packet. The writer is used by the companion and by the stub for
every packet they send and receive; readers are pymavlink's ``mavutil`` and
:mod:`companion.replay`.
"""

from __future__ import annotations

import logging
import struct
import time
from pathlib import Path
from typing import BinaryIO, Callable

__all__ = ["TlogWriter"]

_LOG = logging.getLogger(__name__)
_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append packets to a ``.tlog`` file.

    Parameters
    ----------
    path : str or Path
        File to create (parent folders are created; an existing file is replaced).
    clock_us : callable, optional
        Returns the timestamp in microseconds for each record. Default: the wall clock
        (as MAVProxy writes). A simulator in lockstep may pass its own clock so that
        two runs with one seed write identical files.
    """

    def __init__(self, path: str | Path, clock_us: Callable[[], int] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO | None = self.path.open("wb")
        self._clock_us = clock_us or (lambda: int(time.time() * 1e6))
        self.count = 0

    def write(self, packet: bytes, timestamp_us: int | None = None) -> None:
        """Record one raw MAVLink packet (no-op after :meth:`close`)."""
        if self._fh is None or not packet:
            return
        stamp = self._clock_us() if timestamp_us is None else timestamp_us
        self._fh.write(_STAMP.pack(max(0, int(stamp))) + bytes(packet))
        self.count += 1

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        """Flush and close; safe to call twice."""
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError as exc:  # disk full at close: say so, lose nothing silently
                _LOG.error("could not close %s: %s", self.path, exc)
            self._fh = None

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
