"""The README's Quickstart, CI and the installed package agree."""

from __future__ import annotations

import json
import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def quickstart_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Quickstart.*?```bash\n(.*?)```", text, re.S)
    assert block, "README.md has no Quickstart code block"
    return [line.strip() for line in block.group(1).splitlines() if line.strip()]


def test_quickstart_is_two_commands_and_ci_runs_the_second():
    """The Quickstart is exactly two commands, and .ci/run ends by running the second one verbatim."""
    commands = quickstart_commands()
    assert len(commands) == 2
    assert "pip install" in commands[0] and "hemosuction" in commands[0]
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1].strip() == commands[1]


def _pins() -> dict[str, str]:
    from packaging.utils import canonicalize_name

    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not an exact pin (name==version)"
            pins[canonicalize_name(name)] = version
    return pins


def test_every_dependency_is_bounded_and_locked_within_its_bounds():
    """Each dependency of pyproject.toml (extras included) has an upper bound, the lock pins it, and the pin lies
    inside the range; the Quickstart and CI install with the lock."""
    import tomllib

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    pins = _pins()
    specs = project["dependencies"] + [d for extra in project["optional-dependencies"].values() for d in extra]
    for text in specs:
        requirement = Requirement(text)
        assert any(s.operator in ("<", "<=", "==", "~=") for s in requirement.specifier), f"{text}: no upper bound"
        name = canonicalize_name(requirement.name)
        assert name in pins, f"{requirement.name} is not pinned in constraints.txt"
        assert requirement.specifier.contains(pins[name]), f"constraints.txt pins {name}=={pins[name]}, outside {text}"
    assert "-c constraints.txt" in quickstart_commands()[0]
    assert 'pip install -q -c constraints.txt ".[dev]"' in (ROOT / ".ci" / "run").read_text()


def test_top_level_folders_install_under_hemosuction():
    """kernels/, pbf/, mpc/, scenes/, tools/ are importable as hemosuction.<name>, from the folder of that name, and
    the built-in scenes ship as package data."""
    import importlib

    for name in ("kernels", "pbf", "mpc", "scenes", "tools"):
        module = importlib.import_module(f"hemosuction.{name}")
        assert pathlib.Path(module.__file__).parent.name == name
    from hemosuction.scenes import builtin_names, builtin_path

    for name in builtin_names():
        assert builtin_path(name).is_file()


def test_bench_step_prints_valid_json():
    """``hemosuction bench step`` on a small size prints one JSON object with the documented keys."""
    proc = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "step", "--particles", "64", "--iterations", "2",
         "--device", "cpu", "--steps", "2", "--repeats", "1", "--horizon", "2", "--threads", "4"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 1
    record = json.loads(lines[0])
    for key in ("device", "particles", "iterations", "forward_ms", "forward_backward_ms"):
        assert key in record
    assert record["device"] == "cpu" and record["particles"] == 64 and record["iterations"] == 2
    assert record["repeats"] == 1  # how many timings each median is of
    assert record["forward_ms"] > 0 and record["forward_backward_ms"] > 0
    # a CPU capture replays recorded launches: the record must not claim a CUDA graph
    assert record["captured_graph"] is True and record["cuda_graph"] is False
    # 64 particles are one thread's share: the record says the 4 asked for were not used, and why
    assert record["threads"] == 1 and record["threads_asked"] == 4
    assert "one thread per 500 particles (64 here)" in record["threads_note"]


def test_bench_profile_counts_the_operations_of_an_iteration():
    """``hemosuction bench profile`` prints one JSON object per configuration and skin: every operation of an MPC
    iteration by name, forward and backward, with counts that add up to the total. With kept neighbour rows (skin
    0.4) the profiled pass repeats the one before and searches nothing; with skin 0 it searches every
    step."""
    proc = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "profile", "--config", "authors", "--device", "cpu",
         "--repeats", "1", "--neighbor-skin", "0.4", "0"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(lines) == 2
    kept, fresh = (json.loads(line) for line in lines)
    assert (kept["neighbor_skin"], fresh["neighbor_skin"]) == (0.4, 0.0)
    for record in (kept, fresh):
        assert record["device"] == "cpu" and record["config"] == "authors" and record["horizon"] == 10
        names = {op["name"]: op["count"] for op in record["operations"]}
        assert names["accumulate_density"] == names["accumulate_density_backward"] == 10 * 3  # h steps × iterations
        assert names["apply_suction"] == names["apply_suction (backward)"] == 10  # Warp's generated adjoint
        assert names["apply_delta"] == 10 and "apply_delta (backward)" not in names  # once a step, adjoint fused
        assert names["compute_lambdas"] == 10 * 3  # one thread a row: λ once a particle, not once a pair
        assert "find_neighbors (backward)" not in names  # never taped
        assert sum(names.values()) == record["operations_per_iteration"]
        if record is kept:
            assert names["check_kept_neighbors"] == names["filter_kept_neighbors"] == 10
            assert "find_neighbors" not in names and record["neighbor_searches"] == 0
        else:
            assert names["find_neighbors"] == 10 and "filter_kept_neighbors" not in names
    assert kept["operations_per_iteration"] < fresh["operations_per_iteration"]


