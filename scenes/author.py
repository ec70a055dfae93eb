"""Author the built-in cavities (DESIGN §3b) in code and write scene stages (schema v1, see ``scenes.usd``).

The cavity, in cm, Y up: a block [0, 10] × [0, 3] × [0, 8.2] minus a cavity over the fluid region
x ∈ [0.5, 9.5], z ∈ [0.5, 7.7] from the floor top y = 1 upward. The cavity is the convex hull of four
sphere octants of radius r = 0.5 at its bottom corners and of its box above y = 1 + r, so every floor–wall
edge gets a concave quarter-circle fillet of radius 0.5 (``segments_per_quarter`` facets, 8 by default);
the vertical wall–wall corners stay sharp above the fillet, and the bottom corners blend the two fillets.
The walls are therefore 0.5 thick and rise to y = 3. An obstacle block x ∈ [0.5, 6.5], z ∈ [2.9, 5.3],
y ∈ [1, 3] (a separate "obstacle" mesh, six quads, sunk into wall and floor: see ``cavity_obstacle``)
stands against the x = 0.5 wall, so the blood runs in a U-shaped channel. Booleans and hulls are
manifold3d's (float64); points are rounded to float32 (as a stage stores them) so that a scene built here
equals the same scene loaded back.

Built-ins (``BUILTIN_NAMES``): ``case1`` (bleed at (0.7, 1, 1), jet +x), ``case2`` (bleed at (9.3, 1, 4),
jet −x) and ``cavity`` (the heatmap's cavity: case 1's bleed as a placeholder, replaced per run by
``scenes.wall_emitters``; no landmarks). Every one: jet speed 5 cm/s, 1 particle/step, at most 500
particles, 1 cm wide (3 particles 0.5 apart); K = 100, σ = (√0.5, √0.5), y_goal = 9, tool height 5; domain
[0, 10] × [0, 10] × [0, 8.2]; the nozzle tip stays in x ∈ [0, 9.5], y ∈ [1, 9], z ∈ [0, 7.7] (the authors'
bounds, stored as ``hemosuction:toolMin/toolMax``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .build import build_scene
from .geometry import closed_solid, union_solids
from .scene import EmitterSpec, Landmarks, MeshPart, Scene, SceneDescription, SuctionSpec
from .usd import ROLE_ATTR, ROTATION_Z_UP, SCHEMA_KEY, SCHEMA_VERSION, import_pxr

# The cavity [cm] (DESIGN §3b).
FLOOR_TOP = 1.0
"""Height of the tissue floor's top [cm]."""
WALL_TOP = 3.0
"""Height of the walls' and the obstacle's top [cm]."""
FLUID_X = (0.5, 9.5)
"""x range of the fluid region between the walls [cm]."""
FLUID_Z = (0.5, 7.7)
"""z range of the fluid region between the walls [cm]."""
WALL_THICKNESS = 0.5
"""Thickness of the walls [cm]."""
FILLET_RADIUS = 0.5
"""Radius of the floor–wall fillets [cm]."""
OBSTACLE_X = (0.5, 6.5)
"""x range of the obstacle block, joined to the x = 0.5 wall [cm]."""
OBSTACLE_Z = (2.9, 5.3)
"""z range of the obstacle block [cm]."""
DOMAIN_MIN = (0.0, 0.0, 0.0)
"""Lower corner of the built-ins' simulation box [cm]."""
DOMAIN_MAX = (10.0, 10.0, 8.2)
"""Upper corner of the built-ins' simulation box [cm]."""
TOOL_MIN = (0.0, 1.0, 0.0)
"""Lower corner of the box the built-ins' nozzle tip stays in [cm] (the authors' bounds)."""
TOOL_MAX = (9.5, 9.0, 7.7)
"""Upper corner of the box the built-ins' nozzle tip stays in [cm]; its y is y_goal."""

BUILTIN_NAMES = ("case1", "case2", "cavity")
"""Names of the built-in scenes, in the order ``hemosuction scene list`` shows them."""

