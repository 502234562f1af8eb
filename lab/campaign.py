"""Monte Carlo campaigns: every mode flown in many seeded worlds, in-process (``companion campaign``).

For each sample ``i`` of a campaign seeded ``S``, one world is drawn (:mod:`lab.world`, seeded
from ``SeedSequence([S, i])``), a photo of the box is rendered from the TRUE class with nuisance
(:func:`models.training.boxes.render_box`, as the demo does) and classified by the shipped CNN
(:class:`companion.perception.predictor.Classifier`: its checkpoint and forward pass in NumPy,
so the parent imports PyTorch only to synthesise an LSTM plan the cache lacks; misclassifications and
low-confidence fallbacks included). Every mode is then flown in that world in-process (:func:`lab.inprocess.simulate_payload_hover`:
the companion's ControlPipeline on the stub's Simulator), and so is each feedback loop without a
box, same world and seed. Each mode flies :func:`companion.control.pipeline.config_for_mode` (so
``cdob`` is the velocity DOB, as ``companion fly --dob cdob``). An image-based mode (``idob``: the
robust feed-forward of :mod:`companion.control.robust`; ``idob-scheduled``: the plan on schedule;
``idob-causal``: the causal plan on schedule; ``idob-lstm``: ``idob`` with its plan synthesised
against the LSTM's ``d_p`` instead of the output-disturbance profile ``d_out`` the others use, to
measure what the LSTM adds) flies the DOB its plans are synthesised against
(``cdob``'s) and is compared against that loop flown without a box and without feed-forward;
every other mode against itself without a box. The box-induced peak is
``max |e_z(t) - e_z_nobox(t)|`` over the carry and release window ``[t_grasp, t_release + 2 s]``.
On a missed grasp (nothing picked up) the paired ratio compares the height-error peaks
``peak_err_m`` (the baseline's box-induced peak is 0 there by construction).

Flights start in hover at the reference (no take-off) with the grasp at 3.5 s and the release at
13.5 s (the shipped plans' 10 s carry), 16 s in all: 1.5 s of settling and 2 s of pre-grasp
hover (the thrust-noise window) before the grasp.

The learning-filter plans (~1 s of synthesis each) are computed once per (predicted class,
filter kind, disturbance source) in the parent process and shipped to the workers with the tasks; the workers import
no torch. Flights are deterministic functions of ``(seed, sample)``, whatever the engine.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lab.world import CLASS_MASS_STEP_KG, WorldSample, load_world, sample_world, stub_params_for

#: The weight classes the photos are rendered for.
_CLASSES = (1, 2, 3, 4, 5)

__all__ = ["IMAGE_MODES", "CampaignSettings", "thrust_noise_pct", "fly_sample", "head_to_head", "run_campaign",
           "replay_sample", "summarise"]

_LOG = logging.getLogger(__name__)

#: Image-based modes and the learning-filter kind each flies.
IMAGE_MODES = {"idob": "lookahead", "idob-scheduled": "lookahead", "idob-causal": "causal", "idob-lstm": "lookahead"}
#: Image-based modes whose plan is synthesised against the LSTM's ``d_p``
#: (``companion.idob.plan_from_frames(disturbance="lstm")``); the others against ``d_out`` (the default).
LSTM_MODES = ("idob-lstm",)
#: The pair whose head-to-head measures what the LSTM adds (same robust flight, plan from d_p vs d_out).
LSTM_PAIR = ("idob-lstm", "idob")
#: Image-based modes that fly the robust feed-forward (the others fly their plan on schedule).
ROBUST_MODES = ("idob", "idob-lstm")
#: The feedback loop the image-based modes fly (the DOB their plans are synthesised against: the
#: velocity DOB ``cdob`` flies, see :data:`companion.control.pipeline.MODE_DOB`).
IMAGE_LOOP = "cdob"
#: Window after the grasp and release commands that the release side of the peak spans, s.
RELEASE_WINDOW_S = 2.0
#: Floor of a baseline's box-induced peak in the paired ratios (a missed grasp gives exactly 0), m.
RATIO_FLOOR_M = 1e-4


def feedback_mode(mode: str) -> str:
    """The feedback loop a mode flies (the image-based modes: :data:`IMAGE_LOOP`)."""
    return IMAGE_LOOP if mode in IMAGE_MODES else mode


@dataclass(frozen=True)
class CampaignSettings:
    """What a campaign flies (see ``companion campaign --help``)."""

    out_dir: Path
    n: int = 40
    seed: int = 0
    modes: tuple[str, ...] = ("cdob", "idob")
    world_path: Path | None = None
    workers: int | None = None
    engine: str = "local"
    ray_address: str | None = None
    weights: Path | None = None
    t_grasp_s: float = 3.5
    t_release_s: float = 13.5
    duration_s: float = 16.0
    progress: bool = True
    figures: bool = True
    extra: dict = field(default_factory=dict)
    #: Keep and reuse plans on disk between campaigns (:mod:`lab.plan_cache`); ``plan_cache_dir``
    #: None: :func:`lab.plan_cache.default_cache_dir`.
    plan_cache: bool = True
    plan_cache_dir: Path | None = None
    #: The base of every mode's configuration (``companion.control.settings.PipelineConfig``; None:
    #: the defaults); each mode sets its observer and, for the DOB modes, its DOB on top.
    pipeline: Any = None
    #: Fraction of the samples whose box carries a printed shipping label declaring its true mass
    #: (:func:`parcel_label`; 0: no labels, the photos and plans of the CNN alone), and fraction
    #: of those labels declaring a wrong weight (another class's). Range [0, 1] each.
    label_fraction: float = 0.0
    mislabel_fraction: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.n <= 1_000_000:
            raise ValueError(f"--n must be in 1..1000000, got {self.n}")
        if not self.modes:
            raise ValueError("--modes is empty")
        for name in ("label_fraction", "mislabel_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {v}")
        if len(set(self.modes)) != len(self.modes):
            raise ValueError(f"--modes lists a mode twice: {','.join(self.modes)}")
        from companion.control.pipeline import config_for_mode

        for m in self.modes:
            if m in IMAGE_MODES:
                continue
            try:
                config_for_mode(m)
            except ValueError:
                raise ValueError(f"unknown mode {m!r}; choose from the pipeline's observers or "
                                 f"{', '.join(IMAGE_MODES)}") from None


def flight_seed(seed: int, sample: int) -> int:
    """The stub's noise seed of sample ``sample`` (shared by all of its flights)."""
    return int(np.random.SeedSequence([int(seed), int(sample), 1]).generate_state(1)[0])


