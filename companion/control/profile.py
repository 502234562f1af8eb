"""The companion's prior about the box: how its weight comes on and goes off the vehicle.

The image-based DOB predicts the box's disturbance before the grasp. The mass comes from the
CNN's class; the *shape and timing* of the load come from this module, which is the companion's
own belief, with its own parameters in the companion's configuration (``[pipeline.profile]`` in
a ``companion fly --config`` file). Nothing here reads the simulator's payload model: the world's
gripper (in ``sitl_stub``) is the truth, this is a model of it, and where the two agree it is
because their defaults do.

Conventions: force in newtons, z up (a hanging box is negative), sample 0 at the grasp command,
uniform sample period ``ts_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mavkit.config import ConfigError, check_ranges, param
from mavkit.constants import GRAVITY_M_S2

__all__ = ["DisturbanceProfile", "ProfileShape"]

#: Load shapes the companion can assume.
ProfileShape = Literal["smoothstep", "linear", "exponential"]
_SHAPES = ("smoothstep", "linear", "exponential")

#: An exponential ramp reaches 1 - exp(-_EXP_RATE) = 99.3 % of the load at ``transient_s``.
_EXP_RATE = 5.0


@dataclass(frozen=True)
class DisturbanceProfile:
    """Shape and timing of the box's load, as the companion expects them.

    Attributes
    ----------
    shape : {"smoothstep", "linear", "exponential"}, default "smoothstep"
        How the carried fraction rises after the grasp (and falls after the release):
        smoothstep ``3u^2 - 2u^3``; linear ``u``; exponential ``1 - exp(-5u)`` (99.3 % at
        ``u = 1``), with ``u = (t - onset) / transient_s``.
    transient_s : float, default 1.0
        Length of the ramp, s. Range (0, 10].
    onset_delay_s : float, default 0.0
        Expected delay from the grasp command to the load starting to build, s. Range [0, 5].
    release_delay_s : float, default 0.0
        Expected delay from the release command to the load starting to fall off, s. Range [0, 5].
    """

    shape: ProfileShape = "smoothstep"
    transient_s: float = param(1.0, "s", 0.0, 10.0, lo_open=True)
    onset_delay_s: float = param(0.0, "s", 0.0, 5.0)
    release_delay_s: float = param(0.0, "s", 0.0, 5.0)

    def __post_init__(self) -> None:
        if self.shape not in _SHAPES:
            raise ConfigError(f"profile.shape must be one of {', '.join(_SHAPES)}, got {self.shape!r}")
        check_ranges(self, prefix="profile.")

    def fraction(self, t_since_onset_s: np.ndarray | float) -> np.ndarray:
        """Carried fraction of the box's weight ``t_since_onset_s`` after the load starts, in [0, 1]."""
        u = np.clip(np.asarray(t_since_onset_s, dtype=float) / self.transient_s, 0.0, 1.0)
        if self.shape == "smoothstep":
            return u * u * (3.0 - 2.0 * u)
        if self.shape == "linear":
            return u
        return (1.0 - np.exp(-_EXP_RATE * u)) / (1.0 - math.exp(-_EXP_RATE))

    def box_force_n(self, mass_kg: float, *, ts_s: float = 0.01, t_carry_s: float = 10.0,
                    n_samples: int | None = None, gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
        """The box's force on the drone sampled from the grasp command (the output disturbance).

        Parameters
        ----------
        mass_kg : float
            Box mass, kg (>= 0).
        ts_s : float, default 0.01
            Sample period, s (> 0).
        t_carry_s : float, default 10.0
            Grasp command to release command, s (> 0).
        n_samples : int, optional
            Length; default covers the grasp to the end of the release transient.
        gravity_m_s2 : float, default 9.81
            g, m/s^2.

        Returns
        -------
        numpy.ndarray
            ``(n_samples,)`` N, z up. After the release the load falls off from the fraction
            reached, so a release within the grasp transient is continuous.
        """
        for name, v in (("ts_s", ts_s), ("t_carry_s", t_carry_s), ("gravity_m_s2", gravity_m_s2)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        if not (math.isfinite(mass_kg) and mass_kg >= 0):
            raise ValueError(f"mass_kg must be a finite number >= 0, got {mass_kg}")
        if n_samples is None:
            n_samples = int(round((t_carry_s + self.release_delay_s + self.transient_s) / ts_s))
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        t = np.arange(n_samples) * ts_s
        release_at = t_carry_s + self.release_delay_s
        held = float(self.fraction(release_at - self.onset_delay_s))
        frac = np.where(t < release_at, self.fraction(t - self.onset_delay_s),
                        held * (1.0 - self.fraction(t - release_at)))
        return -mass_kg * gravity_m_s2 * frac
