"""Procedural cavities: scene stages (USD, schema v1) drawn from a seed, and the named suites built from them.

``generate_cavity(kind, seed)`` draws one cavity from ``numpy.random.default_rng([k, seed])`` (k the kind's index
in :data:`KINDS`, so that the kinds' streams for one seed are independent) and returns its
:class:`SceneDescription` (cm, Y up, like ``scenes.author``'s built-ins), its tissue and obstacle meshes and their
union as the role ``"solid"`` mesh (``geometry.closed_solid`` and ``geometry.union_solids``, as the shipped
built-ins carry it, so that a written stage's walls are data that no manifold3d release changes).
``write_cavity(kind, seed, path, meters_per_unit=…, up_axis=…)`` writes it through ``author.build_stage`` in any
units and either up axis, atomically; ``SUITES["standard"]`` names 24 fixed cavities (``trough-01`` … ``pools-06``),
``suite_stages(name)`` lists them and ``write_suite(name, folder)`` writes one ``.usda`` each.

Kinds (``KINDS``), every length in cm before the stage's units are applied:

* ``trough``: a rounded rectangle 9–14 × 5–8, its floor sloping 1–5 % along its length (and ±1 % across), a
  tissue ridge 0.4–0.9 high across it (tilted up to ±20°), running from wall to wall or leaving a 1.5–3 gap at one
  side; the rim 2.2–3.2 above the floor's high end; the bleed upstream of the ridge (on the high end's wall or a
  side wall), the flow's end at the low end (past the ridge, through its gap if it has one).
* ``bowl``: an elliptical basin (semi-axes 3–6.5) whose floor rises 0.6–1.6 toward its wall, the rim 2.4–3.5
  above the floor's edge, with up to two pockets (dimples 0.3–0.6 deep) and up to two square pillars (obstacles
  0.8–1.4 wide, standing 0.2–1 above the rim); the bleed anywhere on its wall, the flow's end at its lowest point
  (away from the pillars).
* ``channel``: a channel 2.2–3 wide with rounded closed ends, L-, U- or T-shaped (by ``seed % 3``: 0 L, 1 U, 2 T),
  its arms 4–12 long, sloping 0–3 % away from the bleed's end, the rim 2.4–3.2 above the floor there; the bleed at
  or near one closed end, the flow's ends at the others.
* ``pools``: two or three round pools (radius 2.6–3.6 for two, 2.2–3 for three; floors rising 0.3–0.8 toward their
  walls) in a chain (turning 60–120° at the middle pool), joined by shallow passes 1–2 long and 1.2–2 wide whose
  floors lie 0.5–1 above the pools' bottoms, the rim 1.5–2.2 above the highest pass or pool edge; the bleed on the
  first pool's wall, the flow's ends at the other pools' bottoms.

Every cavity fits in 17 × 17, holds at least 143 cm³ below its rim (500 particles at :data:`PARTICLES_PER_CM3`),
and is turned by a drawn multiple of 90° about y (its corner at the origin). The tissue is one height-field solid
(a floor grid of about :data:`GRID_SPACING`, quarter-circle fillets of radius 0.4–0.8 between floor and walls, walls
:data:`WALL_MARGIN` thick at the rim) over y = 0, its lowest floor point at y = :data:`FLOOR_BASE`. The bleed sits
on a wall 0.3–2 above the floor there and at least 1 below the rim, :data:`BLEED_OFFSET` off the wall, jetting into
the cavity (turned up to 35° sideways, tilted between 35° down and 5° up) at 3.5–8 cm/s, 1–2 particles a step (at
most ``speed / 3.2``), 1 cm wide (3 across 0.5 apart, as the built-ins); ``maxParticles`` is 500 per particle a step
(500–1000), so the bleed goes on through a 200-step warm-up and 300 control steps.

Guarantees, by construction and checked before a cavity is returned (a draw that fails a check is drawn again
from the same generator, so a seed always gives the same cavity):

* it builds: ``build.build_scene`` accepts it (schema, watertight solid, ``build.check_placement``: the bleed in
  the fluid, not above the rim, tissue below it, the tool box within reach), so ``scene validate`` passes;
* the bleed lies outside the solid, at least 1 below the rim, jetting into the cavity, and the cavity holds every
  particle the bleed can ever emit (``maxParticles`` ≤ :data:`PARTICLES_PER_CM3` × its volume below the rim), so
  the blood stays in it and pools below y_goal during the warm-up (and after, whatever the policy does);
* the tool box (``hemosuction:toolMin/toolMax``) spans the cavity's whole footprint in x–z and, in height, from
  the lowest floor point (the bottom of the pool) to y_goal (9), so wherever the blood pools lies inside it;
* the landmarks for every baseline: ``flowEnd`` (one per end), ``flowMiddle`` (the middle by arc length of the
  first ``endToEmitPath``), ``fixedEmission`` (0.5 in front of the bleed) and one ``endToEmitPath`` per flow end
  (inside the cavity, away from the pillars), all at the nozzle's lowest height; the nozzle starts at
  ``fixedEmission``.

Generating a seed twice gives byte-identical files. A draw depends on numpy's ``default_rng`` stream and, for the
stored solid, on manifold3d: another release may triangulate the union differently, but a written stage is data (the
loader uses its solid as it stands, uniting the meshes only to check it).
:data:`GENERATOR_VERSION` is written into each stage (``customLayerData["hemosuction:generator"]``) and changes
whenever a seed would draw another cavity.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .author import _float32, box_mesh, build_stage, export_layer
from .build import build_scene
from .geometry import _segment_distance, closed_solid, heights_below, signed_distance, signed_volume, union_solids
from .scene import EmitterSpec, Landmarks, MeshPart, Scene, SceneDescription, SceneError, SuctionSpec
from .usd import SCHEMA_KEY, SCHEMA_VERSION

KINDS = ("trough", "bowl", "channel", "pools")
"""The kinds of cavity ``generate_cavity`` draws."""
CHANNEL_SHAPES = ("L", "U", "T")
"""A channel's shape, by ``seed % 3``."""
GENERATOR_VERSION = 1
"""Version of the drawing: the same (kind, seed, version) is the same cavity."""
GENERATOR_KEY = "hemosuction:generator"
"""Key of the generator's record (kind, seed, version, what was drawn) in a stage's customLayerData."""
MAX_SEED = 2**31 - 1
"""Largest seed (stored as a 32-bit int in the stage)."""

