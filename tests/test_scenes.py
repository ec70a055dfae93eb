"""Scene layer: USD schema v1 loading, unit and axis conversion, validation, the built-ins, the scene CLI."""

from __future__ import annotations

import importlib
import re
import math
import shutil
import subprocess
import sys

from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt
from scipy.spatial import cKDTree

from hemosuction import scenes
from hemosuction.scenes import author, builtin
from hemosuction.scenes.build import INSIDE_TOLERANCE
from hemosuction.scenes.geometry import edge_problem, signed_volume, triangulate, unsigned_distances

# ----------------------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------------------


def _close(a, b, tol: float, what: str) -> None:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, f"{what}: shape {a.shape} vs {b.shape}"
    assert np.allclose(a, b, rtol=tol, atol=tol * 10.0), f"{what}: {a} vs {b}"  # 10 cm: the scene's size


def _canonical(triangles: np.ndarray) -> set[tuple[int, int, int]]:
    """Triangles as a set, each rotated to start at its smallest index (orientation kept)."""
    shift = np.argmin(triangles, axis=1)
    rows = np.arange(len(triangles))[:, None]
    return set(map(tuple, triangles[rows, (shift[:, None] + np.arange(3)) % 3]))


def assert_meshes_close(va, ta, vb, tb, tol: float, *, same_triangles: bool) -> None:
    """Two solids agree: the same points one to one (within tol relative to the 10 cm scene size) and the same
    surface (each one's face centres lie on the other, same volume); with ``same_triangles`` also the same
    triangles, in any order."""
    assert len(va) == len(vb), f"{len(va)} vs {len(vb)} vertices"
    distance, match = cKDTree(vb).query(va)
    assert distance.max() <= tol * 10.0, f"a vertex moved by {distance.max()}"
    assert len(set(match)) == len(va), "vertices do not match one to one"
    for (v1, t1), (v2, t2) in (((va, ta), (vb, tb)), ((vb, tb), (va, ta))):
        assert unsigned_distances(v2, t2, v1[t1].mean(axis=1)).max() <= tol * 10.0, "surfaces differ"
    assert signed_volume(va, ta) == pytest.approx(signed_volume(vb, tb), rel=tol)
    if same_triangles:
        assert _canonical(match[ta]) == _canonical(tb), "triangles differ"


def assert_same_surface(va, ta, vb, tb, tol: float) -> None:
    """Two solids are the same walls, however each is triangulated: each one's vertices and face centres lie on the
    other's surface (within tol relative to the 10 cm scene size), and they enclose the same volume (relative
    tol)."""
    for (v1, t1), (v2, t2) in (((va, ta), (vb, tb)), ((vb, tb), (va, ta))):
        probes = np.concatenate([v1[np.unique(t1)], v1[t1].mean(axis=1)])
        gap = unsigned_distances(v2, t2, probes).max()
        assert gap <= tol * 10.0, f"surfaces differ: a point of one lies {gap:.3g} cm off the other"
    assert signed_volume(va, ta) == pytest.approx(signed_volume(vb, tb), rel=tol), "volumes differ"


def assert_scenes_close(a: scenes.Scene, b: scenes.Scene, tol: float = 1e-5, *, same_triangles=False) -> None:
    """Every field of two scenes agrees within tol (relative to the 10 cm scene size): the solids as
    assert_same_surface (with ``same_triangles``: as assert_meshes_close, point for point and triangle for
    triangle)."""
    if same_triangles:
        assert_meshes_close(a.tissue_vertices, a.tissue_triangles, b.tissue_vertices, b.tissue_triangles, tol,
                            same_triangles=True)
    else:
        assert_same_surface(a.tissue_vertices, a.tissue_triangles, b.tissue_vertices, b.tissue_triangles, tol)
    for field in ("domain_min", "domain_max", "tool_min", "tool_max"):
        _close(getattr(a, field), getattr(b, field), tol, field)
    for field in ("position", "direction", "rate", "speed", "width"):
        _close(getattr(a.emitter, field), getattr(b.emitter, field), tol, f"emitter.{field}")
    assert (a.emitter.max_particles, a.emitter.count_across) == (b.emitter.max_particles, b.emitter.count_across)
    for field in ("start", "strength", "sigma", "y_goal", "height"):
        _close(getattr(a.suction, field), getattr(b.suction, field), tol, f"suction.{field}")
    assert len(a.obstacle_boxes) == len(b.obstacle_boxes)
    for (a0, a1), (b0, b1) in zip(a.obstacle_boxes, b.obstacle_boxes):
        _close(a0, b0, tol, "obstacle min")
        _close(a1, b1, tol, "obstacle max")
    la, lb = a.landmarks, b.landmarks
    assert len(la.flow_ends) == len(lb.flow_ends) and len(la.end_to_emit_paths) == len(lb.end_to_emit_paths)
    for pa, pb in zip(la.flow_ends + la.end_to_emit_paths, lb.flow_ends + lb.end_to_emit_paths):
        _close(pa, pb, tol, "landmark")
    for field in ("flow_middle", "fixed_emission"):
        pa, pb = getattr(la, field), getattr(lb, field)
        assert (pa is None) == (pb is None), field
        if pa is not None:
            _close(pa, pb, tol, field)


@pytest.fixture(scope="module")
def case1_file(tmp_path_factory):
    """Case 1's shipped data written to a fresh cm, Y-up stage (its solid included)."""
    return scenes.author_builtin("case1", tmp_path_factory.mktemp("base") / "case1.usda")


@pytest.fixture(scope="module")
def case1_scene():
    """Case 1 built in code."""
    return scenes.builtin_scene("case1")


def _drop_solid(stage):
    """The stage without its own solid: the loader unites the meshes (for edits that change them)."""
    stage.RemovePrim("/Cavity/Solid")


def edited(base, tmp_path, edit, name="edited.usda"):
    """A copy of the stage at ``base`` after ``edit(stage)``, saved; returns its path."""
    path = tmp_path / name
    shutil.copy(base, path)
    stage = Usd.Stage.Open(str(path))
    edit(stage)
    stage.GetRootLayer().Save()
    return path


def _set(path: str, name: str, type_name, value):
    """An edit that replaces an attribute with one of the given type and value."""

    def edit(stage):
        prim = stage.GetPrimAtPath(path)
        prim.RemoveProperty(name)
        prim.CreateAttribute(name, type_name, custom=True).Set(value)

    return edit


# ----------------------------------------------------------------------------------------------------------
# Round trips and conversions
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", scenes.builtin_names())
def test_author_save_load_round_trip(name, tmp_path):
    """A built-in authored in code, saved and loaded back, equals the scene built in code triangle for triangle:
    without a solid (the loader unites the meshes) and with one (united by the author code)."""
    built = scenes.builtin_scene(name)
    plain = scenes.write_stage(author.builtin_description(name), tmp_path / f"{name}.usda")
    loaded = scenes.load(plain)
    assert loaded.name == name and loaded.source == str(plain)
    assert_scenes_close(loaded, built, tol=1e-6, same_triangles=True)
    with_solid = scenes.author_builtin(name, tmp_path / f"{name}-solid.usda", from_code=True)
    assert Usd.Stage.Open(str(with_solid)).GetPrimAtPath("/Cavity/Solid")
    assert_scenes_close(scenes.load(with_solid), built, tol=1e-6, same_triangles=True)


@pytest.mark.parametrize("name", scenes.builtin_names())
def test_shipped_builtins_match_their_authoring(name):
    """The committed .usda files hold the walls the author code makes now: the same surface and volume, however
    this machine's manifold3d triangulates them (the triangles themselves are pinned by the next test)."""
    assert_scenes_close(scenes.load_builtin(name), scenes.builtin_scene(name), tol=1e-6)
    assert scenes.resolve(name).name == name


# The built-ins' collision solids as shipped (made by manifold3d 3.5.5; every result in docs/RESULTS.md ran on
# them): (Scene.solid_hash, vertices, triangles, volume [cm³]).
PINNED_SOLIDS = {
    "case1": ("ebd22b892083", 238, 472, 146.8368),
    "case2": ("ebd22b892083", 238, 472, 146.8368),
    "cavity": ("ebd22b892083", 238, 472, 146.8368),
}


@pytest.mark.parametrize("name", scenes.builtin_names())
def test_builtin_solids_are_pinned(name):
    """The walls the fluid meets in a built-in are the shipped ones bit for bit, whatever boolean library is
    installed: a changed solid changes every result, so this names what changed."""
    scene = scenes.load_builtin(name)
    pinned_hash, pinned_vertices, pinned_triangles, pinned_volume = PINNED_SOLIDS[name]
    volume = signed_volume(scene.tissue_vertices, scene.tissue_triangles)
    changes = [
        f"{what} {now} (pinned {then})"
        for what, now, then in (
            ("vertices", len(scene.tissue_vertices), pinned_vertices),
            ("triangles", len(scene.tissue_triangles), pinned_triangles),
            ("volume", f"{volume:.7g} cm³", f"{pinned_volume:.7g} cm³"),
        )
        if now != then
    ] or ["the same counts and volume: points or triangle order moved"]
    assert scene.solid_hash == pinned_hash, (
        f"{name}'s collision solid changed: hash {scene.solid_hash} (pinned {pinned_hash}); " + "; ".join(changes)
        + ". If this is meant, re-run docs/RESULTS.md on the new walls, then update PINNED_SOLIDS."
    )
    assert f"{volume:.7g}" == f"{pinned_volume:.7g}"


def test_solid_hash_sees_what_the_simulation_sees():
    """The hash changes with a point moved by one float32 step and with the triangle order, not with float64 noise
    below float32's resolution."""
    scene = scenes.load_builtin("case1")
    v, t = scene.tissue_vertices.copy(), scene.tissue_triangles.copy()
    base = scenes.solid_hash(v, t)
    assert scenes.solid_hash(v * (1 + 1e-12), t) == base
    moved = v.copy()
    moved[5, 1] = np.nextafter(np.float32(moved[5, 1]), np.float32(10))
    assert scenes.solid_hash(moved, t) != base
    assert scenes.solid_hash(v, t[::-1]) != base


def test_a_stage_of_the_shipped_data_runs_on_the_shipped_walls(tmp_path):
    """`scene author` writes the shipped data: in mm and Z up it loads to the built-in's solid point for point
    (float32 rounding aside) and triangle for triangle."""
    path = scenes.author_builtin("case2", tmp_path / "case2-mm.usda", meters_per_unit=0.001, up_axis="Z")
    assert_scenes_close(scenes.load(path), scenes.load_builtin("case2"), tol=1e-6, same_triangles=True)
    cm = scenes.author_builtin("case2", tmp_path / "case2.usda")
    assert scenes.load(cm).solid_hash == scenes.load_builtin("case2").solid_hash


def test_a_stale_solid_is_refused_and_without_it_the_meshes_are_united(case1_file, tmp_path):
    """Moving the obstacle 1 mm without re-exporting the solid is refused, naming the solid prim and saying what to
    do; with the solid deleted the loader unites the moved meshes."""

    def move_obstacle(stage):
        attr = UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Obstacle")).GetPointsAttr()
        attr.Set(Vt.Vec3fArray.FromNumpy((np.array(attr.Get()) + [0.0, 0.0, 0.1]).astype(np.float32)))

    stale = edited(case1_file, tmp_path, move_obstacle)
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(stale)
    message = str(info.value)
    assert message.startswith(f"{stale}: </Cavity/Solid> points: ") and "not the union" in message, message
    assert "delete this prim" in message
    united = scenes.load(edited(stale, tmp_path, _drop_solid, name="united.usda"))
    assert united.obstacle_boxes[0][0][2] == pytest.approx(3.0)
    assert signed_volume(united.tissue_vertices, united.tissue_triangles) == pytest.approx(146.8368, rel=1e-6)
    assert united.solid_hash != scenes.load_builtin("case1").solid_hash


