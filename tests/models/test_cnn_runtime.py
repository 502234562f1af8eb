"""The CNN without PyTorch (``models.cnn_runtime``, ``companion.perception.predictor.Classifier``)."""

from __future__ import annotations

import io
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from models.checkpoint import CheckpointError, load_checkpoint, load_checkpoint_arrays
from models.cnn_runtime import CnnRuntime, read_tensor_file

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def predictor(shipped_predictor):
    return shipped_predictor


def test_the_checkpoint_reads_the_same_tensors_without_torch():
    # GIVEN the shipped CNN checkpoint WHEN read by NumPy and by PyTorch
    arrays, card = load_checkpoint_arrays(None, "cnn")
    tensors, card_t = load_checkpoint(None, "cnn")
    # THEN the same names, shapes, dtypes and values, bit for bit
    assert card == card_t and set(arrays) == set(tensors)
    for name, t in tensors.items():
        np.testing.assert_array_equal(arrays[name], t.numpy(), err_msg=name)
        assert arrays[name].dtype == t.numpy().dtype


def test_probabilities_agree_with_torch_on_rendered_and_decoded_photos(predictor):
    # GIVEN photos of every class (rendered with nuisance) and the demo's PNG decoded by OpenCV
    import cv2

    from companion.perception.predictor import Classifier
    from models.training.boxes import render_box

    frames = [render_box(k, seed=s) for k in range(1, 6) for s in range(6)]
    frames.append(cv2.imread(str(REPO / "docs" / "demo" / "box.png"), cv2.IMREAD_UNCHANGED))
    classifier = Classifier.load()
    # WHEN each is classified with and without PyTorch
    for i, frame in enumerate(frames):
        ours = classifier.classify([frame])
        theirs = predictor.predict_frames([frame])
        # THEN the class and fallback are the same and the probabilities agree to 1e-5
        assert (ours.class_k, ours.fallback, ours.mass_kg) == (theirs.class_k, theirs.fallback, theirs.mass_kg), i
        np.testing.assert_allclose(ours.probabilities, theirs.probabilities, atol=1e-5, rtol=0)
    # AND several frames are voted over as the predictor does
    ours, theirs = classifier.classify(frames[:3]), predictor.predict_frames(frames[:3])
    assert ours.class_k == theirs.class_k and ours.confidence == pytest.approx(theirs.confidence, abs=1e-5)


@pytest.mark.parametrize("config", [{"conv_channels": 12, "pool_px": 4, "conv2_channels": 20, "pool2_px": 2},
                                    {"conv_channels": 6, "pool_px": 2, "conv2_channels": 10, "conv2_kernel_px": 5,
                                     "pool2_px": 4},
                                    {"conv_channels": 8, "pool_px": 4, "conv2_channels": 8, "pool2_px": 2,
                                     "input_px": 96}])
@pytest.mark.parametrize("flips", [False, True])
def test_a_two_block_network_agrees_with_torch_on_rendered_photos(config, flips):
    # GIVEN a network with a second convolution block (seeded weights) and photos of every class,
    # rendered at the strongest nuisance with a label, JPEG-decoded and preprocessed
    import cv2
    import torch

    from models.cnn import BoxCnn, CnnConfig, preprocess
    from models.image import average_views, flip_views
    from models.training.boxes import parcel_label, render_box

    torch.manual_seed(5)
    model = BoxCnn(CnnConfig(**config)).eval()
    photos = []
    for k in range(1, 6):
        _, label, _ = parcel_label(17, k, k, label_fraction=1.0)
        img = render_box(k, seed=40 + k, nuisance="strongest", label=label, size_px=(320, 240))
        photos.append(preprocess(cv2.imdecode(cv2.imencode(".jpg", img)[1], cv2.IMREAD_UNCHANGED),
                                 input_px=config.get("input_px", 64)))
    x = np.stack(photos)
    state = {name: t.numpy() for name, t in model.state_dict().items()}
    # WHEN classified by the NumPy runtime and by PyTorch
    ours = CnnRuntime(state, config, flip_average=flips).probabilities(x)
    with torch.inference_mode():
        views = flip_views(x) if flips else x
        theirs = torch.softmax(model(torch.from_numpy(views)), dim=1).numpy()
    theirs = average_views(theirs, len(x)) if flips else theirs
    # THEN the probabilities agree to float32 rounding
    np.testing.assert_allclose(ours, theirs, atol=1e-5, rtol=0)
    assert ours.shape == (5, 5) and np.allclose(ours.sum(axis=1), 1.0, atol=1e-5)


def test_a_card_naming_a_second_block_needs_its_tensors():
    # GIVEN a one-block network's tensors
    from models.cnn import BoxCnn, CnnConfig

    state = {name: t.numpy() for name, t in BoxCnn(CnnConfig(pool_px=4)).state_dict().items()}
    # WHEN the card says there is a second block THEN the runtime refuses the checkpoint
    with pytest.raises(ValueError, match="incomplete"):
        CnnRuntime(state, {"pool_px": 4, "conv2_channels": 16})
    # AND tensors of a second block that do not fit the card are refused too
    two = BoxCnn(CnnConfig(pool_px=4, conv2_channels=16)).state_dict()
    state2 = {name: t.numpy() for name, t in two.items()}
    with pytest.raises(ValueError, match="do not fit"):
        CnnRuntime(state2, {"pool_px": 4, "conv2_channels": 16, "conv2_kernel_px": 5})
    with pytest.raises(ValueError, match="do not fit"):
        CnnRuntime(state2, {"pool_px": 4, "conv2_channels": 16, "pool2_px": 4})


