"""The learning curve: held-out vertex error against the number of training poses.

The asset's own bake gives the **test set** (its held-out trajectories: fixed for every
size, and the same as `swishbench eval`'s) and its training poses. A second bake adds
training poses in the same mix up to the largest size: frames of further learning
animations (a random stream of their own) and the continuation of the config's Sobol
sequence (no point repeated). Every size trains on the first n poses of one seeded order
of that pool (so the sizes are nested) with the config's ``[learn]`` settings, K capped
at n, and is evaluated as `eval` does: the skinned in-game positions against the baked
ones, overall and by pose source, with the PCA floor (the test offsets projected on that
size's basis).

A power law ``rmse = a * n ** -b`` is fitted to the sizes in log-log; its intervals, the
sizes' and the answer to "poses needed for X mm" come from one paired bootstrap over the
test poses (each resample is used at every size). They cover the test set's sampling, not
the training's seed (``seeds`` > 1 trains each size that often and reports the spread).

Each size's result is written (atomically) beside the bakes as it finishes, keyed by the
two bakes' hashes, the learn settings and the subset, so an interrupted curve resumes.
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from swishbench.config import Config, PoseConfig
from swishbench.errors import SwishbenchError
from swishbench.harness.measure.accuracy import BOOTSTRAP_RESAMPLES, combine
from swishbench.kernels import numpy_runtime as rt
from swishbench.pipeline.bake.bakefile import open_bake, read_rows
from swishbench.pipeline.bake.poses import FILE_COLUMNS, sample_poses
from swishbench.pipeline.learn import fit as learn
from swishbench.pipeline.learn.evaluate import load_eval_set
from swishbench.pipeline.learn.model import SwishModel, file_sha256

SCHEMA_ID = "swishbench.learning_curve/1"
DEFAULT_SIZES = (25, 50, 100, 200, 400, 800, 1600)
# Extra poses baked beyond the largest size's need: room for poses the bake flags (unsettled).
EXTRA_MARGIN = 0.05
RESULT_VERSION = 2  # 2: the extra bake's poses carry their animation's trajectory id


def extra_pose_angles(cfg: Config, limits, count: int) -> np.ndarray:
    """``count`` training poses (count, 4, 2) [rad] beyond the bake's, in its training mix of
    animation frames and Sobol samples (:func:`extra_poses` without the trajectories)."""
    return extra_poses(cfg, limits, count)[0]


def extra_poses(cfg: Config, limits, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` training poses (count, 4, 2) [rad] beyond the bake's, in its training mix of
    animation frames and Sobol samples, and their trajectory ids (count,): an animation's
    frames share one, each Sobol pose has its own. The bake of their pose file sees single
    poses, so these ids are what trajectory-split validation needs."""
    from scipy.stats import qmc

    from swishbench.rig import N_SPINE, learning_animations

    base = sample_poses(cfg.poses, limits)
    train = base.split == 0
    n_anim_train = int(np.count_nonzero(train & (base.source == 0)))
    share = n_anim_train / max(int(np.count_nonzero(train)), 1)
    frames = cfg.poses.animation_frames
    n_anim = int(round(count * share / frames)) if n_anim_train else 0
    anim = learning_animations(limits, n_anim, frames, np.random.default_rng([cfg.poses.seed, 7])) if n_anim else \
        np.zeros((0, N_SPINE, 2))
    n_sobol = max(count - len(anim), 0)
    sampler = qmc.Sobol(d=N_SPINE * 2, scramble=True, seed=cfg.poses.seed)
    sampler.fast_forward(cfg.poses.sobol)  # past the bake's own Sobol poses
    with warnings.catch_warnings():  # scipy's note on sample sizes that are not powers of two
        warnings.simplefilter("ignore", UserWarning)
        unit = sampler.random(n_sobol)
    low, high = limits.low.ravel(), limits.high.ravel()
    sobol = (low + unit * (high - low)).reshape(n_sobol, N_SPINE, 2)
    trajectory = np.concatenate([np.repeat(np.arange(n_anim), frames), n_anim + np.arange(n_sobol)])
    return np.concatenate([anim, sobol])[:count], trajectory[:count].astype(np.int64)


