"""From a :class:`SceneDescription` to a :class:`Scene`: unite the meshes, fill in the defaults (domain, tool box,
fixed-emission point) and cross-check the placement; ``load(path)`` reads a stage (``scenes.usd``) and builds it.
"""

from __future__ import annotations

import os

import numpy as np

from .camera import camera_from_spec
from .geometry import (
    check_same_solid, check_united, closed_solid, distance_normals, fluid_joined, given_solid, heights_below,
    lowest_top, signed_distance, triangulate, union_solids, unsigned_distances, vec_text, winding_numbers,
)
from .scene import Landmarks, Scene, SceneDescription, SceneError
from .usd import ROLE_ATTR, describe, scene_error

INSIDE_TOLERANCE = 0.3
"""How deep a bleed point may lie inside the solid before it is rejected [cm]: one particle radius
(DESIGN §3); the solver's wall projection pushes such particles out on their first step. The authors' own
bleed points sit on the floor, y = 1, inside the r = 0.5 fillet by 0.08 cm."""
JET_FIRST_STEP = 0.01
"""How long a new row of the bleed travels down its jet before the walls first meet it [s]: one step at
``pbf.SimParams``' default ``dt`` (a row due part-way through a step starts up to a step's travel down the jet)."""
JET_DETOUR = 0.3
"""How far beside a jet's way the fluid may lead around a wall that the way cuts through [cm]
(``geometry.fluid_joined``'s margin): a way that clips a corner has a start in the same fluid as the bleed, joined
within this; a start behind a partition is not (unless the partition ends this close to the way: then the blood
jets over its end). One particle radius, as :data:`INSIDE_TOLERANCE`."""
TOOL_REACH = 2.0
"""How far from the nozzle the suction acts in x–z [cm]: ``pbf.SuctionParams``' gate, 1.5 cm, plus its 0.5 cm
logistic width. A tool box farther than this from the bleed could never clear the pool."""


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


def _scale_hint(low: np.ndarray, high: np.ndarray, d: SceneDescription) -> str:
    """A pointer to the stage's units for messages about boxes and heights that do not fit the tissue: the usual
    cause is a stage in mm or m whose ``metersPerUnit`` is missing (read as cm)."""
    size = high - low
    return (f" (the tissue spans {size[0]:.4g} × {size[1]:.4g} × {size[2]:.4g} cm, read with metersPerUnit "
            f"{d.source_meters_per_unit:g}: if that is not its size, set the stage's metersPerUnit)")


def _authored(corner) -> np.ndarray:
    """Which components of a box corner the stage gave (not NaN, not None)."""
    return np.zeros(3, bool) if corner is None else ~np.isnan(np.asarray(corner, dtype=float))


def _empty_box(low: np.ndarray, high: np.ndarray, sources: tuple[list[str], list[str]]) -> str:
    """Why a box is empty, axis by axis, with where each bound came from (a corner given, or derived)."""
    parts = [f"along {axis} its bottom {low[k]:g} cm ({sources[0][k]}) is not below its top {high[k]:g} cm "
             f"({sources[1][k]})" for k, axis in enumerate("xyz") if not low[k] < high[k]]
    return "; ".join(parts) + f" [min {vec_text(low)}, max {vec_text(high)} cm]"


def _culprit(d: SceneDescription, fine: np.ndarray, given, low_name: str, high_name: str, prim: str):
    """The prim and attribute an empty box's message names: a corner the stage gave (on ``prim``) on the first
    empty axis, else (both derived) the suction's y_goal for y, the tissue for x and z."""
    k = int(np.argmin(fine))
    if given[1][k]:
        return prim, high_name
    if given[0][k]:
        return prim, low_name
    if k == 1:
        return d.suction_path, "hemosuction:suction:yGoal"
    tissue = next(m.prim_path for m in d.meshes if m.role == "tissue")
    return tissue, "points"


def tissue_rim(scene: Scene) -> float:
    """The tissue's highest point [cm]."""
    return float(scene.tissue_vertices[np.unique(scene.tissue_triangles)][:, 1].max())


def bleed_problem(scene: Scene, bleed) -> str | None:
    """Why blood from a bleed at ``bleed`` [cm] would not enter the cavity (outside the domain box, deeper than
    :data:`INSIDE_TOLERANCE` in the walls, above the rim, no tissue below it), or None when it would."""
    bleed = np.asarray(bleed, dtype=float)
    low, high = scene.domain_min, scene.domain_max
    if _outside_box(bleed[None], low, high) is not None:
        return f"the bleed point {vec_text(bleed)} cm lies outside the domain box {vec_text(low)} – {vec_text(high)} cm"
    depth = -float(signed_distance(scene, bleed[None])[0])
    if depth > INSIDE_TOLERANCE:
        return (f"the bleed point {vec_text(bleed)} cm lies {depth:.3g} cm inside the walls (tissue and obstacles; at "
                f"most {INSIDE_TOLERANCE} cm allowed)")
    rim = tissue_rim(scene)
    if bleed[1] > rim + INSIDE_TOLERANCE:
        return (f"the bleed point {vec_text(bleed)} cm lies above the tissue's rim (its highest point, y = {rim:.6g} "
                "cm): the blood would not enter the cavity")
    below = heights_below(scene.tissue_vertices, scene.tissue_triangles, bleed)
    if not (below <= bleed[1] + INSIDE_TOLERANCE).any():
        return (f"there is no tissue below the bleed point {vec_text(bleed)} cm: its blood would fall to the bottom of "
                "the domain")
    return None


