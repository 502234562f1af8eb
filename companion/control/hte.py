"""Hover-thrust estimator: a port of PX4's ``mc_hover_thrust_estimator`` (EKF and module logic).

Three layers, all pure (no I/O):

:class:`ZeroOrderHoverThrustEkf`
    PX4's one-state EKF (``zero_order_hover_thrust_ekf.hpp/.cpp``). The state is the hover
    thrust ``Th`` (normalised), a random walk; the measurement is the vertical acceleration (up
    positive) predicted from the vertical thrust ``T`` (up positive)::

        a_z = g T / Th - g,          H = d a_z / d Th = -g T / Th^2

    predict ``P += Q dt^2``; innovation variance ``max(H^2 P + R s, R s)`` (``s`` the squared
    measurement-noise scale); test ratio ``innov^2 / (gate^2 var)``; a passing sample updates
    ``Th`` (clamped to the module's range) and ``P`` (clamped to [1e-10, 1]); a failing sample
    while the low-passed signed test ratio is beyond 0.2 bumps ``P += 1e3 Q dt^2``. The
    measurement noise ``R`` is learned from the de-biased residual
    (``R = (1 - a) R + a (res^2 + H^2 P)``, time constant 2 s, clamped to [1, 400]); the residual
    and signed-ratio low passes have a 1 s time constant.
:class:`MulticopterHoverThrustEstimator`
    PX4's module around the EKF (``MulticopterHoverThrustEstimator.hpp/.cpp``): it runs on each
    ``vehicle_local_position`` sample with ``dt`` from consecutive timestamps (samples with
    ``dt`` outside (0.001, 1) s are not used), fuses only while armed and "in air" (land
    detector not ``landed`` *and* ``dist_bottom`` above 1 m once since the last landing - PX4's
    guard against the land detector clearing ``landed`` while still touching the ground, and its
    only ground-effect protection: the module never reads ``in_ground_effect``), scales the
    measurement noise with ``|vz|`` above ``HTE_VZ_THR`` and ``|v_xy|`` above ``HTE_VXY_THR``,
    clamps the estimate to ``MPC_THR_HOVER +- HTE_THR_RANGE``, and reports validity
    (``P < 0.001``, plus a passing test ratio to *become* valid, held for 2 s by a hysteresis).
    While disarmed it resets to ``MPC_THR_HOVER``; when landed (still armed) it stops fusing and
    goes invalid but keeps its estimate, exactly as PX4 does.
:class:`HoverThrustEstimator`
    The project's older interface (used by the control pipeline and the replay of companion
    recordings): the caller gates and supplies ``dt`` itself; each call predicts, sets the
    speed-scaled noise, fuses and updates the validity with PX4's rules.

Versions: the EKF and the module logic above are the same in PX4 v1.13 to v1.17 (the logs of
``/work/shared/logs/flights``); what changed is where the thrust comes from. v1.13 takes the
world-frame setpoint ``vehicle_local_position_setpoint.thrust[2]``; from v1.14 on the module
rotates the body thrust setpoint minus the allocator's unallocated thrust
(``vehicle_thrust_setpoint.xyz - control_allocator_status.unallocated_thrust``) with the attitude
(see :func:`thrust_up_from_body`). Older firmware (v1.11/v1.12) fused only for ``|vz| < 2 m/s``
and had no range parameter; that variant is not modelled.

PX4 computes in float32; this port uses float64 (differences ~1e-7, far below anything logged).
References: PX4-Autopilot ``src/modules/mc_hover_thrust_estimator/`` (files named above,
``module.yaml``/``hover_thrust_estimator_params.c`` for the parameters, ``lib/hysteresis``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["HteParams", "HteStatus", "Hysteresis", "HoverThrustEstimator", "MulticopterHoverThrustEstimator",
           "ZeroOrderHoverThrustEkf", "thrust_up_from_body"]

_G = 9.80665  # PX4's CONSTANTS_ONE_G, m/s^2
_LPF_TIME_CONSTANT_S = 1.0
_NOISE_LEARNING_TIME_CONSTANT_S = 2.0
_VALID_HYSTERESIS_S = 2.0
_VALID_VAR_MAX = 0.001
_IN_AIR_DIST_BOTTOM_M = 1.0
_DT_MIN_S, _DT_MAX_S = 0.001, 1.0


@dataclass(frozen=True)
class HteParams:
    """Parameters of the hover-thrust estimator (PX4 names in brackets, PX4 defaults).

    Attributes
    ----------
    ht_noise_1_s : float
        Hover thrust process noise [HTE_HT_NOISE]. Default 0.0036, range [0.0001, 1],
        normalised thrust / s.
    acc_gate_sd : float
        Innovation gate [HTE_ACC_GATE]. Default 3.0, range [1, 10], standard deviations.
    ht_err_init_norm : float
        Initial 1-sigma hover thrust uncertainty [HTE_HT_ERR_INIT]. Default 0.1, range [0, 1],
        normalised thrust.
    thr_range_norm : float
        Maximum deviation of the estimate from MPC_THR_HOVER [HTE_THR_RANGE]. Default 0.2,
        range [0.01, 0.4], normalised thrust.
    vxy_thr_m_s : float
        Horizontal speed above which the measurement noise grows linearly [HTE_VXY_THR].
        Default 10.0, range [1, 20], m/s.
    vz_thr_m_s : float
        Vertical speed above which the measurement noise grows linearly [HTE_VZ_THR].
        Default 2.0, range [1, 10], m/s.
    accel_var_init_m2_s4 : float
        Measurement noise variance the EKF starts from and resets to (PX4: the constant 5 in
        ``resetAccelNoise``, not a parameter). Default 5.0, range [1, 400], (m/s^2)^2.
    """

    ht_noise_1_s: float = 0.0036
    acc_gate_sd: float = 3.0
    ht_err_init_norm: float = 0.1
    thr_range_norm: float = 0.2
    vxy_thr_m_s: float = 10.0
    vz_thr_m_s: float = 2.0
    accel_var_init_m2_s4: float = 5.0

    def __post_init__(self) -> None:
        checks = (
            ("ht_noise_1_s", 0.0001, 1.0),
            ("acc_gate_sd", 1.0, 10.0),
            ("ht_err_init_norm", 0.0, 1.0),
            ("thr_range_norm", 0.01, 0.4),
            ("vxy_thr_m_s", 1.0, 20.0),
            ("vz_thr_m_s", 1.0, 10.0),
            ("accel_var_init_m2_s4", 1.0, 400.0),
        )
        for name, lo, hi in checks:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo <= v <= hi):
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")

    @classmethod
    def from_px4(cls, params: dict[str, float]) -> "HteParams":
        """From a PX4 parameter table (``HTE_*`` names); missing ones take PX4's defaults."""
        names = {"HTE_HT_NOISE": "ht_noise_1_s", "HTE_ACC_GATE": "acc_gate_sd", "HTE_HT_ERR_INIT": "ht_err_init_norm",
                 "HTE_THR_RANGE": "thr_range_norm", "HTE_VXY_THR": "vxy_thr_m_s", "HTE_VZ_THR": "vz_thr_m_s"}
        return cls(**{attr: float(params[px4]) for px4, attr in names.items() if px4 in params})


