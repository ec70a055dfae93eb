"""Ctrl-C and SIGTERM for the command line: stop a long loop at a clean point instead of losing what it did.

``GracefulStop`` (``hemosuction run``): the first SIGINT or SIGTERM only asks the running loop to stop after its
current simulation step (the loop polls the object: ``stop()`` is True from then on), so the command can still
close its recording and write its summary; a second one aborts at once (``KeyboardInterrupt``).

``interrupt_on_sigterm`` (``tools.cli.main``, around every command): SIGTERM raised as ``KeyboardInterrupt`` like
Ctrl-C, so that a killed command takes the same way out (journals kept, temporaries removed; exit 143, where
Ctrl-C's is 130: ``exit_status``).

Handlers are installed only in the main thread (Python's rule), and the previous ones come back on exit.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

EXIT_INTERRUPTED = 130
"""Exit status of an interrupted command (128 + SIGINT, as shells report it); ``exit_status`` makes it 143 (128 +
SIGTERM) for a command that SIGTERM stopped."""
EXIT_TERMINATED = 143
"""Exit status of a command that SIGTERM stopped (a cluster's scheduler at a job's time limit, ``kill``)."""

_received: list[str] = []  # the signals that reached this process's handlers since ``forget_signals``


def forget_signals() -> None:
    """Start a command afresh: no signal received yet (``tools.cli.main``, which tests call many times)."""
    _received.clear()


def exit_status(status: int) -> int:
    """A command's exit status as the process reports it: an interruption by SIGTERM first (no Ctrl-C before it) is
    143, as shells report a process that SIGTERM ended, not 130 (Ctrl-C); any other status as it is."""
    if status == EXIT_INTERRUPTED and _received[:1] == ["SIGTERM"]:
        return EXIT_TERMINATED
    return status


class GracefulStop:
    """``with GracefulStop("hemosuction run") as stop:`` … ``if stop(): break``; ``stop.signal`` names the signal."""

    def __init__(self, prog: str):
        self.prog = prog
        self.signal: str | None = None
        """Name of the first signal received (``SIGINT``, ``SIGTERM``), or None."""
        self._previous: dict = {}

    def __call__(self) -> bool:
        return self.signal is not None

    def _handle(self, signum, frame) -> None:
        _received.append(signal.Signals(signum).name)
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name
        print(f"\n{self.prog}: {self.signal}: stopping after the current step and keeping what was done "
              "(a second Ctrl-C or SIGTERM aborts at once) …", file=sys.stderr, flush=True)

    def __enter__(self) -> "GracefulStop":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


@contextlib.contextmanager
def interrupt_on_sigterm():
    """SIGTERM raises ``KeyboardInterrupt`` (like Ctrl-C) inside the block."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(signum, frame):
        _received.append("SIGTERM")
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handle)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


__all__ = ["EXIT_INTERRUPTED", "EXIT_TERMINATED", "GracefulStop", "exit_status", "forget_signals",
           "interrupt_on_sigterm"]
