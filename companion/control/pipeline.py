"""One control step from a telemetry sample to an attitude setpoint (pure, no I/O).

:class:`ControlPipeline` composes the frame conversion, the backstepping position loop, one
disturbance compensator (``none`` | ``cdob`` | ``hte``), an optional feed-forward force and the
thrust model. The live flight loop, the offline simulation, log replay and the learning-filter
synthesis all run this same code.

Per call of :meth:`ControlPipeline.step` (once per telemetry sample, on vehicle time):

1. Validate the sample (finite, plausible, quaternion near unit norm) and the reference; on any
   failure return ``valid=False`` with a reason and leave every internal state untouched (PX4
   keeps flying the previous setpoint, which is what the observers then assume was applied).
2. Round the sample to float32 (what MAVLink carries), convert NED/FRD -> paper frame.
3. Position loop: ``u_bar, phi*, theta*, psi*``.
4. Compensator, fed with what was *actually sent* over the previous period:
   ``u_applied = ThrustModel.norm_to_newtons(float32(thrust_norm_prev)) * R33(float32(q_prev))``,
   the vertical component (z up) of the commanded thrust after saturation and the float32 round
   trip. Log replay therefore reproduces ``d_hat`` exactly from the logged setpoints.

   * ``cdob``: ``d_hat = ConventionalDob.update(z, u_applied)``; ``u1 = u_bar - d_hat - d_f``.
   * ``hte``: :class:`HoverThrustEstimator` fed with the previous vertical normalised thrust and
     the vertical acceleration from velocity differences through a first-order low pass
     (``hte_accel_lpf_hz``); the thrust model uses the estimate (when PX4 would call it valid)
     instead of the hover-thrust parameter. For plots, the equivalent estimate in the paper's
     sign is ``d_hat = m g (1 - hte / hover_nominal)`` (a box gives a negative value).
   * ``none``: ``d_hat = 0``.

   The compensator acts only while ``observer_enabled`` and the height is at least
   ``observer_min_height_m`` (on the ground the contact force is not a disturbance to cancel);
   its filters keep running, and switching it in is bumpless (:meth:`ConventionalDob.align_estimate`).
5. ``thrust_n = u1 / (cos phi* cos theta*)`` (tilt compensation, optional), normalised and
   clipped; the quaternion NED->FRD of ``(phi*, theta*, psi*)``.

A valid output is always finite, a unit quaternion, thrust in [min, max] within [0, 1] and tilt
within the baseline's ``max_tilt_rad``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import struct
from dataclasses import dataclass, field
from typing import Literal

from companion import frames
from companion.control.baseline import BacksteppingPositionController, BaselineParams, PaperState, Reference
from companion.control.dob import ConventionalDob, DobParams, cdob_step
from companion.control.hte import HoverThrustEstimator, HteParams
from companion.control.thrust import ThrustLimits, ThrustModel

__all__ = ["VehicleModel", "SafetyLimits", "PipelineConfig", "VehicleSample", "ControlOutput", "ControlPipeline"]

log = logging.getLogger(__name__)

_F32x10 = struct.Struct("<10f")
_F32x5 = struct.Struct("<5f")
_NAN = float("nan")
#: After lift-off the spool-up bias fades with this time constant (s) while the observer takes over.
_LIFTOFF_BIAS_FADE_S = 1.0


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
    """

    max_abs_position_m: float = 10000.0
    max_speed_m_s: float = 100.0
    quat_norm_tolerance: float = 0.01
    max_reference_offset_m: float = 1000.0

    def __post_init__(self) -> None:
        if not (0.0 < self.max_abs_position_m <= 1e6):
            raise ValueError(f"max_abs_position_m must be in (0, 1e6], got {self.max_abs_position_m}")
        if not (0.0 < self.max_speed_m_s <= 1000.0):
            raise ValueError(f"max_speed_m_s must be in (0, 1000], got {self.max_speed_m_s}")
        if not (0.0 < self.quat_norm_tolerance <= 0.5):
            raise ValueError(f"quat_norm_tolerance must be in (0, 0.5], got {self.quat_norm_tolerance}")
        if not (0.0 < self.max_reference_offset_m <= 1e6):
            raise ValueError(f"max_reference_offset_m must be in (0, 1e6], got {self.max_reference_offset_m}")


