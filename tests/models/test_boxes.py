"""The box photo renderer: determinism, class looks, nuisance levels, files written to disk."""

from __future__ import annotations

import csv
from collections import Counter

import cv2
import numpy as np
import pytest

from models.training.boxes import (CLASSES, class_mass_kg, dataset_classes, image_seed, nuisance_strength, render_box,
                          write_dataset)


@pytest.mark.parametrize("class_k", CLASSES)
def test_render_is_deterministic_per_seed(class_k: int) -> None:
    # GIVEN a class and a seed
    # WHEN the same photo is rendered twice, and once with another seed
    a = render_box(class_k, 123)
    b = render_box(class_k, 123)
    c = render_box(class_k, 124)
    # THEN the same seed gives the same pixels, another seed a different scene
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert np.mean(np.abs(a.astype(int) - c.astype(int))) > 5.0


def test_render_size_and_nuisance_levels() -> None:
    # GIVEN one scene rendered at every nuisance level and another size
    imgs = {s: render_box(3, 9, nuisance=s) for s in ("none", "default", "strongest")}
    big = render_box(3, 9, size_px=(640, 480))
    # THEN the size is honoured and stronger nuisance changes the picture more
    assert big.shape == (480, 640, 3)
    d_def = np.mean(np.abs(imgs["none"].astype(int) - imgs["default"].astype(int)))
    assert d_def > 1.0
    assert not np.array_equal(imgs["default"], imgs["strongest"])


def test_lightest_class_is_brighter_than_heaviest() -> None:
    # GIVEN 12 nuisance-free photos each of class 1 (white mailer) and class 5 (dark heavy-duty kraft)
    def centre_luminance(k: int) -> float:
        # the camera aims at the box's top centre when there is no nuisance
        return float(np.mean([render_box(k, 500 + s, nuisance="none")[108:132, 148:172].mean() for s in range(12)]))

    # THEN the cardboard grade shows: class 1 is clearly brighter at the centre
    assert centre_luminance(1) > centre_luminance(5) + 30


@pytest.mark.parametrize("bad", [0, 6, -1])
def test_render_rejects_unknown_class(bad: int) -> None:
    # GIVEN a class outside 1..5 THEN a clear error
    with pytest.raises(ValueError, match="class_k must be one of"):
        render_box(bad, 0)


@pytest.mark.parametrize("value, expected", [("none", 0.0), ("default", 0.5), ("strongest", 1.0), ("0.3", 0.3),
                                             (0.7, 0.7)])
def test_nuisance_names(value, expected) -> None:
    assert nuisance_strength(value) == pytest.approx(expected)


@pytest.mark.parametrize("bad", ["loud", 1.5, -0.1, "nan"])
def test_nuisance_rejects_bad_values(bad) -> None:
    with pytest.raises(ValueError, match="nuisance must be"):
        nuisance_strength(bad)


def test_classes_balanced_and_seeds_distinct() -> None:
    # GIVEN a 1000-image set THEN every class appears 200 times and image seeds do not repeat
    labels = dataset_classes(1000, 5)
    assert Counter(labels.tolist()) == {k: 200 for k in CLASSES}
    assert len({image_seed(5, i) for i in range(1000)}) == 1000
    assert not np.array_equal(dataset_classes(50, 5), dataset_classes(50, 6))


