"""The bleed: an emitter that activates particles at a bleed point (DESIGN §3b, §6)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from hemosuction.kernels import EmitterData


@dataclass(kw_only=True)
class Emitter:
    """A bleed point that emits a row of ``count_across`` particles every ``count_across / rate`` steps."""

    position: tuple[float, float, float]
    """Centre of a row of new particles [cm]."""
    direction: tuple[float, float, float]
    """Jet direction (normalised on use)."""
    rate: float = 1.0
    """Mean emission rate [particles / step]."""
    speed: float = 5.0
    """Jet speed [cm/s]."""
    max_particles: int = 500
    """Most particles ever emitted."""
    width: float = 1.0
    """Spread of a row across the jet, horizontal and perpendicular to it [cm]."""
    count_across: int = 3
    """Particles per row."""
    start_step: int = 0
    """Step of the first row."""

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=float)
        p = np.asarray(self.position, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise ValueError(f"Emitter.direction = {self.direction!r} must be a finite, non-zero 3-vector")
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"Emitter.position = {self.position!r} must be a finite 3-vector")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"Emitter.rate = {self.rate!r} must be finite and > 0")
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"Emitter.speed = {self.speed!r} must be finite and >= 0")
        if int(self.max_particles) < 1:
            raise ValueError(f"Emitter.max_particles = {self.max_particles!r} must be >= 1")
        if int(self.count_across) < 1:
            raise ValueError(f"Emitter.count_across = {self.count_across!r} must be >= 1")
        if not (math.isfinite(self.width) and self.width >= 0):
            raise ValueError(f"Emitter.width = {self.width!r} must be finite and >= 0")

    @classmethod
    def from_spec(cls, spec) -> "Emitter":
        """From a ``scenes.EmitterSpec``."""
        return cls(
            position=tuple(float(v) for v in spec.position),
            direction=tuple(float(v) for v in spec.direction),
            rate=float(spec.rate),
            speed=float(spec.speed),
            max_particles=int(spec.max_particles),
            width=float(spec.width),
            count_across=int(spec.count_across),
            start_step=int(spec.start_step),
        )

    @property
    def period(self) -> float:
        """Steps between two rows."""
        return self.count_across / self.rate

    def across(self) -> np.ndarray:
        """Spacing vector between neighbours of a row [cm]: horizontal, perpendicular to the jet."""
        d = np.asarray(self.direction, dtype=float)
        d = d / np.linalg.norm(d)
        side = np.cross(d, [0.0, 1.0, 0.0])
        if np.linalg.norm(side) < 1e-6:  # a vertical jet: spread along x
            side = np.array([1.0, 0.0, 0.0])
        side = side / np.linalg.norm(side)
        spacing = self.width / (self.count_across - 1) if self.count_across > 1 else 0.0
        return side * spacing

    def emitted_count(self, step: int) -> int:
        """Particles emitted once the steps before ``step`` have run (the host twin of the kernel's)."""
        if step <= self.start_step:
            return 0
        rows = math.floor((step - 1 - self.start_step) / self.period + 1.0e-4) + 1
        return min(rows * self.count_across, self.max_particles)

    def to_device(self) -> EmitterData:
        data = EmitterData()
        d = np.asarray(self.direction, dtype=float)
        d = d / np.linalg.norm(d)
        data.position = wp.vec3(*self.position)
        data.velocity = wp.vec3(*(d * self.speed))
        data.across = wp.vec3(*self.across())
        data.period = float(self.period)
        data.count_across = int(self.count_across)
        data.start_step = int(self.start_step)
        data.max_particles = int(self.max_particles)
        return data
