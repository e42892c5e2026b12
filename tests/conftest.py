"""Shared fixtures: a tiny asset config and its bakes (seconds each)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from swishbench.config import parse_config
from swishbench.pipeline.bake.job import bake_asset

DATA = Path(__file__).parent / "data"
TINY = DATA / "tiny.toml"


def tiny_config(**overrides):
    """The tiny test config with tables updated from ``overrides`` ({table: {key: value}})."""
    data = tomllib.loads(TINY.read_text())
    for table, values in overrides.items():
        data.setdefault(table, {}).update(values)
    return parse_config(data, TINY)


@pytest.fixture(scope="session")
def tiny_bake(tmp_path_factory):
    """The tiny default_body asset baked with numba: (config, path)."""
    cfg = tiny_config()
    out = tmp_path_factory.mktemp("tiny_bake")
    report = bake_asset(cfg, "default_body", out)
    return cfg, report.path


def benchmark_module(name: str):
    """benchmarks/<name>.py imported as a module (its main(argv) runs it in the test)."""
    import importlib.util

    script = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
