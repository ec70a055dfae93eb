"""What a camera sees of the simulated blood, differentiably: issue 17's observation model.

A pinhole camera (``scenes.Camera``: rotation R camera → scene, centre c, focal lengths (fx, fy), principal point
(cx, cy), OpenCV axes) looks at the particles. Each active particle i, at p = Rᵀ(x_i − c) in the camera's frame,
projects to (u, v) = (fx p_x / p_z + cx, fy p_y / p_z + cy) and spreads its volume V over the pixels within the
ellipse of its footprint, radius a [cm] in the scene, (fx a / p_z, fy a / p_z) pixels, with the 2-D poly6 shape
(1 − ρ²)³. The pixels of an image at distance p_z are (p_z / fx)(p_z / fy) cm² large, and the shape integrates to
π/4 of the ellipse's area, so each particle adds

    D(u', v') += 4 V / (π a²) · (1 − ρ²)³,      ρ² = ((u' − u) / (fx a / p_z))² + ((v' − v) / (fy a / p_z))²

to the blood's thickness D along the view [cm]: a camera looking straight down sees the column depth that
``scenes.from_observation`` seeds from, and Σ D · pixel area is the volume it sees. The shape is C² where it ends,
so D is differentiable in every x_i (the pixel range a particle covers is a constant of its backward pass, as the
neighbour set is of the solver's). The tissue hides a particle whose centre it stands in front of:
``find_seen_particles`` casts the ray from the camera to each particle's centre (stopping a particle radius short,
so the tissue a particle rests on does not hide it) and marks the hidden ones, whose whole footprint is then left
out (a discrete choice, constant in the backward pass like the pixel range).

Kernels as verbs: ``splat_view_depth`` (the image), ``accumulate_view_mismatch`` (the image loss), both taped;
``find_seen_particles`` (which particles the tissue does not hide), ``cast_view_rays`` (where each pixel's ray meets
the tissue) and ``find_view_pixels`` (the pixel each particle falls in), discrete.
"""

import warp as wp

from .common import DISCRETE_MODULE, MODULE, STATUS_ACTIVE

VIEW_MIN_DISTANCE = wp.constant(1.0e-3)
"""Particles closer to the camera's plane than this [cm] (or behind it) are not seen."""


@wp.func(module=MODULE)
def camera_point(rotation: wp.mat33, center: wp.vec3, x: wp.vec3) -> wp.vec3:
    """x [cm] in the camera's frame (OpenCV axes: +z forward)."""
    return wp.transpose(rotation) * (x - center)


@wp.func(module=MODULE)
def image_point(rotation: wp.mat33, center: wp.vec3, focal: wp.vec2, principal: wp.vec2, x: wp.vec3) -> wp.vec3:
    """(u, v, distance along the view): x's image point [pixels] and how far it lies in front of the camera [cm];
    u = v = 0 with distance 0 for a point closer than ``VIEW_MIN_DISTANCE`` (not seen)."""
    p = camera_point(rotation, center, x)
    if p[2] <= VIEW_MIN_DISTANCE:
        return wp.vec3(0.0)
    return wp.vec3(focal[0] * p[0] / p[2] + principal[0], focal[1] * p[1] / p[2] + principal[1], p[2])


