"""The image-based DOB's glue: photo -> prediction -> certified feed-forward plan -> flight.

:func:`plan_from_image` runs the perception chain (CNN class -> mass -> output-disturbance
profile -> LSTM -> predicted input disturbance ``d_p``) and the learning-filter synthesis on
the flight's own nominal tracking system (the same C, Q and D the flight uses), and returns
a :class:`PlanFeedforward` together with a JSON-ready summary. It refuses (returns ``None``
with the reason) when the prediction's confidence is below the threshold or the certificate
fails: the caller then flies the conventional DOB, and says so.

:func:`prepare_image_dob` builds the capture hook ``companion fly --dob idob`` runs in the
mission's PLAN_READY hover; the work runs in a :class:`PlanWorker` process, never in a thread
beside the control loop.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["DISTURBANCE_SOURCES", "IDOB_MODES", "ImageFeedforwardError", "ImagePlan", "PlanFeedforward", "PlanWorker",
           "certified_plan", "load_classifier", "load_predictor", "plan_from_frames", "plan_from_image", "prepare_image_dob",
           "presynthesise", "robust_feedforward", "synthesis_params"]

#: The image-based modes: ``idob`` flies the robust feed-forward (:mod:`companion.control.robust`:
#: the plan on schedule, re-planned on evidence), ``idob-scheduled`` the plan on schedule only.
IDOB_MODES = ("idob", "idob-scheduled")
#: What a plan is synthesised against: ``"dout"`` (the default) the class's output-disturbance
#: profile ``d_out`` itself, ``"lstm"`` the LSTM's predicted input disturbance ``d_p`` (the paper's
#: chain). Measured (``python -m bench.run lstm_contribution``, 200 paired warehouse worlds): the
#: LSTM's ``d_p`` differs from ``d_out`` by 0.002-0.005 N RMS of a 1-4.9 N load and the two plans fly
#: the same (head-to-head ratio median 1.000, Wilcoxon p = 0.35), so the simpler path is the default.
DISTURBANCE_SOURCES = ("dout", "lstm")

_LOG = logging.getLogger(__name__)


class ImageFeedforwardError(RuntimeError):
    """The image-based DOB cannot be set up at all (no checkpoint, no image source)."""


class PlanFeedforward:
    """A :class:`~companion.control.certificate.FeedforwardPlan` as the flight loop's feed-forward.

    The plan is one sequence from the grasp through the release, indexed from the control step
    at which the grasp command is sent (negative steps: before the planned grasp, where a
    look-ahead plan already acts). After the release command is sent, the release part is
    re-indexed from that step (``carry_steps`` after the planned grasp), so a late release does
    not misalign it either.
    """

    def __init__(self, plan: Any, carry_steps: int) -> None:
        self.plan = plan
        self.carry_steps = int(carry_steps)

    def value(self, steps_since_grasp: int | None, steps_since_release: int | None) -> float:
        if steps_since_grasp is None:
            return 0.0
        if steps_since_grasp < 0:  # a look-ahead plan starts before the grasp (first_step < 0)
            return self.plan.feedforward_at(steps_since_grasp)
        if steps_since_release is None:
            return self.plan.feedforward_at(steps_since_grasp)
        return self.plan.feedforward_at(self.carry_steps + steps_since_release)


@functools.lru_cache(maxsize=8)
def _robust_loop(pipeline_config: Any) -> Any:
    """The nominal tracking loop (motor lag modelled) of a configuration, one object per configuration:
    the robust layer's responses on it are then computed once for all of its flights."""
    from companion.control.learning import flight_tracking_loop

    return flight_tracking_loop(pipeline_config, actuator_time_constant_s=pipeline_config.vehicle.motor_time_constant_s)


def robust_feedforward(feedforward: PlanFeedforward, pipeline_config: Any, params: Any = None, *,
                       kernels: Any = None) -> Any:
    """A fresh :class:`~companion.control.robust.RobustFeedforward` flying ``feedforward``'s plan.

    One per flight (it keeps the flight's evidence). ``pipeline_config`` is the flight's (the
    plan's nominal loop, the vehicle's mass and motor lag); ``params`` a ``RobustParams`` (default:
    the configuration's ``robust``). ``kernels`` (:func:`robust_kernels_for`, same configuration
    and params) replace the loop: the plan may then be its sequences alone and the synthesis stack is
    not needed here.
    """
    from companion.control.robust import RobustFeedforward

    veh = pipeline_config.vehicle
    loop = _robust_loop(pipeline_config) if kernels is None else None
    return RobustFeedforward(feedforward.plan, feedforward.carry_steps, loop=loop, kernels=kernels,
                             mass_kg=veh.mass_kg, motor_time_constant_s=veh.motor_time_constant_s,
                             params=pipeline_config.robust if params is None else params)


