"""The twin experiment (mpc/twin.py, tools/twin.py, ``hemosuction experiment twin``) at tiny settings: what each
run is told of the truth, that the truth never depends on it, and the command end to end."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest

from hemosuction.mpc import EpisodeSettings
from hemosuction.mpc.twin import FILL_VISIBLE, TwinSettings, fill_visibility_note, run_twin, twin_record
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
        # (The adhesion's replays may well cost more than this tiny loop: four 5-step passes against 3-step plans.)
        # The controller's time: its policy and its simulation; the truth's steps and frames are the world's.
        assert 0.0 < wall["policy"] and 0.0 < wall["truth"] and wall["policy"] + wall["truth"] < wall["control"]
        mine = wall["control"] - wall["truth"]
        assert tw.correction_share(twin_record_of(r)) == pytest.approx(wall["correction"] / mine)
        share = tw.correction_share(twin_record_of(r)) - wall.get("identification", 0.0) / mine
        assert share >= 0.0  # (no upper bound: how the two times compare is a measurement, `bench correct`'s)


def twin_record_of(result):
    from hemosuction.mpc.twin import twin_record

    return twin_record(result)


def test_identify_estimates_the_rate_after_each_correction(runs):
    r = runs["identify"]
    assert len(r.rate_estimates) == 1 + 4 and r.rate_estimates[0] == 1.0
    assert all(0.25 <= v <= 4.0 for v in r.rate_estimates)
    assert runs["masks"].rate_estimates == [] and r.true_rate == 1.5


def test_identify_records_the_adhesion_estimates(runs):
    r = runs["identify"]
    assert r.true_adhesion == 1500.0 and r.adhesion_estimates[0] == 500.0
    assert len(r.adhesion_estimates) == 1 + 4 and len(r.adhesion_updates) == 4
    assert [u["step"] for u in r.adhesion_updates] == [5, 10, 15, 20]
    assert all(50.0 <= v <= 3000.0 for v in r.adhesion_estimates)
    assert all(u["replays"] >= 1 and u["loss_best"] <= u["loss_before"] for u in r.adhesion_updates)
    assert 0.0 < r.wall_time["identification"] <= r.wall_time["correction"]
    assert runs["masks"].adhesion_estimates == [] and "identification" not in runs["masks"].wall_time
    record = twin_record_of(r)
    assert record["adhesion_estimates"] == r.adhesion_estimates and record["true_adhesion"] == 1500.0
    summary = tw.summarise([{"seed": 0, **twin_record_of(x)} for x in runs.values()], list(runs))
    assert summary["identify"]["adhesion_estimate"]["mean"] == r.adhesion_estimates[-1]
    assert summary["identify"]["true_adhesion"] == 1500.0 and summary["masks"]["adhesion_estimate"]["n"] == 0
    table = tw.format_twin(summary, "t")
    assert f"| {r.adhesion_estimates[-1]:.0f} (true 1500) |" in table and "adhesion [cm/s²]" in table


def test_the_replay_at_the_estimate_is_the_controllers_own_simulation(case1):
    """The estimator replays the k steps since a correction from the state it left: at the current estimate the
    replay ends where the controller's simulation is (the image error the run records before the correction is the
    replay's, to float rounding), and its gradient in the adhesion is finite and not zero."""
    from hemosuction.mpc import identification as ident

    seen = {}
    original = ident.AdhesionEstimator.update

    def spy(self, nozzle, observed):
        if not seen:
            seen["replay"] = self.loss_and_grad(self.adhesion, nozzle, observed)
            depth = self.view.depth(self.rollout.final_state)[0]
            seen["error"] = float(np.sum(np.abs(depth - observed)) / np.sum(observed))
        return original(self, nozzle, observed)

    ident.AdhesionEstimator.update = spy
    try:
        settings = EpisodeSettings(warmup=60, steps=6, horizon=3, iterations=2, start_samples=0, lookahead=2)
        r = run_twin(case1, "identify", settings, TwinSettings(correct_every=5), device="cpu")
    finally:
        ident.AdhesionEstimator.update = original
    assert seen["error"] == pytest.approx(r.image_error[1], rel=1e-6)
    loss, grad = seen["replay"]
    assert np.isfinite(grad) and grad != 0.0 and loss > 0.0


