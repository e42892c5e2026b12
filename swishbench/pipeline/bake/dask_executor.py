"""The bake on a Dask cluster: pose batches are tasks, this process is the single writer.

A task is one batch of one asset: (the asset's spec, batch index, its poses). The worker
builds the asset (``AssetSetup``) and the spec's cloth solver once per process, runs the
transition protocol and the targets, and returns the ``BatchResult``. The client commits
results as they arrive, in any order, as shards keyed by batch index (``BakeJob.commit``),
then assembles the file exactly as a local bake does, so the bytes are the same.

Faults: a task whose worker dies is rescheduled by Dask (up to the scheduler's
``allowed-failures``), a task that raises is retried (``retries``); a batch is committed
once, whatever runs twice. Interrupting the client keeps every committed shard
(``--resume`` bakes the others).

GPU workers: one worker per GPU, each seeing only its GPU (``CUDA_VISIBLE_DEVICES``), so
device ``cuda`` is that GPU. A local cluster pins its workers itself (``PinGPU``); on a
cluster of your own, start each worker with its ``CUDA_VISIBLE_DEVICES``.

Only imported when the dask executor is asked for: ``import swishbench`` never loads Dask.
"""

from __future__ import annotations

import functools
import os
import signal
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import dask
import distributed
import numpy as np
from distributed.comm import get_address_host_port
from distributed.system import MEMORY_LIMIT

from swishbench import __version__
from swishbench.config import Config
from swishbench.errors import ExecutorError, SwishbenchError
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.job import BakeJob, build_solver, gather_targets, submit_targets, target_workers
from swishbench.pipeline.bake.normalmap import fft_backend_name
from swishbench.pipeline.bake.simulate import BatchResult, run_protocol

CONNECT_TIMEOUT_S = 10.0
WORKER_TIMEOUT_S = 120.0  # a scheduler without a worker for this long is an error, not a silent wait
RETRIES = 3


# ----------------------------------------------------------------------------- worker side
_ASSETS: dict[tuple, AssetSetup] = {}  # per worker process, keyed by (asset hash, backend, device)
_SOLVERS: dict[tuple, object] = {}  # touched only by the solver thread
_ASSET_CACHE_SIZE = 8
_LOCK = threading.Lock()
_POOLS: dict[str, ThreadPoolExecutor] = {}


def _pool(name: str) -> ThreadPoolExecutor:
    """The worker process's solver thread (one: GPU contexts and CUDA graphs stay on the
    thread that made them, and two batches never share the device) or its targets pool."""
    with _LOCK:
        if name not in _POOLS:
            _POOLS[name] = ThreadPoolExecutor(1 if name == "solver" else target_workers(), thread_name_prefix=name)
        return _POOLS[name]


def _asset(spec: dict) -> AssetSetup:
    key = spec_key(spec)
    with _LOCK:  # two task threads of a worker must not build the same asset twice
        if key not in _ASSETS:
            cfg = Config.model_validate_json(spec["config_json"])
            _ASSETS[key] = AssetSetup.build(cfg, spec["asset"])
            while len(_ASSETS) > _ASSET_CACHE_SIZE:
                _ASSETS.pop(next(iter(_ASSETS)))
        return _ASSETS[key]


def _solve(key: tuple, setup: AssetSetup, angles: np.ndarray):
    """Runs on the solver thread: the batch's protocol with the cached solver."""
    # A solver belongs to its setup's cloth model: an asset evicted and built again (more
    # assets than _ASSET_CACHE_SIZE) gets a solver of the new model.
    if key not in _SOLVERS or _SOLVERS[key].model is not setup.model:
        for stale in [k for k in _SOLVERS if k not in _ASSETS]:
            del _SOLVERS[stale]
        _SOLVERS[key] = build_solver(setup, key[1], key[2], key[3])
    clock = {}
    t0 = time.perf_counter()
    x, v = run_protocol(setup, _SOLVERS[key], angles, clock=clock)
    return x, v, time.perf_counter() - t0, clock


