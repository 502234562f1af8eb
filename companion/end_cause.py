"""Why a flight ended, named (pure, no I/O): the ``reason`` of ``metrics.json`` and ``events.json``.

A flight that does not deliver ends for one of a few reasons that a field operator must tell
apart, because each asks for a different response: someone disarmed the vehicle, someone (a
pilot, a ground station, a spoofed HEARTBEAT) changed its mode, the autopilot's own failsafe
took over, the link or the autopilot went away, or the companion itself stalled. The codes are
the ``reason`` values; the human sentence goes to ``reason_detail``.

A lost OFFBOARD is told apart by what the companion saw itself, in this order:

1. its own process stalled (its event loop did not run, measured on its own monotonic clock:
   :class:`StallWatch`) for at least ``min_stall_s``: ``companion_stall``;
2. the autopilot said so (a STATUSTEXT naming a failsafe shortly before, or a critical system
   status), or the companion's setpoints had stopped for the autopilot's offboard-loss time:
   ``failsafe``;
3. otherwise the setpoints were streaming and nothing failed: someone else changed the mode,
   ``external_mode_change``.
"""

from __future__ import annotations

import math

__all__ = [
    "AUTOPILOT_LOST", "COMPANION_STALL", "CRASH", "DELIVERED", "EXTERNAL_DISARM", "EXTERNAL_MODE_CHANGE",
    "FAILSAFE", "INTERNAL_ERROR", "INTERRUPTED", "LINK_LOST", "StallWatch", "WALL_TIMEOUT", "cause_of_phase",
    "mode_loss_cause",
]

DELIVERED = "delivered"
EXTERNAL_DISARM = "external_disarm"
EXTERNAL_MODE_CHANGE = "external_mode_change"
FAILSAFE = "failsafe"
COMPANION_STALL = "companion_stall"
LINK_LOST = "link_lost"
AUTOPILOT_LOST = "autopilot_lost"
INTERRUPTED = "interrupted"
WALL_TIMEOUT = "wall_clock_timeout"
INTERNAL_ERROR = "internal_error"
CRASH = "crash"

_MAV_STATE_CRITICAL = 5


def mode_loss_cause(new_mode: str, *, own_stall_s: float, setpoint_gap_s: float, offboard_loss_s: float,
                    failsafe_text: str = "", system_status: int = 0, min_stall_s: float = 0.5) -> tuple[str, str]:
    """``(code, detail)`` for OFFBOARD left without the companion asking (see the module docstring).

    Parameters
    ----------
    new_mode : str
        The mode the vehicle is in now (``"AUTO.LOITER"``...).
    own_stall_s : float
        The companion's own longest recent stall, s (0 if none).
    setpoint_gap_s : float
        Wall time since the companion's last setpoint went out when the change was seen, s.
    offboard_loss_s : float
        The autopilot's ``COM_OF_LOSS_T``, s.
    failsafe_text : str
        A recent STATUSTEXT that names a failsafe (``""``: none).
    system_status : int
        MAV_STATE of the HEARTBEAT that showed the change.
    """
    if own_stall_s >= min_stall_s:
        return COMPANION_STALL, (f"the companion's own process stalled for {own_stall_s:.2f} s (its own clock); "
                                 f"the autopilot left OFFBOARD to {new_mode}")
    if failsafe_text or system_status == _MAV_STATE_CRITICAL:
        said = f" ({failsafe_text})" if failsafe_text else " (critical system status)"
        return FAILSAFE, f"autopilot failsafe to {new_mode}{said}"
    if setpoint_gap_s >= offboard_loss_s:
        return FAILSAFE, (f"autopilot failsafe to {new_mode}: no setpoint had gone out for {setpoint_gap_s:.2f} s "
                          f"(COM_OF_LOSS_T {offboard_loss_s:g} s)")
    return EXTERNAL_MODE_CHANGE, (f"mode changed to {new_mode} by someone else (pilot, ground station or a "
                                  f"spoofed HEARTBEAT) while the setpoints streamed")


def cause_of_phase(phase: str, delivered: bool, crashed: bool) -> str:
    """The code of a flight that ended without a named cause: by its final mission phase."""
    if delivered:
        return DELIVERED
    if crashed:
        return CRASH
    return phase


class StallWatch:
    """The companion's own stalls, measured on its own clock by a task that ticks every ``period_s``.

    A tick that comes more than ``min_gap_s`` after the previous one means the event loop did not
    run in between (a blocking call, the process stopped or starved): a stall of that length.

    Parameters
    ----------
    period_s : float
        The ticking task's period, s. Default 0.05.
    min_gap_s : float
        Shorter gaps are scheduling noise, not stalls. Default 0.25, s.
    memory_s : float
        How long a stall counts as recent, s. Default 5.
    """

    def __init__(self, period_s: float = 0.05, min_gap_s: float = 0.25, memory_s: float = 5.0) -> None:
        self.period_s = period_s
        self.min_gap_s = min_gap_s
        self.memory_s = memory_s
        self.last_tick_s = math.nan
        self.stalls: list[tuple[float, float]] = []   # (end, monotonic s; duration, s)

    def tick(self, now_s: float) -> float:
        """Record a tick at ``now_s`` (monotonic s); returns the stall it ends (s, 0 if none)."""
        gap = now_s - self.last_tick_s - self.period_s
        self.last_tick_s = now_s
        if gap >= self.min_gap_s:
            self.stalls.append((now_s, gap))
            return gap
        return 0.0

    def recent_s(self, now_s: float) -> float:
        """The longest stall that ended within ``memory_s`` before ``now_s``, or the one going on
        now (the loop has not ticked for that long), s."""
        ongoing = now_s - self.last_tick_s - self.period_s if math.isfinite(self.last_tick_s) else 0.0
        past = max((d for end, d in self.stalls if now_s - end <= self.memory_s), default=0.0)
        return max(past, ongoing if ongoing >= self.min_gap_s else 0.0)

    @property
    def longest_s(self) -> float:
        """The longest stall of the flight, s."""
        return max((d for _end, d in self.stalls), default=0.0)
