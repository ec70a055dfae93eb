"""Algorithm 1 of the paper: the position-based fluid step with the suction model.

``SolverPBF.step(state_in, state_out, control, dt)`` never writes ``state_in``; every intermediate of a step lives in
a ``StepScratch`` with a fresh array for each solver iteration, so that a ``wp.Tape`` can record any number of steps
as long as each recorded step has its own scratch (DESIGN §4 rules 1–3). A recorded step is told its tape
(``step(…, scratch=…, tape=…)``, as ``pbf.Rollout`` does): the hand-written adjoints of the neighbour sums and the
wall projection are recorded on it with ``Tape.record_func`` (Warp has no public way to find the tape that is
recording, and these adjoints are not Warp's generated ones).

The order inside a step follows the authors' code (DESIGN §3, §3b):

    emit → predict (gravity) → boundaries → neighbour list → iterations (λ, Δx) → suction → boundaries → velocities

With ``SimParams.suction_each_iteration`` the suction and the boundaries run inside every iteration, as Alg. 1
prints them.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from hemosuction import kernels as K

from .arena import Arena, ArenaLayout, stacked
from .model import Control, Model, State
from .neighbors import MAX_DENSE_CELLS, NeighborCache, NeighborGrid


def _scratch_spec(model: Model) -> list[tuple[str, int | None, type, bool]]:
    """The float arrays of a step's scratch: (attribute, copies (None: one array, k: a list of k), dtype,
    accumulator). Accumulators are the sums kernels add into; they are zeroed before every step. The density sums
    have a column per thread a row (kernels/density.py, PARTIALS), the rest one value a particle."""
    params = model.params
    iters = max(params.iterations, 0)
    each = iters if params.suction_each_iteration else 0
    viscous = params.xsph_viscosity != 0.0 or params.vorticity_epsilon != 0.0
    vec, scalar = wp.vec3, float
    spec = [
        ("density", iters, scalar, True),
        ("grad_self", iters, vec, True),
        ("grad_sq", iters, scalar, True),
        ("delta", iters, vec, True),
        ("particle_x_emit", None, vec, False),
        ("particle_v_emit", None, vec, False),
        ("particle_x_pred", None, vec, False),
        ("particle_x_bound", None, vec, False),
        ("lam", iters, scalar, False),
        ("particle_x_iter", iters, vec, False),
        ("particle_x_iter_suction", each, vec, False),
        ("particle_x_iter_bound", each, vec, False),
        ("particle_x_suction", None, vec, False),
        ("particle_x_final", None, vec, False),
    ]
    if viscous:
        spec += [("xsph", None, vec, True), ("omega", None, vec, True), ("eta", None, vec, True),
                 ("particle_v_raw", None, vec, False)]
    if params.cohesion != 0.0:
        spec += [("fluid_density", None, scalar, True), ("surface_normal", None, vec, True),
                 ("surface_force", None, vec, True), ("particle_x_surface", None, vec, False)]
    if model.adhesion_stage:
        spec += [("particle_x_adhesion", None, vec, False)]
    return spec


def _scratch_shape(name: str, n: int, partials: int) -> tuple[int, ...]:
    """Shape of a scratch array: the density sums keep ``partials`` partial sums a particle (one a thread)."""
    return (n, partials) if name in ("density", "grad_self", "grad_sq", "delta") else (n,)


def sum_threads(device) -> int:
    """Threads a particle's neighbour sums are split over on ``device`` (kernels/density.py, PARTIALS): on a GPU they
    shorten each thread's serial chain where a small scene leaves most of the GPU idle; on the CPU one thread a
    row."""
    return K.PARTIALS if wp.get_device(device).is_cuda else 1


class StepScratch:
    """Every intermediate array of one step: neighbour list, predicted positions, one set per iteration.

    The float arrays are views into two arenas, one for the accumulators and one for the rest, so that zeroing the
    accumulators (every step) and the gradients (every backward pass) is one memset each. A rollout passes arenas
    shared by all its steps and zeroes them itself; a scratch made alone owns its arenas. ``partials``: the partial
    sums a particle of each density sum (the solver's ``sum_threads``; default: the device's, ``sum_threads``).
    """

    def __init__(self, model: Model, requires_grad: bool, arena: Arena | None = None,
                 accumulators: Arena | None = None, neighbor_cache: NeighborCache | None = None,
                 partials: int | None = None):
        n = model.particle_count
        p = model.params
        dev = model.device
        iters = max(p.iterations, 0)
        self.requires_grad = requires_grad
        self.partials = sum_threads(dev) if partials is None else int(partials)
        """Partial sums a particle of each density sum: the most threads a row its solver may split them over."""
        spec = _scratch_spec(model)
        self.owns_accumulators = accumulators is None
        if arena is None or accumulators is None:
            main_layout, acc_layout = StepScratch.layout(model, partials=self.partials)
            arena = arena or Arena(main_layout.nbytes, dev, requires_grad)
            accumulators = accumulators or Arena(acc_layout.nbytes, dev, requires_grad)
        self.arena = arena
        """Where the scratch's float arrays live (with their gradients)."""
        self.accumulators = accumulators
        """Where the scratch's accumulators live (zeroed before each step by their owner)."""
        self.xsph = self.omega = self.eta = self.particle_v_raw = None
        self.fluid_density = self.surface_normal = self.surface_force = self.particle_x_surface = None
        self.particle_x_adhesion = None
        for name, copies, dtype, acc in spec:
            src = accumulators if acc else arena
            shape = _scratch_shape(name, n, self.partials)
            if copies is None:
                setattr(self, name, src.array(shape, dtype))
            else:
                setattr(self, name, [src.array(shape, dtype) for _ in range(copies)])

        self.neighbor_list = wp.zeros((n, p.max_neighbors), dtype=int, device=dev)
        """Neighbour indices of each particle in ascending order, shape [particle_count, max_neighbors]."""
        self.neighbor_count = wp.zeros(n, dtype=int, device=dev)
        """Neighbours in each row, shape [particle_count]."""
        self.neighbor_overflow = wp.zeros(1, dtype=int, device=dev)
        """Neighbours that did not fit a row, summed over every step this scratch served (0 unless max_neighbors
        is too small), shape [1]."""
        self.neighbor_cache = neighbor_cache
        """The rows this step keeps from one pass to the next (``SimParams.neighbor_skin``; a horizon's steps have
        one), or None: the step finds its rows afresh every time."""
        self.particle_status_emit = wp.zeros(n, dtype=int, device=dev)
        passes = 2 + (iters if p.suction_each_iteration else 0)
        grid = model.walls is not None
        self.contact_kind = [wp.zeros((n, K.CONTACT_SLOTS), dtype=int, device=dev) for _ in range(passes)]
        """What each particle's projections of a boundary pass are (kernels/boundary.py CONTACT_*), per pass."""
        self.contact_face = [wp.zeros((n, K.CONTACT_SLOTS), dtype=int, device=dev) for _ in range(passes)] \
            if not grid else None
        """Faces each particle is projected onto, per boundary pass of the step (-1: none; ``walls="mesh"``)."""
        self.contact_normal = [wp.zeros((n, K.CONTACT_SLOTS), dtype=wp.vec3, device=dev) for _ in range(passes)] \
            if grid else None
        """Normals of each particle's projections, per boundary pass (``walls="sdf"``)."""
        self.contact_point = [wp.zeros((n, K.CROSSING_SLOTS), dtype=wp.vec3, device=dev) for _ in range(passes)] \
            if grid else None
        """Where a particle's path crossed the surface (its first and second crossing), per boundary pass
        (``walls="sdf"``)."""
        self._next_contact = 0

    @staticmethod
    def layout(model: Model, main: ArenaLayout | None = None, accumulators: ArenaLayout | None = None,
               partials: int | None = None) -> tuple[ArenaLayout, ArenaLayout]:
        """Add one scratch's arrays to the layouts of a main arena and an accumulator arena (new ones if None)."""
        main = main or ArenaLayout()
        accumulators = accumulators or ArenaLayout()
        partials = sum_threads(model.device) if partials is None else int(partials)
        for name, copies, dtype, acc in _scratch_spec(model):
            for _ in range(1 if copies is None else copies):
                (accumulators if acc else main).add(_scratch_shape(name, model.particle_count, partials), dtype)
        return main, accumulators

    def reset(self, run=None) -> None:
        """Zero the accumulators if this scratch owns them (else its owner does); the overflow counter keeps
        counting. ``run``: what runs the zeroing (a ``StepPlan``'s ``call``, which records it), default: now."""
        if self.owns_accumulators:
            (run or (lambda fn: fn()))(self.accumulators.zero_)
        self._next_contact = 0

    def next_contacts(self) -> list[wp.array]:
        """The contact arrays of the step's next boundary pass: (face, kind) for the mesh, (kind, normal, point)
        for the distance grid."""
        k = self._next_contact
        self._next_contact += 1
        if self.contact_face is not None:
            return [self.contact_face[k], self.contact_kind[k]]
        return [self.contact_kind[k], self.contact_normal[k], self.contact_point[k]]


