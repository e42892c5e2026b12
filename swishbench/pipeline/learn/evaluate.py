"""Accuracy of a model against its bake, on the held-out (test) poses.

Vertex error is the distance between the runtime's skinned in-game mesh and the baked
in-game positions, split into the PCA truncation error (true offsets projected on the
K-basis) and the network error (SwishNet's weights); normal-map error is the angle between
the database map the runtime selects and the pose's own baked map, raw and VQ-decoded.
"""

from __future__ import annotations

import numpy as np

from swishbench.kernels import numpy_runtime as rt
from swishbench.kernels.numpy_mesh import angular_error_deg
from swishbench.pipeline.bake.bakefile import open_bake, read_rows


def load_eval_set(bake_path, split: int = 1) -> dict:
    """Clean poses of one split (1 = test) from a bake file, float64."""
    with open_bake(bake_path) as f:
        keep = (f["poses/split"][()] == split) & (f["sim/flags"][()] == 0)
        idx = np.flatnonzero(keep)
        sim_index = f["game/sim_index"][()]
        return {
            "index": idx,
            "source": f["poses/source"][()][idx],
            "trajectory": f["poses/trajectory"][()][idx],
            "frame": f["poses/frame"][()][idx],
            "rotations": read_rows(f["poses/rotations"], idx).astype(np.float64),
            "offsets": read_rows(f["game/offsets"], idx).astype(np.float64),
            "positions": read_rows(f["sim/positions"], idx)[:, sim_index].astype(np.float64),
            "maps": read_rows(f["normals/maps"], idx).astype(np.float64),
        }


def dynamic_set(bake_path, split: int = 0) -> dict | None:
    """The clean animations of one split (0 train, 1 test) of a bake's /dynamic group:
    rotations (A, T, 4, 4), offsets (A, T, N x 3) [m] float64, fps, the animations' indices;
    None where the bake has no /dynamic group or no such animation."""
    with open_bake(bake_path) as f:
        if "dynamic" not in f:
            return None
        g = f["dynamic"]
        idx = np.flatnonzero((g["split"][()] == split) & (g["flags"][()] == 0))
        if len(idx) == 0:
            return None
        offsets = g["offsets"][idx].astype(np.float64)
        return {"index": idx, "rotations": g["rotations"][idx].astype(np.float64),
                "offsets": offsets.reshape(offsets.shape[0], offsets.shape[1], -1), "fps": float(g.attrs["fps"])}


def vertex_errors_mm(predicted: np.ndarray, truth: np.ndarray) -> dict:
    d = np.linalg.norm(predicted - truth, axis=-1)
    return {"rmse_mm": float(1e3 * np.sqrt(np.mean(d * d))), "max_mm": float(1e3 * d.max()) if d.size else 0.0}


def evaluate(model, bake_path, database_maps: np.ndarray | None = None) -> dict:
    """Figures for the test poses of ``bake_path``. ``database_maps`` (m, H, W, 2): the
    database's original maps (read from the bake when not given)."""
    data = load_eval_set(bake_path)
    if len(data["index"]) == 0:
        return {"test_poses": 0}
    q, n = data["rotations"], len(model.rest)
    true_w = (data["offsets"].reshape(len(q), -1) - model.pca_mean) @ model.pca_basis.T
    pca_pos, _ = rt.deform(true_w, q, model)
    net_w = rt.inference(q, model)
    net_pos, _ = rt.deform(net_w, q, model)
    chosen = rt.select(net_w, model.db_keys)
    if database_maps is None:
        with open_bake(bake_path) as f:
            database_maps = f["normals/maps"][()][model.db_pose_index].astype(np.float64)
    raw = database_maps[chosen]
    h, w = model.map_shape
    vq = np.stack([rt.decode_map(int(k), model.vq_codebook, model.vq_indices, h, w) for k in chosen])
    err_raw = angular_error_deg(raw, data["maps"])
    err_vq = angular_error_deg(vq, data["maps"])
    zero = np.zeros_like(data["maps"])
    return {
        "test_poses": int(len(q)),
        "vertices": int(n),
        "components": int(model.components),
        "explained_variance": float(model.pca_explained[model.components - 1]),
        "pca": vertex_errors_mm(pca_pos, data["positions"]),
        "network": vertex_errors_mm(net_pos, data["positions"]),
        "weights_rmse_mm": float(1e3 * np.sqrt(np.mean(np.sum((net_w - true_w) ** 2, axis=1) / n))),
        "normal_selected_mean_deg": float(err_raw.mean()),
        "normal_selected_vq_mean_deg": float(err_vq.mean()),
        "normal_selected_vq_max_deg": float(err_vq.max()),
        "normal_flat_mean_deg": float(angular_error_deg(zero, data["maps"]).mean()),  # a flat map, for scale
    }


