"""The tool's floor (mpc/constraints.py, kernels/plan.py): the tip stays above the tissue's top, not only above the
box's lowest height. The floor is checked against the scene's triangles crossed by vertical lines (an independent
numpy intersection), the projection and the step against the float64 reference (tests/_reference.py), and whole
episodes on cavities whose tissue rises inside the tool box."""

import numpy as np
import pytest

from hemosuction.mpc import Episode, EpisodeSettings, ToolConstraints
from hemosuction.mpc.constraints import measure_floor
from hemosuction.scenes import load_builtin, procedural
from hemosuction.scenes.box import box_solid
from hemosuction.scenes.geometry import heights_below, union_solids

import _reference as R


def reference_floor(vertices, triangles, lower, upper, x, z) -> float:
    """The floor at (x, z) from every crossing of the vertical line with the solid: the highest crossing at or
    below the box's top, unless the top is inside the solid (an odd number of crossings above it): then the top."""
    h = np.sort(heights_below(vertices, triangles, np.array([x, 0.0, z])))
    above = h[h > upper[1]]
    if len(np.unique(np.round(above, 9))) % 2 == 1:
        return float(upper[1])
    below = h[h <= upper[1]]
    return float(max(below.max(initial=-np.inf), lower[1]))


def ridge_solid():
    """A slab (top at y = 1) with a ridge (x 4–5, top at 3) and a pillar (x 7–8, z 2–3) rising above y = 6."""
    return union_solids([box_solid([-1, 0, -1], [11, 1, 9]), box_solid([4, 0, -1], [5, 3, 9]),
                         box_solid([7, 0, 2], [8, 8, 3])], "ridge.usda", ["/a", "/b", "/c"])


@pytest.mark.parametrize("name", ["ridge", "case1", "pools-05"])
def test_the_floor_is_the_tissues_top_seen_from_above(name):
    """``measure_floor`` on a grid of 0.1 cm equals the highest crossing of each node's vertical line with the
    tissue below the box's top, the box's top where that top lies inside the tissue (the pillar), the box's bottom
    where no tissue rises above it; at 400 random nodes, within float32 rounding."""
    if name == "ridge":
        (v, t), lower, upper = ridge_solid(), np.array([0.0, 1.0, 0.0]), np.array([10.0, 6.0, 8.0])
    else:
        scene = load_builtin(name) if name == "case1" else procedural.generate_cavity("pools", 5).scene()
        v, t, lower, upper = scene.tissue_vertices, scene.tissue_triangles, scene.tool_min, scene.tool_max
    # The grid shifted by 1e-3 cm: no node on the solid's vertical faces, where a vertical line grazes a wall.
    lower = np.asarray(lower, float) + [1e-3, 0.0, 1e-3]
    floor = measure_floor(v, t, lower, upper, 0.1)
    assert floor.shape == (int(np.ceil((upper[0] - lower[0]) / 0.1 - 1e-6)) + 1,
                           int(np.ceil((upper[2] - lower[2]) / 0.1 - 1e-6)) + 1)
    rng = np.random.default_rng(1)
    nodes = np.stack([rng.integers(0, floor.shape[0], 400), rng.integers(0, floor.shape[1], 400)], axis=1)
    x, z = lower[0] + 0.1 * nodes[:, 0], lower[2] + 0.1 * nodes[:, 1]
    got = floor[nodes[:, 0], nodes[:, 1]]
    want = np.array([reference_floor(v, t, lower, upper, a, b) for a, b in zip(x, z)])
    np.testing.assert_allclose(got, want, atol=2e-4)
    if name == "ridge":
        assert np.isclose(got, 3.0).sum() > 10 and np.isclose(got, 6.0).sum() > 0 and np.isclose(got, 1.0).sum() > 100
    else:
        assert (floor > lower[1] + 0.5).mean() > 0.3  # these cavities' tissue rises well above the box's floor


@pytest.fixture(scope="module")
def ridge():
    """Constraints over the ridge solid, with a box obstacle; the floor at 0.1 cm."""
    v, t = ridge_solid()
    lower, upper = np.array([0.0, 1.0, 0.0]), np.array([10.0, 6.0, 8.0])
    return ToolConstraints(lower=lower, upper=upper, max_step=0.05,
                           obstacles=[(np.array([1.0, 0.0, 5.0]), np.array([2.0, 9.0, 6.0]))],
                           floor=measure_floor(v, t, lower, upper, 0.1), floor_origin=lower[[0, 2]], floor_cell=0.1)


def test_projection_with_a_floor_matches_the_float64_reference(ridge):
    """``project_points`` lifts points onto the floor (the ridge's top, the pillar's box top), after the box and the
    obstacles, as the reference does."""
    rng = np.random.default_rng(2)
    points = np.concatenate([rng.uniform([-1, 0, -1], [11, 7, 9], (500, 3)),
                             rng.uniform([3.8, 0.5, 0], [5.2, 3.5, 8], (300, 3))])  # across the ridge
    got = ridge.project_points(points)
    want = R.project_points(ridge.lower, ridge.upper, ridge.obstacles, points, R.floor_of(ridge))
    np.testing.assert_allclose(got, want, atol=1e-4)
    on_ridge = (points[:, 0] > 4.11) & (points[:, 0] < 4.89) & (points[:, 1] < 3.0)
    assert on_ridge.sum() > 50 and np.allclose(got[on_ridge, 1], 3.0, atol=1e-5)