@pytest.mark.parametrize("truth, prior", [(1500.0, 300.0), (0.0, 1500.0)], ids=["rises", "falls"])
def test_the_adhesion_estimate_moves_toward_the_truth(case1, truth, prior):
    """The truth's adhesion 1500 cm/s² from a prior of 300, and none (0) from a prior of 1500, the truth's other
    physics the controller's own (to see the adhesion alone), both with the smooth wall normals that make the
    adhesion's gradient right: after four corrections the estimate has moved the right way by a clear factor (it
    has not arrived: one correction moves it by at most 1.57×). (With the cell normals, whose gradient of the
    adhesion is off and can have the wrong sign, it wanders: 1500 → 1291, 1392, 1198, 1392 from above.)"""
    settings = EpisodeSettings(warmup=200, steps=40, horizon=3, iterations=2, start_samples=0, lookahead=2)
    twin = TwinSettings(correct_every=10, adhesion=truth, xsph_viscosity=0.0, bleed_factor=1.0,
                        adhesion_prior=prior, wall_normals="smooth")
    estimates = np.asarray(run_twin(case1, "identify", settings, twin, device="cpu").adhesion_estimates)
    assert len(estimates) == 5 and estimates[0] == prior
    if truth > prior:
        assert estimates[-1] > 1.5 * prior, estimates
    else:
        assert estimates[-1] < 0.8 * prior, estimates


def test_watch_sees_every_step_of_both_simulations(case1):
    calls = []

    def watch(k, truth, own, nozzle):
        calls.append((k, truth.step_index(), own.step_index(), np.asarray(nozzle).copy(),
                      int(np.sum(truth.particle_status.numpy() == 1))))

    settings = EpisodeSettings(warmup=60, steps=8, horizon=3, iterations=2, start_samples=0, lookahead=2)
    r = run_twin(case1, "masks", settings, TwinSettings(correct_every=4), device="cpu", watch=watch)
    assert [c[0] for c in calls] == list(range(-1, 8))
    assert [c[1] for c in calls] == [60 + k + 1 for k in range(-1, 8)]
    assert [c[2] for c in calls] == [c[1] for c in calls]
    np.testing.assert_allclose(np.array([c[3] for c in calls]), r.nozzle_path, atol=1e-6)
    below = np.array([c[4] for c in calls], dtype=float)
    np.testing.assert_allclose(below / below[0], r.remaining)


def test_the_sparse_oracle_is_told_the_true_state_every_k_steps_only(case1):
    """oracle-k (a′): the controller's simulation is the truth's at t0 and after every K-th step (same particles,
    same positions), and drifts in between; its image error is measured before each placement, so it shows that
    drift (the oracle's, measured after, is the frame's rounding)."""
    seen = {}

    def watch(k, truth, own, nozzle):
        alive = [s.particle_status.numpy() == 1 for s in (truth, own)]
        xs = [np.sort(s.particle_x.numpy()[a][:, 1]) for s, a in zip((truth, own), alive)]
        seen[k] = len(xs[0]) == len(xs[1]) and np.allclose(xs[0], xs[1], atol=1e-5)

    settings = EpisodeSettings(warmup=60, steps=10, horizon=3, iterations=2, start_samples=0, lookahead=2)
    r = run_twin(case1, "oracle-k", settings, TwinSettings(correct_every=5), device="cpu", watch=watch)
    assert [k for k, same in seen.items() if same] == [-1, 4, 9]
    assert len(r.image_error) == 2 and min(r.image_error) > 0.03 and r.corrections == []


def test_a_camera_that_sees_part_of_the_fill_is_warned_of(case1):
    """A camera tilted 45° over case1 shows about two thirds of what the controller's own simulation bled over the
    fill's window (walls hide the rest) and its fill reads the bleed 15 % low (1.27 against 1.5): the fill says how
    much it saw, and the note names the cause. Straight down it sees it all (the fill test above)."""
    from _helpers import tilted_camera

    settings = EpisodeSettings(warmup=60, steps=1, horizon=3, iterations=1, start_samples=0, lookahead=2)
    r = run_twin(case1, "identify", settings, TwinSettings(adhesion_prior=0.0, fill_window=30), device="cpu",
                 camera=tilted_camera(case1, 45.0))
    assert r.fill["visible"] < FILL_VISIBLE and r.fill["rate"] < 0.9 * 1.5
    note = fill_visibility_note(r.fill)
    assert note.startswith(f"the camera shows {r.fill['visible']:.0%} of the volume the controller's own simulation "
                           "bled over the fill's 30 steps (walls or the image's edge hide part of the pool")
    assert fill_visibility_note({"steps": 30, "visible": 1.0 / FILL_VISIBLE + 0.01}) is not None  # or more
    assert fill_visibility_note({"steps": 30}) is None  # not watched: nothing to say
    half = fill_visibility_note({"steps": 30, "visible": 0.51, "readable": 0.5})  # half the frame black, not walls
    assert "(50% of the pixels could not be read in both frames (black, or not blood over tissue))" in half


