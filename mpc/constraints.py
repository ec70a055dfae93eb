"""Where the nozzle may go (paper §III-C; DESIGN §3b): a box above the tissue, out of the obstacles (inflated), and
at most ``max_step`` per step in every coordinate.

``ToolConstraints`` holds the feasible set; the projection onto it is the kernels' (``kernels/plan.py``:
``project_tool_point``, the same function that Algorithm 2's update uses on the device), launched on the device the
constraints were made for, in float32.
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
    """Lower corner of the box the tip stays in [cm]; its y is the lowest tip height (the tissue top)."""
    upper: np.ndarray
    """Upper corner of that box [cm]."""
    obstacles: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    """Obstacle bounds (min, max) [cm], already inflated; the tip is pushed out of them in x–z."""
    max_step: float = 0.05
    """Largest move per step in each coordinate (infinity norm) [cm] (0.05 cm = 0.5 mm, paper §IV-A)."""
    device: str | None = None
    """Warp device the projections run on (None: Warp's default)."""

    def __post_init__(self) -> None:
        self.lower = np.asarray(self.lower, dtype=float)
        self.upper = np.asarray(self.upper, dtype=float)
        self._device_arrays: dict = {}
        self._point_arrays: dict = {}

    @classmethod
    def from_scene(cls, scene, *, max_step: float = 0.05, inflate: float = 0.5, device=None) -> "ToolConstraints":
        """The scene's tool box and its obstacles inflated by ``inflate`` [cm] in x and z."""
        pad = np.array([inflate, 0.0, inflate])
        obstacles = [(np.asarray(lo, float) - pad, np.asarray(hi, float) + pad) for lo, hi in scene.obstacle_boxes]
        return cls(lower=np.asarray(scene.tool_min, float), upper=np.asarray(scene.tool_max, float),
                   obstacles=obstacles, max_step=float(max_step),
                   device=None if device is None else str(wp.get_device(device)))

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
            self._device_arrays[dev.alias] = limits
        return self._device_arrays[dev.alias]

    def project_points(self, points) -> np.ndarray:
        """The feasible point nearest to each of ``points`` (shape (..., 3)) [cm]: the box, then out of each obstacle
        through its nearest x–z side that lies in the box (any side if none does). One launch of
        ``kernels.project_tool_points``; float32, returned as float64."""
        p = np.asarray(points, dtype=float)
        flat = np.ascontiguousarray(p.reshape(-1, 3), dtype=np.float32)
        if len(flat) == 0:
            return p.copy()
        dev = wp.get_device(self.device)
        key = (dev.alias, len(flat))
        if key not in self._point_arrays:  # kept, launch and all: a closed loop projects every step
            points_in = wp.empty(len(flat), dtype=wp.vec3, device=dev)
            points_out = wp.empty(len(flat), dtype=wp.vec3, device=dev)
            launch = wp.launch(K.project_tool_points, dim=len(flat), inputs=[self.limits(dev), points_in],
                               outputs=[points_out], device=dev, record_cmd=True)
            self._point_arrays[key] = (points_in, points_out, launch)
        points_in, points_out, launch = self._point_arrays[key]
        points_in.assign(flat)
        launch.launch()
        return points_out.numpy().astype(float).reshape(p.shape)

    def project_point(self, p) -> np.ndarray:
        """The feasible point nearest to ``p`` (``project_points`` of one point)."""
        return self.project_points(p)
