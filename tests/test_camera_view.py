"""The camera's view of the simulated blood (kernels/view.py, pbf/camera.py) and the state correction built on it
(mpc/correction.py): gradients against finite differences, the image against an independent numpy splat, the volume
it shows, and what a correction does to a state."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from warp.autograd import gradcheck

from hemosuction import kernels as K
from hemosuction.mpc.correction import BleedRateEstimator, StateCorrector, free_slots, place_particles, with_rate
from hemosuction.pbf import Model, emitter_data
from hemosuction.pbf.camera import MASK_DEPTH, CameraView, shade, unshade
from hemosuction.scenes import Camera, EmitterSpec, default_camera, resolve
from hemosuction.scenes.observation import keep_out

RNG = np.random.default_rng(17)


def _oblique_camera(width=24, height=18) -> Camera:
    """A camera 30 cm up, tilted 20° about x: not the default straight-down view."""
    a = np.radians(20.0)
    pose = np.eye(4)
    pose[:3, 0] = (1.0, 0.0, 0.0)
    pose[:3, 1] = (0.0, np.sin(a), np.cos(a))
    pose[:3, 2] = (0.0, -np.cos(a), np.sin(a))
    pose[:3, 3] = (5.0, 30.0, 4.0 - 30.0 * np.tan(a))
    return Camera(fx=60.0, fy=55.0, cx=(width - 1) / 2, cy=(height - 1) / 2, pose=pose, width=width, height=height)


def _splat_reference(x, camera: Camera, radius: float, volume: float) -> np.ndarray:
    """The view's thickness image, written independently: every pixel against every particle, in float64."""
    rows, cols = camera.height, camera.width
    p = (np.asarray(x, float) - camera.pose[:3, 3]) @ camera.pose[:3, :3]
    u = camera.fx * p[:, 0] / p[:, 2] + camera.cx
    v = camera.fy * p[:, 1] / p[:, 2] + camera.cy
    ru, rv = radius * camera.fx / p[:, 2], radius * camera.fy / p[:, 2]
    vv, uu = np.mgrid[0:rows, 0:cols]
    q = 1.0 - ((uu[..., None] - u) / ru) ** 2 - ((vv[..., None] - v) / rv) ** 2
    return np.sum(np.where(q > 0, q, 0.0) ** 3, axis=-1) * 4.0 * volume / (np.pi * radius**2)


def _params(camera: Camera, radius=1.1, volume=0.44):
    r = camera.pose[:3, :3]
    return [wp.mat33(*r.ravel()), wp.vec3(*camera.pose[:3, 3]), wp.vec2(camera.fx, camera.fy),
            wp.vec2(camera.cx, camera.cy), radius, volume]


def test_splat_matches_an_independent_reference_and_shows_the_volume():
    camera = _oblique_camera(48, 40)
    x = np.column_stack([RNG.uniform(3, 7, 40), RNG.uniform(0.5, 3, 40), RNG.uniform(2, 6, 40)])
    out = wp.zeros((1, camera.height, camera.width), dtype=float)
    wp.launch(K.splat_view_depth, dim=len(x), inputs=[len(x), *_params(camera), wp.array(x, dtype=wp.vec3),
                                                       wp.array(np.ones(len(x), np.int32), dtype=int)], outputs=[out])
    ref = _splat_reference(x, camera, 1.1, 0.44)
    np.testing.assert_allclose(out.numpy()[0], ref, rtol=1e-4, atol=1e-5)
    # Straight down, Σ D · pixel area is the particles' volume (to the sampling error of a pixel grid).
    down = Camera.looking_down((5.0, 40.0, 4.0), 80, 80, fx=400.0)
    d = _splat_reference(x, down, 1.1, 0.44)
    area = ((40.0 - x[:, 1].mean()) / 400.0) ** 2
    assert abs(d.sum() * area / (0.44 * len(x)) - 1.0) < 0.03


