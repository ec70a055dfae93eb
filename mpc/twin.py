"""The twin experiment (issue 17): the controller meets a cavity whose physics it does not know, and sees it only
through the camera.

Two simulations of one scene run side by side, stepped with the same nozzle:

- the **truth** plays the real cavity: physics the controller does not know (``TwinSettings``: adhesion to the
  tissue, XSPH viscosity, and a bleed ``bleed_factor`` times the scene's); every score is the truth's;
- the **controller's own** simulation (the default physics, the scene's bleed; in run ``identify`` the adhesion of
  its current estimate) is what its policy plans on (Algorithm 2 rolls its horizon out from this state, Algorithm 3
  picks the start from it).

What the controller is told of the truth depends on the run:

- ``oracle`` (a): the true state itself, every step (``correction.place_particles``);
- ``oracle-k`` (a′, a diagnostic): the true state at t0 and every ``correct_every`` steps only, as often as a
  correction: what a perfect correction at that interval would give;
- ``open`` (b): nothing: it plans on its own simulation from its own warm-up;
- ``masks`` (c): every ``correct_every`` steps (and at t0) a frame of the truth's camera (``pbf.shade``, 8-bit
  Beer–Lambert colour), from which it reads the blood's thickness (``pbf.unshade``) and corrects its simulation
  toward it (``correction.StateCorrector``: particles removed and added where the images disagree, then nudged down
  the image loss's gradient);
- ``identify`` (d): as ``masks``, and two things the controller does not know identified from the frames: the bleed
  rate, from the blood volume they show (``correction.BleedRateEstimator``), given to its simulation's emitter; and
  the adhesion to the tissue (``identification.AdhesionEstimator``): the controller's simulation is built with the
  adhesion ``TwinSettings.adhesion_prior`` (so that it has the adhesion stage; the other runs' has none), and at
  every correction, before the state is corrected, the k steps since the last correction are replayed from the
  state that correction left, on a tape, and the image loss of where they end against the frame is descended in
  ln(adhesion) (directions from the gradient's sign, steps kept where the loss falls); the estimate is set on the
  controller's model, which its MPC plans with from then on. The bleed
  rate is updated after the adhesion, so that the replay bleeds as the controller's simulation did.
  ``adhesion_prior = 0`` leaves the adhesion out (the controller's physics is then the default, as in ``masks``).
  ``metered_suction`` adds what a metered suction line would tell: the volume the truth's nozzle lifted in each
  window, which the bleed's balance then counts instead of the controller's prediction of it. ``fill_window``
  watches the cavity fill before t0, the suction off: the frame that many steps before t0 and t0's give the bleed a
  balance that nothing else changes (``BleedRateEstimator.settle``), from the camera alone;
- ``known`` (d*, a diagnostic): as ``masks``, but the controller's simulation has the truth's physics and bleed
  from the start: what ``identify`` would reach with a perfect identification (``docs/RESULTS.md``: it leaves more
  than ``identify`` and ``masks``; the MPC plans better on the default physics).

``run_twin(scene, mode, settings, twin)`` runs one and returns a ``TwinResult``; ``run_twin(…, watch=f)`` shows
each step's two states to ``f``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hemosuction.kernels import STATUS_REMOVED
from hemosuction.pbf import SimParams, State
from hemosuction.pbf.camera import CameraView, shade, unshade
from hemosuction.scenes import EmitterSpec, resolve, scene_camera

from .correction import BleedRateEstimator, StateCorrector, place_particles, with_rate
from .identification import AdhesionEstimator
from .episode import Episode, EpisodeSettings
from .loop import Interrupted
from .metrics import SuctionMetrics, remaining_fraction, suction_metrics

TWIN_MODES = ("oracle", "open", "masks", "identify", "oracle-k", "known")
"""The twin experiment's runs: (a) the true state, (b) no correction, (c) correction from the frames, (d) correction
and identification of the bleed rate and the adhesion; two diagnostics, not in the experiment's default list: (a′)
the true state every ``correct_every`` steps only, and (d*) correction with the truth's physics and bleed known."""


