"""Checks of the parameter dataclasses' fields: a bad one is named, with the values it takes."""

from __future__ import annotations

import numpy as np


def check_integers(owner: str, params, least: dict[str, int]) -> None:
    """Each field of ``params`` named in ``least`` is an integer (not a bool) at least its value; raises TypeError
    or ValueError naming ``owner.field``."""
    for name, low in least.items():
        value = getattr(params, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{owner}.{name} = {value!r} must be an integer >= {low}")
        if value < low:
            raise ValueError(f"{owner}.{name} = {value!r} must be >= {low}")