def write_pose_file(path: Path, angles: np.ndarray) -> None:
    """The poses as the bake's pose-file CSV (degrees, full precision), atomically."""
    rows = np.degrees(angles.reshape(len(angles), -1))
    text = ",".join(FILE_COLUMNS) + "\n" + "".join(",".join(repr(float(v)) for v in r) + "\n" for r in rows)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def extra_config(cfg: Config, pose_file: Path) -> Config:
    """``cfg`` with its poses replaced by ``pose_file``, every pose a training one."""
    poses = PoseConfig(seed=cfg.poses.seed, animations=0, sobol=0, file=str(pose_file), test_fraction=0.0)
    return cfg.model_copy(update={"poses": poses})


def fit_power_law(sizes: np.ndarray, rmse: np.ndarray) -> tuple[float, float]:
    """(a, b) of ``rmse = a * sizes ** -b``, least squares in log-log."""
    slope, intercept = np.polyfit(np.log(sizes), np.log(rmse), 1)
    return float(np.exp(intercept)), float(-slope)


def poses_needed(a: float, b: float, target_mm: float) -> float | None:
    """Training poses at which the power law reaches ``target_mm`` (None where it never does)."""
    if not (b > 0 and target_mm > 0):
        return None
    return float((a / target_mm) ** (1.0 / b))


def _percentiles(values) -> list[float | None]:
    """The 95 % percentile interval of ``values`` (None counts as infinite); a bound the
    resamples do not reach (infinite) is None."""
    v = np.asarray([np.inf if x is None else x for x in values], dtype=np.float64)
    bounds = np.quantile(v, [0.025, 0.975], method="inverted_cdf")  # no interpolation into infinity
    return [float(b) if np.isfinite(b) else None for b in bounds]


def bootstrap_fit(sizes: np.ndarray, vertex_sq: np.ndarray, n_vert: int, budget_mm: float | None,
                  seed: int = 0) -> dict:
    """The power law of the sizes' test RMSE and its 95 % intervals, by a paired bootstrap
    over test poses: ``vertex_sq`` (S, P) is each pose's sum of squared vertex errors [m^2]
    at each size; one resample of the P poses serves every size."""
    rmse = lambda rows: 1e3 * np.sqrt(vertex_sq[:, rows].mean(axis=1) / n_vert)  # noqa: E731
    a, b = fit_power_law(sizes, rmse(np.arange(vertex_sq.shape[1])))
    rng = np.random.default_rng(seed)
    fits = [fit_power_law(sizes, rmse(rng.integers(0, vertex_sq.shape[1], vertex_sq.shape[1])))
            for _ in range(BOOTSTRAP_RESAMPLES)]
    out = {"a_mm": a, "b": b, "a_ci_mm": _percentiles([f[0] for f in fits]), "b_ci": _percentiles([f[1] for f in fits]),
           "resamples": BOOTSTRAP_RESAMPLES}
    if budget_mm is not None:
        need = [poses_needed(fa, fb, budget_mm) for fa, fb in fits]
        out["budget"] = {"rmse_mm": float(budget_mm), "poses": poses_needed(a, b, budget_mm),
                         "poses_ci": _percentiles([np.inf if n is None else n for n in need]),
                         "beyond_largest_size": bool((poses_needed(a, b, budget_mm) or np.inf) > sizes.max())}
    return out


