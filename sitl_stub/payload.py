"""Gripper and box: the grasp/release transient as an external force on the vehicle.

The paper treats the box as an external disturbance on the drone (Sec. 2), and so does the stub:
once grasped, the box pulls the vehicle down (NED +z) with ``m_box g * fraction(t)``, where the
fraction rises from 0 to 1 over ``transient_s`` after a grab (the box lifting off the shelf) and
falls back to 0 over ``transient_s`` after a release. Optionally (``PayloadParams.mass_adds_inertia``)
the attached fraction of the box's mass also adds to the vehicle's translational inertia.

The world can be less tidy than that (all in :class:`sitl_stub.params.PayloadParams`):

* ``onset_delay_s`` / ``release_delay_s``: the gripper acts that long after the command; the
  ramp starts then (the force is exactly the undelayed one shifted by the delay).
* ``shape``: the ramp's shape, ``smoothstep`` (the default, C1), ``linear``, ``exponential``
  (``1 - exp(-3 t / transient_s)``: 95 % at ``transient_s``) or ``strap``.
* ``strap``: the box hangs on an elastic strap (spring ``strap_stiffness_n_m``, damper
  ``strap_damping_n_s_m``, acting only while stretched) and is a point mass with its own vertical
  state. From the gripper's onset the shelf's support of the box fades over ``transient_s``
  (smoothstep); the box sags into the strap, lifts off and bounces. The vehicle feels the strap's
  tension; a release cuts the strap at once (the box falls away).
* ``missed_grasp``: the gripper reports grabbing but no box attaches (force stays 0).

:func:`load_fraction` is the one definition of the default shape: the paper's output disturbance
profile ``d_out(t)`` used by perception and models is built from the same function. The stub
alone knows the true box mass; nothing else reads it.
"""

from __future__ import annotations

import math

import numpy as np

from mavkit.jit import kernel

__all__ = ["SHAPES", "load_fraction", "Gripper"]

#: Load shapes, in the order of their kernel codes.
SHAPES = ("smoothstep", "linear", "exponential", "strap")
SHAPE_SMOOTHSTEP, SHAPE_LINEAR, SHAPE_EXPONENTIAL, SHAPE_STRAP = range(4)

# Payload array layout for the kernel (sitl_stub.sim).
# The PL_P* slots hold the ramp before the last event (in force until that event, which a gripper
# delay may put after the command).
(PL_F0, PL_F1, PL_T_EVENT, PL_TRANSIENT, PL_M0, PL_M1, PL_SHAPE, PL_T_ATTACH, PL_T_DETACH, PL_BOX_MASS,
 PL_K, PL_C, PL_L0, PL_PF0, PL_PF1, PL_PT_EVENT, PL_PM0, PL_PM1) = range(18)
N_PAY = 18
# Box state for the strap (kernel): initialised flag, NED z (m), NED vz (m/s), tension (N), support (N).
BX_ON, BX_Z, BX_VZ, BX_T, BX_SUPPORT = range(5)
N_BOX = 5


def _fraction_math(t_since_event_s: float, transient_s: float) -> float:
    # C1 smoothstep of the clipped normalised time: 0 before the event, 1 after transient_s.
    u = t_since_event_s / transient_s
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


def _shape_math(t_since_event_s: float, transient_s: float, shape: float) -> float:
    # The ramp of a load shape (the strap's support fade uses the smoothstep).
    if shape == 1.0:  # linear
        u = t_since_event_s / transient_s
        return 0.0 if u <= 0.0 else (1.0 if u >= 1.0 else u)
    if shape == 2.0:  # exponential, 95 % at transient_s
        u = t_since_event_s / transient_s
        return 0.0 if u <= 0.0 else 1.0 - math.exp(-3.0 * u)
    u = t_since_event_s / transient_s  # smoothstep (the same arithmetic as _fraction_math)
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return u * u * (3.0 - 2.0 * u)


#: The same functions compiled for the physics kernel (identical arithmetic).
fraction_kernel = kernel(_fraction_math)
shape_kernel = kernel(_shape_math)

_fraction_vec = np.vectorize(_fraction_math, otypes=[np.float64])