def test_inactive_and_behind_the_camera_are_not_seen():
    camera = _oblique_camera()
    x = np.array([[5.0, 2.0, 4.0], [5.0, 2.0, 4.0], [5.0, 80.0, 4.0]])
    status = np.array([1, 2, 1], np.int32)
    out = wp.zeros((1, camera.height, camera.width), dtype=float)
    wp.launch(K.splat_view_depth, dim=3, inputs=[3, *_params(camera), wp.array(x, dtype=wp.vec3),
                                                  wp.array(status, dtype=int)], outputs=[out])
    np.testing.assert_allclose(out.numpy()[0], _splat_reference(x[:1], camera, 1.1, 0.44), rtol=1e-4, atol=1e-5)


def test_gradcheck_splat_view_depth():
    camera = _oblique_camera(16, 12)
    x = np.column_stack([RNG.uniform(4, 6, 6), RNG.uniform(1, 2, 6), RNG.uniform(3, 5, 6)])
    assert gradcheck(K.splat_view_depth, dim=6,
                     inputs=[6, *_params(camera, radius=1.6), wp.array(x, dtype=wp.vec3, requires_grad=True),
                             wp.array(np.ones(6, np.int32), dtype=int)],
                     outputs=[wp.zeros((1, 12, 16), dtype=float, requires_grad=True)],
                     eps=1e-3, atol=2e-3, rtol=2e-2, raise_exception=False, show_summary=True)


def test_gradcheck_accumulate_view_mismatch():
    d = wp.array(RNG.uniform(0, 2, (2, 5, 7)), dtype=float, requires_grad=True)
    obs = wp.array(RNG.uniform(0, 2, (2, 5, 7)), dtype=float)
    assert gradcheck(K.accumulate_view_mismatch, dim=(2, 5, 7), inputs=[0.3, d, obs],
                     outputs=[wp.zeros(2, dtype=float, requires_grad=True)], eps=1e-3, atol=1e-3, rtol=1e-2,
                     raise_exception=False, show_summary=True)


@pytest.fixture(scope="module")
def case1():
    return resolve("case1")


@pytest.fixture(scope="module")
def model(case1):
    return Model.from_scene(case1, extra_particles=200, device="cpu")


def _pool(model, n=120, seed=0, x=(1.5, 8.5), z=(1.5, 6.5)):
    """About n particles over case1's floor, outside the tissue, active, in the last slots."""
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(*x, n), rng.uniform(1.0, 3.0, n), rng.uniform(*z, n)])
    p = keep_out(p, resolve("case1"), 0.3)
    return p, model.state_with_particles(p)


def test_image_loss_gradient_matches_finite_differences(model, case1):
    view = CameraView(model, default_camera(case1))
    x, state = _pool(model, 30)
    observed = view.depth(_pool(model, 30, seed=1)[1])[0]
    xs = wp.array(state.particle_x.numpy(), dtype=wp.vec3, requires_grad=True)
    loss, grad = view.gradient(xs, state.particle_status, observed)
    base = state.particle_x.numpy().astype(np.float64)
    eps = 2e-3
    for slot in np.nonzero(state.particle_status.numpy() == 1)[0][:4]:
        for k in range(3):
            plus, minus = base.copy(), base.copy()
            plus[slot, k] += eps
            minus[slot, k] -= eps
            lp = view.mismatch(wp.array(plus, dtype=wp.vec3), state.particle_status, observed)[0]
            lm = view.mismatch(wp.array(minus, dtype=wp.vec3), state.particle_status, observed)[0]
            fd = (lp - lm) / (2 * eps)
            assert abs(grad[slot, k] - fd) <= 0.03 * abs(fd) + 0.02, (slot, k, grad[slot, k], fd)
    assert np.all(grad[state.particle_status.numpy() != 1] == 0)


