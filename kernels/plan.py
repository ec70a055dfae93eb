"""Algorithm 2 of the paper (§IV-A) on the device: the one implementation of the MPC's update and of the tool's
constraints, on every device, in float32. A control step of ``mpc.MPCController`` is

    warm_start_plan      U ← Π(previous best shifted by one step), reachable from the nozzle now
    iterations × [begin_plan_iteration, the horizon forward and backward (pbf.Rollout), update_plan]
    finish_plan          the best U kept (a world that never saw a finite loss keeps its warm start), and the
                         first action, clipped to the step limit and made feasible

where an iteration is one captured graph with nothing copied to the host in between (the host reads one int, the
worlds still running, to stop early). ``project_tool_points`` serves everything else that needs a feasible point
(the baselines' landmarks, Algorithm 3's candidates) and ``step_tool_points`` every step of a closed loop; the
floor under the tool, the tissue's top seen from above, is measured once by ``measure_tool_floor``. U has the rollout's layout everywhere: [horizon, num_worlds].
The tests check these kernels against an independent float64 reference of Algorithm 2 (tests/_reference.py).
Never differentiated.
"""

import warp as wp

from .common import DISCRETE_MODULE


@wp.struct
class ToolLimits:
    """Where the nozzle may go (mpc.ToolConstraints on the device): the box, the inflated obstacles, the step limit."""

    lower: wp.vec3
    """Lower corner of the box the tip stays in [cm]."""
    upper: wp.vec3
    """Upper corner of that box [cm]."""
    obstacle_lo: wp.array(dtype=wp.vec3)
    """Lower corners of the inflated obstacles [cm], shape [obstacles]."""
    obstacle_hi: wp.array(dtype=wp.vec3)
    """Upper corners of the inflated obstacles [cm], shape [obstacles]."""
    max_step: float
    """Largest move per step in each coordinate [cm]."""
    floor: wp.array2d(dtype=float)
    """The tissue's top seen from above, the lowest tip height at each node of an x–z grid [cm], shape [nx, nz]
    (``measure_tool_floor``; one node at ``lower[1]`` for a box without tissue under it)."""
    floor_origin: wp.vec2
    """x and z of node [0, 0] [cm]."""
    floor_cell: float
    """Node spacing [cm]."""


# The lowest tip height at (x, z): the floor grid interpolated bilinearly, held at its edge beyond it.
@wp.func(module=DISCRETE_MODULE)
def tool_floor(limits: ToolLimits, x: float, z: float) -> float:
    floor = limits.floor
    nx = floor.shape[0]
    nz = floor.shape[1]
    u = wp.clamp((x - limits.floor_origin[0]) / limits.floor_cell, 0.0, float(nx - 1))
    v = wp.clamp((z - limits.floor_origin[1]) / limits.floor_cell, 0.0, float(nz - 1))
    i = wp.min(int(u), wp.max(nx - 2, 0))
    k = wp.min(int(v), wp.max(nz - 2, 0))
    i1 = wp.min(i + 1, nx - 1)
    k1 = wp.min(k + 1, nz - 1)
    a = u - float(i)
    b = v - float(k)
    return ((1.0 - a) * ((1.0 - b) * floor[i, k] + b * floor[i, k1])
            + a * ((1.0 - b) * floor[i1, k] + b * floor[i1, k1]))


