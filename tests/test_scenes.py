"""Scene layer: USD schema v1 loading, unit and axis conversion, validation, the built-ins, the scene CLI."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt
from scipy.spatial import cKDTree

from hemosuction import scenes
from hemosuction.scenes import author, builtin
from hemosuction.scenes.load import INSIDE_TOLERANCE, _edge_problem, signed_volume, triangulate, unsigned_distances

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


def assert_scenes_close(a: scenes.Scene, b: scenes.Scene, tol: float = 1e-5, *, same_triangles=False) -> None:
    """Every field of two scenes agrees within tol (relative to the 10 cm scene size); see assert_meshes_close."""
    assert_meshes_close(
        a.tissue_vertices, a.tissue_triangles, b.tissue_vertices, b.tissue_triangles, tol, same_triangles=same_triangles
    )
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
    """Case 1 written to a fresh cm, Y-up stage."""
    return scenes.author_builtin("case1", tmp_path_factory.mktemp("base") / "case1.usda")


@pytest.fixture(scope="module")
def case1_scene():
    """Case 1 built in code."""
    return scenes.builtin_scene("case1")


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
    """A built-in authored in code, saved and loaded back equals the scene built in code."""
    path = scenes.author_builtin(name, tmp_path / f"{name}.usda")
    loaded = scenes.load(path)
    assert loaded.name == name and loaded.source == str(path)
    assert_scenes_close(loaded, scenes.builtin_scene(name), tol=1e-6, same_triangles=True)


@pytest.mark.parametrize("name", scenes.builtin_names())
def test_shipped_builtins_match_their_authoring(name):
    """The committed .usda files are what the author code produces now (regenerate them if this fails)."""
    assert_scenes_close(scenes.load_builtin(name), scenes.builtin_scene(name), tol=1e-6, same_triangles=True)
    assert scenes.resolve(name).name == name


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
    from hemosuction.scenes.load import ROTATION_Z_UP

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


def test_polygons_of_any_size_are_triangulated(case1_file, tmp_path):
    """An obstacle built of hexagons and quads loads; its bounds and inside are right."""
    angles = np.arange(6) * math.pi / 3
    ring = np.stack([5.0 + 0.8 * np.cos(angles), np.zeros(6), 4.1 + 0.8 * np.sin(angles)], axis=1)
    points = np.concatenate([ring + [0, 1.0, 0], ring + [0, 2.5, 0]])
    # Bottom hexagon faces down (clockwise seen from above), top faces up, six quad sides.
    faces = [[0, 5, 4, 3, 2, 1], [6, 7, 8, 9, 10, 11]] + [[k, (k + 1) % 6, (k + 1) % 6 + 6, k + 6] for k in range(6)]

    def edit(stage):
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
    assert _edge_problem(scene.tissue_triangles) is None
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
    "role of type token": (_set(E, "hemosuction:role", Sdf.ValueTypeNames.Token, "emitter"), E, "hemosuction:role"),
    "unknown role": (_set(E, "hemosuction:role", STR, "bleed"), E, "hemosuction:role"),
    "tissue role on an Xform": (_set(S, "hemosuction:role", STR, "tissue"), S, "hemosuction:role"),
    "cubic path": (_cubic_path, PATH1, "type"),
}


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
