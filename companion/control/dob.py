"""Conventional disturbance observer on the z channel, as discrete-time state space at Ts.

Structure (the paper's Fig. 5, z up, newtons)::

    alpha = D z            (approximate plant inverse applied to the measured height)
    beta  = Q v,  v = u_applied - m g   (the vertical force actually applied, minus the nominal weight)
    d_hat = alpha - beta   (clamped to [d_hat_min_n, d_hat_max_n])
    u1    = u_bar - d_hat - d_f

The nominal plant is ``G_n = 1/(m s^2)`` from net vertical force to height; discretised with a
zero-order hold at ``Ts`` it is ``G_zoh(z) = Ts^2/(2m) (z + 1)/(z - 1)^2``. Its inverse has a
pole at ``z = -1`` and is improper, so ``D`` is built as ``Q G_zoh^{-1}`` for a ``Q`` that carries
the zero at ``-1``:

* ``q_kind = "delay"`` (the paper): ``Q = z^-1`` (``[A, B, C, D] = [0, 1, 1, 0]``) and
  ``D = (m/Ts^2)(1 - z^-1)^2`` (the paper's plant inverse). This pair is matched only approximately
  (``D G_zoh = (z^-1 + z^-2)/2``, half a sample off ``Q``), and it is noisy: ``D`` is a raw
  double difference (gain ``4 m/Ts^2 = 48000 N/m`` at Nyquist).
* ``q_kind = "binomial"`` / ``"butterworth"`` (low pass). With ``w = z^-1``::

      Q(w) = w (1 + w)/2 * B(w)/A(w)           (strictly proper: D_Q = 0, no algebraic loop)
      D(w) = Q G_zoh^-1 = (m/Ts^2)(1 - w)^2 * B(w)/A(w)    (proper, stable, causal)

  so ``D G_zoh = Q`` exactly: with the nominal plant the estimate is ``d_hat = Q d``.
  ``A(w) = prod(1 - p_i w)`` holds ``q_order`` poles ``p_i = exp(s_i Ts)`` (an n-fold pole at
  ``-2 pi q_bandwidth_hz`` or Butterworth poles); ``B(w) = ((1 + w)/2)^r B'(w)`` carries
  ``r = q_nyquist_zeros`` extra zeros at z = -1 (less Nyquist-band noise) and ``B'`` of degree
  ``q_type - 1`` is solved so that ``1 - Q`` has a ``q_type``-fold zero at z = 1: type 1 rejects a
  constant disturbance, type 2 a ramp, type 3 a parabola. A type-``k`` Q of order ``n`` has a
  continuous relative degree of ``n - k + 1``; the plant inverse needs ``m s^2 Q`` (height),
  ``m s Q`` (velocity) or ``m Q`` (acceleration) proper, i.e. a relative degree of at least
  :data:`PLANT_RELATIVE_DEGREE` (2, 1, 0), so ``q_type <= q_order - 1`` on the height and
  ``q_type <= q_order`` on the velocity and the acceleration (:func:`max_q_type`).

Tuning of the default (binomial, order 4, type 3, no extra Nyquist zero, 0.7 Hz): the rule of
:data:`companion.control.pipeline.MODE_DOB` (``python -m bench.bench_baselines --select``) on the
stub's calibrated sensor noise (position 4 mm / 1 s Gauss-Markov, velocity 10 mm/s / 0.2 s):
the widest Q whose steady no-box hover thrust noise stays <= 2 % of hover on every one of seeds
1-5 (worst seed 1.78 %; 0.8 Hz exceeds 2 % on one seed, and the former 0.9 Hz reached 2.03 % on
seed 2), among the shapes compared the one with the smallest box-induced peak (111 mm with the
0.5 kg box). Type 3 is what makes a low-noise Q fast enough for a 1 s grasp transient. Its price
is a peak |Q| of about 1.66 near its bandwidth, i.e. robust to a multiplicative plant error below
0.6 (a 0.5 kg box's inertia on 1.2 kg is 0.29).

The realisations returned by :meth:`ConventionalDob.q_filter` and
:meth:`ConventionalDob.plant_inverse` are exactly the matrices :meth:`ConventionalDob.update`
iterates, so replaying the same ``(z, u_applied)`` sequence reproduces ``d_hat`` to the last bit.

Timing of :meth:`ConventionalDob.update`: call it once per control period with the newest height
``z_k`` and the vertical force applied over the *previous* period ``u_{k-1}`` (the command sent
after the previous update, after saturation and the float32 round trip). Feeding Q with the
force actually applied is the anti-windup: Q never integrates a command the vehicle did not get.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.polynomial import polynomial as P
from numpy.typing import NDArray

from mavkit.config import check_ranges, param
from mavkit.jit import kernel

__all__ = ["PLANT_RELATIVE_DEGREE", "max_q_type", "DobParams", "StateSpace", "ConventionalDob", "nominal_plant_zoh",
           "q_denominator", "q_numerator"]

StateSpace = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


#: Relative degree of the nominal plant from force to each plant input (height 2, velocity 1,
#: acceleration 0): Q needs at least that much for ``Q G^-1`` to be proper.
PLANT_RELATIVE_DEGREE: dict[str, int] = {"height": 2, "velocity": 1, "acceleration": 0}


def max_q_type(q_order: int, plant_input: str) -> int:
    """Largest ``q_type`` (at most 3) an order-``q_order`` Q can have on ``plant_input``: its
    continuous relative degree ``q_order - q_type + 1`` must reach the plant's."""
    return min(3, q_order, q_order + 1 - PLANT_RELATIVE_DEGREE[plant_input])


