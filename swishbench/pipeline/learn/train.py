"""Training orchestration: bake (if missing) -> learn -> model artifact -> evaluation."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from swishbench.config import Config, asset_identity
from swishbench.errors import SwishbenchError
from swishbench.pipeline.learn import fit as learn
from swishbench.pipeline.bake.job import bake_asset, bake_path
from swishbench.pipeline.bake.bakefile import open_bake, read_rows
from swishbench.pipeline.learn.dynamics import dynamic_set, fit_dynamics, pca_rows
from swishbench.pipeline.learn.evaluate import evaluate, evaluate_dynamics
from swishbench.pipeline.learn.model import SwishModel, cached_model, file_sha256, learn_json, save_model  # noqa: F401


def model_path(out_dir: Path, asset: str) -> Path:
    return Path(out_dir) / f"{asset}.model.h5"


def _training_set(path: Path) -> dict:
    with open_bake(path) as f:
        keep = (f["poses/split"][()] == 0) & (f["sim/flags"][()] == 0)
        idx = np.flatnonzero(keep)
        return {
            "index": idx,
            "trajectory": read_rows(f["poses/trajectory"], idx),
            "rotations": read_rows(f["poses/rotations"], idx).astype(np.float64),
            "offsets": read_rows(f["game/offsets"], idx).astype(np.float64).reshape(len(idx), -1),
            "rest": f["game/rest"][()].astype(np.float64),
            "faces": f["game/faces"][()],
            "weld": f["game/sim_index"][()],
            "skin_weights": f["game/skin_weights"][()].astype(np.float64),
            "joint_heights": f["colliders/joint_heights"][()],
            "flagged": int(np.count_nonzero(f["sim/flags"][()])),
        }


# The learning settings the network depends on (the database and VQ settings do not: a
# sweep over those reuses one trained network).
NETWORK_KEYS = ("components", "hidden", "activation", "epochs", "patience", "learning_rate", "weight_decay", "batch",
                "val_fraction", "seed", "val_split", "schedule", "loss", "ensemble")
NETWORK_FORMAT, NETWORK_VERSION = "swishbench.network", 1


def network_file(out_dir: Path, asset: str, cfg: Config, bake_sha256: str, dynamic_pca: bool = False) -> Path:
    """Where the network trained from this bake with these network settings is cached
    (``dynamic_pca``: its basis also spans the bake's dynamic frames, learn.dynamics' PCA keys)."""
    import hashlib

    keys = {"bake_sha256": bake_sha256, **{k: getattr(cfg.learn, k) for k in NETWORK_KEYS}}
    if dynamic_pca:
        keys["dynamic_pca"] = {k: getattr(cfg.learn.dynamics, k) for k in ("static_weight", "pca_every")}
    key = json.dumps(keys, sort_keys=True, default=list)
    return Path(out_dir) / f"{asset}.net-{hashlib.sha256(key.encode()).hexdigest()[:12]}.h5"


def save_network(net: learn.Network, path: Path) -> None:
    """The trained network (weights, normalisation, training history) as HDF5, atomically."""
    import h5py

    from swishbench.h5io import commit, dataset

    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w", track_order=False) as f:
        for k, (w, b) in enumerate(zip(net.net_weights, net.net_biases)):
            dataset(f, f"weight_{k}", data=w)
            dataset(f, f"bias_{k}", data=b)
        for name in ("feature_mean", "feature_std", "feature_min", "feature_max"):
            dataset(f, name, data=getattr(net, name), unit="rad (rotation-vector features)")
        dataset(f, "history", data=np.asarray(net.history, dtype=np.float64).reshape(-1, 2),
                unit="(train, val) loss per epoch")
        f.attrs.update(format=NETWORK_FORMAT, format_version=NETWORK_VERSION, layers=len(net.net_weights),
                       activation=net.activation, weight_scale=net.weight_scale, epochs_run=net.epochs_run,
                       best_epoch=net.best_epoch)
    commit(tmp, path)


def load_network(path: Path) -> learn.Network | None:
    """A cached network, or None if the file is missing or not a complete one."""
    import h5py

    if not Path(path).is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != NETWORK_FORMAT or int(f.attrs.get("format_version", -1)) != NETWORK_VERSION:
                return None
            layers = int(f.attrs["layers"])
            return learn.Network(
                net_weights=[f[f"weight_{k}"][()] for k in range(layers)], net_biases=[f[f"bias_{k}"][()] for k in range(layers)],
                activation=str(f.attrs["activation"]), weight_scale=float(f.attrs["weight_scale"]),
                feature_mean=f["feature_mean"][()], feature_std=f["feature_std"][()],
                feature_min=f["feature_min"][()], feature_max=f["feature_max"][()],
                epochs_run=int(f.attrs["epochs_run"]), best_epoch=int(f.attrs["best_epoch"]),
                history=[tuple(r) for r in f["history"][()]])
    except (OSError, KeyError):
        return None


def train_asset(cfg: Config, asset: str, out_dir: Path, progress=None, bake_progress=None,
                model_file: Path | None = None, dynamics_progress=None) -> dict:
    """Train one asset's model into ``model_file`` (default ``out_dir/<asset>.model.h5``);
    returns the report. ``progress(epoch, total, train_loss, val_loss)`` per epoch;
    ``dynamics_progress(step, steps, loss)`` per step of the dynamics model's training (where
    the bake has dynamic training animations: its PCA then spans them too).
    """
    out_dir = Path(out_dir)
    lc = cfg.learn
    t0 = time.perf_counter()
    bake_report = bake_asset(cfg, asset, out_dir, progress=bake_progress)
    bpath = bake_path(out_dir, asset)
    data = _training_set(bpath)
    n_train = len(data["index"])
    if n_train < 4:
        raise SwishbenchError(f"{bpath}: only {n_train} clean training poses; bake more poses")
    dynamic = dynamic_set(bpath)  # the dynamic training animations, where the bake has them
    rows, row_weights = pca_rows(data["offsets"], dynamic, lc.dynamics)
    pca = learn.fit_pca(rows, lc.components, row_weights)
    del rows
    true_w = pca.project(data["offsets"])
    t_learn = time.perf_counter()
    bake_sha = file_sha256(bpath)
    net_path = network_file(out_dir, asset, cfg, bake_sha, dynamic_pca=dynamic is not None)
    net = load_network(net_path)  # trained before with the same bake and network settings
    network_cached = net is not None
    if net is None:
        net = learn.train_network(
            data["rotations"], true_w, lc,
            progress=(lambda e, tr, va: progress(e, lc.epochs, tr, va)) if progress else None,
            groups=data["trajectory"],
        )
        save_network(net, net_path)
    train_s = time.perf_counter() - t_learn
    dynamics, dynamics_report = None, None
    if dynamic is not None:
        t_dyn = time.perf_counter()
        dynamics, dynamics_report = fit_dynamics(
            net.predict, pca.project, dynamic, lc.dynamics,
            progress=(lambda i, n, loss: dynamics_progress(i, n, loss)) if dynamics_progress else None)
        dynamics_report["train_s"] = time.perf_counter() - t_dyn
    db_rows = learn.choose_database(true_w, lc.database_size, lc.seed)
    with open_bake(bpath) as f:
        db_maps = read_rows(f["normals/maps"], data["index"][db_rows]).astype(np.float64)  # db_rows sorted
    vq = learn.vq_compress(db_maps, lc.vq_block, lc.vq_codebook, lc.seed, cfg.normal_map.fft)
    asset_hash, _ = asset_identity(cfg, asset)
    model = SwishModel(
        asset=asset, pca_mean=pca.mean, pca_basis=pca.basis, pca_explained=pca.explained,
        **net.network_fields(), db_keys=true_w[db_rows],
        db_pose_index=data["index"][db_rows].astype(np.int64), vq_codebook=vq.codebook, vq_indices=vq.indices,
        map_shape=db_maps.shape[1:3], rest=data["rest"], faces=data["faces"], weld=data["weld"],
        skin_weights=data["skin_weights"], joint_heights=data["joint_heights"],
        top=float(cfg.rig.top),
        meta={
            "asset_hash": asset_hash, "learn_json": learn_json(cfg),
            "bake_sha256": bake_sha, "bake_file": bpath.name, "training_poses": n_train,
            "torch_version": _torch_version(),
        },
        dynamics=dynamics,
    )
    mpath = Path(model_file) if model_file else model_path(out_dir, asset)
    save_model(model, mpath)
    train_pred = net.predict(data["rotations"])
    n_vert = len(data["rest"])
    report = {
        "asset": asset, "model": str(mpath), "bake": str(bpath), "bake_cached": bake_report.cached,
        "training_poses": n_train, "flagged_poses_excluded": data["flagged"],
        "explained_variance": {str(k): float(pca.explained[k - 1]) for k in (1, 2, 4, 8, 16, 32, 64, 128)
                               if k <= len(pca.explained)},
        "train_rmse_mm": float(1e3 * np.sqrt(np.mean(np.sum((train_pred - true_w) ** 2, 1) / n_vert))),
        "epochs": net.epochs_run, "best_epoch": net.best_epoch, "train_s": train_s, "network_cached": network_cached,
        "val_loss_best": float(min(v for _, v in net.history)),
        "vq": vq.report, "database_size": int(len(db_rows)),
        "test": evaluate(model, bpath, db_maps), "wall_s": time.perf_counter() - t0,
    }
    if dynamics_report is not None:
        report["dynamics"] = {**dynamics_report, **evaluate_dynamics(model, bpath)}
    report["val_rmse_mm"] = _val_rmse_mm(net, lc, n_vert)
    return report


def _val_rmse_mm(net, lc, n_vert) -> float | None:
    """Validation RMSE [mm] from the best validation loss (loss is in scaled weight units);
    None where the loss is not in vertex space (``loss = "standardized"``) or the history is
    one member's of an ensemble."""
    if lc.loss != "vertex" or lc.ensemble > 1:
        return None
    return float(1e3 * np.sqrt(min(v for _, v in net.history) * net.weight_scale ** 2 * lc.components / n_vert))


def _torch_version() -> str:
    import torch

    return torch.__version__
