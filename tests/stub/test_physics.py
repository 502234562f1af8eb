"""Physics of the SITL stub: free fall, hover thrust, attitude loop, mixer, ground, payload, kernels."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from sitl_stub import dynamics as dyn
from sitl_stub.attitude import euler_to_quat, mix, quat_to_euler
from sitl_stub.params import AirframeParams, PayloadParams, SensorNoise, StubParams
from sitl_stub.payload import Gripper, load_fraction
from sitl_stub.sim import Simulator

LEVEL = (1.0, 0.0, 0.0, 0.0)


def quiet_params(**kw) -> StubParams:
    return StubParams(sensors=SensorNoise.none(), **kw)


def airborne(params: StubParams, thrust_norm: float, *, armed: bool = True, q=LEVEL, alt_m: float = 100.0) -> Simulator:
    sim = Simulator(params, seed=3)
    sim.set_armed(armed)
    sim.set_attitude_target(q, thrust_norm)
    sim.place((0.0, 0.0, -alt_m))
    return sim


# --------------------------------------------------------------------------- free fall
@pytest.mark.parametrize("armed, thrust_norm", [(False, 0.5), (True, 0.0)])
def test_free_fall_follows_g_t2_over_2(armed, thrust_norm):
    # GIVEN a vehicle in the air with motors off (disarmed, or armed at zero thrust)
    params = quiet_params()
    sim = airborne(params, thrust_norm, armed=armed)
    g = params.airframe.gravity_m_s2
    for t in (0.5, 1.0, 2.0):
        # WHEN time advances
        sim.step(t - sim.time_s)
        # THEN it falls as z(t) = z0 + g t^2 / 2 with v = g t
        st = sim.truth()
        assert st.pos_ned_m[2] == pytest.approx(-100.0 + 0.5 * g * t * t, abs=1e-9)
        assert st.vel_ned_m_s[2] == pytest.approx(g * t, abs=1e-9)
        assert st.accel_ned_m_s2[2] == pytest.approx(g, abs=1e-9)
        assert not st.on_ground


def test_disarm_in_air_spins_motors_down_with_the_motor_lag():
    # GIVEN a hovering vehicle
    params = quiet_params()
    sim = airborne(params, 0.5)
    f0 = sim.truth().rotor_thrust_n.copy()
    tau = params.airframe.motor_time_constant_s
    # WHEN it is disarmed for one motor time constant
    sim.set_armed(False)
    sim.step(tau)
    # THEN every rotor has decayed to about 1/e of its thrust (first-order lag), and later to 0
    np.testing.assert_allclose(sim.truth().rotor_thrust_n, f0 * math.exp(-1.0), rtol=1e-6)
    sim.step(1.0)
    assert np.all(sim.truth().rotor_thrust_n < 1e-6 * f0)


# --------------------------------------------------------------------------- hover thrust
def _vertical_accel(params: StubParams, thrust_norm: float, grab_kg: float | None) -> float:
    sim = airborne(params, thrust_norm)
    if grab_kg is not None:
        sim.grab(grab_kg)
    sim.step(params.payload.transient_s + 0.3)  # transient and motor lag over
    v0 = sim.truth().vel_ned_m_s[2]
    sim.step(1.0)
    return sim.truth().vel_ned_m_s[2] - v0  # mean NED-down acceleration over 1 s


def _hover_thrust(params: StubParams, grab_kg: float | None) -> float:
    lo, hi = 0.05, 0.95
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _vertical_accel(params, mid, grab_kg) > 0.0:  # still sinking: more thrust
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("adds_inertia", [False, True])
@pytest.mark.parametrize("box_kg", [None, 0.5, 0.3])
def test_hover_thrust_matches_configuration_and_scales_with_the_box(box_kg, adds_inertia):
    # GIVEN the default airframe (and optionally a box whose mass may add to the inertia)
    params = quiet_params(payload=PayloadParams(mass_adds_inertia=adds_inertia))
    m = params.airframe.mass_kg
    # WHEN we search for the thrust that holds altitude
    found = _hover_thrust(params, box_kg)
    # THEN it is PX4's hover thrust, times (m + m_box) / m with the box
    expected = params.mpc_thr_hover * (m + (box_kg or 0.0)) / m
    assert found == pytest.approx(expected, rel=0.01)
    assert found == pytest.approx(expected, rel=1e-5)  # the linear thrust model is exact


def test_box_mass_in_inertia_slows_the_sag():
    # GIVEN the same box with and without its mass added to the vehicle's inertia
    def sag(adds):
        return _vertical_accel(quiet_params(payload=PayloadParams(mass_adds_inertia=adds)), 0.5, 0.5)

    # WHEN the vehicle holds hover thrust after the grab
    # THEN it accelerates down at m_box g / m (external force) or m_box g / (m + m_box) (with inertia)
    assert sag(False) == pytest.approx(0.5 * 9.81 / 1.2, rel=1e-6)
    assert sag(True) == pytest.approx(0.5 * 9.81 / 1.7, rel=1e-6)


# --------------------------------------------------------------------------- attitude loop
@pytest.mark.parametrize("axis, amp_deg, settle_s", [
    (0, 10.0, 1.0), (0, -25.0, 1.0), (1, 10.0, 1.0), (1, -25.0, 1.0), (2, 30.0, 2.5), (2, -90.0, 4.0), (0, 50.0, 1.5), (1, -50.0, 1.5),
])
def test_attitude_steps_converge_without_steady_error_or_large_overshoot(axis, amp_deg, settle_s):
    # GIVEN a vehicle hovering level
    sim = airborne(quiet_params(), 0.5, alt_m=500.0)
    # WHEN it is commanded an attitude step on one axis
    target = [0.0, 0.0, 0.0]
    target[axis] = math.radians(amp_deg)
    sim.set_attitude_target(euler_to_quat(*target), 0.5)
    trace = []
    for _ in range(int(settle_s / 0.005)):
        sim.step(0.005)
        trace.append(sim.truth().euler_rad.copy())
    trace = np.array(trace)
    # THEN the axis reaches the target with no steady-state error and < 5 % overshoot
    resp = trace[:, axis] / target[axis]
    assert resp[-1] == pytest.approx(1.0, abs=1e-3)
    assert resp.max() < 1.05
    # AND the other axes stay put
    others = [i for i in range(3) if i != axis]
    assert np.abs(trace[:, others]).max() < math.radians(0.5)


def test_yaw_tracking_takes_the_short_way_round():
    # GIVEN a vehicle hovering at yaw 170 deg
    sim = airborne(quiet_params(), 0.5, q=euler_to_quat(0.0, 0.0, math.radians(170.0)))
    sim.place((0.0, 0.0, -100.0), euler_rad=(0.0, 0.0, math.radians(170.0)))
    # WHEN commanded to -170 deg
    sim.set_attitude_target(euler_to_quat(0.0, 0.0, math.radians(-170.0)), 0.5)
    yaws = []
    for _ in range(300):
        sim.step(0.01)
        yaws.append(sim.truth().euler_rad[2])
    # THEN it turns 20 deg through 180, not 340 deg back through 0
    assert min(abs(y) for y in yaws) > math.radians(160.0)
    assert yaws[-1] == pytest.approx(math.radians(-170.0), abs=1e-3)


@pytest.mark.parametrize("euler", [(0.1, -0.2, 0.3), (-1.0, 0.5, -2.5), (0.0, 0.0, math.pi - 1e-3)])
def test_quaternion_euler_round_trip(euler):
    # GIVEN Euler angles WHEN converted to a quaternion and back THEN they are recovered
    np.testing.assert_allclose(quat_to_euler(euler_to_quat(*euler)), euler, atol=1e-12)


# --------------------------------------------------------------------------- mixer
def _wrench(f, a: AirframeParams):
    k = a.yaw_moment_per_thrust_m
    return np.array([f.sum(), f[1] - f[3], f[0] - f[2], k * (-f[0] + f[1] - f[2] + f[3])])


@pytest.mark.parametrize("thrust, u2, u3, u4", [(11.772, 0.5, -0.3, 0.01), (5.0, 0.0, 0.0, -0.02), (20.0, 0.2, 0.1, 0.0)])
def test_mixer_inverts_the_rotor_mixing_when_unsaturated(thrust, u2, u3, u4):
    # GIVEN a feasible wrench WHEN mixed THEN the rotor thrusts reproduce it exactly
    a = AirframeParams()
    f = np.zeros(4)
    mix(thrust, u2, u3, u4, dyn.pack_airframe(a), f)
    np.testing.assert_allclose(_wrench(f, a), [thrust, u2, u3, u4], atol=1e-12)


@pytest.mark.parametrize("u4", [5.0, -5.0])
def test_mixer_sacrifices_yaw_first(u4):
    # GIVEN hover thrust, a modest roll/pitch demand and an impossible yaw demand
    a = AirframeParams()
    f = np.zeros(4)
    mix(11.772, 1.0, -0.5, u4, dyn.pack_airframe(a), f)
    w = _wrench(f, a)
    # THEN thrust, roll and pitch are kept, yaw is cut but keeps its sign, rotors in range
    np.testing.assert_allclose(w[:3], [11.772, 1.0, -0.5], atol=1e-12)
    assert 0.0 < w[3] * np.sign(u4) < abs(u4)
    assert f.min() >= 0.0 and f.max() <= a.max_thrust_per_rotor_n + 1e-12


def test_mixer_keeps_thrust_over_roll_when_roll_is_infeasible():
    # GIVEN low thrust and a roll demand larger than the rotors can give around it
    a = AirframeParams()
    f = np.zeros(4)
    mix(4.0, 10.0, 0.0, 0.0, dyn.pack_airframe(a), f)
    # THEN total thrust is kept and roll is clipped to the maximum available (2 * T/4)
    w = _wrench(f, a)
    assert w[0] == pytest.approx(4.0)
    assert w[1] == pytest.approx(2.0)
    assert f.min() >= 0.0


# --------------------------------------------------------------------------- ground contact
@pytest.mark.parametrize("armed, thrust_norm, box", [(False, 0.0, False), (True, 0.3, False), (True, 0.6, True)])
def test_resting_vehicle_stays_on_the_floor(armed, thrust_norm, box):
    # GIVEN a vehicle on the floor with thrust below its load (0.6 < hover with the 0.5 kg box)
    sim = Simulator(quiet_params(), seed=0)
    sim.set_armed(armed)
    if box:
        sim.grab()
        sim.step(1.0)  # the box's full weight is on before the thrust comes up
    sim.set_attitude_target(LEVEL, thrust_norm)
    # WHEN time passes
    for _ in range(50):
        sim.step(0.1)
        st = sim.truth()
        # THEN it never goes below or above z = 0 and does not move
        assert st.pos_ned_m[2] == 0.0
        assert np.all(st.vel_ned_m_s == 0.0)
    assert sim.landed and not sim.crashed


def test_thrust_above_weight_lifts_off():
    # GIVEN a vehicle on the floor WHEN armed with thrust above hover
    sim = Simulator(quiet_params(), seed=0)
    sim.set_armed(True)
    sim.set_attitude_target(LEVEL, 0.6)
    sim.step(1.0)
    # THEN it climbs
    assert not sim.landed
    assert sim.truth().pos_ned_m[2] < -0.5


def test_friction_stops_horizontal_drift_on_the_floor():
    # GIVEN a vehicle put on the floor with a horizontal speed WHEN stepped
    sim = Simulator(quiet_params(), seed=0)
    sim.place((2.0, 3.0, 0.0), vel_ned_m_s=(1.0, -1.0, 0.0))
    sim.step(0.5)
    # THEN it stays where it is
    st = sim.truth()
    np.testing.assert_array_equal(st.pos_ned_m, [2.0, 3.0, 0.0])
    np.testing.assert_array_equal(st.vel_ned_m_s, [0.0, 0.0, 0.0])


@pytest.mark.parametrize("drop_m, crashes", [(0.02, False), (0.045, False), (0.06, True), (1.0, True)])
def test_touchdown_speed_sets_the_sticky_crash_flag(drop_m, crashes):
    # GIVEN a disarmed vehicle dropped from drop_m (touchdown at sqrt(2 g h): 0.63 to 4.4 m/s;
    # the crash speed is 1.0 m/s, reached from 0.051 m)
    sim = airborne(quiet_params(), 0.0, armed=False, alt_m=drop_m)
    # WHEN it hits the floor
    sim.step(1.0)
    # THEN it rests at z = 0 and is crashed only when it came down faster than the crash speed
    st = sim.truth()
    assert st.on_ground and st.pos_ned_m[2] == 0.0 and st.vel_ned_m_s[2] == 0.0
    assert sim.crashed is crashes
    # AND the flag is sticky through a later take-off
    sim.set_armed(True)
    sim.set_attitude_target(LEVEL, 0.7)
    sim.step(1.0)
    assert not sim.landed
    assert sim.crashed is crashes


# --------------------------------------------------------------------------- payload
def test_load_fraction_is_a_c1_ramp_over_the_transient():
    # GIVEN the shared profile function
    t = np.linspace(-0.5, 2.5, 3001)
    f = load_fraction(t, 2.0)
    # THEN it is 0 before, 1 after, monotone, half way at half the transient, flat at both ends
    assert f[t <= 0].max() == 0.0 and f[t >= 2.0].min() == 1.0
    assert np.all(np.diff(f) >= 0.0)
    assert load_fraction(1.0, 2.0) == pytest.approx(0.5)
    h = 1e-6
    assert (load_fraction(h, 2.0) - load_fraction(0.0, 2.0)) / h < 1e-5
    assert (load_fraction(2.0, 2.0) - load_fraction(2.0 - h, 2.0)) / h < 1e-5
    # AND the scalar and array forms agree
    assert [load_fraction(float(v), 2.0) for v in t[::100]] == list(f[::100])


@pytest.mark.parametrize("t, transient", [(0.5, 0.0), (0.5, -1.0), (0.5, float("nan")), (float("nan"), 1.0)])
def test_load_fraction_rejects_bad_input(t, transient):
    with pytest.raises(ValueError, match="transient_s|NaN"):
        load_fraction(t, transient)


def test_box_force_ramps_over_the_transient_and_back():
    # GIVEN a hovering vehicle and the default 0.5 kg box, 1 s transient
    params = quiet_params()
    sim = airborne(params, 0.5)
    w = 0.5 * params.airframe.gravity_m_s2
    assert sim.payload_force_n == 0.0 and not sim.payload_attached
    # WHEN it grabs the box
    sim.grab()
    assert sim.payload_attached
    forces = []
    for _ in range(12):
        forces.append(sim.payload_force_n)
        sim.step(0.1)
    # THEN the force rises smoothly from 0 to m_box g over 1 s, half way at 0.5 s
    assert forces[0] == 0.0
    assert forces[5] == pytest.approx(0.5 * w)
    assert forces[10] == pytest.approx(w) and forces[11] == pytest.approx(w)
    assert np.all(np.diff(forces) >= 0.0)
    # AND the vehicle feels it: it sinks
    assert sim.truth().vel_ned_m_s[2] > 0.5
    # WHEN it releases THEN the force falls back to 0 over the transient
    sim.release()
    assert not sim.payload_attached
    sim.step(0.5)
    assert sim.payload_force_n == pytest.approx(0.5 * w)
    sim.step(0.5)
    assert sim.payload_force_n == 0.0


def test_release_during_grab_transient_starts_from_the_force_reached():
    # GIVEN a gripper half way through a grasp
    g = Gripper(0.5, 1.0, 10.0)
    g.grab(0.0)
    mid = g.force_n(0.5)
    # WHEN released THEN the force continues from there, no jump, down to zero
    g.release(0.5)
    assert g.force_n(0.5) == pytest.approx(mid)
    assert g.force_n(1.0) == pytest.approx(0.5 * mid)
    assert g.force_n(1.5) == 0.0


# --------------------------------------------------------------------------- kernels
@pytest.mark.parametrize("drag, extra_mass, f_ext", [(0.0, 0.0, 0.0), (0.3, 0.0, 4.9), (0.1, 0.5, 4.9)])
def test_jitted_derivative_matches_numpy_reference(drag, extra_mass, f_ext):
    # GIVEN random states and rotor commands
    airframe = AirframeParams(linear_drag_n_s_per_m=drag)
    pp = dyn.pack_airframe(airframe)
    rng = np.random.default_rng(42)
    out = np.zeros(dyn.N_STATE)
    for _ in range(50):
        x = rng.normal(size=dyn.N_STATE) * np.r_[[1, 5] * 3, [10, 3] * 3, [3] * 4]
        x[dyn.ROTOR0:] = np.abs(x[dyn.ROTOR0:])
        f_cmd = rng.uniform(0.0, airframe.max_thrust_per_rotor_n, 4)
        # WHEN both derivatives are evaluated
        dyn.derivative(x, f_cmd, f_ext, extra_mass, pp, out)
        ref = dyn.derivative_reference(x, f_cmd, f_ext, extra_mass, airframe)
        # THEN they agree to rounding
        np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-10)


def test_rk4_is_fourth_order():
    # GIVEN a tumbling, thrusting state integrated for 0.2 s with steps h and h/2
    airframe = AirframeParams()
    pp = dyn.pack_airframe(airframe)
    x0 = np.zeros(dyn.N_STATE)
    x0[[dyn.ROLL_RATE, dyn.PITCH_RATE, dyn.YAW_RATE]] = [3.0, -2.0, 1.0]
    x0[dyn.ROTOR0:] = [3.0, 2.0, 4.0, 1.0]
    f_cmd = np.array([5.0, 1.0, 2.0, 4.0])
    work = [np.zeros(dyn.N_STATE) for _ in range(5)]

    def run(h):
        x = x0.copy()
        for _ in range(int(round(0.2 / h))):
            dyn.rk4_step(x, f_cmd, 0.0, 0.0, pp, h, *work)
        return x

    e1 = np.abs(run(0.004) - run(0.0005)).max()
    e2 = np.abs(run(0.002) - run(0.0005)).max()
    # THEN halving the step cuts the error by about 2^4
    assert 10.0 < e1 / e2 < 25.0


# --------------------------------------------------------------------------- frames
def _rotate(q, v):
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r @ np.asarray(v)


@pytest.mark.parametrize("euler_deg, accel_dir_ned", [
    ((5.0, 0.0, 0.0), (0.0, 1.0, 0.0)),    # right wing down: accelerates east
    ((0.0, 5.0, 0.0), (-1.0, 0.0, 0.0)),   # nose up: accelerates south (backwards)
    ((0.0, -5.0, 90.0), (0.0, 1.0, 0.0)),  # facing east, nose down: accelerates east
])
def test_tilt_accelerates_the_vehicle_the_ned_frd_way(euler_deg, accel_dir_ned):
    # GIVEN a hovering vehicle held at a small tilt
    euler = tuple(math.radians(v) for v in euler_deg)
    sim = airborne(quiet_params(), 0.5, q=euler_to_quat(*euler))
    sim.place((0.0, 0.0, -100.0), euler_rad=euler)
    # WHEN time passes
    sim.step(0.5)
    st = sim.truth()
    # THEN it accelerates horizontally along the thrust's tilt
    horiz = st.vel_ned_m_s * np.array([1.0, 1.0, 0.0])
    np.testing.assert_allclose(horiz / np.linalg.norm(horiz), accel_dir_ned, atol=1e-6)
    # AND the published quaternion maps the FRD thrust axis (-z) onto that tilt: v_ned = R(q) v_frd
    up_ned = _rotate(st.q_ned_frd, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(up_ned[:2] / np.linalg.norm(up_ned[:2]), accel_dir_ned[:2], atol=1e-6)


def test_body_x_axis_points_along_the_yaw():
    # GIVEN a vehicle facing east WHEN its body x axis is mapped by q THEN it points east
    sim = Simulator(quiet_params(), seed=0)
    sim.place((0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(_rotate(sim.truth().q_ned_frd, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(thrust=hst.floats(-5.0, 30.0), u2=hst.floats(-20.0, 20.0), u3=hst.floats(-20.0, 20.0), u4=hst.floats(-2.0, 2.0))
def test_mixer_output_is_always_feasible_and_keeps_feasible_thrust(thrust, u2, u3, u4):
    # GIVEN any wrench demand WHEN mixed
    a = AirframeParams()
    f = np.zeros(4)
    mix(thrust, u2, u3, u4, dyn.pack_airframe(a), f)
    w = _wrench(f, a)
    # THEN every rotor is within [0, F_max], total thrust is kept when it is feasible,
    # and no axis gets a torque of the wrong sign
    assert f.min() >= 0.0 and f.max() <= a.max_thrust_per_rotor_n + 1e-12
    assert w[0] == pytest.approx(min(max(thrust, 0.0), a.max_total_thrust_n), abs=1e-9)
    for got, want in zip(w[1:], (u2, u3, u4)):
        assert got * want >= -1e-12 and abs(got) <= abs(want) + 1e-9
