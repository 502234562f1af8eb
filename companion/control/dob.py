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
  ``D = (m/Ts^2)(1 - z^-1)^2`` (DESIGN.md). This pair is matched only approximately
  (``D G_zoh = (z^-1 + z^-2)/2``, half a sample off ``Q``), and it is noisy: ``D`` is a raw
  double difference (gain ``4 m/Ts^2 = 48000 N/m`` at Nyquist).
* ``q_kind = "binomial"`` / ``"butterworth"``: a low-pass prototype ``Q_c(s)`` of order
  ``q_order >= 2`` (continuous relative degree >= 2, so ``Q_c m s^2`` is proper) and -3 dB
  bandwidth ``q_bandwidth_hz``, discretised with a zero-order hold to ``Q_lp(z)`` (DC gain 1,
  strictly proper), and::

      Q(z) = Q_lp(z) (1 + z^-1)/2                      (strictly proper: D_Q = 0, no algebraic loop)
      D(z) = Q(z) G_zoh(z)^-1 = Q_lp(z) z (m/Ts^2)(1 - z^-1)^2   (proper, stable)

  so that ``D G_zoh = Q`` exactly: with the nominal plant the estimate is ``d_hat = Q d``.

The realisations returned by :meth:`ConventionalDob.q_filter` and
:meth:`ConventionalDob.plant_inverse` are exactly the matrices :meth:`ConventionalDob.update`
iterates, so replaying the same ``(z, u_applied)`` sequence reproduces ``d_hat`` to the last bit.

Timing of :meth:`ConventionalDob.update`: call it once per control period with the newest height
``z_k`` and the vertical force applied over the *previous* period ``u_{k-1}`` (the command sent
after the previous update, after saturation and the float32 round trip). Feeding Q with the
force actually applied is the anti-windup: Q never integrates a command the vehicle did not get.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.signal
from numpy.typing import NDArray

__all__ = ["DobParams", "StateSpace", "ConventionalDob", "nominal_plant_zoh", "zoh_discretize"]

StateSpace = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


@dataclass(frozen=True)
class DobParams:
    """Parameters of the conventional DOB.

    Attributes
    ----------
    q_kind : {"binomial", "butterworth", "delay"}
        Shape of Q. Default "binomial" (no overshoot in the estimate).
    q_order : int
        Order of the low-pass prototype (ignored for "delay"). Default 3, range [2, 8].
    q_bandwidth_hz : float
        -3 dB bandwidth of the continuous prototype (ignored for "delay"). Default 2.0
        (the fastest setting that keeps hover thrust noise under 2 % of hover thrust with the
        stub's default sensor noise; see tests/companion/test_dob.py), range (0, 20], Hz.
    d_hat_min_n : float
        Lower clamp of the estimate (N, z up; a hanging box is negative). Default -12.0.
    d_hat_max_n : float
        Upper clamp of the estimate (N). Default 12.0, must exceed ``d_hat_min_n``.
    """

    q_kind: Literal["binomial", "butterworth", "delay"] = "binomial"
    q_order: int = 3
    q_bandwidth_hz: float = 2.0
    d_hat_min_n: float = -12.0
    d_hat_max_n: float = 12.0

    def __post_init__(self) -> None:
        if self.q_kind not in ("binomial", "butterworth", "delay"):
            raise ValueError(f"q_kind must be 'binomial', 'butterworth' or 'delay', got {self.q_kind!r}")
        if not (2 <= self.q_order <= 8):
            raise ValueError(f"q_order must be in [2, 8], got {self.q_order}")
        if not (0.0 < self.q_bandwidth_hz <= 20.0):
            raise ValueError(f"q_bandwidth_hz must be in (0, 20], got {self.q_bandwidth_hz}")
        if not (self.d_hat_min_n < self.d_hat_max_n):
            raise ValueError(f"need d_hat_min_n < d_hat_max_n, got {self.d_hat_min_n}, {self.d_hat_max_n}")


