"""In-process closed-loop simulation: ControlPipeline on the stub's Simulator, no MAVLink.

The same :class:`~companion.control.pipeline.ControlPipeline` the live loop uses is stepped once
per control period with ``Simulator.measure()``; its setpoint is held by the simulator for that
period (what lockstep does over UDP, minus the transport). Used for DOB tuning, for generating
disturbance sequences (training data) and for checking the learning filter.

Time: the simulation starts at mission time 0 (the simulator's boot). The box is grabbed at the
first control step at or after ``t_grasp_s`` and released likewise at ``t_release_s``; the load
then builds up over the stub's ``payload.transient_s``.

Feed-forward sequences (the learning filter's ``d_f``) are indexed from those events: element
``i`` of ``feedforward_grasp_n`` is added at control step ``k_grasp - feedforward_lead_steps + i``
(and the same for release), so a non-causal filter may start before the event.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.control.baseline import Reference
from companion.control.pipeline import ControlPipeline, PipelineConfig, VehicleSample

__all__ = ["OfflineResult", "simulate_payload_hover", "min_jerk"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class OfflineResult:
    """Recorded signals of one offline flight (paper frame, z up, SI units), one row per control step.

    Attributes
    ----------
    t_s : (N,) array
        Mission time of each control step.
    ref_pos_m, ref_vel_m_s : (N, 3) arrays
        Reference.
    pos_m, vel_m_s : (N, 3) arrays
        True state at the step (ENU).
    z_meas_m : (N,) array
        Measured height fed to the pipeline.
    u_bar_n, d_hat_n, d_f_n, u1_n, u_applied_n : (N,) arrays
        Pipeline signals (``u1 = u_bar - d_hat - d_f``; ``u_applied`` is what the DOB is fed next).
    thrust_norm : (N,) array
        Normalised thrust sent.
    box_force_n : (N,) array
        True box force along z up (the paper's ``d``; a hanging box is negative).
    e_z_m : (N,) array
        True height error ``z_ref - z``.
    valid : (N,) bool array
        Whether the pipeline produced a setpoint.
    k_grasp, k_release : int
        Control-step indices of the grab and the release (-1 if none).
    crashed : bool
        The stub flagged a crash.
    """

    t_s: Array
    ref_pos_m: Array
    ref_vel_m_s: Array
    pos_m: Array
    vel_m_s: Array
    z_meas_m: Array
    u_bar_n: Array
    d_hat_n: Array
    d_f_n: Array
    u1_n: Array
    u_applied_n: Array
    thrust_norm: Array
    box_force_n: Array
    e_z_m: Array
    valid: NDArray[np.bool_]
    k_grasp: int
    k_release: int
    crashed: bool


def min_jerk(t_s: float, duration_s: float) -> tuple[float, float, float]:
    """Minimum-jerk blend from 0 to 1 over ``duration_s``: ``(s, s', s'')`` at ``t_s``."""
    if t_s <= 0.0:
        return 0.0, 0.0, 0.0
    if t_s >= duration_s:
        return 1.0, 0.0, 0.0
    u = t_s / duration_s
    s = u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
    ds = 30.0 * u * u * (1.0 - u) * (1.0 - u) / duration_s
    dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / (duration_s * duration_s)
    return s, ds, dds


def _sequence(values: ArrayLike | None, name: str) -> Array:
    if values is None:
        return np.zeros(0)
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    return a


_NAN = float("nan")


class _DelayLine:
    """One direction of a link, in whole control periods: fixed delay plus uniform integer jitter.

    Items sent in the same step with the same delay keep their order; with jitter they may be
    overtaken, as datagrams over UDP are.
    """

    def __init__(self, delay_steps: int, jitter_steps: int, rng: np.random.Generator) -> None:
        self._delay, self._jitter, self._rng = delay_steps, jitter_steps, rng
        self._pending: list[tuple[int, int, object]] = []  # heap of (arrival step, sequence, item)
        self._seq = 0

    def send(self, k: int, item: object) -> None:
        extra = int(self._rng.integers(0, self._jitter + 1)) if self._jitter else 0
        heapq.heappush(self._pending, (k + self._delay + extra, self._seq, item))
        self._seq += 1

    def receive(self, k: int) -> list:
        out = []
        while self._pending and self._pending[0][0] <= k:
            out.append(heapq.heappop(self._pending)[2])
        return out


def _links(delay_steps: tuple[int, int], jitter_steps: tuple[int, int], seed: int
           ) -> tuple[_DelayLine, _DelayLine] | None:
    """(telemetry, setpoint) delay lines, or None for the ideal link."""
    values = tuple(delay_steps) + tuple(jitter_steps)
    if len(values) != 4 or not all(isinstance(v, (int, np.integer)) and v >= 0 for v in values):
        raise ValueError(f"link_delay_steps and link_jitter_steps must be pairs of integers >= 0, "
                         f"got {delay_steps}, {jitter_steps}")
    if not any(values):
        return None
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x11AC]))
    return (_DelayLine(int(values[0]), int(values[2]), rng), _DelayLine(int(values[1]), int(values[3]), rng))


