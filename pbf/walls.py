"""The tissue walls as a signed-distance grid (issue 16): contacts in O(1) a particle, without walking the BVH.

At model build the united tissue solid's signed distance φ (cm, negative inside) is sampled on a regular grid of
cell ``SimParams.wall_cell`` over the solid's bounding box plus a margin: exactly (the closest point of the
``wp.Mesh``, the winding number's sign) within ``wall_band`` of the surface, from a coarse exact grid beyond
(``kernels.sample_wall_sdf``, ``refine_wall_sdf``); every boundary pass then reads φ and ∇φ by trilinear
interpolation (``kernels.find_wall_contacts`` / ``apply_wall_contacts``). The exact mesh query stays available as
``SimParams(walls="mesh")``; the default, ``"auto"``, takes the grid wherever it fits in ``MAX_WALL_CELLS`` cells.

Accuracy (tests/test_walls.py measures it against the mesh query): where φ is smooth the interpolation error is of
order cell² × curvature; along the kinks of φ, which start at unfilleted concave edges of the solid (an obstacle
standing on the floor), it is of order cell/4, and there it underestimates φ, so particles stay a hair further from
the corner, never closer, as long as the pushes suffice: where three faces meet, the default two pushes a pass
(``SimParams.wall_pushes``) can leave a particle pressed into the corner inside its radius of the third face. A
grid is built once per (mesh, cell, margin, device) and shared by every model of the
process that needs the same one (the MPC's rollouts, the start candidates, the tests).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from hemosuction import kernels as K

MAX_WALL_CELLS = 1 << 26
"""Largest distance grid (64 M cells, 256 MB of float32); a finer ``wall_cell`` over a larger solid is refused."""

COARSE = 4
"""The coarse grid of a build takes every COARSE-th point."""
SLAB_CELLS = 1 << 21
"""Cells sampled per launch of a build."""

_CACHE: dict = {}
_CACHE_SIZE = 8
CACHE_BYTES = 256 << 20
"""The grids a process keeps for reuse: at most 8 and 256 MB (the oldest go first; a model holds on to its own)."""


@dataclass(frozen=True)
class WallGrid:
    """The signed distance of the tissue solid on a grid, and where the grid lies."""

    sdf: wp.array
    """φ at the grid points [cm], negative inside the solid, shape ``dims``."""
    origin: tuple[float, float, float]
    """The grid point (0, 0, 0) [cm]."""
    cell: float
    """Spacing of the grid points [cm]."""
    build_seconds: float = 0.0
    """How long sampling it took [s] (once per process and solid; a model that reuses it took none)."""

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.dims)) * 4

    @property
    def dims(self) -> tuple[int, int, int]:
        return tuple(int(d) for d in self.sdf.shape)

    @property
    def upper(self) -> np.ndarray:
        """The last grid point [cm]."""
        return np.asarray(self.origin) + (np.asarray(self.dims) - 1) * self.cell

    @classmethod
    def build(cls, mesh: wp.Mesh, vertices: np.ndarray, triangles: np.ndarray, *, cell: float, margin: float,
              band: float, device) -> "WallGrid":
        """The grid of a tissue solid (``mesh`` of ``vertices`` [cm] and ``triangles``) with ``cell`` spacing over its
        bounding box grown by ``margin`` [cm], exact within ``band`` of the surface [cm]; the same arrays as an
        earlier call with the same solid and settings."""
        device = wp.get_device(device)
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        t = np.ascontiguousarray(triangles, dtype=np.int32)
        digest = hashlib.sha256(v.tobytes() + b"|" + t.tobytes()).hexdigest()
        key = (digest, float(cell), float(margin), float(band), device.alias)
        grid = _CACHE.pop(key, None)
        if grid is not None:
            _CACHE[key] = grid  # the most recently used last: the oldest is the one dropped when the cache is full
            return grid
        started = time.perf_counter()
        lo, hi, dims = grid_box(v, cell, margin)
        cells = int(np.prod(dims, dtype=np.int64))
        if cells > MAX_WALL_CELLS:
            raise ValueError(
                f"SimParams.wall_cell = {cell:g} cm: the distance grid of this tissue solid would have "
                f"{dims[0]} x {dims[1]} x {dims[2]} = {cells:,} cells (at most {MAX_WALL_CELLS:,}); use a coarser "
                f"wall_cell or walls='mesh'"
            )
        # Coarse first (every COARSE-th point, exact), then the fine points near the surface exactly and the others
        # from the coarse grid (kernels/boundary.py refine_wall_sdf). The coarse interpolant is within
        # (√3 / 2) · its cell of φ (φ is 1-Lipschitz), which bounds what "near" must include.
        coarse_cell = COARSE * float(cell)
        coarse_dims = tuple(-(-(d - 1) // COARSE) + 1 for d in dims)
        coarse = wp.zeros(coarse_dims, dtype=float, device=device)
        reach = float(np.linalg.norm(hi - lo)) + 1.0
        wp.launch(K.sample_wall_sdf, dim=coarse_dims, inputs=[mesh.id, wp.vec3(*lo), coarse_cell, reach],
                  outputs=[coarse], device=device)
        error = 0.5 * np.sqrt(3.0) * coarse_cell
        sdf = wp.zeros(dims, dtype=float, device=device)
        # Slabs of about SLAB_CELLS cells: on the CPU a large grid takes seconds, and Python (a Ctrl-C) only gets a
        # word in between launches.
        slab = max(1, SLAB_CELLS // (dims[1] * dims[2]))
        for first in range(0, dims[0], slab):
            wp.launch(K.refine_wall_sdf, dim=(min(slab, dims[0] - first), dims[1], dims[2]),
                      inputs=[mesh.id, coarse, wp.vec3(*lo), coarse_cell, error, float(band), error, wp.vec3(*lo),
                              float(cell), first], outputs=[sdf], device=device)
        wp.synchronize_device(device)
        grid = cls(sdf=sdf, origin=tuple(float(x) for x in lo), cell=float(cell),
                   build_seconds=time.perf_counter() - started)
        _CACHE[key] = grid
        while len(_CACHE) > _CACHE_SIZE or sum(g.nbytes for g in _CACHE.values()) > CACHE_BYTES:
            _CACHE.pop(next(iter(_CACHE)))  # the least recently used first; the one just built stays
            if len(_CACHE) == 1:
                break
        return grid


def grid_box(vertices: np.ndarray, cell: float, margin: float) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int]]:
    """The first and last grid points [cm] and the grid's shape, for a solid of these vertices."""
    v = np.asarray(vertices, dtype=np.float32)
    lo = v.min(axis=0).astype(float) - margin
    hi = v.max(axis=0).astype(float) + margin
    return lo, hi, tuple(int(np.ceil((hi[a] - lo[a]) / cell)) + 1 for a in range(3))


