###########################################################################
# XPBD cloth substep in NVIDIA Warp (float64)
#
# The algorithm of :mod:`swishbench.kernels.numpy_xpbd` with the per-element
# floating-point operations of :mod:`swishbench.kernels.numba_xpbd`, in the same
# order, as flat kernels on flat float64 arrays (B poses x N particles x 3):
#
#   integrate_pin      one thread per (pose, particle): damp, gravity, predict;
#                      attached particles take their pin position
#   project_colour     one thread per (pose, constraint) of one colour: the
#                      constraints of a colour share no particle, so running them
#                      in parallel equals the sequential Gauss-Seidel sweep
#   collide_velocity   one thread per (pose, particle): capsules, then boxes, in
#                      collider order, with friction; then v = (x - x_prev) / dt
#                      (one wp.func per collider kind: collide_capsule, collide_box)
#
# Floating-point contraction is off for this module (fuse_fp=False), so neither
# the CPU nor the CUDA compiler fuses multiply-adds the reference does not have.
# Importing this module imports warp; only swishbench.backends.warp_backend does.
###########################################################################

import warp as wp

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

MIN_LENGTH = wp.constant(wp.float64(1e-12))  # constraints and contact normals below this are skipped
MIN_AXIS2 = wp.constant(wp.float64(1e-30))  # squared capsule axis length floor
MIN_DIST = wp.constant(wp.float64(1e-30))  # box: outside distance floor
ZERO = wp.constant(wp.float64(0.0))
ONE = wp.constant(wp.float64(1.0))


@wp.func
def friction(
    px: wp.float64, py: wp.float64, pz: wp.float64,
    mx: wp.float64, my: wp.float64, mz: wp.float64,
    nx: wp.float64, ny: wp.float64, nz: wp.float64,
    depth: wp.float64, mu: wp.float64,
):  # fmt: skip
    """Remove the tangential part of the relative motion m, up to mu * depth."""
    mn = mx * nx + my * ny + mz * nz
    tx = mx - mn * nx
    ty = my - mn * ny
    tz = mz - mn * nz
    slip = wp.sqrt(tx * tx + ty * ty + tz * tz)
    limit = mu * depth
    scale = ONE
    if slip > limit:
        if slip > ZERO:
            scale = limit / slip
        else:
            scale = limit
    return wp.vec3d(px - scale * tx, py - scale * ty, pz - scale * tz)


@wp.kernel
def integrate_pin(
    x: wp.array3d(dtype=wp.float64),
    v: wp.array3d(dtype=wp.float64),
    x_prev: wp.array3d(dtype=wp.float64),
    pin_slot: wp.array(dtype=wp.int32),
    pins: wp.array4d(dtype=wp.float64),
    step: int,
    damping: wp.array(dtype=wp.float64),
    dt: wp.float64,
    gx: wp.float64,
    gy: wp.float64,
    gz: wp.float64,
):
    """Damp, add gravity, predict; attached particles follow their pin (pins[step])."""
    b, p = wp.tid()
    damp = damping[0]
    v0 = v[b, p, 0] * damp
    v1 = v[b, p, 1] * damp
    v2 = v[b, p, 2] * damp
    v0 += gx * dt
    v1 += gy * dt
    v2 += gz * dt
    v[b, p, 0] = v0
    v[b, p, 1] = v1
    v[b, p, 2] = v2
    x0 = x[b, p, 0]
    x1 = x[b, p, 1]
    x2 = x[b, p, 2]
    x_prev[b, p, 0] = x0
    x_prev[b, p, 1] = x1
    x_prev[b, p, 2] = x2
    x0 += v0 * dt
    x1 += v1 * dt
    x2 += v2 * dt
    q = pin_slot[p]
    if q >= 0:
        x0 = pins[step, b, q, 0]
        x1 = pins[step, b, q, 1]
        x2 = pins[step, b, q, 2]
    x[b, p, 0] = x0
    x[b, p, 1] = x1
    x[b, p, 2] = x2


