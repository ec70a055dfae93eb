"""What ``render_mode="rgb_array"`` shows: the cavity from above, the blood shaded by Beer–Lambert.

Each pixel is the tissue's colour, lit by a fixed light from the tissue's slope (the height map's gradient), and
attenuated per channel through the blood above it, ``I = I_tissue · exp(−μ · depth)`` with the depth from
``pbf.BloodMap``: the model ``tools.bloodvolume`` inverts. Where no tissue lies below a pixel it is dark grey; the
nozzle is a dark disc of radius ``NOZZLE_RADIUS`` and the tool box's x–z outline is drawn in blue.
"""

from __future__ import annotations

import numpy as np

TISSUE_RGB = np.array([220.0, 185.0, 170.0])
"""Unattenuated tissue, pale pink (R, G, B) [0–255]."""
BLOOD_ATTENUATION_RGB = np.array([0.4, 6.0, 8.0])
"""Blood's attenuation μ per channel (R, G, B) [1/cm]: red passes, green and blue are absorbed."""
LIGHT = np.array([0.35, 1.0, 0.25]) / np.linalg.norm([0.35, 1.0, 0.25])
"""Direction towards the light (x, y, z)."""
NOZZLE_RADIUS = 0.25
"""Radius of the nozzle's disc [cm]."""
RENDER_WIDTH = 320
"""Width of a rendered frame [pixels]; the height follows the cavity's aspect."""


def render_top_view(depth: np.ndarray, heights: np.ndarray, pixel_size: float, *, floor: float,
                    nozzle_pixel=None, tool_box_pixels=None) -> np.ndarray:
    """An RGB frame (H, W, 3) uint8 from a blood depth map [cm] and a tissue height map [cm] of the same shape.

    ``floor``: the height a pixel without tissue has [cm]; ``nozzle_pixel``: (row, column) of the nozzle;
    ``tool_box_pixels``: ((row0, col0), (row1, col1)) of the tool box's corners."""
    dz, dx = np.gradient(heights.astype(float), pixel_size)
    normal = np.stack([-dx, np.ones_like(dx), -dz], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    light = 0.35 + 0.65 * np.clip(normal @ LIGHT, 0.0, 1.0)
    base = TISSUE_RGB[None, None, :] * light[..., None]
    base[heights <= floor + 1e-6] = 40.0
    image = base * np.exp(-BLOOD_ATTENUATION_RGB[None, None, :] * np.asarray(depth, float)[..., None])
    rows, cols = depth.shape
    if tool_box_pixels is not None:
        (r0, c0), (r1, c1) = np.clip(np.asarray(tool_box_pixels, int), 0, [[rows - 1, cols - 1]])
        image[r0:r1 + 1, [c0, c1]] = (60, 120, 220)
        image[[r0, r1], c0:c1 + 1] = (60, 120, 220)
    if nozzle_pixel is not None:
        v, u = np.mgrid[0:rows, 0:cols]
        r = NOZZLE_RADIUS / pixel_size
        image[(v - nozzle_pixel[0]) ** 2 + (u - nozzle_pixel[1]) ** 2 <= r * r] = (25, 25, 25)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def render_shape(scene) -> tuple[int, int]:
    """(rows, columns) of a rendered frame of ``scene``'s domain: ``RENDER_WIDTH`` wide, square pixels."""
    ex = float(scene.domain_max[0] - scene.domain_min[0])
    ez = float(scene.domain_max[2] - scene.domain_min[2])
    return max(1, int(np.ceil(RENDER_WIDTH * ez / ex))), RENDER_WIDTH


__all__ = ["BLOOD_ATTENUATION_RGB", "TISSUE_RGB", "render_shape", "render_top_view"]
