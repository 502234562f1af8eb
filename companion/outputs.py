"""A flight's output folder: room checked before arming, a reserve for the end, a reported fallback.

``companion fly --out DIR`` writes the tlog during the flight (through a background writer that
never blocks or raises into the control step, :mod:`mavkit.background_writer`) and ``signals.csv``,
``pipeline.json``, ``metrics.json``, ``events.json`` and the figures at the end (the signals and
events are kept in memory until then). What a full disk must not do is end the flight or lose
what it found. :class:`OutputFolder`:

* **before arming** refuses, in one line, a folder whose file system cannot hold the flight's
  expected outputs (:func:`expected_output_bytes`: the measured bytes per second of a 100 Hz
  flight's tlog and signals over the mission's length, plus the figures, with a margin);
* **reserves** :data:`RESERVE_BYTES` in the folder for the small files, released at the end before
  they are written, so a disk filled during the flight (by the tlog or by anyone else) still takes
  ``metrics.json`` and ``events.json``;
* writes each file, and a file that cannot be written in the folder goes to a **fallback** folder
  (the system's temporary folder), reported in the log, on stdout by the CLI and in
  ``metrics.json`` itself (``outputs``). Each failure is reported once.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

__all__ = ["OutputError", "OutputFolder", "RESERVE_BYTES", "events_payload", "expected_output_bytes",
           "signals_deferred", "write_flight_outputs", "write_progress"]

_LOG = logging.getLogger(__name__)

#: Measured on a 21.5 s lockstep cdob flight at 100 Hz: flight.tlog 553 KB, signals.csv 743 KB.
_TLOG_BYTES_PER_S_AT_100HZ = 26_000
_SIGNALS_BYTES_PER_S_AT_100HZ = 35_000
#: The PNG figures and the small files, bytes (a flight's figures are 0.3-0.8 MB).
_FIGURES_BYTES = 1_000_000
#: Margin on the estimate (a longer flight, a plan that shifts the schedule, a watch after a hand-back).
_MARGIN = 1.5
#: Kept free in the folder during the flight for metrics.json, events.json and pipeline.json, bytes.
RESERVE_BYTES = 256 * 1024
_RESERVE_NAME = ".space-reserve"


class OutputError(RuntimeError):
    """The output folder cannot take the flight's outputs (one line, says what to do)."""


def expected_output_bytes(flight_s: float, rate_hz: float, *, figures: bool = True) -> int:
    """Bytes a flight of ``flight_s`` seconds at ``rate_hz`` writes (tlog, signals, figures), with the margin."""
    per_s = (_TLOG_BYTES_PER_S_AT_100HZ + _SIGNALS_BYTES_PER_S_AT_100HZ) * rate_hz / 100.0
    return int(_MARGIN * (per_s * flight_s + (_FIGURES_BYTES if figures else 0))) + RESERVE_BYTES


def _mb(n: float) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.0f} KB"


