"""Frame sources and blur-rejecting capture on real files, a real video, a FIFO that never delivers."""

from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np
import pytest

from companion.perception.camera import CameraError, CaptureConfig, capture, open_source, sharpness
from models.training.boxes import render_box


@pytest.fixture(scope="module")
def sharp_frames() -> list[np.ndarray]:
    return [render_box(4, 70_000 + i, nuisance="mild") for i in range(4)]


def _dir_of(tmp_path, frames, blurred=()) -> str:
    d = tmp_path / "shots"
    d.mkdir()
    for i, f in enumerate(frames):
        img = cv2.GaussianBlur(f, (0, 0), 6) if i in blurred else f
        assert cv2.imwrite(str(d / f"f{i:02d}.png"), img)
    (d / "notes.txt").write_text("not an image, ignored by extension")
    return str(d)


def test_sharpness_drops_with_blur(sharp_frames) -> None:
    # GIVEN a photo and blurred copies THEN sharpness falls monotonically, and does not depend on size
    img = sharp_frames[0]
    s = [sharpness(cv2.GaussianBlur(img, (0, 0), sig)) if sig else sharpness(img) for sig in (0, 1, 3, 6)]
    assert s[0] > s[1] > s[2] > s[3]
    big = cv2.resize(img, (1280, 960), interpolation=cv2.INTER_CUBIC)
    assert sharpness(big) == pytest.approx(sharpness(img), rel=0.5)


def test_single_image_file(tmp_path, sharp_frames) -> None:
    path = tmp_path / "one.jpg"
    cv2.imwrite(str(path), sharp_frames[0])
    shot = capture(str(path), n_frames=3, timeout_s=2.0)
    # THEN a file is one frame (no repeats), kept because it is sharp
    assert len(shot.frames) == 1 and shot.rejected == 0 and not shot.timed_out


def test_directory_rejects_blurred_frames(tmp_path, sharp_frames) -> None:
    # GIVEN four frames of which two are heavily blurred
    d = _dir_of(tmp_path, sharp_frames, blurred=(1, 3))
    # WHEN captured THEN the two sharp ones are kept, in order
    shot = capture(d, n_frames=10, timeout_s=5.0)
    assert len(shot.sharpness) == 4 and shot.rejected == 2
    assert np.array_equal(shot.frames[0], cv2.imread(os.path.join(d, "f00.png")))
    assert min(shot.sharpness[0], shot.sharpness[2]) > CaptureConfig().blur_threshold > max(shot.sharpness[1],
                                                                                             shot.sharpness[3])


def test_glob_and_frame_limit(tmp_path, sharp_frames) -> None:
    d = _dir_of(tmp_path, sharp_frames)
    shot = capture(os.path.join(d, "f*.png"), n_frames=2, timeout_s=5.0)
    assert len(shot.frames) == 2


def test_video_file(tmp_path, sharp_frames) -> None:
    # GIVEN a real MJPG video of 6 frames
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for i in range(6):
        writer.write(sharp_frames[i % len(sharp_frames)])
    writer.release()
    # WHEN 4 frames are captured THEN 4 decoded frames of the right size arrive
    shot = capture(str(path), n_frames=4, timeout_s=5.0)
    assert len(shot.sharpness) == 4 and all(f.shape == (240, 320, 3) for f in shot.frames)
    # AND asking for more than the video holds stops at its end without error
    assert len(capture(str(path), n_frames=50, timeout_s=5.0).sharpness) == 6


@pytest.mark.parametrize("spec, match", [("63", "camera device 63 does not exist"),
                                         ("/dev/video97", "does not exist"),
                                         ("/no/such/dir/photo.jpg", "no such file"),
                                         ("/no/such/*.png", "no files match")])
def test_missing_sources_are_clear_errors(spec, match) -> None:
    with pytest.raises(CameraError, match=match):
        open_source(spec)


def test_empty_directory(tmp_path) -> None:
    with pytest.raises(CameraError, match="no image files"):
        open_source(str(tmp_path))


def test_a_device_that_never_delivers_times_out(tmp_path) -> None:
    # GIVEN a named pipe posing as a video: opening it blocks until a writer appears, which never happens
    fifo = tmp_path / "stalled.mjpg"
    os.mkfifo(fifo)
    cfg = CaptureConfig(open_timeout_s=0.5)
    t0 = time.monotonic()
    try:
        # WHEN it is opened THEN a clear error arrives after about the timeout, not a hang
        with pytest.raises(CameraError, match="did not open within 0.5 s"):
            capture(str(fifo), n_frames=2, timeout_s=0.5, config=cfg)
        assert time.monotonic() - t0 < 10.0
    finally:
        # unblock the reader thread so nothing stays stuck in the pipe
        def release() -> None:
            try:
                fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
                os.close(fd)
            except OSError:
                pass

        threading.Thread(target=release, daemon=True).start()


def test_corrupt_single_file_is_a_camera_error(tmp_path) -> None:
    path = tmp_path / "bad.jpg"
    path.write_bytes(b"\xff\xd8 definitely not a jpeg")
    with pytest.raises(CameraError, match="not a decodable image"):
        capture(str(path), n_frames=1, timeout_s=1.0)


@pytest.mark.parametrize("kwargs", [{"blur_threshold": -1.0}, {"analysis_width_px": 8}, {"open_timeout_s": 0.0}])
def test_capture_config_validation(kwargs) -> None:
    with pytest.raises(ValueError):
        CaptureConfig(**kwargs)
