"""``hemosuction render`` (tools/render.py, tools/render_cli.py): what the camera sees of a run, end to end on case1
at tiny settings: the files, the colour model the frames follow, the volume they hold, the stage's own camera, and
bad input and Ctrl-C."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest
from _helpers import tilted_camera

from hemosuction.pbf.camera import BLOOD_ATTENUATION_RGB, MASK_DEPTH
from hemosuction.scenes import CameraSpec, default_camera, resolve
from hemosuction.scenes.author import builtin_description, write_stage
from hemosuction.tools import render_cli
from hemosuction.tools.cli import main
from hemosuction.tools.render import TOOL_RGB, surface_normals

FLAGS = ["--policy", "fixed-middle", "--warmup", "40", "--steps", "10", "--every", "10", "--width", "64",
         "--device", "cpu"]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "frames"
    assert main(["render", "--scene", "case1", "--out", str(out), *FLAGS]) == 0
    return out, json.loads((out / "render.json").read_text())


def _rgb(path):
    return cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1].astype(float)


def test_render_writes_a_frame_a_mask_and_a_depth_every_k_steps(rendered):
    out, info = rendered
    assert info["format"] == "hemosuction-render" and info["interrupted"] is False
    assert [f["step"] for f in info["frames"]] == [0, 10, 20, 30, 40, 50]
    assert [f["phase"] for f in info["frames"]] == ["warmup"] * 5 + ["control"]
    cam = info["camera"]
    assert cam["source"] == "default" and cam["width"] == 64 and cam["height"] == 54
    for f in info["frames"]:
        frame, mask = _rgb(out / f["frame"]), cv2.imread(str(out / f["mask"]), cv2.IMREAD_GRAYSCALE)
        depth = np.load(out / f["depth"])
        assert frame.shape == (54, 64, 3) and mask.shape == depth.shape == (54, 64)
        np.testing.assert_array_equal(mask == 255, depth > MASK_DEPTH)
    assert not list(out.rglob(".*tmp*"))  # nothing left under a temporary name


def test_frames_keep_t0s_grid_when_the_warm_up_is_not_a_multiple_of_every(tmp_path, capsys):
    """A warm-up of 23 steps, a frame every 10: the frames are at 0, then 3, 13, 23 (t0), 33, 43, so that a run
    correcting every 10 steps finds a frame at each of its corrections (counted from step 0 they were at 0, 10, 20,
    30, 40, 43: none at t0, and ``run --observe`` refused the folder). ``--control-only`` starts at t0."""
    from hemosuction.tools.render import frame_steps

    assert frame_steps(23, 33, 10) == [0, 3, 13, 23, 33]
    assert frame_steps(23, 40, 10, first=23) == [23, 33, 40]
    assert frame_steps(40, 50, 10) == [0, 10, 20, 30, 40, 50]
    out = tmp_path / "frames"
    flags = [*FLAGS[:2], "--warmup", "23", "--steps", "20", *FLAGS[6:]]
    assert main(["render", "--scene", "case1", "--out", str(out), *flags]) == 0
    assert "(6 frames)" in capsys.readouterr().out
    info = json.loads((out / "render.json").read_text())
    assert [f["step"] for f in info["frames"]] == [0, 3, 13, 23, 33, 43]
    assert main(["run", "--scene", "case1", "--observe", str(out), "--correct-every", "10", "--json",
                 str(tmp_path / "run.json"), *flags[:6], "--iterations", "1", "--start-samples", "0",
                 "--device", "cpu"]) == 0
    steps = [c["step"] for c in json.loads((tmp_path / "run.json").read_text())["observe"]["corrections"]]
    assert steps == [0, 10]  # t0's and the one 10 steps later (none after the last step)


def test_the_view_holds_the_blood_that_was_emitted(rendered):
    """All of case1's blood lies in the default camera's view: the volume the images hold is the particles'."""
    out, info = rendered
    volume = info["colour_model"]["particle_volume_cm3"]
    assert info["frames"][0]["particles"] == 0 and info["frames"][0]["volume_ml"] == 0.0
    for f in info["frames"][1:]:
        assert f["particles"] > 0
        assert f["volume_ml"] == pytest.approx(f["particles"] * volume, rel=0.05)


