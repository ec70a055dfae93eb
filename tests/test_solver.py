"""Physics of the solver (paper Alg. 1): invariants that hold whatever the implementation."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from hemosuction import kernels as K
from dataclasses import replace

from hemosuction.pbf import GraphStepper, Model, SimParams, SolverPBF, SuctionParams
from hemosuction.scenes.box import box_scene, box_solid
from hemosuction.scenes.geometry import edge_problem, signed_volume, union_solids

from _helpers import THIN_WALL_PATHS, neighbor_arrays, thin_wall_model

NEVER = 10**9  # an emitter start step that never comes: the fluid is what the test places


def block(n_side: int, spacing: float, origin) -> np.ndarray:
    g = np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return g * spacing + np.asarray(origin, float)


def model_with(particles: int, params: SimParams | None = None, size=(4.0, 4.0), suction=None,
               vertices=None, triangles=None) -> Model:
    scene = box_scene(size=size, max_particles=particles)
    if vertices is not None:
        scene.tissue_vertices, scene.tissue_triangles = vertices, triangles
    emitter = replace(scene.emitter)
    emitter.start_step = NEVER
    return Model.from_scene(scene, params=params, suction=suction, emitters=[emitter])


def run(model: Model, state, steps: int, nozzle=(0.0, 0.0, 0.0), suction=False):
    solver = SolverPBF(model)
    a, b = model.state(), model.state()
    a.assign(state)
    control = model.control()
    control.set_nozzle(nozzle)
    control.suction = suction
    for _ in range(steps):
        solver.step(a, b, control)
        a, b = b, a
    return a, solver


def settling(model: Model, state, steps: int):
    """The state after each of ``steps`` steps from ``state``, suction off (one state object, stepped on)."""
    solver = SolverPBF(model)
    a, b = model.state(), model.state()
    a.assign(state)
    control = model.control()
    control.suction = False
    for _ in range(steps):
        solver.step(a, b, control)
        a, b = b, a
        yield a


def density_correction(x: np.ndarray, params: SimParams, rest_density: float):
    """One density iteration (λ and Δx) of positions ``x`` with brute-force neighbours."""
    n = len(x)
    nbr, cnt = neighbor_arrays(x, params.search_radius)
    xa = wp.array(x.astype(np.float32), dtype=wp.vec3)
    st = wp.ones(n, dtype=int)
    shape = (n, K.PARTIALS)
    rho, gs, gq = wp.zeros(shape, dtype=float), wp.zeros(shape, dtype=wp.vec3), wp.zeros(shape, dtype=float)
    h = params.kernel_radius
    lam = wp.zeros(n, dtype=float)
    wp.launch(K.accumulate_density, shape, inputs=[0, h, 1.0, rest_density, 0.0, K.PARTIALS, 0, xa,
                                                   wp.zeros(shape, dtype=wp.vec3), st, nbr, cnt],
              outputs=[xa, rho, gs, gq])
    dx = wp.zeros(shape, dtype=wp.vec3)
    wp.launch(K.accumulate_delta, shape, inputs=[0, h, 1.0, rest_density, params.relaxation, params.scorr_k,
                                                 params.scorr_dq * h, params.scorr_n, K.PARTIALS, xa, st, rho, gs, gq,
                                                 lam, nbr, cnt], outputs=[lam, dx])
    return dx.numpy().sum(axis=1), lam.numpy(), rho.numpy().sum(axis=1)


def test_compressed_pair_is_pushed_apart():
    """Two particles closer than the rest spacing (with neighbours that make them over-dense) move apart."""
    p = SimParams()
    x = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    # A dense shell around the pair makes both over-dense (C > 0, λ < 0).
    shell = block(3, 0.45, (-0.3, -0.45, -0.45))
    x = np.vstack([x, shell[np.linalg.norm(shell - [0.15, 0, 0], axis=1) > 0.35]])
    dx, lam, _ = density_correction(x, p, rest_density=1.0)
    assert lam[0] < 0 and lam[1] < 0
    axis = x[1] - x[0]
    assert np.dot(dx[0], axis) < 0 and np.dot(dx[1], axis) > 0
    # A lone pair: the same through the whole solver step (no gravity, no walls in reach).
    model = model_with(2, SimParams(gravity=(0.0, 0.0, 0.0), relaxation=1.0))
    pair = np.array([[2.0, 5.0, 2.0], [2.2, 5.0, 2.0]])
    state = model.state_with_particles(pair)
    state.set_numpy(sim_step=NEVER)
    out, _ = run(model, state, 1)
    y = out.particle_x.numpy()[:2]
    assert np.linalg.norm(y[1] - y[0]) > 0.2 + 1e-4


def test_particles_on_one_point_are_pushed_apart():
    """Two over-dense particles on the same point get opposite, non-zero corrections (∇W has no direction at r = 0:
    ``kernels.spiky_grad_pair`` gives the pair one), and a stack of nine on one point, alone in space, comes apart in
    one step of the staged and of the one-block solver, alike, its centre staying where it was."""
    p = SimParams()
    shell = block(3, 0.45, (-0.45, -0.45, -0.45))
    x = np.vstack([np.zeros((2, 3)), shell[np.linalg.norm(shell, axis=1) > 0.3]])
    dx, lam, _ = density_correction(x, p, rest_density=1.0)
    assert lam[0] < 0 and lam[1] < 0
    assert np.linalg.norm(dx[0]) > 1e-3
    np.testing.assert_allclose(dx[0], -dx[1], atol=1e-6)
    moved = {}
    for step_block in (0, 32):
        model = model_with(9, SimParams(gravity=(0.0, 0.0, 0.0), walls="sdf", step_block=step_block))
        state = model.state_with_particles(np.full((9, 3), (2.0, 5.0, 2.0)))
        state.set_numpy(sim_step=NEVER)
        out, _ = run(model, state, 1)
        y = out.particle_x.numpy()[:9]
        gaps = np.linalg.norm(y[:, None] - y[None], axis=-1)[np.triu_indices(9, 1)]
        assert gaps.min() > 0.05, step_block  # they stayed on one point for ever
        np.testing.assert_allclose(y.mean(axis=0), (2.0, 5.0, 2.0), atol=1e-4)
        moved[step_block] = y
    np.testing.assert_allclose(moved[32], moved[0], atol=1e-4)


def test_a_stack_in_a_corner_of_three_faces_comes_apart_and_stays_out_of_the_tissue():
    """The pushes out of a corner of three faces send every particle inside the corner's cube to the one point a
    radius off all three. Nine particles there, with a block falling onto them (mesh walls), come apart and none is
    lost. They used to stay on that point, their λ grew without bound and the pool was thrown about: in a user's
    basin it reached 250 cm/s and a third of it ended inside the tissue."""
    boxes = [([-1.0, 0.0, -1.0], [6.0, 1.0, 6.0]), ([-1.0, 0.0, -1.0], [1.0, 8.0, 6.0]),
             ([-1.0, 0.0, -1.0], [6.0, 8.0, 1.0])]
    vertices, triangles = union_solids([box_solid(*b) for b in boxes], "<test>", ["floor", "wall x", "wall z"])
    p = SimParams(walls="mesh")
    model = model_with(73, p, size=(5.0, 5.0), vertices=vertices, triangles=triangles)
    corner = np.full((9, 3), 1.0 + p.particle_radius)
    x0 = np.vstack([corner, block(4, p.rest_spacing, (1.3, 2.0, 1.3))])
    state = model.state_with_particles(x0)
    state.set_numpy(sim_step=NEVER)
    deepest = 0.0
    for a in settling(model, state, 150):
        deepest = max(deepest, float((1.0 - a.particle_x.numpy()[:73]).max()))
    x = a.particle_x.numpy()[:73]
    assert (a.particle_status.numpy()[:73] == K.STATUS_ACTIVE).all()
    assert deepest <= 0.0
    gaps = np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(73, 1)]
    assert gaps.min() > 0.1


def test_density_corrections_conserve_momentum():
    """Internal density corrections sum to zero (Δx_ij = −Δx_ji): the fluid's centre of mass does not drift."""
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 2.0, (60, 3))
    dx, _, _ = density_correction(x, SimParams(), rest_density=1.0)
    total = np.abs(dx).sum()
    assert total > 1e-3  # real corrections happened
    np.testing.assert_allclose(dx.sum(axis=0), 0.0, atol=1e-5 * total)


