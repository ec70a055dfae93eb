"""``hemosuction run``: every policy end to end, the recording, the JSON summary, the USD points, usage errors and
atomic outputs. Runs in-process on the built-in scenes with tiny settings (the kernels compile once)."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from hemosuction.mpc import POLICY_NAMES
from hemosuction.scenes.geometry import vec_text
from hemosuction.tools import presets
from hemosuction.tools.cli import main

WARMUP, STEPS = 30, 10
TINY = ["--warmup", str(WARMUP), "--steps", str(STEPS), "--horizon", "3", "--iterations", "2",
        "--start-samples", "2", "--lookahead", "3", "--device", "cpu"]

DOCUMENTED_KEYS = {
    "scene", "policy", "preset", "settings", "not_paper_settings", "params", "flags", "seed", "device", "versions",
    "residual", "tau50", "tau90", "tau60", "path_length", "path_length_xz", "remaining", "nozzle_path",
    "blood_at_t0", "start", "variants", "interrupted", "interruption", "warnings", "wall_time", "outputs", "walls",
    "wall_grid",
}


def run(*argv) -> int:
    return main(["run", *TINY, *map(str, argv)])


def rrd_steps(path) -> dict:
    """Entity path → the ``step`` values of its rows (empty for static entities)."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(path).store().stream():
        rows = out.setdefault(chunk.entity_path.strip("/"), [])
        batch = chunk.to_record_batch()
        if "step" in batch.schema.names:
            rows.extend(batch.column("step").to_pylist())
    return out


@pytest.fixture(scope="module")
def mpc_run(tmp_path_factory):
    """One small MPC run on case1 with every output."""
    out = tmp_path_factory.mktemp("mpc")
    paths = {"rrd": out / "rec" / "case1.rrd", "json": out / "case1.json", "usd": out / "case1.usda"}
    code = run("--scene", "case1", "--policy", "mpc", "--seed", "3", "--rrd", paths["rrd"], "--json", paths["json"],
               "--usd", paths["usd"])
    assert code == 0
    return paths, json.loads(paths["json"].read_text())


@pytest.mark.parametrize("policy", POLICY_NAMES)
def test_every_policy_runs_end_to_end(policy, tmp_path):
    """Each policy runs through the CLI on case1, reports a curve of steps + 1 values from 1 and keeps the step
    limit on every executed step."""
    path = tmp_path / "s.json"
    assert run("--policy", policy, "--json", path) == 0
    s = json.loads(path.read_text())
    assert s["policy"] == policy and len(s["remaining"]) == STEPS + 1
    assert s["remaining"][0] == 1.0 and s["residual"] >= 0.0  # f may exceed 1: the bleed goes on
    assert len(s["nozzle_path"]) == STEPS + 1
    steps = np.abs(np.diff(np.asarray(s["nozzle_path"]), axis=0))
    assert np.all(steps <= 0.05 + 1e-6)
    decisions = s["variants"][0]["decisions"]
    if policy == "mpc-global":  # its looks are in the JSON, the one at t0 first (it weighs the sweeps there)
        assert decisions and decisions[0]["step"] == 0 and "kinds" in decisions[0]
        assert decisions[0]["go"] == (s["start"]["choice"] != "algorithm 3")
    else:
        assert decisions == []


def test_two_flow_ends_are_averaged(tmp_path):
    """fixed-end on case2 runs once per flow end and reports their average at the top level."""
    path = tmp_path / "s.json"
    assert run("--scene", "case2", "--policy", "fixed-end", "--json", path, "--rrd", tmp_path / "r.rrd") == 0
    s = json.loads(path.read_text())
    assert len(s["variants"]) == 2 and s["nozzle_path"] is None
    assert s["residual"] == pytest.approx(np.mean([v["residual"] for v in s["variants"]]))
    np.testing.assert_allclose(s["remaining"], np.mean([v["remaining"] for v in s["variants"]], axis=0))
    steps = rrd_steps(tmp_path / "r.rrd")
    for v in ("fixed-end-1", "fixed-end-2"):
        assert sorted(steps[f"world/{v}/particles"]) == list(range(WARMUP + STEPS))
        assert sorted(steps[f"plots/remaining/{v}"]) == list(range(WARMUP, WARMUP + STEPS))


def test_recording_holds_the_entities_and_one_frame_per_step(mpc_run):
    """The .rrd has the scene, particles, tool, plan, path and the three series, one particle frame per step."""
    from rerun.chunk import RrdReader

    paths, _ = mpc_run
    steps = rrd_steps(paths["rrd"])
    for entity in ("world", "world/tissue", "world/domain", "world/particles", "world/nozzle", "world/tool",
                   "world/plan", "world/path", "plots/remaining", "plots/loss", "plots/grad_norm"):
        assert entity in steps, entity
    every = list(range(WARMUP + STEPS))
    control = list(range(WARMUP, WARMUP + STEPS))
    assert sorted(steps["world/particles"]) == every
    assert sorted(steps["world/nozzle"]) == every
    assert sorted(steps["plots/remaining"]) == control
    assert sorted(steps["plots/loss"]) == control
    assert sorted(steps["world/plan"]) == control
    assert RrdReader(paths["rrd"]).blueprints(), "no default blueprint"


def test_json_has_the_documented_keys(mpc_run):
    """The summary has every documented key, every parameter set and the versions."""
    _, s = mpc_run
    assert DOCUMENTED_KEYS <= set(s)
    assert {"sim", "suction", "mpc"} == set(s["params"])
    assert s["params"]["mpc"]["iterations"] == 2 and s["params"]["mpc"]["horizon"] == 3
    assert s["params"]["sim"]["dt"] == 0.01 and s["params"]["suction"]["y_goal"] == 9.0
    assert s["settings"]["start_samples"] == 2 and s["seed"] == 3
    assert {"hemosuction", "warp", "numpy", "usd-core", "rerun-sdk"} <= set(s["versions"])
    assert len(s["start"]["candidates"]) == 2 and len(s["variants"][0]["losses"]) == STEPS
    assert s["not_paper_settings"]["iterations"] == {"value": 2, "paper": 21}
    assert s["warnings"] and "--iterations 2 (paper 21)" in s["warnings"][0]
    assert s["walls"] == "sdf" and s["params"]["sim"]["walls"] == "auto"
    assert s["wall_grid"]["cell"] == 0.05 and len(s["wall_grid"]["dims"]) == 3 and s["wall_grid"]["build_seconds"] >= 0


def test_unreached_taus_are_null(tmp_path):
    """A τ the curve never reaches is written as JSON null, not as a number."""
    path = tmp_path / "s.json"
    assert run("--policy", "fixed-end", "--json", path) == 0
    s = json.loads(path.read_text())
    assert min(s["remaining"]) > 0.1 and s["tau90"] is None
    assert '"tau90": null' in path.read_text()