def zoh_discretize(a: NDArray[np.float64], b: NDArray[np.float64], ts_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Zero-order-hold discretisation ``(A_d, B_d)`` of ``x' = a x + b u`` (matrix exponential)."""
    n, m = a.shape[0], b.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a * ts_s
    big[:n, n:] = b * ts_s
    e = scipy.linalg.expm(big)
    return e[:n, :n], e[:n, n:]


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


def _lowpass_prototype(kind: str, order: int, bandwidth_hz: float) -> tuple[NDArray[np.float64], ...]:
    """Continuous ``(A, B, C)`` of a unit-DC-gain low pass with -3 dB at ``bandwidth_hz``."""
    wc = 2.0 * math.pi * bandwidth_hz
    if kind == "binomial":
        # (s/w0 + 1)^-n with the -3 dB point at wc: w0 = wc / sqrt(2^(1/n) - 1).
        w0 = wc / math.sqrt(2.0 ** (1.0 / order) - 1.0)
        a = -w0 * np.eye(order) + w0 * np.eye(order, k=-1)  # cascade of first-order sections
        b = np.zeros((order, 1))
        b[0, 0] = w0
        c = np.zeros((1, order))
        c[0, -1] = 1.0
        return a, b, c
    z, p, k = scipy.signal.butter(order, wc, analog=True, output="zpk")
    a, b, c, d = scipy.signal.zpk2ss(z, p, k)
    return np.asarray(a, float), np.asarray(b, float), np.asarray(c, float)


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
    """

    def __init__(
        self,
        params: DobParams | None = None,
        *,
        mass_kg: float = 1.2,
        sample_time_s: float = 0.01,
        gravity_m_s2: float = 9.81,
    ) -> None:
        for name, v in (("mass_kg", mass_kg), ("sample_time_s", sample_time_s), ("gravity_m_s2", gravity_m_s2)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        self.params = params if params is not None else DobParams()
        self.mass_kg = float(mass_kg)
        self.sample_time_s = float(sample_time_s)
        self.gravity_m_s2 = float(gravity_m_s2)
        self.weight_n = self.mass_kg * self.gravity_m_s2
        self._q, self._d = self._design()
        self._aq, self._bq, self._cq, _ = self._q
        self._ad, self._bd, self._cd, self._dd = self._d
        self._bq_vec = self._bq[:, 0].copy()
        self._bd_vec = self._bd[:, 0].copy()
        self._cq_vec = self._cq[0].copy()
        self._cd_vec = self._cd[0].copy()
        self._dd_scalar = float(self._dd[0, 0])
        self._xq = np.zeros(self._aq.shape[0])
        self._xd = np.zeros(self._ad.shape[0])
        self.last_alpha_n = 0.0
        self.last_beta_n = 0.0
        self.last_raw_n = 0.0
        self.last_d_hat_n = 0.0
        self.saturated = False

    # ------------------------------------------------------------------ design
    def _design(self) -> tuple[StateSpace, StateSpace]:
        p, ts, m = self.params, self.sample_time_s, self.mass_kg
        c2 = m / (ts * ts)
        # Double difference (m/Ts^2)(1 - z^-1)^2 with states [z_{k-1}, z_{k-2}].
        ddiff: StateSpace = (
            np.array([[0.0, 0.0], [1.0, 0.0]]),
            np.array([[1.0], [0.0]]),
            np.array([[-2.0 * c2, c2]]),
            np.array([[c2]]),
        )
        if p.q_kind == "delay":
            q: StateSpace = (np.zeros((1, 1)), np.ones((1, 1)), np.ones((1, 1)), np.zeros((1, 1)))
            return q, ddiff
        ac, bc, cc = _lowpass_prototype(p.q_kind, p.q_order, p.q_bandwidth_hz)
        ad, bd = zoh_discretize(ac, bc, ts)
        dc = float((cc @ np.linalg.solve(np.eye(ad.shape[0]) - ad, bd))[0, 0])
        cd = cc / dc  # exact unit DC gain despite rounding
        q_lp: StateSpace = (ad, bd, cd, np.zeros((1, 1)))
        # (1 + z^-1)/2 with state u_{k-1}.
        avg: StateSpace = (np.zeros((1, 1)), np.ones((1, 1)), np.full((1, 1), 0.5), np.full((1, 1), 0.5))
        q = _series(avg, q_lp)
        # z Q_lp(z) = C B + C A (zI - A)^-1 B, then after the double difference.
        z_q_lp: StateSpace = (ad, bd, cd @ ad, cd @ bd)
        d = _series(ddiff, z_q_lp)
        return q, d

    def q_filter(self) -> StateSpace:
        """``(A, B, C, D)`` of Q (input ``u_applied - m g`` in N, output beta in N); ``D = 0``."""
        return tuple(x.copy() for x in self._q)  # type: ignore[return-value]

    def plant_inverse(self) -> StateSpace:
        """``(A, B, C, D)`` of D (input height z in m, output alpha in N)."""
        return tuple(x.copy() for x in self._d)  # type: ignore[return-value]

    def nominal_plant(self) -> StateSpace:
        """``(A, B, C, D)`` of ``G_zoh`` that D inverts (see :func:`nominal_plant_zoh`)."""
        return nominal_plant_zoh(self.mass_kg, self.sample_time_s)

    # ------------------------------------------------------------------ run
    def steady_input_n(self, d_hat_n: float = 0.0) -> float:
        """Vertical force that holds the vehicle in hover against ``d_hat_n``: ``m g - d_hat_n``."""
        return self.weight_n - d_hat_n

    def reset(self, z_m: float = 0.0, d_hat_n: float = 0.0) -> None:
        """Bumpless reset to steady hover at height ``z_m`` with estimate ``d_hat_n``.

        After the reset, ``update(z_m, steady_input_n(d_hat_n))`` returns ``d_hat_n`` (to rounding)
        and keeps returning it while the inputs stay constant.
        """
        if not (math.isfinite(z_m) and math.isfinite(d_hat_n)):
            raise ValueError(f"reset needs finite z_m and d_hat_n, got {z_m}, {d_hat_n}")
        nd, nq = self._ad.shape[0], self._aq.shape[0]
        self._xd = np.linalg.solve(np.eye(nd) - self._ad, self._bd_vec * z_m)
        self._xq = np.linalg.solve(np.eye(nq) - self._aq, self._bq_vec * (-d_hat_n))
        self.last_d_hat_n = float(d_hat_n)
        self.last_raw_n = float(d_hat_n)
        self.saturated = False

    def align_estimate(self, d_hat_n: float = 0.0) -> None:
        """Bumpless transfer: shift Q's state so the latest estimate reads ``d_hat_n``.

        The shift is a steady-state vector of Q (``(I - A_Q)^-1 B_Q c`` moves beta by ``c``), so it
        then decays with Q's own dynamics: the estimate glides from ``d_hat_n`` to the true value
        instead of jumping. Used when the estimate is switched into the loop (e.g. after take-off).
        """
        if not math.isfinite(d_hat_n):
            raise ValueError(f"d_hat_n must be finite, got {d_hat_n}")
        shift = self.last_raw_n - d_hat_n
        nq = self._aq.shape[0]
        self._xq = self._xq + np.linalg.solve(np.eye(nq) - self._aq, self._bq_vec * shift)
        self.last_beta_n += shift
        self.last_raw_n = d_hat_n
        lo, hi = self.params.d_hat_min_n, self.params.d_hat_max_n
        self.last_d_hat_n = lo if d_hat_n < lo else hi if d_hat_n > hi else d_hat_n
        self.saturated = self.last_d_hat_n != d_hat_n

    def update(self, z_m: float, u_applied_n: float) -> float:
        """One period: newest height ``z_m`` (m, z up) and the vertical force applied over the
        previous period ``u_applied_n`` (N, z up). Returns ``d_hat`` (N, clamped).

        Raises
        ------
        ValueError
            On a non-finite input (the state is left untouched).
        """
        if not (math.isfinite(z_m) and math.isfinite(u_applied_n)):
            raise ValueError(f"DOB update needs finite inputs, got z_m={z_m}, u_applied_n={u_applied_n}")
        xq = self._aq @ self._xq + self._bq_vec * (u_applied_n - self.weight_n)
        beta = float(self._cq_vec @ xq)
        alpha = float(self._cd_vec @ self._xd) + self._dd_scalar * z_m
        self._xd = self._ad @ self._xd + self._bd_vec * z_m
        self._xq = xq
        raw = alpha - beta
        lo, hi = self.params.d_hat_min_n, self.params.d_hat_max_n
        d_hat = lo if raw < lo else hi if raw > hi else raw
        self.last_alpha_n, self.last_beta_n, self.last_raw_n = alpha, beta, raw
        self.last_d_hat_n = d_hat
        self.saturated = d_hat != raw
        return d_hat
