"""Checkpoint save/load: hashes, tensor shapes, and refusal of anything but plain tensors."""

from __future__ import annotations

import json
import pickle
import shutil

import pytest
import torch

from models.checkpoint import (WEIGHTS_DIR, CheckpointError, file_sha256, load_checkpoint, load_into,
                               save_checkpoint)
from models.cnn import BoxCnn, CnnConfig
from models.lstm import DisturbanceLstm, LstmConfig


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(1)
    model = BoxCnn(CnnConfig())
    save_checkpoint(model, tmp_path, "cnn", {"config": {"n_classes": 5}})
    return tmp_path, model


def test_round_trip_restores_the_weights(saved) -> None:
    # GIVEN a saved network WHEN loaded into a fresh one THEN every tensor is identical
    directory, model = saved
    state, card = load_checkpoint(directory, "cnn")
    fresh = BoxCnn(CnnConfig())
    load_into(fresh, state, "cnn")
    for k, v in model.state_dict().items():
        assert torch.equal(v, fresh.state_dict()[k])
    assert card["sha256"] == file_sha256(directory / "cnn.pt")


def test_missing_card_and_missing_weights(tmp_path, saved) -> None:
    directory, _ = saved
    with pytest.raises(CheckpointError, match="model card .* is missing"):
        load_checkpoint(tmp_path / "nowhere", "cnn")
    (directory / "cnn.pt").unlink()
    with pytest.raises(CheckpointError, match="weights file .* is missing"):
        load_checkpoint(directory, "cnn")


def test_corrupt_weights_fail_the_hash(saved) -> None:
    # GIVEN a weights file with one byte changed
    directory, _ = saved
    data = bytearray((directory / "cnn.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (directory / "cnn.pt").write_bytes(bytes(data))
    # THEN loading says it is corrupt
    with pytest.raises(CheckpointError, match="corrupt or was replaced"):
        load_checkpoint(directory, "cnn")


def test_unreadable_card(saved) -> None:
    directory, _ = saved
    (directory / "cnn.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(directory, "cnn")


def test_arbitrary_pickle_is_refused(saved) -> None:
    # GIVEN a pickle of a non-tensor object with a card whose hash matches it
    directory, _ = saved

    (directory / "cnn.pt").write_bytes(pickle.dumps({"conv.weight": shutil.rmtree}))
    card = json.loads((directory / "cnn.json").read_text())
    card["sha256"] = file_sha256(directory / "cnn.pt")
    (directory / "cnn.json").write_text(json.dumps(card))
    # THEN it is not unpickled into a callable: weights_only loading refuses it
    with pytest.raises(CheckpointError, match="cannot be read as tensors|not a dict of tensors"):
        load_checkpoint(directory, "cnn")


def test_shapes_different_from_the_card(saved) -> None:
    # GIVEN weights of another architecture saved under the card's hash
    directory, _ = saved
    other = BoxCnn(CnnConfig(conv_channels=8))
    torch.save(other.state_dict(), directory / "cnn.pt")
    card = json.loads((directory / "cnn.json").read_text())
    card["sha256"] = file_sha256(directory / "cnn.pt")
    (directory / "cnn.json").write_text(json.dumps(card))
    # THEN the shape check names the mismatch
    with pytest.raises(CheckpointError, match="tensors do not match the card"):
        load_checkpoint(directory, "cnn")


def test_checkpoint_that_does_not_fit_the_network(saved) -> None:
    # GIVEN a valid checkpoint loaded into a network of another shape THEN a clear mismatch error
    directory, _ = saved
    state, _ = load_checkpoint(directory, "cnn")
    with pytest.raises(CheckpointError, match="does not fit the network"):
        load_into(BoxCnn(CnnConfig(conv_channels=8)), state, "cnn")


@pytest.mark.parametrize("name, build", [("cnn", lambda c: BoxCnn(CnnConfig(**c))),
                                         ("lstm", lambda c: DisturbanceLstm(LstmConfig(**c)))])
def test_shipped_checkpoints_load_and_are_small(name, build) -> None:
    # GIVEN the shipped weights THEN they verify, fit their architecture and stay a few MB at most
    state, card = load_checkpoint(WEIGHTS_DIR, name)
    load_into(build(card["config"]), state, name)
    assert (WEIGHTS_DIR / f"{name}.pt").stat().st_size < 4_000_000
