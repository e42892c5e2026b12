"""The spine rig: a pelvis root and four spine joints, posed by twist and side bend.

Frames: y is up, the character faces +z, x points to its left. A spine joint's local
rotation is ``q = q_side(side) * q_twist(twist)``: twist turns about the bone's own y axis,
side bend about the forward z axis. Forward/backward bend (about x) is not allowed, as in
Swish. Quaternions are (w, x, y, z) and unit. Lengths are metres, angles radians unless a
name ends in ``_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swishbench.errors import PoseError

SPINE_JOINTS = ("spine_0", "spine_1", "spine_2", "spine_3")
JOINT_NAMES = ("pelvis",) + SPINE_JOINTS  # index 0 is the fixed root
N_SPINE = len(SPINE_JOINTS)
DOF_NAMES = ("twist", "side")


# ----------------------------------------------------------------------------- quaternions
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) for rotations by ``angle`` (...) about the unit ``axis`` (3,)."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    out = np.zeros(half.shape + (4,))
    out[..., 0] = np.cos(half)
    out[..., 1:] = np.sin(half)[..., None] * np.asarray(axis, dtype=np.float64)
    return out


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def angles_to_quats(angles: np.ndarray) -> np.ndarray:
    """Spine-joint quaternions (..., 4, 4) from (twist, side) angles (..., 4, 2) [rad]."""
    twist = quat_axis_angle(np.array([0.0, 1.0, 0.0]), angles[..., 0])
    side = quat_axis_angle(np.array([0.0, 0.0, 1.0]), angles[..., 1])
    return quat_mul(side, twist)


def quats_to_angles(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`angles_to_quats` for rotations with no forward bend: (..., 4, 2)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    # q_side(s) q_twist(t) = (cs ct, -ss st, cs st, ss ct), c and s of the half angles,
    # so y/w = tan(t/2) and z/w = tan(s/2) for angles inside (-pi, pi).
    twist = 2.0 * np.arctan2(y, w)
    side = 2.0 * np.arctan2(z, w)
    return np.stack([_wrap(twist), _wrap(side)], axis=-1)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# ----------------------------------------------------------------------------- skeleton
@dataclass(frozen=True)
class JointLimits:
    """Per spine joint, (min, max) of twist and side bend [rad]; shape (4, 2, 2)."""

    bounds: np.ndarray

    @classmethod
    def from_degrees(cls, twist_deg, side_deg) -> "JointLimits":
        """``twist_deg``/``side_deg``: a (min, max) pair for all joints, or one pair per joint."""
        tw = np.broadcast_to(np.asarray(twist_deg, dtype=np.float64), (N_SPINE, 2))
        sd = np.broadcast_to(np.asarray(side_deg, dtype=np.float64), (N_SPINE, 2))
        bounds = np.radians(np.stack([tw, sd], axis=1))
        if np.any(bounds[..., 0] > bounds[..., 1]):
            raise PoseError("joint limits: each (min, max) pair needs min <= max")
        return cls(bounds)

    @property
    def low(self) -> np.ndarray:
        return self.bounds[..., 0]

    @property
    def high(self) -> np.ndarray:
        return self.bounds[..., 1]

    def check(self, angles: np.ndarray, source: str = "poses", tol: float = 1e-9) -> None:
        """Raise :class:`PoseError` naming pose, joint, DOF and limit if any angle is outside."""
        angles = np.asarray(angles, dtype=np.float64)
        if angles.ndim != 3 or angles.shape[1:] != (N_SPINE, 2):
            raise PoseError(f"{source}: pose angles must have shape (P, 4, 2), got {angles.shape}")
        bad = ~np.isfinite(angles)
        if bad.any():
            p, j, d = np.argwhere(bad)[0]
            raise PoseError(
                f"{source}: pose {p}, joint {SPINE_JOINTS[j]} {DOF_NAMES[d]} is not finite "
                f"({angles[p, j, d]})"
            )
        below = angles < self.low - tol
        above = angles > self.high + tol
        for mask, word in ((below, "below"), (above, "above")):
            if mask.any():
                p, j, d = np.argwhere(mask)[0]
                lo, hi = np.degrees(self.bounds[j, d])
                raise PoseError(
                    f"{source}: pose {p}, joint {SPINE_JOINTS[j]} {DOF_NAMES[d]} = "
                    f"{np.degrees(angles[p, j, d]):.3f} deg is {word} its limit "
                    f"[{lo:.3f}, {hi:.3f}] deg"
                )


@dataclass(frozen=True)
class Skeleton:
    """Pelvis root plus a chain of spine joints stacked along +y.

    ``joint_heights`` (5,) are the rest heights [m] of pelvis, spine_0..spine_3; ``top``
    is the height of the chest top (end of the spine_3 bone).
    """

    joint_heights: np.ndarray
    top: float

    @property
    def rest_positions(self) -> np.ndarray:
        """(5, 3) rest positions of the joints [m]."""
        p = np.zeros((len(JOINT_NAMES), 3))
        p[:, 1] = self.joint_heights
        return p

    def world_transforms(self, spine_quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics.

        spine_quats (..., 4, 4) local rotations of the spine joints. Returns world rotations
        (..., 5, 3, 3) and translations (..., 5, 3) of the *skinning* transforms, i.e. the
        maps from rest space to posed space of each joint (pelvis is the identity).
        """
        batch = spine_quats.shape[:-2]
        rest = self.rest_positions
        R = np.empty(batch + (len(JOINT_NAMES), 3, 3))
        t = np.empty(batch + (len(JOINT_NAMES), 3))
        R[..., 0, :, :] = np.eye(3)
        t[..., 0, :] = 0.0
        local = quat_to_matrix(spine_quats)
        world_pos = rest[0]
        world_rot = np.broadcast_to(np.eye(3), batch + (3, 3))
        for j in range(1, len(JOINT_NAMES)):
            # Joint position follows its parent's rotation; its own rotation applies below it.
            world_pos = world_pos + np.einsum("...ab,b->...a", world_rot, rest[j] - rest[j - 1])
            world_rot = np.einsum("...ab,...bc->...ac", world_rot, local[..., j - 1, :, :])
            R[..., j, :, :] = world_rot
            t[..., j, :] = world_pos - np.einsum("...ab,b->...a", world_rot, rest[j])
        return R, t


