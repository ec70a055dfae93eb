"""A pinhole camera in the scene: what the endoscope sees (``scenes.observation`` seeds blood from its images,
``pbf.CameraView`` renders the simulated blood through it).

Convention (OpenCV's): the camera looks along its +z axis, image x (column u) runs along camera +x and image y
(row v) along camera +y; pixel (u, v) is centred at integer coordinates, so the ray of pixel (u, v) is
``pose · ((u − cx) / fx, (v − cy) / fy, 1)`` from the camera centre. A scene may carry its own camera (a
``UsdGeom.Camera`` in the stage, DESIGN §6); :func:`default_camera` is the one every scene has otherwise: straight
down from above the domain, like an endoscope over the cavity, framing the domain's x–z extent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_IMAGE_SIDE = 4096
"""Largest image side a camera may make [pixels]."""
DEFAULT_PIXEL_SIZE = 0.4
"""Footprint of a pixel of :func:`default_camera` on the domain's floor [cm] (about half a particle spacing)."""
DEFAULT_CAMERA_HEIGHT = 40.0
"""Height of :func:`default_camera` above the domain's top [cm] (far enough that the view is nearly parallel)."""


def _check_pose(pose) -> np.ndarray:
    try:
        m = np.asarray(pose, dtype=float)
    except (TypeError, ValueError):
        raise ValueError("camera pose: expected a 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise ValueError(f"camera pose: expected a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("camera pose: holds a non-finite value")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"camera pose: last row is {m[3].tolist()}, a rigid transform has 0 0 0 1")
    r = m[:3, :3]
    err = float(np.max(np.abs(r.T @ r - np.eye(3))))
    if err > 1e-4:
        raise ValueError(f"camera pose: the rotation block is not orthonormal (max |R^T R - I| = {err:.3g})")
    if abs(np.linalg.det(r) - 1.0) > 1e-4:
        raise ValueError(f"camera pose: det R = {np.linalg.det(r):.6g}, a rigid transform has det R = +1")
    return m


@dataclass(kw_only=True)
class Camera:
    """A pinhole camera: intrinsics [pixels] and its pose in the scene [cm] (OpenCV axes: +z forward, +y down)."""

    fx: float
    """Focal length along image x [pixels]."""
    fy: float
    """Focal length along image y [pixels]."""
    cx: float
    """Principal point, image x [pixels] (pixel centres at integers)."""
    cy: float
    """Principal point, image y [pixels]."""
    pose: np.ndarray
    """Camera to scene, rigid 4×4 [cm]: its columns are the camera's x, y, z axes and its centre, in the scene."""
    width: int | None = None
    """Image width [pixels], where the camera makes its own images (a scene's camera); None for one whose image
    size comes with the image (an observation's)."""
    height: int | None = None
    """Image height [pixels] (see ``width``)."""

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            try:
                v = float(np.asarray(v).reshape(()))
            except (TypeError, ValueError):
                raise ValueError(f"camera {name}: expected a number, got {v!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"camera {name}: must be finite, got {v!r}")
            setattr(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera focal lengths must be > 0 [pixels], got fx={self.fx:g}, fy={self.fy:g}")
        self.pose = _check_pose(self.pose)
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None:
                if isinstance(v, bool) or not float(v).is_integer() or not 1 <= int(v) <= MAX_IMAGE_SIDE:
                    raise ValueError(f"camera {name}: expected a whole number of pixels in 1..{MAX_IMAGE_SIDE}, "
                                     f"got {v!r}")
                setattr(self, name, int(v))

    @classmethod
    def looking_down(cls, center, width: int, height: int, fx: float, fy: float | None = None) -> "Camera":
        """A camera at ``center`` [cm] looking straight down (−y), image right = scene +x, image down = scene +z,
        its principal point at the centre of a ``width`` × ``height`` image."""
        pose = np.eye(4)
        pose[:3, 0] = (1.0, 0.0, 0.0)  # camera x (image right)
        pose[:3, 1] = (0.0, 0.0, 1.0)  # camera y (image down)
        pose[:3, 2] = (0.0, -1.0, 0.0)  # camera z (forward): down
        pose[:3, 3] = np.asarray(center, dtype=float)
        return cls(fx=fx, fy=fx if fy is None else fy, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, pose=pose,
                   width=width, height=height)

    @property
    def center(self) -> np.ndarray:
        """The camera centre in the scene [cm], shape (3,)."""
        return self.pose[:3, 3].copy()

    def ray_directions(self, u, v) -> np.ndarray:
        """Scene-frame directions (not normalised; camera-z component 1) of the rays through image points (u, v)."""
        u, v = np.asarray(u, float), np.asarray(v, float)
        local = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        return local @ self.pose[:3, :3].T

    def project(self, points) -> np.ndarray:
        """Image coordinates (u, v) [pixels] of scene points [cm], shape (..., 2) (points in front of the camera)."""
        p = (np.asarray(points, float) - self.pose[:3, 3]) @ self.pose[:3, :3]
        return np.stack([self.fx * p[..., 0] / p[..., 2] + self.cx, self.fy * p[..., 1] / p[..., 2] + self.cy], -1)


def default_camera(scene, pixel_size: float = DEFAULT_PIXEL_SIZE, height: float = DEFAULT_CAMERA_HEIGHT) -> Camera:
    """The camera of a scene that has none: over the domain's centre, ``height`` [cm] above its top, looking
    straight down (image right = +x, image down = +z), with pixels of ``pixel_size`` [cm] on the domain's floor
    and an image that frames the domain's x–z extent (at most ``MAX_IMAGE_SIDE`` a side)."""
    if not (math.isfinite(pixel_size) and pixel_size > 0):
        raise ValueError(f"camera pixel_size must be a finite length > 0 [cm], got {pixel_size!r}")
    if not (math.isfinite(height) and height > 0):
        raise ValueError(f"camera height must be a finite length > 0 [cm], got {height!r}")
    lo, hi = np.asarray(scene.domain_min, float), np.asarray(scene.domain_max, float)
    extent = hi - lo
    width = int(np.ceil(extent[0] / pixel_size))
    rows = int(np.ceil(extent[2] / pixel_size))
    if max(width, rows) > MAX_IMAGE_SIDE:
        raise ValueError(f"camera: pixels of {pixel_size:g} cm over a {extent[0]:g} x {extent[2]:g} cm domain need a "
                         f"{width} x {rows} image, more than {MAX_IMAGE_SIDE} a side; use a larger pixel_size")
    center = np.array([0.5 * (lo[0] + hi[0]), hi[1] + height, 0.5 * (lo[2] + hi[2])])
    fx = (center[1] - lo[1]) / pixel_size
    return Camera.looking_down(center, max(width, 1), max(rows, 1), fx=fx)


__all__ = ["Camera", "DEFAULT_CAMERA_HEIGHT", "DEFAULT_PIXEL_SIZE", "MAX_IMAGE_SIDE", "default_camera"]
