"""Thrust model: collective thrust in newtons <-> PX4's normalised thrust 0..1.

The companion only knows a hover-thrust parameter: at ``thrust_norm = hover_thrust_norm`` the
vehicle of mass ``mass_kg`` holds its weight, and the map is linear through zero::

    thrust_norm = thrust_n / (mass_kg * gravity_m_s2) * hover_thrust_norm

The vehicle's real map may differ; a disturbance observer absorbs the mismatch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from mavkit.config import check_ranges, param
from mavkit.jit import kernel

__all__ = ["ThrustLimits", "ThrustModel", "ThrustCommand", "thrust_command_math", "thrust_command_kernel"]


@dataclass(frozen=True)
class ThrustLimits:
    """Limits applied to the normalised thrust sent to PX4.

    Attributes
    ----------
    min_thrust_norm : float
        Lowest thrust sent (keeps attitude authority). Default 0.05, range [0, 1), below max, unitless.
    max_thrust_norm : float
        Highest thrust sent. Default 1.0, range (0, 1], above min, unitless.
    """

    min_thrust_norm: float = param(0.05, "1", 0.0, 1.0, hi_open=True)
    max_thrust_norm: float = param(1.0, "1", 0.0, 1.0, lo_open=True)

    def __post_init__(self) -> None:
        check_ranges(self)
        if not self.min_thrust_norm < self.max_thrust_norm:
            raise ValueError(
                f"need min_thrust_norm < max_thrust_norm, got {self.min_thrust_norm}, {self.max_thrust_norm}"
            )


class ThrustCommand(NamedTuple):
    """A thrust conversion result.

    Attributes
    ----------
    thrust_norm : float
        Normalised thrust after clipping, in [min_thrust_norm, max_thrust_norm].
    unclipped_norm : float
        The value before clipping.
    saturated : bool
        Whether clipping changed the value.
    """

    thrust_norm: float
    unclipped_norm: float
    saturated: bool


class ThrustModel:
    """Linear newtons <-> normalised-thrust map through a hover-thrust parameter.

    Parameters
    ----------
    mass_kg : float
        Vehicle mass the hover thrust refers to (> 0, kg).
    hover_thrust_norm : float
        Normalised thrust that holds ``mass_kg`` in hover (in (0, 1)).
    gravity_m_s2 : float
        Gravity (> 0, m/s^2). Default 9.81.
    limits : ThrustLimits, optional
        Clipping range of :meth:`command`.
    """

    __slots__ = ("mass_kg", "hover_thrust_norm", "gravity_m_s2", "limits", "_n_per_norm")

    def __init__(
        self,
        mass_kg: float,
        hover_thrust_norm: float,
        gravity_m_s2: float = 9.81,
        *,
        limits: ThrustLimits | None = None,
    ) -> None:
        if not (math.isfinite(mass_kg) and mass_kg > 0.0):
            raise ValueError(f"mass_kg must be finite and > 0, got {mass_kg}")
        if not (math.isfinite(hover_thrust_norm) and 0.0 < hover_thrust_norm < 1.0):
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {hover_thrust_norm}")
        if not (math.isfinite(gravity_m_s2) and gravity_m_s2 > 0.0):
            raise ValueError(f"gravity_m_s2 must be finite and > 0, got {gravity_m_s2}")
        self.mass_kg = float(mass_kg)
        self.hover_thrust_norm = float(hover_thrust_norm)
        self.gravity_m_s2 = float(gravity_m_s2)
        self.limits = limits if limits is not None else ThrustLimits()
        self._n_per_norm = self.mass_kg * self.gravity_m_s2 / self.hover_thrust_norm

    @property
    def hover_thrust_n(self) -> float:
        """Weight of ``mass_kg`` (N): the thrust at ``hover_thrust_norm``."""
        return self.mass_kg * self.gravity_m_s2

    @property
    def newtons_per_norm(self) -> float:
        """Slope of the map (N per unit normalised thrust)."""
        return self._n_per_norm

    def with_hover_thrust(self, hover_thrust_norm: float) -> "ThrustModel":
        """The same model with another hover thrust (e.g. an estimate)."""
        return ThrustModel(self.mass_kg, hover_thrust_norm, self.gravity_m_s2, limits=self.limits)

    def newtons_to_norm(self, thrust_n: float) -> float:
        """Unclipped normalised thrust of ``thrust_n`` newtons."""
        return thrust_n / self._n_per_norm

    def norm_to_newtons(self, thrust_norm: float) -> float:
        """Thrust in newtons of a normalised thrust (no clipping)."""
        return thrust_norm * self._n_per_norm

    def command(self, thrust_n: float) -> ThrustCommand:
        """Normalised thrust for ``thrust_n`` newtons, clipped to the limits (saturation reported)."""
        clipped, raw = thrust_command_math(thrust_n, self._n_per_norm, self.limits.min_thrust_norm,
                                           self.limits.max_thrust_norm)
        return ThrustCommand(thrust_norm=clipped, unclipped_norm=raw, saturated=clipped != raw)


def thrust_command_math(thrust_n: float, newtons_per_norm: float, lo: float, hi: float) -> tuple[float, float]:
    """``(clipped, unclipped)`` normalised thrust of ``thrust_n`` newtons (:meth:`ThrustModel.command`;
    a non-finite value clips to ``lo``). Plain arithmetic, compiled as :data:`thrust_command_kernel`."""
    raw = thrust_n / newtons_per_norm
    clipped = lo if raw < lo else hi if raw > hi else raw
    if not math.isfinite(raw):
        clipped = lo
    return clipped, raw


#: :func:`thrust_command_math` compiled for the control step's kernels.
thrust_command_kernel = kernel(thrust_command_math)
