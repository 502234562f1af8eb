"""Sans-I/O offboard supervision: handshake, failsafe, link loss and the reconnect policy.

:class:`OffboardSupervisor` is a pure state machine: :meth:`OffboardSupervisor.step` takes the
current monotonic time and one event (:class:`Received`, :class:`Heartbeat`, :class:`Tick`,
:class:`SetpointSent`, :class:`ModeRequested`, :class:`ModeRequestEnded`,
:class:`OffboardConfirmed`, :class:`OperatorAllows`, :class:`Closed`) and returns the actions the
owner must carry out (:class:`Emit` a session event, :class:`RequestMode`,
:class:`RequestOffboard`). It never reads a clock, a socket or a timer; the owner
(:class:`companion.mavlink.session.Px4Session`) calls :meth:`OffboardSupervisor.step` with a
:class:`Tick` no later than :attr:`OffboardSupervisor.next_deadline_s`.

Behaviour
---------
* **Handshake.** OFFBOARD may be requested after ``offboard_min_setpoints`` setpoints streamed
  without a gap longer than ``offboard_stream_max_gap_s`` (:meth:`OffboardSupervisor.offboard_ready`).
* **Failsafe.** Leaving OFFBOARD without having asked stops commanding and emits
  :class:`~companion.mavlink.messages.Failsafe`.
* **Link loss.** No packet from the autopilot for ``link_loss_timeout_s`` stops commanding and
  emits :class:`~companion.mavlink.messages.LinkLost`. After ``autopilot_lost_s`` of silence
  in total the autopilot counts as gone: :class:`~companion.mavlink.messages.AutopilotLost`.
* **Reconnection.** When packets return, the policy is applied on the next HEARTBEAT (or after
  ``reconnect_heartbeat_wait_s`` on the last known mode): ``hold`` (default), ``land``, or
  ``resume`` with the operator's permission (see :class:`~companion.mavlink.messages.ReconnectPolicy`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.mavlink.messages import (
    PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_OFFBOARD, AutopilotLost, Failsafe, FlightMode, LinkLost,
    LinkRestored, ModeChanged, SessionConfig, SessionEvent,
)

__all__ = [
    "Closed", "Emit", "Heartbeat", "ModeRequestEnded", "ModeRequested", "OffboardConfirmed",
    "OffboardSupervisor", "OperatorAllows", "Received", "RequestMode", "RequestOffboard",
    "SetpointSent", "Tick",
]

_MAV_STATE_CRITICAL = 5


# ---------------------------------------------------------------------- inputs
@dataclass(frozen=True, slots=True)
class Received:
    """Any packet from the identified autopilot."""


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """An autopilot HEARTBEAT (also counts as :class:`Received`)."""

    mode: FlightMode
    system_status: int


@dataclass(frozen=True, slots=True)
class Tick:
    """Time passed (the owner's timer, at or after :attr:`OffboardSupervisor.next_deadline_s`)."""


@dataclass(frozen=True, slots=True)
class SetpointSent:
    """One setpoint went out."""


@dataclass(frozen=True, slots=True)
class ModeRequested:
    """This side asked for ``mode`` (DO_SET_MODE)."""

    mode: FlightMode


@dataclass(frozen=True, slots=True)
class ModeRequestEnded:
    """The request for ``mode`` ended (``ok`` False: rejected or timed out)."""

    mode: FlightMode
    ok: bool


@dataclass(frozen=True, slots=True)
class OffboardConfirmed:
    """HEARTBEAT confirmed the requested OFFBOARD."""


@dataclass(frozen=True, slots=True)
class OperatorAllows:
    """The operator allows commanding again (after a failsafe or a link loss)."""


@dataclass(frozen=True, slots=True)
class Closed:
    """The session closes."""


SupervisorEvent = Received | Heartbeat | Tick | SetpointSent | ModeRequested | ModeRequestEnded | \
    OffboardConfirmed | OperatorAllows | Closed


# ---------------------------------------------------------------------- outputs
@dataclass(frozen=True, slots=True)
class Emit:
    """Report ``event`` to the session's subscribers."""

    event: SessionEvent


@dataclass(frozen=True, slots=True)
class RequestMode:
    """Ask the autopilot for ``mode`` (``why`` names the cause, for logs)."""

    mode: FlightMode
    why: str


@dataclass(frozen=True, slots=True)
class RequestOffboard:
    """Run the offboard handshake again (resume policy)."""


Action = Emit | RequestMode | RequestOffboard


class OffboardSupervisor:
    """The offboard supervision state machine (no I/O, no clock).

    Parameters
    ----------
    config : SessionConfig
        Uses ``link_loss_timeout_s``, ``autopilot_lost_s``, ``reconnect_heartbeat_wait_s``,
        ``offboard_min_setpoints``, ``offboard_stream_max_gap_s`` and ``reconnect``.
    """

    def __init__(self, config: SessionConfig) -> None:
        self.config = config
        self.suspended = ""              # why commanding is stopped ("" = allowed)
        self.offboard_active = False
        self.link_lost = False
        self.autopilot_lost = False
        self.mode: FlightMode | None = None
        self.requested_mode: FlightMode | None = None
        self._watching = False           # first HEARTBEAT seen
        self._last_rx_s = 0.0
        self._lost_at_s = 0.0
        self._restore: tuple[float, bool] | None = None   # (outage_s, was_offboard)
        self._restore_deadline_s = math.inf
        self._resume_countdown = 0
        self._stream_count = 0
        self._last_setpoint_s = -math.inf

    # ------------------------------------------------------------------ queries
    @property
    def commanding(self) -> bool:
        return not self.suspended

    @property
    def next_deadline_s(self) -> float:
        """When the owner must send the next :class:`Tick` (``inf``: no timer needed)."""
        if not self._watching or self.autopilot_lost:
            return math.inf
        cfg = self.config
        if self.link_lost:
            return min(self._last_rx_s + cfg.autopilot_lost_s, self._restore_deadline_s)
        return min(self._last_rx_s + cfg.link_loss_timeout_s, self._restore_deadline_s)

    def offboard_ready(self, now_s: float) -> str:
        """``""`` if OFFBOARD may be requested now, else why not (one line)."""
        if self.suspended:
            return f"commanding is stopped ({self.suspended}); call allow_commanding() first"
        cfg = self.config
        age = now_s - self._last_setpoint_s
        if self._stream_count < cfg.offboard_min_setpoints or age > cfg.offboard_stream_max_gap_s:
            return (f"stream setpoints before starting offboard: {self._stream_count} sent in the current "
                    f"stream (need {cfg.offboard_min_setpoints}), last {age:.3g} s ago")
        return ""

    # ------------------------------------------------------------------ the step
    def step(self, now_s: float, event: SupervisorEvent) -> list[Action]:
        """Advance to ``now_s`` (monotonic seconds) with ``event``; returns the actions to carry out."""
        out: list[Action] = []
        if self.suspended == "closed":
            return out
        if isinstance(event, (Received, Heartbeat)):
            self._on_rx(now_s, out)
            if isinstance(event, Heartbeat):
                self._on_heartbeat(now_s, event, out)
        elif isinstance(event, Tick):
            self._on_tick(now_s, out)
        elif isinstance(event, SetpointSent):
            self._on_setpoint(now_s, out)
        elif isinstance(event, ModeRequested):
            if event.mode != PX4_OFFBOARD:
                self.offboard_active = False
            self.requested_mode = event.mode
        elif isinstance(event, ModeRequestEnded):
            if not event.ok and self.requested_mode == event.mode:
                self.requested_mode = None
        elif isinstance(event, OffboardConfirmed):
            self.offboard_active = True
        elif isinstance(event, OperatorAllows):
            if self.link_lost or self.autopilot_lost:
                raise ValueError("cannot allow commanding while the link is lost")
            self.suspended = ""
        elif isinstance(event, Closed):
            self.suspended = "closed"
            self.offboard_active = False
            self._resume_countdown = 0
        else:
            raise TypeError(f"not a supervisor event: {event!r}")
        return out

    # ------------------------------------------------------------------ handlers
    def _on_rx(self, now_s: float, out: list[Action]) -> None:
        self._last_rx_s = now_s
        if self.link_lost and not self.autopilot_lost:
            self.link_lost = False
            self._restore = (now_s - self._lost_at_s, self.offboard_active)
            self._restore_deadline_s = now_s + self.config.reconnect_heartbeat_wait_s

    def _on_heartbeat(self, now_s: float, hb: Heartbeat, out: list[Action]) -> None:
        self._watching = True
        old, new = self.mode, hb.mode
        self.mode = new
        if new != old:
            requested = self.requested_mode == new
            if requested:
                self.requested_mode = None
            if old is not None:
                out.append(Emit(ModeChanged(old, new, requested)))
            if old == PX4_OFFBOARD and self.offboard_active and not requested:
                self.offboard_active = False
                self._resume_countdown = 0
                self.suspended = self.suspended or "failsafe"
                reason = ("critical system status" if hb.system_status == _MAV_STATE_CRITICAL
                          else "mode changed by the autopilot")
                out.append(Emit(Failsafe(old, new, hb.system_status, f"left OFFBOARD to {new.name}: {reason}")))
        self._apply_restore(out)

    def _on_tick(self, now_s: float, out: list[Action]) -> None:
        if not self._watching or self.autopilot_lost:
            return
        cfg = self.config
        silence = now_s - self._last_rx_s
        if not self.link_lost and silence >= cfg.link_loss_timeout_s:
            self.link_lost = True
            self._lost_at_s = self._last_rx_s
            self._restore = None
            self._restore_deadline_s = math.inf
            self.suspended = "link lost"
            self._resume_countdown = 0
            out.append(Emit(LinkLost(silence, self.offboard_active)))
        if self.link_lost and silence >= cfg.autopilot_lost_s:
            self.autopilot_lost = True
            self.suspended = "autopilot lost"
            self.offboard_active = False
            out.append(Emit(AutopilotLost(silence)))
            return
        if self._restore is not None and now_s >= self._restore_deadline_s:
            self._apply_restore(out)

    def _on_setpoint(self, now_s: float, out: list[Action]) -> None:
        if now_s - self._last_setpoint_s > self.config.offboard_stream_max_gap_s:
            self._stream_count = 0
        self._stream_count += 1
        self._last_setpoint_s = now_s
        if self._resume_countdown:
            self._resume_countdown -= 1
            if self._resume_countdown == 0:
                out.append(RequestOffboard())

    def _apply_restore(self, out: list[Action]) -> None:
        if self._restore is None or self.link_lost:
            return
        outage_s, was_offboard = self._restore
        self._restore = None
        self._restore_deadline_s = math.inf
        policy = self.config.reconnect
        mode = self.mode
        if not was_offboard:
            if self.suspended == "link lost":
                self.suspended = ""
            action = "none (offboard was not active)"
        elif policy.action == "land":
            self.offboard_active = False
            out.append(RequestMode(PX4_AUTO_LAND, "reconnect-land"))
            action = "land"
        elif policy.action == "resume" and policy.operator_allows_resume:
            if self.suspended == "link lost":
                self.suspended = ""
            self.offboard_active = False
            self._resume_countdown = policy.resume_after_setpoints
            action = f"resume after {policy.resume_after_setpoints} setpoints"
        else:
            action = "hold" if policy.action != "resume" else "hold (resume not allowed by the operator)"
            if mode == PX4_OFFBOARD:
                self.offboard_active = False
                out.append(RequestMode(PX4_AUTO_LOITER, "reconnect-hold"))
                action += ": commanded AUTO.LOITER"
        out.append(Emit(LinkRestored(outage_s, action, mode)))
