"""Registry, capabilities, plugin path, and a missing framework shown as unavailable."""

import subprocess
import sys
from pathlib import Path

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


# ----------------------------------------------------------------------------- overrides
# A runtime that subclasses a built-in one and overrides a stage method must be timed as
# itself: every path a harness times (stage_sequence's steps, frame) runs the override.
OVERRIDE_CONFIGS = {  # (players, options): each fast path of the backend's CPU runtime
    "numba": [(1, {}),  # the one-call frame (numba_runtime.frame_serial)
              (93, {"serial": False}),  # parallel kernels
              (32, {"lanes": True, "threads": 1})],  # SIMD-lane kernels in a pool of option threads
    "torch": [(3, {})],
    "warp": [(3, {}), (3, {"fused": True})],
}


def _counting_backend(name: str, stage: str, calls: list):
    """Backend ``name`` whose runtime class is a subclass overriding ``stage`` (the
    parent's stage, then a count in ``calls``), as a plugin would write it."""
    base = get_backend(name)

    def override(self):
        getattr(super(counting, self), stage)()
        calls.append(stage)

    counting = type(f"Counting{stage.title()}Runtime", (base.runtime_class,), {stage: override})
    return type(f"Counting{stage.title()}Backend", (type(base),), {"runtime_class": counting})()


@pytest.mark.parametrize("stage", ["inference", "deform", "select", "unpack"])
@pytest.mark.parametrize("name", ["numba", "torch", "warp"])
def test_an_overridden_stage_method_runs_in_every_timed_path(name, stage):
    """Each step of stage_sequence() calls the override once where it is that stage and
    never elsewhere, frame() calls it once, and the frame writes the parent runtime's bits."""
    from swishbench.testing import random_rotations, random_textures

    pytest.importorskip(name)
    model = random_model("tiny", seed=10)
    calls: list = []
    backend, plain = _counting_backend(name, stage, calls), get_backend(name)
    for players, options in OVERRIDE_CONFIGS[name]:
        rng = np.random.default_rng(players)
        rotations, textures = random_rotations(players, rng), random_textures(players, model, rng)
        rt = backend.runtime(model, "cpu", "float32", players, options=options)
        assert type(rt).stage_overrides() == (stage,)
        assert calls == [], "construction (warm-up on dummy players) must not run the stage on the real buffers"
        rt.set_rotations(rotations)
        rt.write("textures", textures)
        for step, run in rt.stage_sequence():
            calls.clear()
            run()
            assert calls == ([stage] if step == stage else []), f"{name} P={players} {options}: step {step}"
        calls.clear()
        rt.poison()
        rt.set_rotations(rotations)
        rt.write("textures", textures)
        rt.frame()
        assert calls == [stage], f"{name} P={players} {options}: frame() ran the override {len(calls)} times"
        ref_rt = plain.runtime(model, "cpu", "float32", players, options=options)
        ref_rt.poison()
        ref_rt.set_rotations(rotations)
        ref_rt.write("textures", textures)
        ref_rt.frame()
        for out in ref_rt.OUTPUTS:
            np.testing.assert_array_equal(rt.read(out), ref_rt.read(out), err_msg=f"{name} P={players} {out}")
        calls.clear()


def test_a_runtime_that_overrides_nothing_keeps_numbas_pre_bound_steps():
    """No override: stage_sequence() hands out the pre-bound kernel calls themselves and a
    small full batch keeps its one-call frame (the fast paths, unchanged)."""
    pytest.importorskip("numba")
    from swishbench.backends.numba_backend import NumbaRuntime

    assert NumbaRuntime.stage_overrides() == ()
    rt = get_backend("numba").runtime(random_model("tiny", seed=11), "cpu", "float32", 1)
    assert rt._frame_args is not None
    assert all(run is rt._stage_calls[s] for s, run in rt.stage_sequence())
    calls: list = []
    sub = _counting_backend("numba", "deform", calls).runtime(random_model("tiny", seed=11), "cpu", "float32", 1)
    steps = dict(sub.stage_sequence())
    assert all(steps[s] is sub._stage_calls[s] for s in ("inference", "select", "unpack"))  # the others stay fast


