"""Hover-thrust estimator: the production way PX4 absorbs a payload (our own implementation).

PX4's ``mc_hover_thrust_estimator`` runs a one-state Kalman filter whose state is the hover
thrust ``Th`` (normalised). The state is a random walk; the measurement is the vertical
acceleration (up positive) predicted from the vertical component of the thrust setpoint ``T``::

    a_z = g T / Th - g,          H = d a_z / d Th = -g T / Th^2

Each update: predict ``P += q^2 dt^2`` (``q = HTE_HT_NOISE``), innovation ``a_meas - a_z``,
innovation variance ``H^2 P + R s`` (``s`` >= 1 grows with |v_z| above ``HTE_VZ_THR`` and with
|v_xy| above ``HTE_VXY_THR`` to de-weight drag-biased samples), normalised test ratio
``innov^2 / (gate^2 var)``. A passing sample updates ``Th`` (clipped to
``MPC_THR_HOVER ± HTE_THR_RANGE``) and ``P``; a long run of one-sided rejections (low-passed
signed test ratio above 0.2) bumps ``P`` so the filter can follow a real step. The measurement
noise ``R`` is learned from the bias-free residual (time constant 2 s, clipped to [1, 400]).
The estimate is *valid* once ``P < 0.001`` (and, to become valid, the test ratio passes) for
2 s (PX4's hysteresis).

Defaults are PX4's parameter defaults: HTE_HT_NOISE 0.0036 /s, HTE_ACC_GATE 3.0 SD,
HTE_HT_ERR_INIT 0.1, HTE_THR_RANGE 0.2, HTE_VXY_THR 10 m/s, HTE_VZ_THR 2 m/s. In steady hover
this filter needs roughly 10-20 s to follow a payload step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["HteParams", "HteStatus", "HoverThrustEstimator"]

_G = 9.80665  # PX4's CONSTANTS_ONE_G
_LPF_TIME_CONSTANT_S = 1.0
_NOISE_LEARNING_TIME_CONSTANT_S = 2.0
_VALID_HYSTERESIS_S = 2.0


@dataclass(frozen=True)
class HteParams:
    """Parameters of the hover-thrust estimator (PX4 names in brackets).

    Attributes
    ----------
    ht_noise_1_s : float
        Hover thrust process noise [HTE_HT_NOISE]. Default 0.0036, range [0.0001, 1], 1/s.
    acc_gate_sd : float
        Innovation gate [HTE_ACC_GATE]. Default 3.0, range [1, 10], standard deviations.
    ht_err_init_norm : float
        Initial 1-sigma uncertainty [HTE_HT_ERR_INIT]. Default 0.1, range [0, 1].
    thr_range_norm : float
        Half-width of the estimate's range around the initial value [HTE_THR_RANGE].
        Default 0.2, range [0.01, 0.4].
    vxy_thr_m_s : float
        Horizontal speed above which the measurement is de-weighted [HTE_VXY_THR].
        Default 10.0, range [1, 20], m/s.
    vz_thr_m_s : float
        Vertical speed above which the measurement is de-weighted [HTE_VZ_THR].
        Default 2.0, range [1, 10], m/s.
    accel_var_init_m2_s4 : float
        Initial measurement noise variance (PX4: 5). Default 5.0, range [1, 400], (m/s^2)^2.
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
            ("ht_noise_1_s", 0.0001, 1.0, True),
            ("acc_gate_sd", 1.0, 10.0, True),
            ("ht_err_init_norm", 0.0, 1.0, True),
            ("thr_range_norm", 0.01, 0.4, True),
            ("vxy_thr_m_s", 1.0, 20.0, True),
            ("vz_thr_m_s", 1.0, 10.0, True),
            ("accel_var_init_m2_s4", 1.0, 400.0, True),
        )
        for name, lo, hi, closed in checks:
            v = getattr(self, name)
            ok = (lo <= v <= hi) if closed else (lo < v < hi)
            if not ok:
                raise ValueError(f"{name} must be in {'[' if closed else '('}{lo}, {hi}{']' if closed else ')'}, got {v}")


@dataclass(frozen=True)
class HteStatus:
    """Result of one estimator update.

    Attributes
    ----------
    hover_thrust_norm : float
        Estimate (normalised thrust).
    hover_thrust_var : float
        Its variance.
    innov_m_s2, innov_var : float
        Innovation and its variance.
    innov_test_ratio : float
        Normalised innovation squared over gate squared (< 1 passes).
    accel_noise_var : float
        Learned measurement noise variance.
    valid : bool
        PX4's validity flag (with its 2 s hysteresis).
    fused : bool
        Whether this sample was fused.
    """

    hover_thrust_norm: float
    hover_thrust_var: float
    innov_m_s2: float
    innov_var: float
    innov_test_ratio: float
    accel_noise_var: float
    valid: bool
    fused: bool


