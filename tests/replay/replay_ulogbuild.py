"""A writer of small, real PX4 ULog files (the format PX4's logger writes; read back by pyulog).

Only what the replay tests need: one file header, flag bits, message formats, an info and a
parameter message, subscriptions and data messages, all little-endian as PX4 writes them.
"""

from __future__ import annotations

import struct
from pathlib import Path

MAGIC = b"ULog\x01\x12\x35"

# topic -> [(type, name, struct code)] after the timestamp
TOPICS = {
    "vehicle_status": [("uint8_t", "arming_state", "B"), ("uint8_t", "nav_state", "B")],
    "vehicle_land_detected": [("bool", "landed", "B"), ("bool", "maybe_landed", "B")],
    "vehicle_local_position": [("float", "z", "f"), ("float", "vz", "f"), ("float", "az", "f"),
                               ("bool", "z_valid", "B")],
    "vehicle_attitude": [("float[4]", "q", "4f")],
    "vehicle_thrust_setpoint": [("float[3]", "xyz", "3f")],
    "actuator_controls_0": [("float[8]", "control", "8f")],
    "hover_thrust_estimate": [("float", "hover_thrust", "f"), ("float", "hover_thrust_var", "f"), ("bool", "valid", "B")],
}


def _msg(kind: bytes, body: bytes) -> bytes:
    return struct.pack("<HB", len(body), kind[0]) + body


def _layout(fields: list[tuple[str, str, str]]) -> tuple[str, str]:
    """(ULog format text of the fields, struct code); no trailing padding (PX4 does not log it)."""
    text = "uint64_t timestamp;" + "".join(f"{t} {n};" for t, n, _ in fields)
    return text, "<Q" + "".join(c for _, _, c in fields)


class UlogWriter:
    """Collects samples, then writes the file with :meth:`write`."""

    def __init__(self, path: Path, *, mpc_thr_hover: float = 0.5) -> None:
        self.path = path
        self.mpc_thr_hover = mpc_thr_hover
        self.samples: list[tuple[int, str, tuple]] = []

    def add(self, t_s: float, topic: str, *values: float) -> None:
        self.samples.append((int(round(t_s * 1e6)), topic, values))

    def write(self) -> Path:
        out = bytearray(MAGIC + b"\x01" + struct.pack("<Q", 0))
        out += _msg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
        key = b"char[3] sys_name"
        out += _msg(b"I", bytes([len(key)]) + key + b"PX4")
        key = b"float MPC_THR_HOVER"
        out += _msg(b"P", bytes([len(key)]) + key + struct.pack("<f", self.mpc_thr_hover))
        codes = {}
        for name, fields in TOPICS.items():
            text, code = _layout(fields)
            codes[name] = struct.Struct(code)
            out += _msg(b"F", f"{name}:{text}".encode())
        ids = {name: i for i, name in enumerate(TOPICS)}
        for name, i in ids.items():
            out += _msg(b"A", struct.pack("<BH", 0, i) + name.encode())
        for stamp, topic, values in sorted(self.samples, key=lambda s: s[0]):
            out += _msg(b"D", struct.pack("<H", ids[topic]) + codes[topic].pack(stamp, *values))
        self.path.write_bytes(bytes(out))
        return self.path


def write_payload_hover_ulog(path: Path, *, thrust_topic: str = "vehicle_thrust_setpoint", h_empty: float = 0.45,
                             h_box: float = 0.6, t_grab_s: float = 10.0, px4_tau_s: float = 5.0) -> Path:
    """A hover at 1 m from 2 s to 23 s (armed 1..24 s) whose hover thrust steps from ``h_empty`` to
    ``h_box`` at ``t_grab_s``; PX4's logged hover-thrust estimate follows with time constant
    ``px4_tau_s``. The altitude is held perfectly: the thrust setpoint is the hover thrust."""
    import math

    w = UlogWriter(path, mpc_thr_hover=h_empty)
    for k in range(2500):
        t = 0.01 * k
        air = 2.0 <= t < 23.0
        if k % 50 == 0:
            w.add(t, "vehicle_status", 2 if 1.0 <= t < 24.0 else 1, 14)
            w.add(t, "vehicle_land_detected", 0 if air else 1, 0)
        thrust = (h_box if t >= t_grab_s else h_empty) if air else 0.0
        w.add(t, "vehicle_local_position", -1.0 if air else 0.0, 0.0, 0.0, 1)
        w.add(t, "vehicle_attitude", 1.0, 0.0, 0.0, 0.0)
        if thrust_topic == "vehicle_thrust_setpoint":
            w.add(t + 0.001, thrust_topic, 0.0, 0.0, -thrust)
        else:
            w.add(t + 0.001, thrust_topic, 0.0, 0.0, 0.0, thrust, 0.0, 0.0, 0.0, 0.0)
        if k % 10 == 0 and air:
            ht = h_box + (h_empty - h_box) * math.exp(-(t - t_grab_s) / px4_tau_s) if t >= t_grab_s else h_empty
            w.add(t, "hover_thrust_estimate", ht, 1e-4, 1)
    return w.write()