@dataclass(frozen=True)
class PipelineConfig:
    """Everything :class:`ControlPipeline` is built from.

    Attributes
    ----------
    observer : {"cdob", "hte", "none"}
        Disturbance compensation. Default "cdob".
    sample_time_s : float
        Control period the DOB is discretised at. Default 0.01, range [0.001, 0.1], s.
    observer_min_height_m : float
        The compensator is held out of the loop below this paper-frame height (on the ground).
        Default 0.05, range [-1000, 1000], m.
    liftoff_ramp_n_s : float
        ``cdob``/``hte``: while the vehicle is still below ``observer_min_height_m`` (the observer is
        held off there: ground contact is not a disturbance to cancel) and the reference is more than
        ``liftoff_margin_m`` above it, the thrust grows at this rate, N/s, up to half the nominal
        weight, while it does not move up (0.05 m/s); once the observer is in the loop the value
        reached fades with a 1 s time constant while the observer takes it over. This is the
        spool-up that lets a vehicle heavier than its model lift off with the paper's soft gains. Default 4.0, range [0, 50]; 0 disables.
    liftoff_margin_m : float
        See ``liftoff_ramp_n_s``. Default 0.15, range [0, 10], m.
    hte_px4_z_loop : bool
        ``hte`` mode only: fly the z axis as PX4 does (default True): PX4's default vertical gains
        (MPC_Z_P 1.0 1/s, MPC_Z_VEL_P_ACC 4.0 1/s, MPC_Z_VEL_I_ACC 2.0 1/s^2, i.e. kp_z = 4,
        kd_z = 4 and an integrator on the velocity-setpoint error ``MPC_Z_P e_z + e_vz``) with the
        hover thrust from the estimator. PX4 never flies on the estimator alone: its integrator
        takes a payload step within seconds while the estimator (10-20 s) slowly takes it over.
        This is the stack PX4 users fly today. False: the paper's baseline gains and the estimator
        alone (with kp = kd = 1 a 0.5 kg box then reaches the floor, like no DOB).
    px4_mpc_z_p_1_s, px4_mpc_z_vel_p_acc_1_s, px4_mpc_z_vel_i_acc_1_s2 : float
        Those PX4 gains (defaults 1.0, 4.0, 2.0; ranges (0, 10], (0, 20], [0, 20]).
    px4_vel_i_limit_n : float
        Clamp of the integrator's force, N. Default 6.0 (about half the hover thrust), range [0, 100].
    hte_accel_lpf_hz : float
        Cut-off of the first-order low pass on the velocity-difference vertical acceleration fed
        to the HTE. Default 5.0, range (0, 50], Hz.
    vehicle, baseline, dob, hte, thrust_limits, safety
        The component parameters.
    """

    observer: Literal["cdob", "hte", "none"] = "cdob"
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
    thrust_limits: ThrustLimits = field(default_factory=ThrustLimits)
    safety: SafetyLimits = field(default_factory=SafetyLimits)

    def __post_init__(self) -> None:
        if self.observer not in ("cdob", "hte", "none"):
            raise ValueError(f"observer must be 'cdob', 'hte' or 'none', got {self.observer!r}")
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


@dataclass(frozen=True)
class VehicleSample:
    """Vehicle state as read from telemetry (NED world, FRD body).

    Attributes
    ----------
    pos_ned_m : tuple of 3 float
        LOCAL_POSITION_NED x, y, z (m).
    vel_ned_m_s : tuple of 3 float
        LOCAL_POSITION_NED vx, vy, vz (m/s).
    q_ned_frd : tuple of 4 float
        Attitude quaternion (w, x, y, z), NED -> FRD (ATTITUDE_QUATERNION, or built from ATTITUDE).
    """

    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    q_ned_frd: tuple[float, float, float, float]

    @classmethod
    def from_estimate(cls, est: object) -> "VehicleSample":
        """From any object with ``pos_ned_m``, ``vel_ned_m_s``, ``q_ned_frd`` (e.g. the stub's EstimateSample)."""
        p, v, q = est.pos_ned_m, est.vel_ned_m_s, est.q_ned_frd  # type: ignore[attr-defined]
        return cls((float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2])),
                   (float(q[0]), float(q[1]), float(q[2]), float(q[3])))


