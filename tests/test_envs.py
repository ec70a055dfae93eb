"""The Gymnasium environments: the API contract, vector worlds equal single envs, seeds, bad input, the project's
policies as agents equal to ``mpc.Episode``, the blood map against a reference, rendering and recording."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

import gymnasium as gym

from gymnasium.utils.env_checker import check_env  # noqa: E402

import hemosuction.envs as envs  # noqa: E402
from hemosuction.envs.worlds import SuctionWorlds  # noqa: E402
from hemosuction.mpc import Episode, EpisodeSettings, PolicyError  # noqa: E402
from hemosuction.pbf import BloodMap, SimParams  # noqa: E402
from hemosuction.scenes import load_builtin  # noqa: E402

SHORT = {"warmup": 40, "max_steps": 12}
RANDOM = envs.Randomization(bleed_rate=(0.5, 1.5), bleed_speed=(0.8, 1.2), bleed_offset=0.3, bleed_turn=20.0)


def _actions(seed: int, n: int, worlds: int | None = None) -> np.ndarray:
    shape = (n, 3) if worlds is None else (n, worlds, 3)
    return np.random.default_rng(seed).uniform(-0.06, 0.06, shape).astype(np.float32)  # some beyond the limit


def _episode(env, seed: int, actions) -> tuple[list, list]:
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for a in actions:
        obs, r, *_ = env.step(a)
        observations.append(obs)
        rewards.append(r)
    return observations, rewards


@pytest.mark.parametrize("observation", ["image", "particles"])
def test_gymnasium_env_checker_passes(observation):
    env = envs.SuctionEnv("case1", observation=observation, warmup=20, max_steps=8, render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    env.close()


def test_make_and_make_vec_give_the_suction_envs():
    env = gym.make(envs.ENV_ID, **SHORT)
    assert isinstance(env.unwrapped, envs.SuctionEnv)
    vec = gym.make_vec(envs.ENV_ID, num_envs=3, **SHORT)
    assert isinstance(vec, envs.SuctionVectorEnv) and vec.num_envs == 3
    assert vec.worlds.model.num_worlds == 3  # one model, three worlds: no Python loop over environments
    obs, _ = vec.reset(seed=0)
    assert obs["image"].shape == (3, 32, 32, 2) and vec.observation_space.contains(obs)
    assert vec.action_space.shape == (3, 3)


def test_vector_worlds_equal_single_envs_step_for_step():
    """World i of a vector env reset with seed s is SuctionEnv reset with seed s + i, bleeds drawn at random."""
    b, n = 3, 10
    actions = _actions(1, n, b)
    vec = envs.SuctionVectorEnv(b, "case1", randomization=RANDOM, **SHORT)
    v_obs, v_rew = _episode(vec, 5, actions)
    for i in range(b):
        single = envs.SuctionEnv("case1", randomization=RANDOM, **SHORT)
        s_obs, s_rew = _episode(single, 5 + i, actions[:, i])
        for k, (vo, so) in enumerate(zip(v_obs, s_obs)):
            for key in so:
                np.testing.assert_array_equal(vo[key][i], so[key], err_msg=f"world {i}, step {k}, {key}")
        np.testing.assert_array_equal(np.asarray(v_rew)[:, i], s_rew)
    assert not np.array_equal(v_obs[-1]["image"][0], v_obs[-1]["image"][1])  # the draws differ between worlds


def test_a_seed_reproduces_an_episode_and_another_seed_draws_another():
    env = envs.SuctionEnv("case1", randomization=RANDOM, **SHORT)
    actions = _actions(2, 6)
    first, r1 = _episode(env, 11, actions)
    again, r2 = _episode(env, 11, actions)
    other, _ = _episode(env, 12, actions)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a["image"], b["image"])
    assert r1 == r2
    assert not np.array_equal(first[-1]["image"], other[-1]["image"])


def test_randomization_draws_within_its_ranges_and_rebuilds_the_model_for_the_fluid():
    r = envs.Randomization(bleed_rate=(0.5, 0.6), fluid={"xsph_viscosity": (0.01, 0.02), "iterations": (2, 4)})
    env = envs.SuctionEnv("case1", randomization=r, **SHORT)
    _, info = env.reset(seed=0)
    drawn = info["randomization"]
    assert 0.5 <= drawn["bleed_rate_factor"] <= 0.6
    assert env.worlds.model.emitters[0].rate == pytest.approx(drawn["bleed_rate_factor"])
    params = env.worlds.model.params
    assert params.xsph_viscosity == drawn["fluid"]["xsph_viscosity"] and 0.01 <= params.xsph_viscosity <= 0.02
    assert params.iterations in (2, 3, 4) and isinstance(params.iterations, int)


def test_randomization_draws_the_cavity_from_a_list():
    r = envs.Randomization(scenes=["case1", "case2"])
    env = envs.SuctionEnv(randomization=r, **SHORT)
    names = {env.reset(seed=s)[1]["scene"] for s in range(8)}
    assert names == {"case1", "case2"}


def test_one_world_reset_alone_continues_as_if_alone():
    """A world refilled while the others run (a vector env's autoreset) steps like a fresh single world, and the
    others are not disturbed."""
    scene = load_builtin("case1")
    a = _actions(3, 8, 2)
    pair = SuctionWorlds(scene, 2, warmup=30, max_steps=50)
    pair.reset([0, 1], [scene.emitter] * 2)
    for k in range(4):
        pair.step(a[k])
    pair.reset([1], [scene.emitter])  # world 1 anew at the model's step 34
    alone = SuctionWorlds(scene, 1, warmup=30, max_steps=50)
    alone.reset([0], [scene.emitter])
    undisturbed = SuctionWorlds(scene, 2, warmup=30, max_steps=50)
    undisturbed.reset([0, 1], [scene.emitter] * 2)
    for k in range(4):
        undisturbed.step(a[k])
    for k in range(4, 8):
        out = pair.step(a[k])
        ref = alone.step(a[k][1:])
        ref0 = undisturbed.step(a[k])
        for key in ("blood_particles", "removed_particles", "reward"):
            assert out[key][1] == ref[key][0], key
            assert out[key][0] == ref0[key][0], key
        np.testing.assert_array_equal(pair.observe()["image"][1], alone.observe()["image"][0])
        np.testing.assert_array_equal(pair.observe()["image"][0], undisturbed.observe()["image"][0])
    assert pair.steps.tolist() == [8, 4]


def test_vector_env_autoresets_on_the_next_step():
    vec = envs.SuctionVectorEnv(2, "case1", warmup=20, max_steps=3)
    first, first_info = vec.reset(seed=0)
    for _ in range(2):
        vec.step(np.zeros((2, 3)))
    _, _, terminated, truncated, info = vec.step(np.zeros((2, 3)))
    assert truncated.all() and not terminated.any()
    assert info["_metrics"].all() and np.all(info["metrics"]["residual"] > 0)
    obs, reward, terminated, truncated, info = vec.step(np.full((2, 3), 0.05))  # ignored: the worlds reset
    assert not truncated.any() and not terminated.any() and np.all(reward == 0)
    np.testing.assert_array_equal(obs["image"], first["image"])
    np.testing.assert_array_equal(obs["nozzle"], first["nozzle"])
    assert info["_scene"].all() and np.all(info["blood_particles"] == first_info["blood_particles"])
    assert vec.worlds.steps.tolist() == [0, 0]


def test_actions_are_clipped_to_the_step_limit_and_the_tool_box():
    env = envs.SuctionEnv("case1", **SHORT)
    obs, _ = env.reset(seed=0)
    before = obs["nozzle"].copy()
    obs, *_ = env.step(np.array([1.0, 1.0, -0.02]))
    np.testing.assert_allclose(obs["nozzle"] - before, [0.05, 0.05, -0.02], atol=1e-6)
    lower = env.worlds.constraints.lower
    env.reset(seed=0, options={"nozzle": lower - 5.0})
    obs, *_ = env.step(np.array([-0.05, -0.05, -0.05]))
    assert np.all(obs["nozzle"] >= lower.astype(np.float32) - 1e-6)


@pytest.mark.parametrize("action, message", [
    (np.array([np.nan, 0.0, 0.0]), r"action\[0\] = nan: the displacement must be finite"),
    (np.array([0.0, np.inf, 0.0]), r"action\[1\] = inf"),
    (np.zeros(2), r"shape \(3,\), got shape \(2,\)"),
    (np.zeros((2, 3)), r"shape \(3,\), got shape \(2, 3\)"),
    ("left", r"expected numbers"),
    (np.zeros((1, 3)), r"shape \(3,\), got shape \(1, 3\)"),  # one world's env takes one displacement
    (np.array([0.01j, 0.0, 0.0]), r"expected numbers.*got array\(\[0\.\+0\.01j"),  # not its real part silently
])
def test_bad_actions_are_refused_with_the_reason(action, message):
    env = envs.SuctionEnv("case1", **SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_vector_bad_actions_name_the_world():
    vec = envs.SuctionVectorEnv(2, "case1", **SHORT)
    vec.reset(seed=0)
    a = np.zeros((2, 3))
    a[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"actions\[1, 2\] = nan"):
        vec.step(a)
    with pytest.raises(ValueError, match=r"shape \(2, 3\), got shape \(3,\)"):
        vec.step(np.zeros(3))


def test_stepping_outside_an_episode_is_refused():
    env = envs.SuctionEnv("case1", warmup=10, max_steps=1)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(3))
    env.reset(seed=0)
    env.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="place_nozzle: point: world 0 has already taken 1 control steps"):
        env.place_nozzle([5.0, 1.0, 1.0])
    env.close()
    with pytest.raises(RuntimeError, match="SuctionEnv.step: the env is closed"):
        env.step(np.zeros(3))
    with pytest.raises(RuntimeError, match="SuctionEnv.reset: the env is closed"):
        env.reset(seed=0)


@pytest.mark.parametrize("nozzle, message", [
    ([np.nan, 1.0, 4.0], r"SuctionEnv.reset: options\['nozzle'\] = \[nan, 1.0, 4.0\]: the point must be finite"),
    ([1.0, 4.0], r"SuctionEnv.reset: options\['nozzle'\]: expected a point \[cm\] of shape \(3,\), got shape \(2,\)"),
    ("middle", r"options\['nozzle'\]: expected a point \[cm\] of shape \(3,\), got 'middle'"),
])
def test_a_bad_start_point_is_refused_before_the_warm_up(nozzle, message, monkeypatch):
    env = envs.SuctionEnv("case1", **SHORT)
    monkeypatch.setattr(env, "_reset_worlds", lambda *a: pytest.fail("the warm-up ran before the option's check"))
    with pytest.raises(ValueError, match=message):
        env.reset(seed=0, options={"nozzle": nozzle})


@pytest.mark.parametrize("kwargs, message", [
    ({"observation": "pixels"}, r"observation='pixels': choose one of image, particles"),
    ({"image_shape": (2, 32)}, r"image_shape: expected an integer >= 4, got 2"),
    ({"image_shape": 32}, r"image_shape: expected \(rows, columns\)"),
    ({"max_steps": 0}, r"max_steps: expected an integer >= 1"),
    ({"max_step": -0.1}, r"max_step: expected a finite number > 0"),
    ({"path_penalty": -1}, r"path_penalty: expected a finite number >= 0 \[ml of reward per cm of path\]"),
    ({"device": "gpu"}, r"device='gpu': not a Warp device here .*; devices: cpu"),
    ({"max_step": 10}, r"max_step: 10 cm a step is over 1 cm .*the episode's length in control steps is max_steps"),
    ({"render_mode": "human"}, r"render_mode='human': choose one of rgb_array"),
    ({"scene": "no/such/cavity.usda"}, r"no/such/cavity.usda.*no such file"),
    ({"randomization": {"bleed_rate": (1, 2)}}, r"randomization: expected an envs.Randomization"),
    ({"scenes": ["case1"]}, r"unexpected keyword argument 'scenes'"),  # it belongs to Randomization (README)
])
def test_bad_settings_are_refused_naming_the_parameter(kwargs, message):
    with pytest.raises(Exception, match=message):
        envs.SuctionEnv(**{"warmup": 5, **kwargs})


@pytest.mark.parametrize("kwargs, message", [
    ({"fluid": {"viscosity": (0, 1)}}, r"'viscosity' is not a numeric SimParams field"),
    ({"fluid": {"xsph_viscosity": (0, 2)}}, r"fluid\['xsph_viscosity'\]: the range \(0.0, 2.0\) reaches a setting "
                                            r"SimParams refuses \(SimParams.xsph_viscosity = 2.0 is out of range"),
    ({"bleed_rate": (2.0, 1.0)}, r"bleed_rate: expected finite low <= high"),
    ({"bleed_offset": -1}, r"bleed_offset: expected a finite value >= 0"),
    ({"scenes": []}, r"scenes: the list is empty"),
])
def test_bad_randomization_is_refused_naming_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        envs.Randomization(**kwargs)


def test_a_bleed_that_cannot_be_placed_is_refused_with_the_last_reason():
    env = envs.SuctionEnv("case1", randomization=envs.Randomization(bleed_offset=200.0), **SHORT)
    with pytest.raises(ValueError, match="no valid bleed point found.*outside the domain box"):
        env.reset(seed=0)


@pytest.mark.parametrize("walls", [None, "sdf", "mesh"])
def test_a_drawn_bleed_whose_new_blood_would_start_past_a_wall_is_drawn_again(walls):
    """A bleed 0.2 cm before a 0.6 cm wall's face, jetting along it at 150 cm/s, two particles a step (every other
    row starts 0.75 cm down the jet): turned by more than about 42° toward the wall, its new blood would start past
    the wall's middle, which a stage's load refuses (``scenes.build.jet_problem``). Such a draw is drawn again; a
    first draw that passes is kept as drawn. The walls measured exactly (None, a stage's load) or as a model meets
    them (``Model.wall_distance``, what an env passes), on the grid or the mesh."""
    from dataclasses import replace
    from hemosuction.scenes.build import jet_problem
    from tests._helpers import thin_wall_model, thin_wall_scene

    scene = thin_wall_scene()
    scene.emitter = replace(scene.emitter, position=np.array([1.2, 1.5, 3.0]), direction=np.array([0.0, 0.0, 1.0]),
                            speed=150.0, rate=2.0, width=0.01)
    distance = None if walls is None else thin_wall_model(walls).wall_distance
    assert jet_problem(scene, scene.emitter, distance=distance) is None
    r = envs.Randomization(bleed_turn=90.0)
    redrawn = 0
    for seed in range(24):
        emitter, drawn = r.draw_bleed(np.random.default_rng(seed), scene, distance=distance)
        assert jet_problem(scene, emitter, distance=distance) is None, seed
        first = math.radians(np.random.default_rng(seed).uniform(-90.0, 90.0))  # the seed's first draw of the turn
        if math.isclose(math.radians(drawn["bleed_turn_degrees"]), first):
            assert drawn["bleed_draws_refused"] == 0
            continue
        assert drawn["bleed_draws_refused"] >= 1
        redrawn += 1
        turned = replace(scene.emitter, direction=np.array([math.sin(first), 0.0, math.cos(first)]))
        assert "past the middle of a wall" in jet_problem(scene, turned, distance=distance), seed
    assert 3 <= redrawn <= 12  # about a quarter of the turns go more than 42° toward the wall
    into = replace(scene, emitter=replace(scene.emitter, direction=np.array([1.0, 0.0, 0.0])))
    with pytest.raises(ValueError, match=r"no bleed drawn in 100 tries in scene .*: narrow these ranges, .* the last draw's problem: new blood from"):
        envs.Randomization(bleed_turn=1.0).draw_bleed(np.random.default_rng(0), into, distance=distance)


def test_a_randomised_bleed_keeps_its_blood_out_of_case1s_walls():
    """case1's bleed sits in a corner where the walls are 0.6 cm thick and its row (1 cm across) already starts 0.27
    cm inside one. Moved by up to 0.3 cm and turned, two draws in three put a row's end past that wall's middle, and
    the walls pushed such blood out of the cavity (8 of 28 particles 0.25 cm or deeper in the walls after 100 steps
    with seed 0, before such draws were drawn again). Now none."""
    r = envs.Randomization(bleed_rate=(0.5, 1.5), bleed_speed=(0.8, 1.2), bleed_offset=0.3, bleed_turn=20.0)
    env = envs.SuctionEnv("case1", randomization=r, warmup=40, max_steps=200)
    env.reset(seed=0)
    for _ in range(100):
        env.step(np.zeros(3, np.float32))
    w = env.worlds
    x, status = w.loop.state.particle_x.numpy(), w.loop.state.particle_status.numpy()
    assert (status == 1).sum() > 20
    assert w.model.wall_distance(x[status == 1]).min() > -0.25


def test_rewards_are_the_removed_volume_less_the_path_penalty():
    env = envs.SuctionEnv("case1", path_penalty=2.0, **SHORT)
    obs, _ = env.reset(seed=0)
    volume = env.worlds.particle_volume
    total, removed, path = 0.0, 0, 0.0
    for a in _actions(4, 10):
        obs, r, _, _, info = env.step(a)
        total += r
    removed, path = info["removed_particles"], info["path_length"]
    assert removed > 0 and path > 0
    assert total == pytest.approx(removed * volume - 2.0 * path, rel=1e-9)
    assert info["remaining"] == pytest.approx(info["blood_particles"] / env.worlds.blood[0, 0])


@pytest.mark.parametrize("policy", ["mpc", "fixed-middle", "end-to-emit", "_plugin_policy:TowardsBlood"])
def test_the_projects_policies_through_the_env_equal_the_episode(policy):
    """PolicyAgent through SuctionEnv gives mpc.Episode's remaining-blood curve and nozzle path (a plug-in's too),
    the nozzle the simulation is given equal to the bit."""
    scene = load_builtin("case1")
    settings = EpisodeSettings(warmup=40, steps=6, horizon=3, iterations=2, start_samples=2, lookahead=2)
    ref = Episode(scene, policy, settings).run()[0][0]
    env = envs.SuctionEnv(scene, warmup=40, max_steps=6)
    agent = envs.PolicyAgent(policy, env, horizon=3, iterations=2, start_samples=2, lookahead=2)
    obs, _ = env.reset(seed=0)
    obs = agent.begin(obs)
    path = [obs["nozzle"]]
    while True:
        obs, _, terminated, truncated, info = env.step(agent.act(obs))
        path.append(obs["nozzle"])
        if terminated or truncated:
            break
    np.testing.assert_allclose(np.asarray(path), ref.nozzle_path, atol=1e-6)
    # What the simulation is given (float32) is the same to the bit: a path one float32 step behind the episode's,
    # a step at a time, made end-to-emit's curve part from step 51 of the paper's 300.
    np.testing.assert_array_equal(np.asarray(path, np.float32), ref.nozzle_path.astype(np.float32))
    assert info["metrics"]["residual"] == pytest.approx(ref.metrics.residual)
    np.testing.assert_array_equal(env.worlds.blood[0, : len(ref.remaining)] / env.worlds.blood[0, 0], ref.remaining)


def test_an_agents_action_changed_on_its_way_is_stepped_as_an_action():
    """The agent tells the env the target behind its action (``Worlds.intend``); an action changed on its way (by a
    wrapper, by the user) is not that target's: it moves the nozzle by itself, and an unchanged one goes to it."""
    env = envs.SuctionEnv("case1", warmup=20, max_steps=4)
    agent = envs.PolicyAgent("end-to-emit", env)
    obs, _ = env.reset(seed=0)
    agent.begin(obs)
    here = env.worlds.nozzle[0].copy()
    action = agent.act()
    env.step(action / 2)
    np.testing.assert_allclose(env.worlds.nozzle[0], here + action / 2, atol=1e-6)
    target = agent.policy.act(env.worlds.loop.state, env.worlds.nozzle.copy(), 1)[0]
    env.step(agent.act())
    np.testing.assert_array_equal(env.worlds.nozzle[0], np.broadcast_to(target, (1, 3))[0])


