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

    def project_point(self, p) -> np.ndarray:
        """The feasible point nearest to ``p`` (box, then out of each obstacle through its nearest x–z side)."""
        q = np.clip(np.asarray(p, dtype=float), self.lower, self.upper)
        for lo, hi in self.obstacles:
            if np.all(q > lo) and np.all(q < hi):
                # Leave through the nearest vertical side (the tool is a vertical column: never under an obstacle).
                exits = [(q[0] - lo[0], 0, lo[0]), (hi[0] - q[0], 0, hi[0]), (q[2] - lo[2], 2, lo[2]),
                         (hi[2] - q[2], 2, hi[2])]
                exits = [e for e in exits if self.lower[e[1]] <= e[2] <= self.upper[e[1]]] or exits
                _, axis, value = min(exits)
                q[axis] = value
        return q

    def clip_step(self, previous, target) -> np.ndarray:
        """``target`` moved toward ``previous`` so that no coordinate changes by more than ``max_step``."""
        prev = np.asarray(previous, dtype=float)
        return prev + np.clip(np.asarray(target, dtype=float) - prev, -self.max_step, self.max_step)

    def project_trajectory(self, start, trajectory) -> np.ndarray:
        """Each point of ``trajectory`` (shape (h, 3)) made feasible and reachable from the one before, starting
        from ``start`` (the nozzle now)."""
        traj = np.asarray(trajectory, dtype=float).reshape(-1, 3)
        out = np.empty_like(traj)
        prev = np.asarray(start, dtype=float)
        for t in range(len(traj)):
            prev = self.project_point(self.clip_step(prev, self.project_point(traj[t])))
            out[t] = prev
        return out