@dataclass(frozen=True)
class ControlOutput:
    """One step's setpoint and the signals to record (paper frame, z up, N, unless named).

    Attributes
    ----------
    valid : bool
        Whether a setpoint was produced (if not, send nothing; ``reason`` says why).
    reason : str
        Empty when valid.
    time_s : float
        Vehicle time of the sample.
    q_ned_frd : tuple of 4 float
        Attitude setpoint (w, x, y, z) NED -> FRD, float32-representable, unit norm.
    thrust_norm : float
        Normalised thrust to send, float32-representable, in the thrust limits.
    roll_sp_rad, pitch_sp_rad, yaw_sp_rad : float
        ``phi*, theta*, psi*`` (paper frame, ENU/FLU Z-Y-X Euler).
    u_bar_n, d_hat_n, d_f_n, u1_n : float
        Baseline force, disturbance estimate, feed-forward, ``u1 = u_bar - d_hat - d_f``.
    thrust_n : float
        Collective thrust sent, per the companion's thrust model, after clipping and float32.
    u_applied_n : float
        Vertical component of ``thrust_n``: what the DOB is fed at the next step.
    e_x_m, e_y_m, e_z_m, e_vz_m_s : float
        Tracking errors ``r - x`` (paper frame).
    hover_thrust_norm : float
        Hover thrust used by the thrust model this step (the HTE estimate in ``hte`` mode).
    observer_active : bool
        Whether the compensator was in the loop.
    saturated : bool
        Thrust clipped, tilt limited or ``u_bar`` limited.
    z_m, vz_m_s : float
        Height and vertical velocity used (paper frame, after the float32 round trip): the
        DOB's input ``z`` this step.
    """

    valid: bool
    reason: str
    time_s: float
    q_ned_frd: tuple[float, float, float, float]
    thrust_norm: float
    roll_sp_rad: float
    pitch_sp_rad: float
    yaw_sp_rad: float
    u_bar_n: float
    d_hat_n: float
    d_f_n: float
    u1_n: float
    thrust_n: float
    u_applied_n: float
    e_x_m: float
    e_y_m: float
    e_z_m: float
    e_vz_m_s: float
    hover_thrust_norm: float
    observer_active: bool
    saturated: bool
    z_m: float = _NAN
    vz_m_s: float = _NAN


def _invalid(time_s: float, reason: str) -> ControlOutput:
    n = _NAN
    return ControlOutput(False, reason, time_s, (n, n, n, n), n, n, n, n, n, n, n, n, n, n, n, n, n, n, n, False, False)


