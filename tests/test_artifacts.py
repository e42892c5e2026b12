"""The artifact cache: keyed by the code that builds it, built by one process at a time, a
dead process's half-done bake resumed (two CI jobs on one runner share one cache)."""

import subprocess
import sys
import time
from pathlib import Path

from swishbench.config import load_config
from swishbench.harness.scene import artifacts

TINY = Path(__file__).parent / "data" / "tiny.toml"
ENSURE = (
    "import sys, time\n"
    "from swishbench.config import load_config\n"
    "from swishbench.harness.scene import artifacts\n"
    "t0 = time.time()\n"
    "found = artifacts.ensure(load_config(sys.argv[1]), 'default_body', sys.argv[2])\n"
    "print(found.bake, found.model, time.time() - t0)\n"
)


def test_two_processes_on_one_empty_cache_take_turns_and_both_succeed(tmp_path):
    """Two first runs started a second apart on one empty cache: the second waits for the
    first's bake and reuses it (it once exited 2, taking a bake in progress for an interrupted one)."""
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-c", ENSURE, str(TINY), str(cache)]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    second = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out1, err1 = first.communicate(timeout=600)
    out2, err2 = second.communicate(timeout=600)
    assert first.returncode == 0, err1[-2000:]
    assert second.returncode == 0, err2[-2000:]
    assert out1.split()[:2] == out2.split()[:2]  # one bake, one model, for both
    assert "another process is building it" in err2 + err1
    bakes = list(cache.glob("*/default_body.h5"))
    assert len(bakes) == 1 and not list(cache.glob("*/*.parts"))


def test_the_cache_key_changes_with_the_bake_code(tmp_path, monkeypatch):
    cfg = load_config(TINY)
    before = artifacts.locate(cfg, "default_body", tmp_path)
    own = artifacts.code_hash(artifacts.BAKE_CODE)
    artifacts.code_hash.cache_clear()
    monkeypatch.setattr(artifacts, "BAKE_CODE", artifacts.BAKE_CODE + ("harness/scene/artifacts.py",))
    try:
        after = artifacts.locate(cfg, "default_body", tmp_path)
    finally:
        artifacts.code_hash.cache_clear()
    assert before.directory != after.directory and before.directory.name.startswith("default_body-")
    assert before.directory.name.endswith(own)
