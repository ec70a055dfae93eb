"""``hemosuction benchmark``: the scored benchmark end to end at tiny settings on two cavities of the standard suite,
with two of the project's policies and a plugged-in one (``tests/_plugin_policy.py``): the files, every number of
the summary, the CSV and the Markdown report against the journal's records, resuming, an interrupted run, a failing
plug-in, batching, and the refusal of bad input before any simulation. Driven through ``tools.cli.main``."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from hemosuction.tools import benchmark as bm
from hemosuction.tools import cli
from hemosuction.tools import experiment as ex

TINY = ["--warmup", "20", "--steps", "5", "--iterations", "1", "--horizon", "2", "--start-samples", "0",
        "--lookahead", "1", "--device", "cpu", "--workers", "1"]
SETTINGS = {"warmup": 20, "steps": 5, "horizon": 2, "iterations": 1, "start_samples": 0, "lookahead": 1}
CAVITIES = ["trough-01", "channel-02"]
PLUGIN = "_plugin_policy:TowardsBlood"
POLICIES = ["mpc", "fixed-end", PLUGIN]
SPACING = 0.7613
"""The solver's rest spacing [cm]: one particle is SPACING³ cm³ of blood."""
PNG = b"\x89PNG\r\n\x1a\n"
ARGS = ["--suite", "standard", "--cavities", ",".join(CAVITIES), "--policies", ",".join(POLICIES), "--runs", 2,
        "--seed", 3, *TINY]


def benchmark(*argv) -> int:
    return cli.main(["benchmark", *map(str, argv)])


def lines(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Three policies × two cavities × seeds 3 and 4."""
    out = tmp_path_factory.mktemp("bench")
    assert benchmark("run", "--out", out, *ARGS) == 0
    return out, json.loads((out / "summary.json").read_text()), lines(out / "runs.jsonl")


def test_writes_every_file(bench):
    """The journal (12 runs), the two stages only, summary.json, results.csv, two PNGs and report.md."""
    out, summary, records = bench
    assert {p.name for p in out.iterdir()} == {"runs.jsonl", "runs-config.json", "plan.json", "cavities", "summary.json",
                                              "results.csv", "residuals.png", "curves.png", "report.md"}
    assert sorted(p.name for p in (out / "cavities").iterdir()) == ["channel-02.usda", "trough-01.usda"]
    for name in ("residuals.png", "curves.png"):
        assert (out / name).read_bytes()[:8] == PNG
    assert len(records) == 12 and all(set(ex.RECORD_KEYS) <= set(r) for r in records)
    assert all(r["decisions"] == [] for r in records if r["policy"] in ("mpc", "fixed-end"))  # they make no looks
    assert {(bm.cavity_name(r), r["policy"], r["seed"]) for r in records} == {
        (c, p, s) for c in CAVITIES for p in POLICIES for s in (3, 4)}
    assert all(r["settings"] == SETTINGS for r in records)
    assert summary["cavities"] == CAVITIES and summary["policies"] == POLICIES and summary["seeds"] == [3, 4]
    assert summary["settings"] == SETTINGS and summary["missing"] == []
    config = json.loads((out / "runs-config.json").read_text())
    assert config["kind"] == "benchmark" and config["suite"] == "standard"


def expected_cells(records) -> dict:
    """(cavity, policy) → the scores computed here from the journal's records."""
    out = {}
    for c in CAVITIES:
        for p in POLICIES:
            runs = sorted((r for r in records if bm.cavity_name(r) == c and r["policy"] == p), key=lambda r: r["seed"])
            left = [r["remaining"][-1] * r["blood_at_t0"] * SPACING**3 for r in runs]
            wall = [r["wall_time"]["warmup"] + r["wall_time"]["start_selection"] + r["wall_time"]["control"]
                    for r in runs]
            tau50 = [r["tau50"] for r in runs if r["tau50"] is not None]
            out[c, p] = {"residual": [r["residual"] for r in runs], "blood_left_ml": left, "wall_time": wall,
                         "path_length": [r["path_length"] for r in runs], "tau50": tau50}
    return out


def test_scores_match_the_journal(bench):
    """Every cell's mean and sample std over the seeds, the blood left in ml, the wall time and the τ's, the best
    residual per cavity and each policy's median, worst and wins, recomputed from the records."""
    _, summary, records = bench
    cells = expected_cells(records)
    # Loading the cavities and building their wall grids is summed apart: the first run of a cavity pays it, so in
    # a cell it made the policy run first look slow (fixed-middle 7.4 s, mpc 0.3 s; the other way round swapped).
    assert summary["setup_seconds"] == pytest.approx(sum(r["wall_time"]["setup"] for r in records))
    assert summary["setup_seconds"] > 0
    for (c, p), want in cells.items():
        got = summary["results"][c]["policies"][p]
        assert got["runs"] == 2 and got["seeds"] == [3, 4]
        for m in ("residual", "blood_left_ml", "wall_time", "path_length"):
            assert got[m]["mean"] == pytest.approx(np.mean(want[m]), rel=1e-12), (c, p, m)
            assert got[m]["std"] == pytest.approx(np.std(want[m], ddof=1), abs=1e-12), (c, p, m)
        assert got["tau50"]["reached"] == len(want["tau50"])
        assert got["tau50"]["mean"] == (pytest.approx(np.mean(want["tau50"])) if want["tau50"] else None)
    # The plug-in's start is drawn from the seed: its two seeds are two different runs.
    plug = [r for r in records if r["policy"] == PLUGIN and bm.cavity_name(r) == "trough-01"]
    assert plug[0]["start"] != plug[1]["start"]
    means = {k: np.mean(v["residual"]) for k, v in cells.items()}
    for c in CAVITIES:
        low = min(means[c, p] for p in POLICIES)
        best = summary["results"][c]["best"]
        assert best["residual"] == pytest.approx(low)
        assert best["policies"] == [p for p in POLICIES if means[c, p] - low <= 1e-9]
        assert best["run"]["residual"] == min(r["residual"] for r in records if bm.cavity_name(r) == c)
    for p in POLICIES:
        per = [means[c, p] for c in CAVITIES]
        t = summary["totals"][p]
        assert t["median_residual"] == pytest.approx(np.median(per))
        assert t["worst_residual"] == pytest.approx(max(per))
        assert t["wins"] == sum(p in summary["results"][c]["best"]["policies"] for c in CAVITIES)
    assert sum(t["wins"] for t in summary["totals"].values()) >= len(CAVITIES)


def test_csv_and_report_hold_the_same_numbers(bench):
    """results.csv: a row per cavity and policy with the journal's means; report.md: each policy's residual per
    cavity as 'mean ± std %' (the best in bold), its median and worst; the same text from `benchmark report`."""
    out, summary, records = bench
    cells = expected_cells(records)
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [(r["cavity"], r["policy"]) for r in rows] == [(c, p) for c in CAVITIES for p in POLICIES]
    for r in rows:
        want = cells[r["cavity"], r["policy"]]
        assert float(r["residual_mean"]) == pytest.approx(np.mean(want["residual"]), rel=1e-10)
        assert float(r["blood_left_ml_mean"]) == pytest.approx(np.mean(want["blood_left_ml"]), rel=1e-10)
        assert int(r["win"]) == (r["policy"] in summary["results"][r["cavity"]]["best"]["policies"])
    report = (out / "report.md").read_text()
    assert f"Besides: {summary['setup_seconds']:.1f} s loading the cavities and building their wall grids" in report
    table = report.split("## Residual per cavity")[1].split("##")[0]
    head = [line for line in table.splitlines() if line.startswith("| cavity")][0]
    assert head.split(" | ")[1:1 + len(POLICIES)] == [f"`{p}`" for p in POLICIES]
    for c in CAVITIES:
        row = [line for line in table.splitlines() if line.startswith(f"| {c} |")][0].strip("| ").split(" | ")
        for p, text in zip(POLICIES, row[1:]):
            values = cells[c, p]["residual"]
            want = f"{100 * np.mean(values):.1f} ± {100 * np.std(values, ddof=1):.1f} %"
            if p in summary["results"][c]["best"]["policies"]:
                want = f"**{want}**"
            assert text == want, (c, p)
    per_policy = report.split("## Per policy")[1].split("##")[0]
    for p in POLICIES:
        row = [line for line in per_policy.splitlines() if line.startswith(f"| `{p}` |")][0]
        per = [np.mean(cells[c, p]["residual"]) for c in CAVITIES]
        assert f"| {100 * np.median(per):.1f} % |" in row and f"{100 * max(per):.1f} %" in row


def test_report_command_prints_the_report(bench, capsys):
    out, _, _ = bench
    capsys.readouterr()
    assert benchmark("report", out) == 0
    assert capsys.readouterr().out == (out / "report.md").read_text()


def test_rerun_runs_nothing_new(bench, capsys):
    """The same command again: every run comes from the journal, the stages are not rewritten, the scores are the
    same."""
    out, summary, _ = bench
    journal = (out / "runs.jsonl").read_text()
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "cavities").iterdir()}
    capsys.readouterr()
    assert benchmark("run", "--out", out, *ARGS) == 0
    text = capsys.readouterr().out
    assert "12 runs, 12 already in" in text and "0 to run" in text and "[1/" not in text
    assert (out / "runs.jsonl").read_text() == journal
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cavities").iterdir()} == stamps
    again = json.loads((out / "summary.json").read_text())
    assert again["results"] == summary["results"] and again["totals"] == summary["totals"]