def test_the_known_diagnostic_plans_on_the_truths_physics_and_bleed(case1):
    """known (d*): corrected as masks, but the controller's simulation steps with the truth's adhesion, viscosity
    and bleed, so between two frames its picture stays on the truth's (the frame's 8-bit rounding) where masks'
    drifts, and it bleeds what the truth bleeds."""
    settings = EpisodeSettings(warmup=60, steps=10, horizon=3, iterations=2, start_samples=0, lookahead=2)
    twin = TwinSettings(correct_every=5)
    alive = {}

    def watch(k, truth, own, nozzle):
        alive.setdefault(mode, []).append([int((s.particle_status.numpy() == 1).sum()) for s in (truth, own)])

    runs = {}
    for mode in ("masks", "known"):
        runs[mode] = run_twin(case1, mode, settings, twin, device="cpu", watch=watch)
    known, masks = runs["known"], runs["masks"]
    assert len(known.corrections) == len(masks.corrections) == 3  # t0, after steps 5 and 10
    assert max(known.image_error[1:]) < 0.02 < min(masks.image_error[1:])
    lag = {m: max(t - o for t, o in counts) for m, counts in alive.items()}
    assert lag["known"] == 0 < lag["masks"], lag  # masks' simulation bleeds the scene's rate, 2/3 of the truth's
    assert known.rate_estimates == [] and known.adhesion_estimates == []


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
    with pytest.raises(ValueError, match="adhesion_prior"):
        TwinSettings(adhesion_prior=10.0)
    with pytest.raises(ValueError, match="TwinSettings.wall_normals"):
        TwinSettings(wall_normals="bumpy")
    with pytest.raises(ValueError, match="twin mode"):
        run_twin(resolve("case1"), "telepathy", TINY)
    with pytest.raises(ValueError, match="TwinSettings.metered_suction"):
        TwinSettings(metered_suction="yes")
    from hemosuction.mpc.twin import run_observed

    with pytest.raises(ValueError, match="metered_suction: frames from elsewhere come with no suction meter"):
        run_observed(resolve("case1"), lambda step: None, "identify", TINY, TwinSettings(metered_suction=True),
                     device="cpu")


def test_a_metered_suction_line_takes_the_suctions_mismatch_out_of_the_bleed_rate(case1):
    """With the truth's lifted volume known, the bleed's balance of each window no longer charges the bleed with
    what the truth's suction removed beyond the controller's: on case1 the estimate reaches the true 1.5 within 5 %
    (without the meter the balances of the later windows fall within the dead band and it stays where the first
    left it, 1.19), and the run is the same otherwise (the same nozzle path until the rate first differs)."""
    settings = EpisodeSettings(warmup=60, steps=50, horizon=3, iterations=2, start_samples=0, lookahead=2)
    plain, metered = (run_twin(case1, "identify", settings, TwinSettings(correct_every=10, metered_suction=m),
                               device="cpu") for m in (False, True))
    assert metered.rate_estimates[1] == plain.rate_estimates[1]  # the first window: both suctions lifted alike
    assert abs(metered.rate_estimates[-1] - 1.5) < 0.05 * 1.5
    assert abs(metered.rate_estimates[-1] - 1.5) < 0.5 * abs(plain.rate_estimates[-1] - 1.5)
    np.testing.assert_array_equal(metered.nozzle_path[:11], plain.nozzle_path[:11])


def test_watching_the_fill_gives_the_bleed_rate_before_the_suction_starts(case1):
    """With ``fill_window``, run identify balances the frames 30 steps before t0 and at t0, the cavity filling with
    the suction off: the estimate at t0 is within 5 % of the truth's 1.5 (the scene's rate is 1; without the fill
    the first window's balance, the suction on, gives 1.19 on this run), and the later windows, weighed by their
    variance, keep it there. The other runs do not watch the fill; a window as long as the warm-up is refused."""
    settings = EpisodeSettings(warmup=60, steps=30, horizon=3, iterations=2, start_samples=0, lookahead=2)
    twin = TwinSettings(correct_every=10, fill_window=30)
    watched = run_twin(case1, "identify", settings, twin, device="cpu")
    plain = run_twin(case1, "identify", settings, TwinSettings(correct_every=10), device="cpu")
    fill = watched.fill
    assert fill["steps"] == 30 and fill["predicted"] == pytest.approx(30.0, abs=3.0)  # the scene's 1 a step
    assert fill["visible"] == pytest.approx(1.0, abs=0.05) and fill_visibility_note(fill) is None  # straight down
    assert fill["seen"] == pytest.approx(45.0, abs=3.0) and fill["rate"] == watched.rate_estimates[1]
    assert watched.rate_estimates[0] == 1.0 and len(watched.rate_estimates) == len(plain.rate_estimates) + 1
    assert all(abs(r - 1.5) < 0.05 * 1.5 for r in watched.rate_estimates[1:])
    assert abs(plain.rate_estimates[1] - 1.5) > 0.1 * 1.5 and plain.fill == {}
    assert tw.rate_after({**twin_record(watched), "seed": 0}, 10) == watched.rate_estimates[2]
    masks = run_twin(case1, "masks", TINY, twin, device="cpu")
    assert masks.fill == {} and masks.rate_estimates == []
    with pytest.raises(ValueError, match=r"fill_window = 60: the fill is watched during the warm-up \(EpisodeSettings.warmup = 60\), which must"):
        run_twin(case1, "identify", settings, TwinSettings(fill_window=60), device="cpu")
    with pytest.raises(ValueError, match="TwinSettings.fill_window"):
        TwinSettings(fill_window=-1)


