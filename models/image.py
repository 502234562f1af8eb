"""Image decoding and the one preprocessing used by training and inference; no torch.

Kept apart from :mod:`models.cnn` so that a command refusing a bad image never loads PyTorch
(importing it alone costs ~300 MB of resident memory).

Preprocessing (:func:`preprocess`) turns any decoded OpenCV image into the network input:

1. colour handling: grayscale (2-D or one channel) -> 3 equal channels; BGRA -> alpha composited
   onto mid grey; 16-bit -> 8-bit;
2. resize to ``INPUT_SIZE_PX`` x ``INPUT_SIZE_PX`` (area interpolation when shrinking),
   ignoring the aspect ratio (the camera's 4:3 frame is squeezed the same way in training);
3. BGR channel order kept (OpenCV's), scaled to [0, 1], then normalised per channel with
   ``CHANNEL_MEAN`` / ``CHANNEL_STD``; output ``float32`` array ``(3, H, W)``.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "FLIP_AXES",
    "FLIP_VIEWS",
    "eight_bit",
    "average_views",
    "flip_views",
    "CHANNEL_MEAN",
    "CHANNEL_STD",
    "INPUT_SIZE_PX",
    "MAX_PIXELS",
    "MIN_SIDE_PX",
    "ImageError",
    "decode_image",
    "preprocess",
]

#: Network input side in pixels.
INPUT_SIZE_PX = 64
#: Per-channel (B, G, R) mean and standard deviation of [0, 1] pixels used for normalisation.
CHANNEL_MEAN = (0.45, 0.45, 0.45)
CHANNEL_STD = (0.25, 0.25, 0.25)
#: Largest image accepted, in pixels (width * height); larger files are refused before resizing.
MAX_PIXELS = 100_000_000
#: Smallest side accepted, in pixels.
MIN_SIDE_PX = 8


class ImageError(ValueError):
    """An image cannot be used (missing, empty, not an image, too small or too large)."""


def eight_bit(img: np.ndarray) -> np.ndarray:
    """A decoded image as 8-bit pixels (16-bit shifted down, float in [0, 1] scaled; a single
    channel squeezed to 2-D); the channels are left as they are.

    Raises
    ------
    ImageError
        A pixel type other than uint8, uint16, float32 or float64.
    """
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = np.clip(np.nan_to_num(img) * 255.0, 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageError(f"unsupported pixel type {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    return img


def decode_image(data: bytes, *, name: str = "image") -> np.ndarray:
    """Decode encoded image bytes (PNG, JPEG, BMP, ...) keeping alpha and bit depth.

    Raises
    ------
    ImageError
        Empty data, data that is not a decodable image, or an image over :data:`MAX_PIXELS`.
    """
    if not data:
        raise ImageError(f"{name}: empty file (0 bytes)")
    buf = np.frombuffer(data, np.uint8)
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise ImageError(f"{name}: cannot decode image ({str(exc).strip().splitlines()[-1]})") from None
    if img is None or img.size == 0:
        raise ImageError(f"{name}: not a decodable image (unknown or corrupt format)")
    return img


def preprocess(img: np.ndarray, *, input_px: int = INPUT_SIZE_PX) -> np.ndarray:
    """Turn a decoded OpenCV image into the network input.

    Parameters
    ----------
    img : numpy.ndarray
        ``(H, W)`` gray, ``(H, W, 1)``, ``(H, W, 3)`` BGR or ``(H, W, 4)`` BGRA; uint8, uint16 or
        float in [0, 1].
    input_px : int
        Output side.

    Returns
    -------
    numpy.ndarray
        ``float32`` ``(3, input_px, input_px)``, normalised.

    Raises
    ------
    ImageError
        Unsupported shape or dtype, a side under :data:`MIN_SIDE_PX` pixels, or more than
        :data:`MAX_PIXELS` pixels.
    """
    if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
        raise ImageError(f"unsupported image array (shape {getattr(img, 'shape', None)})")
    h, w = img.shape[:2]
    if min(h, w) < MIN_SIDE_PX:
        raise ImageError(f"image too small ({w}x{h} px; at least {MIN_SIDE_PX} px per side needed)")
    if h * w > MAX_PIXELS:
        raise ImageError(f"image too large ({w}x{h} px; at most {MAX_PIXELS // 1_000_000} Mpx)")
    img = eight_bit(img)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        alpha = img[:, :, 3:4].astype(np.float32) / 255.0
        img = (img[:, :, :3].astype(np.float32) * alpha + 128.0 * (1 - alpha)).astype(np.uint8)
    elif img.shape[2] != 3:
        raise ImageError(f"unsupported number of channels ({img.shape[2]})")
    interp = cv2.INTER_AREA if min(h, w) >= input_px else cv2.INTER_LINEAR
    small = cv2.resize(img, (input_px, input_px), interpolation=interp)
    x = small.astype(np.float32) * (1.0 / 255.0)
    x = (x - np.asarray(CHANNEL_MEAN, np.float32)) / np.asarray(CHANNEL_STD, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


#: The views of a preprocessed input a checkpoint whose card sets ``inference.flip_average``
#: averages its probabilities over: the input, mirrored left-right, mirrored top-bottom, turned by
#: 180 degrees (each keeps the resize's aspect squeeze, which a quarter turn would not).
FLIP_VIEWS: tuple[str, ...] = ("identity", "horizontal flip", "vertical flip", "180-degree rotation")
#: The axes each of :data:`FLIP_VIEWS` mirrors, counted from the end (-1 the width, -2 the height).
FLIP_AXES: tuple[tuple[int, ...], ...] = ((), (-1,), (-2,), (-2, -1))


def flip_views(batch: np.ndarray) -> np.ndarray:
    """The :data:`FLIP_VIEWS` of preprocessed inputs ``(n, C, H, W)``: ``(4 n, C, H, W)``, view-major
    (rows ``v n .. v n + n - 1`` are view ``v`` of every input)."""
    x = np.asarray(batch)
    if x.ndim != 4:
        raise ValueError(f"inputs must be (n, C, H, W), got shape {x.shape}")
    return np.ascontiguousarray(np.concatenate([np.flip(x, axis=axes) if axes else x for axes in FLIP_AXES]))


def average_views(probs: np.ndarray, n: int) -> np.ndarray:
    """Mean over the :data:`FLIP_VIEWS` of probabilities ``(4 n, classes)`` from :func:`flip_views`: ``(n, classes)``."""
    p = np.asarray(probs)
    if p.shape[0] != len(FLIP_VIEWS) * n:
        raise ValueError(f"expected {len(FLIP_VIEWS) * n} rows, got {p.shape[0]}")
    return p.reshape(len(FLIP_VIEWS), n, -1).mean(axis=0)