def robust_kernels_for(feedforward: PlanFeedforward, pipeline_config: Any, params: Any = None) -> Any:
    """The :class:`~companion.control.robust.RobustKernels` of ``feedforward``'s plan on the
    configuration's loop (what :func:`robust_feedforward` computes when given none)."""
    from companion.control.robust import robust_kernels

    return robust_kernels(feedforward.plan, _robust_loop(pipeline_config),
                          pipeline_config.robust if params is None else params)


def light_feedforward(feedforward: PlanFeedforward) -> PlanFeedforward:
    """The same feed-forward over the plan's sequences alone (no synthesis objects: light to ship)."""
    return PlanFeedforward(feedforward.plan.sequence(), feedforward.carry_steps)


@dataclass(frozen=True)
class ImagePlan:
    """The outcome of one capture: a feed-forward, or the reason there is none."""

    feedforward: PlanFeedforward | None
    summary: dict
    reason: str = ""


def plan_from_image(image_paths: list[Path], **kwargs: Any) -> ImagePlan:
    """Read and decode the photo file(s) (bounded), then :func:`plan_from_frames`."""
    from companion.perception.camera import read_image_file

    t0 = time.perf_counter()
    frames = [read_image_file(Path(p)) for p in image_paths]
    return plan_from_frames(frames, source=", ".join(str(p) for p in image_paths), t0=t0, **kwargs)


