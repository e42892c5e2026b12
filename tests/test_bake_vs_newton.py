"""benchmarks/bake_vs_newton.py end to end on the CPU, tiny (skipped where newton is not installed, as in CI)."""

import importlib.util
import json
import math
from pathlib import Path

import pytest

pytest.importorskip("newton")
pytest.importorskip("warp")
pytest.importorskip("numba")

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bake_vs_newton.py"


def load_script():
    spec = importlib.util.spec_from_file_location("bake_vs_newton", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quick_two_worlds_one_frame(tmp_path):
    out = tmp_path / "bake_vs_newton.json"
    result = load_script().main(["--config", "quick.toml", "--worlds", "2", "--frames", "1", "--device", "cpu",
                                 "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["schema"] == "swishbench.bake_vs_newton/1"
    assert written == json.loads(json.dumps(result))
    assert written["worlds"] == 2 and written["frames"] == 1
    sides = {row["side"]: row for row in written["sides"]}
    assert {"swishbench", "swishbench_frame", "newton", "numba_1thread"} <= set(sides)
    for row in sides.values():
        rate = row["throughput_pose_vertex_substep_per_s"]
        assert math.isfinite(rate) and rate > 0, row["side"]
        assert row["final_state"]["finite"] and not row["final_state"]["diverged"], row["side"]
    assert sides["newton"]["springs_per_world"] == written["constraints_per_world"]["stretch"] + \
        written["constraints_per_world"]["bend"]
    assert math.isfinite(written["ratio_swishbench_over_newton"]) and written["ratio_swishbench_over_newton"] > 0
    assert written["differences"]