def test_changed_settings_are_refused(bench, capsys):
    out, _, _ = bench
    journal = (out / "runs.jsonl").read_text()
    assert benchmark("run", "--out", out, *ARGS, "--steps", 6) == 2
    err = capsys.readouterr().err
    assert "other settings (settings.steps: 5 there, 6 now)" in err
    assert (out / "runs.jsonl").read_text() == journal


@pytest.mark.parametrize("change, message", [
    (["--policies", "mpc,nope"], "--policies: unknown policy 'nope'; choose from"),
    (["--policies", "mpc,fixed-midle"], "--policies: unknown policy 'fixed-midle' (did you mean 'fixed-middle'?)"),
    (["--policies", "mpc,_plugin_policy:Missing"], "'_plugin_policy:Missing': module '_plugin_policy'"),
    (["--policies", "no_such_module_xq:Policy"], "cannot import module 'no_such_module_xq'"),
    (["--policies", "_plugin_policy:"], "written module:Class"),
    (["--policies", "./mylab/suction.py:Greedy"], "'./mylab/suction.py' is written as a file's path; a plugged-in "
                                                  "policy names its module as Python imports it, dotted and without "
                                                  ".py: suction:Greedy with PYTHONPATH=mylab, or mylab.suction:Greedy "
                                                  "with PYTHONPATH=. for a package"),
    (["--policies", "/labs/x/suction.py:Greedy"], "dotted and without .py: suction:Greedy with PYTHONPATH=/labs/x"),
    (["--policies", "mylab/random.py:Greedy"], "mylab.random:Greedy with PYTHONPATH=. for a package, or rename "
                                               "random.py: as a module of its own it would stand for Python's "
                                               "'random'"),
    (["--policies", "mpc,_plugin_policy:NotAPolicy"], "the class NotAPolicy has no reset or act method"),
    (["--policies", "mpc,_plugin_policy:ActTakesTwo"], "ActTakesTwo.act(self, state) cannot be called as an episode calls it"),
    (["--policies", "_plugin_policy:NeedsConfig"], "NeedsConfig requires config_file, which an episode cannot give"),
    (["--cavities", "trough-01,trough-99"], "--cavities: unknown trough-99; suite 'standard' has trough-01"),
    (["--suite", "nope"], "--suite: no suite 'nope' and no such folder; suites: standard, or a folder of USD "
                          "stages"),
    (["--address", "auto"], "--address is for --backend ray"),
])
def test_bad_input_is_refused_before_any_work(tmp_path, capsys, change, message):
    """Exit 2 with a message naming the flag and the name; no folder, no stage, no journal is made."""
    out = tmp_path / "new"
    args = ARGS + change  # argparse keeps the last of a repeated flag
    assert benchmark("run", "--out", out, *args) == 2
    err = capsys.readouterr().err
    assert message in err
    if "--cavities" in change:
        assert "pools-06" in err  # every name of the suite is listed
    assert not out.exists()


