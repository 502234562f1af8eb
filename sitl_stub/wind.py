"""Vertical gusts: a ``1 - cos`` pulse of vertical air velocity, felt through drag.

See :class:`sitl_stub.params.WindParams` for the definition and the force law. The gust force is
part of the world's truth (the stub's ``gust_force_n``), separate from the box force.
"""

from __future__ import annotations

import math

import numpy as np

from mavkit.jit import kernel
from sitl_stub.params import AirframeParams, WindParams

__all__ = ["gust_air_speed_m_s", "pack_wind", "gust_force_kernel"]

# Wind array layout for the kernel.
W_PEAK, W_DURATION, W_START, W_COEFF = range(4)
N_WIND = 4


def _air_speed_math(t_s: float, peak_m_s: float, duration_s: float, start_s: float) -> float:
    u = (t_s - start_s) / duration_s
    if u <= 0.0 or u >= 1.0:
        return 0.0
    return 0.5 * peak_m_s * (1.0 - math.cos(2.0 * math.pi * u))


_air_speed_kernel = kernel(_air_speed_math)


def gust_air_speed_m_s(t_s: float, wind: WindParams) -> float:
    """Vertical air speed (NED +z, down positive) of the gust at simulated time ``t_s``, m/s."""
    return _air_speed_math(float(t_s), wind.gust_peak_m_s, wind.gust_duration_s, wind.gust_start_s)


def pack_wind(wind: WindParams, airframe: AirframeParams) -> np.ndarray:
    """The gust as the float64 array the kernel reads (``W_*``); the coefficient per the force law."""
    out = np.zeros(N_WIND)
    out[W_PEAK] = wind.gust_peak_m_s
    out[W_DURATION] = wind.gust_duration_s
    out[W_START] = wind.gust_start_s
    drag = airframe.linear_drag_n_s_per_m
    out[W_COEFF] = drag if drag > 0.0 else wind.gust_drag_n_s_per_m
    return out


@kernel
def gust_force_kernel(t_s, w):
    """Gust force along NED +z at ``t_s``, N (kernel)."""
    if w[W_PEAK] == 0.0:
        return 0.0
    return w[W_COEFF] * _air_speed_kernel(t_s, w[W_PEAK], w[W_DURATION], w[W_START])
