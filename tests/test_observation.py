"""Scenes initialised from observation: particles seeded where a camera sees blood, in the built-in case 1 cavity."""

from __future__ import annotations

import numpy as np
import pytest

from hemosuction.pbf import Model, SimParams
from hemosuction.scenes import resolve, signed_distance
from hemosuction.scenes.observation import (
    PARTICLE_RADIUS,
    REST_SPACING,
    Camera,
    blood_columns,
    from_observation,
    load_observation,
    observed_volume,
    save_observation,
)

W, H = 200, 164
FLOOR = 1.0
"""The cavity floor's top [cm]."""


@pytest.fixture(scope="module")
def scene():
    return resolve("case1")


def _top_down() -> Camera:
    """A camera 29 cm above the floor, looking down at the cavity's centre: about 0.05 cm per pixel."""
    return Camera.looking_down((5.0, FLOOR + 29.0, 4.1), W, H, fx=580.0)


def _floor_points(camera: Camera, shape=(H, W)) -> np.ndarray:
    """Where each pixel's ray meets the plane y = FLOOR [cm], shape (H, W, 3)."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    d = camera.ray_directions(u, v)
    t = (FLOOR - camera.center[1]) / d[..., 1]
    return camera.center + t[..., None] * d


def _channel_observation(camera: Camera, x=(0.7, 9.3), z=(0.6, 2.8)):
    """Blood along the low-z channel (between the outer wall at z = 0.5 and the obstacle at z = 2.9), 0.6–1.6 cm
    deep."""
    p = _floor_points(camera)
    mask = (p[..., 0] > x[0]) & (p[..., 0] < x[1]) & (p[..., 2] > z[0]) & (p[..., 2] < z[1])
    depth = np.where(mask, 1.1 + 0.5 * np.sin(1.3 * p[..., 0]), np.nan)  # NaN where there is no blood
    return mask, depth


def test_seeded_volume_matches_the_observation_and_stays_out_of_the_tissue(scene, device):
    """n · spacing³ is within 10 % of Σ depth × footprint, no particle is within its radius of the tissue."""
    camera = _top_down()
    mask, depth = _channel_observation(camera)
    volume = observed_volume(mask, depth, camera, scene)
    x = from_observation(mask, depth, camera, scene)
    seeded = len(x) * REST_SPACING**3
    assert abs(seeded - volume) / volume < 0.10, (seeded, volume)
    assert signed_distance(scene, x).min() >= PARTICLE_RADIUS
    assert np.all(x >= scene.domain_min) and np.all(x <= scene.domain_max)
    assert np.all(x[:, 2] < 2.9 - PARTICLE_RADIUS) and np.all(x[:, 0] > 0.5)  # in the channel it was seen in
    state = Model.from_scene(scene, device=device).state_with_particles(x)
    assert int((state.particle_status.numpy() == 1).sum()) == len(x)


def test_defaults_are_the_solver_rest_spacing_and_particle_radius():
    """The lattice pitch and the clearance default to SimParams' rest spacing and particle radius."""
    p = SimParams()
    assert REST_SPACING == p.rest_spacing and PARTICLE_RADIUS == p.particle_radius


def test_footprints_of_a_tilted_camera_add_up_to_the_floor_area(scene):
    """A camera tilted 10° sees a 6 × 1 cm patch of floor: its rays land there, its footprints sum to 6 cm²."""
    a = np.deg2rad(-10.0)  # its optical axis leans toward +z
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    shape = (160, 400)  # fine pixels (≈ 0.017 cm), so the patch's outline costs < 1 % of its area
    camera = Camera.looking_down((0.0, 0.0, 0.0), shape[1], shape[0], fx=1500.0)
    pose = camera.pose.copy()
    pose[:3, :3] = tilt @ pose[:3, :3]
    pose[:3, 3] = (5.0, FLOOR + 26.0, 1.7 + 26.0 * np.tan(a))  # looking at (5, 1, 1.7) from the low-z side
    camera = Camera(fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy, pose=pose)
    p = _floor_points(camera, shape)
    mask = (p[..., 0] > 2.0) & (p[..., 0] < 8.0) & (p[..., 2] > 1.2) & (p[..., 2] < 2.2)
    cols = blood_columns(mask, np.ones(mask.shape), camera, scene)
    np.testing.assert_allclose(cols.surface[:, 1], FLOOR, atol=1e-6)
    assert cols.footprint.sum() == pytest.approx(6.0, rel=0.01)
    assert cols.volume == pytest.approx(6.0, rel=0.01)


def test_observation_round_trips_through_npz(tmp_path):
    """save_observation / load_observation keep the mask, the depth and the camera."""
    camera = _top_down()
    mask, depth = _channel_observation(camera)
    path = save_observation(tmp_path / "obs.npz", mask, depth, camera)
    obs = load_observation(path)
    assert np.array_equal(obs.mask, mask)
    np.testing.assert_allclose(obs.depth[mask], depth[mask], rtol=1e-6)
    np.testing.assert_allclose(obs.camera.pose, camera.pose)
    assert (obs.camera.fx, obs.camera.fy, obs.camera.cx, obs.camera.cy) == (camera.fx, camera.fy, camera.cx, camera.cy)
    assert [p.name for p in tmp_path.iterdir()] == ["obs.npz"]


def test_bad_observations_are_named(scene, tmp_path):
    """Empty mask, shape mismatch, bad depth, non-rigid pose, upward camera, missed rays, bad file: named errors."""
    camera = _top_down()
    mask, depth = _channel_observation(camera)
    cases = [
        ("empty", np.zeros_like(mask), depth, camera),
        ("shape", mask, depth[:-1], camera),
        ("non-finite", mask, np.where(mask, np.inf, 0.0), camera),
        ("negative", mask, np.where(mask, -0.1, 0.0), camera),
    ]
    for words, m, d, cam in cases:
        with pytest.raises(ValueError, match=words):
            from_observation(m, d, cam, scene)
    with pytest.raises(ValueError, match="orthonormal"):
        Camera(fx=500, fy=500, cx=10, cy=10, pose=np.diag([2.0, 1.0, 1.0, 1.0]))
    up = camera.pose.copy()
    up[:3, 1:3] *= -1  # still rigid, now looking up
    with pytest.raises(ValueError, match="look down"):
        from_observation(mask, depth, Camera(fx=580, fy=580, cx=camera.cx, cy=camera.cy, pose=up), scene)
    away = camera.pose.copy()
    away[:3, 3] = (50.0, 30.0, 4.1)  # above empty space beside the cavity
    with pytest.raises(ValueError, match="see no tissue"):
        from_observation(mask, depth, Camera(fx=580, fy=580, cx=camera.cx, cy=camera.cy, pose=away), scene)
    np.savez(tmp_path / "bad.npz", mask=mask, depth=depth)
    with pytest.raises(ValueError, match="lacks fx, fy, cx, cy, pose"):
        load_observation(tmp_path / "bad.npz")
    # A stage given as the observation: said so, not numpy's advice on pickled data.
    (tmp_path / "cavity.usda").write_text("#usda 1.0\n")
    with pytest.raises(ValueError, match=r"is not an observation .npz .* \(it looks like a USD stage: that goes to "
                       r"--scene\)"):
        load_observation(tmp_path / "cavity.usda")
    with pytest.raises(ValueError, match="is a folder; name an observation .npz file"):
        load_observation(tmp_path)
