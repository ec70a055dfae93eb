"""The controller's simulation corrected from what the camera sees, while the MPC runs (issue 17).

The paper's MPC re-plans every step from its own simulation of the cavity, and nothing tells that simulation where
the real blood went. ``StateCorrector.correct(state, observed)`` pulls it toward an observation, the blood's
thickness along each pixel of a camera (``pbf.CameraView``; what ``pbf.unshade`` reads from an endoscope's frame):

1. **remove**: in each x–z cell of the tissue under the image where the simulation shows more blood than the
   camera sees (by half a particle or more), the highest particles leave the simulation; where the camera sees
   none (thickness ≤ ``pbf.camera.MASK_DEPTH`` in every pixel of the cell), all of them;
2. **add**: where it shows less, the missing volume is seeded in columns above the tissue (and above the cell's
   particles) under the pixels where the camera sees more than the simulation shows, as ``scenes.from_observation``
   seeds a whole cavity, into free particle slots (slots the suction emptied, or spare slots past the emitter's:
   ``Model.from_scene(extra_particles=…)``);
3. **nudge**: the positions descend the image loss ``Σ (D(x) − D_observed)²`` (``CameraView.gradient``, through
   the taped splatting), each iteration's step rescaled so that no particle moves more than ``step`` [cm] (as
   Algorithm 2 rescales its gradient), halved when the loss would grow; particles are kept outside the tissue
   (``kernels.push_out_of_tissue``).

The velocities of the particles kept are kept; a particle added starts at rest.

``place_particles`` is the oracle's correction: a world holds exactly the given particles (the true state, in the
twin experiment's run (a)). ``BleedRateEstimator`` identifies the bleed rate from the blood volume the camera sees:
between two corrections the simulation, started from the corrected state, predicts the volume the camera will see;
the difference is the bleed it missed (module ``mpc.twin``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from hemosuction import kernels as K
from hemosuction.pbf import Model, State
from hemosuction.pbf.camera import MASK_DEPTH, CameraView
from hemosuction.scenes import EmitterSpec
from hemosuction.scenes.observation import BloodColumns, particles_from_columns


@dataclass
class Correction:
    """What one correction of one world did."""

    removed: int
    """Particles taken out (their pixel showed no blood)."""
    added: int
    """Particles seeded where blood was seen and not simulated."""
    dropped: int
    """Particles that should have been added but found no free slot."""
    loss_before: float
    """Image loss before the correction [cm⁶]."""
    loss_after: float
    """Image loss after it [cm⁶]."""
    seconds: float = 0.0
    """Wall time of the correction (all worlds) [s]."""
    reverted: bool = False
    """The correction would have left the image loss higher than it found it (a particle removed whole where half of
    one was too much, spread over pixels that agreed), so the world kept the state it had."""

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def free_slots(model: Model, status: np.ndarray, world: int) -> np.ndarray:
    """Slot indices of ``world`` that may take a particle: emptied by the suction (or a correction), or spare
    (past the emitter's ``max_particles``, never emitted)."""
    ppw = model.particles_per_world
    s = status[world * ppw : (world + 1) * ppw]
    spare = np.arange(ppw) >= int(model.emitters[world].max_particles)
    return world * ppw + np.nonzero((s == int(K.STATUS_REMOVED)) | ((s == int(K.STATUS_WAITING)) & spare))[0]


def place_particles(model: Model, state: State, world: int, x, v=None) -> int:
    """Make ``world`` of ``state`` hold exactly the particles ``x`` [cm] (n, 3), velocities ``v`` [cm/s] (default 0):
    its active particles are taken out, and ``x`` goes into its emitted and spare slots; the emitter's waiting
    slots keep waiting, so it bleeds on its schedule. Returns the particles placed (fewer than n only when the world
    has too few slots: ``Model.from_scene(extra_particles=…)``)."""
    x = np.asarray(x, dtype=np.float32).reshape(-1, 3)
    v = np.zeros_like(x) if v is None else np.asarray(v, dtype=np.float32).reshape(-1, 3)
    data = state.to_numpy()
    status, px, pv = data["particle_status"], data["particle_x"], data["particle_v"]
    ppw = model.particles_per_world
    lo = world * ppw
    mine = slice(lo, lo + ppw)
    status[mine][status[mine] == int(K.STATUS_ACTIVE)] = int(K.STATUS_REMOVED)
    slots = free_slots(model, status, world)
    n = min(len(x), len(slots))
    px[slots[:n]], pv[slots[:n]] = x[:n], v[:n]
    status[slots[:n]] = int(K.STATUS_ACTIVE)
    state.set_numpy(particle_x=px, particle_v=pv, particle_status=status)
    return n


class StateCorrector:
    """Corrects every world of a ``model``'s state toward the camera's observation (module docstring).

    ``iterations``: nudges of the positions by the image loss's gradient; ``step``: the most a particle moves in one
    [cm]; ``cell``: the side of the cells in which volumes are compared [cm] (``_edit``)."""

    def __init__(self, model: Model, view: CameraView, scene, *, iterations: int = 10, step: float = 0.1,
                 cell: float | None = None):
        if int(iterations) < 0:
            raise ValueError(f"StateCorrector: iterations must be >= 0, got {iterations!r}")
        if not (np.isfinite(step) and step > 0):
            raise ValueError(f"StateCorrector: step must be a finite length > 0 [cm], got {step!r}")
        self.model, self.view, self.scene = model, view, scene
        self.iterations, self.step = int(iterations), float(step)
        self.cell = float(2.0 * model.params.rest_spacing if cell is None else cell)
        """Side of the x–z cells in which volumes are compared [cm] (default two rest spacings: wider than a
        particle's splat, so a cell's volume is not blurred away into its neighbours)."""
        if not (np.isfinite(self.cell) and self.cell > 0):
            raise ValueError(f"StateCorrector: cell must be a finite length > 0 [cm], got {cell!r}")
        self._x = wp.zeros(model.particle_count, dtype=wp.vec3, device=model.device, requires_grad=True)

    def correct(self, state: State, observed) -> list[Correction]:
        """Correct ``state`` in place toward ``observed`` (thickness [cm], (rows, columns) or (num_worlds, rows,
        columns)); one ``Correction`` per world."""
        t = time.perf_counter()
        m, view = self.model, self.view
        worlds, ppw = m.num_worlds, m.particles_per_world
        obs = np.asarray(observed, dtype=float)
        obs = np.broadcast_to(obs, (worlds, *view.shape)) if obs.shape == view.shape else obs
        before = view.mismatch(state.particle_x, state.particle_status, obs)
        depth = view.depth(state)
        data = state.to_numpy()
        status, px, pv = data["particle_status"], data["particle_x"], data["particle_v"]
        was = {k: data[k].copy() for k in ("particle_status", "particle_x", "particle_v")}
        removed, added, dropped = [], [], []
        for w in range(worlds):
            gone, new = self._edit(px[w * ppw : (w + 1) * ppw], status[w * ppw : (w + 1) * ppw], depth[w], obs[w])
            status[w * ppw + gone] = int(K.STATUS_REMOVED)
            slots = free_slots(m, status, w)
            n = min(len(new), len(slots))
            px[slots[:n]], pv[slots[:n]] = new[:n], 0.0
            status[slots[:n]] = int(K.STATUS_ACTIVE)
            removed.append(len(gone))
            added.append(n)
            dropped.append(len(new) - n)
        state.set_numpy(particle_x=px, particle_v=pv, particle_status=status)
        after = self._nudge(state, obs)
        worse = np.nonzero(after > before)[0]
        if len(worse):  # a world the correction left further from the frame keeps the state it had
            now = state.to_numpy()
            for w in worse:
                part = slice(w * ppw, (w + 1) * ppw)
                for k in was:
                    now[k][part] = was[k][part]
                removed[w], added[w], after[w] = 0, 0, before[w]
            state.set_numpy(**{k: now[k] for k in was})
        seconds = time.perf_counter() - t
        return [Correction(removed=removed[w], added=added[w], dropped=dropped[w], loss_before=float(before[w]),
                           loss_after=float(after[w]), seconds=seconds, reverted=bool(w in worse))
                for w in range(worlds)]

    def _edit(self, x: np.ndarray, status: np.ndarray, depth: np.ndarray, observed: np.ndarray):
        """One world's removals and additions (module docstring, steps 1–2), cell by cell.

        The tissue under the image is cut into square x–z cells of ``cell`` [cm]; in each, the volume the camera
        sees (Σ D_seen × A over the pixels whose ray meets the tissue there, A the pixel's cross-section across the
        view, ``CameraView.pixel_area``) is compared with the volume the simulation shows there (the same sum of its
        own image). A cell that shows at least half a particle too much
        loses its highest particles (the surface the camera sees); one that shows too little gains columns where the
        camera sees more blood than the simulation shows, seeded above the tissue as ``scenes.from_observation``
        seeds, lifted over the particles already in the cell: a column over a pixel's horizontal footprint F holds
        its volume, D · A / F high (D itself for a camera straight above, where A = F; less for a tilted one, whose
        rays cross the blood on a slant). A cell the camera sees empty loses every particle.
        Returns (slot indices within the world to remove, positions [cm] (n, 3) to add)."""
        m, view = self.model, self.view
        spacing, volume_each = m.params.rest_spacing, view.particle_volume
        hits, footprint, hit = view.surface
        area = view.pixel_area
        lo = np.asarray(m.domain_min, float)[[0, 2]]
        pixel_cell = np.floor((hits[..., [0, 2]] - lo) / self.cell).astype(np.int64)
        key = pixel_cell[..., 0] * 1_000_003 + pixel_cell[..., 1]
        seen = np.where(hit, observed * area, 0.0)
        shown = np.where(hit, depth * area, 0.0)
        cells, inverse = np.unique(key[hit], return_inverse=True)
        seen_cell = np.bincount(inverse, weights=seen[hit], minlength=len(cells))
        shown_cell = np.bincount(inverse, weights=shown[hit], minlength=len(cells))
        empty_cell = np.bincount(inverse, weights=(observed[hit] > MASK_DEPTH).astype(float), minlength=len(cells)) == 0
        active = np.nonzero(status == int(K.STATUS_ACTIVE))[0]
        pc = np.floor((x[active][:, [0, 2]] - lo) / self.cell).astype(np.int64)
        particle_key = pc[:, 0] * 1_000_003 + pc[:, 1]
        where = np.searchsorted(cells, particle_key)
        known = (where < len(cells)) & (cells[np.minimum(where, len(cells) - 1)] == particle_key)
        gone, columns = [], []
        for c in range(len(cells)):
            mine = active[known & (where == c)]
            if empty_cell[c]:
                gone.extend(mine.tolist())
                continue
            excess = (shown_cell[c] - seen_cell[c]) / volume_each
            if excess >= 0.5 and len(mine):
                count = min(int(np.floor(excess + 0.5)), len(mine))
                gone.extend(mine[np.argsort(-x[mine, 1])[:count]].tolist())
            elif excess <= -0.5:
                pix = hit & (key == cells[c]) & (observed > depth)
                if not pix.any():
                    continue
                need = -excess * volume_each
                extra = (observed - depth)[pix]
                scale = need / max(float(np.sum(extra * area[pix])), 1e-12)
                lift = float(x[mine, 1].max()) + 0.5 * spacing if len(mine) else None
                height = extra * scale * area[pix] / np.maximum(footprint[pix], 1e-12)
                columns.append((hits[pix], footprint[pix], height, lift))
        new = []
        for surface, area, d, lift in columns:
            cols = BloodColumns(surface=surface.copy(), footprint=area, depth=d, pixels=np.zeros((len(d), 2), int))
            if lift is not None:
                cols.surface[:, 1] = np.maximum(cols.surface[:, 1], lift)
            new.append(particles_from_columns(cols, self.scene, spacing=spacing,
                                              clearance=m.params.particle_radius, allow_empty=True))
        return np.asarray(gone, dtype=np.int64), (np.concatenate(new) if new else np.zeros((0, 3)))

    def _nudge(self, state: State, obs: np.ndarray) -> np.ndarray:
        """Descend the image loss in the positions (module docstring, step 3); the loss per world after."""
        m, view = self.model, self.view
        worlds, ppw = m.num_worlds, m.particles_per_world
        status = state.particle_status
        active = (status.numpy() == int(K.STATUS_ACTIVE)).reshape(worlds, ppw)
        step = np.full(worlds, self.step)
        wp.copy(self._x, state.particle_x)
        self._push_out(self._x, status)  # every trial is pushed out; so is the start, to compare like with like
        x = self._x.numpy().astype(float).reshape(worlds, ppw, 3)
        loss, grad = view.gradient(self._x, status, obs)
        for _ in range(self.iterations):
            g = grad.reshape(worlds, ppw, 3) * active[..., None]
            biggest = np.abs(g).reshape(worlds, -1).max(axis=1)
            if not np.any(biggest > 0):
                break
            trial = x - (step / np.where(biggest > 0, biggest, 1.0))[:, None, None] * g
            self._x.assign(trial.reshape(-1, 3).astype(np.float32))
            self._push_out(self._x, status)
            trial_loss, trial_grad = view.gradient(self._x, status, obs)
            better = trial_loss < loss
            moved = self._x.numpy().astype(float).reshape(worlds, ppw, 3)
            x = np.where(better[:, None, None], moved, x)
            loss = np.where(better, trial_loss, loss)
            grad = np.where(np.repeat(better, ppw)[:, None], trial_grad, grad)
            step = np.where(better, step, 0.5 * step)
        state.set_numpy(particle_x=x.reshape(-1, 3))
        return loss

    def _push_out(self, x: wp.array, status: wp.array) -> None:
        m = self.model
        p = m.params
        wp.launch(K.push_out_of_tissue, dim=m.particle_count,
                  inputs=[m.mesh.id, p.particle_radius, p.boundary_query_distance, wp.vec3(*m.domain_min),
                          wp.vec3(*m.domain_max), status], outputs=[x], device=m.device)


def with_rate(emitter: EmitterSpec, rate: float, state_step: int, emitted: int) -> EmitterSpec:
    """``emitter`` bleeding ``rate`` [particles / step] from step ``state_step`` on, after ``emitted`` particles:
    its schedule re-anchored (``start_step``, fractional) so that the rows already emitted stay emitted (no burst,
    no gap) and the next row keeps the progress the old schedule had made toward it: it comes when the same share
    of a period is left, a period of the new rate. So a re-anchoring at the same rate changes nothing, and many in a
    row bleed ``rate`` a step (the twin's identification re-anchors at every correction). A bleed that has not
    started keeps its start."""
    count = int(emitter.count_across)
    period = count / float(rate)
    rows = int(np.ceil(emitted / count))
    now = float(int(state_step) - 1)  # the last step run: rows due by then are out
    if rows == 0:
        start = max(float(emitter.start_step), float(state_step))
    else:
        # The share of a period until the old schedule's next row (in (0, 1]), carried over to the new period; kept
        # a hair above 0 so that the kernel's rounding allowance (kernels.emitted_count) does not let it out early.
        left = (float(emitter.start_step) + rows * float(emitter.period) - now) / float(emitter.period)
        start = now + float(np.clip(left, 1.0e-3, 1.0)) * period - rows * period
    return EmitterSpec(position=emitter.position, direction=emitter.direction, rate=float(rate),
                       speed=emitter.speed, max_particles=emitter.max_particles, width=emitter.width,
                       count_across=count, start_step=start)


SUCTION_NOISE = 3.0
"""What a window's volume balance misses when the suction runs [particles, one standard deviation]: the truth's
suction removes from nearly the same pool −8 to +9 particles a window of 10 steps more than the controller's
predicts (std 3.1 over 60 windows of four scenes; ``docs/RESULTS.md``, *What limits the bleed estimate*), which the
camera cannot tell from bleed."""


class BleedRateEstimator:
    """The bleed rate [particles / step] identified from the volume the camera sees (module docstring).

    Between two corrections k steps apart, the camera sees the volume change ΔV_seen and the simulation, started
    from the first corrected state, predicts ΔV_sim. The bleed enters the volume as rate · k · V_particle, so
    ∂(ΔV_seen − ΔV_sim)² / ∂rate is known in closed form and one gradient step with the Gauss–Newton step length,
    ``rate += gain · (ΔV_seen − ΔV_sim) / (k · V_particle)``, moves the estimate; ``gain`` < 1 averages the noise of
    the suction, which removes what the camera sees and what the simulation predicts differently. A window whose
    balance is within ``band`` particles (half a particle: the resolution of the correction, which adds and removes
    blood by half a particle or more) leaves the estimate as it is: a frame's 8-bit rounding is not evidence of a
    bleed, and a schedule re-anchored at a rate off by a hair can move a row of the bleed by a whole step. The
    estimate stays within [``low``, ``high``] × the first guess.

    ``settle`` takes a balance with the suction off (the cavity filling before control): there nothing but the bleed
    changes the volume, to within a row of the bleed (``row`` particles, its ``count_across``), so the estimate
    becomes what that balance says, and it is known to a variance of (row / 2 / steps)². From then on each window's
    balance is weighed against it as a Kalman filter of a constant rate weighs a measurement: its variance is
    ((row / 2)² + ``suction_noise``²) / k², the gain P / (P + that), and P shrinks with each window. Before a
    settled balance no variance is known for the first guess (the scene's own rate), and the fixed ``gain`` is used."""

    def __init__(self, rate: float, *, gain: float = 0.5, low: float = 0.25, high: float = 4.0, band: float = 0.5,
                 row: int = 3, suction_noise: float = SUCTION_NOISE):
        if not (np.isfinite(rate) and rate > 0):
            raise ValueError(f"BleedRateEstimator: rate must be > 0 [particles / step], got {rate!r}")
        if not (np.isfinite(band) and band >= 0):
            raise ValueError(f"BleedRateEstimator: band must be >= 0 [particles], got {band!r}")
        if not (int(row) == row and row >= 1):
            raise ValueError(f"BleedRateEstimator: row must be a whole number >= 1 [particles], got {row!r}")
        if not (np.isfinite(suction_noise) and suction_noise >= 0):
            raise ValueError(f"BleedRateEstimator: suction_noise must be >= 0 [particles], got {suction_noise!r}")
        self.rate, self.gain, self.band = float(rate), float(gain), float(band)
        self.row, self.suction_noise = int(row), float(suction_noise)
        self.bounds = (low * float(rate), high * float(rate))
        self.variance: float | None = None
        """The estimate's variance [(particles / step)²] once a balance was settled (``settle``); None before."""
        self.history: list[float] = [float(rate)]
        """The estimate after each update, the first guess first [particles / step]."""

    def settle(self, seen_change: float, predicted_change: float, steps: int, particle_volume: float) -> float:
        """The estimate from a balance over ``steps`` steps with the suction off [cm³]; the new estimate. A balance
        within ``band`` leaves the rate as it is (frames of the simulation's own physics), and settles it all the
        same."""
        if steps <= 0:
            raise ValueError(f"BleedRateEstimator.settle: steps must be >= 1, got {steps!r}")
        missed = (float(seen_change) - float(predicted_change)) / particle_volume  # [particles]
        if abs(missed) >= self.band:  # within it the rate is the scene's to the balance's resolution: kept exactly
            self.rate = float(np.clip(self.rate + missed / steps, *self.bounds))
        self.variance = (0.5 * self.row / steps) ** 2
        self.history.append(self.rate)
        return self.rate

    def update(self, seen_change: float, predicted_change: float, steps: int, particle_volume: float) -> float:
        """One update from the volume change seen and predicted over ``steps`` steps [cm³]; the new estimate."""
        if steps <= 0:
            return self.rate
        missed = (float(seen_change) - float(predicted_change)) / particle_volume  # [particles]
        if abs(missed) >= self.band:
            gain = self.gain
            if self.variance is not None:
                noise = ((0.5 * self.row) ** 2 + self.suction_noise ** 2) / steps ** 2
                gain = self.variance / (self.variance + noise)
                self.variance *= 1.0 - gain
            self.rate = float(np.clip(self.rate + gain * missed / steps, *self.bounds))
        self.history.append(self.rate)
        return self.rate


__all__ = ["SUCTION_NOISE", "BleedRateEstimator", "Correction", "StateCorrector", "free_slots", "place_particles",
           "with_rate"]
