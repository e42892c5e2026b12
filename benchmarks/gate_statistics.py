"""The gate's own figures: false alarms, power and cost, from real measurements on this machine.

``--mode paired`` (the gate's mode): two gate workers of the same code (A/A) on the gate
scene, asked for rounds in turn as the gate does, R pairs in all; then windows of
``--pairs`` consecutive pairs are compared with the gate's statistics
(`swishbench.harness.compare.compare_paired`): false alarms = the fraction of windows
with any step judged "slower"; power = the same windows with one step of the second
worker made slower by a factor (its real noise kept, multiplied), the fraction caught.

``--mode processes`` (the fallback for a base without the worker): N separate processes,
A/A draws of two groups of ``--per-side`` processes, one sample (its medians) each.

    python benchmarks/gate_statistics.py --mode paired --rounds 400 --pairs 20 --json results/gate_statistics_dev-2core.json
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


def collect(scene: str, n: int, artifacts: Path, workdir: Path, keep: Path | None = None) -> tuple[list, list[float]]:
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
        if keep is not None:
            keep.mkdir(parents=True, exist_ok=True)
            (keep / out.name).write_bytes(out.read_bytes())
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


def collect_paired(scene: str, blocks: int, per_block: int, artifacts: Path, workdir: Path):
    """(base series, new series, block id per pair, seconds a pair with its share of the
    worker starts): ``blocks`` fresh pairs of workers of this tree (A/A), ``per_block``
    pairs of rounds each, in turn, as the gate measures."""
    from swishbench.harness.gate import Worker

    tree = Path(__file__).resolve().parents[1]
    rounds = {"A": [], "B": []}
    block_ids = []
    t0 = time.perf_counter()
    for blk in range(blocks):
        order = ("A", "B") if blk % 2 == 0 else ("B", "A")
        ws = {}
        try:
            for name in order:
                ws[name] = Worker(name, tree, Path(scene), None, artifacts, workdir / f"{name}{blk}.log")
            for i in range(per_block):
                for name in (order if i % 2 == 0 else order[::-1]):
                    rounds[name].append(ws[name].round())
                block_ids.append(blk)
        finally:
            for w in ws.values():
                w.close()
        if (blk + 1) % 5 == 0:
            print(f"block {blk + 1}/{blocks}", flush=True)
    keys = [tuple(k.split("|", 1)) for k in rounds["A"][0]]
    series = [{key: [r["|".join(key)] for r in rounds[side]] for key in keys} for side in ("A", "B")]
    return series[0], series[1], np.asarray(block_ids), (time.perf_counter() - t0) / len(block_ids)


def paired_rates(base: dict, new: dict, block_ids: np.ndarray, n_blocks: int, draws: int, thresholds, factors,
                 step_key, seed: int = 0):
    """The gate's verdicts on ``n_blocks`` blocks drawn at random (without replacement)
    from the recorded ones: any step "slower" with no change (false alarm), the planted
    step "slower" with one (caught)."""
    rng = np.random.default_rng(seed)
    ids = np.unique(block_ids)
    alarms = {t: 0 for t in thresholds}
    caught = {(t, f): 0 for t in thresholds for f in factors}
    for _ in range(draws):
        pick = rng.choice(ids, n_blocks, replace=False)
        rows = np.flatnonzero(np.isin(block_ids, pick))
        blk = block_ids[rows]
        take = {key: (np.asarray(base[key])[rows], np.asarray(new[key])[rows]) for key in base}
        stats = {key: cmp_mod.paired_ratio(b, n, blocks=blk) for key, (b, n) in take.items()}
        for t in thresholds:
            alarms[t] += any(cmp_mod.verdict(*stats[k], t, 0.01, len(rows), len(rows))[0] == "slower" for k in base)
        b, n = take[step_key]
        for f in factors:
            ratio, ci, p = cmp_mod.paired_ratio(b, n * f, blocks=blk)
            for t in thresholds:
                caught[(t, f)] += cmp_mod.verdict(ratio, ci, p, t, 0.01, len(rows), len(rows))[0] == "slower"
    return {f"threshold_{round(100 * t)}pct": {"false_alarm_rate": alarms[t] / draws,
                                              **{f"caught_{round(100 * (f - 1))}pct": caught[(t, f)] / draws
                                                 for f in factors}}
            for t in thresholds}


def main_paired(args) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        base, new, block_ids, per_pair = collect_paired(args.scene, args.blocks, args.per_block, Path(tmp) / "cache",
                                                        Path(tmp))
    column, _, step = args.step.partition("/")
    figures = {f"{n}_blocks": paired_rates(base, new, block_ids, n, args.draws, (0.05, 0.10), (1.10, 1.20),
                                           (column, step))
               for n in (4, 8, 12) if n <= len(np.unique(block_ids))}
    ratio_cv = {f"{c} {s}": float(np.std(np.log(np.asarray(new[(c, s)]) / np.asarray(base[(c, s)]))))
                for (c, s) in base}
    r_all = {key: np.log(np.asarray(new[key]) / np.asarray(base[key])) for key in base}
    between = {f"{c} {s}": float(np.std([np.median(r[block_ids == b]) for b in np.unique(block_ids)]))
               for (c, s), r in r_all.items()}
    summary = {"mode": "paired rounds in blocks of fresh worker pairs (A/A)", "scene": args.scene,
               "blocks": args.blocks, "pairs_per_block": args.per_block, "draws": args.draws,
               "planted_step": args.step, "rates": figures, "seconds_per_pair": per_pair,
               "std_log_ratio_per_pair": ratio_cv, "std_log_ratio_between_blocks": between,
               "series": {"A": {f"{c}|{s}": v for (c, s), v in base.items()},
                          "B": {f"{c}|{s}": v for (c, s), v in new.items()}, "block": block_ids.tolist()}}
    write_summary(args.json, summary, figures, f"a pair (with its share of worker starts): {per_pair:.2f} s; std "
                  "of the blocks' median log-ratio (the process offset):", between)


def write_summary(path: Path, summary: dict, figures: dict, label: str, spread: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(figures, indent=1))
    print(label, ", ".join(f"{k} {100 * v:.1f}%" for k, v in spread.items()))
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("paired", "processes"), default="paired")
    ap.add_argument("--blocks", type=int, default=40, help="paired: fresh worker pairs to record")
    ap.add_argument("--per-block", type=int, default=5, help="paired: pairs of rounds a worker pair measures")
    ap.add_argument("--scene", default="gate.toml")
    ap.add_argument("--processes", type=int, default=40)
    ap.add_argument("--per-side", type=int, default=cmp_mod.MIN_SAMPLES)
    ap.add_argument("--draws", type=int, default=400)
    ap.add_argument("--step", default="numba:cpu/deform", help="the step a slowdown is planted in (column/step)")
    ap.add_argument("--json", type=Path, default=Path("results/gate_statistics_dev-2core.json"))
    ap.add_argument("--keep", type=Path, default=None, help="keep every process's run JSON here")
    ap.add_argument("--from-dir", type=Path, default=None, help="use the run JSONs of this directory (no new runs)")
    args = ap.parse_args()
    if args.mode == "paired":
        from swishbench.harness.scene import resolve_path

        args.scene = str(resolve_path(args.scene))
        main_paired(args)
        return
    if args.from_dir:
        files = sorted(args.from_dir.glob("p*.json"), key=lambda f: int(f.stem[1:]))
        results, seconds = [load(f) for f in files], [float("nan")]
    else:
        with tempfile.TemporaryDirectory() as tmp:
            results, seconds = collect(args.scene, args.processes, Path(tmp) / "cache", Path(tmp), args.keep)
    column, _, step = args.step.partition("/")
    figures = rates(results, args.draws, args.per_side, (0.05, 0.10), (1.10, 1.20), (column, step))
    medians = process_medians(results)
    spread = {f"{c} {s}": float(np.std(v) / np.mean(v)) for (c, s), v in medians.samples.items()}
    summary = {"scene": args.scene, "processes": args.processes, "per_side": args.per_side, "draws": args.draws,
               "planted_step": args.step, "rates": figures, "process_seconds_median": float(np.median(seconds)),
               "gate_seconds_estimate": {"5_pairs": float(10 * np.median(seconds) + 2 * np.median(seconds))},
               "between_process_cv": spread, "machine": results[0].machine}
    write_summary(args.json, summary, figures, f"a process: {np.median(seconds):.1f} s median; between-process CV "
                  "per step:", spread)


if __name__ == "__main__":
    main()
