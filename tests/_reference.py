"""An independent float64 reference of Algorithm 2 and of the tool's constraints (paper §IV-A, DESIGN §3b), in numpy,
written from the paper and the authors' settings rather than from the kernels: ``mpc.MPCController`` and
``mpc.ToolConstraints`` (kernels/plan.py, float32 on the device) are tested against it. The package has no host copy
of it; only the tests do.
"""

from __future__ import annotations

import numpy as np


def floor_height(floor, x, z) -> np.ndarray:
    """The lowest tip height at (x, z): ``floor`` = (grid (nx, nz) [cm], origin (x, z) [cm], spacing [cm]) read
    bilinearly, the grid's edge value beyond it; None: no floor (−∞)."""
    x, z = np.asarray(x, float), np.asarray(z, float)
    if floor is None:
        return np.full(np.broadcast(x, z).shape, -np.inf)
    grid, origin, cell = np.asarray(floor[0], float), np.asarray(floor[1], float), float(floor[2])
    u = np.clip((x - origin[0]) / cell, 0.0, grid.shape[0] - 1)
    v = np.clip((z - origin[1]) / cell, 0.0, grid.shape[1] - 1)
    i0, k0 = np.floor(u).astype(int), np.floor(v).astype(int)
    i1, k1 = np.minimum(i0 + 1, grid.shape[0] - 1), np.minimum(k0 + 1, grid.shape[1] - 1)
    a, b = u - i0, v - k0
    return ((1 - a) * (1 - b) * grid[i0, k0] + (1 - a) * b * grid[i0, k1] + a * (1 - b) * grid[i1, k0]
            + a * b * grid[i1, k1])


def project_points(lower, upper, obstacles, points, floor=None) -> np.ndarray:
    """The feasible point nearest to each point (..., 3): into the box [lower, upper], then out of each (inflated)
    obstacle through its nearest x–z side whose coordinate lies in the box (any side if none does); ties go to the
    first of x low, x high, z low, z high; then up onto the ``floor`` (``floor_height``), not above the box. The
    tool is a vertical column, so it never leaves an obstacle upward, and leaves the tissue only upward."""
    q = np.clip(np.asarray(points, dtype=float), lower, upper)
    flat = q.reshape(-1, 3).copy()
    for lo, hi in obstacles:
        for i, p in enumerate(flat):
            if not (np.all(p > lo) and np.all(p < hi)):
                continue
            exits = [(p[0] - lo[0], 0, lo[0]), (hi[0] - p[0], 0, hi[0]), (p[2] - lo[2], 2, lo[2]),
                     (hi[2] - p[2], 2, hi[2])]
            inside_box = [e for e in exits if lower[e[1]] <= e[2] <= upper[e[1]]]
            distance, axis, value = min(inside_box or exits, key=lambda e: e[0])  # min keeps the first of equals
            flat[i, axis] = value
    flat[:, 1] = np.minimum(np.maximum(flat[:, 1], floor_height(floor, flat[:, 0], flat[:, 2])), upper[1])
    return flat.reshape(q.shape)


def clip_step(previous, target, max_step: float) -> np.ndarray:
    """``target`` moved toward ``previous`` so that no coordinate changes by more than ``max_step``."""
    previous = np.asarray(previous, dtype=float)
    return previous + np.clip(np.asarray(target, dtype=float) - previous, -max_step, max_step)


def step_point(lower, upper, obstacles, max_step, previous, target, floor=None) -> np.ndarray:
    """One tool step from the feasible ``previous`` toward ``target`` (3,): the clipped target made feasible; where
    that lies more than a step above ``previous`` (the floor rises steeply), the tip goes in x–z only to the first
    point of the move (found on 4 097 samples) whose floor is more than a step up, and at most one step up."""
    previous = np.asarray(previous, dtype=float)
    c = clip_step(previous, target, max_step)
    q = project_points(lower, upper, obstacles, c, floor)
    climb = previous[1] + max_step
    if q[1] <= climb:
        return q
    s = np.linspace(0.0, 1.0, 4097)
    too_high = floor_height(floor, previous[0] + s * (q[0] - previous[0]), previous[2] + s * (q[2] - previous[2]))
    first = int(np.argmax(too_high > climb)) if (too_high > climb).any() else len(s)
    f = s[max(first - 1, 0)]
    x, z = previous[0] + f * (q[0] - previous[0]), previous[2] + f * (q[2] - previous[2])
    return np.array([x, min(climb, max(float(floor_height(floor, x, z)), c[1], lower[1])), z])