_DESCRIPTIONS = {
    "case1": "U-channel cavity, bleed at (0.7, 1, 1) jetting +x along the low-z channel (paper case 1)",
    "case2": "U-channel cavity, bleed at (9.3, 1, 4) jetting -x onto the obstacle's end, splitting (paper case 2)",
    "cavity": "the U-channel cavity for the wall-emitter heatmap (case 1's bleed as a placeholder, no landmarks)",
}


def builtin_description_text(name: str) -> str:
    """One line that says what a built-in scene is."""
    return _DESCRIPTIONS[name]


def _float32(points: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64).astype(np.float32).astype(np.float64)


def box_mesh(name: str, role: str, low, high) -> MeshPart:
    """An axis-aligned box as six outward quads [cm]."""
    (x0, y0, z0), (x1, y1, z1) = low, high
    vertices = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    )
    quads = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 4, 7, 3], [1, 2, 6, 5], [0, 1, 5, 4], [3, 7, 6, 2]]
    return MeshPart(
        prim_path=name,
        role=role,
        vertices=_float32(vertices),
        face_counts=np.full(6, 4),
        face_indices=np.array(quads).reshape(-1),
    )


def cavity_tissue(segments_per_quarter: int = 8) -> MeshPart:
    """The tissue: block minus the rounded-bottom cavity, as triangles [cm], prim path ``/Cavity/Tissue``."""
    import manifold3d

    r, floor = FILLET_RADIUS, FLOOR_TOP
    (x0, x1), (z0, z1) = FLUID_X, FLUID_Z
    top = WALL_TOP + 1.0  # the cavity pokes out of the block's top, so the cut is open there
    angles = np.linspace(0.0, math.pi / 2, segments_per_quarter + 1)
    theta, phi = np.meshgrid(angles, angles, indexing="ij")  # polar angle from straight down, azimuth
    points = []
    for cx, sx in ((x0 + r, -1.0), (x1 - r, 1.0)):
        for cz, sz in ((z0 + r, -1.0), (z1 - r, 1.0)):
            octant = np.stack(
                [
                    cx + sx * r * np.sin(theta) * np.cos(phi),
                    floor + r - r * np.cos(theta),
                    cz + sz * r * np.sin(theta) * np.sin(phi),
                ],
                axis=-1,
            )
            points.append(octant.reshape(-1, 3))
    points.append(np.array([[x, y, z] for x in (x0, x1) for y in (floor + r, top) for z in (z0, z1)]))
    points = np.unique(np.round(np.concatenate(points), 12), axis=0)
    cavity = manifold3d.Manifold.hull_points(points)
    block = manifold3d.Manifold.cube((FLUID_X[1] + WALL_THICKNESS, WALL_TOP, FLUID_Z[1] + WALL_THICKNESS))
    tissue = (block - cavity).to_mesh64()
    triangles = np.array(tissue.tri_verts, dtype=np.int64)
    return MeshPart(
        prim_path="/Cavity/Tissue",
        role="tissue",
        vertices=_float32(np.array(tissue.vert_properties)[:, :3]),
        face_counts=np.full(len(triangles), 3),
        face_indices=triangles.reshape(-1),
    )


def cavity_obstacle() -> MeshPart:
    """The obstacle block against the x = 0.5 wall [cm], prim path ``/Cavity/Obstacle``.

    The block runs halfway into the wall (from x = 0.25) and the floor (from y = 0.5): faces that merely touch
    would make the union hinge on exact coplanarity, and a stage re-exported with transforms (points moved by
    float32 rounding) would leave a 1e-7 cm slot between obstacle and wall. So its prim's bounds, and
    ``Scene.obstacle_boxes``, start at (0.25, 0.5, 2.9); the visible block is x ∈ [0.5, 6.5], y ∈ [1, 3].
    """
    return box_mesh(
        "/Cavity/Obstacle",
        "obstacle",
        (FLUID_X[0] - WALL_THICKNESS / 2, FLOOR_TOP / 2, OBSTACLE_Z[0]),
        (OBSTACLE_X[1], WALL_TOP, OBSTACLE_Z[1]),
    )


