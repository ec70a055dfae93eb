"""``hemosuction run --observe twin|DIR`` (tools/run_observed.py, tools/frames.py, mpc.run_observed): the controller
corrected from frames while it runs, end to end on case1 at tiny settings; frames read back from a render; missing
and late frames; bad flags refused before any simulation."""

from __future__ import annotations

import json
import re
import shutil
import threading
import time

import numpy as np
import pytest

from hemosuction.pbf.camera import BLOOD_ATTENUATION_RGB
from hemosuction.tools.cli import main
from hemosuction.mpc import FrameSkipped
from hemosuction.tools.frames import FrameFolder, read_thickness
from hemosuction.tools.render import TOOL_RGB

TINY = ["--policy", "fixed-middle", "--warmup", "40", "--steps", "20", "--iterations", "2", "--horizon", "3",
        "--start-samples", "0", "--device", "cpu"]


@pytest.fixture(scope="module")
def render(tmp_path_factory):
    """case1 under fixed-middle, a frame every 5 steps at the camera's own resolution."""
    out = tmp_path_factory.mktemp("observe") / "frames"
    assert main(["render", "--out", str(out), "--every", "5", "--width", "0", *TINY]) == 0
    return out


def test_observe_twin_scores_the_truth_and_corrects_every_k_steps(tmp_path, capsys):
    out = tmp_path / "twin.json"
    assert main(["run", "--observe", "twin", "--correct-every", "5", "--identify", "--json", str(out),
                 "--rrd", str(tmp_path / "twin.rrd"), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "observed (the truth)" in printed and "bleed rate estimate" in printed and "; true 1.5)" in printed
    assert "adhesion estimate" in printed and "the latest (the last 4 updates" in printed
    info = json.loads(out.read_text())
    obs = info["observe"]
    assert info["scored"] == "truth" and obs["source"] == "twin" and obs["mode"] == "identify"
    assert [c["step"] for c in obs["corrections"]] == [0, 5, 10, 15, 20]
    assert all(c["loss_after"] < c["loss_before"] for c in obs["corrections"])
    assert obs["true_rate"] == 1.5 and len(obs["rate_estimates"]) == 5  # the scene's rate, then one a correction
    assert obs["true_adhesion"] == 1500.0 and len(obs["adhesion_estimates"]) == 5
    assert len(info["remaining"]) == 21 and info["residual"] == pytest.approx(info["remaining"][-1])
    assert (tmp_path / "twin.rrd").stat().st_size > 0


def test_frames_of_a_render_read_back_as_its_thickness(render):
    """Green over the empty cavity gives each frame's thickness to 8 bits; the tool's pixels cannot be read."""
    folder = FrameFolder(render)
    info = json.loads((render / "render.json").read_text())
    for f in info["frames"][1:]:
        seen, true = folder.thickness(f["step"]), np.load(render / f["depth"])
        unknown = np.isnan(seen)
        assert unknown.any() and unknown.mean() < 0.1  # the tool, and nothing much else
        np.testing.assert_allclose(seen[~unknown], true[~unknown], atol=0.05)
    with pytest.raises(FrameSkipped, match="frame_00003.png is not there"):  # no frame of step 3
        folder.thickness(3)


def test_read_thickness_refuses_what_is_not_blood_over_tissue():
    background = np.full((2, 3, 3), [200.0, 170.0, 150.0])
    depth = np.array([[0.0, 0.5, 2.0], [1.0, 0.0, 0.0]])
    rgb = np.round(background * np.exp(-BLOOD_ATTENUATION_RGB * depth[..., None]))
    rgb[1, 1] = TOOL_RGB  # a grey tool over the tissue
    rgb[1, 2] = [40, 170, 150]  # red absorbed, green not: not blood
    got = read_thickness(rgb, background, BLOOD_ATTENUATION_RGB)
    np.testing.assert_allclose(got[0], depth[0], atol=0.02)
    assert got[1, 0] == pytest.approx(1.0, abs=0.02) and np.isnan(got[1, 1]) and np.isnan(got[1, 2])


def test_observe_a_render_folder_corrects_toward_its_frames(render, tmp_path, capsys):
    """The same episode rendered and observed: at t0 the controller's picture is the frame's (to 8 bits and the
    tool), and every correction finds a frame."""
    out = tmp_path / "dir.json"
    assert main(["run", "--observe", str(render), "--correct-every", "5", "--json", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "observed (the volume the frames show)" in printed
    info = json.loads(out.read_text())
    obs = info["observe"]
    assert [c["step"] for c in obs["corrections"]] == [0, 5, 10, 15]  # none after the last step
    # The summary says how many of them changed nothing (its own frames: the picture agrees within 1 % at times).
    unchanged = sum("unchanged" in c for c in obs["corrections"])
    assert "  4 corrections from frames" + (
        f" ({'all' if unchanged == 4 else unchanged} of them changed nothing" if unchanged else ";") in printed
    assert not any("skipped" in c for c in obs["corrections"])
    assert obs["image_error"][0] < 0.02
    assert obs["true_rate"] is None and obs["truth"] is None and obs["thickness_from"] == "render"
    # Scored by the frames: f(t) is the volume in view over t0's, held between frames.
    assert info["scored"] == "frames" and info["warnings"] == []
    seen = dict(obs["seen_volumes"])
    assert info["remaining"][12] == pytest.approx(seen[10] / seen[0])
    assert info["remaining"][-1] == pytest.approx(seen[20] / seen[0])  # the last step's frame scores the end


def test_the_fill_watched_in_a_render_gives_the_bleed_rate_at_t0(render, tmp_path, capsys):
    """--fill-window W reads the render's frame W steps before t0: its own physics bleed at the scene's rate, so the
    fill's balance gives 1 a step; a W whose frame the render lacks is refused before the run, naming the file and
    the frames there are."""
    out = tmp_path / "fill.json"
    assert main(["run", "--observe", str(render), "--identify", "--adhesion-prior", "0", "--fill-window", "20",
                 "--correct-every", "5", "--json", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "the fill's last 20 steps before t0 (the suction off)" in printed
    assert "--fill-window 20: the fill's balance gives" not in printed  # within the bounds, and within the band
    fill = json.loads(out.read_text())["observe"]["fill"]
    assert fill["steps"] == 20 and fill["rate"] == 1.0 and "bounded" not in fill
    assert fill["seen"] == pytest.approx(fill["predicted"], abs=2.0)
    assert main(["run", "--observe", str(render), "--identify", "--fill-window", "17", "--json",
                 str(tmp_path / "no.json"), *TINY]) == 2
    err = capsys.readouterr().err
    assert "--fill-window 17: no frame of step 23 (warm-up 40 - 17), frame_00023.png" in err, err
    assert "the frames before t0 are of steps 0, 5, 10, …, 30, 35" in err and not (tmp_path / "no.json").exists()


def test_a_fill_frame_that_cannot_be_read_is_not_balanced(render, tmp_path, capsys):
    """The fill's first frame black (nothing in it reads as blood over tissue): the fill is skipped with the reason,
    not balanced against the controller's own picture (which would give the scene's rate, as if watched)."""
    import cv2

    copy = tmp_path / "render"
    shutil.copytree(render, copy)
    frame = copy / "frames" / "frame_00020.png"
    cv2.imwrite(str(frame), np.zeros_like(cv2.imread(str(frame))))
    out = tmp_path / "black.json"
    assert main(["run", "--observe", str(copy), "--identify", "--adhesion-prior", "0", "--fill-window", "20",
                 "--json", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "warning: --fill-window 20: the fill was not watched (0.0% of the pixels are readable as blood over tissue" \
        in printed and "the bleed rate started from the scene's own" in printed
    fill = json.loads(out.read_text())["observe"]["fill"]
    assert "rate" not in fill and fill["frames"] == [20, 40]


def test_a_frame_mostly_unreadable_is_skipped_not_taken_for_the_controllers_picture(render, tmp_path):
    """A black frame at t0 or at a correction: its pixels are not blood over tissue, and the controller's own
    picture would stand in for all of them (a correction "within 1 %" that changes nothing, a volume balance of the
    controller against itself); it is skipped with the reason instead."""
    import cv2

    copy = tmp_path / "render"
    shutil.copytree(render, copy)
    for step in (40, 50):  # t0 and the second correction
        frame = copy / "frames" / f"frame_{step:05d}.png"
        cv2.imwrite(str(frame), np.zeros_like(cv2.imread(str(frame))))
    out = tmp_path / "black.json"
    assert main(["run", "--observe", str(copy), "--identify", "--adhesion-prior", "0", "--correct-every", "5",
                 "--json", str(out), *TINY]) == 0
    corrections = json.loads(out.read_text())["observe"]["corrections"]
    skipped = {c["step"]: c["skipped"] for c in corrections if "skipped" in c}
    assert set(skipped) == {0, 10}, skipped
    assert skipped[10] == "the frame of step 50: 100.0% of its pixels are not blood over tissue (at most 50% may be)"


def test_a_fill_after_the_true_bleed_ended_is_warned_of(tmp_path, capsys):
    """A bleed of 40 particles (the truth's 60, all out by step 40 of the 60-step warm-up): the fill's window sees no
    bleed, and the run says that its balance was held at the estimate's bound and that the truth's bleed had ended."""
    from importlib.resources import files

    stage = tmp_path / "short.usda"
    text = (files("hemosuction.scenes") / "data" / "case1.usda").read_text()
    stage.write_text(text.replace("hemosuction:emitter:maxParticles = 500", "hemosuction:emitter:maxParticles = 40"))
    flags = [f if f != "40" else "60" for f in TINY]  # a 60-step warm-up
    assert main(["run", "--scene", str(stage), "--observe", "twin", "--identify", "--adhesion-prior", "0",
                 "--fill-window", "15", "--json", str(tmp_path / "s.json"), *flags]) == 0
    printed = capsys.readouterr().out
    assert "warning: --fill-window 15: the fill's balance gives a bleed of " in printed
    assert "outside the estimate's bounds (0.25–4.00, a quarter to 4 times the scene's 1); held at 0.25" in printed
    assert "warning: --fill-window 15: the truth's bleed had emitted all its particles by t0" in printed


def test_observing_an_interrupted_render_says_it_was(render, tmp_path, capsys):
    """A render stopped early, observed: the run said only that later frames were skipped; it says the render was
    interrupted (render.json) and where its frames end."""
    cut = tmp_path / "cut"
    shutil.copytree(render, cut)
    info = json.loads((cut / "render.json").read_text())
    info.update(interrupted=True, interrupted_in="control", steps_done=52)
    info["frames"] = [f for f in info["frames"] if f["step"] <= 50]
    (cut / "render.json").write_text(json.dumps(info))
    for f in (cut / "frames").glob("frame_*.png"):
        if int(f.stem.split("_")[1]) > 50:
            f.unlink()
    out = tmp_path / "cut.json"
    assert main(["run", "--observe", str(cut), "--correct-every", "5", "--json", str(out), *TINY]) == 0
    warnings = json.loads(out.read_text())["warnings"]
    assert f"{cut}: the render was interrupted (in control, after 52 steps; render.json), so its frames end at " \
           "step 50" in warnings, warnings
    assert not any("was rendered for" in w for w in warnings)  # its settings' steps, which it never reached
    info.update(interrupted_in="warmup", steps_done=33)  # stopped before t0: no frame this run can read
    info["frames"] = [f for f in info["frames"] if f["step"] <= 30]
    (cut / "render.json").write_text(json.dumps(info))
    for f in (cut / "frames").glob("frame_*.png"):
        if int(f.stem.split("_")[1]) > 30:
            f.unlink()
    capsys.readouterr()
    assert main(["run", "--observe", str(cut), "--correct-every", "5", "--json", str(out), *TINY]) == 2
    assert "is at a step this run corrects at (40, 45, 50, 55, …): the render was interrupted (in the warm-up, after " \
           "33 steps; render.json), before the first" in capsys.readouterr().err
    for f in (cut / "frames").glob("frame_*.png"):  # one stopped before its first frame (--control-only)
        f.unlink()
    for timeout in ("0", "2"):  # whether or not the run would wait: no grabber adds to a render
        assert main(["run", "--observe", str(cut), "--observe-timeout", timeout, "--json", str(out), *TINY]) == 2
        assert "holds no frames: the render was interrupted (in the warm-up, after 33 steps; render.json) before it " \
               "wrote one" in capsys.readouterr().err


def test_a_frame_that_does_not_come_skips_its_correction(render, tmp_path, capsys):
    sparse = tmp_path / "sparse"
    shutil.copytree(render, sparse)
    for step in (45, 55):  # control steps 5 and 15
        (sparse / "frames" / f"frame_{step:05d}.png").unlink()
    out = tmp_path / "sparse.json"
    # A render is finished: the timeout is not waited out for its missing frames (it was, 300 s each), and said.
    assert main(["run", "--observe", str(sparse), "--correct-every", "5", "--identify", "--json", str(out),
                 "--observe-timeout", "300", *TINY]) == 0
    printed = capsys.readouterr()
    assert "is a finished render (its render.json is written last)" in printed.out
    assert "waiting up to" not in printed.err and "has no frame at 2 of the 5 steps the run reads" in printed.out
    obs = json.loads(out.read_text())["observe"]
    skipped = {c["step"]: c["skipped"] for c in obs["corrections"] if "skipped" in c}
    assert list(skipped) == [5, 15] and len(obs["corrections"]) == 4
    assert skipped[5].startswith(f"{sparse / 'frames' / 'frame_00045.png'} is not there")  # the file, and why
    # The bleed rate is updated only across two frames in a row: after 10 (5 missing) none.
    assert len(obs["rate_estimates"]) == 1


def test_a_frame_of_another_size_or_unreadable_mid_run_skips_its_correction(render, tmp_path):
    """A frame mid-run of another size than the camera's, or one that is not an image, skips that correction with
    the reason (naming the file) and the run goes on to write its JSON (it had ended the run with nothing written)."""
    import cv2

    odd = tmp_path / "odd"
    shutil.copytree(render, odd)
    cv2.imwrite(str(odd / "frames" / "frame_00050.png"), np.zeros((40, 80, 3), np.uint8))
    (odd / "frames" / "frame_00055.png").write_bytes(b"not a png")
    out = tmp_path / "odd.json"
    assert main(["run", "--observe", str(odd), "--correct-every", "5", "--json", str(out), *TINY]) == 0
    skipped = {c["step"]: c["skipped"] for c in json.loads(out.read_text())["observe"]["corrections"]
               if "skipped" in c}
    assert skipped[10].startswith(f"{odd / 'frames' / 'frame_00050.png'}: 80 x 40 pixels, the camera's are")
    assert skipped[15].startswith(f"{odd / 'frames' / 'frame_00055.png'} cannot be read as an image")


def test_a_wait_for_a_frame_cut_by_ctrl_c_is_recorded_as_stopped(render):
    """A frame wait that a stop (Ctrl-C) ends is recorded as stopped, not as a frame that did not come, and the run
    ends there as interrupted."""
    from hemosuction.mpc import EpisodeSettings, run_observed
    from hemosuction.scenes import resolve

    folder = FrameFolder(render)
    stopped, calls = [False], []

    def frames(step):
        calls.append(step)
        if len(calls) == 2:  # the frame of the second correction (control step 10): Ctrl-C while it is awaited
            stopped[0] = True
            return None
        return folder.thickness(step)

    result = run_observed(resolve("case1"), frames, "masks", EpisodeSettings(warmup=40, steps=20, iterations=2,
                          horizon=3, start_samples=0), policy="fixed-middle", camera=folder.camera, device="cpu",
                          stop=lambda: stopped[0])
    assert result.interrupted
    assert result.corrections[-1] == {"step": 10, "skipped": "stopped while waiting for the frame"}
    assert len(result.nozzle_path) == 11  # the loop ended after that step


def test_ctrl_c_while_t0s_frame_is_awaited_ends_the_run_before_its_control_steps(render):
    """A stop while the frame at t0 is awaited (the warm-up done) ends the run there: ``Interrupted`` in the warm-up
    after all of its steps, no control step run (it ran one, and the JSON said "control after 1 step")."""
    from hemosuction.mpc import EpisodeSettings, Interrupted, run_observed
    from hemosuction.scenes import resolve

    folder = FrameFolder(render)
    stopped, calls = [False], []

    def frames(step):
        calls.append(step)
        stopped[0] = True
        return None

    with pytest.raises(Interrupted) as caught:
        run_observed(resolve("case1"), frames, "masks", EpisodeSettings(warmup=40, steps=20, iterations=2, horizon=3,
                     start_samples=0), policy="fixed-middle", camera=folder.camera, device="cpu",
                     stop=lambda: stopped[0])
    assert (caught.value.phase, caught.value.steps) == ("warmup", 40) and len(calls) == 1
    # what it was doing, for the JSON's interruption (the skipped correction at t0 was lost with the result)
    assert caught.value.detail == "the correction at t0: stopped while waiting for the frame"


def test_a_late_frame_is_waited_for_in_a_live_folder_not_in_a_finished_render(render, tmp_path, monkeypatch):
    """A live grabber's folder (no render.json) is waited on for a frame that comes late; a render's folder is
    finished (render.json is written last), so a timeout given for it is not waited out for a frame it lacks, and
    the folder says so (it waited the whole timeout for each missing frame)."""
    from types import SimpleNamespace

    from hemosuction.tools import bloodvolume as B

    # The wait is under test, not the colour model: the tiny render's frames are too few pixels to calibrate on.
    monkeypatch.setattr(B, "depth_and_unknown",
                        lambda bgr, calibration: (np.zeros(bgr.shape[:2]), np.zeros(bgr.shape[:2], bool)))
    calibration = SimpleNamespace(image_shape=None)
    live = tmp_path / "live"
    shutil.copytree(render / "frames", live)
    late = live / "frame_00045.png"
    held = late.read_bytes()
    late.unlink()
    waits = []
    folder = FrameFolder(live, camera=FrameFolder(render).camera, calibration=calibration, timeout=30.0,
                         on_wait=waits.append)
    assert folder.timeout == 30.0 and folder.timeout_note == ""

    def write_later():
        time.sleep(0.5)
        late.write_bytes(held)

    writer = threading.Thread(target=write_later)
    writer.start()
    try:
        assert folder.thickness(45) is not None
    finally:
        writer.join()
    assert waits == [late]
    finished = tmp_path / "finished"
    shutil.copytree(render, finished)
    (finished / "frames" / "frame_00045.png").unlink()
    waits.clear()
    folder = FrameFolder(finished, timeout=30.0, on_wait=waits.append)
    assert folder.timeout == 0.0 and "is a finished render" in folder.timeout_note
    with pytest.raises(FrameSkipped, match=r"frame_00045.png is not there$"):  # no "(after 30 s)"
        folder.thickness(45)
    assert waits == []


@pytest.mark.parametrize("flags, message", [
    (["--identify"], "--identify needs --observe twin|DIR"),
    (["--correct-every", "3"], "--correct-every needs --observe"),
    (["--observe", "NOWHERE"], "--observe NOWHERE: no such folder of frames"),
    (["--observe", "twin", "--usd", "x.usda"], "--usd is not written with --observe"),
    (["--observe", "twin", "--calibration", "c.json"], "--calibration and --observe-timeout are for --observe DIR"),
    (["--observe", "twin", "--observe-timeout", "-1"], "--observe-timeout -1.0"),
    (["--observe", "twin", "--adhesion-prior", "800"], "--adhesion-prior needs --identify"),
    (["--fill-window", "10"], "--fill-window needs --observe"),
    (["--observe", "twin", "--fill-window", "10"], "--fill-window needs --identify"),
    (["--observe", "twin", "--identify", "--fill-window", "40"],
     "--fill-window 40: the fill is watched during the warm-up (--warmup 40), which must be longer than the window"),
])
def test_bad_observe_flags_are_refused_before_any_run(tmp_path, capsys, flags, message, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", *flags, *TINY]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_folder_of_frames_without_a_render_needs_a_calibration(render, tmp_path, capsys):
    """... and where the folder is part of a render, says which folder to give: the render's, not its frames
    folder; and a render that did not finish (killed before its render.json) is said to be one, by ``run
    --observe``, by ``render --out`` (which refused it only as "not empty") and by ``bloodvolume curve`` (which read
    the render's empty.png as its first frame)."""
    (tmp_path / "cam").mkdir()
    assert main(["run", "--observe", str(tmp_path / "cam"), *TINY]) == 2
    err = capsys.readouterr().err
    assert "holds no render.json, so its frames need --calibration" in err and "render" not in err.split(")")[-1]
    assert main(["run", "--observe", str(render / "frames"), *TINY]) == 2
    assert f"it is the frames folder of the render {render}: give that folder itself" in capsys.readouterr().err
    killed = tmp_path / "killed"
    shutil.copytree(render, killed)
    (killed / "render.json").unlink()
    assert main(["run", "--observe", str(killed), *TINY]) == 2
    assert "looks like a render that did not finish" in capsys.readouterr().err
    assert main(["run", "--observe", str(render / "masks"), *TINY]) == 2
    assert f"it holds the masks of the render {render}, not its frames: give that folder itself" in \
        capsys.readouterr().err
    assert main(["render", "--out", str(killed), *TINY]) == 2
    assert f"--out {killed}: holds a render that did not finish" in capsys.readouterr().err
    early = tmp_path / "early"  # killed before its first frame: only the folders a render makes first
    for sub in ("frames", "masks", "depth"):
        (early / sub).mkdir(parents=True)
    assert main(["run", "--observe", str(early), *TINY]) == 2
    assert "looks like a render that did not finish" in capsys.readouterr().err
    assert main(["render", "--out", str(early), *TINY]) == 2
    assert f"--out {early}: holds a render that did not finish" in capsys.readouterr().err
    from hemosuction.tools.bloodvolume import Calibration

    Calibration(pixel_area=0.16, background=[150.0, 170.0, 200.0], attenuation=[0.5, 1.0, 2.0]).save(
        tmp_path / "c.json")
    for folder, said in ((render, f"is a render's folder (render.json): its frames are in '{render / 'frames'}'"),
                         (render / "masks", f"holds a render's masks, not its frames: give '{render / 'frames'}'")):
        assert main(["bloodvolume", "curve", str(folder), "--calibration", str(tmp_path / "c.json"), "--out",
                     str(tmp_path / "c.csv")]) == 2
        assert said in capsys.readouterr().err


def test_a_file_or_an_empty_folder_without_a_wait_is_refused(render, tmp_path, capsys, monkeypatch):
    """``--observe`` naming a file says it is one; an empty folder with no timeout (nothing can come) is refused
    before any run, naming it, and so is a render's with none, with or without a timeout (the render is finished);
    with a timeout a folder without render.json is a live grabber's and is taken."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scene.usda").write_text("#usda 1.0\n")
    assert main(["run", "--observe", "scene.usda", *TINY]) == 2
    assert "--observe scene.usda: is a file, not a folder of frames" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    shutil.copy(render / "render.json", empty / "render.json")
    shutil.copy(render / "empty.png", empty / "empty.png")
    assert main(["run", "--observe", str(empty), *TINY]) == 2
    err = capsys.readouterr().err
    assert "holds no frames (frame_SSSSS.png); the render is finished (its render.json is written last)" in err
    assert "give a timeout" not in err  # a timeout would bring no frame to a finished render
    (empty / "frames").mkdir()
    (empty / "frames" / "frame_00040.jpg").write_bytes(b"")  # frames of another format are named as what they are
    assert main(["run", "--observe", str(empty), *TINY]) == 2
    assert "holds no frames (frame_SSSSS.png) but 1 other image(s) (frame_00040.jpg, …): frames are read as PNG" \
        in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    # A render's folder is finished (render.json is written last): a wait would not bring a frame, so it is refused.
    assert main(["run", "--observe", str(empty), "--observe-timeout", "0.01", *TINY]) == 2
    assert "frames are read as PNG only; the render is finished (its render.json is written last), so none will " \
        "come" in capsys.readouterr().err
    # With a wait, a live grabber's folder (no render.json) goes on, and says that the JPEGs will not be read.
    from hemosuction.tools.bloodvolume import Calibration

    live = tmp_path / "live"
    live.mkdir()
    (live / "frame_00040.jpg").write_bytes(b"")
    Calibration(pixel_area=0.16, background=[150.0, 170.0, 200.0], attenuation=[0.5, 1.0, 2.0]).save(
        tmp_path / "cal.json")
    assert main(["run", "--observe", str(live), "--calibration", str(tmp_path / "cal.json"), "--observe-timeout",
                 "0.01", *TINY]) == 0
    assert "holds no frame_SSSSS.png yet but 1 other image(s) (frame_00040.jpg, …)" in capsys.readouterr().out


def test_a_frame_whose_volume_jumps_is_not_corrected_toward(render, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(render, bad)
    shutil.copy(bad / "empty.png", bad / "frames" / "frame_00050.png")  # step 10 reads as no blood at all
    out = tmp_path / "bad.json"
    assert main(["run", "--observe", str(bad), "--correct-every", "5", "--json", str(out), *TINY]) == 0
    corrections = {c["step"]: c for c in json.loads(out.read_text())["observe"]["corrections"]}
    assert corrections[10]["skipped"].startswith("implausible frame: 0 ml")
    assert corrections[10]["frame"] == "frame_00050.png"  # which file it was
    assert "skipped" not in corrections[15]


def test_a_true_frame_may_lose_what_the_controllers_suction_lifted():
    """A frame may lose what the controller's own simulation lost since the last accepted one, and half of what that
    leaves every 10 steps (a trial's small cavity lost 49 % in 7 steps, and its true frame was refused); a frame of
    a pool gone is still refused, also when the simulation lost half of it (the first rule taken, twice the
    simulation's loss, let that one through and scored a fast clear)."""
    from hemosuction.mpc.twin import plausible_change

    v = 0.44  # one particle [ml]
    assert not plausible_change(22.1, 11.2, 7, 0.0, 1.0, v)  # the rule as it was: at most half in 10 steps
    assert plausible_change(22.1, 11.2, 7, 9.0, 1.0, v)  # the simulation lost 9 ml: 13.1 ml left, 8.1 may go
    assert not plausible_change(22.1, 0.0, 7, 5.0, 1.0, v)  # a frame of no blood after a loss of 5 ml: refused
    assert not plausible_change(22.07, 0.0, 7, 11.0, 1.0, v)  # nor after a loss of half the pool
    assert plausible_change(22.1, 13.0, 10, 0.0, 1.0, v)  # half in 10 steps, as before
    assert not plausible_change(10.0, 30.0, 10, 0.0, 1.0, v) and plausible_change(10.0, 25.0, 10, -3.0, 1.0, v)  # up


def test_frames_numbered_otherwise_are_refused_before_the_run(render, tmp_path, capsys):
    odd = tmp_path / "odd"
    shutil.copytree(render, odd)
    for f in (odd / "frames").iterdir():  # renumbered from t0 instead of from the start of the warm-up
        f.rename(f.with_name(f"frame_{int(f.stem[6:]) + 1000:05d}.png"))
    assert main(["run", "--observe", str(odd), "--correct-every", "5", *TINY]) == 2
    assert "numbered by the simulation step counted from the start of the warm-up" in capsys.readouterr().err


def _labs_frames(tmp_path):
    """A render at twice the scene camera's width, its frames copied to a folder of their own (a lab's camera: no
    render.json) and a bloodvolume calibration made on three of them: (render, folder, render.json, its frames)."""
    from hemosuction.tools import bloodvolume as B

    rendered = tmp_path / "render"
    assert main(["render", "--out", str(rendered), "--every", "5", "--width", "50", *TINY]) == 0
    info = json.loads((rendered / "render.json").read_text())
    lab = tmp_path / "lab"
    shutil.copytree(rendered / "frames", lab)
    bgr = [B.read_image(rendered / f["frame"]) for f in info["frames"][2:5]]
    calibration = B.calibrate(bgr, [f["volume_ml"] for f in info["frames"][2:5]], info["pixel_area_cm2"])
    calibration.save(tmp_path / "cal.json")
    return rendered, lab, info, bgr


def test_a_labs_own_frames_with_a_calibration(tmp_path, capsys):
    """Frames without a render.json, twice the scene camera's resolution, read with a bloodvolume calibration made
    on frames of that camera; a calibration of another resolution is refused before the run."""
    from hemosuction.tools import bloodvolume as B

    rendered, lab, info, bgr = _labs_frames(tmp_path)
    shutil.copy(lab / "frame_00045.png", lab / "frame_80.png")  # a frame misnamed: not read, and said so
    out = tmp_path / "lab.json"
    assert main(["run", "--observe", str(lab), "--calibration", str(tmp_path / "cal.json"), "--correct-every", "5",
                 "--json", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "the frames are 50 x 42 pixels and the scene's camera 25 x 21: the camera is taken at the frames' size" \
        in printed
    assert "1 file(s) named like a frame are not read (frame_80.png)" in printed
    obs = json.loads(out.read_text())["observe"]
    assert obs["thickness_from"] == "calibration" and obs["camera"]["width"] == 50
    assert len([c for c in obs["corrections"] if "skipped" not in c]) >= 3
    small = B.calibrate([cv2_resize(im, (25, 21)) for im in bgr], [f["volume_ml"] for f in info["frames"][2:5]],
                        4 * info["pixel_area_cm2"])
    small.save(tmp_path / "small.json")
    assert main(["run", "--observe", str(lab), "--calibration", str(tmp_path / "small.json"), *TINY]) == 2
    assert "the calibration was made on 25 x 21 frames" in capsys.readouterr().err
    assert main(["run", "--observe", str(rendered), "--calibration", str(tmp_path / "cal.json"), *TINY]) == 2
    assert "is a render (render.json)" in capsys.readouterr().err


def test_a_calibrated_frame_without_light_or_signal_is_not_an_empty_pool(tmp_path):
    """A lab's frame gone black (the light or the signal lost) or blown out white: the calibration's segmentation
    reads those pixels as no blood, so the frame read as an empty pool and the correction removed the controller's
    blood toward it. They are unknown, and such a frame is skipped with its reason; a pixel clipped white that the
    calibration reads as blood (a highlight on the pool) is kept."""
    import cv2

    from hemosuction.tools.frames import calibrated_thickness

    rgb = np.full((2, 3, 3), 120, dtype=np.uint8)
    rgb[0, 0], rgb[0, 1], rgb[0, 2], rgb[1, 0] = 0, 255, (1, 1, 200), 255
    depth = np.array([[0.0, 0.0, 0.0], [0.3, 0.2, 0.0]])
    read = calibrated_thickness(rgb, depth)
    assert np.isnan(read[0, 0]) and np.isnan(read[0, 1])  # black, white: no blood read there
    assert read[0, 2] == 0.0 and read[1, 0] == 0.3 and read[1, 2] == 0.0  # a dark red pixel, a highlight on blood
    _, lab, _, _ = _labs_frames(tmp_path)
    for step, value in ((50, 0), (55, 255)):
        frame = lab / f"frame_{step:05d}.png"
        cv2.imwrite(str(frame), np.full_like(cv2.imread(str(frame)), value))
    out = tmp_path / "lab.json"
    assert main(["run", "--observe", str(lab), "--calibration", str(tmp_path / "cal.json"), "--correct-every", "5",
                 "--json", str(out), *TINY]) == 0
    corrections = {c["step"]: c for c in json.loads(out.read_text())["observe"]["corrections"]}
    for step in (10, 15):
        assert corrections[step]["skipped"] == (f"the frame of step {step + 40}: 100.0% of its pixels are not blood "
                                                "over tissue (at most 50% may be)"), corrections[step]
    assert "skipped" not in corrections[0] and "skipped" not in corrections[5]


def cv2_resize(image, size):
    import cv2

    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def test_an_empty_frame_at_t0_leaves_the_score_undefined_and_is_outvoted(render, tmp_path, capsys):
    """A t0 frame that shows no blood (a bad frame): the fraction left is not defined, so the controller's own count
    would score the run, saying why; corrected toward that frame it has none at t0 either, so the run is not scored
    (exit 1). The frames after it disagree with it three times in a row and are taken."""
    bad = tmp_path / "bad0"
    shutil.copytree(render, bad)
    shutil.copy(bad / "empty.png", bad / "frames" / "frame_00040.png")
    out = tmp_path / "bad0.json"
    assert main(["run", "--observe", str(bad), "--correct-every", "5", "--json", str(out), *TINY]) == 1
    printed = capsys.readouterr().out
    assert "the frame at t0 shows no blood" in printed
    info = json.loads(out.read_text())
    assert info["scored"] is None and "no blood" in info["scored_note"]  # nothing scored it
    # corrected toward that frame, the controller's own simulation holds none at t0 either: not scored (it read as
    # residual 0.0 %, tau50 0, a perfect score)
    assert info["blood_at_t0"] == 0 and info["residual"] is None and "observed: not scored" in printed
    assert "scored by" not in printed and not any("not by the frames" in w for w in info["warnings"])
    skipped = [c["step"] for c in info["observe"]["corrections"] if "skipped" in c]
    assert skipped == [5, 10]  # the third frame in a row that disagrees with t0's is taken


def test_a_live_folder_still_empty_takes_the_calibrations_frame_size(tmp_path):
    from types import SimpleNamespace

    from hemosuction.scenes import resolve, scene_camera

    (tmp_path / "live").mkdir()
    folder = FrameFolder(tmp_path / "live", camera=scene_camera(resolve("case1")),
                         calibration=SimpleNamespace(image_shape=[42, 50]))
    assert (folder.camera.width, folder.camera.height) == (50, 42)
    with pytest.raises(ValueError, match="not in the proportions"):
        FrameFolder(tmp_path / "live", camera=scene_camera(resolve("case1")),
                    calibration=SimpleNamespace(image_shape=[10, 50]))


def _scaled_frames(render, factors: dict):
    """frames(step) for mpc.run_observed: the render's frame at t0 (step 40), scaled by ``factors[step]`` at the
    later steps (the same blood, thinner)."""
    t0 = FrameFolder(render).thickness(40)

    def frames(step):
        return t0 * factors.get(step, 1.0)

    return frames


def test_over_more_steps_a_frame_may_show_more_of_the_blood_gone(render):
    """A frame 20 steps after the last accepted one may keep a quarter of its volume (half every 10 steps): the
    suction takes that much. 10 steps after, 0.3 of it is still implausible, and 20 steps after, 0.1; the last
    frame, which only scores,
    is listed with its reason when it is not taken, and a score from t0's frame alone says so."""
    from hemosuction.mpc import EpisodeSettings, TwinSettings, run_observed

    settings = EpisodeSettings(warmup=40, steps=20, iterations=2, horizon=3, start_samples=0)
    far = run_observed("case1", _scaled_frames(render, {60: 0.3}), "masks", settings, TwinSettings(correct_every=20),
                       policy="fixed-middle", device="cpu")
    assert far.scored_by == "frames" and far.remaining[-1] == pytest.approx(0.3, abs=0.02)
    assert not any("skipped" in c for c in far.corrections) and far.score_note == ""
    near = run_observed("case1", _scaled_frames(render, {50: 0.3, 60: 0.1}), "masks", settings,
                        TwinSettings(correct_every=10), policy="fixed-middle", device="cpu")
    skipped = {c["step"]: c for c in near.corrections if "skipped" in c}
    assert skipped[10]["skipped"].startswith("implausible frame") and "scores_only" not in skipped[10]
    assert skipped[20]["scores_only"] and skipped[20]["skipped"].startswith("implausible frame")
    assert near.remaining[-1] == 1.0 and "only the frame at t0 was accepted" in near.score_note


def test_a_score_from_t0_alone_is_a_warning_on_the_command_line(render, tmp_path, capsys):
    alone = tmp_path / "alone"
    shutil.copytree(render, alone)
    shutil.copy(alone / "empty.png", alone / "frames" / "frame_00060.png")  # the last frame shows no blood
    out = tmp_path / "alone.json"
    assert main(["run", "--observe", str(alone), "--correct-every", "20", "--json", str(out), *TINY]) == 0
    assert "warning: the score: only the frame at t0 was accepted" in capsys.readouterr().out
    info = json.loads(out.read_text())
    assert info["observe"]["corrections"][-1]["scores_only"]
    assert any("only the frame at t0" in w for w in info["warnings"])


def test_a_t0_frame_that_cannot_serve_or_another_cavitys_render_is_refused_before_the_run(render, tmp_path, capsys):
    import cv2

    small = tmp_path / "small"
    shutil.copytree(render, small)
    cv2.imwrite(str(small / "frames" / "frame_00040.png"), np.zeros((10, 12, 3), np.uint8))
    assert main(["run", "--observe", str(small), "--correct-every", "5", *TINY]) == 2
    err = capsys.readouterr().err
    assert "frame_00040.png: 12 x 10 pixels, the camera's are" in err
    other = tmp_path / "other"
    shutil.copytree(render, other)
    info = json.loads((other / "render.json").read_text())
    (other / "render.json").write_text(json.dumps({**info, "solid_hash": "0123456789ab"}))
    assert main(["run", "--observe", str(other), "--correct-every", "5", *TINY]) == 2
    assert "rendered with tissue solid 0123456789ab" in capsys.readouterr().err
    warm = [*TINY]
    warm[warm.index("--warmup") + 1] = "45"
    assert main(["run", "--observe", str(render), "--correct-every", "5", *warm]) == 2
    assert "rendered with warm-up 40, this run has 45" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--correct-every", "10"], "--correct-every needs --observe"),
    (["--adhesion-prior", "500"], "--adhesion-prior needs --observe"),
    (["--observe", "twin", "--adhesion-prior", "500"], "--adhesion-prior needs --identify"),
])
def test_an_observe_flag_given_at_its_default_is_still_checked(tmp_path, capsys, flags, message, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", *flags, *TINY]) == 2
    assert message in capsys.readouterr().err


def test_a_picture_that_already_agrees_with_the_frame_is_left_as_it_is(render, tmp_path):
    """The render observed with its own physics and policy: the controller's simulation is the render's, and its
    picture agrees with every frame within the frames' 8-bit rounding, so no correction changes it (nudging toward
    the rounding would perturb a right simulation, which then drifts: 0.6 % image error grew to 10 % in 60 steps)."""
    from hemosuction.mpc.twin import AGREEMENT

    out = tmp_path / "same.json"
    assert main(["run", "--observe", str(render), "--correct-every", "5", "--json", str(out), *TINY]) == 0
    obs = json.loads(out.read_text())["observe"]
    assert len(obs["corrections"]) == 4 and all("unchanged" in c for c in obs["corrections"])
    assert all(c["added"] == c["removed"] == 0 and c["loss_after"] == c["loss_before"] for c in obs["corrections"])
    assert max(obs["image_error"]) <= AGREEMENT


def test_identifying_the_bleed_from_frames_that_agree_leaves_its_rate(render, tmp_path):
    """The same render with ``--identify`` (and no adhesion to identify, as the render has none): every window's
    volume balance is within the frames' rounding, so the bleed-rate estimate stays the scene's rate. (Before the
    estimator's dead band, the first update moved it by a hair, which moved a row of the bleed by a whole step; the
    image error then grew from 0.5 % to 20 % in 60 steps.)"""
    from hemosuction.mpc.twin import AGREEMENT

    out = tmp_path / "same.json"
    assert main(["run", "--observe", str(render), "--correct-every", "5", "--identify", "--adhesion-prior", "0",
                 "--json", str(out), *TINY]) == 0
    obs = json.loads(out.read_text())["observe"]
    assert obs["rate_estimates"] == [1.0] * 4  # the scene's rate, then one a window (t0's frame opens the first)
    assert max(obs["image_error"]) <= AGREEMENT


def test_frames_the_run_will_lack_and_a_held_score_are_said(render, tmp_path, capsys):
    """A --correct-every that asks for frames the folder lacks (the render wrote one every 5 steps) is a warning up
    front; a last frame that is missing leaves the score held from an earlier frame, which the run says."""
    out = tmp_path / "three.json"
    assert main(["run", "--observe", str(render), "--correct-every", "3", "--json", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert ("has no frame at 5 of the 8 steps the run reads (t0, every --correct-every 3 steps and the last: "
            "frame_00043.png, …): those corrections will be skipped (the render wrote a frame every 5 steps)") in printed
    short = tmp_path / "short"
    shutil.copytree(render, short)
    (short / "frames" / "frame_00060.png").unlink()
    out = tmp_path / "short.json"
    assert main(["run", "--observe", str(short), "--correct-every", "5", "--json", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    # The interval matches the render's: a frame is missing, not asked for between the render's.
    assert ("has no frame at 1 of the 5 steps the run reads (t0, every --correct-every 5 steps and the last: "
            "frame_00060.png): those corrections will be skipped and the end scored by the last frame before it\n") \
        in printed
    assert "the fraction left at the end is held from the frame of control step 15" in printed
    info = json.loads(out.read_text())
    assert info["observe"]["corrections"][-1] == {"step": 20, "skipped": f"{short / 'frames' / 'frame_00060.png'} is not there",
                                                  "scores_only": True, "frame": "frame_00060.png"}


def test_a_correction_interval_as_long_as_the_run_is_a_warning(render, tmp_path, capsys):
    out = tmp_path / "long.json"
    assert main(["run", "--observe", str(render), "--correct-every", "20", "--identify", "--adhesion-prior", "0",
                 "--json", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert ("--correct-every 20 >= --steps 20: only the frame at t0 corrects the controller's simulation, and the "
            "bleed rate is never updated") in printed
    assert "bleed rate: not updated (no two frames in a row); still the prior 1 particles/step" in printed
    # Under 10 %, the error prints with a decimal: the frames' rounding (about 0.5 %) is not "1 %", the threshold.
    assert re.search(r"image error before a correction 0\.\d% on average", printed)


def test_frames_that_never_show_blood_leave_the_run_unscored(render, tmp_path, capsys):
    """Every frame the empty cavity (a tester's blank frames): the correction at t0 empties the controller's
    simulation, and with no blood at t0 anywhere the fraction left is not defined. It printed "residual 0.0 %" and
    exited 0, a perfect score; it is now not scored (exit 1, the metrics null), as a run with no blood at t0."""
    blank = tmp_path / "blank"
    shutil.copytree(render, blank)
    for frame in (blank / "frames").glob("frame_*.png"):
        shutil.copy(blank / "empty.png", frame)
    out = tmp_path / "blank.json"
    assert main(["run", "--observe", str(blank), "--correct-every", "5", "--json", str(out), *TINY]) == 1
    printed = capsys.readouterr().out
    assert "observed: not scored: the controller's simulation, corrected toward the frame at t0, holds no blood" \
        in printed and "residual 0.0 %" not in printed
    info = json.loads(out.read_text())
    assert info["blood_at_t0"] == 0 and all(info[k] is None for k in ("residual", "tau50", "tau90", "tau60"))
    assert info["scored"] is None and not any(w.startswith("the frames disagree") for w in info["warnings"])


def test_frames_unlike_the_controllers_picture_are_warned_of(render, tmp_path, capsys):
    """Frames of noise (not of this cavity): most of their pixels are no colour of blood over tissue, so only a few
    correct the simulation. The run now says the frames may not be of this scene, camera or colour model (a tester's
    noise frames were taken without a word); the render's own frames are not warned of."""
    import cv2

    noise = tmp_path / "noise"
    shutil.copytree(render, noise)
    rng = np.random.default_rng(0)
    for frame in sorted((noise / "frames").glob("frame_*.png")):
        shape = cv2.imread(str(frame)).shape
        cv2.imwrite(str(frame), rng.integers(0, 256, shape, dtype=np.uint8))
    out = tmp_path / "noise.json"
    main(["run", "--observe", str(noise), "--correct-every", "5", "--json", str(out), *TINY])
    said = [w for w in json.loads(out.read_text())["warnings"] if "of the frames' pixels (the median of 5 frames) are "
            "not blood over this cavity's tissue by the colour model" in w]
    assert len(said) == 1 and "are the frames of this scene, from its camera" in said[0]
    assert f"warning: {said[0]}" in capsys.readouterr().out
    fine = tmp_path / "fine.json"
    assert main(["run", "--observe", str(render), "--correct-every", "5", "--json", str(fine), *TINY]) == 0
    assert not any("frames' pixels" in w or "frames disagree" in w for w in json.loads(fine.read_text())["warnings"])


def test_render_and_an_observed_run_print_the_stages_warnings(tmp_path, capsys):
    """A stage with y_goal misspelt loads with a warning that ``hemosuction run`` prints; ``render`` and ``run
    --observe`` said nothing of it (a tester's far camera went unsaid the same way). Both now print it."""
    from hemosuction.scenes import author_builtin

    stage = author_builtin("case1", tmp_path / "typo.usda")
    stage.write_text(stage.read_text().replace("hemosuction:suction:yGoal", "hemosuction:suction:ygoal"))
    said = "hemosuction:suction:ygoal: not read here, ignored (did you mean hemosuction:suction:yGoal?)"
    assert main(["render", "--scene", str(stage), "--out", str(tmp_path / "r"), "--every", "10", "--width", "0",
                 *TINY]) == 0
    assert f"warning: {stage}: </Cavity/Suction> {said}" in capsys.readouterr().out
    out = tmp_path / "t.json"
    assert main(["run", "--scene", str(stage), "--observe", "twin", "--correct-every", "10", "--json", str(out),
                 *TINY]) == 0
    assert said in capsys.readouterr().out and any(said in w for w in json.loads(out.read_text())["warnings"])


def test_a_render_observed_through_a_stage_with_another_camera_says_whose_view_it_reads(render, tmp_path, capsys):
    """The render's frames are read with its own camera (render.json). A stage whose own camera looks otherwise was
    observed without a word of it; the run now says the frames show the render's view."""
    from pxr import Gf, Sdf, Usd, UsdGeom

    from hemosuction.scenes import author_builtin

    stage = author_builtin("case1", tmp_path / "higher.usda")  # case1's solid, and a camera of its own, higher up
    usd = Usd.Stage.Open(str(stage))
    camera = UsdGeom.Camera.Define(usd, "/Cavity/Endoscope")
    camera.GetPrim().CreateAttribute("hemosuction:role", Sdf.ValueTypeNames.String, custom=True).Set("camera")
    xf = UsdGeom.Xformable(camera.GetPrim())
    xf.AddTranslateOp().Set(Gf.Vec3d(5.0, 30.0, 4.1))
    xf.AddRotateXOp().Set(-90.0)
    usd.GetRootLayer().Save()
    out = tmp_path / "o.json"
    main(["run", "--scene", str(stage), "--observe", str(render), "--correct-every", "5", "--json", str(out), *TINY])
    said = "its frames are read with the render's camera (render.json), not the stage's own"
    assert said in capsys.readouterr().out and any(said in w for w in json.loads(out.read_text())["warnings"])
    main(["run", "--observe", str(render), "--correct-every", "5", "--json", str(out), *TINY])  # case1: no camera
    assert not any(said in w for w in json.loads(out.read_text())["warnings"])
