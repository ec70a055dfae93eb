"""One suction episode, as in the paper's experiments (§IV-A), assembled from a scene and its settings.

``Episode(scene, policy, settings)`` builds everything an episode needs: the model (one world per bleed: the scene's
own, or the given ``emitters``, e.g. the points of a sweep), the solver, the closed loop (``mpc.loop``) and the
policy's variants (a baseline on a scene with two flow ends has two). Then

    episode.warm_up()      the cavity fills for ``settings.warmup`` steps with the suction off
    episode.run()          each variant from that state: its start (Algorithm 3 for the MPC), then
                           ``settings.steps`` control steps with the suction on while the bleed goes on

``run`` returns an ``EpisodeResult`` per world of every variant. ``hemosuction run``, the experiments (tables,
sweeps, batches), ``robot follow`` and the benchmarks all build their runs here; the command line only parses
flags, draws progress and writes files.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hemosuction.pbf import Model, SimParams, SolverPBF, State, SuctionParams

from .checks import check_integers
from .constraints import ToolConstraints
from .controller import MPCParams, PlanInfo
from .loop import ClosedLoop, Interrupted, LoopRun, StepRecord, Tool
from .metrics import SuctionMetrics, average_metrics, remaining_fraction, suction_metrics
from .global_policy import MPCGlobalPolicy
from .policies import POLICY_NAMES, MPCPolicy, Policy, baseline_variants


TIP_IN_TISSUE = 0.1
"""How far inside the tissue [cm] a nozzle tip counts as in it (``EpisodeResult.steps_in_tissue``): beyond the
wall grid's error and a tip resting on the tissue's top."""


@dataclass(kw_only=True)
class EpisodeSettings:
    """How long an episode runs and how hard the MPC works (defaults: the paper's, DESIGN §3b)."""

    warmup: int = 200
    """Steps with the suction off before control [steps of dt]."""
    steps: int = 300
    """Control steps with the suction on [steps of dt]."""
    horizon: int = 10
    """The MPC's planning horizon h [steps]."""
    iterations: int = 21
    """Most gradient iterations of Algorithm 2 per control step."""
    start_samples: int = 10
    """Start candidates of Algorithm 3 (0: start at the scene's suction point)."""
    lookahead: int = 100
    """Steps each start candidate runs the MPC for [steps]."""
    seed: int = 0
    """Seed of Algorithm 3's candidate sampling (world w of a batch: ``Episode(seeds=…)``)."""

    def __post_init__(self) -> None:
        check_integers("EpisodeSettings", self, {"warmup": 0, "steps": 1, "horizon": 1, "iterations": 1,
                                                 "start_samples": 0, "lookahead": 1, "seed": 0})

    @classmethod
    def from_dict(cls, settings: dict) -> "EpisodeSettings":
        """From a dict with (some of) these keys (``tools.presets``); other keys are ignored."""
        names = cls.__dataclass_fields__
        return cls(**{k: int(v) for k, v in settings.items() if k in names})

    def mpc(self) -> MPCParams:
        """Algorithm 2's parameters: the authors' defaults with this horizon and these iterations."""
        return MPCParams(horizon=self.horizon, iterations=self.iterations)


@dataclass
class EpisodeResult:
    """The outcome of one episode in one world."""

    policy: str
    remaining: np.ndarray
    """f(t) for t = t0 … t0 + steps (first value 1 unless the cavity was empty)."""
    nozzle_path: np.ndarray
    """Nozzle tip at t0 and during each control step [cm], shape (steps + 1, 3)."""
    metrics: SuctionMetrics
    start: np.ndarray
    """Nozzle start [cm]."""
    blood_at_t0: int
    """Particles below y_goal when suction starts."""
    emitted: int
    """Particles the bleed emitted by the end (counted on the device: slots no longer waiting, less the particles
    seeded from an observation)."""
    losses: list = field(default_factory=list)
    """The MPC's best loss per control step (empty for baselines)."""
    grad_norms: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    skipped_updates: int = 0
    """MPC updates skipped for a non-finite loss or gradient."""
    start_candidates: dict | None = None
    """Algorithm 3's candidates and their remaining counts (MPC only)."""
    wall_time: dict = field(default_factory=dict)
    """Seconds spent in start selection and control (a batch's divided by its worlds)."""
    neighbor_overflow: int = 0
    """Neighbours dropped because a row was full (0 unless SimParams.max_neighbors is too small)."""
    lost_particles: int = 0
    """Particles deactivated because their step came out non-finite (0 in a healthy run)."""
    interrupted: bool = False
    """The control loop was stopped early (``stop``): ``remaining`` and the metrics cover the steps done."""
    steps_in_tissue: int = 0
    """Points of ``nozzle_path`` inside the tissue by more than ``TIP_IN_TISSUE`` (the walls' φ). The tip stays
    above the tissue's top (``ToolConstraints.floor``), so this counts only where the tissue reaches above the tool
    box's top (the tip is held at that top, inside it) or constraints without a floor were given."""
    deepest_in_tissue: float = 0.0
    """How far inside the tissue the tip went at most [cm] (0 if never)."""
    start_asked: np.ndarray | None = None
    """Where a plugged-in policy's ``reset`` asked the nozzle to start [cm], before it was put into the tool box
    (``start``); None for the project's policies, which start inside it."""
    start_moved: float = 0.0
    """How far the tool box moved that start [cm]: far (``START_MOVED_WARNING``) is a sign of a start in other
    units or another frame."""
    decisions: list = field(default_factory=list)
    """This world's looks around of a policy that makes them (``mpc-global``: ``MPCGlobalPolicy.decisions``, without
    their ``world``), in order; empty for the others."""


def average_variants(results: list[EpisodeResult]) -> dict:
    """What a policy reports at the top level (Table II's "(avg)" for several variants): ``metrics`` (one
    variant's own; for several ``mpc.average_metrics``: a τ only when every variant reached it), ``remaining``
    (the curve, or the mean curve), ``nozzle_path`` and ``start`` (None for several variants) and ``wall_time``
    (start selection and control, summed over the variants). The curves must be of one length."""
    if len(results) == 1:
        r = results[0]
        top, remaining, path, start = r.metrics.to_dict(), r.remaining, r.nozzle_path, r.start
    else:
        top = average_metrics([r.metrics for r in results])
        remaining, path, start = np.mean([r.remaining for r in results], axis=0), None, None
    wall = {k: float(sum(r.wall_time.get(k, 0.0) for r in results)) for k in ("start_selection", "control")}
    return {"metrics": top, "remaining": remaining, "nozzle_path": path, "start": start, "wall_time": wall}


def make_policies(name: str, scene, model: Model, *, mpc: MPCParams | None = None, start_samples: int = 10,
                  lookahead: int = 100, seeds=(0,), batched_start: bool = True,
                  constraints: ToolConstraints | None = None, solver: SolverPBF | None = None,
                  episode_steps: int | None = None) -> list:
    """The variants of policy ``name`` for ``scene`` (several for a baseline on a scene with several ends/paths);
    ``episode_steps``: the control steps of the episode, for a policy that plans to its end (``mpc-global``)."""
    mpc = mpc or MPCParams()
    constraints = constraints or ToolConstraints.from_scene(scene, max_step=mpc.max_step)
    if name == "mpc":
        return [MPCPolicy(model, constraints, mpc, solver=solver, start_samples=start_samples, lookahead=lookahead,
                          seeds=seeds, batched_start=batched_start)]
    if name == "mpc-global":
        return [MPCGlobalPolicy(model, constraints, mpc, solver=solver, start_samples=start_samples,
                                lookahead=lookahead, seeds=seeds, batched_start=batched_start,
                                episode_steps=episode_steps)]
    if ":" in name:
        return plugin_policies(name, scene=scene, model=model, constraints=constraints, mpc=mpc, solver=solver,
                               seeds=list(seeds), start_samples=start_samples, lookahead=lookahead,
                               episode_steps=episode_steps)
    return baseline_variants(name, scene, constraints)


class PolicyError(ValueError):
    """A plugged-in policy that cannot be made, does not keep its contract (``mpc.Policy``), or raised: the message
    names the policy, what it did wrong and, during an episode, the control step. An exception the policy's own code
    raised is the ``__cause__``."""

    def report(self) -> str:
        """The message, after the traceback of the policy's own code (the frames of the cause outside this package)
        when it raised: what a user needs to fix it, without the package's frames."""
        import traceback
        from pathlib import Path

        cause = self.__cause__
        lines = []
        if cause is not None and cause.__traceback__ is not None:
            package = Path(__file__).resolve().parents[1]  # the package's folders (mpc/ is one of them)
            ours = [package / name for name in ("kernels", "pbf", "mpc", "scenes", "tools", "envs")]
            frames = [f for f in traceback.extract_tb(cause.__traceback__)
                      if not any(folder in Path(f.filename).resolve().parents for folder in ours)]
            if frames:
                lines = ["Traceback of the policy's own code (most recent call last):",
                         "".join(traceback.format_list(frames)).rstrip("\n")]
        return "\n".join([*lines, str(self)])


POLICY_CONTRACT = ("mpc.Policy: reset(scene, state, *, progress, stop) -> start, act(state, nozzle, step) -> "
                   "(target, info); a name attribute is optional")
"""What a plugged-in policy provides, as its error messages state it."""


def _named(spec: str, flag: str | None) -> str:
    """How a message names plug-in ``spec``: with the flag it came from, or as a policy."""
    return f"{flag}: {spec!r}" if flag else f"policy {spec!r}"


def _module_hint(path_like: str, attr: str) -> str:
    """How to name the module of a plug-in given as a file's path: its stem with its folder on PYTHONPATH, and for
    a path relative to the current folder its dotted name from there."""
    from pathlib import PurePosixPath

    import sys

    path = PurePosixPath(os.path.normpath(path_like.replace("\\", "/")))
    stem = path.name.removesuffix(".py")
    dotted = not path.is_absolute() and ".." not in path.parts and len(path.parts) > 1
    package = f"{'.'.join([*path.parent.parts, stem])}:{attr} with PYTHONPATH=. for a package"
    if stem in sys.stdlib_module_names:  # on PYTHONPATH under its own name it would shadow the standard module
        return (package if dotted else "") + (", or " if dotted else "") + (
            f"rename {path.name}: as a module of its own it would stand for Python's {stem!r}")
    return f"{stem}:{attr} with PYTHONPATH={path.parent}" + (f", or {package}" if dotted else "")


SETTING_ARGUMENTS = {"horizon": "mpc", "iterations": "mpc", "start_samples": "start_samples",
                     "lookahead": "lookahead"}
"""The MPC's settings (``tools.presets``) and the plug-in keyword (``PLUGIN_ARGUMENTS``) that hands each over."""


def plugin_settings(spec: str) -> set[str]:
    """Which of the MPC's settings (``SETTING_ARGUMENTS``) the plug-in ``module:Class`` is handed: those whose
    keyword its constructor names, all if it takes ``**kwargs`` (``PolicyError`` if it cannot be imported)."""
    import inspect

    _, factory = _import_plugin(spec, None)
    try:
        parameters = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        return set(SETTING_ARGUMENTS)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return set(SETTING_ARGUMENTS)
    return {k for k, keyword in SETTING_ARGUMENTS.items() if keyword in parameters}


def _import_plugin(name: str, flag: str | None):
    """The module and the callable ``Class`` of plug-in ``module:Class``; ``PolicyError`` naming ``flag``."""
    import importlib

    module_name, _, attr = name.partition(":")
    if not module_name or not attr or ":" in attr:
        raise PolicyError(f"{_named(name, flag)}: a plugged-in policy is written module:Class")
    if "/" in module_name or "\\" in module_name or module_name.endswith(".py"):
        raise PolicyError(f"{_named(name, flag)}: {module_name!r} is written as a file's path; a plugged-in policy "
                          f"names its module as Python imports it, dotted and without .py: "
                          f"{_module_hint(module_name, attr)}")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - ImportError, or whatever the module raises on import
        hint = ""
        if isinstance(exc, ModuleNotFoundError) and exc.name == module_name.split(".")[0]:
            import os
            import sys

            here = "" in sys.path or os.getcwd() in sys.path  # python -m puts the current folder there; a script not
            hint = ("; its folder must be on PYTHONPATH (e.g. PYTHONPATH=/path/to/folder)"
                    + ("" if here else ", which the current folder is not for the hemosuction command"))
        raise PolicyError(f"{_named(name, flag)}: cannot import module {module_name!r} "
                          f"({type(exc).__name__}: {exc}){hint}") from None
    if not hasattr(module, attr):
        raise PolicyError(f"{_named(name, flag)}: module {module_name!r} ({getattr(module, '__file__', '?')}) "
                          f"has no class or function {attr!r}")
    made = getattr(module, attr)
    if not callable(made):
        raise PolicyError(f"{_named(name, flag)}: {attr} in module {module_name!r} is not a class or function "
                          f"(its type is {type(made).__name__})")
    return module, made


def _call_problem(function, *args, **kwargs) -> str | None:
    """Why ``function(*args, **kwargs)`` could not be called by its signature, or None (also when it has none)."""
    import inspect

    try:
        inspect.signature(function).bind(*args, **kwargs)
    except TypeError as exc:
        return str(exc)
    except ValueError:  # no signature to read (a builtin)
        return None
    return None


def _method_problems(policy, spec: str, flag: str | None, of_class: bool) -> None:
    """``PolicyError`` if ``reset`` or ``act`` of ``policy`` (a class, or an instance) is missing or cannot be called
    as an episode calls it."""
    import inspect

    label = policy.__name__ if of_class else type(policy).__name__
    missing = [m for m in ("reset", "act") if not hasattr(policy, m)]
    if missing:
        raise PolicyError(f"{_named(spec, flag)}: {'the class ' if of_class else ''}{label} has no "
                          f"{' or '.join(missing)} method, so it is no policy ({POLICY_CONTRACT})")
    for method in ("reset", "act"):
        if not callable(getattr(policy, method)):
            raise PolicyError(f"{_named(spec, flag)}: {label}.{method} is not callable (its type is "
                              f"{type(getattr(policy, method)).__name__}), so it is no method; {POLICY_CONTRACT}")
    calls = {"reset": "reset(scene, state, progress=..., stop=...)", "act": "act(state, nozzle, step)"}
    for method, args, kwargs in (("reset", (None, None), {"progress": None, "stop": None}),
                                 ("act", (None, None, 0), {})):
        function = getattr(policy, method)
        if inspect.iscoroutinefunction(function):
            raise PolicyError(f"{_named(spec, flag)}: {label}.{method} is async def, and an episode calls it as a "
                              f"plain function ({calls[method]}, no await): make it a def; {POLICY_CONTRACT}")
        if of_class and not isinstance(inspect.getattr_static(policy, method), (staticmethod, classmethod)):
            args = (None, *args)  # self
        problem = _call_problem(function, *args, **kwargs)
        if problem:
            try:
                theirs = f"{method}{inspect.signature(function)}"
            except (TypeError, ValueError):
                theirs = method
            raise PolicyError(f"{_named(spec, flag)}: {label}.{theirs} cannot be called as an episode calls it, "
                              f"{calls[method]} (Python says: {problem}); {POLICY_CONTRACT}")


def check_policy(name: str, flag: str = "policy") -> None:
    """Check, before anything runs, that ``name`` is a policy an episode can make: one of ``POLICY_NAMES``, or a
    plug-in ``module:Class`` whose module imports and has a callable ``Class`` whose required arguments are among
    ``PLUGIN_ARGUMENTS`` and that, if it is a class, has ``reset`` and ``act`` callable as an episode calls them
    (what a factory function returns is checked when it is called, by ``plugin_policies``). Raises ``ValueError``
    (``PolicyError`` for a plug-in) naming ``flag`` (the command-line flag or argument the name came from)."""
    import inspect

    if ":" not in name:
        if name not in POLICY_NAMES:
            import difflib

            near = [name.lower()] if name.lower() in POLICY_NAMES else difflib.get_close_matches(name, POLICY_NAMES, 1)
            raise ValueError(f"{flag}: unknown policy {name!r}" + (f" (did you mean {near[0]!r}?)" if near else "")
                             + f"; choose from {', '.join(POLICY_NAMES)} or a plug-in module:Class (an importable "
                             "module and its class)")
        return
    _, made = _import_plugin(name, flag)
    attr = name.partition(":")[2]
    try:
        parameters = inspect.signature(made).parameters.values()
    except (TypeError, ValueError):
        parameters = []
    required = [p.name for p in parameters if p.default is inspect.Parameter.empty
                and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)]
    unknown = [n for n in required if n not in PLUGIN_ARGUMENTS]
    if unknown:
        raise PolicyError(f"{_named(name, flag)}: {attr} requires {', '.join(unknown)}, which an episode cannot give: "
                          f"it is called with those of these keywords that it names: {', '.join(PLUGIN_ARGUMENTS)}")
    if isinstance(made, type):
        _method_problems(made, name, flag, of_class=True)


