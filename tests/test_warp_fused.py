"""The warp backend's fused launch plan (swishbench.kernels.warp_fused) against the numpy
float64 reference, stage by stage and as a whole frame, on Warp's CPU device.

Every case builds a fresh random model and inputs (seeded by the case), poisons the
buffers the plan writes (NaN; index -1), and compares what the plan wrote with the
reference within the tolerance of its dtype (swishbench.testing.TOLERANCES).
SWISHBENCH_DEVICES=cuda runs the same cases on the GPU. The
cooperative cases run the tile kernels with as many lanes a block as on CUDA
(wp.config.enable_cpu_blocks), so a lane loop that misses items or a missing barrier
shows on the CPU too."""

import os
import zlib

import numpy as np
import pytest

pytest.importorskip("warp")

from swishbench.backends.base import Layout  # noqa: E402
from swishbench.kernels import numpy_runtime as ref  # noqa: E402
from swishbench.kernels.numpy_mesh import vertex_normals  # noqa: E402
from swishbench.testing import TOLERANCES, random_model, random_rotations, random_textures  # noqa: E402

DRAMA, DECAY = 1.3, 0.25
DTYPES = ("float64", "float32", "float16")
NP_DTYPES = {"float64": np.float64, "float32": np.float32, "float16": np.float16}
SIZES = ((1, "tiny"), (93, "tiny"), (300, "tiny"), (93, "1k"), (1, "4k"))
LAYOUTS = ((60, 50), (93, 0), (0, 93))
STAGES = ("inference", "deform", "select", "unpack")
DEVICE = os.environ.get("SWISHBENCH_DEVICES", "cpu").split(",")[0]  # as in test_conformance


@pytest.fixture(scope="module")
def wp():
    from swishbench.backends.warp_backend import _warp

    return _warp()


@pytest.fixture(scope="module")
def fused(wp):
    from swishbench.kernels import warp_fused

    return warp_fused


@pytest.fixture
def cpu_blocks(wp):
    """CPU blocks of many lanes (cooperative fibers), as on CUDA, for one test."""
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = before


