"""The cavity seen from above, per world: where the blood is and how deep, and the tissue's height.

``BloodMap(model, shape)`` lays a grid of square pixels over the x–z extent of the domain (or a given region),
centred, the pixel size the larger of the two extents over the grid's columns / rows. ``depth(state)`` is the blood's
depth [cm] in every pixel of every world: each active particle stands for ``particle_volume`` (default: the rest
spacing cubed, the volume a particle of the rest lattice fills, as ``scenes.from_observation`` counts it) spread
over the pixels within ``radius`` of it (``kernels.splat_blood_depth``), so Σ depth × pixel area is the volume of
the blood inside the map [cm³ = ml]. ``heights`` is the tissue's top under each pixel [cm] (rays cast down at
construction). Image right = +x, image down = +z.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from hemosuction import kernels as K

from .model import Model, State

DEPTH_SCALE = float(2**20)
"""Fixed-point units per cm in which the depth map is summed (order-independent, bit-identical runs): a depth is
exact to 1e-6 cm and may reach 2047 cm."""


class BloodMap:
    """A top-down map of every world of ``model`` (module docstring); ``shape`` = (rows, columns)."""

    def __init__(self, model: Model, shape=(32, 32), *, region=None, radius: float | None = None,
                 particle_volume: float | None = None):
        rows, cols = (int(n) for n in shape)
        if rows < 1 or cols < 1:
            raise ValueError(f"BloodMap: shape must be two positive pixel counts (rows, columns), got {shape!r}")
        self.model = model
        lo, hi = (np.asarray(model.domain_min, float), np.asarray(model.domain_max, float)) if region is None else (
            np.asarray(region[0], float), np.asarray(region[1], float))
        extent = np.array([hi[0] - lo[0], hi[2] - lo[2]])
        if not np.all(extent > 0):
            raise ValueError(f"BloodMap: the region's x–z extent must be positive, got {extent.tolist()} cm")
        self.pixel_size = float(max(extent[0] / cols, extent[1] / rows))
        """Side of a square pixel [cm]."""
        centre = np.array([lo[0] + hi[0], lo[2] + hi[2]]) / 2.0
        self.origin = centre - 0.5 * self.pixel_size * np.array([cols, rows])
        """(x, z) of the map's corner at pixel (0, 0)'s outer edge [cm]."""
        spacing = model.params.rest_spacing
        self.radius = float(max(spacing if radius is None else radius, self.pixel_size))
        """How far a particle's volume spreads in x–z [cm] (at least a pixel)."""
        self.particle_volume = float(spacing**3 if particle_volume is None else particle_volume)
        """Volume one particle stands for [cm³]."""
        self.shape = (rows, cols)
        dev = model.device
        self._depth = wp.zeros((model.num_worlds, rows, cols), dtype=wp.int32, device=dev)
        self._launches: dict = {}
        heights = wp.zeros((rows, cols), dtype=float, device=dev)
        top = float(model.domain_max[1]) + 1.0
        wp.launch(K.cast_height_rays, dim=(rows, cols),
                  inputs=[model.mesh.id, wp.vec2(*self.origin), self.pixel_size, top, float(model.domain_min[1])],
                  outputs=[heights], device=dev)
        self.heights = heights.numpy()
        """Height of the tissue's top under each pixel's centre [cm], shape (rows, columns) (the domain's floor where
        a ray meets no tissue)."""

    @property
    def pixel_area(self) -> float:
        """Area of one pixel [cm²]."""
        return self.pixel_size**2

    def pixel_centres(self) -> np.ndarray:
        """(x, z) of every pixel's centre [cm], shape (rows, columns, 2)."""
        rows, cols = self.shape
        u, v = np.meshgrid(np.arange(cols), np.arange(rows))
        return np.stack([self.origin[0] + (u + 0.5) * self.pixel_size, self.origin[1] + (v + 0.5) * self.pixel_size],
                        axis=-1)

    def pixel_of(self, points) -> np.ndarray:
        """(row, column) of the pixel each (x, y, z) point [cm] lies over (may fall outside the map), shape (..., 2)."""
        p = np.asarray(points, float)
        return np.stack([np.floor((p[..., 2] - self.origin[1]) / self.pixel_size),
                         np.floor((p[..., 0] - self.origin[0]) / self.pixel_size)], axis=-1).astype(int)

    def depth(self, state: State) -> np.ndarray:
        """The blood's depth in every pixel of every world [cm], shape (num_worlds, rows, columns), float32."""
        self._depth.zero_()
        key = (state.particle_x.ptr, state.particle_status.ptr)
        launch = self._launches.get(key)
        if launch is None:  # recorded once per state (an episode ping-pongs two)
            model = self.model
            if len(self._launches) >= 8:
                self._launches.clear()
            launch = self._launches[key] = wp.launch(
                K.splat_blood_depth, dim=model.particle_count,
                inputs=[model.particles_per_world, wp.vec2(*self.origin), self.pixel_size, self.radius,
                        self.particle_volume, DEPTH_SCALE, state.particle_x, state.particle_status],
                outputs=[self._depth], device=model.device, record_cmd=True)
        launch.launch()
        return self._depth.numpy().astype(np.float32) * np.float32(1.0 / DEPTH_SCALE)


__all__ = ["BloodMap", "DEPTH_SCALE"]