@dataclass(kw_only=True)
class TwinSettings:
    """What the truth has that the controller does not know, and how the controller corrects itself."""

    adhesion: float = 1500.0
    """The truth's adhesion to the tissue [cm/s²] (``SimParams.adhesion``; the controller's is 0, but in run
    ``identify``, where it starts from ``adhesion_prior``)."""
    xsph_viscosity: float = 0.05
    """The truth's XSPH viscosity (``SimParams.xsph_viscosity``; the controller's is 0)."""
    bleed_factor: float = 1.5
    """The truth bleeds this many times the scene's rate (and up to this many times its particles)."""
    correct_every: int = 10
    """Control steps between two corrections (runs ``masks`` and ``identify``)."""
    nudge_iterations: int = 10
    """Gradient steps on the image loss in a correction (``StateCorrector.iterations``)."""
    nudge_step: float = 0.1
    """The most a particle moves in one of them [cm]."""
    rate_gain: float = 0.5
    """Gain of the bleed-rate update (``BleedRateEstimator.gain``)."""
    rate_band: float = 0.5
    """The volume balance of a window [particles] within which the bleed-rate estimate stays as it is
    (``BleedRateEstimator.band``)."""
    adhesion_prior: float = 500.0
    """Run ``identify``: the adhesion [cm/s²] the controller's simulation is built with and its estimate starts
    from (``AdhesionEstimator``; within its bounds, 50 cm/s² to particle_radius / dt² = 3000 at the defaults). 0:
    the adhesion is not identified (the controller's physics stays the default)."""
    adhesion_step: float = 0.3
    """Run ``identify``: the adhesion's trial step in ln(adhesion) (``AdhesionEstimator.step``)."""
    adhesion_trials: int = 3
    """Run ``identify``: replays of the adhesion's descent per correction after the first (``AdhesionEstimator
    .trials``); each costs a forward and backward pass over ``correct_every`` steps."""
    adhesion_gain: float = 0.5
    """Run ``identify``: the share of the way to a correction's best trial the estimate moves
    (``AdhesionEstimator.gain``)."""
    metered_suction: bool = False
    """Run ``identify``: the suction line is metered, so what the truth's nozzle lifted in each window between two
    frames is known (as a real suction canister's scale or flow sensor would give it), and the bleed-rate balance
    counts that volume instead of the controller's own prediction of it (``docs/RESULTS.md``: the two differ by
    about 15 % of a window's bleed, which the camera alone cannot tell from bleed). Needs the twin's truth (frames
    from elsewhere come with no meter)."""
    fill_window: int = 0
    """Run ``identify``: steps before t0 over which the camera watches the cavity fill with the suction off [steps]
    (0: not watched). The frame that many steps before t0 and t0's give the bleed rate a balance with no suction in
    it (``BleedRateEstimator.settle``), which the windows of the control loop then weigh against by their variance
    (``docs/RESULTS.md``, *The bleed rate from the fill*). Less than the warm-up's steps."""
    wall_normals: str = "cell"
    """The walls' normals in both simulations (``SimParams.wall_normals``). ``"smooth"`` gives the adhesion's
    gradient through the walls right (``docs/RESULTS.md``, *Gradients through the walls*), which the identification
    of run ``identify`` descends; ``"cell"``, the default, keeps every table's physics."""

    def __post_init__(self) -> None:
        checks = {
            "adhesion": 0.0 <= self.adhesion,
            "xsph_viscosity": 0.0 <= self.xsph_viscosity <= 1.0,
            "bleed_factor": 0.0 < self.bleed_factor <= 10.0,
            "correct_every": int(self.correct_every) >= 1,
            "nudge_iterations": int(self.nudge_iterations) >= 0,
            "nudge_step": 0.0 < self.nudge_step <= 1.0,
            "rate_gain": 0.0 < self.rate_gain <= 1.0,
            "rate_band": 0.0 <= self.rate_band <= 100.0,
            "adhesion_prior": self.adhesion_prior == 0.0 or 50.0 <= self.adhesion_prior <= 3000.0,
            "adhesion_step": 0.0 < self.adhesion_step <= 2.0,
            "adhesion_trials": int(self.adhesion_trials) >= 0,
            "adhesion_gain": 0.0 < self.adhesion_gain <= 1.0,
            "wall_normals": self.wall_normals in ("cell", "smooth"),
            "metered_suction": isinstance(self.metered_suction, bool),
            "fill_window": int(self.fill_window) == self.fill_window and self.fill_window >= 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"TwinSettings.{name} = {getattr(self, name)!r} is out of range")

    def truth_physics(self, base: SimParams | None = None) -> SimParams:
        """The truth's ``SimParams``: ``base`` (default: the authors') with this adhesion, viscosity and wall
        normals."""
        return dataclasses.replace(base or SimParams(), adhesion=float(self.adhesion),
                                   xsph_viscosity=float(self.xsph_viscosity), wall_normals=self.wall_normals)

    def own_physics(self, identify_adhesion: bool) -> SimParams:
        """The controller's ``SimParams``: the authors', with the adhesion stage from ``adhesion_prior`` when it is
        identified, and these wall normals."""
        return SimParams(adhesion=float(self.adhesion_prior) if identify_adhesion else 0.0,
                         wall_normals=self.wall_normals)

    def truth_emitter(self, emitter: EmitterSpec) -> EmitterSpec:
        """The truth's bleed: ``bleed_factor`` times the rate and the particles of ``emitter``."""
        return dataclasses.replace(emitter, rate=emitter.rate * self.bleed_factor,
                                   max_particles=int(np.ceil(emitter.max_particles * self.bleed_factor)))