def _row_ages(emitter, rows: int = 4096) -> np.ndarray:
    """The distinct fractions of a step by which the bleed's rows start down the jet (``kernels.emitted_particle``:
    a row due part-way through a step starts that far down it), over its first ``rows`` rows."""
    count, period = min(rows, -(-emitter.max_particles // emitter.count_across)), float(emitter.period)
    if not np.isfinite(period):  # a rate so small (5e-324) that 3 / rate overflows: the first row is the only one
        count, period = 1, 0.0
    due = emitter.start_step + np.arange(count) * period
    emitted_at = np.floor(due - 1e-4 * period) + 1.0  # the step whose emission covers the row
    return np.unique(np.round(np.clip(emitted_at - due, 0.0, 1.0) * 32.0) / 32.0)  # to 1/32 of a step


#: What a jet refusal names as at fault: the check is of the whole jet, and each of these is one of its fixes.
JET_ATTRIBUTES = "its jet (xformOp, hemosuction:emitter:direction, :speed, :width, :rate)"


def jet_problem(scene: Scene, emitter, dt: float = JET_FIRST_STEP, distance=None) -> str | None:
    """Why the bleed's new blood would start past the middle of a wall, or beyond a wall: a row's particles start
    across it (``EmitterSpec.width``) and, for a row due part-way through a step, that far down its jet
    (``kernels.emitted_particle``), so a bleed beside a wall, jetting into or along it, can put a start where the
    walls push it out of the wall's far side, or put a start behind a thin wall. A start inside a wall nearer the
    side its way from the bleed entered is fine (the walls take it back out there: ``kernels.find_wall_contacts``),
    and so is a start beyond a wall that the fluid joins to the bleed's side within :data:`JET_DETOUR` of the way
    (a jet that clips a corner: ``geometry.fluid_joined``). None when every start is fine.

    ``distance`` (points (n, 3) [cm] → signed distances (n,)) measures the walls; by default the exact distance to
    the scene's solid (``geometry.signed_distance``, up to half a second here). ``Model.wall_distance`` gives the
    walls the fluid meets, the grid's or the mesh's, in a few milliseconds (``envs.Randomization`` uses it)."""
    found = _jet_start_problem(scene, emitter, dt, distance)
    return None if found is None else found[1]


def _jet_start_problem(scene: Scene, emitter, dt: float, distance=None) -> tuple[np.ndarray, str] | None:
    """``jet_problem``'s finding: (a point inside the wall the first start that is not fine is past the middle of,
    or beyond [cm]; why), or None."""
    if distance is None:
        def distance(x):
            return signed_distance(scene, x)

        def clearance(x):  # its size alone, without the inside test: for fluid_joined
            return unsigned_distances(scene.tissue_vertices, scene.tissue_triangles, x)
    else:
        clearance = distance
    velocity, across = emitter.row_layout()
    bleed = np.asarray(emitter.position, dtype=float)
    speed = float(np.linalg.norm(velocity))
    ages = _row_ages(emitter)
    longest = float(ages.max()) * dt
    offsets = np.arange(emitter.count_across) - 0.5 * (emitter.count_across - 1)
    # each slot's way from the bleed: across the row to its place, then down the jet; samples 0.02 cm apart at most
    side = float(np.linalg.norm(across)) * float(np.abs(offsets).max())
    n_side = int(np.ceil(side / 0.02)) + 2
    n_jet = int(np.ceil(longest * speed / 0.02)) + 2
    f = np.linspace(0.0, 1.0, n_side)
    t = np.linspace(0.0, longest, n_jet)[1:]
    ways = np.concatenate([bleed + f[None, :, None] * (offsets[:, None, None] * across),
                           bleed + offsets[:, None, None] * across + t[None, :, None] * velocity], axis=1)
    inside = np.asarray(distance(ways.reshape(-1, 3)), float).reshape(ways.shape[:2]) < -1e-3
    starts = bleed + offsets[:, None, None] * across + (ages * dt)[None, :, None] * velocity  # (slots, ages, 3)
    depth = -np.asarray(distance(starts.reshape(-1, 3)), float).reshape(starts.shape[:2])
    reach = n_side - 1 + np.searchsorted(t, ages * dt + 1e-12, side="right")  # the samples up to each start
    problems = []
    # per slot: the first sample inside a wall, and the first inside one after a sample outside (a way beyond a
    # wall must enter it from outside: the bleed itself may lie inside by INSIDE_TOLERANCE)
    entered = [int(np.argmax(row)) if row.any() else len(row) for row in inside]
    out_at = [int(np.argmax(~row)) if (~row).any() else len(row) for row in inside]
    beyond_from = [o + int(np.argmax(row[o:])) if row[o:].any() else len(row) for o, row in zip(out_at, inside)]
    deep = np.array([(k, j) for k, j in np.argwhere(depth > 1e-3) if entered[k] <= reach[j]], dtype=int)
    if len(deep):
        # past the middle: the way from where it entered the wall (for a bleed inside already, the bleed's nearest
        # surface point: the walls' own test starts there, kernels.boundary) to where the walls would push the start
        # out (its nearest surface point) goes through the wall, deeper than the walls' own test
        # (kernels.boundary.WALL_THROUGH_DEPTH, 0.1 cm)
        first = np.asarray(entered)[deep[:, 0]]
        entries = ways[deep[:, 0], np.maximum(first - 1, 0)]
        if (first == 0).any():
            bleed_depth = max(-float(np.asarray(distance(bleed[None]), float)[0]), 0.0)
            entries[first == 0] = bleed + distance_normals(distance, bleed[None])[0] * bleed_depth
        at = starts[deep[:, 0], deep[:, 1]]
        exits = at + distance_normals(distance, at) * depth[deep[:, 0], deep[:, 1], None]
        f = (np.arange(8) + 1.0) / 9.0
        between = entries[:, None, :] + (exits - entries)[:, None, :] * f[None, :, None]
        deepest = np.asarray(distance(between.reshape(-1, 3)), float).reshape(len(deep), 8).min(axis=1)
        problems += [(j, k, f"past the middle of a wall ({depth[k, j]:.3g} cm from its far side), and leave "
                      "through the wall's far side", starts[k, j])
                     for (k, j), d in zip(deep, deepest) if d < -0.1]
    beyond = np.array([(k, j) for k, j in np.argwhere(depth <= 1e-3) if beyond_from[k] <= reach[j]], dtype=int)
    if len(beyond):
        # beyond a wall, unless the fluid joins the start, close by, to the way before it entered the wall (the way
        # clipped a corner: the start lies in the same fluid, not behind a wall); from the way's sample with the
        # most room, of those outside before it entered
        origin = {}
        for k in set(beyond[:, 0].tolist()):
            ahead = np.arange(out_at[k], beyond_from[k])
            origin[k] = ways[k, ahead[int(np.argmax(np.abs(np.asarray(clearance(ways[k, ahead]), float))))]]
        joined = fluid_joined(clearance, np.array([origin[k] for k in beyond[:, 0]]),
                              starts[beyond[:, 0], beyond[:, 1]], margin=JET_DETOUR)
        problems += [(j, k, "behind the wall its way from the bleed crosses, where no fluid near the way joins it "
                      "to the bleed's side", ways[k, beyond_from[k]])
                     for (k, j), ok in zip(beyond, joined) if not ok]
    if not problems:
        return None
    j, k, where, in_wall = min(problems, key=lambda p: p[:2])
    why = (f"new blood from the bleed point {vec_text(bleed)} cm (rows of {emitter.count_across} across "
           f"{float(emitter.width):g} cm, jetting along {vec_text(velocity / max(speed, 1e-12))} at {speed:g} cm/s; a "
           f"row due part-way through a step starts that far down the jet) would start at {vec_text(starts[k, j])} "
           f"cm, {where}: move the bleed point away from the wall (its "
           "xformOp), turn the jet (hemosuction:emitter:direction) or slow it (hemosuction:emitter:speed), narrow "
           "the row (hemosuction:emitter:width), or give a rate at "
           f"which every row falls on a step's start ({emitter.count_across} / hemosuction:emitter:rate a whole "
           "number)")
    return in_wall, why


def _wall_at(d: SceneDescription, point: np.ndarray) -> str:
    """The prim path and role of the tissue or obstacle mesh that holds ``point`` [cm] deepest, else the nearest
    one, for a message."""
    point = np.asarray(point, float)[None]
    depth = []
    for m in d.meshes:
        triangles = triangulate(m.face_counts, m.face_indices, m.vertices)
        distance = unsigned_distances(m.vertices, triangles, point)[0]
        inside = winding_numbers(m.vertices, triangles, point)[0] > 0.5
        depth.append(distance if inside else -distance)
    m = d.meshes[int(np.argmax(depth))]
    return f"<{m.prim_path}> ({m.role})"


def _placement_error(d: SceneDescription, path: str, attribute: str, message: str):
    """A placement error: positions in it are the scene's (cm, y up), so for a stage in other units or Z up it says
    how to read them as the stage's own."""
    file = d.source or "<scene built in code>"
    mpu, up = float(d.source_meters_per_unit), d.source_up_axis
    if mpu != 0.01 or up != "Y":
        scale = 0.01 / mpu
        axes = "(x, −z, y)" if up == "Z" else "(x, y, z)"
        message += (f" [positions in cm, y up; in this stage's units (metersPerUnit {mpu:g}, {up} up) a point "
                    f"(x, y, z) cm is {axes} × {scale:g}]")
    return scene_error(file, path, attribute, message)


def check_placement(scene: Scene, d: SceneDescription) -> None:
    """What the schema cannot say: the bleed in the cavity's fluid region (inside the domain box, not deeper than
    :data:`INSIDE_TOLERANCE` in the solid, not above its rim, tissue below it), the nozzle's start and every
    landmark inside the domain box, and a tool box that comes within :data:`TOOL_REACH` of the bleed with a
    lowest height below the rim (so the nozzle can reach the pool). Raises SceneError naming prim and attribute."""
    where = "xformOp (world translation)"
    low, high = scene.domain_min, scene.domain_max
    bleed = np.asarray(d.emitter.position, dtype=float)
    box = f"{vec_text(low)} – {vec_text(high)} cm"
    problem = bleed_problem(scene, bleed)
    if problem is not None:
        if -float(signed_distance(scene, bleed[None])[0]) > INSIDE_TOLERANCE:
            problem += f"; it lies in {_wall_at(d, bleed)}: move it out, into the cavity's fluid"
        raise _placement_error(d, d.emitter_path, where, problem)
    size = _cavity_size(scene)
    if d.emitter.width > size:
        raise scene_error(d.source or "<scene built in code>", d.emitter_path, "hemosuction:emitter:width",
                          f"a row of new blood {d.emitter.width:.4g} cm across, wider than the tissue ({size:.4g} cm "
                          f"across): the width is in the stage's units ({_in_stage_units(d, d.emitter.width)}; the "
                          f"default, 1 cm, is {_stage_value(d, 1.0):.4g} here)")
    found = _jet_start_problem(scene, d.emitter, JET_FIRST_STEP)
    if found is not None:
        start, problem = found
        raise _placement_error(d, d.emitter_path, JET_ATTRIBUTES,
                               problem.replace("the wall's far side", f"the far side of the wall {_wall_at(d, start)}")
                               .replace("the wall its way", f"the wall {_wall_at(d, start)} that its way"))
    rim = tissue_rim(scene)
    start = np.asarray(d.suction.start, dtype=float)
    if _outside_box(start[None], low, high) is not None:
        raise _placement_error(d, d.suction_path, where, f"the nozzle's start {vec_text(start)} cm lies outside the "
                          f"domain box {box}")
    for path, attribute, points in d.landmark_points:
        point = _outside_box(np.asarray(points, dtype=float), low, high)
        if point is not None:
            raise _placement_error(d, path, attribute, f"the landmark point {vec_text(point)} cm lies outside the "
                              f"domain box {box}")
    nearest = np.clip(bleed, scene.tool_min, scene.tool_max)
    gap = float(np.hypot(*(bleed - nearest)[[0, 2]]))
    if gap > TOOL_REACH:
        raise _placement_error(d, d.suction_path, "hemosuction:toolMin", f"the tool box {vec_text(scene.tool_min)} "
                          f"– {vec_text(scene.tool_max)} cm keeps the nozzle {gap:.3g} cm from the bleed at "
                          f"{vec_text(bleed)} cm in x–z (the suction reaches {TOOL_REACH:g} cm): it could not reach "
                          "the pool")
    if scene.tool_min[1] > rim:
        raise _placement_error(d, d.suction_path, "hemosuction:toolMin", f"the nozzle's lowest height "
                          f"{scene.tool_min[1]:.6g} cm lies above the tissue's rim (y = {rim:.6g} cm): it could not "
                          "reach the pool")
    if _top_inside_tissue(scene):
        raise _placement_error(d, d.suction_path, "hemosuction:toolMax", f"the tool box {vec_text(scene.tool_min)} – "
                          f"{vec_text(scene.tool_max)} cm lies inside the tissue: its top (y = "
                          f"{scene.tool_max[1]:.6g} cm) is inside it everywhere, so the nozzle could never be above "
                          "the tissue; raise toolMax's height above the cavity's floor")
    scene.warnings.extend(placement_warnings(scene, d))


RIM_TOLERANCE = 0.01
PLAUSIBLE_SIZE = (2.5, 60.0)
"""The tissue's largest extent [cm] beyond which a scene is probably in the wrong units (a warning names
``metersPerUnit``): the blood's particles lie 0.76 cm apart (``SimParams.rest_spacing``), so a smaller cavity holds
a handful of them; a larger one is no body cavity (an adult's abdomen is about 40 cm across), and every pass over
the walls and the particles grows with it. The built-in cavities are 10 cm across, the procedural ones up to 35 cm.
(It was 250 cm: a 10 cm cavity in mm declared in cm, 100 cm across, loaded without a word.)"""
"""How close [cm] to the rim's height the tissue under a landmark may come before ``placement_warnings`` says no
blood can pool there."""


MAX_SIZE = 1000.0
"""The largest tissue [cm] a scene may span; a larger one is refused (always a unit mistake: a stage in mm declared
in m is 100 or 1000 times its size). The tool's floor is measured on a 0.1 cm grid over the tool box
(``mpc.constraints.measure_floor``), 10⁸ cells at this size, and the camera's image and the walls grow with it."""


def size_problem(vertices: np.ndarray, d: SceneDescription) -> str | None:
    """Why the tissue is too large to simulate (over :data:`MAX_SIZE`), with the units it was read in, or None."""
    size = float(np.ptp(np.asarray(vertices, dtype=float), axis=0).max())
    if size <= MAX_SIZE * (1.0 + 1e-6):
        return None
    return (f"the tissue is {size:.4g} cm across ({size * 0.01 / d.source_meters_per_unit:.4g} stage units at "
            f"metersPerUnit = {d.source_meters_per_unit:g}), more than the {MAX_SIZE:g} cm any scene may span (its "
            "tool's floor grid alone would not fit in memory); check the stage's units (metersPerUnit 0.01: cm, "
            "0.001: mm, 1: m)")


def _refuse_a_box_too_large(file: str, d: SceneDescription, what: str, low, high, prim: str, names, given) -> None:
    """A SceneError if the box spans more than :data:`MAX_SIZE` along an axis: it names the corner the stage gave on
    that axis (an authored box in the wrong units), else the tissue it was derived from."""
    extent = np.asarray(high, float) - np.asarray(low, float)
    k = int(np.argmax(extent))
    if extent[k] <= MAX_SIZE * (1.0 + 1e-6):
        return
    authored = [_authored(c)[k] for c in given]
    attribute = names[1] if authored[1] else names[0] if authored[0] else None
    problem = (f"the {what} spans {extent[k]:.4g} cm along {'xyz'[k]} ({vec_text(low)} – {vec_text(high)} cm), more "
               f"than the {MAX_SIZE:g} cm any scene may span (its tool's floor grid alone would not fit in memory); "
               f"check its units (read in the stage's, metersPerUnit = {d.source_meters_per_unit:g})")
    raise scene_error(file, prim if attribute else "/", attribute or "metersPerUnit", problem)


UNSTATED_SIZE = 50.0
"""Across how many cm a tissue in a stage that authors no ``metersPerUnit`` (read as cm) is warned about: a body
cavity is smaller, and such a stage written in mm is ten times its size in cm."""


def units_warning(vertices: np.ndarray, d: SceneDescription) -> str | None:
    """Why the stage is probably in other units than its ``metersPerUnit`` says (a tissue outside
    :data:`PLAUSIBLE_SIZE`), or None."""
    size = float(np.ptp(np.asarray(vertices, dtype=float), axis=0).max())
    units = d.source_meters_per_unit
    if not d.units_authored and size > UNSTATED_SIZE:  # the likelier cause, said first
        return (f"metersPerUnit is not authored, so the stage is read in cm (USD's fallback) and the tissue is "
                f"{size:.3g} cm across, larger than a body cavity; if the stage is in mm, author metersPerUnit = 0.001")
    if PLAUSIBLE_SIZE[0] <= size <= PLAUSIBLE_SIZE[1]:
        return None
    said = f"metersPerUnit = {units:g}" if d.units_authored else "metersPerUnit is not authored (read as cm, 0.01)"
    return (f"{said}: the tissue is {size:.3g} cm across ({size * 0.01 / units:.3g} stage units), "
            f"{'smaller' if size < PLAUSIBLE_SIZE[0] else 'larger'} than any cavity this simulates "
            f"({PLAUSIBLE_SIZE[0]:g}–{PLAUSIBLE_SIZE[1]:g} cm; its blood particles lie 0.76 cm apart); check the "
            "stage's units (metersPerUnit 0.01: cm, 0.001: mm, 1: m)")


CAMERA_POOL_SHARE = 0.02
"""Less of a stage camera's image than this on the pool (``pool_share``), and the load warns: an endoscope that
sees the cavity as a few pixels (a camera placed in cm in a stage in m) gives nothing to correct from."""


def _clip(polygon: list, inside, crossing) -> list:
    """Sutherland–Hodgman: the part of a convex ``polygon`` (points) where ``inside(p)``; ``crossing(a, b)`` is where
    the edge a–b crosses the boundary."""
    out = []
    for a, b in zip(polygon, polygon[1:] + polygon[:1]):
        if inside(a):
            out.append(a)
        if inside(a) != inside(b):
            out.append(crossing(a, b))
    return out


def pool_share(camera, tool_min, tool_max) -> float:
    """The share of ``camera``'s image that the pool covers: the tool box's x–z rectangle at its lowest height,
    its part in front of the camera projected, clipped to the image."""
    low, high = np.asarray(tool_min, float), np.asarray(tool_max, float)
    corners = np.array([[low[0], low[1], low[2]], [high[0], low[1], low[2]], [high[0], low[1], high[2]],
                        [low[0], low[1], high[2]]])
    near = 1e-3  # [cm] in front of the camera's centre
    local = list((corners - camera.pose[:3, 3]) @ camera.pose[:3, :3])  # camera axes: +z forward

    def at_depth(a, b, axis=2, bound=near):
        return a + (bound - a[axis]) / (b[axis] - a[axis]) * (b - a)

    polygon = _clip(local, lambda p: p[2] >= near, at_depth)
    polygon = [np.array([camera.fx * p[0] / p[2] + camera.cx, camera.fy * p[1] / p[2] + camera.cy]) for p in polygon]
    w, h = float(camera.width), float(camera.height)
    for axis, bound, below in ((0, -0.5, False), (0, w - 0.5, True), (1, -0.5, False), (1, h - 0.5, True)):
        if not polygon:
            return 0.0
        polygon = _clip(polygon, (lambda p, a=axis, b=bound, k=below: p[a] <= b if k else p[a] >= b),
                        lambda a, b, ax=axis, bd=bound: at_depth(a, b, ax, bd))
    if len(polygon) < 3:
        return 0.0
    xy = np.array(polygon)
    area = 0.5 * abs(float(np.dot(xy[:, 0], np.roll(xy[:, 1], -1)) - np.dot(xy[:, 1], np.roll(xy[:, 0], -1))))
    return area / (w * h)


def placement_warnings(scene: Scene, d: SceneDescription) -> list[str]:
    """What loads but will not do what it says: a nozzle's start outside the tool box (a policy starting there
    starts at its projection into the box), and a landmark point over tissue as high as its rim (no blood can pool
    there: a policy sent there parks on the tissue's top). Each names the prim and attribute. (How deep a landmark
    lies in the tissue is not checked: landmarks are read in x–z, a policy sent there rides on the tissue's top, and
    the procedural cavities put them at the tool's lowest height, often under a slope.)"""
    out = []
    file = d.source or "<scene built in code>"
    units = units_warning(scene.tissue_vertices, d)
    if units is not None:
        out.append(units)
    rim = tissue_rim(scene)
    for path, attribute, points in d.landmark_points:
        for point in np.asarray(points, dtype=float).reshape(-1, 3):
            tops = heights_below(scene.tissue_vertices, scene.tissue_triangles, point)
            if len(tops) and float(tops.max()) >= rim - RIM_TOLERANCE:
                out.append(f"{file}: <{path}> {attribute}: the landmark point {vec_text(point)} cm lies over tissue as "
                           f"high as its rim (y = {rim:.6g} cm), where no blood can pool; a policy sent there parks on "
                           "the tissue's top")
                break
    start = np.asarray(d.suction.start, dtype=float)
    inside = np.clip(start, scene.tool_min, scene.tool_max)
    if np.any(np.abs(inside - start) > 1e-6):
        out.append(f"{file}: <{d.suction_path}> xformOp (world translation): the nozzle's start {vec_text(start)} cm "
                   f"lies outside the tool box {vec_text(scene.tool_min)} – {vec_text(scene.tool_max)} cm; a policy "
                   "that starts there starts at its projection into the box (and onto the tissue)")
    top = np.array([inside[0], scene.tool_max[1], inside[2]])
    tops = heights_below(scene.tissue_vertices, scene.tissue_triangles, top)
    held = _inside_tissue(scene, top)
    if not held and len(tops) and float(tops.max()) >= rim - RIM_TOLERANCE:  # on a wall's top, as a landmark is
        out.append(f"{file}: <{d.suction_path}> xformOp (world translation): the nozzle's start {vec_text(start)} cm "
                   f"lies over tissue as high as its rim (y = {rim:.6g} cm), "
                   + (f"{float(tops.max()) - start[1]:.3g} cm under its top, in {_wall_at(d, start)}, "
                      if start[1] < float(tops.max()) - HELD_INSIDE else "")
                   + "where no blood can pool: a run that starts there (--start-samples 0, or a policy that starts "
                   "at the suction point) starts on the tissue's top; move the start over the cavity's floor")
    if held:  # the tip is held at the box's top there, inside the tissue
        out.append(f"{file}: <{d.suction_path}> xformOp (world translation): the nozzle's start {vec_text(start)} cm "
                   f"lies under tissue that reaches above the tool box's top (y = {scene.tool_max[1]:.6g} cm) there, "
                   f"in {_wall_at(d, top)}: a run that starts there (--start-samples 0, or a policy that starts at "
                   "the suction point) holds the tip inside that tissue, at the box's top; move the start over the "
                   "cavity's floor, or raise the box's top above that tissue (hemosuction:toolMax, or yGoal)")
    out += _goal_warnings(scene, d, file, rim)
    out += _jet_warnings(scene, d, file)
    return out


HELD_INSIDE = 0.05
"""How deep [cm] the tool box's top may lie in the tissue over the nozzle's start before the load warns."""


def _inside_tissue(scene: Scene, point: np.ndarray) -> bool:
    """Whether ``point`` [cm] lies deeper than :data:`HELD_INSIDE` inside the solid (by its signed distance: a ray
    count is fooled by a line through a shared edge)."""
    return -float(signed_distance(scene, np.asarray(point, dtype=float)[None])[0]) > HELD_INSIDE


def _goal_warnings(scene: Scene, d: SceneDescription, file: str, rim: float) -> list[str]:
    """A removal height taken by default (the built-ins' 9 cm, whatever the cavity's size), and one below the
    tissue's rim (blood that pools above it, still in the cavity, is taken as removed)."""
    out, y_goal = [], scene.suction.y_goal
    attribute = f"{file}: <{d.suction_path}> hemosuction:suction:yGoal"
    if not d.y_goal_authored:
        out.append(f"{attribute}: not authored, so the removal height is the default {y_goal:g} cm (the built-ins', "
                   f"{y_goal - rim:+.3g} cm from this tissue's rim at y = {rim:.6g} cm): blood lifted above it counts "
                   "as removed and the nozzle's box reaches up to it; author it (in stage units, along the up axis) "
                   "for this cavity")
    size = _cavity_size(scene)
    if y_goal - rim > max(2.0 * size, GOAL_FAR):
        out.append(f"{attribute}: the removal height y = {y_goal:.6g} cm lies {y_goal - rim:.4g} cm above the tissue's "
                   f"rim (y = {rim:.6g} cm), more than twice the cavity's size ({size:.4g} cm across): is it in the "
                   f"stage's units ({_in_stage_units(d, y_goal)})? The domain and the nozzle's box reach up to it")
    if y_goal < rim - RIM_TOLERANCE:
        out.append(f"{attribute}: the removal height y = {y_goal:.6g} cm lies below the tissue's rim (y = {rim:.6g} "
                   "cm): blood that pools or splashes above it, still in the cavity, leaves the simulation as removed "
                   "(also during the warm-up, with the suction off); put it above the rim")
    return out


GOAL_FAR = 20.0
"""How far [cm] above the tissue's rim a removal height may lie (and at least twice the cavity's size) before the
load asks whether it is in other units (the built-ins': 6 cm above a 10 cm cavity's rim)."""


def _stage_value(d: SceneDescription, value_cm: float) -> float:
    """A length (or a length a second) [cm] in the stage's units."""
    return value_cm * 0.01 / float(d.source_meters_per_unit or 0.01)


def _in_stage_units(d: SceneDescription, value_cm: float, unit: str = "cm") -> str:
    """How a value read from the stage was taken: "metersPerUnit 1, so 6 is 600 cm" (``unit``: "cm", "cm/s")."""
    return (f"metersPerUnit {float(d.source_meters_per_unit or 0.01):g}, so {_stage_value(d, value_cm):.4g} is "
            f"{value_cm:.4g} {unit}")


def _cavity_size(scene: Scene) -> float:
    """The tissue's largest horizontal extent [cm]."""
    return float(np.ptp(np.asarray(scene.tissue_vertices, float)[:, [0, 2]], axis=0).max())


GRAVITY = 981.0
"""The acceleration of gravity [cm/s²] (``pbf.SimParams.gravity``'s default) by which a jet's rise is judged."""
JET_REACH = 0.25
"""The share of the cavity's size a jet may carry its new blood in one step before the load asks whether its speed
is in other units (case1's 5 cm/s carries it 0.05 cm; 5 in a stage in metres, 500 cm/s, 5 cm)."""
JET_STEP = 0.01
"""The simulation's step [s] (``pbf.SimParams.dt``'s default), by which a jet's speed is judged against the cavity."""
ROW_SPACING_MIN = 0.1
"""The closest [cm] a row's particles may start before the load warns: the blood's rest spacing is 0.76 cm
(``SimParams.rest_spacing``) and the authors' rows 0.5 cm apart; a row packed much closer is born compressed and
the solver flings it apart in its first step."""


def _jet_warnings(scene: Scene, d: SceneDescription, file: str) -> list[str]:
    """A jet that throws its blood above the removal height (where it leaves the simulation as removed, suction or
    not), and a row packed much closer than the blood's spacing (``ROW_SPACING_MIN``)."""
    e, out = scene.emitter, []
    size = _cavity_size(scene)
    if e.speed * JET_STEP > JET_REACH * size:
        out.append(f"{file}: <{d.emitter_path}> hemosuction:emitter:speed: {e.speed:.4g} cm/s carries new blood "
                   f"{e.speed * JET_STEP:.3g} cm a step ({JET_STEP:g} s), more than {JET_REACH:g} of the cavity ({size:.4g} cm "
                   f"across): is it in the stage's units a second ({_in_stage_units(d, e.speed, 'cm/s')})?")
    rise = max(float(e.direction[1]) * e.speed, 0.0) ** 2 / (2.0 * GRAVITY)
    apex = float(e.position[1]) + rise
    if apex > scene.suction.y_goal:
        out.append(f"{file}: <{d.emitter_path}> {JET_ATTRIBUTES}: the jet ({e.speed:.4g} cm/s, {e.direction[1]:+.2f} "
                   f"of it upward) throws its blood up to y = {apex:.4g} cm, above the removal height y_goal = "
                   f"{scene.suction.y_goal:.6g} cm: blood that rises above it leaves the simulation as removed, "
                   "with the suction off too, and never pools; aim the jet into the cavity or slow it")
    if e.count_across > 1:
        spacing = e.width / (e.count_across - 1)
        if spacing < ROW_SPACING_MIN:
            out.append(f"{file}: <{d.emitter_path}> hemosuction:emitter:width: {e.width:.4g} cm across its "
                       f"{e.count_across} particles ({spacing:.3g} cm apart, the blood's own spacing is 0.76 cm): "
                       "the row starts packed and the solver flings it apart; the width is in the stage's units "
                       f"({_in_stage_units(d, e.width)}; the default, 1 cm, is {_stage_value(d, 1.0):.4g} here)")
    return out


def _top_inside_tissue(scene: Scene, samples: int = 8) -> bool:
    """Whether every point of a ``samples`` × ``samples`` grid (cell centres) over the tool box's top face lies
    inside the solid (an odd number of the solid's surfaces above it on its vertical line)."""
    lo, hi = np.asarray(scene.tool_min, float), np.asarray(scene.tool_max, float)
    g = (np.arange(samples) + 0.5) / samples
    for x in lo[0] + g * (hi[0] - lo[0]):
        for z in lo[2] + g * (hi[2] - lo[2]):
            crossings = heights_below(scene.tissue_vertices, scene.tissue_triangles, np.array([x, hi[1], z]))
            if np.count_nonzero(crossings > hi[1]) % 2 == 0:
                return False
    return True


def build_scene(description: SceneDescription) -> Scene:
    """Unite the meshes, fill in the defaults and cross-check a description; the loader's last stage. A refusal
    adds the composed layers whose units differ from the stage's, the likely cause of what did not fit."""
    try:
        return _build_scene(description)
    except SceneError as exc:
        if not description.refusal_notes:
            raise
        raise SceneError(f"{exc}; note: {'; '.join(description.refusal_notes)}") from None


def _build_scene(description: SceneDescription) -> Scene:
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

    too_large = size_problem(vertices, d)  # before anything that grows with the size
    if too_large is not None:
        raise scene_error(file, "/", "metersPerUnit", too_large)

    # Domain: given, or the solid's x–z bounds and y from its bottom to y_goal + 1.
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    domain_min = _given_or(d.domain_min, low)
    domain_max = _given_or(d.domain_max, np.array([high[0], suction.y_goal + 1.0, high[2]]))
    if not (domain_min < domain_max).all():
        given = (_authored(d.domain_min), _authored(d.domain_max))
        sources = ([("hemosuction:domainMin" if g else "the tissue's lowest point" if k == 1 else "the tissue's bounds")
                    for k, g in enumerate(given[0])],
                   [("hemosuction:domainMax" if g else f"y_goal {suction.y_goal:g} cm + 1 cm" if k == 1 else
                     "the tissue's bounds") for k, g in enumerate(given[1])])
        prim, attribute = _culprit(d, domain_min < domain_max, given, "hemosuction:domainMin", "hemosuction:domainMax",
                                   d.default_prim_path)
        raise scene_error(file, prim, attribute, "domain is empty: " + _empty_box(domain_min, domain_max, sources)
                          + _scale_hint(low, high, d))

    _refuse_a_box_too_large(file, d, "domain", domain_min, domain_max, d.default_prim_path,
                            ("hemosuction:domainMin", "hemosuction:domainMax"), (d.domain_min, d.domain_max))

    # Tool box: given, or the domain's x–z, y from the lowest tissue top to y_goal.
    top = lowest_top(vertices, triangles, domain_min, domain_max)
    tool_min = _given_or(d.tool_min, np.array([domain_min[0], domain_min[1] if top is None else top, domain_min[2]]))
    tool_max = _given_or(d.tool_max, np.array([domain_max[0], suction.y_goal, domain_max[2]]))
    if not (tool_min <= tool_max).all():
        given = (_authored(d.tool_min), _authored(d.tool_max))
        sources = ([("hemosuction:toolMin" if g else "the lowest tissue top in the domain" if k == 1 and top is not None
                     else "the domain") for k, g in enumerate(given[0])],
                   [("hemosuction:toolMax" if g else f"y_goal {suction.y_goal:g} cm" if k == 1 else "the domain")
                    for k, g in enumerate(given[1])])
        prim, attribute = _culprit(d, tool_min <= tool_max, given, "hemosuction:toolMin", "hemosuction:toolMax",
                                   d.suction_path)
        raise scene_error(file, prim, attribute, "tool box is empty: " + _empty_box(tool_min, tool_max, sources)
                          + _scale_hint(low, high, d))
    _refuse_a_box_too_large(file, d, "tool box", tool_min, tool_max, d.suction_path,
                            ("hemosuction:toolMin", "hemosuction:toolMax"), (d.tool_min, d.tool_max))
    if not (tool_min[1] < suction.y_goal <= domain_max[1]):
        raise scene_error(
            file,
            d.suction_path,
            "hemosuction:suction:yGoal",
            f"y_goal {suction.y_goal:g} cm must lie above the tool's lowest height {tool_min[1]:g} cm "
            f"and not above the domain's top {domain_max[1]:g} cm" + _scale_hint(low, high, d),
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
        layers=list(d.layers),
        warnings=list(d.warnings),
    )

    try:
        check_placement(scene, d)
    except SceneError as exc:
        units = units_warning(vertices, d)  # a stage in m read as cm fails here first, on a bleed scaled with it
        if units is None:
            raise
        raise SceneError(f"{exc}; note: {units}") from None
    if d.camera is not None:
        try:
            scene.camera = camera_from_spec(d.camera, scene)
            scene.camera_resolution = None if d.camera.resolution is None else tuple(int(v) for v in d.camera.resolution)
        except ValueError as exc:
            attribute = "hemosuction:camera:resolution" if "resolution" in str(exc) else "xformOpOrder"
            raise scene_error(file, d.camera.prim_path, attribute, str(exc)) from None
        share = pool_share(scene.camera, scene.tool_min, scene.tool_max)
        if share < CAMERA_POOL_SHARE:
            distance = float(np.linalg.norm(scene.camera.pose[:3, 3] - 0.5 * (scene.tool_min + scene.tool_max)))
            scene.warnings.append(
                f"{file}: <{d.camera.prim_path}> xformOpOrder: the camera sees the pool (the nozzle's box at its lowest "
                f"height) in {share:.2%} of its {scene.camera.width} x {scene.camera.height} image, from "
                f"{distance:.4g} cm away: too little to correct the blood from or to render it; is it placed in the "
                f"stage's units (metersPerUnit {float(d.source_meters_per_unit):g})?")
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


def load(path: str | os.PathLike, *, name: str | None = None, allow_composition_errors: bool = False) -> Scene:
    """Read a schema-v1 USD stage into a Scene in cm, Y up; raises SceneError naming file, prim, attribute.

    ``name`` defaults to the file's stem. A stage that USD could not compose as written (a missing sublayer, a
    reference cycle, an asset that is not a layer) is refused, each problem named (layer, prim, arc), unless
    ``allow_composition_errors``: then it loads as USD composed it, with the problems in ``Scene.warnings``.
    """
    try:
        description = describe(path, name=name, allow_composition_errors=allow_composition_errors)
    except SceneError as exc:
        from .author import BUILTIN_NAMES

        if str(exc).endswith(": no such file") and str(path) in BUILTIN_NAMES:
            raise SceneError(f"{exc} ({path} is a built-in scene: scenes.load_builtin({str(path)!r}), or "
                             f"scenes.resolve({str(path)!r}) for a built-in name or a path)") from None
        raise
    return build_scene(description)
