"""``hemosuction bench``: benchmarks that print JSON (one object per line) and never judge the time."""

from __future__ import annotations

import argparse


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
    step.add_argument("--particles", type=int, nargs="+", default=[1728], help="particle counts (default 1728)")
    step.add_argument("--iterations", type=int, default=3, help="solver iterations per step (default 3)")
    step.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    step.add_argument("--steps", type=int, default=30, help="forward steps timed (default 30)")
    step.add_argument("--horizon", type=int, default=5, help="steps per taped forward+backward (default 5)")
    step.add_argument("--repeats", type=int, default=5, help="taped forward+backward repeats (default 5)")
    step.set_defaults(func=_run_step)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def _positive(name: str, value: int) -> None:
    if value < 1:
        raise SystemExit(f"hemosuction bench: {name} must be >= 1, got {value}")


def _run_step(args: argparse.Namespace) -> int:
    from .bench import bench_step, emit
    from .warp_setup import init_warp

    for n in args.particles:
        _positive("--particles", n)
    _positive("--steps", args.steps)
    _positive("--horizon", args.horizon)
    _positive("--repeats", args.repeats)
    if args.iterations < 0:
        raise SystemExit(f"hemosuction bench: --iterations must be >= 0, got {args.iterations}")
    device = init_warp(args.device)
    for n in args.particles:
        emit(bench_step(n, args.iterations, device, steps=args.steps, horizon=args.horizon, repeats=args.repeats))
    return 0