# The blood's thickness along the view (module docstring): every active particle splats 4V/(πa²)(1 − ρ²)³ into the
# pixels of its footprint's ellipse. Sums by atomic addition (in float: the order varies on the GPU, as in a loss).
@wp.kernel(module=MODULE)
def splat_view_depth(
    # Model:
    particles_per_world: int,
    rotation: wp.mat33,
    center: wp.vec3,
    focal: wp.vec2,
    principal: wp.vec2,
    radius: float,
    particle_volume: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    depth_out: wp.array3d(dtype=float),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    world = i // particles_per_world
    p = image_point(rotation, center, focal, principal, particle_x_in[i])
    if p[2] <= 0.0:
        return
    fu = p[0]
    fv = p[1]
    ru = radius * focal[0] / p[2]
    rv = radius * focal[1] / p[2]
    amplitude = 4.0 * particle_volume / (3.14159265358979 * radius * radius)
    rows = depth_out.shape[1]
    cols = depth_out.shape[2]
    u_lo = wp.max(int(wp.floor(fu - ru)) + 1, 0)
    u_hi = wp.min(int(wp.floor(fu + ru)) + 1, cols)
    v_lo = wp.max(int(wp.floor(fv - rv)) + 1, 0)
    v_hi = wp.min(int(wp.floor(fv + rv)) + 1, rows)
    for v in range(v_lo, v_hi):
        for u in range(u_lo, u_hi):
            du = (float(u) - fu) / ru
            dv = (float(v) - fv) / rv
            q = 1.0 - du * du - dv * dv
            if q > 0.0:
                wp.atomic_add(depth_out, world, v, u, amplitude * q * q * q)


# The image loss of world w: weight · Σ_pixels (D − D_observed)², D the simulated thickness and D_observed what the
# camera measured [cm].
@wp.kernel(module=MODULE)
def accumulate_view_mismatch(
    # Model:
    weight: float,
    # State in:
    depth_in: wp.array3d(dtype=float),
    observed_in: wp.array3d(dtype=float),
    # Out:
    loss_out: wp.array(dtype=float),
):
    w, v, u = wp.tid()
    d = depth_in[w, v, u] - observed_in[w, v, u]
    wp.atomic_add(loss_out, w, weight * d * d)


# The particles the camera sees: active, and no tissue between the camera and the particle's centre (the ray stops
# ``margin`` short of it) [status: STATUS_ACTIVE where seen, 0 where not], the status the splat then reads.
@wp.kernel(module=DISCRETE_MODULE)
def find_seen_particles(
    # Model:
    mesh: wp.uint64,
    center: wp.vec3,
    margin: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    particle_seen_out: wp.array(dtype=int),
):
    i = wp.tid()
    particle_seen_out[i] = 0
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    offset = particle_x_in[i] - center
    distance = wp.length(offset)
    if distance <= margin:
        particle_seen_out[i] = STATUS_ACTIVE
        return
    q = wp.mesh_query_ray(mesh, center, offset / distance, distance - margin)
    if not q.result:
        particle_seen_out[i] = STATUS_ACTIVE


# Where the ray through each pixel's centre first meets the tissue: the hit point [cm] and 1, or 0 where it misses
# within ``max_distance``.
@wp.kernel(module=DISCRETE_MODULE)
def cast_view_rays(
    # Model:
    mesh: wp.uint64,
    rotation: wp.mat33,
    center: wp.vec3,
    focal: wp.vec2,
    principal: wp.vec2,
    max_distance: float,
    # Out:
    hit_out: wp.array2d(dtype=wp.vec3),
    hit_mask_out: wp.array2d(dtype=int),
):
    v, u = wp.tid()
    local = wp.vec3((float(u) - principal[0]) / focal[0], (float(v) - principal[1]) / focal[1], 1.0)
    direction = wp.normalize(rotation * local)
    q = wp.mesh_query_ray(mesh, center, direction, max_distance)
    if q.result:
        hit_out[v, u] = center + direction * q.t
        hit_mask_out[v, u] = 1
    else:
        hit_out[v, u] = center
        hit_mask_out[v, u] = 0


# The pixel (row · columns + column) each active particle's centre projects into, −1 for a particle that is not
# active, behind the camera or outside the image.
@wp.kernel(module=DISCRETE_MODULE)
def find_view_pixels(
    # Model:
    rotation: wp.mat33,
    center: wp.vec3,
    focal: wp.vec2,
    principal: wp.vec2,
    rows: int,
    cols: int,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    pixel_out: wp.array(dtype=int),
):
    i = wp.tid()
    pixel_out[i] = -1
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    p = image_point(rotation, center, focal, principal, particle_x_in[i])
    if p[2] <= 0.0:
        return
    u = int(wp.round(p[0]))
    v = int(wp.round(p[1]))
    if u >= 0 and u < cols and v >= 0 and v < rows:
        pixel_out[i] = v * cols + u
