"""``hemosuction robot``: robot-frame trajectories from a run, and the MPC in closed loop with a simulated robot.

    hemosuction robot export --run RUN.json --transform T.json [--registration R.json] [--max-step 0.00075]
                             [--start X Y Z] [--variant LABEL] --out traj.csv
    hemosuction robot follow [--scene case1] [--steps 300] [--warmup 200] [--lag 0.02] … --out follow.csv

Frames (see ``hemosuction.tools.robot``): scene [cm] → (cm → m, then the registration R, the ArUco pose) → camera
[m] → (T^b_c, the transform) → robot base [m]. Set-points follow the paper's eq. 7–8: each moves toward the
transformed target by at most γs (``--max-step``, default 0.75 mm).
"""

from __future__ import annotations

import argparse
import sys

from .cli_types import MAX_STEPS, integer, number
from .experiment_cli import outside_others
from .robot import MAX_STEP


MAX_STEP_LIMIT = 0.1
"""Largest --max-step a flag accepts [m]: 10 m/s at the 100 Hz control rate, far beyond any surgical robot."""
MAX_LAG = 3600.0
"""Largest --lag a flag accepts [s]."""
SMALL_PATH_CM = 0.5
"""A .npy/.csv path whose every point lies closer than this to the origin [cm] gets a note asking whether it is in m."""
MAX_REACH = 10.0
"""Largest |coordinate| of --start [m, base frame]; a larger one is a unit mistake (mm for m)."""


def register(subparsers) -> None:
    """Add the ``robot`` subcommand and its actions."""
    parser = subparsers.add_parser(
        "robot",
        help="robot-frame set-points from a run (eq. 7-8), MPC in closed loop with a simulated robot",
        description=(
            "Robot-frame trajectories (paper §IV-B). Scene points [cm] go to the camera by the registration "
            "(--registration, the ArUco pose of the cavity; the scene is converted from cm to m first) and to the "
            "robot base by the camera-to-base transform T^b_c (--transform). Both are rigid 4x4 matrices in metres, "
            "given as JSON ({\"matrix\": [[...]]} or a bare 4x4 list) or .npy; identity by default."
        ),
    )
    actions = parser.add_subparsers(dest="robot_action", metavar="ACTION")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    export = actions.add_parser(
        "export",
        help="base-frame set-points [m] of a run's nozzle path, as CSV (t,x_m,y_m,z_m)",
        description=(
            "Base-frame set-points b_0 ... b_k [m] for a run's nozzle path (its tip at t0, then one target per control "
            "step): b_t+1 = b_t + d_t with d_t = T R x_e,t - b_t shortened to --max-step (eq. 7-8). Writes a header "
            "and one row 't,x_m,y_m,z_m' per step (t = 0: the start), atomically."
        ),
    )
    export.add_argument("--run", required=True, metavar="RUN",
                        help="the JSON summary of 'hemosuction run' (its nozzle_path), or a .npy / .csv of x,y,z "
                             "points [cm]")
    export.add_argument("--variant", metavar="LABEL",
                        help="for a run of several variants (two flow ends), the one to export: its label (as "
                             "the run's JSON lists them, e.g. fixed-end-2) or its index counted from 0")
    export.add_argument("--transform", metavar="T", help="camera-to-base transform T^b_c (.npy, or .json: "
                        "{\"matrix\": [[4 rows of 4]]} or a bare 4x4 list; rigid, in m); default identity")
    export.add_argument("--registration", metavar="R", help="scene-to-camera registration (.json or .npy, m); "
                                                            "default identity")
    step_type = number(0.0, MAX_STEP_LIMIT, strict_minimum=True)
    export.add_argument("--max-step", type=step_type, default=MAX_STEP, metavar="M",
                        help=f"largest set-point move per step, gamma_s [m], in (0, {MAX_STEP_LIMIT:g}] "
                             f"(default {MAX_STEP:g} = 0.75 mm)")
    export.add_argument("--start", type=number(-MAX_REACH, MAX_REACH), nargs=3, metavar=("X", "Y", "Z"),
                        help=f"b_0, the robot's tip when the run starts [m, base frame], each within +-{MAX_REACH:g} "
                             "(default: the path's first point, transformed)")
    export.add_argument("--out", required=True, metavar="CSV", help="output CSV (t,x_m,y_m,z_m: metres, base frame)")
    export.set_defaults(func=_export)

    follow = actions.add_parser(
        "follow",
        help="run the MPC in closed loop against a simulated robot that lags behind its set-points",
        description=(
            "Closed loop: the cavity fills for --warmup steps; then every control step reads the simulated robot's "
            "tip, re-plans the MPC from the fluid state with the nozzle there, sends the eq. 7-8 set-point "
            "(<= --max-step) and steps the fluid with the nozzle where the robot got to. The robot covers the "
            "fraction 1 - exp(-dt/lag) of the way to a set-point per step (dt = 0.01 s). Units: scene cm, robot m."
        ),
    )
    follow.add_argument("--scene", default="case1", metavar="NAME|PATH",
                        help="a built-in scene or a USD file (default case1)")
    follow.add_argument("--steps", type=integer(1, MAX_STEPS), default=300, help="control steps (default 300)")
    follow.add_argument("--warmup", type=integer(0, MAX_STEPS), default=200,
                        help="warm-up steps, suction off (default 200)")
    follow.add_argument("--horizon", type=integer(1, MAX_STEPS), default=10, help="MPC horizon h [steps] (default 10)")
    follow.add_argument("--iterations", type=integer(1), default=21,
                        help="most MPC gradient iterations per step (default 21)")
    follow.add_argument("--start-samples", type=integer(0), default=10,
                        help="start candidates of Algorithm 3; 0: the scene's suction start (default 10)")
    follow.add_argument("--lookahead", type=integer(1, MAX_STEPS), default=100,
                        help="steps each start candidate runs the MPC for (default 100)")
    follow.add_argument("--seed", type=integer(0, 2**32 - 1), default=0, help="seed of the start sampling (default 0)")
    follow.add_argument("--lag", type=number(0.0, MAX_LAG), default=0.0, metavar="S",
                        help=f"the robot's first-order time constant [s], in [0, {MAX_LAG:g}] (default 0: no lag "
                             "beyond the step limit)")
    follow.add_argument("--max-step", type=step_type, default=MAX_STEP, metavar="M",
                        help=f"gamma_s [m], in (0, {MAX_STEP_LIMIT:g}] (default {MAX_STEP:g})")
    follow.add_argument("--transform", metavar="T",
                        help="camera-to-base transform (.npy, or .json: {\"matrix\": [[4 rows of 4]]} or a bare 4x4 "
                             "list; rigid, in m); default identity")
    follow.add_argument("--registration", metavar="R", help="scene-to-camera registration (.json or .npy, m); "
                                                            "default identity")
    follow.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    follow.add_argument("--out", required=True, metavar="PATH",
                        help="per-step CSV (targets cm, set-points m, tips m, f(t)); a .json suffix writes the "
                             "summary with the same arrays instead")
    follow.set_defaults(func=_follow)


