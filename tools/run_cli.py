"""``hemosuction run``: one suction episode of the paper (§IV-A) with a policy, recorded.

    hemosuction run [--scene case1] [--policy mpc] [--preset paper|quick] [--rrd out/case1.rrd] [--usd PATH] …

The cavity fills for ``--warmup`` steps with the suction off, then the policy moves the nozzle for ``--steps``
steps with the suction on while the bleed goes on (steps of dt = 0.01 s; lengths in cm, y up). Outputs, each
written to a temporary name and renamed when complete (parent folders created):

- ``--json`` (always; default next to ``--rrd``, else ``out/<scene>-<policy>.json``): the summary. Keys:
  ``scene``, ``policy``, ``preset``, ``settings`` (the episode and optimiser settings used), ``not_paper_settings``
  (``{name: {"value", "paper"}}``), ``params`` (``sim``: ``SimParams``, ``suction``: ``SuctionParams``, ``mpc``:
  ``MPCParams``, each ``to_dict()``), ``flags`` (the command line as parsed), ``seed``, ``device``, ``versions``,
  the metrics ``residual``, ``tau50``, ``tau90``, ``tau60`` (steps from t0; ``null`` when never reached),
  ``path_length``, ``path_length_xz`` [cm], ``remaining`` (f(t) for t = t0 … t0 + steps: steps + 1 values),
  ``nozzle_path`` (tip at t0 and each control step [cm]), ``blood_at_t0`` (``null`` if t0 was never reached),
  ``start`` (the nozzle's start and, for the MPC, Algorithm 3's candidates), ``variants`` (one entry per variant
  with its own metrics, curve, path, start, MPC losses / gradient norms / iterations per step, ``decisions``
  (``mpc-global``'s looks around: ``MPCGlobalPolicy.decisions``; empty for the others) and wall time),
  ``interrupted`` (bool) and ``interruption`` (``null``, or the ``signal``, the ``phase`` it came in (``warmup``,
  ``start``, ``control``), ``steps_done`` in that phase, the ``variant`` and ``variants_done``: the metrics then
  cover the steps done), ``warnings`` (list of strings; a residual above 100 % is explained there), ``wall_time``
  [s], ``outputs``,
  ``walls`` (how the fluid met the tissue: ``"sdf"``, the distance grid, or ``"mesh"``, the BVH query; see
  ``SimParams.walls``) and ``wall_grid`` (``null`` for the mesh, else the grid's ``cell`` [cm], ``dims``, ``origin``
  [cm] and ``build_seconds``, what sampling it took when the process first built it);
  ``scene`` holds ``name``, ``source``, ``solid_hash`` (``Scene.solid_hash``), ``layers`` (the layer files the stage
  composed) and ``warnings`` (composition problems let through by ``--allow-composition-errors``). A policy that runs as several variants (a baseline on a scene with two flow
  ends or two end-to-emit paths) reports their average at the top level, as Table II does: the metrics by
  ``mpc.average_metrics`` (a τ only when every variant reached it), ``remaining`` the mean curve,
  ``nozzle_path`` and ``start`` ``null``.
- ``--rrd``: a rerun recording with a default blueprint (entities: ``hemosuction.tools.viewer``); ``--connect``
  streams the same to a running viewer, ``--serve`` serves it for a viewer to open.
- ``--usd``: the active particles as a time-sampled ``UsdGeom.Points`` (one sample per step, 100 per second).

Every output path is checked before the simulation starts (exit 2 naming the flag and the path). Ctrl-C or SIGTERM
stops the run after the current step and writes what was done (exit 130; 143 for SIGTERM); a second Ctrl-C aborts at once.
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
import time
from pathlib import Path

from . import presets
from .cli_types import MAX_STEPS, integer, number, path
from .scene_cli import add_composition_flag

_DEFAULT_GRPC = "127.0.0.1:9876"


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 1 … 65535, got {value}")
    return value


def _preset_help(name: str, unit: str) -> str:
    paper, quick = presets.PRESETS["paper"][name], presets.PRESETS["quick"][name]
    text = f"default {paper}" if paper == quick else f"paper {paper}, quick {quick}"
    return f"{unit} ({text})"


def register(subparsers) -> None:
    """Add the ``run`` subcommand."""
    from hemosuction.mpc import POLICY_NAMES

    quick = presets.describe_differences(presets.PRESETS["quick"]).split(": ", 1)[1]
    quick = textwrap.fill(f"the same episode and controller with a shorter start-point search: {quick} "
                          "(~1.5 min on a 2-core CPU)", width=100,
                          initial_indent="  quick   ", subsequent_indent=" " * 10)
    parser = subparsers.add_parser(
        "run",
        help="run one suction episode (MPC or a baseline) and record it",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "Run one suction episode of the paper (§IV-A): the cavity fills for --warmup steps with the suction off,\n"
            "then --policy moves the nozzle for --steps steps with the suction on while the bleed goes on.\n"
            "Units: lengths in cm, y up; time in steps of dt = 0.01 s (300 steps = 3 s).\n"
            "Prints the residual (fraction of blood left below y_goal at the end), tau50 / tau90 (steps from the\n"
            "start of suction until 50 % / 90 % is removed, 'never' if not reached) and the nozzle's path length;\n"
            "the JSON also holds tau60 (60 % removed, the metric of the paper's Fig. 5 heatmap)."
        ),
        epilog=(
            "presets:\n"
            "  paper   the paper's settings (default; the MPC takes about 3 min on a 2-core CPU, most of it in\n"
            "          the start-point search, Algorithm 3)\n"
            f"{quick}\n"
            "A flag given explicitly overrides the preset.\n\n"
            "example:\n"
            "  hemosuction run --preset quick --rrd out/case1.rrd      then: rerun out/case1.rrd"
        ),
    )
    parser.add_argument("--scene", default="case1", metavar="NAME|PATH",
                        help="a built-in scene (see 'hemosuction scene list') or a USD file (default case1)")
    parser.add_argument("--policy", default="mpc", metavar="NAME|module:Class",
                        help="the MPC of the paper (mpc), the MPC with a global choice of where to be (mpc-global), "
                             f"a handcrafted baseline ({', '.join(n for n in POLICY_NAMES if not n.startswith('mpc'))})"
                             ", or a policy of your own, module:Class (an importable module, e.g. on PYTHONPATH; see "
                             "mpc.episode.plugin_policies) (default mpc)")
    parser.add_argument("--preset", default="paper", choices=tuple(presets.PRESETS),
                        help="named settings: paper (default) or quick (see below)")
    g = parser.add_argument_group("episode (steps of dt = 0.01 s)")
    g.add_argument("--warmup", type=integer(0, MAX_STEPS), metavar="STEPS",
                   help=_preset_help("warmup", "steps with the suction off before control"))
    g.add_argument("--steps", type=integer(1, MAX_STEPS), metavar="STEPS",
                   help=_preset_help("steps", "control steps with the suction on"))
    g = parser.add_argument_group("MPC (Algorithms 2 and 3; ignored by the baselines)")
    g.add_argument("--horizon", type=integer(1, MAX_STEPS), metavar="STEPS",
                   help=_preset_help("horizon", "planning horizon h, in steps"))
    g.add_argument("--iterations", type=integer(1), metavar="N",
                   help=_preset_help("iterations", "most gradient iterations per control step; each evaluates a "
                                       "plan and the best is kept, so 1 keeps the warm start (from rest the nozzle "
                                       "holds still)"))
    g.add_argument("--start-samples", type=integer(0), metavar="N",
                   help=_preset_help("start_samples", "start candidates of Algorithm 3; 0: start at the scene's "
                                     "suction point"))
    g.add_argument("--lookahead", type=integer(1, MAX_STEPS), metavar="STEPS",
                   help=_preset_help("lookahead", "steps each start candidate runs the MPC for"))
    g.add_argument("--init-from", type=path, metavar="OBS.npz",
                   help="start from the blood a camera saw (an observation .npz: mask, depth [cm], intrinsics, "
                        "camera-to-scene pose; see hemosuction.scenes.observation) instead of an empty cavity; the "
                        "warm-up then defaults to 0 steps")
    g.add_argument("--seed", type=integer(0, 2**32 - 1), default=0,
                   help="seed of the start-candidate sampling (default 0); the same seed gives the same run")
    add_composition_flag(parser)
    parser.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    parser.add_argument("--step-block", type=integer(0, 1024), default=0, metavar="THREADS",
                        help="run each simulation step as one launch, each world a block of THREADS threads (at most "
                        "1024), and its backward pass as one more (SimParams.step_block; for a GPU, where it saves the "
                        "staged step's ~20 launches, e.g. 256; on the CPU one thread a block; the same results within "
                        "float rounding; not with --observe; default 0: the staged step)")
    g = parser.add_argument_group(
        "the camera in the loop: the controller's simulation corrected from frames while it runs")
    g.add_argument("--observe", metavar="twin|DIR",
                   help="twin: a true simulation with physics the controller does not know (adhesion 1500 cm/s^2, "
                        "XSPH viscosity 0.05, 1.5 x the bleed: the twin experiment's) plays the cavity, is seen "
                        "through the scene's camera as 8-bit frames and is what the run scores; DIR: the frames "
                        "frame_SSSSS.png of a folder (a 'hemosuction render' folder, or a camera's frames with "
                        "--calibration), SSSSS the simulation step counted from the start of the warm-up (five "
                        "digits); the run is then scored by the volume the frames show")
    g.add_argument("--correct-every", type=integer(1, MAX_STEPS), default=None, metavar="K",
                   help="control steps between two corrections, and one at t0 (default 10)")
    g.add_argument("--identify", action="store_true",
                   help="also estimate the bleed rate from the volume the frames show, and give it to the "
                        "controller's bleed")
    g.add_argument("--adhesion-prior", type=number(0.0, 3000.0), default=None, metavar="CM/S2",
                   help="with --identify: the adhesion to the tissue the controller's simulation starts from and "
                        "identifies [cm/s^2] (default 500; 0: the adhesion is not identified, only the bleed rate)")
    g.add_argument("--fill-window", type=integer(1, MAX_STEPS), default=None, metavar="W",
                   help="with --identify: the bleed rate starts from the frames W steps before t0 and at t0, the "
                        "cavity filling with the suction off (a balance with no suction in it); fewer than the "
                        "warm-up's steps (--observe DIR: the frame of step warmup - W must be there)")
    g.add_argument("--calibration", type=path, metavar="CAL.json",
                   help="with --observe DIR of a camera's frames: the 'hemosuction bloodvolume calibrate' file that "
                        "reads a frame's blood thickness")
    g.add_argument("--observe-timeout", type=float, default=0.0, metavar="S",
                   help="with --observe DIR: seconds to wait for a frame not yet written (a live camera; default 0: "
                        "a missing frame skips that correction; a render's folder is finished and not waited on)")
    g = parser.add_argument_group("outputs (written to a temporary name, renamed when complete)")
    g.add_argument("--rrd", type=path, metavar="PATH", help="save a rerun recording (open it with: rerun PATH; check it "
                   "without a screen: rerun rrd verify PATH)")
    g.add_argument("--json", type=path, metavar="PATH",
                   help="the JSON summary (default: next to --rrd, else out/<scene>-<policy>.json)")
    g.add_argument("--usd", type=path, metavar="PATH",
                   help="the active particles as time-sampled UsdGeom.Points (cm, y up, 100 samples per second)")
    g.add_argument("--connect", nargs="?", const=_DEFAULT_GRPC, metavar="ADDR",
                   help=f"stream live to a running rerun viewer at host:port or a rerun+http:// URL "
                        f"(default {_DEFAULT_GRPC})")
    g.add_argument("--serve", nargs="?", const=9876, type=_port, metavar="PORT",
                   help="serve the stream over gRPC for a viewer to open (default port 9876); after the run it keeps "
                        "serving until Ctrl-C")
    parser.set_defaults(func=_run)


def _walls_text(model) -> str:
    """How the model meets its walls, for the header line."""
    g = model.walls
    if g is None:
        return "the mesh query"
    return f"a {g.cell:g} cm distance grid ({' x '.join(str(d) for d in g.dims)})"


def _block_text(sim, device) -> str:
    """The one-block step, for the header line, with the threads a block really has (the CPU runs one unless
    Warp's ``config.enable_cpu_blocks``)."""
    if not sim.step_block:
        return ""
    import warp as wp

    threads = sim.step_block if device.is_cuda or wp.config.enable_cpu_blocks else 1
    return f"; step: one block a world, {threads} thread{'' if threads == 1 else 's'}"


def _announce_wall_grid(scene, device) -> None:
    """Say so before a wall grid that takes a while to sample (seconds on a CPU; once per solid and process)."""
    from hemosuction.pbf import SimParams
    from hemosuction.pbf.walls import MAX_WALL_CELLS, grid_box, wall_margin

    p = SimParams()
    if p.walls == "mesh" or device.is_cuda:
        return
    dims = grid_box(scene.tissue_vertices, p.wall_cell, wall_margin(p.particle_radius, p.wall_cell))[2]
    cells = math.prod(dims)
    if 8_000_000 < cells <= MAX_WALL_CELLS:
        print(f"hemosuction run: sampling the walls' distance grid ({cells / 1e6:.0f} M cells; seconds on a CPU, "
              "once per solid)", flush=True)


def frame_note(scene) -> str:
    """What the JSON's points (nozzle_path, start) are in: the simulation's frame, and how the stage maps to it."""
    up = getattr(scene, "source_up_axis", "Y")
    mpu = getattr(scene, "source_meters_per_unit", 0.01)
    turn = "; a stage point (x, y, z) is (x, z, -y) here" if up == "Z" else ""
    return (f"simulation frame: cm, Y up (the stage: metersPerUnit {mpu:g}, upAxis {up}; converted to cm{turn})")


def _fail(message: str) -> int:
    print(f"hemosuction run: {message}", file=sys.stderr)
    return 2


def _policy_failed(exc) -> int:
    """Exit 2 for a plugged-in policy that failed (``mpc.PolicyError``): the traceback of its own code, if it raised,
    and its message; no output is written."""
    frames, _, message = exc.report().rpartition("\n")
    if frames:
        print(frames, file=sys.stderr)
    return _fail(f"{message}; no output was written")


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for key, dist in (("hemosuction", "hemosuction"), ("warp", "warp-lang"), ("numpy", "numpy"),
                      ("usd-core", "usd-core"), ("rerun-sdk", "rerun-sdk")):
        try:
            out[key] = version(dist)
        except PackageNotFoundError:
            out[key] = None
    return out


def _viewer_reachable(url: str) -> bool:
    import socket
    from urllib.parse import urlparse

    parsed = urlparse(url)
    try:
        with socket.create_connection((parsed.hostname or "127.0.0.1", parsed.port or 9876), timeout=2.0):
            return True
    except OSError:
        return False


def wait_while_serving(url: str) -> None:
    """Keep the process (and so the gRPC server) alive until Ctrl-C, so that viewers can still open the stream."""
    print(f"  still serving at {url}; press Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass


def _fmt_tau(value) -> str:
    return "never" if value is None else f"{value:g} steps"


def metrics_line(m: dict) -> str:
    """The metrics as one line: residual, τ50, τ90, path length."""
    return (f"residual {100 * m['residual']:.1f} %   tau50 {_fmt_tau(m['tau50'])}   tau90 {_fmt_tau(m['tau90'])}   "
            f"path {m['path_length']:.2f} cm (x–z {m['path_length_xz']:.2f} cm)")


def _variant_description(policy) -> str:
    import numpy as np

    def vec(p):
        return "(" + ", ".join(f"{float(c):g}" for c in np.asarray(p).ravel()) + ")"

    if hasattr(policy, "waypoints"):
        return "path " + " → ".join(vec(p) for p in policy.waypoints)
    if hasattr(policy, "point"):
        return "at " + vec(policy.point)
    return policy.name


def _run(args: argparse.Namespace) -> int:
    from . import run_observed

    clock = time.perf_counter()
    settings = presets.resolve(args.preset, vars(args))
    settings["seed"] = args.seed
    from hemosuction.mpc.episode import check_policy

    try:
        check_policy(args.policy, "--policy")
    except ValueError as exc:
        return _fail(str(exc))
    problem = run_observed.check(args)
    if problem:
        return _fail(problem)
    if args.step_block and args.observe is not None:
        return _fail(f"--step-block {args.step_block}: not with --observe (the observed runs, against the twin or "
                     "a frames folder, build their simulations with the staged step)")
    from hemosuction.scenes import SceneError, resolve

    from .outputs import OutputError, OutputPaths

    try:
        scene = resolve(args.scene, allow_composition_errors=args.allow_composition_errors)
    except SceneError as exc:
        return _fail(str(exc))
    # Every output path is checked (and its folders made) before any simulation; folders made for a run that then
    # fails or is interrupted before writing into them are removed again.
    with OutputPaths() as outputs:
        try:
            if args.rrd is not None:
                outputs.rrd_file("--rrd", args.rrd)
            json_path = args.json or (args.rrd.with_suffix(".json") if args.rrd else None)
            if json_path is None:
                json_path = Path("out") / f"{scene.name}-{args.policy.replace(':', '.')}.json"
            outputs.json_file("--json" if args.json or not args.rrd else "--json (default: next to --rrd)", json_path)
            inputs = {"--scene": args.scene, "--init-from": args.init_from,
                      "--calibration": getattr(args, "calibration", None)}
            if args.usd is not None:
                outputs.apart_from_inputs("--usd", args.usd, inputs)  # the input named as such, before its kind
                outputs.usd_file("--usd", args.usd, replaces=("run",))  # a scene is not the run's to replace
            from .experiment_cli import outside_others

            for flag, path in (("--rrd", args.rrd), ("--json", json_path), ("--usd", args.usd)):
                if path is not None:
                    outputs.apart_from_inputs(flag, path, inputs)
                    outside_others(flag, path)
            json_flag = "--json" if args.json or not args.rrd else "--json (default: next to --rrd)"
            for flag, path in (("--rrd", args.rrd), (json_flag, json_path)):
                if path is not None:
                    outputs.ours_to_replace(flag, path)
        except OutputError as exc:
            return _fail(str(exc))
        named = [p for p in (args.rrd, json_path, args.usd) if p is not None]
        if len({p.resolve() for p in named}) != len(named):
            return _fail("--rrd, --json and --usd must name different files")
        connect = None
        if args.connect is not None:
            from .viewer import grpc_url

            connect = grpc_url(args.connect)
            if not _viewer_reachable(connect):
                return _fail(f"--connect: no rerun viewer is listening at {connect} (start one with: rerun)")

        import warp as wp

        from .interrupts import GracefulStop
        from .warp_setup import init_warp

        try:
            device = init_warp(args.device)
        except SystemExit as exc:  # an unknown device: a usage error, with Warp's list of devices
            if not isinstance(exc.code, str):
                raise
            print(f"hemosuction run: " + exc.code.removeprefix("hemosuction: "), file=sys.stderr)
            return 2
        with wp.ScopedDevice(device), GracefulStop("hemosuction run") as stop:
            if args.observe is not None:
                return run_observed.execute(args, settings, scene, device, json_path, connect, clock, stop=stop)
            return execute(args, settings, scene, device, json_path, connect, clock, stop=stop)


def execute(args, settings: dict, scene, device, json_path: Path, connect: str | None, clock: float,
            stop=None) -> int:
    """Run the episode(s) of ``args.policy`` on ``scene`` (``mpc.Episode``) and write the outputs; returns the exit
    status.

    ``stop()`` (``tools.interrupts.GracefulStop``) is asked after every simulation step: once it is True the run
    ends there, closes the recording with what it holds, writes the JSON summary with ``"interrupted": true`` and
    the metrics of the steps done, and returns 130."""
    import numpy as np
    from tqdm import tqdm

    from hemosuction.mpc import Episode, EpisodeSettings, Interrupted, PolicyError
    from hemosuction.pbf import SimParams

    from .interrupts import EXIT_INTERRUPTED
    from .outputs import PointsWriter, write_json
    from .viewer import EpisodeRecorder, NullViewer, RerunViewer, default_blueprint, make_frame

    seeded = None
    if args.init_from is not None:
        from hemosuction.scenes import from_observation, load_observation

        try:
            obs = load_observation(args.init_from)
            seeded = from_observation(obs.mask, obs.depth, obs.camera, scene)
        except (OSError, ValueError) as exc:
            return _fail(f"--init-from {args.init_from}: {exc}")
        if args.warmup is None:
            settings["warmup"] = 0
    from .experiment import applicable_policies

    _, why = applicable_policies(scene, [args.policy])
    if why:  # a baseline that needs a landmark the scene lacks: before the wall grid is built
        return _fail(why[args.policy])
    _announce_wall_grid(scene, device)
    try:
        episode = Episode(scene, args.policy, EpisodeSettings.from_dict(settings), seeded=seeded, device=device,
                          sim=SimParams(step_block=args.step_block))
    except PolicyError as exc:  # a plug-in that cannot be made: before the warm-up
        return _policy_failed(exc)
    except ValueError as exc:  # a baseline that needs a landmark the scene lacks; a scene the block cannot step
        return _fail(f"--step-block {args.step_block}: {exc}" if "step_block" in str(exc) else str(exc))
    model, sim, policies = episode.model, episode.model.params, episode.policies
    labels = [""] if len(policies) == 1 else [f"{args.policy}-{k + 1}" for k in range(len(policies))]
    is_mpc = args.policy in ("mpc", "mpc-global")
    warnings = []
    note = presets.describe_differences(settings, mpc=is_mpc)
    print(f"hemosuction run: scene {scene.name} (solid {scene.solid_hash}), policy {args.policy}"
          + (f" ({len(policies)} variants, averaged)" if len(policies) > 1 else "")
          + f", device {device.alias}, preset {args.preset}; {settings['warmup']} warm-up + {settings['steps']} "
          f"control steps of dt = {sim.dt:g} s; walls: {_walls_text(model)}" + _block_text(sim, device))
    if note:
        print(f"  {note}")
        warnings.append(note)
    from .experiment_cli import unused_settings_note

    if unused := unused_settings_note(args, [args.policy]):
        print(f"  note: {unused}")
        warnings.append(unused)
    if args.policy == "mpc" and settings["iterations"] == 1:
        still = ("--iterations 1: Algorithm 2 keeps the best plan it evaluated, and one iteration evaluates only its "
                 "warm start (the last plan shifted; from rest, holding still), so the nozzle never moves: give at "
                 "least 2")
        print(f"  note: {still}")
        warnings.append(still)
    for warning in scene.warnings:  # composition problems let through by --allow-composition-errors
        print(f"  warning: {warning}")
        warnings.append(warning)
    if args.policy == "end-to-emit" and not scene.landmarks.end_to_emit_paths:
        text = ("the scene has no endToEmitPath: end-to-emit walks straight from each flowEnd to the fixed-emission "
                "point (a straight line may cross tissue; draw the path as an endToEmitPath curve)")
        print(f"  warning: {text}")
        warnings.append(text)

    usd = None
    if args.usd:
        prims = ["Blood"] if len(policies) == 1 else [f"Blood_{k + 1}" for k in range(len(policies))]
        usd = PointsWriter(args.usd, prims=prims, dt=sim.dt, particle_radius=sim.particle_radius,
                           tissue_vertices=scene.tissue_vertices, tissue_triangles=scene.tissue_triangles)
    drawing = bool(args.rrd or connect or args.serve)
    if drawing:
        viewer = RerunViewer(rrd=args.rrd, connect=connect, serve=args.serve,
                             blueprint=default_blueprint(labels, show_mpc=is_mpc),
                             name=f"{scene.name} {args.policy}")
        if viewer.serve_url:
            print(f"  serving the recording at {viewer.serve_url} (open it with: rerun {viewer.serve_url})")
    else:
        viewer = NullViewer()
    floor = float(scene.tool_min[1])
    recorders = [EpisodeRecorder(viewer, scene, variant=v, particle_radius=sim.particle_radius) for v in labels]
    recording = drawing or usd is not None
    written = []
    interruption = None
    results = []
    blood = None  # no t0 yet: an interrupt in the warm-up reports null, as it does the residual

    try:
        EpisodeRecorder.log_scene(viewer, scene)
        for r in recorders:
            r.begin(show_mpc=is_mpc)
        # Warm-up, shared by the variants: drawn live with one variant, replayed into each one's subtree otherwise.
        replay = []

        def on_warmup(record):
            frame = make_frame(record, model, floor)
            if len(recorders) == 1:
                recorders[0].log(frame)
            else:
                replay.append(frame)
            if usd is not None:
                for prim in usd.prims:
                    usd.add(prim, frame.step, frame.particles)

        print(f"  warm-up: {settings['warmup']} steps with the suction off (a first run also compiles Warp's "
              "kernels) …", flush=True)
        if seeded is not None:
            print(f"  seeded {len(seeded)} particles from {args.init_from}")
        try:
            start_state = episode.warm_up(observer=on_warmup if recording else None, stop=stop)
        except Interrupted as exc:
            interruption = {"phase": exc.phase, "steps_done": exc.steps}
            for recorder in recorders:  # several variants: the warm-up so far into each one's subtree
                for frame in replay:
                    recorder.log(frame)
            start_state = None
        if start_state is not None:
            blood = int(model.status_counts(start_state)[0, 1])
        if start_state is not None and blood == 0:
            if is_mpc and settings["start_samples"] > 0:
                viewer.abort()
                return _fail("there is no blood after the warm-up to sample a start from; use a longer --warmup or "
                             "--start-samples 0")
            warnings.append("no blood in the cavity when suction starts: the remaining fraction is 0 throughout")

        for k, (policy, recorder) in enumerate(zip(policies, recorders)):
            if interruption is not None:
                break
            for frame in replay:
                recorder.log(frame)
            label = recorder.variant or args.policy
            if len(policies) > 1:
                print(f"  variant {k + 1} of {len(policies)}: {_variant_description(policy)}")
            start_bar = None
            if is_mpc and settings["start_samples"] > 0:
                print(f"  choosing the start (Algorithm 3): {settings['start_samples']} candidates × "
                      f"{settings['lookahead']} look-ahead steps, up to {settings['iterations']} iterations each …",
                      flush=True)
                start_bar = tqdm(total=settings["lookahead"], desc="start", unit="step", file=sys.stderr,
                                 mininterval=0.5, leave=False, disable=None)
            bar = None
            prim = None if usd is None else usd.prims[k]

            def on_step(record, policy=policy, recorder=recorder, prim=prim, start_bar=start_bar):
                nonlocal bar
                if bar is None:
                    if start_bar is not None:
                        start_bar.close()
                    sr = (getattr(policy, "start_results", None) or [None])[0]
                    choice = _start_choice(policy)
                    if sr is not None:
                        print(f"  Algorithm 3's start {np.round(sr.best, 3).tolist()} cm: candidate "
                              f"{sr.best_index + 1} of {len(sr.candidates)} left {int(sr.remaining[sr.best_index])} "
                              "particles below y_goal", flush=True)
                    if choice is not None and choice["choice"] != "algorithm 3":
                        print(f"  start {np.round(choice['route'][0], 3).tolist()} cm instead: the {choice['choice']} "
                              f"(its look-ahead to the episode's end left {choice['left'][choice['choice']]} "
                              f"particles, Algorithm 3's start {choice['left']['algorithm 3']})", flush=True)
                    bar = tqdm(total=settings["steps"], desc=label, unit="step", file=sys.stderr, mininterval=0.5,
                               dynamic_ncols=True, disable=None)
                if recording:
                    frame = make_frame(record, model, floor)
                    recorder.log(frame)
                    if prim is not None:
                        usd.add(prim, frame.step, frame.particles)
                bar.update(1)
                if record.remaining is not None:
                    bar.set_postfix_str(f"f {record.remaining:.3f}", refresh=False)

            try:
                (result,) = episode.run_policy(policy, observer=on_step, stop=stop,
                                               progress=start_bar.update if start_bar is not None else None)
            except Interrupted as exc:
                interruption = {"phase": exc.phase, "steps_done": exc.steps, "variant": label}
                break
            finally:
                if bar is not None:
                    bar.close()
                if start_bar is not None:
                    start_bar.close()
            result.wall_time["warmup"] = episode.wall_time["warmup"]
            results.append((policy, recorder, result))
            if result.interrupted:
                interruption = {"phase": "control", "steps_done": len(result.remaining) - 1, "variant": label}
                break
            if len(policies) > 1:
                print(f"  {label}: {metrics_line(result.metrics.to_dict())}")

        if interruption is not None:
            interruption["signal"] = getattr(stop, "signal", None)
            interruption["variants_done"] = sum(not r.interrupted for _, _, r in results)
        summary = _summary(args, settings, scene, device, sim, model, episode.mpc, results, warnings, blood,
                           interruption)
        summary["wall_time"]["warmup"] = episode.wall_time.get("warmup", 0.0)
        if interruption is not None and interruption["phase"] == "start":  # the search that was cut short
            summary["wall_time"]["start_selection"] = episode.wall_time.get("start_selection", 0.0)
        summary["wall_time"]["total"] = time.perf_counter() - clock
        summary["outputs"] = {"json": str(json_path), "rrd": str(args.rrd) if args.rrd else None,
                              "usd": str(args.usd) if args.usd else None}
        if usd is not None:
            written.append(usd.close())
        if getattr(viewer, "serve_url", None) and interruption is None:
            wait_while_serving(viewer.serve_url)
        viewer.close()
        if args.rrd:
            written.append(args.rrd)
        write_json(json_path, summary)
    except KeyboardInterrupt:
        viewer.abort()
        done = ", ".join(str(p) for p in written)
        print("hemosuction run: aborted; " + (f"only {done} was written" if done else "no output was written"),
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except PolicyError as exc:  # a plug-in that broke its contract or raised during the episode: nothing is scored
        viewer.abort()
        return _policy_failed(exc)
    except BaseException:
        viewer.abort()
        raise

    files = ", ".join(str(p) for p in (args.rrd, args.usd, json_path) if p)
    if interruption is not None:
        where = {"warmup": "the warm-up", "start": "the start-point search (Algorithm 3)",
                 "control": "control"}[interruption["phase"]]
        done = interruption["steps_done"]
        print(f"hemosuction run: interrupted ({interruption['signal'] or 'stop'}) in {where} after {done} "
              f"step{'' if done == 1 else 's'}; wrote what was done: {files}", file=sys.stderr)
        if summary["residual"] is not None:
            print(f"  so far: {metrics_line(summary)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if blood == 0:  # f(t) = blood left / blood at t0 is not defined: its zeros would read as a perfect score
        print(f"{scene.name} / {args.policy}: not scored: no blood below y_goal at t0 (after the warm-up of "
              f"{settings['warmup']} steps), so the residual, tau50, tau90 and tau60 are not defined (null in the "
              "JSON); give a longer --warmup, or check the warnings: a stage in the wrong units can hold no blood")
    else:
        print(f"{scene.name} / {args.policy}" + (" (average)" if len(results) > 1 else "") + ": "
              + metrics_line(summary))
    for w in summary["warnings"]:
        print(f"  warning: {w}")
    print(f"  wrote {files}   ({summary['wall_time']['total']:.1f} s)")
    return 1 if blood == 0 else 0


def summary_header(args, settings: dict, scene) -> dict:
    """The first keys of a run's JSON summary: the scene, the policy, the preset, the settings and those that are
    not the paper's."""
    return {
        "scene": {"name": scene.name, "source": scene.source, "solid_hash": scene.solid_hash, "layers": scene.layers,
                  "warnings": scene.warnings},
        "policy": args.policy,
        "preset": args.preset,
        "settings": settings,
        "not_paper_settings": {k: {"value": v, "paper": p} for k, (v, p) in presets.differences(
            settings, mpc=args.policy in ("mpc", "mpc-global")).items()},
    }


def _start_choice(policy) -> dict | None:
    """How ``mpc-global`` chose its start at t0 (its first decision), for the JSON and the console: ``choice``
    ("algorithm 3", "sweep start" or "flow sweep start"), what the look-ahead left with each option ``left``, and the
    chosen route's waypoints [cm]; None for a policy that makes no such choice (or did not weigh one: too little
    blood away from Algorithm 3's start)."""
    first = next((d for d in getattr(policy, "decisions", []) if d.get("step") == 0 and "kinds" in d), None)
    if first is None:
        return None
    left = {"algorithm 3": first["left"][0], **dict(zip(first["kinds"], first["left"][1:]))}
    chosen = first["choice"] or "algorithm 3"
    route = first["options"][first["kinds"].index(chosen)] if chosen != "algorithm 3" else None
    return {"choice": chosen, "left": left, "lookahead": first["lookahead"], "route": route}


UNDEFINED_WITHOUT_BLOOD = ("residual", "tau50", "tau90", "tau60")
"""The metrics a run's JSON leaves null when no blood lay below y_goal at t0 (they are relative to it)."""


FEW_AT_T0 = 20
"""Fewer particles below y_goal at t0 than this, and a run warns that its scores are fractions of very few."""


def _summary(args, settings, scene, device, sim, model, mpc, results, warnings, blood, interruption=None) -> dict:
    """The JSON summary (module docstring); ``results`` may be empty or end in an interrupted episode."""
    import numpy as np

    from hemosuction.mpc import average_variants
    from hemosuction.mpc.episode import START_MOVED_WARNING
    from hemosuction.scenes.geometry import vec_text

    variants = []
    for (policy, recorder, r) in results:
        start = {"position": r.start}
        if r.start_candidates is not None:
            start.update(r.start_candidates)
        choice = _start_choice(policy)
        if choice is not None:
            start.update(choice)
        variants.append({
            "label": recorder.variant or args.policy,
            "description": _variant_description(policy),
            **r.metrics.to_dict(),
            "remaining": r.remaining,
            "nozzle_path": r.nozzle_path,
            "start": start,
            "blood_at_t0": r.blood_at_t0,
            "emitted": r.emitted,
            "losses": r.losses,
            "grad_norms": r.grad_norms,
            "iterations": r.iterations,
            "skipped_updates": r.skipped_updates,
            "neighbor_overflow": r.neighbor_overflow,
            "lost_particles": int(getattr(r, "lost_particles", 0)),
            "steps_in_tissue": int(getattr(r, "steps_in_tissue", 0)),
            "deepest_in_tissue": float(getattr(r, "deepest_in_tissue", 0.0)),
            "interrupted": r.interrupted,
            "decisions": r.decisions,
            "wall_time": r.wall_time,
        })
        tag = f"{recorder.variant}: " if recorder.variant else ""
        if r.skipped_updates:
            warnings.append(f"{tag}{r.skipped_updates} MPC updates were skipped for a non-finite loss or gradient")
        if getattr(r, "lost_particles", 0):
            warnings.append(f"{tag}{r.lost_particles} particles were lost to a non-finite step and deactivated")
        if r.neighbor_overflow:
            warnings.append(f"{tag}{r.neighbor_overflow} neighbours were dropped from full rows (raise "
                            "SimParams.max_neighbors)")
        if getattr(r, "start_moved", 0.0) > START_MOVED_WARNING:
            asked = np.asarray(r.start_asked, float)
            outside = bool((asked < scene.tool_min - 1e-6).any() or (asked > scene.tool_max + 1e-6).any())
            where = ("lies outside the tool box" if outside else "lies in the tool box but under the tissue's top "
                     "(the tip rides on the tissue)")
            warnings.append(f"{tag}the policy's start {vec_text(asked)} cm {where} and was moved {r.start_moved:.1f} cm, "
                            f"to {vec_text(r.start)} cm" + (": is the policy's reset in cm, in the scene's frame (y "
                                                            "up)?" if outside else ""))
        if getattr(r, "steps_in_tissue", 0):
            warnings.append(f"{tag}the nozzle tip was inside the tissue at {r.steps_in_tissue} of "
                            f"{len(r.nozzle_path)} steps, up to {r.deepest_in_tissue:.2f} cm deep: where the tissue "
                            "reaches above the tool box's top (hemosuction:toolMax) the tip is held at that top, "
                            f"inside it; raise toolMax's height (by at least {r.deepest_in_tissue:.2f} cm there) or "
                            "mark that tissue as an \"obstacle\" to keep the nozzle out")
        if 0 < r.blood_at_t0 < FEW_AT_T0:
            warnings.append(f"{tag}only {r.blood_at_t0} particle{'s' if r.blood_at_t0 > 1 else ''} lay below y_goal "
                            f"when the suction started: the scores are fractions of so few (one particle is "
                            f"{100 / r.blood_at_t0:.0f} %), and a tau is reached as soon as those are gone")
        if r.metrics.residual > 1.0:
            left = int(round(r.remaining[-1] * r.blood_at_t0))
            warnings.append(f"{tag}residual above 100 %: {left} particles lie below y_goal at the end against "
                            f"{r.blood_at_t0} when suction started; the bleed added blood faster than the suction "
                            "removed it")
    # The top level: the variants that ran to the end (as Table II averages them), else the one interrupted.
    complete = [r for _, _, r in results if not r.interrupted] or [r for _, _, r in results]
    if not complete:
        top = dict.fromkeys(("residual", "tau50", "tau90", "tau60", "path_length", "path_length_xz"))
        remaining, path, start, wall = [], None, None, {"start_selection": 0.0, "control": 0.0}
    else:
        top_level = average_variants(complete)
        top, remaining, path, wall = (top_level[k] for k in ("metrics", "remaining", "nozzle_path", "wall_time"))
        start = variants[0]["start"] if len(complete) == 1 else None
        wall = {k: float(sum(r.wall_time.get(k, 0.0) for _, _, r in results)) for k in wall}
    if blood == 0:  # not scored: f(t) = blood left / blood at t0 is not defined (its zeros read as a perfect score)
        top = {**top, **dict.fromkeys(UNDEFINED_WITHOUT_BLOOD)}
        for v in variants:
            v.update(dict.fromkeys(UNDEFINED_WITHOUT_BLOOD))
    return {
        **summary_header(args, settings, scene),
        "params": {"sim": sim.to_dict(), "suction": model.suction.to_dict(), "mpc": mpc.to_dict()},
        "walls": model.wall_model,
        "wall_grid": None if model.walls is None else {
            "cell": model.walls.cell, "dims": list(model.walls.dims), "origin": list(model.walls.origin),
            "build_seconds": model.walls.build_seconds},
        "flags": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k not in ("func",)},
        "seed": settings["seed"],
        "device": {"alias": device.alias, "name": device.name},
        "versions": _versions(),
        **{k: top[k] for k in ("residual", "tau50", "tau90", "tau60", "path_length", "path_length_xz")},
        "remaining": remaining,
        "nozzle_path": path,
        "frame": frame_note(scene),
        "blood_at_t0": blood,
        "start": start,
        "variants": variants,
        "interrupted": interruption is not None,
        "interruption": interruption,
        "warnings": warnings,
        "wall_time": wall,
    }


__all__ = ["register", "execute", "metrics_line"]
