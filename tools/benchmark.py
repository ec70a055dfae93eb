"""The scored benchmark (issue 15): every cavity of a suite (procedural, or a folder of stages) × every policy × every
seed, scored.

A benchmark is made of the experiments' unit of work (``tools.experiment``): each (cavity, policy, seed) is a
``RunSpec`` whose scene is the cavity's stage ``OUT/cavities/NAME.usda`` (written once from its
``scenes.procedural.CavitySpec``, or flattened from a folder suite's own stage, ``StageCavity``; a stage already there
is kept, since the journal's runs ran on it, and a folder suite's stage edited since is refused), run by
``experiment.run_spec`` from an empty cavity (the warm-up, the policy's start, the control steps) through
``experiment.execute`` (in this process, a process pool or Ray; MPC seeds of one cavity optionally batched as the
worlds of one model), its record appended to the journal ``OUT/runs.jsonl`` (``experiment.Journal``) as it
completes. A re-run with the same settings skips what the journal holds; a folder made with other settings
(episode and MPC settings, suite, device, the cavity generator's version) is refused. More cavities, policies or
seeds may be added to a folder later: only the new runs run, and the files score the command's own selection.

Policies are the project's (``mpc.POLICY_NAMES``) or plugged in from Python as ``module:Class``
(``mpc.episode.plugin_policies``); ``parse_policies`` checks every name before anything runs.

Scores, per cavity and policy, each as mean, sample standard deviation (ddof 1) and count over the seeds
(``experiment.summarize``; a τ over the seeds that reached it):

- ``residual``: f at the end, the blood below y_goal as a fraction of the blood there at t0 (above 1 when the
  bleed added more than the suction removed);
- ``tau50``, ``tau90``: control steps (dt = 0.01 s) from t0 until half / 90 % of it is removed (None: never);
- ``blood_left_ml``: the blood below y_goal at the end [ml = cm³]: particles there × the rest spacing³
  (0.7613³ cm³, ``pbf.SimParams.rest_spacing``), i.e. ``remaining[-1] · blood_at_t0 · spacing³``;
- ``path_length``: the nozzle's path over the control steps [cm];
- ``wall_time``: seconds of the run's warm-up, start selection and control (a batch's shared by its runs).

Per policy (``summarize_benchmark``): the median, mean and worst (largest) of its per-cavity mean residuals, and its
**wins**: the cavities where its mean residual is the lowest of all policies run there. Ties (means within
``TIE_TOLERANCE``) count as a win for **each** tied policy; ``shared_wins`` says how many of its wins were tied. A
cavity with runs still to do (an interrupted benchmark) is nobody's win until they are done.
Per cavity: the best mean residual any policy reached (and which), and the best single run (policy, seed), so that
progress on a cavity is visible.

Files (``write_benchmark``; every one written atomically through ``tools.outputs`` / ``plots``): ``runs.jsonl`` and
``runs-config.json`` (the journal), ``plan.json`` (the command's selection, written before its runs),
``summary.json`` (selection, settings, every score, the curves),
``results.csv`` (a row per cavity and policy), ``residuals.png`` (per-cavity mean residual of each policy, grouped
bars with the seeds' std), ``curves.png`` (f(t) per cavity, a small panel each, a line per policy) and
``report.md`` (``format_report``: the Markdown tables). ``load_benchmark(DIR)`` rebuilds the summary from a
folder's journal (``hemosuction benchmark report``).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import experiment as ex
from .outputs import atomic_path, write_csv, write_json

JOURNAL = "runs.jsonl"
"""The journal's file name in the output folder (its config: ``runs-config.json``)."""
CAVITY_FOLDER = "cavities"
"""Sub-folder of the output folder that holds the cavities' stages, ``NAME.usda``."""
OUTPUTS = ("summary.json", "results.csv", "residuals.png", "curves.png", "report.md")
"""What ``write_benchmark`` writes into the output folder (besides the journal)."""
KIND = "benchmark"
PLAN = "plan.json"
"""The last command's selection (cavities, policies, seeds), written before its runs start."""
"""The journal config's ``kind``: how a benchmark folder is told from an experiment's."""
FORMAT = 1
"""Version of the journal config's layout."""
CELL_METRICS = ("residual", "tau50", "tau90", "blood_left_ml", "path_length", "wall_time")
"""Scores of a run and of a (cavity, policy) cell (module docstring)."""
WALL_KEYS = ("warmup", "start_selection", "control")
"""Parts of a record's ``wall_time`` [s] that add up to a run's wall time, the policy's own (``batch`` is a count,
not a time; ``setup``, loading the stage and building the model with its wall grid, in records since 2026-12-18, is
paid by whichever run of a cavity a process makes first, so it is summed apart: ``setup_seconds``)."""
TIE_TOLERANCE = 1e-9
"""Mean residuals closer than this (a fraction) tie for a cavity's win."""


class BenchmarkError(ValueError):
    """Bad input to a benchmark (a suite, cavity or policy name; a folder without a benchmark); the message names
    the flag or the folder."""


# ------------------------------------------------------------------------------------------------- selection

STAGE_SUFFIXES = (".usda", ".usd", ".usdc", ".usdz")
"""The files a folder suite takes as its cavities."""


@dataclass(frozen=True)
class StageCavity:
    """A cavity of a folder suite (``--suite DIR``): a user's own USD stage, scored as it stands."""

    name: str
    """The file's stem."""
    source: Path
    """The stage [absolute path]."""

    def flattened(self) -> str:
        """The stage with its sublayers and references composed into one layer, as text (what the benchmark runs)."""
        from pxr import Usd

        layer = Usd.Stage.Open(str(self.source)).Flatten()
        layer.documentation = f"hemosuction benchmark: the cavity {self.name}, its stage flattened"  # not its path
        return layer.ExportToString()

    def write(self, folder: str | os.PathLike) -> Path:
        """``folder/NAME.usda``: the stage flattened (so the benchmark folder holds what its runs ran on)."""
        path = Path(folder) / f"{self.name}.usda"
        with atomic_path(path) as tmp:
            tmp.write_text(self.flattened(), encoding="utf-8")
        return path


def suite_label(suite: str) -> str:
    """How the journal and the reports name ``--suite``: a named suite as it is, a folder by its name and a slash
    (``mine/``): the stages' content, checked cavity by cavity (``write_cavities``), is what ties a benchmark folder
    to them, so the folder may move."""
    from hemosuction.scenes.procedural import SUITES

    return suite if suite in SUITES or not Path(suite).is_dir() else Path(suite).resolve().name + "/"


