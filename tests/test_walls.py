"""The walls as a signed-distance grid (pbf/walls.py) against the exact mesh query it replaces: distances, signs and
normals on the built-in cavity and on procedural ones, the settings that choose it, and a whole controlled episode
on each."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from hemosuction import kernels as K
from hemosuction.pbf import Model, SimParams
from hemosuction.pbf.walls import WallGrid
from hemosuction.scenes import procedural
from hemosuction.scenes.builtin import load_builtin

from _helpers import THIN_WALL_PATHS, thin_wall_model


@wp.kernel
def exact_distance(mesh: wp.uint64, x_in: wp.array(dtype=wp.vec3), d_out: wp.array(dtype=float),
                   n_out: wp.array(dtype=wp.vec3)):
    """The reference: the signed distance to the closest point of the mesh (winding-number sign), and the
    direction away from it."""
    i = wp.tid()
    q = wp.mesh_query_point_sign_winding_number(mesh, x_in[i], 1.0e3)
    d = x_in[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v)
    d_out[i] = wp.length(d) * q.sign
    n_out[i] = wp.normalize(d) * q.sign


@wp.kernel
def grid_distance(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x_in: wp.array(dtype=wp.vec3),
                  d_out: wp.array(dtype=float), g_out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    d_out[i] = K.wall_distance(sdf, origin, cell, x_in[i])
    g_out[i] = K.wall_gradient(sdf, origin, cell, x_in[i])


@wp.kernel
def grid_normals(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, smooth: int,
                 x_in: wp.array(dtype=wp.vec3), n_out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    n_out[i] = wp.normalize(K.wall_normal_direction(sdf, origin, cell, x_in[i], smooth))


def test_smooth_wall_normals_turn_continuously_across_the_grid_cells():
    """At points of case1 where particles touch the walls (0 < φ < r), moved onto the nearest cell face of the wall
    grid and nudged a hair (1e-4 cell) to either side: the cell normals (the gradient of the trilinear interpolant)
    jump there where the wall curves, by up to tens of degrees at an edge; the smooth ones (SimParams.wall_normals =
    "smooth") turn by less than 0.1°; both stay within a degree (median) of the mesh's exact direction."""
    model = Model.from_scene(load_builtin("case1"))
    g = model.walls
    exact_d, exact_n, _, _ = compare(model, n=20_000, seed=1)
    v = model.mesh_points.numpy()
    x = np.random.default_rng(1).uniform(v.min(axis=0) - 0.5, v.max(axis=0) + 0.5, size=(20_000, 3))
    band = (exact_d > 0.0) & (exact_d < 0.3)
    xb = x[band].astype(np.float64)
    assert len(xb) > 200
    origin = np.asarray(g.origin, float)
    face = origin[0] + np.round((xb[:, 0] - origin[0]) / g.cell) * g.cell
    sides = [xb.copy(), xb.copy()]
    sides[0][:, 0], sides[1][:, 0] = face - 1e-4 * g.cell, face + 1e-4 * g.cell
    for smooth, bound in ((0, None), (1, 0.1)):
        normals = []
        for pts in [xb, *sides]:
            n = wp.zeros(len(pts), dtype=wp.vec3)
            wp.launch(grid_normals, len(pts), inputs=[g.sdf, wp.vec3(*g.origin), g.cell, smooth,
                                                      wp.array(pts.astype(np.float32), dtype=wp.vec3)], outputs=[n])
            normals.append(n.numpy())
        jump = np.degrees(np.arccos(np.clip(np.sum(normals[1] * normals[2], axis=1), -1.0, 1.0)))
        if bound is None:  # measured: 6 % of the points jump by more than 0.1°, the largest by 42° (at an edge)
            assert (jump > 0.1).mean() > 0.02 and jump.max() > 5.0, np.percentile(jump, [50, 90, 100])
        else:
            assert jump.max() < bound, jump.max()
        angle = np.degrees(np.arccos(np.clip(np.sum(normals[0] * exact_n[band], axis=1), -1.0, 1.0)))
        assert np.median(angle) < 1.0, (smooth, np.percentile(angle, [50, 99]))


