"""Surface tension and adhesion (Akinci, Akinci and Teschner 2013, "Versatile surface tension and adhesion for SPH
fluids", ACM Trans. Graph. 32(6)): options of the fluid (``SimParams.cohesion``, ``SimParams.adhesion``; off by
default, so the paper's tables stay as they are).

Surface tension (their eq. 1–5), between fluid particles i and j of one world, x_ij = x_i − x_j:

    n_i     = h Σ_j (m / ρ_j) ∇W(x_ij)                         the "surface normal" (large at the surface only)
    F_coh   = −γ m m C(|x_ij|) x_ij / |x_ij|                   cohesion, with Akinci's spline C (eq. 2)
    F_curv  = −γ m (n_i − n_j)                                 curvature: minimises the surface area
    F_st,i  = Σ_j K_ij (F_coh + F_curv),  K_ij = 2 ρ0 / (ρ_i + ρ_j)

Adhesion (their eq. 6–7) pulls a fluid particle toward the wall with Akinci's spline A. Their walls are boundary
particles; ours are a signed-distance field (pbf/walls.py), so the wall is a plane of uniformly spread samples at the
particle's distance d = φ and the sum over boundary particles becomes an integral over that plane. Its normal
component is

    G(d) = 2π d ∫_{max(d, h/2)}^{h} A(ρ) dρ      (0 < d < h; ρ = the distance to a point of the plane)

integrated on the host and read from a table, and the pull is a G(d) / G(r) (−∇φ): ``SimParams.adhesion`` = a is
the acceleration [cm/s²] on a particle resting on the wall (d = the particle radius r), so it reads as a fraction of
gravity. The kernel reads a from the model's one-element array ``Model.adhesion``, a differentiable parameter (the
adhesion is identified online from camera frames, ``mpc.AdhesionEstimator``). It acts on the tissue's walls only
(not on the domain box), within the kernel radius, and like gravity: before the walls (Algorithm 1 line 1), from
where the particle starts the step. Surface tension needs the neighbour list, so it acts on the predicted positions
after the neighbour search, before the density iterations: x ← x + Δt² F_st / m.

Every sum is ``atomic_add``-ed into a zeroed accumulator (kernels/__init__.py says why), and Warp generates the
adjoints (tests/test_kernels.py checks each against finite differences).
"""

import warp as wp

from .boundary import grid_coordinates, wall_distance, wall_normal_direction
from .common import MODULE, STATUS_ACTIVE
from .sph import poly6, spiky_grad

ADHESION_TABLE = 257
"""Samples of G(d) / G(r) over 0 ≤ d ≤ h in the adhesion's table."""


# Akinci's cohesion spline C(r) (their eq. 2): attractive beyond h/2, repulsive nearer, zero beyond h.
@wp.func(module=MODULE)
def cohesion_spline(r: float, h: float) -> float:
    if r >= h or r <= 0.0:
        return 0.0
    h3 = h * h * h
    t = (h - r) * (h - r) * (h - r) * r * r * r
    c = 32.0 / (wp.pi * h3 * h3 * h3)
    if 2.0 * r > h:
        return c * t
    return c * (2.0 * t - h3 * h3 / 64.0)


# G(d) / G(r) at d [cm], by linear interpolation of its table (``profile``: G at d = k h / (n − 1), k = 0 … n − 1,
# divided by G at the particle radius; the solver computes it on the host, pbf/solver.py adhesion_profile); 0 beyond
# the kernel radius. A table, not a quadrature here: nodes that move with d would make G's derivative ragged near h,
# where A rises as (h − ρ)^(1/4).
@wp.func(module=MODULE)
def adhesion_pull(profile: wp.array(dtype=float), d: float, h: float) -> float:
    if d <= 0.0 or d >= h:
        return 0.0
    q = d / h * float(profile.shape[0] - 1)
    k = wp.min(int(wp.floor(q)), profile.shape[0] - 2)
    f = q - float(k)
    return profile[k] * (1.0 - f) + profile[k + 1] * f