def test_a_fill_whose_true_bleed_had_ended_is_held_at_its_bound_and_says_so(case1):
    """The truth's bleed emits its last particle (60 = 1.5 × 40) at step 40 of a 60-step warm-up: the fill's window
    (steps 45–60) sees no bleed while the controller's bleeds on at 1, so the balance says 0 a step; the estimate is
    held at its bound (a quarter of the scene's rate), and the record says both."""
    short = dataclasses.replace(case1, emitter=dataclasses.replace(case1.emitter, max_particles=40))
    settings = EpisodeSettings(warmup=60, steps=10, horizon=3, iterations=2, start_samples=0, lookahead=2)
    r = run_twin(short, "identify", settings, TwinSettings(fill_window=15, adhesion_prior=0.0), device="cpu")
    assert r.fill["seen"] == pytest.approx(0.0, abs=1.0) and r.fill["predicted"] == pytest.approx(15.0, abs=3.0)
    assert r.fill["rate"] == 0.25 and r.fill["bounded"] < 0.25 and r.fill["truth_bleed_ended"] is True
    assert r.fill["frames"] == [45, 60] and r.fill["readable"] == 1.0 and r.fill["bounds"] == [0.25, 4.0]


def test_a_short_fill_window_is_said_to_be_noisy(case1):
    from hemosuction.mpc.twin import fill_note

    assert "fewer than 5 of the bleed's rows (one every 3 steps" in fill_note(case1.emitter, 10)
    assert "off by up to 0.3 particles a step; give 15 or more" in fill_note(case1.emitter, 10, 200)
    assert fill_note(case1.emitter, 15) is None and fill_note(case1.emitter, 0) is None
    # case1 bleeds its 500 particles by step 500: a warm-up of 600 watches it stopped, one of 520 watches it stop.
    assert "all its 500 particles (maxParticles) by step 500, before t0 (the warm-up's 600 steps), so the window " \
           "sees it stopped: give a shorter --warmup" in fill_note(case1.emitter, 50, 600)
    assert "sees it stop:" in fill_note(case1.emitter, 50, 520) and fill_note(case1.emitter, 50, 500) is None


def experiment(*argv) -> int:
    parser = argparse.ArgumentParser(prog="hemosuction")
    experiment_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["experiment", *map(str, argv)])
    return args.func(args)


def test_experiment_twin_with_the_suction_metered(tmp_path, capsys):
    """--metered-suction reaches run identify, the journal's settings and the table's title; a folder of runs
    without it is refused, not mixed."""
    out = tmp_path / "twin"
    flags = [*FLAGS, "--modes", "identify", "--adhesion-prior", "0"]
    assert experiment("twin", "--scene", "case1", "--out", out, *flags, "--metered-suction") == 0
    text = capsys.readouterr().out
    assert "run identify: the suction is metered" in text
    data = json.loads((out / "twin.json").read_text())
    assert data["config"]["twin"]["metered_suction"] is True
    assert "; (d) with the suction metered**" in (out / "twin.md").read_text().splitlines()[0]
    # The same folder's settings over a table without a (d) row: no heading about (d)'s meter.
    (other := tmp_path / "other").mkdir()
    opened = [{**r, "mode": "open"} for r in data["records"]]
    tw.write_twin(other, scene="case1", config=data["config"], records=opened, modes=["open"])
    heading = (other / "twin.md").read_text().splitlines()[0]
    assert "twin experiment" in heading and "metered" not in heading, heading
    assert experiment("twin", "--scene", "case1", "--out", out, *flags) == 2
    assert "metered_suction" in capsys.readouterr().err


