"""XPBD cloth frame, numba (CPU, ``parallel=True``, cached): the fast CPU solver step.

The same algorithm and the same order of floating-point operations as
:mod:`swishbench.kernels.numpy_xpbd` (see its docstring), compiled: one thread advances
one pose through all substeps of a frame, poses run in parallel (``prange``), so a pose's
result does not depend on its batch or on the thread count.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _friction(x, p, px, py, pz, mx, my, mz, nx, ny, nz, depth, mu):
    mn = mx * nx + my * ny + mz * nz
    tx, ty, tz = mx - mn * nx, my - mn * ny, mz - mn * nz
    slip = math.sqrt(tx * tx + ty * ty + tz * tz)
    limit = mu * depth
    scale = 1.0
    if slip > limit:
        scale = limit / slip if slip > 0.0 else limit
    x[p, 0] = px - scale * tx
    x[p, 1] = py - scale * ty
    x[p, 2] = pz - scale * tz


@njit(cache=True)
def _substep(x, v, xp, lam, inv_mass, pinned, cons, rest_length, alpha_tilde, offsets,
             cap_r, box_half, pins, cap0, cap1, bc0, bR0, bc1, bR1,
             dt, damp, gx, gy, gz, iterations, thickness, mu):
    n = x.shape[0]
    for p in range(n):
        for k in range(3):
            v[p, k] *= damp
        v[p, 0] += gx * dt
        v[p, 1] += gy * dt
        v[p, 2] += gz * dt
        for k in range(3):
            xp[p, k] = x[p, k]
            x[p, k] += v[p, k] * dt
    for q in range(pinned.shape[0]):
        for k in range(3):
            x[pinned[q], k] = pins[q, k]
    lam[:] = 0.0
    for _ in range(iterations):
        for colour in range(offsets.shape[0] - 1):
            for c in range(offsets[colour], offsets[colour + 1]):
                i, j = cons[c, 0], cons[c, 1]
                wi, wj = inv_mass[i], inv_mass[j]
                dx, dy, dz = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], x[i, 2] - x[j, 2]
                length = math.sqrt(dx * dx + dy * dy + dz * dz)
                a = alpha_tilde[c]
                denom = wi + wj + a
                if denom > 0.0 and length > 1e-12:
                    dlam = (-(length - rest_length[c]) - a * lam[c]) / denom
                    lam[c] += dlam
                    nx, ny, nz = dx / length, dy / length, dz / length
                    x[i, 0] += (wi * dlam) * nx
                    x[i, 1] += (wi * dlam) * ny
                    x[i, 2] += (wi * dlam) * nz
                    x[j, 0] -= (wj * dlam) * nx
                    x[j, 1] -= (wj * dlam) * ny
                    x[j, 2] -= (wj * dlam) * nz
    for k in range(cap_r.shape[0]):
        _collide_capsule(x, xp, inv_mass, cap0[k], cap1[k], cap_r[k], thickness, mu)
    for k in range(box_half.shape[0]):
        _collide_box(x, xp, inv_mass, bc0[k], bR0[k], bc1[k], bR1[k], box_half[k], thickness, mu)
    for p in range(n):
        for k in range(3):
            v[p, k] = (x[p, k] - xp[p, k]) / dt


@njit(cache=True)
def _collide_capsule(x, xp, inv_mass, cap_prev, cap, radius, thickness, mu):
    ax, ay, az = cap[0, 0], cap[0, 1], cap[0, 2]
    abx, aby, abz = cap[1, 0] - ax, cap[1, 1] - ay, cap[1, 2] - az
    pax, pay, paz = cap_prev[0, 0], cap_prev[0, 1], cap_prev[0, 2]
    pbx, pby, pbz = cap_prev[1, 0] - pax, cap_prev[1, 1] - pay, cap_prev[1, 2] - paz
    ab2 = max(abx * abx + aby * aby + abz * abz, 1e-30)
    reach = radius + thickness
    for p in range(x.shape[0]):
        if inv_mass[p] <= 0.0:
            continue
        px, py, pz = x[p, 0], x[p, 1], x[p, 2]
        s = ((px - ax) * abx + (py - ay) * aby + (pz - az) * abz) / ab2
        s = min(max(s, 0.0), 1.0)
        qx, qy, qz = ax + s * abx, ay + s * aby, az + s * abz
        dx, dy, dz = px - qx, py - qy, pz - qz
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not dist < reach:
            continue
        if dist > 1e-12:
            d = max(dist, 1e-12)
            nx, ny, nz = dx / d, dy / d, dz / d
        else:
            nx, ny, nz = 1.0, 0.0, 0.0
        depth = reach - dist
        px, py, pz = px + depth * nx, py + depth * ny, pz + depth * nz
        mx = (px - xp[p, 0]) - (qx - (pax + s * pbx))
        my = (py - xp[p, 1]) - (qy - (pay + s * pby))
        mz = (pz - xp[p, 2]) - (qz - (paz + s * pbz))
        _friction(x, p, px, py, pz, mx, my, mz, nx, ny, nz, depth, mu)


@njit(cache=True)
def _collide_box(x, xp, inv_mass, c_prev, R_prev, c, R, half, thickness, mu):
    loc = np.empty(3)
    for p in range(x.shape[0]):
        if inv_mass[p] <= 0.0:
            continue
        rx, ry, rz = x[p, 0] - c[0], x[p, 1] - c[1], x[p, 2] - c[2]
        for k in range(3):
            loc[k] = rx * R[0, k] + ry * R[1, k] + rz * R[2, k]
        ox = loc[0] - min(max(loc[0], -half[0]), half[0])
        oy = loc[1] - min(max(loc[1], -half[1]), half[1])
        oz = loc[2] - min(max(loc[2], -half[2]), half[2])
        out_dist = math.sqrt(ox * ox + oy * oy + oz * oz)
        n0, n1, n2 = 0.0, 0.0, 0.0
        if out_dist <= 0.0:
            axis = 0
            best = half[0] - abs(loc[0])
            for k in range(1, 3):
                g = half[k] - abs(loc[k])
                if g < best:
                    best, axis = g, k
            sign = 1.0 if loc[axis] >= 0.0 else -1.0
            if axis == 0:
                n0 = sign
            elif axis == 1:
                n1 = sign
            else:
                n2 = sign
            depth = best + thickness
        else:
            d = max(out_dist, 1e-30)
            n0, n1, n2 = ox / d, oy / d, oz / d
            depth = thickness - out_dist
        if not depth > 0.0:
            continue
        nx = (n0 * R[0, 0] + n1 * R[0, 1]) + n2 * R[0, 2]
        ny = (n0 * R[1, 0] + n1 * R[1, 1]) + n2 * R[1, 2]
        nz = (n0 * R[2, 0] + n1 * R[2, 1]) + n2 * R[2, 2]
        px, py, pz = x[p, 0] + depth * nx, x[p, 1] + depth * ny, x[p, 2] + depth * nz
        rx, ry, rz = px - c[0], py - c[1], pz - c[2]
        for k in range(3):
            loc[k] = rx * R[0, k] + ry * R[1, k] + rz * R[2, k]
        cx = c_prev[0] + ((loc[0] * R_prev[0, 0] + loc[1] * R_prev[0, 1]) + loc[2] * R_prev[0, 2])
        cy = c_prev[1] + ((loc[0] * R_prev[1, 0] + loc[1] * R_prev[1, 1]) + loc[2] * R_prev[1, 2])
        cz = c_prev[2] + ((loc[0] * R_prev[2, 0] + loc[1] * R_prev[2, 1]) + loc[2] * R_prev[2, 2])
        mx, my, mz = (px - xp[p, 0]) - (px - cx), (py - xp[p, 1]) - (py - cy), (pz - xp[p, 2]) - (pz - cz)
        _friction(x, p, px, py, pz, mx, my, mz, nx, ny, nz, depth, mu)


@njit(cache=True, parallel=True)
def frame(x, v, inv_mass, pinned, cons, rest_length, alpha_tilde, offsets, cap_r, box_half,
          pins_seq, caps_seq, boxc_seq, boxR_seq, dt, damp, gravity, iterations, thickness, mu):
    """Advance every pose of the batch by one frame of ``pins_seq.shape[0] - 1`` substeps.

    x, v (B, N, 3) float64 in place; ``*_seq`` hold the kinematic state at the S+1 substep
    boundaries: pins (S+1, B, Np, 3), capsules (S+1, B, Cc, 2, 3), box centres
    (S+1, B, Cb, 3), box rotations (S+1, B, Cb, 3, 3).
    """
    n_sub = pins_seq.shape[0] - 1
    for b in prange(x.shape[0]):
        xp = np.empty_like(x[b])
        lam = np.empty(cons.shape[0])
        for s in range(n_sub):
            _substep(x[b], v[b], xp, lam, inv_mass, pinned, cons, rest_length, alpha_tilde, offsets,
                     cap_r, box_half, pins_seq[s + 1, b], caps_seq[s, b], caps_seq[s + 1, b],
                     boxc_seq[s, b], boxR_seq[s, b], boxc_seq[s + 1, b], boxR_seq[s + 1, b],
                     dt, damp, gravity[0], gravity[1], gravity[2], iterations, thickness, mu)


@njit(cache=True, nogil=True)
def push_out(points, radii, box_half, capsules, box_centers, box_rot, thickness):
    """The frictionless push-out of ``colliders.push_out``: points (B, N, 3) in place, off
    every posed capsule (B, Cc, 2, 3) and box (centres (B, Cb, 3), rotations (B, Cb, 3, 3)),
    capsules first, each in order. The collisions are the solver's own (frictionless: the
    friction terms move a point by exact zeros), so the bits are numpy's.

    Serial and ``nogil``: the bake's kinematics call it from its thread pool, one chunk of
    poses per thread. In numpy this push-out was 83 % of the kinematics (163 of 197 ms a
    frame of 17 x 256 production poses on one dev-VM thread), and the GPU bake waited on it.
    """
    n = points.shape[1]
    free = np.ones(n)
    for b in range(points.shape[0]):
        x = points[b]
        before = x.copy()
        for k in range(radii.shape[0]):
            _collide_capsule(x, before, free, capsules[b, k], capsules[b, k], radii[k], thickness, 0.0)
        for k in range(box_half.shape[0]):
            _collide_box(x, before, free, box_centers[b, k], box_rot[b, k], box_centers[b, k], box_rot[b, k],
                         box_half[k], thickness, 0.0)


@njit(cache=True, inline="always")
def _nan_min(a, b):
    """np.minimum's scalar: NaN if either is (Python's min keeps ``a`` against a NaN ``b``)."""
    return b if b < a or b != b else a


@njit(cache=True, nogil=True, error_model="numpy")
def signed_distance(points, radii, box_half, capsules, box_centers, box_rot, out):
    """``colliders.signed_distance`` compiled: out (B, N) = the signed distance of points
    (B, N, 3) to the union of the posed capsules (B, Cc, 2, 3) and boxes (centres (B, Cb, 3),
    rotations (B, Cb, 3, 3), columns the box's axes) [m]; the same operations in numpy's order,
    so its bits. Serial and ``nogil``: the bake's target tasks call it from their pool, where
    numpy's per-collider passes over the points held the GIL."""
    for b in range(points.shape[0]):
        for n in range(points.shape[1]):
            px, py, pz = points[b, n, 0], points[b, n, 1], points[b, n, 2]
            best = np.inf
            for c in range(radii.shape[0]):
                ax, ay, az = capsules[b, c, 0, 0], capsules[b, c, 0, 1], capsules[b, c, 0, 2]
                abx, aby, abz = capsules[b, c, 1, 0] - ax, capsules[b, c, 1, 1] - ay, capsules[b, c, 1, 2] - az
                num = ((px - ax) * abx + (py - ay) * aby) + (pz - az) * abz
                den = max((abx * abx + aby * aby) + abz * abz, 1e-30)
                s = min(max(num / den, 0.0), 1.0)
                qx, qy, qz = px - (ax + s * abx), py - (ay + s * aby), pz - (az + s * abz)
                best = _nan_min(best, np.sqrt((qx * qx + qy * qy) + qz * qz) - radii[c])
            for k in range(box_half.shape[0]):
                dx, dy, dz = px - box_centers[b, k, 0], py - box_centers[b, k, 1], pz - box_centers[b, k, 2]
                R = box_rot[b, k]
                q0 = abs((R[0, 0] * dx + R[1, 0] * dy) + R[2, 0] * dz) - box_half[k, 0]
                q1 = abs((R[0, 1] * dx + R[1, 1] * dy) + R[2, 1] * dz) - box_half[k, 1]
                q2 = abs((R[0, 2] * dx + R[1, 2] * dy) + R[2, 2] * dz) - box_half[k, 2]
                o0, o1, o2 = max(q0, 0.0), max(q1, 0.0), max(q2, 0.0)
                outside = np.sqrt((o0 * o0 + o1 * o1) + o2 * o2)
                best = _nan_min(best, outside + min(max(max(q0, q1), q2), 0.0))
            out[b, n] = best
