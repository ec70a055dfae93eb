"""Viewers for ``hemosuction run``: one small interface, a rerun implementation and a null one.

The interface (``begin_frame(step)``, ``log_points``, ``log_mesh``, ``log_line_strip``, ``log_box``,
``log_scalar``, ``end_frame``, ``close`` / ``abort``) knows nothing of fluids; ``EpisodeRecorder`` turns the
``StepRecord``s of an episode into those calls. Every length is in cm, y up; the timeline is ``step`` (one frame
per simulation step of dt = 0.01 s, warm-up included, numbered from 0).

Entities of a recording (``<v>`` is the variant's subtree when a policy runs as several variants, e.g. the two
flow ends of ``fixed-end`` on ``case2``; with one variant it is absent):

    world                       view coordinates (right-handed, y up)
    world/tissue                the tissue solid (Mesh3D, static)
    world/domain                the simulation box (Boxes3D, static)
    world[/<v>]/particles       active blood particles (Points3D, class 1 "in cavity", 2 "being lifted");
                                removed ones are not drawn
    world[/<v>]/nozzle          the nozzle tip (Points3D)
    world[/<v>]/tool            the tool's column above the tip, suction.height tall (Boxes3D; grey: suction off)
    world[/<v>]/plan            the MPC's planned horizon, from the tip (LineStrips3D; MPC control steps only)
    world[/<v>]/path            the executed nozzle path since suction started (LineStrips3D; control steps)
    plots/remaining[/<v>]       f(t), the fraction of blood left below y_goal (control steps)
    plots/loss[/<v>]            the MPC's best horizon loss (MPC control steps)
    plots/grad_norm[/<v>]       |dL/dU| at the first gradient iteration (MPC control steps)

A particle is "being lifted" when the suction is on, it lies in the suction's x–z gate box around the nozzle
(``SuctionParams.gate_half_extent``) and it is either more than ``LIFT_HEIGHT`` above the floor (the tool's lowest
tip height) or rising faster than ``LIFT_SPEED``; every other active particle is "in cavity".
"""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LIFT_HEIGHT = 1.0
"""Height above the floor [cm] from which a particle in the suction's reach counts as being lifted."""
LIFT_SPEED = 10.0
"""Upward speed [cm/s] from which a particle in the suction's reach counts as being lifted."""
TOOL_WIDTH = 0.5
"""Side of the tool's square column [cm] (DESIGN §3b: a 0.5 × 5 × 0.5 column)."""

IN_CAVITY, LIFTED = 1, 2
CLASSES = {IN_CAVITY: ("in cavity", (150, 12, 18)), LIFTED: ("being lifted", (255, 150, 40))}
"""Particle classes: id → (label, RGB)."""


class Viewer:
    """What ``hemosuction run`` draws with; this base class draws nothing (the null viewer)."""

    frames = 0
    """Frames ended so far."""

    def begin_frame(self, step: int) -> None:
        """Start the frame of simulation step ``step``."""

    def log_points(self, name: str, points, *, colors=None, radii=None, class_ids=None) -> None:
        """Points [cm], shape (n, 3), at this frame."""

    def log_mesh(self, name: str, vertices, triangles, *, color=None, static: bool = False) -> None:
        """A triangle mesh [cm]."""

    def log_line_strip(self, name: str, points, *, color=None, radius: float | None = None) -> None:
        """A polyline [cm], shape (n, 3), at this frame."""

    def log_box(self, name: str, center, half_size, *, color=None, static: bool = False) -> None:
        """An axis-aligned box [cm]."""

    def log_scalar(self, name: str, value: float) -> None:
        """One value of a time series at this frame (skipped when not finite)."""

    def log_classes(self, name: str, classes: dict) -> None:
        """Labels and colours of class ids, ``{id: (label, rgb)}``, for the points under ``name`` (static)."""

    def log_text(self, name: str, text: str, level: str = "WARN") -> None:
        """A line of the text log at this frame (``level``: INFO, WARN, ERROR)."""

    def log_series_style(self, name: str, label: str, color=None) -> None:
        """Name (and colour) of the time series ``name`` (static)."""

    def end_frame(self) -> None:
        """Finish the frame."""
        self.frames += 1

    def close(self) -> None:
        """Finish: flush, and put the recording in its final place."""

    def abort(self) -> None:
        """Give up: drop anything half-written."""


NullViewer = Viewer
"""The viewer that draws nothing (tests, runs without ``--rrd`` / ``--connect`` / ``--serve``)."""


