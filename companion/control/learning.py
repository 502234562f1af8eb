"""Nominal tracking system, error system E and learning-filter synthesis (paper section 5).

Pure math, no I/O. Everything is written in the paper frame (z up), in deviations
about hover: the constant hover thrust ``m g`` and the constant reference cancel
out of every signal used here.

Signals and signs
-----------------
* ``d_p`` : predicted input disturbance, newtons, z up; a box is negative
  (``-m_box g``); zero before the grasp.
* ``e_p = r - z_p`` : predicted tracking error of the *nominal* tracking system
  (nominal plant ``G_n``, controller ``C``, DOB ``Q`` and ``D``) driven by ``d_p``;
  with ``r`` constant it is the deviation that ``d_p`` causes, in metres.
* ``d_f = L e_p`` : the learning signal (feed-forward), newtons, subtracted from the
  thrust command exactly like the DOB estimate: ``u1 = u_bar - d_hat - d_f``.
* ``E`` : the error system from ``e_p`` to the actual error ``e`` when ``d_f`` is
  applied and the real disturbance equals ``d_p``.  With ``T`` the closed-loop map
  from ``d_f`` to ``e``, ``E = 1 + T L``.

The learning filter
-------------------
``L(z) = z^p F(z)`` where ``F`` is an FIR of ``N`` taps fitted here and ``p >= 0``
is the look-ahead (legitimate because ``e_p`` is known before the flight).  Note
that ``T`` is *not* the map from ``d_p`` to ``-e_p``: the DOB cancels ``d`` at low
frequency (``d`` reaches the plant through ``1 - Q``) but leaves ``d_f`` alone
(the DOB's ``Q`` sees the applied thrust, ``d_f`` included), so ``T(1) = 1/C(1)``
while ``e_p`` holds no DC.  The ideal ``L = -1/T`` is the model inverse of the
closed loop (double-difference action through ``G_n^-1``); it is improper by
``G_n``'s relative degree and, for the ZOH double integrator, has a pole at ``z = -1``
(the sampling zero), so a causal FIR approximates it over ``e_p``'s band only, and a look-ahead FIR
approximates it everywhere except near ``z = -1``.  ``E`` is linear in the taps
for a fixed ``p``, so they come from one linear programme (minimax of ``|E|``
over ``e_p``'s energy band, with ``|E|`` capped elsewhere).

For ``p > 0``, ``E`` itself is not causal; this module works with the causal
``E_p = z^-p E = z^-p + T F`` (same magnitude response, same H-infinity norm),
and the time-domain error is ``e(k) = y(k + p)`` where ``y = E_p e_p``.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from companion.control import lti
from companion.control.lti import StateSpace


log = logging.getLogger(__name__)

__all__ = [
    "LearningFilter",
    "TrackingLoop",
    "as_discrete_ss",
    "dense_grid",
    "energy_band",
    "error_system",
    "error_system_paper",
    "flight_tracking_loop",
    "feedback_response",
    "freq_response",
    "linearised_z_controller",
    "nominal_plant",
    "predicted_error",
    "simulate",
]


# ---------------------------------------------------------------------------
# Systems
# ---------------------------------------------------------------------------

def as_discrete_ss(sys: Any, ts_s: float, *, name: str) -> StateSpace:
    """Return ``sys`` as a discrete :class:`~companion.control.lti.StateSpace` at ``ts_s``.

    Parameters
    ----------
    sys : tuple (A, B, C, D) of array-likes, a state space (this package's or python-control's), or a python-control TransferFunction
        The system. Tuples are taken to be at sample time ``ts_s``.
    ts_s : float
        Sample time, s (> 0).
    name : str
        Name used in error messages and as the system's name.

    Raises
    ------
    ValueError
        If the matrices are inconsistent, non-finite, or the sample time differs.
    """
    if isinstance(sys, (tuple, list)):
        if len(sys) != 4:
            raise ValueError(f"{name}: expected (A, B, C, D), got {len(sys)} items")
        a, b, c, d = (np.atleast_2d(np.asarray(m, dtype=float)) for m in sys)
        d = d.reshape(-1, 1) if d.size == 1 else d
        n = 0 if a.size == 0 else a.shape[0]
        a = a.reshape(n, n)
        b = b.reshape(n, -1) if n else np.zeros((0, d.shape[1]))
        c = c.reshape(-1, n) if n else np.zeros((d.shape[0], 0))
        for label, m in (("A", a), ("B", b), ("C", c), ("D", d)):
            if not np.all(np.isfinite(m)):
                raise ValueError(f"{name}: {label} holds non-finite values")
        if b.shape[1] != d.shape[1] or c.shape[0] != d.shape[0]:
            raise ValueError(f"{name}: inconsistent shapes A{a.shape} B{b.shape} C{c.shape} D{d.shape}")
        return lti.ss(a, b, c, d, ts_s, name=name)
    if not hasattr(sys, "A") and hasattr(sys, "num") and hasattr(sys, "den"):
        import control  # a python-control transfer function: only its own toolbox converts it

        sys = control.tf2ss(sys)
    if not all(hasattr(sys, k) for k in ("A", "B", "C", "D", "dt")):
        raise ValueError(f"{name}: expected (A, B, C, D) or a state space, got {type(sys).__name__}")
    if sys.dt is None or sys.dt == 0 or (sys.dt is not True and not math.isclose(sys.dt, ts_s, rel_tol=1e-9)):
        raise ValueError(f"{name}: sample time {sys.dt!r} differs from {ts_s} s")
    return lti.ss(sys.A, sys.B, sys.C, sys.D, ts_s, name=name)


def nominal_plant(mass_kg: float, ts_s: float, actuator_time_constant_s: float = 0.0) -> StateSpace:
    """ZOH-discretised vertical dynamics ``G_n``: force (N) -> [z (m), vz (m/s)].

    Without actuator lag (the paper): ``m z'' = f``, one input ``f = u + d``,
    ``A = [[1, Ts], [0, 1]]``, ``B = [Ts^2/(2m), Ts/m]``, ``C = I``.

    With ``actuator_time_constant_s = tau > 0``: the commanded thrust reaches the body
    through ``1/(tau s + 1)`` (the motors) while the disturbance acts on the body
    directly; two inputs ``[u, d]``, states ``[z, vz, thrust]``.
    """
    if not (mass_kg > 0 and ts_s > 0 and actuator_time_constant_s >= 0):
        raise ValueError(f"need mass_kg > 0, ts_s > 0, actuator_time_constant_s >= 0, got "
                         f"{mass_kg}, {ts_s}, {actuator_time_constant_s}")
    if actuator_time_constant_s == 0:
        a = np.array([[1.0, ts_s], [0.0, 1.0]])
        b = np.array([[ts_s**2 / (2.0 * mass_kg)], [ts_s / mass_kg]])
        return lti.ss(a, b, np.eye(2), np.zeros((2, 1)), ts_s, name="G_n")
    tau = actuator_time_constant_s
    ac = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0 / mass_kg], [0.0, 0.0, -1.0 / tau]])
    bc = np.array([[0.0, 0.0], [0.0, 1.0 / mass_kg], [1.0 / tau, 0.0]])
    big = np.zeros((5, 5))
    big[:3, :3], big[:3, 3:] = ac * ts_s, bc * ts_s
    e = scipy.linalg.expm(big)
    return lti.ss(e[:3, :3], e[:3, 3:], np.eye(3)[:2], np.zeros((2, 2)), ts_s, name="G_n")


def linearised_z_controller(mass_kg: float, kp_1_s2: float, kd_1_s: float, ts_s: float) -> StateSpace:
    """The baseline's z channel about hover, ``u_bar = m (kp e_z + kd e_vz)``: [e_z, e_vz] -> N."""
    return lti.ss(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((1, 0)),
                      [[mass_kg * kp_1_s2, mass_kg * kd_1_s]], ts_s, name="C")