@dataclass(frozen=True)
class HteStatus:
    """Result of one estimator update (PX4's ``hover_thrust_estimate`` fields).

    Attributes
    ----------
    hover_thrust_norm : float
        Estimate (normalised thrust).
    hover_thrust_var : float
        Its variance.
    innov_m_s2, innov_var : float
        Innovation (m/s^2) and its variance ((m/s^2)^2).
    innov_test_ratio : float
        Normalised innovation squared over gate squared (< 1 passes).
    accel_noise_var : float
        Learned measurement noise variance, (m/s^2)^2.
    valid : bool
        PX4's validity flag (with its 2 s hysteresis).
    fused : bool
        Whether this sample was fused (passed the gate).
    """

    hover_thrust_norm: float
    hover_thrust_var: float
    innov_m_s2: float
    innov_var: float
    innov_test_ratio: float
    accel_noise_var: float
    valid: bool
    fused: bool


def _clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


class ZeroOrderHoverThrustEkf:
    """PX4's ``ZeroOrderHoverThrustEkf`` (see the module docstring for the equations).

    Construction gives PX4's in-class defaults: hover thrust 0.5, range [0.1, 0.9], gate 3,
    state variance 0.01, process variance 12.5e-6 / s^2, measurement variance 5, scale 1,
    ``dt`` 0.02 s. The setters are PX4's (``set_hover_thrust`` clamps to [0.1, 0.9]; the noise
    setters take standard deviations and square them).
    """

    def __init__(self) -> None:
        self._hover_thr = 0.5
        self._hover_thr_min = 0.1
        self._hover_thr_max = 0.9
        self._gate_size = 3.0
        self._state_var = 0.01
        self._process_var = 12.5e-6
        self._acc_var = 5.0
        self._acc_var_scale = 1.0
        self._dt_s = 0.02
        self._innov = 0.0
        self._innov_var = 0.0
        self._innov_test_ratio = 0.0
        self._residual_lpf = 0.0
        self._signed_innov_test_ratio_lpf = 0.0

    # --- setters (PX4's) -------------------------------------------------------------------
    def reset_accel_noise(self, accel_var_m2_s4: float = 5.0) -> None:
        """Measurement noise variance back to its initial value (PX4: 5)."""
        self._acc_var = float(accel_var_m2_s4)

    def set_hover_thrust(self, hover_thrust_norm: float) -> None:
        self._hover_thr = _clamp(float(hover_thrust_norm), 0.1, 0.9)

    def set_process_noise_std(self, process_noise_1_s: float) -> None:
        self._process_var = float(process_noise_1_s) ** 2

    def set_measurement_noise_scale(self, scale: float) -> None:
        self._acc_var_scale = float(scale) ** 2

    def set_hover_thrust_std(self, hover_thrust_std_norm: float) -> None:
        self._state_var = float(hover_thrust_std_norm) ** 2

    def set_accel_innov_gate(self, gate_sd: float) -> None:
        self._gate_size = float(gate_sd)

    def set_min_hover_thrust(self, hover_thrust_min_norm: float) -> None:
        self._hover_thr_min = float(hover_thrust_min_norm)

    def set_max_hover_thrust(self, hover_thrust_max_norm: float) -> None:
        self._hover_thr_max = float(hover_thrust_max_norm)

    # --- getters ---------------------------------------------------------------------------
    @property
    def hover_thrust_norm(self) -> float:
        return self._hover_thr

    @property
    def hover_thrust_var(self) -> float:
        return self._state_var

    @property
    def innov_m_s2(self) -> float:
        return self._innov

    @property
    def innov_var(self) -> float:
        return self._innov_var

    @property
    def innov_test_ratio(self) -> float:
        return self._innov_test_ratio

    @property
    def accel_noise_var(self) -> float:
        return self._acc_var

    # --- filter ----------------------------------------------------------------------------
    def predict(self, dt_s: float) -> None:
        """Covariance prediction over ``dt_s`` (the state is constant): ``P += Q dt^2``."""
        self._state_var += self._process_var * dt_s * dt_s
        self._dt_s = dt_s

    def _predicted_accel(self, thrust_up_norm: float) -> float:
        return _G * thrust_up_norm / self._hover_thr - _G

    def fuse_accel_z(self, accel_up_m_s2: float, thrust_up_norm: float) -> bool:
        """Fuse one vertical acceleration (up positive, m/s^2) with the thrust (up positive).

        Returns
        -------
        bool
            True when the sample passed the innovation gate and updated the state.
        """
        h = -_G * thrust_up_norm / (self._hover_thr * self._hover_thr)
        r = self._acc_var * self._acc_var_scale
        innov_var = max(h * self._state_var * h + r, r)
        innov = accel_up_m_s2 - self._predicted_accel(thrust_up_norm)
        gain = self._state_var * h / innov_var
        ratio = innov * innov / (self._gate_size * self._gate_size * innov_var)
        residual = innov
        fused = ratio < 1.0
        if fused:
            self._hover_thr = _clamp(self._hover_thr + gain * innov, self._hover_thr_min, self._hover_thr_max)
            self._state_var = _clamp((1.0 - gain * h) * self._state_var, 1e-10, 1.0)
            residual = accel_up_m_s2 - self._predicted_accel(thrust_up_norm)  # the state moved
        elif abs(self._signed_innov_test_ratio_lpf) > 0.2:
            # Rejected on one side for a while: the hover thrust jumped (or the EKF diverges).
            self._state_var += 1e3 * self._process_var * self._dt_s * self._dt_s
        dt = self._dt_s
        alpha = dt / (_LPF_TIME_CONSTANT_S + dt)
        signed_ratio = math.copysign(ratio, innov) if innov != 0.0 else 0.0  # matrix::sign(0) == 0
        self._residual_lpf = (1.0 - alpha) * self._residual_lpf + alpha * residual
        self._signed_innov_test_ratio_lpf = ((1.0 - alpha) * self._signed_innov_test_ratio_lpf
                                             + alpha * _clamp(signed_ratio, -1.0, 1.0))
        alpha_r = dt / (_NOISE_LEARNING_TIME_CONSTANT_S + dt)
        res_no_bias = residual - self._residual_lpf
        self._acc_var = _clamp((1.0 - alpha_r) * self._acc_var
                               + alpha_r * (res_no_bias * res_no_bias + h * self._state_var * h), 1.0, 400.0)
        self._innov, self._innov_var, self._innov_test_ratio = innov, innov_var, ratio
        return fused


