"""Training end to end on tiny sets: checkpoints, cards, and a predictor that loads what was written."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys

import numpy as np
import pytest

from companion.perception.predictor import Predictor
from models.training.boxes import render_box
from models.checkpoint import WEIGHTS_DIR, file_sha256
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


@pytest.mark.parametrize("flags, message", [
    (["cnn", "--conv2-channels", "16", "--pool-px", "4", "--pool2-px", "3"],
     "error: pool2_px (3) must divide input_px // pool_px (16)"),
    (["cnn", "--conv2-channels", "-2"], "error: conv2_channels must be in 0..256"),
    (["cnn", "--pool-px", "5"], "error: pool_px (5) must divide input_px (64)"),
    (["cnn", "--batch-size", "0"], "error: batch_size must be >= 1"),
    (["cnn", "--input-px", "90"], "error: pool_px (8) must divide input_px (90)"),
    (["cnn", "--input-px", "512"], "error: input_px must be an integer in 16..256"),
    (["cnn", "--train-nuisance", "0.6", "0.2"], "error: train_nuisance must be (lo, hi) with 0 <= lo <= hi <= 1"),
])
def test_cli_rejects_an_impossible_architecture(tmp_path, flags, message) -> None:
    # GIVEN a network the CLI cannot build WHEN asked to train it THEN it stops at once, naming the setting
    proc = subprocess.run([sys.executable, "-m", "models.training.train", *flags, "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith(message)
    assert not (tmp_path / "cnn.pt").exists()


def test_cli_refuses_cnn_flags_for_the_lstm(tmp_path) -> None:
    proc = subprocess.run([sys.executable, "-m", "models.training.train", "lstm", "--conv2-channels", "8",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--conv2-channels: for the CNN only" in proc.stderr


def test_a_two_block_network_trains_and_its_card_describes_it(tmp_path) -> None:
    # GIVEN a tiny training of a network with a second block, mini-batches and Adam
    cfg = CnnTrainConfig(seed=4, epochs=1, n_train=24, n_val=5, n_test=5, workers=1, conv_channels=8, pool_px=4,
                         conv2_channels=12, pool2_px=2, optimizer="adam", batch_size=8, flip_average=True)
    train_cnn(cfg, tmp_path)
    card = json.loads((tmp_path / "cnn.json").read_text())
    # THEN the card's config names the second block and the predictor (NumPy, no PyTorch) loads it
    assert card["config"]["conv2_channels"] == 12 and card["config"]["pool2_px"] == 2
    assert card["tensor_shapes"]["conv2.weight"] == [12, 8, 3, 3]
    assert any("two of them" in note for note in card["notes"])
    assert any("adam with mini-batches of 8" in note for note in card["notes"])
    from companion.perception.predictor import Classifier

    result = Classifier.load(tmp_path).classify([render_box(3, 2)])
    assert result.class_k in (1, 2, 3, 4, 5) and len(result.probabilities) == 5


def test_a_larger_input_trains_and_both_runtimes_classify_at_that_size(tmp_path) -> None:
    # GIVEN a tiny training of a two-block network on a 32 px input, from strong-nuisance photos only
    from companion.perception.predictor import Classifier

    cfg = CnnTrainConfig(seed=5, epochs=1, n_train=20, n_val=5, n_test=5, workers=1, conv_channels=6, pool_px=4,
                         conv2_channels=8, pool2_px=2, input_px=32, train_nuisance=(0.5, 1.0))
    train_cnn(cfg, tmp_path)
    card = json.loads((tmp_path / "cnn.json").read_text())
    # THEN the card records the input size and the nuisance range, and the FC layer reads a 4 x 4 map
    assert card["config"]["input_px"] == 32 and card["input"]["size_px"] == 32
    assert card["data"]["train_nuisance"] == [0.5, 1.0]
    assert card["tensor_shapes"]["fc.weight"] == [5, 8 * 4 * 4]
    assert any("32 x 32 pixels" in note for note in card["notes"])
    # AND the NumPy classifier and the PyTorch predictor both preprocess to 32 px and agree
    for name in ("lstm.pt", "lstm.json"):  # the predictor loads both networks
        shutil.copy(WEIGHTS_DIR / name, tmp_path / name)
    photos = [render_box(k, 60 + k, nuisance="strongest") for k in (1, 3, 5)]
    ours = Classifier.load(tmp_path).classify(photos)
    theirs = Predictor.load(tmp_path).predict_frames(photos)
    assert ours.class_k == theirs.class_k
    np.testing.assert_allclose(ours.probabilities, theirs.probabilities, atol=1e-5, rtol=0)


def test_random_training_flips_are_the_four_views_and_seeded() -> None:
    # GIVEN a batch of distinct inputs and a seeded generator
    import torch

    from models.training.train import _random_flips

    x = torch.arange(64 * 2 * 3 * 4, dtype=torch.float32).reshape(64, 2, 3, 4)
    a = _random_flips(x, torch.Generator().manual_seed(9))
    b = _random_flips(x, torch.Generator().manual_seed(9))
    # THEN each output is one of the input's four views, the draw repeats for a seed, and all four occur
    views = [x, x.flip(3), x.flip(2), x.flip((2, 3))]
    seen = set()
    for i in range(64):
        match = [v for v in range(4) if torch.equal(a[i], views[v][i])]
        assert match, f"input {i} is not one of its flipped views"
        seen.add(match[0])
    assert torch.equal(a, b) and seen == {0, 1, 2, 3}
    assert torch.equal(x, torch.arange(64 * 2 * 3 * 4, dtype=torch.float32).reshape(64, 2, 3, 4))  # input untouched


def test_fine_tuning_starts_from_the_source_and_records_it(tmp_path, caplog) -> None:
    # GIVEN a tiny trained checkpoint
    import torch

    small = dict(n_train=16, n_val=5, n_test=5, workers=1, conv_channels=6, pool_px=4, conv2_channels=8,
                 pool2_px=2, input_px=32)
    train_cnn(CnnTrainConfig(seed=5, epochs=1, **small), tmp_path / "src")
    src_card = json.loads((tmp_path / "src" / "cnn.json").read_text())
    src = torch.load(tmp_path / "src" / "cnn.pt", weights_only=True)
    # WHEN it is fine-tuned on new photos with a tiny learning rate, with random flips
    model, card = train_cnn(CnnTrainConfig(seed=6, epochs=1, lr=1e-9, train_flips=True, init=tmp_path / "src",
                                           **small), tmp_path / "ft")
    # THEN the weights stay next to the source's (they started there) and the card names the source
    for name, value in model.state_dict().items():
        np.testing.assert_allclose(value.numpy(), src[name].numpy(), atol=1e-6, rtol=0)
    assert card["training"]["init"] == {"dir": str(tmp_path / "src"), "sha256": src_card["sha256"]}
    assert card["training"]["train_flips"] is True
    assert any(note.startswith("Fine-tuned from the checkpoint in") for note in card["notes"])
    # AND fine-tuning on the source's own photos is warned about
    with caplog.at_level(logging.WARNING, logger="models.training.train"):
        train_cnn(CnnTrainConfig(seed=5, epochs=1, lr=1e-9, init=tmp_path / "src", **small))
    assert "was trained on the photos of seed 5 too" in caplog.text
    # AND a source of another network is refused, naming the difference, before any training
    with pytest.raises(ValueError, match=r"init: .* holds another network: conv2_channels 8 \(here 4\)"):
        train_cnn(CnnTrainConfig(seed=6, epochs=1, init=tmp_path / "src", **{**small, "conv2_channels": 4}))
    with pytest.raises(ValueError, match="init: cnn checkpoint"):
        train_cnn(CnnTrainConfig(seed=6, epochs=1, init=tmp_path / "nowhere", **small))
