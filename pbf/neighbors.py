"""The neighbour search of a step (paper Alg. 1 line 3): a uniform cell grid over the model's domain, rebuilt by
counting sort every step, queried into fixed-capacity rows (kernels/neighbors.py says how)."""

from __future__ import annotations

import numpy as np
import warp as wp

from hemosuction import kernels as K

from .model import Model

MAX_DENSE_CELLS = 1 << 22
"""Largest dense cell table (cells of every world); a larger domain is hashed into a table of about 2 slots a
particle."""


class NeighborGrid:
    """Cells of side = the search radius over the domain, one block of cells per world, and the buffers of a build.

    On a GPU several threads share a particle's query (9 runs of cells, or 27 cells when hashed) and its row sort
    (32), which shortens the serial chain of each thread where a small scene leaves most of the GPU idle; on the CPU
    one thread does a whole row.
    """

    def __init__(self, *, domain_min, domain_max, search_radius: float, particle_count: int,
                 particles_per_world: int, max_neighbors: int, device):
        n = int(particle_count)
        self.device = wp.get_device(device)
        dev = self.device
        self.particle_count = n
        self.particles_per_world = int(particles_per_world)
        self.search_radius = float(search_radius)
        r = self.search_radius
        extent = np.asarray(domain_max, float) - np.asarray(domain_min, float)
        dims = [max(1, int(np.ceil(e / r))) for e in extent]
        worlds = -(-n // self.particles_per_world)
        dense = worlds * int(np.prod(dims, dtype=np.int64))
        self.hashed = dense > MAX_DENSE_CELLS
        """Whether the table is hashed (the domain has more cells than ``MAX_DENSE_CELLS``)."""
        self.table_size = max(1024, 1 << int(np.ceil(np.log2(2 * n)))) if self.hashed else dense
        self.dims = wp.vec3i(*dims)
        self.origin = wp.vec3(*[float(v) for v in domain_min])
        self.inv_cell = 1.0 / r
        self.cell_count = wp.zeros(self.table_size, dtype=int, device=dev)
        self.cell_start = wp.zeros(self.table_size, dtype=int, device=dev)
        self.cell_particles = wp.zeros(n, dtype=int, device=dev)
        """Active particles sorted by cell; cell k holds [cell_start[k], cell_start[k] + cell_count[k])."""
        self.particle_cell = wp.zeros(n, dtype=int, device=dev)
        self.particle_rank = wp.zeros(n, dtype=int, device=dev)
        self.found_count = wp.zeros(n, dtype=int, device=dev)
        self.found = wp.zeros((n, int(max_neighbors)), dtype=int, device=dev)
        """Neighbour rows in the order the threads found them, before sorting (shared by every step: each step sorts
        it into its own list right away)."""
        gpu = dev.is_cuda
        self.query_threads = (27 if self.hashed else 9) if gpu else 1
        self.sort_threads = 32 if gpu else 1

    @classmethod
    def for_model(cls, model: Model) -> "NeighborGrid":
        """The grid over a model's domain at its search radius."""
        p = model.params
        return cls(domain_min=model.domain_min, domain_max=model.domain_max, search_radius=p.search_radius,
                   particle_count=model.particle_count, particles_per_world=model.particles_per_world,
                   max_neighbors=p.max_neighbors, device=model.device)

    def build(self, particle_x: wp.array, particle_status: wp.array, neighbor_list: wp.array,
              neighbor_count: wp.array, neighbor_overflow: wp.array, plan=None) -> None:
        """The sorted neighbour rows of every active particle into ``neighbor_list`` / ``neighbor_count``; entries
        past a row's capacity are added to ``neighbor_overflow``. With ``plan`` (a ``pbf.threaded.StepPlan``) the
        launches are recorded into it, not run."""
        n = self.particle_count
        dev = self.device
        if plan is not None:
            launch, call = plan.launch, plan.call
        else:
            def launch(kernel, dim, inputs, outputs):
                wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev, record_tape=False)

            def call(fn):
                fn()
        grid = [self.origin, self.inv_cell, self.dims, self.table_size, int(self.hashed), self.particles_per_world]
        # One thread a row keeps the row sorted as it goes, straight into the step's list; several need a sort pass.
        in_place = self.query_threads == 1
        count, rows = (neighbor_count, neighbor_list) if in_place else (self.found_count, self.found)
        call(self.cell_count.zero_)
        launch(K.bin_particles, n, [*grid, particle_x, particle_status],
               [self.cell_count, self.particle_cell, self.particle_rank, count])
        call(lambda: wp.utils.array_scan(self.cell_count, self.cell_start, inclusive=False))
        launch(K.scatter_particles, n, [self.cell_start, self.particle_cell, self.particle_rank],
               [self.cell_particles])
        # (Split over CPU threads, two rows that overflow at once may count one entry for two in the overflow
        # counter, never none: it still says that something overflowed.)
        launch(K.find_neighbors, (n, self.query_threads),
               [0, *grid, self.search_radius, self.query_threads, int(in_place), particle_x, self.particle_cell,
                self.cell_start, self.cell_count, self.cell_particles], [count, rows, neighbor_overflow])
        if in_place:
            return
        launch(K.sort_neighbor_rows, (n, self.sort_threads), [self.sort_threads, self.found_count, self.found],
               [neighbor_list, neighbor_count, neighbor_overflow])