def settled_density_error(iterations: int, relaxation: float = 100.0, steps: int = 300) -> float:
    """Mean relative density error ρ/ρ0 − 1 of a 5³ block settled on the floor of a box."""
    p = SimParams(iterations=iterations, relaxation=relaxation)
    model = model_with(125, p, size=(4.4, 4.4))
    state = model.state_with_particles(block(5, p.rest_spacing, (0.4, 1.4, 0.4)))
    state.set_numpy(sim_step=NEVER)
    out, solver = run(model, state, steps)
    active = out.particle_status.numpy() == 1
    rho = solver._scratch.density[-1].numpy().sum(axis=1)[active]
    return float(np.mean(rho / model.rest_density - 1.0))


def test_settled_pool_density_error_falls_with_iterations():
    """With the authors' soft relaxation (ε = 100) the pool is compressible, and more iterations make it less so."""
    errors = [settled_density_error(k) for k in (3, 6, 12)]
    assert errors[0] > errors[1] > errors[2] > 0.0


def test_settled_pool_near_rest_density_when_stiff():
    """With a stiff constraint (ε = 1) and enough iterations the settled pool is within 1 % of rest density (the
    README's figure; measured 0.24 %)."""
    assert abs(settled_density_error(12, relaxation=1.0)) <= 0.01


FLOOR = ([-1.0, 0.0, -1.0], [5.0, 1.0, 5.0])
BUMP = ([1.2, 0.5, 1.2], [2.8, 2.0, 2.8])


def tissue_with_bump():
    """A floor slab with a box on it: a watertight solid with convex and concave edges (vertices, triangles)."""
    vertices, triangles = union_solids([box_solid(*FLOOR), box_solid(*BUMP)], "<test>", ["floor", "bump"])
    assert edge_problem(triangles) is None
    assert signed_volume(vertices, triangles) == pytest.approx(6 * 1 * 6 + 1.6 * 1.0 * 1.6)
    return vertices, triangles


def inside_tissue(x: np.ndarray) -> np.ndarray:
    """Points strictly inside the floor or the bump (the exact solid, not the mesh)."""
    def inside(box):
        lo, hi = (np.asarray(b) for b in box)
        return np.all((x > lo + 1e-4) & (x < hi - 1e-4), axis=1)
    return inside(FLOOR) | inside(BUMP)


