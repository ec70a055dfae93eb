"""``hemosuction experiment``: the table (records, files, mean ± std over seeds), the sweep (records, resume after an
interrupted run, heatmaps) and the execution backends (in-process, process pool, Ray) agreeing record for record.
Tiny settings throughout; the CLI is driven through ``experiment_cli.register`` on a parser of its own."""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys

import numpy as np
import pytest

from hemosuction.scenes import wall_emitters
from hemosuction.tools import experiment as ex
from hemosuction.tools import experiment_cli, plots

TINY = ["--warmup", "20", "--steps", "8", "--iterations", "2", "--horizon", "3", "--start-samples", "2",
        "--lookahead", "2", "--device", "cpu"]
SETTINGS = {"warmup": 20, "steps": 8, "horizon": 3, "iterations": 2, "start_samples": 2, "lookahead": 2}
PNG = b"\x89PNG\r\n\x1a\n"


def experiment(*argv) -> int:
    parser = argparse.ArgumentParser(prog="hemosuction")
    experiment_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["experiment", *map(str, argv)])
    return args.func(args)


def is_png(path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG


@pytest.fixture(scope="module")
def case2_table(tmp_path_factory):
    """Every policy on case2 with two seeds."""
    out = tmp_path_factory.mktemp("table")
    assert experiment("table", "--scene", "case2", "--out", out, "--runs", 2, "--seed", 4, *TINY) == 0
    return out, json.loads((out / "table.json").read_text())


def test_table_has_every_policy_and_its_files(case2_table, capsys):
    """table.json holds residual, τ50, τ90 and path length per policy; table.csv a row each; curves.png exists."""
    out, table = case2_table
    assert list(table["policies"]) == ["mpc", "fixed-emission", "fixed-end", "fixed-middle", "end-to-emit"]
    for p in table["policies"].values():
        assert {"residual", "tau50", "tau90", "path_length", "std", "per_seed"} <= set(p)
        assert p["residual"] >= 0 and len(p["per_seed"]) == 2
    rows = list(csv.DictReader((out / "table.csv").open()))
    assert [r["policy"] for r in rows] == list(table["policies"])
    assert is_png(out / "curves.png")
    assert table["seeds"] == [4, 5] and table["settings"] == SETTINGS


def test_table_json_is_written_after_the_plot_and_the_csv(case2_table, tmp_path, monkeypatch):
    """A table stopped while its plot is drawn leaves no table.json that would pass for a complete table (one
    stopped there used to have table.json and table.csv but no curves.png)."""
    out, table = case2_table
    records = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines() if line.strip()]

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "suction_curves", stopped)
    with pytest.raises(KeyboardInterrupt):
        ex.write_table(tmp_path, scene="case2", settings=SETTINGS, seeds=table["seeds"], records=records,
                       policies=list(table["policies"]), device="cpu")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_table_mean_and_std_over_seeds(case2_table):
    """With --runs 2 each metric is the mean of the per-seed values with their sample std; baselines have std 0."""
    _, table = case2_table
    for name, p in table["policies"].items():
        values = [s["residual"] for s in p["per_seed"]]
        assert p["residual"] == pytest.approx(np.mean(values))
        assert p["std"]["residual"] == pytest.approx(np.std(values, ddof=1))
        if name != "mpc":
            assert p["std"]["residual"] == 0.0 and p["std"]["path_length"] == 0.0
    curves = table["policies"]["mpc"]["per_seed"]
    assert all(len(c["remaining"]) == 8 + 1 and c["remaining"][0] == 1.0 for c in curves)


def test_table_averages_variants(case2_table):
    """A baseline with two flow ends on case2 is labelled "(avg)" and reports the mean of its two variants."""
    out, table = case2_table
    assert table["policies"]["fixed-end"]["label"] == "Fixed: end (avg)"
    records = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    r = next(r for r in records if r["policy"] == "fixed-end")
    assert len(r["variants"]) == 2 and r["nozzle_path"] is None
    assert r["residual"] == pytest.approx(np.mean([v["residual"] for v in r["variants"]]))
    np.testing.assert_allclose(r["remaining"], np.mean([v["remaining"] for v in r["variants"]], axis=0))


