"""Figures of the paper's experiments, drawn with matplotlib's Agg canvas (no display, no global backend change) and
written atomically (``outputs.atomic_path``).

- ``suction_curves``: the remaining fraction f(t) against the simulation step, one line per policy, the x axis
  starting at the warm-up's end as in Fig. 4 (with several seeds: the mean, and the band between the lowest and the
  highest seed).
- ``heatmap``: one metric of the emission-point sweep as tiles at the wall emitters over the cavity's plan (tissue
  walls and the obstacle drawn), as in Fig. 5: each tile sits on the wall just behind its emitter, so that two
  emitters 0.05 cm apart in a corner stay apart; a tile whose metric is undefined (a τ never reached) is grey with
  a cross.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .outputs import atomic_path

POLICY_COLORS = {
    "mpc": "#d62728",
    "fixed-emission": "#1f77b4",
    "fixed-end": "#7f7f7f",
    "fixed-middle": "#2ca02c",
    "end-to-emit": "#ff7f0e",
}

TISSUE = "#e8c4b8"
"""Colour of the tissue (walls, obstacle) in the plan view."""


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | os.PathLike) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=fig.dpi, bbox_inches="tight")
    return Path(path)


def suction_curves(path: str | os.PathLike, summary: dict, *, warmup: int, title: str = "") -> Path:
    """Plot the curves of a table summary (``experiment.summarize_table``): per policy the mean of its seeds'
    f(t) against the step t = warm-up … warm-up + steps, with the min–max band over seeds when there are several."""
    fig = _figure(6.4, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for policy, s in summary.items():
        curves = np.array([r["remaining"] for r in s["per_seed"]], dtype=float)
        steps = warmup + np.arange(curves.shape[1])
        color = POLICY_COLORS.get(policy)
        label = s["label"] + (f" (mean of {len(curves)} seeds)" if len(curves) > 1 else "")
        ax.plot(steps, curves.mean(axis=0), color=color, label=label, linewidth=1.6)
        if len(curves) > 1:
            ax.fill_between(steps, curves.min(axis=0), curves.max(axis=0), color=color, alpha=0.2, linewidth=0)
    ax.set_xlabel("simulation step (suction starts at the end of the warm-up)")
    ax.set_ylabel("remaining blood f(t) (fraction of t0)")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def _draw_cavity(ax) -> None:
    """The built-in cavity in plan (x right, z up): tissue around the fluid region and the obstacle block."""
    from matplotlib.patches import Rectangle

    from hemosuction.scenes.author import DOMAIN_MAX, DOMAIN_MIN, FLUID_X, FLUID_Z, OBSTACLE_X, OBSTACLE_Z

    (x0, x1), (z0, z1) = FLUID_X, FLUID_Z
    ax.add_patch(Rectangle((DOMAIN_MIN[0], DOMAIN_MIN[2]), DOMAIN_MAX[0] - DOMAIN_MIN[0],
                           DOMAIN_MAX[2] - DOMAIN_MIN[2], facecolor=TISSUE, edgecolor="none", zorder=0))
    ax.add_patch(Rectangle((x0, z0), x1 - x0, z1 - z0, facecolor="white", edgecolor="#8c564b", zorder=1))
    (ox0, ox1), (oz0, oz1) = OBSTACLE_X, OBSTACLE_Z
    ax.add_patch(Rectangle((ox0, oz0), ox1 - ox0, oz1 - oz0, facecolor=TISSUE, edgecolor="#8c564b", zorder=1))
    ax.set_xlim(DOMAIN_MIN[0], DOMAIN_MAX[0])
    ax.set_ylim(DOMAIN_MIN[2], DOMAIN_MAX[2])
    ax.set_aspect("equal")
    ax.set_xlabel("x [cm]")
    ax.set_ylabel("z [cm]")


def _tile_centre(point: dict, tile: float) -> tuple[float, float]:
    """Where a point's tile goes in x–z: on the wall behind its emitter (the tile's inner edge on the wall's surface,
    ``WALL_OFFSET`` behind the bleed, against its jet direction), so that the emitters of two walls that meet in a
    corner get tiles side by side; at the point itself when it has no direction."""
    from hemosuction.scenes.builtin import WALL_OFFSET

    x, z = float(point["position"][0]), float(point["position"][2])
    d = np.array([point.get("direction", [0.0, 0.0, 0.0])[i] for i in (0, 2)], dtype=float)
    n = float(np.linalg.norm(d))
    if n > 0:
        x, z = np.array([x, z]) - d / n * (WALL_OFFSET + tile / 2)
    return float(x), float(z)


def heatmap(path: str | os.PathLike, points: list[dict], metric: str, *, label: str = "", title: str = "",
            tile: float = 0.36, cmap: str = "viridis") -> Path:
    """Tiles of side ``tile`` [cm], one per point on the wall behind its emitter (``position`` [cm] and jet
    ``direction``; without a direction at the position), coloured by ``point[metric]`` (None: grey with a cross),
    over the cavity's plan, with a colour bar."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import Rectangle

    fig = _figure(6.4, 5.0)
    ax = fig.add_subplot(1, 1, 1)
    _draw_cavity(ax)
    values = [p[metric] for p in points]
    defined = [v for v in values if v is not None]
    lo, hi = (min(defined), max(defined)) if defined else (0.0, 1.0)
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-3), hi + 0.5 * max(abs(hi), 1e-3)
    norm = Normalize(lo, hi)
    colors = colormaps[cmap]
    missing = False
    for p, v in zip(points, values):
        x, z = _tile_centre(p, tile)
        face = "#c7c7c7" if v is None else colors(norm(v))
        ax.add_patch(Rectangle((x - tile / 2, z - tile / 2), tile, tile, facecolor=face, edgecolor="black",
                               linewidth=0.4, zorder=3))
        if v is None:
            missing = True
            ax.plot([x], [z], marker="x", color="black", markersize=4, zorder=4)
    fig.colorbar(ScalarMappable(norm=norm, cmap=colors), ax=ax, label=label, shrink=0.85)
    if missing:
        ax.text(0.0, -0.2, "grey ×: not reached in any run", transform=ax.transAxes, fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)


__all__ = ["POLICY_COLORS", "heatmap", "suction_curves"]
