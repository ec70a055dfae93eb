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
