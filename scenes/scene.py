"""The in-memory scene: what a USD stage (schema v1, DESIGN §6) describes, in the internal frame.

Every length is in centimetres, every frame is Y-up (x–z is the horizontal plane), whatever the source stage
used; ``scenes.usd`` does the conversion. Arrays are ``numpy`` float64 / int64. A :class:`SceneDescription`
(with its :class:`MeshPart` meshes) is what a stage states before ``scenes.build`` unites and completes it.
"""

from __future__ import annotations

import hashlib
import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera, CameraSpec


class SceneError(ValueError):
    """A scene that cannot be used; the message names the file, the prim and the attribute."""


def solid_hash(vertices, triangles) -> str:
    """A short fingerprint of a collision solid exactly as the simulation gets it (float32 points, int32
    triangles, in their order): 12 hex digits of SHA-256. Two solids with one hash are the same walls bit for bit;
    a boolean library that re-triangulates them changes it."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(np.asarray(vertices).reshape(-1, 3), dtype="<f4").tobytes())
    digest.update(np.ascontiguousarray(np.asarray(triangles).reshape(-1, 3), dtype="<i4").tobytes())
    return digest.hexdigest()[:12]


def _whole(value) -> bool:
    """A count: a real number without a fraction (240.7 particles is no setting; not a bool, not a string)."""
    return (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
            and float(value).is_integer())


@dataclass(kw_only=True)
class EmitterSpec:
    """A bleed point: where, which way and how fast new blood particles enter the cavity.

    The one description of an emitter from the stage to the kernel: ``scenes`` reads it, ``pbf.Model`` holds one
    per world and turns it into the kernels' ``EmitterData`` (``pbf.emitter_data``), which counts what it emitted
    (nothing on the host does)."""

    position: np.ndarray
    """Bleed point, the centre of the jet's row of new particles [cm], shape (3,)."""
    direction: np.ndarray
    """Unit jet direction in the world frame, shape (3,)."""
    rate: float = 1.0
    """Mean emission rate [particles / step]."""
    speed: float = 5.0
    """Jet speed of a new particle [cm/s]."""
    max_particles: int = 500
    """Most particles this emitter ever emits (the simulation's particle capacity per world)."""
    width: float = 1.0
    """Spread of a row of new particles across the jet, perpendicular to it in the horizontal plane [cm]."""
    count_across: int = 3
    """Particles per row across the jet; a row is emitted every ``count_across / rate`` steps."""
    start_step: float = 0
    """Simulation step of the first row [steps]: a whole step in a scene; fractional where a running bleed's
    schedule was re-anchored to a new rate (``mpc.correction.with_rate``), so that it keeps its phase."""

    def __post_init__(self) -> None:
        self.position = np.asarray(self.position, dtype=float)
        self.direction = np.asarray(self.direction, dtype=float)
        for name in ("rate", "speed", "width", "start_step", "max_particles", "count_across"):
            value = getattr(self, name)  # numbers must be numbers (not strings, None or bools)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"EmitterSpec.{name} = {value!r} must be a number")
        checks = {
            "position": self.position.shape == (3,) and bool(np.isfinite(self.position).all()),
            "direction": self.direction.shape == (3,) and bool(np.isfinite(self.direction).all())
            and float(np.linalg.norm(self.direction)) >= 1e-9,
            "rate": math.isfinite(self.rate) and self.rate > 0,
            "speed": math.isfinite(self.speed) and self.speed >= 0,
            "max_particles": _whole(self.max_particles) and self.max_particles >= 1,
            "width": math.isfinite(self.width) and self.width >= 0,
            "count_across": _whole(self.count_across) and self.count_across >= 1,
            "start_step": math.isfinite(self.start_step),
        }
        for name, ok in checks.items():
            if not ok:
                whole = " (a whole number >= 1)" if name in ("max_particles", "count_across") else ""
                raise ValueError(f"EmitterSpec.{name} = {getattr(self, name)!r} is out of range{whole}")
        self.max_particles, self.count_across = int(self.max_particles), int(self.count_across)

    @property
    def period(self) -> float:
        """Steps between two rows [steps]."""
        return self.count_across / self.rate

    def row_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """The jet's velocity [cm/s] and the spacing vector of a row [cm]: horizontal and perpendicular to the jet
        (along x for a vertical jet); slot k of a row starts at ``position + spacing · (k − (count_across − 1) / 2)``.
        """
        d = np.asarray(self.direction, dtype=float)
        d = d / np.linalg.norm(d)
        side = np.cross(d, [0.0, 1.0, 0.0])
        if np.linalg.norm(side) < 1e-6:  # a vertical jet: spread along x
            side = np.array([1.0, 0.0, 0.0])
        side = side / np.linalg.norm(side)
        spacing = float(self.width) / (self.count_across - 1) if self.count_across > 1 else 0.0
        return d * float(self.speed), side * spacing


@dataclass(kw_only=True)
class SuctionSpec:
    """The suction tool: its start, its strength and the height above which blood counts as removed."""

    start: np.ndarray
    """Nozzle tip start position [cm], shape (3,)."""
    strength: float = 100.0
    """Lift strength K of the Gaussian displacement field [cm³ / step] (paper §III-B)."""
    sigma: np.ndarray = field(default_factory=lambda: np.array([np.sqrt(0.5), np.sqrt(0.5)]))
    """Standard deviations (σx, σz) of the Gaussian lift [cm], shape (2,)."""
    y_goal: float = 9.0
    """Height at which a lifted particle counts as removed and leaves the simulation [cm]."""
    height: float = 5.0
    """Length of the tool's column above the nozzle tip [cm] (drawn, and kept out of the tissue)."""


