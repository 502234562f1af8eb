"""The parcel's shipping label: its QR payload, reading it off a photo, and what to fly from it.

Every parcel may carry a printed label whose QR code holds a parcel id and the weight the
warehouse system declared for it. Reading it gives the weight itself, not a weight class; the
CNN stays the fallback for a missing, unreadable or damaged label.

Payload
-------
``P<parcel id>/W<declared mass in grams>``, upper-case, in the QR's alphanumeric mode: e.g.
``P0012345/W0450`` is parcel 12345 declared at 450 g. The id has 1 to 8 digits, the mass 1 to 5
digits (1 g to 99.999 kg). Fourteen characters fit the smallest QR code (version 1, 21 x 21
modules) at error-correction level Q (25 % of the code may be lost). Any other text (another
code, a misread) is not a label: :func:`parse_payload` returns None.

Reading (:func:`read_label`)
----------------------------
A QR decoder (error-corrected, so a decoded payload is the printed one) on, in order, until a
payload parses:

1. crops around the largest bright, roughly square blobs (the label is white paper; its dark
   modules closed into it), enlarged ``upscale`` times with cubic interpolation: at 320 x 240
   a label's modules are 2-3 pixels, below what a detector finds unaided;
2. the gray photo (enlarged ``upscale`` times for zxing-cpp; as it is for OpenCV, whose detector
   takes about ten times longer on the enlarged photo): a label the blob search missed;
3. (``sharpen``, zxing-cpp only) the first crop, enlarged, after an unsharp mask: blurred labels;
4. (``deblur``, zxing-cpp only) the first crop after a Wiener deconvolution for a Gaussian blur,
   then enlarged: one try per ``(sigma, noise-to-signal, enlargement)``; blurred labels again;
5. optionally (``clahe``) the crops after a contrast stretch, for labels in low light or glare.

The decoder (``decoder``): zxing-cpp (``zxingcpp.read_barcodes``, QR only) when installed, else
OpenCV's ``cv2.QRCodeDetector``. Measured on 150 tuning photos per level (seeds 804-809, each
try alone and cumulated, CPU time per labelled photo): at the default nuisance zxing-cpp read 62 %
of the labels off the first crop (OpenCV 44-51 %), 63 % adding the photo, 71 % adding the
sharpened crop, in 2-4 ms (OpenCV's two tries: 18-22 ms); OpenCV after all of zxing-cpp's tries
read none more. At the strongest nuisance 26 % / 29 % / 29 % (OpenCV about 15 %).

At the strongest nuisance the photo's blur is what stops the reader: on 150 tuning photos (seed
807) it read 23 % of the labels with every nuisance on, 61 % with the blur alone switched off,
and within 5 points of 23 % with any other component off (``bench.bench_label_nuisance``). The
Wiener tries (4.) took the first three tries' 91 reads of 400 tuning photos (seeds 805-806) to
111; a second blob, other binarizers, denoising, a 4x enlargement and motion-blur kernels added
0-4 each. On held-out photos (``docs/label.md``) they read 3 and 6 labels of about 250 more at the
strongest nuisance: most of the blurred labels stay unread.

Nothing is guessed: no payload, no reading (None), and the caller falls back to the CNN.

What is flown (:func:`decide_weight`)
-------------------------------------
==========================================  ===============  =====================================
case                                        weight_source    mass flown
==========================================  ===============  =====================================
label read, agrees with the CNN             ``label``        the declared mass
label read, CNN's class more than one       ``label``        the declared mass (``label_conflict``)
class away, CNN below ``conflict_confidence``
label read, CNN's class more than one       ``fallback``     none: conventional DOB
class away, CNN at or above                                  (``label_conflict``; the pull measures
``conflict_confidence``                                      the weight)
no label, CNN at or above its threshold     ``cnn``          the class's mass
no label, CNN below its threshold           ``fallback``     none: conventional DOB
==========================================  ===============  =====================================

"More than one class away": ``|declared - m_cnn| > class_step_kg`` (plus 1 g of rounding),
``m_cnn`` the CNN class's mass. A label within one class of the CNN is flown as declared: the
CNN cannot tell the weight within a class, and its neighbour-class mistakes are its common ones.

Checking the label in the pull (:func:`label_consistent`)
---------------------------------------------------------
The mass the pull measures (``measured_load_n / g``) is consistent with the label when
``|measured - declared| <= max(tolerance_kg, tolerance_fraction * declared)``; defaults 0.05 kg
(half a class) and 10 %, so a label off by more than one class (0.1 kg) is caught whenever the
measurement is within 0.05 kg of the truth.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

__all__ = ["LabelCheck", "LabelCheckParams", "LabelReaderConfig", "LabelReading", "WeightDecision",
           "WeightDecisionParams", "decide_weight", "format_payload", "label_bound_check", "label_consistent",
           "parse_payload", "read_label"]

#: The payload grammar (module docstring).
PAYLOAD_PATTERN = re.compile(r"^P(\d{1,8})/W(\d{1,5})$")
#: Largest parcel id and declared mass the payload can carry.
MAX_PARCEL_ID = 99_999_999
MAX_DECLARED_MASS_G = 99_999


def format_payload(parcel_id: int, declared_mass_kg: float) -> str:
    """The QR text of a label: ``P<id, 7 digits at least>/W<grams, 4 digits at least>``.

    Raises
    ------
    ValueError
        An id outside 0..99999999 or a mass that does not round to 1..99999 g.
    """
    if not (isinstance(parcel_id, (int, np.integer)) and 0 <= int(parcel_id) <= MAX_PARCEL_ID):
        raise ValueError(f"parcel_id must be an integer in 0..{MAX_PARCEL_ID}, got {parcel_id!r}")
    grams = round(float(declared_mass_kg) * 1000.0) if math.isfinite(float(declared_mass_kg)) else -1
    if not 1 <= grams <= MAX_DECLARED_MASS_G:
        raise ValueError(f"declared_mass_kg must round to 1..{MAX_DECLARED_MASS_G} g, got {declared_mass_kg!r}")
    return f"P{int(parcel_id):07d}/W{grams:04d}"


def parse_payload(text: str) -> tuple[int, float] | None:
    """``(parcel id, declared mass in kg)`` of a label's QR text, or None if it is not a label."""
    m = PAYLOAD_PATTERN.match(text.strip()) if isinstance(text, str) else None
    if m is None:
        return None
    grams = int(m.group(2))
    if grams < 1:
        return None
    return int(m.group(1)), grams / 1000.0


