"""The parcel label: payload, reading real image files, damaged/unreadable/tiny/truncated labels,
the rule of what is flown, and the pull's label check."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.perception.label import (LabelCheckParams, LabelReaderConfig, LabelReading, WeightDecisionParams,
                                        decide_weight, format_payload, label_bound_check, label_consistent, parse_payload,
                                        read_label)
from models.training.box_label import BoxLabel, qr_modules
from models.training.boxes import render_box

LABEL = BoxLabel(4321, 0.512)


def _round_trip(path: Path, img: np.ndarray) -> np.ndarray:
    """Write ``img`` as a real file and decode it back with OpenCV."""
    assert cv2.imwrite(str(path), img)
    out = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert out is not None
    return out


def _code_image(payload: str, module_px: int = 8) -> np.ndarray:
    """The label's QR code alone, as printed: ``module_px`` pixels per module, gray uint8."""
    code = qr_modules(payload)
    return cv2.resize(code, (code.shape[1] * module_px, code.shape[0] * module_px), interpolation=cv2.INTER_NEAREST)


# ----------------------------------------------------------------------------- payload
def test_payload_round_trip_and_fits_the_smallest_qr_code() -> None:
    # GIVEN a parcel id and a declared mass WHEN formatted and parsed back THEN the same, to the gram
    text = format_payload(12345, 0.4504)
    assert text == "P0012345/W0450"
    assert parse_payload(text) == (12345, 0.45)
    # AND the code is version 1 (21 modules) plus its 4-module quiet zones
    assert qr_modules(text).shape == (29, 29)


@pytest.mark.parametrize("text", ["", "hello", "P123/W", "P123/W0", "p123/w450", "P123456789/W450", "P1/W123456",
                                  "P12/W450 extra"])
def test_texts_that_are_not_labels_parse_to_none(text: str) -> None:
    assert parse_payload(text) is None


@pytest.mark.parametrize("pid, mass, match", [(-1, 0.3, "parcel_id"), (10**8, 0.3, "parcel_id"),
                                              (1, 0.0, "declared_mass_kg"), (1, float("nan"), "declared_mass_kg"),
                                              (1, 100.0, "declared_mass_kg")])
def test_format_refuses_what_a_label_cannot_carry(pid, mass, match) -> None:
    with pytest.raises(ValueError, match=match):
        format_payload(pid, mass)


# ----------------------------------------------------------------------------- reading real files
@pytest.mark.parametrize("fmt", ["png", "jpg"])
def test_label_is_read_from_a_rendered_photo_file(tmp_path, fmt: str) -> None:
    # GIVEN a labelled class-5 box photographed without nuisance, written as a real file
    img = _round_trip(tmp_path / f"box.{fmt}", render_box(5, 96_000, nuisance="none", label=LABEL))
    # WHEN its label is read THEN the payload, the id and the declared mass are exact
    r = read_label(img)
    assert r is not None
    assert (r.text, r.parcel_id, r.declared_mass_kg) == ("P0004321/W0512", 4321, 0.512)


def test_label_is_read_from_gray_bgra_and_16_bit_images(tmp_path) -> None:
    # GIVEN the same photo as gray, BGRA and 16-bit PNG files
    bgr = render_box(5, 96_001, nuisance="none", label=LABEL)
    gray = _round_trip(tmp_path / "g.png", cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    bgra = _round_trip(tmp_path / "a.png", cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA))
    deep = _round_trip(tmp_path / "d.png", bgr.astype(np.uint16) * 257)
    # THEN every one reads
    assert gray.ndim == 2 and bgra.shape[2] == 4 and deep.dtype == np.uint16
    for img in (gray, bgra, deep):
        r = read_label(img)
        assert r is not None and r.declared_mass_kg == 0.512


def test_photo_without_a_label_reads_nothing(tmp_path) -> None:
    # GIVEN photos of unlabelled boxes (barcode stickers and tape, no QR label)
    for k in (1, 3, 5):
        img = _round_trip(tmp_path / f"{k}.jpg", render_box(k, 96_100 + k, nuisance="default"))
        # THEN no reading: nothing is guessed
        assert read_label(img) is None


def test_blurred_label_is_unreadable_not_misread(tmp_path) -> None:
    # GIVEN a labelled photo blurred far beyond the code's 2-3 pixel modules
    img = cv2.GaussianBlur(render_box(5, 96_002, nuisance="none", label=LABEL), (0, 0), 3.0)
    # THEN the reader returns None (the caller falls back to the CNN), never another weight
    assert read_label(_round_trip(tmp_path / "blur.jpg", img)) is None