class Hysteresis:
    """PX4's ``systemlib::Hysteresis`` (``lib/hysteresis``): a boolean that changes only after the
    requested state has been held for the configured time (0 s = immediately).

    Parameters
    ----------
    initial : bool
    time_from_false_s, time_from_true_s : float
        Hold time before a false -> true (true -> false) change takes effect, s. Default 0.
    """

    def __init__(self, initial: bool = False, *, time_from_false_s: float = 0.0, time_from_true_s: float = 0.0) -> None:
        self.state = bool(initial)
        self._requested = bool(initial)
        self._t_change_s = 0.0
        self.time_from_false_s = float(time_from_false_s)
        self.time_from_true_s = float(time_from_true_s)

    def set_state_and_update(self, new_state: bool, now_s: float) -> bool:
        """Request ``new_state`` at time ``now_s`` and apply it if held long enough; returns the state."""
        if new_state != self.state:
            if new_state != self._requested:
                self._requested = new_state
                self._t_change_s = now_s
        else:
            self._requested = self.state
        if self._requested != self.state:
            hold = self.time_from_true_s if self.state else self.time_from_false_s
            if now_s - self._t_change_s >= hold:
                self.state = self._requested
        return self.state


def _noise_scale(params: HteParams, vz_m_s: float, speed_xy_m_s: float) -> float:
    """PX4's drag / prop-wash guard: ``max(|vz| - HTE_VZ_THR + 1, |vxy| - HTE_VXY_THR + 1, 1)``."""
    coeff_z = max(abs(vz_m_s) - params.vz_thr_m_s + 1.0, 1.0)
    coeff_xy = max(speed_xy_m_s - params.vxy_thr_m_s + 1.0, 1.0)
    return max(coeff_xy, coeff_z)


