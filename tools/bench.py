"""Benchmarks: JSON out, the device named in every record, medians over repeats; nothing here asserts on time.

Only Warp and numpy are imported at the top, so ``hemosuction bench`` runs where usd-core and rerun are absent (the
benchmarks that load a scene import ``hemosuction.scenes`` when they run; ``bench env`` needs the ``gym`` extra).
"""

from __future__ import annotations

import datetime
import json
import platform
import statistics
import time

import numpy as np
import warp as wp


def device_record(device) -> dict:
    """Who ran the benchmark: device name, Warp version, host, date."""
    dev = wp.get_device(device)
    return {
        "device": str(dev.alias),
        "device_name": dev.name,
        "warp": wp.config.version,
        "host_cpus": __import__("os").cpu_count(),
        "platform": platform.platform(),
        "date": datetime.date.today().isoformat(),
    }


def dam_break(particles: int, *, iterations: int, device, num_worlds: int = 1, layers: int = 4,
              order: str = "grid", walls: str = "auto", neighbor_skin: float | None = None, step_block: int = 0):
    """A block of ``particles`` at rest spacing, ``layers`` deep, in the corner of a box half again as wide: model
    and state. (A tall cube does not hold up: with the authors' soft constraint, ε = 100 at dt = 0.01 s, a column
    more than a few centimetres deep collapses onto itself and explodes; the blood films of the paper are 1–3 layers.)

    y_goal is one centimetre above the block's top, so that no particle counts as removed before suction acts.
    ``order="shuffled"`` stores the particles in a random (seeded) order instead of the lattice's."""
    from hemosuction.pbf import Model, SimParams, SuctionParams
    from hemosuction.scenes import EmitterSpec
    from hemosuction.scenes.box import box_solid

    params = SimParams(iterations=iterations, walls=walls, step_block=int(step_block))
    if neighbor_skin is not None:
        params = SimParams(**{**params.to_dict(), "neighbor_skin": float(neighbor_skin)})
    s = params.rest_spacing
    layers = max(1, min(int(layers), int(particles)))
    side = int(np.ceil(np.sqrt(particles / layers)))
    length = side * s
    top = 1.0 + params.particle_radius + 0.05 + layers * s
    lo = np.array([0.0, 0.0, 0.0])
    hi = np.array([1.5 * length + 1.0, top + 2.0, 1.5 * length + 1.0])
    verts, tris = box_solid([-1.0, -1.0, -1.0], [hi[0] + 1.0, 1.0, hi[2] + 1.0])
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(layers), np.arange(side), indexing="ij"), -1)
    grid = grid.reshape(-1, 3)[:particles]
    x = grid * s + np.array([0.5 + 0.5 * s, 1.0 + params.particle_radius + 0.05, 0.5 + 0.5 * s])
    if order == "shuffled":
        x = x[np.random.default_rng(0).permutation(len(x))]
    elif order != "grid":
        raise ValueError(f"dam_break: order={order!r} (grid, shuffled)")
    # The emitter never fires: the block is the whole fluid.
    emitter = EmitterSpec(position=(1.0, 2.0, 1.0), direction=(1.0, 0.0, 0.0), max_particles=particles,
                      start_step=10**9)
    model = Model.from_mesh(verts, tris, emitters=[emitter] * num_worlds, domain_min=lo, domain_max=hi,
                            params=params, suction=SuctionParams(y_goal=top + 1.0), device=device)
    return model, model.state_with_particles(x)


def _median_ms(samples: list[float]) -> float:
    return 1000.0 * statistics.median(samples)


def block_threads(model) -> int:
    """Threads a block of the model's one-block step really has (``SimParams.step_block``; 0: the staged step): on
    the CPU one, unless ``warp.config.enable_cpu_blocks``."""
    b = int(model.params.step_block)
    return b if b == 0 or model.device.is_cuda or wp.config.enable_cpu_blocks else 1