def test_default_camera_frames_the_domain(case1):
    camera = default_camera(case1)
    lo, hi = case1.domain_min, case1.domain_max
    corners = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], hi[2]]])
    uv = camera.project(corners)
    np.testing.assert_allclose(uv[0], [-0.5, -0.5], atol=0.6)
    assert uv[1][0] <= camera.width - 0.5 + 1e-6 and uv[1][1] <= camera.height - 0.5 + 1e-6
    with pytest.raises(ValueError, match="pixel_size"):
        default_camera(case1, pixel_size=0.0)
    with pytest.raises(ValueError, match="more than"):
        default_camera(case1, pixel_size=1e-4)
    with pytest.raises(ValueError, match="width"):
        Camera(fx=1, fy=1, cx=0, cy=0, pose=np.eye(4), width=0, height=4)


def test_view_surface_footprints_cover_the_floor(model, case1):
    view = CameraView(model, default_camera(case1))
    points, area, hit = view.surface
    assert hit.all()  # case1's tissue lies under every pixel of its domain
    extent = (case1.domain_max[0] - case1.domain_min[0]) * (case1.domain_max[2] - case1.domain_min[2])
    assert 0.95 * extent < area.sum() < 1.25 * extent
    with pytest.raises(ValueError, match="image size"):
        CameraView(model, Camera(fx=100, fy=100, cx=5, cy=5, pose=default_camera(case1).pose))


def test_shade_and_unshade_invert_within_eight_bits():
    d = np.linspace(0.0, 3.0, 301)
    back = unshade(shade(d))
    assert np.max(np.abs(back - d)) < 0.05
    assert np.all(np.diff(shade(d)[:, 1].astype(int)) <= 0)  # deeper blood is never brighter green


def test_place_particles_holds_exactly_those_and_keeps_the_schedule(model):
    x, state = _pool(model, 50)
    before_waiting = int(np.sum(state.particle_status.numpy() == 0))
    target = x[:20] + 0.1
    assert place_particles(model, state, 0, target) == 20
    data = state.to_numpy()
    active = data["particle_status"] == 1
    np.testing.assert_allclose(np.sort(data["particle_x"][active], axis=0), np.sort(target, axis=0), atol=1e-6)
    # The emitter's slots still wait: it bleeds on its schedule.
    emitter_slots = data["particle_status"][: model.emitters[0].max_particles]
    assert np.all(emitter_slots == 0)
    assert int(np.sum(data["particle_status"] == 0)) >= before_waiting - 20
    # More particles than free slots: as many as fit (the 200 spare slots; the emitter's wait).
    assert len(free_slots(model, data["particle_status"], 0)) == 200 - 20
    assert place_particles(model, state, 0, np.tile(target, (20, 1))) == 200


def test_correction_moves_the_image_toward_the_observation(model, case1):
    view = CameraView(model, default_camera(case1))
    _, truth = _pool(model, 150, seed=3, x=(2.0, 5.0), z=(2.0, 6.0))
    observed = unshade(shade(view.depth(truth)[0]))
    _, guess = _pool(model, 60, seed=4)  # fewer particles, spread elsewhere
    error_before = np.abs(view.depth(guess)[0] - observed).sum()
    [done] = StateCorrector(model, view, case1).correct(guess, observed)
    error_after = np.abs(view.depth(guess)[0] - observed).sum()
    assert done.added > 0 and done.removed > 0
    assert done.loss_after < 0.5 * done.loss_before
    assert error_after < 0.5 * error_before
    # Nothing seen where no blood is: no particle left over the empty half of the floor.
    x = guess.particle_x.numpy()[guess.particle_status.numpy() == 1]
    assert np.sum(x[:, 0] > 7.0) == 0
    # Every particle outside the tissue.
    from hemosuction.scenes import signed_distance
    assert signed_distance(case1, x).min() > 0.3 - 0.02


