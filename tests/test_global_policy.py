"""``mpc-global``: Algorithm 2 locally, a look-ahead over batched worlds to decide where to be."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hemosuction.mpc import Episode, EpisodeSettings, GlobalParams, ToolConstraints
from hemosuction.mpc.global_policy import Routes, blood_goals, flow_sweep, plan_tour, travel_step
from hemosuction.scenes.box import box_scene

SPACING = 0.7613


def _block(x0: float, z0: float = 1.3, nx: int = 3, nz: int = 4) -> np.ndarray:
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(nz)), -1).reshape(-1, 2)
    return np.column_stack([x0 + g[:, 0] * SPACING, np.full(len(g), 1.35), z0 + g[:, 1] * SPACING])


def _two_pools(bleed: bool):
    """A flat 8 × 5 cm box, the nozzle starting over a pool at x ≈ 1–2.5 and another pool at x ≈ 5.5–7, 4 cm away
    (beyond the suction's reach); with ``bleed`` False the emitter never fires."""
    scene = box_scene(size=(8.0, 5.0), emitter_position=(1.0, 1.0, 2.5), max_particles=300)
    if not bleed:
        scene.emitter = dataclasses.replace(scene.emitter, start_step=10**6)
    scene.suction.start = np.array([1.5, 1.0, 2.5])
    return scene, np.vstack([_block(1.0), _block(5.5)])


def _far_left(episode) -> int:
    state = episode.loop.state
    x, active = state.particle_x.numpy(), state.particle_status.numpy() == 1
    return int((x[active][:, 0] > 4.0).sum())


def test_blood_goals_rank_cells_by_blood_discounted_by_travel():
    near = _block(3.0, nx=2, nz=2)      # 4 particles, 3 cm from the nozzle
    far = _block(9.0, nx=3, nz=3)       # 9 particles, 9 cm away
    here = _block(0.0, nx=2, nz=2)      # under the nozzle: never a goal
    x = np.vstack([near, far, here])
    nozzle = np.array([0.3, 1.0, 1.6])
    cells, scores, far_fraction = blood_goals(x, nozzle, reach=1.5, cell=1.0, max_step=0.05, travel_cost=100.0,
                                              count=2)
    assert far_fraction == pytest.approx(13 / 17)
    assert np.all(np.abs(cells - nozzle[[0, 2]]).max(axis=1) > 1.5)  # outside the gate
    assert 8.0 < cells[0][0] < 11.0 and scores[0] > scores[1]  # 9 particles at 180 steps beat 4 at 60
    cheap = blood_goals(x, nozzle, reach=1.5, cell=1.0, max_step=0.05, travel_cost=10.0, count=1)[0]
    assert 1.8 < cheap[0][0] < 5.0  # a dearer trip prefers the nearer pool
    assert len(blood_goals(here, nozzle, 1.5, 1.0, 0.05, 100.0, 3)[0]) == 0  # nothing outside the gate


def test_travel_steps_keep_the_step_limit_and_the_tool_box():
    c = ToolConstraints(lower=np.array([0.0, 1.0, 0.0]), upper=np.array([8.0, 9.0, 5.0]), max_step=0.05)
    nozzle = np.array([[1.0, 1.0, 1.0], [7.99, 1.0, 4.99]])
    goal = np.array([[6.0, 0.0, 3.0], [20.0, 1.0, 20.0]])
    for _ in range(40):
        moved = travel_step(c, nozzle, goal)
        assert np.max(np.abs(moved - nozzle)) <= 0.05 + 1e-6
        assert np.all(moved >= c.lower - 1e-6) and np.all(moved <= c.upper + 1e-6)
        nozzle = moved
    np.testing.assert_allclose(nozzle[1], [8.0, 1.0, 5.0], atol=1e-6)


def test_it_goes_to_blood_the_mpc_cannot_feel_and_clears_it():
    """With no bleed, the paper's MPC clears the pool it starts over and parks; mpc-global goes to the far pool."""
    scene, seeded = _two_pools(bleed=False)
    settings = EpisodeSettings(warmup=30, steps=200, horizon=6, iterations=3, start_samples=0)
    runs = {}
    for policy in ("mpc", "mpc-global"):
        episode = Episode(scene, policy, settings, seeded=seeded)
        runs[policy] = (episode.run()[0][0], _far_left(episode), episode)
    assert runs["mpc"][1] >= 8  # the far pool is still there
    assert runs["mpc-global"][1] == 0
    assert runs["mpc-global"][0].metrics.residual < runs["mpc"][0].metrics.residual - 0.3
    decisions = runs["mpc-global"][2].policies[0].decisions
    assert decisions[0]["go"] and decisions[0]["left"][0] > min(decisions[0]["left"][1:])
    # the results carry them (what the run JSON and the benchmark's journal write), mpc's none
    assert runs["mpc-global"][0].decisions == [{k: v for k, v in d.items() if k != "world"} for d in decisions]
    assert runs["mpc"][0].decisions == []
    path = runs["mpc-global"][0].nozzle_path
    assert np.max(np.abs(np.diff(path, axis=0))) <= 0.05 + 1e-6


def test_a_trip_that_cannot_pay_off_before_the_episode_ends_is_not_taken():
    scene, seeded = _two_pools(bleed=False)
    settings = EpisodeSettings(warmup=30, steps=60, horizon=6, iterations=3, start_samples=0)
    episode = Episode(scene, "mpc-global", settings, seeded=seeded)
    episode.run()
    assert episode.policies[0].decisions and not any(d["go"] for d in episode.policies[0].decisions)
    assert _far_left(episode) >= 8


def test_until_it_first_looks_it_is_the_papers_mpc():
    scene, seeded = _two_pools(bleed=True)
    settings = EpisodeSettings(warmup=30, steps=20, horizon=6, iterations=3, start_samples=0)
    paths = [Episode(scene, p, settings, seeded=seeded).run()[0][0].nozzle_path for p in ("mpc", "mpc-global")]
    np.testing.assert_array_equal(paths[0], paths[1])  # hold = 25 > 20 steps: no look yet


def test_bad_global_params_are_named():
    """Each bad field is named with the values it takes, wrong types included."""
    with pytest.raises(ValueError, match=r"GlobalParams.window = 0 must be >= 1"):
        GlobalParams(window=0)
    with pytest.raises(ValueError, match=r"GlobalParams.far_fraction = 1.5 must be in \[0, 1\]"):
        GlobalParams(far_fraction=1.5)
    with pytest.raises(ValueError, match=r"GlobalParams.stall = 2 must be in \[0, 1\]"):
        GlobalParams(stall=2)
    with pytest.raises(TypeError, match=r"GlobalParams.stall = '0.5' must be a number"):
        GlobalParams(stall="0.5")
    with pytest.raises(TypeError, match=r"GlobalParams.lookahead = 2.5 must be an integer >= 1"):
        GlobalParams(lookahead=2.5)
    with pytest.raises(TypeError, match=r"GlobalParams.stay_runs_algorithm_2 = 'no' must be True or False"):
        GlobalParams(stay_runs_algorithm_2="no")
    with pytest.raises(ValueError, match=r"GlobalParams.decide = 'pictures' must be 'lookahead' or 'picture'"):
        GlobalParams(decide="pictures")
    with pytest.raises(ValueError, match=r"GlobalParams.cell = nan must be > 0"):
        GlobalParams(cell=float("nan"))


def test_bad_episode_settings_are_named():
    """EpisodeSettings refuses what the command line refuses, naming the field."""
    with pytest.raises(ValueError, match=r"EpisodeSettings.steps = -3 must be >= 1"):
        EpisodeSettings(steps=-3)
    with pytest.raises(ValueError, match=r"EpisodeSettings.lookahead = 0 must be >= 1"):
        EpisodeSettings(lookahead=0)
    with pytest.raises(TypeError, match=r"EpisodeSettings.horizon = 2.5 must be an integer"):
        EpisodeSettings(horizon=2.5)
    assert EpisodeSettings(warmup=0, start_samples=0).warmup == 0


def test_bench_policy_times_both_mpcs_from_the_same_cavity():
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "policy", "--steps", "4", "--warmup", "20",
         "--iterations", "1", "--horizon", "2", "--device", "cpu"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    mpc, glob = (json.loads(line) for line in out.stdout.splitlines())
    assert (mpc["policy"], glob["policy"]) == ("mpc", "mpc-global") and mpc["mean_over_mpc"] == 1.0
    assert glob["mean_over_mpc"] == pytest.approx(glob["step_ms_mean"] / mpc["step_ms_mean"])
    assert mpc["step_ms_median"] > 0 and glob["looks"] <= 1  # 4 steps: at most the start sweep's weighing
    bad = subprocess.run([sys.executable, "-m", "hemosuction.tools.cli", "bench", "policy", "--policies", "greedy"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--policies: unknown greedy" in bad.stderr


def test_the_picture_only_ablation_goes_by_the_picture_without_simulating():
    scene, seeded = _two_pools(bleed=False)
    settings = EpisodeSettings(warmup=30, steps=200, horizon=6, iterations=3, start_samples=0)
    episode = Episode(scene, "hemosuction.mpc.global_policy:picture_only", settings, seeded=seeded)
    result = episode.run()[0][0]
    policy = episode.policies[0]
    assert policy.name == "mpc-global, picture only" and policy.global_params.decide == "picture"
    assert policy.global_params.sweep == 0
    first = policy.decisions[0]
    assert first["go"] and first["score"] > 2.0 * max(first["gate"], 1) and "left" not in first
    assert _far_left(episode) == 0 and result.metrics.residual < 0.2


def test_a_route_visits_its_waypoints_in_order_dwells_and_passes_one_it_cannot_reach():
    c = ToolConstraints(lower=np.array([0.0, 1.0, 0.0]), upper=np.array([8.0, 9.0, 5.0]), max_step=0.05)
    wall = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 9.0], [2.0, 1.0, 1.0]])  # the second lies beyond the tool box
    routes = Routes(c, [wall, np.array([[0.5, 1.0, 1.0]])], dwell=3, stuck=4)
    nozzle = np.array([[0.5, 1.0, 1.0], [0.5, 1.0, 1.0]])
    seen = []
    for _ in range(400):
        nozzle = routes.step(nozzle)
        seen.append(routes.index[0])
        if routes.done.all():
            break
    assert routes.done.all() and seen == sorted(seen) and set(seen) == {0, 1, 2}
    np.testing.assert_allclose(nozzle[0], [2.0, 1.0, 1.0], atol=0.05 + 1e-6)  # arrived: within a step of it
    np.testing.assert_allclose(nozzle[1], [0.5, 1.0, 1.0])  # a route to where it stands is done at once


