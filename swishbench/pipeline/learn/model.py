"""The model artifact: one HDF5 file per asset holding everything the runtime needs.

Loading needs numpy and h5py only (no torch, no pickle). Layout:

- ``/pca/mean`` (3N,), ``/pca/basis`` (K, 3N) orthonormal rows, ``/pca/explained`` (R,)
  cumulative explained-variance fraction for K = 1..R [m, flattened x, y, z per vertex]
- ``/net/weight_k``, ``/net/bias_k`` per layer (out, in), attrs ``activation``, ``layers``
- ``/features/mean``, ``/std``, ``/min``, ``/max`` (12,): normalisation and clamp range [rad]
- ``/net/weight_scale`` (): network outputs x scale = PCA weights [m]
- ``/database/keys`` (m, K) PCA weights, ``/database/pose_index`` (m,) pose in the bake
- ``/vq/codebook`` (C, b, b, 2) uint8 (RG8), ``/vq/indices`` (m, H/b, W/b) uint8 or uint16
- ``/mesh/rest`` (N, 3), ``/mesh/faces``, ``/mesh/weld`` (N,), ``/mesh/skin_weights`` (N, 5),
  ``/mesh/joint_heights`` (5,), attr ``top`` [m]
- ``/dynamics`` (optional, format version 2): the recurrent secondary-motion model of the
  ``dynamics`` stage (:class:`DynamicsWeights`; kernels/numpy_dynamics.py): ``weight_k``,
  ``bias_k``, ``skip_weight``, ``skip_bias``, normalisations and limits, attrs ``fps``,
  ``activation``, ``layers``, ``residual_scale``, ``teleport_rad``. Absent: a stateless model.
- attrs: ``format``, ``format_version``, ``asset``, ``asset_hash``, ``learn_json``,
  ``bake_sha256``, versions, ``units``, ``map_height``, ``map_width``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from swishbench import __version__
from swishbench.errors import SwishbenchError
from swishbench.h5io import commit, dataset, open_checked
from swishbench.kernels.numpy_runtime import features, mlp
from swishbench.rig import Skeleton

if TYPE_CHECKING:
    from swishbench.config import Config

FORMAT = "swishbench.model"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)  # 1: no /dynamics group (a stateless model), read as such


class ModelFileError(SwishbenchError):
    """A model file is missing, truncated, or of another format version."""


@dataclass
class NetworkWeights:
    """SwishNet as inference needs it: its layers (out, in), activation, the outputs' scale to
    PCA weights [m], and the features' normalisation and clamp box [rad]."""

    net_weights: list[np.ndarray]
    net_biases: list[np.ndarray]
    activation: str
    weight_scale: float
    feature_mean: np.ndarray
    feature_std: np.ndarray
    feature_min: np.ndarray
    feature_max: np.ndarray

    def predict(self, rotations: np.ndarray) -> np.ndarray:
        """PCA weights (T, K) [m] of rotations (T, 4, 4), in float64 (the reference)."""
        f = np.clip(features(rotations), self.feature_min, self.feature_max)
        h = (f - self.feature_mean) / self.feature_std
        return mlp(h, self.net_weights, self.net_biases, self.activation) * self.weight_scale

    def network_fields(self) -> dict:
        """This network's fields by name (to build a model or a network from another)."""
        return {f.name: getattr(self, f.name) for f in fields(NetworkWeights)}


