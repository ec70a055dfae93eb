"""Robot-frame trajectories (paper eq. 7–8), the simulated robot and the MPC in closed loop with it."""

from __future__ import annotations

import argparse
import csv
import json
import re

import numpy as np
import pytest

from hemosuction.tools import robot_cli
from hemosuction.tools.robot import (
    MAX_STEP,
    Frames,
    RobotClient,
    SetpointGenerator,
    SimulatedRobot,
    base_setpoints,
    check_rigid,
    load_nozzle_path,
    load_transform,
)


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="hemosuction")
    robot_cli.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def _rigid(angle: float = 0.4, axis=(0.2, 1.0, -0.3), t=(0.1, -0.05, 0.3)) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    m[:3, 3] = t
    return m


def _read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


# ---------------------------------------------------------------- transforms


def test_rigid_transform_accepted_and_each_defect_named():
    """A rotation + translation passes; scale, shear, mirror, bad last row, NaN, wrong shape are refused by name."""
    np.testing.assert_allclose(check_rigid(_rigid()), _rigid())
    cases = {
        "orthonormal": np.diag([2.0, 2.0, 2.0, 1.0]),
        "det R": np.diag([1.0, 1.0, -1.0, 1.0]),
        "last row": np.vstack([np.eye(4)[:3], [0.0, 0.0, 0.1, 1.0]]),
        "non-finite": np.where(np.eye(4) > 0, np.nan, 0.0),
        "4x4": np.eye(3),
    }
    shear = np.eye(4)
    shear[0, 1] = 0.2
    cases["orthonormal "] = shear
    in_mm = np.eye(4)
    in_mm[:3, 3] = (500.0, 0.0, 300.0)  # a base 0.58 m away, written in mm
    cases[r"translates by 583.095 m, more than 10 m; transforms are in metres \(is this one in mm or cm\?\)"] = in_mm
    for word, m in cases.items():
        with pytest.raises(ValueError, match=word.strip()):
            check_rigid(m)


def test_load_transform_reads_json_object_bare_list_and_npy(tmp_path):
    """The three file forms give the same matrix; a missing file is a ValueError naming it."""
    m = _rigid()
    (tmp_path / "a.json").write_text(json.dumps({"matrix": m.tolist()}))
    (tmp_path / "b.json").write_text(json.dumps(m.tolist()))
    np.save(tmp_path / "c.npy", m)
    for name in ("a.json", "b.json", "c.npy"):
        np.testing.assert_allclose(load_transform(tmp_path / name), m)
    np.testing.assert_allclose(load_transform(None), np.eye(4))
    with pytest.raises(ValueError, match="nope.json"):
        load_transform(tmp_path / "nope.json")


def test_a_transform_file_that_would_be_misread_is_refused(tmp_path):
    """A trial's pose files that were read without a word: a matrix entry written as a string, a \"units\": \"mm\"
    key (not converted), and a .npy that is text (numpy's message spoke of pickled data). A hand-typed 45° rotation
    with three digits is refused with the tolerance and the hint to give more digits."""
    m = _rigid().tolist()
    m[0][0] = str(m[0][0])
    (tmp_path / "s.json").write_text(json.dumps({"matrix": m}))
    (tmp_path / "mm.json").write_text(json.dumps({"matrix": _rigid().tolist(), "units": "mm"}))
    (tmp_path / "m.json").write_text(json.dumps({"matrix": _rigid().tolist(), "units": "m"}))
    (tmp_path / "t.npy").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ValueError, match="holds text or true/false"):
        load_transform(tmp_path / "s.json")
    with pytest.raises(ValueError, match="says its units are 'mm'; transforms are read in metres only"):
        load_transform(tmp_path / "mm.json")
    np.testing.assert_allclose(load_transform(tmp_path / "m.json"), _rigid())
    with pytest.raises(ValueError, match="is not a .npy file"):
        load_transform(tmp_path / "t.npy")
    c = 0.707
    turned = [[c, 0, c, 0], [0, 1, 0, 0], [-c, 0, c, 0], [0, 0, 0, 1]]
    with pytest.raises(ValueError, match=r"at most 0.0001 is taken.*give the entries more digits"):
        check_rigid(turned)