def test_format_table_paper_layout():
    """Rows residual, τ50, τ90 (then path), a column per policy, "–" for a τ never reached, "(k/N)" for a partial
    one."""
    runs = [{"policy": "mpc", "seed": s, "residual": 0.05, "tau50": 30 + s, "tau90": None if s else 150,
             "tau60": 40, "path_length": 3.0, "path_length_xz": 2.5, "variants": [{}], "remaining": [1.0, 0.5],
             "start": [0, 1, 0], "lost_particles": 0, "wall_time": {}} for s in (0, 1)]
    text = ex.format_table(ex.summarize_table(runs, ["mpc"]))
    lines = text.splitlines()
    assert "Our method" in lines[0]
    assert lines[2].startswith("Residual") and "5.0 ± 0.0 %" in lines[2]
    assert lines[3].startswith("tau50") and "30.5 ± 0.7" in lines[3]
    assert lines[4].startswith("tau90") and "150 (1/2)" in lines[4]
    none = ex.summarize_table([{**runs[0], "tau90": None}], ["mpc"])
    assert ex.format_table(none).splitlines()[4].split()[-1] == "–"


def test_a_run_with_no_blood_at_t0_fails_instead_of_scoring_0(monkeypatch):
    """A run whose cavity held no blood below y_goal at t0 (a bleed that starts after the warm-up) is not scored:
    f(t) is not defined, and ``remaining_fraction``'s zeros read as a perfect residual of 0 %. In a batch only that
    run fails; the other is kept."""
    specs = [ex.RunSpec(scene="case1", policy="mpc", settings={"warmup": 5}, seed=s, device="cpu") for s in (0, 1)]
    records = [{"key": sp.key, "blood_at_t0": b, "settings": sp.settings, "residual": 0.0}
               for sp, b in zip(specs, (0, 12))]
    monkeypatch.setattr(ex, "run_batch", lambda specs, observer=None: records)
    (first, none, why), (second, kept, error) = ex._run_safely(specs)
    assert none is None and "no blood below y_goal at t0 (after the warm-up of 5 steps)" in why
    assert kept is records[1] and error is None and (first, second) == tuple(specs)


def test_table_refuses_other_settings_in_same_folder(case2_table, capsys):
    """A folder made with other settings is refused (exit 2), and an unknown policy is a usage error."""
    out, _ = case2_table
    assert experiment("table", "--scene", "case2", "--out", out, *TINY, "--steps", 9) == 2
    assert "other settings" in capsys.readouterr().err
    assert experiment("table", "--scene", "case2", "--out", out, "--policies", "nope", *TINY) == 2
    assert "--policies: unknown nope; choose from" in capsys.readouterr().err
    assert experiment("table", "--scene", "case2", "--out", out, "--policies", "fixed-midle,MPC", *TINY) == 2
    assert ("--policies: unknown fixed-midle (did you mean fixed-middle?), MPC (did you mean mpc?)"
            in capsys.readouterr().err)


def test_a_folder_of_another_physics_is_not_resumed(case2_table, capsys, tmp_path):
    """The journal records SimParams (the wall model among them): runs made with other walls, or by a version that
    did not record the physics, are refused by name, not mixed with new ones."""
    import json
    import shutil

    out, _ = case2_table
    for change, message in ((lambda c: c["sim"].update(walls="mesh"), "sim.walls: 'mesh' there, 'auto' now"),
                            (lambda c: c.pop("sim"), "sim: not recorded there (the runs of an earlier version)")):
        old = tmp_path / message[:8].replace(" ", "_").replace(":", "").replace(".", "_")
        shutil.copytree(out, old)
        config = json.loads((old / "runs-config.json").read_text())
        change(config)
        (old / "runs-config.json").write_text(json.dumps(config))
        assert experiment("table", "--scene", "case2", "--out", old, "--runs", 2, "--seed", 4, *TINY) == 2
        assert message in capsys.readouterr().err