@dataclass(frozen=True)
class LabelReaderConfig:
    """How hard :func:`read_label` looks.

    Attributes
    ----------
    upscale : float, default 3.0
        Enlargement of a candidate crop before decoding (1..6).
    max_enlarged_px : int, default 2048
        Longest side of an enlarged crop or photo, pixels (>= 64): a large photo is enlarged less
        (never shrunk), so that a 7000 x 7000 photo's reading does not hold a gigabyte.
    max_candidates : int, default 1
        Bright blobs tried as label crops, largest first (0..8; 0: the whole photo only).
    min_blob_fraction : float, default 0.002
        Smallest blob tried, as a fraction of the photo's area (0..1).
    clahe : bool, default False
        Also try each crop after a CLAHE contrast stretch (one more detector call per crop).
    sharpen : bool, default True
        With zxing-cpp, also try the first crop, enlarged, after an unsharp mask (amount 2, Gaussian
        sigma 3 pixels of the enlarged crop): one more decoder call, about 1 ms.
    decoder : {"auto", "zxing", "opencv"}, default "auto"
        The QR decoder: ``zxing`` (zxing-cpp, the ``zxingcpp`` module), ``opencv``
        (``cv2.QRCodeDetector``), or ``auto``: zxing-cpp when it is installed, else OpenCV.
    deblur : tuple of (float, float, float), default ((1.0, 0.1, 4.0), (1.6, 0.005, 3.0))
        With zxing-cpp, tries on the first crop after a Wiener deconvolution, each
        ``(sigma_px, noise_to_signal, upscale)``: the Gaussian blur's sigma in the photo's pixels
        (0.3..4), the deconvolution's noise-to-signal ratio (1e-4..1), the enlargement after it
        (1..6). About 1-2 ms each, made only when the tries before found no label; ``()``: none.
    """

    upscale: float = 3.0
    max_enlarged_px: int = 2048
    max_candidates: int = 1
    min_blob_fraction: float = 0.002
    clahe: bool = False
    sharpen: bool = True
    decoder: str = "auto"
    deblur: tuple[tuple[float, float, float], ...] = ((1.0, 0.1, 4.0), (1.6, 0.005, 3.0))

    def __post_init__(self) -> None:
        for entry in self.deblur:
            if len(entry) != 3:
                raise ValueError(f"deblur entries must be (sigma_px, noise_to_signal, upscale), got {entry!r}")
            sigma, nsr, up = (float(v) for v in entry)
            if not (0.3 <= sigma <= 4.0 and 1e-4 <= nsr <= 1.0 and 1.0 <= up <= 6.0):
                raise ValueError(f"deblur entry {entry!r} outside sigma 0.3..4 px, noise_to_signal 1e-4..1, "
                                 "upscale 1..6")
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {', '.join(DECODERS)}, got {self.decoder!r}")
        if not 1.0 <= self.upscale <= 6.0:
            raise ValueError(f"upscale must be in [1, 6], got {self.upscale}")
        if not (isinstance(self.max_enlarged_px, int) and self.max_enlarged_px >= 64):
            raise ValueError(f"max_enlarged_px must be an integer >= 64, got {self.max_enlarged_px!r}")
        if not 0 <= self.max_candidates <= 8:
            raise ValueError(f"max_candidates must be in 0..8, got {self.max_candidates}")
        if not 0.0 <= self.min_blob_fraction <= 1.0:
            raise ValueError(f"min_blob_fraction must be in [0, 1], got {self.min_blob_fraction}")


