"""Suction control: metrics, constraints, the baselines, Algorithm 2 (MPC) and Algorithm 3 (start selection)."""

from __future__ import annotations

import numpy as np
import pytest

from hemosuction.mpc import (
    FixedPolicy,
    MPCController,
    MPCParams,
    PathPolicy,
    ToolConstraints,
    average_metrics,
    path_length,
    remaining_fraction,
    Episode,
    EpisodeSettings,
    replicate_state,
    select_start,
    suction_metrics,
    tau,
)
from hemosuction.mpc.policies import POLICY_NAMES
from hemosuction.pbf import Model, SolverPBF
from hemosuction.scenes.box import box_scene

import _reference as R


# ---------------------------------------------------------------- metrics

def test_tau_and_residual_on_synthetic_curves():
    """τ is the first step at or below the level; a curve that never gets there gives None, never a number."""
    f = np.array([1.0, 0.8, 0.6, 0.5, 0.3, 0.12, 0.1, 0.2])
    assert tau(f, 0.5) == 3 and tau(f, 0.1) == 6 and tau(f, 0.4) == 4
    m = suction_metrics(f, np.zeros((len(f), 3)))
    assert m.residual == pytest.approx(0.2) and m.tau50 == 3 and m.tau90 == 6 and m.tau60 == 4
    flat = suction_metrics(np.array([1.0, 0.9, 0.7, 0.65]), np.zeros((4, 3)))
    assert flat.tau50 is None and flat.tau90 is None and flat.tau60 is None
    assert flat.to_dict()["tau50"] is None


def test_remaining_fraction_and_path_length():
    """f(t) is normalised by the count at t0 (and may exceed 1 while the bleed outpaces suction); path lengths add
    the segments, in 3-D and in the x–z plane."""
    np.testing.assert_allclose(remaining_fraction([200, 220, 100, 0]), [1.0, 1.1, 0.5, 0.0])
    np.testing.assert_allclose(remaining_fraction([0, 0]), [0.0, 0.0])
    p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 1]], float)
    assert path_length(p) == pytest.approx(6.0)
    assert path_length(p, horizontal=True) == pytest.approx(4.0)


def test_average_metrics_keeps_undefined_tau_undefined():
    """Averaging variants (Table II's "(avg)") gives None for a τ that any variant never reached."""
    a = suction_metrics(np.array([1.0, 0.4, 0.05]), np.zeros((3, 3)))
    b = suction_metrics(np.array([1.0, 0.6, 0.45]), np.zeros((3, 3)))
    avg = average_metrics([a, b])
    assert avg["residual"] == pytest.approx(0.25) and avg["tau50"] == pytest.approx(1.5) and avg["tau90"] is None


# ---------------------------------------------------------------- constraints and gradient normalisation

@pytest.fixture(scope="module")
def constraints():
    return ToolConstraints(lower=np.array([0.0, 1.0, 0.0]), upper=np.array([9.5, 9.0, 7.7]),
                           obstacles=[(np.array([0.0, 0.5, 2.4]), np.array([7.0, 3.0, 5.8]))], max_step=0.05)


def test_projection_kernel_matches_the_float64_reference(constraints):
    """ToolConstraints.project_points (the kernel, float32) gives the reference's feasible points: out of the box,
    inside the obstacle near each side, and on the box's edge where the nearest side lies outside the box."""
    rng = np.random.default_rng(0)
    points = np.concatenate([
        rng.uniform([-2, -1, -2], [12, 11, 10], (300, 3)),  # anywhere, mostly outside the box
        rng.uniform([0.0, 1.0, 2.4], [7.0, 3.0, 5.8], (300, 3)),  # inside the obstacle
        [[6.9, 1.0, 4.0], [0.05, 2.0, 4.0], [3.0, 2.0, 2.45], [3.5, 2.0, 4.1]],
    ])
    c = constraints
    got = c.project_points(points)
    want = R.project_points(c.lower, c.upper, c.obstacles, points)
    np.testing.assert_allclose(got, want, atol=1e-5)
    lo, hi = c.obstacles[0]
    assert not np.any(np.all((got > lo + 1e-5) & (got < hi - 1e-5), axis=1))
    assert (got >= c.lower - 1e-6).all() and (got <= c.upper + 1e-6).all()