def photo_seed(seed: int, sample: int) -> int:
    """The renderer's scene seed of sample ``sample``."""
    return int(np.random.SeedSequence([int(seed), int(sample), 2]).generate_state(1)[0])


def parcel_label(settings: CampaignSettings, sample: int, world: WorldSample) -> tuple[Any, bool]:
    """``(label or None, mislabelled)`` of sample ``sample``'s box: with probability
    ``settings.label_fraction`` a label declaring the world's true mass (or, with probability
    ``settings.mislabel_fraction``, another class's), from the stream ``(seed, sample, 3)``."""
    from models.training.box_label import draw_parcel

    _, label, wrong = draw_parcel((settings.seed, sample, 3), world.box_class, CLASS_MASS_STEP_KG, len(_CLASSES),
                                  label_fraction=settings.label_fraction,
                                  mislabel_fraction=settings.mislabel_fraction, true_mass_kg=world.box_mass_kg)
    return label, wrong


def thrust_noise_pct(t_s: np.ndarray, thrust_norm: np.ndarray, t_grasp_s: float, window_s: float = 2.0) -> float:
    """Thrust noise: std of the normalised thrust over the ``window_s`` before the grasp, % of its mean."""
    t = np.asarray(t_s, dtype=float)
    th = np.asarray(thrust_norm, dtype=float)
    sel = (t >= t_grasp_s - window_s) & (t < t_grasp_s) & np.isfinite(th)
    if np.count_nonzero(sel) < 2:
        return math.nan
    mean = float(np.mean(th[sel]))
    return float(100.0 * np.std(th[sel]) / mean) if mean > 0.0 else math.nan


