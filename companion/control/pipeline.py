"""One control step from a telemetry sample to an attitude setpoint (pure, no I/O).

:class:`ControlPipeline` composes the frame conversion, the backstepping position loop, one
disturbance compensator (``none`` | ``cdob`` | ``hte``), an optional feed-forward force and the
thrust model. The live flight loop, the offline simulation, log replay and the learning-filter
synthesis all run this same code.

Per call of :meth:`ControlPipeline.step` (once per telemetry sample, on vehicle time):

1. Validate the sample (finite, plausible, quaternion near unit norm) and the reference; on any
   failure return ``valid=False`` with a reason and leave every internal state untouched (PX4
   keeps flying the previous setpoint, which is what the observers then assume was applied).
   Samples that are stale, duplicate or reordered (time not increasing), that jump in time by
   more than ``max_sample_gap_s`` or whose state changed more than physically possible since the
   last accepted sample are *dropped*: ``valid=False, dropped=True``, counted per kind in
   :attr:`ControlPipeline.sample_stats`. They do not count as invalid controller outputs unless
   ``max_consecutive_dropped`` follow one another. A stream that moved on (``resync_samples``
   mutually consistent dropped samples in a row) is accepted again from there.
2. Round the sample to float32 (what MAVLink carries), convert NED/FRD -> paper frame.
3. Position loop: ``u_bar, phi*, theta*, psi*``.
4. Compensator: one :class:`~companion.control.compensators.Compensator` strategy built from
   ``observer`` (``none`` | ``cdob`` | ``hte`` | ``indi``; see :mod:`companion.control.compensators`
   and :mod:`companion.control.indi`), fed a :class:`~companion.control.compensators.StepInput`
   with the measured sample interval and what was *actually sent* over the previous period:
   ``u_applied = ThrustModel.norm_to_newtons(float32(thrust_norm_prev)) * R33(float32(q_prev))``,
   the vertical component (z up) of the commanded thrust after saturation and the float32 round
   trip (log replay therefore reproduces ``d_hat`` exactly from the logged setpoints).
   ``u1 = u_bar - correction - d_f + liftoff_assist``; the compensator's hover thrust feeds the
   thrust model. The compensator acts only while ``observer_enabled`` and the height is at least
   ``observer_min_height_m`` (its filters keep running; switching in is bumpless). Below that
   height the :class:`~companion.control.compensators.LiftoffAssist` spools up (not for ``none``).
5. ``thrust_n = u1 / (cos phi* cos theta*)`` (tilt compensation, optional), normalised and
   clipped; the quaternion NED->FRD of ``(phi*, theta*, psi*)``.

A valid output is always finite, a unit quaternion, thrust in [min, max] within [0, 1] and tilt
within the baseline's ``max_tilt_rad``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np

from companion.control import step_kernel as sk
from companion.control.baseline import BacksteppingPositionController, BaselineParams, Reference
from companion.control.compensators import (Compensator, DobCompensator, LiftoffAssist,
                                            NoCompensator, Px4HoverThrustCompensator, StepInput)
from companion.control.dob import ConventionalDob, DobParams
from companion.control.hte import HoverThrustEstimator, HteParams
from companion.control.indi import IndiCompensator, IndiParams
from companion.control.settings import OBSERVERS, PipelineConfig, SafetyLimits, VehicleModel
from companion.control.thrust import ThrustLimits, ThrustModel

__all__ = ["VehicleModel", "SafetyLimits", "PipelineConfig", "VehicleSample", "ControlOutput", "ControlPipeline",
           "SampleStats", "OBSERVERS", "MODES", "MODE_DOB", "config_for_mode"]

log = logging.getLogger(__name__)

#: Longest link round trip the observers can be aligned to (s): PipelineConfig.link_delay_s's bound.
_MAX_LINK_DELAY_S = 0.5

_NAN = float("nan")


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
    accel_ned_m_s2 : tuple of 3 float or None
        Kinematic acceleration (gravity removed), NED, m/s^2, when the telemetry carries one
        (HIGHRES_IMU / SCALED_IMU rotated with the attitude, or the stub's estimate); None: none.
    """

    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float]
    q_ned_frd: tuple[float, float, float, float]
    accel_ned_m_s2: tuple[float, float, float] | None = None

    @classmethod
    def from_estimate(cls, est: object) -> "VehicleSample":
        """From any object with ``pos_ned_m``, ``vel_ned_m_s``, ``q_ned_frd`` (e.g. the stub's EstimateSample)."""
        p, v, q = est.pos_ned_m, est.vel_ned_m_s, est.q_ned_frd  # type: ignore[attr-defined]
        a = getattr(est, "accel_ned_m_s2", None)
        return cls((float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2])),
                   (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                   None if a is None else (float(a[0]), float(a[1]), float(a[2])))


