"""Fuzzed inputs (issue 8, item 5): the scene loader and the CLI's numeric flags never crash and never hang.

The loader gets a small valid stage that hypothesis mutates: attribute values and types, removed, duplicated and
deactivated prims, degenerate meshes, transforms, units, up axes and schema versions. Every outcome is a Scene
whose arrays are finite, or a ``SceneError`` whose message names the file (and, for an attribute, the prim and
the attribute). The CLI's numeric flags get random strings: each one parses or is a usage error (exit 2) that
names the flag. Episodes are never run here.

Examples are derandomized, so CI sees the same ones every time; ``HEMOSUCTION_FUZZ_SCALE=20`` multiplies their
number for a longer search (the default keeps the file well under a minute on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import io
import itertools
import math
import os
import re
import signal
from contextlib import contextmanager, redirect_stderr, redirect_stdout

import numpy as np
import pytest
from hypothesis import HealthCheck, currently_in_test_context, event, given, note, settings
from hypothesis import strategies as st
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from hemosuction import scenes
from hemosuction.scenes import SceneError
from hemosuction.tools import cli, cli_types

SCALE = max(1, int(os.environ.get("HEMOSUCTION_FUZZ_SCALE", "1")))
"""Multiplies every test's number of examples (1 in CI)."""
FUZZ = settings(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
"""Shared settings: reproducible examples, no per-example deadline (the hang guard below bounds them)."""
HANG_SECONDS = 20.0
"""Longest one load may take before it counts as a hang [s] (a load of the small stage takes ~10 ms)."""


class Hang(BaseException):
    """A load that ran past HANG_SECONDS (a BaseException, so no ``except Exception`` in the loader eats it)."""


@contextmanager
def time_bound(seconds: float = HANG_SECONDS):
    """Raise Hang in the main thread when the block runs longer than ``seconds``."""

    def on_alarm(signum, frame):
        raise Hang(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


# ----------------------------------------------------------------------------------------------------------
# The valid base stage (cm, Y up): a floor box, an obstacle box, a bleed, a suction tool, landmarks.
# ----------------------------------------------------------------------------------------------------------

W, T, O = "/World", "/World/Tissue", "/World/Obstacle"
E, S = "/World/Emitter", "/World/Suction"
END, MIDDLE, PATH = "/World/Landmarks/FlowEnd", "/World/Landmarks/FlowMiddle", "/World/Landmarks/Path"
EM, SU, ROLE = "hemosuction:emitter:", "hemosuction:suction:", "hemosuction:role"
V = Sdf.ValueTypeNames

BOX_QUADS = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 4, 7, 3], [1, 2, 6, 5], [0, 1, 5, 4], [3, 7, 6, 2]]
"""The six outward quads of a box, over the corners of ``box_points``."""


def box_points(low, high) -> list[tuple[float, float, float]]:
    """Corners in the order BOX_QUADS expects: bottom ring (z = low) then top ring (z = high)."""
    (x0, y0, z0), (x1, y1, z1) = low, high
    bottom = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)]
    return bottom + [(x, y, z1) for x, y, _ in bottom]


def _mesh(stage, path: str, points, counts, indices, role: str) -> None:
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in points]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray(counts))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(indices))
    mesh.GetPrim().CreateAttribute(ROLE, V.String, custom=True).Set(role)


def _xform(stage, path: str, role: str, position) -> Usd.Prim:
    xform = UsdGeom.Xform.Define(stage, path)
    xform.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*position))
    xform.GetPrim().CreateAttribute(ROLE, V.String, custom=True).Set(role)
    return xform.GetPrim()


def base_stage() -> Usd.Stage:
    """A fresh in-memory stage that the loader accepts (checked by a test below)."""
    stage = Usd.Stage.CreateInMemory()
    stage.GetRootLayer().customLayerData = {"hemosuction:schemaVersion": 1}
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    world = UsdGeom.Xform.Define(stage, W).GetPrim()
    stage.SetDefaultPrim(world)
    world.CreateAttribute("hemosuction:domainMin", V.Float3, custom=True).Set(Gf.Vec3f(0, 0, 0))
    world.CreateAttribute("hemosuction:domainMax", V.Float3, custom=True).Set(Gf.Vec3f(10, 10, 8))
    quads = [i for q in BOX_QUADS for i in q]
    _mesh(stage, T, box_points((0, 0, 0), (10, 1, 8)), [4] * 6, quads, "tissue")
    _mesh(stage, O, box_points((4, 0.5, 3), (6, 3, 5)), [4] * 6, quads, "obstacle")
    emitter = _xform(stage, E, "emitter", (1.0, 1.1, 4.0))
    for name, type_name, value in (
        ("direction", V.Float3, Gf.Vec3f(1, 0, 0)),
        ("rate", V.Float, 1.0),
        ("speed", V.Float, 5.0),
        ("maxParticles", V.Int, 100),
        ("width", V.Float, 1.0),
    ):
        emitter.CreateAttribute(EM + name, type_name, custom=True).Set(value)
    suction = _xform(stage, S, "suction", (8.0, 1.0, 4.0))
    for name, type_name, value in (
        (SU + "strength", V.Float, 100.0),
        (SU + "sigma", V.Float2, Gf.Vec2f(0.7, 0.7)),
        (SU + "yGoal", V.Float, 9.0),
        (SU + "height", V.Float, 5.0),
        ("hemosuction:toolMin", V.Float3, Gf.Vec3f(0, 1, 0)),
        ("hemosuction:toolMax", V.Float3, Gf.Vec3f(10, 9, 8)),
    ):
        suction.CreateAttribute(name, type_name, custom=True).Set(value)
    UsdGeom.Xform.Define(stage, "/World/Landmarks")
    _xform(stage, END, "flowEnd", (9.0, 1.0, 7.0))
    _xform(stage, MIDDLE, "flowMiddle", (5.0, 1.0, 1.5))
    curves = UsdGeom.BasisCurves.Define(stage, PATH)
    curves.CreateTypeAttr(UsdGeom.Tokens.linear)
    curves.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(9, 1, 7), Gf.Vec3f(1, 1, 7), Gf.Vec3f(1, 1.1, 4)]))
    curves.CreateCurveVertexCountsAttr(Vt.IntArray([3]))
    curves.GetPrim().CreateAttribute(ROLE, V.String, custom=True).Set("endToEmitPath")
    return stage