def training_rows(path: Path, trajectory: np.ndarray | None = None) -> dict:
    """A bake's clean training poses: rotations (T, 4, 4) and offsets (T, 3N), float64, and
    their trajectory ids (T,): the bake's own, or ``trajectory`` (one id per pose of the
    bake, e.g. :func:`extra_poses`' for a bake of its pose file)."""
    with open_bake(path) as f:
        idx = np.flatnonzero((f["poses/split"][()] == 0) & (f["sim/flags"][()] == 0))
        if trajectory is not None and len(trajectory) != len(f["poses/split"]):
            raise SwishbenchError(f"{path}: {len(f['poses/split'])} poses, {len(trajectory)} trajectory ids")
        ids = read_rows(f["poses/trajectory"], idx) if trajectory is None else np.asarray(trajectory)[idx]
        return {"rotations": read_rows(f["poses/rotations"], idx).astype(np.float64),
                "offsets": read_rows(f["game/offsets"], idx).astype(np.float64).reshape(len(idx), -1),
                "trajectory": np.asarray(ids, dtype=np.int64)}


def join_rows(parts: list[dict]) -> dict:
    """Training rows of several bakes as one set; each bake's trajectory ids moved past the
    previous bakes', so trajectories of different bakes stay apart."""
    shift = np.cumsum([0] + [int(p["trajectory"].max(initial=-1)) + 1 for p in parts[:-1]])
    return {"rotations": np.concatenate([p["rotations"] for p in parts]),
            "offsets": np.concatenate([p["offsets"] for p in parts]),
            "trajectory": np.concatenate([p["trajectory"] + d for p, d in zip(parts, shift)])}


def training_pool(base_bake: Path, extra_bake: Path, extra_trajectory: np.ndarray | None = None) -> dict:
    """Clean training poses of both bakes, and where each came from (0 the asset's bake, 1
    the extra one); ``extra_trajectory``: the extra bake's trajectory ids (see training_rows)."""
    parts = [training_rows(base_bake), training_rows(extra_bake, extra_trajectory)]
    return {**join_rows(parts),
            "origin": np.concatenate([np.full(len(p["rotations"]), k, dtype=np.int8) for k, p in enumerate(parts)])}


def mesh_model(base_bake: Path, pca: learn.PCA, net: learn.Network, asset: str, top: float) -> SwishModel:
    """A model of the mesh only (no normal-map database): what the vertex error needs."""
    with open_bake(base_bake) as f:
        mesh = {"rest": f["game/rest"][()].astype(np.float64), "faces": f["game/faces"][()],
                "weld": f["game/sim_index"][()], "skin_weights": f["game/skin_weights"][()].astype(np.float64),
                "joint_heights": f["colliders/joint_heights"][()]}
    k = pca.basis.shape[0]
    return SwishModel(asset=asset, pca_mean=pca.mean, pca_basis=pca.basis, pca_explained=pca.explained,
                      **net.network_fields(), db_keys=np.zeros((0, k)), db_pose_index=np.zeros(0, np.int64),
                      vq_codebook=np.zeros((0, 1, 1, 2), np.uint8), vq_indices=np.zeros((0, 1, 1), np.uint8),
                      map_shape=(1, 1), top=top, **mesh)


def _vertex_errors(positions: np.ndarray, truth: np.ndarray) -> tuple[list, list]:
    """Per pose: the sum of squared vertex errors [m^2] and the largest error [m]."""
    d = np.linalg.norm(positions - truth, axis=-1)
    return np.sum(d * d, axis=1).tolist(), d.max(axis=1).tolist()


