"""Where the nozzle may go (paper §III-C; DESIGN §3b): a box, out of the obstacles (inflated), never into the tissue,
and at most ``max_step`` per step in every coordinate.

The paper's box has one lowest tip height, the tissue's top; a cavity whose tissue is not flat (a ridge between
pools, a bowl's sloping sides) would let the tip reach into the tissue wherever it rises above the box's floor. So
the tip also stays above the **floor**: the tissue's top seen from above, measured once on an x–z grid of the box
(``kernels.measure_tool_floor``, rays straight down onto the scene's tissue mesh) and read bilinearly; where the
tissue reaches above the box's top the tip is held at that top. A step that would climb more than ``max_step``
goes only as far sideways as the tip can climb (``kernels.step_tool_point``). On a flat floor under the box (the
paper's cavities' pools) nothing changes.

``ToolConstraints`` holds the feasible set; the projection onto it is the kernels' (``kernels/plan.py``:
``project_tool_point`` and ``step_tool_point``, the functions that Algorithm 2's update uses on the device),
launched on the device the constraints were made for, in float32.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from hemosuction import kernels as K


@dataclass(kw_only=True)
class ToolConstraints:
    """The nozzle tip's feasible set and its speed limit."""

    lower: np.ndarray
    """Lower corner of the box the tip stays in [cm]; its y is the lowest tip height anywhere (the tissue's lowest
    top)."""
    upper: np.ndarray
    """Upper corner of that box [cm]."""
    obstacles: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    """Obstacle bounds (min, max) [cm], already inflated; the tip is pushed out of them in x–z."""
    max_step: float = 0.05
    """Largest move per step in each coordinate (infinity norm) [cm] (0.05 cm = 0.5 mm, paper §IV-A)."""
    device: str | None = None
    """Warp device the projections run on (None: Warp's default)."""
    floor: np.ndarray | None = None
    """The lowest tip height [cm] at the nodes of an x–z grid, shape (nx, nz), node (i, k) at ``floor_origin`` +
    ``floor_cell`` · (i, k) (``measure_floor``); None: the box's own floor, ``lower[1]``, everywhere."""
    floor_origin: np.ndarray | None = None
    """x and z of the floor's node (0, 0) [cm] (None: the box's lower corner)."""
    floor_cell: float = 0.1
    """The floor grid's node spacing [cm]."""

    def __post_init__(self) -> None:
        self.lower = np.asarray(self.lower, dtype=float)
        self.upper = np.asarray(self.upper, dtype=float)
        if self.floor is None:
            self.floor = np.full((1, 1), self.lower[1])
        self.floor = np.asarray(self.floor, dtype=float)
        if self.floor.ndim != 2 or min(self.floor.shape) < 1:
            raise ValueError(f"ToolConstraints.floor must be a non-empty (nx, nz) grid, not shape {self.floor.shape}")
        self.floor_origin = np.asarray(self.lower[[0, 2]] if self.floor_origin is None else self.floor_origin, float)
        if not self.floor_cell > 0:
            raise ValueError(f"ToolConstraints.floor_cell must be > 0 cm, not {self.floor_cell}")
        self._device_arrays: dict = {}
        self._point_arrays: dict = {}

    @classmethod
    def from_scene(cls, scene, *, max_step: float = 0.05, inflate: float = 0.5, floor_cell: float = 0.1,
                   device=None) -> "ToolConstraints":
        """The scene's tool box, its obstacles inflated by ``inflate`` [cm] in x and z, and the floor of its tissue
        (``measure_floor``) on a grid of ``floor_cell`` [cm]."""
        pad = np.array([inflate, 0.0, inflate])
        obstacles = [(np.asarray(lo, float) - pad, np.asarray(hi, float) + pad) for lo, hi in scene.obstacle_boxes]
        lower, upper = np.asarray(scene.tool_min, float), np.asarray(scene.tool_max, float)
        floor = measure_floor(scene.tissue_vertices, scene.tissue_triangles, lower, upper, floor_cell)
        return cls(lower=lower, upper=upper, obstacles=obstacles, max_step=float(max_step),
                   device=None if device is None else str(wp.get_device(device)), floor=floor,
                   floor_origin=lower[[0, 2]], floor_cell=float(floor_cell))

    def limits(self, device=None) -> K.ToolLimits:
        """The constraints as the plan kernels take them (``kernels.ToolLimits``), on ``device`` (default: the
        constraints' own); made once a device."""
        dev = wp.get_device(device if device is not None else self.device)
        if dev.alias not in self._device_arrays:
            limits = K.ToolLimits()
            limits.lower, limits.upper = wp.vec3(*self.lower), wp.vec3(*self.upper)
            limits.obstacle_lo = wp.array(np.asarray([o[0] for o in self.obstacles], np.float32).reshape(-1, 3),
                                          dtype=wp.vec3, device=dev)
            limits.obstacle_hi = wp.array(np.asarray([o[1] for o in self.obstacles], np.float32).reshape(-1, 3),
                                          dtype=wp.vec3, device=dev)
            limits.max_step = float(self.max_step)
            limits.floor = wp.array(np.asarray(self.floor, np.float32), dtype=float, device=dev)
            limits.floor_origin = wp.vec2(*self.floor_origin)
            limits.floor_cell = float(self.floor_cell)
            self._device_arrays[dev.alias] = limits
        return self._device_arrays[dev.alias]

    def project_points(self, points) -> np.ndarray:
        """The feasible point nearest to each of ``points`` (shape (..., 3)) [cm]: the box, then out of each obstacle
        through its nearest x–z side that lies in the box (any side if none does), then up onto the floor. One
        launch of ``kernels.project_tool_points``; float32, returned as float64."""
        return self._launch(K.project_tool_points, points)

    def step_points(self, previous, targets) -> np.ndarray:
        """Each tool step from the feasible ``previous`` toward ``targets`` (both (..., 3)) [cm]: the target clipped
        to ``max_step`` and made feasible, going only as far sideways as the tip can climb in one step where the
        floor rises steeply (``kernels.step_tool_point``). One launch; float32, returned as float64."""
        return self._launch(K.step_tool_points, previous, targets)

    def floor_at(self, points) -> np.ndarray:
        """The lowest tip height [cm] under each of ``points`` (..., 3) [cm] (their y unused): the floor read as the
        projection reads it. Shape (...)."""
        p = np.asarray(points, dtype=float)
        flat = np.ascontiguousarray(p.reshape(-1, 3), dtype=np.float32)
        dev = wp.get_device(self.device)
        out = wp.empty(len(flat), dtype=float, device=dev)
        if len(flat):
            wp.launch(K.read_tool_floor, dim=len(flat), inputs=[self.limits(dev), wp.array(flat, dtype=wp.vec3,
                      device=dev)], outputs=[out], device=dev)
        return out.numpy().astype(float).reshape(p.shape[:-1])

    def _launch(self, kernel, *arrays) -> np.ndarray:
        p = np.broadcast_arrays(*[np.asarray(a, dtype=float) for a in arrays])
        flat = [np.ascontiguousarray(a.reshape(-1, 3), dtype=np.float32) for a in p]
        if len(flat[0]) == 0:
            return p[-1].copy()
        dev = wp.get_device(self.device)
        key = (kernel.key, dev.alias, len(flat[0]))
        if key not in self._point_arrays:  # kept, launch and all: a closed loop steps every step
            ins = [wp.empty(len(flat[0]), dtype=wp.vec3, device=dev) for _ in flat]
            out = wp.empty(len(flat[0]), dtype=wp.vec3, device=dev)
            launch = wp.launch(kernel, dim=len(flat[0]), inputs=[self.limits(dev), *ins], outputs=[out], device=dev,
                               record_cmd=True)
            self._point_arrays[key] = (ins, out, launch)
        ins, out, launch = self._point_arrays[key]
        for a, f in zip(ins, flat):
            a.assign(f)
        launch.launch()
        return out.numpy().astype(float).reshape(p[-1].shape)

    def project_point(self, p) -> np.ndarray:
        """The feasible point nearest to ``p`` (``project_points`` of one point)."""
        return self.project_points(p)


