"""Warp backend: cloth step against numpy, tiles and activations, allocations, capabilities.

The runtime conformance cases of warp run in tests/test_conformance.py with every backend."""

import numpy as np
import pytest

pytest.importorskip("warp")

from swishbench.backends import get_backend  # noqa: E402
from swishbench.backends.base import ALLOCATION_NAMES, CapabilityError  # noqa: E402
from swishbench.config import SolverConfig  # noqa: E402
from swishbench.kernels import numpy_runtime as ref  # noqa: E402
from swishbench.pipeline.bake.cloth import build_cloth_model  # noqa: E402
from swishbench.testing import TOLERANCES  # noqa: E402
from swishbench.testing.models import random_model, random_rotations, random_textures  # noqa: E402
from swishbench.testing.solver import SOLVER_TOL_M, collider_case, run_frames, sheet, static_kinematics  # noqa: E402

# The warp solver runs numba's floating-point operations in the same order with
# contraction off; the same per-pose bound as numba.
WARP_TOL_M = SOLVER_TOL_M


@pytest.fixture(scope="module")
def warp_backend():
    return get_backend("warp")


# ----------------------------------------------------------------------------- bake
def test_warp_hanging_cloth_without_colliders_matches_numpy(warp_backend):
    """No capsules or boxes (empty kinematic arrays); damping changes between frames."""
    sim, colliders = sheet()
    model = build_cloth_model(sim, colliders, SolverConfig(damping=4.0))
    x0 = np.repeat(model.rest[None], 2, axis=0)
    x0[1] += np.random.default_rng(0).normal(0, 1e-3, x0[1].shape) * (model.inv_mass > 0)[:, None]
    kin = static_kinematics(model, 2)
    results = []
    for solver in (get_backend("numpy").cloth_solver(model), warp_backend.cloth_solver(model, "cpu")):
        x, v = x0.copy(), np.zeros_like(x0)
        for frame in range(10):
            solver.frame(x, v, kin, 4.0 if frame < 5 else 1.0)
        results.append(x)
    assert np.abs(results[1] - results[0]).max() <= WARP_TOL_M
    assert np.all(results[1][:, model.pinned] == model.rest[model.pinned])


def test_warp_solver_batch_independent(warp_backend):
    """A pose's result does not depend on its batch (the solver re-sizes per batch)."""
    model, kin, x0 = collider_case(batch=3)
    solver = warp_backend.cloth_solver(model, "cpu")
    full, _ = run_frames(solver, kin, x0, frames=5)
    one = {k: a[:, 1:2].copy() for k, a in kin.items()}
    single, _ = run_frames(solver, one, x0[1:2], frames=5)
    assert np.array_equal(single[0], full[1])


# float32 rounding is amplified by contact and friction decisions over 20 frames of 4
# substeps: 0.007-0.19 mm seen per case on 12 seeds and sweeps (Warp CPU); the bound is
# 0.5 mm per pose, 0.1 % of the garment's 0.5 m, and velocities x dt likewise.
WARP_FLOAT32_TOL_M = 5e-4


def test_the_float32_kernels_keep_no_float64_kind():
    import re

    from swishbench.kernels import warp_xpbd_float32

    src = warp_xpbd_float32.source()
    assert not re.search(r"wp\.(float64|vec\d+d|mat\d+d|quatd|transformd|spatial_\w+d)\b", src)
    assert "float64" not in src and "64" not in src  # no float64 kind under any spelling
    assert src.count("wp.float32") >= 40  # the replacement happened


@pytest.mark.parametrize("seed,iterations", [(1, 1), (4, 2), (9, 1)])
def test_warp_float32_solver_matches_numpy_within_float32_rounding(warp_backend, seed, iterations):
    model, kin, x0 = collider_case(batch=4, seed=seed, iterations=iterations)
    want_x, want_v = run_frames(get_backend("numpy").cloth_solver(model), kin, x0)
    solver = warp_backend.cloth_solver(model, "cpu", precision="float32")
    assert solver.precision == "float32"
    x, v = run_frames(solver, kin, x0)
    assert np.isfinite(x).all() and x.dtype == np.float64
    diff = np.abs(x - want_x).max(axis=(1, 2))
    assert (diff <= WARP_FLOAT32_TOL_M).all(), diff
    assert np.abs(v - want_v).max() * model.dt <= WARP_FLOAT32_TOL_M
    assert diff.max() > 0.0  # float32, not float64 in disguise
    assert np.abs(want_x - x0).max() > 1e-3
    with pytest.raises(Exception, match="precision"):
        warp_backend.cloth_solver(model, "cpu", precision="float16")


