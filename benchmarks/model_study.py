"""What the network's settings buy on the default asset's held-out poses, and what they cost.

The learning curve's test set and pool (the config's bake and the curve's extra bake, baked
if missing), at two training sizes. Each variant is one ``[learn]`` override. It trains with
``--seeds`` seeds, and their per-pose errors are averaged. Its held-out RMSE comes with a
95 % bootstrap interval, and its difference from the baseline with a paired one over the
test poses. Beside each is the cost of its network at run time: numba float32 inference
per player at ``--players`` players, every variant timed in the same process, interleaved
over rounds, median of medians. Writes results/model_study_<config>_<label>.json.

    python benchmarks/model_study.py --label dev-zen5-2core [--sizes 217,800] [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import time
from pathlib import Path

import numpy as np

from swishbench.backends.base import Layout
from swishbench.backends.placement import build_runtime
from swishbench.config import load_config
from swishbench.machine import machine_info
from swishbench.harness.learning.active import paired_difference
from swishbench.harness.learning.curve import curve_pool, figures, fit_and_evaluate, mean_run, mesh_model
from swishbench.pipeline.learn.evaluate import load_eval_set

VARIANTS = {
    "baseline": {},
    "wider 256x2": {"hidden": [256, 256]},
    "narrower 64x2": {"hidden": [64, 64]},
    "deeper 128x3": {"hidden": [128, 128, 128]},
    "weight decay 1e-4": {"weight_decay": 1e-4},
    "learning rate 1e-3": {"learning_rate": 1e-3},
    "patience 300 (3000 epochs)": {"patience": 300, "epochs": 3000},
    "tanh": {"activation": "tanh"},
    "trajectory validation": {"val_split": "trajectory"},
    "cosine schedule (600 epochs)": {"schedule": "cosine", "epochs": 600},
    "standardized loss": {"loss": "standardized"},
    "ensemble of 2": {"ensemble": 2},
    "ensemble of 4": {"ensemble": 4},
    "deeper 128x3 + decay 1e-4": {"hidden": [128, 128, 128], "weight_decay": 1e-4},
}


def inference_us(models: dict, players: int, rounds: int, calls: int) -> dict:
    """Per player [us] of numba float32 inference (the runtime's stage alone, host wall clock)
    for each model, interleaved over rounds."""
    rts = {}
    for name, model in models.items():
        rt = build_runtime(model, "numba:cpu", players, "float32", layout=Layout(players, players, 0))
        q = np.random.default_rng(0).normal(size=(players, 4, 4))
        rt.set_rotations(q / np.linalg.norm(q, axis=-1, keepdims=True))
        for _ in range(20):
            rt.inference()
        rts[name] = rt
    samples = {name: [] for name in models}
    for _ in range(rounds):
        for name, rt in rts.items():
            times = []
            for _ in range(calls):
                t0 = time.perf_counter()
                rt.inference()
                times.append(time.perf_counter() - t0)
            samples[name].append(statistics.median(times) * 1e6 / players)
    return {name: {"median_us": statistics.median(v), "rounds_us": v} for name, v in samples.items()}


def table(record: dict) -> str:
    """The record as the learning guide's Markdown table (generated, tested)."""
    lines = ["| variant | training poses | RMSE mm [95 %] | Sobol poses | minus baseline [95 %] | inference us a player |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in record["rows"]:
        d = r["difference"]
        sob = r["by_source"].get("sobol", {}).get("rmse_mm")
        lines.append(f"| {r['variant']} | {r['poses']} | {r['rmse_mm']:.2f} [{r['rmse_ci_mm'][0]:.2f}, "
                     f"{r['rmse_ci_mm'][1]:.2f}] | {'-' if sob is None else f'{sob:.2f}'} | {d['mm']:+.2f} "
                     f"[{d['ci_mm'][0]:+.2f}, {d['ci_mm'][1]:+.2f}] | {r['inference_us']:.3f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quick.toml")
    ap.add_argument("--out-dir", default="bakes", help="where the bakes are (or go)")
    ap.add_argument("--sizes", default="217,800")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--players", type=int, default=93)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--label", default=socket.gethostname())
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    asset = cfg.asset_names()[0]
    sizes = [int(s) for s in args.sizes.split(",")]
    out_dir = Path(args.out_dir)
    t0 = time.perf_counter()
    base, _, pool = curve_pool(cfg, asset, out_dir, 1600)  # the curve's pool at its default sizes
    base_bake = base.path
    test = load_eval_set(base_bake)
    n_vert = test["positions"].shape[1]
    order = np.random.default_rng([0, 11]).permutation(len(pool["rotations"]))
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown}; known: {', '.join(VARIANTS)}")
    rows, models = [], {}
    for n in sizes:
        idx = np.sort(order[:n])
        runs_of = {}
        for name in names:
            c = cfg.model_copy(update={"learn": cfg.learn.model_copy(update=VARIANTS[name])})
            runs, nets = [], []
            for s in range(args.seeds):
                done, (pca, net) = fit_and_evaluate(c, pool["rotations"][idx], pool["offsets"][idx], cfg.learn.seed + s,
                                                    test, base_bake, asset, trajectory=pool["trajectory"][idx])
                runs.append(done)
                nets.append((pca, net))
            runs_of[name] = mean_run(runs)
            if n == sizes[-1]:
                models[name] = mesh_model(base_bake, *nets[0], asset, float(cfg.rig.top))
            print(f"{n} poses, {name}: {figures(runs_of[name], test, n_vert)['rmse_mm']:.3f} mm")
        base_sq = np.asarray(runs_of["baseline"]["vertex_sq_m2"]) if "baseline" in runs_of else None
        for name in names:
            fig = figures(runs_of[name], test, n_vert)
            sq = np.asarray(runs_of[name]["vertex_sq_m2"])
            rows.append({"variant": name, "overrides": VARIANTS[name], "poses": n, **fig,
                         "difference": paired_difference(sq, base_sq, n_vert) if base_sq is not None else None,
                         "epochs": runs_of[name]["epochs"]})
    cost = inference_us(models, args.players, rounds=5, calls=50)
    for r in rows:
        r["inference_us"] = cost[r["variant"]]["median_us"]
    record = {"schema": "swishbench.model_study/1", "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "machine": machine_info(), "config": args.config, "asset": asset, "seeds": args.seeds,
              "test_poses": int(len(test["index"])), "players": args.players, "inference": cost, "rows": rows,
              "wall_s": time.perf_counter() - t0}
    print(table(record))
    name = Path(args.config).stem
    out = Path(args.out or Path(__file__).parents[1] / "results" / f"model_study_{name}_{args.label}.json")
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
