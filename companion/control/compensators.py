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

from mavkit.config import check_ranges, param

from companion.control.baseline import BaselineParams
from companion.control.dob import ConventionalDob, DobParams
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
        n = int(math.floor((t_s - self.t_core_s) / self.ts_s + 0.5))
        if n > self.max_ticks:
            self.t_core_s = float(t_s)
            return -1
        if n > 0:
            self.t_core_s += n * self.ts_s
        return max(n, 0)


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
                 dob: ConventionalDob | None = None) -> None:
        self.dob = dob if dob is not None else ConventionalDob(params, mass_kg=mass_kg, sample_time_s=sample_time_s,
                                                               gravity_m_s2=gravity_m_s2)
        self._input = self.dob.params.plant_input
        # Without an acceleration in the telemetry the acceleration DOB would differentiate the
        # velocity at its own (wider) bandwidth: fly the paper's height DOB (DobParams defaults) then.
        self._fallback: ConventionalDob | None = None
        if self._input == "acceleration":
            d = self.dob
            self._fallback = ConventionalDob(DobParams(), mass_kg=d.mass_kg, sample_time_s=d.sample_time_s,
                                             gravity_m_s2=d.gravity_m_s2)
        self._primary = self.dob
        self._hover = float(hover_thrust_norm)
        self.clock = FixedRateClock(self.dob.sample_time_s, max(max_bridge_s, self.dob.sample_time_s))
        self.reset()

    def reset(self) -> None:
        """Forget all history (the next sample re-initialises the DOB in hover)."""
        self._started = False
        self._was_active = False
        self._prev_meas = 0.0
        self._prev_vz = 0.0
        self._raw_n = 0.0
        self.bridged_ticks = 0
        self.held_steps = 0

    def measurement(self, inp: StepInput) -> float:
        """The signal the plant inverse acts on (acceleration from velocity differences when the
        telemetry carries none)."""
        if self._input == "height":
            return inp.z_m
        if self._input == "velocity":
            return inp.vz_m_s
        if math.isfinite(inp.az_m_s2):
            return inp.az_m_s2
        return (inp.vz_m_s - self._prev_vz) / inp.dt_s if self._started and inp.dt_s > 0.0 else 0.0

    def update(self, inp: StepInput) -> CompensatorOutput:
        """Advance the core to the sample's time, bridging missing ticks (see *Timing*)."""
        if not self._started and self._fallback is not None:
            no_accel = not math.isfinite(inp.az_m_s2)
            self.dob = self._fallback if no_accel else self._primary
            self._input = "height" if no_accel else "acceleration"
        meas = self.measurement(inp)
        dob = self.dob
        if not self._started:
            dob.reset(meas if self._input == "height" else 0.0, 0.0)
            self.clock.reset(inp.time_s)
            self._started = True
            n = 1
        else:
            n = self.clock.advance(inp.time_s)
        # Place the measurement on the core's tick (jitter): first-order correction with its rate.
        rate = inp.vz_m_s if self._input == "height" else inp.az_m_s2 if self._input == "velocity" else 0.0
        if n > 0 and math.isfinite(rate):
            meas += rate * (self.clock.t_core_s - inp.time_s)
        if n <= 0:
            self.held_steps += 1
        else:
            prev = self._prev_meas
            # Bridge lost samples, force held: the height by cubic Hermite interpolation with the
            # velocities at both ends (a linear one would put a*dt^2/8 into the double difference),
            # other inputs linearly.
            span = n * self.clock.ts_s
            v0, v1 = (self._prev_vz, inp.vz_m_s) if self._input == "height" else (math.nan, math.nan)
            for i in range(1, n):
                s_ = i / n
                if math.isfinite(v0):
                    h00, h10 = 2 * s_**3 - 3 * s_**2 + 1, s_**3 - 2 * s_**2 + s_
                    h01, h11 = -2 * s_**3 + 3 * s_**2, s_**3 - s_**2
                    m_ = h00 * prev + h10 * span * v0 + h01 * meas + h11 * span * v1
                else:
                    m_ = prev + (meas - prev) * s_
                dob.update(m_, inp.u_applied_n)
            self.bridged_ticks += n - 1
            self._raw_n = dob.update(meas, inp.u_applied_n)
        if inp.active and not self._was_active:  # switched into the loop: bumpless, from zero
            dob.align_estimate(0.0)
            self._raw_n = dob.last_d_hat_n
        self._was_active = inp.active
        self._prev_meas = meas
        self._prev_vz = inp.vz_m_s
        if n < 0:  # re-anchored after a long gap: restart the filters at this sample, keep the estimate
            # (the height ramping at the measured climb rate, or the climb rate steady: the restart
            # is bumpless while the vehicle moves; restarting at rest kicked the estimate 3 N)
            if self._input == "height":
                dob.reset(meas, self._raw_n, rate_per_s=inp.vz_m_s if math.isfinite(inp.vz_m_s) else 0.0)
            else:
                dob.reset(meas if self._input == "velocity" else 0.0, self._raw_n)
        d_hat = self._raw_n if inp.active else 0.0
        return CompensatorOutput(d_hat, d_hat, self._hover)

    @property
    def raw_estimate_n(self) -> float:
        """The DOB's own estimate (also while out of the loop), N."""
        return self._raw_n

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
        if on_ground:
            if enabled and height_below_ref_m > p.margin_m and vz_m_s <= p.still_speed_m_s:
                self.force_n = min(self.force_n + p.ramp_n_s * dt_s, p.max_fraction * self.weight_n)
        elif self.force_n:
            self.force_n *= math.exp(-dt_s / p.fade_s)
            if self.force_n < 1e-6 * self.weight_n:
                self.force_n = 0.0
        return self.force_n
