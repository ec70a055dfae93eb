"""A view from above: the blood's depth and the tissue's height on a pixel grid over the cavity's x–z plane.

What a policy that sees the cavity from above is given (``pbf.BloodMap``, the Gymnasium environments' image
observation). Pixel (v, u) of world w covers x ∈ [x0 + u·p, x0 + (u + 1)·p], z ∈ [z0 + v·p, z0 + (v + 1)·p]
(image right = +x, image down = +z, as ``scenes.Camera.looking_down``). Observation only: never on a tape, so the
kernels live in the discrete module.
"""

import warp as wp

from .common import DISCRETE_MODULE, STATUS_ACTIVE


@wp.func(module=DISCRETE_MODULE)
def splat_weight(du: float, dv: float, radius: float) -> float:
    """(R² − r²)³ for r = |(du, dv)| < R, else 0 (the 2-D poly6 shape, unnormalised)."""
    q = radius * radius - du * du - dv * dv
    if q <= 0.0:
        return 0.0
    return q * q * q


# Blood depth from above: each active particle spreads its volume V over the pixels whose centres lie within R of
# it in x–z, weighted by (R² − r²)³ and normalised by the weights' sum over the whole (unbounded) grid, so that
# Σ depth · p² = n · V exactly for particles inside the map. Depths are added as fixed-point integers (``scale``
# units per cm) so that the sum does not depend on the order the threads add in (bit-identical on every run).
@wp.kernel(module=DISCRETE_MODULE)
def splat_blood_depth(
    # Model:
    particles_per_world: int,
    map_origin: wp.vec2,
    pixel_size: float,
    radius: float,
    particle_volume: float,
    scale: float,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    depth_out: wp.array3d(dtype=wp.int32),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    world = i // particles_per_world
    x = particle_x_in[i]
    fu = (x[0] - map_origin[0]) / pixel_size - 0.5  # the particle in pixel units (pixel centres at integers)
    fv = (x[2] - map_origin[1]) / pixel_size - 0.5
    r = radius / pixel_size
    # The pixels whose centres lie strictly within r of the particle, along each axis.
    u_lo = int(wp.floor(fu - r)) + 1
    u_hi = int(wp.floor(fu + r)) + 1
    v_lo = int(wp.floor(fv - r)) + 1
    v_hi = int(wp.floor(fv + r)) + 1
    total = float(0.0)
    for v in range(v_lo, v_hi):
        for u in range(u_lo, u_hi):
            total += splat_weight(float(u) - fu, float(v) - fv, r)
    if total <= 0.0:
        return
    depth_per_weight = particle_volume / (pixel_size * pixel_size * total) * scale
    rows = depth_out.shape[1]
    cols = depth_out.shape[2]
    for v in range(wp.max(v_lo, 0), wp.min(v_hi, rows)):
        for u in range(wp.max(u_lo, 0), wp.min(u_hi, cols)):
            weight = splat_weight(float(u) - fu, float(v) - fv, r)
            if weight > 0.0:
                wp.atomic_add(depth_out, world, v, u, int(wp.round(weight * depth_per_weight)))


# Tissue height from above: a ray straight down (−y) from ``top`` through each pixel's centre; the height where it
# first meets the solid, or ``floor`` where it misses.
@wp.kernel(module=DISCRETE_MODULE)
def cast_height_rays(
    # Model:
    mesh: wp.uint64,
    map_origin: wp.vec2,
    pixel_size: float,
    top: float,
    floor: float,
    # Out:
    height_out: wp.array2d(dtype=float),
):
    v, u = wp.tid()
    start = wp.vec3(map_origin[0] + (float(u) + 0.5) * pixel_size, top, map_origin[1] + (float(v) + 0.5) * pixel_size)
    hit = wp.mesh_query_ray(mesh, start, wp.vec3(0.0, -1.0, 0.0), top - floor)
    height = floor
    if hit.result:
        height = top - hit.t
    height_out[v, u] = height
