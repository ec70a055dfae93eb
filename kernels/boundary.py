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
CONTACT_SLOTS = wp.constant(6)
"""Projections per particle and boundary pass: the crossed face, a second crossed face (a slide along the first that
ends past the middle of a thinner wall beside it; the slot stays empty otherwise), then up to four pushes out of the
closest face (``SimParams.wall_pushes``, 2 by default: a concave edge; 3–4: a corner where three faces meet)."""
CROSSING_SLOTS = wp.constant(2)
"""Crossings per particle and boundary pass, in the first slots: the grid walls keep each one's surface point."""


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


# The domain box [domain_lo + r, domain_hi − r] a particle of radius r must stay in. A position that is not finite
# (a step that blew up) is left as it is: clamped, a NaN or inf would become a corner of the box, and the particle
# would live on there (inside the tissue, as often as not) instead of being counted lost by ``updated_particle``.
@wp.func(module=MODULE)
def clamp_into_domain(y: wp.vec3, domain_lo: wp.vec3, domain_hi: wp.vec3, radius: float) -> wp.vec3:
    lo = domain_lo + wp.vec3(radius)
    hi = domain_hi - wp.vec3(radius)
    c = wp.vec3(wp.clamp(y[0], lo[0], hi[0]), wp.clamp(y[1], lo[1], hi[1]), wp.clamp(y[2], lo[2], hi[2]))
    if not (wp.isfinite(y[0]) and wp.isfinite(y[1]) and wp.isfinite(y[2])):
        c = y
    return c


