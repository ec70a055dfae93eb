"""Suction policies: the MPC of the paper and the four handcrafted baselines (paper §IV-A, DESIGN §3b).

Every policy has the same interface, over every world of the model at once: ``reset(scene, state) -> start`` (the
nozzle where suction starts: (3,) for every world or (num_worlds, 3)) and ``act(state, nozzle, step) -> (target,
info)``: the nozzle's target for the next simulation step from where the nozzle is now (``mpc.ClosedLoop`` passes
the tool's position, which a lagging robot may hold short of the last target), and the MPC's ``PlanInfo`` (None for
a baseline).
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from hemosuction.pbf import Model, SolverPBF, State

from .constraints import ToolConstraints
from .controller import MPCController, MPCParams, PlanInfo


class Policy(Protocol):
    """A suction policy."""

    name: str

    def reset(self, scene, state: State, *, progress: Callable | None = None,
              stop: Callable[[], bool] | None = None) -> np.ndarray:
        """Prepare for an episode from ``state`` (the end of the warm-up); return the nozzle's start [cm].
        ``progress(n)`` and ``stop()`` serve a long preparation (Algorithm 3)."""

    def act(self, state: State, nozzle: np.ndarray, step: int) -> tuple[np.ndarray, PlanInfo | None]:
        """The nozzle's target [cm] for control step ``step`` (0 at t0) with the nozzle now at ``nozzle``."""


class FixedPolicy:
    """Holds the nozzle at one point (fixed at emission, at the flow's end or its middle)."""

    def __init__(self, name: str, point, constraints: ToolConstraints):
        self.name = name
        self.point = constraints.project_point(point)

    def reset(self, scene, state: State, *, progress=None, stop=None) -> np.ndarray:
        return self.point.copy()

    def act(self, state: State, nozzle: np.ndarray, step: int) -> tuple[np.ndarray, None]:
        return self.point.copy(), None


class PathPolicy:
    """Moves the nozzle along a polyline at a constant speed (end-to-emit), then holds its last point. The polyline is
    laid on the tissue: where the tissue under a segment rises above it (``ToolConstraints.floor``), the segment is
    cut into pieces of at most ``LAY_STEP`` and each point lifted onto the tissue (not above the tool box), so the
    path climbs over a ridge and its length counts the climb."""

    LAY_STEP = 0.02
    """Longest piece of a segment laid on the tissue [cm]."""

    def __init__(self, name: str, waypoints, constraints: ToolConstraints, speed: float | None = None):
        self.name = name
        pts = np.array([constraints.project_point(p) for p in np.asarray(waypoints, dtype=float).reshape(-1, 3)])
        self.waypoints = self.lay_on_tissue(pts, constraints)
        self.speed = constraints.max_step if speed is None else float(speed)
        """Distance along the path per step [cm] (at most the step limit, default exactly it)."""
        seg = np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])

    @classmethod
    def lay_on_tissue(cls, points: np.ndarray, constraints: ToolConstraints) -> np.ndarray:
        """The polyline through ``points`` (k, 3) [cm] laid on the tissue: each segment as it is where the tissue
        stays below it, else cut into pieces of at most ``LAY_STEP`` whose points are lifted onto the tissue."""
        out = [points[:1]]
        for a, b in zip(points[:-1], points[1:]):
            pieces = max(int(np.ceil(np.max(np.abs(b - a)) / cls.LAY_STEP)), 1)
            line = a + np.linspace(0.0, 1.0, pieces + 1)[1:, None] * (b - a)
            lift = np.minimum(constraints.floor_at(line), constraints.upper[1]) - line[:, 1]
            if lift.max() > 1e-5:
                line[:, 1] += np.maximum(lift, 0.0)
                out.append(line)
            else:
                out.append(b[None])
        return np.concatenate(out, axis=0)

    def position_at(self, distance: float) -> np.ndarray:
        """The point at arc length ``distance`` [cm] along the path."""
        d = float(np.clip(distance, 0.0, self._cum[-1]))
        k = int(np.clip(np.searchsorted(self._cum, d, side="right") - 1, 0, len(self.waypoints) - 2)) if len(
            self.waypoints) > 1 else 0
        if len(self.waypoints) == 1:
            return self.waypoints[0].copy()
        seg = self._cum[k + 1] - self._cum[k]
        s = 0.0 if seg <= 0 else (d - self._cum[k]) / seg
        return self.waypoints[k] + s * (self.waypoints[k + 1] - self.waypoints[k])

    def reset(self, scene, state: State, *, progress=None, stop=None) -> np.ndarray:
        return self.waypoints[0].copy()

    def act(self, state: State, nozzle: np.ndarray, step: int) -> tuple[np.ndarray, None]:
        # The arc-length step is the speed; the infinity-norm step limit then holds because |Δ|∞ ≤ |Δ|₂.
        return self.position_at((step + 1) * self.speed), None


