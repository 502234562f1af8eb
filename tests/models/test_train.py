"""Training end to end on tiny sets: checkpoints, cards, and a predictor that loads what was written."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.perception.predictor import Predictor
from models.training.boxes import render_box
from models.checkpoint import file_sha256
from models.training.train import CnnTrainConfig, LstmTrainConfig, train_cnn, train_lstm


@pytest.fixture(scope="module")
def trained_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("weights")
    train_cnn(CnnTrainConfig(seed=7, epochs=1, n_train=40, n_val=10, n_test=10, workers=1), out)
    train_lstm(LstmTrainConfig(seed=7, epochs=2, n_sequences=10, n_fresh=1, batch_size=4, workers=1), out)
    return out


def test_cards_hold_the_documented_fields(trained_dir) -> None:
    # GIVEN tiny CNN and LSTM trainings THEN each card has its hash, shapes, metrics, seeds and timing
    for name in ("cnn", "lstm"):
        card = json.loads((trained_dir / f"{name}.json").read_text())
        assert card["sha256"] == file_sha256(trained_dir / f"{name}.pt")
        assert card["tensor_shapes"] and card["timing_s"]["total_from_scratch"] > 0
        assert card["data"]["seed"] == 7
        assert card["training"]["best_epoch"] >= 1
    cnn = json.loads((trained_dir / "cnn.json").read_text())
    cm = cnn["metrics"]["test_default"]["confusion_true_by_pred"]
    assert len(cm) == 5 and sum(map(sum, cm)) == 10
    lstm = json.loads((trained_dir / "lstm.json").read_text())
    assert lstm["metrics"]["test"]["target"] == "d_in_clean"


def test_predictor_loads_freshly_trained_weights(trained_dir) -> None:
    # GIVEN the tiny checkpoints WHEN the predictor loads them THEN it predicts a valid profile
    pred = Predictor.load(trained_dir)
    res = pred.predict_image(render_box(2, 1))
    assert res.class_k in (1, 2, 3, 4, 5) and res.d_p_n.shape == (1100,)


def test_training_is_deterministic_for_a_seed(tmp_path) -> None:
    # GIVEN the same tiny CNN training twice THEN the same weights (same hash)
    cfg = CnnTrainConfig(seed=3, epochs=1, n_train=20, n_val=5, n_test=5, workers=1)
    train_cnn(cfg, tmp_path / "a")
    train_cnn(cfg, tmp_path / "b")
    assert file_sha256(tmp_path / "a" / "cnn.pt") == file_sha256(tmp_path / "b" / "cnn.pt")


def test_cli_rejects_a_bad_setting(tmp_path) -> None:
    proc = subprocess.run([sys.executable, "-m", "models.training.train", "cnn", "--epochs", "0", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith("error: epochs must be >= 1")