@dataclass
class TwinResult:
    """One twin run, scored on the truth."""

    mode: str
    policy: str
    remaining: np.ndarray
    """The truth's f(t), t0 … t0 + steps."""
    nozzle_path: np.ndarray
    """The nozzle at t0 and during each control step [cm], shape (steps + 1, 3)."""
    metrics: SuctionMetrics
    blood_at_t0: int
    """The truth's particles below y_goal at t0."""
    true_rate: float
    """The truth's bleed rate [particles / step]."""
    rate_estimates: list = field(default_factory=list)
    """Run ``identify``: the estimate after each correction (the scene's rate first; with ``fill_window``, the
    fill's balance second, at t0) [particles / step]."""
    fill: dict = field(default_factory=dict)
    """Run ``identify`` with ``TwinSettings.fill_window``: the fill's balance: ``steps``, the two ``frames`` (steps
    from the warm-up's start), the particles' volume the frames show added (``seen``) and the controller's warm-up
    added at the scene's rate (``predicted``) over the pixels readable in both (``readable``, their share), the
    ``rate`` it gives [particles / step]; ``bounded``, the rate the balance said where the estimate's ``bounds`` held it;
    ``truth_bleed_ended`` (the twin), where the truth's bleed had emitted all its particles by t0. Or ``skipped``,
    why not (a frame that did not come or cannot be read). Empty otherwise."""
    true_adhesion: float = 0.0
    """The truth's adhesion to the tissue [cm/s²]."""
    adhesion_estimates: list = field(default_factory=list)
    """Run ``identify`` (``adhesion_prior`` > 0): the adhesion's estimate after each correction during the control
    loop, the prior first [cm/s²]."""
    adhesion_updates: list = field(default_factory=list)
    """Per adhesion update: the step, the estimate before and after and the best trial [cm/s²], the replay's image
    loss at the estimate and at the best trial [cm⁶], ∂L/∂a at the start, the replays it took and its seconds
    (``AdhesionEstimator.updates``)."""
    corrections: list = field(default_factory=list)
    """Per correction: step, particles removed / added / dropped, image loss before and after, seconds."""
    image_error: list = field(default_factory=list)
    """Per correction (runs ``masks``, ``identify``) or every ``correct_every`` steps (``oracle``, ``open``): the
    relative image error |D_sim − D_seen|₁ / |D_seen|₁ before the correction (how far the controller's picture had
    drifted)."""
    wall_time: dict = field(default_factory=dict)
    """Seconds: ``start_selection``, ``control`` (the control loop: the policy's steps and both simulations, without
    the corrections), ``policy`` (of that, the policy's own steps: what a control step costs the controller, the
    two simulations' advance left out), ``truth`` (of that, the true simulation's steps and its camera's frames:
    the world's time, which a controller of a real cavity does not spend), ``first_step`` and
    ``first_policy_step`` (the controller's first control step, and its policy's part: they include compiling and
    capturing what the policy runs), ``correction`` (the corrections during the loop, the adhesion's
    identification included),
    ``identification`` (that identification's part of it), ``first_correction`` (the one at t0)."""
    scored_by: str = "truth"
    """What ``remaining`` and ``metrics`` score: ``"truth"`` (the twin's true simulation), ``"frames"`` (run_observed:
    the volume the accepted frames show over t0's, held between frames) or ``"controller"`` (run_observed without a
    frame at t0: the controller's own corrected simulation)."""
    seen_volumes: list = field(default_factory=list)
    """run_observed: (control step, volume [ml]) of each frame a correction accepted, and of the last step's."""
    score_note: str = ""
    """run_observed: why its score is not what the frames show (scored by the controller: no frame at t0, or one that
    shows no blood), or says nothing (scored by the frames, but only t0's was accepted); empty otherwise."""
    interrupted: bool = False


IMPLAUSIBLE_CHANGE = 0.5
"""run_observed: a frame whose volume differs from the last accepted one's by more than this share of it over
``PLAUSIBLE_STEPS`` steps (and four particles' volume, and on the way up three times what the scene's bleed adds
meanwhile) is not corrected toward (``corrections`` says why): a bad or misread frame would otherwise delete or add a
pool. Over more steps the suction may take more: a frame n steps later may keep as little as (1 − this)^(n /
PLAUSIBLE_STEPS) of the volume, after what the controller's own simulation lost meanwhile (in a small cavity the
suction takes more than half in a few steps, and true frames were refused: ``plausible_change``). The third such
frame in a row is taken: it is the accepted one that was odd."""


def plausible_change(before: float, shown: float, steps: int, own_loss: float, bleed_rate: float,
                     particle_volume: float) -> bool:
    """Whether a frame showing ``shown`` [ml] can follow an accepted one of ``before`` [ml] ``steps`` steps earlier,
    the controller's own simulation having lost ``own_loss`` [ml] of what its camera sees meanwhile (its suction's
    take less its bleed): it may lose what the simulation lost and up to ``IMPLAUSIBLE_CHANGE`` of what that leaves
    every ``PLAUSIBLE_STEPS`` steps (and four particles), and gain that share of ``before`` and up to three times
    what the scene's bleed (``bleed_rate`` [particles / step]) adds meanwhile."""
    steps = max(int(steps), 1)
    kept = (1.0 - IMPLAUSIBLE_CHANGE) ** (steps / PLAUSIBLE_STEPS)
    slack = 4.0 * particle_volume
    bleed = 3.0 * bleed_rate * steps * particle_volume
    low = kept * max(before - max(float(own_loss), 0.0), 0.0) - slack
    return low <= shown <= before + IMPLAUSIBLE_CHANGE * before + slack + bleed


AGREEMENT = 0.01
"""A correction leaves the controller's simulation as it is where its picture already agrees with the frame within
this image error (|D_sim − D_seen|₁ over the frame's, or over the larger of the two from a camera's frames): about a
frame's own 8-bit rounding (the oracle's image error, 0–1 %). Nudging toward a frame's rounding would only perturb
a simulation that is right, and a perturbed flow drifts: a render observed with its own physics and policy went
from 0.6 to 10 % image error in 60 steps when every frame was corrected toward."""

PLAUSIBLE_STEPS = 10
"""Steps over which a frame may lose ``IMPLAUSIBLE_CHANGE`` of the last accepted one's volume."""


def _true_particles(truth: Episode) -> tuple[np.ndarray, np.ndarray]:
    data = truth.loop.state.to_numpy()
    active = data["particle_status"] == 1
    return data["particle_x"][active], data["particle_v"][active]


def _emitted(episode: Episode) -> int:
    """Particles the (single) world's emitter has emitted: its slots no longer waiting."""
    status = episode.loop.state.particle_status.numpy()[: episode.model.particles_per_world]
    cap = int(episode.model.emitters[0].max_particles)
    return int(np.sum(status[:cap] != 0))


FILL_READABLE = 0.5
"""From frames: the share of a frame's pixels that must be readable (blood over tissue) for a correction to use it
(else it is skipped, with the reason), and of the pixels readable in both the fill's first frame and t0's for the
fill's balance (``fill_window``), which is taken over those."""
FILL_ROWS = 5
"""``fill_window``: fewer of the bleed's rows than this in the window and the balance is noisy (``fill_note``)."""


FILL_VISIBLE = 0.85
"""``fill_window``: a camera that shows less than this share of the volume the controller's own simulation bled over
the window (or more than its inverse) sees only part of the fill, and its balance is warned of: the blood it cannot
see is the controller's own guess (the fill's ``visible``; a camera straight down over case1 shows 1.03, one tilted
30° 0.70, and its bleed rate came out 7 % low)."""