GRID_SPACING = 0.3
"""Target spacing of the floor's height-field grid [cm] (the particles' radius)."""
WALL_MARGIN = 1.0
"""Tissue beyond the cavity's outline on every side: the walls' thickness at the rim [cm]."""
FLOOR_BASE = 1.0
"""Height of the lowest floor point [cm] (1 cm of tissue under it, as under the built-ins' floor)."""
WALL_BATTER = 0.4
"""Horizontal run of the steep wall between the top of a fillet and the rim [cm]."""
BLEED_OFFSET = 0.2
"""How far the bleed sits off its wall, in the fluid [cm] (the heatmap's wall emitters' offset)."""
BLEED_CLEARANCE = 1.0
"""Least height of the rim above the bleed [cm]."""
Y_GOAL = 9.0
"""Removal height y_goal [cm] (the built-ins')."""
PARTICLES_PER_CM3 = 3.5
"""Most particles the bleed may emit per cm³ of cavity below the rim. At the built-ins' 5 (500 particles in
101 cm³, and case 1 spills over its rim after 550 steps with the suction off) some pools spilled too; at 3.5 none
of the standard suite's cavities does in 550 steps with the suction off."""
PILLAR_CLEARANCE = 0.5
"""How far the flow's routes and landmarks keep from a pillar in x–z [cm]: the nozzle's inflation of an obstacle
(``mpc.ToolConstraints``)."""
MAX_ATTEMPTS = 200
"""Draws tried for one seed before ``generate_cavity`` gives up (no seed has needed more than a few)."""

SUITES: dict[str, tuple["CavitySpec", ...]] = {}
"""Named suites of fixed cavities (filled below): ``"standard"``, 24 cavities."""


@dataclass(frozen=True)
class CavitySpec:
    """One cavity of a suite: a stable name, what to draw, and the units and up axis its stage is written in."""

    name: str
    """Stable name, ``KIND-NN`` (e.g. ``trough-03``): the file's stem."""
    kind: str
    """One of :data:`KINDS`."""
    seed: int
    """Seed of the draw (``generate_cavity``)."""
    meters_per_unit: float = 0.01
    """The stage's ``metersPerUnit`` [m per stage unit] (0.01: cm)."""
    up_axis: str = "Y"
    """The stage's up axis, "Y" or "Z"."""

    def generate(self) -> "GeneratedCavity":
        """The cavity, in cm and Y up (``generate_cavity``)."""
        return generate_cavity(self.kind, self.seed, name=self.name)

    def write(self, folder: str | os.PathLike) -> Path:
        """Write the cavity's stage as ``folder/NAME.usda`` (atomically); returns the path."""
        return write_cavity(self.kind, self.seed, Path(folder) / f"{self.name}.usda",
                            meters_per_unit=self.meters_per_unit, up_axis=self.up_axis, name=self.name)


@dataclass
class GeneratedCavity:
    """A drawn cavity: the description a stage states (cm, Y up) and a record of what was drawn."""

    description: SceneDescription
    """Meshes (tissue, pillars), their united solid, bleed, suction tool, boxes and landmarks [cm, Y up]."""
    kind: str
    """One of :data:`KINDS`."""
    seed: int
    """The seed it was drawn from."""
    params: dict = field(default_factory=dict)
    """What was drawn (lengths in cm, speeds in cm/s), JSON-able: ``shape``, ``pools``, ``pillars``, …"""
    attempts: int = 1
    """Draws it took (the ones before failed a guarantee)."""

    def scene(self) -> Scene:
        """The cavity as a :class:`Scene` (``build.build_scene``), without writing a stage."""
        return build_scene(self.description)


class _Redraw(Exception):
    """A draw that breaks a guarantee; ``generate_cavity`` draws again."""


# ----------------------------------------------------------------------------------------------------------
# The height field: a grid over the tissue block's footprint, the surface as the lowest of the features'.
# ----------------------------------------------------------------------------------------------------------


class _Grid:
    """The floor grid over [0, lx] × [0, lz] [cm] (canonical frame, before the quarter turns)."""

    def __init__(self, lx: float, lz: float):
        self.lx, self.lz = float(lx), float(lz)
        self.nx, self.nz = max(2, math.ceil(lx / GRID_SPACING)), max(2, math.ceil(lz / GRID_SPACING))
        xs, zs = np.linspace(0.0, lx, self.nx + 1), np.linspace(0.0, lz, self.nz + 1)
        self.x, self.z = np.meshgrid(xs, zs, indexing="ij")
        self.points = np.stack([self.x, self.z], axis=-1)
        """Grid vertices (x, z) [cm], shape (nx + 1, nz + 1, 2)."""

    @property
    def cell_area(self) -> float:
        return (self.lx / self.nx) * (self.lz / self.nz)


