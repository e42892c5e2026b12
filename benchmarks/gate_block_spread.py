"""The spread of the gate's blocks: two workers of the same code, as an A/A gate's blocks.

Each block starts two gate workers of one tree (this checkout, or ``--rev REV`` checked
out in a worktree: to measure an older commit's code), pinned as the gate pins them,
measures ten pairs of rounds in alternating order, and keeps each step's median log-ratio
(the gate's block figure). Over the blocks: per step and statistic, the standard deviation
(what sets the gate's interval width), the mean, the within-process spread of rounds, and
every block's figure, so the distribution's shape (one process in several ~9 % off) shows.

    python benchmarks/gate_block_spread.py OUT.json [--blocks 64] [--rev 116513a]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def measure(tree: Path, blocks: int, artifacts: Path) -> dict:
    from swishbench.harness import gate as g

    scene = (tree / "bench_configs" / "scenes" / "gate.toml").resolve()
    cpu = g.gate_cpu()
    ratios: dict[str, list[float]] = {}
    within: dict[str, list[float]] = {}
    logs = Path(tempfile.mkdtemp(prefix="swishbench-spread-"))
    for b in range(blocks):
        workers = {n: g.Worker(n, tree, scene, None, artifacts, logs / f"{n}.log", cpu=cpu, wait=False)
                   for n in ("a", "b")}
        for w in workers.values():
            w.wait_ready()
        per: dict[tuple, dict[str, list[float]]] = {}
        try:
            for i in range(g.PAIRS_PER_BLOCK):
                for n in (("a", "b") if i % 2 == 0 else ("b", "a")):
                    workers[n].round()
                    for key, value in g.round_values(workers[n], g.STATISTICS).items():
                        per.setdefault(key, {"a": [], "b": []})[n].append(value)
        finally:
            for w in workers.values():
                w.close()
        for (column, step, stat), d in per.items():
            key = f"{column} {step} ({stat})"
            a, bb = np.log(d["a"]), np.log(d["b"])
            ratios.setdefault(key, []).append(float(np.median(bb - a)))
            within.setdefault(key, []).append(float(np.std(a, ddof=1)))
        print(f"block {b + 1}/{blocks}", flush=True)
    return {key: {"block_std": float(np.std(r, ddof=1)), "block_mean": float(np.mean(r)),
                  "round_std_within_process_median": float(np.median(within[key])), "blocks": r}
            for key, r in ratios.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--blocks", type=int, default=64)
    ap.add_argument("--rev", help="measure this commit's code (checked out in a worktree)")
    ap.add_argument("--artifacts", type=Path, default=Path(tempfile.gettempdir()) / "swishbench-spread-artifacts")
    args = ap.parse_args()
    from swishbench.machine import machine_info

    tree, worktree = ROOT, None
    if args.rev:
        worktree = Path(tempfile.mkdtemp(prefix="swishbench-spread-tree-")) / "tree"
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(worktree), args.rev], cwd=ROOT, check=True)
        tree = worktree
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tree, capture_output=True, text=True).stdout.strip()
        steps = measure(tree, args.blocks, args.artifacts)
    finally:
        if worktree:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=ROOT)
    result = {"schema": "swishbench.gate_block_spread/1", "machine": machine_info(), "commit": commit,
              "blocks": args.blocks, "pairs_per_block": 10, "steps": steps}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for key, s in steps.items():
        print(f"{key:32s} block std {100 * s['block_std']:5.2f} %  mean {100 * s['block_mean']:+5.2f} %  "
              f"rounds within a process {100 * s['round_std_within_process_median']:5.2f} %")


if __name__ == "__main__":
    main()
