"""The Model (constants), State (per step) and Control (inputs) of the fluid simulation.

A model holds ``num_worlds`` independent copies of one cavity: world ``w`` owns particle slots
``[w · particles_per_world, (w + 1) · particles_per_world)``; each world has its own emitter and nozzle, and the
neighbour search never mixes worlds. One world is the ordinary case.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from hemosuction.kernels import STATUS_ACTIVE, STATUS_COUNT, STATUS_LOST, STATUS_REMOVED, STATUS_WAITING, EmitterData

from .params import SimParams, SuctionParams
from .walls import WallGrid, walls_for


def lattice_density(spacing: float, kernel_radius: float, mass: float, self_term: bool) -> float:
    """Poly6 density of a particle inside an infinite cubic lattice of the given spacing [g/cm³]."""
    n = int(np.ceil(kernel_radius / spacing)) + 1
    g = np.arange(-n, n + 1) * spacing
    r2 = (g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2).ravel()
    r2 = r2[r2 < kernel_radius**2]
    if not self_term:
        r2 = r2[r2 > 1e-12]
    h = kernel_radius
    return float(mass * np.sum(315.0 / (64.0 * np.pi * h**9) * (h * h - r2) ** 3))


class State:
    """Everything that changes from step to step, for all worlds at once."""

    def __init__(self, particle_count: int, device, requires_grad: bool, arena=None):
        def vec3() -> wp.array:  # a view of the arena when there is one (see pbf.arena)
            if arena is not None:
                return arena.array(particle_count, wp.vec3)
            return wp.zeros(particle_count, dtype=wp.vec3, device=device, requires_grad=requires_grad)

        self.particle_x = vec3()
        """Particle positions [cm], shape [particle_count]."""
        self.particle_v = vec3()
        """Particle velocities [cm/s], shape [particle_count]."""
        self.particle_status = wp.zeros(particle_count, dtype=int, device=device)
        """0 waiting to be emitted, 1 active (blood in the cavity), 2 removed by suction, 3 lost (non-finite);
        shape [particle_count]."""
        self.sim_step = wp.zeros(1, dtype=int, device=device)
        """Steps simulated so far, shape [1] (on the device, so that emission can be captured in a graph)."""

    @property
    def particle_count(self) -> int:
        return self.particle_x.shape[0]

    @property
    def requires_grad(self) -> bool:
        return self.particle_x.requires_grad

    def assign(self, other: "State") -> None:
        """Copy ``other`` into this state's arrays (gradients are not copied); a state of another size (another
        model's) is refused: a copy would fill part of this one."""
        if other.particle_x.shape != self.particle_x.shape:
            raise ValueError(f"State.assign: a state of {other.particle_x.shape[0]} particle slots into one of "
                             f"{self.particle_x.shape[0]} (a state of another model?)")
        wp.copy(self.particle_x, other.particle_x)
        wp.copy(self.particle_v, other.particle_v)
        wp.copy(self.particle_status, other.particle_status)
        wp.copy(self.sim_step, other.sim_step)

    def step_index(self) -> int:
        """The step counter on the host."""
        return int(self.sim_step.numpy()[0])

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Positions, velocities and status on the host: copies, on every device (on the CPU, Warp's ``numpy()`` is a
        view of the array, which a loop that steps on overwrites; a saved state must stay as it was)."""
        def host(a: wp.array) -> np.ndarray:
            x = a.numpy()
            return x.copy() if a.device.is_cpu else x

        return {
            "particle_x": host(self.particle_x),
            "particle_v": host(self.particle_v),
            "particle_status": host(self.particle_status),
            "sim_step": host(self.sim_step),
        }

    def set_numpy(self, particle_x=None, particle_v=None, particle_status=None, sim_step=None) -> None:
        """Overwrite any of the arrays from host data."""
        for name, value in (
            ("particle_x", particle_x),
            ("particle_v", particle_v),
            ("particle_status", particle_status),
            ("sim_step", sim_step),
        ):
            if value is None:
                continue
            target = getattr(self, name)
            src = np.asarray(value)
            if name == "sim_step":
                src = np.atleast_1d(src)
            target.assign(src.astype(target.numpy().dtype).reshape(target.numpy().shape))


class Control:
    """The inputs of a step: the nozzle tip of each world and whether the suction is on.

    ``nozzle_x`` has a row per step of a planned trajectory and a column per world; a step reads row ``row``.
    """

    def __init__(self, nozzle_x: wp.array2d, row: int = 0, suction: bool = True):
        self.nozzle_x = nozzle_x
        """Nozzle tip positions [cm], shape [rows, num_worlds]."""
        self.row = row
        """The row of ``nozzle_x`` this step uses."""
        self.suction = suction
        """Whether the suction is on."""

    def set_nozzle(self, positions) -> None:
        """Set row ``row`` to one (3,) position for every world, or a (num_worlds, 3) array (one copy to the
        device; the other rows are not touched)."""
        rows, worlds = self.nozzle_x.shape
        p = np.ascontiguousarray(np.broadcast_to(np.asarray(positions, dtype=np.float32), (worlds, 3)))
        if rows == 1:
            self.nozzle_x.assign(p.reshape(1, worlds, 3))
            return
        row = wp.array(p, dtype=wp.vec3, device=self.nozzle_x.device)
        wp.copy(self.nozzle_x.flatten(), row, dest_offset=self.row * worlds, count=worlds)


def emitter_data(emitter) -> EmitterData:
    """The kernels' form of an emitter (a ``scenes.EmitterSpec``): the jet's velocity [cm/s], the spacing vector of
    a row, horizontal and perpendicular to the jet (along x for a vertical jet) [cm] (``EmitterSpec.row_layout``),
    and the schedule."""
    velocity, across = emitter.row_layout()
    count = int(emitter.count_across)
    data = EmitterData()
    data.position = wp.vec3(*(float(v) for v in emitter.position))
    data.velocity = wp.vec3(*velocity)
    data.across = wp.vec3(*across)
    data.period = float(count / float(emitter.rate))
    data.count_across = count
    data.start_step = float(emitter.start_step)
    data.max_particles = int(emitter.max_particles)
    return data


@dataclass
class Model:
    """Constants of a simulation: parameters, the tissue solid, the domain, the emitters, the world layout."""

    params: SimParams
    suction: SuctionParams
    emitters: list
    """One emitter per world (``scenes.EmitterSpec``)."""
    mesh_points: wp.array
    mesh_indices: wp.array
    mesh: wp.Mesh
    domain_min: np.ndarray
    domain_max: np.ndarray
    particles_per_world: int
    device: wp.context.Device
    walls: WallGrid | None = None
    """The tissue solid's signed-distance grid (``SimParams.walls``: "sdf", or "auto" where it fits), else None (the
    mesh is queried)."""
    rest_density: float = field(init=False)
    adhesion_stage: bool = field(init=False)
    """Whether this model's steps apply the adhesion to the tissue (kernels/surface.py): built in when
    ``params.adhesion`` ≠ 0 at construction, and fixed for the model's life (solvers and scratches are laid out
    for it). A model built with the default physics (adhesion 0) has no such stage and no extra launch."""
    adhesion: wp.array = field(init=False)
    """The adhesion strength a [cm/s²], shape [1], read by every step of every solver and rollout of this model
    (``kernels.apply_adhesion``; ``set_adhesion`` changes it at run time). With the adhesion stage it requires grad:
    a recorded rollout's backward adds dL/da into ``adhesion.grad`` (``pbf.Rollout`` zeroes it with its own)."""
    emitter_data: wp.array = field(init=False)
    particle_world: wp.array = field(init=False)
    status_count_array: wp.array = field(init=False, repr=False)

    def __post_init__(self):
        self.rest_density = lattice_density(
            self.params.rest_spacing, self.params.kernel_radius, self.params.particle_mass, self.params.self_density
        )
        self.adhesion_stage = self.params.adhesion != 0.0
        self.adhesion = wp.array([self.params.adhesion], dtype=float, device=self.device,
                                 requires_grad=self.adhesion_stage)
        self.emitter_data = wp.array(
            [emitter_data(e) for e in self.emitters], dtype=EmitterData, device=self.device
        )
        self.particle_world = wp.array(
            np.arange(self.particle_count, dtype=np.int32) // self.particles_per_world, dtype=wp.int32,
            device=self.device,
        )
        """World of each particle slot, shape [particle_count] (groups of the hash grid)."""
        self.status_count_array = wp.zeros((self.num_worlds, STATUS_COUNT), dtype=int, device=self.device)
        """Where ``status_counts`` counts, shape [num_worlds, 4] (made once: counting follows every step)."""
        self._count_launches: dict = {}

    @property
    def wall_model(self) -> str:
        """How this model meets its walls: ``"sdf"`` (the distance grid) or ``"mesh"`` (the BVH query)."""
        return "mesh" if self.walls is None else "sdf"

    @property
    def num_worlds(self) -> int:
        return len(self.emitters)

    @property
    def particle_count(self) -> int:
        """Particle slots over all worlds."""
        return self.particles_per_world * self.num_worlds

    @classmethod
    def from_mesh(
        cls,
        vertices,
        triangles,
        *,
        emitters: list,
        domain_min,
        domain_max,
        params: SimParams | None = None,
        suction: SuctionParams | None = None,
        particles_per_world: int | None = None,
        device=None,
    ) -> "Model":
        """A model of a watertight tissue solid (vertices [cm], outward triangles) and one emitter per world."""
        device = wp.get_device(device)
        params = params or SimParams()
        suction = suction or SuctionParams()
        if not emitters:
            raise ValueError("Model needs at least one emitter (one per world)")
        verts = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        tris = np.asarray(triangles, dtype=np.int32).reshape(-1, 3)
        if len(tris) == 0:
            raise ValueError("Model needs a tissue solid with at least one triangle")
        if tris.min() < 0 or tris.max() >= len(verts):
            raise ValueError("Model: a tissue triangle indexes a vertex that does not exist")
        points = wp.array(verts, dtype=wp.vec3, device=device)
        indices = wp.array(tris.ravel(), dtype=int, device=device)
        # A static mesh queried twice a step: the SAH tree (Warp's CPU default; its CUDA default, LBVH, builds faster
        # and queries slower), and the same tree on every device.
        mesh = wp.Mesh(points=points, indices=indices, bvh_constructor="sah")
        walls = walls_for(params, mesh, verts, tris, device)
        for name in ("adhesion", "wall_friction"):
            if getattr(params, name) != 0.0 and walls is None:
                raise ValueError(
                    f"SimParams.{name} = {getattr(params, name)!r} needs the wall distance grid, and this model meets "
                    f"its walls with the mesh query (SimParams.walls = {params.walls!r}"
                    + (": the grid of this solid would not fit in pbf.walls.MAX_WALL_CELLS; use a coarser wall_cell)"
                       if params.walls == "auto" else ")"))
        capacity = particles_per_world or max(e.max_particles for e in emitters)
        return cls(
            params=params,
            suction=suction,
            emitters=list(emitters),
            mesh_points=points,
            mesh_indices=indices,
            mesh=mesh,
            domain_min=np.asarray(domain_min, dtype=float),
            domain_max=np.asarray(domain_max, dtype=float),
            particles_per_world=int(capacity),
            device=device,
            walls=walls,
        )

    @classmethod
    def from_scene(
        cls,
        scene,
        *,
        params: SimParams | None = None,
        suction: SuctionParams | None = None,
        num_worlds: int = 1,
        emitters: list | None = None,
        extra_particles: int = 0,
        device=None,
    ) -> "Model":
        """A model of a ``scenes.Scene``: its solid, domain and emitter (``num_worlds`` copies, or one world per
        given emitter); the suction parameters default to the scene's (K, σ, y_goal). ``extra_particles`` adds
        slots beyond the emitter's maximum, for particles placed by ``state_with_particles`` (e.g. seeded from an
        observation)."""
        if suction is None:
            s = scene.suction
            suction = SuctionParams(
                strength=float(s.strength),
                sigma_x=float(s.sigma[0]),
                sigma_z=float(s.sigma[1]),
                y_goal=float(s.y_goal),
            )
        if emitters is None:
            emitters = [scene.emitter] * num_worlds
        capacity = max(e.max_particles for e in emitters) + int(extra_particles)
        return cls.from_mesh(
            scene.tissue_vertices,
            scene.tissue_triangles,
            emitters=emitters,
            domain_min=scene.domain_min,
            domain_max=scene.domain_max,
            params=params,
            suction=suction,
            particles_per_world=capacity,
            device=device,
        )

    def set_emitters(self, emitters: list) -> None:
        """Give the worlds new emitters (one ``scenes.EmitterSpec`` per world, within the worlds' particle slots).
        The device array is overwritten in place, so graphs captured before (``GraphStepper``, ``Rollout``) emit
        with the new ones."""
        emitters = list(emitters)
        if len(emitters) != self.num_worlds:
            raise ValueError(f"Model.set_emitters: {len(emitters)} emitters for {self.num_worlds} worlds")
        too_many = [e.max_particles for e in emitters if e.max_particles > self.particles_per_world]
        if too_many:
            raise ValueError(f"Model.set_emitters: an emitter of {too_many[0]} particles exceeds the "
                             f"{self.particles_per_world} slots of a world")
        self.emitters = emitters
        self.emitter_data.assign(wp.array([emitter_data(e) for e in emitters], dtype=EmitterData, device=self.device))

    def set_adhesion(self, adhesion: float) -> None:
        """Set the adhesion to the tissue a [cm/s²] of every step from now on (``SimParams.adhesion``'s meaning):
        the device value ``adhesion`` is overwritten in place, so every solver, rollout and captured graph of this
        model (the episode's loop, the MPC's horizons) steps with it, and ``params`` is replaced by a copy with it
        (a model built later from ``params``, e.g. Algorithm 3's candidates, gets it too). It must be finite, ≥ 0
        and at most particle_radius / dt² (``SimParams``' bound). A model built without the adhesion stage
        (``adhesion_stage``: ``SimParams.adhesion`` = 0 at construction) takes only 0."""
        try:
            a = float(adhesion)
        except (TypeError, ValueError):
            raise ValueError(f"Model.set_adhesion: adhesion = {adhesion!r} must be a number [cm/s²]") from None
        p = self.params
        if not (np.isfinite(a) and a >= 0.0):
            raise ValueError(f"Model.set_adhesion: adhesion = {adhesion!r} must be finite and >= 0 [cm/s²]")
        if a * p.dt**2 > p.particle_radius:
            raise ValueError(f"Model.set_adhesion: adhesion = {a:g} cm/s² exceeds particle_radius / dt² = "
                             f"{p.particle_radius / p.dt**2:g} cm/s² (the walls cannot hold that pull)")
        if a != 0.0 and not self.adhesion_stage:
            raise ValueError(f"Model.set_adhesion: adhesion = {a:g} cm/s² on a model built without the adhesion "
                             "stage (SimParams.adhesion = 0 at construction); build the model with "
                             "SimParams.adhesion > 0")
        self.adhesion.assign(np.array([a], dtype=np.float32))
        self.params = dataclasses.replace(p, adhesion=a)

    def state(self, requires_grad: bool = False, arena=None) -> State:
        """A fresh state: every slot waiting, parked outside the domain, step 0. With an ``Arena`` (pbf.arena),
        positions and velocities are views of it and ``requires_grad`` is the arena's."""
        state = State(self.particle_count, self.device, requires_grad, arena)
        # Waiting slots sit apart from each other below the domain, so they never crowd a hash-grid cell.
        k = np.arange(self.particle_count, dtype=np.float32)
        parked = np.zeros((self.particle_count, 3), dtype=np.float32)
        parked[:, 0] = self.domain_min[0] + (k % 64) * 2.0 * self.params.search_radius
        parked[:, 1] = self.domain_min[1] - 10.0 * self.params.search_radius
        parked[:, 2] = self.domain_min[2] + (k // 64) * 2.0 * self.params.search_radius
        state.particle_x.assign(parked)
        return state

    def state_with_particles(self, particle_x, particle_v=None, requires_grad: bool = False) -> State:
        """A state whose last ``n`` slots of every world hold the given particles, active (the rest wait).

        ``particle_x`` [cm] has shape (n, 3) (the same in every world) or (num_worlds, n, 3); likewise
        ``particle_v`` [cm/s] (default zero). The step counter starts at 0. The emitter fills slots from the first
        one, so it keeps its schedule as long as the world has room for both (``from_scene(extra_particles=n)``).
        """
        x = np.asarray(particle_x, dtype=np.float32)
        if x.ndim == 2:
            x = np.broadcast_to(x, (self.num_worlds, *x.shape))
        if x.ndim != 3 or x.shape[0] != self.num_worlds or x.shape[2] != 3:
            raise ValueError(f"Model.state_with_particles: particle_x of shape {x.shape}, expected (n, 3)")
        n = x.shape[1]
        if n > self.particles_per_world:
            raise ValueError(
                f"Model.state_with_particles: {n} particles exceed the {self.particles_per_world} slots of a world"
            )
        if not np.all(np.isfinite(x)):
            raise ValueError("Model.state_with_particles: particle_x holds a non-finite value")
        v = np.zeros_like(x) if particle_v is None else np.broadcast_to(np.asarray(particle_v, np.float32), x.shape)
        state = self.state(requires_grad)
        px = state.particle_x.numpy()
        pv = np.zeros_like(px)
        status = np.zeros(self.particle_count, dtype=np.int32)
        for w in range(self.num_worlds):
            base = (w + 1) * self.particles_per_world - n
            px[base : base + n] = x[w]
            pv[base : base + n] = v[w]
            status[base : base + n] = STATUS_ACTIVE
        state.set_numpy(particle_x=px, particle_v=pv, particle_status=status)
        return state

    def control(self, rows: int = 1, requires_grad: bool = False) -> Control:
        """A control with ``rows`` nozzle positions per world, all at the origin, suction on."""
        nozzle = wp.zeros((rows, self.num_worlds), dtype=wp.vec3, device=self.device, requires_grad=requires_grad)
        return Control(nozzle, row=0, suction=True)

    def wall_distance(self, points) -> np.ndarray:
        """The walls' signed distance φ [cm] at ``points`` (..., 3) [cm]: negative inside the tissue, from the
        distance grid if the model has one, else from the mesh (at most 1e3 cm)."""
        from hemosuction.kernels import measure_wall_distance

        pts = np.asarray(points, np.float32).reshape(-1, 3)
        out = wp.zeros(len(pts), dtype=float, device=self.device)
        g = self.walls
        dummy = wp.zeros((2, 2, 2), dtype=float, device=self.device) if g is None else g.sdf
        wp.launch(measure_wall_distance, dim=len(pts), device=self.device, record_tape=False,
                  inputs=[int(g is not None), dummy, wp.vec3(*(g.origin if g is not None else (0.0, 0.0, 0.0))),
                          g.cell if g is not None else 1.0, self.mesh.id, 1.0e3,
                          wp.array(pts, dtype=wp.vec3, device=self.device)], outputs=[out])
        return out.numpy().reshape(np.shape(points)[:-1])

    def status_counts(self, state: State) -> np.ndarray:
        """Particles per world in each status: shape (num_worlds, 4) = (waiting, active, removed, lost)."""
        from hemosuction.kernels import count_status

        counts = self.status_count_array
        counts.zero_()
        launch = self._count_launches.get(state.particle_status.ptr)
        if launch is None:  # recorded once per state (a loop ping-pongs two)
            if len(self._count_launches) >= 16:
                self._count_launches.clear()
            launch = self._count_launches[state.particle_status.ptr] = wp.launch(
                count_status, dim=self.particle_count, inputs=[self.particles_per_world, state.particle_status],
                outputs=[counts], device=self.device, record_tape=False, record_cmd=True)
        launch.launch()
        return counts.numpy().copy()


__all__ = ["Model", "State", "Control", "lattice_density", "STATUS_WAITING", "STATUS_ACTIVE", "STATUS_REMOVED",
           "STATUS_LOST"]