@pytest.mark.parametrize("degrees", [0.0, 40.0])
def test_a_correction_adds_the_volume_it_sees_through_a_tilted_camera(model, case1, degrees):
    """From an empty cavity toward a pool's image: the particles added hold the pool's volume, straight down and 40°
    tilted (where the rays cross the blood on a slant: a column as high as the thickness along the ray would hold
    1/cos 40° = 1.3 times too much)."""
    from _helpers import tilted_camera

    view = CameraView(model, tilted_camera(case1, degrees).resized(60))
    _, truth = _pool(model, 120, seed=7, x=(3.0, 7.0), z=(3.0, 5.0))
    seen = view.seen(truth).sum()
    observed = view.depth(truth)[0]
    empty = model.state_with_particles(np.zeros((0, 3)))
    [done] = StateCorrector(model, view, case1, iterations=0).correct(empty, observed)
    assert seen > 60 and done.added == pytest.approx(seen, rel=0.15)


def test_correcting_toward_its_own_image_changes_nothing_much(model, case1):
    view = CameraView(model, default_camera(case1))
    x, state = _pool(model, 80, seed=5)
    observed = view.depth(state)[0]
    [done] = StateCorrector(model, view, case1).correct(state, observed)
    assert done.added <= 2 and done.removed <= 2
    assert done.loss_after <= done.loss_before + 1e-6


def test_a_correction_that_would_leave_the_image_worse_keeps_the_state(model, case1, monkeypatch):
    """A correction whose edits leave the image loss higher than it found it is undone: the world keeps its
    particles, positions and velocities, and the correction says ``reverted`` (a trial saw one removal raise the loss
    fourfold). Here the edit is made to remove half the pool from a state that already matches its frame."""
    view = CameraView(model, default_camera(case1))
    _, state = _pool(model, 80, seed=5)
    observed = view.depth(state)[0]
    before = state.to_numpy()
    corrector = StateCorrector(model, view, case1, iterations=0)
    monkeypatch.setattr(corrector, "_edit", lambda x, status, *_: (np.nonzero(status == 1)[0][::2], np.zeros((0, 3))))
    [done] = corrector.correct(state, observed)
    after = state.to_numpy()
    assert done.reverted and done.removed == 0 and done.loss_after == done.loss_before
    for k in ("particle_status", "particle_x", "particle_v"):
        np.testing.assert_array_equal(after[k], before[k])
    monkeypatch.undo()
    [kept] = StateCorrector(model, view, case1).correct(state, observed)  # a correction that does not hurt stays
    assert not kept.reverted and kept.to_dict()["reverted"] is False


def test_with_rate_continues_the_schedule_without_a_burst():
    from hemosuction.kernels.integrate import emitted_count  # noqa: F401  (the schedule the kernel counts)
    from hemosuction.pbf.model import emitter_data

    e = EmitterSpec(position=(1, 1, 1), direction=(1, 0, 0), rate=1.0, max_particles=2000)
    step = 151
    emitted = 3 * (int(np.floor((step - 1) / 3.0)) + 1)
    for rate in (0.5, 1.0, 2.0, 2.9):
        new = with_rate(e, rate, step, emitted)
        data = emitter_data(new)

        def count(s):
            if s <= data.start_step:
                return 0
            rows = int(np.floor((s - 1 - data.start_step) / data.period + 1e-4)) + 1
            return min(rows * data.count_across, data.max_particles)

        assert abs(count(step) - emitted) <= 3, rate  # no burst, no gap
        later = count(step + 300) - count(step)
        assert abs(later - 300 * rate) <= 6, rate  # the new rate from here on


def _scheduled(emitter, step):
    """Particles ``emitter`` has emitted once the steps before ``step`` ran (``kernels.emitted_count``, in numpy)."""
    from hemosuction.pbf.model import emitter_data

    data = emitter_data(emitter)
    if step <= data.start_step:
        return 0
    rows = int(np.floor((step - 1 - data.start_step) / data.period + 1e-4)) + 1
    return min(rows * data.count_across, data.max_particles)