def test_experiment_twin_watching_the_fill(tmp_path, capsys):
    """--fill-window reaches run identify (its record's fill), the journal's settings and the table's title."""
    out = tmp_path / "twin"
    flags = [*FLAGS, "--modes", "identify", "--adhesion-prior", "0", "--fill-window", "20"]
    assert experiment("twin", "--scene", "case1", "--out", out, *flags) == 0
    assert "the camera watches the fill's last 20 steps before t0" in capsys.readouterr().out
    data = json.loads((out / "twin.json").read_text())
    assert data["config"]["twin"]["fill_window"] == 20
    (record,) = data["records"]
    assert record["fill"]["steps"] == 20 and record["fill"]["rate"] == record["rate_estimates"][1]
    assert "; (d) watching the fill's last 20 steps**" in (out / "twin.md").read_text().splitlines()[0]
    # --adhesion-prior 0: the adhesion is not identified, and the row does not say it is.
    assert "| (d) correction + bleed rate | " in (out / "twin.md").read_text()
    # A bleed that has ended before the window (40 particles, out by step 40 of 60): said before and after the run.
    from importlib.resources import files

    stage = tmp_path / "short.usda"
    stage.write_text((files("hemosuction.scenes") / "data" / "case1.usda").read_text().replace(
        "hemosuction:emitter:maxParticles = 500", "hemosuction:emitter:maxParticles = 40"))
    assert experiment("twin", "--scene", stage, "--out", tmp_path / "short", *flags) == 0
    text = capsys.readouterr().out
    assert "warning: --fill-window 20: the scene's bleed has emitted all its 40 particles (maxParticles) by step 40" \
        in text
    assert "    warning: the fill balance gives " in text and "held at the bound 0.25; the truth's bleed had emitted " \
        "all its particles by t0" in text
    # Another mode into the folder: refused without the flag (another setting), with the way to give it.
    assert experiment("twin", "--scene", "case1", "--out", out, *FLAGS, "--modes", "masks") == 2
    assert "runs of other modes join such a folder with its --fill-window / --metered-suction given as there" in \
        capsys.readouterr().err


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
    # A folder written before a TwinSettings field existed (its config lacks it) resumes: its runs are the default's.
    config_path = out / "twin-config.json"
    config = json.loads(config_path.read_text())
    del config["twin"]["rate_band"]
    config_path.write_text(json.dumps(config))
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "oracle,open,masks", *FLAGS) == 0
    assert "0 to run (3 in" in capsys.readouterr().out
    # Fewer modes asked for: the table still has every mode the journal holds (it lost the others' rows).
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "oracle", *FLAGS) == 0
    assert "the table also has open, masks: runs of these seeds in the journal" in capsys.readouterr().out
    assert set(json.loads((out / "twin.json").read_text())["summary"]) == {"oracle", "open", "masks"}
    # One more seed of the oracle only: the rows now hold different seed counts, and the note says which.
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "oracle", *FLAGS, "--runs", "2") == 0
    assert "(seeds per mode: oracle 2, open 1, masks 1 of 2; each row is the mean over its own)" in \
        capsys.readouterr().out
    # Other physics in the same folder is refused, naming what differs.
    assert experiment("twin", "--scene", "case1", "--out", out, "--adhesion", "500", *FLAGS) == 2
    assert "adhesion" in capsys.readouterr().err
    assert data["config"]["twin"]["wall_normals"] == "cell"  # the tables' physics unless asked
    assert experiment("twin", "--scene", "case1", "--out", out, "--wall-normals", "smooth", *FLAGS) == 2
    assert "wall_normals" in capsys.readouterr().err


def test_experiment_twin_interrupted_says_what_it_kept(tmp_path, capsys, monkeypatch):
    """Ctrl-C before any run finished: exit 130 and "no run had finished"; after one: how many runs the journal
    keeps."""
    import hemosuction.mpc.twin as twin_module

    real, calls = twin_module.run_twin, []

    def interrupted_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    def interrupted_first(*args, **kwargs):
        raise KeyboardInterrupt

    out = tmp_path / "twin"
    monkeypatch.setattr(twin_module, "run_twin", interrupted_first)
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "open,masks", *FLAGS) == 130
    assert "interrupted; no run had finished (run the same command to start again)" in capsys.readouterr().err
    monkeypatch.setattr(twin_module, "run_twin", interrupted_second)
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "open,masks", *FLAGS) == 130
    assert f"interrupted; 1 finished run kept in {out / 'twin.jsonl'}" in capsys.readouterr().err


