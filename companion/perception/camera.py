"""Camera frame sources (OpenCV) and a blur-rejecting multi-frame capture.

A source is named by one string (or an int):

==============================  =============================================================
``photo.jpg``                    one image file
``shots/``                       every image file in a directory (sorted by name)
``shots/box_*.png``              a glob pattern (sorted)
``clip.mp4`` / ``.avi`` ...      a video file
``0``, ``2``, ``/dev/video0``    a V4L2 device (index or device node)
``rtsp://...``, ``http://...``   a network stream
``v4l2src ! ... ! appsink``      a GStreamer pipeline (needs OpenCV built with GStreamer)
==============================  =============================================================

:func:`capture` takes up to ``n_frames`` frames within ``timeout_s``, measures each frame's
sharpness (variance of the Laplacian of a gray copy scaled to ``analysis_width_px`` wide, so the
figure does not depend on the camera's resolution) and keeps the frames at or above
``blur_threshold``. Blocking reads of devices and streams run in a worker thread, so a camera that
never delivers costs at most the timeout; a device that does not exist is a clear
:class:`CameraError`.
"""

from __future__ import annotations

import glob
import logging
import math
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

__all__ = ["Capture", "CaptureConfig", "CameraError", "FrameSource", "MAX_IMAGE_BYTES", "MAX_IMAGE_PIXELS",
           "capture", "image_files_in", "image_size_from_header", "no_image_files", "open_source", "read_image_file",
           "sharpness"]

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mkv", ".mov", ".mjpg", ".mjpeg", ".webm", ".m4v", ".mpg", ".mpeg")
#: Image files larger than this are refused before they are read, bytes.
MAX_IMAGE_BYTES = 64 * 1024 * 1024
#: Images with more pixels than this (read from the file's header) are refused before decoding.
MAX_IMAGE_PIXELS = 50_000_000
_STREAM = re.compile(r"^(rtsp|rtsps|rtmp|http|https|udp|tcp)://", re.IGNORECASE)