# The feasible point nearest to p: into the box [lower, upper], then out of each (inflated) obstacle through its
# nearest x–z side that lies in the box, any side if none does, then up onto the tissue where the floor under it
# is higher than the box's (ToolConstraints.project_points). The tool is a vertical column entering from above: it
# leaves tissue upward, never sideways.
@wp.func(module=DISCRETE_MODULE)
def project_tool_point(p: wp.vec3, limits: ToolLimits) -> wp.vec3:
    lower = limits.lower
    upper = limits.upper
    obstacle_lo = limits.obstacle_lo
    obstacle_hi = limits.obstacle_hi
    q = wp.vec3(wp.clamp(p[0], lower[0], upper[0]), wp.clamp(p[1], lower[1], upper[1]),
                wp.clamp(p[2], lower[2], upper[2]))
    for o in range(obstacle_lo.shape[0]):
        lo = obstacle_lo[o]
        hi = obstacle_hi[o]
        if q[0] > lo[0] and q[1] > lo[1] and q[2] > lo[2] and q[0] < hi[0] and q[1] < hi[1] and q[2] < hi[2]:
            # Exits in the order x low, x high, z low, z high; the first smallest wins (as the host's argmin).
            dist = wp.vec4(q[0] - lo[0], hi[0] - q[0], q[2] - lo[2], hi[2] - q[2])
            value = wp.vec4(lo[0], hi[0], lo[2], hi[2])
            in_box = wp.vec4(0.0)
            any_in_box = int(0)
            for k in range(4):
                axis = 0
                if k >= 2:
                    axis = 2
                if lower[axis] <= value[k] and value[k] <= upper[axis]:
                    in_box[k] = 1.0
                    any_in_box = 1
            best = int(-1)
            best_dist = float(0.0)
            for k in range(4):
                if any_in_box == 0 or in_box[k] > 0.0:
                    if best < 0 or dist[k] < best_dist:
                        best = k
                        best_dist = dist[k]
            if best < 2:
                q[0] = value[best]
            else:
                q[2] = value[best]
    q[1] = wp.min(wp.max(q[1], tool_floor(limits, q[0], q[2])), upper[1])
    return q


# ``target`` moved toward ``previous`` so that no coordinate changes by more than ``max_step``.
@wp.func(module=DISCRETE_MODULE)
def clip_tool_step(previous: wp.vec3, target: wp.vec3, max_step: float) -> wp.vec3:
    d = target - previous
    return previous + wp.vec3(wp.clamp(d[0], -max_step, max_step), wp.clamp(d[1], -max_step, max_step),
                              wp.clamp(d[2], -max_step, max_step))


# One step of the tool from a feasible ``previous`` toward ``target``: Π(clip(target)), and where the tissue under
# it rises more than a step above ``previous`` (a ridge's side), only as far in x–z as the tip can climb in one
# step: to the first point of the move whose floor is one step up (the first of 8 samples along it that is too
# high, then 10 halvings), at most one step up. Without a floor rising that steeply it is exactly Π(clip(target)).
@wp.func(module=DISCRETE_MODULE)
def step_tool_point(previous: wp.vec3, target: wp.vec3, limits: ToolLimits) -> wp.vec3:
    m = limits.max_step
    c = clip_tool_step(previous, target, m)
    q = project_tool_point(c, limits)
    climb = previous[1] + m
    if q[1] <= climb:
        return q
    dx = q[0] - previous[0]
    dz = q[2] - previous[2]
    lo = float(0.0)
    hi = float(1.0)
    for j in range(1, 9):
        s = float(j) / 8.0
        if hi == 1.0 and tool_floor(limits, previous[0] + s * dx, previous[2] + s * dz) > climb:
            hi = s
            lo = s - 1.0 / 8.0
    for _ in range(10):
        s = 0.5 * (lo + hi)
        if tool_floor(limits, previous[0] + s * dx, previous[2] + s * dz) <= climb:
            lo = s
        else:
            hi = s
    x = previous[0] + lo * dx
    z = previous[2] + lo * dz
    return wp.vec3(x, wp.min(climb, wp.max(tool_floor(limits, x, z), wp.max(c[1], limits.lower[1]))), z)


