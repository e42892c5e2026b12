"""What each backend and precision buys: accuracy against the baked ground truth, and the
deviation from the numpy float64 reference on the same inputs.

For every asset, the held-out (test) poses of its bake -- whole trajectories the model
never saw (the bake splits by trajectory) -- are run through a runtime of the backend's
placement with the temporal filter off (decay 0) and no drama, so each output is the
answer for that pose alone: skinned in-game positions against the baked sim positions of
the in-game vertices (mm), and the unpacked normal map against the pose's own baked map
(degrees). The same poses through the numpy reference give the deviation. Figures come
per pose source (animation frames, Sobol samples) with 95 % bootstrap confidence
intervals over poses, since a test set of ~100 poses leaves the mean uncertain and the
maximum noisy.

The **dynamic** figure (scenes whose players run the learned dynamics stage) plays the
bake's held-out dynamic animations through the column's frame, each from a cold start,
against the simulated frames, beside the stateless float64 deformer on the same frames.

The **temporal** figure plays the test animations frame by frame at the scene's decay
(what a game sees: the filter blends the previous frame's texture in) and compares each
frame's texture with that frame's baked map, beside the same frames at decay 0: the
difference is what the filter costs in degrees while it softens the pops.
"""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Layout
from swishbench.backends.placement import build_runtime
from swishbench.kernels import numpy_runtime as ref
from swishbench.kernels.numpy_mesh import angular_error_deg

MAX_POSES = 256  # test poses per asset (a runtime of that many players)
BOOTSTRAP_RESAMPLES = 2000
SOURCES = {0: "animation", 1: "sobol", 2: "file"}


def _reference(model, q, mesh: bool, normals: bool) -> dict:
    w = ref.inference(q, model)
    out = {"weights": w}
    if mesh:
        out["positions"] = ref.deform(w, q, model)[0]
    if normals:
        idx = ref.select(w, model.db_keys)
        out["textures"] = ref.unpack(idx, model, np.zeros((len(q), *model.map_shape, 2)), 0.0)
    return out


def asset_accuracy(model, eval_set: dict, placement, dtypes, options, mesh: bool, normals: bool,
                   decay: float = 0.0) -> dict:
    """Per-pose errors of one asset (combined over assets by :func:`combine`)."""
    q = eval_set["rotations"][:MAX_POSES]
    p = len(q)
    layout = Layout(p, p if mesh else 0, p if normals else 0)
    rt = build_runtime(model, placement, p, dtype=dtypes, decay=0.0, options=options, layout=layout)
    rt.set_rotations(q)
    rt.frame()
    rt.synchronize()
    want = _reference(model, q, mesh, normals)
    acc = {"poses": p, "source": np.asarray(eval_set.get("source", np.ones(p)))[:p].astype(int)}
    if mesh:
        pos = rt.read("positions")
        d_truth = np.linalg.norm(pos - eval_set["positions"][:p], axis=-1)
        d_ref = np.linalg.norm(pos - want["positions"], axis=-1)
        acc.update(vertex_sq=np.sum(d_truth ** 2, axis=1), vertex_n=d_truth.shape[1], vertex_max=d_truth.max(axis=1),
                   ref_vertex_max=float(d_ref.max()))
    if normals:
        tex = rt.read("textures")
        err = angular_error_deg(tex, eval_set["maps"][:p]).reshape(p, -1)
        dev = angular_error_deg(tex, want["textures"]).reshape(p, -1)
        acc.update(normal_mean=err.mean(axis=1), normal_max=err.max(axis=1), ref_normal_max=float(dev.max()),
                   ref_normal_mean=float(dev.mean()))
        if decay > 0.0:
            acc["temporal"] = temporal_accuracy(model, eval_set, placement, dtypes, options, decay)
    return acc


def _test_animations(eval_set: dict) -> list[np.ndarray]:
    """Row indices of each test animation's frames in order (trajectories of source 0
    whose frames are all clean and consecutive), all cut to the shortest one's length."""
    if "trajectory" not in eval_set:
        return []
    source, traj, frame = eval_set["source"], eval_set["trajectory"], eval_set["frame"]
    runs = []
    for t in np.unique(traj[source == 0]):
        rows = np.flatnonzero((traj == t) & (source == 0))
        rows = rows[np.argsort(frame[rows])]
        if len(rows) >= 3 and np.all(np.diff(frame[rows]) == 1):
            runs.append(rows)
    if not runs:
        return []
    n = min(len(r) for r in runs)
    return [r[:n] for r in runs]


