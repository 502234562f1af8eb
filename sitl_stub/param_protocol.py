"""PX4's parameter protocol and its MAVLink FTP answer, as the stub serves them (pure, no I/O).

:class:`ParamTable` holds the PX4-named parameters the stub implements, with PX4's types and
bounds, and encodes them for PARAM_VALUE / decodes PARAM_SET (int32 bytewise in the float field,
as PX4). :func:`ftp_nak` answers MAVLink FTP requests (the stub has no file system).
"""

from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import common as mav

from sitl_stub.params import StubParams

__all__ = ["FTP_ERR_UNKNOWN_COMMAND", "FTP_OPCODE_NAK", "ParamTable", "ftp_nak"]


class ParamTable:
    """PX4-named parameters with PX4's types, served over the MAVLink parameter protocol.

    Values are kept as attributes for the hot path (``table.com_of_loss_t_s``); the protocol
    side looks them up by PX4 name. Int32 values travel bytewise in the float field, as PX4
    does (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``).
    """

    #: (PX4 name, attribute, MAV_PARAM_TYPE, lower bound, upper bound)
    SPEC = (
        ("COM_DISARM_LAND", "com_disarm_land_s", mav.MAV_PARAM_TYPE_REAL32, -1.0, 3600.0),
        ("COM_DISARM_PRFLT", "com_disarm_prflt_s", mav.MAV_PARAM_TYPE_REAL32, -1.0, 3600.0),
        ("COM_OBL_RC_ACT", "com_obl_rc_act", mav.MAV_PARAM_TYPE_INT32, 0, 7),
        ("COM_OF_LOSS_T", "com_of_loss_t_s", mav.MAV_PARAM_TYPE_REAL32, 0.001, 60.0),
        ("MAV_SYS_ID", "mav_sys_id", mav.MAV_PARAM_TYPE_INT32, 1, 1),
        ("MPC_LAND_SPEED", "mpc_land_speed_m_s", mav.MAV_PARAM_TYPE_REAL32, 0.1, 5.0),
        ("MPC_THR_HOVER", "mpc_thr_hover", mav.MAV_PARAM_TYPE_REAL32, 0.1, 0.8),
        ("MPC_TILTMAX_AIR", "mpc_tiltmax_air_deg", mav.MAV_PARAM_TYPE_REAL32, 20.0, 89.0),
        ("PD_GRIPPER_TO", "pd_gripper_to_s", mav.MAV_PARAM_TYPE_REAL32, 0.0, 60.0),
    )

    def __init__(self, params: StubParams) -> None:
        self.com_disarm_land_s = float(params.com_disarm_land_s)
        self.com_disarm_prflt_s = float(params.com_disarm_prflt_s)
        self.com_obl_rc_act = int(params.com_obl_rc_act)
        self.com_of_loss_t_s = float(params.com_of_loss_t_s)
        self.mav_sys_id = 1
        self.mpc_land_speed_m_s = 0.7
        self.mpc_thr_hover = float(params.mpc_thr_hover)
        self.mpc_tiltmax_air_deg = 45.0
        self.pd_gripper_to_s = float(params.pd_gripper_to_s)
        self._index = {name: i for i, (name, *_rest) in enumerate(self.SPEC)}

    def __len__(self) -> int:
        return len(self.SPEC)

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def value_message(self, index: int) -> mav.MAVLink_param_value_message:
        """The PARAM_VALUE for parameter ``index`` (0-based)."""
        name, attr, ptype, _lo, _hi = self.SPEC[index]
        value = getattr(self, attr)
        if ptype == mav.MAV_PARAM_TYPE_INT32:
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        else:
            wire = float(value)
        return mav.MAVLink_param_value_message(name.encode(), wire, ptype, len(self.SPEC), index)

    def set_from_wire(self, index: int, wire_value: float, wire_type: int) -> str | None:
        """Apply a PARAM_SET; returns None on success or the reason it was refused."""
        name, attr, ptype, lo, hi = self.SPEC[index]
        if ptype == mav.MAV_PARAM_TYPE_INT32:
            if wire_type in (mav.MAV_PARAM_TYPE_REAL32, 0):
                # a client that does not encode bytewise: accept integral floats
                if not math.isfinite(wire_value) or wire_value != int(wire_value):
                    return f"{name}: {wire_value!r} is not an integer"
                value: float | int = int(wire_value)
            else:
                value = struct.unpack("<i", struct.pack("<f", wire_value))[0]
        else:
            if not math.isfinite(wire_value):
                return f"{name}: {wire_value!r} is not a finite number"
            value = float(wire_value)
        if not lo <= value <= hi:
            return f"{name}: {value!r} is outside [{lo}, {hi}]"
        setattr(self, attr, value)
        return None


#: MAVLink FTP opcodes and errors (PX4 ``MavlinkFTP``): the stub has no file system and answers
#: every request with a NAK carrying ``kErrUnknownCommand``, as PX4 does for unsupported opcodes.
FTP_OPCODE_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7


def ftp_nak(msg, requester_system: int, requester_component: int) -> mav.MAVLink_file_transfer_protocol_message:
    """The NAK answer to a FILE_TRANSFER_PROTOCOL request (same session, next sequence number)."""
    req = bytes(msg.payload)
    seq = int.from_bytes(req[0:2], "little") if len(req) >= 2 else 0
    session = req[2] if len(req) > 2 else 0
    opcode = req[3] if len(req) > 3 else 0
    header = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_OPCODE_NAK, 1, opcode, 0, 0, 0)
    payload = header + bytes([FTP_ERR_UNKNOWN_COMMAND]) + bytes(251 - len(header) - 1)
    return mav.MAVLink_file_transfer_protocol_message(0, requester_system, requester_component, list(payload))