# ----------------------------------------------------------------------------------------------------------
# Values of every type an attribute may be given.
# ----------------------------------------------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")
SPECIAL_FLOATS = [NAN, INF, -INF, 0.0, -0.0, -1.0, 1e-30, -1e-30, 1e30, -1e30, 3.4e38, 1e300, -1e300, 5e-324]
floats = st.one_of(st.sampled_from(SPECIAL_FLOATS), st.floats(-20.0, 20.0, width=32), st.integers(-3, 12).map(float))
"""Floats a stage may hold: NaN, ±inf, zeros, huge and tiny, and ordinary values near the scene's."""
INT32, INT64 = (-(2**31), 2**31 - 1), (-(2**63), 2**63 - 1)
ints = st.one_of(st.sampled_from([0, -1, 1, 3, 100, INT32[0], INT32[1]]), st.integers(-5, 1000))
texts = st.one_of(
    st.sampled_from(["", "tissue", "obstacle", "emitter", "suction", "flowEnd", "flowMiddle", "fixedEmission",
                     "endToEmitPath", "Tissue", "linear", "cubic", "leftHanded", "rightHanded", "1"]),
    st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")), max_size=12),
)
"""Strings and tokens: every role name, a few near misses, and any printable text."""


def _tuple(n: int):
    return st.tuples(*[floats] * n)


VALUES = {
    V.Float: floats,
    V.Double: floats,
    V.Half: floats,
    V.Int: ints,
    V.Int64: st.one_of(ints, st.sampled_from(list(INT64))),
    V.UInt: st.one_of(st.integers(0, 1000), st.just(2**32 - 1)),
    V.Bool: st.booleans(),
    V.String: texts,
    V.Token: texts,
    V.Float2: _tuple(2).map(lambda v: Gf.Vec2f(*v)),
    V.Float3: _tuple(3).map(lambda v: Gf.Vec3f(*v)),
    V.Double3: _tuple(3).map(lambda v: Gf.Vec3d(*v)),
    V.Point3f: _tuple(3).map(lambda v: Gf.Vec3f(*v)),
    V.Float4: _tuple(4).map(lambda v: Gf.Vec4f(*v)),
    V.Matrix4d: st.lists(floats, min_size=16, max_size=16).map(lambda v: Gf.Matrix4d(*v)),
    V.FloatArray: st.lists(floats, max_size=8).map(Vt.FloatArray),
    V.IntArray: st.lists(ints.filter(lambda i: INT32[0] <= i <= INT32[1]), max_size=8).map(Vt.IntArray),
    V.Float3Array: st.lists(_tuple(3), max_size=8).map(lambda v: Vt.Vec3fArray([Gf.Vec3f(*p) for p in v])),
    V.Point3fArray: st.lists(_tuple(3), max_size=8).map(lambda v: Vt.Vec3fArray([Gf.Vec3f(*p) for p in v])),
    V.Float2Array: st.lists(_tuple(2), max_size=8).map(lambda v: Vt.Vec2fArray([Gf.Vec2f(*p) for p in v])),
    V.StringArray: st.lists(texts, max_size=3).map(Vt.StringArray),
    V.TokenArray: st.lists(texts, max_size=3).map(Vt.TokenArray),
}
"""A value strategy for each attribute type the fuzzer authors."""
TYPES = list(VALUES)


def typed_value(type_names=None):
    """A (type name, value) pair: any type (or one of ``type_names``) with a value of that type."""
    return st.sampled_from(type_names or TYPES).flatmap(lambda t: st.tuples(st.just(t), VALUES[t]))


# The attributes the loader reads: (prim, attribute, the types it accepts). Every other type must be refused.
FLOAT_TYPES, INT_TYPES = (V.Float, V.Double, V.Half), (V.Int, V.Int64, V.UInt)
NUMBER_TYPES = FLOAT_TYPES + INT_TYPES  # a scalar float may be given as an int
FLOAT3_TYPES, FLOAT2_TYPES = (V.Float3, V.Double3, V.Point3f), (V.Float2,)
TYPED_ATTRIBUTES = [
    (E, EM + "direction", FLOAT3_TYPES),
    (E, EM + "rate", NUMBER_TYPES),
    (E, EM + "speed", NUMBER_TYPES),
    (E, EM + "maxParticles", INT_TYPES),
    (E, EM + "width", NUMBER_TYPES),
    (S, SU + "strength", NUMBER_TYPES),
    (S, SU + "sigma", FLOAT2_TYPES),
    (S, SU + "yGoal", NUMBER_TYPES),
    (S, SU + "height", NUMBER_TYPES),
    (S, "hemosuction:toolMin", FLOAT3_TYPES),
    (S, "hemosuction:toolMax", FLOAT3_TYPES),
    (W, "hemosuction:domainMin", FLOAT3_TYPES),
    (W, "hemosuction:domainMax", FLOAT3_TYPES),
    (T, ROLE, (V.String,)),
    (E, ROLE, (V.String,)),
    (S, ROLE, (V.String,)),
    (END, ROLE, (V.String,)),
    (T, "points", (V.Point3fArray, V.Float3Array)),
    (O, "points", (V.Point3fArray, V.Float3Array)),
    (T, "faceVertexCounts", (V.IntArray,)),
    (T, "faceVertexIndices", (V.IntArray,)),
    (T, "orientation", (V.Token,)),
    (PATH, "points", (V.Point3fArray, V.Float3Array)),
    (PATH, "curveVertexCounts", (V.IntArray,)),
    (PATH, "type", (V.Token,)),
    (E, "xformOp:translate", (V.Double3, V.Float3, V.Point3f)),
    (S, "xformOp:translate", (V.Double3, V.Float3, V.Point3f)),
    (END, "xformOp:translate", (V.Double3, V.Float3, V.Point3f)),
]
"""Attributes the loader reads, with the value types the schema allows for each."""
TARGETS = [(prim, name) for prim, name, _ in TYPED_ATTRIBUTES] + [
    (W, ROLE), (O, ROLE), (MIDDLE, ROLE), (W, "xformOp:translate")
]