def _fly_loop(feedback: str, runs: list[tuple[str, bool, Any]], world: WorldSample, seed: int,
              timing: tuple[float, float, float], pipeline: Any = None) -> list[tuple[Any, dict | None]]:
    """Fly the runs ``(mode, box, plan)`` of one feedback loop in one world; ``(OfflineResult, robust summary)`` each.

    ``plan`` is a :class:`FlightPlan` or None.

    The runs share their start up to the grasp, which is flown once
    (:func:`lab.inprocess.simulate_payload_hovers`: each run is value for value its own flight).
    """
    from companion.control.pipeline import config_for_mode
    from lab.inprocess import simulate_payload_hovers

    t_grasp, t_release, duration = timing
    cfg = config_for_mode(feedback, pipeline)
    branches, robust = [], []
    for mode, box, shipped in runs:
        ff = None
        if box and shipped is not None:
            ff = shipped.feedforward
            if mode in ROBUST_MODES:
                from companion.idob import robust_feedforward

                # fresh per flight (it keeps the flight's evidence), on the kernels the parent computed
                ff = robust_feedforward(ff, cfg, kernels=shipped.kernels)
            elif any(ff is other for _, other in branches):
                ff = copy.copy(ff)  # a scheduled plan (stateless) shared by two modes: one object per flight
        branches.append((world.box_mass_kg if box else 0.0, ff))
        summary = getattr(ff, "summary", None)
        robust.append(summary if callable(summary) else None)
    results = simulate_payload_hovers(branches, cfg, stub_params_for(world), seed, duration_s=duration,
                                      t_grasp_s=t_grasp, t_release_s=t_release)
    return [(r, summary() if summary is not None else None) for r, summary in zip(results, robust)]


def fly_sample(sample: int, world: dict, seed: int, modes: tuple[str, ...], plans: dict, perception: dict,
               timing: tuple[float, float, float], keep_signals: bool = False, pipeline: Any = None) -> dict:
    """Fly every mode of one sample and each feedback loop's no-box run (a pure task function).

    ``pipeline`` is the base configuration (:attr:`CampaignSettings.pipeline`).

    Returns ``{"sample", "flights": [...], "signals": {run: OfflineResult} (if asked)}``.
    """
    # Each flight's robust-layer decisions are kept in its record (``robust``: missed grasps,
    # re-plans, events); printed from the workers, their warnings only broke the progress bar.
    logging.getLogger("companion.control.robust").setLevel(logging.ERROR)
    w = WorldSample(**world)
    t_grasp, t_release, _ = timing
    lo, hi = t_grasp, t_release + RELEASE_WINDOW_S
    nobox, flown = {}, {}
    for fb in sorted({feedback_mode(m) for m in modes}):
        box_modes = [m for m in modes if feedback_mode(m) == fb]
        runs = [(fb, False, None)] + [(m, True, plans.get(m)) for m in box_modes]
        (nobox[fb], _), *box_runs = _fly_loop(fb, runs, w, seed, timing, pipeline)
        flown.update(zip(box_modes, box_runs))
    flights, signals = [], {}
    for fb, r in nobox.items():
        signals[f"{fb}-nobox"] = r
    for mode in modes:
        r, robust = flown[mode]
        ref = nobox[feedback_mode(mode)]
        sel = (r.t_s >= lo) & (r.t_s <= hi)
        diff = np.abs(r.e_z_m - ref.e_z_m)[sel]
        err = np.abs(r.e_z_m)[sel]
        z = r.pos_m[:, 2]
        flights.append({
            "mode": mode, "sample": sample, "seed": seed,
            "world": {**{k: world[k] for k in ("box_class",)}, "predicted_class": perception.get("predicted_class"),
                      **{k: world[k] for k in ("box_mass_kg", "onset_delay_s", "release_delay_s", "transient_s",
                                              "shape", "missed_grasp", "mass_scale", "thrust_scale",
                                              "motor_time_constant_s", "noise_scale", "gust_peak_m_s",
                                              "gust_duration_s", "gust_start_s")}},
            "perception": {k: perception.get(k) for k in ("weight_source", "planned_mass_kg", "label_read",
                                                           "declared_mass_kg", "mislabelled", "label_conflict")},
            "feedforward": mode in IMAGE_MODES and plans.get(mode) is not None,
            "crashed": bool(r.crashed), "min_z_m": float(np.min(z)),
            "box_induced_peak_m": float(np.nanmax(diff)) if diff.size else math.nan,
            "peak_err_m": float(np.nanmax(err)) if err.size else math.nan,
            "thrust_noise_pct": thrust_noise_pct(r.t_s, r.thrust_norm, t_grasp),
            **({"robust": robust} if robust is not None else {}),
        })
        signals[mode] = r
    out = {"sample": sample, "flights": flights}
    if keep_signals:
        out["signals"] = signals
    return out