def load_fraction(t_since_event_s, transient_s: float):
    """Fraction of the box's weight carried ``t_since_event_s`` after a grab.

    A C1 smoothstep: ``f(u) = 3u^2 - 2u^3`` with ``u = clip(t / transient_s, 0, 1)``; zero
    slope at both ends, ``f = 0.5`` at half the transient. For a release use ``1 - f``.

    Parameters
    ----------
    t_since_event_s : float or array_like
        Time since the grab, s (negative: before it, fraction 0).
    transient_s : float
        Length of the ramp, s (> 0).

    Returns
    -------
    float or numpy.ndarray
        In [0, 1], same shape as ``t_since_event_s``.

    Raises
    ------
    ValueError
        If ``transient_s`` is not a positive finite number or a time is NaN.
    """
    transient_s = float(transient_s)
    if not (math.isfinite(transient_s) and transient_s > 0.0):
        raise ValueError(f"transient_s must be a positive finite number, got {transient_s!r}")
    if np.ndim(t_since_event_s) == 0:
        t = float(t_since_event_s)
        if math.isnan(t):
            raise ValueError("t_since_event_s is NaN")
        return _fraction_math(t, transient_s)
    t_arr = np.asarray(t_since_event_s, dtype=np.float64)
    if np.isnan(t_arr).any():
        raise ValueError("t_since_event_s contains NaN")
    return _fraction_vec(t_arr, transient_s)


