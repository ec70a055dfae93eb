"""The suction model of the paper, §III-B: a Gaussian lift along ŷ and a pull toward the nozzle.

Δu_i = K · exp(−dx² / (2σx²) − dz² / (2σz²)) / (2π σx σz)                 (paper eq. 3)
Δp_i = (x_e − x_i) / |x_e − x_i| · a / (|x_e − x_i|² + d)                   (paper eq. 4)

The paper's eq. 4 has a = 1; the authors' code, and the default here (``SuctionParams.pull_strength``), a = 4.

Both are switched on near the tool only, by smooth logistic gates (as the authors' code does): a box in x and z
around the nozzle and a height gate that opens above the nozzle tip minus an offset.
"""

import warp as wp

from .common import MODULE, STATUS_ACTIVE


# Smooth step from 0 to 1 that rises from 12 % to 88 % over ``width`` around s = 0; exactly 0 once the exponent
# passes 30 (7.5 widths below the step), where the gate is below 1e-13 (a displacement below 1e-11 cm). Without the
# cut, exp overflows to inf at 89 and the derivative is inf / inf = NaN, even where it multiplies a zero gradient;
# a cut further out leaves denormal gradients, slow on a CPU (the paper-size pool's backward pass: +12 % at 80).
@wp.func(module=MODULE)
def logistic_gate(s: float, width: float) -> float:
    u = -4.0 * s / width
    if u > 30.0:
        return 0.0
    return 1.0 / (1.0 + wp.exp(u))


# solveSuctionDisplacements (Alg. 1 line 7): ŷ Δu_i + Δp_i for a particle at x and the nozzle tip at e.
@wp.func(module=MODULE)
def suction_displacement(
    x: wp.vec3,
    e: wp.vec3,
    strength: float,
    sigma_x: float,
    sigma_z: float,
    pull_strength: float,
    pull_softening: float,
    gate_half_extent: float,
    gate_width: float,
    gate_height_offset: float,
) -> wp.vec3:
    dx = x[0] - e[0]
    dz = x[2] - e[2]
    lift = (
        strength
        * wp.exp(-dx * dx / (2.0 * sigma_x * sigma_x) - dz * dz / (2.0 * sigma_z * sigma_z))
        / (2.0 * wp.pi * sigma_x * sigma_z)
    )
    r = e - x
    r2 = wp.dot(r, r)
    pull = r * (pull_strength / (wp.sqrt(r2 + 1.0e-12) * (r2 + pull_softening)))
    gate = (
        logistic_gate(gate_half_extent + dx, gate_width)
        * logistic_gate(gate_half_extent - dx, gate_width)
        * logistic_gate(gate_half_extent + dz, gate_width)
        * logistic_gate(gate_half_extent - dz, gate_width)
        * logistic_gate(x[1] - (e[1] - gate_height_offset), gate_width)
    )
    return (wp.vec3(0.0, lift, 0.0) + pull) * gate


# dσ/ds of ``logistic_gate`` σ(s) = 1 / (1 + exp(−4 s / width)): σ (1 − σ) 4 / width; 0 where the gate is cut to 0.
@wp.func(module=MODULE)
def logistic_gate_slope(s: float, width: float) -> float:
    g = logistic_gate(s, width)
    return g * (1.0 - g) * (4.0 / width)


