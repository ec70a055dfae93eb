"""The ``hemosuction`` command line.

Every subcommand lives in its own module of ``hemosuction.tools`` that exposes ``register(subparsers)``; that
function adds its parser and sets ``func`` (called with the parsed namespace, returning the exit status). Heavy
imports (pxr, rerun, matplotlib) happen inside the handlers, so ``hemosuction bench`` needs Warp alone.

Units everywhere: centimetres, seconds, Y up; steps are simulation steps of dt = 0.01 s unless a flag says otherwise.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Subcommand modules, in the order ``--help`` lists them.
_SUBCOMMANDS = ("run", "scene", "experiment", "robot", "bloodvolume", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hemosuction",
        description=(
            "Clear blood from a surgical cavity by model-predictive control of a suction tool, driven by gradients "
            "of a differentiable position-based fluid simulation (Huang et al., ICRA 2021). "
            "Units: centimetres and seconds, y up; one simulation step is dt = 0.01 s."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMANDS:
        importlib.import_module(f"hemosuction.tools.{name}_cli").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
