"""Constants shared by every kernel file."""

import warp as wp

MODULE = "hemosuction_kernels"
"""Name of the Warp module that holds every differentiable kernel and every function of the package."""

DISCRETE_MODULE = "hemosuction_discrete"
"""Name of the Warp module of the discrete, never-differentiated kernels (neighbour lists, contact search, counts):
compiled without backward code, and outside the autograd array-access checks since no tape records them."""
wp.get_module(DISCRETE_MODULE).options.update({"enable_backward": False, "verify_autograd_array_access": False})

STATUS_WAITING = wp.constant(0)
"""Particle slot not emitted yet: not simulated, not counted."""
STATUS_ACTIVE = wp.constant(1)
"""Particle in the cavity: simulated and counted as blood."""
STATUS_REMOVED = wp.constant(2)
"""Particle lifted to y >= y_goal by the suction: frozen, out of the simulation."""
STATUS_LOST = wp.constant(3)
"""Particle whose step came out non-finite: deactivated where it last was, and counted (a numerical failure)."""
STATUS_COUNT = 4
"""Number of particle states."""
