"""``SuctionEnv``: one cavity, one nozzle, a Gymnasium environment (``gymnasium.Env``).

    env = SuctionEnv(scene="case1")                 # or a USD path, a scenes.Scene; see envs/__init__ for options
    obs, info = env.reset(seed=0)                   # an empty cavity filled for `warmup` steps, suction off
    obs, reward, terminated, truncated, info = env.step(action)

- **action**: the nozzle's displacement for the next step [cm], shape (3,); clipped to ±``max_step`` per coordinate
  (the paper's 0.05 cm, the ``Box`` space's bounds) and then into the tool box (the MPC's own projection).
- **observation**: ``{"nozzle": (3,) [cm], "image": (H, W, 2) [cm]}`` with the image's channels the blood's depth
  and the surface's height (tissue + blood) seen from above (``pbf.BloodMap``; image right = +x, down = +z), or
  with ``observation="particles"``: ``{"nozzle", "particles": (N, 3) [cm], "mask": (N,)}`` (1 where a slot holds
  blood in the cavity; the other slots sit at the domain's lower corner).
- **reward**: the blood the suction removed this step [ml] (particles × rest spacing³) − ``path_penalty`` × the
  nozzle's move [cm].
- **terminated**: no blood left in the cavity; **truncated**: ``max_steps`` control steps done.
- **info**: ``step``, ``blood_particles``, ``blood_ml``, ``removed_particles``, ``remaining`` (f(t) of the paper),
  ``path_length`` [cm], ``lost_particles``; when the episode ends, ``metrics``: residual, τ50, τ90, τ60 and path
  lengths as ``hemosuction run`` reports them. ``reset``'s info: the scene, its solid hash, the blood at t0 and what
  the randomization drew.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .core import SuctionBase


class SuctionEnv(SuctionBase, gym.Env):
    """The suction task in one cavity (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, scene=None, *, observation: str = "image", image_shape=(32, 32), warmup: int = 200,
                 max_steps: int = 300, max_step: float = 0.05, path_penalty: float = 0.0, sim=None,
                 randomization=None, render_mode: str | None = None, record=None, device=None):
        self._setup(1, scene=scene, observation=observation, image_shape=image_shape, warmup=warmup,
                    max_steps=max_steps, max_step=max_step, path_penalty=path_penalty, sim=sim,
                    randomization=randomization, render_mode=render_mode, record=record, device=device)
        self.observation_space, self.action_space = self.single_observation_space, self.single_action_space
        self._running = self._closed = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode: the cavity (and physics) drawn, the bleed drawn, the warm-up run. ``options``:
        ``{"nozzle": (3,)}`` puts the nozzle there at t0 (projected into the tool box)."""
        if self._closed:
            raise RuntimeError("SuctionEnv.reset: the env is closed")
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"nozzle"})
        if unknown:
            raise ValueError(f"SuctionEnv.reset: unknown option(s) {unknown}; the option is 'nozzle'")
        if "nozzle" in options:
            self.worlds.check_points(options["nozzle"], "SuctionEnv.reset: options['nozzle']")
        drawn = self._draw_model(self.np_random)
        info = self._reset_worlds([0], [self.np_random], drawn)[0]
        if "nozzle" in options:
            self.worlds.place_nozzle(options["nozzle"], name="SuctionEnv.reset: options['nozzle']")
        self._running = True
        return self.observation(), info

    def step(self, action):
        """One control step (module docstring)."""
        if self._closed:
            raise RuntimeError("SuctionEnv.step: the env is closed")
        if not self._running:
            raise RuntimeError("SuctionEnv.step: the episode is over (or never began): call reset() first")
        out = self.worlds.step(self.worlds.check_actions(action, "SuctionEnv.step: action", single=True))
        terminated, truncated = bool(out["terminated"][0]), bool(out["truncated"][0])
        info = {k: (v[0].item() if isinstance(v[0], np.generic) else v[0]) for k, v in out.items()
                if k not in ("reward", "terminated", "truncated")}
        if terminated or truncated:
            info["metrics"] = self.worlds.metrics(0)
            self._running = False
        return self.observation(), float(out["reward"][0]), terminated, truncated, info

    def observation(self) -> dict:
        """The observation now (what ``step`` and ``reset`` return)."""
        return {k: v[0] for k, v in self.worlds.observe().items()}

    def place_nozzle(self, point) -> dict:
        """Put the nozzle at ``point`` [cm] (projected into the tool box) before the episode's first step, e.g. where
        a policy starts (Algorithm 3); returns the observation from there."""
        self.worlds.place_nozzle(point, name="SuctionEnv.place_nozzle: point")
        return self.observation()

    def render(self):
        """An RGB frame of the cavity from above (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        return self._frame(0)

    def close(self):
        """Write the recording, if one was asked for; the env takes no more steps."""
        self._close_recording()
        self._closed, self._running = True, False


__all__ = ["SuctionEnv"]