def bench_step(particles: int, iterations: int, device, steps: int = 30, horizon: int = 5, repeats: int = 5,
               order: str = "grid", step_block: int = 0, threads: int = 1) -> dict:
    """Forward step (replayed from a captured graph, and eager) and taped forward+backward step of the dam break,
    median ms per step. The forward steps run in ``mpc.ClosedLoop`` (the nozzle held still), timed step by step.
    With ``threads`` > 1 on the CPU (the staged step) also the forward step split over up to that many threads
    (``pbf.ThreadedStepper``, one per 500 particles as ``mpc.ClosedLoop`` splits it; the record's ``threads``),
    beside the one-thread step in the same run."""
    from hemosuction.mpc import ClosedLoop
    from hemosuction.pbf import Rollout, SolverPBF
    from hemosuction.pbf.threaded import threads_for

    dev = wp.get_device(device)
    with wp.ScopedDevice(dev):
        model, state = dam_break(particles, iterations=iterations, device=dev, order=order, step_block=step_block)
        solver = SolverPBF(model)
        # Suction on (its kernel runs) but at the far corner, away from the fluid, so the count stays N.
        corner = [model.domain_max[0] - 0.5, 1.0, model.domain_max[2] - 0.5]
        asked = int(threads)
        threads = threads_for(model.particle_count, threads) if not dev.is_cuda and not step_block else 1
        fwd = {}
        for mode in ("eager", "graph") + (("threads",) if threads > 1 else ()):
            loop = ClosedLoop(model, solver, eager=(mode == "eager"), threads=threads if mode == "threads" else 1)
            loop.state.assign(state)
            loop.run(5, nozzle=corner, count=False)  # compile, capture, settle the first contacts
            wp.synchronize_device(dev)
            times = []
            clock = [time.perf_counter()]

            def tick(record, times=times, clock=clock):
                wp.synchronize_device(dev)
                now = time.perf_counter()
                times.append(now - clock[0])
                clock[0] = now

            loop.run(steps, nozzle=corner, count=False, observer=tick)
            fwd[mode] = times
            if mode == "threads":
                loop.stepper.close()

        rollout = Rollout(model, horizon, solver=solver)
        u = np.repeat(np.asarray(corner, np.float32)[None], horizon, axis=0)
        rollout.loss_and_grad(loop.state, u)  # compile the adjoints, capture the graph on CUDA
        fb = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            rollout.loss_and_grad(loop.state, u)
            wp.synchronize_device(dev)
            fb.append((time.perf_counter() - t0) / horizon)
        counts = loop.stepper.scratch.neighbor_count.numpy()
    return {
        "benchmark": "step",
        **device_record(dev),
        "particles": int(particles),
        "iterations": int(iterations),
        "scene": "dam break (block 4 layers deep at rest spacing, box half again as wide)",
        "walls": model.wall_model,
        "step_block": int(step_block),
        "block_threads": block_threads(model),
        "particle_order": order,
        "steps_timed": steps,
        "repeats": repeats,
        "particles_active": int(loop.counts_below()[0]),
        "forward_ms": _median_ms(fwd["graph"]),
        "forward_eager_ms": _median_ms(fwd["eager"]),
        "threads": threads,
        **({"threads_asked": asked, "threads_note": _threads_note(asked, threads, dev, step_block,
                                                                  model.particle_count)}
           if asked != threads else {}),
        **({"forward_threads_ms": _median_ms(fwd["threads"]),
            "threads_speedup": statistics.median(fwd["graph"]) / statistics.median(fwd["threads"])}
           if threads > 1 else {}),
        "forward_backward_ms": _median_ms(fb),
        "forward_backward_horizon": horizon,
        "backward_to_forward": statistics.median(fb) / statistics.median(fwd["graph"]),
        "mean_neighbors": float(counts[counts > 0].mean()) if np.any(counts > 0) else 0.0,
        **graph_record(rollout.use_graph, dev),
    }


def _threads_note(asked: int, used: int, device, step_block: int, particles: int) -> str:
    """Why a forward step ran on fewer threads than ``--threads`` asked for (``pbf.threads_for``'s limits)."""
    from hemosuction.pbf import cpu_threads
    from hemosuction.pbf.threaded import MIN_SHARE

    if device.is_cuda:
        return "a GPU step runs on one host thread"
    if step_block:
        return "the block step (--step-block) runs on one thread"
    return (f"at most the {cpu_threads()} core(s) this process may use and one thread per {MIN_SHARE} particles "
            f"({particles} here)")


def graph_record(use_graph: bool, device) -> dict:
    """How the timed launches ran: ``captured_graph`` (replayed from one capture, on any device) and ``cuda_graph``
    (that capture is a CUDA graph, so true only on a GPU; a CPU capture replays the recorded launches in order)."""
    return {"captured_graph": bool(use_graph), "cuda_graph": bool(use_graph) and wp.get_device(device).is_cuda}


def emit(record: dict) -> None:
    print(json.dumps(record), flush=True)