def test_bad_flags_and_outputs(tmp_path, capsys):
    """A bad value names its flag (argparse, exit 2); an --out that is a file is refused before any work."""
    with pytest.raises(SystemExit) as exc:
        benchmark("run", "--out", tmp_path / "x", *ARGS, "--runs", 0)
    assert exc.value.code == 2 and "--runs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        benchmark("run", "--out", tmp_path / "x", "--suite", "standard", *TINY)  # --policies is required
    assert "--policies" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert benchmark("run", "--out", tmp_path / "file", *ARGS) == 2
    assert "--out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # the cavity would start empty: every policy would score 0 %
        benchmark("run", "--out", tmp_path / "x", *ARGS, "--warmup", 0)
    assert exc.value.code == 2 and "--warmup: must be >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_report_of_a_folder_without_a_benchmark(tmp_path, capsys):
    assert benchmark("report", tmp_path) == 2
    assert "holds no benchmark" in capsys.readouterr().err
    assert benchmark("report", tmp_path / "missing") == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "sweep.jsonl").write_text("")
    assert benchmark("report", tmp_path) == 2  # a sweep's folder: say what it holds
    err = capsys.readouterr().err
    assert "holds no benchmark: it holds an experiment's journal (sweep.jsonl), no runs-config.json" in err
    assert "benchmark run" not in err  # it suggested running one there, which is refused
    (tmp_path / "runs-config.json").write_text(json.dumps({"kind": "table", "scene": "case1"}))
    assert benchmark("report", tmp_path) == 2
    assert "holds no benchmark" in capsys.readouterr().err


def interrupted_after_one(execute):
    """``experiment.execute`` that raises KeyboardInterrupt (Ctrl-C) once its first run has been handed back."""

    def interrupted(*args, **kwargs):
        for k, item in enumerate(execute(*args, **kwargs)):
            if k == 1:
                raise KeyboardInterrupt
            yield item

    return interrupted


def test_interrupt_keeps_the_journal_and_resumes(tmp_path, capsys, monkeypatch):
    """Ctrl-C after the first run: exit 130, the run is in the journal and the message says how to go on; `report`
    scores what is there; the same command then runs only the second seed."""
    real = ex.execute
    out = tmp_path / "b"
    args = ["--out", out, "--suite", "standard", "--cavities", "trough-01", "--policies", "fixed-end", "--runs", 2,
            *TINY]
    monkeypatch.setattr(ex, "execute", interrupted_after_one(real))
    assert benchmark("run", *args) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "run the same command to go on" in err
    assert f"1 of this command's 2 runs are finished (1 of them now) and kept in {out / 'runs.jsonl'} (run" in err
    assert len(lines(out / "runs.jsonl")) == 1 and not (out / "summary.json").exists()
    assert benchmark("report", out) == 0
    assert "| trough-01 |" in capsys.readouterr().out
    monkeypatch.setattr(ex, "execute", real)
    assert benchmark("run", *args) == 0
    assert "2 runs, 1 already in" in capsys.readouterr().out
    assert [r["seed"] for r in lines(out / "runs.jsonl")] == [0, 1]


def test_report_of_a_folder_interrupted_before_its_summary_shows_what_was_planned(tmp_path, capsys, monkeypatch):
    """Ctrl-C after the first of two cavities' runs: `report` lists both cavities, the second's run as not run yet."""
    out = tmp_path / "b"
    monkeypatch.setattr(ex, "execute", interrupted_after_one(ex.execute))
    assert benchmark("run", "--out", out, "--suite", "standard", "--cavities", "trough-01,channel-02", "--policies",
                     "fixed-end", *TINY) == 130
    capsys.readouterr()
    assert benchmark("report", out) == 0
    report = capsys.readouterr().out
    assert "| trough-01 |" in report and "| channel-02 |" in report
    assert "not run yet" in report and "channel-02/fixed-end/seed=0" in report


