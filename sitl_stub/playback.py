"""Serve a recorded ``.tlog`` as a live MAVLink vehicle on UDP.

The vehicle's own packets (system 1, component 1: heartbeats, telemetry, acks) are sent again,
byte for byte as recorded, re-timed by the vehicle's own clock (the ``time_boot_ms`` they carry)
divided by ``speed``, whatever the recording's wall pace: a lockstep flight recorded in a fraction
of its flight time plays for its flight time (``clock="stamps"`` paces by the recording stamps
instead). Like PX4's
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
import signal
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from mavkit.url import UrlError, parse_url

__all__ = ["PlaybackError", "PlaybackStats", "load_vehicle_packets", "main", "play_until_signalled", "playback_schedule",
           "run_playback"]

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
    clock : str
        The clock the playback was paced by: ``"vehicle"`` or ``"stamps"``.
    speed : float
        Playback rate asked for (2: twice as fast as recorded).
    played_span_s : float
        Span of the paced clock covered by the packets sent (``log_span_s`` when not stopped), s.
    max_late_s : float
        Largest delay of a send after its due time (a loaded machine), s.
    """

    sent: int
    heartbeats: int
    skipped: int
    received: int
    wall_s: float
    log_span_s: float
    peer: str
    stopped: bool
    clock: str = "vehicle"
    speed: float = 1.0
    played_span_s: float = 0.0
    max_late_s: float = 0.0

    def summary(self) -> str:
        """One line for a person: what was played, how fast, to whom."""
        clock = "vehicle time" if self.clock == "vehicle" else "recording time"
        rate = self.played_span_s / self.wall_s if self.wall_s > 0.0 else math.inf
        end = "stopped early" if self.stopped else "played to the end"
        return (f"replay {end}: {self.played_span_s:.1f} s of {self.log_span_s:.1f} s of {clock} in "
                f"{self.wall_s:.1f} s wall ({rate:.2f}x, asked {self.speed:g}x), {self.sent} packets sent "
                f"({self.heartbeats} heartbeats) to {self.peer or 'nobody'}, {self.received} packets received, "
                f"{self.skipped} records skipped, latest send {1e3 * self.max_late_s:.0f} ms after its time")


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


def playback_schedule(packets: list[tuple[int, bytes, int, int]], speed: float, clock: str) -> list[float]:
    """When each packet is due, seconds after the first, for a playback at ``speed``.

    Parameters
    ----------
    packets : list of (stamp_us, packet, msgid, vehicle_us)
        As :func:`load_vehicle_packets` returns them.
    speed : float
        Playback rate (2: twice as fast as recorded), > 0.
    clock : {"vehicle", "stamps"}
        Pace by the vehicle clock (``vehicle_us``) or the recording stamps (``stamp_us``).

    Returns
    -------
    list of float
        Due times, non-decreasing: a clock that goes back (a reboot, a stamp out of order) sends
        its packets at once instead of waiting for it to come round again.
    """
    col = 0 if clock == "stamps" else 3
    t0 = packets[0][col] if packets else 0
    due, out = 0.0, []
    for item in packets:
        due = max(due, (item[col] - t0) * 1e-6 / speed)
        out.append(due)
    return out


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
                 clock: str = "vehicle") -> PlaybackStats:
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
    clock : {"vehicle", "stamps"}
        Pace by the vehicle's own clock (default: ``time_boot_ms``, so a recording made in
        lockstep, whose wall stamps ran faster than the flight, plays at its flight's pace) or by
        the recording stamps (the wall clock of the recording). A recording with no
        ``time_boot_ms`` at all is paced by its stamps, with a warning.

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
    if clock == "vehicle" and packets[-1][3] == packets[0][3] and packets[-1][0] != packets[0][0]:
        _LOG.warning("%s: no vehicle time (time_boot_ms) in the recording; paced by its stamps", log_path)
        clock = "stamps"
    col = 0 if clock == "stamps" else 3
    schedule = playback_schedule(packets, speed, clock)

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
    max_late = 0.0
    played = 0  # packets whose due time was reached
    t_wall0 = time.monotonic()
    try:
        for item, due in zip(packets, schedule):
            raw, msgid = item[1], item[2]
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
            played += 1
            max_late = max(max_late, -wait)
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
                         wall_s=time.monotonic() - t_wall0, log_span_s=(packets[-1][col] - packets[0][col]) * 1e-6,
                         peer="" if peer is None else f"{peer[0]}:{peer[1]}", stopped=stopped, clock=clock,
                         speed=float(speed), played_span_s=schedule[played - 1] * speed if played else 0.0,
                         max_late_s=max_late)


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
    parser.add_argument("--clock", choices=("vehicle", "stamps"), default="vehicle",
                        help="pace by the vehicle clock, time_boot_ms (default), or by the recording stamps")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return play_until_signalled(args.log, speed=args.speed, connect_url=args.connect, bind=args.bind,
                                clock=args.clock)


def play_until_signalled(log_path: str | Path, **kwargs) -> int:
    """:func:`run_playback` for a command line: SIGINT and SIGTERM end it early, the summary line
    is printed either way. Returns the exit code (0 played or stopped, 1 unplayable)."""
    stop = threading.Event()
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {sig: signal.getsignal(sig) for sig in signals}
    for sig in signals:
        signal.signal(sig, lambda *_: stop.set())
    try:
        stats = run_playback(log_path, stop=stop, **kwargs)
    except PlaybackError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(stats.summary(), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