@pytest.mark.parametrize("rate", [0.5, 1.0, 1.5, 2.0, 2.9, 4.5])
def test_with_rate_re_anchored_every_ten_steps_bleeds_its_rate(rate):
    # The twin's identification re-anchors the controller's bleed at each correction. At the same rate that must
    # change nothing, and over many corrections the bleed must come to the rate, not lose part of a row each time
    # (it did: a row of 3 at 2 particles a step gave 18 a window of 10 steps, not 20).
    e = EmitterSpec(position=(1, 1, 1), direction=(1, 0, 0), rate=1.0, max_particles=100000, start_step=7)
    first = 151
    e = with_rate(e, rate, first, _scheduled(e, first))
    unchanged = e
    for step in range(first + 10, first + 300, 10):
        e = with_rate(e, rate, step, _scheduled(e, step))
        assert _scheduled(e, step) == _scheduled(unchanged, step)
        assert e.start_step == pytest.approx(unchanged.start_step, abs=1e-9), step
    # Alternating rates: each window's bleed within a row of rate x 10, and the whole within a row of the sum.
    e, total, expected = unchanged, 0, 0.0
    for n, step in enumerate(range(first + 10, first + 400, 10)):
        r = rate * (1.25 if n % 2 else 0.8)
        before = _scheduled(e, step)
        e = with_rate(e, r, step, before)
        assert _scheduled(e, step) == before  # no burst, no gap
        window = _scheduled(e, step + 10) - before
        assert abs(window - 10 * r) <= e.count_across, (step, r, window)
        total += window
        expected += 10 * r
    assert abs(total - expected) <= e.count_across, (total, expected)


def test_a_re_anchored_bleed_emits_its_rate_in_the_kernel():
    # The same on the device: kernels.emit_particles with the fractional starts that with_rate gives.
    n, count = 3000, 3
    e = EmitterSpec(position=(1.0, 1.0, 1.0), direction=(1.0, 0.0, 0.0), rate=1.0, max_particles=n)
    step, x, v, st = (wp.array([0], dtype=int), wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3),
                      wp.zeros(n, dtype=int))
    emitted, rate = [], 1.0
    for s in range(600):
        if s % 10 == 0 and s > 0:
            rate = 1.7 + 0.6 * np.sin(s)  # as an identification might move it
            e = with_rate(e, rate, s, int((st.numpy() != 0).sum()))
        out = [wp.zeros(1, dtype=int), wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3),
               wp.zeros(n, dtype=int)]
        wp.launch(K.emit_particles, n, inputs=[0, n, wp.array([emitter_data(e)], dtype=K.EmitterData), 0.01, step, x,
                                               v, st], outputs=out)
        step, x, v, st = out
        emitted.append(int((st.numpy() != 0).sum()))
    rates = [1.0] + [1.7 + 0.6 * np.sin(s) for s in range(10, 600, 10)]
    for w in range(1, 60):  # each window of 10 steps within a row of its rate's share
        assert abs((emitted[10 * w + 9] - emitted[10 * w - 1]) - 10 * rates[w]) <= count, w
    assert abs((emitted[-1] - emitted[9]) - 10 * sum(rates[1:])) <= count


def test_with_rate_keeps_the_start_of_a_bleed_that_has_not_begun():
    e = EmitterSpec(position=(1, 1, 1), direction=(1, 0, 0), rate=1.0, max_particles=500, start_step=300)
    later = with_rate(e, 2.0, 120, 0)
    assert later.start_step == 300 and later.rate == 2.0 and _scheduled(later, 300) == 0


def test_bleed_rate_estimator_steps_toward_the_volume_balance():
    est = BleedRateEstimator(1.0, gain=1.0)
    # 10 steps, 5 more particles of 0.44 cm³ seen than the simulation predicted: 0.5 / step more.
    assert est.update(seen_change=10 * 0.44, predicted_change=5 * 0.44, steps=10, particle_volume=0.44) == \
        pytest.approx(1.5)
    est = BleedRateEstimator(1.0, gain=0.5, low=0.5, high=2.0)
    for _ in range(20):
        est.update(100.0, 0.0, 10, 0.44)
    assert est.rate == 2.0 and len(est.history) == 21
    with pytest.raises(ValueError, match="rate"):
        BleedRateEstimator(0.0)


