"""The bake on Dask: a loopback LocalCluster bakes the same bytes as a local bake, survives
a killed worker, resumes after an interrupted client, bakes assets together; an
unreachable scheduler is a fast, clear error."""

import filecmp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from conftest import TINY, tiny_config
from swishbench.errors import ExecutorError, SwishbenchError
from swishbench.pipeline.bake.executors import make_executor  # noqa: E402
from swishbench.pipeline.bake.job import bake_asset, bake_assets, target_workers
from swishbench.pipeline.bake.dask_executor import _check_environment, environment

ENV = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1]), "COLUMNS": "200"}
POSES = 14  # poses of the tiny config


def bake_cli(out, *options):
    """``swishbench bake`` of the tiny config into ``out`` in a subprocess."""
    return subprocess.run([sys.executable, "-m", "swishbench", "bake", str(TINY), "--out", str(out), *options],
                          check=False, capture_output=True, text=True, env=ENV, timeout=300)


@pytest.fixture(scope="module")
def cluster():
    """One 2-worker loopback cluster for the tests that do not kill anything."""
    with make_executor("dask", workers=2) as ex:
        yield ex


def test_local_cluster_bake_is_byte_identical_to_a_local_bake(tiny_bake, cluster, tmp_path):
    _, local = tiny_bake  # numba, batches of 4: the bytes do not depend on the batch size
    report = bake_asset(tiny_config(bake={"batch": 2}), "default_body", tmp_path, executor=cluster)
    assert filecmp.cmp(report.path, local, shallow=False)
    assert report.executor.startswith("dask, 2 workers") and report.baked_poses == POSES
    assert sum(report.worker_poses.values()) == POSES and set(report.worker_poses) <= {"w0", "w1"}
    assert not (tmp_path / "default_body.h5.parts").exists()


def test_a_killed_worker_loses_nothing(tiny_bake, tmp_path):
    _, local = tiny_bake
    killed = {}
    with make_executor("dask", workers=2) as ex:
        pids = ex.client.run(os.getpid)

        def kill_a_busy_worker(done, total):
            if killed or done == 0:  # after the first commit (the first call is before any task)
                return
            busy = [w for w, keys in ex.client.processing().items() if keys]
            assert busy and done < total, "nothing left running to kill"
            killed.update(worker=busy[0], keys=len(ex.client.processing()[busy[0]]), done=done)
            os.kill(pids[busy[0]], signal.SIGKILL)

        report = bake_asset(tiny_config(bake={"batch": 1}), "default_body", tmp_path, executor=ex,
                            progress=kill_a_busy_worker)
        assert pids[killed["worker"]] not in ex.client.run(os.getpid).values(), "the worker was not replaced"
    assert killed["keys"] >= 1 and killed["done"] < POSES
    assert report.baked_poses == POSES and sum(report.worker_poses.values()) == POSES
    assert filecmp.cmp(report.path, local, shallow=False)


def test_interrupted_client_resumes_only_the_missing_batches(tiny_bake, cluster, tmp_path):
    _, local = tiny_bake
    cfg = tiny_config(bake={"batch": 1})

    def interrupt(done, total):
        if done >= 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        bake_asset(cfg, "default_body", tmp_path, executor=cluster, progress=interrupt)
    committed = len(list((tmp_path / "default_body.h5.parts").glob("batch_*.h5")))
    assert 4 <= committed < POSES and not (tmp_path / "default_body.h5").exists()
    with pytest.raises(SwishbenchError, match="--resume"):
        bake_asset(cfg, "default_body", tmp_path, executor=cluster)
    report = bake_asset(cfg, "default_body", tmp_path, executor=cluster, resume=True)
    assert report.baked_poses == POSES - committed  # batches of one pose
    assert filecmp.cmp(report.path, local, shallow=False)


