"""Bake throughput with the local executor against Dask (1, 2, ... workers) on the same spec.

One loopback LocalCluster per worker count is started up front; then each round bakes the
spec with the local executor and on each cluster in turn (interleaved, so a drift of the
machine's speed hits all alike). A cluster's first bake is "cold" (its workers build the
asset and load the solver, as a user's first bake does), the later ones "warm" (the
workers' asset cache is filled: the steady state of a long bake). Reported: the median
of each, the Dask overhead per batch, (dask wall - local wall) / batches, and, measured
apart, the round trip of an empty task and of one batch's result (the bytes a worker sends
back). All files must be byte-identical. Writes results/bake_dask_<label>.json.

    python benchmarks/bake_dask.py [--config quick.toml] [--workers 1,2] [--repeats 3] [--poses N] [--label dev-2core]
    python benchmarks/bake_dask.py --config production.toml --backend torch --device cuda --workers 1
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import hashlib
import json
import socket
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from swishbench.config import load_config
from swishbench.machine import machine_info
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.executors import make_executor
from swishbench.pipeline.bake.job import LocalExecutor, bake_asset, build_solver
from swishbench.pipeline.bake.simulate import run_protocol


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def spec(args):
    cfg = load_config(args.config)
    bake = {k: v for k, v in (("backend", args.backend), ("device", args.device), ("batch", args.batch)) if v}
    cfg = cfg.model_copy(update={"bake": cfg.bake.model_copy(update=bake)})
    if args.poses:  # a smaller spec of the same asset: Sobol samples only
        cfg = cfg.model_copy(update={"poses": cfg.poses.model_copy(update={"animations": 0, "sobol": args.poses})})
    return cfg


def run_row(report, **extra) -> dict:
    return {"wall_s": report.wall_s, "baked_poses": report.baked_poses, "poses_per_s": report.poses_per_s, "solver_s": report.solver_s,
            "targets_s": report.targets_s, "write_s": report.write_s, **extra}


def _echo(x):
    return x


def _batch_sized_result(shapes: dict):
    from swishbench.pipeline.bake.simulate import BatchResult

    return BatchResult(**{name: np.zeros(shape, dtype) for name, (shape, dtype) in shapes.items()})


def round_trips(client, shapes: dict, n_empty: int = 50, n_batch: int = 5) -> dict:
    """Median ms of a submit -> result of an empty task and of a task returning one batch's arrays."""
    def median_ms(fn, args, n):
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            client.submit(fn, *args, pure=False).result()
            times.append(1e3 * (time.perf_counter() - t0))
        return statistics.median(times)

    return {"empty_task_round_trip_ms": median_ms(_echo, (0,), n_empty),
            "batch_result_round_trip_ms": median_ms(_batch_sized_result, (shapes,), n_batch),
            "batch_result_mb": sum(int(np.prod(s)) * np.dtype(d).itemsize for s, d in shapes.values()) / 1e6}


def batch_shapes(cfg, report) -> dict:
    b, nm = cfg.bake.batch, cfg.normal_map
    return {"rotations": ((b, 4, 4), "float32"), "positions": ((b, report.sim_vertices, 3), "float32"),
            "residual": ((b,), "float32"), "penetration": ((b,), "float32"), "flags": ((b,), "uint8"),
            "offsets": ((b, report.game_vertices, 3), "float32"), "maps": ((b, nm.height, nm.width, 2), "float16")}


def warm_up_local_solver(cfg, asset: str) -> None:
    """Compile (or load) the solver and start its threads in this process before any cluster
    exists, so no local round pays for it and it starts with this process's own settings."""
    setup = AssetSetup.build(cfg, asset)
    run_protocol(setup, build_solver(setup, cfg.bake.backend, cfg.bake.device, cfg.bake.precision), np.zeros((1, 4, 2)))


def median_row(runs: list[dict]) -> dict:
    """The median of each timing over ``runs``, with every run's wall time beside it."""
    row = {k: statistics.median(r[k] for r in runs) for k in ("wall_s", "solver_s", "targets_s", "write_s")}
    row.update(poses_per_s=runs[0]["baked_poses"] / row["wall_s"], walls_s=[r["wall_s"] for r in runs],
               runs=len(runs), worker_poses=runs[-1].get("worker_poses", {}))
    return row


def dask_row(n: int, args, start_s: float, trips: dict, runs: list, local: dict, batches: int, identical: bool) -> dict:
    cold, warm = median_row(runs[:1]), median_row(runs[1:] or runs[:1])
    return {"executor": "dask", "workers": n, "threads_per_worker": args.threads_per_worker,
            "cluster_start_s": start_s, **trips, "identical_to_local": identical, "cold": cold, "warm": warm,
            "overhead_per_batch_ms": {k: 1e3 * (r["wall_s"] - local["wall_s"]) / batches
                                      for k, r in (("cold", cold), ("warm", warm))},
            "overhead_fraction": {k: r["wall_s"] / local["wall_s"] - 1 for k, r in (("cold", cold), ("warm", warm))}}


