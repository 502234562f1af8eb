"""The paper's backstepping position loop, written in error coordinates (paper frame, z up).

The paper (Sec. 4) regulates the origin with ``u1 = m (g - x11 - x12)`` and the virtual
attitude commands ``x1* = (x9 + x10)/(g - x11 - x12)``, ``x3* = -(x7 + x8)/(g - x11 - x12)``.
To track a reference ``r(t)`` the same laws are written in the errors ``e = r - x``
(the paper's sign, ``e = r - z``) with acceleration feed-forward::

    u_bar     = m (g + a_ref_z + kp_z e_z + kd_z e_vz)
    a_x       = a_ref_x + kp_xy e_x + kd_xy e_vx          (desired horizontal acceleration)
    a_y       = a_ref_y + kp_xy e_y + kd_xy e_vy
    theta*    = ( a_x cos psi + a_y sin psi) / (u_bar / m)
    phi*      = ( a_x sin psi - a_y cos psi) / (u_bar / m)
    psi*      = yaw reference

which is the small-angle inversion of the corrected translational dynamics (docs/architecture.md)::

    x'' = (u1/m)(cos phi sin theta cos psi + sin phi sin psi)
    y'' = (u1/m)(cos phi sin theta sin psi - sin phi cos psi)
    z'' = (u1/m) cos phi cos theta - g  (+ d/m)

With ``kp = kd = 1`` and ``r = 0`` it is exactly the paper's law (the paper's defaults).
``psi`` is the measured yaw. The tilt ``(phi*, theta*)`` is limited in norm to
``max_tilt_rad`` (``cos phi cos theta >= cos sqrt(phi^2 + theta^2)``, so the thrust axis's
tilt is within the limit too). ``u_bar / m`` is limited to
``[min_accel_up_m_s2, max_accel_up_m_s2]``.

The z channel is linear and time invariant: ``u_bar - m g - m a_ref_z = m [kp_z, kd_z] [e_z, e_vz]``.
:meth:`BacksteppingPositionController.z_channel` describes it for the learning-filter synthesis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from mavkit.config import check_ranges, param
from mavkit.jit import kernel

__all__ = [
    "BaselineParams",
    "PaperState",
    "Reference",
    "PositionCommand",
    "ZChannel",
    "BacksteppingPositionController",
    "backstep_math",
    "backstep_kernel",
]

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class BaselineParams:
    """Gains and limits of the backstepping position loop.

    Attributes
    ----------
    kp_z_1_s2 : float
        Position gain of the z channel. Default 1.0 (the paper), range (0, 100], 1/s^2.
    kd_z_1_s : float
        Velocity gain of the z channel. Default 1.0 (the paper), range (0, 50], 1/s.
    kp_xy_1_s2 : float
        Position gain of x and y. Default 1.0 (the paper), range (0, 100], 1/s^2.
    kd_xy_1_s : float
        Velocity gain of x and y. Default 1.0 (the paper), range (0, 50], 1/s.
    max_tilt_rad : float
        Limit on the norm of the commanded (roll, pitch). Default 0.6 (34 deg), range (0, 1.2], rad.
    min_accel_up_m_s2 : float
        Lower limit of ``u_bar / m``; also the floor of the attitude law's denominator.
        Default 2.0, range (0, g), m/s^2.
    max_accel_up_m_s2 : float
        Upper limit of ``u_bar / m``. Default 20.0, range (g, 100], m/s^2.
    tilt_compensation : bool
        Divide the collective thrust by ``cos phi* cos theta*`` so the vertical force is
        ``u1`` when tilted. Default True.
    """

    kp_z_1_s2: float = param(1.0, "1/s^2", 0.0, 100.0, lo_open=True)
    kd_z_1_s: float = param(1.0, "1/s", 0.0, 50.0, lo_open=True)
    kp_xy_1_s2: float = param(1.0, "1/s^2", 0.0, 100.0, lo_open=True)
    kd_xy_1_s: float = param(1.0, "1/s", 0.0, 50.0, lo_open=True)
    max_tilt_rad: float = param(0.6, "rad", 0.0, 1.2, lo_open=True)
    min_accel_up_m_s2: float = param(2.0, "m/s^2", 0.0, 100.0, lo_open=True, hi_open=True)
    max_accel_up_m_s2: float = param(20.0, "m/s^2", 0.0, 100.0, lo_open=True)
    tilt_compensation: bool = True

    def __post_init__(self) -> None:
        check_ranges(self)
        if not self.min_accel_up_m_s2 < self.max_accel_up_m_s2:
            raise ValueError(
                "need min_accel_up_m_s2 < max_accel_up_m_s2, "
                f"got {self.min_accel_up_m_s2}, {self.max_accel_up_m_s2}"
            )


class PaperState(NamedTuple):
    """Vehicle state in the paper frame (ENU world, FLU body, z up).

    Attributes
    ----------
    pos_m, vel_m_s : tuple of 3 floats
        Position and velocity, ENU.
    roll_rad, pitch_rad, yaw_rad : float
        Z-Y-X Euler angles of the ENU->FLU attitude (positive pitch tilts thrust to +x).
    """

    pos_m: Vec3
    vel_m_s: Vec3
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True)
class Reference:
    """Position reference in the paper frame (ENU, z up).

    Attributes
    ----------
    pos_m : tuple of 3 floats
        Reference position (m).
    vel_m_s : tuple of 3 floats
        Reference velocity (m/s). Default zero.
    accel_m_s2 : tuple of 3 floats
        Reference acceleration feed-forward (m/s^2). Default zero.
    yaw_rad : float
        Reference yaw, ENU (0 faces east, pi/2 faces north). Default 0.
    """

    pos_m: Vec3
    vel_m_s: Vec3 = (0.0, 0.0, 0.0)
    accel_m_s2: Vec3 = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0

    def is_finite(self) -> bool:
        """Whether every field is a finite number."""
        return all(math.isfinite(v) for v in (*self.pos_m, *self.vel_m_s, *self.accel_m_s2, self.yaw_rad))


class PositionCommand(NamedTuple):
    """Output of the position loop (paper frame).

    Attributes
    ----------
    u_bar_n : float
        Baseline vertical force (N, z up), before disturbance compensation, after limits.
    roll_sp_rad, pitch_sp_rad, yaw_sp_rad : float
        Virtual attitude setpoints ``phi*``, ``theta*``, ``psi*`` (ENU/FLU Euler, rad).
    e_pos_m, e_vel_m_s : tuple of 3 floats
        Tracking errors ``r - x`` and ``v_r - v``.
    tilt_limited : bool
        Whether the tilt limit was active.
    accel_limited : bool
        Whether ``u_bar / m`` was clipped.
    """

    u_bar_n: float
    roll_sp_rad: float
    pitch_sp_rad: float
    yaw_sp_rad: float
    e_pos_m: Vec3
    e_vel_m_s: Vec3
    tilt_limited: bool
    accel_limited: bool


@dataclass(frozen=True)
class ZChannel:
    """The z channel of the loop as an LTI description (for the learning-filter synthesis).

    ``u_bar - m (g + a_ref_z) = m kp_z e_z + m kd_z e_vz``: a static controller ``C`` acting on
    ``[e_z, e_vz]`` (no states), in front of the nominal plant ``G_n = 1/(m s^2)``.

    Attributes
    ----------
    mass_kg, gravity_m_s2, kp_z_1_s2, kd_z_1_s : float
        The numbers above.
    """

    mass_kg: float
    gravity_m_s2: float
    kp_z_1_s2: float
    kd_z_1_s: float

    def controller_matrices(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``(A, B, C, D)`` of ``C``: no states, input ``[e_z, e_vz]``, output force (N)."""
        return (
            np.zeros((0, 0)),
            np.zeros((0, 2)),
            np.zeros((1, 0)),
            np.array([[self.mass_kg * self.kp_z_1_s2, self.mass_kg * self.kd_z_1_s]]),
        )

    def closed_loop_poles(self) -> NDArray[np.complex128]:
        """Continuous poles of ``m e'' = -C [e, e']`` (roots of ``s^2 + kd s + kp``)."""
        return np.roots([1.0, self.kd_z_1_s, self.kp_z_1_s2]).astype(np.complex128)