@pytest.mark.parametrize("walls", ["sdf", "mesh"])
def test_drop_onto_tissue_never_ends_inside(walls):
    """1000 steps of a block dropped onto a tissue solid: at no checked step is a particle inside the tissue, with
    the walls as a distance grid or as the mesh."""
    vertices, triangles = tissue_with_bump()
    p = SimParams(walls=walls)
    model = model_with(125, p, vertices=vertices, triangles=triangles)
    state = model.state_with_particles(block(5, p.rest_spacing, (0.45, 3.5, 0.45)))
    state.set_numpy(sim_step=NEVER)
    inside_counts = []
    for step, a in enumerate(settling(model, state, 1000)):
        if step % 100 == 99:
            x = a.particle_x.numpy()[a.particle_status.numpy() == 1]
            assert len(x) == 125
            inside_counts.append(int(inside_tissue(x).sum()))
    assert inside_counts == [0] * 10
    x = a.particle_x.numpy()[:125]
    # The fluid came to rest on the tissue: on the floor or the bump, none below the floor top.
    assert x[:, 1].min() >= 1.0 + p.particle_radius - 1e-3
    assert np.all(np.isfinite(x))


def corner_pool(walls: str, pushes: int, steps: int = 400):
    """A column of 144 particles settled into the corner where a floor and two walls meet square (tissue x < 1,
    y < 1, z < 1 around the fluid): over the last 50 of ``steps``, the least distance of a particle to the three
    faces [cm] and the fastest particle [cm/s]."""
    boxes = [([-1.0, 0.0, -1.0], [6.0, 1.0, 6.0]), ([-1.0, 0.0, -1.0], [1.0, 8.0, 6.0]),
             ([-1.0, 0.0, -1.0], [6.0, 8.0, 1.0])]
    vertices, triangles = union_solids([box_solid(*b) for b in boxes], "<test>", ["floor", "wall x", "wall z"])
    p = SimParams(walls=walls, wall_pushes=pushes)
    model = model_with(144, p, size=(5.0, 5.0), vertices=vertices, triangles=triangles)
    column = np.stack(np.meshgrid(np.arange(4), np.arange(9), np.arange(4), indexing="ij"), -1).reshape(-1, 3)
    state = model.state_with_particles(column * p.rest_spacing + 1.35)
    state.set_numpy(sim_step=NEVER)
    closest, fastest = np.inf, 0.0
    for step, a in enumerate(settling(model, state, steps)):
        if step >= steps - 50:
            closest = min(closest, float((a.particle_x.numpy()[:144] - 1.0).min()))
            fastest = max(fastest, float(np.linalg.norm(a.particle_v.numpy()[:144], axis=1).max()))
    assert (a.particle_status.numpy()[:144] == K.STATUS_ACTIVE).all()
    return closest, fastest


def test_a_pool_in_a_corner_of_three_faces_rests_off_all_three_with_more_pushes():
    """``SimParams.wall_pushes = 4``: a pool pressed into a corner of three faces rests a radius off each (on the
    wall grid, within 0.005 cm). With the default 2 pushes the corner's particle is left 0.12 cm inside its radius
    of the third face (in new users' basins it also jitters there at 10–27 cm/s; this column did at 15 cm/s until
    particles put on one point were parted, ``kernels.spiky_grad_pair``); 2 stays the default because every result
    of docs/RESULTS.md was measured with it."""
    radius = SimParams().particle_radius
    closest, fastest = corner_pool("sdf", 4)
    assert closest >= radius - 5e-3 and fastest < 2.0
    closest, _ = corner_pool("sdf", 2)
    assert closest < radius - 0.05


@pytest.mark.parametrize("walls,step_block", [("sdf", 0), ("mesh", 0), ("sdf", 32)])
def test_a_slide_along_a_crossed_floor_into_a_thin_wall_stays_on_its_side(walls, step_block):
    """A step down through the floor is projected onto the floor's plane, keeping its slide along it; where the slide
    ends inside a thinner wall beside it, past the wall's middle, the particle crossed the wall's near face too and
    goes onto that face's plane. Each boundary pass was pushing it out of the wall's far side, through the wall (both
    wall models); the step's second pass, tracing from the step's start, mostly took it back, but the density
    iterations between the two saw it beyond the wall, and a second pass that slid too went through as well."""
    p = SimParams(walls=walls, step_block=step_block)
    start, end = THIN_WALL_PATHS[:, 0], THIN_WALL_PATHS[:, 1]
    model = thin_wall_model(walls, len(start), step_block=step_block)
    g = np.asarray(p.gravity, np.float32)
    state = model.state_with_particles(start, (end - start) / p.dt - g * p.dt)
    state.set_numpy(sim_step=NEVER)
    solver = SolverPBF(model)
    scratch = solver.make_scratch(False)
    out = model.state()
    control = model.control()
    control.suction = False
    solver.step(state, out, control, scratch=scratch)
    for x in (scratch.particle_x_bound.numpy(), out.particle_x.numpy()):  # after the first pass, after the step
        np.testing.assert_allclose(x[:, 0], 2.0 + p.particle_radius, atol=2e-3)  # on the near side, a radius off
        np.testing.assert_allclose(x[:, 1], 1.0 + p.particle_radius, atol=2e-3)  # and on the floor
        assert (model.wall_distance(x) >= p.particle_radius - 2e-3).all()
    assert (out.particle_status.numpy() == K.STATUS_ACTIVE).all()


