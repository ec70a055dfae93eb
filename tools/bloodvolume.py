"""Blood volume from endoscope images (paper §IV-B): HSV segmentation and a Beer–Lambert depth calibration.

**Segmentation.** A pixel is blood when its hue lies in one of the hue ranges (OpenCV units: hue 0–179, so red,
which wraps around hue 0, takes two ranges, e.g. 0–10 and 170–179) and its saturation and value lie within their
bounds (0–255). The thresholds are set by hand, as in the paper, and stored in the calibration.

**Depth.** Light that crosses blood of depth d is attenuated per colour channel c by Beer–Lambert,
``I_c = I0_c · exp(−μ_c · d)``, so each channel gives a depth ``d_c = (ln I0_c − ln I_c) / μ_c``. I0 (per
channel) is the median of the pixels that are not blood (the tissue, or an image of the empty cavity if one is given).
The calibration fits the μ_c from images of known volumes in two stages:

1. the *ratios* μ_c : μ_ref are a colour property and need no volumes: over the blood pixels where both channels
   are measurable, ``ln(I0_c/I_c)`` is proportional to ``ln(I0_ref/I_ref)``, fitted by least squares through 0;
2. one common scale, fitted by least squares so that ``Σ_blood depth · pixel_area`` matches the known volumes.

A pixel's depth combines its channels by inverse variance: with a fixed pixel noise, the depth read from channel c
has a standard deviation ∝ 1 / (μ_c I_c), so channel c weighs (μ_c I_c)², and a channel the sensor clipped (below 2
or above 253) weighs nothing. Depths are clipped at 0. **Volume** = Σ over blood pixels of depth × pixel area: depth in cm and area in
cm² per pixel give cm³ = ml.

Before either step an image is smoothed by a Gaussian of ``smooth`` pixels (default 1; 0: off), which keeps sensor
noise from biasing thin blood (a noisy pixel that passes the thresholds tends to look deeper than it is).

Images are read by OpenCV (BGR order); every array here is BGR too.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

CHANNELS = ("B", "G", "R")
"""Channel order of the images and of every per-channel value (OpenCV's BGR)."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
"""Files a folder of frames may hold (others are ignored)."""

CLIP_LOW, CLIP_HIGH = 2, 253
"""A channel value outside [CLIP_LOW, CLIP_HIGH] is taken as clipped by the sensor and not used for depth."""

SMOOTH = 1.0
"""Default Gaussian smoothing of an image before segmentation and depth [pixels, σ]."""

CALIBRATION_FORMAT = "hemosuction-bloodvolume-calibration"
CALIBRATION_VERSION = 1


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

    def __post_init__(self) -> None:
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
            "fit": self.fit,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"not a blood-volume calibration (expected \"format\": \"{CALIBRATION_FORMAT}\")")
        if d.get("version") != CALIBRATION_VERSION:
            raise ValueError(f"calibration version {d.get('version')!r}; this version reads {CALIBRATION_VERSION}")
        try:
            return cls(pixel_area=float(d["pixel_area_cm2"]), background=d["background"],
                       attenuation=d["attenuation_per_cm"], thresholds=HSVThresholds(**d["thresholds"]),
                       image_shape=d.get("image_shape"), smooth=float(d.get("smooth_px", SMOOTH)),
                       fit=d.get("fit") or {})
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
        return cls.from_dict(data)


def _absorbance(image: np.ndarray, background) -> np.ndarray:
    """ln(I0 / I) per pixel and channel, shape (H, W, 3); a value of 0 is read as 0.5 (below one count)."""
    i = np.maximum(image.astype(float), 0.5)
    return np.log(np.asarray(background, float))[None, None, :] - np.log(i)


def _valid(image: np.ndarray) -> np.ndarray:
    return (image >= CLIP_LOW) & (image <= CLIP_HIGH)


def _combined_depth(image: np.ndarray, background, attenuation) -> np.ndarray:
    """Per-pixel depth [cm] (for the given μ), the channels combined by inverse variance; shape (H, W)."""
    mu = np.asarray(attenuation, float)
    used = mu > 0
    a = _absorbance(image, np.where(used, background, 1.0))
    depth_c = np.where(used, a / np.where(used, mu, 1.0), 0.0)
    w = (mu[None, None, :] * image.astype(float)) ** 2 * (_valid(image) & used)
    total = w.sum(axis=2)
    # A pixel with every channel clipped falls back to equal inverse-variance weights on the used channels.
    fallback = np.broadcast_to(mu**2 * used, w.shape)
    w = np.where(total[..., None] > 0, w, fallback)
    return np.maximum((w * depth_c).sum(axis=2) / w.sum(axis=2), 0.0)


def depth_map(image, calib: Calibration, mask: np.ndarray | None = None) -> np.ndarray:
    """Blood depth per pixel [cm], shape (H, W); 0 outside the blood mask (default: the calibration's segmentation).

    The image is smoothed by the calibration's ``smooth`` first."""
    image = smooth_image(image, calib.smooth)
    mask = segment(image, calib.thresholds) if mask is None else np.asarray(mask, bool)
    depth = _combined_depth(image, calib.background, calib.attenuation)
    return np.where(mask, depth, 0.0)


@dataclass
class VolumeEstimate:
    """The blood one image shows."""

    volume_ml: float
    """Σ depth × pixel area over the blood pixels [ml = cm³]."""
    blood_pixels: int
    """Pixels segmented as blood."""
    area_cm2: float
    """Their area [cm²]."""
    mean_depth_cm: float
    """Their mean depth [cm] (0 when there is no blood)."""

    def to_dict(self) -> dict:
        return asdict(self)


