"""``hemosuction render``: what the scene's camera sees of a run, as RGB frames and blood masks (``tools.render``).

    hemosuction render --scene case1 --out out/frames [--policy mpc] [--every 10] [--width 320] [run flags]

Writes into ``--out`` (a new or empty folder): ``frames/frame_SSSSS.png`` (RGB), ``masks/mask_SSSSS.png`` (255 where
the view shows blood), ``depth/depth_SSSSS.npy`` (the blood's thickness along each ray [cm], float32), with SSSSS
the simulation step; ``empty.png`` (the empty cavity, the background a volume estimate divides by);
``pixel_area.npy`` (per pixel the area [cm²] that turns its thickness into volume, ``pbf.CameraView.pixel_area``;
0 where the ray meets no tissue) and ``render.json``: the camera (OpenCV axes: x right, y down, z forward; ``pose``
maps camera to scene coordinates [cm], Y up), the colour model, ``pixel_area_cm2`` (its mean over the tissue: the
``--pixel-area`` of ``hemosuction bloodvolume calibrate`` for a view straight down), the settings, device and
versions and, per frame, its step, time [s], phase, the nozzle [cm], the particles in the cavity and those the
camera sees (the tissue may hide some), and the volume the view holds [ml].
Every file goes to a temporary name first; ``render.json`` is written last, so a folder without it is incomplete.
Ctrl-C ends the run at the next step, keeps the frames written and writes ``render.json`` with
``"interrupted": true`` (exit 130; 143 for SIGTERM).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import presets
from .cli_types import MAX_STEPS, integer, path

RENDER_FORMAT = "hemosuction-render"
RENDER_VERSION = 1
DEFAULT_WIDTH = 320
"""Default frame width [pixels] where the stage states no resolution for its camera; --width 0 keeps the camera's
own."""
MIN_WIDTH, MAX_WIDTH = 16, 2048
SEEN_SHARE = 0.1
"""A render whose camera sees less than this share of the cavity's blood in every frame is warned about."""
"""Frame widths ``--width`` takes [pixels]: below 16 a pixel is coarser than a particle's footprint and the splat no
longer keeps the volume; above 2048 a frame costs seconds and gigabytes on a CPU."""


def register(subparsers) -> None:
    """Add the ``render`` subcommand."""
    from hemosuction.mpc import POLICY_NAMES

    from .experiment_cli import _add_run_flags

    parser = subparsers.add_parser(
        "render",
        help="render what the scene's camera sees of a run: RGB frames and blood masks",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run one episode (as 'hemosuction run': the warm-up, then the policy's first variant) and render what the\n"
            "scene's camera sees every --every steps: the stage's own camera (a UsdGeom.Camera with\n"
            "hemosuction:role = \"camera\") or the default one, straight down over the domain. The tissue is lit from\n"
            "the camera; the blood (the particles splatted to a thickness along each ray) attenuates it by\n"
            "Beer-Lambert, the model 'hemosuction bloodvolume' inverts. A mask marks where the thickness exceeds\n"
            "0.2 cm."
        ),
        epilog=(
            "writes: frames/frame_SSSSS.png, masks/mask_SSSSS.png, depth/depth_SSSSS.npy (SSSSS: the step),\n"
            "empty.png, pixel_area.npy and render.json (written last: camera, colour model, settings, per frame the\n"
            "volume the view holds [ml]); frames at step 0, at t0 (--warmup) and every --every steps before and\n"
            "after it (a run correcting every multiple of --every finds its frames), and at the last step. Frames\n"
            "for 'hemosuction bloodvolume curve': --control-only (from t0, when the suction starts)\n\n"
            "example (about a minute on a 2-core CPU):\n"
            "  hemosuction render --scene case1 --policy fixed-middle --out out/frames"
        ),
    )
    parser.add_argument("--scene", default="case1", metavar="NAME|PATH",
                        help="a built-in scene or a USD file (default case1)")
    parser.add_argument("--out", type=path, required=True, metavar="DIR", help="output folder (new or empty)")
    parser.add_argument("--policy", default="mpc", metavar="NAME|module:Class",
                        help=f"the controller (default mpc): {', '.join(POLICY_NAMES)}, or a policy of your own, "
                             "module:Class, as 'hemosuction run --policy' takes it")
    parser.add_argument("--every", type=integer(1, MAX_STEPS), default=10, metavar="STEPS",
                        help="steps between two frames (default 10)")
    parser.add_argument("--width", type=integer(0, MAX_WIDTH), default=None, metavar="PIXELS",
                        help=f"frame width, {MIN_WIDTH}-{MAX_WIDTH} (square pixels, the height in the field of "
                             "view's proportion); 0: the camera's own resolution (default: the resolution the stage "
                             f"states for its camera, hemosuction:camera:resolution, else {DEFAULT_WIDTH})")
    parser.add_argument("--control-only", action="store_true",
                        help="frames from t0 on only (the control phase), not the warm-up's")
    _add_run_flags(parser, scored=False)
    for action in parser._actions:
        if action.dest == "seed":
            action.help = "seed of the start-candidate sampling (default 0)"
    parser.set_defaults(func=_render)