def thrust_up_from_body(q_wxyz: tuple[float, float, float, float], thrust_body_xyz: tuple[float, float, float],
                        unallocated_body_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> float:
    """Vertical thrust (up positive) the module feeds the EKF from PX4 v1.14 on.

    ``-(R(q) (T_sp - T_unallocated))_z`` with ``T_sp`` ``vehicle_thrust_setpoint.xyz`` (body FRD,
    normalised), ``T_unallocated`` ``control_allocator_status.unallocated_thrust`` and ``q`` the
    ``vehicle_attitude`` quaternion (w, x, y, z; body to NED).
    """
    w, x, y, z = (float(c) for c in q_wxyz)
    tx, ty, tz = (float(a) - float(b) for a, b in zip(thrust_body_xyz, unallocated_body_xyz))
    r31 = 2.0 * (x * z - w * y)
    r32 = 2.0 * (y * z + w * x)
    r33 = w * w - x * x - y * y + z * z
    return -(r31 * tx + r32 * ty + r33 * tz)


class MulticopterHoverThrustEstimator:
    """PX4's ``MulticopterHoverThrustEstimator`` module logic on explicit inputs.

    Feed it in time order: :meth:`set_armed` (``vehicle_status``), :meth:`set_landed`
    (``vehicle_land_detected``) whenever those change, and :meth:`update_local_position` for every
    ``vehicle_local_position`` sample (PX4 runs the module on that topic's callback).

    Parameters
    ----------
    params : HteParams, optional
        ``HTE_*`` parameters (PX4 defaults when omitted).
    mpc_thr_hover_norm : float
        MPC_THR_HOVER: the estimate's initial and reset value and the centre of its range.
        PX4 default 0.5, range [0.1, 0.8], normalised thrust.
    """

    def __init__(self, params: HteParams | None = None, *, mpc_thr_hover_norm: float = 0.5) -> None:
        if not (math.isfinite(mpc_thr_hover_norm) and 0.0 < mpc_thr_hover_norm < 1.0):
            raise ValueError(f"mpc_thr_hover_norm must be in (0, 1), got {mpc_thr_hover_norm}")
        self.params = params if params is not None else HteParams()
        self.mpc_thr_hover_norm = float(mpc_thr_hover_norm)
        p = self.params
        self.ekf = ZeroOrderHoverThrustEkf()
        self.ekf.set_process_noise_std(p.ht_noise_1_s)
        self.ekf.set_hover_thrust_std(p.ht_err_init_norm)
        self.ekf.set_accel_innov_gate(p.acc_gate_sd)
        self.range_min_norm = _clamp(self.mpc_thr_hover_norm - p.thr_range_norm, 0.0, 0.8)
        self.range_max_norm = _clamp(self.mpc_thr_hover_norm + p.thr_range_norm, 0.2, 0.9)
        self.ekf.set_min_hover_thrust(self.range_min_norm)
        self.ekf.set_max_hover_thrust(self.range_max_norm)
        self._valid_hysteresis = Hysteresis(False, time_from_false_s=_VALID_HYSTERESIS_S)
        self.armed = False
        self.landed = False
        self.in_air = False
        self.valid = False
        self._t_last_s = 0.0
        self.reset()

    def reset(self) -> None:
        """PX4's ``reset()``: estimate to MPC_THR_HOVER, variance to HTE_HT_ERR_INIT^2, noise to 5
        (the EKF's low-pass states are kept, as in PX4)."""
        self.ekf.set_hover_thrust(self.mpc_thr_hover_norm)
        self.ekf.set_hover_thrust_std(self.params.ht_err_init_norm)
        self.ekf.reset_accel_noise(self.params.accel_var_init_m2_s4)

    @property
    def hover_thrust_norm(self) -> float:
        """Current estimate."""
        return self.ekf.hover_thrust_norm

    def set_armed(self, armed: bool) -> None:
        """``vehicle_status.arming_state == ARMED``."""
        self.armed = bool(armed)

    def set_landed(self, landed: bool) -> None:
        """``vehicle_land_detected.landed``; landing clears the in-air flag."""
        self.landed = bool(landed)
        if self.landed:
            self.in_air = False

    def update_local_position(self, t_s: float, accel_z_ned_m_s2: float, *, thrust_up_norm: float | None,
                              vz_ned_m_s: float = 0.0, vx_m_s: float = 0.0, vy_m_s: float = 0.0,
                              dist_bottom_m: float = float("nan")) -> HteStatus | None:
        """One run of the module on a ``vehicle_local_position`` sample.

        Parameters
        ----------
        t_s : float
            The sample's timestamp, s (PX4's ``dt`` is the difference of consecutive ones).
        accel_z_ned_m_s2 : float
            ``az`` (NED, down positive), m/s^2; a non-finite value skips the sample as in PX4.
        thrust_up_norm : float or None
            Vertical thrust (up positive) of a *new* thrust sample (v1.13:
            ``-vehicle_local_position_setpoint.thrust[2]``; v1.14+: :func:`thrust_up_from_body`),
            or None when there is none (PX4 then predicts without fusing).
        vz_ned_m_s, vx_m_s, vy_m_s : float
            Velocity, m/s (for the measurement noise scale).
        dist_bottom_m : float
            ``dist_bottom``, m (``in_air`` needs it above 1 m once after each landing; its
            validity flag is not checked, as in PX4).

        Returns
        -------
        HteStatus or None
            The status PX4 would publish after a fusion step, else None.
        """
        if not self.landed and dist_bottom_m > _IN_AIR_DIST_BOTTOM_M:
            self.in_air = True
        dt_s = t_s - self._t_last_s
        self._t_last_s = t_s
        if self.armed and self.in_air and _DT_MIN_S < dt_s < _DT_MAX_S and math.isfinite(accel_z_ned_m_s2):
            self.ekf.predict(dt_s)
            if thrust_up_norm is None or not math.isfinite(thrust_up_norm):
                return None
            self.ekf.set_measurement_noise_scale(_noise_scale(self.params, vz_ned_m_s, math.hypot(vx_m_s, vy_m_s)))
            fused = self.ekf.fuse_accel_z(-accel_z_ned_m_s2, thrust_up_norm)
            ok = self.ekf.hover_thrust_var < _VALID_VAR_MAX
            if not self.valid:  # the test ratio need not pass all the time once valid
                ok = ok and self.ekf.innov_test_ratio < 1.0
            self.valid = self._valid_hysteresis.set_state_and_update(ok, t_s)
            return _status(self.ekf, self.valid, fused)
        self._valid_hysteresis.set_state_and_update(False, t_s)
        if not self.armed:
            self.reset()
        self.valid = False
        return None


def _status(ekf: ZeroOrderHoverThrustEkf, valid: bool, fused: bool) -> HteStatus:
    return HteStatus(hover_thrust_norm=ekf.hover_thrust_norm, hover_thrust_var=ekf.hover_thrust_var,
                     innov_m_s2=ekf.innov_m_s2, innov_var=ekf.innov_var, innov_test_ratio=ekf.innov_test_ratio,
                     accel_noise_var=ekf.accel_noise_var, valid=valid, fused=fused)


class HoverThrustEstimator:
    """The EKF with PX4's per-sample module steps, for callers that gate and time it themselves.

    Each :meth:`update` is one in-air iteration of PX4's module: predict over ``dt_s``, set the
    speed-scaled measurement noise, fuse, update the validity (2 s hysteresis on the summed
    ``dt``). Samples with ``dt_s`` outside (0.001, 1) s or non-finite inputs are skipped.

    Parameters
    ----------
    params : HteParams, optional
    hover_thrust_norm : float
        MPC_THR_HOVER: initial estimate and centre of the estimate's range. Default 0.5, range (0, 1).
    """

    def __init__(self, params: HteParams | None = None, *, hover_thrust_norm: float = 0.5) -> None:
        self._module = MulticopterHoverThrustEstimator(params, mpc_thr_hover_norm=hover_thrust_norm)
        self.params = self._module.params
        self.hover_thrust_param_norm = self._module.mpc_thr_hover_norm
        self.reset()

    def reset(self, hover_thrust_norm: float | None = None) -> None:
        """Back to the initial estimate, uncertainty and noise (PX4 does this while disarmed)."""
        m = self._module
        m.reset()
        if hover_thrust_norm is not None:
            m.ekf.set_hover_thrust(hover_thrust_norm)
        m.valid = False
        m._valid_hysteresis = Hysteresis(False, time_from_false_s=_VALID_HYSTERESIS_S)
        self._clock_s = 0.0
        self.last_test_ratio = 0.0

    @property
    def ekf(self) -> ZeroOrderHoverThrustEkf:
        """The underlying EKF."""
        return self._module.ekf

    @property
    def hover_thrust_norm(self) -> float:
        """Current estimate."""
        return self._module.ekf.hover_thrust_norm

    @property
    def valid(self) -> bool:
        """PX4's validity flag."""
        return self._module.valid

    def update(self, dt_s: float, thrust_norm: float, accel_up_m_s2: float, *,
               vel_up_m_s: float = 0.0, speed_xy_m_s: float = 0.0) -> HteStatus:
        """Predict over ``dt_s`` and fuse one vertical-acceleration sample.

        Parameters
        ----------
        dt_s : float
            Time since the previous update, s.
        thrust_norm : float
            Vertical component of the normalised thrust applied (up positive).
        accel_up_m_s2 : float
            Measured vertical acceleration, up positive, m/s^2.
        vel_up_m_s, speed_xy_m_s : float
            Vertical and horizontal speed, m/s, for the measurement de-weighting.
        """
        m = self._module
        if not (_DT_MIN_S < dt_s < _DT_MAX_S) or not (math.isfinite(thrust_norm) and math.isfinite(accel_up_m_s2)):
            return _status(m.ekf, m.valid, False)
        m.armed = m.in_air = True
        m.landed = False
        self._clock_s += dt_s
        m._t_last_s = self._clock_s - dt_s
        status = m.update_local_position(self._clock_s, -accel_up_m_s2, thrust_up_norm=thrust_norm,
                                         vz_ned_m_s=-vel_up_m_s, vx_m_s=speed_xy_m_s, dist_bottom_m=math.inf)
        assert status is not None
        self.last_test_ratio = status.innov_test_ratio
        return status