def test_deblurring_reads_blurred_labels_the_other_tries_miss_and_misreads_none(tmp_path) -> None:
    # GIVEN ten labelled photos under a Gaussian blur of 1.5 pixels (the strongest nuisance's blur is
    # 0.3-2.2 pixels), as real JPEG files
    photos = [_round_trip(tmp_path / f"b{seed}.jpg",
                          cv2.GaussianBlur(render_box(3, seed, nuisance="none", label=LABEL), (0, 0), 1.5))
              for seed in range(96_010, 96_020)]
    # WHEN read with and without the Wiener tries
    plain = [read_label(img, LabelReaderConfig(deblur=())) for img in photos]
    deblurred = [read_label(img) for img in photos]
    # THEN the deblurring reader reads more of them, every reading is the printed payload, and it
    # reads every label the plain reader read
    assert sum(r is not None for r in deblurred) > sum(r is not None for r in plain)
    assert all(r is None or r.text == LABEL.payload for r in plain + deblurred)
    assert all(d is not None for p, d in zip(plain, deblurred) if p is not None)
    assert any(r is not None and r.attempt == "crop+wiener" for r in deblurred)


@pytest.mark.parametrize("entry", [(0.1, 0.1, 3.0), (1.0, 0.0, 3.0), (1.0, 0.1, 8.0), (1.0, 0.1)])
def test_bad_deblur_settings_are_refused(entry) -> None:
    with pytest.raises(ValueError, match="deblur"):
        LabelReaderConfig(deblur=(entry,))


def test_damage_within_the_error_correction_still_reads_and_beyond_it_does_not(tmp_path) -> None:
    # GIVEN the printed code (8 px per module) with a scuff over a few modules of its data area
    code = _code_image(LABEL.payload)
    scuffed = code.copy()
    cv2.rectangle(scuffed, (8 * 13, 8 * 13), (8 * 16 - 1, 8 * 16 - 1), 0, -1)  # 3 x 3 modules gone dark
    # AND one with a third of it torn away
    torn = code.copy()
    torn[8 * 14:, 8 * 4:8 * 25] = 255
    # THEN the scuffed label reads exactly (Reed-Solomon level Q) and the torn one reads nothing
    r = read_label(_round_trip(tmp_path / "scuffed.png", scuffed))
    assert r is not None and r.text == LABEL.payload
    assert read_label(_round_trip(tmp_path / "torn.png", torn)) is None


def test_a_qr_code_that_is_not_a_label_is_ignored(tmp_path) -> None:
    # GIVEN a QR code holding a web address, not a label payload
    enc = cv2.QRCodeEncoder_create()
    other = cv2.resize(cv2.copyMakeBorder(enc.encode("HTTPS://EXAMPLE.COM/X"), 4, 4, 4, 4, cv2.BORDER_CONSTANT,
                                          value=255), None, fx=8, fy=8, interpolation=cv2.INTER_NEAREST)
    # THEN it decodes as a QR code but is not taken for a label
    assert cv2.QRCodeDetector().detectAndDecode(other)[0] == "HTTPS://EXAMPLE.COM/X"
    assert read_label(_round_trip(tmp_path / "url.png", other)) is None


def test_label_on_a_truncated_file(tmp_path) -> None:
    # GIVEN a labelled photo whose JPEG file lost its second half (an interrupted transfer)
    full = tmp_path / "full.jpg"
    assert cv2.imwrite(str(full), render_box(5, 96_003, nuisance="none", label=LABEL))
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    # WHEN OpenCV decodes what is left (it fills the missing rows)
    img = cv2.imread(str(cut), cv2.IMREAD_UNCHANGED)
    # THEN the reader either reads the exact label or nothing, and does not fail
    if img is not None:
        r = read_label(img)
        assert r is None or r.text == LABEL.payload


@pytest.mark.parametrize("size", [(64, 48), (40, 30), (16, 12)])
def test_label_on_a_tiny_photo_reads_nothing_and_does_not_fail(tmp_path, size) -> None:
    # GIVEN a labelled box rendered as a thumbnail (or an 8-pixel-wide photo), written and decoded
    w, h = size
    img = render_box(5, 96_004, nuisance="none", label=LABEL, size_px=(max(32, w), max(32, h)))
    img = _round_trip(tmp_path / "tiny.png", cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA))
    # THEN its modules are under a pixel: no reading, no exception
    assert read_label(img) is None
    assert read_label(np.zeros((5, 5), np.uint8)) is None


