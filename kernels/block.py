"""The whole forward step of one world in one thread block (issue 16, item 3): paper Alg. 1 as one launch.

``SolverPBF.step`` runs a step as a sequence of about 20 launches (emission, prediction, walls, the neighbour search's
four, two a solver iteration, suction, walls, velocities). A world of the paper's size (2 000 particles) leaves most
of a GPU idle in each, so a step costs about as many launch latencies as it has stages. ``step_world_in_block`` runs
all of them for world w in block w of ``block_dim`` threads, each thread taking particles first + lane, first + lane +
block_dim, ...; where a stage reads other particles' results of the stage before, the block waits for all its
threads (``wait_for_block``, a tile reduction: a ``__syncthreads`` on CUDA, the fibres' barrier on the CPU). Stages
that read only a particle's own results run in one pass over the particles with no wait between them: emission,
prediction and the first wall pass; the density sums and λ; the last Δx, the suction, the second wall pass and the
velocity update.

Every stage calls the same ``@wp.func`` as its kernel in the staged step (``emitted_particle``, ``predicted_position``,
``trace_wall_contacts``, ``bin_particle``, ``scatter_particle``, ``find_neighbor_row``, ``sum_density_row``,
``compute_lambda``, ``sum_delta_row``, ``corrected_position``, ``suction_displacement``, ``updated_particle``) and
writes the same scratch arrays, so the tape's backward pass of a staged step serves this one unchanged (the solver
records it). The neighbour sums run one thread a row (``threads_per_row`` = 1) and the search's table must be dense
(one block of cells a world, ``NeighborGrid.hashed`` false); the cell starts come from a scan inside the block, each
thread over a run of the world's cells, then a block scan of the runs' totals (``wp.tile_scan_exclusive``).

With one thread a block (the CPU unless ``warp.config.enable_cpu_blocks``) the stages run in the staged step's
order, particle by particle, and the results are those of the staged step bit for bit (tested); with more threads
only a row that overflows ``max_neighbors`` can differ (which of its candidates it keeps).
"""

import warp as wp

from .boundary import trace_wall_contacts, wall_contacts_adjoint
from .common import STATUS_ACTIVE, STATUS_WAITING, build_reproducibly
from .density import (
    compute_lambda, corrected_position, delta_row_adjoint, density_row_adjoint, sum_delta_row, sum_density_row,
)
from .integrate import EmitterData, emitted_particle, predicted_position, updated_particle, updated_particle_adjoint
from .neighbors import bin_particle, find_neighbor_row, scatter_particle
from .suction import suction_displacement, suction_displacement_adjoint

BLOCK_MODULE = "hemosuction_block"
"""The Warp module of the one-block step, never differentiated (the tape runs the staged step's adjoints). A module of
its own because Warp compiles a module for each block size it is launched with."""
wp.get_module(BLOCK_MODULE).options.update({"enable_backward": False, "verify_autograd_array_access": False})
build_reproducibly(BLOCK_MODULE)


# The constants of a model that the one-block step reads (SimParams, SuctionParams, the wall grid, the neighbour
# grid), as one argument of both of its kernels.
@wp.struct
class BlockModel:
    particles_per_world: int  # particle slots of a world
    emitters: wp.array(dtype=EmitterData)  # the bleed of each world
    gravity: wp.vec3  # [cm/s²]
    sdf: wp.array3d(dtype=float)  # the walls' signed distance grid [cm] (pbf/walls.py)
    wall_origin: wp.vec3  # its first grid point [cm]
    wall_cell: float  # its spacing [cm]
    particle_radius: float  # [cm]
    domain_lo: wp.vec3  # the domain box [cm]
    domain_hi: wp.vec3
    wall_friction: float  # μ of the walls
    smooth_normals: int  # 1: SimParams.wall_normals = 'smooth'
    wall_pushes: int  # SimParams.wall_pushes
    grid_origin: wp.vec3  # the neighbour grid's origin [cm]
    inv_cell: float  # 1 / its cell side [1/cm]
    dims: wp.vec3i  # its cells along each axis (a world's block of the table)
    search_radius: float  # [cm]
    kernel_radius: float  # h [cm]
    particle_mass: float  # [g]
    rest_density: float  # ρ0
    self_weight: float  # 1: a particle's own W(0) in its density
    relaxation: float  # ε of λ
    scorr_k: float  # s_corr's k
    scorr_dq: float  # s_corr's Δq [cm]
    scorr_n: float  # s_corr's n
    iterations: int  # solver iterations (≥ 1)
    strength: float  # the suction's K (SuctionParams)
    sigma_x: float
    sigma_z: float
    pull_strength: float
    pull_softening: float
    gate_half_extent: float
    gate_width: float
    gate_height_offset: float
    max_speed: float  # [cm/s]
    y_goal: float  # removal height [cm]


