"""The closed loop, written once: act → set the nozzle → step → count → observe, over every world of a model at once.

Whatever moves the fluid forward in time outside a taped horizon runs in ``ClosedLoop.run``: the warm-up (suction
off, the nozzle still), an episode's control phase (a policy acts every step; Algorithm 2 for the MPC), Algorithm
3's look-ahead (its candidates are the worlds of one model), the MPC in closed loop with a robot (a ``tool`` hook
turns each target into the tip the robot reached) and the benchmarks. One world is the ordinary case of many: every
array here has a row per world.

One step of the loop, for the state ``a`` of every world and the nozzle ``x`` where the tool is now:

    target, info = act(a, x, k)        the policy's targets, shape (num_worlds, 3) [cm] (Algorithm 2, or a baseline)
    x = tool(target)                   where the tool got to (default: where it was told)
    control.set_nozzle(x)
    solver.step(a, b, control); a, b = b, a     (replayed from a captured graph: pbf.GraphStepper)
    count particles below y_goal; observer(StepRecord); stop?

``stop()`` is asked after every step; once it is True the run ends there and says so (``LoopRun.interrupted``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import warp as wp

from hemosuction.pbf import GraphStepper, Model, SolverPBF, State, ThreadedStepper
from hemosuction.pbf.threaded import check_threads, threads_for

from .controller import PlanInfo

Act = Callable[[State, np.ndarray, int], tuple[np.ndarray, PlanInfo | None]]
"""A policy's step: (state, nozzle now (num_worlds, 3) [cm], control step k) → (targets, the MPC's PlanInfo or
None). A target of shape (3,) goes to every world."""
Tool = Callable[[np.ndarray], np.ndarray]
"""Targets (num_worlds, 3) [cm] → where the tool got to, the same shape (a robot that lags, say)."""


class Interrupted(Exception):
    """A phase stopped before its end because its ``stop()`` returned True (Ctrl-C in the command line)."""

    def __init__(self, phase: str, steps: int, detail: str | None = None):
        super().__init__(f"interrupted in the {phase} after {steps} steps" + (f" ({detail})" if detail else ""))
        self.phase = phase
        """Where: "warmup" or "start" (Algorithm 3's look-ahead)."""
        self.steps = steps
        """Steps that phase had completed."""
        self.detail = detail
        """What the phase was doing when it stopped, where that is more than its steps (e.g. awaiting a frame)."""


@dataclass
class StepRecord:
    """What an observer sees after each simulated step (world 0)."""

    step: int
    """Simulation step just completed (0-based over warm-up and control)."""
    phase: str
    """"warmup", "control" or "lookahead"."""
    state: State
    """The state after the step (read-only for the observer)."""
    nozzle: np.ndarray
    """Nozzle tip during the step [cm], shape (3,)."""
    remaining: float | None = None
    """f(t) after the step (when the loop counts)."""
    plan: np.ndarray | None = None
    """The MPC's planned horizon [cm], shape (h, 3), if any."""
    loss: float | None = None
    """The MPC's best horizon loss this step, if any."""
    grad_norm: float | None = None
    """|dL/dU| at the MPC's first iteration this step, if any."""
    iterations: int | None = None
    """MPC iterations this step, if any."""
    skipped: int = 0
    """MPC updates skipped this step because the loss or gradient was not finite."""


@dataclass
class LoopRun:
    """What one ``ClosedLoop.run`` did, per world."""

    steps: int
    """Steps done (fewer than asked when interrupted)."""
    interrupted: bool
    """``stop()`` ended the run early."""
    below: np.ndarray
    """Particles below y_goal at the start and after each step, shape (steps + 1, num_worlds) (empty when the run
    did not count)."""
    nozzle: np.ndarray
    """The nozzle at the start and during each step [cm], shape (steps + 1, num_worlds, 3)."""
    infos: list = field(default_factory=list)
    """The policy's ``PlanInfo`` of each step (None for a baseline), ``steps`` entries."""
    neighbor_overflow: int = 0
    """Neighbours dropped from full rows during this run (0 unless SimParams.max_neighbors is too small)."""


class ClosedLoop:
    """The loop over every world of ``model``; ``state`` is where it stands (the next run starts there)."""

    def __init__(self, model: Model, solver: SolverPBF | None = None, *, eager: bool = False,
                 threads: int | None = 1):
        """``threads`` (a CPU model): each step split over up to that many CPU cores (``pbf.ThreadedStepper``, the
        same results bit for bit), at most the cores this process may use and one per ``pbf.threaded.MIN_SHARE`` =
        500 particles, since below that the split costs more than it saves; None: every core. 1, or a model too small to split: one core, replayed from a
        captured graph (``pbf.GraphStepper``). ``close()`` (or a ``with`` block) ends the threads."""
        self.model = model
        self.solver = solver or SolverPBF(model)
        self.control = model.control()
        threads = check_threads(threads, "ClosedLoop")
        if threads > 1 and wp.get_device(model.device).is_cuda:
            raise ValueError(f"ClosedLoop: threads={threads} splits a CPU step; a model on {model.device} runs each "
                             "step as one captured graph (threads=1)")
        self.threads = threads_for(model.particle_count, threads)
        """The threads a step runs on."""
        if self.threads > 1:
            self.stepper = ThreadedStepper(self.solver, self.control, threads=self.threads)
        else:
            self.stepper = GraphStepper(self.solver, self.control, eager=eager)
        self.state = model.state()
        """The current state of every world (a fresh, empty cavity until a run moves it)."""
        self._next = model.state()

    def close(self) -> None:
        """End the stepper's threads, if it has any (a later step starts them again)."""
        if isinstance(self.stepper, ThreadedStepper):
            self.stepper.close()

    def __enter__(self) -> "ClosedLoop":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def counts_below(self) -> np.ndarray:
        """Particles below y_goal (active) in each world now, shape (num_worlds,)."""
        return self.model.status_counts(self.state)[:, 1].astype(int)

    def run(self, steps: int, *, nozzle, act: Act | None = None, tool: Tool | None = None, suction: bool = True,
            count: bool = True, observer: Callable[[StepRecord], None] | None = None,
            stop: Callable[[], bool] | None = None, phase: str = "control", first_step: int = 0) -> LoopRun:
        """``steps`` steps from ``state`` with the nozzle starting at ``nozzle`` ((3,) or (num_worlds, 3) [cm]).

        Without ``act`` the nozzle stays put; ``suction`` switches the suction; ``count`` counts the blood below
        y_goal after every step (the remaining-blood curve); ``first_step`` numbers the observer's records."""
        worlds = self.model.num_worlds
        x = np.array(np.broadcast_to(np.asarray(nozzle, dtype=float), (worlds, 3)))
        self.control.suction = bool(suction)
        self.control.set_nozzle(x)
        overflow = self.stepper.scratch.neighbor_overflow
        overflow_before = int(overflow.numpy()[0])
        a = self.state
        below = [self.counts_below()] if count else []
        path = [x.copy()]
        infos = []
        done, interrupted = 0, False
        for k in range(steps):
            info = None
            if act is not None:
                target, info = act(a, x, k)
                target = np.array(np.broadcast_to(np.asarray(target, dtype=float), (worlds, 3)))
                x = np.array(tool(target), dtype=float).reshape(worlds, 3) if tool is not None else target
                self.control.set_nozzle(x)
            self._step()
            a = self.state
            done = k + 1
            if count:
                below.append(self.counts_below())
            path.append(x.copy())
            infos.append(info)
            if observer is not None:
                observer(self._record(first_step + k, phase, x, below, info))
            if stop is not None and stop() and done < steps:
                interrupted = True
                break
        return LoopRun(
            steps=done, interrupted=interrupted,
            below=np.asarray(below, dtype=int).reshape(-1, worlds), nozzle=np.asarray(path),
            infos=infos, neighbor_overflow=int(overflow.numpy()[0]) - overflow_before,
        )

    def advance(self, nozzle, *, suction: bool = True) -> None:
        """One step of every world with the nozzle at ``nozzle`` ((3,) or (num_worlds, 3) [cm]), nothing counted or
        observed: ``run``'s step alone, for a caller that counts and observes itself (``hemosuction.envs``)."""
        self.control.suction = bool(suction)
        self.control.set_nozzle(nozzle)
        self._step()

    def _step(self) -> None:
        self.stepper.step(self.state, self._next)
        self.state, self._next = self._next, self.state

    def _record(self, step: int, phase: str, x: np.ndarray, below: list, info: PlanInfo | None) -> StepRecord:
        record = StepRecord(step=step, phase=phase, state=self.state, nozzle=x[0].copy())
        if below:
            record.remaining = below[-1][0] / below[0][0] if below[0][0] > 0 else 0.0
        if info is not None:
            record.plan, record.loss = info.plan[:, 0], float(info.loss[0])
            record.grad_norm, record.iterations = float(info.grad_norm[0]), int(info.iterations)
            record.skipped = int(info.skipped_per_world[0]) if info.skipped_per_world is not None else int(info.skipped)
        return record


__all__ = ["Act", "ClosedLoop", "Interrupted", "LoopRun", "StepRecord", "Tool"]