class ControlPipeline:
    """The companion's control law, stepped once per telemetry sample.

    Parameters
    ----------
    config : PipelineConfig
        Defaults if omitted.
    """

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = cfg = config if config is not None else PipelineConfig()
        v = cfg.vehicle
        baseline = cfg.baseline
        self._px4_z = cfg.observer == "hte" and cfg.hte_px4_z_loop
        if self._px4_z:  # PX4's cascaded z loop: acc = VEL_P (Z_P e_z + e_vz) + VEL_I integral
            baseline = dataclasses.replace(baseline, kp_z_1_s2=cfg.px4_mpc_z_p_1_s * cfg.px4_mpc_z_vel_p_acc_1_s,
                                           kd_z_1_s=cfg.px4_mpc_z_vel_p_acc_1_s)
        self.baseline = BacksteppingPositionController(baseline, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
        self.thrust_model = ThrustModel(v.mass_kg, v.hover_thrust_norm, v.gravity_m_s2, limits=cfg.thrust_limits)
        self.dob = ConventionalDob(cfg.dob, mass_kg=v.mass_kg, sample_time_s=cfg.sample_time_s, gravity_m_s2=v.gravity_m_s2)
        self.hte = HoverThrustEstimator(cfg.hte, hover_thrust_norm=v.hover_thrust_norm)
        self._weight_n = v.mass_kg * v.gravity_m_s2
        self.reset()

    def reset(self) -> None:
        """Forget all history (the next valid sample re-initialises the observers in hover)."""
        self._started = False
        self._last_time_s = _NAN
        self._prev_thrust_norm = self.thrust_model.hover_thrust_norm
        self._prev_tilt_factor = 1.0
        self._prev_u_applied_n = self._weight_n
        self._prev_vz_up = 0.0
        self._accel_up_lpf = 0.0
        self._vel_integral_n = 0.0
        self._liftoff_bias_n = 0.0
        self._observer_active = False
        self._hover_thrust_norm = self.thrust_model.hover_thrust_norm
        self._checked_ref: Reference | None = None
        self.hte.reset()

    # ------------------------------------------------------------------ checks
    def _check(self, time_s: float, sample: VehicleSample, ref: Reference) -> str:
        """Empty string if the inputs are usable, else the reason (fast path first)."""
        lim = self.config.safety
        try:
            p, v, q = sample.pos_ned_m, sample.vel_ned_m_s, sample.q_ned_frd
            if len(p) != 3 or len(v) != 3 or len(q) != 4:
                return "malformed sample"
            t = float(time_s)
            pn, pe, pd = float(p[0]), float(p[1]), float(p[2])
            vn, ve, vd = float(v[0]), float(v[1]), float(v[2])
            qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
        except (TypeError, ValueError, AttributeError):
            return "malformed sample"
        # One sum detects any NaN or infinity (huge finite values are refused below anyway).
        if not math.isfinite(t + pn + pe + pd + vn + ve + vd + qw + qx + qy + qz):
            vals = (t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz)
            if not all(math.isfinite(x) for x in vals):
                return "non-finite state or time"
        pmax, vmax = lim.max_abs_position_m, lim.max_speed_m_s
        if abs(pn) > pmax or abs(pe) > pmax or abs(pd) > pmax:
            return "position out of range"
        if abs(vn) > vmax or abs(ve) > vmax or abs(vd) > vmax:
            return "velocity out of range"
        if abs(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) - 1.0) > lim.quat_norm_tolerance:
            return "quaternion not unit norm"
        if self._started and not t > self._last_time_s:
            return "time not increasing"
        if not isinstance(ref, Reference):
            return "reference not a Reference"
        if ref is not self._checked_ref:
            if not ref.is_finite():
                return "reference not finite"
            self._checked_ref = ref  # frozen: finite once, finite for good
        e, n, u = frames.ned_to_enu_float(pn, pe, pd)
        rmax = lim.max_reference_offset_m
        rp = ref.pos_m
        if abs(rp[0] - e) > rmax or abs(rp[1] - n) > rmax or abs(rp[2] - u) > rmax:
            return "reference too far from position"
        return ""

    # ------------------------------------------------------------------ step
    def step(
        self,
        time_s: float,
        sample: VehicleSample,
        reference: Reference,
        feedforward_n: float = 0.0,
        *,
        observer_enabled: bool = True,
    ) -> ControlOutput:
        """One control step (see the module docstring).

        Parameters
        ----------
        time_s : float
            Vehicle time of the sample (s, monotonic).
        sample : VehicleSample
            Telemetry state (NED/FRD).
        reference : Reference
            Paper-frame reference.
        feedforward_n : float
            Learning-filter correction ``d_f`` (N, paper sign); non-finite values are treated as 0.
        observer_enabled : bool
            Let the compensator act (its filters run regardless).

        Returns
        -------
        ControlOutput
        """
        reason = self._check(time_s, sample, reference)
        if reason:
            log.debug("no setpoint at t=%s: %s", time_s, reason)
            return _invalid(float(time_s) if isinstance(time_s, (int, float)) else _NAN, reason)
        cfg = self.config
        p, v, q = sample.pos_ned_m, sample.vel_ned_m_s, sample.q_ned_frd
        pn, pe, pd, vn, ve, vd, qw, qx, qy, qz = _F32x10.unpack(
            _F32x10.pack(p[0], p[1], p[2], v[0], v[1], v[2], q[0], q[1], q[2], q[3])
        )
        qnorm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw / qnorm, qx / qnorm, qy / qnorm, qz / qnorm
        # Paper frame (frames.py is the only place that knows the maps).
        ew, ex_, ey_, ez_ = frames.q_sandwich_components(qw, qx, qy, qz)
        roll, pitch, yaw = frames.quat_to_euler_float(ew, ex_, ey_, ez_)
        pos = frames.ned_to_enu_float(pn, pe, pd)
        vel = frames.ned_to_enu_float(vn, ve, vd)
        z_up, vz_up = pos[2], vel[2]
        state = PaperState(pos, vel, roll, pitch, yaw)
        cmd = self.baseline.step(state, reference)

        dt = time_s - self._last_time_s if self._started else cfg.sample_time_s
        first = not self._started
        if first:
            self.dob.reset(z_up, 0.0)
            self._prev_vz_up = vz_up
        active = observer_enabled and z_up >= cfg.observer_min_height_m
        try:
            d_f = float(feedforward_n)
        except (TypeError, ValueError):
            d_f = 0.0
        if not math.isfinite(d_f):
            d_f = 0.0

        # Observers, fed with what was sent over the previous period.
        d_hat = 0.0
        hover = self.thrust_model.hover_thrust_norm
        if cfg.observer == "cdob":
            _raw, d_hat = cdob_step(self.dob, z_up, self._prev_u_applied_n, active, self._observer_active)
        elif cfg.observer == "hte":
            a_raw = (vz_up - self._prev_vz_up) / dt if not first else 0.0
            alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.hte_accel_lpf_hz * dt)
            self._accel_up_lpf += alpha * (a_raw - self._accel_up_lpf)
            if active:
                self.hte.update(dt, self._prev_thrust_norm * self._prev_tilt_factor, self._accel_up_lpf,
                                vel_up_m_s=vz_up, speed_xy_m_s=math.hypot(vn, ve))
                if self.hte.valid:
                    self._hover_thrust_norm = self.hte.hover_thrust_norm
            hover = self._hover_thrust_norm
            d_hat = self._weight_n * (1.0 - hover / self.thrust_model.hover_thrust_norm)
            if active and self._px4_z and cfg.px4_mpc_z_vel_i_acc_1_s2 > 0.0:
                e_v_sp = cfg.px4_mpc_z_p_1_s * cmd.e_pos_m[2] + cmd.e_vel_m_s[2]
                lim = cfg.px4_vel_i_limit_n
                self._vel_integral_n = min(max(self._vel_integral_n + self.thrust_model.mass_kg
                                               * cfg.px4_mpc_z_vel_i_acc_1_s2 * e_v_sp * dt, -lim), lim)
            d_hat -= self._vel_integral_n  # the integrator's share, in the DOB's sign
        self._observer_active = active

        if cfg.observer != "none":
            if not active:
                if observer_enabled and reference.pos_m[2] - z_up > cfg.liftoff_margin_m and vz_up <= 0.05:
                    # held on the ground below its reference: spool up
                    self._liftoff_bias_n = min(self._liftoff_bias_n + cfg.liftoff_ramp_n_s * dt, 0.5 * self._weight_n)
            elif self._liftoff_bias_n:  # airborne: hand the bias over to the observer gradually
                self._liftoff_bias_n *= math.exp(-dt / _LIFTOFF_BIAS_FADE_S)
                if self._liftoff_bias_n < 1e-6:
                    self._liftoff_bias_n = 0.0
        u1 = (cmd.u_bar_n - (d_hat if cfg.observer == "cdob" else 0.0) + self._vel_integral_n
              + self._liftoff_bias_n - d_f)
        phi, theta = cmd.roll_sp_rad, cmd.pitch_sp_rad
        cos_tilt = math.cos(phi) * math.cos(theta)
        thrust_n_cmd = u1 / cos_tilt if cfg.baseline.tilt_compensation else u1
        model = self.thrust_model if hover == self.thrust_model.hover_thrust_norm else self.thrust_model.with_hover_thrust(hover)
        tc = model.command(thrust_n_cmd)
        # Setpoint quaternion (paper Euler -> ENU/FLU -> NED/FRD), then the float32 round trip.
        qe = frames.euler_to_quat_float(phi, theta, cmd.yaw_sp_rad)
        sw, sx, sy, sz = frames.q_sandwich_components(*qe)
        sn = math.sqrt(sw * sw + sx * sx + sy * sy + sz * sz)
        if sw < 0.0:
            sn = -sn
        thrust32, sw, sx, sy, sz = _F32x5.unpack(_F32x5.pack(tc.thrust_norm, sw / sn, sx / sn, sy / sn, sz / sn))
        tilt_factor = 1.0 - 2.0 * (sx * sx + sy * sy)  # R33 of the quaternion sent: cos(phi) cos(theta)
        thrust_n = model.norm_to_newtons(thrust32)
        u_applied = thrust_n * tilt_factor

        self._prev_thrust_norm = thrust32
        self._prev_tilt_factor = tilt_factor
        self._prev_u_applied_n = u_applied
        self._prev_vz_up = vz_up
        self._last_time_s = time_s
        self._started = True
        return ControlOutput(
            valid=True,
            reason="",
            time_s=time_s,
            q_ned_frd=(sw, sx, sy, sz),
            thrust_norm=thrust32,
            roll_sp_rad=phi,
            pitch_sp_rad=theta,
            yaw_sp_rad=cmd.yaw_sp_rad,
            u_bar_n=cmd.u_bar_n,
            d_hat_n=d_hat,
            d_f_n=d_f,
            u1_n=u1,
            thrust_n=thrust_n,
            u_applied_n=u_applied,
            e_x_m=cmd.e_pos_m[0],
            e_y_m=cmd.e_pos_m[1],
            e_z_m=cmd.e_pos_m[2],
            e_vz_m_s=cmd.e_vel_m_s[2],
            hover_thrust_norm=hover,
            observer_active=active,
            saturated=tc.saturated or cmd.tilt_limited or cmd.accel_limited,
            z_m=z_up,
            vz_m_s=vz_up,
        )
