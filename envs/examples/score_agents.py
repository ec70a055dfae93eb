"""Score agents through the Gymnasium API: a random agent, the paper's MPC and a baseline, on a few cavities.

    python -m hemosuction.envs.examples.score_agents --scenes case1 case2 --seeds 0 1 2

Every agent gets the same episodes (the env reset with the same seeds) and acts only through ``env.step``; the MPC
and the baseline are ``envs.PolicyAgent``s (they choose their start at t0, as in ``hemosuction run``), the random
agent starts where the scene puts the nozzle and moves uniformly within the step limit. Prints a Markdown table of
the paper's metrics (residual, τ50, τ90) and the return (blood removed [ml]) per cavity and agent, means over the
seeds. Add your own agent: a policy plug-in ``module:Class`` (as ``hemosuction run --policy`` takes it) in
``--agents``, or, in a script of your own, anything with ``begin(obs) -> obs`` and ``act(obs) -> action`` scored by
``episode(env, agent, seed)``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from hemosuction.envs import PolicyAgent, SuctionEnv
from hemosuction.envs.core import load_scene
from hemosuction.mpc import POLICY_NAMES, PolicyError
from hemosuction.mpc.episode import check_policy
from hemosuction.scenes import SceneError
from hemosuction.tools.cli_types import with_nearest
from hemosuction.tools.warp_setup import init_warp


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module docstring as written, and every flag's default."""


class RandomAgent:
    """Uniform displacements within the action space, from its own seeded generator."""

    def __init__(self, env, seed: int = 0):
        self.space = env.action_space
        self.space.seed(seed)

    def begin(self, observation):
        return observation

    def act(self, observation):
        return self.space.sample()


def episode(env, agent, seed: int) -> dict:
    """One episode of ``agent`` in ``env`` from ``reset(seed)``: the metrics at its end and the return."""
    obs, _ = env.reset(seed=seed)
    obs = agent.begin(obs)
    total = 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(agent.act(obs))
        total += reward
        if terminated or truncated:
            return {**info["metrics"], "return_ml": total}


def _mean(values) -> str:
    """The mean of a τ over the seeds, or – when a seed never reached it (``mpc.average_metrics``' rule)."""
    return "–" if any(v is None for v in values) else f"{np.mean(values):.1f}"


def _count(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value
    return parse


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hemosuction.envs.examples.score_agents", description=__doc__,
                                formatter_class=_Help)
    p.add_argument("--scenes", nargs="+", default=["case1", "case2"], help="built-in names or USD paths")
    p.add_argument("--seeds", type=_count(0), nargs="+", default=[0], help="env reset seeds, one episode each")
    p.add_argument("--agents", nargs="+", default=["random", "mpc", "fixed-middle"],
                   help="random, or a policy: " + ", ".join(POLICY_NAMES) + ", or a plug-in module:Class")
    p.add_argument("--warmup", type=_count(0), default=200, help="steps the cavity fills before control")
    p.add_argument("--steps", type=_count(1), default=300, help="control steps per episode")
    p.add_argument("--iterations", type=_count(1), default=5, help="MPC iterations per step (paper 21)")
    p.add_argument("--horizon", type=_count(1), default=10, help="MPC horizon")
    p.add_argument("--start-samples", type=_count(0), default=4, help="Algorithm 3 candidates (paper 10)")
    p.add_argument("--lookahead", type=_count(1), default=20, help="Algorithm 3 look-ahead steps (paper 100)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's)")
    args = p.parse_args(argv)
    try:  # Warp without its banner, and an unknown device refused before anything is built
        init_warp(args.device)
    except SystemExit as exc:
        p.error(str(exc).removeprefix("hemosuction: "))
    unknown = [a for a in args.agents if a != "random" and a not in POLICY_NAMES and ":" not in a]
    if unknown:
        p.error(f"argument --agents: unknown {with_nearest(unknown, ['random', *POLICY_NAMES])}; choose from random, "
                f"{', '.join(POLICY_NAMES)}, "
                "or a plug-in module:Class")
    for name in (a for a in args.agents if ":" in a):
        try:
            check_policy(name, "--agents")  # imported and checked before any episode
        except ValueError as exc:
            p.error(f"argument {exc}")
    try:
        scenes = [load_scene(s) for s in args.scenes]
    except SceneError as exc:
        p.error(f"argument --scenes: {exc}")
    try:
        score(scenes, args)
    except KeyboardInterrupt:
        print("score_agents: interrupted; the rows above are complete", file=sys.stderr)
        return 130
    except PolicyError as exc:  # a plug-in that broke its contract or raised: its own frames, then its message
        frames, _, message = exc.report().rpartition("\n")
        if frames:
            print(frames, file=sys.stderr)
        print(f"score_agents: {message}; the rows above are complete", file=sys.stderr)
        return 2
    return 0


def score(scenes, args) -> None:
    """Print the table's rows, one per scene and agent, as they are done."""
    print("| scene | agent | residual % | τ50 | τ90 | return (ml) |")
    print("|---|---|---:|---:|---:|---:|")
    from hemosuction.tools.experiment import applicable_policies

    for scene in scenes:
        _, why = applicable_policies(scene, [a for a in args.agents if a != "random"])
        env = SuctionEnv(scene, warmup=args.warmup, max_steps=args.steps, device=args.device)
        for name in args.agents:
            if name in why:  # a baseline that needs a landmark the scene lacks: its row says why
                print(f"| {env.worlds.scene.name} | {name} | n/a: {why[name]} | | | |", flush=True)
                continue
            agent = RandomAgent(env) if name == "random" else PolicyAgent(
                name, env, horizon=args.horizon, iterations=args.iterations, start_samples=args.start_samples,
                lookahead=args.lookahead)
            runs = [episode(env, agent, seed) for seed in args.seeds]
            print(f"| {env.worlds.scene.name} | {name} | {100 * np.mean([r['residual'] for r in runs]):.1f} | "
                  f"{_mean([r['tau50'] for r in runs])} | {_mean([r['tau90'] for r in runs])} | "
                  f"{np.mean([r['return_ml'] for r in runs]):.1f} |", flush=True)
        env.close()


if __name__ == "__main__":
    sys.exit(main())
