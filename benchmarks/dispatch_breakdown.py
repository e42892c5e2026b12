"""The issuing thread's CPU time of each piece of a warp fused frame on CUDA (time.thread_time
over batches of 8 calls, fewer than the pinned slots, the queue drained between batches): the rotation check, the cast into a
pinned slot, the slot's event wait, the copy call, the event record, the graph launch with
and without the copy as its first node.

The pieces are timed outside the runtime's own bookkeeping (slots claimed and a slot-0
graph launched behind its back; safe only because each batch is drained), and the
"set_rotations" row alone re-stages one slot (a frame's slot is claimed once): read the
two "set_rotations + frame" rows for what a frame costs.

``--overlapped`` adds Swish's overlapped placement (numba inference on the host, the rest
warp fused forked on CUDA): the wall time of each call the mixed frame makes (the device
frame's graph launch with its transfer, the host inference of the next pose), of
``set_rotations``, and of the whole frame, so the host's busy time is broken down."""

import argparse
import json
import time

import numpy as np

from swishbench.backends import get_backend
from swishbench.backends.placement import build_runtime
from swishbench.testing import random_model, random_rotations


def per_call_us(fn, n=2000, batch=8, sync=None, clock=time.thread_time):
    """us a call of ``fn`` by ``clock`` (the issuing thread's CPU time by default; the wall
    clock for a call whose work runs on other threads too), the queue drained between batches."""
    total = 0.0
    for _ in range(n // batch):
        t0 = clock()
        for _ in range(batch):
            fn()
        total += clock() - t0
        if sync:
            sync()
    return 1e6 * total / (n // batch * batch)


def overlapped_rows(model, q, p):
    """Wall time of each piece of Swish's overlapped frame, 93 players by default."""
    rt = build_runtime(model, {"inference": "numba:cpu", "deform": "warp:cuda", "select": "warp:cuda",
                               "unpack": "warp:cuda"}, p, decay=0.25,
                       options={"warp": {"fused": True, "fork": True}}, overlap=True)
    for _ in range(5):
        rt.set_rotations(q)
        rt.frame()
    rt.synchronize()
    sync = rt.synchronize

    def wall_us(fn):
        return per_call_us(fn, sync=sync, clock=time.perf_counter)

    rows = {"set_rotations (host check + pose copy)": wall_us(lambda: rt.set_rotations(q))}
    for i, call in enumerate(rt._frame_calls):
        name = getattr(call, "__qualname__", repr(call))
        rows[f"frame call {i}: {name}"] = wall_us(lambda: (rt.set_rotations(q), call())) - \
            rows["set_rotations (host check + pose copy)"]
    host = rt.parts["numba:cpu"]
    rows["host inference alone"] = wall_us(host.inference)
    rows["set_rotations + frame"] = wall_us(lambda: (rt.set_rotations(q), rt.frame()))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--players", type=int, default=93)
    ap.add_argument("--out", default="dispatch_breakdown.json")
    ap.add_argument("--overlapped", action="store_true", help="also break down Swish's overlapped placement")
    args = ap.parse_args()
    p = args.players
    model = random_model("1k", seed=0)
    q = random_rotations(p, np.random.default_rng(0))
    rt = get_backend("warp").runtime(model, "cuda", "float32", p, decay=0.25, options={"fused": True})
    wp = rt._wp
    for _ in range(3):
        rt.set_rotations(q)
        rt.frame()
    rt.synchronize()
    up = rt._uploads["rotations"]
    sync = rt.synchronize
    scratch = rt.rotation_scratch()
    stream = rt._dev.stream
    ev = wp.Event(rt._dev)
    rows = {
        "checked_rotations": per_call_us(lambda: rt.checked_rotations(q, into=scratch), sync=sync),
        "cast into a slot": per_call_us(lambda: np.copyto(up.views[0], scratch, casting="unsafe"), sync=sync),
        "event wait (done)": per_call_us(lambda: wp.synchronize_event(ev), sync=sync),
        "event record": per_call_us(lambda: stream.record_event(ev), sync=sync),
        "copy call (native)": per_call_us(lambda: up.copy(0), sync=sync),
        "claim a slot + cast": per_call_us(lambda: np.copyto(up.views[up.ring.claim()], scratch, casting="unsafe"),
                                           sync=sync),
        "set_rotations": per_call_us(lambda: rt.set_rotations(q), sync=sync),
        "graph launch, kernels only": per_call_us(lambda: wp.capture_launch(rt._graph), sync=sync),
        "graph launch, copy + kernels": per_call_us(lambda: wp.capture_launch(rt._slot_graphs[frozenset({"rotations"})][0]),
                                                    sync=sync),
        "set_rotations + frame": per_call_us(lambda: (rt.set_rotations(q), rt.frame()), sync=sync),
    }
    apart = get_backend("warp").runtime(model, "cuda", "float32", p, decay=0.25,
                                        options={"fused": True, "upload_in_graph": False})
    for _ in range(3):
        apart.set_rotations(q)
        apart.frame()
    apart.synchronize()
    rows["set_rotations + frame, copy apart"] = per_call_us(lambda: (apart.set_rotations(q), apart.frame()),
                                                            sync=apart.synchronize)
    for k, v in rows.items():
        print(f"{k:<32} {v:7.2f} us")
    out = {"players": p, "per_call_thread_us": rows}
    if args.overlapped:
        out["overlapped_wall_us"] = over = overlapped_rows(model, q, p)
        for k, v in over.items():
            print(f"overlapped: {k:<48} {v:7.2f} us")
    json.dump(out, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
