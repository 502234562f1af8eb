"""How ``idob`` pulls: the predicted weight taken over while the shelf still carries the box.

A :class:`~companion.pickup.PullPlan` for the pickup mission (:mod:`companion.pickup`). The
photo's predicted box mass ``m_pred`` gives the disturbance the box will cause, in the paper's
sign (z up; a carried box is negative)::

    PULL   d_pred = c0 + (-m_pred g - c0) * ramp(tau / ramp_s)   (the jaws counted closed: the shelf holds the rest;
                                                               c0 the DOB's estimate over hover at the pull's start)
    LIFT   d_pred = -m_pred (g + a_ref(t))                 (the min-jerk lift's reference acceleration)
    CARRY  d_pred = -m_pred g
    drop   d_pred steps to 0 when the jaws open (below)

The conventional DOB stays in the loop and estimates the whole disturbance from the thrust the
vehicle actually got, so feeding ``d_pred`` forward as it is would count the box twice once the
DOB has caught up. The feed-forward is therefore the part of ``d_pred`` the DOB has not yet
seen::

    d_f = d_pred - Q d_pred

with ``Q`` the DOB's own low-pass filter run on the prediction (a shadow of the DOB's estimate).
With a right prediction ``d_hat + d_f = Q d + d_pred - Q d_pred = d_pred``: the box's weight is
compensated at once; with a wrong one the remainder ``Q (d - d_pred)`` is the DOB's, as in
feedback alone. At steady state ``d_f = 0``: the DOB carries the box, and nothing is left to
remove at a set-down.

This is a physically motivated feed-forward, not the certified learning filter of the paper's
scenario: the learning filter's plan is a time profile from the grasp command, and here the load
follows the drone's own pull.

The lift planned against the thrust margin: the lift lasts at least long enough that the hover
thrust with the predicted box times ``1 + a_peak / g`` (min-jerk peak acceleration
``a_peak = 5.77 h / T^2``) stays under ``1 - min_thrust_margin``; the mission itself refuses a box
whose predicted hover thrust leaves less than the margin.

The monitor (fed each step's :class:`~companion.control.pipeline.ControlOutput` by ``observe``):

* **lighter, or missed**: in the pull (a jaw), the vehicle climbs off its height at the pull's
  start by ``rise_m`` (or 0.4 of it at more than ``rise_speed_m_s``): a box lighter than
  predicted has left the shelf, or nothing came with the jaws. The prediction is held at its level
  ``hold_back_s`` before (the lift-off level: about the box's true weight). In the carry, the DOB's
  estimate ``d_hat`` above the shadow ``Q d_pred`` by ``residual_n``: the feed-forward fades out
  over ``fade_s`` (feedback alone from then on). The lift is not judged (the box's inertia and the
  support's release move the estimate there; a fade in the lift made it worse on the tuning seeds).
* **heavier, or snagged**: nothing to do: the feed-forward is a part of the weight and the DOB
  takes the rest; the mission's stall rule releases a snag.
* **release** (a drop, a snag's or a missed grasp's release): at the companion's release command
  the prediction is re-based on the DOB's settled estimate (the load actually carried, with no
  jump in ``d_f``); it steps to 0 at the release command plus the gripper's open time
  (``open_time_s``: learnt across flights with :class:`OpenTimeLearner`) or as soon as the
  measured vertical acceleration (or speed) shows the load gone, whichever comes first.
* **set-down**: the plan switches off when the descent starts (``d_f`` is 0 by then).
* **a label refused**: once the mission's check of the parcel label against the measured load
  fails (``mission.label_refused``), the feed-forward built for the declared mass fades out over
  ``fade_s`` and the plan stays off (feedback alone), whatever the phase. A plan that has found
  the box lighter in the pull tells the mission: the pull level at the rise (no hold-back) is at
  least the box's weight, which the mission checks the label against (``mission.bound_label``);
  a label refused on that finding leaves the plan holding its lift-off level (a measurement, not
  the label's).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mavkit.config import check_ranges, param

from companion.mission import Phase, min_jerk

__all__ = ["PredictedPull", "PullParams", "OpenTimeLearner", "lift_duration_for_margin", "MIN_JERK_PEAK_ACC"]

_LOG = logging.getLogger(__name__)

#: Peak |acceleration| of a min-jerk rise of height h over T: MIN_JERK_PEAK_ACC * h / T^2.
MIN_JERK_PEAK_ACC = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class PullParams:
    """Settings of :class:`PredictedPull` (frozen before the fresh-seed measurements).

    Attributes
    ----------
    ramp_fraction : float
        The predicted weight ramps in over this fraction of the mission's ``pull_s``. Default 0.8, range (0, 1].
    residual_n : float
        Lighter-than-predicted detection in the carry: ``d_hat - Q d_pred`` above this. Default 5.0,
        range (0, 50], N.
    rise_m : float
        Lighter detection in the pull (a jaw): the height this far above its value at the pull's start, or
        0.4 of it while climbing faster than ``rise_speed_m_s``. Default 0.02, range (0, 1], m.
    rise_speed_m_s : float
        See ``rise_m``. Default 0.06, range (0, 5], m/s.
    hold_back_s : float
        On a lighter detection in the pull, the prediction is held at its level this long before. Default 0.1,
        range [0, 2], s.
    fade_s : float
        Fade of the feed-forward after a detection outside the pull, or after the mission refused
        the parcel's label. Default 0.2, range (0, 5], s.
    release_acc_m_s2 : float
        The load is gone after a release once the measured vertical acceleration exceeds this. Default 3.0,
        range (0, 50], m/s^2.
    release_speed_m_s : float
        ... or the vertical speed exceeds this (telemetry without acceleration). Default 0.1, range (0, 5], m/s.
    release_samples : int
        ... in this many consecutive samples. Default 3, range [1, 100].
    open_time_s : float
        Default gripper open time (after the release command) when nothing was learnt. Default 0.5,
        range [0, 5], s.
    link : {"jaw", "strap"}
        The vehicle's gripper link. A strap's slack (unknown length) is taken up first: the
        prediction is gated off until the DOB's estimate shows the load (``onset_n`` below its hover
        level), then ramps in over ``onset_ramp_s``; the rise rule is off for a strap. Default "jaw".
    onset_n : float
        A strap's load felt: the estimate this far below its hover level. Default 1.0, range (0, 50], N.
    onset_ramp_s : float
        Ramp of a strap's gate once the load is felt. Default 0.4, range (0, 5], s.
    min_mass_kg : float
        The feed-forward acts only for a predicted box of at least this mass (below it, the box's
        effect on the height is under the sensor noise's on the tuning seeds: the plan flies the
        DOB alone). Default 0.25, range [0, 50], kg.
    strap_feedforward : bool
        Feed the prediction forward on a strap link too (gated by the load's onset). Default false:
        on the tuning seeds it made heavy strap lifts worse (median 1.25x cdob's total peak; the
        load comes with the unknown slack and stretch), so a strap flies the DOB alone.
    freeze_contact : bool
        From the grab command through the pull (the gripper on the box, the box on its shelf: a
        stiff contact in which the DOB's estimate winds up), the loop's correction is the DOB's
        hover estimate plus the prediction, not the DOB's running estimate; in the lift it blends
        back to ``d_hat + d_pred - Q d_pred`` over ``blend_s``. Default false (on the tuning seeds it made the lift far worse: the DOB held out of the contact leaves a slow error after it).
    blend_s : float
        The blend back to the DOB in the lift. Default 1.0, range (0, 10], s.
    """

    ramp_fraction: float = param(0.8, "1", 0.0, 1.0, lo_open=True)
    residual_n: float = param(5.0, "N", 0.0, 50.0, lo_open=True)
    rise_m: float = param(0.02, "m", 0.0, 1.0, lo_open=True)
    rise_speed_m_s: float = param(0.06, "m/s", 0.0, 5.0, lo_open=True)
    hold_back_s: float = param(0.1, "s", 0.0, 2.0)
    fade_s: float = param(0.2, "s", 0.0, 5.0, lo_open=True)
    release_acc_m_s2: float = param(3.0, "m/s^2", 0.0, 50.0, lo_open=True)
    release_speed_m_s: float = param(0.1, "m/s", 0.0, 5.0, lo_open=True)
    release_samples: int = param(3, "", 1, 100)
    open_time_s: float = param(0.5, "s", 0.0, 5.0)
    link: str = "jaw"
    onset_n: float = param(1.0, "N", 0.0, 50.0, lo_open=True)
    onset_ramp_s: float = param(0.4, "s", 0.0, 5.0, lo_open=True)
    min_mass_kg: float = param(0.25, "kg", 0.0, 50.0)
    strap_feedforward: bool = False
    freeze_contact: bool = False
    blend_s: float = param(1.0, "s", 0.0, 10.0, lo_open=True)

    def __post_init__(self) -> None:
        check_ranges(self, prefix="pull.")
        if self.link not in ("jaw", "strap"):
            raise ValueError(f"pull.link must be jaw or strap, got {self.link!r}")


class OpenTimeLearner:
    """The gripper's open time learnt across flights (kept in a JSON file with the vehicle's configuration).

    Each flight that sees its load go after a release adds the measured delay from the release
    command; the estimate is the median of the last ``keep`` delays, or ``default_s`` before any.

    Parameters
    ----------
    path : Path, optional
        Where the delays are kept (read now if it exists; written by :meth:`add`). None: in memory.
    default_s : float
    keep : int
    """

    def __init__(self, path: Path | None = None, default_s: float = 0.5, keep: int = 20) -> None:
        self.path = None if path is None else Path(path)
        self.default_s = float(default_s)
        self.keep = int(keep)
        self.delays_s: list[float] = []
        if self.path is not None and self.path.exists():
            try:
                self.delays_s = [float(v) for v in json.loads(self.path.read_text()).get("open_delays_s", [])
                                 if math.isfinite(float(v)) and 0.0 <= float(v) <= 5.0][-self.keep:]
            except (OSError, ValueError, AttributeError, TypeError) as exc:
                _LOG.warning("gripper open times in %s unreadable (%s): starting afresh", self.path, exc)

    @property
    def open_time_s(self) -> float:
        """The current estimate, s."""
        return float(np.median(self.delays_s)) if self.delays_s else self.default_s

    def add(self, delay_s: float) -> None:
        """One measured delay from the release command to the load gone, s."""
        if not (math.isfinite(delay_s) and 0.0 <= delay_s <= 5.0):
            return
        self.delays_s = (self.delays_s + [float(delay_s)])[-self.keep:]
        if self.path is not None:
            try:
                self.path.write_text(json.dumps({"open_delays_s": self.delays_s}))
            except OSError as exc:
                _LOG.warning("cannot keep the gripper's open time in %s (%s)", self.path, exc)


def lift_duration_for_margin(lift_height_m: float, hover_with_box_norm: float, min_thrust_margin: float,
                             requested_s: float) -> float:
    """The lift's duration: the requested one, lengthened until its peak thrust keeps the margin, s.

    Peak thrust of a min-jerk lift ``hover (1 + a_peak / g)``, ``a_peak = 5.77 h / T^2``; it must
    stay at or under ``1 - min_thrust_margin``. Returns ``inf`` when even hover leaves no margin.
    """
    room = (1.0 - min_thrust_margin) / hover_with_box_norm - 1.0
    if not room > 0.0:
        return math.inf
    a_max = 9.81 * room
    return max(requested_s, math.sqrt(MIN_JERK_PEAK_ACC * lift_height_m / a_max))


class PredictedPull:
    """``idob``'s pull plan and monitor (module docstring); one per flight.

    Parameters
    ----------
    predicted_box_mass_kg : float
        The photo's prediction, kg.
    pipeline_config : companion.control.pipeline.PipelineConfig
        The flight's (its DOB's Q is the shadow filter; its sample time the step).
    params : PullParams, optional
    open_times : OpenTimeLearner, optional
        The gripper's open time (learnt); default: ``params.open_time_s`` and nothing learnt.
    source : {"predicted", "measured"}
        ``measured``: the same feed-forward structure on a load cell's tension (``observe_load_kg``)
        instead of the prediction (the ``cdob-loadcell`` baseline: no ramp, no lift plan, no monitor).
    label_declared_kg : float, optional
        The parcel label's declared mass when the prediction came from it (kg, > 0): the flight
        gives it to the mission's label check (``PickupMission.set_label``). Default None: no label.
    label_fallback_kg : float, optional
        The CNN's class mass, what the mission falls back to if the label is refused (kg, >= 0).
        Default None: no prediction then.
    """

    def __init__(self, predicted_box_mass_kg: float, pipeline_config, params: PullParams | None = None, *,
                 open_times: OpenTimeLearner | None = None, source: str = "predicted",
                 label_declared_kg: float | None = None, label_fallback_kg: float | None = None) -> None:
        from companion.control.dob import ConventionalDob

        if source not in ("predicted", "measured"):
            raise ValueError(f"source must be predicted or measured, got {source!r}")
        if not (math.isfinite(predicted_box_mass_kg) and predicted_box_mass_kg >= 0.0):
            raise ValueError(f"predicted_box_mass_kg must be finite and >= 0, got {predicted_box_mass_kg}")
        self.mass_kg = float(predicted_box_mass_kg)
        self.label_declared_kg = None if label_declared_kg is None else float(label_declared_kg)
        self.label_fallback_kg = None if label_fallback_kg is None else float(label_fallback_kg)
        self.params = params or PullParams()
        self.source = source
        self.open_times = open_times or OpenTimeLearner(default_s=self.params.open_time_s)
        cfg = pipeline_config
        self.g = 9.81
        self.ts = cfg.sample_time_s
        dob = ConventionalDob(cfg.dob, mass_kg=cfg.vehicle.mass_kg, sample_time_s=cfg.sample_time_s)
        a, b, c, _ = dob.q_filter()
        self._a, self._b, self._c = a, b[:, 0].copy(), c[0].copy()
        self._x = np.zeros(a.shape[0])
        self._steady_gain = np.linalg.solve(np.eye(a.shape[0]) - a, b[:, 0])  # state per unit steady input
        self._shadow_n = 0.0      # Q d_pred of this step
        self._d_pred_hist: list[tuple[float, float]] = []
        self._lift_planned = False
        self._held_level_n: float | None = None    # lighter in the pull: the prediction held here
        self._fade_from_s: float | None = None     # detection outside the pull: fade from this time
        self._release_base_n: float | None = None  # d_pred at the release command (re-based on d_hat)
        self._released_s: float | None = None     # when the load counted as gone after the release
        self._release_cmd_s: float | None = None
        self._off = False
        self._load_kg: float | None = None
        self._t = 0.0
        self._phase: Phase | None = None
        self._d_hat_n = 0.0
        self._d_hat_base_n = 0.0  # the estimate's level in hover before the grab (low-passed)
        self._z_pull0_m: float | None = None   # the height when the pull started
        self._contact_n: float | None = None   # the DOB's estimate (over hover) when the pull started, N
        self._gate_s: float | None = None       # a strap: when its load was felt
        self._up_count = 0                      # consecutive samples showing the load gone after a release
        self._withdrawn_s: float | None = None  # the mission refused the label: fade out from here
        self._lift_off_bound_kg: float | None = None   # the pull's level when the box left early, for the mission
        self._refused_by_lift_off = False   # the mission refused the label on that level: the plan holds it
        p = self.params
        #: Whether the feed-forward acts in this flight (else the plan only plans the lift).
        self.active = source == "measured" or (self.mass_kg >= p.min_mass_kg
                                                and (p.link == "jaw" or p.strap_feedforward))
        #: What the monitor saw: (time, event) pairs.
        self.events: list[tuple[float, str]] = []
        self.lift_duration_s = math.nan

    # ------------------------------------------------------------------ inputs
    def value(self, steps_since_grasp: int | None, steps_since_release: int | None) -> float:
        """The clock-driven part (none: the pull plan is all of it)."""
        return 0.0

    def observe_load_kg(self, tension_kg: float) -> None:
        """The load cell's latest tension (``source = "measured"``), kg."""
        if math.isfinite(tension_kg):
            self._load_kg = float(tension_kg)

    def observe(self, time_s: float, out) -> None:
        """The monitor, once per step after the control step (module docstring)."""
        if not getattr(out, "valid", False) or self.source == "measured":
            return
        p = self.params
        self._d_hat_n = float(out.d_hat_n)
        ph = self._phase
        if ph is None or self._off:
            return
        z = float(getattr(out, "z_m", math.nan))
        if ph is Phase.HOVER:   # the estimate's offset in hover before the grab (the model's mass error)
            self._d_hat_base_n += 0.02 * (self._d_hat_n - self._d_hat_base_n)
            return
        if ph is not Phase.PULL:
            self._z_pull0_m = None
        elif self._z_pull0_m is None:
            self._z_pull0_m = z
        if (p.link == "strap" and self._gate_s is None and ph in (Phase.PULL, Phase.LIFT)
                and self._d_hat_n - self._d_hat_base_n < -p.onset_n):
            self._gate_s = self._t
            self.events.append((self._t, f"strap taut: load felt in the {ph.value}"))
        residual = self._d_hat_n - self._d_hat_base_n - self._shadow_n
        # in the pull the gripper may rest on the box (the estimate sees the support): only the rise counts
        # after the pull, only a settled carry is judged: in the lift the box's inertia and the
        # support's release move the estimate, and the part of the prediction that is right still helps
        lighter = residual > p.residual_n and ph is Phase.CARRY
        if ph is Phase.PULL and p.link == "jaw" and self._z_pull0_m is not None:
            rise, vz = z - self._z_pull0_m, float(getattr(out, "vz_m_s", math.nan))
            if rise > p.rise_m or (rise > 0.4 * p.rise_m and vz > p.rise_speed_m_s):
                lighter = True
        if lighter and self._held_level_n is None and self._fade_from_s is None and ph in (Phase.PULL, Phase.LIFT,
                                                                                         Phase.CARRY):
            if ph is Phase.PULL:
                self._held_level_n = self._d_pred_at(self._t - p.hold_back_s)
                if self.active and self._d_pred_hist:
                    self._lift_off_bound_kg = -self._d_pred_at(self._t) / self.g
                self.events.append((self._t, f"lighter than predicted in the pull: weight held at "
                                             f"{-self._held_level_n / self.g:.2f} kg"))
            else:
                self._fade_from_s = self._t
                self.events.append((self._t, f"lighter than predicted ({ph.value}): feedback alone"))
        if ph is Phase.RELEASE and self._released_s is None and self._release_cmd_s is not None:
            az, vz = float(getattr(out, "az_m_s2", math.nan)), float(getattr(out, "vz_m_s", math.nan))
            up = (az > p.release_acc_m_s2) if math.isfinite(az) else (vz > p.release_speed_m_s)
            self._up_count = self._up_count + 1 if up else 0
            if self._up_count >= p.release_samples:
                self._released_s = self._t
                delay = self._t - self._release_cmd_s
                self.open_times.add(delay)
                self.events.append((self._t, f"load gone {delay:.2f} s after the release command"))

    def _d_pred_at(self, t: float) -> float:
        for tt, v in reversed(self._d_pred_hist):
            if tt <= t:
                return v
        return 0.0

    # ------------------------------------------------------------------ the plan
    def _d_pred(self, phase: Phase, tau: float, mission) -> float:
        p = self.params
        if self.source == "measured":
            return 0.0 if self._load_kg is None else -self._load_kg * self.g
        w = -self.mass_kg * self.g
        if phase is Phase.RELEASE:
            if self._release_cmd_s is None:
                self._release_cmd_s = self._t
                base = self._d_hat_n - self._d_hat_base_n
                self._release_base_n = base
                self._x = self._steady_gain * base   # re-based: the shadow is the DOB's settled estimate
                self._fade_from_s = None
            due = self._release_cmd_s + self.open_times.open_time_s
            if self._released_s is not None or self._t >= due:
                return 0.0
            return float(self._release_base_n)
        if self._held_level_n is not None and phase in (Phase.PULL, Phase.LIFT, Phase.CARRY):
            return self._held_level_n
        if phase is Phase.PULL:
            if self._contact_n is None:
                # what the estimate holds now, either sign: the support's push (the gripper resting on the
                # box: > 0) or the part of the box the closed jaws already hang on the vehicle (< 0); the
                # ramp takes over only the rest, else that part would be counted twice and lift the box early
                self._contact_n = ((self._d_hat_n - self._d_hat_base_n)
                                   if p.link == "jaw" and not p.freeze_contact else 0.0)
                self._x = self._steady_gain * self._contact_n
            ramp_s = max(p.ramp_fraction * mission.pickup.pull_s, self.ts)
            s, _, _ = min_jerk(tau / ramp_s)
            return self._contact_n + (w - self._contact_n) * s
        if phase is Phase.LIFT:
            T = mission.lift_duration_s
            _, _, dds = min_jerk(tau / T)
            acc = mission.pickup.lift_height_m * dds / (T * T)
            return -self.mass_kg * (self.g + acc)
        if phase is Phase.CARRY:
            return w
        return 0.0   # before the pull; after a release or a missed grasp (the shadow decays on)

    def pull_force_n(self, phase: Phase, time_in_phase_s: float, mission) -> float:
        """This step's feed-forward ``d_f`` (N, paper sign: added to ``d_f``)."""
        self._t = mission.last_mission_time_s
        self._phase = phase
        if self.source == "predicted" and not self._lift_planned and phase in (Phase.GRAB, Phase.PULL):
            self._plan_lift(mission)
        if self._off or not self.active:
            return 0.0
        if self._lift_off_bound_kg is not None:
            bound = getattr(mission, "bound_label", None)
            if bound is not None and not getattr(mission, "label_refused", False):
                bound(self._lift_off_bound_kg)   # the box left its shelf at no more than this pull
                self._refused_by_lift_off = bool(getattr(mission, "label_refused", False))
            self._lift_off_bound_kg = None
        if (self._withdrawn_s is None and not self._refused_by_lift_off and self.source == "predicted"
                and getattr(mission, "label_refused", False)):
            self._withdrawn_s = self._t
            self.events.append((self._t, "label refused by the pull's check: feed-forward withdrawn, feedback alone"))
        if phase is Phase.PLACE and self.source == "predicted":
            self._off = True   # a set-down: d_f is 0 by now (the DOB carries the box)
            return 0.0
        d = self._d_pred(phase, time_in_phase_s, mission)
        if self.source == "predicted" and self.params.link == "strap" and phase in (Phase.PULL, Phase.LIFT):
            gate = 0.0 if self._gate_s is None else min(1.0, (self._t - self._gate_s) / self.params.onset_ramp_s)
            d *= gate
        self._d_pred_hist.append((self._t, d))
        if len(self._d_pred_hist) > 400:
            del self._d_pred_hist[:100]
        y = float(self._c @ self._x)
        self._shadow_n = y
        self._x = self._a @ self._x + self._b * d
        d_f = d - y
        if self.source == "predicted" and self.params.freeze_contact and phase in (Phase.GRAB, Phase.PULL, Phase.LIFT):
            beta = 1.0
            if phase is Phase.LIFT:
                beta = 1.0 - min_jerk(time_in_phase_s / self.params.blend_s)[0]
            d_f += beta * (self._d_hat_base_n + y - self._d_hat_n)   # the DOB's running estimate replaced by the hover one
        if self._fade_from_s is not None:
            d_f *= max(0.0, 1.0 - (self._t - self._fade_from_s) / self.params.fade_s)
        if self._withdrawn_s is not None:
            left = 1.0 - (self._t - self._withdrawn_s) / self.params.fade_s
            if left <= 0.0:
                self._off = True
                return 0.0
            d_f *= left
        return float(d_f)

    def _plan_lift(self, mission) -> None:
        pk = mission.pickup
        hover = mission.hover_with_box_norm(self.mass_kg)
        T = lift_duration_for_margin(pk.lift_height_m, hover, pk.min_thrust_margin, pk.lift_duration_s)
        if math.isfinite(T):
            mission.plan_lift(T)
            if T > pk.lift_duration_s + 1e-9:
                self.events.append((self._t, f"lift slowed to {T:.2f} s (peak speed "
                                             f"{1.875 * pk.lift_height_m / T:.2f} m/s) for the thrust margin"))
        self.lift_duration_s = mission.lift_duration_s
        self._lift_planned = True

    def summary(self) -> dict:
        """What the plan did (for metrics.json)."""
        return {"predicted_box_mass_kg": self.mass_kg, "source": self.source, "active": self.active,
                "withdrawn": self._withdrawn_s is not None, "lift_duration_s": self.lift_duration_s,
                "open_time_s": self.open_times.open_time_s, "events": [f"{t:.2f} s: {e}" for t, e in self.events],
                "params": asdict(self.params)}
