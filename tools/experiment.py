"""The paper's experiments (§IV-A): Tables I–II, the suction curves of Fig. 4 and the emission-point sweep of Fig. 5.

Everything is built from one unit of work, a **run**: one policy on one scene (optionally with the bleed moved to
one of the heatmap's wall emitters, ``scenes.wall_emitters()``), with given settings and seed, from an empty cavity
through the warm-up and the controlled steps. ``run_policy`` does one run and returns its **record**, a JSON-ready
dict (keys: ``RECORD_KEYS``); the same spec and seed give the same record in any process (the CPU solver is
deterministic; only ``wall_time`` differs, see ``comparable``).

- Tables: ``table_specs`` lists the runs (policy × seed), ``summarize_table`` turns their records into per-policy
  mean ± standard deviation, ``format_table`` prints them in the paper's layout, ``write_table`` writes
  ``table.json``, ``table.csv`` and ``curves.png``.
- Sweeps: ``sweep_specs`` lists the runs (wall emitter × seed); ``run_sweep`` runs what its folder does not hold yet
  and appends each record to ``sweep.jsonl`` as it completes, then writes ``sweep.json`` and the heatmaps.
- Execution: ``execute(specs, backend=…)`` yields ``(spec, record, error)`` as runs complete, in this process
  (``workers`` 1), in a local process pool (spawn context; each worker initialises Warp itself) or on a Ray
  cluster (``ray.init(address=…)``; a local Ray instance when no address is given). Only the calling process
  writes files.

Both commands keep a **journal** (``Journal``): one JSON record per line, appended and fsync'ed as each run
completes, so a killed command loses at most the runs in flight; a re-run with the same folder and settings skips
every run the journal holds. A journal remembers the settings it was made with (``config.json``) and refuses
records of other settings.

Units: lengths in cm, time in simulation steps of dt = 0.01 s; τ's count steps from the start of suction t0.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from .outputs import jsonable, write_json

SWEEP_SCENE = "cavity"
"""The sweep's scene: the built-in cavity without its own bleed; each run puts the bleed at one wall emitter."""

METRICS = ("residual", "tau50", "tau90", "tau60", "path_length", "path_length_xz")
"""The metrics of a record (``mpc.SuctionMetrics``): residual (fraction), τ's [steps from t0, None when never
reached], path lengths [cm]."""

TAUS = ("tau50", "tau90", "tau60")

POLICY_LABELS = {
    "mpc": "Our method",
    "mpc-global": "MPC, global",
    "fixed-emission": "Fixed: emission",
    "fixed-end": "Fixed: end",
    "fixed-middle": "Fixed: middle",
    "end-to-emit": "End-to-emit",
}
"""Column headings of the paper's tables; a policy run as several variants gets " (avg)" as in Table II."""

RECORD_KEYS = (
    "key", "scene", "policy", "point", "seed", "settings", "device", "emitter", *METRICS, "remaining",
    "nozzle_path", "start", "start_candidates", "variants", "blood_at_t0", "emitted", "lost_particles",
    "neighbor_overflow", "skipped_updates", "steps_in_tissue", "deepest_in_tissue", "decisions", "wall_time",
)
"""Keys of a record. ``point``: index into ``scenes.wall_emitters()`` or None (the scene's own bleed);
``emitter``: the bleed used (position [cm], direction, speed [cm/s], the row's width [cm]); ``remaining``: f(t) for
t = t0 … t0 + steps; ``nozzle_path``: tip at t0 and each control step [cm] (None for a policy of several variants); ``start``: the
nozzle's start [cm] (None for several variants); ``start_candidates``: Algorithm 3's ``candidates`` [cm], the
particles each left below y_goal (``remaining``) and the winner's ``best_index`` (MPC with start samples, else
None); ``variants``: per variant its metrics and start, and with several variants also its ``remaining`` and
``nozzle_path`` (a policy of one variant has one entry); ``steps_in_tissue`` / ``deepest_in_tissue``: the
nozzle's steps more than ``mpc.episode.TIP_IN_TISSUE`` inside the tissue (summed over the variants) and how deep at
most [cm] (0 unless the tissue reaches above the tool box's top); ``decisions``: the looks around of a policy that
makes them (``mpc-global``: ``MPCGlobalPolicy.decisions``, the first variant's; empty for the others);
``wall_time``: seconds of set-up (loading the stage, building the model and its wall grid), warm-up, start
selection and control (the only key that differs between two runs of the same spec)."""

TIMING_KEYS = ("wall_time",)


# --------------------------------------------------------------------------------------------------------- runs

@dataclass(frozen=True)
class RunSpec:
    """What one run is: everything ``run_policy`` needs, picklable (sent to pool workers and Ray tasks)."""

    scene: str
    """A built-in scene name or a USD path."""
    policy: str
    """One of ``mpc.POLICY_NAMES``."""
    settings: dict
    """``warmup``, ``steps``, ``horizon``, ``iterations``, ``start_samples``, ``lookahead`` (``tools.presets``)."""
    seed: int = 0
    """Seed of Algorithm 3's start sampling (the baselines ignore it)."""
    point: int | None = None
    """Index into ``scenes.wall_emitters()``: the run's bleed; None keeps the scene's own."""
    device: str | None = None
    """Warp device alias (``cpu``, ``cuda:0``); None: Warp's default."""

    @property
    def key(self) -> str:
        """The run's identity in a journal: scene, policy, point and seed (the settings are the journal's)."""
        point = "-" if self.point is None else str(self.point)
        return f"{Path(self.scene).name}/{self.policy}/point={point}/seed={self.seed}"


_WARP_DEVICES: dict = {}