# ----------------------------------------------------------------------------- helpers
class Case:
    """A random model, inputs, the reference outputs and a plan over poisoned buffers."""

    def __init__(self, wp, fused, name, dtype, players, mesh, layout=None, block_dim=None, decay=DECAY,
                 device=DEVICE, **model_kwargs):
        tail = "" if layout is None else f"-mesh{layout[0]}-normals{layout[1]}"
        self.id = f"{name}-{dtype}-P{players}-{mesh}{tail}"
        seed = zlib.crc32(self.id.encode())
        rng = np.random.default_rng(seed)
        self.wp, self.dtype, self.players, self.decay, self.device = wp, dtype, players, decay, device
        self.model = m = random_model(mesh, seed=seed, **model_kwargs)
        self.layout = Layout(players, *layout) if layout else Layout.full(players)
        self.rotations = random_rotations(players, rng)
        self.textures = random_textures(players, m, rng)
        w = ref.inference(self.rotations, m, DRAMA)
        positions, normals = ref.deform(w, self.rotations, m)
        index = ref.select(w, m.db_keys)
        self.want = {"weights": w, "offsets": ref.decode_offsets(w, m), "positions": positions, "normals": normals,
                     "index": index, "textures": ref.unpack(index, m, self.textures, decay)}
        from swishbench.backends.base import buffer_dtype

        S = fused.DTYPES[dtype][0]
        storage = {"int": wp.int32, dtype: S, "float32": wp.float32}  # the runtime's buffer dtypes
        n, (h, wd) = len(m.rest), m.map_shape
        shapes = {"rotations": (4, 4), "weights": (m.components,), "offsets": (n, 3), "positions": (n, 3),
                  "normals": (n, 3), "index": (), "textures": (h, wd, 2)}
        self.buffers = {name: wp.zeros((p,) + shapes[name], dtype=storage[buffer_dtype(name, dtype, decay)],
                                       device=device)
                        for name, p in self.layout.buffers().items()}
        self.poison()
        self.write("rotations", self.rotations)
        if "textures" in self.buffers:
            self.write("textures", self.textures[self.layout.span("unpack")])
        self.plan = fused.FusedPlan(wp, device, dtype, m, self.layout, self.buffers, drama=DRAMA, decay=decay,
                                    block_dim=block_dim)

    def poison(self):
        for name, arr in self.buffers.items():
            if name != "rotations":
                self.write(name, np.full(arr.shape, -1 if name == "index" else np.nan))

    def write(self, name, value):
        arr = self.buffers[name]
        arr.assign(np.ascontiguousarray(value, dtype=self.wp.dtype_to_numpy(arr.dtype)))

    def read(self, name):
        return self.buffers[name].numpy().astype(np.int64 if name == "index" else np.float64)

    def compare(self, name, got, want, scale=1.0, tol_name=None):
        tol = TOLERANCES[self.dtype][tol_name or name] * scale
        assert got.shape == want.shape, f"{name}.shape={got.shape}, but should be {want.shape} [{self.id}]"
        if not np.isfinite(got).all():
            bad = tuple(np.argwhere(~np.isfinite(got))[0])
            raise AssertionError(f"{name}[{bad}]={got[bad]}, but should be finite (unwritten or overflow) [{self.id}]")
        err = np.abs(got - want)
        if err.max() > tol:
            where = tuple(np.unravel_index(err.argmax(), err.shape))
            raise AssertionError(f"{name}[{where}]={got[where]}, but should be {want[where]} "
                                 f"(|error| {err.max():.3g} > tolerance {tol:.3g}) [{self.id}]")

    def check_weights(self):
        w = self.want["weights"]
        self.compare("weights", self.read("weights"), w, float(np.abs(w).max()))

    def check_deform(self):
        pm = self.layout.mesh
        self.compare("offsets", self.read("offsets"), self.want["offsets"][:pm], tol_name="positions")
        self.compare("positions", self.read("positions"), self.want["positions"][:pm])
        self.compare("normals", self.read("normals"), self.want["normals"][:pm])

    def check_index(self):
        """The chosen key is within the dtype's slack of the nearest (near-ties may pick
        either key in reduced precision; float64 must pick the reference's)."""
        tail = self.layout.span("select")
        got, want, w = self.read("index"), self.want["index"][tail], self.want["weights"][tail]
        keys = self.model.db_keys
        assert got.shape == want.shape, f"index.shape={got.shape}, but should be {want.shape} [{self.id}]"
        bad = (got < 0) | (got >= len(keys))
        p = int(np.argmax(bad))
        assert not bad.any(), f"index[{p}]={got[p]}, but should be in [0, {len(keys) - 1}] [{self.id}]"
        d = np.sum((w[:, None, :] - keys[None]) ** 2, axis=-1)
        slack = TOLERANCES[self.dtype]["select"] * float(np.mean(d))
        rows = np.arange(len(got))
        far = d[rows, got] > d[rows, want] + slack
        assert not far.any(), (f"index[{np.argmax(far)}]={got[np.argmax(far)]}, but should be {want[np.argmax(far)]} "
                               f"[select(weights, keys)] [{self.id}]")
        return got

    def check_textures(self, index):
        tail = self.layout.span("unpack")
        want = ref.unpack(index, self.model, self.textures[tail], self.decay)
        self.compare("textures", self.read("textures"), want)

    def check_frame(self):
        self.check_weights()
        if self.layout.mesh:
            self.check_deform()
        if self.layout.normals:
            # Reduced precision may pick a near-tied key; textures follow the plan's own pick.
            self.check_textures(self.check_index())


def run_stage(case, stage):
    """Feed a stage the reference inputs, run it alone, check what it wrote."""
    if stage == "inference":
        case.plan.run("inference")
        case.check_weights()
    elif stage == "deform":
        case.write("weights", case.want["weights"])
        case.plan.run("deform")
        case.check_deform()
    elif stage == "select":
        case.write("weights", case.want["weights"])
        case.plan.run("select")
        case.check_index()
    elif stage == "unpack":
        case.write("index", case.want["index"])
        case.plan.run("unpack")
        case.check_textures(case.want["index"])


# ----------------------------------------------------------------------------- stages and frames
@pytest.mark.parametrize("players, mesh", SIZES, ids=[f"P{p}-{m}" for p, m in SIZES])
@pytest.mark.parametrize("dtype", DTYPES)
def test_fused_stages(wp, fused, dtype, players, mesh):
    for stage in STAGES:
        case = Case(wp, fused, stage, dtype, players, mesh)
        run_stage(case, stage)