def test_a_cavity_with_runs_still_to_do_is_no_policys_win(tmp_path, capsys, monkeypatch):
    """Interrupted after the first of two policies' runs on a cavity: the one policy run there won it. Its best is
    shown, marked, and counted as nobody's win until the other policy has run there too."""
    out = tmp_path / "b"
    args = ["run", "--out", out, "--suite", "standard", "--cavities", "trough-01", "--policies",
            "fixed-end,fixed-middle", *TINY]
    monkeypatch.setattr(ex, "execute", interrupted_after_one(ex.execute))
    assert benchmark(*args) == 130
    capsys.readouterr()
    summary = bm.load_benchmark(out)
    assert summary["totals"]["fixed-end"]["wins"] == 0 and summary["results"]["trough-01"]["best"]["unfinished"]
    assert benchmark("report", out) == 0
    report = capsys.readouterr().out
    assert "No win counted yet on 1 cavity with runs still to do: trough-01 (its best so far is marked *)" in report
    assert "(fixed-end) *" in report
    monkeypatch.undo()
    assert benchmark(*args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert sum(t["wins"] for t in summary["totals"].values()) >= 1
    assert "unfinished" not in summary["results"]["trough-01"]["best"]


def test_report_lists_every_planned_run_still_missing_and_a_policy_added_later(tmp_path, capsys, monkeypatch):
    """`report` takes the last command's selection (plan.json), also after an earlier command wrote a summary: every
    run it planned and the journal lacks is missing, of a policy with runs already too; a policy that command added
    has its row, with no scores."""
    real = ex.execute
    out = tmp_path / "b"
    first = ["--out", out, "--suite", "standard", "--cavities", "trough-01,channel-02", "--runs", 2, *TINY]
    monkeypatch.setattr(ex, "execute", interrupted_after_one(real))
    assert benchmark("run", *first, "--policies", "fixed-end") == 130
    capsys.readouterr()
    assert benchmark("report", out) == 0
    report = capsys.readouterr().out
    assert "Not in the journal (not run yet, or failed earlier): 3 run(s): trough-01/fixed-end/seed=1, " \
           "channel-02/fixed-end/seed=0, channel-02/fixed-end/seed=1" in report
    assert "- seeds 0, 1; device cpu; preset paper" in report  # from the plan: no summary was written yet
    monkeypatch.setattr(ex, "execute", real)
    assert benchmark("run", *first, "--policies", "fixed-end") == 0 and (out / "summary.json").is_file()

    def interrupted_at_once(*args, **kwargs):
        raise KeyboardInterrupt
        yield

    monkeypatch.setattr(ex, "execute", interrupted_at_once)
    assert benchmark("run", *first, "--policies", "fixed-end,fixed-middle") == 130
    err = capsys.readouterr().err  # the 4 runs of fixed-end are this command's too; none of another's
    assert "4 of this command's 8 runs are finished (0 of them now) and kept in" in err and "beside" not in err
    assert benchmark("report", out) == 0
    report = capsys.readouterr().out
    assert report.startswith("# Benchmark `standard`: 2 cavities × 2 policies × 2 seed(s)")
    assert "| `fixed-middle` | – | – | – | – | 0 | 0 | – |" in report
    assert "4 run(s): trough-01/fixed-middle/seed=0, trough-01/fixed-middle/seed=1, channel-02/fixed-middle/seed=0" \
           in report
    assert benchmark("run", *first, "--policies", "fixed-middle") == 130  # none of this one's: the others beside
    assert f"0 of this command's 4 runs are finished (0 of them now) and kept in {out / 'runs.jsonl'}, beside 4 of " \
           "other commands" \
        in capsys.readouterr().err


def test_report_names_the_empty_cells_that_no_command_selected(tmp_path, capsys):
    """Two commands on one folder, each its own cavity and policy: the report's grid holds both cavities and both
    policies, and the two pairs that neither command ran showed "–" without a word; they are named, as never
    selected (none is missing: no command asked for them)."""
    out = tmp_path / "b"
    base = ["--out", out, "--suite", "standard", *TINY]
    assert benchmark("run", *base, "--cavities", "trough-01", "--policies", "fixed-end") == 0
    assert benchmark("run", *base, "--cavities", "channel-02", "--policies", "fixed-middle") == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["unselected"] == ["trough-01/fixed-middle", "channel-02/fixed-end"] and summary["missing"] == []
    assert benchmark("report", out) == 0
    assert "Never selected (empty cells: no command asked for them): 2 pair(s): trough-01/fixed-middle, " \
           "channel-02/fixed-end" in capsys.readouterr().out
    assert benchmark("run", *base, "--cavities", "trough-01,channel-02", "--policies", "fixed-end,fixed-middle") == 0
    assert json.loads((out / "summary.json").read_text())["unselected"] == []


def test_a_failing_plugin_is_reported_and_the_rest_scored(tmp_path, capsys):
    """A plug-in that fails in its runs (a non-finite target) fails them (exit 1, the reason named); the others are
    scored and the failed runs are listed as missing."""
    out = tmp_path / "b"
    code = benchmark("run", "--out", out, "--suite", "standard", "--cavities", "channel-02", "--policies",
                     "fixed-middle,_plugin_policy:NaNTarget", *TINY)
    assert code == 1
    err = capsys.readouterr().err
    assert "act's target at control step 0 is not finite" in err and "1 run failed" in err
    assert "Traceback" not in err and "episode.py" not in err  # the contract's message, not the package's frames
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["totals"]) == ["fixed-middle"]
    assert summary["missing"] == ["channel-02/_plugin_policy:NaNTarget/seed=0"]
    reason = "policy '_plugin_policy:NaNTarget': act's target at control step 0 is not finite: [nan, nan, nan]"
    assert summary["failed"] == {"channel-02/_plugin_policy:NaNTarget/seed=0": reason}
    report = (out / "report.md").read_text()
    assert f"- channel-02/_plugin_policy:NaNTarget/seed=0: {reason}" in report and "Not in the journal" not in report
    assert benchmark("report", out) == 0 and reason in capsys.readouterr().out  # kept by the report command too