def fit_and_evaluate(cfg: Config, rotations: np.ndarray, offsets: np.ndarray, seed: int, test: dict,
                     base_bake: Path, asset: str, progress: Callable | None = None,
                     trajectory: np.ndarray | None = None) -> tuple[dict, tuple]:
    """PCA (K capped at the poses) and SwishNet on these training poses (``trajectory``:
    their trajectory ids, for ``val_split = "trajectory"``), with the config's learn settings
    and ``seed``; their per-pose errors on ``test`` (network and PCA floor), and (pca, network)."""
    n = len(rotations)
    k = min(cfg.learn.components, n)
    lc = cfg.learn.model_copy(update={"components": k, "seed": seed})
    t0 = time.perf_counter()
    pca = learn.fit_pca(offsets, k)
    net = learn.train_network(rotations, pca.project(offsets), lc,
                              progress=(lambda e, tr, va: progress(e, lc.epochs)) if progress else None,
                              groups=trajectory)
    train_s = time.perf_counter() - t0
    model = mesh_model(base_bake, pca, net, asset, float(cfg.rig.top))
    q = test["rotations"]
    true_w = (test["offsets"].reshape(len(q), -1) - pca.mean) @ pca.basis.T
    net_sq, net_max = _vertex_errors(rt.deform(net.predict(q), q, model)[0], test["positions"])
    pca_sq, pca_max = _vertex_errors(rt.deform(true_w, q, model)[0], test["positions"])
    return {"poses": int(n), "seed": int(seed), "components": int(k), "epochs": int(net.epochs_run),
            "best_epoch": int(net.best_epoch), "train_s": train_s, "vertex_sq_m2": net_sq, "vertex_max_m": net_max,
            "pca_vertex_sq_m2": pca_sq, "pca_vertex_max_m": pca_max}, (pca, net)


def train_size(cfg: Config, pool: dict, order: np.ndarray, n: int, seed: int, test: dict, base_bake: Path,
               asset: str, progress: Callable | None = None) -> dict:
    """Train on the first ``n`` poses of ``order`` and evaluate on ``test``."""
    rows = np.sort(order[:n])
    result, _ = fit_and_evaluate(cfg, pool["rotations"][rows], pool["offsets"][rows], seed, test, base_bake, asset,
                                 progress, pool["trajectory"][rows])
    return {**result, "from_extra_bake": int(np.count_nonzero(pool["origin"][rows]))}


def mean_run(runs: list[dict]) -> dict:
    """Trainings of one training set (seeds apart) as one: each pose's squared errors averaged
    over them, its largest error the largest of theirs."""
    return {**runs[0], **{k: np.mean([r[k] for r in runs], axis=0).tolist() for k in ("vertex_sq_m2", "pca_vertex_sq_m2")},
            **{k: np.max([r[k] for r in runs], axis=0).tolist() for k in ("vertex_max_m", "pca_vertex_max_m")}}


def figures(size: dict, test: dict, n_vert: int) -> dict:
    """A size's test figures (overall and by source, 95 % bootstrap intervals) from its
    per-pose errors."""
    def part(prefix):
        return {"poses": len(test["source"]), "source": test["source"], "vertex_n": n_vert,
                "vertex_sq": np.asarray(size[f"{prefix}vertex_sq_m2"]), "vertex_max": np.asarray(size[f"{prefix}vertex_max_m"])}

    net, floor = combine([part("")]), combine([part("pca_")])
    return {"rmse_mm": net["vertex_rmse_mm"], "rmse_ci_mm": net["vertex_rmse_ci_mm"], "max_mm": net["vertex_max_mm"],
            "by_source": {s: {"rmse_mm": v["vertex_rmse_mm"], "rmse_ci_mm": v["vertex_rmse_ci_mm"],
                              "max_mm": v["vertex_max_mm"], "poses": v["poses"]} for s, v in net["by_source"].items()},
            "pca_floor_mm": floor["vertex_rmse_mm"], "pca_floor_ci_mm": floor["vertex_rmse_ci_mm"]}


