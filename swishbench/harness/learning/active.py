"""Poses where the model is unsure, against blind Sobol poses, on one held-out set.

Both arms start from the asset's own bake (its clean training poses; its test poses are the
held-out set, as in the learning curve) and add ``batch`` poses a round:

- **Sobol**: the next points of the config's Sobol sequence (past the bake's own), chosen
  blindly, baked once for every round.
- **Active**: an ensemble of ``members`` SwishNets (seeds apart, one PCA basis, on the arm's
  poses) scores fresh candidates, further points of the same sequence that neither arm
  bakes otherwise: the members' disagreement, the summed variance of their predicted PCA
  weights (the basis is orthonormal, so it is the offsets' variance in vertex space). The
  ``batch`` picks are the most uncertain candidate of each of ``batch`` k-means clusters
  of the most uncertain ``pool_factor * batch`` (so a batch does not crowd into one
  corner); they are baked, and the next round's ensemble trains with them.

After every round each arm trains ``eval_seeds`` networks (the config's seed and the next
ones) and is evaluated on the held-out poses, their per-pose errors averaged; the
difference (active minus Sobol) has a paired bootstrap interval over the test poses (the
seeds' spread is reported beside it). Each round's bakes and results are kept beside the bakes (resumable).
"""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from swishbench.config import Config
from swishbench.errors import SwishbenchError
from swishbench.harness.measure.accuracy import BOOTSTRAP_RESAMPLES
from swishbench.pipeline.learn import fit as learn
from swishbench.harness.learning.curve import (extra_config, figures, fit_and_evaluate, join_rows, mean_run, training_rows,
                                             write_json, write_pose_file)
from swishbench.pipeline.learn.evaluate import load_eval_set
from swishbench.pipeline.learn.model import file_sha256

SCHEMA_ID = "swishbench.active_poses/1"
RESULT_VERSION = 1


def sobol_stream(cfg: Config, limits, start: int, count: int) -> np.ndarray:
    """Points ``start`` .. ``start + count`` of the config's scrambled Sobol sequence past the
    bake's own poses, as angles (count, 4, 2) [rad]."""
    from scipy.stats import qmc

    from swishbench.rig import N_SPINE

    sampler = qmc.Sobol(d=N_SPINE * 2, scramble=True, seed=cfg.poses.seed)
    sampler.fast_forward(cfg.poses.sobol + start)
    with warnings.catch_warnings():  # scipy's note on sample sizes that are not powers of two
        warnings.simplefilter("ignore", UserWarning)
        unit = sampler.random(count)
    low, high = limits.low.ravel(), limits.high.ravel()
    return (low + unit * (high - low)).reshape(count, N_SPINE, 2)


def disagreement(networks: list, rotations: np.ndarray) -> np.ndarray:
    """The members' summed variance of predicted PCA weights per pose [m^2]."""
    predictions = np.stack([net.predict(rotations) for net in networks])  # (members, P, K)
    return predictions.var(axis=0).sum(axis=1)


def pick(scores: np.ndarray, features: np.ndarray, batch: int, pool_factor: int, seed: int) -> np.ndarray:
    """Indices of ``batch`` candidates: the most uncertain of each k-means cluster (of the
    standardised features) among the ``pool_factor * batch`` most uncertain."""
    from sklearn.cluster import KMeans

    top = np.argsort(scores)[::-1][: pool_factor * batch]
    if len(top) <= batch:
        return np.sort(top)
    f = features[top]
    f = (f - f.mean(0)) / np.maximum(f.std(0), 1e-12)
    labels = KMeans(n_clusters=batch, random_state=seed, n_init=2).fit_predict(f)
    chosen = [top[labels == c][np.argmax(scores[top[labels == c]])] for c in range(batch) if np.any(labels == c)]
    return np.sort(np.asarray(chosen))


def _bake_poses(cfg: Config, asset: str, angles: np.ndarray, folder: Path, progress) -> dict:
    """Bake ``angles`` as training poses in ``folder``; their clean training rows."""
    from swishbench.pipeline.bake.job import bake_asset, bake_path

    folder.mkdir(parents=True, exist_ok=True)
    pose_file = (folder / "poses.csv").resolve()
    write_pose_file(pose_file, angles)
    report = bake_asset(extra_config(cfg, pose_file), asset, folder, resume=True, progress=progress)
    rows = training_rows(bake_path(folder, asset))
    rows["report"] = report
    return rows


def paired_difference(a_sq: np.ndarray, b_sq: np.ndarray, n_vert: int, seed: int = 0) -> dict:
    """RMSE(a) - RMSE(b) [mm] and its 95 % paired bootstrap interval over the test poses."""
    rmse = lambda sq, rows: 1e3 * np.sqrt(sq[rows].mean() / n_vert)  # noqa: E731
    every = np.arange(len(a_sq))
    rng = np.random.default_rng(seed)
    diffs = []
    for _ in range(BOOTSTRAP_RESAMPLES):
        rows = rng.integers(0, len(a_sq), len(a_sq))
        diffs.append(rmse(a_sq, rows) - rmse(b_sq, rows))
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return {"mm": float(rmse(a_sq, every) - rmse(b_sq, every)), "ci_mm": [float(lo), float(hi)]}