def test_mpc_agent_acts_for_every_world_of_a_vector_env():
    vec = envs.SuctionVectorEnv(2, "case1", warmup=40, max_steps=3)
    agent = envs.PolicyAgent("mpc", vec, horizon=3, iterations=2, start_samples=0)
    obs, _ = vec.reset(seed=0)
    obs = agent.begin(obs)
    action = agent.act(obs)
    assert action.shape == (2, 3) and np.all(np.abs(action) <= 0.05 + 1e-6)


def _reference_depth(x, active, origin, pixel, radius, volume, shape):
    """The splat written out in numpy, per particle: weights normalised over the unbounded grid."""
    rows, cols = shape
    depth = np.zeros(shape)
    for p in x[active]:
        fu, fv = (p[0] - origin[0]) / pixel - 0.5, (p[2] - origin[1]) / pixel - 0.5
        r = radius / pixel
        us = np.arange(int(np.floor(fu - r)) - 1, int(np.floor(fu + r)) + 3)
        vs = np.arange(int(np.floor(fv - r)) - 1, int(np.floor(fv + r)) + 3)
        uu, vv = np.meshgrid(us, vs)
        w = np.clip(r * r - (uu - fu) ** 2 - (vv - fv) ** 2, 0, None) ** 3
        w = w / w.sum() * volume / pixel**2
        inside = (uu >= 0) & (uu < cols) & (vv >= 0) & (vv < rows)
        np.add.at(depth, (vv[inside], uu[inside]), w[inside])
    return depth