def test_a_broken_union_is_refused(case1_file, tmp_path, monkeypatch):
    """Whatever the boolean library returns is checked: a union that lost a face, or that does not span the meshes,
    is refused naming the tissue prim."""
    loader = importlib.import_module("hemosuction.scenes.build")  # the module whose build_scene calls union_solids
    path = edited(case1_file, tmp_path, _drop_solid)
    unite = loader.union_solids

    def lose_a_face(solids, file, paths):
        v, t = unite(solids, file, paths)
        return v, t[1:]

    def shrink(solids, file, paths):
        v, t = unite(solids, file, paths)
        return v * 0.9, t

    for broken, words in ((lose_a_face, "not watertight"), (shrink, "outside")):
        monkeypatch.setattr(loader, "union_solids", broken)
        with pytest.raises(scenes.SceneError) as info:
            scenes.load(path)
        assert str(info.value).startswith(f"{path}: </Cavity/Tissue> points: the united tissue solid (manifold3d")
        assert words in str(info.value), str(info.value)


@pytest.mark.parametrize(
    ("meters_per_unit", "up_axis"), [(1.0, "Y"), (0.001, "Y"), (0.01, "Z"), (1.0, "Z"), (0.001, "Z")]
)
def test_units_and_up_axis_convert_to_cm_y_up(meters_per_unit, up_axis, tmp_path, case1_scene):
    """The same scene written in m / mm / cm and Y-up / Z-up loads to the same cm, Y-up scene."""
    path = tmp_path / "converted.usda"
    scenes.write_stage(author.builtin_description("case1"), path, meters_per_unit=meters_per_unit, up_axis=up_axis)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == meters_per_unit and UsdGeom.GetStageUpAxis(stage) == up_axis
    loaded = scenes.load(path)
    assert (loaded.source_meters_per_unit, loaded.source_up_axis) == (meters_per_unit, up_axis)
    assert_scenes_close(loaded, case1_scene, tol=1e-5)


def test_z_up_rotation_is_proper_and_maps_up_to_y():
    """The Z-up → Y-up rotation is right-handed (det +1) and sends stage z to internal y."""
    from hemosuction.scenes.usd import ROTATION_Z_UP

    assert np.isclose(np.linalg.det(ROTATION_Z_UP), 1.0)
    assert np.allclose(ROTATION_Z_UP @ [0, 0, 1], [0, 1, 0])
    assert np.allclose(ROTATION_Z_UP @ ROTATION_Z_UP.T, np.eye(3))


def test_world_transforms_are_honoured(case1_file, case1_scene, tmp_path):
    """Meshes, emitters and landmarks under rotated, scaled, translated and mirrored parents load in place."""
    parent = Gf.Matrix4d().SetScale(Gf.Vec3d(2.0, 2.0, 2.0)) * Gf.Matrix4d().SetRotate(
        Gf.Rotation(Gf.Vec3d(0, 1, 0), 90.0)
    ) * Gf.Matrix4d().SetTranslate(Gf.Vec3d(3.0, -2.0, 1.0))
    mirror = Gf.Matrix4d().SetScale(Gf.Vec3d(-1.0, 1.0, 1.0))

    def reparent(stage, path, matrix):
        """Move the prim under a new Xform with ``matrix``, moving its own data by the inverse."""
        inverse = np.array(matrix.GetInverse())
        group = UsdGeom.Xform.Define(stage, path + "Group")
        group.AddTransformOp().Set(matrix)
        layer = stage.GetRootLayer()
        new_path = path + "Group/" + path.rsplit("/", 1)[1]
        Sdf.CopySpec(layer, path, layer, new_path)
        stage.RemovePrim(path)
        prim = stage.GetPrimAtPath(new_path)
        if prim.IsA(UsdGeom.Mesh):
            points = np.array(prim.GetAttribute("points").Get(), dtype=float)
            local = points @ inverse[:3, :3] + inverse[3, :3]
            prim.GetAttribute("points").Set(Vt.Vec3fArray.FromNumpy(local.astype(np.float32)))
        else:
            op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]
            op.Set(Gf.Vec3d(*(np.append(np.array(op.Get()), 1.0) @ inverse)[:3]))

    def edit(stage):
        reparent(stage, "/Cavity/Tissue", parent)
        reparent(stage, "/Cavity/Obstacle", mirror)
        reparent(stage, "/Cavity/Emitter", parent)
        reparent(stage, "/Cavity/Landmarks/FlowEnd1", parent)

    assert_scenes_close(scenes.load(edited(case1_file, tmp_path, edit)), case1_scene, tol=1e-5)


def test_a_scalar_float_given_as_an_int_reads_as_that_float(case1_file, tmp_path):
    """``int hemosuction:emitter:rate = 2`` (an author's natural spelling of 2.0) loads as the float would."""
    as_float = [_set(E, EM + "rate", F, 2.0), _set(E, EM + "width", F, 1.0), _set(S, SU + "strength", F, 120.0)]
    as_int = [_set(E, EM + "rate", I, 2), _set(E, EM + "width", I, 1), _set(S, SU + "strength", I, 120)]
    loaded = [scenes.load(edited(case1_file, tmp_path, lambda stage, edits=edits: [e(stage) for e in edits],
                                 name=f"{kind}.usda"))
              for kind, edits in (("float", as_float), ("int", as_int))]
    assert loaded[0].emitter.rate == 2.0 and loaded[0].suction.strength == 120.0
    assert_scenes_close(loaded[1], loaded[0], tol=1e-9)


def test_polygons_of_any_size_are_triangulated(case1_file, tmp_path):
    """An obstacle built of hexagons and quads loads; its bounds and inside are right."""
    angles = np.arange(6) * math.pi / 3
    ring = np.stack([5.0 + 0.8 * np.cos(angles), np.zeros(6), 4.1 + 0.8 * np.sin(angles)], axis=1)
    points = np.concatenate([ring + [0, 1.0, 0], ring + [0, 2.5, 0]])
    # Bottom hexagon faces down (clockwise seen from above), top faces up, six quad sides.
    faces = [[0, 5, 4, 3, 2, 1], [6, 7, 8, 9, 10, 11]] + [[k, (k + 1) % 6, (k + 1) % 6 + 6, k + 6] for k in range(6)]

    def edit(stage):
        _drop_solid(stage)
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Obstacle"))
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
        mesh.GetFaceVertexCountsAttr().Set([len(f) for f in faces])
        mesh.GetFaceVertexIndicesAttr().Set([i for f in faces for i in f])

    scene = scenes.load(edited(case1_file, tmp_path, edit))
    (low, high), = scene.obstacle_boxes
    assert np.allclose(low, points.min(axis=0), atol=1e-6) and np.allclose(high, points.max(axis=0), atol=1e-6)
    sd = scenes.signed_distance(scene, [[5.0, 2.0, 4.1], [5.0, 2.0, 2.0]])
    assert sd[0] < 0 < sd[1]


def test_triangulate_fans_polygons():
    """A triangle, a quad and a pentagon become 1 + 2 + 3 fan triangles."""
    tris = triangulate(np.array([3, 4, 5]), np.arange(12))
    assert tris.tolist() == [[0, 1, 2], [3, 4, 5], [3, 5, 6], [7, 8, 9], [7, 9, 10], [7, 10, 11]]


def _box_faces(base: int = 0) -> list[list[int]]:
    """The six quads of the box of ``_box_points``' corners, counter-clockwise seen from outside."""
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]]
    return [[base + i for i in q] for q in quads]


def _box_points(low, high) -> np.ndarray:
    (x0, y0, z0), (x1, y1, z1) = low, high
    return np.array([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1],
                     [x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1]], dtype=float)


def _solid(points, faces):
    from hemosuction.scenes.geometry import closed_solid
    from hemosuction.scenes.scene import MeshPart

    part = MeshPart(prim_path="/T", role="tissue", vertices=np.asarray(points, float),
                    face_counts=np.array([len(f) for f in faces]), face_indices=np.array([i for f in faces for i in f]))
    return closed_solid(part, "t.usda")


def test_an_ngon_with_points_in_line_is_triangulated_without_flat_triangles():
    """A CAD-style box whose bottom is an octagon through its edges' midpoints and whose sides are pentagons that
    share them: the fan from the octagon's corner would hold flat triangles (and the mesh read as not watertight, 4
    faces on one edge); cut into ears it is closed, every triangle has area, and it encloses the box's volume."""
    corners = _box_points([0, 0, 0], [10, 3, 8])
    mids = np.array([[5, 0, 0], [10, 0, 4], [5, 0, 8], [0, 0, 4]], dtype=float)  # 8 … 11
    points = np.concatenate([corners, mids])
    bottom = [0, 11, 3, 10, 2, 9, 1, 8]  # facing down, from a corner: the fan's first triangle (0, 11, 3) is flat
    sides = [[0, 8, 1, 5, 4], [2, 10, 3, 7, 6], [1, 9, 2, 6, 5], [0, 4, 7, 3, 11]]
    top = [[4, 5, 6, 7]]
    vertices, triangles = _solid(points, [bottom, *sides, *top])
    assert edge_problem(triangles) is None
    assert signed_volume(vertices, triangles) == pytest.approx(240.0)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    assert np.linalg.norm(np.cross(b - a, c - a), axis=1).min() > 1e-6
    # A polygon with nothing in line keeps its fan (every mesh that loaded before loads the same).
    assert triangulate(np.array([4]), np.array([0, 1, 2, 3]), corners).tolist() == [[0, 1, 2], [0, 2, 3]]
    # One with every point in line has no plane to cut ears in: its fan, without a word of numpy's (the loader
    # then refuses the mesh as enclosing no volume or not closed).
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], dtype=float)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert triangulate(np.array([4]), np.arange(4), line).tolist() == [[0, 1, 2], [0, 2, 3]]


@pytest.mark.parametrize("inner, volume", [
    (_box_faces(8), 240.0 + 2.0),                          # a second box beside it, wound inside-out: turned
    ([f[::-1] for f in _box_faces(8)], 240.0 + 2.0),       # the same, wound right
])
def test_each_shell_of_a_mesh_faces_outward(inner, volume):
    """One mesh of two shells (objects joined in a DCC), the second a 1 × 2 × 1 cm box away from the first: wound
    either way, each shell ends up facing outward (the second was left inside-out when only the whole mesh's volume
    was looked at, and the walls took its inside for fluid)."""
    small = _box_points([11, 0, 0], [12, 2, 1])
    faces = [f[::-1] for f in _box_faces()] + inner  # the quads as listed face inward: reversed, outward
    vertices, triangles = _solid(np.concatenate([_box_points([0, 0, 0], [10, 3, 8]), small]), faces)
    assert signed_volume(vertices, triangles) == pytest.approx(volume)
    for shell in (triangles[:12], triangles[12:]):
        assert signed_volume(vertices, shell) > 0


def test_a_void_inside_a_shell_keeps_facing_inward():
    """A closed shell inside another that faces inward is a void in the solid, not an inside-out object: kept."""
    outer = [f[::-1] for f in _box_faces()]
    void = _box_faces(8)  # facing inward
    points = np.concatenate([_box_points([0, 0, 0], [10, 3, 8]), _box_points([4, 1, 3], [6, 2, 5])])
    vertices, triangles = _solid(points, outer + void)
    assert signed_volume(vertices, triangles) == pytest.approx(240.0 - 4.0)


def test_default_domain_tool_box_and_fixed_emission(case1_file, tmp_path):
    """Without domain, tool box and fixedEmission the loader derives them as documented."""

    def edit(stage):
        for prim, name in (
            ("/Cavity", "hemosuction:domainMin"),
            ("/Cavity", "hemosuction:domainMax"),
            ("/Cavity/Suction", "hemosuction:toolMin"),
            ("/Cavity/Suction", "hemosuction:toolMax"),
        ):
            stage.GetPrimAtPath(prim).RemoveProperty(name)
        stage.RemovePrim("/Cavity/Landmarks/FixedEmission")

    scene = scenes.load(edited(case1_file, tmp_path, edit))
    assert np.allclose(scene.domain_min, [0, 0, 0]) and np.allclose(scene.domain_max, [10, 10, 8.2])
    assert np.allclose(scene.tool_min, [0, 1, 0], atol=1e-6) and np.allclose(scene.tool_max, [10, 9, 8.2])
    assert np.allclose(scene.landmarks.fixed_emission, [0.7, 1.0, 1.0])


