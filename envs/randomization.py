"""Domain randomisation: what changes from one episode to the next, drawn at each reset from the env's generator.

``Randomization`` says which quantities vary and how much; ``draw(rng)`` makes one ``Draw`` from a seeded
``numpy.random.Generator``, always in the same order (cavity, fluid, bleed), so an env reset with the same seed
gets the same episode on any machine. Everything is off by default (the scene as it is, the authors' physics).

- ``scenes``: a list of scenes (built-in names, USD paths or ``scenes.Scene``) to draw the cavity from;
  ``cavity_kinds``: a procedural cavity of one of these kinds (``scenes.procedural``) from a drawn seed instead.
- ``fluid``: ``SimParams`` fields and (low, high) ranges, drawn uniformly (e.g. ``{"xsph_viscosity": (0, 0.05)}``).
- ``bleed_rate`` / ``bleed_speed``: factors (low, high) on the scene's emission rate and jet speed.
- ``bleed_offset``: the bleed point moved by up to this much in x and z [cm], redrawn (up to 100 times) until the
  blood would still enter the cavity (``scenes.build.bleed_problem``); ``bleed_turn``: the jet turned about the
  vertical by up to this many degrees. A drawn bleed whose new blood would start past the middle of a wall or beyond
  one (``scenes.build.jet_problem``, what a stage's load refuses) is drawn again.

The cavity and the fluid belong to a model; a ``SuctionVectorEnv``'s worlds share one, drawn from world 0's
generator when every world resets together, while each world draws its own bleed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from hemosuction.pbf import SimParams

BLEED_TRIES = 100
"""Draws of a bleed offset before giving up on a cavity where it cannot be placed."""
JET_TRIES = 100
"""Draws of a whole bleed before giving up on one whose new blood would start past the middle of a wall or beyond
one (``scenes.build.jet_problem``)."""


def _range(name: str, value, low_bound: float = -math.inf) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"Randomization.{name}: expected a (low, high) pair, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and low_bound <= lo <= hi):
        raise ValueError(f"Randomization.{name}: expected finite low <= high (low >= {low_bound:g}), got "
                         f"({lo:g}, {hi:g})")
    return lo, hi


@dataclass(kw_only=True)
class Randomization:
    """Which quantities vary per episode and by how much (module docstring); None / 0 leaves one as the scene has
    it."""

    scenes: list | None = None
    """Cavities to draw from uniformly (built-in names, USD paths, ``scenes.Scene``)."""
    cavity_kinds: list[str] | None = None
    """Procedural cavity kinds (``scenes.procedural``) to draw a kind and a seed from. On the CPU their walls are met
    with the mesh query when ``SimParams.walls`` is "auto" (a wall grid would take seconds to sample at each reset)."""
    fluid: dict = field(default_factory=dict)
    """``SimParams`` field → (low, high), drawn uniformly (an integer field gets a rounded draw)."""
    bleed_rate: tuple[float, float] | None = None
    """Factor (low, high) on the emission rate [particles / step]."""
    bleed_speed: tuple[float, float] | None = None
    """Factor (low, high) on the jet speed [cm/s]."""
    bleed_offset: float = 0.0
    """Largest move of the bleed point along x and along z [cm]."""
    bleed_turn: float = 0.0
    """Largest turn of the jet about the vertical [degrees]."""

    def __post_init__(self) -> None:
        if self.scenes is not None and self.cavity_kinds is not None:
            raise ValueError("Randomization: give scenes or cavity_kinds, not both")
        if self.scenes is not None:
            if isinstance(self.scenes, (str, bytes)) or not hasattr(self.scenes, "__len__"):
                raise ValueError(f"Randomization.scenes: expected a list of scenes (names, paths or Scenes), got "
                                 f"{self.scenes!r}")
            self.scenes = list(self.scenes)
            if not self.scenes:
                raise ValueError("Randomization.scenes: the list is empty")
        if self.cavity_kinds is not None and isinstance(self.cavity_kinds, (str, bytes)):
            raise ValueError(f"Randomization.cavity_kinds: expected a list of kinds, got {self.cavity_kinds!r}")
        if self.cavity_kinds is not None:
            from hemosuction.scenes import procedural

            self.cavity_kinds = [str(k) for k in self.cavity_kinds]
            unknown = [k for k in self.cavity_kinds if k not in procedural.KINDS]
            if unknown or not self.cavity_kinds:
                raise ValueError(f"Randomization.cavity_kinds: {unknown or 'none given'}; choose from "
                                 f"{', '.join(procedural.KINDS)}")
        fields = {f.name: f for f in dataclasses.fields(SimParams)}
        fluid = {}
        for name, value in dict(self.fluid).items():
            if name not in fields or fields[name].type not in ("float", "int", float, int):
                numeric = sorted(n for n, f in fields.items() if f.type in ("float", "int", float, int))
                raise ValueError(f"Randomization.fluid: {name!r} is not a numeric SimParams field ({', '.join(numeric)})")
            fluid[name] = _range(f"fluid[{name!r}]", value)
            for end in fluid[name]:  # each end of the range must be a setting SimParams takes (else a reset fails)
                v = int(round(end)) if fields[name].type in ("int", int) else end
                try:
                    SimParams(**{name: v})
                except ValueError as exc:
                    raise ValueError(f"Randomization.fluid[{name!r}]: the range {fluid[name]} reaches a setting "
                                     f"SimParams refuses ({exc})") from None
        self.fluid = fluid
        self.bleed_rate = _range("bleed_rate", self.bleed_rate, 1e-6)
        self.bleed_speed = _range("bleed_speed", self.bleed_speed, 0.0)
        for name in ("bleed_offset", "bleed_turn"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"Randomization.{name}: expected a finite value >= 0, got {v!r}")
            setattr(self, name, v)

    @property
    def varies_model(self) -> bool:
        """Whether a draw can change the cavity or the physics (a new model), not just the bleed."""
        return bool(self.scenes or self.cavity_kinds or self.fluid)

    def draw_model(self, rng: np.random.Generator, scene, sim: SimParams, *,
                   generate: bool = True) -> tuple[object, SimParams, dict]:
        """The cavity and the physics of one episode: (scene or scene source, SimParams, what was drawn). The scene
        comes back as given, as an entry of ``scenes`` (name, path or Scene) or as a generated ``Scene`` (None with
        ``generate`` False: the draws are made, the cavity is not built)."""
        drawn = {}
        if self.scenes is not None:
            k = int(rng.integers(len(self.scenes)))
            scene = self.scenes[k]
            drawn["scene_index"] = k
        elif self.cavity_kinds is not None:
            from hemosuction.scenes import procedural

            kind = self.cavity_kinds[int(rng.integers(len(self.cavity_kinds)))]
            seed = int(rng.integers(procedural.MAX_SEED + 1))
            scene = procedural.generate_cavity(kind, seed).scene() if generate else None
            drawn["cavity"] = {"kind": kind, "seed": seed}
        if self.fluid:
            fields = {f.name: f for f in dataclasses.fields(SimParams)}
            values = {}
            for name, (lo, hi) in self.fluid.items():
                v = float(rng.uniform(lo, hi))
                values[name] = int(round(v)) if fields[name].type in ("int", int) else v
            sim = dataclasses.replace(sim, **values)
            drawn["fluid"] = values
        return scene, sim, drawn

    def draw_bleed(self, rng: np.random.Generator, scene, distance=None) -> tuple[object, dict]:
        """The bleed of one episode in ``scene`` (an ``EmitterSpec``) and what was drawn.

        A drawn bleed is kept only if its blood would enter the cavity (``scenes.build.bleed_problem``, the point;
        up to :data:`BLEED_TRIES` offsets a draw) and its new blood would not start past the middle of a wall or
        beyond one (``scenes.build.jet_problem``, the rows and the jet: a faster or turned jet, or a moved point, can
        put them there, as a stage's load refuses). Otherwise the whole bleed is drawn again, up to
        :data:`JET_TRIES` times; what was drawn says how many draws were refused (``bleed_draws_refused``). A first
        draw that passes is what it was before the jet was checked. ``distance``
        measures the walls for the jet's check (``Model.wall_distance``, the walls the fluid meets; by default the
        exact distance to the scene's solid, up to half a second a check)."""
        from hemosuction.scenes.build import jet_problem

        e = scene.emitter
        problem = None
        for refused in range(JET_TRIES):
            emitter, drawn = self._draw_bleed_once(rng, scene)
            if emitter is e:
                return e, drawn
            problem = jet_problem(scene, emitter, distance=distance)
            if problem is None:
                return emitter, {**drawn, "bleed_draws_refused": refused}
        raise ValueError(f"Randomization: no bleed drawn in {JET_TRIES} tries in scene {scene.name!r} would keep its "
                         f"new blood on the cavity's side of the walls (bleed_rate {self.bleed_rate}, bleed_speed "
                         f"{self.bleed_speed}, bleed_turn {self.bleed_turn:g}, bleed_offset {self.bleed_offset:g}): "
                         "narrow these ranges, or move the scene's own bleed away from the wall; the last draw's "
                         f"problem: {problem}")

    def _draw_bleed_once(self, rng: np.random.Generator, scene) -> tuple[object, dict]:
        """One draw of the bleed: the rate, speed and turn, then offsets until the point is in the cavity."""
        from hemosuction.scenes.build import bleed_problem

        e, drawn = scene.emitter, {}
        changes = {}
        if self.bleed_rate is not None:
            drawn["bleed_rate_factor"] = float(rng.uniform(*self.bleed_rate))
            changes["rate"] = e.rate * drawn["bleed_rate_factor"]
        if self.bleed_speed is not None:
            drawn["bleed_speed_factor"] = float(rng.uniform(*self.bleed_speed))
            changes["speed"] = e.speed * drawn["bleed_speed_factor"]
        if self.bleed_turn > 0:
            angle = math.radians(float(rng.uniform(-self.bleed_turn, self.bleed_turn)))
            c, s = math.cos(angle), math.sin(angle)
            d = np.asarray(e.direction, float)
            changes["direction"] = np.array([c * d[0] + s * d[2], d[1], -s * d[0] + c * d[2]])
            drawn["bleed_turn_degrees"] = math.degrees(angle)
        if self.bleed_offset > 0:
            for _ in range(BLEED_TRIES):
                offset = rng.uniform(-self.bleed_offset, self.bleed_offset, size=2)
                position = np.asarray(e.position, float) + np.array([offset[0], 0.0, offset[1]])
                if bleed_problem(scene, position) is None:
                    break
            else:
                raise ValueError(f"Randomization.bleed_offset = {self.bleed_offset:g} cm: no valid bleed point found "
                                 f"in {BLEED_TRIES} draws around {np.round(e.position, 4).tolist()} cm in scene "
                                 f"{scene.name!r}; the last: {bleed_problem(scene, position)}")
            changes["position"] = position
            drawn["bleed_position"] = position.tolist()
        return (dataclasses.replace(e, **changes) if changes else e), drawn


__all__ = ["Randomization"]
