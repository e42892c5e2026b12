"""numba runtime specifics: drama identity, full writes, batch/thread independence,
capabilities, activations, high-valence meshes, bad indices, compile time, allocations.
(Stage accuracy against the reference is the conformance suite's: test_conformance.py.)"""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("numba")

from swishbench.backends import get_backend  # noqa: E402
from swishbench.backends.base import RUNTIME_STAGES, CapabilityError  # noqa: E402
from swishbench.errors import PoseError, SwishbenchError  # noqa: E402
from swishbench.kernels import numpy_runtime as ref  # noqa: E402
from swishbench.testing import TOLERANCES, random_model, random_rotations, random_textures  # noqa: E402

OUTPUTS = ("weights", "positions", "normals", "index", "textures")


def numba_runtime(model, dtype="float64", players=7, **kwargs):
    return get_backend("numba").runtime(model, "cpu", dtype, players, **kwargs)


def run_frame(rt, q, textures=None):
    rt.poison()
    rt.set_rotations(q)
    if textures is not None:
        rt.write("textures", textures)
    rt.frame()
    return {name: rt.read(name) for name in OUTPUTS}


def test_drama_one_is_the_identity_and_matches_numpy_float64():
    model = random_model("tiny", seed=21)
    q = random_rotations(93, np.random.default_rng(21), limit_deg=60.0)
    got = numba_runtime(model, "float64", 93, drama=1.0)
    got.set_rotations(q)
    got.inference()
    want = get_backend("numpy").runtime(model, "cpu", "float64", 93, drama=1.0)
    want.set_rotations(q)
    want.inference()
    np.testing.assert_allclose(got.read("weights"), want.read("weights"), rtol=0, atol=1e-12)
    # factor 1 skips the exp/log round trip: the features are those of q itself
    np.testing.assert_allclose(got.read("weights"), ref.inference(q, model, 1.0), rtol=0, atol=1e-12)
    # and a factor near 1 goes through it, continuously
    near = numba_runtime(model, "float64", 93, drama=1.0 + 1e-9)
    near.set_rotations(q)
    near.inference()
    np.testing.assert_allclose(near.read("weights"), got.read("weights"), rtol=0, atol=1e-9)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("map_shape, block", [((64, 64), 4), ((30, 22), 4), ((13, 9), 2), ((24, 40), 8)])
@pytest.mark.parametrize("decay", [0.0, 0.25])
def test_unpack_every_block_shape_matches_the_reference(dtype, map_shape, block, decay):
    # rows of 8 values take the vector blend; partial last blocks and other widths the loop
    model = random_model("tiny", map_shape=map_shape, block=block, seed=5)
    rng = np.random.default_rng(5)
    players = 5
    index = rng.integers(0, len(model.db_keys), size=players)
    previous = random_textures(players, model, rng)
    rt = numba_runtime(model, dtype, players, decay=decay)
    rt.poison()
    rt.write("index", index)
    if decay:
        rt.write("textures", previous)
    rt.unpack()
    got = rt.read("textures")
    assert np.isfinite(got).all()
    want = ref.unpack(index, model, previous, decay)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCES[dtype]["textures"])
    # bit for bit the scalar blend in the dtype: both products rounded, then their sum
    dt = np.dtype(dtype).type
    h, w = map_shape
    decoded = np.stack([ref.decode_map(int(k), model.vq_codebook, model.vq_indices, h, w) for k in index]).astype(dt)
    exact = decoded if not decay else dt(1.0 - decay) * decoded + dt(decay) * previous.astype(dt)
    assert np.array_equal(got, exact)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("mesh", ["tiny", "4k"])
