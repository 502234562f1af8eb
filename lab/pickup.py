"""In-process pickup flights: the companion's pickup mission and pipeline on the stub's pickup world.

:func:`fly_pickup` flies one pickup without MAVLink: the companion's
:class:`~companion.pickup.PickupMission` and :class:`~companion.control.pipeline.ControlPipeline`
stepped once per control period on the stub's :class:`~sitl_stub.sim.Simulator` in the pickup
scenario, the gripper's acks timed as the world's autopilot sends them (PX4: ``PD_GRIPPER_TO``
after the command; ArduPilot: at once). The flight starts hovering at the pick point (no take-off)
and ends when the landing starts (or after ``max_time_s``).

Worlds for campaigns (``companion campaign --world pickup``; :func:`load_pickup_world`) are TOML
files with ``scenario = "pickup"`` at the top; their schema (:data:`PICKUP_SCHEMA`) follows
:mod:`lab.world`'s conventions (a fixed value, a ``[lo, hi]`` range or a list of strings; unknown
tables and keys are errors).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from companion.mission import Action, MissionConfig, Phase
from companion.pickup import PickupConfig, PickupMission
from companion.pickup_metrics import PICKUP_WINDOW_S, pickup_flight_metrics
from companion.report import FlightRecord, thrust_noise_pct
from lab.world import CLASS_MASS_STEP_KG, WorldError, _check_value, _draw

__all__ = ["PICKUP_SCHEMA", "PICKUP_MISSION", "fly_pickup", "is_pickup_world", "load_pickup_world",
           "sample_pickup_world", "stub_params_for_pickup"]

#: The in-process pickup's mission timing: 1.5 s of settling and 2 s of hover (the thrust-noise
#: window) before the grab at 3.5 s; the plan is ready at 1.0 s.
PICKUP_MISSION = MissionConfig(takeoff_duration_s=0.5, capture_time_s=1.0, grasp_time_s=3.5, release_time_s=30.0,
                               land_time_s=30.0, plan_lead_s=1.0)

#: Accepted keys per table with the value used when absent (the stub's and companion's defaults).
PICKUP_SCHEMA: dict[str, dict[str, Any]] = {
    "payload": {"box_class": 5, "mass_offset_kg": 0.0, "missed_grasp_probability": 0.0},
    "pickup": {"link": "jaw", "jaw_stiffness_n_m": 5000.0, "strap_stiffness_n_m": 585.0, "strap_slack_m": 0.02,
               "close_time_s": 0.5, "open_time_s": 0.3, "shelf_height_error_m": 0.0, "snag_probability": 0.0,
               "snag_force_n": 20.0, "delivery": "set_down", "gripper_ack": "px4", "pd_gripper_to_s": 1.0},
    "airframe": {"mass_scale": 1.0, "thrust_scale": 1.0, "motor_time_constant_s": 0.03},
    "sensors": {"noise_scale": 1.0},
    "wind": {"gust_peak_m_s": 0.0, "gust_duration_s": 1.0},
    "load_cell": {"load_cell_probability": 0.0, "load_cell_rate_hz": 20.0, "load_cell_delay_s": 0.05,
                  "load_cell_noise_kg": 0.0},
}
_CHOICES = {"link": ("jaw", "strap"), "delivery": ("set_down", "drop"), "gripper_ack": ("px4", "ardupilot")}
_LIMITS = {"jaw_stiffness_n_m": (100.0, 1e5), "strap_stiffness_n_m": (10.0, 1e5), "strap_slack_m": (0.0, 2.0),
           "close_time_s": (0.0, 5.0), "open_time_s": (0.0, 5.0), "shelf_height_error_m": (-0.2, 0.2),
           "snag_probability": (0.0, 1.0), "snag_force_n": (0.0, 1000.0), "pd_gripper_to_s": (0.0, 60.0),
           "load_cell_probability": (0.0, 1.0), "load_cell_rate_hz": (1.0, 200.0), "load_cell_delay_s": (0.0, 1.0),
           "load_cell_noise_kg": (0.0, 1.0)}


def is_pickup_world(path: Path) -> bool:
    """Whether a world file declares ``scenario = "pickup"`` (False if unreadable: the caller's loader reports it)."""
    try:
        return tomllib.loads(Path(path).read_text()).get("scenario") == "pickup"
    except (OSError, tomllib.TOMLDecodeError):
        return False


def _check(where: str, key: str, value: Any) -> Any:
    if key in _CHOICES:
        choices = [value] if isinstance(value, str) else value
        if not isinstance(choices, list) or not choices or not all(c in _CHOICES[key] for c in choices):
            raise WorldError(f"{where}: {key} = {value!r}: choose from {', '.join(_CHOICES[key])}")
        return list(choices)
    if key in _LIMITS:
        lo, hi = _LIMITS[key]
        values = value if isinstance(value, list) else [value]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and lo <= v <= hi for v in values):
            raise WorldError(f"{where}: {key} = {value!r} is outside [{lo}, {hi}]")
        if isinstance(value, list) and (len(value) != 2 or value[0] > value[1]):
            raise WorldError(f"{where}: {key} = {value!r}: a range is a list of two numbers [lo, hi], lo <= hi")
        return value
    return _check_value(where, key, value)