def fill_visibility_note(fill: dict) -> str | None:
    """Why the fill's balance (``TwinResult.fill``) may be off because the camera sees only part of it, or None."""
    visible = fill.get("visible")
    if visible is None or FILL_VISIBLE <= visible <= 1.0 / FILL_VISIBLE:
        return None
    readable = fill.get("readable", 1.0)
    why = (f"{1.0 - readable:.0%} of the pixels could not be read in both frames (black, or not blood over tissue)"
           if readable < 0.9 else
           "walls or the image's edge hide part of the pool, or the pool lies outside the view")
    return (f"the camera shows {visible:.0%} of the volume the controller's own simulation bled over the fill's "
            f"{fill['steps']} steps ({why}), so the fill's bleed rate rests on the part it sees and may be off: "
            + ("frames read whole read it best" if readable < 0.9 else
               "a camera that sees the whole pool, e.g. looking straight down, reads it best"))


def fill_note(emitter: EmitterSpec, fill_window: int, warmup: int | None = None) -> str | None:
    """Why a fill window of ``fill_window`` steps of a warm-up of ``warmup`` steps is a poor one for ``emitter``'s
    bleed, or None: it holds fewer than ``FILL_ROWS`` of its rows (the balance is off by up to a row over few
    steps), or the bleed has emitted all its particles before t0 (the window sees it stopped)."""
    if not fill_window:
        return None
    period = emitter.count_across / emitter.rate  # steps between two rows
    ends = emitter.start_step + emitter.max_particles / emitter.rate  # the step its last row is out
    if warmup is not None and ends < warmup:
        return (f"--fill-window {fill_window}: the scene's bleed has emitted all its {emitter.max_particles} particles "
                f"(maxParticles) by step {math.ceil(ends)}, before t0 (the warm-up's {warmup} steps), so the window "
                f"sees {'it stopped' if ends <= warmup - fill_window else 'it stop'}: give a shorter --warmup")
    if fill_window >= FILL_ROWS * period:
        return None
    return (f"--fill-window {fill_window}: the window holds fewer than {FILL_ROWS} of the bleed's rows (one every "
            f"{period:.3g} steps at the scene's rate, {emitter.count_across} particles each), so its balance may be "
            f"off by up to {emitter.count_across / fill_window:.2g} particles a step; give "
            f"{math.ceil(FILL_ROWS * period)} or more")


def fill_window_problem(fill_window: int, warmup: int) -> str | None:
    """What is wrong with watching the fill's last ``fill_window`` steps of a warm-up of ``warmup`` steps, or None."""
    if fill_window and fill_window >= warmup:
        return (f"--fill-window {fill_window}: the fill is watched during the warm-up (--warmup {warmup}), which "
                "must be longer than the window")
    return None


def run_twin(scene, mode: str, settings: EpisodeSettings | None = None, twin: TwinSettings | None = None, *,
             policy: str = "mpc", camera=None, device=None, stop: Callable[[], bool] | None = None,
             progress: Callable | None = None, on_step: Callable[[int], None] | None = None,
             watch: Callable[[int, State, State, np.ndarray], None] | None = None, start=None) -> TwinResult:
    """One run of the twin experiment (module docstring) on ``scene`` with ``policy`` (default the MPC).

    ``scene``: a ``scenes.Scene`` or a built-in name or path (``scenes.resolve``); ``camera``: the endoscope
    (default ``scenes.scene_camera``: the stage's own, else straight down); ``stop()`` True ends the control phase
    early (the result says ``interrupted``) and the warm-ups or Algorithm 3 with ``Interrupted``; ``progress(n)``:
    Algorithm 3's look-ahead steps; ``on_step(k)`` after each control step.

    ``watch(k, truth, own, nozzle)``: called at t0 with k = −1 (after the start is chosen, the nozzle at the start)
    and after each control step k = 0 … steps − 1 (after that step's correction, if any: the states the next step
    plans from), with the truth's state, the controller's state and the nozzle [cm] (3,) during that step. The
    states are the loops' own, stepped on in place: copy what must outlast the call, and change nothing. Its time
    is left out of ``wall_time``.

    ``start`` [cm] (3,): the nozzle starts there instead of where the policy's own start search puts it (policy
    ``mpc`` only: Algorithm 2 from a given point). Runs of several modes given one start differ only in what the
    controller knows during the control loop (``experiment twin --shared-start``: the oracle's start)."""
    if mode not in TWIN_MODES:
        raise ValueError(f"twin mode {mode!r}: choose from {', '.join(TWIN_MODES)}")
    if start is not None:
        start = np.asarray(start, dtype=float).reshape(-1)
        if policy != "mpc":
            raise ValueError(f"a given start is for policy mpc (Algorithm 2 from that point), not {policy!r}")
        if start.shape != (3,) or not np.all(np.isfinite(start)):
            raise ValueError(f"start: expected a finite point (3,) [cm], got {start.tolist()!r}")
    return _run(scene, mode, settings, twin, None, policy=policy, camera=camera, device=device, stop=stop,
                progress=progress, on_step=on_step, watch=watch, start=start)


CORRECTED = ("masks", "identify", "known")
"""The runs whose controller corrects its simulation from the camera's frames."""

OBSERVED_MODES = ("open", "masks", "identify")
"""The runs ``run_observed`` makes (the oracle needs a truth to copy)."""


class FrameSkipped(Exception):
    """Raised by a ``run_observed`` frames callable for a frame it cannot give (missing, unreadable, another size):
    the correction is skipped and the message recorded as the reason, and the run goes on."""


