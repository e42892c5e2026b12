"""The learning phase: PCA of the offsets, SwishNet, the normal-map database, VQ.

Only training poses that baked cleanly (flags == 0) are learned from; test poses are kept
for evaluation. SwishNet is trained with torch (imported here only); everything it
produces is stored as numpy arrays, so the runtime never needs torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swishbench.config import LearnConfig
from swishbench.errors import SwishbenchError
from swishbench.kernels.numpy_mesh import angular_error_deg
from swishbench.kernels.numpy_runtime import dequantize, features
from swishbench.pipeline.bake.normalmap import radial_power_spectrum
from swishbench.pipeline.learn.model import NetworkWeights


# ----------------------------------------------------------------------------- PCA
@dataclass
class PCA:
    mean: np.ndarray  # (D,)
    basis: np.ndarray  # (K, D) orthonormal rows
    explained: np.ndarray  # (R,) cumulative explained-variance fraction for K = 1..R

    def project(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) @ self.basis.T

    def reconstruct(self, w: np.ndarray) -> np.ndarray:
        return self.mean + w @ self.basis


def fit_pca(x: np.ndarray, components: int, row_weights: np.ndarray | None = None) -> PCA:
    """PCA of rows x (T, D) by SVD; each basis row's largest entry is made positive.
    ``row_weights`` (T,): each row counted that many times (mean and variance weighted)."""
    t, d = x.shape
    rank_limit = min(t, d)
    if components > rank_limit:
        raise SwishbenchError(
            f"learn.components = {components} exceeds what {t} training poses of {d} values allow "
            f"(at most {rank_limit})"
        )
    if row_weights is None:
        mean = x.mean(axis=0)
        centred = x - mean
    else:
        w = np.asarray(row_weights, dtype=np.float64)
        mean = (w @ x) / w.sum()
        centred = (x - mean) * np.sqrt(w)[:, None]
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    var = s * s
    explained = np.cumsum(var) / max(var.sum(), 1e-300)
    basis = vt[:components]
    sign = np.sign(basis[np.arange(components), np.abs(basis).argmax(axis=1)])
    return PCA(mean, basis * sign[:, None], explained)


# ----------------------------------------------------------------------------- SwishNet
@dataclass
class Network(NetworkWeights):
    """A trained SwishNet with its training's history."""

    epochs_run: int
    best_epoch: int
    history: list[tuple[float, float]]  # (train, val) loss per epoch


def _torch_activation(name: str):
    import torch.nn as nn

    return {"elu": nn.ELU, "relu": nn.ReLU, "gelu": nn.GELU, "tanh": nn.Tanh, "silu": nn.SiLU}[name]()


