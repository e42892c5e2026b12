"""The bake's targets (offsets, normal maps, checks) on the host: where a task's time goes,
and the target pool's throughput at 1 .. N workers, in one run.

Behind a GPU bake's solver, a batch's targets run as tasks of TARGET_CHUNK poses on a
thread pool; when they take longer than the solver, the solver waits ("wait for commit" in
``swishbench bake``'s report). This times one task's parts on one thread, then a batch of
poses through the pool at each worker count (pyFFTW on one thread a task, as the bake
runs it; ``--fft-threads-auto`` adds the former every-core FFT at the largest count), so
the pool's scaling on this host says whether the targets are bound by the cores, the GIL
or memory; then, at the largest count, task sizes against the bake's (``--chunks``), in
interleaved rounds (a paired design: each round's ratio is within one stretch of the host's
state); and, where numba is installed, the compiled steps (normalisation with the float16
cast, signed distance) against numpy's, a task on one thread and the pool at the most
workers, interleaved too. States are the rest pose plus 1 mm noise (the work does not
depend on the values).

    python benchmarks/bake_targets.py --config production.toml --out results/bake_targets_<machine>.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from swishbench.config import load_config
from swishbench.machine import machine_info
from swishbench import kernels
from swishbench.pipeline.bake import simulate
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.colliders import signed_distance
from swishbench.pipeline.bake.job import TARGET_CHUNK, target_workers
from swishbench.pipeline.bake.poses import sample_poses

from bake_kinematics import timed  # benchmarks/ is the script's folder: on sys.path


COMPILED_STEPS = ("numba_xpbd", "numba_normalmap")  # the signed distance, the normalisation


def table(record: dict) -> str:
    """The record as the bake guide's Markdown table (generated, tested): one task's parts on
    one thread, the pool's throughput at each worker count, the task sizes compared."""
    m = record["machine"]
    cpu = m.get("cpu_id", {})
    lines = [f"{record['config']}, {record['chunk']} poses a task, on {m.get('cpu', '?')} (family {cpu.get('family')} "
             f"model {cpu.get('model')}), {record['cores']} cores, commit {m['git']['commit'][:7]}"
             f"{' (with uncommitted changes)' if m['git'].get('dirty') else ''}:", "",
             "| part | ms a task (median) |", "|---|---:|"]
    lines += [f"| {name} | {r['median_ms']:.1f} |" for name, r in record["task_parts"].items()]
    lines += ["", "| workers | FFT threads a task | poses/s |", "|---:|---|---:|"]
    lines += [f"| {r['workers']} | {r['fft_threads']} | {r['poses_per_s']:.0f} |" for r in record["pool"]]
    base = record["chunks_poses_per_s"].get(str(record["chunk"]))
    for k, rates in record["chunks_poses_per_s"].items():
        if base and k != str(record["chunk"]):
            ratio = np.array(rates) / np.array(base)
            lines += ["", f"{k} poses a task against {record['chunk']}: throughput ratio {np.median(ratio):.2f} "
                      f"[{ratio.min():.2f}, {ratio.max():.2f}] over {len(ratio)} interleaved rounds."]
    workers = max((r["workers"] for r in record["pool"]), default="?")
    for key, what in (("task", "a task on one thread"), ("pool", f"the pool of {workers} workers")):
        pair = record.get("compiled_vs_numpy", {}).get(key)
        if pair:
            ratio = np.array(pair["compiled_s"]) / np.array(pair["numpy_s"])
            lines += ["", f"Compiled normalisation (with the float16 cast) and signed distance against numpy's, {what}: time ratio "
                      f"{np.median(ratio):.2f} [{ratio.min():.2f}, {ratio.max():.2f}] over {len(ratio)} interleaved rounds."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="production.toml")
    ap.add_argument("--asset", default=None)
    ap.add_argument("--poses", type=int, default=512, help="poses through the pool per worker count")
    ap.add_argument("--workers", default=None, help="comma-separated worker counts (default 1,2,4,.. up to the bake's)")
    ap.add_argument("--fft-threads-auto", action="store_true")
    ap.add_argument("--chunks", default=None, help="comma-separated poses a task to compare with the bake's "
                    f"{TARGET_CHUNK} (e.g. 1,16)")
    ap.add_argument("--rounds", type=int, default=6, help="interleaved rounds of the --chunks comparison")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    setup = AssetSetup.build(cfg, args.asset or cfg.asset_names()[0])
    fft = cfg.normal_map.fft
    angles = sample_poses(cfg.poses, setup.limits).angles[: args.poses]
    rng = np.random.default_rng(0)
    x = setup.sim.rest[None] + rng.normal(0.0, 1e-3, (len(angles),) + setup.sim.rest.shape)
    v = rng.normal(0.0, 1e-3, x.shape)
    c = TARGET_CHUNK
    a, xc, vc = angles[:c], x[:c], v[:c]

    def through_pool(pool, k, fft_threads=1) -> float:
        """Seconds for every pose's targets as tasks of ``k`` poses on ``pool``."""
        t0 = time.perf_counter()
        list(pool.map(lambda lo: simulate.targets(setup, angles[lo:lo + k], x[lo:lo + k], v[lo:lo + k], fft,
                                                  fft_threads), range(0, len(angles), k)))
        return time.perf_counter() - t0

    R, t = setup.transforms(a)
    game_pos, _ = simulate.game_offsets(setup, xc, R, t)
    parts = {
        "task (one thread)": timed(lambda: simulate.targets(setup, a, xc, vc, fft, 1), args.reps),
        "transforms": timed(lambda: setup.transforms(a), args.reps),
        "signed distance": timed(lambda: signed_distance(xc, setup.colliders, setup.collider_rig.pose(R, t)), args.reps),
        "offsets (unskin)": timed(lambda: simulate.game_offsets(setup, xc, R, t), args.reps),
        "normal maps": timed(lambda: simulate.normal_maps(setup, xc, game_pos, fft, 1), args.reps),
    }
    for k, r in parts.items():
        print(f"[bake_targets] {k}: {r['median_ms']:.1f} ms a task of {c} poses")

    most = target_workers()
    counts = [int(w) for w in args.workers.split(",")] if args.workers else sorted(
        {w for w in (1, 2, 4, 8, 16) if w <= most} | {most})
    runs = []
    for w, fft_threads in [(w, 1) for w in counts] + ([(most, None)] if args.fft_threads_auto else []):
        with ThreadPoolExecutor(max_workers=w) as pool:
            r = timed(lambda: through_pool(pool, c, fft_threads), max(1, args.reps // 2))
        r.update(workers=w, fft_threads=fft_threads or "every core",
                 poses_per_s=len(angles) / (r["median_ms"] / 1e3))
        runs.append(r)
        print(f"[bake_targets] {w} workers, fft threads {r['fft_threads']}: {r['poses_per_s']:.0f} poses/s "
              f"({r['median_ms']:.0f} ms for {len(angles)})")
    chunks = {}
    if args.chunks:
        sizes = [c] + [int(k) for k in args.chunks.split(",") if int(k) != c]
        chunks = {k: [] for k in sizes}
        with ThreadPoolExecutor(max_workers=most) as pool:
            def rate(k):
                return len(angles) / through_pool(pool, k)
            for k in sizes:
                rate(k)  # warm: FFTW plans, heap
            for i in range(args.rounds):
                for k in (sizes if i % 2 == 0 else sizes[::-1]):
                    chunks[k].append(rate(k))
        for k in sizes[1:]:
            ratio = np.array(chunks[k]) / np.array(chunks[c])
            print(f"[bake_targets] {most} workers, {k} poses a task against {c}: throughput ratio median "
                  f"{np.median(ratio):.3f} [{ratio.min():.3f}, {ratio.max():.3f}] over {args.rounds} rounds")
    # The compiled steps (normalisation, signed distance) against numpy's, in one process:
    # a task on one thread and the pool at the most workers, interleaved rounds (paired).
    compiled, pairs = {}, {"task": [], "pool": []}
    if kernels.compiled("numba_xpbd") is not None and kernels.compiled("numba_normalmap") is not None:
        with ThreadPoolExecutor(max_workers=most) as pool:
            def task_s():
                t0 = time.perf_counter()
                simulate.targets(setup, a, xc, vc, fft, 1)
                return time.perf_counter() - t0

            def pool_s():
                return through_pool(pool, c)
            for i in range(args.rounds):
                for numpy_steps in ((False, True) if i % 2 == 0 else (True, False)):
                    with kernels.numpy_paths(*(COMPILED_STEPS if numpy_steps else ())):
                        t, p = task_s(), pool_s()
                    pairs["task"].append((numpy_steps, t))
                    pairs["pool"].append((numpy_steps, p))
        for key in pairs:
            comp = np.array([t for n, t in pairs[key] if not n])
            nump = np.array([t for n, t in pairs[key] if n])
            ratio = comp / nump
            compiled[key] = {"compiled_s": comp.tolist(), "numpy_s": nump.tolist()}
            print(f"[bake_targets] compiled steps against numpy's, {key}: time ratio median {np.median(ratio):.3f} "
                  f"[{ratio.min():.3f}, {ratio.max():.3f}] over {args.rounds} rounds")
    record = {"benchmark": "bake_targets", "config": args.config, "fft": fft, "chunk": c, "poses": len(angles),
              "cores": os.cpu_count(), "task_parts": parts, "pool": runs,
              "chunks_poses_per_s": {str(k): r for k, r in chunks.items()}, "compiled_vs_numpy": compiled,
              "machine": machine_info()}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