def test_frames_follow_beer_lambert_over_the_empty_cavity(rendered):
    """Green read back from each frame over the empty cavity's is the thickness (to 8 bits), except under the tool;
    where no blood lies the frame is the empty cavity."""
    out, info = rendered
    empty = _rgb(out / info["empty"])
    for f in info["frames"][1:]:
        frame, depth = _rgb(out / f["frame"]), np.load(out / f["depth"])
        tool = np.all(frame == TOOL_RGB, axis=-1)
        assert tool.any()  # the nozzle is drawn
        clear = (depth == 0) & ~tool
        np.testing.assert_array_equal(frame[clear], empty[clear])
        readable = ~tool & (depth < 2.0) & (empty[..., 1] > 60)
        read = np.log(np.maximum(empty[..., 1], 0.5) / np.maximum(frame[..., 1], 0.5)) / BLOOD_ATTENUATION_RGB[1]
        np.testing.assert_allclose(read[readable], depth[readable], atol=0.05)


def test_surface_normals_of_a_plane_and_a_tilted_plane():
    rows, cols = np.mgrid[0:6, 0:7].astype(float)
    flat = np.stack([cols, np.zeros_like(cols), rows], axis=-1)
    hit = np.ones((6, 7), bool)
    n = surface_normals(flat, hit, np.array([3.0, 10.0, 3.0]))
    np.testing.assert_allclose(n, np.broadcast_to([0, 1, 0], n.shape), atol=1e-12)
    tilted = np.stack([cols, 0.5 * cols, rows], axis=-1)
    hit[2, 3] = False  # a hole: its neighbours fall back to one-sided differences
    n = surface_normals(tilted, hit, np.array([3.0, 10.0, 3.0]))
    expected = np.array([-0.5, 1.0, 0.0]) / np.sqrt(1.25)
    np.testing.assert_allclose(n[hit], np.broadcast_to(expected, n[hit].shape), atol=1e-12)
    assert not n[2, 3].any()


@pytest.mark.parametrize("degrees", [30.0, 45.0])
def test_the_volume_in_view_does_not_grow_with_the_tilt(tmp_path, degrees):
    """A tilted camera shows the volume of the blood it sees, as the straight-down one does (a horizontal footprint
    would count 1/cos(tilt) too much); the walls hide the blood in the strip behind them."""
    description = builtin_description("case1", with_solid=True)
    description.camera = CameraSpec.from_camera(tilted_camera(resolve("case1"), degrees))
    stage = write_stage(description, tmp_path / "tilt.usda")
    out = tmp_path / "frames"
    assert main(["render", "--scene", str(stage), "--out", str(out), *FLAGS, "--width", "128",
                 "--control-only"]) == 0
    info = json.loads((out / "render.json").read_text())
    volume = info["colour_model"]["particle_volume_cm3"]
    assert [f["step"] for f in info["frames"]] == [40, 50]  # from t0, and the last step
    for f in info["frames"]:
        assert 0.5 * f["particles"] < f["particles_seen"] <= f["particles"]
        assert f["volume_ml"] == pytest.approx(f["particles_seen"] * volume, rel=0.06)


def test_the_tissue_hides_the_blood_behind_it():
    """A camera under case1's floor, looking up at it (a stage may not have one: scenes refuse a camera that does
    not look down, but the view itself is general): the tissue hides every particle, which the camera straight
    above sees, so its picture of the same state holds no blood."""
    from hemosuction.mpc import Episode, EpisodeSettings
    from hemosuction.pbf.camera import CameraView

    scene = resolve("case1")
    episode = Episode(scene, None, EpisodeSettings(warmup=40), device="cpu")
    state = episode.warm_up()
    cam = default_camera(scene)
    pose = cam.pose.copy()
    pose[:3, 1], pose[:3, 2] = -pose[:3, 1], -pose[:3, 2]  # looking up (a rotation of 180° about x)
    pose[1, 3] = -30.0
    under = type(cam)(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, pose=pose, width=cam.width, height=cam.height)
    above, below = CameraView(episode.model, cam), CameraView(episode.model, under)
    active = int((state.particle_status.numpy() == 1).sum())
    assert active > 20 and above.seen(state).sum() == active and above.depth(state)[0].max() > 0
    assert below.seen(state).sum() == 0 and below.depth(state)[0].max() == 0.0


