"""torch backend: cloth step against numpy, compile against eager, capabilities, buffers."""

import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from swishbench.backends import get_backend  # noqa: E402
from swishbench.backends.base import ALLOCATION_NAMES, CapabilityError  # noqa: E402
from swishbench.config import SolverConfig  # noqa: E402
from swishbench.errors import SwishbenchError  # noqa: E402
from swishbench.kernels import numpy_runtime as ref  # noqa: E402
from swishbench.pipeline.bake.cloth import build_cloth_model  # noqa: E402
from swishbench.testing import (  # noqa: E402  # noqa: E402
    TOLERANCES,
    check_stage,
    conformance_params,
    random_model,
    random_rotations,
    random_textures,
)
from swishbench.testing.solver import sheet, static_kinematics  # noqa: E402

# Same stated bound as numba: the torch substep mirrors the reference op for op; the only
# measured difference is torch's vectorised CPU sqrt (1 ulp), ~1e-15 m after 20 frames.
TORCH_TOL_M = 1e-6


def test_backend_module_imports_no_torch():
    code = ("import sys, swishbench.backends.torch_backend as tb\n"
            "assert 'torch' not in sys.modules, 'torch imported at module level'\n"
            "from swishbench.backends import get_backend\n"
            "b = get_backend('torch')\n"
            "assert 'cpu' in b.devices()\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_torch_cloth_pose_independent_of_batch():
    sim, colliders = sheet(6)
    model = build_cloth_model(sim, colliders, SolverConfig(substeps=2))
    x0 = np.repeat(model.rest[None], 3, axis=0) + np.random.default_rng(1).normal(0, 1e-3, (3, model.n_particles, 3))
    solver = get_backend("torch").cloth_solver(model)
    x, v = x0.copy(), np.zeros_like(x0)
    solver.frame(x, v, static_kinematics(model, 3), 2.0)
    x1, v1 = x0[1:2].copy(), np.zeros_like(x0[1:2])
    solver.frame(x1, v1, static_kinematics(model, 1), 2.0)
    assert np.array_equal(x[1:2], x1)


def _frame_outputs(model, players, options, frames=1, dtype="float32"):
    rng = np.random.default_rng(5)
    rot = random_rotations(players, rng)
    tex = random_textures(players, model, rng)
    rt = get_backend("torch").runtime(model, "cpu", dtype, players, drama=1.3, decay=0.25, options=options)
    rt.set_rotations(rot)
    rt.write("textures", tex)
    for _ in range(frames):
        rt.frame()
    rt.synchronize()
    return rt, {k: rt.read(k) for k in rt.OUTPUTS}, rot, tex


def test_compile_matches_eager():
    model = random_model("tiny", seed=11)
    _, eager, rot, tex = _frame_outputs(model, 8, {}, frames=2)
    rt, compiled, _, _ = _frame_outputs(model, 8, {"compile": True}, frames=2)
    tol = TOLERANCES["float32"]
    wscale = np.abs(eager["weights"]).max()
    assert np.abs(compiled["weights"] - eager["weights"]).max() <= tol["weights"] * wscale
    assert np.abs(compiled["positions"] - eager["positions"]).max() <= tol["positions"]
    assert np.abs(compiled["normals"] - eager["normals"]).max() <= tol["normals"]
    assert np.array_equal(compiled["index"], eager["index"])
    assert np.abs(compiled["textures"] - eager["textures"]).max() <= 2 * tol["textures"]
    assert rt.compile_seconds() > 0.0
    if rt.compile_errors:  # results matched through the eager fallback
        pytest.skip(f"torch.compile failed on this machine: {rt.compile_errors}")


def test_frames_blend_textures_in_place():
    """Two frames apply the temporal filter twice (the textures buffer is state)."""
    model = random_model("tiny", seed=2)
    _, out, rot, tex = _frame_outputs(model, 5, {}, frames=2)
    idx = ref.select(ref.inference(rot, model, 1.3), model.db_keys)
    want = ref.unpack(idx, model, ref.unpack(idx, model, tex, 0.25), 0.25)
    assert np.abs(out["textures"] - want).max() <= TOLERANCES["float32"]["textures"] * 2


def test_capability_errors():
    backend = get_backend("torch")
    model = random_model("tiny")
    with pytest.raises(CapabilityError) as e:
        backend.runtime(model, "cpu", "float64", 2)
    assert "torch" in str(e.value) and "inference" in str(e.value) and "float64" in str(e.value)
    if not torch.cuda.is_available():
        with pytest.raises(CapabilityError) as e:
            backend.runtime(model, "cuda", "float32", 2)
        assert "torch" in str(e.value) and "cuda" in str(e.value)
        sim, colliders = sheet(4)
        with pytest.raises(CapabilityError, match="cuda"):
            backend.cloth_solver(build_cloth_model(sim, colliders, SolverConfig()), "cuda")
    with pytest.raises(SwishbenchError, match="unknown option"):
        backend.runtime(model, "cpu", "float32", 2, options={"cuda_grpah": False})
    # cuda_graph is "where applicable": ignored on cpu (one options dict serves every runtime)
    assert not backend.runtime(model, "cpu", "float32", 2, options={"cuda_graph": True}).use_graph


def test_buffers_allocations_and_io():
    model = random_model("tiny")
    p = 3
    rt = get_backend("torch").runtime(model, "cpu", "float16", p)
    n = len(model.rest)
    h, w = model.map_shape
    shapes = {"rotations": (p, 4, 4), "weights": (p, model.components), "offsets": (p, n, 3),
              "positions": (p, n, 3), "normals": (p, n, 3), "index": (p,), "textures": (p, h, w, 2)}
    for name, shape in shapes.items():
        value = rt.read(name)
        assert value.shape == shape
        assert value.dtype == (np.int64 if name == "index" else np.float64)
        assert tuple(rt.buffers[name].shape) == shape
    names = {a.name for a in rt.allocations.entries}
    # graph pool: CUDA only; the dynamics state and model: a layout with dynamic players only
    assert {ALLOCATION_NAMES[k] for k in ALLOCATION_NAMES if k not in ("graph", "state", "dynamics")} <= names
    per_player = {a.name: a for a in rt.allocations.entries}
    assert per_player[ALLOCATION_NAMES["textures"]].total_bytes == p * h * w * 2 * 2  # float16
    assert per_player[ALLOCATION_NAMES["index"]].total_bytes == p * 8
    assert per_player[ALLOCATION_NAMES["textures"]].count == p
    rt.poison()
    assert np.isnan(rt.read("weights")).all() and (rt.read("index") == -1).all()
    rt.write("index", np.arange(p))
    assert np.array_equal(rt.read("index"), np.arange(p))
    with pytest.raises(SwishbenchError, match="shape"):
        rt.write("weights", np.zeros((p + 1, model.components)))
    with pytest.raises(SwishbenchError):
        rt.set_rotations(np.full((p, 4, 4), np.nan))
    t = rt.timer()
    t.start()
    assert t.stop() >= 0.0


def test_deform_float32_option_is_accurate_in_float16():
    """The mixed-precision option (deform in float32, stored in float16) meets the float16
    normals tolerance on the 4k mesh, where plain float16 cannot (see TorchBackend.xfail)."""
    from swishbench.testing.conformance import DRAMA

    model = random_model("4k", seed=4)
    rng = np.random.default_rng(4)
    rot = random_rotations(2, rng)
    weights = ref.inference(rot, model, DRAMA)
    pos, nrm = ref.deform(weights, rot, model)
    rt = get_backend("torch").runtime(model, "cpu", "float16", 2, options={"deform_float32": True})
    rt.set_rotations(rot)
    rt.write("weights", weights)
    rt.deform()
    assert np.abs(rt.read("positions") - pos).max() <= TOLERANCES["float16"]["positions"]
    assert np.abs(rt.read("normals") - nrm).max() <= TOLERANCES["float16"]["normals"]


@pytest.mark.parametrize("case", conformance_params("torch", sizes=((1, "tiny"), (93, "tiny"))))
def test_torch_conformance_small(case):
    check_stage(case)


def test_the_cuda_timer_flushes_four_times_the_l2():
    """TorchCudaEventTimer's cold-cache flush: the one rule of every GPU timer
    (base.gpu_flush_bytes), four times the device's L2 from torch's properties."""
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    from swishbench.backends.torch_backend import TorchCudaEventTimer

    rt = get_backend("torch").runtime(random_model("tiny", seed=5), "cuda", "float32", 2)
    timer = rt.timer("deform")
    assert isinstance(timer, TorchCudaEventTimer)
    timer.flush()
    l2 = torch.cuda.get_device_properties(rt.torch_device).L2_cache_size
    assert l2 > 0 and timer._flush_buffers[str(rt.torch_device)].numel() == 4 * l2


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_eager_cpu_stages_in_player_blocks_match_the_reference(monkeypatch, dtype):
    """On the CPU the eager deform and unpack run a workspace's block of players at a time
    (16384 players at once would hold ~3 GB of temporaries): with a block of 40, 93 and 1024
    players run in uneven blocks (the last one shorter: the workspace's views reshaped, the
    face-normal padding row zeroed again), every stage and the frame against the reference,
    the partial layouts too; the workspace recorded is one block's."""
    from swishbench.kernels import torch_runtime as kern

    monkeypatch.setattr(kern, "CPU_BLOCK", 40)
    cases = [c for c in (p.values[0] for p in conformance_params("torch", devices=("cpu",)))
             if c.dtype == dtype and c.players > 40
             and c.stage in ("deform", "unpack", "frame") and not c.options]
    assert {c.players for c in cases} == {93, 1024} and any(c.layout for c in cases)
    for case in cases:
        check_stage(case)
    def workspace_bytes():
        rt = get_backend("torch").runtime(random_model("tiny", seed=1), "cpu", dtype, 93)
        return sum(a.total_bytes for a in rt.allocations.entries if a.name == ALLOCATION_NAMES["workspace"])

    blocked = workspace_bytes()
    monkeypatch.setattr(kern, "CPU_BLOCK", 1024)
    whole = workspace_bytes()
    assert 0 < blocked and abs(blocked / whole - 40 / 93) < 0.05, (blocked, whole)
