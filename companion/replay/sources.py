"""Open any supported log by its content: ``.ulg``, ``.tlog``, or a ``companion fly`` folder.

The format is told from the bytes, not the file name: ULog files start with ``ULog`` magic,
``.tlog`` files with a stamp and a MAVLink packet that decodes. A folder is a flight record when
it holds ``flight.tlog``; its ``signals.csv`` (what the live loop computed) is attached so replay
can be checked against it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.replay.logdata import LogData, ReplayError
from companion.replay.tlog import looks_like_tlog, read_tlog
from companion.replay.ulog import ULOG_MAGIC, read_ulog

__all__ = ["FlightSignals", "open_log", "FLIGHT_TLOG", "FLIGHT_SIGNALS"]

_LOG = logging.getLogger(__name__)

FLIGHT_TLOG = "flight.tlog"
FLIGHT_SIGNALS = "signals.csv"


@dataclass(frozen=True)
class FlightSignals:
    """What the live control loop recorded per step (from ``signals.csv``).

    Attributes
    ----------
    time_s : ndarray
        Vehicle time of each step, s.
    d_hat_n : ndarray
        The live DOB estimate, N, z up.
    thrust_norm : ndarray
        The thrust sent, 0..1.
    z_m : ndarray
        Altitude used, paper frame (z up), m.
    valid : ndarray or None
        1 where the step produced a setpoint, 0 where not (None if the column is missing).
    hover_thrust_norm : ndarray
        Hover thrust the thrust model used (the HTE's in hte mode); NaN if not recorded.
    """

    time_s: np.ndarray
    d_hat_n: np.ndarray
    thrust_norm: np.ndarray
    z_m: np.ndarray
    valid: np.ndarray | None = None
    hover_thrust_norm: np.ndarray = field(default_factory=lambda: np.zeros(0))


def _read_signals(path: Path) -> FlightSignals:
    from companion.report import read_signals_csv

    try:
        rec = read_signals_csv(path)
    except (OSError, ValueError, KeyError) as exc:
        raise ReplayError(f"{path}: cannot read the flight signals ({exc})") from None
    n = len(rec)

    def col(name: str) -> np.ndarray:
        return rec.data[name] if name in rec.data else np.full(n, np.nan)

    return FlightSignals(col("time_s"), col("d_hat_n"), col("thrust_norm"), col("z_m"),
                         rec.data.get("valid"), col("hover_thrust_norm"))


def open_log(path: str | Path) -> tuple[LogData, FlightSignals | None]:
    """Read a log of any supported kind.

    Returns
    -------
    log : LogData
    signals : FlightSignals or None
        The live loop's record for a ``companion fly`` folder, else None.

    Raises
    ------
    ReplayError
        Missing path, empty file, unknown format, or a file too damaged to read.
    """
    path = Path(path)
    if path.is_dir():
        tlog = path / FLIGHT_TLOG
        if not tlog.is_file():
            raise ReplayError(f"{path}: a folder must be a `companion fly` record holding {FLIGHT_TLOG}")
        log = read_tlog(tlog)
        log.format = "flight"
        log.path = path
        signals = None
        csv_path = path / FLIGHT_SIGNALS
        if csv_path.is_file():
            try:
                signals = _read_signals(csv_path)
            except ReplayError as exc:
                log.warnings.append(str(exc))
        else:
            log.warnings.append(f"no {FLIGHT_SIGNALS} beside {FLIGHT_TLOG}: live estimates not compared")
        return log, signals
    if not path.exists():
        raise ReplayError(f"{path}: no such file or folder")
    try:
        with path.open("rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not head:
        raise ReplayError(f"{path}: the file is empty")
    if head.startswith(ULOG_MAGIC[:4]):
        return read_ulog(path), None
    if looks_like_tlog(head) or path.suffix.lower() == ".tlog":
        return read_tlog(path), None
    raise ReplayError(f"{path}: unknown log format (neither PX4 ULog nor a MAVLink .tlog)")
