"""`swishbench gate` end to end through the CLI, between commits of a temporary git
repository (one with a planted slowdown of one stage, one whose worker crashes), its exit
codes (0 judged, 1 regression, 3 could not judge, 2 bad input) and every path that could
once land a commit ungated."""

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


def run_cli(repo, *args, timeout=900, env=None):
    import os

    env = dict(os.environ, PYTHONPATH=str(repo), PATH="/usr/bin:/bin", HOME=str(repo), **(env or {}))
    return subprocess.run([sys.executable, "-m", "swishbench", *args], cwd=repo, env=env, capture_output=True,
                          text=True, timeout=timeout)


def _gate(repo, tmp_path, base, threshold="10%", *extra):
    import json

    r = run_cli(repo, "gate", "scene.toml", "--base", base, "--time-budget", "60", "--stages", "unpack,deform",
                "--threshold", threshold, "--looks", "3,4", *extra,
                "--markdown", str(tmp_path / "gate.md"), "--json", str(tmp_path / "gate.json"),
                "--artifacts", str(tmp_path / "cache"))
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-3000:]
    report = (tmp_path / "gate.md").read_text()
    assert "| numpy:cpu | unpack |" in report and "SLOWER" in report and report.splitlines()[2].startswith("**FAIL")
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
    assert result["mode"] == "paired rounds" and result["blocks"] in (3, 4)
    assert result["round_statistic"] == "p25+tmean"  # both workers speak protocol 3
    assert result["exit_code"] == 1  # a regression found is exit 1 even where another step is undecided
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


def test_a_round_gives_its_p25_and_its_mean_where_both_sides_send_them():
    from types import SimpleNamespace as NS

    from swishbench.harness.gate import STATISTICS, round_values, statistics_of

    new = NS(rounds=[{"c|deform": 10.0}], quantiles=[{"c|deform": [7.0, 8.0]}], tmeans=[{"c|deform": 12.0}])
    assert round_values(new, STATISTICS) == {("c", "deform", "p25"): 8.0, ("c", "deform", "tmean"): 12.0}
    assert round_values(new, {"median": None}) == {("c", "deform", "median"): 10.0}
    both, notes = statistics_of({"base": {"protocol": 3}, "head": {"protocol": 3}})
    assert both == STATISTICS and not notes
    older, notes = statistics_of({"base": {"protocol": 2}, "head": {"protocol": 3}})
    assert list(older) == ["p25"] and "one call in several" in notes[0]  # said, not silently dropped


def test_an_undecided_step_when_the_looks_run_out_is_exit_3_not_a_pass(repo, tmp_path):
    """An A/A gate at a threshold no interval of 2 blocks can clear: the gate could not
    judge, says why, and exits 3 (it once exited 0 whatever `resolved` said)."""
    r = run_cli(repo, "gate", "scene.toml", "--base", "HEAD", "--stages", "deform", "--threshold", "0.5%",
                "--looks", "2", "--markdown", str(tmp_path / "gate.md"), "--json", str(tmp_path / "gate.json"),
                "--artifacts", str(tmp_path / "cache"))
    assert r.returncode == 3, r.stdout[-2000:] + r.stderr[-2000:]
    import json

    result = json.loads((tmp_path / "gate.json").read_text())
    assert result["exit_code"] == 3 and "not judged" in result["why_not_judged"]
    assert "COULD NOT JUDGE" in (tmp_path / "gate.md").read_text()


def test_threads_that_cannot_be_pinned_are_refused_unless_allowed(repo, tmp_path):
    import os

    env = {"SWISHBENCH_GATE_PIN": "0"}
    r = run_cli(repo, "gate", "scene.toml", "--base", "HEAD~1", "--markdown", str(tmp_path / "gate.md"), env=env)
    assert r.returncode == 3 and "cannot be pinned" in " ".join(r.stderr.split()), r.stderr[-2000:]
    assert "--allow-unpinned" in " ".join(r.stderr.split())
    assert (tmp_path / "gate.md").read_text().count("COULD NOT JUDGE") == 1
    assert os.environ.get("SWISHBENCH_GATE_PIN") != "0"  # the environment of this process is untouched


@pytest.fixture(scope="module")
def crashing(repo, tmp_path_factory):
    """A clone of the repository with one more commit: numpy's unpack raises (a head that crashes)."""
    clone = tmp_path_factory.mktemp("crash") / "repo"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True, capture_output=True)
    src = clone / "swishbench" / "backends" / "numpy_backend.py"
    text = src.read_text().replace("    def unpack(self):\n",
                                   "    def unpack(self):\n        raise RuntimeError('planted crash')\n", 1)
    src.write_text(text)
    git(clone, "commit", "-q", "-am", "a crashing unpack")
    return clone