# ----------------------------------------------------------------------------- runtime
def _frame_errors(rt, model, rotations, textures, drama, decay):
    weights = ref.inference(rotations, model, drama)
    positions, normals = ref.deform(weights, rotations, model)
    index = ref.select(weights, model.db_keys)
    rt.set_rotations(rotations)
    rt.write("textures", textures)
    rt.frame()
    rt.synchronize()
    got_index = rt.read("index")
    return {
        "weights": np.abs(rt.read("weights") - weights).max() / np.abs(weights).max(),
        "positions": np.abs(rt.read("positions") - positions).max(),
        "normals": np.abs(rt.read("normals") - normals).max(),
        "index": int(np.sum(got_index != index)),
        "textures": np.abs(rt.read("textures") - ref.unpack(got_index, model, textures, decay)).max(),
    }


@pytest.mark.parametrize("activation", ["relu", "gelu", "tanh", "silu"])
@pytest.mark.parametrize("tiles", [False, True])
def test_warp_activations_and_tiles(warp_backend, activation, tiles):
    """Every activation, per-element and tiled (wp.tile_matmul) dense layers, uint16 VQ codes."""
    rng = np.random.default_rng(11)
    model = random_model("tiny", activation=activation, hidden=(40, 24), codebook=300, seed=5)
    assert model.vq_indices.dtype == np.uint16
    rotations, textures = random_rotations(37, rng), random_textures(37, model, rng)
    rt = warp_backend.runtime(model, "cpu", "float32", 37, drama=0.8, decay=0.5, options={"tiles": tiles})
    assert rt.tiles == tiles
    err = _frame_errors(rt, model, rotations, textures, 0.8, 0.5)
    tol = TOLERANCES["float32"]
    assert err["weights"] <= tol["weights"], err
    assert err["positions"] <= tol["positions"], err
    assert err["normals"] <= tol["normals"], err
    assert err["textures"] <= tol["textures"], err


def test_warp_drama_one_is_identity_and_decay_zero_copies(warp_backend):
    """drama 1 leaves rotations untouched; decay 0 overwrites (even NaN) previous textures."""
    rng = np.random.default_rng(3)
    model = random_model("tiny", seed=3)
    rotations = random_rotations(5, rng)
    rt = warp_backend.runtime(model, "cpu", "float64", 5, drama=1.0, decay=0.0)
    rt.poison()
    err = _frame_errors(rt, model, rotations, np.full((5, *model.map_shape, 2), np.nan), 1.0, 0.0)
    assert err["weights"] < 1e-12 and err["positions"] < 1e-12 and err["index"] == 0
    assert err["textures"] == 0.0


def test_warp_allocations_and_compile_time(warp_backend):
    model = random_model("tiny", seed=2)
    rt = warp_backend.runtime(model, "cpu", "float16", 7)
    names = {a.name for a in rt.allocations.entries}
    # no CUDA graph on cpu; the dynamics state and model: a layout with dynamic players only
    assert {v for k, v in ALLOCATION_NAMES.items() if k not in ("graph", "state", "dynamics")} <= names
    per_player = {a.name: a for a in rt.allocations.entries if a.count == 7}
    n = len(model.rest)
    assert per_player[ALLOCATION_NAMES["positions"]].single_bytes == n * 3 * 4  # world space: float32 (WIDE_BUFFERS)
    assert per_player[ALLOCATION_NAMES["offsets"]].single_bytes == n * 3 * 2  # float16
    assert per_player[ALLOCATION_NAMES["index"]].single_bytes == 4  # int32
    db = next(a for a in rt.allocations.entries if a.name == ALLOCATION_NAMES["db"])
    assert db.total_bytes == model.vq_bytes  # the compressed database, as stored
    assert rt.compile_seconds() >= 0.0
    assert rt.read("index").dtype == np.int64 and rt.read("weights").dtype == np.float64