def warm_worker() -> None:
    """Import and run the flight code once (numba kernels loaded) so the first task is not slower."""
    from companion.control.sync import warm_kernels
    from lab.inprocess import simulate_payload_hover

    simulate_payload_hover(duration_s=0.05)
    warm_kernels()  # the robust feed-forward's monitor


# ----------------------------------------------------------------------------- perception and plans
def _plan_key(mode: str) -> tuple[str, str]:
    """(learning-filter kind, disturbance source) of an image-based mode's plan."""
    return IMAGE_MODES[mode], "lstm" if mode in LSTM_MODES else "dout"


class _Perception:
    """Renders, reads the label (when the campaign has labels), classifies and plans in the
    parent process. A plan is made for the mass flown (the label's declared mass or the CNN
    class's; :func:`companion.perception.label.decide_weight`), and cached per (mass in grams,
    filter kind, disturbance source): CNN-only samples share their class's plan, each labelled
    box has its own (one synthesis per distinct declared mass; after the first plan, which solves the
    linear programme the classes share, about 0.03 s each)."""

    def __init__(self, settings: CampaignSettings) -> None:
        from companion.control.pipeline import config_for_mode
        from companion.idob import load_classifier

        self.carry_s = settings.t_release_s - settings.t_grasp_s
        self.settings = settings
        self.weights = settings.weights
        self.classifier = load_classifier(settings.weights)
        self._predictor = None
        self.pipeline = config_for_mode(IMAGE_LOOP, settings.pipeline)
        self.cache: dict[tuple[int, str, str], Any] = {}
        self.shipped: dict[tuple, FlightPlan | None] = {}
        self.plans_seen: set[tuple[int, str, str]] = set()
        self.from_disk: set[tuple[int, str, str]] = set()
        self.base_pipeline = settings.pipeline
        self.image_modes = tuple(m for m in settings.modes if m in IMAGE_MODES)
        self.synthesised = 0
        self.disk = None
        if settings.plan_cache:
            from lab.plan_cache import PlanCache, default_cache_dir, plan_fingerprint

            self.disk = PlanCache(settings.plan_cache_dir or default_cache_dir(),
                                  plan_fingerprint(settings.weights, self.pipeline, self.carry_s))

    def perceive(self, seed: int, sample: int, world: WorldSample) -> tuple[dict, dict]:
        """(perception record, {mode: feed-forward or None}) of one sample."""
        from companion.perception.label import decide_weight, read_label
        from models.training.boxes import render_box

        label, wrong = parcel_label(self.settings, sample, world) if self.settings.label_fraction > 0 else (None, False)
        frame = render_box(world.box_class, seed=photo_seed(seed, sample), label=label)
        pred = self.classifier.classify([frame])
        reading = read_label(frame) if self.settings.label_fraction > 0 else None
        decision = decide_weight(reading, pred.mass_kg, pred.confidence, pred.fallback)
        rec = {"predicted_class": int(pred.class_k), "confidence": float(pred.confidence),
               "fallback": decision.fallback, "weight_source": decision.weight_source,
               "planned_mass_kg": float(decision.mass_kg), "label": label is not None, "label_read": reading is not None,
               "declared_mass_kg": None if label is None else float(label.declared_mass_kg), "mislabelled": wrong,
               "label_conflict": decision.label_conflict,
               "label_read_mass_kg": None if reading is None else float(reading.declared_mass_kg),
               "cnn_mass_kg": float(pred.mass_kg), "cnn_fallback": bool(pred.fallback)}
        plans: dict[str, Any] = {}
        for mode in self.image_modes:
            key = (int(round(decision.mass_kg * 1000)), *_plan_key(mode))
            plans[mode] = None if decision.fallback else self._flight_plan(key, mode, frame)
        return rec, plans

    def _flight_plan(self, key: tuple[int, str, str], mode: str, frame: Any) -> "FlightPlan | None":
        """The :class:`FlightPlan` of a plan key and mode: from memory, else from the disk cache (which
        keeps it beside the full plan: read back, it needs nothing of the synthesis here either), else made
        from the full plan (:meth:`_plan`)."""
        from companion.control.pipeline import config_for_mode
        from companion.idob import light_feedforward, robust_kernels_for

        robust = mode in ROBUST_MODES
        fkey = ("flight", *key, robust)
        if fkey not in self.shipped:
            fp = self.disk.get(fkey) if self.disk is not None else None
            if fp is not None:
                self.from_disk.add(key)
            else:
                ff = self._plan(key, frame)
                if ff is not None:
                    cfg = config_for_mode(feedback_mode(mode), self.base_pipeline)  # the flight's (_fly_loop)
                    fp = FlightPlan(light_feedforward(ff), robust_kernels_for(ff, cfg) if robust else None)
                    if self.disk is not None:
                        self.disk.put(fkey, fp)
            self.shipped[fkey] = fp
            self.plans_seen.add(key)
        return self.shipped[fkey]

    @property
    def predictor(self) -> Any:
        """The whole perception chain (PyTorch), loaded when an LSTM plan is first synthesised."""
        if self._predictor is None:
            from companion.idob import load_predictor

            self._predictor = load_predictor(self.weights, self.carry_s)
        return self._predictor

    def _plan(self, key: tuple[int, str, str], frame: Any) -> Any:
        """The full plan (``PlanFeedforward``, or None if it failed) of a key: memory, disk, or synthesised.

        A plan against the class's ``d_out`` is synthesised from the class's mass and the prior
        alone (what :func:`companion.idob.plan_from_frames` does with the class forced, without
        PyTorch, whose import cost a first campaign about 2 s); one against the LSTM's ``d_p``
        goes through the whole perception chain.
        """
        from companion.idob import certified_plan, plan_from_frames

        if key not in self.cache:
            ff = self.disk.get(key) if self.disk is not None else None
            if ff is None:
                mass_g, kind, disturbance = key
                if disturbance == "dout":  # from the mass and the prior alone: no PyTorch
                    from companion.perception.predictor import PredictorConfig

                    d_out = PredictorConfig(t_carry_s=self.carry_s).output_disturbance(
                        mass_g / 1000.0, getattr(self.pipeline, "profile", None))
                    ff = certified_plan(d_out, pipeline_config=self.pipeline, carry_s=self.carry_s,
                                        filter_kind=kind)[0]
                else:
                    # the mass the key says (the label's or the classifier's class; PyTorch's could
                    # differ from the classifier's in a near-tie)
                    ff = plan_from_frames([frame], source=f"{mass_g} g", predictor=self.predictor,
                                          pipeline_config=self.pipeline, carry_s=self.carry_s, filter_kind=kind,
                                          disturbance=disturbance, min_confidence=0.0,
                                          force_mass_kg=mass_g / 1000.0).feedforward
                self.synthesised += 1
                if self.disk is not None and ff is not None:
                    self.disk.put(key, ff)
            self.cache[key] = ff
        return self.cache[key]


