"""The same engine on a CUDA device (skipped where there is none, as on CI): gradients, graphs, batched worlds, and
agreement with the CPU."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from hemosuction.mpc import Episode, EpisodeSettings, replicate_state
from hemosuction.pbf import Model, Rollout, SimParams, SolverPBF
from hemosuction.scenes.box import box_scene

from _helpers import brute_neighbors, neighbor_rows

pytestmark = pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")


def settled(device, steps=80):
    scene = box_scene(size=(5.0, 4.0), max_particles=60)
    with wp.ScopedDevice(device):
        episode = Episode(scene, None, EpisodeSettings(warmup=steps), device=device)
        state = episode.warm_up()
    return scene, episode.model, episode.solver, state


def trajectory(start, horizon=10):
    return (np.asarray(start, np.float32) + np.linspace(0.0, 0.3, horizon)[:, None] * [1.0, 0.0, 0.5]).astype(
        np.float32)


def test_cuda_rollout_gradient_matches_finite_differences():
    """On CUDA, dL/dU of the 10-step box rollout is within 1 % of central finite differences."""
    scene, model, solver, state = settled("cuda:0")
    with wp.ScopedDevice("cuda:0"):
        rollout = Rollout(model, 10, solver=solver)
        u = trajectory([3.5, 1.0, 2.5])
        _, grad = rollout.loss_and_grad(state, u)
        fd = np.zeros_like(u)
        # As on the CPU (test_rollout, where eps = 3e-3 leaves 0.7 % truncation error and 1e-3 0.17 %): at 3e-3
        # gradient and difference were 1.3 % apart on an H100.
        eps = 1e-3
        for t in range(10):
            for c in range(3):
                up, um = u.copy(), u.copy()
                up[t, c] += eps
                um[t, c] -= eps
                fd[t, c] = (rollout.loss_only(state, up)[0] - rollout.loss_only(state, um)[0]) / (2 * eps)
    assert np.linalg.norm(grad[:, 0] - fd) / np.linalg.norm(fd) <= 1e-2


def test_cuda_graph_replay_equals_eager():
    """The captured CUDA graph gives the eager loss and gradient, for a new trajectory too."""
    scene, model, solver, state = settled("cuda:0", steps=40)
    with wp.ScopedDevice("cuda:0"):
        eager = Rollout(model, 6, solver=solver, use_graph=False)
        graph = Rollout(model, 6, solver=solver, use_graph=True)
        for start in ([3.0, 1.0, 2.0], [3.6, 1.0, 2.4]):
            le, ge = eager.loss_and_grad(state, trajectory(start, 6))
            lg, gg = graph.loss_and_grad(state, trajectory(start, 6))
            np.testing.assert_allclose(le, lg, rtol=1e-6)
            np.testing.assert_allclose(ge, gg, rtol=1e-5, atol=1e-6)


def test_cuda_batched_worlds_equal_single_worlds():
    """On CUDA, worlds of one model evolve like separate single-world models."""
    scene, model, solver, state = settled("cuda:0", steps=40)
    nozzles = np.array([[2.0, 1.0, 2.0], [4.0, 1.0, 1.0]])
    with wp.ScopedDevice("cuda:0"):
        many = Model.from_scene(scene, num_worlds=2, device="cuda:0")
        batched = replicate_state(model, state, many)
        sb, other, ctl = SolverPBF(many), many.state(), many.control()
        ctl.set_nozzle(nozzles)
        for _ in range(10):
            sb.step(batched, other, ctl)
            batched, other = other, batched
        xb = batched.particle_x.numpy().reshape(2, -1, 3)
        for w in range(2):
            a, b = model.state(), model.state()
            a.assign(state)
            c1 = model.control()
            c1.set_nozzle(nozzles[w])
            for _ in range(10):
                solver.step(a, b, c1)
                a, b = b, a
            np.testing.assert_allclose(xb[w], a.particle_x.numpy(), atol=1e-5)


@pytest.mark.skipif(not wp.is_cpu_available(), reason="this Warp build cannot compile CPU kernels")
def test_cuda_agrees_with_cpu():
    """20 steps of the box warm-up give the same particles on CUDA and on the CPU (to float rounding)."""
    _, _, _, gpu = settled("cuda:0", steps=20)
    _, _, _, cpu = settled("cpu", steps=20)
    np.testing.assert_array_equal(gpu.particle_status.numpy(), cpu.particle_status.numpy())
    np.testing.assert_allclose(gpu.particle_x.numpy(), cpu.particle_x.numpy(), atol=1e-3)


@pytest.mark.parametrize("max_dense", [None, 100], ids=["dense", "hashed"])
def test_cuda_neighbor_rows_match_brute_force(max_dense):
    """On CUDA (27 threads a query, 32 a row sort), the rows hold exactly the brute-force neighbours, ascending."""
    radius = SimParams().search_radius
    rng = np.random.default_rng(13)
    n, per_world = 400, 200
    x = rng.uniform(-0.5, 5.5, (n, 3)).astype(np.float32)
    active = rng.random(n) > 0.2
    grid, table, counts, overflow = neighbor_rows(x, active, per_world, radius, max_dense=max_dense,
                                                  device="cuda:0")
    assert grid.query_threads > 1 and grid.sort_threads > 1
    ref = brute_neighbors(x, active, radius, per_world)
    for i in range(n):
        assert list(table[i, : counts[i]]) == list(ref[i]), f"particle {i}"
    assert overflow == 0


def test_cuda_steps_are_deterministic():
    """Two runs of the same steps on CUDA give bit-identical particles: the neighbour rows are sorted and every
    split sum has one slot a thread, so no float addition order depends on thread timing."""
    runs = [settled("cuda:0", steps=30)[3].particle_x.numpy() for _ in range(2)]
    np.testing.assert_array_equal(runs[0], runs[1])


def test_cuda_wall_grid_matches_the_mesh_query():
    """The wall distance grid built on CUDA (pbf/walls.py) reads the exact mesh distance of case1's walls where
    particles touch them, as on the CPU (tests/test_walls.py), and a bleed stays out of the tissue for 200 steps."""
    from hemosuction.scenes.builtin import load_builtin

    from test_walls import compare, exact_distance

    with wp.ScopedDevice("cuda:0"):
        model = Model.from_scene(load_builtin("case1"), device="cuda:0")
        d, _, gd, _ = compare(model)
        band = (d > -0.02) & (d < 0.35)
        err = np.abs(gd[band] - d[band])
        assert np.quantile(err, 0.999) <= 0.01 and err.max() <= 0.02
        solver = SolverPBF(model)
        a, b = model.state(), model.state()
        control = model.control()
        control.suction = False
        for _ in range(200):
            solver.step(a, b, control)
            a, b = b, a
        x = a.particle_x.numpy()[a.particle_status.numpy() == 1]
        xd = wp.array(x, dtype=wp.vec3)
        dist, n = wp.zeros(len(x), dtype=float), wp.zeros(len(x), dtype=wp.vec3)
        wp.launch(exact_distance, len(x), inputs=[model.mesh.id, xd], outputs=[dist, n])
        assert len(x) > 150 and dist.numpy().min() >= 0.5 * model.params.particle_radius


def test_cuda_camera_view_and_its_gradient_agree_with_the_cpu():
    """The camera's thickness image and the image loss's gradient on CUDA equal the CPU's (float sums in another
    order), and a correction on CUDA cuts the image loss as on the CPU (issue 17)."""
    from hemosuction.mpc import StateCorrector
    from hemosuction.pbf import CameraView
    from hemosuction.scenes import default_camera, resolve
    from hemosuction.scenes.observation import keep_out

    scene = resolve("case1")
    rng = np.random.default_rng(2)
    x = keep_out(np.column_stack([rng.uniform(2, 8, 90), rng.uniform(1, 3, 90), rng.uniform(2, 6, 90)]), scene, 0.3)
    out = {}
    for device in ("cpu", "cuda:0"):
        with wp.ScopedDevice(device):
            model = Model.from_scene(scene, extra_particles=200, device=device)
            view = CameraView(model, default_camera(scene))
            state = model.state_with_particles(x)
            observed = view.depth(model.state_with_particles(x[:60] + [0.4, 0.0, 0.3]))[0]
            xs = wp.clone(state.particle_x, requires_grad=True)
            loss, grad = view.gradient(xs, state.particle_status, observed)
            [done] = StateCorrector(model, view, scene).correct(state, observed)
            out[device] = (view.depth(model.state_with_particles(x))[0], loss, grad, done)
    np.testing.assert_allclose(out["cuda:0"][0], out["cpu"][0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out["cuda:0"][1], out["cpu"][1], rtol=1e-4)
    np.testing.assert_allclose(out["cuda:0"][2], out["cpu"][2], rtol=1e-3, atol=1e-4)
    assert out["cuda:0"][3].loss_after < 0.5 * out["cuda:0"][3].loss_before


def test_cuda_kept_neighbor_rows_equal_fresh_ones_in_a_captured_graph():
    """On CUDA the kept rows' search runs inside the captured graph as a conditional node (wp.capture_if): the
    loss, dL/dU and rows equal a fresh search's pass after pass, and a repeated pass searches nothing."""
    scene = box_scene(size=(5.0, 4.0), max_particles=60)
    with wp.ScopedDevice("cuda:0"):
        episode = Episode(scene, None, EpisodeSettings(warmup=40), device="cuda:0", sim=SimParams(neighbor_skin=0.4))
        model, solver, state = episode.model, episode.solver, episode.warm_up()
    if not wp.is_conditional_graph_supported():
        pytest.skip("conditional graph nodes need CUDA 12.4+ (the rollout then searches afresh)")
    with wp.ScopedDevice("cuda:0"):
        kept = Rollout(model, 6, solver=solver, keep_neighbors=True)
        fresh = Rollout(model, 6, solver=solver, keep_neighbors=False)
        assert kept.use_graph and all(s.neighbor_cache is not None for s in kept.scratch)
        searches = []
        for u in (trajectory([3.0, 1.0, 2.0], 6), trajectory([3.0, 1.0, 2.0], 6), trajectory([3.01, 1.0, 2.0], 6),
                  trajectory([3.6, 1.0, 2.4], 6)):
            lk, gk = kept.loss_and_grad(state, u)
            lf, gf = fresh.loss_and_grad(state, u)
            np.testing.assert_array_equal(lk, lf)
            np.testing.assert_array_equal(gk, gf)
            for a, b in zip(kept.scratch, fresh.scratch):
                ca, cb = a.neighbor_count.numpy(), b.neighbor_count.numpy()
                np.testing.assert_array_equal(ca, cb)
                ra, rb = a.neighbor_list.numpy(), b.neighbor_list.numpy()
                for i in np.flatnonzero(ca):
                    np.testing.assert_array_equal(ra[i, :ca[i]], rb[i, :cb[i]])
            searches.append(kept.neighbor_searches)
        assert searches[0] == 6 and searches[1] == 6