@dataclass(frozen=True)
class DobParams:
    """Parameters of the conventional DOB.

    Attributes
    ----------
    q_kind : {"binomial", "butterworth", "delay"}
        Shape of Q's poles: an n-fold real pole ("binomial", no overshoot for ``q_type = 1``),
        Butterworth poles, or the paper's one-step delay. Default "binomial".
    plant_input : {"height", "velocity", "acceleration"}
        Which measurement the plant inverse ``D`` acts on (see the module docstring): the height
        (the paper's ``(m/Ts^2)(1 - z^-1)^2``), the vertical velocity (``(m/Ts)(1 - z^-1)``, one
        difference less, so far less noise amplification) or the measured vertical acceleration
        (``m``, no difference at all). Default "height".
    q_order : int
        Number of poles n (ignored for "delay"). Default 4, range [2, 8].
    q_bandwidth_hz : float
        Pole frequency: the n-fold pole of "binomial" sits at ``-2 pi f`` (z = exp(-2 pi f Ts));
        the cut-off of the "butterworth" prototype. Ignored for "delay". Default 0.7 (tuned: see
        the module docstring), range (0, 20], Hz.
    q_type : int
        Number of zeros of ``1 - Q`` at DC (at z = 1): 1 is the classic low pass (a constant
        disturbance is rejected exactly); 2 also a ramp, 3 also a parabola, so a box's weight
        building up over the grasp transient leaves little residual. Must be <= q_order - 1 on
        the height and <= q_order on the velocity and the acceleration (:func:`max_q_type`: the
        plant inverse stays proper). Ignored for "delay". Default 3, range [1, 3].
    q_nyquist_zeros : int
        Extra zeros of Q (and D) at z = -1, each a ``(1 + z^-1)/2`` factor: they remove the
        Nyquist-band noise a proper D would otherwise pass (half a sample of delay each; on the
        calibrated, correlated sensor noise they do not lower the thrust noise). Default 0, range [0, 4].
    d_hat_min_n : float
        Lower clamp of the estimate (N, z up; a hanging box is negative). Default -12.0.
    d_hat_max_n : float
        Upper clamp of the estimate (N). Default 12.0, must exceed ``d_hat_min_n``.
    """

    q_kind: Literal["binomial", "butterworth", "delay"] = "binomial"
    plant_input: Literal["height", "velocity", "acceleration"] = "height"
    q_order: int = param(4, "", 2, 8)
    q_bandwidth_hz: float = param(0.7, "Hz", 0.0, 20.0, lo_open=True)
    q_type: int = param(3, "", 1, 3)
    q_nyquist_zeros: int = param(0, "", 0, 4)
    d_hat_min_n: float = param(-12.0, "N")
    d_hat_max_n: float = param(12.0, "N")

    def __post_init__(self) -> None:
        if self.q_kind not in ("binomial", "butterworth", "delay"):
            raise ValueError(f"q_kind must be 'binomial', 'butterworth' or 'delay', got {self.q_kind!r}")
        if self.plant_input not in ("height", "velocity", "acceleration"):
            raise ValueError(f"plant_input must be 'height', 'velocity' or 'acceleration', got {self.plant_input!r}")
        if self.q_kind == "delay" and self.plant_input != "height":
            raise ValueError("q_kind 'delay' (the paper's Q = z^-1) needs plant_input 'height'")
        check_ranges(self)
        top = max_q_type(self.q_order, self.plant_input)
        if self.q_kind != "delay" and not self.q_type <= top:
            raise ValueError(f"q_type must be <= {top} for q_order {self.q_order} with plant_input "
                             f"{self.plant_input!r} (the plant inverse must stay proper), got {self.q_type}")
        if not (self.d_hat_min_n < self.d_hat_max_n):
            raise ValueError(f"need d_hat_min_n < d_hat_max_n, got {self.d_hat_min_n}, {self.d_hat_max_n}")


