"""Constants shared by every kernel file."""

import warp as wp

MODULE = "hemosuction_kernels"
"""Name of the Warp module that holds every differentiable kernel and every function of the package."""

DISCRETE_MODULE = "hemosuction_discrete"
"""Name of the Warp module of the discrete, never-differentiated kernels (neighbour lists, contact search, counts):
compiled without backward code, and outside the autograd array-access checks since no tape records them."""
wp.get_module(DISCRETE_MODULE).options.update({"enable_backward": False, "verify_autograd_array_access": False})

CPU_FLAGS = "-ffp-contract=off"
"""Added to Warp's CPU compiler flags for the package's modules: no multiply and add fused into one rounding. A CPU
with FMA instructions (most since 2013) and one without then compute the same bits, and so do a build for the host
(Warp's ``-march=native``) and a generic one; with contraction allowed (``-ffp-contract=fast``) case1's residual
after 20 MPC steps moved from 0.756 to 0.766. Warp's own code generation fuses nothing today (its build with these
flags equals its default build bit for bit, tested), so this keeps that true whatever a later compiler does."""


def build_reproducibly(module: str) -> None:
    """Compile ``module``'s CPU code with Warp's flags as they are now (``wp.config.cpu_compiler_flags``; None: the
    host's target) and ``CPU_FLAGS``."""
    base = wp.config.cpu_compiler_flags
    wp.get_module(module).options["cpu_compiler_flags"] = f"{'-march=native' if base is None else base} {CPU_FLAGS}"


build_reproducibly(MODULE)
build_reproducibly(DISCRETE_MODULE)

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