def test_two_assets_bake_together_each_equal_to_its_local_bake(cluster, tmp_path, monkeypatch):
    assets = ["default_body", "heavy_body"]
    cfg = tiny_config(bake={"assets": assets})
    local = bake_assets(cfg, assets, tmp_path / "local")
    calls = []
    real_bake = cluster.bake
    monkeypatch.setattr(cluster, "bake", lambda jobs: (calls.append([j.asset for j in jobs]), real_bake(jobs)))
    reports = bake_assets(cfg, assets, tmp_path / "dask", executor=cluster)
    assert calls == [assets], "the assets' batches were not submitted together"
    for ref, got in zip(local, reports):
        assert got.asset == ref.asset and got.baked_poses == POSES
        assert filecmp.cmp(got.path, ref.path, shallow=False), got.asset


def test_unreachable_scheduler_fails_fast_with_the_address(tmp_path):
    t0 = time.perf_counter()
    result = bake_cli(tmp_path, "--executor", "dask", "--scheduler", "tcp://127.0.0.1:1", "--connect-timeout", "2")
    assert time.perf_counter() - t0 < 30
    assert result.returncode == 2
    message = result.stderr.replace("\n", " ")
    assert "--scheduler tcp://127.0.0.1:1: no Dask scheduler answered within 2 s" in message, result.stderr
    assert "Traceback" not in result.stderr and not list(tmp_path.glob("*.h5"))


def test_cli_dask_bake_shows_per_worker_counts(tiny_bake, tmp_path):
    _, local = tiny_bake
    result = bake_cli(tmp_path, "--executor", "dask", "--workers", "2")
    assert result.returncode == 0, result.stderr
    assert "w0: " in result.stderr or "w1: " in result.stderr, result.stderr  # the bar's per-worker poses
    assert "dask, 2 workers" in result.stdout
    assert filecmp.cmp(tmp_path / "default_body.h5", local, shallow=False)


def test_dask_options_need_the_dask_executor(tmp_path):
    result = bake_cli(tmp_path, "--workers", "2")
    assert result.returncode == 2 and "--workers: only with --executor dask" in result.stderr


def test_missing_dask_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # an import of it now fails
    monkeypatch.delitem(sys.modules, "swishbench.pipeline.bake.dask_executor")
    with pytest.raises(ExecutorError, match=r'pip install "swishbench\[dask\]"'):
        make_executor("dask")


def test_gpu_workers_of_a_local_cluster_each_see_one_gpu(monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "5,7")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with make_executor("dask", workers=2, device="cuda") as ex:  # nothing runs on a GPU here
        seen = ex.client.run(lambda: os.environ["CUDA_VISIBLE_DEVICES"])
        threads = ex.client.run(lambda: os.environ["OMP_NUM_THREADS"])
    assert sorted(seen.values()) == ["5", "7"]
    assert set(threads.values()) == {str(max(1, target_workers() // 2))}  # each worker's share of the cores
    assert "OMP_NUM_THREADS" not in os.environ  # Dask's nannies set it here; closing puts it back
    with pytest.raises(ExecutorError, match="a GPU worker needs a GPU of its own"), \
            make_executor("dask", workers=3, device="cuda"):
        pass


def test_a_worker_with_other_versions_is_refused(tiny_bake, tmp_path):
    from swishbench.pipeline.bake.job import prepare_job

    job = prepare_job(tiny_config(), "default_body", tmp_path)
    expected = environment("auto")
    info = {"worker": "w9", "env": {**expected, "numpy": "0.0.1", "backend_version": "1"}}
    with pytest.raises(ExecutorError, match="worker w9: numpy is '0.0.1'"):
        _check_environment(job, info, expected)
    _check_environment(job, {"worker": "w0", "env": {**expected, "backend_version": "1"}}, expected)
    with pytest.raises(ExecutorError, match="would mix solver versions"):
        _check_environment(job, {"worker": "w1", "env": {**expected, "backend_version": "2"}}, expected)