def _key(base_sha: str, extra_sha: str, cfg: Config, order_seed: int) -> str:
    payload = {"version": RESULT_VERSION, "base": base_sha, "extra": extra_sha,
               "learn": cfg.learn.model_dump(mode="json"), "order_seed": order_seed}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def seconds_per_pose(cfg: Config, asset: str, reports, pool_angles: np.ndarray | None = None) -> dict:
    """This machine's bake cost of one pose: from this call's bakes where they ran, else from
    a timed protocol of one batch of poses (the bakes were cached)."""
    ran = [r for r in reports if not r.cached and r.baked_poses]
    if ran:
        poses = sum(r.baked_poses for r in ran)
        return {"seconds": sum(r.wall_s for r in ran) / poses, "how": f"this run's bakes of {poses} poses",
                "poses": poses}
    from swishbench.pipeline.bake.asset import AssetSetup
    from swishbench.pipeline.bake.job import build_solver
    from swishbench.pipeline.bake.simulate import run_protocol

    setup = AssetSetup.build(cfg, asset)
    angles = sample_poses(cfg.poses, setup.limits).angles[: cfg.bake.batch]
    solver = build_solver(setup, cfg.bake.backend, cfg.bake.device, cfg.bake.precision)
    run_protocol(setup, solver, angles[:1])  # compiled, off the clock
    t0 = time.perf_counter()
    run_protocol(setup, solver, angles)
    return {"seconds": (time.perf_counter() - t0) / len(angles),
            "how": f"a timed protocol of {len(angles)} poses, the bakes being cached (targets not included)",
            "poses": int(len(angles))}


def production_estimate(cfg: Config, asset: str, production: Config, cost: dict) -> dict:
    """Seconds a pose of each of ``production``'s assets would take on this machine, scaled
    from ``cost`` by the solver's work (sim vertices x substeps x frames), and their sum."""
    from swishbench.pipeline.bake.asset import AssetSetup

    def work(c: Config, name: str) -> float:
        setup = AssetSetup.build(c, name)
        return setup.model.n_particles * c.solver.substeps * (c.protocol.transition_frames + c.protocol.settle_frames)

    own = work(cfg, asset)
    per_asset = {name: cost["seconds"] * work(production, name) / own for name in production.asset_names()}
    return {"assets": per_asset, "seconds_per_pose": float(sum(per_asset.values())),
            "how": "this machine's cost scaled by the solver's work: sim vertices x substeps x frames"}


def curve_pool(cfg: Config, asset: str, out_dir: Path, largest: int, bake_progress: Callable | None = None):
    """(the asset's bake report, the extra bake's report, the pool of clean training poses
    of both) for a curve up to ``largest`` poses, baking what is missing."""
    from swishbench.pipeline.bake.asset import joint_limits
    from swishbench.pipeline.bake.job import bake_asset, bake_path

    base_report = bake_asset(cfg, asset, out_dir, resume=True,
                             progress=(lambda d, t: bake_progress("bake", d, t)) if bake_progress else None)
    base_bake = bake_path(out_dir, asset)
    with open_bake(base_bake) as f:
        base_train = int(np.count_nonzero((f["poses/split"][()] == 0) & (f["sim/flags"][()] == 0)))
    extra_count = max(int(np.ceil((largest - base_train) * (1 + EXTRA_MARGIN))) + 8, 8)
    work = Path(out_dir) / "learning_curve" / asset
    work.mkdir(parents=True, exist_ok=True)
    pose_file = (work / f"extra_poses_{extra_count}.csv").resolve()
    extra_angles, extra_trajectory = extra_poses(cfg, joint_limits(cfg), extra_count)
    write_pose_file(pose_file, extra_angles)
    extra_report = bake_asset(extra_config(cfg, pose_file), asset, work / f"extra_{extra_count}", resume=True,
                              progress=(lambda d, t: bake_progress("bake extra poses", d, t)) if bake_progress else None)
    pool = training_pool(base_bake, bake_path(work / f"extra_{extra_count}", asset), extra_trajectory)
    if len(pool["rotations"]) < largest:
        raise SwishbenchError(
            f"learning curve: {len(pool['rotations'])} clean training poses baked ({base_train} in {base_bake}, the "
            f"rest in {extra_report.path}), fewer than the largest size {largest}: too many poses were flagged")
    return base_report, extra_report, pool