# The adjoint of ``suction_displacement`` D(x, e) = (ŷ Δu + Δp) G for the upstream gradient w: (∂D/∂x)ᵀ w and
# (∂D/∂e)ᵀ w, written out (the one-block step's backward pass; Warp's generated adjoint of ``apply_suction`` is the
# tests' reference). With Δu a Gaussian of (dx, dz) = (x − e)_{x,z}, Δp = r c, r = e − x, c = a / (|r| (|r|² + d))
# and G the product of the five logistic gates, w · D = G (w_y Δu + w · Δp), so its gradient in x is
# G (w_y ∇Δu + (∂Δp/∂x)ᵀ w) + (w_y Δu + w · Δp) ∇G; in e the Gaussian's and the gates' terms change sign with (dx, dz)
# and the height gate's with x_y − e_y, and Δp's with r.
@wp.func(module=MODULE)
def suction_displacement_adjoint(
    x: wp.vec3,
    e: wp.vec3,
    strength: float,
    sigma_x: float,
    sigma_z: float,
    pull_strength: float,
    pull_softening: float,
    gate_half_extent: float,
    gate_width: float,
    gate_height_offset: float,
    w: wp.vec3,
):
    dx = x[0] - e[0]
    dz = x[2] - e[2]
    lift = (
        strength
        * wp.exp(-dx * dx / (2.0 * sigma_x * sigma_x) - dz * dz / (2.0 * sigma_z * sigma_z))
        / (2.0 * wp.pi * sigma_x * sigma_z)
    )
    r = e - x
    r2 = wp.dot(r, r)
    s = wp.sqrt(r2 + 1.0e-12)
    c = pull_strength / (s * (r2 + pull_softening))
    pull = r * c
    h, wd = gate_half_extent, gate_width
    height = x[1] - (e[1] - gate_height_offset)
    g1, g2 = logistic_gate(h + dx, wd), logistic_gate(h - dx, wd)
    g3, g4 = logistic_gate(h + dz, wd), logistic_gate(h - dz, wd)
    g5 = logistic_gate(height, wd)
    gate = g1 * g2 * g3 * g4 * g5
    # ∇G in (dx, height, dz)
    d_gx = (logistic_gate_slope(h + dx, wd) * g2 - g1 * logistic_gate_slope(h - dx, wd)) * g3 * g4 * g5
    d_gz = g1 * g2 * (logistic_gate_slope(h + dz, wd) * g4 - g3 * logistic_gate_slope(h - dz, wd)) * g5
    d_gy = g1 * g2 * g3 * g4 * logistic_gate_slope(height, wd)
    value = w[1] * lift + wp.dot(w, pull)
    # w · ∂Δp/∂r = c w + (w · r) ∂c/∂r, ∂c/∂r = −c r (1 / s² + 2 / (r² + d))
    w_pull_r = w * c - r * (wp.dot(w, r) * c * (1.0 / (s * s) + 2.0 / (r2 + pull_softening)))
    w_lift_d = wp.vec3(-dx / (sigma_x * sigma_x), 0.0, -dz / (sigma_z * sigma_z)) * (w[1] * lift)  # in (dx, ·, dz)
    grad_gate = wp.vec3(d_gx, d_gy, d_gz)
    adj_x = (w_lift_d - w_pull_r) * gate + grad_gate * value
    adj_e = (w_pull_r - w_lift_d) * gate - grad_gate * value
    return adj_x, adj_e


# Alg. 1 line 8, the suction part: x*_i ← x*_i + ŷ Δu_i + Δp_i for the active particles of each world, with the
# nozzle of world w at nozzle_x[nozzle_row, w] (a row per horizon step when a rollout records a trajectory).
@wp.kernel(module=MODULE)
def apply_suction(
    # Range:
    first: int,
    # Model:
    particles_per_world: int,
    strength: float,
    sigma_x: float,
    sigma_z: float,
    pull_strength: float,
    pull_softening: float,
    gate_half_extent: float,
    gate_width: float,
    gate_height_offset: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    nozzle_x_in: wp.array2d(dtype=wp.vec3),
    nozzle_row: int,
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = first + wp.tid()
    x = particle_x_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        e = nozzle_x_in[nozzle_row, i // particles_per_world]
        x = x + suction_displacement(
            x,
            e,
            strength,
            sigma_x,
            sigma_z,
            pull_strength,
            pull_softening,
            gate_half_extent,
            gate_width,
            gate_height_offset,
        )
    particle_x_out[i] = x