def validation_split(n: int, cfg: LearnConfig, groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(validation, training) row indices of ``n`` training poses.

    ``val_split = "pose"`` holds out ``val_fraction`` of the poses at random. ``"trajectory"``
    holds out whole trajectories (``groups``: one id per pose; an animation's frames share
    one) until ``val_fraction`` of the poses are held out, so early stopping is judged on
    motions the network has not seen, as the test set is.
    """
    rng = np.random.default_rng([cfg.seed, 2])
    n_val = max(1, int(round(cfg.val_fraction * n)))
    if cfg.val_split == "trajectory":
        if groups is None:
            raise SwishbenchError('learn.val_split = "trajectory" needs the training poses\' trajectory ids')
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise SwishbenchError(f"learn: {groups.shape} trajectory ids for {n} training poses")
        held = np.zeros(n, dtype=bool)
        for g in rng.permutation(np.unique(groups)):
            if held.sum() >= n_val:
                break
            held |= groups == g
        val, train = np.flatnonzero(held), np.flatnonzero(~held)
    else:
        order = rng.permutation(n)
        val, train = order[:n_val], order[n_val:]
    if len(train) < 2:
        raise SwishbenchError(f"learn: {n} training poses are too few to hold out a validation split")
    return val, train


def train_network(rotations: np.ndarray, targets: np.ndarray, cfg: LearnConfig, progress=None,
                  groups: np.ndarray | None = None) -> Network:
    """Fit SwishNet: rotations (T, 4, 4) -> targets (T, K), early-stopped on a validation split
    (:func:`validation_split`; ``groups`` are the poses' trajectory ids).

    With ``loss = "vertex"`` the targets are scaled by one global factor (not per component),
    so the loss stays proportional to the vertex error: with an orthonormal basis,
    |dw|^2 = |d offsets|^2. ``"standardized"`` scales each component to unit variance, and the
    per-component scale is folded into the last layer, so inference is unchanged. An
    ``ensemble`` of m networks (one split, m initialisations and batch orders) is stored as
    one network whose layers are the members' stacked block-diagonally and whose output is
    their mean; its ``history`` and ``best_epoch`` are the first member's, ``epochs_run`` the
    most any member ran. ``schedule = "cosine"`` anneals the rate to zero over ``epochs`` and
    so runs them all (no patience stop), keeping the best state. ``progress(epoch,
    train_loss, val_loss)`` is called every epoch of every member.
    """
    feats = features(rotations)
    val, train = validation_split(len(feats), cfg, groups)
    f_mean, f_std = feats[train].mean(0), np.maximum(feats[train].std(0), 1e-6)
    if cfg.loss == "standardized":
        component_scale = np.maximum(targets[train].std(0), 1e-12)
    else:
        component_scale = np.full(targets.shape[1], max(targets[train].std(), 1e-12))
    x = (feats - f_mean) / f_std
    y = targets / component_scale
    members = [_fit_member(x, y, train, val, cfg, cfg.seed + 7919 * m, progress) for m in range(cfg.ensemble)]
    weights, biases = block_diagonal([m[0] for m in members], [m[1] for m in members])
    weights, biases, scale = fold_output_scale(weights, biases, component_scale)
    first = members[0]
    return Network(net_weights=weights, net_biases=biases, activation=cfg.activation, weight_scale=scale,
                   feature_mean=f_mean, feature_std=f_std, feature_min=feats.min(0), feature_max=feats.max(0),
                   epochs_run=max(m[2] for m in members), best_epoch=first[3], history=first[4])


def fold_output_scale(weights: list[np.ndarray], biases: list[np.ndarray], component_scale: np.ndarray):
    """(weights, biases, scale) of the network whose outputs x ``scale`` equal the given
    network's outputs x ``component_scale`` (K,): the per-component part is folded into the
    last layer, so the runtime keeps one scalar ``weight_scale``. One scale for every
    component leaves the layers untouched."""
    scale = float(component_scale.max())
    ratio = component_scale / scale
    if np.all(ratio == 1.0):
        return list(weights), list(biases), scale
    return [*weights[:-1], weights[-1] * ratio[:, None]], [*biases[:-1], biases[-1] * ratio], scale


def block_diagonal(weights: list[list[np.ndarray]], biases: list[list[np.ndarray]]):
    """The members' networks as one: the first layer's rows stacked, the hidden layers
    block-diagonal, the last layer's columns side by side and averaged."""
    import scipy.linalg

    m = len(weights)
    if m == 1:
        return list(weights[0]), list(biases[0])
    layers = len(weights[0])
    if layers == 1:  # no hidden layer: the mean of linear maps is one linear map
        return [np.mean([w[0] for w in weights], axis=0)], [np.mean([b[0] for b in biases], axis=0)]
    out_w, out_b = [np.concatenate([w[0] for w in weights], axis=0)], [np.concatenate([b[0] for b in biases])]
    for k in range(1, layers - 1):
        out_w.append(scipy.linalg.block_diag(*[w[k] for w in weights]))
        out_b.append(np.concatenate([b[k] for b in biases]))
    out_w.append(np.concatenate([w[-1] for w in weights], axis=1) / m)
    out_b.append(np.mean([b[-1] for b in biases], axis=0))
    return out_w, out_b


def _fit_member(x: np.ndarray, y: np.ndarray, train: np.ndarray, val: np.ndarray, cfg: LearnConfig, seed: int,
                progress=None):
    """One network trained with Adam on rows ``train`` of (x, y), the best state on ``val``
    kept: (weights, biases, epochs run, best epoch, history), float64."""
    import torch

    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    xt, yt = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    widths = [x.shape[1], *cfg.hidden, y.shape[1]]
    layers = []
    for k in range(len(widths) - 1):
        layers.append(torch.nn.Linear(widths[k], widths[k + 1]))
        if k < len(widths) - 2:
            layers.append(_torch_activation(cfg.activation))
    net = torch.nn.Sequential(*layers)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    if cfg.schedule == "cosine":  # annealed to zero at the last epoch: no early stop (the best state is kept)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    else:
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=max(1, cfg.patience // 4))
    gen = torch.Generator().manual_seed(seed)
    train_t, val_t = torch.as_tensor(train), torch.as_tensor(val)
    best, best_state, best_epoch, history = float("inf"), None, 0, []
    epoch = 0
    for epoch in range(1, cfg.epochs + 1):
        net.train()
        perm = train_t[torch.randperm(len(train_t), generator=gen)]
        total = 0.0
        for lo in range(0, len(perm), cfg.batch):
            idx = perm[lo:lo + cfg.batch]
            opt.zero_grad()
            loss = torch.mean((net(xt[idx]) - yt[idx]) ** 2)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        net.eval()
        with torch.no_grad():
            val_loss = float(torch.mean((net(xt[val_t]) - yt[val_t]) ** 2))
        if cfg.schedule == "plateau":
            sched.step(val_loss)
        else:
            sched.step()
        history.append((total / len(train), val_loss))
        if progress:
            progress(epoch, history[-1][0], val_loss)
        if val_loss < best:
            best, best_epoch = val_loss, epoch
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        elif epoch - best_epoch >= cfg.patience and cfg.schedule != "cosine":
            break
    net.load_state_dict(best_state)
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    return ([m.weight.detach().double().numpy().copy() for m in linears],
            [m.bias.detach().double().numpy().copy() for m in linears], epoch, best_epoch, history)


# ----------------------------------------------------------------------------- normal maps
def choose_database(weights: np.ndarray, size: int, seed: int) -> np.ndarray:
    """Indices (m,) of representative rows of ``weights`` (T, K): k-means (scikit-learn)
    in PCA-weight space, then the training pose nearest each centre (distinct poses)."""
    from sklearn.cluster import KMeans

    t = len(weights)
    if size >= t:
        return np.arange(t)
    centres = KMeans(n_clusters=size, random_state=seed, n_init=4).fit(weights).cluster_centers_
    d = np.sum((centres[:, None, :] - weights[None, :, :]) ** 2, axis=-1)
    chosen, taken = [], np.zeros(t, dtype=bool)
    for c in np.argsort(d.min(axis=1)):  # centres with a close pose first
        for cand in np.argsort(d[c]):
            if not taken[cand]:
                chosen.append(cand)
                taken[cand] = True
                break
    return np.sort(np.asarray(chosen))


def quantize(x: np.ndarray) -> np.ndarray:
    """[-1, 1] -> uint8 RG8 (the inverse of :func:`dequantize` up to rounding)."""
    return np.clip(np.rint((np.asarray(x, dtype=np.float64) + 1.0) * 127.5), 0, 255).astype(np.uint8)


def to_blocks(maps: np.ndarray, block: int) -> tuple[np.ndarray, tuple[int, int]]:
    """(m, H, W, 2) -> blocks (m, nby, nbx, b, b, 2), edge-padded to whole blocks."""
    m, h, w, c = maps.shape
    nby, nbx = -(-h // block), -(-w // block)
    padded = np.pad(maps, ((0, 0), (0, nby * block - h), (0, nbx * block - w), (0, 0)), mode="edge")
    blocks = padded.reshape(m, nby, block, nbx, block, c).transpose(0, 1, 3, 2, 4, 5)
    return blocks, (nby, nbx)


@dataclass
class VQResult:
    codebook: np.ndarray  # (C, b, b, 2) uint8
    indices: np.ndarray  # (m, nby, nbx) uint8 / uint16
    report: dict


def vq_compress(maps: np.ndarray, block: int, codebook_size: int, seed: int, fft: str = "auto") -> VQResult:
    """Cut the maps into b x b blocks, cluster them into one codebook (scikit-learn
    MiniBatchKMeans), store the codebook as RG8 and per-map block indices."""
    from sklearn.cluster import MiniBatchKMeans

    maps = np.asarray(maps, dtype=np.float64)
    m, h, w, _ = maps.shape
    blocks, (nby, nbx) = to_blocks(maps, block)
    flat = blocks.reshape(-1, block * block * 2)
    unique = np.unique(quantize(flat), axis=0)
    size = int(min(codebook_size, len(unique)))
    km = MiniBatchKMeans(n_clusters=size, random_state=seed, n_init=3, batch_size=4096, max_iter=200)
    labels = km.fit_predict(flat)
    codebook = quantize(km.cluster_centers_).reshape(size, block, block, 2)
    # Re-assign against the stored (quantised) codebook, so indices match what decodes.
    decoded_cb = dequantize(codebook).reshape(size, -1)
    labels = _nearest_rows(flat, decoded_cb)
    index_dtype = np.uint8 if size <= 256 else np.uint16
    indices = labels.reshape(m, nby, nbx).astype(index_dtype)
    decoded = dequantize(codebook)[indices].transpose(0, 1, 3, 2, 4, 5).reshape(m, nby * block, nbx * block, 2)[:, :h, :w]
    return VQResult(codebook, indices, vq_report(maps, decoded, codebook, indices, fft))


def _nearest_rows(x: np.ndarray, centres: np.ndarray, chunk: int = 65536) -> np.ndarray:
    c2 = np.sum(centres * centres, axis=1)
    out = np.empty(len(x), dtype=np.int64)
    for lo in range(0, len(x), chunk):
        part = x[lo:lo + chunk]
        out[lo:lo + chunk] = np.argmin(c2[None, :] - 2.0 * part @ centres.T, axis=1)
    return out


def vq_report(original: np.ndarray, decoded: np.ndarray, codebook: np.ndarray, indices: np.ndarray, fft: str) -> dict:
    """Bytes (from the arrays actually stored) and error of the compressed database."""
    m, h, w, _ = original.shape
    texels = m * h * w
    stored = int(codebook.nbytes + indices.nbytes)
    err = angular_error_deg(decoded, original)
    mse = float(np.mean((decoded - original) ** 2))
    freq, power, count = radial_power_spectrum(np.moveaxis(decoded - original, -1, 1), bins=12, backend=fft)
    energy = power * count
    return {
        "maps": m, "height": h, "width": w, "codebook_entries": int(len(codebook)),
        "block": int(codebook.shape[1]), "index_bytes_each": int(indices.dtype.itemsize),
        "bytes_bc5": texels, "bytes_rg8": 2 * texels, "bytes_compressed": stored,
        "ratio_vs_bc5": texels / stored, "ratio_vs_rg8": 2 * texels / stored,
        "mean_angular_error_deg": float(err.mean()), "max_angular_error_deg": float(err.max()),
        "psnr_db": float(10.0 * np.log10(4.0 / max(mse, 1e-300))),  # peak-to-peak range 2
        "error_spectrum": {"frequency_cycles_per_texel": freq.tolist(), "power": power.tolist()},
        "error_energy_above_quarter_cycle": float(energy[freq > 0.25].sum() / max(energy.sum(), 1e-300)),
    }