def walls_for(params, mesh: wp.Mesh, vertices: np.ndarray, triangles: np.ndarray, device) -> WallGrid | None:
    """The grid a model with ``params`` (``SimParams``) meets its walls on, or None for the mesh query:
    ``walls="sdf"`` always the grid (refused if too large), ``"mesh"`` never, ``"auto"`` the grid where it has at
    most ``MAX_WALL_CELLS`` cells, else the mesh. The cells count the solid's bounding box grown by ``wall_margin``:
    at the default 0.05 cm cell, e.g. 20 × 10 × 20 cm or 35 × 4 × 35 cm fits, 40 × 10 × 40 cm does not."""
    if params.walls == "mesh":
        return None
    r, cell = params.particle_radius, params.wall_cell
    reach = params.kernel_radius if params.adhesion != 0.0 else 0.0
    margin = wall_margin(r, cell, reach)
    if params.walls == "auto":
        dims = grid_box(vertices, cell, margin)[2]
        if int(np.prod(dims, dtype=np.int64)) > MAX_WALL_CELLS:
            return None
    return WallGrid.build(mesh, vertices, triangles, cell=cell, margin=margin, band=wall_band(r, cell, reach),
                          device=device)


def wall_band(particle_radius: float, cell: float, reach: float = 0.0) -> float:
    """Within what distance of the surface the grid is exact [cm]: where particles are pushed (φ < r), and the
    cells around them that the gradient reads; with adhesion (``reach`` = the kernel radius), as far as it acts."""
    return max(float(particle_radius), float(reach)) + 2.0 * float(cell)


def wall_margin(particle_radius: float, cell: float, reach: float = 0.0) -> float:
    """How far the grid reaches beyond the solid's bounding box [cm]: beyond it φ is only bounded from below, so it
    must reach past every place a particle can be pushed from (φ < r) with room for a trace's steps, and with
    adhesion (``reach`` = the kernel radius) past where it acts."""
    return max(2.0 * float(particle_radius) + 4.0 * float(cell), float(reach) + 4.0 * float(cell))


__all__ = ["WallGrid", "walls_for", "grid_box", "wall_band", "wall_margin", "MAX_WALL_CELLS"]
