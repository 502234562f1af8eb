"""Serve a recorded ``.tlog`` as a live MAVLink vehicle on UDP.

The vehicle's own packets (system 1, component 1: heartbeats, telemetry, acks) are sent again,
byte for byte as recorded, re-timed by their recording stamps divided by ``speed``. Like PX4's
offboard link, the player binds a local port and speaks first to ``connect_url``; once a peer
talks to it, it answers that peer instead. Packets the peer sends are read and counted, never
acted on: a recording cannot obey commands, so a COMMAND_LONG / COMMAND_INT addressed to the
vehicle is answered at once with ``MAV_RESULT_DENIED`` (clients fail fast instead of retrying
into a timeout). So the companion, MAVSDK or a ground station can connect to recorded data
exactly as to a vehicle.

Run it with ``sitl-stub --replay LOG [--speed X]`` or ``python -m sitl_stub.playback LOG``.
"""

from __future__ import annotations

import argparse
import logging
import math
import select
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from mavkit.url import UrlError, parse_url

__all__ = ["PlaybackError", "PlaybackStats", "load_vehicle_packets", "main", "run_playback"]

_LOG = logging.getLogger(__name__)
_STAMP = struct.Struct(">Q")
_VEHICLE = (1, 1)
_HEARTBEAT_ID = 0


class PlaybackError(ValueError):
    """The recording cannot be played (the message says why)."""


@dataclass(frozen=True)
class PlaybackStats:
    """What one playback did.

    Attributes
    ----------
    sent : int
        Packets sent to the peer.
    heartbeats : int
        Of which HEARTBEAT.
    skipped : int
        Records of the log not sent (not from system 1 / component 1, or damaged).
    received : int
        Packets received from peers.
    wall_s : float
        Wall time the playback took, s.
    log_span_s : float
        Span of the recording stamps of the packets sent, s.
    peer : str
        The last address the player sent to, ``host:port``.
    stopped : bool
        True if stopped early (``stop`` event or interrupt).
    """

    sent: int
    heartbeats: int
    skipped: int
    received: int
    wall_s: float
    log_span_s: float
    peer: str
    stopped: bool


