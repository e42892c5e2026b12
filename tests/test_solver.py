"""XPBD solver: a pinned hanging cloth, numba against the numpy reference, colouring."""

import numpy as np
import pytest

from swishbench.backends import get_backend
from swishbench.config import GarmentConfig, SolverConfig
from swishbench.pipeline.bake.cloth import build_cloth_model
from swishbench.pipeline.bake.colliders import RestColliders
from swishbench.pipeline.bake.garment import GameMesh, build_sim_mesh

# Stated bound: a 0.3 m cloth hanging under gravity, 16 substeps of 1/960 s, 1 iteration,
# compliance 1e-7 m/N, stretches its edges by at most 3 % once settled.
MAX_STRETCH = 0.03
# numba and warp run the same floating-point operations in the same order as the
# reference, torch vectorises them (its CPU sqrt may differ by 1 ulp); the tolerance leaves
# room for a compiler that fuses multiply-adds. Measured: 0 (numba, warp), 4.4e-15 (torch).
NUMBA_TOL_M = 1e-6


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


def collider_case(batch=3, seed=7):
    """A sheet falling onto a swept capsule and a rotated box (a different motion per pose),
    with friction, so contacts happen: (model, kinematics, initial positions)."""
    sim, _ = sheet(8)
    colliders = RestColliders(
        np.array([[[0.0, 1.05, 0.05], [0.3, 1.05, 0.05]]]), np.array([0.04]),
        np.array([[0.15, 1.15, -0.03]]), np.array([[0.1, 0.05, 0.02]]),
    )
    model = build_cloth_model(sim, colliders, SolverConfig(substeps=4, iterations=2, friction=0.5))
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


@pytest.mark.parametrize("backend", ["numba", "torch", "warp"])
def test_solver_step_matches_numpy_with_colliders(backend):
    """Every solver step, same result per pose as the numpy reference, with contacts and friction."""
    from swishbench.backends.registry import probe

    if not probe(backend).available:
        pytest.skip(f"{backend} unavailable: {probe(backend).reason}")
    model, kin, x0 = collider_case()
    want_x, want_v = run_frames(get_backend("numpy").cloth_solver(model), kin, x0)
    got_x, got_v = run_frames(get_backend(backend).cloth_solver(model, "cpu"), kin, x0)
    assert np.isfinite(got_x).all() and got_x.dtype == np.float64
    diff = np.abs(got_x - want_x).max(axis=(1, 2))
    assert (diff <= NUMBA_TOL_M).all(), f"per-pose max |{backend} - numpy| = {diff} m > {NUMBA_TOL_M}"
    assert np.abs(got_v - want_v).max() * model.dt <= NUMBA_TOL_M
    assert np.abs(want_x - x0).max() > 1e-3  # real motion, not a resting state


def test_collision_pushes_particles_to_thickness():
    """A free particle placed inside a capsule and inside a box ends ``thickness`` off its surface."""
    sim, _ = sheet(4)
    colliders = RestColliders(
        np.array([[[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]]), np.array([0.1]), np.array([[0.0, 5.0, 0.0]]), np.array([[0.2, 0.2, 0.2]]),
    )
    settings = SolverConfig(substeps=1, thickness=0.01, friction=0.0, gravity=(0.0, 0.0, 0.0))
    model = build_cloth_model(sim, colliders, settings)
    free = np.flatnonzero(model.inv_mass > 0)
    rng = np.random.default_rng(3)
    for name in ("numpy", "numba"):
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
