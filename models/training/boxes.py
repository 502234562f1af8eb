"""Procedural renderer of warehouse box photographs (OpenCV), one look per weight class.

The product cannot ship internet photos, so it renders them. A scene is a 3-D cardboard box
standing on a warehouse floor (or in front of shelving), seen by a pinhole camera from above at
an oblique angle, then degraded the way a drone camera degrades a picture. Everything is
deterministic from ``(class_k, seed, nuisance)``.

What varies with the weight class ``k = 1..5`` (``mass_kg = 0.1 k``), the way parcels do:

===  ===========================  ==============================  ================================
k    size (edge, m)               cardboard                       tape, labels, markings
===  ===========================  ==============================  ================================
1    small (0.14-0.20)            white or very light mailer      clear tape, one small label
2    small-medium (0.20-0.26)     light kraft                     brown tape, shipping label
3    medium (0.26-0.32)           kraft, double wall              white paper tape with red text
4    medium-large (0.32-0.38)     dark kraft                      red tape, one yellow HEAVY sticker
5    large (0.38-0.46)            dark kraft, heavy duty          yellow-black hazard tape, two
                                                                  HEAVY / TEAM LIFT stickers and
                                                                  two plastic strapping bands
===  ===========================  ==============================  ================================

Nuisance variation (scaled by the ``nuisance`` strength in [0, 1]; ``"default"`` = 0.5,
``"strongest"`` = 1.0): background (concrete, epoxy with safety lines, pallet wood, shelving),
lighting (gain, colour cast, gradient, vignette, shadow), pose (yaw, off-centre position),
in-plane camera roll, camera elevation (perspective), distance (scale), partial occlusion by the
gripper jaws, Gaussian or motion blur, sensor noise, JPEG compression artefacts, plus
class-independent distractor markings ("THIS SIDE UP" arrows, barcodes).

The pure function is :func:`render_box`; :func:`write_dataset` writes real image files and a
``labels.csv`` for the ``companion boxes`` command.
"""

from __future__ import annotations

import csv
import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

from models.training.box_label import BoxLabel, add_glare, draw_label, draw_parcel

__all__ = [
    "CLASSES",
    "IMAGE_SIZE_PX",
    "NUISANCE_COMPONENTS",
    "NUISANCE_LEVELS",
    "class_mass_kg",
    "dataset_classes",
    "image_seed",
    "nuisance_strength",
    "parcel_label",
    "render_box",
    "write_dataset",
]

log = logging.getLogger(__name__)

#: Weight classes the renderer and the networks know.
CLASSES: tuple[int, ...] = (1, 2, 3, 4, 5)
#: Rendered photo size (width, height) in pixels: a 4:3 camera frame.
IMAGE_SIZE_PX: tuple[int, int] = (320, 240)
#: Named nuisance strengths.
NUISANCE_LEVELS: dict[str, float] = {"none": 0.0, "mild": 0.25, "default": 0.5, "strongest": 1.0}
#: Nuisance components :func:`render_box` can switch off one by one (``nuisance_off``, a diagnostic):
#: blur (Gaussian or motion), angle (the camera's elevation: perspective), size (the distance's
#: spread), occlusion (the gripper), light (gain, colour cast, gradient, vignette), noise, jpeg
#: (the photo's own compression: quality 97 instead), glare and damage (the label's own).
NUISANCE_COMPONENTS: tuple[str, ...] = ("blur", "angle", "size", "occlusion", "light", "noise", "jpeg", "glare",
                                        "damage")

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_FONT_BOLD = cv2.FONT_HERSHEY_DUPLEX


def class_mass_kg(class_k: int) -> float:
    """The paper's mass of weight class ``k``: ``0.1 k`` kilograms (k = 1..5)."""
    if class_k not in CLASSES:
        raise ValueError(f"class_k must be one of {CLASSES}, got {class_k!r}")
    return round(0.1 * class_k, 10)


def nuisance_strength(value: str | float) -> float:
    """Turn a nuisance level name (``none``, ``mild``, ``default``, ``strongest``) or a number into [0, 1]."""
    if isinstance(value, str):
        if value in NUISANCE_LEVELS:
            return NUISANCE_LEVELS[value]
        try:
            value = float(value)
        except ValueError:
            raise ValueError(
                f"nuisance must be one of {', '.join(NUISANCE_LEVELS)} or a number in [0, 1], got {value!r}"
            ) from None
    value = float(value)
    if not 0.0 <= value <= 1.0 or math.isnan(value):
        raise ValueError(f"nuisance must be in [0, 1], got {value}")
    return value


@dataclass(frozen=True)
class _ClassLook:
    edge_m: tuple[float, float]          # range of the box's mean edge length
    cardboard_bgr: tuple[tuple[int, int, int], ...]  # candidate base colours
    tape_bgr: tuple[int, int, int]
    tape_alpha: float                    # 1 = opaque, small = clear tape
    tape_style: str                      # plain | text | hazard
    heavy_stickers: int
    straps: int
    labels: int


