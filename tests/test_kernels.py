"""Every differentiable kernel against central finite differences (``warp.autograd.gradcheck``), and the
non-differentiable ones against references."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from warp.autograd import gradcheck

from hemosuction import kernels as K
from hemosuction.pbf import SimParams, emitter_data
from hemosuction.scenes import EmitterSpec
from hemosuction.scenes.box import box_solid

from _helpers import brute_neighbors, nan_scalars, nan_vec3, neighbor_arrays, neighbor_rows

P = SimParams()
H = P.kernel_radius
RNG_SEED = 7


def cluster(n=12, spread=1.6, seed=RNG_SEED, offset=(0.0, 0.0, 0.0)):
    """Random particles in a cube of side ``spread`` [cm], at least 0.2 apart and no pair within 0.05 of the kernel
    radius (where the kernels' second derivatives jump, so finite differences would be off by O(eps))."""
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform(0, spread, 3)
        d = [np.linalg.norm(p - q) for q in pts]
        if all(r > 0.2 and abs(r - H) > 0.05 for r in d):
            pts.append(p)
    return np.asarray(pts, np.float32) + np.asarray(offset, np.float32)


def vec3(x, rg=True):
    return wp.array(np.asarray(x, np.float32), dtype=wp.vec3, requires_grad=rg)


def scalars(x, rg=True):
    return wp.array(np.asarray(x, np.float32), dtype=float, requires_grad=rg)


def status(n, value=1):
    return wp.array(np.full(n, value, np.int32), dtype=int)


def check(kernel, dim, inputs, outputs, eps=1e-3, atol=2e-3, rtol=2e-2):
    assert gradcheck(kernel, dim=dim, inputs=inputs, outputs=outputs, eps=eps, atol=atol, rtol=rtol,
                     raise_exception=False, show_summary=True), f"gradcheck failed for {kernel.key}"


def partials(n, dtype=float):
    """Zeroed partial sums of shape (n, PARTIALS) (kernels/density.py)."""
    return wp.zeros((n, K.PARTIALS), dtype=dtype, requires_grad=True)


def small_deltas(n, seed, threads):
    """Partial sums of a previous iteration's Δx [cm] in the slots that ``threads`` threads a row write (the others
    0, as the solver leaves them), small enough to keep every pair off the kernel radius."""
    d = np.zeros((n, K.PARTIALS, 3))
    d[:, :threads] = np.random.default_rng(seed).normal(0.0, 0.004, (n, threads, 3))
    return vec3(d)


def density_inputs(x, threads, apply, delta):
    nbr, cnt = neighbor_arrays(x, P.search_radius)
    return [0, H, 1.0, 1.0, 0.0, threads, apply, vec3(x), delta, status(len(x)), nbr, cnt]


@pytest.mark.parametrize("threads", [1, 3])
@pytest.mark.parametrize("apply", [0, 1])
def test_gradcheck_accumulate_density(threads, apply):
    """ρ, ∇_i C_i and Σ|∇_j C_i|² have the gradients of their finite differences, one thread a row or split, at the
    positions given or at those corrected by a previous Δx on the fly (then also written out)."""
    x = cluster()
    n = len(x)
    x_out = nan_vec3(n) if apply else vec3(np.zeros((n, 3)))  # not written without a Δx to apply
    check(K.accumulate_density, (n, threads), density_inputs(x, threads, apply, small_deltas(n, 3, threads)),
          [x_out, partials(n), partials(n, wp.vec3), partials(n)])


def random_density_sums(n, seed, threads):
    """Partial sums of ρ, ∇_i C_i and Σ|∇_j C_i|² spread over the slots of ``threads`` threads a row (the others 0),
    with C ≠ 0 and λ well conditioned."""
    rng = np.random.default_rng(seed)
    shape = (n, threads)
    sums = [rng.uniform(0.1, 0.5, shape), rng.normal(0.0, 0.3, (*shape, 3)), rng.uniform(0.05, 0.5, shape)]
    full = [np.zeros((n, K.PARTIALS, *a.shape[2:])) for a in sums]
    for f, a in zip(full, sums):
        f[:, :threads] = a
    return [scalars(full[0]), vec3(full[1]), scalars(full[2])]


def expected_lambda(sums, relaxation=0.7):
    """λ = −C / (|Σ∇_i C|² + Σ|∇_j C|² + ε) of every particle from its partial sums, in float64."""
    rho, g, g2 = (a.numpy().astype(np.float64).sum(axis=1) for a in sums)
    return -(rho - 1.0) / ((g * g).sum(axis=1) + g2 + relaxation)


def delta_inputs(x, threads, sums, lam=None):
    nbr, cnt = neighbor_arrays(x, P.search_radius)
    lam = scalars(expected_lambda(sums)) if lam is None else lam
    return [0, H, 1.0, 1.0, 0.7, 0.1, 0.3 * H, 4.0, threads, vec3(x), status(len(x)), *sums, lam, nbr, cnt]


@pytest.mark.parametrize("threads", [1, 3])
def test_gradcheck_accumulate_delta(threads):
    """Δx with s_corr is differentiated correctly in the positions and in λ, which split rows compute inside from
    every partial slot of the density sums (λ = −C / (Σ|∇C|² + ε)) and one thread a row reads (as
    ``accumulate_density`` wrote it)."""
    x = cluster()
    n = len(x)
    lam_out = nan_scalars(n) if threads > 1 else scalars(np.zeros(n))  # written only by split rows
    check(K.accumulate_delta, (n, threads), delta_inputs(x, threads, random_density_sums(n, 1, threads)),
          [lam_out, partials(n, wp.vec3)])


@pytest.mark.parametrize("threads", [1, 3])
def test_lambda_is_minus_c_over_gradient_norm(threads):
    """λ is −C / (|Σ∇_i C|² + Σ|∇_j C|² + ε) from all the row's partial slots, and 0 where inactive, as the Δx pass
    writes it when rows are split and as ``compute_lambdas`` does (one thread a row)."""
    x = cluster()
    n = len(x)
    sums = random_density_sums(n, 4, threads)
    active = wp.array(np.r_[np.zeros(1, np.int32), np.ones(n - 1, np.int32)], dtype=int)
    lams = [nan_scalars(n), nan_scalars(n)]
    wp.launch(K.compute_lambdas, n, inputs=[0, 1.0, 0.7, threads, active, *sums], outputs=[lams[0]])
    if threads > 1:
        inputs = delta_inputs(x, threads, sums, lam=nan_scalars(n))
        inputs[10] = active
        wp.launch(K.accumulate_delta, (n, threads), inputs=inputs, outputs=[lams[1], partials(n, wp.vec3)])
    else:
        lams.pop()
    for lam in lams:
        assert lam.numpy()[0] == 0.0
        np.testing.assert_allclose(lam.numpy()[1:], expected_lambda(sums)[1:], rtol=1e-5)
    if threads > 1:
        np.testing.assert_array_equal(lams[0].numpy(), lams[1].numpy())  # the same function


def test_gradcheck_compute_lambdas():
    """λ of ``compute_lambdas`` is differentiated correctly in every partial slot of the density sums."""
    n = 12
    check(K.compute_lambdas, n, [0, 1.0, 0.7, 3, status(n), *random_density_sums(n, 2, 3)], [nan_scalars(n)])


def test_gradcheck_apply_delta():
    """x + Σ partial Δx passes gradients to the position and to every partial sum."""
    rng = np.random.default_rng(3)
    check(K.apply_delta, 8, [0, vec3(rng.normal(size=(8, 3))), vec3(rng.normal(size=(8, K.PARTIALS, 3)))],
          [nan_vec3(8)])


@pytest.mark.parametrize("coincident", [False, True])
@pytest.mark.parametrize("threads", [1, 3])
def test_hand_written_adjoints_match_warps(threads, coincident):
    """One solver iteration as the solver launches it (density sums at x + Δx_prev applied on the fly, Δx with λ
    inside, x + Δx): the hand-written adjoints give the gradients Warp generates for it, for a random gradient of
    the corrected positions, one thread a row or split; also with two particles on one point, whose pair gradient
    is ``spiky_grad_pair``'s fixed one."""
    x = cluster(16, spread=1.8, seed=5)
    n = len(x)
    rng = np.random.default_rng(21)
    dim = (n, threads)
    x_prev, d_prev = vec3(x), small_deltas(n, 8, threads)
    if coincident:  # particle 1 where particle 0 is, after the previous Δx too
        x[1] = x[0]
        d = d_prev.numpy()
        d[1] = d[0]
        x_prev, d_prev = vec3(x), vec3(d)
    x_k, lam, d_k, x_next = nan_vec3(n), nan_scalars(n), partials(n, wp.vec3), nan_vec3(n)
    sums = [partials(n), partials(n, wp.vec3), partials(n)]
    seed = wp.array(rng.normal(size=(n, 3)).astype(np.float32), dtype=wp.vec3)
    d_in = density_inputs(x, threads, 1, d_prev)
    d_in[7] = x_prev
    nbr, cnt = d_in[10], d_in[11]
    tape = wp.Tape()
    with tape:  # as the solver launches them: λ by a pass of its own (one thread a row) or inside the Δx pass
        wp.launch(K.accumulate_density, dim, inputs=d_in, outputs=[x_k, *sums])
        if threads == 1:
            wp.launch(K.compute_lambdas, n, inputs=[0, 1.0, 0.7, threads, status(n), *sums], outputs=[lam])
        e_in = delta_inputs(x, threads, sums, lam=lam)
        e_in[9] = x_k
        wp.launch(K.accumulate_delta, dim, inputs=e_in, outputs=[lam, d_k])
        wp.launch(K.apply_delta, n, inputs=[0, x_k, d_k], outputs=[x_next])
    tape.backward(grads={x_next: seed})
    auto_x, auto_d = x_prev.grad.numpy(), d_prev.grad.numpy()

    adj_x, adj_lam = wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=float)
    st = status(n)
    wp.launch(K.accumulate_delta_backward, dim, inputs=[H, 1.0, 1.0, 0.1, 0.3 * H, 4.0, threads, x_k, st, lam, nbr,
                                                        cnt, seed], outputs=[adj_x, adj_lam])
    wp.launch(K.accumulate_density_backward, dim, inputs=[H, 1.0, 1.0, 0.7, threads, x_k, st, *sums, nbr, cnt,
                                                          adj_lam], outputs=[adj_x])
    hand = adj_x.numpy()  # x_k = x_prev + Σ Δ_prev: its gradient is that of x_prev and of every slot of Δ_prev
    assert np.abs(hand - seed.numpy()).max() > 0.1  # more than the pass-through of x + Δx
    np.testing.assert_allclose(hand, auto_x, rtol=1e-4, atol=1e-4 * np.abs(auto_x).max())
    for t in range(threads):  # the slots the rows write; the others are not read
        np.testing.assert_allclose(hand, auto_d[:, t], rtol=1e-4, atol=1e-4 * np.abs(auto_x).max())
    assert not auto_d[:, threads:].any()


