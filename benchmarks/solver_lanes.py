"""The numba cloth solver's two kernels on the same poses, in one run: poses as SIMD
lanes (numba_xpbd_lanes) against one pose per thread (numba_xpbd).

1. One thread, one group of LANES poses, the whole transition protocol, the kernels
   interleaved: the cost of a lane against a serial pose (``LANE_COST``).
2. Every thread, the bake's protocol at several batch sizes on both kernels and on the one
   the solver picks (NumbaClothSolver.kernel_for) noted, interleaved; every batch's final positions
   compared bit for bit between the kernels.

Compilation excluded (each kernel is warmed up first). Writes
results/solver_lanes_<label>.json.

    python benchmarks/solver_lanes.py --label dev-zen5-2core [--repeats 3] [--batches 8,16,32,64]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import time
from pathlib import Path

import numba
import numpy as np

from swishbench.backends import get_backend
from swishbench.config import load_config
from swishbench.kernels import numba_xpbd_lanes
from swishbench.machine import machine_info
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import sample_poses
from swishbench.pipeline.bake.simulate import run_protocol


def protocol_s(setup, solver, angles, kernel: str) -> tuple[float, np.ndarray]:
    """Seconds of one protocol of ``angles`` on ``kernel``, and its final positions."""
    solver.kernel = kernel
    t0 = time.perf_counter()
    x, _ = run_protocol(setup, solver, angles)
    return time.perf_counter() - t0, x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quick.toml")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batches", default="8,16,32,64")
    ap.add_argument("--label", default=socket.gethostname())
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    asset = cfg.asset_names()[0]
    setup = AssetSetup.build(cfg, asset)
    batches = [int(b) for b in args.batches.split(",")]
    angles = sample_poses(cfg.poses, setup.limits).angles
    if len(angles) < max(batches + [numba_xpbd_lanes.LANES]):
        raise SystemExit(f"{args.config}: {len(angles)} poses, fewer than the largest batch")
    solver = get_backend("numba").cloth_solver(setup.model)
    picks = {b: solver.kernel_for(b) for b in batches}
    threads = numba.get_num_threads()
    for kernel in ("serial", "lanes"):
        protocol_s(setup, solver, angles[:2], kernel)  # compile

    lanes = numba_xpbd_lanes.LANES
    group = angles[:lanes]
    numba.set_num_threads(1)
    one = {"serial": [], "lanes": []}
    for _ in range(args.repeats):
        for kernel in one:
            one[kernel].append(protocol_s(setup, solver, group, kernel)[0] / lanes)
    numba.set_num_threads(threads)
    cost = statistics.median(one["lanes"]) / statistics.median(one["serial"])
    print(f"one thread, {lanes} poses: serial {statistics.median(one['serial']):.3f} s a pose, "
          f"lanes {statistics.median(one['lanes']):.3f} s a lane: lane cost {cost:.2f}")

    rows = []
    for batch in batches:
        seconds = {"serial": [], "lanes": []}
        for _ in range(args.repeats):
            finals = {}
            for kernel in seconds:
                s, finals[kernel] = protocol_s(setup, solver, angles[:batch], kernel)
                seconds[kernel].append(s)
            if not np.array_equal(finals["serial"], finals["lanes"]):
                raise SystemExit(f"batch {batch}: the kernels' final positions differ")
        med = {k: statistics.median(v) for k, v in seconds.items()}
        rows.append({"batch": batch, "picked": picks[batch], "seconds": seconds, "median_s": med,
                     "poses_per_s": {k: batch / v for k, v in med.items()},
                     "lanes_speedup": med["serial"] / med["lanes"], "bits_equal": True})
        print(f"batch {batch:>3}: serial {batch / med['serial']:.2f} poses/s, lanes {batch / med['lanes']:.2f} "
              f"poses/s ({med['serial'] / med['lanes']:.2f}x), picked {picks[batch]}")

    result = {
        "schema": "swishbench.solver_lanes/1",
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info(),
        "config": args.config, "asset": asset, "sim_vertices": setup.model.n_particles,
        "constraints": len(setup.model.constraints), "substeps": cfg.solver.substeps,
        "iterations": cfg.solver.iterations,
        "frames": cfg.protocol.transition_frames + cfg.protocol.settle_frames,
        "lanes": lanes, "threads": threads, "repeats": args.repeats,
        "one_thread_s_per_pose": one, "lane_cost": cost,
        "lane_cost_in_code": numba_xpbd_lanes.LANE_COST,
        "batches": rows,
    }
    out = Path(args.out or Path(__file__).parents[1] / "results" / f"solver_lanes_{args.label}.json")
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
