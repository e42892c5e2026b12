"""Fresh random inputs for conformance tests: synthetic models and rotations.

A synthetic :class:`~swishbench.pipeline.learn.model.SwishModel` has the shapes of a real one
(tube mesh with a UV seam, orthonormal PCA basis, MLP, database keys, VQ codebook) and
random non-zero values, so every stage is exercised on data no backend was tuned on.
"""

from __future__ import annotations

import numpy as np

from swishbench.kernels.numpy_dynamics import N_FEATURES, input_width, state_width
from swishbench.kernels.numpy_runtime import features
from swishbench.pipeline.learn.model import DynamicsWeights, SwishModel
from swishbench.rig import Skeleton, angles_to_quats, skin_weights

MESHES = {"tiny": (6, 4), "1k": (40, 25), "4k": (80, 49)}  # (around, rings): 28, 1025, 3969 vertices
SKELETON = Skeleton(np.array([1.00, 1.08, 1.16, 1.24, 1.32]), 1.45)


def tube(around: int, rings: int, rng: np.random.Generator):
    """Rest positions (N, 3), faces (F, 3), weld ids (N,) of a jittered tube with a seam."""
    theta = 2.0 * np.pi * np.arange(around + 1) / around
    y = np.linspace(0.96, 1.30, rings)
    tt, yy = np.meshgrid(theta, y)
    r = 0.15 + rng.uniform(-0.005, 0.005, size=tt.shape)
    r[:, -1] = r[:, 0]
    rest = np.stack([r * np.sin(tt), yy, r * np.cos(tt)], -1)
    rest[:, -1] = rest[:, 0]
    idx = np.arange(rings * (around + 1)).reshape(rings, around + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.int32)
    weld = idx.copy()
    weld[:, -1] = idx[:, 0]
    return rest.reshape(-1, 3), faces, weld.ravel().astype(np.int32)


def random_model(mesh: str = "tiny", components: int = 32, database: int = 128, map_shape=(64, 64),
                 hidden=(128, 128), activation: str = "elu", codebook: int = 256, block: int = 4,
                 seed: int = 0) -> SwishModel:
    rng = np.random.default_rng(seed)
    rest, faces, weld = tube(*MESHES[mesh], rng)
    n = len(rest)
    k = min(components, 3 * n)
    basis = np.linalg.qr(rng.normal(size=(3 * n, k)))[0].T  # orthonormal rows
    widths = [12, *hidden, k]
    weights = [rng.normal(0.0, 1.0 / np.sqrt(widths[i]), size=(widths[i + 1], widths[i])) for i in range(len(widths) - 1)]
    biases = [rng.normal(0.0, 0.1, size=widths[i + 1]) for i in range(len(widths) - 1)]
    f_half = rng.uniform(0.2, 0.5, size=12)
    h, w = map_shape
    nby, nbx = -(-h // block), -(-w // block)
    return SwishModel(
        asset=f"random-{mesh}", pca_mean=rng.normal(0.0, 3e-4, size=3 * n), pca_basis=basis,
        pca_explained=np.linspace(0.5, 1.0, k), net_weights=weights, net_biases=biases, activation=activation,
        weight_scale=0.01, feature_mean=rng.normal(0.0, 0.02, size=12), feature_std=rng.uniform(0.05, 0.2, size=12),
        feature_min=-f_half, feature_max=f_half, db_keys=rng.normal(0.0, 1.0, size=(database, k)) * 0.02,
        db_pose_index=np.arange(database), vq_codebook=rng.integers(0, 256, size=(codebook, block, block, 2), dtype=np.uint8),
        vq_indices=rng.integers(0, codebook, size=(database, nby, nbx)).astype(np.uint8 if codebook <= 256 else np.uint16),
        map_shape=(h, w), rest=rest, faces=faces, weld=weld, skin_weights=skin_weights(rest[:, 1], SKELETON),
        joint_heights=SKELETON.joint_heights.copy(), top=SKELETON.top,
        dynamics=random_dynamics(k, rng, activation=activation),
    )


def random_dynamics(components: int, rng: np.random.Generator, hidden=(32, 32), activation: str = "elu",
                    fps: float = 60.0) -> DynamicsWeights:
    """A random dynamics model of a ``components`` basis: its residuals are O(1 cm), its
    limits wide enough that random states stay mostly inside them (some clamp)."""
    d = input_width(components)
    widths = [d, *hidden, components]
    weights = [rng.normal(0.0, 1.0 / np.sqrt(widths[i]), size=(widths[i + 1], widths[i])) for i in range(len(widths) - 1)]
    biases = [rng.normal(0.0, 0.1, size=widths[i + 1]) for i in range(len(widths) - 1)]
    return DynamicsWeights(
        fps=fps, residual_scale=0.01, velocity_std=rng.uniform(0.5, 2.0, size=N_FEATURES),
        feature_mean=rng.normal(0.0, 0.02, size=N_FEATURES), feature_std=rng.uniform(0.05, 0.2, size=N_FEATURES),
        feature_min=-rng.uniform(0.15, 0.3, size=N_FEATURES), feature_max=rng.uniform(0.15, 0.3, size=N_FEATURES),
        velocity_limit=rng.uniform(2.0, 4.0, size=N_FEATURES), residual_limit=rng.uniform(0.02, 0.04, size=components),
        teleport_rad=0.2, skip_weight=rng.normal(0.0, 0.3 / np.sqrt(d), size=(components, d)),
        skip_bias=rng.normal(0.0, 0.1, size=components), net_weights=weights, net_biases=biases,
        activation=activation)


def random_dynamics_state(rotations: np.ndarray, dyn: DynamicsWeights, rng: np.random.Generator) -> np.ndarray:
    """A state (P, 2K + 25) of players who were moving into ``rotations``: residuals inside
    the limits, the last two frames' features a few hundredths of a radian away (some past
    the velocity limit). About one player in eight is cold, one in eight jumped (a teleport)."""
    p, k = len(rotations), dyn.components
    f = features(rotations)
    f1 = f - rng.normal(0.0, 0.03, size=f.shape)
    f2 = f1 - rng.normal(0.0, 0.03, size=f.shape)
    jumped = rng.random(p) < 0.125
    f1[jumped] += 2.0 * dyn.teleport_rad
    r = rng.uniform(-1.0, 1.0, size=(p, 2, k)) * dyn.residual_limit
    warm = (rng.random(p) >= 0.125).astype(np.float64)
    state = np.concatenate([r[:, 0], r[:, 1], f1, f2, warm[:, None]], axis=1)
    assert state.shape == (p, state_width(k))
    return state


def random_rotations(players: int, rng: np.random.Generator, limit_deg: float = 15.0) -> np.ndarray:
    """Unit quaternions (P, 4, 4) of random twist and side bend within +-limit_deg."""
    return angles_to_quats(np.radians(rng.uniform(-limit_deg, limit_deg, size=(players, 4, 2))))


def random_textures(players: int, model: SwishModel, rng: np.random.Generator) -> np.ndarray:
    h, w = model.map_shape
    return rng.uniform(-0.9, 0.9, size=(players, h, w, 2))