def nominal_plant_zoh(mass_kg: float, ts_s: float) -> StateSpace:
    """``G_n = 1/(m s^2)`` (net vertical force, N -> height, m) discretised with a ZOH at ``ts_s``.

    State ``[z, z']``; ``A = [[1, Ts], [0, 1]]``, ``B = [Ts^2/(2m), Ts/m]``, ``C = [1, 0]``, ``D = 0``.
    """
    a = np.array([[1.0, ts_s], [0.0, 1.0]])
    b = np.array([[ts_s * ts_s / (2.0 * mass_kg)], [ts_s / mass_kg]])
    return a, b, np.array([[1.0, 0.0]]), np.zeros((1, 1))


def _series(first: StateSpace, second: StateSpace) -> StateSpace:
    """``second ∘ first`` (the output of ``first`` drives ``second``), SISO."""
    a1, b1, c1, d1 = first
    a2, b2, c2, d2 = second
    n1, n2 = a1.shape[0], a2.shape[0]
    a = np.zeros((n1 + n2, n1 + n2))
    a[:n1, :n1] = a1
    a[n1:, :n1] = b2 @ c1
    a[n1:, n1:] = a2
    b = np.vstack([b1, b2 @ d1])
    c = np.hstack([d2 @ c1, c2])
    return a, b, c, d2 @ d1


def butterworth_poles(order: int, cutoff_rad_s: float) -> NDArray[np.complex128]:
    """The ``order`` poles of the analog Butterworth low-pass of cut-off ``cutoff_rad_s`` (rad/s).

    ``-wc exp(j pi k / (2 n))`` for ``k = -n+1, -n+3, ..., n-1``: evenly spread on the left half
    of the circle of radius ``wc`` (the same values, in the same order, as SciPy's analog
    ``butter`` in zero-pole-gain form; importing ``scipy.signal`` costs a campaign worker 0.65 s).
    """
    return cutoff_rad_s * -np.exp(1j * np.pi * np.arange(-order + 1, order, 2) / (2 * order))


def q_denominator(kind: str, order: int, bandwidth_hz: float, ts_s: float) -> NDArray[np.float64]:
    """Coefficients of ``A(w) = prod (1 - p_i w)`` in ascending powers of ``w = z^-1``.

    The poles are ``p_i = exp(s_i Ts)`` of the continuous prototype: an n-fold pole at
    ``-2 pi f`` ("binomial") or the analog Butterworth poles of cut-off ``2 pi f``.
    """
    wc = 2.0 * math.pi * bandwidth_hz
    if kind == "binomial":
        poles_s = np.full(order, -wc, dtype=complex)
    else:
        poles_s = butterworth_poles(order, wc)
    poles_z = np.exp(np.asarray(poles_s) * ts_s)
    coeffs = np.array([1.0 + 0j])
    for p in poles_z:
        coeffs = np.convolve(coeffs, [1.0, -p])
    return coeffs.real.copy()


#: The factor of Q that makes ``Q G^-1`` proper and causal, per plant input (ascending powers of w):
#: ``w (1 + w)/2`` for the height (the ZOH double integrator's numerator), ``w`` for the velocity and
#: the acceleration (the force over the previous period shows at the next sample).
Q_PREFIX: dict[str, tuple[float, ...]] = {"height": (0.0, 0.5, 0.5), "velocity": (0.0, 1.0), "acceleration": (0.0, 1.0)}