def temporal_accuracy(model, eval_set: dict, placement, dtypes, options, decay: float) -> dict | None:
    """Normal-map error over the test animations played in order at ``decay``, beside decay 0."""
    runs = _test_animations(eval_set)
    if not runs:
        return None
    frames = np.stack(runs, axis=1)  # (F, A): row of animation a at frame f
    a = frames.shape[1]
    layout = Layout(a, 0, a)
    out = {}
    for d in (decay, 0.0):
        rt = build_runtime(model, placement, a, dtype=dtypes, decay=d, options=options, layout=layout)
        first = eval_set["rotations"][frames[0]]
        w = ref.inference(first, model)
        rt.write("textures", ref.unpack(ref.select(w, model.db_keys), model, np.zeros((a, *model.map_shape, 2)), 0.0))
        errors = []
        for f in range(1, len(frames)):
            rt.set_rotations(eval_set["rotations"][frames[f]])
            rt.frame()
            rt.synchronize()
            errors.append(angular_error_deg(rt.read("textures"), eval_set["maps"][frames[f]]).mean())
        out[d] = float(np.mean(errors))
    return {"decay": float(decay), "animations": int(a), "frames": int(len(frames) - 1),
            "normal_mean_deg": out[decay], "normal_mean_decay0_deg": out[0.0]}


DYNAMIC_SKIP_S = 0.5  # the dynamic figure leaves out each animation's first half second (its cold start)


def dynamic_accuracy(model, test: dict, placement, dtypes, options) -> dict:
    """Vertex error [mm] of the column's own frame (inference, dynamics, deform) over the
    bake's held-out dynamic animations ``test`` (pipeline.learn.evaluate.dynamic_set), every
    animation a player played from a cold start as a game plays it, against the simulated
    frames (the skinning of the baked offsets); beside it the stateless float64 reference on
    the same frames. RMSE over the frames after DYNAMIC_SKIP_S, with a 95 % bootstrap
    interval over animations for the column and for its ratio to the stateless figure."""
    rot, offsets = test["rotations"][:MAX_POSES], test["offsets"][:MAX_POSES]
    a, t = rot.shape[:2]
    skip = min(int(round(DYNAMIC_SKIP_S * test["fps"])), t - 1)
    layout = Layout(a, a, 0, stages=("inference", "dynamics", "deform"), dynamic=a)
    rt = build_runtime(model, placement, a, dtype=dtypes, decay=0.0, options=options, layout=layout)
    sq, sq0 = np.empty((a, t)), np.empty((a, t))
    for f in range(t):
        q = rot[:, f]
        rt.set_rotations(q)
        rt.frame()
        rt.synchronize()
        w = ref.inference(q, model)
        truth, _ = ref.deform(w, q, model, offsets=offsets[:, f].reshape(a, -1, 3))
        sq[:, f] = np.mean(np.sum((rt.read("positions") - truth) ** 2, axis=-1), axis=-1)
        sq0[:, f] = np.mean(np.sum((ref.deform(w, q, model)[0] - truth) ** 2, axis=-1), axis=-1)
    per, per0 = sq[:, skip:].mean(axis=1), sq0[:, skip:].mean(axis=1)  # per animation, after the cold start
    return {**_dynamic_figures(per, per0), "frames": int(t), "skip_frames": int(skip), "_sq": per, "_sq0": per0}


def _dynamic_figures(per: np.ndarray, per0: np.ndarray) -> dict:
    """RMSE [mm] of the animations' mean squared errors ``per`` (the column's) and ``per0``
    (stateless), with 95 % bootstrap intervals over animations for the column and the ratio."""
    rmse = lambda rows: 1e3 * np.sqrt(per[rows].mean())  # noqa: E731
    ratio = lambda rows: np.sqrt(per[rows].mean() / per0[rows].mean())  # noqa: E731
    every = np.arange(len(per))
    return {"animations": int(len(per)), "rmse_mm": float(rmse(every)), "rmse_ci_mm": _bootstrap_ci(rmse, len(per), 2),
            "stateless_rmse_mm": float(1e3 * np.sqrt(per0.mean())),
            "ratio": float(ratio(every)), "ratio_ci": _bootstrap_ci(ratio, len(per), 2)}


def _combine_dynamic(parts: list[dict]) -> dict | None:
    """The dynamic figure over every asset with one (animations pooled)."""
    dyn = [d for d in parts if d]
    if not dyn:
        return None
    pooled = _dynamic_figures(np.concatenate([d["_sq"] for d in dyn]), np.concatenate([d["_sq0"] for d in dyn]))
    return {**pooled, "frames": min(d["frames"] for d in dyn), "skip_frames": max(d["skip_frames"] for d in dyn)}