def learning_curve(cfg: Config, asset: str, out_dir: Path, sizes=DEFAULT_SIZES, seeds: int = 1,
                   budget_mm: float | None = None, order_seed: int = 0, production: Config | None = None,
                   bake_progress: Callable | None = None, size_progress: Callable | None = None) -> dict:
    """The whole curve (see the module's docstring) as a ``swishbench.learning_curve/1`` dict.

    ``bake_progress(label, done, total)`` per committed bake batch; ``size_progress(n, seed,
    epoch, epochs)`` per epoch, then once with ``epoch`` "trained" (or "read back" where an
    earlier run's result was found) and ``epochs`` None.
    """
    sizes = sorted({int(s) for s in sizes})
    if not sizes or sizes[0] < 4:
        raise SwishbenchError(f"learning curve: sizes must be training-pose counts >= 4, got {sizes}")
    if seeds < 1:
        raise SwishbenchError(f"learning curve: seeds must be >= 1, got {seeds}")
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    base_report, extra_report, pool = curve_pool(cfg, asset, out_dir, sizes[-1], bake_progress)
    base_bake, extra_bake = base_report.path, extra_report.path
    base_train = int(np.count_nonzero(pool["origin"] == 0))
    extra_count = int(extra_report.poses)
    work = out_dir / "learning_curve" / asset
    order = np.random.default_rng([order_seed, 11]).permutation(len(pool["rotations"]))
    test = load_eval_set(base_bake)
    if len(test["index"]) < 2:
        raise SwishbenchError(f"{base_bake}: {len(test['index'])} clean test poses; the curve needs a test set")
    n_vert = test["positions"].shape[1]
    key = _key(file_sha256(base_bake), file_sha256(extra_bake), cfg, order_seed)

    rows, vertex_sq = [], []
    for n in sizes:
        runs = []
        for s in range(seeds):
            path = work / f"size_{key}_{n}_{s}.json"
            done = json.loads(path.read_text()) if path.is_file() else None
            if done is None:
                prog = (lambda e, total, n=n, s=s: size_progress(n, s, e, total)) if size_progress else None
                done = train_size(cfg, pool, order, n, cfg.learn.seed + s, test, base_bake, asset, prog)
                write_json(path, done)
                if size_progress:
                    size_progress(n, s, "trained", None)
            elif size_progress:
                size_progress(n, s, "read back", None)
            runs.append(done)
        mean = mean_run(runs)
        row = {"poses": n, "components": mean["components"], "from_extra_bake": mean["from_extra_bake"],
               "epochs": [r["epochs"] for r in runs], "train_s": [r["train_s"] for r in runs],
               **figures(mean, test, n_vert)}
        if seeds > 1:
            row["rmse_seeds_mm"] = [figures(r, test, n_vert)["rmse_mm"] for r in runs]
        rows.append(row)
        vertex_sq.append(mean["vertex_sq_m2"])

    fit = bootstrap_fit(np.asarray(sizes, dtype=np.float64), np.asarray(vertex_sq), n_vert, budget_mm) \
        if len(sizes) >= 2 else None
    cost = seconds_per_pose(cfg, asset, [base_report, extra_report])
    prod = production_estimate(cfg, asset, production, cost) if production is not None else None
    for row in rows:
        row["bake_pose_s"] = row["poses"] * cost["seconds"]
        if prod:
            row["production_bake_pose_s"] = row["poses"] * prod["seconds_per_pose"]
    from swishbench.machine import machine_info

    return {
        "schema": SCHEMA_ID, "machine": machine_info(), "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "asset": asset, "config_learn": cfg.learn.model_dump(mode="json"),
        "bakes": {"test_and_base": str(base_bake), "extra": str(extra_bake), "extra_poses": extra_count,
                  "base_training_poses": base_train, "pool_poses": int(len(pool["rotations"]))},
        "test_poses": int(len(test["index"])),
        "test_by_source": {name: int(np.count_nonzero(test["source"] == code)) for code, name in ((0, "animation"), (1, "sobol"))},
        "seeds": seeds, "order_seed": order_seed, "sizes": rows, "power_law": fit,
        "bake_cost": {**cost, "production": prod}, "wall_s": time.perf_counter() - t0,
    }
