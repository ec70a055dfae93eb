"""Read a USD stage (hemosuction scene schema, version 1) into a :class:`SceneDescription` in centimetres, Y up.

This module reads what a stage states (``describe``, ``read_description``); ``scenes.build`` turns that into a
:class:`Scene` (``build_scene``; ``load`` does both): it unites the meshes, fills in the defaults and checks the
placement, with the mesh geometry of ``scenes.geometry``. pxr is imported only when a stage is read.

The schema (DESIGN §6), as this loader reads it. Lengths are in stage units unless a line says cm.

* Stage: root layer ``customLayerData["hemosuction:schemaVersion"] = 1`` (an int); any ``metersPerUnit``
  (default 0.01) and ``upAxis`` "Y" or "Z". A Z-up stage is turned into Y-up by the proper (right-handed)
  rotation of −90° about x, ``(x, y, z) -> (x, z, −y)``: stage z becomes up, stage y becomes −z.
* Roles: a prim takes part through a custom **string** attribute ``hemosuction:role`` (a token reads alike).
  Other prims are ignored; an unknown role is an error. Inactive prims are skipped; instance proxies are read. Animated
  values (and transforms) are read at their earliest time sample.
* ``"tissue"`` / ``"obstacle"``: ``UsdGeom.Mesh`` prims (at least one tissue). World transforms are
  honoured, polygons of any size are triangulated (fanned, or cut into ears where the fan would hold a flat
  triangle: an n-gon through its edges' midpoints; so they must be planar), exactly coincident points are
  merged, ``orientation = "leftHanded"`` and mirroring transforms are respected; faces in ``holeIndices`` are
  left out, as USD leaves them; the points are the surface (a ``subdivisionScheme`` other than ``"none"`` is not
  applied: the control cage is taken, with a warning where one is authored; ``visibility`` does not matter: a
  hidden mesh still collides). Each mesh must be watertight: every edge is shared by exactly two faces that run it
  in opposite directions. Each closed shell of a mesh that is inside-out is turned outward (a shell inside another,
  facing inward, is a void and stays). All tissue and obstacle meshes are united (manifold3d) into one watertight,
  outward-facing collision solid; each obstacle's axis-aligned bounds go to ``Scene.obstacle_boxes``. The united
  solid is checked: watertight and outward, its bounds those of the meshes, its volume between the largest mesh's
  and their sum.
* ``"solid"``: optional, at most one ``UsdGeom.Mesh``: the collision solid itself, already united (the built-in
  stages carry one, so that their walls do not depend on the boolean library's version). When present it is used
  as it stands (triangulated, points neither merged nor reordered; it must be watertight, consistently oriented,
  and is turned outward if inside-out) instead of the union, after a check that it is that union: the same
  bounds, volume, centroid and second moments, each within :data:`scenes.geometry.SOLID_TOLERANCE`
  (``geometry.check_same_solid``). A stale solid (the meshes edited, the solid not) is refused; delete the prim
  to have the loader unite the meshes.
* ``"emitter"``: exactly one Xform (any ``UsdGeom.Xformable``); its world translation is the bleed point,
  which must not lie deeper than :data:`scenes.build.INSIDE_TOLERANCE` inside the solid. Attributes:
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
* ``"camera"``: optional, at most one ``UsdGeom.Camera``: the endoscope (``scenes.camera``; without one a scene has
  the default view, straight down over the domain). ``projection`` must be "perspective", the apertures' offsets 0,
  and its world transform rigid up to a uniform scale (no shear, no mirror). USD's camera looks along its local −z
  with +y up. Its field of view comes from ``focalLength`` and ``horizontalAperture`` / ``verticalAperture`` (their
  schema fallbacks where not authored; only their ratios matter). Optional ``hemosuction:camera:resolution`` int2
  (width, height) [pixels], each 1–4096; default: pixels of 0.4 cm where the camera looks at the cavity (the pool's
  point, else the tissue nearest its image's centre), but at least 32 pixels wide, the height in the apertures'
  proportion. The camera must look down into the cavity (at most 80° from straight down: a frame is read as the
  blood's thickness under each pixel) and see the pool's point or some of the tissue (``scenes.camera_from_spec``).
  Other ``hemosuction:`` attributes on it are named in a warning, as on every prim (below).
* Any ``hemosuction:`` attribute that a prim of a role (or the default prim) does not read is named in a warning,
  with where it belongs or the attribute it looks like (``ATTRIBUTES``), and ignored: a misspelt optional one would
  otherwise take its default without a word. A required one that is missing names a look-alike the prim has.
* Domain: optional float3 ``hemosuction:domainMin`` / ``hemosuction:domainMax`` on the default prim.
  Default: the solid's bounds in x and z, and in y from the solid's lowest point to y_goal + 1 cm.
* Tool box: ``hemosuction:toolMin`` / ``toolMax`` on the suction prim; either may be missing, and each
  missing corner takes the domain's x and z bounds and, in y, the lowest top of the tissue (the lowest
  vertex of an upward-facing triangle, normal·ŷ > 0.5, inside the domain's x–z: the floor's top) for the
  minimum and y_goal for the maximum. The nozzle start is not checked against it (the controller projects).
  Domain corners may likewise be given one at a time.

* Types and limits: a schema attribute must hold its declared type (a scalar float may also be given as an int:
  ``int hemosuction:emitter:rate = 2`` reads as 2.0; ``points`` an array of float3,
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
from pathlib import Path

import numpy as np

from .camera import MAX_IMAGE_SIDE, CameraSpec
from .scene import EmitterSpec, Landmarks, MeshPart, SceneDescription, SceneError, SuctionSpec

SCHEMA_VERSION = 1
"""The schema version this loader reads."""
SCHEMA_KEY = "hemosuction:schemaVersion"
"""Key of the schema version in the root layer's customLayerData."""
ROLE_ATTR = "hemosuction:role"
"""Custom string attribute that gives a prim its part in the scene."""
ROLES = (
    "tissue", "obstacle", "solid", "emitter", "suction", "flowEnd", "flowMiddle", "fixedEmission", "endToEmitPath",
    "camera",
)
"""Every role value the schema knows."""
LENGTH_LIMIT = 1e5
"""Largest magnitude of a coordinate or length after conversion [cm] (1 km): the solver's float32 positions
still resolve 0.01 cm there, and a larger value is a unit mistake (or an overflow waiting to happen)."""
MAX_PARTICLES = 10_000_000
"""Largest ``maxParticles`` (a per-world particle buffer of ~1 GB; the benchmarks' own ceiling)."""