def feasible_trajectory(lower, upper, obstacles, max_step, start, trajectory, floor=None) -> np.ndarray:
    """Each point of a trajectory (h, 3) made feasible and reachable from the one before, from ``start``."""
    out = np.empty_like(np.asarray(trajectory, dtype=float))
    prev = np.asarray(start, dtype=float)
    for t, point in enumerate(np.asarray(trajectory, dtype=float)):
        prev = step_point(lower, upper, obstacles, max_step, prev,
                          project_points(lower, upper, obstacles, point, floor), floor)
        out[t] = prev
    return out


def floor_of(constraints):
    """A ``ToolConstraints``' floor as these functions take it: (grid, origin, spacing)."""
    return constraints.floor, constraints.floor_origin, constraints.floor_cell


def normalize_gradient(grad) -> np.ndarray:
    """Each step's gradient divided by its largest absolute component when that is at least 1 (paper §IV-A)."""
    g = np.asarray(grad, dtype=float)
    scale = np.max(np.abs(g), axis=-1, keepdims=True)
    return np.where(scale >= 1.0, g / np.maximum(scale, 1e-30), g)


class ReferenceMPC:
    """Algorithm 2 in float64 for every world, on a ``pbf.Rollout`` (its loss and dL/dU are the only things taken
    from the package): warm start, gradient iterations with the best trajectory kept, the early stop and the skip of
    non-finite evaluations, and the first action within the step limit."""

    def __init__(self, rollout, constraints, params):
        self.rollout, self.c, self.p = rollout, constraints, params
        self.plan = None  # (h, b, 3)

    def reset(self, nozzle) -> None:
        b, h = self.rollout.model.num_worlds, self.p.horizon
        self.plan = np.repeat(np.broadcast_to(np.asarray(nozzle, float), (b, 3))[None], h, axis=0).copy()

    def _feasible(self, now, u):
        c = self.c
        return np.stack([feasible_trajectory(c.lower, c.upper, c.obstacles, c.max_step, now[w], u[:, w], floor_of(c))
                         for w in range(u.shape[1])], axis=1)

    def act(self, state, nozzle):
        """(targets (b, 3), plan (h, b, 3), best loss (b,), iterations, loss per iteration (it, b), skipped (b,),
        first gradient norm (b,))."""
        p, c = self.p, self.c
        b = self.rollout.model.num_worlds
        now = np.broadcast_to(np.asarray(nozzle, float), (b, 3))
        u = self._feasible(now, np.concatenate([self.plan[1:], self.plan[-1:]], axis=0))
        best_u, best_loss = u.copy(), np.full(b, np.inf)
        done, skipped = np.zeros(b, bool), np.zeros(b, int)
        first_norm, losses, lr = np.zeros(b), [], p.learning_rate
        it = 0
        for it in range(1, p.iterations + 1):
            loss, grad = self.rollout.loss_and_grad(state, u.astype(np.float32))
            loss, grad = loss.astype(float), grad.astype(float)
            losses.append(loss)
            finite = np.isfinite(loss) & np.all(np.isfinite(grad), axis=(0, 2))
            skipped += ~finite & ~done
            if it == 1:
                first_norm = np.where(finite, np.sqrt((grad ** 2).sum(axis=(0, 2))), np.nan)
            better = finite & (loss < best_loss) & ~done
            best_loss = np.where(better, loss, best_loss)
            best_u[:, better] = u[:, better]
            done |= finite & (loss <= p.stop_loss)
            if done.all() or it == p.iterations:
                break
            move = finite & ~done
            step = lr * normalize_gradient(np.where(finite[None, :, None], grad, 0.0))
            if move.any():
                u[:, move] = self._feasible(now[move], u[:, move] - step[:, move])
            if it % p.lr_decay_every == 0:
                lr *= p.lr_decay
        never = ~np.isfinite(best_loss)
        best_u[:, never] = u[:, never]
        self.plan = best_u
        targets = np.array([step_point(c.lower, c.upper, c.obstacles, c.max_step, now[w], best_u[0, w], floor_of(c))
                            for w in range(b)])
        return targets, best_u.copy(), best_loss, it, np.asarray(losses), skipped, first_norm


def point_triangle_distance(p, a, b, c) -> float:
    """Distance from point p to triangle abc, by the closest point's Voronoi regions (Ericson, Real-Time Collision
    Detection §5.1.5), one point and triangle at a time."""
    p, a, b, c = (np.asarray(v, dtype=float) for v in (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return float(np.linalg.norm(p - a))
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return float(np.linalg.norm(p - b))
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return float(np.linalg.norm(p - (a + d1 / (d1 - d3) * ab)))
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return float(np.linalg.norm(p - c))
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return float(np.linalg.norm(p - (a + d2 / (d2 - d6) * ac)))
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return float(np.linalg.norm(p - (b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b))))
    denom = 1.0 / (va + vb + vc)
    return float(np.linalg.norm(p - (a + ab * (vb * denom) + ac * (vc * denom))))
