"""The gate's own figures: false alarms, power and cost, from real measurements on this machine.

``--mode paired`` (the gate's mode): two gate workers of the same code (A/A) on the gate
scene, asked for rounds in turn as the gate does, in blocks of fresh worker pairs, once
with the measuring threads pinned as the gate pins them and once unpinned (``--pin``);
then draws of the gate's number of blocks are judged with the gate's statistics
(`swishbench.harness.stats.compare.compare_paired`): false alarms = the fraction of draws with
any step judged "slower"; power = the same draws with one step of the second worker made
slower by a factor (its real noise kept, multiplied), the fraction caught. Each round's
median, p10 and p25 are judged apart (the gate uses its p25).

``--mode processes`` (the fallback for a base without the worker): N separate processes,
pinned as the gate pins them and unpinned, in turn (``--pin``); A/A draws of two groups of
``--per-side`` processes, one sample (its medians) each.

    python benchmarks/gate_statistics.py --mode processes --processes 30 --json results/gate_statistics_processes_dev-zen5-2core.json

    python benchmarks/gate_statistics.py --mode paired --blocks 40 --per-block 5 --json results/gate_statistics_dev-2core.json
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
from types import SimpleNamespace

import numpy as np

from swishbench.harness.gate import gate_cpu, process_medians, run_pinned
from swishbench.harness.records.reader import load
from swishbench.harness.stats import compare as cmp_mod
from swishbench.machine import machine_info


def collect(scene: str, n: int, artifacts: Path, workdir: Path, pins: tuple[bool, ...],
            keep: Path | None = None) -> dict:
    """{pinned: (results, seconds)}: ``n`` whole ``swishbench run`` processes of this tree for
    each of ``pins``, taken in turn (pinned, unpinned, pinned, ...) so that both meet the
    machine's same stretches; pinned as the gate pins them (:func:`swishbench.harness.gate.run_pinned`)."""
    env = dict(os.environ, SWISHBENCH_SKIP_RATES="1")
    cmd = [sys.executable, "-m", "swishbench", "run", scene, "--artifacts", str(artifacts)]
    subprocess.run(cmd + ["--json", str(workdir / "warm.json")], env=env, check=True, capture_output=True)
    out = {pin: ([], []) for pin in pins}
    for i in range(n):
        for pin in pins:
            path = workdir / f"p{i}{'-pinned' if pin else ''}.json"
            t0 = time.perf_counter()
            code, _, err = run_pinned(cmd + ["--json", str(path)], env, gate_cpu() if pin else None)
            if code:
                last = (err.strip().splitlines() or ["(no output)"])[-1]
                raise SystemExit(f"process {i} ({'pinned' if pin else 'unpinned'}) failed: {last}")
            out[pin][1].append(time.perf_counter() - t0)
            out[pin][0].append(load(path))
            if keep is not None:
                keep.mkdir(parents=True, exist_ok=True)
                (keep / path.name).write_bytes(path.read_bytes())
            print(f"process {i + 1}/{n} {'pinned' if pin else 'unpinned'}: {out[pin][1][-1]:.1f} s", flush=True)
    return out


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


STATISTICS = {"median": 0, "p10": 1, "p25": 2}  # a round's figures as recorded: median, then QUANTILES


def collect_paired(scene: str, blocks: int, per_block: int, artifacts: Path, workdir: Path, pin: bool):
    """(base series, new series, block id per pair, seconds a pair with its share of the
    worker starts): ``blocks`` fresh pairs of workers of this tree (A/A), ``per_block``
    pairs of rounds each, in turn, as the gate measures; each round's figures a step are
    [median, p10, p25]. ``pin``: the measuring threads pinned as the gate pins them."""
    from swishbench.harness.gate import Worker, gate_cpu

    tree = Path(__file__).resolve().parents[1]
    cpu = gate_cpu() if pin else None
    rounds = {"A": [], "B": []}
    block_ids = []
    t0 = time.perf_counter()
    for blk in range(blocks):
        order = ("A", "B") if blk % 2 == 0 else ("B", "A")
        ws = {}
        try:
            for name in order:
                ws[name] = Worker(name, tree, Path(scene), None, artifacts, workdir / f"{name}{blk}.log", cpu=cpu)
            for i in range(per_block):
                for name in (order if i % 2 == 0 else order[::-1]):
                    got = ws[name].round()
                    rounds[name].append({k: [v, *ws[name].quantiles[-1][k]] for k, v in got.items()})
                block_ids.append(blk)
        finally:
            for w in ws.values():
                w.close()
        if (blk + 1) % 5 == 0:
            print(f"{'pinned' if pin else 'unpinned'}: block {blk + 1}/{blocks}", flush=True)
    keys = [tuple(k.split("|", 1)) for k in rounds["A"][0]]
    series = [{key: np.asarray([r["|".join(key)] for r in rounds[side]]) for key in keys} for side in ("A", "B")]
    return series[0], series[1], np.asarray(block_ids), (time.perf_counter() - t0) / len(block_ids)


