"""Where the nozzle may go (paper §III-C; DESIGN §3b): a box above the tissue, out of the obstacles (inflated), and
at most ``max_step`` per step in every coordinate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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

    @classmethod
    def from_scene(cls, scene, *, max_step: float = 0.05, inflate: float = 0.5) -> "ToolConstraints":
        """The scene's tool box and its obstacles inflated by ``inflate`` [cm] in x and z."""
        pad = np.array([inflate, 0.0, inflate])
        obstacles = [(np.asarray(lo, float) - pad, np.asarray(hi, float) + pad) for lo, hi in scene.obstacle_boxes]
        return cls(lower=np.asarray(scene.tool_min, float), upper=np.asarray(scene.tool_max, float),
                   obstacles=obstacles, max_step=float(max_step))

    def project_points(self, points) -> np.ndarray:
        """The feasible point nearest to each of ``points`` (shape (..., 3)): the box, then out of each obstacle
        through its nearest x–z side that lies in the box (any side if none does). Vectorised over the points."""
        q = np.clip(np.asarray(points, dtype=float), self.lower, self.upper)
        flat = q.reshape(-1, 3)
        for lo, hi in self.obstacles:
            inside = np.all(flat > lo, axis=1) & np.all(flat < hi, axis=1)
            if not inside.any():
                continue
            p = flat[inside]
            # Exits in the order (x low, x high, z low, z high): argmin's first minimum then breaks ties as the
            # tuple order (distance, axis, value) would. The tool is a vertical column: never under an obstacle.
            dist = np.stack([p[:, 0] - lo[0], hi[0] - p[:, 0], p[:, 2] - lo[2], hi[2] - p[:, 2]], axis=1)
            axis = np.array([0, 0, 2, 2])
            value = np.array([lo[0], hi[0], lo[2], hi[2]])
            in_box = (self.lower[axis] <= value) & (value <= self.upper[axis])
            choice = np.argmin(np.where(in_box, dist, np.inf) if in_box.any() else dist, axis=1)
            p[np.arange(len(p)), axis[choice]] = value[choice]
            flat[inside] = p
        return flat.reshape(q.shape)

    def project_point(self, p) -> np.ndarray:
        """The feasible point nearest to ``p`` (``project_points`` of one point)."""
        return self.project_points(p)

    def clip_step(self, previous, target) -> np.ndarray:
        """``target`` moved toward ``previous`` so that no coordinate changes by more than ``max_step``
        (broadcasts over leading axes)."""
        prev = np.asarray(previous, dtype=float)
        return prev + np.clip(np.asarray(target, dtype=float) - prev, -self.max_step, self.max_step)

    def project_trajectories(self, start, trajectories) -> np.ndarray:
        """Each point of every trajectory (shape (b, h, 3)) made feasible and reachable from the one before,
        starting from ``start`` (shape (b, 3), the nozzle of each); vectorised over the b trajectories."""
        traj = np.asarray(trajectories, dtype=float)
        out = np.empty_like(traj)
        prev = np.broadcast_to(np.asarray(start, dtype=float), (traj.shape[0], 3))
        for t in range(traj.shape[1]):
            prev = self.project_points(self.clip_step(prev, self.project_points(traj[:, t])))
            out[:, t] = prev
        return out

    def project_trajectory(self, start, trajectory) -> np.ndarray:
        """Each point of ``trajectory`` (shape (h, 3)) made feasible and reachable from the one before, starting
        from ``start`` (the nozzle now)."""
        traj = np.asarray(trajectory, dtype=float).reshape(1, -1, 3)
        return self.project_trajectories(np.asarray(start, dtype=float).reshape(1, 3), traj)[0]
