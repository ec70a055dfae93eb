"""Plugged-in policies (``module:Class``, ``mpc.episode.plugin_policies``): held to the tool box and the step limit
like the project's own, and refused with the policy named when they return what no tool can do."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hemosuction.mpc import Episode, EpisodeSettings
from hemosuction.scenes import load_builtin
from hemosuction.tools import cli

SETTINGS = EpisodeSettings(warmup=20, steps=6, start_samples=0)


def test_a_plugged_in_policy_is_held_to_the_tool_box_and_the_step_limit():
    scene = load_builtin("case1")
    result = Episode(scene, "_plugin_policy:Teleport", SETTINGS).run()[0][0]
    lower, upper = scene.tool_min, scene.tool_max
    assert np.all(result.nozzle_path >= lower - 1e-5) and np.all(result.nozzle_path <= upper + 1e-5)
    assert np.max(np.abs(np.diff(result.nozzle_path, axis=0))) <= 0.05 + 1e-6


@pytest.mark.parametrize("plugin, message", [
    ("_plugin_policy:NaNTarget", r"policy '_plugin_policy:NaNTarget': act's target at control step 0 is not "
                                 r"finite"),
    ("_plugin_policy:WrongShape", r"act's target at control step 0 has shape \(2,\); expected \(3,\) or "
                                  r"\(1, 3\)"),
    ("_plugin_policy:NotAPolicy", r"NotAPolicy has no reset or act method"),
    ("_plugin_policy:ComplexTarget", r"act's target at control step 0 is complex"),
    ("_plugin_policy:ExitsAtStep1", r"its act raised SystemExit at control step 1: 5"),
])
def test_what_no_tool_can_do_is_refused_naming_the_policy(plugin, message):
    with pytest.raises(ValueError, match=message):
        Episode(load_builtin("case1"), plugin, SETTINGS).run()


def test_seeds_for_another_number_of_worlds_are_refused_naming_them():
    """``Episode(seeds=…)`` takes one seed per world: three seeds for two emitters, or two for the scene's one world,
    are refused before any policy is made (the plug-in was made for 2 worlds and 3 seeds, and its start's shape was
    blamed on it; two seeds and no emitters ran one world)."""
    scene = load_builtin("case1")
    with pytest.raises(ValueError, match=r"3 seeds for 2 worlds \(one world per emitter: 2 emitters\)"):
        Episode(scene, "_plugin_policy:TowardsBlood", SETTINGS, emitters=[scene.emitter] * 2, seeds=[0, 1, 2])
    with pytest.raises(ValueError, match=r"2 seeds for 1 world \(one world per emitter: the scene\)"):
        Episode(scene, "mpc", SETTINGS, seeds=[0, 1])
    assert Episode(scene, "_plugin_policy:TowardsBlood", SETTINGS, emitters=[scene.emitter] * 2,
                   seeds=[0, 1]).model.num_worlds == 2


def test_a_failing_plugin_is_not_scored_by_the_benchmark(tmp_path, capsys):
    tiny = ["--warmup", "20", "--steps", "4", "--iterations", "1", "--horizon", "2", "--start-samples", "0",
            "--lookahead", "1", "--device", "cpu", "--workers", "1"]
    code = cli.main(["benchmark", "run", "--suite", "standard", "--cavities", "trough-01", "--policies",
                     "fixed-emission,_plugin_policy:NaNTarget", "--out", str(tmp_path / "b"), *tiny])
    assert code == 1
    err = capsys.readouterr().err
    assert "act's target at control step 0 is not finite" in err
    records = [json.loads(line) for line in (tmp_path / "b" / "runs.jsonl").read_text().splitlines()]
    assert [r["policy"] for r in records] == ["fixed-emission"]


def test_runs_that_fail_the_same_way_are_reported_once(tmp_path, capsys):
    """A constructor that raises fails every run of its policy: stderr names the runs together and gives the error
    once, not once a run."""
    tiny = ["--warmup", "5", "--steps", "2", "--iterations", "1", "--horizon", "2", "--start-samples", "0",
            "--lookahead", "1", "--device", "cpu", "--workers", "1", "--runs", "2"]
    code = cli.main(["benchmark", "run", "--suite", "standard", "--cavities", "trough-01", "--policies",
                     "_plugin_policy:BrokenConstructor", "--out", str(tmp_path / "b"), *tiny])
    assert code == 1
    err = capsys.readouterr().err
    assert "2 runs failed the same way: trough-01/_plugin_policy:BrokenConstructor/seed=0, " \
           "trough-01/_plugin_policy:BrokenConstructor/seed=1:" in err
    assert err.count("making it, BrokenConstructor(...) raised") == 1


def test_failure_text_keeps_different_errors_apart():
    from hemosuction.tools.experiment import failure_text

    text = failure_text({"a": "Traceback\nValueError: x\n", "b": "ValueError: y", "c": "Traceback\nValueError: x"},
                        {"a": "run A"})
    assert text.splitlines() == ["  2 runs failed the same way: run A, c:", "    Traceback", "    ValueError: x",
                                 "  b failed:", "    ValueError: y"]


def test_the_import_hint_speaks_of_the_current_folder_only_where_it_is_not_on_the_path(monkeypatch, tmp_path):
    """A plug-in that does not import is told its folder must be on PYTHONPATH, "which the current folder is not" only
    where that is so (the hemosuction command); under ``python -m`` the current folder is on the path, and the hint
    said otherwise."""
    import sys

    from hemosuction.mpc import PolicyError
    from hemosuction.mpc.episode import check_policy

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    with pytest.raises(PolicyError, match="which the current folder is not for the hemosuction command"):
        check_policy("no_such_module_xq:P", "--policy")
    monkeypatch.setattr(sys, "path", ["", *sys.path])
    with pytest.raises(PolicyError) as info:
        check_policy("no_such_module_xq:P", "--policy")
    assert "on PYTHONPATH" in str(info.value) and "current folder" not in str(info.value)