# computeBoundaryCollision, the discrete part (not differentiable, like the neighbour search): which faces each
# particle is projected onto. The face a particle crossed on its way from ``particle_x_prev_in`` (where it started
# the step, outside the solid) is found by a ray, so that a fast particle cannot tunnel through a thin wall; if the
# slide that the projection onto its plane keeps ends past the middle of a thinner wall beside it, or beyond it, a
# second ray from the crossing finds that wall's near face, a second crossing (the push out of the nearest face, the
# far one, would take the particle through the wall); then the closest face within ``query_distance`` if the
# particle is inside the solid or closer than its radius, up to
# ``wall_pushes`` times (``SimParams.wall_pushes``: 2 for a concave edge, more for a corner of three faces). The sign
# test needs a watertight solid (DESIGN §4 rule 4). The projected positions, clamped
# into the domain box, are written too: they are ``apply_contacts``'s output, bit for bit (the same projections in
# the same order), so the forward pass needs no second launch; the tape runs ``apply_contacts``'s adjoint.
@wp.kernel(module=DISCRETE_MODULE)
def find_contacts(
    # Range:
    first: int,
    # Model:
    mesh: wp.uint64,
    mesh_points: wp.array(dtype=wp.vec3),
    mesh_indices: wp.array(dtype=int),
    particle_radius: float,
    query_distance: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    wall_pushes: int,
    # State in:
    particle_x_prev_in: wp.array(dtype=wp.vec3),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    contact_face_out: wp.array2d(dtype=int),
    contact_kind_out: wp.array2d(dtype=int),
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = first + wp.tid()
    for k in range(CONTACT_SLOTS):
        contact_face_out[i, k] = -1
        contact_kind_out[i, k] = CONTACT_NONE
    y = particle_x_in[i]
    if particle_status_in[i] != STATUS_ACTIVE:
        particle_x_out[i] = y
        return
    path = y - particle_x_prev_in[i]
    path_len = wp.length(path)
    first_push = int(1)
    face = int(-1)
    e = wp.vec3(0.0)  # the crossing, a radius off the face
    if path_len > 1.0e-7:
        u = path / path_len
        ray = wp.mesh_query_ray(mesh, particle_x_prev_in[i], u, path_len)
        if ray.result:
            if wp.dot(ray.normal, path) < 0.0:  # entered the solid through this face on the way
                face = ray.face
                e = particle_x_prev_in[i] + u * ray.t + wp.normalize(ray.normal) * particle_radius
        if face < 0:
            # no face crossed: the step started inside the solid or on its surface (a bleed on a wall whose jet
            # goes into it), entering through the face nearest its start. Where it ended past the middle of that
            # wall (the way from that face to where the push would take it goes through the wall, deeper than 0.1
            # cm), or beyond the wall (the way from a radius off that
            # face crosses another, and the step ends behind its plane), the pushes would take it out of the far
            # side: it crosses at the face nearest its start, or at that crossing, instead.
            qa = wp.mesh_query_point_sign_normal(mesh, particle_x_prev_in[i], query_distance)
            if qa.result:
                n_a = wp.mesh_eval_face_normal(mesh, qa.face)
                e_a = wp.mesh_eval_position(mesh, qa.face, qa.u, qa.v) + n_a * particle_radius
                q = wp.mesh_query_point_sign_normal(mesh, y, query_distance)
                if q.result and q.sign < 0.0:
                    # the way from the face nearest its start to where the push would take it goes through the wall
                    s_a = wp.mesh_eval_position(mesh, qa.face, qa.u, qa.v)
                    exit_y = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
                    deepest = float(1.0e9)
                    for k in range(8):
                        p = s_a + (exit_y - s_a) * ((float(k) + 1.0) / 9.0)
                        qp = wp.mesh_query_point_sign_normal(mesh, p, query_distance)
                        if qp.result and qp.sign < 0.0:
                            deepest = wp.min(deepest, -wp.length(p - wp.mesh_eval_position(mesh, qp.face, qp.u,
                                                                                                qp.v)))
                    if deepest < -0.1:
                        face = qa.face
                        e = e_a
                else:
                    way = y - e_a
                    way_len = wp.length(way)
                    if qa.sign < 0.0 and way_len > 1.0e-7:
                        ray_a = wp.mesh_query_ray(mesh, e_a, way / way_len, way_len)
                        if ray_a.result:
                            behind = (way_len - ray_a.t) * wp.dot(wp.normalize(ray_a.normal), way / way_len)
                            if wp.dot(ray_a.normal, way) < 0.0 and behind < -1.0e-3:
                                face = ray_a.face
                                e = e_a + (way / way_len) * ray_a.t + wp.normalize(ray_a.normal) * particle_radius
    if face >= 0:
        contact_face_out[i, 0] = face
        contact_kind_out[i, 0] = CONTACT_CROSSED
        y = project_onto_contact(mesh_points, mesh_indices, face, CONTACT_CROSSED, y, particle_radius)
        # the slide along the face's plane can end past the middle of a thinner wall beside it, or beyond it: then
        # it crossed that wall's near face too, on its way from the crossing (e); a slide that ends just inside a
        # wall (its closest point toward e) is left to the pushes
        q = wp.mesh_query_point_sign_normal(mesh, y, query_distance)
        pushes_take_it = False
        if q.result and q.sign < 0.0:
            pushes_take_it = wp.dot(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - y, e - y) >= 0.0
        if not pushes_take_it:
            slide = y - e
            slide_len = wp.length(slide)
            if slide_len > 1.0e-7:
                ray2 = wp.mesh_query_ray(mesh, e, slide / slide_len, slide_len)
                if ray2.result:
                    # entered through that face, and y lies behind its plane by more than 1e-3 cm (a slide that
                    # ends on the face is left to the pushes)
                    behind = (slide_len - ray2.t) * wp.dot(wp.normalize(ray2.normal), slide / slide_len)
                    if wp.dot(ray2.normal, slide) < 0.0 and behind < -1.0e-3:
                        contact_face_out[i, 1] = ray2.face
                        contact_kind_out[i, 1] = CONTACT_CROSSED
                        y = project_onto_contact(mesh_points, mesh_indices, ray2.face, CONTACT_CROSSED, y,
                                                 particle_radius)
                        first_push = 2
    slot = first_push
    for _round in range(wall_pushes):
        if slot == _round + first_push:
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


# ---------------------------------------------------------------------------------------------------------------------
# Walls as a signed-distance grid (issue 16; the authors' code, too, pushed particles out along a voxel SDF's
# gradient, DESIGN §3). The tissue solid's signed distance φ (negative inside) is sampled once, at model build, on a
# regular grid of cell ``wall_cell`` that covers the solid plus a margin (``sample_wall_sdf``, from the exact mesh
# query); contacts then read φ by trilinear interpolation, eight reads a particle, with no BVH walk. The discrete part
# (``find_wall_contacts``) decides which projections a particle gets and with which normals; the differentiable part
# (``apply_wall_contacts``) recomputes them with φ read again at the moving point, so the gradient of a push is
# I − n ∇φᵀ (the tangent plane of the wall), the normal and a crossing's surface point being constants of the
# backward pass, like the contact faces of the mesh path above.
# ---------------------------------------------------------------------------------------------------------------------

WALL_TRACE_STEPS = wp.constant(24)
"""Sphere-tracing steps along a particle's path through the grid before giving up on finding a crossing."""
WALL_HIT_DISTANCE = wp.constant(1.0e-3)
"""φ below which the trace has reached the surface [cm]."""
WALL_CHECK_SAMPLES = wp.constant(8)
"""Points along the way from where a step entered a wall to where a push would take it (``deepest_between``)."""
WALL_THROUGH_DEPTH = wp.constant(0.1)
"""How deep that way may go into the solid before the push counts as going out of the wall's far side [cm]."""


# Where x lies in the grid, in cells from its origin, clamped into the grid (beyond it, the nearest grid point).
@wp.func(module=MODULE)
def grid_coordinates(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x: wp.vec3) -> wp.vec3:
    q = (x - origin) / cell
    return wp.vec3(
        wp.clamp(q[0], 0.0, float(sdf.shape[0] - 1)),
        wp.clamp(q[1], 0.0, float(sdf.shape[1] - 1)),
        wp.clamp(q[2], 0.0, float(sdf.shape[2] - 1)),
    )


# The grid cell (its lowest corner) that holds the clamped grid coordinates qc.
@wp.func(module=MODULE)
def grid_cell(sdf: wp.array3d(dtype=float), qc: wp.vec3) -> wp.vec3i:
    return wp.vec3i(
        wp.min(int(wp.floor(qc[0])), sdf.shape[0] - 2),
        wp.min(int(wp.floor(qc[1])), sdf.shape[1] - 2),
        wp.min(int(wp.floor(qc[2])), sdf.shape[2] - 2),
    )


# φ at x [cm], by trilinear interpolation of the grid (origin = the grid point (0, 0, 0)). Beyond the grid, which
# encloses the solid with a margin, a lower bound of the distance: max(d, φ(x_c) − d) for the distance d to the
# nearest grid point x_c (φ is 1-Lipschitz and the solid lies inside the grid), so a sphere trace never overshoots.
@wp.func(module=MODULE)
def wall_distance(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x: wp.vec3) -> float:
    d, g = wall_distance_and_gradient(sdf, origin, cell, x)
    return d


# ∇φ at x [1], the exact gradient of the trilinear interpolant inside the cell of x (at the nearest grid point for x
# beyond the grid).
@wp.func(module=MODULE)
def wall_gradient(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x: wp.vec3) -> wp.vec3:
    d, g = wall_distance_and_gradient(sdf, origin, cell, x)
    return g


# The trilinear interpolant of the grid at the clamped grid coordinates qc (``grid_coordinates``) and its gradient
# there [1], from one read of the cell's corners.
@wp.func(module=MODULE)
def trilinear_distance_and_gradient(sdf: wp.array3d(dtype=float), cell: float, qc: wp.vec3):
    c = grid_cell(sdf, qc)
    i, j, k = c[0], c[1], c[2]
    fx = qc[0] - float(i)
    fy = qc[1] - float(j)
    fz = qc[2] - float(k)
    v000 = sdf[i, j, k]
    v100 = sdf[i + 1, j, k]
    v010 = sdf[i, j + 1, k]
    v110 = sdf[i + 1, j + 1, k]
    v001 = sdf[i, j, k + 1]
    v101 = sdf[i + 1, j, k + 1]
    v011 = sdf[i, j + 1, k + 1]
    v111 = sdf[i + 1, j + 1, k + 1]
    c00 = v000 * (1.0 - fx) + v100 * fx
    c10 = v010 * (1.0 - fx) + v110 * fx
    c01 = v001 * (1.0 - fx) + v101 * fx
    c11 = v011 * (1.0 - fx) + v111 * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    d = c0 * (1.0 - fz) + c1 * fz
    gx = ((v100 - v000) * (1.0 - fy) + (v110 - v010) * fy) * (1.0 - fz) + (
        (v101 - v001) * (1.0 - fy) + (v111 - v011) * fy) * fz
    gy = ((v010 - v000) * (1.0 - fx) + (v110 - v100) * fx) * (1.0 - fz) + (
        (v011 - v001) * (1.0 - fx) + (v111 - v101) * fx) * fz
    gz = ((v001 - v000) * (1.0 - fx) + (v101 - v100) * fx) * (1.0 - fy) + (
        (v011 - v010) * (1.0 - fx) + (v111 - v110) * fx) * fy
    return d, wp.vec3(gx, gy, gz) / cell


# φ at x (``wall_distance``) and ∇φ of the trilinear interpolant there (``wall_gradient``) in one.
@wp.func(module=MODULE)
def wall_distance_and_gradient(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x: wp.vec3):
    qc = grid_coordinates(sdf, origin, cell, x)
    d, g = trilinear_distance_and_gradient(sdf, cell, qc)
    out = wp.length((x - origin) / cell - qc) * cell
    if out > 0.0:
        d = wp.max(out, d - out)
    return d, g


# φ at x (``wall_distance``, bit for bit) and its exact derivative dφ/dx, what Warp's generated adjoint of
# ``wall_distance`` gives up to rounding: the trilinear gradient in each direction in which x lies inside the grid
# (0 ≤ q < N − 1 in cells; beyond, the clamp holds that coordinate), and beyond the grid the derivative of the lower
# bound max(d, φ(x_c) − d), d the distance to the nearest grid point x_c.
@wp.func(module=MODULE)
def wall_distance_and_derivative(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x: wp.vec3):
    q = (x - origin) / cell
    qc = grid_coordinates(sdf, origin, cell, x)
    d, g = trilinear_distance_and_gradient(sdf, cell, qc)
    for a in range(3):
        if q[a] < 0.0 or q[a] >= float(sdf.shape[a] - 1):
            g[a] = 0.0
    e = q - qc
    out = wp.length(e) * cell
    if out > 0.0:
        u = wp.vec3(0.0)
        if wp.length(e) > 1.0e-6:
            u = e / wp.length(e)
        if out > d - out:
            g = u
        else:
            g = g - u
        d = wp.max(out, d - out)
    return d, g


# ∇φ at grid point (i, j, k) by central differences of the grid (one-sided at its faces) [1].
@wp.func(module=MODULE)
def grid_point_gradient(sdf: wp.array3d(dtype=float), i: int, j: int, k: int, cell: float) -> wp.vec3:
    i0, i1 = wp.max(i - 1, 0), wp.min(i + 1, sdf.shape[0] - 1)
    j0, j1 = wp.max(j - 1, 0), wp.min(j + 1, sdf.shape[1] - 1)
    k0, k1 = wp.max(k - 1, 0), wp.min(k + 1, sdf.shape[2] - 1)
    return wp.vec3((sdf[i1, j, k] - sdf[i0, j, k]) / (float(i1 - i0) * cell),
                   (sdf[i, j1, k] - sdf[i, j0, k]) / (float(j1 - j0) * cell),
                   (sdf[i, j, k1] - sdf[i, j, k0]) / (float(k1 - k0) * cell))


# The wall's normal direction at x for ``SimParams.wall_normals``: ``smooth`` = 0, ∇φ of the trilinear interpolant
# (``wall_gradient``: exact within a cell, but it turns by up to a degree or so from one cell to the next, so a
# particle pushed out by a few millimetres jumps by tens of micrometres as it crosses a cell face); ``smooth`` = 1,
# the grid points' central-difference gradients interpolated trilinearly, which turns continuously (its direction
# within O(cell²) of the other's where φ is smooth). Not normalised.
@wp.func(module=MODULE)
def wall_normal_direction(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, x: wp.vec3,
                          smooth: int) -> wp.vec3:
    if smooth == 0:
        return wall_gradient(sdf, origin, cell, x)
    qc = grid_coordinates(sdf, origin, cell, x)
    c = grid_cell(sdf, qc)
    i, j, k = c[0], c[1], c[2]
    fx = qc[0] - float(i)
    fy = qc[1] - float(j)
    fz = qc[2] - float(k)
    g00 = grid_point_gradient(sdf, i, j, k, cell) * (1.0 - fx) + grid_point_gradient(sdf, i + 1, j, k, cell) * fx
    g10 = grid_point_gradient(sdf, i, j + 1, k, cell) * (1.0 - fx) + grid_point_gradient(sdf, i + 1, j + 1, k,
                                                                                        cell) * fx
    g01 = grid_point_gradient(sdf, i, j, k + 1, cell) * (1.0 - fx) + grid_point_gradient(sdf, i + 1, j, k + 1,
                                                                                        cell) * fx
    g11 = grid_point_gradient(sdf, i, j + 1, k + 1, cell) * (1.0 - fx) + grid_point_gradient(sdf, i + 1, j + 1,
                                                                                            k + 1, cell) * fx
    return (g00 * (1.0 - fy) + g10 * fy) * (1.0 - fz) + (g01 * (1.0 - fy) + g11 * fy) * fz


# One projection decided by ``find_wall_contacts``; differentiable in x (the normal n and the surface point s are
# constants). A crossing goes onto the tangent plane at s, plus the radius; a push moves x along n until φ = r
# (to first order: by r − φ(x)).
@wp.func(module=MODULE)
def project_onto_wall(
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    kind: int,
    n: wp.vec3,
    s: wp.vec3,
    x: wp.vec3,
    radius: float,
) -> wp.vec3:
    if kind == CONTACT_NONE:
        return x
    if kind == CONTACT_CROSSED:
        return x - n * (wp.dot(x - s, n) - radius)
    return x + n * (radius - wall_distance(sdf, origin, cell, x))


# Contact friction at a wall (Macklin, Müller, Chentanez and Kim 2014, "Unified particle physics for real-time
# applications", §6.1), after one projection of ``find_wall_contacts`` / ``apply_wall_contacts`` took a particle from
# ``y_before`` to ``y`` along the contact normal n: d = max(n · (y − y_before), 0) is the penetration the projection
# removed, Δx_t the tangential part (on the contact plane) of the particle's displacement y − x_prev over the step
# from where it started it. Static friction cancels Δx_t when |Δx_t| < μ d; kinetic friction shortens it by μ d.
# Differentiable in x_prev and y (through d, which for a push reads φ at the moving point); n is a constant.
@wp.func(module=MODULE)
def wall_contact_friction(friction: float, n: wp.vec3, x_prev: wp.vec3, y_before: wp.vec3, y: wp.vec3) -> wp.vec3:
    bound = friction * wp.max(wp.dot(y - y_before, n), 0.0)
    step = y - x_prev
    tangential = step - n * wp.dot(step, n)
    slide = wp.length(tangential)
    if slide < bound:
        return y - tangential
    return y - tangential * (bound / slide)


# Sampling the signed distance of the tissue solid at the grid points (once, at model build), coarse grid first:
# exact at every point, up to ``max_distance``. The sign is the winding number's, which stays right where the closest
# point lies on a sharp edge between long thin triangles (the normal-based sign does not, there).
@wp.kernel(module=DISCRETE_MODULE)
def sample_wall_sdf(
    # Model:
    mesh: wp.uint64,
    origin: wp.vec3,
    cell: float,
    max_distance: float,
    # Out:
    sdf_out: wp.array3d(dtype=float),
):
    i, j, k = wp.tid()
    p = origin + wp.vec3(float(i), float(j), float(k)) * cell
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_distance)
    d = max_distance
    if q.result:
        d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v)) * q.sign
    sdf_out[i, j, k] = d


