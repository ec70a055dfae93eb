"""Online identification of a fluid parameter from the camera's frames: the adhesion to the tissue (issue 17, item 4).

The controller's simulation steps with an adhesion a [cm/s²] (``SimParams.adhesion``, Akinci et al. 2013,
kernels/surface.py) that it does not know. Between two corrections of its state (``mpc.StateCorrector``) it ran k
steps from the corrected state under the nozzle positions it applied; the camera now shows where the true blood went.
``AdhesionEstimator.update`` replays those k steps on a tape (``pbf.Rollout``: the controller's own model, its
emitter and its solver, so at the current estimate the replay ends exactly where the controller's simulation is),
takes the image loss of the end state against the observed thickness (``CameraView.mismatch``, the loss
``StateCorrector`` descends in the positions) and backpropagates it to a through every step (the model's
differentiable ``Model.adhesion``).

The update is a bounded descent in θ = ln a (a is a scale: a step in θ is a factor on a, and a stays > 0), judged
by the loss: from the current estimate, a trial θ − ``step`` · sign(∂L/∂a) is replayed (forward and backward: its
loss, and its gradient for the next trial) and kept if its loss is lower; if the first trial fails, the opposite
direction is tried once (``probe``), later failures halve the step; ``trials`` such replays per correction. The
best θ found moves the estimate by ``gain`` of the way, θ ← θ + gain (θ_best − θ) (default ½: the windows' optima
scatter, and the gain averages them as ``BleedRateEstimator``'s does). Only the gradient's sign is used, and the
opposite probe, because with the walls' default normals (``SimParams.wall_normals = "cell"``) the gradient over a
10-step replay in a cavity is a poor guide to the loss: those normals turn in steps at the wall grid's cell faces,
so pushed particles jump and the loss with them, and the tape differentiates the pieces, not the jumps (in case1
its sign disagreed with central differences about as often as it agreed). With ``wall_normals = "smooth"`` the
loss is continuous and the tape's dL/da is within 2 % of central differences after 10 steps in case1
(tests/test_rollout.py); a descent on its value rather than its sign is not built yet. The estimate stays in [``low``, ``high``] (default: 50 cm/s² to SimParams'
bound particle_radius / dt², 3000 at the defaults), and one correction moves it by a factor of at most
exp(gain · trials · step) (1.57 at the defaults). The new estimate is set on the model (``Model.set_adhesion``):
every solver and rollout of it (the episode's loop, the MPC's horizons) steps with it from then on.

The controller's model must be built with the adhesion stage (``Model.adhesion_stage``: ``SimParams.adhesion`` > 0),
i.e. from a prior: the twin experiment's ``identify`` run builds it with ``TwinSettings.adhesion_prior``.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from hemosuction.pbf import Model, Rollout, SolverPBF, State
from hemosuction.pbf.camera import CameraView


class AdhesionEstimator:
    """The adhesion a [cm/s²] of ``model`` identified from the camera's observations (module docstring).

    ``steps``: the steps between two corrections (k, the replay's length); ``prior``: the first estimate (default
    the model's) [cm/s²]; ``step``: the trial step in ln a; ``trials``: replays per update after the first;
    ``gain``: the share of the way to the best trial the estimate moves; ``probe``: try the opposite of the
    gradient's direction when it fails at once; ``low``, ``high``: bounds on a [cm/s²]; ``solver``: the
    controller's solver (default a new one)."""

    def __init__(self, model: Model, view: CameraView, steps: int, *, prior: float | None = None,
                 step: float = 0.3, trials: int = 3, gain: float = 0.5, probe: bool = True, low: float = 50.0,
                 high: float | None = None, solver: SolverPBF | None = None):
        if not model.adhesion_stage:
            raise ValueError("AdhesionEstimator: the model has no adhesion stage (built with SimParams.adhesion = 0); "
                             "build it from a prior, SimParams.adhesion > 0")
        if int(steps) < 1:
            raise ValueError(f"AdhesionEstimator: steps = {steps!r} must be >= 1")
        if not (np.isfinite(step) and 0.0 < step <= 2.0):
            raise ValueError(f"AdhesionEstimator: step = {step!r} must lie in (0, 2] (a step in ln a)")
        if int(trials) < 0:
            raise ValueError(f"AdhesionEstimator: trials = {trials!r} must be >= 0")
        if not (np.isfinite(gain) and 0.0 < gain <= 1.0):
            raise ValueError(f"AdhesionEstimator: gain = {gain!r} must lie in (0, 1]")
        p = model.params
        high = float(p.particle_radius / p.dt**2 if high is None else high)
        if not (np.isfinite(low) and 0.0 < low <= high <= p.particle_radius / p.dt**2 * (1.0 + 1e-6)):
            raise ValueError(f"AdhesionEstimator: bounds low = {low!r}, high = {high!r} must satisfy 0 < low <= high "
                             f"<= particle_radius / dt² = {p.particle_radius / p.dt**2:g} [cm/s²]")
        prior = float(p.adhesion if prior is None else prior)
        if not (np.isfinite(prior) and low <= prior <= high):
            raise ValueError(f"AdhesionEstimator: prior = {prior!r} must lie in [low, high] = [{low:g}, {high:g}] "
                             "[cm/s²]")
        self.model, self.view = model, view
        self.steps, self.step, self.trials = int(steps), float(step), int(trials)
        self.gain, self.probe = float(gain), bool(probe)
        self.bounds = (float(low), high)
        """Where the estimate stays [cm/s²]."""
        self.rollout = Rollout(model, self.steps, solver=solver, use_graph=False)
        """The replay of the k steps since the last correction, on a tape."""
        self.adhesion = prior
        """The current estimate [cm/s²] (also the model's)."""
        model.set_adhesion(prior)
        self.history: list[float] = [prior]
        """The estimate after each update, the prior first [cm/s²]."""
        self.updates: list[dict] = []
        """Per update: the estimate before and after and the best trial [cm/s²], the image loss at the estimate
        before and at the best trial [cm⁶], ∂L/∂a at the start [cm⁶ / (cm/s²)], the replays it took and its
        seconds."""
        self._start = model.state()
        self._remembered = False

    def remember(self, state: State) -> None:
        """Keep ``state`` (the controller's, just corrected) as the start of the next replay."""
        self._start.assign(state)
        self._remembered = True

    def loss_and_grad(self, adhesion: float, nozzle, observed) -> tuple[float, float]:
        """The image loss (summed over the worlds) [cm⁶] at the end of the replay with the adhesion ``adhesion``
        [cm/s²] (set on the model) from the remembered state under ``nozzle`` ((k, 3) or (k, num_worlds, 3) [cm]),
        against ``observed`` (thickness [cm], as ``CameraView.mismatch`` takes it), and its derivative in a."""
        if not self._remembered:
            raise RuntimeError("AdhesionEstimator: remember(state) the start of the replay first")
        m, r = self.model, self.rollout
        m.set_adhesion(adhesion)
        r.record(self._start, nozzle)
        end = r.final_state
        loss, grad_x = self.view.gradient(end.particle_x, end.particle_status, observed)
        r.backward({end.particle_x: wp.array(grad_x.astype(np.float32), dtype=wp.vec3, device=m.device)})
        return float(np.sum(loss)), float(m.adhesion.grad.numpy()[0])

    def update(self, nozzle, observed) -> float:
        """One update (module docstring) from the k nozzle positions applied since ``remember`` and the thickness
        observed now; sets the model's adhesion to the new estimate and returns it [cm/s²]."""
        t = time.perf_counter()
        nozzle = np.asarray(nozzle, dtype=np.float32)
        if nozzle.shape[0] != self.steps:
            raise ValueError(f"AdhesionEstimator.update: {nozzle.shape[0]} nozzle positions for a replay of "
                             f"{self.steps} steps")
        lo, hi = np.log(self.bounds[0]), np.log(self.bounds[1])
        start = float(np.log(self.adhesion))
        loss, grad = self.loss_and_grad(self.adhesion, nozzle, observed)
        first_loss, first_grad = loss, grad
        theta, step, replays = start, self.step, 1
        direction = -np.sign(grad) if np.isfinite(grad) and grad != 0.0 else 1.0
        flipped = moved = False
        for _ in range(self.trials):
            if not np.isfinite(loss):
                break
            trial = float(np.clip(theta + direction * step, lo, hi))
            failed = trial == theta  # at a bound, pushed outward
            if not failed:
                trial_loss, trial_grad = self.loss_and_grad(float(np.exp(trial)), nozzle, observed)
                replays += 1
                failed = not trial_loss < loss
            if not failed:
                theta, loss, moved = trial, trial_loss, True
                if np.isfinite(trial_grad) and trial_grad != 0.0:
                    direction = -np.sign(trial_grad)
            elif self.probe and not (moved or flipped):
                direction, flipped = -direction, True
            else:
                step *= 0.5
        before = self.adhesion
        self.adhesion = float(np.clip(np.exp(start + self.gain * (theta - start)), *self.bounds))
        self.model.set_adhesion(self.adhesion)
        self.history.append(self.adhesion)
        self.updates.append({"before": before, "after": self.adhesion, "best": float(np.exp(theta)),
                             "loss_before": first_loss, "loss_best": loss, "gradient": first_grad,
                             "replays": replays, "seconds": time.perf_counter() - t})
        return self.adhesion


__all__ = ["AdhesionEstimator"]
