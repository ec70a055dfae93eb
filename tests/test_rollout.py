"""The taped horizon (``pbf.Rollout``): dL/dU against central finite differences, tape hygiene, and the
independence of batched worlds."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from hemosuction import kernels as K
from hemosuction.pbf import Model, Rollout, SimParams, SolverPBF
from hemosuction.scenes.box import box_scene

HORIZON = 10


def settled_box(steps: int = 80, **model_kw):
    """60 particles emitted into a 5 × 4 cm box and left to pool, suction off."""
    scene = box_scene(size=(5.0, 4.0), max_particles=60)
    model = Model.from_scene(scene, **model_kw)
    solver = SolverPBF(model)
    a, b = model.state(), model.state()
    control = model.control()
    control.suction = False
    for _ in range(steps):
        solver.step(a, b, control)
        a, b = b, a
    return model, solver, a


def trajectory(start, horizon=HORIZON):
    """A short straight nozzle path [cm]."""
    return (np.asarray(start, np.float32) + np.linspace(0.0, 0.3, horizon)[:, None] * [1.0, 0.0, 0.5]).astype(
        np.float32
    )


def finite_difference(rollout: Rollout, state, u: np.ndarray, eps: float) -> np.ndarray:
    fd = np.zeros_like(u)
    for t in range(u.shape[0]):
        for c in range(3):
            up, um = u.copy(), u.copy()
            up[t, c] += eps
            um[t, c] -= eps
            fd[t, c] = (rollout.loss_only(state, up)[0] - rollout.loss_only(state, um)[0]) / (2.0 * eps)
    return fd


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def gradient_error(rollout: Rollout, state, u: np.ndarray, eps: float) -> tuple[float, np.ndarray]:
    """The relative error of the rollout's dL/dU against central differences at ``eps``, and the rollout's loss
    (the differences must not vanish: a test of a flat loss could not fail)."""
    loss, grad = rollout.loss_and_grad(state, u)
    fd = finite_difference(rollout, state, u, eps=eps)
    assert np.linalg.norm(fd) > 0.1
    return relative_error(grad[:, 0], fd), loss


@pytest.mark.parametrize("walls", ["sdf", "mesh"])
def test_rollout_gradient_matches_finite_differences(walls):
    """dL/dU of a 10-step rollout in a box (default physics: gravity, walls, removal) is within 1 % of central
    finite differences, with the walls as a distance grid and as the mesh."""
    model, solver, state = settled_box(params=SimParams(walls=walls))
    assert model.wall_model == walls
    rollout = Rollout(model, HORIZON, solver=solver)
    u = trajectory([3.5, 1.0, 2.5])
    loss, grad = rollout.loss_and_grad(state, u)
    assert loss[0] > 0 and (rollout.final_state.particle_status.numpy() == 2).any()  # suction acted
    # eps = 1e-3: with walls the central difference's truncation error dominates (0.17 %, 0.70 %, 6.8 % against
    # the gradient at eps = 1e-3, 3e-3, 1e-2 here); without them (below) float32 rounding does, and 3e-3 is better.
    fd = finite_difference(rollout, state, u, eps=1e-3)
    assert np.linalg.norm(fd) > 0.1
    assert relative_error(grad[:, 0], fd) <= 1e-2


def test_rollout_gradient_matches_finite_differences_with_surface_tension_and_adhesion():
    """The same box with Akinci et al.'s surface tension and adhesion on (kernels/surface.py): dL/dU of the 10-step
    rollout within 1 % of central differences."""
    model, solver, state = settled_box(params=SimParams(cohesion=1.0, adhesion=500.0))
    error, loss = gradient_error(Rollout(model, HORIZON, solver=solver), state, trajectory([3.5, 1.0, 2.5]), 1e-3)
    assert loss[0] > 0 and error <= 1e-2


def test_rollout_gradient_in_the_adhesion_matches_finite_differences():
    """dL/da for the adhesion a [cm/s²] (``Model.adhesion.grad`` after a recorded rollout, kernels/surface.py) of a
    5-step rollout in the settled box at a = 500, within 3 % of central differences of the loss at a ± 20 (the loss
    moves by about 1e-4 of itself there: float32 rounding needs the wide step; the loss is smooth in a). The
    gradient is zeroed between passes: a second pass gives the same, not twice it."""
    model, solver, state = settled_box(params=SimParams(adhesion=500.0))
    rollout = Rollout(model, 5, solver=solver)
    u = trajectory([3.5, 1.0, 2.5], 5)
    rollout.loss_and_grad(state, u)
    grad = float(model.adhesion.grad.numpy()[0])
    rollout.loss_and_grad(state, u)
    assert float(model.adhesion.grad.numpy()[0]) == grad
    losses = []
    for a in (520.0, 480.0):
        model.set_adhesion(a)
        losses.append(float(rollout.loss_only(state, u)[0]))
    model.set_adhesion(500.0)
    fd = (losses[0] - losses[1]) / 40.0
    assert abs(fd) > 1e-6
    assert grad == pytest.approx(fd, rel=3e-2)


def test_rollout_gradient_in_the_adhesion_matches_finite_differences_in_the_cavity():
    """dL/da in case1 after its warm-up at a = 1500 over 1 and 10 steps, with the walls' smooth normals: the loss is
    smooth in a (central differences at a ± 0.3 and a ± 30 agree), and the tape's gradient is within 5 % of them.
    (With the cell normals the same differences jump between a ± 0.3 and ± 30, by up to 100× and in sign, and the
    tape's dL/da after 10 steps was 190× the differences and of the other sign: a pushed particle crossing a cell
    face of the wall grid jumped, and the adjoint held each push's normal constant.)"""
    from hemosuction.mpc import Episode, EpisodeSettings
    from hemosuction.scenes.builtin import load_builtin

    scene = load_builtin("case1")
    episode = Episode(scene, None, EpisodeSettings(warmup=200), sim=SimParams(adhesion=1500.0, **SMOOTH))
    state, model = episode.warm_up(), episode.model
    for horizon in (1, 10):
        rollout = Rollout(model, horizon)
        u = np.repeat(np.asarray(scene.landmarks.flow_middle, np.float32)[None], horizon, axis=0)
        model.set_adhesion(1500.0)
        rollout.loss_and_grad(state, u)
        grad = float(model.adhesion.grad.numpy()[0])
        fd = {}
        for eps in (0.3, 30.0):
            losses = []
            for a in (1500.0 + eps, 1500.0 - eps):
                model.set_adhesion(a)
                losses.append(float(rollout.loss_only(state, u)[0]))
            fd[eps] = (losses[0] - losses[1]) / (2.0 * eps)
        model.set_adhesion(1500.0)
        assert abs(fd[30.0]) > 1e-6
        assert fd[0.3] == pytest.approx(fd[30.0], rel=0.4)  # float32 rounding of the loss limits a ± 0.3
        assert grad == pytest.approx(fd[30.0], rel=5e-2), horizon


def test_set_adhesion_reaches_captured_graphs_and_keeps_the_default_physics_bare():
    """``Model.set_adhesion`` changes what a rollout whose graph was captured before computes (the kernel reads the
    model's array): its loss and gradient then equal a fresh eager rollout's at the new value, bit for bit. The
    value is checked against SimParams' bound, a model of the default physics has no adhesion stage (no extra
    array, no extra launch) and takes only 0."""
    model, solver, state = settled_box(steps=40, params=SimParams(adhesion=500.0))
    graph = Rollout(model, 4, solver=solver)
    u = trajectory([3.0, 1.0, 2.0], 4)
    before = graph.loss_and_grad(state, u)
    model.set_adhesion(2500.0)
    assert model.params.adhesion == 2500.0 and model.adhesion.numpy()[0] == 2500.0
    after = graph.loss_and_grad(state, u)
    fresh = Rollout(model, 4, solver=solver, use_graph=False).loss_and_grad(state, u)
    assert not np.array_equal(before[1], after[1])
    np.testing.assert_array_equal(after[0], fresh[0])
    np.testing.assert_array_equal(after[1], fresh[1])
    with pytest.raises(ValueError, match=r"set_adhesion: adhesion = 3001 cm/s² exceeds particle_radius / dt²"):
        model.set_adhesion(3001.0)
    with pytest.raises(ValueError, match=r"set_adhesion: adhesion = -1.0 must be finite and >= 0"):
        model.set_adhesion(-1.0)
    bare, bare_solver, _ = settled_box(steps=1)
    assert not bare.adhesion_stage and bare_solver.make_scratch(False).particle_x_adhesion is None
    assert bare_solver.adhesion_profile is None and not bare.adhesion.requires_grad
    bare.set_adhesion(0.0)
    with pytest.raises(ValueError, match="without the adhesion stage"):
        bare.set_adhesion(100.0)


SMOOTH = {"wall_normals": "smooth"}


@pytest.mark.parametrize("physics, tolerance, eps", [
    ({}, 3e-2, 3e-3), ({"cohesion": 1.0, "adhesion": 1000.0}, 3e-2, 3e-3), ({"wall_friction": 0.3}, 3e-2, 3e-3),
    (SMOOTH, 5e-3, 3e-3), ({"cohesion": 1.0, "adhesion": 1000.0, **SMOOTH}, 5e-3, 3e-3),
    ({"wall_friction": 0.3, **SMOOTH}, 5e-3, 3e-3), ({"wall_friction": 0.3, "adhesion": 1500.0, **SMOOTH}, 5e-2, 1e-3),
], ids=["default", "akinci", "friction", "smooth", "smooth-akinci", "smooth-friction", "smooth-friction-adhesion"])
def test_rollout_gradient_matches_finite_differences_in_the_cavity(physics, tolerance, eps):
    """The built-in cavity after its warm-up, the nozzle over the blood by the bleed (fillets, the corner of two
    walls): dL/dU of a 2-step rollout on the wall grid within 3 % of central differences, with the default physics,
    with surface tension and adhesion, and with wall friction (with adhesion and friction together at eps 1e-3, 1.9
    %: at 2e-3 – 1e-2 it is 8–14 %, most particles of the pool then sitting at friction's kink between sticking and
    sliding, which a wider difference straddles). eps = 3e-3 otherwise: on this scene the float32 rounding of the
    loss dominates the
    difference below eps ≈ 1e-3 (20–80 % off at 3e-4 with the default physics, on the grid and on the mesh alike).
    With the walls' smooth normals (``SimParams.wall_normals``) the loss is continuous where the cell normals make it
    jump, and the same gradients are within 0.1 % (measured 0.02–0.08 %; with friction and adhesion 2.5 %)."""
    from hemosuction.mpc import Episode, EpisodeSettings
    from hemosuction.scenes.builtin import load_builtin

    episode = Episode(load_builtin("case1"), None, EpisodeSettings(warmup=200), sim=SimParams(**physics))
    state = episode.warm_up()
    assert episode.model.wall_model == "sdf"
    error, loss = gradient_error(Rollout(episode.model, 2), state, trajectory([2.0, 1.0, 1.2], horizon=2), eps)
    assert loss[0] > 0 and error <= tolerance


def test_rollout_gradient_matches_finite_differences_free_blob():
    """The same for a blob without gravity and away from walls, where nothing is discontinuous but removal."""
    scene = box_scene(size=(8.0, 8.0), max_particles=64)
    model = Model.from_scene(scene, params=SimParams(gravity=(0.0, 0.0, 0.0)))
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.72 + [3.0, 4.0, 3.0]
    state = model.state_with_particles(g + np.random.default_rng(0).normal(0, 0.05, g.shape))
    state.set_numpy(sim_step=10**6)  # the emitter is spent
    rollout = Rollout(model, HORIZON)
    for start in ([6.0, 4.0, 4.0], [4.0, 3.0, 6.0]):
        u = trajectory(start)
        _, grad = rollout.loss_and_grad(state, u)
        fd = finite_difference(rollout, state, u, eps=3e-3)
        assert relative_error(grad[:, 0], fd) <= 1e-2, start


@pytest.mark.parametrize("threads", [1, 4])
def test_rollout_gradient_matches_finite_differences_suction_each_iteration(threads):
    """The same for the boxed pool with the suction and the walls inside every solver iteration (Alg. 1 as the
    paper prints it), where each iteration's x + Δx is applied by its own launch and the next iteration's density
    sums read the walls' output; with one thread a row and with the GPU's split of 4."""
    model, solver, state = settled_box(params=SimParams(suction_each_iteration=True))
    solver.sum_threads = threads
    rollout = Rollout(model, HORIZON, solver=solver)
    u = trajectory([3.5, 1.0, 2.5])
    _, grad = rollout.loss_and_grad(state, u)
    fd = finite_difference(rollout, state, u, eps=1e-3)
    assert np.linalg.norm(fd) > 0.1
    assert relative_error(grad[:, 0], fd) <= 1e-2


def test_rollout_refuses_what_it_cannot_differentiate():
    """A horizon that is no whole number, a trajectory with a NaN (the loss came out finite and dL/dU NaN), a start
    state with a NaN position or velocity (the same) and a start state of another model (it was copied in part: a loss of 217 against about 16) are refused, each named."""
    model, solver, state = settled_box()
    with pytest.raises(ValueError, match=r"Rollout.horizon = 2.5 must be a whole number of steps >= 1"):
        Rollout(model, 2.5, solver=solver)
    rollout = Rollout(model, 2, solver=solver)
    u = trajectory([3.5, 1.0, 2.5], horizon=2)
    u[1, 0] = np.nan
    with pytest.raises(ValueError, match=r"Rollout: the nozzle trajectory is not finite"):
        rollout.loss_and_grad(state, u)
    for field, what in (("particle_v", "velocity"), ("particle_x", "position")):
        bad = state.to_numpy()
        slot = int(np.flatnonzero(bad["particle_status"] == K.STATUS_ACTIVE)[3])
        bad[field][slot, 1] = np.nan  # a finite loss and a NaN dL/dU
        broken = model.state()
        broken.assign(state)
        broken.set_numpy(**{field: bad[field]})
        with pytest.raises(ValueError, match=rf"Rollout: the start state has 1 active particle\(s\) whose {what} is "
                                             rf"not finite \(slot {slot}: "):
            rollout.loss_and_grad(broken, trajectory([3.5, 1.0, 2.5], horizon=2))
    other = Model.from_scene(box_scene(size=(4.0, 4.0), max_particles=30))
    with pytest.raises(ValueError, match=r"State.assign: a state of 30 particle slots into one of \d+ \(a state "
                                         r"of another model\?\)"):
        rollout.loss_and_grad(other.state(), trajectory([3.5, 1.0, 2.5], horizon=2))


def test_rollout_does_not_write_its_start_state():
    """A rollout reads the start state and never writes it; the same call twice gives the same loss and gradient."""
    model, solver, state = settled_box(steps=40)
    before = state.to_numpy()
    rollout = Rollout(model, 5, solver=solver)
    u = trajectory([3.0, 1.0, 2.0], 5)
    l1, g1 = rollout.loss_and_grad(state, u)
    l2, g2 = rollout.loss_and_grad(state, u)
    after = state.to_numpy()
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])
    np.testing.assert_array_equal(l1, l2)
    np.testing.assert_array_equal(g1, g2)