@wp.kernel
def project_colour(
    x: wp.array3d(dtype=wp.float64),
    lam: wp.array2d(dtype=wp.float64),
    inv_mass: wp.array(dtype=wp.float64),
    constraints: wp.array2d(dtype=wp.int32),
    rest_length: wp.array(dtype=wp.float64),
    alpha_tilde: wp.array(dtype=wp.float64),
    first: int,
    offset: int,
):
    """One distance constraint (offset + thread) of one pose; ``first``: the substep's
    first sweep, where the multipliers start from zero."""
    b, t = wp.tid()
    c = offset + t
    i = constraints[c, 0]
    j = constraints[c, 1]
    wi = inv_mass[i]
    wj = inv_mass[j]
    dx = x[b, i, 0] - x[b, j, 0]
    dy = x[b, i, 1] - x[b, j, 1]
    dz = x[b, i, 2] - x[b, j, 2]
    length = wp.sqrt(dx * dx + dy * dy + dz * dz)
    a = alpha_tilde[c]
    denom = wi + wj + a
    lam_c = lam[b, c]
    if first != 0:
        lam_c = ZERO
    if denom > ZERO and length > MIN_LENGTH:
        dlam = (-(length - rest_length[c]) - a * lam_c) / denom
        lam_c = lam_c + dlam
        nx = dx / length
        ny = dy / length
        nz = dz / length
        x[b, i, 0] = x[b, i, 0] + (wi * dlam) * nx
        x[b, i, 1] = x[b, i, 1] + (wi * dlam) * ny
        x[b, i, 2] = x[b, i, 2] + (wi * dlam) * nz
        x[b, j, 0] = x[b, j, 0] - (wj * dlam) * nx
        x[b, j, 1] = x[b, j, 1] - (wj * dlam) * ny
        x[b, j, 2] = x[b, j, 2] - (wj * dlam) * nz
    lam[b, c] = lam_c


@wp.func
def collide_capsule(
    p: wp.vec3d, q_prev: wp.vec3d,
    capsules: wp.array4d(dtype=wp.float64), radius: wp.float64,
    step: int, b: int, k: int, thickness: wp.float64, mu: wp.float64,
):  # fmt: skip
    """Push p out of capsule k of pose b (posed at kinematic state ``step``) to ``thickness``
    off its surface, with friction against the capsule's motion since ``step - 1``."""
    a = capsule_point(capsules, step, b, k, 0)
    ab = capsule_point(capsules, step, b, k, 3) - a
    pa = capsule_point(capsules, step - 1, b, k, 0)
    pb = capsule_point(capsules, step - 1, b, k, 3) - pa
    ab2 = wp.max(wp.dot(ab, ab), MIN_AXIS2)
    reach = radius + thickness
    s = wp.min(wp.max(wp.dot(p - a, ab) / ab2, ZERO), ONE)
    q = a + s * ab
    dvec = p - q
    dist = wp.sqrt(wp.dot(dvec, dvec))
    if dist < reach:
        n = wp.vec3d(ONE, ZERO, ZERO)
        if dist > MIN_LENGTH:
            n = dvec / wp.max(dist, MIN_LENGTH)
        depth = reach - dist
        moved = p + depth * n
        m = (moved - q_prev) - (q - (pa + s * pb))
        return friction(moved[0], moved[1], moved[2], m[0], m[1], m[2], n[0], n[1], n[2], depth, mu)
    return p


@wp.func
def capsule_point(capsules: wp.array4d(dtype=wp.float64), step: int, b: int, k: int, first: int):
    """Endpoint a (first = 0) or b (first = 3) of capsule k of pose b at kinematic state ``step``."""
    return wp.vec3d(capsules[step, b, k, first], capsules[step, b, k, first + 1], capsules[step, b, k, first + 2])