def q_numerator(den_w: NDArray[np.float64], q_type: int, nyquist_zeros: int = 0,
                prefix_w: tuple[float, ...] = Q_PREFIX["height"]) -> NDArray[np.float64]:
    """``B(w)`` (ascending powers) such that ``Q = prefix(w) B / A`` has ``1 - Q`` with a
    ``q_type``-fold zero at ``w = 1`` (z = 1); ``B = ((1 + w)/2)^r B'(w)`` with ``r = nyquist_zeros``
    extra zeros at z = -1 and ``B'`` of degree ``q_type - 1``. ``prefix`` is :data:`Q_PREFIX` of the
    plant input (default: the height's ``w (1 + w)/2``)."""
    k = q_type
    prefix = np.asarray(prefix_w, dtype=float)
    extra = np.array([1.0])
    for _ in range(nyquist_zeros):
        extra = P.polymul(extra, [0.5, 0.5])
    # P(w) = A(w) - sum_i b_i w^(i+1) (1 + w)/2 extra(w); its derivatives 0..k-1 vanish at w = 1.
    basis = [P.polymul(P.polymul(np.eye(1, i + 1, i)[0], prefix), extra) for i in range(k)]
    m = np.empty((k, k))
    rhs = np.empty(k)
    for j in range(k):
        rhs[j] = P.polyval(1.0, P.polyder(den_w, j) if j else den_w)
        for i in range(k):
            m[j, i] = P.polyval(1.0, P.polyder(basis[i], j) if j else basis[i])
    return P.polymul(np.linalg.solve(m, rhs), extra)


def _iir(num_w: NDArray[np.float64], den_w: NDArray[np.float64]) -> StateSpace:
    """State space of ``B(w)/A(w)`` (ascending powers of ``w = z^-1``, ``A(0) = 1``)."""
    n = max(len(num_w), len(den_w)) - 1
    num = np.zeros(n + 1)
    den = np.zeros(n + 1)
    num[: len(num_w)] = num_w
    den[: len(den_w)] = den_w
    # In powers of z (descending) the coefficient lists are the same arrays: the controllable
    # canonical form of num(z)/den(z) with den monic.
    num = num / den[0]
    den = den / den[0]
    a = np.zeros((n, n))
    a[0, :] = -den[1:]
    a[1:, :-1] = np.eye(max(n - 1, 0))
    b = np.eye(n, 1)
    c = (num[1:] - num[0] * den[1:]).reshape(1, n)
    d = np.array([[num[0]]])
    return a, b, c, d