def skin_weights(heights: np.ndarray, skeleton: Skeleton, sharpness: float = 1.0) -> np.ndarray:
    """Smooth linear-blend-skinning weights (N, 5) over pelvis and spine joints.

    A point at height y is weighted by a Gaussian of its distance to the centre of each
    bone (pelvis bone: below spine_0; bone k: from joint k to joint k+1 or the chest top),
    with a width of one bone length / ``sharpness``; weights sum to 1.
    """
    h = np.append(skeleton.joint_heights, skeleton.top)
    lengths = np.diff(h)
    centres = h[:-1] + 0.5 * lengths
    centres[0] = h[1] - 0.5 * lengths[1]  # pelvis "bone" sits just below spine_0
    sigma = np.mean(lengths[1:]) / sharpness
    # Beyond the first and last bone centres the weights stay those of the centre, so they
    # are continuous everywhere.
    y = np.clip(np.asarray(heights, dtype=np.float64), centres[0], centres[-1])
    d = (y[:, None] - centres[None, :]) / sigma
    w = np.exp(-0.5 * d * d)
    return w / w.sum(axis=1, keepdims=True)


def blend_transforms(weights: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex blended skinning matrices: A (..., N, 3, 3) and b (..., N, 3).

    weights (N, J); R (..., J, 3, 3); t (..., J, 3). A skinned point is ``A x + b``.
    One (N, J) @ (J, 9) product per pose (matmul broadcasts over the poses, so a pose's
    result does not depend on the batch; 8x faster than einsum for the bake's kinematics).
    """
    lead, joints = R.shape[:-3], R.shape[-3]
    A = np.matmul(weights, R.reshape(lead + (joints, 9))).reshape(lead + (len(weights), 3, 3))
    b = np.matmul(weights, t)
    return A, b


def skin(points: np.ndarray, weights: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Linear blend skinning of rest points (N, 3) -> (..., N, 3)."""
    A, b = blend_transforms(weights, R, t)
    return A[..., 0] * points[:, 0:1] + A[..., 1] * points[:, 1:2] + A[..., 2] * points[:, 2:3] + b


def unskin(posed: np.ndarray, weights: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Invert linear blend skinning per vertex: rest-frame points (..., N, 3)."""
    A, b = blend_transforms(weights, R, t)
    return np.linalg.solve(A, (posed - b)[..., None])[..., 0]


def sinusoid_animations(limits: JointLimits, count: int, t: np.ndarray, band: tuple[float, float],
                        rng: np.random.Generator) -> np.ndarray:
    """Smooth random trajectories inside the limits at the instants ``t`` (count, len(t), 4, 2).

    Each DOF is a sum of three sinusoids of random frequency in ``band`` (per unit of ``t``)
    and phase, mapped into its limit interval through tanh, so trajectories are smooth and
    never leave the limits.
    """
    freq = rng.uniform(band[0], band[1], size=(count, N_SPINE, 2, 3))
    phase = rng.uniform(0.0, 2 * np.pi, size=(count, N_SPINE, 2, 3))
    amp = rng.uniform(0.3, 1.0, size=(count, N_SPINE, 2, 3))
    wave = np.sum(amp[:, None] * np.sin(2 * np.pi * freq[:, None] * t[None, :, None, None, None] + phase[:, None]), -1)
    unit = np.tanh(1.2 * wave / np.sqrt(3.0))  # in (-1, 1)
    mid, half = 0.5 * (limits.high + limits.low), 0.5 * (limits.high - limits.low)
    return mid + half * unit


def learning_animations(limits: JointLimits, count: int, frames: int, rng: np.random.Generator) -> np.ndarray:
    """Smooth random trajectories inside the limits, sampled at ``frames`` instants each
    (count x frames, 4, 2): :func:`sinusoid_animations` at 0.2 to 1.5 cycles over the animation."""
    if count == 0:
        return np.zeros((0, N_SPINE, 2))
    return sinusoid_animations(limits, count, np.linspace(0.0, 1.0, frames), (0.2, 1.5), rng).reshape(
        count * frames, N_SPINE, 2)