def arm_watchdog(seconds: float) -> None:
    """Dump every thread's stack to stderr after ``seconds`` (and every ``seconds`` after),
    in whichever process calls it; a local cluster's workers write to this terminal."""
    faulthandler.dump_traceback_later(seconds, repeat=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quick.toml")
    ap.add_argument("--asset", default=None)
    ap.add_argument("--backend", default=None, help="numpy | numba | torch | warp (default: the config's)")
    ap.add_argument("--device", default=None, help="cpu | cuda (default: the config's)")
    ap.add_argument("--batch", type=int, default=None, help="poses per batch (default: the config's)")
    ap.add_argument("--poses", type=int, default=None, help="bake this many Sobol poses instead of the config's poses")
    ap.add_argument("--workers", default="1,2", help="comma-separated Dask worker counts")
    ap.add_argument("--threads-per-worker", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3, help="rounds of (local, each cluster), interleaved")
    ap.add_argument("--watchdog", type=float, default=None,
                    help="seconds: if the run is still going then, every process (client and workers) prints "
                         "its threads' stacks to stderr (to see where a bake that does not finish waits)")
    ap.add_argument("--label", default=socket.gethostname())
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = spec(args)
    asset = args.asset or cfg.asset_names()[0]
    machine = machine_info()  # before any cluster: its nannies change this process's thread variables
    work = Path(tempfile.mkdtemp(prefix="bake_dask_"))
    counts = [int(w) for w in args.workers.split(",")]
    warm_up_local_solver(cfg, asset)
    local_runs, dask_runs, hashes = [], {n: [] for n in counts}, set()
    with contextlib.ExitStack() as stack:
        clusters, starts = {}, {}
        for n in counts:  # all started up front, then used in turn: idle workers cost next to nothing
            t0 = time.perf_counter()
            clusters[n] = stack.enter_context(make_executor("dask", workers=n, threads_per_worker=args.threads_per_worker,
                                                            device=cfg.bake.device))
            starts[n] = time.perf_counter() - t0
            if args.watchdog:
                clusters[n].client.run(arm_watchdog, args.watchdog)
        if args.watchdog:
            arm_watchdog(args.watchdog)
        # Rounds interleave the executors, so a drift of the machine's speed hits them alike.
        for r in range(args.repeats):
            report = bake_asset(cfg, asset, work / f"local-{r}", executor=LocalExecutor())
            local_runs.append(run_row(report))
            hashes.add(sha256(report.path))
            print(f"round {r}: local {report.poses_per_s:.2f} poses/s ({report.wall_s:.1f} s)", flush=True)
            for n, ex in clusters.items():
                report = bake_asset(cfg, asset, work / f"dask{n}-{r}", executor=ex)
                dask_runs[n].append(run_row(report, worker_poses=report.worker_poses))
                hashes.add(sha256(report.path))
                print(f"round {r}: dask {n} worker(s) {report.poses_per_s:.2f} poses/s ({report.wall_s:.1f} s)", flush=True)
        trips = {n: round_trips(ex.client, batch_shapes(cfg, report)) for n, ex in clusters.items()}
    identical = len(hashes) == 1
    local = median_row(local_runs)
    batches = -(-report.poses // cfg.bake.batch)
    rows = [{"executor": "local", **local}]
    rows += [dask_row(n, args, starts[n], trips[n], dask_runs[n], local, batches, identical) for n in counts]
    for row in rows[1:]:
        print(f"dask {row['workers']} worker(s): cold {row['cold']['poses_per_s']:.2f}, warm {row['warm']['poses_per_s']:.2f} "
              f"poses/s (local {local['poses_per_s']:.2f}); overhead per batch {row['overhead_per_batch_ms']['cold']:.0f} / "
              f"{row['overhead_per_batch_ms']['warm']:.0f} ms; empty task {row['empty_task_round_trip_ms']:.1f} ms, "
              f"batch result ({row['batch_result_mb']:.1f} MB) {row['batch_result_round_trip_ms']:.1f} ms")
    if not identical:
        raise SystemExit("the executors baked different bytes")
    result = {
        "schema": "swishbench.bake_dask/1", "machine": machine,
        "config": args.config, "asset": asset, "backend": cfg.bake.solver_label,
        "poses": report.poses, "batch": cfg.bake.batch, "batches": batches, "poses_override": args.poses,
        "repeats": args.repeats, "sim_vertices": report.sim_vertices, "game_vertices": report.game_vertices,
        "substeps_per_pose": report.substeps_per_pose, "sha256": hashes.pop(), "identical_bytes": identical,
        "runs": rows,
    }
    out = Path(args.out or Path(__file__).parents[1] / "results" / f"bake_dask_{args.label}.json")
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
