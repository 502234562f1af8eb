"""PX4 ``.ulg`` source (pyulog): the topics the estimators need, reduced to :class:`LogData`.

Topics read: ``vehicle_local_position`` (z, vz, az while ``z_valid``), ``vehicle_attitude``
(tilt from the quaternion), ``vehicle_thrust_setpoint`` (PX4 >= 1.13; thrust = ``-xyz[2]``) or,
in older firmware, ``actuator_controls_0`` (``control[3]``), ``vehicle_status``
(``arming_state == 2`` is armed in every PX4 version), ``vehicle_land_detected`` (``landed``) and
``hover_thrust_estimate`` (PX4's own estimate, kept where ``valid``). Time is the ULog
timestamp / 1e6 (seconds since boot).
"""

from __future__ import annotations

import contextlib
import io
import logging
from pathlib import Path

import numpy as np

from companion.replay.logdata import LogData, ReplayError, Series, make_series

__all__ = ["read_ulog", "ULOG_MAGIC"]

_LOG = logging.getLogger(__name__)

#: The first bytes of every ULog file.
ULOG_MAGIC = b"ULog\x01\x12\x35"

_ARMING_STATE_ARMED = 2


def _first(ulog: object, name: str) -> dict[str, np.ndarray] | None:
    """The data of instance 0 of a topic (the lowest multi id), or None."""
    found = [d for d in ulog.data_list if d.name == name]  # type: ignore[attr-defined]
    if not found:
        return None
    data = min(found, key=lambda d: d.multi_id).data
    return data if len(data.get("timestamp", ())) else None


def _changes(t_s: np.ndarray, value: np.ndarray) -> Series:
    """Only the samples where ``value`` changes (the first one included)."""
    if value.shape[0] == 0:
        return make_series(t_s, value)
    keep = np.ones(value.shape[0], dtype=bool)
    keep[1:] = value[1:] != value[:-1]
    return make_series(t_s[keep], value[keep])


def _cut_at(path: Path) -> int | None:
    """Offset where the last ULog message runs past the end of the file, or None if none does.

    Every ULog message after the 16-byte file header starts with a 2-byte little-endian size and
    a 1-byte type, so the chain of sizes says whether the file ends on a message boundary.
    """
    try:
        data = path.read_bytes()
    except OSError:
        return None
    pos, n = 16, len(data)
    while pos + 3 <= n:
        pos += 3 + (data[pos] | (data[pos + 1] << 8))
    return None if pos == n else min(pos, n)


def read_ulog(path: str | Path) -> LogData:
    """Read a PX4 ULog file.

    Raises
    ------
    ReplayError
        If the file is missing, empty or not a readable ULog, or holds no data message at all
        (a header followed by garbage).
    """
    path = Path(path)
    try:
        from pyulog import ULog
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ReplayError(f"pyulog is needed to read {path}: {exc}") from None
    # pyulog reports damage by printing; keep it out of the CLI's output and turn it into warnings
    chatter = io.StringIO()
    try:
        with contextlib.redirect_stdout(chatter):
            inventory = ULog(str(path))
    except FileNotFoundError:
        raise ReplayError(f"cannot read {path}: no such file") from None
    except Exception as exc:  # pyulog raises its own and struct/Unicode errors on damaged headers
        raise ReplayError(f"{path}: not a readable ULog file ({exc})") from None
    out = LogData(path=path, format="ulog", autopilot="PX4")
    lines = [ln for ln in chatter.getvalue().splitlines() if ln.strip()]
    if getattr(inventory, "file_corruption", False) or lines:
        out.warnings.append(f"pyulog found damage in the file ({len(lines)} message(s)); data read up to it kept")

    cut = _cut_at(path)
    if cut is not None:
        out.warnings.append(f"the file ends inside a message (cut short at byte {cut}); data before it kept")
    counts: dict[str, int] = {}
    for d in inventory.data_list:
        counts[d.name] = counts.get(d.name, 0) + len(d.data["timestamp"])
    if not any(counts.values()):  # a header, then nothing pyulog could read: not a flight log at all
        damage = "; the rest is damaged" if out.warnings else ""
        raise ReplayError(f"{path}: a ULog header but no data messages after it{damage} (not a readable flight log)")
    out.message_counts = dict(sorted(counts.items()))
    out.t_first_s = inventory.start_timestamp * 1e-6
    out.t_last_s = inventory.last_timestamp * 1e-6
    param = inventory.initial_parameters.get("MPC_THR_HOVER")
    out.hover_thrust_param_norm = float(param) if param is not None else None

    lp = _first(inventory, "vehicle_local_position")
    if lp is not None:
        t = lp["timestamp"] * 1e-6
        ok = lp["z_valid"].astype(bool) if "z_valid" in lp else np.ones(t.shape[0], dtype=bool)
        if not ok.all():
            out.warnings.append(f"vehicle_local_position: {int((~ok).sum())} sample(s) with z_valid false dropped")
        out.z_ned_m = make_series(t[ok], lp["z"][ok])
        out.vz_ned_m_s = make_series(t[ok], lp["vz"][ok])
        if "az" in lp:
            out.az_ned_m_s2 = make_series(t[ok], lp["az"][ok])
    att = _first(inventory, "vehicle_attitude")
    if att is not None:
        qx, qy = att["q[1]"].astype(np.float64), att["q[2]"].astype(np.float64)
        out.tilt_cos = make_series(att["timestamp"] * 1e-6, 1.0 - 2.0 * (qx * qx + qy * qy))
    tsp = _first(inventory, "vehicle_thrust_setpoint")
    act = _first(inventory, "actuator_controls_0")
    if tsp is not None and "xyz[2]" in tsp:
        out.thrust_norm = make_series(tsp["timestamp"] * 1e-6, -tsp["xyz[2]"].astype(np.float64))
        out.thrust_source = "vehicle_thrust_setpoint.xyz[2]"
    elif act is not None and "control[3]" in act:
        out.thrust_norm = make_series(act["timestamp"] * 1e-6, act["control[3]"])
        out.thrust_source = "actuator_controls_0.control[3]"
    st = _first(inventory, "vehicle_status")
    if st is not None:
        armed = (st["arming_state"] == _ARMING_STATE_ARMED).astype(np.float64)
        out.armed = _changes(st["timestamp"] * 1e-6, armed)
    else:
        out.warnings.append("no vehicle_status topic: armed state unknown")
    ld = _first(inventory, "vehicle_land_detected")
    if ld is not None:
        out.in_air = _changes(ld["timestamp"] * 1e-6, 1.0 - ld["landed"].astype(np.float64))
    hte = _first(inventory, "hover_thrust_estimate")
    if hte is not None:
        valid = hte["valid"].astype(bool) if "valid" in hte else np.ones(len(hte["timestamp"]), dtype=bool)
        out.px4_hover_thrust = make_series(hte["timestamp"][valid] * 1e-6, hte["hover_thrust"][valid])
    return out
