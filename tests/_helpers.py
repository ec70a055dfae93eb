"""Helpers shared by the tests (imported as ``_helpers``; pytest puts tests/ on the path)."""

from __future__ import annotations

import numpy as np
import warp as wp


def brute_neighbors(x: np.ndarray, active: np.ndarray, radius: float, per_world: int | None = None):
    """Sorted neighbour sets by brute force (the reference for the hash-grid lists)."""
    n = len(x)
    per_world = per_world or n
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    same = (np.arange(n)[:, None] // per_world) == (np.arange(n)[None, :] // per_world)
    ok = (d2 < radius * radius) & active[:, None] & active[None, :] & same
    np.fill_diagonal(ok, False)
    return [np.flatnonzero(ok[i]) if active[i] else np.array([], dtype=int) for i in range(n)]


def neighbor_arrays(x: np.ndarray, radius: float, capacity: int = 64, device="cpu"):
    """Brute-force neighbour list, count and a zero overflow counter as Warp arrays (all particles active)."""
    sets = brute_neighbors(x, np.ones(len(x), bool), radius)
    table = np.full((len(x), capacity), -1, dtype=np.int32)
    for i, s in enumerate(sets):
        table[i, : len(s)] = s
    counts = np.array([len(s) for s in sets], dtype=np.int32)
    return wp.array(table, dtype=int, device=device), wp.array(counts, dtype=int, device=device)


def nan_vec3(n: int, requires_grad: bool = True, device="cpu"):
    """An output array pre-filled with NaN, so anything a kernel forgets to write shows up."""
    return wp.array(np.full((n, 3), np.nan, np.float32), dtype=wp.vec3, device=device, requires_grad=requires_grad)


def nan_scalars(n: int, requires_grad: bool = True, device="cpu"):
    """A float output array pre-filled with NaN."""
    return wp.array(np.full(n, np.nan, np.float32), dtype=float, device=device, requires_grad=requires_grad)


def neighbor_rows(x, active, per_world, radius, capacity=200, domain=(0.0, 5.0), threads=None, max_dense=None,
                  device="cpu"):
    """Rows, counts and overflow of ``pbf.NeighborGrid`` over points ``x`` (optionally with a hashed table or
    another thread split)."""
    import hemosuction.pbf.neighbors as N

    n = len(x)
    saved = N.MAX_DENSE_CELLS
    if max_dense is not None:
        N.MAX_DENSE_CELLS = max_dense
    try:
        grid = N.NeighborGrid(domain_min=[domain[0]] * 3, domain_max=[domain[1]] * 3, search_radius=radius,
                              particle_count=n, particles_per_world=per_world, max_neighbors=capacity, device=device)
    finally:
        N.MAX_DENSE_CELLS = saved
    if threads is not None:
        grid.query_threads, grid.sort_threads = threads
    nbr = wp.full((n, capacity), -7, dtype=int, device=device)
    cnt = wp.full(n, -7, dtype=int, device=device)
    overflow = wp.zeros(1, dtype=int, device=device)
    grid.build(wp.array(np.asarray(x, np.float32), dtype=wp.vec3, device=device),
               wp.array(active.astype(np.int32), dtype=int, device=device), nbr, cnt, overflow)
    return grid, nbr.numpy(), cnt.numpy(), int(overflow.numpy()[0])


def tilted_camera(scene, degrees: float):
    """``scenes.default_camera(scene)`` turned about x by ``degrees`` through the domain's centre."""
    from hemosuction.scenes import Camera, default_camera

    cam = default_camera(scene)
    middle = 0.5 * (scene.domain_min + scene.domain_max)
    a = np.radians(degrees)
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    pose = cam.pose.copy()
    pose[:3, :3] = rot @ pose[:3, :3]
    pose[:3, 3] = middle + rot @ (pose[:3, 3] - middle)
    return Camera(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, pose=pose, width=cam.width, height=cam.height)


THIN_WALL_PATHS = np.array([
    # (start, predicted end) of one step: down through the floor (y < 1) first, then its slide along the floor's
    # plane ends inside the thin wall (1.4 < x < 2), 0.2 cm from its far face and 0.4 from its near face
    [(2.5, 1.3, 2.5), (1.6, 0.3, 3.5)],
    [(2.6, 1.4, 4.0), (1.62, 0.5, 3.2)],
    [(2.4, 1.35, 1.5), (1.55, 0.45, 2.4)],
], np.float32)
"""Paths of one step in the basin of ``thin_wall_model`` whose slide along the crossed floor ends past the middle of
the thin wall beside it."""


def thin_wall_scene(particles: int = 8):
    """A floor (top at y = 1, 1 cm thick, on the domain's bottom) and a wall 0.6 cm thin standing on it (1.4 < x <
    2, up to y = 8) across a 6 × 6 cm domain (``scenes.Scene``, the box scene's bleed)."""
    from hemosuction.scenes.box import box_scene, box_solid
    from hemosuction.scenes.geometry import union_solids
    scene = box_scene(size=(6.0, 6.0), max_particles=particles)
    boxes = [([-1.0, 0.0, -1.0], [7.0, 1.0, 7.0]), ([1.4, 0.0, -1.0], [2.0, 8.0, 7.0])]
    scene.tissue_vertices, scene.tissue_triangles = union_solids([box_solid(*b) for b in boxes], "<test>",
                                                                 ["floor", "thin wall"])
    return scene


def thin_wall_model(walls: str, particles: int = 8, emitter=None, **params):
    """``thin_wall_scene``'s basin, fluid on both sides of the wall; the given ``scenes.EmitterSpec``, or none (the
    fluid is what a test places)."""
    from dataclasses import replace
    from hemosuction.pbf import Model, SimParams
    scene = thin_wall_scene(particles)
    if emitter is None:
        emitter = replace(scene.emitter)
        emitter.start_step = 10**9
    return Model.from_scene(scene, params=SimParams(walls=walls, **params), emitters=[emitter])