class OutputFolder:
    """Where a flight's files go (see the module docstring).

    Parameters
    ----------
    path : Path
        The ``--out`` folder.
    fallback_root : Path, optional
        Where the fallback folder is made. Default: the system's temporary folder.

    Attributes
    ----------
    fallback : Path or None
        The fallback folder, once a file had to go there.
    written : dict
        File name (or label of a group of files) -> the folder it was written to.
    errors : list of str
        One line per file that could not be written in ``path``.
    """

    def __init__(self, path: Path, *, fallback_root: Path | None = None) -> None:
        self.path = Path(path)
        self.fallback_root = Path(fallback_root) if fallback_root is not None else Path(tempfile.gettempdir())
        self.fallback: Path | None = None
        self.written: dict[str, Path] = {}
        self.errors: list[str] = []
        self._reserve: Path | None = None

    # ------------------------------------------------------------------ before the flight
    def prepare(self, expected_bytes: int) -> None:
        """Create the folder, check it has room for ``expected_bytes``, take the reserve.

        Raises
        ------
        OutputError
            The folder cannot be created, or its file system has less room than needed.
        """
        existed = self.path.exists()
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"cannot create the output folder {self.path}: {exc.strerror or exc}") from None
        free = shutil.disk_usage(self.path).free
        if free < expected_bytes:
            if not existed:
                self._remove_empty()
            raise OutputError(f"output folder {self.path} has {_mb(free)} free; this flight's outputs need about "
                              f"{_mb(expected_bytes)} (tlog, signals, figures): free some space or choose "
                              f"another --out (refused before arming)")
        reserve = self.path / _RESERVE_NAME
        try:
            with reserve.open("wb") as fh:
                fh.write(b"\0" * RESERVE_BYTES)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            reserve.unlink(missing_ok=True)
            if not existed:
                self._remove_empty()
            raise OutputError(f"cannot write in the output folder {self.path}: {exc.strerror or exc}") from None
        self._reserve = reserve

    def _remove_empty(self) -> None:
        try:
            self.path.rmdir()
        except OSError:
            pass

    def release_reserve(self) -> None:
        """Give the reserved bytes back (before the end's files are written)."""
        if self._reserve is not None:
            self._reserve.unlink(missing_ok=True)
            self._reserve = None

    # ------------------------------------------------------------------ writing
    def _fallback_dir(self) -> Path:
        if self.fallback is None:
            self.fallback = Path(tempfile.mkdtemp(prefix=f"companion-{self.path.name}-{time.strftime('%H%M%S')}-",
                                                  dir=self.fallback_root))
            _LOG.error("outputs that do not fit in %s go to %s", self.path, self.fallback)
        return self.fallback

    def write(self, name: str, produce: Callable[[Path], None]) -> Path | None:
        """Write file ``name`` with ``produce(path)``; in the fallback folder if the folder fails.

        Returns where it was written, or None if it could be written nowhere (reported). Never
        raises an OSError.
        """
        where = self.write_into(name, lambda folder: produce(folder / name), partial=(name,))
        return None if where is None else where / name

    def write_into(self, label: str, produce: Callable[[Path], object], *, partial: tuple[str, ...] = ()) -> Path | None:
        """``produce(folder)`` writes file(s) into a folder: this one, or the fallback if it fails
        (``partial``: the names removed after a failure). Returns the folder used, or None."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            produce(self.path)
            self.written[label] = self.path
            return self.path
        except OSError as exc:
            self._error(f"{label}: {exc.strerror or exc} in {self.path}")
            _remove(self.path, partial)  # a partial file helps no one and holds space
        try:
            fallback = self._fallback_dir()
            produce(fallback)
        except OSError as exc:
            if self._error(f"{label}: {exc.strerror or exc} in the fallback folder too"):
                _LOG.error("could not write %s anywhere: %s", label, exc)
            if self.fallback is not None:
                _remove(self.fallback, partial)
            self._drop_empty_fallback()
            return None
        if self.written.get(label) != fallback:
            _LOG.error("%s written to %s (%s)", label, fallback, self.errors[-1])
        self.written[label] = fallback
        return fallback

    def _error(self, line: str) -> bool:
        """Keep one failure line (a file rewritten while the vehicle is watched fails once, not each
        time); True if it is new."""
        if line in self.errors:
            return False
        self.errors.append(line)
        return True

    def _drop_empty_fallback(self) -> None:
        """A fallback folder that holds nothing is removed again (and not reported)."""
        if self.fallback is not None:
            try:
                self.fallback.rmdir()  # only if empty
            except OSError:
                return
            self.fallback = None

    @property
    def moved(self) -> list[str]:
        """The files (or groups) written to the fallback folder instead of :attr:`path`."""
        return [label for label, where in self.written.items() if where != self.path]

    def write_text(self, name: str, text: str) -> Path | None:
        """:meth:`write` for a text file, atomically: a reader (or a kill) never sees half of it."""
        return self.write(name, lambda p: _write_atomic(p, text))

    def write_json(self, name: str, data: object) -> Path | None:
        """:meth:`write` for a JSON file."""
        return self.write_text(name, json.dumps(data, indent=2))

    def report(self) -> dict:
        """Where each file went and what failed (for ``metrics.json`` and the CLI)."""
        return {"dir": str(self.path), "fallback": None if self.fallback is None else str(self.fallback),
                "errors": list(self.errors)}


def _write_atomic(path: Path, text: str) -> None:
    part = path.with_name(path.name + ".part")
    try:
        part.write_text(text)
        os.replace(part, path)
    except OSError:
        part.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def signals_deferred():
    """SIGINT and SIGTERM wait while the end's files are written (main thread only): a Ctrl-C then
    does not leave half the outputs; a signal that came meanwhile is logged and dropped."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    previous = {sig: signal.signal(sig, lambda n, _f: came.append(n)) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if came:
            _LOG.warning("%s came while the outputs were written: they were finished first",
                         ", ".join(signal.Signals(n).name for n in came))


def _remove(folder: Path, names: tuple[str, ...]) -> None:
    for name in names:
        try:
            (folder / name).unlink(missing_ok=True)
        except OSError:
            pass


def events_payload(result) -> dict:
    """``events.json`` of a :class:`~companion.flight.FlightResult`."""
    m = result.metrics
    return {"phase": result.phase, "reason": result.end_reason, "reason_detail": result.reason,
            "box_attached": m.get("box_attached"), "events": result.events, "statustexts": result.statustexts,
            "grasp_sent_s": result.grasp_sent_s, "release_sent_s": result.release_sent_s,
            "grasped": m.get("grasped"), "delivered": m.get("delivered"), "plan": m.get("plan"),
            "interrupted_by": m.get("interrupted_by"), "outputs": m.get("outputs"), "stats": result.stats}


def write_progress(folder: OutputFolder, result) -> None:
    """``metrics.json`` and ``events.json`` of a flight still going on (kept current while watching)."""
    from companion.report import jsonable

    folder.write_json("metrics.json", jsonable(result.metrics))
    folder.write_json("events.json", jsonable(events_payload(result)))


def write_flight_outputs(result, out: "Path | OutputFolder", *, figures: bool = True, title: str = "") -> OutputFolder:
    """Write ``metrics.json``, ``events.json``, ``pipeline.json``, ``signals.csv`` and the figures of a
    finished flight; a file the folder cannot take goes to the fallback folder (reported in
    ``metrics.json``'s ``outputs`` and in the returned folder's :meth:`OutputFolder.report`)."""
    from companion.report import jsonable, plot_flight
    from mavkit.config import to_mapping

    folder = out if isinstance(out, OutputFolder) else OutputFolder(Path(out))
    folder.release_reserve()
    metrics = result.metrics

    def small_files() -> None:
        metrics["outputs"] = folder.report()
        folder.write_json("metrics.json", jsonable(metrics))
        folder.write_json("events.json", jsonable(events_payload(result)))

    small_files()
    if result.pipeline is not None:  # the control law flown, so that replay rebuilds it exactly
        folder.write_json("pipeline.json", to_mapping(result.pipeline))
    folder.write("signals.csv", result.recorder.write_csv)
    if figures and len(result.record):
        folder.write_into("figures", lambda d: plot_flight(result.record, d, title=title or metrics.get("mode", "")),
                          partial=("z.png", "disturbance.png"))
    if folder.report() != metrics.get("outputs"):  # something went to the fallback: say so in the files
        small_files()
    return folder
