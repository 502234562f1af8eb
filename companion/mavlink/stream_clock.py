"""Which telemetry samples belong to the autopilot's stream, judged by their vehicle time (pure).

On an unsigned link anyone who can send from the autopilot's address can inject a
LOCAL_POSITION_NED with any ``time_boot_ms``. A screen that compares each sample only with the
previous one can be locked out by a single forgery: a sample 10 s in the past, once taken as
"the previous one", makes every genuine sample after it look like a 10 s jump forward (measured:
7,901 genuine samples dropped in a row, the setpoints stopped, the vehicle failed safe).

:class:`StreamClock` holds every sample against the stream's own consensus instead:

* the **reference** is the newest sample accepted so far and the *fastest delivery* seen, the
  largest ``vehicle time - receive time`` (s) of the accepted samples;
* a sample is **in the stream** if it is at most ``max_lag_s`` older than the reference's vehicle
  time (reordering on a jittery link) and at most ``max_lead_s`` further ahead than the fastest
  delivery and the wall time since explain (a vehicle clock cannot run ahead of the wall clock
  for long: a genuine real-time sample is never ahead of the fastest delivery; a lockstep
  simulator, which runs faster than the wall clock, advances one period per setpoint). A
  ``rate_tolerance`` fraction of the wall time since the fastest delivery is added for clock drift;
* a sample out of the stream is dropped and becomes a **candidate**; ``resync_samples`` candidates
  in a row that are in a stream *of their own* (each one judged against the previous candidate
  by the same rule, vehicle time increasing) win: the reference moves to them (an autopilot that
  rebooted, an estimator reset, a clock that really jumped). Any sample in the stream clears the
  candidates, so one forged packet costs exactly that packet, in the past or in the future,
  and a forger needs ``resync_samples`` mutually consistent packets with no genuine one between
  them to move the stream (signing is the defence against that).

A forgery inside the window (less than ``max_lead_s`` ahead, less than ``max_lag_s`` behind) is
indistinguishable from a genuine sample by its time and is passed on; behind the newest sample it
does not move the reference (the control pipeline drops it as reordered); ahead by less than
``max_lead_s`` it can hold the pipeline's answers for at most that long.
"""

from __future__ import annotations

import math

__all__ = ["StreamClock"]


class StreamClock:
    """The consensus screen on vehicle time (see the module docstring).

    Parameters
    ----------
    max_lead_s : float
        How far a sample may be ahead of what the fastest delivery and the wall time since
        explain. Default 0.1, range (0, 60], s (ten periods of a lockstep stream at 100 Hz).
    max_lag_s : float
        How far a sample may be behind the newest accepted one. Default 1.0, range (0, 3600], s.
    resync_samples : int
        Mutually consistent out-of-stream samples in a row that move the stream. Default 3,
        range [1, 1000].
    rate_tolerance : float
        Fraction of the wall time since the fastest delivery by which the vehicle clock may
        run fast. Default 0.01, range [0, 1) (a real autopilot's crystal is within 1e-4).

    Attributes
    ----------
    dropped : int
        Samples out of the stream (dropped).
    resyncs : int
        Times the stream moved to a consistent run of candidates.
    """

    def __init__(self, max_lead_s: float = 0.1, max_lag_s: float = 1.0, resync_samples: int = 3,
                 rate_tolerance: float = 0.01) -> None:
        for name, value, hi in (("max_lead_s", max_lead_s, 60.0), ("max_lag_s", max_lag_s, 3600.0)):
            if not (isinstance(value, (int, float)) and 0.0 < value <= hi):
                raise ValueError(f"{name} must be in (0, {hi:g}] s, got {value!r}")
        if not (isinstance(resync_samples, int) and 1 <= resync_samples <= 1000):
            raise ValueError(f"resync_samples must be an integer in 1..1000, got {resync_samples!r}")
        if not (isinstance(rate_tolerance, (int, float)) and 0.0 <= rate_tolerance < 1.0):
            raise ValueError(f"rate_tolerance must be in [0, 1), got {rate_tolerance!r}")
        self.max_lead_s = float(max_lead_s)
        self.max_lag_s = float(max_lag_s)
        self.resync_samples = int(resync_samples)
        self.rate_tolerance = float(rate_tolerance)
        self.dropped = 0
        self.resyncs = 0
        # reference: newest vehicle time (s), fastest offset (s), receive time of that offset (s)
        self._ref: tuple[float, float, float] | None = None
        self._cand: tuple[float, float, float] | None = None
        self._cand_count = 0

    @property
    def newest_s(self) -> float:
        """Vehicle time (s) of the newest sample in the stream; NaN before the first one. After a
        resync it is the new stream's (it may then be older than before)."""
        return self._ref[0] if self._ref is not None else math.nan

    def _in_stream(self, ref: tuple[float, float, float], t_s: float, now_s: float) -> bool:
        newest_s, offset_s, offset_at_s = ref
        lead_s = (t_s - now_s) - offset_s - self.rate_tolerance * max(now_s - offset_at_s, 0.0)
        return lead_s <= self.max_lead_s and newest_s - t_s <= self.max_lag_s

    @staticmethod
    def _advance(ref: tuple[float, float, float], t_s: float, now_s: float) -> tuple[float, float, float]:
        newest_s, offset_s, offset_at_s = ref
        offset = t_s - now_s
        if offset > offset_s:
            offset_s, offset_at_s = offset, now_s
        return max(newest_s, t_s), offset_s, offset_at_s

    def accept(self, time_boot_ms: int, now_s: float) -> bool:
        """Whether the sample of ``time_boot_ms`` received at ``now_s`` (monotonic s) is in the stream."""
        t_s = int(time_boot_ms) / 1000.0
        if not math.isfinite(now_s):
            return False
        ref = self._ref
        if ref is None:
            self._ref = (t_s, t_s - now_s, now_s)
            return True
        if self._in_stream(ref, t_s, now_s):
            self._ref = self._advance(ref, t_s, now_s)
            self._cand, self._cand_count = None, 0
            return True
        cand = self._cand
        if cand is not None and t_s > cand[0] and self._in_stream(cand, t_s, now_s):
            self._cand_count += 1
            self._cand = self._advance(cand, t_s, now_s)
        else:
            self._cand_count = 1
            self._cand = (t_s, t_s - now_s, now_s)
        if self._cand_count >= self.resync_samples:
            self._ref, self._cand, self._cand_count = self._cand, None, 0
            self.resyncs += 1
            return True
        self.dropped += 1
        return False