def folder_cavities(folder: str | os.PathLike, names: list[str] | None = None) -> list[StageCavity]:
    """The stages of a folder suite (``STAGE_SUFFIXES``, any case; hidden files and subfolders left out), by name,
    each loaded and checked first; ``BenchmarkError`` naming every file that does not load (``scenes.SceneError``),
    is not a readable file (a broken link), or shares its name with another, or a folder without stages. ``names``
    (``--cavities``): only those stages are loaded and checked (an unknown name is refused, listing the folder's), so
    that a broken stage elsewhere in the folder does not stop a run of the others."""
    from hemosuction.scenes import SceneError, load

    folder = Path(folder)
    entries = sorted(p for p in folder.iterdir() if p.suffix.lower() in STAGE_SUFFIXES and not p.name.startswith("."))
    if not entries:
        raise BenchmarkError(f"--suite {folder}: the folder holds no USD stage ({', '.join(STAGE_SUFFIXES)})")
    if names is not None:
        known = sorted({p.stem for p in entries})
        unknown = [n for n in names if n not in known]
        if unknown or not names:
            raise BenchmarkError(f"--cavities: {'unknown ' + ', '.join(unknown) if unknown else 'none given'}; suite "
                                 f"{str(folder)!r} has {', '.join(known)}")
        entries = [p for p in entries if p.stem in names]
    files = [p for p in entries if p.is_file()]
    problems = [f"{p}: not a readable file (a broken link?)" for p in entries if not p.is_file() and not p.is_dir()]
    seen: dict[str, Path] = {}
    for f in files:
        if f.stem in seen:
            problems.append(f"{seen[f.stem].name} and {f.name} would be the same cavity {f.stem!r}; rename one")
        seen.setdefault(f.stem, f)
    for f in files:
        try:
            load(f)
        except SceneError as exc:
            text = str(exc)
            if "--allow-composition-errors" in text:  # a flag of hemosuction run, not of the benchmark
                text = text.split("\n(USD could not compose")[0] + ("\n(USD could not compose the stage as written; "
                                                                    "the benchmark scores only stages that do)")
            problems.append(text)
    if problems:
        raise BenchmarkError(f"--suite {folder}: {len(problems)} problem{'s' if len(problems) > 1 else ''}:\n  "
                             + "\n  ".join(problems))
    return [StageCavity(name=f.stem, source=f.resolve()) for f in files]


def select_cavities(suite: str, names: list[str] | None = None) -> list:
    """The cavities of ``suite``: the ``CavitySpec``s of a named suite (``scenes.procedural.SUITES``) in its order,
    or a folder's stages (``folder_cavities``) by name; all of them or those in ``names``. An unknown suite or
    cavity raises ``BenchmarkError`` naming the flag and listing the choices."""
    from hemosuction.scenes.procedural import SUITES

    if suite in SUITES:
        specs = list(SUITES[suite])
    elif Path(suite).is_dir():
        specs = folder_cavities(suite, names)  # only the stages asked for are loaded
    elif Path(suite).exists():
        raise BenchmarkError(f"--suite {suite}: a file, not a folder; give the folder that holds your stages (each "
                             "file a cavity), or a named suite")
    else:
        raise BenchmarkError(f"--suite: no suite {suite!r} and no such folder; suites: {', '.join(SUITES)}, or a "
                             "folder of USD stages")
    if names is None:
        return specs
    known = [s.name for s in specs]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise BenchmarkError(f"--cavities: {'unknown ' + ', '.join(unknown) if unknown else 'none given'}; suite "
                             f"{suite!r} has {', '.join(known)}")
    return [s for s in specs if s.name in names]


def parse_names(text: str) -> list[str]:
    """A comma list, stripped, without empty items or repeats, in its order."""
    out: list[str] = []
    for part in (p.strip() for p in text.split(",")):
        if part and part not in out:
            out.append(part)
    return out


def check_plugin(name: str) -> None:
    """Check that policy ``name``, a project's or a plug-in ``module:Class``, can be made
    (``mpc.episode.check_policy``). Raises ``BenchmarkError``."""
    from hemosuction.mpc.episode import check_policy

    try:
        check_policy(name, "--policies")
    except ValueError as exc:
        raise BenchmarkError(str(exc)) from None


def parse_policies(text: str) -> list[str]:
    """``--policies``: a comma list of ``mpc.POLICY_NAMES`` names, ``all`` (every one of them) and plug-ins
    ``module:Class``, each checked (``check_plugin``); raises ``BenchmarkError`` naming the first bad one."""
    from hemosuction.mpc import POLICY_NAMES

    names = []
    for name in parse_names(text):  # "all" stands for the project's policies, also inside a list
        for one in (POLICY_NAMES if name == "all" else [name]):
            if one not in names:
                names.append(one)
    if not names:
        raise BenchmarkError(f"--policies: none given; choose from {', '.join(POLICY_NAMES)} or a plug-in "
                             "module:Class")
    for name in names:
        check_plugin(name)  # a project policy by its name (with the nearest one for a typo), or a plug-in
    return names


# ------------------------------------------------------------------------------------------------------ plan

def journal_config(suite: str, settings: dict, device: str) -> dict:
    """What every run of a benchmark folder shares: the suite, its generator's version, the settings, the device,
    the physics."""
    from hemosuction.scenes.procedural import GENERATOR_VERSION

    from hemosuction.scenes.procedural import SUITES

    return {"kind": KIND, "suite": suite, "generator": GENERATOR_VERSION if suite in SUITES else None,
            "settings": {k: settings[k] for k in sorted(settings)}, "device": device, "sim": ex.physics_config(),
            "format": FORMAT}


def cavity_name(record_or_spec) -> str:
    """The cavity of a record or ``RunSpec``: the stem of its stage's file name (the first part of its key)."""
    key = record_or_spec["key"] if isinstance(record_or_spec, dict) else record_or_spec.key
    return Path(key.split("/", 1)[0]).stem