def load_pickup_world(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read and check a pickup world file (see the module docstring).

    Raises
    ------
    WorldError
        Unreadable or invalid file, a missing ``scenario = "pickup"``, an unknown table or key, a bad value.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise WorldError(f"{path}: cannot read the world file ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"{path}: invalid TOML ({exc})") from None
    if raw.pop("scenario", None) != "pickup":
        raise WorldError(f"{path}: a pickup world starts with scenario = \"pickup\"")
    out: dict[str, dict[str, Any]] = {}
    for table, body in raw.items():
        if table not in PICKUP_SCHEMA or not isinstance(body, dict):
            raise WorldError(f"{path}: unknown table [{table}]; accepted: {', '.join(PICKUP_SCHEMA)}")
        for key, value in body.items():
            if key not in PICKUP_SCHEMA[table]:
                raise WorldError(f"{path}: unknown key {table}.{key}; accepted: {', '.join(PICKUP_SCHEMA[table])}")
            out.setdefault(table, {})[key] = _check(str(path), key, value)
    return out


def sample_pickup_world(dist: dict[str, dict[str, Any]], seed: int, index: int) -> dict[str, Any]:
    """World ``index`` of a pickup campaign seeded ``seed`` (every key drawn in the schema's order)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 0x91C]))
    v: dict[str, Any] = {}
    for table, keys in PICKUP_SCHEMA.items():
        for key, default in keys.items():
            v[key] = _draw(rng, dist.get(table, {}).get(key, default))
    v["missed_grasp"] = bool(rng.uniform() < float(v.pop("missed_grasp_probability")))
    snagged = bool(rng.uniform() < float(v.pop("snag_probability")))
    v["snag_force_n"] = float(v["snag_force_n"]) if snagged else 0.0
    v["gust_start_s"] = PICKUP_MISSION.grasp_time_s + float(rng.uniform()) * 8.0
    v["box_class"] = int(v["box_class"])
    v["box_mass_kg"] = max(0.05, CLASS_MASS_STEP_KG * v["box_class"] + float(v.pop("mass_offset_kg")))
    p_cell = float(v.pop("load_cell_probability"))   # drawn last: the worlds without a load cell keep their draws
    v["load_cell"] = bool(p_cell > 0.0 and rng.uniform() < p_cell)
    return v


def stub_params_for_pickup(world: dict[str, Any], *, empty: bool = False):
    """The stub's truth for a pickup world (``empty``: the same world, the jaws closing on nothing)."""
    from sitl_stub.params import StubParams

    base = StubParams(scenario="pickup")
    a = base.airframe
    airframe = dataclasses.replace(a, mass_kg=a.mass_kg * world["mass_scale"],
                                   max_thrust_per_rotor_n=a.max_thrust_per_rotor_n * world["thrust_scale"],
                                   motor_time_constant_s=world["motor_time_constant_s"])
    p = base.pickup
    pickup = dataclasses.replace(
        p, link=world["link"], jaw_stiffness_n_m=world["jaw_stiffness_n_m"],
        strap_stiffness_n_m=world["strap_stiffness_n_m"], strap_slack_m=world["strap_slack_m"],
        close_time_s=world["close_time_s"], open_time_s=world["open_time_s"],
        shelf_height_m=p.shelf_height_m + world["shelf_height_error_m"],
        drop_height_m=p.drop_height_m + world["shelf_height_error_m"],
        snag_force_n=world["snag_force_n"], missed_grasp=bool(world["missed_grasp"] or empty))
    cell = dataclasses.replace(base.load_cell, enabled=bool(world.get("load_cell", False)),
                               rate_hz=world.get("load_cell_rate_hz", base.load_cell.rate_hz),
                               delay_s=world.get("load_cell_delay_s", base.load_cell.delay_s),
                               noise_kg=world.get("load_cell_noise_kg", base.load_cell.noise_kg))
    return dataclasses.replace(
        base, airframe=airframe, pickup=pickup, pd_gripper_to_s=world["pd_gripper_to_s"], load_cell=cell,
        payload=dataclasses.replace(base.payload, mass_kg=world["box_mass_kg"]),
        sensors=dataclasses.replace(base.sensors, noise_scale=world["noise_scale"]),
        wind=dataclasses.replace(base.wind, gust_peak_m_s=world["gust_peak_m_s"],
                                 gust_duration_s=world["gust_duration_s"], gust_start_s=world["gust_start_s"]))


def fly_pickup(pipeline_config, stub_params, seed: int, *, pickup: PickupConfig | None = None,
               mission: MissionConfig = PICKUP_MISSION, feedforward: Any = None, gripper_ack: str = "px4",
               predicted_box_mass_kg: float | None = None, label_declared_kg: float | None = None,
               label_fallback_kg: float | None = None, max_time_s: float = 45.0) -> tuple[dict, FlightRecord, dict]:
    """Fly one pickup in-process (module docstring).

    Parameters
    ----------
    pipeline_config : companion.control.pipeline.PipelineConfig
    stub_params : sitl_stub.params.StubParams
        Must be the pickup scenario.
    seed : int
        The stub's noise seed.
    pickup : PickupConfig, optional
    mission : MissionConfig
        Its ``target_enu_m`` is the pick point (default :data:`PICKUP_MISSION`).
    feedforward : object, optional
        A flight feed-forward (``value(steps_since_grasp, steps_since_release)``, optionally
        ``observe`` and the pickup's ``pull_force_n``), as ``companion.flight`` flies it.
    gripper_ack : {"px4", "ardupilot"}
        When the final ack of a gripper command arrives (PX4: ``pd_gripper_to_s`` later).
    predicted_box_mass_kg : float, optional
        The companion's prediction of the box's mass (its refusal and missed-grasp rules use it).
    label_declared_kg : float, optional
        The mass the parcel's label declares (read off the photo), kg: the mission checks it against
        the load once the box hangs (:meth:`companion.pickup.PickupMission.set_label`). Default None:
        no label read.
    label_fallback_kg : float, optional
        The prediction the mission falls back to when the label fails its check (the CNN's class
        mass), kg. Default None: no prediction.
    max_time_s : float
        Mission time after which the flight stops (outcome ``aborted`` if not done).

    Returns
    -------
    (metrics, record, truth)
        The companion-side metrics (:func:`companion.pickup_metrics.pickup_flight_metrics` plus
        ``outcome``, ``mission_outcome``, ``crashed``, ``thrust_noise_pct``, ``label_check``; ``outcome`` is the
        mission's call except that a delivery with nothing in the jaws (truth) is ``missed``), the record (``z_m`` and ``e_z_m`` from the
        TRUE height) and the truth (``lift_off_mission_s``, ``box_touchdown_speed_m_s``, ...).
    """
    from companion import frames
    from companion.control.baseline import Reference
    from companion.control.pipeline import ControlPipeline
    from sitl_stub import dynamics as dyn
    from sitl_stub.sim import Simulator

    if stub_params.scenario != "pickup":
        raise ValueError("fly_pickup needs stub parameters of the pickup scenario")
    pickup = pickup or PickupConfig()
    cfg = pipeline_config
    ts = cfg.sample_time_s
    sim = Simulator(stub_params, seed)
    pipe = ControlPipeline(cfg)
    m = PickupMission(mission, pickup, vehicle_mass_kg=cfg.vehicle.mass_kg,
                      hover_thrust_norm=cfg.vehicle.hover_thrust_norm,
                      motor_time_constant_s=cfg.vehicle.motor_time_constant_s)
    target = mission.target_enu_m
    q_hold = tuple(float(v) for v in frames.q_enu_flu_to_ned_frd(frames.euler_to_quat(0.0, 0.0, 0.0)))
    sim.set_armed(True)
    sim.set_attitude_target(q_hold, stub_params.airframe.hover_thrust_norm)
    sim.place(tuple(frames.enu_to_ned(target)), (0.0, 0.0, 0.0), tuple(float(v) for v in frames.quat_to_euler(q_hold)))
    m.t0_vehicle_s, m.start_enu_m = 0.0, target
    if predicted_box_mass_kg is not None:
        m.set_prediction(predicted_box_mass_kg)
    if label_declared_kg is not None:
        m.set_label(label_declared_kg, fallback_mass_kg=label_fallback_kg)
    m._go(Phase.HOVER, 0.0)
    ack_delay = stub_params.pd_gripper_to_s if gripper_ack == "px4" else 0.0
    pending: list[tuple[float, Action]] = []
    steps = {Action.GRAB: None, Action.RELEASE: None}
    stop = [""]
    x = sim.state_view
    rows: list[tuple] = []
    phases: list[str] = []
    est = sim.measure_array().tolist()
    pull = getattr(feedforward, "pull_force_n", None)
    observe = getattr(feedforward, "observe", None)
    load_in = getattr(feedforward, "observe_load_kg", None)
    cell = _LabLoadCell(stub_params, seed) if stub_params.load_cell.enabled else None

    def start(actions, k: int, t: float) -> None:
        for a in actions:
            if a is Action.CAPTURE:
                m.plan_done(t)
            elif a in (Action.GRAB, Action.RELEASE):
                sim.grab() if a is Action.GRAB else sim.release()
                steps[a] = k
                pending.append((t + ack_delay, a))
            elif a in (Action.DISARM, Action.REQUEST_LAND):
                stop[0] = a.value

    n = int(round(max_time_s / ts))
    for k in range(n):
        t = sim.time_s
        for due, a in [p for p in pending if p[0] <= t + 1e-9]:
            pending.remove((due, a))
            start(m.action_done(a, True, t), k, t)
        pn, pe, pd, vn, ve, vd, an, ae, ad, qw, qx, qy, qz = est[:13]
        if cell is not None:
            kg = cell.reading_kg(t, sim.payload_force_n)
            if kg is not None:
                m.observe_load_cell(kg)
                if load_in is not None:
                    load_in(kg)
        start(m.step(t, (pe, pn, -pd), armed=True, offboard=True, on_ground=sim.landed), k, t)
        if stop[0] or m.phase in (Phase.LAND, Phase.CRASHED) or m.finished:
            break
        ref: Reference = m.reference(t)
        d_f = 0.0
        if feedforward is not None:
            kg, kr = steps[Action.GRAB], steps[Action.RELEASE]
            g = min(round((t - m.grasp_at_s) / ts), -1) if kg is None else k - kg
            d_f = feedforward.value(g, None if kr is None else k - kr)
            if pull is not None:
                d_f += pull(m.phase, m.time_in_phase_s(t), m)
        res = pipe.step_floats(t, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, (an, ae, ad), ref, d_f)
        m.observe_control(t, res.thrust_norm, res.valid)
        if observe is not None:
            observe(t, res)
        z_true = -x[dyn.POS_D]
        rows.append((t, ref.pos_m[2], z_true, ref.pos_m[2] - z_true, res.thrust_norm, res.d_hat_n, res.d_f_n,
                     sim.payload_force_n))
        phases.append(m.phase.value)
        est = (sim.fly_period(res.q_ned_frd, res.thrust_norm, ts) if res.valid else sim.fly_period(None, None, ts)).tolist()
        if sim.crashed:
            break
    names = ("t_mission_s", "ref_z_m", "z_m", "e_z_m", "thrust_norm", "d_hat_n", "d_f_n", "link_force_n")
    cols = np.asarray(rows, dtype=float).reshape(-1, len(names))
    rec = FlightRecord({name: cols[:, i].copy() for i, name in enumerate(names)}, phases)
    crashed = sim.crashed or m.phase is Phase.CRASHED
    limits = cfg.thrust_limits
    metrics = pickup_flight_metrics(rec, m.times, lift_speed_m_s=pickup.lift_speed_m_s,
                                    lift_duration_s=m.lift_duration_s, delivery=pickup.delivery,
                                    min_norm=limits.min_thrust_norm, max_norm=limits.max_thrust_norm,
                                    sample_time_s=ts, settle_tol_m=pickup.settle_tol_m, settle_s=pickup.settle_s)
    if crashed:
        outcome = "crashed"
    elif m.outcome in ("refused", "snag", "missed"):
        outcome = m.outcome
    elif m.outcome == "delivered" and m.phase is Phase.LAND:
        outcome = "delivered"
    else:
        outcome = "aborted"
    tr = sim.pickup_truth()
    # the outcome the user sees: a "delivery" of jaws that closed on nothing is a missed pickup the
    # companion did not notice (its own call stays in mission_outcome)
    mission_outcome = outcome
    if outcome == "delivered" and not tr.grasped:
        outcome = "missed"
    metrics.update(outcome=outcome, mission_outcome=mission_outcome, crashed=bool(crashed), reason=m.reason,
                   touchdown_detected=m.touchdown_how, lift_duration_s=m.lift_duration_s,
                   thrust_noise_pct=thrust_noise_pct(rec["t_mission_s"], rec["thrust_norm"], m.grasp_at_s),
                   min_z_m=float(np.min(rec["z_m"])) if len(rec) else math.nan,
                   label_check=m.label_check_record())
    truth = {"lift_off_mission_s": tr.lift_off_s, "box_touchdown_speed_m_s": tr.touchdown_speed_m_s,
             "box_touchdown_surface_m": tr.touchdown_surface_m, "box_final_height_m": -tr.box_pos_d_m,
             "snag_broken": tr.snag_broken, "jaws_took_box": tr.grasped}
    return metrics, rec, truth


class _LabLoadCell:
    """The stub's load cell (rate, delay, noise) read in-process: the tension in kg when a reading is due."""

    def __init__(self, stub_params, seed: int) -> None:
        from sitl_stub.load_cell import LoadCell

        self._cell = LoadCell(stub_params.load_cell, stub_params.airframe.gravity_m_s2, seed)

    def reading_kg(self, t_s: float, link_force_n: float) -> float | None:
        msg = self._cell.message(t_s, float(link_force_n))
        return None if msg is None else float(msg.tension)


def box_induced_peak_m(rec: FlightRecord, nobox: FlightRecord, metrics: dict, lift_duration_s: float) -> float:
    """Peak |e_z - e_z_nobox| over the pickup's window (grab to the lift's end + PICKUP_WINDOW_S)."""
    lo = metrics.get("grab_mission_s", math.nan)
    hi = metrics.get("lift_mission_s", math.nan) + lift_duration_s + PICKUP_WINDOW_S
    if not (math.isfinite(lo) and math.isfinite(hi)) or not len(rec) or not len(nobox):
        return math.nan
    t = rec["t_mission_s"]
    e0 = np.interp(t, nobox["t_mission_s"], nobox["e_z_m"], left=np.nan, right=np.nan)
    sel = (t >= lo) & (t <= hi) & np.isfinite(e0)
    return float(np.max(np.abs(rec["e_z_m"][sel] - e0[sel]))) if np.any(sel) else math.nan
