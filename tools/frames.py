"""Camera frames in a folder, read as the blood's thickness that the controller corrects its simulation toward
(``hemosuction run --observe DIR``).

A folder of frames is either

- **a render** (``hemosuction render``: ``render.json``, ``empty.png``, ``frames/frame_SSSSS.png``): the camera and
  the colour model come from ``render.json``, and the thickness of a pixel is read by Beer–Lambert over the empty
  cavity's pixel, ``D = ln(I0 / I) / μ`` in the green and the red channel. A pixel where the two disagree by more
  than ``CONSISTENCY`` cm (the tool, or anything else that is not blood over tissue) is **unknown** (NaN): a
  correction leaves the simulation as it is there. Or
- **a camera's frames** (``frame_SSSSS.png`` in the folder, e.g. written by a lab's own grabber while the robot
  runs), read with a ``hemosuction bloodvolume`` calibration (``tools.bloodvolume.depth_map``: HSV segmentation,
  per-channel Beer–Lambert); the camera is then the scene's (``scenes.scene_camera``), whose image size the frames
  must have.

SSSSS is the simulation step the frame shows (warm-up steps included, as ``hemosuction render`` numbers them).
``thickness(step)`` waits up to ``timeout`` seconds for a frame that is not there yet (a live camera) and returns
None if it does not come.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

CONSISTENCY = 0.25
"""Largest disagreement between the green and red channels' thickness of a pixel that still reads as blood [cm]."""


class FrameFolder:
    """The frames in ``folder`` (module docstring). ``camera``: the scene's, used where the folder is not a render;
    ``calibration``: a ``tools.bloodvolume.Calibration`` (needed where the folder is not a render); ``timeout``:
    seconds to wait for a frame. Raises ValueError naming what is missing or wrong."""

    def __init__(self, folder, *, camera=None, calibration=None, timeout: float = 0.0):
        from hemosuction.scenes import Camera

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ValueError(f"{self.folder}: no such folder of frames")
        if not (math.isfinite(timeout) and timeout >= 0):
            raise ValueError(f"timeout: expected a finite number of seconds >= 0, got {timeout!r}")
        self.timeout = float(timeout)
        self.calibration = calibration
        info_path = self.folder / "render.json"
        self.render = None
        if info_path.is_file():
            try:
                info = json.loads(info_path.read_text())
                c, model = info["camera"], info["colour_model"]
                self.camera = Camera(fx=c["fx"], fy=c["fy"], cx=c["cx"], cy=c["cy"], pose=np.asarray(c["pose"]),
                                     width=c["width"], height=c["height"])
                self.attenuation = np.asarray(model["attenuation_rgb_per_cm"], dtype=float)
                empty = self.folder / info.get("empty", "empty.png")
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{info_path}: not a render's description ({exc})") from None
            self.background = _read_rgb(empty).astype(float)
            if self.background.shape[:2] != (self.camera.height, self.camera.width):
                raise ValueError(f"{empty}: {self.background.shape[1]} x {self.background.shape[0]} pixels, the "
                                 f"camera's are {self.camera.width} x {self.camera.height}")
            self.render = info
            self.frames = self.folder / "frames"
        else:
            if calibration is None:
                raise ValueError(f"{self.folder}: holds no render.json, so its frames need a calibration "
                                 "(--calibration CAL.json from 'hemosuction bloodvolume calibrate')")
            if camera is None or camera.width is None:
                raise ValueError("FrameFolder: frames without a render.json need the scene's camera")
            self.camera = camera
            self.frames = self.folder

    def path(self, step: int) -> Path:
        """The file of the frame of ``step``."""
        return self.frames / f"frame_{int(step):05d}.png"

    def thickness(self, step: int) -> np.ndarray | None:
        """The blood's thickness [cm] (rows, columns) the frame of ``step`` shows, NaN where it cannot be read (a
        render's tool); None if the frame does not come within ``timeout``."""
        path = self.path(step)
        deadline = time.monotonic() + self.timeout
        while not path.is_file():
            if time.monotonic() >= deadline:
                return None
            time.sleep(min(0.05, max(deadline - time.monotonic(), 0.0)))
        rgb = _read_rgb(path)
        if rgb.shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(f"{path}: {rgb.shape[1]} x {rgb.shape[0]} pixels, the camera's are "
                             f"{self.camera.width} x {self.camera.height}")
        if self.render is None:
            from .bloodvolume import depth_map

            return depth_map(rgb[..., ::-1], self.calibration)
        return read_thickness(rgb, self.background, self.attenuation)


def read_thickness(rgb: np.ndarray, background: np.ndarray, attenuation) -> np.ndarray:
    """Beer–Lambert thickness [cm] of an RGB frame over the empty cavity's frame, from the green channel (the most
    absorbed one that does not saturate first) and checked against the red: NaN where the two disagree by more than
    ``CONSISTENCY`` or the background is too dark to read."""
    rgb = np.asarray(rgb, dtype=float)
    background = np.asarray(background, dtype=float)
    mu = np.asarray(attenuation, dtype=float)
    green = np.log(np.maximum(background[..., 1], 0.5) / np.maximum(rgb[..., 1], 0.5)) / mu[1]
    red = np.log(np.maximum(background[..., 0], 0.5) / np.maximum(rgb[..., 0], 0.5)) / mu[0]
    tolerance = CONSISTENCY + 0.5 / (mu[0] * np.maximum(rgb[..., 0], 0.5))  # red's 8-bit step, in cm
    out = np.maximum(green, 0.0)
    unknown = (np.abs(green - red) > tolerance) | (background[..., 1] < 20.0)
    return np.where(unknown, np.nan, out)


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: cannot be read as an image")
    return image[..., ::-1]


__all__ = ["CONSISTENCY", "FrameFolder", "read_thickness"]
