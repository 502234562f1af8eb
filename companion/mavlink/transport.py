"""Asyncio MAVLink 2 transports over UDP and serial, with pymavlink's codec and no blocking loops.

One :class:`MavlinkTransport` owns one link. It encodes outgoing messages with
``pymavlink.dialects.v20.common.MAVLink`` (``pack``), decodes incoming bytes with its
``parse_buffer`` and hands every decoded message to a callback *synchronously, inside the
event loop's read handler*, so a caller that answers telemetry with a setpoint does so without
an extra scheduling hop.

Link kinds (see :mod:`mavkit.url` for the URL spellings)
--------------------------------------------------------------------
``udpin``
    Bind ``HOST:PORT``; reply to the address of the last datagram received. Until someone
    speaks, sends are dropped (and counted as ``tx_no_peer``).
``udpout``
    Bind an ephemeral port and send to ``HOST:PORT`` first; replies are accepted from anyone.

On either UDP kind, :meth:`MavlinkTransport.lock_peer` (called once the autopilot is
identified) pins the peer to the address of the last datagram: from then on datagrams from any
other address are dropped (``rx_foreign_peer``) and replies go only to the peer.

Signing
-------
With a ``signing_key`` (32 bytes) every packet sent is MAVLink 2 signed (timestamp: 10 us units
since 2015-01-01, never behind the wall clock, strictly increasing) and every packet received
must carry a valid, fresh signature (pymavlink checks it and rejects replays per stream);
unsigned, wrongly signed and replayed packets are dropped and counted in
``rx_signature_rejected``. The key is never logged.
``serial``
    A pyserial port in non-blocking mode, read with ``loop.add_reader`` on its descriptor.

Robustness
----------
Malformed bytes (bad prefix, bad CRC, unknown message id, truncated packets) are counted in
:class:`LinkStats` and dropped; they never raise. A UDP datagram is parsed on its own (the
parser is reset after each datagram), so a garbage datagram cannot swallow the next good one.
A send on a closed link, or one the OS refuses, is counted in ``tx_errors`` and does not raise.

Every packet sent and every packet received can be recorded to a ``.tlog``
(:class:`mavkit.tlog.TlogWriter`) stamped with the wall clock, as .tlog readers expect; it is
written by a background thread through a bounded queue, so a slow or full disk never blocks or
raises into the read handler or a send (the error is kept in ``tlog_error``).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from mavkit.signing import SIGNATURE_REJECTED, advance_timestamp, setup_signing
from mavkit.tlog import TlogWriter
from mavkit.url import ConnectionUrl, parse_url

__all__ = ["LinkStats", "MavlinkTransport", "TransportError", "open_transport", "set_realtime_priority"]

_LOG = logging.getLogger(__name__)

MessageCallback = Callable[[mavlink2.MAVLink_message], None]

_SERIAL_READ_BYTES = 4096


class TransportError(OSError):
    """A link could not be opened (the message names the link and the reason)."""


@dataclass
class LinkStats:
    """Counters of one link (mutable; read them, do not write them).

    Attributes
    ----------
    rx_packets : int
        Valid MAVLink packets decoded and delivered.
    rx_bytes : int
        Bytes read from the link.
    rx_bad_packets : int
        Malformed chunks dropped (bad prefix, bad CRC, bad flags, decoder errors).
    rx_bad_bytes : int
        Bytes in those chunks, plus trailing bytes of datagrams that held no complete packet.
    rx_unknown : int
        Packets with a valid frame but a message id the dialect does not know (dropped).
    tx_packets : int
        Packets handed to the OS.
    tx_errors : int
        Sends refused by the OS or attempted on a closed link.
    tx_no_peer : int
        Sends dropped on a ``udpin`` link before any peer spoke.
    rx_foreign_peer : int
        Datagrams dropped because they came from another address than the locked peer.
    rx_signature_rejected : int
        Packets dropped by signing (unsigned, bad signature, replayed).
    """

    rx_packets: int = 0
    rx_bytes: int = 0
    rx_bad_packets: int = 0
    rx_bad_bytes: int = 0
    rx_unknown: int = 0
    tx_packets: int = 0
    tx_errors: int = 0
    tx_no_peer: int = 0
    rx_foreign_peer: int = 0
    rx_signature_rejected: int = 0


class MavlinkTransport:
    """One MAVLink 2 link (UDP or serial) driven by the running asyncio loop.

    Do not construct directly; use :func:`open_transport`.

    Parameters
    ----------
    url : ConnectionUrl
        The parsed link address.
    source_system, source_component : int
        Ids written into every packet this side sends (1..255).
    on_message : callable
        Called with each decoded message, inside the loop's read handler. Exceptions it raises
        are logged and swallowed (the link keeps running).
    tlog : TlogWriter or None
        Where to record every packet sent and received, or None.
    """

    def __init__(self, url: ConnectionUrl, source_system: int, source_component: int,
                 on_message: MessageCallback, tlog: TlogWriter | None, signing_key: bytes = b"",
                 signing_link_id: int = 0) -> None:
        for name, value in (("source_system", source_system), ("source_component", source_component)):
            if not isinstance(value, int) or not 1 <= value <= 255:
                raise ValueError(f"{name} must be an integer in 1..255, got {value!r}")
        self.url = url
        self.stats = LinkStats()
        self._mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._mav.robust_parsing = True
        self.signed = bool(signing_key)
        if signing_key:
            setup_signing(self._mav, signing_key, signing_link_id)
        self._on_message = on_message
        self._tlog = tlog
        self._closed = False
        self._closed_event = asyncio.Event()
        self.close_reason = ""
        self._last_rx_ns = 0
        # UDP state
        self._dgram: asyncio.DatagramTransport | None = None
        self._peer: tuple | None = None
        self._peer_locked = False
        self._last_addr: tuple | None = None
        # serial state
        self._serial = None
        self._fd = -1
        self._tx_backlog = bytearray()
        self._loop = asyncio.get_running_loop()

    # ------------------------------------------------------------------ properties
    @property
    def mav(self) -> mavlink2.MAVLink:
        """The pymavlink codec (use its ``*_encode`` methods to build messages)."""
        return self._mav

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def tlog_error(self) -> str:
        """The tlog's write error (``""``: none, or no tlog), e.g. ``"No space left on device"``."""
        return self._tlog.error if self._tlog is not None else ""

    @property
    def last_rx_ns(self) -> int:
        """``time.perf_counter_ns()`` when the last datagram or serial chunk was read (0 before any).

        Taken before decoding, so ``perf_counter_ns() - last_rx_ns`` inside a message handler is
        the time this process has spent on the packet so far.
        """
        return self._last_rx_ns

    @property
    def peer(self) -> tuple | None:
        """The UDP address packets are sent to (None before a ``udpin`` peer speaks)."""
        return self._peer

    def lock_peer(self) -> None:
        """Pin the UDP peer to the sender of the last datagram (no-op on serial or when locked)."""
        if self._dgram is None or self._peer_locked or self._last_addr is None:
            return
        self._peer = self._last_addr
        self._peer_locked = True
        _LOG.info("%s: locked onto peer %s:%s", self.url, *self._peer[:2])

    async def wait_closed(self) -> None:
        """Return when the link has been closed (by :meth:`close` or by the OS)."""
        await self._closed_event.wait()

    # ------------------------------------------------------------------ sending
    def send(self, msg: mavlink2.MAVLink_message) -> bool:
        """Encode and send one message without blocking.

        Returns
        -------
        bool
            True if the packet was handed to the OS, False if it was dropped (closed link,
            no peer yet, OS error); drops are counted in :attr:`stats`.
        """
        if self._closed:
            self.stats.tx_errors += 1
            return False
        if self.signed:
            advance_timestamp(self._mav)
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        if not self.send_bytes(buf):
            return False
        if self._tlog is not None:
            self._tlog.write(buf)
        return True

    def send_bytes(self, buf: bytes) -> bool:
        """Send already-encoded bytes as they are (not recorded to the tlog: they may be anything)."""
        if self._closed:
            self.stats.tx_errors += 1
            return False
        if self._dgram is not None:
            if self._peer is None:
                self.stats.tx_no_peer += 1
                return False
            try:
                self._dgram.sendto(buf, self._peer)
            except OSError as exc:
                self.stats.tx_errors += 1
                _LOG.debug("%s: send failed: %s", self.url, exc)
                return False
        else:
            if not self._serial_write(buf):
                return False
        self.stats.tx_packets += 1
        return True

    # ------------------------------------------------------------------ receiving
    def _feed(self, data: bytes, datagram: bool) -> None:
        stats = self.stats
        stats.rx_bytes += len(data)
        mav = self._mav
        try:
            msgs = mav.parse_buffer(data)
        except Exception as exc:  # the decoder must never take the loop down
            stats.rx_bad_packets += 1
            stats.rx_bad_bytes += len(data)
            _LOG.debug("%s: decoder error dropped %d bytes: %s", self.url, len(data), exc)
            msgs = None
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        if datagram and mav.buf_len() > 0:
            # A datagram carries whole packets; what is left is garbage, not a packet's head.
            stats.rx_bad_packets += 1
            stats.rx_bad_bytes += mav.buf_len()
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        if not msgs:
            return
        for msg in msgs:
            mid = msg.get_msgId()
            if mid < 0:  # MAVLink_bad_data
                if getattr(msg, "reason", "") == SIGNATURE_REJECTED:
                    stats.rx_signature_rejected += 1
                    continue
                stats.rx_bad_packets += 1
                stats.rx_bad_bytes += len(getattr(msg, "data", b""))
                continue
            if isinstance(msg, mavlink2.MAVLink_unknown):
                stats.rx_unknown += 1
                continue
            stats.rx_packets += 1
            if self._tlog is not None:
                self._tlog.write(msg.get_msgbuf())
            try:
                self._on_message(msg)
            except Exception:  # a consumer bug must not kill the link
                _LOG.exception("%s: message handler failed on %s", self.url, msg.get_type())

    # ------------------------------------------------------------------ UDP plumbing
    def _datagram_received(self, data: bytes, addr: tuple) -> None:
        self._last_rx_ns = time.perf_counter_ns()
        if self._peer_locked:
            if addr != self._peer:
                self.stats.rx_foreign_peer += 1
                return
        else:
            self._last_addr = addr
            if self.url.kind == "udpin":
                self._peer = addr
        self._feed(data, datagram=True)

    def _connection_lost(self, exc: Exception | None) -> None:
        if not self._closed:
            self.close_reason = f"connection lost: {exc}" if exc else "connection lost"
            _LOG.warning("%s: %s", self.url, self.close_reason)
        self._mark_closed()

    # ------------------------------------------------------------------ serial plumbing
    def _serial_readable(self) -> None:
        try:
            data = os.read(self._fd, _SERIAL_READ_BYTES)
        except BlockingIOError:
            return
        except OSError as exc:
            self.close_reason = f"serial read failed: {exc}"
            _LOG.error("%s: %s", self.url, self.close_reason)
            self._teardown()
            return
        if not data:
            self.close_reason = "serial port closed (EOF)"
            _LOG.error("%s: %s", self.url, self.close_reason)
            self._teardown()
            return
        self._last_rx_ns = time.perf_counter_ns()
        self._feed(data, datagram=False)

    def _serial_write(self, buf: bytes) -> bool:
        if self._tx_backlog:
            if len(self._tx_backlog) > 1 << 16:  # a stuck port: drop rather than grow forever
                self.stats.tx_errors += 1
                return False
            self._tx_backlog.extend(buf)
            return True
        try:
            n = os.write(self._fd, buf)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self.stats.tx_errors += 1
            _LOG.debug("%s: write failed: %s", self.url, exc)
            return False
        if n < len(buf):
            self._tx_backlog.extend(buf[n:])
            self._loop.add_writer(self._fd, self._serial_writable)
        return True

    def _serial_writable(self) -> None:
        try:
            n = os.write(self._fd, self._tx_backlog)
        except BlockingIOError:
            return
        except OSError as exc:
            self.stats.tx_errors += 1
            _LOG.debug("%s: write failed: %s", self.url, exc)
            self._tx_backlog.clear()
            n = 0
        del self._tx_backlog[:n]
        if not self._tx_backlog:
            self._loop.remove_writer(self._fd)

    # ------------------------------------------------------------------ closing
    def _mark_closed(self) -> None:
        self._closed = True
        self._closed_event.set()
        if self._tlog is not None:
            self._tlog.flush()

    def _teardown(self) -> None:
        if self._dgram is not None:
            self._dgram.close()
        if self._serial is not None:
            if self._fd >= 0:
                self._loop.remove_reader(self._fd)
                self._loop.remove_writer(self._fd)
            try:
                self._serial.close()
            except OSError:
                pass
            self._serial = None
            self._fd = -1
        self._mark_closed()

    async def close(self) -> None:
        """Close the link and the tlog; safe to call twice."""
        if not self._closed:
            self.close_reason = self.close_reason or "closed"
        self._closed = True
        self._teardown()
        await asyncio.sleep(0)  # let the datagram transport run its connection_lost
        if self._tlog is not None:
            self._tlog.close()

    async def __aenter__(self) -> "MavlinkTransport":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, owner: MavlinkTransport) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self._owner._datagram_received(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable and friends: the peer is not there (yet); keep listening.
        self._owner.stats.tx_errors += 1
        _LOG.debug("%s: %s", self._owner.url, exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self._owner._connection_lost(exc)


async def open_transport(url: str | ConnectionUrl, on_message: MessageCallback, *,
                         source_system: int = 1, source_component: int = 191,
                         tlog_path: str | Path | None = None, signing_key: bytes = b"",
                         signing_link_id: int = 0) -> MavlinkTransport:
    """Open a link and start receiving.

    Parameters
    ----------
    url : str or ConnectionUrl
        ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``serial:DEVICE[:BAUD]`` (see
        :func:`mavkit.url.parse_url`).
    on_message : callable
        Receives each decoded message (inside the loop's read handler).
    source_system, source_component : int
        This side's MAVLink ids, 1..255 (default 1 and 191, an onboard computer on vehicle 1).
    tlog_path : str or Path, optional
        Record every packet sent and received to this ``.tlog`` (wall-clock stamps).
    signing_key : bytes, optional
        MAVLink 2 signing secret (32 bytes); ``b""`` (default) for no signing.
    signing_link_id : int, optional
        Our signing link id (0..255).

    Returns
    -------
    MavlinkTransport

    Raises
    ------
    mavkit.url.UrlError
        For a URL that cannot be parsed.
    TransportError
        If the socket cannot be bound, the host not resolved, or the serial port not opened.
    """
    parsed = parse_url(url) if isinstance(url, str) else url
    tlog = TlogWriter(tlog_path, background=True) if tlog_path else None  # never blocks or raises here
    try:
        transport = MavlinkTransport(parsed, source_system, source_component, on_message, tlog,
                                     signing_key, signing_link_id)
    except ValueError:
        if tlog is not None:
            tlog.close()
        raise
    loop = asyncio.get_running_loop()
    try:
        if parsed.kind in ("udpin", "udpout"):
            await _open_udp(transport, parsed, loop)
        else:
            _open_serial(transport, parsed, loop)
    except BaseException:
        if tlog is not None:
            tlog.close()
        raise
    _LOG.info("opened %s", parsed)
    return transport


async def _open_udp(transport: MavlinkTransport, url: ConnectionUrl, loop: asyncio.AbstractEventLoop) -> None:
    try:
        infos = await loop.getaddrinfo(url.host, url.port, family=socket.AF_INET, type=socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise TransportError(errno.EADDRNOTAVAIL, f"{url}: cannot resolve host {url.host!r}: {exc}") from None
    addr = infos[0][4]
    try:
        if url.kind == "udpin":
            dgram, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(transport), local_addr=addr)
        else:
            dgram, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(transport),
                                                           local_addr=("0.0.0.0", 0))
            transport._peer = addr
    except OSError as exc:
        raise TransportError(exc.errno or errno.EIO, f"{url}: cannot open UDP socket: {exc.strerror or exc}") from None
    transport._dgram = dgram  # type: ignore[assignment]


def _open_serial(transport: MavlinkTransport, url: ConnectionUrl, loop: asyncio.AbstractEventLoop) -> None:
    import serial  # pyserial; imported here so UDP-only users do not pay for it

    try:
        port = serial.Serial(url.device, url.baud, timeout=0, write_timeout=0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise TransportError(errno.ENODEV, f"{url}: cannot open serial port: {exc}") from None
    try:
        fd = port.fileno()
        os.set_blocking(fd, False)
        loop.add_reader(fd, transport._serial_readable)
    except (OSError, AttributeError, NotImplementedError) as exc:
        port.close()
        raise TransportError(errno.EIO, f"{url}: serial port cannot be polled: {exc}") from None
    transport._serial = port
    transport._fd = fd


def set_realtime_priority(enabled: bool, priority: int = 10) -> bool:
    """Run this process under ``SCHED_FIFO`` at ``priority`` (1..99), or back under ``SCHED_OTHER``.

    On a loaded machine the telemetry-to-setpoint latency's tail is set by the OS scheduler, not
    by this code (see ``bench/bench_companion_latency.py``); a companion's control process should
    run at real-time priority. Needs CAP_SYS_NICE (or root).

    Returns
    -------
    bool
        True if the scheduler was changed; False (logged) if the OS refused.
    """
    if not 1 <= int(priority) <= 99:
        raise ValueError(f"priority must be in 1..99, got {priority!r}")
    try:
        if enabled:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError) as exc:
        _LOG.warning("could not change the scheduler (%s): running at normal priority", exc)
        return False
    return True