def test_batched_seeds_run_their_own_policy(tmp_path, monkeypatch):
    """--batch 2 runs the two seeds of mpc-global as the worlds of one model, with mpc-global's policy (not
    mpc's), and records each seed."""
    import hemosuction.mpc as mpc

    made = []

    class Spy(mpc.Episode):
        def __init__(self, scene, policy, *args, **kwargs):
            made.append((policy, kwargs.get("seeds")))
            super().__init__(scene, policy, *args, **kwargs)

    monkeypatch.setattr(mpc, "Episode", Spy)
    out = tmp_path / "b"
    assert benchmark("run", "--out", out, "--suite", "standard", "--cavities", "trough-01", "--policies",
                     "mpc-global", "--runs", 2, "--batch", 2, *TINY) == 0
    assert made == [("mpc-global", [0, 1])]
    records = lines(out / "runs.jsonl")
    assert sorted(r["seed"] for r in records) == [0, 1]
    assert all(r["policy"] == "mpc-global" and r["wall_time"]["batch"] == 2 for r in records)


def test_ties_are_a_win_for_each():
    """Two policies with the same mean residual on a cavity both win it (shared); median, mean and worst are over
    the per-cavity means."""
    def record(cavity, policy, seed, residual):
        return {"key": f"{cavity}.usda/{policy}/point=-/seed={seed}", "policy": policy, "seed": seed,
                "residual": residual, "tau50": None, "tau90": None, "path_length": 1.0, "variants": [{}],
                "remaining": [1.0, residual], "blood_at_t0": 10, "wall_time": {"warmup": 1.0, "batch": 4}}

    records = [record("a", "p", 0, 0.2), record("a", "q", 0, 0.2), record("b", "p", 0, 0.5),
               record("b", "q", 0, 0.1), record("c", "p", 0, 0.3), record("c", "q", 0, 0.9)]
    s = bm.summarize_benchmark(records, ["a", "b", "c"], ["p", "q"], volume=2.0)
    assert s["cavities"]["a"]["best"]["policies"] == ["p", "q"]
    run = s["cavities"]["a"]["best"]["run"]
    assert (run["policy"], run["tied"]) == ("p", [{"policy": "q", "seed": 0}])
    assert s["cavities"]["b"]["best"]["run"]["tied"] == []
    from hemosuction.tools import presets

    config = bm.journal_config("standard", dict(presets.PAPER), "cpu")
    summary = bm.benchmark_summary(config, records, cavities=["a", "b", "c"], policies=["p", "q"], seeds=[0])
    report = bm.format_report(summary)
    assert "(p, seed 0; 1 more tied, also q)" in report and "(q, seed 0)" in report
    assert (s["policies"]["p"]["wins"], s["policies"]["p"]["shared_wins"]) == (2, 1)
    assert (s["policies"]["q"]["wins"], s["policies"]["q"]["shared_wins"]) == (2, 1)
    assert s["policies"]["p"]["median_residual"] == pytest.approx(0.3)
    assert (s["policies"]["q"]["worst_residual"], s["policies"]["q"]["worst_cavity"]) == (0.9, "c")
    cell = s["cavities"]["b"]["policies"]["q"]
    assert cell["blood_left_ml"]["mean"] == pytest.approx(0.1 * 10 * 2.0)
    assert cell["wall_time"]["mean"] == 1.0  # the batch count is not a time
    assert s["policies"]["p"]["runs_in_tissue"] == 0  # records without the count (older journals) count as clean


def test_a_selected_policy_without_runs_is_in_the_report_with_none():
    """A policy selected but not in the journal yet (an interrupted run, or a --policies list resumed with one more)
    keeps its row and column in the report, with no scores, and its runs are listed as missing."""
    from hemosuction.tools import presets

    records = [{"key": f"a.usda/p/point=-/seed={s}", "policy": "p", "seed": s, "residual": 0.25, "tau50": 3,
                "tau90": None, "path_length": 1.0, "variants": [{}], "remaining": [1.0, 0.25], "blood_at_t0": 10,
                "wall_time": {"warmup": 1.0, "batch": 1}} for s in (0, 1)]
    config = bm.journal_config("standard", dict(presets.PAPER), "cpu")
    summary = bm.benchmark_summary(config, records, cavities=["a"], policies=["p", "q"], seeds=[0, 1])
    assert summary["missing"] == ["a/q/seed=0", "a/q/seed=1"] and "q" not in summary["totals"]
    report = bm.format_report(summary)
    assert "| `q` | – | – | – | – | 0 | 0 | – |" in report
    # A cavity with no run yet has no best to mark (the note said each one's best was marked *).
    two = bm.format_report(bm.benchmark_summary(config, records, cavities=["a", "b"], policies=["p", "q"],
                                                seeds=[0, 1]))
    assert ("No win counted yet on 2 cavities with runs still to do: a, b (the best so far on the 1 of them with runs "
            "is marked *; the others have none yet)") in two
    header = next(line for line in report.splitlines() if line.startswith("| cavity | `p`"))
    assert header.split(" | ")[:3] == ["| cavity", "`p`", "`q`"]
    row = next(line for line in report.splitlines() if line.startswith("| a | "))
    assert row.split(" | ")[1:3] == ["25.0 ± 0.0 %", "–"]  # q's runs still to do: p's best is no win yet, not bold
    assert "25.0 % (p) *" in row and summary["totals"]["p"]["wins"] == 0


