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
  must have. A pixel clipped black or white in every channel that the calibration does not read as blood is
  unknown (``calibrated_thickness``): a frame without light or signal is not an empty pool; so is a dark pixel
  beside the pool without blood's colour (``bloodvolume.depth_and_unknown``: the tool, which may hide blood).

SSSSS is the simulation step the frame shows (warm-up steps included, as ``hemosuction render`` numbers them).
``thickness(step)`` waits up to ``timeout`` seconds for a frame that is not there yet or cannot be decoded yet (a
live camera; a grabber should still write each frame under another name and rename it when complete) and returns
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


def _frame_step(path: Path) -> int | None:
    """The step of a frame named frame_SSSSS.png (five digits), or None."""
    tail = path.stem[len("frame_"):]
    return int(tail) if len(tail) == 5 and tail.isdigit() else None


INTERRUPTED_IN = {"warmup": "the warm-up", "start": "the start-point search", "control": "control"}
"""How a message names the phase an interrupted render stopped in (its render.json's ``interrupted_in``)."""


def unfinished_render(folder: Path) -> bool:
    """Whether ``folder`` holds what a render makes first (its frames/ and masks/ folders, made before any frame)
    but not the render.json it writes last: a render that was killed."""
    return (folder / "frames").is_dir() and (folder / "masks").is_dir() and not (folder / "render.json").is_file()


def render_hint(folder: Path) -> str:
    """What a folder without render.json is, where it is part of a render: the frames folder of one (give the
    render's folder), or a render that did not finish (render.json is written last)."""
    if folder.name == "frames" and (folder.parent / "render.json").is_file():
        return f"; it is the frames folder of the render {folder.parent}: give that folder itself"
    if folder.name in ("masks", "depth") and (folder.parent / "render.json").is_file():
        return f"; it holds the {folder.name} of the render {folder.parent}, not its frames: give that folder itself"
    if unfinished_render(folder):
        return ("; it looks like a render that did not finish (a render's frames/ and masks/ but no render.json, "
                "which a render writes last): remove it and render again, or render into a new folder")
    return ""


