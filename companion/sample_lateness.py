"""Which telemetry samples arrive too late to control with (pure, no I/O).

When the companion's event loop stalls (a slow import, a long garbage collection, a blocking
disk write), the vehicle keeps streaming and the datagrams queue up in the socket. Once the loop
runs again they are decoded one after another within a few milliseconds. Controlling with every
one of them flies a burst of setpoints the vehicle never flew, and the observers pair each sample
with a command that was never applied: measured against the real-time stub, a 0.7 s stall before
the grasp put the conventional DOB into an oscillation and the vehicle 0.2 m above its reference
(thrust noise 42 %); 0.3 s gave 6.7 % thrust noise.

:class:`LatenessScreen` recognises those samples by how late they are decoded: it compares each
sample's ``vehicle time - decode time`` (the offset) with a reference offset, the largest seen
recently (the fastest delivery). A sample decoded more than ``max_lateness_s`` later than that
is *late*: the flight loop answers it with the held setpoint (what the vehicle flies anyway) and
does not step the pipeline, so the observers see a gap that they bridge with the command the
vehicle really held, as after a lost packet. After a stall, only the samples of the last
``max_lateness_s`` are controlled.

Guards:

- The screen acts only while the vehicle's clock runs at the speed of the companion's (within
  ``rate_tolerance``, measured over windows of ``rate_window_s``). A lockstep simulator's clock
  runs at whatever speed the computers allow, and its samples wait for the companion by design:
  there lateness means nothing, and the screen stays out (flights stay repeatable).
- The reference decays (at ``clock_slack`` s per s of the time both clocks saw pass from one
  sample to the next), so a clock drift never accumulates into false lateness; neither the
  stall (only the companion's clock moved) nor the queue behind it (only the vehicle's) ages it.
- A latency that grew for good (a slower link) makes samples late at the link's own pace, where
  a queue drains faster than real time: once late samples have been decoded for
  ``resume_after_s`` of companion time in a row and their vehicle time has advanced less than
  twice as fast, the screen takes the current offset as its new reference (counted in
  ``rebaselines``). So little more than ``resume_after_s`` of samples is held for a link change.
- A sample whose vehicle time does not increase, or jumps by more than ``max_vehicle_step_s``,
  resets the reference and is passed on (the pipeline's own screen handles duplicates,
  reordering and time jumps).
"""

from __future__ import annotations

import math

__all__ = ["LatenessScreen"]