def test_experiment_twin_rejects_bad_flags(tmp_path, capsys):
    assert experiment("twin", "--out", tmp_path / "a", "--modes", "oracle,psychic", *FLAGS) == 2
    assert "--modes: unknown psychic" in capsys.readouterr().err
    assert experiment("twin", "--out", tmp_path / "a", "--modes", "oracel", *FLAGS) == 2
    assert "--modes: unknown oracel (did you mean oracle?)" in capsys.readouterr().err
    assert experiment("twin", "--out", tmp_path / "a", "--modes", "oracle,open,oracle", *FLAGS) == 2
    assert "--modes: oracle given more than once" in capsys.readouterr().err
    assert experiment("twin", "--out", tmp_path / "a", "--modes", "oracle,open", "--metered-suction", *FLAGS) == 2
    assert "--metered-suction is for run identify" in capsys.readouterr().err
    assert experiment("twin", "--out", tmp_path / "a", "--modes", "oracle,open", "--fill-window", "20", *FLAGS) == 2
    assert "--fill-window is for run identify" in capsys.readouterr().err
    assert experiment("twin", "--out", tmp_path / "a", "--modes", "identify", "--fill-window", "60", *FLAGS) == 2
    assert "--fill-window 60: the fill is watched during the warm-up (--warmup 60), which must be longer than the window" in \
        capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert experiment("twin", "--out", tmp_path / "b", "--scene", tmp_path / "missing.usda", *FLAGS) == 2
    assert "missing.usda" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        experiment("twin", "--out", tmp_path / "c", "--bleed-factor", "0", *FLAGS)
    with pytest.raises(SystemExit):
        experiment("twin", "--out", tmp_path / "c", "--wall-normals", "bumpy", *FLAGS)
    assert "--wall-normals: invalid choice: 'bumpy'" in capsys.readouterr().err
    assert experiment("twin", "--out", tmp_path / "d", "--policy", "nomodule:Cls", *FLAGS) == 2
    assert "cannot import module 'nomodule'" in capsys.readouterr().err
    (tmp_path / "e" / "twin.md").mkdir(parents=True)  # an output path that cannot be written: refused before any run
    assert experiment("twin", "--out", tmp_path / "e", *FLAGS) == 2
    assert "twin.md is a folder, where the command writes its file twin.md" in capsys.readouterr().err
    assert not (tmp_path / "e" / "twin.jsonl").exists()


def test_a_given_start_replaces_the_start_search(case1):
    given = np.array([3.0, 1.3, 2.0])
    settings = EpisodeSettings(warmup=60, steps=3, horizon=3, iterations=2, start_samples=2, lookahead=2)
    result = run_twin(case1, "open", settings, TwinSettings(correct_every=5), device="cpu", start=given)
    assert np.allclose(result.nozzle_path[0], given, atol=1e-6)  # inside the tool box: kept as it is
    assert result.wall_time["start_selection"] < 0.05  # no candidates were run
    with pytest.raises(ValueError, match="policy mpc"):
        run_twin(case1, "open", settings, device="cpu", policy="mpc-global", start=given)
    with pytest.raises(ValueError, match="finite point"):
        run_twin(case1, "open", settings, device="cpu", start=[1.0, np.nan, 2.0])


def test_experiment_twin_with_a_shared_start(tmp_path, capsys):
    """Every mode of a seed starts where its oracle run started; the oracle runs first even if listed last."""
    out = tmp_path / "shared"
    flags = [f for f in FLAGS if f not in ("--start-samples", "0", "--runs", "1")]
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "open,masks,oracle", "--shared-start",
                      "--start-samples", "3", "--lookahead", "2", "--runs", "2", *flags) == 0
    data = json.loads((out / "twin.json").read_text())
    assert data["config"]["shared_start"] is True
    assert "every mode of a seed from the oracle's start" in (out / "twin.md").read_text().splitlines()[0]
    default = np.asarray(resolve("case1").suction.start, dtype=float)
    for seed in (0, 1):
        mine = {r["mode"]: r["start"] for r in data["records"] if r["seed"] == seed}
        assert mine["open"] == mine["masks"] == mine["oracle"]
        assert not np.allclose(mine["oracle"], default)  # Algorithm 3 chose it
    lines = [json.loads(line)["mode"] for line in (out / "twin.jsonl").read_text().splitlines()]
    assert lines[0] == "oracle" and lines[3] == "oracle"
    capsys.readouterr()
    assert experiment("twin", "--scene", "case1", "--out", tmp_path / "g", "--modes", "open", "--shared-start",
                      *FLAGS) == 2
    assert "--shared-start: the oracle's run of seed 0 chooses its start; add oracle to --modes" in \
        capsys.readouterr().err
    assert experiment("twin", "--scene", "case1", "--out", tmp_path / "h", "--shared-start", "--policy",
                      "mpc-global", *FLAGS) == 2
    assert "--shared-start is for --policy mpc" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()  # refused before the folder was made
    # A folder made without the flag is not resumed with it (its runs chose their own starts).
    assert experiment("twin", "--scene", "case1", "--out", out, "--modes", "open,masks,oracle", "--start-samples",
                      "3", "--lookahead", "2", "--runs", "2", *flags) == 2
    assert "(--shared-start: on there, off now)" in capsys.readouterr().err