def adhesion_strength(d, h: float) -> np.ndarray:
    """G(d) of kernels/surface.py (Akinci et al.'s adhesion spline A integrated over a wall plane at distance d [cm]),
    in float64 by a 4 000-point midpoint rule: 2π d ∫_{max(d, h/2)}^{h} A(ρ) dρ for 0 < d < h, else 0."""
    d = np.atleast_1d(np.asarray(d, dtype=float))
    out = np.zeros_like(d)
    for k, dk in enumerate(d):
        if not 0.0 < dk < h:
            continue
        a = max(dk, 0.5 * h)
        rho = a + (np.arange(4000) + 0.5) * (h - a) / 4000
        spline = 0.007 / h**3.25 * np.maximum(-4.0 * rho * rho / h + 6.0 * rho - 2.0 * h, 0.0) ** 0.25
        out[k] = 2.0 * math.pi * dk * spline.sum() * (h - a) / 4000
    return out


def adhesion_profile(particle_radius: float, kernel_radius: float, samples: int) -> np.ndarray:
    """The table kernels/surface.py reads: G(d) / G(r) at d = k h / (samples − 1)."""
    d = np.linspace(0.0, kernel_radius, samples)
    return adhesion_strength(d, kernel_radius) / adhesion_strength(particle_radius, kernel_radius)[0]