@dataclass(frozen=True)
class LabelReading:
    """A label read off a photo.

    Attributes
    ----------
    text : str
        The QR payload as decoded.
    parcel_id : int
    declared_mass_kg : float
    attempt : str
        Which try found it: ``crop``, ``photo``, ``crop+sharpen``, ``crop+wiener`` or ``crop+clahe``.
    """

    text: str
    parcel_id: int
    declared_mass_kg: float
    attempt: str


def _gray(image: np.ndarray) -> np.ndarray:
    """8-bit gray copy of a decoded OpenCV image (gray, BGR or BGRA; 8/16-bit or float in [0, 1])."""
    from models.image import eight_bit

    img = eight_bit(image)
    if img.ndim == 3:
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(img.shape[2])
        if code is None:
            raise ValueError(f"unsupported number of channels ({img.shape[2]})")
        img = cv2.cvtColor(img, code)
    elif img.ndim != 2:
        raise ValueError(f"unsupported image array (shape {img.shape})")
    return np.ascontiguousarray(img)


def _label_crops(gray: np.ndarray, config: LabelReaderConfig) -> list[np.ndarray]:
    """Crops around the largest bright blobs (the label's paper), each with a margin."""
    h, w = gray.shape
    _, bright = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    # close the dark modules into the paper, so the code is one blob
    k = max(3, int(round(min(h, w) / 40)) | 1)
    bright = cv2.morphologyEx(bright, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    n, _, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8)
    min_area = config.min_blob_fraction * h * w
    blobs = sorted((s for s in stats[1:] if s[cv2.CC_STAT_AREA] >= min_area
                    and 0.25 <= s[cv2.CC_STAT_WIDTH] / max(1, s[cv2.CC_STAT_HEIGHT]) <= 4.0),
                   key=lambda s: -int(s[cv2.CC_STAT_AREA]))
    crops = []
    for s in blobs[:config.max_candidates]:
        x, y, bw, bh = (int(s[i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                            cv2.CC_STAT_HEIGHT))
        m = max(4, int(0.15 * max(bw, bh)))
        crops.append(gray[max(0, y - m):min(h, y + bh + m), max(0, x - m):min(w, x + bw + m)])
    return crops


#: The QR decoders :class:`LabelReaderConfig` can name.
DECODERS = ("auto", "zxing", "opencv")


def _opencv_texts(detector: Any, gray: np.ndarray) -> list[str]:
    try:
        text, _points, _ = detector.detectAndDecode(gray)
    except cv2.error:  # degenerate geometry inside the detector: no code here
        return []
    return [text] if text else []


def _zxing_texts(zxingcpp: Any, gray: np.ndarray) -> list[str]:
    try:
        found = zxingcpp.read_barcodes(np.ascontiguousarray(gray), formats=zxingcpp.BarcodeFormat.QRCode)
    except (ValueError, RuntimeError):  # an image the decoder cannot take: no code here
        return []
    return [r.text for r in found if r.text]


_DECODER: dict[str, Any] = {}


def _decoder(name: str) -> tuple[str, Any]:
    """``(kind, decoder)`` of a :data:`DECODERS` name: ``("zxing", module)`` or ``("opencv", detector)``.

    Raises
    ------
    ValueError
        ``zxing`` asked for but zxing-cpp is not installed.
    """
    if name in ("auto", "zxing") and "zxing" not in _DECODER:
        try:
            import zxingcpp
        except ImportError:
            if name == "zxing":
                raise ValueError("the zxing decoder needs zxing-cpp (pip install zxing-cpp)") from None
        else:
            _DECODER["zxing"] = zxingcpp
    if name in ("auto", "zxing") and "zxing" in _DECODER:
        return "zxing", _DECODER["zxing"]
    if "opencv" not in _DECODER:
        _DECODER["opencv"] = cv2.QRCodeDetector()
    return "opencv", _DECODER["opencv"]


@functools.lru_cache(maxsize=16)
def _wiener_kernel(sigma_px: float, noise_to_signal: float) -> np.ndarray:
    """The spatial impulse response of the Wiener deconvolution filter for a Gaussian blur of
    ``sigma_px``: ``conj(H) / (|H|^2 + noise_to_signal)`` on a 64 x 64 grid, its centre
    ``(12 sigma + 9)`` pixels square kept (read-only float32; for sigma 1 to 1.6 px and
    noise-to-signal 0.005 to 0.1 what is cut off is below 1e-3 of the peak)."""
    n = 64
    ax = np.fft.fftfreq(n)
    h1 = np.exp(-2.0 * (math.pi * sigma_px * ax) ** 2)         # the Gaussian's transfer function, per axis
    h = np.outer(h1, h1)
    kernel = np.fft.fftshift(np.real(np.fft.ifft2(h / (h * h + noise_to_signal))))
    half = min(n // 2 - 1, int(math.ceil(6.0 * sigma_px)) + 4)
    out = kernel[n // 2 - half:n // 2 + half + 1, n // 2 - half:n // 2 + half + 1].astype(np.float32)
    out.flags.writeable = False
    return out


def _wiener(gray: np.ndarray, sigma_px: float, noise_to_signal: float) -> np.ndarray:
    """Wiener deconvolution of an 8-bit image for a Gaussian blur of ``sigma_px`` (its spatial
    kernel, :func:`_wiener_kernel`, edges reflected), clipped to 8 bits."""
    out = cv2.filter2D(gray.astype(np.float32), -1, _wiener_kernel(float(sigma_px), float(noise_to_signal)),
                       borderType=cv2.BORDER_REFLECT)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _unsharp(gray: np.ndarray, amount: float = 2.0, sigma_px: float = 3.0) -> np.ndarray:
    """``gray + amount (gray - blur(gray))``, clipped to 8 bits (an unsharp mask)."""
    return cv2.addWeighted(gray, 1.0 + amount, cv2.GaussianBlur(gray, (0, 0), sigma_px), -amount, 0.0)


def read_label(image: np.ndarray, config: LabelReaderConfig | None = None) -> LabelReading | None:
    """Read the parcel's label off one decoded photo (module docstring, "Reading").

    Parameters
    ----------
    image : numpy.ndarray
        Decoded OpenCV image: ``(H, W)`` gray, ``(H, W, 3)`` BGR or ``(H, W, 4)`` BGRA; uint8,
        uint16 or float in [0, 1].
    config : LabelReaderConfig, optional

    Returns
    -------
    LabelReading or None
        None when no label payload could be decoded (none, unreadable, damaged beyond the
        code's error correction, or a code that is not a label).

    Raises
    ------
    ValueError
        An array that is not an image (shape, channels, pixel type).
    """
    config = config if config is not None else LabelReaderConfig()
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3) or image.size == 0:
        raise ValueError(f"unsupported image array (shape {getattr(image, 'shape', None)})")
    gray = _gray(image)
    if min(gray.shape) < 8:
        return None
    kind, dec = _decoder(config.decoder)
    texts = (lambda img: _zxing_texts(dec, img)) if kind == "zxing" else (lambda img: _opencv_texts(dec, img))

    def enlarged(img: np.ndarray, upscale: float = config.upscale) -> np.ndarray:
        factor = min(upscale, config.max_enlarged_px / max(img.shape[:2]))
        if factor <= 1.0:
            return img
        return cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_CUBIC)

    raw_crops = _label_crops(gray, config) if config.max_candidates else []
    crops = [enlarged(crop) for crop in raw_crops]
    # lazily: each try is made only if the ones before it found nothing
    tries: list[tuple[str, Any]] = [("crop", lambda c=c: c) for c in crops]
    tries.append(("photo", (lambda: enlarged(gray)) if kind == "zxing" and config.upscale > 1.0 else (lambda: gray)))
    if kind == "zxing" and config.sharpen and crops:
        tries.append(("crop+sharpen", lambda: _unsharp(crops[0])))
    if kind == "zxing" and raw_crops:
        tries += [("crop+wiener", lambda sigma=float(sg), nsr=float(ns), up=float(u):
                   enlarged(_wiener(raw_crops[0], sigma, nsr), up)) for sg, ns, u in config.deblur]
    if config.clahe:
        clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4))
        tries += [("crop+clahe", lambda c=c: clahe.apply(c)) for c in crops]
    for name, make in tries:
        for text in texts(make()):
            parsed = parse_payload(text)
            if parsed is not None:
                return LabelReading(text=text, parcel_id=parsed[0], declared_mass_kg=parsed[1], attempt=name)
    return None


