"""The stub's MAVLink endpoint: UDP transport, clock (real time or lockstep), streams, faults, logs.

:class:`StubEndpoint` is the sans-I/O core: it owns the :class:`~sitl_stub.sim.Simulator`, the
:class:`~sitl_stub.autopilot.Autopilot`, the :class:`~sitl_stub.streams.StreamScheduler` and the
codec (pymavlink's MAVLink 2 ``common`` dialect, robust parsing: a malformed or unknown packet is
counted and dropped, never raised). :func:`serve` wraps it in an asyncio UDP socket and a clock.

Clock
-----
Real time (default): one control period (``StubParams.lockstep_period_s``, 0.01 s) of physics
per period of wall time. Lockstep: each valid SET_ATTITUDE_TARGET advances the simulation by
exactly one period and then the streams due in it are sent (a duplicated datagram, same sender and
sequence number as one of the last 8 setpoints, does not: ``duplicate_setpoints``). The lockstep clock starts with the
first setpoint or arming (before that the vehicle sits at t = 0 and a heartbeat goes out each
wall second). When no setpoint has arrived for ``lockstep_idle_s`` of wall time after the clock
started, the stub idles: it advances in real time, so heartbeats, auto-disarm and the
offboard-loss failsafe work without a stepping client. Driven the same way, a lockstep run is
bit-for-bit repeatable for a seed (without signing: signatures carry wall-clock timestamps).

Peer and signing
----------------
Like PX4, the stub sends to ``remote_host:remote_port`` until a peer speaks and then locks onto
that first partner: datagrams from any other address are dropped (``foreign_dropped``) and
replies go only to it. With ``signing_key`` every packet is MAVLink 2 signed and unsigned,
wrongly signed or replayed packets are dropped (``signature_rejected``), except the few that
PX4 accepts unsigned (:data:`mavkit.signing.UNSIGNED_ALLOWED`). The counters are logged at exit.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pymavlink.dialects.v20 import common as mav

from mavkit.signing import SIGNATURE_REJECTED, advance_timestamp, setup_signing
from mavkit.tlog import TlogWriter
from sitl_stub.autopilot import Autopilot, AutopilotOptions
from sitl_stub.faults import DOWNLINK, UPLINK, FaultConfig, FaultInjector
from sitl_stub.load_cell import LoadCell
from sitl_stub.params import StubParams
from sitl_stub.sim import Simulator
from sitl_stub.streams import StreamScheduler, Telemetry

__all__ = ["ServerConfig", "StubEndpoint", "serve", "LOCKSTEP_EPOCH_US"]

_LOG = logging.getLogger(__name__)

#: tlog timestamps in lockstep: this fixed epoch (2023-11-14T22:13:20Z) plus simulated time.
LOCKSTEP_EPOCH_US = 1_700_000_000_000_000
#: Wall time between two flushes of the truth CSV, s: what a SIGKILL of the stub can lose.
TRUTH_FLUSH_S = 0.2
_TRUTH_HEADER = ("t_s,pos_n_m,pos_e_m,pos_d_m,vel_n_m_s,vel_e_m_s,vel_d_m_s,roll_rad,pitch_rad,yaw_rad,"
                 "payload_force_n,crashed\n")
#: Extra truth columns of the pickup scenario (sitl_stub.pickup.PickupTruth).
_PICKUP_COLUMNS = ("box_pos_d_m,box_vel_d_m_s,linked,support_n,snag_n,lift_off_s,box_touchdown_s,"
                   "box_touchdown_speed_m_s,box_touchdown_surface_m")
_SNAPSHOT_IDS = (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                 mav.MAVLINK_MSG_ID_SYS_STATUS, mav.MAVLINK_MSG_ID_HOME_POSITION)


@dataclass(frozen=True)
class ServerConfig:
    """How the stub is wired and clocked.

    Attributes
    ----------
    bind_host, bind_port : str, int
        Local UDP address. Default 0.0.0.0:14580 (PX4 SITL's offboard link).
    remote_host, remote_port : str, int
        Where to speak first. Default 127.0.0.1:14540. After a peer talks, replies go to it.
    lockstep : bool
        Lockstep clock (see the module docstring). Default False (real time).
    lockstep_idle_s : float
        Wall time without setpoints after which lockstep idles in real time. Default 0.5, s.
    seed : int
        Seed of the sensor noise and of the fault injector. Default 0.
    faults : FaultConfig
    tlog_path, truth_csv_path : Path or None
        Record every packet sent and received / the simulated truth each period. Default None.
    duration_s : float or None
        Stop after this much simulated time. Default None (run until interrupted).
    signing_key : bytes
        MAVLink 2 signing secret (32 bytes; ``b""``: no signing). Never logged. Default ``b""``.
    """

    bind_host: str = "0.0.0.0"
    bind_port: int = 14580
    remote_host: str = "127.0.0.1"
    remote_port: int = 14540
    lockstep: bool = False
    lockstep_idle_s: float = 0.5
    seed: int = 0
    faults: FaultConfig = field(default_factory=FaultConfig)
    tlog_path: Path | None = None
    truth_csv_path: Path | None = None
    duration_s: float | None = None
    signing_key: bytes = field(default=b"", repr=False)

    def __post_init__(self) -> None:
        if self.signing_key and len(self.signing_key) != 32:
            raise ValueError("signing_key must be 32 bytes")
        for name in ("bind_port", "remote_port"):
            port = getattr(self, name)
            if not (isinstance(port, int) and 0 <= port < 65536):
                raise ValueError(f"{name} = {port!r} is not a UDP port")
        if not (math.isfinite(self.lockstep_idle_s) and self.lockstep_idle_s > 0):
            raise ValueError(f"lockstep_idle_s = {self.lockstep_idle_s!r} must be > 0 s")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s = {self.duration_s!r} must be > 0 s")


class StubEndpoint:
    """Sans-I/O core of the stub: bytes in, bytes out, one :meth:`tick` per control period.

    Parameters
    ----------
    config : ServerConfig
    params : StubParams
    options : AutopilotOptions, optional
    transmit : callable, optional
        ``transmit(packet: bytes, delay_s: float)`` puts one packet on the wire (after the fault
        injector's delay). Default: discard (useful for tests of the core).
    """

    def __init__(self, config: ServerConfig, params: StubParams, options: AutopilotOptions | None = None,
                 transmit: Callable[[bytes, float], None] | None = None) -> None:
        self.config = config
        self.params = params
        self.period_s = params.lockstep_period_s
        self.sim = Simulator(params, config.seed)
        self._sample = self.sim.measure()  # draws the noise at t = 0 (keeps lockstep repeatable)
        self.scheduler = StreamScheduler()
        self.autopilot = Autopilot(self.sim, params, options,
                                   request_message=lambda msg_id: self.telemetry.build(msg_id, self.time_boot_ms),
                                   set_message_interval=self.scheduler.set_interval,
                                   estimate=lambda: self._sample)
        self.telemetry = Telemetry(self.autopilot, lambda: self._sample)
        self.faults = FaultInjector(config.faults, config.seed)
        self._transmit = transmit or (lambda _pkt, _delay: None)
        self._codec = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self._codec.robust_parsing = True
        # wall-clock heartbeats before the lockstep clock starts use their own sequence numbers and
        # are not logged, so that what happens on simulated time is repeatable byte for byte
        self._snapshot_codec = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.signed = bool(config.signing_key)
        if self.signed:
            setup_signing(self._codec, config.signing_key, 0)
            self._snapshot_codec.signing = self._codec.signing  # one stream: timestamps stay monotonic
        self._tlog: TlogWriter | None = None
        if config.tlog_path is not None:
            clock = (lambda: LOCKSTEP_EPOCH_US + int(round(self.sim.time_s * 1e6))) if config.lockstep else None
            self._tlog = TlogWriter(config.tlog_path, clock_us=clock)
        self._truth = None
        self._load_cell = (LoadCell(params.load_cell, params.airframe.gravity_m_s2, config.seed)
                           if params.load_cell.enabled and params.scenario == "pickup" else None)
        if config.truth_csv_path is not None:
            path = Path(config.truth_csv_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._truth = path.open("w", buffering=1 << 16)
            self._truth.write(_TRUTH_HEADER if params.scenario != "pickup"
                              else _TRUTH_HEADER.replace("\n", "," + _PICKUP_COLUMNS + "\n"))
        self._truth_flushed_s = -math.inf
        self.started = False            # lockstep clock running (first setpoint or arming)
        self.finished = False           # duration_s reached
        self.last_setpoint_wall_s = -math.inf
        self.stats = {"received": 0, "sent": 0, "bad": 0, "unknown": 0, "handler_errors": 0, "datagrams": 0,
                      "foreign_dropped": 0, "signature_rejected": 0, "duplicate_setpoints": 0}
        self._recent_setpoints: collections.deque = collections.deque(maxlen=8)
        self._logged_kinds: set[str] = set()

    # ------------------------------------------------------------------ properties
    @property
    def time_boot_ms(self) -> int:
        return int(round(self.sim.time_s * 1000.0))

    def _log_once(self, kind: str, text: str, *args: object) -> None:
        if kind not in self._logged_kinds:
            self._logged_kinds.add(kind)
            _LOG.warning(text + " (further ones counted, not logged)", *args)

    # ------------------------------------------------------------------ output
    def send(self, msg, *, snapshot: bool = False) -> None:
        """Encode and transmit one message (through the fault injector)."""
        codec = self._snapshot_codec if snapshot else self._codec
        if self.signed:
            advance_timestamp(codec)
        try:
            packet = msg.pack(codec)
        except Exception as exc:  # a builder bug must not stop the loop
            self._log_once(f"pack-{type(msg).__name__}", "could not encode %s: %s", type(msg).__name__, exc)
            return
        codec.seq = (codec.seq + 1) % 256
        self.stats["sent"] += 1
        if snapshot:  # outside simulated time: no log record, no fault draws
            self._transmit(packet, 0.0)
            return
        if self._tlog is not None:
            self._tlog.write(packet)
        for delay in self.faults.plan(DOWNLINK, self.sim.time_s):
            self._transmit(packet, delay)

    def _send_all(self, msgs: list) -> None:
        for m in msgs:
            self.send(m)
        if self.autopilot.mode_changed:
            self.autopilot.mode_changed = False
            self.send(self.autopilot.heartbeat())

    def send_snapshot(self) -> None:
        """Heartbeat plus the state streams once (lockstep, before the clock starts)."""
        ms = self.time_boot_ms
        for msg_id in _SNAPSHOT_IDS:
            self.send(self.telemetry.build(msg_id, ms), snapshot=True)

    # ------------------------------------------------------------------ input
    def receive(self, data: bytes) -> int:
        """Parse one datagram and act on every message in it; returns the number of valid messages."""
        self.stats["datagrams"] += 1
        codec = self._codec
        codec.buf = bytearray()      # a UDP datagram holds whole packets: no carry-over
        codec.buf_index = 0
        codec.expected_length = mav.HEADER_LEN_V1 + 2
        try:
            msgs = codec.parse_buffer(data) or []
        except Exception as exc:  # robust parsing should not raise; be sure anyway
            self.stats["bad"] += 1
            self._log_once("parse", "unparseable datagram (%d bytes): %s", len(data), exc)
            return 0
        valid = 0
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if getattr(msg, "reason", "") == SIGNATURE_REJECTED:
                    self.stats["signature_rejected"] += 1
                    self._log_once("signature", "packet without a valid signature dropped")
                    continue
                self.stats["bad"] += 1
                self._log_once("bad", "malformed MAVLink data: %s", getattr(msg, "reason", ""))
                continue
            if kind == "UNKNOWN" or kind.startswith("UNKNOWN_"):
                self.stats["unknown"] += 1
                self._log_once("unknown", "unknown MAVLink message id %s", msg.get_msgId())
                continue
            valid += 1
            self.stats["received"] += 1
            if self._tlog is not None:
                self._tlog.write(bytes(msg.get_msgbuf()))
            try:
                self._dispatch(msg)
            except Exception as exc:  # nothing a peer sends may stop the loop
                self.stats["handler_errors"] += 1
                self._log_once(f"handler-{kind}", "error handling %s: %r", kind, exc)
        return valid

    def _dispatch(self, msg) -> None:
        msg_id = msg.get_msgId()
        if msg_id == mav.MAVLINK_MSG_ID_PING:
            if msg.target_system == 0 and msg.target_component == 0:
                self.send(mav.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))
            return
        if msg_id == mav.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                self.send(mav.MAVLink_timesync_message(int(round(self.sim.time_s * 1e9)), msg.ts1))
            return
        setpoints_before = self.autopilot.valid_setpoints
        was_armed = self.autopilot.armed
        self._send_all(self.autopilot.handle(msg, self.sim.time_s))
        if self.autopilot.valid_setpoints != setpoints_before:
            self.last_setpoint_wall_s = time.monotonic()
            self.started = True
            # a duplicated datagram (same sender and sequence number as a recent setpoint) is
            # proof of life but not a new lockstep period
            key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq())
            if key in self._recent_setpoints:
                self.stats["duplicate_setpoints"] += 1
            elif self.config.lockstep and not self.finished:
                self._recent_setpoints.append(key)
                self.tick()
        elif self.autopilot.armed and not was_armed:
            self.started = True
            self.last_setpoint_wall_s = max(self.last_setpoint_wall_s, time.monotonic())

    # ------------------------------------------------------------------ clock
    def tick(self) -> None:
        """Advance one control period: autopilot control, physics, autopilot events, due streams."""
        ap, sim = self.autopilot, self.sim
        ap.control(sim.time_s)
        sim.step(self.period_s)
        now_s = sim.time_s
        self._sample = sim.measure()
        self._send_all(ap.update(now_s))
        ms = int(round(now_s * 1000.0))
        for msg_id in self.scheduler.due(int(round(now_s * 1e6))):
            msg = self.telemetry.build(msg_id, ms)
            if msg is not None:
                self.send(msg)
        if self._load_cell is not None:
            reading = self._load_cell.message(now_s, sim.payload_force_n)
            if reading is not None:
                self.send(reading)
        if self._truth is not None:
            t = sim.truth()
            p, v, e = t.pos_ned_m, t.vel_ned_m_s, t.euler_rad
            row = (f"{now_s:.6f},{p[0]:.9g},{p[1]:.9g},{p[2]:.9g},{v[0]:.9g},{v[1]:.9g},{v[2]:.9g},"
                   f"{e[0]:.9g},{e[1]:.9g},{e[2]:.9g},{t.payload_force_n:.9g},{int(t.crashed)}")
            b = sim.pickup_truth()
            if b is not None:
                row += (f",{b.box_pos_d_m:.9g},{b.box_vel_d_m_s:.9g},{int(b.linked)},{b.support_n:.9g},{b.snag_n:.9g},"
                        f"{b.lift_off_s:.9g},{b.touchdown_s:.9g},{b.touchdown_speed_m_s:.9g},"
                        f"{b.touchdown_surface_m:.9g}")
            self._truth.write(row + "\n")
            wall_s = time.monotonic()
            if wall_s - self._truth_flushed_s >= TRUTH_FLUSH_S:  # a SIGKILL loses at most this much
                self._truth.flush()
                self._truth_flushed_s = wall_s
        if self.config.duration_s is not None and now_s >= self.config.duration_s - 1e-9:
            self.finished = True

    def close(self) -> None:
        """Flush and close the logs (safe to call twice)."""
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        if self._truth is not None:
            self._truth.close()
            self._truth = None


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, server: "_Server") -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:
        self.server.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable: nobody listening yet
        self.server.endpoint._log_once("socket", "socket error (peer not listening?): %s", exc)


class _Server:
    def __init__(self, endpoint_factory: Callable[[Callable[[bytes, float], None]], StubEndpoint],
                 config: ServerConfig) -> None:
        self.config = config
        self.remote = (config.remote_host, config.remote_port)
        self.peer: tuple | None = None   # the first partner, locked once it sent a valid packet
        self.transport: asyncio.DatagramTransport | None = None
        self.loop = asyncio.get_running_loop()
        self.endpoint = endpoint_factory(self._transmit)
        self.stop = asyncio.Event()

    def _transmit(self, packet: bytes, delay_s: float) -> None:
        if delay_s > 0:
            self.loop.call_later(delay_s, self._sendto, packet, self.remote)
        else:
            self._sendto(packet, self.remote)

    def _sendto(self, packet: bytes, addr) -> None:
        if self.transport is not None and not self.transport.is_closing():
            try:
                self.transport.sendto(packet, addr)
            except OSError as exc:
                self.endpoint._log_once("sendto", "could not send to %s: %s", addr, exc)

    def on_datagram(self, data: bytes, addr) -> None:
        for delay in self.endpoint.faults.plan(UPLINK, self.endpoint.sim.time_s):
            if delay > 0:
                self.loop.call_later(delay, self._deliver, data, addr)
            else:
                self._deliver(data, addr)

    def _deliver(self, data: bytes, addr) -> None:
        if self.peer is not None and addr != self.peer:
            self.endpoint.stats["foreign_dropped"] += 1
            self.endpoint._log_once("foreign", "datagram from %s:%s dropped (locked onto %s:%s)", *addr[:2],
                                    *self.peer[:2])
            return
        if self.endpoint.receive(data) > 0 and self.peer is None:
            self.peer = self.remote = addr
            _LOG.info("locked onto the first partner %s:%s", *addr[:2])
        if self.endpoint.finished:
            self.stop.set()

    async def clock(self) -> None:
        ep, period = self.endpoint, self.endpoint.period_s
        anchor = time.monotonic()
        ticks = 0
        last_snapshot = -math.inf
        while not self.stop.is_set():
            now = time.monotonic()
            if self.config.lockstep:
                idle = ep.started and now - ep.last_setpoint_wall_s > self.config.lockstep_idle_s
                if not idle:
                    anchor, ticks = now, 0
                    if not ep.started and now - last_snapshot >= 1.0:
                        last_snapshot = now
                        ep.send_snapshot()
                    await asyncio.sleep(period)
                    continue
            target = anchor + (ticks + 1) * period
            if target > now:
                await asyncio.sleep(target - now)
            if self.config.lockstep and time.monotonic() - ep.last_setpoint_wall_s <= self.config.lockstep_idle_s:
                continue  # a setpoint arrived while sleeping: back to lockstep
            ep.tick()
            ticks += 1
            if time.monotonic() - (anchor + ticks * period) > 0.25:
                ep._log_once("behind", "simulation fell behind real time; re-anchoring the clock")
                anchor, ticks = time.monotonic(), 0
            if ep.finished:
                self.stop.set()


async def serve(config: ServerConfig, params: StubParams, options: AutopilotOptions | None = None) -> dict:
    """Run the stub until interrupted (SIGINT/SIGTERM) or ``duration_s`` of simulated time.

    Returns
    -------
    dict
        Counters (``received``, ``sent``, ``bad``, ``unknown``, ``handler_errors``,
        ``rejected_setpoints``, ``sim_time_s``).

    Raises
    ------
    OSError
        If the UDP address cannot be bound.
    """
    warm = Simulator(params, config.seed)      # compile the physics kernels before announcing readiness
    warm.set_armed(True)
    warm.step(params.lockstep_period_s)
    warm.measure()
    server = _Server(lambda tx: StubEndpoint(config, params, options, tx), config)
    loop = server.loop
    try:
        server.transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(server), local_addr=(config.bind_host, config.bind_port))
    except OSError:
        server.endpoint.close()
        raise
    sock = server.transport.get_extra_info("sockname")
    _LOG.info("sitl-stub listening on udp %s:%s, sending to %s:%s (%s clock, seed %d)",
                 sock[0], sock[1], config.remote_host, config.remote_port,
                 "lockstep" if config.lockstep else "real-time", config.seed)
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, server.stop.set)
        except (NotImplementedError, RuntimeError):  # not the main thread
            pass
    clock = asyncio.create_task(server.clock())
    try:
        await server.stop.wait()
    finally:
        clock.cancel()
        try:
            await clock
        except asyncio.CancelledError:
            pass
        server.transport.close()
        server.endpoint.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError):
                pass
    ep = server.endpoint
    stats = dict(ep.stats, rejected_setpoints=ep.autopilot.rejected_setpoints, sim_time_s=ep.sim.time_s)
    _LOG.info("sitl-stub stopped at t = %.2f s: %s", ep.sim.time_s, stats)
    return stats
