"""The density constraint of position-based fluids (Macklin & Müller 2013), paper Alg. 1 lines 5–6.

C_i = ρ_i / ρ0 − 1,  λ_i = −C_i / (Σ_k |∇_k C_i|² + ε)                      (PBF eq. 1, 9, 11)
Δx_i = (m / ρ0) Σ_j (λ_i + λ_j + s_corr) ∇W(x_i − x_j, h)                   (paper eq. 1, PBF eq. 14)
s_corr = −k (W(x_i − x_j) / W(Δq))ⁿ                                          (PBF eq. 13)
"""

import warp as wp

from .common import DISCRETE_MODULE, MODULE, STATUS_ACTIVE
from .sph import poly6, spiky_grad_pair

PARTIALS = wp.constant(4)
"""Partial sums a neighbour sum is split into on a GPU: ``accumulate_*`` launched with shape (n, T), T ≤ the sums'
columns (PARTIALS on a GPU, 1 on the CPU: ``pbf.solver.sum_threads``), lets thread (i, t) add neighbours t, t + T, ...
of row i into slot [i, t] alone, so each slot is summed in one order; the next kernel adds slots [0, T) in a fixed
order (further columns, if any, stay 0). Deterministic on any device and for any T; with T = 1 the sums are bit for
bit those of one thread a row."""


# x_i + Δx_i (Alg. 1 line 8) with Δx_i's partial sums [0, T) added in a fixed order (the others are 0: only threads
# t < T write); x_i alone if ``apply_delta`` is 0.
@wp.func(module=MODULE)
def corrected_position(
    particle_x: wp.array(dtype=wp.vec3), delta: wp.array2d(dtype=wp.vec3), apply_delta: int, threads_per_row: int,
    i: int
) -> wp.vec3:
    x = particle_x[i]
    if apply_delta == 0:
        return x
    d = delta[i, 0]
    for t in range(1, threads_per_row):
        d += delta[i, t]
    return x + d


# ρ_i, ∇_i C_i and Σ_{j≠i} |∇_j C_i|² of particle i: its partial sums [0, T) added in a fixed order.
@wp.func(module=MODULE)
def density_totals(
    density: wp.array2d(dtype=float), grad_self: wp.array2d(dtype=wp.vec3), grad_sq: wp.array2d(dtype=float),
    threads_per_row: int, i: int
):
    rho = density[i, 0]
    g = grad_self[i, 0]
    g2 = grad_sq[i, 0]
    for t in range(1, threads_per_row):
        rho += density[i, t]
        g += grad_self[i, t]
        g2 += grad_sq[i, t]
    return rho, g, g2


# computeDensityConstraintMultiplier, part 2 (PBF eq. 11): λ_i = −C_i / (Σ_k |∇_k C_i|² + ε), ε the relaxation,
# from particle i's partial sums added in a fixed order; 0 for a particle that is not active.
@wp.func(module=MODULE)
def compute_lambda(
    rest_density: float,
    relaxation: float,
    particle_status: wp.array(dtype=int),
    density: wp.array2d(dtype=float),
    grad_self: wp.array2d(dtype=wp.vec3),
    grad_sq: wp.array2d(dtype=float),
    threads_per_row: int,
    i: int,
) -> float:
    if particle_status[i] != STATUS_ACTIVE:
        return 0.0
    rho, g, g2 = density_totals(density, grad_self, grad_sq, threads_per_row, i)
    c = rho / rest_density - 1.0
    return -c / (wp.dot(g, g) + g2 + relaxation)


