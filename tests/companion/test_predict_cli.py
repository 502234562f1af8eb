"""``companion predict`` and ``companion boxes`` as real processes: output, exit codes, one-line errors."""

from __future__ import annotations

import csv
import json
from pathlib import Path
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from models.training.boxes import render_box
from models.checkpoint import WEIGHTS_DIR


def _cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def _assert_one_line_error(proc: subprocess.CompletedProcess, match: str) -> None:
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr
    assert any(line.startswith("error: ") and match in line for line in lines), proc.stderr


@pytest.fixture(scope="module")
def photo_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("photos")
    for k in (1, 3, 5):
        assert cv2.imwrite(str(d / f"class{k}.jpg"), render_box(k, 80_000 + k, nuisance="none"))
    return d


def test_json_lines_for_a_directory(photo_dir) -> None:
    # GIVEN a directory of three photos WHEN predicted with --json
    proc = _cli("predict", "--image", str(photo_dir), "--json")
    # THEN exit 0 and one JSON object per image with the documented fields and right classes
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["file"].rsplit("/", 1)[-1] for r in rows] == ["class1.jpg", "class3.jpg", "class5.jpg"]
    assert [r["class"] for r in rows] == [1, 3, 5]
    for r in rows:
        assert r["mass_kg"] == pytest.approx(0.1 * r["class"])
        assert len(r["probabilities"]) == 5 and r["latency_ms"] > 0


def test_table_output_for_several_files(photo_dir) -> None:
    proc = _cli("predict", "--image", str(photo_dir / "class1.jpg"), str(photo_dir / "class5.jpg"))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].split()[:3] == ["file", "class", "mass_kg"]
    assert len(lines) == 4 and "class5.jpg" in lines[3] and lines[3].split()[1] == "5"


@pytest.mark.parametrize("kind", ["missing", "empty", "not_image", "tiny"])
def test_bad_images_give_one_error_line_and_nonzero_exit(tmp_path, photo_dir, kind: str) -> None:
    # GIVEN one bad file next to a good one
    bad = tmp_path / "bad.png"
    if kind == "empty":
        bad.write_bytes(b"")
    elif kind == "not_image":
        bad.write_text("hello, I am a text file with an image extension\n" * 20)
    elif kind == "tiny":
        cv2.imwrite(str(bad), np.zeros((4, 4, 3), np.uint8))
    proc = _cli("predict", "--image", str(bad), str(photo_dir / "class3.jpg"), "--json")
    # THEN an error line for the bad one, the good one still predicted, exit 1
    match = {"missing": "no such file", "empty": "empty file", "not_image": "not a decodable image",
             "tiny": "too small"}[kind]
    _assert_one_line_error(proc, match)
    assert proc.returncode == 1
    assert [json.loads(line)["class"] for line in proc.stdout.splitlines()] == [3]


def test_an_empty_folder_is_named_as_holding_no_images(tmp_path) -> None:
    # GIVEN an empty folder (and one holding only a text file) given as --image
    empty, texts = tmp_path / "empty", tmp_path / "texts"
    empty.mkdir()
    texts.mkdir()
    (texts / "notes.txt").write_text("not an image\n")
    for folder in (empty, texts):
        # WHEN predicted
        proc = _cli("predict", "--image", str(folder))
        # THEN one line saying the folder holds no image files (not "is a directory"), exit 1
        _assert_one_line_error(proc, f"{folder}: no image files (.jpg")
        assert "is a directory" not in proc.stderr and proc.returncode == 1


def _png_header_only(path, width: int, height: int) -> None:
    """A PNG whose IHDR claims width x height (no pixel data worth decoding)."""
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk)


@pytest.mark.parametrize("kind, match", [
    ("dev_zero", "not a regular file"),
    ("fifo", "not a regular file"),
    ("oversize", "over the 64 MB limit"),
    ("gigapixel", "20000x20000 = 400 megapixels is over the 50 megapixel limit"),
])
def test_unbounded_inputs_are_refused_before_reading_or_decoding(tmp_path, kind, match) -> None:
    # GIVEN a device, a FIFO, a sparse 65 MB file, or a PNG whose header claims 20000 x 20000 pixels
    import os

    path = {"dev_zero": Path("/dev/zero")}.get(kind, tmp_path / "x.png")
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "oversize":
        with path.open("wb") as fh:
            fh.truncate(65 * 2**20)
    elif kind == "gigapixel":
        _png_header_only(path, 20000, 20000)
    # WHEN predict is asked to read it
    proc = _cli("predict", "--image", str(path), "--json")
    # THEN one error line naming the file, exit 1, nothing read without bound (a FIFO would block)
    _assert_one_line_error(proc, match)
    assert str(path) in proc.stderr
    assert proc.returncode == 1