def run_observed(scene, frames: Callable[[int], np.ndarray | None], mode: str = "masks",
                 settings: EpisodeSettings | None = None, twin: TwinSettings | None = None, *, policy: str = "mpc",
                 camera=None, device=None, stop: Callable[[], bool] | None = None, progress: Callable | None = None,
                 on_step: Callable[[int], None] | None = None,
                 watch: Callable[[int, None, State, np.ndarray], None] | None = None) -> TwinResult:
    """The controller corrected from the frames of a camera it is given, with no truth simulated (a real cavity,
    or frames recorded elsewhere): as ``run_twin``'s run ``mode`` (``masks``: corrections; ``identify``: and the
    bleed rate and the adhesion from them; ``open``: the frames only watched), with ``frames(step)`` the blood's
    thickness [cm] (rows, columns of ``camera``) in the frame of simulation step ``step`` (warm-up steps counted), NaN
    where the frame cannot be read (a correction leaves the simulation as it is there), or None where no frame came
    (that correction is skipped and recorded as such), or raises ``FrameSkipped`` with the reason a frame cannot be
    used (skipped alike, with that reason recorded). ``camera`` must be the camera the frames were taken with.

    The scores (``remaining``, ``metrics``) are then what the frames show: the volume in view of each frame a
    correction accepted over t0's, held until the next (so τ50 and τ90 are known to ``correct_every`` steps); a
    correction adds and removes particles, so the controller's own count is no score (it is the score only when
    there is no frame at t0; ``scored_by`` says which). A frame whose volume jumps from the last accepted one's
    (``IMPLAUSIBLE_CHANGE``) is not corrected toward, and no correction is made after the last step.
    ``true_rate`` and ``true_adhesion`` are NaN. ``watch(k, None, own, nozzle)`` as in ``run_twin``. The controller's bleed may emit up to twice the scene's ``maxParticles`` (identification can raise
    its rate), and as many spare slots hold what corrections add."""
    if mode not in OBSERVED_MODES:
        raise ValueError(f"observed mode {mode!r}: choose from {', '.join(OBSERVED_MODES)}")
    if not callable(frames):
        raise TypeError("run_observed: frames must be a callable frames(step) -> thickness image or None")
    return _run(scene, mode, settings, twin, frames, policy=policy, camera=camera, device=device, stop=stop, start=None,
                progress=progress, on_step=on_step, watch=watch)


