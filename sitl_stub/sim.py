"""The stub's simulator: rigid body + attitude loop + motors + gripper + estimator noise, no I/O.

``Simulator(params, seed)`` is the API of ``docs/interfaces.md``. Inputs are held between
calls (an attitude setpoint, armed state, gripper); :meth:`Simulator.step` advances simulated
time in fixed physics steps (1 kHz by default), running the attitude loop, mixer, motor lag,
RK4 and ground contact for all of them inside one compiled call. Time is kept as an integer
count of physics steps, so it never drifts; a ``step`` whose duration is not a multiple of the
physics step carries the remainder to the next call.

Determinism: the physics is plain float64 arithmetic and the estimator noise comes from a
generator seeded with ``seed``; the same seed and the same call sequence give bit-identical
results. The noise sequence restarts from the seed at each arming (:meth:`Simulator.set_armed`).

Compiled kernels are cached on disk by numba (``cache=True``): a cold start compiles for about
4 s, a warm one loads in well under a second. Numba does not notice edits to kernels in other
modules that a cached kernel calls: after changing ``dynamics``, ``attitude``, ``payload`` or
``sensors``, delete ``sitl_stub/__pycache__/*.nbi`` (the test
``test_compiled_loop_equals_its_parts_run_one_by_one`` fails on a stale cache).
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass

import numpy as np

from mavkit.jit import kernel
from sitl_stub import dynamics as dyn
from sitl_stub.attitude import (
    N_SETPOINT,
    SP_PITCH,
    SP_ROLL,
    SP_THRUST,
    SP_YAW,
    control,
    euler_to_quat,
    euler_to_quat_kernel,
    pack_gains,
    _quat_to_euler_math,
    quat_to_euler_kernel,
)
from sitl_stub.params import StubParams
from sitl_stub import payload as pl
from sitl_stub import pickup as pk
from sitl_stub.payload import Gripper
from sitl_stub.sensors import (E_ACC, E_EULER, E_OMEGA, E_POS, E_Q, E_VEL, K_EULER, K_OMEGA, K_Q, N_EST, N_KIN,
                               EstimateSample, EstimatorNoise, estimate_kernel)

__all__ = ["Simulator", "TruthState", "EstimateSample", "run_bare_benchmark"]

from sitl_stub.wind import gust_force_kernel, pack_wind


@dataclass(frozen=True)
class TruthState:
    """The true state of the simulated vehicle (NED world, FRD body).

    Attributes
    ----------
    time_s : float
        Simulated time since boot, s.
    pos_ned_m, vel_ned_m_s, accel_ned_m_s2 : numpy.ndarray, shape (3,)
        Position, velocity and kinematic acceleration (mean over the last physics step, zero
        while resting on the floor) in NED.
    q_ned_frd : numpy.ndarray, shape (4,)
        Attitude quaternion (w, x, y, z), w >= 0.
    euler_rad : numpy.ndarray, shape (3,)
        Roll, pitch, yaw (Z-Y-X), rad; yaw wrapped to [-pi, pi).
    euler_rates_rad_s : numpy.ndarray, shape (3,)
        Their time derivatives, rad/s.
    omega_frd_rad_s : numpy.ndarray, shape (3,)
        Body rates p, q, r, rad/s.
    rotor_thrust_n : numpy.ndarray, shape (4,)
        Thrust of rotors 1..4 (front, left, back, right), N.
    on_ground, crashed, armed, payload_attached : bool
        Resting on the floor; crashed (sticky); motors armed; gripper closed on a box.
    payload_force_n : float
        Current box force along NED +z, N.
    """

    time_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    accel_ned_m_s2: np.ndarray
    q_ned_frd: np.ndarray
    euler_rad: np.ndarray
    euler_rates_rad_s: np.ndarray
    omega_frd_rad_s: np.ndarray
    rotor_thrust_n: np.ndarray
    on_ground: bool
    crashed: bool
    armed: bool
    payload_attached: bool
    payload_force_n: float


@kernel
def _run(x, n_steps, tick0, dt, pp, gains, sp, armed, pay, box, wind, flags, acc, f_cmd, work):
    """``n_steps`` physics steps in place; ``flags`` = [on_ground, crashed], ``acc`` = last accel.

    The box force comes from the ramp shapes (``pay``), the strap or the pickup world's link (both
    from the ``box`` state, advanced here); the gust force (``wind``) adds to it.
    """
    pickup = pay[pk.PK_SCENARIO] != 0.0
    strap = pay[pl.PL_SHAPE] == float(pl.SHAPE_STRAP)
    on_ground = flags[0] != 0
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    tmp = work[4]
    for i in range(n_steps):
        t_mid = (tick0 + i + 0.5) * dt
        if pickup:
            f_ext = pk.pickup_step(t_mid, dt, x, pp[dyn.P_G], pay, box)
            extra_mass = 0.0
        elif strap:
            f_ext = pl.strap_step(t_mid, dt, x[dyn.POS_D], x[dyn.VEL_D], pp[dyn.P_G], pay, box)
            extra_mass = 0.0
        else:
            f_ext, extra_mass = pl.ramp_load(t_mid, pay)
        f_ext += gust_force_kernel(t_mid, wind)
        control(x, sp, gains, pp, armed, f_cmd)
        if on_ground and dyn.lifts_off(x, f_ext, pp):
            on_ground = False
        was_on_ground = on_ground
        yaw0 = x[dyn.YAW]
        vn0 = x[dyn.VEL_N]
        ve0 = x[dyn.VEL_E]
        vd0 = x[dyn.VEL_D]
        dyn.rk4_step(x, f_cmd, f_ext, extra_mass, pp, dt, k1, k2, k3, k4, tmp)
        on_ground, crashed_now = dyn.ground_contact(x, on_ground, pp)
        if was_on_ground:
            x[dyn.YAW] = yaw0
        if crashed_now:
            flags[1] = 1
        if on_ground:  # resting (the touchdown impulse is not reported)
            acc[0] = 0.0
            acc[1] = 0.0
            acc[2] = 0.0
        else:
            acc[0] = (x[dyn.VEL_N] - vn0) / dt
            acc[1] = (x[dyn.VEL_E] - ve0) / dt
            acc[2] = (x[dyn.VEL_D] - vd0) / dt
    flags[0] = 1 if on_ground else 0


@kernel
def _kinematics(x, out):
    """Euler angles (yaw wrapped), quaternion (w >= 0) and body rates of ``x`` (layout ``K_*``)."""
    roll = x[dyn.ROLL]
    pitch = x[dyn.PITCH]
    yaw = (x[dyn.YAW] + math.pi) % (2.0 * math.pi) - math.pi
    out[K_EULER] = roll
    out[K_EULER + 1] = pitch
    out[K_EULER + 2] = yaw
    w, qx, qy, qz = euler_to_quat_kernel(roll, pitch, yaw)
    if w < 0.0:
        w, qx, qy, qz = -w, -qx, -qy, -qz
    out[K_Q] = w
    out[K_Q + 1] = qx
    out[K_Q + 2] = qy
    out[K_Q + 3] = qz
    p, q, r = dyn.body_rates_kernel(roll, pitch, x[dyn.ROLL_RATE], x[dyn.PITCH_RATE], x[dyn.YAW_RATE])
    out[K_OMEGA] = p
    out[K_OMEGA + 1] = q
    out[K_OMEGA + 2] = r


@kernel
def _period(x, n_steps, tick0, dt, pp, gains, sp, armed, pay, box, wind, flags, acc, f_cmd, work, new_target,
            qw, qx, qy, qz, thrust_n, kin, pos, vel, kind, noise, a, b, w, est):
    """One control period in one call: the new attitude setpoint (if ``new_target``), ``n_steps``
    physics steps (:func:`_run`) and the estimate at the period's end (:func:`_kinematics`, then
    ``sensors.estimate_kernel`` with the noise step ``kind, a, b, w`` already drawn)."""
    if new_target:
        roll, pitch, yaw = quat_to_euler_kernel(qw, qx, qy, qz)
        sp[SP_ROLL] = roll
        sp[SP_PITCH] = pitch
        sp[SP_YAW] = yaw
        sp[SP_THRUST] = thrust_n
    if n_steps > 0:
        _run(x, n_steps, tick0, dt, pp, gains, sp, armed, pay, box, wind, flags, acc, f_cmd, work)
    _kinematics(x, kin)
    estimate_kernel(kind, noise, a, b, w, kin, pos, vel, acc, est)


class Simulator:
    """The simulated vehicle (see the module docstring and ``docs/interfaces.md``).

    Parameters
    ----------
    params : StubParams
        Airframe, gains, payload, sensors and physics rate (``None``: the defaults).
    seed : int
        Seed of the estimator noise.

    Notes
    -----
    Boots disarmed, resting on the floor at the origin, level, facing north, with the setpoint
    level at zero thrust.
    """

    def __init__(self, params: StubParams | None = None, seed: int = 0) -> None:
        if params is None:
            params = StubParams()
        if not isinstance(params, StubParams):
            raise TypeError(f"params must be a StubParams, got {type(params).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"seed must be an integer, got {seed!r}")
        self.params = params
        self._seed = int(seed)
        self._dt = params.sim.dt_s
        self._pp = dyn.pack_airframe(params.airframe)
        self._gains = pack_gains(params.attitude_gains)
        self._max_total_thrust_n = params.airframe.max_total_thrust_n
        self._x = np.zeros(dyn.N_STATE)
        self._sp = np.zeros(N_SETPOINT)
        self._q_sp = (1.0, 0.0, 0.0, 0.0)
        self._thrust_norm_sp = 0.0
        self._armed = False
        self._flags = np.array([1, 0], dtype=np.int64)
        self._acc = np.zeros(3)
        self._f_cmd = np.zeros(4)
        self._work = np.zeros((5, dyn.N_STATE))
        self._pay = np.zeros(pk.N_PAY_ALL)
        self._box = np.zeros(pk.N_BOX_ALL)
        self._pickup = params.scenario == "pickup"
        self._jaws_closed = False
        self._wind = pack_wind(params.wind, params.airframe)
        self._ticks = 0
        self._remainder_steps = 0.0
        pay = params.payload
        self._gripper = Gripper(pay.mass_kg, pay.transient_s, params.airframe.gravity_m_s2, shape=pay.shape,
                                onset_delay_s=pay.onset_delay_s, release_delay_s=pay.release_delay_s,
                                missed_grasp=pay.missed_grasp)
        self._noise = self._fresh_noise()
        self._kin = np.empty(N_KIN)
        self._est = np.empty(N_EST)
        self._pos_view = self._x[dyn.POS_N:dyn.POS_D + 1:2]
        self._vel_view = self._x[dyn.VEL_N:dyn.VEL_D + 1:2]
        self._sync_payload()
        if self._pickup:
            pk.pack_pickup(params.pickup, params.payload.mass_kg, self._pay)
            pk.rest_box(self._pay, self._box, params.airframe.gravity_m_s2)

    def __deepcopy__(self, memo: dict) -> "Simulator":
        """An independent simulator in the same state (the noise sequence included).

        A plain deep copy would leave the position and velocity views pointing at the original's
        state: they are re-made on the copy's.
        """
        new = object.__new__(type(self))
        memo[id(self)] = new
        for name, value in self.__dict__.items():
            if name not in ("_pos_view", "_vel_view"):
                setattr(new, name, copy.deepcopy(value, memo))
        new._pos_view = new._x[dyn.POS_N:dyn.POS_D + 1:2]
        new._vel_view = new._x[dyn.VEL_N:dyn.VEL_D + 1:2]
        return new

    # ----------------------------------------------------------------- inputs
    @property
    def time_s(self) -> float:
        """Simulated time since boot, s (an exact multiple of the physics step)."""
        return self._ticks * self._dt

    @property
    def dt_s(self) -> float:
        """Physics step, s."""
        return self._dt

    @property
    def armed(self) -> bool:
        """Whether the motors are armed."""
        return self._armed

    def _fresh_noise(self) -> EstimatorNoise:
        """The estimator-noise process at the start of its seeded sequence."""
        return EstimatorNoise(self.params.sensors, self._seed)

    def set_armed(self, armed: bool) -> None:
        """Arm or disarm the motors (disarmed: the rotors spin down to zero with the motor lag).

        Arming restarts the estimator-noise sequence from the seed: two flights with the same seed
        see the same noise from their arming on, however long the client took to connect and arm
        (over real time that varies by whole heartbeat periods). Paired real-time runs (a box
        flight against its no-box flight) then differ by what differs, not by the noise.
        """
        armed = bool(armed)
        if armed and not self._armed:
            self._noise = self._fresh_noise()
        self._armed = armed

    def set_attitude_target(self, q_ned_frd, thrust_norm: float) -> None:
        """Hold an attitude setpoint and normalised thrust until the next call.

        Parameters
        ----------
        q_ned_frd : sequence of 4 float
            Quaternion (w, x, y, z) NED -> FRD; its norm must be within 1 % of 1 (it is
            normalised).
        thrust_norm : float
            In [0, 1]; ``thrust_n = thrust_norm * 4 * max_thrust_per_rotor_n``.

        Raises
        ------
        ValueError
            On a NaN, a non-unit quaternion or a thrust outside [0, 1]; the previous setpoint
            is kept.
        """
        q, thrust = self._checked_target(q_ned_frd, thrust_norm)
        roll, pitch, yaw = _quat_to_euler_math(*q)
        self._sp[SP_ROLL] = roll
        self._sp[SP_PITCH] = pitch
        self._sp[SP_YAW] = yaw
        self._sp[SP_THRUST] = thrust * self._max_total_thrust_n

    def _checked_target(self, q_ned_frd, thrust_norm: float) -> tuple[tuple[float, float, float, float], float]:
        """The setpoint normalised and held as :meth:`set_attitude_target` describes (its checks)."""
        try:
            w, qx, qy, qz = q_ned_frd
            w, qx, qy, qz = float(w), float(qx), float(qy), float(qz)
            thrust = float(thrust_norm)
        except (TypeError, ValueError):
            raise ValueError(f"bad attitude setpoint q={q_ned_frd!r} thrust={thrust_norm!r}; "
                             "the quaternion must be 4 finite numbers") from None
        if not math.isfinite(w + qx + qy + qz):
            raise ValueError(f"quaternion must be 4 finite numbers, got {q_ned_frd!r}")
        norm = math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
        if abs(norm - 1.0) > 0.01:
            raise ValueError(f"quaternion norm {norm:.4f} is not 1")
        if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            raise ValueError(f"thrust_norm must be in [0, 1], got {thrust_norm!r}")
        q = (w / norm, qx / norm, qy / norm, qz / norm)
        self._q_sp = q
        self._thrust_norm_sp = thrust
        return q, thrust

    @property
    def attitude_target(self) -> tuple[tuple[float, float, float, float], float]:
        """The held setpoint: (quaternion, thrust_norm)."""
        return self._q_sp, self._thrust_norm_sp

    def grab(self, payload_mass_kg: float | None = None) -> None:
        """Close the gripper on a box (default mass from ``params.payload``); its weight builds up
        over ``transient_s``.

        In the pickup scenario the jaws close ``pickup.close_time_s`` later on whatever is within
        reach; the mass, if given, is the resting box's (it must not have been lifted yet).

        Raises
        ------
        ValueError
            If the mass is negative or not finite (nothing changes).
        """
        if self._pickup:
            self._pickup_grab(payload_mass_kg)
            return
        self._gripper.grab(self.time_s, payload_mass_kg)
        self._sync_payload()

    def release(self) -> None:
        """Open the gripper; the load falls off over ``transient_s`` (pickup: the jaws open
        ``pickup.open_time_s`` later)."""
        if self._pickup:
            if self._jaws_closed:
                self._jaws_closed = False
                self._pay[pk.PK_T_OPEN] = self.time_s + self.params.pickup.open_time_s
            return
        self._gripper.release(self.time_s)
        self._sync_payload()

    def _pickup_grab(self, payload_mass_kg: float | None) -> None:
        if payload_mass_kg is not None:
            mass = float(payload_mass_kg)
            if not (math.isfinite(mass) and mass > 0.0):
                raise ValueError(f"payload_mass_kg must be a finite number > 0 in the pickup scenario, "
                                 f"got {payload_mass_kg!r}")
            if mass != self._pay[pk.PK_MASS] and math.isnan(self._box[pk.BX_LIFTOFF_T]) \
                    and self._box[pk.BX_LINK] == 0.0:
                self._pay[pk.PK_MASS] = mass  # the resting box is that heavy: settle it on its shelf
                pk.rest_box(self._pay, self._box, self.params.airframe.gravity_m_s2)
        if self._jaws_closed:
            return
        self._jaws_closed = True
        self._pay[pk.PK_T_CLOSE] = self.time_s + self.params.pickup.close_time_s
        self._pay[pk.PK_T_OPEN] = math.inf
        self._box[pk.BX_TRIED] = 0.0

    def _sync_payload(self) -> None:
        g = self._gripper
        p = self._pay
        pp = self.params.payload
        p[pl.PL_F0] = g.force_start_n
        p[pl.PL_F1] = g.force_target_n
        p[pl.PL_T_EVENT] = g.event_time_s
        p[pl.PL_TRANSIENT] = g.transient_s
        adds = pp.mass_adds_inertia
        p[pl.PL_M0] = g.mass_start_kg if adds else 0.0
        p[pl.PL_M1] = g.mass_target_kg if adds else 0.0
        p[pl.PL_SHAPE] = g.shape_code
        p[pl.PL_T_ATTACH] = g.attach_time_s
        p[pl.PL_T_DETACH] = g.detach_time_s
        p[pl.PL_BOX_MASS] = g.box_mass_kg
        p[pl.PL_K] = pp.strap_stiffness_n_m
        p[pl.PL_C] = pp.strap_damping_n_s_m
        p[pl.PL_L0] = pp.strap_length_m
        f0, f1, t_ev, m0, m1 = g.previous
        p[pl.PL_PF0], p[pl.PL_PF1], p[pl.PL_PT_EVENT] = f0, f1, t_ev
        p[pl.PL_PM0] = m0 if adds else 0.0
        p[pl.PL_PM1] = m1 if adds else 0.0

    def place(self, pos_ned_m=(0.0, 0.0, 0.0), vel_ned_m_s=(0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0)) -> None:
        """Put the vehicle at a state (for tests and scenarios); rotors at the current command.

        A position with ``z >= 0`` rests the vehicle on the floor. Rates are zero.

        Raises
        ------
        ValueError
            On non-finite values.
        """
        vals = [float(v) for v in (*pos_ned_m, *vel_ned_m_s, *euler_rad)]
        if len(vals) != 9 or not all(math.isfinite(v) for v in vals):
            raise ValueError("place() needs three finite values each for position, velocity and Euler angles")
        x = self._x
        x[:] = 0.0
        x[dyn.POS_N], x[dyn.POS_E], x[dyn.POS_D] = vals[0:3]
        x[dyn.VEL_N], x[dyn.VEL_E], x[dyn.VEL_D] = vals[3:6]
        x[dyn.ROLL], x[dyn.PITCH], x[dyn.YAW] = vals[6:9]
        on_ground = x[dyn.POS_D] >= 0.0
        if on_ground:
            dyn.ground_contact(x, True, self._pp)
        control(x, self._sp, self._gains, self._pp, self._armed, self._f_cmd)
        x[dyn.ROTOR0:] = self._f_cmd
        self._flags[0] = 1 if on_ground else 0
        self._acc[:] = 0.0

    # ------------------------------------------------------------------ stepping
    def step(self, duration_s: float) -> None:
        """Advance simulated time by ``duration_s`` in fixed physics steps.

        Raises
        ------
        ValueError
            If ``duration_s`` is negative or not finite (nothing happens).
        """
        n = self._physics_steps(duration_s)
        if n <= 0:
            return
        _run(self._x, n, self._ticks, self._dt, self._pp, self._gains, self._sp, self._armed,
             self._pay, self._box, self._wind, self._flags, self._acc, self._f_cmd, self._work)
        self._ticks += n

    def _physics_steps(self, duration_s: float) -> int:
        """Whole physics steps of a ``step(duration_s)`` (the remainder carried to the next call)."""
        duration_s = float(duration_s)
        if not (math.isfinite(duration_s) and duration_s >= 0.0):
            raise ValueError(f"duration_s must be a finite number >= 0, got {duration_s!r}")
        steps = duration_s / self._dt + self._remainder_steps
        nearest = round(steps)
        if abs(steps - nearest) < 1e-6:  # a whole number of steps up to rounding
            n, self._remainder_steps = int(nearest), 0.0
        else:
            n = int(math.floor(steps))
            self._remainder_steps = steps - n
        return n

    def fly_period(self, q_ned_frd, thrust_norm: float | None, duration_s: float) -> np.ndarray:
        """:meth:`set_attitude_target` (unless ``q_ned_frd`` is None: the setpoint held), :meth:`step`
        and :meth:`measure_array`, in one compiled call (the per-step path of in-process flights).

        The same arithmetic and draws as the three calls one after the other. Returns the
        simulator's estimate buffer (valid until the next call; copy it to keep it).

        Raises
        ------
        ValueError
            As :meth:`set_attitude_target` and :meth:`step` (nothing happens).
        """
        new_target = q_ned_frd is not None
        if new_target:
            q_old, thrust_old = self._q_sp, self._thrust_norm_sp
            (qw, qx, qy, qz), thrust = self._checked_target(q_ned_frd, thrust_norm)
        else:
            qw, qx, qy, qz, thrust = 1.0, 0.0, 0.0, 0.0, 0.0
        try:
            n = self._physics_steps(duration_s)
        except ValueError:
            if new_target:
                self._q_sp, self._thrust_norm_sp = q_old, thrust_old
            raise
        n = max(n, 0)
        kind, a, b, w = self._noise.plan((self._ticks + n) * self._dt)
        _period(self._x, n, self._ticks, self._dt, self._pp, self._gains, self._sp, self._armed, self._pay,
                self._box, self._wind, self._flags, self._acc, self._f_cmd, self._work, new_target,
                qw, qx, qy, qz, thrust * self._max_total_thrust_n, self._kin, self._pos_view, self._vel_view,
                kind, self._noise.state, a, b, w, self._est)
        self._ticks += n
        return self._est

    # ------------------------------------------------------------------ outputs
    @property
    def landed(self) -> bool:
        """Resting on the floor."""
        return bool(self._flags[0])

    @property
    def crashed(self) -> bool:
        """A touchdown faster than ``crash_speed_m_s`` happened (sticky)."""
        return bool(self._flags[1])

    @property
    def payload_attached(self) -> bool:
        """The gripper is closed on a box (pickup: the jaws were commanded closed)."""
        if self._pickup:
            return self._jaws_closed
        return self._gripper.attached

    @property
    def payload_force_n(self) -> float:
        """Current box force along NED +z (down), N (the strap's or the pickup link's tension over
        the last physics step)."""
        if self._pickup or self._gripper.is_strap:
            return float(self._box[pl.BX_T])
        return self._gripper.force_n(self.time_s)

    @property
    def scenario(self) -> str:
        """``paper`` or ``pickup`` (``params.scenario``)."""
        return self.params.scenario

    def pickup_truth(self) -> pk.PickupTruth | None:
        """The pickup world's truth now (box, link, support, lift-off, touchdown); None in the paper's."""
        return pk.truth_of(self._box) if self._pickup else None

    @property
    def gust_force_n(self) -> float:
        """Current gust force along NED +z (down), N."""
        return float(gust_force_kernel(self.time_s, self._wind))

    @property
    def box_state(self) -> tuple[bool, float, float]:
        """The strap's box: (hanging, NED z in m, NED vz in m/s); (False, nan, nan) otherwise."""
        b = self._box
        if b[pl.BX_ON] == 0.0 or self._pickup:
            return False, math.nan, math.nan
        return True, float(b[pl.BX_Z]), float(b[pl.BX_VZ])

    @property
    def state_view(self) -> np.ndarray:
        """The live raw state (read-only view; changes as the simulator steps)."""
        v = self._x.view()
        v.flags.writeable = False
        return v

    def state_vector(self) -> np.ndarray:
        """A copy of the raw 16-element state (layout in :mod:`sitl_stub.dynamics`)."""
        return self._x.copy()

    def truth(self) -> TruthState:
        """The true state now."""
        x = self._x
        kin = np.empty(N_KIN)
        _kinematics(x, kin)
        return TruthState(
            time_s=self.time_s,
            pos_ned_m=x[dyn.POS_N:dyn.POS_D + 1:2].copy(),
            vel_ned_m_s=x[dyn.VEL_N:dyn.VEL_D + 1:2].copy(),
            accel_ned_m_s2=self._acc.copy(),
            q_ned_frd=kin[K_Q:K_Q + 4],
            euler_rad=kin[K_EULER:K_EULER + 3],
            euler_rates_rad_s=x[dyn.ROLL_RATE:dyn.YAW_RATE + 1:2].copy(),
            omega_frd_rad_s=kin[K_OMEGA:K_OMEGA + 3],
            rotor_thrust_n=x[dyn.ROTOR0:].copy(),
            on_ground=self.landed,
            crashed=self.crashed,
            armed=self._armed,
            payload_attached=self.payload_attached,
            payload_force_n=self.payload_force_n,
        )

    def measure(self) -> EstimateSample:
        """The estimate PX4's EKF would publish now (truth plus the seeded noise model)."""
        out = self.measure_array().copy()
        return EstimateSample(self.time_s, out[E_POS:E_POS + 3], out[E_VEL:E_VEL + 3], out[E_ACC:E_ACC + 3],
                              out[E_Q:E_Q + 4], out[E_EULER:E_EULER + 3], out[E_OMEGA:E_OMEGA + 3])

    def measure_array(self) -> np.ndarray:
        """:meth:`measure` as one array (layout ``sitl_stub.sensors.E_*``, length ``N_EST``).

        The simulator's own buffer: valid until the next call (copy it to keep it). The same
        estimate as :meth:`measure`, without building the sample object (the per-step path of
        the in-process flights).
        """
        _kinematics(self._x, self._kin)
        return self._noise.sample_into(self._ticks * self._dt, self._kin, self._pos_view, self._vel_view, self._acc,
                                       self._est)


