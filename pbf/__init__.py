"""The differentiable position-based fluid model: parameters, Model / State / Control, the solver (paper Alg. 1),
the emitter and the taped horizon rollout."""

from .emitter import Emitter
from .model import Control, Model, State, lattice_density
from .params import SimParams, SuctionParams
from .rollout import Rollout
from .solver import GraphStepper, SolverPBF, StepScratch

__all__ = [
    "Emitter",
    "Control",
    "Model",
    "State",
    "lattice_density",
    "SimParams",
    "SuctionParams",
    "Rollout",
    "GraphStepper",
    "SolverPBF",
    "StepScratch",
]