_LOOKS: dict[int, _ClassLook] = {
    1: _ClassLook((0.14, 0.20), ((236, 238, 240), (214, 226, 232)), (235, 235, 230), 0.25, "plain", 0, 0, 1),
    2: _ClassLook((0.20, 0.26), ((150, 190, 215), (140, 182, 210)), (60, 110, 160), 0.9, "plain", 0, 0, 1),
    3: _ClassLook((0.26, 0.32), ((110, 158, 192), (102, 150, 186)), (235, 240, 240), 1.0, "text", 0, 0, 2),
    4: _ClassLook((0.32, 0.38), ((76, 118, 158), (70, 110, 150)), (40, 40, 200), 1.0, "plain", 1, 0, 1),
    5: _ClassLook((0.38, 0.46), ((58, 94, 130), (52, 86, 122)), (20, 210, 240), 1.0, "hazard", 2, 2, 1),
}


def image_seed(seed: int, index: int) -> int:
    """A per-image seed derived from a set seed and an index (stable across runs and platforms)."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index)]).generate_state(1)[0])


def parcel_label(seed: int, index: int, class_k: int, *, label_fraction: float = 0.8,
                 mislabel_fraction: float = 0.0, declared: str = "truth") -> tuple[float, BoxLabel | None, bool]:
    """``(true mass kg, label or None, mislabelled)`` of image ``index`` of a set seeded ``seed``
    (:func:`models.training.box_label.draw_parcel` on the stream ``(seed, index)``)."""
    return draw_parcel((seed, index), class_k, 0.1, len(CLASSES), label_fraction=label_fraction,
                       mislabel_fraction=mislabel_fraction, declared=declared)


def dataset_classes(n: int, seed: int) -> np.ndarray:
    """Balanced, shuffled class labels for an ``n``-image set (deterministic from ``seed``)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0xC1A55]))
    labels = np.resize(np.array(CLASSES), n)
    rng.shuffle(labels)
    return labels


# ----------------------------------------------------------------------------- textures
def _smooth_noise(rng: np.random.Generator, h: int, w: int, scales: Iterable[int], amps: Iterable[float],
                  columns: np.ndarray | None = None) -> np.ndarray:
    """Multi-scale value noise in roughly [-1, 1] (float32, h x w).

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the random grids (one per scale, drawn in order).
    h, w : int
        Noise field height and width in pixels.
    scales : iterable of int
        Grid cell size in pixels of each octave.
    amps : iterable of float
        Amplitude of each octave.
    columns : numpy.ndarray, optional
        If given, only these columns of the field are accumulated and returned (the values
        are the same as the full field's; the random draws are unchanged).

    Returns
    -------
    numpy.ndarray
        ``(h, w)`` float32 field, or ``(h, len(columns))`` when ``columns`` is given.
    """
    out = np.zeros((h, w if columns is None else len(columns)), np.float32)
    for cell, amp in zip(scales, amps):
        gh, gw = max(2, h // cell + 2), max(2, w // cell + 2)
        grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
        layer = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        if columns is not None:
            layer = layer[:, columns]
        layer *= amp  # in place: the same float32 product as ``amp * layer``
        out += layer
    return out


@functools.lru_cache(maxsize=8)
def _grain_columns(w: int) -> np.ndarray:
    """Columns of a ``6 w`` wide field that a linear resize to width ``w`` reads.

    Parameters
    ----------
    w : int
        Target width in pixels.

    Returns
    -------
    numpy.ndarray
        Read-only indices ``2, 3, 8, 9, ...`` (``6 i + 2`` and ``6 i + 3``): at an exact 6:1
        ratio ``cv2.INTER_LINEAR`` maps output column ``i`` to source position ``6 i + 2.5``.
        Resizing just these ``2 w`` columns to width ``w`` (position ``2 i + 0.5``, the same
        pair and the same 1/2 weights) gives bit-identical output.
    """
    cols = (6 * np.arange(w)[:, None] + np.array([2, 3])).ravel()
    cols.flags.writeable = False
    return cols


def _filled(h: int, w: int, bgr: np.ndarray) -> np.ndarray:
    """A new ``h x w x 3`` float32 image with every pixel set to the float32 colour ``bgr``.

    Parameters
    ----------
    h, w : int
        Image height and width in pixels.
    bgr : numpy.ndarray
        Three float32 channel values.

    Returns
    -------
    numpy.ndarray
        Writable C-contiguous ``(h, w, 3)`` float32 array (bit-identical to
        ``np.ones((h, w, 3), np.float32) * bgr``, without the full-image multiply).
    """
    img = np.empty((h, w, 3), np.float32)
    img[0] = bgr
    img[1:] = img[0]  # whole-row copies are much faster than broadcasting a 3-vector per pixel
    return img


def _per_channel(plane: np.ndarray) -> np.ndarray:
    """``plane`` repeated into three channels: a contiguous ``plane[..., None]`` broadcast.

    Parameters
    ----------
    plane : numpy.ndarray
        ``(h, w)`` float32 array.

    Returns
    -------
    numpy.ndarray
        ``(h, w, 3)`` float32 copy. Elementwise NumPy ops with it give the same values as with
        ``plane[..., None]``, but run over contiguous rows instead of 3-element inner loops.
    """
    return cv2.merge([plane, plane, plane])


def _add_scaled(img: np.ndarray, noise: np.ndarray, amp: float) -> None:
    """``img += amp * noise[..., None]`` (float32, in place), reusing ``noise`` as scratch.

    Parameters
    ----------
    img : numpy.ndarray
        ``(h, w, 3)`` float32 image, modified in place.
    noise : numpy.ndarray
        ``(h, w)`` float32 field; overwritten with ``amp * noise``.
    amp : float
        Scale factor (applied in float32, as the expression would).
    """
    noise *= amp
    img += _per_channel(noise)


def _background(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    kind = rng.integers(0, 4)
    if kind == 0:  # concrete
        base = rng.uniform(105, 185)
        img = _filled(h, w, np.float32(base) * rng.uniform(0.92, 1.08, 3).astype(np.float32))
        _add_scaled(img, _smooth_noise(rng, h, w, (64, 16, 4, 1), (0.6, 0.3, 0.2, 0.25)), 22)
        for _ in range(rng.integers(0, 3)):  # expansion joints
            y0 = int(rng.uniform(0, h))
            cv2.line(img, (0, y0), (w, y0 + int(rng.uniform(-40, 40))), (base * 0.55,) * 3, 2, cv2.LINE_AA)
    elif kind == 1:  # epoxy floor with a safety line
        colour = np.array(rng.choice([(110, 130, 100), (140, 140, 135), (95, 120, 150), (150, 150, 120)]), np.float32)
        img = _filled(h, w, colour * rng.uniform(0.85, 1.15))
        _add_scaled(img, _smooth_noise(rng, h, w, (80, 8, 1), (0.7, 0.3, 0.3)), 8)
        if rng.random() < 0.8:
            angle = rng.uniform(0, math.pi)
            c = np.array([w * rng.uniform(0, 1), h * rng.uniform(0, 1)])
            d = np.array([math.cos(angle), math.sin(angle)]) * 1000
            stripe = (30, 200, 230) if rng.random() < 0.7 else (235, 235, 235)
            cv2.line(img, tuple((c - d).astype(int)), tuple((c + d).astype(int)), stripe, int(rng.uniform(8, 22)))
    elif kind == 2:  # pallet / wooden floor planks
        wood = np.array((70, 120, 170), np.float32) * rng.uniform(0.75, 1.15, 3).astype(np.float32)
        img = _filled(h, w, wood)
        grain = _smooth_noise(rng, h, w * 6, (40, 6, 2), (0.5, 0.4, 0.3), columns=_grain_columns(w))
        _add_scaled(img, cv2.resize(grain, (w, h)), 22)
        plank = int(rng.uniform(28, 60))
        offset = int(rng.uniform(0, plank))
        for y0 in range(-offset, h, plank):
            img[max(0, y0):max(0, y0 + int(rng.uniform(3, 8)))] *= 0.35
        if rng.random() < 0.5:
            img = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)
            img = cv2.resize(img, (w, h))
    else:  # shelving: dark aisle, orange beams, blue uprights, blurred stock
        img = np.full((h, w, 3), rng.uniform(40, 90), np.float32)
        _add_scaled(img, _smooth_noise(rng, h, w, (50, 10), (0.7, 0.3)), 12)
        for _ in range(rng.integers(2, 6)):
            x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
            bw, bh = rng.uniform(30, 90), rng.uniform(25, 70)
            col = tuple(float(c) for c in np.array((90, 140, 185)) * rng.uniform(0.5, 1.1))
            cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + bw), int(y0 + bh)), col, -1)
        for y0 in rng.uniform(0, h, rng.integers(1, 3)):
            cv2.rectangle(img, (0, int(y0)), (w, int(y0 + rng.uniform(10, 20))), (20, 110, 230), -1)
        for x0 in rng.uniform(0, w, rng.integers(1, 3)):
            cv2.rectangle(img, (int(x0), 0), (int(x0 + rng.uniform(8, 16)), h), (160, 80, 20), -1)
        img = cv2.GaussianBlur(img, (0, 0), 1.2)
    return img


