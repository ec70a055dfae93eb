"""``hemosuction experiment``: the paper's experiments (§IV-A).

    hemosuction experiment table --scene case1 --out out/table1 [--runs N] [--policies mpc,…] [--workers W]
                                 [--backend pool|ray] [--address ADDR] …
    hemosuction experiment sweep --out out/sweep [--points all|N|i,j,k] [--runs R] [--workers W]
                                 [--backend pool|ray] [--address ADDR] …
    hemosuction experiment twin --scene case1 --out out/twin [--modes oracle,open,masks,identify] [--runs N]
                                [--correct-every K] [--adhesion A] [--viscosity C] [--bleed-factor F]
                                [--adhesion-prior A0] [--adhesion-trials T] [--metered-suction]
                                [--fill-window W] [--wall-normals cell|smooth] …

Both accept the run flags of ``hemosuction run`` (``--preset``, ``--warmup``, ``--steps``, ``--horizon``,
``--iterations``, ``--start-samples``, ``--lookahead``, ``--seed``, ``--device``); run ``i`` of ``--runs N`` uses
seed ``--seed + i``. Each completed run is appended to a journal in the output folder (``runs.jsonl`` for a table,
``sweep.jsonl`` for a sweep); running the same command again skips what the journal holds, so a killed command
loses only the runs in flight. A folder made with other settings is refused (exit 2).

Outputs: ``table``: ``table.json``, ``table.csv``, ``curves.png`` (see ``experiment.write_table``); ``sweep``:
``sweep.json`` and ``heatmap_path_length.png``, ``heatmap_residual.png``, ``heatmap_tau60.png``; ``twin``:
``twin.json``, ``twin.md`` (``tools.twin``; journal ``twin.jsonl``). Exit status 0; 1
when some run failed (the others are kept); 2 for a usage error; 130 when interrupted (143 by SIGTERM).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import presets
from .cli_types import MAX_STEPS, integer, number, path, with_nearest

_PROG = "hemosuction experiment"
STAGE_CHANGED = (" (scene_content is the fingerprint of the stage --scene names: its bleed, suction, walls or "
                 "landmarks have changed since those runs; score the edited stage in another --out folder)")


def _help(name: str, text: str) -> str:
    paper, quick = presets.PRESETS["paper"][name], presets.PRESETS["quick"][name]
    return f"{text} (" + (f"default {paper}" if paper == quick else f"paper {paper}, quick {quick}") + ")"


def add_backend_flags(p: argparse.ArgumentParser, nodes_need: str = "hemosuction installed") -> None:
    """--workers, --backend, --address: where the runs go (``tools.experiment.execute``); ``nodes_need``: what
    every Ray node needs, as the help says it."""
    from .experiment import BACKENDS

    p.add_argument("--workers", type=integer(1), default=1, metavar="W",
                   help="pool: processes at once (default 1: in this process); ray without --address: CPUs of the "
                        "local Ray instance")
    p.add_argument("--backend", default="pool", choices=BACKENDS,
                   help="pool: a local process pool (default); ray: Ray tasks, one CPU each")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster address for ray.init: auto, HOST:PORT (the head's, 6379 by default) or "
                        f"ray://HOST:10001 (needs \"ray[client]\"); default: a local Ray instance (every node needs "
                        f"{nodes_need})")


def _add_run_flags(parser: argparse.ArgumentParser, scored: bool = True) -> None:
    """The flags of ``hemosuction run`` that set an episode and its optimiser; ``scored``: the command scores its
    runs against the blood at t0, so ``--warmup`` is at least 1 (with none the cavity starts empty)."""
    parser.add_argument("--preset", default="paper", choices=tuple(presets.PRESETS),
                        help="named settings of 'hemosuction run': paper (default) or quick; a flag overrides it")
    g = parser.add_argument_group("episode (steps of dt = 0.01 s)")
    g.add_argument("--warmup", type=integer(1 if scored else 0, MAX_STEPS), metavar="STEPS",
                   help=_help("warmup", "steps with the suction off" + (
                       "; at least 1: the cavity starts empty and every score is relative to the blood at t0"
                       if scored else "")))
    g.add_argument("--steps", type=integer(1, MAX_STEPS), metavar="STEPS", help=_help("steps", "control steps"))
    g = parser.add_argument_group("MPC (Algorithms 2 and 3; ignored by the baselines)")
    g.add_argument("--horizon", type=integer(1, MAX_STEPS), metavar="STEPS",
                   help=_help("horizon", "planning horizon h"))
    g.add_argument("--iterations", type=integer(1), metavar="N",
                   help=_help("iterations", "most gradient iterations per control step; each evaluates a "
                                       "plan and the best is kept, so 1 keeps the warm start (from rest the nozzle "
                                       "holds still)"))
    g.add_argument("--start-samples", type=integer(0), metavar="N",
                   help=_help("start_samples", "start candidates of Algorithm 3; 0: the scene's suction point"))
    g.add_argument("--lookahead", type=integer(1, MAX_STEPS), metavar="STEPS",
                   help=_help("lookahead", "steps each start candidate runs the MPC for"))
    g.add_argument("--seed", type=integer(0, 2**32 - 1), default=0,
                   help="seed of the first run (default 0); run i of --runs uses seed + i")
    parser.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")


def register(subparsers) -> None:
    """Add the ``experiment`` subcommand with ``table``, ``sweep`` and ``twin``."""
    from hemosuction.mpc import POLICY_NAMES

    parser = subparsers.add_parser(
        "experiment", help="the paper's experiments: Tables I-II with the suction curves, the emission-point sweep; "
        "the twin experiment (a cavity seen only through the camera)",
        description="The paper's experiments (§IV-A). Lengths in cm, time in steps of dt = 0.01 s.")
    sub = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    t = sub.add_parser(
        "table", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="Table I / II: MPC and the four baselines on one scene, with the suction curves (Fig. 4)",
        description=(
            "Run the MPC and the handcrafted baselines on one scene and print the paper's table (Table I for\n"
            "case1, Table II for case2): residual (blood left at the end, as a fraction of t0's), tau50 / tau90\n"
            "(steps from t0 until 50 % / 90 % is removed; '–' if never), and the nozzle's path length.\n"
            "A baseline with several flow ends or paths reports their average, '(avg)'. With --runs N every policy\n"
            "runs with N seeds (the baselines are deterministic: their std is 0) and cells read mean ± std;\n"
            "'(k/N)' marks a tau reached by only k seeds (its mean is over those)."),
        epilog=("writes DIR/table.json, DIR/table.csv, DIR/curves.png and the journal DIR/runs.jsonl\n\n"
                "example (about 10 minutes on a 2-core CPU):\n"
                "  hemosuction experiment table --scene case1 --out out/table1"),
    )
    t.add_argument("--scene", default="case1", metavar="NAME|PATH", help="case1 (Table I, default), case2 "
                   "(Table II), or another built-in or USD scene")
    t.add_argument("--out", type=path, required=True, metavar="DIR", help="output folder (created)")
    t.add_argument("--runs", type=integer(1), default=1, metavar="N", help="seeds per policy (default 1)")
    t.add_argument("--policies", default="all", metavar="P,…",
                   help=f"comma list of policies (default: the paper's five, those the scene supports): "
                   f"{', '.join(POLICY_NAMES)}")
    add_backend_flags(t)
    t.add_argument("--batch", type=integer(1, 1024), default=1, metavar="B",
                   help="MPC seeds simulated together as the worlds of one model (default 1). On a GPU a batch of "
                        "8–16 costs little more than one run; the records are those of the runs alone")
    _add_run_flags(t)
    t.set_defaults(func=_table)

    w = sub.add_parser(
        "twin", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="the twin experiment: the controller sees a cavity of unknown physics only through the camera",
        description=(
            "A 'true' simulation of the scene with physics the controller does not know (adhesion to the tissue,\n"
            "XSPH viscosity, a stronger bleed) plays the real cavity; the controller plans on its own simulation\n"
            "(the default physics) and is scored on the truth. Runs: (a) oracle: it is given the true state every\n"
            "step; (b) open: it is given nothing; (c) masks: every K steps it is given a camera frame of the truth\n"
            "(8-bit Beer-Lambert colour) and corrects its simulation toward it; (d) identify: as (c), and it\n"
            "estimates the bleed rate from the blood volume the frames show and the adhesion to the tissue from\n"
            "the frames (its simulation starts from --adhesion-prior; at each correction the last K steps are\n"
            "replayed on a tape and the image loss descended in the adhesion). The camera is the scene's\n"
            "(scenes.scene_camera: the stage's own camera, else straight down over the domain)."),
        epilog=("writes DIR/twin.json, DIR/twin.md (the table, its columns explained under it) and the journal\n"
                "DIR/twin.jsonl (with DIR/twin-config.json, the settings it was made with)\n\n"
                "example (a few minutes on a 2-core CPU):\n"
                "  hemosuction experiment twin --scene case1 --out out/twin --preset quick"),
    )
    w.add_argument("--scene", default="case1", metavar="NAME|PATH", help="a built-in or USD scene (default case1)")
    w.add_argument("--out", type=path, required=True, metavar="DIR", help="output folder (created)")
    w.add_argument("--runs", type=integer(1), default=3, metavar="N", help="seeds per mode (default 3)")
    w.add_argument("--modes", default="oracle,open,masks,identify", metavar="M,…",
                   help="comma list of runs (default oracle,open,masks,identify): oracle, the true state every "
                        "step; open, no correction; masks, corrected from camera frames every K steps; identify, "
                        "that and the bleed rate and adhesion identified; and two diagnostics: oracle-k, the true state "
                        "only at t0 and every K steps, as often as a correction; known, corrected as masks with the "
                        "truth's physics and bleed known (what a perfect identification would give)")
    w.add_argument("--policy", default="mpc", metavar="NAME", help=f"the controller (default mpc): "
                   f"{', '.join(POLICY_NAMES)}, or a plug-in module:Class (README)")
    w.add_argument("--shared-start", action="store_true",
                   help="every mode of a seed starts where that seed's oracle run started (Algorithm 3 on the true "
                        "state at t0), so the runs differ only in what the controller knows during the control loop "
                        "(policy mpc; the oracle runs first; a folder is made with or without it)")
    g = w.add_argument_group("the truth and the correction")
    g.add_argument("--correct-every", type=integer(1, MAX_STEPS), default=10, metavar="K",
                   help="control steps between two corrections (default 10)")
    g.add_argument("--adhesion", type=number(0.0, 3000.0), default=1500.0, metavar="CM/S2",
                   help="the truth's adhesion to the tissue [cm/s^2] (default 1500)")
    g.add_argument("--viscosity", type=number(0.0, 1.0), default=0.05, metavar="C",
                   help="the truth's XSPH viscosity (default 0.05)")
    g.add_argument("--bleed-factor", type=number(0.1, 10.0), default=1.5, metavar="F",
                   help="the truth bleeds F times the scene's rate (default 1.5)")
    g.add_argument("--adhesion-prior", type=number(0.0, 3000.0), default=500.0, metavar="CM/S2",
                   help="run identify: the adhesion the controller's simulation starts from and identifies "
                        "[cm/s^2], 0 or 50-3000 (default 500; 0: the adhesion is not identified)")
    g.add_argument("--adhesion-trials", type=integer(0, 20), default=3, metavar="T",
                   help="run identify: replays of the adhesion's descent per correction after the first, each a "
                        "forward and backward pass over K steps (default 3)")
    g.add_argument("--metered-suction", action="store_true",
                   help="run identify: the suction line is metered (what the truth's nozzle lifted between two "
                        "frames is known, as a canister's scale or a flow sensor would tell it), and the bleed "
                        "rate's balance counts it instead of the controller's prediction")
    g.add_argument("--fill-window", type=integer(0, MAX_STEPS), default=0, metavar="W",
                   help="run identify: the camera watches the last W steps of the warm-up, the cavity filling with "
                        "the suction off, and the bleed rate starts from that balance, which has no suction in it "
                        "(default 0: not watched; fewer than the warm-up's steps)")
    g.add_argument("--wall-normals", choices=("cell", "smooth"), default="cell",
                   help="the walls' normals in both simulations (SimParams.wall_normals): smooth gives the "
                        "adhesion's gradient through the walls right, which run identify descends (default cell, "
                        "the tables' physics)")
    _add_run_flags(w)
    w.set_defaults(func=_twin)

    s = sub.add_parser(
        "sweep", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="Fig. 5: the MPC with the bleed at each wall emitter of the cavity; heatmaps",
        description=(
            "Run the MPC on the built-in cavity with the bleed at each chosen wall emitter (92 along the 8 straight\n"
            "wall segments, 0.2 cm off the wall, jetting along its inward normal at 5 cm/s, the ten beside a corner\n"
            "with rows 0.65–0.95 cm across instead of 1 so that no blood starts past the corner wall's middle; the\n"
            "paper used 76 of them × 5 runs), and draw heatmaps over the cavity of the nozzle's x–z path length,\n"
            "the residual and tau60 (steps until 60 % is removed). Each record (point, seed) is appended to DIR/sweep.jsonl as it\n"
            "completes; the same command again skips what is there."),
        epilog=("--points: 'all' (default); N (N points spread evenly around the cavity); or indices and ranges,\n"
                "e.g. '0,5,10-12' (one index alone: '7,').\n\n"
                "writes DIR/sweep.jsonl (journal), DIR/sweep.json (this command's records and a per-point\n"
                "summary) and DIR/heatmap_path_length.png, DIR/heatmap_residual.png, DIR/heatmap_tau60.png\n\n"
                "examples:\n"
                "  hemosuction experiment sweep --out out/sweep --points 8 --preset quick --workers 2\n"
                "  hemosuction experiment sweep --out out/sweep --points all --device cuda:0 --batch 16\n"
                "  hemosuction experiment sweep --out out/sweep --runs 5 --backend ray --address head:6379"),
    )
    s.add_argument("--out", type=path, required=True, metavar="DIR", help="output folder (created)")
    s.add_argument("--points", default="all", metavar="all|N|i,j,k", help="which wall emitters (default all)")
    s.add_argument("--runs", type=integer(1), default=1, metavar="R", help="seeds per point (default 1)")
    add_backend_flags(s)
    s.add_argument("--batch", type=integer(1, 1024), default=1, metavar="B",
                   help="runs (points and seeds) simulated together as the worlds of one model (default 1). On a "
                        "GPU a batch of 8–16 costs little more than one run; the records are those of the runs alone")
    _add_run_flags(s)
    s.set_defaults(func=_sweep)


def _fail(command: str, message: str) -> int:
    print(f"{_PROG} {command}: {message}", file=sys.stderr)
    return 2


def _setup(command: str, args):
    """Settings and the Warp device alias, or an exit status."""
    last = args.seed + getattr(args, "runs", 1) - 1
    if last > 2**32 - 1:  # run i of --runs N uses seed + i: the last must be a seed too
        return None, _fail(command, f"--seed {args.seed} with --runs {args.runs}: the last run's seed, {last}, is "
                                    f"past the largest, {2**32 - 1}")
    settings = presets.resolve(args.preset, vars(args))
    from .experiment import ensure_warp

    try:
        device = ensure_warp(args.device)
    except SystemExit as exc:
        if not isinstance(exc.code, str):
            raise
        return None, _fail(command, exc.code.removeprefix("hemosuction: "))
    return settings, device.alias


def unused_settings_note(args, policies) -> str | None:
    """A note naming the MPC flags given (not the preset's) that a plugged-in policy among ``policies`` is not
    handed (its constructor names no ``mpc``, ``start_samples`` or ``lookahead``): they do not change it."""
    from hemosuction.mpc.episode import PolicyError, SETTING_ARGUMENTS, plugin_settings

    given = [k for k in SETTING_ARGUMENTS if getattr(args, k, None) is not None]
    notes = []
    for spec in (p for p in policies if ":" in p):
        try:
            unused = [k for k in given if k not in plugin_settings(spec)]
        except PolicyError:  # refused elsewhere, with its reason
            continue
        if unused:
            keywords = list(dict.fromkeys(SETTING_ARGUMENTS[k] for k in unused))
            names = f"no {keywords[0]}" if len(keywords) == 1 else f"none of {', '.join(keywords)}"
            notes.append(f"{', '.join(presets.flag(k) for k in unused)} do{'es' if len(unused) == 1 else ''} not "
                         f"change {spec}: its constructor names {names}, so it is not handed "
                         f"{'it' if len(unused) == 1 else 'them'}")
    return "; ".join(notes) if notes else None


def workers_note(args) -> str | None:
    """A note when a local pool is asked for more processes than this machine has cores (each run is one
    process; beyond the cores they only compete: 64 on 2 cores took 33 s against 5 s one after another)."""
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if args.backend == "pool" and args.workers > cores:
        return (f"note: --workers {args.workers} is more than the {cores} core(s) this process may use: beyond "
                f"{cores} the runs only compete for them")
    return None


def _scene_ref(text: str) -> str:
    """A built-in name as given, a file as an absolute path (pool workers and Ray tasks resolve it again)."""
    from hemosuction.scenes import builtin_names

    if text in builtin_names() and not Path(text).is_file():
        return text
    return str(Path(text).resolve())


def _print_failures(failed: dict) -> None:
    from . import experiment as ex

    if failed:
        print(ex.failure_text(failed), file=sys.stderr)


def _finished_runs(journal: Path) -> int:
    """The records in a journal file (0 where there is none)."""
    try:
        return sum(1 for line in journal.read_text(encoding="utf-8").splitlines() if line.strip())
    except OSError:
        return 0


def _kept(n: int, journal: Path, writes: str) -> str:
    """What an interrupted command says it kept: ``n`` finished runs in ``journal``, or none."""
    if not n:
        return "no run had finished (run the same command to start again)"
    return f"{n} finished run{'' if n == 1 else 's'} kept in {journal} (run the same command to go on and write {writes})"


FOLDER_KINDS = {"runs-config.json": None, "sweep-config.json": "sweep", "twin-config.json": "twin",
                "plan.json": "benchmark", "render.json": "render"}
"""The file that marks a folder as an experiment's or a render's (None: the kind is the file's own ``kind``, table or
benchmark)."""


def other_kind(folder: Path, kind: str) -> str | None:
    """The kind of experiment (table, sweep, twin, benchmark) or render whose files ``folder`` holds, if not
    ``kind``."""
    import json

    for name, marks in FOLDER_KINDS.items():
        path = Path(folder) / name
        if not path.is_file():
            continue
        if marks is None:
            try:
                marks = json.loads(path.read_text(encoding="utf-8")).get("kind")
            except (OSError, ValueError, AttributeError):
                continue
        if marks and marks != kind:
            return marks
    return None


def enclosing_kind(path) -> tuple[str, Path] | None:
    """The kind of experiment, benchmark or render whose folder holds ``path`` (a file or a folder) at any depth,
    links followed, and that folder; None if none does. An output there could replace one of its files or be taken
    for one (``--usd BENCH/cavities/A.usda`` replaced a benchmark's copy of a cavity)."""
    try:
        above = Path(path).resolve().parents
    except (OSError, RuntimeError):
        return None
    for folder in above:
        kind = other_kind(folder, "")
        if kind is not None:
            return kind, folder
    return None


def outside_others(flag: str, path) -> None:
    """``OutputError`` if ``path`` lies in an experiment's, a benchmark's or a render's folder (``enclosing_kind``):
    every command's outputs keep out of them."""
    from .outputs import OutputError

    inside = enclosing_kind(path)
    if inside is not None:
        raise OutputError(f"{flag} {path}: lies in a {inside[0]}'s folder ({inside[1]}), whose files it could replace "
                          "or be taken for; write it elsewhere")


def not_ours(flag: str, folder, kind: str, marks, outputs) -> None:
    """``OutputError`` if ``folder`` holds files that no ``kind`` wrote: entries other than its ``outputs`` (names of
    files and folders; hidden ones aside) and none of its ``marks`` (the journal and config it writes first, so a
    folder it began and that a user then added a note to goes on). Else its outputs would lie among a user's own
    files (``--out`` at one's code) and could replace one of the same name."""
    from .outputs import OutputError

    folder = Path(folder)
    if not folder.is_dir() or any((folder / m).exists() for m in marks):
        return
    ours = set(outputs)
    foreign = sorted(p.name for p in folder.iterdir() if not p.name.startswith(".") and p.name not in ours)
    if foreign:
        shown = ", ".join(foreign[:3]) + (f", … ({len(foreign)} in all)" if len(foreign) > 3 else "")
        raise OutputError(f"{flag} {folder}: holds files that no {kind} wrote ({shown}); a {kind} writes its journal, "
                          "results and plots there: name a new or empty folder")


def _in_folder(command: str, args: argparse.Namespace, body, writes: str, journal: str, files=()) -> int:
    """``body(args)`` with ``--out`` checked first (a folder made for it goes again if nothing lands there; a
    folder of another kind of experiment is refused; ``journal``, its config and ``files`` must be writable there)
    and a Ctrl-C or SIGTERM outside the runs' own handling (which reports the journal, ``journal`` in ``--out``)
    answered in one line, exit 130 (143 for SIGTERM)."""
    from .interrupts import EXIT_INTERRUPTED
    from .outputs import OutputError, OutputPaths

    with OutputPaths() as outputs:
        try:
            outputs.folder("--out", args.out)
            other = other_kind(args.out, command)
            if other:
                raise OutputError(f"--out {args.out}: holds a {other}'s files, not a {command}'s; use another folder")
            outside_others("--out", args.out)
            stem = Path(journal).stem
            not_ours("--out", args.out, command, [journal, f"{stem}-config.json"],
                     [journal, f"{stem}-config.json", *files])
            outputs.files_in("--out", args.out, [journal, f"{stem}-config.json", *files])
        except OutputError as exc:
            return _fail(command, str(exc))
        try:
            return body(args)
        except KeyboardInterrupt:
            path = Path(args.out) / journal
            print(f"{_PROG} {command}: interrupted; {_kept(_finished_runs(path), path, writes)}", file=sys.stderr)
            return EXIT_INTERRUPTED


def _table(args: argparse.Namespace) -> int:
    return _in_folder("table", args, _table_in, "the table", "runs.jsonl", ("table.json", "table.csv", "curves.png"))


def _table_in(args: argparse.Namespace) -> int:
    from hemosuction.mpc import PAPER_POLICIES, POLICY_NAMES
    from hemosuction.scenes import SceneError, resolve

    from . import experiment as ex

    clock = time.perf_counter()
    try:
        ex.check_backend(args.backend, args.address)
    except ex.BackendError as exc:
        return _fail("table", str(exc))
    settings, device = _setup("table", args)
    if settings is None:
        return device
    try:
        scene = resolve(args.scene)
    except SceneError as exc:
        return _fail("table", str(exc))
    if args.policies == "all":
        wanted = list(PAPER_POLICIES)
    else:
        wanted = [p.strip() for p in args.policies.split(",") if p.strip()]
        unknown = [p for p in wanted if p not in POLICY_NAMES]
        if unknown or not wanted:
            return _fail("table", f"--policies: unknown {with_nearest(unknown, POLICY_NAMES) or '(none given)'}; "
                         f"choose from {', '.join(POLICY_NAMES)}")
    policies, not_run = ex.applicable_policies(scene, wanted)
    if args.policies != "all" and not_run:
        return _fail("table", "; ".join(not_run.values()))
    ref = _scene_ref(args.scene)
    try:
        journal = ex.Journal(args.out / "runs.jsonl", ex.journal_config("table", ref, settings, device,
                                                                        ex.scene_content(scene)),
                             check=ex.run_record_problem)
    except ex.JournalError as exc:
        return _fail("table", str(exc) + (STAGE_CHANGED if "scene_content" in str(exc) else ""))
    seeds = [args.seed + r for r in range(args.runs)]
    specs = ex.table_specs(ref, policies, settings, seeds, device)

    where = ex.where_runs(args.backend, args.address, args.workers, sum(s.key not in journal for s in specs))
    print(f"{_PROG} table: scene {scene.name}, {len(policies)} {'policy' if len(policies) == 1 else 'policies'} × "
          f"{len(seeds)} seed(s) {seeds[0]}…{seeds[-1]} on {where}, device {device}, preset {args.preset}; "
          f"{settings['warmup']} warm-up + "
          f"{settings['steps']} control steps", flush=True)
    note = presets.describe_differences(settings)
    if note:
        print(f"  {note}")
    if crowded := workers_note(args):
        print(f"  {crowded}")
    for p, why in not_run.items():
        print(f"  not run: {p} ({why})")
    seeded = [p for p in policies if p in ("mpc", "mpc-global")]
    if len(seeds) > 1 and (settings["start_samples"] == 0 or not seeded):
        print("  note: the seed drives only Algorithm 3's start sampling, so with --start-samples 0 (or for a "
              "baseline) every seed gives the same run, and the ± over seeds is 0")
    done = sum(s.key in journal for s in specs)
    if done:
        print(f"  {done} of {len(specs)} runs already in {journal.path} (skipped; delete the folder to rerun)")
    if journal.dropped:
        print(f"  dropped {journal.dropped} incomplete line(s) from {journal.path}")
    try:
        progress = ex.run_journaled(journal, specs, backend=args.backend, workers=args.workers,
                                    address=args.address, progress=sys.stderr.isatty(),
                                    on_record=lambda *a: print(ex.report_line(*a), flush=True), batch=args.batch)
    except KeyboardInterrupt:
        print(f"{_PROG} table: interrupted; {_kept(len(journal), journal.path, 'the table')}", file=sys.stderr)
        return 130
    except ex.BackendError as exc:  # Ray did not start or connect after all
        return _fail("table", str(exc))
    _print_failures(progress.failed)
    records = [journal.records[s.key] for s in specs if s.key in journal]
    have = [p for p in policies if any(r["policy"] == p for r in records)]
    if not have:
        return 1
    title = f"{scene.name}: " + (f"{len(seeds)} seeds, mean ± std" if len(seeds) > 1 else f"seed {seeds[0]}")
    table = ex.write_table(args.out, scene=scene.name, settings=settings, seeds=seeds, records=records,
                           policies=have, device=device, skipped_policies=not_run,
                           extra={"preset": args.preset, "failed": sorted(progress.failed)})
    print()
    print(ex.format_table(table["policies"], title))
    print()
    over = sorted({r["policy"] for r in records if r["residual"] is not None and r["residual"] > 1.0})
    if over:
        print(f"  note: a residual above 100 % ({', '.join(over)}) means more blood lies below y_goal at the end than "
              "when suction started: the bleed added blood faster than the suction removed it")
    lost = sum(r["lost_particles"] for r in records)
    if lost:
        print(f"  warning: {lost} particles were lost to non-finite steps (see runs.jsonl)")
    print(f"  wrote {args.out / 'table.json'}, {args.out / 'table.csv'}, {args.out / 'curves.png'}   "
          f"({time.perf_counter() - clock:.1f} s)")
    return 1 if progress.failed else 0


def _sweep(args: argparse.Namespace) -> int:
    from .experiment import HEATMAPS

    return _in_folder("sweep", args, _sweep_in, "the heatmaps", "sweep.jsonl",
                      ("sweep.json", *(name for _, name, _ in HEATMAPS)))


def _sweep_in(args: argparse.Namespace) -> int:
    from hemosuction.scenes import wall_emitters

    from . import experiment as ex

    clock = time.perf_counter()
    try:
        points = ex.parse_points(args.points, len(wall_emitters()))
    except ValueError as exc:
        return _fail("sweep", str(exc))
    try:
        ex.check_backend(args.backend, args.address)
    except ex.BackendError as exc:
        return _fail("sweep", str(exc))
    settings, device = _setup("sweep", args)
    if settings is None:
        return device
    try:
        journal = ex.Journal(args.out / "sweep.jsonl", ex.journal_config("sweep", ex.SWEEP_SCENE, settings, device),
                             check=ex.run_record_problem)
    except ex.JournalError as exc:
        return _fail("sweep", str(exc))
    specs = ex.sweep_specs(points, args.runs, settings, args.seed, device)
    todo = sum(s.key not in journal for s in specs)
    where = ex.where_runs(args.backend, args.address, args.workers, todo)
    print(f"{_PROG} sweep: MPC at {len(points)} wall emitter(s) × {args.runs} seed(s) = {len(specs)} runs, "
          f"{len(specs) - todo} already in {journal.path}; {todo} to run on {where}, device {device}, preset "
          f"{args.preset}; {settings['warmup']} warm-up + {settings['steps']} control steps", flush=True)
    note = presets.describe_differences(settings)
    if note:
        print(f"  {note}")
    if crowded := workers_note(args):
        print(f"  {crowded}")
    if journal.dropped:
        print(f"  dropped {journal.dropped} incomplete line(s) from {journal.path}")
    interrupted = False
    progress = ex.Progress()
    try:
        progress = ex.run_journaled(journal, specs, backend=args.backend, workers=args.workers,
                                    address=args.address, progress=sys.stderr.isatty(),
                                    on_record=lambda *a: print(ex.report_line(*a), flush=True), batch=args.batch)
    except KeyboardInterrupt:
        interrupted = True
    except ex.BackendError as exc:  # Ray did not start or connect after all
        return _fail("sweep", str(exc))
    _print_failures(progress.failed)
    missing = sum(s.key not in journal for s in specs)
    have = len(specs) - missing  # this command's runs in the journal: what its files show
    others = len(journal) - have
    if have:
        # Those of an interrupted or partly failed sweep say so: "complete" false, and how many runs are missing.
        ex.write_sweep(args.out, journal, specs=specs, extra={"preset": args.preset, "complete": missing == 0,
                                                              "missing_runs": missing})
        print(f"  wrote {args.out / 'sweep.json'} ({have} record{'' if have == 1 else 's'} of this command's points "
              "and seeds" + (f"; {missing} of its {len(specs)} runs still missing" if missing else "")
              + (f"; {others} other record{'' if others == 1 else 's'} of the journal, of other points or seeds, "
                 "left out" if others else "") + ") and "
              + ", ".join(str(args.out / name) for _, name, _ in ex.HEATMAPS)
              + f"   ({time.perf_counter() - clock:.1f} s)")
    if interrupted:
        print(f"{_PROG} sweep: interrupted; "
              + (f"{have} of this command's runs finished and kept in {journal.path}, the heatmaps above drawn "
                 "from them (run the same command to go on and draw them in full)"
                 if have else "none of this command's runs had finished (run the same command to start again)"),
              file=sys.stderr)
        return 130
    return 1 if progress.failed else 0


def _twin(args: argparse.Namespace) -> int:
    return _in_folder("twin", args, _twin_in, "the twin table", "twin.jsonl", ("twin.json", "twin.md"))


def _twin_in(args: argparse.Namespace) -> int:
    from hemosuction.mpc import EpisodeSettings
    from hemosuction.mpc.twin import TWIN_MODES, TwinSettings, run_twin, twin_record
    from hemosuction.scenes import SceneError, resolve, scene_camera

    from . import experiment as ex
    from . import twin as tw

    clock = time.perf_counter()
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = [m for m in modes if m not in TWIN_MODES]
    if unknown or not modes:
        return _fail("twin", f"--modes: unknown {with_nearest(unknown, TWIN_MODES) or '(none given)'}; choose from "
                     f"{', '.join(TWIN_MODES)}")
    twice = sorted({m for m in modes if modes.count(m) > 1})
    if twice:  # each would run (and count) twice under one key
        return _fail("twin", f"--modes: {', '.join(twice)} given more than once")
    if args.metered_suction and "identify" not in modes and not (args.out / "twin.jsonl").is_file():
        return _fail("twin", "--metered-suction is for run identify (its bleed rate's balance); add identify to "
                             "--modes, or leave the flag out")
    if args.fill_window and "identify" not in modes and not (args.out / "twin.jsonl").is_file():
        return _fail("twin", "--fill-window is for run identify (its bleed rate's first balance); add identify to "
                             "--modes, or leave the flag out")
    from hemosuction.mpc.episode import check_policy

    try:
        check_policy(args.policy, "--policy")
    except ValueError as exc:
        return _fail("twin", str(exc))
    if args.shared_start and args.policy != "mpc":
        return _fail("twin", f"--shared-start is for --policy mpc (Algorithm 2 from the oracle's start), not "
                             f"{args.policy!r}")
    settings, device = _setup("twin", args)
    if settings is None:
        return device
    try:
        scene = resolve(args.scene)
    except SceneError as exc:
        return _fail("twin", str(exc))
    _, why = ex.applicable_policies(scene, [args.policy])
    if why:  # a baseline that needs a landmark the scene lacks: before the folder and its config are written
        return _fail("twin", f"--policy: {why[args.policy]}")
    try:
        twin = TwinSettings(adhesion=args.adhesion, xsph_viscosity=args.viscosity, bleed_factor=args.bleed_factor,
                            correct_every=args.correct_every, adhesion_prior=args.adhesion_prior,
                            adhesion_trials=args.adhesion_trials, wall_normals=args.wall_normals,
                            metered_suction=args.metered_suction, fill_window=args.fill_window)
    except ValueError as exc:
        return _fail("twin", str(exc).replace("TwinSettings.adhesion_prior", "--adhesion-prior"))
    from hemosuction.mpc.twin import fill_note, fill_visibility_note, fill_window_problem

    if problem := fill_window_problem(twin.fill_window, settings["warmup"]):  # before the folder is made
        return _fail("twin", problem)
    camera = scene_camera(scene)
    camera_info = {"fx": camera.fx, "fy": camera.fy, "width": camera.width, "height": camera.height,
                   "pose": camera.pose.tolist()}
    config = tw.twin_config(_scene_ref(args.scene), settings, device, twin, args.policy, camera_info,
                            ex.scene_content(scene))
    def no_oracle(seed: int) -> int:
        return _fail("twin", f"--shared-start: the oracle's run of seed {seed} chooses its start; add oracle to --modes")

    if args.shared_start:  # only then, so that folders made before the flag existed still resume
        config["shared_start"] = True
        if "oracle" not in modes and not (args.out / "twin.jsonl").is_file():  # refused before the folder is made
            return no_oracle(args.seed)
    try:
        journal = tw.open_journal(args.out, config)
    except ex.JournalError as exc:
        text = str(exc)
        if "scene_content" in text:
            text += STAGE_CHANGED
        elif "shared_start" in text:
            text += (" (--shared-start: on there, off now)" if "True there" in text else
                     " (--shared-start: off there, on now)")
        elif "twin.fill_window" in text or "twin.metered_suction" in text:  # a setting of run identify's alone
            text += ("; runs of other modes join such a folder with its --fill-window / --metered-suction given as "
                     "there")
        return _fail("twin", text)
    seeds = [args.seed + r for r in range(args.runs)]
    todo = [(m, s) for s in seeds for m in modes if tw.run_key(m, s) not in journal]
    if args.shared_start:  # each seed's oracle first: it chooses the start the seed's other modes are given
        todo.sort(key=lambda ms: (ms[1], ms[0] != "oracle"))
        lacking = [s for s in seeds if "oracle" not in modes and tw.run_key("oracle", s) not in journal]
        if lacking:
            return no_oracle(lacking[0])
    print(f"{_PROG} twin: scene {scene.name}, policy {args.policy}, {len(modes)} mode(s) × {len(seeds)} seed(s), "
          f"{len(todo)} to run ({len(modes) * len(seeds) - len(todo)} in {journal.path}), device {device}, preset "
          f"{args.preset}; truth: adhesion {twin.adhesion:g} cm/s^2, viscosity {twin.xsph_viscosity:g}, bleed x"
          f"{twin.bleed_factor:g}; correction every {twin.correct_every} steps; camera {camera.width}x{camera.height}",
          flush=True)
    note = presets.describe_differences(settings)
    if note:
        print(f"  {note}")
    if unused := unused_settings_note(args, [args.policy]):
        print(f"  note: {unused}")
    if twin.metered_suction:
        print("  run identify: the suction is metered (the truth's lifted volume enters the bleed rate's balance)"
              + ("" if "identify" in modes else "; no identify run is asked for, so it changes nothing"))
    if twin.fill_window:
        if "identify" in modes and (note := fill_note(scene.emitter, twin.fill_window, settings["warmup"])):
            print(f"  warning: {note}")
        print(f"  run identify: the camera watches the fill's last {twin.fill_window} steps before t0 (the bleed "
              "rate's first balance, the suction off)"
              + ("" if "identify" in modes else "; no identify run is asked for, so it changes nothing"))
    if args.shared_start and settings["start_samples"] == 0:
        print("  note: with --start-samples 0 every mode starts at the scene's suction start anyway, so --shared-start "
              "changes nothing")
    if len(seeds) > 1 and (settings["start_samples"] == 0 or args.policy not in ("mpc", "mpc-global")):
        print("  note: the seed drives only Algorithm 3's start sampling, so with --start-samples 0 or a baseline "
              "policy every seed gives the same run")
    if journal.dropped:
        print(f"  dropped {journal.dropped} incomplete line(s) from {journal.path}")
    for i, (mode, seed) in enumerate(todo):
        episode = EpisodeSettings.from_dict({**settings, "seed": seed})
        start = journal.records[tw.run_key("oracle", seed)]["start"] if args.shared_start and mode != "oracle" \
            else None
        try:
            result = run_twin(scene, mode, episode, twin, policy=args.policy, camera=camera, device=device,
                              start=start)
        except ValueError as exc:
            return _fail("twin", f"{mode} seed {seed}: {exc}")
        record = {"key": tw.run_key(mode, seed), "seed": seed, **twin_record(result)}
        journal.append(record)
        tau = ", ".join(f"{k} {'–' if record[k] is None else record[k]}" for k in ("tau50", "tau90"))
        rate = f", bleed rate {result.rate_estimates[-1]:.2f} (true {result.true_rate:g})" if result.rate_estimates \
            else ""
        if result.adhesion_estimates:
            rate += f", adhesion {result.adhesion_estimates[-1]:.0f} cm/s^2 (true {result.true_adhesion:g})"
        print(f"  [{i + 1}/{len(todo)}] {mode} seed {seed}: residual {record['residual'] * 100:.1f} %, {tau}{rate}",
              flush=True)
        fill = result.fill
        if "skipped" in fill or "bounded" in fill or fill.get("truth_bleed_ended"):  # as hemosuction run warns
            print("    warning: the fill " + (f"was not watched ({fill['skipped']})" if "skipped" in fill else (
                f"balance gives {fill['bounded']:.2f} particles a step, held at the bound {fill['rate']:.2f}"
                if "bounded" in fill else f"gives {fill['rate']:.2f} particles a step"))
                + ("; the truth's bleed had emitted all its particles by t0" if fill.get("truth_bleed_ended") else ""),
                flush=True)
        if note := fill_visibility_note(fill):
            print(f"    warning: {note}", flush=True)
    # The table covers every mode the journal holds for these seeds, not only those asked for now (a re-run with
    # fewer modes rewrote it without the others' rows).
    shown = [m for m in TWIN_MODES if m in modes or any(tw.run_key(m, s) in journal for s in seeds)]
    records = [journal.records[tw.run_key(m, s)] for s in seeds for m in shown if tw.run_key(m, s) in journal]
    if len(shown) > len(modes):
        counts = {m: sum(tw.run_key(m, s) in journal for s in seeds) for m in shown}
        print(f"  the table also has {', '.join(m for m in shown if m not in modes)}: runs of these seeds in the "
              "journal" + ("" if len(set(counts.values())) == 1 else " (seeds per mode: " + ", ".join(
                  f"{m} {n}" for m, n in counts.items()) + f" of {len(seeds)}; each row is the mean over its own)"))
    table = tw.write_twin(args.out, scene=scene.name, config=config, records=records, modes=shown)
    print()
    print(table["table"])
    print()
    print(f"  wrote {args.out / 'twin.json'}, {args.out / 'twin.md'}   ({time.perf_counter() - clock:.1f} s)")
    return 0


__all__ = ["register"]