def load_vehicle_packets(log_path: str | Path) -> tuple[list[tuple[int, bytes, int, int]], int, list[str]]:
    """The vehicle's packets of a ``.tlog``, checked, with their stamps.

    Returns
    -------
    packets : list of (stamp_us, packet, msgid, vehicle_us)
        In file order; each packet decodes with a valid CRC. ``vehicle_us`` is the vehicle clock
        (``time_boot_ms`` of the packet, or of the latest one before it that has one).
    skipped : int
        Records left out.
    warnings : list of str
        Damage found in the file.

    Raises
    ------
    PlaybackError
        Missing or empty file, or no vehicle packet in it.
    """
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from mavkit.tlog import frame_records

    path = Path(log_path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PlaybackError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not data:
        raise PlaybackError(f"{path}: the file is empty")
    mav = mavlink.MAVLink(None)
    warnings: list[str] = []
    packets: list[tuple[int, bytes, int, int]] = []
    skipped = 0
    vehicle_us = -1
    for pos, end, msgid, src_sys, src_comp in frame_records(data, warnings, mav):
        if (src_sys, src_comp) != _VEHICLE:
            skipped += 1
            continue
        raw = data[pos + 8:end]
        try:
            msg = mav.decode(bytearray(raw))
        except Exception:  # damaged packet: a client would drop it too
            skipped += 1
            continue
        boot_ms = getattr(msg, "time_boot_ms", None)
        if isinstance(boot_ms, int):
            vehicle_us = boot_ms * 1000
        packets.append((_STAMP.unpack_from(data, pos)[0], raw, msgid, vehicle_us))
    if not packets:
        why = "; ".join(warnings) or "no packet from system 1 / component 1"
        raise PlaybackError(f"{path}: nothing to play ({why})")
    first_us = next((p[3] for p in packets if p[3] >= 0), 0)
    packets = [(a, b, c, first_us if d < 0 else d) for a, b, c, d in packets]
    return packets, skipped, warnings


def _parse_bind(bind: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``udpin:HOST:PORT``) to a socket address; port 0 picks a free port."""
    text = bind.strip()
    for scheme in ("udpin://", "udpin:", "udp://"):
        if text.lower().startswith(scheme):
            text = text[len(scheme):]
            break
    host, sep, port = text.rpartition(":")
    try:
        value = int(port)
    except ValueError:
        raise PlaybackError(f"bind {bind!r}: expected HOST:PORT") from None
    if not sep or not 0 <= value < 65536:
        raise PlaybackError(f"bind {bind!r}: expected HOST:PORT with a port in 0..65535")
    return host or "0.0.0.0", value


def run_playback(log_path: str | Path, *, speed: float = 1.0, connect_url: str = "udpout:127.0.0.1:14540",
                 bind: str = "0.0.0.0:14580", stop: threading.Event | None = None,
                 clock: str = "stamps") -> PlaybackStats:
    """Play a recorded ``.tlog`` as a live vehicle until its end.

    Parameters
    ----------
    log_path : str or Path
        The recording.
    speed : float
        Playback rate: 1 real time, 2 twice as fast. Range (0, 1000], unitless.
    connect_url : str
        ``udpout:HOST:PORT`` (speak first to that address, as PX4 does to 14540) or
        ``udpin:HOST:PORT`` (bind there and wait for a peer; ``bind`` is then ignored).
    bind : str
        ``HOST:PORT`` the player sends from and listens on (port 0: any free port).
    stop : threading.Event, optional
        Set it to end the playback early.
    clock : {"stamps", "vehicle"}
        Pace by the recording stamps (default: the wall clock of the recording) or by the
        vehicle's own clock (``time_boot_ms``): use ``"vehicle"`` for a recording made in lockstep,
        whose wall-clock stamps run faster than the flight.

    Returns
    -------
    PlaybackStats

    Raises
    ------
    PlaybackError
        Bad speed, URL or bind address, or an unplayable file.
    """
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and 0.0 < speed <= 1000.0):
        raise PlaybackError(f"speed must be in (0, 1000], got {speed!r}")
    if clock not in ("stamps", "vehicle"):
        raise PlaybackError(f"clock must be 'stamps' or 'vehicle', got {clock!r}")
    col = 0 if clock == "stamps" else 3
    try:
        url = parse_url(connect_url)
    except UrlError as exc:
        raise PlaybackError(str(exc)) from None
    if url.kind == "serial":
        raise PlaybackError(f"{connect_url!r}: playback serves UDP only")
    packets, skipped, warnings = load_vehicle_packets(log_path)
    for w in warnings:
        _LOG.warning("%s: %s", log_path, w)
    if not any(p[2] == _HEARTBEAT_ID for p in packets):
        _LOG.warning("%s: the recording holds no vehicle HEARTBEAT; clients may not see a vehicle", log_path)

    if url.kind == "udpin":
        local, peer = (url.host, url.port), None
    else:
        local, peer = _parse_bind(bind), (url.host, url.port)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(local)
    except OSError as exc:
        sock.close()
        raise PlaybackError(f"cannot bind UDP {local[0]}:{local[1]}: {exc.strerror or exc}") from None
    sock.setblocking(False)
    # the same start line as the simulating stub, which StubProcess waits for
    _LOG.info("sitl-stub listening on %s:%d (playback of %d packets of %s at %gx, speaking to %s)",
              *sock.getsockname()[:2], len(packets), log_path, speed, "nobody yet" if peer is None else "%s:%d" % peer)

    denier = _CommandDenier()
    sent = heartbeats = received = 0
    stopped = False
    t_wall0 = time.monotonic()
    stamp0 = packets[0][col]
    due_prev = 0.0
    try:
        for item in packets:
            stamp, raw, msgid = item[col], item[1], item[2]
            due = max(due_prev, (stamp - stamp0) * 1e-6 / speed)  # stamps that go back: send at once
            due_prev = due
            while True:
                if stop is not None and stop.is_set():
                    stopped = True
                    break
                wait = t_wall0 + due - time.monotonic()
                readable, _, _ = select.select([sock], [], [], max(0.0, min(wait, 0.1)))
                if readable:
                    got, peer = _drain(sock, peer, denier)
                    received += got
                if wait <= 0.0:
                    break
            if stopped:
                break
            if peer is None:
                continue  # udpin: nobody to speak to yet
            try:
                sock.sendto(raw, peer)
            except OSError as exc:  # peer gone (ICMP unreachable): keep playing, as a vehicle would
                _LOG.debug("send to %s failed: %s", peer, exc)
                continue
            sent += 1
            heartbeats += msgid == _HEARTBEAT_ID
    except KeyboardInterrupt:
        stopped = True
    finally:
        sock.close()
    return PlaybackStats(sent=sent, heartbeats=heartbeats, skipped=skipped, received=received,
                         wall_s=time.monotonic() - t_wall0, log_span_s=(packets[-1][col] - stamp0) * 1e-6,
                         peer="" if peer is None else f"{peer[0]}:{peer[1]}", stopped=stopped)


class _CommandDenier:
    """Answers commands addressed to the vehicle with MAV_RESULT_DENIED, as system 1 component 1."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self._mavlink = mavlink
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._codec = mavlink.MAVLink(None, srcSystem=_VEHICLE[0], srcComponent=_VEHICLE[1])
        self.denied = 0

    def answers(self, datagram: bytes) -> list[bytes]:
        """ACK packets for the commands in one received datagram (none for anything else)."""
        ml = self._mavlink
        try:
            msgs = self._parser.parse_buffer(datagram) or []
        except Exception:  # a malformed datagram: nothing to answer
            return []
        out = []
        for msg in msgs:
            if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
                continue
            if msg.target_system != _VEHICLE[0] or msg.target_component not in (0, _VEHICLE[1]):
                continue
            ack = self._codec.command_ack_encode(msg.command, ml.MAV_RESULT_DENIED, 0, 0,
                                                 msg.get_srcSystem(), msg.get_srcComponent())
            out.append(bytes(ack.pack(self._codec)))
            self.denied += 1
        return out


def _drain(sock: socket.socket, peer: tuple[str, int] | None,
           denier: "_CommandDenier") -> tuple[int, tuple[str, int] | None]:
    """Read every waiting datagram; the last sender becomes the peer; commands are denied."""
    got = 0
    while True:
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return got, peer
        except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
            return got, peer
        got += 1
        peer = (addr[0], addr[1])
        for ack in denier.answers(data):
            try:
                sock.sendto(ack, peer)
            except OSError:
                pass


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl_stub.playback LOG [--speed X] [--connect URL] [--bind HOST:PORT]``."""
    parser = argparse.ArgumentParser(prog="python -m sitl_stub.playback",
                                     description="Serve a recorded .tlog as a live MAVLink vehicle on UDP.")
    parser.add_argument("log", type=Path, help="the .tlog to play")
    parser.add_argument("--speed", type=float, default=1.0, help="playback rate (default 1: real time)")
    parser.add_argument("--connect", default="udpout:127.0.0.1:14540",
                        help="where to speak first (default udpout:127.0.0.1:14540), or udpin:HOST:PORT to wait")
    parser.add_argument("--bind", default="0.0.0.0:14580", help="local HOST:PORT (default 0.0.0.0:14580)")
    parser.add_argument("--clock", choices=("stamps", "vehicle"), default="stamps",
                        help="pace by the recording stamps (default) or by the vehicle clock (lockstep recordings)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        stats = run_playback(args.log, speed=args.speed, connect_url=args.connect, bind=args.bind, clock=args.clock)
    except PlaybackError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"played {stats.sent} packets ({stats.heartbeats} heartbeats) of {stats.log_span_s:.1f} s "
          f"in {stats.wall_s:.1f} s to {stats.peer or 'nobody'}; {stats.skipped} records skipped, "
          f"{stats.received} packets received")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