def test_poisoned_outputs_are_fully_written(dtype, mesh):
    model = random_model(mesh, seed=3)
    rng = np.random.default_rng(3)
    q = random_rotations(13, rng)
    # decay 0: unpack is a plain copy, so even the poisoned textures get overwritten
    out = run_frame(numba_runtime(model, dtype, 13, drama=1.3, decay=0.0), q)
    for name in ("weights", "positions", "normals", "textures"):
        assert np.isfinite(out[name]).all(), name
    assert ((out["index"] >= 0) & (out["index"] < len(model.db_keys))).all()
    # decay > 0 blends with the previous frame, which the caller provides
    out = run_frame(numba_runtime(model, dtype, 13, drama=1.3, decay=0.25), q, random_textures(13, model, rng))
    for name in ("weights", "positions", "normals", "textures"):
        assert np.isfinite(out[name]).all(), name
    rt = numba_runtime(model, dtype, 13)
    rt.buffers["offsets"][...] = np.nan
    rt.poison()
    rt.set_rotations(q)
    rt.inference()
    rt.deform()
    assert np.isfinite(rt.read("offsets")).all()
    np.testing.assert_allclose(rt.read("offsets").reshape(13, -1),
                               model.pca_mean + rt.read("weights").astype(np.float64) @ model.pca_basis,
                               rtol=0, atol=1e-6 if dtype == "float32" else 1e-12)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_a_players_result_does_not_depend_on_batch_or_threads(dtype):
    model = random_model("4k", seed=5)
    rng = np.random.default_rng(5)
    q = random_rotations(37, rng)
    tex = random_textures(37, model, rng)
    full = run_frame(numba_runtime(model, dtype, 37, drama=1.3, decay=0.25), q, tex)
    one_thread = run_frame(numba_runtime(model, dtype, 37, drama=1.3, decay=0.25, options={"threads": 1}), q, tex)
    blocks = run_frame(numba_runtime(model, dtype, 37, drama=1.3, decay=0.25, options={"inference_block": 3}), q, tex)
    part = run_frame(numba_runtime(model, dtype, 5, drama=1.3, decay=0.25), q[11:16], tex[11:16])
    for name in OUTPUTS:
        np.testing.assert_array_equal(one_thread[name], full[name], err_msg=name)
        np.testing.assert_array_equal(blocks[name], full[name], err_msg=name)
        np.testing.assert_array_equal(part[name], full[name][11:16], err_msg=name)


@pytest.mark.parametrize("cols, players, threads, max_tile", [
    (3075, 93, 2, 1024), (3075, 93, 16, 1024), (3075, 1, 2, 1024), (3075, 2, 16, 1024), (84, 93, 2, 1024),
    (12000, 93, 2, 512), (3075, 93, 3, 1024), (1, 1, 1, 1024), (12288, 1024, 7, 1024)])