FAR_START = 0.25
"""A ``--start`` farther than this from the path's first point [m] is asked whether it is in cm or mm."""


def _fail(action: str, message: str) -> int:
    print(f"hemosuction robot {action}: {message}", file=sys.stderr)
    return 2


def _export(args: argparse.Namespace) -> int:
    import numpy as np

    from .outputs import OutputError, OutputPaths
    from .robot import Frames, base_setpoints, interruption_note, load_nozzle_path, load_transform, write_trajectory

    with OutputPaths() as outputs:
        try:
            outputs.csv_file("--out", args.out)
            outside_others("--out", args.out)
            outputs.apart_from_inputs("--out", args.out, {"--run": args.run, "--transform": args.transform,
                                                          "--registration": args.registration})
            frames = Frames(load_transform(args.transform, "--transform"),
                            load_transform(args.registration, "--registration"))
            path = load_nozzle_path(args.run, args.variant, "--run")
            setpoints = base_setpoints(path, frames, max_step=args.max_step, start=args.start)
            out = write_trajectory(args.out, setpoints)
        except (OutputError, ValueError) as exc:
            return _fail("export", str(exc))
        except OSError as exc:
            return _fail("export", f"cannot write {args.out!r}: {exc}")
    print(f"wrote {out}: {len(setpoints)} set-points (base frame, m; step <= {args.max_step:g} m)")
    reach = float(np.linalg.norm(path, axis=1).max())
    in_metres = str(args.run).lower().endswith((".npy", ".csv")) and reach < SMALL_PATH_CM
    wanted = np.linalg.norm(np.diff(frames.scene_to_base(path), axis=0), axis=1)
    limited = int(np.sum(wanted > args.max_step * (1 + 1e-9)))
    if limited:
        print(f"  note: {limited} of the path's {len(wanted)} moves were longer than --max-step (the longest "
              f"{wanted.max():.3g} m) and were limited to it; the set-points catch up later"
              + (" (moves 5 or more times the step: a run's nozzle path is in cm; is this one in mm?)"
                 if wanted.max() > 5 * args.max_step and not in_metres else ""))
    if args.start is not None:  # a start far off the path (in cm, say) went without a word
        targets = frames.scene_to_base(path)
        gap = float(np.linalg.norm(np.asarray(args.start, dtype=float) - targets[0]))
        if gap > args.max_step:
            caught = np.flatnonzero(np.linalg.norm(setpoints - targets, axis=1) <= 1e-9)
            when = (f"the set-points reach the path at step {caught[0]}" if len(caught) else
                    f"the set-points do not reach the path in its {len(targets) - 1} steps")
            print(f"  note: --start lies {gap:.3g} m from the path's first point in the base frame; {when}"
                  + (" (--start is in m: is it in cm or mm?)" if gap > FAR_START else ""))
    partial = interruption_note(args.run, args.variant) if str(args.run).lower().endswith(".json") else None
    if partial:
        print(f"  note: {partial}")
    if in_metres:
        print(f"  note: every point of {args.run!r} lies within {reach:.3g} cm of the scene's origin: is the path in "
              "m? The points are read in cm, as a run's nozzle path is (a path in m is 100 times too small)")
    return 0