def test_cuda_tool_floor_projection_and_steps_agree_with_the_cpu():
    """The tool's floor on a cavity whose tissue rises (a procedural chain of pools): the CUDA projection and steps,
    climbs included, give the CPU's points to float32 rounding."""
    from hemosuction.mpc import ToolConstraints
    from hemosuction.scenes import procedural

    scene = procedural.generate_cavity("pools", 1).scene()
    cpu, gpu = (ToolConstraints.from_scene(scene, device=d) for d in ("cpu", "cuda:0"))
    np.testing.assert_array_equal(cpu.floor, gpu.floor)  # measured once, on the CPU, for every device
    rng = np.random.default_rng(0)
    points = rng.uniform(scene.tool_min - 1.0, scene.tool_max + 1.0, (2000, 3))
    np.testing.assert_allclose(gpu.project_points(points), cpu.project_points(points), atol=1e-5)
    prev = cpu.project_points(points)
    target = prev + rng.uniform(-0.3, 0.3, prev.shape)
    np.testing.assert_allclose(gpu.step_points(prev, target), cpu.step_points(prev, target), atol=1e-5)


@pytest.mark.parametrize("block", [32, 256])
def test_cuda_block_step_matches_the_staged_step(block):
    """On CUDA the one-block step (``SimParams.step_block``) follows the staged step: two worlds of case1 filling
    and sucked at two nozzles for 120 steps end within float tolerance of it (the compilers fuse differently), with
    the same particles removed up to a few; from one settled box, a taped horizon's gradient agrees within 1 %."""
    from hemosuction.scenes import load_builtin

    scene = load_builtin("case1")
    flow = np.asarray(scene.landmarks.flow_middle, np.float32)
    finals = []
    with wp.ScopedDevice("cuda:0"):
        for step_block in (0, block):
            model = Model.from_scene(scene, params=SimParams(step_block=step_block), num_worlds=2, device="cuda:0")
            solver = SolverPBF(model)
            a, b = model.state(), model.state()
            control = model.control()
            control.set_nozzle(np.stack([flow, flow + [1.0, 0.0, 0.5]]))
            for k in range(120):
                control.suction = k >= 100
                solver.step(a, b, control)
                a, b = b, a
            finals.append(a.to_numpy())
    s0, s1 = finals[0]["particle_status"], finals[1]["particle_status"]
    removed = int((s0 == 2).sum())
    assert (s0 == 1).sum() > 100 and removed > 0 and abs(removed - int((s1 == 2).sum())) <= max(3, removed // 20)
    both = (s0 == 1) & (s1 == 1)
    assert np.median(np.linalg.norm(finals[0]["particle_x"][both] - finals[1]["particle_x"][both], axis=1)) < 1e-2

    box, model, solver, state = settled("cuda:0")
    with wp.ScopedDevice("cuda:0"):
        grads = []
        for step_block in (0, block):
            one = Model.from_scene(box, params=SimParams(step_block=step_block), device="cuda:0")
            rollout = Rollout(one, 10, solver=SolverPBF(one))
            grads.append(rollout.loss_and_grad(replicate_state(model, state, one), trajectory([3.5, 1.0, 2.5]))[1])
    assert np.linalg.norm(grads[0]) > 0.1
    assert np.linalg.norm(grads[1] - grads[0]) / np.linalg.norm(grads[0]) <= 1e-2
