"""Read a USD stage (hemosuction scene schema, version 1) into a :class:`Scene` in centimetres, Y up.

The schema (DESIGN §6), as this loader reads it. Lengths are in stage units unless a line says cm.

* Stage: root layer ``customLayerData["hemosuction:schemaVersion"] = 1`` (an int); any ``metersPerUnit``
  (default 0.01) and ``upAxis`` "Y" or "Z". A Z-up stage is turned into Y-up by the proper (right-handed)
  rotation of −90° about x, ``(x, y, z) -> (x, z, −y)``: stage z becomes up, stage y becomes −z.
* Roles: a prim takes part through a custom **string** attribute ``hemosuction:role``. Other prims are
  ignored; an unknown role is an error. Inactive prims are skipped; instance proxies are read. Animated
  values (and transforms) are read at their earliest time sample.
* ``"tissue"`` / ``"obstacle"``: ``UsdGeom.Mesh`` prims (at least one tissue). World transforms are
  honoured, polygons of any size are fan-triangulated (so they must be planar and convex), exactly coincident
  points are merged, ``orientation = "leftHanded"`` and mirroring transforms are respected. Each mesh must
  be watertight: every edge is shared by exactly two faces that run it in opposite directions. A mesh that
  is closed but inside-out is turned outward. All tissue and obstacle meshes are united (manifold3d) into
  one watertight, outward-facing collision solid; each obstacle's axis-aligned bounds go to
  ``Scene.obstacle_boxes``. The united solid is checked: watertight and outward, its bounds those of the meshes,
  its volume between the largest mesh's and their sum.
* ``"solid"``: optional, at most one ``UsdGeom.Mesh``: the collision solid itself, already united (the built-in
  stages carry one, so that their walls do not depend on the boolean library's version). When present it is used
  as it stands (triangulated, points neither merged nor reordered; it must be watertight, consistently oriented,
  and is turned outward if inside-out) instead of the union, after a check that it is that union: the same
  bounds, volume, centroid and second moments, each within :data:`SOLID_TOLERANCE` (``check_same_solid``). A
  stale solid (the meshes edited, the solid not) is refused; delete the prim to have the loader unite the meshes.
* ``"emitter"``: exactly one Xform (any ``UsdGeom.Xformable``); its world translation is the bleed point,
  which must not lie deeper than :data:`INSIDE_TOLERANCE` inside the solid. Attributes:
  ``hemosuction:emitter:direction`` float3 (world frame, non-zero), ``:rate`` float > 0 [particles/step],
  ``:speed`` float ≥ 0 [stage units/s], ``:maxParticles`` int ≥ 1, optional ``:width`` float > 0 [stage
  units] (default 1.0 cm: the authors' 3 particles 0.5 cm apart).
* ``"suction"``: exactly one Xform; its world translation is the nozzle tip's start. Optional:
  ``hemosuction:suction:strength`` float > 0 (K [stage units³/step], default 100 cm³),
  ``:sigma`` float2 > 0 ((σ along the first, σ along the second horizontal axis) [stage units]; the
  horizontal axes are (x, z) in a Y-up stage and (x, y) in a Z-up one; default (√0.5, √0.5) cm),
  ``:yGoal`` float (the removal height, a coordinate along the up axis, default 9 cm; it must lie above the
  tool's lowest height and inside the domain), ``:height`` float > 0 (tool column length, default 5 cm),
  ``hemosuction:toolMin`` / ``hemosuction:toolMax`` float3 (the box the nozzle tip stays in; see below).
* Landmarks, all optional (a baseline that needs a missing one refuses the scene): Xforms ``"flowEnd"``
  (any number, in prim order), ``"flowMiddle"`` (at most one), ``"fixedEmission"`` (at most one: where the
  fixed-at-emission baseline holds the nozzle; default the emitter's position with y set to the tool's
  lowest height, clipped into the tool box); ``UsdGeom.BasisCurves`` ``"endToEmitPath"`` with
  ``type = "linear"``, every curve of it one polyline of ≥ 2 points, from a flow end to the emitter.
* Domain: optional float3 ``hemosuction:domainMin`` / ``hemosuction:domainMax`` on the default prim.
  Default: the solid's bounds in x and z, and in y from the solid's lowest point to y_goal + 1 cm.
* Tool box: ``hemosuction:toolMin`` / ``toolMax`` on the suction prim; either may be missing, and each
  missing corner takes the domain's x and z bounds and, in y, the lowest top of the tissue (the lowest
  vertex of an upward-facing triangle, normal·ŷ > 0.5, inside the domain's x–z: the floor's top) for the
  minimum and y_goal for the maximum. The nozzle start is not checked against it (the controller projects).
  Domain corners may likewise be given one at a time.

* Types and limits: a schema attribute must hold its declared type (``points`` an array of float3,
  ``faceVertexCounts`` / ``faceVertexIndices`` / ``curveVertexCounts`` arrays of ints; ``orientation``
  "rightHanded" or "leftHanded"), whatever type the file gives it. Every op that ``xformOpOrder`` names must
  exist and hold a finite value of its op's type, on the prim and on each ancestor. After conversion to cm,
  every coordinate and length must be finite and at most :data:`LENGTH_LIMIT` in magnitude, every other
  number finite; ``maxParticles`` is at most :data:`MAX_PARTICLES`.

Anything else is rejected with a :class:`SceneError` whose message reads
``FILE: <PRIM PATH> ATTRIBUTE: what is wrong``.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .scene import EmitterSpec, Landmarks, Scene, SceneError, SuctionSpec

SCHEMA_VERSION = 1
"""The schema version this loader reads."""
SCHEMA_KEY = "hemosuction:schemaVersion"
"""Key of the schema version in the root layer's customLayerData."""
ROLE_ATTR = "hemosuction:role"
"""Custom string attribute that gives a prim its part in the scene."""
ROLES = (
    "tissue", "obstacle", "solid", "emitter", "suction", "flowEnd", "flowMiddle", "fixedEmission", "endToEmitPath",
)
"""Every role value the schema knows."""
SOLID_TOLERANCE = 1e-5
"""How far a stage's own solid (role "solid") may differ from the union of its meshes: in volume, relative, and
in bounds, relative to the scene's size (float32 points and a boolean library's rounding stay far below it; a
mesh moved by 0.1 mm in a 10 cm scene does not)."""
INSIDE_TOLERANCE = 0.3
"""How deep a bleed point may lie inside the solid before it is rejected [cm]: one particle radius
(DESIGN §3); the solver's wall projection pushes such particles out on their first step. The authors' own
bleed points sit on the floor, y = 1, inside the r = 0.5 fillet by 0.08 cm."""
LENGTH_LIMIT = 1e5
"""Largest magnitude of a coordinate or length after conversion [cm] (1 km): the solver's float32 positions
still resolve 0.01 cm there, and a larger value is a unit mistake (or an overflow waiting to happen)."""
TOOL_REACH = 2.0
"""How far from the nozzle the suction acts in x–z [cm]: ``pbf.SuctionParams``' gate, 1.5 cm, plus its 0.5 cm
logistic width. A tool box farther than this from the bleed could never clear the pool."""
MAX_PARTICLES = 10_000_000
"""Largest ``maxParticles`` (a per-world particle buffer of ~1 GB; the benchmarks' own ceiling)."""