def test_summary_reports_the_gap_closed():
    """The share of the gap b − a that a mode closes, where the gap exceeds the seeds' spread; one seed (a spread of
    0, so any gap passed: "200 %" of a gap of 0.3 points) gives none, and the table says why."""
    base = {"tau50": 10, "tau90": None, "rate_estimates": [], "true_rate": 1.5, "image_error": [0.1],
            "wall_time": {"control": 1.0, "correction": 0.1, "first_correction": 0.0}, "corrections": []}
    one = [dict(base, mode=m, seed=0, residual=r) for m, r in (("oracle", 0.1), ("open", 0.5), ("masks", 0.2))]
    s = tw.summarise(one, ["oracle", "open", "masks"])
    assert s["masks"]["gap_closed"] is None and s["masks"]["one_seed"]
    table = tw.format_twin(s, "t")
    assert "| – (one seed: no spread to judge the gap by) |" in table
    assert "| (c) correction from frames | 20.0 | 10 | – |" in table and "± 0.0" not in table  # no spread of one
    assert "One seed: no spread (±) is given." in table and "± is the standard deviation" not in table
    paired = tw.summarise(one, ["oracle", "open", "masks"], paired=True)
    assert paired["masks"]["gap_closed"] is None and "one seed" in tw.format_twin(paired, "t")
    records = one + [dict(r, seed=1, residual=r["residual"] + 0.02) for r in one]
    s = tw.summarise(records, ["oracle", "open", "masks"])
    assert s["masks"]["gap_closed"] == pytest.approx(0.75)
    assert s["masks"]["tau90"]["n"] == 0
    # A gap inside the seeds' spread is not turned into a fraction.
    records = one
    noisy = records + [dict(records[0], residual=0.9), dict(records[1], residual=0.1)]
    s = tw.summarise(noisy, ["oracle", "open", "masks"])
    assert s["masks"]["gap_closed"] is None
    assert "gap within spread" in tw.format_twin(s, "t")
    # ± is the population's std, and the legend says so (experiment table's and benchmark report's are the sample's)
    assert s["oracle"]["residual"]["std"] == pytest.approx(0.4)  # residuals 0.1, 0.9: ddof 0
    assert "of the population (ddof 0" in tw.format_twin(s, "t")
    # An oracle's image error is the frame's 8-bit rounding, under 1 %: it is shown, not rounded to "0 %".
    small = [dict(r, image_error=[0.0047]) if r["mode"] == "oracle" else r for r in one]
    rows = {line.split(" | ")[0]: line for line in tw.format_twin(tw.summarise(small, ["oracle", "open"]), "t")
            .splitlines() if line.startswith("| (")}
    assert "| 0.5 % |" in rows["| (a) oracle: the true state"] and "| 10 % |" in rows["| (b) no correction"]


def test_a_paired_summary_judges_the_gap_by_the_seeds_own_differences(tmp_path):
    """Seeds far apart (one pool easy, one hard) hide a gap that every seed shows, unpaired; paired by seed (one start
    for all modes), the gap is each seed's own b − a, the share closed is that of the seeds' mean gaps, and the table
    shows it with the gap's standard error."""
    base = {"tau50": 10, "tau90": None, "rate_estimates": [], "true_rate": 1.5, "image_error": [0.1],
            "wall_time": {"control": 1.0, "correction": 0.1, "first_correction": 0.0}, "corrections": []}
    table = {"oracle": (0.10, 0.60), "open": (0.14, 0.66), "masks": (0.12, 0.63)}  # seeds 0 and 1
    records = [dict(base, mode=m, seed=seed, residual=r[seed]) for m, r in table.items() for seed in (0, 1)]
    assert tw.summarise(records, list(table))["masks"]["gap_closed"] is None  # within the unpaired spread
    s = tw.summarise(records, list(table), paired=True)
    assert s["masks"]["gap"] == pytest.approx(0.05) and s["masks"]["gap_spread"] == pytest.approx(0.01)
    assert s["masks"]["gap_se"] == pytest.approx(0.01)  # std (ddof 1) 0.0141 / √2
    assert s["masks"]["gap_closed"] == pytest.approx((0.02 + 0.03) / (0.04 + 0.06))
    text = tw.format_twin(s, "t")
    assert "gap closed, paired" in text and "| 50 % of the gap 5.0 ± 1.0 |" in text
    # Seeds whose gaps cancel: no share, the gap and its standard error are shown.
    table["open"] = (0.14, 0.56)
    records = [dict(base, mode=m, seed=seed, residual=r[seed]) for m, r in table.items() for seed in (0, 1)]
    s = tw.summarise(records, list(table), paired=True)
    assert s["masks"]["gap_closed"] is None and "– (gap 0.0 ± 4.0)" in tw.format_twin(s, "t")
    # A folder extended by a seed for (a) and (b) only: (c)'s share and the gap it shows are over its own two seeds
    # (the gap of all three beside the share of two read "20 % of the gap 1.5" where it closed 2.8 points), and the
    # title says each row is over its own.
    table["open"] = (0.14, 0.66)
    records = [dict(base, mode=m, seed=seed, residual=r[seed]) for m, r in table.items() for seed in (0, 1)]
    records += [dict(base, mode=m, seed=2, residual=r) for m, r in (("oracle", 0.2), ("open", 0.3))]
    s = tw.summarise(records, list(table), paired=True)
    assert s["masks"]["gap"] == pytest.approx(0.05) and s["masks"]["gap_seeds"] == 2
    assert s["masks"]["gap_closed"] == pytest.approx(0.5)
    out = tmp_path
    tw.write_twin(out, scene="x", config={"shared_start": True}, records=records, modes=list(table))
    title = (out / "twin.md").read_text().splitlines()[0]
    assert "3 seeds, each row over its own (oracle 3, open 3, masks 2), mean ± std" in title, title
    config = {"shared_start": True, "twin": {"adhesion": 1500.0, "xsph_viscosity": 0.05, "bleed_factor": 1.5,
                                             "correct_every": 5}, "settings": {"warmup": 200, "steps": 300},
              "policy": "mpc", "device": "cpu"}
    tw.write_twin(out, scene="x", config=config, records=records, modes=list(table))
    setup = (out / "twin.md").read_text().splitlines()[2]
    assert setup == ("Truth: adhesion 1500 cm/s², XSPH viscosity 0.05, bleed ×1.5; walls' normals cell in both; a "
                     "frame every 5 steps; policy mpc; warmup 200, steps 300; device cpu. Runs (`--modes`): (a) "
                     "oracle, (b) open, (c) masks."), setup  # the modes it has, no (d) settings without a (d)


