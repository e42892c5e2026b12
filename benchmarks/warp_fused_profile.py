"""Device time of each kernel of the warp fused frame (CUPTI, through torch.profiler), on CUDA.

The harness times stages and the frame with CUDA events; this says which kernel of the
graph the time is in, and how much of the frame is gaps between kernels. For each player
count: the fused runtime's frame (one CUDA graph) replayed ``--reps`` times under the
profiler; per kernel, the mean device time a frame; and the frame's span (first kernel
start to last kernel end, median over frames) against the sum of its kernels.

    PYTHONPATH=/tmp/site:$PWD python benchmarks/warp_fused_profile.py --players 93,1024,16384
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from swishbench.backends.placement import build_runtime
from swishbench.backends.base import Layout
from swishbench.machine import machine_info
from swishbench.testing import random_model, random_rotations


def profile(rt, reps):
    import torch
    from torch.profiler import ProfilerActivity, profile as torch_profile

    for _ in range(5):
        rt.frame()
    rt.synchronize()
    with torch_profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(reps):
            rt.frame()
        rt.synchronize()
        torch.cuda.synchronize()
    kernels = [e for e in prof.events() if e.device_type.name == "CUDA"]
    kernels.sort(key=lambda e: e.time_range.start)
    per_name = defaultdict(list)
    for e in kernels:
        per_name[e.name.split("_cuda_kernel")[0]].append(e.time_range.elapsed_us())
    n = len(kernels) // reps if reps else 0
    spans, busy = [], []
    for f in range(reps):
        chunk = kernels[f * n:(f + 1) * n]
        if chunk:
            spans.append(chunk[-1].time_range.end - chunk[0].time_range.start)
            busy.append(sum(e.time_range.elapsed_us() for e in chunk))
    return {"kernels_a_frame": n,
            "per_kernel_us": {k: float(np.mean(v)) for k, v in per_name.items()},
            "frame_span_us": float(np.median(spans)) if spans else None,
            "frame_busy_us": float(np.median(busy)) if busy else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--players", default="93,1024,16384")
    ap.add_argument("--model", default=None, help="a trained model file (default: random_model('1k'))")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--fork", action="store_true", help="the forked frame (select + unpack on a second stream)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.model:
        from swishbench.pipeline.learn.model import load_model

        model = load_model(args.model)
    else:
        model = random_model("1k", seed=0)
    rng = np.random.default_rng(0)
    rows = []
    for players in [int(p) for p in args.players.split(",")]:
        rt = build_runtime(model, "warp:cuda", players, decay=0.25,
                           options={"warp": {"fused": True, "fork": args.fork}}, layout=Layout.full(players))
        rt.set_rotations(random_rotations(players, rng))
        row = {"players": players, **profile(rt, args.reps)}
        rows.append(row)
        kern = "  ".join(f"{k} {v:.2f}" for k, v in row["per_kernel_us"].items())
        print(f"P={players:<6} span {row['frame_span_us']:.1f} us, kernels {row['frame_busy_us']:.1f} us "
              f"({row['kernels_a_frame']} a frame) | {kern}", flush=True)
    out = Path(args.out or "warp_fused_profile.json")
    out.write_text(json.dumps({"schema": "swishbench.warp_fused_profile/1", "machine": machine_info(),
                               "fork": args.fork, "runs": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
