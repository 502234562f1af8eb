"""Data sets for the perception networks, deterministic from a seed.

Image sets
    Box photos rendered by :mod:`models.training.boxes` (each through a JPEG round trip, as a camera
    delivers them) and turned into network inputs by :func:`models.cnn.preprocess`, the same
    function the predictor uses. :func:`image_set` renders in memory (optionally in worker
    processes); :func:`load_image_dir` reads a ``companion boxes`` directory from disk.

Disturbance-sequence sets (the LSTM's data, paper Section 3.2)
    Each sequence is one offline flight (:func:`lab.inprocess.simulate_payload_hover`: the
    companion's control pipeline with its default conventional DOB, on the stub's dynamics with
    its payload transient and sensor noise) hovering at (1, 1, 1) m, grasping a box of a random
    continuous mass at 5 s and releasing it 10 s later. Over the window from the grasp command
    to the release plus one transient (1100 samples at 100 Hz):

    * ``d_out`` = the box force the world applied (the stub's truth; z up, N), which for the
      default world equals the companion's own prior profile of the box mass;
    * ``d_in`` = the input disturbance recovered by the NOMINAL DOB (the paper's ``Q = z^-1``,
      ``D = m (1 - z^-1)^2 / Ts^2``, nominal mass 1.2 kg) run on the flight's noise-free true
      height and the thrust force actually applied, minus its value just before the grasp (its
      mean over the 0.5 s before the grasp command: the box-induced part; zero before the grasp). The flight itself was flown on noisy sensors, so
      ``d_in`` carries the noise of the thrust the controller applied.
    * for test sets also ``d_in_clean``: the same recovery on the same flight with the stub's
      sensor noise switched off, i.e. the part of ``d_in`` that the mass determines.
"""

from __future__ import annotations

import csv
import logging
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import math

import numpy as np

from models.training.box_label import BoxLabel
from models.training.boxes import (CLASSES, dataset_classes, image_seed, nuisance_strength, parcel_label,
                                   render_box)
from models.cnn import INPUT_SIZE_PX, decode_image, preprocess

__all__ = ["ImageSet", "SequenceSet", "disturbance_sequence", "image_set", "load_image_dir", "sequence_set"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImageSet:
    """Preprocessed images and labels.

    Attributes
    ----------
    x : numpy.ndarray
        ``float32`` ``(n, 3, input_px, input_px)`` network inputs (:data:`models.image.INPUT_SIZE_PX`
        unless asked otherwise).
    y : numpy.ndarray
        ``int64`` ``(n,)`` class indices 0..4 (weight class ``k = y + 1``).
    seed : int
        Set seed (image ``i`` rendered with ``image_seed(seed, i)``); -1 for sets read from disk.
    nuisance : str
        Nuisance description (a level, a number, or ``"mixed a..b"``).
    """

    x: np.ndarray
    y: np.ndarray
    seed: int
    nuisance: str

    def __len__(self) -> int:
        return int(self.y.shape[0])


def _worker_init() -> None:
    """Worker processes: one OpenCV and one torch thread each (the machine's cores are shared)."""
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _render_one(job: tuple[int, int, float, bool, BoxLabel | None, int]) -> np.ndarray:
    import cv2

    class_k, seed, strength, gray, label, input_px = job
    img = render_box(class_k, seed, nuisance=strength, label=label)
    return preprocess(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if gray else img, input_px=input_px)


def _nuisance_values(n: int, seed: int, nuisance: str | float | tuple[float, float]) -> tuple[np.ndarray, str]:
    if isinstance(nuisance, tuple):
        lo, hi = (nuisance_strength(v) for v in nuisance)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5EED]))
        return rng.uniform(lo, hi, n), f"mixed {lo:g}..{hi:g}"
    s = nuisance_strength(nuisance)
    return np.full(n, s), str(nuisance)


