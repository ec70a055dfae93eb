"""From simulated nozzle targets to robot set-points (paper §IV-B, eq. 7–8), and MPC in closed loop with a robot.

Frames and units:

- **scene**: the simulation's frame, centimetres, y up (DESIGN §3). The MPC's nozzle targets x_e,t live here.
- **camera**: the endoscope's frame, metres. The *registration* ``R`` (4×4, the paper's ArUco pose of the cavity)
  maps a scene point, first converted from cm to m, into it: ``p_c = R · [0.01 · x_e; 1]``.
- **base**: the robot's (PSM's) base frame, metres. The *transform* ``T`` = T^b_c (4×4, camera to base) maps a camera
  point into it: ``p_b = T · p_c``.

Both matrices must be rigid (rotation with RᵀR = I and det R = +1, last row 0 0 0 1); their translations are in
metres. The base-frame set-points follow eq. 7–8: with ``d_t = T R x̄_e,t − b̄_t``,
``b_t+1 = b_t + d_t`` when ``|d_t| ≤ γs``, else ``b_t + γs d_t / |d_t|``; γs = 0.75 mm by default
(:data:`MAX_STEP`). A nozzle path holds the tip at t0 and then one target per control step (the layout of the
``nozzle_path`` of ``hemosuction run``'s JSON), so its first point is where the robot starts unless a start is given,
and ``k`` targets give ``k + 1`` set-points ``b_0 … b_k``.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

MAX_STEP = 0.00075
"""γs, the largest set-point move per control step [m] (0.75 mm, paper eq. 7)."""

CM_TO_M = 0.01
"""Metres per centimetre (the scene is in cm, the robot and camera in m)."""

RIGID_TOLERANCE = 1e-4
"""How far RᵀR may be from I, det R from 1 and the last row from (0, 0, 0, 1), element-wise."""
MAX_TRANSLATION = 10.0
"""Longest translation a transform may have [m]: a camera, a scene and a robot's base in one operating room are a
few metres apart at most; a longer one is most likely in mm or cm."""


# ----------------------------------------------------------------------------------------------------------
# Rigid transforms.
# ----------------------------------------------------------------------------------------------------------


def _entries(value):
    """The leaves of nested lists and tuples (a matrix read from JSON)."""
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _entries(v)
    else:
        yield value


def check_rigid(matrix, name: str = "transform") -> np.ndarray:
    """``matrix`` as a (4, 4) float array, after checking that it is a rigid transform; else a ValueError that says
    what is wrong (shape, non-finite entries, last row, RᵀR ≠ I, det R ≠ +1, a translation over
    ``MAX_TRANSLATION``)."""
    if not isinstance(matrix, np.ndarray) and any(isinstance(v, (str, bytes, bool)) for v in _entries(matrix)):
        raise ValueError(f"{name}: expected a 4x4 matrix of numbers, and it holds text or true/false")
    try:
        m = np.asarray(matrix, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: holds a non-finite value (NaN or inf)")
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=RIGID_TOLERANCE, rtol=0.0):
        raise ValueError(f"{name}: last row is {m[3].tolist()}, a rigid transform has 0 0 0 1")
    r = m[:3, :3]
    err = float(np.max(np.abs(r.T @ r - np.eye(3))))
    if err > RIGID_TOLERANCE:
        raise ValueError(
            f"{name}: its 3x3 rotation block is not orthonormal (max |R^T R - I| = {err:.3g}, at most "
            f"{RIGID_TOLERANCE:g} is taken); a rigid transform has no scale or shear (typed by hand? give the entries "
            "more digits: 0.7071068, not 0.707)"
        )
    det = float(np.linalg.det(r))
    if abs(det - 1.0) > RIGID_TOLERANCE:
        raise ValueError(f"{name}: det R = {det:.6g}, a rigid transform has det R = +1 (this one mirrors)")
    shift = float(np.linalg.norm(m[:3, 3]))
    if shift > MAX_TRANSLATION:
        raise ValueError(f"{name}: translates by {shift:.6g} m, more than {MAX_TRANSLATION:g} m; transforms are in "
                         "metres (is this one in mm or cm?)")
    m[3] = (0.0, 0.0, 0.0, 1.0)
    return m


def load_transform(source, name: str = "transform") -> np.ndarray:
    """A rigid 4×4 transform [m] from a path (``.npy``; ``.json`` with ``{"matrix": [[...]]}`` or a bare 4×4 list)
    or from a matrix; checked by :func:`check_rigid`. ``None`` gives the identity."""
    if source is None:
        return np.eye(4)
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        where = f"{name} {str(path)!r}"
        if path.is_dir():
            raise ValueError(f"{where}: is a folder; name a .json or .npy file")
        if not path.is_file():
            raise ValueError(f"{where}: no such file")
        if path.suffix.lower() == ".npy":
            with open(path, "rb") as f:
                magic = f.read(6)
            if magic != b"\x93NUMPY":
                raise ValueError(f"{where}: is not a .npy file (numpy.save writes one; a matrix as "
                                 "text goes in a .json file)")
            try:
                data = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise ValueError(f"{where}: cannot read it as a .npy array ({exc})") from None
        else:
            try:
                data = json.loads(path.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ValueError(f"{where}: cannot read it as JSON ({exc})") from None
            if isinstance(data, dict):
                if "matrix" not in data:
                    raise ValueError(f"{where}: is a JSON object without a \"matrix\" key")
                unit = next((data[k] for k in ("units", "unit") if k in data), "m")
                if str(unit).strip().lower() not in ("m", "meter", "meters", "metre", "metres"):
                    # not converted: the key would say one thing and the matrix be read as another
                    raise ValueError(f"{where}: says its units are {unit!r}; transforms are read in "
                                     "metres only: give the matrix in m (and \"units\": \"m\", or no units key)")
                data = data["matrix"]
        return check_rigid(data, where)
    return check_rigid(source, name)


def invert_rigid(m: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4×4 transform (Rᵀ, −Rᵀt)."""
    r, t = m[:3, :3], m[:3, 3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


@dataclass
class Frames:
    """The chain scene [cm] → camera [m] → robot base [m]."""

    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    """T^b_c, camera to base, rigid 4×4 [m]."""
    registration: np.ndarray = field(default_factory=lambda: np.eye(4))
    """Scene (converted to m) to camera, rigid 4×4 [m] (the ArUco pose of the cavity)."""

    def __post_init__(self):
        self.transform = check_rigid(self.transform, "transform")
        self.registration = check_rigid(self.registration, "registration")
        self._to_base = self.transform @ self.registration
        self._to_scene = invert_rigid(self._to_base)

    def scene_to_base(self, points_cm) -> np.ndarray:
        """Scene points [cm], shape (..., 3), in the base frame [m]."""
        p = np.asarray(points_cm, dtype=float)
        return _apply(self._to_base, p * CM_TO_M)

    def base_to_scene(self, points_m) -> np.ndarray:
        """Base-frame points [m], shape (..., 3), in the scene frame [cm]."""
        p = np.asarray(points_m, dtype=float)
        return _apply(self._to_scene, p) / CM_TO_M


# ----------------------------------------------------------------------------------------------------------
# Set-points (eq. 7–8).
# ----------------------------------------------------------------------------------------------------------


def clip_step(current, target, max_step: float) -> np.ndarray:
    """Eq. 7: ``current + d`` with ``d = target − current``, shortened to length ``max_step`` when longer."""
    b = np.asarray(current, dtype=float)
    d = np.asarray(target, dtype=float) - b
    n = float(np.linalg.norm(d))
    if n > max_step:
        d = d * (max_step / n)
    return b + d


def _check_step(max_step: float) -> float:
    if not (isinstance(max_step, (int, float)) and math.isfinite(max_step) and max_step > 0):
        raise ValueError(f"max_step must be a finite length > 0 [m], got {max_step!r}")
    return float(max_step)


class SetpointGenerator:
    """Eq. 7–8 one step at a time: each call moves the set-point toward a base-frame target by at most γs."""

    def __init__(self, start, max_step: float = MAX_STEP):
        self.max_step = _check_step(max_step)
        """γs [m]."""
        self.setpoint = _finite_point(start, "start")
        """The last set-point b_t [m], shape (3,)."""

    def next(self, target) -> np.ndarray:
        """b_t+1 from the target T x̄_e,t [m] (already in the base frame)."""
        self.setpoint = clip_step(self.setpoint, _finite_point(target, "target"), self.max_step)
        return self.setpoint.copy()


def _finite_point(p, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name}: expected 3 coordinates, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: holds a non-finite value")
    return a.copy()


def base_setpoints(nozzle_path_cm, frames: Frames | None = None, *, max_step: float = MAX_STEP,
                   start=None) -> np.ndarray:
    """Base-frame set-points b_0 … b_k [m], shape (k + 1, 3), for a nozzle path of k + 1 scene points [cm].

    ``nozzle_path_cm[0]`` is the tip at t0 and ``nozzle_path_cm[t + 1]`` the target x_e,t of control step t.
    ``start`` is b_0 [m] (default: the first point in the base frame).
    """
    frames = frames or Frames()
    path = check_path(nozzle_path_cm)
    targets = frames.scene_to_base(path)
    generator = SetpointGenerator(targets[0] if start is None else start, max_step)
    out = [generator.setpoint.copy()]
    for target in targets[1:]:
        out.append(generator.next(target))
    return np.asarray(out)


def check_path(points, name: str = "nozzle path") -> np.ndarray:
    """A nozzle path as a (k, 3) float array, k ≥ 1, all finite; else a ValueError."""
    try:
        p = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a list of [x, y, z] points") from None
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"{name}: expected shape (k, 3) with k >= 1, got {p.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
    if len(bad):
        raise ValueError(f"{name}: point {int(bad[0])} holds a non-finite value")
    return p


def load_nozzle_path(path, variant: str | None = None, name: str = "run") -> np.ndarray:
    """The nozzle path [cm], shape (k, 3), from a run's JSON (its ``nozzle_path``; for a run of several variants,
    the one named or numbered by ``variant``), a ``.npy`` array or a ``.csv`` of x, y, z rows (a header and a
    leading step column are allowed). ``name`` and the path open every refusal (the flag that gave it)."""
    path = Path(path)
    where = f"{name} {str(path)!r}"
    if path.is_dir():
        raise ValueError(f"{where}: is a folder; name a run's JSON or a .npy / .csv file")
    if not path.is_file():
        raise ValueError(f"{where}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".rrd":  # the recording was given for the run's JSON beside it
        from .outputs import RRD_MAGIC, json_object

        beside = path.with_suffix(".json")
        with open(path, "rb") as f:
            what = "is a rerun recording" if f.read(len(RRD_MAGIC)) == RRD_MAGIC else "is named as a rerun recording"
        raise ValueError(f"{where}: {what}; name the run's JSON" + (
            f" (written beside it: {beside})" if "nozzle_path" in (json_object(beside) or {}) else "") + ", or a .npy / .csv file of the path")
    if suffix in (".npy", ".csv") and variant is not None:
        raise ValueError(f"{where}: --variant picks one of a run's JSON variants; a {suffix} file holds one path")
    if suffix == ".npy":
        try:
            return check_path(np.load(path, allow_pickle=False), where)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{where}: cannot read it as a .npy array ({exc})") from None
    if suffix == ".csv":
        return check_path(_read_csv_points(path, where), where)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{where}: cannot read it as JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("variants", []), list):  # a render.json, say
        raise ValueError(f"{where}: is not a run summary (a JSON object with \"nozzle_path\" and a list of "
                         "\"variants\", as 'hemosuction run --json' writes)")
    stop = data.get("interruption") if isinstance(data.get("interruption"), dict) else {}
    if stop.get("phase") in ("warmup", "start") and not data.get("variants"):
        phase = {"warmup": "warm-up", "start": "start selection"}[stop["phase"]]
        raise ValueError(f"{where}: is of a run interrupted in its {phase}, before its first control step: it has "
                         "no nozzle path")
    variants = data.get("variants") or []
    if variant is not None:
        labels = [str(v.get("label")) for v in variants]
        if variant in labels:
            chosen = variants[labels.index(variant)]
        elif variant.isdigit() and int(variant) < len(variants):
            chosen = variants[int(variant)]
        else:
            raise ValueError(f"{where}: has no variant {variant!r}; its variants: "
                             f"{', '.join(labels) or 'none'}"
                             + (f" (or their index, 0 to {len(variants) - 1})" if variants else "")
                             + (f"; the run was interrupted (in {stop.get('variant') or 'its ' + stop['phase']}), "
                                "and the variants after that were not run" if stop.get("phase") else ""))
        points = chosen.get("nozzle_path")
    elif len(variants) > 1:  # an interrupted run of several keeps a top-level path too: which one is not said
        labels = ", ".join(str(v.get("label")) for v in variants)
        raise ValueError(f"{where}: holds several variants ({labels}); pick one with --variant")
    else:
        points = data.get("nozzle_path")
        if points is None and len(variants) == 1:
            points = variants[0].get("nozzle_path")
    if points is None:
        raise ValueError(f"{where}: has no \"nozzle_path\"")
    return check_path(points, where)


def interruption_note(path, variant: str | None = None) -> str | None:
    """For a run's JSON that was interrupted in its control loop: that the exported path (of ``variant``, as
    ``load_nozzle_path`` takes it) is partial, and how long; None for a complete one."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    stop = data.get("interruption") if isinstance(data, dict) else None
    if not isinstance(stop, dict) or stop.get("phase") != "control":
        return None
    variants = data.get("variants") or []
    if variant is not None and variants:
        labels = [str(v.get("label")) for v in variants]
        label = variant if variant in labels else labels[int(variant)] if variant.isdigit() else variant
        if stop.get("variant") is not None and label != str(stop["variant"]):
            return None  # a variant that ran to its end before the one interrupted
    done = stop.get("steps_done")
    return (f"the run was interrupted after {done} of its {data.get('settings', {}).get('steps', '?')} control steps: "
            "the set-points follow the part of the path it ran")


TRAJECTORY_HEADER = ["t", "x_m", "y_m", "z_m"]
"""The header of ``robot export``'s CSV: the control step, then the set-point in the robot's base frame [m]."""


def _read_csv_points(path: Path, where: str) -> np.ndarray:
    """x, y, z rows (or t, x, y, z) of a CSV, a header and ``#`` comments skipped; ``where`` opens a refusal. A
    header that says metres (``x_m``: what ``write_trajectory`` writes, set-points in the base frame) is refused: a
    nozzle path is in the scene's frame, in cm."""
    rows, skipped = [], 0
    with open(path, newline="") as f:
        for row in csv.reader(f):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                values = [float(v) for v in row]
            except ValueError:
                if not rows:
                    skipped += 1
                    if any(v.strip().lower().endswith("_m") for v in row):
                        follow = row[0].strip() == "step" and "target_x_cm" in row
                        made = ("the per-step table that 'robot follow' writes, whose set-points and tips are in m "
                                "in the robot's base frame" if follow else
                                "the set-points that 'robot export' writes in the robot's base frame")
                        raise ValueError(
                            f"{where}: its header ({','.join(row)}) says metres, as {made}; a nozzle path is in the "
                            "scene's frame, in cm (a run's JSON, or x,y,z rows in cm)") from None
                    continue  # a header
                raise ValueError(f"{where}: row {row!r} is not numbers") from None
            if len(values) not in (3, 4):
                raise ValueError(f"{where}: expected x, y, z (or t, x, y, z) per row, got {row!r}")
            rows.append(values[-3:])
    if not rows:  # empty, or every line taken for a header: not comma-separated
        raise ValueError(f"{where}: no row of comma-separated numbers (x,y,z or t,x,y,z)"
                         + ("; are they separated by spaces, tabs or semicolons?" if skipped else ""))
    return np.asarray(rows, dtype=float).reshape(-1, 3)


def write_trajectory(path, setpoints) -> Path:
    """Write set-points [m] as rows of ``TRAJECTORY_HEADER`` (t, the control step, 0 for the start), atomically."""
    from .outputs import write_csv

    sp = check_path(setpoints, "set-points")
    return write_csv(path, TRAJECTORY_HEADER, ([t, *p] for t, p in enumerate(sp)))


# ----------------------------------------------------------------------------------------------------------
# Robots.
# ----------------------------------------------------------------------------------------------------------


@runtime_checkable
class RobotClient(Protocol):
    """What the closed loop needs from a robot: command a tip set-point, read the measured tip (base frame, m)."""

    def send_setpoint(self, p) -> None:
        """Command the nozzle tip to ``p`` [m], shape (3,), in the base frame."""

    def read_tip(self) -> np.ndarray:
        """The measured nozzle tip [m], shape (3,), in the base frame."""


class SimulatedRobot:
    """A robot that follows set-points one control period at a time.

    Each :meth:`send_setpoint` is one control period of length ``period`` [s]: the tip moves toward the set-point,
    by the fraction ``1 − exp(−period / lag)`` of the way (a first-order lag of time constant ``lag`` [s]; 0: all of
    it), and never by more than ``max_step`` [m]. :meth:`read_tip` then returns where it got to.
    """

    def __init__(self, start, *, max_step: float = MAX_STEP, lag: float = 0.0, period: float = 0.01):
        self.tip = _finite_point(start, "robot start")
        """Tip position [m], shape (3,), base frame."""
        self.max_step = _check_step(max_step)
        if not (math.isfinite(lag) and lag >= 0):
            raise ValueError(f"lag must be a finite time >= 0 [s], got {lag!r}")
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a finite time > 0 [s], got {period!r}")
        self.lag = float(lag)
        self.period = float(period)
        self.setpoint = self.tip.copy()
        """The last set-point received [m]."""

    @property
    def gain(self) -> float:
        """Fraction of the way to the set-point covered in one period (before the step limit)."""
        return 1.0 if self.lag == 0 else 1.0 - math.exp(-self.period / self.lag)

    def send_setpoint(self, p) -> None:
        self.setpoint = _finite_point(p, "set-point")
        goal = self.tip + self.gain * (self.setpoint - self.tip)
        self.tip = clip_step(self.tip, goal, self.max_step)

    def read_tip(self) -> np.ndarray:
        return self.tip.copy()


# ----------------------------------------------------------------------------------------------------------
# MPC in closed loop with a robot.
# ----------------------------------------------------------------------------------------------------------


@dataclass
class FollowResult:
    """One closed-loop episode: per control step the MPC's target, the set-point, the measured tip."""

    targets: np.ndarray
    """MPC targets x_e,t [cm], scene frame, shape (steps, 3)."""
    setpoints: np.ndarray
    """Set-points b_1 … b_steps sent to the robot [m], base frame, shape (steps, 3)."""
    tips: np.ndarray
    """Measured tip at t0 and after each control step [m], base frame, shape (steps + 1, 3)."""
    tips_scene: np.ndarray
    """The same tips in the scene frame [cm] (the nozzle the fluid saw), shape (steps + 1, 3)."""
    remaining: np.ndarray
    """f(t), particles below y_goal over those at t0, shape (steps + 1,)."""
    metrics: dict
    """``mpc.suction_metrics`` of the remaining curve and the measured path (residual, τ50, τ90, path length)."""
    losses: list
    """The MPC's best horizon loss per control step."""
    blood_at_t0: int
    """Particles below y_goal when suction starts."""

    @property
    def tracking_error(self) -> np.ndarray:
        """|x_e,t − measured tip after step t| [cm], shape (steps,): how far the robot lags behind its target."""
        return np.linalg.norm(self.targets - self.tips_scene[1:], axis=1)

    def rows(self):
        """CSV rows: step, target (cm), set-point (m), tip (m), tip in the scene (cm), f(t)."""
        for k in range(len(self.targets)):
            yield [k + 1, *self.targets[k], *self.setpoints[k], *self.tips[k + 1], *self.tips_scene[k + 1],
                   self.remaining[k + 1]]

    HEADER = ["step", "target_x_cm", "target_y_cm", "target_z_cm", "setpoint_x_m", "setpoint_y_m", "setpoint_z_m",
              "tip_x_m", "tip_y_m", "tip_z_m", "tip_scene_x_cm", "tip_scene_y_cm", "tip_scene_z_cm", "remaining"]

    def to_dict(self) -> dict:
        err = self.tracking_error
        return {
            **self.metrics,
            "blood_at_t0": self.blood_at_t0,
            "tracking_error_cm": {"mean": float(err.mean()) if len(err) else 0.0,
                                  "max": float(err.max()) if len(err) else 0.0},
            "remaining": self.remaining,
            "targets_cm": self.targets,
            "setpoints_m": self.setpoints,
            "tips_m": self.tips,
            "tips_scene_cm": self.tips_scene,
            "losses": self.losses,
        }


class RobotTool:
    """The closed loop's tool (``mpc.loop.Tool``) for a robot: each MPC target [cm, scene] becomes the eq. 7–8
    set-point [m, base] sent to the robot, and the tip the robot then reports, back in the scene, is where the
    nozzle is for the fluid and for the next plan. Keeps what it sent and measured, step by step."""

    def __init__(self, frames: Frames, *, max_step: float = MAX_STEP, lag: float = 0.0, period: float = 0.01,
                 robot: RobotClient | None = None):
        self.frames = frames
        self.max_step, self.lag, self.period = max_step, lag, period
        self.robot = robot
        self.targets: list = []
        self.setpoints: list = []
        self.tips: list = []
        """Measured tips [m, base frame], the start first."""
        self._generator: SetpointGenerator | None = None

    def reset(self, start) -> np.ndarray:
        """Put the robot (a :class:`SimulatedRobot`, unless one was given) at the nozzle's start [cm], shape (1, 3);
        returns where it measures its tip, in the scene [cm], shape (1, 3)."""
        start_b = self.frames.scene_to_base(np.asarray(start, dtype=float).reshape(-1, 3)[0])
        if self.robot is None:
            self.robot = SimulatedRobot(start_b, max_step=self.max_step, lag=self.lag, period=self.period)
        tip = np.asarray(self.robot.read_tip(), dtype=float)
        self._generator = SetpointGenerator(tip, self.max_step)
        self.targets, self.setpoints, self.tips = [], [], [tip]
        return self.frames.base_to_scene(tip)[None]

    def __call__(self, targets) -> np.ndarray:
        target = np.asarray(targets, dtype=float).reshape(-1, 3)[0]
        setpoint = self._generator.next(self.frames.scene_to_base(target))
        self.robot.send_setpoint(setpoint)
        tip = np.asarray(self.robot.read_tip(), dtype=float)
        self.targets.append(target)
        self.setpoints.append(setpoint)
        self.tips.append(tip)
        return self.frames.base_to_scene(tip)[None]


def follow(scene, *, frames: Frames | None = None, steps: int = 300, warmup: int = 200, mpc=None,
           start_samples: int = 10, lookahead: int = 100, max_step: float = MAX_STEP, lag: float = 0.0,
           robot: RobotClient | None = None, device=None, seed: int = 0, observer=None) -> FollowResult:
    """Run the MPC in closed loop against a robot (default: a :class:`SimulatedRobot` at the MPC's start).

    The episode (``mpc.Episode``): the cavity fills for ``warmup`` steps with the suction off; Algorithm 3
    (``start_samples`` candidates, ``lookahead`` steps; 0 samples: the scene's start) picks the start, where the
    robot begins. Then every control step of the loop re-plans from the fluid state with the nozzle where the robot
    measured its tip (``mpc.MPCParams``), and the :class:`RobotTool` turns the target into the eq. 7–8 set-point
    (≤ ``max_step`` [m]) and steps the fluid with the nozzle at the tip the robot reached. ``observer`` sees the
    ``mpc.StepRecord`` of every control step (for progress bars).
    """
    import warp as wp

    from hemosuction.mpc import Episode, EpisodeSettings, MPCParams

    frames = frames or Frames()
    mpc = mpc or MPCParams()
    settings = EpisodeSettings(warmup=warmup, steps=steps, horizon=mpc.horizon, iterations=mpc.iterations,
                               start_samples=start_samples, lookahead=lookahead, seed=seed)
    episode = Episode(scene, "mpc", settings, mpc=mpc, device=wp.get_device(device))
    tool = RobotTool(frames, max_step=max_step, lag=lag, period=episode.model.params.dt, robot=robot)
    (result,), = episode.run(observer=observer, tool=tool)
    return FollowResult(
        targets=np.asarray(tool.targets).reshape(-1, 3), setpoints=np.asarray(tool.setpoints).reshape(-1, 3),
        tips=np.asarray(tool.tips), tips_scene=result.nozzle_path, remaining=np.asarray(result.remaining, float),
        metrics=result.metrics.to_dict(), losses=result.losses, blood_at_t0=result.blood_at_t0,
    )


__all__ = ["TRAJECTORY_HEADER", "interruption_note", 
    "MAX_STEP",
    "Frames",
    "FollowResult",
    "RobotClient",
    "RobotTool",
    "SetpointGenerator",
    "SimulatedRobot",
    "base_setpoints",
    "check_path",
    "check_rigid",
    "clip_step",
    "follow",
    "invert_rigid",
    "load_nozzle_path",
    "load_transform",
    "write_trajectory",
]