def write_cavities(folder: str | os.PathLike, cavities: list, records=()) -> dict[str, Path]:
    """``folder/cavities/NAME.usda`` for each ``CavitySpec`` (absolute paths, by name), written atomically
    (``CavitySpec.write``) unless already there: a stage that runs of ``records`` (the journal's) ran on is kept as
    it is, and one that none ran on (a command stopped or failed before its first run) is written anew."""
    where = Path(folder) / CAVITY_FOLDER
    scored = {cavity_name(r) for r in records}
    stale = set()
    for spec in cavities:  # a folder suite's stage edited since the runs: refused before anything is written
        path = where / f"{spec.name}.usda"
        if isinstance(spec, StageCavity) and path.is_file() and path.read_text(encoding="utf-8") != spec.flattened():
            if spec.name not in scored:
                stale.add(spec.name)
                continue
            raise BenchmarkError(f"--suite: {spec.source} has changed since the runs in {folder} (they ran on "
                                 f"{path}); score it in a new --out folder, or as a new cavity (a new file stem)")
    where.mkdir(parents=True, exist_ok=True)
    paths = {}
    for spec in cavities:
        path = where / f"{spec.name}.usda"
        if not path.is_file() or spec.name in stale:
            spec.write(where)
        paths[spec.name] = path.resolve()
    return paths


@dataclass
class Plan:
    """A benchmark ready to run: its folder, selection, journal, stages and runs."""

    folder: Path
    suite: str
    cavities: list[str]
    """Cavity names, in the suite's order."""
    policies: list[str]
    seeds: list[int]
    settings: dict
    """``tools.presets`` settings (steps of dt = 0.01 s, counts)."""
    device: str
    """Warp device alias."""
    journal: ex.Journal
    paths: dict = field(default_factory=dict)
    """Cavity name → its stage [absolute path]."""
    not_run: dict = field(default_factory=dict)
    """Cavity → {policy: why it cannot run there} (a baseline without its landmark)."""
    warnings: dict = field(default_factory=dict)
    """Cavity → its stage's load warnings (``Scene.warnings``: an attribute not read, a tissue of an odd size, …)."""
    specs: list = field(default_factory=list)
    """The runs (``RunSpec``), cavity by cavity, policy by policy, seed by seed."""

    @property
    def todo(self) -> int:
        """Runs the journal does not hold yet."""
        return sum(s.key not in self.journal for s in self.specs)


def plan_benchmark(folder: str | os.PathLike, *, suite: str, cavities: list, policies: list[str], seeds: list[int],
                   settings: dict, device: str, preset: str | None = None) -> Plan:
    """Open the folder's journal (``experiment.JournalError`` if it was made with other settings; before anything is
    written), write the missing stages (``write_cavities``), find where each policy can run
    (``experiment.applicable_policies``) and list the runs. ``cavities``: ``CavitySpec``s (``select_cavities``);
    ``device``: a Warp alias (``experiment.ensure_warp(...).alias``); ``preset``: the named settings the command
    started from, for the report."""
    from hemosuction.scenes import resolve

    folder = Path(folder)
    journal = ex.Journal(folder / JOURNAL, journal_config(suite, settings, device), check=ex.run_record_problem)
    paths = write_cavities(folder, cavities, journal.records.values())
    plan = Plan(folder=folder, suite=suite, cavities=[c.name for c in cavities], policies=list(policies),
                seeds=[int(s) for s in seeds], settings=dict(settings), device=device, journal=journal, paths=paths)
    sources = {c.name: c.source for c in cavities if isinstance(c, StageCavity)}
    for name in plan.cavities:
        scene = resolve(str(paths[name]))
        if scene.warnings:  # a folder suite's: said of the user's stage, not of the copy it ran on
            copy = str(paths[name])
            plan.warnings[name] = [w.replace(copy, str(sources[name])) if name in sources else w
                                   for w in scene.warnings]
        ok, why = ex.applicable_policies(scene, plan.policies)
        if why:
            plan.not_run[name] = why
        plan.specs += [ex.RunSpec(scene=str(paths[name]), policy=p, settings=dict(settings), seed=s, device=device)
                       for p in ok for s in plan.seeds]
    # The command's selection, for a report of a folder interrupted before its first summary (``load_benchmark``).
    write_json(folder / PLAN, {"kind": KIND, "cavities": plan.cavities, "policies": plan.policies,
                               "seeds": plan.seeds, "not_run": plan.not_run, "warnings": plan.warnings,
                               **({"preset": preset} if preset is not None else {})})
    return plan


def run_plan(plan: Plan, *, backend: str = "pool", workers: int = 1, address: str | None = None, batch: int = 1,
             on_record=None, progress: bool = False) -> ex.Progress:
    """Run what the journal does not hold (``experiment.run_journaled``; the arguments as ``experiment.execute``)."""
    return ex.run_journaled(plan.journal, plan.specs, backend=backend, workers=workers, address=address,
                            on_record=on_record, progress=progress, batch=batch)


# ------------------------------------------------------------------------------------------------------ scores

def particle_volume() -> float:
    """Blood per particle [cm³ = ml]: the rest spacing³ of the solver's default parameters (0.7613³)."""
    from hemosuction.pbf import SimParams

    return float(SimParams().rest_spacing) ** 3


def run_scores(record: dict, volume: float) -> dict:
    """A record's scores (``CELL_METRICS``); ``volume``: blood per particle [cm³]."""
    wall = record["wall_time"]
    return {
        "residual": record["residual"],
        "tau50": record["tau50"],
        "tau90": record["tau90"],
        "blood_left_ml": float(record["remaining"][-1]) * int(record["blood_at_t0"]) * volume,
        "path_length": record["path_length"],
        "wall_time": float(sum(float(wall.get(k, 0.0)) for k in WALL_KEYS)),
    }


def _cell(runs: list[dict], volume: float) -> dict:
    scores = [run_scores(r, volume) for r in runs]
    curves = np.array([r["remaining"] for r in runs], dtype=float)
    return {
        "runs": len(runs),
        "seeds": [r["seed"] for r in runs],
        "variants": len(runs[0]["variants"]),
        **{m: ex.summarize([s[m] for s in scores]) for m in CELL_METRICS},
        "remaining": curves.mean(axis=0).tolist(),
        "per_seed": [{"seed": r["seed"], **s} for r, s in zip(runs, scores)],
    }


