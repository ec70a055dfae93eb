"""What the single and the vector environment share: their settings, spaces, the draw of an episode, rendering and
the recording. The classes themselves are ``envs.suction_env.SuctionEnv`` and ``envs.vector_env.SuctionVectorEnv``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import warp as wp
from gymnasium import spaces

from hemosuction.pbf import BloodMap, SimParams

from .randomization import Randomization
from .recording import EnvRecording
from .render import render_shape, render_top_view
from .worlds import OBSERVATIONS, SuctionWorlds


def _check_device(device) -> None:
    """``ValueError`` naming ``device=`` and the devices there are, for a Warp device that is not here."""
    names = ", ".join(d.alias for d in wp.get_devices())
    if str(device).startswith("cuda") and not wp.is_cuda_available():  # say why, as the commands do
        raise ValueError(f"device={device!r}: not a Warp device here (Warp finds no CUDA device: no NVIDIA driver, "
                         f"or no GPU); devices: {names}")
    try:
        wp.get_device(device)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise ValueError(f"device={device!r}: not a Warp device here ({exc}); devices: {names}") from None


def _count(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    return int(value)


def load_scene(scene):
    """A ``scenes.Scene`` from a built-in name, a USD path or a Scene (errors name the file and prim)."""
    from hemosuction.scenes import Scene, resolve

    if isinstance(scene, Scene):
        return scene
    return resolve(scene)


MAX_ACTION_STEP = 1.0
"""Largest ``max_step`` [cm a step] an environment takes: 1 m/s at dt = 0.01 s, 20× the paper's tool; more is a
mistake (``max_steps``, the episode's length, meant)."""


class SuctionBase:
    """Settings, spaces, episode draws, rendering and recording of the suction envs over ``num_worlds`` worlds."""

    render_modes = ("rgb_array",)

    def _setup(self, num_worlds: int, *, scene=None, observation: str = "image", image_shape=(32, 32),
               warmup: int = 200, max_steps: int = 300, max_step: float = 0.05, path_penalty: float = 0.0,
               sim: SimParams | None = None, randomization: Randomization | None = None,
               render_mode: str | None = None, record=None, device=None) -> None:
        self.num_worlds = _count("num_envs", num_worlds, 1)
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation={observation!r}: choose one of {', '.join(OBSERVATIONS)}")
        if render_mode is not None and render_mode not in self.render_modes:
            raise ValueError(f"render_mode={render_mode!r}: choose one of {', '.join(self.render_modes)} or None")
        try:
            shape = tuple(image_shape)
        except TypeError:
            shape = ()
        if len(shape) != 2:
            raise ValueError(f"image_shape: expected (rows, columns), each an integer >= 4, got {image_shape!r}")
        shape = tuple(_count("image_shape", n, 4) for n in shape)
        for name, value in (("max_step", max_step), ("path_penalty", path_penalty)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= (0 if name == "path_penalty"
                                                                                           else 1e-9)):
                raise ValueError(f"{name}: expected a finite number {'>= 0' if name == 'path_penalty' else '> 0'} "
                                 f"[{'ml of reward per cm of path' if name == 'path_penalty' else 'cm'}], "
                                 f"got {value!r}")
        if max_step > MAX_ACTION_STEP:
            raise ValueError(f"max_step: {max_step!r} cm a step is over {MAX_ACTION_STEP:g} cm ({MAX_ACTION_STEP:g} m/s "
                             "at dt = 0.01 s); it is the clip of an action [cm a coordinate] (the paper's tool: "
                             "0.05); the episode's length in control steps is max_steps")
        if sim is not None and not isinstance(sim, SimParams):  # a dict of fields failed later, deep in the build
            raise ValueError(f"sim: expected a pbf.SimParams (e.g. SimParams(wall_pushes=4)), got "
                             f"{type(sim).__name__}")
        if randomization is not None and not isinstance(randomization, Randomization):
            raise ValueError(f"randomization: expected an envs.Randomization, got {type(randomization).__name__}")
        self.randomization = randomization or Randomization()
        if self.randomization.varies_model and observation == "particles" and (
                self.randomization.scenes or self.randomization.cavity_kinds):
            raise ValueError("observation='particles' has one slot per particle of one cavity; with the cavity drawn "
                             "per episode (randomization.scenes / cavity_kinds) use observation='image'")
        varies_cavity = bool(self.randomization.scenes or self.randomization.cavity_kinds)
        if varies_cavity and scene is not None:
            raise ValueError(f"scene={scene!r} and a randomization that draws the cavity (scenes / cavity_kinds): "
                             "give one of them")
        scene = "case1" if scene is None else scene
        if record is not None and varies_cavity:
            raise ValueError("record: a recording shows one cavity; it cannot be made while randomization draws the "
                             "cavity per episode (scenes / cavity_kinds)")
        if device is not None:
            _check_device(device)
        self.render_mode = render_mode
        self.options = {"observation": observation, "image_shape": shape, "warmup": _count("warmup", warmup, 0),
                        "max_steps": _count("max_steps", max_steps, 1), "max_step": float(max_step),
                        "path_penalty": float(path_penalty), "device": device}
        self.base_scene = scene if self.randomization.scenes is None else None
        self.base_sim = sim or SimParams()
        first = load_scene(scene) if self.randomization.scenes is None and not self.randomization.cavity_kinds else None
        if first is None:  # the first cavity is drawn (unseeded) only to size the spaces; reset draws again
            source, _, _ = self.randomization.draw_model(np.random.default_rng(0), scene, self.base_sim)
            first = load_scene(source)
        self._scene_key = None
        self.worlds = self._build(first, self.base_sim)
        self.recording = EnvRecording(record, first) if record is not None else None
        self._render_map = None
        self.single_observation_space, self.single_action_space = self._spaces()

    def _build(self, scene, sim: SimParams) -> SuctionWorlds:
        o = self.options
        if (self.randomization.cavity_kinds and sim.walls == "auto" and sim.adhesion == 0.0
                and sim.wall_friction == 0.0 and not wp.get_device(o["device"]).is_cuda):
            # A new cavity every episode: on the CPU its wall grid would take seconds to sample at each reset (and
            # is never met again), so "auto" meets those walls with the mesh query (SimParams.walls); adhesion and
            # wall friction need the grid, and keep it.
            sim = dataclasses.replace(sim, walls="mesh")
        worlds = SuctionWorlds(scene, self.num_worlds, sim=sim, warmup=o["warmup"], max_steps=o["max_steps"],
                               observation=o["observation"], image_shape=o["image_shape"], max_step=o["max_step"],
                               path_penalty=o["path_penalty"], device=o["device"])
        self._render_map = None
        return worlds

    def _spaces(self) -> tuple[spaces.Space, spaces.Space]:
        w = self.worlds
        m = w.max_step
        action = spaces.Box(-m, m, shape=(3,), dtype=np.float32)
        fixed = not (self.randomization.scenes or self.randomization.cavity_kinds)
        lo, hi = (w.constraints.lower, w.constraints.upper) if fixed else (np.full(3, -np.inf), np.full(3, np.inf))
        obs = {"nozzle": spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)}
        if w.observation == "image":
            rows, cols = w.blood_map.shape
            # Bounds that hold whatever the fluid does: every particle's volume in one pixel, on the highest tissue.
            deepest = w.model.particles_per_world * w.blood_map.particle_volume / w.blood_map.pixel_area
            low = np.zeros((rows, cols, 2), np.float32)
            high = np.full((rows, cols, 2), deepest, np.float32)
            low[..., 1] = float(w.model.domain_min[1]) if fixed else -np.inf
            high[..., 1] = float(w.blood_map.heights.max()) + deepest if fixed else np.inf
            obs["image"] = spaces.Box(low, high, dtype=np.float32)
        else:
            n = w.model.particles_per_world
            dlo, dhi = (np.asarray(w.model.domain_min, np.float32), np.asarray(w.model.domain_max, np.float32))
            obs["particles"] = spaces.Box(np.broadcast_to(dlo, (n, 3)).copy(), np.broadcast_to(dhi, (n, 3)).copy(),
                                          dtype=np.float32)
            obs["mask"] = spaces.MultiBinary(n)
        return spaces.Dict(obs), action

    # ------------------------------------------------------------------ episodes

    def _draw_model(self, rng: np.random.Generator, build: bool = True):
        """Draw the episode's cavity and physics from ``rng``; rebuild the worlds when they change. Returns what was
        drawn."""
        r = self.randomization
        if not r.varies_model:
            return {}
        source, sim, drawn = r.draw_model(rng, self.base_scene, self.base_sim, generate=build)
        if not build:  # the same draws as a built one (the world's stream stays SuctionEnv's), nothing made
            return drawn
        key = (id(source) if r.cavity_kinds else (drawn.get("scene_index"), str(source)), sim)
        if key != self._scene_key:
            self.worlds = self._build(load_scene(source), sim)
            self._scene_key = key
        return drawn

    def _reset_worlds(self, worlds, rngs, drawn_model: dict | list) -> list[dict]:
        """Draw each given world's bleed from its generator and refill those worlds; the reset info per world."""
        w = self.worlds
        emitters, infos = [], []
        for k, (world, rng) in enumerate(zip(worlds, rngs, strict=True)):
            emitter, drawn = self.randomization.draw_bleed(rng, w.scene, distance=w.model.wall_distance)
            emitters.append(emitter)
            model_draw = drawn_model[k] if isinstance(drawn_model, list) else drawn_model
            infos.append({**model_draw, **drawn})
        if self.recording is not None and 0 in worlds:
            self.recording.begin_episode(w.model)
            w.observer = self.recording
        w.reset(worlds, emitters)
        return [{"scene": w.scene.name, "solid_hash": w.scene.solid_hash,
                 "blood_particles": int(w.blood[world, 0]), "blood_ml": float(w.blood[world, 0] * w.particle_volume),
                 "randomization": info} for world, info in zip(worlds, infos)]

    # ------------------------------------------------------------------ rendering, closing

    def _frame(self, world: int) -> np.ndarray:
        w = self.worlds
        if self._render_map is None:
            self._render_map = BloodMap(w.model, render_shape(w.scene))
        m = self._render_map
        depth = m.depth(w.loop.state)[world]
        corners = m.pixel_of(np.array([w.constraints.lower, w.constraints.upper]))
        return render_top_view(depth, m.heights, m.pixel_size, floor=float(w.model.domain_min[1]),
                               nozzle_pixel=m.pixel_of(w.nozzle[world]), tool_box_pixels=corners)

    def _close_recording(self) -> None:
        if self.recording is not None:
            self.recording.close()
            self.recording = None


__all__ = ["SuctionBase", "load_scene"]
