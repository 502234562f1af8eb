"""The in-process flight's steps in one compiled loop (numba), for the stretches that need no Python.

:class:`lab.inprocess._Flight` flies a stretch of control steps here when nothing in it asks for
Python: no link model, no feed-forward object (only the feed-forward sequences), no take-off
profile, a ``cdob`` pipeline whose compensator has started, no link alignment and a control
period of whole physics steps. Each step is exactly the Python loop's step, value for value:

1. the estimate in hand goes through :func:`companion.control.step_kernel.cdob_sample_kernel`
   (the checks, the screen, the position loop, the DOB, the thrust and the setpoint, as
   ``ControlPipeline.step_floats`` runs them) and the pipeline's bookkeeping of what was sent;
2. the row of recorded signals and the raw state are written;
3. the period is flown as ``Simulator.fly_period`` flies it: the setpoint checked and held, the
   physics (``sitl_stub.sim._run``), the estimate with the noise drawn from the simulator's own
   generator (numba draws the same numbers from it and advances its state).

The loop stops early when the DOB step leaves work to Python (its flags: the alignment on
switching in, the restart after a long gap) or when something is wrong (a setpoint the simulator
refuses, a non-finite DOB input): the caller finishes or reports that and flies on.
:func:`fly_stretch` does the set-up and the synchronisation of the Python objects around it.
"""

from __future__ import annotations

import math

import numpy as np

from companion.control import robust_quiet as rq_
from companion.control import step_kernel as sk
from mavkit.jit import kernel
from sitl_stub import pickup as pk
from sitl_stub.attitude import SP_PITCH, SP_ROLL, SP_THRUST, SP_YAW, quat_to_euler_kernel
from sitl_stub.sensors import E_ACC, E_POS, E_Q, E_VEL, NOISE_ADVANCE, NOISE_OFF, estimate_kernel
from sitl_stub.sim import _kinematics, _run

__all__ = ["eligible", "fly_stretch", "sequence_feedforward"]

# The pipeline's bookkeeping in the loop (pv): what was sent, the lift-off assist, dropped samples.
PV_THRUST, PV_TILT, PV_U_APPLIED, PV_LIFTOFF, PV_DROPPED_RUN, PV_QW, PV_QX, PV_QY, PV_QZ, PV_THRUST_SP, N_PV = range(11)
# Sample counts (SampleStats fields) accumulated in the loop.
CNT_ACCEPTED, CNT_DUPLICATE, CNT_REORDERED, CNT_TIME_JUMP, CNT_IMPLAUSIBLE, CNT_RESYNCS, N_CNT = range(7)
_COUNT_OF = {sk.DROPPED_DUPLICATE: CNT_DUPLICATE, sk.DROPPED_REORDERED: CNT_REORDERED,
             sk.DROPPED_TIME_JUMP: CNT_TIME_JUMP, sk.DROPPED_IMPLAUSIBLE: CNT_IMPLAUSIBLE}
_CNT_NAMES = ("accepted", "duplicate", "reordered", "time_jump", "implausible", "resyncs")
# Why the loop stopped: the stretch flown; after a step with the DOB's flags; a bad setpoint or
# DOB input; before a step outside the robust feed-forward's packed phase; before a step at which
# its value is not zero (flying a common start); after a step its own observe must see.
DONE, FLAGS, BAD_SETPOINT, BAD_INPUT, OUT_OF_PHASE, VALUE, OBSERVE = range(7)


def sequence_feedforward(k, k_grasp, k_release, lead, ff_g, ff_r):
    """``d_f`` (N) of the feed-forward sequences at control step ``k`` (``lab.inprocess``'s module
    docstring: element ``i`` of each is added ``lead`` steps before its event, -1 for none)."""
    d_f = 0.0
    if k_grasp >= 0 and ff_g.shape[0]:
        i = k - k_grasp + lead
        if 0 <= i < ff_g.shape[0]:
            d_f += ff_g[i]
    if k_release >= 0 and ff_r.shape[0]:
        i = k - k_release + lead
        if 0 <= i < ff_r.shape[0]:
            d_f += ff_r[i]
    return d_f