def test_big_image_under_the_pixel_limit_is_predicted(tmp_path) -> None:
    path = tmp_path / "huge.jpg"
    img = cv2.resize(render_box(4, 81_000, nuisance="none"), (7000, 7000), interpolation=cv2.INTER_LINEAR)
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    proc = _cli("predict", "--image", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["class"] == 4


def test_camera_that_does_not_exist() -> None:
    proc = _cli("predict", "--camera", "63")
    _assert_one_line_error(proc, "camera device 63 does not exist")


def test_camera_from_a_directory_votes(photo_dir, tmp_path) -> None:
    d = tmp_path / "burst"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"{i}.png"), render_box(2, 82_000 + i))
    proc = _cli("predict", "--camera", str(d), "--frames", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["class"] == 2 and out["frames"] == 3


@pytest.mark.parametrize("damage", ["missing", "corrupt"])
def test_bad_checkpoint_is_a_clear_error(tmp_path, photo_dir, damage: str) -> None:
    # GIVEN a copy of the shipped weights with the CNN missing or one byte flipped
    w = tmp_path / "weights"
    shutil.copytree(WEIGHTS_DIR, w)
    if damage == "missing":
        (w / "cnn.pt").unlink()
    else:
        data = bytearray((w / "cnn.pt").read_bytes())
        data[100] ^= 0x01
        (w / "cnn.pt").write_bytes(bytes(data))
    proc = _cli("predict", "--weights", str(w), "--image", str(photo_dir / "class1.jpg"))
    _assert_one_line_error(proc, "missing" if damage == "missing" else "corrupt")


def test_boxes_writes_images_and_labels(tmp_path) -> None:
    # GIVEN `companion boxes` with a seed WHEN run THEN N decodable images and labels.csv
    out = tmp_path / "set"
    proc = _cli("boxes", "--out", str(out), "--n", "7", "--seed", "4", "--strength", "strongest", "--format", "png")
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader((out / "labels.csv").open()))
    assert len(rows) == 7 and set(rows[0]) == {"file", "class", "mass_kg", "true_mass_kg", "label",
                                               "declared_mass_kg", "mislabelled"}
    assert all(cv2.imread(str(out / r["file"])) is not None for r in rows)
    assert "render boxes" in proc.stderr  # the progress bar


@pytest.mark.parametrize("args, match", [(["--strength", "loud"], "nuisance must be"),
                                         (["--n", "0"], "--n must be"), (["--size", "12"], "--size"),
                                         (["--label-fraction", "2"], "--label-fraction must be in [0, 1]"),
                                         (["--mislabel-fraction", "-0.1"], "--mislabel-fraction")])
def test_boxes_usage_errors(tmp_path, args, match) -> None:
    proc = _cli("boxes", "--out", str(tmp_path / "x"), *args)
    _assert_one_line_error(proc, match)
    assert proc.returncode == 2


_RSS_LIMIT_MB = 300.0
#: Runs argv[1:] as a child and prints the child's peak RSS (KB on Linux) as the last stderr line.
_RSS_WRAPPER = ("import resource, subprocess, sys\n"
                "rc = subprocess.run(sys.argv[1:]).returncode\n"
                "print(f'maxrss_kb={resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}', file=sys.stderr)\n"
                "sys.exit(rc)\n")


def _png_1bit_zeros(path: Path, width: int, height: int) -> None:
    """A complete, valid 1-bit grayscale PNG of width x height black pixels (IHDR, IDAT, IEND).

    The IDAT is compressed row by row, so neither the raw image nor the file is ever held whole.
    """
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    row = b"\x00" * (1 + (width + 7) // 8)  # filter byte 0 + packed bits
    comp = zlib.compressobj(9)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


@pytest.mark.parametrize("kind, match", [
    ("dev_zero", "not a regular file"),
    ("png_20000", "20000x20000 = 400 megapixels is over the 50 megapixel limit"),
])
def test_unbounded_inputs_fail_clearly_with_peak_rss_under_300_mb(tmp_path, kind, match) -> None:
    # GIVEN /dev/zero, or a real (small-file) PNG of 20000 x 20000 pixels
    path = Path("/dev/zero") if kind == "dev_zero" else tmp_path / "huge.png"
    if kind == "png_20000":
        _png_1bit_zeros(path, 20000, 20000)
        assert path.stat().st_size < 2**20
    # WHEN `companion predict --image` runs in a fresh child of a wrapper that reports its peak RSS
    proc = subprocess.run([sys.executable, "-c", _RSS_WRAPPER, sys.executable, "-m", "companion.cli",
                           "predict", "--image", str(path)], capture_output=True, text=True, timeout=120.0)
    # THEN exit 1, one `error:` line naming the file, and the command's peak RSS under 300 MB
    assert proc.returncode == 1, proc.stderr
    *lines, rss_line = [line for line in proc.stderr.splitlines() if line.strip()]
    assert rss_line.startswith("maxrss_kb=")
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and str(path) in errors[0] and match in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr
    peak_mb = int(rss_line.split("=", 1)[1]) / 1024
    assert peak_mb < _RSS_LIMIT_MB, f"peak RSS {peak_mb:.0f} MB"