def frame_sq_errors(model, rotations: np.ndarray, weights: np.ndarray, truth_offsets: np.ndarray) -> np.ndarray:
    """Mean squared vertex error [m^2] per frame (T,) of one animation: the runtime's mesh of
    ``weights`` (T, K) against the same skinning of the simulated offsets (T, N, 3)."""
    truth, _ = rt.deform(weights, rotations, model, offsets=truth_offsets)
    pos, _ = rt.deform(weights, rotations, model)
    return np.mean(np.sum((pos - truth) ** 2, axis=-1), axis=-1)


def dynamic_frame_errors(model, test: dict, arms: dict) -> dict:
    """Mean squared vertex error [m^2] per animation and frame (A, T) of the stateless
    deformer ('stateless') and of stateless + each dynamics model of ``arms`` (name ->
    DynamicsWeights), on animations ``test`` (rotations (A, T, 4, 4), rest-frame offsets
    (A, T, N x 3)), each rolled out from a cold start as the runtime runs it
    (kernels/numpy_dynamics.py); the truth is the same skinning of the simulated offsets."""
    from swishbench.kernels.numpy_dynamics import rollout

    rot, a, t = test["rotations"], *test["rotations"].shape[:2]
    sq = {name: np.empty((a, t)) for name in ("stateless", *arms)}
    for i in range(a):
        w = rt.inference(rot[i], model)
        truth = test["offsets"][i].reshape(t, -1, 3)
        for name in sq:
            weights = w if name == "stateless" else w + rollout(rot[i][:, None], w[:, None], arms[name])[:, 0]
            sq[name][i] = frame_sq_errors(model, rot[i], weights, truth)
    return sq


def evaluate_dynamics(model, bake_path, skip_frames: int = 0) -> dict:
    """Vertex error [mm] of the stateless deformer and of stateless + ``dynamics`` against the
    dynamic bake's held-out animations (split 1), each animation rolled out from a cold start
    as the runtime runs it (kernels/numpy_dynamics.py): RMSE over the frames after
    ``skip_frames``, per frame (mean over animations), and per animation. {} where the model
    has no dynamics or the bake no held-out animation."""
    test = dynamic_set(bake_path, split=1) if model.dynamics is not None else None
    if test is None:
        return {}
    a, t = test["rotations"].shape[:2]
    sq = dynamic_frame_errors(model, test, {"dynamics": model.dynamics})
    keep = slice(skip_frames, None)
    out = {"test_animations": int(a), "frames": int(t), "skip_frames": int(skip_frames)}
    for name, e in sq.items():
        out[name] = {"rmse_mm": float(1e3 * np.sqrt(e[:, keep].mean())),
                     "per_animation_mm": (1e3 * np.sqrt(e[:, keep].mean(axis=1))).tolist(),
                     "per_frame_mm": (1e3 * np.sqrt(e.mean(axis=0))).tolist()}
    out["ratio"] = out["dynamics"]["rmse_mm"] / max(out["stateless"]["rmse_mm"], 1e-300)
    return out