#: :func:`sequence_feedforward` compiled for the loop.
_sequence_feedforward_kernel = kernel(sequence_feedforward)


@kernel
def _loop(k0, k1, ts, p, st, r, o, pv, cnt, hover, c, aq, bq, cq, ad, bd, cd, dd, xq, xd, work, dob_out, weight_n,
          lo, hi, input_code, ts_core, max_ticks, ff_g, ff_r, k_grasp, k_release, lead, x, ticks, n_phys, dt_phys, pp,
          gains, sp, armed, pay, box, wind, flags, acc, f_cmd, work5, kin, pos, vel, est, max_total_thrust_n,
          noise_on, noise, rng, coef_a, coef_b, coef_of, xs, rec, hist, rq, ideal, corr, flown, cal, rel, res_buf,
          load, d_hist, d_tpl, d_energy, shared):  # pragma: no cover - compiled
    """Steps ``k0 .. k1 - 1`` (see the module docstring). Returns ``(next step, ticks, why, DOB flags)``."""
    nan = math.nan
    robust = rq.shape[0] > 0
    w15 = np.empty(15)  # a period's normal draws (one at a time: no array made per period)
    has_g = k_grasp >= 0
    for k in range(k0, k1):
        t = k * ts
        d_f = _sequence_feedforward_kernel(k, k_grasp, k_release, lead, ff_g, ff_r)
        g_k = k - k_grasp  # the feed-forward's steps since the grasp and the release commands (-1: none)
        r_k = k - k_release if 0 <= k_release <= k else -1
        if robust:
            if not rq_.in_phase(rq, has_g, g_k, r_k):
                return k, ticks, OUT_OF_PHASE, 0
            v = rq_.quiet_value(rq, ideal, corr, flown, has_g, g_k, r_k)
            if shared:
                if v != 0.0:
                    rq[rq_.Q_PEND_VALUE] = v
                    return k, ticks, VALUE, 0
            else:
                d_f += v
        for j in range(x.shape[0]):
            xs[k, j] = x[j]
        t_sim = ticks * dt_phys
        pd = est[E_POS + 2]
        ad_ = est[E_ACC + 2]
        az_up = -ad_ if math.isfinite(ad_) else nan
        code = sk.cdob_sample_kernel(p, st, r, o, t_sim, est[E_POS], est[E_POS + 1], pd, est[E_VEL], est[E_VEL + 1],
                                     est[E_VEL + 2], est[E_Q], est[E_Q + 1], est[E_Q + 2], est[E_Q + 3], True, True,
                                     az_up, pv[PV_LIFTOFF], d_f, pv[PV_U_APPLIED], hover, c, aq, bq, cq, ad, bd, cd,
                                     dd, xq, xd, work, dob_out, weight_n, lo, hi, input_code, ts_core, max_ticks)
        dob_flags = code >> sk.FLAG_SHIFT
        code &= (1 << sk.FLAG_SHIFT) - 1
        box_n = pk.box_force_kernel(t_sim, pay, box)
        rec[k, 0] = t
        rec[k, 1] = -pd
        rec[k, 8] = -box_n
        valid = code < sk.FIRST_REFUSED
        if not valid:
            if code >= sk.FIRST_DROPPED:
                cnt[CNT_DUPLICATE + code - sk.DROPPED_DUPLICATE] += 1
                pv[PV_DROPPED_RUN] += 1
            for j in range(2, 8):
                rec[k, j] = nan
            rec[k, 9] = 0.0
        else:
            if dob_flags & 4:  # compensators._BAD_INPUT: nothing of this step is kept
                return k, ticks, BAD_INPUT, dob_flags
            pv[PV_DROPPED_RUN] = 0.0
            cnt[CNT_ACCEPTED] += 1
            if code == sk.OK_RESYNC:
                cnt[CNT_RESYNCS] += 1
            thrust32 = o[sk.O_THRUST32]
            tilt = o[sk.O_TILT_FACTOR]
            u_applied = o[sk.O_U_APPLIED]
            pv[PV_THRUST] = thrust32
            pv[PV_TILT] = tilt
            pv[PV_U_APPLIED] = u_applied
            pv[PV_LIFTOFF] = o[sk.O_ASSIST]
            hist[k, 0] = t_sim
            hist[k, 1] = u_applied
            hist[k, 2] = thrust32 * tilt
            st[sk.S_LAST_T] = t_sim
            st[sk.S_LAST_Z] = -o[sk.O_SAMPLE + 2]
            st[sk.S_LAST_VZ] = -o[sk.O_SAMPLE + 5]
            st[sk.S_STARTED] = 1.0
            rec[k, 2] = o[sk.O_U_BAR]
            rec[k, 3] = o[sk.O_CORRECTION]
            rec[k, 4] = d_f
            rec[k, 5] = o[sk.O_U1]
            rec[k, 6] = u_applied
            rec[k, 7] = thrust32
            rec[k, 9] = 1.0
            # The setpoint, as Simulator.set_attitude_target checks and holds it.
            w, qx, qy, qz = o[sk.O_SW], o[sk.O_SX], o[sk.O_SY], o[sk.O_SZ]
            norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
            if not (math.isfinite(w + qx + qy + qz) and abs(norm - 1.0) <= 0.01
                    and math.isfinite(thrust32) and 0.0 <= thrust32 <= 1.0):
                return k, ticks, BAD_SETPOINT, dob_flags
            w, qx, qy, qz = w / norm, qx / norm, qy / norm, qz / norm
            roll, pitch, yaw = quat_to_euler_kernel(w, qx, qy, qz)
            sp[SP_ROLL] = roll
            sp[SP_PITCH] = pitch
            sp[SP_YAW] = yaw
            sp[SP_THRUST] = thrust32 * max_total_thrust_n
            pv[PV_QW] = w
            pv[PV_QX] = qx
            pv[PV_QY] = qy
            pv[PV_QZ] = qz
            pv[PV_THRUST_SP] = thrust32
        observed = False  # a step the robust feed-forward's own observe must see (after the period)
        if robust:
            rq[rq_.Q_LAST_T] = t_sim
            if valid:
                vz_up = -o[sk.O_SAMPLE + 5]
                active = o[sk.O_ACTIVE] != 0.0
                if not rq_.quiet_observe(rq, g_k, r_k, t_sim, vz_up, o[sk.O_U_APPLIED], active, cal, rel, res_buf,
                                         load, d_hist, d_tpl, d_energy):
                    observed = True
                    rq[rq_.Q_PEND_T], rq[rq_.Q_PEND_VZ], rq[rq_.Q_PEND_UA] = t_sim, vz_up, o[sk.O_U_APPLIED]
                    rq[rq_.Q_PEND_ACTIVE] = 1.0 if active else 0.0
        # The period: physics, then the estimate at its end.
        _run(x, n_phys, ticks, dt_phys, pp, gains, sp, armed, pay, box, wind, flags, acc, f_cmd, work5)
        ticks += n_phys
        _kinematics(x, kin)
        if noise_on:
            row = coef_of[k - k0]  # the row of this period's interval in the coefficient tables
            for j in range(15):  # the generator's next 15 normals, as standard_normal(15) draws them
                w15[j] = rng.standard_normal()
            estimate_kernel(NOISE_ADVANCE, noise, coef_a[row], coef_b[row], w15, kin, pos,
                            vel, acc, est)
        else:
            estimate_kernel(NOISE_OFF, noise, coef_a[0], coef_b[0], coef_a[0], kin, pos, vel, acc, est)
        if observed:
            return k + 1, ticks, OBSERVE, dob_flags if valid else 0
        if valid and dob_flags:
            return k + 1, ticks, FLAGS, dob_flags
    return k1, ticks, DONE, 0