def _follow(args: argparse.Namespace) -> int:
    from .interrupts import EXIT_INTERRUPTED
    from .outputs import OutputError, OutputPaths

    with OutputPaths() as outputs:  # --out checked before the run; a folder made for it goes if nothing is written
        try:
            outputs.csv_file("--out", args.out, or_json=True)
            outside_others("--out", args.out)
            outputs.apart_from_inputs("--out", args.out, {"--scene": args.scene, "--transform": args.transform,
                                                          "--registration": args.registration})
        except OutputError as exc:
            return _fail("follow", str(exc))
        try:  # (SIGTERM arrives as KeyboardInterrupt: tools.cli.main)
            return _follow_checked(args)
        except KeyboardInterrupt:
            print("hemosuction robot follow: interrupted; nothing was written", file=sys.stderr)
            return EXIT_INTERRUPTED


def _follow_checked(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .outputs import write_csv, write_json
    from .robot import FollowResult, Frames, follow, load_transform

    try:
        frames = Frames(load_transform(args.transform, "--transform"),
                        load_transform(args.registration, "--registration"))
    except ValueError as exc:
        return _fail("follow", str(exc))

    import warp as wp

    from hemosuction.mpc import MPCParams
    from hemosuction.scenes import SceneError, resolve

    from .warp_setup import init_warp

    device = init_warp(args.device)
    try:
        scene = resolve(args.scene)
    except (SceneError, KeyError, OSError) as exc:
        return _fail("follow", f"--scene: {exc}")
    mpc = MPCParams(horizon=args.horizon, iterations=args.iterations)
    from tqdm import tqdm

    try:
        with wp.ScopedDevice(device), tqdm(total=args.steps, desc="follow", unit="step", file=sys.stderr,
                                           mininterval=0.5, disable=None) as bar:
            result = follow(scene, frames=frames, steps=args.steps, warmup=args.warmup, mpc=mpc,
                            start_samples=args.start_samples, lookahead=args.lookahead, max_step=args.max_step,
                            lag=args.lag, device=device, seed=args.seed, observer=lambda record: bar.update(1))
    except ValueError as exc:  # e.g. a scene the MPC cannot use
        return _fail("follow", str(exc))
    out = Path(args.out)
    try:
        if out.suffix.lower() == ".json":
            summary = {"scene": scene.name, "device": device.alias, "lag_s": args.lag, "max_step_m": args.max_step,
                       "mpc": mpc.to_dict(), "warmup": args.warmup, "steps": args.steps,
                       "transform": frames.transform, "registration": frames.registration, **result.to_dict()}
            write_json(out, summary)
        else:
            write_csv(out, FollowResult.HEADER, result.rows())
    except OSError as exc:
        return _fail("follow", f"cannot write {args.out!r}: {exc}")
    err = result.tracking_error
    residual = result.metrics.get("residual")
    print(f"robot follow: {args.steps} steps, residual {residual:.3f}, tracking error mean "
          f"{10 * err.mean():.3f} mm, max {10 * err.max():.3f} mm; wrote {out}")
    return 0


__all__ = ["register"]