@dataclass
class DynamicsWeights:
    """The ``dynamics`` stage's recurrent model (kernels/numpy_dynamics.py defines its step).

    ``skip_weight`` (K, D) and ``skip_bias`` (K,): the linear part; ``net_weights`` /
    ``net_biases`` (out, in): the nonlinear part, ``activation`` between its layers; D =
    2K + 36 inputs. Normalisation: ``residual_scale`` [m], ``velocity_std`` (12,) [rad/s],
    ``feature_mean`` / ``feature_std`` (12,) [rad]. Limits: ``feature_min`` / ``feature_max``
    (12,) [rad] (the pose input's clamp box), ``velocity_limit`` (12,) [rad/s],
    ``residual_limit`` (K,) [m], ``teleport_rad`` (a feature's largest jump in one frame
    still read as motion). ``fps``: the frame rate it was trained at."""

    fps: float
    residual_scale: float
    velocity_std: np.ndarray
    feature_mean: np.ndarray
    feature_std: np.ndarray
    feature_min: np.ndarray
    feature_max: np.ndarray
    velocity_limit: np.ndarray
    residual_limit: np.ndarray
    teleport_rad: float
    skip_weight: np.ndarray
    skip_bias: np.ndarray
    net_weights: list[np.ndarray]
    net_biases: list[np.ndarray]
    activation: str = "elu"

    ARRAYS = ("velocity_std", "feature_mean", "feature_std", "feature_min", "feature_max", "velocity_limit",
              "residual_limit", "skip_weight", "skip_bias")

    @property
    def components(self) -> int:
        return self.skip_weight.shape[0]

    def parameter_count(self) -> int:
        return int(self.skip_weight.size + self.skip_bias.size + sum(a.size for a in self.net_weights + self.net_biases))


