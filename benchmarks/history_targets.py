"""The history issue's speed targets, measured and recorded.

- ``swishbench history show`` on a store of 1000 records, in a fresh process (target 1 s): the
  first (which searches every series and keeps the searches in the store) and five more;
- the dashboard of that store loaded in headless Chromium, browser start included (target 3 s),
  with its status element's trace count and errors;
- optionally (``--backfill N``) ``swishbench history run gate.toml`` over this repository's last
  N commits, each by its own harness (target 20 minutes for 20), with how many failed and why.

The store is synthetic in its values (50 commits x 10 runs x 2 machines of a run/2 record
shaped as `swishbench run` writes it), real in its size. Writes OUT (a JSON record).

    python benchmarks/history_targets.py OUT.json [--backfill 20]
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MACHINES = ({"cpu": "AMD EPYC", "cpu_id": {"vendor": "AuthenticAMD", "family": 26, "model": 2, "simd": "avx512f"},
             "usable_cores": 2},
            {"cpu": "AMD EPYC", "cpu_id": {"vendor": "AuthenticAMD", "family": 25, "model": 1, "simd": "avx2"},
             "usable_cores": 2})


def build_store(path: Path, commits: int = 50, runs: int = 10) -> int:
    from swishbench.harness.history import ingest
    from swishbench.harness.history.store import Store

    rng = np.random.default_rng(0)
    with Store(path) as store:
        for c in range(commits):
            for m in MACHINES:
                for r in range(runs):
                    stages = []
                    for stage, us, players in (("inference", 8.0, 22), ("deform", 30.0, 19), ("select", 1.0, 19),
                                               ("unpack", 4.3, 19), ("frame", 46.0, 22)):
                        samples = list(us * (1.15 if c >= commits // 2 and stage in ("deform", "frame") else 1.0)
                                       * np.exp(rng.normal(0, 0.02, 30)))
                        stages.append({"stage": stage, "players": players, "median_us": float(np.median(samples)),
                                       "samples_us": {"device": samples}})
                    when = f"2026-12-{1 + c // 24:02d}T{c % 24:02d}:{r:02d}:00+00:00"
                    rec = ingest.from_dict({"schema": "swishbench.run/2", "created": when,
                                            "machine": {**m, "git": {"commit": f"{c:040x}", "dirty": False}},
                                            "scene": {"name": "gate", "spec": {"n": 1}},
                                            "backends": [{"name": "numba:cpu", "stages": stages,
                                                          "accuracy": {"vertex_rmse_mm": 3.85}}]}, repo=Path("/"))
                    rec.commit_time = when
                    store.add(rec)
        return store.count()


def fresh(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def browser_load(page: Path) -> dict:
    exe = next((p for n in ("chromium", "chromium-browser", "google-chrome") if (p := shutil.which(n))), None)
    if exe is None:
        return {"skipped": "no chromium"}
    t0 = time.perf_counter()
    r = subprocess.run([exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                        "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    wall = time.perf_counter() - t0
    status = re.search(r'<div id="swishbench-status"([^>]*)>', r.stdout)
    attrs = dict(re.findall(r'(data-[a-z]+)="([^"]*)"', status.group(1))) if status else {}
    return {"wall_s": wall, "status": attrs, "chromium": subprocess.run([exe, "--version"], capture_output=True,
                                                                        text=True).stdout.strip()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--backfill", type=int, default=0, help="also backfill this many of the last commits")
    args = ap.parse_args()
    from swishbench.machine import machine_info

    work = Path(tempfile.mkdtemp(prefix="swishbench-history-targets-"))
    store = work / "store.sqlite"
    result = {"schema": "swishbench.history_targets/1", "machine": machine_info(),
              "records": build_store(store)}
    cli = [sys.executable, "-m", "swishbench"]
    # The store is built through the API: its first `history show` searches every series (and
    # keeps the searches in the store, as `swishbench record` does when it records).
    result["show_first_s"] = fresh(cli + ["history", "show", str(store)])
    result["show_s"] = sorted(fresh(cli + ["history", "show", str(store)]) for _ in range(5))
    fresh(cli + ["history", "publish", str(store), "--html", str(work / "site")])
    result["dashboard"] = [browser_load(work / "site" / "scene-gate.html") for _ in range(3)]
    if args.backfill:
        t0 = time.perf_counter()
        hist = work / "backfill.sqlite"
        r = subprocess.run(cli + ["history", "run", "gate.toml", "--commits", f"HEAD~{args.backfill}..HEAD",
                                  "--store", str(hist), "--artifacts", str(work / "artifacts"), "--time-budget",
                                  "3600"], cwd=ROOT, capture_output=True, text=True)
        from swishbench.harness.history.store import Store

        with Store(hist) as s:
            records = s.records()
        result["backfill"] = {"commits": args.backfill, "wall_s": time.perf_counter() - t0, "exit": r.returncode,
                              "measured": sum(x.status == "ok" for x in records),
                              "failed": {x.git_commit[:10]: x.reason for x in records if x.status != "ok"},
                              "note": "a fresh artifacts folder: the first commit of each bake/learn code bakes "
                                      "and trains"}
    shutil.rmtree(work, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=1))


if __name__ == "__main__":
    main()
