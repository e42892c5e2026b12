"""The gate's error rates from independent real runs: false alarms and power.

Each case is a clone of this repository's HEAD with one more commit: a README-only commit
(A/A: the false-alarm rate), or a planted slowdown in real code (the power). Every run is
one whole ``swishbench gate gate.toml --base HEAD~1`` in that clone, as CI runs it, each in
its own processes; nothing is resampled, so N runs are N independent gates. Each run's
gate JSON (with its exit code, wall time and the machine's load before and after) is
written atomically to ``OUT/<case>/<i>.json``; a stopped study resumes where it stopped.

    python benchmarks/gate_study.py OUT [--cases aa,numba_deform_10,...] [--runs 10] [--aa-runs 35]
    python benchmarks/gate_study.py OUT --summary      # the rates of what is there so far

Cases (each planted in the stage method the harness's steps and frame run, so every call is slower):
aa (README only), numba_deform_10, numba_deform_20, numba_inference_10, numba_deform_intermittent
(one deform call in five 1.6x slower), all on gate.toml as CI runs it; numpy_select_20 (a step
with a wide spread) on gate_reference.toml, the same players on the numpy reference. The
summary gives every rate with its Wilson 95 % interval and the number of runs, and per case
and step how often that step read "slower". Run it on an otherwise idle machine: the load
of every run is recorded beside its verdict.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SPIN = '''

_PLANT_CALLS = {}


def _planted(name, call, extra, every=1):
    """The study's planted slowdown: every ``every``-th call of ``name`` spins ``extra`` x its own time more."""
    import time as _time

    t0 = _time.perf_counter()
    call()
    _PLANT_CALLS[name] = _PLANT_CALLS.get(name, 0) + 1
    if _PLANT_CALLS[name] % every == 0:
        end = _time.perf_counter() + extra * (_time.perf_counter() - t0)
        while _time.perf_counter() < end:
            pass
'''

# numba: the stage method defined on NumbaRuntime itself, which the runtime then routes its
# steps and its frame through (an override of Runtime's default, as a code change would be).
NUMBA_ANCHOR = "    def stage_sequence(self):\n        return list(self._steps)\n"
NUMBA_PLANT = NUMBA_ANCHOR + '''
    def {stage}(self):
        _planted("{stage}", lambda: self._run("{stage}"), {extra}, {every})
