"""Registry, capabilities, plugin path, and a missing framework shown as unavailable."""

import subprocess
import sys

import numpy as np
import pytest

from swishbench.backends import get_backend
from swishbench.backends.base import CapabilityError
from swishbench.backends.registry import probe
from swishbench.errors import SwishbenchError
from swishbench.testing import random_model


def test_unknown_backend_names_the_known_ones():
    with pytest.raises(SwishbenchError, match="unknown backend 'nope'; known backends: .*numba.*numpy"):
        probe("nope")


def test_capability_errors_name_backend_stage_and_capability():
    model = random_model("tiny")
    with pytest.raises(CapabilityError, match="backend 'numpy', stage 'inference': dtype 'float16' is not supported; supported dtypes: float64"):
        get_backend("numpy").runtime(model, "cpu", "float16", 2)
    with pytest.raises(CapabilityError, match="backend 'numpy', stage 'inference': device 'cuda' is not available"):
        get_backend("numpy").runtime(model, "cuda", "float64", 2)


def test_example_plugin_is_found_through_its_entry_point():
    info = probe("example")
    if not info.available and "No module named 'swishbench_example'" in info.reason:
        pytest.skip("example plugin not installed (pip install -e plugins/swishbench-example)")
    assert info.available and info.target == "swishbench_example:ExampleBackend"