# ----------------------------------------------------------------------------------------------------------
# Mutations: each is a (label, function(stage)) pair, so a failing example reads as a list of labels.
# ----------------------------------------------------------------------------------------------------------


def _author(stage, prim_path: str, name: str, type_name, value, *, sampled: bool = False) -> None:
    """Replace (or add) an attribute at the Sdf level: any type, even one the schema does not declare."""
    layer = stage.GetRootLayer()
    spec = layer.GetPrimAtPath(prim_path)
    if spec is None:
        return  # the prim was removed by an earlier mutation
    if name in spec.properties:
        spec.RemoveProperty(spec.properties[name])
    uniform = name == "xformOpOrder"
    custom = name.startswith("hemosuction:")
    variability = Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying
    attr = Sdf.AttributeSpec(spec, name, type_name, variability, custom)
    if sampled and not uniform:  # animated: the loader reads the earliest sample
        layer.SetTimeSample(attr.path, 0.0, value)
        layer.SetTimeSample(attr.path, 1.0, value)
    else:
        attr.default = value


def set_attribute(prim_path, name, type_name, value, sampled=False):
    """A mutation that gives an attribute a type and a value."""
    label = f"set {prim_path}.{name} = {type_name}({value!r}){' sampled' if sampled else ''}"
    return label, lambda stage: _author(stage, prim_path, name, type_name, value, sampled=sampled)


def remove_attribute(prim_path, name):
    """A mutation that removes an attribute."""

    def edit(stage):
        prim = stage.GetPrimAtPath(prim_path)
        if prim:
            prim.RemoveProperty(name)

    return f"remove {prim_path}.{name}", edit


attribute_mutations = st.one_of(
    st.tuples(st.sampled_from(TARGETS), typed_value(), st.booleans()).map(
        lambda a: set_attribute(a[0][0], a[0][1], a[1][0], a[1][1], sampled=a[2])
    ),
    st.sampled_from(TARGETS).map(lambda a: remove_attribute(*a)),
)
"""Any attribute the loader reads: any type, any value (also animated), or removed."""


def _remove_prim(path):
    return f"remove prim {path}", lambda stage: stage.RemovePrim(path)


def _duplicate_prim(path):
    def edit(stage):
        layer = stage.GetRootLayer()
        if layer.GetPrimAtPath(path):
            Sdf.CopySpec(layer, path, layer, path + "Copy")

    return f"duplicate prim {path}", edit


def _deactivate_prim(path):
    def edit(stage):
        prim = stage.GetPrimAtPath(path)
        if prim:
            prim.SetActive(False)

    return f"deactivate prim {path}", edit


def _retype_prim(path, type_name):
    def edit(stage):
        spec = stage.GetRootLayer().GetPrimAtPath(path)
        if spec and type_name:
            spec.typeName = type_name
        elif spec:
            spec.ClearInfo("typeName")  # a typeless "def"

    return f"retype prim {path} as {type_name!r}", edit


PRIMS = [W, T, O, E, S, END, MIDDLE, PATH, "/World/Landmarks"]
prim_mutations = st.one_of(
    st.sampled_from(PRIMS).map(_remove_prim),
    st.sampled_from([T, O, E, S, END, MIDDLE, PATH]).map(_duplicate_prim),
    st.sampled_from(PRIMS).map(_deactivate_prim),
    st.tuples(st.sampled_from(PRIMS), st.sampled_from(["", "Xform", "Mesh", "Scope", "Sphere", "BasisCurves"])).map(
        lambda a: _retype_prim(*a)
    ),
)
"""Removed, duplicated, deactivated and retyped prims."""


def _box(low=(0, 0, 0), high=(10, 1, 8)):
    return box_points(low, high), [4] * 6, [i for q in BOX_QUADS for i in q]