@pytest.mark.parametrize("walls,step_block", [("sdf", 0), ("mesh", 0), ("sdf", 32)])
@pytest.mark.parametrize("bleed,direction,speed", [((2.1, 2.5, 3.0), (-1.0, -1.0, 0.0), 50.0),
                                                   ((2.05, 2.5, 3.0), (-1.0, -0.2, 0.0), 60.0),
                                                   ((4.0, 1.0, 3.0), (1.0, -1.0, 0.0), 50.0)])
def test_blood_jetting_into_a_wall_from_beside_it_stays_on_its_side(walls, step_block, bleed, direction, speed):
    """A bleed 0.1 or 0.05 cm from the thin wall's face jetting into it, and a bleed on the floor jetting down into
    it, at 2 particles a step: every other row starts half a step down the jet (``kernels.emitted_particle``), inside
    the wall or the floor, nearer the side it entered, and its first step ends past their middle, or (the second)
    beyond the wall. The walls took such particles out of the far side: new users' partitions let half the blood
    through, and a floor on the domain's bottom kept half of it inside for good. They now leave through the surface
    nearest where the step started."""
    from hemosuction.scenes import EmitterSpec
    emitter = EmitterSpec(position=bleed, direction=direction, speed=speed, rate=2.0, max_particles=60)
    model = thin_wall_model(walls, 60, emitter=emitter, step_block=step_block)
    a, _ = run(model, model.state(), 45)
    active = a.particle_status.numpy() == K.STATUS_ACTIVE
    x = a.particle_x.numpy()[active]
    assert active.sum() >= 55
    assert (x[:, 0] > 2.0).all()  # on the bleed's side of the wall
    assert (model.wall_distance(x) > -0.05).all()  # and none inside the tissue


@pytest.mark.parametrize("walls,step_block", [("sdf", 0), ("mesh", 0), ("sdf", 32)])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_particle_whose_step_is_not_finite_is_lost_where_it_was(walls, step_block, bad):
    """A particle whose velocity is not finite (what a blow-up gives) is lost: it keeps its last position, stops and
    is counted, and the others go on. The domain box's clamp must not turn its NaN or inf into a finite corner of the
    box (it did: such a particle lived on at the corner, inside the tissue, still active)."""
    p = SimParams(walls=walls, step_block=step_block)
    model = model_with(27, p)
    x0 = block(3, p.rest_spacing, (1.0, 1.0, 1.0))
    v0 = np.zeros_like(x0)
    v0[13] = (bad, 0.0, 0.0)
    state = model.state_with_particles(x0, v0)
    state.set_numpy(sim_step=NEVER)
    a, _ = run(model, state, 3)
    status, x = a.particle_status.numpy()[:27], a.particle_x.numpy()[:27]
    assert status[13] == K.STATUS_LOST and np.allclose(x[13], x0[13])
    assert np.all(np.delete(status, 13) == K.STATUS_ACTIVE) and np.all(np.isfinite(x))