def summarize_benchmark(records: list[dict], cavities: list[str], policies: list[str], *,
                        seeds: list[int] | None = None, volume: float | None = None,
                        unfinished=()) -> dict:
    """Scores of the records of the given cavities and policies (and seeds, if given), in those orders:

    ``{"cavities": {cavity: {"policies": {policy: cell}, "best": best}}, "policies": {policy: totals}}``, where a
    cell holds per score (``CELL_METRICS``) ``{"mean", "std", "reached", "n"}``, the run count, the seeds, the
    variant count, the mean curve f(t) (``remaining``) and ``per_seed``; ``best`` the lowest mean residual there
    (``residual``, the ``policies`` reaching it) and the best single run (``run``: residual, policy, seed, and ``tied``: the other runs as low); totals
    the ``median_residual``, ``mean_residual``, ``worst_residual`` (and ``worst_cavity``) over the cavities it ran
    on, ``wins`` (ties counted for each tied policy), ``shared_wins`` (how many of those were tied), ``won`` (those
    cavities), ``label``, ``cavities``, ``runs``, ``wall_time`` (its runs' seconds, summed) and ``runs_in_tissue``
    (its runs whose tip went into the tissue: ``steps_in_tissue`` > 0). A policy without any record is left out of
    the totals. ``volume``: blood per particle [cm³] (default ``particle_volume()``). ``unfinished``: cavities with
    runs still due (an interrupted benchmark): their best stands, but is no policy's win (``best["unfinished"]``):
    the one policy run there so far would win it."""
    volume = particle_volume() if volume is None else float(volume)
    wanted = set(seeds) if seeds is not None else None
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in records:
        if wanted is None or r["seed"] in wanted:
            groups.setdefault((cavity_name(r), r["policy"]), []).append(r)
    out_cavities: dict[str, dict] = {}
    for c in cavities:
        cells = {p: _cell(sorted(groups[c, p], key=lambda r: r["seed"]), volume)
                 for p in policies if (c, p) in groups}
        means = {p: cell["residual"]["mean"] for p, cell in cells.items() if cell["residual"]["mean"] is not None}
        best: dict = {"residual": None, "policies": [], "run": None}
        if means:
            low = min(means.values())
            best["residual"] = low
            best["policies"] = [p for p, m in means.items() if m - low <= TIE_TOLERANCE]
            runs = [(s["residual"], p, s["seed"]) for p, cell in cells.items() for s in cell["per_seed"]
                    if s["residual"] is not None]
            r, p, s = min(runs, key=lambda t: t[0])
            tied = [{"policy": q, "seed": t} for v, q, t in runs if v - r <= TIE_TOLERANCE and (q, t) != (p, s)]
            best["run"] = {"residual": r, "policy": p, "seed": s, "tied": tied}
        if c in set(unfinished):
            best["unfinished"] = True
        out_cavities[c] = {"policies": cells, "best": best}
    totals = {}
    for p in policies:
        per = {c: d["policies"][p]["residual"]["mean"] for c, d in out_cavities.items()
               if p in d["policies"] and d["policies"][p]["residual"]["mean"] is not None}
        cells = [d["policies"][p] for d in out_cavities.values() if p in d["policies"]]
        if not cells:
            continue
        wins = [c for c, d in out_cavities.items() if p in d["best"]["policies"] and not d["best"].get("unfinished")]
        worst = max(per, key=per.get) if per else None
        totals[p] = {
            "label": ex.POLICY_LABELS.get(p, p),
            "cavities": len(per),
            "runs": sum(cell["runs"] for cell in cells),
            "median_residual": float(np.median(list(per.values()))) if per else None,
            "mean_residual": float(np.mean(list(per.values()))) if per else None,
            "worst_residual": per[worst] if worst is not None else None,
            "worst_cavity": worst,
            "wins": len(wins),
            "shared_wins": sum(len(out_cavities[c]["best"]["policies"]) > 1 for c in wins),
            "won": wins,
            "wall_time": float(sum(s["wall_time"] for cell in cells for s in cell["per_seed"])),
            "runs_in_tissue": sum(int(r.get("steps_in_tissue", 0) > 0)
                                  for c in cavities for r in groups.get((c, p), [])),
        }
    return {"cavities": out_cavities, "policies": totals}


def benchmark_summary(config: dict, records: list[dict], *, cavities: list[str], policies: list[str],
                      seeds: list[int], extra: dict | None = None, planned: dict | None = None) -> dict:
    """What ``summary.json`` holds: the journal's config (suite, generator, settings, device), the selection, the
    settings that are not the paper's, how the scores are made (``notes``), the scores (``summarize_benchmark``),
    the runs not in the journal (``missing``: failed or not run yet) and ``extra`` (e.g. the preset).

    ``planned``: the last command's selection (``cavities``, ``policies``, ``seeds``; ``plan.json``): its runs are
    the ones due (``missing`` lists those not in the journal); without a plan (a folder from before plans were
    kept) a policy is due the seeds it was run with anywhere in the folder, and one with no run yet every seed.
    Records at seeds outside ``seeds`` are not scored; ``outside`` counts them (``runs``, ``seeds``)."""
    from . import presets

    settings = config["settings"]
    volume = particle_volume()
    have = {(cavity_name(r), r["policy"], r["seed"]) for r in records}
    run_seeds = {p: {r["seed"] for r in records if r["policy"] == p} for p in policies}
    plan_cavities, plan_policies = set((planned or {}).get("cavities", ())), set((planned or {}).get("policies", ()))
    plan_seeds = set((planned or {}).get("seeds", ()))

    def due(c: str, p: str) -> list[int]:
        if planned:  # what the last command asked for, no more (an earlier command's other seeds are not due)
            return sorted(plan_seeds) if c in plan_cavities and p in plan_policies else []
        return sorted(run_seeds[p] or seeds)

    outside = [r for r in records if r["seed"] not in set(seeds)]

    not_run = (extra or {}).get("not_run", {})
    missing = [f"{c}/{p}/seed={s}" for c in cavities for p in policies for s in due(c, p)
               if (c, p, s) not in have and p not in not_run.get(c, {})]
    failed = set((extra or {}).get("failed") or {})  # a run that failed is the policy's loss, not one still to do
    unfinished = sorted({m.split("/")[0] for m in missing if m not in failed}, key=list(cavities).index)
    scores = summarize_benchmark(records, cavities, policies, seeds=seeds, volume=volume, unfinished=unfinished)
    scored = {(c, p) for c, p, s in have if s in set(seeds)}
    unselected = [f"{c}/{p}" for c in cavities for p in policies  # an empty cell that no command asked for
                  if (c, p) not in scored and not due(c, p) and p not in not_run.get(c, {})]
    return {
        **{k: config[k] for k in ("kind", "suite", "generator", "settings", "device")},
        "not_paper_settings": {k: {"value": v, "paper": p} for k, (v, p) in presets.differences(settings).items()},
        "cavities": list(cavities),
        "policies": list(policies),
        "seeds": list(seeds),
        "date": time.strftime("%Y-%m-%d"),
        "particle_volume_ml": volume,
        "notes": {
            "std": "sample standard deviation over seeds (ddof 1); a tau's mean and std are over the seeds that "
                   "reached it ('reached' of 'n')",
            "residual": "blood below y_goal at the end as a fraction of that at t0 (above 1: the bleed added more "
                        "than the suction removed)",
            "blood_left_ml": "particles below y_goal at the end x rest spacing^3 [cm^3 = ml]",
            "wins": "cavities where the policy's mean residual is the lowest; a tie (within "
                    f"{TIE_TOLERANCE:g}) counts as a win for each tied policy ('shared_wins' of them)",
            "wall_time": "seconds of warm-up, start selection and control per run (a batch's shared by its runs)",
            "setup_seconds": "seconds the scored runs spent loading their cavities and building the models with "
                             "their wall grids, in all (paid by a process's first run of each cavity; not in "
                             "wall_time)",
        },
        "setup_seconds": float(sum(float(r["wall_time"].get("setup", 0.0)) for r in records
                                   if r["seed"] in set(seeds))),
        **(extra or {}),
        "missing": missing,
        "unselected": unselected,
        "outside": {"runs": len(outside), "seeds": sorted({r["seed"] for r in outside})},
        "results": scores["cavities"],
        "totals": scores["policies"],
        "repeats_one_run": repeats_one_run(records, policies, seeds),
    }


