"""Boundary handling, paper Alg. 1 line 9 (computeBoundaryCollision): particles are projected out of the
watertight tissue solid to its surface plus the particle radius, and into the domain box.

Two kernels: ``find_contacts`` queries the ``wp.Mesh`` BVH for the faces a particle must leave (discrete, not
recorded on the tape, like the neighbour search), and ``apply_contacts`` recomputes the projections from those
faces' vertices with differentiable arithmetic, so gradients flow to the particle positions (not to the mesh
vertices) and the backward pass never walks the BVH. The contact faces are a constant of the backward pass.
"""

import warp as wp

from .common import DISCRETE_MODULE, MODULE, STATUS_ACTIVE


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


CONTACT_NONE = wp.constant(0)
"""No contact in this slot."""
CONTACT_CROSSED = wp.constant(1)
"""The particle crossed this face on its way in: onto the face's plane, plus the radius."""
CONTACT_OUTSIDE = wp.constant(2)
"""Outside but closer than the radius to this face: out along the direction from its closest point."""
CONTACT_INSIDE = wp.constant(3)
"""Inside the solid, nearest to this face: out through its closest point."""
CONTACT_SLOTS = wp.constant(3)
"""Projections per particle and boundary pass: the crossed face, then up to two closest faces (concave corners)."""


# One projection onto a contact face found by ``find_contacts``; differentiable in x (the face is a constant).
@wp.func(module=MODULE)
def project_onto_contact(
    mesh_points: wp.array(dtype=wp.vec3),
    mesh_indices: wp.array(dtype=int),
    face: int,
    kind: int,
    x: wp.vec3,
    radius: float,
) -> wp.vec3:
    if kind == CONTACT_NONE:
        return x
    a = mesh_points[mesh_indices[face * 3 + 0]]
    b = mesh_points[mesh_indices[face * 3 + 1]]
    c = mesh_points[mesh_indices[face * 3 + 2]]
    n = wp.normalize(wp.cross(b - a, c - a))
    if kind == CONTACT_CROSSED:
        return x - n * (wp.dot(x - a, n) - radius)
    cp = closest_point_triangle(x, a, b, c)
    d = x - cp
    dist = wp.length(d)
    if dist > 1.0e-6:
        if kind == CONTACT_INSIDE:
            n = -d / dist
        else:
            n = d / dist
    return cp + n * radius


# The domain box [domain_lo + r, domain_hi − r] a particle of radius r must stay in.
@wp.func(module=MODULE)
def clamp_into_domain(y: wp.vec3, domain_lo: wp.vec3, domain_hi: wp.vec3, radius: float) -> wp.vec3:
    lo = domain_lo + wp.vec3(radius)
    hi = domain_hi - wp.vec3(radius)
    return wp.vec3(wp.clamp(y[0], lo[0], hi[0]), wp.clamp(y[1], lo[1], hi[1]), wp.clamp(y[2], lo[2], hi[2]))


# computeBoundaryCollision, the discrete part (not differentiable, like the neighbour search): which faces each
# particle is projected onto. The face a particle crossed on its way from ``particle_x_prev_in`` (where it started
# the step, outside the solid) is found by a ray, so that a fast particle cannot tunnel through a thin wall; then
# the closest face within ``query_distance`` if the particle is inside the solid or closer than its radius, twice
# (for concave corners). The sign test needs a watertight solid (DESIGN §4 rule 4). The projected positions, clamped
# into the domain box, are written too: they are ``apply_contacts``'s output, bit for bit (the same projections in
# the same order), so the forward pass needs no second launch; the tape runs ``apply_contacts``'s adjoint.
@wp.kernel(module=DISCRETE_MODULE)
def find_contacts(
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
    contact_face_out: wp.array2d(dtype=int),
    contact_kind_out: wp.array2d(dtype=int),
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    for k in range(CONTACT_SLOTS):
        contact_face_out[i, k] = -1
        contact_kind_out[i, k] = CONTACT_NONE
    y = particle_x_in[i]
    if particle_status_in[i] != STATUS_ACTIVE:
        particle_x_out[i] = y
        return
    path = y - particle_x_prev_in[i]
    path_len = wp.length(path)
    if path_len > 1.0e-7:
        ray = wp.mesh_query_ray(mesh, particle_x_prev_in[i], path / path_len, path_len)
        if ray.result:
            if wp.dot(ray.normal, path) < 0.0:  # entered the solid through this face on the way
                contact_face_out[i, 0] = ray.face
                contact_kind_out[i, 0] = CONTACT_CROSSED
                y = project_onto_contact(mesh_points, mesh_indices, ray.face, CONTACT_CROSSED, y, particle_radius)
    slot = int(1)
    for _round in range(2):
        if slot == _round + 1:
            q = wp.mesh_query_point_sign_normal(mesh, y, query_distance)
            if q.result:
                a = mesh_points[mesh_indices[q.face * 3 + 0]]
                b = mesh_points[mesh_indices[q.face * 3 + 1]]
                c = mesh_points[mesh_indices[q.face * 3 + 2]]
                dist = wp.length(y - closest_point_triangle(y, a, b, c))
                if q.sign < 0.0 or dist < particle_radius - 1.0e-6:
                    kind = CONTACT_OUTSIDE
                    if q.sign < 0.0:
                        kind = CONTACT_INSIDE
                    contact_face_out[i, slot] = q.face
                    contact_kind_out[i, slot] = kind
                    y = project_onto_contact(mesh_points, mesh_indices, q.face, kind, y, particle_radius)
                    slot += 1
    particle_x_out[i] = clamp_into_domain(y, domain_lo, domain_hi, particle_radius)


# computeBoundaryCollision, the differentiable part: the projections onto the contact faces, then into the domain
# box; into a fresh array. The solver runs only its adjoint (``find_contacts`` writes the same positions).
@wp.kernel(module=MODULE)
def apply_contacts(
    # Model:
    mesh_points: wp.array(dtype=wp.vec3),
    mesh_indices: wp.array(dtype=int),
    particle_radius: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    contact_face_in: wp.array2d(dtype=int),
    contact_kind_in: wp.array2d(dtype=int),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    y = particle_x_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        for k in range(CONTACT_SLOTS):
            y = project_onto_contact(mesh_points, mesh_indices, contact_face_in[i, k], contact_kind_in[i, k], y,
                                     particle_radius)
        y = clamp_into_domain(y, domain_lo, domain_hi, particle_radius)
    particle_x_out[i] = y