def test_the_rate_after_50_steps_is_the_last_update_at_or_before_it():
    corrections = [{"step": s} for s in range(0, 70, 10)]
    record = {"rate_estimates": [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6], "corrections": corrections,
              "remaining": [1.0] * 61}
    assert tw.rate_after(record) == 1.5
    corrections[3] = {"step": 30, "skipped": "no frame"}  # no update at 30: one estimate fewer by step 50
    record["rate_estimates"] = record["rate_estimates"][:-1]
    assert tw.rate_after(record) == 1.4
    assert tw.rate_after({**record, "remaining": [1.0] * 41}) is None  # a run shorter than 50 steps
    assert tw.rate_after({**record, "rate_estimates": []}) is None


def test_a_twin_journal_refuses_a_record_its_table_cannot_read(tmp_path):
    """A twin record spoiled by hand (a field deleted, a residual not a number) was read into a traceback later; the
    journal refuses it, naming the line and what is wrong. A whole record passes."""
    from hemosuction.tools.experiment import JournalError

    record = {"key": "open/seed0", "mode": "open", "seed": 0, "residual": 0.2, "tau50": 30, "tau90": None,
              "rate_estimates": [], "true_rate": 1.5, "image_error": [0.4], "wall_time": {"control": 1.0},
              "corrections": []}
    assert tw.twin_record_problem(record) is None
    config = {"kind": "twin"}
    for spoiled, said in (({k: v for k, v in record.items() if k != "residual"}, "it has no residual"),
                          (record | {"residual": "abc"}, "its residual 'abc' is not a number")):
        (tmp_path / "twin.jsonl").write_text(json.dumps(spoiled) + "\n")
        with pytest.raises(JournalError, match=f"twin.jsonl: line 1 is no record \\({said}"):
            tw.open_journal(tmp_path, config)


def test_a_twin_folder_is_not_resumed_on_a_stage_edited_since(tmp_path, capsys):
    """A user's stage whose bleed rate was changed after its runs, resumed into the same folder under the same path:
    refused, naming the fingerprint and why (a trial's table averaged a seed of each stage in one row); a folder made
    before the fingerprint was kept resumes, and keeps it from then on."""
    from importlib.resources import files

    stage = tmp_path / "mine.usda"
    text = (files("hemosuction.scenes") / "data" / "case1.usda").read_text()
    stage.write_text(text)
    out = tmp_path / "twin"
    flags = [*FLAGS, "--modes", "open"]
    assert experiment("twin", "--scene", stage, "--out", out, *flags) == 0
    config_path = out / "twin-config.json"
    config = json.loads(config_path.read_text())
    assert len(config["scene_content"]) == 12
    stage.write_text(text.replace("hemosuction:emitter:rate = 1", "hemosuction:emitter:rate = 2"))
    assert stage.read_text() != text
    capsys.readouterr()
    assert experiment("twin", "--scene", stage, "--out", out, *flags, "--runs", "2") == 2
    err = capsys.readouterr().err
    assert "scene_content: " in err and "the stage --scene names: its bleed, suction, walls or landmarks have " \
        "changed since those runs" in err
    stage.write_text(text)
    del config["scene_content"]  # as a folder of an older hemosuction wrote it
    config_path.write_text(json.dumps(config))
    assert experiment("twin", "--scene", stage, "--out", out, *flags) == 0
    assert "scene_content" in json.loads(config_path.read_text())
