"""The warehouse delivery mission as an explicit state machine (pure: no I/O, no clock).

The mission is stepped once per telemetry sample by :mod:`companion.flight`, on vehicle time.
It decides the phase, the reference the position loop tracks (paper frame: ENU, z up) and the
one-shot actions the flight loop must carry out (arm, start offboard, grab, release, disarm,
hand back to the autopilot). Actions complete asynchronously; the flight loop reports their
outcome with :meth:`DeliveryMission.action_done`.

Phases, in order::

    WAIT_READY -> ARM -> START_OFFBOARD -> TAKEOFF -> HOVER -> PLAN_READY (photograph, predict,
    synthesise while hovering, from ``capture_time_s``) -> HOVER (the grasp approach) -> CARRY
    (grasp sent at ``grasp_time_s``) -> HOVER_AFTER (release sent at ``release_time_s``)
    -> LAND -> DISARM -> DONE

PLAN_READY is left when the flight loop reports :meth:`DeliveryMission.plan_done` (a certified
plan, or none: the conventional DOB flies). The flight loop bounds the wait by the wall clock
(on a lockstep simulator vehicle time runs as fast as setpoints flow, so only the wall clock
measures how long the planner really took; on a real vehicle the two agree). The grasp keeps
``plan_lead_s`` of hover after the plan is ready (a look-ahead plan acts before the grasp): if the
plan came later than ``grasp_time_s - plan_lead_s``, the grasp, release and landing times all move
by the same :attr:`DeliveryMission.schedule_shift_s`.

Abort paths (any phase after ARM):

* autopilot failsafe / mode taken away -> HANDED_BACK (the autopilot flies; we stop commanding);
* link lost -> LINK_LOST (stop commanding; on reconnection the session's policy decides);
* geofence breach or repeated invalid control output -> ABORT_LAND (the autopilot's AUTO.LAND is
  requested, then HANDED_BACK);
* unplanned ground contact (the paper's case-1 "crash") -> CRASHED (thrust cut, disarm).

Mission time ``t_mission_s`` is zero when OFFBOARD is confirmed.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from mavkit.config import check_ranges, param

from companion.control.baseline import Reference

__all__ = ["Action", "DeliveryMission", "MissionConfig", "Phase", "Reference", "min_jerk"]


class Phase(enum.Enum):
    WAIT_READY = "wait_ready"
    ARM = "arm"
    START_OFFBOARD = "start_offboard"
    TAKEOFF = "takeoff"
    HOVER = "hover"
    PLAN_READY = "plan_ready"
    CARRY = "carry"
    # the pickup scenario's phases (companion.pickup)
    GRAB = "grab"
    PULL = "pull"
    LIFT = "lift"
    PLACE = "place"
    RELEASE = "release"
    CLIMB = "climb"
    HOVER_AFTER = "hover_after"
    LAND = "land"
    DISARM = "disarm"
    DONE = "done"
    LINK_LOST = "link_lost"
    ABORT_LAND = "abort_land"
    HANDED_BACK = "handed_back"
    CRASHED = "crashed"
    FAILED = "failed"


#: Phases in which the companion streams control setpoints computed by the position loop.
FLYING = frozenset({Phase.TAKEOFF, Phase.HOVER, Phase.PLAN_READY, Phase.CARRY, Phase.HOVER_AFTER, Phase.LAND,
                    Phase.GRAB, Phase.PULL, Phase.LIFT, Phase.PLACE, Phase.RELEASE, Phase.CLIMB})
#: Phases in which the companion streams idle setpoints (level, zero thrust) as proof of life.
IDLE_STREAM = frozenset({Phase.WAIT_READY, Phase.ARM, Phase.START_OFFBOARD, Phase.DISARM})
#: Terminal phases.
TERMINAL = frozenset({Phase.DONE, Phase.HANDED_BACK, Phase.CRASHED, Phase.FAILED})


class Action(enum.Enum):
    ARM = "arm"
    START_OFFBOARD = "start_offboard"
    CAPTURE = "capture"
    GRAB = "grab"
    RELEASE = "release"
    DISARM = "disarm"
    REQUEST_LAND = "request_land"


@dataclass(frozen=True)
class MissionConfig:
    """Timing and geometry of the delivery mission.

    Attributes
    ----------
    target_enu_m : tuple of 3 float
        Hover point, paper frame (ENU), metres. Default (1, 1, 1) as in the paper.
    takeoff_duration_s : float
        Duration of the minimum-jerk take-off trajectory, s. Default 3.0, range (0, 20].
    capture_time_s : float
        Mission time at which PLAN_READY starts (photograph, predict, synthesise), s. Default 3.5
        (after take-off, before the grasp).
    plan_lead_s : float
        Hover between the plan being ready and the grasp, s. Default 1.0, range [0, 10].
    grasp_time_s : float
        Mission time at which the grab command is sent, s. Default 5.0.
    release_time_s : float
        Mission time at which the release command is sent, s. Default 15.0.
    land_time_s : float
        Mission time at which the descent starts, s. Default 18.0.
    landing_speed_m_s : float
        Descent speed of the landing reference, m/s. Default 0.3, range (0, 1.5].
    touchdown_alt_m : float
        While landing, an altitude below this for 1 s counts as touchdown when the autopilot's
        land detector has not said so (it normally does first), m. Default 0.05.
    geofence_radius_m : float
        Horizontal distance from the hover point that aborts the mission, m. Default 5, range (0, 1000].
    geofence_max_alt_m : float
        Altitude that aborts the mission, m. Default 4, range (0, 1000]; above the target.
    crash_alt_m : float
        Altitude under which a flying phase other than LAND counts as unplanned ground contact
        (the paper's "crash"), m. Default 0.05, range [0, 1]. Only checked after take-off.
    max_invalid_steps : int
        Consecutive invalid control outputs (non-finite state...) that abort the mission. Default 5,
        range [1, 1000].
    ready_timeout_s : float
        Vehicle-time allowance for arming and the offboard handshake, s. Default 15, range (0, 600].
    offboard_prestream_s : float
        Vehicle time of setpoint streaming after arming before OFFBOARD is requested, s
        (PX4 wants a live stream first). Default 0.3, range [0, 5].
    """

    target_enu_m: tuple[float, float, float] = (1.0, 1.0, 1.0)
    takeoff_duration_s: float = param(3.0, "s", 0.0, 20.0, lo_open=True)
    capture_time_s: float = param(3.5, "s", 0.0, 3600.0)
    plan_lead_s: float = param(1.0, "s", 0.0, 10.0)
    grasp_time_s: float = param(5.0, "s", 0.0, 3600.0)
    release_time_s: float = param(15.0, "s", 0.0, 3600.0)
    land_time_s: float = param(18.0, "s", 0.0, 3600.0)
    landing_speed_m_s: float = param(0.3, "m/s", 0.0, 1.5, lo_open=True)
    touchdown_alt_m: float = param(0.05, "m", 0.0, 1.0, lo_open=True)
    geofence_radius_m: float = param(5.0, "m", 0.0, 1000.0, lo_open=True)
    geofence_max_alt_m: float = param(4.0, "m", 0.0, 1000.0, lo_open=True)
    crash_alt_m: float = param(0.05, "m", 0.0, 1.0)
    max_invalid_steps: int = param(5, "", 1, 1000)
    ready_timeout_s: float = param(15.0, "s", 0.0, 600.0, lo_open=True)
    offboard_prestream_s: float = param(0.3, "s", 0.0, 5.0)

    def __post_init__(self) -> None:
        check_ranges(self, prefix="mission.")
        if len(self.target_enu_m) != 3 or not all(math.isfinite(v) for v in self.target_enu_m):
            raise ValueError("target_enu_m must be three finite numbers (ENU, m)")
        if not (self.takeoff_duration_s <= self.capture_time_s <= self.grasp_time_s
                < self.release_time_s <= self.land_time_s):
            raise ValueError("need takeoff_duration_s <= capture_time_s <= grasp_time_s < "
                             "release_time_s <= land_time_s")
        if self.target_enu_m[2] <= self.touchdown_alt_m:
            raise ValueError("target altitude must be above touchdown_alt_m")
        if self.target_enu_m[2] >= self.geofence_max_alt_m:
            raise ValueError("geofence_max_alt_m must be above the target altitude")


def min_jerk(s: float) -> tuple[float, float, float]:
    """Minimum-jerk blend on s in [0, 1]: (position, d/ds, d2/ds2)."""
    s = min(max(s, 0.0), 1.0)
    p = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
    dp = 30.0 * s * s * (1.0 - s) ** 2
    ddp = 60.0 * s * (1.0 - 3.0 * s + 2.0 * s * s)
    return p, dp, ddp


class DeliveryMission:
    """The delivery mission state machine.

    Parameters
    ----------
    config : MissionConfig
    """

    def __init__(self, config: MissionConfig | None = None) -> None:
        self.config = config or MissionConfig()
        self.phase = Phase.WAIT_READY
        self.reason = ""
        self.t0_vehicle_s: float | None = None
        self.start_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._pending: set[Action] = set()
        self._issued: set[Action] = set()
        self._invalid_steps = 0
        self._ready_since_s: float | None = None
        self._land_start: tuple[float, float, float] | None = None
        self._land_t_s = 0.0
        self._armed_at_s = math.inf
        self._low_since_s: float | None = None
        self._disarm_tries_s = 0.0
        self.schedule_shift_s = 0.0
        self.plan_ready_s: float | None = None
        self.events: list[tuple[float, str]] = []

    # ------------------------------------------------------------------ queries
    @property
    def flying(self) -> bool:
        """True while the position loop's setpoints should be sent."""
        return self.phase in FLYING

    @property
    def idle_stream(self) -> bool:
        """True while idle setpoints (proof of life) should be sent."""
        return self.phase in IDLE_STREAM

    @property
    def finished(self) -> bool:
        return self.phase in TERMINAL

    def mission_time_s(self, t_vehicle_s: float) -> float:
        """Mission time (0 at offboard confirmation); NaN before."""
        return math.nan if self.t0_vehicle_s is None else t_vehicle_s - self.t0_vehicle_s

    def reference(self, t_vehicle_s: float) -> Reference:
        """The reference at vehicle time ``t_vehicle_s``."""
        cfg = self.config
        t = self.mission_time_s(t_vehicle_s)
        target = cfg.target_enu_m
        if math.isnan(t) or t < 0.0:
            return Reference(self.start_enu_m)
        if self.phase == Phase.LAND and self._land_start is not None:
            x, y, z0 = self._land_start
            dz = cfg.landing_speed_m_s * (t - self._land_t_s)
            z = z0 - dz
            if z > -0.1:
                return Reference((x, y, z), (0.0, 0.0, -cfg.landing_speed_m_s))
            return Reference((x, y, -0.1))
        if t >= cfg.takeoff_duration_s:
            return Reference(target)
        p, dp, ddp = min_jerk(t / cfg.takeoff_duration_s)
        T = cfg.takeoff_duration_s
        start = self.start_enu_m
        pos = tuple(a + (b - a) * p for a, b in zip(start, target))
        vel = tuple((b - a) * dp / T for a, b in zip(start, target))
        acc = tuple((b - a) * ddp / (T * T) for a, b in zip(start, target))
        return Reference(pos, vel, acc)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ transitions
    def _go(self, phase: Phase, t_vehicle_s: float, reason: str = "") -> None:
        if phase is self.phase:
            return
        self.events.append((t_vehicle_s, f"{self.phase.value} -> {phase.value}" + (f": {reason}" if reason else "")))
        self.phase = phase
        if reason:
            self.reason = reason

    def _issue(self, action: Action) -> list[Action]:
        if action in self._issued:
            return []
        self._issued.add(action)
        self._pending.add(action)
        return [action]

    def step(self, t_vehicle_s: float, pos_enu_m: tuple[float, float, float], *, armed: bool,
             offboard: bool, on_ground: bool) -> list[Action]:
        """Advance on one telemetry sample; return the actions to start now."""
        cfg = self.config
        actions: list[Action] = []
        ph = self.phase
        if ph is Phase.WAIT_READY:
            self.start_enu_m = (pos_enu_m[0], pos_enu_m[1], max(pos_enu_m[2], 0.0))
            self._ready_since_s = t_vehicle_s
            self._go(Phase.ARM, t_vehicle_s)
            actions += self._issue(Action.ARM)
        elif ph in (Phase.ARM, Phase.START_OFFBOARD):
            if self._ready_since_s is not None and t_vehicle_s - self._ready_since_s > cfg.ready_timeout_s:
                self._go(Phase.FAILED, t_vehicle_s, f"{ph.value} did not complete within {cfg.ready_timeout_s} s")
                return actions
            self.start_enu_m = (pos_enu_m[0], pos_enu_m[1], max(pos_enu_m[2], 0.0))
            if ph is Phase.START_OFFBOARD and t_vehicle_s - self._armed_at_s >= cfg.offboard_prestream_s:
                actions += self._issue(Action.START_OFFBOARD)
        elif ph in FLYING:
            t = t_vehicle_s - (self.t0_vehicle_s if self.t0_vehicle_s is not None else t_vehicle_s)
            if not offboard:
                self._go(Phase.HANDED_BACK, t_vehicle_s, "autopilot left OFFBOARD (failsafe or pilot)")
                return actions
            if self._geofence_breach(pos_enu_m):
                self._go(Phase.ABORT_LAND, t_vehicle_s, f"geofence breach at {tuple(round(v, 2) for v in pos_enu_m)}")
                return actions + self._issue(Action.REQUEST_LAND)
            if ph is not Phase.LAND and t > cfg.takeoff_duration_s and pos_enu_m[2] < cfg.crash_alt_m:
                self._go(Phase.CRASHED, t_vehicle_s, f"unplanned ground contact at t={t:.2f} s")
                return actions + self._issue(Action.DISARM)
            if ph is Phase.TAKEOFF and t >= cfg.takeoff_duration_s:
                self._go(Phase.HOVER, t_vehicle_s)
            if self.phase is Phase.HOVER and self.plan_ready_s is None and t >= cfg.capture_time_s:
                self._go(Phase.PLAN_READY, t_vehicle_s, "")
                actions += self._issue(Action.CAPTURE)
            actions += self._deliver(t, t_vehicle_s, pos_enu_m)
            if self.phase is Phase.LAND:
                low = pos_enu_m[2] < cfg.touchdown_alt_m
                if low and self._low_since_s is None:
                    self._low_since_s = t_vehicle_s
                elif not low:
                    self._low_since_s = None
                settled = self._low_since_s is not None and t_vehicle_s - self._low_since_s >= 1.0
                if on_ground or settled:
                    # keep the descent setpoint until the vehicle is down; only then cut thrust
                    self._go(Phase.DISARM, t_vehicle_s, "touchdown" if on_ground else "touchdown (altitude)")
                    self._disarm_tries_s = t_vehicle_s
                    self._issued.discard(Action.DISARM)
                    actions += self._issue(Action.DISARM)
        elif ph is Phase.DISARM:
            if not armed:
                self._go(Phase.DONE, t_vehicle_s)
            elif Action.DISARM not in self._pending and t_vehicle_s - self._disarm_tries_s >= 1.0:
                self._disarm_tries_s = t_vehicle_s  # refused (land detector not yet sure): ask again
                self._issued.discard(Action.DISARM)
                actions += self._issue(Action.DISARM)
        elif ph is Phase.CRASHED:
            pass
        return actions

    def _deliver(self, t: float, t_vehicle_s: float, pos_enu_m: tuple[float, float, float]) -> list[Action]:
        """The delivery's own phases after the plan (the paper's clock: grasp, carry, release,
        descent start); a subclass flies another delivery here. Returns the actions to start."""
        actions: list[Action] = []
        if self.phase is Phase.HOVER and self.plan_ready_s is not None and t >= self.grasp_at_s:
            self._go(Phase.CARRY, t_vehicle_s)
            actions += self._issue(Action.GRAB)
        if self.phase is Phase.CARRY and t >= self.release_at_s:
            self._go(Phase.HOVER_AFTER, t_vehicle_s)
            actions += self._issue(Action.RELEASE)
        if self.phase is Phase.HOVER_AFTER and t >= self.land_at_s:
            self.start_landing(t, t_vehicle_s)
        return actions

    def start_landing(self, t: float, t_vehicle_s: float) -> None:
        """Start the descent from the current reference (mission time ``t``)."""
        self._land_start = self.reference(t_vehicle_s).pos_m
        self._land_t_s = t
        self._go(Phase.LAND, t_vehicle_s)

    def observe_control(self, t_vehicle_s: float, thrust_norm: float, valid: bool) -> None:
        """The thrust sent at this step (after the control step); the paper's mission ignores it."""

    @property
    def grasp_at_s(self) -> float:
        """Mission time of the grasp (``grasp_time_s`` plus the schedule shift), s."""
        return self.config.grasp_time_s + self.schedule_shift_s

    @property
    def release_at_s(self) -> float:
        """Mission time of the release, s."""
        return self.config.release_time_s + self.schedule_shift_s

    @property
    def land_at_s(self) -> float:
        """Mission time of the start of the descent, s."""
        return self.config.land_time_s + self.schedule_shift_s

    def plan_done(self, t_vehicle_s: float, detail: str = "") -> None:
        """The planner finished (a plan, or none: the conventional DOB flies); leave PLAN_READY.

        The grasp keeps ``plan_lead_s`` of hover after this; a later plan shifts the schedule.
        """
        if self.plan_ready_s is not None:
            return
        t = self.mission_time_s(t_vehicle_s)
        self.plan_ready_s = t
        self.schedule_shift_s = max(0.0, t + self.config.plan_lead_s - self.config.grasp_time_s)
        if detail:
            self.events.append((t_vehicle_s, f"plan: {detail}"))
        if self.phase is Phase.PLAN_READY:
            self._go(Phase.HOVER, t_vehicle_s, "")
        if self.schedule_shift_s > 0.0:
            self.events.append((t_vehicle_s, f"schedule shifted by {self.schedule_shift_s:.2f} s (plan late)"))

    def control_valid(self, valid: bool, t_vehicle_s: float, reason: str = "") -> list[Action]:
        """Report whether the control step produced a setpoint; abort after repeated failures."""
        if valid:
            self._invalid_steps = 0
            return []
        self._invalid_steps += 1
        if self.flying and self._invalid_steps >= self.config.max_invalid_steps:
            self._go(Phase.ABORT_LAND, t_vehicle_s, f"no valid control output ({reason})")
            return self._issue(Action.REQUEST_LAND)
        return []

    def action_done(self, action: Action, ok: bool, t_vehicle_s: float, detail: str = "") -> list[Action]:
        """Report the outcome of an action started earlier."""
        self._pending.discard(action)
        if action is Action.ARM:
            if not ok:
                self._go(Phase.FAILED, t_vehicle_s, f"arming refused: {detail}")
                return []
            self._go(Phase.START_OFFBOARD, t_vehicle_s)
            self._armed_at_s = t_vehicle_s
            return []
        if action is Action.START_OFFBOARD:
            if not ok:
                self._go(Phase.FAILED, t_vehicle_s, f"offboard refused: {detail}")
                return self._issue(Action.DISARM)
            self.t0_vehicle_s = t_vehicle_s
            self._go(Phase.TAKEOFF, t_vehicle_s)
            return []
        if action is Action.REQUEST_LAND:
            self._go(Phase.HANDED_BACK, t_vehicle_s,
                     self.reason + ("; AUTO.LAND requested" if ok else f"; AUTO.LAND refused: {detail}"))
            return []
        if action is Action.DISARM and self.phase is Phase.CRASHED:
            return []
        if not ok:
            self.events.append((t_vehicle_s, f"{action.value} failed: {detail}"))
        return []

    def link_lost(self, t_vehicle_s: float) -> None:
        """The session reports link loss: stop commanding."""
        if not self.finished:
            self._go(Phase.LINK_LOST, t_vehicle_s, "telemetry lost")

    def link_restored(self, t_vehicle_s: float, resumed: bool) -> None:
        """Link back; ``resumed`` says whether the policy re-entered offboard."""
        if self.phase is Phase.LINK_LOST:
            if resumed:
                phase = Phase.HOVER_AFTER if self._issued >= {Action.GRAB} else Phase.HOVER
                if phase is Phase.HOVER and self.plan_ready_s is None and Action.CAPTURE in self._issued:
                    phase = Phase.PLAN_READY
                self._go(phase, t_vehicle_s)
            else:
                self._go(Phase.HANDED_BACK, t_vehicle_s, "link restored; offboard not resumed (policy)")

    def _geofence_breach(self, pos: tuple[float, float, float]) -> bool:
        cfg = self.config
        dx = pos[0] - cfg.target_enu_m[0]
        dy = pos[1] - cfg.target_enu_m[1]
        return (not all(math.isfinite(v) for v in pos)) or math.hypot(dx, dy) > cfg.geofence_radius_m \
            or pos[2] > cfg.geofence_max_alt_m
