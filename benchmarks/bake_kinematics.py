"""The bake's host kinematics a frame, numpy against compiled (numba), both on the thread pool, in one run.

A transition frame of the protocol needs the kinematic state (pins, posed colliders) of
every substep boundary of every pose of the batch: (substeps + 1) x batch poses, 17 x 256
for the production preset. A GPU bake's solver waits for it each frame, so its cost a
frame against the solver's (``swishbench bake`` reports "kinematics computed / waited
for") decides whether the bake is host-bound. Writes the median and best of ``--reps``
frames of each path and their agreement.

    python benchmarks/bake_kinematics.py --config production.toml --out results/bake_kinematics_dev-2core.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from swishbench import kernels
from swishbench.config import load_config
from swishbench.machine import machine_info
from swishbench.pipeline.bake import asset as asset_module
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import sample_poses


def timed(fn, reps):
    fn()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return {"median_ms": float(np.median(out) * 1e3), "best_ms": float(min(out) * 1e3), "reps": reps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="production.toml")
    ap.add_argument("--asset", default=None)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    name = args.asset or cfg.asset_names()[0]
    setup = AssetSetup.build(cfg, name)
    angles = sample_poses(cfg.poses, setup.limits).angles[: cfg.bake.batch]
    n_sub = cfg.solver.substeps
    frame = (0.5 * np.arange(n_sub + 1) / n_sub)[:, None, None, None] * angles[None]  # mid-transition

    compiled = kernels.compiled("numba_kinematics")
    runs = {}
    with kernels.numpy_paths("numba_kinematics"):  # the numpy path, on its thread pool
        runs["numpy_pool"] = timed(lambda: setup.kinematics(frame), args.reps)
        want = setup.kinematics(frame)
    if compiled is not None:
        runs["numba"] = timed(lambda: setup.kinematics(frame), args.reps)
        got = setup.kinematics(frame)
        runs["numba"]["max_abs_diff_m"] = float(max(np.abs(got[k] - want[k]).max() for k in want if want[k].size))
    for label, r in runs.items():
        print(f"{label:>11}: {r['median_ms']:7.2f} ms a frame (best {r['best_ms']:.2f}) of {frame.shape[0]} x "
              f"{frame.shape[1]} poses", flush=True)
    result = {"schema": "swishbench.bake_kinematics/1", "machine": machine_info(), "config": args.config,
              "asset": name, "poses_a_frame": int(frame.shape[0] * frame.shape[1]), "pool_threads":
              asset_module._pool()._max_workers, "runs": runs}
    out = Path(args.out or "bake_kinematics.json")
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