def repeats_one_run(records: list[dict], policies, seeds) -> list[str]:
    """The policies whose runs at several seeds are one run repeated on every cavity: the same start, nozzle path
    and remaining-blood curve (a seed changes only Algorithm 3's draw and what a plug-in draws from ``seeds``)."""
    runs: dict = {}
    selected = set(seeds)
    for r in records:
        if r["seed"] in selected:
            what = json.dumps([r.get("start"), r.get("nozzle_path"), r.get("remaining"), r.get("variants")])
            runs.setdefault((cavity_name(r), r["policy"]), []).append(what)
    out = []
    for p in policies:
        cells = [v for (c, q), v in runs.items() if q == p and len(v) > 1]
        if cells and all(len(set(v)) == 1 for v in cells):
            out.append(p)
    return out


# ------------------------------------------------------------------------------------------------------ report

def _pct(value) -> str:
    return "–" if value is None else f"{100 * value:.1f} %"


def stat_text(stats: dict, metric: str) -> str:
    """A cell's score as printed: residual in % (``52.4 ± 1.3 %``), τ's in steps (``'(k/N)'`` when only k of N
    seeds reached it, "–" when none did), ml, cm and s with two decimals; "± std" with several seeds."""
    from .experiment import stat_cell

    return stat_cell(metric, stats["mean"], stats["std"], stats["reached"], stats["n"])


def _tied(run: dict) -> str:
    """The runs that tie the best one, after it: the other policies by name, and how many runs in all."""
    tied = run.get("tied") or []  # journals summarised before ties were kept have none
    if not tied:
        return ""
    others = sorted({t["policy"] for t in tied} - {run["policy"]})
    return f"; {len(tied)} more tied" + (f", also {', '.join(others)}" if others else "")


def _table(head: list[str], rows: list[list[str]], align: str) -> list[str]:
    rule = ["---" if a == "l" else "---:" for a in align]
    return ["| " + " | ".join(r) + " |" for r in [head, rule, *rows]]


