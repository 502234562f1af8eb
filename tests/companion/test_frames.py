"""Frame conversions: round trips, consistency between representations, known attitudes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import frames

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
# Pitch away from gimbal lock.
pitch = st.floats(-1.4, 1.4, allow_nan=False)
quat_comp = st.floats(-1.0, 1.0, allow_nan=False)
quat = st.tuples(quat_comp, quat_comp, quat_comp, quat_comp).filter(lambda q: sum(c * c for c in q) > 1e-3)

T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
F = np.diag([1.0, -1.0, -1.0])


def same_rotation(q1, q2, tol=1e-9):
    return np.allclose(frames.quat_to_rotation_matrix(q1), frames.quat_to_rotation_matrix(q2), atol=tol)


@given(vec3)
def test_vector_round_trips(v):
    # GIVEN any vector WHEN it goes NED->ENU->NED and FRD->FLU->FRD THEN it comes back exactly
    assert np.array_equal(frames.enu_to_ned(frames.ned_to_enu(v)), np.asarray(v))
    assert np.array_equal(frames.flu_to_frd(frames.frd_to_flu(v)), np.asarray(v))
    # AND the float version agrees with the array version
    assert np.array_equal(np.array(frames.ned_to_enu_float(*v)), frames.ned_to_enu(v))


def test_vectors_vectorised_and_named_axes():
    # GIVEN north, east and down unit vectors stacked WHEN converted THEN they are y, x and -z in ENU
    out = frames.ned_to_enu(np.eye(3))
    assert np.array_equal(out, np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
    # AND body right (FRD y) is body -y in FLU, body down is -z
    assert np.array_equal(frames.frd_to_flu([0.0, 1.0, 1.0]), np.array([0.0, -1.0, -1.0]))


@given(quat)
def test_quaternion_round_trip_and_matrix_sandwich(q):
    # GIVEN any attitude quaternion NED->FRD
    qn = frames.quat_normalize(q)
    # WHEN converted to ENU->FLU and back
    qe = frames.q_ned_frd_to_enu_flu(q)
    back = frames.q_enu_flu_to_ned_frd(qe)
    # THEN it is the same rotation, unit norm, w >= 0
    assert same_rotation(back, qn)
    assert abs(np.linalg.norm(qe) - 1.0) < 1e-12 and qe[0] >= 0.0
    # AND the paper-frame matrix is T R F
    assert np.allclose(frames.quat_to_rotation_matrix(qe), T @ frames.quat_to_rotation_matrix(qn) @ F, atol=1e-12)


@given(quat)
def test_matrix_quaternion_round_trip(q):
    # GIVEN a quaternion WHEN it goes to a matrix and back THEN the rotation is unchanged
    r = frames.quat_to_rotation_matrix(q)
    assert same_rotation(frames.rotation_matrix_to_quat(r), q)
    # AND the matrix is orthonormal with det +1
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and abs(np.linalg.det(r) - 1.0) < 1e-12


@given(angle, pitch, angle)
def test_euler_round_trip_away_from_gimbal_lock(roll, p, yaw):
    # GIVEN Z-Y-X Euler angles with |pitch| < 1.4 rad
    q = frames.euler_to_quat(roll, p, yaw)
    # WHEN converted back (array and float paths)
    r2, p2, y2 = (float(a) for a in frames.quat_to_euler(q))
    rf, pf, yf = frames.quat_to_euler_float(*q)
    # THEN the angles come back (modulo 2 pi) and both paths agree
    assert abs(float(frames.wrap_pi(r2 - roll))) < 1e-9
    assert abs(p2 - p) < 1e-9
    assert abs(float(frames.wrap_pi(y2 - yaw))) < 1e-9
    assert np.allclose((rf, pf, yf), (r2, p2, y2), atol=1e-12)
    assert same_rotation(frames.euler_to_quat_float(roll, p, yaw), q, tol=1e-12)


@given(angle, pitch, angle)
def test_euler_frame_map_matches_quaternion_map(roll, p, yaw):
    # GIVEN PX4 Euler angles WHEN the attitude is converted to the paper frame by quaternion
    qe = frames.q_ned_frd_to_enu_flu(frames.euler_to_quat(roll, p, yaw))
    # THEN its Euler angles are (roll, -pitch, pi/2 - yaw)
    r2, p2, y2 = frames.euler_ned_frd_to_enu_flu(roll, p, yaw)
    assert same_rotation(qe, frames.euler_to_quat(r2, p2, y2))


@pytest.mark.parametrize(
    ("euler_ned", "euler_enu"),
    [
        ((0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2)),  # facing north
        ((0.0, 0.0, math.pi / 2), (0.0, 0.0, 0.0)),  # facing east
        ((0.0, 0.2, 0.0), (0.0, -0.2, math.pi / 2)),  # nose up in FRD is negative paper pitch
        ((0.3, 0.0, 0.0), (0.3, 0.0, math.pi / 2)),  # right wing down in both
    ],
)
def test_known_attitudes(euler_ned, euler_enu):
    # GIVEN a named attitude WHEN converted THEN the paper Euler angles are as expected
    got = frames.quat_to_euler(frames.q_ned_frd_to_enu_flu(frames.euler_to_quat(*euler_ned)))
    assert np.allclose([float(a) for a in got], euler_enu, atol=1e-12)


def test_thrust_axis_direction_positive_paper_pitch():
    # GIVEN a positive paper pitch facing east (yaw 0 ENU) WHEN the body z axis is rotated to the world
    r = frames.quat_to_rotation_matrix(frames.euler_to_quat(0.0, 0.1, 0.0))
    # THEN the thrust axis tilts towards +x (east), as the paper's x'' = (u1/m) sin(theta) assumes
    assert r[0, 2] == pytest.approx(math.sin(0.1))


def test_stacked_quaternions():
    # GIVEN a stack of quaternions WHEN converted THEN each row matches the single conversion
    rng = np.random.default_rng(3)
    qs = rng.normal(size=(5, 4))
    out = frames.q_ned_frd_to_enu_flu(qs)
    for q, o in zip(qs, out):
        assert np.allclose(o, frames.q_ned_frd_to_enu_flu(q))


@pytest.mark.parametrize("bad", [(0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0), (math.inf, 0.0, 0.0, 0.0)])
def test_degenerate_quaternion_is_refused(bad):
    # GIVEN a zero or non-finite quaternion WHEN normalised THEN a clear error
    with pytest.raises(ValueError, match="zero or non-finite norm"):
        frames.quat_normalize(bad)


@pytest.mark.parametrize(("fn", "arg"), [(frames.ned_to_enu, (1.0, 2.0)), (frames.q_ned_frd_to_enu_flu, (1.0, 0.0, 0.0))])
def test_wrong_shape_is_refused(fn, arg):
    # GIVEN a vector or quaternion of the wrong length WHEN converted THEN a clear error
    with pytest.raises(ValueError, match="expected"):
        fn(arg)


@settings(max_examples=50)
@given(st.floats(-100.0, 100.0, allow_nan=False))
def test_wrap_pi_range(a):
    # GIVEN any angle WHEN wrapped THEN it lies in (-pi, pi] and differs by a multiple of 2 pi
    w = float(frames.wrap_pi(a))
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9


#: Largest difference allowed between NumPy's array maths and the scalar maths library, in units
#: in the last place. NumPy's SIMD ``arctan2``/``sin`` are not the C library's: they agree to a
#: few ULP, and on some CPUs and NumPy builds not to the bit (roll = 2.0 came back as
#: 2.0000000000000004 from libm and 2.0 from NumPy). Nothing the product promises depends on it:
#: the control step, replay and every campaign engine call the scalar maps (Python's ``math`` or
#: the same source compiled by numba, both calling the C library), never the array maps.
ARRAY_ULP_TOL = 4


def _within_ulp(a, b, n_ulp):
    return all(abs(x - y) <= n_ulp * math.ulp(max(abs(x), abs(y))) for x, y in zip(a, b, strict=True))


@settings(deadline=None)  # the first example loads the compiled maps
@given(angle, pitch, angle)
def test_float_and_compiled_maps_agree_to_the_last_bit(roll, p, yaw):
    # GIVEN Z-Y-X Euler angles (any pitch up to gimbal lock)
    # WHEN converted by the float maps and by the same source compiled for the control step's
    # kernels (both call the C library's scalar functions)
    q_float = frames.euler_to_quat_float(roll, p, yaw)
    s_float = frames.q_sandwich_components(*q_float)
    # THEN they give the same floats: the in-process flights and the live loop stay identical
    assert q_float == frames.euler_to_quat_kernel(roll, p, yaw)
    assert s_float == frames.q_sandwich_kernel(*q_float)
    assert frames.quat_to_euler_float(*s_float) == frames.quat_to_euler_kernel(*s_float)


@settings(deadline=None)
@given(angle, pitch, angle)
def test_array_maps_agree_with_the_float_maps_within_a_few_ulp(roll, p, yaw):
    # GIVEN Z-Y-X Euler angles
    # WHEN converted by NumPy's array maps and by the scalar float maps
    q_float = frames.euler_to_quat_float(roll, p, yaw)
    q_array = tuple(float(v) for v in frames.euler_to_quat_components(np.float64(roll), np.float64(p), np.float64(yaw)))
    s_float = frames.q_sandwich_components(*q_float)
    e_float = frames.quat_to_euler_float(*s_float)
    e_array = tuple(float(v) for v in frames.quat_to_euler_components(*(np.float64(v) for v in s_float)))
    # THEN they agree within ARRAY_ULP_TOL units in the last place (not necessarily to the bit)
    assert _within_ulp(q_float, q_array, ARRAY_ULP_TOL)
    assert _within_ulp(e_float, e_array, ARRAY_ULP_TOL)


def test_array_maps_tolerance_catches_a_real_error():
    # GIVEN the roll angle that differs in the last bit between NumPy and libm on some machines
    e = frames.quat_to_euler_float(*frames.euler_to_quat_float(2.0, 0.0, 0.0))
    # WHEN one component is off by far more than rounding (1e-12 rad)
    # THEN the tolerance rejects it, and accepts a one-ULP difference
    assert not _within_ulp(e, (e[0] + 1e-12, e[1], e[2]), ARRAY_ULP_TOL)
    assert _within_ulp(e, (math.nextafter(e[0], 10.0), e[1], e[2]), ARRAY_ULP_TOL)