@pytest.mark.parametrize("players, mesh", SIZES, ids=[f"P{p}-{m}" for p, m in SIZES])
@pytest.mark.parametrize("dtype", DTYPES)
def test_fused_frame(wp, fused, dtype, players, mesh):
    case = Case(wp, fused, "frame", dtype, players, mesh)
    want = 3 + case.plan.k["deform"].launches  # infer, deform (1 or 2), select, unpack
    assert case.plan.launches() == want, f"launches={case.plan.launches()}, but should be {want} [{case.id}]"
    case.plan.run_frame()
    wp.synchronize_device(DEVICE)
    case.check_frame()


@pytest.mark.parametrize("layout", LAYOUTS, ids=[f"mesh{m}-normals{n}" for m, n in LAYOUTS])
@pytest.mark.parametrize("dtype", DTYPES)
def test_fused_partial_layouts(wp, fused, dtype, layout):
    case = Case(wp, fused, "frame", dtype, 93, "tiny", layout)
    assert set(case.plan.stages) == set(case.layout.stages), f"stages={sorted(case.plan.stages)} [{case.id}]"
    case.plan.run_frame()
    case.check_frame()
    for stage in case.layout.stages:  # and each stage alone, on its span
        case.poison()
        case.write("rotations", case.rotations)
        if "textures" in case.buffers:
            case.write("textures", case.textures[case.layout.span("unpack")])
        if stage in ("deform", "select"):
            case.write("weights", case.want["weights"])
        if stage == "unpack":
            case.write("index", case.want["index"][case.layout.span("unpack")])
            case.plan.run("unpack")
            case.check_textures(case.want["index"][case.layout.span("unpack")])
            continue
        case.plan.run(stage)
        {"inference": case.check_weights, "deform": case.check_deform, "select": case.check_index}[stage]()


@pytest.mark.parametrize("players, mesh", ((37, "tiny"), (93, "1k")))
@pytest.mark.parametrize("dtype", DTYPES)
def test_fused_cooperative_lanes(wp, fused, cpu_blocks, dtype, players, mesh):
    """Blocks of fused.THREADS lanes, as on CUDA: every stage alone, then the frame."""
    for stage in STAGES:
        run_stage(Case(wp, fused, f"lanes-{stage}", dtype, players, mesh, block_dim=fused.THREADS), stage)
    case = Case(wp, fused, "lanes-frame", dtype, players, mesh, (players, players - 5), block_dim=fused.THREADS)
    case.plan.run_frame()
    case.check_frame()


def test_frame_equals_stages(wp, fused):
    """The frame writes what the stages write one by one, bit for bit."""
    case = Case(wp, fused, "merged", "float32", 93, "tiny")
    case.plan.run_frame()
    frame = {name: case.read(name) for name in ("weights", "positions", "normals", "index", "textures")}
    case.poison()
    case.write("textures", case.textures)
    for stage in STAGES:
        case.plan.run(stage)
    for name, value in frame.items():
        np.testing.assert_array_equal(case.read(name), value, err_msg=f"{name} [{case.id}]")
    owners = {stage: len(launches) for stage, launches in case.plan.frame}
    assert owners == {"inference": 1, "deform": 2, "select": 1, "unpack": 1}, f"frame={owners}"


@pytest.mark.parametrize("rows, ppt", ((8, 4), (3, 2), (1, 1)))
@pytest.mark.parametrize("lanes", (False, True), ids=("one-lane", "lanes"))
@pytest.mark.parametrize("dtype", ("float64", "float32"))
def test_block_shapes_match_the_reference(wp, fused, dtype, lanes, rows, ppt):
    """Players a block of the inference kernel and players a thread of the skinning kernel
    (chosen by size in a run: fused.mlp_rows, fused.deform_ppt) at every shape, over player
    counts that leave partial blocks, with one lane a block and with THREADS lanes."""
    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = lanes
    try:
        case = Case(wp, fused, f"shape-r{rows}-t{ppt}-{lanes}", dtype, 37, "1k",
                    block_dim=fused.THREADS if lanes else None)
        case.plan = fused.FusedPlan(wp, case.device, dtype, case.model, case.layout, case.buffers, drama=DRAMA,
                                    decay=DECAY, block_dim=case.plan.block_dim, mlp_rows=rows, deform_ppt=ppt)
        k = case.plan.k
        assert k["inference"].rows == rows and k["deform"].ppt == ppt
        case.plan.run("inference")
        case.check_weights()
        case.write("weights", case.want["weights"])
        case.plan.run("deform")
        case.check_deform()
    finally:
        wp.config.enable_cpu_blocks = before


