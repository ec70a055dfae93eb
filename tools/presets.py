"""Named settings of ``hemosuction run``.

``paper`` is the paper's experiment (§IV-A, DESIGN §3b, §5): 200 warm-up steps, 300 controlled steps, horizon 10,
up to 21 gradient iterations per control step, Algorithm 3 with 10 candidates × 100 look-ahead steps.

``quick`` keeps the paper's episode (same warm-up, same 300 steps, same horizon, same physics) and spends less on
the optimiser, so that the README's first command finishes in a few minutes on a 2-core CPU, Warp's kernel
compilation included. On that CPU the MPC costs about 0.03 s per gradient iteration per control step, and
Algorithm 3 about 0.025 s per candidate × look-ahead step × iteration; the paper's settings need about 12 minutes
(8 of them in Algorithm 3), ``quick`` about 2 (see the README for a measured run).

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
    "quick": {**PAPER, "iterations": 5, "start_samples": 4, "lookahead": 30},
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
