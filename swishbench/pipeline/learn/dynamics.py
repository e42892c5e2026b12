"""Learning the ``dynamics`` stage: a recurrent model of the dynamic residual in the PCA subspace.

The bake's /dynamic group holds whole animations simulated with the cloth's state carried
(pipeline/bake/dynamic.py). Per frame, the residual is what the stateless deformer misses
in the subspace: r(t) = P(offsets(t)) - SwishNet(rotations(t)). The model of
kernels/numpy_dynamics.py (Holden et al. 2019's formulation, with a linear damped-oscillator
part beside the nonlinear one) is trained on **rollouts**: each training animation run from a
cold start on its own predictions, the loss the mean squared residual error over every
frame (vertex space: the basis is orthonormal), so what it learns is what the runtime runs,
errors fed back included, not a one-step teacher-forced fit (that compounds its error when
rolled out; the rollout fit measured 8.2 mm against the linear part's 10.9 on the loose hem,
docs/guide/dynamics.md).

Torch is imported here only; the result is stored as numpy arrays in the model file.
"""

from __future__ import annotations

import numpy as np

from swishbench.config import DynamicsLearnConfig
from swishbench.errors import SwishbenchError
from swishbench.kernels.numpy_dynamics import N_FEATURES, input_width
from swishbench.kernels.numpy_runtime import features
from swishbench.pipeline.learn.evaluate import dynamic_set  # noqa: F401 (the training set's reader)
from swishbench.pipeline.learn.model import DynamicsWeights


def pca_rows(static_offsets: np.ndarray, dynamic: dict | None, cfg: DynamicsLearnConfig):
    """The PCA's rows and their weights: the per-pose offsets, each weighted
    ``static_weight``, and every ``pca_every``-th dynamic training frame (weight 1), so the
    basis spans the swing as well as the poses; (rows, None) without dynamic animations."""
    if dynamic is None:
        return static_offsets, None
    frames = dynamic["offsets"][:, ::cfg.pca_every].reshape(-1, static_offsets.shape[1])
    rows = np.concatenate([static_offsets, frames])
    weights = np.concatenate([np.full(len(static_offsets), cfg.static_weight), np.ones(len(frames))])
    return rows, weights