def test_suction_removes_particles_under_the_nozzle_and_leaves_distant_ones():
    """A nozzle over one end of a long pool removes the blood there and none at the far end."""
    p = SimParams()
    model = model_with(96, p, size=(12.0, 3.0))
    g = np.stack(np.meshgrid(np.arange(16), np.arange(2), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    x = g * p.rest_spacing + [0.6, 1.35, 0.6]
    state = model.state_with_particles(x)
    state.set_numpy(sim_step=NEVER)
    settled, _ = run(model, state, 100)
    before = settled.particle_x.numpy()[: len(x)]
    near = np.abs(before[:, 0] - 2.0) < 0.6
    far = before[:, 0] > 7.0
    assert near.sum() >= 5 and far.sum() >= 20
    after, _ = run(model, settled, 30, nozzle=(2.0, 1.0, 1.4), suction=True)
    status = after.particle_status.numpy()[: len(x)]
    assert (status[near] == 2).all()
    assert (status[far] == 1).all()
    counts = model.status_counts(after)
    assert counts[0, 2] == (status == 2).sum() and counts[0, 1] + counts[0, 2] == len(x)


def test_suction_each_iteration_lifts_more():
    """Alg. 1's printed order (suction in every iteration) lifts more than the authors' once-per-step order."""
    heights = {}
    for each in (False, True):
        p = SimParams(suction_each_iteration=each, gravity=(0.0, 0.0, 0.0))
        model = model_with(27, p, suction=SuctionParams(strength=1.0, pull_strength=0.0))
        state = model.state_with_particles(block(3, 0.76, (1.2, 1.4, 1.2)))
        state.set_numpy(sim_step=NEVER)
        out, _ = run(model, state, 1, nozzle=(1.96, 1.0, 1.96), suction=True)
        heights[each] = out.particle_x.numpy()[:27, 1].mean()
    lift_once, lift_each = heights[False] - 2.16, heights[True] - 2.16
    assert lift_once > 0.05 and lift_each > 2.0 * lift_once


def test_graph_stepper_equals_eager_steps():
    """Replaying captured step graphs (ping-pong, nozzle moved between steps) gives the eager steps bit for bit."""
    scene = box_scene(size=(5.0, 4.0), max_particles=60)
    model = Model.from_scene(scene)
    finals = []
    for eager in (True, False):
        solver = SolverPBF(model)
        control = model.control()
        stepper = GraphStepper(solver, control, eager=eager)
        a, b = model.state(), model.state()
        for k in range(60):
            control.suction = k >= 40
            control.set_nozzle([2.0 + 0.02 * k, 1.0, 2.0])
            stepper.step(a, b)
            a, b = b, a
        finals.append(a.to_numpy())
    assert (finals[0]["particle_status"] == 2).any()  # the suction acted
    for key in finals[0]:
        np.testing.assert_array_equal(finals[0][key], finals[1][key])


def test_a_state_taken_to_numpy_is_a_copy_that_later_steps_leave_alone():
    """``State.to_numpy`` is a snapshot on every device (on the CPU Warp's numpy() is a view the loop overwrites)."""
    model = Model.from_scene(box_scene(size=(5.0, 4.0), max_particles=60))
    solver, control = SolverPBF(model), model.control()
    a, b = model.state(), model.state()
    for _ in range(20):
        solver.step(a, b, control)
        a, b = b, a
    saved = a.to_numpy()
    kept = {k: v.copy() for k, v in saved.items()}
    for _ in range(10):
        solver.step(a, b, control)
        a, b = b, a
    assert not np.array_equal(a.to_numpy()["particle_x"], kept["particle_x"])  # it moved on
    for key in kept:
        np.testing.assert_array_equal(saved[key], kept[key])


def test_neighbour_sums_split_over_threads_match_one_thread():
    """Splitting every neighbour sum over PARTIALS threads (as on a GPU) changes only the order of float additions:
    a few steps of a settled pool match one thread a row to float precision, and the split itself is
    deterministic (two runs agree bit for bit)."""
    p = SimParams()
    model = model_with(125, p, size=(4.4, 4.4))
    state = model.state_with_particles(block(5, 0.9 * p.rest_spacing, (0.4, 1.4, 0.4)))
    state.set_numpy(sim_step=NEVER)
    runs = []
    for threads in (1, K.PARTIALS, K.PARTIALS):
        solver = SolverPBF(model)
        solver.sum_threads = threads
        a, b = model.state(), model.state()
        a.assign(state)
        control = model.control()
        control.suction = False
        for _ in range(3):
            solver.step(a, b, control)
            a, b = b, a
        runs.append(a.particle_x.numpy())
    moved = np.abs(runs[0] - state.particle_x.numpy()).max()
    assert moved > 1e-3  # the steps did something
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-4 * max(1.0, moved))
    np.testing.assert_array_equal(runs[1], runs[2])


def test_a_scratch_narrower_than_the_thread_split_is_refused():
    """A scratch holds one partial sum a thread of the split it was made for (one on the CPU); a solver told to split
    the sums over more threads afterwards refuses to step into it instead of writing past its columns."""
    p = SimParams()
    model = model_with(27, p, size=(4.4, 4.4))
    solver = SolverPBF(model)
    scratch = solver.make_scratch(requires_grad=False)
    assert scratch.partials == 1 and scratch.density[0].shape == (model.particle_count, 1)
    solver.sum_threads = K.PARTIALS
    a, b = model.state(), model.state()
    with pytest.raises(RuntimeError, match="sum_threads = 4 but the step's scratch holds 1"):
        solver.step(a, b, model.control(), scratch=scratch)
    assert solver.make_scratch(requires_grad=False).density[0].shape == (model.particle_count, K.PARTIALS)


def _free_block(shape, params, lo=6.0):
    """A block of particles at rest spacing in mid-air, far from a floor slab, emitter idle: model and state."""
    from hemosuction.scenes import EmitterSpec

    v, f = box_solid([-1.0, -1.0, -1.0], [21.0, 0.0, 21.0])
    n = int(np.prod(shape))
    e = EmitterSpec(position=(1.0, 2.0, 1.0), direction=(1.0, 0.0, 0.0), max_particles=n, start_step=NEVER)
    model = Model.from_mesh(v, f, emitters=[e], domain_min=[0.0, 0.0, 0.0], domain_max=[20.0, 20.0, 20.0],
                            params=params, suction=SuctionParams(y_goal=30.0))
    g = np.stack(np.meshgrid(*[np.arange(k) for k in shape], indexing="ij"), -1).reshape(-1, 3)
    return model, model.state_with_particles(g * params.rest_spacing + lo)


def _aspect(x: np.ndarray) -> float:
    """sqrt of the largest over the smallest principal second moment: 1 for a ball, 4.2 for a 12 × 3 × 3 block."""
    y = x - x.mean(axis=0)
    ev = np.linalg.eigvalsh(y.T @ y / len(y))
    return float(np.sqrt(ev[-1] / ev[0]))


def test_cohesion_pulls_a_block_of_fluid_toward_a_rounder_shape():
    """Surface tension (Akinci et al. 2013, SimParams.cohesion), no gravity: a 12 × 3 × 3 block keeps its length
    without it (aspect 4.2 → 4.5 after 500 steps) and draws itself into a drop with γ = 1 (→ 1.2; the drop wobbles
    on the way: 4.1, 3.5, 2.8 after 100, 200, 300 steps)."""
    aspects = {}
    for gamma in (0.0, 1.0):
        p = SimParams(gravity=(0.0, 0.0, 0.0), cohesion=gamma)
        model, state = _free_block((12, 3, 3), p)
        out, _ = run(model, state, 500)
        active = out.particle_status.numpy() == 1
        assert active.sum() == 108
        aspects[gamma] = _aspect(out.particle_x.numpy()[active])
    assert aspects[0.0] > 3.8 and aspects[1.0] < 2.0, aspects


def _ceiling(adhesion: float, steps: int):
    """A 5 × 5 film of particles put one radius under a horizontal ceiling (the underside of a slab at y = 6),
    gravity on: the share of its particles within 1 cm of the ceiling after ``steps``, and their median distance
    [cm]."""
    from hemosuction.scenes import EmitterSpec

    p = SimParams(adhesion=adhesion, wall_cell=0.1)
    v, f = box_solid([-5.0, 6.0, -1.0], [15.0, 7.0, 7.0])
    e = EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), max_particles=25, start_step=NEVER)
    model = Model.from_mesh(v, f, emitters=[e], domain_min=[-10.0, -10.0, -2.0], domain_max=[20.0, 12.0, 8.0],
                            params=p, suction=SuctionParams(y_goal=30.0))
    assert model.walls is not None and model.walls.cell == 0.1
    g = np.stack(np.meshgrid(np.arange(5), np.arange(5), indexing="ij"), -1).reshape(-1, 2)
    x = np.c_[3.5 + g[:, 0] * p.rest_spacing, np.full(25, 6.0 - p.particle_radius), 1.5 + g[:, 1] * p.rest_spacing]
    out, _ = run(model, model.state_with_particles(x), steps)
    d = 6.0 - out.particle_x.numpy()[out.particle_status.numpy() == 1][:, 1]
    return float(np.mean(d < 1.0)), float(np.median(d))