# ----------------------------------------------------------------------------------------------------------
# The built-in cavity
# ----------------------------------------------------------------------------------------------------------


def test_builtin_solid_is_watertight_outward_and_separates_fluid_from_tissue():
    """The cavity solid is closed and outward; channel points are outside it, floor/wall/obstacle points inside."""
    scene = scenes.load_builtin("cavity")
    assert edge_problem(scene.tissue_triangles) is None
    volume = signed_volume(scene.tissue_vertices, scene.tissue_triangles)
    # Block − cavity + obstacle, plus the fillets' (1 − π/4) r² cross-section along the 33.1 cm of walls.
    expected = 10 * 3 * 8.2 - 9 * 2 * 7.2 + 6 * 2 * 2.4 + (1 - math.pi / 4) * 0.25 * (2 * 9 + 2 * 7.2 - 2.4)
    assert volume == pytest.approx(expected, rel=2e-3)
    fluid = [[5, 2, 1.5], [8, 1.5, 4], [3, 2, 6.5], [9, 1.2, 7], [0.9, 1.4, 1.5], [6.8, 1.05, 4.1], [5, 5, 4]]
    tissue = [[5, 0.5, 4], [0.25, 2, 1.5], [9.75, 2, 4], [5, 2, 0.25], [5, 2, 7.95], [3, 2, 4], [0.55, 1.05, 1.5]]
    assert (scenes.signed_distance(scene, fluid) > 0).all()
    assert (scenes.signed_distance(scene, tissue) < 0).all()
    ((low, high),) = scene.obstacle_boxes  # the block sinks into wall and floor (see author.cavity_obstacle)
    assert low == pytest.approx([0.25, 0.5, 2.9]) and high == pytest.approx([6.5, 3, 5.3])


def test_builtin_bleeds_and_landmarks_are_where_design_puts_them():
    """Case 1 and case 2 carry DESIGN §3b's bleeds, suction parameters and baseline points."""
    one, two = scenes.load_builtin("case1"), scenes.load_builtin("case2")
    assert one.emitter.position == pytest.approx([0.7, 1, 1]) and one.emitter.direction == pytest.approx([1, 0, 0])
    assert two.emitter.position == pytest.approx([9.3, 1, 4]) and two.emitter.direction == pytest.approx([-1, 0, 0])
    for scene in (one, two):
        assert (scene.emitter.speed, scene.emitter.rate, scene.emitter.max_particles) == (5, 1, 500)
        assert scene.emitter.width == pytest.approx(1.0)
        assert scene.suction.strength == pytest.approx(100) and scene.suction.sigma == pytest.approx([0.5**0.5] * 2)
        assert (scene.suction.y_goal, scene.suction.height) == (9, 5)
        assert scene.tool_min == pytest.approx([0, 1, 0]) and scene.tool_max == pytest.approx([9.5, 9, 7.7])
        assert scene.domain_max == pytest.approx([10, 10, 8.2])
    assert one.landmarks.fixed_emission == pytest.approx([1, 1, 1])
    assert two.landmarks.fixed_emission == pytest.approx([7, 1, 4])
    assert [p.tolist() for p in two.landmarks.flow_ends] == [[1, 1, 7], [1, 1, 1]]
    assert len(two.landmarks.end_to_emit_paths) == 2
    assert one.landmarks.end_to_emit_paths[0] == pytest.approx(np.array([[2, 1, 7], [7, 1, 7], [7, 1, 2], [2, 1, 2]]))


def test_wall_emitters_are_92_inside_the_fluid_and_face_away_from_their_walls():
    """The heatmap's 92 bleeds lie in the U channel, 0.2 off a wall, at y = 1, jetting along the inward normal."""
    scene = scenes.load_builtin("cavity")
    emitters = scenes.wall_emitters(scene)
    assert len(emitters) == 92
    positions = np.array([e.position for e in emitters])
    directions = np.array([e.direction for e in emitters])
    x, y, z = positions.T
    assert (y == 1.0).all() and all(e.speed == 5.0 for e in emitters)
    assert ((x > 0.5) & (x < 9.5) & (z > 0.5) & (z < 7.7)).all()
    in_obstacle = (x >= 0.5) & (x <= 6.5) & (z >= 2.9) & (z <= 5.3)
    assert not in_obstacle.any()
    assert np.allclose(np.linalg.norm(directions, axis=1), 1.0) and (directions[:, 1] == 0).all()
    # Not inside the solid (only the floor fillet's skin), and outside it one particle radius up.
    assert (scenes.signed_distance(scene, positions) > -INSIDE_TOLERANCE).all()
    assert (scenes.signed_distance(scene, positions + [0, 0.3, 0]) > 0).all()
    # 0.2 back against the jet, above the fillet, is the wall's surface.
    on_wall = scenes.signed_distance(scene, positions - 0.2 * directions + [0, 1.0, 0])
    assert np.abs(on_wall).max() < 1e-6
    assert len({tuple(p) for p in positions.round(6)}) == 92


def test_no_wall_emitter_starts_new_blood_past_the_middle_of_a_wall():
    """Every one of the 92 passes the load's jet check; the ten beside a corner only with their narrower rows
    (``CORNER_ROW_WIDTHS``), each the widest of 0.05 cm steps that passes. With the full 1 cm row they fail."""
    from dataclasses import replace
    from hemosuction.scenes.build import jet_problem
    from hemosuction.scenes.builtin import CORNER_ROW_WIDTHS

    scene = scenes.load_builtin("cavity")
    emitters = scenes.wall_emitters(scene)
    assert [k for k, e in enumerate(emitters) if e.width != scene.emitter.width] == sorted(CORNER_ROW_WIDTHS)
    for k, e in enumerate(emitters):
        assert jet_problem(scene, e) is None, k
    for k, width in CORNER_ROW_WIDTHS.items():
        assert emitters[k].width == width
        assert "past the middle of a wall" in jet_problem(scene, replace(emitters[k], width=round(width + 0.05, 2)))
        assert "past the middle of a wall" in jet_problem(scene, replace(emitters[k], width=1.0))


# ----------------------------------------------------------------------------------------------------------
# Rejections: each names the file, the prim and the attribute
# ----------------------------------------------------------------------------------------------------------

E, S, PATH1 = "/Cavity/Emitter", "/Cavity/Suction", "/Cavity/Landmarks/EndToEmitPath1"
F, I, F2, F3, STR = (
    Sdf.ValueTypeNames.Float,
    Sdf.ValueTypeNames.Int,
    Sdf.ValueTypeNames.Float2,
    Sdf.ValueTypeNames.Float3,
    Sdf.ValueTypeNames.String,
)
NAN, INF = float("nan"), float("inf")


def _remove_face(stage):
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Tissue"))
    counts, indices = list(mesh.GetFaceVertexCountsAttr().Get()), list(mesh.GetFaceVertexIndicesAttr().Get())
    mesh.GetFaceVertexCountsAttr().Set(counts[1:])
    mesh.GetFaceVertexIndicesAttr().Set(indices[3:])


def _flip_face(stage):
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Tissue"))
    indices = list(mesh.GetFaceVertexIndicesAttr().Get())
    indices[0], indices[1] = indices[1], indices[0]
    mesh.GetFaceVertexIndicesAttr().Set(indices)


def _second_emitter(stage):
    layer = stage.GetRootLayer()
    Sdf.CopySpec(layer, E, layer, E + "2")


def _move_emitter(stage):
    UsdGeom.Xformable(stage.GetPrimAtPath(E)).GetOrderedXformOps()[0].Set(Gf.Vec3d(5.0, 0.4, 4.0))


def _cubic_path(stage):
    UsdGeom.BasisCurves(stage.GetPrimAtPath(PATH1)).GetTypeAttr().Set("cubic")


def _move(path, position):
    """An edit that moves an Xform's translate op to ``position`` (stage units)."""
    return lambda stage: UsdGeom.Xformable(stage.GetPrimAtPath(path)).GetOrderedXformOps()[0].Set(Gf.Vec3d(*position))


def _wide_domain_bleed_beside_the_tissue(stage):
    stage.GetPrimAtPath("/Cavity").GetAttribute("hemosuction:domainMax").Set(Gf.Vec3f(20, 10, 8.2))
    stage.GetPrimAtPath("/Cavity/Suction").GetAttribute("hemosuction:toolMax").Set(Gf.Vec3f(20, 9, 7.7))
    _move(E, (15.0, 1.5, 4.0))(stage)


def _tool_box_inside_the_floor(stage):
    _set(S, "hemosuction:toolMin", F3, Gf.Vec3f(0, 0.2, 0))(stage)
    _set(S, "hemosuction:toolMax", F3, Gf.Vec3f(9.5, 0.8, 7.7))(stage)  # case1's floor: the tissue up to y = 1


def _path_leaves_the_domain(stage):
    UsdGeom.BasisCurves(stage.GetPrimAtPath(PATH1)).GetPointsAttr().Set(
        Vt.Vec3fArray([Gf.Vec3f(2, 1, 7), Gf.Vec3f(7, 1, 7), Gf.Vec3f(7, 1, -5), Gf.Vec3f(2, 1, 2)]))


EM, SU = "hemosuction:emitter:", "hemosuction:suction:"


def _schema(value):
    """An edit that sets the root layer's customLayerData (None: empty)."""
    data = {} if value is None else {"hemosuction:schemaVersion": value}
    return lambda stage: setattr(stage.GetRootLayer(), "customLayerData", data)


def _remove(path, name):
    """An edit that removes an attribute."""
    return lambda stage: stage.GetPrimAtPath(path).RemoveProperty(name)


# case: (edit, prim the message must name, attribute it must name)
REJECTIONS = {
    "schema missing": (_schema(None), "/", "hemosuction:schemaVersion"),
    "schema 2": (_schema(2), "/", "hemosuction:schemaVersion"),
    "schema string": (_schema("1"), "/", "hemosuction:schemaVersion"),
    "no tissue": (_set("/Cavity/Tissue", "hemosuction:role", STR, "obstacle"), "/", "hemosuction:role"),
    "tissue not watertight": (_remove_face, "/Cavity/Tissue", "faceVertexIndices"),
    "tissue misoriented": (_flip_face, "/Cavity/Tissue", "faceVertexIndices"),
    "no emitter": (lambda stage: stage.RemovePrim(E), "/", "hemosuction:role"),
    "two emitters": (_second_emitter, E + "2", "hemosuction:role"),
    "emitter inside tissue": (_move_emitter, E, "translation"),
    "rate zero": (_set(E, EM + "rate", F, 0.0), E, EM + "rate"),
    "rate negative": (_set(E, EM + "rate", F, -1.0), E, EM + "rate"),
    "rate nan": (_set(E, EM + "rate", F, NAN), E, EM + "rate"),
    "rate inf": (_set(E, EM + "rate", F, INF), E, EM + "rate"),
    "rate missing": (_remove(E, EM + "rate"), E, EM + "rate"),
    "speed negative": (_set(E, EM + "speed", F, -5.0), E, EM + "speed"),
    "speed nan": (_set(E, EM + "speed", F, NAN), E, EM + "speed"),
    "maxParticles zero": (_set(E, EM + "maxParticles", I, 0), E, EM + "maxParticles"),
    "width zero": (_set(E, EM + "width", F, 0.0), E, EM + "width"),
    "direction zero": (_set(E, EM + "direction", F3, Gf.Vec3f(0, 0, 0)), E, EM + "direction"),
    "direction nan": (_set(E, EM + "direction", F3, Gf.Vec3f(NAN, 0, 0)), E, EM + "direction"),
    "strength zero": (_set(S, SU + "strength", F, 0.0), S, SU + "strength"),
    "strength nan": (_set(S, SU + "strength", F, NAN), S, SU + "strength"),
    "sigma zero": (_set(S, SU + "sigma", F2, Gf.Vec2f(0.0, 0.7)), S, SU + "sigma"),
    "sigma nan": (_set(S, SU + "sigma", F2, Gf.Vec2f(NAN, 0.7)), S, SU + "sigma"),
    "yGoal above domain": (_set(S, SU + "yGoal", F, 20.0), S, SU + "yGoal"),
    "rate of type string": (_set(E, EM + "rate", STR, "1"), E, EM + "rate"),
    "maxParticles of type float": (_set(E, EM + "maxParticles", F, 500.0), E, EM + "maxParticles"),
    "direction of type float": (_set(E, EM + "direction", F, 1.0), E, EM + "direction"),
    "sigma of type float": (_set(S, SU + "sigma", F, 0.7), S, SU + "sigma"),
    "unknown role": (_set(E, "hemosuction:role", STR, "bleed"), E, "hemosuction:role"),
    "a role in another case": (_set(E, "hemosuction:role", STR, "Emitter"), E, "hemosuction:role"),
    "tissue role on an Xform": (_set(S, "hemosuction:role", STR, "tissue"), S, "hemosuction:role"),
    "cubic path": (_cubic_path, PATH1, "type"),
    # Placement (beyond the schema): scenes.build.check_placement.
    "emitter far outside the domain": (_move(E, (5.0, 1.5, 60.5)), E, "translation"),
    "emitter above the rim": (_move(E, (5.0, 4.0, 1.5)), E, "translation"),
    "no tissue below the emitter": (_wide_domain_bleed_beside_the_tissue, E, "translation"),
    "suction start outside the domain": (_move(S, (5.0, 1.0, 20.0)), S, "translation"),
    "flow end outside the domain": (_move("/Cavity/Landmarks/FlowEnd1", (1.0, 1.0, 70.0)),
                                    "/Cavity/Landmarks/FlowEnd1", "translation"),
    "path outside the domain": (_path_leaves_the_domain, PATH1, "points"),
    "tool box far from the bleed": (_set(S, "hemosuction:toolMin", F3, Gf.Vec3f(8, 1, 6)), S, "hemosuction:toolMin"),
    "tool box above the rim": (_set(S, "hemosuction:toolMin", F3, Gf.Vec3f(0, 5, 0)), S, "hemosuction:toolMin"),
    "tool box inside the tissue": (_tool_box_inside_the_floor, S, "hemosuction:toolMax"),
}

