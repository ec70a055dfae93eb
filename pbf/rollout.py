"""A differentiable horizon: h steps recorded on a ``wp.Tape``, the loss of paper eq. 5–6, and dL/dU for
U = the nozzle tip at each step of the horizon (what Algorithm 2 descends on); with the adhesion stage
(``Model.adhesion_stage``) also dL/da for the adhesion a, in ``model.adhesion.grad``.

Each step has its own scratch (fresh arrays per iteration) and its own neighbour list (DESIGN §4 rules 1–2), which
it keeps from one pass to the next and reuses while it still holds every pair (``SimParams.neighbor_skin``). The
buffers are allocated once and reused across calls: every call first overwrites what it later reads. The first
call captures forward, backward and the zeroing of gradients as one graph and later calls replay it (DESIGN §4
rule 6). DESIGN asks for eager runs on the CPU, but Warp 1.19 captures CPU graphs too, and replaying one halves a
10-step rollout on case1 (24 → 12 ms on the 2-core CI machine) with bit-identical loss and gradient (tested), so
graphs are the default on every device; ``use_graph=False`` runs eagerly.
"""

from __future__ import annotations

import numbers

import numpy as np
import warp as wp

from hemosuction import kernels as K

from .arena import Arena, ArenaLayout
from .model import Control, Model, State
from .solver import SolverPBF, StepScratch


