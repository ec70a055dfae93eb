"""Scenes: the in-memory :class:`Scene` (cm, Y up), the USD loader (schema v1) and the built-in cavities.

``load(path)`` reads a user stage, ``resolve(name_or_path)`` a built-in name or a path, ``builtin_names()``
lists the built-ins, ``author_builtin(name, out_path)`` regenerates one, ``wall_emitters()`` gives the
heatmap's 92 bleeds. ``pxr`` and ``manifold3d`` are imported only when a stage is read or written.
"""

from .author import builtin_scene, write_stage
from .builtin import author_builtin, builtin_names, builtin_path, load_builtin, resolve, wall_emitters
from .load import SceneDescription, describe, load, signed_distance
from .observation import Camera, Observation, from_observation, load_observation, observed_volume, save_observation
from .scene import EmitterSpec, Landmarks, Scene, SceneError, SuctionSpec, solid_hash

__all__ = [
    "Camera",
    "EmitterSpec",
    "Landmarks",
    "Scene",
    "Observation",
    "SceneDescription",
    "SceneError",
    "SuctionSpec",
    "author_builtin",
    "builtin_names",
    "builtin_path",
    "builtin_scene",
    "describe",
    "from_observation",
    "load",
    "load_builtin",
    "load_observation",
    "observed_volume",
    "resolve",
    "save_observation",
    "signed_distance",
    "solid_hash",
    "wall_emitters",
    "write_stage",
]