def test_blood_map_matches_a_reference_and_keeps_the_volume():
    scene = load_builtin("case1")
    episode = Episode(scene, None, EpisodeSettings(warmup=80))
    state = episode.warm_up()
    m = BloodMap(episode.model, (24, 30))
    depth = m.depth(state)[0]
    x = state.particle_x.numpy().astype(float)
    active = state.particle_status.numpy() == 1
    ref = _reference_depth(x, active, m.origin, m.pixel_size, m.radius, m.particle_volume, m.shape)
    np.testing.assert_allclose(depth, ref, atol=1e-5)
    assert depth.sum() * m.pixel_area == pytest.approx(active.sum() * m.particle_volume, rel=1e-5)
    # The tissue under each pixel: the cavity's floor (y = 1) inside the walls, the rim (y = 3) on them.
    centres = m.pixel_centres()
    inside = (centres[..., 0] > 1.2) & (centres[..., 0] < 8.8) & (centres[..., 1] > 1.2) & (centres[..., 1] < 7.0)
    off_block = (centres[..., 0] > 6.9) | (centres[..., 1] < 2.5) | (centres[..., 1] > 5.7)
    np.testing.assert_allclose(m.heights[inside & off_block], 1.0, atol=1e-5)
    rim = (centres[..., 0] > 0.05) & (centres[..., 0] < 0.45) & (centres[..., 1] > 0.5) & (centres[..., 1] < 7.7)
    np.testing.assert_allclose(m.heights[rim], 3.0, atol=1e-5)


