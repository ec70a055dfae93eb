"""Procedural cavities (scenes.procedural): the standard suite validates, draws keep their guarantees and are
deterministic, units and up axes round-trip, warm-ups fill a pool inside the tool box, every baseline runs, and the
CLI writes stages (refusing bad flags by name)."""

from __future__ import annotations

import io
import re
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from hemosuction import scenes
from hemosuction.mpc import Episode, EpisodeSettings, baseline_variants
from hemosuction.mpc.constraints import ToolConstraints
from hemosuction.scenes import procedural
from hemosuction.scenes.geometry import heights_below, lowest_top, signed_volume
from hemosuction.tools import cli

SUITE = procedural.suite_stages("standard")
SPECS = {spec.name: spec for spec in SUITE}
BASELINES = ("fixed-emission", "fixed-end", "fixed-middle", "end-to-emit")
"""The handcrafted baselines: each needs landmarks that every generated cavity carries."""
FRAMES = [(0.01, "Y"), (1.0, "Z"), (0.001, "Y"), (0.01, "Z"), (1.0, "Y"), (0.001, "Z")]
"""The standard suite's (metersPerUnit, up axis) for seeds 1–6 of every kind."""

# The tissue each standard cavity draws (scenes.solid_hash of its height-field mesh, numpy only: no boolean library
# involved), generator version 1. A changed hash is a changed benchmark: bump GENERATOR_VERSION and update these.
PINNED_TISSUE = {
    "trough-01": "4e1313df88aa", "trough-02": "43082c5392a4", "trough-03": "a5e4f6bd01a1",
    "trough-04": "2de3e2f1045c", "trough-05": "efa34277c867", "trough-06": "113d8dee0b65",
    "bowl-01": "0c5dabf9d304", "bowl-02": "d5aa0d5a527d", "bowl-03": "a90c9c700ee3",
    "bowl-04": "736b10944cce", "bowl-05": "183a5beaf79a", "bowl-06": "a16b486a81ab",
    "channel-01": "2b0bc83c1062", "channel-02": "f256a46fc752", "channel-03": "3bd33ecc3289",
    "channel-04": "000a01a12dce", "channel-05": "81de7c92d2b0", "channel-06": "c4bc89429f93",
    "pools-01": "ab62dd13ad33", "pools-02": "71e5da525bd1", "pools-03": "c7cbb5c283e8",
    "pools-04": "9adee5ee6a32", "pools-05": "24b5eb18b4c8", "pools-06": "6a2e133e0a1c",
}


@pytest.fixture(scope="module")
def suite_dir(tmp_path_factory):
    """The standard suite written once (``write_suite``), one NAME.usda each."""
    folder = tmp_path_factory.mktemp("suite")
    paths = procedural.write_suite("standard", folder)
    assert [p.name for p in paths] == [f"{spec.name}.usda" for spec in SUITE]
    return folder


@pytest.fixture(scope="module")
def generated():
    """Every standard cavity drawn once, in cm and Y up, by name."""
    return {spec.name: spec.generate() for spec in SUITE}


def _rim(scene: scenes.Scene) -> float:
    """The height of the tissue's top beyond the cavity [cm] (at the block's corner; pillars stand above it)."""
    corner = scene.domain_min + [0.1, 0.0, 0.1]
    return float(heights_below(scene.tissue_vertices, scene.tissue_triangles, corner).max())