def test_render_keeps_the_resolution_the_stage_states(tmp_path):
    """Without --width, a stage's camera with hemosuction:camera:resolution renders at that size (it rendered at
    320 pixels unless --width 0 was given); the built-in scene without one at 320."""
    scene = resolve("case1")
    cam = default_camera(scene)
    description = builtin_description("case1", with_solid=True)
    description.camera = CameraSpec.from_camera(cam.resized(40))
    assert description.camera.resolution == (40, cam.resized(40).height)
    stage = write_stage(description, tmp_path / "own.usda")
    flags = [f for f in FLAGS]
    k = flags.index("--width")
    del flags[k:k + 2]
    for where, expected in ((str(stage), 40), ("case1", 320)):
        out = tmp_path / f"frames-{expected}"
        assert main(["render", "--scene", where, "--out", str(out), *flags]) == 0
        info = json.loads((out / "render.json").read_text())
        assert info["camera"]["width"] == expected
        assert _rgb(out / info["frames"][0]["frame"]).shape[1] == expected


def test_render_uses_the_stages_own_camera(tmp_path):
    scene = resolve("case1")
    cam = default_camera(scene)
    pose = cam.pose.copy()
    pose[:3, 3] += [1.0, -10.0, 0.5]  # 10 cm closer, off-centre
    description = builtin_description("case1", with_solid=True)
    description.camera = CameraSpec.from_camera(type(cam)(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, pose=pose,
                                                          width=cam.width, height=cam.height))
    stage = write_stage(description, tmp_path / "own.usda")
    out = tmp_path / "frames"
    flags = [f for f in FLAGS]
    flags[flags.index("--width") + 1] = "0"  # the camera's own resolution
    assert main(["render", "--scene", str(stage), "--out", str(out), *flags, "--warmup", "10", "--steps", "1"]) == 0
    info = json.loads((out / "render.json").read_text())
    assert info["camera"]["source"] == "stage"
    assert (info["camera"]["width"], info["camera"]["height"]) == (cam.width, cam.height)
    np.testing.assert_allclose(info["camera"]["pose"], pose)


def test_a_camera_that_sees_none_of_the_blood_is_warned_about(tmp_path, capsys):
    """A stage's camera tilted 79° (within the 80° a stage may have) sees the tissue, but the walls hide the pool: the
    frames hold no blood although the cavity does, and the command says so (a trial's tilted camera rendered 0 ml in
    view without a word, and 1 of its 60 particles in one frame once the warning came); one tilted 30° gets none."""
    for degrees, warned in ((79.0, True), (30.0, False)):
        description = builtin_description("case1", with_solid=True)
        description.camera = CameraSpec.from_camera(tilted_camera(resolve("case1"), degrees))
        stage = write_stage(description, tmp_path / f"tilt-{degrees:g}.usda")
        out = tmp_path / f"frames-{degrees:g}"
        assert main(["render", "--scene", str(stage), "--out", str(out), *FLAGS, "--warmup", "20", "--steps",
                     "1"]) == 0
        err = capsys.readouterr().err
        assert ("warning: the camera sees almost none of the blood (at most 0 % of the particles" in err) == warned, err