FLOOR_SNAP = 1.0e-4
"""A floor height within this of the box's bottom [cm] is the bottom (``kernels.measure_tool_floor``): float32
rounding of the rays, not tissue."""


def measure_floor(vertices, triangles, lower, upper, cell: float = 0.1) -> np.ndarray:
    """The lowest tip height over the tissue ``vertices``/``triangles`` [cm] at the nodes of an x–z grid from the
    box's lower corner with spacing ``cell`` [cm], covering the box (shape (nx, nz)): where a ray straight down
    from the box's top first meets the tissue, the box's top where that point is inside the tissue, the box's
    bottom where there is no tissue above it or within ``FLOOR_SNAP`` of it (``kernels.measure_tool_floor``, on
    the CPU, once a scene)."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    shape = tuple(int(np.ceil((upper[a] - lower[a]) / cell - 1e-6)) + 1 for a in (0, 2))
    mesh = wp.Mesh(points=wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device="cpu"),
                   indices=wp.array(np.asarray(triangles, np.int32).ravel(), dtype=int, device="cpu"))
    out = wp.empty(shape, dtype=float, device="cpu")
    wp.launch(K.measure_tool_floor, dim=shape, device="cpu", inputs=[mesh.id, wp.vec2(lower[0], lower[2]),
              float(cell), float(lower[1]), float(upper[1]), FLOOR_SNAP], outputs=[out])
    return out.numpy().astype(float)
