"""The timestamped MAVLink log (``.tlog``) format that pymavlink, MAVProxy and QGroundControl read.

Each record is an 8-byte big-endian unsigned integer (microseconds since the Unix epoch)
followed by one raw MAVLink packet. The writer is used by the companion and by the stub for
every packet they send and receive; readers are pymavlink's ``mavutil`` and
:mod:`companion.replay` and the stub's playback.
"""

from __future__ import annotations

import logging
import struct
import time
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavkit.background_writer import BackgroundWriter

__all__ = ["TlogWriter", "frame_records", "looks_like_tlog"]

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
    background : bool
        Write through a :class:`~mavkit.background_writer.BackgroundWriter` (a thread and a bounded
        queue): :meth:`write` never blocks and never raises, a full disk ends the file (its error in
        :attr:`error`) and nothing else. Default False (direct writes; an OSError reaches the caller).
    """

    def __init__(self, path: str | Path, clock_us: Callable[[], int] | None = None, *, background: bool = False) -> None:
        self.path = Path(path)
        self._clock_us = clock_us or (lambda: int(time.time() * 1e6))
        self.count = 0
        self._bg = BackgroundWriter(self.path) if background else None
        self._fh: BinaryIO | None = None
        if self._bg is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("wb")

    @property
    def error(self) -> str:
        """The background writer's first error (``""``: none, or not in the background)."""
        return self._bg.error if self._bg is not None else ""

    @property
    def dropped_bytes(self) -> int:
        """Bytes the background writer dropped (after an error, or a full queue)."""
        return self._bg.dropped_bytes if self._bg is not None else 0

    def write(self, packet: bytes, timestamp_us: int | None = None) -> None:
        """Record one raw MAVLink packet (no-op after :meth:`close`)."""
        if not packet:
            return
        stamp = self._clock_us() if timestamp_us is None else timestamp_us
        if self._bg is not None:
            if self._bg.write(_STAMP.pack(max(0, int(stamp))) + bytes(packet)):
                self.count += 1
            return
        if self._fh is None:
            return
        self._fh.write(_STAMP.pack(max(0, int(stamp))) + bytes(packet))
        self.count += 1

    def flush(self) -> None:
        if self._bg is not None:
            self._bg.flush()
        elif self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        """Flush and close; safe to call twice."""
        if self._bg is not None:
            self._bg.close()
            return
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


#: Largest stamp step (s) a resynchronisation candidate may have from the last good record.
_RESYNC_WINDOW_S = 3600.0


def looks_like_tlog(head: bytes) -> bool:
    """Whether the first bytes of a file hold a ``.tlog`` record with a valid (CRC-checked) packet,
    at the start or after some damaged bytes."""
    if len(head) < 16:
        return False
    mav = mavlink.MAVLink(None)
    end = _record_end(head, 0)
    if head[8] in (0xFD, 0xFE) and 0 <= end <= len(head) and _decodes(mav, head, 0, end):
        return True
    return _resync(mav, head, 0, None) >= 0


def _record_end(data: bytes, pos: int) -> int:
    """End offset of the record at ``pos``, or -1 if its header is not a MAVLink header."""
    n = len(data)
    if pos + 16 > n:
        return -1
    magic = data[pos + 8]
    if magic == 0xFD:
        return pos + 8 + data[pos + 9] + (25 if data[pos + 10] & 1 else 12)
    if magic == 0xFE:
        return pos + 16 + data[pos + 9]
    return -1


def _decodes(mav: "mavlink.MAVLink", data: bytes, pos: int, end: int) -> bool:
    try:
        msg = mav.decode(bytearray(data[pos + 8:end]))
    except Exception:  # pymavlink raises MAVError and struct errors on damaged packets
        return False
    return not isinstance(msg, mavlink.MAVLink_unknown)


def _resync(mav: "mavlink.MAVLink", data: bytes, start: int, last_stamp_us: int | None) -> int:
    """Offset of the next record at or after ``start`` that decodes, or -1."""
    n = len(data)
    pos = start
    while pos + 16 <= n:
        a = data.find(b"\xfd", pos + 8)
        b = data.find(b"\xfe", pos + 8)
        cands = [c for c in (a, b) if c >= 0]
        if not cands:
            return -1
        cand = min(cands) - 8
        end = _record_end(data, cand)
        if 0 <= end <= n:
            stamp = _STAMP.unpack_from(data, cand)[0]
            plausible = last_stamp_us is None or abs(stamp - last_stamp_us) <= _RESYNC_WINDOW_S * 1e6
            if plausible and _decodes(mav, data, cand, end):
                return cand
        pos = cand + 1
    return -1


def frame_records(data: bytes, warnings: list[str], mav: "mavlink.MAVLink | None" = None
                  ) -> Iterator[tuple[int, int, int, int, int]]:
    """Split a ``.tlog`` into its records, stepping over damage.

    Parameters
    ----------
    data : bytes
        The whole file.
    warnings : list of str
        Receives one line per kind of damage found (appended when the generator finishes).
    mav : pymavlink MAVLink, optional
        Decoder used to confirm resynchronisation candidates.

    Yields
    ------
    (pos, end, msgid, src_system, src_component)
        ``data[pos:pos + 8]`` is the stamp, ``data[pos + 8:end]`` the raw packet. Packets are not
        CRC-checked here (decode them for that); a record whose length does not lead to another
        record is treated as damaged.
    """
    mav = mav or mavlink.MAVLink(None)
    n = len(data)
    bad = 0
    pos = 0
    end0 = _record_end(data, 0)
    if end0 < 0 or end0 > n or not _decodes(mav, data, 0, end0):
        first = _resync(mav, data, 0, None)
        if first < 0:
            warnings.append("no MAVLink record found")
            return
        warnings.append(f"skipped {first} bytes of damaged data at the start of the file")
        pos = first
    prev = pos
    try:
        while pos < n:
            end = _record_end(data, pos)
            if end > n or (end < 0 and n - pos < 16):
                warnings.append(f"truncated record at byte {pos} of {n} (file cut short); ignored")
                return
            if end < 0 or (end + 8 < n and data[end + 8] not in (0xFD, 0xFE)):
                bad += 1
                nxt = _resync(mav, data, pos + 1, _STAMP.unpack_from(data, prev)[0])
                if nxt < 0:
                    warnings.append(f"damaged data from byte {pos} to the end; ignored")
                    return
                pos = nxt
                continue
            if data[pos + 8] == 0xFD:
                yield (pos, end, data[pos + 15] | (data[pos + 16] << 8) | (data[pos + 17] << 16),
                       data[pos + 13], data[pos + 14])
            else:
                yield pos, end, data[pos + 13], data[pos + 11], data[pos + 12]
            prev = pos
            pos = end
    finally:
        if bad:
            warnings.append(f"{bad} damaged record(s) skipped (bad framing)")