class NeighborCache:
    """The neighbour rows one step of a horizon keeps from one pass to the next (``SimParams.neighbor_skin``).

    A horizon's step t sees nearly the same particles, at nearly the same places, in every iteration of the MPC (the
    same start, a slightly changed nozzle path). So the step keeps the rows it found within the search radius r plus
    the skin s, with where the particles were and which were active, and each pass takes its rows from them
    (``rows``): ``check_kept_neighbors`` raises ``stale`` if a particle active now was not active then or has moved
    more than s / 2 since; if raised, the rows are found again (``wp.capture_if``, so inside a captured graph too);
    then ``filter_kept_neighbors`` keeps the pairs within r, in order. The step's rows are therefore exactly those of
    ``NeighborGrid.build`` at r, whichever way they came (tested); only the work differs. Kept rows hold at most
    ``max_neighbors`` entries, like every row: what does not fit is counted in the step's overflow.
    """

    def __init__(self, grid: NeighborGrid, search_radius: float, skin: float, max_neighbors: int,
                 filtered: tuple[wp.array, wp.array] | None = None):
        n = grid.particle_count
        dev = grid.device
        self.grid = grid
        """The search at r + s (shared by every step's cache: the steps run one after the other)."""
        self.search_radius = float(search_radius)
        self.half_skin = 0.5 * float(skin)
        self.kept_list = wp.zeros((n, int(max_neighbors)), dtype=int, device=dev)
        """The kept rows: every active particle within r + s when they were found, in ascending order."""
        self.kept_count = wp.zeros(n, dtype=int, device=dev)
        self.kept_x = wp.zeros(n, dtype=wp.vec3, device=dev)
        """Where the particles were when the rows were found [cm]."""
        self.kept_status = wp.zeros(n, dtype=int, device=dev)
        """Their status then (kernels/common.py)."""
        self.stale = wp.ones(1, dtype=int, device=dev)
        """1 when the kept rows must be found again before use (nothing is kept yet)."""
        self.builds = wp.zeros(1, dtype=int, device=dev)
        """How many times the rows were found (a statistic: ``bench mpc`` reports it per pass)."""
        if grid.query_threads > 1 and filtered is None:
            filtered = (wp.zeros(n, dtype=int, device=dev), wp.zeros((n, int(max_neighbors)), dtype=int, device=dev))
        self.filtered_count, self.filtered = filtered if filtered is not None else (None, None)
        """The filter's unsorted rows where several threads share a row (a GPU; may be shared by the caches of
        steps that run one after the other)."""

    @property
    def device(self):
        return self.grid.device

    def _find(self, particle_x: wp.array, particle_status: wp.array, neighbor_overflow: wp.array) -> None:
        dev = self.device
        self.grid.build(particle_x, particle_status, self.kept_list, self.kept_count, neighbor_overflow)
        wp.launch(K.keep_neighbor_positions, dim=self.grid.particle_count, inputs=[particle_x, particle_status],
                  outputs=[self.kept_x, self.kept_status, self.stale, self.builds], device=dev, record_tape=False)

    def rows(self, particle_x: wp.array, particle_status: wp.array, neighbor_list: wp.array,
             neighbor_count: wp.array, neighbor_overflow: wp.array) -> None:
        """The step's sorted rows at r into ``neighbor_list`` / ``neighbor_count``, from the kept ones (found again
        first if they no longer hold every pair)."""
        dev = self.device
        g = self.grid
        n = g.particle_count
        # One thread a row keeps the kept order straight into the step's list; several append and sort (the grid's
        # query threads and sort pass, as a fresh search does).
        in_order = g.query_threads == 1
        count, rows = (neighbor_count, neighbor_list) if in_order else (self.filtered_count, self.filtered)
        wp.launch(K.check_kept_neighbors, dim=n, inputs=[self.half_skin, particle_x, particle_status, self.kept_x,
                                                       self.kept_status], outputs=[self.stale, count], device=dev,
                  record_tape=False)
        wp.capture_if(self.stale, on_true=lambda: self._find(particle_x, particle_status, neighbor_overflow))
        wp.launch(K.filter_kept_neighbors, dim=(n, g.query_threads),
                  inputs=[self.search_radius, g.query_threads, int(in_order), particle_x, particle_status,
                          self.kept_list, self.kept_count], outputs=[count, rows], device=dev, record_tape=False)
        if not in_order:
            wp.launch(K.sort_neighbor_rows, dim=(n, g.sort_threads), inputs=[g.sort_threads, count, rows],
                      outputs=[neighbor_list, neighbor_count, neighbor_overflow], device=dev, record_tape=False)

    def forget(self) -> None:
        """Find the rows again at the next use (e.g. after the buffers they index were rearranged)."""
        self.stale.fill_(1)