def _fail(message: str) -> int:
    print(f"hemosuction render: {message}", file=sys.stderr)
    return 2


def _check_folder(outputs, path: Path) -> Path:
    from .outputs import OutputError

    from .experiment_cli import outside_others

    folder = outputs.folder("--out", path)
    if (folder / "render.json").is_file():  # said of the folder given, not of a file in it the user never named
        raise OutputError(f"--out {path}: holds a render already (its render.json); a render goes to a new or empty "
                          "folder: name another, or remove this one to render it again")
    outside_others("--out", path)  # (the folder itself a render's: said above)
    if any(folder.iterdir()):
        from .frames import unfinished_render

        if unfinished_render(folder):  # a render killed before its render.json (even before its first frame)
            raise OutputError(f"--out {path}: holds a render that did not finish (its frames/ and masks/, but no "
                              "render.json, which a render writes last: was it killed?); remove it to render it "
                              "again, or name a new or empty folder")
        raise OutputError(f"--out {path}: is not empty; name a new or empty folder (frames of two runs would mix)")
    for sub in ("frames", "masks", "depth"):
        outputs.folder("--out", folder / sub)
    return folder


def _render(args: argparse.Namespace) -> int:
    clock = time.perf_counter()
    settings = presets.resolve(args.preset, vars(args))
    settings["seed"] = args.seed
    from hemosuction.scenes import SceneError, resolve, scene_camera

    from .outputs import OutputError, OutputPaths

    from hemosuction.mpc.episode import check_policy

    try:
        check_policy(args.policy, "--policy")  # a plug-in imported and checked before any output or simulation
    except ValueError as exc:
        return _fail(str(exc))
    if args.width is not None and 0 < args.width < MIN_WIDTH:
        return _fail(f"--width {args.width}: at least {MIN_WIDTH} pixels (a coarser pixel than a particle's footprint "
                     "loses the volume), or 0 for the camera's own resolution")
    try:
        scene = resolve(args.scene)
        camera = scene_camera(scene)
        width = args.width
        if width is None:
            width = 0 if getattr(scene, "camera_resolution", None) is not None else DEFAULT_WIDTH
        if width:
            camera = camera.resized(width)
    except (SceneError, ValueError) as exc:
        return _fail(str(exc))
    with OutputPaths() as outputs:
        try:
            folder = _check_folder(outputs, args.out)
        except OutputError as exc:
            return _fail(str(exc))
        import warp as wp

        from .interrupts import GracefulStop
        from .warp_setup import init_warp

        try:
            device = init_warp(args.device)
        except SystemExit as exc:
            if not isinstance(exc.code, str):
                raise
            print(f"hemosuction render: " + exc.code.removeprefix("hemosuction: "), file=sys.stderr)
            return 2
        from .experiment import applicable_policies

        _, why = applicable_policies(scene, [args.policy])
        if why:  # a baseline that needs a landmark the scene lacks: before any simulation (the folder goes again)
            return _fail(why[args.policy])
        from hemosuction.mpc import PolicyError

        try:
            with wp.ScopedDevice(device), GracefulStop("hemosuction render") as stop:
                status = _execute(args, settings, scene, camera, folder, device, stop, clock)
        except PolicyError as exc:  # a plug-in that broke its contract or raised: its frames are no render
            frames, _, message = exc.report().rpartition("\n")
            if frames:
                print(frames, file=sys.stderr)
            import shutil

            shutil.rmtree(folder / "frames", ignore_errors=True)
            for sub in ("masks", "depth"):
                shutil.rmtree(folder / sub, ignore_errors=True)
            for name in ("empty.png", "pixel_area.npy"):
                (folder / name).unlink(missing_ok=True)
            return _fail(f"{message}; no render was written")
        outputs.created = []  # keep the folders: they hold what was written
        return status


