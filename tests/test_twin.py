"""The twin experiment (mpc/twin.py, tools/twin.py, ``hemosuction experiment twin``) at tiny settings: what each
run is told of the truth, that the truth never depends on it, and the command end to end."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from hemosuction.mpc import EpisodeSettings
from hemosuction.mpc.twin import TwinSettings, run_twin
from hemosuction.scenes import resolve
from hemosuction.tools import experiment_cli
from hemosuction.tools import twin as tw

TINY = EpisodeSettings(warmup=60, steps=20, horizon=3, iterations=2, start_samples=0, lookahead=2)
FLAGS = ["--warmup", "60", "--steps", "10", "--iterations", "2", "--horizon", "3", "--start-samples", "0",
         "--device", "cpu", "--correct-every", "5", "--runs", "1"]


@pytest.fixture(scope="module")
def case1():
    return resolve("case1")


@pytest.fixture(scope="module")
def runs(case1):
    twin = TwinSettings(correct_every=5)
    return {mode: run_twin(case1, mode, TINY, twin, device="cpu") for mode in ("oracle", "open", "masks", "identify")}


def test_the_oracle_sees_the_truth_and_the_open_loop_does_not(runs):
    # The oracle's picture is the true state (its image equal but for the frame's 8-bit rounding); the open loop's
    # is its own warm-up with a third less blood.
    assert max(runs["oracle"].image_error) < 0.03
    assert min(runs["open"].image_error) > 0.2
    assert runs["oracle"].corrections == [] and runs["open"].corrections == []


def test_corrections_reduce_the_image_loss_and_the_drift(runs):
    for mode in ("masks", "identify"):
        r = runs[mode]
        assert [c["step"] for c in r.corrections] == [0, 5, 10, 15, 20]
        assert all(c["loss_after"] < 0.5 * c["loss_before"] for c in r.corrections)
        assert r.corrections[0]["added"] > 20  # the truth bled half as much again during the warm-up
        # The picture drifts less from the truth than with no correction.
        assert np.mean(r.image_error[1:]) < 0.9 * np.mean(runs["open"].image_error)


def test_wall_times_split_the_loop_from_its_corrections(runs):
    for mode, r in runs.items():
        wall = r.wall_time
        assert wall["control"] > 0 and wall["correction"] >= 0 and wall["first_correction"] >= 0, mode
        assert (wall["correction"] > 0) == (mode in ("masks", "identify"))
        assert 0.0 <= tw.correction_share(twin_record_of(r)) < 1.0


def twin_record_of(result):
    from hemosuction.mpc.twin import twin_record

    return twin_record(result)


def test_identify_estimates_the_rate_after_each_correction(runs):
    r = runs["identify"]
    assert len(r.rate_estimates) == 1 + 4 and r.rate_estimates[0] == 1.0
    assert all(0.25 <= v <= 4.0 for v in r.rate_estimates)
    assert runs["masks"].rate_estimates == [] and r.true_rate == 1.5


def test_the_truth_does_not_depend_on_what_the_controller_is_told(case1):
    # A policy that ignores the state: the truth's curve is the same whatever the controller's picture is.
    twin = TwinSettings(correct_every=5)
    curves = [run_twin(case1, mode, TINY, twin, policy="fixed-emission", device="cpu").remaining
              for mode in ("oracle", "open", "masks")]
    for c in curves[1:]:
        np.testing.assert_array_equal(c, curves[0])


def test_twin_settings_are_checked():
    with pytest.raises(ValueError, match="bleed_factor"):
        TwinSettings(bleed_factor=0.0)
    with pytest.raises(ValueError, match="correct_every"):
        TwinSettings(correct_every=0)
    with pytest.raises(ValueError, match="twin mode"):
        run_twin(resolve("case1"), "telepathy", TINY)


def experiment(*argv) -> int:
    parser = argparse.ArgumentParser(prog="hemosuction")
    experiment_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["experiment", *map(str, argv)])
    return args.func(args)


def test_experiment_twin_end_to_end_and_resumes(tmp_path, capsys):
    out = tmp_path / "twin"
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "oracle,open,masks", *FLAGS) == 0
    text = capsys.readouterr().out
    assert "| (c) correction from frames |" in text and "gap closed" in text
    data = json.loads((out / "twin.json").read_text())
    assert set(data["summary"]) == {"oracle", "open", "masks"}
    assert data["config"]["twin"]["correct_every"] == 5
    assert (out / "twin.md").read_text().startswith("**case1: twin experiment")
    assert len((out / "twin.jsonl").read_text().splitlines()) == 3
    # Again: nothing to run, the same table.
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "oracle,open,masks", *FLAGS) == 0
    assert "0 to run (3 in" in capsys.readouterr().out
    # Other physics in the same folder is refused, naming what differs.
    assert experiment("twin", "--scene", "case1", "--out", out, "--adhesion", "500", *FLAGS) == 2
    assert "adhesion" in capsys.readouterr().err


def test_experiment_twin_rejects_bad_flags(tmp_path, capsys):
    assert experiment("twin", "--out", tmp_path / "a", "--modes", "oracle,psychic", *FLAGS) == 2
    assert "--modes: unknown psychic" in capsys.readouterr().err
    assert experiment("twin", "--out", tmp_path / "b", "--scene", tmp_path / "missing.usda", *FLAGS) == 2
    assert "missing.usda" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        experiment("twin", "--out", tmp_path / "c", "--bleed-factor", "0", *FLAGS)
    assert experiment("twin", "--out", tmp_path / "d", "--policy", "nomodule:Cls", *FLAGS) == 2
    assert "cannot import module 'nomodule'" in capsys.readouterr().err
    (tmp_path / "e" / "twin.md").mkdir(parents=True)  # an output path that cannot be written: refused before any run
    assert experiment("twin", "--out", tmp_path / "e", *FLAGS) == 2
    assert "twin.md is not a file" in capsys.readouterr().err
    assert not (tmp_path / "e" / "twin.jsonl").exists()


def test_summary_reports_the_gap_closed():
    records = [{"mode": m, "residual": r, "tau50": 10, "tau90": None, "rate_estimates": [], "true_rate": 1.5,
                "image_error": [0.1], "wall_time": {"control": 1.0, "correction": 0.1, "first_correction": 0.0},
                "corrections": []}
               for m, r in (("oracle", 0.1), ("open", 0.5), ("masks", 0.2))]
    s = tw.summarise(records, ["oracle", "open", "masks"])
    assert s["masks"]["gap_closed"] == pytest.approx(0.75)
    assert s["masks"]["tau90"]["n"] == 0
    # A gap inside the seeds' spread is not turned into a fraction.
    noisy = records + [dict(records[0], residual=0.9), dict(records[1], residual=0.1)]
    s = tw.summarise(noisy, ["oracle", "open", "masks"])
    assert s["masks"]["gap_closed"] is None
    assert "gap within spread" in tw.format_twin(s, "t")
