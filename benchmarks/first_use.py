"""A newcomer's first use, timed: install into a fresh venv, then the first and second `swishbench run`.

A fresh clone of this repository's HEAD, a fresh virtual environment and an empty HOME (so no
bake, model or numba cache is there), the README's first set-up command split in its two
halves (the install, then `swishbench run` on the embedded default scene), then the same run
again (everything cached). Each run's own JSON gives its build split (bake, training,
compile). Writes OUT (a record: machine, commit, date, seconds); ``--table`` prints the
Markdown table of every such record in a folder (docs/index.md's is generated so, tested).

    python benchmarks/first_use.py results/first_use_MACHINE.json
    python benchmarks/first_use.py --table results
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed(cmd: list[str], cwd: Path, env: dict) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, r


def table(folder: Path) -> str:
    """One row a first-use record of ``folder``: machine, commit, date and the seconds."""
    from swishbench.harness.history.store import machine_key

    rows = ["| machine | commit | date | install | first run (bake, train, compile) | second run | peak memory |",
            "|---|---|---|---:|---:|---:|---:|"]
    for path in sorted(folder.glob("first_use_*.json")):
        r = json.loads(path.read_text())
        first = r["runs"][0]
        compile_s = sum(v or 0.0 for v in first["compile_s"].values())
        rows.append(f"| {machine_key(r['machine'])[0]} | `{r['commit'][:10]}` | {r['date'][:10]} | "
                    f"{r['install_s']:.0f} s | {r['first_run_s']:.0f} s ({first['bake_s']:.0f}, "
                    f"{first['train_s']:.0f}, {compile_s:.0f}) | {r['second_run_s']:.0f} s | "
                    + (f"{first['rss_peak_bytes'] / 1e9:.2f} GB |" if first.get("rss_peak_bytes") else "? |"))
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the record to write (with --table: the folder of records)")
    ap.add_argument("--table", action="store_true", help="print the Markdown table of the records in OUT")
    args = ap.parse_args()
    if args.table:
        print(table(args.out))
        return
    work = Path(tempfile.mkdtemp(prefix="swishbench-first-use-"))
    home = work / "home"
    home.mkdir()
    clone = work / "swishbench"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
    env = {"HOME": str(home), "PATH": os.environ.get("PATH", ""), "LANG": "C.UTF-8", "COLUMNS": "80",
           # the machine's package registry stays (a fresh machine has its own): pip's settings
           **{k: v for k, v in os.environ.items() if k.startswith("PIP_")}}
    user_pip = Path.home() / ".config" / "pip" / "pip.conf"
    if user_pip.is_file() and "PIP_CONFIG_FILE" not in env:
        env["PIP_CONFIG_FILE"] = str(user_pip)
    subprocess.run([sys.executable, "-m", "venv", str(work / "venv")], check=True)
    py = str(work / "venv" / "bin" / "python")
    install_s, r = timed([py, "-m", "pip", "install", "-q", "-c", ".ci/constraints.txt", "-e", ".[numba,torch]"],
                         clone, env)
    if r.returncode:
        raise SystemExit(f"install failed: {r.stderr[-2000:]}")
    runs = []
    for i in range(2):
        seconds, r = timed([str(work / "venv" / "bin" / "swishbench"), "run", "--json", str(work / f"run{i}.json")],
                           clone, env)
        if r.returncode:
            raise SystemExit(f"run {i} failed: {r.stderr[-2000:]}")
        result = json.loads((work / f"run{i}.json").read_text())
        arts = result.get("artifacts") or []
        runs.append({"seconds": seconds, "wall_s": result.get("wall_s"),
                     "bake_s": sum(a.get("bake_s") or 0.0 for a in arts),
                     "train_s": sum(a.get("train_s") or 0.0 for a in arts),
                     "compile_s": {b["name"]: b.get("compile_s") for b in result["backends"]},
                     "rss_peak_bytes": (result.get("process_memory") or {}).get("rss_peak_bytes"),
                     "artifacts": arts})
    machine = result["machine"]
    record = {"schema": "swishbench.first_use/1", "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "commit": subprocess.run(["git", "rev-parse", "HEAD"], cwd=clone, capture_output=True,
                                       text=True).stdout.strip(),
              "machine": machine, "install_s": install_s, "first_run_s": runs[0]["seconds"],
              "second_run_s": runs[1]["seconds"], "runs": runs}
    shutil.rmtree(work, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps({k: record[k] for k in ("install_s", "first_run_s", "second_run_s")}, indent=1))


if __name__ == "__main__":
    main()