class Rollout:
    """Simulate ``horizon`` steps from a state under a nozzle trajectory; the loss per world and its gradient."""

    def __init__(self, model: Model, horizon: int, solver: SolverPBF | None = None, use_graph: bool | None = None,
                 keep_neighbors: bool | None = None):
        if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or horizon < 1:
            raise ValueError(f"Rollout.horizon = {horizon!r} must be a whole number of steps >= 1")
        self.model = model
        self.horizon = int(horizon)
        self.solver = solver or SolverPBF(model)
        # Every float array of the horizon lives in two arenas (pbf.arena): the accumulators with the loss, zeroed
        # by one memset per forward pass, and the rest; each backward pass starts by zeroing both gradient blocks.
        n, b = model.particle_count, model.num_worlds
        main, acc = ArenaLayout(), ArenaLayout()
        for _ in range(horizon):
            StepScratch.layout(model, main, acc, partials=self.solver.sum_threads)
            main.add(n, wp.vec3)  # the state after the step: positions and velocities
            main.add(n, wp.vec3)
        main.add((horizon, b), wp.vec3)
        acc.add(b, float)
        self.arena = Arena(main.nbytes, model.device, requires_grad=True)
        self.accumulators = Arena(acc.nbytes, model.device, requires_grad=True)
        self.states = [model.state()] + [model.state(arena=self.arena) for _ in range(horizon)]
        """states[t] is the state after t steps; states[0] is the start (written by ``run``)."""
        if keep_neighbors is None:  # a captured graph needs conditional nodes for it on a GPU (CUDA 12.4+)
            keep_neighbors = wp.get_device(model.device).is_cpu or wp.is_conditional_graph_supported()
        self.scratch = [
            self.solver.make_scratch(requires_grad=True, arena=self.arena, accumulators=self.accumulators,
                                     keep_neighbors=keep_neighbors)
            for _ in range(horizon)
        ]
        """Each step's intermediates; with ``SimParams.neighbor_skin`` > 0 each keeps its neighbour rows from one
        pass to the next (``pbf.NeighborCache``), since every pass runs the same steps from nearly the same states."""
        self.nozzle_x = self.arena.array((horizon, b), wp.vec3)
        """U: the nozzle tip of each world at each step [cm], shape [horizon, num_worlds]."""
        self.controls = [Control(self.nozzle_x, row=t, suction=True) for t in range(horizon)]
        self.loss = self.accumulators.array(b, float)
        """Horizon loss of each world, shape [num_worlds]."""
        self._loss_seed = wp.ones(b, dtype=float, device=model.device)
        self._outside: list[wp.array] | None = None
        self.tape = wp.Tape()
        self.use_graph = True if use_graph is None else bool(use_graph)
        self._graph = None
        self._nonfinite = wp.zeros(2, dtype=int, device=model.device)
        self._first_nonfinite = wp.zeros(2, dtype=int, device=model.device)

    @property
    def neighbor_searches(self) -> int:
        """How many times the horizon's steps have found their neighbour rows (with kept rows; else 0): over
        ``horizon`` × passes, the share of searches the kept rows did not save."""
        caches = [s.neighbor_cache for s in self.scratch if s.neighbor_cache is not None]
        return int(sum(int(c.builds.numpy()[0]) for c in caches))

    def forget_neighbors(self) -> None:
        """Make every step search its neighbour rows afresh at its next pass (the kept rows are kept otherwise
        while they hold; forgetting them changes no result, only the work)."""
        for s in self.scratch:
            if s.neighbor_cache is not None:
                s.neighbor_cache.forget()

    @property
    def final_state(self) -> State:
        return self.states[-1]

    def forward(self, tape: wp.Tape | None = None) -> None:
        """Run the horizon from ``states[0]`` under ``nozzle_x`` and accumulate the loss; inside ``with tape:``, pass
        ``tape`` so that the solver records its own adjoints on it."""
        m = self.model
        self.accumulators.zero_()  # every step's neighbour sums and the loss
        for t in range(self.horizon):
            self.solver.step(self.states[t], self.states[t + 1], self.controls[t], scratch=self.scratch[t], tape=tape)
            wp.launch(
                K.accumulate_horizon_loss,
                dim=m.particle_count,
                inputs=[
                    m.particles_per_world,
                    m.emitter_data,
                    m.suction.y_goal,
                    float(self.horizon),
                    self.states[t + 1].sim_step,
                    self.states[t + 1].particle_x,
                    self.states[t + 1].particle_status,
                ],
                outputs=[self.loss],
                device=m.device,
            )

    def _zero_gradients(self) -> None:
        """``Tape.reset`` in three memsets instead of one per array: the two arenas' gradient blocks, and any
        gradient the tape found outside them (none, unless a caller passes arrays of its own); and the model's
        adhesion gradient (``Model.adhesion.grad``, where the model has the adhesion stage: every rollout of the
        model adds into it, so it is zeroed every pass, the first too)."""
        tape = self.tape
        adhesion = self.model.adhesion.grad if self.model.adhesion_stage else None
        if wp.config.verify_autograd_array_access:  # Warp's read-flag bookkeeping lives in reset()
            tape.reset()
            if adhesion is not None:
                adhesion.zero_()
            return
        tape.launches = []
        tape.scopes = []
        self.arena.zero_grad_()
        self.accumulators.zero_grad_()
        if adhesion is not None:
            adhesion.zero_()
        if self._outside is None:  # the first pass: fresh gradients are zero, and the tape has not seen any yet
            return
        for g in self._outside:
            g.zero_()

    def _find_outside(self) -> None:
        """After the first backward pass: the gradients the tape holds outside the arenas (and other than the
        model's adhesion gradient, zeroed on its own), for ``_zero_gradients``."""
        if self._outside is not None:
            return
        adhesion = self.model.adhesion.grad
        self._outside = [
            g for g in self.tape.gradients.values()
            if isinstance(g, wp.array) and g is not adhesion
            and not (self.arena.holds_grad(g) or self.accumulators.holds_grad(g))
        ]

    def set_start(self, state: State) -> None:
        """Copy ``state`` into the horizon's start (``states[0]``)."""
        self.states[0].assign(state)

    def forward_backward(self) -> None:
        """One pass as a graph replays it: zero the gradients, record the horizon from the start state under
        ``nozzle_x``, and backpropagate the loss into ``nozzle_x.grad`` (dL/dU, shape [horizon, num_worlds]).
        Eager; ``loss_and_grad`` loads, captures and replays it."""
        self._zero_gradients()
        with self.tape:
            self.forward(self.tape)
        self.tape.backward(grads={self.loss: self._loss_seed})
        self._find_outside()

    def record(self, state0: State, nozzle) -> None:
        """The horizon from ``state0`` under ``nozzle`` (as ``loss_and_grad`` takes them) recorded on ``tape``, every
        gradient zeroed first, for a loss of the caller's own on the states it leaves (e.g. an image loss of
        ``final_state``, ``mpc.AdhesionEstimator``); then ``backward`` with that loss's gradient. Eager (no graph)."""
        self._load(state0, nozzle)
        self._check_start()
        self._zero_gradients()
        with self.tape:
            self.forward(self.tape)

    def backward(self, grads: dict) -> None:
        """Backpropagate the gradients ``grads`` ({array of a state: dloss/darray}) through the horizon ``record``
        recorded: into ``nozzle_x.grad`` and, with the adhesion stage, ``model.adhesion.grad`` (dloss/da)."""
        self.tape.backward(grads=grads)
        self._find_outside()

    def _load(self, state0: State, nozzle) -> None:
        self.set_start(state0)
        # The start's non-finite particles, counted on the device and read back with the loss (``_check_start``)
        s = self.states[0]
        self._nonfinite.zero_()
        self._first_nonfinite.fill_(self.model.particle_count)
        wp.launch(K.count_nonfinite_particles, self.model.particle_count,
                  inputs=[s.particle_x, s.particle_v, s.particle_status],
                  outputs=[self._nonfinite, self._first_nonfinite], device=self.model.device)
        u = np.asarray(nozzle, dtype=np.float32)
        if u.ndim == 2:  # (horizon, 3): the same trajectory for every world
            u = np.repeat(u[:, None, :], self.model.num_worlds, axis=1)
        if u.shape != (self.horizon, self.model.num_worlds, 3):
            raise ValueError(
                f"Rollout: nozzle trajectory of shape {u.shape}, expected ({self.horizon}, 3) or "
                f"({self.horizon}, {self.model.num_worlds}, 3)"
            )
        if not np.isfinite(u).all():  # the loss came out finite and dL/dU NaN
            raise ValueError("Rollout: the nozzle trajectory is not finite (a NaN or inf in it)")
        self.nozzle_x.assign(u)

    def _check_start(self) -> None:
        """Refuse a start state with an active particle whose position or velocity is not finite: the first step loses
        it, but its NaN reaches dL/dU through the adjoints while the loss comes out finite."""
        counts = self._nonfinite.numpy()
        for k, what in enumerate(("position", "velocity")):
            if counts[k]:
                slot = int(self._first_nonfinite.numpy()[k])
                array = self.states[0].particle_x if k == 0 else self.states[0].particle_v
                raise ValueError(
                    f"Rollout: the start state has {counts[k]} active particle(s) whose {what} is not finite (slot "
                    f"{slot}: {array[slot:slot + 1].numpy()[0].tolist()}; a state from a step that blew up?): the "
                    f"loss would be finite and dL/dU NaN")

    def loss_and_grad(self, state0: State, nozzle) -> tuple[np.ndarray, np.ndarray]:
        """Loss per world (shape [num_worlds]) and dL/dU (shape [horizon, num_worlds, 3]) for a start state and a
        trajectory of shape (horizon, 3) (every world) or (horizon, num_worlds, 3)."""
        self._load(state0, nozzle)
        if self.use_graph:
            if self._graph is None:
                self.forward_backward()  # compile every module before capturing
                with wp.ScopedCapture(device=self.model.device) as capture:
                    self.forward_backward()
                self._graph = capture.graph
            # The graph starts by zeroing every gradient the previous replay left.
            wp.capture_launch(self._graph)
        else:
            self.forward_backward()
        self._check_start()
        return self.loss.numpy().copy(), self.nozzle_x.grad.numpy().copy()

    def loss_only(self, state0: State, nozzle) -> np.ndarray:
        """Loss per world without recording a tape (for line searches and finite differences)."""
        self._load(state0, nozzle)
        self.forward()
        self._check_start()
        return self.loss.numpy().copy()
