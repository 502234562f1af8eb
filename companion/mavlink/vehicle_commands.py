"""The vehicle commands of a :class:`~companion.mavlink.session.Px4Session` (COMMAND_LONG and its uses).

:class:`VehicleCommands` is a mixin of :class:`~companion.mavlink.session.Px4Session`: generic
COMMAND_LONG with retries and state confirmation (carried out by
:class:`~companion.mavlink.commands.CommandChannel`), message intervals, arm/disarm, PX4 mode
changes confirmed from HEARTBEAT, offboard entry and exit, land and the gripper. It uses the
session's ``_commands``, ``_stats``, ``_sup``, ``_drive``, ``_loop``, ``_mode_waiters``,
``_closed``, ``_transport``, ``state`` and ``config``.
"""

from __future__ import annotations

import asyncio
import logging
import math
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from companion.mavlink.commands import wait_future
from companion.mavlink.messages import (
    PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_OFFBOARD, CommandAck, CommandRejected, CommandTimeout, FlightMode,
    OffboardError, SessionError, VehicleState,
)
from companion.mavlink.supervisor import ModeRequested, ModeRequestEnded, OffboardConfirmed

__all__ = ["VehicleCommands"]

# the session's logger: command warnings keep their logger name
_LOG = logging.getLogger("companion.mavlink.session")
_ML = mavlink2
_ARM_FORCE_MAGIC = 21196.0
#: While a mode change waits for its HEARTBEAT, one is requested (MAV_CMD_REQUEST_MESSAGE) this
#: often, s: at 1 Hz a lossy link can drop every HEARTBEAT of the confirmation window (measured:
#: 30 % loss, seed 2, four in a row lost and OFFBOARD refused although PX4 had entered it).
_HEARTBEAT_REQUEST_PERIOD_S = 0.5
#: The commands a mission cannot go on without (arm, disarm, mode changes, the gripper) are resent
#: at a steady 0.25 s (no backoff) within ``command_total_s``: 20 sends in 5 s, an ack to any of
#: them counts. Harmless, as each is idempotent: PX4 (and the stub) acks a repeated arm, disarm or
#: mode request and acts once, and its gripper acts once for repeated requests. With 30 % loss both
#: ways a round trip fails with p = 0.51: the default schedule (0.5 s first wait, x1.5, 5 sends in
#: 5 s) leaves 3.5 % unconfirmed (seen: one release in a 10-seed soak, one arming in a CI run,
#: the HEARTBEATs that could have confirmed it lost as well), this one 1e-6.
_STEADY_WAIT_S = 0.25
_STEADY_ATTEMPTS = 20
_STEADY = {"timeout_s": _STEADY_WAIT_S, "attempts": _STEADY_ATTEMPTS, "backoff": 1.0}