class FrameFolder:
    """The frames in ``folder`` (module docstring). ``camera``: the scene's, used where the folder is not a render
    (frames of another size but the same proportions take it at their size, ``Camera.resized``); ``calibration``: a
    ``tools.bloodvolume.Calibration`` (needed where the folder is not a render, refused where it is); ``timeout``:
    seconds to wait for a frame; ``stop()``: True ends a wait (Ctrl-C); ``on_wait(path)``: called once when a wait
    for a frame begins. Raises ValueError naming what is missing or wrong."""

    def __init__(self, folder, *, camera=None, calibration=None, timeout: float = 0.0, stop=None, on_wait=None):
        from hemosuction.scenes import Camera

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ValueError(f"{self.folder}: no such folder of frames")
        if not (math.isfinite(timeout) and timeout >= 0):
            raise ValueError(f"timeout: expected a finite number of seconds >= 0, got {timeout!r}")
        self.timeout = float(timeout)
        self.calibration = calibration
        self.stop = stop
        self.on_wait = on_wait
        self.size_note = ""
        """Where the frames are of another size than the scene's camera states: what was done about it."""
        self.timeout_note = ""
        """Where a timeout was given for a finished render's folder, which is not waited on: said so."""
        info_path = self.folder / "render.json"
        self.render = None
        if info_path.is_file():
            if calibration is not None:
                raise ValueError(f"{self.folder} is a render (render.json): its frames are read with its own colour "
                                 "model, so a calibration is not used; leave --calibration out")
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
            self.source = "render"
            if self.timeout > 0:  # render.json is written last: no frame will come after it
                self.timeout_note = (f"{self.folder} is a finished render (its render.json is written last): every "
                                     f"frame it will have is there, so the run does not wait {self.timeout:g} s "
                                     "(--observe-timeout) for one it lacks")
                self.timeout = 0.0
        else:
            if calibration is None:
                raise ValueError(f"{self.folder}: holds no render.json, so its frames need a calibration "
                                 "(--calibration CAL.json from 'hemosuction bloodvolume calibrate')"
                                 + render_hint(self.folder))
            if camera is None or camera.width is None:
                raise ValueError("FrameFolder: frames without a render.json need the scene's camera")
            self.camera = camera
            self.frames = self.folder
            self.source = "calibration"
            present = self.steps()
            shape = getattr(calibration, "image_shape", None)
            if present:
                self._settle_size(self.path(present[0]))
            elif shape is not None:  # a live folder, still empty: the frames will be the calibration's size
                self._settle_size(None, tuple(int(v) for v in shape))

    def _settle_size(self, first: Path | None, size: tuple[int, int] | None = None) -> None:
        """Take the scene camera at the frames' size (same proportions), and check the calibration's: the size of
        the frame ``first``, or ``size`` (rows, columns) where there is no frame yet (the calibration's)."""
        if first is not None:
            rows, cols = _read_rgb(first).shape[:2]
        else:
            rows, cols = size
            first = f"{self.frames} (frames of the calibration's {cols} x {rows} pixels)"
        cam = self.camera
        if (rows, cols) != (cam.height, cam.width):
            if abs(round(cols * cam.height / cam.width) - rows) > 1:
                raise ValueError(
                    f"{first}: {cols} x {rows} pixels, not in the proportions of the scene's camera ({cam.width} x "
                    f"{cam.height}); give the stage the camera that took the frames (a UsdGeom.Camera with "
                    "hemosuction:role = \"camera\" and hemosuction:camera:resolution)")
            self.camera = cam.resized(cols)
            self.size_note = (f"the frames are {cols} x {rows} pixels and the scene's camera {cam.width} x "
                              f"{cam.height}: the camera is taken at the frames' size (the same field of view)")
        shape = getattr(self.calibration, "image_shape", None)
        if shape is not None and tuple(shape) != (rows, cols):
            raise ValueError(f"{first}: {cols} x {rows} pixels, the calibration was made on {shape[1]} x {shape[0]} "
                             "frames (its pixel area would not hold); calibrate on frames of this camera")

    def steps(self) -> list[int]:
        """The steps of the frames now in the folder, in order."""
        return sorted(s for s in map(_frame_step, self.frames.glob("frame_*.png")) if s is not None)

    def check_steps(self, wanted: list[int], waits: bool = True) -> None:
        """Raise if the folder holds frames but none at the steps a run will read (``wanted``): a numbering that does
        not match (frames count simulation steps from the start of the warm-up, five digits); or, where the run does
        not wait for frames (``waits`` False: no timeout, so no grabber can still write them), if it holds none at
        all."""
        present = self.steps()
        others = sorted(p.name for p in self.frames.glob("frame_*.png"))
        cut = self.render or {}
        if not present and not others and cut.get("interrupted"):  # no grabber will add to a render's folder
            raise ValueError(f"{self.frames}: holds no frames: the render was interrupted (in "
                             f"{INTERRUPTED_IN.get(cut.get('interrupted_in'), '?')}, after {cut.get('steps_done')} "
                             "steps; render.json) before it wrote one")
        if not present and not others and (self.render is not None or not waits):
            images = self.other_images()
            text = f"{self.frames}: holds no frames (frame_SSSSS.png)" + (
                f" but {len(images)} other image(s) ({images[0]}, …): frames are read as PNG only" if images else "")
            if self.render is not None:  # no grabber adds to a finished render's folder, whatever the wait
                raise ValueError(text + "; the render is finished (its render.json is written last), so none will "
                                 "come")
            raise ValueError(text + ", and a run that does not wait for them (--observe-timeout 0) would observe "
                             "nothing; give a timeout for a live grabber")
        if not present and others:
            raise ValueError(f"{self.frames}: its frames ({others[0]}, …) are not named frame_SSSSS.png with SSSSS the "
                             "simulation step in five digits")
        if present and not set(present) & set(wanted):
            why = (f"the render was interrupted (in {INTERRUPTED_IN.get(cut.get('interrupted_in'), '?')}, after "
                   f"{cut.get('steps_done')} steps; render.json), before the first" if cut.get("interrupted") else
                   "frames are numbered by the simulation step counted from the start of the warm-up")
            raise ValueError(f"{self.frames}: none of its {len(present)} frames (steps {present[0]}–{present[-1]}) "
                             f"is at a step this run corrects at ({', '.join(map(str, wanted[:4]))}, …): {why}")

    def other_images(self) -> list[str]:
        """Images in the frames' folder that are not PNG (frames are read as PNG only)."""
        kinds = (".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
        return sorted(p.name for p in (self.frames.iterdir() if self.frames.is_dir() else ())
                      if p.suffix.lower() in kinds)

    def strays(self) -> list[str]:
        """Files named like a frame that are not read: frame_*.png whose step is not five digits."""
        return sorted(p.name for p in self.frames.glob("frame_*.png") if _frame_step(p) is None)

    def differences(self, scene, settings: dict, policy: str) -> tuple[list[str], list[str]]:
        """What of a render's run differs from this one's: (errors, warnings). Another tissue solid or another
        warm-up makes the frames another cavity's or another moment's, so the run must not go on (errors); another
        scene name (the same solid), another policy, or fewer control steps than the run has, are warnings."""
        if self.render is None:
            return [], []
        r, errors, warnings = self.render, [], []
        rendered = r.get("settings", {})
        for what, there, here in (("tissue solid", r.get("solid_hash"), scene.solid_hash),
                                  ("warm-up", rendered.get("warmup"), settings["warmup"])):
            if there is not None and there != here:
                errors.append(f"was rendered with {what} {there}, this run has {here}: its frames show another "
                              + ("cavity" if what == "tissue solid" else "moment of the bleed (frame_SSSSS counts "
                                 "steps from the start of the warm-up)"))
        if r.get("scene") != scene.name and r.get("solid_hash") == scene.solid_hash:
            warnings.append(f"{self.folder} was rendered from scene {r.get('scene')}, this run's is {scene.name} "
                            "(the same tissue solid)")
        if r.get("policy") != policy:
            warnings.append(f"{self.folder} was rendered with policy {r.get('policy')}, this run has {policy}: the "
                            "frames are a recording of that run's suction, they do not follow this run's nozzle")
        steps = rendered.get("steps")
        if isinstance(steps, int) and steps < settings["steps"] and not r.get("interrupted"):  # (else said of that)
            warnings.append(f"{self.folder} was rendered for {steps} control steps, this run has {settings['steps']}: "
                            f"the corrections after step {steps} find no frame")
        return errors, warnings

    def check_frame(self, step: int) -> None:
        """Raise ``ValueError`` naming the file if the frame of ``step`` is in the folder but cannot be read or has
        another size than the camera's (a missing one is no error: a live grabber may still write it)."""
        path = self.path(step)
        if not path.is_file():
            return
        rgb = _try_read_rgb(path)
        if rgb is None:
            raise ValueError(f"{path}: cannot be read as an image")
        if rgb.shape[:2] != (self.camera.height, self.camera.width):
            raise ValueError(f"{path}: {rgb.shape[1]} x {rgb.shape[0]} pixels, the camera's are {self.camera.width} x "
                             f"{self.camera.height}" + (" (the render's, render.json)" if self.render is not None else
                                                        ""))

    def path(self, step: int) -> Path:
        """The file of the frame of ``step``."""
        return self.frames / f"frame_{int(step):05d}.png"

    def thickness(self, step: int) -> np.ndarray | None:
        """The blood's thickness [cm] (rows, columns) the frame of ``step`` shows, NaN where it cannot be read (a
        render's tool); None if ``stop()`` ends the wait. A frame that does not come within ``timeout`` (a frame being
        written is waited for, as a missing one is), cannot be read, or has another size than the camera's raises
        ``mpc.FrameSkipped`` with the reason, naming the file: the run skips that correction and goes on."""
        from hemosuction.mpc import FrameSkipped

        path = self.path(step)
        deadline = time.monotonic() + self.timeout
        told = False
        while True:
            rgb = _try_read_rgb(path)
            if rgb is not None or time.monotonic() >= deadline or (self.stop is not None and self.stop()):
                break
            if not told and self.on_wait is not None:
                self.on_wait(path)
                told = True
            time.sleep(min(0.05, max(deadline - time.monotonic(), 0.0)))
        if rgb is None:
            if self.stop is not None and self.stop():
                return None
            what = "cannot be read as an image" if path.is_file() else "is not there"
            raise FrameSkipped(f"{path} {what}" + (f" (after {self.timeout:g} s)" if self.timeout > 0 else ""))
        if rgb.shape[:2] != (self.camera.height, self.camera.width):
            raise FrameSkipped(f"{path}: {rgb.shape[1]} x {rgb.shape[0]} pixels, the camera's are "
                               f"{self.camera.width} x {self.camera.height}")
        if self.render is None:
            from .bloodvolume import depth_and_unknown

            depth, unknown = depth_and_unknown(rgb[..., ::-1], self.calibration)
            return np.where(unknown, np.nan, depth)
        return read_thickness(rgb, self.background, self.attenuation)


def calibrated_thickness(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """A calibrated frame's thickness [cm] (``depth``, read by ``tools.bloodvolume.depth_map`` from ``rgb``), NaN
    where the frame shows nothing (``bloodvolume.unreadable``: clipped black in every channel, or white and not read
    as blood). The calibration's segmentation calls such a pixel "no blood", so a black frame (a camera that lost
    its light or its signal) or a blown-out one would read as an empty pool; as unknown, the correction leaves the
    simulation as it is there, and a frame mostly of them is skipped (``mpc.twin.FILL_READABLE``). A highlight on
    blood is read as blood by the calibration and stays. (``FrameFolder`` reads its frames with
    ``bloodvolume.depth_and_unknown``, which also leaves the tool beside the pool unknown.)"""
    from .bloodvolume import unreadable

    depth = np.asarray(depth, dtype=float)
    return np.where(unreadable(np.asarray(rgb), depth > 0.0), np.nan, depth)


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
    image = _try_read_rgb(path)
    if image is None:
        raise ValueError(f"{path}: cannot be read as an image")
    return image


def _try_read_rgb(path: Path) -> np.ndarray | None:
    """The frame as RGB, or None where there is none or it cannot be decoded (yet: a grabber still writing it)."""
    import cv2

    if not path.is_file():
        return None
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if image is None else image[..., ::-1]


__all__ = ["CONSISTENCY", "INTERRUPTED_IN", "FrameFolder", "calibrated_thickness", "read_thickness"]