'''

NUMPY_PLANT = '''    def {stage}(self):
        _planted("{stage}", self._{stage}_unplanted, {extra})

    def _{stage}_unplanted(self):'''

NUMBA, NUMPY = "swishbench/backends/numba_backend.py", "swishbench/backends/numpy_backend.py"
CASES = {  # name -> (file, stage, extra, every, the step expected to read slower, scene)
    "aa": (None, None, 0.0, 1, None, "gate.toml"),
    "numba_deform_10": (NUMBA, "deform", 0.10, 1, ("numba:cpu", "deform"), "gate.toml"),
    "numba_deform_20": (NUMBA, "deform", 0.20, 1, ("numba:cpu", "deform"), "gate.toml"),
    "numba_inference_10": (NUMBA, "inference", 0.10, 1, ("numba:cpu", "inference"), "gate.toml"),
    "numba_deform_intermittent": (NUMBA, "deform", 0.60, 5, ("numba:cpu", "deform"), "gate.toml"),
    "numpy_select_20": (NUMPY, "select", 0.20, 1, ("numpy:cpu", "select"), "gate_reference.toml"),
}


def git(tree: Path, *args: str) -> str:
    r = subprocess.run(["git", "-c", "user.name=study", "-c", "user.email=study@localhost", *args], cwd=tree,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"git {' '.join(args)} in {tree}: {r.stderr.strip()}")
    return r.stdout.strip()


def plant(tree: Path, case: str) -> None:
    """The case's commit on top of the clone's HEAD."""
    path, stage, extra, every, _, _ = CASES[case]
    if path is None:
        readme = tree / "README.md"
        readme.write_text(readme.read_text() + "\n<!-- a README-only commit of the gate study -->\n")
    else:
        src = tree / path
        text = src.read_text()
        if path.endswith("numba_backend.py"):
            anchor = NUMBA_ANCHOR
            new = NUMBA_PLANT.format(stage=stage, extra=extra, every=every)
        else:
            anchor = f"    def {stage}(self):"
            new = NUMPY_PLANT.format(stage=stage, extra=extra)
        if text.count(anchor) != 1:
            raise SystemExit(f"{path}: the plant's anchor {anchor.strip()!r} is not there once")
        src.write_text(text.replace(anchor, new, 1) + SPIN)
    git(tree, "commit", "-q", "-am", f"gate study: {case}")


def clone(out: Path, case: str, head: str) -> Path:
    """The case's repository (made once; a resumed study reuses it), on top of ``head``:
    this checkout's HEAD when the study started (run the study from a checkout nobody commits
    to meanwhile: a clone of it, since its HEAD is what each case is planted on)."""
    tree = out / "repos" / case
    if (tree / ".git").is_dir() and git(tree, "rev-parse", "HEAD~1") != head:
        # A resumed study must measure the code it began on: runs of another commit's gate
        # would be counted as this one's.
        raise SystemExit(f"{out}: its {case} clone was made from commit {git(tree, 'rev-parse', 'HEAD~1')[:10]}, "
                         f"this checkout is {head[:10]}: give a new OUT folder (or check that commit out)")
    if not (tree / ".git").is_dir():
        tree.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(tree)], check=True)
        git(tree, "checkout", "-q", "--detach", head)
        plant(tree, case)
    return tree


def run_gate(tree: Path, out: Path, case: str, i: int, args) -> dict:
    dest = out / case / f"{i:03d}.json"
    tmp = dest.with_suffix(".tmp")
    dest.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(tree))
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "swishbench", "gate", CASES[case][5], "--base", "HEAD~1",
                        "--threshold", args.threshold, "--time-budget", str(args.time_budget), "--json", str(tmp),
                        "--artifacts", str(out / "artifacts")], cwd=tree, env=env, capture_output=True, text=True)
    record = json.loads(tmp.read_text()) if tmp.is_file() else {}
    record.update(study_case=case, study_run=i, exit=r.returncode, study_wall_s=time.perf_counter() - t0,
                  load_before=load_before, load_after=os.getloadavg(), stderr_tail=r.stderr.strip()[-1500:],
                  base_commit=git(tree, "rev-parse", "HEAD~1"), head_commit=git(tree, "rev-parse", "HEAD"))
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(dest)  # atomic: a stopped study leaves no half-written run behind
    return record


def wilson(k: int, n: int) -> list[float] | None:
    from scipy.stats import binomtest

    if n == 0:
        return None
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    return [float(ci.low), float(ci.high)]


def summary(out: Path) -> dict:
    cases = {}
    for case, (_, _, _, _, target, _) in CASES.items():
        runs = [json.loads(p.read_text()) for p in sorted((out / case).glob("*.json"))]
        if not runs:
            continue
        exits = [r["exit"] for r in runs]
        alarms = sum(e == 1 for e in exits)
        steps: dict[str, int] = {}
        for r in runs:
            for s in (r.get("comparison") or {}).get("steps", []):
                if s["verdict"] == "slower":
                    key = f"{s['column']} {s['step']} ({s.get('statistic', '')})"
                    steps[key] = steps.get(key, 0) + 1
        row = {"runs": len(runs), "exit_codes": {str(e): exits.count(e) for e in sorted(set(exits))},
               "slower_rate": alarms / len(runs), "slower_rate_wilson95": wilson(alarms, len(runs)),
               "could_not_judge_rate": exits.count(3) / len(runs),
               "could_not_judge_wilson95": wilson(exits.count(3), len(runs)),
               "steps_read_slower": steps, "blocks_median": _median([r.get("blocks") for r in runs]),
               "wall_s_median": _median([r.get("study_wall_s") for r in runs]),
               "load_before_max": max(r["load_before"][0] for r in runs)}
        if target:
            hit = sum(any(s["verdict"] == "slower" and (s["column"], s["step"]) == target
                          for s in (r.get("comparison") or {}).get("steps", [])) for r in runs)
            row.update(target=" ".join(target), target_caught=hit, target_caught_wilson95=wilson(hit, len(runs)))
        cases[case] = row
    return cases


LABELS = {"aa": "A/A (README-only commit)", "numba_deform_10": "numba deform +10 %",
          "numba_deform_20": "numba deform +20 %", "numba_inference_10": "numba inference +10 %",
          "numba_deform_intermittent": "numba deform, 1 call in 5 at 1.6x",
          "numpy_select_20": "numpy select +20 % (gate_reference.toml)"}


def markdown(cases: dict) -> str:
    """The summary as the README's table (generated from summary.json, never typed)."""
    def pct(ci):
        return f"[{100 * ci[0]:.0f}, {100 * ci[1]:.0f} %]" if ci else ""

    lines = ["| case | gates | exit 0 / 1 / 3 | read slower (any step) [Wilson 95 %] | planted step caught "
             "[Wilson 95 %] | could not judge [Wilson 95 %] | median blocks | median wall |",
             "|---|---|---|---|---|---|---|---|"]
    for case, row in cases.items():
        codes = row["exit_codes"]
        slower = round(row["slower_rate"] * row["runs"])
        caught = (f"{row['target_caught']} of {row['runs']} {pct(row['target_caught_wilson95'])}"
                  if "target_caught" in row else "-")
        lines.append(f"| {LABELS.get(case, case)} | {row['runs']} | {codes.get('0', 0)} / {codes.get('1', 0)} / "
                     f"{codes.get('3', 0)} | {slower} ({100 * row['slower_rate']:.0f} %) "
                     f"{pct(row['slower_rate_wilson95'])} | {caught} | {100 * row['could_not_judge_rate']:.0f} % "
                     f"{pct(row['could_not_judge_wilson95'])} | {row['blocks_median']} | "
                     f"{row['wall_s_median']:.0f} s |")
    steps = sorted({k for row in cases.values() for k in row["steps_read_slower"]})
    lines += ["", "Per step: the gates of each case that read it slower (the per-step power; on A/A, false alarms).",
              "", "| case | " + " | ".join(steps) + " |", "|---|" + "---|" * len(steps)]
    for case, row in cases.items():
        lines.append(f"| {LABELS.get(case, case)} | " + " | ".join(
            f"{row['steps_read_slower'].get(k, 0)} / {row['runs']}" for k in steps) + " |")
    return "\n".join(lines) + "\n"


def _runs(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for case in CASES for p in sorted((out / case).glob("*.json"))]


def _median(values):
    values = sorted(v for v in values if v is not None)
    return values[len(values) // 2] if values else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--runs", type=int, default=10, help="gates a power case")
    ap.add_argument("--aa-runs", type=int, default=35, help="gates of the A/A case")
    ap.add_argument("--threshold", default="5%")
    ap.add_argument("--time-budget", type=float, default=300.0)
    ap.add_argument("--summary", action="store_true", help="print the rates of the runs so far and stop")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.summary:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        head = git(ROOT, "rev-parse", "HEAD")  # once: a commit made meanwhile is not what is studied
        cases = args.cases.split(",")
        unknown = [c for c in cases if c not in CASES]
        if unknown:
            raise SystemExit(f"--cases: unknown case {unknown[0]!r}; cases: {', '.join(CASES)}")
        # Round-robin over the cases (run 0 of each, then run 1 ...): a study stopped early
        # has some runs of every case, not all of one.
        todo = [(case, i) for i in range(max(args.aa_runs, args.runs)) for case in cases
                if i < (args.aa_runs if case == "aa" else args.runs) and not (args.out / case / f"{i:03d}.json").is_file()]
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      TextColumn("ETA"), TimeRemainingColumn()) as bar:
            task = bar.add_task("gate study", total=len(todo))
            for case, i in todo:
                bar.update(task, description=f"{case} run {i}")
                record = run_gate(clone(args.out, case, head), args.out, case, i, args)
                bar.console.print(f"{case} {i}: exit {record['exit']} in {record['study_wall_s']:.0f} s "
                                  f"(load {record['load_before'][0]:.2f})")
                bar.advance(task)
    from swishbench.machine import machine_info

    result = {"schema": "swishbench.gate_study/1", "threshold": args.threshold, "time_budget_s": args.time_budget,
              "machine": machine_info(), "commits": sorted({r.get("base_commit", "?") for r in _runs(args.out)}),
              "cases": summary(args.out)}
    (args.out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    (args.out / "table.md").write_text(markdown(result["cases"]))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
