"""Bake throughput of each solver backend on the same poses, in one run.

Throughput is pose x sim-vertex x substep per second over the whole transition protocol
(host kinematics included, compilation excluded: each backend is warmed up on one pose
first). Writes results/bake_throughput_<host>.json.

    python benchmarks/bake_throughput.py [--config quick.toml] [--poses 16] [--backends numpy,numba]
"""

from __future__ import annotations

import argparse
import json
import socket
import time
from pathlib import Path

from swishbench.backends import get_backend
from swishbench.backends.registry import probe
from swishbench.config import load_config
from swishbench.machine import machine_info
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import sample_poses
from swishbench.pipeline.bake.simulate import run_protocol


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quick.toml")
    ap.add_argument("--asset", default=None)
    ap.add_argument("--poses", type=int, default=16)
    ap.add_argument("--backends", default="numpy,numba")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    asset = args.asset or cfg.asset_names()[0]
    setup = AssetSetup.build(cfg, asset)
    angles = sample_poses(cfg.poses, setup.limits).angles[: args.poses]
    frames = cfg.protocol.transition_frames + cfg.protocol.settle_frames
    substeps = frames * cfg.solver.substeps
    rows = []
    for name in args.backends.split(","):
        solver = get_backend(name).cloth_solver(setup.model)
        t0 = time.perf_counter()
        run_protocol(setup, solver, angles[:1])
        warm = time.perf_counter() - t0
        t0 = time.perf_counter()
        run_protocol(setup, solver, angles)
        wall = time.perf_counter() - t0
        rows.append({
            "backend": name, "version": probe(name).version, "device": "cpu", "poses": len(angles),
            "batch": len(angles), "wall_s": wall, "warmup_s": warm, "poses_per_s": len(angles) / wall,
            "throughput_pose_vertex_substep_per_s": len(angles) * setup.model.n_particles * substeps / wall,
        })
        print(f"{name:>6}: {rows[-1]['poses_per_s']:.3f} poses/s, "
              f"{rows[-1]['throughput_pose_vertex_substep_per_s']:.3g} pose*vertex*substep/s (warm-up {warm:.1f} s)")
    by = {r["backend"]: r for r in rows}
    result = {
        "schema": "swishbench.bake_throughput/1",
        "machine": machine_info(),
        "config": args.config, "asset": asset, "sim_vertices": setup.model.n_particles,
        "game_vertices": len(setup.game.rest), "substeps_per_pose": substeps,
        "constraints": len(setup.model.constraints), "colours": setup.model.n_colours,
        "backends": rows,
    }
    if "numpy" in by and "numba" in by:
        result["numba_speedup_over_numpy"] = by["numba"]["poses_per_s"] / by["numpy"]["poses_per_s"]
        print(f"numba / numpy: {result['numba_speedup_over_numpy']:.1f}x")
    out = Path(args.out or Path(__file__).parents[1] / "results" / f"bake_throughput_{socket.gethostname()}.json")
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