def paired_rates(base: dict, new: dict, block_ids: np.ndarray, n_blocks: int, draws: int, thresholds, factors,
                 step_key, statistic: int, by_blocks: bool = True, seed: int = 0):
    """The gate's verdicts on ``n_blocks`` blocks drawn at random (without replacement)
    from the recorded ones, on each round's ``statistic``: any step "slower" with no change
    (false alarm), the planted step "slower" with one (caught; its real noise kept,
    multiplied). ``by_blocks``: the unit of the interval and the p-value is the block (the
    gate's way) or the pair."""
    rng = np.random.default_rng(seed)
    ids = np.unique(block_ids)
    alarms = {t: 0 for t in thresholds}
    caught = {(t, f): 0 for t in thresholds for f in factors}
    for _ in range(draws):
        pick = rng.choice(ids, n_blocks, replace=False)
        rows = np.flatnonzero(np.isin(block_ids, pick))
        blk = block_ids[rows] if by_blocks else None
        take = {key: (base[key][rows, statistic], new[key][rows, statistic]) for key in base}
        stats = {key: cmp_mod.paired_ratio(b, n, blocks=blk, resamples=400) for key, (b, n) in take.items()}
        for t in thresholds:
            alarms[t] += any(cmp_mod.verdict(*stats[k], t, 0.01, len(rows), len(rows))[0] == "slower" for k in base)
        b, n = take[step_key]
        for f in factors:
            ratio, ci, p = cmp_mod.paired_ratio(b, n * f, blocks=blk, resamples=400)
            for t in thresholds:
                caught[(t, f)] += cmp_mod.verdict(ratio, ci, p, t, 0.01, len(rows), len(rows))[0] == "slower"
    return {f"threshold_{round(100 * t)}pct": {"false_alarm_rate": alarms[t] / draws,
                                              **{f"caught_{round(100 * (f - 1))}pct": caught[(t, f)] / draws
                                                 for f in factors}}
            for t in thresholds}


def sequential_rates(base: dict, new: dict, block_ids: np.ndarray, first: int, last: int, draws: int, threshold: float,
                     factors, step_key, statistic: int, seed: int = 1) -> dict:
    """The gate's whole rule: ``first`` blocks, then one more at a time until every step is
    decided (its interval wholly on one side of 1 + threshold) or ``last`` blocks (the time
    budget) are spent; the verdicts at the stop. Looking again after every block is how the
    gate works, so its false alarms are counted this way too."""
    from swishbench.harness.gate import decided

    rng = np.random.default_rng(seed)
    ids = np.unique(block_ids)
    last = min(last, len(ids))
    alarms, caught, used = 0, {f: 0 for f in factors}, []
    for _ in range(draws):
        order = rng.permutation(ids)
        for factor in (1.0, *factors):
            for n in range(first, last + 1):
                rows = np.flatnonzero(np.isin(block_ids, order[:n]))
                blk = block_ids[rows]
                steps = []
                for key in base:
                    b, x = base[key][rows, statistic], new[key][rows, statistic]
                    ratio, ci, p = cmp_mod.paired_ratio(b, x * (factor if key == step_key else 1.0), blocks=blk,
                                                        resamples=400)
                    steps.append(SimpleNamespace(key=key, ci=ci, verdict=cmp_mod.verdict(
                        ratio, ci, p, threshold, 0.01, len(rows), len(rows))[0]))
                if decided(SimpleNamespace(steps=steps), threshold) or n == last:
                    break
            verdicts = {st.key: st.verdict for st in steps}
            if factor == 1.0:
                alarms += any(v == "slower" for v in verdicts.values())
                used.append(n)
            else:
                caught[factor] += verdicts[step_key] == "slower"
    return {"false_alarm_rate": alarms / draws, **{f"caught_{round(100 * (f - 1))}pct": c / draws
                                                   for f, c in caught.items()},
            "blocks_used_a_a": {"median": float(np.median(used)), "max": int(np.max(used))},
            "first_blocks": first, "last_blocks": last, "threshold": threshold}


def spread(base: dict, new: dict, block_ids: np.ndarray, statistic: int) -> dict:
    """Per step: the std of a pair's log-ratio, and of the blocks' median log-ratios."""
    out = {}
    for (c, s), b in base.items():
        r = np.log(new[(c, s)][:, statistic] / b[:, statistic])
        out[f"{c} {s}"] = {"pair": float(np.std(r)),
                           "block_median": float(np.std([np.median(r[block_ids == k]) for k in np.unique(block_ids)]))}
    return out


