"""Warp start-up for the command line: quiet unless asked, one place that picks the device.

On a machine without an NVIDIA driver, Warp's native library prints "Warp CUDA warning: Could not find or load
the NVIDIA CUDA driver" to the process's stderr when it starts. That is news only to someone who asked for a GPU:
``init_warp`` catches what the library prints while it starts and passes everything on except that line, unless
``--device`` named a CUDA device (then the line explains why that device is missing).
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
    (``cpu``, ``cuda``, ``cuda:0``; ``None``: Warp's default). An unknown device is a usage error that says which
    devices exist. The CUDA-driver warning is dropped unless ``device`` names a CUDA device."""
    import warp as wp

    if not verbose:
        wp.config.log_level = wp.LOG_WARNING
    wants_cuda = device is not None and str(device).startswith("cuda")
    printed: list[str] = []
    with _native_stderr(printed):  # wp.init() starts the library once; later calls print nothing
        wp.init()
    for line in printed:
        if wants_cuda or DRIVER_WARNING not in line:
            print(line, file=sys.stderr)
    try:
        return wp.get_device(device)
    except (RuntimeError, ValueError) as exc:
        names = ", ".join(d.alias for d in wp.get_devices())
        raise SystemExit(f"hemosuction: --device {device!r} is not available here ({exc}); devices: {names}")
