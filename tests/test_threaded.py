"""The forward step split over CPU threads (pbf/threaded.py) is the one-thread step, bit for bit."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from hemosuction import kernels as K
from hemosuction.mpc import ClosedLoop
from hemosuction.pbf import GraphStepper, Model, SimParams, SolverPBF, ThreadedStepper
from hemosuction.pbf.threaded import (
    ROW_KERNELS, PlannedLaunch, cpu_threads, particle_ranges, segments, takes_range, threads_for,
)
from hemosuction.scenes.box import box_scene


def bleeding_box(params: SimParams | None = None, worlds: int = 1, particles: int = 90) -> Model:
    """A box that a bleed fills from the first step (emission, walls, neighbours, suction: every stage runs)."""
    scene = box_scene(size=(5.0, 4.0), max_particles=particles)
    return Model.from_scene(scene, params=params, num_worlds=worlds)


def steps_with(make_stepper, model: Model, steps: int = 60) -> dict:
    """``steps`` steps of every world, the nozzle moving and the suction on for the last third."""
    solver = SolverPBF(model)
    control = model.control()
    stepper = make_stepper(solver, control)
    a, b = model.state(), model.state()
    for k in range(steps):
        control.suction = k >= 2 * steps // 3
        control.set_nozzle([2.0 + 0.02 * k, 1.0, 2.0])
        stepper.step(a, b)
        a, b = b, a
    if hasattr(stepper, "close"):
        stepper.close()
    return a.to_numpy()


@pytest.mark.filterwarnings("ignore:ThreadedStepper. 3 threads")
@pytest.mark.parametrize("threads", [2, 3])
@pytest.mark.parametrize("case", ["grid walls", "mesh walls, 2 worlds", "viscosity, suction each iteration"])
def test_threaded_step_equals_the_one_thread_step_bit_for_bit(case, threads):
    """Split over 2 or 3 threads (ranges of unequal size, across the worlds' boundary), a bleeding box with the
    suction acting gives the same state, every array, bit for bit, as the captured one-thread step."""
    params, worlds = SimParams(), 1
    if case.startswith("mesh"):
        params, worlds = SimParams(walls="mesh"), 2
    elif case.startswith("viscosity"):
        params = SimParams(xsph_viscosity=0.05, vorticity_epsilon=0.01, suction_each_iteration=True)
    model = bleeding_box(params, worlds)
    one = steps_with(lambda s, c: GraphStepper(s, c), model)
    split = steps_with(lambda s, c: ThreadedStepper(s, c, threads=threads), model)
    assert (one["particle_status"] > 0).sum() > 40 * worlds  # it bled
    assert (one["particle_status"] == 2).any()  # the suction removed some
    for key in one:
        np.testing.assert_array_equal(one[key], split[key], err_msg=key)


def test_closed_loop_on_two_threads_counts_the_same_curve():
    """``ClosedLoop(threads=2)`` on a model of 1 000 particles or more runs the same episode as one thread: the same
    remaining-blood counts; on a smaller one it keeps one thread (the split would cost more than it saves)."""
    model = bleeding_box(worlds=12)  # 1 080 particles
    runs = []
    for threads in (1, 2):
        with ClosedLoop(model, threads=threads) as loop:
            assert loop.threads == min(threads, cpu_threads())  # (one thread on a one-core machine)
            assert isinstance(loop.stepper, ThreadedStepper if loop.threads > 1 else GraphStepper)
            loop.run(40, nozzle=[2.5, 3.0, 2.0], suction=False, count=False)
            runs.append(loop.run(30, nozzle=[2.5, 1.2, 2.0]))
    np.testing.assert_array_equal(runs[0].below, runs[1].below)
    assert (runs[0].below[-1] < runs[0].below[0]).all()
    small = ClosedLoop(bleeding_box(), threads=2)
    assert small.threads == 1 and isinstance(small.stepper, GraphStepper)
    assert threads_for(1728, 2) == min(2, cpu_threads()) and threads_for(90, 4) == 1
    assert threads_for(1728, 8) == min(3, cpu_threads())  # one per 500 particles, and no more than the cores


def test_the_thread_count_is_checked_by_name():
    model = bleeding_box()
    for bad in (0, -1, "2", 2.5, True):
        with pytest.raises(ValueError, match=r"ClosedLoop: threads must be an integer >= 1 \(or None: every core\)"):
            ClosedLoop(model, threads=bad)
    assert ClosedLoop(model, threads=None).threads == threads_for(model.particle_count, cpu_threads())
    with pytest.warns(UserWarning, match="threads on .* cores"):
        ThreadedStepper(SolverPBF(model), model.control(), threads=cpu_threads() + 1)


def test_a_stepper_nobody_holds_ends_its_workers():
    """Loops made and dropped without ``close`` leave no waiting threads (the workers do not hold the stepper)."""
    import gc

    def workers():
        return [w for w in threading.enumerate() if w.name.startswith("hemosuction-step-")]

    model = bleeding_box(worlds=12)
    assert not workers()
    for _ in range(3):
        loop = ClosedLoop(model, threads=2)
        loop.run(2, nozzle=[2.5, 3.0, 2.0], suction=False, count=False)
        assert len(workers()) == 1
        del loop
        gc.collect()
        for worker in workers():
            worker.join(timeout=10.0)  # a collected stepper's barrier was aborted: its worker returns
        assert not workers()


def test_a_gathering_kernel_starts_a_segment_and_row_kernels_join_one():
    """The cut: each split launch of a kernel that reads other particles' rows opens a segment (a barrier before
    it); a row kernel joins the open split segment; anything else is a segment of its own, on thread 0 only."""
    model = bleeding_box(SimParams(iterations=2))
    solver = SolverPBF(model)
    control = model.control()
    scratch = solver.make_scratch(requires_grad=False)
    plan = solver.plan_step(model.state(), model.state(), control, scratch)
    kinds = []
    for e in plan.entries:
        if isinstance(e, PlannedLaunch) and takes_range(e.kernel):
            kinds.append("row" if e.kernel in ROW_KERNELS else "gather")
        else:
            kinds.append("serial")
    opened = []  # the kind of each segment the cut opens
    for kind in kinds:
        if kind == "serial":
            if not opened or opened[-1] != "serial":
                opened.append("serial")
        elif not opened or opened[-1] == "serial" or kind == "gather":
            opened.append("split")
    work = segments(plan, model.particle_count, 2, model.device)
    assert len(work) == len(opened)
    for kind, segment in zip(opened, work):
        assert segment[0] is not None
        assert (segment[1] is None) == (kind == "serial")  # thread 1 has no part in the serial segments
    assert kinds.count("gather") == 1 + 2 * 2  # the neighbour search, then density and Δx sums of each iteration
    gathers = {e.kernel for e in plan.entries if isinstance(e, PlannedLaunch) and takes_range(e.kernel)
               and e.kernel not in ROW_KERNELS}
    assert gathers == {K.find_neighbors, K.accumulate_density, K.accumulate_delta}
    assert K.bin_particles in {e.kernel for e in plan.entries if isinstance(e, PlannedLaunch)}
    assert not takes_range(K.bin_particles)  # it adds with atomics, which are plain adds on a CPU: never split


def test_particle_ranges_cover_every_particle_once():
    for n, t in [(10, 3), (7, 2), (2, 4), (1728, 2)]:
        ranges = particle_ranges(n, t)
        covered = np.concatenate([np.arange(lo, hi) for lo, hi in ranges])
        np.testing.assert_array_equal(covered, np.arange(n))
        assert len(ranges) == min(n, t)


def test_a_worker_that_fails_is_reported_and_the_stepper_steps_again():
    model = bleeding_box()
    solver = SolverPBF(model)
    stepper = ThreadedStepper(solver, model.control(), threads=2)
    a, b = model.state(), model.state()
    stepper.step(a, b)
    (work, _, _), = stepper._plans.values()

    def broken():
        raise FloatingPointError("boom")

    good, work[3][1] = work[3][1], broken
    before = threading.active_count()
    with pytest.raises(RuntimeError, match="worker thread failed.*boom"):
        stepper.step(a, b)
    assert threading.active_count() <= before - 1  # the worker ended, none is left waiting
    work[3][1] = good
    stepper.step(a, b)  # a new worker
    stepper.close()
    assert threading.active_count() <= before - 1


def test_an_interrupt_during_a_step_ends_the_workers():
    """Ctrl-C while the calling thread runs its share: the interrupt propagates and no worker is left blocked."""
    model = bleeding_box()
    stepper = ThreadedStepper(SolverPBF(model), model.control(), threads=2)
    a, b = model.state(), model.state()
    stepper.step(a, b)
    before = threading.active_count()
    (work, _, _), = stepper._plans.values()

    def interrupted():
        raise KeyboardInterrupt

    work[2][0] = interrupted
    with pytest.raises(KeyboardInterrupt):
        stepper.step(a, b)
    assert threading.active_count() == before - 1


def test_what_cannot_be_split_is_refused_by_name():
    model = bleeding_box()
    with pytest.raises(ValueError, match="ThreadedStepper: threads must be an integer >= 1"):
        ThreadedStepper(SolverPBF(model), model.control(), threads=0)
    kept = SolverPBF(bleeding_box(SimParams(neighbor_skin=0.1)))
    with pytest.raises(ValueError, match="keeps its neighbour rows"):
        kept.plan_step(kept.model.state(), kept.model.state(), kept.model.control(),
                       kept.make_scratch(requires_grad=False, keep_neighbors=True))
    block = bleeding_box(replace(SimParams(), step_block=32))
    with pytest.raises(ValueError, match="step_block"):
        ThreadedStepper(SolverPBF(block), block.control(), threads=2)


def test_a_kernel_over_a_range_writes_only_that_range():
    """``first`` offsets the particle index: predict_positions over particles 3 and 4 leaves the others."""
    import warp as wp

    x = wp.array(np.arange(24, dtype=np.float32).reshape(8, 3), dtype=wp.vec3)
    v = wp.zeros(8, dtype=wp.vec3)
    out = wp.array(np.full((8, 3), -1.0, np.float32), dtype=wp.vec3)
    wp.launch(K.predict_positions, 2, inputs=[3, wp.vec3(0.0, -10.0, 0.0), 0.1, x, v, wp.ones(8, dtype=int)],
              outputs=[out])
    got = out.numpy()
    assert (got[[0, 1, 2, 5, 6, 7]] == -1.0).all()
    np.testing.assert_allclose(got[3:5], x.numpy()[3:5] + [0.0, -0.1, 0.0], atol=1e-6)
