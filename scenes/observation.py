"""Start the fluid from what a camera sees: particles seeded where blood is observed (the paper's future work).

An *observation* is a blood mask and a per-pixel blood depth from a camera looking down into the cavity:

- ``mask``: (H, W) bool, True where the image shows blood;
- ``depth``: (H, W) float, the blood's thickness at that pixel [cm], measured vertically (along y) from the tissue
  surface up to the blood's surface (e.g. from ``tools.bloodvolume.depth_map``); read only where ``mask`` is True;
- ``camera``: a pinhole :class:`Camera`, intrinsics fx, fy, cx, cy [pixels] and the camera-to-scene pose [cm].

Camera convention (OpenCV's): the camera looks along its +z axis, image x (column u) runs along camera +x and
image y (row v) along camera +y; pixel (u, v) is centred at integer coordinates, so the ray of pixel (u, v) is
``pose · ((u − cx) / fx, (v − cy) / fy, 1)`` from the camera centre. :meth:`Camera.looking_down` builds the usual
top-down camera (image right = scene +x, image down = scene +z).

:func:`from_observation` casts each blood pixel's ray onto the scene's tissue solid, takes the pixel's footprint
there (its four corner rays met with the horizontal plane of the hit), and fills the column above the surface up to
the observed depth with particles on a lattice of the rest spacing: the observed volume is
``Σ depth × footprint``, and each particle stands for ``spacing³`` of it. Particles that would lie closer than the
particle radius to the tissue are pushed out along the signed-distance gradient. ``hemosuction.pbf``'s
``Model.state_with_particles`` turns the result into a State::

    obs = load_observation("obs.npz")
    x = from_observation(obs.mask, obs.depth, obs.camera, scene)
    state = model.state_with_particles(x)

The ``.npz`` format (:func:`save_observation` / :func:`load_observation`): arrays ``mask`` (H, W) bool, ``depth``
(H, W) float32 [cm], scalars ``fx``, ``fy``, ``cx``, ``cy`` [pixels], ``pose`` (4, 4) [cm] and ``version`` (1).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Camera
from .geometry import signed_distance, signed_distance_normals
from .scene import Scene

REST_SPACING = 0.7613
"""Default lattice spacing [cm]: ``hemosuction.pbf.SimParams().rest_spacing`` (one particle is spacing³ of blood)."""
PARTICLE_RADIUS = 0.3
"""Default clearance from the tissue [cm]: ``hemosuction.pbf.SimParams().particle_radius``."""
OBSERVATION_VERSION = 1
"""Version of the ``.npz`` observation format."""


# ----------------------------------------------------------------------------------------------------------
# Observations on disk.
# ----------------------------------------------------------------------------------------------------------


@dataclass
class Observation:
    """A blood mask, its depth [cm] and the camera, as :func:`load_observation` returns them."""

    mask: np.ndarray
    """(H, W) bool: blood."""
    depth: np.ndarray
    """(H, W) float: blood thickness above the tissue [cm] (read where ``mask``)."""
    camera: Camera
    """The camera."""


def _check_mask_depth(mask, depth) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(mask)
    if m.ndim != 2 or m.size == 0:
        raise ValueError(f"observation mask: expected an (H, W) array, got shape {m.shape}")
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.number) or not np.all(np.isin(m, (0, 1))):
            raise ValueError("observation mask: expected booleans (or 0 / 1)")
        m = m.astype(bool)
    d = np.asarray(depth, dtype=float)
    if d.shape != m.shape:
        raise ValueError(f"observation depth has shape {d.shape} but the mask has {m.shape}; they must match")
    if not m.any():
        raise ValueError("observation mask is empty: no pixel shows blood")
    blood = d[m]
    if not np.all(np.isfinite(blood)):
        raise ValueError(f"observation depth: {int(np.sum(~np.isfinite(blood)))} blood pixels hold a non-finite "
                         "depth")
    if np.any(blood < 0):
        raise ValueError(f"observation depth: {int(np.sum(blood < 0))} blood pixels have a negative depth "
                         f"(min {blood.min():g} cm)")
    return m, d


def save_observation(path, mask, depth, camera: Camera) -> Path:
    """Write an observation as ``.npz`` (mask, depth [cm], fx, fy, cx, cy, pose [cm]), atomically."""
    m, d = _check_mask_depth(mask, depth)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, mask=m, depth=d.astype(np.float32), fx=camera.fx, fy=camera.fy, cx=camera.cx,
                                cy=camera.cy, pose=camera.pose, version=OBSERVATION_VERSION)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_observation(path) -> Observation:
    """Read an observation written by :func:`save_observation`; a ValueError names a missing or bad entry."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{str(path)!r} is a folder; name an observation .npz file")
    if not path.is_file():
        raise ValueError(f"no such observation file {str(path)!r}")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"PK\x03\x04":  # not a zip: numpy would speak of pickled data
        usd = " (it looks like a USD stage: that goes to --scene)" if path.suffix.lower() in (".usd", ".usda",
                                                                                                 ".usdc") else ""
        raise ValueError(f"{str(path)!r} is not an observation .npz (a zip of arrays, as save_observation writes)"
                         + usd)
    try:
        with np.load(path, allow_pickle=False) as data:
            entries = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read {str(path)!r} as an observation .npz ({exc})") from None
    missing = [k for k in ("mask", "depth", "fx", "fy", "cx", "cy", "pose") if k not in entries]
    if missing:
        raise ValueError(f"observation {str(path)!r} lacks {', '.join(missing)}")
    version = int(entries.get("version", OBSERVATION_VERSION))
    if version != OBSERVATION_VERSION:
        raise ValueError(f"observation {str(path)!r} has format version {version}; this reads {OBSERVATION_VERSION}")
    camera = Camera(fx=entries["fx"], fy=entries["fy"], cx=entries["cx"], cy=entries["cy"], pose=entries["pose"])
    mask, depth = _check_mask_depth(entries["mask"], entries["depth"])
    return Observation(mask=mask, depth=depth, camera=camera)