def test_partial_sums_add_up_to_the_whole():
    """Split over 3 threads, the partial sums of ρ add up to the one-thread sum, and more than one slot is used."""
    x = cluster()
    n = len(x)
    sums = []
    for threads in (1, 3):
        out = [vec3(np.zeros((n, 3))), partials(n), partials(n, wp.vec3), partials(n)]
        inputs = density_inputs(x, threads, 0, partials(n, wp.vec3))
        inputs[4] = 1.0
        wp.launch(K.accumulate_density, (n, threads), inputs=inputs, outputs=out)
        sums.append(out[1].numpy())
    assert np.count_nonzero(sums[0][:, 1:]) == 0
    assert np.count_nonzero(sums[1][:, 1:]) > 0
    np.testing.assert_allclose(sums[1].sum(axis=1), sums[0][:, 0], rtol=1e-5)


def _nozzle(e):
    return wp.array(np.asarray([[e]], np.float32), dtype=wp.vec3, requires_grad=True)


def test_gradcheck_apply_suction():
    """The gated Gaussian lift and the pull are differentiated in particle and nozzle positions."""
    rng = np.random.default_rng(4)
    x = rng.uniform([1.0, 1.0, 1.0], [3.0, 2.5, 3.0], (16, 3))
    check(K.apply_suction, 16,
          [0, 16, 100.0, 0.7, 0.7, 4.0, 2.0, 1.5, 0.5, 1.0, vec3(x), status(16), _nozzle([2.0, 1.2, 2.0]), 0],
          [nan_vec3(16)], eps=1e-3, atol=5e-3, rtol=2e-2)


