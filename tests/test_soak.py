"""Soak: a long MPC run on case1 stays finite, outside the tissue, and within the particle cap (issue 8)."""

from __future__ import annotations

import numpy as np
import pytest

from hemosuction.mpc import MPCParams, make_policies, warm_up
from hemosuction.pbf import Model, SolverPBF
from hemosuction.scenes import resolve, signed_distance

STEPS = 10_000
CHECK_EVERY = 250


@pytest.mark.slow
def test_soak_10000_steps_of_mpc_on_case1():
    """10 000 control steps of case1 with a slow bleed (it lasts the whole run) and a light MPC: no non-finite
    value, no particle inside the tissue at any checked step, never more particles than the cap, none lost."""
    scene = resolve("case1")
    scene.emitter.rate = 0.05  # a row of 3 every 60 steps: 500 particles over the 10 000 steps
    model = Model.from_scene(scene)
    solver = SolverPBF(model)
    state = warm_up(model, solver, 200, scene.suction.start)
    policy = make_policies("mpc", scene, model, mpc=MPCParams(horizon=5, iterations=1), start_samples=0)[0]
    nozzle = policy.reset(scene, state)
    control = model.control()
    other = model.state()
    checked = 0
    for k in range(STEPS):
        nozzle = policy.act(state, k)
        assert np.all(np.isfinite(nozzle))
        control.set_nozzle(nozzle)
        solver.step(state, other, control)
        state, other = other, state
        if k % CHECK_EVERY == CHECK_EVERY - 1:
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
    assert checked == STEPS // CHECK_EVERY
    assert model.status_counts(state)[0, 2] > 300  # the MPC removed most of the blood