def test_decode_tasks_are_balanced_tiles_a_multiple_of_the_threads(cols, players, threads, max_tile):
    from swishbench.backends.numba_backend import decode_split

    tile, chunks = decode_split(cols, players, threads, max_tile)
    n_tiles = -(-cols // tile)
    assert 1 <= chunks <= players and 1 <= tile <= cols
    assert tile <= max_tile + 15 and (tile % 16 == 0 or tile == cols)
    # no sliver of a last tile: the tiles' equal widths lose at most the rounding to 16 lanes each
    assert cols - (n_tiles - 1) * tile >= min(tile // 2, tile - 16 * n_tiles) or n_tiles == 1
    if players * n_tiles >= threads:
        assert (n_tiles * chunks) % threads == 0 or n_tiles * chunks > 4 * threads


def test_decode_split_does_not_change_a_bit():
    """pca_decode at every task split writes the same offsets (a column's sum runs in component order)."""
    from swishbench.kernels import numba_runtime as kn

    rng = np.random.default_rng(11)
    w, basis, mean = rng.normal(size=(9, 21)), rng.normal(size=(21, 700)), rng.normal(size=700)
    outs = []
    for tile, chunks in ((700, 1), (64, 3), (16, 9), (336, 2)):
        out = np.full((9, 700), np.nan)
        kn.pca_decode(w, mean, basis, out, tile, chunks)
        outs.append(out)
    for out in outs[1:]:
        np.testing.assert_array_equal(out, outs[0])
    np.testing.assert_allclose(outs[0], mean + w @ basis, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("players, mesh", [(1, "tiny"), (13, "1k"), (37, "4k")])
def test_serial_twins_write_the_same_bits_as_the_parallel_kernels(dtype, players, mesh):
    """option serial: every kernel on the calling thread, every kernel parallel, or chosen
    by size (auto) -- the same bits, every output written (poisoned first)."""
    model = random_model(mesh, seed=players)
    rng = np.random.default_rng(players)
    q, tex = random_rotations(players, rng), random_textures(players, model, rng)
    runs = {mode: numba_runtime(model, dtype, players, drama=1.3, decay=0.25, options={"serial": mode})
            for mode in (True, False, "auto")}
    # parallel: pca_decode + skin_normals, or deform_lanes from 16 players a thread
    parallel = runs[False]
    assert runs[True].launches("deform") == 0
    assert parallel.launches("deform") == len(parallel.stage_kernels("deform"))
    out = {mode: run_frame(rt, q, tex) for mode, rt in runs.items()}
    for name in OUTPUTS:
        np.testing.assert_array_equal(out[True][name], out[False][name], err_msg=f"{name} serial vs parallel")
        np.testing.assert_array_equal(out["auto"][name], out[False][name], err_msg=f"{name} auto vs parallel")
    for name in OUTPUTS:  # nothing left poisoned (NaN, index -1)
        assert (out[True][name] >= 0).all() if name == "index" else np.isfinite(out[True][name]).all(), name


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("players, mesh", [(1, "1k"), (4, "tiny")])
def test_one_call_frame_writes_the_stage_by_stage_bits(dtype, players, mesh):
    """A small full batch runs its frame as one compiled call (numba_runtime.frame_serial):
    frame after frame (the temporal filter carries textures over) it writes what the stages
    one by one write, bit for bit, every output written (poisoned first)."""
    model = random_model(mesh, seed=50 + players)
    rng = np.random.default_rng(50 + players)
    poses, tex = [random_rotations(players, rng) for _ in range(3)], random_textures(players, model, rng)
    one_call = numba_runtime(model, dtype, players, drama=1.3, decay=0.25)
    staged = numba_runtime(model, dtype, players, drama=1.3, decay=0.25)
    assert one_call._frame_args is not None, "a small full batch should take the one-call frame"
    for rt in (one_call, staged):
        rt.poison()
        rt.write("textures", tex)
    for k, q in enumerate(poses):
        one_call.set_rotations(q)
        one_call.frame()
        staged.set_rotations(q)
        for _, step in staged.stage_sequence():
            step()
        for name in OUTPUTS:
            got = one_call.read(name)
            np.testing.assert_array_equal(got, staged.read(name), err_msg=f"frame {k}: {name}")
            assert (got >= 0).all() if name == "index" else np.isfinite(got).all(), name


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("players, mesh", [(1, "1k"), (4, "tiny")])
def test_stages_through_the_frame_args_write_the_kernels_bits(dtype, players, mesh):
    """Such a batch's stages one by one: inference and deform as numba_runtime.stage_serial
    on the FrameArgs (one argument to dispatch) write what their kernels called with their
    own arguments write, bit for bit, every output written (poisoned first)."""
    model = random_model(mesh, seed=70 + players)
    rng = np.random.default_rng(70 + players)
    poses, tex = [random_rotations(players, rng) for _ in range(2)], random_textures(players, model, rng)
    via_struct = numba_runtime(model, dtype, players, drama=0.8, decay=0.25)
    via_kernels = numba_runtime(model, dtype, players, drama=0.8, decay=0.25)
    for stage in via_struct.STRUCT_STAGES:
        assert via_struct._stage_calls[stage].func is via_struct._k.stage_serial, stage
    for rt in (via_struct, via_kernels):
        rt.poison()
        rt.write("textures", tex)
    for k, q in enumerate(poses):
        for rt, calls in ((via_struct, via_struct._stage_calls), (via_kernels, via_kernels._kernel_stage_calls)):
            rt.set_rotations(q)
            for stage in rt.layout.stages:
                calls[stage]()
        for name in OUTPUTS:
            got = via_struct.read(name)
            np.testing.assert_array_equal(got, via_kernels.read(name), err_msg=f"frame {k}: {name}")
            assert (got >= 0).all() if name == "index" else np.isfinite(got).all(), name


def test_one_call_frame_only_where_every_kernel_is_serial_and_every_player_runs_every_stage():
    from swishbench.backends.base import Layout

    model = random_model("1k", seed=3)
    assert numba_runtime(model, "float32", 1)._frame_args is not None
    assert numba_runtime(model, "float32", 1, options={"serial": False})._frame_args is None
    assert numba_runtime(model, "float32", 1024)._frame_args is None
    assert numba_runtime(model, "float32", 2, layout=Layout(2, 2, 1))._frame_args is None


def test_serial_auto_picks_the_calling_thread_for_small_work_only():
    model = random_model("1k", seed=2)
    assert set(numba_runtime(model, "float32", 1).serial_kernels()) == {"inference", "pca_decode", "skin_normals",
                                                                        "select", "unpack"}
    big = numba_runtime(model, "float32", 1024)
    assert big.serial_kernels() == [] and big.launches("deform") == 1  # deform_lanes: one parallel region
    assert numba_runtime(model, "float32", 1024, options={"lanes": False}).launches("deform") == 2
    with pytest.raises(SwishbenchError, match="serial"):
        numba_runtime(model, "float32", 1, options={"serial": "sometimes"})


def test_serial_auto_keeps_only_tiny_kernels_serial_once_the_frame_wakes_the_pool():
    """12 players: the deform's kernels (2.4 M flops each) are parallel, so the frame wakes
    the pool anyway; inference (0.53 M) and unpack (0.29 M) go parallel too, select
    (0.15 M) stays serial. 32 players: all parallel, and inference takes lanes."""
    from swishbench.backends.base import Layout
    from swishbench.backends.numba_backend import NumbaRuntime, kernel_flops

    model = random_model("1k", seed=4)
    small = numba_runtime(model, "float32", 12)
    flops = {k: kernel_flops(model, Layout(12, 12, 12), k) for k in ("inference", "unpack", "select", "pca_decode")}
    assert flops["pca_decode"] > NumbaRuntime.SERIAL_BELOW_FLOPS
    assert flops["inference"] < NumbaRuntime.SERIAL_BELOW_FLOPS and flops["unpack"] < NumbaRuntime.SERIAL_BELOW_FLOPS
    assert flops["select"] < NumbaRuntime.SERIAL_BELOW_FLOPS_WOKEN < flops["unpack"]
    assert small.serial_kernels() == ["select"] and small._frame_args is None
    wide = numba_runtime(model, "float32", 32)
    assert wide.serial_kernels() == [] and wide.stage_kernels("inference") == ("inference_lanes",)


@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_no_half_precision_is_a_capability_error(dtype):
    model = random_model("tiny")
    with pytest.raises(CapabilityError, match=f"backend 'numba', stage 'inference': dtype '{dtype}' is not supported; "
                                              "supported dtypes: float64, float32"):
        numba_runtime(model, dtype, 2)
    with pytest.raises(CapabilityError, match="backend 'numba', stage 'inference': device 'cuda' is not available"):
        get_backend("numba").runtime(model, "cuda", "float32", 2)
    assert get_backend("numba").dtypes == ("float64", "float32")


@pytest.mark.parametrize("activation", ["elu", "relu", "gelu", "tanh", "silu"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_every_activation_matches_the_reference(activation, dtype):
    model = random_model("tiny", seed=8, activation=activation)
    q = random_rotations(41, np.random.default_rng(8), limit_deg=40.0)
    rt = numba_runtime(model, dtype, 41, drama=2.5)
    rt.set_rotations(q)
    rt.inference()
    want = ref.inference(q, model, 2.5)
    tol = TOLERANCES[dtype]["weights"] * np.abs(want).max()
    np.testing.assert_allclose(rt.read("weights"), want, rtol=0, atol=tol)


def test_fast_exp_is_accurate_over_the_whole_range():
    from swishbench.kernels.numba_runtime import _activate

    x = np.concatenate([np.linspace(-800.0, 800.0, 100001), np.linspace(-1e-3, 1e-3, 2001), [0.0, -0.0, 1e-300]])
    for dtype, ulps in ((np.float64, 4), (np.float32, 2)):
        xs = x.astype(dtype)
        for code, f in ((0, lambda v: np.where(v > 0, v, np.expm1(np.minimum(v, 0)))), (3, np.tanh),
                        (4, lambda v: v / (1.0 + np.exp(-v)))):
            h = xs.copy().reshape(1, -1)
            _activate(h, 1, h.shape[1], code)
            with np.errstate(over="ignore"):
                want = f(xs.astype(np.float64))
            assert np.isfinite(h).all()
            err = np.abs(h[0] - want)
            assert (err <= ulps * np.finfo(dtype).eps * np.maximum(np.abs(want), 1.0)).all(), (dtype, code)


def test_high_valence_vertices_normals_match_the_reference():
    """A fan of triangles around one vertex gives it more faces than the padded lists."""
    model = random_model("tiny", seed=9)
    n_around = 7  # MESHES["tiny"] = (6, 4): 7 vertices per ring
    ring = np.arange(n_around, 2 * n_around - 1)
    fan = np.stack([np.zeros_like(ring), ring[1:].tolist() + [ring[0]], ring], 1)
    faces = np.concatenate([model.faces, fan, fan[::2]]).astype(np.int32)
    model = dataclasses.replace(model, faces=faces)
    counts = np.bincount(model.weld[faces].ravel())
    assert counts.max() > 8
    q = random_rotations(5, np.random.default_rng(9))
    w = ref.inference(q, model)
    for dtype in ("float64", "float32"):
        rt = numba_runtime(model, dtype, 5)
        rt.set_rotations(q)
        rt.write("weights", w)
        rt.deform()
        pos, nrm = ref.deform(w, q, model)
        np.testing.assert_allclose(rt.read("positions"), pos, rtol=0, atol=TOLERANCES[dtype]["positions"])
        np.testing.assert_allclose(rt.read("normals"), nrm, rtol=0, atol=TOLERANCES[dtype]["normals"])


def _sharing_weld_ids(model):
    """The model with a face's two corners on one weld id (its normal added twice to it)
    and a high-valence fan: the lanes' scatter must add in the scalar order."""
    weld = model.weld.copy()
    f = model.faces[0]
    weld[f[1]] = weld[f[0]]
    return dataclasses.replace(model, weld=weld)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("mesh, players, threads", [("tiny", 1, None), ("tiny", 17, None), ("tiny", 40, 2),
                                                    ("tiny", 40, 1), ("4k", 37, None)])
def test_lanes_write_the_per_player_bits(dtype, mesh, players, threads):
    model = _sharing_weld_ids(random_model(mesh, seed=12))
    rng = np.random.default_rng(12)
    q = random_rotations(players, rng)
    tex = random_textures(players, model, rng)
    out = {}
    for lanes in (True, False):
        options = {"serial": False, "lanes": lanes} | ({"threads": threads} if threads else {})
        rt = numba_runtime(model, dtype, players, drama=1.2, decay=0.25, options=options)
        assert (rt.stage_kernels("deform") == ("deform_lanes",)) == lanes
        assert (rt.stage_kernels("inference") == ("inference_lanes",)) == lanes
        rt.buffers["offsets"][...] = np.nan
        out[lanes] = run_frame(rt, q, tex) | {"offsets": rt.read("offsets")}
    for name in OUTPUTS + ("offsets",):
        assert np.isfinite(out[True][name]).all(), name  # every lane's vertex written, the tail's too
        np.testing.assert_array_equal(out[True][name], out[False][name], err_msg=name)
    w = ref.inference(q, model, 1.2)
    pos, nrm = ref.deform(w, q, model)
    np.testing.assert_allclose(out[True]["positions"], pos, rtol=0, atol=TOLERANCES[dtype]["positions"])
    np.testing.assert_allclose(out[True]["normals"], nrm, rtol=0, atol=TOLERANCES[dtype]["normals"])


def test_lanes_auto_from_one_full_block():
    from swishbench.kernels import numba_runtime as kernels

    model = random_model("4k", seed=4)
    lanes = kernels.LANES

    def picks(players, **options):
        rt = numba_runtime(model, "float32", players, options=options)
        return rt.stage_kernels("deform") == ("deform_lanes",)

    assert picks(lanes, threads=2) and not picks(lanes - 1, threads=2)
    assert picks(lanes, threads=1) and not picks(lanes, threads=1, lanes=False)
    assert picks(lanes - 1, threads=1, lanes=True)
    assert not picks(2 * lanes, threads=2, serial=True)  # on the calling thread: the per-player kernel
    with pytest.raises(SwishbenchError, match="option lanes must be 'auto', true, false or a list of stages"):
        picks(2 * lanes, lanes="yes")
    with pytest.raises(SwishbenchError, match="option lanes lists stages of"):
        picks(2 * lanes, lanes=["deform", "unpack"])
    rt = numba_runtime(model, "float32", 2 * lanes, options={"lanes": ["inference"], "serial": False})  # one stage
    assert rt.stage_kernels("inference") == ("inference_lanes",)
    assert rt.stage_kernels("deform") == ("pca_decode", "skin_normals")


def test_index_outside_the_database_is_a_clear_error():
    model = random_model("tiny")
    rt = numba_runtime(model, "float32", 4)
    rt.write("index", np.array([0, 1, len(model.db_keys), 2]))
    before = rt.read("textures")
    with pytest.raises(SwishbenchError, match=r"unpack: player 2: map index 128 is outside the database \[0, 127\]"):
        rt.unpack()
    np.testing.assert_array_equal(rt.read("textures"), before)


def test_bad_drama_and_options_are_clear_errors():
    model = random_model("tiny")
    with pytest.raises(PoseError, match="drama factor must be finite and >= 0, got -1.0"):
        numba_runtime(model, drama=-1.0)
    with pytest.raises(SwishbenchError, match="option threads must be an integer"):
        numba_runtime(model, options={"threads": 0})
    with pytest.raises(SwishbenchError, match="option inference_block must be an integer >= 1"):
        numba_runtime(model, options={"inference_block": 0})


def test_compile_time_is_reported_per_stage_and_paid_once():
    model = random_model("tiny")
    first = numba_runtime(model, "float32", 3)
    assert set(first.compile_times) == {*RUNTIME_STAGES, "frame"}  # 3 tiny players: the one-call frame too
    assert first.compile_seconds() == pytest.approx(sum(first.compile_times.values()))
    again = numba_runtime(model, "float32", 5)  # same types: nothing left to compile
    assert again.compile_seconds() < 0.5


def test_allocations_are_recorded_in_the_runtime_dtype():
    model = random_model("4k")
    for dtype, size in (("float64", 8), ("float32", 4)):
        rt = numba_runtime(model, dtype, 93)
        names = {a.name: a for a in rt.allocations.entries}
        n = len(model.rest)
        assert names["Vertex offsets (per player)"].count == 93
        assert names["Vertex offsets (per player)"].single_bytes == n * 3 * size
        assert names["Normal output (per player)"].single_bytes == model.map_shape[0] * model.map_shape[1] * 2 * size
        assert names["PCA weights (per player)"].single_bytes == model.components * size
        assert "deform scratch (per thread)" in names and "inference scratch (per thread)" in names  # lanes
        blocks = numba_runtime(model, dtype, 93, options={"lanes": False})
        assert "inference scratch (per block of players)" in {a.name for a in blocks.allocations.entries}
        assert rt.buffers["weights"].dtype == np.dtype(dtype)


def test_unknown_option_names_the_known_ones():
    with pytest.raises(SwishbenchError, match="numba runtime: unknown option.* nope; "
                                              "known options: threads, serial, inference_block"):
        numba_runtime(random_model("tiny"), options={"nope": 1})


def test_prepare_compiles_what_the_runtime_will_pick():
    """Backend.prepare (the harness calls it before tracing memory) builds a one-player
    runtime forced to the kernels the real runtime picks by size; afterwards the real one
    finds them compiled."""
    from swishbench.backends.base import Layout
    from swishbench.backends.numba_backend import NumbaRuntime, serial_kernels
    from swishbench.kernels import numba_runtime as K

    model = random_model("1k", seed=4)
    layout = Layout(300, 296, 4)
    picked = serial_kernels(model, layout, "auto", NumbaRuntime.SERIAL_BELOW_FLOPS, NumbaRuntime.SERIAL_BELOW_FLOPS_WOKEN)
    assert "select" in picked and "skin_normals" not in picked
    seconds = get_backend("numba").prepare(model, "cpu", "float32", 300, decay=0.25, layout=layout)
    assert seconds >= 0.0
    from swishbench.backends.numba_backend import layout_kernels

    for name in layout_kernels(layout):
        par, ser = K.SERIAL[name]
        assert (ser if name in picked else par).signatures, f"{name}: not compiled by prepare"
    rt = numba_runtime(model, "float32", 300, decay=0.25, layout=layout)
    assert sorted(rt.serial_kernels()) == sorted(picked)
    assert rt.stage_kernels("deform") == ("deform_lanes",)  # 296 deformed players: lanes
    assert rt.stage_kernels("inference") == ("inference_lanes",)
    assert K.deform_lanes.signatures, "deform_lanes: not compiled by prepare"
    assert K.inference_lanes.signatures, "inference_lanes: not compiled by prepare"
    with pytest.raises(SwishbenchError, match="list of kernels"):
        numba_runtime(model, "float32", 1, options={"serial": ["inference", "nope"]})


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("players", [1, 93, 1024])
def test_compiled_rotation_check_writes_the_references_bits(dtype, players):
    """set_rotations' compiled common case (numba_rotations.normalise_rotations) stores what
    the reference's validate_rotations gives, bit for bit, on fresh non-unit inputs."""
    model = random_model("tiny", seed=21)
    rt = get_backend("numba").runtime(model, "cpu", dtype, players)
    rng = np.random.default_rng(players)
    q = random_rotations(players, rng) * rng.uniform(0.9995, 1.0005, (players, 4, 1))  # within the tolerance
    q[rng.random((players, 4)) < 0.5] *= -1.0  # both signs: the sign is canonicalised
    rt.buffers["rotations"][...] = np.nan  # poisoned: every element must be written
    rt.set_rotations(q)
    want = ref.validate_rotations(q).astype(dtype)
    np.testing.assert_array_equal(rt.buffers["rotations"], want)


def test_rotations_the_compiled_check_declines_go_through_the_reference():
    """An exact 180 deg rotation (w = 0), a NaN, a norm off by more than the tolerance, a
    float32 array: the reference's result or its PoseError, and a refused frame leaves the
    previous rotations in place."""
    model = random_model("tiny", seed=22)
    rt = get_backend("numba").runtime(model, "cpu", "float32", 2)
    q = random_rotations(2, np.random.default_rng(3))
    rt.set_rotations(q)
    before = rt.buffers["rotations"].copy()
    flipped = q.copy()
    flipped[1, 2] = [0.0, 0.0, -1.0, 0.0]
    rt.set_rotations(flipped)
    np.testing.assert_array_equal(rt.buffers["rotations"], ref.validate_rotations(flipped).astype(np.float32))
    rt.set_rotations(q.astype(np.float32))
    np.testing.assert_array_equal(rt.buffers["rotations"], ref.validate_rotations(q.astype(np.float32)).astype(np.float32))
    rt.set_rotations(q)
    for bad, message in ((np.nan, "player 1, joint spine_1: rotation is not finite"),
                         (1.01, "player 1, joint spine_1: quaternion norm")):
        broken = q.copy()
        broken[1, 1] *= bad
        with pytest.raises(PoseError, match=message):
            rt.set_rotations(broken)
        np.testing.assert_array_equal(rt.buffers["rotations"], before)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("nin, nout", [(12, 128), (128, 128), (128, 32), (37, 16), (5, 272), (128, 48), (7, 64),
                                       (13, 112)])
def test_one_players_layer_in_registers_writes_the_batch_bits(dtype, nin, nout):
    """numba_runtime.matvec_row (a layer of one player, its outputs in registers) writes what
    _layer's loop writes for that player in a batch of two, bit for bit, every output
    written (poisoned first), and agrees with float64 numpy within the dtype's tolerance."""
    from numba import njit

    from swishbench.kernels import numba_runtime as K

    @njit(fastmath=K._CONTRACT, error_model="numpy")
    def layer(src, dst, wt, bias, rows):
        K._layer(src, dst, wt, bias, rows)

    rng = np.random.default_rng(nin * 1000 + nout)
    wt = rng.standard_normal((nin, nout)).astype(dtype)
    bias = rng.standard_normal(nout).astype(dtype)
    src = rng.standard_normal((2, max(nin, 1))).astype(dtype)
    src[1] = src[0]
    one, two = np.full((1, nout), np.nan, dtype), np.full((2, nout), np.nan, dtype)
    @njit
    def matvec(src, wt, bias, dst):
        K.matvec_row(src, wt, bias, dst)

    direct = np.full(nout, np.nan, dtype)
    matvec(src[0], wt, bias, direct)  # the intrinsic itself, as _layer calls it for one row
    layer(src[:1], one, wt, bias, 1)
    layer(src, two, wt, bias, 2)
    np.testing.assert_array_equal(direct, two[0])
    np.testing.assert_array_equal(one[0], two[0])
    assert np.isfinite(one).all()
    expect = bias.astype(np.float64) + src[0, :nin].astype(np.float64) @ wt.astype(np.float64)
    tol = 1e-4 if dtype == "float32" else 1e-12  # relative to the row's magnitude (~sqrt(nin))
    np.testing.assert_allclose(one[0], expect, rtol=0, atol=tol * np.sqrt(nin) * 4)