def test_adhesion_holds_blood_under_an_overhang():
    """Adhesion to the walls (Akinci et al. 2013 on the wall grid, SimParams.adhesion [cm/s²]): with a pull of twice
    gravity on a particle resting on the wall, a film of blood under a ceiling stays on it for 100 steps, one radius
    from it; without, it falls to the domain's floor (15.7 cm). (A second layer, 1.06 cm from the wall, feels little
    of it, G(d) → 0 at d = h, and falls unless surface tension holds it; at these particle sizes gravity wins.)"""
    held, held_median = _ceiling(2000.0, 100)
    fallen, fallen_median = _ceiling(0.0, 100)
    assert held == 1.0 and held_median == pytest.approx(0.3, abs=0.02)
    assert fallen == 0.0 and fallen_median > 10.0


SLOPE = np.radians(30.0)
DOWN_SLOPE = np.array([np.cos(SLOPE), -np.sin(SLOPE), 0.0])
OFF_SLOPE = np.array([np.sin(SLOPE), np.cos(SLOPE), 0.0])  # the slope's outward normal
SLOPE_LENGTH = 20.0


def _droplet_on_a_slope(friction: float, adhesion: float, steps: int):
    """A 3 × 3 × 3 cube of fluid at rest spacing (27 particles), its bottom layer one radius above the top face of a
    slab 20 × 1 × 10 cm tilted 30° (tan 30° = 0.58), falling along +x, 2 cm from its upper end, gravity on: how far
    its centroid has moved down the slope after each step [cm] (``steps`` values), and at the end the active particles'
    coordinates (down the slope from the upper end, off its plane [cm]) and their count."""
    from hemosuction.scenes import EmitterSpec

    p = SimParams(wall_friction=friction, adhesion=adhesion, wall_cell=0.1)
    v, f = box_solid([0.0, -1.0, -3.0], [SLOPE_LENGTH, 0.0, 7.0])  # top face y = 0 before tilting, upper end x = 0
    v = v[:, :1] * DOWN_SLOPE + v[:, 1:2] * OFF_SLOPE + v[:, 2:] * [0.0, 0.0, 1.0]
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3) * p.rest_spacing
    x = ((2.0 + g[:, :1]) * DOWN_SLOPE + (p.particle_radius + g[:, 1:2]) * OFF_SLOPE
         + np.c_[np.zeros((27, 2)), 2.0 + g[:, 2] - p.rest_spacing])
    e = EmitterSpec(position=(1.0, 2.0, 1.0), direction=(1.0, 0.0, 0.0), max_particles=27, start_step=NEVER)
    model = Model.from_mesh(v, f, emitters=[e], domain_min=[-3.0, -14.0, -5.0], domain_max=[22.0, 4.0, 9.0],
                            params=p, suction=SuctionParams(y_goal=30.0))
    assert model.walls is not None
    solver = SolverPBF(model)
    a, b = model.state_with_particles(x), model.state()
    control = model.control()
    control.suction = False
    start = x.mean(axis=0)
    travel = []
    for _ in range(steps):
        solver.step(a, b, control)
        a, b = b, a
        y = a.particle_x.numpy()[a.particle_status.numpy() == 1]
        travel.append(float((y.mean(axis=0) - start) @ DOWN_SLOPE))
    return np.array(travel), y @ DOWN_SLOPE, y @ OFF_SLOPE, len(y)