@functools.lru_cache(maxsize=32)
def _design(p: DobParams, ts: float, m: float) -> tuple[StateSpace, StateSpace]:
    """Q and the plant inverse D of a DOB (``(A, B, C, D)`` each) for its parameters, period (s) and
    mass (kg). Kept per design: every flight of a campaign builds the same DOB. The arrays are
    shared by the callers; :class:`ConventionalDob` copies them."""
    if p.plant_input == "height":
        c2 = m / (ts * ts)
        # Double difference (m/Ts^2)(1 - z^-1)^2 with states [z_{k-1}, z_{k-2}].
        inv: StateSpace = (np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[1.0], [0.0]]),
                           np.array([[-2.0 * c2, c2]]), np.array([[c2]]))
        # w (1 + w)/2 with states [u_{k-1}, u_{k-2}].
        prefix: StateSpace = (np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[1.0], [0.0]]),
                              np.array([[0.5, 0.5]]), np.zeros((1, 1)))
    else:
        c1 = m / ts if p.plant_input == "velocity" else m
        # (m/Ts)(1 - z^-1) on the velocity (state v_{k-1}); the bare gain m on the acceleration.
        inv = (np.zeros((1, 1)), np.ones((1, 1)), np.array([[-c1 if p.plant_input == "velocity" else 0.0]]),
               np.array([[c1]]))
        prefix = (np.zeros((1, 1)), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))  # w
    if p.q_kind == "delay":
        q: StateSpace = (np.zeros((1, 1)), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
        return q, inv
    den = q_denominator(p.q_kind, p.q_order, p.q_bandwidth_hz, ts)
    num = q_numerator(den, p.q_type, p.q_nyquist_zeros, Q_PREFIX[p.plant_input])
    ai, bi, ci, di = _iir(num, den)
    # B(1)/A(1) = 1 analytically; remove the realisation's rounding so Q(1) = 1 to the last bits.
    dc = float((ci @ np.linalg.solve(np.eye(ai.shape[0]) - ai, bi) + di)[0, 0])
    iir: StateSpace = (ai, bi, ci / dc, di / dc)
    return _series(prefix, iir), _series(inv, iir)


class ConventionalDob:
    """Discrete-time conventional DOB on the z channel.

    Parameters
    ----------
    params : DobParams
        Q shape, bandwidth and clamp.
    mass_kg : float
        Nominal mass of ``G_n`` (kg). Default 1.2.
    sample_time_s : float
        Control period ``Ts`` (s). Default 0.01.
    gravity_m_s2 : float
        Gravity (m/s^2), for the nominal weight subtracted from the applied force. Default 9.81.
    warm : bool
        Compile (or load from numba's cache) the step now (default True; see
        :class:`~companion.control.pipeline.ControlPipeline`).
    """

    def __init__(
        self,
        params: DobParams | None = None,
        *,
        mass_kg: float = 1.2,
        sample_time_s: float = 0.01,
        gravity_m_s2: float = 9.81,
        warm: bool = True,
    ) -> None:
        for name, v in (("mass_kg", mass_kg), ("sample_time_s", sample_time_s), ("gravity_m_s2", gravity_m_s2)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        self.params = params if params is not None else DobParams()
        self.mass_kg = float(mass_kg)
        self.sample_time_s = float(sample_time_s)
        self.gravity_m_s2 = float(gravity_m_s2)
        self.weight_n = self.mass_kg * self.gravity_m_s2
        self._q, self._d = (tuple(np.array(m, dtype=np.float64) for m in ss)
                            for ss in _design(self.params, self.sample_time_s, self.mass_kg))
        self._aq, self._bq, self._cq, _ = (np.ascontiguousarray(m, dtype=np.float64) for m in self._q)
        self._ad, self._bd, self._cd, self._dd = (np.ascontiguousarray(m, dtype=np.float64) for m in self._d)
        self._bq_vec = self._bq[:, 0].copy()
        self._bd_vec = self._bd[:, 0].copy()
        self._cq_vec = self._cq[0].copy()
        self._cd_vec = self._cd[0].copy()
        self._dd_scalar = float(self._dd[0, 0])
        self._xq = np.zeros(self._aq.shape[0])
        self._xd = np.zeros(self._ad.shape[0])
        self._work = np.zeros(max(self._aq.shape[0], self._ad.shape[0]))
        # Compile (or load from numba's cache) the kernel now, not on the flight's first step
        # (a cold compile takes about a second).
        #: The latest step's alpha, beta, raw estimate, clamped estimate (N) and saturation flag,
        #: in the array the compiled step writes (layout ``OUT_*``; read them by name below).
        self.out = np.zeros(N_OUT)
        if warm:
            dob_update(self._aq, self._bq_vec, self._cq_vec, self._ad, self._bd_vec, self._cd_vec, self._dd_scalar,
                       self._xq.copy(), self._xd.copy(), self._work, 0.0, 0.0, -1.0, 1.0, np.zeros(N_OUT))

    @property
    def last_alpha_n(self) -> float:
        """The plant inverse's output of the latest step, N."""
        return float(self.out[OUT_ALPHA])

    @property
    def last_beta_n(self) -> float:
        """Q's output of the latest step, N."""
        return float(self.out[OUT_BETA])

    @property
    def last_raw_n(self) -> float:
        """The latest estimate before the clamp, N."""
        return float(self.out[OUT_RAW])

    @property
    def last_d_hat_n(self) -> float:
        """The latest estimate (clamped), N."""
        return float(self.out[OUT_D_HAT])

    @property
    def saturated(self) -> bool:
        """The latest estimate was clamped."""
        return bool(self.out[OUT_SATURATED])

    def kernel_args(self) -> tuple:
        """What :func:`dob_update` takes before its inputs (the live state arrays included; valid
        until the next :meth:`reset` or :meth:`align_estimate`, which replace the state arrays)."""
        return (self._aq, self._bq_vec, self._cq_vec, self._ad, self._bd_vec, self._cd_vec, self._dd_scalar,
                self._xq, self._xd, self._work)

    # ------------------------------------------------------------------ design
    def q_filter(self) -> StateSpace:
        """``(A, B, C, D)`` of Q (input ``u_applied - m g`` in N, output beta in N); ``D = 0``."""
        return tuple(x.copy() for x in self._q)  # type: ignore[return-value]

    def plant_inverse(self) -> StateSpace:
        """``(A, B, C, D)`` of D (input: the ``plant_input`` measurement, m, m/s or m/s^2; output alpha in N)."""
        return tuple(x.copy() for x in self._d)  # type: ignore[return-value]

    def nominal_plant(self) -> StateSpace:
        """``(A, B, C, D)`` of ``G_zoh`` (see :func:`nominal_plant_zoh`) with the output D inverts:
        the height (``C = [1, 0]``) or the velocity (``C = [0, 1]``); for the acceleration input
        the plant is the static ``1/m`` one period late, and this returns the height model."""
        a, b, c, d = nominal_plant_zoh(self.mass_kg, self.sample_time_s)
        if self.params.plant_input == "velocity":
            c = np.array([[0.0, 1.0]])
        return a, b, c, d

    # ------------------------------------------------------------------ run
    def steady_input_n(self, d_hat_n: float = 0.0) -> float:
        """Vertical force that holds the vehicle in hover against ``d_hat_n``: ``m g - d_hat_n``."""
        return self.weight_n - d_hat_n

    def reset(self, z_m: float = 0.0, d_hat_n: float = 0.0, *, rate_per_s: float = 0.0) -> None:
        """Bumpless reset to steady hover with measurement ``z_m`` (the height; for the velocity
        and acceleration inputs the steady value is 0, or the measured one to restart on the
        move) and estimate ``d_hat_n``.

        After the reset, ``update(z_m, steady_input_n(d_hat_n))`` returns ``d_hat_n`` (to rounding)
        and keeps returning it while the inputs stay constant. With ``rate_per_s`` (the
        measurement's rate of change, e.g. the climb rate for the height input) the plant
        inverse starts as if its input had been ramping at that rate up to ``z_m``: then
        ``update(z_m + rate_per_s * ts, ...)`` continues the ramp without a step.
        """
        if not (math.isfinite(z_m) and math.isfinite(d_hat_n) and math.isfinite(rate_per_s)):
            raise ValueError(f"reset needs finite z_m, d_hat_n and rate_per_s, got {z_m}, {d_hat_n}, {rate_per_s}")
        nd, nq = self._ad.shape[0], self._aq.shape[0]
        lhs = np.eye(nd) - self._ad
        # the ramp's particular solution x_k = P + k Q of x+ = A x + B z: (I - A) Q = B rate ts
        q = np.linalg.solve(lhs, self._bd_vec * (rate_per_s * self.sample_time_s))
        self._xd = np.linalg.solve(lhs, self._bd_vec * z_m - q) + q
        self._xq = np.linalg.solve(np.eye(nq) - self._aq, self._bq_vec * (-d_hat_n))
        self.out[OUT_D_HAT] = float(d_hat_n)
        self.out[OUT_RAW] = float(d_hat_n)
        self.out[OUT_SATURATED] = 0.0

    def align_estimate(self, d_hat_n: float = 0.0) -> None:
        """Bumpless transfer: shift Q's state so the latest estimate reads ``d_hat_n``.

        The shift is a steady-state vector of Q (``(I - A_Q)^-1 B_Q c`` moves beta by ``c``), so it
        then decays with Q's own dynamics: the estimate glides from ``d_hat_n`` to the true value
        instead of jumping. Used when the estimate is switched into the loop (e.g. after take-off).
        """
        if not math.isfinite(d_hat_n):
            raise ValueError(f"d_hat_n must be finite, got {d_hat_n}")
        out = self.out
        shift = float(out[OUT_RAW]) - d_hat_n
        nq = self._aq.shape[0]
        self._xq = self._xq + np.linalg.solve(np.eye(nq) - self._aq, self._bq_vec * shift)
        out[OUT_BETA] += shift
        out[OUT_RAW] = d_hat_n
        lo, hi = self.params.d_hat_min_n, self.params.d_hat_max_n
        clamped = lo if d_hat_n < lo else hi if d_hat_n > hi else d_hat_n
        out[OUT_D_HAT] = clamped
        out[OUT_SATURATED] = 1.0 if clamped != d_hat_n else 0.0

    def update(self, z_m: float, u_applied_n: float) -> float:
        """One period: newest measurement ``z_m`` (the ``plant_input``: height m, velocity m/s or
        acceleration m/s^2, z up) and the vertical force applied over the previous period
        ``u_applied_n`` (N, z up). Returns ``d_hat`` (N, clamped).

        Raises
        ------
        ValueError
            On a non-finite input (the state is left untouched).
        """
        if not (math.isfinite(z_m) and math.isfinite(u_applied_n)):
            raise ValueError(f"DOB update needs finite inputs, got z_m={z_m}, u_applied_n={u_applied_n}")
        return dob_update(self._aq, self._bq_vec, self._cq_vec, self._ad, self._bd_vec, self._cd_vec, self._dd_scalar,
                          self._xq, self._xd, self._work, z_m, u_applied_n - self.weight_n, self.params.d_hat_min_n,
                          self.params.d_hat_max_n, self.out)


@kernel
def _dob_step(aq, bq, cq, ad, bd, cd, dd, xq, xd, work, z, u_dev):  # pragma: no cover - compiled
    """One DOB period in place: ``xq <- A_Q xq + B_Q u_dev``, ``beta = C_Q xq`` (the new state: Q
    has no feed-through), ``alpha = C_D xd + D_D z`` (the old state), ``xd <- A_D xd + B_D z``.
    Returns ``(alpha, beta)`` (N). ``work`` is scratch of at least either state's size."""
    n = xq.size
    for i in range(n):
        acc = bq[i] * u_dev
        for j in range(n):
            acc += aq[i, j] * xq[j]
        work[i] = acc
    beta = 0.0
    for i in range(n):
        xq[i] = work[i]
        beta += cq[i] * work[i]
    m = xd.size
    alpha = dd * z
    for i in range(m):
        alpha += cd[i] * xd[i]
    for i in range(m):
        acc = bd[i] * z
        for j in range(m):
            acc += ad[i, j] * xd[j]
        work[i] = acc
    for i in range(m):
        xd[i] = work[i]
    return alpha, beta


#: Layout of :attr:`ConventionalDob.out`.
OUT_ALPHA, OUT_BETA, OUT_RAW, OUT_D_HAT, OUT_SATURATED, N_OUT = 0, 1, 2, 3, 4, 5


@kernel
def dob_update(aq, bq, cq, ad, bd, cd, dd, xq, xd, work, z, u_dev, lo, hi, out):  # pragma: no cover - compiled
    """One DOB period (:func:`_dob_step`), the estimate ``alpha - beta`` clamped to ``[lo, hi]``;
    writes ``out`` (layout ``OUT_*``) and returns the clamped estimate (N). Inputs finite (the
    caller checks)."""
    alpha, beta = _dob_step(aq, bq, cq, ad, bd, cd, dd, xq, xd, work, z, u_dev)
    raw = alpha - beta
    d_hat = lo if raw < lo else hi if raw > hi else raw
    out[OUT_ALPHA] = alpha
    out[OUT_BETA] = beta
    out[OUT_RAW] = raw
    out[OUT_D_HAT] = d_hat
    out[OUT_SATURATED] = 1.0 if d_hat != raw else 0.0
    return d_hat


def cdob_step(dob: ConventionalDob, z_up_m: float, u_applied_prev_n: float, active: bool,
              was_active: bool) -> tuple[float, float]:
    """One DOB period as the control loop runs it (live flight and log replay call this).

    The filters always run; when the compensator is switched into the loop the estimate is
    aligned to zero (bumpless), and while it is out of the loop the estimate used is zero.

    Returns
    -------
    raw_n : float
        The DOB's own estimate, N.
    d_hat_n : float
        The estimate the loop uses (``raw_n`` while active, else 0), N.
    """
    raw = dob.update(z_up_m, u_applied_prev_n)
    if active and not was_active:
        dob.align_estimate(0.0)
        raw = dob.last_d_hat_n
    return raw, (raw if active else 0.0)