class Gripper:
    """Grasp state and the box force it produces.

    For the ramp shapes the force is ``F(t) = F0 + (F1 - F0) * ramp(t - t_event)`` from the force
    at the last event to the target (``m_box g`` after a grab, 0 after a release), with
    ``t_event`` the command time plus the onset (or release) delay, so a release in the middle of
    a grasp transient starts from the force reached. For the strap the force is the strap's
    tension, integrated by the physics kernel (:meth:`force_n` then returns NaN: read the
    simulator's ``payload_force_n``).

    Parameters
    ----------
    default_mass_kg : float
        Mass used when :meth:`grab` is called without one, kg.
    transient_s : float
        Ramp length, s.
    gravity_m_s2 : float
        g, m/s^2.
    shape : str
        One of :data:`SHAPES`.
    onset_delay_s, release_delay_s : float
        Gripper delays after the grab / release commands, s (>= 0).
    missed_grasp : bool
        A grab reports success but attaches nothing.
    """

    def __init__(self, default_mass_kg: float, transient_s: float, gravity_m_s2: float, *,
                 shape: str = "smoothstep", onset_delay_s: float = 0.0, release_delay_s: float = 0.0,
                 missed_grasp: bool = False) -> None:
        if shape not in SHAPES:
            raise ValueError(f"shape must be one of {', '.join(SHAPES)}, got {shape!r}")
        for name, v in (("onset_delay_s", onset_delay_s), ("release_delay_s", release_delay_s)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        self._default_mass_kg = float(default_mass_kg)
        self._transient_s = float(transient_s)
        self._g = float(gravity_m_s2)
        self.shape = shape
        self.shape_code = float(SHAPES.index(shape))
        self.onset_delay_s = float(onset_delay_s)
        self.release_delay_s = float(release_delay_s)
        self.missed_grasp = bool(missed_grasp)
        self.attached = False
        self.mass_kg = 0.0
        self.force_start_n = 0.0
        self.force_target_n = 0.0
        self.mass_start_kg = 0.0
        self.mass_target_kg = 0.0
        self.event_time_s = 0.0
        #: The ramp before the last event, (F0, F1, t_event, m0, m1): in force until ``event_time_s``.
        self.previous = (0.0, 0.0, 0.0, 0.0, 0.0)
        #: Strap: when the strap takes the box and when it is cut (inf: not scheduled), s.
        self.attach_time_s = math.inf
        self.detach_time_s = math.inf
        self.box_mass_kg = 0.0

    @property
    def transient_s(self) -> float:
        """Ramp length, s."""
        return self._transient_s

    @property
    def is_strap(self) -> bool:
        """Whether the box hangs on the elastic strap (force from the kernel's box state)."""
        return self.shape == "strap"

    def _ramp(self, time_s: float) -> tuple[float, float]:
        """(force N, mass kg) of the ramp in force at ``time_s``."""
        if time_s < self.event_time_s:  # the event is still pending: the previous ramp goes on
            f0, f1, t_ev, m0, m1 = self.previous
        else:
            f0, f1, t_ev, m0, m1 = (self.force_start_n, self.force_target_n, self.event_time_s,
                                    self.mass_start_kg, self.mass_target_kg)
        u = _shape_math(time_s - t_ev, self._transient_s, self.shape_code)
        return f0 + (f1 - f0) * u, m0 + (m1 - m0) * u

    def force_n(self, time_s: float) -> float:
        """Box force along NED +z (down) at ``time_s``, N (NaN for the strap: see the class)."""
        if self.is_strap:
            return math.nan
        return self._ramp(time_s)[0]

    def carried_mass_kg(self, time_s: float) -> float:
        """Box mass currently hanging on the vehicle (same ramp as the force), kg."""
        return self._ramp(time_s)[1]

    def grab(self, time_s: float, payload_mass_kg: float | None = None) -> None:
        """Close the gripper on a box at ``time_s``; its weight builds up after the onset delay.

        Raises
        ------
        ValueError
            If the mass is negative or not finite (state unchanged).
        """
        mass = self._default_mass_kg if payload_mass_kg is None else float(payload_mass_kg)
        if not (math.isfinite(mass) and mass >= 0.0):
            raise ValueError(f"payload_mass_kg must be a finite number >= 0, got {payload_mass_kg!r}")
        real = 0.0 if self.missed_grasp else mass
        t_event = time_s + self.onset_delay_s
        self._start_ramp(t_event, real)
        if self.is_strap and real > 0.0:
            self.attach_time_s = t_event
            self.detach_time_s = math.inf
            self.box_mass_kg = real
        self.attached = True
        self.mass_kg = mass

    def release(self, time_s: float) -> None:
        """Open the gripper at ``time_s``; the load falls off after the release delay."""
        t_event = time_s + self.release_delay_s
        self._start_ramp(t_event, 0.0)
        if self.is_strap and math.isfinite(self.attach_time_s):
            self.detach_time_s = t_event
        self.attached = False
        self.mass_kg = 0.0

    def _start_ramp(self, t_event_s: float, target_mass_kg: float) -> None:
        f_start, m_start = self._ramp(t_event_s)
        self.previous = (self.force_start_n, self.force_target_n, self.event_time_s, self.mass_start_kg,
                         self.mass_target_kg)
        self.force_start_n = f_start
        self.mass_start_kg = m_start
        self.mass_target_kg = target_mass_kg
        self.force_target_n = target_mass_kg * self._g
        self.event_time_s = t_event_s


@kernel
def ramp_load(t, pay):
    """Box force (N, NED down) and added mass (kg) of the ramp shapes at ``t`` (kernel)."""
    if t < pay[PL_T_EVENT]:  # the last event is still pending (gripper delay)
        frac = shape_kernel(t - pay[PL_PT_EVENT], pay[PL_TRANSIENT], pay[PL_SHAPE])
        return (pay[PL_PF0] + (pay[PL_PF1] - pay[PL_PF0]) * frac,
                pay[PL_PM0] + (pay[PL_PM1] - pay[PL_PM0]) * frac)
    frac = shape_kernel(t - pay[PL_T_EVENT], pay[PL_TRANSIENT], pay[PL_SHAPE])
    return (pay[PL_F0] + (pay[PL_F1] - pay[PL_F0]) * frac,
            pay[PL_M0] + (pay[PL_M1] - pay[PL_M0]) * frac)


@kernel
def strap_step(t, dt, z_d, vz_d, g, pay, box):
    """Strap tension (N, >= 0, pulling the vehicle down) over the step from ``t``; advances the box.

    Attaches the box at ``PL_T_ATTACH`` (slack, at the strap's rest length below the vehicle,
    moving with it) and cuts the strap at ``PL_T_DETACH``. The tension is evaluated at the step's
    start and held over it for both bodies, so the pair's momentum changes only by gravity and
    the shelf's support (which fades over the transient from the attach time). The box is
    advanced by semi-implicit Euler.
    """
    if t < pay[PL_T_ATTACH] or t >= pay[PL_T_DETACH]:
        box[BX_ON] = 0.0
        box[BX_T] = 0.0
        box[BX_SUPPORT] = 0.0
        return 0.0
    m_b = pay[PL_BOX_MASS]
    if box[BX_ON] == 0.0:
        box[BX_ON] = 1.0
        box[BX_Z] = z_d + pay[PL_L0]
        box[BX_VZ] = vz_d
    stretch = box[BX_Z] - z_d - pay[PL_L0]
    tension = 0.0
    if stretch > 0.0:
        tension = pay[PL_K] * stretch + pay[PL_C] * (box[BX_VZ] - vz_d)
        if tension < 0.0:
            tension = 0.0
    support = m_b * g * (1.0 - fraction_kernel(t - pay[PL_T_ATTACH], pay[PL_TRANSIENT]))
    box[BX_VZ] += dt * (m_b * g - support - tension) / m_b
    box[BX_Z] += dt * box[BX_VZ]
    box[BX_T] = tension
    box[BX_SUPPORT] = support
    return tension