def test_table_notes_identical_seeds_and_says_what_an_interrupt_kept(tmp_path, capsys, monkeypatch):
    """With --start-samples 0 the seeds give the same run, and the table says so; a Ctrl-C before any run finished
    says that none had, and after one, how many the journal keeps."""
    flags = [f if f != "2" or i != TINY.index("--start-samples") + 1 else "0" for i, f in enumerate(TINY)]
    args = ["table", "--scene", "case2", "--policies", "fixed-end", "--runs", 2, *flags]
    assert experiment(*args, "--out", tmp_path / "a") == 0
    assert "note: the seed drives only Algorithm 3's start sampling" in capsys.readouterr().out

    real = ex.run_journaled

    def interrupted(journal, specs, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, "run_journaled", interrupted)
    assert experiment(*args, "--out", tmp_path / "b") == 130
    assert "table: interrupted; no run had finished (run the same command to start again)" in capsys.readouterr().err

    def after_one(journal, specs, **kwargs):
        real(journal, specs[:1], **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, "run_journaled", after_one)
    assert experiment(*args, "--out", tmp_path / "c") == 130
    assert f"interrupted; 1 finished run kept in {tmp_path / 'c' / 'runs.jsonl'}" in capsys.readouterr().err


def test_table_rerun_reuses_the_journal(case2_table, capsys):
    """Running the same table again runs nothing and writes the same numbers."""
    out, table = case2_table
    lines = (out / "runs.jsonl").read_text()
    assert experiment("table", "--scene", "case2", "--out", out, "--runs", 2, "--seed", 4, *TINY) == 0
    assert "10 of 10 runs already in" in capsys.readouterr().out
    assert (out / "runs.jsonl").read_text() == lines
    again = json.loads((out / "table.json").read_text())
    assert again["policies"]["mpc"]["per_seed"] == table["policies"]["mpc"]["per_seed"]


def test_parse_points():
    """--points: all, an evenly spread count, or indices and ranges; anything else is an error."""
    assert ex.parse_points("all", 92) == list(range(92))
    # The 92 emitters lie in a ring (91 is next to 0): N points are 92 / N apart all the way round.
    assert ex.parse_points("3", 92) == [0, 31, 61]
    eight = ex.parse_points("8", 92)
    gaps = np.diff([*eight, eight[0] + 92])
    assert len(eight) == 8 and set(gaps) <= {11, 12}, eight
    assert ex.parse_points("1", 92) == [0] and ex.parse_points("92", 92) == list(range(92))
    assert ex.parse_points("5,1,2-4", 92) == [1, 2, 3, 4, 5]
    assert ex.parse_points("7,", 92) == [7]
    for bad in ("0", "93", "x", "5-2", "90-92", ",", "88-", "-3"):
        with pytest.raises(ValueError):
            ex.parse_points(bad, 92)
    with pytest.raises(ValueError, match=r"'5-3' runs backwards; write the range low to high \(3-5\)"):
        ex.parse_points("5-3", 92)  # both ends in range: it said "out of 0 … 91"


def test_a_sweep_journal_of_the_old_corner_rows_is_not_resumed(tmp_path, capsys):
    """A sweep's journal made before the corner emitters' rows were narrowed (its config names no rows) holds runs
    whose bleed put a third of its blood in the walls: it is refused, not resumed and mixed with new runs."""
    out = tmp_path / "sweep"
    assert experiment("sweep", "--out", out, "--points", "1,", *TINY) == 0
    config = out / "sweep-config.json"
    old = json.loads(config.read_text())
    del old["corner_rows"]
    config.write_text(json.dumps(old))
    capsys.readouterr()
    assert experiment("sweep", "--out", out, "--points", "0-1", *TINY) == 2
    assert "holds runs made with other settings (corner_rows: not recorded there" in capsys.readouterr().err