# The fluid density ρ_i = m W(0) + Σ_j m W(x_ij), for K_ij and n_i: the standard SPH density with the particle's own
# term (whatever ``SimParams.self_density`` says for the constraint), so that it never nears 0 (an isolated pair
# near the kernel's edge would make n_i and K_ij blow up).
@wp.kernel(module=MODULE)
def accumulate_fluid_density(
    # Model:
    kernel_radius: float,
    particle_mass: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    density_out: wp.array(dtype=float),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    xi = particle_x_in[i]
    wp.atomic_add(density_out, i, particle_mass * poly6(0.0, kernel_radius))
    for k in range(neighbor_count_in[i]):
        r = xi - particle_x_in[neighbor_list_in[i, k]]
        wp.atomic_add(density_out, i, particle_mass * poly6(wp.dot(r, r), kernel_radius))


# Akinci eq. 3: n_i = h Σ_j (m / ρ_j) ∇W(x_ij).
@wp.kernel(module=MODULE)
def accumulate_surface_normals(
    # Model:
    kernel_radius: float,
    particle_mass: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array(dtype=float),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    normal_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    xi = particle_x_in[i]
    for k in range(neighbor_count_in[i]):
        j = neighbor_list_in[i, k]
        g = spiky_grad(xi - particle_x_in[j], kernel_radius)
        wp.atomic_add(normal_out, i, g * (kernel_radius * particle_mass / wp.max(density_in[j], 1.0e-6)))


# Akinci eq. 1, 4, 5: F_st,i = Σ_j K_ij (−γ m m C(|x_ij|) x̂_ij − γ m (n_i − n_j)), K_ij = 2 ρ0 / (ρ_i + ρ_j).
@wp.kernel(module=MODULE)
def accumulate_surface_tension(
    # Model:
    kernel_radius: float,
    particle_mass: float,
    rest_density: float,
    cohesion: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    density_in: wp.array(dtype=float),
    normal_in: wp.array(dtype=wp.vec3),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    force_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    xi = particle_x_in[i]
    m = particle_mass
    for k in range(neighbor_count_in[i]):
        j = neighbor_list_in[i, k]
        r = xi - particle_x_in[j]
        d = wp.length(r)
        f = -(normal_in[i] - normal_in[j]) * (cohesion * m)
        if d > 1.0e-6:
            f = f - r * (cohesion * m * m * cohesion_spline(d, kernel_radius) / d)
        kij = 2.0 * rest_density / wp.max(density_in[i] + density_in[j], 1.0e-6)
        wp.atomic_add(force_out, i, f * kij)


# Surface tension applied to the predicted positions: x ← x + Δt² F_st / m.
@wp.kernel(module=MODULE)
def apply_surface_tension(
    # Model:
    particle_mass: float,
    dt: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    force_in: wp.array(dtype=wp.vec3),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    x = particle_x_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        x = x + force_in[i] * (dt * dt / particle_mass)
    particle_x_out[i] = x


# Adhesion applied as an external force beside gravity, before the walls (Algorithm 1 line 1): x ← x − Δt² a
# G(φ)/G(r) ∇φ/|∇φ|, φ and ∇φ read where the particle starts the step. The walls that follow hold a particle pulled
# against them as they hold one that gravity pulls down, however strong the pull. Only inside the grid, which then
# reaches beyond the kernel radius (pbf/walls.py wall_margin): beyond it φ is only bounded from below. The strength a
# [cm/s²] is read from a one-element array (``Model.adhesion``), so that a tape differentiates it (its ``.grad`` is
# dL/da) and a captured graph reads the value set at run time (``Model.set_adhesion``).
@wp.kernel(module=MODULE)
def apply_adhesion(
    # Model:
    kernel_radius: float,
    adhesion: wp.array(dtype=float),
    dt: float,
    profile: wp.array(dtype=float),
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    smooth_normals: int,
    # State in:
    particle_x_start_in: wp.array(dtype=wp.vec3),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    x = particle_x_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        s = particle_x_start_in[i]
        if wp.length((s - origin) / cell - grid_coordinates(sdf, origin, cell, s)) == 0.0:
            d = wall_distance(sdf, origin, cell, s)
            g = wall_normal_direction(sdf, origin, cell, s, smooth_normals)
            glen = wp.length(g)
            if glen > 1.0e-6:
                x = x - g * (adhesion[0] * adhesion_pull(profile, d, kernel_radius) * dt * dt / glen)
    particle_x_out[i] = x
