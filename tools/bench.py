"""Benchmarks: JSON out, the device named in every record, medians over repeats; nothing here asserts on time.

Only Warp and numpy are imported, so ``hemosuction bench`` runs where usd-core and rerun are absent.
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


def dam_break(particles: int, *, iterations: int, device, num_worlds: int = 1):
    """A cube of ``particles`` at rest spacing in the corner of a box that is twice as long: model and state."""
    from hemosuction.pbf import Emitter, Model, SimParams
    from hemosuction.scenes.box import box_solid

    params = SimParams(iterations=iterations)
    s = params.rest_spacing
    side = int(np.ceil(particles ** (1.0 / 3.0)))
    length = side * s
    lo = np.array([0.0, 0.0, 0.0])
    hi = np.array([2.0 * length + 2.0, 1.0 + 3.0 * length + 2.0, length + 1.0])
    verts, tris = box_solid([-1.0, -1.0, -1.0], [hi[0] + 1.0, 1.0, hi[2] + 1.0])
    grid = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:particles]
    x = grid * s + np.array([0.5 + 0.5 * s, 1.0 + params.particle_radius + 0.05, 0.5 + 0.5 * s])
    # The emitter never fires: the block is the whole fluid.
    emitter = Emitter(position=(1.0, 2.0, 1.0), direction=(1.0, 0.0, 0.0), max_particles=particles,
                      start_step=10**9)
    model = Model.from_mesh(verts, tris, emitters=[emitter] * num_worlds, domain_min=lo, domain_max=hi,
                            params=params, device=device)
    return model, model.state_with_particles(x)


def _median_ms(samples: list[float]) -> float:
    return 1000.0 * statistics.median(samples)


def bench_step(particles: int, iterations: int, device, steps: int = 30, horizon: int = 5, repeats: int = 5) -> dict:
    """Forward step and taped forward+backward step of the dam break, median ms per step."""
    from hemosuction.pbf import Rollout, SolverPBF

    dev = wp.get_device(device)
    with wp.ScopedDevice(dev):
        model, state = dam_break(particles, iterations=iterations, device=dev)
        solver = SolverPBF(model)
        control = model.control()
        control.set_nozzle(np.asarray(model.domain_max) * [0.75, 0.0, 0.5] + [0.0, 1.0, 0.0])
        a, b = model.state(), model.state()
        a.assign(state)
        for _ in range(5):  # compile, settle the first contacts
            solver.step(a, b, control)
            a, b = b, a
        wp.synchronize_device(dev)
        fwd = []
        for _ in range(steps):
            t0 = time.perf_counter()
            solver.step(a, b, control)
            wp.synchronize_device(dev)
            fwd.append(time.perf_counter() - t0)
            a, b = b, a

        rollout = Rollout(model, horizon, solver=solver)
        u = np.repeat(control.nozzle_x.numpy()[:1, 0], horizon, axis=0)
        rollout.loss_and_grad(a, u)  # compile the adjoints, capture the graph on CUDA
        fb = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            rollout.loss_and_grad(a, u)
            wp.synchronize_device(dev)
            fb.append((time.perf_counter() - t0) / horizon)
        counts = solver._scratch.neighbor_count.numpy()
    return {
        "benchmark": "step",
        **device_record(dev),
        "particles": int(particles),
        "iterations": int(iterations),
        "scene": "dam break (cube at rest spacing, box twice as long)",
        "steps_timed": steps,
        "forward_ms": _median_ms(fwd),
        "forward_backward_ms": _median_ms(fb),
        "forward_backward_horizon": horizon,
        "backward_to_forward": statistics.median(fb) / statistics.median(fwd),
        "mean_neighbors": float(counts[counts > 0].mean()) if np.any(counts > 0) else 0.0,
        "cuda_graph": bool(rollout.use_graph),
    }


def emit(record: dict) -> None:
    print(json.dumps(record), flush=True)
