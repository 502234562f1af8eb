"""The box's weight from its photo: the printed label first, the CNN as the fallback, no PyTorch.

:class:`WeightReader` reads the parcel's label (:func:`companion.perception.label.read_label`)
and classifies the photo with the CNN's NumPy forward pass
(:class:`companion.perception.predictor.Classifier`), always both, then applies the documented
rule of :func:`companion.perception.label.decide_weight` (label, CNN or fallback; a label more
than one class from a confident CNN is not flown). The output disturbance ``d_out`` of the mass
flown comes from the companion's prior (:func:`companion.perception.predictor.output_disturbance`).

PyTorch is imported only for the LSTM's ``d_p`` (``lstm=True``); the label, the CNN's class and
``d_out`` need none of it (importing it costs 2-3 s and ~300 MB).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from companion.perception.label import (LabelCheck, LabelCheckParams, LabelReaderConfig, LabelReading,
                                        WeightDecision, WeightDecisionParams, decide_weight, label_consistent,
                                        read_label)
from companion.perception.predictor import Classification, Classifier, PredictorConfig, output_disturbance

__all__ = ["WeightPrediction", "WeightReader", "read_frames_label"]


def read_frames_label(frames: Sequence[np.ndarray], config: LabelReaderConfig | None = None) -> LabelReading | None:
    """The label of the first frame it can be read from (frames of one box), or None.

    Raises
    ------
    models.image.ImageError
        A frame that is not an image array.
    """
    from models.image import ImageError

    for frame in frames:
        try:
            reading = read_label(frame, config)
        except ValueError as exc:
            raise ImageError(str(exc)) from None
        if reading is not None:
            return reading
    return None


@dataclass(frozen=True)
class WeightPrediction:
    """One weight prediction: the CNN's :class:`Classification` (always), the label reading (or
    None), the :class:`WeightDecision` and the output disturbance of the mass flown; ``d_p_n`` only
    when the LSTM was asked for. ``label_ms`` is the label reading's share of ``latency_ms``."""

    cnn: Classification
    label: LabelReading | None
    decision: WeightDecision
    d_out_n: np.ndarray = field(repr=False)
    d_p_n: np.ndarray | None = field(repr=False)
    sample_time_s: float
    latency_ms: float
    label_ms: float
    frames: int = 1
    source: str = ""

    @property
    def mass_kg(self) -> float:
        """The mass flown (the declared mass or the CNN class's; see :class:`WeightDecision`)."""
        return self.decision.mass_kg

    def check_pull(self, measured_load_n: float, params: LabelCheckParams | None = None) -> LabelCheck | None:
        """The pull's verdict on the label read (:func:`companion.perception.label.label_consistent`).

        Call it once the box hangs from the gripper, with the load measured then (N, from the
        thrust's rise or a load cell). A label that is not ``consistent`` is handled like a wrong
        prediction: the feed-forward made for :attr:`mass_kg` is not flown.

        Returns
        -------
        LabelCheck or None
            None when no label was read (nothing to check: the CNN's class is checked by the
            mission's own load rules).

        Raises
        ------
        ValueError
            A measured load that is not a finite number.
        """
        if self.label is None:
            return None
        return label_consistent(self.label.declared_mass_kg, measured_load_n, params)

    def to_json(self, *, sequences: bool = False) -> dict[str, Any]:
        """A JSON-ready dict: ``file``, ``weight_source``, ``mass_kg``, ``fallback``, ``label_text``
        (None without a readable label), ``parcel_id``, ``declared_mass_kg``, ``label_conflict``,
        the CNN's ``class``, ``cnn_mass_kg``, ``probabilities``, ``confidence``, ``frames``,
        ``latency_ms``, ``label_ms``, ``sample_time_s``, ``n_samples``, ``d_out_min_n`` and (with
        the LSTM) ``d_p_min_n``; the sequences themselves only if ``sequences``."""
        lab, c = self.label, self.cnn
        out: dict[str, Any] = {
            "file": self.source,
            "weight_source": self.decision.weight_source,
            "mass_kg": round(self.decision.mass_kg, 6),
            "fallback": self.decision.fallback,
            "label_text": None if lab is None else lab.text,
            "parcel_id": None if lab is None else lab.parcel_id,
            "declared_mass_kg": None if lab is None else lab.declared_mass_kg,
            "label_conflict": self.decision.label_conflict,
            "class": c.class_k,
            "cnn_mass_kg": round(c.mass_kg, 6),
            "probabilities": [round(p, 6) for p in c.probabilities],
            "confidence": round(c.confidence, 6),
            "frames": self.frames,
            "latency_ms": round(self.latency_ms, 3),
            "label_ms": round(self.label_ms, 3),
            "sample_time_s": self.sample_time_s,
            "n_samples": int(self.d_out_n.shape[0]),
            "d_out_min_n": round(float(self.d_out_n.min()), 6),
        }
        if self.d_p_n is not None:
            out["d_p_min_n"] = round(float(self.d_p_n.min()), 6)
        if sequences:
            out["d_out_n"] = [round(float(v), 6) for v in self.d_out_n]
            if self.d_p_n is not None:
                out["d_p_n"] = [round(float(v), 6) for v in self.d_p_n]
        return out