def _settings_line(summary: dict) -> str:
    from .presets import SETTINGS

    s, diff = summary["settings"], summary.get("not_paper_settings") or {}
    text = ", ".join(f"{k} {s[k]}" + (f" (paper {diff[k]['paper']})" if k in diff else "")
                     for k in [*SETTINGS, *sorted(set(s) - set(SETTINGS))] if k in s)
    return text + ("" if diff else " (the paper's)")


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def format_report(summary: dict, *, detail: bool = True) -> str:
    """The benchmark as Markdown: a title with the selection and settings; per policy its median, mean and worst
    residual and wins; a row per cavity with each policy's mean residual (± std over seeds; the cavity's lowest in
    bold) and the best any policy reached; with ``detail`` a row per cavity and policy with every score."""
    cavities, policies = summary["cavities"], list(summary["policies"])
    results, totals = summary["results"], summary["totals"]
    scored = [p for p in policies if p in totals]
    seeds = summary["seeds"]
    lines = [f"# Benchmark `{summary['suite']}`: {_count(len(cavities), 'cavity', 'cavities')} × "
             f"{_count(len(summary['policies']), 'policy', 'policies')} × "
             f"{len(seeds)} seed(s)", "",
             f"- seeds {', '.join(map(str, seeds))}; device {summary['device']}"
             + (f"; preset {summary['preset']}" if summary.get("preset") else ""),
             f"- settings (steps of dt = 0.01 s): {_settings_line(summary)}",
             "- residual: blood below y_goal at the end as a fraction of that at t0, mean ± sample std over seeds",
             "- wins: cavities where a policy's mean residual is the lowest; a tie counts as a win for each tied "
             "policy", ""]
    failed = summary.get("failed") or {}
    if isinstance(failed, dict) and failed:
        lines += [f"Failed when last run: {len(failed)} run(s), not scored:"]
        lines += [f"- {key}: {reason}" for key, reason in list(failed.items())[:10]]
        lines += ([f"- … and {len(failed) - 10} more (summary.json)"] if len(failed) > 10 else []) + [""]
    missing = [k for k in summary.get("missing") or [] if k not in failed]
    if missing:
        lines += [f"Not in the journal (not run yet{', or failed earlier' if not failed else ''}): {len(missing)} "
                  "run(s): " + ", ".join(missing[:10]) + (" …" if len(missing) > 10 else ""), ""]
    if summary.get("cut_short"):
        lines += ["The journal's last line was cut short (a run killed while writing it): not counted; the next "
                  "`benchmark run` drops it and makes that run again.", ""]
    unselected = summary.get("unselected") or []
    if unselected:
        lines += [f"Never selected (empty cells: no command asked for them): {len(unselected)} pair(s): "
                  + ", ".join(unselected[:10]) + (" …" if len(unselected) > 10 else "")
                  + "; run them with --cavities and --policies, at this selection's seeds", ""]
    outside = summary.get("outside") or {}
    if outside.get("runs"):
        lines += [f"Not scored here: {_count(outside['runs'], 'run', 'runs')} in the journal at "
                  f"{_count(len(outside['seeds']), 'seed', 'seeds')} outside this selection "
                  f"({', '.join(map(str, outside['seeds']))}; an earlier command's): the cells are over this "
                  "selection's seeds; select those with --seed and --runs to score them", ""]
    not_run = summary.get("not_run") or {}
    for c, why in not_run.items():
        lines.append(f"Not run on {c}: " + "; ".join(f"`{p}` ({w})" for p, w in why.items()))
    if not_run:
        lines.append("")
    warned = summary.get("warnings") or {}
    if warned:
        lines += ["Warnings of the cavities' stages when they loaded (the runs used the stages as they load):"]
        lines += [f"- {c}: {w}" for c, ws in warned.items() for w in ws] + [""]
    unfinished = [c for c in cavities if results[c]["best"].get("unfinished")]
    if unfinished:
        with_runs = sum(results[c]["best"]["residual"] is not None for c in unfinished)
        marked = ("" if not with_runs else " (its best so far is marked *)" if with_runs == len(unfinished) else
                  f" (the best so far on the {with_runs} of them with runs is marked *; the others have none yet)")
        lines += [f"No win counted yet on {_count(len(unfinished), 'cavity', 'cavities')} with runs still to do: "
                  + ", ".join(unfinished[:10]) + (" …" if len(unfinished) > 10 else "") + marked, ""]
    lines += ["## Per policy", ""]
    rows = []
    for p in policies:
        if p not in scored:  # selected, and no run of it is in the journal yet
            rows.append([f"`{p}`", "–", "–", "–", "–", "0", "0", "–"])
            continue
        t = totals[p]
        worst = "–" if t["worst_cavity"] is None else f"{_pct(t['worst_residual'])} ({t['worst_cavity']})"
        wins = f"{t['wins']}" + (f" ({t['shared_wins']} shared)" if t["shared_wins"] else "")
        rows.append([f"`{p}`", _pct(t["median_residual"]), _pct(t["mean_residual"]), worst, wins,
                     f"{t['cavities']}", f"{t['runs']}", f"{t['wall_time']:.1f}"])
    lines += _table(["policy", "median residual", "mean residual", "worst residual", "wins", "cavities", "runs",
                     "wall time, all runs [s]"], rows, "lrrrrrrr")
    repeated = [p for p in summary.get("repeats_one_run") or [] if p in scored]  # none in folders before it
    if repeated:
        lines += ["", "Every run of " + ", ".join(f"`{p}`" for p in repeated) + " came out the same at each seed, on "
                  "every cavity (the same start, path and curve: ± 0.0): a seed changes only Algorithm 3's draw of start candidates (`mpc`, "
                  "`mpc-global`; not with `--start-samples 0`) and what a plug-in draws from its `seeds`, and these "
                  "draw nothing from it."]
    if summary.get("setup_seconds"):  # folders from before 2026-12-18 have none recorded
        lines += ["", f"Besides: {summary['setup_seconds']:.1f} s loading the cavities and building their wall grids "
                      "(paid by the first run of each cavity in each process, so left out of the policies' times)."]
    inside = {p: totals[p].get("runs_in_tissue", 0) for p in scored if totals[p].get("runs_in_tissue", 0)}
    if inside:
        lines += ["", "The nozzle tip went more than 0.1 cm into the tissue (where it reaches above the tool box's "
                  "top) in " + ", ".join(f"{n} run(s) of `{p}`" for p, n in inside.items()) + "."]
    lines += ["", "## Residual per cavity", ""]
    rows = []
    for c in cavities:
        cell_row = [c]
        best = results[c]["best"]
        for p in policies:
            cell = results[c]["policies"].get(p)
            text = "–" if cell is None else stat_text(cell["residual"], "residual")
            if cell is not None and p in best["policies"] and not best.get("unfinished"):  # no win yet: not bold
                text = f"**{text}**"
            cell_row.append(text)
        best_text = "–" if best["residual"] is None else (
            f"{_pct(best['residual'])} ({', '.join(best['policies'])})" + (" *" if best.get("unfinished") else ""))
        run = best["run"]
        run_text = "–" if run is None else f"{_pct(run['residual'])} ({run['policy']}, seed {run['seed']}{_tied(run)})"
        rows.append([*cell_row, best_text, run_text])
    lines += _table(["cavity", *[f"`{p}`" for p in policies], "best mean", "best run"], rows,
                    "l" + "r" * (len(policies) + 2))
    if detail:
        lines += ["", "## Every score per cavity and policy", "",
                  "tau50 / tau90: control steps until 50 % / 90 % is removed ('–': never; '(k/N)': k of N seeds "
                  "reached it, the mean is over those); blood left: below y_goal at the end; '(avg of k)': a "
                  "baseline with k flow ends or paths there, their average.", ""]
        rows = []
        for c in cavities:
            for p in policies:
                cell = results[c]["policies"].get(p)
                if cell is None:
                    continue
                avg = f" (avg of {cell['variants']})" if cell["variants"] > 1 else ""
                rows.append([c, f"`{p}`{avg}", *[stat_text(cell[m], m) for m in CELL_METRICS]])
        lines += _table(["cavity", "policy", "residual", "tau50", "tau90", "blood left [ml]", "path [cm]",
                         "wall time a run [s]"], rows, "llrrrrrr")
    return "\n".join(lines) + "\n"


def write_results_csv(path: str | os.PathLike, summary: dict) -> Path:
    """A row per cavity and policy: per score its mean and std (τ's also how many seeds reached them), the cavity's
    best mean residual and whether this policy won there (1, ties included); empty cells where undefined."""
    header = ["cavity", "policy", "runs", "variants"]
    for m in CELL_METRICS:
        header += [f"{m}_mean", f"{m}_std"] + ([f"{m}_reached"] if m.startswith("tau") else [])
    header += ["best_residual", "win"]
    rows = []
    for c in summary["cavities"]:
        res = summary["results"][c]
        for p in summary["policies"]:
            cell = res["policies"].get(p)
            if cell is None:
                continue
            row = [c, p, cell["runs"], cell["variants"]]
            for m in CELL_METRICS:
                st = cell[m]
                row += ["" if st["mean"] is None else float(st["mean"]), "" if st["std"] is None else float(st["std"])]
                row += [st["reached"]] if m.startswith("tau") else []
            best = res["best"]["residual"]
            row += ["" if best is None else float(best), int(p in res["best"]["policies"])]
            rows.append(row)
    return write_csv(path, header, rows)


