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


# ``spiky_grad`` of the pair (i, j), r = x_i − x_j, where two particles may sit on the same point. The walls put them
# there: the pushes out of a corner of three faces send every particle inside the corner's cube to the one point a
# radius off all three (a projection onto a corner is a point), and the domain box's clamp does the same at its
# corners. There r / |r| has no direction, ``spiky_grad`` is 0, and the pair would never part: a stack of 9 such
# particles counts as one point of 9× the mass, its λ grows without bound, and its neighbours were thrown 2.5 cm in
# one iteration (a 6 cm basin whose pool reached 250 cm/s and ended a third inside the tissue). The limit of ∇W as
# |r| → 0 along a direction u is −45 / (π h⁶) h² u; here u is a fixed direction drawn from |i − j| (the same for
# every world of a batch, whose particles differ by an offset) with the sign of j − i, so that the pair's gradients
# are opposite and its constraint pushes the two apart (a pool pressing both back into a corner can keep a pair
# there at rest, but stacks no longer grow). A constant of the adjoint: its Jacobian is taken as 0.
@wp.func(module=MODULE)
def spiky_grad_pair(r: wp.vec3, h: float, i: int, j: int) -> wp.vec3:
    if wp.dot(r, r) >= 1.0e-12 or i == j:
        return spiky_grad(r, h)
    u = wp.sample_unit_sphere_surface(wp.rand_init(wp.abs(j - i)))
    if j < i:
        u = -u
    h3 = h * h * h
    return u * (-45.0 / (wp.pi * h3 * h3) * h * h)