class WeightReader:
    """Label first, CNN always (NumPy), optional LSTM. Build it with :meth:`load`.

    Parameters
    ----------
    classifier : Classifier
    config : PredictorConfig
    reader : LabelReaderConfig, optional
    rule : WeightDecisionParams, optional
    predictor : companion.perception.predictor.Predictor, optional
        The PyTorch chain, for the LSTM's ``d_p`` only.
    """

    def __init__(self, classifier: Classifier, config: PredictorConfig, reader: LabelReaderConfig | None = None,
                 rule: WeightDecisionParams | None = None, predictor: Any = None) -> None:
        self.classifier, self.config, self.predictor = classifier, config, predictor
        self.reader = reader if reader is not None else LabelReaderConfig()
        self.rule = rule if rule is not None else WeightDecisionParams()

    @classmethod
    def load(cls, weights_dir: str | Path | None = None, config: PredictorConfig | None = None, *,
             lstm: bool = False, reader: LabelReaderConfig | None = None,
             rule: WeightDecisionParams | None = None) -> "WeightReader":
        """Load and verify the CNN checkpoint (and, with ``lstm``, the whole PyTorch chain).

        Raises
        ------
        models.checkpoint.CheckpointError
            A checkpoint or card is missing, corrupt or does not fit the network.
        """
        config = config if config is not None else PredictorConfig()
        predictor = None
        if lstm:
            from companion.perception.predictor import Predictor

            predictor = Predictor.load(weights_dir, config)
        return cls(Classifier.load(weights_dir, config), config, reader, rule, predictor)

    def predict_frames(self, images: Sequence[np.ndarray], *, source: str = "",
                       _t0: float | None = None) -> WeightPrediction:
        """Read the label (the first frame it reads from), classify (vote over the frames), decide.

        Raises
        ------
        models.image.ImageError
            No frames, or a frame that cannot be read or preprocessed.
        """
        from models.image import ImageError

        t0 = time.perf_counter() if _t0 is None else _t0
        if len(images) == 0:
            raise ImageError(f"{source or 'camera'}: no frames to predict from")
        try:
            t_label = time.perf_counter()
            label = read_frames_label(images, self.reader)
            label_ms = (time.perf_counter() - t_label) * 1000.0
            cnn = self.classifier.classify(images)
        except ImageError as exc:
            raise ImageError(f"{source}: {exc}" if source else str(exc)) from None
        decision = decide_weight(label, cnn.mass_kg, cnn.confidence, cnn.fallback, self.rule)
        if self.predictor is not None:
            d_out, d_p = self.predictor.disturbance(decision.mass_kg)
        else:
            d_out, d_p = output_disturbance(self.config, decision.mass_kg), None
        return WeightPrediction(cnn=cnn, label=label, decision=decision, d_out_n=d_out, d_p_n=d_p,
                                sample_time_s=self.config.sample_time_s,
                                latency_ms=(time.perf_counter() - t0) * 1000.0, label_ms=label_ms,
                                frames=len(images), source=source)