# The fine grid from the coarse one: a point the coarse grid puts beyond ``band`` (+ its own error bound
# ``coarse_error``) keeps the coarse value, which is all a sphere trace needs there; nearer points get the exact
# distance, their sign from the coarse grid where they lie further than ``sign_band`` from the surface (the coarse
# error cannot flip it), else from the winding number. Exact where contacts happen, at a fraction of the queries.
@wp.kernel(module=DISCRETE_MODULE)
def refine_wall_sdf(
    # Model:
    mesh: wp.uint64,
    coarse_sdf: wp.array3d(dtype=float),
    coarse_origin: wp.vec3,
    coarse_cell: float,
    coarse_error: float,
    band: float,
    sign_band: float,
    origin: wp.vec3,
    cell: float,
    first_x: int,
    # Out:
    sdf_out: wp.array3d(dtype=float),
):
    i, j, k = wp.tid()
    i += first_x  # a build runs slab by slab (x = first_x …), so that a long one can be interrupted between slabs
    p = origin + wp.vec3(float(i), float(j), float(k)) * cell
    dc = wall_distance(coarse_sdf, coarse_origin, coarse_cell, p)
    d = dc
    if wp.abs(dc) <= band + coarse_error:
        q = wp.mesh_query_point_no_sign(mesh, p, band + 2.0 * coarse_error)
        if q.result:
            d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
            if d > sign_band:
                d = d * wp.sign(dc)
            else:
                w = wp.mesh_query_point_sign_winding_number(mesh, p, d + cell)
                if w.result:
                    d = d * w.sign
                else:
                    d = d * wp.sign(dc)
    sdf_out[i, j, k] = d