def ensure_warp(device: str | None = None):
    """Initialise Warp once per process (quietly) and return the device; pool workers and Ray tasks call it."""
    if device not in _WARP_DEVICES:
        from .warp_setup import init_warp

        _WARP_DEVICES[device] = init_warp(device)
    return _WARP_DEVICES[device]


def _start_pool_worker(device: str | None = None) -> None:
    """A pool worker's start: Ctrl-C is the parent's to handle (it stops the pool), so the worker ignores SIGINT and
    prints no "Process SpawnPoolWorker-1:" traceback when the terminal sends it to the whole group; then Warp."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    ensure_warp(device)


def sweep_scene(scene, point: int):
    """``scene`` with its bleed moved to wall emitter ``point`` (so the fixed-at-emission point follows it)."""
    from hemosuction.scenes import wall_emitters

    emitters = wall_emitters(scene)
    if not 0 <= point < len(emitters):
        raise ValueError(f"wall emitter {point} does not exist (0 … {len(emitters) - 1})")
    return replace(scene, emitter=emitters[point], landmarks=replace(scene.landmarks, fixed_emission=None))


def run_policy(scene: str, policy: str, settings: dict, *, seed: int = 0, point: int | None = None,
               device: str | None = None, observer: Callable | None = None) -> dict:
    """One run (see ``RunSpec``) from an empty cavity: warm-up, the policy's start, the controlled steps
    (``mpc.Episode``).

    Returns the record (``RECORD_KEYS``), JSON-ready: plain lists, floats and ints, None for an undefined τ. A
    policy with several variants (a baseline on a scene with two flow ends or paths) runs each from the same
    warm-up and reports their average at the top level like ``hemosuction run`` (``mpc.average_metrics``: a τ only
    when every variant reached it; the mean curve). ``observer`` is called after every control step with the
    ``mpc.StepRecord`` (progress bars)."""
    import warp as wp

    from hemosuction.mpc import Episode, EpisodeSettings
    from hemosuction.scenes import resolve

    spec = RunSpec(scene=str(scene), policy=policy, settings=dict(settings), seed=int(seed), point=point,
                   device=device)
    dev = ensure_warp(device)
    clock = time.perf_counter()
    sc = resolve(scene)
    if point is not None:
        sc = sweep_scene(sc, point)
    with wp.ScopedDevice(dev):
        episode = Episode(sc, policy, EpisodeSettings.from_dict({**spec.settings, "seed": spec.seed}), device=dev)
        setup = time.perf_counter() - clock
        episode.warm_up()
        results = [world[0] for world in episode.run(observer=observer)]
    return _record(spec, sc, dev, results, episode.wall_time["warmup"], setup)


def _record(spec: RunSpec, sc, dev, results: list, warm_time: float, setup_time: float = 0.0) -> dict:
    """The record of a run (``RECORD_KEYS``) from its episode results (one per variant), JSON-ready."""
    from hemosuction.mpc import average_variants

    s = spec.settings
    policy, point = spec.policy, spec.point
    variants = [{**r.metrics.to_dict(), "start": r.start} for r in results]
    if len(results) > 1:
        for v, r in zip(variants, results):
            v.update(remaining=r.remaining, nozzle_path=r.nozzle_path)
    summary = average_variants(results)
    top, remaining, path, start = (summary[k] for k in ("metrics", "remaining", "nozzle_path", "start"))
    wall = summary["wall_time"]
    wall["setup"] = setup_time  # loading the stage and building the model: its wall grid, the first time a process
    wall["warmup"] = warm_time
    if len(results) == 1 and "batch" in results[0].wall_time:
        wall["batch"] = results[0].wall_time["batch"]
    record = {
        "key": spec.key,
        "scene": sc.name,
        "policy": policy,
        "point": point,
        "seed": spec.seed,
        "settings": s,
        "device": dev.alias,
        "emitter": {"position": sc.emitter.position, "direction": sc.emitter.direction, "speed": sc.emitter.speed,
                    "width": sc.emitter.width},
        **{k: top[k] for k in METRICS},
        "remaining": remaining,
        "nozzle_path": path,
        "start": start,
        "start_candidates": results[0].start_candidates,
        "variants": variants,
        "blood_at_t0": int(results[0].blood_at_t0),
        "emitted": int(max(r.emitted for r in results)),
        "lost_particles": int(sum(r.lost_particles for r in results)),
        "neighbor_overflow": int(sum(r.neighbor_overflow for r in results)),
        "skipped_updates": int(sum(r.skipped_updates for r in results)),
        "steps_in_tissue": int(sum(r.steps_in_tissue for r in results)),
        "deepest_in_tissue": float(max(r.deepest_in_tissue for r in results)) + 0.0,
        "decisions": results[0].decisions,
        "wall_time": wall,
    }
    # Through JSON once, so a record in memory equals the same record read back from a journal.
    return json.loads(json.dumps(jsonable(record), allow_nan=False))


def run_spec(spec: RunSpec, observer: Callable | None = None) -> dict:
    """``run_policy`` of a ``RunSpec``."""
    return run_policy(spec.scene, spec.policy, spec.settings, seed=spec.seed, point=spec.point, device=spec.device,
                      observer=observer)


def batchable(a: RunSpec, b: RunSpec) -> bool:
    """Whether two runs can share one model as two of its worlds: runs of one MPC policy on one scene, with one
    settings and device (the points and seeds may differ)."""
    return (a.policy == b.policy and a.policy in ("mpc", "mpc-global") and a.scene == b.scene
            and a.settings == b.settings and a.device == b.device)


def run_batch(specs: list[RunSpec], observer: Callable | None = None) -> list[dict]:
    """The records of several MPC runs (``batchable``) simulated as the worlds of one model (``mpc.Episode`` with a
    bleed and a seed per world): one warm-up, one Algorithm 3 and one Algorithm 2 for all of them, in the same
    launches. Each record equals ``run_spec`` of its spec alone, but for ``wall_time`` (the batch's times divided
    by its runs, with ``batch`` = their number)."""
    if len(specs) == 1:
        return [run_spec(specs[0], observer)]
    for other in specs[1:]:
        if not batchable(specs[0], other):
            raise ValueError(f"run_batch: {other.key} cannot share a model with {specs[0].key}")
    import warp as wp

    from hemosuction.mpc import Episode, EpisodeSettings
    from hemosuction.scenes import resolve

    dev = ensure_warp(specs[0].device)
    clock = time.perf_counter()
    base = resolve(specs[0].scene)
    scenes = [sweep_scene(base, spec.point) if spec.point is not None else base for spec in specs]
    with wp.ScopedDevice(dev):
        episode = Episode(scenes[0], specs[0].policy, EpisodeSettings.from_dict(specs[0].settings), device=dev,
                          emitters=[sc.emitter for sc in scenes], seeds=[spec.seed for spec in specs])
        setup = (time.perf_counter() - clock) / len(specs)
        episode.warm_up()
        (results,) = episode.run(observer=observer)
    warm_time = episode.wall_time["warmup"] / len(specs)
    records = []
    for spec, sc, result in zip(specs, scenes, results):
        result.wall_time["batch"] = len(specs)
        records.append(_record(spec, sc, dev, [result], warm_time, setup))
    return records


def _unscored(record: dict) -> str | None:
    """Why a run cannot be scored, or None: with no blood below y_goal at t0, f(t) = blood left / blood at t0 is not
    defined (``mpc.remaining_fraction`` gives 0 throughout: a perfect score for a cavity that held nothing)."""
    if int(record["blood_at_t0"]) > 0:
        return None
    return (f"no blood below y_goal at t0 (after the warm-up of {record['settings']['warmup']} steps): the residual, "
            "tau50 and tau90 are not defined, so the run is not scored; give a longer --warmup, or a bleed that "
            "starts earlier")


def _run_safely(spec, observer: Callable | None = None) -> list[tuple[RunSpec, dict | None, str | None]]:
    """``[(spec, record, None)]`` for a spec or for each spec of a batch (a list of them), or the same with
    ``(spec, None, traceback)`` when the run raised: one failing run does not stop the others (the journal does not
    get it, so a re-run retries it)."""
    specs = spec if isinstance(spec, list) else [spec]
    from hemosuction.mpc import PolicyError

    try:
        records = run_batch(specs, observer)
        return [(sp, None, why) if (why := _unscored(record)) else (sp, record, None)
                for sp, record in zip(specs, records)]
    except PolicyError as exc:  # a plugged-in policy's failure: its message and its own code's frames only
        error = exc.report()
        return [(sp, None, error) for sp in specs]
    except Exception:  # noqa: BLE001 - reported to the caller with its traceback
        error = traceback.format_exc()
        return [(sp, None, error) for sp in specs]


def make_batches(specs: list[RunSpec], batch: int) -> list:
    """``specs`` in groups of at most ``batch`` runs that can share a model (``batchable``), in their order; a run
    that can be batched with none stays a single spec."""
    if batch <= 1:
        return list(specs)
    groups: list[list[RunSpec]] = []
    for spec in specs:
        for g in groups:
            if len(g) < batch and batchable(g[0], spec):
                g.append(spec)
                break
        else:
            groups.append([spec])
    return [g[0] if len(g) == 1 else g for g in groups]


def comparable(record: dict) -> dict:
    """The record without its timings: what two runs of the same spec and seed agree on exactly."""
    return {k: v for k, v in record.items() if k not in TIMING_KEYS}


# --------------------------------------------------------------------------------------------------- execution

BACKENDS = ("pool", "ray")


def execute(specs: Iterable[RunSpec], *, backend: str = "pool", workers: int = 1, address: str | None = None,
            progress: bool = False, batch: int = 1) -> Iterator[tuple[RunSpec, dict | None, str | None]]:
    """Run ``specs`` and yield ``(spec, record, error)`` as each completes (in completion order; ``error`` is a
    traceback, or None).

    ``pool``: ``workers`` 1 runs them one after another in this process; more start a process pool of that size
    (spawn context, so each worker imports Warp and initialises it itself). ``ray``: one Ray task per run (one CPU
    each) on the cluster at ``address``, or on a local Ray instance with ``workers`` CPUs when ``address`` is None;
    every node must have hemosuction installed. Ray is shut down afterwards only if this call started it.
    ``progress``: a progress bar of the control steps on stderr for each run done in this process. ``batch``: up to
    this many MPC runs share one model as its worlds (``run_batch``; on a GPU they cost little more than one)."""
    specs = list(specs)
    if not specs:
        return
    tasks = make_batches(specs, batch)
    if backend == "pool":
        if workers <= 1:
            for task in tasks:
                yield from _run_inline(task, progress)
            return
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(tasks)), initializer=_start_pool_worker, initargs=(specs[0].device,)) as pool:
            try:
                for results in pool.imap_unordered(_run_safely, tasks):
                    yield from results
            except BaseException:
                pool.terminate()
                raise
        return
    if backend == "ray":
        yield from _execute_ray(tasks, workers=workers, address=address)
        return
    raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")


def where_runs(backend: str, address: str | None, workers: int, todo: int) -> str:
    """Where ``execute`` runs ``todo`` runs, as the commands' headers say it (a pool has at most one process a
    run)."""
    if backend == "ray":
        return f"Ray at {address}" if address else "a local Ray instance"
    size = min(workers, max(todo, 1))
    return f"a pool of {size} processes" if size > 1 else "this process"


def _run_inline(task, progress: bool):
    if not progress:
        return _run_safely(task)
    from tqdm import tqdm

    spec = task[0] if isinstance(task, list) else task
    where = spec.policy if spec.point is None else f"point {spec.point}"
    if isinstance(task, list):
        where = f"{len(task)} runs batched from {where}"
    label = f"{where} seed {spec.seed}" + (" (Algorithm 3 first)" if spec.policy in ("mpc", "mpc-global") and
                                          spec.settings["start_samples"] > 0 else "")
    with tqdm(desc=label, unit="step", file=sys.stderr, mininterval=1.0, dynamic_ncols=True, leave=False,
              disable=None) as bar:
        return _run_safely(task, lambda record: bar.update(1))


class BackendError(ValueError):
    """A backend that cannot be used as asked (Ray missing, a cluster address that does not parse or answers not):
    the message names the flag."""


RAY_CONNECT_TIMEOUT = 10.0
"""How long ``check_backend`` waits for a Ray cluster's address to answer [s] (Ray's own client retries for
minutes)."""


def check_backend(backend: str, address: str | None) -> None:
    """What can be known of a backend before any folder is made or run started: the ray package, and for an
    ``--address`` HOST:PORT or ray://HOST:PORT, that it parses and something answers there within
    ``RAY_CONNECT_TIMEOUT`` (and, for ray://, that Ray's client is installed). ``BackendError`` naming the flag."""
    if backend != "ray":
        if address:
            raise BackendError("--address is for --backend ray")
        return
    try:
        import ray  # noqa: F401
    except ImportError:
        raise BackendError('--backend ray needs the ray package (pip install -c constraints.txt ".[ray]")') from None
    if not address:
        return
    if address == "auto":  # what ray.init(address="auto") looks for: RAY_ADDRESS, or a cluster started here
        if not os.environ.get("RAY_ADDRESS") and not Path(tempfile.gettempdir(), "ray", "ray_current_cluster").exists():
            raise BackendError("--address auto: no Ray cluster was started on this machine (ray start --head) and "
                               "RAY_ADDRESS is not set; give the head's HOST:PORT, or leave --address out for a "
                               "local Ray instance")
        return
    import socket

    client = address.startswith("ray://")
    where = address.removeprefix("ray://")
    host, _, port = where.rpartition(":")
    if not host or "/" in where or not port.isdigit() or not 0 < int(port) < 65536:
        raise BackendError(f"--address {address!r}: expected auto, HOST:PORT (a head's GCS, e.g. 10.0.0.5:6379) or "
                           "ray://HOST:PORT (Ray's client, e.g. ray://10.0.0.5:10001)")
    if client:
        try:
            import grpc  # noqa: F401  (what Ray's client needs beyond ray itself)
        except ImportError:
            raise BackendError(f"--address {address}: a ray:// address needs Ray's client (pip install "
                               "\"ray[client]\"), or give the head's HOST:PORT (its GCS, port 6379 by "
                               "default)") from None
    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT).close()
    except OSError as exc:
        raise BackendError(f"--address {address}: nothing answers at {host}:{port} within {RAY_CONNECT_TIMEOUT:g} s "
                           f"({exc.strerror or exc}); start the cluster's head (ray start --head), or leave --address "
                           "out for a local Ray instance") from None