def test_warm_start_kernel_is_feasible_and_matches_the_reference(constraints):
    """The warm start (kernels.warm_start_plan) shifts the previous plan by a step and makes each point feasible and
    at most 0.05 cm per coordinate from the one before (the first from the nozzle now), as the reference does."""
    import warp as wp

    from hemosuction import kernels as K

    rng = np.random.default_rng(1)
    h, b = 10, 6
    c = constraints
    now = np.array([[8.0, 1.0, 1.0]] * 3 + [[3.0, 1.5, 2.3]] * 3)
    previous = now[None] + rng.normal(0, 2.0, (h, b, 3))
    out = wp.zeros((h, b), dtype=wp.vec3)
    wp.launch(K.warm_start_plan, dim=b, inputs=[h, c.limits(), wp.array(previous.astype(np.float32), dtype=wp.vec3),
                                                wp.array(now.astype(np.float32), dtype=wp.vec3)], outputs=[out])
    got = out.numpy()
    for w in range(b):
        shifted = np.concatenate([previous[1:, w], previous[-1:, w]])
        want = R.feasible_trajectory(c.lower, c.upper, c.obstacles, c.max_step, now[w], shifted)
        np.testing.assert_allclose(got[:, w], want, atol=2e-5)
        steps = np.abs(np.diff(np.vstack([now[w], got[:, w]]), axis=0))
        assert steps.max() <= 0.05 + 1e-6
    lo, hi = c.obstacles[0]
    assert not np.any(np.all((got > lo + 1e-5) & (got < hi - 1e-5), axis=-1))


def test_point_inside_obstacle_leaves_through_nearest_side(constraints):
    """A point inside the inflated obstacle moves to its nearest vertical side."""
    p = constraints.project_point([6.9, 1.0, 4.0])
    np.testing.assert_allclose(p, [7.0, 1.0, 4.0])


def test_path_policy_moves_at_constant_speed(constraints):
    """End-to-emit moves 0.05 cm per step along its waypoints and stops at the last one."""
    policy = PathPolicy("end-to-emit", [[8.0, 1.0, 7.0], [8.0, 1.0, 6.0], [9.0, 1.0, 6.0]], constraints)
    start = policy.reset(None, None)
    pts = np.array([start] + [policy.act(None, start, k)[0] for k in range(60)])
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(d[:39], 0.05, atol=1e-9)
    np.testing.assert_allclose(pts[-1], [9.0, 1.0, 6.0])
    assert FixedPolicy("fixed-end", [1.0, 0.0, 1.0], constraints).act(None, None, 5)[0][1] == 1.0  # lifted into the box


# ---------------------------------------------------------------- episodes on a small scene

@pytest.fixture(scope="module")
def small():
    """A 6 × 4 cm box filled for 60 steps by a bleed at one end (landmarks: end and middle)."""
    scene = box_scene(size=(6.0, 4.0), max_particles=120)
    episode = Episode(scene, None, EpisodeSettings(warmup=60))
    return scene, episode.model, episode.solver, episode.warm_up()


def test_mpc_horizon_loss_falls_over_iterations(small):
    """On a fixed state the MPC's horizon loss falls over its gradient iterations."""
    scene, model, solver, state = small
    params = MPCParams(horizon=8, iterations=8)
    ctl = MPCController(model, ToolConstraints.from_scene(scene), params, solver=solver)
    start = np.array([5.0, 1.0, 2.0])
    ctl.reset(start)
    info = ctl.solve(state, start)
    losses = info.losses[:, 0]
    assert info.iterations == 8 and len(losses) == 8
    assert losses[-1] < losses[0] - 0.1 and np.all(np.diff(losses) < 1e-3) and info.loss[0] == losses.min()
    assert np.isfinite(info.grad_norm[0]) and info.grad_norm[0] > 0


@pytest.mark.parametrize("name", POLICY_NAMES)
def test_every_policy_runs_an_episode_within_the_step_limit(small, name):
    """Each policy runs end to end; every executed nozzle move is within 0.05 cm per coordinate."""
    scene, model, solver, state = small
    settings = EpisodeSettings(warmup=60, steps=12, horizon=4, iterations=2, start_samples=2, lookahead=3, seed=1)
    episode = Episode(scene, name, settings)
    for (result,) in episode.run():
        assert result.policy == name and len(result.remaining) == 13 and result.remaining[0] == 1.0
        assert result.blood_at_t0 == int(model.status_counts(state)[0, 1])
        moves = np.abs(np.diff(result.nozzle_path, axis=0))
        assert moves.max() <= 0.05 + 1e-6
        assert 0.0 <= result.metrics.residual
        if name == "mpc":
            assert len(result.losses) == 12 and result.start_candidates is not None