def test_runs_whose_tip_went_into_the_tissue_are_counted_and_reported(bench):
    """Every record carries the tip's steps inside the tissue (0 on these cavities, whose tool box reaches above
    their tissue); a record with steps there is counted per policy and named in the report."""
    out, _, records = bench
    records = [dict(r) for r in records]
    assert all(r["steps_in_tissue"] == 0 and 0.0 <= r["deepest_in_tissue"] < 0.1 for r in records)
    records[0] = {**records[0], "steps_in_tissue": 7, "deepest_in_tissue": 0.4}
    policy = records[0]["policy"]
    config = json.loads((out / (Path(bm.JOURNAL).stem + "-config.json")).read_text())
    cavities = sorted({bm.cavity_name(r) for r in records})
    policies = sorted({r["policy"] for r in records})
    summary = bm.benchmark_summary(config, records, cavities=cavities, policies=policies,
                                   seeds=sorted({r["seed"] for r in records}))
    assert summary["totals"][policy]["runs_in_tissue"] == 1
    assert f"in 1 run(s) of `{policy}`" in bm.format_report(summary)
    spec = SimpleNamespace(key=records[0]["key"], policy=policy, seed=records[0]["seed"])
    line = bm.progress_line(spec, records[0], None, 1, 1)
    assert line.endswith("the tip inside the tissue at 7 steps, up to 0.40 cm")
    slow = {**records[0], "wall_time": {**records[0]["wall_time"], "setup": 6.8}}  # a cavity's first run
    assert "s, and 6.8 s loading the cavity and building its walls)" in bm.progress_line(spec, slow, None, 1, 1)


def test_the_suite_folder_is_no_benchmark_folder(tmp_path, capsys):
    """``--out`` the ``--suite`` folder itself (or a folder holding it) ran, and the benchmark's files then lay with
    the stages, where no new stage could be written (it lay in a benchmark's folder): refused before anything is
    written, naming both."""
    from hemosuction.scenes.procedural import write_cavity

    mine = tmp_path / "mine"
    mine.mkdir()
    write_cavity("bowl", 3, mine / "my_bowl.usda")
    for out, said in ((mine, "is the --suite folder"), (tmp_path, f"holds the --suite folder {mine}")):
        assert benchmark("run", "--suite", mine, "--policies", "fixed-middle", "--out", out, *TINY) == 2
        assert f"--out {out}: {said}; a benchmark's files would lie with the stages" in capsys.readouterr().err
        assert sorted(p.name for p in mine.iterdir()) == ["my_bowl.usda"] and not (tmp_path / "runs.jsonl").exists()
    assert benchmark("run", "--suite", mine, "--policies", "fixed-middle", "--out", mine / "b", *TINY) == 0


