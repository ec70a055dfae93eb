"""Boundary handling, paper Alg. 1 line 9 (computeBoundaryCollision): particles are projected out of the
watertight tissue solid to its surface plus the particle radius, and into the domain box.

The closest point is found by a BVH query of the ``wp.Mesh`` (its sign test needs a watertight solid, DESIGN §4
rule 4); the projected position is then recomputed from the triangle's vertices with differentiable arithmetic,
so gradients flow to the particle position (not to the mesh vertices). The feature (face, edge or vertex) chosen
by the query is a constant of the backward pass, like the neighbour set.
"""

import warp as wp

from .common import MODULE, STATUS_ACTIVE


# Closest point to p on triangle (a, b, c), by Voronoi regions (Ericson, Real-Time Collision Detection, §5.1.5).
@wp.func(module=MODULE)
def closest_point_triangle(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return a
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return a + ab * (d1 / (d1 - d3))
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return a + ac * (d2 / (d2 - d6))
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)))
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)


# One particle out of the solid and into the box. A particle inside the solid, or closer than the radius to its
# surface, moves along the outward normal to the surface plus the radius; then it is clamped into
# [domain_lo + r, domain_hi − r]. The face is the one the particle crossed on its way from ``x_prev`` (a position
# known to be outside, e.g. the start of the step), found by a ray query, so that a fast particle cannot tunnel
# through a thin wall; else the closest face (two rounds, for concave corners). Points farther than
# ``query_distance`` from the surface count as outside.
@wp.func(module=MODULE)
def project_particle(
    mesh: wp.uint64,
    mesh_points: wp.array(dtype=wp.vec3),
    mesh_indices: wp.array(dtype=int),
    x_prev: wp.vec3,
    x: wp.vec3,
    radius: float,
    query_distance: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
) -> wp.vec3:
    y = x
    path = y - x_prev
    path_len = wp.length(path)
    crossed = int(0)
    if path_len > 1.0e-7:
        ray = wp.mesh_query_ray(mesh, x_prev, path / path_len, path_len)
        if ray.result:
            if wp.dot(ray.normal, path) < 0.0:  # entered the solid through this face on the way
                a = mesh_points[mesh_indices[ray.face * 3 + 0]]
                b = mesh_points[mesh_indices[ray.face * 3 + 1]]
                c = mesh_points[mesh_indices[ray.face * 3 + 2]]
                n = wp.normalize(wp.cross(b - a, c - a))
                y = y - n * (wp.dot(y - a, n) - radius)
                crossed = 1
    # Two rounds, so that a particle in a concave corner leaves both faces.
    for _round in range(2):
        q = wp.mesh_query_point_sign_normal(mesh, y, query_distance)
        if q.result:
            a = mesh_points[mesh_indices[q.face * 3 + 0]]
            b = mesh_points[mesh_indices[q.face * 3 + 1]]
            c = mesh_points[mesh_indices[q.face * 3 + 2]]
            cp = closest_point_triangle(y, a, b, c)
            d = y - cp
            dist = wp.length(d)
            if q.sign < 0.0 or dist < radius - 1.0e-6:
                n = wp.normalize(wp.cross(b - a, c - a))
                if dist > 1.0e-6:
                    n = d * (q.sign / dist)
                y = cp + n * radius
    lo = domain_lo + wp.vec3(radius)
    hi = domain_hi - wp.vec3(radius)
    return wp.vec3(
        wp.clamp(y[0], lo[0], hi[0]),
        wp.clamp(y[1], lo[1], hi[1]),
        wp.clamp(y[2], lo[2], hi[2]),
    )


# computeBoundaryCollision for every active particle, into a fresh array; ``particle_x_prev_in`` is where each
# particle started the step (outside the solid).
@wp.kernel(module=MODULE)
def apply_boundaries(
    # Model:
    mesh: wp.uint64,
    mesh_points: wp.array(dtype=wp.vec3),
    mesh_indices: wp.array(dtype=int),
    particle_radius: float,
    query_distance: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    # State in:
    particle_x_prev_in: wp.array(dtype=wp.vec3),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    x = particle_x_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        x = project_particle(
            mesh, mesh_points, mesh_indices, particle_x_prev_in[i], x, particle_radius, query_distance,
            domain_lo, domain_hi,
        )
    particle_x_out[i] = x