def plan_from_frames(frames: list[np.ndarray], *, source: str, predictor: Any, pipeline_config: Any, carry_s: float,
                     force_class: int | None = None, min_confidence: float | None = None,
                     filter_kind: str = "causal", disturbance: str = "dout", t0: float | None = None,
                     read_labels: bool = True, force_mass_kg: float | None = None,
                     synthesise: bool = True) -> ImagePlan:
    """Predict from decoded frame(s) and synthesise the certified feed-forward (blocking; ~1-2 s).

    The plan is made for the mass flown: the parcel label's declared mass when it is read and the
    rule of :func:`companion.perception.label.decide_weight` flies it, else the CNN class's mass.
    The synthesis runs on that mass's disturbance (the plan scales with it).

    Parameters
    ----------
    frames : list of numpy.ndarray
        Decoded photo(s) of the box (OpenCV BGR, gray or BGRA); several are voted over.
    source : str
        Where they came from (for the summary and logs).
    predictor : companion.perception.predictor.Predictor
    pipeline_config : companion.control.pipeline.PipelineConfig
        The flight's control law (the nominal tracking system is built from it).
    carry_s : float
        Planned time between the grasp and the release commands, s.
    force_class : int, optional
        Replace the predicted class (misclassification studies).
    min_confidence : float, optional
        Override the predictor's fallback threshold.
    filter_kind : {"causal", "lookahead"}
    disturbance : {"dout", "lstm"}, default "dout"
        The disturbance the plan is synthesised against: the class's output-disturbance profile
        ``d_out`` flown directly, or the LSTM's predicted input disturbance ``d_p`` (the paper's
        chain; it measured the same, see :data:`DISTURBANCE_SOURCES`).
    t0 : float, optional
        ``time.perf_counter()`` at the capture (default: now).
    read_labels : bool, default True
        Read the parcel's label off the frames (:func:`companion.perception.weight.read_frames_label`).
    force_mass_kg : float, optional
        Plan for this mass, whatever was predicted (the campaign's plans, made per mass flown);
        the prediction's fallback then no longer applies.
    synthesise : bool, default True
        False: stop after the prediction (the plan has no feed-forward; its summary has the
        flown class and mass), for the pickup's pull plan.
    """
    from companion.perception.label import decide_weight
    from companion.perception.weight import read_frames_label

    if disturbance not in DISTURBANCE_SOURCES:
        raise ValueError(f"disturbance must be one of {', '.join(DISTURBANCE_SOURCES)}, got {disturbance!r}")
    t0 = time.perf_counter() if t0 is None else t0

    pred = predictor.predict_frames(frames, source=source, _t0=t0)
    threshold = predictor.config.confidence_threshold if min_confidence is None else min_confidence
    label = read_frames_label(frames) if read_labels and force_mass_kg is None else None
    decision = decide_weight(label, pred.mass_kg, pred.confidence, pred.confidence < threshold)
    summary: dict = {
        "source": source,
        "frames": len(frames),
        "predicted_class": int(pred.class_k),
        "forced_class": force_class,
        "mass_kg": float(pred.mass_kg),
        "confidence": float(pred.confidence),
        "cnn_fallback": bool(pred.confidence < threshold),
        "probabilities": [float(p) for p in pred.probabilities],
        "prediction_ms": float(pred.latency_ms),
        "disturbance": disturbance,
        "weight_source": decision.weight_source,
        "label_text": None if label is None else label.text,
        "declared_mass_kg": None if label is None else label.declared_mass_kg,
        "label_conflict": decision.label_conflict,
    }
    fallback = decision.fallback
    if force_mass_kg is not None:
        mass_flown, fallback = float(force_mass_kg), False
        summary["flown_class"] = None
    elif force_class is not None:
        if force_class not in predictor.classes:
            raise ImageFeedforwardError(f"--force-class {force_class}: classes are {list(predictor.classes)}")
        mass_flown = predictor.class_mass_kg[predictor.classes.index(force_class)]
        summary["flown_class"] = force_class
        _LOG.info("class forced to %d (%.2f kg) instead of the predicted %d", force_class, mass_flown, pred.class_k)
        fallback = pred.confidence < threshold
    else:
        mass_flown = decision.mass_kg
        summary["flown_class"] = int(pred.class_k) if decision.weight_source != "label" else None
    summary["flown_mass_kg"] = float(mass_flown)
    prior = getattr(pipeline_config, "profile", None)
    d_p = (np.asarray((pred.d_out_n, pred.d_p_n)[disturbance == "lstm"], dtype=float)
           if prior is None and mass_flown == pred.mass_kg
           else _planned_disturbance(predictor, mass_flown, pipeline_config, disturbance))
    if fallback:
        reason = (f"label {label.text} declares {label.declared_mass_kg:.3f} kg, the CNN says class {pred.class_k} "
                  f"with confidence {pred.confidence:.2f}: flying the conventional DOB"
                  if decision.label_conflict and force_class is None else
                  f"prediction confidence {pred.confidence:.2f} below the threshold {threshold:.2f}: "
                  "flying the conventional DOB")
        _LOG.warning(reason)
        return ImagePlan(None, {**summary, "fallback": reason}, reason)
    if not synthesise:  # the prediction alone (the pickup's pull plan needs no learning filter)
        return ImagePlan(None, summary)
    ff, cert, reason = certified_plan(d_p, pipeline_config=pipeline_config, carry_s=carry_s, filter_kind=filter_kind)
    if cert is not None:
        summary["certificate"] = cert
        summary["capture_to_plan_s"] = time.perf_counter() - t0
    if ff is None:
        _LOG.warning(reason)
        return ImagePlan(None, {**summary, "fallback": reason}, reason)
    c = ff.plan.certificate
    _LOG.info("image-based DOB: class %d (confidence %.2f), %.3f kg from the %s, %s filter, gamma %.3f, "
              "in-band %.4f, predicted ratio %.4f, ready in %.2f s", pred.class_k, pred.confidence,
              summary["flown_mass_kg"], decision.weight_source, filter_kind,
              c.gamma, c.in_band_max_abs_e, c.predicted_ratio, summary["capture_to_plan_s"])
    return ImagePlan(ff, summary)