def test_warp_unknown_option_is_an_error(warp_backend):
    from swishbench.errors import SwishbenchError

    with pytest.raises(SwishbenchError, match="unknown option.*cuda_grpah"):
        warp_backend.runtime(random_model("tiny", seed=4), "cpu", "float32", 2, options={"cuda_grpah": False})


def test_warp_rejects_bad_rotations(warp_backend):
    from swishbench.errors import PoseError

    model = random_model("tiny", seed=4)
    rt = warp_backend.runtime(model, "cpu", "float32", 2)
    q = random_rotations(2, np.random.default_rng(0))
    q[1, 2] *= 1.5
    with pytest.raises(PoseError, match="player 1, joint spine_2"):
        rt.set_rotations(q)


# ----------------------------------------------------------------------------- capabilities
def test_warp_capability_errors(warp_backend):
    model = random_model("tiny", seed=1)
    assert "one thread" in warp_backend.notes
    with pytest.raises(CapabilityError, match=r"backend 'warp', stage 'inference': dtype 'bfloat16' is not supported"):
        warp_backend.runtime(model, "cpu", "bfloat16", 4)
    if "cuda" in warp_backend.devices():
        pytest.skip("a CUDA device is available here")
    with pytest.raises(CapabilityError, match=r"backend 'warp', stage 'inference': device 'cuda' is not available"):
        warp_backend.runtime(model, "cuda", "float32", 4)
    sim, colliders = sheet(4)
    cloth = build_cloth_model(sim, colliders, SolverConfig())
    with pytest.raises(CapabilityError, match=r"backend 'warp', stage 'cloth_step': device 'cuda' is not available"):
        warp_backend.cloth_solver(cloth, "cuda")


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_warp_fused_option_runs_the_fused_plan_and_matches_the_reference(warp_backend, dtype):
    """options={"fused": True}: the runtime's stages and frame are the fused plan's launches
    (kernels/warp_fused.py), through the same contract (buffers, stage_sequence, frame)."""
    model = random_model("tiny", seed=31)
    rng = np.random.default_rng(31)
    q, tex = random_rotations(20, rng), random_textures(20, model, rng)
    rt = warp_backend.runtime(model, "cpu", dtype, 20, drama=1.3, decay=0.25, options={"fused": True})
    assert rt.fused and rt.launches("deform") == 2 and rt.launches("inference") == 1
    tol = TOLERANCES[dtype]
    for run in ("frame", "steps"):
        rt.poison()
        rt.set_rotations(q)
        rt.write("textures", tex)
        if run == "frame":
            rt.frame()
        else:
            for _, step in rt.stage_sequence():
                step()
        w = ref.inference(q, model, 1.3)
        pos, _ = ref.deform(w, q, model)
        assert np.abs(rt.read("weights") - w).max() <= tol["weights"] * np.abs(w).max()
        assert np.abs(rt.read("positions") - pos).max() <= tol["positions"]
        idx = rt.read("index")
        assert np.abs(rt.read("textures") - ref.unpack(idx, model, tex, 0.25)).max() <= tol["textures"]


def test_fused_fork_needs_the_fused_plan(warp_backend):
    from swishbench.errors import SwishbenchError

    with pytest.raises(SwishbenchError, match="option fork needs fused = true"):
        warp_backend.runtime(random_model("tiny"), "cpu", "float32", 4, options={"fork": True})