#: The robust feed-forward's arrays of a stretch without one (empty: the loop skips that part).
_NO_FF = (np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((3, 0)), np.zeros(0), np.zeros(0), np.zeros(0),
          np.zeros((3, 0)), np.zeros((3, 1, 1)), np.zeros((3, 1, 1)))


def eligible(flight: object) -> bool:
    """Whether ``flight`` (a ``lab.inprocess._Flight``) can fly its stretches here, apart from the
    per-stretch conditions (no feed-forward objects, the compensator started) the caller checks."""
    f = flight
    pipe, sim = f.pipeline, f.sim  # type: ignore[attr-defined]
    if f.links is not None or f.takeoff_s is not None or not pipe._fused:  # type: ignore[attr-defined]
        return False
    if pipe._align_s >= 0.5 * pipe.config.sample_time_s:
        return False
    ratio = f.ts / sim.dt_s  # type: ignore[attr-defined]
    return abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1 and sim._remainder_steps == 0.0


@kernel
def _intervals(ticks0, m, n_phys, dt_s, last_time_s):  # pragma: no cover - compiled
    """The intervals (s) between the estimates of the next ``m`` periods, the first from
    ``last_time_s``, as ``EstimatorNoise.plan`` takes them from the sample times (``(ticks0 +
    i * n_phys) * dt_s``, i = 1 .. m); returns ``(intervals, index of each in distinct, distinct)``,
    the distinct values in the order they first appear (a handful: float rounding of the times)."""
    dts = np.empty(m)
    which = np.empty(m, np.int64)
    distinct = np.empty(m)
    n_distinct = 0
    prev = last_time_s
    for i in range(m):
        t = (ticks0 + (i + 1) * n_phys) * dt_s
        dt = t - prev
        prev = t
        dts[i] = dt
        j = 0
        while j < n_distinct and distinct[j] != dt:
            j += 1
        if j == n_distinct:
            distinct[j] = dt
            n_distinct += 1
        which[i] = j
    return dts, which, distinct[:n_distinct].copy()