_POINTS, _COUNTS, _INDICES = _box()
TET_POINTS = [(0, 0, 0), (10, 0, 0), (0, 1, 0), (0, 0, 8)]
NAMED_MESHES = {
    "empty": ([], [], []),
    "no faces": (_POINTS, [], []),
    "no points": ([], _COUNTS, _INDICES),
    "single triangle": ([(0, 0, 0), (10, 0, 0), (0, 1, 8)], [3], [0, 1, 2]),
    "collapsed to a point": ([(1, 1, 1)] * 8, _COUNTS, _INDICES),
    "collapsed to a plane": (box_points((0, 0, 0), (10, 0, 8)), _COUNTS, _INDICES),
    "collapsed to a line": (box_points((0, 0, 0), (10, 0, 0)), _COUNTS, _INDICES),
    "zero-area triangles": (
        [(0, 0, 0), (5, 0, 0), (10, 0, 0), (0, 1, 0)], [3, 3, 3, 3], [0, 1, 2, 0, 2, 1, 0, 1, 3, 1, 2, 3]
    ),
    "counts exceed indices": (_POINTS, _COUNTS + [3], _INDICES),
    "indices exceed counts": (_POINTS, _COUNTS, _INDICES + [0, 1, 2]),
    "index out of range": (_POINTS, _COUNTS, _INDICES[:-1] + [8]),
    "index far out of range": (_POINTS, _COUNTS, _INDICES[:-1] + [INT32[1]]),
    "negative index": (_POINTS, _COUNTS, _INDICES[:-1] + [-1]),
    "two-vertex faces": (_POINTS, [2] * 12, _INDICES),
    "zero and negative counts": (_POINTS, [0, -4, 4, 4, 4, 4, 4, 4, 4], _INDICES),
    "huge count": (_POINTS, [INT32[1]], _INDICES),
    "open box": (_POINTS, _COUNTS[1:], _INDICES[4:]),
    "flipped face": (_POINTS, _COUNTS, _INDICES[:4][::-1] + _INDICES[4:]),
    "inside out": (_POINTS, _COUNTS, [i for q in BOX_QUADS for i in q[::-1]]),
    "tetrahedron": (TET_POINTS, [3] * 4, [0, 2, 1, 0, 1, 3, 0, 3, 2, 1, 2, 3]),
    "doubled face": (_POINTS, _COUNTS + [4], _INDICES + _INDICES[:4]),
    "split at seams": (_POINTS + _POINTS, _COUNTS, [i + 8 * (k % 2) for k, i in enumerate(_INDICES)]),
    "two boxes": (_POINTS + box_points((0, 5, 0), (1, 6, 1)), _COUNTS * 2, _INDICES + [i + 8 for i in _INDICES]),
    "boxes sharing an edge": (
        _POINTS + box_points((10, 1, 0), (11, 2, 8)),
        _COUNTS * 2,
        _INDICES + [i + 8 for i in _INDICES],
    ),
    "non-planar quads": ([(0, 0, 0), (10, 0, 0), (10, 1, 0), (0, 1, 3)] + _POINTS[4:], _COUNTS, _INDICES),
    "huge coordinates": ([(x * 1e37, y * 1e37, z * 1e37) for x, y, z in _POINTS], _COUNTS, _INDICES),
    "tiny box": ([(x * 1e-30, y * 1e-30, z * 1e-30) for x, y, z in _POINTS], _COUNTS, _INDICES),
}
"""Degenerate (and a few odd but valid) meshes, by name."""


def _set_mesh(path, label, points, counts, indices):
    def edit(stage):
        prim = stage.GetPrimAtPath(path)
        if not prim:
            return
        mesh = UsdGeom.Mesh(prim)
        mesh.GetPointsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*p) for p in points]))
        mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray(counts))
        mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray(indices))

    return f"mesh {path} = {label}", edit


small_ints = st.integers(-2, 12)
random_meshes = st.tuples(
    st.lists(st.tuples(*[st.integers(-1, 11).map(float)] * 3), max_size=10),
    st.lists(st.integers(-1, 6), max_size=8),
    st.lists(small_ints, max_size=30),
)


@st.composite
def consistent_meshes(draw):
    """Random polygons whose counts and indices agree and stay in range, so the watertightness checks run."""
    points = draw(st.lists(st.tuples(*[st.integers(0, 10).map(float)] * 3), min_size=3, max_size=9))
    faces = draw(st.lists(st.lists(st.integers(0, len(points) - 1), min_size=3, max_size=5), min_size=1, max_size=10))
    return "consistent random", points, [len(f) for f in faces], [i for f in faces for i in f]


def _perturbed_box(changes):
    indices = list(_INDICES)
    for position, value in changes:
        indices[position % len(indices)] = value
    return _POINTS, _COUNTS, indices


mesh_mutations = st.tuples(
    st.sampled_from([T, O]),
    st.one_of(
        st.sampled_from(sorted(NAMED_MESHES)).map(lambda name: (name, *NAMED_MESHES[name])),
        random_meshes.map(lambda m: ("random", *m)),
        consistent_meshes(),
        st.lists(st.tuples(st.integers(0, 23), small_ints), min_size=1, max_size=3).map(
            lambda c: ("perturbed box", *_perturbed_box(c))
        ),
    ),
).map(lambda a: _set_mesh(a[0], *a[1]))
"""Named degenerate meshes, random small meshes and boxes with a few indices changed."""


def _op_order_spec(stage, path):
    """The prim spec at ``path`` and its authored xformOpOrder (a list), or (None, None) if it was removed."""
    spec = stage.GetRootLayer().GetPrimAtPath(path)
    if spec is None:
        return None, None
    order = spec.properties["xformOpOrder"].default if "xformOpOrder" in spec.properties else None
    return spec, list(order or [])


def _add_op(path, kind, value):
    """A mutation that appends an op (authored at the Sdf level, so typeless prims take one too)."""

    def edit(stage):
        spec, order = _op_order_spec(stage, path)
        if spec is None:
            return
        name = f"xformOp:{kind}:fuzz{len(order)}"
        _author(stage, path, name, V.Matrix4d if kind == "transform" else V.Double3, value)
        _author(stage, path, "xformOpOrder", V.TokenArray, Vt.TokenArray(order + [name]))

    return f"{kind} {path} by {value}", edit