def image_set(n: int, seed: int, *, nuisance: str | float | tuple[float, float] = "default",
              gray_fraction: float = 0.0, workers: int = 1, label_fraction: float = 0.0,
              declared: str = "truth", progress: Callable[[Iterable], Iterable] | None = None,
              input_px: int = INPUT_SIZE_PX) -> ImageSet:
    """Render a balanced set of ``n`` preprocessed box photos.

    Parameters
    ----------
    n : int
        Number of images (>= 1).
    seed : int
        Set seed (classes from :func:`models.training.boxes.dataset_classes`, image ``i`` from
        :func:`models.training.boxes.image_seed`), so ``companion boxes`` with the same seed writes the same
        pictures.
    nuisance : str, float or (float, float)
        A level for every image, or a range from which each image draws its own strength.
    gray_fraction : float
        Fraction of the images (chosen by the seed) delivered as single-channel gray, as a
        monochrome camera would (range [0, 1]).
    workers : int
        Rendering processes (1 = in this process).
    label_fraction : float
        Fraction of the boxes carrying a printed shipping label (range [0, 1]; which ones, their
        true masses and labels as :func:`models.training.boxes.write_dataset` draws them).
    declared : {"truth", "random"}
        What the labels declare (:func:`models.training.box_label.draw_parcel`): the true mass, or
        (training sets) a uniformly drawn class's mass.
    progress : callable, optional
        Wraps the iterable of rendered images (e.g. ``functools.partial(tqdm, total=n)``).
    input_px : int, default :data:`models.image.INPUT_SIZE_PX`
        Side of the network input each photo is preprocessed to (px; the CNN's
        ``CnnConfig.input_px``).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    labels = dataset_classes(n, seed)
    strengths, desc = _nuisance_values(n, seed, nuisance)
    if not 0.0 <= gray_fraction <= 1.0:
        raise ValueError(f"gray_fraction must be in [0, 1], got {gray_fraction}")
    gray = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x6A4])).random(n) < gray_fraction
    jobs = [(int(labels[i]), image_seed(seed, i), float(strengths[i]), bool(gray[i]),
             parcel_label(seed, i, int(labels[i]), label_fraction=label_fraction, declared=declared)[1],
             int(input_px)) for i in range(n)]
    x = np.empty((n, 3, int(input_px), int(input_px)), np.float32)
    if workers > 1:
        with mp.get_context("fork").Pool(workers, initializer=_worker_init) as pool:
            it: Iterable = pool.imap(_render_one, jobs, chunksize=32)
            for i, arr in enumerate(progress(it) if progress else it):
                x[i] = arr
    else:
        it = map(_render_one, jobs)
        for i, arr in enumerate(progress(it) if progress else it):
            x[i] = arr
    if gray_fraction > 0:
        desc += f", {gray_fraction:g} gray"
    if label_fraction > 0:
        desc += f", {label_fraction:g} labelled ({declared})"
    return ImageSet(x=x, y=(labels - 1).astype(np.int64), seed=int(seed), nuisance=desc)


def load_image_dir(directory: str | Path, *, input_px: int = INPUT_SIZE_PX) -> ImageSet:
    """Read a directory written by ``companion boxes`` (images + ``labels.csv``) from disk.

    Every file is decoded by OpenCV (:func:`models.cnn.decode_image`) and preprocessed exactly as
    the predictor does it.

    Raises
    ------
    FileNotFoundError
        ``labels.csv`` or a listed image is missing.
    ValueError
        A malformed ``labels.csv`` row or an unknown class.
    """
    directory = Path(directory)
    csv_path = directory / "labels.csv"
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path}: no labels.csv (write one with `companion boxes`)")
    xs, ys = [], []
    with csv_path.open(newline="") as fh:
        for line_no, row in enumerate(csv.DictReader(fh), start=2):
            try:
                k = int(row["class"])
                name = row["file"]
            except (KeyError, TypeError, ValueError):
                raise ValueError(f"{csv_path}:{line_no}: expected columns file,class,mass_kg") from None
            if k not in CLASSES:
                raise ValueError(f"{csv_path}:{line_no}: unknown class {k}")
            path = directory / name
            xs.append(preprocess(decode_image(path.read_bytes(), name=str(path)), input_px=input_px))
            ys.append(k - 1)
    if not xs:
        raise ValueError(f"{csv_path}: no images listed")
    return ImageSet(x=np.stack(xs), y=np.asarray(ys, np.int64), seed=-1, nuisance=f"files in {directory}")


# ----------------------------------------------------------------------------- sequences
#: Window of the sequences, as the paper's Fig. 7 (5..16 s): grasp command to release + transient.
GRASP_TIME_S = 5.0
CARRY_TIME_S = 10.0
TRANSIENT_S = 1.0
SAMPLE_TIME_S = 0.01
#: Samples before the grasp averaged for the "value just before the grasp" (0.5 s; one noisy sample
#: would offset the whole sequence by its noise, ~0.1 N).
BASELINE_SAMPLES = 50
#: Box masses drawn for the LSTM data (kg): classes 1..5 (0.1..0.5) and a bit beyond.
MASS_RANGE_KG = (0.05, 0.6)


@dataclass(frozen=True)
class SequenceSet:
    """Disturbance sequences (see the module docstring).

    Attributes
    ----------
    d_out : numpy.ndarray
        ``float32`` ``(n, steps)`` output disturbance (N, z up), sample 0 = grasp command.
    d_in : numpy.ndarray
        ``float32`` ``(n, steps)`` recovered input disturbance (N, z up).
    d_in_clean : numpy.ndarray or None
        Same flights without sensor noise (test sets only).
    mass_kg : numpy.ndarray
        ``(n,)`` box masses.
    seed : int
        Set seed (flight ``i`` uses ``image_seed(seed, i)`` for the stub's noise and the mass).
    """

    d_out: np.ndarray
    d_in: np.ndarray
    d_in_clean: np.ndarray | None
    mass_kg: np.ndarray
    seed: int

    def __len__(self) -> int:
        return int(self.d_out.shape[0])


def delivered_thrust(u_commanded_n: np.ndarray, motor_time_constant_s: float) -> np.ndarray:
    """Mean force the motors deliver over each control period for the commanded sequence (N).

    First-order motors (time constant ``motor_time_constant_s``; 0: no lag) under a command held
    for each period: ``T(t) = u_k + (T_k - u_k) exp(-t/tau)``, averaged over the period.
    """
    u = np.asarray(u_commanded_n, dtype=float)
    if motor_time_constant_s <= 0.0:
        return u.copy()
    a = math.exp(-SAMPLE_TIME_S / motor_time_constant_s)
    mean_gain = motor_time_constant_s / SAMPLE_TIME_S * (1.0 - a)
    out = np.empty_like(u)
    thrust = float(u[0])  # steady at the start (hover)
    for k, uk in enumerate(u):
        out[k] = uk + (thrust - uk) * mean_gain
        thrust = a * thrust + (1.0 - a) * uk
    return out


def _recover_input_disturbance(z_true_m: np.ndarray, u_applied_n: np.ndarray, k_grasp: int,
                               motor_time_constant_s: float = 0.0, mass_kg: float = 1.2,
                               gravity_m_s2: float = 9.81) -> np.ndarray:
    """The input disturbance the nominal model needs, recovered from the flight (N, z up).

    The nominal DOB's plant inverse (D = m (1 - z^-1)^2 / Ts^2 against the force of the previous
    period), in the centred form that offline data allows: for the ZOH double integrator,
    ``z[k+1] - 2 z[k] + z[k-1] = Ts^2 (a[k-1] + a[k]) / 2`` exactly, so
    ``d[k] = m (z[k+1] - 2 z[k] + z[k-1]) / Ts^2 - (u[k-1] + u[k]) / 2 + m g`` is the disturbance at
    ``t_k`` with no delay (the causal DOB is 1.5 samples late). ``u`` is the force the motors
    deliver over each period with the nominal model's motor lag (``motor_time_constant_s``; the
    image-based DOB's G_n models it), so ``d`` holds what that model does not: the box, not the
    lag. Relative to its mean over the 0.5 s before the grasp.
    """
    z = np.asarray(z_true_m, dtype=float)
    u = delivered_thrust(u_applied_n, motor_time_constant_s)
    d = np.zeros(z.shape[0])
    ts2 = SAMPLE_TIME_S * SAMPLE_TIME_S
    d[1:-1] = mass_kg * (z[2:] - 2.0 * z[1:-1] + z[:-2]) / ts2 - 0.5 * (u[:-2] + u[1:-1]) + mass_kg * gravity_m_s2
    d[0], d[-1] = d[1], d[-2]
    baseline = d[max(1, k_grasp - BASELINE_SAMPLES):k_grasp].mean()
    return d - baseline


def disturbance_sequence(mass_kg: float, seed: int, *, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Fly one offline grasp/release and return ``(d_out, d_in)`` over the window (N, z up).

    Raises
    ------
    RuntimeError
        The flight crashed, a setpoint was not produced, or the stub's box force differs from
        the profile (the two would then disagree about the payload transient).
    """
    from companion.control.pipeline import VehicleModel
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import SensorNoise, StubParams

    params = StubParams() if noise else StubParams(sensors=SensorNoise.none())
    n = int(round((CARRY_TIME_S + TRANSIENT_S) / SAMPLE_TIME_S))
    res = simulate_payload_hover(stub_params=params, seed=seed, payload_mass_kg=float(mass_kg),
                                 duration_s=GRASP_TIME_S + CARRY_TIME_S + TRANSIENT_S + 0.1,
                                 t_grasp_s=GRASP_TIME_S, t_release_s=GRASP_TIME_S + CARRY_TIME_S)
    if res.crashed or not res.valid.all():
        raise RuntimeError(f"offline flight (mass {mass_kg:.3f} kg, seed {seed}) crashed or lost setpoints")
    k0 = res.k_grasp
    vehicle = VehicleModel()  # the nominal model (mass, motor lag) of the learning filter's G_n
    d_in = _recover_input_disturbance(res.pos_m[:, 2], res.u_applied_n, k0, vehicle.motor_time_constant_s,
                                      vehicle.mass_kg, vehicle.gravity_m_s2)[k0:k0 + n]
    d_out = np.asarray(res.box_force_n[k0:k0 + n], dtype=float)
    return d_out, d_in


