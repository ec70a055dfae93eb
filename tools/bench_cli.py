"""``hemosuction bench``: benchmarks that print JSON (one object per line) and never judge the time."""

from __future__ import annotations

import argparse
import sys

from .cli_types import MAX_STEPS, integer, number

STEP_BLOCK_HELP = ("SimParams.step_block, one record each: 0, the staged step (about 20 launches a step); N > 0, each "
                   "world's whole forward step in one block of N threads (one launch; on the CPU one thread a block, "
                   "as warp.config.enable_cpu_blocks is off); e.g. 0 256: the staged baseline and the block in one "
                   "run (default 0)")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="benchmarks (JSON out: device, sizes, medians)",
        description="Benchmarks; each prints one JSON object per measurement, with the device and the medians.",
    )
    sub = parser.add_subparsers(dest="bench", metavar="BENCH")
    step = sub.add_parser(
        "step",
        help="forward and forward+backward step on a dam break",
        description="Median time of one forward step, and of one taped step including its backward pass, of a "
        "dam-break block of N particles (cm, s; dt = 0.01 s).",
    )
    step.add_argument("--particles", type=integer(1, 10_000_000), nargs="+", default=[1728],
        help="particle counts (default 1728)")
    step.add_argument("--iterations", type=integer(0, 1000), default=3,
        help="solver iterations per step (default 3)")
    step.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    step.add_argument("--steps", type=integer(1, MAX_STEPS), default=30, help="forward steps timed (default 30)")
    step.add_argument("--horizon", type=integer(1, 1000), default=5,
        help="steps per taped forward+backward (default 5)")
    step.add_argument("--repeats", type=integer(1), default=5, help="taped forward+backward repeats (default 5)")
    step.add_argument("--threads", type=integer(1, 1024), default=None,
        help="on the CPU, also time the forward step split over up to this many threads, one per 500 particles "
             "(default: the cores this process may use; 1: not)")
    step.add_argument("--order", choices=("grid", "shuffled"), default="grid",
        help="particle order in memory: the block's lattice order (neighbours close in memory) or a random "
        "permutation (how much memory locality is worth; default grid)")
    step.add_argument("--step-block", type=integer(0, 1024), nargs="+", default=[0], metavar="BLOCK",
        help=STEP_BLOCK_HELP)
    step.set_defaults(func=_run_step)

    mpc = sub.add_parser(
        "mpc",
        help="one MPC control step (Algorithm 2)",
        description="Median time of one MPC control step on case1 after the 200-step warm-up, all iterations run: "
        "'authors' (≈200 particles, h = 10, 21 iterations, as their code; it took 3750 ms on a 2-core CPU) and "
        "'paper' (N = 2000, h = 10, 10 iterations).",
    )
    mpc.add_argument("--config", choices=("authors", "paper"), nargs="+", default=["authors", "paper"])
    mpc.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    mpc.add_argument("--repeats", type=integer(1), default=5, help="control steps timed (default 5)")
    mpc.add_argument("--worlds", type=integer(1, 4096), nargs="+", default=[1],
        help="independent MPC problems solved in the same launches, one record each (default 1)")
    mpc.add_argument("--walls", choices=("sdf", "mesh"), nargs="+", default=["sdf", "mesh"],
                     help="SimParams.walls, one record each (default: sdf, then mesh, the baseline before issue 16)")
    mpc.add_argument("--neighbor-skin", type=number(0.0, 1.1), nargs="+", default=[None], metavar="CM",
                     help="SimParams.neighbor_skin [cm], one record each; 0: every step searches its neighbours "
                     "afresh in every iteration, the baseline before kept rows; at most the kernel radius, 1.1 (default: "
                     "its default, 0)")
    mpc.add_argument("--step-block", type=integer(0, 1024), nargs="+", default=[0], metavar="BLOCK",
                     help=STEP_BLOCK_HELP)
    mpc.set_defaults(func=_run_mpc)

    profile = sub.add_parser(
        "profile",
        help="where one MPC iteration's time goes, per kernel",
        description="One MPC iteration (the horizon forward and backward) run eagerly with every kernel launch, "
        "memset and scan counted and timed (CUDA activity timers on a GPU); the count is the number of graph nodes "
        "an iteration replays. Configurations as bench mpc.",
    )
    profile.add_argument("--config", choices=("authors", "paper"), nargs="+", default=["authors", "paper"])
    profile.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    profile.add_argument("--repeats", type=integer(1), default=3, help="graph replays timed, and profiled passes averaged (default 3)")
    profile.add_argument("--walls", choices=("sdf", "mesh"), nargs="+", default=["sdf"],
                         help="SimParams.walls, one record each (default sdf)")
    profile.add_argument("--neighbor-skin", type=number(0.0, 1.1), nargs="+", default=[None], metavar="CM",
                         help="SimParams.neighbor_skin [cm], one record each; 0: the search of every step in every "
                         "pass; > 0: a pass that reuses every step's kept rows (default: its default, 0)")
    profile.set_defaults(func=_run_profile)

    start = sub.add_parser(
        "start",
        help="Algorithm 3: batched candidates vs one at a time",
        description="Start-point selection on case1 with N candidates as batched worlds, one at a time, and a single "
        "candidate (the look-ahead is shortened to keep the run short; every iteration runs).",
    )
    start.add_argument("--samples", type=integer(1, 1000), default=10, help="candidates (default 10)")
    start.add_argument("--lookahead", type=integer(1, MAX_STEPS), default=10,
        help="MPC steps per candidate (default 10; paper 100)")
    start.add_argument("--iterations", type=integer(1, 1000), default=21,
        help="MPC iterations per step (default 21)")
    start.add_argument("--horizon", type=integer(1, 1000), default=10, help="MPC horizon (default 10)")
    start.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    start.set_defaults(func=_run_start)

    policy = sub.add_parser(
        "policy",
        help="control steps of whole episodes, per policy (mpc beside mpc-global)",
        description="Median and mean wall time per control step over an episode of each policy from the same filled "
        "cavity (warm-up, then the control steps from the scene's suction start; every MPC iteration runs).",
    )
    policy.add_argument("--policies", nargs="+", default=["mpc", "mpc-global"],
        help="policy names (default mpc mpc-global; ratios are to mpc)")
    _episode_flags(policy, steps=100, steps_help="control steps (default 100)")
    policy.add_argument("--neighbor-skin", type=number(0.0, 1.1), nargs="+", default=[None], metavar="CM",
                        help="SimParams.neighbor_skin [cm], one record per policy and skin (default: its default)")
    policy.add_argument("--step-block", type=integer(0, 1024), nargs="+", default=[0], metavar="BLOCK",
                        help=STEP_BLOCK_HELP)
    policy.set_defaults(func=_run_policy)

    correct = sub.add_parser(
        "correct",
        help="a correction from the camera beside a control step (twin runs)",
        description="Twin runs (the truth with physics the controller does not know, seen through the camera) of "
        "each --modes, a correction every --correct-every control steps: the controller's control step, a "
        "correction's time and its share of k control steps (the target: at most 0.2 at k = 10). One JSON record "
        "per mode as it finishes: control_step_ms (the controller's step: its policy, policy_step_ms, and its own "
        "simulation; the true simulation and its camera are left out, and so is the first step, which compiles), "
        "correction_ms (mean over the corrections in the loop; identification_ms: the adhesion's identification in "
        "it, run identify), share_at_k = correction_ms / (K x control_step_ms) with K = --correct-every, "
        "truth_residual (a fraction of the true blood at t0).",
    )
    _episode_flags(correct, steps=30, steps_help="control steps (default 30; the first, which compiles, is not "
                   "averaged)")
    correct.add_argument("--modes", nargs="+", choices=("masks", "identify"), default=["masks", "identify"],
                         help="twin runs: masks (c), identify (d) (default both)")
    correct.add_argument("--policy", default="mpc", help="the controller's policy (default mpc)")
    correct.add_argument("--correct-every", type=integer(1, MAX_STEPS), default=10, metavar="K",
                         help="control steps between corrections (default 10)")
    correct.set_defaults(func=_run_correct)

    env = sub.add_parser(
        "env",
        help="the Gymnasium environments' step beside the solver's",
        description="SuctionEnv.step beside SolverPBF.step (replayed graph and eager) from the same filled cavity, "
        "and SuctionVectorEnv.step for each number of worlds with its ratio to the first (needs the gym extra).",
    )
    env.add_argument("--scene", default="case1", help="built-in scene or USD path (default case1)")
    env.add_argument("--worlds", type=integer(1, 100_000), nargs="+", default=[1, 64],
        help="vector env sizes; ratios are to the first (default 1 64)")
    env.add_argument("--steps", type=integer(1, MAX_STEPS), default=50, help="steps timed (default 50)")
    env.add_argument("--warmup", type=integer(0, MAX_STEPS), default=200, help="warm-up steps (default 200)")
    env.add_argument("--observation", choices=("image", "particles"), default="image")
    env.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")
    env.set_defaults(func=_run_env)

    peer = sub.add_parser(
        "peer",
        help="forward step beside SPlisHSPlasH's PBF",
        description="SPlisHSPlasH's PBF (pip pysplishsplash, in its own venv) on a dam-break block, then this "
        "project's forward step at the same particle count and iterations, alternating for --rounds rounds, with the "
        "medians and their ratio. The peer runs through a driver script, splishsplash_pbf.py, which is not shipped "
        "with this package: give it with --peer-script (or HEMOSUCTION_PEER_SCRIPT; otherwise a shared/peers/ "
        "folder beside the checkout is searched). Without the script or pysplishsplash the record says 'skipped' "
        "and why.",
    )
    peer.add_argument("--side", type=integer(2, 200), default=13,
        help="peer block side: about (side-1)^3 particles (default 13: 1728)")
    peer.add_argument("--iterations", type=integer(0, 1000), default=3,
        help="pressure iterations a step, both solvers (default 3)")
    peer.add_argument("--threads", type=integer(1, 1024), default=2,
        help="threads of each: the peer's OpenMP threads and ours (pbf.ThreadedStepper; default 2)")
    peer.add_argument("--peer-python", default=None,
        help="python with pysplishsplash (or HEMOSUCTION_PEER_PYTHON; default /tmp/peer/bin/python if it exists, "
             "else this python)")
    peer.add_argument("--peer-script", default=None,
        help="path of splishsplash_pbf.py (or HEMOSUCTION_PEER_SCRIPT; default: shared/peers/ beside the checkout)")
    peer.add_argument("--device", default="cpu", help="Warp device for our side (default cpu)")
    peer.add_argument("--rounds", type=integer(1, 100), default=3,
        help="the peer, then ours, this many times, alternating; medians and each round's figures (default 3)")
    peer.set_defaults(func=_run_peer)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def _episode_flags(sub: argparse.ArgumentParser, *, steps: int, steps_help: str) -> None:
    """The flags of a benchmark that runs episodes: the scene, how long, how hard the MPC works, the device."""
    sub.add_argument("--scene", default="case1", help="built-in scene or USD path (default case1)")
    sub.add_argument("--steps", type=integer(2, MAX_STEPS), default=steps, help=steps_help)
    sub.add_argument("--warmup", type=integer(0, MAX_STEPS), default=200, help="warm-up steps (default 200)")
    sub.add_argument("--horizon", type=integer(1, 1000), default=10, help="MPC horizon (default 10)")
    sub.add_argument("--iterations", type=integer(1, 1000), default=21, help="MPC iterations (default 21)")
    sub.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0")