def assert_promises(scene: scenes.Scene) -> None:
    """What the generator promises of a cavity, checked on the scene without simulating: the bleed outside the
    walls, ≥ 1 cm below the rim, over the tissue; the tool box reaching from the lowest floor point to y_goal over
    the whole floor; landmarks for every baseline, inside the tool box and over the cavity's floor."""
    rim = _rim(scene)
    bleed = scene.emitter.position
    assert scenes.signed_distance(scene, bleed[None])[0] > 0.05, "the bleed touches the walls"
    assert bleed[1] <= rim - procedural.BLEED_CLEARANCE + 1e-5, f"the bleed {bleed} is within 1 cm of the rim {rim}"
    under = heights_below(scene.tissue_vertices, scene.tissue_triangles, bleed)
    assert len(under) and under.max() < bleed[1], "no tissue right below the bleed"
    # The tool box: from the lowest floor point (the bottom of the pool) to y_goal, over every floor point.
    floor = scene.tissue_vertices[(scene.tissue_vertices[:, 1] > 0.01) & (scene.tissue_vertices[:, 1] < rim - 1e-3)]
    assert scene.tool_min[1] == pytest.approx(floor[:, 1].min(), abs=1e-5)
    assert scene.tool_min[1] == pytest.approx(lowest_top(scene.tissue_vertices, scene.tissue_triangles,
                                                         scene.tool_min, scene.tool_max), abs=1e-5)
    assert scene.tool_max[1] == pytest.approx(scene.suction.y_goal)
    xz = floor[:, [0, 2]]
    assert (xz >= scene.tool_min[[0, 2]] - 1e-4).all() and (xz <= scene.tool_max[[0, 2]] + 1e-4).all()
    # Landmarks: every baseline has what it needs; each point in the tool box and over the cavity's floor.
    marks = scene.landmarks
    assert marks.flow_ends and marks.flow_middle is not None and marks.fixed_emission is not None
    assert len(marks.end_to_emit_paths) == len(marks.flow_ends)
    for end, path in zip(marks.flow_ends, marks.end_to_emit_paths):
        assert np.allclose(path[0], end) and len(path) >= 2
    points = np.array([marks.flow_middle, marks.fixed_emission, scene.suction.start, *marks.flow_ends,
                       *[p for path in marks.end_to_emit_paths for p in path]])
    assert (points >= scene.tool_min - 1e-5).all() and (points <= scene.tool_max + 1e-5).all()
    for p in points:
        assert heights_below(scene.tissue_vertices, scene.tissue_triangles, p).max() < rim - 1.0, f"{p} on a wall"
        for low, high in scene.obstacle_boxes:  # out of the nozzle's inflated box around each pillar
            assert np.any((p < low - 0.5) | (p > high + 0.5)), f"{p} in the pillar {low} – {high}"
    constraints = ToolConstraints.from_scene(scene)
    for name in BASELINES:
        assert baseline_variants(name, scene, constraints), name
    # The bleed: the built-ins' 1 cm jet of 3, 1–2 particles a step, 500 of them per particle a step.
    e = scene.emitter
    assert (e.count_across, e.width) == (3, pytest.approx(1.0)) and e.rate in (1.0, 1.5, 2.0)
    assert e.max_particles == 500 * e.rate and 3.5 <= e.speed <= 8.0 and e.rate <= e.speed / 3.2
    # The cavity holds all it ever emits: its volume below the rim (the block up to the rim, less the walls below the
    # rim) is at least maxParticles / PARTICLES_PER_CM3.
    size = scene.domain_max - scene.domain_min
    above = sum(float(np.prod((high - low)[[0, 2]])) * max(high[1] - rim, 0.0) for low, high in scene.obstacle_boxes)
    volume = size[0] * size[2] * rim - (signed_volume(scene.tissue_vertices, scene.tissue_triangles) - above)
    assert e.max_particles <= procedural.PARTICLES_PER_CM3 * volume * (1 + 1e-6), (e.max_particles, volume)


# ----------------------------------------------------------------------------------------------------------
# The suite
# ----------------------------------------------------------------------------------------------------------


def test_the_standard_suite_names_24_cavities_of_every_kind_unit_and_axis(generated):
    """24 stable names KIND-NN (seed NN), six per kind, each kind in cm, m and mm, Y and Z up; between them every
    channel shape, two and three pools, troughs with and without a gap in the ridge, bowls with pillars and
    pockets."""
    expected = [(f"{kind}-{seed:02d}", kind, seed, *FRAMES[seed - 1]) for kind in procedural.KINDS
                for seed in range(1, 7)]
    assert [(s.name, s.kind, s.seed, s.meters_per_unit, s.up_axis) for s in SUITE] == expected
    assert len(SUITE) >= 24 and procedural.suite_names() == ("standard",) and scenes.SUITES is procedural.SUITES
    params = {name: cavity.params for name, cavity in generated.items()}
    assert {params[f"channel-{k:02d}"]["shape"] for k in range(1, 7)} == {"L", "U", "T"}
    assert {params[f"pools-{k:02d}"]["pools"] for k in range(1, 7)} == {2, 3}
    gaps = [params[f"trough-{k:02d}"]["ridge_gap"] for k in range(1, 7)]
    assert 0.0 in gaps and max(gaps) > 0.0
    assert any(params[f"bowl-{k:02d}"]["pillars"] for k in range(1, 7))
    assert any(params[f"bowl-{k:02d}"]["pockets"] for k in range(1, 7))
    # Sizes like the built-ins': a few cm to 17 cm across, 500–1000 particles.
    for name, cavity in generated.items():
        d = cavity.description
        size = (d.domain_max - d.domain_min)[[0, 2]]
        assert 5.0 <= size.min() and size.max() <= 17.0 + 1e-6, (name, size)
        assert 500 <= d.emitter.max_particles <= 1000


