"""The link's round trip in vehicle time, measured with MAVLink TIMESYNC; pure (no I/O).

The companion sends ``TIMESYNC(tc1=0, ts1=t)`` with ``t`` its own monotonic time in ns; PX4 (and
the stub) answer ``TIMESYNC(tc1=their boot time in ns, ts1=t)`` at once. What the controller needs
is how much *vehicle* time passes between a sample's measurement and the arrival of what the
companion sends in answer to it: the age of the newest sample the companion holds (its downlink
delay and the time since it arrived) plus the uplink delay. One exchange measures exactly that:
``tc1`` (vehicle time when the request arrived) minus the vehicle time of the newest sample the
companion held when it sent the request. In vehicle time, a lockstep simulator (which waits for
the companion) shows no round trip however slow the wall clock is, and a real-time one shows the
link's.

When a request goes out matters as much as what it measures from. The vehicle flies whichever
setpoint arrived last, so the delay the observers must pair with is the age of the newest
sample's answer at *any* instant: its age on arrival plus the time until a newer one replaces it.
Requests are therefore paced by vehicle time (``rate_hz``: a lockstep flight, many times faster
than the wall clock, is measured as often as a real one) but sent on a wall-clock poll
(``poll_hz``) whose instants are unrelated to the samples' arrival
(:meth:`RoundTripEstimator.poll`). A request sent on a sample's arrival measures from a sample
that has only just arrived (none of the time until it is replaced), and with jitter the first due
sample to arrive is the one with the shortest downlink delay of the several in flight. Under
80 ms of jitter each way such exchanges came out 18-22 ms short of the flown setpoints' mean age
of 73 ms (the seeded link model of ``tests/companion/test_timesync.py``; polled: within 7 ms), and
the real-time chaos flight over that link failed in 6 of 6 test runs (sank to the ground, touched
down hard, or was told 40 ms or less). In lockstep the vehicle waits for each setpoint, so a poll
at any instant measures at most one period.

Only answers to a request still outstanding count (each ``ts1`` once), so a replayed, duplicated
or forged answer cannot shorten or stretch the estimate; answers later than ``max_round_trip_s``
(wall or vehicle time) are dropped. The estimate is a quantile (default the median) of the last
``window`` round trips (default 30, 6 s at 5 Hz): with jitter one exchange says little. The
observers forgive an estimate that is too long far more than one that is too short: in-process
under 80 ms of jitter each way (``python -m bench.bench_link_delay --sweep``) a pairing told
40-50 ms left the least peak height error (83-120 mm), 60 ms 128-137 mm and 80 ms 175-198 mm,
but 30 ms sank by 0.36-0.86 m and 20 ms or less crashed. The earlier estimate, the 25th percentile
of 15, wandered over 20-60 ms in real-time flights over that link; the median of 30 stayed within
40-80 ms on the same recorded exchanges. On a fixed delay every quantile is the delay itself.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass

from mavkit.config import check_ranges, param

__all__ = ["RoundTripEstimator", "TimesyncParams"]

#: A round trip down to this much below zero (s) is clock granularity (ms-resolution sample
#: times against ns answers) and counts as 0; further below, the answer is rejected.
_CLOCK_SLACK_S = 0.002


@dataclass(frozen=True)
class TimesyncParams:
    """Settings of :class:`RoundTripEstimator`.

    Attributes
    ----------
    rate_hz : float
        TIMESYNC requests per second of vehicle time (0 disables). Default 5.0, range [0, 50], Hz.
    poll_hz : float
        How often per second of wall time a due request may go out (:meth:`RoundTripEstimator.poll`):
        at most once per poll, at instants unrelated to the samples' arrival. Default 50.0,
        range [1, 1000], Hz.
    window : int
        Round trips the estimate is taken over. Default 30, range [1, 1000].
    quantile : float
        Which quantile of them is the estimate. Default 0.5 (the median), range [0, 1].
    min_samples : int
        Round trips needed before an estimate is given. Default 3, range [1, 1000].
    max_round_trip_s : float
        Answers slower than this are dropped (and requests older than it forgotten).
        Default 2.0, range (0, 60], s.
    """

    rate_hz: float = param(5.0, "Hz", 0.0, 50.0)
    poll_hz: float = param(50.0, "Hz", 1.0, 1000.0)
    window: int = param(30, "", 1, 1000)
    quantile: float = param(0.5, "1", 0.0, 1.0)
    min_samples: int = param(3, "", 1, 1000)
    max_round_trip_s: float = param(2.0, "s", 0.0, 60.0, lo_open=True)

    def __post_init__(self) -> None:
        check_ranges(self)


class RoundTripEstimator:
    """Vehicle-time round trip of recent TIMESYNC exchanges (a quantile of them, default the median).

    Parameters
    ----------
    params : TimesyncParams, optional
    """

    def __init__(self, params: TimesyncParams | None = None) -> None:
        self.params = params if params is not None else TimesyncParams()
        # ts1 (ns) -> (sent at, monotonic s; vehicle time of the newest sample then, s)
        self._outstanding: OrderedDict[int, tuple[float, float]] = OrderedDict()
        self._round_trips: deque[float] = deque(maxlen=self.params.window)
        self._due_s = -math.inf  # vehicle time from which the next request is due (s)
        self.answered = 0
        self.rejected = 0

    def poll(self, now_s: float, newest_sample_s: float) -> int | None:
        """Register a request if one is due; call it on a wall-clock poll, not on a sample's arrival.

        A request is due ``1 / rate_hz`` of vehicle time after the previous one, and at once if the
        vehicle clock went back by more than two periods (a reboot, a new stream).

        Parameters
        ----------
        now_s : float
            Monotonic time of sending (s).
        newest_sample_s : float
            Vehicle time (s) of the newest sample held (NaN: none yet, nothing is sent).

        Returns
        -------
        int or None
            The request's ``ts1`` (ns) to send, or None (not due, disabled, or no sample yet).
        """
        rate = self.params.rate_hz
        if rate <= 0.0 or not math.isfinite(newest_sample_s):
            return None
        period = 1.0 / rate
        if self._due_s - 2.0 * period <= newest_sample_s < self._due_s:
            return None
        self._due_s = newest_sample_s + period
        return self.request(now_s, newest_sample_s)

    def request(self, now_s: float, sample_time_s: float) -> int | None:
        """Register a request sent at ``now_s`` (monotonic s) while the newest sample held is from
        vehicle time ``sample_time_s`` (s); returns its ``ts1`` (ns, unique), or None (nothing to
        send) if no sample has been received yet (``sample_time_s`` not finite)."""
        if not math.isfinite(sample_time_s):
            return None
        ts1 = int(now_s * 1e9)
        while ts1 in self._outstanding:
            ts1 += 1
        self._forget_before(now_s - self.params.max_round_trip_s)
        self._outstanding[ts1] = (now_s, sample_time_s)
        return ts1

    def on_answer(self, tc1_ns: int, ts1_ns: int, now_s: float) -> float | None:
        """Feed one received TIMESYNC; returns its round trip (vehicle s) if it answers an
        outstanding request in time.

        ``tc1 == 0`` is the other side's own request (not an answer): ignored, not counted.
        """
        if tc1_ns == 0:
            return None
        entry = self._outstanding.pop(ts1_ns, None)
        limit = self.params.max_round_trip_s
        if entry is None or not 0.0 <= now_s - entry[0] <= limit:
            self.rejected += 1
            return None
        rtt = tc1_ns * 1e-9 - entry[1]
        if not -_CLOCK_SLACK_S <= rtt <= limit:  # a vehicle clock that jumped (reboot) or a lie
            self.rejected += 1
            return None
        rtt = max(rtt, 0.0)
        self._round_trips.append(rtt)
        self.answered += 1
        return rtt

    @property
    def round_trip_s(self) -> float:
        """``quantile`` of the recent round trips (s, linear interpolation); NaN until
        ``min_samples`` have been measured."""
        if len(self._round_trips) < self.params.min_samples:
            return math.nan
        data = sorted(self._round_trips)
        pos = (len(data) - 1) * self.params.quantile
        lo = int(pos)
        hi = min(lo + 1, len(data) - 1)
        return data[lo] + (data[hi] - data[lo]) * (pos - lo)

    def _forget_before(self, t_s: float) -> None:
        out = self._outstanding
        while out and next(iter(out.values()))[0] < t_s:
            out.popitem(last=False)