def _wall(d: np.ndarray, floor: np.ndarray, rim: float, fillet: float) -> np.ndarray:
    """The surface height [cm] at signed distance ``d`` from a feature's outline (negative inside): the floor
    inside, a concave quarter circle of radius ``fillet`` up to the outline, then a steep wall (run
    :data:`WALL_BATTER`) to the rim."""
    t = np.clip(d + fillet, 0.0, fillet)
    rise = fillet - np.sqrt(np.maximum(fillet * fillet - t * t, 0.0))
    steep = np.clip(d / WALL_BATTER, 0.0, 1.0) * np.maximum(rim - floor - fillet, 0.0)
    return np.minimum(floor + rise + steep, rim)


def _capsule_distance(points: np.ndarray, a, b, radius: float) -> np.ndarray:
    """Signed distance [cm] from points (..., 2) to the capsule of ``radius`` around the segment a–b in x–z."""
    return _segment_distance(points, np.asarray(a, float), np.asarray(b, float)) - radius


def _rounded_rectangle_distance(points: np.ndarray, low, high, corner: float) -> np.ndarray:
    """Signed distance [cm] from points (..., 2) to the rectangle [low, high] in x–z with rounded corners."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    centre, half = (low + high) / 2.0, (high - low) / 2.0 - corner
    q = np.abs(points - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(np.max(q, axis=-1), 0.0) - corner


def _ellipse_distance(points: np.ndarray, centre, axes) -> np.ndarray:
    """Signed distance [cm] from points (..., 2) to an ellipse, to first order (exact on the outline)."""
    u = (points - np.asarray(centre, float)) / np.asarray(axes, float)
    f = (u * u).sum(axis=-1) - 1.0
    gradient = np.linalg.norm(2.0 * u / np.asarray(axes, float), axis=-1)
    return f / np.maximum(gradient, 1e-9)


def _heightfield_mesh(grid: _Grid, surface: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A watertight solid under a height field: the surface grid on top, four sides down to y = 0 and a bottom fan
    around its centre. Returns (vertices [cm] (V, 3), triangles (T, 3)), counter-clockwise seen from outside."""
    nx, nz = grid.nx, grid.nz
    top = np.stack([grid.x, surface, grid.z], axis=-1).reshape(-1, 3)
    index = np.arange((nx + 1) * (nz + 1)).reshape(nx + 1, nz + 1)
    p00, p10, p01, p11 = index[:-1, :-1], index[1:, :-1], index[:-1, 1:], index[1:, 1:]
    cells = [np.stack([p00, p01, p10], -1).reshape(-1, 3), np.stack([p10, p01, p11], -1).reshape(-1, 3)]
    # The boundary, counter-clockwise seen from above: along z = 0, x = lx, z = lz, x = 0.
    loop = np.concatenate([index[:, 0], index[-1, 1:], index[-2::-1, -1], index[0, -2:0:-1]])
    bottom = top[loop] * [1.0, 0.0, 1.0]
    centre = np.array([[grid.lx / 2.0, 0.0, grid.lz / 2.0]])
    vertices = np.concatenate([top, bottom, centre])
    below = len(top) + np.arange(len(loop))
    middle = len(top) + len(loop)
    after = np.roll(np.arange(len(loop)), -1)
    sides = [np.stack([loop, below[after], below], -1), np.stack([loop, loop[after], below[after]], -1)]
    fan = np.stack([np.full(len(loop), middle), below, below[after]], -1)
    return vertices, np.concatenate(cells + sides + [fan])


# ----------------------------------------------------------------------------------------------------------
# What every kind draws: the features, the bleed's wall, the flow's ends and routes (canonical frame).
# ----------------------------------------------------------------------------------------------------------


@dataclass
class _Layout:
    """A kind's drawing in the canonical frame [cm]: the surface, the walls the bleed may sit on, the flow."""

    grid: _Grid
    surface: np.ndarray
    """Heights at the grid vertices [cm] (before the shift that puts the lowest at ``FLOOR_BASE``)."""
    rim: float
    """Height of the tissue's top beyond the cavity [cm] (same frame as ``surface``)."""
    inside: np.ndarray
    """Signed distance of every grid vertex from the cavity's outline [cm], negative inside."""
    anchor: np.ndarray
    """Where on the outline the bleed's wall is (x, z) [cm]."""
    normal: np.ndarray
    """The wall's inward unit normal (x, z) there."""
    ends: list[np.ndarray | None]
    """Flow ends (x, z) [cm]; ``None`` entries are replaced by the lowest interior point."""
    routes: list[list[np.ndarray]]
    """Per flow end, the waypoints (x, z) between it and the bleed's foot (the end and the foot added later)."""
    pillars: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    """Pillars' footprints ((x0, z0), (x1, z1)) [cm]."""
    params: dict = field(default_factory=dict)