# Wait until every thread of the block has reached this point: a reduction over the block's threads, which no
# thread can finish before all have contributed (a barrier, with the block's memory writes visible after it).
@wp.func(module=BLOCK_MODULE)
def wait_for_block(lane: int) -> int:
    return wp.tile_sum(wp.tile(lane))[0]


# Algorithm 1, the whole forward step of world w (particles [w · particles_per_world, …) of the model) in block w:
# emission and prediction, the walls, the neighbour search (counting sort into the world's block of cells, then the
# rows), ``iterations`` (≥ 1) × (density sums and λ, Δx), the last Δx, the suction (``suction_on`` = 1), the
# walls, the velocities. Writes what the staged step writes: the step's scratch (per-iteration arrays stacked:
# [iteration, ...]) and the new state. The accumulators (density sums, Δx) must be zeroed before, as for the staged
# step.
@wp.kernel(module=BLOCK_MODULE)
def step_world_in_block(
    # Model:
    model: BlockModel,
    dt: float,
    suction_on: int,
    # State in:
    sim_step_in: wp.array(dtype=int),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_v_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    nozzle_x_in: wp.array2d(dtype=wp.vec3),
    nozzle_row: int,
    # Out (the step's scratch):
    particle_x_emit_out: wp.array(dtype=wp.vec3),
    particle_v_emit_out: wp.array(dtype=wp.vec3),
    particle_status_emit_out: wp.array(dtype=int),
    particle_x_pred_out: wp.array(dtype=wp.vec3),
    contact_kind_first_out: wp.array2d(dtype=int),
    contact_normal_first_out: wp.array2d(dtype=wp.vec3),
    contact_point_first_out: wp.array2d(dtype=wp.vec3),
    particle_x_bound_out: wp.array(dtype=wp.vec3),
    cell_count_out: wp.array(dtype=int),
    cell_start_out: wp.array(dtype=int),
    cell_particles_out: wp.array(dtype=int),
    particle_cell_out: wp.array(dtype=int),
    particle_rank_out: wp.array(dtype=int),
    neighbor_list_out: wp.array2d(dtype=int),
    neighbor_count_out: wp.array(dtype=int),
    neighbor_overflow_out: wp.array(dtype=int),
    density_out: wp.array3d(dtype=float),
    grad_self_out: wp.array3d(dtype=wp.vec3),
    grad_sq_out: wp.array3d(dtype=float),
    lambda_out: wp.array2d(dtype=float),
    delta_out: wp.array3d(dtype=wp.vec3),
    particle_x_iter_out: wp.array2d(dtype=wp.vec3),
    particle_x_suction_out: wp.array(dtype=wp.vec3),
    contact_kind_last_out: wp.array2d(dtype=int),
    contact_normal_last_out: wp.array2d(dtype=wp.vec3),
    contact_point_last_out: wp.array2d(dtype=wp.vec3),
    particle_x_final_out: wp.array(dtype=wp.vec3),
    # Out (the new state):
    sim_step_out: wp.array(dtype=int),
    particle_x_out: wp.array(dtype=wp.vec3),
    particle_v_out: wp.array(dtype=wp.vec3),
    particle_status_out: wp.array(dtype=int),
):
    w, lane = wp.tid()
    threads = wp.block_dim()
    first = w * model.particles_per_world
    last = wp.min(first + model.particles_per_world, particle_x_in.shape[0])
    cells = model.dims[0] * model.dims[1] * model.dims[2]
    first_cell = w * cells
    step = sim_step_in[0]
    if w == 0 and lane == 0:
        sim_step_out[0] = step + 1
    status = particle_status_emit_out

    # Emission, prediction (Alg. 1 lines 1–2), the walls (line 9); the world's cells emptied.
    i = first + lane
    while i < last:
        x, v, s = emitted_particle(model.particles_per_world, model.emitters, dt, step, particle_x_in, particle_v_in,
                                   particle_status_in, i)
        particle_x_emit_out[i] = x
        particle_v_emit_out[i] = v
        status[i] = s
        particle_x_pred_out[i] = predicted_position(model.gravity, dt, x, v, s)
        trace_wall_contacts(model.sdf, model.wall_origin, model.wall_cell, model.particle_radius, model.domain_lo,
                            model.domain_hi, model.wall_friction, model.smooth_normals, model.wall_pushes,
                            particle_x_emit_out,
                            particle_x_pred_out, status, contact_kind_first_out, contact_normal_first_out,
                            contact_point_first_out, particle_x_bound_out, i)
        i += threads
    c = first_cell + lane
    while c < first_cell + cells:
        cell_count_out[c] = 0
        c += threads
    wait_for_block(lane)

    # The neighbour search (Alg. 1 line 3): counting sort into the world's cells, the cells' starts, the rows.
    x_bound = particle_x_bound_out
    i = first + lane
    while i < last:
        bin_particle(model.grid_origin, model.inv_cell, model.dims, cells, 0, model.particles_per_world, x_bound,
                     status, cell_count_out, particle_cell_out, particle_rank_out, neighbor_count_out, i)
        i += threads
    wait_for_block(lane)
    run = (cells + threads - 1) // threads  # each thread scans a run of cells, then the runs' totals are scanned
    run_first = first_cell + wp.min(lane * run, cells)
    run_last = first_cell + wp.min(lane * run + run, cells)
    total = int(0)
    for c in range(run_first, run_last):
        total += cell_count_out[c]
    start = first + wp.tile_extract(wp.tile_scan_exclusive(wp.tile(total)), lane)
    for c in range(run_first, run_last):
        cell_start_out[c] = start
        start += cell_count_out[c]
    wait_for_block(lane)
    i = first + lane
    while i < last:
        scatter_particle(cell_start_out, particle_cell_out, particle_rank_out, cell_particles_out, i)
        i += threads
    wait_for_block(lane)
    i = first + lane
    while i < last:
        find_neighbor_row(model.grid_origin, model.inv_cell, model.dims, cells, 0, model.particles_per_world,
                          model.search_radius, 1, 1, x_bound, particle_cell_out, cell_start_out, cell_count_out,
                          cell_particles_out, neighbor_count_out, neighbor_list_out, neighbor_overflow_out, i, 0)
        i += threads

    # The solver iterations (Alg. 1 lines 4–8): the density sums (applying the last iteration's Δx) and λ, then Δx.
    for k in range(model.iterations):
        x_before = x_bound  # where the last iteration's sums were taken (Δx is applied to it on the fly)
        if k > 1:
            x_before = particle_x_iter_out[k - 2]
        x_at = x_bound  # where this iteration's sums are taken
        if k > 0:
            x_at = particle_x_iter_out[k - 1]
        i = first + lane
        while i < last:
            sum_density_row(model.kernel_radius, model.particle_mass, model.rest_density, model.self_weight, 1,
                            wp.min(k, 1), x_before, delta_out[wp.max(k - 1, 0)], status, neighbor_list_out,
                            neighbor_count_out, x_at, density_out[k], grad_self_out[k], grad_sq_out[k], i, 0)
            lambda_out[k, i] = compute_lambda(model.rest_density, model.relaxation, status, density_out[k],
                                              grad_self_out[k], grad_sq_out[k], 1, i)
            i += threads
        wait_for_block(lane)
        i = first + lane
        while i < last:
            sum_delta_row(model.kernel_radius, model.particle_mass, model.rest_density, model.relaxation, model.scorr_k,
                          model.scorr_dq, model.scorr_n, 1, x_at, status, density_out[k], grad_self_out[k],
                          grad_sq_out[k], lambda_out[k], neighbor_list_out, neighbor_count_out, lambda_out[k],
                          delta_out[k], i, 0)
            i += threads
        if k + 1 < model.iterations:
            wait_for_block(lane)

    # The last Δx (line 8), the suction, the walls (line 9), the velocities and removal (lines 10–11).
    x_before = x_bound  # where the last iteration's sums were taken
    if model.iterations > 1:
        x_before = particle_x_iter_out[model.iterations - 2]
    x_last = particle_x_iter_out[model.iterations - 1]
    if suction_on != 0:
        x_last = particle_x_suction_out
    i = first + lane
    while i < last:
        x = corrected_position(x_before, delta_out[model.iterations - 1], 1, 1, i)
        particle_x_iter_out[model.iterations - 1, i] = x
        if suction_on != 0:
            if status[i] == STATUS_ACTIVE:
                x = x + suction_displacement(x, nozzle_x_in[nozzle_row, w], model.strength, model.sigma_x,
                                             model.sigma_z, model.pull_strength, model.pull_softening,
                                             model.gate_half_extent, model.gate_width, model.gate_height_offset)
            particle_x_suction_out[i] = x
        trace_wall_contacts(model.sdf, model.wall_origin, model.wall_cell, model.particle_radius, model.domain_lo,
                            model.domain_hi, model.wall_friction, model.smooth_normals, model.wall_pushes,
                            particle_x_emit_out, x_last,
                            status, contact_kind_last_out, contact_normal_last_out, contact_point_last_out,
                            particle_x_final_out, i)
        xn, vn, sn = updated_particle(dt, model.max_speed, model.y_goal, particle_x_emit_out[i],
                                      particle_x_final_out[i], particle_v_emit_out[i], status[i])
        particle_x_out[i] = xn
        particle_v_out[i] = vn
        particle_status_out[i] = sn
        i += threads