def test_sweep_records_resume_and_heatmaps(tmp_path, capsys):
    """Two of three points, then all three: only the third runs, the first two records stay byte for byte; a line
    cut short by a kill is dropped and its run done again; sweep.json has one record per (point, seed) and the three
    heatmaps exist."""
    out = tmp_path / "sweep"
    assert experiment("sweep", "--out", out, "--points", "0,1", *TINY) == 0
    journal = out / "sweep.jsonl"
    first = journal.read_text().splitlines()
    assert len(first) == 2
    capsys.readouterr()
    assert experiment("sweep", "--out", out, "--points", "0-2", *TINY) == 0
    printed = capsys.readouterr().out
    assert "2 already in" in printed and "point 2 seed 0" in printed and "point 0 seed 0" not in printed
    lines = journal.read_text().splitlines()
    assert lines[:2] == first and len(lines) == 3

    journal.write_text("\n".join(lines[:2]) + "\n" + lines[2][: len(lines[2]) // 2])  # killed mid-write
    assert experiment("sweep", "--out", out, "--points", "0-2", *TINY) == 0
    assert "1 incomplete line" in capsys.readouterr().out
    again = journal.read_text().splitlines()
    assert len(again) == 3 and ex.comparable(json.loads(again[2])) == ex.comparable(json.loads(lines[2]))

    data = json.loads((out / "sweep.json").read_text())
    assert [(r["point"], r["seed"]) for r in data["records"]] == [(0, 0), (1, 0), (2, 0)]
    assert [p["point"] for p in data["points"]] == [0, 1, 2]
    for r in data["records"]:
        assert set(ex.RECORD_KEYS) <= set(r) and r["policy"] == "mpc" and r["settings"] == SETTINGS
        assert len(r["remaining"]) == 8 + 1 and len(r["nozzle_path"]) == 8 + 1
    np.testing.assert_allclose(data["records"][2]["emitter"]["position"], wall_emitters()[2].position)
    assert data["records"][0]["emitter"]["width"] == 0.75  # a corner's row (scenes.builtin.CORNER_ROW_WIDTHS)
    for _, name, _ in ex.HEATMAPS:
        assert is_png(out / name)
    # A later command on part of the folder draws its own points, as a table draws its own seeds: sweep.json and the
    # heatmaps showed every record the journal held (all three points for a command of one).
    assert experiment("sweep", "--out", out, "--points", "1,", *TINY) == 0
    assert "1 record of this command's points and seeds; 2 other records of the journal" in capsys.readouterr().out
    data = json.loads((out / "sweep.json").read_text())
    assert [(r["point"], r["seed"]) for r in data["records"]] == [(1, 0)] and data["journal_count"] == 3
    assert [p["point"] for p in data["points"]] == [1] and data["count"] == 1


def test_sweep_runs_each_seed(tmp_path):
    """--runs 2 gives records for seeds seed and seed + 1 at each point, with different start candidates; with
    --batch 2 the two runs share one model (and the journal says so)."""
    out = tmp_path / "sweep"
    assert experiment("sweep", "--out", out, "--points", "10,", "--runs", 2, "--seed", 7, "--batch", 2, *TINY) == 0
    data = json.loads((out / "sweep.json").read_text())
    assert [(r["point"], r["seed"]) for r in data["records"]] == [(10, 7), (10, 8)]
    assert data["records"][0]["start"] != data["records"][1]["start"]
    assert [r["wall_time"]["batch"] for r in data["records"]] == [2, 2]
    assert data["points"][0]["runs"] == 2


def test_heatmap_marks_undefined_values(tmp_path):
    """A heatmap draws a tile for each point, also where the metric is undefined (a τ never reached)."""
    points = [{"point": 0, "position": [0.75, 1.0, 0.7], "tau60": None},
              {"point": 1, "position": [9.3, 1.0, 4.0], "tau60": 12.0}]
    assert is_png(plots.heatmap(tmp_path / "h.png", points, "tau60", label="tau60"))
    assert is_png(plots.heatmap(tmp_path / "none.png", points[:1], "tau60"))


@pytest.fixture(scope="module")
def pool_records():
    """Two sweep runs in a spawned pool of two workers."""
    specs = ex.sweep_specs([3, 40], 1, SETTINGS, seed=1, device="cpu")
    records = {s.key: (r, e) for s, r, e in ex.execute(specs, workers=2)}
    return specs, records


def test_same_spec_same_record_in_process_and_pool(pool_records):
    """A run gives the same record (timings aside) in this process and in a spawned pool worker."""
    specs, pool = pool_records
    here = {s.key: r for s, r, e in ex.execute(specs, workers=1)}
    assert set(here) == set(pool) == {s.key for s in specs}
    for key, (record, error) in pool.items():
        assert error is None
        assert ex.comparable(record) == ex.comparable(here[key])


def test_ray_backend_matches_pool(pool_records):
    """Sweep records from a local Ray instance equal those of the process pool (timings aside)."""
    pytest.importorskip("ray", reason="the Ray backend is optional: pip install ray to test it")
    specs, pool = pool_records
    ray_records = {s.key: (r, e) for s, r, e in ex.execute(specs, backend="ray", workers=2)}
    assert set(ray_records) == set(pool)
    for key, (record, error) in ray_records.items():
        assert error is None
        assert ex.comparable(record) == ex.comparable(pool[key][0])


def test_batched_runs_equal_single_runs(pool_records):
    """MPC runs of several points and seeds batched as the worlds of one model give record for record what each
    gives alone (timings aside), also in a pool worker; a baseline run is never batched."""
    specs, pool = pool_records
    more = specs + ex.sweep_specs([3], 1, SETTINGS, seed=2, device="cpu")  # another seed: batched too
    baseline = ex.sweep_specs([3], 1, SETTINGS, seed=1, device="cpu", policy="fixed-middle")
    tasks = ex.make_batches(more + baseline, 4)
    assert tasks[0] == more and tasks[1] == baseline[0]
    batched = {s.key: (r, e) for s, r, e in ex.execute(more, batch=4)}
    assert set(batched) == {s.key for s in more}
    alone = {s.key: r for s, r, e in ex.execute(more[2:], workers=1)}
    alone.update({key: rec for key, (rec, _) in pool.items()})
    for key, (record, error) in batched.items():
        assert error is None, error
        assert record["wall_time"]["batch"] == 3
        assert ex.comparable(record) == ex.comparable(alone[key])
    in_pool = {s.key: (r, e) for s, r, e in ex.execute(more, batch=2, workers=2)}
    for key, (record, error) in in_pool.items():
        assert error is None, error
        assert ex.comparable(record) == ex.comparable(alone[key])


def test_a_journal_from_before_a_new_physics_option_resumes_and_one_of_other_physics_does_not(tmp_path):
    """A SimParams field added since a journal was written comes at its default, which runs the physics as it was:
    the journal's records stand. A field it recorded with another value is other physics: refused, named."""
    import json

    from hemosuction.tools.experiment import Journal, JournalError, journal_config

    config = journal_config("table", "case1", {"steps": 5}, "cpu")
    Journal(tmp_path / "runs.jsonl", config).append({"key": "mpc/0", "residual": 0.1})
    path = tmp_path / "runs-config.json"
    old = json.loads(path.read_text())
    del old["sim"]["wall_friction"]  # as written before the option existed
    path.write_text(json.dumps(old))
    assert "mpc/0" in Journal(tmp_path / "runs.jsonl", config).records
    old["sim"]["adhesion"] = 500.0  # made with adhesion on
    path.write_text(json.dumps(old))
    with pytest.raises(JournalError, match=r"sim.adhesion: 500.0 there, 0.0 now"):
        Journal(tmp_path / "runs.jsonl", config)


def test_a_journal_drops_only_a_last_line_cut_short_and_refuses_one_in_the_middle(tmp_path):
    """A kill cuts only the last line short: that line is dropped (the file mended, unless read only). A line that is
    no record before others was dropped too, with the run it held, without a word: it is refused, named."""
    from hemosuction.tools.experiment import Journal, JournalError, journal_config

    config = journal_config("table", "case1", {"steps": 5}, "cpu")
    path = tmp_path / "runs.jsonl"
    for key in ("mpc/0", "mpc/1"):
        Journal(path, config).append({"key": key, "residual": 0.1})
    good = path.read_text()
    path.write_text(good + '{"key": "mpc/2", "resid')  # cut short
    reader = Journal(path, config, read_only=True)
    assert sorted(reader.records) == ["mpc/0", "mpc/1"] and reader.dropped == 1
    assert path.read_text().endswith('"resid')  # a reader leaves the file as it is
    assert Journal(path, config).dropped == 1 and path.read_text() == good  # a writer mends it
    lines = good.splitlines()
    path.write_text(lines[0][:-3] + "\n" + lines[1] + "\n")  # the first line spoiled, another after it
    with pytest.raises(JournalError, match=r"runs.jsonl: line 1 is no record \(not JSON: .*mend it or remove it"):
        Journal(path, config)
    assert path.read_text().splitlines()[1] == lines[1]  # nothing dropped
    path.write_text(good + "garbage\n")  # a whole last line, end of line and all: no kill's either
    with pytest.raises(JournalError, match=r"line 3 is no record \(not JSON: 'garbage'\)"):
        Journal(path, config)
    path.write_text(good + '{"key": 5}\n')  # JSON, but no record: it went on into a traceback
    with pytest.raises(JournalError, match=r'line 3 is no record \(not an object with a "key" of text'):
        Journal(path, config)
    from hemosuction.tools.experiment import run_record_problem

    record = json.loads(lines[0]) | {"policy": "mpc", "scene": "case1", "seed": 0, "remaining": [1.0, 0.5],
                                     "tau50": 3, "tau90": None, "tau60": 5, "path_length": 1.0, "path_length_xz": 0.9,
                                     "blood_at_t0": 40, "wall_time": {"control": 1.0}}
    assert run_record_problem(record) is None
    short = {k: v for k, v in record.items() if k not in ("residual", "tau60")}  # fields deleted by hand
    assert run_record_problem(short) == "it has no residual, tau60"
    for change, said in (({"residual": "abc"}, "its residual 'abc' is not a number"),
                         ({"seed": 1.5}, "its seed 1.5 is not an integer"), ({"tau50": "x"}, "its tau50 'x'"),
                         ({"remaining": [1, None]}, "its remaining is not a list of numbers")):
        path.write_text(json.dumps(record | change) + "\n")
        with pytest.raises(JournalError, match=f"line 1 is no record \\({re.escape(said)}"):
            Journal(path, config, check=run_record_problem)


def test_a_runs_line_gives_the_path_the_table_averages():
    """The per-run line leads with the 3-D path that the table's ``path [cm]`` row averages (it gave only the x–z
    path, so two runs' lines did not average to the table's cell), the x–z path beside it."""
    spec = ex.RunSpec("case1", "mpc", {}, seed=0)
    records = [{"policy": "mpc", "seed": i, "residual": 0.1, "tau50": 3, "tau90": None, "tau60": 4, "path_length": p,
                "path_length_xz": p - 1.0, "wall_time": {"control": 1.0}, "variants": [{}], "remaining": [1.0, 0.1],
                "start": None, "lost_particles": 0} for i, p in enumerate((7.0, 8.0))]
    lines = [ex.report_line(spec, r, None, i + 1, 2) for i, r in enumerate(records)]
    assert "path 7.00 cm (x–z 6.00)" in lines[0] and "path 8.00 cm (x–z 7.00)" in lines[1]
    table = ex.format_table(ex.summarize_table(records, ["mpc"]))
    assert "7.50" in next(line for line in table.splitlines() if line.startswith("path [cm]"))


@pytest.fixture
def fake_ray(monkeypatch):
    """A stand-in ``ray`` module (CI has none): ``init`` records its keywords and, as Ray does, installs a SIGTERM
    handler of its own."""
    import signal
    import types

    calls = []

    def init(**kwargs):
        calls.append(kwargs)
        signal.signal(signal.SIGTERM, lambda *a: None)

    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(init=init, is_initialized=lambda: False))
    return calls


@pytest.mark.parametrize("address, message", [
    ("127.0.0.1:abc", "--address '127.0.0.1:abc': expected auto, HOST:PORT"),
    ("htp://x", "--address 'htp://x': expected auto, HOST:PORT"),
    ("127.0.0.1:1", "--address 127.0.0.1:1: nothing answers at 127.0.0.1:1 within 10 s"),
])
def test_a_ray_address_that_cannot_work_is_refused_before_any_run(fake_ray, address, message):
    """A cluster address that does not parse, or where nothing answers, is refused at once (Ray's own client
    printed a traceback for the first two and retried for minutes on the third)."""
    with pytest.raises(ex.BackendError, match=re.escape(message)):
        ex.check_backend("ray", address)
    with pytest.raises(ex.BackendError, match="--address is for --backend ray"):
        ex.check_backend("pool", address)


def test_a_local_ray_is_started_anew_and_leaves_the_sigterm_handler_in_place(fake_ray):
    """A local instance is asked for with address="local" (a cluster that an earlier `ray start` left registered
    made ray.init refuse num_cpus), and the SIGTERM handler in place before ray.init is put back (Ray's own exited
    without the interrupt's clean stop: exit 134 and no word)."""
    import signal

    from hemosuction.tools.interrupts import interrupt_on_sigterm

    with interrupt_on_sigterm():
        ours = signal.getsignal(signal.SIGTERM)
        ex._start_ray(sys.modules["ray"], 3, None)
        assert signal.getsignal(signal.SIGTERM) is ours
    assert fake_ray == [{"address": "local", "num_cpus": 3, "include_dashboard": False, "log_to_driver": False}]


def test_table_takes_the_ray_backend_and_refuses_it_without_ray(tmp_path, capsys, monkeypatch):
    """`experiment table --backend ray` (the README's "a process pool or a Ray cluster"; it had no such flag):
    without the ray package it is refused before any folder is made."""
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails
    out = tmp_path / "t"
    code = experiment_cli_main(["table", "--out", str(out), "--backend", "ray", "--steps", "2"])
    assert code == 2
    assert 'table: --backend ray needs the ray package (pip install -c constraints.txt ".[ray]")' in \
        capsys.readouterr().err
    assert not out.exists()


def experiment_cli_main(argv) -> int:
    parser = argparse.ArgumentParser(prog="hemosuction")
    experiment_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["experiment", *argv])
    return args.func(args)