def _start_ray(ray, workers: int, address: str | None) -> None:
    """``ray.init`` on ``address`` or a new local instance of ``workers`` CPUs (``address="local"``: not a cluster
    some earlier ``ray start`` left registered), its errors as ``BackendError``; the SIGTERM handler that was in
    place before is put back (Ray installs its own, which exits without the interrupt's clean stop)."""
    import signal

    before = signal.getsignal(signal.SIGTERM)
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(address="local", num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        raise BackendError(f"--address {address}: Ray could not connect: {exc}" if address else
                           f"--backend ray: a local Ray instance did not start: {exc}") from None
    finally:
        if before is not None:
            signal.signal(signal.SIGTERM, before)


def _execute_ray(tasks: list, *, workers: int, address: str | None):
    try:
        import ray
    except ImportError as exc:
        raise BackendError('--backend ray needs the ray package (pip install -c constraints.txt ".[ray]")') from exc
    started = False
    if not ray.is_initialized():
        _start_ray(ray, workers, address)
        started = True
    try:
        task = ray.remote(num_cpus=1)(_run_safely)
        pending = {task.remote(t): t for t in tasks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            t = pending.pop(ref)
            try:
                results = ray.get(ref)
            except Exception:  # noqa: BLE001 - a task that died (worker lost): reported like a failed run
                error = traceback.format_exc()
                results = [(sp, None, error) for sp in (t if isinstance(t, list) else [t])]
            yield from results
    except BaseException:
        for ref in list(pending):
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


# ----------------------------------------------------------------------------------------------------- journal

def _differences(there: dict, now: dict, prefix: str = "") -> list[str]:
    """``key: old there, new now`` for every leaf that differs between two configurations (nested dicts walked)."""
    out = []
    for key in sorted(set(there) | set(now)):
        a, b = there.get(key), now.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif key not in there and isinstance(b, dict):
            out.append(f"{prefix}{key}: not recorded there (the runs of an earlier version)")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} there, {b!r} now")
    if not prefix and there.get("suite") != now.get("suite"):  # a benchmark's generator version follows its suite
        out = [line for line in out if not line.startswith("generator:")]
    return out


class JournalError(ValueError):
    """A journal folder that holds records made with other settings."""


def _with_new_physics_defaults(config: dict) -> dict:
    """A journal's config with the ``SimParams`` fields added since it was written at their defaults, and likewise a
    twin journal's ``TwinSettings``: a new field comes as an option that is off by default (its default runs as
    before it existed), so records made before it are records of its default."""
    sim = config.get("sim")
    if isinstance(sim, dict):
        config = {**config, "sim": {**physics_config(), **sim}}
    twin = config.get("twin")
    if isinstance(twin, dict):
        import dataclasses

        from hemosuction.mpc.twin import TwinSettings

        config = {**config, "twin": {**dataclasses.asdict(TwinSettings()), **twin}}
    return config


RUN_RECORD_NEEDS = ("policy", "seed", *METRICS, "remaining", "blood_at_t0", "wall_time")
"""The fields of a run's record that the tables, sweeps and benchmarks read."""


def finite_number(v) -> bool:
    """Whether a value read back from JSON is a finite number (not a bool, a text or null)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def run_record_problem(record: dict) -> str | None:
    """What is wrong with a run's record read back from a journal (``Journal(check=)``: table, sweep, benchmark), in
    the fields the summaries read (``RUN_RECORD_NEEDS``: each must be there), or None."""
    number = finite_number
    absent = [name for name in RUN_RECORD_NEEDS if name not in record]
    if absent:
        return f"it has no {', '.join(absent)}"

    if not isinstance(record.get("policy"), str) or not isinstance(record.get("scene", ""), str):
        return "its policy or scene is not text"
    seed = record.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool):
        return f"its seed {seed!r} is not an integer"
    for name in ("residual", "path_length", "path_length_xz"):
        if record.get(name) is not None and not number(record[name]):
            return f"its {name} {record[name]!r} is not a number"
    if record["blood_at_t0"] is not None and (not isinstance(record["blood_at_t0"], int)
                                              or isinstance(record["blood_at_t0"], bool)):
        return f"its blood_at_t0 {record['blood_at_t0']!r} is not a count"
    for name in ("tau50", "tau90", "tau60", "steps_in_tissue"):
        v = record.get(name)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool)):
            return f"its {name} {v!r} is not a whole number of steps"
    remaining = record.get("remaining", [])
    if not isinstance(remaining, list) or not all(number(v) for v in remaining):
        return "its remaining is not a list of numbers"
    wall = record.get("wall_time", {})
    if not isinstance(wall, dict) or not all(number(v) for v in wall.values()):
        return "its wall_time is not an object of numbers"
    return None


class Journal:
    """Records of completed runs, one JSON object per line of ``path``, each appended and fsync'ed as it comes.

    ``config`` (the settings every record shares) is kept in ``<path stem>-config.json`` next to it; opening a
    journal whose config differs raises ``JournalError`` (unless it holds no record yet: then the new config
    replaces the old). A last line cut short by a kill is dropped on opening (the file is rewritten without it, unless
    ``read_only``), so appending goes on cleanly; any other line that is no record (not JSON, no text ``key``, or
    what ``check`` finds wrong with it) is no kill's, and is refused (``JournalError`` naming it) rather than dropped
    with what it held, or read into a traceback later."""

    def __init__(self, path: str | os.PathLike, config: dict, *, read_only: bool = False, check=None):
        self.path = Path(path)
        self.config_path = self.path.with_name(self.path.stem + "-config.json")
        self.config = jsonable(config)
        if not read_only:  # (read only: as it stands, no config written, none compared)
            self._settle_config()
        self.check = check
        """``check(record) -> str | None``: what is wrong with a record read back (its fields), or None."""
        self.records: dict[str, dict] = {}
        self.dropped = 0
        """Lines dropped on opening: a last line cut short (a run killed while writing it)."""
        if self.path.exists():
            self._load(read_only)

    def _settle_config(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.config_path.exists():
            write_json(self.config_path, self.config)
            return
        old = _with_new_physics_defaults(json.loads(self.config_path.read_text(encoding="utf-8")))
        if "scene_content" in self.config and "scene_content" not in old:  # made before the fingerprint was kept
            old = {**old, "scene_content": self.config["scene_content"]}
            if old == self.config:  # the same otherwise: it resumes, and keeps the fingerprint from now on
                write_json(self.config_path, self.config)
        if old != self.config and not (self.path.exists() and self.path.read_text(encoding="utf-8").strip()):
            write_json(self.config_path, self.config)  # no record was made with the old settings
        elif old != self.config:
            raise JournalError(
                f"{self.path.parent} holds runs made with other settings ({'; '.join(_differences(old, self.config))}"
                "); use another output folder or delete it")

    def _load(self, read_only: bool = False) -> None:
        good = []
        text = self.path.read_text(encoding="utf-8")
        lines = text.splitlines()
        last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                record, problem = None, "not JSON"
            else:
                problem = (None if isinstance(record, dict) and isinstance(record.get("key"), str) else
                           "not an object with a \"key\" of text")
                if problem is None and self.check is not None:
                    problem = self.check(record)
            if problem is not None:
                if record is None and i == last and not text.endswith("\n"):  # what a kill while appending leaves
                    self.dropped += 1
                    continue
                raise JournalError(
                    f"{self.path}: line {i + 1} is no record ({problem}: {line[:60]!r}"
                    f"{'…' if len(line) > 60 else ''}); "
                    "a run killed while writing leaves only its last line cut short, with no end of line, so this "
                    "one was changed by hand or by another program: mend it or remove it (its run is then made "
                    "again)")
            self.records[record["key"]] = record
            good.append(line)
        if not read_only and (self.dropped or (text and not text.endswith("\n"))):
            from .outputs import atomic_path

            with atomic_path(self.path) as tmp:
                tmp.write_text("".join(line + "\n" for line in good), encoding="utf-8")

    def __contains__(self, key: str) -> bool:
        return key in self.records

    def __len__(self) -> int:
        return len(self.records)

    def append(self, record: dict) -> None:
        """Add one record to the file (written, flushed and fsync'ed before returning)."""
        line = json.dumps(jsonable(record), allow_nan=False)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.records[record["key"]] = json.loads(line)


def physics_config() -> dict:
    """The fluid model every run of a journal shares: ``SimParams``' defaults (the wall model included), so that
    records of one physics are never resumed with another."""
    from hemosuction.pbf import SimParams

    return SimParams().to_dict()


def scene_content(scene) -> str:
    """A fingerprint of what a run on ``scene`` (a ``scenes.Scene``) depends on that a stage holds: the tissue's
    solid (``Scene.solid_hash``), the bleed, the suction, the domain, the tool's box, the obstacles and the
    landmarks. A journal keeps it (``journal_config``), so that a stage edited since its runs (a user's own file, its
    bleed's rate changed, say) is not resumed into them under the same path."""
    import hashlib

    content = {"solid": scene.solid_hash, "emitter": dataclasses.asdict(scene.emitter),
               "suction": dataclasses.asdict(scene.suction), "domain": [scene.domain_min, scene.domain_max],
               "tool": [scene.tool_min, scene.tool_max], "obstacles": list(scene.obstacle_boxes),
               "landmarks": dataclasses.asdict(scene.landmarks)}
    text = json.dumps(jsonable(content), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def journal_config(kind: str, scene: str, settings: dict, device: str, content: str | None = None) -> dict:
    """What every record of a journal shares: the command, the scene, the settings, the device and the physics;
    ``content``: the scene's ``scene_content``, for a stage of the user's (a folder made before it was kept resumes
    without it, and keeps it from then on)."""
    config = {"kind": kind, "scene": str(scene), "settings": {k: settings[k] for k in sorted(settings)},
              "device": device, "sim": physics_config(), "format": 1}
    if content is not None:
        config["scene_content"] = content
    if kind == "sweep":  # the bleeds' rows: a sweep's journal of the 1 cm corner rows is not resumed with these
        from hemosuction.scenes.builtin import CORNER_ROW_WIDTHS

        config["corner_rows"] = {str(k): w for k, w in sorted(CORNER_ROW_WIDTHS.items())}
    return config


@dataclass
class Progress:
    """What ``run_journaled`` did."""

    ran: list = field(default_factory=list)
    """Keys of the runs it ran, in completion order."""
    skipped: list = field(default_factory=list)
    """Keys of the runs the journal already held."""
    failed: dict = field(default_factory=dict)
    """Key → traceback of the runs that raised."""


def run_journaled(journal: Journal, specs: list[RunSpec], *, backend: str = "pool", workers: int = 1,
                  address: str | None = None, on_record: Callable | None = None, progress: bool = False,
                  batch: int = 1) -> Progress:
    """Run the specs the journal does not hold, appending each record as it completes (``progress``, ``batch``:
    see ``execute``)."""
    done = Progress()
    done.skipped = [spec.key for spec in specs if spec.key in journal]
    todo = [spec for spec in specs if spec.key not in journal]
    for spec, record, error in execute(todo, backend=backend, workers=workers, address=address, progress=progress,
                                       batch=batch):
        if error is not None:
            done.failed[spec.key] = error
        else:
            journal.append(record)
            done.ran.append(spec.key)
        if on_record is not None:
            on_record(spec, record, error, len(done.ran) + len(done.failed), len(todo))
    return done


# ------------------------------------------------------------------------------------------------------ tables

def table_specs(scene: str, policies: list[str], settings: dict, seeds: list[int], device: str | None) -> list:
    """The runs of a table: every policy with every seed."""
    return [RunSpec(scene=str(scene), policy=p, settings=dict(settings), seed=s, device=device)
            for p in policies for s in seeds]


def applicable_policies(scene, policies: Iterable[str]) -> tuple[list[str], dict]:
    """The policies that can run on ``scene`` (a baseline needs its landmarks) and, for the others, why not."""
    from hemosuction.mpc import ToolConstraints, baseline_variants

    ok, why = [], {}
    constraints = ToolConstraints.from_scene(scene)
    for p in policies:
        if p in ("mpc", "mpc-global") or ":" in p:  # the MPCs, and a plugged-in module:Class, run anywhere
            ok.append(p)
            continue
        try:
            baseline_variants(p, scene, constraints)
        except ValueError as exc:
            why[p] = str(exc)
        else:
            ok.append(p)
    return ok, why


def summarize(values: list) -> dict:
    """Mean, sample standard deviation (ddof 1; None for one value) and count of the values that are not None,
    out of ``n``; mean and std are None when no value is defined (a τ never reached)."""
    defined = [float(v) for v in values if v is not None]
    return {
        "mean": float(np.mean(defined)) if defined else None,
        "std": float(np.std(defined, ddof=1)) if len(defined) > 1 else None,
        "reached": len(defined),
        "n": len(values),
    }


def summarize_table(records: list[dict], policies: list[str]) -> dict:
    """Per policy (in ``policies``' order): each metric's mean (the policy's ``residual``, ``tau50``, … keys),
    ``std`` and ``reached`` per metric, the variant count, and ``per_seed`` (seed, metrics, curve, wall time)."""
    out = {}
    for p in policies:
        runs = sorted((r for r in records if r["policy"] == p), key=lambda r: r["seed"])
        if not runs:
            continue
        stats = {k: summarize([r[k] for r in runs]) for k in METRICS}
        variants = len(runs[0]["variants"])
        out[p] = {
            "label": POLICY_LABELS.get(p, p) + (" (avg)" if variants > 1 else ""),
            **{k: stats[k]["mean"] for k in METRICS},
            "std": {k: stats[k]["std"] for k in METRICS},
            "reached": {k: stats[k]["reached"] for k in METRICS},
            "runs": len(runs),
            "variants": variants,
            "seeds": [r["seed"] for r in runs],
            "per_seed": [{"seed": r["seed"], **{k: r[k] for k in METRICS}, "remaining": r["remaining"],
                          "start": r["start"], "lost_particles": r["lost_particles"],
                          "wall_time": r["wall_time"]} for r in runs],
        }
    return out


def stat_cell(key: str, mean, std, reached: int, n: int) -> str:
    """A table cell of metric ``key``: residual in % (``52.4 ± 1.3 %``), τ's in steps, other metrics with two
    decimals; "± std" with several runs, ``(k/N)`` when only k of N runs reached it, "–" when none did."""
    if mean is None:
        return "–"
    if key == "residual":
        text = f"{100 * mean:.1f}" + (f" ± {100 * std:.1f}" if std is not None else "") + " %"
    elif key.startswith("tau"):
        text = f"{mean:g}" if std is None else f"{mean:.1f} ± {std:.1f}"
    else:
        text = f"{mean:.2f}" + (f" ± {std:.2f}" if std is not None else "")
    if reached < n:
        text += f" ({reached}/{n})"
    return text


def _cell(summary: dict, key: str) -> str:
    return stat_cell(key, summary[key], summary["std"][key], summary["reached"][key], summary["runs"])


TABLE_ROWS = (("residual", "Residual"), ("tau50", "tau50"), ("tau90", "tau90"), ("path_length", "path [cm]"))
"""Rows of the printed table: the paper's three, then the nozzle's path length."""


def format_table(summary: dict, title: str = "") -> str:
    """The table in the paper's layout: a row per metric (residual, τ50, τ90, then path length), a column per
    policy; "–" where a τ was never reached; with several seeds "mean ± std", and "(k/N)" when only k of N seeds
    reached a τ (the mean is over those k)."""
    cols = list(summary)
    head = [""] + [summary[p]["label"] for p in cols]
    rows = [[label] + [_cell(summary[p], key) for p in cols] for key, label in TABLE_ROWS]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    rule = "-" * len(line(head))
    body = [line(head), rule, *[line(r) for r in rows[:3]], rule, line(rows[3])]
    return "\n".join(([title] if title else []) + body)


def write_table_csv(path: str | os.PathLike, summary: dict) -> Path:
    """One row per policy: label, runs, and per metric its mean, std and how many runs reached it (τ's); an empty
    cell where undefined. Written atomically."""
    from .outputs import write_csv

    header = ["policy", "label", "runs", "variants"]
    for k in METRICS:
        header += [f"{k}_mean", f"{k}_std"] + ([f"{k}_reached"] if k in TAUS else [])
    rows = []
    for p, s in summary.items():
        row = [p, s["label"], s["runs"], s["variants"]]
        for k in METRICS:
            row += ["" if s[k] is None else float(s[k]), "" if s["std"][k] is None else float(s["std"][k])]
            row += [s["reached"][k]] if k in TAUS else []
        rows.append(row)
    return write_csv(path, header, rows)


def write_table(out_dir: str | os.PathLike, *, scene: str, settings: dict, seeds: list[int], records: list[dict],
                policies: list[str], device: str, skipped_policies: dict | None = None, extra: dict | None = None
                ) -> dict:
    """Write ``curves.png``, ``table.csv`` and, last, ``table.json`` into ``out_dir``, each atomically; returns the
    table as written."""
    from . import plots, presets

    out = Path(out_dir)
    summary = summarize_table(records, policies)
    table = {
        "scene": scene,
        "settings": settings,
        "not_paper_settings": {k: {"value": v, "paper": p} for k, (v, p) in presets.differences(settings).items()},
        "seeds": seeds,
        "runs": len(seeds),
        "device": device,
        "date": time.strftime("%Y-%m-%d"),
        "std": "sample standard deviation over seeds (ddof 1); a tau's mean and std are over the seeds that reached it",
        "policies": summary,
        "not_run": skipped_policies or {},
        **(extra or {}),
    }
    # table.json last: where it is new, so are the plot and the CSV (a run stopped while writing leaves the old
    # table.json, or none, and the same command again writes all three from the journal)
    plots.suction_curves(out / "curves.png", summary, warmup=settings["warmup"], title=f"{scene}: suction curves")
    write_table_csv(out / "table.csv", summary)
    write_json(out / "table.json", table)
    return table


# ------------------------------------------------------------------------------------------------------ sweeps

def parse_points(text: str, count: int) -> list[int]:
    """``all``; ``N`` (N points spread evenly over the ``count`` wall emitters, which lie in a ring around the cavity:
    index ``count − 1`` is next to 0, so the points are ``count / N`` apart all the way round); or a comma list of
    indices and ranges ``i-j`` (``3,7,10-12``; one index alone is written ``5,``)."""
    text = text.strip()
    if text == "all":
        return list(range(count))
    if text.isdigit():
        n = int(text)
        if not 1 <= n <= count:
            raise ValueError(f"--points {n}: choose 1 … {count} points")
        return sorted({int(round(v)) % count for v in np.linspace(0, count, n, endpoint=False)})
    points = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        lo, dash, hi = part.partition("-")
        if not lo.isdigit() or (dash and not hi.isdigit()):  # "88-" too: an open range is not taken for "88"
            raise ValueError(f"--points: {part!r} is not an index or a range i-j")
        a, b = int(lo), int(hi or lo)
        if b >= count:
            raise ValueError(f"--points: {part!r} is out of 0 … {count - 1}")
        if a > b:
            raise ValueError(f"--points: {part!r} runs backwards; write the range low to high ({b}-{a})")
        points.extend(range(a, b + 1))
    if not points:
        raise ValueError("--points: no index given")
    return sorted(set(points))


def sweep_specs(points: list[int], runs: int, settings: dict, seed: int, device: str | None,
                policy: str = "mpc") -> list:
    """The runs of a sweep: every point with seeds ``seed`` … ``seed + runs - 1``, point by point."""
    return [RunSpec(scene=SWEEP_SCENE, policy=policy, settings=dict(settings), seed=seed + r, point=p, device=device)
            for p in points for r in range(runs)]


def point_summary(records: list[dict]) -> list[dict]:
    """Per wall emitter (ascending): its position and direction and, over its runs, each metric's mean (τ's over the
    runs that reached them), std and count."""
    by_point: dict[int, list] = {}
    for r in records:
        by_point.setdefault(r["point"], []).append(r)
    out = []
    for p in sorted(by_point):
        rs = sorted(by_point[p], key=lambda r: r["seed"])
        stats = {k: summarize([r[k] for r in rs]) for k in METRICS}
        out.append({"point": p, "position": rs[0]["emitter"]["position"], "direction": rs[0]["emitter"]["direction"],
                    "runs": len(rs), "seeds": [r["seed"] for r in rs], **{k: stats[k]["mean"] for k in METRICS},
                    "std": {k: stats[k]["std"] for k in METRICS}, "reached": {k: stats[k]["reached"] for k in METRICS}})
    return out


HEATMAPS = (
    ("path_length_xz", "heatmap_path_length.png", "trajectory length in x–z [cm]"),
    ("residual", "heatmap_residual.png", "residual (fraction of blood left)"),
    ("tau60", "heatmap_tau60.png", "tau60 [steps]"),
)
"""The sweep's heatmaps: (metric, file name, colour-bar label)."""


def write_sweep(out_dir: str | os.PathLike, journal: Journal, extra: dict | None = None,
                specs: list | None = None) -> dict:
    """Write ``sweep.json`` (the config, the records of ``specs`` that the journal holds, sorted by point and seed,
    and the per-point summary) and the heatmap PNGs (``HEATMAPS``) into ``out_dir``; returns what ``sweep.json``
    holds. ``specs``: the command's runs (``sweep_specs``), so that its files show what it asked for, as a table's do,
    whatever else an earlier command put in the journal; None: every record of the journal."""
    from . import plots

    out = Path(out_dir)
    chosen = journal.records.values() if specs is None else [journal.records[s.key] for s in specs if s.key in journal]
    records = sorted(chosen, key=lambda r: (r["point"], r["seed"]))
    points = point_summary(records)
    data = {**journal.config, "date": time.strftime("%Y-%m-%d"), "count": len(records),
            "journal_count": len(journal), **(extra or {}),
            "points": points, "records": records}
    write_json(out / "sweep.json", data)
    # a sweep stopped part-way redraws its maps under their final names: the title says they are not all of it
    partial = f" ({len(records)} of {len(specs)} runs: not complete)" if specs is not None and \
        len(records) < len(specs) else ""
    for metric, name, label in HEATMAPS:
        plots.heatmap(out / name, points, metric, label=label,
                      title=f"MPC at {len(points)} emission points: {label}{partial}")
    return data


def report_line(spec: RunSpec, record: dict | None, error: str | None, done: int, total: int) -> str:
    """One progress line for a completed run."""
    where = spec.policy if spec.point is None else f"point {spec.point}"
    head = f"  [{done}/{total}] {where} seed {spec.seed}: "
    if error is not None:
        return head + "FAILED: " + error.strip().splitlines()[-1]

    def tau(v):
        return "–" if v is None else f"{v:g}"

    # the run's own time, as the benchmark's line gives it: not the batch (a count of runs) nor the set-up (paid by a
    # process's first run of a cavity), which follows it where it took a second or more
    wall = sum(v for k, v in record["wall_time"].items() if k not in ("batch", "setup"))
    setup = record["wall_time"].get("setup", 0.0)
    took = f"({wall:.1f} s" + (f", and {setup:.1f} s loading the cavity and building its walls)" if setup >= 1.0
                               else ")")
    return head + (f"residual {100 * record['residual']:.1f} %  tau50 {tau(record['tau50'])}  "
                   f"tau90 {tau(record['tau90'])}  tau60 {tau(record['tau60'])}  "
                   f"path {record['path_length']:.2f} cm (x–z {record['path_length_xz']:.2f})  {took}")


def failure_text(failed: dict, names: dict | None = None) -> str:
    """The failed runs (``failed``: the error by run key; ``names``: how to name a key, default the key), each
    error given once: runs that failed the same way (a plug-in whose constructor raises fails every run of it) are
    listed together above their one error."""
    names = names or {}
    by_error: dict[str, list[str]] = {}
    for key, error in failed.items():
        by_error.setdefault(error.rstrip(), []).append(str(names.get(key, key)))
    blocks = []
    for error, runs in by_error.items():
        head = (f"  {runs[0]} failed:" if len(runs) == 1 else
                f"  {len(runs)} runs failed the same way: {', '.join(runs)}:")
        blocks.append(head + "\n" + "\n".join("    " + line for line in error.splitlines()))
    return "\n".join(blocks)


def stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


__all__ = [
    "BACKENDS", "BackendError", "HEATMAPS", "Journal", "JournalError", "METRICS", "POLICY_LABELS", "Progress",
    "RECORD_KEYS", "RunSpec", "SWEEP_SCENE", "applicable_policies", "check_backend", "comparable", "ensure_warp",
    "execute", "failure_text", "finite_number", "format_table", "journal_config", "parse_points", "point_summary",
    "report_line", "run_journaled", "run_policy", "run_record_problem", "run_spec", "summarize", "summarize_table",
    "sweep_scene", "sweep_specs",
    "table_specs", "where_runs", "write_sweep", "write_table", "write_table_csv",
]
