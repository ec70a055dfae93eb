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