def certified_plan(d_p_n: np.ndarray, *, pipeline_config: Any, carry_s: float,
                   filter_kind: str) -> tuple[PlanFeedforward | None, dict | None, str]:
    """Synthesise and certify the feed-forward against a disturbance (no perception needed).

    Parameters
    ----------
    d_p_n : numpy.ndarray
        The disturbance the plan cancels, N (z up, sample 0 at the grasp command).
    pipeline_config : companion.control.pipeline.PipelineConfig
        The flight's control law (the nominal tracking system is built from it).
    carry_s : float
        Planned time between the grasp and the release commands, s.
    filter_kind : {"causal", "lookahead"}

    Returns
    -------
    feedforward : PlanFeedforward or None
        None when the synthesis failed or the certificate did not pass.
    certificate : dict or None
        The certificate (None if the synthesis failed).
    reason : str
        Why there is no feed-forward (``""`` when there is one).
    """
    from companion.control.certificate import design_feedforward
    from companion.control.learning import flight_tracking_loop

    loop = flight_tracking_loop(pipeline_config,
                                actuator_time_constant_s=pipeline_config.vehicle.motor_time_constant_s)
    try:
        plan = design_feedforward(np.asarray(d_p_n, dtype=float), loop,
                                  params=synthesis_params(filter_kind, pipeline_config))
    except ValueError as exc:
        return None, None, f"learning-filter synthesis failed ({exc}): flying the conventional DOB"
    cert = plan.certificate
    if not cert.passed:
        return None, cert.to_dict(), f"certificate failed ({'; '.join(cert.failures)}): flying the conventional DOB"
    return PlanFeedforward(plan, round(carry_s / loop.ts_s)), cert.to_dict(), ""


def _planned_disturbance(predictor: Any, mass_kg: float, pipeline_config: Any, disturbance: str) -> np.ndarray:
    """The disturbance a plan for a box of ``mass_kg`` is synthesised against (N, sample 0 at the
    grasp command): the configured prior's ``d_out``, or the LSTM's ``d_p`` of it."""
    pair = predictor.disturbance(mass_kg, profile=getattr(pipeline_config, "profile", None))  # (d_out, d_p)
    return np.asarray(pair[disturbance == "lstm"], dtype=float)


def presynthesise(predictor: Any, *, pipeline_config: Any, filter_kind: str = "causal", disturbance: str = "dout",
                  carry_s: float | None = None, force_class: int | None = None,
                  min_confidence: float | None = None) -> float:
    """Solve the learning filter's programmes of every class's plan now, before take-off.

    :func:`~companion.control.synthesis.synthesize_filter` solves an identical programme once per
    process. The programme depends on the loop and on ``e_p``'s energy band, which the box's mass
    only scales for ``d_out``: one solve (the heaviest class's) then serves every class; the
    LSTM's ``d_p`` is solved for each class. The capture then pays for the prediction and the
    plan, not the linear programmes (the first plan in a fresh process took 0.8-0.9 CPU-seconds,
    the next 0.02 s each, on a 2-core 2 GHz machine in December 2026; 6.6 s against 0.55 s when the
    synthesis used python-control and solved the whole programmes).

    The keyword arguments are :func:`plan_from_frames`'s; ``carry_s``, ``force_class`` and
    ``min_confidence`` do not change the programmes and are accepted for that. A class whose
    synthesis fails is skipped: its flight's own synthesis reports the failure. Returns the wall
    time spent, s.
    """
    from companion.control.certificate import design_feedforward
    from companion.control.learning import flight_tracking_loop

    t0 = time.perf_counter()
    loop = flight_tracking_loop(pipeline_config,
                                actuator_time_constant_s=pipeline_config.vehicle.motor_time_constant_s)
    params = synthesis_params(filter_kind, pipeline_config)
    masses = predictor.class_mass_kg if disturbance == "lstm" else (max(predictor.class_mass_kg),)
    for mass in masses:
        try:
            design_feedforward(_planned_disturbance(predictor, mass, pipeline_config, disturbance), loop,
                               params=params)
        except ValueError as exc:
            _LOG.debug("pre-synthesis for %.2f kg failed (%s); the capture will say so", mass, exc)
    return time.perf_counter() - t0


