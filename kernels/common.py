"""Constants shared by every kernel file."""

import warp as wp

MODULE = "hemosuction_kernels"
"""Name of the one Warp module that holds every kernel and function of the package."""

STATUS_WAITING = wp.constant(0)
"""Particle slot not emitted yet: not simulated, not counted."""
STATUS_ACTIVE = wp.constant(1)
"""Particle in the cavity: simulated and counted as blood."""
STATUS_REMOVED = wp.constant(2)
"""Particle lifted to y >= y_goal by the suction: frozen, out of the simulation."""
