"""Emission, prediction, velocity update and removal (paper Alg. 1 lines 1–2, 10–11), and the optional
XSPH viscosity and vorticity confinement (Macklin & Müller 2013, eq. 15–17; off by default, DESIGN §3)."""

import warp as wp

from .common import DISCRETE_MODULE, MODULE, STATUS_ACTIVE, STATUS_LOST, STATUS_REMOVED, STATUS_WAITING
from .sph import poly6, spiky_grad


@wp.struct
class EmitterData:
    """A bleed on the device: a row of ``count_across`` particles every ``period`` steps."""

    position: wp.vec3  # centre of a row [cm]
    velocity: wp.vec3  # jet velocity of a new particle [cm/s]
    across: wp.vec3  # spacing vector between neighbours of a row [cm]
    period: float  # steps between rows
    count_across: int  # particles per row
    start_step: float  # step of the first row (whole in a scene; fractional once re-anchored)
    max_particles: int  # particles this emitter ever emits


# Number of particles an emitter has emitted once the steps before ``step`` have run (rows are emitted at the
# start of steps start, start + period, ...).
@wp.func(module=MODULE)
def emitted_count(emitter: EmitterData, step: int) -> int:
    if float(step) <= emitter.start_step:
        return 0
    rows = int(wp.floor((float(step - 1) - emitter.start_step) / emitter.period + 1.0e-4)) + 1
    return wp.min(rows * emitter.count_across, emitter.max_particles)