@dataclass(frozen=True)
class FlightPlan:
    """An image mode's plan as a task carries it to a worker: the feed-forward over the plan's
    sequences (``companion.idob.light_feedforward``) and, for the robust modes, the loop's
    responses (``companion.control.robust.robust_kernels``). No synthesis objects: a worker
    unpickles it without importing the synthesis stack (python-control, which it used before, cost
    each worker about 1 s)."""

    feedforward: Any
    kernels: Any = None


# ----------------------------------------------------------------------------- summaries
def _stats(v: list[float]) -> dict:
    a = np.asarray([x for x in v if x is not None and math.isfinite(x)], dtype=float)
    if a.size == 0:
        return {"median": None, "p90": None, "p99": None, "max": None}
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(np.max(a))}


def _missed(f: dict) -> bool:
    return bool(f.get("world", {}).get("missed_grasp", False))


def paired_metric(f: dict) -> str:
    """The flight's key the paired ratios compare: ``peak_err_m`` on a missed grasp (where a
    feedback baseline's box-induced peak is 0 by construction), else ``box_induced_peak_m``."""
    return "peak_err_m" if _missed(f) else "box_induced_peak_m"


def paired_ratios(flights: list[dict]) -> dict[str, list[tuple[int, float]]]:
    """Per mode: (sample, peak / best feedback baseline's peak in the same sample), the peak being
    :func:`paired_metric`'s."""
    by_sample: dict[int, dict[str, dict]] = {}
    for f in flights:
        by_sample.setdefault(f["sample"], {})[f["mode"]] = f
    out: dict[str, list[tuple[int, float]]] = {}
    for s, runs in sorted(by_sample.items()):
        base = [f[paired_metric(f)] for m, f in runs.items() if m not in IMAGE_MODES
                and f.get(paired_metric(f)) is not None and math.isfinite(f[paired_metric(f)])]
        if not base:
            continue
        best = max(min(base), RATIO_FLOOR_M)
        for m, f in runs.items():
            out.setdefault(m, []).append((s, f[paired_metric(f)] / best))
    return out