@pytest.mark.parametrize("fmt", ["jpg", "png"])
def test_write_dataset_files_decode(tmp_path, fmt: str) -> None:
    # GIVEN a small set written to disk
    csv_path = write_dataset(tmp_path / "set", 10, seed=3, fmt=fmt)
    # THEN labels.csv lists every file with its class and mass, and OpenCV decodes each file
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r.keys() for r in rows][0] == {"file", "class", "mass_kg", "true_mass_kg", "label", "declared_mass_kg",
                                           "mislabelled"}
    assert len(rows) == 10
    for r in rows:
        k = int(r["class"])
        assert float(r["mass_kg"]) == pytest.approx(class_mass_kg(k))
        assert abs(float(r["true_mass_kg"]) - class_mass_kg(k)) <= 0.045 + 1e-9
        assert r["label"] in ("present", "absent") and (r["declared_mass_kg"] == "") == (r["label"] == "absent")
        img = cv2.imread(str(tmp_path / "set" / r["file"]), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (240, 320, 3)
        assert r["file"].endswith(fmt)


@pytest.mark.parametrize("h, w, sigma", [(240, 320, 6.0), (48, 64, 1.2), (480, 640, 12.0), (61, 97, 6.0)])
def test_shadow_blur_on_its_band_is_the_full_images_blur(h: int, w: int, sigma: float) -> None:
    from models.training.boxes import _blur_shadow

    # GIVEN shadow masks drawn as random convex polygons, some touching the image's borders (seed 5)
    rng = np.random.default_rng(5)
    for _ in range(40):
        mask = np.zeros((h, w), np.float32)
        pts = rng.uniform([-0.2 * w, -0.2 * h], [1.2 * w, 1.2 * h], (int(rng.integers(3, 7)), 2)).astype(np.float32)
        cv2.fillConvexPoly(mask, np.round(cv2.convexHull(pts)[:, 0]).astype(np.int32), 1.0)
        # WHEN blurred on the band of rows the shadow reaches
        band, row0 = _blur_shadow(mask, sigma)
        # THEN the band is the full blur's rows, bit for bit, and every other row is zero
        full = cv2.GaussianBlur(mask, (0, 0), sigma)
        np.testing.assert_array_equal(band, full[row0:row0 + band.shape[0]])
        rest = np.delete(full, np.arange(row0, row0 + band.shape[0]), axis=0)
        assert not rest.any()


@pytest.mark.parametrize("h, w", [(240, 320), (48, 64), (61, 97), (32, 4096)])
def test_wood_grain_from_its_read_columns_is_the_full_fields_resize(h: int, w: int) -> None:
    from models.training.boxes import _grain_columns, _smooth_noise

    # GIVEN the same grain noise drawn twice (seed 11), in full and only at the columns a 6:1 resize reads
    full = _smooth_noise(np.random.default_rng(11), h, 6 * w, (40, 6, 2), (0.5, 0.4, 0.3))
    part = _smooth_noise(np.random.default_rng(11), h, 6 * w, (40, 6, 2), (0.5, 0.4, 0.3), columns=_grain_columns(w))
    # WHEN both are resized to width w THEN they are the same, bit for bit
    np.testing.assert_array_equal(cv2.resize(part, (w, h)), cv2.resize(full, (w, h)))


def test_a_photo_without_a_label_is_the_photo_rendered_before_labels() -> None:
    # GIVEN a scene rendered without the label keyword and with label=None THEN the same pixels
    # (the label draws from its own random stream: the unlabelled photos did not change)
    from models.training.box_label import BoxLabel

    for k in (1, 5):
        plain = render_box(k, 321, nuisance="strongest")
        assert np.array_equal(plain, render_box(k, 321, nuisance="strongest", label=None))
        # AND a labelled one differs only where the label is: in the box's top face
        labelled = render_box(k, 321, nuisance="none", label=BoxLabel(5, 0.1 * k))
        diff = np.any(labelled != render_box(k, 321, nuisance="none"), axis=2)
        assert 0.005 < diff.mean() < 0.25


def test_label_and_mislabel_fractions(tmp_path) -> None:
    # GIVEN 200 boxes, 0.8 labelled, 0.25 of the labels wrong (set seed 8)
    csv_path = write_dataset(tmp_path / "set", 200, seed=8, label_fraction=0.8, mislabel_fraction=0.25,
                             size_px=(64, 48))
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    labelled = [r for r in rows if r["label"] == "present"]
    wrong = [r for r in labelled if r["mislabelled"] == "1"]
    # THEN about those fractions (binomial, 4 sigma), right labels declare the true mass to the gram and
    # wrong ones another class's
    assert abs(len(labelled) - 160) <= 4 * (200 * 0.8 * 0.2) ** 0.5
    assert abs(len(wrong) - 40) <= 4 * (160 * 0.25 * 0.75) ** 0.5
    for r in labelled:
        off = float(r["declared_mass_kg"]) - float(r["true_mass_kg"])
        assert (abs(off) >= 0.0995) if r["mislabelled"] == "1" else abs(off) < 1e-9
    with pytest.raises(ValueError, match="mislabel_fraction"):
        write_dataset(tmp_path / "bad", 2, seed=0, mislabel_fraction=1.5)


def test_switching_a_nuisance_component_off_keeps_the_rest_of_the_photo() -> None:
    # GIVEN a labelled box at the strongest nuisance (scene seed 4321)
    from models.training.boxes import NUISANCE_COMPONENTS
    from models.training.box_label import BoxLabel

    label = BoxLabel(12, 0.3)
    full = render_box(3, 4321, nuisance="strongest", label=label)
    # WHEN nothing is switched off THEN it is the same photo, bit for bit
    assert np.array_equal(full, render_box(3, 4321, nuisance="strongest", label=label, nuisance_off=frozenset()))
    # WHEN the noise alone is off THEN the photo is the same up to the noise (same scene: same random draws)
    quiet = render_box(3, 4321, nuisance="strongest", label=label, nuisance_off=frozenset({"noise"}))
    assert not np.array_equal(full, quiet)
    assert np.abs(full.astype(float) - quiet.astype(float)).mean() < 20.0
    # WHEN everything is off THEN the photo differs from the full one, and an unknown name is refused
    bare = render_box(3, 4321, nuisance="strongest", label=label, nuisance_off=frozenset(NUISANCE_COMPONENTS))
    assert not np.array_equal(full, bare)
    with pytest.raises(ValueError, match="nuisance_off"):
        render_box(3, 4321, nuisance_off=frozenset({"fog"}))