@pytest.mark.parametrize("prepare, message", [
    (lambda out: (out / "table.json").mkdir(parents=True),
     "is a folder, where the command writes its file table.json"),
    (lambda out: (out / "runs.jsonl").mkdir(parents=True), "is a folder, where the command writes its file runs.jsonl"),
    (lambda out: (out.mkdir(), (out / "sweep-config.json").write_text("{}")),
     "holds a sweep's files, not a table's; use another folder"),
])
def test_a_folder_the_table_cannot_be_written_in_is_refused_before_any_run(tmp_path, capsys, monkeypatch, prepare,
                                                                          message):
    """An output name taken by a folder (the table was simulated, then failed with IsADirectoryError) or a folder
    of another experiment (their files were mixed): refused before any run, naming what is in the way."""
    monkeypatch.setattr(ex, "run_journaled", lambda *a, **k: pytest.fail("a run started"))
    out = tmp_path / "t"
    prepare(out)
    assert experiment_cli_main(["table", "--out", str(out), "--policies", "fixed-middle", "--steps", "2"]) == 2
    assert message in capsys.readouterr().err


def test_an_empty_out_is_refused_not_taken_for_this_folder(capsys):
    with pytest.raises(SystemExit):
        experiment_cli_main(["table", "--out", ""])
    assert "argument --out: an empty path names no file or folder (an unset shell variable?)" in \
        capsys.readouterr().err


