"""XPBD solver: a pinned hanging cloth, numba against the numpy reference, colouring."""

import numpy as np
import pytest

from swishbench.backends import get_backend
from swishbench.config import SolverConfig
from swishbench.pipeline.bake.cloth import build_cloth_model
from swishbench.pipeline.bake.colliders import RestColliders
from swishbench.errors import SwishbenchError
from swishbench.testing.solver import (SOLVER_TOL_M, check_cloth_step, collider_case, run_frames, sheet, solver_backends,
                                       static_kinematics)

# Stated bound: a 0.3 m cloth hanging under gravity, 16 substeps of 1/960 s, 1 iteration,
# compliance 1e-7 m/N, stretches its edges by at most 3 % once settled.
MAX_STRETCH = 0.03


def test_constraint_colouring_is_valid():
    sim, colliders = sheet()
    model = build_cloth_model(sim, colliders, SolverConfig())
    for k in range(model.n_colours):
        rows = model.constraints[model.colour_offsets[k]:model.colour_offsets[k + 1]]
        assert len(np.unique(rows)) == rows.size, f"colour {k} has constraints sharing a particle"
    assert model.colour_offsets[-1] == len(model.constraints)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_pinned_cloth_hangs_and_settles(backend):
    sim, colliders = sheet()
    model = build_cloth_model(sim, colliders, SolverConfig(damping=4.0))
    solver = get_backend(backend).cloth_solver(model)
    x = np.repeat(model.rest[None], 2, axis=0)
    v = np.zeros_like(x)
    x[1] += np.random.default_rng(0).normal(0, 1e-3, x[1].shape) * (model.inv_mass > 0)[:, None]
    kin = static_kinematics(model, 2)
    speeds = []
    for _ in range(240):  # 4 s
        before = x.copy()
        solver.frame(x, v, kin, 4.0)
        speeds.append(np.abs(x - before).max() * model.settings.fps)
    assert speeds[-1] < 5e-3, f"still moving at {speeds[-1]:.4f} m/s after 4 s"
    i, j = model.constraints[:, 0], model.constraints[:, 1]
    stretch_rows = model.compliance == model.settings.stretch_compliance
    strain = np.linalg.norm(x[:, i] - x[:, j], axis=-1) / model.rest_length - 1.0
    assert strain[:, stretch_rows].max() < MAX_STRETCH
    assert np.all(x[:, model.pinned] == model.rest[model.pinned])  # attached particles stay
    assert (x[:, :, 1] <= model.rest[:, 1] + 1e-9).all()  # nothing rises above its rest height


@pytest.mark.parametrize("backend", [b for b in solver_backends() if b != "numpy"])
def test_solver_step_matches_numpy_with_colliders(backend):
    """Every registered solver step (built-in or plugin), the same result per pose as the
    numpy reference, with contacts and friction (swishbench.testing.solver)."""
    from swishbench.backends.registry import probe

    if not probe(backend).available:
        pytest.skip(f"{backend} unavailable: {probe(backend).reason}")
    assert check_cloth_step(backend) <= SOLVER_TOL_M


@pytest.mark.parametrize("iterations", [1, 2])
@pytest.mark.parametrize("groups", ["one short group", "a full group and a short one"])
def test_numba_kernels_are_the_reference_and_each_others_bits(groups, iterations):
    """The numba solver's two kernels, poses as SIMD lanes and one pose per thread, on the
    collider case: each within SOLVER_TOL_M of numpy per pose, and the same bits as each
    other; one Gauss-Seidel sweep (the lanes keep no lambdas) and two; a batch that pads its
    last group."""
    pytest.importorskip("numba")
    from swishbench.backends.numba_backend import NumbaClothSolver
    from swishbench.kernels.numba_xpbd_lanes import LANES

    batch = 3 if groups == "one short group" else LANES + 3
    model, kin, x0 = collider_case(batch=batch, seed=batch + iterations, iterations=iterations)
    want_x, want_v = run_frames(get_backend("numpy").cloth_solver(model), kin, x0)
    got = {k: run_frames(NumbaClothSolver(model, kernel=k), kin, x0) for k in ("lanes", "serial")}
    for kernel, (x, v) in got.items():
        assert np.isfinite(x).all() and np.isfinite(v).all(), kernel
        assert np.abs(x - want_x).max() <= SOLVER_TOL_M, f"{kernel}: positions differ from numpy's"
        assert np.abs(v - want_v).max() * model.dt <= SOLVER_TOL_M, f"{kernel}: velocities differ from numpy's"
    np.testing.assert_array_equal(got["lanes"][0], got["serial"][0])
    np.testing.assert_array_equal(got["lanes"][1], got["serial"][1])
    assert np.abs(want_x - x0).max() > 1e-3


def test_numba_solver_takes_the_lanes_where_a_batch_fills_the_threads():
    numba = pytest.importorskip("numba")
    from swishbench.backends.numba_backend import NumbaClothSolver
    from swishbench.kernels.numba_xpbd_lanes import LANES

    model = collider_case()[0]
    solver = NumbaClothSolver(model)
    threads = numba.get_num_threads()
    assert solver.kernel_for(LANES * threads) == "lanes"
    if threads > 1:
        assert solver.kernel_for(1) == "serial"
    assert NumbaClothSolver(model, kernel="serial").kernel_for(LANES * threads) == "serial"
    with pytest.raises(SwishbenchError, match="kernel must be one of auto, lanes, serial, got 'simd'"):
        NumbaClothSolver(model, kernel="simd")


def test_collision_pushes_particles_to_thickness():
    """A free particle placed inside a capsule and inside a box ends ``thickness`` off its
    surface, on every available solver."""
    from swishbench.backends.registry import probe
    sim, _ = sheet(4)
    colliders = RestColliders(
        np.array([[[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]]), np.array([0.1]), np.array([[0.0, 5.0, 0.0]]), np.array([[0.2, 0.2, 0.2]]),
    )
    settings = SolverConfig(substeps=1, thickness=0.01, friction=0.0, gravity=(0.0, 0.0, 0.0))
    model = build_cloth_model(sim, colliders, settings)
    free = np.flatnonzero(model.inv_mass > 0)
    rng = np.random.default_rng(3)
    for name in [n for n in solver_backends() if probe(n).available]:
        x = np.repeat(model.rest[None], 1, axis=0) + 10.0  # far from everything
        p, q = free[0], free[1]
        x[0, p] = [0.3, 0.05 * rng.uniform(0.2, 1), 0.02]  # inside the capsule
        x[0, q] = [0.01, 5.0 + rng.uniform(0.12, 0.19), 0.02]  # inside the box, nearest face +y
        v = np.zeros_like(x)
        kin = static_kinematics(model, 1, {
            "capsules": np.broadcast_to(colliders.capsules, (2, 1, 1, 2, 3)).copy(),
            "box_centers": np.broadcast_to(colliders.box_centers, (2, 1, 1, 3)).copy(),
            "box_rot": np.broadcast_to(np.eye(3), (2, 1, 1, 3, 3)).copy(),
        })
        kin["pins"] = x[:, model.pinned][None].repeat(2, axis=0)
        # Constraints would pull the moved particles back; this checks collision alone.
        model_free = build_cloth_model(sim, colliders, settings.model_copy(update={"stretch_compliance": 1e9, "bend_compliance": 1e9}))
        get_backend(name).cloth_solver(model_free).frame(x, v, kin, 0.0)
        assert np.hypot(x[0, p, 1], x[0, p, 2]) == pytest.approx(0.11, abs=2e-3), name
        assert x[0, q, 1] == pytest.approx(5.21, abs=2e-3), name