def test_frames_convert_cm_to_m_and_back():
    """Scene cm → camera → base applies 0.01, then R, then T; base_to_scene inverts it."""
    t, r = _rigid(), _rigid(1.1, (1, 0, 0), (0.02, 0.0, -0.01))
    frames = Frames(t, r)
    x = np.array([[1.0, 2.0, 3.0], [9.0, 1.0, 7.0]])
    expected = (np.c_[x * 0.01, np.ones(2)] @ (t @ r).T)[:, :3]
    np.testing.assert_allclose(frames.scene_to_base(x), expected)
    np.testing.assert_allclose(frames.base_to_scene(frames.scene_to_base(x)), x, atol=1e-12)


# ---------------------------------------------------------------- eq. 7–8


def test_setpoints_follow_small_moves_exactly_and_clip_large_ones():
    """A move within γs is taken whole (b_t+1 = T x_e,t); a longer one is γs along d_t; no step exceeds γs."""
    frames = Frames(_rigid(), np.eye(4))
    rng = np.random.default_rng(0)
    path = np.cumsum(np.r_[[[2.0, 1.0, 2.0]], rng.uniform(-0.03, 0.03, (40, 3))], axis=0)  # steps < 0.75 mm
    sp = base_setpoints(path, frames)
    np.testing.assert_allclose(sp, frames.scene_to_base(path), atol=1e-12)

    far = np.array([[2.0, 1.0, 2.0], [6.0, 1.0, 5.0]])  # 5 cm = 50 mm away, then held
    sp = base_setpoints(np.r_[far, np.repeat(far[1:], 80, axis=0)], frames)
    steps = np.linalg.norm(np.diff(sp, axis=0), axis=1)
    assert steps.max() <= MAX_STEP + 1e-12
    np.testing.assert_allclose(steps[:66], MAX_STEP)  # 0.05 m / 0.75 mm = 66.7 full steps
    d = frames.scene_to_base(far[1]) - frames.scene_to_base(far[0])
    np.testing.assert_allclose(sp[1] - sp[0], MAX_STEP * d / np.linalg.norm(d))
    np.testing.assert_allclose(sp[-1], frames.scene_to_base(far[1]), atol=1e-12)


