"""Blood volume from endoscope images (paper §IV-B): HSV segmentation and a Beer–Lambert depth calibration.

**Segmentation.** A pixel is blood when its hue lies in one of the hue ranges (OpenCV units: hue 0–179, so red,
which wraps around hue 0, takes two ranges, e.g. 0–10 and 170–179) and its saturation and value lie within their
bounds (0–255). The thresholds are set by hand, as in the paper, and stored in the calibration. Two additions
(issue 17 item 7; both on by default, ``Calibration.margin_px`` and ``Calibration.highlights``):

* *thin margins*: where blood thins out to nothing, its rim is too pale for the saturation threshold (below
  ≈ 0.03 cm for the defaults). The mask grows from the HSV blood, by hysteresis, through neighbouring pixels whose
  depth read with the blood's colour (below) is at least ``MARGIN_ABSORBANCE`` in the most attenuated channel, up
  to ``margin_px`` pixels (default 6). Such pixels hold little depth, so counting a few too many costs little;
* *specular highlights*: the wet surface reflects the light as near-white blobs that read as "no blood" (and their
  blended rims as too shallow blood). A highlight is a group of pixels brighter than the tissue under them in
  every channel (by ``HIGHLIGHT_GAIN``) or near white, with at least ``HIGHLIGHT_BLOOD_SHARE`` of its surroundings
  blood; it is grown by ``HIGHLIGHT_RIM_PX`` and counted as blood. Its rim pixels that are only slightly whitened
  are *unmixed* (blood mixed with white, ``I = (1 − α) I0 e^{−μ d} + 255 α``, d and α fitted per pixel); the rest
  takes a quadric fitted to the depth of the blood in a ring around it (the pool's own curvature).

**Background I0.** Light that crosses blood of depth d is attenuated per channel c by Beer–Lambert,
``I_c = I0_c · exp(−μ_c · d)``, I0 the tissue under the blood. With ``Calibration.local_background`` (default) I0
is estimated per pixel from the image's own tissue around the blood (the pixels farther than margin_px +
``GUARD_PX`` from it): a robust least-squares quadric in ln I per channel carries the lighting (vignetting,
gradients), and the tissue's own deviations from it, smoothed by ``BACKGROUND_SIGMA``, are carried under the blood
by push-pull interpolation (a pyramid of the tissue's values pushed down and pulled up where no tissue is seen).
This follows uneven lighting and tissue-colour variation that one global I0 cannot. Where the image holds less
than ``MIN_TISSUE_SHARE`` of tissue, the calibration's global I0 is used (``Calibration.background``: the median
of the calibration images' tissue, or of an image of the empty cavity if one was given).

**Depth.** Each channel reads an absorbance ``a_c = ln(I0_c / I_c)``; the absorbances are smoothed by a Gaussian of
``smooth`` pixels (default 1; 0: off; the mean of ln I is unbiased where the depth varies, the log of a smoothed
intensity is not), and the depth solves ``a_c = μ_c · d + δ`` by weighted least squares over the channels, where δ
is the error of ln I0 common to the channels (the tissue under the blood brighter or darker than estimated), with
a prior of the spread the tissue shows around its estimate. So where two channels see the blood, its depth comes
from its colour rather than its darkness, which a wrong brightness of I0 does not bias. A channel weighs
``1 / var(a_c)``: var = (PIXEL_NOISE / I_c)² + (BLACK_LEVEL · (1/I_c − 1/I0_c))², the pixel noise and an unknown
black-level offset (veiling glare, the sensor's black level), which errs most the channels that blood makes dark;
a channel the sensor clipped (below 2 or above 253) weighs nothing. Depths are clipped at 0. With a global I0 (and
δ = 0) this is the inverse-variance mean of the channels' ``a_c / μ_c``.

**Calibration** fits the μ_c from images of known volumes, with the same segmentation, I0 and depth, in two
stages:

1. the *ratios* μ_c : μ_ref are a colour property and need no volumes: over the (HSV) blood pixels where both
   channels are measurable, ``ln(I0_c/I_c)`` is proportional to ``ln(I0_ref/I_ref)``, fitted by least squares
   through 0;
2. one common scale, fitted by least squares so that ``Σ_blood depth · pixel_area`` matches the known volumes.

**Volume** = Σ over blood pixels of depth × pixel area: depth in cm and area in cm² per pixel give cm³ = ml.

Images are read by OpenCV (BGR order); every array here is BGR too. Calibration files are JSON, version 2;
version 1 files (written before the margins, highlights and local I0) still load, with those three switched off.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

CHANNELS = ("B", "G", "R")
"""Channel order of the images and of every per-channel value (OpenCV's BGR)."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
"""Files a folder of frames may hold (others are ignored)."""

CLIP_LOW, CLIP_HIGH = 2, 253
"""A channel value outside [CLIP_LOW, CLIP_HIGH] is taken as clipped by the sensor and not used for depth."""

UNREADABLE_SHARE = 0.5
"""An image more than this share of whose pixels show nothing (``unreadable``) is not read: its volume would be of
the rest only (``volume_curve`` leaves its volume out; ``estimate`` says so)."""

SMOOTH = 1.0
"""Default Gaussian smoothing of an image before segmentation and depth [pixels, σ]."""

MARGIN_PX = 6
"""Default reach of the thin margins grown around the HSV blood [pixels] (``Calibration.margin_px``)."""
MARGIN_ABSORBANCE = 0.02
"""A margin pixel reads at least this absorbance, ln(I0 / I), in the channel blood attenuates most (its depth times
that channel's μ, read with the blood's colour, so the tissue's texture does not pass)."""
MARGIN_PALE = 0.2
"""A margin pixel reading more than this absorbance (darker than a pale rim) is taken only where its colour, with
the tissue's brightness under it left free (``FREE_BRIGHTNESS``), still reads as blood."""
FREE_BRIGHTNESS = 1.0e3
"""The spread of ln I0 that leaves the brightness free in the depth's fit (``_combined_depth``'s ``spread``)."""
GUARD_PX = 3
"""Tissue used for the local I0 keeps this far (beyond the margins' reach) from the blood [pixels]."""
MIN_TISSUE_SHARE = 0.02
"""With less of the image left as tissue, the local I0 falls back to the calibration's."""
BACKGROUND_SIGMA = 6.0
"""Reach of the tissue's own small-scale deviations in the local I0 [pixels, Gaussian σ]."""
HIGHLIGHT_GAIN = 1.12
"""A highlight's core is brighter than the tissue under it by this factor in every channel…"""
HIGHLIGHT_WHITE = 235
"""…or where every channel is at least this bright (near white: the tissue's I0 may be close to 255)."""
HIGHLIGHT_RIM_PX = 4
"""A highlight's blended rim, counted with it [pixels]."""
UNMIX_MAX_ALPHA = 0.15
"""A highlight pixel whiter than this share is not unmixed but filled from its neighbours."""
UNMIX_MAX_ABSORBANCE = 25.0
"""Deepest blood the unmixing considers: this absorbance in the most attenuated channel."""
UNMIX_STEPS = 401
"""Depths tried by the unmixing, evenly spaced from 0."""
FILL_RING_PX = 4
"""Width of the ring of blood around a highlight whose depth fills it [pixels]."""
HIGHLIGHT_BLOOD_SHARE = 0.4
"""A highlight counts as on blood when at least this share of the ring around it is blood."""

PIXEL_NOISE = 2.0
"""Pixel noise assumed when weighing the channels [counts]."""
BLACK_LEVEL = 3.0
"""Uncertainty of the black level [counts]: an unknown offset b common to a pixel and its I0 (veiling glare, the
sensor's black level) errs ln(I0 / I) by b (1/I − 1/I0), most in the channels that blood makes dark."""
MIN_SPREAD = 0.005
"""Least relative uncertainty of a local I0 (its spread measured on the tissue, but never below this)."""

CALIBRATION_FORMAT = "hemosuction-bloodvolume-calibration"
CALIBRATION_VERSION = 2
READABLE_VERSIONS = (1, 2)
"""Version 1 files (before the local I0, margins and highlights) load with those switched off, as they were fitted."""


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - an install problem, named for the user
        raise ImportError("blood-volume estimation needs OpenCV: pip install opencv-python-headless") from exc
    return cv2


# ----------------------------------------------------------------------------------------------------------
# Segmentation.
# ----------------------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class HSVThresholds:
    """Which pixels are blood, in OpenCV's HSV (hue 0–179, saturation and value 0–255); bounds are inclusive."""

    hue_ranges: list[tuple[int, int]] = field(default_factory=lambda: [(0, 10), (170, 179)])
    """Hue intervals (low, high); red wraps around 0, so it needs two."""
    sat_min: int = 100
    """Lowest saturation of blood (pale tissue is less saturated)."""
    sat_max: int = 255
    """Highest saturation of blood."""
    val_min: int = 20
    """Lowest value (brightness) of blood."""
    val_max: int = 255
    """Highest value of blood."""

    def __post_init__(self) -> None:
        ranges = []
        for r in self.hue_ranges:
            try:
                lo, hi = (int(v) for v in r)
            except (TypeError, ValueError):
                raise ValueError(f"hue range {r!r}: expected two integers (low, high)") from None
            if not 0 <= lo <= hi <= 179:
                raise ValueError(f"hue range ({lo}, {hi}): need 0 <= low <= high <= 179 (OpenCV hue units)")
            ranges.append((lo, hi))
        if not ranges:
            raise ValueError("HSV thresholds: at least one hue range is needed")
        self.hue_ranges = ranges
        for name, lo, hi in (("saturation", self.sat_min, self.sat_max), ("value", self.val_min, self.val_max)):
            if not 0 <= int(lo) <= int(hi) <= 255:
                raise ValueError(f"{name} bounds ({lo}, {hi}): need 0 <= min <= max <= 255")
        self.sat_min, self.sat_max = int(self.sat_min), int(self.sat_max)
        self.val_min, self.val_max = int(self.val_min), int(self.val_max)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hue_ranges"] = [list(r) for r in self.hue_ranges]
        return d


def check_image(image, name: str = "image") -> np.ndarray:
    """``image`` as an (H, W, 3) uint8 BGR array; else a ValueError."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{name}: expected a colour image of shape (H, W, 3), got {a.shape}")
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: holds non-finite or non-numeric values")
        if a.min() < 0 or a.max() > 255:
            raise ValueError(f"{name}: values outside 0-255 (expected 8-bit channels)")
        a = a.astype(np.uint8)
    return a


def read_image(path) -> np.ndarray:
    """An 8-bit BGR image from a file (any format OpenCV reads); a ValueError names an unreadable file."""
    cv2 = _cv2()
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no such image file {str(path)!r}")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read {str(path)!r} as an image")
    return image


def smooth_image(image, sigma: float) -> np.ndarray:
    """The image blurred by a Gaussian of ``sigma`` pixels (0: unchanged)."""
    image = check_image(image)
    if sigma <= 0:
        return image
    return _cv2().GaussianBlur(image, (0, 0), float(sigma))


def segment(image, thresholds: HSVThresholds | None = None) -> np.ndarray:
    """The blood mask of a BGR image, shape (H, W) bool: hue in any range, saturation and value within bounds."""
    cv2 = _cv2()
    t = thresholds or HSVThresholds()
    hsv = cv2.cvtColor(check_image(image), cv2.COLOR_BGR2HSV)
    mask = np.zeros(hsv.shape[:2], dtype=np.uint8)
    for lo, hi in t.hue_ranges:
        part = cv2.inRange(hsv, np.array([lo, t.sat_min, t.val_min]), np.array([hi, t.sat_max, t.val_max]))
        mask = cv2.bitwise_or(mask, part)
    return mask > 0


# ----------------------------------------------------------------------------------------------------------
# Depth and volume.
# ----------------------------------------------------------------------------------------------------------


_SMOOTHED_BACKGROUND: dict = {}
"""The last calibration's smoothed background image, by (id of its image, σ)."""


@dataclass(kw_only=True)
class Calibration:
    """A fitted Beer–Lambert model: depth from pixel value per channel, and the pixel area."""

    pixel_area: float
    """Area one pixel covers on the tissue [cm² / pixel]."""
    background: list[float]
    """I0 per channel (B, G, R): the unattenuated tissue value [0–255]."""
    attenuation: list[float]
    """μ per channel (B, G, R) [1/cm]; 0 for a channel that is not used (saturated background or no signal)."""
    thresholds: HSVThresholds = field(default_factory=HSVThresholds)
    """The segmentation."""
    image_shape: list[int] | None = None
    """(H, W) of the calibration images; estimates refuse images of another size (the pixel area would differ)."""
    smooth: float = SMOOTH
    """Gaussian σ applied to an image before segmentation and depth [pixels]."""
    fit: dict = field(default_factory=dict)
    """How well the fit matches its own images: volumes known and estimated [ml], relative errors."""
    local_background: bool = True
    """I0 per pixel, from the image's own tissue around the blood (lighting, tissue colour); False: ``background``
    everywhere."""
    margin_px: int = MARGIN_PX
    """Reach of the thin margins grown from the HSV blood through weakly attenuated pixels [pixels]; 0: off."""
    highlights: bool = True
    """Count the specular highlights on blood, with the depth of the blood around them."""
    pixel_area_map: np.ndarray | None = field(default=None, repr=False, compare=False)
    """The area each pixel covers [cm²], (H, W), where the calibration was given one (a tilted camera's pixels
    cover more of the tissue toward the far side: ``hemosuction render`` writes the map as ``pixel_area.npy``): the
    fit and every estimate multiply each pixel's depth by its own area; ``pixel_area`` is then its mean over the
    tissue. None: ``pixel_area`` for every pixel."""
    background_image: np.ndarray | None = field(default=None, repr=False, compare=False)
    """The empty cavity (BGR, as given to ``calibrate``), where the calibration was made with one: every estimate
    then takes its I0 per pixel from it, as the fit did (the camera must not have moved); None: from each image's
    own tissue."""

    def __post_init__(self) -> None:
        for name in ("local_background", "highlights"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"calibration: {name} must be true or false, got {getattr(self, name)!r}")
            setattr(self, name, bool(getattr(self, name)))
        if isinstance(self.margin_px, bool) or not isinstance(self.margin_px, (int, np.integer)) \
                or not 0 <= self.margin_px <= 1000:
            raise ValueError(f"calibration: margin_px must be an integer in [0, 1000] [pixels], got {self.margin_px!r}")
        self.margin_px = int(self.margin_px)
        if not (math.isfinite(self.smooth) and self.smooth >= 0):
            raise ValueError(f"calibration: smooth must be a finite σ >= 0 [pixels], got {self.smooth!r}")
        if not (math.isfinite(self.pixel_area) and self.pixel_area > 0):
            raise ValueError(f"calibration: pixel area must be a finite area > 0 [cm^2], got {self.pixel_area!r}")
        bg, mu = np.asarray(self.background, float), np.asarray(self.attenuation, float)
        if bg.shape != (3,) or mu.shape != (3,):
            raise ValueError("calibration: background and attenuation need one value per channel (B, G, R)")
        if not (np.all(np.isfinite(bg)) and np.all(np.isfinite(mu))):
            raise ValueError("calibration: background or attenuation holds a non-finite value")
        if np.any(mu < 0) or not np.any(mu > 0):
            raise ValueError("calibration: attenuations must be >= 0 with at least one > 0")
        if np.any(bg[mu > 0] <= 0):
            raise ValueError("calibration: a used channel has a background value <= 0")
        if isinstance(self.thresholds, dict):
            self.thresholds = HSVThresholds(**self.thresholds)
        self.background = [float(v) for v in bg]
        self.attenuation = [float(v) for v in mu]
        if self.pixel_area_map is not None:
            self.pixel_area_map = _check_area_map(self.pixel_area_map, self.image_shape)
        if self.background_image is not None:
            img = np.asarray(self.background_image)
            if img.ndim != 3 or img.shape[2] != 3 or (self.image_shape is not None
                                                      and list(img.shape[:2]) != list(self.image_shape)):
                raise ValueError(f"calibration: the background image is {img.shape}, the images "
                                 f"{self.image_shape} (H, W) with 3 channels")
            self.background_image = img.astype(np.uint8)

    def background_map(self) -> np.ndarray | None:
        """The background image smoothed as the images are (the fit's and every estimate's I0 per pixel), or
        None."""
        if self.background_image is None or not self.local_background:
            return None
        key = (id(self.background_image), float(self.smooth))
        held = _SMOOTHED_BACKGROUND.get(key)
        if held is None or held[0] is not self.background_image:  # a curve reads many frames: smooth it once
            _SMOOTHED_BACKGROUND.clear()
            held = _SMOOTHED_BACKGROUND[key] = (self.background_image,
                                                smooth_image(self.background_image, self.smooth))
        return held[1]

    def to_dict(self) -> dict:
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "channels": list(CHANNELS),
            "pixel_area_cm2": self.pixel_area,
            "background": self.background,
            "attenuation_per_cm": self.attenuation,
            "thresholds": self.thresholds.to_dict(),
            "image_shape": self.image_shape,
            "smooth_px": self.smooth,
            "local_background": self.local_background,
            "margin_px": self.margin_px,
            "highlights": self.highlights,
            "fit": self.fit,
            **({"background_image_png": _png_text(self.background_image)} if self.background_image is not None
               else {}),
            **({"pixel_area_map_f32": _array_text(self.pixel_area_map)} if self.pixel_area_map is not None else {}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"not a blood-volume calibration (expected \"format\": \"{CALIBRATION_FORMAT}\")")
        version = d.get("version")
        if version not in READABLE_VERSIONS:
            raise ValueError(f"calibration version {version!r}; this version reads "
                             f"{', '.join(map(str, READABLE_VERSIONS))}")
        # Version 1 was fitted without the local I0, the margins and the highlights: keep it as it was fitted.
        legacy = version == 1
        try:
            return cls(pixel_area=float(d["pixel_area_cm2"]), background=d["background"],
                       attenuation=d["attenuation_per_cm"], thresholds=HSVThresholds(**d["thresholds"]),
                       image_shape=d.get("image_shape"), smooth=float(d.get("smooth_px", SMOOTH)),
                       fit=d.get("fit") or {},
                       local_background=d.get("local_background", not legacy),
                       margin_px=d.get("margin_px", 0 if legacy else MARGIN_PX),
                       highlights=d.get("highlights", not legacy),
                       background_image=_png_image(d["background_image_png"]) if d.get("background_image_png")
                       else None,
                       pixel_area_map=_array_image(d["pixel_area_map_f32"], d.get("image_shape"))
                       if d.get("pixel_area_map_f32") else None)
        except KeyError as exc:
            raise ValueError(f"calibration: missing key {exc.args[0]!r}") from None
        except TypeError as exc:
            raise ValueError(f"calibration: {exc}") from None

    def save(self, path) -> Path:
        """Write the calibration as JSON, atomically."""
        from .outputs import write_json

        return write_json(path, self.to_dict())

    @classmethod
    def load(cls, path) -> "Calibration":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"no such calibration file {str(path)!r}") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read calibration {str(path)!r} ({exc})") from None
        try:
            return cls.from_dict(data)
        except ValueError as exc:  # named by its file: a user may hold several
            raise ValueError(f"{path}: {exc}") from None


