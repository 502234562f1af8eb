"""The parcel's printed shipping label, as the renderer pastes it on a box's top face.

A label is white paper carrying the QR code of :func:`companion.perception.label.format_payload`
(parcel id and declared mass in grams; version 1, error correction Q, encoded by OpenCV's
``cv2.QRCodeEncoder``) above a strip of human-readable print (the id and the declared weight).

Placement and size, as a label applied for a camera that reads it from the drone's hover height:

* the code's side (its quiet zone included) is ``0.70 x`` the top face's shorter edge, clipped
  to 0.08..0.22 m, the label 1.3 times as long (a strip of print below the code); it leaves the
  tape, stickers and straps visible at its sides (a 0.22 m code on a 0.40 m box, 0.11 m on a
  0.16 m mailer). A real 10 x 15 cm shipping label's 3-4 cm code would be 10-15 pixels in a
  320 x 240 photo from the hover height, below what any decoder reads: a label meant for the
  drone's camera is this large (its modules are 2-3 pixels);
* it is placed at a random spot of the top face where it fits, turned by a multiple of 90 degrees
  plus up to +-12 degrees (applied by hand).

Nuisance of its own (scaled by the photo's nuisance strength ``s``; the photo's blur, skew,
light, occlusion by the gripper, noise and JPEG apply on top, as to the rest of the box):

* glare: with probability ``0.6 s`` a specular spot (Gaussian, 0.15-0.35 of the code wide) of up to
  ``160 s`` grey levels added on the label after the face's shading;
* damage: with probability ``0.25 s`` a scuff (two to four strokes one to two modules wide, dark or
  light) or a torn corner (a triangle of the code gone to cardboard).

Everything is drawn from the label's own random stream, so a photo without a label is the
same photo, to the bit, as before labels existed, and a labelled one differs only by the label.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.perception.label import format_payload

__all__ = ["MASS_SPREAD_KG", "BoxLabel", "LabelPlacement", "add_glare", "draw_label", "draw_parcel", "qr_modules"]

_PAPER_BGR = (242.0, 244.0, 246.0)
_INK_BGR = (28.0, 28.0, 30.0)
#: Quiet zone added around the encoder's own 2-module border, modules (4 in all, as the standard asks).
_EXTRA_QUIET = 2
#: The code's side as a fraction of the top face's shorter edge, and its limits (m).
_SIDE_FRACTION = 0.70
_MIN_SIDE_M, _MAX_SIDE_M = 0.08, 0.22
#: In-class spread of a rendered box's true mass around its class's mass (kg, +-).
MASS_SPREAD_KG = 0.045


@dataclass(frozen=True)
class BoxLabel:
    """What a label says: the ``parcel_id`` and the ``declared_mass_kg`` (kg; may be wrong)."""

    parcel_id: int
    declared_mass_kg: float

    @property
    def payload(self) -> str:
        """The QR text (:func:`companion.perception.label.format_payload`)."""
        return format_payload(self.parcel_id, self.declared_mass_kg)


@dataclass(frozen=True)
class LabelPlacement:
    """Where :func:`draw_label` put the code on the texture: centre and side (texture pixels)."""

    cx_px: float
    cy_px: float
    side_px: float


@functools.lru_cache(maxsize=256)
def qr_modules(payload: str) -> np.ndarray:
    """The QR code of ``payload`` as a read-only uint8 matrix (0 dark, 255 light), one pixel per
    module, with a 4-module quiet zone (version 1, level Q, alphanumeric: 29 x 29 for a label)."""
    params = cv2.QRCodeEncoder_Params()
    params.version = 1
    params.correction_level = cv2.QRCODE_ENCODER_CORRECT_LEVEL_Q
    params.mode = cv2.QRCODE_ENCODER_MODE_ALPHANUMERIC
    code = cv2.QRCodeEncoder_create(params).encode(payload)
    if code is None or code.size == 0:  # pragma: no cover - every label payload fits version 1-Q
        raise ValueError(f"cannot encode {payload!r} as a version-1 QR code")
    code = cv2.copyMakeBorder(code, _EXTRA_QUIET, _EXTRA_QUIET, _EXTRA_QUIET, _EXTRA_QUIET,
                              cv2.BORDER_CONSTANT, value=255)
    code.flags.writeable = False
    return code


def _label_image(label: BoxLabel, side_px: int, rng: np.random.Generator, strength: float,
                 damage: bool = True) -> np.ndarray:
    """The label (float32 BGR, ``1.3 side`` tall, ``side`` wide): code on top, print below, damage
    (drawn from ``rng`` either way; with ``damage`` False onto a discarded copy)."""
    code = qr_modules(label.payload)
    n = code.shape[0]
    fine = cv2.resize(code, (n * 8, n * 8), interpolation=cv2.INTER_NEAREST)
    img_code = cv2.resize(fine, (side_px, side_px), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    h = int(round(side_px * 1.3))
    out = np.empty((h, side_px, 3), np.float32)
    out[:] = _PAPER_BGR
    ink = np.asarray(_INK_BGR, np.float32)
    paper = np.asarray(_PAPER_BGR, np.float32)
    out[:side_px] = paper * img_code[..., None] + ink * (1 - img_code[..., None])
    strip = np.zeros((h - side_px, side_px), np.uint8)
    for i, text in enumerate((f"#{label.parcel_id:07d}", f"{label.declared_mass_kg:.3f} KG")):
        scale = max(0.2, side_px / 260.0)
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        y = int((i + 0.5) * strip.shape[0] / 2 + th / 2)
        cv2.putText(strip, text, (max(0, (side_px - tw) // 2), y), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, 1,
                    cv2.LINE_AA)
    a = strip.astype(np.float32)[..., None] / 255.0
    out[side_px:] = out[side_px:] * (1 - a) + ink * a
    module = side_px / n
    marked = out if damage else out.copy()  # the damage's draws are made either way
    if rng.random() < 0.25 * strength:  # damage
        if rng.random() < 0.5:  # scuff strokes across the code
            for _ in range(int(rng.integers(2, 5))):
                p0 = rng.uniform(0.15, 0.85, 2) * side_px
                ang = rng.uniform(0, math.pi)
                d = np.array([math.cos(ang), math.sin(ang)]) * side_px * rng.uniform(0.15, 0.4)
                colour = _INK_BGR if rng.random() < 0.5 else _PAPER_BGR
                cv2.line(marked, tuple(int(v) for v in p0 - d), tuple(int(v) for v in p0 + d), colour,
                         max(1, int(round(module * rng.uniform(1.0, 2.0)))), cv2.LINE_AA)
        else:  # a torn corner
            c = int(rng.integers(4))
            cut = side_px * rng.uniform(0.15, 0.3)
            corner = np.array([[0, 0], [side_px, 0], [side_px, side_px], [0, side_px]], np.float32)[c]
            inward = np.sign(np.array([side_px / 2, side_px / 2]) - corner)
            tri = np.array([corner, corner + [inward[0] * cut, 0], corner + [0, inward[1] * cut]], np.int32)
            cv2.fillConvexPoly(marked, tri, (-1.0, -1.0, -1.0))  # marked: the face shows through
    return out


def draw_label(tex: np.ndarray, label: BoxLabel, rng: np.random.Generator, px_per_m: float,
               strength: float, damage: bool = True) -> LabelPlacement:
    """Paste ``label`` on a top-face texture ``tex`` (float32 BGR, in place; module docstring).

    Parameters
    ----------
    tex : numpy.ndarray
        The face texture, ``(th, tw, 3)`` float32, drawn at ``px_per_m`` pixels per metre.
    label : BoxLabel
    rng : numpy.random.Generator
        The label's own random stream.
    px_per_m : float
        Texture resolution.
    strength : float
        Nuisance strength in [0, 1].
    damage : bool, default True
        Diagnostic: False draws the damage's random numbers but leaves the label undamaged.

    Returns
    -------
    LabelPlacement
        Where the code went (for :func:`add_glare`).
    """
    th, tw = tex.shape[:2]
    side_m = min(_MAX_SIDE_M, max(_MIN_SIDE_M, _SIDE_FRACTION * min(th, tw) / px_per_m))
    side = max(12, int(round(side_m * px_per_m)))
    img = _label_image(label, side, rng, strength, damage=damage)
    lh, lw = img.shape[:2]
    angle = 90.0 * int(rng.integers(4)) + rng.uniform(-12.0, 12.0)
    rad = math.radians(angle)
    bw = abs(lw * math.cos(rad)) + abs(lh * math.sin(rad))
    bh = abs(lw * math.sin(rad)) + abs(lh * math.cos(rad))
    cx = rng.uniform(bw / 2, tw - bw / 2) if bw < tw else tw / 2
    cy = rng.uniform(bh / 2, th - bh / 2) if bh < th else th / 2
    m = cv2.getRotationMatrix2D((lw / 2, lh / 2), angle, 1.0)
    m[:, 2] += (cx - lw / 2, cy - lh / 2)
    mask_src = np.where(img[..., 0] < 0, 0.0, 1.0).astype(np.float32)
    warped = cv2.warpAffine(img, m, (tw, th), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0))
    mask = cv2.warpAffine(mask_src, m, (tw, th), flags=cv2.INTER_LINEAR, borderValue=0)
    tex *= (1 - mask)[..., None]
    tex += np.maximum(warped, 0) * mask[..., None]
    code_centre = m @ np.array([lw / 2, side / 2, 1.0])
    return LabelPlacement(float(code_centre[0]), float(code_centre[1]), float(side))


def add_glare(tex: np.ndarray, where: LabelPlacement, rng: np.random.Generator, strength: float,
              apply: bool = True) -> None:
    """A specular spot on the label (in place, after shading; module docstring). Draws its random
    numbers whatever the outcome, so the label's stream is consumed the same way; ``apply`` False
    (a diagnostic) draws them and adds nothing."""
    hit, u, v, width, amp = rng.random(), rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(0.15, 0.35), \
        rng.uniform(0.4, 1.0)
    if hit >= 0.6 * strength or not apply:
        return
    th, tw = tex.shape[:2]
    sigma = max(1.0, width * where.side_px)
    yy, xx = np.mgrid[0:th, 0:tw].astype(np.float32)
    x0, y0 = where.cx_px + u * where.side_px, where.cy_px + v * where.side_px
    spot = np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * sigma * sigma)) * (160.0 * strength * amp)
    tex += spot[..., None]


def draw_parcel(seed_words: tuple[int, ...], class_k: int, class_step_kg: float, n_classes: int, *,
                label_fraction: float, mislabel_fraction: float, true_mass_kg: float | None = None,
                declared: str = "truth") -> tuple[float, BoxLabel | None, bool]:
    """One parcel's true mass, label and whether the label lies, from its own random stream.

    Parameters
    ----------
    seed_words : tuple of int
        Seeds the stream (e.g. ``(set seed, image index)``); the draws do not depend on the fractions.
    class_k : int
        The box's weight class (1..n_classes).
    class_step_kg : float
        Mass per class (kg): class ``k`` weighs ``k class_step_kg``.
    n_classes : int
    label_fraction : float
        Probability that the box carries a label (range [0, 1]).
    mislabel_fraction : float
        Probability that a label declares a wrong weight (range [0, 1]): the true mass moved to
        another class, drawn uniformly (so off by one to four classes).
    true_mass_kg : float, optional
        The true mass; default: the class's mass plus a uniform in-class offset of up to
        :data:`MASS_SPREAD_KG`, to the gram.
    declared : {"truth", "random"}
        ``random`` (training sets): every label declares a uniformly drawn class's mass, so the
        label says nothing about the class the network must learn.

    Returns
    -------
    (true_mass_kg, label or None, mislabelled)
    """
    for name, v in (("label_fraction", label_fraction), ("mislabel_fraction", mislabel_fraction)):
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {v}")
    if declared not in ("truth", "random"):
        raise ValueError(f"declared must be 'truth' or 'random', got {declared!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(w) & 0xFFFFFFFF for w in seed_words] + [0x1ABE1]))
    u_label, u_wrong, offset = rng.random(), rng.random(), rng.uniform(-MASS_SPREAD_KG, MASS_SPREAD_KG)
    other = int(rng.integers(1, n_classes))  # 1..n-1 classes away, cyclically
    random_class = int(rng.integers(1, n_classes + 1))
    parcel_id = int(rng.integers(0, 10_000_000))
    mass = round(class_step_kg * class_k + offset, 3) if true_mass_kg is None else float(true_mass_kg)
    if u_label >= label_fraction:
        return mass, None, False
    wrong = u_wrong < mislabel_fraction
    if declared == "random":
        declared_kg, wrong = round(class_step_kg * random_class + offset, 3), random_class != class_k
    elif wrong:
        wrong_class = (class_k - 1 + other) % n_classes + 1
        declared_kg = round(mass + class_step_kg * (wrong_class - class_k), 3)
    else:
        declared_kg = round(mass, 3)  # the label prints grams
    return mass, BoxLabel(parcel_id, max(0.001, declared_kg)), wrong