def simulate_payload_hover(
    pipeline_config: PipelineConfig | None = None,
    stub_params: object | None = None,
    seed: int = 0,
    *,
    duration_s: float = 20.0,
    reference_m: tuple[float, float, float] = (1.0, 1.0, 1.0),
    yaw_rad: float = 0.5 * math.pi,
    t_grasp_s: float | None = 5.0,
    t_release_s: float | None = 15.0,
    payload_mass_kg: float | None = None,
    takeoff_s: float | None = None,
    feedforward_grasp_n: ArrayLike | None = None,
    feedforward_release_n: ArrayLike | None = None,
    feedforward_lead_steps: int = 0,
    feedforward: object | None = None,
    load_delay_s: float = 0.0,
    link_delay_steps: tuple[int, int] = (0, 0),
    link_jitter_steps: tuple[int, int] = (0, 0),
) -> OfflineResult:
    """Fly a hover with a box grab and release, offline.

    Parameters
    ----------
    pipeline_config : PipelineConfig, optional
        Controller configuration (defaults: conventional DOB).
    stub_params : sitl_stub.params.StubParams, optional
        Simulated vehicle (defaults; sensor noise on).
    seed : int
        Seed of the stub's estimator noise.
    duration_s : float
        Flight length (s, > 0).
    reference_m : tuple of 3 float
        Hover point, paper frame ENU (m).
    yaw_rad : float
        Reference yaw, ENU (default pi/2: facing north, the stub's boot heading).
    t_grasp_s, t_release_s : float or None
        Mission times of the grab and the release (None: no such event).
    payload_mass_kg : float, optional
        Box mass (default: the stub's ``payload.mass_kg``).
    takeoff_s : float, optional
        If given, start on the floor at the origin and climb to ``reference_m`` along a
        minimum-jerk profile of this duration; otherwise start hovering at ``reference_m``.
    feedforward_grasp_n, feedforward_release_n : array_like, optional
        Feed-forward ``d_f`` sequences (N) indexed from the grab / release step.
    feedforward_lead_steps : int
        How many steps before each event the sequences start (>= 0).
    feedforward : object, optional
        A flight feed-forward (``value(steps_since_grasp, steps_since_release)``, as
        :class:`companion.flight.Feedforward`), added to the sequences; if it has
        ``observe(time_s, output)``, that is called with every step's ControlOutput.
    load_delay_s : float
        The simulator's grab and release happen this long after the companion's (s, >= 0):
        a late onset the companion does not know about.
    link_delay_steps : tuple of 2 int
        Fixed link delay, in control periods, of (telemetry to the companion, setpoints to the
        vehicle); default (0, 0). Each >= 0. The companion steps on each sample's own time.
    link_jitter_steps : tuple of 2 int
        Extra delay per packet, uniform in ``0..jitter`` control periods, each direction (drawn from
        the seed); default (0, 0). Packets then arrive out of order, as over UDP: the companion
        answers every sample it receives (its pipeline drops the stale ones), and the vehicle flies
        whichever setpoint arrived last.

    Returns
    -------
    OfflineResult

    Raises
    ------
    ValueError
        On a non-positive duration, non-finite reference or feed-forward values, or a negative lead.
    """
    from sitl_stub import dynamics as dyn
    from sitl_stub.params import StubParams
    from sitl_stub.sensors import E_ACC, E_POS, E_Q, E_VEL
    from sitl_stub.sim import Simulator

    if (E_POS, E_VEL, E_ACC, E_Q) != (0, 3, 6, 9):  # the unpacking of measure_array() below
        raise RuntimeError("sitl_stub.sensors estimate layout changed; update lab.inprocess")

    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be a positive number, got {duration_s}")
    ref_p = tuple(float(v) for v in reference_m)
    if len(ref_p) != 3 or not all(math.isfinite(v) for v in ref_p) or not math.isfinite(yaw_rad):
        raise ValueError(f"reference_m must be three finite numbers and yaw_rad finite, got {reference_m}, {yaw_rad}")
    if feedforward_lead_steps < 0:
        raise ValueError(f"feedforward_lead_steps must be >= 0, got {feedforward_lead_steps}")
    if takeoff_s is not None and not (math.isfinite(takeoff_s) and takeoff_s > 0.0):
        raise ValueError(f"takeoff_s must be a positive number, got {takeoff_s}")
    cfg = pipeline_config if pipeline_config is not None else PipelineConfig()
    params = stub_params if stub_params is not None else StubParams()
    ff_g = _sequence(feedforward_grasp_n, "feedforward_grasp_n")
    ff_r = _sequence(feedforward_release_n, "feedforward_release_n")

    ts = cfg.sample_time_s
    n = int(round(duration_s / ts))
    k_grasp = -1 if t_grasp_s is None else int(math.ceil(t_grasp_s / ts - 1e-9))
    k_release = -1 if t_release_s is None else int(math.ceil(t_release_s / ts - 1e-9))
    if not (math.isfinite(load_delay_s) and load_delay_s >= 0.0):
        raise ValueError(f"load_delay_s must be >= 0, got {load_delay_s}")
    k_delay = int(round(load_delay_s / ts))
    links = _links(link_delay_steps, link_jitter_steps, seed)
    observe = getattr(feedforward, "observe", None)

    sim = Simulator(params, seed)
    pipeline = ControlPipeline(cfg)
    q_hold = tuple(float(v) for v in frames.q_enu_flu_to_ned_frd(frames.euler_to_quat(0.0, 0.0, yaw_rad)))
    sim.set_armed(True)
    if takeoff_s is None:
        sim.set_attitude_target(q_hold, params.airframe.hover_thrust_norm)
        sim.place(tuple(frames.enu_to_ned(ref_p)), (0.0, 0.0, 0.0),
                  tuple(float(v) for v in frames.quat_to_euler(q_hold)))
        start = ref_p
    else:
        sim.set_attitude_target(q_hold, 0.0)
        start = (0.0, 0.0, 0.0)

    # Per step: one row of recorded signals (converted to arrays after the loop) and the raw stub state.
    rows: list[tuple] = []
    ref_pos = np.empty((n, 3))
    ref_vel = np.empty((n, 3))
    xs = np.empty((n, dyn.N_STATE))  # raw stub state per step, converted to the paper frame after the loop
    x_live = sim.state_view
    still = Reference(ref_p, yaw_rad=yaw_rad)
    ref_pos[:] = still.pos_m
    ref_vel[:] = still.vel_m_s
    delta = tuple(r - s for r, s in zip(ref_p, start))
    step_floats = pipeline.step_floats
    measure = sim.measure_array
    set_target = sim.set_attitude_target
    append = rows.append
    n_ff_g, n_ff_r = ff_g.size, ff_r.size

    res = None
    for k in range(n):
        t = k * ts
        if takeoff_s is not None and t < takeoff_s:
            s, ds, dds = min_jerk(t, takeoff_s)
            ref = Reference(tuple(a + s * b for a, b in zip(start, delta)), tuple(ds * b for b in delta),
                            tuple(dds * b for b in delta), yaw_rad)
            ref_pos[k] = ref.pos_m
            ref_vel[k] = ref.vel_m_s
        else:
            ref = still
        if k_grasp >= 0 and k == k_grasp + k_delay:
            sim.grab(payload_mass_kg)
        if k_release >= 0 and k == k_release + k_delay:
            sim.release()
        d_f = 0.0
        if k_grasp >= 0 and n_ff_g:
            i = k - k_grasp + feedforward_lead_steps
            if 0 <= i < n_ff_g:
                d_f += ff_g[i]
        if k_release >= 0 and n_ff_r:
            i = k - k_release + feedforward_lead_steps
            if 0 <= i < n_ff_r:
                d_f += ff_r[i]
        if feedforward is not None:
            g = k - k_grasp if k_grasp >= 0 else None  # negative before the grasp, as in flight
            d_f += feedforward.value(g, k - k_release if 0 <= k_release <= k else None)
        # The estimate as floats (layout sitl_stub.sensors.E_*), what VehicleSample.from_estimate carries.
        xs[k] = x_live
        if links is None:
            pn, pe, pd, vn, ve, vd, an, ae, ad, qw, qx, qy, qz = measure().tolist()[:13]
            t_sim = sim.time_s
            res = step_floats(t_sim, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, (an, ae, ad), ref, d_f)
            if res.valid:
                set_target(res.q_ned_frd, res.thrust_norm)
            if observe is not None:
                observe(t_sim, res)
        else:
            down, up = links
            down.send(k, (sim.time_s, *measure().tolist()[:13]))
            for t_sim, pn, pe, pd, vn, ve, vd, an, ae, ad, qw, qx, qy, qz in down.receive(k):
                res = step_floats(t_sim, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, (an, ae, ad), ref, d_f)
                if res.valid:
                    up.send(k, res)
                if observe is not None:
                    observe(t_sim, res)
            for applied in up.receive(k):
                set_target(applied.q_ned_frd, applied.thrust_norm)
            pd = -x_live[dyn.POS_D]  # no sample this step: the row records the truth's height
        if res is None:
            append((t, -pd, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, -sim.payload_force_n, False))
        else:
            append((t, -pd, res.u_bar_n, res.d_hat_n, res.d_f_n, res.u1_n, res.u_applied_n, res.thrust_norm,
                    -sim.payload_force_n, res.valid))
        sim.step(ts)

    rec = np.array(rows, dtype=np.float64).reshape(n, 10)
    out = {name: rec[:, j].copy() for j, name in enumerate(("t", "zm", "ub", "dh", "df", "u1", "ua", "th", "box"))}
    valid = rec[:, 9] != 0.0

    pos = np.column_stack([xs[:, dyn.POS_E], xs[:, dyn.POS_N], -xs[:, dyn.POS_D]])  # NED -> ENU (frames.ned_to_enu)
    vel = np.column_stack([xs[:, dyn.VEL_E], xs[:, dyn.VEL_N], -xs[:, dyn.VEL_D]])

    return OfflineResult(
        t_s=out["t"],
        ref_pos_m=ref_pos,
        ref_vel_m_s=ref_vel,
        pos_m=pos,
        vel_m_s=vel,
        z_meas_m=out["zm"],
        u_bar_n=out["ub"],
        d_hat_n=out["dh"],
        d_f_n=out["df"],
        u1_n=out["u1"],
        u_applied_n=out["ua"],
        thrust_norm=out["th"],
        box_force_n=out["box"],
        e_z_m=ref_pos[:, 2] - pos[:, 2],
        valid=valid,
        k_grasp=k_grasp,
        k_release=k_release,
        crashed=sim.crashed,
    )