class BacksteppingPositionController:
    """Backstepping position loop in error coordinates (no state; pure function of its input).

    Parameters
    ----------
    params : BaselineParams
        Gains and limits.
    mass_kg : float
        Nominal vehicle mass (kg). Default 1.2.
    gravity_m_s2 : float
        Gravity (m/s^2). Default 9.81.
    """

    __slots__ = ("params", "mass_kg", "gravity_m_s2")

    def __init__(self, params: BaselineParams | None = None, *, mass_kg: float = 1.2, gravity_m_s2: float = 9.81) -> None:
        if not (math.isfinite(mass_kg) and mass_kg > 0.0):
            raise ValueError(f"mass_kg must be finite and > 0, got {mass_kg}")
        if not (math.isfinite(gravity_m_s2) and gravity_m_s2 > 0.0):
            raise ValueError(f"gravity_m_s2 must be finite and > 0, got {gravity_m_s2}")
        self.params = params if params is not None else BaselineParams()
        if not (self.params.min_accel_up_m_s2 < gravity_m_s2 < self.params.max_accel_up_m_s2):
            raise ValueError("gravity_m_s2 must lie between min_accel_up_m_s2 and max_accel_up_m_s2")
        self.mass_kg = float(mass_kg)
        self.gravity_m_s2 = float(gravity_m_s2)

    def z_channel(self) -> ZChannel:
        """The LTI z channel (gains, mass) for the nominal tracking system."""
        return ZChannel(self.mass_kg, self.gravity_m_s2, self.params.kp_z_1_s2, self.params.kd_z_1_s)

    def step(self, state: PaperState, ref: Reference) -> PositionCommand:
        """One evaluation of the position loop.

        Parameters
        ----------
        state : PaperState
            Measured state, paper frame (finite; the pipeline checks).
        ref : Reference
            Reference, paper frame.

        Returns
        -------
        PositionCommand
        """
        p, (x, y, z), (vx, vy, vz), (rx, ry, rz), (rvx, rvy, rvz), (rax, ray, raz) = (
            self.params, state.pos_m, state.vel_m_s, ref.pos_m, ref.vel_m_s, ref.accel_m_s2)
        u_bar, phi, theta, ex, ey, ez, evx, evy, evz, tilt_limited, accel_limited = backstep_math(
            p.kp_xy_1_s2, p.kd_xy_1_s, p.kp_z_1_s2, p.kd_z_1_s, p.min_accel_up_m_s2, p.max_accel_up_m_s2,
            p.max_tilt_rad, self.mass_kg, self.gravity_m_s2, x, y, z, vx, vy, vz, state.yaw_rad,
            rx, ry, rz, rvx, rvy, rvz, rax, ray, raz)
        return PositionCommand(
            u_bar_n=u_bar,
            roll_sp_rad=phi,
            pitch_sp_rad=theta,
            yaw_sp_rad=ref.yaw_rad,
            e_pos_m=(ex, ey, ez),
            e_vel_m_s=(evx, evy, evz),
            tilt_limited=tilt_limited,
            accel_limited=accel_limited,
        )