# The adjoint of ``step_world_in_block`` for world w in block w: from the gradients of the new state (position and
# velocity) back through the velocity update, the second wall pass, the suction, the iterations in reverse (Δx's
# adjoint, then the density sums'), the first wall pass, the prediction and the emission, into the gradients of the
# step's start, of its scratch arrays (as the staged step's adjoints fill them) and of the world's nozzle. The walls'
# adjoint is the frictionless one with the cell normals (``wall_contacts_adjoint``); the solver keeps the staged
# adjoints for the other walls. Gradients are added to, as Warp's adjoints add to theirs.
@wp.kernel(module=BLOCK_MODULE)
def step_world_in_block_backward(
    # Model:
    model: BlockModel,
    dt: float,
    suction_on: int,
    # State in (what the forward step read and wrote):
    particle_status_in: wp.array(dtype=int),
    particle_x_emit_in: wp.array(dtype=wp.vec3),
    particle_v_emit_in: wp.array(dtype=wp.vec3),
    particle_status_emit_in: wp.array(dtype=int),
    particle_x_pred_in: wp.array(dtype=wp.vec3),
    contact_kind_first_in: wp.array2d(dtype=int),
    contact_normal_first_in: wp.array2d(dtype=wp.vec3),
    contact_point_first_in: wp.array2d(dtype=wp.vec3),
    particle_x_bound_in: wp.array(dtype=wp.vec3),
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    density_in: wp.array3d(dtype=float),
    grad_self_in: wp.array3d(dtype=wp.vec3),
    grad_sq_in: wp.array3d(dtype=float),
    lambda_in: wp.array2d(dtype=float),
    particle_x_iter_in: wp.array2d(dtype=wp.vec3),
    particle_x_suction_in: wp.array(dtype=wp.vec3),
    contact_kind_last_in: wp.array2d(dtype=int),
    contact_normal_last_in: wp.array2d(dtype=wp.vec3),
    contact_point_last_in: wp.array2d(dtype=wp.vec3),
    particle_x_final_in: wp.array(dtype=wp.vec3),
    nozzle_x_in: wp.array2d(dtype=wp.vec3),
    nozzle_row: int,
    adj_particle_x_new_in: wp.array(dtype=wp.vec3),
    adj_particle_v_new_in: wp.array(dtype=wp.vec3),
    # Out (gradients, added to):
    adj_particle_x_final_out: wp.array(dtype=wp.vec3),
    adj_particle_x_suction_out: wp.array(dtype=wp.vec3),
    adj_particle_x_iter_out: wp.array2d(dtype=wp.vec3),
    adj_lambda_out: wp.array2d(dtype=float),
    adj_particle_x_bound_out: wp.array(dtype=wp.vec3),
    adj_particle_x_pred_out: wp.array(dtype=wp.vec3),
    adj_particle_x_emit_out: wp.array(dtype=wp.vec3),
    adj_particle_v_emit_out: wp.array(dtype=wp.vec3),
    adj_particle_x_start_out: wp.array(dtype=wp.vec3),
    adj_particle_v_start_out: wp.array(dtype=wp.vec3),
    adj_nozzle_x_out: wp.array2d(dtype=wp.vec3),
):
    w, lane = wp.tid()
    threads = wp.block_dim()
    first = w * model.particles_per_world
    last = wp.min(first + model.particles_per_world, particle_x_emit_in.shape[0])
    status = particle_status_emit_in
    x_last = particle_x_iter_in[model.iterations - 1]
    adj_x_last = adj_particle_x_iter_out[model.iterations - 1]
    if suction_on != 0:
        x_last = particle_x_suction_in
        adj_x_last = adj_particle_x_suction_out

    # The velocities (lines 10–11), the second wall pass, the suction: a particle's own arrays only.
    adj_e = wp.vec3(0.0)
    i = first + lane
    while i < last:
        adj_x, adj_xp, adj_v = updated_particle_adjoint(dt, model.max_speed, model.y_goal, particle_x_emit_in[i],
                                                        particle_x_final_in[i], particle_v_emit_in[i], status[i],
                                                        adj_particle_x_new_in[i], adj_particle_v_new_in[i])
        adj_particle_x_emit_out[i] = adj_particle_x_emit_out[i] + adj_x
        adj_particle_v_emit_out[i] = adj_particle_v_emit_out[i] + adj_v
        adj_particle_x_final_out[i] = adj_particle_x_final_out[i] + adj_xp
        wall_contacts_adjoint(model.sdf, model.wall_origin, model.wall_cell, model.particle_radius, model.domain_lo,
                              model.domain_hi, x_last, status, contact_kind_last_in, contact_normal_last_in,
                              contact_point_last_in, adj_particle_x_final_out, adj_x_last, i)
        if suction_on != 0:
            a = adj_particle_x_suction_out[i]
            if status[i] == STATUS_ACTIVE:
                ax, ae = suction_displacement_adjoint(particle_x_iter_in[model.iterations - 1, i],
                                                      nozzle_x_in[nozzle_row, w], model.strength, model.sigma_x,
                                                      model.sigma_z, model.pull_strength, model.pull_softening,
                                                      model.gate_half_extent, model.gate_width,
                                                      model.gate_height_offset, a)
                a = a + ax
                adj_e = adj_e + ae
            adj_particle_x_iter_out[model.iterations - 1, i] = adj_particle_x_iter_out[model.iterations - 1, i] + a
        i += threads
    if suction_on != 0:
        wp.atomic_add(adj_nozzle_x_out, nozzle_row, w, adj_e)

    # The iterations in reverse (lines 4–8): Δx's adjoint (with the x + Δx after it), then the density sums' and λ's.
    for step_back in range(model.iterations):
        k = model.iterations - 1 - step_back
        x_at = particle_x_bound_in
        adj_x_at = adj_particle_x_bound_out
        if k > 0:
            x_at = particle_x_iter_in[k - 1]
            adj_x_at = adj_particle_x_iter_out[k - 1]
        wait_for_block(lane)
        i = first + lane
        while i < last:
            delta_row_adjoint(model.kernel_radius, model.particle_mass, model.rest_density, model.scorr_k,
                              model.scorr_dq, model.scorr_n, 1, x_at, status, lambda_in[k], neighbor_list_in,
                              neighbor_count_in, adj_particle_x_iter_out[k], adj_x_at, adj_lambda_out[k], i, 0)
            i += threads
        wait_for_block(lane)
        i = first + lane
        while i < last:
            density_row_adjoint(model.kernel_radius, model.particle_mass, model.rest_density, model.relaxation, 1, x_at,
                                status, density_in[k], grad_self_in[k], grad_sq_in[k], neighbor_list_in,
                                neighbor_count_in, adj_lambda_out[k], adj_x_at, i, 0)
            i += threads
    wait_for_block(lane)

    # The first wall pass (line 9), the prediction (lines 1–2) and the emission.
    i = first + lane
    while i < last:
        wall_contacts_adjoint(model.sdf, model.wall_origin, model.wall_cell, model.particle_radius, model.domain_lo,
                              model.domain_hi, particle_x_pred_in, status, contact_kind_first_in,
                              contact_normal_first_in, contact_point_first_in, adj_particle_x_bound_out,
                              adj_particle_x_pred_out, i)
        a = adj_particle_x_pred_out[i]
        adj_x = adj_particle_x_emit_out[i] + a
        adj_v = adj_particle_v_emit_out[i]
        if status[i] == STATUS_ACTIVE:
            adj_v = adj_v + a * dt
        adj_particle_x_emit_out[i] = adj_x
        adj_particle_v_emit_out[i] = adj_v
        if not (particle_status_in[i] == STATUS_WAITING and status[i] == STATUS_ACTIVE):  # not emitted this step
            adj_particle_x_start_out[i] = adj_particle_x_start_out[i] + adj_x
            adj_particle_v_start_out[i] = adj_particle_v_start_out[i] + adj_v
        i += threads
