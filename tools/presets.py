"""Named settings of ``hemosuction run``.

``paper`` is the paper's experiment (§IV-A, DESIGN §3b, §5): 200 warm-up steps, 300 controlled steps, horizon 10,
up to 21 gradient iterations per control step, Algorithm 3 with 10 candidates × 100 look-ahead steps.

``quick`` keeps the paper's episode, physics and controller (200 + 300 steps, horizon 10, 21 iterations) and
only shortens the start-point search (Algorithm 3) from 10 candidates to 4, which is where most of the time goes.
Measured on the project's 2-core CPU (case1, seeds 0, 1, 2; Warp's kernels already compiled):

    paper   ~200 s   residual 3.5 / 2.0 / 4.5 %   tau50 40 / 37 / 34   tau90 199 / 166 / 154
    quick   ~95 s    residual 3.5 / 4.5 / 6.0 %   tau50 40 / 37 / 36   tau90 168 / 187 / 166

Lighter optimisers cost quality more than they save time: 5 iterations with 4 candidates × 30 look-ahead steps
ran in 30–40 s but left 13–17 % of the blood and never reached tau90; the look-ahead needs its 100 steps and the
controller its 21 iterations to find the far channel.

A flag given on the command line always wins over the preset; ``differences`` lists what ends up not the paper's.
"""

from __future__ import annotations

# Settings a preset can set, in the order they are printed; the keys are the argparse destinations.
SETTINGS = ("warmup", "steps", "horizon", "iterations", "start_samples", "lookahead")
EPISODE_SETTINGS = ("warmup", "steps")
"""The settings every policy uses; the others are the MPC's (the baselines ignore them)."""

PAPER = {
    "warmup": 200,
    "steps": 300,
    "horizon": 10,
    "iterations": 21,
    "start_samples": 10,
    "lookahead": 100,
}
"""The paper's settings (also the defaults of every flag)."""

PRESETS = {
    "paper": dict(PAPER),
    "quick": {**PAPER, "start_samples": 4},
}
"""Every preset, complete (each names a value for every setting)."""


def flag(name: str) -> str:
    """The command-line flag of a setting (``start_samples`` → ``--start-samples``)."""
    return "--" + name.replace("_", "-")


def resolve(preset: str, given: dict) -> dict:
    """The settings of ``preset`` with every value in ``given`` that is not ``None`` put over it."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    out = dict(PRESETS[preset])
    out.update({k: v for k, v in given.items() if k in SETTINGS and v is not None})
    return out


def differences(settings: dict, mpc: bool = True) -> dict:
    """``{name: (value, paper value)}`` for each setting that is not the paper's (of the episode only unless
    ``mpc``)."""
    keys = SETTINGS if mpc else EPISODE_SETTINGS
    return {k: (settings[k], PAPER[k]) for k in keys if settings.get(k) != PAPER[k]}


def describe_differences(settings: dict, mpc: bool = True) -> str | None:
    """One line naming each setting that differs from the paper's, or None when none does."""
    diff = differences(settings, mpc)
    if not diff:
        return None
    return "not the paper's settings: " + ", ".join(f"{flag(k)} {v} (paper {p})" for k, (v, p) in diff.items())


__all__ = ["EPISODE_SETTINGS", "PAPER", "PRESETS", "SETTINGS", "describe_differences", "differences", "flag", "resolve"]