def _point(x, y, z) -> np.ndarray:
    return np.array([x, y, z], dtype=np.float64)


def builtin_description(name: str, *, segments_per_quarter: int = 8, with_solid: bool = False) -> SceneDescription:
    """What a built-in scene's stage states (cm, Y up), built in code.

    Case 1 (DESIGN §3b): bleed (0.7, 1, 1) jetting +x; nozzle start and fixed-emission point (1, 1, 1);
    flow end (1, 1, 7); flow middle (7, 1, 4.5); end-to-emit (2,1,7) → (7,1,7) → (7,1,2) → (2,1,2).
    Case 2: bleed (9.3, 1, 4) jetting −x; nozzle start and fixed-emission point (7, 1, 4); flow ends (1, 1, 7)
    and (1, 1, 1); end-to-emit (2,1,7) → (7,1,7) → (7,1,4) and (2,1,2) → (7,1,2) → (7,1,4). The paper ran no
    fixed-middle baseline for case 2; its flow middle here is (6, 1, 7), the middle by arc length of the first
    end-to-emit path (on the high-z branch). ``cavity``: case 1's bleed and start, no landmarks.

    Tissue and obstacle come from this machine's manifold3d (a boolean and a hull), so their triangles may differ
    from one release of it to the next; ``with_solid`` also unites them here into the description's ``solid``, as
    the shipped stages carry it (see ``scenes.builtin``).
    """
    if name not in BUILTIN_NAMES:
        raise KeyError(f"no built-in scene {name!r}; built-ins: {', '.join(BUILTIN_NAMES)}")
    meshes = [cavity_tissue(segments_per_quarter), cavity_obstacle()]
    if name == "case2":
        emitter = EmitterSpec(position=_point(9.3, 1.0, 4.0), direction=_point(-1.0, 0.0, 0.0))
        start = _point(7.0, 1.0, 4.0)
        landmarks = Landmarks(
            flow_ends=[_point(1.0, 1.0, 7.0), _point(1.0, 1.0, 1.0)],
            flow_middle=_point(6.0, 1.0, 7.0),
            end_to_emit_paths=[
                np.array([[2.0, 1.0, 7.0], [7.0, 1.0, 7.0], [7.0, 1.0, 4.0]]),
                np.array([[2.0, 1.0, 2.0], [7.0, 1.0, 2.0], [7.0, 1.0, 4.0]]),
            ],
            fixed_emission=_point(7.0, 1.0, 4.0),
        )
    else:
        emitter = EmitterSpec(position=_point(0.7, 1.0, 1.0), direction=_point(1.0, 0.0, 0.0))
        start = _point(1.0, 1.0, 1.0)
        landmarks = (
            Landmarks()
            if name == "cavity"
            else Landmarks(
                flow_ends=[_point(1.0, 1.0, 7.0)],
                flow_middle=_point(7.0, 1.0, 4.5),
                end_to_emit_paths=[np.array([[2.0, 1.0, 7.0], [7.0, 1.0, 7.0], [7.0, 1.0, 2.0], [2.0, 1.0, 2.0]])],
                fixed_emission=_point(1.0, 1.0, 1.0),
            )
        )
    emitter.rate, emitter.speed, emitter.max_particles, emitter.width = 1.0, 5.0, 500, 1.0
    suction = SuctionSpec(
        start=start, strength=100.0, sigma=np.array([math.sqrt(0.5), math.sqrt(0.5)]), y_goal=9.0, height=5.0
    )
    solid = None
    if with_solid:
        parts = [closed_solid(m, "<built in code>") for m in meshes]
        vertices, triangles = union_solids(parts, "<built in code>", [m.prim_path for m in meshes])
        solid = MeshPart(prim_path="/Cavity/Solid", role="solid", vertices=_float32(vertices),
                         face_counts=np.full(len(triangles), 3), face_indices=triangles.reshape(-1))
    return SceneDescription(
        name=name,
        meshes=meshes,
        solid=solid,
        emitter=emitter,
        suction=suction,
        landmarks=landmarks,
        domain_min=np.array(DOMAIN_MIN),
        domain_max=np.array(DOMAIN_MAX),
        tool_min=np.array(TOOL_MIN),
        tool_max=np.array(TOOL_MAX),
        emitter_path="/Cavity/Emitter",
        suction_path="/Cavity/Suction",
        default_prim_path="/Cavity",
    )


