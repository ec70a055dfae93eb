"""``mpc-global``: the paper's MPC (Algorithm 2) as the local refinement, and a global decision of where to be.

Algorithm 2 only feels the blood inside the suction's gate (±1.5 cm) within its horizon (10 steps of ≤ 0.05 cm), so
once the pool near the nozzle is cleared it parks next to the bleed, whatever lies farther away. This policy keeps
Algorithm 2 for every step near the blood and adds, per world:

1. **A picture of the blood**: the active particles binned on an x–z grid of ``cell`` cm; a cell's *value* is the
   blood inside the suction's gate box around its centre, discounted by the travel to it,
   value / (1 + steps / ``travel_cost``) (steps: the infinity-norm distance over the step limit).
2. **When to look**: every ``window`` steps once the nozzle has held its spot for ``hold`` steps, if at least
   ``far_fraction`` of the blood lies outside the gate around the nozzle (else there is nothing to go to).
3. **Where to go, by look-ahead over batched worlds** (as Algorithm 3 chooses the start): the ``candidates`` best
   cells and "stay" run side by side as the worlds of one model, from a copy of the state, for ``lookahead`` steps
   or to the episode's end if that comes first (travel to the cell at the step limit, then hold it; "stay" holds the
   nozzle where it is); the nozzle leaves when the best cell leaves fewer particles below y_goal than staying by more
   than ``margin`` (a fraction of staying's). A trip that cannot pay off before the episode ends is not taken.
4. **Travel** at the tool's step limit, straight at the tool's lowest height, every point projected into the tool box
   and out of the obstacles (the MPC's own projection); it arrives within one step of the goal, or ends where it is
   when the projection holds it still for ``stuck`` steps (a wall in the way); then Algorithm 2 takes over from there
   with a fresh plan.

The controller runs every step in every world (a travelling world's plan is not used); a look costs ``lookahead``
forward steps of (1 + ``candidates``) worlds per world of the model, without gradients.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hemosuction.pbf import Model, SolverPBF, State

from .constraints import ToolConstraints
from .controller import MPCParams, PlanInfo
from .loop import ClosedLoop
from .policies import MPCPolicy
from .start import replicate_state

LOCAL, TRAVEL = 0, 1


@dataclass(kw_only=True)
class GlobalParams:
    """When ``mpc-global`` looks around and where it goes (module docstring)."""

    window: int = 25
    """Steps between two looks around [steps]."""
    hold: int = 25
    """Steps a spot is held (after the start or an arrival) before the first look [steps]."""
    far_fraction: float = 0.1
    """Look only when at least this fraction of the blood lies outside the gate around the nozzle."""
    cell: float = 1.0
    """Side of a cell of the blood picture [cm]."""
    travel_cost: float = 100.0
    """Travel steps that halve a cell's value [steps]."""
    candidates: int = 3
    """Cells weighed against staying in a look-ahead."""
    lookahead: int = 300
    """Steps each look-ahead option runs [steps] (fewer when the episode ends sooner: ``episode_steps``)."""
    margin: float = 0.1
    """Leave only when the best cell leaves this fraction fewer particles than staying (and at least 2 fewer)."""
    stuck: int = 5
    """Steps without progress after which a travel ends where it is [steps]."""
    decide: str = "lookahead"
    """How a look decides: ``"lookahead"`` (the options simulated side by side, the default) or ``"picture"`` (the
    ablation without simulation: go to the best cell when its discounted blood exceeds ``advantage`` times the blood
    in the gate now)."""
    advantage: float = 2.0
    """``decide="picture"``: how much more blood a cell must promise than the gate holds now."""

    def __post_init__(self) -> None:
        checks = {"window": self.window >= 1, "hold": self.hold >= 0, "far_fraction": 0 <= self.far_fraction <= 1,
                  "cell": self.cell > 0, "travel_cost": self.travel_cost > 0, "candidates": self.candidates >= 1,
                  "lookahead": self.lookahead >= 1, "margin": self.margin >= 0, "stuck": self.stuck >= 1,
                  "decide": self.decide in ("lookahead", "picture"), "advantage": self.advantage > 0}
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"GlobalParams.{name} = {getattr(self, name)!r} is out of range")