def test_an_interrupted_sweep_marks_its_heatmaps_partial(tmp_path, capsys, monkeypatch):
    """A sweep interrupted after one of two runs draws its heatmaps from that one: sweep.json says it is not
    complete and how many runs are missing, and the message says the heatmaps above are partial (it said "run the
    same command to go on and write the heatmaps" just after writing them, and sweep.json did not tell)."""
    real = ex.run_journaled

    def after_one(journal, specs, **kwargs):
        real(journal, specs[:1], **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, "run_journaled", after_one)
    from hemosuction.tools import plots

    titles, heatmap = [], plots.heatmap
    monkeypatch.setattr(plots, "heatmap", lambda *a, **k: (titles.append(k["title"]), heatmap(*a, **k))[1])
    out = tmp_path / "s"
    assert experiment("sweep", "--out", out, "--points", "0,1", *TINY) == 130
    # the images say so too: they are written under their final names
    assert len(titles) == 3 and all(t.endswith(" (1 of 2 runs: not complete)") for t in titles), titles
    captured = capsys.readouterr()
    assert "(1 record of this command's points and seeds; 1 of its 2 runs still missing)" in captured.out
    assert (f"sweep: interrupted; 1 of this command's runs finished and kept in {out / 'sweep.jsonl'}, the heatmaps "
            "above drawn from them (run the same command to go on and draw them in full)") in captured.err
    data = json.loads((out / "sweep.json").read_text())
    assert data["complete"] is False and data["missing_runs"] == 1