def block_step_problems(model: Model, neighbors: NeighborGrid) -> list[str]:
    """What keeps ``model`` from running its step in one block a world (``SimParams.step_block``): the options with
    stages the block does not run, each named as the field to change; empty if nothing does."""
    p = model.params
    problems = {
        "the wall distance grid (SimParams.walls = 'sdf', or 'auto' where the grid fits; this model meets its walls "
        "with the mesh)": model.walls is None,
        "at least one solver iteration (SimParams.iterations = 0)": p.iterations < 1,
        f"a dense neighbour table (this domain has more cells than {MAX_DENSE_CELLS} for its worlds)": neighbors.hashed,
        f"SimParams.neighbor_skin = 0 (it is {p.neighbor_skin:g}: the kept rows are a stage of their own)":
            p.neighbor_skin > 0.0,
        "SimParams.suction_each_iteration = False": p.suction_each_iteration,
        f"SimParams.xsph_viscosity = 0 (it is {p.xsph_viscosity:g})": p.xsph_viscosity != 0.0,
        f"SimParams.vorticity_epsilon = 0 (it is {p.vorticity_epsilon:g})": p.vorticity_epsilon != 0.0,
        f"SimParams.cohesion = 0 (it is {p.cohesion:g})": p.cohesion != 0.0,
        f"SimParams.adhesion = 0 (it is {p.adhesion:g})": model.adhesion_stage,
    }
    return [what for what, present in problems.items() if present]


