"""Conformance of a backend's cloth solver step (the bake's kernel) against the numpy
reference: a sheet falling onto a swept capsule and a rotated box, a different motion per
pose, with friction, so contacts happen; every pose's positions and velocities after 20
frames within :data:`SOLVER_TOL_M` of the reference's. A plugin's solver is checked the
same way::

    from swishbench.testing.solver import check_cloth_step, solver_backends

    @pytest.mark.parametrize("backend", solver_backends())
    def test_solver(backend):
        check_cloth_step(backend)
"""

from __future__ import annotations

import numpy as np

from swishbench.config import GarmentConfig, SolverConfig
from swishbench.pipeline.bake.cloth import build_cloth_model
from swishbench.pipeline.bake.colliders import RestColliders
from swishbench.pipeline.bake.garment import GameMesh, build_sim_mesh

# numba and warp run the same floating-point operations in the same order as the
# reference, torch vectorises them (its CPU sqrt may differ by 1 ulp); the tolerance leaves
# room for a compiler that fuses multiply-adds. Measured: 0 (numba, warp), 4.4e-15 (torch).
SOLVER_TOL_M = 1e-6


def sheet(n=10, size=0.3):
    """A vertical square sheet in the x-y plane, pinned along its top edge."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    rest = np.stack([size * uv[:, 0], 1.0 + size * uv[:, 1], np.zeros(len(uv))], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.int32)
    game = GameMesh(rest, faces, uv, periodic_u=False)
    sim = build_sim_mesh(game, GarmentConfig(subdivisions=1, top=1.3, bottom=1.0))
    empty = RestColliders(np.zeros((0, 2, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    return sim, empty


def static_kinematics(model, batch, extra=None):
    steps = model.settings.substeps + 1
    kin = {
        "pins": np.broadcast_to(model.rest[model.pinned], (steps, batch, len(model.pinned), 3)).copy(),
        "capsules": np.zeros((steps, batch, 0, 2, 3)),
        "box_centers": np.zeros((steps, batch, 0, 3)),
        "box_rot": np.zeros((steps, batch, 0, 3, 3)),
    }
    kin.update(extra or {})
    return kin


def collider_case(batch=3, seed=7, iterations=2):
    """A sheet falling onto a swept capsule and a rotated box (a different motion per pose),
    with friction, so contacts happen: (model, kinematics, initial positions)."""
    sim, _ = sheet(8)
    colliders = RestColliders(
        np.array([[[0.0, 1.05, 0.05], [0.3, 1.05, 0.05]]]), np.array([0.04]),
        np.array([[0.15, 1.15, -0.03]]), np.array([[0.1, 0.05, 0.02]]),
    )
    model = build_cloth_model(sim, colliders, SolverConfig(substeps=4, iterations=iterations, friction=0.5))
    rng = np.random.default_rng(seed)
    steps = model.settings.substeps + 1
    sweep = rng.uniform(-0.05, 0.05, size=(batch, 3))
    s = np.linspace(0, 1, steps)[:, None, None]
    angle = rng.uniform(-0.3, 0.3, size=batch)
    c, sn = np.cos(angle), np.sin(angle)
    rot = np.zeros((batch, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -sn, sn, c, 1.0
    extra = {
        "capsules": (colliders.capsules[None, None] + (s * sweep)[:, :, None, None, :]).copy(),
        "box_centers": (colliders.box_centers[None, None] - (s * sweep)[:, :, None, :]).copy(),
        "box_rot": np.broadcast_to(rot[None, :, None], (steps, batch, 1, 3, 3)).copy(),
    }
    kin = static_kinematics(model, batch, extra)
    x0 = np.repeat(model.rest[None], batch, axis=0) + rng.normal(0, 2e-3, (batch, model.n_particles, 3))
    return model, kin, x0


def run_frames(solver, kin, x0, frames=20, damping=2.0):
    x, v = x0.copy(), np.zeros_like(x0)
    for _ in range(frames):
        solver.frame(x, v, kin, damping)
    return x, v


def solver_backends() -> list[str]:
    """Every registered backend (built-in or plugin) whose stages include ``cloth_step``."""
    from swishbench.backends.registry import solver_backend_names

    return solver_backend_names()


def check_cloth_step(backend: str, device: str = "cpu") -> float:
    """Assert that ``backend``'s solver step matches the numpy reference per pose (positions
    and velocities, :data:`SOLVER_TOL_M`), in float64 and finite; returns the largest
    position difference [m]."""
    from swishbench.backends import get_backend

    model, kin, x0 = collider_case()
    want_x, want_v = run_frames(get_backend("numpy").cloth_solver(model), kin, x0)
    got_x, got_v = run_frames(get_backend(backend).cloth_solver(model, device), kin, x0)
    assert np.isfinite(got_x).all() and got_x.dtype == np.float64, f"{backend}: positions not finite float64"
    diff = np.abs(got_x - want_x).max(axis=(1, 2))
    assert (diff <= SOLVER_TOL_M).all(), f"per-pose max |{backend} - numpy| = {diff} m > {SOLVER_TOL_M}"
    assert np.abs(got_v - want_v).max() * model.dt <= SOLVER_TOL_M, f"{backend}: velocities differ"
    assert np.abs(want_x - x0).max() > 1e-3  # real motion, not a resting state
    return float(diff.max())