def fly_stretch(flight: object, k0: int, k1: int, ff: object = None, packed: np.ndarray | None = None,
                shared: bool = False) -> tuple[int, list[float] | None]:
    """Fly steps ``k0 .. k1 - 1`` of ``flight`` in the compiled loop (see the module docstring).

    ``ff`` is a robust feed-forward (``RobustFeedforward``) quiet at ``k0``, ``packed`` its state
    there (:func:`companion.control.robust_quiet.pack`); flying a common start (``shared``), the
    stretch stops before a step at which its value is not zero. Returns the step it stopped
    before (``k1``, or earlier: after a DOB step's flags or a step the feed-forward had to
    observe itself, before a step out of its quiet phase) and, if it stopped for the
    feed-forward's value, that value (as ``[value]``, else None).

    Raises
    ------
    ValueError
        As the Python loop would: a setpoint the simulator refuses, a non-finite DOB input.
    """
    f = flight
    pipe, sim = f.pipeline, f.sim  # type: ignore[attr-defined]
    comp = pipe.compensator
    noise = sim._noise
    n_phys = int(round(f.ts / sim.dt_s))  # type: ignore[attr-defined]
    if f.still is not pipe._ref_of:  # type: ignore[attr-defined]
        sk.pack_reference(f.still, pipe._ref)  # type: ignore[attr-defined]
        pipe._ref_of = f.still  # type: ignore[attr-defined]
    # The noise coefficients each period's sample will use (EstimatorNoise.plan's, period by period:
    # the same float intervals): a table row per distinct interval, computed once, and each
    # period's row in it.
    m = k1 - k0
    noise_on = noise._enabled and noise._last_time_s is not None
    if noise._enabled and not noise_on:
        raise RuntimeError("the estimate must be taken once before a compiled stretch")
    if noise_on:
        dts, coef_of, uniq = _intervals(sim._ticks, m, n_phys, sim.dt_s, noise._last_time_s)
        table = [noise.coefficients(dt) for dt in uniq.tolist()]
        coef_a = np.array([a for a, _ in table])
        coef_b = np.array([b for _, b in table])
    else:
        dts = np.zeros(m)
        coef_a = coef_b = np.zeros((1, 15))
        coef_of = np.zeros(m, np.int64)
    pv = np.zeros(N_PV)
    pv[PV_THRUST], pv[PV_TILT], pv[PV_U_APPLIED] = pipe._prev_thrust_norm, pipe._prev_tilt_factor, pipe._prev_u_applied_n
    pv[PV_LIFTOFF], pv[PV_DROPPED_RUN] = pipe.liftoff.force_n, pipe._dropped_run
    (pv[PV_QW], pv[PV_QX], pv[PV_QY], pv[PV_QZ]), pv[PV_THRUST_SP] = sim._q_sp, sim._thrust_norm_sp
    cnt = np.zeros(N_CNT, dtype=np.int64)
    rec = f.rec  # type: ignore[attr-defined] - the flight's rows: the loop writes steps k0 .. k - 1
    hist = np.empty((k1, 3))
    ticks0 = sim._ticks
    if ff is None:
        rq, ideal, corr, flown, cal, rel, res_buf, load, d_hist, d_tpl, d_energy = _NO_FF
    else:
        rq, ideal, corr, flown = packed, ff._ideal_arr, ff._corr, ff._flown  # type: ignore[attr-defined]
        load = ff._load_arr  # type: ignore[attr-defined]
        cal, rel, res_buf, d_hist, d_tpl, d_energy = rq_.buffers(ff, m)  # type: ignore[arg-type]
    k, ticks, why, dob_flags = _loop(
        k0, k1, f.ts, pipe._params, pipe._screen_state, pipe._ref, pipe._out, pv, cnt, comp.hover_thrust_norm,
        *comp.kernel_args(), f.ff_g, f.ff_r, f.k_grasp, f.k_release, f.lead, sim._x, ticks0, n_phys, sim.dt_s, sim._pp,
        sim._gains, sim._sp, sim._armed, sim._pay, sim._box, sim._wind, sim._flags, sim._acc, sim._f_cmd, sim._work,
        sim._kin, sim._pos_view, sim._vel_view, sim._est, sim._max_total_thrust_n, noise_on, noise.state, noise._rng,
        coef_a, coef_b, coef_of, f.xs, rec, hist, rq, ideal, corr, flown, cal, rel, res_buf, load, d_hist, d_tpl,
        d_energy, shared)
    # The Python objects as the Python loop would have left them after step k - 1.
    done = k - k0
    sim._ticks = ticks
    sim._q_sp = (float(pv[PV_QW]), float(pv[PV_QX]), float(pv[PV_QY]), float(pv[PV_QZ]))
    sim._thrust_norm_sp = float(pv[PV_THRUST_SP])
    if noise_on and done:  # the noise process as plan() leaves it after the last period flown
        noise._last_time_s = (ticks0 + done * n_phys) * sim.dt_s
        noise.coefficients(float(dts[done - 1]))
    pipe._prev_thrust_norm, pipe._prev_tilt_factor = float(pv[PV_THRUST]), float(pv[PV_TILT])
    pipe._prev_u_applied_n = float(pv[PV_U_APPLIED])
    pipe.liftoff.force_n = float(pv[PV_LIFTOFF])
    pipe._dropped_run = int(pv[PV_DROPPED_RUN])
    stats = pipe.sample_stats
    for name, v in zip(_CNT_NAMES, cnt.tolist()):
        if v:
            setattr(stats, name, getattr(stats, name) + v)
    valid_rows = rec[k0:k, 9] != 0.0
    if valid_rows.any():
        rows_hist = hist[k0:k][valid_rows]
        pipe._u_history.extend(map(tuple, rows_hist[-pipe._u_history.maxlen:].tolist()))
    if ff is not None:
        rq_.absorb(ff, rq, cal, rel, res_buf, d_hist, stepped=k > k0 or why == VALUE)  # type: ignore[arg-type]
    if why in (FLAGS, OBSERVE) and dob_flags:
        comp.end(int(dob_flags), float(pipe._screen_state[sk.S_LAST_VZ]))
    elif why == BAD_INPUT:
        comp.end(int(dob_flags), math.nan)  # raises, as the Python step does
    elif why == BAD_SETPOINT:
        raise ValueError(f"the pipeline produced a setpoint the simulator refuses at step {k}")
    if why == OBSERVE:  # the step the feed-forward decides on: its own observe, as the Python loop calls it
        ff.observe(*rq_.pending(rq))  # type: ignore[union-attr]
    if why == VALUE:
        return k, [float(rq[rq_.Q_PEND_VALUE])]
    return k, None