def test_same_seed_gives_the_same_metrics(mpc_run, tmp_path):
    """Rerunning with the same --seed reproduces the metrics, the curve and the start exactly."""
    _, first = mpc_run
    path = tmp_path / "again.json"
    assert run("--policy", "mpc", "--seed", "3", "--json", path) == 0
    again = json.loads(path.read_text())
    for key in ("residual", "tau50", "tau90", "tau60", "path_length", "remaining", "nozzle_path", "start"):
        assert again[key] == first[key], key


def test_step_block_runs_the_same_episode(mpc_run, tmp_path):
    """--step-block (each step one launch a world, forward and backward) runs the episode of the staged step: on the
    CPU the same start and curve, the nozzle within float rounding of its path; the JSON records it."""
    _, first = mpc_run
    path = tmp_path / "block.json"
    assert run("--policy", "mpc", "--seed", "3", "--json", path, "--step-block", "32") == 0
    block = json.loads(path.read_text())
    assert block["params"]["sim"]["step_block"] == 32 and first["params"]["sim"]["step_block"] == 0
    assert block["remaining"] == first["remaining"] and block["start"] == first["start"]
    np.testing.assert_allclose(block["nozzle_path"], first["nozzle_path"], atol=1e-3)


def test_step_block_with_observe_is_refused(tmp_path, capsys):
    assert run("--step-block", "32", "--observe", "twin", "--json", tmp_path / "x.json") == 2
    err = capsys.readouterr().err
    assert "--step-block 32" in err and "--observe" in err and not (tmp_path / "x.json").exists()


def test_usd_points_have_one_sample_per_step(mpc_run):
    """The USD file opens with pxr: Points with one time sample per step, 100 per second, cm, y up."""
    from pxr import Usd, UsdGeom

    paths, s = mpc_run
    stage = Usd.Stage.Open(str(paths["usd"]))
    assert stage.GetTimeCodesPerSecond() == 100
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    points = UsdGeom.Points(stage.GetPrimAtPath("/World/Blood"))
    times = points.GetPointsAttr().GetTimeSamples()
    assert times == [float(t) for t in range(WARMUP + STEPS)]
    last = np.asarray(points.GetPointsAttr().Get(times[-1]))
    assert last.shape[1] == 3 and 0 < len(last) <= s["variants"][0]["emitted"]
    assert stage.GetPrimAtPath("/World/Tissue").IsA(UsdGeom.Mesh)


