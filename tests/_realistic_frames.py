"""Realistic-looking test frames for the blood-volume estimator (issue 17, item 7), and a plain calibration set.

Imported by the tests as ``_realistic_frames`` (pytest puts tests/ on the path). Numpy and OpenCV only; every frame
is a deterministic function of its seed. Images are 8-bit BGR, 160 x 120 pixels of 1 mm (0.01 cm² each), like the
frames of ``tests/test_bloodvolume.py``.

**Calibration frames** (:func:`calibration_set`) follow exactly the model that ``tools/bloodvolume.py`` assumes:
one uniform tissue colour ``TISSUE`` under uniform light, a bowl-shaped pool whose flat surface sits at a level,
pure Beer–Lambert per channel with the attenuations ``MU``, Gaussian pixel noise of 1.5 counts, no highlights.

**Test frames** (:func:`realistic_frame`) differ from that model in every one of these ways:

* *geometry*: 2–4 pools of uneven depth (elliptic, 8–30 px semi-axes, rotated, with a smooth random ±35 % relief,
  peak depths 0.08–0.8 cm, some thin films) whose depth tapers to 0 over several pixels (profile ∝ (1 − q)², q
  the squared elliptic radius), so that a large part of each pool's rim is thinner than the ≈ 0.03 cm that the
  default HSV saturation threshold needs;
* *tissue*: a per-frame tissue colour jittered by ±4 % per channel around ``TISSUE``, times a smooth random texture
  in log intensity: a coarse part common to the channels (±4–6 %, Gaussian-filtered noise of σ 45–60 px, larger
  than a pool), a per-channel part (±1.5 %, σ 45–60 px) and a fine part (±2–3 %, σ 1.5–3 px, finer than a pool);
  with 2–3 purplish vessels (curved streaks of 1.5–3 px σ, darker by up to 8 % in B, 18 % in G, 2 % in R) that also
  run under the blood;
* *lighting*: everything is multiplied by a vignetting (down to 0.72–0.85 in the corners) times a linear gradient of
  ±8–14 % in a random direction, times 0.97–1.05;
* *attenuation and colour*: the blood's per-channel attenuations are ``MU × (1.06, 0.97, 1.02)`` (not ``MU``), and
  a veiling glare of (2, 1.5, 1) counts × lighting is added everywhere (light scattered in the optics), so that no
  channel goes dark under deep blood;
* *specular highlights*: 1–3 saturated white blobs (σ 0.7–1.6 px, alpha peaking at 1.2–2.5 and clipped to 1, so their
  cores clip at 255) on blood deeper than 0.12 cm, and 1–2 on the wet tissue;
* *sensor*: noise of sqrt(1.5² + 0.01·I) counts (a shot-noise part), then rounding and clipping to 0–255.

What no estimator can know and these frames therefore keep small: tissue-colour variation at the scale of a pool
(the I0 under the blood is then not seen anywhere; the R channel, μ = 0.4 / cm, turns 1 % of I0 into 0.025 cm of
depth), and a change of the blood's own attenuation in R (a deep pool is read from R alone, so its volume errs by
the same fraction).

The true volume is Σ depth × pixel area over the rendered depth field (the blood under a highlight counts).
"""

from __future__ import annotations

import cv2
import numpy as np

H, W = 120, 160
PIXEL_AREA = 0.01
"""cm² per pixel (1 mm pixels)."""
TISSUE = np.array([170.0, 185.0, 220.0])
"""I0 of the calibration frames (B, G, R): pale pink tissue."""
MU = np.array([8.0, 6.0, 0.4])
"""Attenuation the calibration frames are rendered with (B, G, R) [1/cm]."""
MU_TEST = MU * np.array([1.06, 0.97, 1.02])
"""Attenuation of the test frames' blood (B, G, R) [1/cm]."""
VEIL = np.array([2.0, 1.5, 1.0])
"""Veiling glare added to the test frames (B, G, R) [counts, times the lighting]."""
CALIBRATION_LEVELS = (0.3, 0.6, 1.0)
"""Surface levels of the calibration frames' bowl pool [cm]."""
TEST_SEEDS = tuple(range(16))
"""The fixed set of realistic test frames."""


def _uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def plain_frame(level: float, seed: int, noise: float = 1.5, shape=(H, W)) -> tuple[np.ndarray, float]:
    """A calibration frame (the estimator's own model): a bowl pool at ``level`` [cm]; the image and its volume."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    bowl = 1.2 * (((xx - w / 2) / (0.375 * w)) ** 2 + ((yy - h / 2) / (0.375 * h)) ** 2)
    depth = np.maximum(level - bowl, 0.0)
    image = TISSUE * np.exp(-MU * depth[..., None]) + np.random.default_rng(seed).normal(0.0, noise, (h, w, 3))
    return _uint8(image), float(depth.sum() * PIXEL_AREA)


def calibration_set(seed: int = 0) -> tuple[list[np.ndarray], list[float]]:
    """Three plain frames at ``CALIBRATION_LEVELS`` and their volumes [ml]."""
    frames = [plain_frame(level, seed + k) for k, level in enumerate(CALIBRATION_LEVELS)]
    return [f[0] for f in frames], [f[1] for f in frames]


def smooth_field(rng: np.random.Generator, shape, scale_px: float) -> np.ndarray:
    """A smooth random field of zero mean and unit standard deviation, correlation length ≈ ``scale_px``."""
    f = cv2.GaussianBlur(rng.normal(size=shape), (0, 0), scale_px, borderType=cv2.BORDER_REFLECT)
    return (f - f.mean()) / f.std()


def lighting(rng: np.random.Generator, shape=(H, W)) -> np.ndarray:
    """A smooth illumination: vignetting times a linear gradient in a random direction, shape (H, W)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    u, v = (xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)
    corner = rng.uniform(0.72, 0.85)  # the vignetting's value in the corners
    vignette = 1.0 - (1.0 - corner) * (u**2 + v**2) / 2.0
    angle = rng.uniform(0, 2 * np.pi)
    gradient = 1.0 + rng.uniform(0.08, 0.14) * (u * np.cos(angle) + v * np.sin(angle)) / np.sqrt(2)
    return vignette * gradient * rng.uniform(0.97, 1.05)


