"""``SuctionVectorEnv``: B copies of the suction task as the worlds of one model, stepped in the same launches.

``gymnasium.make_vec("hemosuction/Suction-v0", num_envs=B)`` returns it (no Python loop over worlds: one
``solver.step`` advances all B). Spaces, rewards and infos are ``SuctionEnv``'s, batched; world ``i`` of
``reset(seed=s)`` is exactly ``SuctionEnv`` reset with seed ``s + i`` (same draws, same steps, bit for bit on the
CPU) as long as the cavity and the physics are not randomised: those belong to the model, so the B worlds share
them, drawn from world 0's generator whenever every world resets together.

Autoreset is Gymnasium's default, next-step (``metadata["autoreset_mode"]``): the step after a world's episode
ended resets that world (its action is ignored; reward 0, terminated and truncated False, the reset's info). A
world resetting alone has its warm-up run while the others are set aside (``envs.worlds``), which costs one warm-up
of the whole model; worlds that reach ``max_steps`` together reset together.

Infos are Gymnasium's vector form: ``info[key]`` an array over the worlds and ``info["_" + key]`` a mask of the
worlds it is set for (``metrics`` only for the worlds whose episode ended this step; a τ that was not reached is NaN
there, None in ``SuctionEnv``'s info).
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .core import SuctionBase


class SuctionVectorEnv(SuctionBase, VectorEnv):
    """B suction tasks at once (module docstring); the settings are ``SuctionEnv``'s."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, scene=None, *, observation: str = "image", image_shape=(32, 32),
                 warmup: int = 200, max_steps: int = 300, max_step: float = 0.05, path_penalty: float = 0.0, sim=None,
                 randomization=None, render_mode: str | None = None, record=None, device=None):
        self._setup(num_envs, scene=scene, observation=observation, image_shape=image_shape, warmup=warmup,
                    max_steps=max_steps, max_step=max_step, path_penalty=path_penalty, sim=sim,
                    randomization=randomization, render_mode=render_mode, record=record, device=device)
        self.num_envs = self.num_worlds
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator] | None = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Every world anew; world ``i`` seeded with ``seed + i`` (or ``seed[i]`` for a list). ``options``:
        ``{"nozzle": (3,) or (B, 3)}`` puts the nozzles there at t0."""
        if self.closed:
            raise RuntimeError("SuctionVectorEnv.reset: the env is closed")
        options = dict(options or {})
        unknown = sorted(set(options) - {"nozzle"})
        if unknown:
            raise ValueError(f"SuctionVectorEnv.reset: unknown option(s) {unknown}; the option is 'nozzle'")
        if "nozzle" in options:
            self.worlds.check_points(options["nozzle"], "SuctionVectorEnv.reset: options['nozzle']")
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"SuctionVectorEnv.reset: {len(seeds)} seeds for {self.num_envs} worlds")
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        infos = self._reset_all()
        if "nozzle" in options:
            self.worlds.place_nozzle(options["nozzle"], name="SuctionVectorEnv.reset: options['nozzle']")
        return self.observation(), self._batch_infos(infos, np.ones(self.num_envs, bool))

    def _reset_all(self) -> list[dict]:
        drawn = [self._draw_model(rng, build=(i == 0)) for i, rng in enumerate(self._rngs)]
        self._autoreset[:] = False
        return self._reset_worlds(list(range(self.num_envs)), self._rngs, [drawn[0]] * self.num_envs)

    def step(self, actions):
        """One control step of every world, those whose episode ended last step reset instead."""
        if self._rngs is None:
            raise RuntimeError("SuctionVectorEnv.step: call reset() first")
        if self.closed:
            raise RuntimeError("SuctionVectorEnv.step: the env is closed")
        w = self.worlds
        out = w.step(w.check_actions(actions, "SuctionVectorEnv.step: actions"))
        reward = out["reward"].astype(float)
        terminated, truncated = out["terminated"].copy(), out["truncated"].copy()
        ended = terminated | truncated
        info = {}
        for k, v in out.items():
            if k not in ("reward", "terminated", "truncated"):
                info[k], info["_" + k] = v, np.ones(self.num_envs, bool)
        finished = np.flatnonzero(ended & ~self._autoreset)
        for i in finished:  # a τ not reached is None in SuctionEnv's info, NaN in the vector's float arrays
            metrics = {k: (np.nan if v is None else float(v)) for k, v in w.metrics(int(i)).items()}
            info = self._add_info(info, {"metrics": metrics}, int(i))
        resetting = np.flatnonzero(self._autoreset)
        if len(resetting):
            if len(resetting) == self.num_envs:
                reset_infos = self._reset_all()
            else:
                for i in resetting:
                    self._draw_model(self._rngs[i], build=False)  # keeps each world's draws in step with SuctionEnv
                reset_infos = self._reset_worlds([int(i) for i in resetting], [self._rngs[i] for i in resetting], {})
            for i, ri in zip(resetting, reset_infos):
                reward[i], terminated[i], truncated[i] = 0.0, False, False
                info = self._add_info(info, ri, int(i))
        self._autoreset = (terminated | truncated)
        return self.observation(), reward, terminated, truncated, info

    def _batch_infos(self, infos: list[dict], mask: np.ndarray) -> dict:
        out = {}
        for i, single in enumerate(infos):
            if mask[i]:
                out = self._add_info(out, single, i)
        return out

    def observation(self) -> dict:
        """Every world's observation now, batched (what ``step`` and ``reset`` return)."""
        return self.worlds.observe()

    def place_nozzle(self, points) -> dict:
        """Put the nozzles at ``points`` ((3,) or (B, 3) [cm], projected into the tool box) before the first step of
        the worlds' episodes; returns the observation from there."""
        self.worlds.place_nozzle(points, name="SuctionVectorEnv.place_nozzle: points")
        return self.observation()

    def render(self):
        """A tuple of B RGB frames from above (``render_mode="rgb_array"``), else None."""
        if self.render_mode != "rgb_array":
            return None
        return tuple(self._frame(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs):
        """Write the recording (world 0), if one was asked for."""
        self._close_recording()


__all__ = ["SuctionVectorEnv"]