@pytest.mark.parametrize("flag,value", [
    ("--steps", "0"), ("--steps", "-5"), ("--warmup", "-1"), ("--iterations", "nan"), ("--horizon", "0"),
    ("--lookahead", "0"), ("--start-samples", "-2"), ("--seed", "-1"), ("--iterations", "2.5"), ("--serve", "0"),
    ("--steps", "1e12"), ("--step-block", "-1"), ("--step-block", "1025"),
])
def test_bad_numbers_are_usage_errors(flag, value, capsys):
    """A bad number exits with status 2 and a message that names the flag, without a traceback."""
    with pytest.raises(SystemExit) as exc:
        main(["run", flag, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err


def test_bad_scene_is_a_clean_error(tmp_path, capsys):
    """A scene that does not exist prints the loader's message and exits 2."""
    assert run("--scene", tmp_path / "missing.usda", "--json", tmp_path / "s.json") == 2
    err = capsys.readouterr().err
    assert "missing.usda" in err and "Traceback" not in err
    assert not (tmp_path / "s.json").exists()


def test_unknown_device_is_a_clean_error(tmp_path, capsys):
    """--device naming a device that does not exist exits 2 and says which devices there are."""
    assert main(["run", "--device", "nosuch:7", "--json", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err
    assert "--device" in err and "cpu" in err


def test_connect_without_a_viewer_is_a_clean_error(tmp_path, capsys):
    """--connect to a port where no viewer listens fails at once, naming the flag."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert run("--connect", f"127.0.0.1:{port}", "--json", tmp_path / "s.json") == 2
    assert "--connect" in capsys.readouterr().err


def test_connect_streams_to_a_listening_viewer(tmp_path):
    """--connect host:port streams to a rerun gRPC server that listens there (here one served in-process)."""
    import uuid

    import rerun as rr

    from hemosuction.tools.viewer import grpc_url

    assert grpc_url("9876") == grpc_url("127.0.0.1:9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert grpc_url("host") == "rerun+http://host:9876/proxy"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = rr.RecordingStream("viewer", recording_id=uuid.uuid4())
    server.serve_grpc(grpc_port=port)
    try:
        assert run("--policy", "fixed-middle", "--connect", f"127.0.0.1:{port}", "--json", tmp_path / "s.json") == 0
    finally:
        server.disconnect()
    assert json.loads((tmp_path / "s.json").read_text())["flags"]["connect"] == f"127.0.0.1:{port}"


def test_serve_serves_the_stream_while_it_waits(tmp_path, monkeypatch):
    """--serve listens on its port until the wait ends (Ctrl-C), then the recording is written."""
    from hemosuction.tools import run_cli

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    seen = []

    def wait(url):
        seen.append(url)
        socket.create_connection(("127.0.0.1", port), timeout=5).close()  # raises if nothing listens

    monkeypatch.setattr(run_cli, "wait_while_serving", wait)
    assert run("--policy", "fixed-middle", "--serve", port, "--rrd", tmp_path / "r.rrd") == 0
    assert seen == [f"rerun+http://127.0.0.1:{port}/proxy"]
    assert sorted(rrd_steps(tmp_path / "r.rrd")["world/particles"]) == list(range(WARMUP + STEPS))


def test_failed_run_leaves_no_partial_output(tmp_path, monkeypatch):
    """A run that fails mid-episode leaves no file under any final name and no temporary behind; an older file
    under the final name stays as it was."""
    from hemosuction.mpc import Episode

    real = Episode.run_policy

    def failing(self, policy, *, observer=None, **kwargs):
        def boom(record):
            observer(record)
            if record.step == WARMUP + 4:
                raise RuntimeError("simulated failure")
        return real(self, policy, observer=boom, **kwargs)

    monkeypatch.setattr(Episode, "run_policy", failing)
    old = ('{"scene": {"name": "case1"}, "policy": "mpc", "remaining": [1.0], "versions": {"hemosuction": '
           '"0.1.0"}}\n')  # an earlier run's
    (tmp_path / "s.json").write_text(old)
    with pytest.raises(RuntimeError, match="simulated failure"):
        run("--policy", "fixed-middle", "--rrd", tmp_path / "r.rrd", "--usd", tmp_path / "p.usda",
            "--json", tmp_path / "s.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]
    assert (tmp_path / "s.json").read_text() == old


def test_quick_preset_prints_what_differs(tmp_path, capsys):
    """The quick preset names each setting that is not the paper's; explicit flags win over a preset; a baseline
    run names only the episode settings it uses."""
    assert presets.differences(presets.PRESETS["paper"]) == {}
    q = presets.PRESETS["quick"]
    line = presets.describe_differences(q)
    assert presets.differences(q)
    for name in presets.differences(q):
        assert f"{presets.flag(name)} {q[name]} (paper {presets.PAPER[name]})" in line
    quick = presets.resolve("quick", {"iterations": None, "lookahead": 7})
    assert quick["lookahead"] == 7 and quick["iterations"] == q["iterations"]
    code = main(["run", "--preset", "quick", "--policy", "fixed-middle", "--warmup", "20", "--steps", "3",
                 "--device", "cpu", "--json", str(tmp_path / "s.json")])
    assert code == 0
    out = capsys.readouterr().out
    assert "--warmup 20 (paper 200), --steps 3 (paper 300)" in out and "--iterations" not in out


def test_init_from_an_observation_seeds_the_cavity(tmp_path):
    """``--init-from OBS.npz`` starts from the particles a camera saw: they are the blood at t0 (no warm-up), and a
    bad observation file is a usage error naming the flag."""
    from hemosuction.scenes import resolve
    from hemosuction.scenes.observation import Camera, from_observation, save_observation

    scene = resolve("case1")
    w, h = 80, 64
    camera = Camera.looking_down((5.0, 30.0, 4.1), w, h, fx=230.0)
    v, u = np.mgrid[0:h, 0:w]
    d = camera.ray_directions(u, v)
    p = camera.center + ((1.0 - camera.center[1]) / d[..., 1])[..., None] * d
    mask = (p[..., 0] > 1.0) & (p[..., 0] < 8.0) & (p[..., 2] > 0.7) & (p[..., 2] < 2.6)
    depth = np.where(mask, 1.0, np.nan)
    obs = tmp_path / "obs.npz"
    save_observation(obs, mask, depth, camera)
    expected = len(from_observation(mask, depth, camera, scene))
    assert expected > 10
    out = tmp_path / "seeded.json"
    assert main(["run", "--policy", "fixed-middle", "--steps", "3", "--init-from", str(obs), "--json", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["settings"]["warmup"] == 0
    assert summary["blood_at_t0"] == expected
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    assert main(["run", "--policy", "fixed-middle", "--steps", "3", "--init-from", str(bad),
                 "--json", str(tmp_path / "bad.json")]) == 2
    assert not (tmp_path / "bad.json").exists()


# ----------------------------------------------------------------------------------------------------------
# Output paths, interruptions, and what a run says about itself
# ----------------------------------------------------------------------------------------------------------

def _no_simulation(monkeypatch):
    """Fail the test if the run gets as far as simulating."""
    from hemosuction.mpc import Episode

    def refuse(*args, **kwargs):
        raise AssertionError("the run started simulating before its outputs were checked")

    monkeypatch.setattr(Episode, "warm_up", refuse)


@pytest.mark.parametrize("case", ["missing root", "parent is a file", "a folder", "a folder for the recording", "a device", "under a device",
                                  "no name", "nul byte", "a usdz package", "not a USD suffix", "in /proc",
                                  "a folder in /proc"])
def test_bad_output_paths_exit_2_before_simulating_and_leave_no_folders(case, tmp_path, monkeypatch, capsys):
    """Each unwritable output path is a usage error naming the flag and the path, before any simulation; folders
    created for the other outputs are removed again."""
    (tmp_path / "file.txt").write_text("x")
    flag, path, words = {
        "missing root": ("--json", "/proc/nope/x.json", "cannot create the folder /proc/nope"),
        "parent is a file": ("--json", tmp_path / "file.txt" / "x.json", "is a file, not a folder"),
        "a folder": ("--json", tmp_path, "is a folder"),
        "a folder for the recording": ("--rrd", tmp_path, "is a folder"),  # it said "a recording is named .rrd"
        "a device": ("--json", "/dev/null", "not a regular file"),
        "under a device": ("--rrd", "/dev/null/r.rrd", "is a file, not a folder"),
        "no name": ("--rrd", tmp_path / "..", "names no file"),
        "nul byte": ("--usd", f"{tmp_path}/a\0b.usda", "--usd"),
        # USD cannot write a .usdz layer: it failed after the whole episode, with a traceback and no JSON.
        "a usdz package": ("--usd", tmp_path / "p.usdz", "the suffix picks the format: .usda, .usdc, .usd (.usdz is"),
        "not a USD suffix": ("--usd", tmp_path / "p.txt", "the suffix picks the format: .usda, .usdc, .usd"),
        # /proc exists and takes no file: it said "No such file or directory" of a folder that is there
        "in /proc": ("--json", "/proc/x.json", "cannot write in /proc: /proc takes no new files or folders (a virtual"),
        "a folder in /proc": ("--json", "/proc/sub/x.json", "cannot create the folder /proc/sub: /proc takes no new"),
    }[case]
    _no_simulation(monkeypatch)
    others = ["--rrd", tmp_path / "new" / "deep" / "r.rrd"] if flag != "--rrd" else ["--json", tmp_path / "n" / "s.json"]
    assert run("--policy", "fixed-middle", *others, flag, path) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"hemosuction run: {flag} ") and words in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]


def _signal_at(monkeypatch, name: str, step: int, signals=(2,)):
    """Make ``mpc.Episode.<name>`` (``warm_up`` or ``run_policy``) send the process the given signals right after
    simulation step ``step``."""
    import os

    from hemosuction.mpc import Episode

    real = getattr(Episode, name)

    def wrapped(self, *args, observer=None, **kwargs):
        def send(record):
            if observer is not None:
                observer(record)
            if record.step == step:
                for sig in signals:
                    os.kill(os.getpid(), sig)
        return real(self, *args, observer=send, **kwargs)

    monkeypatch.setattr(Episode, name, wrapped)


def test_interrupt_in_control_keeps_the_recording_and_the_metrics_so_far(tmp_path, monkeypatch):
    """A SIGINT during control ends the run after that step: exit 130, the .rrd with every step done, the JSON
    with interrupted = true and the metrics of the steps done; no temporaries left."""
    import signal as signals

    _signal_at(monkeypatch, "run_policy", WARMUP + 3, (signals.SIGINT,))
    out = tmp_path / "o"
    assert run("--policy", "fixed-middle", "--rrd", out / "r.rrd", "--usd", out / "p.usda") == 130
    summary = json.loads((out / "r.json").read_text())
    assert summary["interrupted"] is True
    assert summary["interruption"] == {"phase": "control", "steps_done": 4, "variant": "fixed-middle",
                                       "signal": "SIGINT", "variants_done": 0}
    assert len(summary["remaining"]) == 5 and summary["residual"] == pytest.approx(summary["remaining"][-1])
    assert sorted(rrd_steps(out / "r.rrd")["world/particles"]) == list(range(WARMUP + 4))
    assert sorted(p.name for p in out.iterdir()) == ["p.usda", "r.json", "r.rrd"]


def test_ctrl_c_while_the_fill_is_watched_says_the_fill_was_not(tmp_path, monkeypatch):
    """A SIGINT in the twin's warm-up while --fill-window watches it: exit 130, and the JSON's fill says it was not
    watched and why (it read {}, as if no window had been asked for)."""
    import signal as signals

    _signal_at(monkeypatch, "warm_up", 25, (signals.SIGINT,))
    out = tmp_path / "fill.json"
    assert run("--observe", "twin", "--identify", "--fill-window", "10", "--json", out) == 130
    summary = json.loads(out.read_text())
    assert summary["interruption"]["phase"] == "warmup"
    assert summary["observe"]["fill"] == {"steps": 10, "skipped": "the run was interrupted before t0"}


def test_sigterm_in_the_warmup_writes_what_was_done(tmp_path, monkeypatch):
    """A SIGTERM during the warm-up of a two-variant baseline stops it there: exit 143 (SIGTERM's, where Ctrl-C's is
    130), no metrics (null), the recording of the warm-up so far in both variants' subtrees."""
    import signal as signals

    _signal_at(monkeypatch, "warm_up", 9, (signals.SIGTERM,))
    assert run("--scene", "case2", "--policy", "fixed-end", "--rrd", tmp_path / "r.rrd") == 143
    summary = json.loads((tmp_path / "r.json").read_text())
    assert summary["interruption"]["phase"] == "warmup" and summary["interruption"]["steps_done"] == 10
    assert summary["interruption"]["signal"] == "SIGTERM"
    assert summary["residual"] is None and summary["variants"] == [] and summary["remaining"] == []
    assert summary["blood_at_t0"] is None  # t0 never came (it read 0)
    steps = rrd_steps(tmp_path / "r.rrd")
    assert sorted(steps["world/fixed-end-1/particles"]) == sorted(steps["world/fixed-end-2/particles"]) == list(
        range(10))


def test_the_exit_status_names_the_signal_that_stopped_the_command(tmp_path, monkeypatch):
    """Ctrl-C first: 130, also when a SIGTERM follows it (the second signal aborts); SIGTERM first: 143, as shells
    report a process that SIGTERM ended (a scheduler's kill at a job's time limit read as a Ctrl-C)."""
    import signal as signals

    _signal_at(monkeypatch, "run_policy", WARMUP + 2, (signals.SIGINT, signals.SIGTERM))
    assert run("--policy", "fixed-middle", "--json", tmp_path / "a.json") == 130
    monkeypatch.undo()
    _signal_at(monkeypatch, "run_policy", WARMUP + 2, (signals.SIGTERM, signals.SIGINT))
    assert run("--policy", "fixed-middle", "--json", tmp_path / "b.json") == 143
    monkeypatch.undo()
    _signal_at(monkeypatch, "run_policy", WARMUP + 2, (signals.SIGINT,))  # a fresh command forgets the last one's
    assert run("--policy", "fixed-middle", "--json", tmp_path / "c.json") == 130


def test_a_second_signal_aborts_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    """Two Ctrl-C in a row abort at once: exit 130, no output, no temporaries, no folder made for the outputs."""
    import signal as signals

    _signal_at(monkeypatch, "run_policy", WARMUP + 2, (signals.SIGINT, signals.SIGINT))
    assert run("--policy", "fixed-middle", "--rrd", tmp_path / "new" / "r.rrd") == 130
    assert "aborted; no output was written" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_end_to_emit_without_its_path_says_it_walks_a_straight_line(tmp_path, capsys):
    """case1 without its endToEmitPath curve: end-to-emit walks straight from the flow end to the fixed-emission
    point, and the run says so (console and JSON)."""
    from pxr import Usd

    from hemosuction.scenes import builtin_path

    scene = tmp_path / "no_path.usda"
    scene.write_text(builtin_path("case1").read_text())  # a copy: an edit of the built-in's layer would outlive the test
    stage = Usd.Stage.Open(str(scene))
    paths = [p.GetPath() for p in stage.Traverse() if p.GetAttribute("hemosuction:role").Get() == "endToEmitPath"]
    assert paths
    for path in paths:
        stage.RemovePrim(path)
    stage.GetRootLayer().Save()
    out = tmp_path / "s.json"
    assert run("--scene", scene, "--policy", "end-to-emit", "--json", out) == 0
    text = "the scene has no endToEmitPath: end-to-emit walks straight from each flowEnd"
    assert text in capsys.readouterr().out
    assert any(text in w for w in json.loads(out.read_text())["warnings"])
    assert run("--policy", "end-to-emit", "--json", out) == 0  # case1 itself has the path: no such warning
    assert not any("endToEmitPath" in w for w in json.loads(out.read_text())["warnings"])


def test_a_baseline_without_its_landmark_is_refused_before_the_walls_are_built(tmp_path, monkeypatch, capsys):
    """case1 without its flowMiddle: fixed-middle is refused with the reason, exit 2, before the wall grid is
    sampled (a user's cavity waited seconds for it) and with nothing written."""
    from pxr import Usd

    from hemosuction.pbf import Model
    from hemosuction.scenes import builtin_path

    scene = tmp_path / "no_middle.usda"
    scene.write_text(builtin_path("case1").read_text())
    stage = Usd.Stage.Open(str(scene))
    for prim in [p for p in stage.Traverse() if p.GetAttribute("hemosuction:role").Get() == "flowMiddle"]:
        stage.RemovePrim(prim.GetPath())
    stage.GetRootLayer().Save()

    def refuse(*args, **kwargs):
        raise AssertionError("the model was built before the policy was checked")

    monkeypatch.setattr(Model, "from_scene", refuse)
    out = tmp_path / "s.json"
    assert run("--scene", scene, "--policy", "fixed-middle", "--json", out) == 2
    assert "scene 'no_middle' has no flowMiddle landmark, which policy 'fixed-middle' needs" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("command", [
    ["render", "--policy", "fixed-end", "--out", "{out}"],
    ["bench", "policy", "--policies", "fixed-emission", "fixed-end", "--warmup", "5", "--steps", "2"],
    ["experiment", "twin", "--policy", "fixed-end", "--out", "{out}", "--warmup", "5", "--steps", "2"],
    ["experiment", "table", "--policies", "fixed-end", "--out", "{out}", "--warmup", "5", "--steps", "2"],
])
def test_every_command_refuses_a_baseline_without_its_landmark_in_one_line(command, tmp_path, monkeypatch, capsys):
    """The built-in "cavity" has no flowEnd: each command names the reason, exits 2 and leaves no folder (render and
    bench policy were a traceback; twin refused only after writing its config)."""
    from hemosuction.pbf import Model

    def refuse(*args, **kwargs):
        raise AssertionError("the model was built before the policy was checked")

    monkeypatch.setattr(Model, "from_scene", refuse)
    out = tmp_path / "out"
    argv = [a.format(out=out) for a in command] + ["--scene", "cavity"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "scene 'cavity' has no flowEnd landmark, which policy 'fixed-end' needs" in err
    assert "Traceback" not in err
    assert not out.exists()


def test_residual_above_100_percent_is_explained(tmp_path, capsys):
    """When the bleed outpaces the suction the summary says so, in the JSON and on the terminal."""
    path = tmp_path / "s.json"
    assert run("--policy", "fixed-end", "--json", path) == 0  # far from the bleed, for 10 steps
    summary = json.loads(path.read_text())
    assert summary["residual"] > 1.0
    note = [w for w in summary["warnings"] if "residual above 100 %" in w]
    assert note and "bleed added blood faster than the suction removed it" in note[0]
    assert "residual above 100 %" in capsys.readouterr().out


def test_a_run_with_no_blood_at_t0_is_not_scored(tmp_path, monkeypatch, capsys):
    """A cavity that holds no blood when the suction starts (a stage in the wrong units can lose it all): f(t) is
    not defined, and its zeros would read as a perfect residual of 0 %. The run writes its outputs but says it was
    not scored and exits 1, as an experiment's run does."""
    import warp as wp
    from hemosuction.mpc import Episode

    warm_up = Episode.warm_up

    def nothing_left(self, *args, **kwargs):  # every particle removed at t0
        state = warm_up(self, *args, **kwargs)
        status = state.particle_status.numpy()
        state.particle_status.assign(np.where(status == 1, 2, status).astype(np.int32))
        wp.synchronize()
        return state

    monkeypatch.setattr(Episode, "warm_up", nothing_left)
    path = tmp_path / "s.json"
    assert run("--policy", "fixed-middle", "--json", path) == 1
    out = capsys.readouterr().out
    assert "case1 / fixed-middle: not scored: no blood below y_goal at t0 (after the warm-up of" in out
    assert "residual 0.0 %" not in out
    summary = json.loads(path.read_text())
    assert summary["blood_at_t0"] == 0 and summary["variants"][0]["blood_at_t0"] == 0
    for key in ("residual", "tau50", "tau90", "tau60"):  # null, not a perfect score
        assert summary[key] is None and summary["variants"][0][key] is None


def test_a_cpu_run_prints_no_cuda_driver_warning(tmp_path):
    """On a machine without a GPU, a run on the CPU does not print Warp's CUDA-driver warning."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "hemosuction.tools.cli", "run", *TINY, "--policy", "fixed-middle",
                           "--json", str(tmp_path / "s.json")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "CUDA driver" not in proc.stderr and "CUDA driver" not in proc.stdout


def test_interrupt_in_the_second_variant_reports_the_first_in_full(tmp_path, monkeypatch):
    """Stopped during the second of two variants (fixed-end on case2), the summary holds the first variant whole
    and the second as far as it got; the top level is the first variant's (the one that ran to the end)."""
    import os
    import signal as signals

    from hemosuction.mpc import Episode

    real = Episode.run_policy
    calls = []

    def second_variant_stopped(self, policy, *, observer=None, **kwargs):
        calls.append(policy)

        def send(record):
            observer(record)
            if len(calls) == 2 and record.step == WARMUP + 4:
                os.kill(os.getpid(), signals.SIGINT)
        return real(self, policy, observer=send, **kwargs)

    monkeypatch.setattr(Episode, "run_policy", second_variant_stopped)
    assert run("--scene", "case2", "--policy", "fixed-end", "--json", tmp_path / "s.json") == 130
    summary = json.loads((tmp_path / "s.json").read_text())
    first, second = summary["variants"]
    assert summary["interruption"]["variant"] == "fixed-end-2" and summary["interruption"]["variants_done"] == 1
    assert not first["interrupted"] and len(first["remaining"]) == STEPS + 1
    assert second["interrupted"] and len(second["remaining"]) == 6
    assert summary["residual"] == first["residual"] and summary["remaining"] == first["remaining"]


def test_a_ctrl_c_no_command_handles_is_one_line_and_130(monkeypatch, capsys):
    """A KeyboardInterrupt outside a command's own handling (e.g. during start-up) ends in exit 130 and one line, not
    a traceback."""
    from hemosuction.tools import scene_cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(scene_cli, "_list", interrupted)
    assert main(["scene", "list"]) == 130
    err = capsys.readouterr().err
    assert err == "hemosuction: interrupted\n"


def test_a_closed_pipe_on_stdout_is_quiet(tmp_path):
    """`hemosuction … | head` that stops reading: the command goes on without printing, without a traceback, and
    writes its outputs whole (a new user's `benchmark run … | head -1` had lost its summary)."""
    import subprocess
    import sys

    for argv, output in ((["scene", "show", "case1"], None),
                         (["run", *TINY, "--policy", "fixed-middle", "--json", str(tmp_path / "s.json")],
                          tmp_path / "s.json")):
        proc = subprocess.Popen([sys.executable, "-m", "hemosuction.tools.cli", *argv], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        proc.stdout.close()  # nobody reads: the first print meets a broken pipe
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=300) == 0 and "Traceback" not in err and "BrokenPipe" not in err, err
        assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]
        if output is not None:
            assert json.loads(output.read_text())["policy"] == "fixed-middle"


@pytest.mark.parametrize("name", ["x.json", "x.txt", "x"])
def test_a_recording_not_named_rrd_is_refused(tmp_path, monkeypatch, capsys, name):
    """`--rrd out/x.json` (where the JSON would go too: a new user read "--rrd, --json and --usd must name
    different files" having named only --rrd) or `--rrd x.txt` (written, and taken for text): refused by name."""
    _no_simulation(monkeypatch)
    assert run("--policy", "fixed-middle", "--rrd", tmp_path / name) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"hemosuction run: --rrd {tmp_path / name}: a rerun recording is named .rrd"), err
    assert not (tmp_path / name).exists()
    assert run("--policy", "fixed-middle", "--rrd", tmp_path / "x.rrd", "--json", tmp_path / "x.rrd") == 2
    assert "a JSON summary is named .json" in capsys.readouterr().err
    (tmp_path / "y.json").symlink_to(tmp_path / "x.rrd")  # the same file by two names
    assert run("--policy", "fixed-middle", "--rrd", tmp_path / "x.rrd", "--json", tmp_path / "y.json") == 2
    assert "must name different files" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--usd", "--json"])
def test_an_output_that_is_the_scene_itself_is_refused(tmp_path, monkeypatch, capsys, flag):
    """``--usd my.usda`` or ``--json my.usda`` with ``--scene my.usda`` (also through a link) is refused before any
    run: it replaced the user's stage with the run's particles (or its JSON) without a word."""
    from hemosuction import scenes

    _no_simulation(monkeypatch)
    stage = scenes.author_builtin("case1", tmp_path / "my.usda")
    original = stage.read_bytes()
    (tmp_path / "link.usda").symlink_to(stage)
    (tmp_path / "link.json").symlink_to(stage)  # --json takes a .json name only (the next test)
    targets = (stage, tmp_path / "link.usda") if flag == "--usd" else (tmp_path / "link.json",)
    for target in targets:
        assert run("--policy", "fixed-middle", "--scene", stage, flag, target) == 2
        err = capsys.readouterr().err
        assert f"{flag} {target}: is the file --scene reads ({stage}); writing it would replace that input" in err
    assert stage.read_bytes() == original


def test_a_summary_not_named_json_or_in_an_experiments_folder_is_refused(tmp_path, monkeypatch, capsys):
    """``--json B/runs.jsonl`` replaced a benchmark's journal with a run's summary (and ``--json B/summary.json``
    its summary), and the next ``benchmark run`` ran everything again: a summary is named .json, and no output of
    a run goes into a benchmark's or an experiment's folder. Nothing is touched."""
    _no_simulation(monkeypatch)
    bench = tmp_path / "B"
    bench.mkdir()
    (bench / "plan.json").write_text('{"kind": "benchmark"}')
    (bench / "runs.jsonl").write_text("{}\n")
    (bench / "summary.json").write_text("{}")
    assert run("--policy", "fixed-middle", "--json", bench / "runs.jsonl") == 2
    assert f"--json {bench / 'runs.jsonl'}: a JSON summary is named .json" in capsys.readouterr().err
    for flag, name in (("--json", "summary.json"), ("--rrd", "x.rrd")):
        assert run("--policy", "fixed-middle", flag, bench / name) == 2
        err = capsys.readouterr().err
        assert f"{flag} {bench / name}: lies in a benchmark's folder" in err, err
    assert sorted(p.name for p in bench.iterdir()) == ["plan.json", "runs.jsonl", "summary.json"]
    assert (bench / "runs.jsonl").read_text() == "{}\n" and (bench / "summary.json").read_text() == "{}"
    # nor into a folder of one (the benchmark's copies of its cavities), nor into a render's folder
    (bench / "cavities").mkdir()
    render = tmp_path / "R"
    render.mkdir()
    (render / "render.json").write_text('{"camera": {}}')
    for flag, path in (("--usd", bench / "cavities" / "A.usda"), ("--json", render / "render.json")):
        assert run("--policy", "fixed-middle", flag, path) == 2
        assert f"{flag} {path}: lies in a " in capsys.readouterr().err
    assert not list((bench / "cavities").iterdir()) and (render / "render.json").read_text() == '{"camera": {}}'


def test_no_command_writes_into_an_experiments_folder_at_any_depth(tmp_path, monkeypatch, capsys):
    """The guard looked one and two folders up from the path as typed: ``cd BENCH/cavities; run --usd A.usda``, a
    path through a link or one folder deeper replaced a benchmark's cavity; scene generate/author, robot export and
    a benchmark or table into a subfolder wrote there too. Every one is refused now, nothing written."""
    from hemosuction.tools import cli

    _no_simulation(monkeypatch)
    bench = tmp_path / "B"
    (bench / "cavities" / "sub").mkdir(parents=True)
    (bench / "plan.json").write_text('{"kind": "benchmark"}')
    (tmp_path / "L").symlink_to(bench / "cavities")
    monkeypatch.chdir(bench / "cavities")
    for flag, path in (("--usd", "A.usda"), ("--json", "sub/A.json"), ("--json", tmp_path / "L" / "A.json")):
        elsewhere = ["--json", tmp_path / "r.json"] if flag != "--json" else []
        assert run("--policy", "fixed-middle", *elsewhere, flag, path) == 2
        assert f"{flag} {path}: lies in a benchmark's folder ({bench.resolve()})" in capsys.readouterr().err
    for argv in (["scene", "generate", "--kind", "bowl", "--seed", "1", "--out", "A.usda"],
                 ["scene", "author", "case1", "--out", "sub/c.usda"],
                 ["scene", "generate", "--suite", "standard", "--out", "sub"],
                 ["robot", "export", "--run", str(tmp_path / "p.csv"), "--out", "x.csv"],
                 ["benchmark", "run", "--suite", "standard", "--policies", "fixed-end", "--out", "sub/b"],
                 ["experiment", "table", "--out", "t", "--warmup", "10", "--steps", "2"]):
        (tmp_path / "p.csv").write_text("1,1,1\n")
        assert cli.main(argv) == 2, argv
        assert "lies in a benchmark's folder" in capsys.readouterr().err, argv
    assert cli.main(["render", "--out", "sub/frames", "--warmup", "10", "--steps", "2"]) == 2
    assert "--out sub/frames: lies in a benchmark's folder" in capsys.readouterr().err  # the folder given, as given
    assert sorted(p.name for p in (bench / "cavities").rglob("*")) == ["sub"]


def test_a_users_own_stage_is_not_replaced_by_the_runs_particles(tmp_path, monkeypatch, capsys):
    """``--usd hand.usda`` replaced a hand-written stage with the run's particles: a USD file there is replaced only
    if hemosuction wrote it, and by a writer of its kind: a run's particles by a run, a scene by a scene writer."""
    from hemosuction import scenes

    _no_simulation(monkeypatch)
    hand = tmp_path / "hand.usda"
    hand.write_text("#usda 1.0\n")
    assert run("--policy", "fixed-middle", "--usd", hand) == 2
    assert f"--usd {hand}: exists and is not a stage that hemosuction wrote" in capsys.readouterr().err
    assert hand.read_text() == "#usda 1.0\n"
    ours = scenes.author_builtin("case1", tmp_path / "ours.usda")
    from hemosuction.tools.outputs import OutputError, OutputPaths, written_by_hemosuction

    assert written_by_hemosuction(ours) and not written_by_hemosuction(hand)
    from hemosuction.tools.outputs import PointsWriter

    points = PointsWriter(tmp_path / "p.usda")
    points.add("Blood", 0, [[1.0, 2.0, 3.0]])
    recording = points.close()
    assert written_by_hemosuction(recording)  # a run's particles, replaced by the next run
    with OutputPaths() as outputs:
        assert outputs.usd_file("--out", ours, replaces=("scene",)) == ours  # a scene, replaced by a scene writer
        with pytest.raises(OutputError, match="is a run's particles that hemosuction wrote .run --usd., not a scene"):
            outputs.usd_file("--out", recording, replaces=("scene",))  # a recording, kept from a scene writer
    assert run("--policy", "fixed-middle", "--usd", ours) == 2  # but not by a run's particles: a scene is kept
    assert f"--usd {ours}: is a scene that hemosuction wrote (scene author or generate), not a run's particles" in \
        capsys.readouterr().err
    assert "hemosuction scene 'case1'" in ours.read_text()


def test_a_users_own_json_or_recording_is_not_replaced(tmp_path, monkeypatch, capsys):
    """``--json mine.json`` and ``--rrd mine.rrd`` replaced a user's own files without a word (``--usd`` keeps
    them): a file there is replaced only if it is a run's JSON or a rerun recording, before any simulation."""
    _no_simulation(monkeypatch)
    mine, text = tmp_path / "mine.json", '{"my": "notes"}'
    mine.write_text(text)
    assert run("--policy", "fixed-middle", "--json", mine) == 2
    assert f"--json {mine}: exists and is not a run's JSON that hemosuction wrote (one of your own?); it is not " \
        "replaced" in capsys.readouterr().err
    recording = tmp_path / "mine.rrd"
    recording.write_text("my notes\n")
    assert run("--policy", "fixed-middle", "--rrd", recording, "--json", tmp_path / "r.json") == 2
    assert f"--rrd {recording}: exists and is not a rerun recording (one of your own?)" in capsys.readouterr().err
    assert mine.read_text() == text and recording.read_text() == "my notes\n"
    # another program's recording, and another command's JSON (a render's), are kept too
    import rerun as rr

    lab = tmp_path / "lab.rrd"
    stream = rr.RecordingStream("mylab_robot_log")
    stream.save(str(lab))
    stream.log("x", rr.Points3D([[0.0, 0.0, 0.0]]))
    stream.flush()
    del stream
    held = lab.read_bytes()
    assert held.startswith(b"RRF") and run("--policy", "fixed-middle", "--rrd", lab, "--json", tmp_path / "l.json") == 2
    assert f"--rrd {lab}: exists and is a rerun recording of another program's; it is not replaced" in \
        capsys.readouterr().err
    rendered = tmp_path / "r.json"
    rendered.write_text(json.dumps({"format": "hemosuction-render", "scene": "case1", "policy": "mpc",
                                    "remaining": [], "versions": {"hemosuction": "0.1.0"}}))
    assert run("--policy", "fixed-middle", "--json", rendered) == 2
    assert "is not a run's JSON that hemosuction wrote (another command's (hemosuction-render))" in \
        capsys.readouterr().err
    # the JSON named by default beside --rrd is said to be that one, not a --json never given
    (tmp_path / "beside.json").write_text(text)
    assert run("--policy", "fixed-middle", "--rrd", tmp_path / "beside.rrd") == 2
    assert f"--json (default: next to --rrd) {tmp_path / 'beside.json'}: exists and is not" in capsys.readouterr().err
    assert lab.read_bytes() == held


def test_checking_an_output_folder_leaves_its_time_as_it_was(tmp_path):
    """The check that a folder can be written creates and removes a file there: the folder's modification time is
    put back, so a folder whose output is then refused shows no change (a user's trial saw its time move)."""
    import os

    from hemosuction.tools.outputs import OutputPaths

    folder = tmp_path / "mine"
    folder.mkdir()
    os.utime(folder, (1_000_000_000, 1_000_000_000))
    with OutputPaths() as outputs:
        outputs.file("--json", folder / "x.json")
    assert os.stat(folder).st_mtime == 1_000_000_000 and not list(folder.iterdir())


def test_a_killed_writers_leftover_is_removed_by_the_next_write(tmp_path):
    """A run killed with SIGKILL leaves its temporary file (no handler runs); the next write of the same file
    removes it when its process is gone and it has not changed for a minute, and keeps a live writer's."""
    import os
    import subprocess
    import sys

    from hemosuction.tools.outputs import STALE_AFTER, write_json

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(gone.stdout)
    old = tmp_path / f".out.json.{dead}.abc123.tmp.json"
    fresh = tmp_path / f".out.json.{dead}.def456.tmp.json"
    live = tmp_path / f".out.json.{os.getpid()}.ghi789.tmp.json"
    other = tmp_path / f".other.rrd.{dead}.jkl_012.tmp.rrd"  # another output's, in the same folder
    mine = tmp_path / ".notes.tmp"  # a user's own hidden file, not named as ours are
    for leftover in (old, fresh, live, other, mine):
        leftover.write_text("{")
    for leftover in (old, live, other, mine):
        os.utime(leftover, (0, os.path.getmtime(leftover) - 2 * STALE_AFTER))
    write_json(tmp_path / "out.json", {"a": 1})
    assert not old.exists() and not other.exists() and fresh.exists() and live.exists() and mine.exists()


def test_a_plugged_in_policy_runs_from_the_command_line(tmp_path):
    """--policy module:Class runs a policy from outside the project (tests/_plugin_policy.py) end to end; its JSON
    names it, and the default JSON name has no colon."""
    path = tmp_path / "p.json"
    assert run("--policy", "_plugin_policy:TowardsBlood", "--json", path) == 0
    out = json.loads(path.read_text())
    assert out["policy"] == "_plugin_policy:TowardsBlood" and len(out["remaining"]) == STEPS + 1
    assert not any("the policy's start" in w for w in out["warnings"])
    # TINY's MPC flags reach no part of it: its constructor takes only the model, the constraints and the seeds
    assert ("--horizon, --iterations, --start-samples, --lookahead do not change _plugin_policy:TowardsBlood: its "
            "constructor names none of mpc, start_samples, lookahead, so it is not handed them") in out["warnings"]
    assert main(["run", "--warmup", str(WARMUP), "--steps", str(STEPS), "--device", "cpu", "--policy",
                 "_plugin_policy:TowardsBlood", "--json", str(path)]) == 0  # none given: no note
    assert not any("do not change" in w for w in json.loads(path.read_text())["warnings"])


def test_a_plugged_in_start_far_outside_the_tool_box_is_warned_of(tmp_path, capsys):
    """A plug-in whose reset asks for a start in other units (``Teleport``: (1000, 1000, 1000) cm) is put into the
    tool box, as documented; that was silent, and hid a unit slip. The run now warns, with the point asked for, how
    far it was moved and where it went."""
    path = tmp_path / "t.json"
    assert run("--policy", "_plugin_policy:Teleport", "--json", path) == 0
    out = json.loads(path.read_text())
    start = out["variants"][0]["start"]["position"]
    said = [w for w in out["warnings"] if "the policy's start (1000, 1000, 1000) cm lies outside the tool box" in w]
    assert len(said) == 1 and "is the policy's reset in cm, in the scene's frame (y up)?" in said[0]
    assert f"and was moved {np.linalg.norm(np.array(start) - 1000.0):.1f} cm, to {vec_text(start)} cm" in said[0]
    assert said[0] in capsys.readouterr().out
    assert run("--policy", "_plugin_policy:StartsInTheRidge", "--json", path) == 0  # in the box, under the ridge's top
    said = [w for w in json.loads(path.read_text())["warnings"] if "the policy's start" in w]
    assert len(said) == 1 and said[0].startswith("the policy's start (4.75, 1, 3.85) cm lies in the tool box but "
                                                 "under the tissue's top (the tip rides on the tissue) and was moved")
    assert "units" not in said[0] and "in cm" not in said[0]


@pytest.mark.parametrize("policy, message", [
    ("psychic", "--policy: unknown policy 'psychic'; choose from mpc"),
    ("fixed-midle", "--policy: unknown policy 'fixed-midle' (did you mean 'fixed-middle'?); choose from"),
    ("MPC", "--policy: unknown policy 'MPC' (did you mean 'mpc'?)"),
    ("no_such_module_xq:Policy", "--policy: 'no_such_module_xq:Policy': cannot import module 'no_such_module_xq'"),
    ("_plugin_policy:Missing", "has no class or function 'Missing'"),
    ("_plugin_policy:NotAPolicy", "the class NotAPolicy has no reset or act method"),
    ("_plugin_policy:NOT_CALLABLE", "NOT_CALLABLE in module '_plugin_policy' is not a class or function (its type "
                                    "is int)"),
    ("_plugin_policy:ActTakesTwo", "ActTakesTwo.act(self, state) cannot be called as an episode calls it, "
                                   "act(state, nozzle, step) (Python says: too many positional arguments)"),
    ("_plugin_policy:ResetWithoutKeywords", "ResetWithoutKeywords.reset(self, scene, state) cannot be called as an "
                                            "episode calls it, reset(scene, state, progress=..., stop=...) (Python "
                                            "says: got an unexpected keyword argument 'progress')"),
    ("_plugin_policy:ActNotCallable", "ActNotCallable.act is not callable (its type is int), so it is no method"),
    ("_plugin_policy:AsyncAct", "AsyncAct.act is async def, and an episode calls it as a plain function"),
    ("_plugin_policy:NeedsConfig", "NeedsConfig requires config_file, which an episode cannot give"),
])
def test_a_bad_policy_is_refused_before_anything_runs(policy, message, tmp_path, capsys):
    assert run("--policy", policy, "--json", tmp_path / "x.json") == 2
    out, err = capsys.readouterr()
    assert message in err and "Traceback" not in err and not (tmp_path / "x.json").exists()
    assert "warm-up" not in out  # refused before the cavity fills


def test_a_module_off_the_path_is_refused_with_the_path_named(tmp_path, capsys):
    assert run("--policy", "my_own_controller_xq:Policy", "--json", tmp_path / "x.json") == 2
    assert "its folder must be on PYTHONPATH" in capsys.readouterr().err


def test_a_plugin_that_fails_is_named_without_the_package_traceback(tmp_path, capsys):
    """A constructor that raises is refused before the warm-up; a policy that raises mid-episode fails the run
    (exit 2) naming the policy and the step, shows only its own code's frames, and leaves no output."""
    rrd, path = tmp_path / "new" / "x.rrd", tmp_path / "x.json"
    assert run("--policy", "_plugin_policy:BrokenConstructor", "--json", path) == 2
    out, err = capsys.readouterr()
    assert "policy '_plugin_policy:BrokenConstructor': making it, BrokenConstructor(...) raised ValueError: config " \
           "file missing" in err and "warm-up" not in out
    assert run("--policy", "_plugin_policy:RaisesAtStep2", "--json", path, "--rrd", rrd) == 2
    err = capsys.readouterr().err
    assert "policy '_plugin_policy:RaisesAtStep2': its act raised RuntimeError at control step 2: a bug in the " \
           "user's controller; no output was written" in err
    assert "_plugin_policy.py" in err and "_broken_helper" in err  # the user's frames
    assert "episode.py" not in err and "run_cli.py" not in err  # not the package's
    assert not path.exists() and not rrd.parent.exists()


def test_the_json_says_which_frame_its_points_are_in(tmp_path):
    """A run's points are in the simulation's frame (cm, Y up): its JSON says so, with the stage's units and up axis
    and, for a Z-up stage, how a stage point maps (a robot user holding only the JSON could not tell)."""
    from hemosuction.scenes import procedural, resolve
    from hemosuction.tools.run_cli import frame_note

    assert frame_note(resolve("case1")) == ("simulation frame: cm, Y up (the stage: metersPerUnit 0.01, upAxis Y; "
                                            "converted to cm)")
    stage = procedural.write_cavity("trough", 2, tmp_path / "t.usda", meters_per_unit=0.001, up_axis="Z")
    note = frame_note(resolve(str(stage)))
    assert "metersPerUnit 0.001, upAxis Z" in note and "a stage point (x, y, z) is (x, z, -y) here" in note
    out = tmp_path / "run.json"
    assert run("--scene", "case1", "--policy", "fixed-middle", "--warmup", 5, "--steps", 2, "--json", out) == 0
    assert json.loads(out.read_text())["frame"] == frame_note(resolve("case1"))


def test_one_mpc_iteration_is_said_to_hold_the_nozzle_still(tmp_path):
    """Algorithm 2 keeps the best plan it evaluated; one iteration evaluates only the warm start, so the nozzle never
    moves (a tester's "path 0.00 cm", said nowhere). The run says so; with 2 it moves and says nothing."""
    path = tmp_path / "one.json"
    assert main(["run", *TINY, "--iterations", "1", "--start-samples", "0", "--json", str(path)]) == 0
    out = json.loads(path.read_text())
    assert out["path_length"] == 0.0
    assert any(w.startswith("--iterations 1: Algorithm 2 keeps the best plan it evaluated") for w in out["warnings"])
    assert main(["run", *TINY, "--start-samples", "0", "--json", str(path)]) == 0
    out = json.loads(path.read_text())
    assert out["path_length"] > 0.0 and not any("--iterations 1" in w for w in out["warnings"])


def test_a_run_with_little_blood_at_t0_says_its_scores_are_fractions_of_few(tmp_path):
    """Five warm-up steps leave 6 particles below y_goal: a residual of 1/6 steps and a tau reached when those few
    are gone read like scores of a pool. The run warns; the tiny settings' 30 warm-up steps (30 particles) do not."""
    path = tmp_path / "few.json"
    assert main(["run", "--policy", "fixed-middle", "--warmup", "5", "--steps", "2", "--device", "cpu", "--json",
                 str(path)]) == 0
    out = json.loads(path.read_text())
    assert out["blood_at_t0"] == 6
    assert ("only 6 particles lay below y_goal when the suction started: the scores are fractions of so few (one "
            "particle is 17 %)") in " ".join(out["warnings"])
    assert run("--policy", "fixed-middle", "--json", path) == 0
    assert not any("lay below y_goal when the suction started" in w for w in json.loads(path.read_text())["warnings"])