@dataclass(frozen=True, eq=False)
class TrackingLoop:
    """The nominal tracking system's blocks, exactly as used in flight.

    Attributes
    ----------
    plant : StateSpace
        ``G_n``: force ``f = u + d`` (N), or ``[u, d]`` (N, N) when the actuator is modelled,
        -> position z (m) as output 0 [, vz (m/s) as output 1].
    controller : StateSpace
        ``C``: error(s) -> ``u_bar`` (N). One input: ``e_z``; two inputs: ``[e_z, e_vz]``.
    q_filter : StateSpace
        DOB ``Q``: applied thrust deviation (N) -> ``beta`` (N).
    plant_inverse : StateSpace
        DOB ``D``: position z (m) -> ``alpha`` (N), or vz (m/s) when ``dob_input`` is ``"vz"``.
    ts_s : float
        Sample time, s.
    dob_input : str
        The plant output ``D`` reads: ``"z"`` (default) or ``"vz"`` (velocity DOB; needs ``G_n``'s vz).
    """

    plant: StateSpace
    controller: StateSpace
    q_filter: StateSpace
    plant_inverse: StateSpace
    ts_s: float
    dob_input: str = "z"

    @classmethod
    def build(cls, *, plant: Any, controller: Any, q_filter: Any, plant_inverse: Any, ts_s: float,
              dob_input: str = "z") -> "TrackingLoop":
        """Validate and convert the four blocks (tuples or python-control systems)."""
        g = as_discrete_ss(plant, ts_s, name="G_n")
        c = as_discrete_ss(controller, ts_s, name="C")
        q = as_discrete_ss(q_filter, ts_s, name="Q")
        d = as_discrete_ss(plant_inverse, ts_s, name="D")
        if g.ninputs not in (1, 2) or c.noutputs != 1 or q.ninputs != 1 or q.noutputs != 1:
            raise ValueError("G_n takes f = u + d or [u, d]; Q is SISO; C has one output")
        if d.ninputs != 1 or d.noutputs != 1:
            raise ValueError("D must map z to one force")
        if c.ninputs not in (1, 2) or c.ninputs > g.noutputs:
            raise ValueError(f"C has {c.ninputs} inputs; G_n provides {g.noutputs} outputs (z[, vz])")
        if np.any(g.D != 0):
            raise ValueError("G_n must be strictly proper (zero feedthrough)")
        if dob_input not in ("z", "vz") or (dob_input == "vz" and g.noutputs < 2):
            raise ValueError(f"dob_input {dob_input!r}: 'z', or 'vz' with G_n providing vz")
        return cls(g, c, q, d, float(ts_s), dob_input)

    def interconnect(self, extra: list[StateSpace], inplist: list[str], outlist: list[str]) -> StateSpace:
        """The DOB loop with named signals, plus ``extra`` blocks feeding ``df``/reading ``e``.

        Signals: ``f = u + w`` into ``G_n``; ``u = u_bar - alpha + beta - df``;
        ``e = -z`` (deviation of ``r - z``) and ``ev = -vz``. The states are ``G_n``'s, ``C``'s,
        ``Q``'s, ``D``'s, then the ``extra`` blocks' (see :func:`companion.control.lti.interconnect`).
        """
        ts = self.ts_s
        nz = self.plant.noutputs
        g_in = ["f"] if self.plant.ninputs == 1 else ["u", "w"]
        g = self.plant.renamed(inputs=g_in, outputs=["z", "vz"][:nz] + [f"gy{i}" for i in range(2, nz)], name="G")
        c = self.controller.renamed(inputs=["e", "ev"][: self.controller.ninputs], outputs=["ubar"], name="C")
        q = self.q_filter.renamed(inputs=["u"], outputs=["beta"], name="Q")
        d = self.plant_inverse.renamed(inputs=[self.dob_input], outputs=["alpha"], name="D")
        sums = [
            lti.summing_junction(["ubar", "-alpha", "beta", "-df"], "u", ts, name="sum_u"),
            lti.summing_junction(["-z"], "e", ts, name="neg_z"),
        ]
        if self.plant.ninputs == 1:
            sums.append(lti.summing_junction(["u", "w"], "f", ts, name="sum_f"))
        if nz >= 2:
            sums.append(lti.summing_junction(["-vz"], "ev", ts, name="neg_vz"))
        return lti.interconnect([g, c, q, d, *sums, *extra], inplist, outlist)

    @functools.cached_property
    def _closed_loop(self) -> StateSpace:
        return self.interconnect([], ["w", "df"], ["e", "u"]).renamed(name="nominal")

    def closed_loop(self) -> StateSpace:
        """The nominal tracking system: inputs ``[w, df]`` (N) -> outputs ``[e (m), u (N)]``."""
        return self._closed_loop


