"""benchmarks/gate_study.py: its plants apply to today's code, and its summary counts runs
with Wilson intervals (the study itself is hours of real gates: it is not run here)."""

import ast
import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("gate_study", ROOT / "benchmarks" / "gate_study.py")
gate_study = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gate_study)


@pytest.mark.parametrize("case", list(gate_study.CASES))
def test_every_case_plants_a_commit_into_todays_code(case, tmp_path):
    tree = tmp_path / "tree"
    for rel in ("README.md", "swishbench/backends/numba_backend.py", "swishbench/backends/numpy_backend.py"):
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tree / rel)
    gate_study.git(tree, "init", "-q")
    gate_study.git(tree, "add", ".")
    gate_study.git(tree, "commit", "-q", "-m", "base")
    gate_study.plant(tree, case)
    changed = gate_study.git(tree, "diff", "--name-only", "HEAD~1").split()
    path, stage, *_ = gate_study.CASES[case]
    assert changed == [path or "README.md"]
    if path:
        source = (tree / path).read_text()
        ast.parse(source)  # still Python
        assert f'_planted("{stage}"' in source and source.count("def _planted(") == 1


def test_the_summary_counts_exit_codes_and_the_planted_step_with_wilson_intervals(tmp_path):
    def run(case, i, exit_code, slower):
        steps = [{"column": "numba:cpu", "step": "deform", "statistic": "p25", "verdict": "slower" if slower else
                  "unchanged"}]
        (tmp_path / case).mkdir(exist_ok=True)
        (tmp_path / case / f"{i:03d}.json").write_text(json.dumps(
            {"exit": exit_code, "blocks": 16, "study_wall_s": 100.0, "load_before": [0.1, 0.1, 0.1],
             "comparison": {"steps": steps}}))

    for i in range(20):
        run("aa", i, 3 if i == 0 else 0, False)
    for i in range(10):
        run("numba_deform_10", i, 1 if i < 9 else 0, i < 9)
    got = gate_study.summary(tmp_path)
    aa, power = got["aa"], got["numba_deform_10"]
    assert aa["runs"] == 20 and aa["slower_rate"] == 0.0 and aa["exit_codes"] == {"0": 19, "3": 1}
    lo, hi = aa["slower_rate_wilson95"]
    assert lo == 0.0 and 0.15 < hi < 0.17  # 0 of 20: the Wilson upper bound is 16.1 %
    assert power["target_caught"] == 9 and power["target"] == "numba:cpu deform"
    assert power["target_caught_wilson95"][0] < 0.9 < power["target_caught_wilson95"][1]
    assert subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gate_study.py"), str(tmp_path), "--summary"],
                          capture_output=True).returncode == 0
    table = (tmp_path / "table.md").read_text()  # the README's table, generated from the same runs
    assert "| A/A (README-only commit) | 20 | 19 / 0 / 1 | 0 (0 %) [0, 16 %] | - | 5 % [1, 24 %] |" in table
    assert "| numba deform +10 % | 10 | 1 / 9 / 0 | 9 (90 %) [60, 98 %] | 9 of 10 [60, 98 %] |" in table
    assert "| numba deform +10 % | 9 / 10 |" in table  # the per-step power table


def test_a_resumed_study_refuses_a_folder_made_from_another_commit(tmp_path):
    (tmp_path / "repos" / "aa").mkdir(parents=True)
    subprocess.run(["git", "clone", "-q", str(ROOT), str(tmp_path / "repos" / "aa")], check=True)
    subprocess.run(["git", "-C", str(tmp_path / "repos" / "aa"), "checkout", "-q", "--detach", "HEAD~1"], check=True)
    # (its HEAD~1 is this checkout's HEAD~2: the clone of an older study)
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gate_study.py"), str(tmp_path), "--cases", "aa",
                        "--aa-runs", "1"], capture_output=True, text=True)
    assert r.returncode != 0 and "was made from commit" in r.stderr