# Emission (a bleed), for particle i at the start of step ``step``: its position, velocity and status after the
# emitters have turned on, at their bleed point and with the jet's velocity, the waiting particles whose row is due
# at this step. Slot k of a world is emitted in row k // count_across, due at step start + row · period; a row due a
# fraction of a step earlier starts that fraction of a step's travel down the jet (so rows emitted in the same step
# never coincide).
@wp.func(module=MODULE)
def emitted_particle(
    particles_per_world: int,
    emitters: wp.array(dtype=EmitterData),
    dt: float,
    step: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    i: int,
):
    x = particle_x_in[i]
    v = particle_v_in[i]
    status = particle_status_in[i]
    if status == STATUS_WAITING:
        e = emitters[i // particles_per_world]
        k = i % particles_per_world
        if k < emitted_count(e, step + 1):
            slot = k % e.count_across
            # A row due part-way through the step (more than one row per step) starts that far down the jet.
            due = e.start_step + float(k // e.count_across) * e.period
            age = wp.clamp(float(step) - due, 0.0, 1.0)
            x = e.position + e.across * (float(slot) - 0.5 * float(e.count_across - 1)) + e.velocity * (age * dt)
            v = e.velocity
            status = STATUS_ACTIVE
    return x, v, status


# Emission (``emitted_particle``) into a copy of the state (never the input); advances the step counter.
@wp.kernel(module=MODULE)
def emit_particles(
    # Range:
    first: int,
    # Model:
    particles_per_world: int,
    emitters: wp.array(dtype=EmitterData),
    dt: float,
    # State in:
    sim_step_in: wp.array(dtype=int),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    sim_step_out: wp.array(dtype=int),
    particle_x_out: wp.array(dtype=wp.vec3),
    particle_v_out: wp.array(dtype=wp.vec3),
    particle_status_out: wp.array(dtype=int),
):
    i = first + wp.tid()
    step = sim_step_in[0]
    if i == 0:
        sim_step_out[0] = step + 1
    x, v, status = emitted_particle(particles_per_world, emitters, dt, step, particle_x_in, particle_v_in,
                                    particle_status_in, i)
    particle_x_out[i] = x
    particle_v_out[i] = v
    particle_status_out[i] = status


# Alg. 1 lines 1–2 for one particle: v ← v + Δt g, x* ← x + Δt v if it is active.
@wp.func(module=MODULE)
def predicted_position(gravity: wp.vec3, dt: float, x: wp.vec3, v: wp.vec3, status: int) -> wp.vec3:
    if status == STATUS_ACTIVE:
        return x + (v + gravity * dt) * dt
    return x


# Alg. 1 lines 1–2: v_i ← v_i + Δt g, x*_i ← x_i + Δt v_i for the active particles.
@wp.kernel(module=MODULE)
def predict_positions(
    # Range:
    first: int,
    # Model:
    gravity: wp.vec3,
    dt: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = first + wp.tid()
    particle_x_out[i] = predicted_position(gravity, dt, particle_x_in[i], particle_v_in[i], particle_status_in[i])


# Alg. 1 lines 10–11 for one particle: v ← (x* − x) / Δt, bounded by ``max_speed`` (a CFL-style guard), x ← x*; a
# particle lifted to y ≥ y_goal is removed: it keeps its position, stops, and leaves the simulation (DESIGN §4 rule
# 3). A particle whose new position is not finite is lost: it stays where it was, stops and is counted, never kept
# as garbage. (The domain box clamps every active particle, so none can leave the scene's bounds.)
@wp.func(module=MODULE)
def updated_particle(dt: float, max_speed: float, y_goal: float, x: wp.vec3, xp: wp.vec3, v: wp.vec3, status: int):
    if status == STATUS_ACTIVE:
        if wp.isfinite(xp[0]) and wp.isfinite(xp[1]) and wp.isfinite(xp[2]):
            v = (xp - x) / dt
            speed2 = wp.dot(v, v)
            if speed2 > max_speed * max_speed:
                v = v * (max_speed / wp.sqrt(speed2))
            x = xp
            if x[1] >= y_goal:
                status = STATUS_REMOVED
                v = wp.vec3(0.0)
        else:
            status = STATUS_LOST
            v = wp.vec3(0.0)
    return x, v, status


# The adjoint of ``updated_particle`` for the upstream gradients (adj_x_new, adj_v_new) of its new position and
# velocity: the gradients of x (the step's start) and of x* (the corrected prediction), and of v for a particle that
# is not active (passed through). A bounded speed has the Jacobian (max / |v|)(I − v̂ v̂ᵀ); a removed or lost
# particle's velocity (0) has none.
@wp.func(module=MODULE)
def updated_particle_adjoint(dt: float, max_speed: float, y_goal: float, x: wp.vec3, xp: wp.vec3, v: wp.vec3,
                             status: int, adj_x_new: wp.vec3, adj_v_new: wp.vec3):
    adj_x = wp.vec3(0.0)
    adj_xp = wp.vec3(0.0)
    adj_v = wp.vec3(0.0)
    if status != STATUS_ACTIVE:
        adj_x = adj_x_new
        adj_v = adj_v_new
    elif wp.isfinite(xp[0]) and wp.isfinite(xp[1]) and wp.isfinite(xp[2]):
        adj_xp = adj_x_new
        if xp[1] < y_goal:
            u = (xp - x) / dt
            a = adj_v_new
            speed2 = wp.dot(u, u)
            if speed2 > max_speed * max_speed:
                speed = wp.sqrt(speed2)
                n = u / speed
                a = (a - n * wp.dot(n, a)) * (max_speed / speed)
            adj_xp = adj_xp + a / dt
            adj_x = -a / dt
    else:
        adj_x = adj_x_new
    return adj_x, adj_xp, adj_v


# Alg. 1 lines 10–11 (``updated_particle``) for every particle.
@wp.kernel(module=MODULE)
def update_velocities(
    # Range:
    first: int,
    # Model:
    dt: float,
    max_speed: float,
    y_goal: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_x_pred_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
    particle_v_out: wp.array(dtype=wp.vec3),
    particle_status_out: wp.array(dtype=int),
):
    i = first + wp.tid()
    x, v, status = updated_particle(dt, max_speed, y_goal, particle_x_in[i], particle_x_pred_in[i], particle_v_in[i],
                                    particle_status_in[i])
    particle_x_out[i] = x
    particle_v_out[i] = v
    particle_status_out[i] = status


# XSPH viscosity, summed (PBF eq. 17): Σ_j (v_j − v_i) W(x_i − x_j), into a zeroed accumulator.
@wp.kernel(module=MODULE)
def accumulate_xsph(
    # Model:
    kernel_radius: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    xsph_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    xi = particle_x_in[i]
    vi = particle_v_in[i]
    for k in range(neighbor_count_in[i]):
        j = neighbor_list_in[i, k]
        r = xi - particle_x_in[j]
        wp.atomic_add(xsph_out, i, (particle_v_in[j] - vi) * poly6(wp.dot(r, r), kernel_radius))


# Vorticity, summed (PBF eq. 15): ω_i = Σ_j (v_j − v_i) × ∇_j W(x_i − x_j), into a zeroed accumulator.
@wp.kernel(module=MODULE)
def accumulate_vorticity(
    # Model:
    kernel_radius: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    omega_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    xi = particle_x_in[i]
    vi = particle_v_in[i]
    for k in range(neighbor_count_in[i]):
        j = neighbor_list_in[i, k]
        # ∇_j W(x_i − x_j) = −∇W(x_i − x_j)
        wp.atomic_add(omega_out, i, wp.cross(particle_v_in[j] - vi, -spiky_grad(xi - particle_x_in[j], kernel_radius)))


# Location vector of vorticity confinement (PBF eq. 16): η_i = Σ_j |ω_j| ∇W(x_i − x_j), into a zeroed accumulator.
@wp.kernel(module=MODULE)
def accumulate_vorticity_gradient(
    # Model:
    kernel_radius: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    omega_in: wp.array(dtype=wp.vec3),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    eta_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    xi = particle_x_in[i]
    for k in range(neighbor_count_in[i]):
        j = neighbor_list_in[i, k]
        wp.atomic_add(eta_out, i, wp.length(omega_in[j]) * spiky_grad(xi - particle_x_in[j], kernel_radius))


# XSPH and vorticity confinement applied to the velocities (PBF eq. 16–17):
# v_i ← v_i + c Σ_j (v_j − v_i) W_ij + Δt ε (N_i × ω_i), N_i = η_i / |η_i|.
@wp.kernel(module=MODULE)
def apply_viscosity_vorticity(
    # Model:
    xsph_c: float,
    vorticity_epsilon: float,
    dt: float,
    # State in:
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    xsph_in: wp.array(dtype=wp.vec3),
    omega_in: wp.array(dtype=wp.vec3),
    eta_in: wp.array(dtype=wp.vec3),
    # Out:
    particle_v_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    v = particle_v_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        v = v + xsph_in[i] * xsph_c
        eta = eta_in[i]
        eta_len = wp.length(eta)
        if eta_len > 1.0e-9:
            v = v + wp.cross(eta / eta_len, omega_in[i]) * (vorticity_epsilon * dt)
    particle_v_out[i] = v


# Particles per world in each status (waiting, active, removed, lost), for metrics and the emitter's bookkeeping.
@wp.kernel(module=DISCRETE_MODULE)
def count_status(
    # Model:
    particles_per_world: int,
    # State in:
    particle_status_in: wp.array(dtype=int),
    # Out:
    status_count_out: wp.array2d(dtype=int),
):
    i = wp.tid()
    wp.atomic_add(status_count_out, i // particles_per_world, particle_status_in[i], 1)


# The active particles whose position (slot 0) or velocity (slot 1) is not finite, a state from a step that blew up:
# how many, and the first slot (``first_out`` starts at the particle count). A rollout's check of its start state,
# on the device, read back with the loss (no copy of the state to the host).
@wp.kernel(module=DISCRETE_MODULE)
def count_nonfinite_particles(
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    count_out: wp.array(dtype=int),
    first_out: wp.array(dtype=int),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    x = particle_x_in[i]
    v = particle_v_in[i]
    if not (wp.isfinite(x[0]) and wp.isfinite(x[1]) and wp.isfinite(x[2])):
        wp.atomic_add(count_out, 0, 1)
        wp.atomic_min(first_out, 0, i)
    if not (wp.isfinite(v[0]) and wp.isfinite(v[1]) and wp.isfinite(v[2])):
        wp.atomic_add(count_out, 1, 1)
        wp.atomic_min(first_out, 1, i)