def _put_text(img: np.ndarray, text: str, org: tuple[int, int], font: int, scale: float, colour, thick: int) -> None:
    """Anti-aliased text on a float image (OpenCV draws text on 8-bit images only)."""
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.putText(mask, text, org, font, scale, 255, thick, cv2.LINE_AA)
    # Outside the text's bounding box alpha is 0 and the blend leaves the (positive) pixels as
    # they are, so only the box is blended.
    x, y, bw, bh = cv2.boundingRect(mask)
    if bw == 0 or bh == 0:
        return
    region = img[y:y + bh, x:x + bw]
    alpha = mask[y:y + bh, x:x + bw].astype(np.float32)[..., None] / 255.0
    region[:] = region * (1 - alpha) + np.asarray(colour, np.float32) * alpha


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, colour, thick: int, bold: bool = True) -> None:
    _put_text(img, text, org, _FONT_BOLD if bold else _FONT, scale, colour, thick)


def _fit_text(img: np.ndarray, text: str, x0: int, y0: int, x1: int, y1: int, colour, bold: bool = True) -> None:
    """Draw ``text`` scaled to fit the rectangle (x0, y0)-(x1, y1)."""
    font = _FONT_BOLD if bold else _FONT
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 2)
    scale = max(0.1, min((x1 - x0) / max(tw, 1), (y1 - y0) / max(th, 1)) * 0.9)
    thick = max(1, int(round(scale * 2)))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    org = (int((x0 + x1 - tw) / 2), int((y0 + y1 + th) / 2))
    _put_text(img, text, org, font, scale, colour, thick)


