"""What PX4's estimator would publish: the truth plus seeded, coloured (Gauss-Markov) errors.

Noise model (parameters in :class:`sitl_stub.params.SensorNoise`). Every channel's error ``n``
is an independent first-order Gauss-Markov process, the continuous-time
``dn = -n / tau dt + sigma sqrt(2 / tau) dW``, started from its stationary distribution
``N(0, sigma^2)`` and advanced exactly between samples::

    a = exp(-dt / tau)
    n(t + dt) = a n(t) + sigma sqrt(1 - a^2) w,   w ~ N(0, 1)

so the error's statistics do not depend on how often estimates are taken (but the draws, and
so the realisation, follow the sequence of sample times). Channels (each per axis, all
independent: the position error is not the integral of the velocity error): NED position, NED velocity, attitude (a small rotation about the FRD axes applied to the
true attitude: ``q_est = q_true * dq(n_att)``), FRD body rates, NED acceleration. The Euler
angles published are those of ``q_est``. Draws come from ``numpy.random.default_rng(seed)``,
so the same seed and the same sequence of sample times give identical estimates. The preset
``SensorNoise.none()`` returns the truth exactly and draws nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavkit.jit import kernel
from sitl_stub.attitude import quat_to_euler_kernel
from sitl_stub.params import SensorNoise

__all__ = ["EstimateSample", "EstimatorNoise", "quat_multiply", "N_EST", "estimate_kernel", "NOISE_OFF",
           "NOISE_HOLD", "NOISE_ADVANCE"]


@dataclass(frozen=True)
class EstimateSample:
    """One estimate as PX4's EKF would publish it (NED world, FRD body).

    Attributes
    ----------
    time_s : float
        Simulated time since boot, s.
    pos_ned_m, vel_ned_m_s, accel_ned_m_s2 : numpy.ndarray, shape (3,)
        Position (m), velocity (m/s) and kinematic acceleration (m/s^2, gravity removed) in NED.
    q_ned_frd : numpy.ndarray, shape (4,)
        Attitude quaternion (w, x, y, z), unit norm.
    euler_rad : numpy.ndarray, shape (3,)
        Roll, pitch, yaw of ``q_ned_frd`` (Z-Y-X), rad; yaw in [-pi, pi].
    omega_frd_rad_s : numpy.ndarray, shape (3,)
        Body rates p, q, r, rad/s.
    """

    time_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    q_ned_frd: np.ndarray
    euler_rad: np.ndarray
    omega_frd_rad_s: np.ndarray


def _quat_multiply_math(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


_quat_multiply_kernel = kernel(_quat_multiply_math)


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` of quaternions (w, x, y, z)."""
    return np.array(_quat_multiply_math(*(float(v) for v in a), *(float(v) for v in b)))


# Layout of the kinematic truth array (``kinematics`` in sitl_stub.sim) and of the estimate array.
K_EULER, K_Q, K_OMEGA, N_KIN = 0, 3, 7, 10
E_POS, E_VEL, E_ACC, E_Q, E_EULER, E_OMEGA, N_EST = 0, 3, 6, 9, 13, 16, 19


@kernel
def apply_errors(kin, pos, vel, acc, n, out):
    """Estimate array ``out`` (layout ``E_*``) from the truth and the 15 errors ``n``.

    The attitude error is the rotation vector ``n[6:9]`` (FRD axes): ``q_est = q_true * dq``.
    """
    for i in range(3):
        out[E_POS + i] = pos[i] + n[i]
        out[E_VEL + i] = vel[i] + n[3 + i]
        out[E_ACC + i] = acc[i] + n[12 + i]
        out[E_OMEGA + i] = kin[K_OMEGA + i] + n[9 + i]
    vx, vy, vz = n[6], n[7], n[8]
    angle = math.sqrt(vx * vx + vy * vy + vz * vz)
    if angle < 1e-12:
        dw, s = 1.0, 0.5
    else:
        dw, s = math.cos(0.5 * angle), math.sin(0.5 * angle) / angle
    w, x, y, z = _quat_multiply_kernel(kin[K_Q], kin[K_Q + 1], kin[K_Q + 2], kin[K_Q + 3], dw, s * vx, s * vy, s * vz)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        norm = -norm
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    out[E_Q] = w
    out[E_Q + 1] = x
    out[E_Q + 2] = y
    out[E_Q + 3] = z
    r, p, yw = quat_to_euler_kernel(w, x, y, z)
    out[E_EULER] = r
    out[E_EULER + 1] = p
    out[E_EULER + 2] = yw


@kernel
def advance_apply(state, a, b, w, kin, pos, vel, acc, out):
    """``state = a * state + b * w`` in place (element by element, as numpy does it), then
    :func:`apply_errors` of the new state into ``out``."""
    for i in range(state.shape[0]):
        state[i] = a[i] * state[i] + b[i] * w[i]
    apply_errors(kin, pos, vel, acc, state, out)


#: How :func:`estimate_kernel` forms an estimate (see :meth:`EstimatorNoise.plan`).
NOISE_OFF, NOISE_HOLD, NOISE_ADVANCE = 0, 1, 2


@kernel
def estimate_kernel(kind, state, a, b, w, kin, pos, vel, acc, out):
    """The estimate into ``out``: the truth (``NOISE_OFF``), the truth with the current errors
    (``NOISE_HOLD``) or with the errors advanced first (``NOISE_ADVANCE``, :func:`advance_apply`)."""
    if kind == NOISE_ADVANCE:
        advance_apply(state, a, b, w, kin, pos, vel, acc, out)
    elif kind == NOISE_HOLD:
        apply_errors(kin, pos, vel, acc, state, out)
    else:
        for i in range(3):
            out[E_POS + i] = pos[i]
            out[E_VEL + i] = vel[i]
            out[E_ACC + i] = acc[i]
            out[E_EULER + i] = kin[K_EULER + i]
            out[E_OMEGA + i] = kin[K_OMEGA + i]
        for i in range(4):
            out[E_Q + i] = kin[K_Q + i]