@pytest.mark.parametrize("framework, backend", [("torch", "torch"), ("warp", "warp"), ("numba", "numba")])
def test_missing_framework_is_listed_unavailable_with_reason(framework, backend):
    code = (
        f"import sys; sys.modules[{framework!r}] = None\n"
        "from swishbench.backends.registry import probe, list_backends\n"
        f"info = probe({backend!r})\n"
        "assert not info.available, info\n"
        f"assert 'import of {framework} halted' in info.reason, info.reason\n"
        "names = [b.name for b in list_backends()]\n"
        "assert 'numpy' in names\n"
        "from swishbench.cli import main\n"
        "sys.argv = ['swishbench', 'backends']\n"
        "main()\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={"COLUMNS": "250", "PATH": ""})
    assert result.returncode == 0, result.stderr
    assert backend in result.stdout and "no" in result.stdout


def test_runtime_records_allocations_by_name():
    model = random_model("tiny")
    rt = get_backend("numpy").runtime(model, "cpu", "float64", 93)
    names = {a.name: a for a in rt.allocations.entries}
    out = names["Normal output (per player)"]
    h, w = model.map_shape
    assert out.count == 93 and out.single_bytes == h * w * 2 * 8
    offsets = names["Vertex offsets (per player)"]
    assert offsets.count == 93 and offsets.single_bytes == len(model.rest) * 3 * 8
    assert names["Normal map DB (VQ codebook + indices)"].total_bytes == model.vq_codebook.nbytes + model.vq_indices.nbytes


def test_a_plugin_named_like_a_built_in_is_ignored_with_a_warning(monkeypatch):
    from importlib.metadata import EntryPoint

    from swishbench.backends import registry

    fake = [EntryPoint("numba", "somepkg.fast:NumbaClone", registry.ENTRY_POINT_GROUP),
            EntryPoint("fresh", "somepkg.fresh:Fresh", registry.ENTRY_POINT_GROUP)]
    monkeypatch.setattr(registry, "entry_points", lambda group: fake)
    with pytest.warns(registry.PluginNameWarning, match="'numba' is a built-in backend"):
        targets = registry._targets()
    assert targets["numba"] == registry.BUILTIN["numba"] and targets["fresh"] == "somepkg.fresh:Fresh"


@pytest.mark.parametrize("name", ["numpy", "numba", "torch", "warp"])
def test_every_backend_checks_drama_options_and_rotations_the_same_way(name):
    """One contract (backends.base.Runtime): a bad drama factor and a wrong player count
    are a PoseError, an unknown option names the known ones -- on every built-in backend."""
    from swishbench.errors import PoseError
    from swishbench.testing import random_rotations

    pytest.importorskip({"numpy": "numpy", "numba": "numba", "torch": "torch", "warp": "warp"}[name])
    backend = get_backend(name)
    dtype = "float64" if name == "numpy" else "float32"
    model = random_model("tiny", seed=8)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(PoseError, match="drama factor must be finite and >= 0"):
            backend.runtime(model, "cpu", dtype, 3, drama=bad)
    with pytest.raises(SwishbenchError, match=rf"{name} runtime: unknown option\(s\) bogus; known options: "):
        backend.runtime(model, "cpu", dtype, 3, options={"bogus": 1})
    rt = backend.runtime(model, "cpu", dtype, 3)
    with pytest.raises(PoseError, match="rotations are for 2 players, the runtime has 3"):
        rt.set_rotations(random_rotations(2, np.random.default_rng(0)))
    rt.set_rotations(random_rotations(3, np.random.default_rng(1)))
    rt.inference()
    assert rt.read("weights").dtype == np.float64 and rt.read("rotations").dtype == np.float64  # one dtype everywhere


def test_the_template_runtime_requires_every_stage_the_layout_runs():
    """Backend.runtime() (the template): a backend that implements only inference can
    build a runtime whose layout runs only inference, and is refused, naming the stage,
    for one that deforms too."""
    from swishbench.backends.base import Layout
    from swishbench.backends.numpy_backend import NumpyBackend

    class InferenceOnly(NumpyBackend):
        name = "inference-only"
        stages = ("inference",)

    model = random_model("tiny", seed=9)
    backend = InferenceOnly()
    rt = backend.runtime(model, "cpu", players=2, layout=Layout(2, 2, 2, stages=("inference",)))
    assert rt.layout.stages == ("inference",) and rt.dtype == "float64"  # the backend's default dtype
    with pytest.raises(CapabilityError, match="backend 'inference-only' has no stage 'deform'"):
        backend.runtime(model, "cpu", players=2)
    with pytest.raises(CapabilityError, match="dtype 'float32' is not supported"):
        backend.runtime(model, "cpu", "float32", players=2, layout=Layout(2, 2, 2, stages=("inference",)))


@pytest.mark.parametrize("name", ["numpy", "numba", "torch", "warp"])
def test_every_backend_stores_the_references_rotations_and_refuses_bad_ones_keeping_the_last(name):
    """set_rotations on every built-in backend (GPU runtimes check on the host in one
    compiled call where numba is installed): the stored rotations are the reference's
    validate_rotations cast to the runtime's dtype, for unit, near-unit, negative-w and
    exactly-180-degree quaternions, at 1, 93 and 1024 players; a non-finite or non-unit
    one is a PoseError naming player and joint, and the previous frame's rotations stay."""
    from swishbench.errors import PoseError
    from swishbench.kernels import numpy_runtime as ref
    from swishbench.testing import random_rotations

    pytest.importorskip({"numpy": "numpy", "numba": "numba", "torch": "torch", "warp": "warp"}[name])
    backend = get_backend(name)
    dtype = np.float64 if name == "numpy" else np.float32
    model = random_model("tiny", seed=9)
    for players in (1, 93, 1024):
        rng = np.random.default_rng(players)
        rt = backend.runtime(model, "cpu", np.dtype(dtype).name, players)
        rt.poison()
        for case in ("unit", "near", "negative_w", "w_zero"):
            q = random_rotations(players, rng)
            if case == "near":
                q *= 1.0 + rng.uniform(-9e-4, 9e-4, q.shape[:2])[..., None]
            if case == "negative_w":
                q[::2] *= -1.0
            if case == "w_zero":
                q[-1, 2] = [0.0, 0.0, -0.6, 0.8]
            rt.set_rotations(q)
            want = ref.validate_rotations(q).astype(dtype).astype(np.float64)
            np.testing.assert_array_equal(rt.read("rotations"), want, err_msg=f"{name} P={players} {case}")
        if name in ("torch", "warp"):  # the GPU runtimes took the compiled check
            assert rt._checked.shape == (players, 4, 4)
        for bad, message in ((np.nan, "rotation is not finite"), (1.1, "quaternion norm 1.1 is not 1")):
            broken = random_rotations(players, rng)
            broken[players - 1, 1] = [bad, 0.0, 0.0, 0.0]
            with pytest.raises(PoseError, match=rf"player {players - 1}, joint \w+: {message}"):
                rt.set_rotations(broken)
            np.testing.assert_array_equal(rt.read("rotations"), want)  # the last good frame stays
