"""Parameters of the SITL stub: airframe, attitude loop, payload, sensors, clock and PX4 personality.

Every parameter set is a frozen dataclass whose field names carry their unit. Each field's
docstring line gives its default, accepted range and unit; ``__post_init__`` enforces the range
(so a TOML file with a bad value fails with a message naming the field). Load a TOML file with
:func:`load_stub_params`; unknown keys are rejected by :mod:`mavkit.config`.

TOML layout (every key optional; absent keys keep their defaults)::

    com_of_loss_t_s = 1.0          # PX4 parameters live at the top level
    [airframe]
    mass_kg = 1.2
    [attitude_gains]
    k1 = 20.0
    [payload]
    mass_kg = 0.5
    [sensors]
    enabled = false                # the ``none`` preset: estimates equal the truth
    [sim]
    physics_rate_hz = 1000.0

Frames and conventions follow ``docs/interfaces.md``: NED world, FRD body, normalised thrust
``thrust_n = thrust_norm * max_total_thrust_n``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from typing import Literal

from mavkit.config import ConfigError, check_ranges, from_mapping, load_toml, param
from sitl_stub.pickup import LoadCellParams, PickupParams

__all__ = [
    "AirframeParams",
    "AttitudeGains",
    "PayloadParams",
    "SensorNoise",
    "SimParams",
    "WindParams",
    "PickupParams",
    "LoadCellParams",
    "StubParams",
    "ObLossAction",
    "load_stub_params",
    "DEFAULT_TOML_PATH",
]

#: A TOML file listing every key with its default value (a template for users).
DEFAULT_TOML_PATH = Path(__file__).with_name("default.toml")


def _check(name: str, value: float, lo: float, hi: float, *, lo_open: bool = False) -> None:
    ok = (lo < value if lo_open else lo <= value) and value <= hi and math.isfinite(value)
    if not ok:
        bracket = "(" if lo_open else "["
        raise ConfigError(f"{name} = {value!r} is outside {bracket}{lo}, {hi}]")


@dataclass(frozen=True)
class AirframeParams:
    """The quadrotor's rigid body, rotors and ground contact (plus layout, as in the paper).

    Rotors: 1 front, 2 left, 3 back, 4 right (the paper's numbering); rotors 1 and 3 turn one
    way, 2 and 4 the other.

    Attributes
    ----------
    mass_kg : float
        Vehicle mass. Default 1.2, range (0, 100], kg.
    inertia_kg_m2 : tuple of 3 float
        Principal moments of inertia (J_x, J_y, J_z) about the FRD axes. Default
        (0.0123, 0.0123, 0.0224), each in (0, 10], kg m^2.
    arm_length_m : float
        Distance d from each rotor to the centre of mass. Default 0.23, range (0, 5], m.
    max_thrust_per_rotor_n : float
        Thrust of one rotor at full command (k_F * omega_max^2). Default 5.886, range (0, 1000], N.
        With the default mass the hover thrust is 0.5 of the total 23.544 N.
    yaw_moment_per_thrust_m : float
        Rotor drag torque per newton of thrust, k_M / k_F. Default 0.016, range (0, 1], m.
    motor_time_constant_s : float
        First-order lag of every rotor's thrust. Default 0.03, range [0, 1], s (0: no lag).
    linear_drag_n_s_per_m : float
        Isotropic linear aerodynamic drag, force = -c v. Default 0.0, range [0, 100], N s/m.
    gravity_m_s2 : float
        Gravitational acceleration (NED +z). Default 9.81, range [0, 30], m/s^2.
    crash_speed_m_s : float
        A touchdown with a downward speed above this marks the vehicle crashed (sticky).
        Default 1.0, range (0, 100], m/s.
    """

    mass_kg: float = 1.2
    inertia_kg_m2: tuple[float, float, float] = (0.0123, 0.0123, 0.0224)
    arm_length_m: float = 0.23
    max_thrust_per_rotor_n: float = 5.886
    yaw_moment_per_thrust_m: float = 0.016
    motor_time_constant_s: float = 0.03
    linear_drag_n_s_per_m: float = 0.0
    gravity_m_s2: float = 9.81
    crash_speed_m_s: float = 1.0

    def __post_init__(self) -> None:
        _check("mass_kg", self.mass_kg, 0.0, 100.0, lo_open=True)
        if len(self.inertia_kg_m2) != 3:
            raise ConfigError("inertia_kg_m2 needs three values (J_x, J_y, J_z)")
        for i, j in enumerate(self.inertia_kg_m2):
            _check(f"inertia_kg_m2[{i}]", j, 0.0, 10.0, lo_open=True)
        _check("arm_length_m", self.arm_length_m, 0.0, 5.0, lo_open=True)
        _check("max_thrust_per_rotor_n", self.max_thrust_per_rotor_n, 0.0, 1000.0, lo_open=True)
        _check("yaw_moment_per_thrust_m", self.yaw_moment_per_thrust_m, 0.0, 1.0, lo_open=True)
        _check("motor_time_constant_s", self.motor_time_constant_s, 0.0, 1.0)
        _check("linear_drag_n_s_per_m", self.linear_drag_n_s_per_m, 0.0, 100.0)
        _check("gravity_m_s2", self.gravity_m_s2, 0.0, 30.0)
        _check("crash_speed_m_s", self.crash_speed_m_s, 0.0, 100.0, lo_open=True)

    @property
    def max_total_thrust_n(self) -> float:
        """Total thrust at thrust_norm = 1 (four rotors at full command), N."""
        return 4.0 * self.max_thrust_per_rotor_n

    @property
    def hover_thrust_norm(self) -> float:
        """Normalised thrust that balances the vehicle's own weight (0.5 by default)."""
        return self.mass_kg * self.gravity_m_s2 / self.max_total_thrust_n


@dataclass(frozen=True)
class AttitudeGains:
    """Gains of the paper's backstepping attitude laws u2..u4 (Sec. 4, eqs. for u_2, u_3, u_4).

    Per axis the closed loop (ignoring motor lag) is ``e'' + (k_a + k_b) e' + k_a k_b e = 0``,
    i.e. poles at ``-k_a`` and ``-k_b``. With the 30 ms motor lag the roll/pitch loop is
    ``k1 k2 / (tau s^3 + s^2 + (k1 + k2) s + k1 k2)``; the defaults (20, 20) give a -3 dB
    bandwidth of 21.6 rad/s, no resonant peak (|T| <= 1), no step overshoot, 90 % rise in
    0.14 s and 2 % settling in 0.31 s. Yaw is slower (rotor drag torque is small, so large yaw
    steps saturate), as on PX4: (6, 20) settles a 30 deg step in about 0.85 s.

    Attributes
    ----------
    k1, k2 : float
        Roll angle and roll-rate gains. Default 20.0 and 20.0, range (0, 1000], 1/s.
    k3, k4 : float
        Pitch angle and pitch-rate gains. Default 20.0 and 20.0, range (0, 1000], 1/s.
    k5, k6 : float
        Yaw angle and yaw-rate gains. Default 6.0 and 20.0, range (0, 1000], 1/s.
    max_roll_pitch_rate_rad_s : float
        Limit of the virtual roll and pitch rates (PX4 ``MC_ROLLRATE_MAX``). Default 3.84
        (220 deg/s), range (0, 50], rad/s.
    max_yaw_rate_rad_s : float
        Limit of the virtual yaw rate (PX4 ``MC_YAWRATE_MAX``). Default 1.047 (60 deg/s),
        range (0, 50], rad/s.
    """

    k1: float = 20.0
    k2: float = 20.0
    k3: float = 20.0
    k4: float = 20.0
    k5: float = 6.0
    k6: float = 20.0
    max_roll_pitch_rate_rad_s: float = 3.84
    max_yaw_rate_rad_s: float = 1.047

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3", "k4", "k5", "k6"):
            _check(name, getattr(self, name), 0.0, 1000.0, lo_open=True)
        _check("max_roll_pitch_rate_rad_s", self.max_roll_pitch_rate_rad_s, 0.0, 50.0, lo_open=True)
        _check("max_yaw_rate_rad_s", self.max_yaw_rate_rad_s, 0.0, 50.0, lo_open=True)


@dataclass(frozen=True)
class PayloadParams:
    """The box the gripper grasps (treated as an external force, as the paper does).

    See :mod:`sitl_stub.payload` for what each shape and delay does.

    Attributes
    ----------
    mass_kg : float
        Box mass used by ``grab()`` without an argument. Default 0.5, range [0, 50], kg.
    transient_s : float
        Time over which the box's weight builds up after a grab (and falls off after a
        release). Default 1.0, range (0, 60], s.
    mass_adds_inertia : bool
        If true, the attached fraction of the box's mass also adds to the vehicle's
        translational inertia (the force stays m_box g along NED +z). Default false (the
        paper's pure external-force model). Not used by the ``strap`` shape (its box has its own state).
    shape : {"smoothstep", "linear", "exponential", "strap"}
        Shape of the load transient. Default "smoothstep".
    onset_delay_s : float
        Grasp command -> the load starts building. Default 0.0, range [0, 10], s.
    release_delay_s : float
        Release command -> the load starts falling off. Default 0.0, range [0, 10], s.
    missed_grasp : bool
        The gripper reports grabbing but no box attaches. Default false.
    strap_stiffness_n_m : float
        ``strap``: spring constant of the strap. Default 150.0, range (0, 1e5], N/m.
    strap_damping_n_s_m : float
        ``strap``: damping of the strap. Default 2.0, range [0, 1e3], N s/m.
    strap_length_m : float
        ``strap``: rest length (box position only). Default 0.3, range [0, 10], m.
    """

    mass_kg: float = param(0.5, "kg", 0.0, 50.0)
    transient_s: float = param(1.0, "s", 0.0, 60.0, lo_open=True)
    mass_adds_inertia: bool = False
    shape: Literal["smoothstep", "linear", "exponential", "strap"] = "smoothstep"
    onset_delay_s: float = param(0.0, "s", 0.0, 10.0)
    release_delay_s: float = param(0.0, "s", 0.0, 10.0)
    missed_grasp: bool = False
    strap_stiffness_n_m: float = param(150.0, "N/m", 0.0, 1e5, lo_open=True)
    strap_damping_n_s_m: float = param(2.0, "N s/m", 0.0, 1e3)
    strap_length_m: float = param(0.3, "m", 0.0, 10.0)

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.shape not in ("smoothstep", "linear", "exponential", "strap"):
            raise ConfigError(f"shape = {self.shape!r} is not one of smoothstep, linear, exponential, strap")


@dataclass(frozen=True)
class WindParams:
    """One vertical gust: a ``1 - cos`` air-velocity pulse.

    ``w(t) = gust_peak_m_s / 2 * (1 - cos(2 pi (t - gust_start_s) / gust_duration_s))`` for
    ``t`` in ``[gust_start_s, gust_start_s + gust_duration_s]``, else 0; positive is a
    downdraft (air moving along NED +z). It acts through drag on the air-relative velocity:
    the force along NED +z is ``c w(t)`` with ``c`` the airframe's ``linear_drag_n_s_per_m``
    when that is positive, else ``gust_drag_n_s_per_m`` (the vehicle then has no drag model
    of its own and the gust is applied directly as that force).

    Attributes
    ----------
    gust_peak_m_s : float
        Peak vertical air speed. Default 0.0 (no gust), range [-20, 20], m/s.
    gust_duration_s : float
        Pulse length. Default 1.0, range (0, 60], s.
    gust_start_s : float
        Simulated time the pulse starts (since boot). Default 10.0, range [0, 1e6], s.
    gust_drag_n_s_per_m : float
        Vertical drag coefficient used when the airframe has none. Default 0.5, range [0, 100], N s/m.
    """

    gust_peak_m_s: float = param(0.0, "m/s", -20.0, 20.0)
    gust_duration_s: float = param(1.0, "s", 0.0, 60.0, lo_open=True)
    gust_start_s: float = param(10.0, "s", 0.0, 1e6)
    gust_drag_n_s_per_m: float = param(0.5, "N s/m", 0.0, 100.0)

    def __post_init__(self) -> None:
        check_ranges(self)


@dataclass(frozen=True)
class SensorNoise:
    """Errors of the estimates the stub publishes (what PX4's EKF2 would output).

    Each channel's error is an independent first-order Gauss-Markov process
    ``dx = -x / tau dt + sigma sqrt(2 / tau) dW`` (stationary standard deviation ``sigma``,
    correlation time ``tau``), sampled exactly at the times estimates are taken. EKF outputs
    are low-pass, so their errors are coloured, not white. Attitude error is a small rotation
    (body axes) with the same sigma on each axis.

    The defaults of z, vz and az are calibrated on a real PX4 quad X hover (FMU-V6C, PX4 v1.15.1):
    a no-box stub hover shows the same spread about a 1 s moving average as that log (z 3.7 mm,
    vz 18 mm/s at 10 Hz; az 4.9 m/s^2 at EKF2's 111 Hz, a vibrating airframe), see
    ``docs/noise_calibration.md`` and ``bench/bench_noise_calibration.py``. Attitude and rate
    errors are not calibrated. :meth:`legacy` is the earlier, uncalibrated model (accel 0.05 m/s^2).

    Attributes
    ----------
    enabled : bool
        False is the ``none`` preset: estimates equal the truth exactly. Default true.
    pos_sigma_m : float
        Position error per NED axis. Default 0.004, range [0, 10], m.
    pos_tau_s : float
        Its correlation time. Default 1.0, range (0, 1000], s.
    vel_sigma_m_s : float
        Velocity error per NED axis. Default 0.010, range [0, 10], m/s.
    vel_tau_s : float
        Its correlation time. Default 0.2, range (0, 1000], s.
    att_sigma_rad : float
        Attitude error per body axis. Default 0.0035 (0.2 deg), range [0, 1], rad.
    att_tau_s : float
        Its correlation time. Default 0.5, range (0, 1000], s.
    rate_sigma_rad_s : float
        Body-rate error per axis (filtered gyro). Default 0.005, range [0, 10], rad/s.
    rate_tau_s : float
        Its correlation time. Default 0.02, range (0, 1000], s.
    accel_sigma_m_s2 : float
        NED acceleration error per axis (mostly airframe vibration seen by the IMU). Default 5.2,
        range [0, 100], m/s^2.
    accel_tau_s : float
        Its correlation time. Default 0.023, range (0, 1000], s.
    noise_scale : float
        Multiplies every sigma (a world factor of the campaigns). Default 1.0, range [0, 100].
    """

    enabled: bool = True
    pos_sigma_m: float = 0.004
    pos_tau_s: float = 1.0
    vel_sigma_m_s: float = 0.010
    vel_tau_s: float = 0.2
    att_sigma_rad: float = 0.0035
    att_tau_s: float = 0.5
    rate_sigma_rad_s: float = 0.005
    rate_tau_s: float = 0.02
    accel_sigma_m_s2: float = 5.2
    accel_tau_s: float = 0.023
    noise_scale: float = param(1.0, "1", 0.0, 100.0)

    def __post_init__(self) -> None:
        check_ranges(self)
        limits = {"pos_sigma_m": 10.0, "vel_sigma_m_s": 10.0, "att_sigma_rad": 1.0,
                  "rate_sigma_rad_s": 10.0, "accel_sigma_m_s2": 100.0}
        for name, hi in limits.items():
            _check(name, getattr(self, name), 0.0, hi)
        for name in ("pos_tau_s", "vel_tau_s", "att_tau_s", "rate_tau_s", "accel_tau_s"):
            _check(name, getattr(self, name), 0.0, 1000.0, lo_open=True)

    @classmethod
    def none(cls) -> "SensorNoise":
        """The ``none`` preset: no noise, estimates are the truth."""
        return cls(enabled=False)

    @classmethod
    def legacy(cls) -> "SensorNoise":
        """The ``legacy`` preset: the earlier, uncalibrated defaults (position 3 mm / 1 s, velocity
        1.5 cm/s / 0.2 s, acceleration 0.05 m/s^2 / 0.02 s; attitude and rates as the defaults)."""
        return cls(pos_sigma_m=0.003, pos_tau_s=1.0, vel_sigma_m_s=0.015, vel_tau_s=0.2,
                   accel_sigma_m_s2=0.05, accel_tau_s=0.02)


@dataclass(frozen=True)
class SimParams:
    """Integration settings.

    Attributes
    ----------
    physics_rate_hz : float
        Fixed RK4 step rate; the attitude loop and mixer run at the same rate.
        Default 1000.0, range [100, 20000], Hz.
    """

    physics_rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        _check("physics_rate_hz", self.physics_rate_hz, 100.0, 20000.0)

    @property
    def dt_s(self) -> float:
        """The fixed integration step, s."""
        return 1.0 / self.physics_rate_hz


class ObLossAction:
    """PX4's ``COM_OBL_RC_ACT`` enum (mode to switch to when offboard setpoints stop)."""

    POSITION = 0
    ALTITUDE = 1
    MANUAL = 2
    RETURN = 3
    LAND = 4
    HOLD = 5
    TERMINATE = 6
    DISARM = 7


@dataclass(frozen=True)
class StubParams:
    """Everything the stub is configured with: physics parts plus the PX4 parameters it copies.

    Attributes
    ----------
    airframe, attitude_gains, payload, sensors, wind, sim, pickup, load_cell
        See the respective classes (``pickup`` and ``load_cell``: :mod:`sitl_stub.pickup`).
    scenario : {"paper", "pickup"}
        ``paper`` (default): the box's weight on the clock of :mod:`sitl_stub.payload`, started by
        the grab command. ``pickup``: the box rests on a shelf and the vehicle feels it through the
        gripper's link only (:mod:`sitl_stub.pickup`).
    pd_gripper_to_s : float
        PX4 ``PD_GRIPPER_TO``: with PX4's gripper acks, ACCEPTED follows IN_PROGRESS this long after
        a gripper command, whatever the jaws did. Default 0.5, range [0, 60], s (PX4's default is
        3 s in older releases, about 1 s in newer ones).
    com_of_loss_t_s : float
        PX4 ``COM_OF_LOSS_T``: offboard setpoint timeout. Default 1.0, range (0, 60], s.
    com_obl_rc_act : int
        PX4 ``COM_OBL_RC_ACT`` (see :class:`ObLossAction`): 0 Position hold (default),
        1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm.
    com_disarm_prflt_s : float
        PX4 ``COM_DISARM_PRFLT``: auto-disarm after arming without take-off. Default 10.0,
        range [-1, 3600] (negative disables), s.
    com_disarm_land_s : float
        PX4 ``COM_DISARM_LAND``: auto-disarm after landing. Default 2.0, range [-1, 3600]
        (negative disables), s.
    mpc_thr_hover : float
        PX4 ``MPC_THR_HOVER``: the hover thrust the autopilot's own position modes assume.
        Default 0.5, range [0.1, 0.8], normalised.
    lockstep_period_s : float
        Simulated time advanced per received setpoint in lockstep mode. Default 0.01,
        range (0, 1], s; a multiple of the physics step.
    """

    airframe: AirframeParams = field(default_factory=AirframeParams)
    attitude_gains: AttitudeGains = field(default_factory=AttitudeGains)
    payload: PayloadParams = field(default_factory=PayloadParams)
    sensors: SensorNoise = field(default_factory=SensorNoise)
    wind: WindParams = field(default_factory=WindParams)
    sim: SimParams = field(default_factory=SimParams)
    pickup: PickupParams = field(default_factory=PickupParams)
    load_cell: LoadCellParams = field(default_factory=LoadCellParams)
    scenario: Literal["paper", "pickup"] = "paper"
    pd_gripper_to_s: float = param(0.5, "s", 0.0, 60.0)
    com_of_loss_t_s: float = 1.0
    com_obl_rc_act: int = ObLossAction.POSITION
    com_disarm_prflt_s: float = 10.0
    com_disarm_land_s: float = 2.0
    mpc_thr_hover: float = 0.5
    lockstep_period_s: float = 0.01

    def __post_init__(self) -> None:
        if self.scenario not in ("paper", "pickup"):
            raise ConfigError(f"scenario = {self.scenario!r} is not one of paper, pickup")
        _check("pd_gripper_to_s", self.pd_gripper_to_s, 0.0, 60.0)
        _check("com_of_loss_t_s", self.com_of_loss_t_s, 0.0, 60.0, lo_open=True)
        if self.com_obl_rc_act not in range(8):
            raise ConfigError(f"com_obl_rc_act = {self.com_obl_rc_act!r} is not a PX4 COM_OBL_RC_ACT value (0..7)")
        _check("com_disarm_prflt_s", self.com_disarm_prflt_s, -1.0, 3600.0)
        _check("com_disarm_land_s", self.com_disarm_land_s, -1.0, 3600.0)
        _check("mpc_thr_hover", self.mpc_thr_hover, 0.1, 0.8)
        _check("lockstep_period_s", self.lockstep_period_s, 0.0, 1.0, lo_open=True)
        ticks = self.lockstep_period_s * self.sim.physics_rate_hz
        if abs(ticks - round(ticks)) > 1e-6:
            raise ConfigError(
                f"lockstep_period_s = {self.lockstep_period_s} is not a multiple of the physics step "
                f"{self.sim.dt_s} s"
            )


def load_stub_params(path: str | Path | None = None) -> StubParams:
    """Load :class:`StubParams` from a TOML file (``None``: the defaults).

    Parameters
    ----------
    path : str, Path or None
        TOML file; see the module docstring for its layout.

    Returns
    -------
    StubParams

    Raises
    ------
    mavkit.config.ConfigError
        Missing file, invalid TOML, an unknown key (named, with the accepted ones) or a value
        out of range.
    """
    if path is None:
        return from_mapping(StubParams, {})
    return load_toml(StubParams, path)