def flight_tracking_loop(config: Any = None, *, actuator_time_constant_s: float = 0.0) -> TrackingLoop:
    """The nominal tracking system built from the flight's own blocks.

    ``C`` is the baseline's z channel (:meth:`BacksteppingPositionController.z_channel`),
    ``Q`` and ``D`` are :meth:`ConventionalDob.q_filter` / :meth:`ConventionalDob.plant_inverse`
    of the DOB that :class:`~companion.control.pipeline.ControlPipeline` builds from
    ``config``, and ``G_n`` is the ZOH double integrator of the DOB's nominal mass with
    outputs ``[z, vz]``. Built once per configuration per process (the loop is immutable; a
    campaign asks for it once per plan).

    Parameters
    ----------
    config : PipelineConfig, optional
        Defaults to ``PipelineConfig()`` (1.2 kg airframe, default DOB).
    actuator_time_constant_s : float
        Motor lag included in ``G_n`` (s, default 0: the paper's double integrator; the
        default airframe's motors have 0.03).  The lag is the largest gap between the
        double integrator and the vehicle; modelling it makes ``d_f`` lead the motors.
    """
    from companion.control.pipeline import PipelineConfig

    cfg = config if config is not None else PipelineConfig()
    try:
        hash(cfg)
    except TypeError:  # a configuration that cannot be a key is built every time
        return _build_flight_tracking_loop(cfg, float(actuator_time_constant_s))
    return _flight_tracking_loop(cfg, float(actuator_time_constant_s))


