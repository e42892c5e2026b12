"""What the thread pools' wait policy costs: the same scene under OMP_WAIT_POLICY=PASSIVE with
GOMP_SPINCOUNT=0 (idle workers sleep at once: every parallel stage wakes them), PASSIVE with
a bounded spin (what `swishbench run` sets: idle workers spin GOMP_SPINCOUNT=20000 iterations,
under a millisecond, then sleep) and ACTIVE (idle workers spin: no wake-up, but the cores are
never free for another pool).

The policy is read when the OpenMP runtime starts, so each run is its own process:
`swishbench run SCENE --backends COLUMNS --json ...` under each policy, alternating
(sleep, spin, active, sleep, ...) so drift on a shared machine hits both alike. Writes the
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


# policy label -> the environment of its runs
POLICIES = {
    "PASSIVE, no spin": {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0"},
    "PASSIVE, spin 20000": {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "20000"},
    "ACTIVE": {"OMP_WAIT_POLICY": "ACTIVE"},
}


def one_run(scene: str, backends: str, policy: str, players: str | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run.json"
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
        env.update(POLICIES[policy])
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
    runs = {policy: [] for policy in POLICIES}
    for i in range(args.runs):
        for policy in POLICIES:
            runs[policy].append(one_run(args.scene, args.backends, policy, args.players))
            print(f"run {i + 1}/{args.runs} {policy} done", flush=True)
    summary = {}
    for policy, results in runs.items():
        steps = results[0]["steps"]
        summary[policy] = {step: float(np.median([r["steps"][step]["median_us"] for r in results])) for step in steps}
    names = list(POLICIES)
    print(f"{'step (median us)':40s}" + "".join(f"{n:>22s}" for n in names))
    for step in summary[names[0]]:
        print(f"{step:40s}" + "".join(f"{summary[n][step]:22.1f}" for n in names))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"scene": args.scene, "backends": args.backends, "runs": runs,
                                    "policies": POLICIES, "median_us": summary,
                                    "machine": runs[names[0]][0]["machine"]}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