def default_blueprint(variants: list[str], *, show_mpc: bool):
    """The recording's layout: the 3D scene (one tab per variant) beside the time series."""
    import rerun.blueprint as rrb

    if variants == [""]:
        scenes = [rrb.Spatial3DView(origin="world", name="cavity")]
    else:
        scenes = [
            rrb.Spatial3DView(origin="world", contents=["world/tissue", "world/domain", f"world/{v}/**"], name=v)
            for v in variants
        ]
    plots = [rrb.TimeSeriesView(origin="plots/remaining", name="remaining blood f(t)")]
    if show_mpc:
        plots += [
            rrb.TimeSeriesView(origin="plots/loss", name="MPC horizon loss"),
            rrb.TimeSeriesView(origin="plots/grad_norm", name="|dL/dU| (first iteration)"),
        ]
    scene_view = scenes[0] if len(scenes) == 1 else rrb.Tabs(*scenes)
    return rrb.Blueprint(
        rrb.Horizontal(scene_view, rrb.Vertical(*plots), column_shares=[3, 2]),
        rrb.TimePanel(state="expanded"),
        collapse_panels=False,
    )


def grpc_url(address: str) -> str:
    """A rerun gRPC URL from ``host:port``, ``port`` or a full ``rerun+http://…/proxy`` URL."""
    if "://" in address:
        return address
    host, colon, port = address.rpartition(":")
    if not colon and not port.isdigit():
        host, port = port, ""
    return f"rerun+http://{host or '127.0.0.1'}:{port or 9876}/proxy"