def _uniform(rng, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _trough(rng) -> _Layout:
    """A sloped rounded rectangle with a ridge across it (module docstring), long along x, its high end at x = 1."""
    length, width = _uniform(rng, 9.0, 14.0), _uniform(rng, 5.0, 8.0)
    corner, fillet = _uniform(rng, 0.6, 1.5), _uniform(rng, 0.4, 0.8)
    slope, cross = _uniform(rng, 0.01, 0.05), _uniform(rng, -0.01, 0.01)
    depth = _uniform(rng, 2.2, 3.2)
    m = WALL_MARGIN
    grid = _Grid(length + 2 * m, width + 2 * m)
    low, high = np.array([m, m]), np.array([m + length, m + width])
    zc = m + width / 2.0
    d = _rounded_rectangle_distance(grid.points, low, high, corner)
    floor = slope * (m + length - grid.x) + cross * (grid.z - zc)  # high at x = m, low at x = m + length
    # The ridge: a cosine bump across the trough, tilted, from wall to wall or leaving a gap at one side.
    ridge_x = m + length * _uniform(rng, 0.4, 0.65)
    tilt, ridge_height = math.radians(_uniform(rng, -20.0, 20.0)), _uniform(rng, 0.4, 0.9)
    ridge_half = _uniform(rng, 0.4, 0.8)
    gap = _uniform(rng, 1.5, 3.0) if rng.random() < 0.6 else 0.0
    gap_side = 1.0 if rng.random() < 0.5 else -1.0
    along = np.array([math.sin(tilt), math.cos(tilt)]) * gap_side  # toward the gap's side
    across = np.array([math.cos(tilt), -math.sin(tilt)])
    centre = np.array([ridge_x, zc])
    s = (grid.points - centre) @ across
    t = (grid.points - centre) @ along
    reach = width / 2.0 / math.cos(tilt) + 1.0  # past the walls
    end = reach if gap == 0.0 else width / 2.0 / math.cos(tilt) - gap
    q = np.where(t <= end, np.abs(s), np.hypot(s, t - end))
    floor = floor + ridge_height * 0.5 * (1.0 + np.cos(np.pi * np.clip(q / ridge_half, 0.0, 1.0)))
    rim = slope * length + abs(cross) * width / 2.0 + depth
    surface = _wall(d, floor, rim, fillet)
    # The bleed: upstream of the ridge, on the high end's wall or a side wall.
    upstream = ridge_x - ridge_half - width / 2.0 * abs(math.tan(tilt)) - 1.5
    if rng.random() < 0.5 or upstream < m + corner + 1.0:
        anchor = np.array([m, _uniform(rng, m + corner + 1.0, m + width - corner - 1.0)])
        normal = np.array([1.0, 0.0])
    else:
        side = 1.0 if rng.random() < 0.5 else -1.0
        anchor = np.array([_uniform(rng, m + corner + 1.0, upstream), zc - side * width / 2.0])
        normal = np.array([0.0, side])
    routes = [[centre + along * (end + gap / 2.0)]] if gap > 0.0 else [[]]
    params = {"length": length, "width": width, "slope": slope, "cross_slope": cross, "ridge_height": ridge_height,
              "ridge_gap": gap, "ridge_tilt_degrees": math.degrees(tilt)}
    return _Layout(grid=grid, surface=surface, rim=rim, inside=d, anchor=anchor, normal=normal, ends=[None],
                   routes=routes, params=params)


def _bowl(rng) -> _Layout:
    """An elliptical basin with pockets (dimples in the floor) and pillars (obstacle boxes)."""
    a = _uniform(rng, 3.5, 6.5)
    b = _uniform(rng, 3.0, min(a, 6.0))
    rise, fillet, depth = _uniform(rng, 0.6, 1.6), _uniform(rng, 0.4, 0.8), _uniform(rng, 2.4, 3.5)
    tilt = np.array([_uniform(rng, -0.02, 0.02), _uniform(rng, -0.02, 0.02)])
    m = WALL_MARGIN
    grid = _Grid(2 * a + 2 * m, 2 * b + 2 * m)
    centre, axes = np.array([m + a, m + b]), np.array([a, b])
    d = _ellipse_distance(grid.points, centre, axes)

    def bowl_floor(p):  # rising as the squared elliptic radius, tilted
        return rise * np.minimum((((p - centre) / axes) ** 2).sum(axis=-1), 1.0) + (p - centre) @ tilt

    rim = rise + depth
    surface = _wall(d, bowl_floor(grid.points), rim, fillet)
    angle = _uniform(rng, 0.0, 2 * math.pi)
    anchor = centre + axes * [math.cos(angle), math.sin(angle)]
    normal = -_unit((anchor - centre) / axes**2)
    pockets = []
    for _ in range(int(rng.integers(0, 3))):
        radius, dip = _uniform(rng, 0.7, 1.2), _uniform(rng, 0.3, 0.6)
        spread = _uniform(rng, 0.2, 0.65)
        phi = _uniform(rng, 0.0, 2 * math.pi)
        where = centre + axes * spread * np.array([math.cos(phi), math.sin(phi)])
        if np.linalg.norm(where - anchor) < radius + 2.0 or any(np.linalg.norm(where - p) < r + radius + 0.5
                                                                for p, r in pockets):
            continue
        pockets.append((where, radius))
        pocket_floor = float(bowl_floor(where)) - dip
        surface = np.minimum(surface, _wall(np.linalg.norm(grid.points - where, axis=-1) - radius,
                                            np.full(grid.x.shape, pocket_floor), rim, min(fillet, radius / 2)))
    pillars = []
    for _ in range(int(rng.integers(0, 3))):
        side = _uniform(rng, 0.8, 1.4)
        phi = _uniform(rng, 0.0, 2 * math.pi)
        where = centre + axes * _uniform(rng, 0.25, 0.65) * np.array([math.cos(phi), math.sin(phi)])
        clear = [np.linalg.norm(where - anchor) >= 2.5 + side]
        clear += [np.linalg.norm(where - p) >= r + side + 0.5 for p, r in pockets]
        clear += [np.abs(where - (lo + hi) / 2).max() >= side + 1.5 for lo, hi in pillars]
        if all(clear):
            pillars.append((where - side / 2, where + side / 2))
    params = {"semi_axes": [a, b], "rise": rise, "pockets": len(pockets), "pillars": len(pillars)}
    return _Layout(grid=grid, surface=surface, rim=rim, inside=d, anchor=anchor, normal=normal, ends=[None],
                   routes=[[]], pillars=pillars, params=params)


def _channel(rng, shape: str) -> _Layout:
    """A channel of capsules along an L, U or T centreline; the bleed at the first branch's start."""
    width, fillet, depth, slope = (_uniform(rng, 2.2, 3.0), _uniform(rng, 0.4, 0.6), _uniform(rng, 2.4, 3.2),
                                   _uniform(rng, 0.0, 0.03))
    half = width / 2.0
    o = WALL_MARGIN + half  # the centreline's lowest coordinate
    if shape == "L":
        a, b = _uniform(rng, 7.0, 11.0), _uniform(rng, 7.0, 11.0)
        path = [np.array([o, o + a]), np.array([o, o]), np.array([o + b, o])]
        branches, downhill = [path], _unit(path[-1] - path[0])
    elif shape == "U":
        a, c = _uniform(rng, 5.0, 8.0), _uniform(rng, 5.0, 8.0)
        b = _uniform(rng, max(width + 2.5, 5.0), 8.5)
        path = [np.array([o, o + a]), np.array([o, o]), np.array([o + b, o]), np.array([o + b, o + c])]
        branches, downhill = [path], _unit(path[-1] - path[0])
    else:  # T: a bar along x, a stem from it along +z; the bleed at the stem's end
        bar, stem = _uniform(rng, 9.0, 12.0), _uniform(rng, 4.0, 7.0)
        join = np.array([o + bar * _uniform(rng, 0.35, 0.65), o])
        start = join + [0.0, stem]
        branches = [[start, join, np.array([o, o])], [start, join, np.array([o + bar, o])]]
        downhill = np.array([0.0, -1.0])
    points = np.concatenate([np.array(branch) for branch in branches])
    grid = _Grid(points[:, 0].max() + half + WALL_MARGIN, points[:, 1].max() + half + WALL_MARGIN)
    d = np.full(grid.x.shape, np.inf)
    for branch in branches:
        for p, q in zip(branch[:-1], branch[1:]):
            d = np.minimum(d, _capsule_distance(grid.points, p, q, half))
    start = branches[0][0]
    height = lambda p: -slope * ((np.asarray(p) - start) @ downhill)  # noqa: E731 - 0 at the bleed's end
    floor = height(grid.points)
    rim = depth
    surface = _wall(d, floor, rim, fillet)
    first = _unit(branches[0][1] - start)
    if rng.random() < 0.5:  # on the closed end's wall, or on a side wall near it
        anchor, normal = start - half * first, first
    else:
        side = np.array([-first[1], first[0]]) * (1.0 if rng.random() < 0.5 else -1.0)
        anchor = start + first * _uniform(rng, 0.3, 1.2) + side * half
        normal = -side
    ends = [branch[-1] for branch in branches]
    routes = [list(branch[-2:0:-1]) + [start] for branch in branches]
    params = {"shape": shape, "width": width, "slope": slope,
              "centreline": [[float(v) for v in p] for branch in branches for p in branch]}
    return _Layout(grid=grid, surface=surface, rim=rim, inside=d, anchor=anchor, normal=normal, ends=ends,
                   routes=routes, params=params)


def _pools(rng) -> _Layout:
    """Two or three round pools in a chain, joined by capsule passes; the bleed in the first."""
    count = int(rng.integers(2, 4))
    radii = [_uniform(rng, 2.6, 3.6) if count == 2 else _uniform(rng, 2.2, 3.0) for _ in range(count)]
    heading = _uniform(rng, 0.0, 2 * math.pi)
    centres = [np.zeros(2)]
    for k in range(1, count):
        if k > 1:
            heading += math.radians(_uniform(rng, 60.0, 120.0)) * (1.0 if rng.random() < 0.5 else -1.0)
        reach = radii[k - 1] + radii[k] + _uniform(rng, 1.0, 2.0)
        centres.append(centres[-1] + reach * np.array([math.cos(heading), math.sin(heading)]))
    for i in range(count):
        for j in range(i + 2, count):
            if np.linalg.norm(centres[i] - centres[j]) < radii[i] + radii[j] + 1.5:
                raise _Redraw("pools too close")
    low = np.min([c - r for c, r in zip(centres, radii)], axis=0)
    centres = [c - low + WALL_MARGIN for c in centres]
    size = np.max([c + r for c, r in zip(centres, radii)], axis=0) + WALL_MARGIN
    if size.max() > 17.0:
        raise _Redraw("pools too far apart")
    grid = _Grid(*size)
    fillet = _uniform(rng, 0.4, 0.7)
    bottoms = [_uniform(rng, 0.0, 0.5) for _ in range(count)]
    rises = [_uniform(rng, 0.3, 0.8) for _ in range(count)]
    pass_width = _uniform(rng, 1.2, 2.0)
    passes = [max(bottoms[k], bottoms[k + 1]) + _uniform(rng, 0.5, 1.0) for k in range(count - 1)]
    rim = max(passes + [b + r for b, r in zip(bottoms, rises)]) + _uniform(rng, 1.5, 2.2)
    surface = np.full(grid.x.shape, rim)
    d = np.full(grid.x.shape, np.inf)
    for c, r, bottom, rise in zip(centres, radii, bottoms, rises):
        distance = np.linalg.norm(grid.points - c, axis=-1)
        floor = bottom + rise * np.minimum(distance / r, 1.0) ** 2
        surface = np.minimum(surface, _wall(distance - r, floor, rim, fillet))
        d = np.minimum(d, distance - r)
    for k, level in enumerate(passes):
        distance = _capsule_distance(grid.points, centres[k], centres[k + 1], pass_width / 2.0)
        surface = np.minimum(surface, _wall(distance, np.full(grid.x.shape, level), rim,
                                            min(fillet, pass_width / 2.0 - 0.1)))
        d = np.minimum(d, distance)
    away = math.atan2(*(centres[1] - centres[0])[::-1])
    angle = away + math.radians(_uniform(rng, 70.0, 290.0))
    direction = np.array([math.cos(angle), math.sin(angle)])
    anchor, normal = centres[0] + radii[0] * direction, -direction
    ends = centres[1:]
    routes = [[centres[j] for j in range(k - 1, -1, -1)] for k in range(1, count)]
    params = {"pools": count, "radii": radii, "pass_width": pass_width,
              "pass_heights": [p - min(bottoms) for p in passes]}
    return _Layout(grid=grid, surface=surface, rim=rim, inside=d, anchor=anchor, normal=normal, ends=ends,
                   routes=routes, params=params)


# ----------------------------------------------------------------------------------------------------------
# From a layout to a description: the meshes, the bleed on its wall, the landmarks, the turn, the checks.
# ----------------------------------------------------------------------------------------------------------


def _top(vertices: np.ndarray, triangles: np.ndarray, xz) -> float:
    """Height of the solid's top surface over the point (x, z) [cm] (the highest crossing of the vertical)."""
    hits = heights_below(vertices, triangles, np.array([xz[0], 0.0, xz[1]]))
    return float(hits.max()) if len(hits) else -math.inf


def _bleed(rng, layout: _Layout, vertices, triangles, rim: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """The bleed on the layout's wall: its position [cm], its jet direction and what was drawn."""
    normal = layout.normal
    floor = _top(vertices, triangles, layout.anchor + 2.0 * normal)  # the floor beyond the fillet
    highest = min(2.0, rim - BLEED_CLEARANCE - floor)
    if highest < 0.3:
        raise _Redraw("no room on the wall for the bleed")
    height = floor + _uniform(rng, 0.3, highest)
    # Walk from inside the wall into the cavity to where the surface lies below the bleed.
    for step in np.arange(-0.5, 2.5, 0.05):
        xz = layout.anchor + step * normal
        if _top(vertices, triangles, xz) <= height - 0.1:
            break
    else:
        raise _Redraw("the wall never drops below the bleed's height")
    xz = xz + BLEED_OFFSET * normal
    yaw, pitch = math.radians(_uniform(rng, -35.0, 35.0)), math.radians(_uniform(rng, -35.0, 5.0))
    c, s = math.cos(yaw), math.sin(yaw)
    horizontal = np.array([c * normal[0] - s * normal[1], s * normal[0] + c * normal[1]])
    direction = np.array([horizontal[0] * math.cos(pitch), math.sin(pitch), horizontal[1] * math.cos(pitch)])
    drawn = {"bleed_height": height - floor, "yaw_degrees": math.degrees(yaw), "pitch_degrees": math.degrees(pitch)}
    return np.array([xz[0], height, xz[1]]), direction, drawn


def _route_inside(layout: _Layout, points: np.ndarray, vertices, triangles, rim: float) -> bool:
    """Whether the polyline (x, z) stays in the cavity (the surface at least 1 below the rim) and at least
    :data:`PILLAR_CLEARANCE` from every pillar (the nozzle's inflated box)."""
    for p, q in zip(points[:-1], points[1:]):
        for t in np.linspace(0.0, 1.0, max(2, int(np.linalg.norm(q - p) / 0.3) + 1)):
            xz = p + t * (q - p)
            if _top(vertices, triangles, xz) > rim - 1.0:
                return False
            if any(np.all((xz >= lo - PILLAR_CLEARANCE) & (xz <= hi + PILLAR_CLEARANCE)) for lo, hi in layout.pillars):
                return False
    return True


def _turn(points: np.ndarray, quarter_turns: int, size: tuple[float, float]) -> np.ndarray:
    """Points (..., 3) [cm] turned by ``quarter_turns`` × 90° about y, moved back into x, z ≥ 0."""
    out = np.array(points, dtype=float)
    lx, lz = size
    for _ in range(quarter_turns % 4):
        x, z = out[..., 0].copy(), out[..., 2].copy()
        out[..., 0], out[..., 2] = z, lx - x  # (x, z) -> (z, −x), a proper rotation, shifted by lx
        lx, lz = lz, lx
    return out


def _turn_direction(direction: np.ndarray, quarter_turns: int) -> np.ndarray:
    return _turn(direction, quarter_turns, (0.0, 0.0))


def _box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return points.min(axis=0), points.max(axis=0)


def _draw(kind: str, seed: int, rng, name: str) -> GeneratedCavity:
    """One draw from ``rng``; raises ``_Redraw`` when a guarantee fails."""
    if kind == "trough":
        layout = _trough(rng)
    elif kind == "bowl":
        layout = _bowl(rng)
    elif kind == "channel":
        layout = _channel(rng, CHANNEL_SHAPES[seed % 3])
    else:
        layout = _pools(rng)
    grid = layout.grid
    shift = FLOOR_BASE - float(layout.surface.min())
    surface, rim = layout.surface + shift, layout.rim + shift
    vertices, triangles = _heightfield_mesh(grid, surface)
    lowest = float(surface.min())

    position, direction, drawn = _bleed(rng, layout, vertices, triangles, rim)
    foot = np.array([position[0], position[2]]) + 0.5 * layout.normal

    # The flow: ends (the lowest interior point where the kind names none), routes to the bleed's foot, middle.
    pillar_boxes = [(lo - 2 * PILLAR_CLEARANCE, hi + 2 * PILLAR_CLEARANCE) for lo, hi in layout.pillars]  # roomy
    free = (layout.inside <= -1.0) & np.all([np.any((grid.points < lo) | (grid.points > hi), axis=-1)
                                             for lo, hi in pillar_boxes] or [np.ones(grid.x.shape, bool)], axis=0)
    if not free.any():
        raise _Redraw("no interior point for the flow's end")
    lowest_free = grid.points[free][np.argmin(surface[free])]
    ends = [lowest_free if e is None else np.asarray(e, float) for e in layout.ends]
    routes = [np.array([end] + list(via) + [foot]) for end, via in zip(ends, layout.routes)]
    if not all(_route_inside(layout, r, vertices, triangles, rim) for r in routes):
        raise _Redraw("a flow route leaves the cavity")
    lengths = np.linalg.norm(np.diff(routes[0], axis=0), axis=1)
    if lengths.sum() < 2.0:
        raise _Redraw("the flow's end lies at the bleed")
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    half = cumulative[-1] / 2.0
    leg = int(np.searchsorted(cumulative, half, side="right") - 1)
    middle = routes[0][leg] + (half - cumulative[leg]) / lengths[leg] * (routes[0][leg + 1] - routes[0][leg])

    # The tool box: the cavity's footprint in x–z, from the lowest floor point to y_goal.
    footprint = grid.points[surface < rim - 1e-9]
    tool_low = np.array([footprint[:, 0].min(), lowest, footprint[:, 1].min()])
    tool_high = np.array([footprint[:, 0].max(), Y_GOAL, footprint[:, 1].max()])

    # Everything into the drawn orientation.
    turns = int(rng.integers(0, 4))
    size = (grid.lx, grid.lz)

    def place(xz, y=lowest):
        return _float32(_turn(np.array([xz[0], y, xz[1]]), turns, size))

    tissue = MeshPart(prim_path="/Cavity/Tissue", role="tissue", vertices=_float32(_turn(vertices, turns, size)),
                      face_counts=np.full(len(triangles), 3), face_indices=triangles.reshape(-1))
    meshes = [tissue]
    above_rim = 0.0  # the pillars' volume above the rim [cm³]
    for k, (lo, hi) in enumerate(layout.pillars, start=1):
        # Sunk 0.4 below the lowest surface under it (faces that merely touch would make the union hinge on
        # exact coplanarity), standing 0.2–1 above the rim.
        under = np.all((grid.points >= lo - GRID_SPACING) & (grid.points <= hi + GRID_SPACING), axis=-1)
        base = max(0.2, float(surface[under].min()) - 0.4)
        top = rim + _uniform(rng, 0.2, 1.0)
        corners = _box(_turn(np.array([[lo[0], base, lo[1]], [hi[0], top, hi[1]]]), turns, size))
        meshes.append(box_mesh(f"/Cavity/Pillar{k}", "obstacle", *corners))
        above_rim += float(np.prod(hi - lo)) * (top - rim)
    parts = [closed_solid(m, "<procedural cavity>") for m in meshes]
    united, united_triangles = union_solids(parts, "<procedural cavity>", [m.prim_path for m in meshes])
    solid = MeshPart(prim_path="/Cavity/Solid", role="solid", vertices=_float32(united),
                     face_counts=np.full(len(united_triangles), 3), face_indices=united_triangles.reshape(-1))

    # The bleed's speed and rate, and as many particles as the cavity holds: its volume below the rim is the block
    # up to the rim less the walls (the solid, less the pillars above the rim).
    volume = grid.lx * grid.lz * rim - (signed_volume(united, united_triangles) - above_rim)
    speed = _uniform(rng, 3.5, 8.0)
    rate = float(rng.choice([1.0, 1.5, 2.0], p=[0.6, 0.25, 0.15]))
    rate = min(rate, math.floor(speed / 3.2 * 2.0) / 2.0)  # at most speed / 3.2 particles a step, in halves
    while rate > 1.0 and 500 * rate > PARTICLES_PER_CM3 * volume:
        rate -= 0.5
    max_particles = int(round(500 * rate))
    if max_particles > PARTICLES_PER_CM3 * volume:
        raise _Redraw(f"the cavity holds {volume:.0f} cm³, too little for {max_particles} particles")
    tool_min, tool_max = _box(_turn(np.array([tool_low, tool_high]), turns, size))
    domain_size = _turn(np.array([[0.0, 0.0, 0.0], [grid.lx, Y_GOAL + 1.0, grid.lz]]), turns, size)
    domain_min, domain_max = _box(domain_size)
    start = place(foot)
    emitter = EmitterSpec(position=_float32(_turn(position, turns, size)),
                          direction=_turn_direction(direction, turns), rate=rate, speed=speed,
                          max_particles=max_particles, width=1.0)
    suction = SuctionSpec(start=start, strength=100.0, sigma=np.array([math.sqrt(0.5), math.sqrt(0.5)]),
                          y_goal=Y_GOAL, height=5.0)
    landmarks = Landmarks(
        flow_ends=[place(e) for e in ends],
        flow_middle=place(middle),
        end_to_emit_paths=[np.array([place(p) for p in route]) for route in routes],
        fixed_emission=start,
    )
    description = SceneDescription(
        name=name, meshes=meshes, solid=solid, emitter=emitter, suction=suction, landmarks=landmarks,
        domain_min=_float32(domain_min), domain_max=_float32(domain_max), tool_min=_float32(tool_min),
        tool_max=_float32(tool_max), emitter_path="/Cavity/Emitter", suction_path="/Cavity/Suction",
        default_prim_path="/Cavity",
    )
    params = dict(layout.params, **drawn, depth=rim - lowest, rim=rim, volume=volume, speed=speed, rate=rate,
                  max_particles=max_particles, quarter_turns=turns)
    cavity_record = GeneratedCavity(description=description, kind=kind, seed=seed, params=_jsonable(params))
    _check(cavity_record, rim)
    return cavity_record


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return round(float(value), 6)
    if isinstance(value, np.integer):
        return int(value)
    return value


def _check(cavity: GeneratedCavity, rim: float) -> None:
    """The guarantees of the module docstring, on the scene as the loader would build it."""
    d = cavity.description
    try:
        scene = build_scene(d)
    except SceneError as exc:
        raise _Redraw(str(exc)) from None
    bleed = d.emitter.position
    if not float(signed_distance(scene, bleed[None])[0]) > 0.05:
        raise _Redraw("the bleed touches the walls")
    if bleed[1] > rim - BLEED_CLEARANCE + 1e-6:
        raise _Redraw("the bleed is too close to the rim")
    marks = d.landmarks
    points = [marks.flow_middle, marks.fixed_emission, d.suction.start, *marks.flow_ends,
              *[p for path in marks.end_to_emit_paths for p in path]]
    inside = [bool(np.all(p >= scene.tool_min - 1e-6) and np.all(p <= scene.tool_max + 1e-6)) for p in points]
    if not all(inside):
        raise _Redraw("a landmark lies outside the tool box")


def generate_cavity(kind: str, seed: int, *, name: str | None = None) -> GeneratedCavity:
    """Draw the cavity of ``kind`` (one of :data:`KINDS`) from ``numpy.random.default_rng([k, seed])``, k the kind's
    index in :data:`KINDS` (``seed`` an int in [0, :data:`MAX_SEED`]); ``name`` defaults to ``KIND-SEED``
    (``trough-03``). Every length in cm, Y up.

    A draw that breaks a guarantee (module docstring) is drawn again from the same generator; after
    :data:`MAX_ATTEMPTS` draws a ``RuntimeError`` says which guarantee failed last."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) <= MAX_SEED:
        raise ValueError(f"seed must be an integer in [0, {MAX_SEED}], got {seed!r}")
    seed = int(seed)
    name = name or f"{kind}-{seed:02d}"
    rng = np.random.default_rng([KINDS.index(kind), seed])
    why = ""
    for attempt in range(1, MAX_ATTEMPTS + 1):
        try:
            cavity = _draw(kind, seed, rng, name)
        except _Redraw as exc:
            why = str(exc)
            continue
        cavity.attempts = attempt
        return cavity
    raise RuntimeError(f"no valid {kind} cavity for seed {seed} in {MAX_ATTEMPTS} draws (the last: {why})")


# ----------------------------------------------------------------------------------------------------------
# Writing stages.
# ----------------------------------------------------------------------------------------------------------


def write_cavity(kind: str, seed: int, out_path: str | os.PathLike, *, meters_per_unit: float = 0.01,
                 up_axis: str = "Y", name: str | None = None) -> Path:
    """Draw a cavity (``generate_cavity``) and write it as a stage (format from the suffix: .usda, .usdc, .usd) in
    ``meters_per_unit`` [m per stage unit] and ``up_axis`` ("Y" or "Z"), atomically (a temporary name in the same
    folder, then ``os.replace``). The stage records the generator (kind, seed, version, what was drawn) in its
    customLayerData and says how to regenerate it. Returns the path written."""
    out_path = Path(out_path)
    cavity = generate_cavity(kind, seed, name=name)
    stage = build_stage(cavity.description, meters_per_unit=meters_per_unit, up_axis=up_axis)
    layer = stage.GetRootLayer()
    layer.customLayerData = {
        SCHEMA_KEY: SCHEMA_VERSION,
        GENERATOR_KEY: {"kind": kind, "seed": int(seed), "version": GENERATOR_VERSION,
                        "drawn": " ".join(f"{k}={v}" for k, v in cavity.params.items())},
    }
    layer.documentation = (
        f"hemosuction procedural cavity '{cavity.description.name}' (schema v{SCHEMA_VERSION}, generator "
        f"v{GENERATOR_VERSION}): kind {kind}, seed {seed}; regenerate with: hemosuction scene generate --kind {kind} "
        f"--seed {seed} --meters-per-unit {meters_per_unit:g} --up-axis {up_axis} --out FILE"
    )
    return export_layer(layer, out_path)


def suite_names() -> tuple[str, ...]:
    """Names of the suites in :data:`SUITES`."""
    return tuple(SUITES)


def suite_stages(name: str = "standard") -> tuple[CavitySpec, ...]:
    """The cavities of suite ``name``, in order; a ``KeyError`` names the suites there are."""
    if name not in SUITES:
        raise KeyError(f"no suite {name!r}; suites: {', '.join(SUITES)}")
    return SUITES[name]


def write_suite(name: str, folder: str | os.PathLike) -> list[Path]:
    """Write every cavity of suite ``name`` as ``folder/NAME.usda`` (``CavitySpec.write``); returns the paths."""
    return [spec.write(folder) for spec in suite_stages(name)]


def _standard_suite() -> tuple[CavitySpec, ...]:
    """6 cavities of each kind, seeds 1–6; each kind's six take every (units, up axis) pair once: cm / Y, m / Z,
    mm / Y, cm / Z, m / Y, mm / Z. Channel seeds 1–6 give shapes U, T, L, U, T, L."""
    frames = [(0.01, "Y"), (1.0, "Z"), (0.001, "Y"), (0.01, "Z"), (1.0, "Y"), (0.001, "Z")]
    return tuple(CavitySpec(name=f"{kind}-{seed:02d}", kind=kind, seed=seed, meters_per_unit=mpu, up_axis=up)
                 for kind in KINDS for seed, (mpu, up) in enumerate(frames, start=1))


SUITES["standard"] = _standard_suite()

__all__ = ["CHANNEL_SHAPES", "GENERATOR_VERSION", "KINDS", "SUITES", "CavitySpec", "GeneratedCavity", "generate_cavity",
           "suite_names", "suite_stages", "write_cavity", "write_suite"]