def _op_order(path, order):
    """A mutation that replaces xformOpOrder."""

    def edit(stage):
        if _op_order_spec(stage, path)[0] is not None:
            _author(stage, path, "xformOpOrder", V.TokenArray, Vt.TokenArray(order))

    return f"xformOpOrder {path} = {order}", edit


vec3d = _tuple(3).map(lambda v: Gf.Vec3d(*v))
SPECIAL_MATRICES = [Gf.Matrix4d(0.0), Gf.Matrix4d(1.0), Gf.Matrix4d(-1.0), Gf.Matrix4d(*([NAN] * 16))]
matrices = st.one_of(st.sampled_from(SPECIAL_MATRICES), VALUES[V.Matrix4d])
XFORM_PRIMS = [W, T, O, E, S, END, PATH, "/World/Landmarks"]
OP_NAMES = ["xformOp:translate", "!invert!xformOp:translate", "xformOp:scale", "!resetXformStack!", "xformOp:nothing",
            "bogus"]
"""xformOpOrder entries: the base's op, its inverse, ops the prims lack, the reset token, non-ops."""
transform_mutations = st.one_of(
    st.tuples(st.sampled_from(XFORM_PRIMS), st.sampled_from(["scale", "rotateXYZ", "translate"]), vec3d).map(
        lambda a: _add_op(*a)
    ),
    st.tuples(st.sampled_from(XFORM_PRIMS), st.just("transform"), matrices).map(lambda a: _add_op(*a)),
    st.tuples(
        st.sampled_from(XFORM_PRIMS),
        st.lists(st.sampled_from(OP_NAMES), max_size=3),
    ).map(lambda a: _op_order(*a)),
)
"""Added scale, rotation, translation and matrix ops (zero, NaN, huge), and odd xformOpOrder lists."""


def _stage_metadata(key, value):
    def edit(stage):
        if value is None:
            stage.ClearMetadata(key)
        else:
            stage.SetMetadata(key, value)

    return f"{key} = {value!r}", edit


def _schema_version(value):
    def edit(stage):
        data = dict(stage.GetRootLayer().customLayerData)
        data.pop("hemosuction:schemaVersion", None)
        if value != "missing":
            data["hemosuction:schemaVersion"] = value
        stage.GetRootLayer().customLayerData = data

    return f"schemaVersion = {value!r}", edit


def _default_prim(value):
    def edit(stage):
        if value is None:
            stage.GetRootLayer().ClearDefaultPrim()
        else:
            stage.GetRootLayer().defaultPrim = value

    return f"defaultPrim = {value!r}", edit


METERS_PER_UNIT = [0.0, -1.0, NAN, INF, -INF, 5e-324, 1e-300, 1e-9, 0.001, 0.0254, 1.0, 1e6, 1e300, None]
UP_AXES = ["Y", "Z", "X", "y", "z", "", "Up", None]
SCHEMA_VERSIONS = ["missing", 0, 1, 2, -1, 2**40, "1", "", 1.0, True, False]
stage_mutations = st.one_of(
    st.sampled_from(METERS_PER_UNIT).map(lambda v: _stage_metadata("metersPerUnit", v)),
    st.sampled_from(UP_AXES).map(lambda v: _stage_metadata("upAxis", v)),
    st.sampled_from(SCHEMA_VERSIONS).map(_schema_version),
    st.sampled_from([None, "Nope", "Tissue", "Emitter", "Landmarks"]).map(_default_prim),
)
"""Units, up axes, schema versions and default prims, valid and not."""

mutations = st.lists(
    st.one_of(attribute_mutations, prim_mutations, mesh_mutations, transform_mutations, stage_mutations),
    min_size=1,
    max_size=4,
)
"""One to four mutations of any kind, applied in order."""

_counter = itertools.count()


def write(stage, folder, suffix: str = ".usda") -> str:
    """Export a stage under a fresh name (USD caches layers by path) and return the path."""
    path = folder / f"fuzz{next(_counter)}{suffix}"
    assert stage.GetRootLayer().Export(str(path)), f"could not write {path}"
    return str(path)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """One folder for every generated stage of this module."""
    return tmp_path_factory.mktemp("fuzz")


# ----------------------------------------------------------------------------------------------------------
# The property
# ----------------------------------------------------------------------------------------------------------

MESSAGE = re.compile(r"<(?P<prim>/[^>]*)> (?P<attribute>\S.*?): \S")
"""The loader's message after ``FILE: ``: ``<PRIM> ATTRIBUTE: what is wrong``."""


def assert_usable(scene: scenes.Scene) -> None:
    """A loaded scene is finite and self-consistent: what the simulation may rely on."""
    vectors = {
        "tissue_vertices": scene.tissue_vertices,
        "domain_min": scene.domain_min,
        "domain_max": scene.domain_max,
        "tool_min": scene.tool_min,
        "tool_max": scene.tool_max,
        "emitter.position": scene.emitter.position,
        "emitter.direction": scene.emitter.direction,
        "suction.start": scene.suction.start,
        "suction.sigma": scene.suction.sigma,
        "landmarks.fixed_emission": scene.landmarks.fixed_emission,
    }
    for k, (low, high) in enumerate(scene.obstacle_boxes):
        vectors[f"obstacle_boxes[{k}]"] = np.concatenate([low, high])
    for k, point in enumerate(scene.landmarks.flow_ends + scene.landmarks.end_to_emit_paths):
        vectors[f"landmark {k}"] = point
    if scene.landmarks.flow_middle is not None:
        vectors["landmarks.flow_middle"] = scene.landmarks.flow_middle
    for name, value in vectors.items():
        value = np.asarray(value, dtype=float)
        assert value.size and np.isfinite(value).all(), f"{name} is not finite: {value}"
    e, s = scene.emitter, scene.suction
    for name, value in (("rate", e.rate), ("speed", e.speed), ("width", e.width), ("strength", s.strength),
                        ("y_goal", s.y_goal), ("height", s.height)):
        assert math.isfinite(value), f"{name} = {value}"
    assert e.rate > 0 and e.speed >= 0 and e.width > 0 and e.max_particles >= 1
    assert s.strength > 0 and (np.asarray(s.sigma) > 0).all() and s.height > 0
    assert np.linalg.norm(e.direction) == pytest.approx(1.0)
    triangles = np.asarray(scene.tissue_triangles)
    assert triangles.ndim == 2 and triangles.shape[1] == 3 and len(triangles) >= 4
    assert triangles.min() >= 0 and triangles.max() < len(scene.tissue_vertices)
    assert (scene.domain_min < scene.domain_max).all() and (scene.tool_min <= scene.tool_max).all()