def test_apply_suction_gradient_is_finite_far_from_the_nozzle():
    """A particle 40 cm from the nozzle (80 gate widths) is not moved, and its gradient is exactly the identity: the
    gates' logistic would overflow to inf there and make the derivative NaN."""
    x = np.array([[42.0, 1.2, 2.0], [2.0, 1.3, 2.0], [2.0, 1.2, -38.0]])
    xa, e = vec3(x), _nozzle([2.0, 1.2, 2.0])
    out = nan_vec3(3)
    tape = wp.Tape()
    with tape:
        wp.launch(K.apply_suction, 3, inputs=[0, 3, 100.0, 0.7, 0.7, 4.0, 2.0, 1.5, 0.5, 1.0, xa, status(3), e, 0],
                  outputs=[out])
    tape.backward(grads={out: wp.array(np.ones((3, 3), np.float32), dtype=wp.vec3)})
    g = xa.grad.numpy()
    np.testing.assert_array_equal(out.numpy()[[0, 2]], x[[0, 2]].astype(np.float32))
    np.testing.assert_array_equal(g[[0, 2]], np.ones((2, 3), np.float32))
    assert np.isfinite(g).all() and np.isfinite(e.grad.numpy()).all()
    assert np.abs(g[1] - 1.0).max() > 1e-3  # the particle under the nozzle is moved, and its gradient shows it


@pytest.fixture(scope="module")
def slab():
    v, f = box_solid([0.0, 0.0, 0.0], [4.0, 1.0, 4.0])
    points = wp.array(v.astype(np.float32), dtype=wp.vec3)
    indices = wp.array(f.ravel().astype(np.int32), dtype=int)
    return wp.Mesh(points=points, indices=indices), points, indices


def contacts(slab, x_prev, x, st=None, box=(-10.0, 10.0)):
    """The contact faces of ``find_contacts`` for particles that moved from ``x_prev`` to ``x``, and the projected
    positions it writes."""
    mesh, points, indices = slab
    n = len(x)
    face = wp.full((n, K.CONTACT_SLOTS), -7, dtype=int)
    kind = wp.full((n, K.CONTACT_SLOTS), -7, dtype=int)
    out = nan_vec3(n, requires_grad=False)
    wp.launch(K.find_contacts, n, inputs=[0, mesh.id, points, indices, 0.3, 1.0, wp.vec3(box[0]), wp.vec3(box[1]), 2,
                                          vec3(x_prev, False), vec3(x, False), status(n) if st is None else st],
              outputs=[face, kind, out])
    contacts.positions = out.numpy()
    return face, kind


def test_find_contacts_writes_what_apply_contacts_computes(slab):
    """The positions ``find_contacts`` writes are ``apply_contacts``'s output on its faces, bit for bit (the solver
    launches only the first forward), for inside, near, free, tunnelling, out-of-box and inactive particles."""
    mesh, points, indices = slab
    x = np.array([[1.0, 0.7, 1.5], [2.0, 1.1, 2.5], [3.0, 2.0, 1.0], [2.0, 0.05, 2.0], [3.9, 2.0, 0.1],
                  [1.0, 0.5, 1.0]])
    x_prev = x + [0.0, 0.8, 0.0]
    x_prev[3, 1] = 1.5
    st = wp.array([1, 1, 1, 1, 1, 0], dtype=int)
    face, kind = contacts(slab, x_prev, x, st, box=(0.0, 4.0))
    found = contacts.positions
    out = nan_vec3(len(x), requires_grad=False)
    wp.launch(K.apply_contacts, len(x), inputs=[points, indices, 0.3, wp.vec3(0.0), wp.vec3(4.0), vec3(x, False), st,
                                                face, kind], outputs=[out])
    np.testing.assert_array_equal(found, out.numpy())
    np.testing.assert_array_equal(found[5], x[5].astype(np.float32))  # inactive: left where it is
    assert found[4, 0] == np.float32(3.7) and found[4, 2] == np.float32(0.3)  # into the box
    assert (kind.numpy()[[0, 1, 3]] > 0).any(axis=1).all()


def test_gradcheck_apply_contacts(slab):
    """Projection onto the contact faces and into the box passes the gradient of the projection (I − nnᵀ on a
    face); particles inside, within the radius, free, and one that fell through most of the slab."""
    mesh, points, indices = slab
    x = np.array([[1.0, 0.8, 1.5], [2.0, 1.1, 2.5], [3.0, 2.0, 1.0], [1.5, 0.95, 2.0], [2.5, 1.45, 2.0],
                  [2.0, 0.1, 2.0]])
    x_prev = x + [0.0, 0.5, 0.0]
    x_prev[-1, 1] = 1.5
    face, kind = contacts(slab, x_prev, x)
    assert (kind.numpy()[:, 0] == 1).sum() == 3  # three crossed the top face on the way
    check(K.apply_contacts, len(x),
          [points, indices, 0.3, wp.vec3(-10.0), wp.vec3(10.0), vec3(x), status(len(x)), face, kind],
          [nan_vec3(len(x))])


def test_boundaries_push_out_of_solid(slab):
    """A particle inside the tissue or too close to it ends exactly one radius above its surface, one that fell
    through 95 % of the slab in one step does not tunnel, and a free one does not move."""
    mesh, points, indices = slab
    x = np.array([[1.0, 0.7, 1.5], [2.0, 1.1, 2.5], [3.0, 2.0, 1.0], [2.0, 0.05, 2.0]])
    x_prev = np.array([[1.0, 1.5, 1.5], [2.0, 1.5, 2.5], [3.0, 2.5, 1.0], [2.0, 1.5, 2.0]])
    face, kind = contacts(slab, x_prev, x)
    out = nan_vec3(4, requires_grad=False)
    wp.launch(K.apply_contacts, 4, inputs=[points, indices, 0.3, wp.vec3(-10.0), wp.vec3(10.0), vec3(x, False),
                                           status(4), face, kind], outputs=[out])
    y = out.numpy()
    np.testing.assert_allclose(y[[0, 1, 3], 1], [1.3, 1.3, 1.3], atol=1e-5)
    np.testing.assert_allclose(y[[0, 1, 3]][:, [0, 2]], [[1.0, 1.5], [2.0, 2.5], [2.0, 2.0]], atol=1e-5)
    np.testing.assert_allclose(y[2], [3.0, 2.0, 1.0], atol=1e-6)
    assert (kind.numpy()[2] == 0).all() and (face.numpy()[2] == -1).all()


@pytest.fixture(scope="module")
def slab_grid(slab):
    """The slab's signed-distance grid (pbf/walls.py), as the solver builds it."""
    from hemosuction.pbf.walls import WallGrid

    mesh, points, indices = slab
    return WallGrid.build(mesh, points.numpy(), indices.numpy().reshape(-1, 3), cell=0.05, margin=0.8, band=0.4, device="cpu")