def _build_flight_tracking_loop(config: Any, actuator_time_constant_s: float) -> TrackingLoop:
    from companion.control.pipeline import ControlPipeline

    pipe = ControlPipeline(config, warm=False)  # its blocks only: it is never stepped
    ts = pipe.config.sample_time_s
    return TrackingLoop.build(
        plant=nominal_plant(pipe.dob.mass_kg, ts, actuator_time_constant_s),
        controller=pipe.baseline.z_channel().controller_matrices(),
        q_filter=pipe.dob.q_filter(), plant_inverse=pipe.dob.plant_inverse(), ts_s=ts,
        dob_input="vz" if pipe.dob.params.plant_input == "velocity" else "z")


_flight_tracking_loop = functools.lru_cache(maxsize=8)(_build_flight_tracking_loop)


def simulate(sys: StateSpace, u: np.ndarray) -> np.ndarray:
    """Zero-initial-state response of a discrete state space (inputs: rows of ``u``)."""
    u = np.asarray(u, dtype=float)
    u2 = u.reshape(-1, 1) if u.ndim == 1 else u
    a, b, c, d = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    x = np.zeros(a.shape[0])
    bu = u2 @ b.T
    y = u2 @ d.T
    xs = np.empty((u2.shape[0], a.shape[0]))
    for k in range(u2.shape[0]):
        xs[k] = x
        x = a @ x + bu[k]
    y += xs @ c.T
    return y[:, 0] if y.shape[1] == 1 and u.ndim == 1 else y


