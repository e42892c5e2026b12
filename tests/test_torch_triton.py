"""The torch backend's Triton kernels (option ``triton``, kernels/triton_runtime.py) against
the numpy float64 reference: the conformance cases stage by stage, as whole frames and
partial layouts, plus the shapes the padding must get right (hidden widths, basis sizes,
key counts and maps that are not powers of two or multiples of a block, every activation).

On the CPU the kernels run under Triton's interpreter (TRITON_INTERPRET=1, set here before
triton is imported: each program is executed with numpy, so sizes stay small);
SWISHBENCH_DEVICES=cuda runs the same cases compiled on the GPU. Every case poisons the
outputs first (NaN, index -1), so an element a kernel does not write shows."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DEVICE = os.environ.get("SWISHBENCH_DEVICES", "cpu").split(",")[0]  # as in test_conformance
if DEVICE == "cpu":
    os.environ["TRITON_INTERPRET"] = "1"  # before triton is imported (it reads this when a kernel is defined)

pytest.importorskip("torch")
pytest.importorskip("triton")

from swishbench.backends import get_backend  # noqa: E402
from swishbench.errors import SwishbenchError  # noqa: E402
from swishbench.kernels import numpy_runtime as ref  # noqa: E402
from swishbench.testing import TOLERANCES, random_model, random_rotations, random_textures  # noqa: E402
from swishbench.testing.conformance import check_stage, conformance_cases  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

if DEVICE == "cuda":
    SIZES = ((1, "tiny"), (93, "tiny"), (1024, "tiny"), (1, "4k"), (93, "4k"))
    LAYOUTS = ((60, 50), (93, 0), (0, 93))
else:  # the interpreter runs a program at a time: fewer, smaller cases
    SIZES = ((1, "tiny"), (21, "tiny"), (3, "1k"))
    LAYOUTS = ((60, 50), (0, 93))

CASES = conformance_cases("torch", devices=(DEVICE,), sizes=SIZES, layouts=LAYOUTS, options={"triton": True})


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_stage_matches_reference(case):
    check_stage(case)


def _runtime(model, players, dtype="float32", options=None, **kw):
    return get_backend("torch").runtime(model, DEVICE, dtype, players, options={"triton": True, **(options or {})},
                                        **kw)


@pytest.mark.parametrize("hidden,activation,components", [
    ((64,), "tanh", 10),  # no hidden-to-hidden layer; K below a column chunk
    ((96, 40, 72), "gelu", 33),  # three hidden layers of widths padded to 128; K just past 32
    ((128, 128), "silu", 32),
    ((50, 50), "relu", 7),
])
@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_inference_pads_any_network(hidden, activation, components, dtype):
    model = random_model("tiny", hidden=hidden, activation=activation, components=components, seed=len(hidden))
    rng = np.random.default_rng(components)
    q = random_rotations(19, rng)
    rt = _runtime(model, 19, dtype, drama=0.8)
    rt.poison()
    rt.set_rotations(q)
    rt.inference()
    want = ref.inference(q, model, 0.8)
    got = rt.read("weights")
    tol = TOLERANCES[dtype]["weights"] * np.abs(want).max()
    assert np.isfinite(got).all(), "unwritten weights"
    assert np.abs(got - want).max() <= tol, f"|weights - reference| {np.abs(got - want).max():.3g} > {tol:.3g}"


@pytest.mark.parametrize("database,map_shape,block", [(300, (30, 22), 4), (17, (16, 16), 8), (64, (12, 20), 2)])
def test_select_and_unpack_any_database_and_map(database, map_shape, block):
    model = random_model("tiny", database=database, map_shape=map_shape, block=block, seed=database)
    rng = np.random.default_rng(database)
    players = 18
    q = random_rotations(players, rng)
    textures = random_textures(players, model, rng)
    weights = ref.inference(q, model, 1.0)
    rt = _runtime(model, players, decay=0.3)
    rt.poison()
    rt.write("weights", weights)
    rt.write("textures", textures)
    rt.select()
    index = rt.read("index")
    assert np.array_equal(index, ref.select(weights, model.db_keys)), "nearest keys differ from the reference"
    rt.unpack()
    want = ref.unpack(index, model, textures, 0.3)
    err = np.abs(rt.read("textures") - want).max()
    assert err <= TOLERANCES["float32"]["textures"], f"|textures - reference| {err:.3g}"


def test_select_takes_the_lowest_index_on_ties():
    model = random_model("tiny", database=130, seed=3)
    keys = model.db_keys.copy()
    keys[129] = keys[70] = keys[5]  # three equal keys across key chunks
    model.db_keys[:] = keys
    rt = _runtime(model, 2)
    rt.write("weights", np.stack([keys[5], keys[129]]))
    rt.select()
    assert rt.read("index").tolist() == [5, 5]


def test_only_the_triton_layouts_are_allocated():
    model = random_model("tiny", seed=0)
    rt = _runtime(model, 4)
    names = [a.name for a in rt.allocations.entries]
    assert rt.const is None, "the torch stages' constants were uploaded though no stage runs torch ops"
    assert any(n.endswith("(triton layout)") for n in names), names
    mixed = _runtime(model, 4, options={"triton": ["deform"]})
    assert mixed.triton_stages == ("deform",) and mixed.const is not None
    triton_rows = [a.name for a in mixed.allocations.entries if a.name.endswith("(triton layout)")]
    assert triton_rows and all(n.startswith(("PCA mean", "Mesh constants")) for n in triton_rows), triton_rows


def test_half_runtimes_say_the_kernels_compute_in_float32():
    rt = _runtime(random_model("tiny", seed=0), 2, "bfloat16")
    precision = rt.compute_precision()
    assert precision["deform"].startswith("float32") and "triton" in precision["inference"], precision


TILE_CASES = [c for tile in ("16:2", "64:8", "8:1")
              for c in conformance_cases("torch", devices=(DEVICE,), dtypes=("float32",), sizes=((21, "tiny"), (3, "1k")),
                                         layouts=(), options={"triton": True, "triton_tile": tile})
              if c.stage == "deform"]


@pytest.mark.parametrize("case", TILE_CASES, ids=[f"{c.id}-{json.loads(c.options)['triton_tile']}" for c in TILE_CASES])
def test_deform_matches_reference_at_every_tile(case):
    """The deform tile (option triton_tile) changes the programs, not the result: vertex counts
    that no tile divides, players fewer than a block."""
    tile = json.loads(case.options)["triton_tile"]
    rt = _runtime(random_model(case.mesh, seed=0), case.players, options=json.loads(case.options))
    assert f"{rt.tconst.block_verts}:{rt.tconst.deform_warps}" == tile  # the option reached the kernels
    check_stage(case)


def test_a_bad_tile_is_refused_with_the_option_named():
    model = random_model("tiny", seed=0)
    for bad in ("16", "12:2", "16:3", "a:b"):
        with pytest.raises(SwishbenchError, match="triton deform tile.*VERTS:WARPS"):
            _runtime(model, 2, options={"triton_tile": bad})


def test_bad_options_are_refused_with_the_stage_named():
    model = random_model("tiny", seed=0)
    with pytest.raises(SwishbenchError, match="deform.*both options triton and compile"):
        _runtime(model, 2, options={"triton": ["deform"], "compile": ["deform"]})
    with pytest.raises(SwishbenchError, match="unknown stage.*skin"):
        _runtime(model, 2, options={"triton": ["skin"]})


def test_cpu_without_the_interpreter_is_refused(monkeypatch):
    from swishbench.backends.torch_backend import _triton_kernels

    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(SwishbenchError, match="runs on cuda, not 'cpu'"):
        _triton_kernels("cpu")


@pytest.mark.skipif(DEVICE != "cuda", reason="the forked frame's second stream needs CUDA")
@pytest.mark.parametrize("triton", [True, False], ids=["triton", "torch-ops"])
def test_forked_frame_is_the_in_order_frame(triton):
    model = random_model("1k", seed=4)
    rng = np.random.default_rng(4)
    q, textures = random_rotations(93, rng), random_textures(93, model, rng)
    outs = []
    for fork in (False, True):
        rt = get_backend("torch").runtime(model, DEVICE, "float32", 93, decay=0.25,
                                          options={"triton": triton, "fork": fork})
        assert rt.fork == fork
        rt.poison()
        rt.write("textures", textures)
        rt.set_rotations(q)
        rt.frame()  # captures the graph (two branches when forked), then replays it
        rt.frame()
        rt.synchronize()
        outs.append({n: rt.read(n) for n in ("weights", "positions", "normals", "index", "textures")})
    for name, value in outs[0].items():
        assert np.array_equal(value, outs[1][name]), f"{name}: the forked frame differs from the in-order one"


def test_kernels_compile_for_hopper_without_spills():
    """Compiled ahead of time for sm_90 (H100/H200) by Triton's backend, with no GPU: every
    kernel compiles, fits the register file and spills nothing (what the interpreter cannot
    show)."""
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    for dtype in ("float32", "float16"):
        run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "triton_check.py"), "--dtype", dtype, "--json"],
                             env=env, capture_output=True, text=True, timeout=900)
        assert run.returncode == 0, run.stderr[-3000:]
        rows = json.loads(run.stdout)
        assert {r["kernel"] for r in rows} == {"infer_kernel", "skin_kernel", "normals_kernel", "select_kernel",
                                               "unpack_kernel"}, rows
        for r in rows:
            assert r["registers"] is not None and r["registers"] <= 255, r
            assert r["spill_stores"] == 0 and r["spill_loads"] == 0, f"{r['kernel']} spills registers: {r}"


def test_a_failing_kernel_is_reported_with_its_stage():
    rt = _runtime(random_model("tiny", seed=0), 2)

    def broken(*args, **kwargs):
        raise RuntimeError("PassManager::run failed")

    rt._calls["select"] = (broken, rt._calls["select"][1])
    with pytest.raises(SwishbenchError, match="stage 'select': its Triton kernels failed.*PassManager"):
        rt.select()