class SolverPBF:
    """Position-based fluids with the suction displacement (paper Alg. 1)."""

    def __init__(self, model: Model):
        self.model = model
        p = model.params
        self.neighbors = NeighborGrid.for_model(model)
        """The neighbour search (a cell grid rebuilt every step)."""
        self._wide_neighbors: NeighborGrid | None = None
        self._filtered: tuple[wp.array, wp.array] | None = None  # the kept rows' filter buffers (GPU), shared
        self.sum_threads = sum_threads(model.device)
        """Threads a particle's neighbour sums are split over (``sum_threads``; a scratch holds one partial sum a
        thread, so set it before the scratch is made)."""
        self.block_dim = int(p.step_block)
        """Threads of the block a world's step runs in (``SimParams.step_block``), or 0: the staged step."""
        if self.block_dim:
            missing = block_step_problems(model, self.neighbors)
            if missing:
                raise ValueError(f"SimParams.step_block = {self.block_dim}: the one-block step needs "
                                 + "; ".join(missing))
            self.sum_threads = 1  # the block sums a row in one thread
        # Where the block's backward pass puts the gradients of a start that has none (never read); made here, not
        # in the backward pass, which a CUDA graph may be capturing.
        self._spare_grads = [wp.zeros(model.particle_count, dtype=wp.vec3, device=model.device)
                             for _ in range(2)] if self.block_dim else None
        self._block = None  # the model's constants for the one-block step (kernels.BlockModel), made at first use
        self._recording = False  # True while step() only records the staged step's adjoints (the block ran it)
        self._tape: wp.Tape | None = None  # the tape they are recorded on, meanwhile
        self._plan = None  # the pbf.threaded.StepPlan that step() records its launches into instead (plan_step)
        self._scratch: StepScratch | None = None
        self.adhesion_profile = None
        """G(d) / G(r) over 0 ≤ d ≤ h, the adhesion's table (kernels/surface.py), when the model has the adhesion
        stage (``Model.adhesion_stage``: ``SimParams.adhesion`` ≠ 0 when it was built)."""
        if model.adhesion_stage:
            if model.walls is None:
                raise ValueError(
                    "SimParams.adhesion needs the wall distance grid (SimParams.walls='sdf', or 'auto' where the "
                    "grid fits), and this model meets its walls with the mesh query")
            self.adhesion_profile = wp.array(
                adhesion_profile(p.particle_radius, p.kernel_radius, K.surface.ADHESION_TABLE).astype(np.float32),
                dtype=float, device=model.device)

    def make_scratch(self, requires_grad: bool, arena: Arena | None = None,
                     accumulators: Arena | None = None, keep_neighbors: bool = False) -> StepScratch:
        """The intermediates of one step (a recorded horizon needs one per step); see ``StepScratch``. With
        ``keep_neighbors`` (and ``SimParams.neighbor_skin`` > 0) the step keeps its neighbour rows from one pass to
        the next (``NeighborCache``): for a step that is run again and again from nearly the same state, as each
        step of the MPC's horizon is."""
        cache = None
        skin = self.model.params.neighbor_skin
        if keep_neighbors and skin > 0.0:
            grid = self._kept_grid()
            if grid.query_threads > 1 and self._filtered is None:
                n, k = self.model.particle_count, self.model.params.max_neighbors
                self._filtered = (wp.zeros(n, dtype=int, device=self.model.device),
                                  wp.zeros((n, k), dtype=int, device=self.model.device))
            cache = NeighborCache(grid, self.model.params.search_radius, skin, self.model.params.max_neighbors,
                                  self._filtered)
        return StepScratch(self.model, requires_grad, arena, accumulators, cache, partials=self.sum_threads)

    def _kept_grid(self) -> NeighborGrid:
        """The search at the search radius plus the skin, shared by every kept row of this solver's steps."""
        if self._wide_neighbors is None:
            m, p = self.model, self.model.params
            self._wide_neighbors = NeighborGrid(
                domain_min=m.domain_min, domain_max=m.domain_max, search_radius=p.search_radius + p.neighbor_skin,
                particle_count=m.particle_count, particles_per_world=m.particles_per_world,
                max_neighbors=p.max_neighbors, device=m.device)
        return self._wide_neighbors

    def _launch(self, kernel, inputs, outputs, record: bool = True, dim=None):
        dim = self.model.particle_count if dim is None else dim
        if self._plan is not None:
            self._plan.launch(kernel, dim, inputs, outputs)
            return
        if self._recording:  # the block ran the step: record what the staged step's launch would (its adjoint)
            if record:
                self._tape.record_launch(kernel, dim, 0, inputs, outputs, self.model.device)
            return
        wp.launch(
            kernel,
            dim=dim,
            inputs=inputs,
            outputs=outputs,
            device=self.model.device,
            record_tape=record,
        )

    def find_neighbors(self, particle_x: wp.array, status: wp.array, scratch: StepScratch) -> None:
        """FindNeighboringParticles (Alg. 1 line 3) into the scratch's neighbour list, afresh or from the rows the
        step keeps (``StepScratch.neighbor_cache``: the same rows); not recorded on a tape."""
        if self._recording:
            return
        rows = [particle_x, status, scratch.neighbor_list, scratch.neighbor_count, scratch.neighbor_overflow]
        if scratch.neighbor_cache is not None:
            if self._plan is not None:
                raise ValueError("SolverPBF.plan_step: a step that keeps its neighbour rows cannot be planned")
            scratch.neighbor_cache.rows(*rows)
        else:
            self.neighbors.build(*rows, plan=self._plan)

    def _boundaries(self, x_prev: wp.array, x_in: wp.array, status: wp.array, x_out: wp.array,
                    ws: StepScratch, tape: wp.Tape | None) -> None:
        """computeBoundaryCollision (Alg. 1 line 9): the contacts and the projected positions in one launch
        (kernels/boundary.py: on the distance grid, or on the mesh); on a tape, the adjoint of the projections
        (``apply_wall_contacts_backward`` for the frictionless grid walls with the cell normals, else Warp's
        generated adjoint of ``apply_wall_contacts`` / ``apply_contacts``)."""
        m = self.model
        p = m.params
        contacts = ws.next_contacts()
        lo, hi = wp.vec3(*m.domain_min), wp.vec3(*m.domain_max)
        if m.walls is not None:
            g = m.walls
            walls = [g.sdf, wp.vec3(*g.origin), g.cell, p.particle_radius, lo, hi, p.wall_friction,
                     int(p.wall_normals == "smooth")]
            find, find_inputs = K.find_wall_contacts, [0, *walls, p.wall_pushes, x_prev, x_in, status]
            apply, inputs = K.apply_wall_contacts, [*walls, x_prev, x_in, status, *contacts]
        else:
            find = K.find_contacts
            find_inputs = [0, m.mesh.id, m.mesh_points, m.mesh_indices, p.particle_radius, p.boundary_query_distance,
                           lo, hi, p.wall_pushes, x_prev, x_in, status]
            apply, inputs = K.apply_contacts, [m.mesh_points, m.mesh_indices, p.particle_radius, lo, hi, x_in,
                                               status, *contacts]
        self._launch(find, find_inputs, [*contacts, x_out], False)
        if tape is None or not x_in.requires_grad:
            return
        if m.walls is not None and p.wall_friction == 0.0 and p.wall_normals == "cell":

            def backward():  # the frictionless grid walls' adjoint, written out (kernels/boundary.py)
                self._launch(K.apply_wall_contacts_backward, [*walls[:6], x_in, status, *contacts, x_out.grad],
                             [x_in.grad], record=False)
        else:

            def backward():
                wp.launch(apply, dim=m.particle_count, inputs=inputs, outputs=[x_out],
                          adj_inputs=[tape.get_adjoint(a) for a in inputs], adj_outputs=[x_out.grad],
                          adjoint=True, device=m.device, record_tape=False)

        tape.record_func(backward, arrays=[x_in, x_out])

    def _density_sums(self, x: wp.array, delta: wp.array | None, status: wp.array, ws: StepScratch,
                      k: int, tape: wp.Tape | None) -> wp.array:
        """computeDensityConstraintMultiplier's neighbour sums (Alg. 1 line 5) of iteration ``k`` at ``x`` +
        ``delta`` (the previous iteration's correction, applied on the fly and written to its output array
        ``particle_x_iter[k - 1]``) or at ``x`` if ``delta`` is None; on a tape, with the hand-written adjoint
        (kernels/density.py); with one thread a row also λ (line 5, part 2) into ``lam[k]``. Returns the positions
        the sums were taken at."""
        m = self.model
        p = m.params
        T = self.sum_threads
        if ws.partials < T:
            raise RuntimeError(f"SolverPBF.sum_threads = {T} but the step's scratch holds {ws.partials} partial sums "
                               "a particle: set sum_threads before the scratch is made")
        dim = (m.particle_count, T)
        nbr = [ws.neighbor_list, ws.neighbor_count]
        sums = [ws.density[k], ws.grad_self[k], ws.grad_sq[k]]
        apply = delta is not None
        x_at = ws.particle_x_iter[k - 1] if apply else x
        lam = ws.lam[k]
        self._launch(K.accumulate_density, [0, p.kernel_radius, p.particle_mass, m.rest_density,
                                            1.0 if p.self_density else 0.0, T, int(apply), x,
                                            delta if apply else ws.delta[k], status, *nbr], [x_at, *sums],
                     record=False, dim=dim)
        if T == 1:  # λ once a particle, not once a pair (its adjoint is accumulate_density_backward's)
            self._launch(K.compute_lambdas, [0, m.rest_density, p.relaxation, T, status, *sums], [lam], record=False)
        if tape is not None and x.requires_grad:

            def backward():
                self._launch(K.accumulate_density_backward,
                             [p.kernel_radius, p.particle_mass, m.rest_density, p.relaxation, T, x_at, status, *sums,
                              *nbr, lam.grad], [x_at.grad], record=False, dim=dim)

            tape.record_func(backward, arrays=[x_at, *sums, lam])
        return x_at

    def _delta_sums(self, x: wp.array, status: wp.array, ws: StepScratch, k: int, tape: wp.Tape | None) -> None:
        """solveDensityConstraint's neighbour sums (Alg. 1 line 6) of iteration ``k`` with λ (line 5) computed
        inside (split rows) or read from where the density sums wrote it (one thread a row). x + Δx will be written to ``particle_x_iter[k]`` (by the next iteration's density sums or by
        ``apply_delta``); the hand-written adjoint starts from that array's gradient."""
        m = self.model
        p = m.params
        T = self.sum_threads
        dim = (m.particle_count, T)
        nbr = [ws.neighbor_list, ws.neighbor_count]
        model = [p.kernel_radius, p.particle_mass, m.rest_density]
        scorr = [p.scorr_k, p.scorr_dq * p.kernel_radius, p.scorr_n, T]
        lam, delta, x_next = ws.lam[k], ws.delta[k], ws.particle_x_iter[k]
        self._launch(K.accumulate_delta, [0, *model, p.relaxation, *scorr, x, status, ws.density[k], ws.grad_self[k],
                                          ws.grad_sq[k], lam, *nbr], [lam, delta], record=False, dim=dim)
        if tape is not None and x.requires_grad:
            def backward():
                self._launch(K.accumulate_delta_backward, [*model, *scorr, x, status, lam, *nbr, x_next.grad],
                             [x.grad, lam.grad], record=False, dim=dim)

            tape.record_func(backward, arrays=[x, lam, delta, x_next])

    def _suction(self, x_in: wp.array, status: wp.array, control: Control, x_out: wp.array) -> None:
        m = self.model
        s = m.suction
        self._launch(
            K.apply_suction,
            [
                0,
                m.particles_per_world,
                s.strength,
                s.sigma_x,
                s.sigma_z,
                s.pull_strength,
                s.pull_softening,
                s.gate_half_extent,
                s.gate_width,
                s.gate_height_offset,
                x_in,
                status,
                control.nozzle_x,
                control.row,
            ],
            [x_out],
        )

    def step(
        self,
        state_in: State,
        state_out: State,
        control: Control,
        dt: float | None = None,
        scratch: StepScratch | None = None,
        tape: wp.Tape | None = None,
    ) -> None:
        """Advance ``state_in`` by one step into ``state_out`` (Alg. 1). ``state_in`` is never written.

        ``scratch`` holds this step's intermediates. To record the step, run it inside ``with tape:`` and pass that
        ``tape`` (the solver records its hand-written adjoints on it) and a scratch of the step's own. With
        ``SimParams.step_block`` the step is one launch (``kernels.step_world_in_block``) and the tape gets its
        backward pass as one more (``step_world_in_block_backward``), or, for walls with friction or the smooth
        normals, the staged step's adjoints (the block wrote the same scratch)."""
        dt = self.model.params.dt if dt is None else float(dt)
        if state_in is state_out:
            raise ValueError("SolverPBF.step: state_in and state_out must be different states")
        for name, state in (("state_in", state_in), ("state_out", state_out)):
            if state.particle_x.shape[0] != self.model.particle_count:  # the kernels would read past its arrays
                raise ValueError(f"SolverPBF.step: {name} has {state.particle_x.shape[0]} particle slots, the model "
                                 f"{self.model.particle_count} (a state of another model?)")
        if scratch is None:
            if tape is not None:
                raise RuntimeError(
                    "SolverPBF.step: a recorded step needs a scratch of its own "
                    "(solver.make_scratch(requires_grad=True)); reusing one corrupts the gradients"
                )
            if self._scratch is None or self._scratch.requires_grad != state_in.requires_grad:
                self._scratch = self.make_scratch(state_in.requires_grad)
            scratch = self._scratch
        scratch.reset(run=self._plan.call if self._plan is not None else None)
        if not self.block_dim:
            self._staged_step(state_in, state_out, control, dt, scratch, tape)
            return
        self._step_in_block(state_in, state_out, control, dt, scratch)
        if tape is None:
            return
        p = self.model.params
        if p.wall_friction == 0.0 and p.wall_normals == "cell":  # the block's own adjoint
            grads = [a for a in (state_in.particle_x, state_in.particle_v, state_out.particle_x, state_out.particle_v,
                                 control.nozzle_x) if a.grad is not None]
            tape.record_func(lambda: self._step_in_block_backward(state_in, state_out, control, dt, scratch),
                             arrays=grads + [scratch.particle_x_bound, *scratch.particle_x_iter])
        else:  # the staged step's adjoints, recorded without its launches
            self._recording, self._tape = True, tape
            try:
                self._staged_step(state_in, state_out, control, dt, scratch, tape)
            finally:
                self._recording, self._tape = False, None

    def plan_step(self, state_in: State, state_out: State, control: Control, scratch: StepScratch,
                  dt: float | None = None) -> "StepPlan":
        """The launches (and host calls) that ``step(state_in, state_out, control, dt, scratch)`` would run, in order,
        recorded and not run (``pbf.threaded``: what splits a step over CPU threads). Forward only, the staged step."""
        from .threaded import StepPlan

        if self.block_dim:
            raise ValueError("SolverPBF.plan_step: SimParams.step_block runs the step in one launch")
        plan = StepPlan()
        self._plan = plan
        try:
            self.step(state_in, state_out, control, dt=dt, scratch=scratch)
        finally:
            self._plan = None
        return plan

    def _staged_step(self, state_in: State, state_out: State, control: Control, dt: float, ws: StepScratch,
                     tape: wp.Tape | None) -> None:
        """Alg. 1 as a sequence of launches into the scratch ``ws`` (reset), recording the adjoints on ``tape``."""
        m = self.model
        p = m.params
        status = ws.particle_status_emit

        # Emission of the bleed (discrete: writes the copy, never the input).
        self._launch(
            K.emit_particles,
            [0, m.particles_per_world, m.emitter_data, dt, state_in.sim_step, state_in.particle_x, state_in.particle_v,
             state_in.particle_status],
            [state_out.sim_step, ws.particle_x_emit, ws.particle_v_emit, status],
        )
        # Alg. 1 lines 1–2: external forces and predicted positions; the walls after gravity.
        self._launch(
            K.predict_positions,
            [0, wp.vec3(*p.gravity), dt, ws.particle_x_emit, ws.particle_v_emit, status],
            [ws.particle_x_pred],
        )
        x = ws.particle_x_pred
        if ws.particle_x_adhesion is not None:  # an external force beside gravity, before the walls (option; its
            # strength is the model's array, Model.adhesion, which a tape differentiates)
            g = m.walls
            self._launch(K.apply_adhesion, [p.kernel_radius, m.adhesion, dt, self.adhesion_profile, g.sdf,
                                            wp.vec3(*g.origin), g.cell, int(p.wall_normals == "smooth"),
                                            ws.particle_x_emit, x, status],
                         [ws.particle_x_adhesion])
            x = ws.particle_x_adhesion
        self._boundaries(ws.particle_x_emit, x, status, ws.particle_x_bound, ws, tape)
        # Alg. 1 line 3: neighbours of the predicted positions, fixed for the whole step.
        self.find_neighbors(ws.particle_x_bound, status, ws)

        # Surface tension (an option, off by default), on the predicted positions.
        x = ws.particle_x_bound
        if ws.particle_x_surface is not None:
            x = self._surface_tension(x, status, ws, dt)

        # Alg. 1 lines 4–9: the solver iterations, two launches each: the density sums (which apply the previous
        # iteration's Δx on the fly) and the Δx sums (which compute λ on the fly).
        pending = None  # Δx of the last iteration, not applied yet
        for k in range(p.iterations):
            x = self._density_sums(x, pending, status, ws, k, tape)
            self._delta_sums(x, status, ws, k, tape)
            pending = ws.delta[k]
            if p.suction_each_iteration:
                self._launch(K.apply_delta, [0, x, pending], [ws.particle_x_iter[k]], record=False)
                x, pending = ws.particle_x_iter[k], None
                if control.suction:
                    self._suction(x, status, control, ws.particle_x_iter_suction[k])
                    x = ws.particle_x_iter_suction[k]
                self._boundaries(ws.particle_x_emit, x, status, ws.particle_x_iter_bound[k], ws, tape)
                x = ws.particle_x_iter_bound[k]
        if pending is not None:  # Alg. 1 line 8 of the last iteration (its adjoint is in accumulate_delta_backward)
            self._launch(K.apply_delta, [0, x, pending], [ws.particle_x_iter[p.iterations - 1]], record=False)
            x = ws.particle_x_iter[p.iterations - 1]

        # Suction once per step after the iterations (the authors' order), then the walls.
        if control.suction and not p.suction_each_iteration:
            self._suction(x, status, control, ws.particle_x_suction)
            x = ws.particle_x_suction
        self._boundaries(ws.particle_x_emit, x, status, ws.particle_x_final, ws, tape)

        # Alg. 1 lines 10–11: velocities from the displacement; removal above y_goal.
        viscous = ws.particle_v_raw is not None
        self._launch(
            K.update_velocities,
            [0, dt, p.max_speed, m.suction.y_goal, ws.particle_x_emit, ws.particle_x_final, ws.particle_v_emit, status],
            [state_out.particle_x, ws.particle_v_raw if viscous else state_out.particle_v, state_out.particle_status],
        )
        if viscous:
            self._viscosity_vorticity(state_out, ws, dt)

    def _block_model(self) -> "K.BlockModel":
        """The model's constants for the one-block step's kernels (made once; the emitters are the model's now,
        which ``Model.set_emitters`` may have replaced)."""
        if self._block is None:
            m = self.model
            p = m.params
            g = m.walls
            s = m.suction
            nb = self.neighbors
            b = K.BlockModel()
            b.particles_per_world = m.particles_per_world
            b.gravity = wp.vec3(*p.gravity)
            b.sdf, b.wall_origin, b.wall_cell = g.sdf, wp.vec3(*g.origin), g.cell
            b.particle_radius = p.particle_radius
            b.domain_lo, b.domain_hi = wp.vec3(*m.domain_min), wp.vec3(*m.domain_max)
            b.wall_friction, b.smooth_normals = p.wall_friction, int(p.wall_normals == "smooth")
            b.wall_pushes = p.wall_pushes
            b.grid_origin, b.inv_cell, b.dims, b.search_radius = nb.origin, nb.inv_cell, nb.dims, nb.search_radius
            b.kernel_radius, b.particle_mass, b.rest_density = p.kernel_radius, p.particle_mass, m.rest_density
            b.self_weight, b.relaxation = 1.0 if p.self_density else 0.0, p.relaxation
            b.scorr_k, b.scorr_dq, b.scorr_n = p.scorr_k, p.scorr_dq * p.kernel_radius, p.scorr_n
            b.iterations = p.iterations
            b.strength, b.sigma_x, b.sigma_z = s.strength, s.sigma_x, s.sigma_z
            b.pull_strength, b.pull_softening = s.pull_strength, s.pull_softening
            b.gate_half_extent, b.gate_width, b.gate_height_offset = s.gate_half_extent, s.gate_width, \
                s.gate_height_offset
            b.max_speed, b.y_goal = p.max_speed, s.y_goal
            self._block = b
        self._block.emitters = self.model.emitter_data
        return self._block

    def _step_in_block(self, state_in: State, state_out: State, control: Control, dt: float,
                       ws: StepScratch) -> None:
        """Alg. 1 for every world in one launch, world w in block w (``kernels.step_world_in_block``), into the
        scratch arrays the staged step writes."""
        m = self.model
        nb = self.neighbors
        first, last = ([ws.contact_kind[k], ws.contact_normal[k], ws.contact_point[k]] for k in (0, 1))
        wp.launch_tiled(
            K.step_world_in_block,
            dim=[m.num_worlds],
            inputs=[
                self._block_model(), dt, int(bool(control.suction)),
                state_in.sim_step, state_in.particle_x, state_in.particle_v, state_in.particle_status,
                control.nozzle_x, control.row,
            ],
            outputs=[
                ws.particle_x_emit, ws.particle_v_emit, ws.particle_status_emit, ws.particle_x_pred, *first,
                ws.particle_x_bound, nb.cell_count, nb.cell_start, nb.cell_particles, nb.particle_cell,
                nb.particle_rank, ws.neighbor_list, ws.neighbor_count, ws.neighbor_overflow,
                stacked(ws.density), stacked(ws.grad_self), stacked(ws.grad_sq), stacked(ws.lam), stacked(ws.delta),
                stacked(ws.particle_x_iter), ws.particle_x_suction, *last, ws.particle_x_final,
                state_out.sim_step, state_out.particle_x, state_out.particle_v, state_out.particle_status,
            ],
            block_dim=self.block_dim,
            device=m.device,
            record_tape=False,
        )

    def _step_in_block_backward(self, state_in: State, state_out: State, control: Control, dt: float,
                                ws: StepScratch) -> None:
        """The adjoint of ``_step_in_block`` in one launch (``kernels.step_world_in_block_backward``): from the new
        state's gradients into the start's, the scratch's and the nozzle's."""
        m = self.model
        first, last = ([ws.contact_kind[k], ws.contact_normal[k], ws.contact_point[k]] for k in (0, 1))
        start_x = state_in.particle_x.grad if state_in.particle_x.grad is not None else self._spare_grads[0]
        start_v = state_in.particle_v.grad if state_in.particle_v.grad is not None else self._spare_grads[1]
        wp.launch_tiled(
            K.step_world_in_block_backward,
            dim=[m.num_worlds],
            inputs=[
                self._block_model(), dt, int(bool(control.suction)),
                state_in.particle_status, ws.particle_x_emit, ws.particle_v_emit, ws.particle_status_emit,
                ws.particle_x_pred, *first, ws.particle_x_bound, ws.neighbor_list, ws.neighbor_count,
                stacked(ws.density), stacked(ws.grad_self), stacked(ws.grad_sq), stacked(ws.lam),
                stacked(ws.particle_x_iter), ws.particle_x_suction, *last, ws.particle_x_final,
                control.nozzle_x, control.row, state_out.particle_x.grad, state_out.particle_v.grad,
            ],
            outputs=[
                ws.particle_x_final.grad, ws.particle_x_suction.grad, stacked([a.grad for a in ws.particle_x_iter]),
                stacked([a.grad for a in ws.lam]), ws.particle_x_bound.grad, ws.particle_x_pred.grad,
                ws.particle_x_emit.grad, ws.particle_v_emit.grad, start_x, start_v, control.nozzle_x.grad,
            ],
            block_dim=self.block_dim,
            device=m.device,
            record_tape=False,
        )

    def _surface_tension(self, x: wp.array, status: wp.array, ws: StepScratch, dt: float) -> wp.array:
        """Surface tension (Akinci et al. 2013, kernels/surface.py) moving the predicted positions by Δt² F / m, into
        ``particle_x_surface``."""
        m = self.model
        p = m.params
        h, mass = p.kernel_radius, p.particle_mass
        nbr = [ws.neighbor_list, ws.neighbor_count]
        self._launch(K.accumulate_fluid_density, [h, mass, x, status, *nbr], [ws.fluid_density])
        self._launch(K.accumulate_surface_normals, [h, mass, x, status, ws.fluid_density, *nbr], [ws.surface_normal])
        self._launch(K.accumulate_surface_tension, [h, mass, m.rest_density, p.cohesion, x, status, ws.fluid_density,
                                                    ws.surface_normal, *nbr], [ws.surface_force])
        self._launch(K.apply_surface_tension, [mass, dt, x, status, ws.surface_force], [ws.particle_x_surface])
        return ws.particle_x_surface

    def _viscosity_vorticity(self, state_out: State, ws: StepScratch, dt: float) -> None:
        """XSPH viscosity and vorticity confinement on the new velocities (options, off by default)."""
        p = self.model.params
        h = p.kernel_radius
        x = state_out.particle_x
        status = state_out.particle_status
        nbr = [ws.neighbor_list, ws.neighbor_count]
        self._launch(K.accumulate_xsph, [h, x, ws.particle_v_raw, status, *nbr], [ws.xsph])
        if p.vorticity_epsilon != 0.0:
            self._launch(K.accumulate_vorticity, [h, x, ws.particle_v_raw, status, *nbr], [ws.omega])
            self._launch(K.accumulate_vorticity_gradient, [h, x, status, ws.omega, *nbr], [ws.eta])
        self._launch(
            K.apply_viscosity_vorticity,
            [p.xsph_viscosity, p.vorticity_epsilon, dt, ws.particle_v_raw, status, ws.xsph, ws.omega, ws.eta],
            [state_out.particle_v],
        )


