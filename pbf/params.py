"""Parameters of the fluid model and of the suction tool, in cm, s (DESIGN §3).

Defaults are the authors' experiment settings (DESIGN §3, §3b); every field names its unit.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass(kw_only=True)
class SimParams:
    """Position-based fluid solver settings (paper Alg. 1; Macklin & Müller 2013)."""

    dt: float = 0.01
    """Time step [s]."""
    iterations: int = 3
    """Density-constraint solver iterations per step."""
    particle_radius: float = 0.3
    """Particle radius, kept from the tissue surface and the domain walls [cm]."""
    kernel_radius: float = 1.1
    """SPH smoothing length h [cm]."""
    search_factor: float = 1.05
    """Neighbour search radius as a multiple of h (the skin keeps finite differences clear of list changes)."""
    max_neighbors: int = 200
    """Capacity of a neighbour row; more neighbours are counted as overflow (never silently dropped)."""
    neighbor_skin: float = 0.0
    """Skin of the neighbour rows a differentiable horizon keeps between passes [cm] (``pbf.Rollout``,
    ``pbf.NeighborCache``): each step of the horizon keeps the pairs within the search radius plus the skin, and the
    MPC's next iterations take that step's rows from them, filtered by the true distance, until a particle active
    there has moved more than half the skin from where they were found or was not active then; then the step finds
    them again. The rows a step uses are exactly the ones it would find afresh (the same pairs in the same order), so
    no result depends on it; it changes only the work (issue 16): 0.4 saves 86–89 % of the searches of case1's MPC
    (``bench policy``), but on the CPU filtering a kept row costs about what searching one does, so it gains nothing
    there (``docs/BENCHMARKS.md``). 0 (the default): every step finds its rows afresh in every pass, as the plain
    ``SolverPBF.step`` always does."""
    step_block: int = 0
    """Threads of the one block that runs each world's whole forward step (issue 16, item 3;
    ``kernels.step_world_in_block``): one launch a step in place of about 20, for worlds small enough that a GPU
    would sit idle in each of the staged step's launches. 0 (the default): the staged step. The results are the
    staged step's (bit for bit with one thread a block, which the CPU runs unless ``warp.config.enable_cpu_blocks``),
    and a tape records the staged step's adjoints, so gradients are the same too. Needs the wall grid, a dense
    neighbour table, at least one iteration, and none of the options with stages of their own (the kept rows of
    ``neighbor_skin``, ``suction_each_iteration``, viscosity, vorticity, cohesion, adhesion): ``SolverPBF`` names
    what is missing. At most 1024 (a CUDA block)."""
    particle_mass: float = 1.0
    """Particle mass (normalised) [g]."""
    rest_spacing: float = 0.7613
    """Rest spacing of a cubic lattice [cm]; the rest density is the density it has (0.7613 → ρ0 = 1.00, the
    authors' normalised value with the own term left out)."""
    self_density: bool = False
    """Include a particle's own W(0) in its density (the authors' code leaves it out)."""
    relaxation: float = 100.0
    """Constraint relaxation ε of λ (PBF eq. 11) [(1/cm)²]."""
    scorr_k: float = 0.001
    """Artificial pressure strength k of s_corr (PBF eq. 13)."""
    scorr_dq: float = 0.3
    """Artificial pressure reference distance Δq as a fraction of h."""
    scorr_n: float = 4.0
    """Artificial pressure exponent n."""
    gravity: tuple[float, float, float] = (0.0, -981.0, 0.0)
    """Gravity [cm/s²]."""
    xsph_viscosity: float = 0.0
    """XSPH viscosity coefficient c (PBF eq. 17); 0 turns it off (the authors' default)."""
    vorticity_epsilon: float = 0.0
    """Vorticity confinement strength ε (PBF eq. 16), in the normalised SPH units; 0 turns it off (default)."""
    cohesion: float = 0.0
    """Surface tension γ of Akinci, Akinci and Teschner 2013 (cohesion and curvature, kernels/surface.py), in this
    model's units (cm, s, g; their values do not carry over). 0 turns it off (the default). γ = 1 draws a free
    12 × 3 × 3 block into a drop in about 5 s without gravity; under gravity, at these particle sizes (0.76 cm), γ up
    to about 3 barely changes a pool. Costs ≈ 16 % a step (three more neighbour passes; case1, 500 particles, this
    project's CPU)."""
    adhesion: float = 0.0
    """Adhesion to the tissue walls (Akinci et al. 2013, kernels/surface.py): the pull toward the wall on a particle
    resting on it [cm/s²]: 981 pulls as hard as gravity; 500–3000 spreads a pool visibly and holds a film under an
    overhang. 0 turns it off (the default); at most particle_radius / dt² (3000 at the defaults: a stronger pull
    moves a resting particle more than its radius a step, which the walls cannot hold). It acts like gravity (before
    the walls), on the tissue only (not the domain box), within the kernel radius, and along the wall's normal only:
    on its own it does not stop blood sliding down a slope; with ``wall_friction`` it raises the normal load that
    friction grips with (a drop that runs off a 30° slope with μ = 0.3 clings there with 1500). Needs the wall grid;
    costs ≈ 3 % a step. Its gradients match finite differences as well as the default physics' up to about 1000;
    at 3000 the loss is rougher (4–10 % off in case1)."""
    wall_friction: float = 0.0
    """Coulomb friction coefficient μ [1] of the tissue walls, position-based (Macklin et al. 2014, "Unified particle
    physics for real-time applications", §6.1; ``kernels.wall_contact_friction``): at each wall contact a step's
    tangential displacement along the wall, from where the particle started the step, is cancelled if it is shorter
    than μ times the penetration the contact removed along the normal (static friction: gravity's pull along a slope
    of angle θ is held where tan θ < μ), else shortened by that much (kinetic friction). 0 turns it off (the default:
    the walls only push out along their normal, and blood slides freely along them). On the tissue only (not the
    domain box), and on the wall grid only (``walls="sdf"``, or ``"auto"`` where the grid fits; the mesh path has
    none)."""
    max_speed: float = 250.0
    """Speed bound of a particle after a step, a CFL-style guard against blow-up [cm/s]."""
    boundary_query_distance: float = 1.0
    """How far from the tissue surface the closest-point query looks [cm]. Particles that cross the surface are
    caught by a ray from where they started the step, whatever the depth; this only bounds how deep a particle that
    starts a step inside the tissue (e.g. emitted there) can be and still be pushed out (``walls="mesh"``; the grid
    of ``walls="sdf"`` pushes out from any depth)."""
    walls: str = "auto"
    """How the tissue walls are met: ``"sdf"``, the solid's signed distance sampled once on a grid and read by
    trilinear interpolation (O(1) a particle; pbf/walls.py), ``"mesh"``, the exact closest-point and ray queries of
    the mesh's BVH every pass (the code before issue 16), or ``"auto"``, the grid where it fits in
    ``pbf.walls.MAX_WALL_CELLS`` cells (every shipped and procedural cavity), else the mesh; the Gymnasium
    environments that draw a new procedural cavity every episode (``Randomization.cavity_kinds``) on the CPU take the
    mesh for "auto" (unless ``adhesion`` needs the grid), since a grid takes seconds to sample there and would serve
    one episode."""
    wall_cell: float = 0.05
    """Spacing of the wall distance grid [cm] (``walls="sdf"``)."""
    wall_normals: str = "cell"
    """The walls' normal on the distance grid (``walls="sdf"``): ``"cell"`` (the default), the gradient of the
    trilinear interpolant, exact within a grid cell but turning in steps from one cell to the next (by up to a degree
    or so on a smooth wall, tens of degrees at an edge), so
    that a particle pushed out of the tissue by a millimetre jumps by tens of micrometres when a change of the input
    (a nozzle path, the adhesion) moves it across a cell face: the loss is then only piecewise continuous at that
    scale, and finite differences of it jump (``kernels.wall_normal_direction``); or ``"smooth"``, the grid points'
    central-difference gradients interpolated trilinearly, which turn continuously, so losses are continuous in
    the particles' positions (for gradient-based identification, ``mpc.AdhesionEstimator``). The tape treats a
    contact's normal as a constant either way. ``"smooth"`` changes the forward simulation (each normal within
    O(cell²) of the other's where the wall is smooth), so the results of ``docs/RESULTS.md`` are ``"cell"``'s."""
    wall_pushes: int = 2
    """Pushes out of the tissue per boundary pass, after the crossing (kernels/boundary.py; the grid and the mesh
    walls alike), each of a particle still closer than its radius to the nearest wall, out along that wall's normal;
    a pass stops pushing once none is needed, so more cost only where they act. 2 (the default, the physics every
    result of ``docs/RESULTS.md`` was measured with) holds a particle off both faces of a concave edge. Where three
    faces meet square (a floor and two walls: a box-shaped basin's corners, a step's foot against a wall) a deep
    pool presses a particle into the corner, and 2 pushes leave it inside its radius of the third face (0.08–0.23 cm
    in testers' basins), jittering at 5–30 cm/s for ever (on the grid; ``tests/test_solver.py``); 3 lessen it, 4
    hold it a radius off all three faces at rest. More than 2 changes the forward simulation wherever a third push
    fires (case1's MPC episode of the Quickstart with 4: residual 3.0 → 6.0 %, τ90 181 → 193, a chaotic flow), so it
    is not the default until ``docs/RESULTS.md`` is re-run with it (its Tables I–II with 4 are there). 1 to 4."""
    suction_each_iteration: bool = False
    """Apply the suction inside every solver iteration, as Alg. 1 prints it (default: once per step after the
    iterations, as the authors' code did; it produced the published numbers)."""

    def __post_init__(self) -> None:
        for name, f in self.__dataclass_fields__.items():  # numbers must be numbers (not strings, not bools)
            value = getattr(self, name)
            if f.type in ("float", "int") and (isinstance(value, bool) or not isinstance(value, numbers.Real)):
                raise ValueError(f"SimParams.{name} = {value!r} must be a number")
            if f.type == "int" and not float(value).is_integer():  # a count: 2.5 iterations is no setting
                raise ValueError(f"SimParams.{name} = {value!r} must be a whole number")
            if f.type == "int":
                setattr(self, name, int(value))
            elif f.type == "float":  # a NumPy scalar as a Python float: its inf is then caught below, like any
                setattr(self, name, float(value))
            if f.type == "bool" and not isinstance(value, (bool, np.bool_)):  # "no" would count as True
                raise ValueError(f"SimParams.{name} = {value!r} must be True or False")
        gravity = tuple(self.gravity) if isinstance(self.gravity, (tuple, list, np.ndarray)) else ()
        if len(gravity) != 3 or not all(isinstance(g, numbers.Real) and not isinstance(g, bool) and math.isfinite(g)
                                        for g in gravity):
            raise ValueError(f"SimParams.gravity = {self.gravity!r} must be three finite numbers [cm/s²]")
        self.gravity = tuple(float(g) for g in gravity)
        checks = {
            "dt": self.dt > 0,
            "iterations": self.iterations >= 0,
            "particle_radius": self.particle_radius > 0,
            "kernel_radius": self.kernel_radius > 0,
            "search_factor": self.search_factor >= 1.0,
            "max_neighbors": 1 <= self.max_neighbors <= 10_000,
            "step_block": 0 <= self.step_block <= 1024,
            "neighbor_skin": 0 <= self.neighbor_skin <= self.kernel_radius,
            "particle_mass": self.particle_mass > 0,
            "rest_spacing": 0 < self.rest_spacing < self.kernel_radius,
            "relaxation": self.relaxation >= 0,
            "scorr_k": self.scorr_k >= 0,
            "scorr_dq": 0 <= self.scorr_dq < 1,
            "scorr_n": self.scorr_n > 0,
            "xsph_viscosity": 0 <= self.xsph_viscosity <= 1,
            "vorticity_epsilon": self.vorticity_epsilon >= 0,
            "max_speed": self.max_speed > 0,
            "boundary_query_distance": self.boundary_query_distance > self.particle_radius,
            "wall_cell": 0 < self.wall_cell <= self.particle_radius,
            "cohesion": self.cohesion >= 0,
            "adhesion": self.adhesion >= 0,
            "wall_friction": self.wall_friction >= 0,
            "wall_pushes": 1 <= self.wall_pushes <= 4,
        }
        if self.wall_normals not in ("cell", "smooth"):
            raise ValueError(f"SimParams.wall_normals = {self.wall_normals!r} must be 'cell' or 'smooth'")
        if self.walls not in ("auto", "sdf", "mesh"):
            raise ValueError(f"SimParams.walls = {self.walls!r} must be 'auto', 'sdf' or 'mesh'")
        if self.wall_friction != 0.0 and self.walls == "mesh":
            raise ValueError(f"SimParams.wall_friction = {self.wall_friction!r} needs the wall distance grid "
                             f"(walls='sdf' or 'auto'); walls='mesh' has no friction")
        if math.isfinite(self.adhesion) and self.adhesion * self.dt**2 > self.particle_radius:
            raise ValueError(
                f"SimParams.adhesion = {self.adhesion!r} moves a particle resting on a wall "
                f"{self.adhesion * self.dt**2:g} cm a step (adhesion · dt²), more than its radius "
                f"({self.particle_radius:g} cm): the walls cannot hold that pull; at most particle_radius / dt² = "
                f"{self.particle_radius / self.dt**2:g} cm/s²")
        if self.adhesion != 0.0 and not self.particle_radius < self.kernel_radius:
            raise ValueError(f"SimParams.adhesion = {self.adhesion!r} needs particle_radius < kernel_radius (the pull is "
                             f"scaled to a particle resting on the wall, one radius off it; here "
                             f"{self.particle_radius:g} >= {self.kernel_radius:g} cm)")
        ranges = {"wall_cell": f"(0, particle_radius = {self.particle_radius:g}] cm", "cohesion": "[0, ∞)",
                  "adhesion": "[0, ∞) cm/s²", "wall_friction": "[0, ∞)",
                  "neighbor_skin": f"[0, kernel_radius = {self.kernel_radius:g}] cm", "step_block": "[0, 1024]",
                  "max_neighbors": "[1, 10000]: a kernel's sphere holds about 15 particles at rest",
                  "boundary_query_distance": f"({self.particle_radius:g}, ∞) cm: beyond particle_radius",
                  "rest_spacing": f"(0, kernel_radius = {self.kernel_radius:g}) cm",
                  "scorr_k": "[0, ∞)",
                  "scorr_dq": "[0, 1): a fraction of h; at 1, W(Δq) = 0 and s_corr divides by it",
                  "scorr_n": "(0, ∞)", "xsph_viscosity": "[0, 1]: a blend toward the neighbours' velocity",
                  "vorticity_epsilon": "[0, ∞)", "wall_pushes": "[1, 4]"}
        for name, f in self.__dataclass_fields__.items():  # every number finite, the ranges' bounds aside
            value = getattr(self, name)
            if f.type == "float" and not math.isfinite(value):
                raise ValueError(f"SimParams.{name} = {value!r} is out of range (it must be finite)")
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok:
                within = f" (it must lie in {ranges[name]})" if name in ranges else ""
                raise ValueError(f"SimParams.{name} = {value!r} is out of range{within}")

    @property
    def search_radius(self) -> float:
        """Neighbour search radius [cm]."""
        return self.search_factor * self.kernel_radius

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(kw_only=True)
class SuctionParams:
    """The suction model (paper §III-B) and the gates that switch it on near the tool (DESIGN §3b)."""

    strength: float = 100.0
    """Lift strength K [cm³ per step]: the lift is K · N₂(dx, dz; σx, σz) [cm per step]."""
    sigma_x: float = math.sqrt(0.5)
    """Standard deviation σx of the Gaussian lift [cm]."""
    sigma_z: float = math.sqrt(0.5)
    """Standard deviation σz of the Gaussian lift [cm]."""
    pull_strength: float = 4.0
    """Pull numerator a: the pull is a / (|r|² + d) [cm per step]."""
    pull_softening: float = 2.0
    """Pull softening d of the paper's eq. 4 [cm²]."""
    gate_half_extent: float = 1.5
    """Half extent of the box in x and z around the nozzle where suction acts [cm]."""
    gate_width: float = 0.5
    """Width over which each logistic gate rises from 12 % to 88 % [cm]."""
    gate_height_offset: float = 1.0
    """The height gate opens at the nozzle tip minus this [cm]."""
    y_goal: float = 9.0
    """A particle lifted to this height is removed [cm] (the paper writes 10; the authors' code used 9)."""

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:  # numbers must be numbers (not strings, None or bools)
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"SuctionParams.{name} = {value!r} must be a number")
            setattr(self, name, float(value))
        for name in ("strength", "sigma_x", "sigma_z", "pull_softening", "gate_width", "gate_half_extent"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SuctionParams.{name} = {value!r} must be finite and > 0")
        for name in ("pull_strength", "gate_height_offset", "y_goal"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"SuctionParams.{name} = {value!r} must be finite")

    def to_dict(self) -> dict:
        return asdict(self)