def travel_step(constraints: ToolConstraints, nozzle: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """One step from ``nozzle`` towards ``goal`` (both (k, 3) [cm]) at the step limit, made feasible."""
    m = constraints.max_step
    return constraints.project_points(nozzle + np.clip(goal - nozzle, -m, m))


def blood_goals(x: np.ndarray, nozzle: np.ndarray, reach: float, cell: float, max_step: float,
                travel_cost: float, count: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The ``count`` best places to go for the blood ``x`` [cm] (n, 3) (active particles of one world) from
    ``nozzle``: centres (x, z) [cm] of the grid cells whose gate boxes (half-side ``reach``) hold the most blood
    from outside the nozzle's own gate, discounted by travel, among the cells whose centres lie outside that gate,
    best first, with their scores; and the fraction of the blood outside that gate. Fewer (or none) where fewer cells hold blood."""
    if len(x) == 0:
        return np.zeros((0, 2)), np.zeros(0), 0.0
    xz, here = x[:, [0, 2]], nozzle[[0, 2]]
    outside = np.any(np.abs(xz - here) > reach, axis=1)
    far = float(outside.mean())
    xz = xz[outside]  # the blood the suction cannot reach from here: what a trip is for
    if len(xz) == 0:
        return np.zeros((0, 2)), np.zeros(0), far
    lo = xz.min(axis=0) - reach
    shape = np.maximum(np.ceil((xz.max(axis=0) + reach - lo) / cell).astype(int), 1)
    centres = lo + (np.stack(np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij"), -1) + 0.5) * cell
    centres = centres.reshape(-1, 2)
    inside = np.all(np.abs(xz[None, :, :] - centres[:, None, :]) <= reach, axis=2)
    value = inside.sum(axis=1).astype(float)
    away = np.any(np.abs(centres - here) > reach, axis=1)
    steps = np.max(np.abs(centres - here), axis=1) / max_step
    score = np.where(away & (value > 0), value / (1.0 + steps / travel_cost), 0.0)
    order = [k for k in np.argsort(-score, kind="stable") if score[k] > 0][:count]
    return centres[order], score[order], far


class MPCGlobalPolicy(MPCPolicy):
    """Algorithm 2 locally, a global choice of where to be (module docstring); started like ``mpc`` (Algorithm 3)."""

    name = "mpc-global"

    def __init__(self, model: Model, constraints: ToolConstraints, params: MPCParams | None = None, *,
                 solver: SolverPBF | None = None, start_samples: int = 10, lookahead: int = 100,
                 batched_start: bool = True, seeds=(0,), start=None, global_params: GlobalParams | None = None,
                 episode_steps: int | None = None):
        super().__init__(model, constraints, params, solver=solver, start_samples=start_samples, lookahead=lookahead,
                         batched_start=batched_start, seeds=seeds, start=start)
        self.global_params = global_params or GlobalParams()
        self.episode_steps = None if episode_steps is None else int(episode_steps)
        """Control steps of an episode, if known: a look-ahead then ends where the episode ends (the residual is
        counted there), so a trip that cannot pay off before the end is not taken."""
        g = self.global_params
        self.options = 1 + g.candidates
        """Look-ahead worlds per world: staying, then the candidate cells."""
        self.look = Model.from_mesh(
            model.mesh_points.numpy(), model.mesh_indices.numpy().reshape(-1, 3),
            emitters=[e for e in model.emitters for _ in range(self.options)], domain_min=model.domain_min,
            domain_max=model.domain_max, params=model.params, suction=model.suction,
            particles_per_world=model.particles_per_world, device=model.device)
        """The look-ahead's model: world (w, k) at index w · options + k."""
        self.look_loop = ClosedLoop(self.look)
        self.decisions: list[dict] = []
        """Every look around: step, world, nozzle, the options (stay first) and what each left, the choice."""

    def reset(self, scene, state: State, *, progress=None, stop=None) -> np.ndarray:
        start = super().reset(scene, state, progress=progress, stop=stop)
        b = self.model.num_worlds
        self.mode = np.full(b, LOCAL)
        self.goal = np.zeros((b, 3))
        self.held = np.zeros(b, dtype=int)
        """Steps since the spot was taken (the start or an arrival)."""
        self.still = np.zeros(b, dtype=int)
        self.decisions = []
        return start

    def act(self, state: State, nozzle: np.ndarray, step: int) -> tuple[np.ndarray, PlanInfo]:
        g = self.global_params
        target, info = self.controller.act(state, nozzle)
        nozzle = np.array(np.broadcast_to(np.asarray(nozzle, float), target.shape))
        self.held += 1
        due = np.flatnonzero((self.mode == LOCAL) & (self.held >= g.hold) & ((self.held - g.hold) % g.window == 0))
        if len(due):
            self._look(state, nozzle, due, step)
        travelling = np.flatnonzero(self.mode == TRAVEL)
        if len(travelling):
            moved = travel_step(self.constraints, nozzle[travelling], self.goal[travelling])
            target[travelling] = moved
            gap = np.max(np.abs(self.goal[travelling] - moved), axis=1)
            still = np.max(np.abs(moved - nozzle[travelling]), axis=1) < 1e-4
            self.still[travelling] = np.where(still, self.still[travelling] + 1, 0)
            arrived = travelling[(gap <= self.constraints.max_step * 1.001) | (self.still[travelling] >= g.stuck)]
            if len(arrived):
                self.mode[arrived], self.held[arrived] = LOCAL, 0
                self.controller.reset(target, worlds=arrived)  # Algorithm 2 plans afresh from where it arrived
        return target, info

    def _look(self, state: State, nozzle: np.ndarray, worlds: np.ndarray, step: int) -> None:
        """Weigh the best cells against staying for the given worlds, by a look-ahead over batched worlds."""
        g, c, b, k = self.global_params, self.constraints, self.model.num_worlds, self.options
        n = self.model.particles_per_world
        x = state.particle_x.numpy().reshape(b, n, 3)
        active = state.particle_status.numpy().reshape(b, n) == 1
        reach = float(self.model.suction.gate_half_extent)
        goals = np.repeat(nozzle, k, axis=0)  # every option stays unless it is a candidate cell below
        looking = []
        for w in worlds:
            cells, scores, far = blood_goals(x[w][active[w]], nozzle[w], reach, g.cell, c.max_step, g.travel_cost,
                                             g.candidates)
            if far < g.far_fraction or len(cells) == 0:
                continue
            for j, (cx, cz) in enumerate(cells):
                goals[w * k + 1 + j] = c.project_point(np.array([cx, c.lower[1], cz]))
            looking.append((int(w), len(cells), far))
        if not looking:
            return
        if g.decide == "picture":
            for w, options, far in looking:
                gate = np.all(np.abs(x[w][active[w]][:, [0, 2]] - nozzle[w][[0, 2]]) <= reach, axis=1).sum()
                best = blood_goals(x[w][active[w]], nozzle[w], reach, g.cell, c.max_step, g.travel_cost, 1)[1][0]
                go = best > g.advantage * max(int(gate), 1)
                self.decisions.append({"step": int(step), "world": w, "nozzle": nozzle[w].tolist(),
                                       "options": goals[w * k: w * k + 2].tolist(), "gate": int(gate),
                                       "score": float(best), "far_fraction": far, "go": bool(go)})
                if go:
                    self.mode[w], self.goal[w], self.still[w] = TRAVEL, goals[w * k + 1], 0
            return
        self.look.set_emitters([e for e in self.model.emitters for _ in range(k)])
        self.look_loop.state.assign(replicate_state(self.model, state, self.look, [w for w in range(b) for _ in range(k)]))
        horizon = g.lookahead if self.episode_steps is None else min(g.lookahead, self.episode_steps - step)
        run = self.look_loop.run(max(horizon, 1), nozzle=np.repeat(nozzle, k, axis=0),
                                 act=lambda now, at, s: (travel_step(c, at, goals), None), count=False,
                                 phase="lookahead")
        left = self.look_loop.counts_below().reshape(b, k)
        for w, options, far in looking:
            stay, best = int(left[w, 0]), 1 + int(np.argmin(left[w, 1:1 + options]))
            go = left[w, best] < stay - max(2.0, g.margin * stay)
            self.decisions.append({"step": int(step), "world": w, "nozzle": nozzle[w].tolist(),
                                   "options": goals[w * k: w * k + 1 + options].tolist(),
                                   "left": [int(v) for v in left[w, :1 + options]], "far_fraction": far,
                                   "lookahead": run.steps, "go": bool(go)})
            if go:
                self.mode[w], self.goal[w], self.still[w] = TRAVEL, goals[w * k + best], 0


def picture_only(**kwargs) -> MPCGlobalPolicy:
    """The ablation of ``mpc-global`` without its look-ahead (``decide="picture"``), as a plug-in policy:
    ``--policies hemosuction.mpc.global_policy:picture_only`` (takes ``mpc.PLUGIN_ARGUMENTS``)."""
    return _ablation("mpc-global, picture only", GlobalParams(decide="picture"), **kwargs)


def no_travel_cost(**kwargs) -> MPCGlobalPolicy:
    """The ablation of ``mpc-global`` whose picture does not discount a cell by its travel (plug-in, as
    ``picture_only``)."""
    return _ablation("mpc-global, no travel cost", GlobalParams(travel_cost=1e12), **kwargs)


def _ablation(name: str, params: GlobalParams, *, model, constraints, mpc=None, solver=None, seeds=(0,),
              start_samples: int = 10, lookahead: int = 100, episode_steps: int | None = None,
              **_) -> MPCGlobalPolicy:
    policy = MPCGlobalPolicy(model, constraints, mpc, solver=solver, start_samples=start_samples, lookahead=lookahead,
                             seeds=seeds, global_params=params, episode_steps=episode_steps)
    policy.name = name
    return policy


__all__ = ["GlobalParams", "MPCGlobalPolicy", "blood_goals", "no_travel_cost", "picture_only", "travel_step"]
