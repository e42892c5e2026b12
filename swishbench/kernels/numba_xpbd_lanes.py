"""XPBD cloth frame, numba (CPU), poses as SIMD lanes: the fast CPU solver step.

The algorithm and the per-pose order of floating-point operations of
:mod:`swishbench.kernels.numba_xpbd` (and so of the numpy reference), with the poses of a
batch laid out as the innermost axis: state (G, N, 3, LANES), one group of LANES poses
per task (``prange`` over groups). Every loop over a group's lanes does the same arithmetic
on LANES independent poses, so LLVM vectorises it (8 float64 lanes: one AVX-512 register,
two AVX2 ones); the branches of the pose-serial kernel become selects, which compute the
same values on the lanes that take them (a skipped update is an added zero). A pose's
result depends neither on its group, nor on the lanes beside it, nor on the thread count.

The serial kernel walked one pose's 3920 particles per substep from L2 and ran scalar:
the lanes trade L2 for L3 (a group's state is LANES times larger) for 8-wide arithmetic.
Collisions of a particle with every capsule, then every box, run in one pass over the
particles: a contact moves only its own particle, so the order over particles is free.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

#: Poses per SIMD group: 16 float64, two 512-bit registers (cf. LANE_COST).
LANES = 16

#: The time of one lane of a group against one pose of the serial kernel, on one thread:
#: the solver (NumbaClothSolver.kernel_for) takes the lanes where a batch's groups make less
#: work per thread than its poses would serially. Measured by benchmarks/solver_lanes.py
#: (results/solver_lanes_*.json).
LANE_COST = 0.37


@njit(cache=True, inline="always")
def _friction_lane(px, py, pz, mx, my, mz, nx, ny, nz, depth, mu):
    """The position after friction removes slip up to mu * depth (numba_xpbd._friction)."""
    mn = mx * nx + my * ny + mz * nz
    tx, ty, tz = mx - mn * nx, my - mn * ny, mz - mn * nz
    slip = math.sqrt(tx * tx + ty * ty + tz * tz)
    limit = mu * depth
    over = slip > limit
    ratio = limit / (slip if slip > 0.0 else 1.0)
    scale = (ratio if slip > 0.0 else limit) if over else 1.0
    return px - scale * tx, py - scale * ty, pz - scale * tz


@njit(cache=True)
def _integrate(x, v, xp, pinned, pins, dt, damp, gx, gy, gz):
    n = x.shape[0]
    for p in range(n):
        for k in range(3):
            for l in range(LANES):
                v[p, k, l] *= damp
        for l in range(LANES):
            v[p, 0, l] += gx * dt
            v[p, 1, l] += gy * dt
            v[p, 2, l] += gz * dt
        for k in range(3):
            for l in range(LANES):
                xp[p, k, l] = x[p, k, l]
                x[p, k, l] += v[p, k, l] * dt
    for q in range(pinned.shape[0]):
        for k in range(3):
            for l in range(LANES):
                x[pinned[q], k, l] = pins[q, k, l]


@njit(cache=True, inline="always")
def _project(xi, xj, l, wi, wj, a, rest, denom, before):
    """One lane of one distance constraint (numba_xpbd._substep's bits): moves lane l of
    particles i, j (rows xi, xj (3, L)); returns the lambda's increment."""
    dx, dy, dz = xi[0, l] - xj[0, l], xi[1, l] - xj[1, l], xi[2, l] - xj[2, l]
    length = math.sqrt(dx * dx + dy * dy + dz * dz)
    ok = length > 1e-12
    dlam = (-(length - rest) - a * before) / denom
    dlam = dlam if ok else 0.0
    safe = length if ok else 1.0
    nx, ny, nz = dx / safe, dy / safe, dz / safe
    xi[0, l] += (wi * dlam) * nx
    xi[1, l] += (wi * dlam) * ny
    xi[2, l] += (wi * dlam) * nz
    xj[0, l] -= (wj * dlam) * nx
    xj[1, l] -= (wj * dlam) * ny
    xj[2, l] -= (wj * dlam) * nz
    return dlam


@njit(cache=True)
def _constraints(x, lam, inv_mass, cons, rest_length, alpha_tilde, offsets, iterations):
    """``iterations`` Gauss-Seidel sweeps over the colours. The lambdas start at zero each
    substep, so a single sweep needs none (``-a * 0.0`` is the serial kernel's bits) and
    leaves ``lam`` (C, L) untouched; more sweeps keep them in it."""
    lanes = x.shape[2]  # a runtime trip count: LLVM vectorises these loops (a constant unrolls them to scalars)
    if iterations > 1:
        lam[:] = 0.0
    for _ in range(iterations):
        for colour in range(offsets.shape[0] - 1):
            for c in range(offsets[colour], offsets[colour + 1]):
                i, j = cons[c, 0], cons[c, 1]
                wi, wj = inv_mass[i], inv_mass[j]
                a = alpha_tilde[c]
                denom = wi + wj + a
                if not denom > 0.0:
                    continue
                rest, xi, xj = rest_length[c], x[i], x[j]
                if iterations == 1:
                    for l in range(lanes):
                        _project(xi, xj, l, wi, wj, a, rest, denom, 0.0)
                else:
                    lc = lam[c]
                    for l in range(lanes):
                        lc[l] += _project(xi, xj, l, wi, wj, a, rest, denom, lc[l])


@njit(cache=True, inline="always")
def _capsule_hits(xr, cap, reach):
    """How many lanes of particle row xr (3, L) are within ``reach`` of their capsule
    (2, 3, L): the contact test of the full update below, the same arithmetic. Written out
    again there, not shared: an inline helper returning the shared values made LLVM stop
    vectorising the contact loop (about 3x slower collisions); the box's test is kept so too."""
    hits = 0
    for l in range(LANES):
        ax, ay, az = cap[0, 0, l], cap[0, 1, l], cap[0, 2, l]
        abx, aby, abz = cap[1, 0, l] - ax, cap[1, 1, l] - ay, cap[1, 2, l] - az
        ab2 = max(abx * abx + aby * aby + abz * abz, 1e-30)
        px, py, pz = xr[0, l], xr[1, l], xr[2, l]
        s = ((px - ax) * abx + (py - ay) * aby + (pz - az) * abz) / ab2
        s = min(max(s, 0.0), 1.0)
        dx, dy, dz = px - (ax + s * abx), py - (ay + s * aby), pz - (az + s * abz)
        hits += 1 if math.sqrt(dx * dx + dy * dy + dz * dz) < reach else 0
    return hits


@njit(cache=True, inline="always")
def _box_hits(xr, c, R, hx, hy, hz, thickness):
    """How many lanes of xr (3, L) touch their box (centre (3, L), rotation (3, 3, L)):
    inside it, or within ``thickness`` outside (the full update's ``depth > 0``)."""
    hits = 0
    for l in range(LANES):
        rx, ry, rz = xr[0, l] - c[0, l], xr[1, l] - c[1, l], xr[2, l] - c[2, l]
        l0 = rx * R[0, 0, l] + ry * R[1, 0, l] + rz * R[2, 0, l]
        l1 = rx * R[0, 1, l] + ry * R[1, 1, l] + rz * R[2, 1, l]
        l2 = rx * R[0, 2, l] + ry * R[1, 2, l] + rz * R[2, 2, l]
        ox = l0 - min(max(l0, -hx), hx)
        oy = l1 - min(max(l1, -hy), hy)
        oz = l2 - min(max(l2, -hz), hz)
        out_dist = math.sqrt(ox * ox + oy * oy + oz * oz)
        hits += 1 if (not out_dist > 0.0) or thickness - out_dist > 0.0 else 0
    return hits


@njit(cache=True)
def _collide_and_finish(x, v, xp, inv_mass, cap_r, cap0, cap1, box_half, bc0, bR0, bc1, bR1, dt,
                        thickness, mu):
    """Every capsule, then every box, on each particle; then its velocity."""
    n = x.shape[0]
    for p in range(n):
        if inv_mass[p] > 0.0:
            xr, xpr = x[p], xp[p]
            for k in range(cap_r.shape[0]):
                reach = cap_r[k] + thickness
                c0, c1 = cap0[k], cap1[k]
                if _capsule_hits(xr, c1, reach) == 0:
                    continue  # most particles are off most capsules: the full contact is skipped
                for l in range(LANES):
                    ax, ay, az = c1[0, 0, l], c1[0, 1, l], c1[0, 2, l]
                    abx, aby, abz = c1[1, 0, l] - ax, c1[1, 1, l] - ay, c1[1, 2, l] - az
                    pax, pay, paz = c0[0, 0, l], c0[0, 1, l], c0[0, 2, l]
                    pbx, pby, pbz = c0[1, 0, l] - pax, c0[1, 1, l] - pay, c0[1, 2, l] - paz
                    ab2 = max(abx * abx + aby * aby + abz * abz, 1e-30)
                    px, py, pz = xr[0, l], xr[1, l], xr[2, l]
                    s = ((px - ax) * abx + (py - ay) * aby + (pz - az) * abz) / ab2
                    s = min(max(s, 0.0), 1.0)
                    qx, qy, qz = ax + s * abx, ay + s * aby, az + s * abz
                    dx, dy, dz = px - qx, py - qy, pz - qz
                    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                    inside = dist < reach
                    apart = dist > 1e-12
                    d = dist if apart else 1.0
                    nx = dx / d if apart else 1.0
                    ny = dy / d if apart else 0.0
                    nz = dz / d if apart else 0.0
                    depth = reach - dist
                    qx2, qy2, qz2 = px + depth * nx, py + depth * ny, pz + depth * nz
                    mx = (qx2 - xpr[0, l]) - (qx - (pax + s * pbx))
                    my = (qy2 - xpr[1, l]) - (qy - (pay + s * pby))
                    mz = (qz2 - xpr[2, l]) - (qz - (paz + s * pbz))
                    fx, fy, fz = _friction_lane(qx2, qy2, qz2, mx, my, mz, nx, ny, nz, depth, mu)
                    xr[0, l] = fx if inside else px
                    xr[1, l] = fy if inside else py
                    xr[2, l] = fz if inside else pz
            for k in range(box_half.shape[0]):
                hx, hy, hz = box_half[k, 0], box_half[k, 1], box_half[k, 2]
                c, R, cp, Rp = bc1[k], bR1[k], bc0[k], bR0[k]
                if _box_hits(xr, c, R, hx, hy, hz, thickness) == 0:
                    continue
                for l in range(LANES):
                    rx, ry, rz = xr[0, l] - c[0, l], xr[1, l] - c[1, l], xr[2, l] - c[2, l]
                    l0 = rx * R[0, 0, l] + ry * R[1, 0, l] + rz * R[2, 0, l]
                    l1 = rx * R[0, 1, l] + ry * R[1, 1, l] + rz * R[2, 1, l]
                    l2 = rx * R[0, 2, l] + ry * R[1, 2, l] + rz * R[2, 2, l]
                    ox = l0 - min(max(l0, -hx), hx)
                    oy = l1 - min(max(l1, -hy), hy)
                    oz = l2 - min(max(l2, -hz), hz)
                    out_dist = math.sqrt(ox * ox + oy * oy + oz * oz)
                    # inside: the nearest face (the first of equal gaps, as the serial argmin)
                    g0, g1, g2 = hx - abs(l0), hy - abs(l1), hz - abs(l2)
                    best01 = g1 < g0
                    best = g1 if best01 else g0
                    on2 = g2 < best
                    best = g2 if on2 else best
                    s0 = 1.0 if l0 >= 0.0 else -1.0
                    s1 = 1.0 if l1 >= 0.0 else -1.0
                    s2 = 1.0 if l2 >= 0.0 else -1.0
                    in0 = 0.0 if (on2 or best01) else s0
                    in1 = s1 if (best01 and not on2) else 0.0
                    in2 = s2 if on2 else 0.0
                    outside = out_dist > 0.0
                    dd = max(out_dist, 1e-30)
                    n0 = ox / dd if outside else in0
                    n1 = oy / dd if outside else in1
                    n2 = oz / dd if outside else in2
                    depth = (thickness - out_dist) if outside else (best + thickness)
                    touch = depth > 0.0
                    nx = (n0 * R[0, 0, l] + n1 * R[0, 1, l]) + n2 * R[0, 2, l]
                    ny = (n0 * R[1, 0, l] + n1 * R[1, 1, l]) + n2 * R[1, 2, l]
                    nz = (n0 * R[2, 0, l] + n1 * R[2, 1, l]) + n2 * R[2, 2, l]
                    px0, py0, pz0 = xr[0, l], xr[1, l], xr[2, l]
                    px, py, pz = px0 + depth * nx, py0 + depth * ny, pz0 + depth * nz
                    rx, ry, rz = px - c[0, l], py - c[1, l], pz - c[2, l]
                    m0 = rx * R[0, 0, l] + ry * R[1, 0, l] + rz * R[2, 0, l]
                    m1 = rx * R[0, 1, l] + ry * R[1, 1, l] + rz * R[2, 1, l]
                    m2 = rx * R[0, 2, l] + ry * R[1, 2, l] + rz * R[2, 2, l]
                    cx = cp[0, l] + ((m0 * Rp[0, 0, l] + m1 * Rp[0, 1, l]) + m2 * Rp[0, 2, l])
                    cy = cp[1, l] + ((m0 * Rp[1, 0, l] + m1 * Rp[1, 1, l]) + m2 * Rp[1, 2, l])
                    cz = cp[2, l] + ((m0 * Rp[2, 0, l] + m1 * Rp[2, 1, l]) + m2 * Rp[2, 2, l])
                    mx = (px - xpr[0, l]) - (px - cx)
                    my = (py - xpr[1, l]) - (py - cy)
                    mz = (pz - xpr[2, l]) - (pz - cz)
                    fx, fy, fz = _friction_lane(px, py, pz, mx, my, mz, nx, ny, nz, depth, mu)
                    xr[0, l] = fx if touch else px0
                    xr[1, l] = fy if touch else py0
                    xr[2, l] = fz if touch else pz0
        for k in range(3):
            for l in range(LANES):
                v[p, k, l] = (x[p, k, l] - xp[p, k, l]) / dt


@njit(cache=True, parallel=True)
def frame(x, v, inv_mass, pinned, cons, rest_length, alpha_tilde, offsets, cap_r, box_half,
          pins_seq, caps_seq, boxc_seq, boxR_seq, dt, damp, gravity, iterations, thickness, mu):
    """Advance every group of poses by one frame of ``pins_seq.shape[0] - 1`` substeps.

    x, v (G, N, 3, L) float64 in place; the kinematics at the S+1 substep boundaries, per
    group: pins (S+1, G, Np, 3, L), capsules (S+1, G, Cc, 2, 3, L), box centres
    (S+1, G, Cb, 3, L), box rotations (S+1, G, Cb, 3, 3, L).
    """
    n_sub = pins_seq.shape[0] - 1
    gx, gy, gz = gravity[0], gravity[1], gravity[2]
    for g in prange(x.shape[0]):
        xg, vg = x[g], v[g]
        xp = np.empty_like(xg)
        lam = np.empty((cons.shape[0] if iterations > 1 else 1, LANES))  # see _constraints
        for s in range(n_sub):
            _integrate(xg, vg, xp, pinned, pins_seq[s + 1, g], dt, damp, gx, gy, gz)
            _constraints(xg, lam, inv_mass, cons, rest_length, alpha_tilde, offsets, iterations)
            _collide_and_finish(xg, vg, xp, inv_mass, cap_r, caps_seq[s, g], caps_seq[s + 1, g], box_half,
                                boxc_seq[s, g], boxR_seq[s, g], boxc_seq[s + 1, g], boxR_seq[s + 1, g],
                                dt, thickness, mu)


def to_lanes(a: np.ndarray, axis: int, lanes: int = LANES) -> np.ndarray:
    """``a`` with its pose axis ``axis`` (size B) split into groups of ``lanes`` poses and
    moved last: (..., B, ...) -> (..., G, ..., lanes), G = ceil(B / lanes); a short last
    group repeats its last pose (lanes computed and dropped)."""
    b = a.shape[axis]
    groups = -(-b // lanes)
    if groups * lanes != b:
        pad = np.take(a, [b - 1] * (groups * lanes - b), axis=axis)
        a = np.concatenate([a, pad], axis=axis)
    a = a.reshape(a.shape[:axis] + (groups, lanes) + a.shape[axis + 1:])
    return np.ascontiguousarray(np.moveaxis(a, axis + 1, -1))


def from_lanes(a: np.ndarray, axis: int, batch: int) -> np.ndarray:
    """The inverse of :func:`to_lanes`: (..., G, ..., lanes) -> (..., batch, ...)."""
    a = np.moveaxis(a, -1, axis + 1)
    a = a.reshape(a.shape[:axis] + (-1,) + a.shape[axis + 2:])
    return np.take(a, np.arange(batch), axis=axis)
