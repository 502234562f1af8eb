"""Disturbance compensators of the z loop as strategy objects, each with its own feed.

:class:`~companion.control.pipeline.ControlPipeline` builds one :class:`Compensator` from
``PipelineConfig.observer`` and calls it once per accepted telemetry sample with a
:class:`StepInput`; it never branches on the observer's name again. Live flight, log replay
(:mod:`companion.replay.estimate`) and the in-process simulation feed the same classes.

Every compensator returns a :class:`CompensatorOutput`: the force it takes off the baseline's
``u_bar`` (``u1 = u_bar - correction_n - d_f``), its disturbance estimate in the paper's sign (for
plots and metrics; a hanging box is negative) and the hover thrust the thrust model should use.

Implementations

``none``
    :class:`NoCompensator`.
``cdob``
    :class:`DobCompensator`: :class:`~companion.control.dob.ConventionalDob` (plant inverse from
    height, velocity or measured acceleration) on a fixed-rate core (see *Timing*).
``hte``
    :class:`Px4HoverThrustCompensator`: PX4's vertical velocity loop (MPC_Z_P, MPC_Z_VEL_P_ACC,
    MPC_Z_VEL_I_ACC) with the hover thrust of :class:`~companion.control.hte.HoverThrustEstimator`.
``indi``
    :class:`companion.control.indi.IndiCompensator`.

Timing (the choice for the DOB: a fixed-rate core fed by a resampler). The DOB's Q/D pair is a
discrete design at ``Ts`` whose properties (type-k rejection, Nyquist zeros, ``D G_zoh = Q``) are
exact only at that rate, so it keeps running at ``Ts`` on its own clock of vehicle time. Each
accepted sample advances that clock by ``n = round((t - t_core) / Ts)`` ticks (drift-free: the
clock moves in whole ticks, the residual carries over):

* ``n = 1``: the usual step, the measurement moved from the sample's time to the tick's with
  its rate (height by the velocity, velocity by the acceleration when measured), so timestamp
  jitter does not enter the plant inverse's differences;
* ``n > 1`` (lost samples): the ``n - 1`` missing ticks are bridged with the measurement
  interpolated between the last sample and this one (the height cubically, with the velocities) and the applied force held (the vehicle did
  hold the last setpoint over the gap), then the tick of this sample;
* ``n = 0`` (a sample early by jitter): the filters are not stepped, the last estimate is held.

A gap longer than ``max_bridge_s`` re-anchors the clock and holds the estimate (the pipeline
only passes gaps up to its own bound). Estimators that are continuous by construction (PX4's
HTE, the INDI filters) are stepped with the measured sample interval instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np

from mavkit.config import check_ranges, param
from mavkit.jit import kernel

from companion.control.baseline import BaselineParams
from companion.control.dob import ConventionalDob, DobParams, dob_update
from companion.control.hte import HoverThrustEstimator, HteParams

__all__ = ["StepInput", "CompensatorOutput", "Compensator", "NoCompensator", "DobCompensator",
           "Px4ZLoopParams", "Px4HoverThrustCompensator", "LiftoffAssistParams", "LiftoffAssist", "FixedRateClock"]

_NAN = float("nan")


class StepInput(NamedTuple):
    """What a compensator is fed at one accepted telemetry sample (paper frame, z up, SI).

    Attributes
    ----------
    time_s : float
        Vehicle time of the sample, s.
    dt_s : float
        Measured interval since the previous accepted sample, s (the nominal period at the first).
    z_m, vz_m_s : float
        Height and vertical velocity.
    az_m_s2 : float
        Measured vertical kinematic acceleration (NaN when the telemetry has none).
    speed_xy_m_s : float
        Horizontal speed.
    u_applied_n : float
        Vertical force applied since the previous sample per the nominal thrust model (N).
    thrust_up_norm : float
        Vertical component of the normalised thrust applied since the previous sample.
    e_z_m, e_vz_m_s : float
        Baseline tracking errors ``r - x``.
    active : bool
        Whether the compensator acts on the loop this step (airborne and enabled).
    first : bool
        First sample after a reset.
    """

    time_s: float
    dt_s: float
    z_m: float
    vz_m_s: float
    az_m_s2: float
    speed_xy_m_s: float
    u_applied_n: float
    thrust_up_norm: float
    e_z_m: float
    e_vz_m_s: float
    active: bool
    first: bool


class CompensatorOutput(NamedTuple):
    """One compensator step.

    Attributes
    ----------
    correction_n : float
        Force taken off ``u_bar`` (N): ``u1 = u_bar - correction_n - d_f``.
    d_hat_n : float
        Disturbance estimate, paper sign (N, z up; a hanging box is negative).
    hover_thrust_norm : float
        Hover thrust the thrust model uses this step.
    """

    correction_n: float
    d_hat_n: float
    hover_thrust_norm: float


class Compensator(Protocol):
    """A z-axis disturbance compensator (see the module docstring)."""

    name: str

    def reset(self) -> None:
        """Forget all history."""

    def update(self, inp: StepInput) -> CompensatorOutput:
        """One accepted sample."""

    def baseline_params(self, base: BaselineParams) -> BaselineParams:
        """The z-loop gains this compensator flies with (most keep ``base``)."""


class NoCompensator:
    """``none``: no compensation, the nominal hover thrust."""

    name = "none"

    def __init__(self, hover_thrust_norm: float) -> None:
        self._hover = float(hover_thrust_norm)

    def reset(self) -> None:
        """Nothing to forget."""

    def update(self, inp: StepInput) -> CompensatorOutput:
        """Zero correction."""
        return CompensatorOutput(0.0, 0.0, self._hover)

    def baseline_params(self, base: BaselineParams) -> BaselineParams:
        """Unchanged."""
        return base


def _clock_ticks_math(t_core_s, ts_s, max_ticks, t_s):
    """``(ticks, new core time)`` of :meth:`FixedRateClock.advance`: ticks -1 re-anchors at ``t_s``."""
    n = int(math.floor((t_s - t_core_s) / ts_s + 0.5))
    if n > max_ticks:
        return -1, t_s
    if n > 0:
        return n, t_core_s + n * ts_s
    return 0, t_core_s


#: The same clock compiled for :func:`_dob_compensator_step`.
_clock_ticks_kernel = kernel(_clock_ticks_math)


class FixedRateClock:
    """Whole ticks of period ``ts_s`` of vehicle time (the DOB's core clock, see *Timing*).

    Parameters
    ----------
    ts_s : float
        Tick period, s (> 0).
    max_bridge_s : float
        Longest gap bridged tick by tick, s; a longer one re-anchors the clock (0 ticks).
    """

    def __init__(self, ts_s: float, max_bridge_s: float) -> None:
        if not (ts_s > 0.0 and max_bridge_s >= ts_s):
            raise ValueError(f"need ts_s > 0 and max_bridge_s >= ts_s, got {ts_s}, {max_bridge_s}")
        self.ts_s = float(ts_s)
        self.max_ticks = int(round(max_bridge_s / ts_s))
        self.t_core_s = _NAN

    def reset(self, t_s: float) -> None:
        """Anchor the clock at ``t_s``."""
        self.t_core_s = float(t_s)

    def advance(self, t_s: float) -> int:
        """Ticks from the core time to ``t_s`` (rounded); moves the core time by that many.
        Returns -1 (and re-anchors at ``t_s``) for a gap beyond ``max_bridge_s``."""
        n, self.t_core_s = _clock_ticks_math(self.t_core_s, self.ts_s, self.max_ticks, float(t_s))
        return n


# The compensator's state in the array its compiled step works on (DobCompensator._c).
_C_T_CORE, _C_PREV_MEAS, _C_PREV_VZ, _C_RAW, _C_WAS_ACTIVE, _C_BRIDGED, _C_HELD, _N_C = range(8)
# Plant inputs, as the compiled step knows them.
_IN_HEIGHT, _IN_VELOCITY, _IN_ACCELERATION = 0, 1, 2
_INPUT_CODE = {"height": _IN_HEIGHT, "velocity": _IN_VELOCITY, "acceleration": _IN_ACCELERATION}
# What the compiled step leaves to Python (bit flags), or the bad input it refused.
_ALIGN, _RESTART, _BAD_INPUT = 1, 2, 4


@kernel
def _dob_compensator_step(c, aq, bq, cq, ad, bd, cd, dd, xq, xd, work, out, weight_n, lo, hi, input_code, ts_s,
                          max_ticks, first, t_s, dt_s, z_m, vz_m_s, az_m_s2, u_applied_n,
                          active):  # pragma: no cover - compiled
    """One accepted sample of :class:`DobCompensator` (see *Timing*), the DOB's filters included.

    Returns bit flags of what is left to do in Python: ``_ALIGN`` (switched into the loop: the
    estimate is aligned to zero) and ``_RESTART`` (re-anchored after a long gap: the filters
    restart at this sample); ``_BAD_INPUT`` when a filter input is not finite (nothing changed).
    """
    # The signal the plant inverse acts on (acceleration from velocity differences without a measured one).
    if input_code == _IN_HEIGHT:
        meas = z_m
    elif input_code == _IN_VELOCITY:
        meas = vz_m_s
    elif math.isfinite(az_m_s2):
        meas = az_m_s2
    else:
        meas = (vz_m_s - c[_C_PREV_VZ]) / dt_s if not first and dt_s > 0.0 else 0.0
    if not (math.isfinite(meas) and math.isfinite(u_applied_n)):
        return _BAD_INPUT
    if first:
        n = 1
    else:
        n, c[_C_T_CORE] = _clock_ticks_kernel(c[_C_T_CORE], ts_s, max_ticks, t_s)
    # Place the measurement on the core's tick (jitter): first-order correction with its rate.
    rate = vz_m_s if input_code == _IN_HEIGHT else az_m_s2 if input_code == _IN_VELOCITY else 0.0
    if n > 0 and math.isfinite(rate):
        meas += rate * (c[_C_T_CORE] - t_s)
    u_dev = u_applied_n - weight_n
    if n <= 0:
        c[_C_HELD] += 1.0
    else:
        prev = c[_C_PREV_MEAS]
        # Bridge lost samples, force held: the height by cubic Hermite interpolation with the
        # velocities at both ends (a linear one would put a*dt^2/8 into the double difference),
        # other inputs linearly.
        span = n * ts_s
        v0, v1 = (c[_C_PREV_VZ], vz_m_s) if input_code == _IN_HEIGHT else (math.nan, math.nan)
        for i in range(1, n):
            s_ = i / n
            if math.isfinite(v0):
                h00, h10 = 2 * s_**3 - 3 * s_**2 + 1, s_**3 - 2 * s_**2 + s_
                h01, h11 = -2 * s_**3 + 3 * s_**2, s_**3 - s_**2
                m_ = h00 * prev + h10 * span * v0 + h01 * meas + h11 * span * v1
            else:
                m_ = prev + (meas - prev) * s_
            dob_update(aq, bq, cq, ad, bd, cd, dd, xq, xd, work, m_, u_dev, lo, hi, out)
        c[_C_BRIDGED] += n - 1
        c[_C_RAW] = dob_update(aq, bq, cq, ad, bd, cd, dd, xq, xd, work, meas, u_dev, lo, hi, out)
    flags = 0
    if active and c[_C_WAS_ACTIVE] == 0.0:  # switched into the loop: bumpless, from zero
        flags |= _ALIGN
    c[_C_WAS_ACTIVE] = 1.0 if active else 0.0
    c[_C_PREV_MEAS] = meas
    c[_C_PREV_VZ] = vz_m_s
    if n < 0:
        flags |= _RESTART
    return flags


class DobCompensator:
    """``cdob``: the conventional DOB on a fixed-rate core (see *Timing*).

    Parameters
    ----------
    params : DobParams
        Q and plant input.
    mass_kg, gravity_m_s2 : float
        Nominal vehicle.
    sample_time_s : float
        The core's period ``Ts``, s.
    hover_thrust_norm : float
        Nominal hover thrust (the DOB does not change the thrust model).
    max_bridge_s : float
        Longest gap bridged by interpolation, s. Default 0.5.
    dob : ConventionalDob, optional
        Use this DOB instance (log replay passes the one it built).
    """

    name = "cdob"

    def __init__(self, params: DobParams | None = None, *, mass_kg: float = 1.2, gravity_m_s2: float = 9.81,
                 sample_time_s: float = 0.01, hover_thrust_norm: float = 0.5, max_bridge_s: float = 0.5,
                 dob: ConventionalDob | None = None, warm: bool = True) -> None:
        self.dob = dob if dob is not None else ConventionalDob(params, mass_kg=mass_kg, sample_time_s=sample_time_s,
                                                               gravity_m_s2=gravity_m_s2, warm=warm)
        self._input = self.dob.params.plant_input
        # Without an acceleration in the telemetry the acceleration DOB would differentiate the
        # velocity at its own (wider) bandwidth: fly the paper's height DOB (DobParams defaults) then.
        self._fallback: ConventionalDob | None = None
        if self._input == "acceleration":
            d = self.dob
            self._fallback = ConventionalDob(DobParams(), mass_kg=d.mass_kg, sample_time_s=d.sample_time_s,
                                             gravity_m_s2=d.gravity_m_s2, warm=warm)
        self._primary = self.dob
        self._hover = float(hover_thrust_norm)
        self._ts_s = self.dob.sample_time_s
        self._max_ticks = int(round(max(max_bridge_s, self._ts_s) / self._ts_s))
        self._c = np.zeros(_N_C)
        self._code = _INPUT_CODE[self._input]
        # Compile (or load from numba's cache) the step now, not on the flight's first sample
        # (``warm=False``: on it; see ControlPipeline).
        if warm:
            _dob_compensator_step(*(a.copy() if isinstance(a, np.ndarray) else a for a in self.kernel_args()), True,
                                  0.0, self._ts_s, 0.0, 0.0, 0.0, self.dob.weight_n, False)
        self.reset()

    def reset(self) -> None:
        """Forget all history (the next sample re-initialises the DOB in hover)."""
        self._started = False
        self._c[:] = 0.0

    @property
    def started(self) -> bool:
        """A sample has been stepped since the last reset (the compiled step may run it alone)."""
        return self._started

    @property
    def hover_thrust_norm(self) -> float:
        """The hover thrust the thrust model uses with this compensator (the nominal one)."""
        return self._hover

    @property
    def bridged_ticks(self) -> int:
        """Core ticks bridged over lost samples since the last reset."""
        return int(self._c[_C_BRIDGED])

    @property
    def held_steps(self) -> int:
        """Samples that fell on no new core tick (early by jitter) since the last reset."""
        return int(self._c[_C_HELD])

    def update(self, inp: StepInput) -> CompensatorOutput:
        """Advance the core to the sample's time, bridging missing ticks (see *Timing*)."""
        d_hat = self.step(inp.time_s, inp.dt_s, inp.z_m, inp.vz_m_s, inp.az_m_s2, inp.u_applied_n, inp.active)
        return CompensatorOutput(d_hat, d_hat, self._hover)

    def step(self, time_s: float, dt_s: float, z_m: float, vz_m_s: float, az_m_s2: float, u_applied_n: float,
             active: bool) -> float:
        """:meth:`update` on the fields it reads; returns the correction (the estimate while active, else 0).

        Raises
        ------
        ValueError
            On a non-finite filter input (the state is left untouched).
        """
        first = self.begin(time_s, z_m, az_m_s2, u_applied_n)
        flags = _dob_compensator_step(*self.kernel_args(), first, float(time_s), float(dt_s), float(z_m),
                                      float(vz_m_s), float(az_m_s2), float(u_applied_n), bool(active))
        self.end(flags, vz_m_s)
        return float(self._c[_C_RAW]) if active else 0.0

    def begin(self, time_s: float, z_m: float, az_m_s2: float, u_applied_n: float) -> bool:
        """Before the compiled step of a sample: on the first one after a reset, pick the DOB
        (the fallback without a measured acceleration) and start it in hover. Returns whether
        this is that first sample (the compiled step's ``first``)."""
        if self._started:
            return False
        if self._fallback is not None:
            no_accel = not math.isfinite(az_m_s2)
            self.dob = self._fallback if no_accel else self._primary
            self._input = "height" if no_accel else "acceleration"
        self._code = _INPUT_CODE[self._input]
        if not (math.isfinite(z_m) and math.isfinite(u_applied_n)):
            raise ValueError(f"DOB update needs finite inputs, got z_m={z_m}, u_applied_n={u_applied_n}")
        self.dob.reset(z_m if self._input == "height" else 0.0, 0.0)
        self._c[_C_T_CORE] = float(time_s)
        return True

    def kernel_args(self) -> tuple:
        """The compensator's part of the compiled step's arguments, before ``first`` (the state
        arrays of this sample; see :meth:`begin`)."""
        d = self.dob
        return (self._c, *d.kernel_args(), d.out, d.weight_n, d.params.d_hat_min_n, d.params.d_hat_max_n, self._code,
                self._ts_s, self._max_ticks)

    def end(self, flags: int, vz_m_s: float) -> None:
        """After the compiled step: what it left to Python (its flags), and the sample counted as
        started.

        Raises
        ------
        ValueError
            If the step refused a non-finite filter input.
        """
        if flags:
            self._finish(flags, vz_m_s)
        self._started = True

    def _finish(self, flags: int, vz_m_s: float) -> None:
        """The rare parts of a step the compiled step leaves to Python (see its flags)."""
        dob, c = self.dob, self._c
        if flags & _BAD_INPUT:
            raise ValueError("DOB update needs finite inputs (a non-finite measurement or applied force)")
        if flags & _ALIGN:
            dob.align_estimate(0.0)
            c[_C_RAW] = dob.last_d_hat_n
        if flags & _RESTART:  # re-anchored after a long gap: restart the filters at this sample, keep the estimate
            # (the height ramping at the measured climb rate, or the climb rate steady: the restart
            # is bumpless while the vehicle moves; restarting at rest kicked the estimate 3 N)
            meas, raw = float(c[_C_PREV_MEAS]), float(c[_C_RAW])
            if self._input == "height":
                dob.reset(meas, raw, rate_per_s=vz_m_s if math.isfinite(vz_m_s) else 0.0)
            else:
                dob.reset(meas if self._input == "velocity" else 0.0, raw)

    @property
    def raw_estimate_n(self) -> float:
        """The DOB's own estimate (also while out of the loop), N."""
        return float(self._c[_C_RAW])

    def baseline_params(self, base: BaselineParams) -> BaselineParams:
        """Unchanged (the paper's gains)."""
        return base


@dataclass(frozen=True)
class Px4ZLoopParams:
    """PX4's vertical position/velocity loop as ``hte`` flies it (PX4 defaults).

    ``acc_sp = MPC_Z_VEL_P_ACC (MPC_Z_P e_z + e_vz) + MPC_Z_VEL_I_ACC * integral(MPC_Z_P e_z + e_vz)``:
    kp_z = MPC_Z_P MPC_Z_VEL_P_ACC, kd_z = MPC_Z_VEL_P_ACC for the baseline, the integrator here.

    Attributes
    ----------
    px4_z_loop : bool
        Fly PX4's gains and integrator (default True). False: the paper's gains and the estimator
        alone (a 0.5 kg box then reaches the floor, like no compensation).
    mpc_z_p_1_s, mpc_z_vel_p_acc_1_s, mpc_z_vel_i_acc_1_s2 : float
        MPC_Z_P (default 1.0, range [0, 10], 1/s), MPC_Z_VEL_P_ACC (4.0, [0, 20], 1/s),
        MPC_Z_VEL_I_ACC (2.0, [0, 20], 1/s^2).
    vel_i_limit_n : float
        Clamp of the integrator's force. Default 6.0 (about half the hover thrust), range [0, 100], N.
    accel_lpf_hz : float
        Low pass on the velocity-difference acceleration fed to the HTE (live and replay).
        Default 5.0, range [0.01, 50], Hz.
    """

    px4_z_loop: bool = param(True, unit="")
    mpc_z_p_1_s: float = param(1.0, unit="1/s", lo=0.0, hi=10.0)
    mpc_z_vel_p_acc_1_s: float = param(4.0, unit="1/s", lo=0.0, hi=20.0)
    mpc_z_vel_i_acc_1_s2: float = param(2.0, unit="1/s^2", lo=0.0, hi=20.0)
    vel_i_limit_n: float = param(6.0, unit="N", lo=0.0, hi=100.0)
    accel_lpf_hz: float = param(5.0, unit="Hz", lo=0.01, hi=50.0)

    def __post_init__(self) -> None:
        check_ranges(self)


class Px4HoverThrustCompensator:
    """``hte``: PX4's vertical velocity loop plus its hover-thrust estimator.

    The HTE is fed, per sample and with the measured interval, the vertical normalised thrust
    applied since the previous sample and the vertical acceleration (measured when the telemetry
    has it, else velocity differences through a first-order low pass at ``accel_lpf_hz``,
    discretised with the measured interval). Its valid estimate replaces the thrust model's hover
    thrust. The equivalent estimate in the paper's sign is ``m g (1 - hover / hover_nominal)``
    minus the integrator's force.
    """

    name = "hte"

    def __init__(self, hte: HteParams | None = None, z_loop: Px4ZLoopParams | None = None, *,
                 mass_kg: float = 1.2, gravity_m_s2: float = 9.81, hover_thrust_norm: float = 0.5) -> None:
        self.z_loop = z_loop if z_loop is not None else Px4ZLoopParams()
        self.hte = HoverThrustEstimator(hte, hover_thrust_norm=hover_thrust_norm)
        self.mass_kg = float(mass_kg)
        self.weight_n = mass_kg * gravity_m_s2
        self.hover_nominal_norm = float(hover_thrust_norm)
        self.reset()

    def reset(self) -> None:
        """Estimator back to MPC_THR_HOVER, integrator and filters to zero."""
        self.hte.reset()
        self._hover = self.hover_nominal_norm
        self._integral_n = 0.0
        self._acc_lpf = 0.0
        self._prev_vz = 0.0

    def accel_up(self, inp: StepInput) -> float:
        """The vertical acceleration fed to the HTE (see the class docstring)."""
        if math.isfinite(inp.az_m_s2):
            self._acc_lpf = inp.az_m_s2
        elif not inp.first and inp.dt_s > 0.0:
            a_raw = (inp.vz_m_s - self._prev_vz) / inp.dt_s
            self._acc_lpf += (1.0 - math.exp(-2.0 * math.pi * self.z_loop.accel_lpf_hz * inp.dt_s)) * (a_raw - self._acc_lpf)
        self._prev_vz = inp.vz_m_s
        return self._acc_lpf

    def update(self, inp: StepInput) -> CompensatorOutput:
        """One sample (see the class docstring)."""
        acc = self.accel_up(inp)
        zl = self.z_loop
        if inp.active:
            self.hte.update(inp.dt_s, inp.thrust_up_norm, acc, vel_up_m_s=inp.vz_m_s, speed_xy_m_s=inp.speed_xy_m_s)
            if self.hte.valid:
                self._hover = self.hte.hover_thrust_norm
            if zl.px4_z_loop and zl.mpc_z_vel_i_acc_1_s2 > 0.0:
                e_v_sp = zl.mpc_z_p_1_s * inp.e_z_m + inp.e_vz_m_s
                lim = zl.vel_i_limit_n
                self._integral_n = min(max(self._integral_n + self.mass_kg * zl.mpc_z_vel_i_acc_1_s2 * e_v_sp * inp.dt_s,
                                           -lim), lim)
        d_hat = self.weight_n * (1.0 - self._hover / self.hover_nominal_norm) - self._integral_n
        return CompensatorOutput(-self._integral_n, d_hat, self._hover)

    def baseline_params(self, base: BaselineParams) -> BaselineParams:
        """PX4's cascaded gains on z (when ``px4_z_loop``)."""
        zl = self.z_loop
        if not zl.px4_z_loop:
            return base
        from dataclasses import replace

        return replace(base, kp_z_1_s2=zl.mpc_z_p_1_s * zl.mpc_z_vel_p_acc_1_s, kd_z_1_s=zl.mpc_z_vel_p_acc_1_s)


@dataclass(frozen=True)
class LiftoffAssistParams:
    """The spool-up that lets a vehicle heavier than its model leave the ground.

    On the ground the compensators are held out of the loop (the contact force is no disturbance
    to cancel), so with the paper's soft gains ``u_bar`` alone cannot lift a vehicle more than
    ~8 % heavier than its model. While the vehicle is below the compensator's height, enabled,
    more than ``margin_m`` under its reference and not climbing faster than ``still_speed_m_s``,
    the assist grows at ``ramp_n_s`` up to ``max_fraction`` of the nominal weight; once the
    compensator is in the loop the value reached decays with ``fade_s`` while the compensator
    takes it over.

    Attributes
    ----------
    ramp_n_s : float
        Growth rate on the ground. Default 4.0, range [0, 50] (0 disables), N/s.
    margin_m : float
        How far the reference must be above the height. Default 0.15, m.
    max_fraction : float
        Cap, as a fraction of the nominal weight. Default 0.5.
    still_speed_m_s : float
        Climb speed below which it grows. Default 0.05, m/s.
    fade_s : float
        Decay time constant once airborne. Default 1.0, s.
    """

    ramp_n_s: float = param(4.0, unit="N/s", lo=0.0, hi=50.0)
    margin_m: float = param(0.15, unit="m", lo=0.0, hi=10.0)
    max_fraction: float = param(0.5, unit="", lo=0.0, hi=1.0)
    still_speed_m_s: float = param(0.05, unit="m/s", lo=0.0, hi=5.0)
    fade_s: float = param(1.0, unit="s", lo=0.01, hi=100.0)

    def __post_init__(self) -> None:
        check_ranges(self)


@dataclass
class LiftoffAssist:
    """State of the lift-off assist (see :class:`LiftoffAssistParams`)."""

    params: LiftoffAssistParams = field(default_factory=LiftoffAssistParams)
    weight_n: float = 11.772
    force_n: float = 0.0

    def reset(self) -> None:
        """No assist."""
        self.force_n = 0.0

    def update(self, dt_s: float, *, on_ground: bool, enabled: bool, height_below_ref_m: float, vz_m_s: float) -> float:
        """Advance by ``dt_s``; return the assist force (N, added to ``u1``)."""
        p = self.params
        self.force_n = liftoff_math(self.force_n, dt_s, on_ground, enabled, height_below_ref_m, vz_m_s, p.ramp_n_s,
                                    p.margin_m, p.max_fraction, p.still_speed_m_s, p.fade_s, self.weight_n)
        return self.force_n


def liftoff_math(force_n, dt_s, on_ground, enabled, height_below_ref_m, vz_m_s, ramp_n_s, margin_m, max_fraction,
                 still_speed_m_s, fade_s, weight_n):
    """The assist force after :meth:`LiftoffAssist.update` (its parameters as floats), N. Plain
    arithmetic, compiled as :data:`liftoff_kernel`."""
    if on_ground:
        if enabled and height_below_ref_m > margin_m and vz_m_s <= still_speed_m_s:
            cap = max_fraction * weight_n
            grown = force_n + ramp_n_s * dt_s
            force_n = grown if grown < cap else cap
    elif force_n:
        force_n *= math.exp(-dt_s / fade_s)
        if force_n < 1e-6 * weight_n:
            force_n = 0.0
    return force_n


#: :func:`liftoff_math` compiled for the control step's kernels.
liftoff_kernel = kernel(liftoff_math)
