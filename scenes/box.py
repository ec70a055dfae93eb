"""A box-shaped cavity built in code (no USD): the small scene of the tests and the benchmarks."""

from __future__ import annotations

import numpy as np

from .scene import EmitterSpec, Landmarks, Scene, SuctionSpec


def box_solid(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and outward triangles of the axis-aligned box [lo, hi] [cm] (a watertight solid)."""
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    corners = np.array(
        [[(hi if (k >> a) & 1 else lo)[a] for a in range(3)] for k in range(8)], dtype=float
    )  # corner k has bit a set where its coordinate a is hi
    # Two triangles per face, counter-clockwise seen from outside.
    quads = [
        (0, 4, 6, 2),  # x = lo
        (1, 3, 7, 5),  # x = hi
        (0, 1, 5, 4),  # y = lo
        (2, 6, 7, 3),  # y = hi
        (0, 2, 3, 1),  # z = lo
        (4, 5, 7, 6),  # z = hi
    ]
    tris = []
    for a, b, c, d in quads:
        tris += [(a, b, c), (a, c, d)]
    return corners, np.array(tris, dtype=np.int64)


def box_scene(
    *,
    size=(6.0, 6.0),
    floor_height: float = 1.0,
    y_goal: float = 9.0,
    emitter_position=None,
    emitter_direction=(1.0, 0.0, 0.0),
    max_particles: int = 200,
    rate: float = 1.0,
    speed: float = 5.0,
) -> Scene:
    """A flat tissue floor (top at ``floor_height``) under a domain of ``size`` = (x, z) [cm], walls at the domain
    box; a bleed near the x = 0 side, jetting along +x; the nozzle starting above the far side."""
    sx, sz = (float(v) for v in size)
    vertices, triangles = box_solid([-1.0, 0.0, -1.0], [sx + 1.0, floor_height, sz + 1.0])
    if emitter_position is None:
        emitter_position = (1.0, floor_height, 0.5 * sz)
    return Scene(
        name="box",
        tissue_vertices=vertices,
        tissue_triangles=triangles,
        emitter=EmitterSpec(
            position=np.asarray(emitter_position, dtype=float),
            direction=np.asarray(emitter_direction, dtype=float),
            rate=rate,
            speed=speed,
            max_particles=max_particles,
        ),
        suction=SuctionSpec(start=np.array([sx - 1.0, floor_height, 0.5 * sz]), y_goal=y_goal),
        domain_min=np.array([0.0, 0.0, 0.0]),
        domain_max=np.array([sx, y_goal + 1.0, sz]),
        tool_min=np.array([0.0, floor_height, 0.0]),
        tool_max=np.array([sx, y_goal, sz]),
        landmarks=Landmarks(
            flow_ends=[np.array([sx - 1.0, floor_height, 0.5 * sz])],
            flow_middle=np.array([0.5 * sx, floor_height, 0.5 * sz]),
        ),
    )
