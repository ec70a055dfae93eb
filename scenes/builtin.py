"""The built-in scenes: their names, their shipped ``.usda`` files, and the heatmap's wall emitters.

The files in ``scenes/data/`` are data, committed: ``load_builtin`` reads them like any user stage. Each carries,
beside its tissue and obstacle meshes, their union as a ``"solid"`` mesh, so the walls the fluid meets are the
same bit for bit whatever boolean library a machine has (``Scene.solid_hash`` shows it; ``tests/test_scenes.py``
pins each built-in's). They were made by ``scenes.author`` in code; ``author_builtin(name, out,
from_code=True)`` makes them again with this machine's manifold3d, whose triangles may differ from the shipped
ones: replacing a shipped file changes the simulation, so it means re-running ``docs/RESULTS.md``.
``hemosuction scene author NAME --out PATH`` writes the shipped data (in any units and up axis) as a starting
point for a stage of one's own.
"""

from __future__ import annotations

import os
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np

from .author import BUILTIN_NAMES, FLOOR_TOP, FLUID_X, FLUID_Z, OBSTACLE_X, OBSTACLE_Z, builtin_description, write_stage
from .build import load
from .scene import EmitterSpec, Scene, SceneError
from .usd import describe

WALL_OFFSET = 0.2
"""How far a wall emitter sits off its wall, inside the fluid [cm]."""
WALL_EMITTER_SPEED = 5.0
"""Jet speed of a wall emitter, along the wall's inward normal [cm/s]."""

# The 8 straight wall segments that bound the U-shaped channel, in x–z [cm]: (label, start, end, inward
# normal, spacing). Long walls get emitters 0.5 apart, the three 2.4 cm walls 0.4 apart; each segment holds
# floor(length / spacing) emitters, centred on it: 18 + 14 + 18 + 6 + 12 + 6 + 12 + 6 = 92 (DESIGN §3b).
(_X0, _X1), (_Z0, _Z1) = FLUID_X, FLUID_Z
(_OX0, _OX1), (_OZ0, _OZ1) = OBSTACLE_X, OBSTACLE_Z
WALL_SEGMENTS = (
    ("wall z=0.5", (_X0, _Z0), (_X1, _Z0), (0.0, 1.0), 0.5),  # 9.0 cm: 18
    ("wall x=9.5", (_X1, _Z0), (_X1, _Z1), (-1.0, 0.0), 0.5),  # 7.2 cm: 14
    ("wall z=7.7", (_X1, _Z1), (_X0, _Z1), (0.0, -1.0), 0.5),  # 9.0 cm: 18
    ("wall x=0.5, high z", (_X0, _Z1), (_X0, _OZ1), (1.0, 0.0), 0.4),  # 2.4 cm: 6
    ("obstacle face z=5.3", (_OX0, _OZ1), (_OX1, _OZ1), (0.0, 1.0), 0.5),  # 6.0 cm: 12
    ("obstacle end x=6.5", (_OX1, _OZ1), (_OX1, _OZ0), (1.0, 0.0), 0.4),  # 2.4 cm: 6
    ("obstacle face z=2.9", (_OX1, _OZ0), (_OX0, _OZ0), (0.0, -1.0), 0.5),  # 6.0 cm: 12
    ("wall x=0.5, low z", (_X0, _OZ0), (_X0, _Z0), (1.0, 0.0), 0.4),  # 2.4 cm: 6
)
"""The heatmap's wall segments: (label, start (x, z), end (x, z), inward normal (x, z), spacing) [cm]."""
CORNER_ROW_WIDTHS = {0: 0.75, 17: 0.75, 18: 0.95, 31: 0.95, 32: 0.75, 49: 0.75, 50: 0.65, 56: 0.8, 85: 0.8, 91: 0.65}
"""The rows [cm] of the wall emitters beside a corner (wall emitter index → width): a row of the default 1 cm
across would start its end particle past the middle of the corner's other wall (0.6 cm thick at the floor), whose
far side the walls push it out of (``scenes.build.jet_problem``): a third of the bleed, 50–67 of 201 particles
after the 200-step warm-up, ended inside the walls. Each is the widest row, in steps of 0.05 cm, that the check
passes (``tests/test_scenes.py`` checks both)."""