def synthesis_params(filter_kind: str, pipeline_config: Any) -> Any:
    """Learning-filter settings for the flight.

    The causal filter's band holds 99.5 % of e_p's energy (the certificate's predicted ratio is
    still over the whole of e_p). Without the motor lag in G_n (the paper's double integrator) the
    look-ahead defaults pass (predicted ratio 8e-6); the causal 40 taps leave in-band |E| 0.027
    and a predicted 0.022 on that band (0.071, a fail, on the 99.9 % band). With the lag, on
    cdob's velocity loop (Butterworth order 3 type 3, 1.3 Hz Q) the 99.9 % band of e_p reaches
    1.95 Hz and both kinds need more taps (``companion synthesize``, class-5 box):

    * look-ahead: 60 taps (30 samples ahead): in-band |E| 0.036, predicted ||e||/||e_p|| 0.032,
      gamma 0.89, about 2 s; 40 taps leave 0.057 (fail); 100 taps 0.010 in about 4 s, which
      changed the demo's scheduled ratio from 0.038 to 0.023 and nothing else;
    * causal: 60 taps, out-of-band cap 1.24, no band slack, band holding 99.5 % of e_p's
      energy: in-band |E| 0.042, predicted 0.040 (over the whole of e_p), gamma 1.239;
      on the 99.8 % band 60-120 taps leave 0.064-0.088 (fail).
    """
    from companion.control.synthesis import SynthesisParams

    lag = pipeline_config.vehicle.motor_time_constant_s > 0.0
    if filter_kind == "causal":
        if lag:
            return SynthesisParams(kind="causal", taps=60, gamma_cap=1.24, band_slack=1.0, energy_fraction=0.995)
        return SynthesisParams(kind="causal", energy_fraction=0.995)
    return SynthesisParams(kind=filter_kind, taps=60) if lag else SynthesisParams(kind=filter_kind)


def load_predictor(weights: Path | None, carry_s: float) -> Any:
    """Load the shipped (or given) checkpoints for a mission whose grasp-to-release time is ``carry_s``.

    Raises
    ------
    ImageFeedforwardError
        Missing, corrupt or mismatched checkpoints (the message says which and why).
    """
    from companion.perception.predictor import Predictor, PredictorConfig

    try:
        return Predictor.load(weights, PredictorConfig(t_carry_s=carry_s))
    except Exception as exc:
        raise ImageFeedforwardError(f"cannot load the perception checkpoints: {exc}") from None


def load_classifier(weights: Path | None) -> Any:
    """The shipped (or given) CNN alone, without PyTorch (:class:`~companion.perception.predictor.Classifier`).

    Raises
    ------
    ImageFeedforwardError
        Missing, corrupt or mismatched checkpoint (the message says which and why).
    """
    from companion.perception.predictor import Classifier

    try:
        return Classifier.load(weights)
    except Exception as exc:
        raise ImageFeedforwardError(f"cannot load the perception checkpoints: {exc}") from None