def test_bad_output_folders_are_refused_before_any_run(tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert main(["render", "--out", str(busy), *FLAGS]) == 2
    assert "--out" in capsys.readouterr().err
    a_file = tmp_path / "file"
    a_file.write_text("")
    assert main(["render", "--out", str(a_file), *FLAGS]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert main(["render", "--scene", str(tmp_path / "missing.usda"), "--out", str(tmp_path / "x"), *FLAGS]) == 2
    err = capsys.readouterr().err
    assert "missing.usda" in err and not (tmp_path / "x").exists()
    assert (busy / "notes.txt").read_text() == "mine" and sorted(p.name for p in busy.iterdir()) == ["notes.txt"]
    done = tmp_path / "done"  # a render's folder, given again: said of the folder, not of its render.json
    done.mkdir()
    (done / "render.json").write_text("{}")
    assert main(["render", "--out", str(done), *FLAGS]) == 2
    assert f"--out {done}: holds a render already (its render.json); a render goes to a new or empty folder: name " \
           "another, or remove this one" in capsys.readouterr().err


def _interrupted_render(out, steps: int, flags=FLAGS) -> tuple[dict, dict]:
    """``render FLAGS`` into ``out`` with the stop flag raised after ``steps`` steps: its settings and render.json
    (the command exits 130)."""
    parser = argparse.ArgumentParser()
    render_cli.register(parser.add_subparsers())
    args = parser.parse_args(["render", "--out", str(out), *flags])
    from hemosuction.tools import presets

    settings = presets.resolve(args.preset, vars(args))
    settings["seed"] = args.seed
    scene = resolve("case1")
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] > steps

    out.mkdir()
    for sub in ("frames", "masks", "depth"):
        (out / sub).mkdir()
    camera = default_camera(scene).resized(64)
    import warp as wp

    assert render_cli._execute(args, settings, scene, camera, out, wp.get_device("cpu"), stop, 0.0) == 130
    return settings, json.loads((out / "render.json").read_text())


def test_an_interrupted_render_keeps_its_frames_and_says_so(tmp_path):
    """Ctrl-C (the stop flag) during the warm-up: the frames written stay, render.json lists them and says
    interrupted, exit 130."""
    out = tmp_path / "frames"
    _, info = _interrupted_render(out, 25)
    assert info["interrupted"] is True and info["interrupted_in"] == "warmup" and 20 <= info["steps_done"] < 30
    assert [f["step"] for f in info["frames"]] == [0, 10, 20]
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["frame_00000.png", "frame_00010.png",
                                                                  "frame_00020.png"]


def test_a_render_interrupted_in_the_start_search_says_so(tmp_path, capsys):
    """Stopped after the warm-up, in the MPC's start-point search: it said "in the warm-up after 40 steps" and
    render.json "warmup"; it names the search, as ``hemosuction run`` does ("start")."""
    flags = ["--policy", "mpc", "--warmup", "40", "--steps", "3", "--start-samples", "2", "--lookahead", "2",
             "--iterations", "1", "--horizon", "2", "--every", "10", "--width", "64", "--device", "cpu"]
    _, info = _interrupted_render(tmp_path / "frames", 41, flags)
    assert info["interrupted_in"] == "start" and info["steps_done"] == 40
    assert "interrupted in the start-point search (Algorithm 3), after the warm-up's 40 steps" in capsys.readouterr().err


def test_an_interrupted_render_counts_control_steps_as_run_does(tmp_path, capsys):
    """Interrupted in control: the message counts the control steps done, as ``hemosuction run``'s does, and gives
    the frames' step (counted from the warm-up's start) beside it."""
    warmup = int(FLAGS[FLAGS.index("--warmup") + 1])
    settings, info = _interrupted_render(tmp_path / "frames", warmup + 3)
    assert info["interrupted_in"] == "control"
    n = info["steps_done"] - settings["warmup"]
    assert 1 <= n <= 5
    assert (f"interrupted in control after {n} control step{'' if n == 1 else 's'} (step {info['steps_done']} with "
            "the warm-up)") in capsys.readouterr().err


def test_a_plugged_in_policy_is_rendered_and_one_that_fails_leaves_no_render(tmp_path, capsys):
    """``--policy module:Class`` was refused ("invalid choice"): a user's own controller is rendered as run runs it;
    one that breaks the policy contract mid-run exits 2 naming it, and leaves no render (nor its folder); a name
    that does not import is refused before anything is written."""
    flags = [f for f in FLAGS if f != "fixed-middle"]
    flags.remove("--policy")
    out = tmp_path / "mine"
    assert main(["render", "--policy", "_plugin_policy:TowardsBlood", "--out", str(out), *flags]) == 0
    info = json.loads((out / "render.json").read_text())
    assert info["policy"] == "_plugin_policy:TowardsBlood" and len(info["frames"]) == 6
    bad = tmp_path / "bad"
    assert main(["render", "--policy", "_plugin_policy:NaNTarget", "--out", str(bad), *flags]) == 2
    err = capsys.readouterr().err
    assert "act's target at control step 0 is not finite" in err and "no render was written" in err
    assert not bad.exists()
    assert main(["render", "--policy", "no_such_module:X", "--out", str(bad), *flags]) == 2
    assert "--policy" in capsys.readouterr().err and not bad.exists()
