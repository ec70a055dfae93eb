"""Per-step neighbour lists from a uniform cell grid built by counting sort (not differentiable: the neighbour set
is a constant of the backward pass, DESIGN §4 rule 2).

The grid is a table of cells of side ≥ the search radius, one block of cells per world, so a query never meets
another world's particles. A domain too large for a dense table is hashed into a smaller one; then cells (and worlds)
can share a slot, and every candidate is still checked for world and distance.

Build, every step: ``bin_particles`` (cell key and rank in its cell, by an atomic count), an exclusive scan of the
counts (cell starts), ``scatter_particles`` (particles sorted by cell). Query: ``find_neighbors`` runs
``threads_per_row`` threads per particle, each over a share of the cells around it, and appends to the particle's
row by an atomic counter; ``sort_neighbor_rows`` then puts each row in ascending order, so that every sum over a row
runs in the same order in every world of a batch, on every run and on every device.

Kept rows (``SimParams.neighbor_skin``): a step of a differentiable horizon keeps the rows it found at the search
radius plus a skin, and each later pass of the same step (the MPC's next iteration) takes its rows from them
(``filter_kept_neighbors``) while ``check_kept_neighbors`` finds them still complete; else they are found again.
"""

import warp as wp

from .common import DISCRETE_MODULE, STATUS_ACTIVE


# The cell of a point, clamped into the grid (clamping keeps neighbours within one cell of each other).
@wp.func(module=DISCRETE_MODULE)
def cell_coord(x: wp.vec3, origin: wp.vec3, inv_cell: float, dims: wp.vec3i) -> wp.vec3i:
    q = (x - origin) * inv_cell
    return wp.vec3i(
        wp.clamp(int(wp.floor(q[0])), 0, dims[0] - 1),
        wp.clamp(int(wp.floor(q[1])), 0, dims[1] - 1),
        wp.clamp(int(wp.floor(q[2])), 0, dims[2] - 1),
    )


# The table slot of a world's cell: its dense index, or (hashed > 0) a spatial hash of it modulo the table size.
@wp.func(module=DISCRETE_MODULE)
def cell_key(world: int, c: wp.vec3i, dims: wp.vec3i, table_size: int, hashed: int) -> int:
    if hashed == 0:
        return ((world * dims[2] + c[2]) * dims[1] + c[1]) * dims[0] + c[0]
    h = (wp.uint32(c[0]) * wp.uint32(73856093)) ^ (wp.uint32(c[1]) * wp.uint32(19349663))
    h = h ^ (wp.uint32(c[2]) * wp.uint32(83492791)) ^ (wp.uint32(world) * wp.uint32(1597334677))
    return int(h % wp.uint32(table_size))