def builtin_names() -> tuple[str, ...]:
    """Names of the built-in scenes."""
    return BUILTIN_NAMES


def builtin_path(name: str) -> Path:
    """Path of a built-in scene's shipped ``.usda`` file."""
    if name not in BUILTIN_NAMES:
        raise KeyError(f"no built-in scene {name!r}; built-ins: {', '.join(BUILTIN_NAMES)}")
    return Path(str(resources.files("hemosuction.scenes") / "data" / f"{name}.usda"))


def load_builtin(name: str) -> Scene:
    """Load a built-in scene from its shipped ``.usda`` file."""
    return load(builtin_path(name), name=name)


def author_builtin(
    name: str, out_path: str | os.PathLike, *, meters_per_unit: float = 0.01, up_axis: str = "Y",
    from_code: bool = False,
) -> Path:
    """Write built-in ``name`` as a stage at ``out_path`` (atomically) in the given units and up axis; returns the
    path. By default the shipped data, solid included (so a stage made from it runs exactly as the built-in);
    ``from_code``: authored in code now, with the solid united by this machine's manifold3d."""
    if name not in BUILTIN_NAMES:
        raise KeyError(f"no built-in scene {name!r}; built-ins: {', '.join(BUILTIN_NAMES)}")
    description = (builtin_description(name, with_solid=True) if from_code
                   else describe(builtin_path(name), name=name))
    return write_stage(description, out_path, meters_per_unit=meters_per_unit, up_axis=up_axis)


def resolve(name_or_path: str | os.PathLike, *, allow_composition_errors: bool = False) -> Scene:
    """A built-in scene by name (``case1``, ``case2``, ``cavity``), else the USD file at that path
    (``scenes.load``, with ``allow_composition_errors``).

    An existing file wins over a built-in of the same name.
    """
    if isinstance(name_or_path, str) and name_or_path in BUILTIN_NAMES and not Path(name_or_path).is_file():
        return load_builtin(name_or_path)
    try:
        return load(name_or_path, allow_composition_errors=allow_composition_errors)
    except SceneError as exc:
        if str(exc).endswith(": no such file"):
            raise SceneError(f"{exc} (and no built-in scene has that name: {', '.join(BUILTIN_NAMES)})") from None
        raise


def wall_emitters(scene: Scene | None = None) -> list[EmitterSpec]:
    """The heatmap's 92 bleeds along the built-in cavity's 8 straight wall segments (DESIGN §3b).

    Each sits ``WALL_OFFSET`` = 0.2 cm off its wall at the floor's height y = 1 and jets along the wall's inward
    normal at 5 cm/s; along a segment they are spaced as ``WALL_SEGMENTS`` says, centred. Those off the outer
    walls lie inside the r = 0.5 floor fillet by 0.08 cm, like the authors' own bleed points (the solver's wall
    projection lifts them). Rate, particle cap, width and row size are copied from ``scene.emitter`` when a
    scene is given (the geometry is always the built-in cavity's), else the ``EmitterSpec`` defaults; the ten
    beside a corner have a narrower row (``CORNER_ROW_WIDTHS``, when the copied width is wider).
    """
    template = scene.emitter if scene is not None else EmitterSpec(position=np.zeros(3), direction=np.ones(3))
    emitters = []
    for _label, start, end, normal, spacing in WALL_SEGMENTS:
        start, end, normal = np.array(start), np.array(end), np.array(normal)
        length = float(np.linalg.norm(end - start))
        along = (end - start) / length
        count = int(np.floor(length / spacing + 1e-9))
        margin = (length - (count - 1) * spacing) / 2.0
        for k in range(count):
            x, z = start + (margin + k * spacing) * along + WALL_OFFSET * normal
            emitters.append(
                replace(
                    template,
                    position=np.array([x, FLOOR_TOP, z]),
                    direction=np.array([normal[0], 0.0, normal[1]]),
                    speed=WALL_EMITTER_SPEED,
                    width=min(float(template.width), CORNER_ROW_WIDTHS.get(len(emitters), np.inf)),
                )
            )
    return emitters