def bake_batch(spec: dict, index: int, lo: int, hi: int, angles: np.ndarray) -> tuple[BatchResult, dict]:
    """The Dask task: batch ``index`` (poses lo..hi-1, ``angles``) of the asset of ``spec``.

    With two task threads per worker, one batch's targets run while the next one solves
    (the solver thread is the worker's only user of the solver), as in a local bake.
    """
    if len(angles) != hi - lo:
        raise ExecutorError(f"{spec['asset']} batch {index}: {len(angles)} poses sent for poses {lo}..{hi - 1}")
    setup = _asset(spec)
    x, v, solve_s, clock = _pool("solver").submit(_solve, spec_key(spec), setup, angles).result()
    t0 = time.perf_counter()
    result, _ = gather_targets(submit_targets(_pool("targets"), setup, angles, x, v))
    info = {"worker": worker_label(distributed.get_worker().name), "solve_s": solve_s, "clock": clock,
            "targets_s": time.perf_counter() - t0, "env": environment(spec["fft"], spec["backend"])}
    return result, info


@functools.cache  # per process: probing a backend imports its framework
def environment(fft: str, backend: str | None = None) -> dict:
    """What a batch's bytes depend on besides the spec (compared between client and workers)."""
    import scipy

    env = {"swishbench": __version__, "numpy": np.__version__, "scipy": scipy.__version__,  # the maps' DCTs
           "fft": fft_backend_name(fft).split(" (")[0]}
    if backend is not None:
        from swishbench.backends.registry import probe

        env["backend_version"] = probe(backend).version
    return env


def spec_key(spec: dict) -> tuple:
    return spec["asset_hash"], spec["backend"], spec["device"], spec.get("precision", "float64")


def task_spec(job: BakeJob) -> dict:
    """Everything a worker needs to rebuild the asset and its solver (JSON-safe)."""
    bake = job.cfg.bake
    return {"config_json": job.cfg.model_dump_json(), "asset": job.asset, "asset_hash": job.asset_hash,
            "backend": bake.backend, "device": bake.device, "precision": bake.precision,
            "fft": job.cfg.normal_map.fft}


def worker_label(name) -> str:
    """'w0' for a local cluster's worker 0, the name (often an address) otherwise."""
    return f"w{name}" if isinstance(name, int) or str(name).isdigit() else str(name)


class PinGPU(distributed.NannyPlugin):
    """Gives each nanny of a local cluster its own GPU before it starts its worker process."""

    name = "swishbench-pin-gpu"

    def __init__(self, gpus: list[str]):
        self.gpus = gpus

    def setup(self, nanny):
        # Set before the worker process starts (and kept when the nanny restarts it), so the
        # framework sees only this GPU and device "cuda" is that GPU.
        nanny.env["CUDA_VISIBLE_DEVICES"] = self.gpus[int(nanny.name)]


class IgnoreSigint(distributed.WorkerPlugin):
    """A local cluster's workers leave Ctrl-C to the client, which cancels the bake's tasks
    and closes the cluster; otherwise the terminal's SIGINT kills them mid-task, noisily."""

    name = "swishbench-ignore-sigint"

    def setup(self, worker):
        if threading.current_thread() is threading.main_thread():  # only there may a handler be set
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def visible_gpus() -> list[str] | None:
    listed = os.environ.get("CUDA_VISIBLE_DEVICES")
    return [g.strip() for g in listed.split(",") if g.strip()] if listed else None