def wall_contacts(grid, x_prev, x, st=None, box=(-10.0, 10.0), friction=0.0, smooth=0):
    """The contacts of ``find_wall_contacts`` for particles that moved from ``x_prev`` to ``x`` (kind, normal,
    point), and the projected positions it writes (``wall_contacts.positions``)."""
    n = len(x)
    kind = wp.full((n, K.CONTACT_SLOTS), -7, dtype=int)
    normal = wp.full((n, K.CONTACT_SLOTS), wp.vec3(7.0), dtype=wp.vec3)
    point = wp.full((n, K.CROSSING_SLOTS), wp.vec3(7.0), dtype=wp.vec3)
    out = nan_vec3(n, requires_grad=False)
    wp.launch(K.find_wall_contacts, n, inputs=[0, *wall_model(grid, box, friction, smooth), 2, vec3(x_prev, False),
                                               vec3(x, False), status(n) if st is None else st],
              outputs=[kind, normal, point, out])
    wall_contacts.positions = out.numpy()
    return kind, normal, point


def wall_model(grid, box=(-10.0, 10.0), friction=0.0, smooth=0):
    return [grid.sdf, wp.vec3(*grid.origin), grid.cell, 0.3, wp.vec3(box[0]), wp.vec3(box[1]), friction, smooth]


@pytest.mark.parametrize("smooth", [0, 1], ids=["cell-normals", "smooth-normals"])
@pytest.mark.parametrize("friction", [0.0, 0.4])
def test_find_wall_contacts_writes_what_apply_wall_contacts_computes(slab_grid, friction, smooth):
    """On the distance grid too, the positions the discrete pass writes are the differentiable pass's output on its
    contacts, bit for bit, for inside, near, free, tunnelling, out-of-box and inactive particles; with wall friction
    too (the particles then also slid along the wall on the way)."""
    x = np.array([[1.0, 0.7, 1.5], [2.0, 1.1, 2.5], [3.0, 2.0, 1.0], [2.0, 0.05, 2.0], [3.9, 2.0, 0.1],
                  [1.0, 0.5, 1.0]])
    x_prev = x + [0.0, 0.8, 0.0]
    x_prev[3, 1] = 1.5
    if friction:
        x_prev += [[0.1, 0.0, 0.05], [0.3, 0.0, -0.2], [0.2, 0.0, 0.0], [-0.6, 0.0, 0.3], [0.0, 0.0, 0.0],
                   [0.1, 0.0, 0.1]]
    st = wp.array([1, 1, 1, 1, 1, 0], dtype=int)
    kind, normal, point = wall_contacts(slab_grid, x_prev, x, st, box=(0.0, 4.0), friction=friction, smooth=smooth)
    found = wall_contacts.positions
    out = nan_vec3(len(x), requires_grad=False)
    wp.launch(K.apply_wall_contacts, len(x), inputs=[*wall_model(slab_grid, (0.0, 4.0), friction, smooth),
                                                     vec3(x_prev, False), vec3(x, False), st, kind, normal, point],
              outputs=[out])
    np.testing.assert_array_equal(found, out.numpy())
    np.testing.assert_array_equal(found[5], x[5].astype(np.float32))  # inactive: left where it is
    assert found[4, 0] == np.float32(3.7) and found[4, 2] == np.float32(0.3)  # into the box
    assert (kind.numpy()[[0, 1, 3]] > 0).any(axis=1).all()


