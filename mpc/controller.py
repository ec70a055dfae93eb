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
import warp as wp

from hemosuction import kernels as K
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
    """Updates skipped because the loss or gradient was not finite (all worlds)."""
    skipped_per_world: np.ndarray | None = None
    """The same per world, shape (num_worlds,)."""


class MPCController:
    """Algorithm 2 for every world of ``model`` at once."""

    def __init__(self, model: Model, constraints: ToolConstraints, params: MPCParams | None = None,
                 solver: SolverPBF | None = None, update_on_device: bool | None = None):
        self.model = model
        self.params = params or MPCParams()
        self.constraints = constraints
        self.rollout = Rollout(model, self.params.horizon, solver=solver)
        self.plan: np.ndarray | None = None
        """The current trajectory, shape (num_worlds, h, 3), warm start of the next control step."""
        self.update_on_device = wp.get_device(model.device).is_cuda if update_on_device is None else update_on_device
        """Run each iteration's update on the device (kernels/plan.py) in the same graph as the horizon's forward
        and backward pass, instead of in numpy on the host (default: on a GPU, where the host's work and the copies
        would cost as much as the iteration itself). The host path computes in float64, the device in float32."""
        self._device_plan: _DevicePlan | None = None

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
        if self.update_on_device:
            return self._solve_on_device(state, now, u)
        best_u = u.copy()
        best_loss = np.full(b, np.inf)
        first_grad_norm = np.zeros(b)
        done = np.zeros(b, dtype=bool)
        lr = prm.learning_rate
        losses = []
        skipped = np.zeros(b, dtype=int)
        it = 0
        for it in range(1, prm.iterations + 1):
            loss, grad = self.rollout.loss_and_grad(state, np.transpose(u, (1, 0, 2)))
            grad = np.transpose(grad, (1, 0, 2))  # (b, h, 3)
            losses.append(loss.copy())
            finite = np.isfinite(loss) & np.all(np.isfinite(grad), axis=(1, 2))
            skipped += ~finite & ~done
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
                        losses=np.asarray(losses), skipped=int(skipped.sum()), skipped_per_world=skipped)

    def _solve_on_device(self, state: State, now: np.ndarray, u: np.ndarray) -> PlanInfo:
        """``solve`` with every iteration replayed as one graph: forward, backward and ``K.update_plan``; the host
        reads one number an iteration (the worlds still running) to stop early."""
        if self._device_plan is None:
            self._device_plan = _DevicePlan(self)
        dp = self._device_plan
        prm = self.params
        dp.start(state, now, u)
        it = 0
        for it in range(1, prm.iterations + 1):
            dp.iterate()
            if dp.running.numpy()[0] == 0:
                break
        best_u = np.transpose(dp.best_nozzle_x.numpy(), (1, 0, 2)).astype(float)
        best_loss = dp.best_loss.numpy().astype(float)
        last_u = np.transpose(self.rollout.nozzle_x.numpy(), (1, 0, 2)).astype(float)
        never = ~np.isfinite(best_loss)
        best_u[never] = last_u[never]
        self.plan = best_u
        return PlanInfo(plan=best_u.copy(), loss=best_loss, grad_norm=dp.first_grad_norm.numpy().astype(float),
                        iterations=it, losses=dp.loss_history.numpy()[:it].astype(float),
                        skipped=int(dp.skipped.numpy().sum()), skipped_per_world=dp.skipped.numpy().astype(int))

    def act(self, state: State, nozzle) -> tuple[np.ndarray, PlanInfo]:
        """One control step: the nozzle target(s) to apply now (the plan's first point, within the step limit)."""
        info = self.solve(state, nozzle)
        now = np.broadcast_to(np.asarray(nozzle, dtype=float), info.plan[:, 0].shape)
        target = self.constraints.project_points(self.constraints.clip_step(now, info.plan[:, 0]))
        return target, info


class _DevicePlan:
    """The device arrays of ``MPCController._solve_on_device`` and the graph of one iteration."""

    def __init__(self, controller: MPCController):
        self.controller = controller
        model = controller.model
        prm = controller.params
        dev = model.device
        b, h = model.num_worlds, prm.horizon
        c = controller.constraints
        lo = [o[0] for o in c.obstacles]
        hi = [o[1] for o in c.obstacles]
        self.obstacle_lo = wp.array(np.asarray(lo, np.float32).reshape(-1, 3), dtype=wp.vec3, device=dev)
        self.obstacle_hi = wp.array(np.asarray(hi, np.float32).reshape(-1, 3), dtype=wp.vec3, device=dev)
        self.nozzle_now = wp.zeros(b, dtype=wp.vec3, device=dev)
        self.best_loss = wp.zeros(b, dtype=float, device=dev)
        self.best_nozzle_x = wp.zeros((h, b), dtype=wp.vec3, device=dev)
        self.done = wp.zeros(b, dtype=int, device=dev)
        self.loss_history = wp.zeros((prm.iterations, b), dtype=float, device=dev)
        self.first_grad_norm = wp.zeros(b, dtype=float, device=dev)
        self.skipped = wp.zeros(b, dtype=int, device=dev)
        self.running = wp.zeros(1, dtype=int, device=dev)
        self.iteration = wp.zeros(1, dtype=int, device=dev)
        self._graph = None

    def start(self, state: State, now: np.ndarray, u: np.ndarray) -> None:
        """Load the start state, the nozzle now and the warm start; reset the bookkeeping."""
        r = self.controller.rollout
        r.set_start(state)
        r.nozzle_x.assign(np.transpose(u, (1, 0, 2)).astype(np.float32))
        self.nozzle_now.assign(np.asarray(now, np.float32))
        self.best_loss.fill_(np.inf)
        self.done.zero_()
        self.loss_history.fill_(np.nan)
        self.skipped.zero_()
        self.iteration.zero_()

    def _iteration(self) -> None:
        ctl = self.controller
        prm = ctl.params
        c = ctl.constraints
        r = ctl.rollout
        dev = ctl.model.device
        wp.launch(K.begin_plan_iteration, dim=1, outputs=[self.iteration, self.running], device=dev)
        r.forward_backward()
        wp.launch(
            K.update_plan,
            dim=ctl.model.num_worlds,
            inputs=[prm.horizon, prm.iterations, prm.stop_loss, prm.learning_rate, prm.lr_decay, prm.lr_decay_every,
                    c.max_step, wp.vec3(*c.lower), wp.vec3(*c.upper), self.obstacle_lo, self.obstacle_hi,
                    self.iteration, self.nozzle_now, r.loss, r.nozzle_x.grad, r.nozzle_x, self.best_loss, self.done,
                    self.skipped],
            outputs=[r.nozzle_x, self.best_loss, self.best_nozzle_x, self.done, self.loss_history,
                     self.first_grad_norm, self.skipped, self.running],
            device=dev,
        )

    def iterate(self) -> None:
        """One iteration of Algorithm 2 (a graph replay once captured)."""
        r = self.controller.rollout
        if not r.use_graph:
            self._iteration()
            return
        if self._graph is None:
            # The first iteration runs eagerly (it compiles every module and finds the tape's gradients), then is
            # captured; the capture only records, so the eager run is the iteration's result.
            self._iteration()
            with wp.ScopedCapture(device=self.controller.model.device) as capture:
                self._iteration()
            self._graph = capture.graph
            return
        wp.capture_launch(self._graph)