def test_mpc_clears_more_than_doing_nothing(small):
    """Over 40 steps the MPC (starting at the pool) removes blood: the remaining fraction falls below 1."""
    scene, model, solver, state = small
    episode = Episode(scene, "mpc", EpisodeSettings(warmup=60, steps=40, horizon=5, iterations=3, start_samples=0))
    episode.policies[0].fixed_start = np.array([3.0, 1.0, 2.0])
    (result,), = episode.run()
    assert result.remaining[-1] < 0.8


def test_batched_start_selection_equals_one_at_a_time(small):
    """Algorithm 3 with its candidates as batched worlds gives exactly the counts of running them one by one."""
    scene, model, solver, state = small
    c = ToolConstraints.from_scene(scene)
    params = MPCParams(horizon=3, iterations=2)
    batched = select_start(model, state, c, params, samples=3, lookahead=6, seed=4, batched=True)
    serial = select_start(model, state, c, params, samples=3, lookahead=6, seed=4, batched=False)
    np.testing.assert_array_equal(batched.candidates, serial.candidates)
    np.testing.assert_array_equal(batched.remaining, serial.remaining)
    assert batched.best_index == serial.best_index == int(np.argmin(serial.remaining))
    assert len(set(serial.remaining.tolist())) > 1 or serial.remaining[0] < model.status_counts(state)[0, 1]


def test_the_winners_end_is_where_algorithm_2_from_its_start_is_after_the_look_ahead(small):
    """``StartResult.end`` (batched or one at a time) is the state and nozzle that Algorithm 2 run from the winning
    start for the look-ahead's steps reaches in a model of its own: the episode's own first steps."""
    from hemosuction.mpc.loop import ClosedLoop

    scene, model, solver, state = small
    c = ToolConstraints.from_scene(scene)
    params = MPCParams(horizon=3, iterations=2)
    batched = select_start(model, state, c, params, samples=3, lookahead=6, seed=4, batched=True)
    serial = select_start(model, state, c, params, samples=3, lookahead=6, seed=4, batched=False)
    loop = ClosedLoop(model)
    loop.state.assign(state)
    controller = MPCController(model, c, params, solver=loop.solver)
    controller.reset(batched.best[None])
    run = loop.run(6, nozzle=batched.best, act=lambda now, at, k: controller.act(now, at), count=False)
    own = loop.state.to_numpy()
    for result in (batched, serial):
        end = result.end
        assert end["steps"] == 6 and int(end["sim_step"][0]) == int(own["sim_step"][0])
        np.testing.assert_array_equal(end["particle_status"], own["particle_status"])
        np.testing.assert_allclose(end["particle_x"], own["particle_x"], atol=1e-5)
        np.testing.assert_allclose(end["particle_v"], own["particle_v"], atol=1e-3)
        np.testing.assert_allclose(end["nozzle"], run.nozzle[-1][0], atol=1e-6)
    assert not np.allclose(batched.end["nozzle"], batched.best)  # Algorithm 2 moved the nozzle: a real end


def test_batched_worlds_step_like_single_worlds(small):
    """Worlds of one model with different nozzles evolve exactly like separate single-world models."""
    scene, model, solver, state = small
    nozzles = np.array([[2.0, 1.0, 2.0], [4.5, 1.0, 1.0], [5.0, 1.0, 3.0]])
    many = Model.from_scene(scene, num_worlds=3)
    batched = replicate_state(model, state, many)
    sb = SolverPBF(many)
    other = many.state()
    ctl = many.control()
    ctl.set_nozzle(nozzles)
    for _ in range(15):
        sb.step(batched, other, ctl)
        batched, other = other, batched
    xb = batched.particle_x.numpy().reshape(3, -1, 3)
    for w in range(3):
        a, b = model.state(), model.state()
        a.assign(state)
        c1 = model.control()
        c1.set_nozzle(nozzles[w])
        for _ in range(15):
            solver.step(a, b, c1)
            a, b = b, a
        np.testing.assert_array_equal(xb[w], a.particle_x.numpy())