class HoverThrustEstimator:
    """One-state Kalman filter on hover thrust (PX4's ZeroOrderHoverThrustEkf behaviour).

    Parameters
    ----------
    params : HteParams
    hover_thrust_norm : float
        The hover-thrust parameter [MPC_THR_HOVER]: initial estimate and centre of the
        estimate's range. Default 0.5, range (0, 1).
    """

    def __init__(self, params: HteParams | None = None, *, hover_thrust_norm: float = 0.5) -> None:
        if not (math.isfinite(hover_thrust_norm) and 0.0 < hover_thrust_norm < 1.0):
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {hover_thrust_norm}")
        self.params = params if params is not None else HteParams()
        p = self.params
        self.hover_thrust_param_norm = float(hover_thrust_norm)
        self._min = min(max(hover_thrust_norm - p.thr_range_norm, 0.0), 0.8)
        self._max = min(max(hover_thrust_norm + p.thr_range_norm, 0.2), 0.9)
        self._process_var = p.ht_noise_1_s * p.ht_noise_1_s
        self.reset()

    def reset(self, hover_thrust_norm: float | None = None) -> None:
        """Back to the initial estimate and uncertainty (PX4 does this while disarmed)."""
        p = self.params
        ht = self.hover_thrust_param_norm if hover_thrust_norm is None else hover_thrust_norm
        self._hover_thr = min(max(ht, 0.1), 0.9)
        self._state_var = p.ht_err_init_norm * p.ht_err_init_norm
        self._acc_var = p.accel_var_init_m2_s4
        self._residual_lpf = 0.0
        self._signed_ratio_lpf = 0.0
        self._valid = False
        self._valid_candidate_s = 0.0
        self.last_test_ratio = 0.0

    @property
    def hover_thrust_norm(self) -> float:
        """Current estimate."""
        return self._hover_thr

    @property
    def valid(self) -> bool:
        """PX4's validity flag."""
        return self._valid

    def update(
        self,
        dt_s: float,
        thrust_norm: float,
        accel_up_m_s2: float,
        *,
        vel_up_m_s: float = 0.0,
        speed_xy_m_s: float = 0.0,
    ) -> HteStatus:
        """Predict over ``dt_s`` and fuse one vertical-acceleration sample.

        Parameters
        ----------
        dt_s : float
            Time since the previous update (s). PX4 skips samples outside (0.001, 1) s; so does this.
        thrust_norm : float
            Vertical component of the normalised thrust applied (up positive).
        accel_up_m_s2 : float
            Measured vertical acceleration, up positive (m/s^2).
        vel_up_m_s, speed_xy_m_s : float
            Vertical and horizontal speed, for the measurement de-weighting.

        Returns
        -------
        HteStatus
        """
        p = self.params
        if not (0.001 < dt_s < 1.0) or not (math.isfinite(thrust_norm) and math.isfinite(accel_up_m_s2)):
            return self._status(0.0, 0.0, self.last_test_ratio, False)
        # Predict: the state is a random walk.
        self._state_var += self._process_var * dt_s * dt_s
        scale_z = max(abs(vel_up_m_s) - p.vz_thr_m_s + 1.0, 1.0)
        scale_xy = max(speed_xy_m_s - p.vxy_thr_m_s + 1.0, 1.0)
        noise_scale = max(scale_z, scale_xy) ** 2
        # Fuse.
        h = -_G * thrust_norm / (self._hover_thr * self._hover_thr)
        r = self._acc_var * noise_scale
        innov_var = max(h * h * self._state_var + r, r)
        innov = accel_up_m_s2 - (_G * thrust_norm / self._hover_thr - _G)
        gain = self._state_var * h / innov_var
        ratio = innov * innov / (p.acc_gate_sd * p.acc_gate_sd * innov_var)
        residual = innov
        fused = ratio < 1.0
        if fused:
            self._hover_thr = min(max(self._hover_thr + gain * innov, self._min), self._max)
            self._state_var = min(max((1.0 - gain * h) * self._state_var, 1e-10), 1.0)
            residual = accel_up_m_s2 - (_G * thrust_norm / self._hover_thr - _G)
        elif abs(self._signed_ratio_lpf) > 0.2:
            # Measurements rejected on one side for a while: the hover thrust really moved.
            self._state_var += 1e3 * self._process_var * dt_s
        a_lpf = dt_s / (_LPF_TIME_CONSTANT_S + dt_s)
        signed = math.copysign(min(ratio, 1.0), innov)
        self._residual_lpf = (1.0 - a_lpf) * self._residual_lpf + a_lpf * residual
        self._signed_ratio_lpf = (1.0 - a_lpf) * self._signed_ratio_lpf + a_lpf * signed
        a_noise = dt_s / (_NOISE_LEARNING_TIME_CONSTANT_S + dt_s)
        res = residual - self._residual_lpf
        self._acc_var = min(max((1.0 - a_noise) * self._acc_var + a_noise * (res * res + h * h * self._state_var), 1.0), 400.0)
        # Validity with PX4's 2 s hysteresis on becoming valid.
        candidate = self._state_var < 0.001
        if not self._valid:
            candidate = candidate and ratio < 1.0
        if candidate:
            self._valid_candidate_s += dt_s
            if self._valid_candidate_s >= _VALID_HYSTERESIS_S:
                self._valid = True
        else:
            self._valid_candidate_s = 0.0
            self._valid = False
        self.last_test_ratio = ratio
        return self._status(innov, innov_var, ratio, fused)

    def _status(self, innov: float, innov_var: float, ratio: float, fused: bool) -> HteStatus:
        return HteStatus(
            hover_thrust_norm=self._hover_thr,
            hover_thrust_var=self._state_var,
            innov_m_s2=innov,
            innov_var=innov_var,
            innov_test_ratio=ratio,
            accel_noise_var=self._acc_var,
            valid=self._valid,
            fused=fused,
        )
