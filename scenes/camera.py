"""A pinhole camera in the scene: what the endoscope sees (``scenes.observation`` seeds blood from its images,
``pbf.CameraView`` renders the simulated blood through it).

Convention (OpenCV's): the camera looks along its +z axis, image x (column u) runs along camera +x and image y
(row v) along camera +y; pixel (u, v) is centred at integer coordinates, so the ray of pixel (u, v) is
``pose · ((u − cx) / fx, (v − cy) / fy, 1)`` from the camera centre.

A scene may carry its own camera: a ``UsdGeom.Camera`` with ``hemosuction:role = "camera"`` in the stage
(``scenes.usd`` reads it into a :class:`CameraSpec`, ``scenes.build`` settles its image size). :func:`scene_camera`
gives that one, or :func:`default_camera`, the one every scene has otherwise: straight down from above the domain,
like an endoscope over the cavity, framing the domain's x–z extent.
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
MIN_AUTO_WIDTH = 32
"""Narrowest image a stage's camera without ``hemosuction:camera:resolution`` gets [pixels]: an endoscope close to
the tissue sees a few centimetres, which pixels of ``DEFAULT_PIXEL_SIZE`` would cover with a handful of pixels."""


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

    @classmethod
    def from_field_of_view(cls, pose, tan_half_x: float, width: int, height: int) -> "Camera":
        """A camera with square pixels whose image, ``width`` × ``height`` pixels, spans ``±tan_half_x`` across (the
        tangent of half its horizontal field of view; the vertical one follows from the height), its principal point
        at the image's centre."""
        if not (math.isfinite(tan_half_x) and tan_half_x > 0):
            raise ValueError(f"camera tan_half_x: expected a finite number > 0, got {tan_half_x!r}")
        f = width / (2.0 * tan_half_x)
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, pose=pose, width=width, height=height)

    def resized(self, width: int) -> "Camera":
        """The same camera making images ``width`` pixels wide: the same view and pixel shape, finer or coarser
        pixels; the height in proportion (at least 1), the principal point kept where it was in the view."""
        if self.width is None or self.height is None:
            raise ValueError("camera: resized() needs a camera with an image size")
        if isinstance(width, bool) or not float(width).is_integer() or not 1 <= int(width) <= MAX_IMAGE_SIDE:
            raise ValueError(f"camera width: expected a whole number of pixels in 1..{MAX_IMAGE_SIDE}, got {width!r}")
        s = int(width) / self.width
        height = max(1, int(round(self.height * s)))
        if height > MAX_IMAGE_SIDE:
            raise ValueError(f"camera width {width}: the image would be {height} pixels high, more than "
                             f"{MAX_IMAGE_SIDE}")
        return Camera(fx=self.fx * s, fy=self.fy * s, cx=s * (self.cx + 0.5) - 0.5,
                      cy=s * (self.cy + 0.5) - 0.5 + 0.5 * (height - self.height * s), pose=self.pose,
                      width=int(width), height=height)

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


@dataclass(kw_only=True)
class CameraSpec:
    """A stage's own camera as the stage states it, in cm, Y up (``scenes.usd``), before its image size is settled
    (``camera_from_spec``)."""

    prim_path: str
    """Prim path of the ``UsdGeom.Camera`` (for messages), e.g. ``/Cavity/Endoscope``."""
    pose: np.ndarray
    """Camera to scene, rigid 4×4 [cm], OpenCV axes (+z forward, +y down: USD's camera looks along its −z with +y
    up, so its y and z axes are negated)."""
    tan_half_x: float
    """tan of half the horizontal field of view (horizontalAperture / (2 focalLength))."""
    tan_half_y: float
    """tan of half the vertical field of view (verticalAperture / (2 focalLength))."""
    resolution: tuple[int, int] | None = None
    """(width, height) [pixels] from ``hemosuction:camera:resolution``, or None: see ``camera_from_spec``."""

    @classmethod
    def from_camera(cls, camera: Camera, prim_path: str = "/Cavity/Endoscope") -> "CameraSpec":
        """The spec that states ``camera`` (its principal point must be the image's centre), e.g. to write a
        scene's camera into a stage (``scenes.write_stage``)."""
        if camera.width is None or camera.height is None:
            raise ValueError("CameraSpec.from_camera: the camera needs an image size")
        if abs(camera.cx - (camera.width - 1) / 2) > 1e-6 or abs(camera.cy - (camera.height - 1) / 2) > 1e-6:
            raise ValueError("CameraSpec.from_camera: a USD camera's principal point is the image's centre; this "
                             f"camera's is ({camera.cx:g}, {camera.cy:g}) in a {camera.width} x {camera.height} image")
        if abs(camera.fx - camera.fy) > 1e-9 * camera.fx:
            raise ValueError(f"CameraSpec.from_camera: a USD camera's pixels are square; this camera's fx "
                             f"{camera.fx:g} and fy {camera.fy:g} differ")
        return cls(prim_path=prim_path, pose=camera.pose.copy(), tan_half_x=camera.width / (2.0 * camera.fx),
                   tan_half_y=camera.height / (2.0 * camera.fy), resolution=(camera.width, camera.height))