def test_non_finite_loss_or_gradient_skips_the_update(small):
    """An iteration whose loss or gradient is not finite changes nothing: it is counted, never becomes the best, and
    the applied nozzle stays finite and within the step limit."""
    scene, model, solver, state = small
    ctl = MPCController(model, ToolConstraints.from_scene(scene), MPCParams(horizon=4, iterations=4), solver=solver)
    ctl.rollout.use_graph = False  # eager iterations, so that each one can be poisoned from here
    real = ctl.rollout.forward_backward
    calls = []

    def flaky():
        real()
        calls.append(len(calls))
        if len(calls) == 2:  # a NaN loss
            ctl.rollout.loss.fill_(np.nan)
        elif len(calls) == 3:  # an infinite gradient
            grad = ctl.rollout.nozzle_x.grad.numpy()
            grad[0, 0, 0] = np.inf
            ctl.rollout.nozzle_x.grad.assign(grad)

    ctl.rollout.forward_backward = flaky
    start = np.array([5.0, 1.0, 2.0])
    ctl.reset(start)
    target, info = ctl.act(state, start)
    assert info.skipped == 2 and len(calls) == 4
    assert np.isnan(info.losses[1, 0]) and np.isfinite(info.loss).all()
    assert np.isfinite(info.plan).all() and np.isfinite(target).all()
    assert np.abs(target[0] - start).max() <= 0.05 + 1e-6


def test_skipped_updates_reach_the_recording_text_log():
    """A control step with skipped MPC updates writes a warning line to the viewer's text log at that step."""
    from hemosuction.scenes.box import box_scene
    from hemosuction.tools.viewer import EpisodeRecorder, Frame, Viewer

    class Capture(Viewer):
        def __init__(self):
            self.texts = []

        def log_text(self, name, text, level="WARN"):
            self.texts.append((name, text, level))

    viewer = Capture()
    recorder = EpisodeRecorder(viewer, box_scene())
    frame = Frame(step=7, control=True, particles=np.zeros((0, 3)), classes=np.zeros(0, np.uint16),
                  nozzle=np.zeros(3), remaining=0.5, loss=1.0, grad_norm=0.1, skipped=2)
    recorder.log(frame)
    recorder.log(Frame(step=8, control=True, particles=np.zeros((0, 3)), classes=np.zeros(0, np.uint16),
                       nozzle=np.zeros(3), remaining=0.5))
    assert len(viewer.texts) == 1 and "2 MPC update(s) skipped" in viewer.texts[0][1]
    assert viewer.texts[0][2] == "WARN"


