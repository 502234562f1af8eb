"""Gripper and box: the grasp/release transient as an external force on the vehicle.

The paper treats the box as an external disturbance on the drone (Sec. 2), and so does the stub:
once grasped, the box pulls the vehicle down (NED +z) with ``m_box g * fraction(t)``, where the
fraction rises from 0 to 1 over ``transient_s`` after a grab (the box lifting off the shelf) and
falls back to 0 over ``transient_s`` after a release. Optionally (``PayloadParams.mass_adds_inertia``)
the attached fraction of the box's mass also adds to the vehicle's translational inertia.

:func:`load_fraction` is the one definition of that shape: the paper's output disturbance
profile ``d_out(t)`` used by perception and models is built from the same function. The stub
alone knows the true box mass; nothing else reads it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["load_fraction", "Gripper"]


def _fraction_math(t_since_event_s: float, transient_s: float) -> float:
    # C1 smoothstep of the clipped normalised time: 0 before the event, 1 after transient_s.
    u = t_since_event_s / transient_s
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


#: The same function compiled for the physics kernel (identical arithmetic).
fraction_kernel = njit(cache=True)(_fraction_math)

_fraction_vec = np.vectorize(_fraction_math, otypes=[np.float64])


def load_fraction(t_since_event_s, transient_s: float):
    """Fraction of the box's weight carried ``t_since_event_s`` after a grab.

    A C1 smoothstep: ``f(u) = 3u^2 - 2u^3`` with ``u = clip(t / transient_s, 0, 1)``; zero
    slope at both ends, ``f = 0.5`` at half the transient. For a release use ``1 - f``.

    Parameters
    ----------
    t_since_event_s : float or array_like
        Time since the grab, s (negative: before it, fraction 0).
    transient_s : float
        Length of the ramp, s (> 0).

    Returns
    -------
    float or numpy.ndarray
        In [0, 1], same shape as ``t_since_event_s``.

    Raises
    ------
    ValueError
        If ``transient_s`` is not a positive finite number or a time is NaN.
    """
    transient_s = float(transient_s)
    if not (math.isfinite(transient_s) and transient_s > 0.0):
        raise ValueError(f"transient_s must be a positive finite number, got {transient_s!r}")
    if np.ndim(t_since_event_s) == 0:
        t = float(t_since_event_s)
        if math.isnan(t):
            raise ValueError("t_since_event_s is NaN")
        return _fraction_math(t, transient_s)
    t_arr = np.asarray(t_since_event_s, dtype=np.float64)
    if np.isnan(t_arr).any():
        raise ValueError("t_since_event_s contains NaN")
    return _fraction_vec(t_arr, transient_s)


class Gripper:
    """Grasp state and the box force it produces.

    The force is described by a ramp ``F(t) = F0 + (F1 - F0) * load_fraction(t - t_event)``
    from the force at the last event to the target (``m_box g`` after a grab, 0 after a
    release), so a release in the middle of a grasp transient starts from the force reached.

    Parameters
    ----------
    default_mass_kg : float
        Mass used when :meth:`grab` is called without one, kg.
    transient_s : float
        Ramp length, s.
    gravity_m_s2 : float
        g, m/s^2.
    """

    def __init__(self, default_mass_kg: float, transient_s: float, gravity_m_s2: float) -> None:
        self._default_mass_kg = float(default_mass_kg)
        self._transient_s = float(transient_s)
        self._g = float(gravity_m_s2)
        self.attached = False
        self.mass_kg = 0.0
        self.force_start_n = 0.0
        self.force_target_n = 0.0
        self.mass_start_kg = 0.0
        self.mass_target_kg = 0.0
        self.event_time_s = 0.0

    @property
    def transient_s(self) -> float:
        """Ramp length, s."""
        return self._transient_s

    def force_n(self, time_s: float) -> float:
        """Box force along NED +z (down) at ``time_s``, N."""
        f = _fraction_math(time_s - self.event_time_s, self._transient_s)
        return self.force_start_n + (self.force_target_n - self.force_start_n) * f

    def carried_mass_kg(self, time_s: float) -> float:
        """Box mass currently hanging on the vehicle (same ramp as the force), kg."""
        f = _fraction_math(time_s - self.event_time_s, self._transient_s)
        return self.mass_start_kg + (self.mass_target_kg - self.mass_start_kg) * f

    def grab(self, time_s: float, payload_mass_kg: float | None = None) -> None:
        """Close the gripper on a box at ``time_s``; its weight builds up over the transient.

        Raises
        ------
        ValueError
            If the mass is negative or not finite (state unchanged).
        """
        mass = self._default_mass_kg if payload_mass_kg is None else float(payload_mass_kg)
        if not (math.isfinite(mass) and mass >= 0.0):
            raise ValueError(f"payload_mass_kg must be a finite number >= 0, got {payload_mass_kg!r}")
        self._start_ramp(time_s, mass)
        self.attached = True
        self.mass_kg = mass

    def release(self, time_s: float) -> None:
        """Open the gripper at ``time_s``; the load falls off over the transient."""
        self._start_ramp(time_s, 0.0)
        self.attached = False
        self.mass_kg = 0.0

    def _start_ramp(self, time_s: float, target_mass_kg: float) -> None:
        self.force_start_n = self.force_n(time_s)
        self.mass_start_kg = self.carried_mass_kg(time_s)
        self.mass_target_kg = target_mass_kg
        self.force_target_n = target_mass_kg * self._g
        self.event_time_s = time_s