def _absorbance(image: np.ndarray, background) -> np.ndarray:
    """ln(I0 / I) per pixel and channel, shape (H, W, 3); a value of 0 is read as 0.5 (below one count).

    ``background`` is one I0 per channel (3,) or one per pixel and channel (H, W, 3)."""
    i = np.maximum(image.astype(float), 0.5)
    bg = np.asarray(background, float)
    return np.log(np.broadcast_to(bg, image.shape[:-1] + (3,)) if bg.ndim > 1 else bg[None, None, :]) - np.log(i)


def _valid(image: np.ndarray) -> np.ndarray:
    return (image >= CLIP_LOW) & (image <= CLIP_HIGH)


def dark(image: np.ndarray) -> np.ndarray:
    """Pixels clipped black in every channel, (H, W): no signal (a camera without light, a dead region of the
    sensor, a black frame). They hold no colour to read blood from, and are never counted as blood: through the
    channels' fallback weights their absorbance ln(I0 / 0.5) would read as blood 5–7 cm deep."""
    return np.all(np.asarray(image) < CLIP_LOW, axis=2)


def unreadable(image: np.ndarray, blood: np.ndarray) -> np.ndarray:
    """Pixels that show nothing, (H, W): clipped black in every channel (``dark``), or white in every channel and
    not counted as blood (``blood``: a highlight on the pool is blood, a blown-out frame is not an empty pool)."""
    image = np.asarray(image)
    return dark(image) | (np.all(image > CLIP_HIGH, axis=2) & ~np.asarray(blood, bool))