def test_the_standard_suite_draws_the_pinned_tissue(generated):
    """The suite's cavities are fixed: each draws the tissue pinned for generator version 1."""
    hashes = {name: scenes.solid_hash(c.description.meshes[0].vertices, c.description.meshes[0].face_indices)
              for name, c in generated.items()}
    changed = {name: h for name, h in hashes.items() if h != PINNED_TISSUE[name]}
    assert procedural.GENERATOR_VERSION == 1
    assert not changed, f"the standard suite's tissue changed (now {changed}): bump GENERATOR_VERSION, update the pins"


@pytest.mark.parametrize("name", list(SPECS))
def test_every_suite_cavity_validates_and_keeps_its_promises(name, suite_dir):
    """`scene validate`'s loader accepts every written stage in its units and up axis; it carries its walls as a
    "solid" mesh, which is what the scene runs on, and the generator's record; and it keeps every promise."""
    spec = SPECS[name]
    path = suite_dir / f"{name}.usda"
    scene = scenes.resolve(str(path))  # what `hemosuction scene validate PATH` runs
    assert (scene.name, scene.source_meters_per_unit, scene.source_up_axis) == (name, spec.meters_per_unit,
                                                                               spec.up_axis)
    assert scene.warnings == []
    stage = Usd.Stage.Open(str(path))
    solid = stage.GetPrimAtPath("/Cavity/Solid")
    assert solid and solid.GetAttribute("hemosuction:role").Get() == "solid"
    assert len(UsdGeom.Mesh(solid).GetPointsAttr().Get()) == len(scene.tissue_vertices)  # used as it stands
    record = stage.GetRootLayer().customLayerData[procedural.GENERATOR_KEY]
    assert (record["kind"], record["seed"], record["version"]) == (spec.kind, spec.seed, procedural.GENERATOR_VERSION)
    assert_promises(scene)


@pytest.mark.parametrize(("kind", "seed"), [(k, s) for k in procedural.KINDS for s in (0, 4242, procedural.MAX_SEED)])
def test_draws_beyond_the_suite_keep_the_promises(kind, seed):
    """Any seed gives a cavity the loader builds and that keeps the promises (not only the suite's)."""
    cavity = procedural.generate_cavity(kind, seed)
    assert cavity.kind == kind and cavity.seed == seed and cavity.description.name == f"{kind}-{seed:02d}"
    assert cavity.attempts <= procedural.MAX_ATTEMPTS
    assert_promises(cavity.scene())


# ----------------------------------------------------------------------------------------------------------
# Determinism, units and up axes
# ----------------------------------------------------------------------------------------------------------


def test_the_same_seed_writes_byte_identical_files(tmp_path):
    """Writing a seed twice gives the same bytes (any units, axis, folder); another seed or kind does not."""
    for kind, seed, meters, up in (("bowl", 11, 0.001, "Z"), ("pools", 3, 0.01, "Y")):
        first = procedural.write_cavity(kind, seed, tmp_path / "a" / "c.usda", meters_per_unit=meters, up_axis=up)
        again = procedural.write_cavity(kind, seed, tmp_path / "b" / "c.usda", meters_per_unit=meters, up_axis=up)
        assert first.read_bytes() == again.read_bytes()
        other = procedural.write_cavity(kind, seed + 1, tmp_path / "c" / "c.usda", meters_per_unit=meters, up_axis=up)
        assert other.read_bytes() != first.read_bytes()
    a, b = procedural.generate_cavity("trough", 5), procedural.generate_cavity("trough", 5)
    assert a.params == b.params and np.array_equal(a.description.solid.vertices, b.description.solid.vertices)
    assert procedural.generate_cavity("bowl", 5).params["volume"] != a.params["volume"]  # kinds draw apart