PLACEMENT_WORDS = {
    "a role in another case": "unknown role 'Emitter' (did you mean 'emitter'?)",
    "emitter inside tissue": "cm inside the walls (tissue and obstacles; at most 0.3 cm allowed); it lies in "
                             "</Cavity/Tissue> (tissue)",
    "emitter far outside the domain": "outside the domain box",
    "emitter above the rim": "above the tissue's rim",
    "no tissue below the emitter": "no tissue below",
    "suction start outside the domain": "outside the domain box",
    "flow end outside the domain": "outside the domain box",
    "path outside the domain": "(7, 1, -5)",
    "tool box far from the bleed": "could not reach the pool",
    "tool box above the rim": "above the tissue's rim",
    "tool box inside the tissue": "inside it everywhere",
}
"""What each placement rejection must say (so that an earlier, unrelated check cannot pass for it)."""


@pytest.mark.parametrize("case", list(REJECTIONS))
def test_malformed_stage_is_rejected_naming_prim_and_attribute(case, case1_file, tmp_path):
    """Each malformed stage raises SceneError naming the file, the prim and the attribute."""
    edit, prim, attribute = REJECTIONS[case]
    path = edited(case1_file, tmp_path, edit)
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: <{prim}> "), message
    assert attribute in message, message
    assert PLACEMENT_WORDS.get(case, "") in message, message


@pytest.mark.parametrize("content", [b"hello, not a stage", b"#usda 1.0\n(\n garbage {{\n"])
def test_unreadable_file_is_rejected_naming_the_file(content, tmp_path):
    """A file that is not a USD stage raises SceneError naming it, not a pxr traceback."""
    path = tmp_path / "broken.usda"
    path.write_bytes(content)
    with pytest.raises(scenes.SceneError, match="not a readable USD stage") as info:
        scenes.load(path)
    assert str(info.value).startswith(str(path))
    with pytest.raises(scenes.SceneError, match="no such file"):
        scenes.load(tmp_path / "missing.usda")


# ----------------------------------------------------------------------------------------------------------
# CLI, end to end
# ----------------------------------------------------------------------------------------------------------


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "scene", *args], capture_output=True, text=True, timeout=60
    )


def test_cli_list_and_show():
    """`scene list` names every built-in; `scene show case1` prints its conversion, geometry, bleed and landmarks."""
    listing = _cli("list")
    assert listing.returncode == 0 and all(name in listing.stdout for name in scenes.builtin_names())
    show = _cli("show", "case1")
    assert show.returncode == 0, show.stderr
    triangles = f"{len(scenes.load_builtin('case1').tissue_triangles)} triangles"
    for text in ("metersPerUnit 0.01, up axis Y", triangles, "emitter   at (0.7, 1, 1)", "(1, 1, 7)", "y_goal 9"):
        assert text in show.stdout, show.stdout


def test_cli_author_and_generate_replace_only_stages_they_wrote(tmp_path):
    """``scene author`` / ``scene generate --out F`` over a stage of the user's own replaced it without a word: such
    a file is kept (exit 2, it is named); a stage that hemosuction wrote is replaced, as a re-run expects. A suite
    written into a folder of other stages says that a suite of the folder would score them too."""
    mine = tmp_path / "mine.usda"
    mine.write_text("#usda 1.0\n(\n    metersPerUnit = 0.0254\n)\n")
    original = mine.read_bytes()
    for args in (("author", "case1"), ("generate", "--kind", "bowl", "--seed", "1")):
        refused = _cli(*args, "--out", str(mine))
        assert refused.returncode == 2 and f"--out {mine}: exists and is not a stage that hemosuction wrote" in \
            refused.stderr, refused.stderr
        assert mine.read_bytes() == original
    ours = tmp_path / "ours.usda"
    for args in (("author", "case1"), ("author", "case2"), ("generate", "--kind", "bowl", "--seed", "2")):
        assert _cli(*args, "--out", str(ours)).returncode == 0
    suite = _cli("generate", "--suite", "standard", "--out", str(tmp_path))
    assert suite.returncode == 0, suite.stderr
    assert "also holds 2 other stages (mine.usda, ours.usda)" in suite.stdout
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(ours))  # saved again by a tool, unchanged: still ours to replace
    assert layer.Export(str(ours)) and _cli("generate", "--kind", "bowl", "--seed", "3", "--out", str(ours)).returncode == 0
    text = ours.read_text()  # a stage hemosuction wrote, edited by hand since: kept as edited
    assert "hemosuction:emitter:rate = 1" in text
    ours.write_text(text.replace("hemosuction:emitter:rate = 1", "hemosuction:emitter:rate = 2"))
    for args in (("author", "case1"), ("generate", "--kind", "bowl", "--seed", "1")):
        refused = _cli(*args, "--out", str(ours))
        assert refused.returncode == 2 and f"--out {ours}: hemosuction wrote this stage, but it has been edited since" \
            in refused.stderr, refused.stderr
        assert "hemosuction:emitter:rate = 2" in ours.read_text()


def test_cli_author_then_validate_ok_and_bad(tmp_path):
    """`scene author` writes a stage that `scene validate` accepts; a broken one exits 2 with the reason on stderr."""
    out = tmp_path / "c2.usda"
    authored = _cli("author", "case2", "--out", str(out), "--meters-per-unit", "1", "--up-axis", "Z")
    assert authored.returncode == 0, authored.stderr
    assert not [p for p in tmp_path.iterdir() if p.name != "c2.usda"]  # the temporary name is gone
    ok = _cli("validate", str(out))
    assert ok.returncode == 0 and ok.stdout.startswith("OK "), ok.stderr
    bad = edited(out, tmp_path, _set(E, "hemosuction:emitter:rate", F, -1.0), name="bad.usda")
    rejected = _cli("validate", str(bad))
    assert rejected.returncode == 2 and rejected.stdout == ""
    assert f"<{E}> hemosuction:emitter:rate" in rejected.stderr and "Traceback" not in rejected.stderr


# ----------------------------------------------------------------------------------------------------------
# USD composition: a stage that did not compose as written is refused, in the loader's words
# ----------------------------------------------------------------------------------------------------------


def _with_arc(base, tmp_path, name, arc, target, prim="/Cavity/Extra"):
    """The case 1 stage plus one composition arc: a sublayer, or a reference or payload on a new prim."""

    def edit(stage):
        layer = stage.GetRootLayer()
        if arc == "subLayers":
            layer.subLayerPaths.append(target)
            return
        spec = Sdf.CreatePrimInLayer(layer, prim)
        spec.specifier = Sdf.SpecifierDef
        if arc == "references":
            asset, target_prim = (target, "") if isinstance(target, str) else target
            spec.referenceList.Prepend(Sdf.Reference(asset, target_prim))
        else:
            spec.payloadList.Prepend(Sdf.Payload(target))

    return edited(base, tmp_path, edit, name=name)


COMPOSITION = {
    "missing sublayer": ("subLayers", "missing.usda", "/", "Could not load sublayer @missing.usda@"),
    "reference to a non-USD file": ("references", "/etc/passwd", "/Cavity/Extra", "Could not open asset @/etc/passwd@"),
    "payload to a missing file": ("payload", "nothere.usda", "/Cavity/Extra", "Could not open asset @nothere.usda@"),
}


@pytest.mark.parametrize("case", list(COMPOSITION))
def test_a_stage_that_did_not_compose_is_refused_naming_layer_prim_and_arc(case, case1_file, tmp_path, capfd):
    """A missing sublayer, a reference to a file that is not a layer, a payload to a missing file: each is a
    SceneError naming the file, the prim and the arc, with no USD log line on the terminal; allowed, the stage
    loads with the problem among its warnings."""
    arc, target, prim, words = COMPOSITION[case]
    path = _with_arc(case1_file, tmp_path, "broken.usda", arc, target)
    capfd.readouterr()
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: <{prim}> {arc}: ") and words in message, message
    assert "anon:" not in message and "--allow-composition-errors" in message
    scene = scenes.load(path, allow_composition_errors=True)
    assert any(w.startswith(f"{path}: <{prim}> {arc}: ") and words in w for w in scene.warnings), scene.warnings
    assert scene.solid_hash == scenes.load_builtin("case1").solid_hash
    captured = capfd.readouterr()
    assert "Warning: in" not in captured.err + captured.out and "stage.cpp" not in captured.err, captured.err


def test_a_reference_cycle_is_refused(case1_file, tmp_path):
    """a.usda references b.usda, which references a.usda: refused, naming the prim and the cycle."""
    layer = Sdf.Layer.CreateNew(str(tmp_path / "b.usda"))
    spec = Sdf.CreatePrimInLayer(layer, "/Loop")
    spec.specifier = Sdf.SpecifierDef
    spec.referenceList.Prepend(Sdf.Reference("./a.usda", "/Cavity/Extra"))
    layer.Save()
    path = _with_arc(case1_file, tmp_path, "a.usda", "references", ("./b.usda", "/Loop"))
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: </Cavity/Extra> references: Cycle detected"), message


def test_a_stage_composed_of_two_layers_loads_as_its_flattened_self(tmp_path):
    """A valid stage whose cavity comes by reference from a second layer in another folder loads to the same walls
    as that stage flattened; `scene show` names the second layer as coming from outside the stage's folder."""
    parts = scenes.author_builtin("case1", tmp_path / "lib" / "parts.usda")
    root = tmp_path / "scene" / "root.usda"
    root.parent.mkdir()
    layer = Sdf.Layer.CreateNew(str(root))
    layer.customLayerData = {"hemosuction:schemaVersion": 1}
    layer.pseudoRoot.SetInfo("metersPerUnit", 0.01)
    layer.pseudoRoot.SetInfo("upAxis", "Y")
    spec = Sdf.CreatePrimInLayer(layer, "/Cavity")
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "Xform"
    spec.referenceList.Prepend(Sdf.Reference("../lib/parts.usda", "/Cavity"))
    layer.defaultPrim = "Cavity"
    layer.Save()
    composed = scenes.load(root)
    assert composed.warnings == [] and composed.layers[0] == str(root.resolve())
    assert str(parts.resolve()) in composed.layers
    flat = tmp_path / "flat.usda"
    Usd.Stage.Open(str(root)).Flatten().Export(str(flat))
    flattened = scenes.load(flat)
    assert composed.solid_hash == flattened.solid_hash == scenes.load_builtin("case1").solid_hash
    assert_scenes_close(composed, flattened, tol=1e-9, same_triangles=True)
    show = _cli("show", str(root))
    assert show.returncode == 0 and f"from outside the stage's folder: {parts.resolve()}" in show.stdout, show.stdout