def predicted_error(loop: TrackingLoop, d_p_n: np.ndarray) -> np.ndarray:
    """``e_p`` (m): the nominal tracking system's error driven by ``d_p`` (N), zero initial state."""
    d_p_n = np.asarray(d_p_n, dtype=float)
    if d_p_n.ndim != 1 or d_p_n.size == 0 or not np.all(np.isfinite(d_p_n)):
        raise ValueError("d_p must be a non-empty 1-D sequence of finite newtons")
    cl = loop.closed_loop()
    return simulate(cl.subsystem([0], [0]), d_p_n)


def feedback_response(loop: TrackingLoop) -> StateSpace:
    """``T``: the closed-loop map from ``d_f`` (N) to ``e`` (m), so that ``E = 1 + T L``."""
    cl = loop.closed_loop()
    return cl.subsystem([1], [0], name="T")


def dense_grid(points: int = 3000) -> np.ndarray:
    """Frequencies in rad/sample: log-spaced 1e-5..pi plus linear 0..pi, sorted."""
    return np.unique(np.concatenate([np.geomspace(1e-5, math.pi, points), np.linspace(0.0, math.pi, points // 2)]))


#: Responses already computed in this process, by system and frequencies: a campaign certifies
#: one filter per box class on one loop, with the same grids (bounded; the arrays are read-only).
_RESPONSES = lti.DigestMemo(32)


def freq_response(sys: StateSpace, omega_rad: np.ndarray) -> np.ndarray:
    """Complex response of a SISO discrete system at ``omega_rad`` (rad per sample).

    Laub's method (:meth:`~companion.control.lti.StateSpace.frequency_response`), evaluated in
    increasing frequency; a grid of more than 64 points is memoised per process (the result is
    read-only).
    """
    omega = np.asarray(omega_rad, dtype=float).reshape(-1)
    key = lti.digest(sys, omega) if omega.size > 64 else None
    known = _RESPONSES.get(key) if key is not None else None
    if known is not None:
        return known
    order = np.argsort(omega, kind="stable")
    out = np.empty(omega.size, dtype=complex)
    out[order] = sys.frequency_response(omega[order])[0, 0]
    if key is not None:
        out.flags.writeable = False
        _RESPONSES.put(key, out)
    return out


# ---------------------------------------------------------------------------
# The learning filter
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class LearningFilter:
    """``L(z) = z^p * sum_j taps[j] z^-j``, i.e. ``d_f(k) = sum_j taps[j] e_p(k + p - j)``.

    Attributes
    ----------
    taps : tuple of float
        FIR taps, N/m (newtons of feed-forward per metre of ``e_p``).
    lookahead_steps : int
        ``p`` >= 0, samples of look-ahead (0: causal).
    ts_s : float
        Sample time, s (> 0).
    """

    taps: tuple[float, ...]
    lookahead_steps: int
    ts_s: float

    def __post_init__(self) -> None:
        if not self.taps or not all(math.isfinite(t) for t in self.taps):
            raise ValueError("taps must be a non-empty tuple of finite numbers")
        if self.lookahead_steps < 0:
            raise ValueError(f"lookahead_steps must be >= 0, got {self.lookahead_steps}")
        if not self.ts_s > 0:
            raise ValueError(f"ts_s must be > 0, got {self.ts_s}")

    @property
    def kind(self) -> str:
        """``"causal"`` or ``"lookahead"``."""
        return "lookahead" if self.lookahead_steps else "causal"

    def causal_part(self) -> StateSpace:
        """``F(z)`` and ``z^-p`` sharing one shift register: input ``ep``, outputs ``[df, ep_delayed]``.

        ``df = F ep`` is ``L`` without its ``z^p`` advance; ``ep_delayed = z^-p ep``.
        """
        taps = np.asarray(self.taps, dtype=float)
        p = self.lookahead_steps
        n = max(taps.size - 1, p)              # x_i = input(k - i - 1), i = 0..n-1
        a = np.eye(n, k=-1)
        b = np.zeros((n, 1))
        if n:
            b[0, 0] = 1.0
        c = np.zeros((2, n))
        c[0, : taps.size - 1] = taps[1:]
        d = np.array([[taps[0]], [1.0 if p == 0 else 0.0]])
        if p:
            c[1, p - 1] = 1.0
        return lti.ss(a, b, c, d, self.ts_s, inputs=["ep"], outputs=["df", "ep_delayed"], name="L")

    def apply(self, e_p_m: np.ndarray, *, extra_samples: int = 0, tail: str = "zero") -> tuple[int, np.ndarray]:
        """The feed-forward ``d_f(k) = sum_j taps[j] e_p(k + p - j)`` (N).

        ``e_p`` is taken as zero before its sample 0. After its end it is zero (``tail="zero"``)
        or holds its final value (``tail="hold"``). The look-ahead taps are large (|L(-1)| ~ 1e5
        N/m): a zero-padded end turns the ``e_p`` still left at the end (tens of micrometres)
        into a kick of several newtons in the plan's last ``p`` samples; holding the final
        value leaves no artificial edge for the filter to see.

        Returns
        -------
        first_step : int
            ``-p``: the step (relative to ``e_p``'s sample 0) of ``d_f``'s first sample.
        d_f_n : ndarray
            ``len(e_p) + p + extra_samples`` samples, the first at ``first_step``.
        """
        e = np.asarray(e_p_m, dtype=float)
        p = self.lookahead_steps
        padded = np.concatenate([e, _tail_padding(e, extra_samples + p, tail)])
        # out[i] is d_f at step i - p = sum_j taps_j e_p(i - j).
        return -p, np.convolve(padded, np.asarray(self.taps, dtype=float))[: padded.size]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping."""
        return {"kind": self.kind, "taps": list(self.taps), "lookahead_steps": self.lookahead_steps,
                "ts_s": self.ts_s}


def _tail_padding(e_p_m: np.ndarray, n: int, tail: str) -> np.ndarray:
    """``n`` samples continuing ``e_p`` past its end: zeros, or its final value held."""
    if tail == "zero" or e_p_m.size == 0:
        return np.zeros(n)
    if tail == "hold":
        return np.full(n, e_p_m[-1])
    raise ValueError(f"tail must be 'zero' or 'hold', got {tail!r}")


def error_system(loop: TrackingLoop, filt: LearningFilter) -> StateSpace:
    """``E_p = z^-p E`` from ``e_p`` to ``e`` by interconnection (:func:`companion.control.lti.interconnect`).

    The deviation loop (``G_n``, ``C``, ``Q``, ``D``) is driven by ``-d_f`` with
    ``d_f = F e_p`` (the look-ahead advance moved onto the direct path as a
    ``p``-step delay), and ``e = z^-p e_p + e~``.  For a causal filter this is ``E``.
    """
    tot = lti.summing_junction(["ep_delayed", "e"], "e_total", loop.ts_s, name="sum_e")
    return loop.interconnect([filt.causal_part(), tot], ["ep"], ["e_total"]).renamed(name="E")


def error_system_paper(loop: TrackingLoop, l_filter: "LearningFilter | StateSpace") -> StateSpace:
    """``E`` from the paper's closed form (section 5), for a causal ``L`` (filter or SISO state space).

    Generalised to a controller acting on several plant outputs: ``C_G`` in the
    ``C`` rows is the plant outputs ``C`` reads, ``C_G`` in the ``D`` rows and in
    ``C_E`` is the z output.  Requires ``D_G = 0`` and ``D_Q = 0`` (as the paper).
    """
    if isinstance(l_filter, LearningFilter):
        if l_filter.lookahead_steps:
            raise ValueError("the paper's closed form is for a causal L (lookahead_steps = 0)")
        full = l_filter.causal_part()
        filt_ss = full.subsystem([0], [0])
    else:
        filt_ss = as_discrete_ss(l_filter, loop.ts_s, name="L")
    if filt_ss.ninputs != 1 or filt_ss.noutputs != 1:
        raise ValueError("L must be SISO (e_p -> d_f)")
    g, c, q, d = loop.plant, loop.controller, loop.q_filter, loop.plant_inverse
    if loop.dob_input != "z":
        raise ValueError("the paper's closed form has D read the height")
    if g.ninputs != 1:
        raise ValueError("the paper's closed form has u and d share G_n's input (no actuator model)")
    if np.any(q.D != 0):
        raise ValueError("the paper's closed form assumes D_Q = 0")
    ag, bg = np.asarray(g.A), np.asarray(g.B)
    cgz = np.asarray(g.C)[:1, :]
    cgc = np.asarray(g.C)[: c.ninputs, :]
    ad, bd, cd, dd = (np.asarray(m) for m in (d.A, d.B, d.C, d.D))
    aq, bq, cq = (np.asarray(m) for m in (q.A, q.B, q.C))
    ac, bc, cc, dc = (np.asarray(m) for m in (c.A, c.B, c.C, c.D))
    al, bl, cl, dl = (np.asarray(m) for m in (filt_ss.A, filt_ss.B, filt_ss.C, filt_ss.D))
    ng, nd, nq, nc, nl = ag.shape[0], ad.shape[0], aq.shape[0], ac.shape[0], al.shape[0]
    # u - u_p = K x + (-D_L) e_p with K the first row of the paper's A_E divided by B_G.
    k_g = -(dc @ cgc + dd @ cgz)
    k = np.hstack([k_g, -cd, cq, cc, -cl])                     # 1 x n
    z = np.zeros
    rows = [
        np.hstack([ag, z((ng, nd + nq + nc + nl))]) + bg @ k,
        np.hstack([bd @ cgz, ad, z((nd, nq + nc + nl))]),
        np.hstack([z((nq, ng + nd)), aq, z((nq, nc + nl))]) + bq @ k,
        np.hstack([-bc @ cgc, z((nc, nd + nq)), ac, z((nc, nl))]),
        np.hstack([z((nl, ng + nd + nq + nc)), al]),
    ]
    a_e = np.vstack(rows)
    b_e = np.vstack([-bg @ dl, z((nd, 1)), -bq @ dl, z((nc, 1)), bl])
    c_e = np.hstack([-cgz, z((1, nd + nq + nc + nl))])
    return lti.ss(a_e, b_e, c_e, [[1.0]], loop.ts_s, name="E_paper")


# ---------------------------------------------------------------------------
# Energy band and synthesis
# ---------------------------------------------------------------------------

def energy_band(signal: np.ndarray, fraction: float, ts_s: float) -> tuple[float, float]:
    """The band ``[f_lo, f_hi]`` (Hz) holding ``fraction`` of the signal's energy.

    The excluded energy is split evenly: ``(1 - fraction)/2`` lies below ``f_lo``
    and as much above ``f_hi``.  The spectrum is the zero-padded FFT (16x length).
    """
    x = np.asarray(signal, dtype=float)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    if x.size < 2 or not np.any(x):
        raise ValueError("e_p is empty or identically zero: nothing to compensate")
    n_fft = 1 << int(math.ceil(math.log2(16 * x.size)))
    spec = np.abs(np.fft.rfft(x, n_fft)) ** 2
    spec[1:-1] *= 2.0
    cum = np.cumsum(spec) / np.sum(spec)
    freqs = np.fft.rfftfreq(n_fft, ts_s)
    tail = (1.0 - fraction) / 2.0
    i_lo = int(np.searchsorted(cum, tail))
    i_hi = int(np.searchsorted(cum, 1.0 - tail))
    return float(freqs[max(i_lo - 1, 0)]), float(freqs[min(i_hi, freqs.size - 1)])