def estimate(image, calib: Calibration, name: str = "image") -> VolumeEstimate:
    """The blood volume an image shows, by the calibration (its segmentation, depth model and pixel area)."""
    image = check_image(image, name)
    if calib.image_shape is not None and list(image.shape[:2]) != list(calib.image_shape):
        h, w = calib.image_shape
        raise ValueError(f"{name} is {image.shape[1]}x{image.shape[0]} pixels but the calibration was made on "
                         f"{w}x{h} images (the pixel area would not apply)")
    mask = segment(smooth_image(image, calib.smooth), calib.thresholds)
    depth = depth_map(image, calib, mask)
    n = int(mask.sum())
    volume = float(depth.sum() * calib.pixel_area)
    return VolumeEstimate(volume_ml=volume, blood_pixels=n, area_cm2=n * calib.pixel_area,
                          mean_depth_cm=float(depth[mask].mean()) if n else 0.0)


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


def calibrate(images, volumes, pixel_area: float, *, thresholds: HSVThresholds | None = None,
              background_image=None, smooth: float = SMOOTH, names: list[str] | None = None) -> Calibration:
    """Fit the Beer–Lambert depth model to images (BGR arrays) of known blood volumes [ml].

    ``pixel_area`` [cm² / pixel] is the tissue area one pixel covers. I0 per channel is the median of the non-blood
    pixels of all the images, or of ``background_image`` (the empty cavity) when given. Every image is smoothed by
    a Gaussian of ``smooth`` pixels first (kept in the calibration for the estimates). Needs at least two images
    with their volumes, all of one size, and at least one with blood.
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
    if not (isinstance(pixel_area, (int, float)) and math.isfinite(pixel_area) and pixel_area > 0):
        raise ValueError(f"pixel area must be a finite area > 0 [cm^2 per pixel], got {pixel_area!r}")
    _same_size(images, names)
    if not (isinstance(smooth, (int, float)) and math.isfinite(smooth) and smooth >= 0):
        raise ValueError(f"smooth must be a finite σ >= 0 [pixels], got {smooth!r}")
    images = [smooth_image(im, smooth) for im in images]
    masks = [segment(im, thresholds) for im in images]
    for m, v, name in zip(masks, vols, names):
        if v > 0 and not m.any():
            raise ValueError(f"{name}: no pixel is segmented as blood although its volume is {v:g} ml (check the "
                             "HSV thresholds)")

    # I0: the unattenuated tissue.
    if background_image is not None:
        bg_img = smooth_image(check_image(background_image, "background image"), smooth)
        if bg_img.shape[:2] != images[0].shape[:2]:
            raise ValueError(f"images of different sizes: the background image is {bg_img.shape[1]}x"
                             f"{bg_img.shape[0]} pixels, {names[0]} is {images[0].shape[1]}x{images[0].shape[0]}")
        tissue = bg_img.reshape(-1, 3)
    else:
        tissue = np.concatenate([im[~m] for im, m in zip(images, masks)], axis=0)
        if len(tissue) == 0:
            raise ValueError("calibration: every pixel of every image is blood, so the tissue's own colour (I0) is "
                             "unknown; give an image of the empty cavity as the background")
    background = np.median(tissue.astype(float), axis=0)
    usable = (background >= CLIP_LOW) & (background <= CLIP_HIGH)
    if not usable.any():
        raise ValueError(f"calibration: the tissue's colour {background.tolist()} (B, G, R) is clipped in every "
                         "channel; reduce the exposure")

    # Stage 1: the ratios μ_c / μ_ref from the colour of the blood pixels.
    blood = np.concatenate([im[m] for im, m in zip(images, masks)], axis=0)
    a = _absorbance(blood.reshape(-1, 1, 3), np.where(usable, background, 1.0)).reshape(-1, 3)
    ok = _valid(blood)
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

    # Stage 2: the common scale, by least squares on the volumes: V_k = s · A · Σ_blood depth_k(μ = ratio).
    sums = np.array([_combined_depth(im, background, ratio)[m].sum() for im, m in zip(images, masks)])
    predictors = sums * pixel_area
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
    }
    return Calibration(pixel_area=float(pixel_area), background=background.tolist(),
                       attenuation=attenuation.tolist(), thresholds=thresholds,
                       image_shape=list(images[0].shape[:2]), smooth=float(smooth), fit=fit)


# ----------------------------------------------------------------------------------------------------------
# A suction curve over a folder of frames (the paper's Fig. 7).
# ----------------------------------------------------------------------------------------------------------


def frame_files(folder) -> list[Path]:
    """The image files of a folder, sorted by name; a ValueError when there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"no such folder {str(folder)!r}")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ValueError(f"{str(folder)!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def volume_curve(files, calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """Volumes [ml] of a sequence of frames and the same normalised by the first frame's (paper Fig. 7)."""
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
        volumes.append(estimate(image, calib, f.name).volume_ml)
    v = np.asarray(volumes)
    if not v[0] > 0:
        raise ValueError(f"the first frame {files[0].name} shows no blood, so the curve cannot be normalised by it")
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
    "Calibration",
    "HSVThresholds",
    "VolumeEstimate",
    "calibrate",
    "check_image",
    "depth_map",
    "estimate",
    "estimate_volume",
    "frame_files",
    "plot_curve",
    "read_image",
    "segment",
    "smooth_image",
    "volume_curve",
]
