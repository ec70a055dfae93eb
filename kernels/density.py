"""The density constraint of position-based fluids (Macklin & Müller 2013), paper Alg. 1 lines 5–6.

C_i = ρ_i / ρ0 − 1,  λ_i = −C_i / (Σ_k |∇_k C_i|² + ε)                      (PBF eq. 1, 9, 11)
Δx_i = (m / ρ0) Σ_j (λ_i + λ_j + s_corr) ∇W(x_i − x_j, h)                   (paper eq. 1, PBF eq. 14)
s_corr = −k (W(x_i − x_j) / W(Δq))ⁿ                                          (PBF eq. 13)
"""

import warp as wp

from .common import MODULE, STATUS_ACTIVE
from .sph import poly6, spiky_grad


# computeDensityConstraintMultiplier, part 1 (Alg. 1 line 5): ρ_i, ∇_i C_i and Σ_{j≠i} |∇_j C_i|² of every
# active particle, summed over its neighbour row into zeroed accumulators.
@wp.kernel(module=MODULE)
def accumulate_density(
    # Model:
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    self_weight: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    density_out: wp.array(dtype=float),
    grad_self_out: wp.array(dtype=wp.vec3),
    grad_sq_out: wp.array(dtype=float),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    h = kernel_radius
    xi = particle_x_in[i]
    scale = particle_mass / rest_density
    # A particle's own term W(0) is optional (the authors' code leaves it out).
    wp.atomic_add(density_out, i, self_weight * particle_mass * poly6(0.0, h))
    for k in range(neighbor_count_in[i]):
        j = neighbor_list_in[i, k]
        r = xi - particle_x_in[j]
        wp.atomic_add(density_out, i, particle_mass * poly6(wp.dot(r, r), h))
        g = spiky_grad(r, h) * scale
        wp.atomic_add(grad_self_out, i, g)
        wp.atomic_add(grad_sq_out, i, wp.dot(g, g))


# computeDensityConstraintMultiplier, part 2: λ_i = −C_i / (Σ_k |∇_k C_i|² + ε) with ε the relaxation.
@wp.kernel(module=MODULE)
def compute_lambda(
    # Model:
    rest_density: float,
    relaxation: float,
    # State in:
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array(dtype=float),
    grad_self_in: wp.array(dtype=wp.vec3),
    grad_sq_in: wp.array(dtype=float),
    # Out:
    lambda_out: wp.array(dtype=float),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        lambda_out[i] = 0.0
        return
    c = density_in[i] / rest_density - 1.0
    g = grad_self_in[i]
    lambda_out[i] = -c / (wp.dot(g, g) + grad_sq_in[i] + relaxation)


# (W / W(Δq))ⁿ of s_corr; the usual n = 4 by two squarings instead of a general power.
@wp.func(module=MODULE)
def artificial_pressure_power(q: float, n: float) -> float:
    if n == 4.0:
        q2 = q * q
        return q2 * q2
    return wp.pow(q, n)


# solveDensityConstraint (Alg. 1 line 6, paper eq. 1): the position correction Δx_i, with the artificial
# pressure s_corr against particle clustering, summed into a zeroed accumulator.
@wp.kernel(module=MODULE)
def accumulate_delta(
    # Model:
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    scorr_k: float,
    scorr_dq: float,
    scorr_n: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    lambda_in: wp.array(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    delta_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    h = kernel_radius
    xi = particle_x_in[i]
    li = lambda_in[i]
    w_dq = poly6(scorr_dq * scorr_dq, h)
    scale = particle_mass / rest_density
    for k in range(neighbor_count_in[i]):
        j = neighbor_list_in[i, k]
        r = xi - particle_x_in[j]
        s_corr = -scorr_k * artificial_pressure_power(poly6(wp.dot(r, r), h) / w_dq, scorr_n)
        wp.atomic_add(delta_out, i, (li + lambda_in[j] + s_corr) * scale * spiky_grad(r, h))


# Alg. 1 line 8, the density part: x*_i ← x*_i + Δx_i, into a fresh array (the input is never written).
@wp.kernel(module=MODULE)
def apply_delta(
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    delta_in: wp.array(dtype=wp.vec3),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    particle_x_out[i] = particle_x_in[i] + delta_in[i]