class GraphStepper:
    """``SolverPBF.step`` replayed from captured graphs (CUDA, and the CPU since Warp 1.19).

    One graph per (state_in, state_out, suction on/off) triple, captured on first use and replayed after; the nozzle
    is read from the control's device array, so moving it needs no new capture. Ping-ponging two states therefore
    captures two graphs. Results equal ``SolverPBF.step`` bit for bit (tested); ``eager=True`` runs it directly.
    """

    def __init__(self, solver: SolverPBF, control: Control, eager: bool = False):
        self.solver = solver
        self.control = control
        self.eager = eager
        self._graphs: dict = {}
        self._scratch = solver.make_scratch(requires_grad=False)

    def step(self, state_in: State, state_out: State) -> None:
        """One step from ``state_in`` into ``state_out`` under the control given at construction."""
        if self.eager:
            self.solver.step(state_in, state_out, self.control, scratch=self._scratch)
            return
        key = (id(state_in), id(state_out), bool(self.control.suction))
        graph = self._graphs.get(key)
        if graph is None:
            device = self.solver.model.device
            self.solver.step(state_in, state_out, self.control, scratch=self._scratch)  # load modules first
            with wp.ScopedCapture(device=device) as capture:
                self.solver.step(state_in, state_out, self.control, scratch=self._scratch)
            # Keep the states alive with their graph. The replay below recomputes state_out from the unchanged
            # state_in, so the eager step above (which compiled the modules) is simply done again.
            graph = self._graphs[key] = (capture.graph, state_in, state_out)
        wp.capture_launch(graph[0])

    @property
    def scratch(self) -> StepScratch:
        return self._scratch
