"""Algorithm 2 of the paper: model-predictive control of the nozzle by gradient descent through the fluid.

Every control step: warm-start the horizon's trajectory U from the previous solution, run a few gradient
iterations (the horizon rollout on a tape, dL/dU, each step's gradient rescaled so that its largest component is
at most 1, a step of the learning rate, projection onto the constraints), keep the best trajectory seen, and apply
only its first action. The controller runs ``num_worlds`` independent problems at once (one per world of the model),
which is how Algorithm 3 evaluates its candidates side by side.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from hemosuction.pbf import Model, Rollout, SolverPBF, State

from .constraints import ToolConstraints


@dataclass(kw_only=True)
class MPCParams:
    """Settings of Algorithm 2 (defaults: the authors' code, DESIGN §3b)."""

    horizon: int = 10
    """Steps h of the planning horizon."""
    iterations: int = 21
    """Most gradient iterations per control step."""
    stop_loss: float = 1e-2
    """Stop iterating once the horizon loss is at most this (normalised loss, DESIGN §3b)."""
    learning_rate: float = 0.1
    """Gradient step α [cm per unit normalised gradient]."""
    lr_decay: float = 0.95
    """Factor applied to the learning rate every ``lr_decay_every`` iterations."""
    lr_decay_every: int = 20
    """Iterations between learning-rate decays."""
    max_step: float = 0.05
    """Largest nozzle move per step in each coordinate [cm]."""

    def __post_init__(self) -> None:
        checks = {
            "horizon": self.horizon >= 1,
            "iterations": self.iterations >= 1,
            "stop_loss": self.stop_loss >= 0,
            "learning_rate": self.learning_rate > 0,
            "lr_decay": 0 < self.lr_decay <= 1,
            "lr_decay_every": self.lr_decay_every >= 1,
            "max_step": self.max_step > 0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (isinstance(value, float) and not math.isfinite(value)):
                raise ValueError(f"MPCParams.{name} = {value!r} is out of range")

    def to_dict(self) -> dict:
        return asdict(self)


def normalize_gradient(grad: np.ndarray) -> np.ndarray:
    """Each step's gradient divided by its largest absolute component when that is at least 1 (paper §IV-A)."""
    g = np.asarray(grad, dtype=float)
    scale = np.max(np.abs(g), axis=-1, keepdims=True)
    return np.where(scale >= 1.0, g / np.maximum(scale, 1e-30), g)


@dataclass
class PlanInfo:
    """What one control step found, per world."""

    plan: np.ndarray
    """The best trajectory [cm], shape (num_worlds, h, 3)."""
    loss: np.ndarray
    """Its horizon loss, shape (num_worlds,)."""
    grad_norm: np.ndarray
    """Norm of dL/dU at the first iteration, shape (num_worlds,)."""
    iterations: int
    """Gradient iterations run."""
    losses: np.ndarray
    """Loss of every iteration, shape (iterations, num_worlds)."""
    skipped: int = 0
    """Updates skipped because the loss or gradient was not finite."""


class MPCController:
    """Algorithm 2 for every world of ``model`` at once."""

    def __init__(self, model: Model, constraints: ToolConstraints, params: MPCParams | None = None,
                 solver: SolverPBF | None = None):
        self.model = model
        self.params = params or MPCParams()
        self.constraints = constraints
        self.rollout = Rollout(model, self.params.horizon, solver=solver)
        self.plan: np.ndarray | None = None
        """The current trajectory, shape (num_worlds, h, 3), warm start of the next control step."""

    def reset(self, nozzle) -> None:
        """Start from the nozzle position(s): shape (3,) or (num_worlds, 3); the first plan holds it still."""
        b, h = self.model.num_worlds, self.params.horizon
        p = np.broadcast_to(np.asarray(nozzle, dtype=float), (b, 3))
        self.plan = np.repeat(p[:, None, :], h, axis=1).copy()

    def solve(self, state: State, nozzle) -> PlanInfo:
        """Optimise the horizon from ``state`` with the nozzle now at ``nozzle`` ((3,) or (num_worlds, 3)).

        Returns the best trajectory per world; its first point is the action to apply."""
        prm = self.params
        b, h = self.model.num_worlds, prm.horizon
        now = np.broadcast_to(np.asarray(nozzle, dtype=float), (b, 3))
        if self.plan is None:
            self.reset(now)
        # Warm start: the previous plan shifted by one step, its last point repeated, made feasible from here.
        u = np.concatenate([self.plan[:, 1:], self.plan[:, -1:]], axis=1)
        u = self.constraints.project_trajectories(now, u)
        best_u = u.copy()
        best_loss = np.full(b, np.inf)
        first_grad_norm = np.zeros(b)
        done = np.zeros(b, dtype=bool)
        lr = prm.learning_rate
        losses = []
        skipped = 0
        it = 0
        for it in range(1, prm.iterations + 1):
            loss, grad = self.rollout.loss_and_grad(state, np.transpose(u, (1, 0, 2)))
            grad = np.transpose(grad, (1, 0, 2))  # (b, h, 3)
            losses.append(loss.copy())
            finite = np.isfinite(loss) & np.all(np.isfinite(grad), axis=(1, 2))
            skipped += int(np.sum(~finite & ~done))
            if it == 1:
                first_grad_norm = np.where(finite, np.linalg.norm(grad.reshape(b, -1), axis=1), np.nan)
            better = finite & (loss < best_loss) & ~done
            best_loss = np.where(better, loss, best_loss)
            best_u[better] = u[better]
            done |= finite & (loss <= prm.stop_loss)
            if done.all() or it == prm.iterations:
                break
            step = lr * normalize_gradient(np.where(finite[:, None, None], grad, 0.0))
            move = finite & ~done
            if move.any():
                u[move] = self.constraints.project_trajectories(now[move], u[move] - step[move])
            if it % prm.lr_decay_every == 0:
                lr *= prm.lr_decay
        # A world whose every evaluation was non-finite keeps its warm start.
        never = ~np.isfinite(best_loss)
        best_u[never] = u[never]
        self.plan = best_u
        return PlanInfo(plan=best_u.copy(), loss=best_loss, grad_norm=first_grad_norm, iterations=it,
                        losses=np.asarray(losses), skipped=skipped)

    def act(self, state: State, nozzle) -> tuple[np.ndarray, PlanInfo]:
        """One control step: the nozzle target(s) to apply now (the plan's first point, within the step limit)."""
        info = self.solve(state, nozzle)
        now = np.broadcast_to(np.asarray(nozzle, dtype=float), info.plan[:, 0].shape)
        target = self.constraints.project_points(self.constraints.clip_step(now, info.plan[:, 0]))
        return target, info