def test_cli_validate_refuses_a_broken_composition_and_allows_it_on_request(case1_file, tmp_path):
    """`scene validate` exits 2 with the loader's message (no USD log lines); with --allow-composition-errors it
    says OK and lists the problem as a warning."""
    path = _with_arc(case1_file, tmp_path, "broken.usda", "subLayers", "missing.usda")
    refused = _cli("validate", str(path))
    assert refused.returncode == 2 and refused.stderr.startswith(f"{path}: </> subLayers: "), refused.stderr
    assert "Warning: in" not in refused.stderr
    allowed = _cli("validate", str(path), "--allow-composition-errors")
    assert allowed.returncode == 0 and "1 warning(s)" in allowed.stdout and "missing.usda" in allowed.stdout
    assert "Warning: in" not in allowed.stderr


def test_a_hole_is_named_by_the_file_s_point_indices(case1_file, tmp_path):
    """A face deleted from the obstacle (six quads: its points are 0…7 in the file) is reported with an edge of that
    face, by the indices the file gives its points, and where they are."""

    def drop_face(stage):
        _drop_solid(stage)
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Obstacle"))
        counts, indices = list(mesh.GetFaceVertexCountsAttr().Get()), list(mesh.GetFaceVertexIndicesAttr().Get())
        mesh.GetFaceVertexCountsAttr().Set(counts[1:])
        mesh.GetFaceVertexIndicesAttr().Set(indices[4:])

    quad = [0, 3, 2, 1]  # the obstacle's first face (scenes.author.box_mesh)
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(edited(case1_file, tmp_path, drop_face))
    message = str(info.value)
    match = re.search(r"between points (\d+) \(([^)]*)\) cm and (\d+) \(([^)]*)\) cm", message)
    assert match and "</Cavity/Obstacle> faceVertexIndices: not watertight" in message, message
    a, b = int(match[1]), int(match[3])
    assert {a, b} <= set(quad) and abs(quad.index(a) - quad.index(b)) in (1, 3), message
    stage = Usd.Stage.Open(str(case1_file))
    points = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Obstacle")).GetPointsAttr().Get())
    assert np.allclose([float(v) for v in match[2].split(",")], points[a], atol=1e-4)


def test_a_stage_in_mm_without_meters_per_unit_is_told_to_set_it(tmp_path):
    """Case 1 written in mm without its boxes and removal height (as a user's own stage often is), then its metersPerUnit removed (so
    read as cm): refused, and the message says what the tissue's size came out as and to set metersPerUnit."""
    path = scenes.author_builtin("case1", tmp_path / "mm.usda", meters_per_unit=0.001)
    stage = Usd.Stage.Open(str(path))
    for prim, name in (("/Cavity", "hemosuction:domainMin"), ("/Cavity", "hemosuction:domainMax"),
                       ("/Cavity/Suction", "hemosuction:toolMin"), ("/Cavity/Suction", "hemosuction:toolMax"),
                       ("/Cavity/Suction", "hemosuction:suction:yGoal")):
        stage.GetPrimAtPath(prim).RemoveProperty(name)
    stage.GetRootLayer().pseudoRoot.ClearInfo("metersPerUnit")
    stage.GetRootLayer().Save()
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(path)
    assert "the tissue spans 100 × 30 × 82 cm, read with metersPerUnit 0.01" in str(info.value), str(info.value)
    assert "set the stage's metersPerUnit" in str(info.value)


def test_a_stage_in_mm_read_as_cm_is_told_its_units_were_not_authored(tmp_path):
    """Case 1 in mm with its metersPerUnit removed but its boxes kept: 100 cm across in cm, so its bleed lies in the
    walls; the refusal says that the units were not authored (and not only that the size is past the general bound,
    60 cm, as it would for units stated wrong)."""
    path = scenes.author_builtin("case1", tmp_path / "mm.usda", meters_per_unit=0.001)
    stage = Usd.Stage.Open(str(path))
    stage.GetRootLayer().pseudoRoot.ClearInfo("metersPerUnit")
    stage.GetRootLayer().Save()
    with pytest.raises(scenes.SceneError, match=re.escape(
            "; note: metersPerUnit is not authored, so the stage is read in cm (USD's fallback) and the tissue is "
            "100 cm across, larger than a body cavity; if the stage is in mm, author metersPerUnit = 0.001")):
        scenes.load(path)


@pytest.mark.parametrize("name, hint", [
    ("stage.txt", "(a USD stage is named .usda (text), .usdc (binary), .usd (either) or .usdz; this one .txt)"),
    ("stage", "this one has no suffix)"),
    ("stage.usdc", "(.usda is text and .usdc binary: does the suffix match what the file holds?)"),
])
def test_a_stage_under_a_wrong_suffix_says_which_suffixes_there_are(case1_file, tmp_path, name, hint):
    path = tmp_path / name
    shutil.copy(case1_file, path)  # a text stage
    with pytest.raises(scenes.SceneError, match="not a readable USD stage") as info:
        scenes.load(path)
    assert str(info.value).endswith(hint), str(info.value)


def test_a_text_stage_with_a_syntax_error_is_not_told_to_check_its_suffix(case1_file, tmp_path):
    """A .usda that is text with a typo in it gets USD's reason (file and line) and no hint about the suffix, which
    would send its author the wrong way; the hint is for a file whose content is not what its suffix says."""
    path = tmp_path / "typo.usda"
    path.write_text(case1_file.read_text().replace("def Mesh", "def Mesh {", 1))
    with pytest.raises(scenes.SceneError, match="not a readable USD stage") as info:
        scenes.load(path)
    assert "suffix" not in str(info.value) and "typo.usda" in str(info.value)


def test_points_that_nearly_coincide_are_named_as_such(case1_file, tmp_path):
    """Two copies of a point that differ in their last float digit leave the mesh open: the refusal says which
    points nearly coincide and to weld them (it read like a hole)."""
    from hemosuction.scenes.geometry import closed_solid
    from hemosuction.scenes.scene import MeshPart

    points = np.concatenate([_box_points([0, 0, 0], [10, 3, 8]), [[10, 3, 8 + 1e-6]]])
    faces = [f[::-1] for f in _box_faces()]
    faces[1] = [8 if i == 6 else i for i in faces[1]]  # one face takes the copy of point 6
    part = MeshPart(prim_path="/T", role="tissue", vertices=points, face_counts=np.array([4] * 6),
                    face_indices=np.array([i for f in faces for i in f]))
    with pytest.raises(scenes.SceneError, match=r"not watertight.*; points (6|8) \(10, 3, 8\) and (8|6) \(10, 3, 8\) "
                                                r"cm lie 1e-06 cm apart: only exactly coincident points are merged"):
        closed_solid(part, "t.usda")


def test_a_role_written_as_a_token_reads_as_the_string(case1_file, tmp_path):
    """DCC tools write ``token hemosuction:role``: it reads as the string would; float noise about 0 in a
    position reads 0 in messages."""
    from hemosuction.scenes.geometry import vec_text

    def edit(stage):
        prim = stage.GetPrimAtPath(E)
        prim.RemoveProperty("hemosuction:role")
        prim.CreateAttribute("hemosuction:role", Sdf.ValueTypeNames.Token, custom=True).Set("emitter")

    assert scenes.load(edited(case1_file, tmp_path, edit)).emitter.rate == scenes.load(case1_file).emitter.rate
    assert vec_text([-1.776e-15, 3.155e-31, 2.5]) == "(0, 0, 2.5)"


def test_a_missing_scene_names_the_built_ins():
    """`resolve` of a name that is neither a file nor a built-in says which built-ins there are."""
    with pytest.raises(scenes.SceneError, match="no such file .and no built-in scene has that name: case1, case2"):
        scenes.resolve("case3")


def test_a_placement_error_in_a_mm_z_up_stage_says_how_to_read_its_positions(tmp_path):
    """Positions in placement errors are the scene's (cm, y up); for a stage in mm with Z up the message says how to
    turn them into the stage's own coordinates, and that rule gives back the point the user wrote."""
    from hemosuction.scenes import procedural

    path = procedural.write_cavity("bowl", 1, tmp_path / "bowl-mm.usda", meters_per_unit=0.001, up_axis="Z")
    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath("/Cavity/Landmarks/FixedEmission")
    UsdGeom.Xformable(prim).GetOrderedXformOps()[0].Set(Gf.Vec3d(40.0, 900.0, 20.0))  # mm, Z up: far beside it
    stage.Save()
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(path)
    message = str(info.value)
    assert "outside the domain box" in message and "metersPerUnit 0.001, Z up" in message
    assert "(x, −z, y) × 10" in message
    cm = np.array([float(v) for v in message.split("the landmark point (")[1].split(")")[0].split(",")])
    np.testing.assert_allclose(np.array([cm[0], -cm[2], cm[1]]) * 10, [40.0, 900.0, 20.0], atol=1e-3)


def test_a_nozzle_start_outside_the_tool_box_loads_with_a_warning_naming_it(case1_file, tmp_path):
    """The start below the tool's lowest height is kept in the scene (it is where the warm-up holds the nozzle) and
    named in the warnings (which `scene validate` and the run JSON show); case1 as shipped has none."""
    assert scenes.load(case1_file).warnings == []
    low = scenes.load(case1_file).tool_min
    path = edited(case1_file, tmp_path, _move(S, (7.0, float(low[1]) - 0.8, 4.0)))  # under the pool's floor
    scene = scenes.load(path)
    np.testing.assert_allclose(scene.suction.start, [7.0, float(low[1]) - 0.8, 4.0], atol=1e-6)
    assert len(scene.warnings) == 1
    assert scene.warnings[0].startswith(f"{path}: </Cavity/Suction> xformOp (world translation): the nozzle's start")
    assert "lies outside the tool box" in scene.warnings[0]


def test_unsigned_distances_match_a_point_by_point_reference(case1_scene):
    """The distance to the nearest triangle of case1's solid (472 triangles), for points near its surface, inside
    it and far outside the domain (where most triangles are skipped as too far to be the nearest), against the
    closest point on each triangle found one at a time."""
    from tests._reference import point_triangle_distance

    v, t = case1_scene.tissue_vertices, case1_scene.tissue_triangles
    rng = np.random.default_rng(7)
    near = v[rng.integers(len(v), size=40)] + rng.normal(0.0, 0.05, (40, 3))
    inside = rng.uniform([0.5, 0.1, 0.5], [9.5, 0.9, 7.7], (20, 3))
    far = rng.uniform(-30.0, 30.0, (20, 3)) + np.sign(rng.uniform(-1, 1, (20, 3))) * 25.0
    points = np.vstack([near, inside, far])
    reference = [min(point_triangle_distance(p, *v[tri]) for tri in t) for p in points]
    np.testing.assert_allclose(unsigned_distances(v, t, points), reference, rtol=0, atol=1e-9)
    one_by_one = [unsigned_distances(v, t, p[None])[0] for p in points]  # a block of one skips the most
    np.testing.assert_allclose(one_by_one, reference, rtol=0, atol=1e-9)


