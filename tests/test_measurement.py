"""Measurement that does not mislead: rooflines against fair peaks, fixed vs marginal
cost, a test split without leakage, accuracy with confidence intervals, device memory
as each column's own delta, and transfers that skip the float64 detour."""

import numpy as np
import pytest

from swishbench.config import PoseConfig
from swishbench.harness.measure import accuracy, device_memory, roofline
from swishbench.harness.stats import cost_fit
from swishbench.pipeline.bake.poses import sample_poses
from swishbench.rig import JointLimits

RATES = {"cache_limit_bytes": 1 << 20, "copy_cache_bytes_per_s": 100e9, "copy_dram_bytes_per_s": 10e9,
         "flops_per_s": {"float32": 1e11, "float64": 5e10}, "launch_latency_s": 2e-6, "graph_node_latency_s": 1e-6}


def test_roofline_uses_the_working_set_and_precision_and_rejects_fractions_over_100_percent():
    work = {"small": (1e5, 1e6), "big": (1e8, 1e6)}
    small = roofline.fractions(work, "small", 10.0, RATES, "float32 (float16 storage)", launches=3, mode="graph")
    assert small["working_set"] == "cache" and small["bandwidth_fraction"] == pytest.approx(1e5 / 1e-5 / 100e9)
    assert small["compute_fraction"] == pytest.approx(1e6 / 1e-5 / 1e11) and small["precision"] == "float32"
    assert small["floor_us"] == pytest.approx(3.0) and small["valid"]
    big = roofline.fractions(work, "big", 1000.0, RATES, "float64", launches=1, mode="eager")
    assert big["working_set"] == "dram" and big["floor_us"] == pytest.approx(2.0)
    over = roofline.fractions(work, "big", 5000.0 * 1e-3, RATES, "float64")  # 1e8 B in 5 us: 20 TB/s
    assert not over["valid"] and "bandwidth" in over["invalid"]


def test_roofline_counts_follow_the_reference_arithmetic():
    assert roofline.SKIN_FLOPS_PER_VERTEX == 141  # 5 joint matrices and translations blended, A x + b
    from swishbench.backends.base import Layout
    from swishbench.harness.scene.players import AssetPlayers
    from swishbench.testing import random_model

    m = random_model("tiny")
    ap = AssetPlayers("a", (), Layout(3, 3, 3))
    work = roofline.stage_work(m, ap, "float32", decay=0.0)
    n, f, k = len(m.rest), len(m.faces), m.components
    expect = 3 * ((2 * k + 1) * 3 * n + 141 * n + 24 * f + 9 * n + 400)
    assert work["deform"][1] == pytest.approx(expect)
    blend = roofline.stage_work(m, ap, "float32", decay=0.5)["unpack"]
    assert blend[1] > work["unpack"][1] and blend[0] > work["unpack"][0]  # blending reads the previous texture
    # ... in place: the bytes it moves double, its footprint does not
    assert blend[2] == work["unpack"][2] == work["unpack"][0] < blend[0]
    assert work["deform"][2] == work["deform"][0]


def test_roofline_tier_follows_the_footprint_not_the_bytes_moved():
    # 1.5 MB moved in place over a 0.75 MB footprint: the 1 MiB cache tier
    work = {"in_place": (1.5e6, 1.0, 0.75e6), "moved": (1.5e6, 1.0)}
    assert roofline.fractions(work, "in_place", 100.0, RATES, "float32")["working_set"] == "cache"
    assert roofline.fractions(work, "moved", 100.0, RATES, "float32")["working_set"] == "dram"


def test_roofline_has_an_l3_tier_between_the_l2s_and_dram():
    rates = dict(RATES, copy_llc_bytes_per_s=40e9, llc_limit_bytes=64 << 20)
    work = {"l2": (5e5, 1.0), "l3": (6e6, 1.0), "dram": (1e8, 1.0)}
    tiers = {k: roofline.fractions(work, k, 1000.0, rates, "float32") for k in work}
    assert {k: v["working_set"] for k, v in tiers.items()} == {"l2": "cache", "l3": "llc", "dram": "dram"}
    assert tiers["l3"]["peak_copy_bytes_per_s"] == 40e9 and tiers["l3"]["bandwidth_fraction"] == pytest.approx(0.15)
    # 6 MB in 200 us: over DRAM's 10 GB/s, within the L3's 40
    assert roofline.fractions(work, "l3", 200.0, rates, "float32")["valid"]
    no_l3 = roofline.fractions(work, "l3", 200.0, RATES, "float32")
    assert no_l3["working_set"] == "dram" and not no_l3["valid"]