def _bootstrap_ci(stat, n: int, seed: int = 0) -> list[float]:
    """95 % percentile bootstrap interval of ``stat(rows)`` over ``n`` poses."""
    if n < 2:
        return [float("nan"), float("nan")]
    rng = np.random.default_rng(seed)
    values = [stat(rng.integers(0, n, n)) for _ in range(BOOTSTRAP_RESAMPLES)]
    lo, hi = np.percentile(values, [2.5, 97.5])
    return [float(lo), float(hi)]


def _figures(vertex_sq, vertex_n, vertex_max, normal_mean, normal_max) -> dict:
    out = {"poses": int(max(len(vertex_sq), len(normal_mean)))}
    if len(vertex_sq):
        rmse = lambda rows: 1e3 * np.sqrt(vertex_sq[rows].sum() / (vertex_n[rows].sum()))  # noqa: E731
        every = np.arange(len(vertex_sq))
        out.update(vertex_rmse_mm=float(rmse(every)), vertex_rmse_ci_mm=_bootstrap_ci(rmse, len(vertex_sq)),
                   vertex_max_mm=float(1e3 * vertex_max.max()),
                   vertex_p95_pose_max_mm=float(1e3 * np.percentile(vertex_max, 95)))
    if len(normal_mean):
        mean = lambda rows: float(normal_mean[rows].mean())  # noqa: E731
        out.update(normal_mean_deg=float(normal_mean.mean()), normal_mean_ci_deg=_bootstrap_ci(mean, len(normal_mean), 1),
                   normal_max_deg=float(normal_max.max()))
    return out


def combine(parts: list[dict]) -> dict:
    """Scene-wide figures (None where no player of the scene uses that output), overall and
    per pose source, with bootstrap confidence intervals."""
    def cat(key, dtype=float):
        arrays = [np.asarray(a[key], dtype=dtype) for a in parts if key in a]
        return np.concatenate(arrays) if arrays else np.zeros(0, dtype)

    def per_pose_n(a):
        return np.full(len(a["vertex_sq"]), a["vertex_n"]) if "vertex_sq" in a else np.zeros(0)

    source_v = np.concatenate([a["source"] for a in parts if "vertex_sq" in a] or [np.zeros(0, int)])
    source_n = np.concatenate([a["source"] for a in parts if "normal_mean" in a] or [np.zeros(0, int)])
    vsq, vmax, vn = cat("vertex_sq"), cat("vertex_max"), np.concatenate([per_pose_n(a) for a in parts] or [np.zeros(0)])
    nmean, nmax = cat("normal_mean"), cat("normal_max")
    overall = _figures(vsq, vn, vmax, nmean, nmax)
    by_source = {}
    for code, name in SOURCES.items():
        sv, sn = source_v == code, source_n == code
        if sv.any() or sn.any():
            by_source[name] = _figures(vsq[sv], vn[sv], vmax[sv], nmean[sn], nmax[sn])
    temporal = [a["temporal"] for a in parts if a.get("temporal")]
    has_v, has_n = len(vsq) > 0, len(nmean) > 0
    return {
        "test_poses": int(sum(a["poses"] for a in parts)),
        "vertex_rmse_mm": overall.get("vertex_rmse_mm"), "vertex_rmse_ci_mm": overall.get("vertex_rmse_ci_mm"),
        "vertex_max_mm": overall.get("vertex_max_mm"),
        "normal_mean_deg": overall.get("normal_mean_deg"), "normal_mean_ci_deg": overall.get("normal_mean_ci_deg"),
        "normal_max_deg": overall.get("normal_max_deg"),
        "by_source": by_source,
        "dynamic": _combine_dynamic([a.get("dynamic") for a in parts]),
        "temporal": temporal[0] if len(temporal) == 1 else (
            {"decay": temporal[0]["decay"], "animations": sum(t["animations"] for t in temporal),
             "frames": temporal[0]["frames"],
             "normal_mean_deg": float(np.mean([t["normal_mean_deg"] for t in temporal])),
             "normal_mean_decay0_deg": float(np.mean([t["normal_mean_decay0_deg"] for t in temporal]))}
            if temporal else None),
        "reference_deviation": {
            "vertex_max_mm": float(1e3 * max(a.get("ref_vertex_max", 0.0) for a in parts)) if has_v else None,
            "normal_mean_deg": float(np.mean([a["ref_normal_mean"] for a in parts if "ref_normal_mean" in a]))
            if has_n else None,
            "normal_max_deg": float(max(a.get("ref_normal_max", 0.0) for a in parts)) if has_n else None,
        },
    }