def _assert_same_scene(a: scenes.Scene, b: scenes.Scene, tol: float) -> None:
    """Two loaded scenes agree field by field: the same solid point for point and triangle for triangle, the same
    bleed, tool, boxes, obstacles and landmarks, within ``tol`` cm (relative ``tol`` for speeds and strengths)."""
    assert np.array_equal(a.tissue_triangles, b.tissue_triangles)
    np.testing.assert_allclose(a.tissue_vertices, b.tissue_vertices, rtol=0, atol=tol)
    for field in ("domain_min", "domain_max", "tool_min", "tool_max"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=tol, err_msg=field)
    np.testing.assert_allclose(a.emitter.position, b.emitter.position, rtol=0, atol=tol)
    np.testing.assert_allclose(a.emitter.direction, b.emitter.direction, rtol=0, atol=1e-6)
    for field in ("speed", "rate", "width"):
        assert getattr(a.emitter, field) == pytest.approx(getattr(b.emitter, field), rel=1e-6), field
    assert a.emitter.max_particles == b.emitter.max_particles
    np.testing.assert_allclose(a.suction.start, b.suction.start, rtol=0, atol=tol)
    np.testing.assert_allclose(a.suction.sigma, b.suction.sigma, rtol=1e-6)
    for field in ("strength", "y_goal", "height"):
        assert getattr(a.suction, field) == pytest.approx(getattr(b.suction, field), rel=1e-6), field
    assert len(a.obstacle_boxes) == len(b.obstacle_boxes)
    for (a0, a1), (b0, b1) in zip(a.obstacle_boxes, b.obstacle_boxes):
        np.testing.assert_allclose([a0, a1], [b0, b1], rtol=0, atol=tol)
    la, lb = a.landmarks, b.landmarks
    assert len(la.flow_ends) == len(lb.flow_ends) and len(la.end_to_emit_paths) == len(lb.end_to_emit_paths)
    for pa, pb in zip(la.flow_ends + la.end_to_emit_paths + [la.flow_middle, la.fixed_emission],
                      lb.flow_ends + lb.end_to_emit_paths + [lb.flow_middle, lb.fixed_emission]):
        np.testing.assert_allclose(pa, pb, rtol=0, atol=tol)


@pytest.mark.parametrize("kind", procedural.KINDS)
def test_a_z_up_stage_in_mm_or_m_loads_to_the_y_up_cm_scene(kind, tmp_path):
    """One seed written in cm / Y up, mm / Z up and m / Z up loads to the same cm, Y-up scene (float32 rounding
    aside); the cm stage is the generator's scene exactly, and the Z-up stage's points are the turned ones."""
    seed = 21
    cm = scenes.load(procedural.write_cavity(kind, seed, tmp_path / "cm.usda"))
    in_code = procedural.generate_cavity(kind, seed)
    assert np.array_equal(cm.tissue_vertices, in_code.description.solid.vertices)
    _assert_same_scene(cm, in_code.scene(), tol=0.0)
    for meters, name in ((0.001, "mm.usda"), (1.0, "m.usda")):
        path = procedural.write_cavity(kind, seed, tmp_path / name, meters_per_unit=meters, up_axis="Z")
        stage = Usd.Stage.Open(str(path))
        assert UsdGeom.GetStageMetersPerUnit(stage) == meters and UsdGeom.GetStageUpAxis(stage) == "Z"
        stored = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/Cavity/Solid")).GetPointsAttr().Get(), dtype=float)
        top = cm.tissue_vertices[:, 1].max()
        assert stored[:, 2].max() == pytest.approx(top * 0.01 / meters, rel=1e-6)  # up is the stage's z
        loaded = scenes.load(path)
        assert (loaded.source_meters_per_unit, loaded.source_up_axis) == (meters, "Z")
        _assert_same_scene(loaded, cm, tol=1e-5)