START_MOVED_WARNING = 1.0
"""How far [cm] the tool box may move a plugged-in policy's start before ``hemosuction run`` warns of it."""

PLUGIN_ARGUMENTS = ("scene", "model", "constraints", "mpc", "solver", "seeds", "start_samples", "lookahead",
                    "episode_steps")
"""What a plugged-in policy's constructor may take (by keyword; it takes the ones it names)."""


def plugin_policies(spec: str, **available) -> list:
    """A policy from outside the project, ``"module:Class"`` (``module`` importable, e.g. on ``PYTHONPATH``).

    ``Class`` is called with the keywords of ``PLUGIN_ARGUMENTS`` that its signature names (all of them if it takes
    ``**kwargs``): the scene, the model (``num_worlds`` worlds), the tool's constraints, Algorithm 2's parameters,
    the solver, the per-world seeds, Algorithm 3's settings and the episode's control steps. It returns a policy
    (``mpc.Policy``: ``name``, ``reset(scene, state, *, progress, stop) -> start``, ``act(state, nozzle, step) ->
    (target, info)``) or a list of variants."""
    import inspect

    _, factory = _import_plugin(spec, None)
    attr = spec.partition(":")[2]
    try:
        parameters = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        parameters = {}
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    given = {k: v for k, v in available.items() if takes_all or k in parameters}
    problem = _call_problem(factory, **given)
    if problem:
        raise PolicyError(f"policy {spec!r}: {attr} cannot be called ({problem}); it is called with those of these "
                          f"keywords that it names: {', '.join(PLUGIN_ARGUMENTS)}")
    try:
        made = factory(**given)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - the plug-in's own code
        raise PolicyError(f"policy {spec!r}: making it, {attr}(...) raised {type(exc).__name__}: {exc}") from exc
    variants = list(made) if isinstance(made, (list, tuple)) else [made]
    for policy in variants:
        if isinstance(policy, type):
            raise PolicyError(f"policy {spec!r}: {attr} returned the class {policy.__name__}, not a policy (an "
                              "instance of it; see mpc.Policy)")
        _method_problems(policy, spec, None, of_class=False)
        if not getattr(policy, "name", None):
            policy.name = spec
    constraints, worlds = available["constraints"], available["model"].num_worlds
    return [CheckedPolicy(policy, constraints, worlds, spec) for policy in variants]


