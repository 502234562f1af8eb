"""Pickup campaigns: every mode picks up, carries and delivers the box in many seeded pickup worlds.

``companion campaign --world pickup`` (or ``heavy``, or any world file with ``scenario =
"pickup"``): for each sample a world is drawn (:func:`lab.pickup.sample_pickup_world`), the box's
photo is rendered and classified and the image modes' plans made as in :mod:`lab.campaign`, and
every mode flies the pickup in-process (:func:`lab.pickup.fly_pickup`) at each lift speed, plus
each feedback loop's run with an empty gripper (the same world, the jaws closing on nothing; the
same mission, so the same references up to the lift's settling) for the box-induced peak. ``idob``
flies the predicted pull (:class:`companion.pickup_pull.PredictedPull`: the photo's predicted
weight ramped in during the pull, the lift planned against the thrust margin, the monitor); the
other image modes fly their clock-driven plans as in the paper's scenario; ``cdob-loadcell`` flies
cdob with the load cell's tension fed forward the same way (worlds with a load cell; elsewhere it
is cdob).

Writes ``campaign.json`` (settings, flights, summary per mode and lift speed, ``pareto``) and
``report.md`` (tables and figures, :mod:`lab.pickup_report`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
import numpy as np

from companion.pickup import LABEL_CHECK_STAGES, OUTCOMES
from companion.pickup_pull import PredictedPull, PullParams
from lab.pickup import box_induced_peak_m, fly_pickup, load_pickup_world, sample_pickup_world, stub_params_for_pickup

__all__ = ["LABEL_CATEGORIES", "is_pickup_campaign", "label_check_summary", "label_error_classes", "paired_pickup",
           "replay_pickup_sample",
           "run_pickup_campaign", "summarise_pickup", "wilson_interval"]

_LOG = logging.getLogger(__name__)

#: Floor of the baseline's peak in the paired ratios (a box-induced peak can be ~0), m.
PAIRED_FLOOR_M = 0.001
#: The peaks the paired table compares, the user's (total) beside the box-induced one.
PAIRED_KEYS = ("total_peak_pickup_m", "total_peak_place_m", "box_induced_peak_m")

#: Flight keys copied into campaign.json.
FLIGHT_KEYS = ("scenario", "outcome", "mission_outcome", "lift_speed_m_s", "pickup_duration_s", "total_peak_pickup_m",
               "total_peak_place_m", "saturated_s", "saturated_place_s", "thrust_noise_pct", "crashed", "min_z_m",
               "reason", "touchdown_detected", "grab_mission_s", "lift_mission_s", "release_mission_s",
               "label_check")


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial rate k / n (NaN, NaN for n = 0)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    d = 1.0 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


#: Modes that fly the predicted pull (companion.pickup_pull) in a pickup world rather than their
#: clock-driven plan; the others of lab.campaign.IMAGE_MODES keep their paper-scenario behaviour.
PULL_MODES = ("idob",)

#: Modes that exist only in the pickup campaign.
PICKUP_ONLY_MODES = ("cdob-loadcell",)

#: Every mode's grab holds the vehicle's measured height over the approach (not the believed pick
#: height): a gripper resting on a box that sits higher than believed is not pushed into it.
GRAB_HOLD = "measured"


def _loop(mode: str) -> str:
    """The feedback loop a pickup mode flies (``cdob-loadcell``: cdob, the load cell's tension fed forward)."""
    from lab.campaign import feedback_mode

    return "cdob" if mode == "cdob-loadcell" else feedback_mode(mode)


def fly_pickup_sample(sample: int, world: dict, seed: int, modes: tuple[str, ...], plans: dict,
                      lift_speeds: tuple[float, ...], predicted_box_mass_kg: float | None = None,
                      label_declared_kg: float | None = None, label_fallback_kg: float | None = None,
                      keep_signals: bool = False) -> dict:
    """Every mode at every lift speed in one world, and each feedback loop's empty-gripper run (a task).

    ``keep_signals``: every flight keeps its whole record under ``signals`` (a replay); by default
    only sample 0's flights keep the few the report's figure draws.

    ``predicted_box_mass_kg`` (the mass flown: the label's declared mass or the CNN class's, per
    :func:`companion.perception.label.decide_weight`) is given to every mode's mission: its refusal
    and missed-grasp rules use it (the photo is taken whatever the mode; only the image modes fly a
    plan). ``label_declared_kg`` (a label read off the photo) is checked by every mode's mission
    against the load once the box hangs; ``label_fallback_kg`` (the CNN's class mass, None when
    the CNN was unsure) is what a refused label falls back to (:meth:`companion.pickup.PickupMission.set_label`).
    """
    from companion.control.pipeline import config_for_mode
    from companion.pickup import PickupConfig
    from lab.campaign import IMAGE_MODES, ROBUST_MODES

    logging.getLogger("companion.control.robust").setLevel(logging.ERROR)
    flights = []
    box_params = stub_params_for_pickup(world)
    empty_params = stub_params_for_pickup(world, empty=True)
    for speed in lift_speeds:
        pickup = PickupConfig(lift_speed_m_s=speed, delivery=world["delivery"], missed_load_fraction=0.3,
                              grab_hold=GRAB_HOLD)
        empty = PickupConfig(lift_speed_m_s=speed, delivery=world["delivery"], missed_load_fraction=0.0,
                             grab_hold=GRAB_HOLD)
        nobox = {}
        for fb in sorted({_loop(m) for m in modes}):
            _, nobox[fb], _ = fly_pickup(config_for_mode(fb), empty_params, seed, pickup=empty,
                                         gripper_ack=world["gripper_ack"], predicted_box_mass_kg=predicted_box_mass_kg)
        for mode in modes:
            cfg = config_for_mode(_loop(mode))
            ff = None
            shipped = plans.get(mode)
            if mode == "cdob-loadcell":
                ff = PredictedPull(0.0, cfg, source="measured") if world.get("load_cell") else None
            elif mode in PULL_MODES:
                if predicted_box_mass_kg is not None:
                    ff = PredictedPull(predicted_box_mass_kg, cfg, PullParams(link=world["link"]))
            elif mode in IMAGE_MODES and shipped is not None:
                ff = shipped.feedforward
                if mode in ROBUST_MODES:
                    from companion.idob import robust_feedforward

                    ff = robust_feedforward(ff, cfg, kernels=shipped.kernels)
            metrics, rec, truth = fly_pickup(cfg, box_params, seed, pickup=pickup, feedforward=ff,
                                             gripper_ack=world["gripper_ack"],
                                             predicted_box_mass_kg=predicted_box_mass_kg,
                                             label_declared_kg=label_declared_kg,
                                             label_fallback_kg=label_fallback_kg)
            f = {"mode": mode, "sample": sample, "seed": seed, "world": world, "feedforward": ff is not None,
                 **{k: metrics.get(k) for k in FLIGHT_KEYS}, **truth}
            f["box_induced_peak_m"] = box_induced_peak_m(rec, nobox[_loop(mode)], metrics,
                                                         metrics["lift_duration_s"])
            f["lift_duration_s"] = metrics["lift_duration_s"]
            if isinstance(ff, PredictedPull):
                f["pull"] = {k: v for k, v in ff.summary().items() if k != "params"}
            grab = metrics.get("grab_mission_s", math.nan)
            f["lift_off_mission_s"] = truth["lift_off_mission_s"]
            f["lift_off_after_grab_s"] = truth["lift_off_mission_s"] - grab
            if keep_signals:
                f["signals"] = {**{k: rec[k].tolist() for k in rec.data}, "phase": list(rec.phase)}
            elif sample == 0:  # the report's figures: the first world's signals
                f["signals"] = {k: rec[k].tolist() for k in ("t_mission_s", "ref_z_m", "z_m", "thrust_norm")}
                f["signals"]["phase"] = rec.phase
            flights.append(f)
    return {"sample": sample, "flights": flights}


def _stats(v: list[float]) -> dict:
    a = np.asarray([x for x in v if x is not None and math.isfinite(x)], dtype=float)
    if not a.size:
        return {"n": 0, "median": None, "p90": None, "mean": None}
    return {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "mean": float(np.mean(a))}


def summarise_pickup(flights: list[dict]) -> dict:
    """Per mode and lift speed: outcome rates with 95 % intervals, and the figures' distributions."""
    out: dict[str, dict] = {}
    for f in flights:
        out.setdefault(f"{f['mode']}@{f['lift_speed_m_s']:g}", []).append(f)
    summary = {}
    for key, fs in out.items():
        n = len(fs)
        rates = {}
        for o in OUTCOMES:
            k = sum(1 for f in fs if f["outcome"] == o)
            lo, hi = wilson_interval(k, n)
            rates[o] = {"k": k, "rate": k / n, "ci95": [lo, hi]}
        ok = [f for f in fs if f["outcome"] not in ("missed", "snag", "refused")]
        summary[key] = {
            "mode": fs[0]["mode"], "lift_speed_m_s": fs[0]["lift_speed_m_s"], "n": n, "outcomes": rates,
            **{m: _stats([f[m] for f in fs]) for m in ("total_peak_pickup_m", "total_peak_place_m",
                                                          "box_induced_peak_m", "pickup_duration_s", "saturated_s",
                                                          "box_touchdown_speed_m_s", "thrust_noise_pct",
                                                          "lift_off_after_grab_s")},
            "lift_off_missing": sum(1 for f in ok if not math.isfinite(f["lift_off_mission_s"])),
            # a "missed" the mission called on a light reading while the jaws held the box (truth)
            "missed_with_box": sum(1 for f in fs if f["outcome"] == "missed" and f.get("jaws_took_box")),
            # "delivered" by the mission with nothing in the jaws: counted as missed, unnoticed
            "missed_unnoticed": sum(1 for f in fs if f["outcome"] == "missed" and f.get("mission_outcome") == "delivered"),
            "touchdown_detected": {how: sum(1 for f in fs if f.get("touchdown_detected") == how)
                                   for how in sorted({f.get("touchdown_detected") or "" for f in fs} - {""})},
        }
    return summary


def paired_pickup(flights: list[dict], base: str = "cdob") -> dict:
    """Every other mode against ``base`` world by world, at each lift speed.

    Pairs are the samples where both flights delivered (the same world, the same seed). Per peak of
    :data:`PAIRED_KEYS`: the median and p90 of the ratio mode / base (the base's peak floored at
    :data:`PAIRED_FLOOR_M`), the median difference (m) and the fraction of worlds where the mode's
    peak is the smaller. Empty when ``base`` was not flown.
    """
    runs: dict[tuple[str, float], dict[int, dict]] = {}
    for f in flights:
        runs.setdefault((f["mode"], f["lift_speed_m_s"]), {})[f["sample"]] = f
    out = {}
    for (mode, speed), by_sample in sorted(runs.items()):
        ref = runs.get((base, speed))
        if mode == base or ref is None:
            continue
        pairs = [(f, ref[s]) for s, f in sorted(by_sample.items())
                 if s in ref and f["outcome"] == "delivered" and ref[s]["outcome"] == "delivered"]
        row: dict = {"mode": mode, "base": base, "lift_speed_m_s": speed, "n": len(pairs)}
        for key in PAIRED_KEYS:
            ab = np.asarray([(a[key], b[key]) for a, b in pairs if a.get(key) is not None and b.get(key) is not None
                             and math.isfinite(a[key]) and math.isfinite(b[key])], dtype=float).reshape(-1, 2)
            if not len(ab):
                row[key] = {"n": 0, "ratio_median": None, "ratio_p90": None, "diff_median_m": None,
                            "smaller_fraction": None}
                continue
            ratio = ab[:, 0] / np.maximum(ab[:, 1], PAIRED_FLOOR_M)
            row[key] = {"n": int(len(ab)), "ratio_median": float(np.median(ratio)),
                        "ratio_p90": float(np.percentile(ratio, 90)),
                        "diff_median_m": float(np.median(ab[:, 0] - ab[:, 1])),
                        "smaller_fraction": float(np.mean(ab[:, 0] < ab[:, 1]))}
        out[f"{mode}@{speed:g}"] = row
    return out


#: The label check's truth categories (:func:`label_error_classes`): a true label, one class off,
#: more than one class off.
LABEL_CATEGORIES = ("true", "one_class_off", "more_than_one_class_off")


def label_error_classes(declared_kg: float, true_kg: float, class_step_kg: float = 0.1) -> int:
    """How many weight classes a declared mass is off the true one (0: the true label), from the truth."""
    return int(round(abs(float(declared_kg) - float(true_kg)) / class_step_kg))


def _label_category(f: dict) -> str | None:
    """The truth category of a flight whose label was read (None: no label read; ``jaws_empty``: the
    jaws closed on nothing, so no box's weight could agree with any label)."""
    check = f.get("label_check")
    if not check:
        return None
    if f.get("jaws_took_box") is False:
        return "jaws_empty"
    off = label_error_classes(check["declared_mass_kg"], f["world"]["box_mass_kg"])
    return LABEL_CATEGORIES[min(off, 2)]


def _before_lift_off(f: dict) -> bool:
    """Whether the flight's label verdict came before the box left its shelf (the truth's lift-off;
    a box that never left: any verdict)."""
    at, lift_off = f["label_check"].get("mission_s"), f.get("lift_off_mission_s")
    return at is not None and (lift_off is None or not math.isfinite(lift_off) or at < lift_off)


def _rate(k: int, n: int) -> dict:
    lo, hi = wilson_interval(k, n)
    return {"k": k, "n": n, "rate": k / n if n else None, "ci95": [lo, hi]}


def label_check_summary(flights: list[dict], base: str = "cdob") -> dict:
    """Per mode and lift speed, the pull's label check judged from the truth (empty without labels).

    Per truth category of :data:`LABEL_CATEGORIES` (flights whose label was read and whose jaws took
    the box; ``jaws_empty``: the missed grasps, counted apart, with their refusals): ``refused`` (a
    wrong label caught; a true label falsely refused) of the flights the check ran in, and of all
    of them (``refused_of_all``: a flight that ended before the check counts as not caught), and of
    all of them before the box left its shelf (``refused_before_lift_off``, from the truth's
    lift-off time), the refusals per stage (:data:`LABEL_CHECK_STAGES`), the flights that ended on
    a snag and how many of their labels were refused (a wedged box's load refuses any label under
    it), the ``not_checked`` count, outcome counts and crashes; and, for the mislabelled boxes (one
    class off or more), the total pickup peak (median, p90) against ``base``'s in the same worlds.
    """
    out: dict[str, dict] = {}
    runs: dict[tuple[str, float], dict[int, dict]] = {}
    for f in flights:
        runs.setdefault((f["mode"], f["lift_speed_m_s"]), {})[f["sample"]] = f
    for (mode, speed), by_sample in sorted(runs.items()):
        fs = [f for f in by_sample.values() if _label_category(f) is not None]
        if not fs:
            continue
        empty = [f for f in fs if _label_category(f) == "jaws_empty"]
        row: dict = {"mode": mode, "lift_speed_m_s": speed, "labels_read": len(fs),
                     "jaws_empty": {"n": len(empty), "refused": sum(1 for f in empty
                                                                    if f["label_check"]["outcome"] == "refused")}}
        for cat in LABEL_CATEGORIES:
            cf = [f for f in fs if _label_category(f) == cat]
            checked = [f for f in cf if f["label_check"]["outcome"] in ("consistent", "refused")]
            refusals = [f for f in checked if f["label_check"]["outcome"] == "refused"]
            refused = len(refusals)
            snags = [f for f in cf if f["outcome"] == "snag"]
            row[cat] = {"n": len(cf), "checked": len(checked), "not_checked": len(cf) - len(checked),
                        "refused": _rate(refused, len(checked)), "refused_of_all": _rate(refused, len(cf)),
                        "refused_before_lift_off": _rate(sum(1 for f in refusals if _before_lift_off(f)), len(cf)),
                        "refused_by_stage": {st: sum(1 for f in refusals if f["label_check"].get("stage", "held") == st)
                                             for st in LABEL_CHECK_STAGES},
                        "snags": {"n": len(snags), "refused": sum(1 for f in snags
                                                                  if f["label_check"]["outcome"] == "refused")},
                        "crashed": sum(1 for f in cf if f["outcome"] == "crashed"),
                        "outcomes": {o: sum(1 for f in cf if f["outcome"] == o) for o in OUTCOMES}}
        ref = runs.get((base, speed), {})
        wrong = [f for f in fs if _label_category(f) in LABEL_CATEGORIES[1:]]
        pairs = np.asarray([(f["total_peak_pickup_m"], ref[f["sample"]]["total_peak_pickup_m"]) for f in wrong
                            if f["sample"] in ref and f.get("total_peak_pickup_m") is not None
                            and ref[f["sample"]].get("total_peak_pickup_m") is not None
                            and math.isfinite(f["total_peak_pickup_m"])
                            and math.isfinite(ref[f["sample"]]["total_peak_pickup_m"])], dtype=float).reshape(-1, 2)
        row["mislabelled_total_peak_pickup_m"] = {
            "n": int(len(pairs)), "base": base,
            "median": float(np.median(pairs[:, 0])) if len(pairs) else None,
            "p90": float(np.percentile(pairs[:, 0], 90)) if len(pairs) else None,
            "base_median": float(np.median(pairs[:, 1])) if len(pairs) else None,
            "base_p90": float(np.percentile(pairs[:, 1], 90)) if len(pairs) else None,
            "ratio_median": float(np.median(pairs[:, 0] / np.maximum(pairs[:, 1], PAIRED_FLOOR_M))) if len(pairs) else None}
        out[f"{mode}@{speed:g}"] = row
    return out


def pareto_rows(summary: dict) -> list[dict]:
    """The ``pareto`` table: per mode and lift speed, the total pickup peak against the pickup time."""
    rows = []
    for s in summary.values():
        rows.append({"mode": s["mode"], "lift_speed_m_s": s["lift_speed_m_s"],
                     "total_peak_pickup_m_median": s["total_peak_pickup_m"]["median"],
                     "total_peak_pickup_m_p90": s["total_peak_pickup_m"]["p90"],
                     "pickup_duration_s_median": s["pickup_duration_s"]["median"],
                     "crash_rate": s["outcomes"]["crashed"]["rate"], "snag_rate": s["outcomes"]["snag"]["rate"]})
    return sorted(rows, key=lambda r: (r["mode"], r["lift_speed_m_s"]))


def _sample_task(perception, dist: dict, seed: int, i: int, modes: tuple[str, ...],
                 lift_speeds: tuple[float, ...]) -> tuple[dict, tuple]:
    """Sample ``i``'s world, its photo perceived, and the arguments of :func:`fly_pickup_sample`."""
    from lab.campaign import flight_seed
    from lab.world import CLASS_MASS_STEP_KG, sample_world

    w = sample_pickup_world(dist, seed, i)
    # the label declares the pickup world's true mass (or, mislabelled, another class's)
    ws = dataclasses.replace(sample_world({}, 0, 0), box_class=w["box_class"], box_mass_kg=w["box_mass_kg"])
    pr, plans = perception.perceive(seed, i, ws)
    if pr["fallback"]:
        mass = None
    elif pr["weight_source"] == "label":
        mass = pr["planned_mass_kg"]
    else:
        mass = CLASS_MASS_STEP_KG * pr["predicted_class"]
    fallback_kg = None if pr["cnn_fallback"] else CLASS_MASS_STEP_KG * pr["predicted_class"]
    return pr, (i, w, flight_seed(seed, i), modes, plans, tuple(lift_speeds), mass, pr["label_read_mass_kg"],
                fallback_kg)


def is_pickup_campaign(run_dir: Path) -> bool:
    """Whether ``run_dir/campaign.json`` is a pickup campaign's (False when unreadable: the caller's error)."""
    try:
        return json.loads((Path(run_dir) / "campaign.json").read_text()).get("scenario") == "pickup"
    except (OSError, ValueError, AttributeError):
        return False


def replay_pickup_sample(run_dir: Path, sample: int, *, weights: Path | None = None) -> Path:
    """Fly sample ``sample`` of the pickup campaign in ``run_dir`` again alone; writes its signals.

    The world, photo, label and plans are drawn again from the campaign's settings (the same
    seeds), so the flights are the campaign's. Returns the folder written (``run_dir/sample_<I>``:
    one ``<mode>@<lift speed>.csv`` per flight, with the mission phase per step, and
    ``flights.json`` with each flight's metrics, the pull's events and the perception).

    Raises
    ------
    ValueError
        No readable pickup ``campaign.json`` in ``run_dir``, or a sample outside the campaign.
    """
    from lab.campaign import CampaignSettings, _clean, _Perception

    try:
        doc = json.loads((Path(run_dir) / "campaign.json").read_text())
        st = doc["settings"]
        world_path, n, seed = Path(st["world"]), int(st["n"]), int(st["seed"])
        modes, speeds = tuple(st["modes"]), tuple(float(v) for v in st["lift_speeds_m_s"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{run_dir}: not a pickup campaign folder ({exc})") from None
    if not 0 <= sample < n:
        raise ValueError(f"sample {sample} is outside 0..{n - 1}")
    dist = load_pickup_world(world_path)
    checked = tuple(m for m in modes if m not in PICKUP_ONLY_MODES) or ("cdob",)
    perception = _Perception(CampaignSettings(out_dir=Path(run_dir), n=n, seed=seed, modes=checked, weights=weights,
                                              label_fraction=float(st.get("label_fraction", 0.0)),
                                              mislabel_fraction=float(st.get("mislabel_fraction", 0.0))))
    pr, task = _sample_task(perception, dist, seed, sample, modes, speeds)
    res = fly_pickup_sample(*task, keep_signals=True)
    folder = Path(run_dir) / f"sample_{sample}"
    folder.mkdir(parents=True, exist_ok=True)
    for f in res["flights"]:
        sig = f.pop("signals")
        names = [k for k in sig if k != "phase"]
        with open(folder / f"{f['mode']}@{f['lift_speed_m_s']:g}.csv", "w", encoding="utf-8") as fh:
            fh.write(",".join(names + ["phase"]) + "\n")
            for row in zip(*(sig[k] for k in names), sig["phase"]):
                fh.write(",".join(f"{v:.9g}" for v in row[:-1]) + f",{row[-1]}\n")
    (folder / "flights.json").write_text(json.dumps(_clean({"perception": pr, "flights": res["flights"]}), indent=1))
    return folder


def run_pickup_campaign(*, out_dir: Path, world_path: Path, n: int, seed: int, modes: tuple[str, ...],
                        lift_speeds: tuple[float, ...] = (0.5,), workers: int | None = None, weights: Path | None = None,
                        figures: bool = True, plan_cache: bool = True, plan_cache_dir: Path | None = None,
                        label_fraction: float = 0.0, mislabel_fraction: float = 0.0) -> dict:
    """Run a pickup campaign (module docstring); returns the campaign.json document.

    ``label_fraction`` (range [0, 1], default 0: no labels) of the boxes carry a printed label
    declaring their true mass, ``mislabel_fraction`` (range [0, 1], default 0) of those another
    class's (:func:`lab.campaign.parcel_label`); the photo shows it, the mass flown is decided by
    :func:`companion.perception.label.decide_weight`, and a label read is checked by the mission
    in the pull (``label_check`` per flight; ``label_checks`` in the document).

    Raises
    ------
    ValueError
        A lift speed outside (0, 3] m/s, a fraction outside [0, 1], an unknown mode.
    lab.world.WorldError
        An unreadable or invalid world file.
    """
    from lab.campaign import CampaignSettings, _clean, _Perception
    from lab.engines import make_engine
    from lab.pickup_report import write_pickup_report

    dist = load_pickup_world(world_path)
    if not all(math.isfinite(v) and 0.0 < v <= 3.0 for v in lift_speeds):
        raise ValueError(f"--lift-speeds must be in (0, 3] m/s, got {lift_speeds}")
    t0 = time.perf_counter()
    # every sample's photo is classified (the mission's safety rules use the predicted mass); plans
    # are made for the image modes only
    checked = tuple(m for m in modes if m not in PICKUP_ONLY_MODES) or ("cdob",)  # checked as the paper's modes
    perception = _Perception(CampaignSettings(out_dir=out_dir, n=n, seed=seed, modes=checked, weights=weights,
                                              plan_cache=plan_cache, plan_cache_dir=plan_cache_dir,
                                              label_fraction=label_fraction, mislabel_fraction=mislabel_fraction))
    args, perceived = [], {}
    for i in range(n):
        perceived[i], task = _sample_task(perception, dist, seed, i, modes, lift_speeds)
        args.append(task)
    engine = make_engine("local", workers)
    flights = []
    try:
        for _, result in engine.run_tasks(fly_pickup_sample, args):
            for f in result["flights"]:
                f["perception"] = perceived.get(f["sample"])
                flights.append(f)
    finally:
        engine.shutdown()
    flights.sort(key=lambda f: (f["sample"], f["mode"], f["lift_speed_m_s"]))
    summary = summarise_pickup(flights)
    doc = {"scenario": "pickup", "settings": {"world": str(world_path), "n": n, "seed": seed, "modes": list(modes),
                                              "lift_speeds_m_s": list(lift_speeds), "label_fraction": label_fraction,
                                              "mislabel_fraction": mislabel_fraction},
           "wall_s": time.perf_counter() - t0, "summary": summary, "paired": paired_pickup(flights),
           "pareto": pareto_rows(summary), "label_checks": label_check_summary(flights),
           "flights": [{k: v for k, v in f.items() if k != "signals"} for f in flights]}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "campaign.json").write_text(json.dumps(_clean(doc), indent=1))
    write_pickup_report(doc, [f for f in flights if "signals" in f], out_dir, figures=figures)
    return doc

