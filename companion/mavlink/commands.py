"""COMMAND_LONG on a lossy link: retries with backoff within a total bound, ACK matching, state confirmation.

:class:`CommandChannel` sends one COMMAND_LONG per command id at a time (further calls queue
up) and resends it (``confirmation`` 0, 1, 2, ...) when no ACK comes: the first wait is
``command_timeout_s``, each next one 1.5 times longer, up to ``command_attempts`` sends and
``command_total_s`` in all. After an IN_PROGRESS ack it stops resending and waits up to
``in_progress_timeout_s`` for the final ack. A command may name the vehicle state it asks for
(``confirmed``: e.g. armed, or a flight mode): when a HEARTBEAT shows that state, the command
counts as ACCEPTED even if every ACK was lost.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

from companion.mavlink.messages import (
    CommandAck, CommandRejected, CommandTimeout, SessionClosed, SessionConfig, SessionError, SessionStats,
    VehicleState,
)
from companion.mavlink.transport import MavlinkTransport

__all__ = ["CommandChannel", "command_name", "result_name", "wait_future"]

_LOG = logging.getLogger(__name__)
_ML = mavlink2
_BACKOFF = 1.5

StatePredicate = Callable[[VehicleState], bool]


class _Pending:
    __slots__ = ("future", "in_progress", "progress", "command", "confirmed", "by_state")

    def __init__(self, loop: asyncio.AbstractEventLoop, command: int, confirmed: StatePredicate | None) -> None:
        self.future: asyncio.Future = loop.create_future()
        self.in_progress = False
        self.progress = 0
        self.command = command
        self.confirmed = confirmed
        self.by_state = False


class CommandChannel:
    """Commands to one autopilot over one transport.

    Parameters
    ----------
    config : SessionConfig
        Ids, ``command_timeout_s``, ``command_attempts``, ``command_total_s``, ``in_progress_timeout_s``.
    transport : MavlinkTransport
    stats : SessionStats
        Where ``commands_sent`` and ``commands_confirmed_by_state`` are counted.
    """

    def __init__(self, config: SessionConfig, transport: MavlinkTransport, stats: SessionStats) -> None:
        self.config = config
        self._transport = transport
        self._stats = stats
        self._loop = asyncio.get_running_loop()
        self._pending: dict[int, _Pending] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self._closed = False

    def on_ack(self, msg: mavlink2.MAVLink_message) -> None:
        """A COMMAND_ACK from the autopilot."""
        cfg = self.config
        if msg.target_system not in (0, cfg.system_id) or msg.target_component not in (0, cfg.component_id):
            return
        pending = self._pending.get(msg.command)
        if pending is None or pending.future.done():
            return
        if msg.result == _ML.MAV_RESULT_IN_PROGRESS:
            pending.in_progress = True
            pending.progress = msg.progress
            return
        pending.future.set_result(CommandAck(msg.command, msg.result, msg.progress, msg.result_param2))

    def on_state(self, state: VehicleState) -> None:
        """A HEARTBEAT updated ``state``: complete the commands whose requested state it shows."""
        for pending in self._pending.values():
            if pending.confirmed is not None and not pending.future.done() and pending.confirmed(state):
                pending.by_state = True
                pending.future.set_result(CommandAck(pending.command, _ML.MAV_RESULT_ACCEPTED))

    def close(self) -> None:
        """Fail every wait with :class:`SessionClosed`."""
        self._closed = True
        err = SessionClosed("session closed")
        for pending in self._pending.values():
            if not pending.future.done():
                pending.future.set_exception(err)

    async def send(self, command: int, params: tuple[float, ...], *, timeout_s: float | None = None,
                   attempts: int | None = None, confirmed: StatePredicate | None = None,
                   backoff: float | None = None) -> CommandAck:
        """Send ``command`` with up to 7 ``params`` and wait for its final ack (see the module docstring).

        ``backoff`` (>= 1; None: 1.5) multiplies the wait after each send; an ack to any earlier
        send still counts.

        Raises
        ------
        CommandTimeout
            No final ack within the attempts and the total bound.
        SessionClosed, SessionError
            The session closed while waiting; the link is closed.
        """
        cfg = self.config
        timeout_s = cfg.command_timeout_s if timeout_s is None else timeout_s
        attempts = cfg.command_attempts if attempts is None else attempts
        backoff = _BACKOFF if backoff is None else backoff
        if not backoff >= 1.0:
            raise ValueError(f"backoff must be >= 1, got {backoff!r}")
        p = tuple(float(v) for v in params) + (0.0,) * (7 - len(params))
        async with self._locks.setdefault(command, asyncio.Lock()):
            if self._closed:
                raise SessionClosed("session closed")
            tr = self._transport
            if tr.closed:
                raise SessionError(f"command {command_name(command)}: link {tr.url} is closed "
                                   f"({tr.close_reason or 'closed'})")
            pending = _Pending(self._loop, command, confirmed)
            self._pending[command] = pending
            deadline = self._loop.time() + max(cfg.command_total_s, timeout_s)
            try:
                sent = 0
                wait_s = timeout_s
                while sent < attempts and not pending.in_progress:
                    left = deadline - self._loop.time()
                    if left <= 0.0:
                        break
                    tr.send(tr.mav.command_long_encode(cfg.autopilot_system_id, cfg.autopilot_component_id,
                                                       command, sent & 0xFF, *p))
                    self._stats.commands_sent += 1
                    sent += 1
                    if await wait_future(pending.future, min(wait_s, left)):
                        return self._final(pending, sent)
                    wait_s *= backoff
                if pending.in_progress and await wait_future(pending.future, cfg.in_progress_timeout_s):
                    return self._final(pending, sent)
                state = f"IN_PROGRESS ({pending.progress} %) but no final ack" if pending.in_progress else "no ack"
                raise CommandTimeout(f"command {command_name(command)}: {state} after {sent} attempt(s)")
            finally:
                if self._pending.get(command) is pending:
                    del self._pending[command]

    async def checked(self, command: int, params: tuple[float, ...], *, what: str = "",
                      confirmed: StatePredicate | None = None, timeout_s: float | None = None,
                      attempts: int | None = None, backoff: float | None = None) -> CommandAck:
        """:meth:`send`, raising :class:`CommandRejected` unless the result is ACCEPTED."""
        ack = await self.send(command, params, confirmed=confirmed, timeout_s=timeout_s, attempts=attempts,
                              backoff=backoff)
        if not ack.accepted:
            raise CommandRejected(f"{what or command_name(command)} rejected: {result_name(ack.result)}", ack)
        return ack

    def _final(self, pending: _Pending, sent: int) -> CommandAck:
        if pending.by_state:
            self._stats.commands_confirmed_by_state += 1
            _LOG.info("%s: ACK lost, HEARTBEAT shows the requested state", command_name(pending.command))
        ack = pending.future.result()
        return CommandAck(ack.command, ack.result, ack.progress, ack.result_param2, sent)


async def wait_future(fut: asyncio.Future, timeout_s: float) -> bool:
    """True if ``fut`` completes within ``timeout_s`` (its exception, if any, propagates)."""
    done, _ = await asyncio.wait({fut}, timeout=timeout_s)
    if fut in done:
        fut.result()
        return True
    return False


def command_name(command: int) -> str:
    """``MAV_CMD_...`` name of a command id (the number if unknown)."""
    entry = _ML.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else str(command)


def result_name(result: int) -> str:
    """``MAV_RESULT_...`` name of a result (the number if unknown)."""
    entry = _ML.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)
