"""`swishbench sweep`: the speed/accuracy trade of a scene, measured point by point.

Each point of the sweep (:mod:`swishbench.harness.scene.sweep_spec`) is the scene with some
settings changed. Points are grouped by the models they need: a point that differs only
in runtime settings (precision, decay, players) reuses its group's models, held-out poses
and the machine's rates; models are cached by what produced them (the learn hash, beside
the bake), so a repeated sweep trains nothing and says so, and points that differ only in
the normal-map database or its VQ reuse one trained network (see
:func:`swishbench.pipeline.learn.train.train_asset`). Every point is measured by the same code
as ``swishbench run`` (:func:`swishbench.harness.session.measure_scene`), per backend column;
a column whose backend lacks a point's precision sits that point out, said so in the row.

The result (``swishbench.sweep/1``): one row per (point, column) with the per-player cost
of every stage and the frame (median, IQR), the major allocations, the accuracy on the
held-out poses and the model's own figures (explained variance, VQ ratio), the Pareto
fronts per column (cost vs vertex error, cost vs normal error, memory vs normal error)
and the answers to the budget queries.
"""

from __future__ import annotations

import datetime
import time

from swishbench.backends.placement import parse_placement
from swishbench.backends.registry import get_backend
from swishbench.harness.measure.memory_model import MAJOR
from swishbench.harness.scene import artifacts as art_mod
from swishbench.harness.scene.spec import BackendSpec, Scene, assets_config
from swishbench.harness.scene.sweep_spec import AXES, SweepSpec
from swishbench.harness.stats import pareto
from swishbench.machine import machine_info

SCHEMA = "swishbench.sweep/1"
FRONTS = {  # name -> (cost key, error key)
    "cost_vertex": ("frame_per_player_us", "vertex_rmse_mm"),
    "cost_normal": ("frame_per_player_us", "normal_mean_deg"),
    "memory_normal": ("memory_bytes", "normal_mean_deg"),
}


# ----------------------------------------------------------------------------- points
def point_scene(scene: Scene, values: dict) -> Scene:
    """The scene with a point's learning, bake and runtime settings (not its precision)."""
    rt, upd = scene.runtime, {}
    for key in ("components", "database_size", "vq_block", "vq_codebook", "decay"):
        if key in values:
            upd[key] = values[key]
    if "hidden_width" in values or "hidden_depth" in values:
        base = rt.hidden or [128, 128]
        upd["hidden"] = [int(values.get("hidden_width", base[0]))] * int(values.get("hidden_depth", len(base)))
    if "texture" in values:
        w, _, h = values["texture"].partition("x")
        upd["textures"] = rt.textures.model_copy(update={"width": int(w), "height": int(h)})
    out = scene.model_copy(update={"runtime": rt.model_copy(update=upd)})
    if "players" in values:
        out = out.with_players(int(values["players"]))
    return out


def point_columns(specs: list[BackendSpec], values: dict) -> tuple[list[BackendSpec], dict[str, str]]:
    """The columns that run a point (with its precision) and, for the others, why not.

    The precision applies to every part of a column but a numpy part of a mixed placement
    (the float64 oracle stays float64); a column whose other parts lack it sits out."""
    if "precision" not in values:
        return list(specs), {}
    dtype, run, skipped = values["precision"], [], {}
    for spec in specs:
        places = list(dict.fromkeys(spec.stage_placement().values()))
        mixed = len(places) > 1
        per = {w: ("float64" if mixed and parse_placement(w)[0] == "numpy" else dtype) for w in places}
        lacking = sorted({parse_placement(w)[0] for w, d in per.items() if d not in get_backend(parse_placement(w)[0]).dtypes})
        if lacking:
            skipped[spec.name] = f"no {dtype} on {', '.join(lacking)}"
        else:
            run.append(spec.model_copy(update={"precision": per if mixed else dtype}))
    return run, skipped


def model_key(values: dict) -> tuple:
    """Points with equal keys need the same models."""
    return tuple(sorted((k, v) for k, v in values.items() if AXES[k].kind != "runtime"))


# ----------------------------------------------------------------------------- rows
def model_figures(models: dict, evals: dict | None = None) -> dict:
    """Explained variance at K (mean over assets), the VQ ratio against BC5 (all assets) and
    the PCA truncation error on the held-out poses: the rest-frame offsets against their
    projection on the K-basis [mm, RMSE over vertices], the floor no network can beat."""
    import numpy as np

    ev = [float(m.pca_explained[m.components - 1]) for m in models.values()]
    bc5 = sum(len(m.vq_indices) * m.map_shape[0] * m.map_shape[1] for m in models.values())
    stored = sum(m.vq_codebook.nbytes + m.vq_indices.nbytes for m in models.values())
    out = {"explained_variance": sum(ev) / len(ev), "vq_ratio_vs_bc5": bc5 / stored if stored else None}
    sq, n = 0.0, 0
    for asset, m in models.items():
        x = (evals or {}).get(asset, {}).get("offsets")
        if x is None or not len(x):
            continue
        flat = x.reshape(len(x), -1) - m.pca_mean
        resid = flat - (flat @ m.pca_basis.T) @ m.pca_basis
        sq += float(np.sum(resid ** 2))
        n += resid.size // 3
    out["pca_truncation_rmse_mm"] = 1e3 * (sq / n) ** 0.5 if n else None
    return out


