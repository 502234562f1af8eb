"""Vertical-axis incremental nonlinear dynamic inversion (INDI, Smeur, Chu and de Croon, 2016).

INDI replaces the model of the forces on the vehicle by the measured acceleration: with the
desired vertical acceleration ``a_des = u_bar/m - g`` of the baseline loop, the command is the
increment on the force applied, ::

    u1 = u_f + m (a_des - a_f)

where ``a_f`` is the measured vertical acceleration and ``u_f`` the vertical force applied, both
through the SAME low pass ``H`` (synchronised filters: the increment compares signals of the same
delay). ``u_f`` also passes through a first-order model of the motors (``motor_time_constant_s``),
so it is the force the vehicle produced, not the one commanded. Written as a compensator::

    d_hat = m a_f - (u_f - m g),   u1 = u_bar - d_hat

which is a DOB on the measured acceleration whose Q is ``H`` (type 1) times the actuator model.

Timing: ``H`` is a critically damped second-order low pass (two first-order sections at
``filter_cutoff_hz``) and the actuator model a first-order lag, each discretised exactly for the
measured sample interval (``x += (1 - exp(-dt/tau)) (u - x)``), so lost or jittered samples change
only the step size, never the filter's time scale. Without an acceleration in the telemetry the
velocity difference over the measured interval is used.

Tuning: the cut-off is the largest one whose measured hover thrust noise stays within 2 % of the
hover thrust on the stub's calibrated noise (see :mod:`bench.bench_baselines`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavkit.config import check_ranges, param

from companion.control.baseline import BaselineParams
from companion.control.compensators import CompensatorOutput, StepInput

__all__ = ["IndiParams", "IndiCompensator"]


@dataclass(frozen=True)
class IndiParams:
    """Parameters of the vertical INDI.

    Attributes
    ----------
    filter_cutoff_hz : float
        Corner of each of the two first-order sections of ``H``. Default 20.0, range (0, 50], Hz.
    d_hat_limit_n : float
        Clamp of ``|d_hat|``. Default 12.0, range (0, 100], N.
    """

    filter_cutoff_hz: float = param(20.0, unit="Hz", lo=0.0, hi=50.0, lo_open=True)
    d_hat_limit_n: float = param(12.0, unit="N", lo=0.0, hi=100.0, lo_open=True)

    def __post_init__(self) -> None:
        check_ranges(self)


class IndiCompensator:
    """``indi``: see the module docstring.

    Parameters
    ----------
    params : IndiParams, optional
    mass_kg, gravity_m_s2 : float
        Nominal vehicle.
    motor_time_constant_s : float
        Actuator model (0: none), s.
    hover_thrust_norm : float
        Nominal hover thrust (INDI does not change the thrust model).
    """

    name = "indi"

    def __init__(self, params: IndiParams | None = None, *, mass_kg: float = 1.2, gravity_m_s2: float = 9.81,
                 motor_time_constant_s: float = 0.03, hover_thrust_norm: float = 0.5) -> None:
        self.params = params if params is not None else IndiParams()
        self.mass_kg = float(mass_kg)
        self.weight_n = self.mass_kg * gravity_m_s2
        self.motor_time_constant_s = float(motor_time_constant_s)
        self._hover = float(hover_thrust_norm)
        self._tau_f = 1.0 / (2.0 * math.pi * self.params.filter_cutoff_hz)
        self.reset()

    def reset(self) -> None:
        """Filters to steady hover."""
        self._u_motor = self.weight_n
        self._u = [self.weight_n, self.weight_n]
        self._a = [0.0, 0.0]
        self._prev_vz = 0.0
        self._was_active = False
        self.d_hat_n = 0.0

    def update(self, inp: StepInput) -> CompensatorOutput:
        """One sample: filter the acceleration and the applied force with the measured interval."""
        dt = inp.dt_s
        if math.isfinite(inp.az_m_s2):
            acc = inp.az_m_s2
        else:
            acc = (inp.vz_m_s - self._prev_vz) / dt if not inp.first and dt > 0.0 else 0.0
        self._prev_vz = inp.vz_m_s
        if inp.first:
            self.reset()
        else:
            tm = self.motor_time_constant_s
            self._u_motor += (1.0 - math.exp(-dt / tm) if tm > 0.0 else 1.0) * (inp.u_applied_n - self._u_motor)
            k = 1.0 - math.exp(-dt / self._tau_f)
            self._u[0] += k * (self._u_motor - self._u[0])
            self._u[1] += k * (self._u[0] - self._u[1])
            self._a[0] += k * (acc - self._a[0])
            self._a[1] += k * (self._a[0] - self._a[1])
        lim = self.params.d_hat_limit_n
        d = self.mass_kg * self._a[1] - (self._u[1] - self.weight_n)
        self.d_hat_n = min(max(d, -lim), lim)
        used = self.d_hat_n if inp.active else 0.0
        return CompensatorOutput(used, used, self._hover)

    def baseline_params(self, base: BaselineParams) -> BaselineParams:
        """Unchanged (the paper's gains give ``a_des``)."""
        return base
