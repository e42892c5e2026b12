"""The bake's compiled host kinematics (kernels/numba_kinematics.py) against the numpy path
(AssetSetup._kinematics_flat), on random poses of every default asset (capsules only, a
back plate and a flak jacket: boxes), outputs poisoned first."""

import numpy as np
import pytest
from conftest import tiny_config

from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import sample_poses

numba_kinematics = pytest.importorskip("swishbench.kernels.numba_kinematics")

# Positions are O(1) m: a few float64 ulps of the blend's sums (numpy's matmul runs them
# through BLAS, the kernel in joint order).
POSITION_TOL = 1e-12  # m
ROTATION_TOL = 1e-10  # box rotations: the SVD of nearly equal blended matrices


@pytest.fixture(scope="module", params=["default_body", "default_backplate", "default_flak"])
def setup(request):
    return AssetSetup.build(tiny_config(bake={"assets": [request.param]}), request.param)


@pytest.mark.parametrize("poses", [1, 7, 300])
def test_compiled_kinematics_match_numpy(setup, poses):
    rng = np.random.default_rng(poses)
    angles = sample_poses(setup.config.poses, setup.limits).angles
    angles = angles[rng.integers(0, len(angles), poses)] * rng.uniform(0.2, 1.0, (poses, 1, 1))
    want = setup._kinematics_flat(angles)
    got = setup._kinematics_compiled(numba_kinematics, angles)
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key].shape == value.shape, key
        assert np.isfinite(got[key]).all(), f"{key}: not finite (unwritten?)"
        tol = ROTATION_TOL if key == "box_rot" else POSITION_TOL
        err = np.abs(got[key] - value).max() if value.size else 0.0
        assert err <= tol, f"{key}: |compiled - numpy| {err:.3g} > {tol:.3g} [{setup.name}, {poses} poses]"
    if len(setup.colliders.box_half):
        assert want["box_rot"].size and np.abs(want["box_rot"]).max() > 0.5


def test_compiled_outputs_are_written_everywhere(setup, monkeypatch):
    """Every element of every output is written (the kernel's buffers come from np.empty:
    poisoned here through np.empty itself)."""
    real_empty = np.empty

    def poisoned(shape, *args, **kwargs):
        out = real_empty(shape, *args, **kwargs)
        out.fill(np.nan)
        return out

    angles = sample_poses(setup.config.poses, setup.limits).angles[:5]
    monkeypatch.setattr(np, "empty", poisoned)
    got = setup._kinematics_compiled(numba_kinematics, angles)
    monkeypatch.setattr(np, "empty", real_empty)
    for key, value in got.items():
        assert np.isfinite(value).all(), key


def test_a_pose_does_not_depend_on_its_batch(setup):
    """The (S, B) kinematics of the protocol: each pose's bits are those it has alone."""
    angles = sample_poses(setup.config.poses, setup.limits).angles[:6]
    frac = np.linspace(0.0, 1.0, 5)
    batch = setup.kinematics(frac[:, None, None, None] * angles[None])
    alone = setup.kinematics(frac[:, None, None, None] * angles[None, 4:5])
    for key in batch:
        np.testing.assert_array_equal(batch[key][:, 4:5], alone[key], err_msg=key)