def head_to_head(flights: list[dict], mode: str, other: str) -> dict | None:
    """``mode`` against ``other`` sample by sample (the peak being :func:`paired_metric`'s).

    Returns None when no sample flew both; else ``n``, ``ratio_median`` / ``ratio_p10`` /
    ``ratio_p90`` (``mode``'s peak over ``other``'s, the latter floored at :data:`RATIO_FLOOR_M`),
    ``diff_median_m`` and ``diff_mean_m`` (``mode - other``, m), ``lower_fraction`` /
    ``higher_fraction`` (``mode`` lower / higher by more than 1 %), ``max_abs_diff_m`` and the
    two-sided Wilcoxon signed-rank ``p_value`` of the differences (None when all are zero).
    """
    from scipy.stats import wilcoxon

    by_sample: dict[int, dict[str, dict]] = {}
    for f in flights:
        by_sample.setdefault(f["sample"], {})[f["mode"]] = f
    a, b = [], []
    for runs in by_sample.values():
        if mode in runs and other in runs:
            fa, fb = runs[mode], runs[other]
            va, vb = fa.get(paired_metric(fa)), fb.get(paired_metric(fb))
            if va is not None and vb is not None and math.isfinite(va) and math.isfinite(vb):
                a.append(va)
                b.append(vb)
    if not a:
        return None
    va, vb = np.asarray(a), np.asarray(b)
    r, d = va / np.maximum(vb, RATIO_FLOOR_M), va - vb
    p = float(wilcoxon(d).pvalue) if np.any(d != 0.0) else None
    return {"mode": mode, "other": other, "n": int(va.size), "ratio_median": float(np.median(r)),
            "ratio_p10": float(np.percentile(r, 10)), "ratio_p90": float(np.percentile(r, 90)),
            "diff_median_m": float(np.median(d)), "diff_mean_m": float(np.mean(d)),
            "lower_fraction": float(np.mean(r < 0.99)), "higher_fraction": float(np.mean(r > 1.01)),
            "max_abs_diff_m": float(np.max(np.abs(d))), "p_value": p}


def summarise(flights: list[dict]) -> tuple[dict, dict]:
    """``(summary, paired)`` per mode (see the module docstring of ``companion.commands.campaign``)."""
    summary = {}
    for mode in dict.fromkeys(f["mode"] for f in flights):
        fl = [f for f in flights if f["mode"] == mode]
        summary[mode] = {"n": len(fl), "crash_rate": float(np.mean([f["crashed"] for f in fl])),
                         "box_induced_peak_m": _stats([f["box_induced_peak_m"] for f in fl]),
                         "peak_err_m": _stats([f.get("peak_err_m") for f in fl]),
                         "missed_grasp_peak_err_m": _stats([f.get("peak_err_m") for f in fl if _missed(f)]),
                         "thrust_noise_pct_median": _stats([f["thrust_noise_pct"] for f in fl])["median"]}
    paired = {}
    missed = {f["sample"] for f in flights if _missed(f)}
    for mode, pairs in paired_ratios(flights).items():
        r = np.array([p[1] for p in pairs])
        rm = np.array([p[1] for p in pairs if p[0] in missed])
        paired[mode] = {"n": int(r.size), "ratio_median": float(np.median(r)), "ratio_p90": float(np.percentile(r, 90)),
                        "worse_fraction": float(np.mean(r > 1.0 + 1e-12)),
                        "worse_by_10pct_fraction": float(np.mean(r > 1.1)), "ratio_max": float(np.max(r)),
                        "n_missed": int(rm.size), "missed_ratio_max": float(np.max(rm)) if rm.size else None}
    return summary, paired


