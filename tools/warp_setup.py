"""Warp start-up for the command line: quiet unless asked, one place that picks the device."""

from __future__ import annotations


def init_warp(device: str | None = None, verbose: bool = False):
    """Initialise Warp (without its banner unless ``verbose``) and return the Warp device for ``device``
    (``cpu``, ``cuda``, ``cuda:0``; ``None``: Warp's default). An unknown device is a usage error that says which
    devices exist."""
    import warp as wp

    if not verbose:
        wp.config.log_level = wp.LOG_WARNING
    wp.init()
    try:
        return wp.get_device(device)
    except (RuntimeError, ValueError) as exc:
        names = ", ".join(d.alias for d in wp.get_devices())
        raise SystemExit(f"hemosuction: --device {device!r} is not available here ({exc}); devices: {names}")
