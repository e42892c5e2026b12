"""The gate's own figures: false alarms, power and cost, from real processes on this machine.

1. Runs the gate scene as N separate processes of the same code (what the gate compares:
   each process's per-step medians), interleaved over time like the gate's rounds.
2. False alarms: A/A comparisons, two disjoint random groups of `--per-side` processes,
   compared with the gate's statistics (`swishbench.harness.compare` on process medians):
   the fraction judged "slower".
3. Power: the same A/A draws with one step of the second group made slower by a factor
   (its real noise kept, multiplied): the fraction caught.
4. Cost: the seconds a process takes, hence what a gate of P pairs adds to CI.

    python benchmarks/gate_statistics.py --processes 40 --draws 400 [--json results/gate_statistics_dev-2core.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from swishbench.harness import compare as cmp_mod
from swishbench.harness.gate import process_medians
from swishbench.harness.results import load


def collect(scene: str, n: int, artifacts: Path, workdir: Path) -> tuple[list, list[float]]:
    env = dict(os.environ, SWISHBENCH_SKIP_RATES="1")
    results, seconds = [], []
    cmd = [sys.executable, "-m", "swishbench", "run", scene, "--artifacts", str(artifacts)]
    subprocess.run(cmd + ["--json", str(workdir / "warm.json")], env=env, check=True, capture_output=True)
    for i in range(n):
        out = workdir / f"p{i}.json"
        t0 = time.perf_counter()
        subprocess.run(cmd + ["--json", str(out)], env=env, check=True, capture_output=True)
        seconds.append(time.perf_counter() - t0)
        results.append(load(out))
        print(f"process {i + 1}/{n}: {seconds[-1]:.1f} s", flush=True)
    return results, seconds


def rates(results, draws: int, per_side: int, thresholds, factors, step_key, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for t in thresholds:
        row = {}
        for factor in (1.0, *factors):
            hits = inconclusive = 0
            for _ in range(draws):
                pick = rng.permutation(len(results))[: 2 * per_side]
                a = process_medians([results[i] for i in pick[:per_side]])
                b = process_medians([results[i] for i in pick[per_side:]])
                if factor != 1.0:
                    b.samples[step_key] = [v * factor for v in b.samples[step_key]]
                c = cmp_mod.compare(a, b, threshold=t)
                verdicts = {(s.column, s.step): s.verdict for s in c.steps}
                if factor == 1.0:
                    hits += any(v == "slower" for v in verdicts.values())  # any step crying wolf
                    inconclusive += any(v == "inconclusive" for v in verdicts.values())
                else:
                    hits += verdicts[step_key] == "slower"
            key = "false_alarm_rate" if factor == 1.0 else f"caught_{round(100 * (factor - 1))}pct"
            row[key] = hits / draws
            if factor == 1.0:
                row["any_step_inconclusive"] = inconclusive / draws
        out[f"threshold_{round(100 * t)}pct"] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="gate.toml")
    ap.add_argument("--processes", type=int, default=40)
    ap.add_argument("--per-side", type=int, default=cmp_mod.MIN_SAMPLES)
    ap.add_argument("--draws", type=int, default=400)
    ap.add_argument("--step", default="numba:cpu/deform", help="the step a slowdown is planted in (column/step)")
    ap.add_argument("--json", type=Path, default=Path("results/gate_statistics_dev-2core.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        results, seconds = collect(args.scene, args.processes, Path(tmp) / "cache", Path(tmp))
    column, _, step = args.step.partition("/")
    figures = rates(results, args.draws, args.per_side, (0.05, 0.10), (1.10, 1.20), (column, step))
    medians = process_medians(results)
    spread = {f"{c} {s}": float(np.std(v) / np.mean(v)) for (c, s), v in medians.samples.items()}
    summary = {"scene": args.scene, "processes": args.processes, "per_side": args.per_side, "draws": args.draws,
               "planted_step": args.step, "rates": figures, "process_seconds_median": float(np.median(seconds)),
               "gate_seconds_estimate": {"5_pairs": float(10 * np.median(seconds) + 2 * np.median(seconds))},
               "between_process_cv": spread, "machine": results[0].machine}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(figures, indent=1))
    print(f"a process: {np.median(seconds):.1f} s median; between-process CV per step:",
          ", ".join(f"{k} {100 * v:.1f}%" for k, v in spread.items()))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