@pytest.mark.parametrize("players", [1, 93])
def test_fused_forked_frame_writes_the_in_order_frame_bits(warp_backend, players):
    """options fork: the fused frame on two streams (CUDA; captured as one graph with two
    branches) writes what the in-order fused frame writes, bit for bit, frame after frame
    (the temporal filter carries textures over). On Warp's CPU device fork runs in order.
    SWISHBENCH_DEVICES=cuda runs it on the GPU."""
    import os

    device = os.environ.get("SWISHBENCH_DEVICES", "cpu").split(",")[0]
    model = random_model("1k", seed=40 + players)
    rng = np.random.default_rng(40 + players)
    poses = [random_rotations(players, rng) for _ in range(3)]
    tex = random_textures(players, model, rng)
    runs = {}
    for fork in (False, True):
        rt = warp_backend.runtime(model, device, "float32", players, decay=0.25, options={"fused": True, "fork": fork})
        rt.poison()
        rt.write("textures", tex)
        out = []
        for q in poses:  # frame 1 is eager (and captured), frames 2-3 replay the graph
            rt.set_rotations(q)
            rt.frame()
            rt.synchronize()
            out.append({n: rt.read(n) for n in ("weights", "positions", "normals", "index", "textures")})
        runs[fork] = out
    for k, (plain, forked) in enumerate(zip(runs[False], runs[True])):
        for name in plain:
            np.testing.assert_array_equal(forked[name], plain[name], err_msg=f"frame {k}: {name} (P={players})")
    assert np.isfinite(runs[True][-1]["textures"]).all()


def test_slot_ring_reuses_a_group_only_after_waiting_for_its_copies():
    """The pinned ring's bookkeeping (warp_backend.SlotRing), with a stand-in for warp's
    events: entering a group records an event for the previous group if one of its slots
    was sent, and waits for this group's event if its copies were marked a lap ago; a
    group never sent is neither recorded nor waited for."""
    from swishbench.backends.warp_backend import SlotRing

    log = []

    made = []

    class FakeEvent:
        def __init__(self):
            self.id = len(made)
            made.append(self)
            log.append(("new", self.id))

    class Stream:
        def record_event(self, event):
            log.append(("record", event.id))

    class Device:
        stream = Stream()

    class FakeWarp:
        def Event(self, device):
            return FakeEvent()

        def synchronize_event(self, event):
            log.append(("wait", event.id))

    ring = SlotRing(FakeWarp(), Device(), 8, 4)  # groups 0 (slots 0-3) and 1 (4-7)

    def lap(send):
        log.clear()
        for k in range(8):
            i = ring.claim()
            assert i == k
            if send(i):
                ring.sent_slot(i)
        return list(log)

    # Entering group 1 marks group 0's copies.
    assert lap(lambda i: True) == [("new", 0), ("record", 0)]
    # Slot 0: group 1's copies marked, group 0's waited for; slot 4: group 0 was not sent
    # (nothing recorded), group 1's marks of slot 0 waited for before its slots are reused.
    assert lap(lambda i: i >= 4) == [("new", 1), ("record", 1), ("wait", 0), ("wait", 1)]
    # Nothing sent: group 1 (sent last lap) marked and waited for; group 0 never.
    assert lap(lambda i: False) == [("record", 1), ("wait", 1)]
    assert lap(lambda i: False) == []
    for n, group in ((3, 2), (4, 4), (2, 0)):
        with pytest.raises(ValueError, match="slot ring"):
            SlotRing(FakeWarp(), Device(), n, group)


def test_the_cuda_timer_flushes_four_times_the_l2(warp_backend):
    """WarpCudaEventTimer's cold-cache flush: the one rule of every GPU timer
    (base.gpu_flush_bytes), four times the L2 the CUDA driver reports (torch's figure too,
    where torch has CUDA)."""
    from swishbench.backends.warp_backend import WarpCudaEventTimer, cuda_l2_bytes

    if "cuda" not in warp_backend.devices():
        pytest.skip("needs CUDA")
    rt = warp_backend.runtime(random_model("tiny", seed=5), "cuda", "float32", 2)
    timer = rt.timer("deform")
    assert isinstance(timer, WarpCudaEventTimer)
    timer.flush()
    l2 = cuda_l2_bytes(rt._dev.ordinal)
    assert l2 and timer._device_state()["flush"].size * 4 == 4 * l2
    try:
        import torch
    except ImportError:
        return
    if torch.cuda.is_available():
        assert l2 == torch.cuda.get_device_properties(rt._dev.ordinal).L2_cache_size