def _execute(args, settings: dict, scene, camera, folder: Path, device, stop, clock: float) -> int:
    import numpy as np
    from tqdm import tqdm

    from hemosuction.mpc import Episode, EpisodeSettings
    from hemosuction.pbf.camera import BLOOD_ATTENUATION_RGB, MASK_DEPTH, TISSUE_RGB

    from .interrupts import EXIT_INTERRUPTED
    from .outputs import atomic_path, write_image, write_json
    from .render import AMBIENT, FrameRenderer, frame_steps, render_run
    from .run_cli import _versions

    episode = Episode(scene, args.policy, EpisodeSettings.from_dict(settings), device=device)
    renderer = FrameRenderer(episode.model, camera, tool_height=scene.suction.height)
    rows, cols = renderer.shape
    total = settings["warmup"] + settings["steps"]
    first = settings["warmup"] if args.control_only else 0
    count = len(frame_steps(settings["warmup"], total, args.every, first))
    print(f"render {scene.name} with {args.policy}: {cols} x {rows} pixels every {args.every} steps "
          f"({count} frame{'s' if count != 1 else ''}), {'the stage' if scene.camera is not None else 'the default'} "
          "camera", flush=True)
    note = presets.describe_differences(settings, mpc=args.policy in ("mpc", "mpc-global"))
    if note:
        print(f"  {note}")
    for warning in scene.warnings:  # the stage's own (an attribute not read, a camera that sees the pool as dots)
        print(f"  warning: {warning}")
    if args.every > total:
        print(f"  note: --every {args.every} is longer than the episode ({total} steps): only the first and last "
              "steps are rendered")
    write_image(folder / "empty.png", renderer.frame(np.zeros(renderer.shape)))
    with atomic_path(folder / "pixel_area.npy") as tmp:
        with open(tmp, "wb") as f:
            np.save(f, renderer.pixel_area.astype(np.float32))
    frames = []
    bar = tqdm(total=count, unit="frame", disable=None, leave=False)
    dt = episode.model.params.dt

    def write(r: dict) -> None:
        name = f"{r['step']:05d}"
        write_image(folder / "frames" / f"frame_{name}.png", r["frame"])
        write_image(folder / "masks" / f"mask_{name}.png", (r["mask"] * 255).astype(np.uint8))
        with atomic_path(folder / "depth" / f"depth_{name}.npy") as tmp:
            with open(tmp, "wb") as f:
                np.save(f, r["depth"].astype(np.float32))
        frames.append({"step": r["step"], "time_s": r["step"] * dt, "phase": r["phase"],
                       "frame": f"frames/frame_{name}.png", "mask": f"masks/mask_{name}.png",
                       "depth": f"depth/depth_{name}.npy", "volume_ml": r["volume_ml"], "particles": r["particles"],
                       "particles_seen": r["particles_seen"], "nozzle": r["nozzle"]})
        bar.update(1)

    try:
        run = render_run(episode, renderer, write, every=args.every, stop=stop, first=first)
    finally:
        bar.close()
    spacing = episode.model.params.rest_spacing
    hit = renderer.hit
    write_json(folder / "render.json", {
        "format": RENDER_FORMAT, "version": RENDER_VERSION, "scene": scene.name, "scene_source": scene.source,
        "solid_hash": scene.solid_hash, "policy": run["policy"], "variants": run["variants"],
        "preset": args.preset, "settings": {**settings, "every": args.every, "control_only": args.control_only},
        "not_paper_settings": {k: {"value": v, "paper": p} for k, (v, p) in presets.differences(
            settings, mpc=args.policy in ("mpc", "mpc-global")).items()},
        "device": {"alias": device.alias, "name": device.name}, "versions": _versions(), "dt": dt,
        "camera": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "width": camera.width,
                   "height": camera.height, "pose": camera.pose.tolist(),
                   "axes": "OpenCV: x right, y down, z forward; pose maps camera to scene [cm, Y up]",
                   "source": "stage" if scene.camera is not None else "default"},
        "pixel_area": "pixel_area.npy",
        "pixel_area_cm2": float(np.mean(renderer.pixel_area[hit])) if hit.any() else None,
        "colour_model": {"tissue_rgb": TISSUE_RGB.tolist(), "attenuation_rgb_per_cm": BLOOD_ATTENUATION_RGB.tolist(),
                         "ambient": AMBIENT, "light": "at the camera", "mask_depth_cm": MASK_DEPTH,
                         "particle_volume_cm3": spacing**3, "splat_radius_cm": renderer.view.radius},
        "empty": "empty.png", "frames": frames, "interrupted": run["interrupted"],
        **({"interrupted_in": run["phase"], "steps_done": run["steps_done"]} if run["interrupted"] else {}),
        "wall_seconds": time.perf_counter() - clock,
    })
    last = frames[-1] if frames else None
    print(f"wrote {len(frames)} frame{'s' if len(frames) != 1 else ''} to {folder}"
          + (f" (last: step {last['step']}, {last['volume_ml']:.2f} ml in view)" if last else ""))
    if run["variants"] > 1:
        print(f"note: {args.policy} has {run['variants']} variants on {scene.name}; the frames show the first")
    shares = [f["particles_seen"] / f["particles"] for f in frames if f["particles"] > 0]
    if shares and max(shares) < SEEN_SHARE:
        held = max(f["particles"] for f in frames)
        print(f"hemosuction render: warning: the camera sees almost none of the blood (at most {100 * max(shares):.0f} "
              f"% of the particles in the cavity, up to {held}; the rest out of view or hidden by the tissue): check "
              "its pose and field of view (hemosuction scene show prints them)", file=sys.stderr)
    if run["interrupted"]:
        done = run["steps_done"]  # counted from the warm-up's start, as the frames are
        if run["phase"] == "control":
            n = done - settings["warmup"]
            where = f"control after {n} control step{'' if n == 1 else 's'} (step {done} with the warm-up)"
        elif run["phase"] == "start":
            where = f"the start-point search (Algorithm 3), after the warm-up's {done} steps"
        else:
            where = f"the warm-up after {done} step{'' if done == 1 else 's'}"
        print(f"hemosuction render: interrupted in {where}; render.json lists the frames written", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0