def camera_from_spec(spec: CameraSpec, scene, pixel_size: float = DEFAULT_PIXEL_SIZE) -> Camera:
    """The camera a stage states, its image size settled. Pixels are square and the horizontal aperture sets the
    field of view (USD's horizontal fit): the stage's ``hemosuction:camera:resolution`` gives the image size (its
    height then sets the vertical view), else the image is as wide as makes pixels of ``pixel_size`` [cm] where the
    camera looks at the cavity (as :func:`default_camera`'s on the floor), but at least ``MIN_AUTO_WIDTH``, and as
    high as the apertures' proportion.

    A camera inside the tissue solid is refused (ValueError). Where it looks at the cavity: the pool's point, the tool box's x–z centre at its lowest height (the floor under
    the nozzle), if that lies in front of the camera and inside its image; else where the ray nearest the image's
    centre of a 17 × 17 grid of them meets the tissue. Raises ValueError if the camera sees neither."""
    from .geometry import signed_distance

    inside = float(signed_distance(scene, np.asarray(spec.pose[:3, 3], float)[None])[0])
    if inside < 0.0:
        where = ", ".join(f"{c + 0.0:.4g}" for c in spec.pose[:3, 3])
        raise ValueError(f"the camera lies inside the tissue, {-inside:.3g} cm deep at ({where}) cm: it would see "
                         "nothing of the cavity")
    tmin, tmax = np.asarray(scene.tool_min, float), np.asarray(scene.tool_max, float)
    pool = np.array([0.5 * (tmin[0] + tmax[0]), tmin[1], 0.5 * (tmin[2] + tmax[2])])
    # The view at its settled resolution, or at a fine one where the resolution is still to be chosen.
    size = spec.resolution or (1000, max(1, int(round(1000 * spec.tan_half_y / spec.tan_half_x))))
    probe = Camera.from_field_of_view(spec.pose, spec.tan_half_x, *size)

    def seen(points: np.ndarray) -> np.ndarray:
        z = (points - spec.pose[:3, 3]) @ spec.pose[:3, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = probe.project(points)
        return (z > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= probe.width - 0.5) & (uv[..., 1] >= -0.5) \
            & (uv[..., 1] <= probe.height - 0.5)

    target = pool
    if not seen(pool[None])[0]:
        from .geometry import first_hits

        # Rays through a grid of the image: the hit nearest to the image's centre is where it looks.
        u, v = np.meshgrid(np.linspace(-0.5, probe.width - 0.5, 17), np.linspace(-0.5, probe.height - 0.5, 17))
        rays = probe.ray_directions(u.ravel(), v.ravel())
        t = first_hits(scene.tissue_vertices, scene.tissue_triangles, spec.pose[:3, 3], rays)
        if not np.isfinite(t).any():
            where = f"the pool's point ({', '.join(f'{c + 0.0:.4g}' for c in pool)}) cm"
            z = float((pool - spec.pose[:3, 3]) @ spec.pose[:3, 2])
            why = f"{where} lies {-z:.4g} cm behind it" if z <= 0 else f"{where} lies outside its image"
            raise ValueError(f"the camera does not look at the cavity: {why}, and it sees no point of the tissue")
        off_centre = (u.ravel() - probe.cx) ** 2 + (v.ravel() - probe.cy) ** 2
        k = np.argmin(np.where(np.isfinite(t), off_centre, np.inf))
        target = spec.pose[:3, 3] + t[k] * rays[k]
    depth = float((target - spec.pose[:3, 3]) @ spec.pose[:3, 2])
    if spec.resolution is not None:
        width, height = spec.resolution
    else:
        width = int(np.ceil(2.0 * spec.tan_half_x * depth / pixel_size))
        if width > MAX_IMAGE_SIDE:
            raise ValueError(f"the camera would need a {width}-pixel-wide image for pixels of {pixel_size:g} cm "
                             f"{depth:.4g} cm in front of it, more than {MAX_IMAGE_SIDE}: give "
                             "hemosuction:camera:resolution")
        width = max(width, MIN_AUTO_WIDTH)  # a close camera: finer pixels rather than a handful
        height = max(1, int(round(width * spec.tan_half_y / spec.tan_half_x)))
    return Camera.from_field_of_view(spec.pose, spec.tan_half_x, width, height)


def scene_camera(scene) -> Camera:
    """The scene's camera: its own (a stage's ``UsdGeom.Camera``, ``Scene.camera``) or else :func:`default_camera`."""
    own = getattr(scene, "camera", None)
    return own if own is not None else default_camera(scene)


__all__ = ["Camera", "CameraSpec", "DEFAULT_CAMERA_HEIGHT", "DEFAULT_PIXEL_SIZE", "MAX_IMAGE_SIDE", "MIN_AUTO_WIDTH",
           "camera_from_spec", "default_camera", "scene_camera"]
