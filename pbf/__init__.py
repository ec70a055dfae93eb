"""The differentiable position-based fluid model: parameters, Model / State / Control, the solver (paper Alg. 1)
and the taped horizon rollout.

``Model.from_scene(scene)`` holds the constants (the walls as a ``wp.Mesh``, one ``scenes.EmitterSpec`` per world,
turned into the kernels' ``EmitterData`` by ``emitter_data``); ``model.state()`` and ``model.control()`` are what
changes; ``SolverPBF.step(state_in, state_out, control)`` is one step (``GraphStepper`` replays it from a captured
graph, ``ThreadedStepper`` splits it over CPU cores); ``Rollout`` records ``horizon`` steps on a tape for dL/dU;
``CameraView`` renders what a camera sees of the blood (differentiably). Time-stepping loops live one level up, in
``mpc.ClosedLoop``.
"""

from .arena import Arena, ArenaLayout
from .blood_map import BloodMap
from .camera import CameraView, shade, unshade
from .model import Control, Model, State, emitter_data, lattice_density
from .neighbors import NeighborGrid
from .params import SimParams, SuctionParams
from .rollout import Rollout
from .solver import GraphStepper, SolverPBF, StepScratch
from .threaded import ThreadedStepper, cpu_threads

__all__ = [
    "Arena",
    "ArenaLayout",
    "BloodMap",
    "CameraView",
    "shade",
    "unshade",
    "NeighborGrid",
    "Control",
    "Model",
    "State",
    "emitter_data",
    "lattice_density",
    "SimParams",
    "SuctionParams",
    "Rollout",
    "GraphStepper",
    "SolverPBF",
    "StepScratch",
    "ThreadedStepper",
    "cpu_threads",
]
