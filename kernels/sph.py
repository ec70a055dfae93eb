"""SPH smoothing kernels (Müller et al. 2003; Macklin & Müller 2013, PBF eq. 2 and its gradient)."""

import warp as wp

from .common import MODULE


# Poly6 kernel W(r, h) = 315 / (64 π h⁹) (h² − |r|²)³ for |r| < h, used for density and s_corr.
@wp.func(module=MODULE)
def poly6(r2: float, h: float) -> float:
    h2 = h * h
    if r2 >= h2:
        return 0.0
    d = h2 - r2
    h3 = h2 * h
    return 315.0 / (64.0 * wp.pi * h3 * h3 * h3) * d * d * d


# Gradient of the Spiky kernel, ∇W(r, h) = −45 / (π h⁶) (h − |r|)² r / |r| for 0 < |r| < h. The paper (eq. 2)
# prints its magnitude; the sign matters: with it a compressed pair (λ < 0) is pushed apart.
@wp.func(module=MODULE)
def spiky_grad(r: wp.vec3, h: float) -> wp.vec3:
    r2 = wp.dot(r, r)
    if r2 >= h * h or r2 < 1.0e-12:
        return wp.vec3(0.0)
    d = wp.sqrt(r2)
    c = h - d
    h3 = h * h * h
    return r * (-45.0 / (wp.pi * h3 * h3) * c * c / d)