def backstep_math(kp_xy, kd_xy, kp_z, kd_z, min_accel_up, max_accel_up, max_tilt, mass, gravity,
                  x, y, z, vx, vy, vz, yaw, rx, ry, rz, rvx, rvy, rvz, rax, ray, raz):
    """:meth:`BacksteppingPositionController.step` on floats (gains as in :class:`BaselineParams`,
    state and reference in the paper frame).

    Returns ``(u_bar_n, phi, theta, ex, ey, ez, evx, evy, evz, tilt_limited, accel_limited)``.
    Plain arithmetic, so numba compiles the same source for the control step
    (:data:`backstep_kernel`).
    """
    ex = rx - x
    ey = ry - y
    ez = rz - z
    evx = rvx - vx
    evy = rvy - vy
    evz = rvz - vz

    accel_up = gravity + raz + kp_z * ez + kd_z * evz
    accel_limited = False
    if accel_up < min_accel_up:
        accel_up, accel_limited = min_accel_up, True
    elif accel_up > max_accel_up:
        accel_up, accel_limited = max_accel_up, True

    ax = rax + kp_xy * ex + kd_xy * evx
    ay = ray + kp_xy * ey + kd_xy * evy
    cpsi, spsi = math.cos(yaw), math.sin(yaw)
    theta = (ax * cpsi + ay * spsi) / accel_up
    phi = (ax * spsi - ay * cpsi) / accel_up
    tilt = math.sqrt(phi * phi + theta * theta)
    tilt_limited = tilt > max_tilt
    if tilt_limited:
        scale = max_tilt / tilt
        phi *= scale
        theta *= scale
    return mass * accel_up, phi, theta, ex, ey, ez, evx, evy, evz, tilt_limited, accel_limited


#: :func:`backstep_math` compiled for the control step's kernels.
backstep_kernel = kernel(backstep_math)
