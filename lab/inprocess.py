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

import copy
import dataclasses
import heapq
import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.control.baseline import Reference
from companion.control.pipeline import ControlPipeline, PipelineConfig, VehicleSample
from companion.control.robust import RobustFeedforward

__all__ = ["OfflineResult", "simulate_payload_hover", "simulate_payload_hovers", "min_jerk"]

Array = NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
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
    payload_mass_kg: float | None = None,
    feedforward: object | None = None,
    **settings: object,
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
    compiled : bool
        Fly the stretches that need no Python in :mod:`lab.compiled_loop` (default True; the
        same flight value for value, several times faster). False: every step in Python.

    Returns
    -------
    OfflineResult

    Raises
    ------
    ValueError
        On a non-positive duration, non-finite reference or feed-forward values, or a negative lead.
    """
    return simulate_payload_hovers([(payload_mass_kg, feedforward)], pipeline_config, stub_params, seed,
                                   **settings)[0]


def simulate_payload_hovers(
    branches: Sequence[tuple[float | None, object | None]],
    pipeline_config: PipelineConfig | None = None,
    stub_params: object | None = None,
    seed: int = 0,
    **settings: object,
) -> list[OfflineResult]:
    """Several flights that differ only in the box and the feed-forward, their common start flown once.

    Each flight is exactly the one :func:`simulate_payload_hover` flies with the same arguments
    and that branch's ``payload_mass_kg`` and ``feedforward``, value for value. Until the box is
    grabbed (or released, if earlier) every branch flies the same steps as long as every
    feed-forward is still zero: those steps are flown once, each feed-forward being asked its value
    and shown each output as in its own flight, and then the flight is copied (simulator, pipeline,
    recorded rows) for the branches that part there. After the box event, branches with the same box
    go on together in the same way until a feed-forward's value is not zero: that branch then flies
    on alone (a feed-forward that never acts shares its whole flight). The campaign flies a sample's
    no-box run and its box runs this way.

    Parameters
    ----------
    branches : sequence of (payload_mass_kg, feedforward)
        One pair per flight (``payload_mass_kg`` None: the stub's default mass; ``feedforward``
        None: none). Each feed-forward object belongs to one branch.
    pipeline_config, stub_params, seed, **settings
        As :func:`simulate_payload_hover` (every keyword argument but ``payload_mass_kg`` and
        ``feedforward``).

    Returns
    -------
    list of OfflineResult
        One per branch, in order.

    Raises
    ------
    ValueError
        As :func:`simulate_payload_hover`; also on no branch, or one feed-forward object given to
        two branches.
    """
    branches = list(branches)
    if not branches:
        raise ValueError("simulate_payload_hovers needs at least one (payload_mass_kg, feedforward) branch")
    ffs = [ff for _, ff in branches if ff is not None]
    if len({id(ff) for ff in ffs}) != len(ffs):
        raise ValueError("each branch needs its own feed-forward object (it keeps that flight's state)")
    out: list[OfflineResult | None] = [None] * len(branches)
    # Groups of branches that still fly the same steps: (flight, branch indices, values already asked
    # at the group's next step, one per feed-forward of the group in index order, or None).
    groups = [(_Flight(pipeline_config, stub_params, seed, **settings), list(range(len(branches))), None)]
    while groups:
        flight, members, first = groups.pop()
        # before the first box event the box does not matter (no grab is flown); after it the group has one box
        before_events = flight.k < flight.common_steps
        mass = branches[members[0]][0]
        group_ffs = [branches[i][1] for i in members if branches[i][1] is not None]
        if len(members) == 1:
            flight.advance(flight.n, mass, group_ffs, shared=False, first_values=first)
            out[members[0]] = flight.result()
            continue
        pending = flight.advance(flight.common_steps if before_events else flight.n, mass, group_ffs,
                                 shared=True, first_values=first)
        if pending is None and flight.k >= flight.n:
            # every feed-forward stayed zero to the end: one flight, each branch its own arrays of it
            result = flight.result()
            for i in members:
                out[i] = result if i == members[-1] else _copy_result(result)
            continue
        if pending is None:
            # the first box event: branches with the same box go on together
            by_mass: dict = {}
            for i in members:
                by_mass.setdefault(branches[i][0], []).append(i)
            parts = [(idx, None) for idx in by_mass.values()]
        else:
            # a feed-forward acts at this step: its branch flies alone, the still-zero ones go on together
            value_of = dict(zip((id(ff) for ff in group_ffs), pending))
            alone, still = [], []
            for i in members:
                ff = branches[i][1]
                (alone if ff is not None and value_of[id(ff)] != 0.0 else still).append(i)
            parts = [([i], [value_of[id(branches[i][1])]]) for i in alone]
            if still:
                parts.append((still, [value_of[id(branches[i][1])] for i in still if branches[i][1] is not None]))
        for j, (idx, values) in enumerate(parts):
            groups.append((flight if j == len(parts) - 1 else flight.copy(), idx, values))
    return out


def _copy_result(result: OfflineResult) -> OfflineResult:
    """``result`` with every array copied."""
    return dataclasses.replace(result, **{f.name: getattr(result, f.name).copy() for f in dataclasses.fields(result)
                                          if isinstance(getattr(result, f.name), np.ndarray)})


class _Flight:
    """One in-process flight between two control steps (its set-up, loop and recorded rows).

    The keyword arguments and their defaults are :func:`simulate_payload_hover`'s.
    """

    def __init__(
        self,
        pipeline_config: PipelineConfig | None,
        stub_params: object | None,
        seed: int,
        *,
        duration_s: float = 20.0,
        reference_m: tuple[float, float, float] = (1.0, 1.0, 1.0),
        yaw_rad: float = 0.5 * math.pi,
        t_grasp_s: float | None = 5.0,
        t_release_s: float | None = 15.0,
        takeoff_s: float | None = None,
        feedforward_grasp_n: ArrayLike | None = None,
        feedforward_release_n: ArrayLike | None = None,
        feedforward_lead_steps: int = 0,
        load_delay_s: float = 0.0,
        link_delay_steps: tuple[int, int] = (0, 0),
        link_jitter_steps: tuple[int, int] = (0, 0),
        compiled: bool = True,
    ) -> None:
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
        self.ff_g = _sequence(feedforward_grasp_n, "feedforward_grasp_n")
        self.ff_r = _sequence(feedforward_release_n, "feedforward_release_n")
        self.lead = int(feedforward_lead_steps)

        self.ts = ts = cfg.sample_time_s
        self.n = int(round(duration_s / ts))
        self.k_grasp = -1 if t_grasp_s is None else int(math.ceil(t_grasp_s / ts - 1e-9))
        self.k_release = -1 if t_release_s is None else int(math.ceil(t_release_s / ts - 1e-9))
        if not (math.isfinite(load_delay_s) and load_delay_s >= 0.0):
            raise ValueError(f"load_delay_s must be >= 0, got {load_delay_s}")
        self.k_delay = int(round(load_delay_s / ts))
        self.links = _links(link_delay_steps, link_jitter_steps, seed)
        #: Steps every branch flies alike if the feed-forwards stay zero: up to the first box event.
        events = [k + self.k_delay for k in (self.k_grasp, self.k_release) if k >= 0]
        self.common_steps = min([self.n, *events])

        self.sim = sim = Simulator(params, seed)
        self.pipeline = ControlPipeline(cfg)
        # the C library's maps (the kernels'), not NumPy's vectorised ones, whose last bit depends on the CPU
        q_hold = tuple(float(v) for v in frames.q_enu_flu_to_ned_frd(frames.euler_to_quat_float(0.0, 0.0, yaw_rad)))
        sim.set_armed(True)
        if takeoff_s is None:
            sim.set_attitude_target(q_hold, params.airframe.hover_thrust_norm)
            sim.place(tuple(frames.enu_to_ned(ref_p)), (0.0, 0.0, 0.0), frames.quat_to_euler_float(*q_hold))
            start = ref_p
        else:
            sim.set_attitude_target(q_hold, 0.0)
            start = (0.0, 0.0, 0.0)
        self.takeoff_s = takeoff_s
        self.start = start
        self.delta = tuple(r - s for r, s in zip(ref_p, start))
        self.yaw_rad = yaw_rad

        # Per step: one row of recorded signals (the compiled loop writes its steps' rows here too)
        # and the raw stub state.
        self.rec = np.empty((self.n, 10))
        self.ref_pos = np.empty((self.n, 3))
        self.ref_vel = np.empty((self.n, 3))
        self.xs = np.empty((self.n, dyn.N_STATE))  # raw stub state per step, converted to the paper frame at the end
        self.still = Reference(ref_p, yaw_rad=yaw_rad)
        self.ref_pos[:] = self.still.pos_m
        self.ref_vel[:] = self.still.vel_m_s
        self.res = None
        self.k = 0
        #: Whether stretches without feed-forward objects may fly in lab.compiled_loop (see there).
        self.compiled = compiled
        if compiled:
            from lab import compiled_loop

            self.compiled = compiled_loop.eligible(self)

    def copy(self) -> "_Flight":
        """An independent flight in the same state (the simulator, the pipeline and the links deep-copied)."""
        new = object.__new__(_Flight)
        new.__dict__.update(self.__dict__)
        # Frozen settings (the simulator's parameters, the pipeline's configuration and reference)
        # are shared, not copied: they cannot change, and copying them was half of the copy's time.
        memo = {id(v): v for obj in (self.sim, self.pipeline) for v in vars(obj).values()
                if dataclasses.is_dataclass(v) and v.__dataclass_params__.frozen}
        new.sim = copy.deepcopy(self.sim, memo)
        new.pipeline = copy.deepcopy(self.pipeline, memo)
        new.links = copy.deepcopy(self.links, memo)
        new.rec = self.rec.copy()
        new.ref_pos = self.ref_pos.copy()
        new.ref_vel = self.ref_vel.copy()
        new.xs = self.xs.copy()
        return new

    def advance(self, k_end: int, payload_mass_kg: float | None, ffs: Sequence[object], *, shared: bool,
                first_values: Sequence[float] | None = None) -> list[float] | None:
        """Fly steps ``self.k .. k_end - 1``.

        ``ffs`` are asked for their value and shown each output every step. Flying a branch
        (``shared`` False) their values are added to ``d_f``; ``first_values`` are the values of the
        first step, already asked. Flying the common start (``shared`` True) the loop stops before
        a step at which any value is not zero and returns the values asked at that step (else None).

        Stretches with no event are flown by :mod:`lab.compiled_loop` when the flight allows it (the
        same steps, value for value): with no feed-forward object, or one robust feed-forward in a
        quiet phase (:mod:`companion.control.robust_quiet`); the rest step by step here.
        """
        if self.compiled and (not ffs or len(ffs) == 1 and isinstance(ffs[0], RobustFeedforward)):
            from companion.control import robust_quiet
            from lab import compiled_loop

            ff = ffs[0] if ffs else None
            events = {k + self.k_delay for k in (self.k_grasp, self.k_release) if k >= 0}
            if ff is not None:  # its phases change at the commands
                events |= {k for k in (self.k_grasp, self.k_release) if k >= 0}
            quiet = None if ff is None else (lambda k: robust_quiet.is_quiet(ff, k, self.k_grasp, self.k_release))
            comp = self.pipeline.compensator
            k = self.k
            while k < k_end:
                packed = None
                if ff is not None and first_values is None and k not in events and comp.started:
                    packed = robust_quiet.pack(ff, k, self.k_grasp, self.k_release)
                if k in events or not comp.started or first_values is not None or (ff is not None and packed is None):
                    # Python steps: this one, and while the feed-forward decides (until it is quiet again)
                    values = self._advance_python(k_end if ff is not None else k + 1, payload_mass_kg, ffs,
                                                  shared=shared, first_values=first_values, until=quiet)
                    first_values = None
                    if values is not None:
                        return values
                    k = self.k
                else:
                    k, values = compiled_loop.fly_stretch(self, k, min([e for e in events if e > k] + [k_end]), ff,
                                                          packed, shared)
                    self.k = k
                    if values is not None:
                        return values
            return None
        return self._advance_python(k_end, payload_mass_kg, ffs, shared=shared, first_values=first_values)

    def _advance_python(self, k_end: int, payload_mass_kg: float | None, ffs: Sequence[object], *, shared: bool,
                        first_values: Sequence[float] | None = None,
                        until: Callable[[int], bool] | None = None) -> list[float] | None:
        """:meth:`advance`, step by step in Python; after the first step, stops before a step at
        which ``until(k)`` holds (with the compensator started)."""
        from sitl_stub import dynamics as dyn

        from lab.compiled_loop import sequence_feedforward

        sim, ts, sequences = self.sim, self.ts, bool(self.ff_g.size or self.ff_r.size)
        ff_g, ff_r, lead = self.ff_g, self.ff_r, self.lead
        k_grasp, k_release, k_delay, links = self.k_grasp, self.k_release, self.k_delay, self.links
        takeoff_s, start, delta, yaw_rad, still = self.takeoff_s, self.start, self.delta, self.yaw_rad, self.still
        ref_pos, ref_vel, xs = self.ref_pos, self.ref_vel, self.xs
        observers = [o for o in (getattr(ff, "observe", None) for ff in ffs) if o is not None]
        values = first_values
        x_live = sim.state_view
        step_floats = self.pipeline.step_floats
        measure = sim.measure_array
        set_target = sim.set_attitude_target
        fly_period = sim.fly_period
        rec = self.rec
        res = self.res
        # The estimate at the next step: flying a period returns it; measuring again at the same
        # time (a flight resumed, or copied, between two steps) draws nothing and gives the same.
        est = measure().tolist() if links is None else None
        k_first = self.k
        comp = self.pipeline.compensator
        for k in range(self.k, k_end):
            if until is not None and k > k_first and comp.started and until(k):
                k_end = k
                break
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
            d_f = sequence_feedforward(k, k_grasp, k_release, lead, ff_g, ff_r) if sequences else 0.0
            if ffs:
                if values is None:
                    g = k - k_grasp if k_grasp >= 0 else None  # negative before the grasp, as in flight
                    r = k - k_release if 0 <= k_release <= k else None
                    values = [ff.value(g, r) for ff in ffs]
                if shared:
                    if any(v != 0.0 for v in values):
                        self.k, self.res = k, res
                        return values
                else:
                    for v in values:
                        d_f += v
                values = None
            # The estimate as floats (layout sitl_stub.sensors.E_*), what VehicleSample.from_estimate carries.
            xs[k] = x_live
            if links is None:
                pn, pe, pd, vn, ve, vd, an, ae, ad, qw, qx, qy, qz = est[:13]
                t_sim = sim.time_s
                res = step_floats(t_sim, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, (an, ae, ad), ref, d_f)
                for observe in observers:
                    observe(t_sim, res)
            else:
                down, up = links
                down.send(k, (sim.time_s, *measure().tolist()[:13]))
                for t_sim, pn, pe, pd, vn, ve, vd, an, ae, ad, qw, qx, qy, qz in down.receive(k):
                    res = step_floats(t_sim, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, (an, ae, ad), ref, d_f)
                    if res.valid:
                        up.send(k, res)
                    for observe in observers:
                        observe(t_sim, res)
                for applied in up.receive(k):
                    set_target(applied.q_ned_frd, applied.thrust_norm)
                pd = -x_live[dyn.POS_D]  # no sample this step: the row records the truth's height
            if res is None:
                rec[k] = (t, -pd, _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, -sim.payload_force_n, 0.0)
            else:
                rec[k] = (t, -pd, res.u_bar_n, res.d_hat_n, res.d_f_n, res.u1_n, res.u_applied_n, res.thrust_norm,
                          -sim.payload_force_n, 1.0 if res.valid else 0.0)
            if links is None:  # this step's setpoint (if any), the period flown, the next estimate
                est = (fly_period(res.q_ned_frd, res.thrust_norm, ts) if res.valid
                       else fly_period(None, None, ts)).tolist()
            else:
                sim.step(ts)
        self.k, self.res = max(self.k, k_end), res
        return None

    def result(self) -> OfflineResult:
        """The recorded signals (call once the flight is flown to its end)."""
        from sitl_stub import dynamics as dyn

        xs, ref_pos = self.xs, self.ref_pos
        rec = self.rec
        out = {name: rec[:, j].copy() for j, name in enumerate(("t", "zm", "ub", "dh", "df", "u1", "ua", "th", "box"))}
        valid = rec[:, 9] != 0.0

        pos = np.column_stack([xs[:, dyn.POS_E], xs[:, dyn.POS_N], -xs[:, dyn.POS_D]])  # NED -> ENU (frames.ned_to_enu)
        vel = np.column_stack([xs[:, dyn.VEL_E], xs[:, dyn.VEL_N], -xs[:, dyn.VEL_D]])

        return OfflineResult(
            t_s=out["t"],
            ref_pos_m=ref_pos,
            ref_vel_m_s=self.ref_vel,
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
            k_grasp=self.k_grasp,
            k_release=self.k_release,
            crashed=self.sim.crashed,
        )
