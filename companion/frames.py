"""Frame conversions: the one place that maps MAVLink's NED/FRD to the paper's ENU/FLU.

Conventions
-----------
* MAVLink / PX4 / the stub: world NED (x north, y east, z down), body FRD (x forward,
  y right, z down). The attitude quaternion ``q = (w, x, y, z)`` is Hamilton, and it
  rotates body vectors into the world: ``v_ned = R(q_ned_frd) @ v_frd``.
* The paper's math: world ENU (x east, y north, z up), body FLU (x forward, y left,
  z up), same quaternion convention ``v_enu = R(q_enu_flu) @ v_flu``.
* Euler angles are intrinsic Z-Y-X (yaw, then pitch, then roll):
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, in whichever frame pair the quaternion uses.
  Consequently, for the same physical attitude, ``roll_flu = roll_frd``,
  ``pitch_flu = -pitch_frd`` (positive paper pitch tilts the thrust towards +x, i.e. nose
  down) and ``yaw_enu = pi/2 - yaw_ned`` (wrapped to (-pi, pi]).

Both world changes are proper rotations: ``T = [[0,1,0],[1,0,0],[0,0,-1]]`` (NED <-> ENU,
a half turn about (1, 1, 0)/sqrt 2) and ``F = diag(1, -1, -1)`` (FRD <-> FLU, a half turn
about x). Each is its own inverse, so ``R_enu_flu = T R_ned_frd F`` and back.

Every function accepts a single vector / quaternion or a stack of them in the last axis
(shape ``(..., 3)`` or ``(..., 4)``) and returns ``numpy`` float64 arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mavkit.jit import kernel

__all__ = [
    "ned_to_enu",
    "ned_to_enu_float",
    "enu_to_ned",
    "frd_to_flu",
    "flu_to_frd",
    "q_ned_frd_to_enu_flu",
    "q_enu_flu_to_ned_frd",
    "quat_multiply",
    "quat_normalize",
    "quat_to_rotation_matrix",
    "rotation_matrix_to_quat",
    "quat_to_euler",
    "euler_to_quat",
    "euler_ned_frd_to_enu_flu",
    "euler_enu_flu_to_ned_frd",
    "wrap_pi",
    "q_sandwich_components",
    "quat_to_euler_components",
    "euler_to_quat_components",
    "quat_to_euler_float",
    "euler_to_quat_float",
    "q_sandwich_kernel",
    "quat_to_euler_kernel",
    "euler_to_quat_kernel",
]

_SQRT1_2 = math.sqrt(0.5)
#: Quaternion of T (NED <-> ENU): half turn about (1, 1, 0)/sqrt(2).
_Q_T = np.array([0.0, _SQRT1_2, _SQRT1_2, 0.0])
#: Quaternion of F (FRD <-> FLU): half turn about x.
_Q_F = np.array([0.0, 1.0, 0.0, 0.0])


def _vec3(v: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected a 3-vector (last axis 3), got shape {a.shape}")
    return a


def _quat(q: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ValueError(f"expected a quaternion (w, x, y, z) (last axis 4), got shape {a.shape}")
    return a


def ned_to_enu(v: ArrayLike) -> NDArray[np.float64]:
    """World vector NED -> ENU: ``(n, e, d) -> (e, n, -d)``."""
    a = _vec3(v)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def enu_to_ned(v: ArrayLike) -> NDArray[np.float64]:
    """World vector ENU -> NED: ``(e, n, u) -> (n, e, -u)`` (the same permutation)."""
    return ned_to_enu(v)


def ned_to_enu_float(n: float, e: float, d: float) -> tuple[float, float, float]:
    """:func:`ned_to_enu` for one vector given as floats (the per-sample path); also ENU -> NED."""
    return e, n, -d


def frd_to_flu(v: ArrayLike) -> NDArray[np.float64]:
    """Body vector FRD -> FLU: ``(f, r, d) -> (f, -r, -d)``."""
    a = _vec3(v)
    return np.stack([a[..., 0], -a[..., 1], -a[..., 2]], axis=-1)


def flu_to_frd(v: ArrayLike) -> NDArray[np.float64]:
    """Body vector FLU -> FRD (the same sign flip)."""
    return frd_to_flu(v)


def quat_multiply(p: ArrayLike, q: ArrayLike) -> NDArray[np.float64]:
    """Hamilton product ``p ⊗ q`` (``R(p ⊗ q) = R(p) R(q)``), broadcasting over leading axes."""
    a, b = _quat(p), _quat(q)
    pw, px, py, pz = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    qw, qx, qy, qz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_normalize(q: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion with non-negative ``w`` (the canonical one of the pair ``±q``).

    Raises
    ------
    ValueError
        If a quaternion has zero or non-finite norm.
    """
    a = _quat(q)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)) or np.any(n == 0.0):
        raise ValueError("quaternion with zero or non-finite norm")
    u = a / n
    sign = np.where(u[..., :1] < 0.0, -1.0, 1.0)
    return u * sign


def q_sandwich_components(w, x, y, z):
    """Components of ``q_T ⊗ q ⊗ q_F`` for a quaternion given by components.

    This is the NED->FRD <-> ENU->FLU map in closed form (up to the overall sign, which
    is chosen so that ``w >= 0`` for ``w + z >= 0``). It uses arithmetic only, so it works on
    Python floats (the per-sample control path) and on numpy arrays alike.
    """
    return (
        _SQRT1_2 * (w + z),
        _SQRT1_2 * (x + y),
        _SQRT1_2 * (x - y),
        _SQRT1_2 * (w - z),
    )