def test_render_shows_the_blood_red_and_the_nozzle_dark():
    env = envs.SuctionEnv("case1", render_mode="rgb_array", **SHORT)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    m = env._render_map
    depth = m.depth(env.worlds.loop.state)[0]
    blood, dry = depth > 0.3, (depth == 0) & (m.heights > 0.5)
    assert blood.any() and dry.any()
    red = frame[..., 0].astype(float) / (frame[..., 1].astype(float) + 1.0)
    assert np.median(red[blood]) > 2.0 * np.median(red[dry])
    v, u = m.pixel_of(env.worlds.nozzle[0])
    assert frame[v, u].max() < 40


def test_record_writes_the_rrd_at_close_and_refuses_a_bad_path(tmp_path):
    path = tmp_path / "sub" / "env.rrd"
    env = envs.SuctionEnv("case1", record=path, **SHORT)
    env.reset(seed=0)
    for a in _actions(5, 4):
        env.step(a)
    assert not path.exists()
    env.close()
    assert path.stat().st_size > 0
    assert [p.name for p in path.parent.iterdir()] == ["env.rrd"]  # no temporary left
    (tmp_path / "folder.rrd").mkdir()
    with pytest.raises(ValueError, match="record .*folder.rrd: is a folder"):
        envs.SuctionEnv("case1", record=tmp_path / "folder.rrd", **SHORT)
    with pytest.raises(ValueError, match="record .*env.txt: a rerun recording is named .rrd"):
        envs.SuctionEnv("case1", record=tmp_path / "env.txt", **SHORT)