def test_a_tour_sweeps_from_the_farthest_full_cell_back_to_the_start():
    cells = np.array([[2.0, 1.0], [2.5, 1.0], [6.0, 1.0], [9.0, 1.0], [9.0, 4.0]])
    values = np.array([5.0, 9.0, 4.0, 3.0, 0.0])
    tour = plan_tour(cells, values, np.array([0.0, 1.0]), reach=1.5, count=3)
    # [2.0, 1.0] overlaps the fuller [2.5, 1.0]; the empty cell is left out; farthest first, the start last.
    np.testing.assert_allclose(tour, [[9.0, 1.0], [6.0, 1.0], [2.5, 1.0], [0.0, 1.0]])


def test_a_flow_sweep_walks_the_blood_back_from_its_far_end_to_the_bleed():
    """Blood in an L (10 cm along x from the bleed, then 6 cm along z): the sweep starts at the far end of the L (the
    farthest by the way through the blood: the straight line to it is 11.7 cm, the way 16 cm) and comes back along
    the L, never forth, cell by cell, to the bleed. A second pool 3 cm beyond a dry pass at the L's far end is
    farther still: the sweep then starts there and crosses the pass."""
    along = np.arange(0.0, 10.01, 0.25)
    up = np.arange(0.25, 6.01, 0.25)
    blood = np.vstack([np.column_stack([along, np.ones_like(along), np.zeros_like(along)]),
                       np.column_stack([np.full_like(up, 10.0), np.ones_like(up), up])])
    bleed = np.array([0.0, 1.0, 0.0])
    way = flow_sweep(blood, bleed, reach=1.5, cell=1.0)
    np.testing.assert_allclose(way[0], [10.0, 6.0], atol=1.0)  # the L's far end
    np.testing.assert_allclose(way[-1], bleed[[0, 2]])
    legs = way[:-1]
    along_l = np.where(legs[:, 1] > 0.9, 10.0 + legs[:, 1], legs[:, 0])  # the way along the L
    assert np.all(np.diff(along_l) < 0)  # back along the L, never forth
    steps = np.max(np.abs(np.diff(way, axis=0)), axis=1)
    assert np.allclose(steps[:-1], 1.0) and steps[-1] <= 2.5 and len(way) >= 14  # cell by cell, all along the L
    assert np.all(np.max(np.abs(legs - bleed[[0, 2]]), axis=1) >= 1.5)  # the bleed's own gate is its last stop
    pool = np.column_stack([np.full(8, 10.0) + np.arange(8) * 0.2, np.ones(8), np.full(8, 9.5)])
    way = flow_sweep(np.vstack([blood, pool]), bleed, reach=1.5, cell=1.0)
    assert way[0][1] > 8.5 and 5.0 < way[3][1] < 7.0  # from the pool, over the pass, down the L
    np.testing.assert_allclose(flow_sweep(blood[:0], bleed, 1.5, 1.0), [bleed[[0, 2]]])


