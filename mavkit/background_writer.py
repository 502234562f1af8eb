"""A file written by a background thread through a bounded queue: never blocks, never raises.

A flight's log is written while the flight is controlled. A write that blocks (a slow SD card, a
network file system) delays the next setpoint; a write that raises (a full disk) took down the
control step that sent the packet (measured: a 64 KB ``--out`` filled 2.2 s after take-off, a
setpoint send raised, and the flight was handed back). :class:`BackgroundWriter` takes the file
off that path: :meth:`BackgroundWriter.write` puts the bytes on a bounded queue and returns at once;
a thread writes them. When the queue is full (the disk is slower than the stream) or the file has
failed, the bytes are dropped and counted. The first write error (``ENOSPC``...) is logged once, kept
in :attr:`BackgroundWriter.error`, and ends the writing; nothing ever raises into the caller.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path

__all__ = ["BackgroundWriter"]

_LOG = logging.getLogger(__name__)
_FLUSH = object()
_CLOSE = object()


class BackgroundWriter:
    """Append bytes to ``path`` from a background thread (see the module docstring).

    Parameters
    ----------
    path : str or Path
        File to create (an existing one is replaced; parent folders are created).
    max_pending_bytes : int
        Bytes the queue may hold before further writes are dropped. Default 4 MiB (about two
        minutes of a 100 Hz flight's tlog).

    Attributes
    ----------
    error : str
        ``""`` while the file is written; else the first error (``"No space left on device"``...).
    written_bytes, dropped_bytes : int
        Bytes the thread wrote; bytes dropped (queue full, or after the error).
    """

    def __init__(self, path: str | Path, *, max_pending_bytes: int = 4 << 20) -> None:
        self.path = Path(path)
        self.max_pending_bytes = int(max_pending_bytes)
        self.error = ""
        self.written_bytes = 0
        self.dropped_bytes = 0
        self._pending = 0
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._fh = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("wb")
        except OSError as exc:
            self._fail(exc)
        self._thread = threading.Thread(target=self._run, name=f"writer-{self.path.name}", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> bool:
        """Queue ``data``; False (counted in ``dropped_bytes``) if it was dropped. Never blocks or raises."""
        n = len(data)
        with self._lock:
            if self._closed or self.error or self._pending + n > self.max_pending_bytes:
                self.dropped_bytes += n
                return False
            self._pending += n
        self._queue.put(data)
        return True

    def flush(self) -> None:
        """Ask the thread to flush the file (returns at once)."""
        if not self._closed:
            self._queue.put(_FLUSH)

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued (waiting at most ``timeout_s``) and close the file; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._queue.put(_CLOSE)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            _LOG.error("%s: still writing after %.1f s; left to finish in the background", self.path, timeout_s)

    def _fail(self, exc: OSError) -> None:
        if not self.error:
            self.error = exc.strerror or str(exc)
            _LOG.error("%s: write failed (%s); the flight goes on, this file stops here", self.path, self.error)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _CLOSE:
                break
            if item is _FLUSH:
                if self._fh is not None and not self.error:
                    try:
                        self._fh.flush()
                    except OSError as exc:
                        self._fail(exc)
                continue
            with self._lock:
                self._pending -= len(item)
            if self._fh is None or self.error:
                with self._lock:
                    self.dropped_bytes += len(item)
                continue
            try:
                self._fh.write(item)
                self.written_bytes += len(item)
            except OSError as exc:
                self._fail(exc)
                with self._lock:
                    self.dropped_bytes += len(item)
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError as exc:  # the buffered tail could not be written: say so once
                self._fail(exc)
            self._fh = None