# ----------------------------------------------------------------------------- what is flown
@dataclass(frozen=True)
class WeightDecisionParams:
    """The rule of :func:`decide_weight` (module docstring, "What is flown").

    Attributes
    ----------
    class_step_kg : float, default 0.1
        Mass between neighbouring weight classes (kg, > 0).
    conflict_confidence : float, default 0.9
        CNN confidence at or above which a conflicting label is not flown (range [0, 1]).
    """

    class_step_kg: float = 0.1
    conflict_confidence: float = 0.9

    def __post_init__(self) -> None:
        if not (math.isfinite(self.class_step_kg) and self.class_step_kg > 0):
            raise ValueError(f"class_step_kg must be positive, got {self.class_step_kg}")
        if not 0.0 <= self.conflict_confidence <= 1.0:
            raise ValueError(f"conflict_confidence must be in [0, 1], got {self.conflict_confidence}")


@dataclass(frozen=True)
class WeightDecision:
    """What is flown: ``weight_source`` (``label`` | ``cnn`` | ``fallback``), ``mass_kg`` (the mass
    flown: the declared mass or the CNN class's; for ``fallback`` the best guess reported, flown
    by nobody) and whether label and CNN conflict."""

    weight_source: str
    mass_kg: float
    label_conflict: bool

    @property
    def fallback(self) -> bool:
        """True when no feed-forward should be flown (conventional DOB)."""
        return self.weight_source == "fallback"


