"""A load-sensing airframe's WINCH_STATUS stream: the gripper link's tension in kg (pure, no I/O).

Airframes with a load-sensing winch report the line's ``tension`` (kg) in WINCH_STATUS (9005);
most airframes have none, so the stream is off unless ``[load_cell] enabled = true``
(:class:`sitl_stub.pickup.LoadCellParams`). The reading is the tension ``delay_s`` old (the
sensor's filter), plus seeded white noise of ``noise_kg``, at ``rate_hz`` of simulated time.
"""

from __future__ import annotations

import collections
import math

import numpy as np
from pymavlink.dialects.v20 import common as mav

from sitl_stub.pickup import LoadCellParams

__all__ = ["LoadCell"]


class LoadCell:
    """The delayed, noisy tension reading and when it is due.

    Parameters
    ----------
    params : LoadCellParams
    gravity_m_s2 : float
        Converts newtons to the message's kilograms.
    seed : int
        Seed of the reading noise.
    """

    def __init__(self, params: LoadCellParams, gravity_m_s2: float, seed: int) -> None:
        self.params = params
        self._g = float(gravity_m_s2)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x10AD]))
        self._history: collections.deque[tuple[float, float]] = collections.deque()
        self._next_s = 0.0

    def message(self, now_s: float, tension_n: float) -> mav.MAVLink_winch_status_message | None:
        """Record the tension at ``now_s``; the WINCH_STATUS due now, or None."""
        p = self.params
        self._history.append((now_s, tension_n))
        while len(self._history) > 1 and self._history[1][0] <= now_s - p.delay_s + 1e-9:
            self._history.popleft()
        if now_s + 1e-9 < self._next_s:
            return None
        self._next_s = now_s + 1.0 / p.rate_hz
        t_old, f_old = self._history[0]
        kg = f_old / self._g if t_old <= now_s - p.delay_s + 1e-9 else 0.0
        if p.noise_kg > 0.0:
            kg += float(self._rng.normal(0.0, p.noise_kg))
        return mav.MAVLink_winch_status_message(
            int(round(now_s * 1e6)), math.nan, math.nan, float(kg), math.nan, math.nan, 32767,
            mav.MAV_WINCH_STATUS_HEALTHY)
