"""The one-block step (``SimParams.step_block``, ``kernels.step_world_in_block`` and its backward pass) against the
staged step of ``SolverPBF``: the same states and scratch bit for bit (one thread a block, and several as Warp's CPU
fibres run them), the same gradients within float rounding and against finite differences, the same episode in a
captured graph; and the settings it cannot run refused by name."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from hemosuction.mpc import ClosedLoop
from hemosuction.pbf import Model, Rollout, SimParams, SolverPBF
from hemosuction.scenes import load_builtin
from hemosuction.scenes.box import box_scene

from test_rollout import finite_difference, relative_error, settled_box, trajectory


@pytest.fixture
def cpu_blocks():
    """Warp's CPU runs a block's threads as fibres (``warp.config.enable_cpu_blocks``) inside the test."""
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = before


def run_case1(step_block: int, steps: int = 160):
    """Two worlds of case1 filling from its bleed, then suction at two different nozzles from step 100: the final
    state and the last step's scratch."""
    scene = load_builtin("case1")
    model = Model.from_scene(scene, params=SimParams(step_block=step_block), num_worlds=2, device="cpu")
    solver = SolverPBF(model)
    a, b = model.state(), model.state()
    control = model.control()
    flow = np.asarray(scene.landmarks.flow_middle, np.float32)
    control.set_nozzle(np.stack([flow, flow + [1.0, 0.0, 0.5]]))
    for k in range(steps):
        control.suction = k >= 100
        solver.step(a, b, control)
        a, b = b, a
    ws = solver._scratch
    scratch = {"lam": ws.lam[-1].numpy(), "neighbor_count": ws.neighbor_count.numpy(),
               "neighbor_list": ws.neighbor_list.numpy(), "contact_kind": ws.contact_kind[1].numpy(),
               "x_bound": ws.particle_x_bound.numpy()}
    return a.to_numpy(), scratch, model


def assert_same(staged, block):
    (s0, w0, model), (s1, w1, _) = staged, block
    status = s0["particle_status"]
    assert (status == 1).sum() > 100 and (status == 2).sum() > 10  # filled, and the suction removed some
    for name in s0:
        np.testing.assert_array_equal(s0[name], s1[name], err_msg=name)
    counts = w0["neighbor_count"]
    rows = np.arange(w0["neighbor_list"].shape[1])[None, :] < counts[:, None]
    np.testing.assert_array_equal(np.where(rows, w0["neighbor_list"], -1), np.where(rows, w1["neighbor_list"], -1))
    for name in ("lam", "neighbor_count", "contact_kind", "x_bound"):
        np.testing.assert_array_equal(w0[name], w1[name], err_msg=name)


def test_one_thread_a_block_steps_exactly_as_the_staged_step():
    assert_same(run_case1(0), run_case1(64))  # the CPU runs one thread a block without enable_cpu_blocks


def test_a_block_of_many_threads_steps_exactly_as_the_staged_step(cpu_blocks):
    # Each row is still summed by one thread in one order, and the rows are sorted: only the rank of a particle in
    # its cell (atomic order) differs, which the sorted rows do not see.
    assert_same(run_case1(0), run_case1(32))


def horizon_gradient(step_block: int, **params):
    """Loss and dL/dU of the 10-step box rollout of tests/test_rollout.py, its steps in blocks or staged."""
    model, solver, state = settled_box(params=SimParams(step_block=step_block, **params))
    rollout = Rollout(model, 10, solver=solver)
    u = trajectory([3.5, 1.0, 2.5])  # where the staged step's gradient is checked (test_rollout.py)
    loss, grad = rollout.loss_and_grad(state, u)
    return np.asarray(loss).copy(), grad.copy(), rollout, state, u


def test_block_step_backward_matches_the_staged_adjoints_and_finite_differences():
    """The block's own backward pass (``step_world_in_block_backward``) gives the staged step's dL/dU within float
    rounding, and central finite differences of the block's loss within 1 %, as the staged step's do."""
    loss0, grad0, _, _, _ = horizon_gradient(0)
    loss1, grad1, rollout, state, u = horizon_gradient(16)
    np.testing.assert_array_equal(loss0, loss1)  # the forward is the staged step's
    assert np.all(np.abs(grad0).reshape(10, -1).max(axis=1) > 0.0)  # every step's nozzle has a gradient
    assert np.linalg.norm(grad1 - grad0) / np.linalg.norm(grad0) < 1e-5
    fd = finite_difference(rollout, state, u, eps=1e-3)
    assert np.linalg.norm(fd) > 0.1
    assert relative_error(grad1[:, 0], fd) <= 1e-2