def test_a_droplet_runs_off_a_slope_without_adhesion():
    """Wall friction μ = 0.3 on a 30° slope (SimParams.wall_friction; tan 30° = 0.58 > μ): gravity's pull along the
    slope beats the friction its normal load gives, so a 27-particle droplet slides, slowed by kinetic friction: its
    centroid moves 8.5 cm down the slope in 25 steps (15.9 cm without friction; a uniform slide would take
    ½ g (sin 30° − μ cos 30°) t² = 7.4 cm), staying on the wall."""
    travel, along, off, active = _droplet_on_a_slope(0.3, 0.0, 25)
    assert active == 27
    assert 6.0 < travel[-1] < 12.0, travel[-1]
    assert along.max() < SLOPE_LENGTH and off.min() > 0.25  # still on the slope, outside the tissue


def test_adhesion_and_wall_friction_hold_a_droplet_on_a_slope():
    """Adhesion (1500 cm/s², Akinci et al. 2013) raises the normal load that wall friction (μ = 0.3) grips with, so
    on the 30° slope the droplet clings: its upper layers settle onto the wall (the centroid moves 1.09 cm down the
    slope in the first 20 steps, as the cube spreads into a film one radius off the wall) and then it stays, for
    200 steps, not a millimetre further (< 0.001 cm measured; with adhesion 1000 it crept 3.0 cm before stopping, 800
    ran off)."""
    travel, along, off, active = _droplet_on_a_slope(0.3, 1500.0, 200)
    assert active == 27
    assert travel[24] < 1.5, travel[24]
    assert abs(travel[-1] - travel[24]) < 0.05, travel[[24, -1]]
    assert along.min() > 0.0 and along.max() < 10.0  # on the slope's upper half (the film spans 1.3–7.4 cm)
    np.testing.assert_allclose(off, 0.3, atol=0.05)  # a film on the wall, one radius off it


def test_adhesion_without_wall_friction_lets_a_droplet_run_off_a_slope():
    """Adhesion pulls along the wall's normal only: without wall friction the droplet slides off the 30° slope with
    adhesion on as without it (15.9 cm in 25 steps, as fast as ½ g sin 30° t²): it is the friction that holds it."""
    travel, _, off, active = _droplet_on_a_slope(0.0, 1500.0, 25)
    assert active == 27
    assert travel[-1] > 12.0, travel[-1]


def test_wall_friction_settings():
    """SimParams.wall_friction is a coefficient ≥ 0, off by default, recorded by to_dict, and needs the wall grid."""
    assert SimParams().wall_friction == 0.0 and SimParams(wall_friction=0.3).to_dict()["wall_friction"] == 0.3
    with pytest.raises(ValueError, match=r"SimParams.wall_friction = -0.1 is out of range \(it must lie in \[0, ∞\)\)"):
        SimParams(wall_friction=-0.1)
    with pytest.raises(ValueError, match=r"SimParams.wall_friction = 'x' must be a number"):
        SimParams(wall_friction="x")
    with pytest.raises(ValueError, match=r"SimParams.wall_friction = 0.3 needs the wall distance grid"):
        SimParams(wall_friction=0.3, walls="mesh")


@pytest.mark.parametrize("settings,message", [
    ({"iterations": 2.5}, r"SimParams.iterations = 2.5 must be a whole number"),  # was a TypeError in the solver
    ({"max_neighbors": 10.5}, r"SimParams.max_neighbors = 10.5 must be a whole number"),
    ({"self_density": "no"}, r"SimParams.self_density = 'no' must be True or False"),  # "no" counted as True
    ({"suction_each_iteration": 1}, r"SimParams.suction_each_iteration = 1 must be True or False"),
    ({"scorr_dq": 1.0}, r"SimParams.scorr_dq = 1.0 is out of range \(it must lie in \[0, 1\): .*divides"),  # was NaN
    ({"scorr_k": -0.001}, r"SimParams.scorr_k = -0.001 is out of range"),
    ({"scorr_n": 0.0}, r"SimParams.scorr_n = 0.0 is out of range"),
    ({"xsph_viscosity": -0.05}, r"SimParams.xsph_viscosity = -0.05 is out of range"),  # an anti-viscosity
    ({"xsph_viscosity": 1.5}, r"SimParams.xsph_viscosity = 1.5 is out of range"),
    ({"vorticity_epsilon": -1.0}, r"SimParams.vorticity_epsilon = -1.0 is out of range"),
    ({"gravity": (0.0, float("nan"), 0.0)}, r"SimParams.gravity = \(0.0, nan, 0.0\) must be three finite numbers"),
    ({"gravity": (0.0, -981.0)}, r"SimParams.gravity = \(0.0, -981.0\) must be three finite numbers"),
    ({"gravity": (0.0, "-981", 0.0)}, r"SimParams.gravity = .* must be three finite numbers"),
    ({"dt": np.float32("inf")}, r"SimParams.dt = inf is out of range \(it must be finite\)"),  # NumPy's inf got by
    ({"cohesion": np.float64("nan")}, r"SimParams.cohesion = nan is out of range"),
    ({"max_neighbors": 10**12}, r"SimParams.max_neighbors = 1000000000000 is out of range"),  # terabytes of rows
    ({"particle_radius": 5.0}, r"boundary_query_distance = 1.0 is out of range \(it must lie in \(5, ∞\) cm: beyond "
                               r"particle_radius\)"),  # it named the other field without saying why
])
def test_fluid_settings_out_of_their_domain_are_refused(settings, message):
    """Each setting is refused where the model has no meaning for it, naming the field: counts that are not whole,
    flags that are not bools, an s_corr that divides by W(Δq) = 0, negative strengths, a gravity that is not three
    finite numbers (each of these was taken and gave a TypeError mid-run, NaN, or a silent other model)."""
    with pytest.raises(ValueError, match=message):
        SimParams(**settings)


