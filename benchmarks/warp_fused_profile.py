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


def profile(frame, reps):
    """Per-kernel device time of ``frame()`` (a callable issuing one frame) over ``reps``."""
    import torch
    from torch.profiler import ProfilerActivity, profile as torch_profile

    for _ in range(5):
        frame()
    torch.cuda.synchronize()
    with torch_profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(reps):
            frame()
        torch.cuda.synchronize()
    kernels = [e for e in prof.events() if e.device_type.name == "CUDA"]
    kernels.sort(key=lambda e: e.time_range.start)
    per_name = defaultdict(list)
    for e in kernels:
        name = e.name.split("_cuda_kernel")[0].replace("_build_", "").split("__locals__")[-1].rsplit("_", 1)[0]
        per_name[name].append(e.time_range.elapsed_us())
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


def _graph(wp, dev, issue, *keep):
    """``issue`` captured as one CUDA graph; a replay callable that also keeps ``keep``
    (the arrays the graph reads) alive: a graph holds raw pointers, not the arrays."""
    issue()
    wp.synchronize_device(dev)
    with wp.ScopedCapture(device=dev) as capture:
        issue()

    def replay(graph=capture.graph, keep=keep):
        wp.capture_launch(graph)

    return replay


def plan_frame(rt, block_dim, rows, ppt):
    """A fused plan of other block shapes over the runtime's buffers, as one CUDA graph."""
    from swishbench.kernels.warp_fused import FusedPlan

    wp = rt._wp
    plan = FusedPlan(wp, rt._dev, rt.dtype, rt.model, rt.layout, rt.buffers, drama=rt.drama, decay=rt.decay,
                     block_dim=int(block_dim) or None, mlp_rows=int(rows), deform_ppt=int(ppt))
    return _graph(wp, rt._dev, plan.run_frame, plan)


def floors(rt, players):
    """Kernels that do (almost) nothing over the unpack grid (players x texels, block 128
    and 256) and a float copy of the textures: what a launch of that size costs at least."""
    wp, dev = rt._wp, rt._dev

    @wp.kernel(enable_backward=False, module="unique")
    def touch(x: wp.array4d(dtype=wp.float32)):
        p, t = wp.tid()
        if p < 0:  # never: the grid's cost alone
            x[0, 0, 0, 0] = 1.0

    @wp.kernel(enable_backward=False, module="unique")
    def copy(src: wp.array(dtype=wp.float32), dst: wp.array(dtype=wp.float32)):
        i = wp.tid()
        dst[i] = src[i] * 0.5

    tex = rt.buffers["textures"]
    n = tex.size
    a = wp.ones(n, dtype=wp.float32, device=dev)
    b = wp.zeros(n, dtype=wp.float32, device=dev)
    texels = tex.shape[1] * tex.shape[2]
    out = []
    for bd in (128, 256):
        out.append((f"empty/{bd}", _graph(wp, dev, lambda bd=bd: wp.launch(touch, dim=(players, texels), inputs=[tex],
                                                                              device=dev, block_dim=bd))))
    out.append(("copy/256", _graph(wp, dev, lambda: wp.launch(copy, dim=n, inputs=[a, b], device=dev, block_dim=256),
                                   a, b)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--players", default="93,1024,16384")
    ap.add_argument("--model", default=None, help="a trained model file (default: random_model('1k'))")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--fork", action="store_true", help="the forked frame (select + unpack on a second stream)")
    ap.add_argument("--sweep", default="",
                    help="plans to compare beside the runtime's, e.g. '0:1:1,0:8:4' "
                         "(block_dim (0: the plan's):mlp_rows:deform_ppt)")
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
        plans = [("runtime", rt.frame)] + [(v, plan_frame(rt, *v.split(":"))) for v in args.sweep.split(",") if v]
        plans += floors(rt, players)
        for label, frame in plans:
            row = {"players": players, "plan": label, **profile(frame, args.reps)}
            rows.append(row)
            kern = "  ".join(f"{k} {v:.2f}" for k, v in row["per_kernel_us"].items())
            print(f"P={players:<6} {label:<12} span {row['frame_span_us']:.1f} us, kernels {row['frame_busy_us']:.1f} us "
                  f"({row['kernels_a_frame']} a frame) | {kern}", flush=True)
    out = Path(args.out or "warp_fused_profile.json")
    out.write_text(json.dumps({"schema": "swishbench.warp_fused_profile/1", "machine": machine_info(),
                               "fork": args.fork, "runs": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