def test_a_runs_progress_line_counts_its_set_up_and_not_its_batch():
    """A run's progress line says what loading the cavity and building its walls took beside the run's own time (a
    new cavity's grid: "(0.1 s)" for a run of 7 s), as the benchmark's does, and no longer adds the batch count as
    seconds."""
    spec = ex.RunSpec(scene="case1", policy="mpc", settings=dict(SETTINGS), seed=0)
    record = {"residual": 0.1, "tau50": 3, "tau90": None, "tau60": 4, "path_length": 1.0, "path_length_xz": 0.9,
              "wall_time": {"setup": 6.8, "warmup": 0.1, "start_selection": 0.0, "control": 0.1, "batch": 4}}
    line = ex.report_line(spec, record, None, 1, 2)
    assert line.endswith("(0.2 s, and 6.8 s loading the cavity and building its walls)")
    record["wall_time"]["setup"] = 0.05
    assert ex.report_line(spec, record, None, 1, 2).endswith("(0.2 s)")


def test_a_pool_worker_leaves_ctrl_c_to_the_command():
    """Ctrl-C reaches the whole process group, the pool's workers too: a worker ignores it (the command stops the
    pool), so it prints no "Process SpawnPoolWorker-1:" traceback on the terminal (it did, and died)."""
    import multiprocessing as mp
    import os
    import signal

    with mp.get_context("spawn").Pool(1, initializer=ex._start_pool_worker, initargs=("cpu",)) as pool:
        pid = pool.apply(os.getpid)
        os.kill(pid, signal.SIGINT)
        assert pool.apply(os.getpid) == pid  # the same worker, alive (a dead one is replaced by a new process)


def test_seeds_past_the_largest_and_more_workers_than_cores_are_told(tmp_path, capsys, monkeypatch):
    """Run i of --runs N uses seed + i: a last seed past 2^32 - 1 is refused (it ran silently); a pool of more
    processes than cores gets a note."""
    assert experiment("table", "--out", tmp_path / "a", "--seed", 2**32 - 1, "--runs", 2, *TINY) == 2
    assert "the last run's seed, 4294967296, is past the largest, 4294967295" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    import os

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert experiment("table", "--out", tmp_path / "b", "--policies", "fixed-middle", "--workers", 8, *TINY) == 0
    assert "note: --workers 8 is more than the 2 core(s) this process may use: beyond 2 the runs only compete " \
           "for them" in capsys.readouterr().out