class CheckedPolicy:
    """A plugged-in policy held to the tool, as the project's policies are by construction: its start and every
    target must be finite points of shape (3,) or (num_worlds, 3) [cm] (else ``ValueError`` naming the policy and the
    step); the start is put into the tool box, every target within the step limit of the nozzle and into the box
    (``ToolConstraints``, the MPC's own projection). ``act``'s second value passes on if it is a ``PlanInfo``."""

    def __init__(self, policy, constraints: ToolConstraints, num_worlds: int, spec: str):
        self.policy, self.constraints, self.num_worlds, self.spec = policy, constraints, int(num_worlds), spec
        self.name = policy.name

    def __getattr__(self, name: str):  # what the policy itself offers (decisions, start_results, ...)
        return getattr(self.policy, name)

    def reset(self, scene, state: State, *, progress=None, stop=None) -> np.ndarray:
        try:
            start = self.policy.reset(scene, state, progress=progress, stop=stop)
        except Interrupted:
            raise
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - the plug-in's own code (sys.exit too)
            raise PolicyError(f"policy {self.spec!r}: its reset raised {type(exc).__name__}: {exc}") from exc
        asked = self._points(start, "reset's start")
        placed = self.constraints.project_points(asked)
        self.start_asked = asked
        self.start_moved = np.linalg.norm(np.asarray(placed, float) - asked, axis=-1)  # per world [cm]
        return placed

    def act(self, state: State, nozzle, step: int):
        try:
            out = self.policy.act(state, nozzle, step)
        except Interrupted:
            raise
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - the plug-in's own code (sys.exit too)
            raise PolicyError(f"policy {self.spec!r}: its act raised {type(exc).__name__} at control step {step}: "
                              f"{exc}") from exc
        if not (isinstance(out, tuple) and len(out) == 2):
            got = f"a tuple of {len(out)}" if isinstance(out, tuple) else f"a {type(out).__name__}"
            raise PolicyError(f"policy {self.spec!r}: act must return (target, info), got {got} at control step "
                              f"{step}")
        target = self._points(out[0], f"act's target at control step {step}")
        here = np.broadcast_to(np.asarray(nozzle, float), target.shape)
        target = self.constraints.step_points(here, target)
        return target, (out[1] if isinstance(out[1], PlanInfo) else None)

    def _points(self, value, what: str) -> np.ndarray:
        b = self.num_worlds
        if value is None:
            raise PolicyError(f"policy {self.spec!r}: {what} is None; expected a point [cm] of shape (3,) or ({b}, 3)")
        if np.iscomplexobj(value):
            raise PolicyError(f"policy {self.spec!r}: {what} is complex: {value!r}; expected real coordinates [cm]")
        try:
            p = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise PolicyError(f"policy {self.spec!r}: {what} is not numbers: {value!r}") from None
        if p.shape not in ((3,), (b, 3)):
            raise PolicyError(f"policy {self.spec!r}: {what} has shape {p.shape}; expected (3,) or ({b}, 3) [cm]")
        if not np.all(np.isfinite(p)):
            raise PolicyError(f"policy {self.spec!r}: {what} is not finite: {np.round(p, 4).tolist()}")
        return np.array(np.broadcast_to(p, (b, 3)))