def load_checked(path: str):
    """Load ``path`` under the hang guard: a usable Scene, or a SceneError message (asserted well-formed)."""
    try:
        with time_bound():
            scene = scenes.load(path)
    except SceneError as exc:
        message = str(exc)
        assert message.startswith(f"{path}: "), message
        rest = message[len(path) + 2 :]
        assert MESSAGE.match(rest) or rest.startswith("not a readable USD stage"), message
        assert "Traceback" not in message, message
        match = MESSAGE.match(rest)
        _event(f"SceneError {match['attribute'] if match else rest[:25]}")
        return message
    assert_usable(scene)
    _event("loaded")
    return scene


def _event(label: str) -> None:
    """Count an outcome for ``pytest --hypothesis-show-statistics`` (inside a hypothesis test only)."""
    if currently_in_test_context():
        event(label)


def test_base_stage_loads(folder):
    """The unmutated base stage loads, so every mutation starts from a valid scene."""
    scene = load_checked(write(base_stage(), folder))
    assert isinstance(scene, scenes.Scene), scene
    assert len(scene.obstacle_boxes) == 1 and len(scene.landmarks.flow_ends) == 1


@settings(FUZZ, max_examples=1500 * SCALE)
@given(edits=mutations, binary=st.booleans())
def test_mutated_stage_loads_or_raises_scene_error(folder, edits, binary):
    """Any mutated stage loads to a finite scene or raises a SceneError naming the file (prim, attribute)."""
    stage = base_stage()
    for label, edit in edits:
        note(label)
        edit(stage)
    load_checked(write(stage, folder, ".usdc" if binary else ".usda"))


def test_pivot_and_inverse_ops_load(folder):
    """A pivot (translate, rotate, !invert! translate), as DCC tools write it, is honoured, not refused."""
    stage = base_stage()
    xformable = UsdGeom.Xformable(stage.GetPrimAtPath(E))
    xformable.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble, "pivot").Set(Gf.Vec3d(1, 0, 1))
    xformable.AddRotateYOp().Set(90.0)
    xformable.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble, "pivot", isInverseOp=True)
    scene = load_checked(write(stage, folder))
    # (0, 0, 0) − pivot, turned 90° about y ((x, z) -> (z, −x)), + pivot, + the base translation (1, 1.1, 4).
    assert scene.emitter.position == pytest.approx([1.0, 1.1, 6.0])


def _wrong_types(allowed):
    return [t for t in TYPES if t not in allowed]


@st.composite
def bad_attributes(draw):
    """One attribute the loader reads given a type it refuses, or (for the loader's own numbers) a non-finite value."""
    prim, name, allowed = draw(st.sampled_from(TYPED_ATTRIBUTES))
    own_number = name.startswith("hemosuction:") and allowed[0] in (V.Float, V.Float2, V.Float3)
    if own_number and draw(st.booleans()):
        type_name = draw(st.sampled_from([t for t in allowed if t not in INT_TYPES]))  # non-finite: a float
        make = {V.Float2: Gf.Vec2f, V.Float3: Gf.Vec3f, V.Point3f: Gf.Vec3f, V.Double3: Gf.Vec3d}.get(type_name)
        size = 1 if make is None else len(make())
        values = draw(
            st.lists(st.one_of(st.sampled_from([NAN, INF, -INF]), floats), min_size=size, max_size=size).filter(
                lambda v: not all(map(math.isfinite, v))
            )
        )
        return prim, name, type_name, values[0] if make is None else make(*values)
    type_name = draw(st.sampled_from(_wrong_types(allowed)))
    return prim, name, type_name, draw(VALUES[type_name])


@settings(FUZZ, max_examples=500 * SCALE)
@given(bad=bad_attributes())
def test_bad_attribute_names_prim_and_attribute(folder, bad):
    """A wrong-typed (or non-finite) attribute on the valid stage is a SceneError naming its prim and itself."""
    prim, name, type_name, value = bad
    stage = base_stage()
    _author(stage, prim, name, type_name, value)
    path = write(stage, folder)
    with pytest.raises(SceneError) as info, time_bound():
        scenes.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: <{prim}> {name}: "), message


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``hemosuction ARGV`` in-process: (exit status, stdout, stderr); a usage error's SystemExit is its status."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            status = cli.main(argv)
        except SystemExit as exc:
            status = exc.code
    return status, out.getvalue(), err.getvalue()


