"""`swishbench gate` end to end through the CLI, between two commits of a temporary git
repository (the second with a planted slowdown of one stage), and its bad input."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "tiny.toml"
SCENE = f'''
backends = [{{ placement = "numpy:cpu" }}]
[scene]
name = "gate-test"
assets_config = "{TINY}"
[[players]]
asset = "default_body"
count = 4
[measure]
warmup = 1
rounds = 2
min_time_s = 0.005
min_reps = 5
max_reps = 20
accuracy = false
'''
PLANT = '''    def unpack(self):
        time.sleep(0.004)  # the planted slowdown
'''


def git(repo, *args):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo, check=True,
                   capture_output=True)


WORKER = 'app.command("gate-worker", hidden=True)(gate_worker.gate_worker)\n'


@pytest.fixture(scope="module")
def repo(tmp_path_factory):
    """A git repository of the package: commit 1 without the gate-worker command (an older
    revision), commit 2 as is, commit 3 with numpy's unpack 4 ms slower."""
    repo = tmp_path_factory.mktemp("gate_repo")
    shutil.copytree(ROOT / "swishbench", repo / "swishbench", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "bench_configs", repo / "bench_configs")
    (repo / "scene.toml").write_text(SCENE)
    commands = repo / "swishbench" / "cli" / "__init__.py"
    full = commands.read_text()
    assert WORKER in full
    commands.write_text(full.replace(WORKER, ""))
    git(repo, "init", "-q")
    git(repo, "add", ".")
    git(repo, "commit", "-q", "-m", "older base")
    commands.write_text(full)
    git(repo, "commit", "-q", "-am", "base")
    src = repo / "swishbench" / "backends" / "numpy_backend.py"
    text = src.read_text()
    assert "    def unpack(self):\n" in text
    text = text.replace("from __future__ import annotations\n", "from __future__ import annotations\n\nimport time\n", 1)
    src.write_text(text.replace("    def unpack(self):\n", PLANT, 1))
    git(repo, "commit", "-q", "-am", "slower unpack")
    return repo


def run_cli(repo, *args, timeout=900):
    env = {"PYTHONPATH": str(repo), "PATH": "/usr/bin:/bin", "HOME": str(repo)}
    import os

    env = dict(os.environ, **env)
    return subprocess.run([sys.executable, "-m", "swishbench", *args], cwd=repo, env=env, capture_output=True,
                          text=True, timeout=timeout)


def _gate(repo, tmp_path, base, threshold="10%", *extra):
    import json

    r = run_cli(repo, "gate", "scene.toml", "--base", base, "--time-budget", "30", "--stages", "unpack,deform",
                "--threshold", threshold, *extra,
                "--markdown", str(tmp_path / "gate.md"), "--json", str(tmp_path / "gate.json"),
                "--artifacts", str(tmp_path / "cache"))
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-3000:]
    report = (tmp_path / "gate.md").read_text()
    assert "| numpy:cpu | unpack |" in report and "SLOWER" in report and "**FAIL**" in report
    deform = next(line for line in report.splitlines() if "| numpy:cpu | deform |" in line)
    assert "SLOWER" not in deform  # the unchanged stage does not read as a regression
    return json.loads((tmp_path / "gate.json").read_text())


@pytest.mark.slow
def test_gate_catches_a_planted_slowdown_in_paired_rounds(repo, tmp_path):
    path = repo / "swishbench" / "__init__.py"
    before = path.read_text()
    path.write_text(before + "\n# an uncommitted comment: the head is the working tree\n")
    try:
        result = _gate(repo, tmp_path, "HEAD~1", "10%", "--allow-dirty")
    finally:
        path.write_text(before)
    assert result["mode"] == "paired rounds" and result["pairs"] >= 10
    assert result["round_statistic"] == "p25"  # both workers speak protocol 2
    assert result["head_dirty"] is True
    assert "with uncommitted changes against HEAD~1" in (tmp_path / "gate.md").read_text().splitlines()[0]


@pytest.mark.slow
def test_gate_against_a_base_without_the_worker_uses_whole_processes(repo, tmp_path):
    # 25 %, not 10: this checks the mode, not its power. With 5 processes a side, an unchanged
    # step reads "slower" at 10 % in 0-0.25 % of A/A draws on the dev VM
    # (results/gate_statistics_processes_dev-zen5-2core.json), and CI once drew one (deform
    # 1.1x, p = 0.008); the planted 4 ms is 150x.
    result = _gate(repo, tmp_path, "HEAD~2", threshold="25%")
    assert result["mode"].startswith("whole processes")
    assert result["processes"]["base"] == result["processes"]["head"] >= 5


