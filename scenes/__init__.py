"""Scenes: the in-memory :class:`Scene` (cm, Y up), the USD loader (schema v1) and the built-in cavities.

``load(path)`` reads a user stage, ``resolve(name_or_path)`` a built-in name or a path, ``builtin_names()``
lists the built-ins, ``author_builtin(name, out_path)`` regenerates one, ``wall_emitters()`` gives the
heatmap's 92 bleeds; ``generate_cavity(kind, seed)`` / ``write_cavity(kind, seed, out_path)`` draw a procedural
cavity and ``SUITES`` / ``suite_stages(name)`` / ``write_suite(name, folder)`` name and write fixed sets of them.
``pxr`` and ``manifold3d`` are imported only when a stage is read or written.

Modules: ``scene`` (:class:`Scene`, its parts and the :class:`SceneDescription` a stage states), ``usd`` (the
schema and reading a stage: ``describe``), ``geometry`` (mesh geometry: union, solid checks, ``signed_distance``),
``build`` (from a description to a Scene: ``build_scene``, ``load``), ``author`` (the built-ins in code, writing
stages), ``builtin`` (the shipped built-ins), ``procedural`` (cavities drawn from a seed, and the suites),
``camera`` (the pinhole camera, a stage's own or a scene's default view), ``observation`` (particles from a camera's view), ``box`` (a box scene in code).
"""

from .author import builtin_scene, write_stage
from .builtin import author_builtin, builtin_names, builtin_path, load_builtin, resolve, wall_emitters
from .build import load
from .geometry import signed_distance
from .camera import Camera, CameraSpec, camera_from_spec, default_camera, scene_camera
from .observation import Observation, from_observation, load_observation, observed_volume, save_observation
from .procedural import SUITES, CavitySpec, GeneratedCavity, generate_cavity, suite_stages, write_cavity, write_suite
from .scene import EmitterSpec, Landmarks, Scene, SceneDescription, SceneError, SuctionSpec, solid_hash
from .usd import describe

__all__ = [
    "SUITES",
    "Camera",
    "CameraSpec",
    "CavitySpec",
    "EmitterSpec",
    "GeneratedCavity",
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
    "camera_from_spec",
    "default_camera",
    "describe",
    "from_observation",
    "generate_cavity",
    "load",
    "load_builtin",
    "load_observation",
    "observed_volume",
    "resolve",
    "save_observation",
    "scene_camera",
    "signed_distance",
    "solid_hash",
    "suite_stages",
    "wall_emitters",
    "write_cavity",
    "write_stage",
    "write_suite",
]
