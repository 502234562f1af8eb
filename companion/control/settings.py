"""Settings of the control pipeline: the companion's vehicle model, safety limits, and the
pipeline configuration (``[pipeline]`` in a ``companion fly --config`` TOML file).

These are the companion's *beliefs* about its vehicle (nominal mass, hover thrust, motor lag);
the simulated world has its own parameters and nothing here reads them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from companion.control.baseline import BaselineParams
from companion.control.dob import DobParams
from companion.control.hte import HteParams
from companion.control.indi import IndiParams
from companion.control.profile import DisturbanceProfile
from companion.control.thrust import ThrustLimits

__all__ = ["OBSERVERS", "PipelineConfig", "SafetyLimits", "VehicleModel"]

#: The compensators :class:`PipelineConfig` can name.
OBSERVERS = ("none", "cdob", "hte", "indi")


@dataclass(frozen=True)
class VehicleModel:
    """What the companion assumes about the vehicle.

    Attributes
    ----------
    mass_kg : float
        Nominal mass (G_n, u_bar). Default 1.2, range (0, 100], kg.
    hover_thrust_norm : float
        Hover-thrust parameter of the thrust model (PX4's MPC_THR_HOVER). Default 0.5, range (0, 1).
    gravity_m_s2 : float
        Gravity. Default 9.81, range (0, 30], m/s^2.
    motor_time_constant_s : float
        First-order time constant of the motors (thrust command -> thrust), used by the
        image-based DOB's nominal model G_n (0: the paper's bare double integrator). The largest
        gap between the double integrator and a real vehicle; modelled, the feed-forward leads
        the motors. Default 0.03 (the stub's airframe), range [0, 0.5], s.
    """

    mass_kg: float = 1.2
    hover_thrust_norm: float = 0.5
    gravity_m_s2: float = 9.81
    motor_time_constant_s: float = 0.03

    def __post_init__(self) -> None:
        if not (0.0 < self.mass_kg <= 100.0):
            raise ValueError(f"mass_kg must be in (0, 100], got {self.mass_kg}")
        if not (0.0 < self.hover_thrust_norm < 1.0):
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {self.hover_thrust_norm}")
        if not (0.0 < self.gravity_m_s2 <= 30.0):
            raise ValueError(f"gravity_m_s2 must be in (0, 30], got {self.gravity_m_s2}")
        if not (0.0 <= self.motor_time_constant_s <= 0.5):
            raise ValueError(f"motor_time_constant_s must be in [0, 0.5], got {self.motor_time_constant_s}")


@dataclass(frozen=True)
class SafetyLimits:
    """Plausibility limits on telemetry; a sample outside them produces no setpoint.

    Attributes
    ----------
    max_abs_position_m : float
        Largest plausible |position| per axis. Default 10000.0, range (0, 1e6], m.
    max_speed_m_s : float
        Largest plausible |velocity| per axis. Default 100.0, range (0, 1000], m/s.
    quat_norm_tolerance : float
        Accepted deviation of the telemetry quaternion's norm from 1. Default 0.01, range (0, 0.5].
    max_reference_offset_m : float
        Largest accepted |reference - position| per axis. Default 1000.0, range (0, 1e6], m.
    max_sample_gap_s : float
        A sample later than this after the last accepted one is a time jump (dropped).
        Default 0.5, range (0, 60], s.
    max_accel_m_s2 : float
        Largest plausible |change of velocity| per second between accepted samples (plus
        0.5 m/s); a larger one is an implausible state change (dropped). Position may change by
        at most ``max_speed_m_s * dt + 0.2`` m. Default 60.0, range (0, 1000], m/s^2.
    resync_samples : int
        Mutually consistent dropped samples in a row after which the stream is accepted again
        (a real time jump or an estimator reset). Default 3, range [1, 100].
    max_consecutive_dropped : int
        Dropped samples in a row after which they count as invalid outputs (the mission's
        ``max_invalid_steps`` then ends it). Default 50, range [1, 100000].
    """

    max_abs_position_m: float = 10000.0
    max_speed_m_s: float = 100.0
    quat_norm_tolerance: float = 0.01
    max_reference_offset_m: float = 1000.0
    max_sample_gap_s: float = 0.5
    max_accel_m_s2: float = 60.0
    resync_samples: int = 3
    max_consecutive_dropped: int = 50

    def __post_init__(self) -> None:
        if not (0.0 < self.max_abs_position_m <= 1e6):
            raise ValueError(f"max_abs_position_m must be in (0, 1e6], got {self.max_abs_position_m}")
        if not (0.0 < self.max_speed_m_s <= 1000.0):
            raise ValueError(f"max_speed_m_s must be in (0, 1000], got {self.max_speed_m_s}")
        if not (0.0 < self.quat_norm_tolerance <= 0.5):
            raise ValueError(f"quat_norm_tolerance must be in (0, 0.5], got {self.quat_norm_tolerance}")
        if not (0.0 < self.max_reference_offset_m <= 1e6):
            raise ValueError(f"max_reference_offset_m must be in (0, 1e6], got {self.max_reference_offset_m}")
        if not (0.0 < self.max_sample_gap_s <= 60.0):
            raise ValueError(f"max_sample_gap_s must be in (0, 60], got {self.max_sample_gap_s}")
        if not (0.0 < self.max_accel_m_s2 <= 1000.0):
            raise ValueError(f"max_accel_m_s2 must be in (0, 1000], got {self.max_accel_m_s2}")
        if not (1 <= self.resync_samples <= 100):
            raise ValueError(f"resync_samples must be in [1, 100], got {self.resync_samples}")
        if not (1 <= self.max_consecutive_dropped <= 100000):
            raise ValueError(f"max_consecutive_dropped must be in [1, 100000], got {self.max_consecutive_dropped}")


@dataclass(frozen=True)
class PipelineConfig:
    """Everything :class:`ControlPipeline` is built from.

    Attributes
    ----------
    observer : {"none", "cdob", "hte", "indi"}
        Disturbance compensation (the strategy classes of :mod:`companion.control.compensators`).
        Default "cdob" (its plant input and Q are ``dob``).
    sample_time_s : float
        Nominal control period: the period of the DOB's fixed-rate core (samples are placed on
        it by their measured vehicle time). Default 0.01, range [0.001, 0.1], s.
    observer_min_height_m : float
        The compensator is held out of the loop below this paper-frame height (on the ground).
        Default 0.05, range [-1000, 1000], m.
    liftoff_ramp_n_s, liftoff_margin_m : float
        :class:`~companion.control.compensators.LiftoffAssistParams` ``ramp_n_s`` (default 4.0, range
        [0, 50], N/s; 0 disables) and ``margin_m`` (default 0.15, range [0, 10], m).
    hte_px4_z_loop, px4_mpc_z_p_1_s, px4_mpc_z_vel_p_acc_1_s, px4_mpc_z_vel_i_acc_1_s2, px4_vel_i_limit_n, hte_accel_lpf_hz
        ``hte`` only: :class:`~companion.control.compensators.Px4ZLoopParams` ``px4_z_loop`` (True),
        ``mpc_z_p_1_s`` (1.0), ``mpc_z_vel_p_acc_1_s`` (4.0), ``mpc_z_vel_i_acc_1_s2`` (2.0),
        ``vel_i_limit_n`` (6.0 N), ``accel_lpf_hz`` (5.0 Hz).
    indi : IndiParams
        ``indi`` only.
    vehicle, baseline, dob, hte, thrust_limits, safety
    profile : DisturbanceProfile
        The companion's prior about the box's load (shape, transient, expected delays):
        ``[pipeline.profile]``; the image-based DOB builds its output-disturbance profile from it.
        The component parameters.
    """

    observer: Literal["none", "cdob", "hte", "indi"] = "cdob"
    sample_time_s: float = 0.01
    observer_min_height_m: float = 0.05
    hte_accel_lpf_hz: float = 5.0
    liftoff_ramp_n_s: float = 4.0
    liftoff_margin_m: float = 0.15
    hte_px4_z_loop: bool = True
    px4_mpc_z_p_1_s: float = 1.0
    px4_mpc_z_vel_p_acc_1_s: float = 4.0
    px4_mpc_z_vel_i_acc_1_s2: float = 2.0
    px4_vel_i_limit_n: float = 6.0
    vehicle: VehicleModel = field(default_factory=VehicleModel)
    baseline: BaselineParams = field(default_factory=BaselineParams)
    dob: DobParams = field(default_factory=DobParams)
    hte: HteParams = field(default_factory=HteParams)
    indi: IndiParams = field(default_factory=IndiParams)
    thrust_limits: ThrustLimits = field(default_factory=ThrustLimits)
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    profile: DisturbanceProfile = field(default_factory=DisturbanceProfile)

    def __post_init__(self) -> None:
        if self.observer not in OBSERVERS:
            raise ValueError(f"observer must be one of {', '.join(OBSERVERS)}, got {self.observer!r}")
        if not (0.001 <= self.sample_time_s <= 0.1):
            raise ValueError(f"sample_time_s must be in [0.001, 0.1], got {self.sample_time_s}")
        if not (-1000.0 <= self.observer_min_height_m <= 1000.0):
            raise ValueError(f"observer_min_height_m must be in [-1000, 1000], got {self.observer_min_height_m}")
        for name, lo, hi in (("px4_mpc_z_p_1_s", 0.0, 10.0), ("px4_mpc_z_vel_p_acc_1_s", 0.0, 20.0)):
            if not (lo < getattr(self, name) <= hi):
                raise ValueError(f"{name} must be in ({lo}, {hi}], got {getattr(self, name)}")
        if not (0.0 <= self.px4_mpc_z_vel_i_acc_1_s2 <= 20.0):
            raise ValueError(f"px4_mpc_z_vel_i_acc_1_s2 must be in [0, 20], got {self.px4_mpc_z_vel_i_acc_1_s2}")
        if not (0.0 <= self.liftoff_ramp_n_s <= 50.0):
            raise ValueError(f"liftoff_ramp_n_s must be in [0, 50], got {self.liftoff_ramp_n_s}")
        if not (0.0 <= self.liftoff_margin_m <= 10.0):
            raise ValueError(f"liftoff_margin_m must be in [0, 10], got {self.liftoff_margin_m}")
        if not (0.0 <= self.px4_vel_i_limit_n <= 100.0):
            raise ValueError(f"px4_vel_i_limit_n must be in [0, 100], got {self.px4_vel_i_limit_n}")
        if not (0.0 < self.hte_accel_lpf_hz <= 50.0):
            raise ValueError(f"hte_accel_lpf_hz must be in (0, 50], got {self.hte_accel_lpf_hz}")