class VehicleCommands:
    """COMMAND_LONG-based vehicle commands (mixin of :class:`~companion.mavlink.session.Px4Session`)."""

    async def command_long(self, command: int, *params: float, timeout_s: float | None = None,
                           attempts: int | None = None,
                           confirmed: Callable[[VehicleState], bool] | None = None) -> CommandAck:
        """Send a COMMAND_LONG (up to 7 params) and wait for its final ACK, whatever its result.

        Retries with backoff within ``config.command_total_s``; with ``confirmed``, a HEARTBEAT
        showing the requested state counts as ACCEPTED (see :mod:`companion.mavlink.commands`).

        Raises
        ------
        CommandTimeout
            No final ack.
        SessionClosed
            The session closed while waiting.
        """
        if self._commands is None:
            raise SessionError("session not started")
        return await self._commands.send(command, params, timeout_s=timeout_s, attempts=attempts,
                                         confirmed=confirmed)

    async def command_checked(self, command: int, *params: float, what: str = "",
                              confirmed: Callable[[VehicleState], bool] | None = None,
                              timeout_s: float | None = None, attempts: int | None = None,
                              backoff: float | None = None) -> CommandAck:
        """:meth:`command_long`, raising :class:`CommandRejected` unless the result is ACCEPTED
        (``backoff``: the wait's growth per resend, see :meth:`CommandChannel.send`)."""
        if self._commands is None:
            raise SessionError("session not started")
        return await self._commands.checked(command, params, what=what, confirmed=confirmed, timeout_s=timeout_s,
                                            attempts=attempts, backoff=backoff)

    async def set_message_interval(self, msg_id: int, rate_hz: float, *, required: bool = False) -> CommandAck | None:
        """Ask for message ``msg_id`` at ``rate_hz`` (> 0), or stop it (``rate_hz == 0``).

        Unless ``required``, a rejection or a missing ACK is a warning (the default stream
        still flows): logged, counted in ``stats.message_interval_failures``, and None returned.

        Raises
        ------
        ValueError
            For a negative or non-finite rate.
        CommandRejected, CommandTimeout
            Only with ``required``.
        """
        if not math.isfinite(rate_hz) or rate_hz < 0.0:
            raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz!r}")
        interval_us = -1.0 if rate_hz == 0.0 else 1e6 / rate_hz
        try:
            return await self.command_checked(_ML.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us,
                                              what=f"SET_MESSAGE_INTERVAL({msg_id}, {rate_hz:g} Hz)")
        except (CommandRejected, CommandTimeout) as exc:
            if required:
                raise
            self._stats.message_interval_failures += 1
            _LOG.warning("%s; continuing with the autopilot's default stream", exc)
            return None

    async def arm(self, *, force: bool = False) -> CommandAck:
        """Arm (``force`` bypasses PX4's pre-arm checks). Raises CommandRejected / CommandTimeout."""
        return await self.command_checked(_ML.MAV_CMD_COMPONENT_ARM_DISARM, 1.0,
                                          _ARM_FORCE_MAGIC if force else 0.0, what="arm",
                                          confirmed=lambda st: st.armed, **_STEADY)

    async def disarm(self, *, force: bool = False) -> CommandAck:
        """Disarm (``force`` also in the air: the vehicle falls). Raises CommandRejected / CommandTimeout."""
        return await self.command_checked(_ML.MAV_CMD_COMPONENT_ARM_DISARM, 0.0,
                                          _ARM_FORCE_MAGIC if force else 0.0, what="disarm",
                                          confirmed=lambda st: not st.armed, **_STEADY)

    async def set_mode(self, mode: FlightMode, *, confirm: bool = True) -> CommandAck:
        """Send DO_SET_MODE for a PX4 mode; with ``confirm``, wait until HEARTBEAT shows it.

        Raises
        ------
        CommandRejected, CommandTimeout
        OffboardError
            If the mode does not appear in HEARTBEAT within ``config.mode_confirm_timeout_s``.
        """
        self._drive(self._loop.time(), ModeRequested(mode))
        waiter = self._loop.create_future()
        entry = (mode, waiter)
        self._mode_waiters.append(entry)
        ok = False
        try:
            ack = await self.command_checked(_ML.MAV_CMD_DO_SET_MODE, float(_ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                             float(mode.main), float(mode.sub), what=f"set mode {mode.name}",
                                             confirmed=lambda st: st.mode == mode, **_STEADY)
            if confirm and self.state.mode != mode:
                if not await self._confirm_mode(waiter):
                    raise OffboardError(f"mode {mode.name} acknowledged but HEARTBEAT still shows "
                                        f"{self.state.mode} after {self.config.mode_confirm_timeout_s:g} s")
            ok = True
            return ack
        finally:
            self._mode_waiters.remove(entry)
            if not ok and not self._closed:
                self._sup.step(self._loop.time(), ModeRequestEnded(mode, False))

    async def _confirm_mode(self, waiter: asyncio.Future) -> bool:
        """Wait up to ``config.mode_confirm_timeout_s`` for the HEARTBEAT showing the mode,
        requesting one every ``_HEARTBEAT_REQUEST_PERIOD_S`` (fire and forget: its ACK is not waited for)."""
        deadline = self._loop.time() + self.config.mode_confirm_timeout_s
        while True:
            left = deadline - self._loop.time()
            if left <= 0.0:
                return waiter.done()
            if await wait_future(waiter, min(_HEARTBEAT_REQUEST_PERIOD_S, left)):
                return True
            tr = self._transport
            if tr is None or tr.closed or self._closed:
                return waiter.done()
            cfg = self.config
            tr.send(tr.mav.command_long_encode(cfg.autopilot_system_id, cfg.autopilot_component_id,
                                               _ML.MAV_CMD_REQUEST_MESSAGE, 0, float(_ML.MAVLINK_MSG_ID_HEARTBEAT),
                                               0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            self._stats.commands_sent += 1

    async def start_offboard(self) -> CommandAck:
        """Enter OFFBOARD: the caller must already be streaming setpoints (PX4 requires it).

        Checks that at least ``config.offboard_min_setpoints`` setpoints were sent without a gap
        longer than ``config.offboard_stream_max_gap_s``, sends DO_SET_MODE (custom main 6) and
        confirms OFFBOARD from HEARTBEAT. From then on, leaving OFFBOARD without
        :meth:`set_mode` is reported as a :class:`Failsafe`.

        Raises
        ------
        OffboardError
            Not streaming, or the mode was not confirmed.
        CommandRejected, CommandTimeout
        """
        why_not = self._sup.offboard_ready(self._loop.time())
        if why_not:
            raise OffboardError(why_not)
        ack = await self.set_mode(PX4_OFFBOARD)
        self._drive(self._loop.time(), OffboardConfirmed())
        return ack

    async def stop_offboard(self, mode: FlightMode = PX4_AUTO_LOITER) -> CommandAck:
        """Leave OFFBOARD on purpose (default to AUTO.LOITER, i.e. Hold)."""
        return await self.set_mode(mode)

    async def land(self) -> CommandAck:
        """Switch to AUTO.LAND (confirmed from HEARTBEAT)."""
        return await self.set_mode(PX4_AUTO_LAND)

    async def send_gripper(self, grab: bool, *, instance: int = 1) -> CommandAck:
        """DO_GRIPPER (211) as a plain COMMAND_LONG: p1 instance, p2 1 grab / 0 release.

        IN_PROGRESS acks (real PX4 while the gripper moves) are waited through.
        """
        return await self.command_checked(_ML.MAV_CMD_DO_GRIPPER, float(instance), 1.0 if grab else 0.0,
                                          what="grab" if grab else "release", **_STEADY)