def test_a_step_climbs_the_ridge_at_the_step_limit_and_matches_the_reference(ridge):
    """``step_points``: from feasible points toward random targets, as the reference's step (within its sampling
    of the move); no coordinate moves more than ``max_step``; never below the floor. Toward a target beyond the
    ridge the tip rises at the step limit against the ridge's side, crosses its top and comes down the other side
    to the target, never inside the tissue."""
    rng = np.random.default_rng(3)
    prev = ridge.project_points(rng.uniform([3.5, 1.0, 0.5], [5.5, 3.5, 7.5], (600, 3)))
    target = prev + rng.uniform(-0.3, 0.3, prev.shape)
    got = ridge.step_points(prev, target)
    want = np.array([R.step_point(ridge.lower, ridge.upper, ridge.obstacles, ridge.max_step, p, q, R.floor_of(ridge))
                     for p, q in zip(prev, target)])
    np.testing.assert_allclose(got, want, atol=2e-4)
    assert np.abs(got - prev).max() <= ridge.max_step + 1e-6
    floor = R.floor_height(R.floor_of(ridge), got[:, 0], got[:, 2])
    assert (got[:, 1] >= floor - 1e-4).all()

    p, goal, path = np.array([3.0, 1.0, 4.0]), np.array([6.0, 1.0, 4.0]), []
    for _ in range(200):
        p = ridge.step_points(p, goal)
        path.append(p)
    path = np.array(path)
    assert np.allclose(path[-1], goal, atol=1e-5)
    assert np.abs(np.diff(path, axis=0)).max() <= ridge.max_step + 1e-6
    assert path[:, 1].max() == pytest.approx(3.0, abs=1e-4)
    assert (path[:, 1] >= R.floor_height(R.floor_of(ridge), path[:, 0], path[:, 2]) - 1e-4).all()
    climbing = (path[:, 0] > 3.9) & (path[:, 0] < 4.1)
    assert climbing.sum() >= 38  # 2 cm up at 0.05 cm a step, all of it within the floor grid's cell at the side


def test_without_a_floor_a_step_is_the_clipped_target_made_feasible():
    """Constraints without a floor (the paper's box) step exactly as Π(clip(target)): the same float32 bits."""
    c = ToolConstraints(lower=np.array([0.0, 1.0, 0.0]), upper=np.array([9.5, 9.0, 7.7]), max_step=0.05,
                        obstacles=[(np.array([0.0, 0.5, 2.4]), np.array([7.0, 3.0, 5.8]))])
    rng = np.random.default_rng(4)
    prev = c.project_points(rng.uniform([0, 1, 0], [9.5, 9, 7.7], (500, 3))).astype(np.float32)
    target = rng.uniform([-1, 0, -1], [10, 10, 9], (500, 3)).astype(np.float32)
    m = np.float32(c.max_step)
    clipped = prev + np.clip(target - prev, -m, m)  # in float32, as the kernel
    np.testing.assert_array_equal(c.step_points(prev, target), c.project_points(clipped))


def test_a_bad_floor_is_refused():
    with pytest.raises(ValueError, match="ToolConstraints.floor"):
        ToolConstraints(lower=np.zeros(3), upper=np.ones(3), floor=np.zeros(3))
    with pytest.raises(ValueError, match="ToolConstraints.floor_cell"):
        ToolConstraints(lower=np.zeros(3), upper=np.ones(3), floor_cell=0.0)


def test_a_baseline_on_a_bowl_keeps_out_of_its_sloping_sides():
    """On a procedural bowl the fixed emission point lies on the bowl's sloping side, above the box's floor: the
    nozzle goes there and rests on the tissue's top (counted 11 of 11 steps inside by more than 0.1 cm before the
    floor); on case1 every MPC and baseline path stays where it was (the pool's floor is the box's)."""
    bowl = procedural.generate_cavity("bowl", 1)
    ep = Episode(bowl.scene(), "fixed-emission", EpisodeSettings(warmup=5, steps=10), device="cpu")
    r = ep.run()[0][0]
    assert r.steps_in_tissue == 0 and r.deepest_in_tissue < 0.1
    path = np.asarray(r.nozzle_path)
    floor = R.floor_height(R.floor_of(ep.constraints), path[:, 0], path[:, 2])
    assert (floor > ep.constraints.lower[1] + 0.5).all() and np.allclose(path[:, 1], floor, atol=1e-3)


def test_end_to_emit_walks_its_path_laid_on_the_tissue():
    """End-to-emit's landmark path in a chain of pools crosses the raised passes between them: the path is laid on
    the tissue (it climbs over each pass within the step limit, never inside the tissue), while on case1's flat
    floor it is the landmark polyline itself."""
    from hemosuction.mpc.policies import PathPolicy

    scene = procedural.generate_cavity("pools", 1).scene()
    ep = Episode(scene, "end-to-emit", EpisodeSettings(warmup=5, steps=120), device="cpu")
    runs = [variants[0] for variants in ep.run()]  # one run per landmark path
    c = ep.constraints
    paths = [np.asarray(r.nozzle_path) for r in runs]
    assert max(p[:, 1].max() for p in paths) > c.lower[1] + 0.5  # it climbed
    for r, path in zip(runs, paths):
        floor = R.floor_height(R.floor_of(c), path[:, 0], path[:, 2])
        # Between two laid points 0.02 cm apart the path may cut under the tissue's curve, by less than the wall
        # grid's own error (0.01 cm).
        assert (path[:, 1] >= floor - 0.01).all() and np.abs(np.diff(path, axis=0)).max() <= c.max_step + 1e-6
        assert r.steps_in_tissue == 0
    case1 = load_builtin("case1")
    flat = ToolConstraints.from_scene(case1)
    waypoints = np.asarray(case1.landmarks.end_to_emit_paths[0], float)
    laid = PathPolicy("end-to-emit", waypoints, flat).waypoints
    np.testing.assert_array_equal(laid, np.array([flat.project_point(p) for p in waypoints]))