def builtin_scene(name: str) -> Scene:
    """A built-in scene authored in code now, without a stage: the shipped ``.usda`` in every field, but with walls
    from this machine's manifold3d, which may be triangulated differently (same surface and volume). What runs is
    the shipped stage (``scenes.load_builtin``); this is for regenerating and checking it."""
    return build_scene(builtin_description(name))


# ----------------------------------------------------------------------------------------------------------
# Writing a stage.
# ----------------------------------------------------------------------------------------------------------


def _prim_name(path: str) -> str:
    return path.rstrip("/").rsplit("/", 1)[-1]


def _full_box(low, high) -> bool:
    """Both corners given and finite (a box with defaulted components is left to the loader's defaults)."""
    return low is not None and high is not None and bool(np.isfinite(low).all() and np.isfinite(high).all())


def build_stage(description: SceneDescription, *, meters_per_unit: float = 0.01, up_axis: str = "Y"):
    """An in-memory ``Usd.Stage`` (schema v1) that states a description in the given units and up axis.

    The inverse of the loader's conversion: cm → stage units by ``0.01 / meters_per_unit``; Y-up → Z-up by
    (x, y, z) -> (x, −z, y). Meshes go under the default prim ``/Cavity`` by their prim names.
    """
    import_pxr()
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    if up_axis not in ("Y", "Z"):
        raise ValueError(f'up_axis must be "Y" or "Z", got {up_axis!r}')
    if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise ValueError(f"meters_per_unit must be > 0, got {meters_per_unit!r}")
    d = description
    per_cm = 0.01 / meters_per_unit  # stage units per cm
    inverse = np.eye(3) if up_axis == "Y" else ROTATION_Z_UP.T

    def to_stage(p) -> np.ndarray:
        return np.asarray(p, dtype=np.float64) @ inverse.T * per_cm

    def box_to_stage(low, high):
        a, b = to_stage(low), to_stage(high)
        return np.minimum(a, b), np.maximum(a, b)

    def custom(prim, name, type_name, value):
        prim.CreateAttribute(name, type_name, custom=True).Set(value)

    def vec3f(v) -> Gf.Vec3f:
        return Gf.Vec3f(*(float(c) for c in v))

    def xform(path: str, role: str, position):
        prim = UsdGeom.Xform.Define(stage, path)
        prim.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*(float(c) for c in to_stage(position))))
        custom(prim.GetPrim(), ROLE_ATTR, Sdf.ValueTypeNames.String, role)
        return prim.GetPrim()

    stage = Usd.Stage.CreateInMemory()
    layer = stage.GetRootLayer()
    layer.customLayerData = {SCHEMA_KEY: SCHEMA_VERSION}
    layer.documentation = (
        f"hemosuction scene '{d.name}' (schema v{SCHEMA_VERSION}), written by hemosuction.scenes.author; "
        f"regenerate a built-in with: hemosuction scene author {d.name} --out FILE"
    )
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_axis == "Y" else UsdGeom.Tokens.z)
    root = UsdGeom.Xform.Define(stage, "/Cavity").GetPrim()
    stage.SetDefaultPrim(root)
    if _full_box(d.domain_min, d.domain_max):
        a, b = box_to_stage(d.domain_min, d.domain_max)
        custom(root, "hemosuction:domainMin", Sdf.ValueTypeNames.Float3, vec3f(a))
        custom(root, "hemosuction:domainMax", Sdf.ValueTypeNames.Float3, vec3f(b))

    for part in d.meshes + ([d.solid] if d.solid is not None else []):
        mesh = UsdGeom.Mesh.Define(stage, f"/Cavity/{_prim_name(part.prim_path)}")
        points = to_stage(part.vertices)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in part.face_counts]))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in part.face_indices]))
        mesh.CreateExtentAttr(Vt.Vec3fArray([vec3f(points.min(axis=0)), vec3f(points.max(axis=0))]))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        custom(mesh.GetPrim(), ROLE_ATTR, Sdf.ValueTypeNames.String, part.role)
        if part.role == "solid":  # the walls the fluid meets, drawn by a DCC tool only on request
            mesh.CreatePurposeAttr(UsdGeom.Tokens.guide)

    e, ns = d.emitter, "hemosuction:emitter:"
    prim = xform(f"/Cavity/{_prim_name(d.emitter_path)}", "emitter", e.position)
    custom(prim, ns + "direction", Sdf.ValueTypeNames.Float3, vec3f(np.asarray(e.direction) @ inverse.T))
    custom(prim, ns + "rate", Sdf.ValueTypeNames.Float, float(e.rate))
    custom(prim, ns + "speed", Sdf.ValueTypeNames.Float, float(e.speed * per_cm))
    custom(prim, ns + "maxParticles", Sdf.ValueTypeNames.Int, int(e.max_particles))
    custom(prim, ns + "width", Sdf.ValueTypeNames.Float, float(e.width * per_cm))

    s, ns = d.suction, "hemosuction:suction:"
    prim = xform(f"/Cavity/{_prim_name(d.suction_path)}", "suction", s.start)
    custom(prim, ns + "strength", Sdf.ValueTypeNames.Float, float(s.strength * per_cm**3))
    custom(prim, ns + "sigma", Sdf.ValueTypeNames.Float2, Gf.Vec2f(*(float(v * per_cm) for v in s.sigma)))
    custom(prim, ns + "yGoal", Sdf.ValueTypeNames.Float, float(s.y_goal * per_cm))
    custom(prim, ns + "height", Sdf.ValueTypeNames.Float, float(s.height * per_cm))
    if _full_box(d.tool_min, d.tool_max):
        a, b = box_to_stage(d.tool_min, d.tool_max)
        custom(prim, "hemosuction:toolMin", Sdf.ValueTypeNames.Float3, vec3f(a))
        custom(prim, "hemosuction:toolMax", Sdf.ValueTypeNames.Float3, vec3f(b))

    marks = d.landmarks
    if marks.flow_ends or marks.flow_middle is not None or marks.end_to_emit_paths or marks.fixed_emission is not None:
        UsdGeom.Xform.Define(stage, "/Cavity/Landmarks")
    for k, point in enumerate(marks.flow_ends, start=1):
        xform(f"/Cavity/Landmarks/FlowEnd{k}", "flowEnd", point)
    if marks.flow_middle is not None:
        xform("/Cavity/Landmarks/FlowMiddle", "flowMiddle", marks.flow_middle)
    if marks.fixed_emission is not None:
        xform("/Cavity/Landmarks/FixedEmission", "fixedEmission", marks.fixed_emission)
    for k, path in enumerate(marks.end_to_emit_paths, start=1):
        curves = UsdGeom.BasisCurves.Define(stage, f"/Cavity/Landmarks/EndToEmitPath{k}")
        curves.CreateTypeAttr(UsdGeom.Tokens.linear)
        curves.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(to_stage(path).astype(np.float32)))
        curves.CreateCurveVertexCountsAttr(Vt.IntArray([len(path)]))
        custom(curves.GetPrim(), ROLE_ATTR, Sdf.ValueTypeNames.String, "endToEmitPath")
    if d.camera is not None:
        _define_camera(stage, d.camera, to_stage, inverse, custom)
    return stage