def test_a_jet_whose_new_blood_would_start_past_the_middle_of_a_wall_is_refused(case1_file, tmp_path):
    """case1's bleed sits on the floor (1 cm thick). Turned straight down at 150 cm/s, with 2 particles a step (a
    row every 1.5 steps, so every other row starts half a step, 0.75 cm, down the jet), new blood would start 0.25
    cm above the floor's bottom, past its middle, and the walls would push it out through the bottom: refused,
    naming the jet's attributes, each a fix. With one row every 3 steps (every row starts at the bleed) it loads."""

    def down(rate):
        def edit(stage):
            prim = stage.GetPrimAtPath(E)
            prim.GetAttribute("hemosuction:emitter:direction").Set(Gf.Vec3f(0.0, -1.0, 0.0))
            prim.GetAttribute("hemosuction:emitter:speed").Set(150.0)
            prim.GetAttribute("hemosuction:emitter:rate").Set(rate)
            prim.GetAttribute("hemosuction:emitter:width").Set(0.01)  # the row's spread: the next test
        return edit

    with pytest.raises(scenes.SceneError) as info:
        scenes.load(edited(case1_file, tmp_path, down(2.0)))
    message = str(info.value)
    assert ("</Cavity/Emitter> its jet (xformOp, hemosuction:emitter:direction, :speed, :width, :rate): new blood "
            "from the bleed point (0.7, 1, 1) cm") in message
    assert "would start at (0.695, 0.25, 1) cm, past the middle of a wall (0.25 cm from its far side)" in message
    assert "and leave through the far side of the wall </Cavity/Tissue> (tissue): move the bleed point" in message
    assert "turn the jet (hemosuction:emitter:direction) or slow it (hemosuction:emitter:speed)" in message
    assert scenes.load(edited(case1_file, tmp_path, down(1.0), name="slow.usda")).emitter.rate == 1.0


def test_a_bleed_rate_so_small_that_its_period_overflows_loads(case1_file, tmp_path):
    """A rate of 5e-324 particles a step (3 / rate overflows to infinity) crashed the jet check with "cannot convert
    float NaN to integer" (a fuzzer's find); its only row is its first, at the bleed."""
    path = edited(case1_file, tmp_path, _set(E, "hemosuction:emitter:rate", Sdf.ValueTypeNames.Double, 5e-324))
    assert scenes.load(path).emitter.rate == 5e-324


def _one_warning(path, *phrases) -> str:
    """The one load warning of the stage at ``path`` that holds every phrase (a test fails on none or several)."""
    [warning] = [w for w in scenes.load(path).warnings if all(p in w for p in phrases)]
    return warning


def test_what_a_new_users_stage_leaves_out_or_gets_wrong_is_warned_of(case1_file, tmp_path):
    """Five slips of a new user's hand-written stage that loaded without a word (a trial's finds): each is named
    at load, with the prim and attribute; case1 as shipped has none of them."""
    assert scenes.load(case1_file).warnings == []
    # no upAxis: a Z-up cavity read Y up lies on its side
    path = edited(case1_file, tmp_path, lambda stage: stage.GetRootLayer().pseudoRoot.ClearInfo("upAxis"), "up.usda")
    assert _one_warning(path, "upAxis").startswith(f"{path}: upAxis is not authored, so the stage is read Y up")
    # a wall whose role was left out: no wall at all
    def no_role(stage):
        _drop_solid(stage)  # (the solid would hold the obstacle still)
        stage.GetPrimAtPath("/Cavity/Obstacle").RemoveProperty("hemosuction:role")

    path = edited(case1_file, tmp_path, no_role, "role.usda")
    assert _one_warning(path, "without hemosuction:role") == (
        f"{path}: </Cavity/Obstacle>: a UsdGeom.Mesh without hemosuction:role, so it takes no part: it is no wall and "
        'the blood passes through it (give it role "tissue" or "obstacle" to make it collide)')
    # ... and where that leaves the bleed with no tissue under it, the refusal says so too (it named only the bleed)
    def no_floor(stage):
        _drop_solid(stage)
        stage.GetPrimAtPath("/Cavity/Tissue").RemoveProperty("hemosuction:role")
        stage.GetPrimAtPath("/Cavity/Obstacle").GetAttribute("hemosuction:role").Set("tissue")

    with pytest.raises(scenes.SceneError, match=r"; note: </Cavity/Tissue>: a UsdGeom.Mesh without "
                       r"hemosuction:role, so it takes no part"):
        scenes.load(edited(case1_file, tmp_path, no_floor, "floor.usda"))
    # the nozzle's start under tissue that rises above the tool box's top (the rim plateau, 3 cm, over a 2 cm box)
    def low_box(stage):
        stage.GetPrimAtPath(S).GetAttribute("hemosuction:toolMax").Set(Gf.Vec3f(9.5, 2.5, 7.7))
        _move(S, (0.3, 1.0, 0.3))(stage)

    path = edited(case1_file, tmp_path, low_box, "start.usda")
    warning = _one_warning(path, "lies under tissue")
    assert warning.startswith(f"{path}: </Cavity/Suction> xformOp (world translation): the nozzle's start (0.3, 1, "
                              "0.3) cm lies under tissue that reaches above the tool box's top (y = 2.5 cm) there")
    assert "holds the tip inside that tissue" in warning
    assert not [w for w in scenes.load(edited(case1_file, tmp_path, lambda stage: stage.GetPrimAtPath(S).GetAttribute(
        "hemosuction:toolMax").Set(Gf.Vec3f(9.5, 2.5, 7.7)), "box.usda")).warnings if "lies under tissue" in w]
    # the start inside the rim plateau, below its top: the tip starts on the tissue's top, where no blood pools
    path = edited(case1_file, tmp_path, _move(S, (0.3, 2.0, 0.3)), "rim.usda")
    warning = _one_warning(path, "the nozzle's start")
    assert warning.startswith(f"{path}: </Cavity/Suction> xformOp (world translation): the nozzle's start (0.3, 2, "
                              "0.3) cm lies over tissue as high as its rim (y = 3 cm), 1 cm under its top, in ")
    assert warning.endswith("starts on the tissue's top; move the start over the cavity's floor")
    # a removal height below the rim: blood still in the cavity leaves as removed
    path = edited(case1_file, tmp_path, lambda stage: stage.GetPrimAtPath(S).GetAttribute(
        "hemosuction:suction:yGoal").Set(2.5), "goal.usda")
    assert "the removal height y = 2.5 cm lies below the tissue's rim (y = 3 cm)" in _one_warning(path, "yGoal")
    # a jet thrown above the removal height, and a row packed 0.005 cm apart (a width meant in cm, in mm)
    def up(stage):
        prim = stage.GetPrimAtPath(E)
        prim.GetAttribute("hemosuction:emitter:direction").Set(Gf.Vec3f(0.0, 1.0, 0.0))
        prim.GetAttribute("hemosuction:emitter:speed").Set(200.0)
        prim.GetAttribute("hemosuction:emitter:width").Set(0.01)

    path = edited(case1_file, tmp_path, up, "jet.usda")
    assert ("the jet (200 cm/s, +1.00 of it upward) throws its blood up to y = 21.39 cm, above the removal height "
            "y_goal = 9 cm") in _one_warning(path, "throws its blood")
    assert _one_warning(path, "hemosuction:emitter:width").endswith(
        "0.01 cm across its 3 particles (0.005 cm apart, the blood's own spacing is 0.76 cm): the row starts packed "
        "and the solver flings it apart; the width is in the stage's units (metersPerUnit 0.01, so 0.01 is 0.01 cm; "
        "the default, 1 cm, is 1 here)")


def test_a_jet_refusal_names_the_obstacle_it_would_pass_through(case1_file, tmp_path):
    """case1's obstacle is a ridge 2.4 cm thick (2.9 < z < 5.3). A bleed 0.2 cm before its face jetting into it at
    300 cm/s, a row every half step: every other row would start 1.5 cm down the jet, past the ridge's middle. The
    refusal names the obstacle's prim, not the tissue's."""

    def into_the_ridge(stage):
        prim = stage.GetPrimAtPath(E)
        UsdGeom.Xformable(prim).GetOrderedXformOps()[0].Set(Gf.Vec3d(3.0, 1.5, 2.7))
        prim.GetAttribute("hemosuction:emitter:direction").Set(Gf.Vec3f(0.0, 0.0, 1.0))
        prim.GetAttribute("hemosuction:emitter:speed").Set(300.0)
        prim.GetAttribute("hemosuction:emitter:rate").Set(2.0)
        prim.GetAttribute("hemosuction:emitter:width").Set(0.01)

    with pytest.raises(scenes.SceneError, match=r"would start at \(3\.005, 1\.5, 4\.2\) cm, past the middle of a wall "
                                                r"\(1\.1 cm from its far side\), and leave through the far side of the "
                                                r"wall </Cavity/Obstacle> \(obstacle\)"):
        scenes.load(edited(case1_file, tmp_path, into_the_ridge))


def _jet(edit_position, direction, speed):
    """An edit of case1's emitter: moved, turned, at ``speed`` cm/s, 2 particles a step (a row every 1.5 steps, so
    every other row starts half a step down the jet), a row 0.01 cm across."""

    def edit(stage):
        prim = stage.GetPrimAtPath(E)
        UsdGeom.Xformable(prim).GetOrderedXformOps()[0].Set(Gf.Vec3d(*edit_position))
        prim.GetAttribute("hemosuction:emitter:direction").Set(Gf.Vec3f(*direction))
        prim.GetAttribute("hemosuction:emitter:speed").Set(speed)
        prim.GetAttribute("hemosuction:emitter:rate").Set(2.0)
        prim.GetAttribute("hemosuction:emitter:width").Set(0.01)
    return edit


def test_a_jet_behind_the_obstacle_is_refused_and_one_that_clips_its_edge_loads(case1_file, tmp_path):
    """case1's ridge (2.9 < z < 5.3, top at y = 3). From 0.2 cm before its face at 600 cm/s straight into it, every
    other row would start 3 cm down the jet, at z = 5.7: behind the ridge, in the pool on its other side, with no
    way round it near the jet. Refused, naming the ridge. From 0.1 cm before the face and 0.25 cm below its top,
    jetting up and over at 45° at 300 cm/s, the way cuts through the ridge's top edge and every other row starts
    0.8 cm above the ridge: in the same fluid as the bleed, around the edge. It loads (the check once refused it
    as beyond a wall)."""
    with pytest.raises(scenes.SceneError, match=r"would start at \(3\.005, 1\.5, 5\.7\) cm, behind the wall "
                                                r"</Cavity/Obstacle> \(obstacle\) that its way from the bleed crosses, "
                                                r"where no fluid near the way joins it to the bleed's side: move"):
        scenes.load(edited(case1_file, tmp_path, _jet((3.0, 1.5, 2.7), (0.0, 0.0, 1.0), 600.0)))
    over = scenes.load(edited(case1_file, tmp_path, _jet((3.0, 2.75, 2.8), (0.0, 1.0, 1.0), 300.0), name="over.usda"))
    assert over.emitter.speed == 300.0
    # the way does cut through the ridge: the row due half a step in starts 0.75 cm down the jet, and a point of its
    # way lies inside the solid
    way = np.array([3.0, 2.75, 2.8]) + np.linspace(0.0, 0.75, 76)[:, None] * np.array([0.0, 1.0, 1.0]) / np.sqrt(2)
    assert (scenes.signed_distance(over, way) < -0.05).any()


def test_fluid_joined_never_passes_through_a_wall_and_finds_the_way_round_one():
    """``geometry.fluid_joined`` on a floor and a wall 0.6 cm thin (1.4 < x < 2, up to y = 8), against what the
    geometry says: points on the wall's other side are joined only when the box reaches over the wall's top, points
    on the same side always, and no point behind the wall is ever joined through it, from 200 random origins
    and targets at three lattice spacings (at 0.3 cm every lattice step across the wall only grazes its faces, and so
    is not clear: the check allows for the distance's error)."""
    from hemosuction.scenes.geometry import fluid_joined
    from tests._helpers import thin_wall_scene
    scene = thin_wall_scene()

    def distance(x):
        return unsigned_distances(scene.tissue_vertices, scene.tissue_triangles, x)

    origin = [1.2, 4.0, 3.0]
    assert fluid_joined(distance, origin, [[2.3, 4.0, 3.0], [1.0, 4.0, 3.0], [0.5, 4.2, 2.5]]).tolist() == \
        [False, True, True]
    assert fluid_joined(distance, [1.2, 7.5, 3.0], [[2.3, 7.5, 3.0]], margin=0.8).tolist() == [True]  # over, y > 8
    assert fluid_joined(distance, [1.2, 7.5, 3.0], [[2.3, 7.5, 3.0]], margin=0.3).tolist() == [False]
    rng = np.random.default_rng(0)
    left = np.column_stack([rng.uniform(0.9, 1.35, 200), rng.uniform(2.0, 4.0, 200), rng.uniform(2.5, 3.5, 200)])
    right = np.column_stack([rng.uniform(2.05, 2.5, 200), rng.uniform(2.0, 4.0, 200), rng.uniform(2.5, 3.5, 200)])
    for spacing in (0.1, 0.15, 0.3):
        assert not fluid_joined(distance, left[:100], right[:100], spacing=spacing, margin=0.5).any()
        assert not fluid_joined(distance, right[100:], left[100:], spacing=spacing, margin=0.5).any()
    assert fluid_joined(distance, left[:100], left[100:], margin=0.3).all()