def _sequence_job(job: tuple[float, int, bool]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    mass, seed, clean = job
    d_out, d_in = disturbance_sequence(mass, seed)
    d_clean = disturbance_sequence(mass, seed, noise=False)[1] if clean else None
    return d_out, d_in, d_clean


def sequence_set(n: int, seed: int, *, clean: bool = False, workers: int = 1,
                 mass_range_kg: tuple[float, float] = MASS_RANGE_KG,
                 progress: Callable[[Iterable], Iterable] | None = None) -> SequenceSet:
    """Simulate ``n`` flights with masses uniform in ``mass_range_kg`` (deterministic from ``seed``).

    Parameters
    ----------
    n : int
        Number of sequences (>= 1).
    seed : int
        Set seed.
    clean : bool
        Also fly each one without sensor noise (``d_in_clean``).
    workers : int
        Simulation processes.
    mass_range_kg : (float, float)
        Box mass range (kg, 0 <= lo < hi).
    progress : callable, optional
        Wraps the iterable of finished flights.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    lo, hi = mass_range_kg
    if not 0 <= lo < hi:
        raise ValueError(f"mass_range_kg must satisfy 0 <= lo < hi, got {mass_range_kg}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x3A55]))
    masses = rng.uniform(lo, hi, n)
    jobs = [(float(masses[i]), image_seed(seed, i), clean) for i in range(n)]
    if workers > 1:
        with mp.get_context("fork").Pool(workers, initializer=_worker_init) as pool:
            results = list(progress(pool.imap(_sequence_job, jobs, chunksize=8)) if progress
                           else pool.imap(_sequence_job, jobs, chunksize=8))
    else:
        it = map(_sequence_job, jobs)
        results = list(progress(it) if progress else it)
    d_out = np.stack([r[0] for r in results]).astype(np.float32)
    d_in = np.stack([r[1] for r in results]).astype(np.float32)
    d_clean = np.stack([r[2] for r in results]).astype(np.float32) if clean else None
    return SequenceSet(d_out=d_out, d_in=d_in, d_in_clean=d_clean, mass_kg=masses, seed=int(seed))