_VERIFY_SCRIPT = """
import sys
import numpy as np
import warp as wp
wp.config.log_level = wp.LOG_WARNING
wp.config.verify_autograd_array_access = True  # must be set before the kernels are compiled
sys.path.insert(0, {tests!r})
from test_rollout import settled_box, trajectory
from hemosuction.pbf import Rollout, SimParams
which = sys.argv[1]
options = dict(wall_normals="smooth", neighbor_skin=0.4) if which == "rollout-smooth" else {{}}
model, solver, state = settled_box(steps=20, params=SimParams(xsph_viscosity=0.01, vorticity_epsilon=0.01,
                                                              cohesion=1.0, adhesion=500.0, **options))
if which.startswith("rollout"):
    Rollout(model, 4, solver=solver).loss_and_grad(state, trajectory([3.0, 1.0, 2.0], 4))
else:  # one scratch shared by two recorded steps: the misuse the check exists for
    s0, s1, s2 = model.state(True), model.state(True), model.state(True)
    s0.assign(state)
    shared = solver.make_scratch(True)
    control = model.control(requires_grad=True)
    with wp.Tape() as tape:
        solver.step(s0, s1, control, scratch=shared, tape=tape)
        solver.step(s1, s2, control, scratch=shared, tape=tape)
print("done")
"""