def test_a_whole_process_has_its_main_thread_pinned_and_later_threads_beside_it():
    import json
    import os

    from swishbench.harness.gate import gate_cpu, run_pinned

    cpu = gate_cpu()
    if cpu is None:
        pytest.skip("one CPU, or no thread affinity here")
    code = ("import json, os, threading, time\n"
            "seen = {}\n"
            "def pool():\n"
            "    time.sleep(0.3)\n"
            "    seen['pool'] = sorted(os.sched_getaffinity(threading.get_native_id()))\n"
            "t = threading.Thread(target=pool); t.start(); t.join()\n"
            "import numba\n"
            "print(json.dumps({'main': sorted(os.sched_getaffinity(0)), 'numba': numba.config.NUMBA_NUM_THREADS,\n"
            "                  'omp': os.environ.get('OMP_NUM_THREADS'), **seen}))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS")}
    rc, out, err = run_pinned([sys.executable, "-c", code], env, cpu, timeout=60)
    assert rc == 0, err
    got = json.loads(out)
    assert got["main"] == [cpu]
    assert got["pool"] == sorted(os.sched_getaffinity(0) - {cpu})
    # pinned before it imports anything, its pools are still sized to the machine, not to one CPU
    cpus = len(os.sched_getaffinity(0))
    assert got["numba"] == cpus and got["omp"] == str(cpus)
    rc, out, _ = run_pinned([sys.executable, "-c", code], dict(os.environ), None, timeout=60)
    assert json.loads(out)["main"] == sorted(os.sched_getaffinity(0))  # unpinned: left alone


def test_a_base_revision_that_does_not_exist_is_exit_2(repo):
    r = run_cli(repo, "gate", "scene.toml", "--base", "no-such-rev")
    assert r.returncode == 2 and "--base no-such-rev: no such revision" in " ".join(r.stderr.split())


def test_a_dirty_worktree_is_exit_2(repo):
    path = repo / "swishbench" / "__init__.py"
    before = path.read_text()
    path.write_text(before + "\n# uncommitted\n")
    try:
        r = run_cli(repo, "gate", "scene.toml", "--base", "HEAD~1")
        assert r.returncode == 2 and "uncommitted changes" in " ".join(r.stderr.split())
    finally:
        path.write_text(before)


def test_outside_a_git_repository_is_exit_2(tmp_path):
    (tmp_path / "scene.toml").write_text(SCENE)
    r = subprocess.run([sys.executable, "-m", "swishbench", "gate", str(tmp_path / "scene.toml"), "--base", "HEAD"],
                       cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 2 and "not inside a git repository" in " ".join(r.stderr.split())


def test_a_step_is_decided_once_its_interval_lies_on_one_side_of_the_threshold():
    from types import SimpleNamespace as NS

    from swishbench.harness.gate import decided

    def comp(*cis):
        return NS(steps=[NS(ci=ci) for ci in cis])

    assert decided(comp((0.14, 0.15), (0.97, 1.04)), 0.05)  # a big speed-up, an unchanged noisy step
    assert decided(comp((1.2, 1.3)), 0.05)  # plainly slower
    assert not decided(comp((0.98, 1.02), (1.01, 1.07)), 0.05)  # straddles 1.05: more pairs could change it
    assert not decided(comp((0.98, 1.02), None), 0.05) and not decided(comp(), 0.05)


def test_a_round_is_judged_by_its_p25_only_when_both_sides_send_quantiles():
    from types import SimpleNamespace as NS

    from swishbench.harness.gate import ROUND_STATISTIC, round_values

    new = NS(rounds=[{"c|deform": 10.0}], quantiles=[{"c|deform": [7.0, 8.0]}])
    assert round_values(new, ROUND_STATISTIC) == {"c|deform": 8.0}
    assert round_values(new, None) == {"c|deform": 10.0}  # the base speaks protocol 1: medians on both sides


@pytest.mark.skipif(not hasattr(__import__("os"), "sched_getaffinity") or len(__import__("os").sched_getaffinity(0)) < 2,
                    reason="needs Linux thread affinity and two CPUs")
def test_pinning_a_worker_puts_its_main_thread_on_one_cpu_and_its_pools_on_the_others():
    """The gate pins each worker's threads once the worker is ready: the main thread to one
    CPU, the threads its warm-up started (numba's and torch's pools) to the others."""
    import os

    from swishbench.harness.gate import gate_cpu, pin_threads

    code = ("import threading, time; t = threading.Thread(target=time.sleep, args=(30,), daemon=True); t.start(); "
            "print('ready', flush=True); time.sleep(30)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        cpu, every = gate_cpu(), os.sched_getaffinity(0)
        pin_threads(proc.pid, cpu)
        masks = {int(tid): os.sched_getaffinity(int(tid)) for tid in os.listdir(f"/proc/{proc.pid}/task")}
        assert masks.pop(proc.pid) == {cpu}
        assert masks and all(m == every - {cpu} for m in masks.values())
    finally:
        proc.kill()
        proc.wait()