@pytest.mark.parametrize("friction", [0.0, 0.5])
def test_gradcheck_apply_wall_contacts(slab_grid, friction):
    """The grid's projections pass the gradient of a projection onto the wall's tangent plane (I − n ∇φᵀ), for
    particles inside, within the radius, free, and one that fell through most of the slab; with wall friction
    (Macklin et al. 2014 §6.1) also that of the friction, in the positions and in where the particles started the
    step, for particles it stops (static) and ones it only slows (kinetic)."""
    x = np.array([[1.0, 0.8, 1.5], [2.0, 1.1, 2.5], [3.0, 2.0, 1.0], [1.5, 0.95, 2.0], [2.5, 1.22, 2.0],
                  [2.0, 0.1, 2.0], [0.12, 0.93, 2.0]])
    x_prev = x + [0.0, 0.5, 0.0]
    x_prev[5, 1] = 1.5
    x_prev[6] = [0.12, 1.4, 2.0]
    if friction:  # slides along the top face: |Δx_t| against μ d, d the depth removed (0.5, 0.2, 0, 0.35, 0.08, 1.2)
        x_prev += [[0.1, 0.0, 0.05], [0.3, 0.0, -0.2], [0.2, 0.0, 0.1], [0.05, 0.0, 0.3], [0.02, 0.0, 0.01],
                   [0.2, 0.0, -0.1], [0.0, 0.0, 0.0]]
    kind, normal, point = wall_contacts(slab_grid, x_prev, x, friction=friction)
    assert (kind.numpy()[:, 0] == 1).sum() == 4  # four crossed the top face on the way
    assert (kind.numpy()[:, 1] == 2).sum() >= 1  # one was only too close: pushed along ∇φ
    if friction:  # stopped where they started the step along the wall (static), or short of it (kinetic)
        y = wall_contacts.positions
        stopped = np.all(np.abs(y[:, [0, 2]] - x_prev[:, [0, 2]]) < 1e-5, axis=1)
        np.testing.assert_array_equal(stopped, [True, False, False, False, True, True, True])
    check(K.apply_wall_contacts, len(x), [*wall_model(slab_grid, friction=friction), vec3(x_prev), vec3(x),
                                          status(len(x)), kind, normal, point], [nan_vec3(len(x))])
    if friction:
        return
    # The Jacobian of a pushed particle is the tangent projection: moving it along the normal does nothing.
    tape = wp.Tape()
    xa = vec3(x)
    out = nan_vec3(len(x))
    with tape:
        wp.launch(K.apply_wall_contacts, len(x), inputs=[*wall_model(slab_grid), vec3(x_prev), xa, status(len(x)),
                                                         kind, normal, point], outputs=[out])
    tape.backward(grads={out: wp.array(np.tile([0.0, 1.0, 0.0], (len(x), 1)).astype(np.float32), dtype=wp.vec3)})
    np.testing.assert_allclose(xa.grad.numpy()[[0, 1, 3, 5]], 0.0, atol=1e-4)
    np.testing.assert_allclose(xa.grad.numpy()[2], [0.0, 1.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("friction, end", [(0.0, [1.1, 2.4]), (0.3, [1.04, 2.28]), (0.6, [1.0, 2.16]),
                                           (1.5, [1.0, 2.0])])
def test_wall_friction_stops_a_short_slide_and_shortens_a_long_one(slab_grid, friction, end):
    """Position-based contact friction (Macklin et al. 2014 §6.1) on the slab's top face (y = 1, r = 0.3): a
    particle resting on it, moved 0.1 along and 0.2 into it in a step, is pushed out by d = 0.2 and slides 0.1: μ d ≥
    0.1 stops it where it started (static), a smaller μ d shortens the slide by μ d (kinetic); one that crossed the
    face, 0.4 along, is projected out by d = 0.4 (0.9 → 1.3) and slides 0.4 − 0.4 μ, or not at all for μ ≥ 1."""
    x_prev = np.array([[1.0, 1.3, 1.5], [2.0, 1.5, 2.0]])
    x = np.array([[1.1, 1.1, 1.5], [2.4, 0.9, 2.0]])
    kind, _, _ = wall_contacts(slab_grid, x_prev, x, friction=friction)
    np.testing.assert_array_equal(kind.numpy()[:, :2], [[0, 2], [1, 0]])
    y = wall_contacts.positions
    np.testing.assert_allclose(y[:, 0], end, atol=1e-5)
    np.testing.assert_allclose(y[:, 1:], [[1.3, 1.5], [1.3, 2.0]], atol=1e-5)


def test_wall_grid_pushes_out_of_solid_and_stops_tunnelling(slab_grid):
    """On the grid, a particle inside the tissue or too close to it ends one radius above its surface, one that fell
    through 95 % of the slab in one step comes back on the side it came from, a free one does not move."""
    x = np.array([[1.0, 0.7, 1.5], [2.0, 1.1, 2.5], [3.0, 2.0, 1.0], [2.0, 0.05, 2.0]])
    x_prev = np.array([[1.0, 1.5, 1.5], [2.0, 1.5, 2.5], [3.0, 2.5, 1.0], [2.0, 1.5, 2.0]])
    kind, _, _ = wall_contacts(slab_grid, x_prev, x)
    y = wall_contacts.positions
    np.testing.assert_allclose(y[[0, 1, 3], 1], [1.3, 1.3, 1.3], atol=1e-5)
    np.testing.assert_allclose(y[[0, 1, 3]][:, [0, 2]], [[1.0, 1.5], [2.0, 2.5], [2.0, 2.0]], atol=1e-5)
    np.testing.assert_array_equal(y[2], np.float32([3.0, 2.0, 1.0]))
    assert (kind.numpy()[2] == 0).all()


def test_wall_grid_stops_a_particle_crossing_a_thin_wall():
    """A wall 0.5 cm thick (the built-in cavity's), crossed past its middle in one step: the trace along the path
    finds where it entered, so the particle ends on its own side, one radius from the wall, on the grid as on the
    mesh; without the trace the push would have taken it to the far side."""
    from hemosuction.pbf.walls import WallGrid

    v, f = box_solid([2.0, 0.0, 0.0], [2.5, 3.0, 4.0])
    points = wp.array(v.astype(np.float32), dtype=wp.vec3)
    indices = wp.array(f.ravel().astype(np.int32), dtype=int)
    mesh = wp.Mesh(points=points, indices=indices)
    grid = WallGrid.build(mesh, v, f, cell=0.05, margin=0.8, band=0.4, device="cpu")
    x_prev = np.array([[1.65, 1.5, 2.0], [1.62, 1.0, 1.0], [2.85, 2.0, 3.0]])
    x = np.array([[2.4, 1.5, 2.0], [2.4, 1.2, 1.3], [2.1, 2.0, 3.0]])  # the last crosses from the far side
    kind, normal, point = wall_contacts(grid, x_prev, x)
    y = wall_contacts.positions
    face, mkind = contacts((mesh, points, indices), x_prev, x)
    np.testing.assert_allclose(y[:, 0], [1.7, 1.7, 2.8], atol=1e-4)
    np.testing.assert_allclose(y, contacts.positions, atol=1e-4)
    np.testing.assert_array_equal(kind.numpy()[:, 0], [1, 1, 1])


def surface_inputs(x):
    nbr, cnt = neighbor_arrays(x, P.search_radius)
    return nbr, cnt


def test_gradcheck_surface_tension_kernels():
    """Akinci et al.'s surface tension (kernels/surface.py): the density, normal and force sums against central
    differences, in the positions and in the sums they read."""
    x = cluster(10, spread=1.4, seed=11)
    nbr, cnt = surface_inputs(x)
    n = len(x)
    check(K.accumulate_fluid_density, n, [H, 1.0, vec3(x), status(n), nbr, cnt],
          [wp.zeros(n, dtype=float, requires_grad=True)], eps=1e-3)
    rho = scalars(np.random.default_rng(2).uniform(0.6, 1.2, n))
    check(K.accumulate_surface_normals, n, [H, 1.0, vec3(x), status(n), rho, nbr, cnt],
          [wp.zeros(n, dtype=wp.vec3, requires_grad=True)], eps=1e-3)
    normals = vec3(np.random.default_rng(3).normal(0.0, 0.5, (n, 3)))
    check(K.accumulate_surface_tension, n, [H, 1.0, 1.0, 2.0, vec3(x), status(n), rho, normals, nbr, cnt],
          [wp.zeros(n, dtype=wp.vec3, requires_grad=True)], eps=1e-3)


def adhesion_table():
    from hemosuction.pbf.solver import adhesion_profile

    return wp.array(adhesion_profile(0.3, H, K.surface.ADHESION_TABLE).astype(np.float32), dtype=float)


@pytest.mark.parametrize("smooth", [0, 1], ids=["cell-normals", "smooth-normals"])
def test_gradcheck_apply_surface_tension_and_adhesion(slab_grid, smooth):
    """The forces applied to the positions: surface tension's in the force sums, adhesion's in where the particle
    started (φ, ∇φ and the table of G(φ) differentiated) and in its strength a (the model's one-element array, what
    ``mpc.AdhesionEstimator`` descends on), above the slab and against its side."""
    x = np.array([[1.0, 1.35, 1.5], [2.0, 1.7, 2.5], [3.0, 1.95, 1.0], [1.5, 3.5, 2.0], [2.5, 1.45, 3.0],
                  [-0.45, 0.6, 2.0]])
    n = len(x)
    force = vec3(np.random.default_rng(4).normal(0.0, 5.0, (n, 3)))
    check(K.apply_surface_tension, n, [1.0, 0.01, vec3(x), status(n), force], [nan_vec3(n)])
    g = slab_grid
    moved = x + np.random.default_rng(5).normal(0.0, 0.05, (n, 3))
    check(K.apply_adhesion, n, [H, scalars([800.0]), 0.01, adhesion_table(), g.sdf, wp.vec3(*g.origin), g.cell,
                                smooth, vec3(x), vec3(moved), status(n)], [nan_vec3(n)], eps=1e-3)


def test_gradcheck_adhesion_strength(slab_grid):
    """dx/da of the adhesion's pull against central differences in a [cm/s²] (a step of 1 cm/s², where a moves a
    particle by a · dt² · G/G(r)), with nothing else differentiated; the pull is linear in a, so the difference is
    exact up to float32 rounding, and it must not vanish (particles within the kernel radius of the walls)."""
    x = np.array([[1.0, 1.35, 1.5], [2.0, 1.7, 2.5], [3.0, 1.95, 1.0], [1.5, 3.5, 2.0], [2.5, 1.45, 3.0],
                  [-0.45, 0.6, 2.0]])
    n = len(x)
    g = slab_grid
    a = scalars([800.0])
    inputs = [H, a, 0.01, adhesion_table(), g.sdf, wp.vec3(*g.origin), g.cell, 0, vec3(x, False), vec3(x, False),
              status(n)]
    check(K.apply_adhesion, n, inputs, [nan_vec3(n)], eps=1.0, atol=1e-6, rtol=1e-2)
    out = nan_vec3(n)
    with wp.Tape() as tape:
        wp.launch(K.apply_adhesion, n, inputs=inputs, outputs=[out])
    seed = np.random.default_rng(6).normal(size=(n, 3)).astype(np.float32)
    tape.backward(grads={out: wp.array(seed, dtype=wp.vec3)})
    moved = []
    for da in (1.0, -1.0):
        o = nan_vec3(n, requires_grad=False)
        wp.launch(K.apply_adhesion, n, inputs=[H, scalars([800.0 + da], False), *inputs[2:]], outputs=[o])
        moved.append(o.numpy().astype(np.float64))
    fd = float(np.sum(seed * (moved[0] - moved[1]) / 2.0))
    assert abs(fd) > 1e-5
    assert a.grad.numpy()[0] == pytest.approx(fd, rel=2e-2)


def test_adhesion_pulls_toward_the_wall_within_the_kernel_radius(slab_grid):
    """Above the slab's top (y = 1): a particle resting on it (φ = r) is pulled down by ``adhesion`` (the setting's
    meaning), one at h/2 < φ < h harder (Akinci's spline peaks there), one at φ ≥ h and one far off not at all."""
    x = np.array([[2.0, 1.3, 2.0], [2.0, 1.0 + H + 0.05, 2.0], [2.0, 1.7, 2.0], [2.0, 4.0, 2.0]])
    out = nan_vec3(len(x), requires_grad=False)
    g = slab_grid
    a, dt = 700.0, 0.01
    wp.launch(K.apply_adhesion, len(x), inputs=[H, scalars([a], False), dt, adhesion_table(), g.sdf,
                                                wp.vec3(*g.origin), g.cell, 0,
                                                vec3(x, False), vec3(x, False), status(len(x))], outputs=[out])
    step = out.numpy() - x.astype(np.float32)
    dy = step[:, 1] / dt**2
    assert dy[0] == pytest.approx(-a, rel=2e-3)
    assert dy[1] == 0.0 and dy[3] == 0.0 and dy[2] < -a
    np.testing.assert_array_equal(step[:, [0, 2]], 0.0)


def test_the_adhesion_table_is_akincis_integral():
    """G(d) / G(r) against an independent quadrature of Akinci's spline over the wall plane (scipy): 1 at the
    particle radius, 0 at and beyond h, peaked between."""
    from scipy.integrate import dblquad

    from hemosuction.pbf.solver import adhesion_strength

    def spline(r):
        return 0.007 / H**3.25 * max(-4.0 * r * r / H + 6.0 * r - 2.0 * H, 0.0) ** 0.25 if 0.5 * H < r < H else 0.0

    for d in (0.3, 0.6, 0.9):
        plane, _ = dblquad(lambda s, t: spline(np.hypot(d, s)) * d / np.hypot(d, s) * s, 0.0, 2.0 * np.pi,
                           0.0, H, epsabs=1e-12)
        assert adhesion_strength(d, H)[0] == pytest.approx(plane, rel=1e-3)
    table = adhesion_table().numpy()
    k = int(round(0.3 / H * (len(table) - 1)))
    assert table[-1] == 0.0 and table.max() > 1.0 and abs(table[k] - 1.0) < 0.05


def _emitters(n_worlds=1, **kw):
    e = EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), **kw)
    return wp.array([emitter_data(e)] * n_worlds, dtype=K.EmitterData)