def run_bare_benchmark(duration_s: float = 20.0, params: StubParams | None = None, seed: int = 0) -> dict:
    """Real-time factor of the bare simulator on a closed hover with attitude steps.

    Lockstep-style loop at the default 100 Hz control period: each period reads
    :meth:`Simulator.measure`, computes a thrust from a PD altitude hold at 5 m and an
    attitude setpoint that steps roll, pitch and yaw every second, then calls
    :meth:`Simulator.step`. The compile warm-up is excluded.

    Returns
    -------
    dict
        ``rtf`` (simulated s / wall s), ``sim_s``, ``wall_s``, ``physics_steps``,
        ``control_steps``, ``final_alt_m`` and ``crashed``.
    """
    duration_s = float(duration_s)
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be a positive number, got {duration_s!r}")
    params = params or StubParams()
    warm = Simulator(params, seed)
    warm.set_armed(True)
    warm.set_attitude_target((1.0, 0.0, 0.0, 0.0), 0.5)
    warm.step(0.02)
    warm.measure()
    warm.truth()

    sim = Simulator(params, seed)
    period = params.lockstep_period_s
    n = int(round(duration_s / period))
    hover = params.airframe.hover_thrust_norm
    step_rad = math.radians(5.0)
    pattern = ((step_rad, 0.0, 0.0), (0.0, step_rad, 0.0), (-step_rad, 0.0, 0.5), (0.0, -step_rad, 0.0))
    sim.set_armed(True)
    sim.set_attitude_target((1.0, 0.0, 0.0, 0.0), hover)
    sim.place((0.0, 0.0, -5.0))
    per_phase = max(1, int(round(1.0 / period)))
    t0 = time.perf_counter()
    for k in range(n):
        est = sim.measure()
        alt_err = -5.0 - est.pos_ned_m[2]
        thrust = hover * (1.0 - 0.4 * alt_err + 0.3 * est.vel_ned_m_s[2])
        thrust = min(max(thrust, 0.0), 1.0)
        roll, pitch, yaw = pattern[(k // per_phase) % len(pattern)]
        sim.set_attitude_target(euler_to_quat(roll, pitch, yaw), thrust)
        sim.step(period)
    wall = time.perf_counter() - t0
    sim_s = n * period
    return {
        "rtf": sim_s / wall,
        "sim_s": sim_s,
        "wall_s": wall,
        "physics_steps": int(round(sim_s / sim.dt_s)),
        "control_steps": n,
        "final_alt_m": float(-sim.truth().pos_ned_m[2]),
        "crashed": sim.crashed,
    }
