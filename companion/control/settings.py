"""Settings of the control pipeline: the companion's vehicle model, safety limits, and the
pipeline configuration (``[pipeline]`` in a ``companion fly --config`` TOML file).

These are the companion's *beliefs* about its vehicle (nominal mass, hover thrust, motor lag);
the simulated world has its own parameters and nothing here reads them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from companion.control.baseline import BaselineParams
from companion.control.compensators import LiftoffAssistParams, Px4ZLoopParams
from companion.control.dob import DobParams
from companion.control.hte import HteParams
from companion.control.indi import IndiParams
from companion.control.profile import DisturbanceProfile
from companion.control.robust_settings import RobustParams
from companion.control.thrust import ThrustLimits
from mavkit.config import check_ranges, param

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

    mass_kg: float = param(1.2, "kg", 0.0, 100.0, lo_open=True)
    hover_thrust_norm: float = param(0.5, "1", 0.0, 1.0, lo_open=True, hi_open=True)
    gravity_m_s2: float = param(9.81, "m/s^2", 0.0, 30.0, lo_open=True)
    motor_time_constant_s: float = param(0.03, "s", 0.0, 0.5)

    def __post_init__(self) -> None:
        check_ranges(self)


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

    max_abs_position_m: float = param(10000.0, "m", 0.0, 1e6, lo_open=True)
    max_speed_m_s: float = param(100.0, "m/s", 0.0, 1000.0, lo_open=True)
    quat_norm_tolerance: float = param(0.01, "1", 0.0, 0.5, lo_open=True)
    max_reference_offset_m: float = param(1000.0, "m", 0.0, 1e6, lo_open=True)
    max_sample_gap_s: float = param(0.5, "s", 0.0, 60.0, lo_open=True)
    max_accel_m_s2: float = param(60.0, "m/s^2", 0.0, 1000.0, lo_open=True)
    resync_samples: int = param(3, "", 1, 100)
    max_consecutive_dropped: int = param(50, "", 1, 100000)

    def __post_init__(self) -> None:
        check_ranges(self)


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
    liftoff : LiftoffAssistParams
        The lift-off assist of every mode with a compensator (``[pipeline.liftoff]``; ``ramp_n_s =
        0`` disables it).
    px4_z : Px4ZLoopParams
        ``hte`` only: PX4's vertical loop around the hover-thrust estimate, and the low-pass of the
        acceleration fed to the estimator (``[pipeline.px4_z]``; ``px4_z_loop = false`` flies the
        paper's baseline with the estimate instead).
    indi : IndiParams
        ``indi`` only.
    link_delay_s : float
        Assumed round trip of the link in vehicle time: what answers a sample reaches the vehicle
        this long after the sample was measured. A live flight replaces it with the measured one
        (:meth:`ControlPipeline.set_link_delay`, from TIMESYNC). Default 0.0, range [0, 0.5], s.
    link_delay_free_s : float
        The observers pair each sample with the force commanded ``max(0, link_delay_s -
        link_delay_free_s)`` before the previous sample (rounded to whole periods) instead of the
        previous command. Pairing with the full round trip (what the vehicle flew) makes the DOB
        immune to the delay but slower to reject the box; no pairing makes cdob's velocity DOB
        sink by 0.7 m at 40 ms of round trip and crash from 80 ms (0.5 kg box). Leaving 20 ms unpaired
        was within 25 % of the best pairing on every case of an in-process grid of fixed round trips
        of 20-160 ms, 0-120 ms of jitter each way, and both (``python -m bench.run link_delay``).
        Default 0.02, range [0, 0.5], s.
    vehicle, baseline, dob, hte, thrust_limits, safety
    profile : DisturbanceProfile
        The companion's prior about the box's load (shape, transient, expected delays):
        ``[pipeline.profile]``; the image-based DOB builds its output-disturbance profile from it.
        The component parameters.
    robust : RobustParams
        The robust image-based DOB (``idob``): onset detection, refits, the monitor and the gates
        (``[pipeline.robust]``, ``[pipeline.robust.sync]``); unused by the other modes.
    """

    observer: Literal["none", "cdob", "hte", "indi"] = "cdob"
    sample_time_s: float = param(0.01, "s", 0.001, 0.1)
    observer_min_height_m: float = param(0.05, "m", -1000.0, 1000.0)
    liftoff: LiftoffAssistParams = field(default_factory=LiftoffAssistParams)
    px4_z: Px4ZLoopParams = field(default_factory=Px4ZLoopParams)
    link_delay_s: float = param(0.0, "s", 0.0, 0.5)
    link_delay_free_s: float = param(0.02, "s", 0.0, 0.5)
    vehicle: VehicleModel = field(default_factory=VehicleModel)
    baseline: BaselineParams = field(default_factory=BaselineParams)
    dob: DobParams = field(default_factory=DobParams)
    hte: HteParams = field(default_factory=HteParams)
    indi: IndiParams = field(default_factory=IndiParams)
    thrust_limits: ThrustLimits = field(default_factory=ThrustLimits)
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    profile: DisturbanceProfile = field(default_factory=DisturbanceProfile)
    robust: RobustParams = field(default_factory=RobustParams)

    def __post_init__(self) -> None:
        if self.observer not in OBSERVERS:
            raise ValueError(f"observer must be one of {', '.join(OBSERVERS)}, got {self.observer!r}")
        check_ranges(self)