def test_a_row_spread_past_the_middle_of_a_wall_is_refused(case1_file, tmp_path):
    """A row's particles start across the jet (``hemosuction:emitter:width``, 1 cm by default). case1's bleed, 0.2 cm
    from the wall at x = 0.5, turned straight down (a vertical jet spreads its row along x): its first particle would
    start at x = 0.2, past the middle of that wall, and the walls would push it out of the far side. Refused, at
    every rate; with a row 0.2 cm wide it loads."""

    def down(width):
        def edit(stage):
            prim = stage.GetPrimAtPath(E)
            prim.GetAttribute("hemosuction:emitter:direction").Set(Gf.Vec3f(0.0, -1.0, 0.0))
            prim.GetAttribute("hemosuction:emitter:width").Set(width)
        return edit

    with pytest.raises(scenes.SceneError, match=r"would start at \(0\.2, 1, 1\) cm, past the middle of a wall "
                                                r"\(0\.2 cm from its far side\)"):
        scenes.load(edited(case1_file, tmp_path, down(1.0)))
    assert scenes.load(edited(case1_file, tmp_path, down(0.2), name="narrow.usda")).emitter.width == pytest.approx(0.2)


def test_a_stage_in_the_wrong_units_loads_with_a_warning_naming_metersPerUnit(case1_file, tmp_path):
    """case1's stage with only its metersPerUnit changed from cm to mm (a new user's slip): it still loads (the
    geometry is valid at any scale), 1 cm across, and the warning names metersPerUnit and the size; changed to m, it
    is refused on its bleed, and the refusal names metersPerUnit too."""
    path = edited(case1_file, tmp_path, lambda stage: UsdGeom.SetStageMetersPerUnit(stage, 0.001))
    scene = scenes.load(path)
    assert float(np.ptp(scene.tissue_vertices, axis=0).max()) == pytest.approx(1.0, rel=1e-4)
    [warning] = [w for w in scene.warnings if "metersPerUnit" in w and "the tissue is" in w]
    assert warning.startswith("metersPerUnit = 0.001: the tissue is 1 cm across (10 stage units), smaller than")
    assert "check the stage's units" in warning
    # In m, 10 m across: the bleed, scaled with it, lies inside the walls; the refusal says the units are the likely
    # cause.
    path = edited(case1_file, tmp_path, lambda stage: UsdGeom.SetStageMetersPerUnit(stage, 1.0), name="m.usda")
    with pytest.raises(scenes.SceneError, match="inside the walls") as info:
        scenes.load(path)
    assert "; note: metersPerUnit = 1: the tissue is 1e+03 cm across (10 stage units), larger than" in str(info.value)


def test_a_stage_in_mm_declared_in_cm_is_warned_about(tmp_path):
    """A bowl modelled in mm and declared in cm (139 cm across) loaded without a word: the general bound was 250 cm.
    It is 60 cm (no body cavity is larger), so it loads with the warning naming metersPerUnit; in mm it has none."""
    from hemosuction.scenes import procedural

    path = procedural.write_cavity("bowl", 3, tmp_path / "mm.usda", meters_per_unit=0.001)
    assert not [w for w in scenes.load(path).warnings if "metersPerUnit" in w]
    wrong = tmp_path / "cm.usda"
    wrong.write_text(path.read_text().replace("metersPerUnit = 0.001", "metersPerUnit = 0.01"))
    [warning] = [w for w in scenes.load(wrong).warnings if "metersPerUnit" in w and "the tissue is" in w]
    assert warning.startswith("metersPerUnit = 0.01: the tissue is 139 cm across (139 stage units), larger than any "
                              "cavity this simulates (2.5–60 cm")
    # In m with no metersPerUnit at all: read as cm, 0.14 cm across; the warning says it was not authored.
    path = procedural.write_cavity("bowl", 3, tmp_path / "m.usda", meters_per_unit=1.0)
    unstated = tmp_path / "unstated.usda"
    unstated.write_text("\n".join(line for line in path.read_text().splitlines() if "metersPerUnit" not in line))
    [warning] = [w for w in scenes.load(unstated).warnings if "metersPerUnit" in w and "the tissue is" in w]
    assert warning.startswith("metersPerUnit is not authored (read as cm, 0.01): the tissue is 0.139 cm across")


def test_a_stage_too_large_to_simulate_is_refused_naming_metersperunit(tmp_path):
    """A generated bowl modelled in mm and declared in m (111.6 m across) passed validation with a warning, and then
    ``run`` tried to allocate 35 GB for the tool's floor grid (a traceback). It is refused at load, naming
    metersPerUnit and the size; the same stage with its true units loads."""
    from hemosuction.scenes import procedural

    path = procedural.write_cavity("bowl", 7, tmp_path / "mm.usda", meters_per_unit=0.001, up_axis="Z")
    assert scenes.load(path).tissue_vertices.size
    wrong = tmp_path / "m.usda"
    wrong.write_text(path.read_text().replace("metersPerUnit = 0.001", "metersPerUnit = 1"))
    with pytest.raises(scenes.SceneError, match=r"m.usda: </> metersPerUnit: the tissue is 1.1\d*e\+04 cm across "
                       r"\(111.\d stage units at metersPerUnit = 1\), more than the 1000 cm any scene may span"):
        scenes.load(wrong)


def test_an_authored_box_too_large_to_simulate_is_refused_naming_its_corner(case1_file, tmp_path):
    """case1 with its domain's top corner or its tool box's written in mm (6000 cm along x): refused at load, the
    message naming the corner the stage gave, before anything is sized on the box."""
    def far(prim, name):
        return lambda stage: stage.GetPrimAtPath(prim).GetAttribute(name).Set(Gf.Vec3f(6000, 9, 7.7))

    for prim, name, what in (("/Cavity", "hemosuction:domainMax", "domain"),
                             ("/Cavity/Suction", "hemosuction:toolMax", "tool box")):
        path = edited(case1_file, tmp_path, far(prim, name), name=f"{what[0]}.usda")
        with pytest.raises(scenes.SceneError, match=rf"<{prim}> {name}: the {what} spans \d+ cm along x .* more "
                           "than the 1000 cm any scene may span"):
            scenes.load(path)


def test_a_landmark_over_tissue_as_high_as_its_rim_loads_with_a_warning(case1_file, tmp_path):
    """A flow end moved onto case1's rim plateau (tissue up to y = 3 at x, z = 0.3 cm), where no blood pools, is
    named; in the pool (case1's own) it is not."""
    path = edited(case1_file, tmp_path, _move("/Cavity/Landmarks/FlowEnd1", (0.3, 1.0, 0.3)))
    warnings = scenes.load(path).warnings
    assert len(warnings) == 1
    assert warnings[0].startswith(f"{path}: </Cavity/Landmarks/FlowEnd1> xformOp (world translation)")
    assert "lies over tissue as high as its rim (y = 3 cm)" in warnings[0]


def _rename(path: str, name: str, new_name: str):
    """An edit that gives an authored attribute another name (a user's typo), keeping its type and value."""

    def edit(stage):
        prim = stage.GetPrimAtPath(path)
        old = prim.GetAttribute(name)
        value, type_name = old.Get(), old.GetTypeName()
        prim.RemoveProperty(name)
        prim.CreateAttribute(new_name, type_name, custom=True).Set(value)

    return edit


def test_a_misspelt_optional_attribute_is_named_with_the_one_meant(case1_file, tmp_path):
    """An optional attribute with a typo would silently take its default: it is named in a warning with the
    attribute meant (``scene validate`` and the run show it), and the default is what loads."""
    path = edited(case1_file, tmp_path, _rename(S, "hemosuction:suction:yGoal", "hemosuction:suction:ygoal"))
    scene = scenes.load(path)
    assert scene.warnings[0] == (f"{path}: <{S}> hemosuction:suction:ygoal: not read here, ignored (did you mean "
                                 "hemosuction:suction:yGoal?)")
    # and the default it took instead is said (the built-ins' 9 cm, whatever the cavity)
    assert scene.warnings[1:] == [f"{path}: <{S}> hemosuction:suction:yGoal: not authored, so the removal height is "
                                  "the default 9 cm (the built-ins', +6 cm from this tissue's rim at y = 3 cm): blood "
                                  "lifted above it counts as removed and the nozzle's box reaches up to it; author it "
                                  "(in stage units, along the up axis) for this cavity"]
    moved = edited(case1_file, tmp_path, _rename(E, "hemosuction:emitter:width", "hemosuction:toolMin"), "m.usda")
    assert any("hemosuction:toolMin: not read here, ignored (it belongs on the suction prim)" in w
               for w in scenes.load(moved).warnings)


def test_a_goal_speed_or_width_in_another_unit_than_the_stages_is_named(tmp_path):
    """A bowl in metres with yGoal, :speed or :width written as if in cm (a re-check's finds): the removal height
    600 cm above an 8 cm cavity and a jet of 500 cm/s (5 cm a step) loaded without a word; a 100 cm row was refused as a jet
    behind a wall, its first fix "move the bleed point". Each now names the attribute and the units."""
    from hemosuction.scenes import procedural

    path = procedural.write_cavity("bowl", 3, tmp_path / "m.usda", meters_per_unit=1.0, up_axis="Z")
    text = path.read_text()
    assert scenes.load(path).warnings == []

    def variant(name, old, new):
        assert old in text, old
        (tmp_path / name).write_text(text.replace(old, new))
        return tmp_path / name

    goal = re.search(r"float hemosuction:suction:yGoal = [^\n]+", text).group(0)
    high = variant("goal.usda", goal, "float hemosuction:suction:yGoal = 6")
    high.write_text("\n".join(line for line in high.read_text().splitlines()  # boxes left to their defaults
                              if "domainMax" not in line and "toolMax" not in line))
    [warning] = [w for w in scenes.load(high).warnings if "yGoal" in w]
    assert "the removal height y = 600 cm lies" in warning and "is it in the stage's units (metersPerUnit 1, so 6 " \
        "is 600 cm)?" in warning
    speed = re.search(r"float hemosuction:emitter:speed = [^\n]+", text).group(0)
    fast = variant("speed.usda", speed, "float hemosuction:emitter:speed = 5")  # case1's value, in m
    [warning] = [w for w in scenes.load(fast).warnings if "speed" in w]
    assert "hemosuction:emitter:speed: 500 cm/s carries new blood 5 cm a step (0.01 s), more than 0.25 of the " \
        "cavity" in warning
    assert "(metersPerUnit 1, so 5 is 500 cm/s)?" in warning
    fine = variant("fine.usda", speed, "float hemosuction:emitter:speed = 0.5")  # 50 cm/s: no warning
    assert not [w for w in scenes.load(fine).warnings if "speed" in w]
    width = re.search(r"float hemosuction:emitter:width = [^\n]+", text)
    wide = variant("width.usda", width.group(0), "float hemosuction:emitter:width = 1") if width else variant(
        "width.usda", speed, speed + "\n        custom float hemosuction:emitter:width = 1")
    with pytest.raises(scenes.SceneError, match=r"hemosuction:emitter:width: a row of new blood 100 cm across, wider "
                       r"than the tissue \(.* cm across\): the width is in the stage's units \(metersPerUnit 1, so 1 "
                       r"is 100 cm; the default, 1 cm, is 0.01 here\)"):
        scenes.load(wide)


