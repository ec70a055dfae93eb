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


@dataclass
class PlanInfo:
    """What one control step found, per world."""

    plan: np.ndarray
    """The best trajectory U [cm], in the rollout's layout: shape (h, num_worlds, 3)."""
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
    """Algorithm 2 for every world of ``model`` at once, on the model's device (``kernels/plan.py``).

    The trajectory U lives on the device, [horizon, num_worlds] like the rollout's ``nozzle_x``, from one control
    step to the next. A control step uploads the nozzle now, runs the warm start, the iterations (each one graph:
    the horizon forward and backward, then the update) and the finish, and reads back the action and what the step
    found (``PlanInfo``); the only read inside the iterations is the count of worlds still running."""

    def __init__(self, model: Model, constraints: ToolConstraints, params: MPCParams | None = None,
                 solver: SolverPBF | None = None):
        self.model = model
        self.params = params or MPCParams()
        self.constraints = constraints
        self.rollout = Rollout(model, self.params.horizon, solver=solver)
        dev = model.device
        b, h = model.num_worlds, self.params.horizon
        self.best_nozzle_x = wp.zeros((h, b), dtype=wp.vec3, device=dev)
        """The best trajectory of the last control step [cm], shape [horizon, num_worlds]: the next warm start."""
        self.nozzle_now = wp.zeros(b, dtype=wp.vec3, device=dev)
        self.target = wp.zeros(b, dtype=wp.vec3, device=dev)
        self.best_loss = wp.zeros(b, dtype=float, device=dev)
        self.done = wp.zeros(b, dtype=int, device=dev)
        self.loss_history = wp.zeros((self.params.iterations, b), dtype=float, device=dev)
        self.first_grad_norm = wp.zeros(b, dtype=float, device=dev)
        self.skipped = wp.zeros(b, dtype=int, device=dev)
        self.running = wp.zeros(1, dtype=int, device=dev)
        self.iteration = wp.zeros(1, dtype=int, device=dev)
        self._graph = None

    def reset(self, nozzle, worlds=None) -> None:
        """Start from the nozzle position(s): shape (3,) or (num_worlds, 3); the first plan holds it still. With
        ``worlds`` (indices) only those worlds' plans start anew; the others keep theirs."""
        b, h = self.model.num_worlds, self.params.horizon
        p = np.broadcast_to(np.asarray(nozzle, dtype=np.float32), (b, 3))
        if worlds is None:
            self.best_nozzle_x.assign(np.ascontiguousarray(np.broadcast_to(p, (h, b, 3))))
            return
        plan = self.best_nozzle_x.numpy()
        worlds = np.asarray(worlds, dtype=int)
        plan[:, worlds] = p[worlds][None]
        self.best_nozzle_x.assign(plan)


    def _iteration(self) -> None:
        """One iteration of Algorithm 2: count it, the horizon forward and backward, the update (kernels/plan.py)."""
        prm = self.params
        r = self.rollout
        dev = self.model.device
        wp.launch(K.begin_plan_iteration, dim=1, outputs=[self.iteration, self.running], device=dev)
        r.forward_backward()
        wp.launch(
            K.update_plan,
            dim=self.model.num_worlds,
            inputs=[prm.horizon, prm.iterations, prm.stop_loss, prm.learning_rate, prm.lr_decay, prm.lr_decay_every,
                    self.constraints.limits(dev), self.iteration, self.nozzle_now, r.loss, r.nozzle_x.grad, r.nozzle_x,
                    self.best_loss, self.done, self.skipped],
            outputs=[r.nozzle_x, self.best_loss, self.best_nozzle_x, self.done, self.loss_history,
                     self.first_grad_norm, self.skipped, self.running],
            device=dev,
        )

    def _iterate(self) -> None:
        """One iteration, replayed from a captured graph once there is one (every device; eager without graphs)."""
        if not self.rollout.use_graph:
            self._iteration()
            return
        if self._graph is None:
            # The first iteration runs eagerly (it compiles every module and finds the tape's gradients), then is
            # captured; the capture only records, so the eager run is the iteration's result.
            self._iteration()
            with wp.ScopedCapture(device=self.model.device) as capture:
                self._iteration()
            self._graph = capture.graph
            return
        wp.capture_launch(self._graph)

    def solve(self, state: State, nozzle) -> PlanInfo:
        """Optimise the horizon from ``state`` with the nozzle now at ``nozzle`` ((3,) or (num_worlds, 3)); the best
        trajectory per world stays on the device (``best_nozzle_x``) and is returned, with the action to apply in
        ``target``."""
        prm = self.params
        b, h = self.model.num_worlds, prm.horizon
        dev = self.model.device
        r = self.rollout
        r.set_start(state)
        self.nozzle_now.assign(np.ascontiguousarray(np.broadcast_to(np.asarray(nozzle, np.float32), (b, 3))))
        # Warm start: the previous plan shifted by one step, its last point repeated, made feasible from here.
        limits = self.constraints.limits(dev)
        wp.launch(K.warm_start_plan, dim=b, inputs=[h, limits, self.best_nozzle_x, self.nozzle_now],
                  outputs=[r.nozzle_x], device=dev)
        self.best_loss.fill_(np.inf)
        self.done.zero_()
        self.loss_history.fill_(np.nan)
        self.skipped.zero_()
        self.iteration.zero_()
        it = 0
        for it in range(1, prm.iterations + 1):
            self._iterate()
            if self.running.numpy()[0] == 0:
                break
        wp.launch(K.finish_plan, dim=b,
                  inputs=[h, limits, self.best_loss, r.nozzle_x, self.nozzle_now, self.best_nozzle_x],
                  outputs=[self.best_nozzle_x, self.target], device=dev)
        skipped = self.skipped.numpy().astype(int)
        return PlanInfo(plan=self.best_nozzle_x.numpy().astype(float), loss=self.best_loss.numpy().astype(float),
                        grad_norm=self.first_grad_norm.numpy().astype(float), iterations=it,
                        losses=self.loss_history.numpy()[:it].astype(float), skipped=int(skipped.sum()),
                        skipped_per_world=skipped)

    def act(self, state: State, nozzle) -> tuple[np.ndarray, PlanInfo]:
        """One control step: the nozzle target(s) to apply now, shape (num_worlds, 3) [cm] (the plan's first point,
        within the step limit and feasible), and what the step found."""
        info = self.solve(state, nozzle)
        return self.target.numpy().astype(float), info
