"""Gymnasium environments over the suction simulation (optional extra: ``pip install "hemosuction[gym]"``).

    import gymnasium as gym
    import hemosuction.envs                      # registers hemosuction/Suction-v0

    env = gym.make("hemosuction/Suction-v0", scene="case1")
    envs = gym.make_vec("hemosuction/Suction-v0", num_envs=64)      # SuctionVectorEnv: one model, 64 worlds

``SuctionEnv`` (``envs.suction_env``) is one cavity; ``SuctionVectorEnv`` (``envs.vector_env``) B of them as the
worlds of one model. Both take: ``scene`` (a built-in name, a USD path or a ``scenes.Scene``), ``observation``
("image" or "particles"), ``image_shape`` (rows, columns), ``warmup`` and ``max_steps`` [steps], ``max_step``
(the tool's step limit [cm]), ``path_penalty`` [reward per cm], ``sim`` (``pbf.SimParams``), ``randomization``
(``Randomization``: cavity, fluid, bleed per reset), ``render_mode`` ("rgb_array"), ``record`` (a ``.rrd`` path
written at ``close()``) and ``device`` (a Warp device). ``PolicyAgent`` runs the project's own policies (the paper's
MPC, the baselines) through the same API.
"""

from __future__ import annotations

import gymnasium

from .agents import PolicyAgent
from .randomization import Randomization
from .suction_env import SuctionEnv
from .vector_env import SuctionVectorEnv

ENV_ID = "hemosuction/Suction-v0"
"""The id ``gymnasium.make`` / ``gymnasium.make_vec`` know the environments by once this package is imported."""

if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point="hemosuction.envs.suction_env:SuctionEnv",
                       vector_entry_point="hemosuction.envs.vector_env:SuctionVectorEnv")

__all__ = ["ENV_ID", "PolicyAgent", "Randomization", "SuctionEnv", "SuctionVectorEnv"]
