"""The built-in scenes in the fluid: the blood goes where the landmarks say (DESIGN §3b, paper Fig. 3)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hemosuction.mpc import Episode, EpisodeSettings
from hemosuction.scenes import resolve, signed_distance

OBSTACLE_Z = (2.9, 5.3)  # the obstacle block's z extent: the low channel is below, the high channel above


@functools.lru_cache(maxsize=None)
def warmed(name: str):
    """The scene after the paper's 200-step warm-up (suction off): scene, model, active positions."""
    scene = resolve(name)
    episode = Episode(scene, None, EpisodeSettings(warmup=200))
    model, state = episode.model, episode.warm_up()
    x = state.particle_x.numpy()[state.particle_status.numpy() == 1]
    return scene, model, x


@pytest.mark.parametrize("name", ["case1", "case2"])
def test_warm_up_fills_without_loss_or_leak(name):
    """After the 200-step warm-up every emitted particle is still in the cavity, above the tissue."""
    scene, model, x = warmed(name)
    assert len(x) == 201  # 67 rows of 3, one every 3 steps (the first at step 0)
    assert np.all(signed_distance(scene, x) > 0.25)


def test_case1_blood_runs_around_the_obstacle_toward_the_flow_end():
    """case1: the blood flows along the low channel, around the obstacle's free end and back along the high
    channel, so the pool's centroid ends nearer flowEnd than the bleed is."""
    scene, model, x = warmed("case1")
    end = np.asarray(scene.landmarks.flow_ends[0])
    bleed = np.asarray(scene.emitter.position)
    high = x[:, 2] > OBSTACLE_Z[1]
    assert high.mean() >= 0.2
    assert x[:, 0].max() > 6.5  # it went around the obstacle's free end
    assert np.linalg.norm(x.mean(0) - end) < np.linalg.norm(bleed - end)


def test_case2_blood_splits_into_both_channels():
    """case2: the jet hits the obstacle's end and splits: particles end up on both sides of the bleed."""
    scene, model, x = warmed("case2")
    low = x[:, 2] < OBSTACLE_Z[0]
    high = x[:, 2] > OBSTACLE_Z[1]
    assert low.mean() >= 0.2 and high.mean() >= 0.2
