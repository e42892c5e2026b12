"""Bounded memory at the largest player count the harness drives (stress's 16384 players).

Each check runs in a fresh process (the peak resident set is a process's) on a model of the
default scene's sizes (1025 vertices, 64 x 64 maps, K = 32, 128 database maps). The budget is
the newcomer issue's, every command on the default scene within 4 GB resident, read as memory
is sold and shown (a "16 GB" laptop, `free -g`): 4 GiB, 2^32 bytes. The default scene's stress
peaks within 0.3 GB of 4e9 bytes (warp float64 at 16384 players, its buffers 2.75 GB of it),
and a run's floor differs between environments by about that much.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

BUDGET_BYTES = 4 * 2**30
PLAYERS = 16384

PROBE = textwrap.dedent("""
    import json, sys
    import numpy as np
    from swishbench.backends import get_backend
    from swishbench.harness.measure import process_memory
    from swishbench.harness.stress import targets_for
    from swishbench.testing import random_model, random_rotations

    model = random_model("1k", seed=3)
    q = random_rotations({players}, np.random.default_rng(4))
    out = {{}}
    for t in targets_for(None):
        process_memory.release()
        floor = process_memory.rss_now_bytes()
        assert process_memory.reset_peak(), "this OS cannot reset the peak: the check cannot judge"
        rt = get_backend(t.backend).runtime(model, t.device, t.dtype, {players}, drama=1.0, decay=0.25)
        rt.set_rotations(q)
        rt.frame()
        rt.synchronize()
        assert np.isfinite(rt.read_rows("positions", {players} - 8, {players})).all()
        out[t.label] = {{"peak": process_memory.peak_since_reset_bytes(), "floor": floor,
                        "recorded": rt.allocations.total_bytes}}
        del rt
    print(json.dumps(out))
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the per-runtime peak is read from /proc (Linux)")
def test_every_cpu_runtime_runs_16384_players_of_a_default_sized_model_within_the_budget():
    """A frame of 16384 players on each CPU backend and dtype: the process's peak (its floor
    of frameworks and model included) stays within 4 GB, and above the floor no runtime holds
    much more than the buffers it records (its temporaries bounded: the numpy reference and
    the example plugin a block of players at a time, torch's CPU workspace one block's)."""
    r = subprocess.run([sys.executable, "-c", PROBE.format(players=PLAYERS)], capture_output=True, text=True,
                       timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    cells = json.loads(r.stdout.strip().splitlines()[-1])
    assert {"numpy:cpu:float64", "numba:cpu:float32"} <= set(cells)
    over = {k: round(v["peak"] / 1e9, 2) for k, v in cells.items() if v["peak"] > BUDGET_BYTES}
    assert not over, f"peak resident bytes over {BUDGET_BYTES / 2**30:g} GiB at {PLAYERS} players (GB): {over}"
    loose = {k: round((v["peak"] - v["floor"]) / v["recorded"], 2) for k, v in cells.items()
             if v["peak"] - v["floor"] > 1.6 * v["recorded"]}
    assert not loose, f"runtimes whose temporaries exceed 60 % of their recorded buffers (x recorded): {loose}"


def test_a_stress_cell_of_16384_players_reports_its_peak_within_the_budget(tmp_path):
    """`swishbench stress` at 16384 players (its check against float64 a chunk of players at
    a time) states each cell's peak and the run's, both within the budget."""
    from swishbench.pipeline.learn.model import save_model
    from swishbench.testing import random_model

    save_model(random_model("1k", seed=5), tmp_path / "model.h5")
    r = subprocess.run([sys.executable, "-m", "swishbench", "stress", str(tmp_path / "model.h5"), "--cases",
                        "players_16384", "--backends", "numba:cpu:float32", "--json", str(tmp_path / "s.json")],
                       capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads((tmp_path / "s.json").read_text())
    (cell,) = result["cells"]
    assert cell["players"] == PLAYERS and cell["status"] == "ok"
    assert 0 < cell["rss_peak_bytes"] <= result["rss_peak_bytes"] <= BUDGET_BYTES
    assert "peak resident memory of the run" in " ".join(r.stdout.split())


def test_the_default_scene_runs_and_stresses_within_the_budget(tmp_path):
    """The newcomer's commands on the embedded default scene, from an empty cache: `swishbench
    run` (bake, training, compile and the measurement) and `swishbench stress` (every CPU
    backend and dtype, every case, 16384 players the largest), each within 4 GB resident,
    as each process's own peak says (the figure `ru_maxrss`, which outside tools read too)."""
    import os

    env = {**os.environ, "SWISHBENCH_CACHE": str(tmp_path / "cache"), "COLUMNS": "100"}
    cli = [sys.executable, "-m", "swishbench"]
    run = subprocess.run(cli + ["run", "--json", str(tmp_path / "run.json")], capture_output=True, text=True,
                         env=env, timeout=3600)
    assert run.returncode == 0, run.stderr[-3000:]
    peak_run = json.loads((tmp_path / "run.json").read_text())["process_memory"]["rss_peak_bytes"]
    stress = subprocess.run(cli + ["stress", "--json", str(tmp_path / "stress.json")], capture_output=True, text=True,
                            env=env, timeout=3600)
    assert stress.returncode == 0, stress.stderr[-3000:]
    result = json.loads((tmp_path / "stress.json").read_text())
    assert any(c["case"] == "players_16384" for c in result["cells"])
    peaks = {"run": peak_run, "stress": result["rss_peak_bytes"]}
    assert all(0 < v <= BUDGET_BYTES for v in peaks.values()), {k: round(v / 1e9, 2) for k, v in peaks.items()}
