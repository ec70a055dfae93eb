"""``hemosuction run --observe twin|DIR``: one episode whose controller corrects its simulation from camera frames
while it runs (issue 17; the library's ``mpc.run_twin`` and ``mpc.run_observed``).

- ``--observe twin``: the twin experiment's truth (``mpc.TwinSettings``: adhesion, XSPH viscosity, 1.5 × the bleed)
  plays the cavity; the controller sees it through the scene's camera as 8-bit frames every ``--correct-every``
  steps (and at t0), and the run is scored on the truth. The recording shows both: ``world/truth`` and
  ``world/controller`` (the controller's picture).
- ``--observe DIR``: the frames of a folder (``tools.frames.FrameFolder``: a ``hemosuction render`` folder, or a
  camera's ``frame_SSSSS.png`` read with ``--calibration``; SSSSS the simulation step from the start of the
  warm-up); no truth is simulated: the run is scored by the volume the accepted frames show (the last step's frame
  included).

``--identify`` adds the online identification (the bleed rate, and the adhesion from the prior ``--adhesion-prior``,
0: not the adhesion); ``--fill-window W`` starts the bleed rate from the frames W steps before t0 and at t0, the
cavity filling with the suction off (``mpc.TwinSettings.fill_window``; the JSON's ``observe.fill``). From a folder the run is scored by what the frames show (the volume in view over t0's). The JSON holds ``hemosuction run``'s keys for the scored simulation, plus
``observe``: the source, the mode, ``correct_every``, every correction (its step, particles removed / added, the
image loss before and after, or ``skipped``; ``step`` counts control steps from t0, the frame read is
``frame_{warm-up + step}``), the image error before each, the estimates and, for the twin, the truth's settings.
The recording starts at t0 (the warm-ups are not drawn).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from types import SimpleNamespace


CORRECT_EVERY = 10
"""``--correct-every``'s default [control steps]."""
ADHESION_PRIOR = 500.0
"""``--adhesion-prior``'s default [cm/s²] (``mpc.TwinSettings.adhesion_prior``)."""


def check(args) -> str | None:
    """What is wrong with the ``--observe`` flags (a message naming the flag), or None; before any simulation.
    A flag given is told from one left out (its default is None), so ``--correct-every 10`` without ``--observe``
    is refused like any other value; once the flags are right, the defaults are filled in."""
    if args.observe is None:
        for flag, given in (("--identify", args.identify), ("--calibration", args.calibration is not None),
                            ("--adhesion-prior", args.adhesion_prior is not None),
                            ("--fill-window", args.fill_window is not None),
                            ("--observe-timeout", args.observe_timeout != 0.0),
                            ("--correct-every", args.correct_every is not None)):
            if given:
                return f"{flag} needs --observe twin|DIR"
        return None
    if args.adhesion_prior is not None and not args.identify:
        return "--adhesion-prior needs --identify (it is where the adhesion's identification starts)"
    if args.fill_window is not None and not args.identify:
        return "--fill-window needs --identify (it is the bleed rate's first balance)"
    args.correct_every = CORRECT_EVERY if args.correct_every is None else args.correct_every
    args.adhesion_prior = ADHESION_PRIOR if args.adhesion_prior is None else args.adhesion_prior
    if 0.0 < args.adhesion_prior < 50.0:
        return f"--adhesion-prior {args.adhesion_prior:g}: 0 (not identified) or 50-3000 cm/s^2"
    if args.init_from is not None:
        return "--init-from and --observe: choose one (with --observe the first frame seeds the controller at t0)"
    if args.usd is not None:
        return "--usd is not written with --observe (the recording, --rrd, shows the truth and the controller)"
    if not (args.observe_timeout >= 0 and args.observe_timeout < float("inf")):
        return f"--observe-timeout {args.observe_timeout!r}: expected a finite number of seconds >= 0"
    if args.observe != "twin":
        folder = Path(args.observe)
        if folder.exists() and not folder.is_dir():
            return f"--observe {args.observe}: is a file, not a folder of frames (or 'twin' for the twin experiment's truth)"
        if not folder.is_dir():
            return f"--observe {args.observe}: no such folder of frames (or 'twin' for the twin experiment's truth)"
        if args.observe_timeout == 0 and args.calibration is None and not (folder / "render.json").is_file():
            from .frames import render_hint

            return (f"--observe {args.observe}: holds no render.json, so its frames need --calibration CAL.json "
                    "(from 'hemosuction bloodvolume calibrate')" + render_hint(folder))
    elif args.calibration is not None or args.observe_timeout != 0.0:
        return "--calibration and --observe-timeout are for --observe DIR, not twin"
    return None