# Algorithm 2, one iteration's bookkeeping and update for world w (one thread a world), after the horizon's loss
# and dL/dU: record the loss, keep the best trajectory, stop the world once its loss is at most ``stop_loss``, and
# unless this is the last iteration step U ← Π(U − α · normalise(dL/dU)) from the nozzle's position now. Counts the
# worlds still running into ``running_out`` (zeroed by ``begin_plan_iteration``). The trajectory, the best loss,
# the stop flags and the skip counts are updated in place: each ``*_in`` is launched with its ``*_out`` array (one
# thread reads and writes only its own world's entries).
@wp.kernel(module=DISCRETE_MODULE)
def update_plan(
    # Model:
    horizon: int,
    iterations: int,
    stop_loss: float,
    learning_rate: float,
    lr_decay: float,
    lr_decay_every: int,
    limits: ToolLimits,
    # State in:
    iteration_in: wp.array(dtype=int),
    nozzle_now_in: wp.array(dtype=wp.vec3),
    loss_in: wp.array(dtype=float),
    nozzle_grad_in: wp.array2d(dtype=wp.vec3),
    nozzle_x_in: wp.array2d(dtype=wp.vec3),
    best_loss_in: wp.array(dtype=float),
    done_in: wp.array(dtype=int),
    skipped_in: wp.array(dtype=int),
    # Out:
    nozzle_x_out: wp.array2d(dtype=wp.vec3),
    best_loss_out: wp.array(dtype=float),
    best_nozzle_x_out: wp.array2d(dtype=wp.vec3),
    done_out: wp.array(dtype=int),
    loss_history_out: wp.array2d(dtype=float),
    first_grad_norm_out: wp.array(dtype=float),
    skipped_out: wp.array(dtype=int),
    running_out: wp.array(dtype=int),
):
    w = wp.tid()
    it = iteration_in[0]  # 1-based
    loss = loss_in[w]
    finite = wp.isfinite(loss)
    g2 = float(0.0)
    for t in range(horizon):
        g = nozzle_grad_in[t, w]
        if not (wp.isfinite(g[0]) and wp.isfinite(g[1]) and wp.isfinite(g[2])):
            finite = False
        g2 += wp.dot(g, g)
    loss_history_out[it - 1, w] = loss
    done = done_in[w] != 0
    if not finite and not done:
        skipped_out[w] = skipped_in[w] + 1
    if it == 1:
        if finite:
            first_grad_norm_out[w] = wp.sqrt(g2)
        else:
            first_grad_norm_out[w] = wp.nan
    if finite and not done and loss < best_loss_in[w]:
        best_loss_out[w] = loss
        for t in range(horizon):
            best_nozzle_x_out[t, w] = nozzle_x_in[t, w]
    if finite and loss <= stop_loss:
        done = True
        done_out[w] = 1
    if not done:
        wp.atomic_add(running_out, 0, 1)
    if it >= iterations or done or not finite:
        return
    lr = learning_rate * wp.pow(lr_decay, float((it - 1) // lr_decay_every))
    prev = nozzle_now_in[w]
    for t in range(horizon):
        g = nozzle_grad_in[t, w]
        scale = wp.max(wp.abs(g[0]), wp.max(wp.abs(g[1]), wp.abs(g[2])))
        if scale >= 1.0:
            g = g / scale
        target = project_tool_point(nozzle_x_in[t, w] - lr * g, limits)
        prev = step_tool_point(prev, target, limits)
        nozzle_x_out[t, w] = prev


# Before each iteration: count it, and zero the count of worlds still running.
@wp.kernel(module=DISCRETE_MODULE)
def begin_plan_iteration(
    # Out:
    iteration_out: wp.array(dtype=int),
    running_out: wp.array(dtype=int),
):
    iteration_out[0] = iteration_out[0] + 1
    running_out[0] = 0


# Every point made feasible (project_tool_point): the baselines' landmarks, Algorithm 3's candidates.
@wp.kernel(module=DISCRETE_MODULE)
def project_tool_points(
    # Model:
    limits: ToolLimits,
    # In:
    point_in: wp.array(dtype=wp.vec3),
    # Out:
    point_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    point_out[i] = project_tool_point(point_in[i], limits)


# Each tool step of a closed loop (step_tool_point): the baselines', the travel's and the environments' moves.
@wp.kernel(module=DISCRETE_MODULE)
def step_tool_points(
    # Model:
    limits: ToolLimits,
    # In:
    previous_in: wp.array(dtype=wp.vec3),
    target_in: wp.array(dtype=wp.vec3),
    # Out:
    point_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    point_out[i] = step_tool_point(previous_in[i], target_in[i], limits)


# The lowest tip height under each point (tool_floor), for the host (ToolConstraints.floor_at).
@wp.kernel(module=DISCRETE_MODULE)
def read_tool_floor(
    # Model:
    limits: ToolLimits,
    # In:
    point_in: wp.array(dtype=wp.vec3),
    # Out:
    height_out: wp.array(dtype=float),
):
    i = wp.tid()
    height_out[i] = tool_floor(limits, point_in[i][0], point_in[i][2])


# The tool's floor at node (i, k) of an x–z grid: the box's top where that point is inside the tissue (winding
# number), else a ray straight down (−y) from there: the height where it first meets the tissue, the box's bottom
# where it meets nothing above it. A height within ``snap`` of the bottom is the bottom: the box's floor is the
# tissue's lowest top, and the ray's float32 distance from the top would otherwise lift a tip on it by ~1e-6 cm.
@wp.kernel(module=DISCRETE_MODULE)
def measure_tool_floor(
    # Model:
    mesh: wp.uint64,
    origin: wp.vec2,
    cell: float,
    bottom: float,
    top: float,
    snap: float,
    # Out:
    floor_out: wp.array2d(dtype=float),
):
    i, k = wp.tid()
    start = wp.vec3(origin[0] + float(i) * cell, top, origin[1] + float(k) * cell)
    height = bottom
    inside = wp.mesh_query_point_sign_winding_number(mesh, start, 1.0e6)
    if inside.result and inside.sign < 0.0:
        height = top
    else:
        hit = wp.mesh_query_ray(mesh, start, wp.vec3(0.0, -1.0, 0.0), top - bottom)
        if hit.result:
            height = top - hit.t
    if height < bottom + snap:
        height = bottom
    floor_out[i, k] = height


# The warm start of a control step for world w: the previous best trajectory shifted by one step (its last point
# repeated), each point made feasible and reachable from the one before, starting from the nozzle now:
# u_t = Π(clip(u_{t-1}, Π(best_{min(t+1, h-1)}))) with u_{-1} the nozzle.
@wp.kernel(module=DISCRETE_MODULE)
def warm_start_plan(
    # Model:
    horizon: int,
    limits: ToolLimits,
    # State in:
    best_nozzle_x_in: wp.array2d(dtype=wp.vec3),
    nozzle_now_in: wp.array(dtype=wp.vec3),
    # Out:
    nozzle_x_out: wp.array2d(dtype=wp.vec3),
):
    w = wp.tid()
    prev = nozzle_now_in[w]
    for t in range(horizon):
        target = project_tool_point(best_nozzle_x_in[wp.min(t + 1, horizon - 1), w], limits)
        prev = step_tool_point(prev, target, limits)
        nozzle_x_out[t, w] = prev


# The end of a control step for world w: a world whose every iteration was non-finite keeps its warm start (the
# trajectory it last evaluated) as its best; the action to apply is the best trajectory's first point, clipped to
# the step limit from the nozzle now and made feasible. ``best_nozzle_x`` is updated in place (launched as in and
# out; one thread reads and writes only its own world).
@wp.kernel(module=DISCRETE_MODULE)
def finish_plan(
    # Model:
    horizon: int,
    limits: ToolLimits,
    # State in:
    best_loss_in: wp.array(dtype=float),
    nozzle_x_in: wp.array2d(dtype=wp.vec3),
    nozzle_now_in: wp.array(dtype=wp.vec3),
    best_nozzle_x_in: wp.array2d(dtype=wp.vec3),
    # Out:
    best_nozzle_x_out: wp.array2d(dtype=wp.vec3),
    target_out: wp.array(dtype=wp.vec3),
):
    w = wp.tid()
    if not wp.isfinite(best_loss_in[w]):
        for t in range(horizon):
            best_nozzle_x_out[t, w] = nozzle_x_in[t, w]
    first = best_nozzle_x_in[0, w]
    target_out[w] = step_tool_point(nozzle_now_in[w], first, limits)