def decide_weight(label: LabelReading | None, cnn_mass_kg: float, cnn_confidence: float, cnn_fallback: bool,
                  params: WeightDecisionParams | None = None) -> WeightDecision:
    """The documented rule (module docstring, "What is flown") from a label reading (or None) and
    the CNN's class mass, confidence and own fallback flag."""
    p = params if params is not None else WeightDecisionParams()
    if label is None:
        return WeightDecision("fallback" if cnn_fallback else "cnn", float(cnn_mass_kg), False)
    conflict = abs(label.declared_mass_kg - float(cnn_mass_kg)) > p.class_step_kg + 1e-3
    if conflict and cnn_confidence >= p.conflict_confidence:
        return WeightDecision("fallback", label.declared_mass_kg, True)
    return WeightDecision("label", label.declared_mass_kg, conflict)


# ----------------------------------------------------------------------------- the pull's check
@dataclass(frozen=True)
class LabelCheckParams:
    """Tolerances of :func:`label_consistent`.

    Attributes
    ----------
    tolerance_kg : float, default 0.05
        Absolute mass tolerance (kg, >= 0): half a weight class.
    tolerance_fraction : float, default 0.10
        Relative tolerance, of the declared mass (range [0, 1]).
    gravity_m_s2 : float, default 9.81
        Turns the measured load into a mass (m/s^2, > 0).
    """

    tolerance_kg: float = 0.05
    tolerance_fraction: float = 0.10
    gravity_m_s2: float = 9.81

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tolerance_kg) and self.tolerance_kg >= 0):
            raise ValueError(f"tolerance_kg must be >= 0, got {self.tolerance_kg}")
        if not 0.0 <= self.tolerance_fraction <= 1.0:
            raise ValueError(f"tolerance_fraction must be in [0, 1], got {self.tolerance_fraction}")
        if not (math.isfinite(self.gravity_m_s2) and self.gravity_m_s2 > 0):
            raise ValueError(f"gravity_m_s2 must be positive, got {self.gravity_m_s2}")

    def tolerance_for(self, declared_mass_kg: float) -> float:
        """The tolerance for a declared mass: ``max(tolerance_kg, tolerance_fraction x declared)``, kg."""
        return max(self.tolerance_kg, self.tolerance_fraction * float(declared_mass_kg))