@dataclass
class SwishModel(NetworkWeights):
    """Everything the runtime needs of one asset: the network, the PCA basis, the normal-map
    database and its VQ, the in-game mesh and its skinning."""

    asset: str
    pca_mean: np.ndarray
    pca_basis: np.ndarray
    pca_explained: np.ndarray
    db_keys: np.ndarray
    db_pose_index: np.ndarray
    vq_codebook: np.ndarray
    vq_indices: np.ndarray
    map_shape: tuple[int, int]
    rest: np.ndarray
    faces: np.ndarray
    weld: np.ndarray
    skin_weights: np.ndarray
    joint_heights: np.ndarray
    top: float
    meta: dict = field(default_factory=dict)
    dynamics: DynamicsWeights | None = None  # the secondary-motion model, where one was learned

    @property
    def components(self) -> int:
        return self.pca_basis.shape[0]

    @property
    def skeleton(self) -> Skeleton:
        return Skeleton(self.joint_heights, self.top)

    @property
    def vq_bytes(self) -> int:
        """Bytes the compressed database occupies as stored (codebook + indices)."""
        return int(self.vq_codebook.nbytes + self.vq_indices.nbytes)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_model(model: SwishModel, path: str | Path) -> None:
    """Write atomically (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        pca, net, feat, db, vq, mesh = (f.create_group(g) for g in ("pca", "net", "features", "database", "vq", "mesh"))
        dataset(pca, "mean", model.pca_mean, unit="m")
        dataset(pca, "basis", model.pca_basis, unit="orthonormal rows")
        dataset(pca, "explained", model.pca_explained, unit="cumulative fraction of offset variance")
        for k, (W, b) in enumerate(zip(model.net_weights, model.net_biases)):
            dataset(net, f"weight_{k}", W)
            dataset(net, f"bias_{k}", b)
        net.attrs["activation"] = model.activation
        net.attrs["layers"] = len(model.net_weights)
        dataset(net, "weight_scale", np.float64(model.weight_scale), unit="m per network output unit")
        for name in ("mean", "std", "min", "max"):
            dataset(feat, name, getattr(model, f"feature_{name}"), unit="rad (rotation vectors of spine_0..3)")
        dataset(db, "keys", model.db_keys, unit="PCA weights")
        dataset(db, "pose_index", model.db_pose_index)
        dataset(vq, "codebook", model.vq_codebook, unit="RG8: value / 127.5 - 1")
        dataset(vq, "indices", model.vq_indices)
        dataset(mesh, "rest", model.rest, unit="m")
        dataset(mesh, "faces", model.faces)
        dataset(mesh, "weld", model.weld)
        dataset(mesh, "skin_weights", model.skin_weights)
        dataset(mesh, "joint_heights", model.joint_heights, unit="m")
        mesh.attrs["top"] = model.top
        if model.dynamics is not None:
            _save_dynamics(f.create_group("dynamics"), model.dynamics)
        fixed = dict(format=FORMAT, format_version=FORMAT_VERSION, asset=model.asset, swishbench_version=__version__,
                     units="lengths m, angles rad", map_height=model.map_shape[0], map_width=model.map_shape[1])
        f.attrs.update({**{k: _attr(v) for k, v in model.meta.items()}, **fixed})
    commit(tmp, path)


def _attr(value):
    if isinstance(value, (dict, list)):
        return json.dumps(value)
    if isinstance(value, str):
        return str(value)  # str subclasses (torch's version string) are not storable as is
    return value


def load_model(path: str | Path) -> SwishModel:
    with open_checked(path, FORMAT, READ_VERSIONS, ModelFileError, "model") as f:
        try:
            n_layers = int(f["net"].attrs["layers"])
            meta_keys = set(f.attrs) - {"format", "format_version", "asset", "map_height", "map_width",
                                        "swishbench_version", "units"}
            return SwishModel(
                asset=str(f.attrs["asset"]),
                pca_mean=f["pca/mean"][()], pca_basis=f["pca/basis"][()], pca_explained=f["pca/explained"][()],
                net_weights=[f[f"net/weight_{k}"][()] for k in range(n_layers)],
                net_biases=[f[f"net/bias_{k}"][()] for k in range(n_layers)],
                activation=str(f["net"].attrs["activation"]), weight_scale=float(f["net/weight_scale"][()]),
                feature_mean=f["features/mean"][()], feature_std=f["features/std"][()],
                feature_min=f["features/min"][()], feature_max=f["features/max"][()],
                db_keys=f["database/keys"][()], db_pose_index=f["database/pose_index"][()],
                vq_codebook=f["vq/codebook"][()], vq_indices=f["vq/indices"][()],
                map_shape=(int(f.attrs["map_height"]), int(f.attrs["map_width"])),
                rest=f["mesh/rest"][()], faces=f["mesh/faces"][()], weld=f["mesh/weld"][()],
                skin_weights=f["mesh/skin_weights"][()], joint_heights=f["mesh/joint_heights"][()],
                top=float(f["mesh"].attrs["top"]), meta={k: f.attrs[k] for k in meta_keys},
                dynamics=_load_dynamics(f["dynamics"]) if "dynamics" in f else None,
            )
        except (KeyError, OSError) as e:
            raise ModelFileError(f"{path}: incomplete model file ({e})") from None


def _save_dynamics(g, dyn: DynamicsWeights) -> None:
    units = {"velocity_std": "rad/s", "feature_mean": "rad", "feature_std": "rad", "feature_min": "rad",
             "feature_max": "rad", "velocity_limit": "rad/s",
             "residual_limit": "m (PCA weights)", "skip_weight": "per unit input", "skip_bias": "per residual_scale"}
    for name in DynamicsWeights.ARRAYS:
        dataset(g, name, getattr(dyn, name), unit=units[name])
    for k, (W, b) in enumerate(zip(dyn.net_weights, dyn.net_biases)):
        dataset(g, f"weight_{k}", W)
        dataset(g, f"bias_{k}", b)
    g.attrs.update(fps=float(dyn.fps), residual_scale=float(dyn.residual_scale), teleport_rad=float(dyn.teleport_rad),
                   activation=dyn.activation, layers=len(dyn.net_weights),
                   units="residual_scale m; teleport_rad rad per frame; fps 1/s")


def _load_dynamics(g) -> DynamicsWeights:
    n = int(g.attrs["layers"])
    return DynamicsWeights(
        fps=float(g.attrs["fps"]), residual_scale=float(g.attrs["residual_scale"]),
        teleport_rad=float(g.attrs["teleport_rad"]), activation=str(g.attrs["activation"]),
        net_weights=[g[f"weight_{k}"][()] for k in range(n)], net_biases=[g[f"bias_{k}"][()] for k in range(n)],
        **{name: g[name][()] for name in DynamicsWeights.ARRAYS})


# What made a model file: its learning settings and its bake (the model cache's key).
def learn_json(cfg: Config) -> str:
    """The learning settings as stored in a model's metadata (what, with the bake, made it)."""
    return json.dumps(cfg.learn.model_dump(mode="json"), sort_keys=True)


def cached_model(cfg: Config, asset: str, bake_file: Path, model_file: Path) -> bool:
    """True if ``model_file`` was trained from this very bake with these learning settings."""
    if not Path(model_file).exists():
        return False
    try:
        meta = load_model(model_file).meta
    except ModelFileError:
        return False
    return meta.get("learn_json") == learn_json(cfg) and meta.get("bake_sha256") == file_sha256(bake_file)
