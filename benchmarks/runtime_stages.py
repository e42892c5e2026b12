"""Per-stage runtime cost of each backend, in one run, written to results/.

Each runtime is built, warmed up (its compile/capture time reported apart), then every
step of its frame (``Runtime.stage_sequence``: stages and, for mixed placements, the
transfers) is timed ``--reps`` times with the runtime's own timer (device-synchronised;
CUDA events on GPU), input poses rotating between repetitions; then the whole frame
(``Runtime.frame``: a CUDA-graph replay where the backend captured one). Figures are
median, IQR and p95 in microseconds, and per player.

    python benchmarks/runtime_stages.py --runs numpy:cpu:float64,numba:cpu:float32 --players 1,93,1024
    python benchmarks/runtime_stages.py --runs "mixed=inference@numba:cpu:float32+rest@torch:cuda:float32"
    python benchmarks/runtime_stages.py --model M.h5 --runs numba:cpu:float32 --players 93 --dynamic 0.97

``--dynamic F``: the first round(F x players) players run the dynamics stage (the model must
have one); 0, the default, runs Swish's four stages alone.
"""

from __future__ import annotations

import argparse
import json
import socket
import time
from pathlib import Path

import numpy as np

from swishbench.backends.base import RUNTIME_STAGES, Layout
from swishbench.backends.placement import build_runtime
from swishbench.backends.registry import probe
from swishbench.machine import machine_info
from swishbench.testing import random_model, random_rotations


def parse_run(text: str):
    """'backend:device:dtype' or 'mixed=inference@b:d:t+rest@b:d:t' -> (label, placement, dtypes)."""
    if text.startswith("mixed="):
        placement, dtypes = {}, {}
        for part in text[len("mixed="):].split("+"):
            stages, _, where = part.partition("@")
            b, d, t = where.split(":")
            names = RUNTIME_STAGES if stages == "rest" else stages.split("/")
            for s in names:
                placement.setdefault(s, f"{b}:{d}")
            dtypes[f"{b}:{d}"] = t
        return text, placement, dtypes
    b, d, t = text.split(":")
    return text, f"{b}:{d}", t


def stats(samples_s: list[float]) -> dict:
    us = np.asarray(samples_s) * 1e6
    q1, med, q3, p95 = np.percentile(us, [25, 50, 75, 95])
    return {"median_us": float(med), "iqr_us": float(q3 - q1), "p95_us": float(p95), "reps": len(us)}


def measure(runtime, pool, reps: int) -> dict:
    timer = runtime.timer()
    out = {"steps": []}
    for name, run in runtime.stage_sequence():
        samples = []
        for r in range(reps):
            runtime.set_rotations(pool[r % len(pool)])
            timer.start()
            run()
            samples.append(timer.stop())
        out["steps"].append({"step": name, **stats(samples)})
    samples = []
    for r in range(reps):
        runtime.set_rotations(pool[r % len(pool)])
        timer.start()
        runtime.frame()
        samples.append(timer.stop())
    out["frame"] = stats(samples)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="numpy:cpu:float64,numba:cpu:float32,numba:cpu:float64")
    ap.add_argument("--players", default="1,93,1024")
    ap.add_argument("--mesh", default="1k", help="synthetic model size: tiny, 1k, 4k")
    ap.add_argument("--model", default=None, help="a trained model file instead of a synthetic one")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--dynamic", type=float, default=0.0, help="share of the players that run the dynamics stage")
    ap.add_argument("--options", default="{}", help="JSON runtime options per backend, e.g. '{\"torch\": {\"compile\": true}}'")
    ap.add_argument("--torch-threads", type=int, default=0,
                    help="torch.set_num_threads for CPU torch runs (0: torch's default); recorded")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.torch_threads and any(r.startswith("torch") or "@torch" in r for r in args.runs.split(",")):
        import torch

        torch.set_num_threads(args.torch_threads)
    if args.model:
        from swishbench.pipeline.learn.model import load_model

        model = load_model(args.model)
    else:
        model = random_model(args.mesh, seed=0)
    options = json.loads(args.options)
    rng = np.random.default_rng(0)
    rows = []
    for text in args.runs.split(","):
        label, placement, dtypes = parse_run(text)
        for players in [int(p) for p in args.players.split(",")]:
            pool = [random_rotations(players, rng) for _ in range(8)]
            t0 = time.perf_counter()
            try:
                dynamic = int(round(args.dynamic * players))
                layout = Layout(players, players, players, dynamic=dynamic) if dynamic else None
                rt = build_runtime(model, placement, players, dtype=dtypes, options=options, layout=layout)
                rt.set_rotations(pool[0])
                rt.frame()
                rt.synchronize()
                first = time.perf_counter() - t0
                for _ in range(3):
                    rt.frame()
                result = measure(rt, pool, args.reps)
            except Exception as e:  # one unusable run must not lose the others' figures
                rows.append({"run": label, "players": players, "error": f"{type(e).__name__}: {e}"})
                print(f"{label:>28} P={players:<5} ERROR {type(e).__name__}: {e}", flush=True)
                continue
            row = {"run": label, "players": players, "dynamic_players": dynamic, "setup_and_first_frame_s": first,
                   "compile_s": rt.compile_seconds(), **result,
                   "allocations": [{"name": a.name, "single_bytes": a.single_bytes, "count": a.count,
                                    "total_bytes": a.total_bytes} for a in rt.allocations.entries]}
            for step in row["steps"]:
                step["per_player_us"] = step["median_us"] / players
            row["frame"]["per_player_us"] = row["frame"]["median_us"] / players
            rows.append(row)
            steps = "  ".join(f"{s['step']} {s['median_us']:.1f}" for s in row["steps"])
            print(f"{label:>28} P={players:<5} frame {row['frame']['median_us']:9.1f} us "
                  f"({row['frame']['per_player_us']:.3f} us/player) | {steps}", flush=True)
    backends = sorted({r["run"].split(":")[0].split("=")[-1].split("@")[-1] for r in rows})
    result = {
        "schema": "swishbench.runtime_stages/1", "machine": machine_info(),
        "versions": {b: probe(b).version for b in ("numpy", "numba", "torch", "warp") if probe(b).available},
        "model": {"source": args.model or f"random_model({args.mesh!r})", "vertices": int(len(model.rest)),
                  "components": int(model.components), "database": int(len(model.db_keys)),
                  "map": list(model.map_shape), "hidden": [int(w.shape[0]) for w in model.net_weights[:-1]]},
        "reps": args.reps, "options": options, "runs": rows, "backends": backends,
    }
    out = Path(args.out or Path(__file__).parents[1] / "results" / f"runtime_stages_{socket.gethostname()}.json")
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