# ----------------------------------------------------------------------------------------------------------
# Rays onto the tissue.
# ----------------------------------------------------------------------------------------------------------


def cast_rays(vertices, triangles, origin, directions, chunk: int = 256) -> np.ndarray:
    """Distance along each ray (in units of its direction's length) to the nearest triangle, inf on a miss.

    Möller–Trumbore in numpy, shape (n,): ``origin`` (3,), ``directions`` (n, 3).
    """
    tri = np.asarray(vertices, float)[np.asarray(triangles)]
    a = tri[:, 0]
    e1, e2 = tri[:, 1] - a, tri[:, 2] - a
    o = np.asarray(origin, float)
    dirs = np.asarray(directions, float).reshape(-1, 3)
    out = np.full(len(dirs), np.inf)
    s = o[None, :] - a  # (T, 3)
    q = np.cross(s, e1)  # (T, 3)
    for start in range(0, len(dirs), chunk):
        d = dirs[start : start + chunk]
        p = np.cross(d[:, None, :], e2[None, :, :])  # (n, T, 3)
        det = np.einsum("ntk,tk->nt", p, e1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        u = np.einsum("ntk,tk->nt", p, s) * inv
        v = np.einsum("nk,tk->nt", d, q) * inv
        t = np.einsum("tk,tk->t", e2, q)[None, :] * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        out[start : start + chunk] = np.where(hit, t, np.inf).min(axis=1)
    return out


@dataclass
class BloodColumns:
    """The blood each observed pixel stands for: where its ray meets the tissue, its footprint and depth."""

    surface: np.ndarray
    """Tissue surface point under each blood pixel [cm], shape (n, 3)."""
    footprint: np.ndarray
    """Horizontal area the pixel covers at that surface's height [cm²], shape (n,)."""
    depth: np.ndarray
    """Blood thickness above the surface [cm], shape (n,)."""
    pixels: np.ndarray
    """(row, column) of each pixel, shape (n, 2)."""

    @property
    def volume(self) -> float:
        """The observed volume Σ depth × footprint [cm³ = ml]."""
        return float(np.sum(self.depth * self.footprint))


def blood_columns(mask, depth, camera: Camera, scene: Scene) -> BloodColumns:
    """Cast every blood pixel of an observation onto the tissue; a ValueError for bad input or rays that miss."""
    m, d = _check_mask_depth(mask, depth)
    rows, cols = np.nonzero(m)
    dirs = camera.ray_directions(cols, rows)
    if np.any(dirs[:, 1] >= 0):
        raise ValueError(f"camera: {int(np.sum(dirs[:, 1] >= 0))} blood pixels look level or upward; the camera must "
                         "look down into the cavity")
    t = cast_rays(scene.tissue_vertices, scene.tissue_triangles, camera.center, dirs)
    miss = ~np.isfinite(t)
    if miss.any():
        r, c = rows[miss][0], cols[miss][0]
        raise ValueError(f"{int(miss.sum())} blood pixels see no tissue (e.g. row {r}, column {c}): their rays miss "
                         f"the scene {scene.name!r}; check the camera pose")
    surface = camera.center + t[:, None] * dirs
    # Footprint: the pixel's corner rays met with the horizontal plane at the surface's height (shoelace in x–z).
    corners = [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]
    pts = []
    for du, dv in corners:
        cd = camera.ray_directions(cols + du, rows + dv)
        if np.any(cd[:, 1] >= 0):
            raise ValueError("camera: a blood pixel's corner ray looks level or upward; the camera must look down")
        s = (surface[:, 1] - camera.center[1]) / cd[:, 1]
        pts.append(camera.center[[0, 2]] + s[:, None] * cd[:, [0, 2]])
    x = np.stack([p[:, 0] for p in pts], axis=1)
    z = np.stack([p[:, 1] for p in pts], axis=1)
    area = 0.5 * np.abs(np.sum(x * np.roll(z, -1, axis=1) - np.roll(x, -1, axis=1) * z, axis=1))
    return BloodColumns(surface=surface, footprint=area, depth=d[rows, cols], pixels=np.stack([rows, cols], axis=1))


def observed_volume(mask, depth, camera: Camera, scene: Scene) -> float:
    """The blood volume an observation shows, Σ depth × footprint over the blood pixels [cm³ = ml]."""
    return blood_columns(mask, depth, camera, scene).volume


# ----------------------------------------------------------------------------------------------------------
# Seeding particles.
# ----------------------------------------------------------------------------------------------------------


def _check_lattice(spacing: float, clearance: float) -> None:
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a finite length > 0 [cm], got {spacing!r}")
    if not (math.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"clearance must be a finite length >= 0 [cm], got {clearance!r}")


def from_observation(mask, depth, camera: Camera, scene: Scene, *, spacing: float = REST_SPACING,
                     clearance: float = PARTICLE_RADIUS) -> np.ndarray:
    """Particle positions [cm], shape (n, 3), that fill the observed blood, ready for ``Model.state_with_particles``.

    ``mask`` (H, W) bool and ``depth`` (H, W) [cm] are the observation (see the module docstring), ``camera`` the
    :class:`Camera` that took it and ``scene`` the cavity. The blood pixels are grouped into the cells of an x–z
    lattice of pitch ``spacing`` [cm] (anchored at the scene's domain minimum); each cell gets a vertical stack of
    particles, ``spacing`` apart from half a spacing above the cell's mean surface height, at the footprint-weighted
    centre of its pixels' surface points; the counts are rounded with the remainder carried from cell to cell, so
    ``n · spacing³`` matches the observed volume (:func:`observed_volume`) to within half a particle. A particle
    closer than ``clearance`` [cm] to the tissue (or the domain's sides) is pushed out along the signed-distance
    gradient; one that cannot be (after a few tries) is dropped. A ValueError names bad input: an empty mask,
    mismatched shapes, non-finite or negative depths, a camera that does not look down, rays that miss the tissue.
    """
    _check_lattice(spacing, clearance)
    cols = blood_columns(mask, depth, camera, scene)
    return particles_from_columns(cols, scene, spacing=spacing, clearance=clearance)


def particles_from_columns(cols: BloodColumns, scene: Scene, *, spacing: float = REST_SPACING,
                           clearance: float = PARTICLE_RADIUS, allow_empty: bool = False) -> np.ndarray:
    """Particle positions [cm], shape (n, 3), that fill the blood columns ``cols`` (their surface points, footprints
    and depths): :func:`from_observation` after its rays are cast, for a caller that cast them itself (the state
    correction of ``mpc.StateCorrector`` casts a camera's rays once and seeds from them every few steps).
    ``allow_empty``: less than half a particle of volume gives no particles instead of a ValueError."""
    _check_lattice(spacing, clearance)
    keep = cols.depth > 0
    if allow_empty and (not keep.any() or cols.volume < 0.5 * spacing**3):
        return np.zeros((0, 3))
    if not keep.any() or cols.volume <= 0:
        raise ValueError("observation: the blood pixels all have depth 0, so there is no volume to seed")
    surface, area, d = cols.surface[keep], cols.footprint[keep], cols.depth[keep]
    lo = np.asarray(scene.domain_min, float)
    cell = np.floor((surface[:, [0, 2]] - lo[[0, 2]]) / spacing).astype(np.int64)
    keys, inverse = np.unique(cell, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    volume = np.bincount(inverse, weights=d * area)
    weight = np.bincount(inverse, weights=area)
    cx = np.bincount(inverse, weights=area * surface[:, 0]) / weight
    cz = np.bincount(inverse, weights=area * surface[:, 2]) / weight
    bottom = np.bincount(inverse, weights=area * surface[:, 1]) / weight

    cell_volume = spacing**3
    carry = 0.0
    points = []
    for k in range(len(keys)):
        carry += volume[k] / cell_volume
        count = int(math.floor(carry + 0.5))
        carry -= count
        for i in range(count):
            points.append((cx[k], bottom[k] + (i + 0.5) * spacing, cz[k]))
    x = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(x) == 0:
        raise ValueError(f"observation: the observed volume {cols.volume:.3g} cm^3 is less than half a particle "
                         f"({cell_volume:.3g} cm^3)")
    return keep_out(x, scene, clearance)


def keep_out(x: np.ndarray, scene: Scene, clearance: float, tries: int = 8) -> np.ndarray:
    """Push particles out of the tissue (to ``clearance`` from its surface) and into the domain; drop the stuck."""
    lo = np.asarray(scene.domain_min, float) + clearance
    hi = np.asarray(scene.domain_max, float) - clearance
    margin = 1e-3  # a little beyond the clearance, so the check below holds after rounding
    x = np.clip(x, lo, hi)
    sd = signed_distance(scene, x)
    for _ in range(tries):
        bad = sd < clearance
        if not bad.any():
            break
        g = signed_distance_normals(scene, x[bad])
        x[bad] = np.clip(x[bad] + (clearance - sd[bad] + margin)[:, None] * g, lo, hi)
        sd[bad] = signed_distance(scene, x[bad])
    return x[sd >= clearance]


__all__ = [
    "BloodColumns",
    "Camera",
    "Observation",
    "PARTICLE_RADIUS",
    "REST_SPACING",
    "blood_columns",
    "cast_rays",
    "from_observation",
    "load_observation",
    "keep_out",
    "observed_volume",
    "particles_from_columns",
    "save_observation",
]