def column_row(index: int, values: dict, b: dict, models: dict, cached: bool, evals: dict | None = None) -> dict:
    stages = {s["stage"]: s for s in b["stages"]}
    frame = stages["frame"]
    acc = b.get("accuracy") or {}
    dev = acc.get("reference_deviation") or {}
    major = {k: 0 for k in MAJOR}
    from swishbench.backends.base import ALLOCATION_NAMES

    for a in b["allocations"]:
        for k in MAJOR:
            if a["name"].split(" [")[0] == ALLOCATION_NAMES[k]:
                major[k] += a["total_bytes"]
    return {
        "point": index, "values": values, "backend": b["name"], "precision": b["precision"],
        "compute_precision": b.get("compute_precision"), "players": frame["players"],
        "frame_per_player_us": frame["per_player_us"], "frame_iqr_per_player_us": frame["iqr_us"] / frame["players"],
        "stages": {k: {"per_player_us": s["per_player_us"], "iqr_per_player_us": s["iqr_us"] / s["players"]}
                   for k, s in stages.items()},
        "memory_bytes": int(sum(major.values())), "memory": major,
        "vertex_rmse_mm": acc.get("vertex_rmse_mm"), "vertex_rmse_ci_mm": acc.get("vertex_rmse_ci_mm"),
        "vertex_max_mm": acc.get("vertex_max_mm"), "normal_mean_deg": acc.get("normal_mean_deg"),
        "normal_max_deg": acc.get("normal_max_deg"),
        "reference_vertex_max_mm": dev.get("vertex_max_mm"), "reference_normal_mean_deg": dev.get("normal_mean_deg"),
        "temporal": acc.get("temporal"),
        "model": {**model_figures(models, evals), "cached": cached},
    }


def mark_fronts(rows: list[dict]) -> dict:
    """Mark each row's membership of its column's fronts; returns the fronts by column."""
    fronts: dict[str, dict[str, list[int]]] = {}
    for name in dict.fromkeys(r["backend"] for r in rows):
        mine = [r for r in rows if r["backend"] == name and not r.get("skipped")]
        fronts[name] = {}
        for front, (ck, ek) in FRONTS.items():
            on = pareto.pareto_front(mine, lambda r: r.get(ck), lambda r: r.get(ek))
            for r, flag in zip(mine, on):
                r.setdefault("pareto", {})[front] = bool(flag)
            fronts[name][front] = [r["point"] for r, flag in zip(mine, on) if flag]
    return fronts


def budget_answers(rows: list[dict], budget_mm: float | None, budget_us: float | None) -> list[dict]:
    out = []
    for name in dict.fromkeys(r["backend"] for r in rows):
        mine = [r for r in rows if r["backend"] == name and not r.get("skipped")]
        if budget_mm is not None:
            best = pareto.fastest_within(mine, lambda r: r["frame_per_player_us"], lambda r: r["vertex_rmse_mm"],
                                         budget_mm)
            out.append({"backend": name, "query": "fastest within", "budget": budget_mm, "unit": "mm vertex RMSE",
                        "point": None if best is None else best["point"]})
        if budget_us is not None:
            best = pareto.most_accurate_within(mine, lambda r: r["frame_per_player_us"],
                                               lambda r: r["vertex_rmse_mm"], budget_us)
            out.append({"backend": name, "query": "most accurate within", "budget": budget_us,
                        "unit": "us per player (frame)", "point": None if best is None else best["point"]})
    return out


# ----------------------------------------------------------------------------- the run
def run_sweep(prepared, spec: SweepSpec, budget_mm=None, budget_us=None, progress=None, on_models=None) -> dict:
    """Measure every point of ``spec`` on the prepared scene's columns."""
    from swishbench.harness import session

    t0 = time.perf_counter()
    scene, points = prepared.scene, spec.points()
    groups: dict[tuple, dict] = {}
    rates: dict = {}
    rows: list[dict] = []
    trained = cached = 0
    for i, values in enumerate(points):
        sc = point_scene(scene, values)
        key = model_key(values)
        if key not in groups:
            cfg = assets_config(sc, prepared.source)
            p = session.Prepared(sc, prepared.source, cfg, prepared.specs, prepared.root)
            found = {a: art_mod.locate(cfg, a, prepared.root).model_cached for a in sc.assets()}
            arts = session.ensure_artifacts(p)
            n_cached = sum(found.values())
            trained, cached = trained + len(found) - n_cached, cached + n_cached
            if on_models:
                on_models(values, found)
            data = session.load_scene_data(p, arts, rates)
            groups[key] = {"cfg": cfg, "data": data, "cached": all(found.values()), "arts": arts}
        group = groups[key]
        columns, skipped = point_columns(prepared.specs, values)
        p = session.Prepared(sc, prepared.source, group["cfg"], columns, prepared.root)
        results = session.measure_scene(p, group["data"], sc) if columns else []
        for b in results:
            rows.append(column_row(i, values, b, group["data"].models, group["cached"], group["data"].evals))
        for name, why in skipped.items():
            rows.append({"point": i, "values": values, "backend": name, "skipped": why})
        if progress:
            progress(i + 1, len(points))
    fronts = mark_fronts(rows)
    return {
        "schema": SCHEMA,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "scene": {"name": scene.scene.name, "source": str(prepared.source), "players": scene.total_players,
                  "assets": scene.assets()},
        "axes": spec.axes(), "mode": spec.mode, "points": points, "rows": rows, "fronts": fronts,
        "budgets": budget_answers(rows, budget_mm, budget_us),
        "models": {"trained": trained, "cached": cached},
        "artifacts": [a.as_dict() for g in groups.values() for a in g["arts"].values()],
        "rates": rates,
        "wall_s": time.perf_counter() - t0,
    }