@settings(FUZZ, max_examples=60 * SCALE)
@given(edits=mutations)
def test_scene_validate_exits_0_or_2_without_traceback(folder, edits):
    """`hemosuction scene validate` on a mutated stage exits 0 ("OK") or 2 (the reason on stderr), never a traceback."""
    stage = base_stage()
    for label, edit in edits:
        note(label)
        edit(stage)
    path = write(stage, folder)
    with time_bound():
        status, out, err = run_cli(["scene", "validate", path])
    assert status in (0, 2), (status, out, err)
    assert "Traceback" not in err
    if status == 0:
        assert out.startswith(f"OK {path}") and not err, (out, err)
    else:
        assert err.startswith(f"{path}: ") and not out, (out, err)


# ----------------------------------------------------------------------------------------------------------
# CLI numeric flags: parse only.
# ----------------------------------------------------------------------------------------------------------

REQUIRED = {
    "export": ["robot", "export", "--run", "run.json", "--out", "traj.csv"],
    "calibrate": ["bloodvolume", "calibrate", "a.png", "b.png", "--volumes", "0", "1", "--out", "c.json"],
    "follow": ["robot", "follow", "--out", "f.csv"],
    "curve": ["bloodvolume", "curve", "frames", "--calib", "c.json", "--out", "c.csv"],
    "benchmark": ["benchmark", "run", "--suite", "standard", "--policies", "mpc", "--out", "b"],
}
"""The other arguments each command needs to parse."""
SENSIBLE, ABSURD = 1000, 10**12
"""For a count: values from its minimum up to SENSIBLE must parse, values above ABSURD must be refused."""
# (arguments before the flag, the flag, "int" or "float", its minimum, whether the minimum itself is refused,
#  a value up to which it must parse, a value above which it must be refused)
FLAGS = [
    (["run"], "--steps", "int", 1, False, SENSIBLE, ABSURD),
    (["run"], "--warmup", "int", 0, False, SENSIBLE, ABSURD),
    (["run"], "--horizon", "int", 1, False, SENSIBLE, ABSURD),
    (["run"], "--iterations", "int", 1, False, SENSIBLE, ABSURD),
    (["run"], "--start-samples", "int", 0, False, SENSIBLE, ABSURD),
    (["run"], "--lookahead", "int", 1, False, SENSIBLE, ABSURD),
    (["run"], "--seed", "int", 0, False, SENSIBLE, 2**32 - 1),
    (["bench", "step"], "--particles", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "step"], "--iterations", "int", 0, False, SENSIBLE, ABSURD),
    (["bench", "step"], "--steps", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "step"], "--horizon", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "step"], "--repeats", "int", 1, False, SENSIBLE, ABSURD),
    (REQUIRED["benchmark"], "--runs", "int", 1, False, SENSIBLE, ABSURD),
    (REQUIRED["benchmark"], "--workers", "int", 1, False, SENSIBLE, ABSURD),
    (REQUIRED["benchmark"], "--batch", "int", 1, False, 1024, 1024),
    (REQUIRED["benchmark"], "--steps", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "policy"], "--steps", "int", 2, False, SENSIBLE, ABSURD),
    (["bench", "mpc"], "--worlds", "int", 1, False, 4096, 4096),
    (["bench", "policy"], "--iterations", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "correct"], "--steps", "int", 2, False, SENSIBLE, ABSURD),
    (["bench", "correct"], "--correct-every", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "peer"], "--rounds", "int", 1, False, 100, 100),
    (["bench", "env"], "--worlds", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "env"], "--steps", "int", 1, False, SENSIBLE, ABSURD),
    (["bench", "env"], "--warmup", "int", 0, False, SENSIBLE, ABSURD),
    (REQUIRED["export"], "--max-step", "float", 0.0, True, 0.05, 1e3),  # [m]
    (REQUIRED["calibrate"], "--pixel-area", "float", 0.0, True, 10.0, 1e6),  # [cm² / pixel]
    (REQUIRED["calibrate"] + ["--pixel-area", "0.01"], "--smooth", "float", 0.0, False, 100.0, 1e9),  # [pixels]
    (REQUIRED["calibrate"] + ["--pixel-area", "0.01"], "--sat-min", "int", 0, False, 255, 255),
    (REQUIRED["follow"], "--steps", "int", 1, False, SENSIBLE, ABSURD),
    (REQUIRED["follow"], "--warmup", "int", 0, False, SENSIBLE, ABSURD),
    (REQUIRED["follow"], "--horizon", "int", 1, False, SENSIBLE, ABSURD),
    (REQUIRED["follow"], "--iterations", "int", 1, False, SENSIBLE, ABSURD),
    (REQUIRED["follow"], "--start-samples", "int", 0, False, SENSIBLE, ABSURD),
    (REQUIRED["follow"], "--lookahead", "int", 1, False, SENSIBLE, ABSURD),
    (REQUIRED["follow"], "--seed", "int", 0, False, SENSIBLE, 2**32 - 1),
    (REQUIRED["follow"], "--lag", "float", 0.0, False, 100.0, 1e9),  # [s]
    (REQUIRED["follow"], "--max-step", "float", 0.0, True, 0.05, 1e3),  # [m]
    (REQUIRED["curve"], "--fps", "float", 0.0, True, 1000.0, 1e12),  # [1/s]
    (["scene", "author", "case1", "--out", "c.usda"], "--meters-per-unit", "float", 0.0, True, 1000.0, 1e12),
]
"""Every numeric flag fuzzed: where it lives, its kind, its minimum, and where sensible and absurd begin."""

