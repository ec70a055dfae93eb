"""Geometry of the collision solid, in cm, Y up: triangulation, watertightness, the union of meshes (manifold3d),
the checks of a united or a stage's own solid, mass moments, winding numbers, distances and the signed distance,
heights below a point and the lowest top.

numpy and manifold3d only (manifold3d imported when a union is made); no pxr. ``scenes.build`` uses it to turn a
:class:`SceneDescription` into a :class:`Scene`; its errors are :class:`SceneError` in ``scenes.usd``'s format.
"""

from __future__ import annotations

import math

import numpy as np

from .scene import MeshPart, Scene
from .usd import scene_error

SOLID_TOLERANCE = 1e-5
"""How far a stage's own solid (role "solid") may differ from the union of its meshes: in volume, relative, and
in bounds, relative to the scene's size (float32 points and a boolean library's rounding stay far below it; a
mesh moved by 0.1 mm in a 10 cm scene does not)."""


def triangulate(face_counts: np.ndarray, face_indices: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """Fan-triangulate polygons (v0, v1, …, vk−1) into (v0, vi, vi+1); returns (T, 3) int64, in the polygons' order.

    Given the ``vertices``, a polygon whose fan would hold a triangle of no area (v0 in line with two of its
    neighbours: CAD exporters put edge midpoints into n-gons so) is cut into ears instead (``_ear_clip``): the fan's
    flat triangle would use the polygon's edges twice and the mesh would read as not watertight. Every other
    polygon keeps its fan, so a mesh without such polygons is triangulated exactly as before."""
    counts = np.asarray(face_counts, dtype=np.int64)
    indices = np.asarray(face_indices, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    tris_per_face = counts - 2
    face_of_tri = np.repeat(np.arange(len(counts)), tris_per_face)
    # Position of each triangle inside its polygon's fan: 0 … k−3.
    offset = np.arange(len(face_of_tri)) - np.repeat(np.cumsum(tris_per_face) - tris_per_face, tris_per_face)
    base = starts[face_of_tri]
    fan = np.stack([indices[base], indices[base + offset + 1], indices[base + offset + 2]], axis=1)
    if vertices is None or not (counts > 3).any():
        return fan
    v = np.asarray(vertices, dtype=np.float64)
    a, b, c = (v[fan[:, k]] for k in range(3))
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    scale = np.maximum(np.linalg.norm(b - a, axis=1), np.linalg.norm(c - a, axis=1))
    flat = (area2 <= FLAT * scale**2) & (counts[face_of_tri] > 3)
    if not flat.any():
        return fan
    pieces, first = [], 0
    for face in np.unique(face_of_tri[flat]):
        rows = np.flatnonzero(face_of_tri == face)
        pieces += [fan[first : rows[0]], _ear_clip(indices[starts[face] : starts[face] + counts[face]], v)]
        first = rows[-1] + 1
    return np.concatenate(pieces + [fan[first:]])


FLAT = 1e-10
"""A triangle of a polygon's fan is flat when twice its area is below this share of its longest side from v0,
squared (float64 points in line to their last digits)."""


def _ear_clip(polygon: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Triangles of one planar polygon (point indices in order), cut off ear by ear in the polygon's plane: each
    ear a corner that turns the polygon's way with no other point of it in or on its triangle, so that a point in
    line with its neighbours is never a corner of a flat triangle. Keeps the polygon's winding. A polygon with no
    ear left (self-intersecting, or all in line) falls back to the fan of what is left."""
    p = vertices[polygon]
    normal = np.sum(np.cross(p - p.mean(axis=0), np.roll(p, -1, axis=0) - p.mean(axis=0)), axis=0)  # Newell
    size = float(np.ptp(p, axis=0).max())
    if not np.linalg.norm(normal) > FLAT * size**2:  # no area at all (every point in line): its fan, as it is
        return polygon[np.asarray([(0, k, k + 1) for k in range(1, len(polygon) - 1)], dtype=np.int64)]
    n = normal / np.linalg.norm(normal)
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    q = np.stack([p @ u, p @ np.cross(n, u)], axis=1)  # counter-clockwise, seen along -n
    scale = float(np.ptp(q, axis=0).max()) or 1.0
    eps = FLAT * scale**2

    def cross(o, a, b):
        return (q[a, 0] - q[o, 0]) * (q[b, 1] - q[o, 1]) - (q[a, 1] - q[o, 1]) * (q[b, 0] - q[o, 0])

    left, out = list(range(len(polygon))), []
    while len(left) > 3:
        for i in range(len(left)):
            a, b, c = left[i - 1], left[i], left[(i + 1) % len(left)]
            if cross(a, b, c) <= eps:
                continue  # reflex or in line: not an ear
            if any(cross(a, b, o) >= -eps and cross(b, c, o) >= -eps and cross(c, a, o) >= -eps
                   for o in left if o not in (a, b, c) and not np.array_equal(q[o], q[a])
                   and not np.array_equal(q[o], q[b]) and not np.array_equal(q[o], q[c])):
                continue
            out.append((a, b, c))
            del left[i]
            break
        else:
            out += [(left[0], left[k], left[k + 1]) for k in range(1, len(left) - 1)]
            left = []
    if len(left) == 3:
        out.append(tuple(left))
    return polygon[np.asarray(out, dtype=np.int64)]


def edge_problem(triangles: np.ndarray, point_name=None) -> str | None:
    """Why a triangle mesh is not closed and consistently oriented, or None when it is; ``point_name(k)`` says
    how to name point k in the message (default: its index)."""
    name = point_name or str
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    keys, uses = np.unique(undirected, axis=0, return_counts=True)
    bad = uses != 2
    if bad.any():
        a, b = keys[bad][0]
        return (
            f"not watertight: {int(bad.sum())} edge(s) are not shared by exactly two faces "
            f"(e.g. the edge between points {name(a)} and {name(b)} is used by {int(uses[bad][0])} face(s))"
        )
    keys_directed, uses_directed = np.unique(directed, axis=0, return_counts=True)
    if (uses_directed > 1).any():
        a, b = keys_directed[uses_directed > 1][0]
        return (
            f"faces are not consistently oriented: {int((uses_directed > 1).sum())} edge(s) run the same way "
            f"in both of their faces (e.g. the edge from point {name(a)} to point {name(b)})"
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
    triangles = triangulate(part.face_counts, part.face_indices, vertices)
    # Points at exactly the same place are one point (DCC tools split them at UV seams).
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    triangles = inverse.reshape(-1)[triangles]
    a, b, c = triangles.T
    triangles = triangles[(a != b) & (b != c) & (c != a)]  # drop triangles collapsed by the merge
    if len(triangles) < 4:
        raise scene_error(*where, "faceVertexIndices", "the mesh encloses no volume (fewer than 4 triangles)")
    used, compact = np.unique(triangles, return_inverse=True)
    vertices, triangles = unique[used], compact.reshape(-1, 3)
    # Name a point as the file does: its first index in ``points``, and where it is.
    first = np.empty(len(unique), dtype=np.int64)
    first[inverse.reshape(-1)[::-1]] = np.arange(len(part.vertices))[::-1]
    problem = edge_problem(triangles, lambda k: f"{first[used[k]]} {vec_text(vertices[k])} cm")
    if problem:
        raise scene_error(*where, "faceVertexIndices", problem + _near_points(vertices, triangles, first[used]))
    volume = signed_volume(vertices, triangles)
    extent = float(np.ptp(vertices, axis=0).max())
    if not abs(volume) > 1e-12 * extent**3:
        raise scene_error(*where, "points", "the mesh encloses no volume")
    return vertices, face_outward(vertices, triangles)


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


def _near_points(vertices: np.ndarray, triangles: np.ndarray, names: np.ndarray) -> str:
    """A hint for a mesh that is not closed because points meant as one differ in their last digits: the open
    edges' ends that lie within a millionth of the mesh's size of another point, or ""."""
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    keys, uses = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    ends = np.unique(keys[uses != 2])
    if len(ends) == 0 or len(vertices) > 20000:
        return ""
    reach = 1e-6 * float(np.ptp(vertices, axis=0).max())
    for k in ends:
        d = np.linalg.norm(vertices - vertices[k], axis=1)
        d[k] = np.inf
        j = int(np.argmin(d))
        if d[j] <= reach:
            return (f"; points {names[k]} {vec_text(vertices[k])} and {names[j]} {vec_text(vertices[j])} cm lie "
                    f"{d[j]:.2g} cm apart: only exactly coincident points are merged, so weld them in the tool that "
                    "wrote the mesh")
    return ""


def given_solid(part: MeshPart, file: str) -> tuple[np.ndarray, np.ndarray]:
    """A stage's own collision solid (role ``"solid"``) as it stands: fan-triangulated, its points neither merged
    nor reordered (so that the solid the simulation gets is exactly the stored one), checked watertight and
    consistently oriented, and turned outward if it is inside-out. Returns (vertices [cm] (V, 3) float64,
    triangles (T, 3) int64)."""
    where = (file, part.prim_path)
    if len(part.face_counts) == 0:
        raise scene_error(*where, "faceVertexCounts", "the solid has no faces")
    vertices = np.asarray(part.vertices, dtype=np.float64)
    triangles = triangulate(part.face_counts, part.face_indices, vertices)
    if len(triangles) < 4:
        raise scene_error(*where, "faceVertexIndices", "the solid encloses no volume (fewer than 4 triangles)")
    problem = edge_problem(triangles)
    if problem:
        raise scene_error(*where, "faceVertexIndices", problem + " (in a solid, points at one place must be one point)")
    volume = signed_volume(vertices, triangles)
    extent = float(np.ptp(vertices[np.unique(triangles)], axis=0).max())
    if not abs(volume) > 1e-12 * extent**3:
        raise scene_error(*where, "points", "the solid encloses no volume")
    return vertices, face_outward(vertices, triangles)


def shells(triangles: np.ndarray) -> np.ndarray:
    """The connected shell of each triangle of a mesh (triangles that share a point are of one shell): a label
    per triangle, the least point index of its shell."""
    label = np.arange(int(triangles.max()) + 1)
    u, v = triangles.reshape(-1), np.roll(triangles, -1, axis=1).reshape(-1)
    while True:  # hook every edge's ends onto the lesser label, then shortcut: labels settle on each shell's least
        least = np.minimum(label[u], label[v])
        hooked = label.copy()
        np.minimum.at(hooked, u, least)
        np.minimum.at(hooked, v, least)
        hooked = hooked[hooked]
        if np.array_equal(hooked, label):
            return label[triangles[:, 0]]
        label = hooked


def face_outward(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The triangles of a closed, consistently oriented mesh with each shell facing outward (a copy where one is
    turned). A mesh that encloses negative volume is first turned whole (inside-out, as exported). Then a shell that
    still encloses negative volume is turned too, unless it lies inside another shell: there it is a void in the
    solid, which faces inward by right. (Joining objects in a DCC can leave one of them inside-out; turning only
    the whole mesh by its total volume left such a shell inverted, so the walls took its inside for fluid.)"""
    if signed_volume(vertices, triangles) < 0:
        triangles = triangles[:, ::-1].copy()
    label = shells(triangles)
    ids = np.unique(label)
    if len(ids) == 1:
        return triangles
    inverted = [i for i in ids if signed_volume(vertices, triangles[label == i]) < 0]
    if not inverted:
        return triangles
    outward = triangles.copy()
    for i in inverted:
        outward[label == i] = outward[label == i][:, ::-1]
    turned = triangles.copy()
    for i in inverted:
        mine = label == i
        point = vertices[triangles[mine][0, 0]]
        inside = winding_numbers(vertices, outward[~mine], point[None])[0] > 0.5
        if not inside:
            turned[mine] = turned[mine][:, ::-1]
    return turned


def solid_facts(vertices: np.ndarray, triangles: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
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


def vec_text(v) -> str:
    """A point as messages give it, ``(x, y, z)``, six digits; float noise about zero (a rotated or mirrored
    stage's -1.8e-15) reads 0."""
    return "(" + ", ".join(f"{(0.0 if abs(float(c)) < 1e-9 else float(c)):.6g}" for c in v) + ")"


def check_united(united, parts: list[tuple[np.ndarray, np.ndarray]], file: str, path: str) -> None:
    """Refuse a union that is not a plausible solid of the parts: not watertight or not outward, bounds other than
    the parts' bounds, or a volume outside [largest part's, sum of the parts']. Guards against the boolean
    library (whatever its version) returning something else than the union."""
    import manifold3d

    vertices, triangles = united
    library = f"manifold3d {getattr(manifold3d, '__version__', '')}".strip()
    problem = edge_problem(triangles)
    if problem:
        raise scene_error(file, path, "points", f"the united tissue solid ({library}) is {problem}")
    volume, low, high = solid_facts(vertices, triangles)
    facts = [solid_facts(v, t) for v, t in parts]
    part_low = np.min([f[1] for f in facts], axis=0)
    part_high = np.max([f[2] for f in facts], axis=0)
    size = float(np.max(part_high - part_low))
    largest, total = max(f[0] for f in facts), sum(f[0] for f in facts)
    slack = SOLID_TOLERANCE * total
    if not largest - slack <= volume <= total + slack:
        raise scene_error(file, path, "points", f"the united tissue solid ({library}) encloses {volume:.6g} cm³, "
                          f"outside [{largest:.6g}, {total:.6g}] cm³ (the largest mesh, all meshes together)")
    if np.abs(low - part_low).max() > SOLID_TOLERANCE * size or np.abs(high - part_high).max() > SOLID_TOLERANCE * size:
        raise scene_error(file, path, "points", f"the united tissue solid ({library}) spans {vec_text(low)} – "
                          f"{vec_text(high)} cm, not the meshes' {vec_text(part_low)} – {vec_text(part_high)} cm")


def check_same_solid(solid, united, file: str, path: str) -> None:
    """Refuse a stage's own solid that is not the union of its meshes: the two must agree in bounds, volume,
    centroid and second moments (``mass_moments``), each within ``SOLID_TOLERANCE`` (relative to the volume, to
    the scene's size, to its square); how either is triangulated does not matter."""
    _, low, high = solid_facts(*solid)
    _, union_low, union_high = solid_facts(*united)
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
            f"the solid {volume:.6g} cm³ centred at {vec_text(centroid)}, the union {union_volume:.6g} cm³ at "
            f"{vec_text(union_centroid)} cm); after editing the meshes, delete this prim (the loader then unites "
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
    """Distance from each point to the nearest triangle, shape (n,).

    Each block of points is measured against only the triangles that could be nearest to one of them: a triangle
    whose bounding sphere (about its centroid) lies farther from a point than another triangle's sphere reaches is
    skipped. The skipped ones are never the nearest, and every distance is the same arithmetic on the same
    triangle, so the result equals the all-triangle minimum bit for bit."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    tri = vertices[triangles]
    centre = tri.mean(axis=1)
    reach = np.linalg.norm(tri - centre[:, None, :], axis=-1).max(axis=1)
    out = np.empty(len(points))
    for start in range(0, len(points), 128):
        p = points[start : start + 128]
        to_centre = np.linalg.norm(p[:, None, :] - centre[None], axis=-1)  # (p, T)
        bound = (to_centre + reach).min(axis=1) * (1.0 + 1e-9) + 1e-12  # each point's nearest triangle is this near
        near = ((to_centre - reach) <= bound[:, None]).any(axis=0)
        out[start : start + 128] = _nearest_distances(tri[near], p)
    return out


def _nearest_distances(tri: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance from each point (p, 3) to the nearest of the triangles ``tri`` (T, 3, 3), shape (p,)."""
    a0, b0, c0 = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b0 - a0, c0 - a0)
    length = np.linalg.norm(normal, axis=-1)
    unit = normal / np.maximum(length, 1e-300)[:, None]
    p = points[:, None, :]
    height = np.einsum("ptk,tk->pt", p - a0, unit)
    q = p - height[..., None] * unit
    # q lies inside the triangle when it is on the inner side of all three edges.
    inside = length > 0
    for u, v in ((a0, b0), (b0, c0), (c0, a0)):
        inside = inside & (np.einsum("ptk,tk->pt", np.cross(v - u, q - u), unit) >= 0)
    edges = np.minimum(
        np.minimum(_segment_distance(p, a0, b0), _segment_distance(p, b0, c0)), _segment_distance(p, c0, a0)
    )
    return np.where(inside, np.abs(height), edges).min(axis=1)


def signed_distance(scene: Scene, points) -> np.ndarray:
    """Signed distance from points to the scene's collision solid [cm], negative inside, shape (n,)."""
    vertices, triangles = scene.tissue_vertices, scene.tissue_triangles
    distance = unsigned_distances(vertices, triangles, points)
    return np.where(winding_numbers(vertices, triangles, points) > 0.5, -distance, distance)


def signed_distance_normals(scene: Scene, points: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """The unit gradient of :func:`signed_distance` at ``points`` (n, 3), by central differences of ``eps`` [cm]:
    outward, away from the nearest surface (straight up where the differences vanish), shape (n, 3)."""
    return distance_normals(lambda x: signed_distance(scene, x), points, eps)


def distance_normals(distance, points: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """The unit gradient of a signed distance ``distance`` (a function of points (m, 3) → (m,)) at ``points`` (n,
    3), by central differences of ``eps`` [cm], straight up where the differences vanish, shape (n, 3)."""
    points = np.asarray(points, dtype=float)
    offsets = np.vstack([np.eye(3), -np.eye(3)]) * eps
    around = np.asarray(distance((points[:, None, :] + offsets[None]).reshape(-1, 3)), float).reshape(-1, 6)
    g = (around[:, :3] - around[:, 3:]) / (2 * eps)
    n = np.linalg.norm(g, axis=1, keepdims=True)
    return np.where(n > 1e-9, g / np.maximum(n, 1e-9), np.array([0.0, 1.0, 0.0]))


LATTICE_POINTS = 200_000
"""The most lattice points ``fluid_joined`` measures (a larger box gets a coarser lattice: fewer ways found)."""


def fluid_joined(distance, origins, points, spacing: float = 0.1, margin: float = 0.3,
                 tolerance: float = 0.01) -> np.ndarray:
    """Whether the fluid joins each of ``points`` (n, 3) [cm] to its origin (``origins``: (n, 3), or one point for
    all, in the fluid) without leaving the box around them all, widened by ``margin`` [cm]: a step from the origin to
    a corner of its cell of a lattice ``spacing`` apart, a path of lattice steps, and a step to the point, each clear
    of the walls' surface. ``distance`` gives the distance to that surface (points (m, 3) → (m,); signed or not: its
    size is what counts, so the unsigned distance, without the inside test, will do). A step between points at
    distances d₁, d₂ a length l apart is clear when d₁ + d₂ > l + ``tolerance``: no point of it can touch the
    surface, even if each distance is off by up to half the tolerance [cm] (the wall grid's is within 0.01 cm; a
    step that only grazes the surface is not clear). So the answer is sound, never a way through a wall, and not
    complete: a gap narrower than about two spacings may be missed (the spacing grows where the box would need more
    than ``LATTICE_POINTS``). Shape (n,), bool."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(origins, dtype=float), points.shape)
    size = np.maximum(origins.max(axis=0), points.max(axis=0)) - np.minimum(origins.min(axis=0), points.min(axis=0))
    spacing = max(spacing, float(np.prod(size + 2 * margin) / LATTICE_POINTS) ** (1 / 3))  # coarser: still sound
    first = np.floor((np.minimum(origins.min(axis=0), points.min(axis=0)) - margin) / spacing).astype(int)
    last = np.ceil((np.maximum(origins.max(axis=0), points.max(axis=0)) + margin) / spacing).astype(int)
    shape = tuple(last - first + 1)
    lattice = ((np.indices(shape).reshape(3, -1).T + first) * spacing).reshape(shape + (3,))
    d = np.abs(np.asarray(distance(lattice.reshape(-1, 3)), float)).reshape(shape)
    clear = [(d.take(range(shape[a] - 1), axis=a) + d.take(range(1, shape[a]), axis=a)) > spacing + tolerance
             for a in range(3)]
    corners = np.indices((2, 2, 2)).reshape(3, -1).T

    def cell_steps(x: np.ndarray, own: np.ndarray):
        """For points x (m, 3) at distances own (m,): the index of each corner of each one's cell (8, m, 3), and
        whether the step to it is clear (8, m)."""
        at = np.floor(x / spacing).astype(int) - first + corners[:, None, :]
        at = np.minimum(at, np.array(shape) - 1)
        q = lattice[at[..., 0], at[..., 1], at[..., 2]]
        return at, d[at[..., 0], at[..., 1], at[..., 2]] + own[None] > np.linalg.norm(q - x[None], axis=-1) + tolerance

    to_point = cell_steps(points, np.abs(np.asarray(distance(points), float)))
    unique, which = np.unique(origins, axis=0, return_inverse=True)
    from_origin = cell_steps(unique, np.abs(np.asarray(distance(unique), float)))
    joined = np.zeros(len(points), bool)
    for o in range(len(unique)):
        reached = np.zeros(shape, bool)
        at, ok = from_origin[0][:, o], from_origin[1][:, o]
        reached[at[ok, 0], at[ok, 1], at[ok, 2]] = True
        while True:  # spread along the clear steps until nothing new is reached
            grown = reached.copy()
            for a in range(3):
                lo, hi = [slice(None)] * 3, [slice(None)] * 3
                lo[a], hi[a] = slice(0, -1), slice(1, None)
                grown[tuple(hi)] |= reached[tuple(lo)] & clear[a]
                grown[tuple(lo)] |= reached[tuple(hi)] & clear[a]
            if (grown == reached).all():
                break
            reached = grown
        mine = np.flatnonzero(which.reshape(-1) == o)
        at, ok = to_point[0][:, mine], to_point[1][:, mine]
        joined[mine] = (ok & reached[at[..., 0], at[..., 1], at[..., 2]]).any(axis=0)
    return joined


# ----------------------------------------------------------------------------------------------------------
# Heights: the lowest top of the tissue, where a vertical line meets the solid.
# ----------------------------------------------------------------------------------------------------------


def first_hits(vertices: np.ndarray, triangles: np.ndarray, origin, directions) -> np.ndarray:
    """Distance along each ray ``origin + t · direction`` (t > 0, directions (n, 3)) to the first triangle it
    crosses (Möller–Trumbore), inf where it crosses none."""
    v = np.asarray(vertices, float)[np.asarray(triangles)]
    a, e1, e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    d = np.asarray(directions, float)
    out = np.full(len(d), np.inf)
    o = np.asarray(origin, float)
    for start in range(0, len(d), 64):  # rays in blocks: (64, triangles) intermediates
        dd = d[start : start + 64, None, :]
        p = np.cross(dd, e2[None])
        det = np.sum(e1[None] * p, axis=-1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - a
        u = np.sum(s[None] * p, axis=-1) * inv
        q = np.cross(s, e1)
        w = np.sum(dd * q[None], axis=-1) * inv
        t = np.sum(e2 * q, axis=-1)[None] * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 1e-9)
        out[start : start + 64] = np.where(hit, t, np.inf).min(axis=1)
    return out


def lowest_top(vertices: np.ndarray, triangles: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float | None:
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


def heights_below(vertices: np.ndarray, triangles: np.ndarray, point: np.ndarray) -> np.ndarray:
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

