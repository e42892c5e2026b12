"""The torch backend's Triton frame (option triton) on CUDA at several block shapes: device
time of the frame's CUDA graph and of each stage's, by CUDA events over replays (median
of 7 rounds of 100), on a random model of the quick asset's size (1k mesh), beside the
torch-ops frame, each in order and forked (select + unpack beside deform). Writes JSON; compare figures within one run only."""

import argparse
import json
import statistics

import numpy as np
import torch

from swishbench.backends import get_backend
from swishbench.kernels import triton_runtime as tk
from swishbench.testing import random_model, random_rotations


def replay_us(run, reps=100, rounds=7):
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    out = []
    for _ in range(rounds):
        torch.cuda.synchronize()
        start.record()
        for _ in range(reps):
            run()
        end.record()
        end.synchronize()
        out.append(1e3 * start.elapsed_time(end) / reps)
    return statistics.median(out)


def measure(model, players, options):
    rt = get_backend("torch").runtime(model, "cuda", "float32", players, decay=0.25, options=options)
    rt.set_rotations(random_rotations(players, np.random.default_rng(players)))
    rt.frame()  # captures the frame's graph
    row = {"frame": replay_us(rt.frame)}
    for stage, run in rt.stage_sequence():
        run()
        row[stage] = replay_us(run)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--players", default="93,1024,16384")
    ap.add_argument("--blocks", default="16:8:1,16:16:2,16:32:4,16:64:8,32:32:8",
                    help="BLOCK_PLAYERS:BLOCK_VERTS:DEFORM_WARPS (deform tiles and their warps, 4 tile elements a "
                         "thread keeps ptxas from spilling; BLOCK_PLAYERS also sets inference and select)")
    ap.add_argument("--out", default="torch_triton_blocks.json")
    args = ap.parse_args()
    model = random_model("1k", seed=0)
    rows = []
    for p in (int(x) for x in args.players.split(",")):
        for plan, opts in (("torch ops", {}), ("torch ops forked", {"fork": True})):
            rows.append({"players": p, "plan": plan, **measure(model, p, opts)})
            print(rows[-1], flush=True)
        for pair in args.blocks.split(","):
            block_players, verts, warps = (int(x) for x in pair.split(":"))
            tk.BLOCK_PLAYERS = block_players  # the deform tile goes by the runtime's option
            for fork in (False, True):
                rows.append({"players": p, "plan": f"triton {pair}{' forked' if fork else ''}",
                             **measure(model, p, {"triton": True, "fork": fork, "triton_tile": f"{verts}:{warps}"})})
                print(rows[-1], flush=True)
    json.dump({"device": torch.cuda.get_device_name(), "rows": rows}, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
