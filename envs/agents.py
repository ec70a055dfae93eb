"""The project's policies as agents of the Gymnasium environments: the paper's MPC, the baselines and plug-ins.

    env = SuctionEnv("case1")
    agent = PolicyAgent("mpc", env)           # or fixed-emission, fixed-end, fixed-middle, end-to-emit
    obs, info = env.reset(seed=0)
    obs = agent.begin(obs)                    # its start (Algorithm 3 for the MPC): the nozzle placed at t0
    while True:
        obs, reward, terminated, truncated, info = env.step(agent.act(obs))
        if terminated or truncated:
            break

The MPC is model-based: it plans on the env's own simulation (its state and model, ``env.unwrapped.worlds``), as
``hemosuction run`` does, so an episode through the env is ``mpc.Episode``'s episode step for step. The action is
the policy's target less the nozzle's position; the agent also tells the env the target itself (``intend``), which a
float32 action cannot hold exactly, so the nozzle goes where ``hemosuction run`` puts it, to the bit. On a
``SuctionVectorEnv`` one agent acts for every world (the MPC batched over them, world w's Algorithm 3 seeded
``seed + w``); after an autoreset, call ``begin`` again for a fresh start (the MPC's plan is per episode).
"""

from __future__ import annotations

import numpy as np

from hemosuction.mpc import MPCParams, make_policies
from hemosuction.mpc.episode import check_policy


class PolicyAgent:
    """Policy ``name`` (``mpc.POLICY_NAMES``, or a plug-in ``module:Class`` as ``hemosuction run --policy`` takes)
    acting through ``env`` (a ``SuctionEnv`` or ``SuctionVectorEnv``,
    wrapped or not). MPC settings as ``hemosuction run``'s (the paper's by default); ``variant``: which one of a
    baseline with several (e.g. ``fixed-end`` on a cavity with two flow ends)."""

    def __init__(self, name: str, env, *, horizon: int = 10, iterations: int = 21, start_samples: int = 10,
                 lookahead: int = 100, seed: int = 0, variant: int = 0):
        check_policy(name, flag="PolicyAgent")  # one of POLICY_NAMES or a plug-in module:Class, checked now
        self.name = name
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        if not hasattr(self.env, "worlds") or not hasattr(self.env, "place_nozzle"):
            raise ValueError(f"PolicyAgent: {type(self.env).__name__} is not a hemosuction suction env (SuctionEnv or "
                             "SuctionVectorEnv)")
        settings = {"horizon": horizon, "iterations": iterations, "start_samples": start_samples,
                    "lookahead": lookahead, "seed": seed, "variant": variant}
        least = {"horizon": 1, "iterations": 1, "start_samples": 0, "lookahead": 1, "seed": 0, "variant": 0}
        for key, value in settings.items():
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least[key]:
                raise ValueError(f"PolicyAgent: {key} must be an integer >= {least[key]}, got {value!r}")
        self.settings = {k: int(v) for k, v in settings.items()}
        self.policy = None
        self._worlds = None
        self._step = 0

    def _policy(self):
        worlds = self.env.worlds
        if self.policy is None or self._worlds is not worlds:  # a new cavity or physics: a new model
            s = self.settings
            mpc = MPCParams(horizon=s["horizon"], iterations=s["iterations"], max_step=worlds.max_step)
            variants = make_policies(self.name, worlds.scene, worlds.model, mpc=mpc, start_samples=s["start_samples"],
                                     lookahead=s["lookahead"], seeds=[s["seed"] + w for w in range(worlds.num_worlds)],
                                     constraints=worlds.constraints, solver=worlds.loop.solver,
                                     episode_steps=worlds.max_steps)
            if not 0 <= s["variant"] < len(variants):
                raise ValueError(f"PolicyAgent: variant {s['variant']} of {self.name!r}, which has {len(variants)} "
                                 f"on scene {worlds.scene.name!r}")
            self.policy, self._worlds = variants[s["variant"]], worlds
        return self.policy

    def begin(self, observation=None):
        """At t0 (after ``env.reset``): the policy chooses its start and the nozzle is put there; returns the
        observation from there."""
        worlds = self.env.worlds
        if not worlds.ready.all():
            raise RuntimeError("PolicyAgent.begin: the env has no episode yet: call env.reset() first")
        policy = self._policy()
        start = policy.reset(worlds.scene, worlds.loop.state)
        self._step = 0
        return self.env.place_nozzle(start)

    def act(self, observation=None) -> np.ndarray:
        """The action for this step: the policy's target less where the nozzle is [cm], (3,) or (B, 3)."""
        if self.policy is None:
            raise RuntimeError("PolicyAgent.act: call begin() after the env's reset() first")
        worlds = self.env.worlds
        target, _ = self.policy.act(worlds.loop.state, worlds.nozzle.copy(), self._step)
        self._step += 1
        action = np.broadcast_to(np.asarray(target, float), worlds.nozzle.shape) - worlds.nozzle
        # Within the action space even where float rounding puts a step at the limit a hair beyond it.
        action = np.clip(action.astype(np.float32), -np.float32(worlds.max_step), np.float32(worlds.max_step))
        worlds.intend(action, target)  # the step then goes to the target itself, as mpc.Episode's does
        return action if hasattr(self.env, "num_envs") else action[0]


__all__ = ["PolicyAgent"]