@dataclass(kw_only=True)
class Landmarks:
    """Points that the handcrafted baselines use (DESIGN §3b, §6)."""

    flow_ends: list[np.ndarray] = field(default_factory=list)
    """Where the blood's flow ends, one (3,) point each [cm]; a baseline that uses the end averages over them."""
    flow_middle: np.ndarray | None = None
    """The middle of the blood's flow [cm], shape (3,), or None."""
    end_to_emit_paths: list[np.ndarray] = field(default_factory=list)
    """Polylines from a flow end to the emitter, each (k, 3) [cm]; empty: straight from end to emitter."""
    fixed_emission: np.ndarray | None = None
    """Where the fixed-at-emission baseline holds the nozzle [cm], shape (3,); ``build.build_scene`` fills it in
    (from a ``fixedEmission`` Xform, else the emitter's position lowered to the tool's lowest height)."""


@dataclass(kw_only=True)
class Scene:
    """A cavity, its bleed, the suction tool and the landmarks, in cm, Y-up."""

    name: str
    """Short name (the built-in name, or the file's stem)."""
    tissue_vertices: np.ndarray
    """Vertices of the watertight collision solid (tissue ∪ obstacles) [cm], shape (V, 3)."""
    tissue_triangles: np.ndarray
    """Triangles of the collision solid, outward-facing (counter-clockwise seen from outside), shape (T, 3)."""
    emitter: EmitterSpec
    """The bleed."""
    suction: SuctionSpec
    """The suction tool."""
    domain_min: np.ndarray
    """Lower corner of the simulation box [cm], shape (3,)."""
    domain_max: np.ndarray
    """Upper corner of the simulation box [cm], shape (3,)."""
    tool_min: np.ndarray
    """Lower corner of the box the nozzle tip must stay in [cm], shape (3,); its y is the lowest tip height."""
    tool_max: np.ndarray
    """Upper corner of the box the nozzle tip must stay in [cm], shape (3,)."""
    obstacle_boxes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    """Axis-aligned bounds (min, max) of each obstacle prim [cm]; the nozzle stays out of them (inflated)."""
    landmarks: Landmarks = field(default_factory=Landmarks)
    """Landmarks for the baselines."""
    source: str | None = None
    """Path of the USD file it came from, or None for a scene built in code."""
    source_meters_per_unit: float = 0.01
    """``metersPerUnit`` of the source stage (0.01: centimetres)."""
    source_up_axis: str = "Y"
    """Up axis of the source stage ("Y" or "Z")."""
    layers: list[str] = field(default_factory=list)
    """The layer files the stage composed (its root layer first), as absolute paths; empty for a scene built in
    code."""
    warnings: list[str] = field(default_factory=list)
    """What USD reported while composing the stage and was let through (``allow_composition_errors``), and what the
    loader took to be a mistake but could read (a ``UsdGeom.Camera`` without the camera role)."""
    camera: Camera | None = None
    """The stage's own endoscope camera (role ``"camera"``), its image size settled, or None: the scene then has
    ``scenes.default_camera`` (``scenes.scene_camera`` gives whichever it has)."""
    camera_resolution: tuple[int, int] | None = None
    """The image size the stage states for its camera (``hemosuction:camera:resolution``: width, height [pixels]),
    or None (no camera, or one whose size was chosen for it): ``hemosuction render`` keeps a stated size."""

    @property
    def solid_hash(self) -> str:
        """Fingerprint of the collision solid (``solid_hash``): printed in summaries and written to run records,
        so that a changed solid is visible."""
        return solid_hash(self.tissue_vertices, self.tissue_triangles)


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
    units_authored: bool = True
    """Whether the source stage authors its ``metersPerUnit`` (else USD's fallback, cm, applies)."""
    y_goal_authored: bool = True
    """Whether the suction prim authors ``hemosuction:suction:yGoal`` (else the default, 9 cm, applies)."""
    layers: list[str] = field(default_factory=list)
    """The layer files the stage composed, its root layer first (absolute paths)."""
    warnings: list[str] = field(default_factory=list)
    """Composition problems let through (``allow_composition_errors``), in the loader's message format."""
    refusal_notes: list[str] = field(default_factory=list)
    """What may explain a box or point that does not fit, added to a refusal (also among ``warnings``): composed
    layers whose units or up axis differ from the stage's, and animation read at its earliest time sample."""
    landmark_points: list[tuple[str, str, np.ndarray]] = field(default_factory=list)
    """Every landmark's points for the checks' messages: (prim path, attribute, points [cm] (k, 3))."""
    emitter_path: str = "/Emitter"
    """Prim path of the emitter (for messages)."""
    suction_path: str = "/Suction"
    """Prim path of the suction tool (for messages)."""
    default_prim_path: str = "/"
    """Prim path of the default prim (for messages about the domain)."""
    camera: CameraSpec | None = None
    """The stage's camera (role ``"camera"``), or None."""