def test_bleed_rate_estimator_keeps_its_rate_within_half_a_particle():
    est = BleedRateEstimator(1.0, gain=1.0)
    # 0.4 of a particle more seen than predicted over 10 steps: within the band, the rate stays, and the window counts.
    assert est.update(seen_change=0.4 * 0.44, predicted_change=0.0, steps=10, particle_volume=0.44) == 1.0
    assert est.update(0.0, 0.4 * 0.44, 10, 0.44) == 1.0 and est.history == [1.0, 1.0, 1.0]
    # 0.6 of a particle: an update, as without a band.
    assert est.update(0.6 * 0.44, 0.0, 10, 0.44) == pytest.approx(1.06)
    assert BleedRateEstimator(1.0, gain=1.0, band=0.0).update(0.01, 0.0, 10, 0.44) > 1.0
    with pytest.raises(ValueError, match="band"):
        BleedRateEstimator(1.0, band=-1.0)


def test_mask_depth_is_a_fraction_of_a_layer(model):
    assert 0 < MASK_DEPTH < model.params.rest_spacing


def test_a_balance_with_the_suction_off_settles_the_bleed_rate_and_weighs_the_later_windows():
    """``settle``: the fill's balance sets the rate (gain 1) and its variance, (row / 2 / steps)²; a later window
    with the suction on then moves it by the Kalman gain P / (P + R), R = ((row / 2)² + suction_noise²) / k², and
    P shrinks by (1 − gain); without a settled balance the fixed gain is used, as before."""
    est = BleedRateEstimator(1.0, gain=0.5, row=3, suction_noise=3.0)
    # 50 steps of fill: 75 particles seen, 50 predicted at the scene's rate: 0.5 a step more.
    assert est.settle(75 * 0.44, 50 * 0.44, 50, 0.44) == pytest.approx(1.5)
    assert est.variance == pytest.approx((1.5 / 50) ** 2)
    p, r = est.variance, (1.5 ** 2 + 3.0 ** 2) / 10 ** 2
    gain = p / (p + r)
    # A window whose balance says 10 particles more: a hundredth of the way, not half of it.
    assert est.update(10 * 0.44, 0.0, 10, 0.44) == pytest.approx(1.5 + gain * 1.0)
    assert gain < 0.01 and est.variance == pytest.approx(p * (1 - gain))
    assert est.history == [1.0, pytest.approx(1.5), pytest.approx(1.5 + gain)]
    # With no suction noise and a short fill, the windows count as much as the fill did, step for step.
    est = BleedRateEstimator(1.0, row=3, suction_noise=0.0)
    est.settle(10 * 0.44, 10 * 0.44, 10, 0.44)
    assert est.update(10 * 0.44, 0.0, 10, 0.44) == pytest.approx(1.5)  # gain 1/2: two equal measurements
    plain = BleedRateEstimator(1.0, gain=0.5)
    assert plain.update(10 * 0.44, 0.0, 10, 0.44) == pytest.approx(1.5) and plain.variance is None
    with pytest.raises(ValueError, match="steps"):
        BleedRateEstimator(1.0).settle(1.0, 0.0, 0, 0.44)
    with pytest.raises(ValueError, match="row"):
        BleedRateEstimator(1.0, row=0)
    with pytest.raises(ValueError, match="suction_noise"):
        BleedRateEstimator(1.0, suction_noise=-1.0)
    # A fill's balance within half a particle (frames of the simulation's own physics) keeps the rate exactly.
    own = BleedRateEstimator(1.0, row=3)
    assert own.settle(20.3 * 0.44, 20.0 * 0.44, 20, 0.44) == 1.0 and own.variance == pytest.approx((1.5 / 20) ** 2)
