"""Algorithm 3 of the paper: choose the nozzle's start by Monte-Carlo look-ahead.

Candidates are sampled uniformly from the particle positions; from a copy of the state, each runs the MPC
(Algorithm 2) for ``lookahead`` steps; the one that leaves the fewest particles below y_goal wins. Batched, the
candidates are the worlds of one model and share every launch; unbatched, they run one after another."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hemosuction.pbf import Model, SolverPBF, State

from .constraints import ToolConstraints
from .controller import MPCController, MPCParams


@dataclass
class StartResult:
    """The candidates of Algorithm 3 and what each left behind."""

    candidates: np.ndarray
    """Candidate starts [cm], shape (k, 3)."""
    remaining: np.ndarray
    """Particles left below y_goal after the look-ahead, shape (k,)."""
    best_index: int
    """The winner (the first of the fewest)."""
    end: dict | None = None
    """Where the winner's look-ahead ended, so where Algorithm 2 from this start is after ``steps`` control steps:
    ``particle_x``, ``particle_v`` [cm, cm/s] (n, 3) and ``particle_status`` (n,) of its world, ``sim_step``, the
    ``nozzle`` [cm] (3,) of the last step and the ``steps`` it ran (``mpc-global`` weighs its start sweeps against
    this)."""

    @property
    def best(self) -> np.ndarray:
        return self.candidates[self.best_index].copy()


def sample_candidates(model: Model, state: State, constraints: ToolConstraints, samples: int,
                      seed: int, world: int = 0) -> np.ndarray:
    """``samples`` particle positions of ``world`` drawn uniformly (without replacement when there are enough),
    made feasible for the nozzle."""
    n = model.particles_per_world
    x = state.particle_x.numpy()[world * n : (world + 1) * n]
    active = state.particle_status.numpy()[world * n : (world + 1) * n] == 1
    pts = x[active]
    if len(pts) == 0:
        raise ValueError(f"select_start: there is no blood in world {world} to sample a start from (no active "
                         "particle)")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(pts), size=samples, replace=len(pts) < samples)
    return np.array([constraints.project_point(p) for p in pts[idx]])


def replicate_state(source_model: Model, source: State, target_model: Model, worlds=None) -> State:
    """Worlds of ``source`` copied into the worlds of ``target_model`` (same scene, same capacity): target world k
    gets source world ``worlds[k]`` (default: world 0 into every world)."""
    n = source_model.particles_per_world
    if target_model.particles_per_world != n:
        raise ValueError("replicate_state: the models differ in particles per world")
    host = source.to_numpy()
    b = target_model.num_worlds
    rows = np.concatenate([np.arange(w * n, (w + 1) * n) for w in (worlds if worlds is not None else [0] * b)])
    state = target_model.state()
    state.set_numpy(
        particle_x=host["particle_x"][rows],
        particle_v=host["particle_v"][rows],
        particle_status=host["particle_status"][rows],
        sim_step=host["sim_step"],
    )
    return state


def _lookahead(model: Model, state: State, starts: np.ndarray, constraints: ToolConstraints, params: MPCParams,
               lookahead: int, progress=None, stop=None) -> tuple[np.ndarray, dict, np.ndarray]:
    """Run the MPC for ``lookahead`` steps from ``state`` in every world (world w starts at starts[w]); return the
    particles left below y_goal per world, the final state on the host (``State.to_numpy``) and each world's nozzle
    of the last step. ``stop()`` True after a step raises ``mpc.Interrupted``."""
    from .loop import ClosedLoop, Interrupted

    loop = ClosedLoop(model)
    controller = MPCController(model, constraints, params, solver=loop.solver)
    controller.reset(starts)
    loop.state.assign(state)

    def act(now, nozzle, step):
        return controller.act(now, nozzle)

    def observe(record):
        if progress is not None:
            progress(1)

    run = loop.run(lookahead, nozzle=starts, act=act, count=False, observer=observe, stop=stop, phase="lookahead")
    if run.interrupted or (stop is not None and stop()):  # a stop during the last step ends the search too
        raise Interrupted("start", run.steps)
    return loop.counts_below(), loop.state.to_numpy(), run.nozzle[-1]


def select_starts(model: Model, state: State, constraints: ToolConstraints, params: MPCParams | None = None, *,
                  samples: int = 10, lookahead: int = 100, seeds=None, progress=None, stop=None) -> list[StartResult]:
    """Algorithm 3 for every world of ``model`` at once: world w's candidates are drawn from its own blood with
    ``seeds[w]`` (default 0 for all), and all worlds' candidates run side by side as the worlds of one model (each
    with its world's bleed). Each world's result equals ``select_start`` of that world alone."""
    params = params or MPCParams()
    if samples < 1:
        raise ValueError(f"select_start: samples = {samples!r} must be >= 1")
    b = model.num_worlds
    seeds = [0] * b if seeds is None else [int(v) for v in seeds]
    if len(seeds) != b:
        raise ValueError(f"select_starts: {len(seeds)} seeds for {b} worlds")
    candidates = [sample_candidates(model, state, constraints, samples, seeds[w], world=w) for w in range(b)]
    worlds = [w for w in range(b) for _ in range(samples)]
    many = Model.from_mesh(
        model.mesh_points.numpy(), model.mesh_indices.numpy().reshape(-1, 3),
        emitters=[model.emitters[w] for w in worlds], domain_min=model.domain_min, domain_max=model.domain_max,
        params=model.params, suction=model.suction, particles_per_world=model.particles_per_world,
        device=model.device,
    )
    remaining, host, nozzles = _lookahead(many, replicate_state(model, state, many, worlds),
                                          np.concatenate(candidates), constraints, params, lookahead, progress, stop)
    remaining = remaining.reshape(b, samples)
    results = []
    for w in range(b):
        best = int(np.argmin(remaining[w]))
        results.append(StartResult(candidates=candidates[w], remaining=np.asarray(remaining[w]), best_index=best,
                                   end=_world_end(host, nozzles, w * samples + best, model.particles_per_world,
                                                  lookahead)))
    return results


def _world_end(host: dict, nozzles: np.ndarray, world: int, n: int, steps: int) -> dict:
    """``StartResult.end`` of one world of a look-ahead's final state."""
    rows = slice(world * n, (world + 1) * n)
    return {"particle_x": host["particle_x"][rows].copy(), "particle_v": host["particle_v"][rows].copy(),
            "particle_status": host["particle_status"][rows].copy(), "sim_step": host["sim_step"].copy(),
            "nozzle": np.array(nozzles[world], dtype=float), "steps": int(steps)}