# Counting sort, pass 1, for particle i: its cell and its rank among the cell's particles (the counts are zeroed
# before); also empties its neighbour row for the query.
@wp.func(module=DISCRETE_MODULE)
def bin_particle(
    origin: wp.vec3,
    inv_cell: float,
    dims: wp.vec3i,
    table_size: int,
    hashed: int,
    particles_per_world: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    cell_count_out: wp.array(dtype=int),
    particle_cell_out: wp.array(dtype=int),
    particle_rank_out: wp.array(dtype=int),
    neighbor_found_count_out: wp.array(dtype=int),
    i: int,
):
    neighbor_found_count_out[i] = 0
    if particle_status_in[i] != STATUS_ACTIVE:
        particle_cell_out[i] = -1
        return
    c = cell_coord(particle_x_in[i], origin, inv_cell, dims)
    key = cell_key(i // particles_per_world, c, dims, table_size, hashed)
    particle_cell_out[i] = key
    particle_rank_out[i] = wp.atomic_add(cell_count_out, key, 1)


# Counting sort, pass 1 (``bin_particle``) over every particle; the counts are zeroed before the launch.
@wp.kernel(module=DISCRETE_MODULE)
def bin_particles(
    # Model:
    origin: wp.vec3,
    inv_cell: float,
    dims: wp.vec3i,
    table_size: int,
    hashed: int,
    particles_per_world: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    cell_count_out: wp.array(dtype=int),
    particle_cell_out: wp.array(dtype=int),
    particle_rank_out: wp.array(dtype=int),
    neighbor_found_count_out: wp.array(dtype=int),
):
    bin_particle(origin, inv_cell, dims, table_size, hashed, particles_per_world, particle_x_in, particle_status_in,
                 cell_count_out, particle_cell_out, particle_rank_out, neighbor_found_count_out, wp.tid())


# Counting sort, pass 3 (after the scan of the counts): active particle i into its cell's range.
@wp.func(module=DISCRETE_MODULE)
def scatter_particle(
    cell_start_in: wp.array(dtype=int),
    particle_cell_in: wp.array(dtype=int),
    particle_rank_in: wp.array(dtype=int),
    cell_particles_out: wp.array(dtype=int),
    i: int,
):
    key = particle_cell_in[i]
    if key >= 0:
        cell_particles_out[cell_start_in[key] + particle_rank_in[i]] = i


# Counting sort, pass 3 (``scatter_particle``) over every particle.
@wp.kernel(module=DISCRETE_MODULE)
def scatter_particles(
    # State in:
    cell_start_in: wp.array(dtype=int),
    particle_cell_in: wp.array(dtype=int),
    particle_rank_in: wp.array(dtype=int),
    # Out:
    cell_particles_out: wp.array(dtype=int),
):
    scatter_particle(cell_start_in, particle_cell_in, particle_rank_in, cell_particles_out, wp.tid())


# FindNeighboringParticles (paper Alg. 1, line 3): every active particle of the same world within the search
# radius, itself excluded. The 27 cells around particle i are scanned as 9 runs of 3 x-adjacent cells, which are
# adjacent in a dense table (27 single cells in a hashed one, where the world of each candidate is checked too);
# thread (i, t) takes runs t, t + T, ... (T = threads_per_row) and appends what it finds to row i. Entries past
# the row's capacity are counted by ``sort_neighbor_rows``. With ``sort_in_place`` (one thread a row, the CPU) the
# thread keeps its row sorted as it goes (insertion: the rows arrive nearly sorted, cell by cell) and writes the
# final count and the overflow itself, so no sort pass is needed.
@wp.func(module=DISCRETE_MODULE)
def find_neighbor_row(
    origin: wp.vec3,
    inv_cell: float,
    dims: wp.vec3i,
    table_size: int,
    hashed: int,
    particles_per_world: int,
    search_radius: float,
    threads_per_row: int,
    sort_in_place: int,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_cell_in: wp.array(dtype=int),
    cell_start_in: wp.array(dtype=int),
    cell_count_in: wp.array(dtype=int),
    cell_particles_in: wp.array(dtype=int),
    neighbor_found_count_out: wp.array(dtype=int),
    neighbor_found_out: wp.array2d(dtype=int),
    neighbor_overflow_out: wp.array(dtype=int),
    i: int,
    t: int,
):
    if particle_cell_in[i] < 0:
        return
    world = i // particles_per_world
    xi = particle_x_in[i]
    c = cell_coord(xi, origin, inv_cell, dims)
    capacity = neighbor_found_out.shape[1]
    r2max = search_radius * search_radius
    runs = 9
    if hashed != 0:
        runs = 27
    for o in range(t, runs, threads_per_row):
        x0 = wp.max(c[0] - 1, 0)
        x1 = wp.min(c[0] + 1, dims[0] - 1)
        cy = c[1] + o % 3 - 1
        cz = c[2] + (o // 3) % 3 - 1
        if hashed != 0:
            x0 = c[0] + o // 9 - 1
            x1 = x0
        if x0 < 0 or x1 >= dims[0] or cy < 0 or cz < 0 or cy >= dims[1] or cz >= dims[2]:
            continue
        k0 = cell_key(world, wp.vec3i(x0, cy, cz), dims, table_size, hashed)
        k1 = cell_key(world, wp.vec3i(x1, cy, cz), dims, table_size, hashed)
        for s in range(cell_start_in[k0], cell_start_in[k1] + cell_count_in[k1]):
            j = cell_particles_in[s]
            if j != i and (hashed == 0 or j // particles_per_world == world):
                d = xi - particle_x_in[j]
                if wp.dot(d, d) < r2max:
                    slot = wp.atomic_add(neighbor_found_count_out, i, 1)
                    if slot < capacity:
                        if sort_in_place != 0:
                            while slot > 0 and neighbor_found_out[i, slot - 1] > j:
                                neighbor_found_out[i, slot] = neighbor_found_out[i, slot - 1]
                                slot -= 1
                        neighbor_found_out[i, slot] = j
    if sort_in_place != 0:
        found = neighbor_found_count_out[i]
        if found > capacity:
            neighbor_found_count_out[i] = capacity
            wp.atomic_add(neighbor_overflow_out, 0, found - capacity)


# FindNeighboringParticles (``find_neighbor_row``) with ``threads_per_row`` threads a particle.
@wp.kernel(module=DISCRETE_MODULE)
def find_neighbors(
    # Range:
    first: int,
    # Model:
    origin: wp.vec3,
    inv_cell: float,
    dims: wp.vec3i,
    table_size: int,
    hashed: int,
    particles_per_world: int,
    search_radius: float,
    threads_per_row: int,
    sort_in_place: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_cell_in: wp.array(dtype=int),
    cell_start_in: wp.array(dtype=int),
    cell_count_in: wp.array(dtype=int),
    cell_particles_in: wp.array(dtype=int),
    # Out:
    neighbor_found_count_out: wp.array(dtype=int),
    neighbor_found_out: wp.array2d(dtype=int),
    neighbor_overflow_out: wp.array(dtype=int),
):
    row, t = wp.tid()
    i = first + row
    find_neighbor_row(origin, inv_cell, dims, table_size, hashed, particles_per_world, search_radius, threads_per_row, sort_in_place, particle_x_in, particle_cell_in, cell_start_in, cell_count_in, cell_particles_in, neighbor_found_count_out, neighbor_found_out, neighbor_overflow_out, i, t)


# The rows of ``find_neighbors`` in ascending order (each entry goes to its rank), whatever order the threads
# appended them in; thread (i, t) ranks entries t, t + T, ... of row i. Entries past the capacity are counted.
@wp.kernel(module=DISCRETE_MODULE)
def sort_neighbor_rows(
    # Model:
    threads_per_row: int,
    # State in:
    neighbor_found_count_in: wp.array(dtype=int),
    neighbor_found_in: wp.array2d(dtype=int),
    # Out:
    neighbor_list_out: wp.array2d(dtype=int),
    neighbor_count_out: wp.array(dtype=int),
    neighbor_overflow_out: wp.array(dtype=int),
):
    i, t = wp.tid()
    found = neighbor_found_count_in[i]
    count = wp.min(found, neighbor_list_out.shape[1])
    if t == 0:
        neighbor_count_out[i] = count
        if found > count:
            wp.atomic_add(neighbor_overflow_out, 0, found - count)
    for a in range(t, count, threads_per_row):
        key = neighbor_found_in[i, a]
        rank = int(0)
        for b in range(count):
            if neighbor_found_in[i, b] < key:
                rank += 1
        neighbor_list_out[i, rank] = key


# The rows a step of a horizon keeps from one pass to the next (``SimParams.neighbor_skin``, pbf.NeighborCache) hold
# every pair within r + s of where they were found (r: the search radius, s: the skin). They still hold every pair
# within r now if every particle active now was active then and none has moved more than s / 2 since (two particles
# within r now were within r + s then). Otherwise ``stale_out[0]`` is raised (never lowered here); a position that
# is not finite raises it too. Also empties each particle's row for ``filter_kept_neighbors``' appends.
@wp.kernel(module=DISCRETE_MODULE)
def check_kept_neighbors(
    # Model:
    half_skin: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    kept_x_in: wp.array(dtype=wp.vec3),
    kept_status_in: wp.array(dtype=int),
    # Out:
    stale_out: wp.array(dtype=int),
    neighbor_found_count_out: wp.array(dtype=int),
):
    i = wp.tid()
    neighbor_found_count_out[i] = 0
    if particle_status_in[i] == STATUS_ACTIVE:
        d = particle_x_in[i] - kept_x_in[i]
        if kept_status_in[i] != STATUS_ACTIVE or not (wp.dot(d, d) <= half_skin * half_skin):
            stale_out[0] = 1


# FindNeighboringParticles (paper Alg. 1, line 3) from the kept rows: the candidates j of row i that are active and
# within the search radius now. Thread (i, t) takes candidates t, t + T, ... (T = threads_per_row) and appends them
# to row i by an atomic counter, for ``sort_neighbor_rows``; with ``in_order`` (one thread a row, the CPU) it keeps
# the kept (ascending) order and writes the count itself. With the test of ``check_kept_neighbors`` passed, each row
# is the one ``find_neighbors`` (and ``sort_neighbor_rows``) would give: the same pairs (the same distance test, the
# same float arithmetic) in the same order.
@wp.kernel(module=DISCRETE_MODULE)
def filter_kept_neighbors(
    # Model:
    search_radius: float,
    threads_per_row: int,
    in_order: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    kept_list_in: wp.array2d(dtype=int),
    kept_count_in: wp.array(dtype=int),
    # Out:
    neighbor_found_count_out: wp.array(dtype=int),
    neighbor_found_out: wp.array2d(dtype=int),
):
    i, t = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    xi = particle_x_in[i]
    r2max = search_radius * search_radius
    count = int(0)
    for a in range(t, kept_count_in[i], threads_per_row):
        j = kept_list_in[i, a]
        if particle_status_in[j] == STATUS_ACTIVE:
            d = xi - particle_x_in[j]
            if wp.dot(d, d) < r2max:
                if in_order != 0:
                    neighbor_found_out[i, count] = j
                    count += 1
                else:
                    neighbor_found_out[i, wp.atomic_add(neighbor_found_count_out, i, 1)] = j
    if in_order != 0:
        neighbor_found_count_out[i] = count


# The kept rows were found again: keep where the particles are and which are active, lower the stale flag, and count
# the search (a statistic: ``NeighborCache.builds``).
@wp.kernel(module=DISCRETE_MODULE)
def keep_neighbor_positions(
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    kept_x_out: wp.array(dtype=wp.vec3),
    kept_status_out: wp.array(dtype=int),
    stale_out: wp.array(dtype=int),
    builds_out: wp.array(dtype=int),
):
    i = wp.tid()
    kept_x_out[i] = particle_x_in[i]
    kept_status_out[i] = particle_status_in[i]
    if i == 0:
        stale_out[0] = 0
        builds_out[0] = builds_out[0] + 1
