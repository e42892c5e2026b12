"""The bake's host kinematics in numba (CPU, serial, ``nogil``, cached): one compiled pass
over a chunk of poses instead of numpy's many small operations, which hold the GIL.

For each pose (``AssetSetup.kinematics``: every substep of every pose of a batch, 17 x 256
a frame of the production preset): the spine's quaternions from (twist, side) angles,
forward kinematics of the 5-joint chain (``rig.Skeleton.world_transforms``), then linear
blend skinning of the pinned particles, the capsule end points and the box centres
(``rig.skin``), and the blended matrices at the box centres (their rotation is the
polar factor, which the caller takes with numpy's SVD); then the caller pushes the pins
out of the colliders with ``numba_xpbd.push_out``. The caller runs chunks of poses on its
thread pool: serial ``nogil`` kernels are safe to call from many threads under any numba
threading layer (two parallel kernels at once are not under ``workqueue``, and a CPU bake
runs the kinematics on a thread beside the parallel solver), and they compile faster.

Why: a GPU bake's solver waits for these each frame. On the H100 machine's 16 cores
(2026-12-21) the numpy version took 91 ms a transition frame against the solver's 8.6 ms,
and the production bake waited 21.7 of its 36.9 s for it: its small numpy operations
hold the GIL for most of their time, so the thread pool did not scale.

Numerics: quaternions, forward kinematics and the skinning's sums run in numpy's order
(the skinning's blend in (J)-order, where numpy's matmul calls BLAS): within a few ulps
of the numpy path, which stays the reference (tests/test_kinematics.py).
"""

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _quat(twist, side):
    """q_side(side) * q_twist(twist) as (w, x, y, z) (rig.angles_to_quats)."""
    ht, hs = 0.5 * twist, 0.5 * side
    tw, ty = np.cos(ht), np.sin(ht)
    sw, sz = np.cos(hs), np.sin(hs)
    # quat_mul(a = (sw, 0, 0, sz), b = (tw, 0, ty, 0)), every term kept as numpy writes it
    aw, ax, ay, az = sw, 0.0, 0.0, sz
    bw, bx, by, bz = tw, 0.0, ty, 0.0
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@njit(cache=True)
def _transforms(angles, heights, R, t):
    """Skinning transforms R (5, 3, 3), t (5, 3) of one pose's angles (4, 2): R[j] is joint
    j's world rotation, built on its parent's R[j - 1]."""
    # Element loops, not ``R[0] = np.eye(3)``: a whole-array assignment compiles numba's
    # shape-mismatch message (string formatting), ~3 s of this module's first compile on the
    # dev VM, for an error that cannot happen here.
    local = np.empty((3, 3))
    pos = np.zeros(3)
    pos[1] = heights[0]
    for a in range(3):
        for c in range(3):
            R[0, a, c] = 1.0 if a == c else 0.0
        t[0, a] = 0.0
    for j in range(1, 5):
        w, x, y, z = _quat(angles[j - 1, 0], angles[j - 1, 1])
        local[0, 0], local[0, 1], local[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        local[1, 0], local[1, 1], local[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        local[2, 0], local[2, 1], local[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        # The joint follows its parent's rotation; its own rotation applies below it.
        parent, rot = R[j - 1], R[j]
        d = heights[j] - heights[j - 1]
        for a in range(3):
            pos[a] = pos[a] + ((parent[a, 0] * 0.0 + parent[a, 1] * d) + parent[a, 2] * 0.0)
        for a in range(3):
            for c in range(3):
                rot[a, c] = (parent[a, 0] * local[0, c] + parent[a, 1] * local[1, c]) + parent[a, 2] * local[2, c]
        h = heights[j]
        for a in range(3):
            t[j, a] = pos[a] - ((rot[a, 0] * 0.0 + rot[a, 1] * h) + rot[a, 2] * 0.0)


@njit(cache=True, inline="always")
def _skin_points(rest, weights, R9, t, out, blended):
    """out[n] = A_n rest[n] + b_n with A_n = sum_j w_nj R_j (R9: the R_j as rows of 9),
    b_n = sum_j w_nj t_j; the blended A_n also go to ``blended`` when it has rows."""
    A = np.empty(9)
    b = np.empty(3)
    for n in range(rest.shape[0]):
        for k in range(9):
            A[k] = weights[n, 0] * R9[0, k]
        for c in range(3):
            b[c] = weights[n, 0] * t[0, c]
        for j in range(1, weights.shape[1]):
            w = weights[n, j]
            for k in range(9):
                A[k] = A[k] + w * R9[j, k]
            for c in range(3):
                b[c] = b[c] + w * t[j, c]
        for c in range(3):
            out[n, c] = ((A[3 * c] * rest[n, 0] + A[3 * c + 1] * rest[n, 1]) + A[3 * c + 2] * rest[n, 2]) + b[c]
        if blended.shape[0]:
            for k in range(9):
                blended[n, k // 3, k % 3] = A[k]


@njit(cache=True, nogil=True)
def pose_kinematics(angles, heights, pin_rest, pin_w, cap_rest, cap_w, box_rest, box_w,
                    pins, caps, box_centers, box_blend):
    """Per pose of angles (P, 4, 2) [rad]: pins (P, Np, 3), capsule end points (P, 2 Cc, 3),
    box centres (P, Cb, 3) and the blended skinning matrices at the box centres
    (P, Cb, 3, 3), written in place."""
    R = np.empty((5, 3, 3))
    t = np.empty((5, 3))
    for p in range(angles.shape[0]):
        _transforms(angles[p], heights, R, t)
        R9 = R.reshape((5, 9))
        _skin_points(pin_rest, pin_w, R9, t, pins[p], box_blend[p, :0])
        _skin_points(cap_rest, cap_w, R9, t, caps[p], box_blend[p, :0])
        _skin_points(box_rest, box_w, R9, t, box_centers[p], box_blend[p])