def select_start(model: Model, state: State, constraints: ToolConstraints, params: MPCParams | None = None, *,
                 samples: int = 10, lookahead: int = 100, seed: int = 0, batched: bool = True,
                 progress=None, stop=None) -> StartResult:
    """Algorithm 3 from ``state`` (world 0 of ``model``). ``progress(n)`` is called after every n look-ahead steps
    done (``lookahead`` calls batched, ``samples × lookahead`` one at a time)."""
    params = params or MPCParams()
    if samples < 1:
        raise ValueError(f"select_start: samples = {samples!r} must be >= 1")
    candidates = sample_candidates(model, state, constraints, samples, seed)
    one = Model.from_mesh(
        model.mesh_points.numpy(), model.mesh_indices.numpy().reshape(-1, 3), emitters=model.emitters[:1],
        domain_min=model.domain_min, domain_max=model.domain_max, params=model.params, suction=model.suction,
        particles_per_world=model.particles_per_world, device=model.device,
    ) if model.num_worlds != 1 else model
    start = replicate_state(model, state, one) if one is not model else state
    if batched:
        return select_starts(one, start, constraints, params, samples=samples, lookahead=lookahead, seeds=[seed],
                             progress=progress, stop=stop)[0]
    runs = [_lookahead(one, start, candidates[k : k + 1], constraints, params, lookahead, progress, stop)
            for k in range(samples)]
    remaining = np.array([r[0][0] for r in runs])
    best = int(np.argmin(remaining))
    return StartResult(candidates=candidates, remaining=np.asarray(remaining), best_index=best,
                       end=_world_end(runs[best][1], runs[best][2], 0, one.particles_per_world, lookahead))
