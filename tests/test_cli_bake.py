"""The bake command: resume after kill -9, and clear errors for bad input."""

import filecmp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import TINY

ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1]), "COLUMNS": "200"}


def swishbench(*args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "swishbench", *map(str, args)], capture_output=True, text=True,
                          env=ENV, cwd=cwd, timeout=timeout)


def write_config(tmp_path, text, name="cfg.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_resume_after_kill_gives_the_uninterrupted_file(tmp_path):
    cfg = write_config(tmp_path, TINY.read_text().replace("batch = 4", "batch = 1").replace('backend = "numba"', 'backend = "numpy"'))
    ref = swishbench("bake", cfg, "--out", tmp_path / "ref")
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "swishbench", "bake", str(cfg), "--out", str(out)],
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = out / "default_body.h5.parts"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(parts.glob("batch_*.h5"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    committed = len(list(parts.glob("batch_*.h5")))
    assert 3 <= committed < 14, "the kill did not land mid-bake"
    assert not (out / "default_body.h5").exists()
    again = swishbench("bake", cfg, "--out", out)
    assert again.returncode != 0 and "--resume" in again.stderr
    resumed = swishbench("bake", cfg, "--out", out, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert filecmp.cmp(out / "default_body.h5", tmp_path / "ref" / "default_body.h5", shallow=False)
    assert not parts.exists()
    cached = swishbench("bake", cfg, "--out", out)
    assert cached.returncode == 0 and "cached" in cached.stdout


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace('assets = ["default_body"]', 'assets = ["nobody"]'), "unknown asset 'nobody'; known assets: "),
        (lambda t: t + "\n[solver2]\nx = 1\n", "key 'solver2': unknown key; allowed keys here: bake, rig"),
        (lambda t: t.replace("substeps = 8", "substeps = 0"), "key 'solver.substeps': Input should be greater than or equal to 1"),
        (lambda t: t.replace("substeps = 8", 'substeps = "many"'), "key 'solver.substeps'"),
        (lambda t: t.replace("[garment]", "[garment\n"), "malformed TOML"),
        (lambda t: t.replace('backend = "numba"', 'backend = "cuda"'),
         "key 'bake.backend': Value error, bake backend: 'cuda' is not a registered backend; backends with a cloth "
         "solver: numba, numpy"),
        (lambda t: t.replace('backend = "numba"', 'backend = "example"'),
         "bake backend: 'example' has no cloth_step stage"),
    ],
    ids=["unknown-asset", "unknown-key", "out-of-range", "wrong-type", "malformed", "bad-backend", "no-solver"],
)
def test_bad_config_is_a_clear_error(tmp_path, edit, message):
    cfg = write_config(tmp_path, edit(TINY.read_text()))
    result = swishbench("bake", cfg, "--out", tmp_path)
    assert result.returncode == 2
    assert message in result.stderr.replace("\n", " "), result.stderr
    assert str(cfg.name) in result.stderr
    assert "Traceback" not in result.stderr
    assert not list(tmp_path.glob("*.h5"))


def pose_file(tmp_path, rows):
    from swishbench.pipeline.bake.poses import FILE_COLUMNS

    lines = [",".join(FILE_COLUMNS)] + [",".join(str(v) for v in row) for row in rows]
    (tmp_path / "poses.csv").write_text("\n".join(lines) + "\n")
    return write_config(tmp_path, TINY.read_text().replace("[poses]", '[poses]\nfile = "poses.csv"'))


def test_pose_file_outside_limits_names_joint_and_limit(tmp_path):
    row = [0.0] * 8
    row[5] = 30.0  # spine_2 side
    cfg = pose_file(tmp_path, [[1.0] * 8, row])
    result = swishbench("bake", cfg, "--out", tmp_path)
    assert result.returncode == 2
    assert "poses.csv: pose 1, joint spine_2 side = 30.000 deg is above its limit [-8.000, 8.000] deg" in result.stderr.replace("\n", "")


def test_pose_file_with_nan_is_rejected(tmp_path):
    cfg = pose_file(tmp_path, [[0.0, float("nan")] + [0.0] * 6])
    result = swishbench("bake", cfg, "--out", tmp_path)
    assert result.returncode == 2 and "spine_0 side is not finite" in result.stderr


def test_pose_file_is_baked(tmp_path):
    import h5py
    import numpy as np

    rows = [[2.0, -3.0, 1.0, 0.5, -4.0, 2.0, 6.0, -1.0]]
    cfg = pose_file(tmp_path, rows)
    result = swishbench("bake", cfg, "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    with h5py.File(tmp_path / "default_body.h5") as f:
        source = f["poses/source"][()]
        angles = f["poses/angles"][()][source == 2]
    np.testing.assert_allclose(np.degrees(angles.reshape(-1)), rows[0], atol=1e-4)


def test_unknown_asset_option_and_missing_file(tmp_path):
    result = swishbench("bake", TINY, "--asset", "ghost", "--out", tmp_path)
    assert result.returncode == 2 and "--asset: unknown asset 'ghost'" in result.stderr
    result = swishbench("bake", tmp_path / "none.toml", "--out", tmp_path)
    assert result.returncode == 2 and "none.toml: no such config file" in result.stderr


def test_the_bake_backend_flag_takes_any_registered_solver_and_names_them():
    """The bake's backend comes from the registry (a plugin with a cloth_step stage can
    bake), not from a fixed list; a backend without a solver is refused by name."""
    result = swishbench("bake", "quick.toml", "--backend", "example", "--out", "unused")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    message = " ".join(result.stderr.split())
    assert "--backend: 'example' has no cloth_step stage; backends with a cloth solver: numba, numpy" in message