@dataclass(frozen=True)
class LabelCheck:
    """The pull's verdict on a label: ``consistent``, the ``measured_mass_kg``, the
    ``error_kg = measured - declared`` and the ``tolerance_kg`` applied.

    ``bound`` says what the measurement is: ``"value"`` (the box's weight, measured hanging free:
    :func:`label_consistent`), ``"at_least"`` or ``"at_most"`` (a bound on it, measured before the box
    hung free: :func:`label_bound_check`).
    """

    consistent: bool
    measured_mass_kg: float
    error_kg: float
    tolerance_kg: float
    bound: str = "value"


def _checked_pair(declared_mass_kg: float, measured: float, measured_name: str) -> tuple[float, float]:
    """The declared mass (positive, finite) and a measurement (finite) as floats, or a ValueError."""
    declared, value = float(declared_mass_kg), float(measured)
    if not (math.isfinite(declared) and declared > 0):
        raise ValueError(f"declared_mass_kg must be a positive number, got {declared_mass_kg!r}")
    if not math.isfinite(value):
        raise ValueError(f"{measured_name} must be a finite number, got {measured!r}")
    return declared, value


def label_consistent(declared_mass_kg: float, measured_load_n: float,
                     params: LabelCheckParams | None = None) -> LabelCheck:
    """Whether the load the pull measured agrees with the label (module docstring, "Checking").

    Parameters
    ----------
    declared_mass_kg : float
        The label's mass (kg, > 0).
    measured_load_n : float
        The box's weight as the pull measured it once the box hangs free (N, >= 0: gravity's
        direction; a negative reading is taken as 0).
    params : LabelCheckParams, optional

    Raises
    ------
    ValueError
        A declared mass that is not positive and finite, or a measured load that is not finite.
    """
    p = params if params is not None else LabelCheckParams()
    declared, load = _checked_pair(declared_mass_kg, measured_load_n, "measured_load_n")
    measured = max(0.0, load) / p.gravity_m_s2
    tol = p.tolerance_for(declared)
    err = measured - declared
    return LabelCheck(consistent=abs(err) <= tol, measured_mass_kg=measured, error_kg=err, tolerance_kg=tol)


def label_bound_check(declared_mass_kg: float, bound_kg: float, bound: str,
                      params: LabelCheckParams | None = None, margin_kg: float = 0.0) -> LabelCheck | None:
    """An early verdict from a bound on the box's mass: a refusal, or None (no verdict yet).

    Before the box hangs free the pull cannot measure its weight, only bound it: a load the
    gripper already carries while the shelf still holds the box is at most the box's weight
    (``bound = "at_least"``: the box weighs at least ``bound_kg``), and the pull force at which the
    box left its shelf is at least its weight (``"at_most"``). A bound that contradicts the label
    by more than the tolerance of :func:`label_consistent` plus ``margin_kg`` refuses it now; one
    that does not says nothing (the check on the hanging box decides later).

    Parameters
    ----------
    declared_mass_kg : float
        The label's mass (kg, > 0).
    bound_kg : float
        The bound, kg (finite; a negative one is taken as 0).
    bound : {"at_least", "at_most"}
    params : LabelCheckParams, optional
    margin_kg : float
        Added to the tolerance for the bound's own measurement error (kg, >= 0). Default 0.

    Returns
    -------
    LabelCheck or None
        A refusing check (``consistent`` false, ``bound`` set), or None.

    Raises
    ------
    ValueError
        A declared mass that is not positive and finite, a bound that is not finite, an unknown
        ``bound`` or a negative margin.
    """
    p = params if params is not None else LabelCheckParams()
    declared, value = _checked_pair(declared_mass_kg, bound_kg, "bound_kg")
    if bound not in ("at_least", "at_most"):
        raise ValueError(f"bound must be at_least or at_most, got {bound!r}")
    if not (math.isfinite(margin_kg) and margin_kg >= 0.0):
        raise ValueError(f"margin_kg must be >= 0, got {margin_kg!r}")
    value = max(0.0, value)
    tol = p.tolerance_for(declared) + float(margin_kg)
    err = value - declared
    wrong = err > tol if bound == "at_least" else err < -tol
    return LabelCheck(consistent=False, measured_mass_kg=value, error_kg=err, tolerance_kg=tol, bound=bound) if wrong else None
