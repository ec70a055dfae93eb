"""A policy from outside the project, for ``tests/test_benchmark.py``: plugged in as ``_plugin_policy:TowardsBlood``
(pytest puts tests/ on the path, so this module imports as ``_plugin_policy``).

``TowardsBlood`` starts each world at a point of the tool box drawn from that world's seed (at the tool's lowest
height), then moves at the tool's step limit towards the centroid of its world's active blood, projected into the
tool box. It only uses what ``mpc.episode.plugin_policies`` hands a plug-in (the model, the constraints, the seeds),
so it shows the interface a user's controller needs; it is deterministic for a seed, and different seeds differ.
"""

from __future__ import annotations

import numpy as np


class TowardsBlood:
    """Seeded start, then straight at the blood's centroid (module docstring); lengths in cm."""

    def __init__(self, model, constraints, seeds):
        self.model = model
        self.constraints = constraints
        self.seeds = [int(s) for s in seeds]

    def reset(self, scene, state, *, progress=None, stop=None) -> np.ndarray:
        c = self.constraints
        starts = []
        for seed in self.seeds:
            rng = np.random.default_rng([seed, 15])
            p = c.lower + rng.uniform(0.2, 0.8, 3) * (c.upper - c.lower)
            p[1] = c.lower[1]
            starts.append(p)
        return c.project_points(np.array(starts))

    def act(self, state, nozzle, step):
        c, b = self.constraints, self.model.num_worlds
        n = self.model.particles_per_world
        x = state.particle_x.numpy().reshape(b, n, 3)
        active = state.particle_status.numpy().reshape(b, n) == 1
        here = np.array(np.broadcast_to(np.asarray(nozzle, float), (b, 3)))
        goal = here.copy()
        for w in range(b):
            if active[w].any():
                goal[w] = x[w][active[w]].mean(axis=0)
                goal[w, 1] = c.lower[1]
        return c.project_points(here + np.clip(goal - here, -c.max_step, c.max_step)), None


class NotAPolicy:
    """Has neither ``reset`` nor ``act``: the run that makes it fails with a message naming the policy."""

    def __init__(self, **kwargs):
        pass


class StartsInTheRidge(TowardsBlood):
    """Starts inside case1's ridge (2.9 < z < 5.3, top at y = 3), in the tool box: the tip is lifted onto the ridge."""

    def reset(self, scene, state, *, progress=None, stop=None):
        return np.array([4.75, 1.0, 3.85])


class NaNTarget(TowardsBlood):
    """Starts well, then returns a NaN target: the run fails, naming the policy and the step, and is not scored."""

    def act(self, state, nozzle, step):
        return np.full(3, np.nan), None


class Teleport(TowardsBlood):
    """Starts far outside the tool box and asks for its corners in turn: held to the box and the step limit."""

    def reset(self, scene, state, *, progress=None, stop=None):
        return np.full(3, 1000.0)

    def act(self, state, nozzle, step):
        return (self.constraints.upper if step % 2 else self.constraints.lower).copy(), None


class WrongShape(TowardsBlood):
    """Returns a target of two coordinates."""

    def act(self, state, nozzle, step):
        return np.zeros(2), None


class ActTakesTwo(TowardsBlood):
    """``act`` without the nozzle and the step: refused before the run, from its signature."""

    def act(self, state):  # noqa: D102 - the mistake under test
        return None


class ActNotCallable(TowardsBlood):
    """``act`` an attribute that is no method: refused before the run, saying so."""

    act = 3


class AsyncAct(TowardsBlood):
    """``act`` a coroutine function: refused before the run (an episode does not await)."""

    async def act(self, state, nozzle, step):  # noqa: D102 - the mistake under test
        return nozzle, None


class ResetWithoutKeywords(TowardsBlood):
    """``reset`` without ``progress`` and ``stop``: refused before the run."""

    def reset(self, scene, state):  # noqa: D102 - the mistake under test
        return np.zeros(3)


class NeedsConfig(TowardsBlood):
    """A constructor argument no episode gives: refused before the run, naming it."""

    def __init__(self, config_file):
        self.config_file = config_file


class BrokenConstructor(TowardsBlood):
    """Its constructor raises: the run is refused naming the class and the error."""

    def __init__(self, **kwargs):
        raise ValueError("config file missing")


class RaisesAtStep2(TowardsBlood):
    """Raises from its own code at control step 2: the run fails, naming the policy and the step."""

    def act(self, state, nozzle, step):
        if step == 2:
            _broken_helper()
        return super().act(state, nozzle, step)


def _broken_helper():
    raise RuntimeError("a bug in the user's controller")


NOT_CALLABLE = 3
"""A module attribute that is no class or function."""


class ExitsAtStep1(TowardsBlood):
    """Calls ``sys.exit`` from its own code: the run fails naming it, the command or the benchmark goes on."""

    def act(self, state, nozzle, step):
        if step == 1:
            raise SystemExit(5)
        return super().act(state, nozzle, step)


class ComplexTarget(TowardsBlood):
    """Returns a complex target: refused (numpy would drop the imaginary part with only a warning)."""

    def act(self, state, nozzle, step):
        return np.asarray(nozzle, complex) + 1j, None
