"""Image -> weight class -> mass -> output disturbance -> LSTM -> predicted input disturbance.

The paper's perception chain (Section 3). A :class:`Predictor` holds the shipped (or given) CNN
and LSTM checkpoints, both verified on load (sha256, tensor shapes). For one photo, or for a
few camera frames voted together, it returns a :class:`Prediction`:

* ``probabilities`` over the weight classes k = 1..5 (softmax; averaged over frames),
* ``class_k`` (the most probable class) and ``mass_kg = 0.1 k``,
* ``confidence``: the top probability for one image; for several frames the smaller of the top
  averaged probability and the winning class's vote share,
* ``fallback = confidence < confidence_threshold``: the caller should then fly the conventional
  DOB without the feed-forward,
* ``d_out_n``: the output-disturbance profile of that mass (N, z up, 100 Hz; sample 0 = the grasp
  command; covers grasp, carry for ``t_carry_s``, release and its transient),
* ``d_p_n``: the LSTM's predicted input disturbance on the same samples (N, z up),
* ``latency_ms``: wall time of decode (when given bytes or a file), preprocessing, CNN and LSTM.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from companion.control.profile import DisturbanceProfile

__all__ = ["Classification", "Classifier", "Prediction", "Predictor", "PredictorConfig", "output_disturbance",
           "vote"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictorConfig:
    """Settings of the perception chain.

    Attributes
    ----------
    confidence_threshold : float, default 0.6
        Below this confidence the prediction is flagged ``fallback`` (range [0, 1]).
    t_carry_s : float, default 10.0
        Grasp command to release command (s, > 0); the mission grasps at 5 s and releases at 15 s.
    profile : DisturbanceProfile, default DisturbanceProfile()
        The companion's prior about the load's shape and timing (smoothstep over 1 s).
    sample_time_s : float, default 0.01
        Sample period of the profiles (s), the control period; the LSTM was trained at 0.01 s.
    gravity_m_s2 : float, default 9.81
        Gravity for the box weight (m/s^2).
    torch_threads : int, default 1
        ``torch.set_num_threads`` at load (0 leaves torch's setting alone). Range 0..64.
    """

    confidence_threshold: float = 0.6
    t_carry_s: float = 10.0
    profile: DisturbanceProfile = DisturbanceProfile()
    sample_time_s: float = 0.01
    gravity_m_s2: float = 9.81
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if not 0.0 <= self.confidence_threshold <= 1.0:
            raise ValueError(f"confidence_threshold must be in [0, 1], got {self.confidence_threshold}")
        for name in ("t_carry_s", "sample_time_s", "gravity_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        if not 0 <= self.torch_threads <= 64:
            raise ValueError(f"torch_threads must be in 0..64, got {self.torch_threads}")

    @property
    def n_samples(self) -> int:
        """Profile length: grasp to release plus one transient (1100 for the defaults)."""
        p = self.profile
        return int(round((self.t_carry_s + p.release_delay_s + p.transient_s) / self.sample_time_s))

    def output_disturbance(self, mass_kg: float, profile: DisturbanceProfile | None = None) -> np.ndarray:
        """``d_out_n`` of a box of ``mass_kg`` (N, z up, sample 0 = grasp command; no network needed).

        ``profile`` replaces the configured prior about the load's shape and timing.
        """
        return (profile or self.profile).box_force_n(mass_kg, ts_s=self.sample_time_s, t_carry_s=self.t_carry_s,
                                                     n_samples=self.n_samples, gravity_m_s2=self.gravity_m_s2)


@dataclass(frozen=True)
class Prediction:
    """One perception result (see the module docstring for the meaning of each field)."""

    class_k: int
    mass_kg: float
    probabilities: tuple[float, ...]
    confidence: float
    fallback: bool
    d_out_n: np.ndarray = field(repr=False)
    d_p_n: np.ndarray = field(repr=False)
    latency_ms: float
    sample_time_s: float
    frames: int = 1
    source: str = ""

    def to_json(self, *, sequences: bool = False) -> dict[str, Any]:
        """A JSON-ready dict (``file``, ``class``, ``mass_kg``, ``probabilities``, ``confidence``,
        ``fallback``, ``latency_ms``, peak values; the sequences themselves only if ``sequences``)."""
        out: dict[str, Any] = {
            "file": self.source,
            "class": self.class_k,
            "mass_kg": round(self.mass_kg, 6),
            "probabilities": [round(p, 6) for p in self.probabilities],
            "confidence": round(self.confidence, 6),
            "fallback": self.fallback,
            "frames": self.frames,
            "latency_ms": round(self.latency_ms, 3),
            "sample_time_s": self.sample_time_s,
            "n_samples": int(self.d_p_n.shape[0]),
            "d_out_min_n": round(float(self.d_out_n.min()), 6),
            "d_p_min_n": round(float(self.d_p_n.min()), 6),
        }
        if sequences:
            out["d_out_n"] = [round(float(v), 6) for v in self.d_out_n]
            out["d_p_n"] = [round(float(v), 6) for v in self.d_p_n]
        return out


def output_disturbance(config: PredictorConfig, mass_kg: float, *, profile: DisturbanceProfile | None = None
                       ) -> np.ndarray:
    """``d_out_n`` of a box of ``mass_kg`` on ``config``'s samples (N, z up, sample 0 = grasp
    command); ``profile`` replaces the configured prior about the load's shape and timing
    (:meth:`PredictorConfig.output_disturbance`)."""
    return config.output_disturbance(mass_kg, profile)


def vote(probs: np.ndarray) -> tuple[int, float]:
    """``(index of the winning class, confidence)`` of per-frame probabilities ``(n_frames, n_classes)``.

    The winner has the largest mean probability; the confidence is that mean for one frame and,
    for several, the smaller of it and the winner's share of the frames' votes.
    """
    mean = probs.mean(axis=0)
    best = int(np.argmax(mean))
    if probs.shape[0] == 1:
        return best, float(mean[best])
    votes = np.bincount(probs.argmax(axis=1), minlength=probs.shape[1])
    return best, float(min(mean[best], votes[best] / probs.shape[0]))


@dataclass(frozen=True)
class Classification:
    """The CNN half of a :class:`Prediction`: class, mass, probabilities (mean over the frames),
    confidence and fallback, as :meth:`Predictor.predict_frames` gives them."""

    class_k: int
    mass_kg: float
    probabilities: tuple[float, ...]
    confidence: float
    fallback: bool


def flip_average(cnn_card: dict[str, Any]) -> bool:
    """Whether a CNN card asks for its probabilities averaged over :data:`models.image.FLIP_VIEWS`
    (``inference.flip_average``; absent: False, one view)."""
    inference = cnn_card.get("inference")
    if inference is None:
        return False
    if not isinstance(inference, dict) or not isinstance(inference.get("flip_average", False), bool):
        raise ValueError("the card's inference must be an object with a boolean flip_average")
    return bool(inference.get("flip_average", False))


class Classifier:
    """The weight-class CNN alone, without PyTorch (:class:`models.cnn_runtime.CnnRuntime` on the
    verified ``cnn`` checkpoint). Its classes and confidences are :class:`Predictor`'s to about 1e-6.

    Build it with :meth:`load`.
    """

    def __init__(self, runtime: Any, cnn_card: dict[str, Any], confidence_threshold: float) -> None:
        self.runtime, self.cnn_card = runtime, cnn_card
        self.confidence_threshold = float(confidence_threshold)
        self.classes: tuple[int, ...] = tuple(int(k) for k in cnn_card["classes"])
        self.class_mass_kg: tuple[float, ...] = tuple(float(m) for m in cnn_card["mass_kg"])

    @classmethod
    def load(cls, weights_dir: str | Path | None = None, config: PredictorConfig | None = None) -> "Classifier":
        """Load and verify ``cnn.pt``/``cnn.json`` (the checks of :meth:`Predictor.load`).

        Raises
        ------
        models.checkpoint.CheckpointError
            The checkpoint or card is missing, corrupt or does not fit the network.
        """
        from models.checkpoint import CheckpointError, load_checkpoint_arrays
        from models.cnn_runtime import CnnRuntime

        config = config if config is not None else PredictorConfig()
        state, card = load_checkpoint_arrays(weights_dir, "cnn")
        try:
            runtime = CnnRuntime(state, dict(card["config"]), flip_average=flip_average(card))
            if len(card["classes"]) != runtime.n_classes or len(card["mass_kg"]) != runtime.n_classes:
                raise ValueError("classes/mass_kg do not match the network's outputs")
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"cnn checkpoint: model card has an invalid architecture ({exc})") from None
        return cls(runtime, card, config.confidence_threshold)

    def classify(self, images: Sequence[np.ndarray]) -> Classification:
        """Vote over one or more decoded frames of the same box (OpenCV BGR, gray or BGRA).

        Raises
        ------
        models.image.ImageError
            No frames, or a frame that cannot be preprocessed.
        """
        from models.image import ImageError, preprocess

        if len(images) == 0:
            raise ImageError("no frames to classify")
        side = self.runtime.input_px
        probs = self.runtime.probabilities(np.stack([preprocess(img, input_px=side) for img in images]))
        best, confidence = vote(probs)
        return Classification(class_k=self.classes[best], mass_kg=self.class_mass_kg[best],
                              probabilities=tuple(float(p) for p in probs.mean(axis=0)), confidence=confidence,
                              fallback=confidence < self.confidence_threshold)


class Predictor:
    """The loaded perception chain. Build it with :meth:`load`."""

    def __init__(self, cnn: Any, lstm: Any, cnn_card: dict[str, Any], lstm_card: dict[str, Any],
                 config: PredictorConfig) -> None:
        self.cnn, self.lstm = cnn, lstm
        self.cnn_card, self.lstm_card = cnn_card, lstm_card
        self._flip_average = flip_average(cnn_card)
        self.config = config
        self.classes: tuple[int, ...] = tuple(int(k) for k in cnn_card["classes"])
        self.class_mass_kg: tuple[float, ...] = tuple(float(m) for m in cnn_card["mass_kg"])
        trained_ts = float(lstm_card.get("input", {}).get("sample_time_s", config.sample_time_s))
        if abs(trained_ts - config.sample_time_s) > 1e-12:
            log.warning("LSTM was trained at %.4g s, profiles are sampled at %.4g s", trained_ts,
                        config.sample_time_s)

    @classmethod
    def load(cls, weights_dir: str | Path | None = None, config: PredictorConfig | None = None) -> "Predictor":
        """Load and verify ``cnn.pt``/``cnn.json`` and ``lstm.pt``/``lstm.json``.

        Parameters
        ----------
        weights_dir : path, optional
            Directory holding both checkpoints (default: the shipped ``models/weights``).
        config : PredictorConfig, optional

        Raises
        ------
        models.checkpoint.CheckpointError
            A checkpoint or card is missing, corrupt or does not fit the network.
        """
        import torch

        from models.checkpoint import CheckpointError, load_checkpoint, load_into
        from models.cnn import BoxCnn, CnnConfig
        from models.lstm import DisturbanceLstm, LstmConfig

        config = config if config is not None else PredictorConfig()
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        state, cnn_card = load_checkpoint(weights_dir, "cnn")
        try:
            cnn = BoxCnn(CnnConfig(**cnn_card["config"]))
            flip_average(cnn_card)  # a malformed inference entry is a bad card
            if len(cnn_card["classes"]) != cnn.config.n_classes or len(cnn_card["mass_kg"]) != cnn.config.n_classes:
                raise ValueError("classes/mass_kg do not match n_classes")
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"cnn checkpoint: model card has an invalid architecture ({exc})") from None
        load_into(cnn, state, "cnn")
        state, lstm_card = load_checkpoint(weights_dir, "lstm")
        try:
            lstm = DisturbanceLstm(LstmConfig(**lstm_card["config"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"lstm checkpoint: model card has an invalid architecture ({exc})") from None
        load_into(lstm, state, "lstm")
        return cls(cnn, lstm, cnn_card, lstm_card, config)

    # ------------------------------------------------------------------ pieces
    def class_probabilities(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """Softmax probabilities ``(n_frames, n_classes)`` for decoded OpenCV images."""
        from models.cnn import predict_proba, preprocess

        batch = np.stack([preprocess(img, input_px=self.cnn.config.input_px) for img in images])
        if self._flip_average:
            from models.image import average_views, flip_views

            return average_views(predict_proba(self.cnn, flip_views(batch)), batch.shape[0])
        return predict_proba(self.cnn, batch)

    def disturbance(self, mass_kg: float, *, profile: DisturbanceProfile | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """``(d_out_n, d_p_n)`` for a box of ``mass_kg`` (N, z up, sample 0 = grasp command).

        ``profile`` replaces the configured prior about the load's shape and timing.
        """
        from models.lstm import predict_sequence

        d_out = self.config.output_disturbance(mass_kg, profile)
        return d_out, predict_sequence(self.lstm, d_out)

    # ------------------------------------------------------------------ whole chain
    def predict_frames(self, images: Sequence[np.ndarray], *, source: str = "",
                       _t0: float | None = None) -> Prediction:
        """Vote over one or more decoded frames of the same box.

        Raises
        ------
        models.cnn.ImageError
            No frames, or a frame that cannot be preprocessed.
        """
        from models.cnn import ImageError

        t0 = time.perf_counter() if _t0 is None else _t0
        if len(images) == 0:
            raise ImageError(f"{source or 'camera'}: no frames to predict from")
        try:
            probs = self.class_probabilities(images)
        except ImageError as exc:
            raise ImageError(f"{source}: {exc}" if source else str(exc)) from None
        mean = probs.mean(axis=0)
        best, confidence = vote(probs)
        class_k, mass_kg = self.classes[best], self.class_mass_kg[best]
        d_out, d_p = self.disturbance(mass_kg)
        latency_ms = (time.perf_counter() - t0) * 1000.0
        return Prediction(class_k=class_k, mass_kg=mass_kg, probabilities=tuple(float(p) for p in mean),
                          confidence=confidence, fallback=confidence < self.config.confidence_threshold,
                          d_out_n=d_out, d_p_n=d_p, latency_ms=latency_ms,
                          sample_time_s=self.config.sample_time_s, frames=len(images), source=source)

    def predict_image(self, image: np.ndarray, *, source: str = "") -> Prediction:
        """Predict from one decoded OpenCV image (gray, BGR or BGRA)."""
        return self.predict_frames([image], source=source)

    def predict_bytes(self, data: bytes, *, source: str = "image") -> Prediction:
        """Decode encoded image bytes (PNG, JPEG, ...) and predict; latency includes the decode."""
        from models.cnn import decode_image

        t0 = time.perf_counter()
        return self.predict_frames([decode_image(data, name=source)], source=source, _t0=t0)

    def predict_file(self, path: str | Path) -> Prediction:
        """Read and predict one image file.

        Raises
        ------
        models.cnn.ImageError
            Missing, unreadable, not a regular file, over 64 MB or 50 megapixels (refused before
            reading / decoding), empty, undecodable, too small or too large image.
        """
        from companion.perception.camera import read_image_file

        path = Path(path)
        t0 = time.perf_counter()
        return self.predict_frames([read_image_file(path)], source=str(path), _t0=t0)
