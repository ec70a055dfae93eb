"""Warp kernels of the fluid model, one file per pipeline stage; only ``@wp.func`` and ``@wp.kernel`` live here.

The kernels live in three Warp modules, so Warp compiles them in three units: ``MODULE`` (differentiable, with
backward code), ``DISCRETE_MODULE`` (neighbour lists, contact search, counts and the hand-written adjoints: never
differentiated by Warp) and ``BLOCK_MODULE`` (the whole step of a world in one thread block, forward and backward:
block.py; compiled once for each block size it is launched with). A stage's per-particle work is a ``@wp.func``
that its kernel and the one-block step both call. Kernel parameters are grouped ``# Model:`` (constants),
``# State in:`` (read), ``# Out:`` (written), inputs before outputs. The eleven kernels of the staged forward step
(emission, prediction, the wall contacts, the neighbour search, the density and Δx sums, λ, Δx, suction, the
velocity update) come first with ``# Range:`` ``first``, the index of their launch's first particle: 0 for a whole
launch, the start of a thread's share where ``pbf.ThreadedStepper`` splits a CPU step over cores.

Why accumulators: Warp cannot differentiate a variable mutated inside a loop of dynamic length, so every sum over
a particle's neighbours is ``wp.atomic_add``-ed into an output array (zeroed before the launch; each slot is added
into by one thread only, so the sum is deterministic) and the next launch reads it: the Δx pass computes λ from
the density sums, the next density pass applies x + Δx (density.py). On a GPU a row's sum is split over
``PARTIALS`` threads, each with a slot of its own, added in a fixed order.
"""

from .common import CPU_FLAGS, DISCRETE_MODULE, MODULE, STATUS_ACTIVE, STATUS_COUNT, STATUS_LOST, STATUS_REMOVED, STATUS_WAITING
from .sph import poly6, spiky_grad, spiky_grad_pair
from .neighbors import (
    bin_particles, cell_coord, cell_key, check_kept_neighbors, filter_kept_neighbors, find_neighbors,
    keep_neighbor_positions, scatter_particles, sort_neighbor_rows,
)
from .density import (
    PARTIALS,
    corrected_position,
    accumulate_density,
    accumulate_density_backward,
    compute_lambda,
    compute_lambdas,
    accumulate_delta,
    accumulate_delta_backward,
    apply_delta,
)
from .suction import suction_displacement, apply_suction
from .boundary import (
    CONTACT_SLOTS, CROSSING_SLOTS, closest_point_triangle, project_onto_contact, find_contacts, apply_contacts,
    wall_distance, wall_gradient, wall_distance_and_gradient, wall_normal_direction, project_onto_wall,
    wall_contact_friction, sample_wall_sdf, refine_wall_sdf, find_wall_contacts, apply_wall_contacts,
    apply_wall_contacts_backward, wall_distance_and_derivative, measure_wall_distance, push_out_of_tissue,
)
from .integrate import (
    EmitterData,
    emit_particles,
    emitted_count,
    predict_positions,
    update_velocities,
    accumulate_xsph,
    accumulate_vorticity,
    accumulate_vorticity_gradient,
    apply_viscosity_vorticity,
    count_nonfinite_particles,
    count_status,
)
from .loss import accumulate_horizon_loss
from .surface import (
    adhesion_pull, cohesion_spline, accumulate_fluid_density, accumulate_surface_normals, accumulate_surface_tension,
    apply_surface_tension, apply_adhesion,
)
from .observe import cast_height_rays, splat_blood_depth, splat_weight
from .view import (
    accumulate_view_mismatch, camera_point, cast_view_rays, find_seen_particles, find_view_pixels, image_point,
    splat_view_depth,
)
from .block import BLOCK_MODULE, BlockModel, step_world_in_block, step_world_in_block_backward, wait_for_block
from .plan import (
    ToolLimits, begin_plan_iteration, clip_tool_step, finish_plan, measure_tool_floor, project_tool_point,
    project_tool_points, read_tool_floor, step_tool_point, step_tool_points, tool_floor, update_plan, warm_start_plan,
)

__all__ = [
    "MODULE",
    "DISCRETE_MODULE",
    "CPU_FLAGS",
    "STATUS_WAITING",
    "STATUS_ACTIVE",
    "STATUS_REMOVED",
    "STATUS_LOST",
    "STATUS_COUNT",
    "poly6",
    "spiky_grad",
    "spiky_grad_pair",
    "cell_coord",
    "cell_key",
    "bin_particles",
    "scatter_particles",
    "find_neighbors",
    "sort_neighbor_rows",
    "check_kept_neighbors",
    "filter_kept_neighbors",
    "keep_neighbor_positions",
    "PARTIALS",
    "corrected_position",
    "accumulate_density",
    "accumulate_density_backward",
    "accumulate_delta_backward",
    "compute_lambda",
    "compute_lambdas",
    "accumulate_delta",
    "apply_delta",
    "suction_displacement",
    "apply_suction",
    "closest_point_triangle",
    "CONTACT_SLOTS",
    "CROSSING_SLOTS",
    "project_onto_contact",
    "find_contacts",
    "apply_contacts",
    "wall_distance",
    "wall_gradient",
    "wall_distance_and_gradient",
    "wall_distance_and_derivative",
    "apply_wall_contacts_backward",
    "measure_wall_distance",
    "wall_normal_direction",
    "project_onto_wall",
    "wall_contact_friction",
    "sample_wall_sdf",
    "refine_wall_sdf",
    "find_wall_contacts",
    "push_out_of_tissue",
    "apply_wall_contacts",
    "cohesion_spline",
    "adhesion_pull",
    "accumulate_fluid_density",
    "accumulate_surface_normals",
    "accumulate_surface_tension",
    "apply_surface_tension",
    "apply_adhesion",
    "EmitterData",
    "emit_particles",
    "emitted_count",
    "predict_positions",
    "update_velocities",
    "accumulate_xsph",
    "accumulate_vorticity",
    "accumulate_vorticity_gradient",
    "apply_viscosity_vorticity",
    "count_nonfinite_particles",
    "count_status",
    "accumulate_horizon_loss",
    "cast_height_rays",
    "splat_blood_depth",
    "splat_view_depth",
    "accumulate_view_mismatch",
    "camera_point",
    "image_point",
    "cast_view_rays",
    "find_seen_particles",
    "find_view_pixels",
    "splat_weight",
    "project_tool_point",
    "clip_tool_step",
    "update_plan",
    "begin_plan_iteration",
    "project_tool_points",
    "step_tool_point",
    "step_tool_points",
    "tool_floor",
    "measure_tool_floor",
    "read_tool_floor",
    "ToolLimits",
    "warm_start_plan",
    "finish_plan",
    "BLOCK_MODULE",
    "BlockModel",
    "step_world_in_block",
    "step_world_in_block_backward",
    "wait_for_block",
]