numbers_as_text = st.one_of(
    st.sampled_from(["", " ", "nan", "NaN", "inf", "-inf", "+inf", "infinity", "1e30", "-1e30", "1e309", str(10**40),
                     "-1", "0", "-0", "1", "1.5", "0.5", "1e3", "0x10", "1_000", "+5", " 7 ", "٣", "1e-400", "None",
                     "1" * 5000, "-x", "true", "1,5", "5%"]),
    st.integers(-(10**45), 10**45).map(str),
    st.integers(-5, 2000).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-10.0, 2000.0).map(repr),
    st.text(max_size=8),
)
"""Strings a user might type for a number, and some nobody should."""
# Not "--": Python 3.11's argparse turns "--flag=--" into [] without calling the flag's type (a stdlib bug); these
# tests parse only, and the check after parse_args in tools/cli.py main() catches it (tests/test_packaging.py).
numbers_as_text = numbers_as_text.filter(lambda text: text != "--")


def _meaning(kind: str, text: str):
    """What a flag value means as a number (an int flag takes what int() takes), or None if it is not one."""
    try:
        return int(text) if kind == "int" else float(text)
    except ValueError:
        return None


@settings(FUZZ, max_examples=800 * SCALE)
@given(flag=st.sampled_from(FLAGS), text=numbers_as_text)
def test_numeric_flag_parses_or_is_a_usage_error_naming_it(flag, text):
    """A numeric flag's value parses when sensible, and is otherwise exit 2 naming the flag (never a traceback)."""
    before, name, kind, minimum, strict, sensible, absurd = flag
    argv = [*before, f"{name}={text}"]
    note(f"argv = {argv}")
    value = _meaning(kind, text)
    below = value is not None and (value < minimum or (strict and value == minimum))
    must_parse = value is not None and math.isfinite(value) and not below and value <= sensible
    must_fail = value is None or not math.isfinite(value) or below or value > absurd
    parser = cli.build_parser()
    err = io.StringIO()
    try:
        with redirect_stderr(err):
            args = parser.parse_args(argv)
    except SystemExit as exc:
        assert not must_parse, f"{argv} refused: {err.getvalue()}"
        assert exc.code == 2, err.getvalue()
        assert f"argument {name}" in err.getvalue() and "Traceback" not in err.getvalue(), err.getvalue()
        return
    assert not must_fail, f"{argv} parsed"
    parsed = getattr(args, name[2:].replace("-", "_"))
    assert parsed in (value, [value]), (parsed, value)


def test_integer_flags_refuse_floats_and_huge_values():
    """'1.5', '1e3', 10**40, -1 and 'nan' for an integer flag are usage errors naming the flag."""
    for text in ("1.5", "1e3", str(10**40), "-1", "nan"):
        status, _, err = run_cli(["run", "--steps", text])
        assert status == 2 and "argument --steps" in err and "Traceback" not in err, err


def test_shared_types_bound_both_ends():
    """cli_types.integer and number refuse below the minimum, above the maximum and non-finite input."""
    parse = cli_types.integer(1, 10)
    assert parse("10") == 10
    for bad in ("0", "11", "x", "1.0"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(bad)
    parse = cli_types.number(0.0, 1.0, strict_minimum=True)
    assert parse("1") == 1.0
    for bad in ("0", "1.5", "nan", "inf", "-inf", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(bad)


# ----------------------------------------------------------------------------------------------------------
# Output paths: every path a user can type is written, or refused (exit 2) naming the flag, before any work.
# ----------------------------------------------------------------------------------------------------------

PATH_PARTS = st.one_of(
    st.sampled_from(["out", "a b", ".", "..", "", "x.json", "x.rrd", "-", "~", "é", "a" * 300, "file.txt", "dir",
                     ".hidden", "nul\0byte", "new/deeper"]),
    st.text(alphabet=st.characters(codec="utf-8", exclude_characters="/"), min_size=1, max_size=12),
)
ROOTS = ["", "/dev/null", "/proc/nope", "/dev/null/x", "file.txt", "dir", "/proc/self/status"]
"""Where a typed path may start: the test's own folder (relative paths), devices, a pseudo-filesystem, an
existing file and an existing folder. Nothing else outside the test's folder is ever written."""
OUTPUT_FLAGS = [
    (["run"], "--json", "file"), (["run"], "--rrd", "file"), (["run"], "--usd", "file"),
    (["scene", "author", "case1"], "--out", "file"),
    (["experiment", "table"], "--out", "folder"),
    (["robot", "follow"], "--out", "file"),
]
"""Every output flag fuzzed: the command around it, and whether it names a file or a folder."""


@settings(FUZZ, max_examples=150 * SCALE)
@given(where=st.sampled_from(OUTPUT_FLAGS), root=st.sampled_from(ROOTS), parts=st.lists(PATH_PARTS, max_size=3))
def test_output_paths_are_written_or_refused_naming_the_flag(tmp_path_factory, where, root, parts):
    """Any typed output path either passes the up-front checks or exits 2 with a message naming the flag and the
    path; never a traceback; and the checks leave no folder behind (the commands' work itself is stubbed out)."""
    from hemosuction import scenes as scene_package
    from hemosuction.tools import experiment_cli, robot_cli
    from hemosuction.tools import run_cli as run_module

    home = tmp_path_factory.mktemp("paths")
    (home / "file.txt").write_text("x")
    (home / "dir").mkdir()
    command, flag, kind = where
    text = "/".join([root, *parts]) if root else "/".join(parts)
    note(repr(text))
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(home)
        for module, name in ((run_module, "execute"), (experiment_cli, "_table_in"), (robot_cli, "_follow_checked"),
                             (scene_package, "author_builtin")):
            patch.setattr(module, name, lambda *a, **k: 0)
        with time_bound():
            status, out, err = run_cli([*command, flag, text])
    assert "Traceback" not in err, err
    assert status in (0, 2), (status, out, err)
    if status == 2 and "usage:" not in err:
        assert flag in err, err
    left = sorted(str(p.relative_to(home)) for p in home.rglob("*"))
    assert left == ["dir", "file.txt"], left