def test_inference_with_a_lane_per_part_of_each_sum(wp, fused, cpu_blocks):
    """The inference kernel's CUDA block (fused.HIDDEN_PARTS lanes a hidden unit) on CPU
    lanes: every part written and added once."""
    case = Case(wp, fused, "parts", "float32", 37, "tiny")
    threads = fused.infer_kernels("float32", 128, case.model.components, 8).threads
    assert threads == fused.HIDDEN_PARTS * 128
    for rows, parts in ((1, fused.HIDDEN_PARTS), (8, fused.HIDDEN_PARTS), (8, 1), (3, 1)):
        case.poison()
        case.write("rotations", case.rotations)
        plan = fused.FusedPlan(wp, case.device, "float32", case.model, case.layout, case.buffers, drama=DRAMA,
                               decay=DECAY, block_dim=threads if parts > 1 else fused.THREADS, mlp_rows=rows,
                               mlp_parts=parts)
        assert plan.k["inference"].parts == parts
        plan.run("inference")
        case.check_weights()


@pytest.mark.parametrize("decay", (0.0, DECAY))
@pytest.mark.parametrize("dtype", ("float32", "float16"))
def test_unpack_texels_a_thread_write_the_same_bits(wp, fused, dtype, decay):
    """fused.UNPACK_TEXELS texels a thread (all reads, then all writes) and one texel a
    thread (the fallback for other map widths) write the same bits, valid selection or not."""
    case = Case(wp, fused, "texels", dtype, 21, "tiny", decay=decay)
    index = case.want["index"].copy()
    index[[3, 17]] = [-1, len(case.model.db_keys)]  # no valid selection: NaN texels
    got = {}
    for texels in (fused.UNPACK_TEXELS, 1):
        case.write("textures", case.textures)
        case.write("index", index)
        plan = fused.FusedPlan(wp, case.device, dtype, case.model, case.layout, case.buffers, decay=decay,
                               unpack_texels=texels)
        assert plan.k["unpack"].texels == texels
        plan.run("unpack")
        got[texels] = case.read("textures")
    np.testing.assert_array_equal(got[1], got[fused.UNPACK_TEXELS])
    assert np.isnan(got[1][[3, 17]]).all() and np.isfinite(np.delete(got[1], [3, 17], axis=0)).all()
    ok = np.ones(len(index), bool)
    ok[[3, 17]] = False
    want = ref.unpack(case.want["index"], case.model, case.textures, decay)
    tol = TOLERANCES[dtype]["textures"]
    assert np.abs(got[1][ok] - want[ok]).max() <= tol


def test_block_shapes_follow_the_player_count(fused):
    assert fused.mlp_rows(1) == fused.mlp_rows(fused.MLP_ONE_ROW_PLAYERS) == 1
    assert fused.mlp_rows(fused.MLP_ONE_ROW_PLAYERS + 1) == fused.MLP_ROWS
    assert fused.deform_ppt(93) == 1 and fused.deform_ppt(fused.DEFORM_PPT_PLAYERS + 1) == fused.DEFORM_PPT
    blocks = fused.MLP_SPLIT_BLOCKS
    assert fused.mlp_parts(blocks * 8, 8) == fused.HIDDEN_PARTS and fused.mlp_parts(blocks * 8 + 1, 8) == 1


def test_skin_grid_orders_agree(wp, fused):
    """The skinning grid, players fastest (the default) or vertex chunks fastest, writes
    the same bits."""
    case = Case(wp, fused, "grid", "float32", 40, "1k")
    case.write("weights", case.want["weights"])
    fused.FusedPlan(wp, case.device, "float32", case.model, case.layout, case.buffers).run("deform")
    first = {name: case.read(name) for name in ("offsets", "positions", "normals")}
    case.check_deform()
    case.poison()
    case.write("rotations", case.rotations)
    case.write("weights", case.want["weights"])
    fused.FusedPlan(wp, case.device, "float32", case.model, case.layout, case.buffers, players_fast=False).run("deform")
    for name, value in first.items():
        np.testing.assert_array_equal(case.read(name), value, err_msg=f"{name} [{case.id}]")