def q_ned_frd_to_enu_flu(q: ArrayLike) -> NDArray[np.float64]:
    """Attitude quaternion NED->FRD (MAVLink) -> ENU->FLU (paper), canonical ``w >= 0``."""
    a = _quat(q)
    return quat_normalize(np.stack(q_sandwich_components(a[..., 0], a[..., 1], a[..., 2], a[..., 3]), axis=-1))


def q_enu_flu_to_ned_frd(q: ArrayLike) -> NDArray[np.float64]:
    """Attitude quaternion ENU->FLU (paper) -> NED->FRD (MAVLink), canonical ``w >= 0``."""
    # T and F are their own inverses, so the map is the same sandwich.
    return q_ned_frd_to_enu_flu(q)


def quat_to_rotation_matrix(q: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix ``R`` with ``v_world = R @ v_body`` (input normalised first)."""
    u = quat_normalize(q)
    w, x, y, z = u[..., 0], u[..., 1], u[..., 2], u[..., 3]
    r = np.empty(u.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[..., 0, 1] = 2.0 * (x * y - w * z)
    r[..., 0, 2] = 2.0 * (x * z + w * y)
    r[..., 1, 0] = 2.0 * (x * y + w * z)
    r[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[..., 1, 2] = 2.0 * (y * z - w * x)
    r[..., 2, 0] = 2.0 * (x * z - w * y)
    r[..., 2, 1] = 2.0 * (y * z + w * x)
    r[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


def rotation_matrix_to_quat(r: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion (``w >= 0``) of a rotation matrix (single 3x3, Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"expected a 3x3 matrix, got shape {m.shape}")
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def _clip_unit_float(v: float) -> float:
    return -1.0 if v < -1.0 else 1.0 if v > 1.0 else v


def _clip_unit_array(v):
    return np.clip(v, -1.0, 1.0)


def quat_to_euler_components(w, x, y, z, atan2=np.arctan2, asin=np.arcsin, clip_unit=_clip_unit_array):
    """Z-Y-X Euler angles ``(roll, pitch, yaw)`` of a unit quaternion given by components.

    Works on floats or arrays; ``atan2``, ``asin`` and ``clip_unit`` (clip to [-1, 1]) are
    injectable so that the per-sample control path can use :mod:`math` (see
    :func:`quat_to_euler_float`).
    """
    return (
        atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
        asin(clip_unit(2.0 * (w * y - z * x))),
        atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    )


def quat_to_euler_float(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`quat_to_euler_components` on Python floats with :mod:`math` (fast, unit input).

    Written out (not through the injectable form) so that numba compiles the same source for
    the control step's kernels (:data:`quat_to_euler_kernel`); the tests hold both forms equal.
    """
    s = 2.0 * (w * y - z * x)
    s = -1.0 if s < -1.0 else 1.0 if s > 1.0 else s
    return (
        math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
        math.asin(s),
        math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    )


def euler_to_quat_float(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """:func:`euler_to_quat_components` on Python floats with :mod:`math` (fast; written out for
    numba like :func:`quat_to_euler_float`)."""
    hr, hp, hy = 0.5 * roll, 0.5 * pitch, 0.5 * yaw
    cr, sr, cp, sp, cy, sy = math.cos(hr), math.sin(hr), math.cos(hp), math.sin(hp), math.cos(hy), math.sin(hy)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


#: The float maps compiled for the control step's kernels (the same source, the same arithmetic).
q_sandwich_kernel = kernel(q_sandwich_components)
quat_to_euler_kernel = kernel(quat_to_euler_float)
euler_to_quat_kernel = kernel(euler_to_quat_float)


def euler_to_quat_components(roll, pitch, yaw, cos=np.cos, sin=np.sin):
    """Quaternion components ``(w, x, y, z)`` of Z-Y-X Euler angles (floats or arrays)."""
    hr, hp, hy = 0.5 * roll, 0.5 * pitch, 0.5 * yaw
    cr, sr, cp, sp, cy, sy = cos(hr), sin(hr), cos(hp), sin(hp), cos(hy), sin(hy)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_to_euler(q: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Z-Y-X Euler angles ``(roll_rad, pitch_rad, yaw_rad)`` of a quaternion.

    Pitch is in [-pi/2, pi/2] (clipped at gimbal lock), roll and yaw in (-pi, pi].
    Scalars come back as 0-d arrays; use ``float()`` on them.
    """
    u = quat_normalize(q)
    return quat_to_euler_components(u[..., 0], u[..., 1], u[..., 2], u[..., 3])


def euler_to_quat(roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike) -> NDArray[np.float64]:
    """Quaternion (``w >= 0``) of Z-Y-X Euler angles: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    comps = euler_to_quat_components(
        np.asarray(roll_rad, dtype=np.float64),
        np.asarray(pitch_rad, dtype=np.float64),
        np.asarray(yaw_rad, dtype=np.float64),
    )
    return quat_normalize(np.stack(comps, axis=-1))


def wrap_pi(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to (-pi, pi]."""
    a = np.asarray(angle_rad, dtype=np.float64)
    w = np.mod(a + math.pi, 2.0 * math.pi) - math.pi
    return np.where(w == -math.pi, math.pi, w)


def euler_ned_frd_to_enu_flu(
    roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """PX4 Euler angles (NED/FRD) -> paper Euler angles (ENU/FLU) of the same attitude."""
    return (
        np.asarray(roll_rad, dtype=np.float64),
        -np.asarray(pitch_rad, dtype=np.float64),
        wrap_pi(0.5 * math.pi - np.asarray(yaw_rad, dtype=np.float64)),
    )


def euler_enu_flu_to_ned_frd(
    roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Paper Euler angles (ENU/FLU) -> PX4 Euler angles (NED/FRD); the map is an involution."""
    return euler_ned_frd_to_enu_flu(roll_rad, pitch_rad, yaw_rad)