@pytest.mark.parametrize("stop_loss", [0.0, "early"])
def test_mpc_matches_the_float64_reference(small, stop_loss):
    """Algorithm 2 on the device (kernels/plan.py, float32, one graph an iteration) plans what the float64 reference
    plans on the same rollout, to float32 precision: two worlds from different starts, an obstacle the nozzle is
    pushed out of, three control steps; with an early stop too (the worlds stop at different iterations)."""
    from hemosuction.mpc import replicate_state
    from hemosuction.pbf import Rollout

    scene, model, _, state = small
    many = Model.from_scene(scene, num_worlds=2)
    batched = replicate_state(model, state, many)
    box = ToolConstraints.from_scene(scene)
    constraints = ToolConstraints(lower=box.lower, upper=box.upper, max_step=box.max_step,
                                  obstacles=[(np.array([3.0, 0.0, 1.6]), np.array([3.6, 9.0, 2.4]))])
    starts = np.array([[3.7, 1.0, 2.0], [1.5, 1.0, 3.0]])
    reference = R.ReferenceMPC(Rollout(many, 6), constraints, MPCParams(horizon=6, iterations=6))
    if stop_loss == "early":
        reference.reset(starts)
        losses = reference.act(batched, starts)[4]
        stop_loss = float(losses[1:3, 1].mean())  # world 1 stops at iteration 3, world 0 (lower loss) at once
    params = MPCParams(horizon=6, iterations=6, stop_loss=stop_loss)
    reference.p = params
    ctl = MPCController(many, constraints, params)
    ref_nozzle, nozzle = starts.copy(), starts.copy()
    reference.reset(starts)
    ctl.reset(starts)
    moved = False
    for step in range(3):
        ref_nozzle, plan, best, iterations, losses, skipped, norm = reference.act(batched, ref_nozzle)
        nozzle, info = ctl.act(batched, nozzle)
        if params.stop_loss > 0 and step == 0:
            assert iterations == 3
        assert info.iterations == iterations and info.skipped == 0
        np.testing.assert_array_equal(info.skipped_per_world, skipped)
        np.testing.assert_allclose(info.plan, plan, atol=2e-4)
        np.testing.assert_allclose(nozzle, ref_nozzle, atol=2e-4)
        np.testing.assert_allclose(info.losses, losses, rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(info.loss, best, rtol=1e-3, atol=1e-5)
        np.testing.assert_allclose(info.grad_norm, norm, rtol=1e-3)
        moved |= np.abs(plan - plan[:1]).max() > 0.01
        # Each control step from the same start: a rollout's loss is chaotic in the nozzle path (a particle lifted
        # to y_goal or not), so float32 and float64 plans carried over several steps drift apart by more than
        # rounding; the next step starts both from the device's plan.
        reference.plan, ref_nozzle = info.plan.astype(float), nozzle.copy()
    assert moved  # the plans did move
    obstacle_lo, obstacle_hi = constraints.obstacles[0]
    # (float32 on the device: a point pushed out onto a side may sit 1e-7 inside it)
    inside = np.all((info.plan > obstacle_lo + 1e-5) & (info.plan < obstacle_hi - 1e-5), axis=-1)
    assert not inside.any()


def test_update_plan_kernel_skips_non_finite_worlds():
    """The device update leaves a world whose loss or gradient is not finite as it was (counted, never the best);
    a finite world takes its step, becomes the best, and is projected out of the obstacle."""
    import warp as wp

    from hemosuction import kernels as K

    h, b = 3, 3
    u = np.tile(np.array([2.0, 1.0, 2.0], np.float32), (h, b, 1))
    grad = np.tile(np.array([-4.0, 0.0, 0.0], np.float32), (h, b, 1))  # downhill is +x, into the obstacle
    grad[1, 2, 1] = np.inf
    loss = np.array([1.0, np.nan, 2.0], np.float32)
    arrays = dict(
        nozzle_x=wp.array(u, dtype=wp.vec3), best_loss=wp.array(np.full(b, np.inf, np.float32), dtype=float),
        best=wp.zeros((h, b), dtype=wp.vec3), done=wp.zeros(b, dtype=int), history=wp.zeros((4, b), dtype=float),
        norm=wp.zeros(b, dtype=float), skipped=wp.zeros(b, dtype=int), running=wp.zeros(1, dtype=int),
    )
    limits = ToolConstraints(lower=np.array([0.0, 1.0, 0.0]), upper=np.array([9.0, 9.0, 9.0]), max_step=0.05,
                             obstacles=[(np.array([2.1, 0.0, 1.0]), np.array([3.0, 9.0, 3.0]))]).limits()
    wp.launch(K.update_plan, dim=b,
              inputs=[h, 4, 0.0, 0.3, 0.95, 20, limits, wp.array([1], dtype=int), wp.array(u[0], dtype=wp.vec3), wp.array(loss, dtype=float),
                      wp.array(grad, dtype=wp.vec3), arrays["nozzle_x"], arrays["best_loss"], arrays["done"],
                      arrays["skipped"]],
              outputs=list(arrays.values()))
    out = {k: v.numpy() for k, v in arrays.items()}
    np.testing.assert_array_equal(out["skipped"], [0, 1, 1])
    assert out["running"][0] == 3
    np.testing.assert_array_equal(out["best_loss"], [1.0, np.inf, np.inf])
    np.testing.assert_array_equal(out["nozzle_x"][:, 1:], u[:, 1:])  # the non-finite worlds did not move
    np.testing.assert_array_equal(out["best"][:, 0], u[:, 0])  # the best is the trajectory that was evaluated
    # World 0: the normalised step is 0.3 cm in +x, to x = 2.3 inside the obstacle: pushed out through its nearest
    # side (x = 2.1), then clipped to 0.05 a step from the nozzle at x = 2.0.
    np.testing.assert_allclose(out["nozzle_x"][:, 0, 0], [2.05, 2.1, 2.1], atol=1e-6)
    assert np.isnan(out["norm"][1:]).all() and out["norm"][0] == pytest.approx(np.sqrt(3 * 16.0))
    np.testing.assert_array_equal(out["history"][0, :1], [1.0])
