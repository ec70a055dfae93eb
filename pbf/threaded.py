"""The forward step on several CPU cores: ``SolverPBF.step``'s launches split over Python threads.

Warp runs a CPU launch on one core, in a loop over its threads, and releases the GIL while it runs. So a step can use
``threads`` cores if each launch over the particles is split into ``threads`` launches over disjoint ranges, run at
the same time from as many Python threads. The kernels that can be split take the first particle of their range as
their first parameter (``first``; 0 for a whole launch), and write only the rows of their own particles.

The step is recorded once as a ``StepPlan`` (the solver's launches in order, not run), then cut into segments that
every thread runs its share of, with a barrier after each segment:

* a kernel with a ``first`` parameter is split: thread t runs it over the t-th range of the particles;
* any other launch or host call (the neighbour grid's binning, which adds with atomics; the prefix sum; zeroing) runs
  on the calling thread alone, in a segment of its own;
* a split kernel that reads other particles' rows (the neighbour search and the density and Δx sums: anything not in
  ``ROW_KERNELS``) starts a new segment, so every row it reads was written before the barrier; a kernel in
  ``ROW_KERNELS`` reads only its own particles' rows and joins the segment before it, so its range is the same thread's.

Each particle's arithmetic is the same as in one launch, so the step equals ``SolverPBF.step`` bit for bit (tested).
Forward only: a taped step runs on one thread (``Rollout``).
"""

from __future__ import annotations

import os
import threading
import warnings
import weakref
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import warp as wp

from hemosuction import kernels as K

from .model import Control, State
from .solver import SolverPBF, StepScratch

ROW_KERNELS = frozenset({
    K.emit_particles, K.predict_positions, K.find_wall_contacts, K.find_contacts, K.compute_lambdas, K.apply_delta,
    K.apply_suction, K.update_velocities,
})
"""Split kernels that read only the rows of their own particles (of arrays the same step may have written), so one
may follow another in a segment without a barrier."""


def takes_range(kernel) -> bool:
    """Whether ``kernel``'s first parameter is ``first``, the start of a range of particles."""
    args = kernel.adj.args
    return bool(args) and args[0].label == "first"


@dataclass
class PlannedLaunch:
    """One launch of a recorded step: what ``wp.launch`` would have been given."""

    kernel: object
    dim: int | tuple[int, ...]
    inputs: list
    outputs: list


@dataclass
class StepPlan:
    """A step's launches and host calls in order, recorded instead of run (``SolverPBF.plan_step``)."""

    entries: list = field(default_factory=list)
    """``PlannedLaunch`` or a callable (host work: zeroing, a prefix sum)."""

    def launch(self, kernel, dim, inputs: list, outputs: list) -> None:
        self.entries.append(PlannedLaunch(kernel, dim, list(inputs), list(outputs)))

    def call(self, fn: Callable[[], None]) -> None:
        self.entries.append(fn)


