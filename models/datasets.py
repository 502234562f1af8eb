"""Data sets for the perception networks, deterministic from a seed.

Image sets
    Box photos rendered by :mod:`models.boxes` (each through a JPEG round trip, as a camera
    delivers them) and turned into network inputs by :func:`models.cnn.preprocess`, the same
    function the predictor uses. :func:`image_set` renders in memory (optionally in worker
    processes); :func:`load_image_dir` reads a ``companion boxes`` directory from disk.

Disturbance-sequence sets
    See :mod:`models.sequences` for the LSTM's data (flights of the conventional DOB).
"""

from __future__ import annotations

import csv
import logging
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from models.boxes import CLASSES, dataset_classes, image_seed, nuisance_strength, render_box
from models.cnn import INPUT_SIZE_PX, decode_image, preprocess

__all__ = ["ImageSet", "image_set", "load_image_dir"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImageSet:
    """Preprocessed images and labels.

    Attributes
    ----------
    x : numpy.ndarray
        ``float32`` ``(n, 3, INPUT_SIZE_PX, INPUT_SIZE_PX)`` network inputs.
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


def _render_one(job: tuple[int, int, float]) -> np.ndarray:
    class_k, seed, strength = job
    return preprocess(render_box(class_k, seed, nuisance=strength))


def _nuisance_values(n: int, seed: int, nuisance: str | float | tuple[float, float]) -> tuple[np.ndarray, str]:
    if isinstance(nuisance, tuple):
        lo, hi = (nuisance_strength(v) for v in nuisance)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5EED]))
        return rng.uniform(lo, hi, n), f"mixed {lo:g}..{hi:g}"
    s = nuisance_strength(nuisance)
    return np.full(n, s), str(nuisance)


def image_set(n: int, seed: int, *, nuisance: str | float | tuple[float, float] = "default", workers: int = 1,
              progress: Callable[[Iterable], Iterable] | None = None) -> ImageSet:
    """Render a balanced set of ``n`` preprocessed box photos.

    Parameters
    ----------
    n : int
        Number of images (>= 1).
    seed : int
        Set seed (classes from :func:`models.boxes.dataset_classes`, image ``i`` from
        :func:`models.boxes.image_seed`), so ``companion boxes`` with the same seed writes the same
        pictures.
    nuisance : str, float or (float, float)
        A level for every image, or a range from which each image draws its own strength.
    workers : int
        Rendering processes (1 = in this process).
    progress : callable, optional
        Wraps the iterable of rendered images (e.g. ``functools.partial(tqdm, total=n)``).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    labels = dataset_classes(n, seed)
    strengths, desc = _nuisance_values(n, seed, nuisance)
    jobs = [(int(labels[i]), image_seed(seed, i), float(strengths[i])) for i in range(n)]
    x = np.empty((n, 3, INPUT_SIZE_PX, INPUT_SIZE_PX), np.float32)
    if workers > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            it: Iterable = pool.imap(_render_one, jobs, chunksize=32)
            for i, arr in enumerate(progress(it) if progress else it):
                x[i] = arr
    else:
        it = map(_render_one, jobs)
        for i, arr in enumerate(progress(it) if progress else it):
            x[i] = arr
    return ImageSet(x=x, y=(labels - 1).astype(np.int64), seed=int(seed), nuisance=desc)


def load_image_dir(directory: str | Path) -> ImageSet:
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
            xs.append(preprocess(decode_image(path.read_bytes(), name=str(path))))
            ys.append(k - 1)
    if not xs:
        raise ValueError(f"{csv_path}: no images listed")
    return ImageSet(x=np.stack(xs), y=np.asarray(ys, np.int64), seed=-1, nuisance=f"files in {directory}")