@wp.func
def box_exit(l0: wp.float64, l1: wp.float64, l2: wp.float64, hx: wp.float64, hy: wp.float64, hz: wp.float64,
             thickness: wp.float64):
    """Box-local (normal, depth) of a point at l inside a box of half extents h: out
    through the nearest face, to ``thickness`` beyond it."""
    axis = int(0)
    best = hx - wp.abs(l0)
    g = hy - wp.abs(l1)
    if g < best:
        best = g
        axis = 1
    g = hz - wp.abs(l2)
    if g < best:
        best = g
        axis = 2
    la = l0
    if axis == 1:
        la = l1
    if axis == 2:
        la = l2
    sign = ONE
    if not (la >= ZERO):
        sign = -ONE
    n0 = ZERO
    n1 = ZERO
    n2 = ZERO
    if axis == 0:
        n0 = sign
    if axis == 1:
        n1 = sign
    if axis == 2:
        n2 = sign
    return wp.vec4d(n0, n1, n2, best + thickness)


@wp.func
def box_frame(box_rot: wp.array4d(dtype=wp.float64), step: int, b: int, k: int):
    """Rotation of box k of pose b at kinematic state ``step`` (row-major:
    R[r][c] = box_rot[..., 3 r + c])."""
    return wp.mat33d(
        box_rot[step, b, k, 0], box_rot[step, b, k, 1], box_rot[step, b, k, 2],
        box_rot[step, b, k, 3], box_rot[step, b, k, 4], box_rot[step, b, k, 5],
        box_rot[step, b, k, 6], box_rot[step, b, k, 7], box_rot[step, b, k, 8],
    )  # fmt: skip


@wp.func
def box_center(box_centers: wp.array4d(dtype=wp.float64), step: int, b: int, k: int):
    return wp.vec3d(box_centers[step, b, k, 0], box_centers[step, b, k, 1], box_centers[step, b, k, 2])


@wp.func
def to_box(p: wp.vec3d, c: wp.vec3d, R: wp.mat33d):
    """Box-local coordinates R^T (p - c), summed in the reference's order."""
    r = p - c
    return wp.vec3d(
        r[0] * R[0, 0] + r[1] * R[1, 0] + r[2] * R[2, 0],
        r[0] * R[0, 1] + r[1] * R[1, 1] + r[2] * R[2, 1],
        r[0] * R[0, 2] + r[1] * R[1, 2] + r[2] * R[2, 2],
    )  # fmt: skip


@wp.func
def rotate(R: wp.mat33d, v: wp.vec3d):
    """R v, summed in the reference's order."""
    return wp.vec3d(
        (v[0] * R[0, 0] + v[1] * R[0, 1]) + v[2] * R[0, 2],
        (v[0] * R[1, 0] + v[1] * R[1, 1]) + v[2] * R[1, 2],
        (v[0] * R[2, 0] + v[1] * R[2, 1]) + v[2] * R[2, 2],
    )  # fmt: skip


@wp.func
def box_contact(p: wp.vec3d, c: wp.vec3d, R: wp.mat33d, box_half: wp.array2d(dtype=wp.float64), k: int,
                thickness: wp.float64):
    """(world normal, depth) of p against box k centred at c, rotated by R, to ``thickness``
    off its surface: out through the nearest face from inside; depth <= 0: no contact."""
    hx = box_half[k, 0]
    hy = box_half[k, 1]
    hz = box_half[k, 2]
    l = to_box(p, c, R)
    o = wp.vec3d(l[0] - wp.min(wp.max(l[0], -hx), hx), l[1] - wp.min(wp.max(l[1], -hy), hy),
                 l[2] - wp.min(wp.max(l[2], -hz), hz))
    out_dist = wp.sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2])
    n = wp.vec3d(ZERO, ZERO, ZERO)
    depth = ZERO
    if out_dist <= ZERO:
        leave = box_exit(l[0], l[1], l[2], hx, hy, hz, thickness)
        n = wp.vec3d(leave[0], leave[1], leave[2])
        depth = leave[3]
    else:
        n = o / wp.max(out_dist, MIN_DIST)
        depth = thickness - out_dist
    nw = rotate(R, n)
    return wp.vec4d(nw[0], nw[1], nw[2], depth)