class EstimatorNoise:
    """Seeded Gauss-Markov errors for the 15 estimate channels (see the module docstring).

    Parameters
    ----------
    noise : SensorNoise
        Sigmas and correlation times (``enabled=False``: no errors).
    seed : int
        Seed of the random generator.
    """

    def __init__(self, noise: SensorNoise, seed: int) -> None:
        self._enabled = noise.enabled
        self._rng = np.random.default_rng(seed)
        self._sigma = np.repeat([noise.pos_sigma_m, noise.vel_sigma_m_s, noise.att_sigma_rad,
                                 noise.rate_sigma_rad_s, noise.accel_sigma_m_s2], 3).astype(np.float64)
        self._sigma *= noise.noise_scale
        self._tau = np.repeat([noise.pos_tau_s, noise.vel_tau_s, noise.att_tau_s,
                               noise.rate_tau_s, noise.accel_tau_s], 3).astype(np.float64)
        self._state = np.zeros(15)
        self._zeros = np.zeros(15)
        self._last_time_s: float | None = None
        self._coef_dt = -1.0
        self._coef_a = self._coef_b = self._sigma
        self._coef_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def errors(self) -> np.ndarray:
        """Current errors (pos 3, vel 3, att 3, rate 3, accel 3); a copy."""
        return self._state.copy()

    def advance_to(self, time_s: float) -> np.ndarray:
        """Advance the processes to ``time_s`` and return the 15 errors (a view; do not modify)."""
        if not self._enabled:
            return self._state
        if self._last_time_s is None:
            self._state = self._sigma * self._rng.standard_normal(15)
        else:
            dt = time_s - self._last_time_s
            if dt > 0.0:
                a, b = self.coefficients(dt)
                self._state = a * self._state + b * self._rng.standard_normal(15)
        self._last_time_s = time_s
        return self._state

    def plan(self, time_s: float) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """The step of the processes to ``time_s``, drawn but not applied: ``(kind, a, b, w)``.

        ``kind`` is :data:`NOISE_OFF` (no errors: the truth), :data:`NOISE_HOLD` (no time has
        passed: the current errors) or :data:`NOISE_ADVANCE` (``state = a * state + b * w``
        first). The draws and coefficients are those of :meth:`advance_to`; the caller applies
        the step with :func:`estimate_kernel` (the per-sample path of :meth:`sample_into` and of
        ``Simulator.fly_period``).
        """
        if not self._enabled:
            return NOISE_OFF, self._zeros, self._zeros, self._zeros
        if self._last_time_s is None:
            # sigma * w exactly (0 * state adds +0.0): the stationary start of advance_to
            self._last_time_s = time_s
            return NOISE_ADVANCE, self._zeros, self._sigma, self._rng.standard_normal(15)
        dt = time_s - self._last_time_s
        self._last_time_s = time_s
        if dt <= 0.0:
            return NOISE_HOLD, self._zeros, self._zeros, self._zeros
        a, b = self.coefficients(dt)
        return NOISE_ADVANCE, a, b, self._rng.standard_normal(15)

    def coefficients(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(a, b)`` of a step of ``dt_s`` seconds: ``a = exp(-dt / tau)``, ``b = sigma sqrt(1 - a^2)``.

        Kept per interval: sample times on the physics grid give a handful of distinct float
        intervals (12 over a 16 s flight at 100 Hz), each computed once (the same values).
        """
        if dt_s != self._coef_dt:
            coef = self._coef_cache.get(dt_s)
            if coef is None:
                # the C library's exp, as the kernels use: NumPy's vectorised exp differs from it in
                # the last bit for some arguments, and by CPU, which flights must not depend on
                a = np.array([math.exp(-dt_s / tau) for tau in self._tau.tolist()])
                coef = (a, self._sigma * np.sqrt(1.0 - a * a))
                if len(self._coef_cache) >= 64:
                    self._coef_cache.clear()
                self._coef_cache[dt_s] = coef
            self._coef_dt, (self._coef_a, self._coef_b) = dt_s, coef
        return self._coef_a, self._coef_b

    @property
    def state(self) -> np.ndarray:
        """The live errors (the array :func:`estimate_kernel` advances; do not modify)."""
        return self._state

    def sample_into(self, time_s: float, kin: np.ndarray, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray,
                    accel_ned_m_s2: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The estimate at ``time_s`` written into ``out`` (layout ``E_*``, length ``N_EST``); returns ``out``.

        The same draws and arithmetic as :meth:`advance_to` followed by :func:`apply_errors`, in
        one compiled call (the per-sample path of the in-process flights).
        """
        kind, a, b, w = self.plan(time_s)
        estimate_kernel(kind, self._state, a, b, w, kin, pos_ned_m, vel_ned_m_s, accel_ned_m_s2, out)
        return out

    def sample(self, time_s: float, kin: np.ndarray, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray,
               accel_ned_m_s2: np.ndarray) -> EstimateSample:
        """The estimate at ``time_s`` of the truth (``kin`` has the layout ``K_*``)."""
        out = self.sample_into(time_s, kin, pos_ned_m, vel_ned_m_s, accel_ned_m_s2, np.empty(N_EST))
        return EstimateSample(time_s, out[E_POS:E_POS + 3], out[E_VEL:E_VEL + 3], out[E_ACC:E_ACC + 3],
                              out[E_Q:E_Q + 4], out[E_EULER:E_EULER + 3], out[E_OMEGA:E_OMEGA + 3])
