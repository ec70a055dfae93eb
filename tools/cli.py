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
_SUBCOMMANDS = ("run", "render", "scene", "experiment", "benchmark", "robot", "bloodvolume", "bench")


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


def _single_value_actions(parser: argparse.ArgumentParser, argv: list[str]):
    """The single-value options of the parser (and of the subcommands that ``argv`` names)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                if name in argv:
                    yield from _single_value_actions(sub, argv)
        elif action.option_strings and action.nargs is None and isinstance(action, argparse._StoreAction):
            yield action


def main(argv: list[str] | None = None) -> int:
    """Run ``hemosuction ARGV``; returns the exit status. A Ctrl-C (or SIGTERM) that no command handles itself ends
    the process with 130 and one line, never a traceback; a closed pipe on stdout (``… | head``) ends it quietly; a
    ``SystemExit`` with a message (a usage error found after parsing) prints it and ends with 2."""
    from .interrupts import EXIT_INTERRUPTED, interrupt_on_sigterm

    try:
        with interrupt_on_sigterm():
            return _main(argv)
    except KeyboardInterrupt:
        print("hemosuction: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as exc:
        if not isinstance(exc.code, str):  # argparse's, or a command's own status
            raise
        print(exc.code, file=sys.stderr)  # a usage error found after parsing (e.g. a --device not here)
        return 2
    except BrokenPipeError:
        import os

        # The reader of stdout went away (``| head``): say nothing more, and let Python's final flush not fail.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    # Python 3.11's argparse takes '--flag=--' as an empty list without calling the type: refuse it by name.
    for action in _single_value_actions(parser, argv):
        if isinstance(getattr(args, action.dest, None), list):
            parser.error(f"argument {'/'.join(action.option_strings)}: expected one value")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