def test_rollout_records_no_array_overwrite(tmp_path):
    """Under ``verify_autograd_array_access`` a rollout (XSPH, vorticity, surface tension and adhesion on; also with
    the walls' smooth normals and kept neighbour rows) reports no overwritten array, while reusing one scratch for
    two recorded steps does (the check can fail)."""
    import pathlib
    import subprocess
    import sys

    script = tmp_path / "verify.py"
    script.write_text(_VERIFY_SCRIPT.format(tests=str(pathlib.Path(__file__).parent)))
    marker = "may corrupt gradient computation"
    outputs = {}
    for which in ("rollout", "rollout-smooth", "shared"):
        proc = subprocess.run([sys.executable, str(script), which], capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0 and "done" in proc.stdout, proc.stderr[-2000:]
        outputs[which] = proc.stdout + proc.stderr
    # Warp's codegen check also looks at the kernels and functions of the discrete modules (neighbour rows kept
    # sorted in place, the plan update, the one-block step), which no tape ever records: only warnings about a
    # differentiable kernel count.
    import types

    from hemosuction import kernels as K

    discrete = {obj.key for part in vars(K).values() if isinstance(part, types.ModuleType)
                for obj in vars(part).values()
                if getattr(getattr(obj, "module", None), "name", None) in (K.DISCRETE_MODULE, K.BLOCK_MODULE)}
    assert {"find_neighbors", "find_neighbor_row", "find_contacts", "step_world_in_block"} <= discrete

    def recorded_warnings(text):
        return [line for line in text.splitlines()
                if marker in line and not any(f"in kernel {name} " in line for name in discrete)]

    assert recorded_warnings(outputs["rollout"]) == [] and recorded_warnings(outputs["rollout-smooth"]) == []
    assert recorded_warnings(outputs["shared"])


def test_graph_replay_equals_eager_rollout():
    """Replaying the captured graph gives exactly the eager loss and gradient, also after the trajectory and the
    start state change (the graph re-reads both)."""
    model, solver, state = settled_box(steps=40)
    eager = Rollout(model, 6, solver=solver, use_graph=False)
    graph = Rollout(model, 6, solver=solver, use_graph=True)
    later = model.state()
    SolverPBF(model).step(state, later, model.control())
    for start, u in ((state, trajectory([3.0, 1.0, 2.0], 6)), (later, trajectory([3.6, 1.0, 2.4], 6))):
        le, ge = eager.loss_and_grad(start, u)
        lg, gg = graph.loss_and_grad(start, u)
        np.testing.assert_array_equal(le, lg)
        np.testing.assert_array_equal(ge, gg)
    assert graph._graph is not None and eager._graph is None


def test_reused_rollout_equals_a_fresh_one():
    """Every gradient is zeroed between calls (two memsets over the rollout's arenas): a rollout reused for a new
    trajectory gives exactly what a fresh one gives, where a gradient left from earlier calls would add to it."""
    model, solver, state = settled_box(steps=40)
    used = Rollout(model, 6, solver=solver)
    for _ in range(3):
        used.loss_and_grad(state, trajectory([3.0, 1.0, 2.0], 6))
    u = trajectory([3.6, 1.0, 2.4], 6)
    lu, gu = used.loss_and_grad(state, u)
    lf, gf = Rollout(model, 6, solver=solver).loss_and_grad(state, u)
    np.testing.assert_array_equal(lu, lf)
    np.testing.assert_array_equal(gu, gf)
    assert np.any(gf != 0.0)
    assert used._outside == [], "a gradient outside the arenas would need a memset of its own"


def test_step_refuses_shared_scratch_while_taping():
    """Stepping on a tape without a scratch of its own is refused with a message that says why."""
    model, solver, state = settled_box(steps=5)
    out = model.state(True)
    with wp.Tape() as tape:
        with pytest.raises(RuntimeError, match="scratch of its own"):
            solver.step(state, out, model.control(), tape=tape)


def _rows(rollout: Rollout) -> list[list[np.ndarray]]:
    """Every step's neighbour rows (active particles' entries only) after a pass."""
    out = []
    for s in rollout.scratch:
        counts, rows = s.neighbor_count.numpy(), s.neighbor_list.numpy()
        out.append([rows[i, :counts[i]].copy() for i in range(len(counts))])
    return out


@pytest.mark.parametrize("threads", [None, (9, 32)], ids=["one-thread-rows", "gpu-split"])
@pytest.mark.parametrize("emitting", [False, True], ids=["settled", "emitting"])
def test_kept_neighbor_rows_equal_fresh_ones(emitting, threads):
    """A horizon that keeps its steps' neighbour rows between passes (SimParams.neighbor_skin) gives, pass after
    pass, exactly the rows, loss and dL/dU of one that searches every step afresh, and searches again only where it
    must: a pass that repeats the last one searches nothing; a slightly changed nozzle path searches little; a
    start with one particle moved by more than half the skin, or (emitting) particles that become active during the
    horizon, make the steps search again. ``gpu-split``: the kept rows filtered by 9 threads a row and sorted by 32,
    as on a GPU, against the CPU's fresh search."""
    model, solver, state = settled_box(steps=12 if emitting else 80, params=SimParams(neighbor_skin=0.4))
    if threads is not None:
        solver._kept_grid().query_threads, solver._kept_grid().sort_threads = threads
    kept = Rollout(model, 6, solver=solver, keep_neighbors=True)
    fresh = Rollout(model, 6, solver=solver, keep_neighbors=False)
    assert all(s.neighbor_cache is not None for s in kept.scratch)
    assert (kept.scratch[0].neighbor_cache.filtered is not None) == (threads is not None)
    assert all(s.neighbor_cache is None for s in fresh.scratch) and fresh.neighbor_searches == 0
    moved = model.state()
    moved.assign(state)
    x = moved.particle_x.numpy()
    active = np.flatnonzero(moved.particle_status.numpy() == 1)
    x[active[0]] += [0.25, 0.0, 0.0]  # half the skin is 0.2 cm
    moved.particle_x.assign(x)
    base = trajectory([3.0, 1.0, 2.0], 6)
    passes = [(state, base), (state, base), (state, base + [0.01, 0.0, 0.0]), (state, base + [0.02, 0.0, 0.01]),
              (moved, base), (state, trajectory([3.6, 1.0, 2.4], 6))]
    searches = []
    for start, u in passes:
        lk, gk = kept.loss_and_grad(start, u)
        lf, gf = fresh.loss_and_grad(start, u)
        np.testing.assert_array_equal(lk, lf)
        np.testing.assert_array_equal(gk, gf)
        for a, b in zip(_rows(kept), _rows(fresh)):
            assert all(np.array_equal(p, q) for p, q in zip(a, b))
        searches.append(kept.neighbor_searches)
    per_pass = np.diff([0] + searches)
    assert per_pass[0] == 6 and per_pass[1] == 0
    assert per_pass[4] >= 1  # the moved particle
    if emitting:
        statuses = [s.particle_status.numpy() for s in kept.states]
        assert (statuses[-1] == 1).sum() > (statuses[0] == 1).sum(), "the test needs particles emitted in the horizon"
        assert per_pass[2] >= 1
    else:
        assert per_pass[2] + per_pass[3] < 2 * 6  # the MPC's small changes of the path keep some rows
    assert sum(per_pass) < 6 * len(passes)
    with pytest.raises(ValueError, match="neighbor_skin"):
        SimParams(neighbor_skin=-0.1)
    with pytest.raises(ValueError, match="neighbor_skin"):
        SimParams(neighbor_skin=2.0)


def test_kept_neighbor_rows_are_the_mpc_default_and_change_no_control_step():
    """Algorithm 2 with kept rows (neighbor_skin = 0.4) and with a fresh search every pass (0) plans the
    same nozzle path bit for bit over several control steps, with far fewer searches than steps × iterations."""
    from hemosuction.mpc import MPCController, MPCParams, ToolConstraints

    plans = {}
    for skin in (0.4, 0.0):
        model, solver, state = settled_box(steps=40, params=SimParams(neighbor_skin=skin))
        scene = box_scene(size=(5.0, 4.0), max_particles=60)
        ctl = MPCController(model, ToolConstraints.from_scene(scene), MPCParams(horizon=6, iterations=5),
                            solver=solver)
        nozzle = np.array([2.5, 1.0, 2.0])
        ctl.reset(nozzle)
        out, path = model.state(), []
        control = model.control()
        for _ in range(4):
            target, info = ctl.act(state, nozzle)
            nozzle = target[0]
            path.append(nozzle.copy())
            control.set_nozzle(nozzle)
            solver.step(state, out, control)
            state, out = out, state
        plans[skin] = (np.array(path), ctl.rollout.neighbor_searches, info.iterations)
    np.testing.assert_array_equal(plans[0.4][0], plans[0.0][0])
    assert plans[0.0][1] == 0
    assert 4 * 6 <= plans[0.4][1] < 4 * 6 * plans[0.4][2]