def _image_files(paths: list[str]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"))
        else:
            out.append(p)
    return out


# ---------------------------------------------------------------------- the planner process
#: The worker process's predictor (loaded once by :func:`_worker_init`), or the load error.
_WORKER: dict = {}


#: Niceness of the planner process: the 100 Hz control loop keeps the CPU whenever it is ready
#: (CFS gives a nice-0 task about 60x the weight of a nice-19 one on a shared core).
PLANNER_NICENESS = 19


def _worker_init(weights: Path | None, carry_s: float) -> None:
    """Initializer of the planner process: lowest CPU priority, one torch thread, then import
    torch and load the checkpoints once."""
    import os

    try:
        os.nice(PLANNER_NICENESS)
    except OSError:  # not permitted here: the planner runs at normal priority
        pass
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        _WORKER["predictor"] = load_predictor(weights, carry_s)
        from companion.control import certificate, learning  # noqa: F401  (warm the synthesis imports)
    except Exception as exc:  # reported by the first job (the warm-up)
        _WORKER["error"] = str(exc)


def _worker_ping() -> int:
    if "error" in _WORKER:
        raise ImageFeedforwardError(_WORKER["error"])
    import os

    return os.getpid()


def _presynthesise_job(kwargs: dict) -> float:
    if "error" in _WORKER:
        raise ImageFeedforwardError(_WORKER["error"])
    return presynthesise(_WORKER["predictor"], **kwargs)


def _plan_job(image: list[str], camera: str | None, keep_dir: str, kwargs: dict,
              robust: bool = False) -> tuple[ImagePlan, Any]:
    """One capture -> prediction -> synthesis, in the planner process: ``(plan, robust kernels)``.

    The plan's feed-forward is sent back in its light form (:func:`light_feedforward`) and, for the
    robust feed-forward, with the loop's responses (:func:`robust_kernels_for`) computed here:
    unpickling a full plan, or computing them, in the flight process would import the synthesis stack
    there (scipy.optimize and slycot; python-control, which it used before, took 2.6 s on a 2-core
    2 GHz board) and stall its 100 Hz loop.
    """
    plan = _capture_and_plan(image, camera, keep_dir, kwargs)
    if plan.feedforward is None:
        return plan, None
    kernels = robust_kernels_for(plan.feedforward, kwargs["pipeline_config"]) if robust else None
    return dataclasses.replace(plan, feedforward=light_feedforward(plan.feedforward)), kernels


def _capture_and_plan(image: list[str], camera: str | None, keep_dir: str, kwargs: dict) -> ImagePlan:
    if "error" in _WORKER:
        raise ImageFeedforwardError(_WORKER["error"])
    t0 = time.perf_counter()
    if image:
        from companion.perception.camera import read_image_file

        files = _image_files(image)
        if not files:
            raise ImageFeedforwardError(f"no image files in {', '.join(image)}")
        frames, source = [read_image_file(f) for f in files], ", ".join(map(str, files))
    else:
        import cv2

        from companion.perception.camera import capture as camera_capture

        got = camera_capture(camera)
        keep = Path(keep_dir)  # nothing lost: keep what the decision used
        keep.mkdir(parents=True, exist_ok=True)
        for i, frame in enumerate(got.frames):
            cv2.imwrite(str(keep / f"frame{i:02d}.png"), frame)
        frames, source = got.frames, f"camera {camera} ({len(got.frames)} sharp frames, {got.rejected} rejected)"
    return plan_from_frames(frames, source=source, predictor=_WORKER["predictor"], t0=t0, **kwargs)


class PlanWorker:
    """One planner process (spawned, not forked) that predicts and synthesises off the control loop.

    Inference and synthesis in a thread would share the interpreter lock with the 100 Hz loop;
    a process does not. The process imports torch and loads the checkpoints when it starts
    (:meth:`warm`, before take-off), so the PLAN_READY hover only pays for the work itself.

    Parameters
    ----------
    weights : Path or None
        Checkpoint folder (None: the shipped weights).
    carry_s : float
        Planned time from the grasp to the release, s.
    """

    def __init__(self, weights: Path | None, carry_s: float) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_worker_init, initargs=(weights, float(carry_s)))

    def warm(self, timeout_s: float = 120.0, **plan_kwargs: Any) -> None:
        """Start the process and wait until the checkpoints are loaded; given the plan's keyword
        arguments (as :meth:`plan`), also wait until its programmes are solved (:func:`presynthesise`).

        A pre-synthesis that fails or is not done within ``timeout_s`` is logged and left to the
        capture (whose plan wait bounds it): the flight is not refused for it.

        Raises
        ------
        ImageFeedforwardError
            If the checkpoints cannot be loaded, or the process does not start within ``timeout_s``.
        """
        from concurrent.futures import TimeoutError as FutureTimeout

        t0 = time.monotonic()
        try:
            self._pool.submit(_worker_ping).result(timeout_s)
        except FutureTimeout:
            raise ImageFeedforwardError(f"the planner process did not start within {timeout_s:g} s") from None
        if not plan_kwargs:
            return
        job = self._pool.submit(_presynthesise_job, plan_kwargs)
        try:
            spent = job.result(max(timeout_s - (time.monotonic() - t0), 0.0))
        except FutureTimeout:
            _LOG.warning("planner: programmes not solved within %g s; the capture waits for them", timeout_s)
            return
        except Exception as exc:  # the capture synthesises again and says why if it fails
            _LOG.warning("planner: pre-synthesis failed (%s); the capture will synthesise", exc)
            return
        _LOG.info("planner ready: programmes solved in %.1f s", spent)

    async def plan(self, image: list[str], camera: str | None, keep_dir: str, *, robust: bool = False,
                   **kwargs: Any) -> tuple[ImagePlan, Any]:
        """Run one capture -> plan in the worker (``kwargs`` as :func:`plan_from_frames`).

        Returns ``(plan, kernels)``: the plan with its feed-forward in light form (sequences only),
        and for ``robust`` the robust layer's kernels on the plan's loop (else None).
        """
        fut = self._pool.submit(_plan_job, list(image), camera, keep_dir, kwargs, robust)
        return await asyncio.wrap_future(fut)

    def close(self) -> None:
        """Stop the process now (a plan still running is abandoned)."""
        procs = list(getattr(self._pool, "_processes", {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        for proc in procs:
            proc.join(2.0)


def prepare_image_dob(args: Any, options: Any) -> tuple[Callable, Callable[[], dict | None], PlanWorker]:
    """The capture hook for ``companion fly --dob idob|idob-scheduled``, a getter of its summary, and its worker.

    ``--dob idob`` flies the robust feed-forward (:func:`robust_feedforward`), ``idob-scheduled``
    the plan on schedule; the summary of ``idob`` holds the robust feed-forward's events. In the
    pickup scenario ``idob`` flies the predicted pull (:class:`companion.pickup_pull.PredictedPull`)
    with the prediction's mass instead.

    The worker process is started and warmed here (torch imported, checkpoints loaded, the learning
    filter's programmes solved: :func:`presynthesise`), before take-off; the hook sends the
    capture -> prediction -> synthesis to it. Close the worker after the flight.

    Raises
    ------
    ImageFeedforwardError
        If the checkpoints cannot be loaded or no image source is usable.
    """
    carry_s = options.mission.release_time_s - options.mission.grasp_time_s
    if args.image and not _image_files(args.image):
        raise ImageFeedforwardError(f"no image files in {', '.join(args.image)}")
    kwargs = dict(pipeline_config=options.pipeline, carry_s=carry_s, force_class=args.force_class,
                  min_confidence=args.min_confidence, filter_kind=args.filter,
                  disturbance=getattr(args, "disturbance", "dout"))
    from companion.control.sync import warm_kernels

    warm_kernels()  # the robust layer's compiled monitor, before take-off (its object is built mid-flight)
    worker = PlanWorker(args.weights, carry_s)
    try:
        worker.warm(**kwargs)
    except BaseException:
        worker.close()
        raise
    state: dict = {}
    scheduled = getattr(args, "dob", "idob") == "idob-scheduled"
    pickup = getattr(options, "scenario", "paper") == "pickup" and not scheduled
    keep = str(Path(options.tlog_path).parent / "capture")

    async def capture():
        try:
            result, kernels = await worker.plan(args.image, args.camera, keep, robust=not (scheduled or pickup),
                                                **kwargs, **({"synthesise": False} if pickup else {}))
        except asyncio.CancelledError:
            state["summary"] = {"fallback": "no plan within the plan timeout"}
            raise
        except Exception as exc:  # a bad frame, a dead camera: fly the conventional DOB, say why
            _LOG.warning("capture failed (%s): flying the conventional DOB", exc)
            state["summary"] = {"fallback": f"capture failed: {exc}"}
            return None
        state["summary"] = result.summary
        if result.reason:
            _LOG.warning(result.reason)
        if pickup and "fallback" not in result.summary and "flown_mass_kg" in result.summary:
            # the pickup scenario: the predicted weight taken over in the pull (companion.pickup_pull)
            from companion.pickup_pull import PredictedPull, PullParams

            sm = result.summary
            from_label = sm.get("weight_source") == "label"
            pull = PredictedPull(float(sm["flown_mass_kg"]), options.pipeline,
                                 PullParams(link=options.pickup.gripper_link),
                                 label_declared_kg=sm.get("declared_mass_kg") if from_label else None,
                                 label_fallback_kg=sm.get("mass_kg") if from_label and not sm.get("cnn_fallback")
                                 else None)
            state["pull"] = pull
            return pull
        if result.feedforward is None or scheduled:
            return result.feedforward
        # on the kernels the planner computed: nothing here imports the synthesis stack mid-flight
        robust = robust_feedforward(result.feedforward, options.pipeline, kernels=kernels)
        state["robust"] = robust
        return robust

    def summary() -> dict | None:
        out = state.get("summary")
        if out is not None and "robust" in state:
            out = {**out, "robust": state["robust"].summary()}
        if out is not None and "pull" in state:
            out = {**out, "pull": state["pull"].summary()}
        return out

    return capture, summary, worker
