"""How often `swishbench history` finds a real step at its commit, and a step where there is none.

Planted: a clone of this repository's HEAD with 20 commits on top (README-only ones; the 11th,
index 10, also makes numba's deform 15 % slower, planted as `gate_study.py` plants it),
backfilled with ``swishbench history run gate.toml`` into one store, once a pass: pass s
measures each of the 20 commits once more, in commit order, so series s is the s-th record of
each commit. A/A: the clone's HEAD (before the planted commits) recorded 20 times a pass, each
record its own "commit" of the series. Every run is its own process, as a backfill's are.
The per-series verdicts (``history.steps.detect`` on numba deform, and on every other step of
every column for the false steps) go to ``OUT/summary.json`` with Wilson intervals; resumable
(the backfill skips what the store has).

    python benchmarks/history_steps.py OUT [--series 10] [--commits 20] [--aa-records 20]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from gate_study import NUMBA, NUMBA_ANCHOR, NUMBA_PLANT, SPIN, git, wilson  # noqa: E402

TARGET = ("numba:cpu", "deform")
STEP_AT = 10


def make_clone(out: Path, commits: int) -> tuple[Path, list[str], str]:
    """(clone, the planted series' commits, the A/A commit); made once, then reused."""
    tree = out / "repo"
    head = git(ROOT, "rev-parse", "HEAD")
    if not (tree / ".git").is_dir():
        subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(tree)], check=True)
        git(tree, "checkout", "-q", "-b", "history-study", head)
        for i in range(commits):
            readme = tree / "README.md"
            readme.write_text(readme.read_text() + f"\n<!-- history study commit {i} -->\n")
            if i == STEP_AT:
                src = tree / NUMBA
                text = src.read_text()
                src.write_text(text.replace(NUMBA_ANCHOR, NUMBA_PLANT.format(stage="deform", extra=0.15, every=1), 1)
                               + SPIN)
            git(tree, "commit", "-q", "-am", f"history study: commit {i}" + (" (deform +15 %)" if i == STEP_AT else ""))
    if git(tree, "rev-parse", f"HEAD~{commits}") != head:
        raise SystemExit(f"{tree} was made from another commit than this checkout's {head[:10]}: give a new OUT")
    series = git(tree, "rev-list", "--reverse", f"HEAD~{commits}..HEAD").split()
    return tree, series, head


def backfill(tree: Path, store: Path, commits: str, repeat: int, out: Path) -> None:
    cmd = [sys.executable, "-m", "swishbench", "history", "run", "gate.toml", "--commits", commits, "--store",
           str(store), "--repeat", str(repeat), "--artifacts", str(out / "artifacts"), "--repo", str(tree),
           "--time-budget", "36000"]
    subprocess.run(cmd, check=True, cwd=tree, env={**__import__("os").environ, "PYTHONPATH": str(tree)})


def verdicts(store_path: Path, series_commits: list[str], aa_commit: str, passes: int, per: int = 20) -> dict:
    from swishbench.harness.history import steps
    from swishbench.harness.history.store import Store

    store = Store(store_path, create=False)
    records = [r for r in store.records() if r.status == "ok"]
    figures = store.figures([r.id for r in records], "median_us")
    by_commit: dict[str, list] = {}
    for r in records:
        by_commit.setdefault(r.git_commit, []).append(r)
    keys = sorted({(f.column, f.step) for figs in figures.values() for f in figs})

    def value(r, key):
        return next(f.value for f in figures[r.id] if (f.column, f.step) == key)

    planted, aa = [], []
    for s in range(passes):
        if all(len(by_commit.get(c, [])) > s for c in series_commits):
            row = {"series": s, "steps": {}}
            for key in keys:
                found = steps.detect(series_commits, [[value(by_commit[c][s], key)] for c in series_commits])
                row["steps"][" ".join(key)] = [f.as_dict() for f in found]
            hit = row["steps"][" ".join(TARGET)]
            row["target_exact"] = len(hit) == 1 and hit[0]["index"] == STEP_AT
            row["other_steps_flagged"] = sorted(k for k, v in row["steps"].items() if v and k != " ".join(TARGET))
            planted.append(row)
        aa_records = by_commit.get(aa_commit, [])[per * s:per * (s + 1)]
        if len(aa_records) == per:
            names = [f"record {r.id}" for r in aa_records]
            row = {"series": s, "steps": {" ".join(k): [f.as_dict() for f in steps.detect(
                names, [[value(r, k)] for r in aa_records])] for k in keys}}
            row["any_step"] = any(row["steps"].values())
            aa.append(row)
    exact = sum(r["target_exact"] for r in planted)
    quiet = sum(not r["any_step"] for r in aa)
    # the planted series' other steps: the frame contains the deform, so it may step too
    others = [k for r in planted for k in r["other_steps_flagged"] if not k.endswith("frame")]
    return {"planted": {"series": len(planted), "target": " ".join(TARGET), "at_index": STEP_AT,
                        "exact": exact, "exact_wilson95": wilson(exact, len(planted)),
                        "false_steps_in_other_stages": len(others)},
            "aa": {"series": len(aa), "without_any_step": quiet, "without_any_step_wilson95": wilson(quiet, len(aa))},
            "planted_series": planted, "aa_series": aa, "steps_config": {"penalty": steps.PENALTY,
                                                                         "min_step": steps.MIN_STEP}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--series", type=int, default=10)
    ap.add_argument("--commits", type=int, default=20)
    ap.add_argument("--aa-records", type=int, default=20, help="records of the A/A commit a series")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    tree, series_commits, aa_commit = make_clone(args.out, args.commits)
    store = args.out / "history.sqlite"
    t0 = time.perf_counter()
    for s in range(args.series):
        backfill(tree, store, f"{series_commits[0]}~1..{series_commits[-1]}", s + 1, args.out)
        backfill(tree, store, aa_commit, args.aa_records * (s + 1), args.out)
    from swishbench.machine import machine_info

    result = {"schema": "swishbench.history_steps/1", "machine": machine_info(), "base_commit": aa_commit,
              "wall_s": time.perf_counter() - t0,
              **verdicts(store, series_commits, aa_commit, args.series, args.aa_records)}
    (args.out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: result[k] for k in ("planted", "aa", "wall_s")}, indent=1))


if __name__ == "__main__":
    main()