def test_classifying_never_imports_torch():
    code = ("import sys; from companion.perception.predictor import Classifier; "
            "from models.training.boxes import render_box; "
            "c = Classifier.load().classify([render_box(4, seed=2)]); "
            "print(c.class_k, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    k, loaded = out.stdout.split()
    assert 1 <= int(k) <= 5 and loaded == "False"


def _zip(records: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in records.items():
            z.writestr(name, data)
    return buf.getvalue()


class _Evil:
    def __reduce__(self):
        return (print, ("ran code from a checkpoint",))


@pytest.mark.parametrize(("content", "match"), [
    (b"not a zip at all", "not a tensor checkpoint"),
    (_zip({"cnn/version": b"3"}), "no single data.pkl"),
    (_zip({"cnn/data.pkl": pickle.dumps(_Evil())}), "not part of a tensor checkpoint"),
    (_zip({"cnn/data.pkl": pickle.dumps({"w": 1.0})}), "not a dict of tensors"),
])
def test_files_that_are_not_tensor_checkpoints_are_refused(tmp_path, capsys, content, match):
    path = tmp_path / "bad.pt"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=match):
        read_tensor_file(path)
    assert "ran code" not in capsys.readouterr().out


def test_a_replaced_checkpoint_is_refused_before_it_is_read(tmp_path):
    # GIVEN a copy of the shipped weights whose cnn.pt was replaced
    import shutil

    shutil.copytree(REPO / "models" / "weights", tmp_path / "w")
    (tmp_path / "w" / "cnn.pt").write_bytes(b"PK\x05\x06" + bytes(18))
    # THEN the NumPy reader refuses it on the card's hash, as the PyTorch one does
    with pytest.raises(CheckpointError, match="corrupt or was replaced"):
        load_checkpoint_arrays(tmp_path / "w", "cnn")


def test_tensors_that_do_not_fit_the_architecture_are_refused():
    arrays, card = load_checkpoint_arrays(None, "cnn")
    with pytest.raises(ValueError, match="do not fit"):
        CnnRuntime({**arrays, "fc.weight": arrays["fc.weight"][:, :-1]}, card["config"])
    with pytest.raises(ValueError, match="incomplete"):
        CnnRuntime({k: v for k, v in arrays.items() if k != "conv.bias"}, card["config"])
    with pytest.raises(ValueError, match="inputs must be"):
        CnnRuntime(arrays, card["config"]).probabilities(np.zeros((1, 3, 32, 32)))


def test_flip_average_is_the_mean_over_the_four_views_and_agrees_with_torch(tmp_path):
    # GIVEN a copy of the shipped weights whose card asks for the flip average
    import json
    import shutil

    from companion.perception.predictor import Classifier, Predictor
    from models.image import FLIP_VIEWS, preprocess
    from models.training.boxes import render_box

    shutil.copytree(REPO / "models" / "weights", tmp_path / "w")
    card_path = tmp_path / "w" / "cnn.json"
    card = json.loads(card_path.read_text())
    card["inference"] = {"flip_average": True, "views": list(FLIP_VIEWS)}
    card_path.write_text(json.dumps(card))
    frames = [render_box(k, seed=40 + k, nuisance="strongest") for k in range(1, 6)]
    x = np.stack([preprocess(f) for f in frames])
    arrays, _ = load_checkpoint_arrays(None, "cnn")
    plain = CnnRuntime(arrays, card["config"])
    # WHEN classified with the flip average THEN each photo's probabilities are the mean of its
    # four views' (mirrored left-right, top-bottom, both), each a distribution
    averaged = CnnRuntime(arrays, card["config"], flip_average=True).probabilities(x)
    views = [x, x[:, :, :, ::-1], x[:, :, ::-1, :], x[:, :, ::-1, ::-1]]
    want = np.mean([plain.probabilities(np.ascontiguousarray(v)) for v in views], axis=0)
    np.testing.assert_allclose(averaged, want, atol=1e-6, rtol=0)
    np.testing.assert_allclose(averaged.sum(axis=1), 1.0, atol=1e-5)
    # AND the card's flag reaches both loaders: NumPy and PyTorch agree on it
    ours = Classifier.load(tmp_path / "w").classify(frames[:1])
    theirs = Predictor.load(tmp_path / "w").predict_frames(frames[:1])
    np.testing.assert_allclose(ours.probabilities, averaged[0], atol=1e-5, rtol=0)
    np.testing.assert_allclose(theirs.probabilities, averaged[0], atol=1e-5, rtol=0)
    # AND a malformed inference entry is a bad card
    card["inference"] = {"flip_average": "yes"}
    card_path.write_text(json.dumps(card))
    with pytest.raises(CheckpointError, match="invalid architecture"):
        Classifier.load(tmp_path / "w")