@wp.func
def collide_box(
    p: wp.vec3d, q_prev: wp.vec3d,
    box_half: wp.array2d(dtype=wp.float64), box_centers: wp.array4d(dtype=wp.float64),
    box_rot: wp.array4d(dtype=wp.float64),
    step: int, b: int, k: int, thickness: wp.float64, mu: wp.float64,
):  # fmt: skip
    """Push p out of box k of pose b (posed at kinematic state ``step``) to ``thickness``
    off its surface, with friction against the box's motion since ``step - 1``."""
    c = box_center(box_centers, step, b, k)
    R = box_frame(box_rot, step, b, k)
    contact = box_contact(p, c, R, box_half, k, thickness)
    depth = contact[3]
    if depth > ZERO:
        nw = wp.vec3d(contact[0], contact[1], contact[2])
        moved = p + depth * nw
        # Where the contact point was a substep ago, carried by the box's motion.
        kp = box_center(box_centers, step - 1, b, k) + rotate(box_frame(box_rot, step - 1, b, k), to_box(moved, c, R))
        m = (moved - q_prev) - (moved - kp)
        return friction(moved[0], moved[1], moved[2], m[0], m[1], m[2], nw[0], nw[1], nw[2], depth, mu)
    return p


@wp.kernel
def collide_velocity(
    x: wp.array3d(dtype=wp.float64),
    v: wp.array3d(dtype=wp.float64),
    x_prev: wp.array3d(dtype=wp.float64),
    inv_mass: wp.array(dtype=wp.float64),
    capsule_radii: wp.array(dtype=wp.float64),
    capsules: wp.array4d(dtype=wp.float64),
    box_half: wp.array2d(dtype=wp.float64),
    box_centers: wp.array4d(dtype=wp.float64),
    box_rot: wp.array4d(dtype=wp.float64),
    step: int,
    dt: wp.float64,
    thickness: wp.float64,
    mu: wp.float64,
):
    """Collide one particle with the posed capsules, then boxes, of the substep ending at
    kinematic state ``step`` (the previous state is ``step - 1``), then set its velocity.

    capsules (S+1, B, Cc, 6): endpoints a, b; box_centers (S+1, B, Cb, 3); box_rot
    (S+1, B, Cb, 9) row-major."""
    b, i = wp.tid()
    p = wp.vec3d(x[b, i, 0], x[b, i, 1], x[b, i, 2])
    q_prev = wp.vec3d(x_prev[b, i, 0], x_prev[b, i, 1], x_prev[b, i, 2])
    if inv_mass[i] > ZERO:
        for k in range(capsule_radii.shape[0]):
            p = collide_capsule(p, q_prev, capsules, capsule_radii[k], step, b, k, thickness, mu)
        for k in range(box_half.shape[0]):
            p = collide_box(p, q_prev, box_half, box_centers, box_rot, step, b, k, thickness, mu)
        x[b, i, 0] = p[0]
        x[b, i, 1] = p[1]
        x[b, i, 2] = p[2]
    v[b, i, 0] = (p[0] - q_prev[0]) / dt
    v[b, i, 1] = (p[1] - q_prev[1]) / dt
    v[b, i, 2] = (p[2] - q_prev[2]) / dt


# ----------------------------------------------------------------------------- kinematics
# The bake protocol's kinematics on the device (WarpClothSolver with device_kinematics):
# the host then uploads a frame's S+1 blend factors instead of its posed pins and
# colliders. The operations follow kernels/numba_kinematics.py (the host path) term by
# term; sin, cos and the boxes' SVD are the device's, so the two paths agree to rounding.
HALF = wp.constant(wp.float64(0.5))
TWO = wp.constant(wp.float64(2.0))


@wp.func
def spine_rotation(twist: wp.float64, side: wp.float64):
    """The rotation of q_side(side) * q_twist(twist) (rig.angles_to_quats, then the
    quaternion's matrix as numba_kinematics._transforms writes it)."""
    ht = HALF * twist
    hs = HALF * side
    tw = wp.cos(ht)
    ty = wp.sin(ht)
    sw = wp.cos(hs)
    sz = wp.sin(hs)
    w = sw * tw - ZERO * ZERO - ZERO * ty - sz * ZERO
    x = sw * ZERO + ZERO * tw + ZERO * ZERO - sz * ty
    y = sw * ty - ZERO * ZERO + ZERO * tw + sz * ZERO
    z = sw * ZERO + ZERO * ty - ZERO * ZERO + sz * tw
    return wp.mat33d(
        ONE - TWO * (y * y + z * z), TWO * (x * y - w * z), TWO * (x * z + w * y),
        TWO * (x * y + w * z), ONE - TWO * (x * x + z * z), TWO * (y * z - w * x),
        TWO * (x * z - w * y), TWO * (y * z + w * x), ONE - TWO * (x * x + y * y),
    )  # fmt: skip