# ----------------------------------------------------------------------------- the campaign
def _tasks(settings: CampaignSettings, dist: dict, perception: _Perception | None, progress: Callable | None):
    timing = (settings.t_grasp_s, settings.t_release_s, settings.duration_s)
    for i in range(settings.n):
        w = sample_world(dist, settings.seed, i, t_grasp_s=settings.t_grasp_s, t_release_s=settings.t_release_s)
        rec, plans = perception.perceive(settings.seed, i, w) if perception else ({}, {})
        yield i, rec, (i, w.to_dict(), flight_seed(settings.seed, i), settings.modes, plans, rec, timing, False,
                       settings.pipeline)


def run_campaign(settings: CampaignSettings) -> dict:
    """Fly the campaign, write ``campaign.json`` and ``report.md``; returns the JSON document.

    Ctrl-C stops it: the finished flights are kept and a partial report is written.

    The parent runs its linear algebra (the CNN's products) on one BLAS thread meanwhile: the
    workers already use every core, and a second OpenBLAS thread in the parent spins between the
    CNN's small products (measured: 0.7-1.3 s of CPU taken from the workers in a 40-sample
    campaign on two cores, about a third of the parent's CPU).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return _run_campaign(settings)


def _run_campaign(settings: CampaignSettings) -> dict:
    """:func:`run_campaign`, with the parent's thread pools already limited."""
    from lab.engines import make_engine
    from mavkit.config import to_mapping

    t0 = time.perf_counter()
    out = settings.out_dir
    dist = load_world(settings.world_path)  # a bad world file is refused before --out is made
    out.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.engine, settings.workers, settings.ray_address)
    engine.warm(warm_worker)  # workers start up while the parent does perception and plans
    needs_images = any(m in IMAGE_MODES for m in settings.modes)
    perception = _Perception(settings) if needs_images else None
    perc: dict[int, dict] = {}
    t_perc = 0.0

    def stream():
        # Tasks are handed to the engine as they are perceived: the workers fly the first
        # samples while the parent still renders, classifies and synthesises plans.
        nonlocal t_perc
        tasks = _tasks(settings, dist, perception, None)
        while True:
            t = time.perf_counter()
            item = next(tasks, None)
            t_perc += time.perf_counter() - t
            if item is None:
                return
            i, rec, args = item
            perc[i] = rec
            yield args

    results: dict[int, dict] = {}
    interrupted = False
    bar = _bar(settings.n, settings.progress)
    t_fly = time.perf_counter()
    try:
        for i, res in engine.run_tasks(fly_sample, stream()):
            results[i] = res
            bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
        _LOG.warning("interrupted: keeping %d finished samples of %d", len(results), settings.n)
    finally:
        bar.close()
        engine.shutdown()
    t_fly = time.perf_counter() - t_fly
    flights = [f for i in sorted(results) for f in results[i]["flights"]]
    for f in flights:
        f["perception"] = perc.get(f["sample"], {})
    summary, paired = summarise(flights) if flights else ({}, {})
    elapsed = time.perf_counter() - t0
    n_nobox = len(results) * len({feedback_mode(m) for m in settings.modes})
    doc = {
        "settings": {"n": settings.n, "seed": settings.seed, "modes": list(settings.modes),
                     "world_file": str(settings.world_path or "warehouse (default)"), "engine": settings.engine,
                     "workers": engine.workers, "ray_address": settings.ray_address, "t_grasp_s": settings.t_grasp_s,
                     "t_release_s": settings.t_release_s, "duration_s": settings.duration_s,
                     "label_fraction": settings.label_fraction, "mislabel_fraction": settings.mislabel_fraction,
                     "interrupted": interrupted, "samples_done": len(results),
                     "pipeline": None if settings.pipeline is None else to_mapping(settings.pipeline)},
        "world": dist,
        "flights": flights,
        "summary": summary,
        "paired": paired,
        "lstm_contribution": head_to_head(flights, *LSTM_PAIR) if set(LSTM_PAIR) <= set(settings.modes) else None,
        "elapsed_s": elapsed,
        "flights_per_s": len(flights) / elapsed if elapsed > 0 else None,
        "timing": {"perception_and_plans_s": t_perc, "flying_s": t_fly, "nobox_runs": n_nobox,
                   "simulated_runs_per_s_while_flying": (len(flights) + n_nobox) / t_fly if t_fly > 0 else None,
                   "plans": len(perception.plans_seen) if perception else 0,
                   "plans_synthesised": perception.synthesised if perception else 0,
                   "plans_from_disk_cache": len(perception.from_disk) if perception else 0},
    }
    (out / "campaign.json").write_text(json.dumps(_clean(doc), indent=1))
    from lab.campaign_report import write_report

    write_report(doc, out, ratios=paired_ratios(flights), image_modes=tuple(IMAGE_MODES), figures=settings.figures)
    return doc


