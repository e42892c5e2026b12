"""The bake's kinematics posed by the warp cloth solver on its device (bind_kinematics,
pose_targets, step_blend) against the host path (AssetSetup.kinematics: numba, whose
reference is numpy), and the protocol run both ways.

SWISHBENCH_DEVICES=cuda runs the same cases on the GPU, where device kinematics are the
bake's default. The device's sin, cos and SVD round differently from the host's: the
bounds are per precision (float64: 1e-12 m and 1e-12 for rotation entries; float32:
2e-6 m, 2e-6), and the protocol's positions after a whole bake protocol within the
solver's own bound for the precision.
"""

import os

import numpy as np
import pytest

pytest.importorskip("warp")

from swishbench.pipeline.bake.asset import AssetSetup  # noqa: E402
from swishbench.pipeline.bake.simulate import run_protocol  # noqa: E402
from swishbench.rig import skin  # noqa: E402
from swishbench.testing.solver import SOLVER_TOL_M  # noqa: E402

from conftest import tiny_config  # noqa: E402

DEVICES = tuple(os.environ.get("SWISHBENCH_DEVICES", "cpu").split(","))
KINEMATICS_TOL = {"float64": 1e-12, "float32": 2e-6}
PROTOCOL_TOL_M = {"float64": SOLVER_TOL_M, "float32": 5e-4}  # float32: test_warp_backend's bound


def _solver(setup, device, precision, **options):
    from swishbench.backends.warp_backend import WarpClothSolver

    return WarpClothSolver(setup.model, device, precision=precision, **options)


def _poses(setup, batch, seed):
    lo, hi = setup.limits.bounds[..., 0], setup.limits.bounds[..., 1]
    return np.random.default_rng(seed).uniform(lo, hi, (batch, 4, 2))


@pytest.fixture(scope="module", params=["default_body", "default_backplate", "default_flak"])
def setup(request):
    return AssetSetup.build(tiny_config(), request.param)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("batch,seed", [(1, 0), (5, 1), (17, 2)])
def test_device_kinematics_match_the_host_path(setup, device, precision, batch, seed):
    angles = _poses(setup, batch, seed)
    solver = _solver(setup, device, precision, device_kinematics=True)
    assert solver.bind_kinematics(setup)
    x = np.repeat(setup.sim.rest[None], batch, axis=0).astype(np.float64)
    solver.begin(x, np.zeros_like(x))
    solver.pose_targets(angles)
    states = setup.config.solver.substeps + 1
    solver.step_blend(np.linspace(0.1, 0.9, states), 1.0)  # allocates; then poison and pose again
    for arr in solver._kin.values():
        arr.fill_(float("nan"))
    blend = np.random.default_rng(seed).uniform(0.0, 1.0, states)
    solver.step_blend(blend, 1.0)
    solver.end()
    want = setup.kinematics(blend[:, None, None, None] * angles[None])
    got = {k: a.numpy().astype(np.float64) for k, a in solver._kin.items()}
    tol = KINEMATICS_TOL[precision]
    for name, host in want.items():
        host = host.reshape(got[name].shape)
        assert np.isfinite(got[name]).all(), name
        assert np.abs(got[name] - host).max(initial=0.0) <= tol, name
    # The pins were pushed out of the colliders: skinning alone leaves some inside.
    R, t = setup.transforms(blend[:, None, None, None] * angles[None])
    pinned = setup.model.pinned
    skinned = skin(setup.sim.rest[pinned], setup.sim_weights[pinned], R, t)
    assert np.abs(want["pins"] - skinned).max() > 1e-4, "no pin needed a push-out: the case tests nothing"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_protocol_with_device_kinematics_matches_the_host_kinematics(setup, device, precision):
    angles = _poses(setup, 4, 7)
    clock = {}
    x_dev, v_dev = run_protocol(setup, _solver(setup, device, precision, device_kinematics=True), angles, clock)
    assert clock["kinematics_s"] == 0.0 and clock["steps_s"] > 0.0
    x_host, v_host = run_protocol(setup, _solver(setup, device, precision, device_kinematics=False), angles)
    tol = PROTOCOL_TOL_M[precision]
    assert np.abs(x_dev - x_host).max() <= tol
    assert np.abs(v_dev - v_host).max() / setup.config.solver.fps <= tol
    assert np.abs(x_host - setup.sim.rest).max() > 1e-2  # the poses moved the cloth


@pytest.mark.parametrize("device", DEVICES)
def test_device_kinematics_follow_a_new_batch_and_refuse_another_assets_rig(device):
    """A second batch of another size re-records the frame (and its CUDA graph) and equals a
    fresh solver's run; host-kinematics frames (the dynamic bake's) on the same solver, then
    device ones again, each equal a fresh solver's; a rig of another asset than the solver's
    cloth model is refused by name."""
    from swishbench.errors import SwishbenchError
    from swishbench.pipeline.bake.dynamic import run_trajectories

    a, b = (AssetSetup.build(tiny_config(), name) for name in ("default_body", "default_backplate"))
    fresh = lambda: _solver(a, device, "float64", device_kinematics=True)  # noqa: E731
    solver = fresh()
    assert run_protocol(a, solver, _poses(a, 3, 3))[0].shape[0] == 3
    second = run_protocol(a, solver, _poses(a, 2, 4))[0]
    np.testing.assert_array_equal(second, run_protocol(a, fresh(), _poses(a, 2, 4))[0])
    walk = np.linspace(_poses(a, 2, 5), _poses(a, 2, 6), 4, axis=1)  # (2 animations, 4 frames, 4, 2)
    host = run_trajectories(a, solver, walk)
    np.testing.assert_array_equal(host, run_trajectories(a, fresh(), walk))
    third = run_protocol(a, solver, _poses(a, 2, 4))[0]
    np.testing.assert_array_equal(third, second)
    with pytest.raises(SwishbenchError, match="default_backplate"):
        run_protocol(b, solver, _poses(b, 2, 5))


@pytest.mark.parametrize("device", DEVICES)  # on the GPU machine warp's CPU device may not compile
def test_device_kinematics_default_only_on_cuda_and_other_solvers_decline(device):
    from swishbench.backends import get_backend

    setup = AssetSetup.build(tiny_config(), "default_body")
    assert _solver(setup, device, "float64").bind_kinematics(setup) == device.startswith("cuda")
    assert not get_backend("numpy").cloth_solver(setup.model).bind_kinematics(setup)
