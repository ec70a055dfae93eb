"""``mpc-global``: the paper's MPC (Algorithm 2) as the local refinement, and a global decision of where to be.

Algorithm 2 only feels the blood inside the suction's gate (±1.5 cm) within its horizon (10 steps of ≤ 0.05 cm), so
once the pool near the nozzle is cleared it parks next to the bleed, whatever lies farther away. This policy keeps
Algorithm 2 for every step near the blood and adds, per world:

1. **A picture of the blood**: the active particles binned on an x–z grid of ``cell`` cm; a cell's *value* is the
   blood inside the suction's gate box around its centre, discounted by the travel to it,
   value / (1 + steps / ``travel_cost``) (steps: the infinity-norm distance over the step limit).
2. **When to look**: every ``window`` steps once the nozzle has held its spot for ``hold`` steps, if Algorithm 2
   has stalled there (the blood below y_goal fell by less than ``stall`` of itself since the last such check, the
   start or the arrival: while it is clearing the pool it is left to it) and at least ``far_fraction`` of the blood
   lies outside the gate around the nozzle (else there is nothing to go to).
3. **Where to go, by look-ahead over batched worlds** (as Algorithm 3 chooses the start): the ``candidates`` best
   cells and "stay" run side by side as the worlds of one model, from a copy of the state, for ``lookahead`` steps
   or to the episode's end if that comes first (travel to the cell at the step limit, then hold it; "stay" holds the
   nozzle where it is); the nozzle leaves when the best cell leaves fewer particles below y_goal than staying by more
   than ``margin`` (a fraction of staying's). A trip that cannot pay off before the episode ends is not taken.
4. **Travel** at the tool's step limit, straight at the tool's lowest height, every point projected into the tool box,
   out of the obstacles and onto the tissue where it rises (the MPC's own projection and step); it arrives within one
   step of the goal, or ends where it is when the projection holds it still for ``stuck`` steps (a wall in the way);
   then Algorithm 2 takes over from there with a fresh plan.

5. **A sweep at the start**: at t0 the nozzle may start anywhere, so Algorithm 3's start is weighed, by the same
   look-ahead to the episode's end, against two sweeps: one that starts at the farthest of the fullest cells and
   comes back through the others to Algorithm 3's start, and one along the blood's own flow (``flow_sweep``: from
   the blood farthest from the bleed, by the way through the blood, back to the bleed); where one leaves less blood
   the nozzle starts the better one. Staying is what Algorithm 2 from Algorithm 3's start does: the winner's own
   run of Algorithm 3's look-ahead (the episode's first steps if it stays), then the nozzle held where that run
   ended, to the same horizon (``_algorithm2_then_hold``; holding from the start alone, before, made a sweep look
   better than Algorithm 2 there where the pool by the start refills: case2, seed 1).

The controller runs every step in every world (a travelling world's plan is not used); a look costs ``lookahead``
forward steps of (1 + ``candidates``) worlds per world of the model, without gradients.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hemosuction.pbf import Model, SolverPBF, State

from .checks import check_integers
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
    stall: float = 0.2
    """Look only when the blood below y_goal fell by less than this fraction of itself since the last check (or the
    start, or the arrival); 1: whenever a look is due (looked every ``window`` steps from case2's seed 1 at step 24,
    while Algorithm 2 was still clearing the pool by the start, and got there 13 steps later than ``mpc``)."""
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
    tour: int = 0
    """Cells of a tour option (``plan_tour``: the fullest cells whose gates do not overlap, from the farthest back to
    where the nozzle is); 0 or 1: none, the default (tried on a few troughs, where a tour could not come back to the
    bleed before the episode ended; ``with_tour`` turns it on for the ablation)."""
    dwell: int = 5
    """Steps a tour or a sweep holds at each of its cells [steps]."""
    sweep: int = 6
    """Cells of the start sweep weighed against Algorithm 3's start at t0 (``_sweep_start``); 0: none."""
    flow_sweep: bool = True
    """Weigh a sweep along the blood's flow (``flow_sweep``) at t0 too."""
    stay_runs_algorithm_2: bool = True
    """At t0, staying is Algorithm 3's run of Algorithm 2 from its start, then holding (``_algorithm2_then_hold``);
    False: holding the nozzle at the start for the whole look-ahead (as before; ``hold_to_stay`` for the ablation)."""
    decide: str = "lookahead"
    """How a look decides: ``"lookahead"`` (the options simulated side by side, the default) or ``"picture"`` (the
    ablation without simulation: go to the best cell when its discounted blood exceeds ``advantage`` times the blood
    in the gate now)."""
    advantage: float = 2.0
    """``decide="picture"``: how much more blood a cell must promise than the gate holds now."""

    def __post_init__(self) -> None:
        check_integers("GlobalParams", self, {"window": 1, "hold": 0, "candidates": 1, "lookahead": 1, "stuck": 1,
                                              "tour": 0, "dwell": 0, "sweep": 0})
        reals = {"far_fraction": "[0, 1]", "stall": "[0, 1]", "margin": ">= 0", "cell": "> 0", "travel_cost": "> 0",
                 "advantage": "> 0"}
        for name, bound in reals.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise TypeError(f"GlobalParams.{name} = {value!r} must be a number {bound}")
            ok = {"[0, 1]": 0 <= value <= 1, ">= 0": value >= 0, "> 0": value > 0}[bound]
            if not ok or not np.isfinite(value):
                raise ValueError(f"GlobalParams.{name} = {value!r} must be {'in ' if bound[0] == '[' else ''}{bound}")
        for name in ("flow_sweep", "stay_runs_algorithm_2"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"GlobalParams.{name} = {getattr(self, name)!r} must be True or False")
        if self.decide not in ("lookahead", "picture"):
            raise ValueError(f"GlobalParams.decide = {self.decide!r} must be 'lookahead' or 'picture'")