@pytest.mark.parametrize("decoder", ["zxing", "opencv", "auto"])
def test_each_decoder_reads_the_label_from_a_real_file_and_misreads_nothing(tmp_path, decoder: str) -> None:
    # GIVEN a labelled photo (a real JPEG file) and an unlabelled one
    img = _round_trip(tmp_path / "box.jpg", render_box(3, 96_001, nuisance="none", label=LABEL))
    bare = _round_trip(tmp_path / "bare.jpg", render_box(3, 96_001, nuisance="none"))
    config = LabelReaderConfig(decoder=decoder)
    # WHEN read with either QR decoder THEN the printed payload, and nothing off the bare box
    r = read_label(img, config)
    assert r is not None and r.text == LABEL.payload and r.attempt in ("crop", "photo", "crop+sharpen", "crop+wiener")
    assert read_label(bare, config) is None


def test_an_unknown_decoder_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="decoder must be one of auto, zxing, opencv"):
        LabelReaderConfig(decoder="zbar")


def test_not_an_image_array_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unsupported image array"):
        read_label(np.zeros((3, 3, 3, 3), np.uint8))
    with pytest.raises(ValueError, match="unsupported number of channels"):
        read_label(np.zeros((40, 40, 2), np.uint8))


# ----------------------------------------------------------------------------- what is flown
def _reading(mass_kg: float) -> LabelReading:
    return LabelReading(text=format_payload(1, mass_kg), parcel_id=1, declared_mass_kg=mass_kg, attempt="crop")


@pytest.mark.parametrize("label_kg, cnn_kg, conf, cnn_fallback, source, mass, conflict", [
    (0.43, 0.4, 0.99, False, "label", 0.43, False),    # agrees: the declared mass itself
    (0.43, 0.5, 0.99, False, "label", 0.43, False),    # one class away: still the label
    (0.13, 0.5, 0.99, False, "fallback", 0.13, True),  # four classes from a confident CNN: neither
    (0.13, 0.5, 0.70, False, "label", 0.13, True),     # the CNN is unsure: the label, flagged
    (0.13, 0.5, 0.30, True, "label", 0.13, True),
    (None, 0.3, 0.99, False, "cnn", 0.3, False),       # no label: the CNN's class mass
    (None, 0.3, 0.40, True, "fallback", 0.3, False),   # no label, unsure CNN: conventional DOB
])
def test_the_documented_rule_of_what_is_flown(label_kg, cnn_kg, conf, cnn_fallback, source, mass, conflict) -> None:
    d = decide_weight(None if label_kg is None else _reading(label_kg), cnn_kg, conf, cnn_fallback)
    assert (d.weight_source, d.label_conflict) == (source, conflict)
    assert d.mass_kg == pytest.approx(mass)
    assert d.fallback == (source == "fallback")


def test_conflict_threshold_is_more_than_one_class() -> None:
    # GIVEN labels 0.1 kg (one class) and 0.102 kg from a confident CNN's 0.3 kg class
    params = WeightDecisionParams()
    assert not decide_weight(_reading(0.2), 0.3, 0.99, False, params).label_conflict
    assert decide_weight(_reading(0.198), 0.3, 0.99, False, params).label_conflict
    with pytest.raises(ValueError, match="conflict_confidence"):
        WeightDecisionParams(conflict_confidence=1.5)


# ----------------------------------------------------------------------------- the pull's check
G = 9.81


@pytest.mark.parametrize("declared, true_kg, error_kg, consistent", [
    (0.45, 0.45, 0.0, True),
    (0.45, 0.45, 0.04, True),     # measurement off by under half a class
    (0.45, 0.45, -0.04, True),
    (0.25, 0.45, 0.0, False),     # declared two classes light
    (0.45, 0.34, 0.0, False),     # declared more than a class heavy
    (0.45, 0.34, 0.01, False),
    (0.12, 0.12, 0.045, True),
])
def test_label_consistent_with_the_pulls_load(declared, true_kg, error_kg, consistent) -> None:
    check = label_consistent(declared, (true_kg + error_kg) * G)
    assert check.consistent is consistent
    assert check.measured_mass_kg == pytest.approx(true_kg + error_kg)
    assert check.error_kg == pytest.approx(true_kg + error_kg - declared)


