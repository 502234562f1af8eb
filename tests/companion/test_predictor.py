"""The perception chain: photo -> class -> mass -> d_out -> LSTM -> d_p, on the shipped checkpoints."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from companion.perception.predictor import Prediction, Predictor, PredictorConfig
from models.training.boxes import render_box
from models.checkpoint import CheckpointError
from models.cnn import ImageError
from companion.control.profile import DisturbanceProfile

G = 9.81


@pytest.fixture(scope="module")
def predictor(shipped_predictor):
    return shipped_predictor


def _write(path, img) -> str:
    assert cv2.imwrite(str(path), img)
    return str(path)


@pytest.mark.parametrize("class_k", [1, 2, 3, 4, 5])
def test_predicts_class_mass_and_disturbance_from_a_file(tmp_path, predictor, class_k: int) -> None:
    # GIVEN a fresh photo of a box of class k written as a JPEG
    path = _write(tmp_path / f"box{class_k}.jpg", render_box(class_k, 90_000 + class_k))
    # WHEN predicted from the file
    res = predictor.predict_file(path)
    # THEN the class and mass are right and the profiles cover grasp .. release + transient at 100 Hz
    assert isinstance(res, Prediction)
    assert res.class_k == class_k and res.mass_kg == pytest.approx(0.1 * class_k)
    assert len(res.probabilities) == 5 and sum(res.probabilities) == pytest.approx(1.0, abs=1e-5)
    assert res.confidence == pytest.approx(max(res.probabilities))
    assert res.d_out_n.shape == res.d_p_n.shape == (1100,)
    assert res.sample_time_s == 0.01 and res.latency_ms > 0
    weight = res.mass_kg * G
    # d_out is the stub's profile; d_p starts at zero, carries about the box weight, returns to ~0
    assert np.allclose(res.d_out_n, DisturbanceProfile().box_force_n(res.mass_kg))
    assert abs(res.d_p_n[0]) < 0.1 * weight
    assert np.median(res.d_p_n[200:900]) == pytest.approx(-weight, rel=0.1)
    assert abs(res.d_p_n[-1]) < 0.25 * weight


@pytest.mark.parametrize("layout", ["gray", "alpha"])
def test_gray_and_alpha_images_are_predicted(tmp_path, predictor, layout: str) -> None:
    # GIVEN a PNG of a heavy box saved as gray or with an alpha channel
    img = render_box(5, 91_000, nuisance="none")
    if layout == "gray":
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
        img[..., 3] = 255
    res = predictor.predict_file(_write(tmp_path / f"{layout}.png", img))
    # THEN the heavy box is recognised either way
    assert res.class_k == 5 and np.isfinite(res.d_p_n).all()


@pytest.mark.parametrize("content, match", [(None, "no such file"), (b"", "empty file"),
                                            (b"GIF89a but not really" * 50, "not a decodable image|megapixel limit")])
def test_bad_files_raise_clear_image_errors(tmp_path, predictor, content, match) -> None:
    # GIVEN a missing file, a zero-byte file, and a non-image with an image extension
    path = tmp_path / "bad.png"
    if content is not None:
        path.write_bytes(content)
    # THEN one clear ImageError
    with pytest.raises(ImageError, match=match):
        predictor.predict_file(path)


def test_tiny_image_is_refused(tmp_path, predictor) -> None:
    path = _write(tmp_path / "tiny.png", np.full((4, 4, 3), 128, np.uint8))
    with pytest.raises(ImageError, match="tiny.png: image too small"):
        predictor.predict_file(path)


def test_frames_vote_and_confidence_is_the_weaker_of_share_and_probability(predictor) -> None:
    # GIVEN four frames of a class-4 box and one of a class-1 box
    frames = [render_box(4, 92_000 + i) for i in range(4)] + [render_box(1, 92_100)]
    res = predictor.predict_frames(frames, source="burst")
    # THEN the majority wins, and confidence <= the 4/5 vote share
    assert res.class_k == 4 and res.frames == 5
    assert res.confidence <= 0.8 + 1e-9
    assert res.confidence == pytest.approx(min(max(res.probabilities), 0.8))


def test_fallback_follows_the_confidence_threshold(predictor) -> None:
    # GIVEN an ambiguous picture: a class-2 and a class-4 photo blended half and half
    img = cv2.addWeighted(render_box(2, 93_001), 0.5, render_box(4, 93_101), 0.5, 0)
    res = predictor.predict_image(img)
    assert res.confidence < 0.999

    def with_threshold(t: float) -> Predictor:
        return Predictor(predictor.cnn, predictor.lstm, predictor.cnn_card, predictor.lstm_card,
                         PredictorConfig(confidence_threshold=t))

    # THEN it falls back just above its confidence and not just below; the default (0.6) decides as documented
    assert with_threshold(min(1.0, res.confidence + 1e-4)).predict_image(img).fallback
    assert not with_threshold(res.confidence - 1e-4).predict_image(img).fallback
    assert res.fallback == (res.confidence < 0.6)


def test_no_frames_is_an_error(predictor) -> None:
    with pytest.raises(ImageError, match="no frames"):
        predictor.predict_frames([])


def test_carry_time_is_a_parameter(predictor) -> None:
    # GIVEN a 6 s carry THEN the profiles are 7 s long and the release shows 6 s after the grasp
    short = Predictor(predictor.cnn, predictor.lstm, predictor.cnn_card, predictor.lstm_card,
                      PredictorConfig(t_carry_s=6.0))
    d_out, d_p = short.disturbance(0.4)
    assert d_out.shape == d_p.shape == (700,)
    assert d_out[500] == pytest.approx(-0.4 * G) and d_out[-1] > -0.01
    assert abs(d_p[-1]) < 0.25 * 0.4 * G


def test_json_has_the_documented_fields(predictor) -> None:
    res = predictor.predict_image(render_box(2, 94_000), source="x.jpg")
    out = res.to_json(sequences=True)
    for key in ("file", "class", "mass_kg", "probabilities", "confidence", "fallback", "latency_ms",
                "d_out_n", "d_p_n"):
        assert key in out
    assert len(out["d_p_n"]) == 1100 and out["file"] == "x.jpg"


@pytest.mark.parametrize("kwargs", [{"confidence_threshold": 1.5}, {"t_carry_s": 0.0}, {"torch_threads": -1}])
def test_config_rejects_bad_values(kwargs) -> None:
    with pytest.raises(ValueError):
        PredictorConfig(**kwargs)


def test_missing_weights_directory_is_a_checkpoint_error(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="missing"):
        Predictor.load(tmp_path)


def test_prediction_is_frozen(predictor) -> None:
    res = predictor.predict_image(render_box(1, 95_000))
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.class_k = 3  # type: ignore[misc]