# The least φ at WALL_CHECK_SAMPLES points along the segment from p to q (its ends left out) [cm]: how deep the way
# between them goes into the solid. A push out of the surface nearest a particle that takes it to a point the way from
# its entry reaches only through the wall (deeper than WALL_THROUGH_DEPTH) takes it out of the wall's far side.
@wp.func(module=DISCRETE_MODULE)
def deepest_between(sdf: wp.array3d(dtype=float), origin: wp.vec3, cell: float, p: wp.vec3, q: wp.vec3) -> float:
    deepest = float(1.0e9)
    for k in range(WALL_CHECK_SAMPLES):
        f = (float(k) + 1.0) / (float(WALL_CHECK_SAMPLES) + 1.0)
        deepest = wp.min(deepest, wall_distance(sdf, origin, cell, p + (q - p) * f))
    return deepest


# Sphere tracing from a (outside the solid, φ(a) = d > 0) along the unit direction u for up to ``length``: whether
# the way reaches the surface (φ below WALL_HIT_DISTANCE), the point where it does, moved onto the surface, and the
# wall's unit normal there (``wall_normal_direction``).
@wp.func(module=DISCRETE_MODULE)
def trace_to_wall(
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    smooth_normals: int,
    a: wp.vec3,
    d: float,
    u: wp.vec3,
    length: float,
):
    hit = int(0)
    s_hit = wp.vec3(0.0)
    n_hit = wp.vec3(0.0)
    t = float(0.0)
    steps = int(0)
    while t <= length and steps < WALL_TRACE_STEPS:
        s = a + u * t
        if steps > 0:  # the first point is a, whose φ is d already
            d = wall_distance(sdf, origin, cell, s)
        if d < WALL_HIT_DISTANCE:
            g = wall_normal_direction(sdf, origin, cell, s, smooth_normals)
            if wp.length(g) > 1.0e-6:
                n_hit = wp.normalize(g)
                s_hit = s - n_hit * d  # onto the surface (the trace stops up to WALL_HIT_DISTANCE short of it)
                hit = 1
            t = length + 1.0
        t = t + d
        steps += 1
    return hit, s_hit, n_hit