def test_label_check_catches_labels_off_by_more_than_a_class_with_a_half_class_measurement() -> None:
    # GIVEN boxes of the five classes' masses labelled 0.1-0.4 kg off, and measurements within
    # +-0.049 kg of the truth (seed 7)
    rng = np.random.default_rng(7)
    n = 2000
    true_kg = rng.uniform(0.05, 0.45, n)
    declared = true_kg + rng.choice([-1, 1], n) * rng.uniform(0.1001, 0.4, n)
    keep = declared > 0.01
    true_kg, declared = true_kg[keep], declared[keep]
    measured_n = (true_kg + rng.uniform(-0.049, 0.049, true_kg.size)) * G
    # WHEN checked THEN every declared mass up to 0.5 kg that is more than a class off is caught
    light = declared <= 0.5
    assert light.sum() > 1000
    assert all(not label_consistent(d, m).consistent for d, m in zip(declared[light], measured_n[light]))
    # AND heavier declared masses (relative tolerance) are caught at least 95 % of the time
    heavy = [not label_consistent(d, m).consistent for d, m in zip(declared[~light], measured_n[~light])]
    assert np.mean(heavy) >= 0.95
    # AND a true label is never refused with such measurements
    assert all(label_consistent(t, m).consistent for t, m in zip(true_kg, measured_n))


@pytest.mark.parametrize("declared, load, match", [(0.0, 3.0, "declared_mass_kg"), (float("nan"), 3.0, "declared"),
                                                   (0.3, float("inf"), "measured_load_n")])
def test_label_check_refuses_bad_numbers(declared, load, match) -> None:
    with pytest.raises(ValueError, match=match):
        label_consistent(declared, load)
    with pytest.raises(ValueError, match="tolerance_fraction"):
        LabelCheckParams(tolerance_fraction=2.0)


@pytest.mark.parametrize("declared, bound_kg, bound, margin, refused", [
    (0.20, 0.31, "at_least", 0.0, True),     # the gripper already holds more than the label + 0.05
    (0.20, 0.24, "at_least", 0.0, False),    # within the tolerance: no verdict yet
    (0.20, 0.29, "at_least", 0.05, False),   # the early margin widens it (0.29 alone: refused)
    (0.20, 0.05, "at_least", 0.0, False),    # a small lower bound says nothing about a light label
    (0.45, 0.30, "at_most", 0.0, True),      # the box left its shelf at a pull under the label
    (0.45, 0.42, "at_most", 0.0, False),
    (0.45, 0.90, "at_most", 0.0, False),     # a large upper bound says nothing
    (0.60, 0.67, "at_least", 0.0, True),     # 10 % of 0.6 kg: 0.06 kg
    (0.60, 0.65, "at_least", 0.0, False),
])
def test_a_bound_on_the_mass_refuses_a_label_only_beyond_the_tolerance(declared, bound_kg, bound, margin,
                                                                       refused) -> None:
    check = label_bound_check(declared, bound_kg, bound, margin_kg=margin)
    if not refused:
        assert check is None
        return
    assert not check.consistent and check.bound == bound
    assert check.measured_mass_kg == pytest.approx(bound_kg)
    assert check.error_kg == pytest.approx(bound_kg - declared)
    assert check.tolerance_kg == pytest.approx(max(0.05, 0.1 * declared) + margin)


@pytest.mark.parametrize("args, match", [((0.0, 0.3, "at_least"), "declared_mass_kg"),
                                         ((0.3, float("nan"), "at_least"), "bound_kg"),
                                         ((0.3, 0.3, "equal"), "at_least or at_most")])
def test_a_bound_check_refuses_bad_numbers(args, match) -> None:
    with pytest.raises(ValueError, match=match):
        label_bound_check(*args)
    with pytest.raises(ValueError, match="margin_kg"):
        label_bound_check(0.3, 0.3, "at_least", margin_kg=-0.1)


def test_a_large_photo_is_read_without_enlarging_it_past_the_bound(tmp_path) -> None:
    # GIVEN a 4800 x 3600 photo of a labelled box (a rendered photo scaled up 15 times), from a
    # file, read as a whole photo (the path a photo takes when its label crop does not decode)
    import tracemalloc

    small = render_box(3, 7, nuisance="none", label=LABEL)
    img = _round_trip(tmp_path / "big.png", cv2.resize(small, None, fx=15, fy=15, interpolation=cv2.INTER_CUBIC))
    # WHEN its label is read
    tracemalloc.start()
    try:
        reading = read_label(img, LabelReaderConfig(max_candidates=0))
        _, peak_b = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # THEN the label is read, and the reading held no enlarged copy of the photo: the gray photo
    # is 17 MB, enlarged 3 times 156 MB
    assert reading is not None and reading.declared_mass_kg == pytest.approx(0.512)
    assert peak_b < 60e6


def test_max_enlarged_px_is_checked() -> None:
    with pytest.raises(ValueError, match="max_enlarged_px"):
        LabelReaderConfig(max_enlarged_px=10)