CAMERA_FOCAL_LENGTH = 10.0
"""``focalLength`` a written camera gets (USD's tenths of a scene unit; only its ratio to the apertures matters)."""


def _define_camera(stage, spec, to_stage, inverse, custom) -> None:
    """A ``UsdGeom.Camera`` (role "camera") that states ``spec``: OpenCV axes back to USD's (+y up, looking along
    −z), the pose as one matrix op in the stage's units and up axis."""
    from pxr import Gf, Sdf, UsdGeom

    camera = UsdGeom.Camera.Define(stage, spec.prim_path)
    rotation = spec.pose[:3, :3]
    rows = [inverse @ rotation[:, 0], inverse @ -rotation[:, 1], inverse @ -rotation[:, 2]]
    matrix = np.eye(4)
    matrix[:3, :3] = np.array(rows)
    matrix[3, :3] = to_stage(spec.pose[:3, 3])
    camera.AddTransformOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Matrix4d(*(float(v) for v in matrix.ravel())))
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    camera.CreateFocalLengthAttr(CAMERA_FOCAL_LENGTH)
    camera.CreateHorizontalApertureAttr(float(2.0 * spec.tan_half_x * CAMERA_FOCAL_LENGTH))
    camera.CreateVerticalApertureAttr(float(2.0 * spec.tan_half_y * CAMERA_FOCAL_LENGTH))
    custom(camera.GetPrim(), ROLE_ATTR, Sdf.ValueTypeNames.String, "camera")
    if spec.resolution is not None:
        custom(camera.GetPrim(), "hemosuction:camera:resolution", Sdf.ValueTypeNames.Int2,
               Gf.Vec2i(*(int(v) for v in spec.resolution)))