@wp.func
def chain(P: wp.mat33d, L: wp.mat33d):
    """P L, summed in the host path's order."""
    return wp.mat33d(
        (P[0, 0] * L[0, 0] + P[0, 1] * L[1, 0]) + P[0, 2] * L[2, 0],
        (P[0, 0] * L[0, 1] + P[0, 1] * L[1, 1]) + P[0, 2] * L[2, 1],
        (P[0, 0] * L[0, 2] + P[0, 1] * L[1, 2]) + P[0, 2] * L[2, 2],
        (P[1, 0] * L[0, 0] + P[1, 1] * L[1, 0]) + P[1, 2] * L[2, 0],
        (P[1, 0] * L[0, 1] + P[1, 1] * L[1, 1]) + P[1, 2] * L[2, 1],
        (P[1, 0] * L[0, 2] + P[1, 1] * L[1, 2]) + P[1, 2] * L[2, 2],
        (P[2, 0] * L[0, 0] + P[2, 1] * L[1, 0]) + P[2, 2] * L[2, 0],
        (P[2, 0] * L[0, 1] + P[2, 1] * L[1, 1]) + P[2, 2] * L[2, 1],
        (P[2, 0] * L[0, 2] + P[2, 1] * L[1, 2]) + P[2, 2] * L[2, 2],
    )  # fmt: skip