class LatenessScreen:
    """Flags samples decoded too late after their vehicle time (see the module docstring).

    Parameters
    ----------
    max_lateness_s : float
        A sample decoded later than this behind the reference offset is late. 0 turns the screen
        off. Default 0.1, range [0, 10], s (ten control periods at 100 Hz: less holds samples
        of an ordinary link jitter, more lets a longer burst through after a stall).
    resume_after_s : float
        Late samples decoded over this much companion time in a row, at less than twice real
        time, mean the latency itself has changed: the reference is taken again. Default 0.1,
        range (0, 10], s.
    rate_window_s : float
        Companion time over which the vehicle clock's speed is measured. Default 1.0, range
        (0, 60], s.
    rate_tolerance : float
        The screen acts while the vehicle clock's speed is within this fraction of the
        companion's. Default 0.05, range (0, 1), 1 (a real autopilot's crystal is within 1e-4).
    clock_slack : float
        How fast the reference decays, in s per s of elapsed time (the smaller of the vehicle's and
        the companion's from one sample to the next). Default 0.1, range [0, 10], 1 (twice
        ``rate_tolerance``: a clock that slow still never adds up to lateness).
    max_vehicle_step_s : float
        A step of vehicle time larger than this between samples resets the reference. Default
        0.5, range (0, 60], s.

    Attributes
    ----------
    late : int
        Samples flagged late.
    rebaselines : int
        References taken again after a run of late samples (a changed latency).
    real_time : bool
        Whether the vehicle clock was last measured to run in real time (the screen is acting, if
        on; measured with the screen off too).
    longest_decode_gap_s : float
        The longest companion time between two consecutive samples' decoding, s (0 before the
        second sample): how long the companion's loop (or the link) was silent at worst. Kept
        with the screen off too.
    """

    def __init__(self, max_lateness_s: float = 0.1, *, resume_after_s: float = 0.1, rate_window_s: float = 1.0,
                 rate_tolerance: float = 0.05, clock_slack: float = 0.1, max_vehicle_step_s: float = 0.5) -> None:
        for name, value, lo, hi, lo_open in (("max_lateness_s", max_lateness_s, 0.0, 10.0, False),
                                              ("resume_after_s", resume_after_s, 0.0, 10.0, True),
                                              ("rate_window_s", rate_window_s, 0.0, 60.0, True),
                                              ("rate_tolerance", rate_tolerance, 0.0, 1.0, True),
                                              ("clock_slack", clock_slack, 0.0, 10.0, False),
                                              ("max_vehicle_step_s", max_vehicle_step_s, 0.0, 60.0, True)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value < lo or value > hi or (lo_open and value == lo) or (name == "rate_tolerance" and value == hi):
                raise ValueError(f"{name} must be a number in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
        self.max_lateness_s = float(max_lateness_s)
        self.resume_after_s = float(resume_after_s)
        self.rate_window_s = float(rate_window_s)
        self.rate_tolerance = float(rate_tolerance)
        self.clock_slack = float(clock_slack)
        self.max_vehicle_step_s = float(max_vehicle_step_s)
        self.late = 0
        self.rebaselines = 0
        self.real_time = False
        self.longest_decode_gap_s = 0.0
        self._ref_offset_s = math.nan  # reference (vehicle time - decode time), s
        self._prev_vehicle_s = self._prev_decoded_s = math.nan  # the previous sample's times (late or not), s
        self._late_since: tuple[float, float] | None = None  # (vehicle s, decode s) of the first late sample of this run
        self._anchor: tuple[float, float] | None = None  # (vehicle s, decode s) opening the rate window

    def is_late(self, vehicle_time_s: float, decoded_s: float) -> bool:
        """Whether the sample measured at ``vehicle_time_s`` and decoded at ``decoded_s``
        (``time.monotonic()``) is too late to control with. Non-finite times are never late."""
        if not math.isfinite(vehicle_time_s + decoded_s):
            return False
        dd = decoded_s - self._prev_decoded_s
        if dd > self.longest_decode_gap_s:
            self.longest_decode_gap_s = dd
        offset = vehicle_time_s - decoded_s
        dv = vehicle_time_s - self._prev_vehicle_s
        self._prev_vehicle_s, self._prev_decoded_s = vehicle_time_s, decoded_s
        if not 0.0 < dv <= self.max_vehicle_step_s:  # the first sample, not newer, or a jump: start again
            self._ref_offset_s, self._late_since = offset, None
            self._anchor = (vehicle_time_s, decoded_s)
            return False
        if self.max_lateness_s == 0.0:  # off: the clock's speed is still measured (``real_time``)
            self._measure_rate(vehicle_time_s, decoded_s)
            return False
        # Age the reference by the time both clocks saw pass since the previous sample (late or
        # not): neither the stall (the companion's clock only) nor the queue drained after it
        # (the vehicle's only) ages it.
        ref = self._ref_offset_s - self.clock_slack * max(min(dv, dd), 0.0)
        self._ref_offset_s = ref
        if self.real_time and ref - offset > self.max_lateness_s:
            if self._late_since is None:
                self._late_since = (vehicle_time_s, decoded_s)
            v0, d0 = self._late_since
            span = decoded_s - d0
            # a queue drains faster than real time; a link that got slower delivers at its pace
            if span < self.resume_after_s or vehicle_time_s - v0 >= 2.0 * span:
                self.late += 1
                return True
            self.rebaselines += 1
            ref = offset
        self._ref_offset_s, self._late_since = max(offset, ref), None
        self._measure_rate(vehicle_time_s, decoded_s)
        return False

    def _measure_rate(self, vehicle_time_s: float, decoded_s: float) -> None:
        anchor = self._anchor
        if anchor is None:
            self._anchor = (vehicle_time_s, decoded_s)
            return
        span = decoded_s - anchor[1]
        if span >= self.rate_window_s:
            speed = (vehicle_time_s - anchor[0]) / span
            self.real_time = abs(speed - 1.0) <= self.rate_tolerance
            self._anchor = (vehicle_time_s, decoded_s)
