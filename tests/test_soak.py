"""Soak: a long MPC run on case1 stays finite, outside the tissue, and within the particle cap (issue 8)."""

from __future__ import annotations

import numpy as np
import pytest

from hemosuction.mpc import Episode, EpisodeSettings
from hemosuction.scenes import resolve, signed_distance

STEPS = 10_000
CHECK_EVERY = 250


@pytest.mark.slow
def test_soak_10000_steps_of_mpc_on_case1():
    """10 000 control steps of case1 with a slow bleed (it lasts the whole run) and a light MPC: no non-finite
    value, no particle inside the tissue at any checked step, never more particles than the cap, none lost."""
    scene = resolve("case1")
    scene.emitter.rate = 0.05  # a row of 3 every 60 steps: 500 particles over the 10 000 steps
    episode = Episode(scene, "mpc", EpisodeSettings(warmup=200, steps=STEPS, horizon=5, iterations=1,
                                                    start_samples=0))
    model = episode.model
    checked = 0

    def check(record):
        nonlocal checked
        assert np.all(np.isfinite(record.nozzle))
        if (record.step - 200) % CHECK_EVERY == CHECK_EVERY - 1:
            state = record.state
            host = state.to_numpy()
            status = host["particle_status"]
            active = status == 1
            assert np.all(np.isfinite(host["particle_x"])) and np.all(np.isfinite(host["particle_v"]))
            counts = model.status_counts(state)[0]
            assert counts[3] == 0, "lost particles"
            assert counts[1] + counts[2] <= scene.emitter.max_particles
            if active.any():
                assert signed_distance(scene, host["particle_x"][active]).min() > 0.0
            checked += 1

    (result,), = episode.run(observer=check)
    assert checked == STEPS // CHECK_EVERY and len(result.remaining) == STEPS + 1
    assert model.status_counts(episode.loop.state)[0, 2] > 300  # the MPC removed most of the blood