def _combined_depth(image: np.ndarray, background, attenuation, spread: float | None = None,
                    smooth: float = 0.0, ignore: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel depth [cm] (for the given μ), the channels combined by weighted least squares; shape (H, W).

    Channel c reads the absorbance a_c = ln(I0_c / I_c) = μ_c · d + δ with a pixel noise of PIXEL_NOISE / I_c (so
    a weight (I_c / PIXEL_NOISE)², none where clipped), where δ is the error of ln I0 common to the channels (the
    tissue brighter or darker than its estimate, of standard deviation ``spread``; None or 0: δ = 0, and the depth
    is the inverse-variance mean of the channels' a_c / μ_c, weights (μ_c I_c)²). Solving for d and δ together
    reads the depth from the colour of the blood rather than its darkness wherever two channels see it.

    ``smooth`` > 0: the absorbances (not the intensities) are smoothed by a Gaussian of that σ [pixels], over the
    unclipped pixels: the mean of ln I is unbiased where the depth varies, the log of a mean intensity is not."""
    mu = np.asarray(attenuation, float)
    used = mu > 0
    bg = np.asarray(background, float)
    a = _absorbance(image, np.where(used, bg, 1.0)) * used
    i = np.maximum(image.astype(float), 0.5)
    valid = _valid(image)
    if ignore is not None:  # pixels read as no blood's (the tool): not smoothed into the blood beside them
        valid = valid & ~np.asarray(ignore, bool)[..., None]
    if smooth > 0:
        num_a, den = _normalized_blur(a, valid, float(smooth))
        num_i, _ = _normalized_blur(i, valid, float(smooth))
        seen = den > 1e-3
        a = np.where(seen, num_a / np.maximum(den, 1e-3), a)
        i = np.maximum(np.where(seen, num_i / np.maximum(den, 1e-3), i), 0.5)
        valid = den > 0.5
    i0 = np.broadcast_to(np.where(used, bg, 1.0), image.shape)
    var = (PIXEL_NOISE / i) ** 2 + (BLACK_LEVEL * np.maximum(1.0 / i - 1.0 / i0, 0.0)) ** 2
    w = (valid & used) / var
    # A pixel with every channel clipped falls back to equal weights on the used channels.
    w = np.where(w.sum(axis=2, keepdims=True) > 0, w, np.broadcast_to(used * 1.0, w.shape))
    smm = (w * mu**2).sum(axis=2)
    sma = (w * mu * a).sum(axis=2)
    if not spread:
        return np.maximum(sma / smm, 0.0)
    sm, s1, sa = (w * mu).sum(axis=2), w.sum(axis=2) + 1.0 / float(spread) ** 2, (w * a).sum(axis=2)
    return np.maximum((s1 * sma - sm * sa) / (smm * s1 - sm * sm), 0.0)


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """``mask`` grown by ``radius`` pixels (a disc); radius 0: unchanged."""
    if radius <= 0:
        return mask.copy()
    cv2 = _cv2()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def _normalized_blur(values: np.ndarray, known: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalized convolution: the Gaussian (σ) mean of ``values`` over the ``known`` pixels, and the weight there."""
    cv2 = _cv2()
    k = known.astype(np.float64)
    num = cv2.GaussianBlur(values * k, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    den = cv2.GaussianBlur(k, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    return num, den


def _fill_from_neighbours(values: np.ndarray, known: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """``values`` with the ``holes`` pixels replaced by the mean of nearby ``known`` pixels (normalized convolution,
    widening until every hole with a known pixel in reach has a value; 0 where none is)."""
    out = values.copy()
    todo = holes.copy()
    for sigma in (1.5, 3.0, 6.0, 12.0, 24.0):
        if not todo.any():
            break
        num, den = _normalized_blur(values, known, sigma)
        ok = todo & (den > 1e-3)
        out[ok] = num[ok] / den[ok]
        todo &= ~ok
    out[todo] = 0.0
    return out


def _push_pull(weighted: np.ndarray, weight: np.ndarray, enough: float = 0.3) -> np.ndarray:
    """Fill a field known with ``weight`` (the values times the weight, ``weighted``) smoothly over the pixels of
    little weight, by push-pull: a pyramid of the weighted values and weights is pushed down to a few pixels, then
    each level is pulled up, keeping its own value where its weight reaches ``enough`` and blending in the coarser
    level's where it does not (a fast stand-in for a membrane interpolation)."""
    cv2 = _cv2()
    values, weights = [weighted], [weight]
    while min(values[-1].shape) > 3:
        values.append(cv2.pyrDown(values[-1]))
        weights.append(cv2.pyrDown(weights[-1]))
    est = values[-1].sum() / max(weights[-1].sum(), 1e-12) * np.ones_like(values[-1])
    for v, w in zip(reversed(values), reversed(weights)):
        up = cv2.resize(est, (v.shape[1], v.shape[0]), interpolation=cv2.INTER_LINEAR)
        share = np.clip(w / enough, 0.0, 1.0)
        est = share * v / np.maximum(w, 1e-12) + (1.0 - share) * up
    return est


def _background_map(image: np.ndarray, tissue: np.ndarray, fallback) -> tuple[np.ndarray, float]:
    """I0 per pixel and channel (H, W, 3) from the tissue pixels of ``image``: a smooth surface fitted to the log of
    the tissue (a robust least-squares quadric, for the lighting; a plane or a constant where little tissue is
    seen), plus the tissue's own deviations from it (smoothed by a normalized convolution of ``BACKGROUND_SIGMA``
    and carried under the blood from the tissue around it by push-pull). With too little tissue (less than
    ``MIN_TISSUE_SHARE`` of the image) it is ``fallback`` (the calibration's I0) everywhere.

    Also the relative uncertainty of that I0, common to the channels: the RMS over the tissue of its deviation from
    it in log, averaged over the channels (vessels and texture included, highlights not), at least ``MIN_SPREAD``
    (0 for the fallback)."""
    h, w = tissue.shape
    share = tissue.mean()
    if share < MIN_TISSUE_SHARE:
        return np.broadcast_to(np.asarray(fallback, float), (h, w, 3)).copy(), 0.0
    yy, xx = np.mgrid[0:h, 0:w]
    u, v = (xx - (w - 1) / 2) / (w / 2), (yy - (h - 1) / 2) / (h / 2)
    r2 = u * u + v * v
    terms = [np.ones_like(u), u, v, u * u, u * v, v * v, r2 * r2]  # a quadric and the vignetting's r⁴
    terms = terms[:7 if share >= 0.15 else 3 if share >= 0.05 else 1]  # less tissue, a flatter surface
    design = np.stack(terms, axis=-1)
    log_i = np.log(np.maximum(image.astype(float), 0.5))
    sel = tissue.copy()
    sel[1::2, :] = False  # every other row and column is plenty for a few coefficients
    sel[:, 1::2] = False
    if sel.sum() < 4 * design.shape[-1]:
        sel = tissue
    out = np.empty((h, w, 3))
    for c in range(3):
        a, y = design[sel], log_i[sel, c]
        keep = np.ones(len(y), bool)
        for _ in range(3):  # robust: vessels, highlights and stray blood are outliers of the smooth surface
            ak = a[keep]  # least squares by the normal equations (a few coefficients, thousands of pixels)
            coef = np.linalg.solve(ak.T @ ak + 1e-9 * np.eye(ak.shape[1]), ak.T @ y[keep])
            r = y - a @ coef
            mad = np.median(np.abs(r[keep] - np.median(r[keep]))) * 1.4826 + 1e-6
            kept = np.abs(r) < 3.0 * mad
            if kept.sum() < 4 * ak.shape[1]:  # too few inliers to fit again (a nearly uniform tissue): keep these
                break
            keep = kept
        surface = design @ coef
        residual = log_i[..., c] - surface
        # The tissue's darker parts (vessels) stay in: they run on under the blood, and leaving them out would make
        # the I0 there too bright on average; only bright outliers (highlights) go.
        inlier = tissue & (residual < 3.0 * mad)
        num, den = _normalized_blur(residual, inlier, BACKGROUND_SIGMA)
        out[..., c] = np.exp(surface + _push_pull(num, den))
    dev = (log_i[tissue] - np.log(out[tissue])).mean(axis=1)  # the common part of the channels' deviations
    dev = dev[np.abs(dev) < 0.3]  # not the highlights
    spread = max(float(np.sqrt(np.mean(dev**2))) if len(dev) else 0.0, MIN_SPREAD)
    return out, spread


@dataclass
class _Analysis:
    """What the pipeline finds in one (smoothed) image."""

    background: np.ndarray
    """I0 per pixel and channel (H, W, 3), or per channel (3,)."""
    strong: np.ndarray
    """The HSV segmentation."""
    highlights: np.ndarray
    """Specular highlights on blood (and their blended rims): counted, their depth unmixed or filled."""
    mask: np.ndarray
    """Every pixel counted as blood: HSV ∪ thin margins ∪ highlights on blood."""
    spread: float | None = None
    """Relative uncertainty of I0 common to the channels (None: 0)."""
    colourless: np.ndarray | None = None
    """Pixels beside the blood dark enough to be more than a pale rim but not blood by their colour (a grey object
    such as the tool's shaft, which may hide blood under it): not counted, and unknown (``unreadable``)."""


def _components(mask: np.ndarray, pad: int):
    """Each 8-connected component of ``mask``: its bounding box grown by ``pad`` pixels (clipped to the image),
    (y0, y1, x0, x1), and the component inside that box (bool)."""
    count, labels = _cv2().connectedComponents(mask.astype(np.uint8), connectivity=8)
    for k in range(1, count):
        ys, xs = np.nonzero(labels == k)
        y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, mask.shape[0])
        x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, mask.shape[1])
        yield (y0, y1, x0, x1), labels[y0:y1, x0:x1] == k


def _highlights_on_blood(raw: np.ndarray, strong: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Specular highlights on the blood: pixels of the unsmoothed image that are, in every channel, brighter than
    the tissue under them by ``HIGHLIGHT_GAIN`` or near white (``HIGHLIGHT_WHITE``), grown by ``HIGHLIGHT_RIM_PX``
    (their blended rim), kept where at least ``HIGHLIGHT_BLOOD_SHARE`` of the ring around them is blood."""
    bg = np.broadcast_to(background, raw.shape)
    core = np.all(raw.astype(float) >= np.minimum(HIGHLIGHT_GAIN * bg, HIGHLIGHT_WHITE), axis=2)
    if not core.any():
        return np.zeros_like(strong)
    out = np.zeros_like(strong)
    for (y0, y1, x0, x1), comp in _components(core, HIGHLIGHT_RIM_PX + 3):
        grown = _dilate(comp, HIGHLIGHT_RIM_PX)
        ring = _dilate(comp, HIGHLIGHT_RIM_PX + 2) & ~grown
        if ring.any() and strong[y0:y1, x0:x1][ring].mean() >= HIGHLIGHT_BLOOD_SHARE:
            out[y0:y1, x0:x1] |= grown
    return out


def _analyse(image: np.ndarray, calib: Calibration, colour, background_image: np.ndarray | None = None,
             strong: np.ndarray | None = None, raw: np.ndarray | None = None) -> _Analysis:
    """Segment an image (already smoothed; ``raw``: before smoothing, for the highlights and the margins' depth) and
    find its I0, by the calibration's settings. ``colour``: the blood's μ relative to its largest (the thin margins
    grow through pixels whose depth, in that unit, is at least ``MARGIN_ABSORBANCE``; None: no margins).
    ``background_image`` (smoothed): I0 per pixel, instead of the image's own tissue."""
    if strong is None:
        strong = segment(image, calib.thresholds)
    blank = dark(image if raw is None else raw)
    strong = strong & ~blank
    if not (calib.local_background or calib.highlights or calib.margin_px):
        return _Analysis(np.asarray(calib.background, float), strong, np.zeros_like(strong), strong)
    spread = None
    if background_image is not None and calib.local_background:
        background = np.maximum(background_image.astype(float), 0.5)
    elif calib.local_background:
        bright = image.min(axis=2) > CLIP_HIGH
        tissue = ~_dilate(strong | bright, calib.margin_px + GUARD_PX) & np.all(_valid(image), axis=2)
        background, spread = _background_map(image, tissue, calib.background)
    else:
        background = np.broadcast_to(np.asarray(calib.background, float), image.shape).copy()
    highlights = np.zeros_like(strong)
    if calib.highlights:
        # The unsmoothed image against an I0 that is not smoothed either: the empty frame smoothed is darkened by
        # the void or shadow beside the cavity's rim, where bare tissue would then read as brighter than itself.
        reference = background
        if raw is not None and background_image is not None and calib.background_image is not None:
            reference = np.maximum(calib.background_image.astype(float), 0.5)
        highlights = _highlights_on_blood(image if raw is None else raw, strong, reference)
    mask = strong | highlights
    if calib.margin_px and colour is not None:
        # Weakly attenuated with the blood's colour (the common error δ of I0 solved for, so the tissue's texture does
        # not pass): the absorbance that blood of this depth would give in its most attenuated channel.
        src, sigma = (image, 0.0) if raw is None else (raw, calib.smooth)
        rim = _combined_depth(src, background, colour, spread, sigma)
        # A pixel dark enough to be more than a pale rim must be blood by its colour, its brightness left free:
        # a grey or shadowed object (the tool's shaft) is dark in every channel alike, which the fit with δ held
        # to the tissue's spread reads as blood, and with δ free as none.
        coloured = (rim <= MARGIN_PALE) | (_combined_depth(src, background, colour, FREE_BRIGHTNESS, sigma) > 0.0)
        weak = (rim >= MARGIN_ABSORBANCE) & coloured & ~blank
        colourless = ~coloured & ~blank
        cv2 = _cv2()
        kernel = np.ones((3, 3), np.uint8)
        grown = mask.astype(np.uint8)
        for _ in range(int(calib.margin_px)):  # hysteresis: grow through weakly attenuated pixels only
            grown = cv2.dilate(grown, kernel) & (weak | mask).astype(np.uint8)
        mask = grown > 0
    else:
        colourless = None
    if colourless is not None:  # only those the margins would have reached: beside the blood, not the frame's rim
        colourless = colourless & ~mask & _dilate(mask, int(calib.margin_px))
    return _Analysis(background, strong, highlights, mask, spread, colourless)


def _depth(image: np.ndarray, found: _Analysis, attenuation, smooth: float = 0.0) -> np.ndarray:
    """Depth [cm] on the counted pixels of the (unsmoothed) image, 0 elsewhere; absorbances smoothed by ``smooth``;
    the highlights' slightly whitened rims unmixed, the rest of them filled from the blood around them."""
    depth = np.where(found.mask, _combined_depth(image, found.background, attenuation, found.spread, smooth,
                                                 found.colourless), 0.0)
    if found.highlights.any():
        unmixed, resolved = _unmix_highlights(image, found.background, attenuation, found.highlights)
        depth = np.where(resolved, unmixed, depth)
        holes = found.highlights & ~resolved
        if holes.any():
            depth = _fill_highlights(depth, found.mask & ~holes, holes)
    return depth


def _unmix_highlights(image: np.ndarray, background, attenuation, region: np.ndarray):
    """Depth [cm] under the highlights' blended rims, and where it could be read: a rim pixel is taken as blood
    mixed with white, ``I_c = (1 − α) I0_c exp(−μ_c d) + α · 255``, and (d, α) are fitted per pixel by least squares
    over its unclipped channels (α in closed form for each d of a fine grid). Pixels with fewer than two unclipped
    channels, or nearly all white (α > ``UNMIX_MAX_ALPHA``), are left to the fill."""
    mu = np.asarray(attenuation, float)
    used = mu > 0
    ys, xs = np.nonzero(region)
    i = image[ys, xs].astype(float)
    i0 = np.broadcast_to(np.asarray(background, float), image.shape)[ys, xs]
    valid = (i >= CLIP_LOW) & (i <= CLIP_HIGH) & used
    # A grid of depths: the most attenuated channel's absorbance from 0 to UNMIX_MAX_ABSORBANCE.
    d = np.linspace(0.0, UNMIX_MAX_ABSORBANCE / mu.max(), UNMIX_STEPS)
    blood = i0[:, None, :] * np.exp(-d[None, :, None] * mu[None, None, :])  # (n, K, 3)
    w = valid[:, None, :].astype(float)
    r, span = i[:, None, :] - blood, 255.0 - blood
    alpha = np.clip((w * r * span).sum(axis=2) / np.maximum((w * span * span).sum(axis=2), 1e-9), 0.0, 1.0)
    cost = (w * (r - alpha[..., None] * span) ** 2).sum(axis=2)
    k = np.argmin(cost, axis=1)
    best_alpha = alpha[np.arange(len(k)), k]
    ok = (valid.sum(axis=1) >= 2) & (best_alpha <= UNMIX_MAX_ALPHA)
    depth = np.zeros(region.shape)
    resolved = np.zeros(region.shape, bool)
    depth[ys[ok], xs[ok]] = d[k[ok]]
    resolved[ys[ok], xs[ok]] = True
    return depth, resolved


def _quadric_terms(ys, xs, centre, n: int) -> np.ndarray:
    """The first ``n`` of 1, x, y, x², xy, y² at the pixels (ys, xs), about ``centre`` (y, x); shape (len, n)."""
    u, v = np.asarray(xs, float) - centre[1], np.asarray(ys, float) - centre[0]
    return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v][:n], axis=-1)


def _fill_highlights(depth: np.ndarray, known: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """``depth`` with each highlight (a connected part of ``holes``) filled by a quadric fitted by least squares to
    the ``known`` depth in a ring ``FILL_RING_PX`` wide around it (the pool's own curvature; a plane or the ring's
    mean where the ring is too small), clipped to [0, 1.5 × the ring's largest depth]; a highlight with almost no
    ring by normalized convolution of the known depth."""
    out = depth.copy()
    rest = np.zeros_like(holes)
    for (y0, y1, x0, x1), comp in _components(holes, FILL_RING_PX + 1):
        ring = _dilate(comp, FILL_RING_PX) & ~comp & known[y0:y1, x0:x1]
        ry, rx = np.nonzero(ring)
        if len(ry) < 3:
            rest[y0:y1, x0:x1] |= comp
            continue
        hy, hx = np.nonzero(comp)
        centre = (hy.mean(), hx.mean())
        n = 6 if len(ry) >= 24 else 3 if len(ry) >= 8 else 1
        values = depth[y0:y1, x0:x1][ring]
        coef, *_ = np.linalg.lstsq(_quadric_terms(ry, rx, centre, n), values, rcond=None)
        fill = np.clip(_quadric_terms(hy, hx, centre, n) @ coef, 0.0, 1.5 * values.max())
        out[hy + y0, hx + x0] = fill
    if rest.any():
        out = np.where(rest, _fill_from_neighbours(depth, known, rest), out)
    return out


def _colour(attenuation) -> np.ndarray:
    """μ relative to its largest channel: the blood's colour."""
    mu = np.asarray(attenuation, float)
    return mu / mu.max()


def blood_mask(image, calib: Calibration) -> np.ndarray:
    """Every pixel the calibration counts as blood (H, W) bool: the HSV segmentation, grown into the thin margins,
    with the specular highlights on blood (as far as the calibration's settings switch these on)."""
    raw = check_image(image)
    image = smooth_image(raw, calib.smooth)
    return _analyse(image, calib, _colour(calib.attenuation), raw=raw).mask


def _check_area_map(area, shape) -> np.ndarray:
    """A per-pixel area map [cm²] as float32 (H, W): finite, ≥ 0, some > 0, and of the images' shape."""
    a = np.asarray(area, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"pixel area map: expected an (H, W) array [cm^2 per pixel], got shape {a.shape}")
    if shape is not None and list(a.shape) != list(shape):
        raise ValueError(f"pixel area map: {a.shape[1]}x{a.shape[0]} pixels, the images are {shape[1]}x{shape[0]}")
    if not np.all(np.isfinite(a)) or a.min() < 0 or not a.max() > 0:
        raise ValueError("pixel area map: its areas must be finite and >= 0 [cm^2], some > 0")
    return a.astype(np.float32)


def _array_text(a: np.ndarray) -> str:
    import base64

    return base64.b64encode(np.ascontiguousarray(a, dtype="<f4").tobytes()).decode("ascii")


def _array_image(text: str, shape) -> np.ndarray:
    import base64
    import binascii

    try:
        data = np.frombuffer(base64.b64decode(text, validate=True), dtype="<f4")
    except (binascii.Error, ValueError, TypeError):
        raise ValueError("calibration: pixel_area_map_f32 is not base64 text") from None
    if shape is None or data.size != int(np.prod(shape)):
        raise ValueError(f"calibration: pixel_area_map_f32 holds {data.size} values, the images are {shape} (H, W)")
    return data.reshape(shape)


def _png_text(image: np.ndarray) -> str:
    """A BGR image as base64 PNG text (lossless), for the calibration's JSON."""
    import base64

    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(image, dtype=np.uint8))
    if not ok:
        raise ValueError("calibration: the background image cannot be encoded as PNG")
    return base64.b64encode(data.tobytes()).decode("ascii")


def _png_image(text: str) -> np.ndarray:
    import base64
    import binascii

    import cv2

    try:
        data = np.frombuffer(base64.b64decode(text, validate=True), dtype=np.uint8)
    except (binascii.Error, ValueError, TypeError):
        raise ValueError("calibration: background_image_png is not base64 text") from None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise ValueError("calibration: background_image_png is not a PNG image")
    return image


def _colourless(found: _Analysis) -> np.ndarray:
    return found.colourless if found.colourless is not None else np.zeros(found.mask.shape, bool)


def depth_and_unknown(image, calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """``depth_map`` (default mask) and the pixels it cannot read (H, W) bool: ``unreadable`` (black, or white off
    the blood) and the dark pixels beside the blood that are not blood by their colour (``_Analysis.colourless``:
    the tool's shaft, which may hide blood). ``run --observe`` leaves the simulation as it is there."""
    raw = check_image(image)
    image = smooth_image(raw, calib.smooth)
    _check_shape(image, calib, "image")
    found = _analyse(image, calib, _colour(calib.attenuation), calib.background_map(), raw=raw)
    return _depth(raw, found, calib.attenuation, calib.smooth), unreadable(raw, found.mask) | _colourless(found)


def depth_map(image, calib: Calibration, mask: np.ndarray | None = None) -> np.ndarray:
    """Blood depth per pixel [cm], shape (H, W); 0 outside the blood mask (default: :func:`blood_mask`).

    The image is smoothed by the calibration's ``smooth`` first. With a ``mask`` given, I0 comes from the pixels
    outside it (locally, if the calibration says so) and no highlight is filled."""
    if mask is None:
        return depth_and_unknown(image, calib)[0]
    raw = check_image(image)
    image = smooth_image(raw, calib.smooth)
    _check_shape(image, calib, "image")
    mask = np.asarray(mask, bool)
    if mask.shape != image.shape[:2]:
        raise ValueError(f"mask: shape {mask.shape} does not match the image's {image.shape[:2]}")
    found = _analyse(image, replace(calib, highlights=False, margin_px=0), None, calib.background_map(),
                     strong=mask, raw=raw)
    return _depth(raw, found, calib.attenuation, calib.smooth)


@dataclass
class VolumeEstimate:
    """The blood one image shows."""

    volume_ml: float
    """Σ depth × pixel area over the blood pixels [ml = cm³]."""
    blood_pixels: int
    """Pixels counted as blood (the HSV segmentation, its thin margins, the highlights on blood)."""
    area_cm2: float
    """Their area [cm²]."""
    mean_depth_cm: float
    """Their mean depth [cm] (0 when there is no blood)."""
    highlight_pixels: int = 0
    """Of them, pixels of specular highlights and their rims (depth unmixed from the white or filled from the blood
    around them)."""
    unreadable_share: float = 0.0
    """The share of the image's pixels it cannot read (``depth_and_unknown``: black, white off the blood, or dark
    beside the blood without its colour, as the tool's shaft); the volume is of the rest."""

    def to_dict(self) -> dict:
        return asdict(self)


def estimate(image, calib: Calibration, name: str = "image") -> VolumeEstimate:
    """The blood volume an image shows, by the calibration (its segmentation, depth model and pixel area)."""
    image = check_image(image, name)
    _check_shape(image, calib, name)
    raw, image = image, smooth_image(image, calib.smooth)
    found = _analyse(image, calib, _colour(calib.attenuation), calib.background_map(), raw=raw)
    depth = _depth(raw, found, calib.attenuation, calib.smooth)
    mask = found.mask
    n = int(mask.sum())
    area = calib.pixel_area if calib.pixel_area_map is None else calib.pixel_area_map.astype(float)
    volume = float(np.sum(depth * area))
    return VolumeEstimate(volume_ml=volume, blood_pixels=n,
                          area_cm2=float(np.sum(mask * area)) if calib.pixel_area_map is not None
                          else n * calib.pixel_area,
                          mean_depth_cm=float(depth[mask].mean()) if n else 0.0,
                          highlight_pixels=int(found.highlights.sum()),
                          unreadable_share=float((unreadable(raw, mask) | _colourless(found)).mean()))


def _check_shape(image: np.ndarray, calib: Calibration, name: str) -> None:
    if calib.image_shape is not None and list(image.shape[:2]) != list(calib.image_shape):
        h, w = calib.image_shape
        raise ValueError(f"{name} is {image.shape[1]}x{image.shape[0]} pixels but the calibration was made on "
                         f"{w}x{h} images (the pixel area would not apply)")


def estimate_volume(image, calib: Calibration) -> float:
    """The blood volume [ml] an image shows."""
    return estimate(image, calib).volume_ml


# ----------------------------------------------------------------------------------------------------------
# Calibration.
# ----------------------------------------------------------------------------------------------------------


def _same_size(images: list[np.ndarray], names: list[str]) -> None:
    first = images[0].shape[:2]
    for img, name in zip(images[1:], names[1:]):
        if img.shape[:2] != first:
            raise ValueError(f"images of different sizes: {names[0]} is {first[1]}x{first[0]} pixels, {name} is "
                             f"{img.shape[1]}x{img.shape[0]}")


def calibrate(images, volumes, pixel_area, *, thresholds: HSVThresholds | None = None,
              background_image=None, smooth: float = SMOOTH, names: list[str] | None = None,
              local_background: bool = True, margin_px: int = MARGIN_PX, highlights: bool = True) -> Calibration:
    """Fit the Beer–Lambert depth model to images (BGR arrays) of known blood volumes [ml].

    ``pixel_area`` [cm² / pixel] is the tissue area one pixel covers: one number, or an (H, W) map of it (a tilted
    camera: ``hemosuction render``'s ``pixel_area.npy``), kept in the calibration. The global I0 per channel is the median of
    the non-blood pixels of all the images, or of ``background_image`` (the empty cavity) when given. Every image
    is smoothed by a Gaussian of ``smooth`` pixels (kept in the calibration for the estimates). ``local_background``,
    ``margin_px`` and ``highlights`` switch the local I0 (per pixel: from each image's own tissue, or from the
    background image when given), the thin margins and the specular highlights (module docstring) on or off, for
    the fit and for the estimates alike. Needs at least two images with their volumes, all of one size, and at
    least one with blood.
    """
    thresholds = thresholds or HSVThresholds()
    images = [check_image(im, f"image {k}") for k, im in enumerate(images)]
    names = names or [f"image {k}" for k in range(len(images))]
    vols = np.asarray(volumes, dtype=float).ravel()
    if len(images) < 2:
        raise ValueError(f"calibration needs at least two images of known volumes, got {len(images)}")
    if len(vols) != len(images):
        raise ValueError(f"calibration: {len(images)} images but {len(vols)} volumes (one volume per image)")
    if not np.all(np.isfinite(vols)) or np.any(vols < 0):
        raise ValueError(f"calibration: volumes must be finite and >= 0 [ml], got {vols.tolist()}")
    if len(np.unique(vols)) < 2:
        raise ValueError("calibration needs at least two different volumes")
    area_map = None
    if isinstance(pixel_area, np.ndarray):
        area_map = _check_area_map(pixel_area, images[0].shape[:2])
        positive = area_map[area_map > 0]
        pixel_area = float(positive.mean())
    if not (isinstance(pixel_area, (int, float)) and math.isfinite(pixel_area) and pixel_area > 0):
        raise ValueError(f"pixel area must be a finite area > 0 [cm^2 per pixel], got {pixel_area!r}")
    _same_size(images, names)
    if not (isinstance(smooth, (int, float)) and math.isfinite(smooth) and smooth >= 0):
        raise ValueError(f"smooth must be a finite σ >= 0 [pixels], got {smooth!r}")
    raws, images = images, [smooth_image(im, smooth) for im in images]
    strong = [segment(im, thresholds) for im in images]
    for m, v, name in zip(strong, vols, names):
        if v > 0 and not m.any():
            raise ValueError(f"{name}: no pixel is segmented as blood although its volume is {v:g} ml (check the "
                             "HSV thresholds)")

    # I0: the unattenuated tissue (one value per channel: a fallback of the local I0, or the I0 itself).
    bg_img = None
    if background_image is not None:
        bg_img = smooth_image(check_image(background_image, "background image"), smooth)
        if bg_img.shape[:2] != images[0].shape[:2]:
            raise ValueError(f"images of different sizes: the background image is {bg_img.shape[1]}x"
                             f"{bg_img.shape[0]} pixels, {names[0]} is {images[0].shape[1]}x{images[0].shape[0]}")
        tissue = bg_img.reshape(-1, 3)
    else:
        tissue = np.concatenate([im[~m] for im, m in zip(images, strong)], axis=0)
        if len(tissue) == 0:
            raise ValueError("calibration: every pixel of every image is blood, so the tissue's own colour (I0) is "
                             "unknown; give an image of the empty cavity as the background")
    background = np.median(tissue.astype(float), axis=0)
    usable = (background >= CLIP_LOW) & (background <= CLIP_HIGH)
    if not usable.any():
        raise ValueError(f"calibration: the tissue's colour {background.tolist()} (B, G, R) is clipped in every "
                         "channel; reduce the exposure")
    if not (isinstance(margin_px, (int, np.integer)) and not isinstance(margin_px, bool) and 0 <= margin_px <= 1000):
        raise ValueError(f"margin_px must be an integer in [0, 1000] [pixels], got {margin_px!r}")
    settings = Calibration(pixel_area=float(pixel_area), background=np.where(usable, background, 1.0).tolist(),
                           attenuation=[1.0, 1.0, 1.0], thresholds=thresholds, smooth=float(smooth),
                           local_background=local_background, margin_px=margin_px, highlights=highlights,
                           background_image=None if background_image is None else check_image(background_image))
    # The same pipeline as the estimates (local I0, highlights), first without the margins: μ's channel order is
    # not known yet.
    found = [_analyse(im, settings, None, bg_img, m, raw) for im, m, raw in zip(images, strong, raws)]

    # Stage 1: the ratios μ_c / μ_ref from the colour of the blood pixels (the HSV ones, not the highlights).
    core = [f.strong & ~f.highlights for f in found]
    blood = np.concatenate([im[m] for im, m in zip(images, core)], axis=0)
    a = np.concatenate([_absorbance(im, np.where(usable, f.background, 1.0))[m]
                        for im, f, m in zip(images, found, core)], axis=0)
    ok = _valid(blood) & np.isfinite(a)
    mean_abs = np.array([a[ok[:, c], c].mean() if usable[c] and ok[:, c].any() else 0.0 for c in range(3)])
    ref = int(np.argmax(mean_abs))
    if mean_abs[ref] <= 0:
        raise ValueError("calibration: the blood pixels are not darker than the tissue in any channel")
    ratio = np.zeros(3)
    for c in range(3):
        both = ok[:, c] & ok[:, ref]
        if not usable[c] or both.sum() < 10:
            continue
        x, y = a[both, ref], a[both, c]
        i_ref, i_c = blood[both, ref].astype(float), blood[both, c].astype(float)
        r = float(np.dot(x, y) / np.dot(x, x))
        for _ in range(3):  # weighted by the inverse variance of y − r·x under a fixed pixel noise
            w = 1.0 / (1.0 / i_c**2 + r * r / i_ref**2)
            r = float(np.dot(w * x, y) / np.dot(w * x, x))
        ratio[c] = max(r, 0.0)
    ratio[ref] = 1.0
    ratio[ratio < 1e-3] = 0.0  # a channel that blood barely attenuates carries no depth signal

    # Stage 2: the common scale, by least squares on the volumes: V_k = s · A · Σ_blood depth_k(μ = ratio), the
    # blood now with its thin margins.
    if margin_px:
        found = [_analyse(im, settings, _colour(ratio), bg_img, m, raw)
                 for im, m, raw in zip(images, strong, raws)]
    masks = [f.mask for f in found]
    area = pixel_area if area_map is None else area_map.astype(float)
    predictors = np.array([np.sum(_depth(r, f, ratio, smooth) * area) for r, f in zip(raws, found)])
    if not np.any(predictors > 0):
        raise ValueError("calibration: no image shows attenuated blood to fit")
    scale = float(np.dot(predictors, vols) / np.dot(predictors, predictors))  # 1/β: depth = scale · depth(ratio)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError("calibration: the fit failed (the volumes do not grow with the blood seen)")
    attenuation = ratio / scale
    estimated = predictors * scale
    rel = [float((e - v) / v) if v > 0 else None for e, v in zip(estimated, vols)]
    fit = {
        "images": names,
        "volumes_ml": vols.tolist(),
        "estimated_ml": estimated.tolist(),
        "relative_error": rel,
        "reference_channel": CHANNELS[ref],
        "blood_pixels": [int(m.sum()) for m in masks],
        "unknown_beside_blood": [int(_colourless(f).sum()) for f in found],
    }
    return replace(settings, background=background.tolist(), attenuation=attenuation.tolist(),
                   image_shape=list(images[0].shape[:2]), fit=fit, pixel_area_map=area_map,
                   background_image=None if background_image is None else check_image(background_image))


# ----------------------------------------------------------------------------------------------------------
# A suction curve over a folder of frames (the paper's Fig. 7).
# ----------------------------------------------------------------------------------------------------------


def frame_files(folder) -> list[Path]:
    """The image files of a folder, sorted by name; a ValueError when there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"no such folder {str(folder)!r}")
    if (folder / "render.json").is_file():  # its own images are the empty cavity and the frames' folder is below
        raise ValueError(f"{str(folder)!r} is a render's folder (render.json): its frames are in "
                         f"{str(folder / 'frames')!r}; give that folder")
    if folder.name in ("masks", "depth") and (folder.parent / "render.json").is_file():
        raise ValueError(f"{str(folder)!r} holds a render's {folder.name}, not its frames: give "
                         f"{str(folder.parent / 'frames')!r}")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"{str(folder)!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def volume_curve(files, calib: Calibration, unreadable_shares: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Volumes [ml] of a sequence of frames and the same normalised by the first frame's (paper Fig. 7). A frame
    more than ``UNREADABLE_SHARE`` of which shows nothing (black or blown out) has no volume: NaN in both.
    ``unreadable_shares``: a list to which each frame's share of such pixels is appended."""
    files = [Path(f) for f in files]
    if not files:
        raise ValueError("a curve needs at least one frame")
    volumes, shape = [], None
    for f in files:
        image = read_image(f)
        if shape is None:
            shape = image.shape[:2]
        elif image.shape[:2] != shape:
            raise ValueError(f"images of different sizes: {files[0].name} is {shape[1]}x{shape[0]} pixels, {f.name} "
                             f"is {image.shape[1]}x{image.shape[0]}")
        found = estimate(image, calib, f.name)
        volumes.append(np.nan if found.unreadable_share > UNREADABLE_SHARE else found.volume_ml)
        if unreadable_shares is not None:
            unreadable_shares.append(found.unreadable_share)
    v = np.asarray(volumes)
    if np.isnan(v[0]):
        raise ValueError(f"the first frame {files[0].name} shows nothing over more than {UNREADABLE_SHARE:.0%} of its "
                         "pixels (black or blown out), so the curve cannot be normalised by it")
    if not v[0] > 0:
        raise ValueError(f"the first frame {files[0].name} shows no blood, so the curve cannot be normalised by it"
                         + (" (a render's frames start at step 0, before the warm-up has bled: 'hemosuction render "
                            "--control-only' writes the control steps' frames only)"
                            if files[0].name == "frame_00000.png" else ""))
    return v, v / v[0]


def plot_curve(path, normalized, fps: float | None = None, title: str | None = None) -> Path:
    """Save the normalised volume curve as a PNG (matplotlib, Agg backend), atomically."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = np.asarray(normalized, float)
    x = np.arange(len(n)) / fps if fps else np.arange(len(n))
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot(x, n, lw=1.8)
    ax.set_xlabel("time [s]" if fps else "frame")
    ax.set_ylabel("blood volume / first frame")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return path


__all__ = [
    "CHANNELS",
    "UNREADABLE_SHARE",
    "Calibration",
    "HSVThresholds",
    "VolumeEstimate",
    "blood_mask",
    "calibrate",
    "check_image",
    "dark",
    "depth_and_unknown",
    "depth_map",
    "estimate",
    "estimate_volume",
    "frame_files",
    "plot_curve",
    "read_image",
    "segment",
    "smooth_image",
    "unreadable",
    "volume_curve",
]