def test_gradcheck_emit_particles():
    """Emission copies positions and velocities of the others with unit gradient (and writes every slot)."""
    n = 9
    rng = np.random.default_rng(5)
    st = np.ones(n, np.int32)
    st[6:] = 0
    outs = [wp.zeros(1, dtype=int), nan_vec3(n), nan_vec3(n), wp.zeros(n, dtype=int)]
    check(K.emit_particles, n,
          [0, n, _emitters(max_particles=n), 0.01, wp.array([3], dtype=int), vec3(rng.normal(size=(n, 3))),
           vec3(rng.normal(size=(n, 3))), wp.array(st, dtype=int)], outs)


def test_emission_schedule():
    """Rows of 3 particles every 3 steps at 1 particle/step, centred on the bleed, with the jet's velocity."""
    n = 12
    e = EmitterSpec(position=(1.0, 1.0, 1.0), direction=(2.0, 0.0, 0.0), rate=1.0, speed=5.0, max_particles=7)
    emitters = wp.array([emitter_data(e)], dtype=K.EmitterData)
    step = wp.array([0], dtype=int)
    x, v, st = vec3(np.zeros((n, 3)), False), vec3(np.zeros((n, 3)), False), wp.zeros(n, dtype=int)
    active = []
    for s in range(10):
        out = [wp.zeros(1, dtype=int), vec3(np.zeros((n, 3)), False), vec3(np.zeros((n, 3)), False),
               wp.zeros(n, dtype=int)]
        wp.launch(K.emit_particles, n, inputs=[0, n, emitters, 0.01, step, x, v, st], outputs=out)
        step, x, v, st = out
        active.append(int((st.numpy() == 1).sum()))
    assert active == [3, 3, 3, 6, 6, 6, 7, 7, 7, 7]
    xs = x.numpy()[:3]
    np.testing.assert_allclose(xs[:, 2], [0.5, 1.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(v.numpy()[:7], np.tile([5.0, 0.0, 0.0], (7, 1)), atol=1e-6)
    assert (st.numpy()[7:] == 0).all()


def test_fast_bleed_rows_of_one_step_do_not_coincide():
    """At 6 particles per step (rows of 3 due every half step) a row due half a step before the step that emits it
    starts half a step's travel down the jet, so two rows emitted together never coincide."""
    n = 9
    e = EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), rate=6.0, speed=10.0, max_particles=n)
    emitters = wp.array([emitter_data(e)], dtype=K.EmitterData)
    step, x, v, st = wp.array([0], dtype=int), vec3(np.zeros((n, 3)), False), vec3(np.zeros((n, 3)), False), \
        wp.zeros(n, dtype=int)
    for _ in range(2):
        out = [wp.zeros(1, dtype=int), vec3(np.zeros((n, 3)), False), vec3(np.zeros((n, 3)), False),
               wp.zeros(n, dtype=int)]
        wp.launch(K.emit_particles, n, inputs=[0, n, emitters, 0.01, step, x, v, st], outputs=out)
        step, x, v, st = out
    assert (st.numpy() == 1).all()  # row 0 at step 0; rows 1 (due 0.5) and 2 (due 1.0) at step 1
    xs = x.numpy()
    np.testing.assert_allclose(xs[3:6, 0], 1.0 + 0.5 * 10.0 * 0.01, atol=1e-6)
    np.testing.assert_allclose(xs[6:9, 0], 1.0, atol=1e-6)