def _emit_or_skip(make, record: dict) -> None:
    """Print ``make()``'s record, or, for a combination of settings the model refuses (a ``ValueError`` naming the
    setting, e.g. the one-block step with the mesh walls), ``record`` with ``"skipped"``: the reason."""
    from .bench import emit

    try:
        emit(make())
    except ValueError as exc:
        emit({**record, "skipped": str(exc)})


def _run_mpc(args: argparse.Namespace) -> int:
    from .bench import bench_mpc
    from .warp_setup import init_warp

    device = init_warp(args.device)
    for config in args.config:
        for worlds in args.worlds:
            for walls in args.walls:
                for skin in args.neighbor_skin:
                    for block in args.step_block:
                        _emit_or_skip(lambda: bench_mpc(config, device, repeats=args.repeats, worlds=worlds,
                                                        walls=walls, neighbor_skin=skin, step_block=block),
                                      {"benchmark": "mpc", "config": config, "worlds": worlds, "walls": walls,
                                       "neighbor_skin": skin, "step_block": block})
    return 0


def _run_profile(args: argparse.Namespace) -> int:
    from .bench import bench_profile, emit
    from .warp_setup import init_warp

    device = init_warp(args.device)
    for config in args.config:
        for walls in args.walls:
            for skin in args.neighbor_skin:
                emit(bench_profile(config, device, repeats=args.repeats, walls=walls, neighbor_skin=skin))
    return 0


