"""MAVLink 2 message signing on top of pymavlink's ``MAVLink.signing`` (shared by both ends).

The secret is 32 bytes, stored in a key file as 64 hexadecimal characters (one line). Outgoing
packets carry a 48-bit timestamp in 10 us units since 2015-01-01 00:00:00 UTC; nothing is
persisted, so a link starts from the current wall time and :func:`advance_timestamp` keeps it
strictly increasing and never behind the wall clock. Incoming packets must be signed with the
same secret and be newer than the last one of their stream (pymavlink rejects replays per
``(link_id, system, component)``); like PX4 (``mavlink_sign_control.cpp``), only RADIO_STATUS,
ADSB_VEHICLE and COLLISION are accepted unsigned.

The secret never appears in a ``repr``, a log line or an error message. As ssh does for a private
key, a key file that its group or others may read or write (any of the mode bits 0o077) is refused,
with the fix in the message (``chmod 600 FILE``): a secret others can read signs nothing.
"""

from __future__ import annotations

import os
import secrets
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mav

__all__ = [
    "KEY_BYTES", "SIGNATURE_REJECTED", "SigningKeyError", "UNSIGNED_ALLOWED", "advance_timestamp",
    "read_key_file", "setup_signing", "timestamp_now", "write_key_file",
]

#: Length of the signing secret, bytes.
KEY_BYTES = 32
#: pymavlink's ``MAVLink_bad_data.reason`` for a packet that signing rejected.
SIGNATURE_REJECTED = "Invalid signature"
#: Messages accepted without a signature (as PX4 does).
UNSIGNED_ALLOWED = frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS, mav.MAVLINK_MSG_ID_ADSB_VEHICLE,
                              mav.MAVLINK_MSG_ID_COLLISION})
_EPOCH_2015_S = 1420070400


class SigningKeyError(ValueError):
    """A key file that cannot be read or written (the message never contains the key)."""


def timestamp_now() -> int:
    """The signing clock now: 10 us units since 2015-01-01 UTC."""
    return int((time.time() - _EPOCH_2015_S) * 100_000)


def _allow_unsigned(_mav: object, msg_id: int) -> bool:
    return msg_id in UNSIGNED_ALLOWED


def setup_signing(codec: mav.MAVLink, key: bytes, link_id: int = 0) -> None:
    """Sign everything ``codec`` packs and accept only signed packets (except :data:`UNSIGNED_ALLOWED`).

    Raises
    ------
    SigningKeyError
        If ``key`` is not 32 bytes or ``link_id`` is outside 0..255.
    """
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
        raise SigningKeyError(f"signing key must be {KEY_BYTES} bytes")
    if not 0 <= int(link_id) <= 255:
        raise SigningKeyError(f"signing link id must be in 0..255, got {link_id!r}")
    sig = codec.signing
    sig.secret_key = bytes(key)
    sig.link_id = int(link_id)
    sig.timestamp = timestamp_now()
    sig.sign_outgoing = True
    sig.allow_unsigned_callback = _allow_unsigned


def advance_timestamp(codec: mav.MAVLink) -> None:
    """Before packing: never let the signing timestamp fall behind the wall clock."""
    now = timestamp_now()
    if codec.signing.timestamp < now:
        codec.signing.timestamp = now


def read_key_file(path: str | Path) -> bytes:
    """Read a key file (64 hex characters, surrounding whitespace ignored; mode 0600 or stricter).

    Raises
    ------
    SigningKeyError
        Missing or unreadable file, a file its group or others may access (the message names
        ``chmod 600``), or content that is not 64 hex characters.
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise SigningKeyError(f"cannot read signing key file {path}: {exc.strerror}") from None
    if mode & 0o077:
        raise SigningKeyError(f"signing key file {path} is accessible by group or others (mode {mode & 0o777:04o}); "
                              f"a shared secret must be private: run 'chmod 600 {path}'")
    try:
        text = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningKeyError(f"cannot read signing key file {path}: {getattr(exc, 'strerror', None) or 'not ASCII'}") from None
    if len(text) != 2 * KEY_BYTES:
        raise SigningKeyError(f"signing key file {path} must hold {2 * KEY_BYTES} hex characters, "
                              f"it holds {len(text)}")
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise SigningKeyError(f"signing key file {path} is not hexadecimal") from None


def write_key_file(path: str | Path) -> Path:
    """Write a new random key to ``path`` with mode 0600; refuses to overwrite.

    Raises
    ------
    SigningKeyError
        If the file exists or cannot be created.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"{path} exists; refusing to overwrite a signing key") from None
    except OSError as exc:
        raise SigningKeyError(f"cannot create {path}: {exc.strerror}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secrets.token_hex(KEY_BYTES) + "\n")
    os.chmod(path, 0o600)
    return path
