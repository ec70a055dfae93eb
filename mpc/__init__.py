"""Suction control: Algorithm 2 (``MPCController``), Algorithm 3 (``select_start``), the handcrafted baselines,
the metrics of the paper, and the episode runner."""

from .constraints import ToolConstraints
from .controller import MPCController, MPCParams, PlanInfo, normalize_gradient
from .episode import EpisodeResult, Interrupted, StepRecord, make_policies, run_episode, run_mpc_episodes, warm_up
from .metrics import SuctionMetrics, average_metrics, path_length, remaining_fraction, suction_metrics, tau
from .policies import POLICY_NAMES, FixedPolicy, MPCPolicy, PathPolicy, Policy, baseline_variants, fixed_emission_point
from .start import StartResult, replicate_state, sample_candidates, select_start, select_starts

__all__ = [
    "ToolConstraints",
    "MPCController",
    "MPCParams",
    "PlanInfo",
    "normalize_gradient",
    "EpisodeResult",
    "Interrupted",
    "StepRecord",
    "make_policies",
    "run_episode",
    "run_mpc_episodes",
    "warm_up",
    "SuctionMetrics",
    "average_metrics",
    "path_length",
    "remaining_fraction",
    "suction_metrics",
    "tau",
    "POLICY_NAMES",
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