# ----------------------------------------------------------------------------------------------------------
# Simulation: the warm-up fills a pool inside the tool box; every baseline runs
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["trough-02", "bowl-01", "channel-02", "channel-03", "pools-04"])
def test_the_default_warm_up_fills_a_pool_inside_the_tool_box(name, suite_dir):
    """After hemosuction's default warm-up (200 steps, suction off) the blood is below y_goal, none lost or
    removed, and every particle lies in the tool box (x–z), above its lowest height and below the rim: in the
    cavity, where the nozzle reaches. Kinds, units and axes mixed: m / Z, cm / Y (a pillar), m / Z (a T), mm / Y
    (an L), cm / Z (pools)."""
    scene = scenes.load(suite_dir / f"{name}.usda")
    settings = EpisodeSettings()
    assert settings.warmup == 200
    episode = Episode(scene, None, settings)
    state = episode.warm_up()
    below = int(episode.loop.counts_below()[0])
    waiting, active, removed, lost = episode.model.status_counts(state)[0]
    assert below > 0 and (removed, lost) == (0, 0) and active == below
    assert active >= 150 * scene.emitter.rate  # the bleed ran the whole warm-up
    x = state.particle_x.numpy()[state.particle_status.numpy() == 1]
    assert (x[:, [0, 2]] >= scene.tool_min[[0, 2]]).all() and (x[:, [0, 2]] <= scene.tool_max[[0, 2]]).all()
    assert (x[:, 1] >= scene.tool_min[1]).all() and (x[:, 1] < _rim(scene)).all()


def test_every_baseline_runs_on_a_generated_cavity(suite_dir):
    """fixed-emission, fixed-end, fixed-middle and end-to-emit run on a T channel (two flow ends: two variants for
    the end-based ones), their nozzles inside the tool box."""
    scene = scenes.load(suite_dir / "channel-02.usda")
    assert len(scene.landmarks.flow_ends) == 2
    for name in BASELINES:
        episode = Episode(scene, name, EpisodeSettings(warmup=20, steps=10))
        variants = episode.run()
        assert len(variants) == (2 if name in ("fixed-end", "end-to-emit") else 1), name
        for (result,) in variants:
            assert len(result.remaining) == 11 and result.blood_at_t0 > 0
            path = result.nozzle_path
            assert (path >= scene.tool_min - 1e-5).all() and (path <= scene.tool_max + 1e-5).all(), name


# ----------------------------------------------------------------------------------------------------------
# Errors and the CLI
# ----------------------------------------------------------------------------------------------------------


def test_the_generator_refuses_bad_arguments_by_name(tmp_path):
    """An unknown kind, a seed that is not an int in range, bad units or axis, an unknown suite: each an error that
    names the parameter."""
    with pytest.raises(ValueError, match="kind must be one of trough, bowl, channel, pools, got 'cone'"):
        procedural.generate_cavity("cone", 1)
    for seed in (-1, 1.5, True, "3", procedural.MAX_SEED + 1):
        with pytest.raises(ValueError, match="seed must be an integer in"):
            procedural.generate_cavity("trough", seed)
    with pytest.raises(ValueError, match="meters_per_unit"):
        procedural.write_cavity("trough", 1, tmp_path / "t.usda", meters_per_unit=0.0)
    with pytest.raises(ValueError, match="up_axis"):
        procedural.write_cavity("trough", 1, tmp_path / "t.usda", up_axis="X")
    with pytest.raises(KeyError, match="no suite 'tiny'; suites: standard"):
        procedural.suite_stages("tiny")
    assert list(tmp_path.iterdir()) == []


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "hemosuction.tools.cli", "scene", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def test_cli_generate_then_validate(tmp_path, suite_dir):
    """`scene generate --kind` writes the stage write_cavity writes (nothing else left in its folder), which `scene
    validate` accepts; `--suite standard` writes the suite's 24 files, the same bytes as write_suite."""
    out = tmp_path / "one" / "pools.usda"
    made = _cli("generate", "--kind", "pools", "--seed", 4, "--out", out, "--meters-per-unit", 1, "--up-axis", "Z")
    assert made.returncode == 0 and made.stderr == "", made.stderr
    assert f"wrote {out} (pools, seed 4, metersPerUnit 1, up axis Z)" in made.stdout
    assert [p.name for p in out.parent.iterdir()] == ["pools.usda"]  # the temporary name is gone
    same = procedural.write_cavity("pools", 4, tmp_path / "pools.usda", meters_per_unit=1.0, up_axis="Z")
    assert out.read_bytes() == same.read_bytes()
    ok = _cli("validate", out)
    assert ok.returncode == 0 and ok.stdout.startswith(f"OK {out}: scene 'pools', schema v1"), ok.stderr
    folder = tmp_path / "suite"
    made = _cli("generate", "--suite", "standard", "--out", folder)
    assert made.returncode == 0 and made.stderr == "", made.stderr
    assert made.stdout.rstrip().endswith(f"suite 'standard': 24 cavities in {folder}")
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{name}.usda" for name in SPECS)
    for name in SPECS:
        assert (folder / f"{name}.usda").read_bytes() == (suite_dir / f"{name}.usda").read_bytes(), name
    ok = _cli("validate", folder / "channel-06.usda")
    assert ok.returncode == 0 and "scene 'channel-06'" in ok.stdout, ok.stderr


