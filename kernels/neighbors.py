"""Per-step neighbour lists from a ``wp.HashGrid`` (not differentiable: the neighbour set is a constant of the
backward pass, DESIGN §4 rule 2)."""

import warp as wp

from .common import MODULE, STATUS_ACTIVE


# Shift each world's particles apart so that one hash grid never mixes worlds (batched worlds share the cavity).
@wp.kernel(module=MODULE)
def offset_worlds(
    # Model:
    particles_per_world: int,
    world_spacing: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    # Out:
    grid_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    w = i // particles_per_world
    grid_x_out[i] = particle_x_in[i] + wp.vec3(float(w) * world_spacing, 0.0, 0.0)


# FindNeighboringParticles (paper Alg. 1, line 3): every active particle of the same world within the search
# radius, itself excluded, written into a fixed-capacity row in ascending order; rows that overflow are counted,
# never silently cut.
@wp.kernel(module=MODULE)
def build_neighbor_list(
    # Model:
    grid: wp.uint64,
    search_radius: float,
    particles_per_world: int,
    # State in:
    grid_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    neighbor_list_out: wp.array2d(dtype=int),
    neighbor_count_out: wp.array(dtype=int),
    neighbor_overflow_out: wp.array(dtype=int),
):
    i = wp.tid()
    capacity = neighbor_list_out.shape[1]
    count = int(0)
    if particle_status_in[i] == STATUS_ACTIVE:
        xi = grid_x_in[i]
        world = i // particles_per_world
        r2max = search_radius * search_radius
        query = wp.hash_grid_query(grid, xi, search_radius)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j != i and particle_status_in[j] == STATUS_ACTIVE and j // particles_per_world == world:
                d = xi - grid_x_in[j]
                if wp.dot(d, d) < r2max:
                    if count < capacity:
                        neighbor_list_out[i, count] = j
                        count += 1
                    else:
                        wp.atomic_add(neighbor_overflow_out, 0, 1)
        # Ascending order, whatever order the grid visits its cells in: the sums over a row are then the same in
        # every world of a batch and on every run.
        for a in range(1, count):
            key = neighbor_list_out[i, a]
            b = a - 1
            while b >= 0 and neighbor_list_out[i, b] > key:
                neighbor_list_out[i, b + 1] = neighbor_list_out[i, b]
                b -= 1
            neighbor_list_out[i, b + 1] = key
    neighbor_count_out[i] = count