def test_setpoints_start_where_given():
    """--start sets b_0; the first set-point moves from there toward the first target."""
    sp = base_setpoints([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], start=[0.01, 0.0, 0.0])
    np.testing.assert_allclose(sp[0], [0.01, 0.0, 0.0])
    np.testing.assert_allclose(sp[1], [0.01 - MAX_STEP, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        SetpointGenerator([0.0, np.nan, 0.0])


def test_simulated_robot_lags_and_respects_the_step_limit():
    """With a lag the tip covers 1 − exp(−dt/τ) of the way per period; never more than γs; it converges."""
    bot = SimulatedRobot([0.0, 0.0, 0.0], lag=0.02, period=0.01)
    assert isinstance(bot, RobotClient)
    bot.send_setpoint([0.0005, 0.0, 0.0])
    np.testing.assert_allclose(bot.read_tip(), [0.0005 * (1 - np.exp(-0.5)), 0.0, 0.0])
    tips = []
    for _ in range(200):
        bot.send_setpoint([0.01, 0.0, 0.0])
        tips.append(bot.read_tip())
    steps = np.linalg.norm(np.diff(np.r_[[[0.0005 * (1 - np.exp(-0.5)), 0, 0]], tips], axis=0), axis=1)
    assert steps.max() <= MAX_STEP + 1e-15
    np.testing.assert_allclose(tips[-1], [0.01, 0.0, 0.0], atol=1e-9)


# ---------------------------------------------------------------- run files and the CLI


def _run_json(tmp_path, path, variants=None):
    data = {"nozzle_path": path, "variants": variants or [{"label": "mpc", "nozzle_path": path}]}
    p = tmp_path / "run.json"
    p.write_text(json.dumps(data))
    return p


def test_load_nozzle_path_from_run_json_npy_csv_and_variants(tmp_path):
    """A run's nozzle_path, a .npy and a CSV give the same points; a run of two variants needs --variant."""
    path = [[1.0, 1.0, 1.0], [1.05, 1.0, 1.0], [1.1, 1.0, 1.05]]
    np.testing.assert_allclose(load_nozzle_path(_run_json(tmp_path, path)), path)
    np.save(tmp_path / "p.npy", np.array(path))
    np.testing.assert_allclose(load_nozzle_path(tmp_path / "p.npy"), path)
    (tmp_path / "p.csv").write_text("t,x,y,z\n" + "".join(f"{k},{a},{b},{c}\n" for k, (a, b, c) in enumerate(path)))
    np.testing.assert_allclose(load_nozzle_path(tmp_path / "p.csv"), path)
    variants = [{"label": "end 1", "nozzle_path": path}, {"label": "end 2", "nozzle_path": path[:2]}]
    two = _run_json(tmp_path, None, variants)
    with pytest.raises(ValueError, match="--variant"):
        load_nozzle_path(two)
    assert len(load_nozzle_path(two, "end 2")) == 2
    assert len(load_nozzle_path(two, "1")) == 2  # an index counts from 0
    with pytest.raises(ValueError, match=r"its variants: end 1, end 2 \(or their index, 0 to 1\)"):
        load_nozzle_path(two, "2")
    # the recording given for the JSON beside it: said, with the JSON's name
    (tmp_path / "run.rrd").write_bytes(b"RRF2")
    assert _run_json(tmp_path, path) == tmp_path / "run.json"  # a run's JSON beside it
    with pytest.raises(ValueError, match=r"is a rerun recording; name the run's JSON \(written beside it: .*run.json\)"):
        load_nozzle_path(tmp_path / "run.rrd")
    (tmp_path / "notes.rrd").write_text("my notes")  # not a recording, and the JSON beside it is no run's
    (tmp_path / "notes.json").write_text("{}")
    with pytest.raises(ValueError, match=r"is named as a rerun recording; name the run's JSON, or a .npy"):
        load_nozzle_path(tmp_path / "notes.rrd")


def test_cli_export_writes_header_and_rows_atomically(tmp_path, capsys):
    """``robot export`` writes t,x_m,y_m,z_m (one row per set-point, t from 0) within the step limit, and no temp
    file; that CSV given back as --run is refused (it is in m, in the base frame), with the reason."""
    path = [[1.0, 1.0, 1.0]] + [[1.0 + 0.05 * k, 1.0, 1.0 + 0.05 * k] for k in range(1, 31)]
    (tmp_path / "T.json").write_text(json.dumps({"matrix": _rigid().tolist()}))
    out = tmp_path / "sub" / "traj.csv"
    rc = _cli(["robot", "export", "--run", str(_run_json(tmp_path, path)), "--transform", str(tmp_path / "T.json"),
               "--out", str(out)])
    assert rc == 0
    header, rows = _read_csv(out)
    assert header == ["t", "x_m", "y_m", "z_m"]
    assert rows.shape == (31, 4) and rows[0, 0] == 0 and rows[-1, 0] == 30
    assert np.linalg.norm(np.diff(rows[:, 1:], axis=0), axis=1).max() <= MAX_STEP + 1e-12
    np.testing.assert_allclose(rows[:, 1:], base_setpoints(path, Frames(_rigid())), atol=1e-12)
    assert sorted(p.name for p in out.parent.iterdir()) == ["traj.csv"]
    again = tmp_path / "again.csv"
    assert _cli(["robot", "export", "--run", str(out), "--out", str(again)]) == 2 and not again.exists()
    assert f"hemosuction robot export: --run '{out}': its header (t,x_m,y_m,z_m) says metres" in capsys.readouterr().err


def test_cli_export_says_how_many_moves_it_limited(tmp_path, capsys):
    """Moves longer than --max-step are limited, and the command says how many (a path in mm, ten times too long a
    move, was limited without a word): none for the path above, all 30 for the same path ×10, with the hint."""
    path = [[1.0 + 0.05 * k, 1.0, 1.0 + 0.05 * k] for k in range(31)]
    for scale, note in ((1.0, None), (10.0, "30 of the path's 30 moves were longer than --max-step")):
        run_file = _run_json(tmp_path, (np.array(path) * scale).tolist())
        assert _cli(["robot", "export", "--run", str(run_file), "--out", str(tmp_path / f"t{scale:g}.csv")]) == 0
        printed = capsys.readouterr().out
        assert ("note:" not in printed) if note is None else (note in printed and "is this one in mm?" in printed), printed


def test_cli_export_asks_whether_a_point_file_is_in_metres(tmp_path, capsys):
    """A .csv path whose points all lie within 0.5 cm of the origin (a path written in m: read in cm, 100 times too
    small) gets a note; the same path in cm, and a run's JSON (cm by construction) near the origin, get none."""
    path_m = np.array([[0.02 + 0.0005 * k, 0.01, 0.03] for k in range(10)])
    for name, points, asked in (("m.csv", path_m, True), ("cm.csv", path_m * 100, False)):
        (tmp_path / name).write_text("x,y,z\n" + "".join(f"{a},{b},{c}\n" for a, b, c in points))
        assert _cli(["robot", "export", "--run", str(tmp_path / name), "--out", str(tmp_path / f"out-{name}")]) == 0
        printed = capsys.readouterr().out
        assert ("is the path in m?" in printed) == asked, printed
        assert not asked or f"every point of {str(tmp_path / name)!r} lies within 0.04 cm" in printed
    assert _cli(["robot", "export", "--run", str(_run_json(tmp_path, path_m.tolist())), "--out",
                 str(tmp_path / "j.csv")]) == 0
    assert "is the path in m?" not in capsys.readouterr().out


def test_pose_and_path_refusals_name_the_file_as_given(tmp_path):
    """Every refusal of a transform or a nozzle path names the file by the path it was given (one named only its
    base name, another the path, for the same file)."""
    sub = tmp_path / "poses"
    sub.mkdir()
    (sub / "T.json").write_text(json.dumps(np.diag([2.0, 2.0, 2.0, 1.0]).tolist()))
    (sub / "p.csv").write_text("x,y,z\n1,2,3\n1,two,3\n")
    np.save(sub / "p.npy", np.array([[1.0, 2.0, np.nan]]))
    (sub / "r.json").write_text(json.dumps({"nozzle_path": [[1, 2]]}))
    for load, name in ((load_transform, "T.json"), (load_nozzle_path, "p.csv"), (load_nozzle_path, "p.npy"),
                       (load_nozzle_path, "r.json"), (load_nozzle_path, "missing.csv")):
        with pytest.raises(ValueError) as exc:
            load(sub / name)
        assert repr(str(sub / name)) in str(exc.value), str(exc.value)
    for load in (load_transform, load_nozzle_path):  # a folder is named as one (it was "no such file")
        with pytest.raises(ValueError, match=rf"{re.escape(repr(str(sub)))}: is a folder; name a"):
            load(sub)


def test_cli_export_of_an_interrupted_run(tmp_path, capsys):
    """A run stopped in its warm-up has no path, and the refusal says why (it said only 'has no "nozzle_path"'); one
    stopped in its control loop exports the part it ran, with a note saying so. Refusals name the flag."""
    warm = tmp_path / "warm.json"
    warm.write_text(json.dumps({"nozzle_path": None, "variants": [], "interrupted": True,
                                "interruption": {"phase": "warmup", "steps_done": 1}}))
    assert _cli(["robot", "export", "--run", str(warm), "--out", str(tmp_path / "w.csv")]) == 2
    err = capsys.readouterr().err
    assert f"--run {str(warm)!r}: is of a run interrupted in its warm-up, before its first control step" in err
    path = [[1.0 + 0.05 * k, 1.0, 1.0] for k in range(11)]
    run = _run_json(tmp_path, path)
    data = json.loads(run.read_text())
    data.update(interrupted=True, interruption={"phase": "control", "steps_done": 10}, settings={"steps": 300})
    run.write_text(json.dumps(data))
    assert _cli(["robot", "export", "--run", str(run), "--out", str(tmp_path / "c.csv")]) == 0
    assert "note: the run was interrupted after 10 of its 300 control steps" in capsys.readouterr().out
    # Two variants, the second interrupted: the first exports without the note; neither goes without --variant.
    full = [[1.0 + 0.05 * k, 1.0, 1.0] for k in range(301)]
    data.update(nozzle_path=path, variants=[{"label": "end 1", "nozzle_path": full},
                                            {"label": "end 2", "nozzle_path": path}])
    data["interruption"]["variant"] = "end 2"
    run.write_text(json.dumps(data))
    for variant, noted in (("0", False), ("end 1", False), ("end 2", True), ("1", True)):
        assert _cli(["robot", "export", "--run", str(run), "--variant", variant, "--out", str(tmp_path / "v.csv")]) == 0
        assert ("interrupted after 10" in capsys.readouterr().out) == noted, variant
    assert _cli(["robot", "export", "--run", str(run), "--out", str(tmp_path / "v.csv")]) == 2
    assert "holds several variants (end 1, end 2); pick one with --variant" in capsys.readouterr().err


def test_cli_export_point_files_misread_are_refused(tmp_path, capsys):
    """A CSV separated by spaces (every line was taken for a header: "got (0, 3)"), and --variant on a point file
    (ignored without a word)."""
    spaced = tmp_path / "s.csv"
    spaced.write_text("x y z\n1 1 1\n1 1 1.05\n")
    (tmp_path / "one.csv").write_text("0.4 0.4 0.4\n")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "render.json").write_text('{"camera": {}, "variants": 1}')  # a render's: it raised TypeError
    plain = tmp_path / "p.csv"
    plain.write_text("1,1,1\n1,1,1.05\n")
    for args, message in ((["--run", str(spaced)], "no row of comma-separated numbers"),
                          (["--run", str(tmp_path / "one.csv")], "are they separated by spaces, tabs or semicolons?"),
                          (["--run", str(tmp_path / "r" / "render.json")], "is not a run summary"),
                          (["--run", str(plain), "--variant", "1"], "--variant picks one of a run's JSON variants")):
        assert _cli(["robot", "export", *args, "--out", str(tmp_path / "o.csv")]) == 2
        assert message in capsys.readouterr().err


def test_cli_export_refuses_a_non_rigid_transform(tmp_path, capsys):
    """A scaled transform is exit 2 with the problem on stderr and no output file."""
    (tmp_path / "T.json").write_text(json.dumps(np.diag([2.0, 2.0, 2.0, 1.0]).tolist()))
    out = tmp_path / "traj.csv"
    rc = _cli(["robot", "export", "--run", str(_run_json(tmp_path, [[1, 1, 1], [1, 1, 2]])), "--transform",
               str(tmp_path / "T.json"), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "not orthonormal" in err and "T.json" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_export_refuses_to_write_over_its_own_input(tmp_path, capsys):
    """``--out`` naming the run or the transform it reads (also through a link) is exit 2 before anything is written:
    the run's JSON was replaced by the set-points' CSV."""
    run_file = _run_json(tmp_path, [[1, 1, 1], [1, 1, 1.05]])
    (tmp_path / "T.json").write_text(json.dumps({"matrix": _rigid().tolist()}))
    (tmp_path / "link.csv").symlink_to(run_file)
    (tmp_path / "tlink.csv").symlink_to(tmp_path / "T.json")
    points = tmp_path / "p.csv"
    points.write_text("x,y,z\n1,1,1\n1,1,1.05\n")
    kept = run_file.read_text(), points.read_text()
    for run, out, flag in ((run_file, tmp_path / "link.csv", "--run"), (run_file, tmp_path / "tlink.csv",
                           "--transform"), (points, points, "--run")):
        rc = _cli(["robot", "export", "--run", str(run), "--transform", str(tmp_path / "T.json"), "--out", str(out)])
        assert rc == 2 and f"is the file {flag} reads" in capsys.readouterr().err
    # named .csv only: the run's JSON given as --out is refused by its name (a CSV went over a stage so)
    for out in (run_file, tmp_path / "cavity.usda"):
        assert _cli(["robot", "export", "--run", str(run_file), "--out", str(out)]) == 2
        assert f"--out {out}: the output is named .csv" in capsys.readouterr().err
    assert (run_file.read_text(), points.read_text()) == kept and json.loads((tmp_path / "T.json").read_text())
    assert not (tmp_path / "cavity.usda").exists()


def test_cli_follow_closed_loop_replans_while_the_robot_lags(tmp_path):
    """``robot follow`` (tiny settings): a row per step, tip steps ≤ γs, the tip trails its target, JSON has f(t)."""
    out = tmp_path / "follow.csv"
    common = ["--scene", "case1", "--warmup", "20", "--steps", "5", "--iterations", "2", "--horizon", "3",
              "--start-samples", "0", "--lag", "0.02", "--device", "cpu"]
    assert _cli(["robot", "follow", *common, "--out", str(out)]) == 0
    header, rows = _read_csv(out)
    assert header[0] == "step" and rows.shape[0] == 5
    col = {name: k for k, name in enumerate(header)}
    tips = rows[:, [col["tip_x_m"], col["tip_y_m"], col["tip_z_m"]]]
    targets = rows[:, [col["target_x_cm"], col["target_y_cm"], col["target_z_cm"]]]
    tips_scene = rows[:, [col["tip_scene_x_cm"], col["tip_scene_y_cm"], col["tip_scene_z_cm"]]]
    np.testing.assert_allclose(tips_scene * 0.01, tips, atol=1e-12)  # identity frames: the same point, in m
    assert np.linalg.norm(np.diff(tips, axis=0), axis=1).max() <= MAX_STEP + 1e-12
    assert np.linalg.norm(targets - tips_scene, axis=1).min() > 0  # it lags behind its target
    assert np.all(np.isfinite(rows))

    summary_path = tmp_path / "follow.json"
    assert _cli(["robot", "follow", *common, "--out", str(summary_path)]) == 0
    summary = json.loads(summary_path.read_text())
    assert len(summary["remaining"]) == 6 and summary["remaining"][0] == 1.0
    assert summary["tracking_error_cm"]["max"] > 0 and "residual" in summary


def test_cli_export_says_where_a_start_off_the_path_reaches_it(tmp_path, capsys):
    """``--start 5 1 2`` (cm for m) was taken without a word, and the set-points stayed metres from the path: a start
    off the path says how far it is and when the set-points reach the path (or that they do not), and one farther than
    a cavity asks about the units; a start on the path says nothing."""
    path = [[1.0 + 0.05 * k, 1.0, 1.0] for k in range(31)]  # cm: the first point is (0.01, 0.01, 0.01) m
    run_file = _run_json(tmp_path, path)
    for start, said in (((0.01, 0.01, 0.01), None),
                        ((0.0125, 0.01, 0.01), "--start lies 0.0025 m from the path's first point in the base "
                                               "frame; the set-points reach the path at step"),
                        ((5.0, 1.0, 2.0), "the set-points do not reach the path in its 30 steps (--start is in m: "
                                          "is it in cm or mm?)")):
        assert _cli(["robot", "export", "--run", str(run_file), "--start", *map(str, start), "--out",
                     str(tmp_path / "t.csv")]) == 0
        printed = capsys.readouterr().out
        assert ("--start lies" not in printed) if said is None else (said in printed), printed


def test_robot_follows_table_is_no_nozzle_path(tmp_path):
    """``robot follow``'s per-step CSV given as --run is refused as that table (it was said to be export's)."""
    from hemosuction.tools.robot import FollowResult

    table = tmp_path / "follow.csv"
    table.write_text(",".join(FollowResult.HEADER) + "\n" + ",".join(["0"] * len(FollowResult.HEADER)) + "\n")
    with pytest.raises(ValueError, match="says metres, as the per-step table that 'robot follow' writes"):
        load_nozzle_path(table, name="--run")
