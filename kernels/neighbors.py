"""Per-step neighbour lists from a ``wp.HashGrid`` grouped by world (not differentiable: the neighbour set is a
constant of the backward pass, DESIGN §4 rule 2)."""

import warp as wp

from .common import DISCRETE_MODULE, MODULE, STATUS_ACTIVE


# FindNeighboringParticles (paper Alg. 1, line 3): every active particle of the same world within the search
# radius, itself excluded, written into a fixed-capacity row in the grid's order; rows that overflow are counted,
# never silently cut.
@wp.kernel(module=DISCRETE_MODULE)
def build_neighbor_list(
    # Model:
    grid: wp.uint64,
    search_radius: float,
    particles_per_world: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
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
        xi = particle_x_in[i]
        r2max = search_radius * search_radius
        # The grid is grouped by world, so a query visits only this world's particles.
        query = wp.hash_grid_query(grid, xi, search_radius, i // particles_per_world)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j != i and particle_status_in[j] == STATUS_ACTIVE:
                d = xi - particle_x_in[j]
                if wp.dot(d, d) < r2max:
                    if count < capacity:
                        neighbor_list_out[i, count] = j
                        count += 1
                    else:
                        wp.atomic_add(neighbor_overflow_out, 0, 1)
    neighbor_count_out[i] = count


# The rows of ``build_neighbor_list`` in ascending order (each entry goes to its rank), whatever order the grid
# visited its cells in: the sums over a row are then the same in every world of a batch and on every run.
@wp.kernel(module=DISCRETE_MODULE)
def sort_neighbor_rows(
    # State in:
    neighbor_list_in: wp.array2d(dtype=int),
    neighbor_count_in: wp.array(dtype=int),
    # Out:
    neighbor_list_out: wp.array2d(dtype=int),
):
    i = wp.tid()
    count = neighbor_count_in[i]
    for a in range(count):
        key = neighbor_list_in[i, a]
        rank = int(0)
        for b in range(count):
            if neighbor_list_in[i, b] < key:
                rank += 1
        neighbor_list_out[i, rank] = key
