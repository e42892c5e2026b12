import numpy as np
import pytest

from swishbench.errors import PoseError
from swishbench.rig import (
    JointLimits, Skeleton, angles_to_quats, quat_to_matrix, quats_to_angles, skin, skin_weights, unskin,
)

SKELETON = Skeleton(np.array([1.0, 1.08, 1.16, 1.24, 1.32]), 1.45)


def random_angles(rng, n, limit_deg=20.0):
    return np.radians(rng.uniform(-limit_deg, limit_deg, size=(n, 4, 2)))


def test_quaternions_are_unit_and_invert_to_angles():
    rng = np.random.default_rng(1)
    angles = random_angles(rng, 50)
    q = angles_to_quats(angles)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quats_to_angles(q), angles, atol=1e-12)


def test_no_forward_bend():
    """Twist and side bend never rotate the bone's up axis towards +-z (forward/back)."""
    rng = np.random.default_rng(2)
    R = quat_to_matrix(angles_to_quats(random_angles(rng, 100, 40.0)))
    up = R[..., :, 1]  # image of +y
    np.testing.assert_allclose(up[..., 2], 0.0, atol=1e-12)


def test_forward_kinematics_neutral_is_identity_and_chain_keeps_lengths():
    rng = np.random.default_rng(3)
    R, t = SKELETON.world_transforms(angles_to_quats(np.zeros((1, 4, 2))))
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), R.shape), atol=1e-15)
    np.testing.assert_allclose(t, 0.0, atol=1e-15)
    R, t = SKELETON.world_transforms(angles_to_quats(random_angles(rng, 10)))
    joints = np.einsum("njab,jb->nja", R, SKELETON.rest_positions) + t
    rest_len = np.diff(SKELETON.joint_heights)
    np.testing.assert_allclose(np.linalg.norm(np.diff(joints, axis=1), axis=-1), np.broadcast_to(rest_len, (10, 4)), atol=1e-12)


def test_skin_weights_smooth_and_normalised():
    y = np.linspace(0.9, 1.5, 601)
    w = skin_weights(y, SKELETON)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    assert (w >= 0).all()
    assert np.abs(np.diff(w, axis=0)).max() < 0.05  # no jumps along the height


def test_unskin_inverts_skin():
    rng = np.random.default_rng(4)
    pts = rng.uniform([-0.2, 0.95, -0.2], [0.2, 1.4, 0.2], size=(200, 3))
    w = skin_weights(pts[:, 1], SKELETON)
    R, t = SKELETON.world_transforms(angles_to_quats(random_angles(rng, 6)))
    posed = skin(pts, w, R, t)
    np.testing.assert_allclose(unskin(posed, w, R, t), np.broadcast_to(pts, posed.shape), atol=1e-12)


def test_limits_name_pose_joint_and_range():
    limits = JointLimits.from_degrees((-10, 10), (-5, 5))
    angles = np.zeros((3, 4, 2))
    angles[2, 1, 1] = np.radians(7.5)
    with pytest.raises(PoseError, match=r"pose 2, joint spine_1 side = 7.500 deg is above its limit \[-5.000, 5.000\]"):
        limits.check(angles)
    angles[2, 1, 1] = np.nan
    with pytest.raises(PoseError, match="pose 2, joint spine_1 side is not finite"):
        limits.check(angles)
    with pytest.raises(PoseError, match=r"shape \(P, 4, 2\)"):
        limits.check(np.zeros((3, 4)))