def test_a_state_of_another_model_is_refused_by_the_step():
    """A state of another size would be read past its arrays (a segfault, no message)."""
    model, other = model_with(27), model_with(30)
    solver = SolverPBF(model)
    with pytest.raises(ValueError, match=r"SolverPBF.step: state_in has 30 particle slots, the model 27"):
        solver.step(other.state(), model.state(), model.control())
    with pytest.raises(ValueError, match=r"SolverPBF.step: state_out has 30 particle slots, the model 27"):
        solver.step(model.state(), other.state(), model.control())


def test_whole_settings_are_kept_as_ints_and_gravity_as_floats():
    p = SimParams(iterations=3.0, max_neighbors=np.int64(100), gravity=[0, -981, 0], self_density=np.bool_(False))
    assert (p.iterations, p.max_neighbors, p.gravity) == (3, 100, (0.0, -981.0, 0.0))
    assert type(p.iterations) is int and type(p.max_neighbors) is int
    assert type(SimParams(dt=np.float32(0.01)).dt) is float
    with pytest.raises(ValueError, match=r"SuctionParams.gate_half_extent = -1.5 must be finite and > 0"):
        SuctionParams(gate_half_extent=-1.5)  # it switched the suction off without a word
    for bad in ("100", None, True):  # a bare TypeError without the field, or True taken as 1
        with pytest.raises(ValueError, match=rf"SuctionParams.strength = {bad!r} must be a number"):
            SuctionParams(strength=bad)


def test_adhesion_needs_the_wall_grid_and_the_settings_must_be_positive():
    scene = box_scene(size=(4.0, 4.0))
    with pytest.raises(ValueError, match=r"SimParams.adhesion = 100.0 needs the wall distance grid.*walls = 'mesh'"):
        Model.from_scene(scene, params=SimParams(adhesion=100.0, walls="mesh"))
    with pytest.raises(ValueError, match=r"needs particle_radius < kernel_radius"):
        SimParams(adhesion=100.0, particle_radius=1.2, wall_cell=0.05, boundary_query_distance=1.5)
    for name in ("cohesion", "adhesion"):
        with pytest.raises(ValueError, match=rf"SimParams.{name} = -1.0 is out of range"):
            SimParams(**{name: -1.0})


def test_the_strongest_adhesion_allowed_never_pulls_blood_into_the_tissue():
    """Adhesion acts like gravity, before the walls: in the built-in cavity the strongest pull allowed (particle_radius
    / dt² = 3000 cm/s²: a resting particle pulled its radius a step) for 300 steps leaves every particle outside the
    tissue by the exact mesh distance; a stronger one, which the walls cannot hold (a new user saw blood pulled
    through the 1 cm floor at 20 000), is refused."""
    from hemosuction.scenes.builtin import load_builtin

    with pytest.raises(ValueError, match=r"SimParams.adhesion = 3001.0 moves a particle resting on a wall .* at most "
                                         r"particle_radius / dt² = 3000 cm/s²"):
        SimParams(adhesion=3001.0)
    scene = load_builtin("case1")
    model = Model.from_scene(scene, params=SimParams(adhesion=3000.0))
    out, _ = run(model, model.state(), 300)
    x = out.particle_x.numpy()[out.particle_status.numpy() == 1]
    assert len(x) > 250 and (out.particle_status.numpy() == 3).sum() == 0
    mesh = wp.Mesh(points=model.mesh_points, indices=model.mesh_indices)
    d = wp.zeros(len(x), dtype=float)
    wp.launch(_signed_mesh_distance, len(x), inputs=[mesh.id, wp.array(x, dtype=wp.vec3)], outputs=[d])
    assert d.numpy().min() >= 0.5 * model.params.particle_radius


@wp.kernel
def _signed_mesh_distance(mesh: wp.uint64, x_in: wp.array(dtype=wp.vec3), d_out: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_point_sign_winding_number(mesh, x_in[i], 1.0e3)
    d_out[i] = wp.length(x_in[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v)) * q.sign


@pytest.mark.parametrize("gap", [1.0, 1.05, 1.09])
def test_cohesion_of_a_lone_pair_near_the_kernel_edge_stays_gentle(gap):
    """Two particles alone, no gravity, 1.0–1.09 cm apart (h = 1.1): surface tension pulls them together by less
    than a millimetre in a step (its density keeps each particle's own term, so n_i and K_ij stay bounded; without
    it a new user saw 3.3 cm, the speed cap)."""
    p = SimParams(gravity=(0.0, 0.0, 0.0), cohesion=3.0)
    model, _ = _free_block((2, 1, 1), p)
    x = np.array([[6.0, 6.0, 6.0], [6.0 + gap, 6.0, 6.0]])
    out, _ = run(model, model.state_with_particles(x), 1)
    moved = np.linalg.norm(out.particle_x.numpy()[-2:] - x, axis=1)
    assert moved.max() < 0.1
