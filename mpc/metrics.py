"""Suction metrics of the paper (§IV-A, eq. 9): the remaining fraction f(t), its residual, the reduction times τ and
the nozzle's path length."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


def remaining_fraction(below_counts, initial: int | None = None) -> np.ndarray:
    """f(t) = particles below y_goal at t / particles below y_goal at t0, for counts that start at t0.

    ``initial`` overrides the count at t0 (the first entry). With no blood at t0 the curve is all zeros."""
    counts = np.asarray(below_counts, dtype=float)
    base = float(counts[0] if initial is None else initial)
    if base <= 0:
        return np.zeros_like(counts)
    return counts / base


def tau(curve, level: float) -> int | None:
    """The first t − t0 with f(t) ≤ level (curve[0] is t0), or None when the curve never gets there."""
    f = np.asarray(curve, dtype=float)
    hits = np.flatnonzero(f <= level + 1e-12)
    return int(hits[0]) if len(hits) else None


def path_length(nozzle_path, horizontal: bool = False) -> float:
    """Length of the nozzle's path [cm]; ``horizontal``: in the x–z plane only (the heatmaps' measure)."""
    p = np.asarray(nozzle_path, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    d = np.diff(p, axis=0)
    if horizontal:
        d = d[:, [0, 2]]
    return float(np.linalg.norm(d, axis=1).sum())


@dataclass(kw_only=True)
class SuctionMetrics:
    """What Tables I–II report for one run, plus τ60 for the heatmaps and the path lengths."""

    residual: float
    """f(t_f), the remaining fraction at the end."""
    tau50: int | None
    """Steps from t0 until f ≤ 50 %, or None."""
    tau90: int | None
    """Steps from t0 until f ≤ 10 % (90 % removed), or None."""
    tau60: int | None
    """Steps from t0 until f ≤ 40 % (60 % removed), or None."""
    path_length: float
    """Nozzle path length over the controlled steps [cm]."""
    path_length_xz: float
    """Its x–z part [cm]."""

    def to_dict(self) -> dict:
        return asdict(self)


def suction_metrics(remaining, nozzle_path) -> SuctionMetrics:
    """Metrics of a curve f (one value per step from t0) and the nozzle path over the same steps."""
    f = np.asarray(remaining, dtype=float)
    return SuctionMetrics(
        residual=float(f[-1]),
        tau50=tau(f, 0.5),
        tau90=tau(f, 0.1),
        tau60=tau(f, 0.4),
        path_length=path_length(nozzle_path),
        path_length_xz=path_length(nozzle_path, horizontal=True),
    )


def average_metrics(runs: list[SuctionMetrics]) -> dict:
    """The mean over runs (Table II's "(avg)"): a τ is averaged only if every run reached it, else None."""
    out = {}
    for key in ("residual", "tau50", "tau90", "tau60", "path_length", "path_length_xz"):
        values = [getattr(r, key) for r in runs]
        if any(v is None for v in values):
            out[key] = None
        else:
            mean = float(np.mean(values))
            out[key] = mean if not math.isnan(mean) else None
    return out