def tissue(rng: np.random.Generator, shape=(H, W)) -> np.ndarray:
    """The tissue's own colour (I0 without the lighting), shape (H, W, 3): jittered, textured, with vessels."""
    h, w = shape
    base = TISSUE * rng.uniform(0.96, 1.04, 3)
    coarse = rng.uniform(0.04, 0.06) * smooth_field(rng, shape, rng.uniform(45, 60))  # larger than a pool
    fine = rng.uniform(0.02, 0.03) * smooth_field(rng, shape, rng.uniform(1.5, 3.0))  # finer than a pool
    per = np.stack([smooth_field(rng, shape, rng.uniform(45, 60)) for _ in range(3)], axis=-1)
    log_t = np.log(base) + (coarse + fine)[..., None] + 0.015 * per
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    for _ in range(rng.integers(2, 4)):  # vessels: curved darker streaks
        horizontal = rng.random() < 0.5
        t, s = (xx, yy) if horizontal else (yy, xx)
        length = w if horizontal else h
        across = h if horizontal else w
        centre = rng.uniform(0.1, 0.9) * across + rng.uniform(4, 10) * np.sin(
            2 * np.pi * t / length * rng.uniform(0.5, 1.5) + rng.uniform(0, 2 * np.pi))
        width = rng.uniform(1.5, 3.0)
        profile = np.exp(-0.5 * ((s - centre) / width) ** 2)
        log_t -= profile[..., None] * np.array([0.08, 0.18, 0.02]) * rng.uniform(0.7, 1.0)
    return np.exp(log_t)


def pools(rng: np.random.Generator, shape=(H, W)) -> tuple[np.ndarray, list[tuple[float, float, float]]]:
    """The blood depth [cm], shape (H, W): 2–4 uneven pools with thin tapering rims; and (x, y, peak) per pool."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    depth = np.zeros(shape)
    centres = []
    for _ in range(rng.integers(2, 5)):
        cx, cy = rng.uniform(0.18, 0.82) * w, rng.uniform(0.2, 0.8) * h
        a, b = rng.uniform(10, 30), rng.uniform(8, 22)
        th = rng.uniform(0, np.pi)
        u = ((xx - cx) * np.cos(th) + (yy - cy) * np.sin(th)) / a
        v = (-(xx - cx) * np.sin(th) + (yy - cy) * np.cos(th)) / b
        q = u**2 + v**2
        peak = rng.choice([rng.uniform(0.08, 0.2), rng.uniform(0.2, 0.8)], p=[0.3, 0.7])
        relief = 1.0 + 0.35 * np.tanh(smooth_field(rng, shape, rng.uniform(5, 10)))
        depth = np.maximum(depth, peak * relief * np.maximum(1.0 - q, 0.0) ** 2)
        centres.append((cx, cy, peak))
    return depth, centres


def _blob(shape, x: float, y: float, sigma: float, peak: float) -> np.ndarray:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    return np.minimum(peak * np.exp(-0.5 * ((xx - x) ** 2 + (yy - y) ** 2) / sigma**2), 1.0)


def highlights(rng: np.random.Generator, depth: np.ndarray) -> np.ndarray:
    """Alpha of the specular highlights, shape (H, W) in [0, 1]: some on deeper blood, some on the tissue."""
    shape = depth.shape
    alpha = np.zeros(shape)
    deep = np.argwhere(depth > 0.12)
    if len(deep):
        for _ in range(int(rng.integers(1, 4))):
            y, x = deep[rng.integers(len(deep))]
            alpha = np.maximum(alpha, _blob(shape, x, y, rng.uniform(0.7, 1.6), rng.uniform(1.2, 2.5)))
    dry = np.argwhere(depth == 0)
    for _ in range(int(rng.integers(1, 3))):
        y, x = dry[rng.integers(len(dry))]
        alpha = np.maximum(alpha, _blob(shape, x, y, rng.uniform(0.7, 1.6), rng.uniform(1.2, 2.5)))
    return alpha


def compose(depth, tissue_bgr, light, alpha, rng, mu=MU_TEST, veil=VEIL, noise=True) -> np.ndarray:
    """The test frame from its parts: Beer–Lambert with ``mu``, lighting, veiling glare, highlights, noise."""
    image = tissue_bgr * np.exp(-np.asarray(mu) * depth[..., None])
    image = light[..., None] * (image + np.asarray(veil))
    image = (1 - alpha[..., None]) * image + alpha[..., None] * 255.0
    if noise:
        image = image + rng.normal(size=image.shape) * np.sqrt(1.5**2 + 0.01 * image)
    return _uint8(image)


def realistic_frame(seed: int, shape=(H, W)) -> tuple[np.ndarray, float]:
    """A test frame (see the module docstring for how it differs from the calibration's model) and its volume."""
    rng = np.random.default_rng(10_000 + seed)
    depth, _ = pools(rng, shape)
    t = tissue(rng, shape)
    light = lighting(rng, shape)
    alpha = highlights(rng, depth)
    return compose(depth, t, light, alpha, rng), float(depth.sum() * PIXEL_AREA)


def frame_set(seeds=TEST_SEEDS) -> list[tuple[np.ndarray, float]]:
    """The fixed set of realistic frames (images and volumes [ml])."""
    return [realistic_frame(s) for s in seeds]

