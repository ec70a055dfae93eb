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
from dataclasses import dataclass, field
from typing import Callable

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


class ThreadedStepper:
    """``SolverPBF.step`` on ``threads`` CPU cores (the calling thread and ``threads - 1`` workers), forward only;
    the same interface as ``GraphStepper``. Results equal ``SolverPBF.step`` bit for bit (tested).

    One plan per (state_in, state_out, suction on/off) triple, recorded on first use (the nozzle is read from the
    control's array, as in a captured graph). Close it (``close``, or use it as a context manager) to end the
    workers; they are daemon threads, so a forgotten stepper does not keep the process alive."""

    def __init__(self, solver: SolverPBF, control: Control, threads: int | None = None):
        model = solver.model
        if wp.get_device(model.device).is_cuda:
            raise ValueError("ThreadedStepper: the step is split over CPU threads; on a GPU use GraphStepper")
        if solver.block_dim:
            raise ValueError("ThreadedStepper: SimParams.step_block runs the step in one launch; it cannot be split")
        threads = cpu_threads() if threads is None else int(threads)
        if threads < 1:
            raise ValueError(f"ThreadedStepper: threads must be at least 1, not {threads}")
        self.solver = solver
        self.control = control
        self.threads = min(threads, max(1, model.particle_count))
        """Threads a step runs on (at most one a particle)."""
        self._scratch = solver.make_scratch(requires_grad=False)
        self._plans: dict = {}
        self._barrier: threading.Barrier | None = None
        self._workers: list[threading.Thread] = []
        self._work: list | None = None  # the segments of the step the workers are running
        self._error: BaseException | None = None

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
        self._start()
        self._work = work
        try:
            self._barrier.wait()  # the workers take this step's segments
            for segment in work:
                if segment[0] is not None:
                    segment[0]()
                self._barrier.wait()
        except BaseException:  # Ctrl-C or a worker's error: stop the workers, report the cause
            self._stop()
            if self._error is not None:
                error, self._error = self._error, None
                raise RuntimeError(f"ThreadedStepper: a worker thread failed: {error!r}") from error
            raise

    def close(self) -> None:
        """End the worker threads (a later step starts them again)."""
        self._stop()

    def __enter__(self) -> "ThreadedStepper":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _start(self) -> None:
        if self._workers:
            return
        self._barrier = threading.Barrier(self.threads)
        self._workers = [threading.Thread(target=self._serve, args=(t,), name=f"hemosuction-step-{t}", daemon=True)
                         for t in range(1, self.threads)]
        for worker in self._workers:
            worker.start()

    def _stop(self) -> None:
        if self._barrier is not None:
            self._barrier.abort()
        for worker in self._workers:
            worker.join()
        self._workers, self._barrier = [], None

    def _serve(self, t: int) -> None:
        barrier = self._barrier
        try:
            while True:
                barrier.wait()
                for segment in self._work:
                    if segment[t] is not None:
                        segment[t]()
                    barrier.wait()
        except threading.BrokenBarrierError:
            return
        except BaseException as exc:  # noqa: BLE001 - handed to the calling thread
            self._error = exc
            barrier.abort()


__all__ = ["ROW_KERNELS", "PlannedLaunch", "StepPlan", "ThreadedStepper", "cpu_threads", "particle_ranges",
           "segments", "takes_range"]
