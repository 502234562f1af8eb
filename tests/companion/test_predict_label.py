"""``companion predict`` reading the parcel label first, the CNN always, as a real process on real files."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from companion.perception.weight import WeightReader
from models.image import ImageError
from models.training.box_label import BoxLabel
from models.training.boxes import render_box

#: Runs ``companion predict`` in this process and reports, last on stderr, whether PyTorch was imported.
_NO_TORCH = ("import runpy, sys\n"
             "sys.argv = ['companion'] + sys.argv[1:]\n"
             "try:\n"
             "    runpy.run_module('companion.cli', run_name='__main__')\n"
             "except SystemExit as exc:\n"
             "    code = exc.code\n"
             "print('torch imported:', 'torch' in sys.modules, file=sys.stderr)\n"
             "sys.exit(code)\n")


def _predict(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _NO_TORCH, "predict", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    d = tmp_path_factory.mktemp("labelled")
    shots = {"a_label.jpg": render_box(5, 96_000, nuisance="none", label=BoxLabel(4321, 0.512)),
             "b_plain.jpg": render_box(5, 96_001, nuisance="none"),
             "c_mislabel.jpg": render_box(5, 96_002, nuisance="none", label=BoxLabel(77, 0.11))}
    for name, img in shots.items():
        assert cv2.imwrite(str(d / name), img)
    return d


def test_label_first_cnn_always_and_no_pytorch(photos) -> None:
    # GIVEN a labelled, an unlabelled and a mislabelled class-5 box (files) WHEN predicted with --json
    proc = _predict("--image", str(photos), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {r["file"].rsplit("/", 1)[-1]: r for r in map(json.loads, proc.stdout.splitlines())}
    # THEN the labelled box flies its declared mass, read off the label
    lab = rows["a_label.jpg"]
    assert (lab["weight_source"], lab["mass_kg"], lab["label_text"]) == ("label", 0.512, "P0004321/W0512")
    assert lab["declared_mass_kg"] == 0.512 and lab["parcel_id"] == 4321 and not lab["label_conflict"]
    # AND the unlabelled one its CNN class's mass
    plain = rows["b_plain.jpg"]
    assert (plain["weight_source"], plain["label_text"], plain["mass_kg"]) == ("cnn", None, plain["cnn_mass_kg"])
    # AND the CNN's class and confidence are reported for every photo
    for r in rows.values():
        assert r["class"] == 5 and 0.0 <= r["confidence"] <= 1.0 and len(r["probabilities"]) == 5
    # AND a label four classes from the CNN is flagged, and flown only if the CNN is unsure
    mis = rows["c_mislabel.jpg"]
    assert mis["label_conflict"] and mis["declared_mass_kg"] == 0.11
    assert mis["weight_source"] == ("fallback" if mis["confidence"] >= 0.9 else "label")
    assert mis["fallback"] == (mis["weight_source"] == "fallback")
    # AND PyTorch was never imported
    assert proc.stderr.strip().splitlines()[-1] == "torch imported: False"


def test_table_shows_source_and_label(photos) -> None:
    proc = _predict("--image", str(photos / "a_label.jpg"))
    assert proc.returncode == 0, proc.stderr
    head, _, row = proc.stdout.splitlines()[:3]
    assert head.split()[:4] == ["file", "class", "mass_kg", "source"]
    assert row.split()[1:4] == ["5", "0.512", "label"] and "P0004321/W0512" in row


def test_truncated_labelled_file_is_an_error_line_or_a_safe_prediction(tmp_path) -> None:
    # GIVEN a labelled photo whose JPEG file lost its second half
    full = tmp_path / "full.jpg"
    assert cv2.imwrite(str(full), render_box(5, 96_003, nuisance="none", label=BoxLabel(9, 0.48)))
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    # WHEN predicted
    proc = _predict("--image", str(cut), "--json")
    # THEN no traceback: either one error line, or a prediction whose label, if read, is the printed one
    assert "Traceback" not in proc.stderr
    if proc.returncode == 0:
        r = json.loads(proc.stdout)
        assert r["label_text"] in (None, "P0000009/W0480")
    else:
        assert any(line.startswith("error: ") for line in proc.stderr.splitlines())


def test_tiny_labelled_photo_falls_back_to_the_cnn(tmp_path) -> None:
    # GIVEN a labelled box in a 40 x 30 photo (modules under a pixel), written and decoded
    img = cv2.resize(render_box(5, 96_004, nuisance="none", label=BoxLabel(3, 0.5)), (40, 30),
                     interpolation=cv2.INTER_AREA)
    path = tmp_path / "tiny.png"
    assert cv2.imwrite(str(path), img)
    proc = _predict("--image", str(path), "--json")
    # THEN the label is not read and the weight comes from the CNN (or the fallback), not from a guess
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    assert r["label_text"] is None and r["weight_source"] in ("cnn", "fallback")


def test_reader_takes_the_label_from_any_frame_and_votes_the_cnn_over_all() -> None:
    # GIVEN two frames of one labelled box, the first blurred past reading
    reader = WeightReader.load()
    sharp = render_box(5, 96_005, nuisance="none", label=BoxLabel(11, 0.47))
    frames = [cv2.GaussianBlur(sharp, (0, 0), 3.0), sharp]
    # WHEN predicted THEN the label comes from the second frame and the CNN voted over both
    res = reader.predict_frames(frames, source="burst")
    assert res.label is not None and res.label.declared_mass_kg == 0.47 and res.frames == 2
    assert res.decision.weight_source == "label" and res.mass_kg == 0.47
    # AND d_out is the disturbance of the mass flown (0.47 kg: -4.61 N at full load, z up)
    assert float(res.d_out_n.min()) == pytest.approx(-0.47 * 9.81, rel=1e-6)
    assert res.d_p_n is None


def test_reader_refuses_no_frames_and_non_images() -> None:
    reader = WeightReader.load()
    with pytest.raises(ImageError, match="no frames"):
        reader.predict_frames([], source="cam")
    with pytest.raises(ImageError, match="unsupported"):
        reader.predict_frames([np.zeros((40, 40, 2), np.uint8)])


def test_pull_check_of_a_prediction_catches_a_wrong_label() -> None:
    # GIVEN a class-5 box (0.47 kg) photographed with a true label and with one declaring 0.21 kg
    reader = WeightReader.load()
    true = reader.predict_frames([render_box(5, 96_006, nuisance="none", label=BoxLabel(12, 0.47))])
    wrong = reader.predict_frames([render_box(5, 96_006, nuisance="none", label=BoxLabel(12, 0.21))])
    plain = reader.predict_frames([render_box(5, 96_006, nuisance="none")])
    assert true.label is not None and wrong.label is not None
    # WHEN the pull measures the box's weight 0.03 kg heavy
    load_n = (0.47 + 0.03) * 9.81
    # THEN the true label passes, the wrong one is caught, and an unlabelled box has nothing to check
    assert true.check_pull(load_n).consistent
    check = wrong.check_pull(load_n)
    assert not check.consistent and check.error_kg == pytest.approx(0.29)
    assert plain.check_pull(load_n) is None
    with pytest.raises(ValueError, match="measured_load_n"):
        true.check_pull(float("nan"))



def test_the_cnn_trained_on_labelled_photos_loads_and_names_labelled_boxes() -> None:
    # GIVEN the alternative checkpoint (models/weights_labelled) and labelled boxes of every class
    from pathlib import Path

    reader = WeightReader.load(Path(__file__).resolve().parents[2] / "models" / "weights_labelled")
    for k in (1, 2, 3, 4, 5):
        img = render_box(k, 96_010 + k, nuisance="none", label=BoxLabel(8, 0.1 * k))
        # WHEN predicted THEN the checkpoint verified and the CNN names the class under the label
        res = reader.predict_frames([img])
        assert res.cnn.class_k == k, (k, res.cnn)
