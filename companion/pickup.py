"""The pickup mission: the box taken from its shelf by the drone's own pull, carried, set down or dropped.

One state machine for every mode (pure: no I/O, no clock; stepped once per telemetry sample on
vehicle time, like :class:`companion.mission.DeliveryMission`, whose arming, take-off, plan,
landing and abort paths it keeps). After the plan (PLAN_READY), hovering at the pick height
above the box::

    HOVER -> GRAB (grab sent at grasp_at_s once the height is within approach_tol_m of the pick
                   height for approach_hold_s, or after approach_timeout_s; then waits for the
                   final ack and jaw_close_s)
          -> PULL (pull_s at the pick height: the link takes the load while the shelf holds the rest)
          -> LIFT (min-jerk rise of lift_height_m at a peak lift_speed_m_s, then settle)
          -> CARRY (min-jerk transit to the drop point at the carry height, then carry_hold_s)
          -> set_down: PLACE (descend at place_speed_m_s until touchdown is seen in the thrust)
                       -> RELEASE (release sent; waits for the final ack and jaw_open_s) -> CLIMB
             drop:     RELEASE (in hover)
          -> HOVER_AFTER (hover_after_s) -> LAND -> DISARM -> DONE

Safety, for every mode:

* **refused**: at the grasp, a box the companion predicts (``set_prediction``; else its expected
  mass) would need a hover thrust above ``1 - min_thrust_margin`` is not grabbed; the drone lands.
* **snag**: a pull or lift that stalls (the thrust held at ``stall_thrust_norm`` or more for
  ``stall_hold_s``, the height lagging the reference by ``stall_error_m``, or the load measured by
  a load cell above what the airframe carries with the margin) releases, climbs away and lands.
* **missed**: a settled lift whose thrust shows less than ``missed_load_fraction`` of the
  expected box's weight (or a load cell reading that little) carried nothing: the drone lands.

The label's check (``set_label``), at three moments, the first that refuses deciding:

* **before lift-off** (``label_early``): from the grab through the pull (the vehicle holding the
  pick height), while the vehicle is within ``label_early_rise_m`` above its height when the grab
  was sent, the load the gripper carries (the mean thrust's rise over ``label_early_span_s``
  ending ``label_early_delay_s`` before, or the load cell then) is at most the box's weight (the
  shelf carries the rest): above the declared mass by more than the label's tolerance plus
  ``label_early_margin_kg``, the box is heavier than its label, and the label is refused there
  (judged only while the measured height stays within ``label_early_still_m`` over the window:
  the thrust of a vehicle that moves also accelerates it; the motors' lag modelled:
  ``motor_time_constant_s``)
  (:func:`companion.perception.label.label_bound_check`, ``"at_least"``). A snag (below) is
  judged the same way on the load it held when the stall rule fired: a wedged box cannot be told
  from a heavier one, so a label under that load is refused, true or not. The lift is not judged
  early: there the thrust also accelerates the vehicle and the box, and the motors' lag puts the
  commanded thrust ahead of the load (judged in the lift, true labels were refused just after
  lift-off on the tuning seeds);
* **at lift-off**, by a pull plan that pulls with the declared mass (:meth:`PickupMission.bound_label`):
  the pull force at which the box left the shelf is at least its weight; under the declared mass
  by more than the tolerance, the box is lighter than its label (``"at_most"``);
* **hanging**: once the lift has settled, the load measured then (the thrust's rise, or the load
  cell) against the declared mass (:func:`companion.perception.label.label_consistent`), before
  the missed rule.

A label refused is handled like a wrong prediction: the mission's prediction falls back to
the CNN's class mass (``set_label``'s ``fallback_mass_kg``; none: ``expected_box_mass_kg``), the
missed rule judges against that, and a pull plan sees ``label_refused`` and withdraws the
feed-forward it built for the declared mass (feedback alone from then on; a plan that found the
box lighter itself keeps its lift-off level, a measurement). The flight goes on.

Touchdown on set-down (ArduPilot's payload-place rule, made steadier): the reference thrust is
the mean thrust over the ``touchdown_ref_s`` of settled hover just before the descent (ArduPilot
takes the lowest thrust over 2 s of the descent itself); once the descent's speed ramp is over,
touchdown is a thrust below ``touchdown_ratio`` of it for ``touchdown_hold_s`` (ArduPilot's 0.9
and 0.5 s). A descent ``place_max_descent_m`` below the believed contact height counts as
touchdown too, and so does a descent that lasted 3 s longer than that depth needs (both
reported as such).

How a mode pulls is the mode's business: a :class:`PullPlan` may add a feed-forward force in
any phase (the flight loop asks it each step with the phase and the time in it); feedback modes
supply none and fly the same references.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

from mavkit.config import ConfigError, check_ranges, param

from companion.control.baseline import Reference
from companion.mission import Action, DeliveryMission, MissionConfig, Phase, min_jerk

__all__ = ["LABEL_CHECK_OUTCOMES", "LABEL_CHECK_STAGES", "OUTCOMES", "PickupConfig", "PickupMission", "PullPlan"]

#: Flight outcomes of the pickup scenario.
OUTCOMES = ("delivered", "refused", "snag", "missed", "crashed", "aborted")

#: The label check's outcome per flight (:attr:`PickupMission.label_check_outcome`): no label was
#: read, the flight ended before the check (refused, snag, aborted), the load agreed with the
#: label, or it did not (the label refused).
LABEL_CHECK_OUTCOMES = ("no_label", "not_checked", "consistent", "refused")

#: Where the label check decided (:attr:`PickupMission.label_check_at`): before lift-off in the
#: grab or the pull (the load held, a lower bound), at the pull plan's lift-off (its pull, an
#: upper bound), at a snag (the load held), or on the hanging box.
LABEL_CHECK_STAGES = ("grab", "pull", "lift_off", "snag", "held")


class PullPlan(Protocol):
    """How a mode pulls: a feed-forward force it adds in the pickup's phases.

    The flight loop calls :meth:`pull_force_n` once per control step of a pickup flight with the
    mission's phase and the time spent in it (vehicle time, s); the value (N, paper sign: z up,
    the disturbance it compensates: a carried box is negative, as ``d_hat``) is added to the step's
    feed-forward ``d_f`` (``u1 = u_bar - d_hat - d_f``). The
    mission's context (predicted box mass, the phase's durations) is the mission's attributes.
    Feedback modes have no plan.
    """

    def pull_force_n(self, phase: Phase, time_in_phase_s: float, mission: "PickupMission") -> float:
        """The feed-forward force of this step, N."""


@dataclass(frozen=True)
class PickupConfig:
    """The pickup mission's geometry, timing and safety rules (the companion's belief).

    The pick point is the mission's ``target_enu_m``: the hover point above the box at the pick
    height (the believed shelf height plus the gripper's offset to the box's bottom).

    Attributes
    ----------
    lift_height_m : float
        Rise from the pick height to the carry height. Default 0.5, range (0, 3], m.
    lift_speed_m_s : float
        Peak climb speed of the min-jerk lift (it lasts 1.875 lift_height_m / lift_speed_m_s).
        Default 0.5, range (0, 3], m/s.
    pull_s : float
        Hover at the pick height between the jaws counted closed and the lift. Default 0.5,
        range [0, 10], s.
    approach_tol_m, approach_hold_s, approach_timeout_s : float
        The grab waits for the height to stay within ``approach_tol_m`` of the pick height for
        ``approach_hold_s`` (the jaws reach a few centimetres), at most ``approach_timeout_s`` after
        the grasp time. Defaults 0.02 m, 0.5 s, 10 s; ranges (0, 1] m, [0, 10] s, [0, 120] s.
    jaw_close_s, jaw_open_s : float
        Wait after the grab / release command before the jaws count as closed / open (besides
        the final ack). Defaults 0.8 and 0.5 (the slowest jaws of the worlds), range [0, 10], s.
    settle_tol_m, settle_s : float
        The box is held at the carry height when |z - z_ref| < settle_tol_m for settle_s after the
        lift. Defaults 0.02 m and 0.5 s; ranges (0, 1] m and (0, 10] s.
    settle_timeout_s : float
        The carry starts this long after the lift ended even if not settled. Default 3, range (0, 60], s.
    drop_enu_m : tuple of 2 float
        Horizontal position (ENU east, north) of the drop point. Default (2, 1), m.
    drop_height_m : float
        Believed height of the drop-off surface's top. Default 0.7, range [0, 5], m.
    grip_offset_m : float
        Believed distance from the vehicle's origin down to the held box's bottom. Default 0.3,
        range [0, 5], m.
    carry_s, carry_hold_s : float
        Transit time to the drop point and hover there before placing. Defaults 3.0 and 1.5,
        ranges (0, 60] and [0.5, 60], s.
    delivery : {"set_down", "drop"}
        Set the box down on the surface, or release it in hover. Default "set_down".
    place_speed_m_s : float
        Descent speed of the set-down. Default 0.25, range (0, 1.5], m/s.
    place_ramp_s : float
        Smooth start of the descent (its speed ramps in). Default 0.5, range (0, 5], s.
    place_max_descent_m : float
        Descent below the believed contact height after which touchdown is assumed. Default 0.15,
        range (0, 2], m.
    place_stop_error_m : float
        The descent's reference stops this far below the vehicle once the vehicle stops following
        it (the box resting on the surface): it is not pushed into it. Default 0.03, range (0, 1], m.
    touchdown_ratio, touchdown_hold_s, touchdown_ref_s : float
        Touchdown: thrust below ``touchdown_ratio`` times the hover thrust before the descent
        (mean over ``touchdown_ref_s``) for ``touchdown_hold_s``. Defaults 0.9, 0.5 s, 1.0 s;
        ranges (0, 1), (0, 5] s, (0, 5] s.
    climb_m, climb_s : float
        Climb after the release. Defaults 0.3 m and 1.5 s; ranges [0, 3] m and (0, 20] s.
    hover_after_s : float
        Hover after the release or climb before landing. Default 1.0, range [0, 60], s.
    expected_box_mass_kg : float
        The box's mass the companion expects without a prediction. Default 0.5, range [0, 50], kg.
    min_thrust_margin : float
        Fraction of full thrust that must remain at hover with the predicted box; otherwise
        ``refused``. Default 0.1, range [0, 1).
    stall_thrust_norm, stall_hold_s : float
        A pull or lift with the thrust at or above this for ``stall_hold_s`` stalled. Defaults
        0.97 and 0.3 s; ranges (0, 1] and (0, 10] s.
    stall_error_m : float
        A pull or lift with the height this far under the reference stalled. Default 0.3,
        range (0, 2], m.
    missed_load_fraction : float
        A settled lift carrying less than this fraction of the expected weight missed the box.
        Default 0.3, range [0, 1]; 0 turns the rule off (a load measured a little under zero is
        then not a miss: the lab's empty-gripper runs use it).
    gripper_link : {"jaw", "strap"}
        The vehicle's gripper link (what a pull plan assumes). Default "jaw".
    grab_hold : {"pick", "measured"}
        The height held from the grab through the pull: the pick height (``pick``, default), or the
        vehicle's measured height averaged over the approach's hold (``measured``: a gripper resting
        on a box that sits higher than believed is not pushed into it, and the support's push does
        not wind up in the loop's integrators).
    label_early : bool
        Check the label before lift-off too (module docstring). Default true.
    label_early_span_s : float
        The early check's thrust mean (of the thrust the motor model has made), s. Default 0.2,
        range (0, 2].
    label_early_rise_m : float
        The early check runs while the vehicle is within this above its height when the grab was
        sent. Default 0.01, range (0, 0.5], m.
    label_early_margin_kg : float
        Added to the label's tolerance in the early check (the thrust's rise also holds the
        loop's transients). Default 0.05, range [0, 1], kg.
    label_early_delay_s : float
        The early check's thrust mean (or load cell reading) ends this long before the step judged,
        so that it holds no thrust spent accelerating the vehicle and the box once the box has
        left (the height gate closes later than the lift-off). Default 0.1, range [0, 1], s.
    label_early_still_m : float
        The early check judges a step only if the measured height stayed within this over the
        check's window and up to the step (``label_early_span_s + label_early_delay_s``): a vehicle
        that moves spends thrust accelerating itself and the box. Default 0.006 (over the
        height's sensor noise in that time), range (0, 0.1], m.
    """

    lift_height_m: float = param(0.5, "m", 0.0, 3.0, lo_open=True)
    lift_speed_m_s: float = param(0.5, "m/s", 0.0, 3.0, lo_open=True)
    pull_s: float = param(0.5, "s", 0.0, 10.0)
    approach_tol_m: float = param(0.02, "m", 0.0, 1.0, lo_open=True)
    approach_hold_s: float = param(0.5, "s", 0.0, 10.0)
    approach_timeout_s: float = param(10.0, "s", 0.0, 120.0)
    jaw_close_s: float = param(0.8, "s", 0.0, 10.0)
    jaw_open_s: float = param(0.5, "s", 0.0, 10.0)
    settle_tol_m: float = param(0.02, "m", 0.0, 1.0, lo_open=True)
    settle_s: float = param(0.5, "s", 0.0, 10.0, lo_open=True)
    settle_timeout_s: float = param(3.0, "s", 0.0, 60.0, lo_open=True)
    drop_enu_m: tuple[float, float] = (2.0, 1.0)
    drop_height_m: float = param(0.7, "m", 0.0, 5.0)
    grip_offset_m: float = param(0.3, "m", 0.0, 5.0)
    carry_s: float = param(3.0, "s", 0.0, 60.0, lo_open=True)
    carry_hold_s: float = param(1.5, "s", 0.5, 60.0)
    delivery: Literal["set_down", "drop"] = "set_down"
    place_speed_m_s: float = param(0.25, "m/s", 0.0, 1.5, lo_open=True)
    place_ramp_s: float = param(0.5, "s", 0.0, 5.0, lo_open=True)
    place_max_descent_m: float = param(0.15, "m", 0.0, 2.0, lo_open=True)
    place_stop_error_m: float = param(0.03, "m", 0.0, 1.0, lo_open=True)
    touchdown_ratio: float = param(0.9, "1", 0.0, 1.0, lo_open=True, hi_open=True)
    touchdown_hold_s: float = param(0.5, "s", 0.0, 5.0, lo_open=True)
    touchdown_ref_s: float = param(1.0, "s", 0.0, 5.0, lo_open=True)
    climb_m: float = param(0.3, "m", 0.0, 3.0)
    climb_s: float = param(1.5, "s", 0.0, 20.0, lo_open=True)
    hover_after_s: float = param(1.0, "s", 0.0, 60.0)
    expected_box_mass_kg: float = param(0.5, "kg", 0.0, 50.0)
    min_thrust_margin: float = param(0.1, "1", 0.0, 1.0, hi_open=True)
    stall_thrust_norm: float = param(0.97, "1", 0.0, 1.0, lo_open=True)
    stall_hold_s: float = param(0.3, "s", 0.0, 10.0, lo_open=True)
    stall_error_m: float = param(0.3, "m", 0.0, 2.0, lo_open=True)
    missed_load_fraction: float = param(0.3, "1", 0.0, 1.0)
    gripper_link: Literal["jaw", "strap"] = "jaw"
    grab_hold: Literal["pick", "measured"] = "pick"
    label_early: bool = True
    label_early_span_s: float = param(0.2, "s", 0.0, 2.0, lo_open=True)
    label_early_rise_m: float = param(0.01, "m", 0.0, 0.5, lo_open=True)
    label_early_margin_kg: float = param(0.05, "kg", 0.0, 1.0)
    label_early_delay_s: float = param(0.1, "s", 0.0, 1.0)
    label_early_still_m: float = param(0.006, "m", 0.0, 0.1, lo_open=True)

    def __post_init__(self) -> None:
        check_ranges(self, prefix="pickup.")
        if len(self.drop_enu_m) != 2 or not all(math.isfinite(v) for v in self.drop_enu_m):
            raise ConfigError("pickup.drop_enu_m must be two finite numbers (ENU east, north; m)")
        if self.gripper_link not in ("jaw", "strap"):
            raise ConfigError(f"pickup.gripper_link = {self.gripper_link!r} is not one of jaw, strap")
        if self.grab_hold not in ("pick", "measured"):
            raise ConfigError(f"pickup.grab_hold = {self.grab_hold!r} is not one of pick, measured")
        if self.delivery not in ("set_down", "drop"):
            raise ConfigError(f"pickup.delivery = {self.delivery!r} is not one of set_down, drop")

    @property
    def lift_duration_s(self) -> float:
        """Length of the min-jerk lift (peak speed ``lift_speed_m_s``: 1.875 h / v), s."""
        return 1.875 * self.lift_height_m / self.lift_speed_m_s


class PickupMission(DeliveryMission):
    """The pickup mission (module docstring).

    Parameters
    ----------
    config : MissionConfig
        Take-off, plan, landing, geofence; ``target_enu_m`` is the pick point at the pick height.
        Its grasp time is when the grab is sent; its release and land times are not used.
    pickup : PickupConfig
    vehicle_mass_kg : float
        The companion's model of the vehicle's mass (loads from thrust), kg.
    hover_thrust_norm : float
        The companion's model of the no-box hover thrust (refusal before any hover is measured).
    motor_time_constant_s : float
        The companion's model of the motors' first-order lag, s (>= 0; default 0.03): the label's
        early check reads the load from the thrust the motors have made by then, not the thrust
        commanded (which leads it while the thrust rises).
    """

    def __init__(self, config: MissionConfig | None = None, pickup: PickupConfig | None = None, *,
                 vehicle_mass_kg: float = 1.2, hover_thrust_norm: float = 0.5,
                 motor_time_constant_s: float = 0.03) -> None:
        super().__init__(config)
        self.pickup = pickup or PickupConfig()
        self.vehicle_mass_kg = float(vehicle_mass_kg)
        self.model_hover_thrust_norm = float(hover_thrust_norm)
        if not (math.isfinite(motor_time_constant_s) and motor_time_constant_s >= 0.0):
            raise ConfigError(f"motor_time_constant_s must be >= 0 s, got {motor_time_constant_s!r}")
        self.motor_time_constant_s = float(motor_time_constant_s)
        self._made: list[tuple[float, float]] = []   # (mission time, thrust the motor model has made)
        self.predicted_box_mass_kg: float | None = None
        self.outcome = ""
        self._phase_t0_s = 0.0          # mission time the current phase started
        self._hold = self.config.target_enu_m   # the reference held in hold-type phases
        self._ack: dict[Action, float] = {}     # mission time of the final ack of GRAB / RELEASE
        self._sent: dict[Action, float] = {}
        self._thrust: list[tuple[float, float]] = []   # (mission time, thrust) of recent valid steps
        self._last_t = math.nan
        self._z = math.nan
        self._hover_before_grab = math.nan
        self._hover_before_place = math.nan
        self._low_thrust_since: float | None = None
        self._high_thrust_since: float | None = None
        self._settled_since: float | None = None
        self._approach_since: float | None = None
        self._load_cell_kg: float | None = None
        self._place_floor_m = -math.inf   # the set-down's reference stops here (m, up)
        #: Mission times of the pickup's events (s; NaN until they happen).
        self.times = {k: math.nan for k in ("grab", "pull", "lift", "held", "carry", "place", "touchdown",
                                            "release", "climb", "land")}
        self.touchdown_how = ""
        self._lift_s: float | None = None   # a pull plan's lift duration (``plan_lift``)
        self._z_hist: list[tuple[float, float]] = []   # (mission time, measured height) over the approach hold
        self.label_declared_kg: float | None = None   # the parcel label's declared mass (``set_label``)
        self._label_fallback_kg: float | None = None
        self._label_params = None
        #: The pull's verdict on the label (``companion.perception.label.LabelCheck``; None until checked).
        self.label_check = None
        #: When (mission time, s) and where (one of :data:`LABEL_CHECK_STAGES`) the verdict was made.
        self.label_check_at: tuple[float, str] | None = None
        self._z_grab0: float | None = None   # measured height when the grab was sent (the early check's gate)
        self._early_open = True              # the early check still runs (the gate not yet left)
        self._load_cell_hist: list[tuple[float, float]] = []   # (mission time, kg) of recent load cell readings
        self._z_early: list[tuple[float, float]] = []   # (mission time, height) over the early check's window

    # ------------------------------------------------------------------ inputs
    def set_prediction(self, box_mass_kg: float) -> None:
        """The box's predicted mass (from the photograph), kg: the refusal rule uses it."""
        if math.isfinite(box_mass_kg) and box_mass_kg >= 0.0:
            self.predicted_box_mass_kg = float(box_mass_kg)

    def set_label(self, declared_mass_kg: float, *, fallback_mass_kg: float | None = None,
                  params=None) -> None:
        """The parcel label's declared mass, checked against the load once the box hangs (module docstring).

        Parameters
        ----------
        declared_mass_kg : float
            The mass the label read off the photo declares, kg (> 0, finite).
        fallback_mass_kg : float, optional
            The prediction the mission falls back to if the label fails the check (the CNN's class
            mass, kg, >= 0). Default None: no prediction (``expected_box_mass_kg``).
        params : companion.perception.label.LabelCheckParams, optional
            The check's tolerances. Default: ``LabelCheckParams()`` (0.05 kg or 10 %).

        Raises
        ------
        ValueError
            A declared mass that is not positive and finite, or a fallback mass that is negative
            or not finite.
        """
        declared = float(declared_mass_kg)
        if not (math.isfinite(declared) and declared > 0.0):
            raise ValueError(f"declared_mass_kg must be a positive number, got {declared_mass_kg!r}")
        if fallback_mass_kg is not None and not (math.isfinite(float(fallback_mass_kg)) and fallback_mass_kg >= 0.0):
            raise ValueError(f"fallback_mass_kg must be finite and >= 0, got {fallback_mass_kg!r}")
        self.label_declared_kg = declared
        self._label_fallback_kg = None if fallback_mass_kg is None else float(fallback_mass_kg)
        self._label_params = params

    @property
    def label_refused(self) -> bool:
        """True once the pull's check found the load inconsistent with the label."""
        return self.label_check is not None and not self.label_check.consistent

    @property
    def label_check_outcome(self) -> str:
        """One of :data:`LABEL_CHECK_OUTCOMES`."""
        if self.label_declared_kg is None:
            return "no_label"
        if self.label_check is None:
            return "not_checked"
        return "consistent" if self.label_check.consistent else "refused"

    def label_check_record(self) -> dict | None:
        """The label check as a JSON-ready dict (None without a label): ``outcome`` (one of
        :data:`LABEL_CHECK_OUTCOMES`), ``declared_mass_kg`` (kg), and once checked
        ``measured_mass_kg``, ``error_kg`` (measured - declared) and ``tolerance_kg`` (kg; else None)."""
        if self.label_declared_kg is None:
            return None
        c = self.label_check
        at = self.label_check_at
        return {"outcome": self.label_check_outcome, "declared_mass_kg": self.label_declared_kg,
                "measured_mass_kg": None if c is None else c.measured_mass_kg,
                "error_kg": None if c is None else c.error_kg, "tolerance_kg": None if c is None else c.tolerance_kg,
                "bound": None if c is None else c.bound, "stage": None if at is None else at[1],
                "mission_s": None if at is None else at[0]}

    def _label_check_params(self):
        from companion.perception.label import LabelCheckParams

        return self._label_params if self._label_params is not None else LabelCheckParams()

    def _judge_label(self, check, t_vehicle_s: float, stage: str) -> None:
        """Keep a verdict on the label (None: no verdict yet); a refusal falls back (module docstring)."""
        if check is None:
            return
        self.label_check = check
        self.label_check_at = (self.mission_time_s(t_vehicle_s), stage)
        if check.consistent:
            return
        self.predicted_box_mass_kg = self._label_fallback_kg
        what = {"value": "carrying", "at_least": "carrying at least", "at_most": "the box left its shelf at"}[check.bound]
        self.events.append((t_vehicle_s, f"label refused ({stage}): {what} {check.measured_mass_kg:.2f} kg, "
                                         f"the label declares {self.label_declared_kg:.3f} kg "
                                         f"(tolerance {check.tolerance_kg:.2f} kg); expecting "
                                         f"{self.expected_mass_kg:.2f} kg, no feed-forward for the declared mass"))

    def _check_label(self, load_kg: float, t_vehicle_s: float) -> None:
        """The label's check on the load measured with the box hanging (module docstring)."""
        from companion.perception.label import label_consistent

        if self.label_declared_kg is None or self.label_check is not None or not math.isfinite(load_kg):
            return
        p = self._label_check_params()
        self._judge_label(label_consistent(self.label_declared_kg, load_kg * p.gravity_m_s2, p), t_vehicle_s, "held")

    def _check_label_early(self, t: float, t_vehicle_s: float, z_m: float) -> None:
        """Before lift-off: the load the gripper carries is at most the box's weight (module docstring)."""
        p = self.pickup
        if not (p.label_early and self._early_open) or self.label_declared_kg is None or self.label_check is not None:
            return
        if not math.isfinite(z_m):
            return
        if self._z_grab0 is None:
            self._z_grab0 = z_m
        if z_m - self._z_grab0 > p.label_early_rise_m:
            self._early_open = False   # the vehicle climbs: the box may hang now, and the thrust lifts it too
            return
        window_s = p.label_early_span_s + p.label_early_delay_s
        self._z_early.append((t, z_m))
        while self._z_early[0][0] < t - window_s:
            self._z_early.pop(0)
        if t - self.times["grab"] < window_s:
            return   # the window must lie after the grab was sent
        zs = [z for _, z in self._z_early]
        if max(zs) - min(zs) > p.label_early_still_m:
            return   # the vehicle moved in the window: its thrust also accelerated it (and the box)
        self._judge_load_held(t, t_vehicle_s, self.phase.value)

    def _check_label_snag(self, t: float, t_vehicle_s: float) -> None:
        """At a snag: the load held is at least what the label may declare (a wedged box and a heavier
        one look the same: a label under the load held is refused either way)."""
        if self.pickup.label_early and self.label_declared_kg is not None and self.label_check is None:
            self._judge_load_held(t, t_vehicle_s, "snag")

    def _judge_load_held(self, t: float, t_vehicle_s: float, stage: str) -> None:
        """The early checks' verdict: the load held (delayed, through the motor model) as a lower
        bound on the box's mass."""
        from companion.perception.label import label_bound_check

        p = self.pickup
        load = self._load_kg(t, p.label_early_span_s, p.label_early_delay_s, made=True)
        if math.isfinite(load):
            self._judge_label(label_bound_check(self.label_declared_kg, load, "at_least", self._label_check_params(),
                                                p.label_early_margin_kg), t_vehicle_s, stage)

    def bound_label(self, box_mass_at_most_kg: float) -> None:
        """A pull plan's bound on the box's mass at its lift-off (this step): the pull force, as a mass,
        at which the box left its shelf (kg). Refuses a label that declares more than that by more
        than the tolerance (module docstring); else nothing is decided."""
        from companion.perception.label import label_bound_check

        if (self.label_declared_kg is None or self.label_check is not None or not math.isfinite(box_mass_at_most_kg)
                or self.t0_vehicle_s is None or not math.isfinite(self._last_t)):
            return
        t_vehicle_s = self._last_t + self.t0_vehicle_s
        self._judge_label(label_bound_check(self.label_declared_kg, box_mass_at_most_kg, "at_most",
                                            self._label_check_params()), t_vehicle_s, "lift_off")

    def observe_load_cell(self, tension_kg: float) -> None:
        """The load cell's latest reading (WINCH_STATUS tension), kg."""
        if math.isfinite(tension_kg):
            self._load_cell_kg = float(tension_kg)
            if math.isfinite(self._last_t):   # kept from the first step on (for the delayed reading)
                self._load_cell_hist.append((self._last_t, self._load_cell_kg))
                while len(self._load_cell_hist) > 1 and self._load_cell_hist[1][0] < self._last_t - 1.0:
                    self._load_cell_hist.pop(0)

    def observe_control(self, t_vehicle_s: float, thrust_norm: float, valid: bool) -> None:
        """The thrust sent at this step (after the control step)."""
        t = self.mission_time_s(t_vehicle_s)
        if not (valid and math.isfinite(t) and math.isfinite(thrust_norm)):
            return
        made = float(thrust_norm)
        if self._made and self.motor_time_constant_s > 0.0:
            t_prev, u_prev = self._made[-1]
            made = u_prev + (1.0 - math.exp(-max(t - t_prev, 0.0) / self.motor_time_constant_s)) * (made - u_prev)
        self._thrust.append((t, float(thrust_norm)))
        self._made.append((t, made))
        horizon = max(self.pickup.touchdown_ref_s, self.pickup.settle_s, 1.0) + 0.5
        while self._thrust and self._thrust[0][0] < t - horizon:
            self._thrust.pop(0)
        while len(self._made) > 1 and self._made[0][0] < t - horizon:
            self._made.pop(0)

    def _mean_thrust(self, t: float, span_s: float, delay_s: float = 0.0, made: bool = False) -> float:
        """Mean thrust over ``[t - delay_s - span_s, t - delay_s]`` (mission time, s): the commanded
        thrust, or (``made``) the thrust the motor model has made."""
        t1 = t - delay_s
        vals = [v for tt, v in (self._made if made else self._thrust) if t1 - span_s <= tt <= t1]
        return sum(vals) / len(vals) if vals else math.nan

    def plan_lift(self, duration_s: float) -> None:
        """A pull plan's lift duration (at least the configured one; before the lift starts), s."""
        if self.phase is not Phase.LIFT and math.isfinite(duration_s) and duration_s > 0.0:
            self._lift_s = max(float(duration_s), self.pickup.lift_duration_s)

    # ------------------------------------------------------------------ derived
    @property
    def lift_duration_s(self) -> float:
        """The lift's duration: the configured one, or a pull plan's longer one (``plan_lift``), s."""
        return self.pickup.lift_duration_s if self._lift_s is None else self._lift_s

    @property
    def last_mission_time_s(self) -> float:
        """Mission time of the latest step (NaN before the first), s."""
        return self._last_t

    @property
    def pick_height_m(self) -> float:
        return self.config.target_enu_m[2]

    @property
    def carry_height_m(self) -> float:
        return self.pick_height_m + self.pickup.lift_height_m

    @property
    def expected_mass_kg(self) -> float:
        """The predicted box mass, or the expected one without a prediction, kg."""
        return self.pickup.expected_box_mass_kg if self.predicted_box_mass_kg is None else self.predicted_box_mass_kg

    def time_in_phase_s(self, t_vehicle_s: float) -> float:
        """Time spent in the current phase, s (vehicle time)."""
        return self.mission_time_s(t_vehicle_s) - self._phase_t0_s

    def hover_with_box_norm(self, box_mass_kg: float) -> float:
        """Hover thrust with a box, from the measured no-box hover (or the model), normalised."""
        base = self._hover_before_grab if math.isfinite(self._hover_before_grab) else self.model_hover_thrust_norm
        return base * (self.vehicle_mass_kg + box_mass_kg) / self.vehicle_mass_kg

    def _load_kg(self, t: float, span_s: float, delay_s: float = 0.0, made: bool = False) -> float:
        """The carried load, kg: the load cell's if there is one (its latest, or its reading
        ``delay_s`` ago), else from the thrust's rise (mean over ``span_s`` ending ``delay_s`` ago;
        ``made``: of the thrust the motor model has made)."""
        if self._load_cell_kg is not None:
            if delay_s <= 0.0:
                return self._load_cell_kg
            old = [kg for tt, kg in self._load_cell_hist if tt <= t - delay_s]
            return old[-1] if old else math.nan
        mean = self._mean_thrust(t, span_s, delay_s, made)
        if not (math.isfinite(mean) and math.isfinite(self._hover_before_grab)):
            return math.nan
        return self.vehicle_mass_kg * (mean / self._hover_before_grab - 1.0)

    # ------------------------------------------------------------------ references
    def reference(self, t_vehicle_s: float) -> Reference:
        ph = self.phase
        if ph not in (Phase.LIFT, Phase.CARRY, Phase.PLACE, Phase.CLIMB, Phase.GRAB, Phase.PULL, Phase.RELEASE,
                      Phase.HOVER_AFTER) or self.t0_vehicle_s is None:
            return super().reference(t_vehicle_s)
        p = self.pickup
        tau = self.time_in_phase_s(t_vehicle_s)
        x, y, z = self._hold
        if ph is Phase.LIFT:
            T = self.lift_duration_s
            s, ds, dds = min_jerk(tau / T)
            h = p.lift_height_m
            return Reference((x, y, z + h * s), (0.0, 0.0, h * ds / T), (0.0, 0.0, h * dds / (T * T)))
        if ph is Phase.CARRY:
            (x1, y1), T = p.drop_enu_m, p.carry_s
            s, ds, dds = min_jerk(tau / T)
            dx, dy = x1 - x, y1 - y
            return Reference((x + dx * s, y + dy * s, z), (dx * ds / T, dy * ds / T, 0.0),
                             (dx * dds / (T * T), dy * dds / (T * T), 0.0))
        if ph is Phase.PLACE:
            v, tr = p.place_speed_m_s, p.place_ramp_s
            if tau < tr:
                u = tau / tr
                ref = Reference((x, y, z - v * tr * (u ** 3 - 0.5 * u ** 4)), (0.0, 0.0, -v * u * u * (3.0 - 2.0 * u)),
                                (0.0, 0.0, -v * 6.0 * u * (1.0 - u) / tr))
            else:
                ref = Reference((x, y, z - v * (0.5 * tr + tau - tr)), (0.0, 0.0, -v))
            if ref.pos_m[2] <= self._place_floor_m:
                return Reference((x, y, self._place_floor_m))
            return ref
        if ph is Phase.CLIMB:
            T, h = p.climb_s, p.climb_m
            s, ds, dds = min_jerk(tau / T)
            return Reference((x, y, z + h * s), (0.0, 0.0, h * ds / T), (0.0, 0.0, h * dds / (T * T)))
        return Reference((x, y, z))

    def _enter(self, phase: Phase, t: float, t_vehicle_s: float, reason: str = "") -> None:
        """Go to ``phase`` holding the reference reached now (the start of the new phase's profile)."""
        self._hold = self.reference(t_vehicle_s).pos_m
        if phase is Phase.CLIMB and self.phase is Phase.RELEASE and math.isfinite(self._z):
            self._hold = (self._hold[0], self._hold[1], max(self._hold[2], self._z))
        self._phase_t0_s = t
        self._go(phase, t_vehicle_s, reason)

    # ------------------------------------------------------------------ the delivery
    def _deliver(self, t: float, t_vehicle_s: float, pos_enu_m: tuple[float, float, float]) -> list[Action]:
        p = self.pickup
        self._z = pos_enu_m[2]
        self._last_t = t
        self._z_hist.append((t, self._z))
        while self._z_hist and self._z_hist[0][0] < t - max(p.approach_hold_s, 0.1):
            self._z_hist.pop(0)
        actions: list[Action] = []
        ph = self.phase
        if ph is Phase.HOVER and self.plan_ready_s is not None and t >= self.grasp_at_s:
            near = abs(pos_enu_m[2] - self.pick_height_m) < p.approach_tol_m
            self._approach_since = (self._approach_since if self._approach_since is not None else t) if near else None
            steady = self._approach_since is not None and t - self._approach_since >= p.approach_hold_s
            if not steady and t < self.grasp_at_s + p.approach_timeout_s:
                return actions
            if not steady:
                self.events.append((t_vehicle_s, f"grab after {p.approach_timeout_s:g} s without holding the pick "
                                                 f"height within {p.approach_tol_m * 100:g} cm"))
            self._hover_before_grab = self._mean_thrust(t, 1.0)
            need = self.hover_with_box_norm(self.expected_mass_kg)
            if need > 1.0 - p.min_thrust_margin:
                self.outcome = "refused"
                self._enter(Phase.HOVER_AFTER, t, t_vehicle_s,
                            f"refused: a {self.expected_mass_kg:.2f} kg box needs hover thrust {need:.2f}, "
                            f"above 1 - margin {1.0 - p.min_thrust_margin:.2f}")
                return actions
            self.times["grab"] = t
            self._sent[Action.GRAB] = t
            self._enter(Phase.GRAB, t, t_vehicle_s)
            if p.grab_hold == "measured" and self._z_hist:
                self._hold = (self._hold[0], self._hold[1], sum(z for _, z in self._z_hist) / len(self._z_hist))
            return actions + self._issue(Action.GRAB)
        if ph in (Phase.GRAB, Phase.PULL):
            self._check_label_early(t, t_vehicle_s, pos_enu_m[2])
        if ph is Phase.GRAB:
            acked = self._ack.get(Action.GRAB)
            if acked is not None and t >= self._sent[Action.GRAB] + p.jaw_close_s:
                self.times["pull"] = t
                self._enter(Phase.PULL, t, t_vehicle_s)
        elif ph in (Phase.PULL, Phase.LIFT):
            if self._stalled(t, t_vehicle_s, pos_enu_m):
                self._check_label_snag(t, t_vehicle_s)
                self.outcome = "snag"
                self._hold_here(pos_enu_m)
                self.times["release"] = t
                self._sent[Action.RELEASE] = t
                self._go_hold(Phase.RELEASE, t, t_vehicle_s, self.reason)
                return actions + self._issue(Action.RELEASE)
            if ph is Phase.PULL and t - self._phase_t0_s >= p.pull_s:
                self.times["lift"] = t
                self._enter(Phase.LIFT, t, t_vehicle_s)
            elif ph is Phase.LIFT:
                actions += self._lift_end(t, t_vehicle_s, pos_enu_m)
        elif ph is Phase.CARRY:
            if t - self._phase_t0_s >= p.carry_s + p.carry_hold_s:
                self._hover_before_place = self._mean_thrust(t, p.touchdown_ref_s)
                if p.delivery == "drop":
                    self.times["release"] = t
                    self._sent[Action.RELEASE] = t
                    self._enter(Phase.RELEASE, t, t_vehicle_s)
                    return actions + self._issue(Action.RELEASE)
                self.times["place"] = t
                self._enter(Phase.PLACE, t, t_vehicle_s)
        elif ph is Phase.PLACE:
            if self._place_floor_m == -math.inf and t - self._phase_t0_s > p.place_ramp_s + 0.2 \
                    and pos_enu_m[2] - self.reference(t_vehicle_s).pos_m[2] > p.place_stop_error_m:
                self._place_floor_m = pos_enu_m[2] - p.place_stop_error_m  # the vehicle stopped: so does the descent
            how = self._touchdown(t, t_vehicle_s)
            if how:
                self.touchdown_how = how
                self.times["touchdown"] = t
                self.times["release"] = t
                self._sent[Action.RELEASE] = t
                self._hold_here(pos_enu_m)
                self._go_hold(Phase.RELEASE, t, t_vehicle_s, how)
                return actions + self._issue(Action.RELEASE)
        elif ph is Phase.RELEASE:
            acked = self._ack.get(Action.RELEASE)
            if acked is not None and t >= self._sent[Action.RELEASE] + p.jaw_open_s:
                if not self.outcome:
                    self.outcome = "delivered"
                if p.delivery == "drop" and self.outcome == "delivered":
                    self._enter(Phase.HOVER_AFTER, t, t_vehicle_s)
                else:
                    self.times["climb"] = t
                    self._enter(Phase.CLIMB, t, t_vehicle_s)
        elif ph is Phase.CLIMB:
            if t - self._phase_t0_s >= p.climb_s:
                self._enter(Phase.HOVER_AFTER, t, t_vehicle_s)
        elif ph is Phase.HOVER_AFTER:
            if t - self._phase_t0_s >= p.hover_after_s:
                self.times["land"] = t
                self.start_landing(t, t_vehicle_s)
        return actions

    def _hold_here(self, pos_enu_m: tuple[float, float, float]) -> None:
        """Hold the measured height from now (where the vehicle is), at the phase's point."""
        self._hold = (self._hold[0], self._hold[1], pos_enu_m[2])

    def _go_hold(self, phase: Phase, t: float, t_vehicle_s: float, reason: str = "") -> None:
        """Go to ``phase`` holding ``self._hold`` (already set)."""
        ref = self.reference(t_vehicle_s).pos_m
        self._hold = (ref[0], ref[1], self._hold[2])
        self._phase_t0_s = t
        self._go(phase, t_vehicle_s, reason)

    def _stalled(self, t: float, t_vehicle_s: float, pos_enu_m: tuple[float, float, float]) -> bool:
        p = self.pickup
        thrust = self._thrust[-1][1] if self._thrust else math.nan
        if thrust >= p.stall_thrust_norm:
            if self._high_thrust_since is None:
                self._high_thrust_since = t
        else:
            self._high_thrust_since = None
        lag = self.reference(t_vehicle_s).pos_m[2] - pos_enu_m[2]
        load = self._load_cell_kg
        max_kg = self.vehicle_mass_kg * ((1.0 - p.min_thrust_margin) / self.hover_with_box_norm(0.0) - 1.0)
        why = ""
        if self._high_thrust_since is not None and t - self._high_thrust_since >= p.stall_hold_s:
            why = f"thrust {thrust:.2f} held at the stall limit {p.stall_thrust_norm:.2f}"
        elif lag > p.stall_error_m:
            why = f"height {lag * 100:.0f} cm under the lift's reference"
        elif load is not None and load > max_kg:
            why = f"load cell {load:.2f} kg above the {max_kg:.2f} kg the airframe carries with its margin"
        if why:
            self.reason = f"snag: {why}"
        return bool(why)

    def _lift_end(self, t: float, t_vehicle_s: float, pos_enu_m: tuple[float, float, float]) -> list[Action]:
        p = self.pickup
        tau = t - self._phase_t0_s
        if tau < self.lift_duration_s:
            return []
        ok = abs(self.reference(t_vehicle_s).pos_m[2] - pos_enu_m[2]) < p.settle_tol_m
        if ok and self._settled_since is None:
            self._settled_since = t
        elif not ok:
            self._settled_since = None
        held = self._settled_since is not None and t - self._settled_since >= p.settle_s
        if not held and tau < self.lift_duration_s + p.settle_timeout_s:
            return []
        if held:
            self.times["held"] = self._settled_since
        load = self._load_kg(t, p.settle_s)
        self._check_label(load, t_vehicle_s)
        if p.missed_load_fraction > 0.0 and math.isfinite(load) and load < p.missed_load_fraction * self.expected_mass_kg:
            self.outcome = "missed"
            self._enter(Phase.HOVER_AFTER, t, t_vehicle_s,
                        f"missed: carrying {load:.2f} kg, expected {self.expected_mass_kg:.2f} kg")
            return []
        self.times["carry"] = t
        self._enter(Phase.CARRY, t, t_vehicle_s)
        return []

    def _touchdown(self, t: float, t_vehicle_s: float) -> str:
        p = self.pickup
        tau = t - self._phase_t0_s
        contact_z = p.drop_height_m + p.grip_offset_m
        if self.reference(t_vehicle_s).pos_m[2] < contact_z - p.place_max_descent_m:
            return f"touchdown assumed {p.place_max_descent_m * 100:.0f} cm below the believed contact height"
        depth = self._hold[2] - contact_z + p.place_max_descent_m
        if tau > p.place_ramp_s + max(depth, 0.0) / p.place_speed_m_s + 3.0:
            return "touchdown assumed (the descent's time is up)"
        if tau < p.place_ramp_s + 0.2 or not self._thrust or not math.isfinite(self._hover_before_place):
            return ""
        low = self._thrust[-1][1] < p.touchdown_ratio * self._hover_before_place
        if low and self._low_thrust_since is None:
            self._low_thrust_since = t
        elif not low:
            self._low_thrust_since = None
        if self._low_thrust_since is not None and t - self._low_thrust_since >= p.touchdown_hold_s:
            return "touchdown (thrust)"
        return ""

    # ------------------------------------------------------------------ actions and outcome
    def action_done(self, action: Action, ok: bool, t_vehicle_s: float, detail: str = "") -> list[Action]:
        out = super().action_done(action, ok, t_vehicle_s, detail)
        if action in (Action.GRAB, Action.RELEASE):
            t = self.mission_time_s(t_vehicle_s)
            if ok:
                self._ack[action] = t
            elif self.phase in (Phase.GRAB, Phase.RELEASE) and not self.finished:
                self.outcome = self.outcome or "aborted"
                self._enter(Phase.HOVER_AFTER, t, t_vehicle_s, f"{action.value} refused: {detail}")
        return out

    @property
    def release_at_s(self) -> float:
        """Mission time the release was sent (NaN before)."""
        return self.times["release"]

    @property
    def land_at_s(self) -> float:
        """Mission time the descent started (NaN before)."""
        return self.times["land"]

    def final_outcome(self, crashed: bool) -> str:
        """The flight's outcome (one of :data:`OUTCOMES`) once it is over."""
        if crashed:
            return "crashed"
        if self.outcome in ("refused", "snag", "missed"):
            return self.outcome
        if self.outcome == "delivered" and self.phase is Phase.DONE:
            return "delivered"
        return "aborted"
