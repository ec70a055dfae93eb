"""The differentiable position-based fluid model: parameters, Model / State / Control, the solver (paper Alg. 1),
the emitter and the taped horizon rollout."""

from .arena import Arena, ArenaLayout
from .model import Control, Model, State, emitter_data, lattice_density
from .neighbors import NeighborGrid
from .params import SimParams, SuctionParams
from .rollout import Rollout
from .solver import GraphStepper, SolverPBF, StepScratch

__all__ = [
    "Arena",
    "ArenaLayout",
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
]