def test_block_step_backward_over_many_threads_matches_one_thread(cpu_blocks):
    """With 32 threads a block (CPU fibres) the adjoint's scattered sums add in another order: the same dL/dU
    within float rounding."""
    _, grad1, _, _, _ = horizon_gradient(1)
    _, grad32, _, _, _ = horizon_gradient(32)
    assert np.linalg.norm(grad32 - grad1) / np.linalg.norm(grad1) < 1e-5


def test_block_step_with_wall_friction_records_the_staged_adjoints():
    """Walls with friction have no block adjoint: the tape gets the staged step's adjoints, so dL/dU is the staged
    step's bit for bit."""
    loss0, grad0, _, _, _ = horizon_gradient(0, wall_friction=0.3)
    loss1, grad1, _, _, _ = horizon_gradient(16, wall_friction=0.3)
    np.testing.assert_array_equal(loss0, loss1)
    np.testing.assert_array_equal(grad0, grad1)
    assert np.abs(grad0).max() > 0.1


def test_block_step_in_a_captured_graph_runs_the_episode_of_the_staged_step():
    finals = []
    for block in (0, 8):
        scene = box_scene(size=(5.0, 4.0), max_particles=60)
        model = Model.from_scene(scene, params=SimParams(step_block=block), device="cpu")
        loop = ClosedLoop(model)
        loop.run(60, nozzle=[0.0, 1.0, 0.0], suction=False, count=False)
        loop.run(40, nozzle=[0.5, 0.8, 0.0], suction=True, count=False)
        finals.append(loop.state.to_numpy())
    assert (finals[0]["particle_status"] == 2).sum() > 0
    for name in finals[0]:
        np.testing.assert_array_equal(finals[0][name], finals[1][name], err_msg=name)


@pytest.mark.parametrize("params, named", [
    (dict(walls="mesh"), "SimParams.walls"),
    (dict(neighbor_skin=0.4), "SimParams.neighbor_skin"),
    (dict(suction_each_iteration=True), "SimParams.suction_each_iteration"),
    (dict(xsph_viscosity=0.01), "SimParams.xsph_viscosity"),
    (dict(cohesion=1.0), "SimParams.cohesion"),
    (dict(iterations=0), "SimParams.iterations"),
])
def test_settings_the_block_cannot_run_are_refused_by_name(params, named):
    model = Model.from_scene(box_scene(size=(5.0, 4.0), max_particles=20), params=SimParams(step_block=32, **params),
                             device="cpu")
    with pytest.raises(ValueError, match="SimParams.step_block = 32") as err:
        SolverPBF(model)
    assert named in str(err.value)


@pytest.mark.parametrize("value", [-1, 1025, 2.5])
def test_step_block_out_of_range_is_refused(value):
    with pytest.raises(ValueError, match="SimParams.step_block"):
        SimParams(step_block=value)


def test_mpc_episode_with_the_block_step_follows_the_staged_one():
    """Algorithm 2 with Algorithm 3's start on case1, its iterations captured in a graph with the block's forward
    and backward passes: the same start and, over 12 control steps, a nozzle path within 0.01 cm of the staged
    step's (the gradients differ in their last bits) and the same blood left up to a particle or two."""
    from hemosuction.mpc import Episode, EpisodeSettings

    settings = EpisodeSettings(warmup=150, steps=12, horizon=4, iterations=3, start_samples=2, lookahead=3)
    results = [Episode("case1", "mpc", settings, sim=SimParams(step_block=block), device="cpu").run()[0][0]
               for block in (0, 8)]
    staged, block = results
    np.testing.assert_array_equal(staged.start, block.start)
    path = np.asarray(staged.nozzle_path)
    assert np.linalg.norm(path[-1] - path[0]) > 0.05  # the nozzle moved (by 0.09 cm)
    assert np.abs(path - np.asarray(block.nozzle_path)).max() < 1e-2
    assert abs(staged.remaining[-1] - block.remaining[-1]) <= 2