def cpu_threads() -> int:
    """The cores this process may run on (``os.sched_getaffinity`` where there is one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def particle_ranges(n: int, threads: int) -> list[tuple[int, int]]:
    """``threads`` contiguous ranges covering 0 … n − 1, as even as they can be (empty ones left out)."""
    bounds = [n * t // threads for t in range(threads + 1)]
    return [(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]


def _issue(launch: PlannedLaunch, device, first: int | None = None, count: int | None = None) -> None:
    """``wp.launch`` of a planned launch, whole or (``first``, ``count``) over a range of its particles."""
    dim, inputs = launch.dim, launch.inputs
    if first is not None:
        dim = (count,) + tuple(dim[1:]) if isinstance(dim, tuple) else count
        inputs = [first, *inputs[1:]]
    wp.launch(launch.kernel, dim=dim, inputs=inputs, outputs=launch.outputs, device=device, record_tape=False)


def _captured(ops: list[Callable[[], None]], device) -> Callable[[], None]:
    """``ops`` (launches, host calls) replayed from one captured graph: one call into Warp instead of one a launch."""
    with wp.ScopedCapture(device=device) as capture:
        for op in ops:
            op()
    graph = capture.graph
    return lambda: wp.capture_launch(graph)


def segments(plan: StepPlan, particles: int, threads: int, device) -> list[list[Callable[[], None] | None]]:
    """The plan cut into segments: ``segments[s][t]`` is what thread t runs in segment s (a captured graph), or None
    (nothing: thread 0 runs the segments that are not split)."""
    ranges = particle_ranges(particles, threads)
    cut: list[list[list[Callable[[], None]]]] = []
    split = None  # whether the open segment is a split one (None: no segment open)
    for entry in plan.entries:
        if isinstance(entry, PlannedLaunch) and takes_range(entry.kernel):
            if split is not True or entry.kernel not in ROW_KERNELS:
                cut.append([[] for _ in range(threads)])
            split = True
            for t, (lo, hi) in enumerate(ranges):
                cut[-1][t].append(lambda e=entry, lo=lo, hi=hi: _issue(e, device, lo, hi - lo))
        else:
            if split is not False:
                cut.append([[] for _ in range(threads)])
            split = False
            cut[-1][0].append((lambda e=entry: _issue(e, device)) if isinstance(entry, PlannedLaunch) else entry)
    return [[_captured(ops, device) if ops else None for ops in segment] for segment in cut]


MIN_SHARE = 500
"""Particles a thread should have at least for a split step to pay here (below about a thousand particles, the
barriers between segments, about 55 µs each on a 2-core VM, cost more than the split saves): ``threads_for``."""


def check_threads(threads, owner: str) -> int:
    """``threads`` as an int ≥ 1, or all the cores this process may use for None; ``ValueError`` naming ``owner``."""
    if threads is None:
        return cpu_threads()
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"{owner}: threads must be an integer >= 1 (or None: every core), got {threads!r}")
    return int(threads)


def threads_for(particles: int, threads: int) -> int:
    """At most ``threads``, at most the cores this process may use, and one per ``MIN_SHARE`` particles (at least
    one): what ``mpc.ClosedLoop`` splits a step of ``particles`` particles over."""
    return max(1, min(int(threads), cpu_threads(), int(particles) // MIN_SHARE))


class _Crew:
    """What the worker threads share with the stepper: the barrier, the step's segments, a worker's error. The
    workers hold this, not the stepper, so a stepper nobody holds is collected and its workers end."""

    def __init__(self, threads: int):
        self.barrier = threading.Barrier(threads)
        self.work: list | None = None
        self.error: BaseException | None = None


def _serve(crew: _Crew, t: int) -> None:
    barrier = crew.barrier
    try:
        while True:
            barrier.wait()
            for segment in crew.work:
                if segment[t] is not None:
                    segment[t]()
                barrier.wait()
    except threading.BrokenBarrierError:
        return
    except BaseException as exc:  # noqa: BLE001 - handed to the calling thread
        crew.error = exc
        barrier.abort()


class ThreadedStepper:
    """``SolverPBF.step`` on ``threads`` CPU cores (the calling thread and ``threads - 1`` workers), forward only;
    the same interface as ``GraphStepper``. Results equal ``SolverPBF.step`` bit for bit (tested).

    ``threads``: an int ≥ 1 (at most one a particle), or None: every core this process may use. It splits as asked;
    ``mpc.ClosedLoop(threads=N)`` asks for fewer where the particles are few (``threads_for``). One plan per
    (state_in, state_out, suction on/off) triple, recorded on first use (the nozzle is read from the control's
    array, as in a captured graph). The workers start at the first step and wait between steps; ``close`` (or the
    end of a ``with`` block, or the stepper's collection) ends them, and a later step starts them again."""

    def __init__(self, solver: SolverPBF, control: Control, threads: int | None = None):
        model = solver.model
        threads = check_threads(threads, "ThreadedStepper")
        if wp.get_device(model.device).is_cuda:
            raise ValueError("ThreadedStepper: the step is split over CPU threads; on a GPU use GraphStepper")
        if solver.block_dim:
            raise ValueError("ThreadedStepper: SimParams.step_block runs the step in one launch; it cannot be split")
        if threads > cpu_threads():
            warnings.warn(f"ThreadedStepper: {threads} threads on {cpu_threads()} cores: the threads take turns, and "
                          "a step is slower than on as many threads as cores", stacklevel=2)
        self.solver = solver
        self.control = control
        self.threads = min(threads, max(1, model.particle_count))
        """Threads a step runs on (at most one a particle)."""
        self._scratch = solver.make_scratch(requires_grad=False)
        self._plans: dict = {}
        self._crew: _Crew | None = None
        self._workers: list[threading.Thread] = []
        self._finalizer = None

    @property
    def scratch(self) -> StepScratch:
        return self._scratch

    def step(self, state_in: State, state_out: State) -> None:
        """One step from ``state_in`` into ``state_out`` under the control given at construction."""
        key = (id(state_in), id(state_out), bool(self.control.suction))
        entry = self._plans.get(key)
        if entry is None:
            plan = self.solver.plan_step(state_in, state_out, self.control, self._scratch)
            work = segments(plan, self.solver.model.particle_count, self.threads, self.solver.model.device)
            entry = self._plans[key] = (work, state_in, state_out)  # the states stay alive with their plan
        work = entry[0]
        if self.threads == 1:
            for segment in work:
                segment[0]()
            return
        crew = self._start()
        crew.work = work
        try:
            crew.barrier.wait()  # the workers take this step's segments
            for segment in work:
                if segment[0] is not None:
                    segment[0]()
                crew.barrier.wait()
        except BaseException:  # Ctrl-C or a worker's error: stop the workers, report the cause
            self.close()
            if crew.error is not None:
                raise RuntimeError(f"ThreadedStepper: a worker thread failed: {crew.error!r}") from crew.error
            raise

    def close(self) -> None:
        """End the worker threads (a later step starts them again)."""
        if self._finalizer is not None:
            self._finalizer()  # aborts the barrier: each worker returns
        for worker in self._workers:
            worker.join()
        self._workers, self._crew, self._finalizer = [], None, None

    def __enter__(self) -> "ThreadedStepper":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start(self) -> _Crew:
        if self._crew is not None:
            return self._crew
        crew = self._crew = _Crew(self.threads)
        self._workers = [threading.Thread(target=_serve, args=(crew, t), name=f"hemosuction-step-{t}", daemon=True)
                         for t in range(1, self.threads)]
        for worker in self._workers:
            worker.start()
        self._finalizer = weakref.finalize(self, crew.barrier.abort)
        return crew


__all__ = ["MIN_SHARE", "ROW_KERNELS", "PlannedLaunch", "StepPlan", "ThreadedStepper", "check_threads", "cpu_threads",
           "particle_ranges", "segments", "takes_range", "threads_for"]