def test_a_head_whose_worker_crashes_is_exit_3_not_a_pass(crashing, tmp_path):
    r = run_cli(crashing, "gate", "scene.toml", "--base", "HEAD~1", "--looks", "2",
                "--artifacts", str(tmp_path / "cache"))
    err = " ".join(r.stderr.split())
    assert r.returncode == 3, r.stdout[-2000:] + r.stderr[-2000:]
    assert "could not judge" in err and "head side" in err and "planted crash" in err


def test_a_shallow_clone_is_deepened_to_reach_the_base(repo, tmp_path):
    """Most CI checkouts are shallow (depth 1): HEAD~1 is not there until fetched."""
    from swishbench.harness.gate import CannotJudge, resolve_base

    shallow = tmp_path / "shallow"
    subprocess.run(["git", "clone", "-q", "--depth", "1", f"file://{repo}", str(shallow)], check=True,
                   capture_output=True)
    assert subprocess.run(["git", "rev-parse", "--verify", "-q", "HEAD~1"], cwd=shallow).returncode != 0
    parent = subprocess.run(["git", "rev-parse", "HEAD~1"], cwd=repo, capture_output=True, text=True).stdout.strip()
    assert resolve_base(shallow, "HEAD~1") == parent
    cut = tmp_path / "cut"  # a shallow clone whose origin is gone: it cannot be deepened
    subprocess.run(["git", "clone", "-q", "--depth", "1", f"file://{repo}", str(cut)], check=True, capture_output=True)
    subprocess.run(["git", "remote", "set-url", "origin", str(tmp_path / "gone")], cwd=cut, check=True)
    with pytest.raises(CannotJudge, match="shallow clone"):
        resolve_base(cut, "HEAD~1")


def test_a_branch_base_is_its_merge_base_with_head(repo, tmp_path):
    from swishbench.harness.gate import resolve_base

    clone = tmp_path / "c"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True, capture_output=True)
    fork = subprocess.run(["git", "rev-parse", "HEAD~1"], cwd=clone, capture_output=True, text=True).stdout.strip()
    git(clone, "checkout", "-q", "-b", "other", "HEAD~1")
    (clone / "elsewhere.txt").write_text("a commit on another branch\n")
    git(clone, "add", "elsewhere.txt")
    git(clone, "commit", "-q", "-m", "other")
    git(clone, "checkout", "-q", "-")
    assert resolve_base(clone, "other") == fork  # the other branch's own commit is not the base


def test_the_base_is_judged_by_its_own_scene_and_acceptances(tmp_path):
    from swishbench.harness.gate import base_rules

    head, base = tmp_path / "head", tmp_path / "base"
    for tree, extra in ((head, "\n[measure]\nnew_key = 1\n"), (base, "")):
        (tree / "bench_configs" / "gate").mkdir(parents=True)
        (tree / "scene.toml").write_text(SCENE + extra)
    entry = '[[accepted]]\nbackend = "numba:cpu"\nstage = "deform"\nmax_ratio = 1.3\nwhat = "{}"\nwhy = "w"\n'
    (base / "bench_configs" / "accepted_regressions.toml").write_text(entry.format("old"))  # the old path
    (head / "bench_configs" / "gate" / "accepted_regressions.toml").write_text(entry.format("old") + entry.format("mine"))
    scene, entries, notes = base_rules(head, base, head / "scene.toml", None, reviewed=False)
    assert scene == base / "scene.toml" and any("the head changes scene.toml" in n for n in notes)
    assert [e["what"] for e in entries] == ["old"]  # the head's own acceptance is not applied
    assert any("added by the head not applied" in n and "mine" in n for n in notes)
    _, entries, notes = base_rules(head, base, head / "scene.toml", None, reviewed=True)
    assert [e["what"] for e in entries] == ["old", "mine"] and any("--reviewed-acceptances" in n for n in notes)
    (head / "new.toml").write_text(SCENE)
    scene, _, notes = base_rules(head, base, head / "new.toml", None, reviewed=False)
    assert scene == head / "new.toml" and any("new in the head" in n for n in notes)


def _fake_worker(tmp_path, code):
    from swishbench.harness.gate import Worker

    w = Worker.__new__(Worker)
    w.name, w.tree = "head", tmp_path
    w.log = open(tmp_path / "w.log", "w")
    w.proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=w.log, text=True, bufsize=1)
    return w


def test_a_worker_that_answers_late_or_off_protocol_cannot_be_judged(tmp_path):
    from swishbench.harness.gate import CannotJudge

    garbage = _fake_worker(tmp_path, "print('Traceback: not json', flush=True)")
    with pytest.raises(CannotJudge, match="not its protocol"):
        garbage._read(10, "get ready")
    late = _fake_worker(tmp_path, "import time; time.sleep(30)")
    with pytest.raises(CannotJudge, match="within 0.5 s"):
        late._read(0.5, "measure a round")
    dead = _fake_worker(tmp_path, "import sys; print('dying', file=sys.stderr); sys.exit(4)")
    with pytest.raises(CannotJudge, match=r"stopped .*\(exit 4\): dying"):
        dead._read(10, "get ready")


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
