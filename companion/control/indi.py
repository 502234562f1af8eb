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

Timing: ``H`` is a second-order Butterworth low pass (``s^2 + 2 zeta wc s + wc^2``, ``zeta =
1/sqrt(2)``, ``wc = 2 pi filter_cutoff_hz``), as real INDI implementations filter a vibrating
accelerometer, and the actuator model a first-order lag; each is discretised exactly (zero-order
hold, closed-form matrix exponential) for the measured sample interval, so lost or jittered
samples change only the step size, never the filters' time scale. The SAME ``H`` (same cut-off,
same discretisation, same step) filters the acceleration and the force after the motor model, so
the two stay synchronised. Without an acceleration in the telemetry the velocity difference over
the measured interval is used.

Tuning (``python -m bench.bench_baselines --select``): the cut-off is the widest (0.5 Hz steps)
whose steady no-box hover thrust noise stays <= 2 % of hover on every one of seeds 1-5 with the
stub's calibrated sensor noise (vibration: 5.2 m/s^2, 23 ms, docs/noise_calibration.md).
Measured with the default ``accel_source = "velocity"``: 14 Hz, 1.69/1.99/1.47/1.85/1.71 % on
seeds 1-5, box-induced peak 104 mm (0.5 kg box, seed 1; 15 Hz would reach 2.06 % on seed 2). On
the IMU's acceleration (``"imu"``) no cut-off works: 7.8-21 % already at 1 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from mavkit.config import check_ranges, param

from companion.control.baseline import BaselineParams
from companion.control.compensators import CompensatorOutput, StepInput

__all__ = ["IndiParams", "IndiCompensator"]

_ZETA = 1.0 / math.sqrt(2.0)  # Butterworth damping of H


@dataclass(frozen=True)
class IndiParams:
    """Parameters of the vertical INDI.

    Attributes
    ----------
    filter_cutoff_hz : float
        Cut-off of the second-order Butterworth ``H``. Default 14.0 (tuned: see the module
        docstring), range (0, 50], Hz.
    d_hat_limit_n : float
        Clamp of ``|d_hat|``. Default 12.0, range (0, 100], N.
    accel_source : {"velocity", "imu"}
        Where ``a`` comes from: ``"imu"`` the telemetry's measured acceleration (HIGHRES_IMU; the
        velocity difference when a sample has none), ``"velocity"`` always the difference of the
        measured vertical velocity over the measured interval. Default "velocity": on the stub's
        calibrated vibration (5.2 m/s^2, 23 ms) the IMU's noise below 1 Hz alone is ~2.5 (m/s^2)^2/Hz,
        so no usable cut-off keeps the thrust noise within 2 % (measured: 21 % at 1 Hz).
    """

    filter_cutoff_hz: float = param(14.0, unit="Hz", lo=0.0, hi=50.0, lo_open=True)
    d_hat_limit_n: float = param(12.0, unit="N", lo=0.0, hi=100.0, lo_open=True)
    accel_source: Literal["velocity", "imu"] = "velocity"

    def __post_init__(self) -> None:
        if self.accel_source not in ("velocity", "imu"):
            raise ValueError(f"accel_source must be 'velocity' or 'imu', got {self.accel_source!r}")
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
        self._use_imu = self.params.accel_source == "imu"
        self._wc = 2.0 * math.pi * self.params.filter_cutoff_hz
        self._step_dt = math.nan
        self._phi = (1.0, 0.0, 0.0, 1.0)
        self._gam = (0.0, 0.0)
        self.reset()

    def reset(self) -> None:
        """Filters to steady hover."""
        self._u_motor = self.weight_n
        self._u = [self.weight_n, 0.0]  # H's state [value, rate] on the applied force
        self._a = [0.0, 0.0]  # and on the acceleration
        self._prev_vz = 0.0
        self._was_active = False
        self.d_hat_n = 0.0

    def update(self, inp: StepInput) -> CompensatorOutput:
        """One sample: filter the acceleration and the applied force with the measured interval."""
        dt = inp.dt_s
        if self._use_imu and math.isfinite(inp.az_m_s2):
            acc = inp.az_m_s2
        else:
            acc = (inp.vz_m_s - self._prev_vz) / dt if not inp.first and dt > 0.0 else 0.0
        self._prev_vz = inp.vz_m_s
        if inp.first:
            self.reset()
        else:
            tm = self.motor_time_constant_s
            self._u_motor += (1.0 - math.exp(-dt / tm) if tm > 0.0 else 1.0) * (inp.u_applied_n - self._u_motor)
            if dt != self._step_dt:
                self._discretise(dt)
            self._u = self._filter_step(self._u, self._u_motor)
            self._a = self._filter_step(self._a, acc)
        lim = self.params.d_hat_limit_n
        d = self.mass_kg * self._a[0] - (self._u[0] - self.weight_n)
        self.d_hat_n = min(max(d, -lim), lim)
        used = self.d_hat_n if inp.active else 0.0
        return CompensatorOutput(used, used, self._hover)

    def _discretise(self, dt_s: float) -> None:
        """Exact ZOH step of ``H`` over ``dt_s``: ``x' = v, v' = wc^2 (u - x) - 2 zeta wc v``."""
        wc = self._wc
        sigma = wc * _ZETA
        wd = wc * math.sqrt(1.0 - _ZETA * _ZETA)
        e = math.exp(-sigma * dt_s)
        c, s = math.cos(wd * dt_s), math.sin(wd * dt_s)
        p11 = e * (c + sigma / wd * s)
        p12 = e * s / wd
        p21 = -wc * wc * e * s / wd
        p22 = e * (c - sigma / wd * s)
        self._phi = (p11, p12, p21, p22)
        self._gam = (1.0 - p11, -p21)
        self._step_dt = dt_s

    def _filter_step(self, x: list[float], u: float) -> list[float]:
        p11, p12, p21, p22 = self._phi
        g1, g2 = self._gam
        return [p11 * x[0] + p12 * x[1] + g1 * u, p21 * x[0] + p22 * x[1] + g2 * u]

    def filtered(self) -> tuple[float, float]:
        """``(a_f, u_f)``: the filtered acceleration (m/s^2) and applied force (N) of the last update."""
        return self._a[0], self._u[0]

    def baseline_params(self, base: BaselineParams) -> BaselineParams:
        """Unchanged (the paper's gains give ``a_des``)."""
        return base