# ----------------------------------------------------------------------------- model variants
@pytest.mark.parametrize("activation", ["relu", "tanh", "gelu", "silu"])
def test_fused_activations_and_uneven_layers(wp, fused, activation):
    """Three hidden layers of uneven widths (zero-padded to one tile width) and K = 20."""
    case = Case(wp, fused, f"mlp-{activation}", "float64", 45, "tiny", hidden=(64, 96, 128), activation=activation,
                components=20)
    run_stage(case, "inference")
    case = Case(wp, fused, f"mlp-{activation}-frame", "float64", 45, "tiny", hidden=(64, 96, 128),
                activation=activation, components=20)
    case.plan.run_frame()
    case.check_frame()


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_fused_uint16_codes_and_decay_zero(wp, fused, dtype):
    """uint16 VQ indices; decay 0 is a copy that never reads the previous (poisoned) map."""
    case = Case(wp, fused, "codes16", dtype, 20, "tiny", decay=0.0, codebook=300)
    assert case.model.vq_indices.dtype == np.uint16
    case.write("textures", np.full(case.buffers["textures"].shape, np.nan))
    case.plan.run_frame()
    case.check_frame()


def test_select_ties_go_to_the_lowest_index(wp, fused, cpu_blocks):
    """Equal keys: the lowest index wins, whichever lanes hold them; non-finite weights
    select nothing (index -1, textures NaN) instead of a plausible key."""
    for block_dim in (None, fused.THREADS):
        case = Case(wp, fused, "ties", "float64", 6, "tiny", block_dim=block_dim)
        keys = case.model.db_keys
        for dup in (5, 77, 100, 127):  # spread over lanes 5..127 of one block
            keys[dup] = keys[3 if dup < 100 else 70]
        case.plan = fused.FusedPlan(wp, case.device, "float64", case.model, case.layout, case.buffers, drama=DRAMA,
                                    decay=DECAY, block_dim=block_dim)
        w = np.repeat(keys[[77, 127, 5, 100, 3, 70]], 1, axis=0)
        w[5] = np.nan
        case.write("weights", w)
        case.plan.run("select")
        np.testing.assert_array_equal(case.read("index"), [3, 70, 3, 70, 3, -1], err_msg=f"block_dim={block_dim}")
        case.plan.run("unpack")
        tex = case.read("textures")
        assert np.isnan(tex[5]).all() and np.isfinite(tex[:5]).all(), f"textures of a failed select [{case.id}]"


def test_weld_adjacency_matches_reference_normals(fused):
    """The CSR gather sums what the reference's incidence matrix sums (the seam included)."""
    model = random_model("1k", seed=11)
    rng = np.random.default_rng(11)
    x = model.rest + rng.normal(0.0, 2e-3, size=model.rest.shape)
    start, corners = fused.weld_adjacency(model.faces, model.weld)
    e1, e2 = x[corners[:, 1]] - x[corners[:, 0]], x[corners[:, 2]] - x[corners[:, 0]]
    sums = np.add.reduceat(np.cross(e1, e2), start[:-1], axis=0)[model.weld]
    got = sums / np.linalg.norm(sums, axis=-1, keepdims=True)
    np.testing.assert_allclose(got, vertex_normals(x, model.faces, model.weld), atol=1e-12)
    seam = model.weld != np.arange(len(model.weld))
    np.testing.assert_array_equal(got[seam], got[model.weld[seam]])
    # The padded rows hold the same triples in the same order, then (0, 0, 0).
    adj = fused.padded_adjacency(model.faces, model.weld)
    counts = np.diff(start)
    assert adj.shape == (len(counts), fused._round_up(counts.max(), fused.MAXF_ALIGN), 3)
    for u in (0, int(np.argmax(counts)), len(counts) - 1):
        np.testing.assert_array_equal(adj[u, : counts[u]], corners[start[u] : start[u + 1]])
        assert not adj[u, counts[u] :].any()