class RerunViewer(Viewer):
    """Records to a ``.rrd`` file (moved into place by ``close``), streams to a running viewer (``connect``: a
    gRPC URL) and/or serves the stream for viewers to open (``serve``: a port), with a default blueprint."""

    def __init__(self, *, rrd: str | os.PathLike | None = None, connect: str | None = None, serve: int | None = None,
                 blueprint=None, name: str = "hemosuction run"):
        import rerun as rr

        from .outputs import temporary_path

        self._rr = rr
        self.rrd = Path(rrd) if rrd is not None else None
        self._tmp = temporary_path(self.rrd) if self.rrd is not None else None
        try:
            self.rec = rr.RecordingStream("hemosuction", recording_id=uuid.uuid4())
            sinks = []
            if self._tmp is not None:
                sinks.append(rr.FileSink(str(self._tmp)))
            if connect is not None:
                sinks.append(rr.GrpcSink(connect))
            if serve is not None:
                sinks.append(rr.GrpcServerSink(port=int(serve)))
            self.rec.set_sinks(*sinks, default_blueprint=blueprint)
            self.rec.send_recording_name(name)
            self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
        except BaseException:
            if self._tmp is not None and self._tmp.exists():
                self._tmp.unlink()
            raise
        self.serve_url = f"rerun+http://127.0.0.1:{int(serve)}/proxy" if serve is not None else None
        self._closed = False

    def begin_frame(self, step: int) -> None:
        self.rec.set_time("step", sequence=int(step))

    def log_points(self, name, points, *, colors=None, radii=None, class_ids=None) -> None:
        self.rec.log(name, self._rr.Points3D(np.asarray(points, np.float32).reshape(-1, 3), colors=colors,
                                             radii=radii, class_ids=class_ids))

    def log_mesh(self, name, vertices, triangles, *, color=None, static=False) -> None:
        self.rec.log(name, self._rr.Mesh3D(vertex_positions=np.asarray(vertices, np.float32),
                                           triangle_indices=np.asarray(triangles, np.uint32),
                                           albedo_factor=color), static=static)

    def log_line_strip(self, name, points, *, color=None, radius=None) -> None:
        self.rec.log(name, self._rr.LineStrips3D([np.asarray(points, np.float32).reshape(-1, 3)], colors=color,
                                                 radii=radius))

    def log_box(self, name, center, half_size, *, color=None, static=False) -> None:
        self.rec.log(name, self._rr.Boxes3D(centers=[center], half_sizes=[half_size], colors=color), static=static)

    def log_scalar(self, name, value) -> None:
        if value is not None and np.isfinite(value):
            self.rec.log(name, self._rr.Scalars(float(value)))

    def log_classes(self, name, classes) -> None:
        self.rec.log(name, self._rr.AnnotationContext([(k, label, color) for k, (label, color) in classes.items()]),
                     static=True)

    def log_series_style(self, name, label, color=None) -> None:
        self.rec.log(name, self._rr.SeriesLines(names=label, colors=color), static=True)

    def log_text(self, name, text, level="WARN") -> None:
        self.rec.log(name, self._rr.TextLog(str(text), level=level))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()
        if self._tmp is not None:
            os.replace(self._tmp, self.rrd)

    def abort(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.rec.disconnect()
            except Exception:  # noqa: BLE001 - giving up anyway; the temporary goes below
                pass
        # Also after a close() cut short (a second Ctrl-C while it flushed): the temporary never stays behind.
        if self._tmp is not None and self._tmp.exists():
            self._tmp.unlink()


@dataclass
class Frame:
    """What one simulation step shows, on the host (cm)."""

    step: int
    """Simulation step (0-based, warm-up included)."""
    control: bool
    """Suction on (a control step)."""
    particles: np.ndarray
    """Active particles [cm], shape (n, 3)."""
    classes: np.ndarray
    """Their classes (``IN_CAVITY`` / ``LIFTED``), shape (n,)."""
    nozzle: np.ndarray
    """Nozzle tip [cm], shape (3,)."""
    plan: np.ndarray | None = None
    remaining: float | None = None
    loss: float | None = None
    grad_norm: float | None = None
    skipped: int = 0
    """MPC updates skipped at this step (non-finite loss or gradient)."""


def make_frame(record, model, floor: float, step: int | None = None) -> Frame:
    """A ``Frame`` from an episode's ``StepRecord`` (world 0); ``step`` overrides the record's step."""
    n = model.particles_per_world
    x = record.state.particle_x.numpy()[:n]
    v = record.state.particle_v.numpy()[:n]
    active = record.state.particle_status.numpy()[:n] == 1
    x, v = x[active], v[active]
    nozzle = np.asarray(record.nozzle, float)
    control = record.phase == "control"
    classes = np.full(len(x), IN_CAVITY, dtype=np.uint16)
    if control and len(x):
        reach = model.suction.gate_half_extent
        near = (np.abs(x[:, 0] - nozzle[0]) <= reach) & (np.abs(x[:, 2] - nozzle[2]) <= reach)
        rising = (x[:, 1] > floor + LIFT_HEIGHT) | (v[:, 1] > LIFT_SPEED)
        classes[near & rising] = LIFTED
    return Frame(step=record.step if step is None else step, control=control, particles=x, classes=classes,
                 nozzle=nozzle, plan=None if record.plan is None else np.asarray(record.plan, float),
                 remaining=record.remaining, loss=record.loss, grad_norm=record.grad_norm,
                 skipped=int(getattr(record, "skipped", 0)))


class EpisodeRecorder:
    """Draws the frames of one episode (variant ``variant``; "" for a single one) on a viewer."""

    def __init__(self, viewer: Viewer, scene, *, variant: str = "", particle_radius: float = 0.3):
        self.viewer = viewer
        self.scene = scene
        self.variant = variant
        self.root = f"world/{variant}" if variant else "world"
        self.radius = float(particle_radius)
        self.path: list[np.ndarray] = []

    def plot(self, series: str) -> str:
        """The entity of time series ``series`` for this variant."""
        return f"plots/{series}/{self.variant}" if self.variant else f"plots/{series}"

    @staticmethod
    def log_scene(viewer: Viewer, scene) -> None:
        """The static part: the tissue solid and the domain box."""
        viewer.log_mesh("world/tissue", scene.tissue_vertices, scene.tissue_triangles, color=(225, 170, 160, 255),
                        static=True)
        lo, hi = np.asarray(scene.domain_min, float), np.asarray(scene.domain_max, float)
        viewer.log_box("world/domain", (lo + hi) / 2, (hi - lo) / 2, color=(120, 120, 120, 80), static=True)

    def begin(self, show_mpc: bool) -> None:
        """The static part of this variant: particle classes and series names."""
        self.viewer.log_classes(f"{self.root}/particles", CLASSES)
        label = f" ({self.variant})" if self.variant else ""
        self.viewer.log_series_style(self.plot("remaining"), "f(t)" + label, (200, 30, 30))
        if show_mpc:
            self.viewer.log_series_style(self.plot("loss"), "loss" + label, (40, 90, 200))
            self.viewer.log_series_style(self.plot("grad_norm"), "|dL/dU|" + label, (40, 160, 80))

    def log(self, frame: Frame) -> None:
        """One frame."""
        v, root = self.viewer, self.root
        v.begin_frame(frame.step)
        v.log_points(f"{root}/particles", frame.particles, radii=self.radius, class_ids=frame.classes)
        v.log_points(f"{root}/nozzle", frame.nozzle[None], radii=0.15, colors=(30, 30, 30))
        height = float(self.scene.suction.height)
        v.log_box(f"{root}/tool", frame.nozzle + np.array([0.0, height / 2, 0.0]),
                  (TOOL_WIDTH / 2, height / 2, TOOL_WIDTH / 2),
                  color=(60, 120, 220) if frame.control else (150, 150, 150))
        if frame.control:
            self.path.append(frame.nozzle.copy())
            if len(self.path) >= 2:
                v.log_line_strip(f"{root}/path", np.asarray(self.path), color=(20, 20, 20), radius=0.03)
            if frame.plan is not None:
                v.log_line_strip(f"{root}/plan", np.vstack([frame.nozzle[None], frame.plan]), color=(40, 200, 80),
                                 radius=0.04)
            v.log_scalar(self.plot("remaining"), frame.remaining)
            if frame.loss is not None:
                v.log_scalar(self.plot("loss"), frame.loss)
            if frame.grad_norm is not None:
                v.log_scalar(self.plot("grad_norm"), frame.grad_norm)
            if frame.skipped:
                v.log_text(self.plot("log"), f"step {frame.step}: {frame.skipped} MPC update(s) skipped for a "
                                             "non-finite loss or gradient; the trajectory kept its last finite value")
        v.end_frame()


__all__ = ["CLASSES", "EpisodeRecorder", "Frame", "NullViewer", "RerunViewer", "Viewer", "default_blueprint",
           "grpc_url", "make_frame"]