class ControlOutput(NamedTuple):
    """One step's setpoint and the signals to record (paper frame, z up, N, unless named).

    Immutable (a named tuple: built once per step on the control path, where a frozen
    dataclass's field-by-field construction cost a fifth of the step); read it by name.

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
    az_m_s2 : float
        Measured vertical acceleration used (z up; NaN if the telemetry has none).
    dt_s : float
        Measured interval since the previous accepted sample, s.
    dropped : bool
        The sample was dropped (stale, duplicate, reordered, time jump, implausible): not a
        controller failure; ``reason`` says which.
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
    az_m_s2: float = _NAN
    dt_s: float = _NAN
    dropped: bool = False


@dataclass
class SampleStats:
    """Telemetry samples dropped by :class:`ControlPipeline`, per kind (see the module docstring).

    Attributes
    ----------
    accepted, duplicate, reordered, time_jump, implausible, resyncs : int
        Counts since the last reset; ``resyncs`` counts streams accepted again after a jump.
    """

    accepted: int = 0
    duplicate: int = 0
    reordered: int = 0
    time_jump: int = 0
    implausible: int = 0
    resyncs: int = 0

    @property
    def dropped(self) -> int:
        """All dropped samples."""
        return self.duplicate + self.reordered + self.time_jump + self.implausible


def _invalid(time_s: float, reason: str, dropped: bool = False) -> ControlOutput:
    n = _NAN
    return ControlOutput(False, reason, time_s, (n, n, n, n), n, n, n, n, n, n, n, n, n, n, n, n, n, n, n, False, False,
                         dropped=dropped)


class ControlPipeline:
    """The companion's control law, stepped once per telemetry sample.

    Parameters
    ----------
    config : PipelineConfig
        Defaults if omitted.
    warm : bool
        Compile (or load from numba's cache) the compiled steps now (default True). False for a
        pipeline that only lends its blocks (the learning-filter synthesis reads its DOB and
        baseline, :func:`companion.control.learning.flight_tracking_loop`): loading them cost the
        synthesis about 0.3 s; such a pipeline compiles them on its first step.
    """

    def __init__(self, config: PipelineConfig | None = None, *, warm: bool = True) -> None:
        self.config = cfg = config if config is not None else PipelineConfig()
        v = cfg.vehicle
        self.thrust_model = ThrustModel(v.mass_kg, v.hover_thrust_norm, v.gravity_m_s2, limits=cfg.thrust_limits)
        self.compensator: Compensator = self._build_compensator(cfg, warm)
        baseline = self.compensator.baseline_params(cfg.baseline)
        self.baseline = BacksteppingPositionController(baseline, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2)
        # The DOB the learning-filter synthesis models (the compensator's own in ``cdob``).
        comp = self.compensator
        self.dob = comp.dob if isinstance(comp, DobCompensator) else ConventionalDob(
            cfg.dob, mass_kg=v.mass_kg, sample_time_s=cfg.sample_time_s, gravity_m_s2=v.gravity_m_s2, warm=warm)
        self._weight_n = v.mass_kg * v.gravity_m_s2
        self.liftoff = LiftoffAssist(cfg.liftoff, weight_n=self._weight_n)
        self._use_liftoff = cfg.observer != "none"
        self._link_delay_s = self._align_s = 0.0
        self.set_link_delay(self.config.link_delay_s)
        # commands remembered for the link alignment: _MAX_LINK_DELAY_S of them plus a margin
        self._u_history_len = int(math.ceil(_MAX_LINK_DELAY_S / self.config.sample_time_s)) + 4
        # The compiled step's parameters, reference, outputs (companion.control.step_kernel).
        self._params = sk.pack_params(self.baseline, self.thrust_model, self.liftoff, cfg.safety,
                                      sample_time_s=cfg.sample_time_s, observer_min_height_m=cfg.observer_min_height_m,
                                      tilt_compensation=cfg.baseline.tilt_compensation, use_liftoff=self._use_liftoff)
        #: The screen's state: the last accepted sample, a candidate stream (step_kernel.S_*).
        self._screen_state = np.zeros(sk.N_SCREEN)
        self._ref = np.zeros(sk.N_REF)
        self._ref_of: Reference | None = None
        self._out = np.zeros(sk.N_OUT)
        #: The conventional DOB runs inside the compiled step; other compensators between its halves.
        self._fused = isinstance(comp, DobCompensator)
        if warm:
            self._warm_kernels()
        self.reset()

    def _warm_kernels(self) -> None:
        """Compile (or load from numba's cache) the step's kernels now, on scratch copies, not on a
        flight's first sample (a cold compile takes tens of seconds on a slow board, once)."""
        p, st, r, o = self._params.copy(), np.zeros(sk.N_SCREEN), self._ref.copy(), self._out.copy()
        sample = (0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        sk.accept_kernel(p, st, r, o, 0.0, *sample, True, True)
        sk.front_kernel(p, r, o, *sample)
        sk.back_kernel(p, r, o, 0.0, 0.5, 0.01, True, True, 0.0, 0.0)
        comp = self.compensator
        if self._fused:
            args = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in comp.kernel_args())
            sk.cdob_sample_kernel(p, st, r, o, 0.0, *sample, True, True, _NAN, 0.0, 0.0, 11.0, 0.5, *args)

    @staticmethod
    def _build_compensator(cfg: PipelineConfig, warm: bool) -> Compensator:
        v = cfg.vehicle
        if cfg.observer == "cdob":
            return DobCompensator(cfg.dob, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2, sample_time_s=cfg.sample_time_s,
                                  hover_thrust_norm=v.hover_thrust_norm, max_bridge_s=cfg.safety.max_sample_gap_s,
                                  warm=warm)
        if cfg.observer == "hte":
            return Px4HoverThrustCompensator(cfg.hte, cfg.px4_z, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2,
                                             hover_thrust_norm=v.hover_thrust_norm)
        if cfg.observer == "indi":
            return IndiCompensator(cfg.indi, mass_kg=v.mass_kg, gravity_m_s2=v.gravity_m_s2,
                                   motor_time_constant_s=v.motor_time_constant_s, hover_thrust_norm=v.hover_thrust_norm)
        return NoCompensator(v.hover_thrust_norm)

    @property
    def hte(self):
        """The hover-thrust estimator of the ``hte`` compensator (a fresh one otherwise, for replay)."""
        comp = self.compensator
        if isinstance(comp, Px4HoverThrustCompensator):
            return comp.hte
        return HoverThrustEstimator(self.config.hte, hover_thrust_norm=self.config.vehicle.hover_thrust_norm)

    @property
    def link_delay_s(self) -> float:
        """The round trip (s) the observers currently assume (see :meth:`set_link_delay`)."""
        return self._link_delay_s

    def set_link_delay(self, round_trip_s: float) -> None:
        """Assume this link round trip (s) from the next sample on (a live flight's measured one).

        Non-finite or negative values are ignored; values are capped at what the history holds.
        """
        if math.isfinite(round_trip_s) and round_trip_s >= 0.0:
            self._link_delay_s = min(float(round_trip_s), _MAX_LINK_DELAY_S)
            self._align_s = max(0.0, self._link_delay_s - self.config.link_delay_free_s)

    def _applied_before(self, t_s: float) -> tuple[float, float]:
        """(vertical force N, vertical normalised thrust) of the newest command for a sample at or
        before ``t_s`` (the oldest one held if none is that old)."""
        hist = self._u_history
        for i in range(len(hist) - 1, -1, -1):
            entry = hist[i]
            if entry[0] <= t_s:
                return entry[1], entry[2]
        if hist:
            return hist[0][1], hist[0][2]
        return self._prev_u_applied_n, self._prev_thrust_norm * self._prev_tilt_factor

    def reset(self) -> None:
        """Forget all history (the next valid sample re-initialises the compensator in hover)."""
        st = self._screen_state
        st[:] = 0.0
        st[sk.S_LAST_T] = _NAN
        self._prev_thrust_norm = self.thrust_model.hover_thrust_norm
        self._prev_tilt_factor = 1.0
        self._prev_u_applied_n = self._weight_n
        # (sample time s, applied vertical force N, vertical normalised thrust) of recent commands,
        # for pairing samples with what the vehicle flew when the link has a round trip.
        self._u_history: deque[tuple[float, float, float]] = deque(maxlen=self._u_history_len)
        self._dropped_run = 0
        self.sample_stats = SampleStats()
        self.compensator.reset()
        self.liftoff.reset()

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
        try:
            p, v, q = sample.pos_ned_m, sample.vel_ned_m_s, sample.q_ned_frd
            if len(p) != 3 or len(v) != 3 or len(q) != 4:
                raise ValueError("malformed sample")
            pn, pe, pd = float(p[0]), float(p[1]), float(p[2])
            vn, ve, vd = float(v[0]), float(v[1]), float(v[2])
            qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
        except (TypeError, ValueError, AttributeError):
            return self._refuse(time_s, "malformed sample")
        return self.step_floats(time_s, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, sample.accel_ned_m_s2, reference,
                                feedforward_n, observer_enabled=observer_enabled)

    def skip(self, time_s: float, reason: str) -> ControlOutput:
        """Pass over a sample without stepping (no state changes): a dropped output.

        For samples the flight loop judges unusable before the pipeline sees them (decoded too
        late after a stall of the loop: :mod:`companion.sample_lateness`). The next sample stepped
        finds the gap and bridges it as it bridges lost packets.
        """
        log.debug("sample at t=%s skipped: %s", time_s, reason)
        return _invalid(float(time_s), reason, dropped=True)

    @staticmethod
    def _refuse(time_s: object, reason: str) -> ControlOutput:
        log.debug("no setpoint at t=%s: %s", time_s, reason)
        return _invalid(float(time_s) if isinstance(time_s, (int, float)) else _NAN, reason)

    def step_floats(
        self,
        time_s: float,
        pn: float, pe: float, pd: float,
        vn: float, ve: float, vd: float,
        qw: float, qx: float, qy: float, qz: float,
        accel_ned_m_s2: tuple[float, float, float] | None,
        reference: Reference,
        feedforward_n: float = 0.0,
        *,
        observer_enabled: bool = True,
    ) -> ControlOutput:
        """:meth:`step` on a sample given as floats (the core :meth:`step` calls; the in-process
        simulation calls it directly and skips building a :class:`VehicleSample`).

        Parameters
        ----------
        pn, pe, pd, vn, ve, vd, qw, qx, qy, qz : float
            ``VehicleSample.pos_ned_m``, ``vel_ned_m_s`` and ``q_ned_frd`` as floats.
        accel_ned_m_s2 : tuple of 3 float or None
            ``VehicleSample.accel_ned_m_s2``.
        time_s, reference, feedforward_n, observer_enabled
            As for :meth:`step`.
        """
        try:
            t = float(time_s)
            pn, pe, pd, vn, ve, vd = float(pn), float(pe), float(pd), float(vn), float(ve), float(vd)
            qw, qx, qy, qz = float(qw), float(qx), float(qy), float(qz)
        except (TypeError, ValueError):
            return self._refuse(time_s, "malformed sample")
        if reference is self._ref_of:
            ref_reason = ""
        elif not isinstance(reference, Reference):
            ref_reason = "reference not a Reference"
        elif not reference.is_finite():
            ref_reason = "reference not finite"
        else:  # frozen: finite once, finite for good
            ref_reason = ""
            sk.pack_reference(reference, self._ref)
            self._ref_of = reference
        cfg = self.config
        acc = accel_ned_m_s2
        az_up = -float(acc[2]) if acc is not None and math.isfinite(acc[2]) else _NAN
        try:
            d_f = float(feedforward_n)
        except (TypeError, ValueError):
            d_f = 0.0
        if not math.isfinite(d_f):
            d_f = 0.0
        st = self._screen_state
        first = st[sk.S_STARTED] == 0.0
        if self._align_s >= 0.5 * cfg.sample_time_s and not first:  # rounded to whole periods
            u_prev_n, thrust_prev = self._applied_before(st[sk.S_LAST_T] - self._align_s + 0.5 * cfg.sample_time_s)
        else:
            u_prev_n, thrust_prev = self._prev_u_applied_n, self._prev_thrust_norm * self._prev_tilt_factor
        p, r, o, comp = self._params, self._ref, self._out, self.compensator
        enabled, ref_ok = bool(observer_enabled), not ref_reason
        if self._fused and comp.started:
            code = sk.cdob_sample_kernel(p, st, r, o, t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, ref_ok, enabled, az_up,
                                         self.liftoff.force_n, d_f, float(u_prev_n), comp.hover_thrust_norm,
                                         *comp.kernel_args())
            flags, code = code >> sk.FLAG_SHIFT, code & ((1 << sk.FLAG_SHIFT) - 1)
        else:
            code = sk.accept_kernel(p, st, r, o, t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, ref_ok, enabled)
            flags = -1
        if code >= sk.FIRST_REFUSED:
            return self._not_stepped(time_s, code, ref_reason)
        self._dropped_run = 0
        stats = self.sample_stats
        stats.accepted += 1
        if code == sk.OK_RESYNC:
            stats.resyncs += 1
        sample = o[sk.O_SAMPLE:sk.O_SAMPLE + 10].tolist()
        z_up, vz_up = -sample[2], -sample[5]
        dt, active = float(o[sk.O_DT]), bool(o[sk.O_ACTIVE])
        if flags >= 0:  # the DOB was stepped inside the kernel
            comp.end(flags, vz_up)
            hover = comp.hover_thrust_norm
            d_hat = float(o[sk.O_CORRECTION])
        else:
            sk.front_kernel(p, r, o, *sample)
            vn32, ve32 = sample[3], sample[4]
            cout = comp.update(StepInput(time_s, dt, z_up, vz_up, az_up, math.hypot(vn32, ve32), u_prev_n, thrust_prev,
                                         float(o[sk.O_EZ]), float(o[sk.O_EVZ]), active, first))
            hover, d_hat = cout.hover_thrust_norm, cout.d_hat_n
            sk.back_kernel(p, r, o, float(cout.correction_n), float(hover), dt, active, enabled, self.liftoff.force_n,
                           d_f)
        (u_bar, phi, theta, ex, ey, ez, _, _, evz, tilt_limited, accel_limited, _, _, _, assist, u1, thrust32, sw, sx,
         sy, sz, thrust_n, u_applied, thrust_saturated, tilt_factor) = o[:sk.O_DT].tolist()
        self.liftoff.force_n = assist

        self._prev_thrust_norm = thrust32
        self._prev_tilt_factor = tilt_factor
        self._prev_u_applied_n = u_applied
        self._u_history.append((time_s, u_applied, thrust32 * tilt_factor))
        st[sk.S_LAST_T], st[sk.S_LAST_Z], st[sk.S_LAST_VZ], st[sk.S_STARTED] = t, z_up, vz_up, 1.0
        return ControlOutput(True, "", time_s, (sw, sx, sy, sz), thrust32, phi, theta, reference.yaw_rad, u_bar, d_hat,
                             d_f, u1, thrust_n, u_applied, ex, ey, ez, evz, hover, active,
                             bool(thrust_saturated or tilt_limited or accel_limited), z_up, vz_up, az_up, dt)

    def _not_stepped(self, time_s: object, code: int, ref_reason: str) -> ControlOutput:
        """The output of a sample the checks refused or the screen dropped (counted), by its code."""
        if code < sk.FIRST_DROPPED:
            return self._refuse(time_s, ref_reason if code == sk.REFUSED_REFERENCE else _REFUSED[code])
        reason, kind = _DROPPED[code]
        st = self.sample_stats
        setattr(st, kind, getattr(st, kind) + 1)
        self._dropped_run += 1
        log.debug("sample at t=%s dropped: %s", time_s, reason)
        return _invalid(time_s, reason, dropped=self._dropped_run <= self.config.safety.max_consecutive_dropped)


#: Reasons of the samples the checks refuse, and of those the screen drops (with their SampleStats field).
_REFUSED = {sk.REFUSED_NON_FINITE: "non-finite state or time", sk.REFUSED_POSITION: "position out of range",
            sk.REFUSED_VELOCITY: "velocity out of range", sk.REFUSED_QUATERNION: "quaternion not unit norm",
            sk.REFUSED_REFERENCE_FAR: "reference too far from position"}
_DROPPED = {sk.DROPPED_DUPLICATE: ("duplicate sample (time not increasing)", "duplicate"),
            sk.DROPPED_REORDERED: ("stale or reordered sample (time not increasing)", "reordered"),
            sk.DROPPED_TIME_JUMP: ("time jump", "time_jump"),
            sk.DROPPED_IMPLAUSIBLE: ("implausible state change", "implausible")}


#: Compensator modes a flight can name (``companion fly --dob``, the demo, the baselines bench).
MODES = ("none", "cdob", "cdob-paper", "cdob-vel", "cdob-acc", "hte", "indi", "idob", "idob-scheduled")

#: The DOB of each ``cdob*`` mode. ``cdob-paper`` inverts the plant from the height, as the paper
#: does; ``cdob-vel`` and ``cdob-acc`` from the vertical velocity and the measured acceleration.
#: Selection rule (one rule for every variant,
#: ``python -m bench.bench_baselines --select``, the stub's default sensor noise, calibrated on a
#: real hover: docs/noise_calibration.md): for each Q shape (binomial or Butterworth poles; order
#: 2-6; type 1 to the largest the plant input allows, ``dob.max_q_type``: order - 1 on the height,
#: the order itself on the velocity and the acceleration, at most 3; 0 or 1 extra Nyquist zero) the
#: widest bandwidth (0.1 Hz steps) whose steady no-box hover thrust noise stays <= 2 % of hover on
#: EVERY one of seeds 1-5; of those the shape with the smallest box-induced peak (0.5 kg box, seed
#: 1); ``cdob`` flies the variant with the smallest peak among those meeting the budget. A second
#: condition bounds the bandwidth from the link: the 0.5 kg box must fly with 20 ms of latency each
#: way (real-time UDP flight against the stub, ``--latency-ms 20``) without the height going below
#: 0.9 m. Pairing samples with the force flown over the link's measured round trip
#: (``link_delay_s``, ``link_delay_free_s`` = 20 ms: ``python -m bench.run link_delay``) is part of
#: this DOB: paired with the previous command instead, 40 ms of round trip costs 0.7 m and 80 ms
#: crash (``python -m bench.run link_delay``; link soak: ``python -m bench.run link_soak``).
#: Measured: cdob-vel Butterworth order 3 type 3 at 1.3 Hz (worst seed 1.90 %, 8.9 mm; held-out
#: seeds 6-20: at most 1.94 %; peak |Q| 1.64). Type 3 on an order-3 Q is allowed on the velocity
#: (relative degree 1) and is what the earlier rule (type <= order - 1 for every input) missed: its
#: best there, binomial order 4 type 3 at 1.4 Hz, left 20.3 mm; next now: binomial order 3 type 3 at
#: 1.2 Hz (1.99 %, 9.0 mm), Butterworth order 2 type 2 at 2.1 Hz (15.8 mm); type 1 leaves 0.1-0.3 m
#: even at 6 Hz. cdob-paper: binomial order 4 type 3 0.7 Hz (1.78 %, 111 mm); cdob-acc meets it
#: only with type-1 shapes at 0.1-0.2 Hz, which crash with the box (types 2-3: 2.1-3.9 % at 0.1 Hz,
#: the IMU's vibration), and keeps 3.0 Hz, the rule's choice on the legacy low-vibration noise
#: (``--sensor-noise legacy``), selectable but not ``cdob``. So ``cdob`` is the velocity DOB
#: (vz is in LOCAL_POSITION_NED, so live MAVLink flights need no fallback).
MODE_DOB: dict[str, DobParams] = {
    "cdob-paper": DobParams(),
    "cdob-vel": DobParams(plant_input="velocity", q_kind="butterworth", q_order=3, q_type=3, q_bandwidth_hz=1.3),
    "cdob-acc": DobParams(plant_input="acceleration", q_bandwidth_hz=3.0, q_nyquist_zeros=1),
}
MODE_DOB["cdob"] = MODE_DOB["cdob-vel"]
#: The image-based DOB flies cdob's DOB (its plans are synthesised on that loop:
#: ``flight_tracking_loop`` models the velocity DOB's ``D`` reading vz).
MODE_DOB["idob"] = MODE_DOB["idob-scheduled"] = MODE_DOB["cdob"]


def config_for_mode(mode: str, base: PipelineConfig | None = None, **overrides: object) -> PipelineConfig:
    """The pipeline configuration a mode flies: ``base`` (defaults if None) with its observer and,
    for ``cdob*``/``idob``, its DOB (see :data:`MODE_DOB`: each variant's Q the widest whose no-box
    hover thrust noise stays <= 2 % of hover on every one of seeds 1-5, of the shapes compared the
    one with the smallest box-induced peak; ``cdob`` the variant with the smallest box-induced
    peak meeting that budget, currently the velocity DOB, Butterworth order 3 type 3 at 1.3 Hz);
    ``overrides`` are further fields.

    Raises
    ------
    ValueError
        On an unknown mode or field.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    observer = "cdob" if mode in MODE_DOB else mode
    changes: dict[str, object] = {"observer": observer}
    if mode in MODE_DOB:
        changes["dob"] = MODE_DOB[mode]
    changes.update(overrides)
    names = {f.name for f in dataclasses.fields(PipelineConfig)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise ValueError(f"unknown PipelineConfig fields: {', '.join(unknown)}")
    return dataclasses.replace(base if base is not None else PipelineConfig(), **changes)