ROTATION_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation that maps Z-up stage coordinates to the internal Y-up frame: (x, y, z) -> (x, z, −y), det = +1."""

_FLOAT = ("float", "double", "half")
_FLOAT2 = ("GfVec2f", "GfVec2d", "GfVec2h")
_FLOAT3 = ("GfVec3f", "GfVec3d", "GfVec3h")
_INT = ("int", "int64", "unsigned int", "unsigned long", "long")
_INT2 = ("GfVec2i",)


def scene_error(file: str, prim: str, attribute: str, problem: str) -> SceneError:
    """The one message format: ``FILE: <PRIM> ATTRIBUTE: problem``."""
    return SceneError(f"{file}: <{prim}> {attribute}: {problem}")


def _tf_reason(exc) -> str:
    """The reasons in a pxr ``Tf.ErrorException`` without its C++ locations (its last 300 characters if none)."""
    # pxr's text is "Error in 'Function' at line N in file F : 'what went wrong'", one per error.
    reasons = re.findall(r" : '(.*?)'\s*(?=Error in|$)", str(exc), flags=re.S)
    text = "; ".join(" ".join(r.split()) for r in reasons) or " ".join(str(exc).split())[-300:]
    # the parser's C++ names ("matching pxrInternal_v0_26_11__pxrReserved__::Sdf_TextFileFormatParser::TupleValueClose
    # at ''") say only what it expected next: "(expected a tuple's close, at the end of the file)"
    def expected(m) -> str:
        words = re.sub(r"(?<=[a-z])(?=[A-Z])", " ", m.group(1)).lower()
        where = "the end of the file (is it cut short?)" if m.group(2) == "" else repr(m.group(2))
        return f": expected {words}, at {where}"

    return re.sub(r" matching pxrInternal_[A-Za-z0-9_]+::(?:Sdf_)?[A-Za-z]+::([A-Za-z]+) at '([^']*)'", expected, text)


def import_pxr() -> None:
    """Import USD's Python modules (pxr) with Ctrl-C held back until they are loaded; every reader and writer of a
    stage calls this first. pxr's C++ loader imports the modules a library needs, and an interrupt during one of
    those imports is printed ("Error loading lib sdf's module"), dropped, and leaves that module half made (later
    calls fail with "No to_python converter"): a Ctrl-C in the first second or two of a command was lost and broke
    USD. Held back (on the main thread: SIGINT's handler records it meanwhile), it is handed to the handler that was
    there right after the import: a KeyboardInterrupt, or the command line's own."""
    import signal
    import sys
    import threading

    if "pxr.UsdGeom" in sys.modules:
        return
    if threading.current_thread() is not threading.main_thread():
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt  # noqa: F401
        return
    came = []
    handler = signal.signal(signal.SIGINT, lambda signum, frame: came.append(frame))
    try:
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt  # noqa: F401
    finally:
        signal.signal(signal.SIGINT, handler)
    if came:
        if callable(handler):
            handler(signal.SIGINT, came[0])
        elif handler != signal.SIG_IGN:
            raise KeyboardInterrupt


def _type_name(value) -> str:
    """The USD type name of a value as read (``float[]``, ``bool``…), for messages."""
    from pxr import Sdf

    return str(Sdf.GetValueTypeNameForValue(value)) or type(value).__name__  # "" for a type pxr does not name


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
                near = _near_misses(prim, name)
                hint = f"; the prim has {' and '.join(near)}: misspelt?" if near else ""
                raise scene_error(self.file, path, name, f"missing (required, of type {kind_name}){hint}")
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
        value = self.raw(prim, name, _FLOAT + _INT, "float", required=required)  # an int reads as a float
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
    holes = reader.array(prim, "holeIndices", "int")
    if holes is not None and len(holes):  # faces USD leaves out of the surface: so does the loader
        if holes.min() < 0 or holes.max() >= len(counts):
            raise scene_error(file, path, "holeIndices", f"an index is outside the {len(counts)} faces")
        keep = np.ones(len(counts), dtype=bool)
        keep[holes] = False
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        indices = np.concatenate([indices[s : s + c] for s, c, k in zip(starts, counts, keep) if k] or
                                 [np.zeros(0, dtype=indices.dtype)])
        counts = counts[keep]
    world, mirrored = reader.world_points(prim, local)
    if mirrored != (orientation == "leftHanded"):  # reverse every polygon so that counter-clockwise faces outward
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        indices = np.concatenate([indices[s : s + c][::-1] for s, c in zip(starts, counts)])
    return MeshPart(prim_path=path, role=role, vertices=world, face_counts=counts, face_indices=indices)


ATTRIBUTES = {
    "emitter": ("hemosuction:emitter:direction", "hemosuction:emitter:rate", "hemosuction:emitter:speed",
                "hemosuction:emitter:maxParticles", "hemosuction:emitter:width"),
    "suction": ("hemosuction:suction:strength", "hemosuction:suction:sigma", "hemosuction:suction:yGoal",
                "hemosuction:suction:height", "hemosuction:toolMin", "hemosuction:toolMax"),
    "camera": ("hemosuction:camera:resolution",),
}
"""The ``hemosuction:`` attributes each role reads besides ``hemosuction:role`` (the others read none)."""
DOMAIN_ATTRIBUTES = ("hemosuction:domainMin", "hemosuction:domainMax")
"""What the default prim reads (whatever its role)."""


KNOWN_ATTRIBUTES = frozenset([ROLE_ATTR, *DOMAIN_ATTRIBUTES, *(a for names in ATTRIBUTES.values() for a in names)])
"""Every ``hemosuction:`` attribute some prim reads."""


def _closest(name: str, names: list[str], n: int = 1) -> list[str]:
    """Those of ``names`` that look like ``name`` (compared without the shared ``hemosuction:``; a namespace
    misspelt, ``hemosuciton:emitter:speed``, is compared whole)."""
    import difflib

    def likeness(other: str) -> float:
        a, b = name, other
        if a.startswith("hemosuction:") and b.startswith("hemosuction:"):
            a, b = a.removeprefix("hemosuction:"), b.removeprefix("hemosuction:")
        return difflib.SequenceMatcher(None, a, b).ratio()

    scored = sorted(((likeness(c), c) for c in names), key=lambda sc: -sc[0])
    return [c for score, c in scored if score >= 0.75][:n]


def _looks_ours(name: str) -> bool:
    """Whether an attribute's name is in the ``hemosuction:`` namespace, or in one spelt like it (a typo)."""
    import difflib

    space = name.split(":", 1)[0] if ":" in name else ""
    return space == "hemosuction" or (bool(space) and difflib.SequenceMatcher(None, space.lower(),
                                                                             "hemosuction").ratio() >= 0.8)


def _near_misses(prim, name: str) -> list[str]:
    """The prim's authored ``hemosuction:`` attributes (or ones whose namespace is spelt like it) that no role reads
    and that look like ``name``."""
    authored = [a.GetName() for a in prim.GetAuthoredAttributes()
                if _looks_ours(a.GetName()) and a.GetName() not in KNOWN_ATTRIBUTES]
    return _closest(name, authored, n=2)


def _unread_attribute_notes(file: str, prim, role: str | None) -> list[str]:
    """A warning for each ``hemosuction:`` attribute authored on ``prim`` (of ``role``; None: the default prim
    without a role) that the loader does not read there, naming where it belongs or the nearest one it reads."""
    if not prim:
        return []
    reads = {ROLE_ATTR, *ATTRIBUTES.get(role, ())} if role is not None else set()
    if prim.GetStage().GetDefaultPrim() == prim:
        reads |= set(DOMAIN_ATTRIBUTES)
    notes = []
    for attr in prim.GetAuthoredAttributes():
        name = attr.GetName()
        if not _looks_ours(name) or name in reads:
            continue
        close = _closest(name, sorted(reads))
        elsewhere = [r for r, names in ATTRIBUTES.items() if name in names]
        if elsewhere:
            why = f"it belongs on the {elsewhere[0]} prim"
        elif name in DOMAIN_ATTRIBUTES:
            why = "it belongs on the default prim"
        elif close:
            why = f"did you mean {close[0]}?"
        else:
            what = f"the {role} prim" if role else "the default prim"
            why = f"{what} reads " + (", ".join(sorted(reads)) if reads else "no hemosuction: attributes")
        notes.append(f"{file}: <{prim.GetPath()}> {name}: not read here, ignored ({why})")
    return notes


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


MAX_CAMERA_TILT = 80.0
"""The most a scene's camera may look away from straight down [degrees]."""
MIN_DOWNWARD_LOOK = math.cos(math.radians(MAX_CAMERA_TILT))


def _read_camera(reader: _StageReader, prim) -> CameraSpec:
    """A ``UsdGeom.Camera`` (role "camera") -> its pose in cm, Y up (OpenCV axes) and its field of view."""
    from pxr import UsdGeom

    path, file = str(prim.GetPath()), reader.file
    if not prim.IsA(UsdGeom.Camera):
        kind = prim.GetTypeName() or "typeless prim"
        raise scene_error(file, path, ROLE_ATTR, f'role "camera" needs a UsdGeom.Camera, got a {kind}')
    camera = UsdGeom.Camera(prim)
    projection = camera.GetProjectionAttr().Get(reader.time)
    if projection != UsdGeom.Tokens.perspective:
        raise scene_error(file, path, "projection", f'must be "perspective" (the camera is a pinhole), got '
                          f"{projection!r}")

    def positive(attr) -> float:
        value = attr.Get(reader.time)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise scene_error(file, path, attr.GetName(), f"must be a finite number > 0, got {value!r}")
        return float(value)

    focal = positive(camera.GetFocalLengthAttr())
    h_aperture = positive(camera.GetHorizontalApertureAttr())
    v_aperture = positive(camera.GetVerticalApertureAttr())
    for attr in (camera.GetHorizontalApertureOffsetAttr(), camera.GetVerticalApertureOffsetAttr()):
        value = attr.Get(reader.time)
        if value not in (None, 0, 0.0):
            raise scene_error(file, path, attr.GetName(), f"must be 0 (the principal point is the image's centre), "
                              f"got {value!r}")
    resolution = None
    size = reader.raw(prim, "hemosuction:camera:resolution", _INT2, "int2", required=False)
    if size is not None:
        resolution = (int(size[0]), int(size[1]))
        if not all(1 <= v <= MAX_IMAGE_SIDE for v in resolution):
            raise scene_error(file, path, "hemosuction:camera:resolution", f"(width, height) must each be in "
                              f"1..{MAX_IMAGE_SIDE} pixels, got {list(resolution)}")
    matrix = reader.world_matrix(prim)  # USD's row-vector convention: rows 0-2 are the local axes in the stage
    axes = matrix[:3, :3]
    lengths = np.linalg.norm(axes, axis=1)
    if not (lengths > 0).all():
        raise scene_error(file, path, "xformOpOrder", "the camera's world transform collapses an axis")
    unit = axes / lengths[:, None]
    if np.max(np.abs(unit @ unit.T - np.eye(3))) > 1e-4 or np.ptp(lengths) > 1e-4 * lengths.max():
        raise scene_error(file, path, "xformOpOrder", "the camera's world transform must be a rotation and a "
                          f"translation (a uniform scale is ignored); its axes have lengths {lengths.round(6).tolist()} "
                          f"and are {'not ' if np.max(np.abs(unit @ unit.T - np.eye(3))) > 1e-4 else ''}orthogonal")
    if np.linalg.det(unit) < 0:
        raise scene_error(file, path, "xformOpOrder", "the camera's world transform mirrors (det < 0)")
    x, y, z = (reader.rotation @ unit[k] for k in range(3))
    look = -z / np.linalg.norm(z)
    if look[1] > -MIN_DOWNWARD_LOOK + 1e-6:  # 80° itself is allowed
        tilt = math.degrees(math.acos(float(np.clip(-look[1], -1.0, 1.0))))
        raise scene_error(file, path, "xformOpOrder", f"the camera looks {tilt:.0f}° from straight down (its view "
                          f"direction is ({', '.join(f'{c + 0.0:.3g}' for c in look)}) in the scene's Y-up frame); "
                          f"an endoscope must look down into the cavity, at most {MAX_CAMERA_TILT:.0f}° from "
                          "vertical (its frames are read as the blood's thickness under each pixel)")
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = x, -y, -z  # USD camera (+y up, looks along −z) -> OpenCV axes
    pose[:3, 3] = reader.world_translation(prim)
    return CameraSpec(prim_path=path, pose=pose, tan_half_x=h_aperture / (2.0 * focal),
                      tan_half_y=v_aperture / (2.0 * focal), resolution=resolution)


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
    """Open a stage with USD's own diagnostics caught (none reach the terminal): (stage, what USD warned of)."""
    import_pxr()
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
    with Tf.DiagnosticTrap() as trap:
        try:
            stage = Usd.Stage.Open(file, Usd.Stage.LoadAll)
        except Tf.ErrorException as exc:
            trap.Clear()
            suffix = path.suffix.lower()
            if path.stat().st_size == 0:
                hint = " (the file is empty: a stage holds at least its '#usda 1.0' header)"
            elif suffix in (".usda", ".usdc") and not _holds_its_suffix(path, suffix):
                hint = " (.usda is text and .usdc binary: does the suffix match what the file holds?)"
            elif suffix in (".usda", ".usdc"):
                hint = ""  # a text layer with an error in it, or a damaged binary one: USD's reason says where
            elif suffix not in (".usd", ".usdz"):
                hint = (" (a USD stage is named .usda (text), .usdc (binary), .usd (either) or .usdz; "
                        + (f"this one {path.suffix})" if path.suffix else "this one has no suffix)"))
            else:
                hint = ""
            raise SceneError(f"{file}: not a readable USD stage: {_tf_reason(exc)}{hint}") from None
        noted = [" ".join(str(d.commentary).split()) for d in trap.GetWarnings()]
        trap.Clear()  # reported below, in the loader's words
    if stage is None:
        raise SceneError(f"{file}: not a readable USD stage")
    return stage, noted


def _holds_its_suffix(path, suffix: str) -> bool:
    """Whether the file starts as its suffix says: ``#usda`` for a text layer, ``PXR-USDC`` for a binary one."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError:
        return True  # nothing to say about its content
    return head.startswith(b"#usda") if suffix == ".usda" else head.startswith(b"PXR-USDC")


def _arc(error) -> str:
    """The composition arc a Pcp error is about, as the stage's metadata names it."""
    kind = str(error.errorType).rsplit("_", 1)[-1]
    text = str(error)
    if "Sublayer" in kind:
        return "subLayers"
    if "payload" in text:
        return "payload"
    if "reference" in text:
        return "references"
    if "inherit" in text:
        return "inherits"
    if "specialize" in text:
        return "specializes"
    if "variant" in text.lower():
        return "variantSets"
    return "composition"


def composition_problems(stage, file: str) -> list[str]:
    """Every error USD met while composing ``stage`` (a sublayer or a referenced or payloaded asset that could not
    be opened, an arc cycle, …), each as ``FILE: <PRIM> ARC: what USD says``, with USD's session-layer noise
    removed."""
    problems = []
    for error in stage.GetCompositionErrors():
        site = error.rootSite
        prim = str(site.path) if site is not None else "/"
        text = re.sub(r",@anon:[^@]*@", "", " ".join(str(error).split()))
        text = re.sub(r"^In <[^>]*>: ", "", text)
        problems.append(f"{file}: <{prim}> {_arc(error)}: {text}")
    return problems


def used_layers(stage) -> list[str]:
    """The layer files a stage composed, the root layer first (anonymous layers left out), as absolute paths."""
    root = stage.GetRootLayer()
    out = [root.realPath or root.identifier]
    for layer in stage.GetUsedLayers():
        if layer.anonymous or layer == root or layer == stage.GetSessionLayer():
            continue
        path = layer.realPath or layer.identifier
        if path not in out:
            out.append(path)
    return out


def _layer_unit_notes(stage) -> list[str]:
    """A warning for each layer the stage composes whose own metersPerUnit or upAxis differs from the root
    layer's: USD does not rescale a referenced or sublayered layer, so its points are read in the root's units."""
    root = stage.GetRootLayer()

    def info(layer, key):
        return layer.pseudoRoot.GetInfo(key) if layer.pseudoRoot.HasInfo(key) else None

    notes = []
    for layer in stage.GetUsedLayers():
        if layer.anonymous or layer == root or layer == stage.GetSessionLayer():
            continue
        for key in ("metersPerUnit", "upAxis"):
            mine, theirs = info(root, key), info(layer, key)
            if theirs is not None and theirs != mine:
                stage_value = repr(mine) if mine is not None else "unset (0.01: cm)" if key == "metersPerUnit" \
                    else 'unset ("Y")'
                notes.append(f"the layer {layer.realPath or layer.identifier} has {key} = {theirs!r}, the stage "
                             f"{stage_value}; USD does not convert a composed layer: its values are read in the "
                             "stage's units and axes, so the prim that brings it in must scale or turn it (or export "
                             "it in the stage's units)")
    return notes


def _animation_notes(stage, paths: list[str]) -> list[str]:
    """One warning if what the scene reads (the role prims and the transforms above them) is animated: a scene is
    one still pose, read at each value's earliest time sample."""
    seen: set[str] = set()
    for path in paths:
        prim = stage.GetPrimAtPath(path)
        while prim and not prim.IsPseudoRoot():
            if str(prim.GetPath()) not in seen:
                seen.add(str(prim.GetPath()))
                for attr in prim.GetAuthoredAttributes():
                    times = attr.GetTimeSamples()
                    if len(times) > 1:
                        return [f"<{prim.GetPath()}> {attr.GetName()} is animated ({len(times)} time samples, "
                                f"{times[0]:g} … {times[-1]:g}): a scene is one still pose, so every value is read "
                                f"at its earliest time sample ({times[0]:g} here)"]
            prim = prim.GetParent()
    return []


def read_description(stage, file: str, name: str) -> SceneDescription:
    """Read a schema-v1 stage into a description in cm, Y up (no union, no defaults yet)."""
    from pxr import Usd, UsdGeom

    data = stage.GetRootLayer().customLayerData
    version = data.get(SCHEMA_KEY)
    where = (file, "/", f'customLayerData["{SCHEMA_KEY}"]')
    if version is None:
        near = _closest(SCHEMA_KEY, [str(k) for k in data], n=1)
        hint = f'; the layer has "{near[0]}": misspelt?' if near else ""
        raise scene_error(*where, f"missing from the root layer (this loader reads schema version {SCHEMA_VERSION})"
                          + hint)
    if isinstance(version, bool) or not isinstance(version, int) or version != SCHEMA_VERSION:
        raise scene_error(*where, f"is {version!r}; this loader reads schema version {SCHEMA_VERSION} (an int)")
    reader = _StageReader(stage, file)

    meshes: list[MeshPart] = []
    solids: list[MeshPart] = []
    paths: list[np.ndarray] = []
    path_prims: list[str] = []
    cameras: list = []
    points: dict[str, list] = {role: [] for role in ("emitter", "suction", "flowEnd", "flowMiddle", "fixedEmission")}
    unassigned_cameras: list[str] = []
    unassigned_meshes: list[str] = []  # Mesh prims without a role: they do not collide
    role_typos: list[str] = []  # "<prim> name = value" of look-alikes of hemosuction:role on prims without it
    strays: list = []  # prims without a role (and not the default prim) that carry hemosuction: attributes
    default = stage.GetDefaultPrim()
    for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        attr = prim.GetAttribute(ROLE_ATTR)
        if not attr or not attr.HasAuthoredValue():
            if prim.IsA(UsdGeom.Camera):
                unassigned_cameras.append(str(prim.GetPath()))
            if prim.IsA(UsdGeom.Mesh):
                unassigned_meshes.append(str(prim.GetPath()))
            typos = _near_misses(prim, ROLE_ATTR)
            for typo in typos:
                role_typos.append(f"<{prim.GetPath()}> {typo} = {prim.GetAttribute(typo).Get()!r}")
            if prim != default:
                strays += [(prim, a.GetName()) for a in prim.GetAuthoredAttributes()
                           if a.GetName().startswith("hemosuction:") and a.GetName() not in typos]
            continue
        role = reader.raw(prim, ROLE_ATTR, ("string", "TfToken"), "string", required=True)  # (DCCs write tokens)
        if role not in ROLES:
            import difflib

            known = ", ".join(ROLES)
            near = [r for r in ROLES if r.lower() == str(role).lower()] or difflib.get_close_matches(str(role), ROLES, 1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise scene_error(file, str(prim.GetPath()), ROLE_ATTR, f"unknown role {role!r}{hint} (known: {known})")
        if role in ("tissue", "obstacle"):
            meshes.append(_read_mesh(reader, prim, role))
        elif role == "solid":
            solids.append(_read_mesh(reader, prim, role))
        elif role == "camera":
            cameras.append(prim)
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
    if len(cameras) > 1:
        raise scene_error(file, str(cameras[1].GetPath()), ROLE_ATTR, f'a second prim with role "camera" (the first '
                          f'is <{cameras[0].GetPath()}>); a scene has at most one')
    if all(m.role != "tissue" for m in meshes):
        raise scene_error(file, "/", ROLE_ATTR, 'no Mesh prim has role "tissue" (a scene needs at least one)')
    emitters, suctions = points["emitter"], points["suction"]
    typo = f"; misspelt? {', '.join(role_typos)}" if role_typos else ""
    if not emitters:
        raise scene_error(file, "/", ROLE_ATTR, f'no Xform has role "emitter" (a scene needs exactly one){typo}')
    if not suctions:
        raise scene_error(file, "/", ROLE_ATTR, f'no Xform has role "suction" (a scene needs exactly one){typo}')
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
    notes = []
    # A misspelt optional attribute would be ignored without a word: every hemosuction: attribute a prim of a role
    # (or the default prim) does not read is named, with the nearest one it does read.
    for role, prims in (("emitter", emitters), ("suction", suctions), ("camera", cameras),
                        *((r, points[r]) for r in ("flowEnd", "flowMiddle", "fixedEmission"))):
        for prim in prims:
            notes += _unread_attribute_notes(file, prim, role)
    for part in meshes + solids:
        notes += _unread_attribute_notes(file, stage.GetPrimAtPath(part.prim_path), part.role)
    for path in dict.fromkeys(path_prims):
        notes += _unread_attribute_notes(file, stage.GetPrimAtPath(path), "endToEmitPath")
    if default_prim and not default_prim.GetAttribute(ROLE_ATTR):
        notes += _unread_attribute_notes(file, default_prim, None)
    notes += [f"{file}: {t}: not {ROLE_ATTR}, so the prim takes no part (misspelt?)" for t in role_typos]
    for prim, attr_name in strays:  # e.g. a domain box on a prim the stage does not name as its default prim
        if attr_name in DOMAIN_ATTRIBUTES:
            why = ("the domain box is read from the stage's default prim, "
                   + (f"which is <{default.GetPath()}>" if default else "and the stage names none")
                   + f'; set defaultPrim = "{prim.GetName()}" in the layer\'s metadata or move the box there')
        else:
            why = f"the prim has no {ROLE_ATTR}, so it takes no part"
        notes.append(f"{file}: <{prim.GetPath()}> {attr_name}: not read here, ignored ({why})")
    refusal_notes = []
    if unassigned_meshes:  # a wall whose role was left out (or misspelt) would be open air without a word; and a
        # refusal that follows from it (no tissue under the bleed) says so too
        more = f" and {len(unassigned_meshes) - 1} more" if len(unassigned_meshes) > 1 else ""
        refusal_notes.append(f"<{unassigned_meshes[0]}>{more}: a UsdGeom.Mesh without {ROLE_ATTR}, so it takes no "
                             'part: it is no wall and the blood passes through it (give it role "tissue" or '
                             '"obstacle" to make it collide)')
    refusal_notes += _layer_unit_notes(stage) + _animation_notes(
        stage, [m.prim_path for m in meshes + solids] + [str(p.GetPath()) for ps in points.values() for p in ps]
        + [str(c.GetPath()) for c in cameras] + path_prims)
    notes += [f"{file}: {n}" for n in refusal_notes]
    for part in meshes + solids:
        scheme = UsdGeom.Mesh(stage.GetPrimAtPath(part.prim_path)).GetSubdivisionSchemeAttr()
        if scheme.HasAuthoredValue() and scheme.Get() != "none":
            notes.append(f'{file}: <{part.prim_path}> subdivisionScheme = "{scheme.Get()}": not applied; its points '
                         'as they stand (the control cage) are the surface that collides (author "none", or export '
                         "the subdivided mesh)")
    if not stage.HasAuthoredMetadata("upAxis"):  # USD's fallback is Y; most CAD and Blender exports are Z up
        notes.append(f'{file}: upAxis is not authored, so the stage is read Y up (USD\'s fallback); a cavity modelled '
                     'Z up (as Blender and most CAD tools export) then lies on its side, and the warnings after this '
                     'one may all follow from that: author upAxis = "Z", or "Y" to say that it is Y up')
    if not cameras and unassigned_cameras:
        notes.append(f"{file}: <{unassigned_cameras[0]}> is a UsdGeom.Camera without {ROLE_ATTR} = \"camera\", so it "
                     "is not the scene's camera; the scene looks straight down over the domain (give the prim the "
                     "role to use it)")
    return SceneDescription(
        name=name,
        warnings=notes,
        refusal_notes=refusal_notes,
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
        units_authored=bool(stage.HasAuthoredMetadata("metersPerUnit")),
        y_goal_authored=bool(suctions[0].GetAttribute("hemosuction:suction:yGoal").HasAuthoredValue()),
        source_up_axis=reader.up_axis,
        landmark_points=landmark_points,
        emitter_path=str(emitters[0].GetPath()),
        suction_path=str(suctions[0].GetPath()),
        default_prim_path=str(default_prim.GetPath()) if default_prim else "/",
        camera=_read_camera(reader, cameras[0]) if cameras else None,
    )


def describe(path: str | os.PathLike, *, name: str | None = None,
             allow_composition_errors: bool = False) -> SceneDescription:
    """What a schema-v1 USD stage states, in cm, Y up (before the union and the defaults); raises SceneError.

    ``name`` defaults to the file's stem. A stage that did not compose as written is refused with every problem
    named (``composition_problems``), unless ``allow_composition_errors``: then they go to ``warnings``. USD's own
    log lines never reach the terminal."""
    from pxr import Tf

    path = Path(path)
    stage, noted = _open_stage(path)
    problems = composition_problems(stage, str(path))
    if problems and not allow_composition_errors:
        raise SceneError("\n".join(problems) + "\n(USD could not compose the stage as written; "
                         "--allow-composition-errors, or load(allow_composition_errors=True), loads it as composed)")
    with Tf.DiagnosticTrap() as trap:
        try:
            description = read_description(stage, str(path), name or path.stem)
        except Tf.ErrorException as exc:  # anything pxr itself trips over, still without its traceback
            detail = " ".join(str(exc).split())[-300:]
            raise SceneError(f"{path}: USD could not read the stage: {detail}") from None
        finally:
            noted += [" ".join(str(d.commentary).split()) for d in trap.GetWarnings()]
            trap.Clear()
    described = {p.split(": ", 2)[-1] for p in problems}
    description.warnings = problems + [f"{path}: USD: {n}" for n in noted if not any(d in n for d in described)] \
        + description.warnings
    description.layers = used_layers(stage)
    return description