def _generate_in_process(argv) -> tuple[int, str, str]:
    """``hemosuction scene generate ARGV`` in-process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            status = cli.main(["scene", "generate", *map(str, argv)])
        except SystemExit as exc:  # a usage error
            status = exc.code
    return status, out.getvalue(), err.getvalue()


BAD_FLAGS = {
    "no seed": (["--kind", "trough", "--out", "{file}"], "--seed"),
    "unknown kind": (["--kind", "cone", "--seed", 1, "--out", "{file}"], "--kind"),
    "negative seed": (["--kind", "trough", "--seed", -1, "--out", "{file}"], "--seed"),
    "fractional seed": (["--kind", "trough", "--seed", 1.5, "--out", "{file}"], "--seed"),
    "seed too large": (["--kind", "trough", "--seed", procedural.MAX_SEED + 1, "--out", "{file}"], "--seed"),
    "zero units": (["--kind", "trough", "--seed", 1, "--out", "{file}", "--meters-per-unit", 0], "--meters-per-unit"),
    "nan units": (["--kind", "trough", "--seed", 1, "--out", "{file}", "--meters-per-unit", "nan"],
                  "--meters-per-unit"),
    "x up": (["--kind", "trough", "--seed", 1, "--out", "{file}", "--up-axis", "X"], "--up-axis"),
    "not a USD suffix": (["--kind", "trough", "--seed", 1, "--out", "{tmp}/new/t.txt"], "--out"),
    "a usdz package": (["--kind", "trough", "--seed", 1, "--out", "{tmp}/new/t.usdz"], "--out"),
    "out is a folder": (["--kind", "trough", "--seed", 1, "--out", "{folder}"], "--out"),
    "neither kind nor suite": (["--seed", 1, "--out", "{file}"], "--kind"),
    "kind and suite": (["--kind", "trough", "--suite", "standard", "--seed", 1, "--out", "{file}"], "--suite"),
    "unknown suite": (["--suite", "tiny", "--out", "{tmp}/s"], "--suite"),
    "suite with a seed": (["--suite", "standard", "--seed", 1, "--out", "{tmp}/s"], "--seed"),
    "suite with units": (["--suite", "standard", "--meters-per-unit", 1, "--out", "{tmp}/s"], "--meters-per-unit"),
    "suite with an axis": (["--suite", "standard", "--up-axis", "Z", "--out", "{tmp}/s"], "--up-axis"),
    "suite into a file": (["--suite", "standard", "--out", "{existing}"], "--out"),
    "no out": (["--kind", "trough", "--seed", 1], "--out"),
}
"""case: (arguments, the flag the message must name)."""


@pytest.mark.parametrize("case", list(BAD_FLAGS))
def test_cli_generate_refuses_bad_flags_by_name_before_writing(case, tmp_path):
    """Each bad flag (or combination) exits 2 with a message naming the flag, no traceback, and writes nothing."""
    args, flag = BAD_FLAGS[case]
    (tmp_path / "taken.usda").mkdir()
    (tmp_path / "existing.txt").write_text("keep me")
    places = {"file": tmp_path / "t.usda", "folder": tmp_path / "taken.usda", "tmp": tmp_path,
              "existing": tmp_path / "existing.txt"}
    argv = [str(a).format(**places) for a in args]
    status, out, err = _generate_in_process(argv)
    assert status == 2, (status, out, err)
    assert re.search(rf"(^|\W){re.escape(flag)}(\W|$)", err), err
    assert "Traceback" not in err and out == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing.txt", "taken.usda"]
    assert list((tmp_path / "taken.usda").iterdir()) == [] and (tmp_path / "existing.txt").read_text() == "keep me"