def replay_sample(run_dir: Path, sample: int, *, weights: Path | None = None) -> Path:
    """Fly sample ``sample`` of the campaign in ``run_dir`` again alone; writes its signals.

    Returns the folder written (``run_dir/sample_<I>``: one ``<run>.csv`` per flight and ``flights.json``).

    Raises
    ------
    ValueError
        No readable ``campaign.json`` in ``run_dir`` or a sample outside the campaign.
    """
    try:
        doc = json.loads((Path(run_dir) / "campaign.json").read_text())
        st = doc["settings"]
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{run_dir}: not a campaign folder ({exc})") from None
    if doc.get("scenario") == "pickup":
        raise ValueError(f"{run_dir} is a pickup campaign: lab.pickup_campaign.replay_pickup_sample replays it")
    if "world_file" not in st:
        raise ValueError(f"{run_dir}: campaign.json has no world_file setting (not a campaign of this version)")
    if not 0 <= sample < int(st["n"]):
        raise ValueError(f"sample {sample} is outside 0..{int(st['n']) - 1}")
    world_file = st["world_file"]
    pipeline = None
    if st.get("pipeline") is not None:
        from companion.control.settings import PipelineConfig
        from mavkit.config import from_mapping

        pipeline = from_mapping(PipelineConfig, st["pipeline"])
    settings = CampaignSettings(pipeline=pipeline, out_dir=Path(run_dir), n=int(st["n"]), seed=int(st["seed"]), modes=tuple(st["modes"]),
                                world_path=None if world_file.startswith("warehouse (default)") else Path(world_file),
                                weights=weights, t_grasp_s=st["t_grasp_s"], t_release_s=st["t_release_s"],
                                duration_s=st["duration_s"], label_fraction=float(st.get("label_fraction", 0.0)),
                                mislabel_fraction=float(st.get("mislabel_fraction", 0.0)))
    dist = doc["world"]
    w = sample_world(dist, settings.seed, sample, t_grasp_s=settings.t_grasp_s, t_release_s=settings.t_release_s)
    needs_images = any(m in IMAGE_MODES for m in settings.modes)
    rec, plans = _Perception(settings).perceive(settings.seed, sample, w) if needs_images else ({}, {})
    res = fly_sample(sample, w.to_dict(), flight_seed(settings.seed, sample), settings.modes, plans, rec,
                     (settings.t_grasp_s, settings.t_release_s, settings.duration_s), keep_signals=True,
                     pipeline=settings.pipeline)
    folder = Path(run_dir) / f"sample_{sample}"
    folder.mkdir(parents=True, exist_ok=True)
    for name, r in res["signals"].items():
        _write_signals(r, folder / f"{name}.csv")
    (folder / "flights.json").write_text(json.dumps(_clean({"perception": rec, "flights": res["flights"]}), indent=1))
    return folder


def _write_signals(r: Any, path: Path) -> None:
    cols = {"t_s": r.t_s, "z_ref_m": r.ref_pos_m[:, 2], "z_m": r.pos_m[:, 2], "vz_m_s": r.vel_m_s[:, 2],
            "z_meas_m": r.z_meas_m, "e_z_m": r.e_z_m, "u_bar_n": r.u_bar_n, "d_hat_n": r.d_hat_n, "d_f_n": r.d_f_n,
            "u1_n": r.u1_n, "thrust_norm": r.thrust_norm, "box_force_n": r.box_force_n}
    data = np.column_stack(list(cols.values()))
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")


def _clean(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, unit="sample", desc="campaign")