# computeDensityConstraintMultiplier, part 1 (Alg. 1 line 5): ρ_i, ∇_i C_i and Σ_{j≠i} |∇_j C_i|² of every active
# particle, summed over its neighbour row into zeroed partial sums (see PARTIALS). With ``apply_delta`` = 1 the
# positions are those after the previous iteration's correction, x + Δx (Alg. 1 line 8), applied here on the fly
# so that an iteration needs two launches, not four; they are also written to ``particle_x_out`` (by thread 0 of
# each row) for the Δx pass and the next iteration. With ``apply_delta`` = 0 the positions are ``particle_x_in``
# and ``particle_x_out`` is not written.
@wp.func(module=MODULE)
def sum_density_row(
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    self_weight: float,
    threads_per_row: int,
    apply_delta: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    delta_in: wp.array2d(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    particle_x_out: wp.array(dtype=wp.vec3),
    density_out: wp.array2d(dtype=float),
    grad_self_out: wp.array2d(dtype=wp.vec3),
    grad_sq_out: wp.array2d(dtype=float),
    i: int,
    t: int,
):
    xi = corrected_position(particle_x_in, delta_in, apply_delta, threads_per_row, i)
    if apply_delta != 0 and t == 0:
        particle_x_out[i] = xi
    if particle_status_in[i] == STATUS_ACTIVE:
        h = kernel_radius
        scale = particle_mass / rest_density
        # A particle's own term W(0) is optional (the authors' code leaves it out).
        if t == 0:
            wp.atomic_add(density_out, i, 0, self_weight * particle_mass * poly6(0.0, h))
        for k in range(t, neighbor_count_in[i], threads_per_row):
            j = neighbor_list_in[i, k]
            r = xi - corrected_position(particle_x_in, delta_in, apply_delta, threads_per_row, j)
            wp.atomic_add(density_out, i, t, particle_mass * poly6(wp.dot(r, r), h))
            g = spiky_grad_pair(r, h, i, j) * scale
            wp.atomic_add(grad_self_out, i, t, g)
            wp.atomic_add(grad_sq_out, i, t, wp.dot(g, g))


# The replay of ``sum_density_row`` in a generated backward pass: nothing. (By default Warp's backward kernel would run
# the function again before its adjoint, adding the sums into the outputs a second time.)
@wp.func_replay(sum_density_row)
def replay_sum_density_row(
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    self_weight: float,
    threads_per_row: int,
    apply_delta: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    delta_in: wp.array2d(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    particle_x_out: wp.array(dtype=wp.vec3),
    density_out: wp.array2d(dtype=float),
    grad_self_out: wp.array2d(dtype=wp.vec3),
    grad_sq_out: wp.array2d(dtype=float),
    i: int,
    t: int,
):
    pass


# computeDensityConstraintMultiplier, part 1 (``sum_density_row``) with ``threads_per_row`` threads a particle.
@wp.kernel(module=MODULE)
def accumulate_density(
    # Range:
    first: int,
    # Model:
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    self_weight: float,
    threads_per_row: int,
    apply_delta: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    delta_in: wp.array2d(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
    density_out: wp.array2d(dtype=float),
    grad_self_out: wp.array2d(dtype=wp.vec3),
    grad_sq_out: wp.array2d(dtype=float),
):
    row, t = wp.tid()
    i = first + row
    sum_density_row(kernel_radius, particle_mass, rest_density, self_weight, threads_per_row, apply_delta,
                    particle_x_in, delta_in, particle_status_in, neighbor_list_in, neighbor_count_in, particle_x_out,
                    density_out, grad_self_out, grad_sq_out, i, t)


# computeDensityConstraintMultiplier, part 2 (PBF eq. 11) as a pass of its own: λ_i of every particle from its
# partial sums (``compute_lambda``), for ``accumulate_delta`` to read. The solver launches it with one thread a row
# (the CPU), where computing λ_j again for every pair, as split rows do, costs more than a pass over the particles;
# on a GPU the pass would be one more graph node. Its adjoint is part of ``accumulate_density_backward``.
@wp.kernel(module=MODULE)
def compute_lambdas(
    # Range:
    first: int,
    # Model:
    rest_density: float,
    relaxation: float,
    threads_per_row: int,
    # State in:
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array2d(dtype=float),
    grad_self_in: wp.array2d(dtype=wp.vec3),
    grad_sq_in: wp.array2d(dtype=float),
    # Out:
    lambda_out: wp.array(dtype=float),
):
    i = first + wp.tid()
    lambda_out[i] = compute_lambda(rest_density, relaxation, particle_status_in, density_in, grad_self_in, grad_sq_in,
                                   threads_per_row, i)


# (W / W(Δq))ⁿ of s_corr; the usual n = 4 by two squarings instead of a general power.
@wp.func(module=MODULE)
def artificial_pressure_power(q: float, n: float) -> float:
    if n == 4.0:
        q2 = q * q
        return q2 * q2
    return wp.pow(q, n)


# solveDensityConstraint (Alg. 1 line 6, paper eq. 1): the position correction Δx_i, with the artificial pressure
# s_corr against particle clustering, summed into zeroed partial sums (see PARTIALS). With T > 1 threads a row the
# multipliers λ_i, λ_j are computed here from the density sums (``compute_lambda``), so they need no launch of their
# own, and thread 0 of each row writes λ_i to ``lambda_out`` for the backward pass; with T = 1 they are read from
# ``lambda_in`` (``compute_lambdas`` wrote them) and ``lambda_out`` is not written.
@wp.func(module=MODULE)
def sum_delta_row(
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    relaxation: float,
    scorr_k: float,
    scorr_dq: float,
    scorr_n: float,
    threads_per_row: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array2d(dtype=float),
    grad_self_in: wp.array2d(dtype=wp.vec3),
    grad_sq_in: wp.array2d(dtype=float),
    lambda_in: wp.array(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    lambda_out: wp.array(dtype=float),
    delta_out: wp.array2d(dtype=wp.vec3),
    i: int,
    t: int,
):
    T = threads_per_row
    li = float(0.0)
    if T == 1:
        li = lambda_in[i]
    else:
        li = compute_lambda(rest_density, relaxation, particle_status_in, density_in, grad_self_in, grad_sq_in, T, i)
        if t == 0:
            lambda_out[i] = li
    if particle_status_in[i] == STATUS_ACTIVE:
        h = kernel_radius
        xi = particle_x_in[i]
        w_dq = poly6(scorr_dq * scorr_dq, h)
        scale = particle_mass / rest_density
        for k in range(t, neighbor_count_in[i], T):
            j = neighbor_list_in[i, k]
            lj = float(0.0)
            if T == 1:
                lj = lambda_in[j]
            else:
                lj = compute_lambda(rest_density, relaxation, particle_status_in, density_in, grad_self_in, grad_sq_in,
                                    T, j)
            r = xi - particle_x_in[j]
            s_corr = -scorr_k * artificial_pressure_power(poly6(wp.dot(r, r), h) / w_dq, scorr_n)
            wp.atomic_add(delta_out, i, t, (li + lj + s_corr) * scale * spiky_grad_pair(r, h, i, j))


# The replay of ``sum_delta_row`` in a generated backward pass: nothing. (By default Warp's backward kernel would run
# the function again before its adjoint, adding the sums into the outputs a second time.)
@wp.func_replay(sum_delta_row)
def replay_sum_delta_row(
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    relaxation: float,
    scorr_k: float,
    scorr_dq: float,
    scorr_n: float,
    threads_per_row: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array2d(dtype=float),
    grad_self_in: wp.array2d(dtype=wp.vec3),
    grad_sq_in: wp.array2d(dtype=float),
    lambda_in: wp.array(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    lambda_out: wp.array(dtype=float),
    delta_out: wp.array2d(dtype=wp.vec3),
    i: int,
    t: int,
):
    pass


# solveDensityConstraint (``sum_delta_row``) with ``threads_per_row`` threads a particle.
@wp.kernel(module=MODULE)
def accumulate_delta(
    # Range:
    first: int,
    # Model:
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    relaxation: float,
    scorr_k: float,
    scorr_dq: float,
    scorr_n: float,
    threads_per_row: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array2d(dtype=float),
    grad_self_in: wp.array2d(dtype=wp.vec3),
    grad_sq_in: wp.array2d(dtype=float),
    lambda_in: wp.array(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    lambda_out: wp.array(dtype=float),
    delta_out: wp.array2d(dtype=wp.vec3),
):
    row, t = wp.tid()
    i = first + row
    sum_delta_row(kernel_radius, particle_mass, rest_density, relaxation, scorr_k, scorr_dq, scorr_n, threads_per_row,
                  particle_x_in, particle_status_in, density_in, grad_self_in, grad_sq_in, lambda_in, neighbor_list_in,
                  neighbor_count_in, lambda_out, delta_out, i, t)


# Alg. 1 line 8 after the last iteration: x*_i ← x*_i + Δx_i (all its partial sums added in a fixed order), into a fresh
# array (the input is never written). Earlier iterations apply it inside the next ``accumulate_density``.
@wp.kernel(module=MODULE)
def apply_delta(
    # Range:
    first: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    delta_in: wp.array2d(dtype=wp.vec3),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = first + wp.tid()
    particle_x_out[i] = corrected_position(particle_x_in, delta_in, 1, delta_in.shape[1], i)


# ----------------------------------------------------------------------------------------------------------------
# Hand-written adjoints of the two neighbour sums. Warp's generated adjoint of a loop over a neighbour row replays
# the row's forward arithmetic before its reverse pass (half of a paper-size MPC iteration on the CPU); these compute
# each pair's derivative once. Recorded on the tape by ``pbf.SolverPBF`` with ``Tape.record_func``; tests compare
# them with Warp's generated adjoints and the rollout gradient with finite differences.


# dW/d(r²) of poly6: −3 · 315 / (64 π h⁹) (h² − r²)² for r² < h².
@wp.func(module=MODULE)
def poly6_dr2(r2: float, h: float) -> float:
    h2 = h * h
    if r2 >= h2:
        return 0.0
    d = h2 - r2
    h3 = h2 * h
    return -3.0 * 315.0 / (64.0 * wp.pi * h3 * h3 * h3) * d * d


# J v with J = ∂ spiky_grad(r) / ∂r = f I + (f'(|r|) / |r|) r rᵀ, where spiky_grad(r) = f(|r|) r,
# f(d) = k (h − d)² / d, f'(d) = −k (h − d)(h + d) / d², k = −45 / (π h⁶) (J is symmetric).
@wp.func(module=MODULE)
def spiky_grad_jvp(r: wp.vec3, h: float, v: wp.vec3) -> wp.vec3:
    r2 = wp.dot(r, r)
    if r2 >= h * h or r2 < 1.0e-12:
        return wp.vec3(0.0)
    d = wp.sqrt(r2)
    c = h - d
    h3 = h * h * h
    k = -45.0 / (wp.pi * h3 * h3)
    f = k * c * c / d
    fp = -k * c * (h + d) / r2
    return v * f + r * (fp / d * wp.dot(r, v))


# The two factors of the Spiky gradient and its Jacobian at r, computed once for both: spiky_grad(r) = f r and
# J v = f v + e (r · v) r (``spiky_grad_jvp``), with f = k (h − d)² / d, e = f'(d) / d; (0, 0) where those are 0.
# The same arithmetic as ``spiky_grad`` and ``spiky_grad_jvp``, so the same values bit for bit.
@wp.func(module=MODULE)
def spiky_factors(r: wp.vec3, h: float):
    r2 = wp.dot(r, r)
    if r2 >= h * h or r2 < 1.0e-12:
        return 0.0, 0.0
    d = wp.sqrt(r2)
    c = h - d
    h3 = h * h * h
    k = -45.0 / (wp.pi * h3 * h3)
    f = k * c * c / d
    fp = -k * c * (h + d) / r2
    return f, fp / d


# d/dq of ``artificial_pressure_power``.
@wp.func(module=MODULE)
def artificial_pressure_power_derivative(q: float, n: float) -> float:
    if n == 4.0:
        return 4.0 * q * q * q
    return n * wp.pow(q, n - 1.0)


# Adjoint of ``accumulate_density`` and of λ: from the gradient of λ_i (``adj_lambda_in``, complete once
# ``accumulate_delta_backward`` has run) through ρ_i and the gradient sums to the positions the sums were taken at
# (``particle_x_in``: the ``particle_x_out`` of the forward launch if it applied Δx, else its ``particle_x_in``).
# Those positions' own gradient passes on to the previous iteration in its ``accumulate_delta_backward``.
@wp.func(module=DISCRETE_MODULE)
def density_row_adjoint(
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    relaxation: float,
    threads_per_row: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array2d(dtype=float),
    grad_self_in: wp.array2d(dtype=wp.vec3),
    grad_sq_in: wp.array2d(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    adj_lambda_in: wp.array(dtype=float),
    adj_particle_x_out: wp.array(dtype=wp.vec3),
    i: int,
    t: int,
):
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    # λ = −c / S with c = ρ / ρ0 − 1, S = g·g + Σ|∇C|² + ε: the same adjoint for every partial slot of a sum.
    rho, g, g2 = density_totals(density_in, grad_self_in, grad_sq_in, threads_per_row, i)
    c = rho / rest_density - 1.0
    inv_s = 1.0 / (wp.dot(g, g) + g2 + relaxation)
    a_lam = adj_lambda_in[i]
    a_rho = -a_lam * inv_s / rest_density
    a_sq = a_lam * c * inv_s * inv_s
    a_g = g * (2.0 * a_sq)
    h = kernel_radius
    xi = particle_x_in[i]
    scale = particle_mass / rest_density
    adj_xi = wp.vec3(0.0)
    for k in range(t, neighbor_count_in[i], threads_per_row):
        j = neighbor_list_in[i, k]
        r = xi - particle_x_in[j]
        f, e = spiky_factors(r, h)  # spiky_grad(r) = r f, its Jacobian's product with v: v f + r (e r · v)
        gj = r * f * scale  # a pair on one point has spiky_grad_pair's fixed gradient, but f = e = 0: no term here
        adj_g = a_g + gj * (2.0 * a_sq)
        adj_r = r * (2.0 * particle_mass * poly6_dr2(wp.dot(r, r), h) * a_rho) + (
            adj_g * f + r * (e * wp.dot(r, adj_g))) * scale
        adj_xi += adj_r
        wp.atomic_sub(adj_particle_x_out, j, adj_r)
    wp.atomic_add(adj_particle_x_out, i, adj_xi)


# Adjoint of ``accumulate_density`` (``density_row_adjoint``) with ``threads_per_row`` threads a particle.
@wp.kernel(module=DISCRETE_MODULE)
def accumulate_density_backward(
    # Model:
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    relaxation: float,
    threads_per_row: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array2d(dtype=float),
    grad_self_in: wp.array2d(dtype=wp.vec3),
    grad_sq_in: wp.array2d(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    adj_lambda_in: wp.array(dtype=float),
    # Out:
    adj_particle_x_out: wp.array(dtype=wp.vec3),
):
    i, t = wp.tid()
    density_row_adjoint(kernel_radius, particle_mass, rest_density, relaxation, threads_per_row, particle_x_in,
                        particle_status_in, density_in, grad_self_in, grad_sq_in, neighbor_list_in, neighbor_count_in,
                        adj_lambda_in, adj_particle_x_out, i, t)


# Adjoint of ``accumulate_delta`` and of the x + Δx that follows it (applied by the next ``accumulate_density`` or
# by ``apply_delta``): from the gradient of the corrected positions (``adj_particle_x_next_in``, complete by now)
# to the positions before the correction and to λ (``lambda_in``: the values the forward launch wrote).
@wp.func(module=DISCRETE_MODULE)
def delta_row_adjoint(
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    scorr_k: float,
    scorr_dq: float,
    scorr_n: float,
    threads_per_row: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    lambda_in: wp.array(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    adj_particle_x_next_in: wp.array(dtype=wp.vec3),
    adj_particle_x_out: wp.array(dtype=wp.vec3),
    adj_lambda_out: wp.array(dtype=float),
    i: int,
    t: int,
):
    a = adj_particle_x_next_in[i]  # x_next = x + Σ_t Δ[i, t]: the adjoint of x and of every slot Δ[i, t]
    if t == 0:
        wp.atomic_add(adj_particle_x_out, i, a)
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    h = kernel_radius
    xi = particle_x_in[i]
    li = lambda_in[i]
    w_dq = poly6(scorr_dq * scorr_dq, h)
    scale = particle_mass / rest_density
    adj_xi = wp.vec3(0.0)
    adj_li = float(0.0)
    for k in range(t, neighbor_count_in[i], threads_per_row):
        j = neighbor_list_in[i, k]
        r = xi - particle_x_in[j]
        r2 = wp.dot(r, r)
        q = poly6(r2, h) / w_dq
        s_corr = -scorr_k * artificial_pressure_power(q, scorr_n)
        f, e = spiky_factors(r, h)  # as in accumulate_density_backward
        grad = spiky_grad_pair(r, h, i, j)
        # Δ += (λ_i + λ_j + s_corr) · scale · ∇W
        adj_coeff = scale * wp.dot(grad, a)
        v = a * ((li + lambda_in[j] + s_corr) * scale)
        adj_r = v * f + r * (e * wp.dot(r, v))
        ds_dr2 = -scorr_k * artificial_pressure_power_derivative(q, scorr_n) * poly6_dr2(r2, h) / w_dq
        adj_r += r * (2.0 * ds_dr2 * adj_coeff)
        adj_li += adj_coeff
        wp.atomic_add(adj_lambda_out, j, adj_coeff)
        adj_xi += adj_r
        wp.atomic_sub(adj_particle_x_out, j, adj_r)
    wp.atomic_add(adj_particle_x_out, i, adj_xi)
    wp.atomic_add(adj_lambda_out, i, adj_li)


# Adjoint of ``accumulate_delta`` (``delta_row_adjoint``) with ``threads_per_row`` threads a particle.
@wp.kernel(module=DISCRETE_MODULE)
def accumulate_delta_backward(
    # Model:
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    scorr_k: float,
    scorr_dq: float,
    scorr_n: float,
    threads_per_row: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    lambda_in: wp.array(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    adj_particle_x_next_in: wp.array(dtype=wp.vec3),
    # Out:
    adj_particle_x_out: wp.array(dtype=wp.vec3),
    adj_lambda_out: wp.array(dtype=float),
):
    i, t = wp.tid()
    delta_row_adjoint(kernel_radius, particle_mass, rest_density, scorr_k, scorr_dq, scorr_n, threads_per_row,
                      particle_x_in, particle_status_in, lambda_in, neighbor_list_in, neighbor_count_in,
                      adj_particle_x_next_in, adj_particle_x_out, adj_lambda_out, i, t)
