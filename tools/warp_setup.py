"""Warp start-up for the command line: quiet unless asked, one place that picks the device.

On a machine without an NVIDIA driver, Warp's native library prints "Warp CUDA warning: Could not find or load
the NVIDIA CUDA driver" to the process's stderr when it starts. That is news only to someone who asked for a GPU:
``init_warp`` catches what the library prints while it starts and passes everything on except that line; when
``--device`` names a CUDA device that is not there, its one-line error says that no driver could be loaded.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile

DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"
"""The part of Warp's start-up message that a CPU-only machine always prints."""


@contextlib.contextmanager
def _native_stderr(lines: list[str]):
    """Collect what native code writes to file descriptor 2 inside the block into ``lines``."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no usable stderr: nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            lines.extend(capture.read().decode("utf-8", "replace").splitlines())


def init_warp(device: str | None = None, verbose: bool = False):
    """Initialise Warp (without its banner unless ``verbose``) and return the Warp device for ``device``
    (``cpu``, ``cuda``, ``cuda:0``; ``None``: Warp's default). An unknown or missing device is a usage error: a
    ``SystemExit`` whose one-line message says which devices exist (a command may say it in its own words; the
    ``hemosuction`` entry point exits 2 with it); the CUDA-driver warning is dropped (a missing driver is named in that
    line when ``device`` asks for CUDA)."""
    import warp as wp

    if not verbose:
        wp.config.log_level = wp.LOG_WARNING
    wants_cuda = device is not None and str(device).startswith("cuda")
    printed: list[str] = []
    with _native_stderr(printed):  # wp.init() starts the library once; later calls print nothing
        wp.init()
    no_driver = any(DRIVER_WARNING in line for line in printed)
    for line in printed:
        if DRIVER_WARNING not in line:
            print(line, file=sys.stderr)
    names = ", ".join(d.alias for d in wp.get_devices())
    if wants_cuda and not wp.is_cuda_available():
        why = "no NVIDIA CUDA driver could be loaded" if no_driver else "Warp finds no CUDA device"
        raise SystemExit(f"hemosuction: --device {device!r} is not available here ({why}); devices: {names}")
    said: list[str] = []
    try:
        with _native_stderr(said):  # Warp's own error lines for a device it cannot open: the line below says it
            found = wp.get_device(device)
    except (RuntimeError, ValueError) as exc:
        raise SystemExit(f"hemosuction: --device {device!r} is not available here ({exc}); devices: {names}") from None
    for line in said:
        print(line, file=sys.stderr)
    return found