# ----------------------------------------------------------------------------- client side
class DaskExecutor:
    """Bakes on a Dask cluster: ``scheduler`` (an address), or a LocalCluster on loopback."""

    concurrent_assets = True

    def __init__(self, scheduler: str | None = None, workers: int | None = None, threads_per_worker: int | None = None,
                 connect_timeout: float = CONNECT_TIMEOUT_S, retries: int = RETRIES, device: str = "cpu"):
        if scheduler and (workers is not None or threads_per_worker is not None):
            raise ExecutorError(f"--workers, --threads-per-worker: the cluster at {scheduler} has its own "
                                "workers; these options shape a local cluster and go without --scheduler")
        if (workers is not None and workers < 1) or (threads_per_worker or 1) < 1 or connect_timeout <= 0:
            raise ExecutorError("--workers and --threads-per-worker must be >= 1, --connect-timeout > 0")
        # Two task threads: one batch's targets run while the worker's solver thread takes the next.
        self.scheduler, self.threads, self.timeout = scheduler, threads_per_worker or 2, connect_timeout
        self.retries, self.device = retries, device
        self.workers = workers or self.default_workers(device)
        self.cluster = self.client = None
        self._saved_env: dict[str, str | None] = {}
        self.name = "dask"

    @staticmethod
    def default_workers(device: str) -> int:
        """One worker per GPU listed in CUDA_VISIBLE_DEVICES (else 1), or per usable core."""
        if device == "cuda":
            return len(visible_gpus() or ["0"])
        return target_workers()

    # ------------------------------------------------------------------ cluster
    def __enter__(self):
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _start(self) -> None:
        if self.scheduler:
            self.client = self._connect(self.scheduler)
        else:
            self._start_local_cluster()
        n = len(self.client.nthreads())
        where = f"at {self.scheduler}" if self.scheduler else "(LocalCluster)"
        self.name = f"dask, {n} worker{'s' * (n != 1)} {where}"

    def _connect(self, address: str):
        try:  # checked first: a Client made from a malformed address fails noisily on its way out
            get_address_host_port(address)
        except ValueError as e:
            raise ExecutorError(f"--scheduler {address}: not a scheduler address, e.g. tcp://host:8786 ({e})") from None
        try:
            client = distributed.Client(address, timeout=self.timeout, set_as_default=False)
        except (OSError, TimeoutError) as e:
            raise ExecutorError(f"--scheduler {address}: no Dask scheduler answered within "
                                f"{self.timeout:g} s ({type(e).__name__}: {e})") from None
        try:
            client.wait_for_workers(1, timeout=WORKER_TIMEOUT_S)
        except TimeoutError:
            client.close()
            raise ExecutorError(f"--scheduler {address}: the scheduler has no worker after "
                                f"{WORKER_TIMEOUT_S:g} s; start some with `dask worker {address}`") from None
        return client

    def _start_local_cluster(self) -> None:
        env = self._worker_environment()
        # The nannies (in this process) also write it into our own environment before they
        # spawn; it is put back once they are up (and at close(), after restarts), so that
        # numba or OpenMP started later in this process get this process's settings.
        self._saved_env = {var: os.environ.get(var) for var in env}
        with dask.config.set({"distributed.nanny.pre-spawn-environ": env}):  # read as each nanny starts
            # Loopback only, no dashboard: nothing of the bake listens beyond this machine.
            self.cluster = distributed.LocalCluster(
                n_workers=0, threads_per_worker=self.threads, processes=True, host="127.0.0.1",
                dashboard_address=None, memory_limit=max(1, MEMORY_LIMIT // self.workers),
                scheduler_kwargs={"dashboard_address": ":0"})  # its health endpoint: any free port, not 8787
            self.client = distributed.Client(self.cluster, timeout=self.timeout, set_as_default=False)
            if self.device == "cuda":
                self.client.register_plugin(PinGPU(self._gpus()))  # before the workers start: they inherit it
            self.client.register_plugin(IgnoreSigint())
            self.cluster.scale(self.workers)
            try:
                self.client.wait_for_workers(self.workers, timeout=WORKER_TIMEOUT_S)
            except TimeoutError:
                raise ExecutorError(f"--workers {self.workers}: the local cluster's workers did not start "
                                    f"within {WORKER_TIMEOUT_S:g} s (see the log above)") from None
        self._restore_environment()

    def _worker_environment(self) -> dict[str, str]:
        """Set in each local worker before it starts, in place of Dask's pre-spawn defaults.

        Dask gives a worker 1 OpenMP/BLAS thread (it expects one core per task); a bake
        worker's solver (numba on OpenMP) and targets get its share of the cores, so one
        worker bakes as fast as a local bake and N workers do not oversubscribe. Dask's
        MALLOC_TRIM_THRESHOLD_ is left out: it turns off glibc's adaptive mmap threshold,
        so the solver's per-frame temporaries (MBs) go through mmap/munmap, and the solve
        took about 10 % longer (quick.toml, 2 cores).
        """
        share = str(max(1, target_workers() // self.workers))
        env = {var: share for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
        env["NUMBA_NUM_THREADS"] = os.environ.get("NUMBA_NUM_THREADS", share)
        return env

    def _gpus(self) -> list[str]:
        gpus = visible_gpus() or [str(i) for i in range(self.workers)]
        if self.workers > len(gpus):
            raise ExecutorError(f"--workers {self.workers} with device cuda: CUDA_VISIBLE_DEVICES lists "
                                f"{len(gpus)} GPU(s); a GPU worker needs a GPU of its own")
        return gpus

    def close(self) -> None:
        for part in (self.client, self.cluster):
            if part is not None:
                part.close()
        self.client = self.cluster = None
        self._restore_environment()
        self._saved_env = {}

    def _restore_environment(self) -> None:
        for var, value in self._saved_env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value

    # ------------------------------------------------------------------ baking
    def bake(self, jobs: list[BakeJob]) -> None:
        """Submit every missing batch of every job, commit each result as it arrives."""
        if self.client is None:
            raise ExecutorError("the dask executor is not started; use it as `with make_executor('dask') as ex:`")
        pending, owner = self._submit(jobs)
        expected = {job.asset: environment(job.cfg.normal_map.fft) for job in jobs}
        try:
            for future in distributed.as_completed(list(pending.values()), loop=self.client.loop):
                job, index = owner[future.key]
                result, info = self._result(future, job, index)
                _check_environment(job, info, expected[job.asset])
                job.timing["solver_s"] += info["solve_s"]
                job.timing["targets_s"] += info["targets_s"]
                for name, seconds in info["clock"].items():
                    job.timing[name] = job.timing.get(name, 0.0) + seconds
                job.commit(index, result, worker=info["worker"])
                del pending[future.key]  # frees the result on its worker
        finally:
            if pending and self.client is not None:  # interrupted or failed: stop the cluster's work on this bake
                self.client.cancel(list(pending.values()))

    def _submit(self, jobs: list[BakeJob]) -> tuple[dict, dict]:
        """One task per missing batch, all jobs at once: {key: future}, {key: (job, batch index)}."""
        token = uuid.uuid4().hex[:8]  # fresh keys: never a result kept from another bake
        pending, owner = {}, {}
        for job in jobs:
            spec = task_spec(job)
            for index in job.missing:
                lo, hi = job.batches[index]
                future = self.client.submit(bake_batch, spec, index, lo, hi, job.poses.angles[lo:hi],
                                            key=f"swishbench-bake-{job.asset}-{token}-{index:06d}",
                                            retries=self.retries)
                pending[future.key], owner[future.key] = future, (job, index)
        return pending, owner

    def _result(self, future, job: BakeJob, index: int):
        where = f"{job.asset} batch {index} (poses {job.batches[index][0]}..{job.batches[index][1] - 1})"
        try:
            return future.result()
        except distributed.KilledWorker as e:
            raise ExecutorError(f"{where}: Dask gave up after the workers running it died repeatedly ({e}); "
                                "the committed batches are kept: re-run with --resume") from None
        except distributed.CancelledError as e:
            raise ExecutorError(f"{where}: cancelled by the cluster (scheduler restarted or lost?): {e}; "
                                "the committed batches are kept: re-run with --resume") from None
        except SwishbenchError as e:  # e.g. the spec's backend is missing on a worker: say which batch
            raise ExecutorError(f"{where}, on a Dask worker: {e}") from None


def _check_environment(job: BakeJob, info: dict, expected: dict) -> None:
    """A worker with other versions would bake other bytes: an error, never a mixed file."""
    env = info["env"]
    for key, value in expected.items():
        if env.get(key) != value:
            raise ExecutorError(f"worker {info['worker']}: {key} is {env.get(key)!r}, this client has {value!r}; "
                                f"{job.asset} would not match a local bake; install the same versions on the workers")
    version = env["backend_version"]
    if job.backend_version and version != job.backend_version:
        raise ExecutorError(f"worker {info['worker']}: {job.cfg.bake.backend} {version}, another worker ran "
                            f"{job.backend_version}; {job.asset} would mix solver versions")
    job.backend_version = version