def active_poses(cfg: Config, asset: str, out_dir: Path, rounds: int = 4, batch: int = 100, members: int = 4,
                 candidates: int = 16, pool_factor: int = 4, eval_seeds: int = 3, bake_progress: Callable | None = None,
                 step_progress: Callable | None = None) -> dict:
    """Both arms over ``rounds`` rounds (see the module's docstring), as a
    ``swishbench.active_poses/1`` dict. ``candidates``: candidates scored a round, per pose
    picked; ``eval_seeds``: networks trained per arm and round for its figures (their
    per-pose errors averaged, so one seed's luck does not decide). ``step_progress(label)``
    after each training."""
    from swishbench.kernels.numpy_runtime import features
    from swishbench.pipeline.bake.asset import joint_limits
    from swishbench.pipeline.bake.job import bake_asset, bake_path
    from swishbench.rig import angles_to_quats

    for name, value, low in (("rounds", rounds, 1), ("batch", batch, 1), ("members", members, 2),
                             ("candidates", candidates, 2), ("pool_factor", pool_factor, 1),
                             ("eval_seeds", eval_seeds, 1)):
        if value < low:
            raise SwishbenchError(f"active poses: {name} must be >= {low}, got {value}")
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    say = step_progress or (lambda label: None)
    base_report = bake_asset(cfg, asset, out_dir, resume=True,
                             progress=(lambda d, t: bake_progress("bake", d, t)) if bake_progress else None)
    base_bake = bake_path(out_dir, asset)
    limits = joint_limits(cfg)
    test = load_eval_set(base_bake)
    if len(test["index"]) < 2:
        raise SwishbenchError(f"{base_bake}: {len(test['index'])} clean test poses; the comparison needs a test set")
    n_vert = test["positions"].shape[1]
    base = training_rows(base_bake)
    settings = {"version": RESULT_VERSION, "base": file_sha256(base_bake), "learn": cfg.learn.model_dump(mode="json"),
                "rounds": rounds, "batch": batch, "members": members, "candidates": candidates,
                "pool_factor": pool_factor, "eval_seeds": eval_seeds}
    key = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    work = out_dir / "active_poses" / asset / key
    work.mkdir(parents=True, exist_ok=True)

    # Sobol arm: the stream's first rounds * batch points, one bake.
    progress_of = (lambda label: (lambda d, t: bake_progress(label, d, t))) if bake_progress else (lambda label: None)
    sobol = _bake_poses(cfg, asset, sobol_stream(cfg, limits, 0, rounds * batch), work / "sobol",
                        progress_of("bake Sobol poses"))
    # Active arm: candidates from the stream past the Sobol arm's points, fresh each round.
    first_candidate = rounds * batch
    arms = {"active": base, "sobol": None}
    reports = [base_report, sobol["report"]]
    rows = []
    for r in range(rounds + 1):
        if r > 0:
            pool_path = work / f"round_{r}" / "picked.json"
            if pool_path.is_file():
                picked = np.asarray(json.loads(pool_path.read_text())["angles"])
            else:
                current = arms["active"]
                k = min(cfg.learn.components, len(current["rotations"]))
                pca = learn.fit_pca(current["offsets"], k)
                nets = [learn.train_network(current["rotations"], pca.project(current["offsets"]),
                                            cfg.learn.model_copy(update={"components": k, "seed": cfg.learn.seed + 1000 + m}),
                                            groups=current["trajectory"])
                        for m in range(members)]
                say(f"round {r}: ensemble of {members} trained")
                cand = sobol_stream(cfg, limits, first_candidate + (r - 1) * candidates * batch, candidates * batch)
                quats = angles_to_quats(cand)
                scores = disagreement(nets, quats)
                picked = cand[pick(scores, features(quats), batch, pool_factor, cfg.learn.seed + r)]
                (work / f"round_{r}").mkdir(parents=True, exist_ok=True)
                write_json(pool_path, {"angles": picked.tolist(), "score_quantiles": np.quantile(
                    scores, [0.5, 0.9, 0.99]).tolist()})
            baked = _bake_poses(cfg, asset, picked, work / f"round_{r}", progress_of(f"bake round {r}"))
            reports.append(baked["report"])
            arms["active"] = join_rows([arms["active"], baked])
        take = r * batch
        arms["sobol"] = join_rows([base, {k: sobol[k][:take] for k in ("rotations", "offsets", "trajectory")}])
        row = {"round": r}
        for arm in ("active", "sobol"):
            runs = []
            for seed in range(eval_seeds):
                path = work / f"eval_{arm}_{r}_{seed}.json"
                if path.is_file():
                    done = json.loads(path.read_text())
                else:
                    done, _ = fit_and_evaluate(cfg, arms[arm]["rotations"], arms[arm]["offsets"], cfg.learn.seed + seed,
                                               test, base_bake, asset, trajectory=arms[arm]["trajectory"])
                    write_json(path, done)
                runs.append(done)
            say(f"round {r}: {arm} evaluated")
            mean = mean_run(runs)
            row[arm] = {"poses": runs[0]["poses"], **figures(mean, test, n_vert),
                        "rmse_seeds_mm": [figures(d, test, n_vert)["rmse_mm"] for d in runs],
                        "vertex_sq": np.asarray(mean["vertex_sq_m2"])}
        row["difference"] = paired_difference(row["active"].pop("vertex_sq"), row["sobol"].pop("vertex_sq"), n_vert)
        rows.append(row)
    from swishbench.machine import machine_info

    return {
        "schema": SCHEMA_ID, "machine": machine_info(), "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "asset": asset, "settings": {k: settings[k] for k in ("rounds", "batch", "members", "candidates", "pool_factor", "eval_seeds")},
        "test_poses": int(len(test["index"])),
        "test_by_source": {name: int(np.count_nonzero(test["source"] == code)) for code, name in ((0, "animation"), (1, "sobol"))},
        "base_training_poses": int(len(base["rotations"])), "rounds": rows,
        "baked_poses": int(sum(rep.baked_poses for rep in reports)), "wall_s": time.perf_counter() - t0,
    }