def execute(args, settings: dict, scene, device, json_path: Path, connect: str | None, clock: float,
            stop=None) -> int:
    """Run the observed episode (module docstring) and write its outputs; returns the exit status."""
    import numpy as np
    from tqdm import tqdm

    from hemosuction.mpc import EpisodeSettings, Interrupted, StepRecord, TwinSettings, run_observed, run_twin
    from hemosuction.mpc.twin import fill_note, fill_visibility_note, fill_window_problem
    from hemosuction.pbf import SuctionParams
    from hemosuction.scenes import scene_camera

    from . import presets
    from .frames import FrameFolder
    from .interrupts import EXIT_INTERRUPTED
    from .outputs import write_json
    from .run_cli import _fail, _versions, metrics_line
    from .viewer import EpisodeRecorder, NullViewer, RerunViewer, default_blueprint, make_frame

    fill = args.fill_window or 0
    if problem := fill_window_problem(fill, settings["warmup"]):
        return _fail(problem)
    twin = TwinSettings(correct_every=args.correct_every, adhesion_prior=args.adhesion_prior, fill_window=fill)
    mode = "identify" if args.identify else "masks"
    camera = scene_camera(scene)
    folder = None
    warnings = list(scene.warnings)  # the stage's own (an attribute not read, a camera that sees the pool as dots)
    if note := fill_note(scene.emitter, fill, settings["warmup"]):
        warnings.append(note)
    if args.correct_every >= settings["steps"]:
        warnings.append(f"--correct-every {args.correct_every} >= --steps {settings['steps']}: only the frame at t0 "
                        "corrects the controller's simulation" + (", and the bleed rate is never updated (it needs two "
                                                                  "frames K steps apart before the end)"
                                                                  if args.identify else ""))
    waiting = {"bar": None}

    def on_wait(path) -> None:
        text = f"  waiting up to {args.observe_timeout:g} s for {path} …"
        if waiting["bar"] is not None:
            waiting["bar"].write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr, flush=True)

    if args.observe != "twin":
        calibration = None
        try:
            if args.calibration is not None:
                from .bloodvolume import Calibration

                calibration = Calibration.load(args.calibration)
            folder = FrameFolder(args.observe, camera=camera, calibration=calibration, timeout=args.observe_timeout,
                                 stop=stop, on_wait=on_wait)
            warm, k = settings["warmup"], args.correct_every
            asked = [warm + j for j in range(0, settings["steps"], k)]  # the frames the corrections read
            folder.check_steps(asked, waits=folder.timeout > 0)
            # The frame at t0 seeds the controller and scores the run: one of the wrong size or unreadable would
            # leave the whole run unobserved, so it is refused now, not after the warm-up.
            folder.check_frame(warm)
            if fill:  # the fill's first frame: a finished render or a folder not waited on has it now or never
                folder.check_frame(warm - fill)
                if not folder.path(warm - fill).is_file() and (folder.render is not None or folder.timeout <= 0):
                    near = [s for s in folder.steps() if s < warm]
                    raise ValueError(f"--fill-window {fill}: no frame of step {warm - fill} (warm-up {warm} - {fill}), "
                                     f"{folder.path(warm - fill).name}, to watch the fill from"
                                     + (f"; the frames before t0 are of steps {_steps_text(near)}" if near else
                                        "; there is none before t0"))
            errors, found = folder.differences(scene, settings, args.policy)
            if errors:
                raise ValueError(errors[0])
        except ValueError as exc:
            flag = "--calibration" if args.calibration is not None and "calibration" in str(exc) else "--observe"
            return _fail(f"{flag} {args.calibration if flag == '--calibration' else args.observe}: {exc}")
        own = getattr(scene, "camera", None)
        if folder.source == "render" and own is not None and not (
                np.allclose(own.pose, folder.camera.pose, atol=1e-6)
                and np.allclose([own.fx, own.fy], [folder.camera.fx, folder.camera.fy], rtol=1e-6)):
            warnings.append(f"{args.observe}: its frames are read with the render's camera (render.json), not the "
                            f"stage's own {scene.camera.width} x {scene.camera.height} camera, which looks otherwise: "
                            "the frames show the render's view")
        camera = folder.camera
        warnings += found
        if folder.size_note:
            warnings.append(folder.size_note)
        if folder.timeout_note:
            warnings.append(folder.timeout_note)
        render = folder.render or {}
        if render.get("interrupted"):  # its frames end early: said, not left to the skipped corrections to tell
            from .frames import INTERRUPTED_IN

            phase = INTERRUPTED_IN.get(render.get("interrupted_in"), "?")
            present = folder.steps()
            warnings.append(f"{args.observe}: the render was interrupted (in {phase}, after {render.get('steps_done')} "
                            f"steps; render.json), so its frames end at step {present[-1] if present else '–'}")
        others = folder.other_images() if not folder.steps() else []
        if others:  # a live grabber may still write the PNGs, but these will not be read meanwhile
            warnings.append(f"{args.observe} holds no frame_SSSSS.png yet but {len(others)} other image(s) "
                            f"({others[0]}, …): frames are read as PNG only")
        strays = folder.strays()
        if strays:
            warnings.append(f"{args.observe}: {len(strays)} file(s) named like a frame are not read ({strays[0]}"
                            + (", …" if len(strays) > 1 else "") + "): a frame is frame_SSSSS.png, SSSSS the step in "
                            "five digits")
        read = asked + [warm + settings["steps"]]  # and the last step's frame, which scores the end
        lacking = sorted(set(read) - set(folder.steps()))
        every = (folder.render or {}).get("settings", {}).get("every")
        if lacking and folder.timeout == 0:
            warnings.append(f"{args.observe} has no frame at {len(lacking)} of the {len(read)} steps the run reads "
                            f"(t0, every --correct-every {k} steps and the last: {folder.path(lacking[0]).name}"
                            + (", …" if len(lacking) > 1 else "") + "): those corrections will be skipped"
                            + (" and the end scored by the last frame before it" if lacking[-1] == read[-1] else "")
                            + (f" (the render wrote a frame every {every} steps)" if every and k % int(every) else ""))
        if folder.source == "render" and args.identify and args.adhesion_prior > 0:
            warnings.append(f"{args.observe} holds frames of 'hemosuction render', simulated with the default physics "
                            f"(no adhesion to the tissue); --identify starts the adhesion at {args.adhesion_prior:g} "
                            "cm/s^2 and identifies it from there (--adhesion-prior 0: the bleed rate only)")
    source = "twin" if folder is None else str(Path(args.observe).resolve())
    labels = ["truth", "controller"] if folder is None else ["controller"]
    drawing = bool(args.rrd or connect or args.serve)
    viewer = (RerunViewer(rrd=args.rrd, connect=connect, serve=args.serve,
                          blueprint=default_blueprint(labels, show_mpc=False),
                          name=f"{scene.name} {args.policy} observed")
              if drawing else NullViewer())
    recorders = {v: EpisodeRecorder(viewer, scene, variant=v) for v in labels}
    floor = float(scene.tool_min[1])
    print(f"hemosuction run: scene {scene.name} (solid {scene.solid_hash}), policy {args.policy}, device "
          f"{device.alias}, preset {args.preset}; the controller corrected from "
          f"{'the twin truth' if folder is None else source}'s frames every {args.correct_every} steps"
          + (" with identification" if args.identify else "") + f" ({camera.width} x {camera.height} pixels"
          + ("" if folder is None else f", read with {'the render' if folder.source == 'render' else 'the calibration'}"
             "'s colour model") + f"); {settings['warmup']} warm-up + {settings['steps']} control steps", flush=True)
    note = presets.describe_differences(settings, mpc=args.policy in ("mpc", "mpc-global"))
    if note:
        print(f"  {note}")
    for warning in warnings:
        print(f"  warning: {warning}")
    early = len(warnings)  # printed now; the run's own come after it
    print(f"  warm-up: {settings['warmup']} steps with the suction off ("
          + ("the truth's and the controller's simulations; " if folder is None else "")
          + "a first run also compiles Warp's kernels) …", flush=True)
    bars = {"start": None, "control": None}
    searches = args.policy in ("mpc", "mpc-global") and settings["start_samples"] > 0
    if searches:
        print(f"  then the start: {settings['start_samples']} candidates × {settings['lookahead']} look-ahead steps"
              + (" (Algorithm 3)" if args.policy == "mpc" else " (Algorithm 3, or the flow sweep)") + " …", flush=True)

    def on_progress(n: int = 1) -> None:  # the start search's bar, opened at its first step (not during the warm-up)
        if bars["start"] is None:
            bars["start"] = tqdm(total=settings["lookahead"], desc="start", unit="step", file=sys.stderr,
                                 mininterval=0.5, leave=False, disable=None)
        bars["start"].update(n)

    warm = settings["warmup"]

    gate = SuctionParams().gate_half_extent

    def watch(k, truth, own, nozzle) -> None:
        if bars["control"] is None:  # the start is chosen: the control phase begins
            if bars["start"] is not None:
                bars["start"].close()
            bars["control"] = waiting["bar"] = tqdm(total=settings["steps"], desc="control", unit="step",
                                                    file=sys.stderr, mininterval=0.5, leave=False, disable=None)
        bars["control"].update(0 if k < 0 else 1)
        if not drawing:
            return
        for label, state in (("truth", truth), ("controller", own)):
            if label in recorders and state is not None:
                record = StepRecord(step=warm + k + 1, phase="control", state=state, nozzle=nozzle)
                recorders[label].log(make_frame(record, _OneWorld(state.particle_x.shape[0], gate), floor))

    interruption = None
    result = None
    try:
        EpisodeRecorder.log_scene(viewer, scene)
        for r in recorders.values():
            r.begin(show_mpc=False)
        settings_obj = EpisodeSettings.from_dict(settings)
        try:
            progress = on_progress if searches else None
            if folder is None:
                result = run_twin(scene, mode, settings_obj, twin, policy=args.policy, camera=camera, device=device,
                                  stop=stop, watch=watch, progress=progress)
            else:
                unreadable = []  # each frame's share of pixels that are not blood over tissue (NaN)

                def thickness(step, read=folder.thickness):
                    seen = read(step)
                    if seen is not None:
                        unreadable.append(float(np.isnan(seen).mean()))
                    return seen

                result = run_observed(scene, thickness, mode, settings_obj, twin, policy=args.policy,
                                      camera=camera, device=device, stop=stop, watch=watch, progress=progress)
        except Interrupted as exc:
            interruption = {"phase": exc.phase, "steps_done": exc.steps, "signal": getattr(stop, "signal", None),
                            **({"detail": exc.detail} if exc.detail else {})}
        except ValueError as exc:  # a frame of the wrong size, an unreadable frame
            viewer.abort()
            return _fail(f"--observe {args.observe}: {exc}")
        finally:
            for b in bars.values():
                if b is not None:
                    b.close()
        if result is not None and result.interrupted:
            interruption = {"phase": "control", "steps_done": len(result.remaining) - 1,
                            "signal": getattr(stop, "signal", None)}
            last = result.corrections[-1] if result.corrections else {}
            if "stopped while waiting" in str(last.get("skipped", "")):  # as at t0: what it was doing
                interruption["detail"] = f"the correction at step {last['step']}: {last['skipped']}"
        summary = _summary(args, settings, scene, device, twin, mode, source, camera, result, interruption,
                           _versions(), clock, json_path)
        unscored = result is not None and result.blood_at_t0 == 0 and result.scored_by != "frames"
        if unscored:  # f(t) is relative to the blood at t0: its zeros would read as a perfect score
            summary.update(dict.fromkeys(("residual", "tau50", "tau90", "tau60")))
        share = float(np.median(unreadable)) if folder is not None and unreadable else 0.0
        if share > UNREADABLE_SHARE:
            warnings.append(f"{_percent(share)} of the frames' pixels (the median of {len(unreadable)} frames) are not "
                            "blood over this cavity's tissue by the colour model, and only the others correct the "
                            "simulation: are the frames of this scene, from its camera, and is the colour model (the "
                            "render's, or the calibration) theirs?")
        errors = summary["observe"]["image_error"]
        if errors and not unscored and float(np.mean(errors)) > FRAMES_UNLIKE:
            warnings.append(f"the frames disagree with the controller's picture by {_percent(np.mean(errors))} of "
                            "the blood they show on average, before each correction (at most "
                            f"{_percent(FRAMES_UNLIKE)} is taken as a picture of this cavity): are they of this scene, "
                            "from its camera, and is the calibration of this camera's empty cavity?")
        if unscored:
            summary["scored"] = None  # nothing scored it; scored_note keeps why the frames could not
        elif summary["scored"] == "controller":  # from frames, but none at t0 to score against
            warnings.append(f"scored by the controller's own corrected simulation, not by the frames: "
                            f"{result.score_note}")
        elif summary["scored"] == "frames" and result.score_note:
            warnings.append(f"the score: {result.score_note}")
        if result is not None and "skipped" in result.fill:  # the bleed rate then starts from the scene's
            warnings.append(f"--fill-window {twin.fill_window}: the fill was not watched ({result.fill['skipped']}); "
                            "the bleed rate started from the scene's own")
        if result is not None and "bounded" in result.fill:
            low, high = result.fill["bounds"]
            warnings.append(f"--fill-window {twin.fill_window}: the fill's balance gives a bleed of "
                            f"{result.fill['bounded']:.2f} particles a step, outside the estimate's bounds "
                            f"({low:.2f}–{high:.2f}, a quarter to 4 times the scene's {scene.emitter.rate:g}); held at "
                            f"{result.fill['rate']:.2f}: had the bleed stopped, or are the frames of another cavity?")
        if result is not None and (note := fill_visibility_note(result.fill)):
            warnings.append(f"--fill-window {twin.fill_window}: {note}")
        if result is not None and result.fill.get("truth_bleed_ended"):
            warnings.append(f"--fill-window {twin.fill_window}: the truth's bleed had emitted all its particles by "
                            f"t0, so it stopped before or during the fill's window: the fill saw less than its rate "
                            f"(true {result.true_rate:g} while it ran); give a shorter --warmup")
        summary["warnings"] = warnings
        summary["observe"]["thickness_from"] = "twin frames" if folder is None else folder.source
        viewer.close()
        write_json(json_path, summary)
    except KeyboardInterrupt:
        viewer.abort()
        print("hemosuction run: aborted; no output was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BaseException:
        viewer.abort()
        raise
    files = ", ".join(str(p) for p in (args.rrd, json_path) if p)
    if interruption is not None:
        done = interruption["steps_done"]
        detail = f" ({interruption['detail']})" if interruption.get("detail") else ""
        print(f"hemosuction run: interrupted ({interruption['signal'] or 'stop'}) in {interruption['phase']} after "
              f"{done} step{'' if done == 1 else 's'}{detail}; wrote {files}", file=sys.stderr)
        if summary["residual"] is not None:
            print(f"  so far: {metrics_line(summary)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if unscored:
        why = ("the controller's simulation, corrected toward the frame at t0, holds no blood below y_goal at t0"
               + (f" ({result.score_note})" if result.score_note else ""))
        print(f"{scene.name} / {args.policy} observed: not scored: {why}; the residual and tau's are relative to "
              "the blood at t0 (the JSON's are null)")
    else:
        scored = {"truth": "the truth", "frames": "the volume the frames show",
                  "controller": f"the controller's corrected simulation: {result.score_note}"}[summary["scored"]]
        print(f"{scene.name} / {args.policy} observed ({scored}): {metrics_line(summary)}")
    for w in warnings[early:]:
        print(f"  warning: {w}")
    from hemosuction.mpc.twin import AGREEMENT

    obs = summary["observe"]
    done = [c for c in obs["corrections"] if "skipped" not in c]
    skipped = len(obs["corrections"]) - len(done)
    unchanged = sum("unchanged" in c for c in done)
    reverted = sum(bool(c.get("reverted")) for c in done)
    print(f"  {len(done)} correction{'s' if len(done) != 1 else ''} from frames"
          + (f" ({'all' if unchanged == len(done) else unchanged} of them changed nothing: the simulation agreed "
             f"with the frame within {_percent(AGREEMENT)})" if unchanged else "")
          + (f", {reverted} undone (it would have left the picture further from the frame: reverted)"
             if reverted else "")
          + (f", {skipped} skipped (each with its reason in the JSON)" if skipped else "")
          + (f"; image error before a correction {_percent(np.mean(obs['image_error']))} on average"
             if obs["image_error"] else ""))
    fill = obs["fill"]
    if "rate" in fill:
        steps = f"{fill['steps']} step{'s' if fill['steps'] != 1 else ''}"
        part = "" if fill["readable"] >= 0.9 else f" (over the {fill['readable']:.0%} of the pixels readable in both)"
        print(f"  the fill's last {steps} before t0 (the suction off): {fill['seen']:.1f} particles' volume added in "
              f"the frames, {fill['predicted']:.1f} in the controller's simulation at the scene's rate{part}: bleed "
              f"rate {fill['rate']:.2f} particles/step from t0")
    for key, label, unit, digits in (("rate", "bleed rate", "particles/step", 3), ("adhesion", "adhesion", "cm/s²", 4)):
        estimates = obs[f"{key}_estimates"]
        if len(estimates) > 1:  # the first is the prior
            truth = (f"{'the scene' + chr(39) + 's' if key == 'rate' else 'the prior'} {estimates[0]:.{digits}g}"
                     if folder is not None else f"true {obs[f'true_{key}']:.{digits}g}")
            last = estimates[1:][-5:]
            spread = (f"after its one update" if len(last) == 1 else
                      f"the last {len(last)} updates {min(last):.{digits}g}–{max(last):.{digits}g}")
            print(f"  {label} estimate {estimates[-1]:.{digits}g} {unit}, the latest ({spread}; {truth})")
        elif estimates:
            print(f"  {label}: not updated (no two frames in a row); still the prior {estimates[0]:.{digits}g} {unit}")
    print(f"  wrote {files}   ({summary['wall_time']['total']:.1f} s)")
    return 1 if unscored else 0


UNREADABLE_SHARE = 0.5
"""More of a frame's pixels than this not readable as blood over tissue (the median over the frames), and the run
warns that the frames may not be of this cavity, camera or colour model (a render's own: the nozzle's few pixels)."""
FRAMES_UNLIKE = 1.0
"""A mean image error before the corrections above this (more than the blood the frames show) and the run warns that
the frames may not be of this cavity, camera or calibration (the twin's runs: 17–80 %)."""


def _steps_text(steps: list[int]) -> str:
    """Steps as a short list: all of up to six, else the first three, "…" and the last two."""
    shown = [str(s) for s in steps] if len(steps) <= 6 else [*map(str, steps[:3]), "…", *map(str, steps[-2:])]
    return ", ".join(shown)


def _percent(fraction: float) -> str:
    """A share as a percentage, with a decimal under 10 % (0.6 % is not "1 %", the threshold of AGREEMENT)."""
    return f"{fraction:.1%}" if abs(fraction) < 0.1 else f"{fraction:.0%}"


class _OneWorld:
    """What ``viewer.make_frame`` reads of a model, for a one-world state: its slots and the suction's gate [cm]."""

    def __init__(self, particles: int, gate_half_extent: float):
        self.particles_per_world = particles
        self.suction = SimpleNamespace(gate_half_extent=gate_half_extent)


def _summary(args, settings, scene, device, twin, mode, source, camera, result, interruption, versions,
             clock, json_path) -> dict:
    from hemosuction.pbf import SimParams

    from .run_cli import summary_header

    metrics = dict.fromkeys(("residual", "tau50", "tau90", "tau60", "path_length", "path_length_xz"))
    if result is not None:
        metrics.update({k: v for k, v in result.metrics.to_dict().items() if k in metrics})
    return {
        **summary_header(args, settings, scene),
        "params": {"sim": SimParams().to_dict()},
        "flags": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "func"},
        "seed": settings["seed"],
        "device": {"alias": device.alias, "name": device.name},
        "versions": versions,
        **metrics,
        "scored": ("truth" if source == "twin" else None) if result is None else result.scored_by,
        "scored_note": None if result is None else (result.score_note or None),
        "remaining": [] if result is None else [float(v) for v in result.remaining],
        "nozzle_path": None if result is None else result.nozzle_path.tolist(),
        "blood_at_t0": None if result is None else result.blood_at_t0,
        "observe": {
            "source": source, "mode": mode, "correct_every": twin.correct_every,
            "camera": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "width": camera.width,
                       "height": camera.height, "pose": camera.pose.tolist()},
            "truth": dataclasses.asdict(twin) if source == "twin" else None,
            "corrections": [] if result is None else (
                result.corrections if source == "twin"  # from a folder: each correction names its frame's file
                else [{**c, "frame": f"frame_{settings['warmup'] + int(c['step']):05d}.png"} for c in result.corrections]),
            "image_error": [] if result is None else result.image_error,
            "rate_estimates": [] if result is None else result.rate_estimates,
            "fill": result.fill if result is not None else (
                {"steps": twin.fill_window, "skipped": "the run was interrupted before t0"} if twin.fill_window else {}),
            "true_rate": None if result is None or source != "twin" else result.true_rate,
            "adhesion_estimates": [] if result is None else result.adhesion_estimates,
            "true_adhesion": None if result is None or source != "twin" else result.true_adhesion,
            "seen_volumes": [] if result is None else result.seen_volumes,
        },
        "interrupted": interruption is not None,
        "interruption": interruption,
        "warnings": [],
        "wall_time": {**({} if result is None else result.wall_time), "total": time.perf_counter() - clock},
        "outputs": {"json": str(json_path), "rrd": str(args.rrd) if args.rrd else None},
    }


__all__ = ["check", "execute"]
