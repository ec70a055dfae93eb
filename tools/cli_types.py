"""argparse value types shared by every subcommand: bounded integers, finite numbers and non-empty paths; and the
nearest name for a misspelt choice.

A bad value is an ``argparse.ArgumentTypeError``, which argparse reports as a usage error that names the flag
(exit 2, no traceback). Upper bounds keep an absurd value (``--steps 1e12``) from turning into a run that never
ends: each bound is far above any sensible setting and says so in the message.
"""

from __future__ import annotations

import argparse
import math

MAX_STEPS = 10_000_000
"""Most simulation steps a flag accepts (28 hours of simulated time at dt = 0.01 s)."""
MAX_COUNT = 100_000
"""Most iterations, samples, runs, workers, particles per world… a flag accepts."""


def integer(minimum: int, maximum: int = MAX_COUNT):
    """An argparse type: an integer in [minimum, maximum]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        if value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {value}")
        return value

    parse.__name__ = f"integer in [{minimum}, {maximum}]"
    return parse


def number(minimum: float = -math.inf, maximum: float = math.inf, *, strict_minimum: bool = False):
    """An argparse type: a finite float in [minimum, maximum] (or (minimum, maximum] when ``strict_minimum``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if value < minimum or (strict_minimum and value == minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict_minimum else '>='} {minimum:g}, got {value:g}")
        if value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum:g}, got {value:g}")
        return value

    parse.__name__ = "finite number"
    return parse


def path(text: str):
    """An argparse type: a path, not an empty string (``Path("")`` is the current folder, so ``--out "$DIR"`` with
    ``DIR`` unset wrote there without a word)."""
    from pathlib import Path

    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path names no file or folder (an unset shell variable?)")
    return Path(text)


def with_nearest(unknown: list[str], choices) -> str:
    """The unknown names, each with the nearest of ``choices`` where one is near (a typo, or another case)."""
    import difflib

    def one(name: str) -> str:
        near = [name.lower()] if name.lower() in choices else difflib.get_close_matches(name, list(choices), 1)
        return f"{name} (did you mean {near[0]}?)" if near else name

    return ", ".join(one(n) for n in unknown)
