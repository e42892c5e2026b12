"""Dynamic ground truth (pipeline/bake/dynamic.py): animations played at the frame rate, the
cloth carrying its state from frame to frame, on the tiny asset with a settle long enough
for a true rest (the tiny config's 6 settle frames leave the cloth still sagging)."""

import numpy as np
import pytest
from conftest import tiny_config

from swishbench.backends import get_backend
from swishbench.errors import SwishbenchError
from swishbench.pipeline.bake import dynamic as dyn
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.simulate import run_protocol, targets

# numba runs the numpy reference's floating-point operations in the same order: the bake's
# per-pose bound (tests/test_bake.py) holds frame by frame.
TRAJECTORY_TOL_M = 1e-5


@pytest.fixture(scope="module")
def setup():
    return AssetSetup.build(tiny_config(protocol={"settle_frames": 60}), "default_body")


def _poses(setup, *fractions):
    lim = setup.limits
    return [lim.low + f * (lim.high - lim.low) for f in fractions]


def _ramp(a, b, frames):
    s = np.linspace(0.0, 1.0, frames)[:, None, None]
    return (a[None] + s * (b - a)[None])[None]


def test_animations_stay_within_the_limits_and_move_at_their_rates(setup):
    slow = dyn.dynamic_animations(setup.limits, 3, 120, 60.0, (0.2, 0.3), np.random.default_rng(0))
    fast = dyn.dynamic_animations(setup.limits, 3, 120, 60.0, (2.0, 3.0), np.random.default_rng(0))
    assert slow.shape == fast.shape == (3, 120, 4, 2)
    setup.limits.check(fast.reshape(-1, 4, 2), source="fast animations")
    ratio = np.abs(np.diff(fast, axis=1)).mean() / np.abs(np.diff(slow, axis=1)).mean()
    assert 4.0 < ratio < 20.0  # 10x the frequency: about 10x the speed (tanh saturation aside)
    with pytest.raises(SwishbenchError, match="hz"):
        dyn.dynamic_animations(setup.limits, 1, 10, 60.0, (2.0, 1.0), np.random.default_rng(0))


def test_a_held_pose_stays_where_the_protocol_settled_it(setup):
    solver = get_backend("numba").cloth_solver(setup.model)
    (b,) = _poses(setup, 0.8)
    x = dyn.run_trajectories(setup, solver, np.repeat(b[None, None], 30, axis=1))
    settled, _ = run_protocol(setup, solver, b[None])
    np.testing.assert_array_equal(x[0, 0], settled[0])  # frame 0 is the bake's own state
    assert np.abs(x[0] - x[0, :1]).max() < 5e-5  # at rest: no frame moves it by 0.05 mm


def test_faster_motion_lags_further_behind_the_quasi_static_state(setup):
    solver = get_backend("numba").cloth_solver(setup.model)
    a, b = _poses(setup, 0.2, 0.8)
    settled, _ = run_protocol(setup, solver, b[None])

    def lag_mm(frames):
        x = dyn.run_trajectories(setup, solver, _ramp(a, b, frames))
        return 1e3 * np.sqrt(np.mean(np.sum((x[0, -1] - settled[0]) ** 2, axis=-1)))

    fast, slow = lag_mm(3), lag_mm(40)
    assert fast > 5.0 * slow and fast > 10.0, (fast, slow)


def test_numba_plays_a_trajectory_as_the_numpy_reference(setup):
    anim = dyn.dynamic_animations(setup.limits, 2, 5, 60.0, (1.0, 2.0), np.random.default_rng(3))
    want = dyn.run_trajectories(setup, get_backend("numpy").cloth_solver(setup.model), anim)
    got = dyn.run_trajectories(setup, get_backend("numba").cloth_solver(setup.model), anim)
    per_frame = np.abs(got - want).max(axis=(2, 3))
    assert np.isfinite(got).all() and (per_frame <= TRAJECTORY_TOL_M).all(), per_frame
    assert np.abs(want[:, -1] - want[:, 0]).max() > 1e-3  # the frames really move


def test_offsets_are_the_bakes_definition_frame_by_frame(setup):
    anim = dyn.dynamic_animations(setup.limits, 2, 3, 60.0, (1.0, 2.0), np.random.default_rng(4))
    x = dyn.run_trajectories(setup, get_backend("numba").cloth_solver(setup.model), anim)
    offsets = dyn.trajectory_offsets(setup, anim, x)
    assert offsets.shape == (2, 3, len(setup.game.rest), 3)
    for f in range(3):
        want = targets(setup, anim[:, f], x[:, f], np.zeros_like(x[:, f]), "numpy").offsets
        np.testing.assert_allclose(offsets[:, f], want, atol=1e-6)  # the bake stores float32


def test_bad_animations_are_refused_by_shape_and_limits(setup):
    solver = get_backend("numba").cloth_solver(setup.model)
    with pytest.raises(SwishbenchError, match=r"\(A, T >= 1, 4, 2\)"):
        dyn.run_trajectories(setup, solver, np.zeros((2, 4, 2)))
    wild = np.full((1, 2, 4, 2), 10.0)  # radians, far outside any joint limit
    with pytest.raises(Exception, match="dynamic animations"):
        dyn.run_trajectories(setup, solver, wild)