# ------------------------------------------------------------------------------------------------------ figures

def _colors(policies: list[str]) -> dict:
    from matplotlib import colormaps

    from .plots import POLICY_COLORS

    spare = [colormaps["tab10"](i) for i in (4, 5, 6, 8, 9)]  # the tab10 colours the paper's policies leave
    others = [p for p in policies if p not in POLICY_COLORS]
    return {p: POLICY_COLORS[p] if p in POLICY_COLORS else spare[others.index(p) % len(spare)] for p in policies}


def plot_residuals(path: str | os.PathLike, summary: dict) -> Path:
    """Grouped bars: per cavity each policy's mean residual [%] with its std over seeds as an error bar, and the
    cavity's best mean residual as a dashed line across its group."""
    from .plots import _figure, _save

    cavities = summary["cavities"]
    policies = [p for p in summary["policies"] if p in summary["totals"]]
    colors = _colors(policies)
    width = 0.8 / max(1, len(policies))
    fig = _figure(max(6.4, 0.1 * len(cavities) * max(3, len(policies)) + 2.5), 4.2)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(cavities))
    handles = []
    for k, p in enumerate(policies):
        means, errs = [], []
        for c in cavities:
            cell = summary["results"][c]["policies"].get(p)
            st = None if cell is None else cell["residual"]
            means.append(np.nan if st is None or st["mean"] is None else 100 * st["mean"])
            errs.append(0.0 if st is None or st["std"] is None else 100 * st["std"])
        handles.append(ax.bar(x - 0.4 + width * (k + 0.5), means, width, yerr=errs, color=colors[p],
                              error_kw={"elinewidth": 0.7, "capsize": 1.5}))
    best = np.array([np.nan if b is None else 100 * b
                     for b in (summary["results"][c]["best"]["residual"] for c in cavities)])
    handles.append(ax.hlines(best, x - 0.45, x + 0.45, colors="black", linestyles="dashed", linewidth=0.9,
                             zorder=4))
    ax.set_xticks(x, cavities, rotation=60, ha="right", fontsize=8)
    ax.set_xlim(-0.6, len(cavities) - 0.4)
    ax.set_ylabel("residual [% of the blood at t0]")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, axis="y", alpha=0.3)
    # Labels given explicitly: matplotlib drops an artist's own label that starts with "_" (a plug-in's module).
    ax.legend(handles, [p for p in policies] + ["best mean"], fontsize=7, loc="upper left",
              bbox_to_anchor=(1.0, 1.0))
    ax.set_title(f"suite {summary['suite']}: residual per cavity (mean over {len(summary['seeds'])} seed(s))",
                 fontsize=10)
    return _save(fig, path)