def compare(model: Model, n: int = 200_000, seed: int = 0):
    """Exact and grid φ, exact normal and grid ∇φ at random points of the model's tissue box grown by 0.5 cm."""
    v = model.mesh_points.numpy()
    rng = np.random.default_rng(seed)
    x = rng.uniform(v.min(axis=0) - 0.5, v.max(axis=0) + 0.5, size=(n, 3)).astype(np.float32)
    xa = wp.array(x, dtype=wp.vec3)
    exact_d, exact_n = wp.zeros(n, dtype=float), wp.zeros(n, dtype=wp.vec3)
    grid_d, grid_g = wp.zeros(n, dtype=float), wp.zeros(n, dtype=wp.vec3)
    wp.launch(exact_distance, n, inputs=[model.mesh.id, xa], outputs=[exact_d, exact_n])
    g = model.walls
    wp.launch(grid_distance, n, inputs=[g.sdf, wp.vec3(*g.origin), g.cell, xa], outputs=[grid_d, grid_g])
    return exact_d.numpy(), exact_n.numpy(), grid_d.numpy(), grid_g.numpy()


CAVITIES = ["case1", "trough-02", "bowl-03", "pools-05"]


def cavity(name: str):
    if name.startswith("case"):
        return load_builtin(name)
    kind, seed = name.split("-")
    return procedural.generate_cavity(kind, int(seed)).scene()


@pytest.mark.parametrize("name", CAVITIES)
def test_grid_distance_matches_the_mesh_query_where_particles_touch_the_walls(name):
    """At the default cell (0.05 cm), in the band where contacts happen (fluid side, φ < 0.35 cm): 99.9 % of the
    points within 0.01 cm of the exact distance, all within 0.02 cm (the worst: just off convex edges, where the
    grid reads φ long, and on the kinks of φ that start at concave edges, where it reads short); the sign right
    wherever |φ| > one cell; ∇φ within 4° of the exact normal for 95 % of the band (the rest turn with φ's kinks
    and around edges, within a cell)."""
    model = Model.from_scene(cavity(name), device="cpu")
    assert model.wall_model == "sdf" and model.walls.cell == 0.05
    d, n, gd, gg = compare(model)
    band = (d > -0.02) & (d < 0.35)
    assert band.sum() > 5_000
    err = gd[band] - d[band]
    assert np.quantile(np.abs(err), 0.999) <= 0.01
    assert np.abs(err).max() <= 0.02
    clear = np.abs(d) > model.walls.cell
    assert np.array_equal(np.sign(gd[clear]), np.sign(d[clear]))
    g = gg[band] / np.linalg.norm(gg[band], axis=1, keepdims=True)
    cos = np.sum(g * n[band], axis=1)
    assert np.quantile(cos, 0.05) >= np.cos(np.radians(4.0))


def test_grid_far_from_the_walls_is_coarse_and_beyond_it_a_lower_bound():
    """Beyond the exact band the grid holds the coarse grid's values, within its error bound (√3/2 of a coarse cell)
    of φ; outside the grid φ is only bounded: below the exact distance (a sphere trace cannot step through a wall)
    and above the particle radius (no push from there)."""
    from hemosuction.pbf.walls import COARSE, wall_band

    model = Model.from_scene(load_builtin("case1"), device="cpu")
    d, _, gd, _ = compare(model, n=50_000, seed=3)
    far = np.abs(d) > wall_band(model.params.particle_radius, model.walls.cell)
    assert np.abs(gd[far] - d[far]).max() <= 0.5 * np.sqrt(3.0) * COARSE * model.walls.cell
    assert np.array_equal(np.sign(gd[far]), np.sign(d[far]))
    x_far = np.array([[5.0, 8.5, 4.0], [5.0, 5.0, 4.0], [-3.0, 2.0, 4.0]], np.float32)
    xa = wp.array(x_far, dtype=wp.vec3)
    gd, gg = wp.zeros(3, dtype=float), wp.zeros(3, dtype=wp.vec3)
    g = model.walls
    wp.launch(grid_distance, 3, inputs=[g.sdf, wp.vec3(*g.origin), g.cell, xa], outputs=[gd, gg])
    assert np.all(gd.numpy() > model.params.particle_radius)
    assert np.all(gd.numpy() <= [7.5, 4.0, 3.0 + 1e-4])


