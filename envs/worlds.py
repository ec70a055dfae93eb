"""The worlds under the environments: B copies of one cavity stepped in the same launches, with their bookkeeping.

``SuctionWorlds`` is what ``SuctionEnv`` (one world) and ``SuctionVectorEnv`` (B worlds) both run, so the two
step alike by construction. One step, for every world at once:

    target = tool box ∩ (nozzle + clip(action, ±max_step))     (mpc.ToolConstraints, the MPC's own projection)
    mpc.ClosedLoop.advance(target)                              (solver.step(a, b, control); a, b = b, a)
    counts per world → reward = removed this step [ml] − path_penalty · |move| [cm]
    terminated: no blood left in the cavity and none still to come (the bleed has emitted all it will);
    truncated: max_steps control steps done

``reset(worlds, emitters)`` refills the given worlds: an empty cavity, ``warmup`` steps with the suction off and the
nozzle at the scene's start (as ``mpc.Episode.warm_up``). When only some worlds reset (a vector env's autoreset),
the others are set aside and put back after, and the reset worlds' bleeds are shifted in time to the model's step
counter (``EmitterSpec.start_step``), so every world continues as if it were alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from hemosuction.mpc import ClosedLoop, StepRecord, ToolConstraints, suction_metrics
from hemosuction.mpc.metrics import remaining_fraction
from hemosuction.pbf import BloodMap, Model, SimParams, State

OBSERVATIONS = ("image", "particles")
"""Observation kinds: ``image`` (nozzle + a top-down blood depth / surface height map) or ``particles`` (nozzle +
particle positions, padded, with a mask)."""


def copy_worlds(dst: State, src: State, worlds, per_world: int) -> None:
    """Copy the particle slots of the given worlds from ``src`` into ``dst`` (positions, velocities, status)."""
    for w in worlds:
        offset = int(w) * per_world
        for name in ("particle_x", "particle_v", "particle_status"):
            wp.copy(getattr(dst, name), getattr(src, name), dest_offset=offset, src_offset=offset, count=per_world)



def _numbers(values, expected: str) -> np.ndarray:
    """``values`` as a float array, or ValueError ``expected``, got …: strings, objects and complex numbers are
    refused (numpy would drop an imaginary part with only a warning)."""
    try:
        raw = np.asarray(values)
        if np.iscomplexobj(raw):
            raise TypeError
        return np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{expected}, got {values!r}") from None

class SuctionWorlds:
    """``num_worlds`` copies of ``scene`` and their episodes (module docstring)."""

    def __init__(self, scene, num_worlds: int, *, sim: SimParams | None = None, warmup: int = 200,
                 max_steps: int = 300, observation: str = "image", image_shape=(32, 32), max_step: float = 0.05,
                 path_penalty: float = 0.0, device=None):
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation={observation!r}: choose one of {', '.join(OBSERVATIONS)}")
        self.scene = scene
        self.model = Model.from_scene(scene, params=sim, emitters=[scene.emitter] * int(num_worlds), device=device)
        self.loop = ClosedLoop(self.model)
        self.constraints = ToolConstraints.from_scene(scene, max_step=max_step, device=self.model.device)
        self.warmup, self.max_steps = int(warmup), int(max_steps)
        self.max_step = float(max_step)
        self.path_penalty = float(path_penalty)
        self.observation = observation
        self.blood_map = BloodMap(self.model, image_shape) if observation == "image" else None
        self.particle_volume = float(self.model.params.rest_spacing**3)
        """Blood volume one particle stands for [ml] (the rest lattice's cell, as ``scenes.from_observation``)."""
        self.start = self.constraints.project_point(scene.suction.start)
        """Where the nozzle is at t0 unless ``place_nozzle`` says otherwise [cm]."""
        b, n = self.model.num_worlds, self.max_steps
        self.base_emitters = list(self.model.emitters)
        """Each world's bleed as drawn (``start_step`` not shifted)."""
        self.nozzle = np.tile(self.start, (b, 1))
        """Where each world's nozzle is [cm], shape (num_worlds, 3)."""
        self.steps = np.zeros(b, dtype=int)
        """Control steps done in each world's episode."""
        self.blood = np.zeros((b, n + 1), dtype=int)
        """Active particles (blood in the cavity) at t0 and after each control step."""
        self.path = np.zeros((b, n + 1, 3))
        """The nozzle at t0 and during each control step [cm]."""
        self.removed = np.zeros(b, dtype=int)
        """Particles removed by the suction since t0."""
        self.path_length = np.zeros(b)
        """Length of each world's nozzle path since t0 [cm]."""
        self._removed_total = np.zeros(b, dtype=int)
        self.observer = None
        """Called with each step's ``mpc.StepRecord`` of world 0, warm-up included (a recording)."""
        self.ready = np.zeros(b, dtype=bool)
        """Which worlds have been filled (``reset``) since the worlds were made."""
        self._intended = None  # (actions, targets) of envs.PolicyAgent's last act: ``intend``

    @property
    def num_worlds(self) -> int:
        return self.model.num_worlds

    # ------------------------------------------------------------------ reset

    def reset(self, worlds, emitters) -> None:
        """Refill ``worlds`` (indices) with the given bleeds (``EmitterSpec``, one each): warm-up from empty."""
        worlds = [int(w) for w in worlds]
        self._intended = None
        model, loop = self.model, self.loop
        for w, e in zip(worlds, emitters, strict=True):
            self.base_emitters[w] = e
        everyone = sorted(worlds) == list(range(self.num_worlds))
        kept, step_now = None, 0
        if not everyone:
            kept = model.state()
            kept.assign(loop.state)
            step_now = loop.state.step_index()
        # The warm-up runs every world (the kept ones are put back below) with the bleeds as drawn, from step 0.
        model.set_emitters([self.base_emitters[w] if (everyone or w in worlds) else model.emitters[w]
                            for w in range(self.num_worlds)])
        loop.state.assign(model.state())
        loop.run(self.warmup, nozzle=self.start, suction=False, count=False,
                 observer=self.observer if (everyone or 0 in worlds) else None, phase="warmup")
        if not everyone:
            warm = model.state()
            warm.assign(loop.state)
            loop.state.assign(kept)
            copy_worlds(loop.state, warm, worlds, model.particles_per_world)
            shift = step_now - self.warmup
            model.set_emitters([dataclasses.replace(self.base_emitters[w], start_step=self.base_emitters[w].start_step
                                                    + shift) if w in worlds else model.emitters[w]
                                for w in range(self.num_worlds)])
        counts = model.status_counts(loop.state)
        self.ready[worlds] = True
        for w in worlds:
            self.nozzle[w] = self.start
            self.steps[w] = 0
            self.blood[w] = 0
            self.blood[w, 0] = counts[w, 1]
            self.path[w] = 0.0
            self.path[w, 0] = self.start
            self.removed[w] = 0
            self.path_length[w] = 0.0
            self._removed_total[w] = counts[w, 2]

    def place_nozzle(self, points, worlds=None, name: str = "place_nozzle") -> None:
        """Put the nozzle of ``worlds`` (default all) at ``points`` (projected into the tool box) before their first
        control step (a policy's chosen start, Algorithm 3 for the MPC). ``name``: how errors name ``points``."""
        worlds = list(range(self.num_worlds)) if worlds is None else [int(w) for w in worlds]
        started = [w for w in worlds if self.steps[w] > 0]
        if started:
            raise RuntimeError(f"{name}: world {started[0]} has already taken {self.steps[started[0]]} control "
                               "steps; the nozzle is placed only at t0 (after reset)")
        p = self.check_points(points, name, len(worlds))
        p = self.constraints.project_points(np.broadcast_to(p, (len(worlds), 3)))
        self.nozzle[worlds] = p
        self.path[worlds, 0] = p

    def check_points(self, points, name: str = "points", count: int | None = None) -> np.ndarray:
        """Nozzle positions for ``count`` worlds (default all) as a (3,) or (count, 3) float array [cm], or
        ValueError naming ``name`` and what is wrong (checked before a reset's warm-up, so a bad option costs none)."""
        count = self.num_worlds if count is None else int(count)
        shapes = "(3,)" if count == 1 else f"(3,) or ({count}, 3)"
        p = _numbers(points, f"{name}: expected a point [cm] of shape {shapes}")
        if p.shape not in ((3,), (count, 3)):
            raise ValueError(f"{name}: expected a point [cm] of shape {shapes}, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"{name} = {np.asarray(points).tolist()!r}: the point must be finite")
        return p

    # ------------------------------------------------------------------ step

    def check_actions(self, actions, name: str = "action", single: bool = False) -> np.ndarray:
        """The actions as a (num_worlds, 3) float array, or ValueError naming what is wrong. ``single``: the action
        of one world's env, which is (3,) only."""
        b = self.num_worlds
        shape = (3,) if single else (b, 3)
        a = _numbers(actions, f"{name}: expected numbers, a displacement [cm] of shape {shape}")
        if a.shape != shape and not (b == 1 and not single and a.shape == (3,)):
            raise ValueError(f"{name}: expected a displacement [cm] of shape {shape}, got shape {a.shape}")
        a = a.reshape(b, 3)
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0]
            where = f"[{bad[1]}]" if b == 1 else f"[{bad[0]}, {bad[1]}]"
            raise ValueError(f"{name}{where} = {float(a[tuple(bad)])!r}: the displacement must be finite")
        return a

    def intend(self, actions, targets) -> None:
        """``envs.PolicyAgent``'s: the targets [cm], (num_worlds, 3), that its ``actions`` (float32, as the action
        space holds them) stand for. If the next ``step`` is given these actions, its nozzle goes to these targets,
        as ``mpc.Episode`` moves it: a float32 displacement cannot carry a float64 target, and the tool's float32
        step limit then held a path at the limit (end-to-emit) a float32 step behind the episode's, which changed its
        scores. Any other actions (changed by a wrapper, the user's) are stepped as actions are."""
        self._intended = (np.array(actions, dtype=np.float32).reshape(self.num_worlds, 3),
                          np.array(np.broadcast_to(np.asarray(targets, dtype=float), (self.num_worlds, 3))))

    def step(self, actions) -> dict:
        """One control step of every world; returns per-world arrays: ``reward``, ``terminated``, ``truncated`` and
        what the info reports (``blood_particles``, ``removed_particles``, ``remaining``, ``step``, ...)."""
        given = self.check_actions(actions)
        intended, self._intended = self._intended, None
        if intended is not None and np.array_equal(given.astype(np.float32), intended[0]):
            target = intended[1]  # a project's policy, as mpc.Episode moves it (``intend``)
        else:
            a = np.clip(given, -self.max_step, self.max_step)
            target = self.constraints.step_points(self.nozzle, self.nozzle + a)
        move = np.linalg.norm(target - self.nozzle, axis=1)
        self.loop.advance(target)
        counts = self.model.status_counts(self.loop.state)
        blood, removed_total = counts[:, 1].astype(int), counts[:, 2].astype(int)
        removed_now = removed_total - self._removed_total
        self._removed_total = removed_total
        self.removed += removed_now
        self.path_length += move
        self.nozzle = target
        k = np.minimum(self.steps + 1, self.max_steps)
        rows = np.arange(self.num_worlds)
        self.blood[rows, k] = blood
        self.path[rows, k] = target
        self.steps = self.steps + 1
        b0 = self.blood[:, 0]
        remaining = np.where(b0 > 0, blood / np.maximum(b0, 1), 0.0)
        if self.observer is not None:
            self.observer(StepRecord(step=self.warmup + int(self.steps[0]) - 1, phase="control", state=self.loop.state,
                                     nozzle=target[0].copy(), remaining=float(remaining[0])))
        return {
            "reward": removed_now * self.particle_volume - self.path_penalty * move,
            "terminated": (blood == 0) & (counts[:, 0] == 0),
            "truncated": self.steps >= self.max_steps,
            "step": self.steps.copy(),
            "blood_particles": blood,
            "blood_ml": blood * self.particle_volume,
            "removed_particles": self.removed.copy(),
            "remaining": remaining,
            "path_length": self.path_length.copy(),
            "lost_particles": counts[:, 3].astype(int),
        }

    def metrics(self, world: int) -> dict:
        """The paper's metrics of ``world``'s episode so far (``mpc.suction_metrics``: residual, τ50, τ90, τ60, path
        lengths), as ``hemosuction run`` reports them."""
        k = int(self.steps[world])
        curve = remaining_fraction(self.blood[world, : k + 1])
        return suction_metrics(curve, self.path[world, : k + 1]).to_dict()

    # ------------------------------------------------------------------ observation

    def observe(self) -> dict:
        """Every world's observation, batched: ``nozzle`` (B, 3) [cm] and ``image`` (B, H, W, 2) [cm: blood depth,
        surface height], or ``particles`` (B, N, 3) [cm] with ``mask`` (B, N) (1: blood in the cavity)."""
        state = self.loop.state
        out = {"nozzle": self.nozzle.astype(np.float32)}
        if self.blood_map is not None:
            depth = self.blood_map.depth(state)
            out["image"] = np.stack([depth, depth + self.blood_map.heights[None].astype(np.float32)], axis=-1)
        else:
            b, n = self.num_worlds, self.model.particles_per_world
            x = state.particle_x.numpy().reshape(b, n, 3)
            active = state.particle_status.numpy().reshape(b, n) == 1
            x = np.where(active[..., None], x, np.asarray(self.model.domain_min, np.float32))
            out["particles"] = x.astype(np.float32)
            out["mask"] = active.astype(np.int8)
        return out


__all__ = ["OBSERVATIONS", "SuctionWorlds", "StepRecord", "copy_worlds"]