def _barcode(rng: np.random.Generator, img: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> None:
    x = x0
    while x < x1:
        bar = int(rng.integers(1, 4))
        if rng.random() < 0.55:
            cv2.rectangle(img, (x, y0), (min(x1, x + bar - 1), y1), (25, 25, 25), -1)
        x += bar


def _label(rng: np.random.Generator, tex: np.ndarray, x0: int, y0: int, lw: int, lh: int) -> None:
    """A white shipping label with a barcode and lines of small print."""
    cv2.rectangle(tex, (x0, y0), (x0 + lw, y0 + lh), (238, 240, 242), -1)
    cv2.rectangle(tex, (x0, y0), (x0 + lw, y0 + lh), (170, 170, 170), 1)
    _barcode(rng, tex, x0 + 4, y0 + int(lh * 0.55), x0 + lw - 4, y0 + lh - 4)
    for i in range(3):
        yy = y0 + 6 + i * max(4, lh // 7)
        cv2.line(tex, (x0 + 4, yy), (x0 + int(lw * rng.uniform(0.4, 0.9)), yy), (60, 60, 60), 1)


def _sticker_heavy(rng: np.random.Generator, tex: np.ndarray, x0: int, y0: int, sw: int, sh: int, text: str) -> None:
    cv2.rectangle(tex, (x0, y0), (x0 + sw, y0 + sh), (20, 215, 245), -1)
    cv2.rectangle(tex, (x0, y0), (x0 + sw, y0 + sh), (20, 20, 200), max(1, sh // 10))
    _fit_text(tex, text, x0 + 3, y0 + 3, x0 + sw - 3, y0 + sh - 3, (15, 15, 150))


def _tape_strip(tex: np.ndarray, look: _ClassLook, x0: int, y0: int, x1: int, y1: int, vertical: bool) -> None:
    """Paint a tape strip (in place) with the class's tape style."""
    strip = tex[y0:y1, x0:x1]
    if strip.size == 0:
        return
    layer = np.empty_like(strip)
    layer[:] = look.tape_bgr
    if look.tape_style == "hazard":
        hh, ww = layer.shape[:2]
        period = max(6, (ww if vertical else hh))
        yy, xx = np.mgrid[0:hh, 0:ww]
        stripes = ((xx + yy) // max(3, period // 2)) % 2 == 0
        layer[stripes] = (20, 20, 20)
    elif look.tape_style == "text":
        hh, ww = layer.shape[:2]
        if vertical:
            rot = np.ascontiguousarray(np.rot90(layer))
            for x in range(2, rot.shape[1], max(20, rot.shape[0] * 4)):
                _text(rot, "FRAGILE", (x, rot.shape[0] - 3), rot.shape[0] / 34.0, (40, 40, 200), 1)
            layer[:] = np.rot90(rot, -1)
        else:
            for x in range(2, ww, max(20, hh * 4)):
                _text(layer, "FRAGILE", (x, hh - 3), hh / 34.0, (40, 40, 200), 1)
    a = look.tape_alpha
    strip[:] = (1 - a) * strip + a * layer
    if a < 0.5:  # clear tape: a faint sheen along its edges
        edge = (1, 0) if vertical else (0, 1)
        cv2.line(tex, (x0, y0), (x1 - 1 if not vertical else x0, y1 - 1 if vertical else y0), (250, 250, 250), 1)
        del edge


def _face_texture(rng: np.random.Generator, look: _ClassLook, base: np.ndarray, face: str,
                  w_m: float, h_m: float, px_per_m: float, cls: int) -> np.ndarray:
    """Texture image (float32 BGR) of one box face of size ``w_m`` x ``h_m``."""
    tw, th = max(8, int(w_m * px_per_m)), max(8, int(h_m * px_per_m))
    tex = _filled(th, tw, base)
    _add_scaled(tex, _smooth_noise(rng, th, tw, (30, 6, 1), (0.5, 0.3, 0.35)), 9)
    if cls >= 3:  # corrugation flutes faintly visible
        flutes = (np.sin(np.arange(tw if face != "top" else th) * 1.7) * 2.0).astype(np.float32)
        # columns: one (tw, 3) row of per-pixel values broadcast down the rows (contiguous loops)
        tex += (np.repeat(flutes, 3).reshape(1, tw, 3) if face != "top" else flutes[:, None, None])
    tape_w = max(3, int(0.048 * px_per_m))
    if face == "top":
        yc = th // 2
        _tape_strip(tex, look, 0, yc - tape_w // 2, tw, yc + tape_w // 2 + 1, vertical=False)
        cv2.line(tex, (0, yc), (tw, yc), tuple(float(c) * 0.6 for c in base), 1)  # flap seam
        for s in range(look.straps):
            xs = int(tw * (0.3 + 0.4 * s))
            cv2.rectangle(tex, (xs, 0), (xs + max(2, tape_w // 3), th), (200, 60, 30), -1)
        for i in range(look.labels):
            lw, lh = int(tw * rng.uniform(0.28, 0.38)), int(th * rng.uniform(0.22, 0.3))
            x0 = int(rng.uniform(2, max(3, tw - lw - 2)))
            y0 = int(rng.uniform(2, max(3, yc - tape_w - lh))) if i == 0 else int(
                rng.uniform(yc + tape_w, max(yc + tape_w + 1, th - lh - 2)))
            _label(rng, tex, x0, y0, lw, lh)
        texts = ("HEAVY", "TEAM LIFT")
        for i in range(look.heavy_stickers):
            sw, sh = int(tw * 0.42), int(th * 0.2)
            x0 = int(tw - sw - 3) if i == 0 else 3
            y0 = int(yc + tape_w) if i == 0 else int(max(2, yc - tape_w - sh - 2))
            _sticker_heavy(rng, tex, x0, y0, sw, sh, texts[i % 2])
    else:
        if face in ("+x", "-x"):
            xc = tw // 2
            _tape_strip(tex, look, xc - tape_w // 2, 0, xc + tape_w // 2 + 1, int(th * 0.35), vertical=True)
        if look.heavy_stickers and face in ("+y", "-y"):
            sw, sh = int(tw * 0.45), int(th * 0.28)
            _sticker_heavy(rng, tex, int(tw * 0.1), int(th * 0.45), sw, sh, "HEAVY")
        if look.straps and face in ("+y", "-y"):
            for s in range(look.straps):
                xs = int(tw * (0.3 + 0.4 * s))
                cv2.rectangle(tex, (xs, 0), (xs + max(2, tape_w // 3), th), (200, 60, 30), -1)
        if rng.random() < 0.35:  # class-independent distractor: "this side up" arrows
            ax, ay = int(tw * rng.uniform(0.55, 0.8)), int(th * 0.75)
            for dx in (0, max(6, tw // 12)):
                cv2.arrowedLine(tex, (ax + dx, ay), (ax + dx, int(th * 0.45)), (30, 30, 30), max(1, tw // 60),
                                tipLength=0.4)
        cv2.rectangle(tex, (0, 0), (tw - 1, th - 1), tuple(float(c) * 0.7 for c in base), 1)
    return tex


# ----------------------------------------------------------------------------- geometry
def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two float64 3-vectors.

    Parameters
    ----------
    a, b : numpy.ndarray
        Vectors of shape ``(3,)``.

    Returns
    -------
    numpy.ndarray
        ``a x b`` (float64), computed with exactly the products and differences
        ``numpy.cross`` uses, without its per-call overhead.
    """
    a0, a1, a2 = (float(v) for v in a)
    b0, b1, b2 = (float(v) for v in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _look_at(cam: np.ndarray, target: np.ndarray) -> np.ndarray:
    f = target - cam
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.995 else np.array([0.0, 1.0, 0.0])
    right = _cross3(f, up)
    right /= np.linalg.norm(right)
    down = _cross3(f, right)
    return np.stack([right, down, f])


def _project(points: np.ndarray, rot: np.ndarray, cam: np.ndarray, f_px: float, cx: float, cy: float,
             roll_rad: float) -> np.ndarray:
    pc = (points - cam) @ rot.T
    x = f_px * pc[:, 0] / pc[:, 2]
    y = f_px * pc[:, 1] / pc[:, 2]
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    return np.stack([c * x - s * y + cx, s * x + c * y + cy], axis=1).astype(np.float32)


def _faces(w: float, d: float, h: float) -> list[tuple[str, np.ndarray, np.ndarray, float, float]]:
    """(name, outward normal, corners tl/tr/br/bl, texture width m, texture height m)."""
    a, b = w / 2, d / 2
    return [
        ("top", np.array([0, 0, 1.0]), np.array([[-a, b, h], [a, b, h], [a, -b, h], [-a, -b, h]]), w, d),
        ("+x", np.array([1.0, 0, 0]), np.array([[a, b, h], [a, -b, h], [a, -b, 0], [a, b, 0]]), d, h),
        ("-x", np.array([-1.0, 0, 0]), np.array([[-a, -b, h], [-a, b, h], [-a, b, 0], [-a, -b, 0]]), d, h),
        ("+y", np.array([0, 1.0, 0]), np.array([[-a, b, h], [a, b, h], [a, b, 0], [-a, b, 0]]), w, h),
        ("-y", np.array([0, -1.0, 0]), np.array([[a, -b, h], [-a, -b, h], [-a, -b, 0], [a, -b, 0]]), w, h),
    ]


def _paste(canvas: np.ndarray, tex: np.ndarray, quad: np.ndarray) -> None:
    """Warp ``tex`` onto the quadrilateral ``quad`` of ``canvas`` (in place, anti-aliased edges)."""
    h, w = canvas.shape[:2]
    x0, y0 = (max(0, int(np.floor(v)) - 1) for v in quad.min(axis=0))
    x1, y1 = min(w, int(np.ceil(quad[:, 0].max())) + 2), min(h, int(np.ceil(quad[:, 1].max())) + 2)
    if x1 <= x0 or y1 <= y0:
        return
    local = (quad - np.array([x0, y0], np.float32)).astype(np.float32)
    th, tw = tex.shape[:2]
    src = np.array([[0, 0], [tw - 1, 0], [tw - 1, th - 1], [0, th - 1]], np.float32)
    m = cv2.getPerspectiveTransform(src, local)
    warped = cv2.warpPerspective(tex, m, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    mask = np.zeros((y1 - y0, x1 - x0), np.float32)
    cv2.fillConvexPoly(mask, np.round(local * 16).astype(np.int32), 1.0, cv2.LINE_AA, shift=4)
    roi = canvas[y0:y1, x0:x1]
    # roi * (1 - mask) + warped * mask, evaluated in place
    roi *= _per_channel(1 - mask)
    warped *= _per_channel(mask)
    roi += warped


def _gripper(rng: np.random.Generator, canvas: np.ndarray, centre: np.ndarray, size_px: float, amount: float) -> None:
    """Grey metal gripper jaws reaching in from an image edge towards the box (partial occlusion)."""
    h, w = canvas.shape[:2]
    angle = rng.uniform(0, 2 * math.pi)
    direction = np.array([math.cos(angle), math.sin(angle)])
    normal = np.array([-direction[1], direction[0]])
    reach = size_px * (0.25 + 0.6 * amount)  # how far past the box centre the jaws come in
    tip = centre + direction * (size_px * 0.9 - reach)
    far = centre + direction * 2.0 * max(w, h)
    grey = float(rng.uniform(60, 150))
    for side in (-1, 1):
        off = normal * side * size_px * rng.uniform(0.25, 0.45)
        width = size_px * rng.uniform(0.09, 0.16)
        pts = np.array([tip + off - normal * width, tip + off + normal * width,
                        far + off + normal * width, far + off - normal * width], np.float32)
        cv2.fillConvexPoly(canvas, np.round(pts).astype(np.int32), (grey, grey * 1.02, grey * 1.05), cv2.LINE_AA)
        edge = pts[:2].astype(np.int32)
        cv2.line(canvas, tuple(edge[0]), tuple(edge[1]), (grey * 0.5,) * 3, 2, cv2.LINE_AA)
    arm_w = size_px * 0.22
    base = centre + direction * (size_px * 0.9 - reach + size_px * 0.35)
    pts = np.array([base - normal * arm_w, base + normal * arm_w, far + normal * arm_w, far - normal * arm_w],
                   np.float32)
    cv2.fillConvexPoly(canvas, np.round(pts).astype(np.int32), (grey * 0.6,) * 3, cv2.LINE_AA)


# ----------------------------------------------------------------------------- renderer
@functools.lru_cache(maxsize=8)
def _pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Read-only float32 pixel coordinates as broadcastable axes.

    Parameters
    ----------
    h, w : int
        Image height and width in pixels.

    Returns
    -------
    yy, xx : numpy.ndarray
        Row indices of shape ``(h, 1)`` and column indices of shape ``(1, w)``. Elementwise
        expressions broadcast them to ``(h, w)`` and give exactly the values a full
        ``np.mgrid`` grid would, while per-axis terms are evaluated once per row / column.
    """
    yy = np.arange(h, dtype=np.float32)[:, None]
    xx = np.arange(w, dtype=np.float32)[None, :]
    yy.flags.writeable = False
    xx.flags.writeable = False
    return yy, xx


def _blur_shadow(shadow: np.ndarray, sigma: float) -> tuple[np.ndarray, int]:
    """Gaussian blur of a shadow mask, computed on the band of rows it can reach.

    Parameters
    ----------
    shadow : numpy.ndarray
        ``(h, w)`` float32 mask, zero outside the drawn shadow.
    sigma : float
        Gaussian standard deviation in pixels.

    Returns
    -------
    band : numpy.ndarray
        The rows ``row0 : row0 + len(band)`` of ``cv2.GaussianBlur(shadow, (0, 0), sigma)``;
        every other row of that blur is exactly zero. Empty if ``shadow`` is all zero.
    row0 : int
        First image row of ``band``.

    Notes
    -----
    The band keeps the full width and adds more than the kernel radius (at most
    ``4 sigma + 1``) of zero rows on each side that is not an image border, so OpenCV's
    reflected border reads zeros exactly as the full-image filter does and every output value
    is bit-identical.
    """
    rows = np.flatnonzero(shadow.any(axis=1))
    if rows.size == 0:
        return shadow[:0], 0
    margin = int(4 * sigma) + 3
    row0, row1 = max(0, int(rows[0]) - margin), min(shadow.shape[0], int(rows[-1]) + 1 + margin)
    return cv2.GaussianBlur(shadow[row0:row1], (0, 0), sigma), row0


def render_box(class_k: int, seed: int, *, nuisance: str | float = "default",
               size_px: tuple[int, int] = IMAGE_SIZE_PX, label: BoxLabel | None = None,
               nuisance_off: frozenset[str] = frozenset()) -> np.ndarray:
    """Render one photograph of a box of weight class ``class_k``.

    Parameters
    ----------
    class_k : int
        Weight class, 1..5 (mass 0.1 k kg).
    seed : int
        Scene seed; the same ``(class_k, seed, nuisance, size_px)`` always gives the same image.
    nuisance : str or float, default "default"
        Strength of the nuisance variation in [0, 1] or a level name (``none`` 0, ``mild`` 0.25,
        ``default`` 0.5, ``strongest`` 1).
    size_px : (int, int), default (320, 240)
        Image width and height in pixels (each 32..4096).
    label : BoxLabel, optional
        A printed shipping label on the top face (:mod:`models.training.box_label`); None: no
        label, the photo is the same as without the keyword.
    nuisance_off : frozenset of str, default empty
        Diagnostic: nuisance components (:data:`NUISANCE_COMPONENTS`) not applied. Their random
        numbers are still drawn, so the rest of the scene is the same photo; ``angle`` maps the
        elevation drawn into the no-nuisance range, ``size`` drops the distance's spread.

    Returns
    -------
    numpy.ndarray
        ``(height, width, 3)`` uint8 BGR image (OpenCV's channel order), JPEG artefacts included.
    """
    if class_k not in CLASSES:
        raise ValueError(f"class_k must be one of {CLASSES}, got {class_k!r}")
    s = nuisance_strength(nuisance)
    off = frozenset(nuisance_off)
    if not off <= set(NUISANCE_COMPONENTS):
        raise ValueError(f"nuisance_off must name components of {NUISANCE_COMPONENTS}, got {sorted(off)}")
    w_px, h_px = (int(v) for v in size_px)
    if not (32 <= w_px <= 4096 and 32 <= h_px <= 4096):
        raise ValueError(f"size_px must be within 32..4096 per side, got {size_px!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFF, class_k, 0xB0C5]))
    look = _LOOKS[class_k]
    k_scale = w_px / 320.0

    # box geometry (metres)
    edge = rng.uniform(*look.edge_m)
    w_m, d_m = edge * rng.uniform(0.85, 1.2), edge * rng.uniform(0.75, 1.05)
    h_m = edge * rng.uniform(0.6, 0.95)
    # camera: elevation (perspective), azimuth, distance (scale), small aim offset (pose)
    elev_deg = rng.uniform(90 - 35 * s - 5, 90)
    if "angle" in off:  # the same draw, mapped into the no-nuisance range (85..90 degrees)
        elev_deg = 90 - (90 - elev_deg) * 5 / (35 * s + 5)
    elev = math.radians(elev_deg)
    azim = rng.uniform(0, 2 * math.pi)
    dist = rng.uniform(0.72, 0.82)
    spread = 1 + rng.uniform(-0.3, 0.3) * s
    if "size" not in off:
        dist *= spread
    yaw = rng.uniform(0, 2 * math.pi)
    roll = rng.uniform(-math.pi, math.pi)
    target = np.array([0.0, 0.0, h_m]) + np.append(rng.uniform(-0.25, 0.25, 2) * s * edge, 0)
    cam = target + dist * np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
    rot = _look_at(cam, target)
    f_px = 0.9 * w_px
    cx, cy = w_px / 2, h_px / 2
    cy_rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])

    canvas = _background(rng, w_px, h_px)
    # soft shadow cast on the floor, offset away from the light
    light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), 1.0])
    light /= np.linalg.norm(light)
    foot = np.array([[-w_m / 2, -d_m / 2, 0], [w_m / 2, -d_m / 2, 0], [w_m / 2, d_m / 2, 0], [-w_m / 2, d_m / 2, 0]])
    shift = -light[:2] / light[2] * h_m * 0.6
    shadow_pts = _project((foot @ cy_rot.T) * 1.08 + np.append(shift, 0), rot, cam, f_px, cx, cy, roll)
    shadow = np.zeros((h_px, w_px), np.float32)
    cv2.fillConvexPoly(shadow, np.round(cv2.convexHull(shadow_pts)[:, 0]).astype(np.int32), 1.0)
    shadow, row0 = _blur_shadow(shadow, 6 * k_scale)
    darkness = rng.uniform(0.25, 0.5)
    cols = np.flatnonzero(shadow.any(axis=0))
    if cols.size:  # elsewhere the factor is exactly 1
        c0, c1 = int(cols[0]), int(cols[-1]) + 1
        canvas[row0:row0 + shadow.shape[0], c0:c1] *= _per_channel(1 - darkness * shadow[:, c0:c1])

    base = np.array(look.cardboard_bgr[int(rng.integers(len(look.cardboard_bgr)))], np.float32)
    base = base * rng.uniform(0.95, 1.05, 3).astype(np.float32)
    px_per_m = 700.0 * k_scale
    ambient = rng.uniform(0.55, 0.7)
    centre_px = _project(np.array([[0, 0, h_m]]) @ cy_rot.T, rot, cam, f_px, cx, cy, roll)[0]
    for name, normal, corners, tw_m, th_m in _faces(w_m, d_m, h_m):
        n_w = cy_rot @ normal
        c_w = corners @ cy_rot.T
        if float(n_w @ (cam - c_w.mean(axis=0))) <= 1e-6:
            continue
        tex = _face_texture(rng, look, base, name, tw_m, th_m, px_per_m, class_k)
        placed = None
        if label is not None and name == "top":
            label_rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFF, class_k, 0x1ABE1]))
            placed = draw_label(tex, label, label_rng, px_per_m, s, damage="damage" not in off)
        tex *= ambient + (1 - ambient) * max(0.0, float(n_w @ light))
        if placed is not None:
            add_glare(tex, placed, label_rng, s, apply="glare" not in off)
        _paste(canvas, tex, _project(c_w, rot, cam, f_px, cx, cy, roll))

    # partial occlusion by the gripper
    box_px = f_px * edge / dist
    if rng.random() < 0.15 + 0.6 * s:
        _gripper(rng, canvas if "occlusion" not in off else canvas.copy(), centre_px, box_px, rng.uniform(0, 1) * s)

    # lighting: gain, colour cast, gradient, vignette
    gain = 1 + rng.uniform(-0.45, 0.35) * s
    cast = 1 + rng.uniform(-0.2, 0.2, 3).astype(np.float32) * s
    yy, xx = _pixel_grid(h_px, w_px)
    g_ang = rng.uniform(0, 2 * math.pi)
    # Same float32 operations as ``1 + a * (gx + gy)`` and ``1 - b * (vx + vy) * 2`` on full grids;
    # the per-axis terms gx, gy, vx, vy are computed once per column / row, the rest in place.
    grad = (xx / w_px - 0.5) * math.cos(g_ang) + (yy / h_px - 0.5) * math.sin(g_ang)
    grad *= rng.uniform(0, 0.5) * s
    grad += 1
    vig = ((xx - cx) / w_px) ** 2 + ((yy - cy) / h_px) ** 2
    vig *= rng.uniform(0, 0.45) * s
    vig *= 2
    np.subtract(1, vig, out=vig)
    grad *= gain
    grad *= vig
    if "light" not in off:
        canvas *= cv2.merge([grad * cast[0], grad * cast[1], grad * cast[2]])  # grad[..., None] * cast

    # optics and sensor: blur, noise, JPEG
    if rng.random() < 0.5:
        sigma = rng.uniform(0.3, 0.6 + 1.6 * s) * k_scale
        if "blur" not in off:
            canvas = cv2.GaussianBlur(canvas, (0, 0), sigma)
    elif s > 0:
        length = int(round(rng.uniform(1, 1 + 8 * s) * k_scale))
        if length >= 2:
            kern = np.zeros((length, length), np.float32)
            kern[length // 2, :] = 1.0 / length
            centre = (length / 2 - 0.5, length / 2 - 0.5)
            kern = cv2.warpAffine(kern, cv2.getRotationMatrix2D(centre, rng.uniform(0, 180), 1.0), (length, length))
            kern /= max(kern.sum(), 1e-6)
            if "blur" not in off:
                canvas = cv2.filter2D(canvas, -1, kern)
    noise = rng.standard_normal(canvas.shape, dtype=np.float32)
    noise *= np.float32(1.0 + 12 * s)
    if "noise" not in off:
        canvas += noise
    img = np.clip(canvas, 0, 255, out=canvas).astype(np.uint8)
    quality = int(rng.uniform(95 - 70 * s, 98))
    if "jpeg" in off:
        quality = 97
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def write_dataset(out_dir: str | Path, n: int, seed: int, *, nuisance: str | float = "default",
                  fmt: str = "jpg", size_px: tuple[int, int] = IMAGE_SIZE_PX, label_fraction: float = 0.8,
                  mislabel_fraction: float = 0.0,
                  progress: Callable[[Iterable[int]], Iterable[int]] | None = None) -> Path:
    """Render ``n`` box photos into ``out_dir`` and write ``out_dir/labels.csv``.

    Parameters
    ----------
    out_dir : path
        Created if missing. Files are named ``box_00000.jpg`` ...
    n : int
        Number of images (>= 1); classes are balanced and shuffled.
    seed : int
        Set seed; image ``i`` uses :func:`image_seed` ``(seed, i)``.
    nuisance : str or float
        As in :func:`render_box`.
    fmt : {"jpg", "png"}
        Image file format.
    size_px : (int, int)
        Image size.
    label_fraction : float, default 0.8
        Fraction of the boxes carrying a printed shipping label (range [0, 1]).
    mislabel_fraction : float, default 0.0
        Fraction of the labels declaring a wrong weight (another class's, range [0, 1]).
    progress : callable, optional
        Wraps the index iterable (e.g. ``tqdm``).

    Returns
    -------
    Path
        The ``labels.csv`` path. Columns: ``file``, ``class``, ``mass_kg`` (the class's mass),
        ``true_mass_kg`` (the box's: the class's within +-0.045 kg), ``label`` (``present`` or
        ``absent``), ``declared_mass_kg`` (the label's, empty without one) and ``mislabelled``
        (``1`` when the label declares a wrong weight). Image ``i``'s label is
        :func:`parcel_label` ``(seed, i, ...)``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    for what, v in (("label_fraction", label_fraction), ("mislabel_fraction", mislabel_fraction)):
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{what} must be in [0, 1], got {v}")
    if fmt not in ("jpg", "png"):
        raise ValueError(f"fmt must be 'jpg' or 'png', got {fmt!r}")
    strength = nuisance_strength(nuisance)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = dataset_classes(n, seed)
    indices: Iterable[int] = range(n)
    if progress is not None:
        indices = progress(indices)
    rows = []
    for i in indices:
        k = int(labels[i])
        true_kg, label, wrong = parcel_label(seed, i, k, label_fraction=label_fraction,
                                             mislabel_fraction=mislabel_fraction)
        img = render_box(k, image_seed(seed, i), nuisance=strength, size_px=size_px, label=label)
        name = f"box_{i:05d}.{fmt}"
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
        if not cv2.imwrite(str(out / name), img, params):
            raise OSError(f"could not write {out / name}")
        rows.append((name, k, f"{class_mass_kg(k):.1f}", f"{true_kg:.3f}", "absent" if label is None else "present",
                     "" if label is None else f"{label.declared_mass_kg:.3f}", int(wrong)))
    csv_path = out / "labels.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(("file", "class", "mass_kg", "true_mass_kg", "label", "declared_mass_kg", "mislabelled"))
        writer.writerows(rows)
    log.info("wrote %d images and %s", n, csv_path)
    return csv_path
