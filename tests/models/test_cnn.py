"""The CNN's preprocessing and the shipped checkpoint's accuracy on fresh photos decoded from disk."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from models.training.boxes import write_dataset
from models.checkpoint import WEIGHTS_DIR, load_checkpoint, load_into
from models.cnn import INPUT_SIZE_PX, BoxCnn, CnnConfig, ImageError, decode_image, predict_proba, preprocess
from models.training.datasets import load_image_dir
from models.training.train import confusion_matrix, evaluate_cnn

# Seeds never used in training (training uses 1..4 for seed 0; see the model card).
FRESH_SEED_DEFAULT = 424_242
FRESH_SEED_STRONGEST = 515_151


@pytest.fixture(scope="module")
def shipped_cnn() -> BoxCnn:
    state, card = load_checkpoint(None, "cnn")
    model = BoxCnn(CnnConfig(**card["config"]))
    load_into(model, state, "cnn")
    return model


def _rng_image(h: int, w: int, c: int | None, dtype=np.uint8) -> np.ndarray:
    rng = np.random.default_rng(0)
    shape = (h, w) if c is None else (h, w, c)
    hi = 65535 if dtype == np.uint16 else 255
    return rng.integers(0, hi, shape).astype(dtype)


@pytest.mark.parametrize("shape_c, dtype", [(None, np.uint8), (1, np.uint8), (3, np.uint8), (4, np.uint8),
                                            (3, np.uint16)])
def test_preprocess_handles_colour_layouts(shape_c, dtype) -> None:
    # GIVEN gray, single-channel, BGR, BGRA and 16-bit images
    img = _rng_image(120, 160, shape_c, dtype)
    # WHEN preprocessed
    x = preprocess(img)
    # THEN the network input is always 3 x 64 x 64 float32 and finite
    assert x.shape == (3, INPUT_SIZE_PX, INPUT_SIZE_PX) and x.dtype == np.float32
    assert np.isfinite(x).all()


def test_gray_image_gives_equal_channels_and_alpha_is_composited() -> None:
    # GIVEN a gray image and a fully transparent BGRA image
    gray = _rng_image(64, 64, None)
    x = preprocess(gray)
    clear = np.zeros((64, 64, 4), np.uint8)
    clear[..., :3] = 255
    # THEN gray gives three equal channels and transparent pixels become mid grey (not white)
    assert np.allclose(x[0], x[1]) and np.allclose(x[1], x[2])
    assert np.allclose(preprocess(clear), preprocess(np.full((64, 64, 3), 128, np.uint8)), atol=1e-6)


@pytest.mark.parametrize("h, w, match", [(4, 4, "too small"), (7, 100, "too small")])
def test_preprocess_rejects_tiny_images(h, w, match) -> None:
    with pytest.raises(ImageError, match=match):
        preprocess(np.zeros((h, w, 3), np.uint8))


def test_decode_rejects_empty_and_non_images() -> None:
    # GIVEN empty bytes and text bytes THEN a clear ImageError naming the input
    with pytest.raises(ImageError, match="empty file"):
        decode_image(b"", name="x.png")
    with pytest.raises(ImageError, match="not a decodable image"):
        decode_image(b"this is not a PNG at all" * 10, name="x.png")


def test_huge_image_is_predicted(shipped_cnn: BoxCnn) -> None:
    # GIVEN a 6000 x 6000 photo (36 Mpx, a rendered box scaled up), encoded and decoded as PNG
    # (decoding takes about 4 bytes a pixel at its peak; `companion predict` on a 49 Mpx file,
    # in its own process, is tests/companion/test_predict_cli.py's)
    from models.training.boxes import render_box

    img = cv2.resize(render_box(5, 77, nuisance="none", size_px=(640, 480)), (6000, 6000),
                     interpolation=cv2.INTER_LINEAR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert ok
    del img  # 192 MB: only the decoded copy is held from here on (the suite's peak memory)
    # WHEN decoded and preprocessed THEN the network still sees the heavy box
    p = predict_proba(shipped_cnn, preprocess(decode_image(buf.tobytes())))
    assert p.shape == (1, 5) and int(p.argmax()) == 4


def test_forward_shapes_and_softmax() -> None:
    # GIVEN an untrained network and a batch of 3
    torch.manual_seed(0)
    model = BoxCnn(CnnConfig()).eval()
    p = predict_proba(model, np.zeros((3, 3, 64, 64), np.float32))
    # THEN probabilities sum to one per image
    assert p.shape == (3, 5)
    assert np.allclose(p.sum(axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("kwargs, match", [({"n_classes": 1}, "n_classes"), ({"kernel_px": 4}, "kernel_px"),
                                           ({"pool_px": 5}, "pool_px"), ({"conv2_channels": -1}, "conv2_channels"),
                                           ({"conv2_channels": 300}, "conv2_channels"),
                                           ({"conv2_channels": 8, "conv2_kernel_px": 2}, "conv2_kernel_px"),
                                           ({"conv2_channels": 8, "pool_px": 4, "pool2_px": 3}, "pool2_px"),
                                           ({"conv2_channels": 8, "pool_px": 8, "pool2_px": 16}, "pool2_px")])
def test_config_validation(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        CnnConfig(**kwargs)


def test_the_paper_network_has_one_block_and_a_second_block_is_optional() -> None:
    # GIVEN the default network and one with a second block of 24 filters after a 4x4 pool
    one, two = BoxCnn(CnnConfig()), BoxCnn(CnnConfig(conv_channels=8, pool_px=4, conv2_channels=24, pool2_px=2))
    # THEN the default's tensors are the paper's (the shipped checkpoints load unchanged)
    assert set(one.state_dict()) == {"conv.weight", "conv.bias", "fc.weight", "fc.bias"}
    # AND the second block reads the first's 8 maps and feeds 24 maps of 8x8 px to the classifier
    assert tuple(two.conv2.weight.shape) == (24, 8, 3, 3)
    assert tuple(two.fc.weight.shape) == (5, 24 * 8 * 8)
    p = predict_proba(two.eval(), np.zeros((2, 3, 64, 64), np.float32))
    assert p.shape == (2, 5) and np.allclose(p.sum(axis=1), 1.0, atol=1e-5)


def test_confusion_matrix_counts() -> None:
    cm = confusion_matrix(np.array([0, 0, 1, 2]), np.array([0, 1, 1, 2]), 3)
    assert cm.tolist() == [[1, 1, 0], [0, 1, 0], [0, 0, 1]]


@pytest.mark.parametrize("strength, seed, n, goal", [("default", FRESH_SEED_DEFAULT, 300, 0.95),
                                                     ("strongest", FRESH_SEED_STRONGEST, 400, 0.90)])
def test_shipped_cnn_accuracy_on_fresh_photos_from_disk(tmp_path, shipped_cnn, strength, seed, n, goal) -> None:
    # GIVEN fresh photos (a seed never used in training) of unlabelled boxes, written as JPEG files
    # (the shipped CNN's goal is on the box's looks; docs/label.md measures it on labelled boxes)
    write_dataset(tmp_path / strength, n, seed, nuisance=strength, label_fraction=0.0)
    # WHEN they are decoded from disk with OpenCV and classified
    data = load_image_dir(tmp_path / strength)
    result = evaluate_cnn(shipped_cnn, data)
    # THEN the accuracy meets the goal, and every class is mostly recognised
    assert result["accuracy"] >= goal, result
    cm = np.array(result["confusion_true_by_pred"])
    assert (np.diag(cm) / cm.sum(axis=1)).min() >= 0.75


def test_shipped_cnn_reads_gray_photos_from_disk(tmp_path, shipped_cnn) -> None:
    # GIVEN fresh photos saved as single-channel gray PNGs (a monochrome camera)
    write_dataset(tmp_path / "colour", 200, 616_161, nuisance="default", fmt="png", label_fraction=0.0)
    (tmp_path / "gray").mkdir()
    for f in (tmp_path / "colour").iterdir():
        if f.suffix == ".png":
            gray = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            assert cv2.imwrite(str(tmp_path / "gray" / f.name), gray)
    (tmp_path / "gray" / "labels.csv").write_bytes((tmp_path / "colour" / "labels.csv").read_bytes())
    # WHEN decoded (one channel) and classified THEN most are still right without the colour cues
    data = load_image_dir(tmp_path / "gray")
    assert evaluate_cnn(shipped_cnn, data)["accuracy"] >= 0.8


def test_shipped_card_records_acceptance_figures() -> None:
    # GIVEN the shipped card THEN it states the test accuracies, the confusion matrix and the training time
    card = json.loads((WEIGHTS_DIR / "cnn.json").read_text())
    m = card["metrics"]
    assert m["test_default"]["n"] == 1000 and m["test_default"]["accuracy"] >= 0.95
    assert m["test_strongest"]["accuracy"] >= 0.90
    assert m["test_gray"]["n"] == 1000
    assert np.array(m["test_default"]["confusion_true_by_pred"]).sum() == 1000
    assert card["timing_s"]["total_from_scratch"] > 0
    assert card["classes"] == [1, 2, 3, 4, 5] and card["mass_kg"] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