def test_allocations_and_plan_shape(wp, fused):
    case = Case(wp, fused, "alloc", "float16", 7, "tiny")
    plan = case.plan
    # float16 positions are float32 buffers of the runtime (WIDE_BUFFERS): no workspace of the plan's own
    assert set(plan.allocations) == {"mlp", "basis", "mesh", "keys", "db"}, plan.allocations
    assert plan.per_player == {}
    assert {s: len(v) for s, v in plan.stages.items()} == {"inference": 1, "deform": 2, "select": 1, "unpack": 1}
    normals_only = Case(wp, fused, "alloc", "float32", 7, "tiny", (0, 7)).plan
    assert set(normals_only.allocations) == {"mlp", "keys", "db"}, normals_only.allocations
    assert normals_only.launches() == 3
    assert set(normals_only.k) == {"inference", "select", "unpack"}, "only the layout's kernels are built"


def test_wide_textures_where_the_filter_needs_them(wp, fused):
    """float16 at decay 0.99: the textures are float32 buffers (backends.base.filter_resolves)
    and the plan writes them with its float32-texture kernel."""
    case = Case(wp, fused, "wide", "float16", 9, "tiny", decay=0.99)
    assert case.buffers["textures"].dtype == wp.float32 and case.buffers["rotations"].dtype == wp.float32
    case.plan.run_frame()
    case.check_frame()


# ----------------------------------------------------------------------------- dynamics
def _dynamic_cases():
    """The conformance suite's dynamics cases (the stage alone at 1, 93 and 1024 players from
    random states of moving, cold and teleported players; a dynamic layout's whole frame) on
    the warp runtime with the fused plan, in order and forked."""
    from swishbench.testing import conformance_params

    out = []
    for options in ({"fused": True}, {"fused": True, "fork": True}):
        for p in conformance_params("warp", devices=(DEVICE,), dtypes=("float32", "float16"), options=options):
            case = p.values[0]
            if case.stage == "dynamics" or (case.layout is not None and len(case.layout) > 2):
                out.append(p)
    return out


@pytest.mark.parametrize("case", _dynamic_cases())
def test_fused_plan_runs_the_dynamics_stage_as_the_reference(case):
    from swishbench.testing import check_stage

    check_stage(case)


def test_fused_dynamic_frames_forked_or_not_carry_the_state_as_the_per_stage_plan(wp):
    """A scene's dynamic players in the fused plan, frame after frame (graph replays on
    CUDA, the state carried): forked (after the dynamics stage) writes the in-order fused
    frame's bits (on Warp's CPU device fork runs in order); both stay within float32's
    tolerance of the per-stage plan (whose inference sums in another order), weights, state
    and positions; and the mesh moves with the state (not a stateless frame of its pose)."""
    from swishbench.backends import get_backend
    from swishbench.testing.models import random_dynamics_state

    backend = get_backend("warp")
    model = random_model("tiny", seed=77)
    rng = np.random.default_rng(77)
    players = 40
    layout = Layout(players, 30, 20, dynamic=20, dynamic_start=5)
    poses = [random_rotations(players, rng, limit_deg=20.0) for _ in range(3)]
    state = random_dynamics_state(poses[0][5:25], model.dynamics, rng)
    tex = random_textures(20, model, rng)
    runs = {}
    for name, options in (("stages", {}), ("fused", {"fused": True}), ("forked", {"fused": True, "fork": True})):
        rt = backend.runtime(model, DEVICE, "float32", players, decay=0.25, options=options, layout=layout)
        rt.poison()
        rt.write("state", state)
        rt.write("textures", tex)
        out = []
        for q in poses:
            rt.set_rotations(q)
            rt.frame()
            rt.synchronize()
            out.append({n: rt.read(n) for n in ("weights", "state", "positions", "index", "textures")})
        runs[name] = out
    tol = TOLERANCES["float32"]
    for k in range(len(poses)):
        fused, forked, stages = runs["fused"][k], runs["forked"][k], runs["stages"][k]
        for name in fused:
            np.testing.assert_array_equal(forked[name], fused[name], err_msg=f"frame {k}: {name}")
        w = stages["weights"]
        assert np.abs(fused["weights"] - w).max() <= tol["weights"] * np.abs(w).max(), f"frame {k}"
        assert np.abs(fused["positions"] - stages["positions"]).max() <= tol["positions"], f"frame {k}"
        assert np.abs(fused["state"] - stages["state"]).max() <= tol["weights"] * np.abs(stages["state"]).max()
        assert np.isfinite(fused["textures"]).all()
    stateless = ref.deform(ref.inference(poses[2], model), poses[2], model)[0]
    assert np.abs(runs["fused"][2]["positions"][5:25] - stateless[5:25]).max() > 1e-4