# A crossing found by ``trace_wall_contacts`` in contact slot ``slot`` (its normal n and surface point s kept for the
# differentiable pass): y onto the tangent plane at s plus the radius, then its contact friction with μ > 0.
@wp.func(module=DISCRETE_MODULE)
def record_wall_crossing(
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    particle_radius: float,
    wall_friction: float,
    slot: int,
    n: wp.vec3,
    s: wp.vec3,
    a: wp.vec3,
    y: wp.vec3,
    contact_kind_out: wp.array2d(dtype=int),
    contact_normal_out: wp.array2d(dtype=wp.vec3),
    contact_point_out: wp.array2d(dtype=wp.vec3),
    i: int,
) -> wp.vec3:
    contact_kind_out[i, slot] = CONTACT_CROSSED
    contact_normal_out[i, slot] = n
    contact_point_out[i, slot] = s
    y_out = project_onto_wall(sdf, origin, cell, CONTACT_CROSSED, n, s, y, particle_radius)
    if wall_friction > 0.0:
        y_out = wall_contact_friction(wall_friction, n, a, y, y_out)
    return y_out


# computeBoundaryCollision on the distance grid, the discrete part: which projections a particle gets. A particle
# that started the step outside the solid is traced along its path (sphere tracing: steps of φ); if the path reaches
# the surface, it crossed there, and goes onto the tangent plane at that point plus the radius, so a fast particle
# cannot tunnel through a thin wall; a step that started inside the solid crosses at the surface nearest its start
# where it would otherwise leave through the far side. A crossing keeps its slide along the plane, which can end
# past the middle of a thinner wall beside it, or beyond it: a second trace, from the crossing to where it slid,
# finds that wall's near face, a second crossing (slot 1), so the pushes do not take it out of the wall's far side.
# Then, up to ``wall_pushes`` times (``SimParams.wall_pushes``: 2 for a concave edge, 3–4 for a corner of three
# faces), a particle with φ < r is pushed along ∇φ to φ = r (the normal of ``wall_normal_direction``:
# ``smooth_normals`` = 1 for ``SimParams.wall_normals = "smooth"``).
# With ``wall_friction`` μ > 0, each projection is followed by contact friction (``wall_contact_friction``, Macklin et
# al. 2014 §6.1: the tangential displacement over the step, from ``particle_x_prev_in``, is cancelled or shortened by
# μ times the penetration removed); μ = 0 skips it (the arithmetic of the frictionless walls, bit for bit).
# The positions written, clamped into the domain box, are ``apply_wall_contacts``'s output bit for bit.
@wp.func(module=DISCRETE_MODULE)
def trace_wall_contacts(
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    particle_radius: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    wall_friction: float,
    smooth_normals: int,
    wall_pushes: int,
    particle_x_prev_in: wp.array(dtype=wp.vec3),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    contact_kind_out: wp.array2d(dtype=int),
    contact_normal_out: wp.array2d(dtype=wp.vec3),
    contact_point_out: wp.array2d(dtype=wp.vec3),
    particle_x_out: wp.array(dtype=wp.vec3),
    i: int,
):
    for k in range(CONTACT_SLOTS):
        contact_kind_out[i, k] = CONTACT_NONE
        contact_normal_out[i, k] = wp.vec3(0.0)
    for k in range(CROSSING_SLOTS):
        contact_point_out[i, k] = wp.vec3(0.0)
    y = particle_x_in[i]
    if particle_status_in[i] != STATUS_ACTIVE:
        particle_x_out[i] = y
        return
    a = particle_x_prev_in[i]
    path = y - a
    path_len = wp.length(path)
    d = float(-1.0)
    if path_len > 1.0e-7:
        d = wall_distance(sdf, origin, cell, a)
    first_push = int(1)
    hit = int(0)
    s = wp.vec3(0.0)
    n = wp.vec3(0.0)
    if d > 0.0:
        hit, s, n = trace_to_wall(sdf, origin, cell, smooth_normals, a, d, path / path_len, path_len)
    elif path_len > 1.0e-7:
        # The step started inside the solid or on its surface (a bleed on a wall whose jet, or whose row's start
        # down it, goes into the wall): it entered through the surface nearest its start (s_a, normal n_a). Where
        # it ended past the middle of that wall (the way from s_a to where the push would take it goes through the
        # wall, deeper than WALL_THROUGH_DEPTH), or beyond the wall (the
        # way from a radius off s_a crosses the surface, and the step ends behind that crossing's plane by more
        # than a cell), the pushes would take it out of the far side: it crosses at s_a, or at that crossing,
        # instead. A step that ends just inside, nearer the side it entered, is left to the pushes.
        ga = wall_normal_direction(sdf, origin, cell, a, smooth_normals)
        if wp.length(ga) > 1.0e-6:
            n_a = wp.normalize(ga)
            s_a = a - n_a * d
            dy, gy = wall_distance_and_gradient(sdf, origin, cell, y)
            if dy < 0.0:
                if wp.length(gy) > 1.0e-6:
                    exit_y = y - wp.normalize(gy) * dy  # where the push out of the nearest surface would leave
                    if deepest_between(sdf, origin, cell, s_a, exit_y) < -WALL_THROUGH_DEPTH:
                        hit, s, n = 1, s_a, n_a
            else:
                e = s_a + n_a * particle_radius
                de = wall_distance(sdf, origin, cell, e)
                way = y - e
                way_len = wp.length(way)
                if de > 0.0 and way_len > 1.0e-7:
                    hit_e, s_e, n_e = trace_to_wall(sdf, origin, cell, smooth_normals, e, de, way / way_len, way_len)
                    if hit_e != 0 and wp.dot(y - s_e, n_e) < -cell:
                        hit, s, n = 1, s_e, n_e
    if hit != 0:
        y = record_wall_crossing(sdf, origin, cell, particle_radius, wall_friction, 0, n, s, a, y,
                                 contact_kind_out, contact_normal_out, contact_point_out, i)
        # The slide along the crossed face's tangent plane can end inside a thinner wall beside it past that
        # wall's middle, where φ's gradient points out of its far side, or beyond the wall: then the particle
        # crossed that wall's near face too, on its way from the crossing (e, a radius off the surface) to where
        # it slid, and goes onto that face's tangent plane, plus the radius. A slide that ends just inside a
        # wall (φ's gradient pointing back toward e) is left to the pushes.
        dy, gy = wall_distance_and_gradient(sdf, origin, cell, y)
        e = s + n * particle_radius
        if dy >= 0.0 or wp.dot(gy, e - y) < 0.0:
            de = wall_distance(sdf, origin, cell, e)
            slide = y - e
            slide_len = wp.length(slide)
            if de > 0.0 and slide_len > 1.0e-7:
                hit2, s2, n2 = trace_to_wall(sdf, origin, cell, smooth_normals, e, de, slide / slide_len, slide_len)
                # through that face: y lies behind its tangent plane by more than a cell (a slide that ends on the
                # surface, or in a concave edge the grid rounds within a cell, is left to the pushes)
                if hit2 != 0 and wp.dot(y - s2, n2) < -cell:
                    y = record_wall_crossing(sdf, origin, cell, particle_radius, wall_friction, 1, n2, s2, a, y,
                                             contact_kind_out, contact_normal_out, contact_point_out, i)
                    first_push = 2
    pushed = int(1)  # a push that did not happen leaves y where it was, and the next would find the same: none
    for k in range(first_push, first_push + wall_pushes):
        # φ(y), and with the cell normals its gradient from the same corners; a push moves y by (r − φ(y)) n, as
        # ``project_onto_wall`` does (the same arithmetic, with the φ(y) just read)
        if pushed != 0:
            pushed = 0
            d = float(0.0)
            g = wp.vec3(0.0)
            if smooth_normals == 0:
                d, g = wall_distance_and_gradient(sdf, origin, cell, y)
            else:
                d = wall_distance(sdf, origin, cell, y)
            if d < particle_radius - 1.0e-6:
                if smooth_normals != 0:
                    g = wall_normal_direction(sdf, origin, cell, y, smooth_normals)
                if wp.length(g) > 1.0e-6:
                    n = wp.normalize(g)
                    kind = CONTACT_OUTSIDE
                    if d < 0.0:
                        kind = CONTACT_INSIDE
                    contact_kind_out[i, k] = kind
                    contact_normal_out[i, k] = n
                    y_before = y
                    y = y + n * (particle_radius - d)
                    if wall_friction > 0.0:
                        y = wall_contact_friction(wall_friction, n, a, y_before, y)
                    pushed = 1
    particle_x_out[i] = clamp_into_domain(y, domain_lo, domain_hi, particle_radius)