def test_a_folder_of_ones_own_stages_is_a_suite(tmp_path, capsys, monkeypatch):
    """--suite DIR scores a user's own stages, named by their stems (hidden files left out); the journal names the
    folder by its name (another path to it, or the folder moved, resumes it); the benchmark folder keeps a flattened
    copy of each stage, and a stage edited since its runs is refused before anything is written."""
    from hemosuction.scenes import load
    from hemosuction.scenes.procedural import write_cavity

    mine = tmp_path / "mine"
    mine.mkdir()
    write_cavity("bowl", 3, mine / "my_bowl.usda")
    write_cavity("trough", 2, mine / "my_trough.usda", meters_per_unit=0.001, up_axis="Z")
    (mine / "notes.txt").write_text("not a stage")
    (mine / ".my_bowl.usda.swp.usda").write_text("an editor's")
    out = tmp_path / "b"
    args = ["--policies", "fixed-middle", "--out", out, *TINY]
    assert benchmark("run", "--suite", mine, *args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["suite"] == "mine/" and summary["cavities"] == ["my_bowl", "my_trough"]
    assert summary["generator"] is None  # no procedural generator behind these
    for name in ("my_bowl", "my_trough"):  # the copy is the stage, composed into one layer
        assert load(out / "cavities" / f"{name}.usda").solid_hash == load(mine / f"{name}.usda").solid_hash
    moved = tmp_path / "elsewhere" / "mine"
    mine.rename(moved.parent.mkdir() or moved)
    mine = moved
    monkeypatch.chdir(mine.parent)
    capsys.readouterr()
    assert benchmark("run", "--suite", "mine", *args) == 0
    assert "2 already in" in capsys.readouterr().out
    shutil.copytree(mine, mine.parent / "renamed")  # the same stages under another folder name: another suite
    assert benchmark("run", "--suite", "renamed", *args) == 2
    assert "(a folder suite is known by its folder's name: the folder may move, under that name)" in \
        capsys.readouterr().err
    journal = (out / "runs.jsonl").read_text()
    text = (mine / "my_bowl.usda").read_text()
    (mine / "my_bowl.usda").write_text(text.replace("hemosuction:emitter:speed = ", "hemosuction:emitter:speed = 1"))
    assert benchmark("run", "--suite", "mine", *args) == 2
    assert f"{(mine / 'my_bowl.usda').resolve()} has changed since the runs in" in capsys.readouterr().err
    assert (out / "runs.jsonl").read_text() == journal


def test_the_report_scores_the_last_selections_seeds_only(tmp_path, capsys):
    """A first command on one cavity with seeds 1–2, then a second on both cavities with seeds 0–1: the report
    named 3 seeds, scored the first cavity's fixed-end over seeds 0–2 beside fixed-middle over 0–1, and listed two
    runs of seed 2 that no command would make as "not in the journal". Now every cell is over seeds 0–1, nothing
    is missing, and the run at seed 2 is counted as not scored."""
    out = tmp_path / "b"
    first, both = ["--cavities", CAVITIES[0]], ["--cavities", ",".join(CAVITIES)]
    assert benchmark("run", "--suite", "standard", *first, "--policies", "fixed-end", "--runs", 2, "--seed", 1,
                     "--out", out, *TINY) == 0
    assert benchmark("run", "--suite", "standard", *both, "--policies", "fixed-end,fixed-middle", "--runs", 2,
                     "--out", out, *TINY) == 0
    capsys.readouterr()
    assert benchmark("report", out) == 0
    report = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seeds"] == [0, 1] and summary["missing"] == []
    assert summary["outside"] == {"runs": 1, "seeds": [2]}
    for cavity in CAVITIES:
        for policy in ("fixed-end", "fixed-middle"):
            assert summary["results"][cavity]["policies"][policy]["seeds"] == [0, 1]
    assert "× 2 seed(s)" in report and "Not in the journal" not in report
    assert "Not scored here: 1 run in the journal at 1 seed outside this selection (2;" in report


def test_a_stage_edited_before_any_run_on_it_is_taken_as_edited(tmp_path):
    """A folder whose benchmark stopped (or failed) before its first run: the user fixes a stage and runs the same
    command again. It was refused as "changed since the runs", with no run in the journal; now the copy is written
    anew. Once a run has been scored on it, an edit is refused (the test above)."""
    from hemosuction.scenes.procedural import write_cavity

    mine = tmp_path / "mine"
    mine.mkdir()
    write_cavity("bowl", 3, mine / "my_bowl.usda")
    settings = {"warmup": 20, "steps": 5, "iterations": 1, "horizon": 2, "start_samples": 0, "lookahead": 1}

    def plan():
        return bm.plan_benchmark(tmp_path / "b", suite=str(mine), cavities=bm.select_cavities(str(mine)),
                                 policies=["fixed-middle"], seeds=[0], settings=settings, device="cpu")

    plan()  # the stage copied, no run made
    text = (mine / "my_bowl.usda").read_text()
    (mine / "my_bowl.usda").write_text(text.replace("hemosuction:emitter:speed = ", "hemosuction:emitter:speed = 1"))
    fixed = bm.select_cavities(str(mine))[0].flattened()
    assert plan().todo == 1
    assert (tmp_path / "b" / "cavities" / "my_bowl.usda").read_text() == fixed
    bm.run_plan(plan())  # one run, in this process
    (mine / "my_bowl.usda").write_text(text)
    with pytest.raises(bm.BenchmarkError, match="has changed since the runs"):
        plan()


@pytest.mark.parametrize("make, message", [
    (lambda d: None, "the folder holds no USD stage"),
    (lambda d: (d / "a.usda").write_text("#usda 1.0\n"), "1 problem:\n  "),
    (lambda d: [(d / "a.usda").write_text("#usda 1.0\n"), (d / "a.usd").write_text("#usda 1.0\n")],
     "a.usd and a.usda would be the same cavity 'a'"),
    (lambda d: [(d / "a.usda").write_text("#usda 1.0\n"), (d / "b.usda").write_text("#usda 1.0\n")],
     "2 problems:"),  # every bad stage named at once
    (lambda d: (d / "x.usda").symlink_to(d / "nowhere.usda"), "x.usda: not a readable file (a broken link?)"),
])
def test_a_bad_folder_suite_is_refused_before_any_work(tmp_path, capsys, make, message):
    folder = tmp_path / "mine"
    folder.mkdir()
    make(folder)
    assert benchmark("run", "--suite", folder, "--policies", "fixed-middle", "--out", tmp_path / "b", *TINY) == 2
    assert message in capsys.readouterr().err and not (tmp_path / "b").exists()


def test_cavities_of_a_folder_suite_are_checked_alone(tmp_path):
    """--cavities on a folder suite loads and checks only the stages named: a broken stage beside them no longer
    stops their runs (it did, until the folder was cleaned); unnamed, every stage is checked, as before."""
    from hemosuction.scenes.procedural import write_cavity

    folder = tmp_path / "mine"
    folder.mkdir()
    write_cavity("bowl", 3, folder / "good.usda")
    (folder / "broken.usda").write_text("#usda 1.0\n")
    assert [c.name for c in bm.select_cavities(str(folder), ["good"])] == ["good"]
    with pytest.raises(bm.BenchmarkError, match=r"1 problem:\n  .*broken.usda"):
        bm.select_cavities(str(folder))
    with pytest.raises(bm.BenchmarkError, match=r"--cavities: unknown nope; suite .* has broken, good"):
        bm.select_cavities(str(folder), ["nope"])
    with pytest.raises(bm.BenchmarkError, match=r"1 problem:\n  .*broken.usda"):
        bm.select_cavities(str(folder), ["broken", "good"])


def test_another_suite_in_a_folder_is_named_without_the_generator():
    """Resuming a folder of one suite with another names the suites; the generator's version, which follows the suite
    (None for a folder of one's own stages), is left out ("generator: None there, 1 now" read as internals)."""
    here = bm.journal_config("mine/", {"steps": 5}, "cpu")
    there = bm.journal_config("standard", {"steps": 5}, "cpu")
    assert ex._differences(there, here) == ["suite: 'standard' there, 'mine/' now"]
    assert ex._differences(there, {**there, "generator": 2}) == ["generator: 1 there, 2 now"]


def test_a_file_as_the_suite_is_refused_as_a_file(tmp_path, capsys):
    stage = tmp_path / "one.usda"
    stage.write_text("#usda 1.0\n")
    assert benchmark("run", "--suite", stage, "--policies", "fixed-middle", "--out", tmp_path / "b", *TINY) == 2
    assert f"--suite {stage}: a file, not a folder" in capsys.readouterr().err


def test_report_of_a_journal_cut_short_says_so_and_writes_nothing(tmp_path, capsys):
    """A journal holding only a line cut short was reported "is empty"; the report names the cut line, and leaves the
    file as it was (the next run mends it)."""
    out = tmp_path / "b"
    assert benchmark("run", "--out", out, "--suite", "standard", "--cavities", "trough-01", "--policies",
                     "fixed-end", *TINY) == 0
    journal = out / "runs.jsonl"
    whole = journal.read_text()
    journal.write_text(whole[:40])
    capsys.readouterr()
    assert benchmark("report", out) == 2
    assert "runs.jsonl holds only a line cut short: a run killed while writing it" in capsys.readouterr().err
    assert len(journal.read_text()) == 40
    journal.write_text(whole + whole[:40])  # a record, then a line cut short: scored, and the cut line said
    assert benchmark("report", out) == 0
    assert "The journal's last line was cut short (a run killed while writing it): not counted" in \
        capsys.readouterr().out
    assert journal.read_text() == whole + whole[:40]
    journal.write_text(whole.replace('"residual": ', '"residual": "abc", "x": ', 1))  # a record spoiled by hand
    assert benchmark("report", out) == 2
    assert "runs.jsonl: line 1 is no record (its residual 'abc' is not a number" in capsys.readouterr().err


def test_a_folder_stage_s_load_warnings_are_printed_and_kept_in_the_report(tmp_path, capsys):
    """A user's stage with y_goal misspelt (``hemosuction:suction:ygoal``) loads with a warning naming the attribute
    meant, and is scored with the default y_goal. The benchmark printed nothing of it and kept it nowhere; it now
    prints the warning before the runs, and keeps it in report.md and summary.json (also as ``report`` rebuilds
    them)."""
    from hemosuction.scenes.procedural import write_cavity

    mine = tmp_path / "mine"
    mine.mkdir()
    write_cavity("bowl", 3, mine / "typo.usda")
    text = (mine / "typo.usda").read_text()
    assert "hemosuction:suction:yGoal" in text
    (mine / "typo.usda").write_text(text.replace("hemosuction:suction:yGoal", "hemosuction:suction:ygoal"))
    out = tmp_path / "b"
    assert benchmark("run", "--suite", mine, "--policies", "fixed-middle", "--out", out, *TINY) == 0
    printed = capsys.readouterr().out
    said = "hemosuction:suction:ygoal: not read here, ignored (did you mean hemosuction:suction:yGoal?)"
    header, _, after = printed.partition("\n")
    assert said in after.split("fixed-middle")[0]  # before the runs' progress lines
    assert said in (out / "report.md").read_text()
    kept = json.loads((out / "summary.json").read_text())["warnings"]["typo"]
    assert any(said in w and w.startswith(f"{(mine / 'typo.usda').resolve()}: ") for w in kept)  # the user's file
    assert benchmark("report", out) == 0
    assert said in capsys.readouterr().out


def test_out_at_a_folder_of_other_files_is_refused_and_a_begun_one_goes_on(tmp_path, capsys):
    """``--out`` at a folder of one's own files (the controller's code) mixed the benchmark's journal, stages and
    plots in with them. Refused before anything is written, naming some of the files; so is an experiment's. A
    benchmark folder to which a user added a note goes on."""
    mine = tmp_path / "mylab"
    mine.mkdir()
    (mine / "suction.py").write_text("class Greedy: ...\n")
    (mine / "__init__.py").write_text("")
    (mine / ".hidden").write_text("")
    args = ["--suite", "standard", "--cavities", "trough-01", "--policies", "fixed-middle", *TINY]
    assert benchmark("run", "--out", mine, *args) == 2
    assert (f"--out {mine}: holds files that no benchmark wrote (__init__.py, suction.py); a benchmark writes its "
            "journal, results and plots there: name a new or empty folder") in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == [".hidden", "__init__.py", "suction.py"]
    assert cli.main(["experiment", "table", "--scene", "case1", "--policies", "fixed-middle", "--out", str(mine),
                     *map(str, TINY)]) == 2
    assert f"--out {mine}: holds files that no table wrote" in capsys.readouterr().err
    out = tmp_path / "b"
    assert benchmark("run", "--out", out, *args) == 0
    (out / "notes.txt").write_text("my notes")
    assert benchmark("run", "--out", out, *args) == 0
    assert "1 already in" in capsys.readouterr().out


def test_a_policy_whose_runs_repeat_one_run_is_said_to_draw_nothing_from_the_seed():
    """Seeds change only Algorithm 3's draw: a baseline's runs at several seeds are one run repeated, which the
    report's "± 0.0" made look like a measured spread. The report names each policy whose runs came out the same at
    every seed on every cavity (start, path, curve), and no other: not one with any spread, nor one whose seeds
    started apart and scored alike, nor one run at a single seed."""
    from hemosuction.tools import presets

    def record(cavity, policy, seed, residual):
        return {"key": f"{cavity}.usda/{policy}/point=-/seed={seed}", "policy": policy, "seed": seed,
                "residual": residual, "tau50": None, "tau90": None, "path_length": 1.0, "variants": [{}],
                "remaining": [1.0, residual], "blood_at_t0": 10, "wall_time": {"warmup": 1.0}}

    records = [record(c, "fixed", s, 0.1 + 0.3 * k) for k, c in enumerate("ab") for s in (0, 1)]
    records += [record(c, "drawn", s, 0.2 + 0.1 * s) if c == "a" else record(c, "drawn", s, 0.5)
                for c in "ab" for s in (0, 1)]
    # the same score at each seed from another start: a different run (a tester's mpc at one control step)
    records += [{**record(c, "started", s, 0.4), "start": [1.0 + s, 1.0, 2.0]} for c in "ab" for s in (0, 1)]
    config = bm.journal_config("standard", dict(presets.PAPER), "cpu")
    policies = ["fixed", "drawn", "started"]
    summary = bm.benchmark_summary(config, records, cavities=["a", "b"], policies=policies, seeds=[0, 1])
    assert summary["repeats_one_run"] == ["fixed"]
    report = bm.format_report(summary)
    assert ("Every run of `fixed` came out the same at each seed, on every cavity (the same start, path and curve: "
            "± 0.0)") in report
    one = bm.format_report(bm.benchmark_summary(config, [r for r in records if r["seed"] == 0], cavities=["a", "b"],
                                                policies=policies, seeds=[0]))
    assert "came out the same at each seed" not in one