class MPCPolicy:
    """Algorithm 2 in every world of the model, started where Algorithm 3 says (world w drawing its candidates with
    ``seeds[w]``), or at a given point, or at the scene's suction start (``start_samples`` 0)."""

    name = "mpc"

    def __init__(self, model: Model, constraints: ToolConstraints, params: MPCParams | None = None, *,
                 solver: SolverPBF | None = None, start_samples: int = 10, lookahead: int = 100,
                 batched_start: bool = True, seeds=(0,), start=None):
        self.model = model
        self.constraints = constraints
        self.params = params or MPCParams()
        self.controller = MPCController(model, constraints, self.params, solver=solver)
        self.start_samples = int(start_samples)
        self.lookahead = int(lookahead)
        self.batched_start = bool(batched_start)
        """Algorithm 3's candidates side by side as worlds (else one at a time; one world only)."""
        self.seeds = [int(s) for s in seeds]
        if len(self.seeds) == 1 and model.num_worlds > 1:
            self.seeds = self.seeds * model.num_worlds
        if len(self.seeds) != model.num_worlds:
            raise ValueError(f"MPCPolicy: {len(self.seeds)} seeds for {model.num_worlds} worlds")
        self.fixed_start = None if start is None else np.asarray(start, dtype=float)
        self.start_results = None
        """Algorithm 3's ``StartResult`` of each world, after ``reset`` (None without a start search)."""

    def reset(self, scene, state: State, *, progress=None, stop=None) -> np.ndarray:
        from .start import select_start, select_starts

        worlds = self.model.num_worlds
        self.start_results = None
        if self.fixed_start is not None or self.start_samples <= 0:
            start = self.fixed_start if self.fixed_start is not None else np.asarray(scene.suction.start, float)
            starts = np.tile(self.constraints.project_point(start), (worlds, 1))
        else:
            if self.batched_start or worlds > 1:
                self.start_results = select_starts(
                    self.model, state, self.constraints, self.params, samples=self.start_samples,
                    lookahead=self.lookahead, seeds=self.seeds, progress=progress, stop=stop,
                )
            else:
                self.start_results = [select_start(
                    self.model, state, self.constraints, self.params, samples=self.start_samples,
                    lookahead=self.lookahead, seed=self.seeds[0], batched=False, progress=progress, stop=stop,
                )]
            starts = np.stack([r.best for r in self.start_results])
        self.controller.reset(starts)
        return starts.copy()

    def act(self, state: State, nozzle: np.ndarray, step: int) -> tuple[np.ndarray, PlanInfo]:
        return self.controller.act(state, nozzle)


PAPER_POLICIES = ("mpc", "fixed-emission", "fixed-end", "fixed-middle", "end-to-emit")
"""The policies of the paper's tables: its MPC (Algorithms 2–3) and the four handcrafted baselines."""
POLICY_NAMES = (*PAPER_POLICIES, "mpc-global")
"""Every policy by name: the paper's and ``mpc-global`` (``mpc.global_policy``: Algorithm 2 with a global choice of
where to be)."""


def fixed_emission_point(scene) -> np.ndarray:
    """The point the fixed-at-emission baseline uses: the scene's landmark, else the bleed at the tool's lowest
    height."""
    lm = scene.landmarks
    if getattr(lm, "fixed_emission", None) is not None:
        return np.asarray(lm.fixed_emission, float)
    p = np.asarray(scene.emitter.position, float).copy()
    p[1] = float(scene.tool_min[1])
    return p


def baseline_variants(name: str, scene, constraints: ToolConstraints) -> list:
    """The handcrafted policy ``name`` for this scene; a scene with several flow ends (or end-to-emit paths) gives one
    variant each, and the run reports their average (Table II's "(avg)")."""
    lm = scene.landmarks
    if name == "fixed-emission":
        return [FixedPolicy(name, fixed_emission_point(scene), constraints)]
    if name == "fixed-end":
        if not lm.flow_ends:
            raise ValueError(f"scene {scene.name!r} has no flowEnd landmark, which policy 'fixed-end' needs")
        return [FixedPolicy(name, end, constraints) for end in lm.flow_ends]
    if name == "fixed-middle":
        if lm.flow_middle is None:
            raise ValueError(f"scene {scene.name!r} has no flowMiddle landmark, which policy 'fixed-middle' needs")
        return [FixedPolicy(name, lm.flow_middle, constraints)]
    if name == "end-to-emit":
        if lm.end_to_emit_paths:
            return [PathPolicy(name, path, constraints) for path in lm.end_to_emit_paths]
        if not lm.flow_ends:
            raise ValueError(f"scene {scene.name!r} has neither endToEmitPath nor flowEnd, which 'end-to-emit' needs")
        emit = fixed_emission_point(scene)
        return [PathPolicy(name, [end, emit], constraints) for end in lm.flow_ends]
    raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICY_NAMES)} or a plugged-in "
                     "'module:Class'")
