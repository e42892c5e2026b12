"""Executors by name, for the command line: the job (:mod:`.job`) knows only the executor
protocol (``LocalExecutor`` is its default); each executor module knows the job."""

from __future__ import annotations

from swishbench.errors import ExecutorError, SwishbenchError
from swishbench.pipeline.bake.job import LocalExecutor


def make_executor(kind: str = "local", **options):
    """``local`` (this process) or ``dask`` (a Dask cluster; options as ``DaskExecutor``)."""
    if kind == "local":
        if options:
            raise SwishbenchError(f"--executor local: {', '.join(sorted(options))} apply only to --executor dask")
        return LocalExecutor()
    if kind == "dask":
        try:
            from swishbench.pipeline.bake.dask_executor import DaskExecutor
        except ImportError as e:
            if e.name not in ("dask", "distributed"):
                raise
            raise ExecutorError('--executor dask needs Dask distributed, which is not installed: '
                                'pip install "swishbench[dask]"') from None
        return DaskExecutor(**options)
    raise SwishbenchError(f"--executor: '{kind}' is not an executor; choose local or dask")