@wp.kernel
def grid_distance_and_derivative(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float,
                                 x_in: wp.array(dtype=wp.vec3), d_out: wp.array(dtype=float),
                                 g_out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    d, g = K.wall_distance_and_derivative(sdf, origin, cell, x_in[i])
    d_out[i] = d
    g_out[i] = g


@wp.kernel
def grid_distance_only(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x_in: wp.array(dtype=wp.vec3),
                       d_out: wp.array(dtype=float)):
    i = wp.tid()
    d_out[i] = K.wall_distance(sdf, origin, cell, x_in[i])


def test_wall_distance_derivative_is_the_adjoint_of_the_distance():
    """``wall_distance_and_derivative`` gives ``wall_distance``'s φ bit for bit and, as its derivative, what Warp's
    generated adjoint of ``wall_distance`` gives (within float rounding): the trilinear gradient inside the grid,
    with the clamped directions held and the lower bound's derivative beyond it (most of these points lie beyond
    it, some of them in each branch of the bound)."""
    model = Model.from_scene(load_builtin("case1"), device="cpu")
    g = model.walls
    v = model.mesh_points.numpy()
    x = np.random.default_rng(7).uniform(v.min(axis=0) - 3.0, v.max(axis=0) + 3.0, (20_000, 3)).astype(np.float32)
    xa = wp.array(x, dtype=wp.vec3, requires_grad=True)
    d = wp.zeros(len(x), dtype=float, requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(grid_distance_only, len(x), inputs=[g.sdf, wp.vec3(*g.origin), g.cell, xa], outputs=[d])
    tape.backward(grads={d: wp.ones(len(x), dtype=float)})
    d2, g2 = wp.zeros(len(x), dtype=float), wp.zeros(len(x), dtype=wp.vec3)
    wp.launch(grid_distance_and_derivative, len(x), inputs=[g.sdf, wp.vec3(*g.origin), g.cell, wp.array(x, dtype=wp.vec3)],
              outputs=[d2, g2])
    np.testing.assert_array_equal(d2.numpy(), d.numpy())
    q = (x - np.asarray(g.origin)) / g.cell
    beyond = ((q < 0.0) | (q >= np.array(g.sdf.shape) - 1)).any(axis=1)
    assert 0.2 < beyond.mean() < 0.9
    auto = xa.grad.numpy()
    assert np.abs(auto[beyond]).max() > 0.5 and np.abs(auto[~beyond]).max() > 0.5
    np.testing.assert_allclose(g2.numpy(), auto, atol=2e-5)


@pytest.mark.parametrize("pushes", [2, 4])
def test_hand_written_wall_adjoint_matches_warps(pushes):
    """``apply_wall_contacts_backward`` (the solver's adjoint of the frictionless grid walls with the cell normals)
    gives what Warp's generated adjoint of ``apply_wall_contacts`` gives, within float rounding, for particles near
    case1's walls that cross them, are pushed out from inside and from outside, or leave the domain box (whose clamp
    stops the gradient of the clamped coordinate); with ``wall_pushes`` 4, for particles pushed three and four times
    too (the adjoint took only the first three projections)."""
    model = Model.from_scene(load_builtin("case1"), device="cpu")
    g, p = model.walls, model.params
    origin = wp.vec3(*g.origin)
    rng = np.random.default_rng(11)
    v = model.mesh_points.numpy()
    pts = rng.uniform(v.min(axis=0) - 0.3, v.max(axis=0) + 0.3, (200_000, 3)).astype(np.float32)
    d, _ = wp.zeros(len(pts), dtype=float), None
    wp.launch(grid_distance_only, len(pts), inputs=[g.sdf, origin, g.cell, wp.array(pts, dtype=wp.vec3)],
              outputs=[d])
    d = d.numpy()
    x_prev = pts[(d > 0.05) & (d < 0.5)][:3000]
    x_in = x_prev + rng.normal(0.0, 0.25, x_prev.shape).astype(np.float32)
    hi = np.asarray(model.domain_max, np.float32)
    x_in[:40, 1] = hi[1] + 0.5  # out of the top of the domain box
    n = len(x_prev)
    lo_v, hi_v = wp.vec3(*model.domain_min), wp.vec3(*model.domain_max)
    walls = [g.sdf, origin, g.cell, p.particle_radius, lo_v, hi_v, 0.0, 0]
    xp, xi = wp.array(x_prev, dtype=wp.vec3, requires_grad=True), wp.array(x_in, dtype=wp.vec3, requires_grad=True)
    status = wp.array(np.r_[np.zeros(5, np.int32), np.ones(n - 5, np.int32)], dtype=int)  # 5 not active
    kind, normal = wp.zeros((n, K.CONTACT_SLOTS), dtype=int), wp.zeros((n, K.CONTACT_SLOTS), dtype=wp.vec3)
    point, x_out = wp.zeros((n, K.CROSSING_SLOTS), dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3)
    wp.launch(K.find_wall_contacts, n, inputs=[0, *walls, pushes, xp, xi, status],
              outputs=[kind, normal, point, x_out])
    k = kind.numpy()
    assert all((k == c).any() for c in (K.boundary.CONTACT_CROSSED, K.boundary.CONTACT_OUTSIDE,
                                          K.boundary.CONTACT_INSIDE))
    assert (k[:, pushes] != K.boundary.CONTACT_NONE).sum() >= 3  # the last push a pass may make, made
    top = hi[1] - p.particle_radius
    assert (x_out.numpy()[5:40, 1] == np.float32(top)).sum() >= 20  # the others crossed the tissue on the way
    seed = wp.array(rng.normal(size=(n, 3)).astype(np.float32), dtype=wp.vec3)
    inputs = [*walls, xp, xi, status, kind, normal, point]
    adj_inputs = [None] * len(inputs)
    adj_inputs[8], adj_inputs[9] = xp.grad, xi.grad
    wp.launch(K.apply_wall_contacts, n, inputs=inputs, outputs=[wp.zeros(n, dtype=wp.vec3)], adj_inputs=adj_inputs,
              adj_outputs=[seed], adjoint=True)
    hand = wp.array(np.ones((n, 3), np.float32), dtype=wp.vec3)  # added to, as a generated adjoint adds
    wp.launch(K.apply_wall_contacts_backward, n, inputs=[*walls[:6], xi, status, kind, normal, point, seed],
              outputs=[hand])
    auto = xi.grad.numpy()
    assert not xp.grad.numpy().any()  # without friction the start of the step gets no gradient
    np.testing.assert_allclose(hand.numpy() - 1.0, auto, atol=2e-5 * np.abs(auto).max())
    np.testing.assert_array_equal(auto[:5], seed.numpy()[:5])  # not active: passed through
    assert np.abs(auto - seed.numpy()).max() > 0.5  # the projections act on the gradient


def test_a_second_crossing_has_the_gradient_of_both_planes():
    """A slide along a crossed floor into a thin wall beside it, past its middle, goes onto the wall's near face too
    (a second crossing, slot 1, with its own surface point). The written-out adjoint gives what Warp's generated one
    gives, and both what central differences of the boundary pass give: the two planes' projections, I − n₂n₂ᵀ
    after I − n₁n₁ᵀ (the floor's normal y and the wall's x both drop out)."""
    model = thin_wall_model("sdf")
    g, p = model.walls, model.params
    walls = [g.sdf, wp.vec3(*g.origin), g.cell, p.particle_radius, wp.vec3(*model.domain_min),
             wp.vec3(*model.domain_max), 0.0, 0]
    x_prev, x_in = THIN_WALL_PATHS[:, 0], THIN_WALL_PATHS[:, 1]
    n = len(x_prev)
    status = wp.ones(n, dtype=int)

    def boundary_pass(x):
        kind, normal = wp.zeros((n, K.CONTACT_SLOTS), dtype=int), wp.zeros((n, K.CONTACT_SLOTS), dtype=wp.vec3)
        point, out = wp.zeros((n, K.CROSSING_SLOTS), dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3)
        wp.launch(K.find_wall_contacts, n, inputs=[0, *walls, p.wall_pushes, wp.array(x_prev, dtype=wp.vec3),
                                                   wp.array(x, dtype=wp.vec3), status],
                  outputs=[kind, normal, point, out])
        return kind, normal, point, out.numpy()

    kind, normal, point, y = boundary_pass(x_in)
    assert (kind.numpy()[:, :2] == K.boundary.CONTACT_CROSSED).all()  # the floor, then the wall's near face
    np.testing.assert_allclose(y[:, :2], [[2.0 + p.particle_radius, 1.0 + p.particle_radius]] * n, atol=2e-3)
    seed = np.random.default_rng(3).normal(size=(n, 3)).astype(np.float32)
    xi = wp.array(x_in, dtype=wp.vec3, requires_grad=True)
    xp = wp.array(x_prev, dtype=wp.vec3, requires_grad=True)
    inputs = [*walls, xp, xi, status, kind, normal, point]
    adj_inputs = [None] * len(inputs)
    adj_inputs[8], adj_inputs[9] = xp.grad, xi.grad
    replay = wp.zeros(n, dtype=wp.vec3)
    wp.launch(K.apply_wall_contacts, n, inputs=inputs, outputs=[replay])
    np.testing.assert_array_equal(replay.numpy(), y)  # the differentiable pass replays both crossings, bit for bit
    wp.launch(K.apply_wall_contacts, n, inputs=inputs, outputs=[wp.zeros(n, dtype=wp.vec3)], adj_inputs=adj_inputs,
              adj_outputs=[wp.array(seed, dtype=wp.vec3)], adjoint=True)
    hand = wp.zeros(n, dtype=wp.vec3)
    wp.launch(K.apply_wall_contacts_backward, n,
              inputs=[*walls[:6], xi, status, kind, normal, point, wp.array(seed, dtype=wp.vec3)], outputs=[hand])
    eps = 1e-3
    fd = np.zeros((n, 3))
    for a in range(3):
        dx = np.zeros((n, 3), np.float32)
        dx[:, a] = eps
        fd[:, a] = ((boundary_pass(x_in + dx)[3] - boundary_pass(x_in - dx)[3]) * seed).sum(axis=1) / (2 * eps)
    np.testing.assert_allclose(hand.numpy(), xi.grad.numpy(), atol=1e-5)
    np.testing.assert_allclose(hand.numpy(), fd, atol=2e-3)
    np.testing.assert_allclose(hand.numpy()[:, :2], 0.0, atol=1e-4)  # both planes' normals drop out (the grid's
    np.testing.assert_allclose(hand.numpy()[:, 2], seed[:, 2], atol=1e-4)  # normals within 1e-4 of the axes)


def test_grids_are_built_once_per_solid_and_setting():
    """Two models of one cavity share one grid; another cell, or another cavity, gets its own."""
    scene = load_builtin("case1")
    a = Model.from_scene(scene, device="cpu")
    b = Model.from_scene(scene, num_worlds=3, device="cpu")
    c = Model.from_scene(scene, params=SimParams(wall_cell=0.1), device="cpu")
    d = Model.from_scene(load_builtin("case2"), device="cpu")  # the same tissue, another bleed
    e = Model.from_scene(cavity("bowl-03"), device="cpu")
    assert a.walls is b.walls and a.walls is d.walls
    assert c.walls is not a.walls and c.walls.cell == 0.1 and c.walls.dims[0] < a.walls.dims[0]
    assert e.walls is not a.walls
    assert Model.from_scene(scene, params=SimParams(walls="mesh"), device="cpu").walls is None


@pytest.mark.parametrize("field, value, message", [
    ("walls", "voxels", "SimParams.walls = 'voxels' must be 'auto', 'sdf' or 'mesh'"),
    ("wall_cell", 0.0, "SimParams.wall_cell = 0.0 is out of range"),
    ("wall_cell", 0.5, "SimParams.wall_cell = 0.5 is out of range"),
    ("wall_cell", float("nan"), "SimParams.wall_cell = nan is out of range"),
    ("wall_normals", "exact", "SimParams.wall_normals = 'exact' must be 'cell' or 'smooth'"),
])
def test_bad_wall_settings_are_refused(field, value, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SimParams(**{field: value})


def test_a_grid_too_large_is_refused_or_left_to_the_mesh(monkeypatch):
    """A grid that would not fit: ``walls="sdf"`` refuses it before anything is sampled, naming wall_cell;
    ``"auto"`` (the default) meets those walls with the mesh query instead, and says so in ``wall_model``."""
    from hemosuction.pbf import walls

    monkeypatch.setattr(walls, "MAX_WALL_CELLS", 100_000)
    with pytest.raises(ValueError, match=r"SimParams.wall_cell = 0.04 cm: .* cells \(at most 100,000\)"):
        Model.from_scene(load_builtin("case1"), params=SimParams(walls="sdf", wall_cell=0.04), device="cpu")
    model = Model.from_scene(load_builtin("case1"), params=SimParams(wall_cell=0.04), device="cpu")
    assert model.walls is None and model.wall_model == "mesh"
    assert Model.from_scene(load_builtin("case1"), params=SimParams(wall_cell=0.3), device="cpu").wall_model == "sdf"


def test_bleeding_cavity_keeps_its_blood_out_of_the_tissue():
    """The built-in cavity's bleed for 300 steps: with either wall model every active particle stays outside the
    tissue by the exact mesh distance (none nearer than half the radius; the mesh's own passes leave a particle at
    a concave corner 0.05 cm short of the radius, the grid no nearer than that) and none is lost, and the two wall models
    leave the blood in the same place to within half a centimetre (the flow is chaotic; its mean is not)."""
    from hemosuction.pbf import SolverPBF

    scene = load_builtin("case1")
    reference = Model.from_scene(scene, params=SimParams(walls="mesh"), device="cpu")
    centroids, nearest = {}, {}
    for walls in ("sdf", "mesh"):
        model = Model.from_scene(scene, params=SimParams(walls=walls), device="cpu")
        solver = SolverPBF(model)
        a, b = model.state(), model.state()
        control = model.control()
        control.suction = False
        for _ in range(300):
            solver.step(a, b, control)
            a, b = b, a
        st = a.particle_status.numpy()
        x = a.particle_x.numpy()[st == 1]
        assert (st == 3).sum() == 0 and len(x) > 250, walls
        xa = wp.array(x, dtype=wp.vec3)
        d, n = wp.zeros(len(x), dtype=float), wp.zeros(len(x), dtype=wp.vec3)
        wp.launch(exact_distance, len(x), inputs=[reference.mesh.id, xa], outputs=[d, n])
        assert d.numpy().min() >= 0.5 * model.params.particle_radius, walls
        centroids[walls] = x.mean(axis=0)
        nearest[walls] = d.numpy().min()
    assert np.linalg.norm(centroids["sdf"] - centroids["mesh"]) < 0.5
    assert nearest["sdf"] >= nearest["mesh"] - 0.01


def test_a_grid_built_in_slabs_is_the_same_grid(monkeypatch):
    """A build runs slab by slab so that a Ctrl-C gets through on a slow CPU; slabs of any size give the same
    grid, bit for bit."""
    from hemosuction.pbf import walls

    scene = load_builtin("case1")
    whole = Model.from_scene(scene, device="cpu").walls
    monkeypatch.setattr(walls, "_CACHE", {})
    monkeypatch.setattr(walls, "SLAB_CELLS", 5_000)
    thin = Model.from_scene(scene, device="cpu").walls
    assert thin is not whole and thin.build_seconds > 0.0
    np.testing.assert_array_equal(thin.sdf.numpy(), whole.sdf.numpy())


def test_the_grid_cache_is_bounded_in_bytes(monkeypatch):
    """The process keeps grids for reuse up to CACHE_BYTES: beyond it the oldest go (a model keeps its own)."""
    from hemosuction.pbf import walls

    monkeypatch.setattr(walls, "_CACHE", {})
    a = Model.from_scene(load_builtin("case1"), device="cpu")
    monkeypatch.setattr(walls, "CACHE_BYTES", a.walls.nbytes + 1)
    b = Model.from_scene(cavity("bowl-03"), params=SimParams(wall_cell=0.1), device="cpu")
    assert list(walls._CACHE.values()) == [b.walls]
    assert a.walls.sdf.shape == a.walls.dims  # still the model's
    assert Model.from_scene(load_builtin("case1"), device="cpu").walls is not a.walls  # built again


def test_numbers_that_are_not_numbers_are_refused_by_name():
    with pytest.raises(ValueError, match=r"SimParams.wall_cell = '0.05' must be a number"):
        SimParams(wall_cell="0.05")
    with pytest.raises(ValueError, match=r"SimParams.wall_cell = True must be a number"):
        SimParams(wall_cell=True)
    with pytest.raises(ValueError, match=r"must lie in \(0, particle_radius = 0.3\] cm"):
        SimParams(wall_cell=1.0)


def test_model_wall_distance_from_the_grid_and_from_the_mesh_agree():
    """``Model.wall_distance``: φ at points near case1's walls from its grid and, for a model with the mesh walls,
    from the mesh: the same within the grid's error, negative inside the tissue."""
    grid = Model.from_scene(load_builtin("case1"), device="cpu")
    mesh = Model.from_scene(load_builtin("case1"), params=SimParams(walls="mesh"), device="cpu")
    assert grid.walls is not None and mesh.walls is None
    v = grid.mesh_points.numpy()
    x = np.random.default_rng(5).uniform(v.min(axis=0), v.max(axis=0), (4000, 3))
    dg, dm = grid.wall_distance(x), mesh.wall_distance(x.reshape(40, 100, 3))
    assert dm.shape == (40, 100)
    near = np.abs(dm.ravel()) < 0.3
    assert near.sum() > 100 and (dm < -0.3).sum() > 100
    assert np.abs(dg[near] - dm.ravel()[near]).max() < 0.02


def test_a_nozzle_held_inside_tissue_above_the_tool_box_is_counted_and_warned_about(tmp_path):
    """The tip rides on the tissue's top (ToolConstraints.floor), but where the tissue reaches above the tool box's
    top it is held at that top, inside: in a bowl whose toolMax is lowered below the sloping side under the fixed
    emission point, the episode counts those steps (and how deep) and `hemosuction run` warns, naming the fix; with
    the bowl's own tool box, and on case1, the count is 0."""
    import json
    import subprocess
    import sys

    from hemosuction.mpc import Episode, EpisodeSettings

    bowl = procedural.generate_cavity("bowl", 1)
    r = Episode(bowl.scene(), "fixed-emission", EpisodeSettings(warmup=5, steps=10), device="cpu").run()[0][0]
    assert r.steps_in_tissue == 0
    r = Episode(load_builtin("case1"), "fixed-emission", EpisodeSettings(warmup=5, steps=10), device="cpu").run()[0][0]
    assert r.steps_in_tissue == 0
    stage = procedural.write_cavity("bowl", 1, tmp_path / "bowl.usda")
    text = stage.read_text()
    assert "hemosuction:toolMax = (9.234547, 9, 10.397114)" in text  # the side under the emission point: 1.96 cm
    stage.write_text(text.replace("hemosuction:toolMax = (9.234547, 9, 10.397114)",
                                  "hemosuction:toolMax = (9.234547, 1.5, 10.397114)"))
    proc = subprocess.run([sys.executable, "-m", "hemosuction.tools.cli", "run", "--scene", str(stage), "--policy",
                           "fixed-emission", "--warmup", "5", "--steps", "10", "--device", "cpu", "--json",
                           str(tmp_path / "out.json")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads((tmp_path / "out.json").read_text())
    assert any("inside the tissue at 11 of 11 steps" in w and "toolMax" in w for w in data["warnings"])
    assert data["variants"][0]["steps_in_tissue"] == 11 and 0.3 < data["variants"][0]["deepest_in_tissue"] < 0.6


def test_the_grid_cache_keeps_the_grid_used_last(monkeypatch):
    """A full cache drops the grid least recently used, not the one built first: case1's grid, used again after
    another was built, stays when a third comes (dropped by age, case2's model rebuilt it, and two models of one
    solid held two grids: the test above failed when other tests had filled the cache first)."""
    import hemosuction.pbf.walls as walls

    monkeypatch.setattr(walls, "_CACHE", {})
    monkeypatch.setattr(walls, "_CACHE_SIZE", 2)
    scene = load_builtin("case1")
    a = Model.from_scene(scene, device="cpu")
    Model.from_scene(scene, params=SimParams(wall_cell=0.1), device="cpu")
    assert Model.from_scene(scene, device="cpu").walls is a.walls  # used again: now the most recent
    Model.from_scene(scene, params=SimParams(wall_cell=0.2), device="cpu")  # a third: the 0.1 grid goes
    assert Model.from_scene(load_builtin("case2"), device="cpu").walls is a.walls
    assert len(walls._CACHE) == 2
