"""One suction episode, as in the paper's experiments (§IV-A): the cavity fills during a warm-up with the suction
off, then a policy moves the nozzle with the suction on while the bleed goes on."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hemosuction.pbf import GraphStepper, Model, SimParams, SolverPBF, State, SuctionParams

from .constraints import ToolConstraints
from .controller import MPCController, MPCParams
from .metrics import SuctionMetrics, remaining_fraction, suction_metrics
from .policies import MPCPolicy, Policy, baseline_variants


class Interrupted(Exception):
    """A loop stopped before its end because its ``stop()`` returned True (Ctrl-C in the command line)."""

    def __init__(self, phase: str, steps: int):
        super().__init__(f"interrupted in the {phase} after {steps} steps")
        self.phase = phase
        """Where: "warmup" or "start" (Algorithm 3's look-ahead)."""
        self.steps = steps
        """Steps that phase had completed."""


@dataclass
class StepRecord:
    """What an observer sees after each simulated step."""

    step: int
    """Simulation step just completed (0-based over warm-up and control)."""
    phase: str
    """"warmup" or "control"."""
    state: State
    """The state after the step (read-only for the observer)."""
    nozzle: np.ndarray
    """Nozzle tip during the step [cm]."""
    remaining: float | None = None
    """f(t) after the step (control phase)."""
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
class EpisodeResult:
    """The outcome of one episode."""

    policy: str
    remaining: np.ndarray
    """f(t) for t = t0 … t0 + steps (first value 1 unless the cavity was empty)."""
    nozzle_path: np.ndarray
    """Nozzle tip at t0 and during each control step [cm], shape (steps + 1, 3)."""
    metrics: SuctionMetrics
    start: np.ndarray
    """Nozzle start [cm]."""
    blood_at_t0: int
    """Particles below y_goal when suction starts."""
    emitted: int
    """Particles emitted by the end."""
    losses: list = field(default_factory=list)
    """The MPC's best loss per control step (empty for baselines)."""
    grad_norms: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    skipped_updates: int = 0
    """MPC updates skipped for a non-finite loss or gradient."""
    start_candidates: dict | None = None
    """Algorithm 3's candidates and their remaining counts (MPC only)."""
    wall_time: dict = field(default_factory=dict)
    """Seconds spent in warm-up, start selection and control."""
    neighbor_overflow: int = 0
    """Neighbours dropped because a row was full (0 unless SimParams.max_neighbors is too small)."""
    lost_particles: int = 0
    """Particles deactivated because their step came out non-finite (0 in a healthy run)."""
    interrupted: bool = False
    """The control loop was stopped early (``stop``): ``remaining`` and the metrics cover the steps done."""


def warm_up(model: Model, solver: SolverPBF, steps: int, nozzle, observer: Callable | None = None,
            initial: State | None = None, stop: Callable[[], bool] | None = None) -> State:
    """Fill the cavity: ``steps`` steps with the suction off, from empty or from ``initial`` (e.g. particles seeded
    from an observation). ``stop()`` is asked after every step; True raises ``Interrupted``."""
    a, b = model.state(), model.state()
    if initial is not None:
        a.assign(initial)
    control = model.control()
    control.set_nozzle(nozzle)
    control.suction = False
    stepper = GraphStepper(solver, control)
    for t in range(steps):
        stepper.step(a, b)
        a, b = b, a
        if observer is not None:
            observer(StepRecord(step=t, phase="warmup", state=a, nozzle=np.asarray(nozzle, float)))
        if stop is not None and stop() and t + 1 < steps:
            raise Interrupted("warmup", t + 1)
    return a


def run_episode(
    scene,
    policy: Policy,
    model: Model,
    *,
    warmup: int = 200,
    steps: int = 300,
    solver: SolverPBF | None = None,
    observer: Callable[[StepRecord], None] | None = None,
    start_state: State | None = None,
    stop: Callable[[], bool] | None = None,
) -> EpisodeResult:
    """Warm up (or start from ``start_state``), let ``policy`` choose its start, then run ``steps`` control steps.

    ``stop()`` is asked after every step: during the warm-up True raises ``Interrupted``; during control it ends
    the episode there, with ``interrupted`` set and the metrics of the steps done."""
    solver = solver or SolverPBF(model)
    clock = {}
    t = time.perf_counter()
    if start_state is None:
        state = warm_up(model, solver, warmup, scene.suction.start, observer, stop=stop)
    else:
        state = model.state()
        state.assign(start_state)
        warmup = 0
    clock["warmup"] = time.perf_counter() - t

    t = time.perf_counter()
    start = np.asarray(policy.reset(scene, state), dtype=float)
    clock["start_selection"] = time.perf_counter() - t

    below = [int(model.status_counts(state)[0, 1])]
    path = [start.copy()]
    control = model.control()
    control.suction = True
    stepper = GraphStepper(solver, control)
    nozzle = start.copy()
    other = model.state()
    losses, grad_norms, iterations = [], [], []
    skipped = 0
    interrupted = False
    t = time.perf_counter()
    for k in range(steps):
        nozzle = np.asarray(policy.act(state, k), dtype=float)
        control.set_nozzle(nozzle)
        stepper.step(state, other)
        state, other = other, state
        below.append(int(model.status_counts(state)[0, 1]))
        path.append(nozzle.copy())
        info = getattr(policy, "last_info", None)
        record = StepRecord(step=warmup + k, phase="control", state=state, nozzle=nozzle,
                            remaining=below[-1] / below[0] if below[0] > 0 else 0.0)
        if info is not None:
            losses.append(float(info.loss[0]))
            grad_norms.append(float(info.grad_norm[0]))
            iterations.append(int(info.iterations))
            skipped += int(info.skipped)
            record.plan, record.loss = info.plan[0], float(info.loss[0])
            record.grad_norm, record.iterations = float(info.grad_norm[0]), int(info.iterations)
            record.skipped = int(info.skipped)
        if observer is not None:
            observer(record)
        if stop is not None and stop() and k + 1 < steps:
            interrupted = True
            break
    clock["control"] = time.perf_counter() - t

    remaining = remaining_fraction(below)
    start_info = None
    sr = getattr(policy, "start_result", None)
    if sr is not None:
        start_info = {"candidates": sr.candidates.tolist(), "remaining": [int(v) for v in sr.remaining],
                      "best_index": sr.best_index}
    emitted = int(model.emitters[0].emitted_count(state.step_index()))
    overflow = int(stepper.scratch.neighbor_overflow.numpy()[0])
    lost = int(model.status_counts(state)[0, 3])
    return EpisodeResult(
        policy=policy.name, remaining=remaining, nozzle_path=np.asarray(path), metrics=suction_metrics(remaining, path),
        start=start, blood_at_t0=below[0], emitted=emitted, losses=losses, grad_norms=grad_norms,
        iterations=iterations, skipped_updates=skipped, start_candidates=start_info, wall_time=clock,
        neighbor_overflow=overflow, lost_particles=lost, interrupted=interrupted,
    )


def run_mpc_episodes(
    model: Model,
    constraints: ToolConstraints,
    params: MPCParams,
    start_state: State,
    *,
    steps: int,
    warmup: int,
    start_samples: int,
    lookahead: int,
    seeds,
    default_start,
    solver: SolverPBF | None = None,
    observer: Callable[[StepRecord], None] | None = None,
) -> list[EpisodeResult]:
    """The MPC episode of every world of ``model`` at once (each world its own bleed, e.g. the points of a sweep):
    Algorithm 3 for all worlds side by side (``select_starts``, world w with ``seeds[w]``), then Algorithm 2 for
    all worlds in the same launches. World w's result equals ``run_episode`` of an ``MPCPolicy`` on that world
    alone; the timings in ``wall_time`` are the batch's divided by its worlds. ``observer`` sees world 0's steps."""
    from .start import select_starts

    solver = solver or SolverPBF(model)
    b = model.num_worlds
    clock = {}
    t = time.perf_counter()
    start_results = None
    if start_samples > 0:
        start_results = select_starts(model, start_state, constraints, params, samples=start_samples,
                                      lookahead=lookahead, seeds=seeds)
        starts = np.stack([r.best for r in start_results])
    else:
        starts = np.tile(constraints.project_point(np.asarray(default_start, float)), (b, 1))
    clock["start_selection"] = time.perf_counter() - t

    controller = MPCController(model, constraints, params, solver=solver)
    controller.reset(starts)
    state, other = model.state(), model.state()
    state.assign(start_state)
    below = [model.status_counts(state)[:, 1].astype(int)]
    path = [starts.copy()]
    control = model.control()
    control.suction = True
    stepper = GraphStepper(solver, control)
    nozzle = starts.copy()
    losses, grad_norms, iterations, skipped = [], [], [], np.zeros(b, dtype=int)
    t = time.perf_counter()
    for k in range(steps):
        nozzle, info = controller.act(state, nozzle)
        control.set_nozzle(nozzle)
        stepper.step(state, other)
        state, other = other, state
        below.append(model.status_counts(state)[:, 1].astype(int))
        path.append(nozzle.copy())
        losses.append(info.loss.astype(float))
        grad_norms.append(info.grad_norm.astype(float))
        iterations.append(int(info.iterations))
        skipped += info.skipped_per_world
        if observer is not None:
            observer(StepRecord(step=warmup + k, phase="control", state=state, nozzle=nozzle[0],
                                remaining=below[-1][0] / below[0][0] if below[0][0] > 0 else 0.0))
    clock["control"] = time.perf_counter() - t

    below, path = np.asarray(below), np.asarray(path)
    overflow = int(stepper.scratch.neighbor_overflow.numpy()[0])
    counts = model.status_counts(state)
    step = state.step_index()
    results = []
    for w in range(b):
        remaining = remaining_fraction(list(below[:, w]))
        sr = start_results[w] if start_results is not None else None
        start_info = None if sr is None else {"candidates": sr.candidates.tolist(),
                                              "remaining": [int(v) for v in sr.remaining],
                                              "best_index": sr.best_index}
        results.append(EpisodeResult(
            policy="mpc", remaining=remaining, nozzle_path=path[:, w], metrics=suction_metrics(remaining, path[:, w]),
            start=starts[w], blood_at_t0=int(below[0, w]), emitted=int(model.emitters[w].emitted_count(step)),
            losses=[float(v[w]) for v in losses], grad_norms=[float(v[w]) for v in grad_norms],
            iterations=iterations, skipped_updates=int(skipped[w]), start_candidates=start_info,
            wall_time={k: v / b for k, v in clock.items()}, neighbor_overflow=overflow,
            lost_particles=int(counts[w, 3]),
        ))
    return results


def make_policies(name: str, scene, model: Model, *, mpc: MPCParams | None = None, start_samples: int = 10,
                  lookahead: int = 100, seed: int = 0, batched_start: bool = True,
                  constraints: ToolConstraints | None = None) -> list:
    """The variants of policy ``name`` for ``scene`` (several for a baseline on a scene with several ends/paths)."""
    mpc = mpc or MPCParams()
    constraints = constraints or ToolConstraints.from_scene(scene, max_step=mpc.max_step)
    if name == "mpc":
        return [MPCPolicy(model, constraints, mpc, start_samples=start_samples, lookahead=lookahead, seed=seed,
                          batched_start=batched_start)]
    return baseline_variants(name, scene, constraints)


__all__ = ["EpisodeResult", "Interrupted", "StepRecord", "run_episode", "run_mpc_episodes", "warm_up", "make_policies", "SimParams",
           "SuctionParams"]