def image_size_from_header(head: bytes) -> tuple[int, int] | None:
    """(width, height) from the first bytes of a PNG, JPEG, BMP, GIF, WebP or PNM file; None if unknown.

    Only the header is parsed (no decoding), so an image too large to decode safely can be
    refused first. ``head`` should hold the file's first 64 KiB (a JPEG's frame header may
    follow large metadata; if it is not within ``head`` the answer is None).
    """
    import struct

    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24 and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return w, h
    if head[:2] == b"\xff\xd8":
        i = 2
        while i + 9 <= len(head):
            if head[i] != 0xFF:
                return None
            marker = head[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            seg_len = struct.unpack(">H", head[i + 2:i + 4])[0]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                h, w = struct.unpack(">HH", head[i + 5:i + 9])
                return w, h
            i += 2 + seg_len
        return None
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return abs(w), abs(h)
    if head[:6] in (b"GIF87a", b"GIF89a") and len(head) >= 10:
        return struct.unpack("<HH", head[6:10])
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP" and len(head) >= 30:
        kind = head[12:16]
        if kind == b"VP8 ":
            w, h = struct.unpack("<HH", head[26:30])
            return w & 0x3FFF, h & 0x3FFF
        if kind == b"VP8L":
            b = head[21:25]
            w = 1 + (((b[1] & 0x3F) << 8) | b[0])
            h = 1 + (((b[3] & 0xF) << 10) | (b[2] << 2) | ((b[1] & 0xC0) >> 6))
            return w, h
        if kind == b"VP8X":
            w = 1 + int.from_bytes(head[24:27], "little")
            h = 1 + int.from_bytes(head[27:30], "little")
            return w, h
    if head[:1] == b"P" and head[1:2] in b"123456":
        fields = re.findall(rb"\d+", re.sub(rb"#[^\n]*", b"", head[2:64]))
        if len(fields) >= 2:
            return int(fields[0]), int(fields[1])
    return None


def image_files_in(folder: Path) -> list[Path]:
    """The image files (by extension, :data:`IMAGE_EXTENSIONS`) directly in ``folder``, sorted."""
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


def no_image_files(folder: Path) -> str:
    """The one-line error for a folder given as images that holds none."""
    return f"{folder}: no image files ({', '.join(IMAGE_EXTENSIONS)}) in this directory"


def read_image_file(path: str | Path, *, max_bytes: int = MAX_IMAGE_BYTES,
                    max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Read and decode one image file, bounded: never reads or decodes an unbounded amount.

    Refuses, before reading, anything that is not a regular file (``/dev/zero``, a FIFO, a
    directory) and files over ``max_bytes``; refuses, before decoding, images whose header says
    they have more than ``max_pixels`` pixels or whose size the header does not say (TIFF and
    other formats are then bounded by OpenCV's own ``OPENCV_IO_MAX_IMAGE_PIXELS``).

    Raises
    ------
    models.cnn.ImageError
        Naming the file and the reason.
    """
    import stat

    from models.image import ImageError, decode_image

    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ImageError(f"{path}: no such file") from None
    except OSError as exc:
        raise ImageError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise ImageError(f"{path}: is a directory, not an image")
    if not stat.S_ISREG(st.st_mode):
        raise ImageError(f"{path}: not a regular file (device, FIFO or socket): refused")
    if st.st_size > max_bytes:
        raise ImageError(f"{path}: {st.st_size / 2**20:.1f} MB is over the {max_bytes / 2**20:.0f} MB limit for an image")
    try:
        with path.open("rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise ImageError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise ImageError(f"{path}: over the {max_bytes / 2**20:.0f} MB limit for an image")
    size = image_size_from_header(data[:65536])
    if size is not None and size[0] * size[1] > max_pixels:
        raise ImageError(f"{path}: {size[0]}x{size[1]} = {size[0] * size[1] / 1e6:.0f} megapixels is over the "
                         f"{max_pixels / 1e6:.0f} megapixel limit: refused before decoding")
    if size is not None and (size[0] <= 0 or size[1] <= 0):
        raise ImageError(f"{path}: header says {size[0]}x{size[1]} pixels: not a usable image")
    return decode_image(data, name=str(path))


class CameraError(RuntimeError):
    """A frame source cannot be opened or delivers nothing usable (the message says which and why)."""


@dataclass(frozen=True)
class CaptureConfig:
    """Settings of :func:`capture`.

    Attributes
    ----------
    blur_threshold : float, default 20.0
        Minimum variance of the Laplacian (8-bit gray levels squared, measured at
        ``analysis_width_px``) for a frame to count as sharp. Range >= 0 (0 keeps every frame).
    analysis_width_px : int, default 320
        Width the sharpness is measured at. Range 32..4096.
    open_timeout_s : float, default 5.0
        How long opening a device or stream may take (s, > 0).
    """

    blur_threshold: float = 20.0
    analysis_width_px: int = 320
    open_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.blur_threshold) and self.blur_threshold >= 0):
            raise ValueError(f"blur_threshold must be >= 0, got {self.blur_threshold}")
        if not 32 <= self.analysis_width_px <= 4096:
            raise ValueError(f"analysis_width_px must be in 32..4096, got {self.analysis_width_px}")
        if not (math.isfinite(self.open_timeout_s) and self.open_timeout_s > 0):
            raise ValueError(f"open_timeout_s must be > 0, got {self.open_timeout_s}")


@dataclass(frozen=True)
class Capture:
    """Result of :func:`capture`.

    Attributes
    ----------
    frames : list of numpy.ndarray
        Sharp frames (BGR, as decoded), in capture order.
    sharpness : list of float
        Sharpness of every frame read (kept or not), in read order.
    rejected : int
        Frames read but rejected as blurred.
    timed_out : bool
        The time budget ran out before ``n_frames`` frames were read.
    """

    frames: list[np.ndarray] = field(repr=False)
    sharpness: list[float]
    rejected: int
    timed_out: bool


def sharpness(img: np.ndarray, *, analysis_width_px: int = 320) -> float:
    """Variance of the Laplacian of ``img`` (gray, BGR or BGRA) scaled to ``analysis_width_px`` wide."""
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
    h, w = img.shape[:2]
    scale = analysis_width_px / float(w)
    if abs(scale - 1.0) > 1e-3:
        img = cv2.resize(img, (analysis_width_px, max(1, int(round(h * scale)))),
                         interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    return float(cv2.Laplacian(img, cv2.CV_64F).var())


class FrameSource:
    """Something that delivers frames: ``read(timeout_s)`` returns a frame, or None at the end."""

    description = "frame source"

    def read(self, timeout_s: float) -> np.ndarray | None:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        """Release the source (idempotent)."""

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _FileSource(FrameSource):
    """Image files read in order; each file is one frame."""

    def __init__(self, paths: list[Path], description: str) -> None:
        self._paths = list(paths)
        self._next = 0
        self.description = description

    def read(self, timeout_s: float) -> np.ndarray | None:
        from models.image import ImageError

        while self._next < len(self._paths):
            path = self._paths[self._next]
            self._next += 1
            try:
                img = read_image_file(path)
            except (OSError, ImageError) as exc:
                if len(self._paths) == 1:
                    raise CameraError(str(exc)) from None
                log.warning("skipping %s: %s", path, exc)
                continue
            if img.ndim == 3 and img.shape[2] == 4:
                img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
            elif img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            return img
        return None


def _in_thread(fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """Run a blocking OpenCV call in a daemon thread; raise :class:`CameraError` after ``timeout_s``."""
    box: queue.Queue = queue.Queue(maxsize=1)

    def work() -> None:
        try:
            box.put((True, fn()))
        except Exception as exc:  # reported to the caller below
            box.put((False, exc))

    threading.Thread(target=work, name=f"camera: {what}", daemon=True).start()
    try:
        ok, value = box.get(timeout=max(timeout_s, 0.0))
    except queue.Empty:
        raise TimeoutError(f"{what}: no answer within {timeout_s:.3g} s") from None
    if not ok:
        raise value
    return value


class _CaptureSource(FrameSource):
    """A ``cv2.VideoCapture`` (video file, device, stream, pipeline) read in a worker thread."""

    def __init__(self, target: Any, api: int, description: str, open_timeout_s: float, live: bool) -> None:
        self.description = description
        self._live = live
        self._busy = threading.Lock()  # at most one blocking read in flight
        try:
            cap = _in_thread(lambda: cv2.VideoCapture(target, api), open_timeout_s, f"opening {description}")
        except TimeoutError:
            raise CameraError(f"{description}: did not open within {open_timeout_s:.3g} s") from None
        except cv2.error as exc:
            raise CameraError(f"{description}: cannot open ({str(exc).strip().splitlines()[-1]})") from None
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{description}: does not exist or cannot be opened")
        self._cap = cap
        self._pending: queue.Queue | None = None

    def read(self, timeout_s: float) -> np.ndarray | None:
        if self._cap is None:
            raise CameraError(f"{self.description}: already closed")
        if self._pending is None:  # start a read; a read that timed out earlier is still awaited
            self._pending = queue.Queue(maxsize=1)
            pending, cap = self._pending, self._cap

            def work() -> None:
                try:
                    pending.put(cap.read())
                except cv2.error:
                    pending.put((False, None))

            threading.Thread(target=work, name=f"camera read: {self.description}", daemon=True).start()
        try:
            ok, frame = self._pending.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return _TIMEOUT  # type: ignore[return-value]
        self._pending = None
        if not ok or frame is None:
            return None
        return frame

    def close(self) -> None:
        cap, self._cap = getattr(self, "_cap", None), None
        if cap is not None and self._pending is None:
            cap.release()
        # a read still blocked in its thread keeps the handle; the daemon thread ends with the process


_TIMEOUT = np.empty(0)  # sentinel: a read that did not finish in time


def open_source(spec: str | int | Path, config: CaptureConfig | None = None) -> FrameSource:
    """Open a frame source named by ``spec`` (see the module docstring).

    Raises
    ------
    CameraError
        Nothing matches the name, the device does not exist, or it does not open in time.
    """
    config = config if config is not None else CaptureConfig()
    if isinstance(spec, int) or (isinstance(spec, str) and spec.strip().isdigit()):
        index = int(spec)
        node = Path(f"/dev/video{index}")
        if not node.exists():
            raise CameraError(f"camera device {index} does not exist ({node} not found)")
        return _CaptureSource(index, cv2.CAP_V4L2, f"camera device {index}", config.open_timeout_s, live=True)
    text = str(spec)
    if not text:
        raise CameraError("empty camera source name")
    if text.startswith("/dev/video"):
        if not Path(text).exists():
            raise CameraError(f"camera device {text} does not exist")
        return _CaptureSource(text, cv2.CAP_V4L2, f"camera device {text}", config.open_timeout_s, live=True)
    if _STREAM.match(text):
        return _CaptureSource(text, cv2.CAP_FFMPEG, f"stream {text}", config.open_timeout_s, live=True)
    if "!" in text:
        return _CaptureSource(text, cv2.CAP_GSTREAMER, "GStreamer pipeline", config.open_timeout_s, live=True)
    path = Path(text)
    if any(c in text for c in "*?["):
        paths = sorted(Path(p) for p in glob.glob(text) if Path(p).is_file())
        if not paths:
            raise CameraError(f"no files match {text}")
        return _FileSource(paths, f"{len(paths)} files matching {text}")
    if path.is_dir():
        paths = image_files_in(path)
        if not paths:
            raise CameraError(no_image_files(path))
        return _FileSource(paths, f"{len(paths)} images in {path}")
    if not path.exists():
        raise CameraError(f"{path}: no such file, directory or device")
    if path.suffix.lower() in VIDEO_EXTENSIONS:
        return _CaptureSource(str(path), cv2.CAP_ANY, f"video {path}", config.open_timeout_s, live=False)
    return _FileSource([path], str(path))


def capture(source: FrameSource | str | int | Path, n_frames: int = 5, timeout_s: float = 2.0,
            config: CaptureConfig | None = None) -> Capture:
    """Read up to ``n_frames`` frames within ``timeout_s`` and keep the sharp ones.

    Parameters
    ----------
    source : FrameSource or source name
        A name is opened (and closed again) here.
    n_frames : int, default 5
        Frames to read (>= 1).
    timeout_s : float, default 2.0
        Budget for reading them (s, > 0), opening excluded.
    config : CaptureConfig, optional

    Returns
    -------
    Capture

    Raises
    ------
    CameraError
        The source cannot be opened, or no frame at all arrived within ``timeout_s``.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
    config = config if config is not None else CaptureConfig()
    owned = not isinstance(source, FrameSource)
    src = open_source(source, config) if owned else source
    frames: list[np.ndarray] = []
    scores: list[float] = []
    timed_out = False
    deadline = time.monotonic() + timeout_s
    try:
        while len(scores) < n_frames:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                timed_out = True
                break
            frame = src.read(remaining)
            if frame is _TIMEOUT:
                timed_out = True
                break
            if frame is None:
                break
            score = sharpness(frame, analysis_width_px=config.analysis_width_px)
            scores.append(score)
            if score >= config.blur_threshold:
                frames.append(frame)
    finally:
        if owned:
            src.close()
    if not scores:
        why = f"no frame within {timeout_s:.3g} s" if timed_out else "no frames"
        raise CameraError(f"{src.description}: {why}")
    rejected = len(scores) - len(frames)
    if rejected:
        log.info("%s: rejected %d of %d frames as blurred (threshold %.1f)", src.description, rejected,
                 len(scores), config.blur_threshold)
    return Capture(frames=frames, sharpness=scores, rejected=rejected, timed_out=timed_out)