def test_bench_env_prints_the_env_beside_the_solver():
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "env", "--worlds", "1", "2", "--steps", "3",
         "--warmup", "20", "--device", "cpu"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    records = [json.loads(line) for line in out.stdout.splitlines()]
    single, one, two = records
    assert single["kind"] == "single" and single["device"] == "cpu" and single["image_shape"] == [32, 32]
    for key in ("env_step_ms", "solver_step_graph_ms", "solver_step_eager_ms"):
        assert single[key] > 0
    assert single["overhead_over_graph"] == pytest.approx(single["env_step_ms"] / single["solver_step_graph_ms"] - 1)
    assert (one["worlds"], two["worlds"]) == (1, 2) and two["particle_slots"] == 2 * one["particle_slots"]
    assert one["over_1_worlds"] == 1.0 and two["over_1_worlds"] == pytest.approx(two["step_ms"] / one["step_ms"])


def test_the_example_scores_agents_through_the_api(capsys):
    from hemosuction.envs.examples.score_agents import main

    assert main(["--scenes", "case1", "--agents", "random", "fixed-middle", "_plugin_policy:TowardsBlood", "--warmup",
                 "30", "--steps", "5"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| case1")]
    assert [r.split("|")[2].strip() for r in rows] == ["random", "fixed-middle", "_plugin_policy:TowardsBlood"]
    assert all(float(r.split("|")[3]) > 0.0 and float(r.split("|")[6]) >= 0.0 for r in rows)  # residual, return
    with pytest.raises(SystemExit):  # a plug-in that does not import: refused before any episode
        main(["--scenes", "case1", "--agents", "no_such_module:X"])
    assert "argument --agents" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a misspelt name gets the nearest
        main(["--scenes", "case1", "--agents", "Random", "fixed-midle"])
    assert ("argument --agents: unknown Random (did you mean random?), fixed-midle (did you mean fixed-middle?)"
            in capsys.readouterr().err)
    # A baseline whose landmark the scene lacks: its row says why, and the others are scored (it was a traceback).
    assert main(["--scenes", "cavity", "--agents", "fixed-middle", "random", "--warmup", "30", "--steps", "5"]) == 0
    out = capsys.readouterr().out
    assert "| cavity | fixed-middle | n/a: scene 'cavity' has no flowMiddle landmark" in out
    assert any(line.startswith("| cavity | random | ") for line in out.splitlines())
    # One that breaks the contract mid-episode: its message, exit 2 (it was a PolicyError's traceback).
    assert main(["--scenes", "case1", "--agents", "_plugin_policy:NaNTarget", "--warmup", "30", "--steps", "5"]) == 2
    err = capsys.readouterr().err
    assert "score_agents: policy '_plugin_policy:NaNTarget': act's target at control step 0 is not finite" in err
    assert "Traceback" not in err


@pytest.mark.skipif(wp.is_cuda_available(), reason="a machine with a GPU has CUDA devices to name")
def test_a_cuda_device_without_cuda_says_why():
    with pytest.raises(ValueError, match=r"device='cuda:0': not a Warp device here \(Warp finds no CUDA device: no "
                                         r"NVIDIA driver, or no GPU\); devices: cpu"):
        envs.SuctionEnv("case1", device="cuda:0")  # it said only "Invalid device identifier", unlike the commands


def test_sim_must_be_simparams():
    with pytest.raises(ValueError, match=r"sim: expected a pbf.SimParams \(e.g. SimParams\(wall_pushes=4\)\), got dict"):
        envs.SuctionEnv("case1", sim={"wall_pushes": 4})  # an AttributeError deep in the build


def test_the_example_starts_warp_quietly_and_refuses_a_device_it_lacks():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "hemosuction.envs.examples.score_agents", "--device", "cuda:7"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and out.stdout == ""  # no Warp banner, no table header before the refusal
    assert "score_agents: error: --device 'cuda:7' is not available here" in out.stderr
    assert "Traceback" not in out.stderr


def test_randomization_draws_a_procedural_cavity_per_reset():
    r = envs.Randomization(cavity_kinds=["channel", "pools"])
    env = envs.SuctionEnv(randomization=r, warmup=30, max_steps=3)
    infos = [env.reset(seed=s)[1] for s in (0, 1, 0)]
    cavities = [i["randomization"]["cavity"] for i in infos]
    assert cavities[0] == cavities[2] and cavities[0] != cavities[1]
    assert {c["kind"] for c in cavities} <= {"channel", "pools"}
    assert infos[0]["solid_hash"] == infos[2]["solid_hash"] != infos[1]["solid_hash"]
    obs, *_ = env.step(np.zeros(3))
    assert env.observation_space.contains(obs) and infos[2]["blood_particles"] > 0
    # A new cavity every episode on the CPU: "auto" meets its walls with the mesh (a grid would serve one episode);
    # a fixed cavity gets the grid, and an explicit walls="sdf" is kept.
    assert env.worlds.model.wall_model == "mesh"
    assert envs.SuctionEnv(warmup=30).worlds.model.wall_model == "sdf"
    kept = envs.SuctionEnv(randomization=r, warmup=30, sim=SimParams(walls="sdf", wall_cell=0.1))
    assert kept.worlds.model.wall_model == "sdf"
    with pytest.raises(ValueError, match="observation='particles'.*use observation='image'"):
        envs.SuctionEnv(randomization=r, observation="particles")


def test_vector_metrics_carry_a_tau_not_reached_as_nan():
    """Worlds ending together, some having reached τ50 and some not (a new user's crash)."""
    vec = gym.make_vec(envs.ENV_ID, num_envs=8, max_steps=67)
    vec.reset(seed=0)
    vec.action_space.seed(0)
    for _ in range(67):
        *_, info = vec.step(vec.action_space.sample())
    tau50 = info["metrics"]["tau50"]
    assert info["_metrics"].all() and np.isnan(tau50).any() and np.isfinite(tau50).any()


def test_an_episode_ends_only_when_the_cavity_is_clear_and_the_bleed_spent():
    env = envs.SuctionEnv("case1", warmup=0, max_steps=4)
    env.reset(seed=0)
    for _ in range(4):
        _, _, terminated, truncated, info = env.step(np.zeros(3))
        assert not terminated
    assert truncated and info["blood_particles"] >= 0


def test_more_mistakes_of_a_new_user_are_named():
    with pytest.raises(ValueError, match="Randomization.scenes: expected a list"):
        envs.Randomization(scenes="case1")
    with pytest.raises(ValueError, match="scene='case2' and a randomization that draws the cavity"):
        envs.SuctionEnv("case2", randomization=envs.Randomization(scenes=["case1"]))
    env = envs.SuctionEnv("case1", **SHORT)
    with pytest.raises(RuntimeError, match="call env.reset"):
        envs.PolicyAgent("fixed-middle", env).begin()
    with pytest.raises(ValueError, match="horizon must be an integer >= 1, got 0"):
        envs.PolicyAgent("mpc", env, horizon=0)
    with pytest.raises(ValueError, match="PolicyAgent: unknown policy 'greedy'"):
        envs.PolicyAgent("greedy", env)
    with pytest.raises(PolicyError, match="PolicyAgent.*NotAPolicy has no"):
        envs.PolicyAgent("_plugin_policy:NotAPolicy", env)
    with pytest.raises(ValueError, match="lookahead must be an integer >= 1, got 2.5"):
        envs.PolicyAgent("mpc", env, lookahead=2.5)
    with pytest.raises(ValueError, match="CartPoleEnv is not a hemosuction suction env"):
        envs.PolicyAgent("mpc", gym.make("CartPole-v1"))
    vec = envs.SuctionVectorEnv(2, "case1", **SHORT)
    vec.reset(seed=0)
    vec.close()
    with pytest.raises(RuntimeError, match="the env is closed"):
        vec.step(np.zeros((2, 3)))


def test_a_recording_is_kept_when_the_script_never_closes_the_env(tmp_path):
    import subprocess
    import sys

    path = tmp_path / "kept.rrd"
    script = ("import numpy as np, hemosuction.envs as e\n"
              f"env = e.SuctionEnv('case1', warmup=10, max_steps=5, record={str(path)!r})\n"
              "env.reset(seed=0)\n"
              "for _ in range(3): env.step(np.zeros(3))\n"
              "raise SystemExit(3)\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 3, out.stderr
    assert path.stat().st_size > 0 and [p.name for p in tmp_path.iterdir()] == ["kept.rrd"]