def test_gradcheck_predict_positions():
    """x + Δt (v + Δt g) is differentiated in x and v."""
    rng = np.random.default_rng(6)
    check(K.predict_positions, 8,
          [0, wp.vec3(0.0, -981.0, 0.0), 0.01, vec3(rng.normal(size=(8, 3))), vec3(rng.normal(size=(8, 3))), status(8)],
          [nan_vec3(8)])


def test_gradcheck_update_velocities():
    """v = (x* − x)/Δt is differentiated in x and x* (speeds below the bound, heights below y_goal)."""
    rng = np.random.default_rng(8)
    x = rng.uniform(1, 3, (8, 3))
    xp = x + rng.normal(0, 0.02, (8, 3))
    check(K.update_velocities, 8,
          [0, 0.01, 250.0, 9.0, vec3(x), vec3(xp), vec3(np.zeros((8, 3))), status(8)],
          [nan_vec3(8), nan_vec3(8), wp.zeros(8, dtype=int)], eps=1e-4, atol=2e-2, rtol=2e-2)


def test_update_velocities_removes_lifted_and_bounds_speed():
    """A particle at or above y_goal is removed and stopped; a fast one is slowed to the bound; one whose step came
    out non-finite is lost: it keeps its last finite position and stops."""
    x = vec3([[1.0, 1.0, 1.0], [1.0, 8.0, 1.0], [2.0, 2.0, 2.0]], False)
    xp = vec3([[2.0, 1.0, 1.0], [1.0, 9.5, 1.0], [np.nan, 2.0, 2.0]], False)
    xo, vo, so = nan_vec3(3, False), nan_vec3(3, False), wp.zeros(3, dtype=int)
    wp.launch(K.update_velocities, 3, inputs=[0, 0.01, 50.0, 9.0, x, xp, vec3(np.ones((3, 3)), False), status(3)],
              outputs=[xo, vo, so])
    np.testing.assert_allclose(vo.numpy(), [[50.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], atol=1e-4)
    np.testing.assert_allclose(xo.numpy()[2], [2.0, 2.0, 2.0])
    assert list(so.numpy()) == [1, 2, 3]


def test_gradcheck_xsph_and_vorticity():
    """XSPH, ω, η and their application are differentiated in positions and velocities."""
    x = cluster(10)
    n = len(x)
    nbr, cnt = neighbor_arrays(x, P.search_radius)
    v = np.random.default_rng(9).normal(0, 1.0, (n, 3))
    check(K.accumulate_xsph, n, [H, vec3(x), vec3(v), status(n), nbr, cnt], [vec3(np.zeros((n, 3)))])
    check(K.accumulate_vorticity, n, [H, vec3(x), vec3(v), status(n), nbr, cnt], [vec3(np.zeros((n, 3)))])
    omega = np.random.default_rng(10).normal(0, 1.0, (n, 3))
    check(K.accumulate_vorticity_gradient, n, [H, vec3(x), status(n), vec3(omega), nbr, cnt],
          [vec3(np.zeros((n, 3)))])
    rng = np.random.default_rng(11)
    check(K.apply_viscosity_vorticity, n,
          [0.1, 0.5, 0.01, vec3(v), status(n), vec3(rng.normal(size=(n, 3))), vec3(omega),
           vec3(rng.normal(size=(n, 3)))],
          [nan_vec3(n)])


def test_gradcheck_horizon_loss():
    """½ (y_goal − y)² / (h N_f) is differentiated in the heights; particles above y_goal give none."""
    rng = np.random.default_rng(12)
    x = rng.uniform([0, 1, 0], [4, 10, 4], (10, 3))
    check(K.accumulate_horizon_loss, 10,
          [10, _emitters(max_particles=10), 9.0, 10.0, wp.array([7], dtype=int), vec3(x), status(10)],
          [scalars(np.zeros(1))])


@pytest.mark.parametrize("threads, max_dense", [(None, None), ((27, 32), None), ((4, 3), 100)],
                         ids=["dense", "threads-27-32", "hashed-4-3"])
def test_neighbor_list_matches_brute_force(threads, max_dense):
    """Neighbour rows hold exactly the brute-force neighbours (active, same world, within radius), in ascending
    order, with the dense cell table, with several threads a row, and with a hashed table that mixes cells and
    worlds in its slots. Points outside the domain fall into its border cells and are still found."""
    rng = np.random.default_rng(13)
    n, per_world = 400, 200
    x = rng.uniform(-0.5, 5.5, (n, 3)).astype(np.float32)
    active = rng.random(n) > 0.2
    grid, table, counts, overflow = neighbor_rows(x, active, per_world, P.search_radius, threads=threads,
                                                 max_dense=max_dense)
    assert grid.hashed == (max_dense is not None)
    ref = brute_neighbors(x, active, P.search_radius, per_world)
    for i in range(n):
        assert list(table[i, : counts[i]]) == list(ref[i]), f"particle {i}"
    assert overflow == 0
    assert sum(len(r) for r in ref) > 500  # the check covered real neighbourhoods


def test_neighbor_overflow_is_counted():
    """Neighbours beyond a row's capacity are counted, not silently dropped."""
    x = cluster(20, spread=0.9, seed=3)
    n = len(x)
    _, _, counts, overflow = neighbor_rows(x, np.ones(n, bool), n, P.search_radius, capacity=4, domain=(-3.0, 3.0))
    full = sum(len(r) for r in brute_neighbors(x, np.ones(n, bool), P.search_radius))
    assert (counts == 4).all()
    assert overflow == full - 4 * n


@wp.kernel
def _suction_adjoint(x_in: wp.array(dtype=wp.vec3), status_in: wp.array(dtype=int), e: wp.vec3,
                     w_in: wp.array(dtype=wp.vec3), adj_x_out: wp.array(dtype=wp.vec3),
                     adj_e_out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    ax, ae = K.suction.suction_displacement_adjoint(x_in[i], e, 100.0, 0.7, 0.7, 4.0, 2.0, 1.5, 0.5, 1.0, w_in[i])
    adj_x_out[i] = ax
    adj_e_out[i] = ae


def test_hand_written_suction_adjoint_matches_warps():
    """``suction_displacement_adjoint`` (the one-block step's) gives Warp's generated adjoint of ``apply_suction``
    for particles under, beside and far from the nozzle, for every upstream direction."""
    rng = np.random.default_rng(11)
    x = np.concatenate([rng.uniform([1.0, 0.5, 1.0], [3.0, 2.5, 3.0], (30, 3)), [[42.0, 1.2, 2.0]]])
    n, e = len(x), [2.0, 1.2, 2.0]
    w = rng.normal(size=(n, 3))
    xa, nozzle, out = vec3(x), _nozzle(e), nan_vec3(n)
    tape = wp.Tape()
    with tape:
        wp.launch(K.apply_suction, n, inputs=[0, n, 100.0, 0.7, 0.7, 4.0, 2.0, 1.5, 0.5, 1.0, xa, status(n), nozzle, 0],
                  outputs=[out])
    tape.backward(grads={out: vec3(w, False)})
    adj_x, adj_e = nan_vec3(n, False), nan_vec3(n, False)
    wp.launch(_suction_adjoint, n, inputs=[vec3(x, False), status(n), wp.vec3(*e), vec3(w, False)],
              outputs=[adj_x, adj_e])
    assert np.abs(adj_x.numpy()).max() > 1.0  # some particles are moved strongly
    np.testing.assert_allclose(adj_x.numpy() + w, xa.grad.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(adj_e.numpy().sum(axis=0), nozzle.grad.numpy()[0, 0], rtol=1e-4, atol=1e-4)


@wp.kernel
def _update_adjoint(x_in: wp.array(dtype=wp.vec3), xp_in: wp.array(dtype=wp.vec3), v_in: wp.array(dtype=wp.vec3),
                    status_in: wp.array(dtype=int), ax_in: wp.array(dtype=wp.vec3), av_in: wp.array(dtype=wp.vec3),
                    adj_x_out: wp.array(dtype=wp.vec3), adj_xp_out: wp.array(dtype=wp.vec3),
                    adj_v_out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    a, b, c = K.integrate.updated_particle_adjoint(0.01, 50.0, 9.0, x_in[i], xp_in[i], v_in[i], status_in[i],
                                                   ax_in[i], av_in[i])
    adj_x_out[i] = a
    adj_xp_out[i] = b
    adj_v_out[i] = c


def test_hand_written_velocity_update_adjoint_matches_warps():
    """``updated_particle_adjoint`` gives Warp's generated adjoint of ``update_velocities`` for slow, bounded
    (faster than max_speed), removed, lost and inactive particles."""
    rng = np.random.default_rng(12)
    x = rng.uniform(1, 3, (10, 3))
    xp = x + rng.normal(0, 0.02, (10, 3))
    xp[2] = x[2] + [1.0, 0.3, -0.2]  # 100 cm/s: bounded to 50
    xp[3, 1] = 9.5  # removed
    xp[4, 0] = np.nan  # lost
    st = np.ones(10, np.int32)
    st[5] = 0  # waiting
    v = rng.normal(size=(10, 3))
    ax, av = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    xa, xpa, va = vec3(x), vec3(xp), vec3(v)
    outs = [nan_vec3(10), nan_vec3(10), wp.zeros(10, dtype=int)]
    tape = wp.Tape()
    with tape:
        wp.launch(K.update_velocities, 10, inputs=[0, 0.01, 50.0, 9.0, xa, xpa, va, wp.array(st, dtype=int)],
                  outputs=outs)
    tape.backward(grads={outs[0]: vec3(ax, False), outs[1]: vec3(av, False)})
    mine = [nan_vec3(10, False) for _ in range(3)]
    wp.launch(_update_adjoint, 10, inputs=[vec3(x, False), vec3(xp, False), vec3(v, False), wp.array(st, dtype=int),
                                           vec3(ax, False), vec3(av, False)], outputs=mine)
    assert np.abs(mine[1].numpy()[2]).max() > 1.0  # the bounded particle's gradient is there
    finite = np.isfinite(xp).all(axis=1)
    np.testing.assert_allclose(mine[0].numpy(), xa.grad.numpy(), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(mine[1].numpy()[finite], xpa.grad.numpy()[finite], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(mine[2].numpy(), va.grad.numpy(), rtol=1e-4, atol=1e-3)


_EPISODE_BITS = """
import hashlib, sys, warp as wp
if sys.argv[1] == "generic":
    wp.config.cpu_compiler_flags = ""  # Warp's generic target: no FMA on x86-64, whatever this CPU has
    wp.config.kernel_cache_dir = sys.argv[2]
wp.config.quiet = True
wp.init()
from hemosuction.mpc import Episode, EpisodeSettings
episode = Episode("case1", "mpc", EpisodeSettings(warmup=100, steps=5, iterations=2, horizon=3, start_samples=0),
                  device="cpu")
state = episode.warm_up()
result = episode.run()[0][0]
print(hashlib.sha256(state.particle_x.numpy().tobytes() + result.nozzle_path.tobytes()).hexdigest())
"""


def test_the_cpu_build_for_this_host_and_the_generic_one_compute_the_same_bits(tmp_path):
    """A warm-up and five MPC steps (the taped rollout and its gradient) give the same positions and nozzle path bit
    for bit when the kernels are built for this CPU (Warp's ``-march=native``: FMA where it has it) and for the
    generic x86-64 target (no FMA): ``kernels.CPU_FLAGS`` keeps multiply and add apart, so the same seed gives the
    same run on another machine. Every module of the package is built with those flags."""
    import subprocess
    import sys

    from hemosuction.kernels.common import CPU_FLAGS

    for module in (K.MODULE, K.DISCRETE_MODULE, K.BLOCK_MODULE):
        assert wp.get_module(module).options["cpu_compiler_flags"].endswith(CPU_FLAGS)
    runs = [subprocess.run([sys.executable, "-c", _EPISODE_BITS, target, str(tmp_path / "cache")], capture_output=True,
                           text=True, timeout=600) for target in ("host", "generic")]
    for run in runs:
        assert run.returncode == 0, run.stderr[-2000:]
    host, generic = (run.stdout.split()[-1] for run in runs)
    assert host == generic