def main_paired(args) -> None:
    from swishbench.harness.gate import MIN_BLOCKS, ROUND_STATISTIC

    gate_stat = ("p10", "p25")[ROUND_STATISTIC]
    column, _, step = args.step.partition("/")
    modes = {"on": (True,), "off": (False,), "both": (True, False)}[args.pin]
    summary = {"mode": "paired rounds in blocks of fresh worker pairs (A/A)", "scene": args.scene,
               "blocks": args.blocks, "pairs_per_block": args.per_block, "draws": args.draws,
               "planted_step": args.step, "gate": {"blocks": MIN_BLOCKS, "round_statistic": gate_stat, "unit": "block"},
               "machine": machine_info(), "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for pin in modes:
            base, new, block_ids, per_pair = collect_paired(args.scene, args.blocks, args.per_block,
                                                            Path(tmp) / "cache", Path(tmp), pin)
            n_blocks = sorted({n for n in (8, MIN_BLOCKS, 24) if n <= len(np.unique(block_ids))})
            rates = {name: {f"{n}_blocks": paired_rates(base, new, block_ids, n, args.draws, (0.05, 0.10),
                                                        (1.10, 1.20), (column, step), idx)
                            for n in n_blocks}
                     for name, idx in STATISTICS.items()}
            by_pairs = paired_rates(base, new, block_ids, MIN_BLOCKS, args.draws, (0.05, 0.10), (1.10, 1.20),
                                    (column, step), STATISTICS[gate_stat], by_blocks=False)
            label = "pinned" if pin else "unpinned"
            seq = sequential_rates(base, new, block_ids, MIN_BLOCKS, args.max_blocks, args.draws // 4, 0.05,
                                   (1.10, 1.20), (column, step), STATISTICS[gate_stat])
            print(f"{label}: the gate's sequential rule at 5 %: " + json.dumps(seq), flush=True)
            summary["runs"][label] = {"sequential_5pct": seq,
                "seconds_per_pair": per_pair, "rates": rates, f"{MIN_BLOCKS}_blocks_by_pairs_{gate_stat}": by_pairs,
                "spread": {name: spread(base, new, block_ids, idx) for name, idx in STATISTICS.items()},
                "series": {"A": {f"{c}|{s}": v.tolist() for (c, s), v in base.items()},
                           "B": {f"{c}|{s}": v.tolist() for (c, s), v in new.items()}, "block": block_ids.tolist()}}
            gate_rates = rates[gate_stat][f"{MIN_BLOCKS}_blocks"]
            print(f"{label}: the gate's rule ({MIN_BLOCKS} blocks of {args.per_block} pairs, each round's {gate_stat}): "
                  + json.dumps(gate_rates), flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {args.json}")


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
    ap.add_argument("--max-blocks", type=int, default=24,
                    help="paired: the most blocks the sequential rule takes (the CI gate's budget)")
    ap.add_argument("--pin", choices=("on", "off", "both"), default="both",
                    help="measuring threads pinned as the gate pins them, not, or both (paired: one after the other; "
                         "processes: in turn)")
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
        from swishbench.harness.scene.spec import resolve_path

        args.scene = str(resolve_path(args.scene))
        main_paired(args)
        return
    pins = {"on": (True,), "off": (False,), "both": (True, False)}[args.pin]
    if args.from_dir:
        runs = {}
        for pin in pins:
            files = [f for f in args.from_dir.glob("p*.json") if f.stem.endswith("-pinned") == pin]
            files.sort(key=lambda f: int(f.stem[1:].removesuffix("-pinned")))
            if files:
                runs[pin] = ([load(f) for f in files], [float("nan")])
        if not runs:
            raise SystemExit(f"{args.from_dir}: no p<i>.json (unpinned) or p<i>-pinned.json run files")
        pins = tuple(runs)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            runs = collect(args.scene, args.processes, Path(tmp) / "cache", Path(tmp), pins, args.keep)
    column, _, step = args.step.partition("/")
    summary = {"scene": args.scene, "processes": args.processes, "per_side": args.per_side, "draws": args.draws,
               "planted_step": args.step, "machine": runs[pins[0]][0][0].machine}
    for pin, (results, seconds) in runs.items():
        figures = rates(results, args.draws, args.per_side, (0.05, 0.10), (1.10, 1.20), (column, step))
        medians = process_medians(results)
        spread = {f"{c} {s}": float(np.std(v) / np.mean(v)) for (c, s), v in medians.samples.items()}
        summary["pinned" if pin else "unpinned"] = {
            "rates": figures, "process_seconds_median": float(np.median(seconds)), "between_process_cv": spread,
            "gate_seconds_estimate": {"5_pairs": float(12 * np.median(seconds))}}
        label = f"{'pinned' if pin else 'unpinned'}: a process {np.median(seconds):.1f} s median; CV between processes:"
        print(json.dumps(figures, indent=1))
        print(label, ", ".join(f"{k} {100 * v:.1f}%" for k, v in spread.items()))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {args.json}")

if __name__ == "__main__":
    main()