def mpc_fixture(config: str, device, worlds: int = 1, walls: str = "auto", neighbor_skin: float | None = None,
                step_block: int = 0):
    """A filled cavity and an MPC controller for ``bench mpc``, in ``worlds`` identical independent worlds (B MPC
    problems solved in the same launches).

    ``authors``: case1 as the authors' code ran it (``mpc.Episode``: 201 particles after the 200-step warm-up, at
    most 500; h = 10, 21 iterations). ``paper``: the paper's size, N = 2000 particles: the dam-break pool of
    ``bench step`` (case1's cavity cannot hold 2000 particles at rest), settled for 100 steps in ``mpc.ClosedLoop``;
    h = 10, 10 iterations. Early stopping is off in both (``stop_loss = 0``). ``walls``: ``SimParams.walls``;
    ``neighbor_skin``: ``SimParams.neighbor_skin`` (None: its default); ``step_block``: ``SimParams.step_block``."""
    from hemosuction.mpc import ClosedLoop, Episode, EpisodeSettings, MPCController, MPCParams, ToolConstraints
    from hemosuction.pbf import SimParams
    from hemosuction.scenes import load_builtin
    from hemosuction.scenes.box import box_scene

    if config == "paper":
        model, state = dam_break(2000, iterations=3, device=device, num_worlds=worlds, walls=walls,
                                 neighbor_skin=neighbor_skin, step_block=step_block)
        loop = ClosedLoop(model)
        loop.state.assign(state)
        loop.run(100, nozzle=np.zeros(3), suction=False, count=False)
        state, solver = loop.state, loop.solver
        lo, hi = model.domain_min, model.domain_max
        scene = box_scene(size=(hi[0] - lo[0], hi[2] - lo[2]), y_goal=float(model.suction.y_goal))
        params = MPCParams(horizon=10, iterations=10, stop_loss=0.0)
        x = state.particle_x.numpy()[state.particle_status.numpy() == 1]
        nozzle = np.array([x[:, 0].mean(), 1.0, x[:, 2].mean()])
    elif config == "authors":
        skin = {} if neighbor_skin is None else {"neighbor_skin": float(neighbor_skin)}
        scene = load_builtin("case1")  # the shipped walls, as `hemosuction run` has them
        params = MPCParams(horizon=10, iterations=21, stop_loss=0.0)
        episode = Episode(scene, "mpc", EpisodeSettings(warmup=200), mpc=params, device=device,
                          emitters=[scene.emitter] * worlds,
                          sim=SimParams(walls=walls, step_block=int(step_block), **skin))
        model, state = episode.model, episode.warm_up()
        nozzle = np.asarray(scene.landmarks.flow_middle, float)
        return model, state, episode.policies[0].controller, nozzle
    else:
        raise ValueError(f"bench mpc: unknown configuration {config!r} (authors, paper)")
    controller = MPCController(model, ToolConstraints.from_scene(scene), params, solver=solver)
    return model, state, controller, nozzle


def bench_mpc(config: str, device, repeats: int = 5, worlds: int = 1, walls: str = "sdf",
              neighbor_skin: float | None = None, step_block: int = 0) -> dict:
    """Median wall time of one MPC control step (Algorithm 2: every iteration runs the horizon forward and back).

    Early stopping is off (``stop_loss = 0``), so every step runs all its iterations: the worst case. The timed
    steps all start from the same state; the rows their horizon keeps (``SimParams.neighbor_skin``) are forgotten
    before each, so that its first iteration searches every step, as a run's new state mostly makes it do (the
    worst case again); ``neighbor_searches``: the searches of the timed steps over their steps × iterations."""
    dev = wp.get_device(device)
    with wp.ScopedDevice(dev):
        model, state, controller, nozzle = mpc_fixture(config, dev, worlds, walls, neighbor_skin, step_block)
        controller.reset(nozzle)
        controller.act(state, nozzle)  # compile, capture the graph
        searches = controller.rollout.neighbor_searches
        times = []
        for _ in range(repeats):
            controller.rollout.forget_neighbors()
            wp.synchronize_device(dev)
            t0 = time.perf_counter()
            target, info = controller.act(state, nozzle)
            wp.synchronize_device(dev)
            times.append(time.perf_counter() - t0)
    p = controller.params
    return {
        "benchmark": "mpc",
        **device_record(dev),
        "config": config,
        "scene": "case1" if config == "authors" else "dam-break pool",
        "worlds": int(model.num_worlds),
        "walls": model.wall_model,
        "wall_cell": model.params.wall_cell if model.walls is not None else None,
        "particles_active": int(model.status_counts(state)[0, 1]),
        "particle_slots": int(model.particle_count),
        "horizon": p.horizon,
        "iterations": p.iterations,
        "neighbor_skin": model.params.neighbor_skin,
        "step_block": int(model.params.step_block),
        "block_threads": block_threads(model),
        "neighbor_rows_kept": any(s.neighbor_cache is not None for s in controller.rollout.scratch),
        "neighbor_searches": (controller.rollout.neighbor_searches - searches) / (repeats * p.horizon * p.iterations)
        if any(s.neighbor_cache is not None for s in controller.rollout.scratch) else None,
        "control_step_ms": _median_ms(times),
        "per_iteration_ms": _median_ms(times) / p.iterations,
        "repeats": repeats,
        **graph_record(controller.rollout.use_graph, dev),
        "updates_skipped": int(info.skipped),  # non-finite loss or gradient: a timing of a broken descent if > 0
        "authors_cpu_control_step_ms": 3750.0 if config == "authors" else None,
    }