ROTATION_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation that maps Z-up stage coordinates to the internal Y-up frame: (x, y, z) -> (x, z, −y), det = +1."""

_FLOAT = ("float", "double", "half")
_FLOAT2 = ("GfVec2f", "GfVec2d", "GfVec2h")
_FLOAT3 = ("GfVec3f", "GfVec3d", "GfVec3h")
_INT = ("int", "int64", "unsigned int", "unsigned long", "long")


def scene_error(file: str, prim: str, attribute: str, problem: str) -> SceneError:
    """The one message format: ``FILE: <PRIM> ATTRIBUTE: problem``."""
    return SceneError(f"{file}: <{prim}> {attribute}: {problem}")


def _tf_reason(exc) -> str:
    """The reasons in a pxr ``Tf.ErrorException`` without its C++ locations (its last 300 characters if none)."""
    # pxr's text is "Error in 'Function' at line N in file F : 'what went wrong'", one per error.
    reasons = re.findall(r" : '(.*?)'\s*(?=Error in|$)", str(exc), flags=re.S)
    return "; ".join(" ".join(r.split()) for r in reasons) or " ".join(str(exc).split())[-300:]


def _type_name(value) -> str:
    """The USD type name of a value as read (``float[]``, ``bool``…), for messages."""
    from pxr import Sdf

    return str(Sdf.GetValueTypeNameForValue(value)) or type(value).__name__  # "" for a type pxr does not name


# ----------------------------------------------------------------------------------------------------------
# What a stage says, already in cm and Y up (the loader's intermediate; scenes.author builds it in code).
# ----------------------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class MeshPart:
    """One tissue or obstacle mesh in the world frame [cm, Y up], polygons as USD stores them."""

    prim_path: str
    """Prim path (for messages), e.g. ``/Cavity/Tissue``."""
    role: str
    """``"tissue"`` or ``"obstacle"``."""
    vertices: np.ndarray
    """Points in the world frame [cm], shape (V, 3)."""
    face_counts: np.ndarray
    """Vertices per polygon, shape (F,)."""
    face_indices: np.ndarray
    """Polygon vertex indices, counter-clockwise seen from outside, shape (sum(face_counts),)."""


@dataclass(kw_only=True)
class SceneDescription:
    """Everything a schema-v1 stage states, converted to cm / Y up, before the loader derives the rest."""

    name: str
    """Short name of the scene."""
    meshes: list[MeshPart]
    """Tissue and obstacle meshes."""
    solid: MeshPart | None = None
    """The stage's own collision solid (role ``"solid"``: their union, precomputed), or None to unite them."""
    emitter: EmitterSpec
    """The bleed."""
    suction: SuctionSpec
    """The suction tool."""
    landmarks: Landmarks = field(default_factory=Landmarks)
    """Landmarks; ``fixed_emission`` None means the default."""
    domain_min: np.ndarray | None = None
    """Lower corner of the simulation box [cm]; None (or a NaN component) takes the default."""
    domain_max: np.ndarray | None = None
    """Upper corner of the simulation box [cm]; None (or a NaN component) takes the default."""
    tool_min: np.ndarray | None = None
    """Lower corner of the nozzle's box [cm]; None (or a NaN component) takes the default."""
    tool_max: np.ndarray | None = None
    """Upper corner of the nozzle's box [cm]; None (or a NaN component) takes the default."""
    source: str | None = None
    """File it came from, or None."""
    source_meters_per_unit: float = 0.01
    """``metersPerUnit`` of the source stage."""
    source_up_axis: str = "Y"
    """Up axis of the source stage."""
    landmark_points: list[tuple[str, str, np.ndarray]] = field(default_factory=list)
    """Every landmark's points for the checks' messages: (prim path, attribute, points [cm] (k, 3))."""
    emitter_path: str = "/Emitter"
    """Prim path of the emitter (for messages)."""
    suction_path: str = "/Suction"
    """Prim path of the suction tool (for messages)."""
    default_prim_path: str = "/"
    """Prim path of the default prim (for messages about the domain)."""


# ----------------------------------------------------------------------------------------------------------
# Geometry: triangulation, watertightness, union, inside tests.
# ----------------------------------------------------------------------------------------------------------