def travel_step(constraints: ToolConstraints, nozzle: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """One step from ``nozzle`` towards ``goal`` (both (k, 3) [cm]) at the step limit, made feasible."""
    return constraints.step_points(nozzle, goal)


class Routes:
    """A nozzle route per world: waypoints [cm] visited in order at the step limit, ``dwell`` steps held at each but
    the last (held for good; one ``dwell`` for every route or one a route); a waypoint the nozzle gets no closer to for ``stuck`` steps (a wall in the way) is
    passed. The look-ahead's options and the executed trips are both routes."""

    def __init__(self, constraints: ToolConstraints, waypoints: list, dwell, stuck: int):
        self.constraints = constraints
        self.waypoints = [np.asarray(p, float).reshape(-1, 3) for p in waypoints]
        self.last = np.array([len(p) - 1 for p in self.waypoints])
        self.index = np.zeros(len(self.waypoints), dtype=int)
        self.clock = np.zeros(len(self.waypoints), dtype=int)
        self.still = np.zeros(len(self.waypoints), dtype=int)
        self.dwell = np.broadcast_to(np.asarray(dwell, dtype=int), (len(self.waypoints),)).copy()
        """Steps held at each waypoint but the last, per route (one value for all, or one a route)."""
        self.stuck = int(stuck)
        self.done = np.zeros(len(self.waypoints), dtype=bool)
        """At the last waypoint (or stuck short of it)."""

    def step(self, nozzle: np.ndarray) -> np.ndarray:
        """The next target of every route from ``nozzle`` (k, 3) [cm]."""
        aim = np.array([p[i] for p, i in zip(self.waypoints, self.index)])
        moved = travel_step(self.constraints, nozzle, aim)
        there = np.max(np.abs(aim - moved), axis=1) <= self.constraints.max_step * 1.001
        self.still = np.where(~there & (np.max(np.abs(moved - nozzle), axis=1) < 1e-4), self.still + 1, 0)
        self.clock = np.where(there, self.clock + 1, 0)
        reached = there | (self.still >= self.stuck)
        final = self.index >= self.last
        self.done |= final & reached
        move_on = ~final & ((there & (self.clock > self.dwell)) | (self.still >= self.stuck))
        self.index = np.where(move_on, self.index + 1, self.index)
        self.clock[move_on], self.still[move_on] = 0, 0
        return moved


def plan_tour(cells: np.ndarray, values: np.ndarray, start_xz: np.ndarray, reach: float, count: int) -> np.ndarray:
    """A sweep over the blood and back: up to ``count`` cells (x, z) [cm], the fullest first among cells at least
    ``reach`` apart (their gates do not overlap), visited from the one farthest from ``start_xz`` nearest-next, and
    then ``start_xz`` itself (where the nozzle held, usually by the bleed), so that the sweep ends where the blood
    keeps coming."""
    chosen = []
    for k in np.argsort(-values, kind="stable"):
        if values[k] <= 0 or len(chosen) == count:
            break
        if all(np.max(np.abs(cells[k] - c)) >= reach for c in chosen):
            chosen.append(cells[k])
    if not chosen:
        return np.zeros((0, 2))
    start = np.asarray(start_xz, float)
    left = list(range(len(chosen)))
    first = max(left, key=lambda i: float(np.max(np.abs(chosen[i] - start))))
    order, here = [], chosen[first]
    while left:
        j = min(left, key=lambda i: float(np.max(np.abs(chosen[i] - here))))
        order.append(chosen[j])
        here = chosen[j]
        left.remove(j)
    return np.asarray([*order, start]).reshape(-1, 2)


def flow_sweep(x: np.ndarray, bleed: np.ndarray, reach: float, cell: float, dry_cost: float = 4.0) -> np.ndarray:
    """A sweep along the blood's flow: waypoints (x, z) [cm] from the blood farthest from the ``bleed`` [cm] (3,) back
    to the bleed, for the blood ``x`` [cm] (n, 3) (active particles of one world).

    The blood is binned on an x–z grid of ``cell``; the way from the bleed's cell to every cell is the cheapest path
    over the grid (8-connected). A step into a cell with blood costs its length divided by the cell's depth in the
    blood (``blood_depth``: 1 at the blood's edge, 2 a cell further in, ...), so the way keeps to the middle of a
    channel of blood rather than cutting its corners; a step into a cell without blood costs ``dry_cost`` times its
    length, so the way crosses a dry pass between pools only where it must. The sweep is the way to the blood cell
    farthest by that cost, walked back cell by cell to the bleed: the way the blood ran, as the end-to-emit baseline
    walks its landmark path, but found in the blood. ``reach`` (the gate's half-side [cm]) ends the sweep at the
    bleed once a cell lies in the bleed's own gate."""
    import heapq

    start = np.asarray(bleed, float)[[0, 2]]
    if len(x) == 0:
        return start[None]
    xz = x[:, [0, 2]]
    lo = np.minimum(xz.min(axis=0), start) - cell
    idx = np.floor((xz - lo) / cell).astype(int)
    shape = np.maximum(idx.max(axis=0), np.floor((start - lo) / cell).astype(int)) + 2
    counts = np.zeros(shape, dtype=int)
    np.add.at(counts, (idx[:, 0], idx[:, 1]), 1)
    cost = np.where(counts > 0, 1.0 / np.maximum(blood_depth(counts > 0), 1), dry_cost)
    source = tuple(np.floor((start - lo) / cell).astype(int))
    dist = np.full(shape, np.inf)
    prev = np.full((*shape, 2), -1, dtype=int)
    dist[source] = 0.0
    heap = [(0.0, source)]
    moves = [(a, b, cell * float(np.hypot(a, b))) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for a, b, length in moves:
            u, v = i + a, j + b
            if 0 <= u < shape[0] and 0 <= v < shape[1]:
                nd = d + length * cost[u, v]
                if nd < dist[u, v]:
                    dist[u, v] = nd
                    prev[u, v] = (i, j)
                    heapq.heappush(heap, (nd, (u, v)))
    wet = np.argwhere(counts > 0)
    here = tuple(wet[int(np.argmax(dist[wet[:, 0], wet[:, 1]]))])
    chosen: list[np.ndarray] = []
    while here != source:
        centre = lo + (np.asarray(here) + 0.5) * cell
        if np.max(np.abs(centre - start)) < reach:
            break  # in the bleed's own gate: the sweep ends at the bleed
        chosen.append(centre)
        here = tuple(prev[here])
    return np.asarray([*chosen, start]).reshape(-1, 2)


def blood_depth(wet: np.ndarray) -> np.ndarray:
    """For each cell of a boolean grid, its chessboard distance in cells to the nearest cell that is not ``wet``
    (0 there; the grid's outside counts as not wet)."""
    depth = np.zeros(wet.shape, dtype=int)
    inside = wet.copy()
    level = 0
    while inside.any():
        level += 1
        depth[inside] = level
        padded = np.pad(inside, 1, constant_values=False)
        rows, cols = inside.shape
        shrunk = np.ones_like(inside)
        for a in (0, 1, 2):
            for b in (0, 1, 2):
                shrunk &= padded[a:a + rows, b:b + cols]
        inside = shrunk
    return depth


def blood_picture(x: np.ndarray, nozzle: np.ndarray, reach: float, cell: float):
    """The blood ``x`` [cm] (n, 3) (active particles of one world) seen from ``nozzle``: the centres (x, z) [cm] of an
    x–z grid of ``cell`` over it, each cell's value (the particles outside the nozzle's gate, half-side ``reach``,
    that lie in the cell's own gate box; 0 for a cell whose centre is inside the nozzle's gate) and the fraction of
    the blood outside the nozzle's gate."""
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
    value = np.all(np.abs(xz[None, :, :] - centres[:, None, :]) <= reach, axis=2).sum(axis=1).astype(float)
    away = np.any(np.abs(centres - here) > reach, axis=1)
    return centres, np.where(away, value, 0.0), far


def blood_goals(x: np.ndarray, nozzle: np.ndarray, reach: float, cell: float, max_step: float,
                travel_cost: float, count: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The ``count`` best places to go for the blood ``x`` [cm] (n, 3) from ``nozzle``: the cells of
    ``blood_picture`` by value discounted by travel, value / (1 + steps / travel_cost) (steps: the infinity-norm
    distance over the step limit), best first, with their scores; and the fraction of the blood outside the gate.
    Fewer (or none) where fewer cells hold blood."""
    centres, value, far = blood_picture(x, nozzle, reach, cell)
    steps = np.max(np.abs(centres - nozzle[[0, 2]]), axis=1) / max_step
    score = value / (1.0 + steps / travel_cost)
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
        self.options = 1 + g.candidates + (1 if g.tour > 1 else 0)
        """Look-ahead worlds per world: staying, the candidate cells, the tour."""
        self.look = Model.from_mesh(
            model.mesh_points.numpy(), model.mesh_indices.numpy().reshape(-1, 3),
            emitters=[e for e in model.emitters for _ in range(self.options)], domain_min=model.domain_min,
            domain_max=model.domain_max, params=model.params, suction=model.suction,
            particles_per_world=model.particles_per_world, device=model.device)
        """The look-ahead's model: world (w, k) at index w · options + k."""
        self.look_loop = ClosedLoop(self.look)
        self.decisions: list[dict] = []
        """Every look around, in order, a dict each. Always: ``step`` (the control step; 0: the start), ``world``,
        ``nozzle`` [cm] (where it was; at t0 Algorithm 3's start), ``go`` (it left), ``left`` (particles below y_goal at
        the look-ahead's end, staying first, then each option in the order of ``options``) and ``lookahead`` (steps). At
        t0 (``step`` 0): ``options`` the sweeps' waypoints [cm] (not staying), ``kinds`` their names ("sweep start",
        "flow sweep start"), ``held`` (what holding the nozzle at the start would leave; ``left[0]`` is Algorithm 2
        there, then holding, where Algorithm 3 ran, else ``held``) and ``choice`` (the sweep taken, or None: Algorithm
        3's start). Later: ``options`` the routes of every option, staying's (the nozzle itself) first, ``far_fraction``
        (blood outside the gate) and ``choice`` ("cell", "tour" or None: it stayed). With ``decide="picture"``:
        ``options`` the best cell only, ``gate``, ``score`` and ``far_fraction``, no ``left`` or ``lookahead``."""

    def reset(self, scene, state: State, *, progress=None, stop=None) -> np.ndarray:
        start = super().reset(scene, state, progress=progress, stop=stop)
        b = self.model.num_worlds
        self.mode = np.full(b, LOCAL)
        self.routes: list[Routes | None] = [None] * b
        """Each travelling world's route (a cell, or a tour of cells)."""
        self.held = np.zeros(b, dtype=int)
        """Steps since the spot was taken (the start or an arrival)."""
        self.checked = self.model.status_counts(state)[:, 1].astype(float)
        """Blood below y_goal at each world's last stall check (or the start, or its arrival)."""
        self.decisions = []
        if self.global_params.sweep > 1:
            start = self._sweep_start(state, np.array(start, dtype=float))
        return start

    def _sweep_start(self, state: State, start: np.ndarray) -> np.ndarray:
        """At t0 the nozzle may start anywhere: weigh Algorithm 3's start against a sweep that starts at the farthest
        of the fullest cells and comes back through the others to Algorithm 3's start (``plan_tour``) and a sweep
        along the blood's flow back to the bleed (``flow_sweep``), by a look-ahead to the episode's end; the worlds
        where a sweep leaves less blood start the better one."""
        g, c, b, k = self.global_params, self.constraints, self.model.num_worlds, self.options
        n = self.model.particles_per_world
        x = state.particle_x.numpy().reshape(b, n, 3)
        active = state.particle_status.numpy().reshape(b, n) == 1
        reach = float(self.model.suction.gate_half_extent)
        routes = [start[w][None] for w in range(b) for _ in range(k)]
        first = np.repeat(start, k, axis=0)
        sweeps: dict[int, dict[int, np.ndarray]] = {}

        def on_floor(xz: np.ndarray) -> np.ndarray:
            return c.project_points(np.column_stack([xz[:, 0], np.full(len(xz), c.lower[1]), xz[:, 1]]))

        for w in range(b):
            blood = x[w][active[w]]
            centres, value, far = blood_picture(blood, start[w], reach, g.cell)
            if far < g.far_fraction:
                continue
            options = {}
            tour = plan_tour(centres, value, start[w][[0, 2]], reach, g.sweep)
            if len(tour) >= 3:  # a sweep needs a cell to start at, one on the way, and the way back
                points = on_floor(tour)
                points[-1] = start[w]
                options[1] = points
            if g.flow_sweep and k >= 3:
                way = flow_sweep(blood, self.model.emitters[w].position, reach, g.cell)
                if len(way) >= 3:
                    options[2] = on_floor(way)
            for j, points in options.items():
                first[w * k + j], routes[w * k + j] = points[0], points[1:]
            if options:
                sweeps[w] = options
        if not sweeps:
            return start
        self.look.set_emitters([e for e in self.model.emitters for _ in range(k)])
        self.look_loop.state.assign(replicate_state(self.model, state, self.look, [w for w in range(b) for _ in range(k)]))
        horizon = g.lookahead if self.episode_steps is None else min(g.lookahead, self.episode_steps)
        dwell = [0 if j == 2 else g.dwell for _ in range(b) for j in range(k)]  # the flow sweep walks on
        trips = Routes(c, routes, dwell, g.stuck)
        self.look_loop.run(max(horizon, 1), nozzle=first, act=lambda now, at, s: (trips.step(at), None),
                           count=False, phase="lookahead")
        left = self.look_loop.counts_below().reshape(b, k)
        local = self._algorithm2_then_hold(horizon) if g.stay_runs_algorithm_2 else None
        swept = []
        names = {1: "sweep start", 2: "flow sweep start"}
        for w, options in sweeps.items():
            best = min(options, key=lambda j: (left[w, j], j))
            stay = left[w, 0] if local is None else local[w]
            go = left[w, best] < stay - max(2.0, g.margin * stay)
            self.decisions.append({"step": 0, "world": w, "nozzle": start[w].tolist(),
                                   "options": [options[j].tolist() for j in sorted(options)],
                                   "kinds": [names[j] for j in sorted(options)],
                                   "left": [int(stay), *[int(left[w, j]) for j in sorted(options)]],
                                   "held": int(left[w, 0]), "lookahead": horizon, "go": bool(go),
                                   "choice": names[best] if go else None})
            if go:
                points = options[best]
                start[w] = points[0]
                self.mode[w] = TRAVEL
                self.routes[w] = Routes(c, [points[1:]], 0 if best == 2 else g.dwell, g.stuck)
                swept.append(w)
        if swept:
            self.controller.reset(start, worlds=swept)
        return start

    def _algorithm2_then_hold(self, horizon: int) -> np.ndarray | None:
        """What staying at Algorithm 3's start leaves after ``horizon`` steps, per world: Algorithm 2 from there for
        the steps of Algorithm 3's look-ahead (its winner's run, ``StartResult.end``: the episode's own first steps),
        then the nozzle held where that run ended. None where Algorithm 3 did not run or its look-ahead is longer."""
        results = self.start_results
        if not results or any(r.end is None for r in results) or results[0].end["steps"] > horizon:
            return None
        ends = [r.end for r in results]
        state = self.model.state()
        state.set_numpy(particle_x=np.concatenate([e["particle_x"] for e in ends]),
                        particle_v=np.concatenate([e["particle_v"] for e in ends]),
                        particle_status=np.concatenate([e["particle_status"] for e in ends]),
                        sim_step=ends[0]["sim_step"])
        loop = ClosedLoop(self.model)
        loop.state.assign(state)
        loop.run(horizon - ends[0]["steps"], nozzle=np.stack([e["nozzle"] for e in ends]), count=False,
                 phase="lookahead")
        return loop.counts_below()

    def act(self, state: State, nozzle: np.ndarray, step: int) -> tuple[np.ndarray, PlanInfo]:
        g = self.global_params
        target, info = self.controller.act(state, nozzle)
        nozzle = np.array(np.broadcast_to(np.asarray(nozzle, float), target.shape))
        self.held += 1
        due = np.flatnonzero((self.mode == LOCAL) & (self.held >= g.hold) & ((self.held - g.hold) % g.window == 0))
        if len(due) and g.stall < 1:
            now = self.model.status_counts(state)[:, 1].astype(float)
            stalled = now[due] > (1.0 - g.stall) * self.checked[due]
            self.checked[due] = now[due]
            due = due[stalled]
        if len(due):
            self._look(state, nozzle, due, step)
        arrived = []
        for w in np.flatnonzero(self.mode == TRAVEL):
            route = self.routes[w]
            target[w] = route.step(nozzle[w][None])[0]
            if route.done[0]:
                arrived.append(w)
        if arrived:
            self.mode[arrived], self.held[arrived] = LOCAL, 0
            self.checked[arrived] = self.model.status_counts(state)[arrived, 1]
            for w in arrived:
                self.routes[w] = None
            self.controller.reset(target, worlds=arrived)  # Algorithm 2 plans afresh from where it arrived
        return target, info

    def _look(self, state: State, nozzle: np.ndarray, worlds: np.ndarray, step: int) -> None:
        """Weigh the best cells (and a tour of the fullest) against staying for the given worlds, by a look-ahead
        over batched worlds (or by the picture alone: ``decide="picture"``)."""
        g, c, b, k = self.global_params, self.constraints, self.model.num_worlds, self.options
        n = self.model.particles_per_world
        x = state.particle_x.numpy().reshape(b, n, 3)
        active = state.particle_status.numpy().reshape(b, n) == 1
        reach = float(self.model.suction.gate_half_extent)
        low = c.lower[1]
        # Every option is a route; an option that is not filled in below stays where the nozzle is.
        routes = [nozzle[w][None] for w in range(b) for _ in range(k)]
        looking = []
        for w in worlds:
            blood = x[w][active[w]]
            cells, scores, far = blood_goals(blood, nozzle[w], reach, g.cell, c.max_step, g.travel_cost,
                                             g.candidates)
            if far < g.far_fraction or len(cells) == 0:
                continue
            on_floor = [c.project_point(np.array([cx, low, cz])) for cx, cz in cells]
            for j, point in enumerate(on_floor):
                routes[w * k + 1 + j] = point[None]
            options = 1 + len(cells)
            if g.tour > 1:
                centres, value, _ = blood_picture(blood, nozzle[w], reach, g.cell)
                tour = plan_tour(centres, value, nozzle[w][[0, 2]], reach, g.tour)
                if len(tour) > 1:
                    routes[w * k + k - 1] = c.project_points(np.column_stack([tour[:, 0], np.full(len(tour), low),
                                                                               tour[:, 1]]))
                    options = k
            looking.append((int(w), options, far, [float(v) for v in scores], blood, on_floor))
        if not looking:
            return
        if g.decide == "picture":
            for w, options, far, scores, blood, on_floor in looking:
                gate = int(np.all(np.abs(blood[:, [0, 2]] - nozzle[w][[0, 2]]) <= reach, axis=1).sum())
                go = scores[0] > g.advantage * max(gate, 1)
                self.decisions.append({"step": int(step), "world": w, "nozzle": nozzle[w].tolist(),
                                       "options": [on_floor[0].tolist()], "gate": gate, "score": scores[0],
                                       "far_fraction": far, "go": bool(go)})
                if go:
                    self._travel(w, on_floor[0][None], tour=False)
            return
        self.look.set_emitters([e for e in self.model.emitters for _ in range(k)])
        self.look_loop.state.assign(replicate_state(self.model, state, self.look, [w for w in range(b) for _ in range(k)]))
        horizon = g.lookahead if self.episode_steps is None else min(g.lookahead, self.episode_steps - step)
        trips = Routes(c, routes, g.dwell, g.stuck)
        run = self.look_loop.run(max(horizon, 1), nozzle=np.repeat(nozzle, k, axis=0),
                                 act=lambda now, at, s: (trips.step(at), None), count=False, phase="lookahead")
        left = self.look_loop.counts_below().reshape(b, k)
        for w, options, far, scores, blood, on_floor in looking:
            used = [0, *range(1, 1 + len(on_floor)), *([k - 1] if options == k and g.tour > 1 else [])]
            stay = int(left[w, 0])
            best = min(used[1:], key=lambda j: left[w, j])
            go = left[w, best] < stay - max(2.0, g.margin * stay)
            self.decisions.append({"step": int(step), "world": w, "nozzle": nozzle[w].tolist(),
                                   "options": [routes[w * k + j].tolist() for j in used],
                                   "left": [int(left[w, j]) for j in used], "far_fraction": far,
                                   "lookahead": run.steps, "go": bool(go),
                                   "choice": None if not go else ("tour" if best == k - 1 and g.tour > 1 else "cell")})
            if go:
                self._travel(w, routes[w * k + best], tour=len(routes[w * k + best]) > 1)

    def _travel(self, w: int, waypoints: np.ndarray, tour: bool) -> None:
        g = self.global_params
        self.mode[w] = TRAVEL
        self.routes[w] = Routes(self.constraints, [waypoints], g.dwell if tour else 0, g.stuck)


def picture_only(**kwargs) -> MPCGlobalPolicy:
    """The ablation of ``mpc-global`` without any look-ahead (``decide="picture"``, no start sweep), as a plug-in:
    ``--policies hemosuction.mpc.global_policy:picture_only`` (takes ``mpc.PLUGIN_ARGUMENTS``)."""
    return _ablation("mpc-global, picture only", GlobalParams(decide="picture", sweep=0), **kwargs)


def with_tour(**kwargs) -> MPCGlobalPolicy:
    """``mpc-global`` with a tour of 6 cells among its look-ahead options (plug-in, as ``picture_only``)."""
    return _ablation("mpc-global, with a tour", GlobalParams(tour=6), **kwargs)


def no_sweep(**kwargs) -> MPCGlobalPolicy:
    """``mpc-global`` without its start sweep (plug-in, as ``picture_only``)."""
    return _ablation("mpc-global, no start sweep", GlobalParams(sweep=0), **kwargs)


def no_flow_sweep(**kwargs) -> MPCGlobalPolicy:
    """``mpc-global`` without the start sweep along the blood's flow (plug-in, as ``picture_only``)."""
    return _ablation("mpc-global, no flow sweep", GlobalParams(flow_sweep=False), **kwargs)


def no_travel_cost(**kwargs) -> MPCGlobalPolicy:
    """The ablation of ``mpc-global`` whose picture does not discount a cell by its travel (plug-in, as
    ``picture_only``)."""
    return _ablation("mpc-global, no travel cost", GlobalParams(travel_cost=1e12), **kwargs)


def hold_to_stay(**kwargs) -> MPCGlobalPolicy:
    """The ablation of ``mpc-global`` whose t0 look-ahead models staying as holding the nozzle at Algorithm 3's
    start, not as Algorithm 2 running there (plug-in, as ``picture_only``)."""
    return _ablation("mpc-global, staying held at t0", GlobalParams(stay_runs_algorithm_2=False), **kwargs)


def always_look(**kwargs) -> MPCGlobalPolicy:
    """The ablation of ``mpc-global`` that looks around at every due step, stalled or not (plug-in)."""
    return _ablation("mpc-global, no stall test", GlobalParams(stall=1.0), **kwargs)


def _ablation(name: str, params: GlobalParams, *, model, constraints, mpc=None, solver=None, seeds=(0,),
              start_samples: int = 10, lookahead: int = 100, episode_steps: int | None = None,
              **_) -> MPCGlobalPolicy:
    policy = MPCGlobalPolicy(model, constraints, mpc, solver=solver, start_samples=start_samples, lookahead=lookahead,
                             seeds=seeds, global_params=params, episode_steps=episode_steps)
    policy.name = name
    return policy


__all__ = ["GlobalParams", "MPCGlobalPolicy", "Routes", "always_look", "blood_depth", "blood_goals", "blood_picture",
           "flow_sweep", "hold_to_stay", "no_flow_sweep", "no_sweep", "no_travel_cost", "picture_only", "plan_tour",
           "travel_step", "with_tour"]