class Episode:
    """A scene and its settings assembled for one policy (module docstring). ``scene``: a ``Scene``, or a built-in
    name or USD path (``scenes.resolve``).

    ``emitters``: one bleed per world (default: the scene's, one world); ``seeds``: Algorithm 3's seed per world
    (default ``settings.seed`` everywhere); ``seeded``: particles [cm] (n, 3) placed in the cavity before the
    warm-up (``scenes.from_observation``); ``sim`` / ``suction``: the physics (default: the authors', the suction
    from the scene); ``extra_particles``: spare slots per world beyond the emitter's and the seeded particles (for a
    state correction that adds particles, ``mpc.StateCorrector``)."""

    def __init__(self, scene, policy: str | None, settings: EpisodeSettings | None = None, *, emitters=None, seeds=None,
                 seeded=None, sim: SimParams | None = None, suction: SuctionParams | None = None,
                 mpc: MPCParams | None = None, device=None, batched_start: bool = True, extra_particles: int = 0):
        if isinstance(scene, (str, os.PathLike)):
            from hemosuction.scenes import resolve

            scene = resolve(scene)
        self.scene = scene
        self.settings = settings or EpisodeSettings()
        self.mpc = mpc or self.settings.mpc()
        """Algorithm 2's parameters (default: the authors', with the settings' horizon and iterations)."""
        self.seeded = 0 if seeded is None else len(seeded)
        self.model = Model.from_scene(scene, params=sim or SimParams(), suction=suction, emitters=emitters,
                                      extra_particles=self.seeded + int(extra_particles), device=device)
        self.loop = ClosedLoop(self.model)
        self.solver = self.loop.solver
        self.constraints = ToolConstraints.from_scene(scene, max_step=self.mpc.max_step)
        worlds = self.model.num_worlds
        seeds = [self.settings.seed] * worlds if seeds is None else [int(s) for s in seeds]
        if len(seeds) != worlds:  # a policy would be made for another number of worlds than the model's
            raise ValueError(f"Episode: {len(seeds)} seeds for {worlds} world{'s' if worlds != 1 else ''} (one world "
                             f"per emitter: {'the scene' if emitters is None else f'{len(emitters)} emitters'}); "
                             "give one seed per world")
        self.policies = [] if policy is None else make_policies(
            policy, scene, self.model, mpc=self.mpc, start_samples=self.settings.start_samples,
            lookahead=self.settings.lookahead, seeds=seeds, batched_start=batched_start,
            constraints=self.constraints, solver=self.solver, episode_steps=self.settings.steps)
        """The policy's variants, each run from the same warm-up (none for ``policy=None``: a warm-up only)."""
        self.initial = None if seeded is None else self.model.state_with_particles(seeded)
        self.start_state: State | None = None
        """The state at the end of the warm-up (each variant starts from it)."""
        self.wall_time: dict = {}

    def warm_up(self, *, observer: Callable[[StepRecord], None] | None = None,
                stop: Callable[[], bool] | None = None) -> State:
        """Fill the cavity: ``settings.warmup`` steps with the suction off and the nozzle at the scene's start, from
        an empty cavity or the seeded particles. ``stop()`` True raises ``Interrupted``."""
        t = time.perf_counter()
        self.loop.state.assign(self.initial if self.initial is not None else self.model.state())
        run = self.loop.run(self.settings.warmup, nozzle=self.scene.suction.start, suction=False, count=False,
                            observer=observer, stop=stop, phase="warmup")
        self.wall_time["warmup"] = time.perf_counter() - t
        if run.interrupted:
            raise Interrupted("warmup", run.steps)
        self.start_state = self.model.state()
        self.start_state.assign(self.loop.state)
        return self.start_state

    def run_policy(self, policy: Policy, *, observer: Callable[[StepRecord], None] | None = None,
                   stop: Callable[[], bool] | None = None, progress: Callable | None = None,
                   tool: Tool | None = None) -> list[EpisodeResult]:
        """One variant from the end of the warm-up: its start, then the control steps; a result per world.

        ``tool``: a hook that turns each target into the tool's position (``mpc.loop.Tool``); if it has a
        ``reset(start)`` method, that returns where the tool is at t0. ``progress(n)``: Algorithm 3's look-ahead
        steps as they are done. ``stop()`` ends the control phase early (the results say ``interrupted``) and
        Algorithm 3 with ``Interrupted``."""
        if self.start_state is None:
            self.warm_up()
        s = self.settings
        self.loop.state.assign(self.start_state)
        t = time.perf_counter()
        try:
            start = np.array(np.broadcast_to(np.asarray(policy.reset(self.scene, self.loop.state, progress=progress,
                                                                     stop=stop), dtype=float),
                                             (self.model.num_worlds, 3)))
        finally:
            start_time = time.perf_counter() - t
            self.wall_time["start_selection"] = self.wall_time.get("start_selection", 0.0) + start_time
        nozzle = start if tool is None or not hasattr(tool, "reset") else tool.reset(start)
        t = time.perf_counter()
        run = self.loop.run(s.steps, nozzle=nozzle, act=policy.act, tool=tool, observer=observer, stop=stop,
                            first_step=s.warmup)
        clock = {"start_selection": start_time, "control": time.perf_counter() - t}
        return self._results(policy, start, run, clock)

    def run(self, *, observer: Callable[[StepRecord], None] | None = None, stop: Callable[[], bool] | None = None,
            progress: Callable | None = None, tool: Tool | None = None,
            on_variant: Callable | None = None) -> list[list[EpisodeResult]]:
        """Every variant in turn (``run_policy``; ``on_variant(k, policy)`` before each); per variant its results
        per world. Stops after a variant that was interrupted."""
        if self.start_state is None:
            self.warm_up(stop=stop)
        out = []
        for k, policy in enumerate(self.policies):
            if on_variant is not None:
                on_variant(k, policy)
            out.append(self.run_policy(policy, observer=observer, stop=stop, progress=progress, tool=tool))
            if out[-1][0].interrupted:
                break
        return out

    def _results(self, policy: Policy, start: np.ndarray, run: LoopRun, clock: dict) -> list[EpisodeResult]:
        """The loop's arrays, world by world."""
        worlds = self.model.num_worlds
        counts = self.model.status_counts(self.loop.state)
        per_world = self.model.particles_per_world
        starts = getattr(policy, "start_results", None)
        looks = list(getattr(policy, "decisions", None) or [])
        infos = [i for i in run.infos if i is not None]
        results = []
        depth = -self.model.wall_distance(run.nozzle)  # (steps + 1, worlds): > 0 inside the tissue
        for w in range(worlds):
            remaining = remaining_fraction(list(run.below[:, w]))
            path = run.nozzle[:, w]
            inside = depth[:, w] > TIP_IN_TISSUE
            sr = starts[w] if starts is not None else None
            asked, moved = getattr(policy, "start_asked", None), getattr(policy, "start_moved", None)
            results.append(EpisodeResult(
                policy=policy.name, remaining=remaining, nozzle_path=path, metrics=suction_metrics(remaining, path),
                start=start[w], blood_at_t0=int(run.below[0, w]),
                emitted=int(per_world - counts[w, 0] - self.seeded),
                losses=[float(i.loss[w]) for i in infos], grad_norms=[float(i.grad_norm[w]) for i in infos],
                iterations=[int(i.iterations) for i in infos],
                skipped_updates=int(sum(int(i.skipped_per_world[w]) for i in infos)),
                start_candidates=None if sr is None else {"candidates": sr.candidates.tolist(),
                                                          "remaining": [int(v) for v in sr.remaining],
                                                          "best_index": sr.best_index},
                wall_time={k: v / worlds for k, v in clock.items()}, neighbor_overflow=run.neighbor_overflow,
                lost_particles=int(counts[w, 3]), interrupted=run.interrupted,
                steps_in_tissue=int(inside.sum()),
                deepest_in_tissue=float(max(depth[:, w].max(initial=0.0), 0.0)) + 0.0,  # never -0.0
                start_asked=None if asked is None else np.array(asked[w]),
                start_moved=0.0 if moved is None else float(moved[w]),
                decisions=[{k: v for k, v in d.items() if k != "world"} for d in looks if d.get("world", 0) == w],
            ))
        return results


__all__ = ["CheckedPolicy", "Episode", "EpisodeResult", "EpisodeSettings", "Interrupted", "PLUGIN_ARGUMENTS",
           "START_MOVED_WARNING",
           "StepRecord",
           "average_variants", "make_policies", "plugin_policies"]