def test_cpu_rates_take_each_probe_once_a_run_per_thread_count(monkeypatch):
    calls = []

    def copy(threads, total_bytes, reps, buffers=None):
        calls.append(("copy", threads, total_bytes, buffers is not None))
        return 1e9 * threads

    def gemm(dtype, threads):
        calls.append(("gemm", dtype, threads))
        return 1e10 * threads

    monkeypatch.setattr(roofline, "_parallel_copy", copy)
    monkeypatch.setattr(roofline, "_gemm_rate", gemm)
    monkeypatch.setattr(roofline, "copy_buffers", lambda n: (np.ones(1), np.ones(1)))
    monkeypatch.setattr(roofline, "cpu_cache_bytes", lambda: {"l2_per_core": 2 << 20, "llc": 256 << 20})
    measured = {}
    a = roofline.cpu_rates(2, ("float32",), measured=measured)
    b = roofline.cpu_rates(2, ("float32", "float64"), measured=measured)  # another backend, same threads
    c = roofline.cpu_rates(1, ("float32",), measured=measured)
    assert a["copy_dram_bytes_per_s"] == b["copy_dram_bytes_per_s"] == 2e9 and c["copy_dram_bytes_per_s"] == 1e9
    assert b["flops_per_s"] == {"float32": 2e10, "float64": 2e10} and c["flops_per_s"] == {"float32": 1e10}
    cache, dram, llc = 512 << 10, 1 << 30, 32 << 20  # source bytes (cache: of the 2-thread probe)
    assert sorted(calls) == sorted([("copy", 2, cache, False), ("copy", 2, dram, True), ("copy", 2, llc, False),
                                    ("gemm", "float32", 2), ("gemm", "float64", 2),
                                    ("copy", 1, cache // 2, False), ("copy", 1, dram, True), ("copy", 1, llc, False),
                                    ("gemm", "float32", 1)])
    assert a["llc_limit_bytes"] == 2 * llc and a["copy_llc_bytes_per_s"] == 2e9
    assert any(k[0] == "buffers" for k in measured)  # the DRAM buffers, shared by both thread counts
    roofline.release_buffers(measured)
    assert not any(k[0] == "buffers" for k in measured) and ("copy_dram", 2) in measured


def test_copy_buffers_are_touched_and_non_zero():
    src, dst = roofline.copy_buffers(1 << 16)
    assert src.nbytes == dst.nbytes == 1 << 16 and (src == 1.5).all() and (dst == src).all()
    assert roofline._parallel_copy(2, 1 << 16, 2, buffers=(src, dst)) > 0
    assert (src == 1.5).all()  # the in-place pattern (x *= 1) leaves the reused buffers as they were


def test_cost_fit_recovers_fixed_and_marginal_cost():
    players = [1, 22, 93, 1024]
    fit = cost_fit.fit(players, [40.0 + 0.5 * p for p in players])
    assert fit["fixed_us"] == pytest.approx(40.0) and fit["per_player_us"] == pytest.approx(0.5)
    assert fit["r2"] == pytest.approx(1.0) and fit["per_player_stderr_us"] == pytest.approx(0.0, abs=1e-9)
    two = cost_fit.fit([1, 3], [10.0, 14.0])
    assert (two["fixed_us"], two["per_player_us"], two["per_player_stderr_us"]) == (8.0, 2.0, None)
    assert cost_fit.fit([5, 5], [1.0, 2.0]) is None


def test_split_is_by_trajectory_and_the_quick_asset_tests_on_100_poses():
    from swishbench.config import load_config

    cfg = load_config("quick.toml").poses
    limits = JointLimits.from_degrees((-12, 12), (-8, 8))
    poses = sample_poses(cfg, limits)
    assert int(poses.split.sum()) >= 100
    for t in np.unique(poses.trajectory):
        assert len(set(poses.split[poses.trajectory == t])) == 1  # a trajectory is wholly train or test
    anim = poses.source == 0
    assert 0 < len(np.unique(poses.trajectory[anim & (poses.split == 1)])) < cfg.animations
    frames = poses.frame[anim & (poses.trajectory == poses.trajectory[anim][0])]
    assert np.array_equal(frames, np.arange(cfg.animation_frames))
    leaky = sample_poses(cfg.model_copy(update={"split": "random"}), limits)
    mixed = [t for t in np.unique(leaky.trajectory[leaky.source == 0]) if len(set(leaky.split[leaky.trajectory == t])) > 1]
    assert mixed  # the old random split puts frames of one animation on both sides


def test_trajectory_split_keeps_a_trajectory_per_source_for_training():
    poses = sample_poses(PoseConfig(animations=1, animation_frames=4, sobol=3, test_fraction=0.9),
                         JointLimits.from_degrees((-12, 12), (-8, 8)))
    assert not poses.split[poses.source == 0].any()  # the only animation stays in training
    assert poses.split[poses.source == 1].sum() == 2


def _part(rng, source, n=10, verts=5):
    d = rng.uniform(0.0, 2e-3, size=(n, verts))
    return {"poses": n, "source": np.full(n, source), "vertex_sq": (d ** 2).sum(1), "vertex_n": verts,
            "vertex_max": d.max(1), "ref_vertex_max": 1e-9, "normal_mean": rng.uniform(0.5, 1.5, n),
            "normal_max": rng.uniform(2, 4, n), "ref_normal_max": 0.0, "ref_normal_mean": 0.0}


def test_accuracy_combines_per_source_with_confidence_intervals():
    rng = np.random.default_rng(0)
    parts = [_part(rng, 0), _part(rng, 1, n=30)]
    out = accuracy.combine(parts)
    assert out["test_poses"] == 40 and set(out["by_source"]) == {"animation", "sobol"}
    lo, hi = out["vertex_rmse_ci_mm"]
    assert lo < out["vertex_rmse_mm"] < hi
    sq = np.concatenate([p["vertex_sq"] for p in parts])
    assert out["vertex_rmse_mm"] == pytest.approx(1e3 * np.sqrt(sq.sum() / (40 * 5)))
    assert out["by_source"]["animation"]["poses"] == 10
    nlo, nhi = out["normal_mean_ci_deg"]
    assert nlo < out["normal_mean_deg"] < nhi


def test_device_memory_delta_is_the_columns_own():
    before = {"device_used": 1000, "torch_allocated": 100, "torch_reserved": 200, "warp_mempool": 5}
    after = {"device_used": 1600, "torch_allocated": 300, "torch_reserved": 400, "torch_peak": 900, "warp_mempool": 5}
    got = device_memory.delta(before, after)
    assert got == {"device_used": 600, "torch_allocated": 200, "torch_reserved": 200, "warp_mempool": 0,
                   "torch_peak": 800, "allocated": 200}
    assert device_memory.delta({}, {}) == {}


def test_a_transfer_reads_the_host_buffer_in_place_in_its_own_dtype():
    from swishbench.backends.placement import build_runtime
    from swishbench.kernels import numpy_runtime as ref
    from swishbench.testing import random_model, random_rotations

    model = random_model("tiny", seed=5)
    q = random_rotations(7, np.random.default_rng(5))
    rt = build_runtime(model, {"inference": "numba:cpu", "deform": "numpy:cpu", "select": "numpy:cpu",
                               "unpack": "numpy:cpu"}, 7, dtype={"numba:cpu": "float32", "numpy:cpu": "float64"})
    numba = rt.parts["numba:cpu"]
    numba.read = lambda name: (_ for _ in ()).throw(AssertionError("transfer went through read()"))
    rt.set_rotations(q)
    rt.frame()
    want = ref.inference(q, model)
    got = rt.parts["numpy:cpu"].read("weights")
    assert np.abs(got - want).max() <= 2e-4 * np.abs(want).max()
    assert got.dtype == np.float64 and rt.step_mode("frame") == "host"
    assert rt.compute_precision()["inference"].startswith("float32")
