"""What each backend and precision buys: accuracy against the baked ground truth, and the
deviation from the numpy float64 reference on the same inputs.

For every asset, the held-out (test) poses of its bake are run through a runtime of the
backend's placement with the temporal filter off (decay 0) and no drama, so each output
is the answer for that pose alone: skinned in-game positions against the baked sim
positions of the in-game vertices (mm), and the unpacked normal map against the pose's own
baked map (degrees). The same poses through the numpy reference give the deviation.
"""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Layout
from swishbench.backends.placement import build_runtime
from swishbench.kernels import runtime_numpy as ref
from swishbench.pipeline.normalmap import angular_error_deg

MAX_POSES = 256  # test poses per asset (a runtime of that many players)


def _reference(model, q, mesh: bool, normals: bool) -> dict:
    w = ref.inference(q, model)
    out = {"weights": w}
    if mesh:
        out["positions"] = ref.deform(w, q, model)[0]
    if normals:
        idx = ref.select(w, model.db_keys)
        out["textures"] = ref.unpack(idx, model, np.zeros((len(q), *model.map_shape, 2)), 0.0)
    return out


def asset_accuracy(model, eval_set: dict, placement, dtypes, options, mesh: bool, normals: bool) -> dict:
    """Raw error sums of one asset (combined over assets by :func:`combine`)."""
    q = eval_set["rotations"][:MAX_POSES]
    p = len(q)
    layout = Layout(p, p if mesh else 0, p if normals else 0)
    rt = build_runtime(model, placement, p, dtype=dtypes, decay=0.0, options=options, layout=layout)
    rt.set_rotations(q)
    rt.frame()
    rt.synchronize()
    want = _reference(model, q, mesh, normals)
    acc = {"poses": p}
    if mesh:
        pos = rt.read("positions")
        d_truth = np.linalg.norm(pos - eval_set["positions"][:p], axis=-1)
        d_ref = np.linalg.norm(pos - want["positions"], axis=-1)
        acc.update(vertex_sq_sum=float(np.sum(d_truth ** 2)), vertex_n=int(d_truth.size), vertex_max=float(d_truth.max()),
                   ref_vertex_max=float(d_ref.max()))
    if normals:
        tex = rt.read("textures")
        err = angular_error_deg(tex, eval_set["maps"][:p])
        dev = angular_error_deg(tex, want["textures"])
        acc.update(normal_sum=float(err.sum()), normal_n=int(err.size), normal_max=float(err.max()),
                   ref_normal_max=float(dev.max()), ref_normal_sum=float(dev.sum()))
    return acc


def combine(parts: list[dict]) -> dict:
    """Scene-wide figures (None where no player of the scene uses that output)."""
    def total(key):
        return sum(a.get(key, 0.0) for a in parts)

    n_v, n_n = total("vertex_n"), total("normal_n")
    return {
        "test_poses": int(total("poses")),
        "vertex_rmse_mm": float(1e3 * np.sqrt(total("vertex_sq_sum") / n_v)) if n_v else None,
        "vertex_max_mm": float(1e3 * max(a.get("vertex_max", 0.0) for a in parts)) if n_v else None,
        "normal_mean_deg": float(total("normal_sum") / n_n) if n_n else None,
        "normal_max_deg": float(max(a.get("normal_max", 0.0) for a in parts)) if n_n else None,
        "reference_deviation": {
            "vertex_max_mm": float(1e3 * max(a.get("ref_vertex_max", 0.0) for a in parts)) if n_v else None,
            "normal_mean_deg": float(total("ref_normal_sum") / n_n) if n_n else None,
            "normal_max_deg": float(max(a.get("ref_normal_max", 0.0) for a in parts)) if n_n else None,
        },
    }