def _cuda_operation_name(name: str) -> str:
    """A CUDA activity's name as the CPU profile names it: ``forward kernel find_contacts_087d7a60`` is
    ``find_contacts``, ``backward kernel apply_contacts_…`` is ``apply_contacts (backward)``, memsets ``memset``."""
    import re

    m = re.fullmatch(r"(forward|backward) kernel (\w+?)(_[0-9a-f]{8})?", name)
    if m:
        return m.group(2) + (" (backward)" if m.group(1) == "backward" else "")
    return "memset" if name.startswith("memset") else name


def bench_profile(config: str, device, repeats: int = 3, walls: str = "sdf", neighbor_skin: float | None = None) -> dict:
    """Where one MPC iteration's time goes (``config`` as ``bench mpc``): the horizon forward and backward run
    eagerly, every kernel launch, memset, copy and scan counted and timed. On a GPU the times are Warp's CUDA
    activity timers (device time of each operation); on the CPU each launch is timed as it runs (kernels run
    synchronously there; the times include Warp's launch overhead). ``operations_per_iteration`` is what a captured
    graph holds as nodes (the CUDA scan adds a few of its own), the figure that bounds a GPU iteration from below.
    The profiled pass runs ``repeats`` times; counts and times are per iteration (means). It repeats the pass before
    it, so with kept neighbour rows (``SimParams.neighbor_skin`` > 0) it is an iteration that finds them
    all still whole and searches nothing, as most of the MPC's iterations do (``neighbor_searches``: the searches
    of a profiled pass; ``bench mpc`` counts those of whole control steps)."""
    import collections

    dev = wp.get_device(device)
    with wp.ScopedDevice(dev):
        model, state, controller, nozzle = mpc_fixture(config, dev, walls=walls, neighbor_skin=neighbor_skin)
        r = controller.rollout
        u = np.repeat(np.asarray(nozzle, np.float32)[None], r.horizon, axis=0)
        r.loss_and_grad(state, u)  # compile, capture
        replay = []
        for _ in range(repeats):
            wp.synchronize_device(dev)
            t0 = time.perf_counter()
            r.loss_and_grad(state, u)
            wp.synchronize_device(dev)
            replay.append(time.perf_counter() - t0)
        ops: dict = collections.defaultdict(lambda: [0, 0.0])
        searches = r.neighbor_searches
        if dev.is_cuda:
            with wp.ScopedTimer("profile", print=False, synchronize=True, cuda_filter=wp.TIMING_ALL) as timer:
                for _ in range(repeats):
                    r.forward_backward()
            for res in timer.timing_results:
                name = _cuda_operation_name(res.name)
                ops[name][0] += 1
                ops[name][1] += res.elapsed
            timing = "CUDA activity timers (device time)"
        else:
            timing = "host clock around each operation (CPU kernels run synchronously; includes launch overhead)"
            launch, zero, scan = wp.launch, wp.array.zero_, wp.utils.array_scan

            def timed(name, fn):
                def call(*args, **kwargs):
                    t0 = time.perf_counter()
                    out = fn(*args, **kwargs)
                    key = name(args, kwargs)
                    ops[key][0] += 1
                    ops[key][1] += 1000.0 * (time.perf_counter() - t0)
                    return out
                return call

            wp.launch = timed(lambda a, k: (a[0] if a else k["kernel"]).key + (" (backward)" if k.get("adjoint")
                                                                                 else ""), launch)
            wp.array.zero_ = timed(lambda a, k: "memset", zero)
            wp.utils.array_scan = timed(lambda a, k: "scan", scan)
            try:
                for _ in range(repeats):
                    r.forward_backward()
            finally:
                wp.launch, wp.array.zero_, wp.utils.array_scan = launch, zero, scan
        searches = (r.neighbor_searches - searches) / repeats
    ops = {k: [v[0] // repeats, v[1] / repeats] for k, v in ops.items()}  # per iteration (mean over the repeats)
    top = sorted(ops.items(), key=lambda kv: -kv[1][1])
    return {
        "benchmark": "profile",
        **device_record(dev),
        "config": config,
        "walls": model.wall_model,
        "particles_active": int(model.status_counts(state)[0, 1]),
        "particle_slots": int(model.particle_count),
        "horizon": r.horizon,
        "neighbor_skin": model.params.neighbor_skin,
        "neighbor_searches": searches,
        "iteration_graph_ms": _median_ms(replay),
        "operations_per_iteration": int(sum(v[0] for v in ops.values())),
        "profiled_ms": float(sum(v[1] for v in ops.values())),
        "timing": timing,
        "operations": [{"name": k, "count": v[0], "ms": round(v[1], 4)} for k, v in top],
    }


def bench_start(device, samples: int = 10, lookahead: int = 10, iterations: int = 21, horizon: int = 10) -> dict:
    """Algorithm 3 on case1: ``samples`` candidates batched as worlds vs one at a time, and a single candidate."""
    from hemosuction.mpc import Episode, EpisodeSettings, MPCParams, select_start
    from hemosuction.scenes import load_builtin

    dev = wp.get_device(device)
    with wp.ScopedDevice(dev):
        params = MPCParams(horizon=horizon, iterations=iterations, stop_loss=0.0)
        episode = Episode(load_builtin("case1"), "mpc", EpisodeSettings(warmup=200), mpc=params, device=dev)
        model, state, c = episode.model, episode.warm_up(), episode.constraints
        select_start(model, state, c, params, samples=2, lookahead=1, batched=True)  # compile
        select_start(model, state, c, params, samples=samples, lookahead=1, batched=True)

        def timed(**kw):
            t0 = time.perf_counter()
            result = select_start(model, state, c, params, lookahead=lookahead, seed=0, **kw)
            wp.synchronize_device(dev)
            return time.perf_counter() - t0, result

        t_one, _ = timed(samples=1, batched=True)
        t_batched, rb = timed(samples=samples, batched=True)
        t_serial, rs = timed(samples=samples, batched=False)
    return {
        "benchmark": "start",
        **device_record(dev),
        "scene": "case1",
        "samples": samples,
        "lookahead": lookahead,
        "horizon": horizon,
        "iterations": iterations,
        "one_candidate_s": t_one,
        "batched_s": t_batched,
        "one_at_a_time_s": t_serial,
        "batched_over_one": t_batched / t_one,
        "serial_over_batched": t_serial / t_batched,
        "same_choice": bool(rb.best_index == rs.best_index),
    }


def bench_policy(device, policies=("mpc", "mpc-global"), scene: str = "case1", steps: int = 100,
                 warmup: int = 200, horizon: int = 10, iterations: int = 21, neighbor_skins=(None,),
                 step_blocks=(0,)) -> list[dict]:
    """Wall time per control step of whole episodes (``mpc.Episode``: the warm-up, then ``steps`` control steps from
    the scene's suction start, Algorithm 3 skipped), for each policy (and ``SimParams.neighbor_skin``, None: its
    default, and ``SimParams.step_block``) from the same filled cavity, in one run: the median step and the mean
    (which carries what a policy does only now and then, e.g. ``mpc-global``'s look-aheads); ``neighbor_searches``:
    the searches of the MPC's horizon over its steps × iterations × horizon (kept rows; 0 without)."""
    from hemosuction.mpc import Episode, EpisodeSettings, MPCParams
    from hemosuction.pbf import SimParams
    from hemosuction.scenes import resolve

    dev = wp.get_device(device)
    records = []
    with wp.ScopedDevice(dev):
        sc = resolve(scene)
        settings = EpisodeSettings(warmup=warmup, steps=steps, horizon=horizon, iterations=iterations,
                                   start_samples=0)
        for name, skin, block in [(n, k, b) for n in policies for k in neighbor_skins for b in step_blocks]:
            params = MPCParams(horizon=horizon, iterations=iterations, stop_loss=0.0)
            sim = SimParams(step_block=int(block)) if skin is None else SimParams(neighbor_skin=float(skin),
                                                                                  step_block=int(block))
            episode = Episode(sc, name, settings, mpc=params, device=dev, sim=sim)
            episode.warm_up()
            times = []
            clock = [0.0]

            def tick(record, times=times, clock=clock):
                wp.synchronize_device(dev)
                now = time.perf_counter()
                if clock[0]:
                    times.append(now - clock[0])
                clock[0] = now

            clock[0] = time.perf_counter()
            result = episode.run(observer=tick)[0][0]
            policy = episode.policies[0]
            looks = getattr(policy, "decisions", [])
            controller = getattr(policy, "controller", None)
            searches = controller.rollout.neighbor_searches if controller is not None else 0
            records.append({
                "benchmark": "policy", **device_record(dev), "policy": name, "scene": sc.name, "steps": steps,
                "horizon": horizon, "iterations": iterations, "early_stop": False,
                "neighbor_skin": sim.neighbor_skin, "neighbor_searches": searches / (steps * iterations * horizon),
                "step_block": sim.step_block, "block_threads": block_threads(episode.model),
                "step_ms_median": _median_ms(times[1:]), "step_ms_mean": 1000.0 * float(np.mean(times[1:])),
                "looks": len(looks), "moves": int(sum(d["go"] for d in looks)),
                "residual": float(result.metrics.residual),
                "note": "the first control step (compilation, graph capture) is left out",
            })
    base = next((r for r in records if r["policy"] == "mpc"), None)
    for r in records:
        if base is not None:
            r["mean_over_mpc"] = r["step_ms_mean"] / base["step_ms_mean"]  # the first mpc record's
        same = next((b for b in records if b["policy"] == "mpc" and b["step_block"] == r["step_block"]
                     and b["neighbor_skin"] == r["neighbor_skin"]), None)
        if same is not None:
            r["mean_over_mpc_same_step"] = r["step_ms_mean"] / same["step_ms_mean"]  # mpc's with the same step

    return records


CORRECT_TARGET = (0.2, 10)
"""Issue 17's target for the correction's cost: at most this share of this many control steps."""


def bench_correct(device, scene: str = "case1", modes=("masks", "identify"), steps: int = 30, warmup: int = 200,
                  horizon: int = 10, iterations: int = 21, correct_every: int = 10, policy: str = "mpc",
                  progress=None):
    """What correcting the controller's simulation from the camera costs beside a control step, from twin runs
    (``mpc.run_twin``: ``steps`` control steps from the scene's suction start, Algorithm 3 skipped, a correction
    every ``correct_every``). Yields one record per mode as it finishes: the controller's control step (its policy
    and its simulation; the true simulation and its camera are the world's; the first step, which compiles, left
    out), a correction's mean time (and the adhesion's identification in it, run ``identify``; the one at t0 apart)
    and ``share_at_k`` = a correction ÷ (``correct_every`` control steps). ``progress(mode, i, n)`` before each."""
    from hemosuction.mpc import EpisodeSettings
    from hemosuction.mpc.twin import TwinSettings, run_twin
    from hemosuction.scenes import resolve

    dev = wp.get_device(device)
    modes = list(dict.fromkeys(modes))  # each once
    with wp.ScopedDevice(dev):
        sc = resolve(scene)
        settings = EpisodeSettings(warmup=warmup, steps=steps, horizon=horizon, iterations=iterations,
                                   start_samples=0)
        for i, mode in enumerate(modes):
            if progress is not None:
                progress(mode, i, len(modes))
            result = run_twin(sc, mode, settings, TwinSettings(correct_every=correct_every), policy=policy,
                              device=dev)
            wall = result.wall_time
            done = [c for c in result.corrections if c["step"] > 0 and "skipped" not in c]
            later = max(steps - 1, 1)  # the control steps after the first
            control_ms = 1000.0 * (wall["control"] - wall["truth"] - wall["first_step"]) / later
            correction_ms = 1000.0 * wall["correction"] / len(done) if done else None
            yield {
                "benchmark": "correct", **device_record(dev), "scene": sc.name, "scene_source": str(scene),
                "mode": mode, "policy": policy, "steps": steps, "horizon": horizon, "iterations": iterations,
                "correct_every": correct_every, "corrections": len(done),
                "control_step_ms": control_ms,
                "policy_step_ms": 1000.0 * (wall["policy"] - wall["first_policy_step"]) / later,
                "first_control_step_ms": 1000.0 * wall["first_step"],
                "correction_ms": correction_ms,
                "identification_ms": 1000.0 * wall["identification"] / len(done)
                if done and "identification" in wall else None,
                "first_correction_ms": 1000.0 * wall["first_correction"],
                "share_at_k": correction_ms / (correct_every * control_ms) if done else None,
                "target_share": CORRECT_TARGET[0],
                "target_k": CORRECT_TARGET[1],
                "truth_residual": float(result.metrics.residual),
                "note": "control_step_ms: the controller's control step (its policy, policy_step_ms, and its own "
                        "simulation's step; the true simulation and its camera left out), mean over the steps after "
                        "the first (first_control_step_ms, which compiles); correction_ms: mean over the corrections "
                        "in the loop (first_correction_ms: the one at t0, before it); share_at_k: correction_ms / "
                        "(correct_every x control_step_ms); the target is target_share at k = target_k; "
                        "truth_residual: the true cavity's blood left at the end over its blood at t0 (a fraction)",
            }


def _per_step_ms(dev, step, steps: int) -> float:
    """Median wall time of ``step()`` [ms], the device synchronised after each."""
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        wp.synchronize_device(dev)
        times.append(time.perf_counter() - t0)
    return _median_ms(times)


def bench_env(device, scene: str = "case1", worlds=(1, 64), steps: int = 50, warmup: int = 200,
              observation: str = "image") -> list[dict]:
    """The Gymnasium environments' cost per step beside the solver's own step, in one run (``hemosuction.envs``).

    ``single``: ``SuctionEnv.step`` (random actions within the step limit) against, from the same filled cavity,
    the replayed ``SolverPBF.step`` graph the env runs and the eager ``SolverPBF.step``; the overhead is the env's
    median over the graph's, less 1 (``overhead_over_eager`` likewise over the eager step's, which is below 0 where
    the env's replayed graph beats the eager step: -0.5 is half its time). ``vector``: ``SuctionVectorEnv.step`` for each B in ``worlds``, and its ratio to B = 1.
    Needs the ``gym`` extra (gymnasium)."""
    from hemosuction.envs import SuctionEnv, SuctionVectorEnv
    from hemosuction.pbf import SolverPBF

    dev = wp.get_device(device)
    records = []
    rng = np.random.default_rng(0)
    with wp.ScopedDevice(dev):
        env = SuctionEnv(scene, warmup=warmup, max_steps=10 * steps + 10, observation=observation, device=dev)
        env.reset(seed=0)
        w = env.worlds
        filled = w.model.state()
        filled.assign(w.loop.state)
        actions = rng.uniform(-w.max_step, w.max_step, (2 * steps + 5, 3))
        moves = iter(actions)
        for _ in range(5):  # compile, capture
            env.step(next(moves))
        env_ms = _per_step_ms(dev, lambda: env.step(next(moves)), steps)
        # The same step without the env: the graph the env replays, and the solver called directly.
        stepper, control = w.loop.stepper, w.loop.control
        a, b = w.model.state(), w.model.state()
        a.assign(filled)
        control.set_nozzle(w.nozzle)
        pair = [a, b]

        def graph_step():
            stepper.step(pair[0], pair[1])
            pair.reverse()

        for _ in range(3):
            graph_step()
        graph_ms = _per_step_ms(dev, graph_step, steps)
        solver = SolverPBF(w.model)
        a.assign(filled)
        scratch = solver.make_scratch(requires_grad=False)

        def eager_step():
            solver.step(pair[0], pair[1], control, scratch=scratch)
            pair.reverse()

        eager_step()
        eager_ms = _per_step_ms(dev, eager_step, steps)
        records.append({
            "benchmark": "env", **device_record(dev), "kind": "single", "scene": scene, "observation": observation,
            "image_shape": list(w.blood_map.shape) if w.blood_map is not None else None,
            "particles_active": int(w.model.status_counts(w.loop.state)[0, 1]),
            "particle_slots": int(w.model.particle_count), "steps_timed": steps,
            "env_step_ms": env_ms, "solver_step_graph_ms": graph_ms, "solver_step_eager_ms": eager_ms,
            "overhead_over_graph": env_ms / graph_ms - 1.0, "overhead_over_eager": env_ms / eager_ms - 1.0,
        })
        base = None
        for count in worlds:
            vec = SuctionVectorEnv(int(count), scene, warmup=warmup, max_steps=10 * steps + 10,
                                   observation=observation, device=dev)
            vec.reset(seed=0)
            batch = rng.uniform(-vec.worlds.max_step, vec.worlds.max_step, (2 * steps + 5, int(count), 3))
            moves = iter(batch)
            for _ in range(5):
                vec.step(next(moves))
            ms = _per_step_ms(dev, lambda: vec.step(next(moves)), steps)
            base = ms if base is None and int(count) == int(worlds[0]) else base
            records.append({
                "benchmark": "env", **device_record(dev), "kind": "vector", "scene": scene, "observation": observation,
                "worlds": int(count), "particle_slots": int(vec.worlds.model.particle_count),
                "particles_active": int(vec.worlds.model.status_counts(vec.worlds.loop.state)[:, 1].sum()),
                "steps_timed": steps, "step_ms": ms, "per_world_ms": ms / int(count),
                f"over_{int(worlds[0])}_worlds": ms / base,
            })
    return records


def find_peer_script() -> str | None:
    """``shared/peers/splishsplash_pbf.py`` beside the project checkout, if there is one."""
    import pathlib

    here = pathlib.Path(__file__).resolve()
    for base in [pathlib.Path.cwd(), *pathlib.Path.cwd().parents, *here.parents]:
        for candidate in (base / "shared" / "peers" / "splishsplash_pbf.py",
                          base.parent / "shared" / "peers" / "splishsplash_pbf.py"):
            if candidate.is_file():
                return str(candidate)
    return None


def bench_peer(device, side: int = 13, iterations: int = 3, peer_python: str | None = None,
               peer_script: str | None = None, threads: int = 2, steps: int = 30, rounds: int = 3) -> dict:
    """The project's forward step beside SPlisHSPlasH's PBF at the same particle count and iterations, in one run:
    ``rounds`` times the peer then ours, alternating, so that a slow spell of a shared machine falls on both; the
    medians over the rounds and their ratio, and each round's.

    Skips (``"skipped"`` says why) when the peer script or ``pysplishsplash`` is missing."""
    import os
    import subprocess
    import sys

    script = peer_script or os.environ.get("HEMOSUCTION_PEER_SCRIPT") or find_peer_script()
    python = peer_python or os.environ.get("HEMOSUCTION_PEER_PYTHON") or (
        "/tmp/peer/bin/python" if os.path.exists("/tmp/peer/bin/python") else sys.executable)
    record = {"benchmark": "peer", **device_record(device), "peer": "SPlisHSPlasH PBF", "peer_python": python}
    if not script:
        return {**record, "skipped": "peer script splishsplash_pbf.py not found (--peer-script)"}
    # find_spec, not import: the wheel's bundled GL libraries can crash a plain import (the peer script preloads them)
    try:
        probe = subprocess.run(
            [python, "-c", "import importlib.util, sys; sys.exit(importlib.util.find_spec('pysplishsplash') is None)"],
            capture_output=True, text=True,
        )
    except OSError as exc:  # e.g. HEMOSUCTION_PEER_PYTHON naming no program
        return {**record, "skipped": f"the peer's python {python} cannot be run: {exc.strerror or exc}"}
    if probe.returncode != 0:
        return {**record, "skipped": f"pysplishsplash is not installed for {python} "
                                     "(python3 -m venv /tmp/peer && /tmp/peer/bin/pip install pysplishsplash)"}
    per_round = []
    for _ in range(int(rounds)):
        proc = subprocess.run([python, script, "--side", str(side), "--iterations", str(iterations),
                               "--threads", str(threads)], capture_output=True, text=True, timeout=1800)
        lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
        if proc.returncode != 0 or not lines:
            said = (proc.stderr or proc.stdout).strip()[-500:]
            why = f"exit {proc.returncode}" if proc.returncode != 0 else "exit 0 without a JSON line on its output"
            return {**record, "skipped": f"the peer failed ({why})" + (f": {said}" if said else "")}
        peer = json.loads(lines[-1])
        ours = bench_step(int(peer["particles"]), iterations, device, steps=steps, horizon=2, repeats=2,
                          threads=threads)
        ours_ms = ours.get("forward_threads_ms", ours["forward_ms"])  # on as many threads as the peer
        per_round.append({"peer_ms_per_step": float(peer["ms_per_step"]), "forward_ms": ours_ms,
                          "forward_one_thread_ms": ours["forward_ms"],
                          "ratio_ours_over_peer": ours_ms / float(peer["ms_per_step"])})
    peer_ms = statistics.median(r["peer_ms_per_step"] for r in per_round)
    ours_ms = statistics.median(r["forward_ms"] for r in per_round)
    one_ms = statistics.median(r["forward_one_thread_ms"] for r in per_round)
    ratios = [r["ratio_ours_over_peer"] for r in per_round]
    return {
        **record,
        "particles": ours["particles"],
        "iterations": iterations,
        "peer_threads": threads,
        "threads": ours["threads"],
        "peer_dt": 0.005,
        "rounds": len(per_round),
        "peer_ms_per_step": peer_ms,
        "forward_ms": ours_ms,
        "ratio_ours_over_peer": ours_ms / peer_ms,
        "forward_one_thread_ms": one_ms,
        "ratio_one_thread_over_peer": one_ms / peer_ms,
        "ratio_min": min(ratios),
        "ratio_max": max(ratios),
        "per_round": per_round,
        "note": "ours: the forward step on as many CPU threads as the peer's (pbf.ThreadedStepper; on a GPU, or "
                "with one thread, the captured graph), and on one (forward_one_thread_ms), dt 0.01 s; peer: its own "
                "timer of SimStep; medians over the rounds, each round the peer then ours",
    }