def test_a_flow_sweep_keeps_to_the_middle_of_a_channel_of_blood():
    """Blood filling a U-shaped channel 3 cm wide (the bleed at the end of one arm): the sweep starts at the end of
    the other arm and walks back along the middle of each arm, not along the inner edge the shortest way would
    hug; ``blood_depth`` is 1 at the blood's edge and 2 in the middle."""
    from hemosuction.mpc.global_policy import blood_depth

    g = np.arange(0.1, 10.0, 0.25)
    xx, zz = np.meshgrid(g, g, indexing="ij")
    u = ((zz < 3.0) | (xx < 3.0) | (zz > 7.0)) & (xx < 10.0)  # arms along x at z 0–3 and 7–10, joined at x 0–3
    blood = np.column_stack([xx[u], np.ones(u.sum()), zz[u]])
    bleed = np.array([9.5, 1.0, 8.5])
    way = flow_sweep(blood, bleed, reach=1.5, cell=1.0)
    assert way[0][0] > 8.0 and way[0][1] < 3.0  # the far arm's end
    bottom, side, top = way[way[:, 1] < 2.9], way[(way[:, 1] > 3.1) & (way[:, 1] < 6.9)], way[way[:, 1] > 7.1]
    assert len(bottom) >= 6 and len(side) >= 3 and len(top) >= 2
    np.testing.assert_allclose(bottom[1:][bottom[1:, 0] > 3.0][:, 1], 1.5, atol=0.6)  # past its start: z 1–2
    np.testing.assert_allclose(side[:, 0], 1.5, atol=0.6)  # the side arm's middle, x 1–2
    wet = np.zeros((5, 5), bool)
    wet[1:4, 1:4] = True
    np.testing.assert_array_equal(blood_depth(wet)[1:4, 1:4], [[1, 1, 1], [1, 2, 1], [1, 1, 1]])


