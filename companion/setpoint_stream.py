"""The flight loop's setpoint stream policy: one setpoint per telemetry sample (pure, no I/O).

Exactly one setpoint answers each telemetry sample not answered before, at the telemetry's
rate, whatever the control step made of it. A sample the control pipeline drops (stale,
reordered, time jump) or cannot use still gets a setpoint: the last valid output, held (PX4 would
fly it anyway, and the observers assume it was applied), so the stream keeps its configured rate
and the autopilot's offboard-loss timer never sees a gap. A datagram repeating a sample already
answered (same ``time_boot_ms``: a duplicate) gets none: a lockstep simulator counts each
setpoint as one period, and answering duplicates puts extra setpoints in flight, each one period
of delay for every later setpoint (measured: 20 % duplication in lockstep had the stub 100 ms
ahead of the setpoints answering it, and the DOB went unstable in the carry).
"""

from __future__ import annotations

import collections
from typing import Callable

__all__ = ["SetpointStream"]

Quaternion = tuple[float, float, float, float]
#: ``send(time_boot_ms, q_ned_frd, thrust_norm) -> bool`` puts one setpoint on the link.
Send = Callable[[int, Quaternion, float], bool]


class SetpointStream:
    """Which samples get a setpoint, and which one (see the module docstring).

    Parameters
    ----------
    send : callable
        ``send(time_boot_ms, q_ned_frd, thrust_norm) -> bool`` (True when sent), e.g.
        :meth:`companion.mavlink.session.Px4Session.send_attitude_target`.
    memory : int
        How many recently answered sample times are remembered to recognise a duplicate. Default 32.

    Attributes
    ----------
    held : (q_ned_frd, thrust_norm) or None
        The last valid control output.
    held_sent, duplicates, samples, setpoints : int
        Setpoints that repeated the held output; samples not answered because already answered;
        new samples while streaming (:meth:`fresh` with ``streaming``); setpoints sent.
    """

    def __init__(self, send: Send, *, memory: int = 32) -> None:
        if memory < 1:
            raise ValueError(f"memory must be >= 1, got {memory!r}")
        self._send = send
        self._answered: collections.deque[int] = collections.deque(maxlen=memory)
        self.held: tuple[Quaternion, float] | None = None
        self.held_sent = 0
        self.duplicates = 0
        self.samples = 0
        self.setpoints = 0

    def fresh(self, time_boot_ms: int, *, streaming: bool) -> bool:
        """Whether the sample of ``time_boot_ms`` was not answered before (counted)."""
        if time_boot_ms in self._answered:
            self.duplicates += 1
            return False
        if streaming:
            self.samples += 1
        return True

    def answer(self, time_boot_ms: int, q_ned_frd: Quaternion, thrust_norm: float) -> bool:
        """Send the setpoint answering the sample of ``time_boot_ms``."""
        self._answered.append(time_boot_ms)
        sent = bool(self._send(time_boot_ms, q_ned_frd, thrust_norm))
        self.setpoints += sent
        return sent

    def control(self, time_boot_ms: int, q_ned_frd: Quaternion, thrust_norm: float) -> bool:
        """A valid control output: remember it as the held one and send it."""
        self.held = (q_ned_frd, thrust_norm)
        return self.answer(time_boot_ms, q_ned_frd, thrust_norm)

    def hold(self, time_boot_ms: int) -> bool:
        """No valid output for this (new) sample: send the held one, if any."""
        if self.held is None:
            return False
        self.held_sent += 1
        return self.answer(time_boot_ms, *self.held)

    def stats(self) -> dict[str, int]:
        """The counters, named as in :attr:`companion.flight.FlightResult.stats`."""
        return {"setpoints_held": self.held_sent, "duplicate_samples_unanswered": self.duplicates,
                "stream_samples": self.samples, "stream_setpoints": self.setpoints}
