"""Suction control: Algorithm 2 (``MPCController``), Algorithm 3 (``select_start``), the handcrafted baselines, the
metrics of the paper, the one closed loop (``ClosedLoop``) and the episode assembled from a scene (``Episode``).

The flow of a run: ``Episode(scene, policy, settings)`` builds the model, the solver, the loop and the policy;
``warm_up()`` fills the cavity; ``run()`` lets each policy variant choose its start and act every step of the loop
(``act → set nozzle → step → count → observe``); the results carry the paper's metrics. ``StateCorrector`` corrects
the controller's simulation from a camera's images, ``AdhesionEstimator`` identifies its adhesion to the tissue from
them, and ``run_twin`` runs the twin experiment (issue 17): a truth of
unknown physics seen only through the camera.
"""

from .constraints import ToolConstraints
from .correction import BleedRateEstimator, Correction, StateCorrector, place_particles
from .controller import MPCController, MPCParams, PlanInfo
from .episode import Episode, EpisodeResult, EpisodeSettings, PolicyError, average_variants, make_policies
from .loop import ClosedLoop, Interrupted, LoopRun, StepRecord
from .metrics import SuctionMetrics, average_metrics, path_length, remaining_fraction, suction_metrics, tau
from .global_policy import GlobalParams, MPCGlobalPolicy
from .identification import AdhesionEstimator
from .policies import PAPER_POLICIES, POLICY_NAMES, FixedPolicy, MPCPolicy, PathPolicy, Policy, baseline_variants, fixed_emission_point
from .start import StartResult, replicate_state, sample_candidates, select_start, select_starts
from .twin import OBSERVED_MODES, TWIN_MODES, FrameSkipped, TwinResult, TwinSettings, run_observed, run_twin

__all__ = [
    "ToolConstraints",
    "AdhesionEstimator",
    "BleedRateEstimator",
    "Correction",
    "StateCorrector",
    "place_particles",
    "TWIN_MODES",
    "FrameSkipped",
    "TwinResult",
    "TwinSettings",
    "run_observed",
    "run_twin",
    "MPCController",
    "MPCParams",
    "PlanInfo",
    "ClosedLoop",
    "Episode",
    "EpisodeResult",
    "EpisodeSettings",
    "Interrupted",
    "PolicyError",
    "LoopRun",
    "OBSERVED_MODES",
    "StepRecord",
    "average_variants",
    "make_policies",
    "SuctionMetrics",
    "average_metrics",
    "path_length",
    "remaining_fraction",
    "suction_metrics",
    "tau",
    "POLICY_NAMES",
    "PAPER_POLICIES",
    "GlobalParams",
    "MPCGlobalPolicy",
    "FixedPolicy",
    "MPCPolicy",
    "PathPolicy",
    "Policy",
    "baseline_variants",
    "fixed_emission_point",
    "StartResult",
    "replicate_state",
    "sample_candidates",
    "select_start",
    "select_starts",
]