def write_stage(
    description: SceneDescription, out_path: str | os.PathLike, *, meters_per_unit: float = 0.01, up_axis: str = "Y"
) -> Path:
    """Write a description as a stage file (format from the suffix: .usda, .usdc, .usd), atomically.

    The stage goes to a temporary name in the same folder, then ``os.replace`` puts it in place, so a reader
    never sees half a file. Returns the path written.
    """
    stage = build_stage(description, meters_per_unit=meters_per_unit, up_axis=up_axis)
    return export_layer(stage.GetRootLayer(), out_path)


FINGERPRINT_KEY = "hemosuction:written"
"""Key, in the root layer's customLayerData of every stage ``export_layer`` writes, of a fingerprint of the rest of
the layer (``layer_fingerprint``): a stage whose content no longer matches it was edited after hemosuction wrote
it, and is not replaced (``edited_since_written``)."""


def layer_fingerprint(layer) -> str:
    """SHA-256 of a layer's content as USD writes it in text (``ExportToString``), its ``FINGERPRINT_KEY`` left out:
    the same for a layer and for the file it was written to (text or binary), however the file was saved since,
    as long as nothing in it changed."""
    import hashlib

    data = dict(layer.customLayerData)
    if FINGERPRINT_KEY in data:
        copy = type(layer).CreateAnonymous(".usda")
        copy.TransferContent(layer)
        data.pop(FINGERPRINT_KEY)
        copy.customLayerData = data
        layer = copy
    return hashlib.sha256(layer.ExportToString().encode("utf-8")).hexdigest()


def edited_since_written(path: str | os.PathLike) -> bool | None:
    """Whether the stage at ``path`` was changed after ``export_layer`` wrote it: ``None`` where it holds no
    fingerprint (written by a release before the fingerprint, by another program, or no USD file at all)."""
    from pxr import Sdf

    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except Exception:  # not a USD file at all
        return None
    if layer is None or FINGERPRINT_KEY not in layer.customLayerData:
        return None
    return layer.customLayerData[FINGERPRINT_KEY] != layer_fingerprint(layer)


def export_layer(layer, out_path: str | os.PathLike) -> Path:
    """Write a stage's root layer to ``out_path`` (format from the suffix) through a temporary name in the same folder
    and ``os.replace``, so that a reader never sees half a file; the layer is stamped with its fingerprint first
    (``FINGERPRINT_KEY``). Returns the path written."""
    out_path = Path(out_path)
    layer.customLayerData = {**layer.customLayerData, FINGERPRINT_KEY: layer_fingerprint(layer)}
    temporary = out_path.with_name(f".{out_path.stem}.{os.getpid()}.tmp{out_path.suffix or '.usda'}")
    try:
        if not layer.Export(str(temporary)):
            raise OSError(f"{out_path}: USD could not write the stage")
        os.replace(temporary, out_path)
    finally:
        if temporary.exists():
            temporary.unlink()
    return out_path