def test_at_the_start_a_sweep_from_the_far_pool_back_is_weighed_against_algorithm_3s_start():
    """No bleed, two pools: starting at the far pool and sweeping back clears both; the look-ahead says so."""
    scene, seeded = _two_pools(bleed=False)
    settings = EpisodeSettings(warmup=30, steps=200, horizon=6, iterations=3, start_samples=0)
    episode = Episode(scene, "mpc-global", settings, seeded=seeded)
    result = episode.run()[0][0]
    first = episode.policies[0].decisions[0]
    assert first["step"] == 0 and first["kinds"] == ["sweep start", "flow sweep start"]
    assert first["choice"] is not None and min(first["left"][1:]) < first["left"][0]
    assert first["left"][1 + first["kinds"].index(first["choice"])] == min(first["left"][1:])  # the better sweep
    assert result.start[0] > 4.0  # it started over the far pool, not over the scene's start at x = 1.5
    tour, flow = (np.asarray(o) for o in first["options"])
    np.testing.assert_allclose(tour[-1], scene.suction.start, atol=1e-6)  # the tour sweeps back to the start,
    np.testing.assert_allclose(flow[-1][[0, 2]], scene.emitter.position[[0, 2]], atol=1e-6)  # the flow to the bleed
    assert flow[0][0] > 4.0
    assert _far_left(episode) == 0 and result.metrics.residual < 0.1
    no_flow = Episode(scene, "hemosuction.mpc.global_policy:no_flow_sweep", settings, seeded=seeded)
    no_flow.run()
    first = no_flow.policies[0].decisions[0]
    assert first["kinds"] == ["sweep start"] and first["choice"] == "sweep start"
    short = Episode(scene, "hemosuction.mpc.global_policy:no_sweep", settings, seeded=seeded)
    short.run()
    assert all(d["step"] > 0 for d in short.policies[0].decisions)


