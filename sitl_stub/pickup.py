"""The pickup world: the box as a body on its shelf, the gripper's link, the drop-off surface.

The paper's scenario (:mod:`sitl_stub.payload`) puts the box's weight on a clock started by the
grasp command. In the pickup scenario (``StubParams.scenario = "pickup"``) the box is a point
mass with its own vertical state, resting on a support surface; the vehicle feels it only
through the gripper's link, and only once the jaws have closed:

* **support** (unilateral penalty contact): under the box is the pick shelf (top at
  ``shelf_height_m``, a square of half side ``surface_half_size_m`` about the pick point), the
  drop-off shelf (``drop_surface = "shelf"``, top at ``drop_height_m`` about the drop point) or
  the floor (height 0). With ``pen`` the box's penetration into the surface under it (m, > 0
  in contact) the support pushes up with ``max(k_s pen + c_s vz, 0)`` (``vz`` NED, down
  positive): it never pulls. The box starts at rest on the pick shelf (``pen = m g / k_s``).
* **snag** (optional, ``snag_force_n > 0``): the box is wedged. A unilateral anchor spring of the
  support's stiffness and damping holds it down against being lifted off the shelf's top (where
  the support has let go), with a force of at most ``snag_force_n``; when the force needed exceeds that, the snag breaks
  for good.
* **link**: the jaws close ``close_time_s`` after the grab command. At that instant the gripper
  takes the box if it is within reach (horizontally within ``surface_half_size_m`` of the
  vehicle, and the vertical separation within ``grasp_reach_m`` of ``grip_offset_m``) and the
  world has no ``missed_grasp``; otherwise the jaws close on nothing. The link's rest length is
  the separation at closing (a ``jaw`` holds the box where it found it; a ``strap`` adds
  ``strap_slack_m`` of slack). ``jaw``: a bilateral spring-damper (stiff); ``strap``: the same,
  tension only, zero while slack. The link is gone ``open_time_s`` after the release command.
  While linked, the box moves horizontally with the vehicle.
* **what is recorded** (truth, never sent to the companion except by a load cell): the link's
  tension, the support's and the snag's forces, the lift-off time (the box more than
  ``LIFTOFF_CLEARANCE_M`` above the surface it rested on, with the link holding it) and the
  box's first touchdown after it has risen ``TOUCHDOWN_ARMED_M`` clear (time, downward speed,
  height of the surface).

Coupling: the link's tension ``T`` (positive: stretched) pulls the vehicle down (NED +z) and the
box up, evaluated at the start of each physics step and held over it for both bodies, so the
momentum of vehicle + box changes only by gravity, thrust, drag, support and snag. The box is
advanced by semi-implicit Euler, as the strap of the paper's scenario.

Array layout: the parameters and the close/open events follow the paper payload's slots in the
same ``pay`` array (``PK_*``), the box's state is the ``box`` array (``BX_*``); the physics kernel
is :func:`pickup_step`, called by ``sitl_stub.sim._run`` when ``pay[PK_SCENARIO]`` is 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mavkit.config import ConfigError, check_ranges, param
from mavkit.jit import kernel
from sitl_stub import payload as pl

__all__ = ["PickupParams", "LoadCellParams", "PickupTruth", "pickup_step", "box_force_kernel", "pack_pickup",
           "rest_box", "LIFTOFF_CLEARANCE_M", "N_PAY_ALL", "N_BOX_ALL"]

#: Height above its surface at which a linked box counts as lifted off, m.
LIFTOFF_CLEARANCE_M = 0.002

# pay slots after the paper payload's (sitl_stub.payload.PL_*).
(PK_SCENARIO, PK_MASS, PK_K_S, PK_C_S, PK_SHELF_UP, PK_PICK_N, PK_PICK_E, PK_DROP_UP, PK_DROP_N, PK_DROP_E,
 PK_DROP_SHELF, PK_HALF, PK_STRAP, PK_K_L, PK_C_L, PK_SLACK, PK_OFFSET, PK_REACH, PK_SNAG, PK_MISSED,
 PK_T_CLOSE, PK_T_OPEN) = range(pl.N_PAY, pl.N_PAY + 22)
N_PAY_ALL = pl.N_PAY + 22
# box slots after the strap's (sitl_stub.payload.BX_*): whether the box rests initialised (BX_ON),
# z, vz, the link's tension (BX_T) and the support (BX_SUPPORT) are shared.
(BX_N, BX_E, BX_LINK, BX_TRIED, BX_L0, BX_SNAG, BX_BROKEN, BX_ANCHOR, BX_LIFTOFF_T, BX_TOUCH_T, BX_TOUCH_V,
 BX_TOUCH_UP, BX_REST_UP, BX_CLEAR) = range(pl.N_BOX, pl.N_BOX + 14)
N_BOX_ALL = pl.N_BOX + 14
#: Height above its surface a lifted box must reach before a contact counts as its touchdown, m.
TOUCHDOWN_ARMED_M = 0.05


@dataclass(frozen=True)
class PickupParams:
    """The pickup world (``[pickup]`` in the stub's TOML; used when ``scenario = "pickup"``).

    The box's mass is ``[payload] mass_kg`` (or the ``--payload-mass-kg`` of the stub). Positions
    are NED (north, east) of the surfaces' centres; heights are up from the floor.

    Attributes
    ----------
    shelf_height_m : float
        Top of the pick shelf the box rests on. Default 0.7, range [0, 5], m.
    pick_north_m, pick_east_m : float
        Centre of the pick shelf. Default 1.0 and 1.0 (the paper's hover point), range [-100, 100], m.
    drop_surface : {"shelf", "floor"}
        What is under the drop point: a shelf of ``drop_height_m`` or the floor. Default "shelf".
    drop_height_m : float
        Top of the drop-off shelf. Default 0.7, range [0, 5], m.
    drop_north_m, drop_east_m : float
        Centre of the drop-off surface. Default 1.0 and 2.0, range [-100, 100], m.
    surface_half_size_m : float
        Half side of each shelf's square top; also the gripper's horizontal reach. Default 0.3,
        range (0, 10], m.
    support_stiffness_n_m : float
        Penalty stiffness of every support (and of the snag). Default 10000, range [100, 1e6], N/m.
    support_damping_n_s_m : float
        Penalty damping of every support (and of the snag). Default 40, range [0, 1e4], N s/m.
    link : {"jaw", "strap"}
        The gripper's link to the box. Default "jaw".
    jaw_stiffness_n_m, jaw_damping_n_s_m : float
        ``jaw`` (bilateral). Defaults 5000 and 20; ranges [100, 1e5] N/m and [0, 1000] N s/m
        (real jaws: 2000-10000 N/m).
    strap_stiffness_n_m, strap_damping_n_s_m : float
        ``strap`` (tension only). Defaults 585 and 21 (Drake's tether); ranges [10, 1e5] N/m and
        [0, 1000] N s/m (real straps: 300-1000 N/m).
    strap_slack_m : float
        ``strap``: slack at closing. Default 0.02, range [0, 2], m.
    close_time_s : float
        Grab command -> jaws closed (the link exists). Default 0.5, range [0, 5], s (worlds: 0.2-0.8).
    open_time_s : float
        Release command -> jaws open (the link is gone). Default 0.3, range [0, 5], s (worlds: 0.1-0.5).
    grip_offset_m : float
        Vertical distance from the vehicle's origin down to the box's bottom when the gripper
        holds it as designed. Default 0.3, range [0, 5], m.
    grasp_reach_m : float
        The jaws take the box if the separation at closing is within this of ``grip_offset_m``.
        Default 0.05, range [0, 1], m.
    snag_force_n : float
        Largest force the snag holds the box down with (0: no snag). Default 0, range [0, 1000], N.
    missed_grasp : bool
        The jaws close on nothing whatever the geometry. Default false.
    """

    shelf_height_m: float = param(0.7, "m", 0.0, 5.0)
    pick_north_m: float = param(1.0, "m", -100.0, 100.0)
    pick_east_m: float = param(1.0, "m", -100.0, 100.0)
    drop_surface: Literal["shelf", "floor"] = "shelf"
    drop_height_m: float = param(0.7, "m", 0.0, 5.0)
    drop_north_m: float = param(1.0, "m", -100.0, 100.0)
    drop_east_m: float = param(2.0, "m", -100.0, 100.0)
    surface_half_size_m: float = param(0.3, "m", 0.0, 10.0, lo_open=True)
    support_stiffness_n_m: float = param(10000.0, "N/m", 100.0, 1e6)
    support_damping_n_s_m: float = param(40.0, "N s/m", 0.0, 1e4)
    link: Literal["jaw", "strap"] = "jaw"
    jaw_stiffness_n_m: float = param(5000.0, "N/m", 100.0, 1e5)
    jaw_damping_n_s_m: float = param(20.0, "N s/m", 0.0, 1000.0)
    strap_stiffness_n_m: float = param(585.0, "N/m", 10.0, 1e5)
    strap_damping_n_s_m: float = param(21.0, "N s/m", 0.0, 1000.0)
    strap_slack_m: float = param(0.02, "m", 0.0, 2.0)
    close_time_s: float = param(0.5, "s", 0.0, 5.0)
    open_time_s: float = param(0.3, "s", 0.0, 5.0)
    grip_offset_m: float = param(0.3, "m", 0.0, 5.0)
    grasp_reach_m: float = param(0.05, "m", 0.0, 1.0)
    snag_force_n: float = param(0.0, "N", 0.0, 1000.0)
    missed_grasp: bool = False

    def __post_init__(self) -> None:
        check_ranges(self, prefix="pickup.")
        if self.link not in ("jaw", "strap"):
            raise ConfigError(f"pickup.link = {self.link!r} is not one of jaw, strap")
        if self.drop_surface not in ("shelf", "floor"):
            raise ConfigError(f"pickup.drop_surface = {self.drop_surface!r} is not one of shelf, floor")


@dataclass(frozen=True)
class LoadCellParams:
    """A load-sensing airframe: WINCH_STATUS (9005) streams the link's tension (``[load_cell]``).

    Off by default: most airframes have none. Only the pickup scenario has a link to measure.

    Attributes
    ----------
    enabled : bool
        Stream WINCH_STATUS. Default false.
    rate_hz : float
        Stream rate. Default 20, range (0, 200], Hz.
    delay_s : float
        Age of the tension a message carries (the sensor's and filter's delay). Default 0.05,
        range [0, 1], s.
    noise_kg : float
        Standard deviation of white noise added to each reading. Default 0.0, range [0, 10], kg.
    """

    enabled: bool = False
    rate_hz: float = param(20.0, "Hz", 0.0, 200.0, lo_open=True)
    delay_s: float = param(0.05, "s", 0.0, 1.0)
    noise_kg: float = param(0.0, "kg", 0.0, 10.0)

    def __post_init__(self) -> None:
        check_ranges(self, prefix="load_cell.")


@dataclass(frozen=True)
class PickupTruth:
    """The pickup world's truth now (NED; forces in N; times s since boot, NaN: not happened).

    Attributes
    ----------
    box_pos_d_m, box_vel_d_m_s : float
        The box bottom's height (NED down) and its vertical speed.
    linked : bool
        The jaws hold the box.
    link_tension_n, support_n, snag_n : float
        Link tension (positive: pulling the vehicle down), support and snag forces on the box.
    snag_broken : bool
    grasped : bool
        The jaws took the box when they last closed (it was within reach and the grasp not missed).
    lift_off_s : float
        When the box left the surface it rested on, hanging on the link.
    touchdown_s, touchdown_speed_m_s, touchdown_surface_m : float
        The box's first touchdown after lift-off: time, downward speed, height of the surface.
    """

    box_pos_d_m: float
    box_vel_d_m_s: float
    linked: bool
    link_tension_n: float
    support_n: float
    snag_n: float
    snag_broken: bool
    grasped: bool
    lift_off_s: float
    touchdown_s: float
    touchdown_speed_m_s: float
    touchdown_surface_m: float


def pack_pickup(p: PickupParams, box_mass_kg: float, pay: np.ndarray) -> None:
    """Write the pickup world's parameters into ``pay`` (no event: the jaws open)."""
    pay[PK_SCENARIO] = 1.0
    pay[PK_MASS] = box_mass_kg
    pay[PK_K_S] = p.support_stiffness_n_m
    pay[PK_C_S] = p.support_damping_n_s_m
    pay[PK_SHELF_UP] = p.shelf_height_m
    pay[PK_PICK_N] = p.pick_north_m
    pay[PK_PICK_E] = p.pick_east_m
    pay[PK_DROP_UP] = p.drop_height_m
    pay[PK_DROP_N] = p.drop_north_m
    pay[PK_DROP_E] = p.drop_east_m
    pay[PK_DROP_SHELF] = 1.0 if p.drop_surface == "shelf" else 0.0
    pay[PK_HALF] = p.surface_half_size_m
    strap = p.link == "strap"
    pay[PK_STRAP] = 1.0 if strap else 0.0
    pay[PK_K_L] = p.strap_stiffness_n_m if strap else p.jaw_stiffness_n_m
    pay[PK_C_L] = p.strap_damping_n_s_m if strap else p.jaw_damping_n_s_m
    pay[PK_SLACK] = p.strap_slack_m if strap else 0.0
    pay[PK_OFFSET] = p.grip_offset_m
    pay[PK_REACH] = p.grasp_reach_m
    pay[PK_SNAG] = p.snag_force_n
    pay[PK_MISSED] = 1.0 if p.missed_grasp else 0.0
    pay[PK_T_CLOSE] = math.inf
    pay[PK_T_OPEN] = math.inf


@kernel
def surface_up(n, e, pay):
    """Height (m, up) of the surface under the horizontal point (north ``n``, east ``e``)."""
    h = pay[PK_HALF]
    top = 0.0
    if abs(n - pay[PK_PICK_N]) <= h and abs(e - pay[PK_PICK_E]) <= h:
        top = pay[PK_SHELF_UP]
    if pay[PK_DROP_SHELF] != 0.0 and abs(n - pay[PK_DROP_N]) <= h and abs(e - pay[PK_DROP_E]) <= h:
        top = max(top, pay[PK_DROP_UP])
    return top


def rest_box(pay: np.ndarray, box: np.ndarray, gravity_m_s2: float) -> None:
    """Put the box at rest on the pick shelf (its weight compressing the support), unlinked."""
    box[:] = 0.0
    box[pl.BX_ON] = 1.0
    box[BX_N] = pay[PK_PICK_N]
    box[BX_E] = pay[PK_PICK_E]
    top = surface_up(pay[PK_PICK_N], pay[PK_PICK_E], pay)
    box[BX_REST_UP] = top
    box[pl.BX_Z] = -top + pay[PK_MASS] * gravity_m_s2 / pay[PK_K_S]
    box[pl.BX_SUPPORT] = pay[PK_MASS] * gravity_m_s2
    box[BX_ANCHOR] = -top  # the snag holds the box down once it would leave the shelf's top
    for i in (BX_LIFTOFF_T, BX_TOUCH_T, BX_TOUCH_V, BX_TOUCH_UP):
        box[i] = math.nan


@kernel
def pickup_step(t, dt, x, g, pay, box):
    """The link's force on the vehicle (N, NED +z) over the physics step from ``t``; advances the box.

    ``x`` is the vehicle's state (``sitl_stub.dynamics`` layout: NED position at 6, 8, 10 and
    velocity at 7, 9, 11). See the module docstring for the model.
    """
    z_v = x[10]
    vz_v = x[11]
    # the jaws open: the link is gone (the box keeps where it is)
    if box[BX_LINK] != 0.0 and t >= pay[PK_T_OPEN]:
        box[BX_LINK] = 0.0
    # the jaws close: take the box if it is within reach
    if box[BX_TRIED] == 0.0 and t >= pay[PK_T_CLOSE] and t < pay[PK_T_OPEN]:
        box[BX_TRIED] = 1.0
        box[BX_L0] = 0.0
        sep = box[pl.BX_Z] - z_v
        near = abs(box[BX_N] - x[6]) <= pay[PK_HALF] and abs(box[BX_E] - x[8]) <= pay[PK_HALF]
        if pay[PK_MISSED] == 0.0 and near and abs(sep - pay[PK_OFFSET]) <= pay[PK_REACH]:
            box[BX_LINK] = 1.0
            box[BX_L0] = sep + pay[PK_SLACK]
    linked = box[BX_LINK] != 0.0
    m_b = pay[PK_MASS]
    tension = 0.0
    if linked:
        box[BX_N] = x[6]
        box[BX_E] = x[8]
        stretch = box[pl.BX_Z] - z_v - box[BX_L0]
        if pay[PK_STRAP] == 0.0 or stretch > 0.0:
            tension = pay[PK_K_L] * stretch + pay[PK_C_L] * (box[pl.BX_VZ] - vz_v)
            if pay[PK_STRAP] != 0.0 and tension < 0.0:
                tension = 0.0
    top = surface_up(box[BX_N], box[BX_E], pay)
    pen = box[pl.BX_Z] + top  # NED down of the box minus that of the surface top
    support = 0.0
    if pen > 0.0:
        support = pay[PK_K_S] * pen + pay[PK_C_S] * box[pl.BX_VZ]
        if support < 0.0:
            support = 0.0
    snag = 0.0
    if pay[PK_SNAG] > 0.0 and box[BX_BROKEN] == 0.0:
        lifted = box[BX_ANCHOR] - box[pl.BX_Z]
        if lifted > 0.0:
            snag = pay[PK_K_S] * lifted - pay[PK_C_S] * box[pl.BX_VZ]
            if snag < 0.0:
                snag = 0.0
            if snag > pay[PK_SNAG]:
                box[BX_BROKEN] = 1.0
                snag = 0.0
    box[pl.BX_VZ] += dt * (m_b * g - support + snag - tension) / m_b
    box[pl.BX_Z] += dt * box[pl.BX_VZ]
    box[pl.BX_T] = tension
    box[pl.BX_SUPPORT] = support
    box[BX_SNAG] = snag
    clearance = -pen
    if linked and math.isnan(box[BX_LIFTOFF_T]) and clearance > LIFTOFF_CLEARANCE_M:
        box[BX_LIFTOFF_T] = t
    if not math.isnan(box[BX_LIFTOFF_T]) and clearance > TOUCHDOWN_ARMED_M:
        box[BX_CLEAR] = 1.0
    if box[BX_CLEAR] != 0.0 and math.isnan(box[BX_TOUCH_T]) and pen > 0.0:
        box[BX_TOUCH_T] = t
        box[BX_TOUCH_V] = box[pl.BX_VZ]
        box[BX_TOUCH_UP] = top
    return tension


@kernel
def box_force_kernel(t, pay, box):
    """The box's force on the vehicle now (N, NED +z) in either scenario (what the recorders write)."""
    if pay[PK_SCENARIO] != 0.0 or pay[pl.PL_SHAPE] == float(pl.SHAPE_STRAP):
        return box[pl.BX_T]
    return pl.ramp_load(t, pay)[0]


def truth_of(box: np.ndarray) -> PickupTruth:
    """The :class:`PickupTruth` of a box state array."""
    return PickupTruth(
        box_pos_d_m=float(box[pl.BX_Z]), box_vel_d_m_s=float(box[pl.BX_VZ]), linked=bool(box[BX_LINK]),
        link_tension_n=float(box[pl.BX_T]), support_n=float(box[pl.BX_SUPPORT]), snag_n=float(box[BX_SNAG]),
        snag_broken=bool(box[BX_BROKEN]), grasped=bool(box[BX_L0] != 0.0), lift_off_s=float(box[BX_LIFTOFF_T]), touchdown_s=float(box[BX_TOUCH_T]),
        touchdown_speed_m_s=float(box[BX_TOUCH_V]), touchdown_surface_m=float(box[BX_TOUCH_UP]))