def test_bench_peer_alternates_rounds_and_reports_medians(tmp_path):
    """``bench peer --rounds 3`` with a stand-in peer (a script that prints the peer's JSON, each round a different
    time, and a ``pysplishsplash`` package that the probe finds): three rounds, each with the peer's time and ours,
    and the medians and their ratio over them."""
    (tmp_path / "site" / "pysplishsplash").mkdir(parents=True)
    (tmp_path / "site" / "pysplishsplash" / "__init__.py").write_text("")
    counter = tmp_path / "calls"
    script = tmp_path / "peer.py"
    script.write_text(
        "import json, pathlib\n"
        f"c = pathlib.Path({str(counter)!r}); n = int(c.read_text()) if c.exists() else 0; c.write_text(str(n + 1))\n"
        "print('SPlisHSPlasH says hello')\n"
        "print(json.dumps({'particles': 64, 'iterations': 2, 'ms_per_step': [4.0, 1.0, 2.0][n % 3]}))\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "peer", "--iterations", "2", "--rounds", "3",
         "--peer-python", sys.executable, "--peer-script", str(script)],
        capture_output=True, text=True, timeout=600, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    record = json.loads([line for line in proc.stdout.splitlines() if line.startswith("{")][-1])
    assert "skipped" not in record, record
    assert counter.read_text() == "3" and record["rounds"] == 3 and record["particles"] == 64
    assert [r["peer_ms_per_step"] for r in record["per_round"]] == [4.0, 1.0, 2.0]
    assert record["peer_ms_per_step"] == 2.0
    ours = sorted(r["forward_ms"] for r in record["per_round"])
    assert record["forward_ms"] == ours[1] and record["ratio_ours_over_peer"] == ours[1] / 2.0
    ratios = [r["ratio_ours_over_peer"] for r in record["per_round"]]
    assert (record["ratio_min"], record["ratio_max"]) == (min(ratios), max(ratios))
    # 64 particles are too few to split over the peer's 2 threads: ours ran on one (mpc.ClosedLoop's rule)
    assert record["threads"] == 1 and record["forward_one_thread_ms"] == record["forward_ms"]
    # A peer that exits 0 without its JSON line is skipped with that said, not with an empty reason.
    silent = tmp_path / "silent.py"
    silent.write_text("")
    proc = subprocess.run([sys.executable, "-m", "hemosuction.tools.cli", "bench", "peer", "--rounds", "1",
                           "--peer-python", sys.executable, "--peer-script", str(silent)],
                          capture_output=True, text=True, timeout=600, env=env)
    record = json.loads([line for line in proc.stdout.splitlines() if line.startswith("{")][-1])
    assert proc.returncode == 0 and record["skipped"] == "the peer failed (exit 0 without a JSON line on its output)"
    # A path the user typed that names no program or file is refused by its flag, before anything runs.
    for flags, words in ((["--peer-python", str(tmp_path / "nope")], "--peer-python"),
                         (["--peer-python", str(tmp_path)], "--peer-python"),
                         (["--peer-script", str(tmp_path / "nope.py")], "--peer-script")):
        proc = subprocess.run([sys.executable, "-m", "hemosuction.tools.cli", "bench", "peer", *flags],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and proc.stderr.startswith(f"hemosuction bench peer: {words} "), proc.stderr
        assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_bench_correct_times_a_correction_beside_a_control_step():
    """``hemosuction bench correct`` on case1 at tiny settings: one record per mode, two corrections in 8 control
    steps at k = 4, and the share is a correction over k of the controller's control steps; run ``masks`` has no
    identification, run ``identify`` spends part of its correction on it."""
    proc = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "correct", "--device", "cpu", "--steps", "8",
         "--warmup", "40", "--iterations", "2", "--horizon", "3", "--correct-every", "4"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    records = {r["mode"]: r for r in map(json.loads, (x for x in proc.stdout.splitlines() if x.startswith("{")))}
    assert sorted(records) == ["identify", "masks"]
    for mode, r in records.items():
        assert r["corrections"] == 2 and r["correct_every"] == 4 and r["scene"] == "case1", mode
        assert 0 < r["policy_step_ms"] < r["control_step_ms"] and r["correction_ms"] > 0
        assert r["share_at_k"] == pytest.approx(r["correction_ms"] / (4 * r["control_step_ms"]))
    assert records["masks"]["identification_ms"] is None
    assert 0 < records["identify"]["identification_ms"] < records["identify"]["correction_ms"]
    assert 0.0 <= records["masks"]["truth_residual"] <= 2.0
    assert "twin run masks (1/2)" in proc.stderr and "twin run identify (2/2)" in proc.stderr


def test_a_device_that_is_not_here_is_a_one_line_usage_error():
    """``--device gpu`` (no such name), and ``--device cuda:0`` on a machine without CUDA: exit 2, one line naming
    the device and the devices there are, none of Warp's own error lines."""
    import warp as wp

    asked = ["gpu", "cpu:3"] + ([] if wp.is_cuda_available() else ["cuda:0", "cuda"])
    for device in asked:
        proc = subprocess.run([sys.executable, "-m", "hemosuction.tools.cli", "bench", "correct", "--device", device],
                              capture_output=True, text=True, timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1, (device, proc.stderr)
        assert lines[0].startswith(f"hemosuction bench correct: --device {device!r} is not available here"), lines
        assert "devices: cpu" in lines[0]


def test_bench_rejects_bad_sizes():
    """A non-positive particle count is a usage error that names the flag, not a traceback."""
    proc = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "step", "--particles", "0", "--device", "cpu"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode != 0
    assert "--particles" in proc.stderr and "Traceback" not in proc.stderr


def test_a_flag_given_as_double_dash_is_refused_by_name(capsys):
    """``--steps=--`` (which Python 3.11's argparse turns into an empty list, skipping the type) is a usage error
    naming the flag."""
    import pytest

    from hemosuction.tools.cli import main

    for argv in (["run", "--steps=--"], ["bench", "step", "--repeats=--"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert argv[-1].split("=")[0] in err and "Traceback" not in err


def test_bench_profile_names_cuda_activities_as_on_the_cpu():
    """GPU profiles name operations as CPU profiles do, so the two can be compared line by line."""
    from hemosuction.tools.bench import _cuda_operation_name

    assert _cuda_operation_name("forward kernel find_contacts_087d7a60") == "find_contacts"
    assert _cuda_operation_name("backward kernel apply_contacts_bfe93a2e") == "apply_contacts (backward)"
    assert _cuda_operation_name("forward kernel accumulate_delta_backward_4d0ce35c") == "accumulate_delta_backward"
    assert _cuda_operation_name("memset device") == "memset"


def test_bench_mpc_times_a_finite_descent():
    """``hemosuction bench mpc`` prints one JSON record per configuration and wall model, and in each the descent it
    times had a
    finite loss and gradient at every iteration (the paper-size pool's gradient was once NaN far from the nozzle,
    which made the timing one of skipped updates)."""
    proc = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "mpc", "--config", "paper", "authors", "--device",
         "cpu", "--repeats", "1"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    records = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert [(r["config"], r["walls"]) for r in records] == [("paper", "sdf"), ("paper", "mesh"), ("authors", "sdf"),
                                                            ("authors", "mesh")]  # the mesh: the same-run baseline
    for r in records:
        assert r["device"] == "cpu" and r["control_step_ms"] > 0
        assert r["updates_skipped"] == 0, r["config"]
        assert r["wall_cell"] == (0.05 if r["walls"] == "sdf" else None)


def test_bench_mpc_solves_several_worlds_in_one_record():
    """``bench mpc --worlds 2``: one record, two independent MPC problems in the same launches."""
    out = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "mpc", "--config", "authors", "--worlds", "2",
         "--repeats", "1", "--device", "cpu", "--walls", "sdf"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    (record,) = [json.loads(line) for line in out.stdout.splitlines()]
    assert record["worlds"] == 2 and record["particle_slots"] == 1000 and record["updates_skipped"] == 0


def test_bench_mpc_runs_the_one_block_step_beside_the_staged_and_skips_what_it_cannot_run():
    """``bench mpc --step-block 0 1``: a record each, saying what ran (``step_block``, ``block_threads``: one on the
    CPU); the one-block step with the mesh walls is a record with the reason it was skipped, not a traceback."""
    proc = subprocess.run(
        [sys.executable, "-m", "hemosuction.tools.cli", "bench", "mpc", "--config", "authors", "--device", "cpu",
         "--repeats", "1", "--walls", "sdf", "mesh", "--step-block", "0", "64"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    records = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert [(r["walls"], r["step_block"]) for r in records] == [("sdf", 0), ("sdf", 64), ("mesh", 0), ("mesh", 64)]
    assert [r.get("block_threads") for r in records[:3]] == [0, 1, 0]
    assert all(r["control_step_ms"] > 0 for r in records[:3])
    assert "needs the wall distance grid" in records[3]["skipped"] and "control_step_ms" not in records[3]


def test_an_interrupt_after_the_command_is_done_leaves_its_status():
    """A Ctrl-C or SIGTERM that reaches the console script after its command has returned (as one did while the
    interpreter shut down, after a table was written: exit 130, no word) leaves the command's status, 0."""
    script = ("import os, signal, sys\n"
              "from hemosuction.tools.cli import main\n"
              "sys.argv = ['hemosuction', 'scene', 'list']\n"
              "status = main()\n"
              "os.kill(os.getpid(), signal.SIGINT)\n"
              "os.kill(os.getpid(), signal.SIGTERM)\n"
              "sys.exit(status)\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "case1" in proc.stdout and "Traceback" not in proc.stderr


def test_an_unknown_flag_is_refused_with_the_subcommands_usage(capsys):
    """``hemosuction run --bogus``: the usage shown is run's, the error named after it (argparse's own showed the
    top level's usage, which lists no flag of run's)."""
    from hemosuction.tools import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "step", "--particles", "64", "--bogus", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: hemosuction bench step ") and "--particles" in err
    assert err.rstrip().endswith("hemosuction bench step: error: unrecognized arguments: --bogus 1")