def triangulate(face_counts: np.ndarray, face_indices: np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons (v0, v1, …, vk−1) into (v0, vi, vi+1); returns (T, 3) int64."""
    counts = np.asarray(face_counts, dtype=np.int64)
    indices = np.asarray(face_indices, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    tris_per_face = counts - 2
    face_of_tri = np.repeat(np.arange(len(counts)), tris_per_face)
    # Position of each triangle inside its polygon's fan: 0 … k−3.
    offset = np.arange(len(face_of_tri)) - np.repeat(np.cumsum(tris_per_face) - tris_per_face, tris_per_face)
    base = starts[face_of_tri]
    return np.stack([indices[base], indices[base + offset + 1], indices[base + offset + 2]], axis=1)


def _edge_problem(triangles: np.ndarray) -> str | None:
    """Why a triangle mesh is not closed and consistently oriented, or None when it is."""
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    keys, uses = np.unique(undirected, axis=0, return_counts=True)
    bad = uses != 2
    if bad.any():
        a, b = keys[bad][0]
        return (
            f"not watertight: {int(bad.sum())} edge(s) are not shared by exactly two faces "
            f"(e.g. the edge between points {a} and {b} is used by {int(uses[bad][0])} face(s))"
        )
    keys_directed, uses_directed = np.unique(directed, axis=0, return_counts=True)
    if (uses_directed > 1).any():
        a, b = keys_directed[uses_directed > 1][0]
        return (
            f"faces are not consistently oriented: {int((uses_directed > 1).sum())} edge(s) run the same way "
            f"in both of their faces (e.g. the edge from point {a} to point {b})"
        )
    return None


def signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Volume enclosed by a closed triangle mesh, positive when it faces outward [length³]."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def closed_solid(part: MeshPart, file: str) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a mesh part, merge coincident points, check it is watertight and face it outward.

    Returns (vertices [cm] (V, 3) float64, triangles (T, 3) int64), counter-clockwise seen from outside.
    """
    where = (file, part.prim_path)
    vertices = np.asarray(part.vertices, dtype=np.float64)
    if len(part.face_counts) == 0:
        raise scene_error(*where, "faceVertexCounts", "the mesh has no faces")
    triangles = triangulate(part.face_counts, part.face_indices)
    # Points at exactly the same place are one point (DCC tools split them at UV seams).
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    triangles = inverse.reshape(-1)[triangles]
    a, b, c = triangles.T
    triangles = triangles[(a != b) & (b != c) & (c != a)]  # drop triangles collapsed by the merge
    if len(triangles) < 4:
        raise scene_error(*where, "faceVertexIndices", "the mesh encloses no volume (fewer than 4 triangles)")
    used, compact = np.unique(triangles, return_inverse=True)
    vertices, triangles = unique[used], compact.reshape(-1, 3)
    problem = _edge_problem(triangles)
    if problem:
        raise scene_error(*where, "faceVertexIndices", problem)
    volume = signed_volume(vertices, triangles)
    extent = float(np.ptp(vertices, axis=0).max())
    if not abs(volume) > 1e-12 * extent**3:
        raise scene_error(*where, "points", "the mesh encloses no volume")
    if volume < 0:  # closed but inside-out: turn it outward
        triangles = triangles[:, ::-1].copy()
    return vertices, triangles


def union_solids(solids: list[tuple[np.ndarray, np.ndarray]], file: str, paths: list[str]):
    """Unite closed, outward meshes into one watertight solid (manifold3d, float64).

    Returns (vertices (V, 3) float64, triangles (T, 3) int64), outward-facing.
    """
    import manifold3d

    manifolds = []
    for (vertices, triangles), path in zip(solids, paths):
        mesh = manifold3d.Mesh64(
            vert_properties=np.ascontiguousarray(vertices, dtype=np.float64),
            tri_verts=np.ascontiguousarray(triangles, dtype=np.uint64),
        )
        solid = manifold3d.Manifold(mesh)
        if solid.status() != manifold3d.Error.NoError:
            raise scene_error(file, path, "faceVertexIndices", f"not a manifold solid ({solid.status().name})")
        manifolds.append(solid)
    united = manifold3d.Manifold.batch_boolean(manifolds, manifold3d.OpType.Add)
    result = united.to_mesh64()
    vertices = np.array(result.vert_properties, dtype=np.float64)[:, :3]
    triangles = np.array(result.tri_verts, dtype=np.int64)
    if len(triangles) == 0 or united.volume() <= 0:
        raise scene_error(file, paths[0], "points", "the tissue solid is empty")
    return vertices, triangles


def given_solid(part: MeshPart, file: str) -> tuple[np.ndarray, np.ndarray]:
    """A stage's own collision solid (role ``"solid"``) as it stands: fan-triangulated, its points neither merged
    nor reordered (so that the solid the simulation gets is exactly the stored one), checked watertight and
    consistently oriented, and turned outward if it is inside-out. Returns (vertices [cm] (V, 3) float64,
    triangles (T, 3) int64)."""
    where = (file, part.prim_path)
    if len(part.face_counts) == 0:
        raise scene_error(*where, "faceVertexCounts", "the solid has no faces")
    vertices = np.asarray(part.vertices, dtype=np.float64)
    triangles = triangulate(part.face_counts, part.face_indices)
    if len(triangles) < 4:
        raise scene_error(*where, "faceVertexIndices", "the solid encloses no volume (fewer than 4 triangles)")
    problem = _edge_problem(triangles)
    if problem:
        raise scene_error(*where, "faceVertexIndices", problem + " (in a solid, points at one place must be one point)")
    volume = signed_volume(vertices, triangles)
    extent = float(np.ptp(vertices[np.unique(triangles)], axis=0).max())
    if not abs(volume) > 1e-12 * extent**3:
        raise scene_error(*where, "points", "the solid encloses no volume")
    if volume < 0:
        triangles = triangles[:, ::-1].copy()
    return vertices, triangles


def _solid_facts(vertices: np.ndarray, triangles: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(volume, lower corner, upper corner) of a solid, over the points its triangles use."""
    used = vertices[np.unique(triangles)]
    return signed_volume(vertices, triangles), used.min(axis=0), used.max(axis=0)


def mass_moments(vertices: np.ndarray, triangles: np.ndarray, origin) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume [length³], centroid (3,) and central second moment per volume (3, 3) [length²] of a closed, outward
    mesh, by signed tetrahedra from ``origin`` (a point near the solid keeps the sums well conditioned). They do not
    depend on how the surface is triangulated; moving or turning a part changes them."""
    a, b, c = (vertices[triangles[:, k]] - origin for k in range(3))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    volume = det.sum() / 6.0
    s = a + b + c
    first = (det[:, None] * s).sum(axis=0) / 24.0
    second = (np.einsum("t,tik,til->kl", det, np.stack([a, b, c], axis=1), np.stack([a, b, c], axis=1))
              + np.einsum("t,tk,tl->kl", det, s, s)) / 120.0
    centroid = first / volume
    return float(volume), centroid + origin, second / volume - np.outer(centroid, centroid)


def _vec_text(v) -> str:
    return "(" + ", ".join(f"{float(c):.6g}" for c in v) + ")"


def check_united(united, parts: list[tuple[np.ndarray, np.ndarray]], file: str, path: str) -> None:
    """Refuse a union that is not a plausible solid of the parts: not watertight or not outward, bounds other than
    the parts' bounds, or a volume outside [largest part's, sum of the parts']. Guards against the boolean
    library (whatever its version) returning something else than the union."""
    import manifold3d

    vertices, triangles = united
    library = f"manifold3d {getattr(manifold3d, '__version__', '')}".strip()
    problem = _edge_problem(triangles)
    if problem:
        raise scene_error(file, path, "points", f"the united tissue solid ({library}) is {problem}")
    volume, low, high = _solid_facts(vertices, triangles)
    facts = [_solid_facts(v, t) for v, t in parts]
    part_low = np.min([f[1] for f in facts], axis=0)
    part_high = np.max([f[2] for f in facts], axis=0)
    size = float(np.max(part_high - part_low))
    largest, total = max(f[0] for f in facts), sum(f[0] for f in facts)
    slack = SOLID_TOLERANCE * total
    if not largest - slack <= volume <= total + slack:
        raise scene_error(file, path, "points", f"the united tissue solid ({library}) encloses {volume:.6g} cm³, "
                          f"outside [{largest:.6g}, {total:.6g}] cm³ (the largest mesh, all meshes together)")
    if np.abs(low - part_low).max() > SOLID_TOLERANCE * size or np.abs(high - part_high).max() > SOLID_TOLERANCE * size:
        raise scene_error(file, path, "points", f"the united tissue solid ({library}) spans {_vec_text(low)} – "
                          f"{_vec_text(high)} cm, not the meshes' {_vec_text(part_low)} – {_vec_text(part_high)} cm")


def check_same_solid(solid, united, file: str, path: str) -> None:
    """Refuse a stage's own solid that is not the union of its meshes: the two must agree in bounds, volume,
    centroid and second moments (``mass_moments``), each within ``SOLID_TOLERANCE`` (relative to the volume, to
    the scene's size, to its square); how either is triangulated does not matter."""
    _, low, high = _solid_facts(*solid)
    _, union_low, union_high = _solid_facts(*united)
    size = float(np.max(union_high - union_low))
    origin = (union_low + union_high) / 2.0
    volume, centroid, spread = mass_moments(*solid, origin)
    union_volume, union_centroid, union_spread = mass_moments(*united, origin)
    differences = {
        "bounds": max(np.abs(low - union_low).max(), np.abs(high - union_high).max()) / size,
        "volume": abs(volume - union_volume) / abs(union_volume),
        "centroid": float(np.abs(centroid - union_centroid).max()) / size,
        "second moments": float(np.abs(spread - union_spread).max()) / size**2,
    }
    differ = [name for name, value in differences.items() if not value <= SOLID_TOLERANCE]
    if differ:
        raise scene_error(
            file, path, "points",
            f"the solid is not the union of the tissue and obstacle meshes (they differ in {', '.join(differ)}: "
            f"the solid {volume:.6g} cm³ centred at {_vec_text(centroid)}, the union {union_volume:.6g} cm³ at "
            f"{_vec_text(union_centroid)} cm); after editing the meshes, delete this prim (the loader then unites "
            "them) or export their union again",
        )


def winding_numbers(vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number of a closed outward mesh at each point: 1 inside, 0 outside, shape (n,)."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    tri = vertices[triangles]  # (T, 3, 3)
    out = np.empty(len(points))
    for start in range(0, len(points), 128):
        p = points[start : start + 128, None, None, :]
        a, b, c = (tri[None, :, k, :] - p[:, :, 0, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        numerator = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        denominator = (
            la * lb * lc
            + np.einsum("ptk,ptk->pt", a, b) * lc
            + np.einsum("ptk,ptk->pt", b, c) * la
            + np.einsum("ptk,ptk->pt", c, a) * lb
        )
        out[start : start + 128] = 2.0 * np.arctan2(numerator, denominator).sum(axis=1) / (4.0 * math.pi)
    return out


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.einsum("...k,...k->...", p - a, ab) / np.maximum(np.einsum("...k,...k->...", ab, ab), 1e-300)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def unsigned_distances(vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance from each point to the nearest triangle, shape (n,)."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    tri = vertices[triangles]
    a0, b0, c0 = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b0 - a0, c0 - a0)
    length = np.linalg.norm(normal, axis=-1)
    unit = normal / np.maximum(length, 1e-300)[:, None]
    out = np.empty(len(points))
    for start in range(0, len(points), 128):
        p = points[start : start + 128, None, :]
        height = np.einsum("ptk,tk->pt", p - a0, unit)
        q = p - height[..., None] * unit
        # q lies inside the triangle when it is on the inner side of all three edges.
        inside = length > 0
        for u, v in ((a0, b0), (b0, c0), (c0, a0)):
            inside = inside & (np.einsum("ptk,tk->pt", np.cross(v - u, q - u), unit) >= 0)
        edges = np.minimum(
            np.minimum(_segment_distance(p, a0, b0), _segment_distance(p, b0, c0)), _segment_distance(p, c0, a0)
        )
        out[start : start + 128] = np.where(inside, np.abs(height), edges).min(axis=1)
    return out


def signed_distance(scene: Scene, points) -> np.ndarray:
    """Signed distance from points to the scene's collision solid [cm], negative inside, shape (n,)."""
    vertices, triangles = scene.tissue_vertices, scene.tissue_triangles
    distance = unsigned_distances(vertices, triangles, points)
    return np.where(winding_numbers(vertices, triangles, points) > 0.5, -distance, distance)


# ----------------------------------------------------------------------------------------------------------
# From a description to a Scene: union, defaults, cross-checks.
# ----------------------------------------------------------------------------------------------------------


def _lowest_top(vertices: np.ndarray, triangles: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float | None:
    """Lowest vertex height of an upward-facing triangle (normal·ŷ > 0.5) with its centroid in lo–hi in x–z."""
    tri = vertices[triangles]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None]
    centroid = tri.mean(axis=1)
    keep = (
        (normal[:, 1] > 0.5)
        & (centroid[:, 0] >= lo[0]) & (centroid[:, 0] <= hi[0])
        & (centroid[:, 2] >= lo[2]) & (centroid[:, 2] <= hi[2])
    )  # fmt: skip
    return float(tri[keep][:, :, 1].min()) if keep.any() else None


def _given_or(given: np.ndarray | None, default: np.ndarray) -> np.ndarray:
    """The given corner, its NaN (or None: all) components replaced by the default's."""
    if given is None:
        return np.array(default, dtype=float)
    given = np.array(given, dtype=float)
    return np.where(np.isnan(given), default, given)


def _outside_box(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray | None:
    """The first of ``points`` (k, 3) outside the box [low, high], or None."""
    out = np.any((points < low) | (points > high), axis=1)
    return points[np.argmax(out)] if out.any() else None


def _heights_below(vertices: np.ndarray, triangles: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Heights where the vertical line through ``point`` meets the solid's triangles (any order)."""
    tri = vertices[triangles]
    (ax, az), (bx, bz), (cx, cz) = tri[:, 0, [0, 2]].T, tri[:, 1, [0, 2]].T, tri[:, 2, [0, 2]].T
    px, pz = point[0], point[2]
    area = (bx - ax) * (cz - az) - (cx - ax) * (bz - az)
    ok = np.abs(area) > 1e-300
    area = np.where(ok, area, 1.0)
    u = ((bx - px) * (cz - pz) - (cx - px) * (bz - pz)) / area
    v = ((cx - px) * (az - pz) - (ax - px) * (cz - pz)) / area
    w = 1.0 - u - v
    hit = ok & (u >= 0) & (v >= 0) & (w >= 0)
    return (u * tri[:, 0, 1] + v * tri[:, 1, 1] + w * tri[:, 2, 1])[hit]


def check_placement(scene: Scene, d: SceneDescription) -> None:
    """What the schema cannot say: the bleed in the cavity's fluid region (inside the domain box, not deeper than
    :data:`INSIDE_TOLERANCE` in the solid, not above its rim, tissue below it), the nozzle's start and every
    landmark inside the domain box, and a tool box that comes within :data:`TOOL_REACH` of the bleed with a
    lowest height below the rim (so the nozzle can reach the pool). Raises SceneError naming prim and attribute."""
    file = d.source or "<scene built in code>"
    where = "xformOp (world translation)"
    low, high = scene.domain_min, scene.domain_max
    bleed = np.asarray(d.emitter.position, dtype=float)
    box = f"{_vec_text(low)} – {_vec_text(high)} cm"
    if _outside_box(bleed[None], low, high) is not None:
        raise scene_error(file, d.emitter_path, where, f"the bleed point {_vec_text(bleed)} cm lies outside the "
                          f"domain box {box}")
    depth = -float(signed_distance(scene, bleed[None])[0])
    if depth > INSIDE_TOLERANCE:
        raise scene_error(file, d.emitter_path, where, f"the bleed point {np.round(bleed, 4).tolist()} cm lies "
                          f"{depth:.3g} cm inside the tissue solid (at most {INSIDE_TOLERANCE} cm allowed)")
    rim = float(scene.tissue_vertices[np.unique(scene.tissue_triangles)][:, 1].max())
    if bleed[1] > rim + INSIDE_TOLERANCE:
        raise scene_error(file, d.emitter_path, where, f"the bleed point {_vec_text(bleed)} cm lies above the "
                          f"tissue's rim (its highest point, y = {rim:.6g} cm): the blood would not enter the cavity")
    below = _heights_below(scene.tissue_vertices, scene.tissue_triangles, bleed)
    if not (below <= bleed[1] + INSIDE_TOLERANCE).any():
        raise scene_error(file, d.emitter_path, where, f"there is no tissue below the bleed point {_vec_text(bleed)} "
                          "cm: its blood would fall to the bottom of the domain")
    start = np.asarray(d.suction.start, dtype=float)
    if _outside_box(start[None], low, high) is not None:
        raise scene_error(file, d.suction_path, where, f"the nozzle's start {_vec_text(start)} cm lies outside the "
                          f"domain box {box}")
    for path, attribute, points in d.landmark_points:
        point = _outside_box(np.asarray(points, dtype=float), low, high)
        if point is not None:
            raise scene_error(file, path, attribute, f"the landmark point {_vec_text(point)} cm lies outside the "
                              f"domain box {box}")
    nearest = np.clip(bleed, scene.tool_min, scene.tool_max)
    gap = float(np.hypot(*(bleed - nearest)[[0, 2]]))
    if gap > TOOL_REACH:
        raise scene_error(file, d.suction_path, "hemosuction:toolMin", f"the tool box {_vec_text(scene.tool_min)} "
                          f"– {_vec_text(scene.tool_max)} cm keeps the nozzle {gap:.3g} cm from the bleed at "
                          f"{_vec_text(bleed)} cm in x–z (the suction reaches {TOOL_REACH:g} cm): it could not reach "
                          "the pool")
    if scene.tool_min[1] > rim:
        raise scene_error(file, d.suction_path, "hemosuction:toolMin", f"the nozzle's lowest height "
                          f"{scene.tool_min[1]:.6g} cm lies above the tissue's rim (y = {rim:.6g} cm): it could not "
                          "reach the pool")


def build_scene(description: SceneDescription) -> Scene:
    """Unite the meshes, fill in the defaults and cross-check a description; the loader's last stage."""
    d = description
    file = d.source or "<scene built in code>"
    tissue = [m for m in d.meshes if m.role == "tissue"]
    if not tissue:
        raise scene_error(file, "/", ROLE_ATTR, 'no Mesh prim has role "tissue" (a scene needs at least one)')
    solids = [closed_solid(m, file) for m in d.meshes]
    united = union_solids(solids, file, [m.prim_path for m in d.meshes])
    check_united(united, solids, file, tissue[0].prim_path)
    if d.solid is not None:
        vertices, triangles = given_solid(d.solid, file)
        check_same_solid((vertices, triangles), united, file, d.solid.prim_path)
    else:
        vertices, triangles = united
    obstacle_boxes = [
        (solid[0].min(axis=0), solid[0].max(axis=0)) for m, solid in zip(d.meshes, solids) if m.role == "obstacle"
    ]
    suction = d.suction

    # Domain: given, or the solid's x–z bounds and y from its bottom to y_goal + 1.
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    domain_min = _given_or(d.domain_min, low)
    domain_max = _given_or(d.domain_max, np.array([high[0], suction.y_goal + 1.0, high[2]]))
    if not (domain_min < domain_max).all():
        raise scene_error(
            file, d.default_prim_path, "hemosuction:domainMin", f"domain is empty: min {domain_min} max {domain_max} cm"
        )

    # Tool box: given, or the domain's x–z, y from the lowest tissue top to y_goal.
    top = _lowest_top(vertices, triangles, domain_min, domain_max)
    tool_min = _given_or(d.tool_min, np.array([domain_min[0], domain_min[1] if top is None else top, domain_min[2]]))
    tool_max = _given_or(d.tool_max, np.array([domain_max[0], suction.y_goal, domain_max[2]]))
    if not (tool_min <= tool_max).all():
        raise scene_error(
            file, d.suction_path, "hemosuction:toolMin", f"tool box is empty: min {tool_min} max {tool_max} cm"
        )
    if not (tool_min[1] < suction.y_goal <= domain_max[1]):
        raise scene_error(
            file,
            d.suction_path,
            "hemosuction:suction:yGoal",
            f"y_goal {suction.y_goal:g} cm must lie above the tool's lowest height {tool_min[1]:g} cm "
            f"and not above the domain's top {domain_max[1]:g} cm",
        )

    scene = Scene(
        name=d.name,
        tissue_vertices=vertices,
        tissue_triangles=triangles,
        emitter=d.emitter,
        suction=suction,
        domain_min=domain_min,
        domain_max=domain_max,
        tool_min=tool_min,
        tool_max=tool_max,
        obstacle_boxes=obstacle_boxes,
        landmarks=d.landmarks,
        source=d.source,
        source_meters_per_unit=d.source_meters_per_unit,
        source_up_axis=d.source_up_axis,
    )

    check_placement(scene, d)
    if scene.landmarks.fixed_emission is None:
        point = np.array(d.emitter.position, dtype=float)
        point[1] = tool_min[1]
        scene.landmarks = Landmarks(
            flow_ends=d.landmarks.flow_ends,
            flow_middle=d.landmarks.flow_middle,
            end_to_emit_paths=d.landmarks.end_to_emit_paths,
            fixed_emission=np.clip(point, tool_min, tool_max),
        )
    return scene


# ----------------------------------------------------------------------------------------------------------
# Reading a stage.
# ----------------------------------------------------------------------------------------------------------


class _StageReader:
    """Reads attributes with type and value checks, converting stage units and up axis to cm, Y up."""

    def __init__(self, stage, file: str):
        from pxr import Usd, UsdGeom

        self.stage = stage
        self.file = file
        self.time = Usd.TimeCode.EarliestTime()
        self.cache = UsdGeom.XformCache(self.time)
        self.checked_xforms: set[str] = set()
        meters = UsdGeom.GetStageMetersPerUnit(stage)
        if not (math.isfinite(meters) and meters > 0):
            raise scene_error(file, "/", "metersPerUnit", f"must be a finite number > 0, got {meters!r}")
        up = str(UsdGeom.GetStageUpAxis(stage))
        if up not in ("Y", "Z"):
            raise scene_error(file, "/", "upAxis", f'must be "Y" or "Z", got {up!r}')
        self.meters_per_unit = float(meters)
        self.up_axis = up
        self.scale = self.meters_per_unit / 0.01  # stage units -> cm
        self.rotation = np.eye(3) if up == "Y" else ROTATION_Z_UP

    # -- conversions --------------------------------------------------------------------------------------
    def point(self, p) -> np.ndarray:
        """A position in stage units and axes -> cm, Y up."""
        return self.rotation @ np.asarray(p, dtype=np.float64) * self.scale + 0.0  # + 0.0: no −0

    def in_limits(self, prim, name: str, value_cm, what: str = "a coordinate"):
        """Check that lengths converted to cm are finite and within :data:`LENGTH_LIMIT`; returns them."""
        value_cm = np.asarray(value_cm, dtype=np.float64)
        largest = float(np.abs(value_cm).max(initial=0.0)) if np.isfinite(value_cm).all() else math.inf
        if largest > LENGTH_LIMIT:
            units = f" (stage units × {self.scale:g} cm per unit)" if self.scale != 1.0 else ""
            size = "not finite" if math.isinf(largest) else f"{largest:.3g} cm"
            raise scene_error(
                self.file,
                str(prim.GetPath()),
                name,
                f"{what} in cm{units} is {size}; the loader takes at most {LENGTH_LIMIT:g} cm (1 km)",
            )
        return value_cm

    def check_xform_ops(self, prim) -> None:
        """Every op that ``xformOpOrder`` names, on the prim and its ancestors, exists and is finite and valid."""
        from pxr import Tf, UsdGeom

        while prim and not prim.IsPseudoRoot():
            path = str(prim.GetPath())
            if path in self.checked_xforms:
                return
            self.checked_xforms.add(path)
            xformable = UsdGeom.Xformable(prim)
            if not xformable:
                prim = prim.GetParent()
                continue
            order_attr = xformable.GetXformOpOrderAttr()
            order = order_attr.Get(self.time) if order_attr.HasAuthoredValue() else None
            names = np.asarray(order if order is not None else [], dtype=object)
            if names.ndim != 1 or not all(isinstance(n, str) for n in names):
                raise scene_error(self.file, path, "xformOpOrder", f"must be a token[], got {_type_name(order)}")
            for entry in names:
                if entry == "!resetXformStack!":
                    continue
                inverse = entry.startswith("!invert!")  # e.g. a pivot's closing translate
                name = entry.removeprefix("!invert!")
                attr = prim.GetAttribute(name)
                if not attr:
                    raise scene_error(self.file, path, "xformOpOrder", f"names {entry!r}, which the prim does not have")
                try:
                    op = UsdGeom.XformOp(attr, inverse)
                    matrix = np.array(op.GetOpTransform(self.time), dtype=np.float64) if op else None
                except Tf.ErrorException as exc:
                    reason = _tf_reason(exc).removesuffix(" Returning identity matrix.")
                    raise scene_error(self.file, path, name, f"not a valid xform op: {reason}") from None
                if matrix is None:
                    raise scene_error(self.file, path, name, "not a valid xform op")
                if not np.isfinite(matrix).all():
                    raise scene_error(self.file, path, name, f"must be finite, got {attr.Get(self.time)}")
            prim = prim.GetParent()

    def world_matrix(self, prim) -> np.ndarray:
        from pxr import Tf

        self.check_xform_ops(prim)
        try:
            matrix = np.array(self.cache.GetLocalToWorldTransform(prim), dtype=np.float64)
        except Tf.ErrorException as exc:  # the ops are checked above; this is whatever else USD trips over
            raise scene_error(self.file, str(prim.GetPath()), "xformOpOrder", _tf_reason(exc)) from None
        if not np.isfinite(matrix).all():
            raise scene_error(self.file, str(prim.GetPath()), "xformOpOrder", "the world transform is not finite")
        return matrix

    def world_translation(self, prim) -> np.ndarray:
        position = self.point(self.world_matrix(prim)[3, :3])
        return self.in_limits(prim, "xformOp (world translation)", position, "the world translation")

    def world_points(self, prim, local: np.ndarray) -> tuple[np.ndarray, bool]:
        """Local points -> world cm Y up; also whether the transform mirrors (flips the winding)."""
        matrix = self.world_matrix(prim)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported by in_limits
            world = local @ matrix[:3, :3] + matrix[3, :3]
            world = (world @ self.rotation.T) * self.scale + 0.0
        self.in_limits(prim, "points", world, "a point in the world frame")
        return world, bool(np.linalg.det(matrix[:3, :3]) < 0)

    # -- typed attribute access ---------------------------------------------------------------------------
    def raw(self, prim, name: str, kinds: tuple[str, ...], kind_name: str, *, required: bool):
        attr = prim.GetAttribute(name)
        path = str(prim.GetPath())
        if not attr or not attr.HasAuthoredValue():
            if required:
                raise scene_error(self.file, path, name, f"missing (required, of type {kind_name})")
            return None
        type_name = attr.GetTypeName()
        if type_name.isArray or type_name.type.typeName not in kinds:
            raise scene_error(self.file, path, name, f"must be of type {kind_name}, got {type_name}")
        value = attr.Get(self.time)
        if value is None:
            raise scene_error(self.file, path, name, "has no value")
        return value

    def number(
        self, prim, name, *, required=False, low=None, low_inclusive=True, scale=1.0, length=False
    ) -> float | None:
        """A float attribute times ``scale``; ``length``: a coordinate or length, held to LENGTH_LIMIT [cm]."""
        value = self.raw(prim, name, _FLOAT, "float", required=required)
        if value is None:
            return None
        value = float(value)
        bound = "" if low is None else (f" ≥ {low:g}" if low_inclusive else f" > {low:g}")
        ok = math.isfinite(value) and (low is None or (value >= low if low_inclusive else value > low))
        if not ok:
            raise scene_error(
                self.file, str(prim.GetPath()), name, f"must be a finite number{bound}, got {value!r}"
            )
        scaled = value * scale
        if low is not None and not low_inclusive and not scaled > low * scale:  # underflow to zero
            raise scene_error(
                self.file, str(prim.GetPath()), name, f"{value:g} is 0 in cm (× {scale:g} from stage units)"
            )
        if length:
            self.in_limits(prim, name, scaled, "the value")
        elif not math.isfinite(scaled):
            raise scene_error(
                self.file, str(prim.GetPath()), name, f"{value:g} is not finite in cm (× {scale:g} from stage units)"
            )
        return scaled

    def integer(self, prim, name, *, required=False, low=None, high=None) -> int | None:
        value = self.raw(prim, name, _INT, "int", required=required)
        if value is None:
            return None
        if (low is not None and value < low) or (high is not None and value > high):
            span = f"≥ {low}" if high is None else f"in [{low}, {high}]"
            raise scene_error(self.file, str(prim.GetPath()), name, f"must be an integer {span}, got {value}")
        return int(value)

    def array(self, prim, name: str, kind: str) -> np.ndarray | None:
        """A schema array attribute, whatever type the file authored it with: ``kind`` "float3" -> (n, 3)
        float64, "int" -> (n,) int64; None where it has no value. Refuses any other type."""
        attr = prim.GetAttribute(name)
        value = attr.Get(self.time) if attr and attr.HasAuthoredValue() else None
        if value is None:
            return None
        array = np.asarray(value)
        if kind == "float3":
            ok, wanted = array.ndim == 2 and array.shape[1] == 3 and array.dtype.kind == "f", "a float3[] (point3f[])"
        else:
            ok, wanted = array.ndim == 1 and array.dtype.kind in "iu", "an int[]"
        if not ok:
            raise scene_error(self.file, str(prim.GetPath()), name, f"must be {wanted}, got {_type_name(value)}")
        return array.astype(np.float64 if kind == "float3" else np.int64)

    def vector(self, prim, name, size, *, required=False) -> np.ndarray | None:
        kinds, kind_name = (_FLOAT2, "float2") if size == 2 else (_FLOAT3, "float3")
        value = self.raw(prim, name, kinds, kind_name, required=required)
        if value is None:
            return None
        value = np.array(list(value), dtype=np.float64)
        if not np.isfinite(value).all():
            raise scene_error(self.file, str(prim.GetPath()), name, f"must be finite, got {value.tolist()}")
        return value

    def box(self, prim, low_name, high_name) -> tuple[np.ndarray, np.ndarray]:
        """An optional float3 min/max pair -> the box's internal corners [cm, Y up]; NaN where not given.

        Either corner may be missing. A Z-up stage's rotation (x, y, z) -> (x, z, −y) makes the internal
        minimum along z come from the stage's *maximum* along y, so components are picked per axis.
        """
        nan = np.full(3, np.nan)
        low, high = self.vector(prim, low_name, 3), self.vector(prim, high_name, 3)
        if low is not None and high is not None and not (low < high).all():
            raise scene_error(
                self.file, str(prim.GetPath()), low_name, f"must be below {high_name} in every axis: {low} vs {high}"
            )
        for name, corner in ((low_name, low), (high_name, high)):
            if corner is not None:
                self.in_limits(prim, name, corner * self.scale, "a corner")
        low = nan if low is None else low
        high = nan if high is None else high
        if self.up_axis == "Y":
            return low * self.scale + 0.0, high * self.scale + 0.0
        return (
            np.array([low[0], low[2], -high[1]]) * self.scale + 0.0,
            np.array([high[0], high[2], -low[1]]) * self.scale + 0.0,
        )


def _read_mesh(reader: _StageReader, prim, role: str) -> MeshPart:
    from pxr import UsdGeom

    path, file = str(prim.GetPath()), reader.file
    if not prim.IsA(UsdGeom.Mesh):
        kind = prim.GetTypeName() or "typeless prim"
        raise scene_error(file, path, ROLE_ATTR, f'role "{role}" needs a UsdGeom.Mesh, got a {kind}')
    mesh = UsdGeom.Mesh(prim)
    local = reader.array(prim, "points", "float3")
    counts = reader.array(prim, "faceVertexCounts", "int")
    indices = reader.array(prim, "faceVertexIndices", "int")
    if local is None or len(local) == 0:
        raise scene_error(file, path, "points", "missing or empty")
    if counts is None or indices is None:
        raise scene_error(file, path, "faceVertexCounts", "missing (with faceVertexIndices)")
    orientation = mesh.GetOrientationAttr().Get(reader.time)
    if orientation not in ("rightHanded", "leftHanded"):
        raise scene_error(file, path, "orientation", f'must be "rightHanded" or "leftHanded", got {orientation!r}')
    if not np.isfinite(local).all():
        raise scene_error(file, path, "points", "contains non-finite values")
    if (counts < 3).any():
        raise scene_error(file, path, "faceVertexCounts", f"a face has {int(counts.min())} vertices (at least 3)")
    if counts.sum() != len(indices):
        raise scene_error(
            file, path, "faceVertexIndices", f"has {len(indices)} entries but faceVertexCounts sums to {counts.sum()}"
        )
    if len(indices) and (indices.min() < 0 or indices.max() >= len(local)):
        raise scene_error(file, path, "faceVertexIndices", f"an index is outside the {len(local)} points")
    world, mirrored = reader.world_points(prim, local)
    if mirrored != (orientation == "leftHanded"):  # reverse every polygon so that counter-clockwise faces outward
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        indices = np.concatenate([indices[s : s + c][::-1] for s, c in zip(starts, counts)])
    return MeshPart(prim_path=path, role=role, vertices=world, face_counts=counts, face_indices=indices)


def _read_emitter(reader: _StageReader, prim) -> EmitterSpec:
    ns = "hemosuction:emitter:"
    direction = reader.vector(prim, ns + "direction", 3, required=True)
    direction = reader.rotation @ direction
    largest = float(np.abs(direction).max())
    if not largest > 0:
        raise scene_error(reader.file, str(prim.GetPath()), ns + "direction", "has zero length")
    direction = direction / largest  # first, so that neither a huge nor a tiny vector over- or underflows
    width = reader.number(prim, ns + "width", low=0.0, low_inclusive=False, scale=reader.scale, length=True)
    return EmitterSpec(
        position=reader.world_translation(prim),
        direction=direction / np.linalg.norm(direction),
        rate=reader.number(prim, ns + "rate", required=True, low=0.0, low_inclusive=False),
        speed=reader.number(prim, ns + "speed", required=True, low=0.0, scale=reader.scale),
        max_particles=reader.integer(prim, ns + "maxParticles", required=True, low=1, high=MAX_PARTICLES),
        width=1.0 if width is None else width,
    )


def _read_suction(reader: _StageReader, prim) -> tuple[SuctionSpec, np.ndarray | None, np.ndarray | None]:
    ns = "hemosuction:suction:"
    defaults = SuctionSpec(start=np.zeros(3))
    volume = reader.scale * reader.scale * reader.scale  # not scale**3, which raises on overflow
    strength = reader.number(prim, ns + "strength", low=0.0, low_inclusive=False, scale=volume)
    sigma = reader.vector(prim, ns + "sigma", 2)
    if sigma is not None and not (sigma > 0).all():
        raise scene_error(
            reader.file, str(prim.GetPath()), ns + "sigma", f"both values must be > 0, got {sigma.tolist()}"
        )
    if sigma is not None and not (reader.in_limits(prim, ns + "sigma", sigma * reader.scale, "the value") > 0).all():
        raise scene_error(reader.file, str(prim.GetPath()), ns + "sigma", f"{sigma.tolist()} is 0 in cm (underflow)")
    y_goal = reader.number(prim, ns + "yGoal", scale=reader.scale, length=True)
    height = reader.number(prim, ns + "height", low=0.0, low_inclusive=False, scale=reader.scale, length=True)
    tool_min, tool_max = reader.box(prim, "hemosuction:toolMin", "hemosuction:toolMax")
    spec = SuctionSpec(
        start=reader.world_translation(prim),
        strength=defaults.strength if strength is None else strength,
        sigma=defaults.sigma if sigma is None else sigma * reader.scale,
        y_goal=defaults.y_goal if y_goal is None else y_goal,
        height=defaults.height if height is None else height,
    )
    return spec, tool_min, tool_max


def _read_paths(reader: _StageReader, prim) -> list[np.ndarray]:
    from pxr import UsdGeom

    path, file = str(prim.GetPath()), reader.file
    if not prim.IsA(UsdGeom.BasisCurves):
        raise scene_error(file, path, ROLE_ATTR, 'role "endToEmitPath" needs a UsdGeom.BasisCurves')
    curves = UsdGeom.BasisCurves(prim)
    kind = str(curves.GetTypeAttr().Get(reader.time))
    if kind != "linear":
        raise scene_error(file, path, "type", f'must be "linear", got "{kind}"')
    local = reader.array(prim, "points", "float3")
    counts = reader.array(prim, "curveVertexCounts", "int")
    if local is None or counts is None or len(counts) == 0:
        raise scene_error(file, path, "curveVertexCounts", "missing or empty (with points)")
    if (counts < 2).any() or counts.sum() != len(local) or not np.isfinite(local).all():
        raise scene_error(
            file, path, "curveVertexCounts", "every curve needs ≥ 2 finite points, the counts summing to len(points)"
        )
    world, _ = reader.world_points(prim, local)
    return np.split(world, np.cumsum(counts)[:-1])


def _open_stage(path: Path):
    from pxr import Tf, Usd

    file = str(path)
    try:
        if "\0" in file:
            raise SceneError(f"{file!r}: a path cannot hold a NUL character")
        if path.is_dir():
            raise SceneError(f"{file}: is a folder, not a USD file")
        if not path.is_file():
            raise SceneError(f"{file}: no such file")
        if not os.access(path, os.R_OK):
            raise SceneError(f"{file}: cannot be read (permission denied)")
    except OSError as exc:  # e.g. a name too long for the file system
        raise SceneError(f"{file}: {exc.strerror or exc}") from None
    try:
        stage = Usd.Stage.Open(file, Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        raise SceneError(f"{file}: not a readable USD stage: {_tf_reason(exc)}") from None
    if stage is None:
        raise SceneError(f"{file}: not a readable USD stage")
    return stage


def read_description(stage, file: str, name: str) -> SceneDescription:
    """Read a schema-v1 stage into a description in cm, Y up (no union, no defaults yet)."""
    from pxr import Usd, UsdGeom

    version = stage.GetRootLayer().customLayerData.get(SCHEMA_KEY)
    where = (file, "/", f'customLayerData["{SCHEMA_KEY}"]')
    if version is None:
        raise scene_error(*where, f"missing from the root layer (this loader reads schema version {SCHEMA_VERSION})")
    if isinstance(version, bool) or not isinstance(version, int) or version != SCHEMA_VERSION:
        raise scene_error(*where, f"is {version!r}; this loader reads schema version {SCHEMA_VERSION} (an int)")
    reader = _StageReader(stage, file)

    meshes: list[MeshPart] = []
    solids: list[MeshPart] = []
    paths: list[np.ndarray] = []
    path_prims: list[str] = []
    points: dict[str, list] = {role: [] for role in ("emitter", "suction", "flowEnd", "flowMiddle", "fixedEmission")}
    for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        attr = prim.GetAttribute(ROLE_ATTR)
        if not attr or not attr.HasAuthoredValue():
            continue
        role = reader.raw(prim, ROLE_ATTR, ("string",), "string", required=True)
        if role not in ROLES:
            known = ", ".join(ROLES)
            raise scene_error(file, str(prim.GetPath()), ROLE_ATTR, f"unknown role {role!r} (known: {known})")
        if role in ("tissue", "obstacle"):
            meshes.append(_read_mesh(reader, prim, role))
        elif role == "solid":
            solids.append(_read_mesh(reader, prim, role))
        elif role == "endToEmitPath":
            curves = _read_paths(reader, prim)
            paths.extend(curves)
            path_prims.extend([str(prim.GetPath())] * len(curves))
        else:
            if not prim.IsA(UsdGeom.Xformable):
                raise scene_error(file, str(prim.GetPath()), ROLE_ATTR, f'role "{role}" needs an Xform')
            points[role].append(prim)

    for role in ("emitter", "suction", "flowMiddle", "fixedEmission"):
        prims = points[role]
        if len(prims) > 1:
            raise scene_error(
                file,
                str(prims[1].GetPath()),
                ROLE_ATTR,
                f'a second prim with role "{role}" (the first is <{prims[0].GetPath()}>); a scene has at most one',
            )
    if len(solids) > 1:
        raise scene_error(file, solids[1].prim_path, ROLE_ATTR, f'a second prim with role "solid" (the first is '
                          f'<{solids[0].prim_path}>); a scene has at most one')
    if all(m.role != "tissue" for m in meshes):
        raise scene_error(file, "/", ROLE_ATTR, 'no Mesh prim has role "tissue" (a scene needs at least one)')
    emitters, suctions = points["emitter"], points["suction"]
    if not emitters:
        raise scene_error(file, "/", ROLE_ATTR, 'no Xform has role "emitter" (a scene needs exactly one)')
    if not suctions:
        raise scene_error(file, "/", ROLE_ATTR, 'no Xform has role "suction" (a scene needs exactly one)')
    landmarks = Landmarks(
        flow_ends=[reader.world_translation(prim) for prim in points["flowEnd"]],
        flow_middle=reader.world_translation(points["flowMiddle"][0]) if points["flowMiddle"] else None,
        end_to_emit_paths=paths,
        fixed_emission=reader.world_translation(points["fixedEmission"][0]) if points["fixedEmission"] else None,
    )

    marks = points["flowEnd"] + points["flowMiddle"] + points["fixedEmission"]
    landmark_points = [(str(prim.GetPath()), "xformOp (world translation)", reader.world_translation(prim)[None])
                       for prim in marks]
    landmark_points += [(path, "points", curve) for path, curve in zip(path_prims, paths)]
    emitter = _read_emitter(reader, emitters[0])
    suction, tool_min, tool_max = _read_suction(reader, suctions[0])
    default_prim = stage.GetDefaultPrim()
    domain_min = domain_max = None
    if default_prim:
        domain_min, domain_max = reader.box(default_prim, "hemosuction:domainMin", "hemosuction:domainMax")
    return SceneDescription(
        name=name,
        meshes=meshes,
        solid=solids[0] if solids else None,
        emitter=emitter,
        suction=suction,
        landmarks=landmarks,
        domain_min=domain_min,
        domain_max=domain_max,
        tool_min=tool_min,
        tool_max=tool_max,
        source=file,
        source_meters_per_unit=reader.meters_per_unit,
        source_up_axis=reader.up_axis,
        landmark_points=landmark_points,
        emitter_path=str(emitters[0].GetPath()),
        suction_path=str(suctions[0].GetPath()),
        default_prim_path=str(default_prim.GetPath()) if default_prim else "/",
    )


def describe(path: str | os.PathLike, *, name: str | None = None) -> SceneDescription:
    """What a schema-v1 USD stage states, in cm, Y up (before the union and the defaults); raises SceneError.

    ``name`` defaults to the file's stem.
    """
    from pxr import Tf

    path = Path(path)
    stage = _open_stage(path)
    try:
        return read_description(stage, str(path), name or path.stem)
    except Tf.ErrorException as exc:  # anything pxr itself trips over, still without its traceback
        detail = " ".join(str(exc).split())[-300:]
        raise SceneError(f"{path}: USD could not read the stage: {detail}") from None


def load(path: str | os.PathLike, *, name: str | None = None) -> Scene:
    """Read a schema-v1 USD stage into a Scene in cm, Y up; raises SceneError naming file, prim, attribute.

    ``name`` defaults to the file's stem.
    """
    return build_scene(describe(path, name=name))