# computeBoundaryCollision on the distance grid, the discrete part (``trace_wall_contacts``), for every particle.
@wp.kernel(module=DISCRETE_MODULE)
def find_wall_contacts(
    # Range:
    first: int,
    # Model:
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    particle_radius: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    wall_friction: float,
    smooth_normals: int,
    wall_pushes: int,
    # State in:
    particle_x_prev_in: wp.array(dtype=wp.vec3),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    # Out:
    contact_kind_out: wp.array2d(dtype=int),
    contact_normal_out: wp.array2d(dtype=wp.vec3),
    contact_point_out: wp.array2d(dtype=wp.vec3),
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = first + wp.tid()
    trace_wall_contacts(sdf, origin, cell, particle_radius, domain_lo, domain_hi, wall_friction, smooth_normals,
                        wall_pushes, particle_x_prev_in, particle_x_in, particle_status_in, contact_kind_out,
                        contact_normal_out,
                        contact_point_out, particle_x_out, i)


# computeBoundaryCollision on the distance grid, the differentiable part: the projections ``find_wall_contacts``
# chose, each followed by its contact friction when ``wall_friction`` > 0 (Macklin et al. 2014 §6.1; the tangential
# displacement from ``particle_x_prev_in``, which gets its gradient too), then into the domain box; into a fresh
# array. The solver runs only its adjoint. A push's normal is the stored constant, except with ``smooth_normals``:
# then it is recomputed at the particle (the same value), so that the adjoint carries how it turns as the particle
# moves ((r − φ) ∂n/∂y, which a push of a millimetre makes matter: without it dL/da of the adhesion in case1 was off by
# 4× after one step and of the wrong sign after ten).
@wp.kernel(module=MODULE)
def apply_wall_contacts(
    # Model:
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    particle_radius: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    wall_friction: float,
    smooth_normals: int,
    # State in:
    particle_x_prev_in: wp.array(dtype=wp.vec3),
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    contact_kind_in: wp.array2d(dtype=int),
    contact_normal_in: wp.array2d(dtype=wp.vec3),
    contact_point_in: wp.array2d(dtype=wp.vec3),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    y = particle_x_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        if wall_friction > 0.0:
            a = particle_x_prev_in[i]
            for k in range(CONTACT_SLOTS):
                kind = contact_kind_in[i, k]
                if kind != CONTACT_NONE:
                    n = contact_normal_in[i, k]
                    s = contact_point_in[i, wp.min(k, CROSSING_SLOTS - 1)]
                    if smooth_normals != 0 and kind != CONTACT_CROSSED:
                        n = wp.normalize(wall_normal_direction(sdf, origin, cell, y, 1))
                    y_before = y
                    y = project_onto_wall(sdf, origin, cell, kind, n, s, y, particle_radius)
                    y = wall_contact_friction(wall_friction, n, a, y_before, y)
        else:
            for k in range(CONTACT_SLOTS):
                kind = contact_kind_in[i, k]
                n = contact_normal_in[i, k]
                s = contact_point_in[i, wp.min(k, CROSSING_SLOTS - 1)]  # a crossing's surface point (pushes: unused)
                if smooth_normals != 0 and (kind == CONTACT_OUTSIDE or kind == CONTACT_INSIDE):
                    # the normal at y itself (the stored one, recomputed), so the adjoint sees how it turns with y
                    n = wp.normalize(wall_normal_direction(sdf, origin, cell, y, 1))
                y = project_onto_wall(sdf, origin, cell, kind, n, s, y, particle_radius)
        y = clamp_into_domain(y, domain_lo, domain_hi, particle_radius)
    particle_x_out[i] = y


# One projection of ``apply_wall_contacts`` without friction and with the cell normals (n a constant), replayed from
# y: the point it projects to, and ∂(that point)/∂y transposed times ``adj``: a crossing y − n (n · (y − s) − r)
# has I − n nᵀ, a push y + n (r − φ(y)) has I − n ∇φ(y)ᵀ.
@wp.func(module=MODULE)
def wall_projection_adjoint(
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    kind: int,
    n: wp.vec3,
    s: wp.vec3,
    y: wp.vec3,
    radius: float,
):
    if kind == CONTACT_CROSSED:
        return y - n * (wp.dot(y - s, n) - radius), n
    if kind == CONTACT_NONE:
        return y, wp.vec3(0.0)
    d, g = wall_distance_and_derivative(sdf, origin, cell, y)
    return y + n * (radius - d), g


# The adjoint of ``apply_wall_contacts`` written out, for walls without friction and with the cell normals (the
# default; the solver runs Warp's generated adjoint otherwise). Warp's replays the kernel's arithmetic and then
# reverses every operation of it, the trilinear reads twice a push; this replays the projections of the
# ``CONTACT_SLOTS`` slots (two crossings and up to four pushes, written out one by one) to find the points they started
# from, then takes each one's Jacobian (``wall_projection_adjoint``) in reverse order, after the domain box's clamp
# (its gradient passes where lo + r ≤ y < hi − r, as Warp's clamp passes it).
# ``adj_particle_x_out`` is added to, as a generated adjoint adds to its inputs' gradients.
@wp.func(module=DISCRETE_MODULE)
def wall_contacts_adjoint(
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    particle_radius: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    contact_kind_in: wp.array2d(dtype=int),
    contact_normal_in: wp.array2d(dtype=wp.vec3),
    contact_point_in: wp.array2d(dtype=wp.vec3),
    adj_particle_x_next_in: wp.array(dtype=wp.vec3),
    adj_particle_x_out: wp.array(dtype=wp.vec3),
    i: int,
):
    adj = adj_particle_x_next_in[i]
    if particle_status_in[i] == STATUS_ACTIVE:
        s0, s1 = contact_point_in[i, 0], contact_point_in[i, 1]  # the crossings' surface points (slots 0 and 1)
        n0, n1, n2 = contact_normal_in[i, 0], contact_normal_in[i, 1], contact_normal_in[i, 2]
        n3, n4, n5 = contact_normal_in[i, 3], contact_normal_in[i, 4], contact_normal_in[i, 5]
        y0 = particle_x_in[i]
        y1, g0 = wall_projection_adjoint(sdf, origin, cell, contact_kind_in[i, 0], n0, s0, y0, particle_radius)
        y2, g1 = wall_projection_adjoint(sdf, origin, cell, contact_kind_in[i, 1], n1, s1, y1, particle_radius)
        y3, g2 = wall_projection_adjoint(sdf, origin, cell, contact_kind_in[i, 2], n2, s1, y2, particle_radius)
        y4, g3 = wall_projection_adjoint(sdf, origin, cell, contact_kind_in[i, 3], n3, s1, y3, particle_radius)
        y5, g4 = wall_projection_adjoint(sdf, origin, cell, contact_kind_in[i, 4], n4, s1, y4, particle_radius)
        y6, g5 = wall_projection_adjoint(sdf, origin, cell, contact_kind_in[i, 5], n5, s1, y5, particle_radius)
        lo = domain_lo + wp.vec3(particle_radius)
        hi = domain_hi - wp.vec3(particle_radius)
        for a in range(3):
            if y6[a] < lo[a] or y6[a] >= hi[a]:
                adj[a] = 0.0
        adj = adj - g5 * wp.dot(n5, adj)
        adj = adj - g4 * wp.dot(n4, adj)
        adj = adj - g3 * wp.dot(n3, adj)
        adj = adj - g2 * wp.dot(n2, adj)
        adj = adj - g1 * wp.dot(n1, adj)
        adj = adj - g0 * wp.dot(n0, adj)
    adj_particle_x_out[i] = adj_particle_x_out[i] + adj


# The adjoint of ``apply_wall_contacts`` (``wall_contacts_adjoint``) for every particle.
@wp.kernel(module=DISCRETE_MODULE)
def apply_wall_contacts_backward(
    # Model:
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    particle_radius: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    # State in:
    particle_x_in: wp.array(dtype=wp.vec3),
    particle_status_in: wp.array(dtype=int),
    contact_kind_in: wp.array2d(dtype=int),
    contact_normal_in: wp.array2d(dtype=wp.vec3),
    contact_point_in: wp.array2d(dtype=wp.vec3),
    adj_particle_x_next_in: wp.array(dtype=wp.vec3),
    # Out:
    adj_particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    wall_contacts_adjoint(sdf, origin, cell, particle_radius, domain_lo, domain_hi, particle_x_in, particle_status_in,
                          contact_kind_in, contact_normal_in, contact_point_in, adj_particle_x_next_in,
                          adj_particle_x_out, i)


# φ of the walls at each point [cm] (negative inside the tissue): from the distance grid if there is one
# (``has_grid`` = 1), else from the mesh (closest point, winding-number sign, up to ``max_distance``). For checks on
# the host (where a nozzle went), not for the solver.
@wp.kernel(module=DISCRETE_MODULE)
def measure_wall_distance(
    # Model:
    has_grid: int,
    sdf: wp.array3d(dtype=float),
    origin: wp.vec3,
    cell: float,
    mesh: wp.uint64,
    max_distance: float,
    # State in:
    point_in: wp.array(dtype=wp.vec3),
    # Out:
    distance_out: wp.array(dtype=float),
):
    i = wp.tid()
    p = point_in[i]
    if has_grid != 0:
        distance_out[i] = wall_distance(sdf, origin, cell, p)
    else:
        q = wp.mesh_query_point_sign_winding_number(mesh, p, max_distance)
        d = max_distance
        if q.result:
            d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v)) * q.sign
        distance_out[i] = d


# Put particles that a correction moved (``mpc.StateCorrector``) back outside the tissue: a particle inside the
# solid, or closer than its radius r to it, goes to r from its closest surface point (outward), twice for concave
# corners, then into the domain box. Not on a tape: a correction is a discrete edit of the state.
@wp.kernel(module=DISCRETE_MODULE)
def push_out_of_tissue(
    # Model:
    mesh: wp.uint64,
    radius: float,
    query_distance: float,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    # State in:
    particle_status_in: wp.array(dtype=int),
    # Out:
    particle_x_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if particle_status_in[i] != STATUS_ACTIVE:
        return
    x = particle_x_out[i]
    for _ in range(2):
        q = wp.mesh_query_point_sign_normal(mesh, x, query_distance)
        if q.result:
            cp = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
            d = x - cp
            dist = wp.length(d)
            if dist > 1.0e-6:
                n = d / dist
                if q.sign < 0.0:
                    n = -n
                if q.sign < 0.0 or dist < radius:
                    x = cp + n * radius
    particle_x_out[i] = clamp_into_domain(x, domain_lo, domain_hi, radius)
