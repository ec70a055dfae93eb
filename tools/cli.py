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


def _command_words(argv: list[str], parser: argparse.ArgumentParser | None = None):
    """The command and subcommand names that ``argv`` starts with (``["bench", "mpc"]``), and the parser of the
    last of them (``parser``'s own when there is none)."""
    parser, words = parser or build_parser(), []
    for word in argv:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or word not in subs[0].choices:
            break
        words.append(word)
        parser = subs[0].choices[word]
    return words, parser


def main(argv: list[str] | None = None) -> int:
    """Run ``hemosuction ARGV``; returns the exit status. A Ctrl-C (or SIGTERM) that no command handles itself ends
    the process with 130 (143 for SIGTERM) and one line, never a traceback; a closed pipe on stdout (``… | head``) silences the rest of
    its output and the command goes on to write its files; a ``SystemExit`` with a message (a usage error found after
    parsing) prints it, named after the command, and ends with 2."""
    from .interrupts import EXIT_INTERRUPTED, exit_status, forget_signals, interrupt_on_sigterm

    stdout = sys.stdout
    sys.stdout = _ClosedPipeGuard(stdout)
    forget_signals()
    try:
        with interrupt_on_sigterm():
            status = exit_status(_main(argv))
        if argv is None:  # the console script: the process ends next
            _ignore_late_interrupts()
        return status
    except KeyboardInterrupt:
        print("hemosuction: interrupted", file=sys.stderr)
        return exit_status(EXIT_INTERRUPTED)
    except SystemExit as exc:
        if not isinstance(exc.code, str):  # argparse's, or a command's own status
            raise
        # A usage error found after parsing (e.g. a --device not here), named after the command that met it.
        text = exc.code
        if text.startswith("hemosuction: "):
            words, _ = _command_words(sys.argv[1:] if argv is None else list(argv))
            text = f"hemosuction {' '.join(words)}: " + text[len("hemosuction: "):] if words else text
        print(text, file=sys.stderr)
        return 2
    except BrokenPipeError:  # what the guard did not see (a write that bypassed sys.stdout)
        _silence(stdout)
        return 1
    finally:
        sys.stdout = stdout


def _ignore_late_interrupts() -> None:
    """A Ctrl-C or SIGTERM after the command has done its work and written its files changes nothing: the process
    ends with the command's status. (Arriving while the interpreter shut down, one ended the process with 130 and
    no word, after a complete run.)"""
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _silence(stream) -> None:
    """Send what is still written to ``stream`` (stdout, whose reader went away) to the null device, so that neither
    the command's later lines nor Python's final flush fail."""
    import os

    os.dup2(os.open(os.devnull, os.O_WRONLY), stream.fileno())


class _ClosedPipeGuard:
    """stdout for a command: when its reader goes away (``… | head``) the command carries on and its later lines go
    nowhere, so what it writes to files (a summary, a table) is still complete."""

    def __init__(self, stream):
        self._stream = stream
        self._closed = False

    def write(self, text: str) -> int:
        if not self._closed:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._close()
        return len(text)

    def flush(self) -> None:
        if not self._closed:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._close()

    def _close(self) -> None:
        self._closed = True
        _silence(self._stream)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # refused by the subcommand's parser, with its usage (argparse's own gave the top level's)
        _command_words(argv, parser)[1].error(f"unrecognized arguments: {' '.join(unknown)}")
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