def _run_start(args: argparse.Namespace) -> int:
    from .bench import bench_start, emit
    from .warp_setup import init_warp

    device = init_warp(args.device)
    emit(bench_start(device, samples=args.samples, lookahead=args.lookahead, iterations=args.iterations,
                     horizon=args.horizon))
    return 0


def _run_policy(args: argparse.Namespace) -> int:
    from hemosuction.mpc import POLICY_NAMES

    from .bench import bench_policy, emit
    from .warp_setup import init_warp

    unknown = [p for p in args.policies if p not in POLICY_NAMES and ":" not in p]
    if unknown:
        print(f"hemosuction bench policy: --policies: unknown {', '.join(unknown)}; choose from "
              f"{', '.join(POLICY_NAMES)} or module:Class", file=sys.stderr)
        return 2
    if _scene_problem("policy", args.scene):
        return 2
    from hemosuction.scenes import resolve

    from .experiment import applicable_policies

    device = init_warp(args.device)
    _, why = applicable_policies(resolve(args.scene), args.policies)
    if why:  # a baseline that needs a landmark the scene lacks
        print(f"hemosuction bench policy: --policies: {'; '.join(why.values())}", file=sys.stderr)
        return 2
    for record in bench_policy(device, args.policies, scene=args.scene, steps=args.steps, warmup=args.warmup,
                               horizon=args.horizon, iterations=args.iterations,
                               neighbor_skins=args.neighbor_skin, step_blocks=args.step_block):
        emit(record)
    return 0