def test_a_runtime_must_implement_each_stage_or_run():
    """The stage methods' default dispatches to _run(stage); a runtime with neither is
    refused at construction, naming the class and the stage."""
    from swishbench.backends.base import Runtime
    from swishbench.backends.numpy_backend import NumpyRuntime

    class NoUnpack(NumpyRuntime):
        unpack = Runtime.unpack  # the default, which needs a _run NumpyRuntime does not have

    with pytest.raises(TypeError, match=r"NoUnpack implements neither unpack\(\) nor _run\(stage\)"):
        NoUnpack(get_backend("numpy"), random_model("tiny", seed=12), "cpu", "float64", 2)


SUBCLASS_PLUGIN = "subclass-example"


def _subclass_plugin():
    """The subclass example plugin's backend, or a skip saying how to install it."""
    try:
        info = probe(SUBCLASS_PLUGIN)
    except SwishbenchError:
        info = None
    if info is None or (not info.available and "No module named 'swishbench_subclass_example'" in info.reason):
        pytest.skip("subclass example plugin not installed "
                    "(pip install -e plugins/swishbench-subclass-example)")
    assert info.available, info.reason
    return get_backend(SUBCLASS_PLUGIN)


@pytest.mark.parametrize("players", [1, 93])
def test_the_subclass_plugins_deform_is_what_its_steps_and_frame_run(players):
    """The plugin (plugins/swishbench-subclass-example: numba's runtime, deform overridden)
    is found by its entry point, and its override runs through each timed path."""
    from swishbench.testing import random_rotations

    backend = _subclass_plugin()
    assert probe(SUBCLASS_PLUGIN).target == "swishbench_subclass_example:SubclassBackend"
    rt = backend.runtime(random_model("tiny", seed=13), "cpu", "float32", players)
    rt.set_rotations(random_rotations(players, np.random.default_rng(3)))
    assert rt.deform_calls == 0
    steps = dict(rt.stage_sequence())
    steps["deform"]()
    assert rt.deform_calls == 1, "stage_sequence()'s deform step bypassed the override"
    for s in ("inference", "select", "unpack"):
        steps[s]()
    assert rt.deform_calls == 1
    rt.frame()
    assert rt.deform_calls == 2, "frame() bypassed the override"


def test_the_harness_times_the_subclass_plugins_slower_deform():
    """Through the harness's own column steps (measure/columns.py: warm-up, calibration,
    timed rounds), a deform that sleeps 2 ms a call measures >= 2 ms a call, as does the
    frame; the step callables ran the override."""
    from swishbench.harness.measure.columns import (
        prepare_columns,
        run_rounds,
        step_stats,
    )
    from swishbench.harness.scene.players import asset_players, stage_players
    from swishbench.harness.scene.spec import parse_scene
    from swishbench.testing import random_rotations

    _subclass_plugin()
    sleep_ms = 2.0
    scene = parse_scene({
        "scene": {"assets_config": str(Path(__file__).parent / "data" / "tiny.toml")},
        "players": [{"asset": "default_body", "features": "full", "count": 4}],
        "backends": [{"placement": f"{SUBCLASS_PLUGIN}:cpu", "precision": "float32",
                      "options": {SUBCLASS_PLUGIN: {"deform_sleep_ms": sleep_ms}}}],
        "measure": {"warmup": 1, "rounds": 1, "min_time_s": 0.01, "min_reps": 3, "max_reps": 5},
    })
    players = asset_players(scene)
    rng = np.random.default_rng(4)
    models = {"default_body": random_model("tiny", seed=14)}
    pools = {"default_body": [random_rotations(4, rng) for _ in range(4)]}
    (col,) = prepare_columns(scene.backends, scene, players, models, pools)
    rt = col.first
    warmed = rt.deform_calls
    assert warmed > 0, "the harness's warm-up never ran the override"
    run_rounds([col], scene)
    assert rt.deform_calls > warmed
    rows = {r["stage"]: r for r in step_stats(col, stage_players(players), 4)}
    for step in ("deform", "frame"):
        samples = rows[step]["samples_us"]["device"]
        assert min(samples) >= 1e3 * sleep_ms, f"{step}: samples {samples} us, but each call sleeps {sleep_ms} ms"
