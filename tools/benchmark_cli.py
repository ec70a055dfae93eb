"""``hemosuction benchmark``: score policies on a suite of cavities, procedural or your own (``tools.benchmark``).

    hemosuction benchmark run --suite NAME|DIR --policies P,P,… --out DIR [--runs N] [--seed S] [--cavities C,C,…]
                              [--batch B] [--backend pool|ray] [--workers W] [--address ADDR] [--device D]
                              [--preset paper|quick] [--warmup …] [--steps …] [--horizon …] [--iterations …]
                              [--start-samples …] [--lookahead …]
    hemosuction benchmark report DIR

``run`` checks every input before any work (the suite, the cavities, each policy: a project name or an importable
``module:Class``, the backend, ``--out``), opens the journal ``DIR/runs.jsonl`` (a folder made with other settings
is refused), writes the stages ``DIR/cavities/NAME.usda``, runs every (cavity × policy × seed) the journal does not
hold yet, one progress line each, and writes ``summary.json``, ``results.csv``, ``residuals.png``, ``curves.png``
and ``report.md``, then prints the summary tables. Run ``i`` of ``--runs N`` uses seed ``--seed + i``. ``report``
prints the Markdown tables of a folder, rebuilt from its journal.

Exit status 0; 1 when some run failed (the others are kept and scored); 2 for a usage error (a flag, a name, a
folder); 130 when interrupted (Ctrl-C; 143 for SIGTERM: every finished run stays in the journal; the same command goes on).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import presets
from .cli_types import integer, path
from .experiment_cli import (
    _add_run_flags, add_backend_flags, not_ours, other_kind, outside_others, unused_settings_note, workers_note,
)

_PROG = "hemosuction benchmark"


def register(subparsers) -> None:
    """Add the ``benchmark`` subcommand with ``run`` and ``report``."""
    from hemosuction.mpc import POLICY_NAMES

    parser = subparsers.add_parser(
        "benchmark", help="score policies on a suite of procedural cavities: residuals, wins, plots, a report",
        description="Score suction policies on a named suite of procedural cavities. Lengths in cm, "
                    "time in steps of dt = 0.01 s.")
    sub = parser.add_subparsers(dest="benchmark", metavar="ACTION")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    r = sub.add_parser(
        "run", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="run every cavity × policy × seed of a suite (resumable) and score them",
        description=(
            "Run every policy on every cavity of a suite, each from an empty cavity (warm-up, then the policy),\n"
            "with --runs seeds, and score it: residual (blood below y_goal at the end as a fraction of t0's),\n"
            "tau50 / tau90 (steps until 50 % / 90 % is removed), blood left [ml], path length [cm], wall time [s],\n"
            "each as mean ± std over seeds. Per policy: the median and worst residual over the cavities and its\n"
            "wins (cavities where its mean residual is the lowest; a tie is a win for each tied policy). Per\n"
            "cavity: the best residual any policy reached. Each finished run is appended to DIR/runs.jsonl; the\n"
            "same command again skips those, and more cavities, policies or seeds can be added later."),
        epilog=(
            "writes DIR/cavities/NAME.usda, DIR/runs.jsonl (journal), DIR/summary.json, DIR/results.csv,\n"
            "DIR/residuals.png, DIR/curves.png and DIR/report.md\n\n"
            "examples:\n"
            "  hemosuction benchmark run --suite standard --policies all --runs 3 --out out/bench --workers 2\n"
            "  hemosuction benchmark run --suite standard --policies mpc,mymodule:MyPolicy --cavities trough-01 \\\n"
            "      --out out/mine --preset quick\n"
            "  hemosuction benchmark run --suite standard --policies mpc,mpc-global --runs 3 --batch 3 \\\n"
            "      --device cuda:0 --out out/gpu"),
    )
    r.add_argument("--suite", required=True, metavar="NAME|DIR",
                   help="the suite of cavities: a named one, e.g. standard (24 procedural cavities), or a folder of "
                   "your own USD stages (each file a cavity, named by its stem; each is checked before any run, and "
                   "the benchmark folder keeps a flattened copy of what it ran on)")
    r.add_argument("--policies", required=True, metavar="P,…",
                   help=f"comma list of {', '.join(POLICY_NAMES)} (all: these six) and plug-ins module:Class (the "
                        "module importable, e.g. on PYTHONPATH; see mpc.episode.plugin_policies)")
    r.add_argument("--out", type=path, required=True, metavar="DIR", help="output folder (created)")
    r.add_argument("--cavities", default=None, metavar="C,…", help="only these cavities of the suite (default all)")
    r.add_argument("--runs", type=integer(1), default=1, metavar="N", help="seeds per cavity and policy (default 1)")
    add_backend_flags(r, nodes_need="hemosuction installed and DIR on a shared file system")
    r.add_argument("--batch", type=integer(1, 1024), default=1, metavar="B",
                   help="MPC seeds of one cavity simulated together as the worlds of one model (default 1); the "
                        "records are those of the runs alone")
    _add_run_flags(r)
    r.set_defaults(func=_run)

    rep = sub.add_parser(
        "report", help="print the Markdown tables of a benchmark folder",
        description="Print the Markdown tables of a benchmark folder (report.md's), rebuilt from its journal: every "
                    "run finished so far, also of a run that was interrupted.")
    rep.add_argument("dir", type=path, metavar="DIR", help="a folder written by 'hemosuction benchmark run'")
    rep.set_defaults(func=_report)


def _fail(command: str, message: str) -> int:
    print(f"{_PROG} {command}: {message}", file=sys.stderr)
    return 2


def _run(args: argparse.Namespace) -> int:
    """Check the names and the backend, then ``--out`` (a folder made for it goes again if nothing lands there),
    then run; a Ctrl-C or SIGTERM is answered in one line that says how to go on, exit 130 (143 for SIGTERM)."""
    from . import benchmark as bm
    from . import experiment as ex
    from .interrupts import EXIT_INTERRUPTED
    from .outputs import OutputError, OutputPaths

    try:
        cavities = bm.select_cavities(args.suite, None if args.cavities is None else bm.parse_names(args.cavities))
        label = bm.suite_label(args.suite)  # a folder by its name, in the journal and the reports
        suite_folder = Path(args.suite).resolve() if label.endswith("/") else None
        args.suite = label
        policies = bm.parse_policies(args.policies)
    except bm.BenchmarkError as exc:
        return _fail("run", str(exc))
    try:
        ex.check_backend(args.backend, args.address)
    except ex.BackendError as exc:
        return _fail("run", str(exc))
    with OutputPaths() as outputs:
        try:
            outputs.folder("--out", args.out)
            other = other_kind(args.out, bm.KIND)
            if other:
                raise OutputError(f"--out {args.out}: holds a {other}'s files, not a benchmark's; use another folder")
            outside_others("--out", args.out)
            out = Path(args.out).resolve()
            if suite_folder is not None and (out == suite_folder or out in suite_folder.parents):
                where = "is the --suite folder" if out == suite_folder else f"holds the --suite folder {suite_folder}"
                raise OutputError(f"--out {args.out}: {where}; a benchmark's files would lie with the stages, and no "
                                  "stage could then be added to the suite (it would lie in a benchmark's folder): "
                                  "choose a folder outside it")
            not_ours("--out", args.out, "benchmark", [bm.JOURNAL, "runs-config.json", bm.PLAN],
                     [bm.JOURNAL, "runs-config.json", bm.PLAN, *bm.OUTPUTS, bm.CAVITY_FOLDER])
            outputs.files_in("--out", args.out, [bm.JOURNAL, "runs-config.json", bm.PLAN, *bm.OUTPUTS],
                             folders=[bm.CAVITY_FOLDER])
        except OutputError as exc:
            return _fail("run", str(exc))
        try:
            return _run_in(args, cavities, policies)
        except KeyboardInterrupt:
            journal = args.out / bm.JOURNAL
            kept = (f"every finished run is kept in {journal}" if journal.exists() else
                    "no run had finished, so there is no journal yet")
            print(f"{_PROG} run: interrupted; {kept} (run the same command to go on and write the summary)",
                  file=sys.stderr)
            return EXIT_INTERRUPTED


def _run_in(args: argparse.Namespace, cavities: list, policies: list[str]) -> int:
    from hemosuction.scenes import SceneError

    from . import benchmark as bm
    from . import experiment as ex
    from .interrupts import EXIT_INTERRUPTED

    clock = time.perf_counter()
    if args.seed + args.runs - 1 > 2**32 - 1:  # run i of --runs N uses seed + i: the last must be a seed too
        return _fail("run", f"--seed {args.seed} with --runs {args.runs}: the last run's seed, "
                            f"{args.seed + args.runs - 1}, is past the largest, {2**32 - 1}")
    settings = presets.resolve(args.preset, vars(args))
    try:
        device = ex.ensure_warp(args.device).alias
    except SystemExit as exc:
        if not isinstance(exc.code, str):
            raise
        return _fail("run", exc.code.removeprefix("hemosuction: "))
    seeds = [args.seed + r for r in range(args.runs)]
    try:
        plan = bm.plan_benchmark(args.out, suite=args.suite, cavities=cavities, policies=policies, seeds=seeds,
                                 settings=settings, device=device, preset=args.preset)
    except ex.JournalError as exc:
        renamed = "suite: '" in str(exc) and str(args.suite).rstrip("/\\") and Path(args.suite).is_dir()
        return _fail("run", str(exc) + (" (a folder suite is known by its folder's name: the folder may move, "
                                        "under that name)" if renamed else ""))
    except bm.BenchmarkError as exc:
        return _fail("run", str(exc))
    except SceneError as exc:
        return _fail("run", f"a cavity's stage in {args.out / bm.CAVITY_FOLDER} does not load: {exc}")
    journal, todo = plan.journal, plan.todo
    where = ex.where_runs(args.backend, args.address, args.workers, todo)
    n_cav, n_pol = len(plan.cavities), len(policies)
    print(f"{_PROG} run: suite {args.suite}, {n_cav} {'cavity' if n_cav == 1 else 'cavities'} × {n_pol} "
          f"{'policy' if n_pol == 1 else 'policies'} × "
          f"{len(seeds)} seed(s) {seeds[0]}…{seeds[-1]} = {len(plan.specs)} runs, {len(plan.specs) - plan.todo} "
          f"already in {journal.path}; {plan.todo} to run on {where}, device {device}, preset {args.preset}; "
          f"{settings['warmup']} warm-up + {settings['steps']} control steps", flush=True)
    note = presets.describe_differences(settings)
    if note:
        print(f"  {note}")
    if crowded := workers_note(args):
        print(f"  {crowded}")
    if unused := unused_settings_note(args, policies):
        print(f"  note: {unused}")
    for c, why in plan.not_run.items():
        for p, reason in why.items():
            print(f"  not run: {p} on {c} ({reason})")
    for c, warned in plan.warnings.items():
        for w in warned:
            print(f"  warning: {c}: {w}")
    if journal.dropped:
        print(f"  dropped {journal.dropped} incomplete line(s) from {journal.path}")
    volume = bm.particle_volume()
    try:
        progress = bm.run_plan(plan, backend=args.backend, workers=args.workers, address=args.address,
                               batch=args.batch, progress=sys.stderr.isatty(),
                               on_record=lambda *a: print(bm.progress_line(*a, volume=volume), flush=True))
    except KeyboardInterrupt:
        done = len(plan.specs) - plan.todo  # this command's runs (earlier commands' are no part of it)
        now, others = done - (len(plan.specs) - todo), len(journal) - done
        kept = (f"{done} of this command's {len(plan.specs)} runs are finished ({now} of them now) and kept in "
                f"{journal.path}" + (f", beside {others} of other commands" if others else ""))
        print(f"{_PROG} run: interrupted; {kept} (run the same command to go on and write the summary)",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except ex.BackendError as exc:  # Ray did not start or connect after all
        return _fail("run", str(exc))
    names = bm.run_names(plan.specs)
    if progress.failed:
        print(ex.failure_text(progress.failed, names), file=sys.stderr)
    records = list(journal.records.values())  # the whole folder: earlier commands' policies and seeds too
    if not records:
        print(f"{_PROG} run: no run finished; nothing to score", file=sys.stderr)
        return 1
    cavities, policies, seeds = bm.journal_scope(records, args.suite, plan.cavities, plan.policies, plan.seeds)
    summary = bm.benchmark_summary(journal.config, records, cavities=cavities, policies=policies, seeds=seeds,
                                   extra={"preset": args.preset, "not_run": plan.not_run, "warnings": plan.warnings,
                                          "failed": bm.failure_reasons(progress.failed, plan.specs)},
                                   planned={"cavities": plan.cavities, "policies": plan.policies, "seeds": plan.seeds})
    files = bm.write_benchmark(args.out, summary)
    print()
    print(bm.format_report(summary, detail=False))
    print(f"  wrote {', '.join(str(p) for p in files.values())}   ({time.perf_counter() - clock:.1f} s)")
    if progress.failed:
        n = len(progress.failed)
        print(f"{_PROG} run: {n} run{'' if n == 1 else 's'} failed (the reasons above, in summary.json and "
              "report.md); the others are scored; the same command runs the failed ones again", file=sys.stderr)
    return 1 if progress.failed else 0


def _report(args: argparse.Namespace) -> int:
    from . import benchmark as bm

    try:
        summary = bm.load_benchmark(args.dir)
    except bm.BenchmarkError as exc:
        return _fail("report", str(exc))
    sys.stdout.write(bm.format_report(summary))
    return 0


__all__ = ["register"]