def test_a_misspelt_schema_key_and_a_truncated_file_are_told_in_plain_words(case1_file, tmp_path):
    """The schema key misspelt got only "missing from the root layer"; a file cut short named the parser's C++
    class (pxrInternal_v0_26_11__pxrReserved__::Sdf_TextFileFormatParser::TupleValueClose)."""
    text = Path(case1_file).read_text()
    assert '"hemosuction:schemaVersion"' in text
    (tmp_path / "key.usda").write_text(text.replace('"hemosuction:schemaVersion"', '"hemosuciton:schemaVersion"'))
    with pytest.raises(scenes.SceneError, match=r'missing from the root layer .*; the layer has '
                       r'"hemosuciton:schemaVersion": misspelt\?'):
        scenes.load(tmp_path / "key.usda")
    cut = text[:text.index("point3f[] points = [") + len("point3f[] points = [(0, 0")]
    (tmp_path / "cut.usda").write_text(cut)
    with pytest.raises(scenes.SceneError) as info:
        scenes.load(tmp_path / "cut.usda")
    assert "pxrInternal" not in str(info.value) and "parse error: expected " in str(info.value)
    assert "at the end of the file (is it cut short?)" in str(info.value)


def test_a_misspelt_namespace_is_named_like_a_misspelt_name(case1_file, tmp_path):
    """``hemosuciton:emitter:speed`` (the namespace misspelt) was not named: the required speed was "missing" with no
    hint, and an optional attribute so spelt was dropped without a word. Both are named now, as a misspelt name
    (``:rat``) was; an empty file is said to be empty."""
    path = edited(case1_file, tmp_path, _rename(E, "hemosuction:emitter:speed", "hemosuciton:emitter:speed"))
    with pytest.raises(scenes.SceneError, match=r"hemosuction:emitter:speed: missing \(required, of type float\); "
                       r"the prim has hemosuciton:emitter:speed: misspelt\?"):
        scenes.load(path)
    path = edited(case1_file, tmp_path, _rename(S, "hemosuction:suction:strength", "Hemosuction:suction:strength"),
                  "opt.usda")
    assert (f"{path}: <{S}> Hemosuction:suction:strength: not read here, ignored (did you mean "
            "hemosuction:suction:strength?)") in scenes.load(path).warnings
    (tmp_path / "empty.usda").write_text("")
    with pytest.raises(scenes.SceneError, match="the file is empty"):
        scenes.load(tmp_path / "empty.usda")


@pytest.mark.parametrize("default", [None, "/Looks"])
def test_a_domain_box_on_a_prim_not_the_default_is_named(case1_file, tmp_path, default):
    """The domain box is read from the default prim: a stage that names none, or names another prim, had its box
    dropped without a word (the default domain loaded). Now each of its corners is named in a warning."""

    def edit(stage):
        if default is None:
            stage.ClearDefaultPrim()
        else:
            stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, default).GetPrim())

    path = edited(case1_file, tmp_path, edit)
    scene = scenes.load(path)
    where = "which is </Looks>" if default else "and the stage names none"
    assert scene.warnings == [f"{path}: </Cavity> hemosuction:{c}: not read here, ignored (the domain box is read "
                              f"from the stage's default prim, {where}; set defaultPrim = \"Cavity\" in the layer's "
                              "metadata or move the box there)" for c in ("domainMax", "domainMin")]


def test_what_the_loader_reads_otherwise_than_a_viewer_shows_is_named(case1_file, tmp_path):
    """A subdivision scheme (a viewer rounds the mesh; the walls take its cage), an animated transform (read at
    its earliest sample) and a composed layer in other units (USD does not convert it) each get a warning."""
    (tmp_path / "mm.usda").write_text('#usda 1.0\n(\n    metersPerUnit = 0.001\n)\n')

    def edit(stage):
        UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Tissue")).GetSubdivisionSchemeAttr().Set("catmullClark")
        op = UsdGeom.Xformable(stage.GetPrimAtPath(E)).GetOrderedXformOps()[0]
        op.Set(Gf.Vec3d(0.7, 1, 1), 1.0)
        op.Set(Gf.Vec3d(2.0, 1, 1), 24.0)
        stage.GetRootLayer().subLayerPaths.append("mm.usda")

    path = edited(case1_file, tmp_path, edit)
    warnings = scenes.load(path).warnings
    assert f'{path}: </Cavity/Tissue> subdivisionScheme = "catmullClark": not applied' in "\n".join(warnings)
    assert any(w.startswith(f"{path}: <{E}> xformOp:translate is animated (2 time samples, 1 … 24)") and
               w.endswith("read at its earliest time sample (1 here)") for w in warnings), warnings
    assert any(f"the layer {tmp_path / 'mm.usda'} has metersPerUnit = 0.001, the stage 0.01; USD does not convert"
               in w for w in warnings), warnings


def test_faces_in_hole_indices_are_left_out_as_usd_leaves_them(case1_file, tmp_path):
    """A face listed in ``holeIndices`` is not part of the surface in USD: an extra copy of a face marked so leaves
    the obstacle as it was (it was refused as not watertight, 3 faces on an edge), and marking one of its own faces
    a hole opens it (it loaded closed)."""

    def edit(stage, extra: bool):
        _drop_solid(stage)
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Obstacle"))
        counts = list(mesh.GetFaceVertexCountsAttr().Get())
        indices = list(mesh.GetFaceVertexIndicesAttr().Get())
        if extra:
            mesh.GetFaceVertexCountsAttr().Set(counts + [counts[0]])
            mesh.GetFaceVertexIndicesAttr().Set(indices + indices[: counts[0]][::-1])
            mesh.GetHoleIndicesAttr().Set([len(counts)])
        else:
            mesh.GetHoleIndicesAttr().Set([0])

    plain = scenes.load(edited(case1_file, tmp_path, _drop_solid, "plain.usda"))
    extra = scenes.load(edited(case1_file, tmp_path, lambda st: edit(st, True), "extra.usda"))
    assert extra.solid_hash == plain.solid_hash
    with pytest.raises(scenes.SceneError, match="</Cavity/Obstacle> faceVertexIndices: not watertight"):
        scenes.load(edited(case1_file, tmp_path, lambda st: edit(st, False), "open.usda"))


def test_a_refusal_of_an_animated_stage_says_which_pose_was_read(case1_file, tmp_path):
    """The tissue's transform animated, its earliest sample 20 cm up (a rest pose before startTimeCode): the
    refusal of the empty domain adds that the stage was read at that sample."""

    def edit(stage):
        _drop_solid(stage)
        stage.GetPrimAtPath("/Cavity").RemoveProperty("hemosuction:domainMin")
        stage.GetPrimAtPath("/Cavity").RemoveProperty("hemosuction:domainMax")
        op = UsdGeom.Xformable(stage.GetPrimAtPath("/Cavity/Tissue")).AddTranslateOp()
        op.Set(Gf.Vec3d(0, 20, 0), 0.0)
        op.Set(Gf.Vec3d(0, 0, 0), 1.0)

    with pytest.raises(scenes.SceneError, match=re.escape(
            "; note: </Cavity/Tissue> xformOp:translate is animated (2 time samples, 0 … 1): a scene is one still "
            "pose, so every value is read at its earliest time sample (0 here)")):
        scenes.load(edited(case1_file, tmp_path, edit))


def test_an_empty_derived_domain_names_what_it_came_from(case1_file, tmp_path):
    """With no domain authored, a y_goal below the tissue leaves the derived domain empty: the refusal names
    y_goal and where each bound came from (it named hemosuction:domainMin, which nobody wrote)."""

    def edit(stage):
        stage.GetPrimAtPath("/Cavity").RemoveProperty("hemosuction:domainMin")
        stage.GetPrimAtPath("/Cavity").RemoveProperty("hemosuction:domainMax")
        stage.GetPrimAtPath(S).GetAttribute(SU + "yGoal").Set(-5.0)

    with pytest.raises(scenes.SceneError, match=re.escape(
            f"<{S}> hemosuction:suction:yGoal: domain is empty: along y its bottom 0 cm (the tissue's lowest point) "
            "is not below its top -4 cm (y_goal -5 cm + 1 cm)")):
        scenes.load(edited(case1_file, tmp_path, edit))


def test_a_misspelt_required_attribute_is_refused_naming_the_typo(case1_file, tmp_path):
    path = edited(case1_file, tmp_path, _rename(E, "hemosuction:emitter:rate", "hemosuction:emitter:rat"))
    with pytest.raises(scenes.SceneError, match=r"hemosuction:emitter:rate: missing \(required, of type float\); the "
                                                r"prim has hemosuction:emitter:rat: misspelt\?"):
        scenes.load(path)


def test_loading_a_built_in_name_as_a_file_points_to_load_builtin(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no file named case1 here
    with pytest.raises(scenes.SceneError, match=r"case1: no such file \(case1 is a built-in scene: "
                                                r"scenes.load_builtin\('case1'\)"):
        scenes.load("case1")
    assert scenes.resolve("case1").name == "case1"


def test_a_misspelt_role_is_named(case1_file, tmp_path):
    """A prim whose hemosuction:role is misspelt takes no part: the scene says which prim and what it has."""
    path = edited(case1_file, tmp_path, _rename("/Cavity/Landmarks/FlowEnd1", "hemosuction:role", "hemosuction:Role"))
    scene = scenes.load(path)
    assert scene.name == "edited"
    assert any("</Cavity/Landmarks/FlowEnd1> hemosuction:Role = 'flowEnd': not hemosuction:role, so the prim takes "
               "no part (misspelt?)" in w for w in scene.warnings), scene.warnings
    path = edited(case1_file, tmp_path, _rename(E, "hemosuction:role", "hemosuction:rol"), "e.usda")
    with pytest.raises(scenes.SceneError, match=r"no Xform has role \"emitter\" .*misspelt\? </Cavity/Emitter> "
                                                r"hemosuction:rol = 'emitter'"):
        scenes.load(path)


CTRL_C_DURING_THE_USD_IMPORT = '''
import importlib.abc, os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal starts it (a pytest-xdist worker ignores it)
class CtrlC(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "pxr.Ar":  # imported by USD's C++ loader (Sdf needs it), inside its own error handling
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
sys.meta_path.insert(0, CtrlC())
from hemosuction import scenes
try:
    scenes.load_builtin("case1")
    print("not interrupted")
except KeyboardInterrupt:
    print("interrupted")
print("then loads", scenes.load_builtin("case1").name)
'''


def test_a_ctrl_c_during_the_usd_import_interrupts_and_leaves_usd_whole():
    """Ctrl-C while pxr is being imported (the first second of a command) is a KeyboardInterrupt after the import,
    not dropped by USD's module loader with a half-made module (the next load then failed)."""
    proc = subprocess.run([sys.executable, "-c", CTRL_C_DURING_THE_USD_IMPORT], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split("\n")[-3:-1] == ["interrupted", "then loads case1"], proc.stdout
    assert "Error loading lib" not in proc.stderr and "converter" not in proc.stderr


@pytest.mark.parametrize("settings,field", [({"max_particles": 240.7}, "max_particles"),
                                            ({"count_across": 2.5}, "count_across"),
                                            ({"max_particles": float("inf")}, "max_particles")])
def test_an_emitter_count_that_is_not_whole_is_refused(settings, field):
    """A bleed's counts are whole numbers: 240.7 particles or 2.5 across were cut to ints without a word."""
    with pytest.raises(ValueError, match=rf"EmitterSpec.{field} = .* is out of range \(a whole number >= 1\)"):
        scenes.EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), **settings)
    for bad in ({"rate": "1"}, {"rate": True}, {"start_step": "a"}):  # a bare TypeError, or True taken as 1
        with pytest.raises(ValueError, match=rf"EmitterSpec.{next(iter(bad))} = .* must be a number"):
            scenes.EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), **bad)
    with pytest.raises(ValueError, match=r"EmitterSpec.start_step = nan is out of range"):
        scenes.EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), start_step=float("nan"))
    e = scenes.EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), max_particles=np.int64(240),
                           count_across=3.0)
    assert (e.max_particles, e.count_across) == (240, 3) and type(e.count_across) is int