def _run_env(args: argparse.Namespace) -> int:
    from .bench import bench_env, emit
    from .warp_setup import init_warp

    try:
        import gymnasium  # noqa: F401
    except ImportError:
        print("hemosuction bench env: needs gymnasium: pip install \"hemosuction[gym]\"", file=sys.stderr)
        return 2
    if _scene_problem("env", args.scene):
        return 2
    device = init_warp(args.device)
    for record in bench_env(device, scene=args.scene, worlds=args.worlds, steps=args.steps, warmup=args.warmup,
                            observation=args.observation):
        emit(record)
    return 0


def _scene_problem(bench: str, scene: str) -> bool:
    """Whether ``--scene`` names no loadable scene (then it said why, on stderr)."""
    from hemosuction.scenes import SceneError, resolve

    try:
        resolve(scene)
    except SceneError as exc:
        print(f"hemosuction bench {bench}: --scene: {exc}", file=sys.stderr)
        return True
    return False


def _run_correct(args: argparse.Namespace) -> int:
    from hemosuction.mpc import POLICY_NAMES

    from .bench import bench_correct, emit
    from .warp_setup import init_warp

    if args.policy not in POLICY_NAMES:
        print(f"hemosuction bench correct: --policy {args.policy!r}: choose from {', '.join(POLICY_NAMES)}",
              file=sys.stderr)
        return 2
    if _scene_problem("correct", args.scene):
        return 2
    if args.correct_every > args.steps:
        print(f"hemosuction bench correct: --correct-every {args.correct_every} is more than --steps "
              f"{args.steps}: no correction would be timed", file=sys.stderr)
        return 2
    device = init_warp(args.device)

    def progress(mode, i, n):
        print(f"hemosuction bench correct: twin run {mode} ({i + 1}/{n}): {args.warmup} warm-up and {args.steps} "
              f"control steps …", file=sys.stderr, flush=True)

    for record in bench_correct(device, scene=args.scene, modes=args.modes, steps=args.steps, warmup=args.warmup,
                                horizon=args.horizon, iterations=args.iterations,
                                correct_every=args.correct_every, policy=args.policy, progress=progress):
        emit(record)
    return 0


def _path_problem(bench: str, flag: str, path: str | None, executable: bool = False) -> bool:
    """Whether a path given with ``flag`` names no file (or, ``executable``, no program); then it said why."""
    import os

    if path is None:
        return False
    why = None
    if not os.path.exists(path):
        why = "no such file"
    elif os.path.isdir(path):
        why = "is a folder, not a file"
    elif executable and not os.access(path, os.X_OK):
        why = "is not an executable program"
    if why:
        print(f"hemosuction bench {bench}: {flag} {path}: {why}", file=sys.stderr)
    return why is not None


def _run_peer(args: argparse.Namespace) -> int:
    from .bench import bench_peer, emit
    from .warp_setup import init_warp

    if (_path_problem("peer", "--peer-python", args.peer_python, executable=True)
            or _path_problem("peer", "--peer-script", args.peer_script)):
        return 2
    device = init_warp(args.device)
    emit(bench_peer(device, side=args.side, iterations=args.iterations, peer_python=args.peer_python,
                    peer_script=args.peer_script, threads=args.threads, rounds=args.rounds))
    return 0


def _run_step(args: argparse.Namespace) -> int:
    from hemosuction.pbf import cpu_threads

    from .bench import bench_step
    from .warp_setup import init_warp

    device = init_warp(args.device)
    threads = cpu_threads() if args.threads is None else args.threads
    for n in args.particles:
        for block in args.step_block:
            _emit_or_skip(lambda: bench_step(n, args.iterations, device, steps=args.steps, horizon=args.horizon,
                                             repeats=args.repeats, order=args.order, step_block=block,
                                             threads=threads),
                          {"benchmark": "step", "particles": n, "iterations": args.iterations, "step_block": block})
    return 0