def plot_curves(path: str | os.PathLike, summary: dict) -> Path:
    """One small panel per cavity: the remaining blood f(t) against the control step (t − t0), one line per policy
    (the mean over its seeds)."""
    from matplotlib.lines import Line2D

    from .plots import _figure, _save

    cavities = summary["cavities"]
    policies = [p for p in summary["policies"] if p in summary["totals"]]
    colors = _colors(policies)
    cols = min(6, max(1, len(cavities)))
    rows = math.ceil(len(cavities) / cols)
    fig = _figure(2.4 * cols, 1.9 * rows + 0.6)
    for i, c in enumerate(cavities):
        ax = fig.add_subplot(rows, cols, i + 1)
        for p in policies:
            cell = summary["results"][c]["policies"].get(p)
            if cell is not None:
                curve = np.asarray(cell["remaining"], dtype=float)
                ax.plot(np.arange(len(curve)), curve, color=colors[p], linewidth=1.1)
        ax.set_title(c, fontsize=8)
        ax.set_ylim(bottom=0.0)
        ax.tick_params(labelsize=6)
        ax.grid(True, alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel("f(t)", fontsize=7)
        if i >= len(cavities) - cols:
            ax.set_xlabel("control step", fontsize=7)
    fig.suptitle(f"suite {summary['suite']}: remaining blood f(t) (fraction of t0), mean over seeds", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.legend([Line2D([], [], color=colors[p]) for p in policies], [p for p in policies],
               loc="upper center", bbox_to_anchor=(0.5, 0.0), ncols=min(6, len(policies)), fontsize=7,
               frameon=False)
    return _save(fig, path)


def journal_scope(records: list[dict], suite: str, cavities=(), policies=(), seeds=()) -> tuple[list, list, list]:
    """What a folder's summary covers: the given seeds (the last command's), or with none every seed the journal
    holds; and every cavity and policy with runs at those seeds, the given ones (the command's own) first.
    Cavities in the suite's order, seeds sorted. (Runs at other seeds, an earlier command's, are left out, so that
    every cell of a row is scored over the same seeds: ``benchmark_summary``'s ``outside``.)"""
    from hemosuction.scenes.procedural import SUITES

    seeds = sorted(set(seeds)) if seeds else sorted({r["seed"] for r in records})
    scoped = [r for r in records if r["seed"] in set(seeds)]
    present = {cavity_name(r) for r in scoped} | set(cavities)
    order = [s.name for s in SUITES.get(suite, ())]
    cavities = [c for c in order if c in present] + sorted(present - set(order))
    policies = list(dict.fromkeys([*policies, *(r["policy"] for r in scoped)]))
    return cavities, policies, seeds


def write_benchmark(folder: str | os.PathLike, summary: dict) -> dict:
    """Write ``OUTPUTS`` into ``folder`` from a ``benchmark_summary``; returns the paths by file name."""
    folder = Path(folder)
    write_json(folder / "summary.json", summary)
    write_results_csv(folder / "results.csv", summary)
    plot_residuals(folder / "residuals.png", summary)
    plot_curves(folder / "curves.png", summary)
    with atomic_path(folder / "report.md") as tmp:
        tmp.write_text(format_report(summary), encoding="utf-8")
    return {name: folder / name for name in OUTPUTS}


# ------------------------------------------------------------------------------------------------------ reading

def load_benchmark(folder: str | os.PathLike) -> dict:
    """The summary of a benchmark folder rebuilt from its journal (so it holds every run finished so far): every
    cavity, policy and seed the journal holds, and those the last command selected (its ``plan.json``; in folders
    from before plans were kept, its ``summary.json``), whose runs not in the journal are ``missing``.
    Raises ``BenchmarkError`` when the folder holds no benchmark or no finished run."""
    folder = Path(folder)
    config_path = folder / (Path(JOURNAL).stem + "-config.json")
    hint = f"run 'hemosuction benchmark run --suite NAME --policies P,… --out {folder}' first"
    if folder.exists() and not folder.is_dir():
        raise BenchmarkError(f"{folder}: is a file; name the folder a benchmark run wrote")
    if not folder.is_dir():
        raise BenchmarkError(f"{folder}: no such folder ({hint})")
    try:
        config = json.loads(config_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        others = sorted(p.name for p in folder.glob("*.jsonl") if p.name != JOURNAL)  # an experiment's journal
        if others:  # no benchmark can be run there either: it would be refused as an experiment's folder
            raise BenchmarkError(f"{folder} holds no benchmark: it holds an experiment's journal "
                                 f"({', '.join(others)}), no {config_path.name}; a benchmark is run into a folder "
                                 "of its own") from None
        raise BenchmarkError(f"{folder} holds no benchmark: no {config_path.name} ({hint})") from None
    except (OSError, ValueError) as exc:
        raise BenchmarkError(f"{config_path}: cannot read it ({exc})") from None
    if not isinstance(config, dict) or config.get("kind") != KIND:
        kind = config.get("kind") if isinstance(config, dict) else None
        raise BenchmarkError(f"{folder} holds no benchmark: its {config_path.name} is of "
                             f"{'an experiment ' + repr(kind) if kind else 'something else'}")
    try:
        journal = ex.Journal(folder / JOURNAL, config, read_only=True,  # a report writes nothing
                             check=ex.run_record_problem)
    except ex.JournalError as exc:
        raise BenchmarkError(str(exc)) from None
    records = list(journal.records.values())
    if not records:
        what = ("holds only a line cut short: a run killed while writing it" if journal.dropped else
                "is empty" if journal.path.exists() else "does not exist yet")
        raise BenchmarkError(f"{folder} holds a benchmark without any finished run yet ({journal.path} {what})")
    def read(name: str) -> dict:
        try:
            data = json.loads((folder / name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) and data.get("kind") == KIND else {}

    # The last command's selection: its plan (written before its runs), else (folders from before plans were kept)
    # the last summary's.
    saved, plan = read("summary.json"), read(PLAN)
    selection = plan or saved
    cavities, policies, seeds = journal_scope(records, config["suite"], selection.get("cavities", ()),
                                              selection.get("policies", ()), selection.get("seeds", ()))
    extra = {"preset": selection["preset"]} if "preset" in selection else {}
    if journal.dropped:  # read as it stands: the line cut short is still there, for the next run to drop
        extra["cut_short"] = journal.dropped
    not_run = {**(saved.get("not_run") or {}), **(plan.get("not_run") or {})}
    if not_run:
        extra["not_run"] = not_run
    warnings = plan.get("warnings", saved.get("warnings")) or {}
    if warnings:
        extra["warnings"] = warnings
    if isinstance(saved.get("failed"), dict):  # the reasons of the last command's failed runs, still missing
        extra["failed"] = {k: v for k, v in saved["failed"].items() if k not in journal.records}
    return benchmark_summary(config, records, cavities=cavities, policies=policies, seeds=seeds, extra=extra,
                             planned=plan or None)


def run_names(specs) -> dict:
    """How the reports name each run (cavity/policy/seed=N, as ``missing`` does), by spec key."""
    return {spec.key: f"{cavity_name(spec)}/{spec.policy}/seed={spec.seed}" for spec in specs}


def failure_reasons(failed: dict, specs) -> dict:
    """``summary.json``'s ``failed``: for each failed run (``failed``: its error by spec key; ``specs``: the plan's),
    named as ``missing`` names runs (cavity/policy/seed=N), the last line of its error, the exception's module path
    left out."""
    import re

    names = run_names(specs)
    reasons = {}
    for key in sorted(failed, key=lambda k: names.get(k, k)):
        last = (failed[key].strip().splitlines() or ["?"])[-1]
        reasons[names.get(key, key)] = re.sub(r"^(?:[A-Za-z_][\w]*\.)+([A-Za-z_]\w*): ", r"\1: ", last)
    return reasons


def progress_line(spec, record: dict | None, error: str | None, done: int, total: int,
                  volume: float | None = None) -> str:
    """One line for a completed run: its cavity, policy and seed, then its residual, blood left, τ's and time."""
    head = f"  [{done}/{total}] {cavity_name(spec)} {spec.policy} seed {spec.seed}: "
    if error is not None:
        return head + "FAILED: " + error.strip().splitlines()[-1]
    s = run_scores(record, particle_volume() if volume is None else volume)

    def tau(v):
        return "–" if v is None else f"{v:g}"

    inside = record.get("steps_in_tissue", 0)
    setup = float(record["wall_time"].get("setup", 0.0))
    took = f"({s['wall_time']:.1f} s" + (f", and {setup:.1f} s loading the cavity and building its walls)"
                                         if setup >= 1.0 else ")")
    return head + (f"residual {100 * s['residual']:.1f} %  blood left {s['blood_left_ml']:.2f} ml  "
                   f"tau50 {tau(s['tau50'])}  tau90 {tau(s['tau90'])}  path {s['path_length']:.2f} cm  {took}"
                   + (f"  the tip inside the tissue at {inside} steps, up to {record['deepest_in_tissue']:.2f} cm"
                      if inside else ""))


__all__ = [
    "CAVITY_FOLDER", "CELL_METRICS", "JOURNAL", "KIND", "OUTPUTS", "STAGE_SUFFIXES", "TIE_TOLERANCE",
    "BenchmarkError", "Plan", "StageCavity", "folder_cavities", "suite_label",
    "benchmark_summary", "cavity_name", "check_plugin", "format_report", "journal_config", "load_benchmark",
    "parse_names", "parse_policies", "particle_volume", "plan_benchmark", "plot_curves", "plot_residuals",
    "progress_line", "run_plan", "run_scores", "select_cavities", "stat_text", "summarize_benchmark",
    "write_benchmark", "write_cavities", "write_results_csv",
]
