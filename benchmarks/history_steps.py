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


def make_clone(out: Path, commits: int, judge_only: bool = False) -> tuple[Path, list[str], str]:
    """(clone, the planted series' commits, the A/A commit); made once, then reused (to judge
    only, from any checkout: the clone's own base is the A/A commit)."""
    tree = out / "repo"
    head = git(tree, "rev-parse", f"HEAD~{commits}") if judge_only else git(ROOT, "rev-parse", "HEAD")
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


def _judge(series, names_of, order, relative: bool) -> dict[str, list]:
    """Each series' steps over ``order`` (record ids, one a point), searched as `history show`
    searches them: relative to the run's common factor, or (``relative`` False) on the figures."""
    from swishbench.harness.history import steps
    from swishbench.harness.history.series import Series, common_factor

    ids = set(order)
    sub = [Series(s.kind, s.machine, s.scene, s.scene_hash, s.column, s.step, s.metric, s.unit,
                  [p for p in s.points if p.record_id in ids]) for s in series]
    rel, factors = common_factor(sub) if relative else (sub, [])
    out = {}
    for s in [*rel, *factors]:
        value = {p.record_id: p.value for p in s.points}
        keep = [i for i in order if i in value]
        out[f"{s.column} {s.step}"] = [f.as_dict() for f in steps.detect([names_of[i] for i in keep],
                                                                           [[value[i]] for i in keep])]
    return out


def verdicts(store_path: Path, series_commits: list[str], aa_commit: str, passes: int, per: int = 20,
             machine: str | None = None) -> dict:
    """The verdicts on one machine's records (``machine``: a store machine key; by default
    the one with the most records): a series never mixes two machines, nor two pinnings.
    Judged both as `history show` judges (relative to each run's common factor) and on the
    figures themselves (``--absolute``)."""
    from swishbench.harness.history import steps
    from swishbench.harness.history.series import COMMON_STEP, load_series
    from swishbench.harness.history.store import Store

    store = Store(store_path, create=False)
    records = [r for r in store.records() if r.status == "ok"]
    keys_seen: dict[str, int] = {}
    for r in records:
        keys_seen[r.machine_key] = keys_seen.get(r.machine_key, 0) + 1
    machine = machine or max(keys_seen, key=keys_seen.get)
    records = [r for r in records if r.machine_key == machine]
    series = [s for s in load_series(store, machine=machine, metric="median_us")[0] if s.machine == machine]
    by_commit: dict[str, list] = {}
    for r in records:
        by_commit.setdefault(r.git_commit, []).append(r)
    target = " ".join(TARGET)
    result = {"machine_key": machine, "steps_config": {"penalty": steps.PENALTY, "min_step": steps.MIN_STEP}}
    for mode in ("relative", "absolute"):
        planted, aa = [], []
        for s in range(passes):
            if all(len(by_commit.get(c, [])) > s for c in series_commits):
                order = [by_commit[c][s].id for c in series_commits]
                row = {"series": s, "steps": _judge(series, {by_commit[c][s].id: c for c in series_commits}, order,
                                                    mode == "relative")}
                hit = row["steps"][target]
                row["target_exact"] = len(hit) == 1 and hit[0]["index"] == STEP_AT
                row["other_steps_flagged"] = sorted(k for k, v in row["steps"].items() if v and k != target)
                planted.append(row)
            aa_records = by_commit.get(aa_commit, [])[per * s:per * (s + 1)]
            if len(aa_records) == per:
                order = [r.id for r in aa_records]
                row = {"series": s, "steps": _judge(series, {i: f"record {i}" for i in order}, order,
                                                    mode == "relative")}
                row["any_step"] = any(v for k, v in row["steps"].items() if not k.endswith(COMMON_STEP))
                row["common_factor_steps"] = sum(len(v) for k, v in row["steps"].items() if k.endswith(COMMON_STEP))
                aa.append(row)
        exact = sum(r["target_exact"] for r in planted)
        quiet = sum(not r["any_step"] for r in aa)
        # the planted series' other steps: the frame contains the deform, so it may step at the
        # planted commit (any other frame step is false); the common factor's are counted apart
        others = [(k, st["index"]) for r in planted for k, v in r["steps"].items() if k != target
                  and not k.endswith(COMMON_STEP) for st in v if not (k.endswith("frame") and st["index"] == STEP_AT)]
        factor_steps = {name: sum(any(v for k, v in r["steps"].items() if k.endswith(COMMON_STEP)) for r in rows)
                        for name, rows in (("planted", planted), ("aa", aa))}
        result[mode] = {
            "planted": {"series": len(planted), "target": target, "at_index": STEP_AT, "exact": exact,
                        "exact_wilson95": wilson(exact, len(planted)), "false_steps_in_other_stages": len(others),
                        "series_with_common_factor_steps": factor_steps["planted"]},
            "aa": {"series": len(aa), "without_any_step": quiet, "without_any_step_wilson95": wilson(quiet, len(aa)),
                   "series_with_common_factor_steps": factor_steps["aa"]},
            "planted_series": planted, "aa_series": aa}
    return result


def table(record: dict) -> str:
    """The study's verdicts as the Markdown table docs/dev/methodology.md carries (tested)."""
    rows = ["| steps searched | planted step found at its commit, alone | false steps in the planted "
            "series' other stages | A/A series without a step in any stage | series whose common factor "
            "stepped (planted; A/A) |", "|---|---:|---:|---:|---:|"]
    for mode, label in (("relative", "relative to the run's common factor (`history show`)"),
                        ("absolute", "on the figures themselves (`--absolute`)")):
        pl, aa = record[mode]["planted"], record[mode]["aa"]
        lo, hi = pl["exact_wilson95"]
        alo, ahi = aa["without_any_step_wilson95"]
        factor = (f"{pl['series_with_common_factor_steps']} of {pl['series']}; "
                  f"{aa['series_with_common_factor_steps']} of {aa['series']}" if mode == "relative" else "none searched")
        rows.append(f"| {label} | {pl['exact']} of {pl['series']} (Wilson 95 % [{100 * lo:.0f}, {100 * hi:.0f} %]) "
                    f"| {pl['false_steps_in_other_stages']} | {aa['without_any_step']} of {aa['series']} "
                    f"([{100 * alo:.0f}, {100 * ahi:.0f} %]) | {factor} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--series", type=int, default=10)
    ap.add_argument("--commits", type=int, default=20)
    ap.add_argument("--aa-records", type=int, default=20, help="records of the A/A commit a series")
    ap.add_argument("--machine", help="the store's machine key to judge (default: the one with most records)")
    ap.add_argument("--summary", action="store_true", help="only judge what OUT's store holds (no measuring)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    tree, series_commits, aa_commit = make_clone(args.out, args.commits, args.summary)
    store = args.out / "history.sqlite"
    t0 = time.perf_counter()
    for s in range(0 if args.summary else args.series):
        backfill(tree, store, f"{series_commits[0]}~1..{series_commits[-1]}", s + 1, args.out)
        backfill(tree, store, aa_commit, args.aa_records * (s + 1), args.out)
    from swishbench.machine import machine_info

    result = {"schema": "swishbench.history_steps/1", "machine": machine_info(), "base_commit": aa_commit,
              "wall_s": time.perf_counter() - t0,
              **verdicts(store, series_commits, aa_commit, args.series, args.aa_records, args.machine)}
    (args.out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({"wall_s": result["wall_s"], **{m: {k: result[m][k] for k in ("planted", "aa")}
                                                     for m in ("relative", "absolute")}}, indent=1))


if __name__ == "__main__":
    main()