def _run(scene, mode, settings, twin, frames, *, policy, camera, device, stop, progress, on_step, watch,
         start) -> TwinResult:
    """``run_twin`` (``frames`` None: the truth simulated) and ``run_observed`` (the frames given)."""
    if isinstance(scene, (str, os.PathLike)):
        scene = resolve(scene)
    settings = settings or EpisodeSettings()
    twin = twin or TwinSettings()
    camera = camera or scene_camera(scene)
    if frames is None:
        true_emitter = twin.truth_emitter(scene.emitter)
        truth = Episode(scene, None, settings, sim=twin.truth_physics(), emitters=[true_emitter], device=device)
        capacity = true_emitter.max_particles
    else:
        if twin.metered_suction:
            raise ValueError("TwinSettings.metered_suction: frames from elsewhere come with no suction meter; it is "
                             "for the twin experiment, whose truth's nozzle is metered")
        truth, true_emitter = None, None
        capacity = 2 * scene.emitter.max_particles
    # The controller's emitter may bleed as long as the truth's (identification can raise its rate); spare slots
    # hold what a correction adds, up to the whole true state.
    own_emitter = dataclasses.replace(true_emitter if mode == "known" else scene.emitter, max_particles=capacity)
    # Identifying the adhesion needs the controller's simulation built with the adhesion stage: from the prior.
    identify_adhesion = mode == "identify" and twin.adhesion_prior > 0.0
    own_sim = twin.truth_physics() if mode == "known" else twin.own_physics(identify_adhesion)
    own = Episode(scene, policy, settings, emitters=[own_emitter], device=device, sim=own_sim,
                  extra_particles=capacity)
    chosen = own.policies[0]
    if start is not None:  # Algorithm 2 from the given point, no start search (run_twin checked the policy)
        chosen.fixed_start = start
    truth_view = None if truth is None else CameraView(truth.model, camera)
    own_view = CameraView(own.model, camera)
    corrector = StateCorrector(own.model, own_view, scene, iterations=twin.nudge_iterations, step=twin.nudge_step)
    estimator = BleedRateEstimator(scene.emitter.rate, gain=twin.rate_gain, band=twin.rate_band,
                                   row=scene.emitter.count_across)
    fill_window = int(twin.fill_window) if mode == "identify" else 0
    if fill_window_problem(fill_window, settings.warmup):
        raise ValueError(f"TwinSettings.fill_window = {fill_window}: the fill is watched during the warm-up "
                         f"(EpisodeSettings.warmup = {settings.warmup}), which must be longer than the window")
    k_every = int(twin.correct_every)
    adhesion = AdhesionEstimator(own.model, own_view, k_every, prior=twin.adhesion_prior, step=twin.adhesion_step,
                                 trials=twin.adhesion_trials, gain=twin.adhesion_gain,
                                 solver=own.solver) if identify_adhesion else None
    particle_volume = own_view.particle_volume
    result = TwinResult(mode=mode, policy=chosen.name, remaining=np.ones(1), nozzle_path=np.zeros((1, 3)),
                        metrics=suction_metrics(np.ones(1), np.zeros((1, 3))), blood_at_t0=0,
                        true_rate=math.nan if truth is None else true_emitter.rate,
                        true_adhesion=math.nan if truth is None else float(twin.adhesion))
    clock = {"start_selection": 0.0, "control": 0.0, "policy": 0.0, "truth": 0.0, "correction": 0.0,
             "first_correction": 0.0, "first_step": 0.0, "first_policy_step": 0.0}
    if adhesion is not None:
        clock["identification"] = 0.0

    skip_reason: list[str | None] = [None]  # why the last frame asked for was not given (FrameSkipped)
    unreadable: list[np.ndarray | None] = [None]  # frames mode: the pixels of the last frame that could not be read

    def seen() -> np.ndarray | None:  # what the controller is given: a frame, read back as thickness
        if truth is None:
            skip_reason[0] = None
            try:
                observed = frames(own.loop.state.step_index())
            except FrameSkipped as exc:
                skip_reason[0] = str(exc)
                return None
            if observed is None:
                return None
            observed = np.asarray(observed, dtype=float)
            if observed.shape != own_view.shape:
                raise ValueError(f"frames({own.loop.state.step_index()}): an image of shape {observed.shape}, the "
                                 f"camera's is {own_view.shape}")
            unknown = np.isnan(observed)
            unreadable[0] = unknown
            if unknown.mean() > 1.0 - FILL_READABLE:  # the picture would be the controller's own, not the camera's
                skip_reason[0] = (f"the frame of step {own.loop.state.step_index()}: {unknown.mean():.1%} of its "
                                  f"pixels are not blood over tissue (at most {1.0 - FILL_READABLE:.0%} may be)")
                return None
            # Where the frame cannot be read, the controller's own picture stands (nothing is corrected there).
            return np.where(unknown, own_view.depth(own.loop.state)[0], observed) if unknown.any() else observed
        t_truth = time.perf_counter()  # the camera's frame of the truth: the world's time, not the controller's
        frame = shade(truth_view.depth(truth.loop.state)[0])
        clock["truth"] += time.perf_counter() - t_truth
        return unshade(frame)

    def volume(depth: np.ndarray) -> float:
        return own_view.volume(depth)

    metered = truth is not None and mode == "identify" and twin.metered_suction

    def lifted() -> tuple[int, int]:  # particles the truth's nozzle and the controller's have removed so far
        if not metered:
            return 0, 0
        removed = int(STATUS_REMOVED)
        return (int(truth.model.status_counts(truth.loop.state)[0, removed]),
                int(own.model.status_counts(own.loop.state)[0, removed]))

    def image_error(observed: np.ndarray) -> float:
        mine = own_view.depth(own.loop.state)[0]
        # From a camera's frames, over the larger of the two pictures: a frame that shows (nearly) no blood would
        # otherwise make it unbounded.
        scale = np.sum(observed) if truth is not None else max(np.sum(observed), np.sum(mine))
        return float(np.sum(np.abs(mine - observed)) / max(scale, 1e-9))

    seen_at: list[tuple[int, float]] = []  # frames mode: (control step, volume the frame shows [ml])
    rejected = [0]  # frames mode: implausible frames in a row since the last accepted one

    def plausible(last: tuple[int, float], step: int, shown: float) -> bool:
        last_step, before = last
        own_loss = predicted_from - volume(own_view.depth(own.loop.state)[0])  # since the last accepted correction
        return plausible_change(before, shown, step - last_step, own_loss, scene.emitter.rate, particle_volume)

    def implausible(step: int, shown: float) -> str:
        last_step, last = seen_at[-1]
        return f"implausible frame: {shown:.3g} ml after {last:.3g} ml {step - last_step} steps before"

    def correct(step: int, observed: np.ndarray | None) -> float | None:
        t = time.perf_counter()
        if observed is None:  # no frame came (or the wait for it was stopped): nothing to correct toward
            stopped = stop is not None and stop()
            why = skip_reason[0] or ("stopped while waiting for the frame" if stopped else "no readable frame")
            result.corrections.append({"step": step, "skipped": why})
            clock["correction"] += time.perf_counter() - t
            return None
        shown = volume(observed)
        if truth is None and seen_at and not plausible(seen_at[-1], step, shown) and rejected[0] < 2:
            rejected[0] += 1
            # A frame that says the blood jumped (a bad frame, a misread one): kept out of the simulation.
            result.corrections.append({"step": step, "skipped": implausible(step, shown)})
            clock["correction"] += time.perf_counter() - t
            return None
        if truth is None:
            rejected[0] = 0  # two frames in a row that disagree with the last accepted one: that one was the odd one
            seen_at.append((step, shown))
        error = image_error(observed)
        result.image_error.append(error)
        if error <= AGREEMENT:
            loss = float(own_view.mismatch(own.loop.state.particle_x, own.loop.state.particle_status, observed)[0])
            result.corrections.append({"step": step, "removed": 0, "added": 0, "dropped": 0, "loss_before": loss,
                                       "loss_after": loss, "seconds": time.perf_counter() - t,
                                       "unchanged": f"the picture agrees with the frame within {AGREEMENT:.0%}"})
        else:
            done = corrector.correct(own.loop.state, observed)[0]
            result.corrections.append({"step": step, **done.to_dict()})
        if adhesion is not None:  # the next replay starts here
            adhesion.remember(own.loop.state)
        clock["correction"] += time.perf_counter() - t
        return shown

    fill_step = settings.warmup - fill_window  # the fill's first frame, counted from the warm-up's start
    filled = {}  # the thickness each simulation shows fill_window steps before t0 [cm]

    def watch_fill(name: str, view: CameraView, framed: bool):
        def observer(record) -> None:
            if record.step + 1 == fill_step:  # the state after the step: fill_step steps simulated
                depth = np.array(view.depth(record.state)[0], dtype=float)
                filled[name] = unshade(shade(depth)) if framed else depth
                if name == "own":  # what its emitter had let out then: the window's bleed, to compare the view with
                    status = record.state.particle_status.numpy()[: own.model.particles_per_world]
                    filled["own_emitted"] = int(np.sum(status[: int(own.model.emitters[0].max_particles)] != 0))
        return observer if fill_window else None

    if truth is not None:
        truth.warm_up(stop=stop, observer=watch_fill("seen", truth_view, True))
    own.warm_up(stop=stop, observer=watch_fill("own", own_view, False))
    if fill_window and truth is None:  # the camera's frame of the fill, from the frames given
        try:
            observed = frames(fill_step)
        except FrameSkipped as exc:
            result.fill = {"steps": fill_window, "skipped": str(exc)}
        else:
            if observed is None:
                result.fill = {"steps": fill_window, "skipped": "no readable frame"}
            else:
                observed = np.asarray(observed, dtype=float)
                if observed.shape != own_view.shape:
                    raise ValueError(f"frames({fill_step}): an image of shape {observed.shape}, the camera's is "
                                     f"{own_view.shape}")
                filled["seen"] = observed  # NaN where it cannot be read: the balance leaves those pixels out
    if mode in ("oracle", "oracle-k"):
        place_particles(own.model, own.loop.state, 0, *_true_particles(truth))
    first_frame = seen() if mode in CORRECTED else None
    if fill_window and "seen" in filled:
        frames_used = [fill_step, settings.warmup]  # counted from the warm-up's start
        readable = ~np.isnan(filled["seen"])
        if first_frame is not None and unreadable[0] is not None and truth is None:
            readable &= ~unreadable[0]
        if first_frame is None:
            result.fill = {"steps": fill_window, "frames": frames_used,
                           "skipped": f"no frame at t0 ({skip_reason[0] or 'no readable frame'})"}
        elif readable.mean() < FILL_READABLE:
            first_share = float(np.mean(~np.isnan(filled["seen"])))
            t0_share = 1.0 - float(np.mean(unreadable[0])) if unreadable[0] is not None and truth is None else 1.0
            result.fill = {"steps": fill_window, "frames": frames_used,
                           "skipped": f"{readable.mean():.1%} of the pixels are readable as blood over tissue in both "
                                      f"the fill's first frame (step {fill_step}: {first_share:.0%} of its own) and "
                                      f"t0's ({t0_share:.0%}), under {FILL_READABLE:.0%}: are they this cavity's "
                                      "frames?"}
        else:  # the fill's balance, over the pixels read in both: nothing but the bleed changed either volume
            def change(before: np.ndarray, after: np.ndarray) -> float:
                return volume(np.where(readable, after, 0.0)) - volume(np.where(readable, before, 0.0))

            seen_change = change(filled["seen"], first_frame)
            own_change = change(filled["own"], own_view.depth(own.loop.state)[0])
            implied = estimator.rate + (seen_change - own_change) / particle_volume / fill_window
            rate = estimator.settle(seen_change, own_change, fill_window, particle_volume)
            result.fill = {"steps": fill_window, "frames": frames_used, "seen": seen_change / particle_volume,
                           "predicted": own_change / particle_volume, "rate": rate,
                           "readable": float(readable.mean())}
            bled = _emitted(own) - filled.get("own_emitted", _emitted(own))
            if bled > 0:  # the share of its own window's bleed the controller's picture shows
                result.fill["visible"] = own_change / (bled * particle_volume)
            if not estimator.bounds[0] <= implied <= estimator.bounds[1]:
                result.fill["bounded"] = implied  # the balance said this; the estimate is held at its bound
                result.fill["bounds"] = list(estimator.bounds)
            if truth is not None and _emitted(truth) >= int(truth.model.emitters[0].max_particles):
                result.fill["truth_bleed_ended"] = True  # its max_particles all out by t0: it stopped meanwhile
            own.model.set_emitters([with_rate(own.model.emitters[0], rate, own.loop.state.step_index(),
                                              _emitted(own))])
    seen_volume = correct(0, first_frame) if mode in CORRECTED else None
    if stop is not None and stop():  # stopped while t0's frame was awaited: the control phase does not begin
        skipped = result.corrections[-1].get("skipped") if result.corrections else None
        raise Interrupted("warmup", settings.warmup, f"the correction at t0: {skipped}" if skipped else None)
    clock["first_correction"], clock["correction"] = clock["correction"], 0.0  # t0's, before the control loop
    predicted_from = volume(own_view.depth(own.loop.state)[0])
    lifted_from = lifted()  # after the correction: a window's removals are the suction's alone
    t = time.perf_counter()
    starts = np.asarray(chosen.reset(scene, own.loop.state, progress=progress, stop=stop), dtype=float).reshape(-1, 3)
    clock["start_selection"] = time.perf_counter() - t
    x = starts[:1].copy()
    scored = own if truth is None else truth

    def truth_state():
        return None if truth is None else truth.loop.state

    below = [int(scored.loop.counts_below()[0])]
    path = [x[0].copy()]
    if watch is not None:
        watch(-1, truth_state(), own.loop.state, x[0].copy())
    watched = 0.0  # the watcher's time, not the loop's
    clock["truth"] = 0.0  # the loop's only
    t = time.perf_counter()
    for k in range(settings.steps):
        t_act = time.perf_counter()
        target, _ = chosen.act(own.loop.state, x, k)
        acted = time.perf_counter() - t_act
        clock["policy"] += acted
        x = np.array(np.broadcast_to(np.asarray(target, dtype=float), (1, 3)))
        if truth is not None:
            t_truth = time.perf_counter()
            truth.loop.advance(x)
            clock["truth"] += time.perf_counter() - t_truth
        t_own = time.perf_counter()
        own.loop.advance(x)
        if k == 0:  # the first step compiles and captures what the policy runs: kept apart for the benchmarks
            clock["first_policy_step"] = acted
            clock["first_step"] = acted + time.perf_counter() - t_own
        below.append(int(scored.loop.counts_below()[0]))
        path.append(x[0].copy())
        if mode == "oracle":
            place_particles(own.model, own.loop.state, 0, *_true_particles(truth))
        if truth is None and mode in CORRECTED and k + 1 == settings.steps:
            # From frames, the last step's frame scores the run; no correction after it (nothing would plan from it).
            last_frame = seen()
            if last_frame is not None and seen_at and plausible(seen_at[-1], k + 1, volume(last_frame)):
                seen_at.append((k + 1, volume(last_frame)))
            elif seen_at:  # listed with its reason like a skipped correction's frame (it only scores the run)
                why = (skip_reason[0] or "no readable frame") if last_frame is None else \
                    implausible(k + 1, volume(last_frame))
                result.corrections.append({"step": k + 1, "skipped": why, "scores_only": True})
        elif (k + 1) % k_every == 0:
            if mode in CORRECTED:
                observed = seen()
                if mode == "identify" and observed is not None and seen_volume is not None:
                    if adhesion is not None:  # before the emitter changes: the replay bleeds as the loop did
                        t_id = time.perf_counter()
                        adhesion.update(np.asarray(path[-k_every:]), observed)
                        adhesion.updates[-1]["step"] = k + 1
                        spent = time.perf_counter() - t_id
                        clock["identification"] += spent
                        clock["correction"] += spent
                    predicted = volume(own_view.depth(own.loop.state)[0]) - predicted_from
                    if metered:  # what the truth's suction lifted beyond the prediction's is not missing bleed
                        now = lifted()
                        predicted -= ((now[0] - lifted_from[0]) - (now[1] - lifted_from[1])) * particle_volume
                    rate = estimator.update(volume(observed) - seen_volume, predicted, k_every, particle_volume)
                    if rate != own.model.emitters[0].rate:  # re-anchored only when the estimate moved
                        step_now = own.loop.state.step_index()
                        own.model.set_emitters([with_rate(own.model.emitters[0], rate, step_now, _emitted(own))])
                # After a frame that did not come, the next identification waits for two frames in a row.
                seen_volume = correct(k + 1, observed)
                if seen_volume is not None:
                    predicted_from = volume(own_view.depth(own.loop.state)[0])
                    lifted_from = lifted()
            else:
                observed = seen()
                if observed is not None:
                    result.image_error.append(image_error(observed))
                if mode == "oracle-k":  # after the picture's drift was measured
                    place_particles(own.model, own.loop.state, 0, *_true_particles(truth))
        if watch is not None:
            t_watch = time.perf_counter()
            watch(k, truth_state(), own.loop.state, x[0].copy())
            watched += time.perf_counter() - t_watch
        if on_step is not None:
            on_step(k)
        if stop is not None and stop() and k + 1 < settings.steps:
            result.interrupted = True
            break
    clock["control"] = time.perf_counter() - t - clock["correction"] - watched
    result.remaining = remaining_fraction(below)
    if truth is None and seen_at and seen_at[0][0] == 0 and seen_at[0][1] >= 4.0 * particle_volume:
        # Scored by what the frames show, the only truth there is (the controller's own count moves with each
        # correction): f(t) holds the last accepted frame's volume over t0's between frames.
        curve = np.empty(len(below))
        for (step, shown), nxt in zip(seen_at, [s for s, _ in seen_at[1:]] + [len(below)]):
            curve[step:nxt] = shown / seen_at[0][1]
        result.remaining = curve
        result.scored_by = "frames"
        if len(seen_at) == 1 and len(below) > 1:
            result.score_note = ("only the frame at t0 was accepted (every later one was skipped: see the corrections), "
                                 "so the fraction left stays 1")
        elif seen_at[-1][0] != len(below) - 1 and not result.interrupted:
            result.score_note = (f"the last step's frame was not taken (see the corrections): the fraction left at the "
                                 f"end is held from the frame of control step {seen_at[-1][0]}")
    elif truth is None:
        result.scored_by = "controller"
        first = result.corrections[0] if result.corrections and result.corrections[0]["step"] == 0 else {}
        result.score_note = ("the frame at t0 shows no blood: the fraction left is not defined"
                             if seen_at and seen_at[0][0] == 0 else
                             f"no frame at t0 ({first['skipped']})" if "skipped" in first else "no frame at t0")
    result.seen_volumes = [(int(step), float(v)) for step, v in seen_at]
    result.nozzle_path = np.asarray(path)
    result.metrics = suction_metrics(result.remaining, result.nozzle_path)
    result.blood_at_t0 = below[0]
    result.rate_estimates = list(estimator.history) if mode == "identify" else []
    if adhesion is not None:
        result.adhesion_estimates = list(adhesion.history)
        result.adhesion_updates = [dict(u) for u in adhesion.updates]
    result.wall_time = clock
    return result


def twin_record(result: TwinResult) -> dict:
    """A JSON-ready record of one run (the journal's line, without its key)."""
    return {
        "mode": result.mode, "policy": result.policy, **result.metrics.to_dict(),
        "blood_at_t0": result.blood_at_t0, "remaining": [float(v) for v in result.remaining],
        "true_rate": result.true_rate, "rate_estimates": result.rate_estimates, "fill": result.fill,
        "true_adhesion": result.true_adhesion, "adhesion_estimates": result.adhesion_estimates,
        "adhesion_updates": result.adhesion_updates,
        "corrections": result.corrections, "image_error": result.image_error, "wall_time": result.wall_time,
        "scored_by": result.scored_by, "seen_volumes": result.seen_volumes, "interrupted": result.interrupted,
        "start": [float(v) for v in np.asarray(result.nozzle_path)[0]],
    }


__all__ = ["FILL_READABLE", "FILL_ROWS", "FILL_VISIBLE", "OBSERVED_MODES", "TWIN_MODES", "Interrupted", "TwinResult",
           "TwinSettings", "fill_note", "fill_visibility_note", "fill_window_problem", "run_observed", "run_twin",
           "twin_record"]