@wp.kernel
def pose_kinematics(
    targets: wp.array2d(dtype=wp.float64),
    blend: wp.array(dtype=wp.float64),
    heights: wp.array(dtype=wp.float64),
    rest: wp.array2d(dtype=wp.float64),
    weights: wp.array2d(dtype=wp.float64),
    n_pins: int,
    n_cap_points: int,
    pins: wp.array4d(dtype=wp.float64),
    capsules: wp.array4d(dtype=wp.float64),
    box_centers: wp.array4d(dtype=wp.float64),
    box_rot: wp.array4d(dtype=wp.float64),
):
    """One skinned point of pose b at substep boundary s: the pose is targets[b] (B, 4 x
    (twist, side)) [rad] scaled by blend[s]; the point is row n of ``rest`` (pins, then the
    capsules' end points, then the box centres) with its five bone ``weights``. Pins and
    capsule ends go to their arrays; a box centre also writes its box's rotation, the
    polar factor of the blended skinning matrix. The pins are pushed out afterwards
    (push_out_pins), once every collider of the pose is posed."""
    s, b, n = wp.tid()
    f = blend[s]
    # Forward kinematics of the 5-joint chain (pelvis fixed), blending the skinning
    # matrix A = sum_j w_j R_j and offset c = sum_j w_j t_j as each joint is reached.
    R = wp.mat33d(ONE, ZERO, ZERO, ZERO, ONE, ZERO, ZERO, ZERO, ONE)
    pos = wp.vec3d(ZERO, heights[0], ZERO)
    w = weights[n, 0]
    A = wp.mat33d(w * ONE, w * ZERO, w * ZERO, w * ZERO, w * ONE, w * ZERO, w * ZERO, w * ZERO, w * ONE)
    c = wp.vec3d(w * ZERO, w * ZERO, w * ZERO)
    for j in range(1, 5):
        L = spine_rotation(f * targets[b, 2 * (j - 1)], f * targets[b, 2 * (j - 1) + 1])
        d = heights[j] - heights[j - 1]
        pos = wp.vec3d(pos[0] + ((R[0, 0] * ZERO + R[0, 1] * d) + R[0, 2] * ZERO),
                       pos[1] + ((R[1, 0] * ZERO + R[1, 1] * d) + R[1, 2] * ZERO),
                       pos[2] + ((R[2, 0] * ZERO + R[2, 1] * d) + R[2, 2] * ZERO))
        R = chain(R, L)
        h = heights[j]
        t = wp.vec3d(pos[0] - ((R[0, 0] * ZERO + R[0, 1] * h) + R[0, 2] * ZERO),
                     pos[1] - ((R[1, 0] * ZERO + R[1, 1] * h) + R[1, 2] * ZERO),
                     pos[2] - ((R[2, 0] * ZERO + R[2, 1] * h) + R[2, 2] * ZERO))
        w = weights[n, j]
        A = A + w * R
        c = c + w * t
    r = wp.vec3d(rest[n, 0], rest[n, 1], rest[n, 2])
    p = rotate(A, r) + c
    if n < n_pins:
        for k in range(3):
            pins[s, b, n, k] = p[k]
    elif n < n_pins + n_cap_points:
        m = n - n_pins
        for k in range(3):
            capsules[s, b, m // 2, 3 * (m % 2) + k] = p[k]
    else:
        m = n - n_pins - n_cap_points
        for k in range(3):
            box_centers[s, b, m, k] = p[k]
        U = wp.mat33d()
        sigma = wp.vec3d()
        V = wp.mat33d()
        wp.svd3(A, U, sigma, V)
        Q = U * wp.transpose(V)
        for k in range(9):
            box_rot[s, b, m, k] = Q[k // 3, k % 3]


@wp.func
def push_capsule(p: wp.vec3d, capsules: wp.array4d(dtype=wp.float64), radius: wp.float64,
                 s: int, b: int, k: int, thickness: wp.float64):
    """p out of capsule k of pose b at state s to ``thickness`` off its surface, without
    friction (collide_capsule's contact)."""
    a = capsule_point(capsules, s, b, k, 0)
    ab = capsule_point(capsules, s, b, k, 3) - a
    ab2 = wp.max(wp.dot(ab, ab), MIN_AXIS2)
    reach = radius + thickness
    u = wp.min(wp.max(wp.dot(p - a, ab) / ab2, ZERO), ONE)
    dvec = p - (a + u * ab)
    dist = wp.sqrt(wp.dot(dvec, dvec))
    if dist < reach:
        n = wp.vec3d(ONE, ZERO, ZERO)
        if dist > MIN_LENGTH:
            n = dvec / wp.max(dist, MIN_LENGTH)
        return p + (reach - dist) * n
    return p


@wp.func
def push_box(p: wp.vec3d, box_half: wp.array2d(dtype=wp.float64), box_centers: wp.array4d(dtype=wp.float64),
             box_rot: wp.array4d(dtype=wp.float64), s: int, b: int, k: int, thickness: wp.float64):
    """p out of box k of pose b at state s to ``thickness`` off its surface, without
    friction (collide_box's contact)."""
    contact = box_contact(p, box_center(box_centers, s, b, k), box_frame(box_rot, s, b, k), box_half, k, thickness)
    depth = contact[3]
    if depth > ZERO:
        return p + depth * wp.vec3d(contact[0], contact[1], contact[2])
    return p


@wp.kernel
def push_out_pins(
    pins: wp.array4d(dtype=wp.float64),
    capsule_radii: wp.array(dtype=wp.float64),
    capsules: wp.array4d(dtype=wp.float64),
    box_half: wp.array2d(dtype=wp.float64),
    box_centers: wp.array4d(dtype=wp.float64),
    box_rot: wp.array4d(dtype=wp.float64),
    thickness: wp.float64,
):
    """Pin i of pose b at state s lifted out of the posed capsules, then boxes, in order
    (colliders.push_out: skinning can pull the attached ring into a bending body)."""
    s, b, i = wp.tid()
    p = wp.vec3d(pins[s, b, i, 0], pins[s, b, i, 1], pins[s, b, i, 2])
    for k in range(capsule_radii.shape[0]):
        p = push_capsule(p, capsules, capsule_radii[k], s, b, k, thickness)
    for k in range(box_half.shape[0]):
        p = push_box(p, box_half, box_centers, box_rot, s, b, k, thickness)
    for k in range(3):
        pins[s, b, i, k] = p[k]
