"""What the thread pools' wait policy costs: the same scene under OMP_WAIT_POLICY=PASSIVE
(what `swishbench run` sets: idle workers sleep, every parallel stage wakes them) and
ACTIVE (idle workers spin: no wake-up, but the cores are never free for another pool).

The policy is read when the OpenMP runtime starts, so each run is its own process:
`swishbench run SCENE --backends COLUMNS --json ...` under each policy, alternating
(PASSIVE, ACTIVE, PASSIVE, ...) so drift on a shared machine hits both alike. Writes the
per-step medians of every run and their median over runs:

    python benchmarks/wait_policy.py [--scene default_scene.toml] [--backends numba:cpu] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def one_run(scene: str, backends: str, policy: str, players: str | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.json"
        env = dict(os.environ, OMP_WAIT_POLICY=policy)
        cmd = [sys.executable, "-m", "swishbench", "run", scene, "--backends", backends, "--json", str(out)]
        if players:
            cmd += ["--players", players]
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
        result = json.loads(out.read_text())
    rows = {}
    for b in result["backends"]:
        for s in b["stages"]:
            rows[f"{b['name']} {s['stage']}"] = {"median_us": s["median_us"], "per_player_us": s["per_player_us"],
                                                 "process_median_us": s.get("process_median_us")}
    rates = {k: v.get("launch_latency_s") for k, v in result.get("rates", {}).items()}
    return {"steps": rows, "fork_join_s": rates, "machine": result["machine"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="default_scene.toml")
    ap.add_argument("--backends", default="numba:cpu")
    ap.add_argument("--players", default=None)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("results/wait_policy_dev-2core.json"))
    args = ap.parse_args()
    runs = {"PASSIVE": [], "ACTIVE": []}
    for i in range(args.runs):
        for policy in ("PASSIVE", "ACTIVE"):
            runs[policy].append(one_run(args.scene, args.backends, policy, args.players))
            print(f"run {i + 1}/{args.runs} {policy} done", flush=True)
    summary = {}
    for policy, results in runs.items():
        steps = results[0]["steps"]
        summary[policy] = {step: float(np.median([r["steps"][step]["median_us"] for r in results])) for step in steps}
    print(f"{'step':48s} {'PASSIVE us':>12s} {'ACTIVE us':>12s} {'ACTIVE/PASSIVE':>15s}")
    for step in summary["PASSIVE"]:
        p, a = summary["PASSIVE"][step], summary["ACTIVE"][step]
        print(f"{step:48s} {p:12.1f} {a:12.1f} {a / p:15.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"scene": args.scene, "backends": args.backends, "runs": runs,
                                    "median_us": summary, "machine": runs["PASSIVE"][0]["machine"]}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