def test_at_the_start_staying_is_algorithm_2_for_algorithm_3s_look_ahead_then_holding():
    """With Algorithm 3's start, "stay" in the start's look-ahead is what staying does: Algorithm 2 from that start
    for Algorithm 3's look-ahead (the winner's own run), then the nozzle held where it got to, to the horizon;
    checked against that run done here step by step. Holding from the start alone is kept as ``held``."""
    from hemosuction.mpc import MPCController
    from hemosuction.mpc.loop import ClosedLoop

    scene, seeded = _two_pools(bleed=True)
    settings = EpisodeSettings(warmup=30, steps=40, horizon=4, iterations=2, start_samples=2, lookahead=8)
    episode = Episode(scene, "mpc-global", settings, seeded=seeded)
    episode.warm_up()
    policy = episode.policies[0]
    episode.loop.state.assign(episode.start_state)
    policy.reset(scene, episode.loop.state)
    first = policy.decisions[0]
    assert first["step"] == 0 and first["lookahead"] == 40
    start = policy.start_results[0].best

    def left_after(mpc_steps: int) -> int:
        loop = ClosedLoop(episode.model)
        loop.state.assign(episode.start_state)
        controller = MPCController(episode.model, episode.constraints, episode.mpc, solver=loop.solver)
        controller.reset(start[None])
        run = loop.run(mpc_steps, nozzle=start, act=lambda now, at, k: controller.act(now, at), count=False)
        loop.run(40 - mpc_steps, nozzle=run.nozzle[-1], count=False)
        return int(loop.counts_below()[0])

    assert first["left"][0] == left_after(8)
    assert first["held"] == left_after(0)
    assert left_after(8) != left_after(0)  # the two differ here, so the check above tells them apart
    held = Episode(scene, "hemosuction.mpc.global_policy:hold_to_stay", settings, seeded=seeded)
    held.warm_up()
    held.loop.state.assign(held.start_state)
    held.policies[0].reset(scene, held.loop.state)
    assert held.policies[0].decisions[0]["left"][0] == left_after(0)  # the ablation: staying is holding


@pytest.mark.parametrize("stall", [0.2, 1.0])
def test_it_looks_around_only_once_algorithm_2_has_stalled(stall):
    """Looks fall due every ``window`` steps after ``hold``; with ``stall`` < 1 a due look happens only where the
    blood below y_goal fell by less than ``stall`` of itself since the last due check (the start at first): while
    Algorithm 2 is still clearing the pool it starts over, it is not taken away from it. ``stall`` = 1 looks at every
    due check."""
    from hemosuction.mpc import MPCGlobalPolicy

    scene, seeded = _two_pools(bleed=False)
    settings = EpisodeSettings(warmup=30, steps=60, horizon=6, iterations=3, start_samples=0)
    episode = Episode(scene, None, settings, seeded=seeded)
    g = GlobalParams(hold=4, window=4, sweep=0, stall=stall)
    policy = MPCGlobalPolicy(episode.model, episode.constraints, episode.mpc, solver=episode.solver, start_samples=0,
                             global_params=g, episode_steps=settings.steps)
    result = episode.run_policy(policy)[0]
    left = np.asarray(result.remaining)
    looked = [d["step"] for d in policy.decisions]
    assert looked
    if stall == 1.0:
        assert looked[0] == g.hold - 1  # the first check, at once
        return
    first, previous = looked[0], 0
    for due in range(g.hold - 1, first + 1, g.window):  # the due checks up to the first look (act k sees k steps)
        fell = 1.0 - left[due] / left[previous]
        assert (fell < stall) == (due == first), (due, fell)
        previous = due
    assert first > g.hold - 1  # it was still clearing the near pool at the first check


def test_an_episode_takes_a_scene_by_name_or_path(tmp_path):
    """Episode("case1", …) resolves the name as scenes.resolve does; a bad one is the loader's clear error."""
    from hemosuction.scenes import SceneError, resolve

    episode = Episode("case1", None, EpisodeSettings(warmup=0, steps=1, start_samples=0))
    assert episode.scene.solid_hash == resolve("case1").solid_hash
    with pytest.raises(SceneError, match="no such file"):
        Episode(tmp_path / "nope.usda", None, EpisodeSettings(steps=1))