def fit_dynamics(predict, project, dynamic: dict, cfg: DynamicsLearnConfig, progress=None) -> tuple[DynamicsWeights, dict]:
    """Train the recurrent model on the animations of ``dynamic`` (:func:`dynamic_set`):
    ``predict(rotations (T, 4, 4))`` the stateless weights (T, K), ``project(offsets (T, 3N))``
    the true weights. Returns the model and a report (losses, the linear part's spectral
    radius). ``progress(step, steps, loss)`` each step."""
    import torch

    rot, fps = dynamic["rotations"], dynamic["fps"]
    a, t = rot.shape[:2]
    if t < 3:
        raise SwishbenchError(f"learn dynamics: animations of {t} frames are too short (need >= 3)")
    stateless = np.stack([predict(rot[i]) for i in range(a)])
    residual = np.stack([project(dynamic["offsets"][i]) for i in range(a)]) - stateless  # (A, T, K)
    k = residual.shape[2]
    feats = np.stack([features(rot[i]) for i in range(a)])  # (A, T, 12)
    step = np.diff(feats, axis=1)  # per-frame feature change
    velocity = step * fps
    v_lim = cfg.limit_margin * np.abs(velocity).max(axis=(0, 1))
    r_lim = cfg.limit_margin * np.abs(residual).max(axis=(0, 1))
    dyn = DynamicsWeights(
        fps=fps, residual_scale=float(max(residual.std(), 1e-9)),
        velocity_std=np.maximum(velocity.reshape(-1, N_FEATURES).std(0), 1e-6),
        feature_mean=feats.reshape(-1, N_FEATURES).mean(0),
        feature_std=np.maximum(feats.reshape(-1, N_FEATURES).std(0), 1e-6),
        feature_min=feats.reshape(-1, N_FEATURES).min(0), feature_max=feats.reshape(-1, N_FEATURES).max(0),
        velocity_limit=np.maximum(v_lim, 1e-6), residual_limit=np.maximum(r_lim, 1e-9),
        teleport_rad=float(cfg.teleport_factor * np.abs(step).max()),
        skip_weight=np.zeros((k, input_width(k))), skip_bias=np.zeros(k), net_weights=[], net_biases=[])

    torch.manual_seed(cfg.seed)
    dt = torch.float32
    d_in = input_width(k)
    widths = [d_in, *cfg.hidden, k]
    layers = [torch.nn.Linear(i, o, dtype=dt) for i, o in zip(widths[:-1], widths[1:])]
    torch.nn.init.zeros_(layers[-1].weight)  # the correction starts at zero: training starts stateless
    torch.nn.init.zeros_(layers[-1].bias)
    skip = torch.nn.Linear(d_in, k, dtype=dt)
    torch.nn.init.zeros_(skip.weight)
    torch.nn.init.zeros_(skip.bias)
    params = [p for m in (*layers, skip) for p in m.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.iterations)
    tensor = lambda x: torch.as_tensor(np.asarray(x), dtype=dt)  # noqa: E731
    s = dyn.residual_scale
    f_all, target = tensor(feats), tensor(residual)
    fm, fs, vs, vl, rl, f_lo, f_hi = (tensor(getattr(dyn, n)) for n in (
        "feature_mean", "feature_std", "velocity_std", "velocity_limit", "residual_limit", "feature_min", "feature_max"))

    def net(x):
        h = x
        for i, layer in enumerate(layers):
            h = layer(h)
            if i < len(layers) - 1:
                h = torch.nn.functional.elu(h)
        return h + skip(x)

    def rollout():
        # the stage of kernels/numpy_dynamics.py, frame by frame, from a cold start
        r1 = r2 = torch.zeros(a, k, dtype=dt)
        f1 = f2 = f_all[:, 0]
        out = []
        for i in range(t):
            f = f_all[:, i]
            v0 = torch.clamp((f - f1) * fps, -vl, vl)
            v1 = torch.clamp((f1 - f2) * fps, -vl, vl)
            x = torch.cat([r1 / s, r2 / s, v0 / vs, v1 / vs, (torch.clamp(f, f_lo, f_hi) - fm) / fs], dim=1)
            r = torch.clamp(s * net(x), -rl, rl)
            out.append(r)
            r1, r2, f1, f2 = r, r1, f, f1
        return torch.stack(out, 1)

    scale2 = float(np.mean(residual ** 2)) or 1.0
    losses = []
    for it in range(cfg.iterations):
        loss = torch.mean((rollout() - target) ** 2) / scale2
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress:
            progress(it + 1, cfg.iterations, losses[-1])
    as_np = lambda p: p.detach().numpy().astype(np.float64)  # noqa: E731
    dyn.net_weights = [as_np(m.weight) for m in layers]
    dyn.net_biases = [as_np(m.bias) for m in layers]
    dyn.skip_weight, dyn.skip_bias = as_np(skip.weight), as_np(skip.bias)
    report = {"animations": int(a), "frames": int(t), "loss_first": losses[0], "loss_last": losses[-1],
              "linear_spectral_radius": linear_radius(dyn), "parameters": dyn.parameter_count()}
    return dyn, report


def linear_radius(dyn: DynamicsWeights) -> float:
    """Spectral radius of the linear part's recurrence r(t) = A1 r(t-1) + A2 r(t-2) (its
    companion matrix): below 1, the linear oscillator decays on its own. A model without
    hidden layers is linear whole: its one layer adds to the skip."""
    k = dyn.components
    linear = dyn.skip_weight + (dyn.net_weights[0] if len(dyn.net_weights) == 1 else 0.0)
    a1, a2 = linear[:, :k], linear[:, k:2 * k]
    companion = np.block([[a1, a2], [np.eye(k), np.zeros((k, k))]])
    return float(np.abs(np.linalg.eigvals(companion)).max())
