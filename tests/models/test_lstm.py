"""The disturbance LSTM, its training data (offline DOB flights) and the shipped checkpoint's accuracy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from models.checkpoint import WEIGHTS_DIR, load_checkpoint, load_into
from models.training.datasets import disturbance_sequence, sequence_set
from companion.control.profile import DisturbanceProfile
from models.lstm import DisturbanceLstm, LstmConfig, predict_sequence
from models.training.train import LstmTrainConfig, evaluate_lstm

G = 9.81
FRESH_SEED = 737_373  # never used in training (the card's sets use 11 and 12)


@pytest.fixture(scope="module")
def shipped_lstm() -> DisturbanceLstm:
    state, card = load_checkpoint(None, "lstm")
    model = DisturbanceLstm(LstmConfig(**card["config"]))
    load_into(model, state, "lstm")
    return model


def test_sequence_matches_the_stub_and_is_zero_before_the_grasp() -> None:
    # GIVEN one flight with a 0.4 kg box, with and without sensor noise
    d_out, d_in = disturbance_sequence(0.4, seed=3)
    _, d_clean = disturbance_sequence(0.4, seed=3, noise=False)
    # THEN (the stub's box force equals the profile, checked inside) d_in starts near zero, settles at about
    # the box weight while carried, and the noisy d_in stays within sensor-noise distance of the clean one
    assert d_out.shape == d_in.shape == (1100,)
    assert abs(d_clean[0]) < 0.05
    assert np.median(d_clean[300:900]) == pytest.approx(-0.4 * G, rel=0.05)
    assert np.sqrt(np.mean((d_in - d_clean) ** 2)) < 0.3


def test_sequence_sets_are_deterministic() -> None:
    a = sequence_set(2, seed=5)
    b = sequence_set(2, seed=5)
    assert np.array_equal(a.d_in, b.d_in) and np.array_equal(a.mass_kg, b.mass_kg)
    assert 0.05 <= a.mass_kg.min() and a.mass_kg.max() <= 0.6


def test_shipped_lstm_rmse_on_fresh_flights(shipped_lstm) -> None:
    # GIVEN 12 fresh flights (a seed never used in training), each also flown without sensor noise
    fresh = sequence_set(12, FRESH_SEED, clean=True, workers=1)
    # WHEN the shipped LSTM predicts d_in from d_out
    m = evaluate_lstm(shipped_lstm, fresh)
    # THEN the error against the mass-determined (noise-free) d_in is <= 2 % of the peak, and against the
    # noisy d_in it is no worse than the sensor-noise floor plus a little
    assert m["rmse_over_peak"] <= 0.02, m
    assert m["grasp_window_rmse_over_peak"] <= 0.03, m
    assert m["rmse_vs_noisy_n"] <= 1.1 * m["noise_floor_n"] + 0.01, m


def test_predict_sequence_single_and_batch(shipped_lstm) -> None:
    prior = DisturbanceProfile()
    d = np.stack([prior.box_force_n(0.2), prior.box_force_n(0.4)])
    batch = predict_sequence(shipped_lstm, d)
    single = predict_sequence(shipped_lstm, d[1])
    assert batch.shape == (2, 1100) and single.shape == (1100,)
    assert np.allclose(batch[1], single, atol=1e-5)
    # heavier box, larger predicted input disturbance
    assert batch[1, 500] < batch[0, 500] < 0


def test_untrained_forward_shape() -> None:
    torch.manual_seed(0)
    y = DisturbanceLstm(LstmConfig(hidden=4))(torch.zeros(3, 50))
    assert y.shape == (3, 50)


@pytest.mark.parametrize("kwargs", [{"hidden": 0}, {"scale_n": 0.0}])
def test_lstm_config_validation(kwargs) -> None:
    with pytest.raises(ValueError):
        LstmConfig(**kwargs)


@pytest.mark.parametrize("kwargs, match", [({"n_sequences": 3}, "n_sequences"),
                                           ({"transient_weight": 0.5}, "transient_weight")])
def test_train_config_validation(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        LstmTrainConfig(**kwargs)


def test_shipped_card_documents_data_and_metrics() -> None:
    card = json.loads((WEIGHTS_DIR / "lstm.json").read_text())
    assert "nominal motor lag" in card["data"]["d_in_definition"]
    assert card["data"]["n_sequences"] == 1000
    assert card["metrics"]["test"]["rmse_over_peak"] <= 0.02
    # the grasp transient, where the feed-forward acts, is fitted too (largest error, mean over flights)
    assert card["metrics"]["test"]["grasp_window_max_error_over_peak"] <= 0.05
    assert card["input"]["n_steps"] == 1100 and card["input"]["sample_time_s"] == 0.01
    assert card["timing_s"]["total_from_scratch"] > 0
