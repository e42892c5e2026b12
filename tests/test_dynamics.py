"""The dynamics stage: its reference step's rules (restart, clamps, drama), a learned model's
1000-frame rollout on every backend and dtype, the runtime's state buffer, reset and opt-in,
the model file, and training from a bake with dynamic animations."""

import dataclasses
import os

import numpy as np
import pytest
from conftest import tiny_config

from swishbench.backends import get_backend
from swishbench.backends.base import FRAME_STAGES, Layout
from swishbench.config import DynamicsLearnConfig
from swishbench.errors import SwishbenchError
from swishbench.kernels import numpy_dynamics as nd
from swishbench.kernels import numpy_runtime as ref
from swishbench.testing import TOLERANCES, random_rotations
from swishbench.testing.models import random_dynamics_state, random_model

# Every backend and dtype with the stage here (warp runs on the CPU, single-threaded);
# SWISHBENCH_DEVICES=cuda runs the device-parametrised ones on the GPU (torch, warp).
TARGETS = [("numpy", "float64"), ("numba", "float64"), ("numba", "float32"), ("torch", "float32"),
           ("torch", "float16"), ("torch", "bfloat16"), ("warp", "float64"), ("warp", "float32"), ("warp", "float16")]
DEVICES = tuple(os.environ.get("SWISHBENCH_DEVICES", "cpu").split(","))


def _devices(name):
    try:
        get_backend(name).framework_version()
        return [d for d in DEVICES if d in get_backend(name).devices()]
    except Exception:  # noqa: BLE001 - a framework that is not installed
        return []


TARGETS = [pytest.param(b, d, dev, id=f"{b}-{dev}-{d}") for b, d in TARGETS for dev in _devices(b)]


@pytest.fixture(scope="module")
def model():
    return random_model("tiny", components=8, seed=11)


def _step(model, rotations, state, weights=None):
    w = np.zeros((len(rotations), model.components)) if weights is None else weights
    return nd.dynamics(rotations, w, state, model.dynamics)


# ----------------------------------------------------------------------------- the reference's rules
def test_a_cold_or_teleported_player_restarts_as_if_it_had_stood_still(model):
    rng = np.random.default_rng(0)
    q = ref.validate_rotations(random_rotations(6, rng))  # as the stage reads them
    moving = random_dynamics_state(q, model.dynamics, rng)
    moving[:, -1] = 1.0
    still = moving.copy()
    k = model.components
    still[:, :2 * k] = 0.0
    still[:, 2 * k:2 * k + 12] = still[:, 2 * k + 12:2 * k + 24] = ref.features(q)
    cold = moving.copy()
    cold[:, -1] = 0.0
    teleported = moving.copy()
    teleported[:, 2 * k:2 * k + 12] += 3.0 * model.dynamics.teleport_rad
    broken_r = moving.copy()
    broken_r[:, 0] = np.nan  # a state that is not finite restarts too: a NaN never persists
    broken_f2 = moving.copy()
    broken_f2[:, 2 * k + 12] = np.inf  # (its f(t-1) finite: the jump test alone would not see it)
    want, want_state = _step(model, q, still)
    for state in (cold, teleported, broken_r, broken_f2):  # (the test's features round apart from the stage's own: 1e-17)
        got, got_state = _step(model, q, state)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
        np.testing.assert_allclose(got_state, want_state, rtol=0, atol=1e-15)
    moved, _ = _step(model, q, moving)
    assert np.abs(moved - want).max() > 1e-4  # a warm player's history does change its residual


def test_velocities_and_poses_past_the_trained_range_are_read_at_its_edge(model):
    d = model.dynamics
    rng = np.random.default_rng(1)
    q = ref.validate_rotations(random_rotations(4, rng, limit_deg=5.0))
    k = model.components
    f = ref.features(q)
    state = np.zeros((4, nd.state_width(k)))
    state[:, -1] = 1.0

    def with_velocity(v):  # f(t-1) = f - v / fps, f(t-2) = f(t-1): a constant push
        s = state.copy()
        s[:, 2 * k:2 * k + 12] = f - v / d.fps
        s[:, 2 * k + 12:2 * k + 24] = f - v / d.fps
        return s

    at_limit = _step(model, q, with_velocity(1.2 * d.velocity_limit))[0]  # just past it: read as the limit
    ten_x = _step(model, q, with_velocity(np.minimum(10 * d.velocity_limit, 0.9 * d.teleport_rad * d.fps)))[0]
    np.testing.assert_array_equal(ten_x, at_limit)
    big = dataclasses.replace(d, feature_min=d.feature_min - 1.0, feature_max=d.feature_max + 1.0)
    x_in = nd.model_input(*np.split(np.zeros((4, 2 * k)), 2, axis=1), f + 2.0, f + 2.0, f + 2.0, d)
    x_edge = nd.model_input(*np.split(np.zeros((4, 2 * k)), 2, axis=1), d.feature_max + 0 * f, d.feature_max + 0 * f,
                            d.feature_max + 0 * f, d)
    np.testing.assert_array_equal(x_in[:, -12:], x_edge[:, -12:])
    assert not np.array_equal(nd.model_input(*np.split(np.zeros((4, 2 * k)), 2, axis=1), f + 2.0, f + 2.0, f + 2.0,
                                             big)[:, -12:], x_in[:, -12:])


def test_the_residual_stays_inside_its_limits_whatever_the_input(model):
    rng = np.random.default_rng(2)
    q = random_rotations(64, rng, limit_deg=170.0)
    state = random_dynamics_state(q, model.dynamics, rng)
    state[:, :2 * model.components] *= 50.0  # a history far outside anything trained
    w, _ = _step(model, q, state)
    assert np.isfinite(w).all() and (np.abs(w) <= model.dynamics.residual_limit + 1e-15).all()


def test_the_drama_factor_scales_the_stateless_weights_only(model):
    rng = np.random.default_rng(3)
    q = random_rotations(5, rng)
    lay = Layout(5, 5, 5, dynamic=5)
    residuals = []
    for drama in (1.0, 1.7):
        rt = get_backend("numpy").runtime(model, players=5, drama=drama, layout=lay)
        rt.set_rotations(q)
        rt.inference()
        stateless = rt.read("weights")
        rt.dynamics()
        residuals.append(rt.read("weights") - stateless)
    np.testing.assert_allclose(residuals[1], residuals[0], atol=1e-15)


# ----------------------------------------------------------------------------- a learned model's rollout
def _oscillator(animations, frames, rng, k=4, fps=60.0):
    """Joint motions (A, T, 4, 4) and the residual a damped oscillator driven by the bones'
    velocities gives them (A, T, k): r(t) = 1.6 r(t-1) - 0.7 r(t-2) + B v(t) (poles 0.84)."""
    from swishbench.rig import angles_to_quats

    t = np.arange(frames) / fps
    hz = rng.uniform(0.5, 2.0, size=(animations, 1, 4, 2))
    phase = rng.uniform(0, 2 * np.pi, size=(animations, 1, 4, 2))
    angles = 0.2 * np.sin(2 * np.pi * hz * t[None, :, None, None] + phase)
    q = angles_to_quats(angles)
    f = np.stack([ref.features(q[a]) for a in range(animations)])
    v = np.diff(f, axis=1, prepend=f[:, :1]) * fps
    b = np.random.default_rng(7).normal(0.0, 2e-3, size=(12, k))
    r = np.zeros((animations, frames, k))
    for i in range(2, frames):
        r[:, i] = 1.6 * r[:, i - 1] - 0.7 * r[:, i - 2] + v[:, i] @ b
    return q, r


@pytest.fixture(scope="module")
def learned():
    """A dynamics model trained on 12 rollouts of 4 s of the oscillator, and 3 held-out
    animations of 1000 frames (16.7 s at 60 fps) with their true residuals."""
    from swishbench.pipeline.learn.dynamics import fit_dynamics

    rng = np.random.default_rng(5)
    q, r = _oscillator(12, 240, rng)
    cfg = DynamicsLearnConfig(hidden=[16], iterations=150, learning_rate=1e-2)
    dyn, report = fit_dynamics(lambda rot: np.zeros((len(rot), 4)), lambda o: o,
                               {"rotations": q, "offsets": r, "fps": 60.0}, cfg)
    test_q, test_r = _oscillator(3, 1000, np.random.default_rng(6))
    base = random_model("tiny", components=4, seed=3)
    return dataclasses.replace(base, dynamics=dyn), test_q, test_r, report


def _rollout(backend, dtype, device, model, q):
    """The stage alone, frame by frame, from a cold start: residuals (T, P, K)."""
    p = q.shape[0]
    rt = get_backend(backend).runtime(model, device, dtype, p, layout=Layout(p, p, p, dynamic=p))
    zeros = np.zeros((p, model.components))
    out = np.empty((q.shape[1], p, model.components))
    for i in range(q.shape[1]):
        rt.set_rotations(q[:, i])
        rt.write("weights", zeros)
        rt.dynamics()
        out[i] = rt.read("weights")
    return out


def test_a_learned_model_halves_the_error_and_is_as_good_after_1000_frames(learned):
    model, q, r, report = learned
    got = np.swapaxes(nd.rollout(np.swapaxes(q, 0, 1), np.zeros((q.shape[1], 3, 4)), model.dynamics), 0, 1)
    err = np.sqrt(np.mean((got - r) ** 2, axis=(0, 2)))  # per frame
    stateless = np.sqrt(np.mean(r[:, 100:] ** 2))
    assert np.sqrt(np.mean(err[100:] ** 2)) < 0.5 * stateless, report
    assert np.sqrt(np.mean(err[900:] ** 2)) <= 1.5 * np.sqrt(np.mean(err[:100] ** 2))


@pytest.mark.parametrize("backend, dtype, device", TARGETS)
def test_the_1000_frame_rollout_holds_on_every_backend_and_dtype(learned, backend, dtype, device):
    from swishbench.harness.measure.dtype_bounds import BOUNDS
    from swishbench.harness.stress import DYNAMIC_DRIFT

    model, q, r, _ = learned
    got = _rollout(backend, dtype, device, model, q)
    assert np.isfinite(got).all(), f"{backend} {dtype}: a rollout frame is not finite"
    want = nd.rollout(np.swapaxes(q, 0, 1), np.zeros((q.shape[1], 3, 4)), model.dynamics)  # the reference's own
    drift = np.abs(got - want).max() / np.abs(want).max()
    assert drift <= DYNAMIC_DRIFT * BOUNDS[dtype]["weights_rel"], f"{backend} {dtype}: {drift:.3g} from the reference"
    err = np.sqrt(np.mean((np.swapaxes(got, 0, 1) - r) ** 2, axis=(0, 2)))
    early, late = np.sqrt(np.mean(err[:100] ** 2)), np.sqrt(np.mean(err[900:] ** 2))
    assert late <= 1.5 * early, f"{backend} {dtype}: frames 901-1000 {late:.3g} against frames 1-100 {early:.3g}"


# ----------------------------------------------------------------------------- the runtime
def test_a_layout_without_dynamic_players_pays_nothing(model):
    rt = get_backend("numpy").runtime(model, players=4)
    assert "dynamics" not in rt.layout.stages and not rt.has_buffer("state")
    names = {a.name for a in rt.allocations.entries}
    assert not any("ynamics" in n for n in names)
    dyn = get_backend("numpy").runtime(model, players=4, layout=Layout(4, 4, 4, dynamic=3, dynamic_start=1))
    state = [a for a in dyn.allocations.entries if a.name.startswith("Dynamics state")]
    assert [(a.count, a.single_bytes) for a in state] == [(3, 8 * nd.state_width(model.components))]
    assert dyn.layout.stages == ("inference", "dynamics", "deform", "select", "unpack")


@pytest.mark.parametrize("backend, dtype, device", TARGETS)
def test_reset_makes_a_player_start_again_as_a_new_one(model, backend, dtype, device):
    from swishbench.rig import angles_to_quats

    rng = np.random.default_rng(4)
    start, step = rng.uniform(-0.1, 0.1, size=(3, 4, 2)), rng.uniform(-0.02, 0.02, size=(3, 4, 2))
    frames = [angles_to_quats(start + i * step) for i in range(4)]  # moving, well below a teleport
    lay = Layout(3, 3, 3, dynamic=3)
    rt = get_backend(backend).runtime(model, device, dtype, 3, layout=lay)
    for q in frames[:3]:
        rt.set_rotations(q)
        rt.frame()
    rt.reset_dynamics(1, 2)
    rt.set_rotations(frames[3])
    rt.frame()
    fresh = get_backend(backend).runtime(model, device, dtype, 3, layout=lay)
    fresh.set_rotations(frames[3])
    fresh.frame()
    np.testing.assert_allclose(rt.read("weights")[1], fresh.read("weights")[1], rtol=0, atol=1e-12)
    assert np.abs(rt.read("weights")[0] - fresh.read("weights")[0]).max() > 1e-5  # the others keep their history
    with pytest.raises(SwishbenchError, match="outside the 3 dynamic players"):
        rt.reset_dynamics(2, 5)


def test_a_dynamic_layout_needs_a_model_with_dynamics_and_the_mesh():
    stateless = dataclasses.replace(random_model("tiny"), dynamics=None)
    with pytest.raises(SwishbenchError, match="has no dynamics model"):
        get_backend("numpy").runtime(stateless, players=2, layout=Layout(2, 2, 2, dynamic=2))
    with pytest.raises(SwishbenchError, match="must lie among the 1 mesh players"):
        Layout(3, 1, 3, dynamic=2)


@pytest.mark.parametrize("rest", ["numpy:cpu"] + [f"warp:{d}" for d in DEVICES])  # warp:cuda on the GPU
@pytest.mark.parametrize("overlap", [False, True])
def test_a_mixed_placement_runs_the_stage_with_inference_and_overlaps_it(model, rest, overlap):
    """Swish's placement with dynamic players: the stage runs on inference's part (numba
    CPU), the weights leave after it. In order, every frame equals the single-placement
    runtime's (the state carried, a reset honoured); overlapped, the device outputs are one
    frame late and the state advances once a pose (the frame that fills the pipeline too)."""
    from swishbench.backends.placement import build_runtime

    if rest.startswith("warp"):
        pytest.importorskip("warp")
    rng = np.random.default_rng(21)
    players = 12
    layout = Layout(players, 10, 6, dynamic=6, dynamic_start=2)
    poses = [random_rotations(players, rng, limit_deg=20.0) for _ in range(5)]
    state = random_dynamics_state(poses[0][2:8], model.dynamics, rng)
    single = build_runtime(model, "numba:cpu", players, "float64", layout=layout)
    mixed = build_runtime(model, {"inference": "numba:cpu", "deform": rest, "select": rest, "unpack": rest}, players,
                          {"numba:cpu": "float64", rest: "float64" if rest == "numpy:cpu" else "float32"},
                          layout=layout, overlap=overlap)
    assert mixed.step_mode("dynamics") == single.step_mode("dynamics")
    want, got = [], []
    for rt, out in ((single, want), (mixed, got)):
        rt.write("state", state)
        for i, q in enumerate(poses):
            if i == 3:
                rt.reset_dynamics(1, 3)
            rt.set_rotations(q)
            rt.frame()
            rt.synchronize()
            out.append({"positions": rt.read("positions"), "state": rt.read("state")})
    tol = 1e-9 if rest == "numpy:cpu" else TOLERANCES["float32"]["positions"]
    late = 1 if overlap else 0
    for i in range(len(poses)):
        j = max(i - late, 0)
        assert np.abs(got[i]["positions"] - want[j]["positions"]).max() <= tol, f"frame {i}"
    # The state lives with the host inference: overlapped too, it has stepped every pose once.
    for i in range(len(poses)):
        np.testing.assert_allclose(got[i]["state"], want[i]["state"], rtol=0, atol=1e-9, err_msg=f"frame {i}")
    moved = np.abs(want[2]["positions"][2:8] - ref.deform(ref.inference(poses[2], model), poses[2], model)[0][2:8])
    assert moved.max() > 1e-4  # the stage moved the dynamic players' mesh


def test_a_plugin_without_the_stage_refuses_a_dynamic_layout(model):
    from swishbench.backends.base import CapabilityError

    with pytest.raises(CapabilityError, match="has no stage 'dynamics'"):
        get_backend("example").runtime(model, players=2, layout=Layout(2, 2, 2, dynamic=2))


def test_scene_groups_opt_in_and_meet_in_one_range():
    from swishbench.harness.scene.players import asset_players
    from swishbench.harness.scene.spec import Scene

    base = {"scene": {"name": "t", "assets_config": "quick.toml"}, "backends": [{"placement": "numpy:cpu"}]}
    groups = [{"asset": "default_body", "features": "full", "count": 5},
              {"asset": "default_body", "features": "mesh_only", "count": 2, "dynamics": True},
              {"asset": "default_body", "features": "normals_only", "count": 3},
              {"asset": "default_body", "features": "mesh_only", "count": 4},
              {"asset": "default_body", "features": "full", "count": 6, "dynamics": True}]
    (ap,) = asset_players(Scene.model_validate({**base, "players": groups}))
    lay = ap.layout
    assert (lay.players, lay.mesh, lay.normals, lay.dynamic, lay.dynamic_start) == (20, 17, 14, 8, 4)
    for g, rows in ap.group_rows():
        inside = lay.dynamic_start <= rows.start and rows.stop <= lay.dynamic_start + lay.dynamic
        assert inside == g.dynamics
    (plain,) = asset_players(Scene.model_validate({**base, "players": groups[:1]}))
    assert "dynamics" not in plain.layout.stages
    with pytest.raises(ValueError, match="normals_only group has none"):
        Scene.model_validate({**base, "players": [{"asset": "default_body", "features": "normals_only", "count": 1,
                                                   "dynamics": True}]})


# ----------------------------------------------------------------------------- model file and training
def test_the_model_file_keeps_the_dynamics_and_reads_a_version_1_file(tmp_path, model):
    import h5py

    from swishbench.pipeline.learn.model import load_model, save_model

    path = tmp_path / "m.h5"
    save_model(model, path)
    back = load_model(path)
    for name in ("skip_weight", "residual_limit", "feature_max"):
        np.testing.assert_array_equal(getattr(back.dynamics, name), getattr(model.dynamics, name))
    assert back.dynamics.teleport_rad == model.dynamics.teleport_rad
    with h5py.File(path, "a") as f:
        del f["dynamics"]
        f.attrs["format_version"] = 1
    assert load_model(path).dynamics is None


def test_training_from_a_bake_with_dynamic_animations_learns_the_stage(tmp_path):
    from swishbench.pipeline.learn.model import load_model
    from swishbench.pipeline.learn.train import train_asset

    cfg = tiny_config(protocol={"settle_frames": 30}, dynamics={"animations": 4, "seconds": 0.3, "test_fraction": 0.25},
                      learn={"dynamics": {"iterations": 30, "hidden": [8]}})
    steps = []
    report = train_asset(cfg, "default_body", tmp_path, dynamics_progress=lambda i, n, loss: steps.append(i))
    assert steps == list(range(1, 31))
    model = load_model(report["model"])
    d = report["dynamics"]
    assert model.dynamics is not None and d["animations"] == 3 and d["test_animations"] == 1
    assert d["loss_last"] < d["loss_first"] and np.isfinite(d["dynamics"]["rmse_mm"])
    assert len(d["dynamics"]["per_frame_mm"]) == d["frames"] == 18
    rt = get_backend("numba").runtime(model, "cpu", "float32", 2, layout=Layout(2, 2, 2, dynamic=2))
    rt.set_rotations(random_rotations(2, np.random.default_rng(0), limit_deg=5.0))
    rt.frame()
    assert np.isfinite(rt.read("positions")).all()


# ----------------------------------------------------------------------------- stress
@pytest.mark.parametrize("backend, dtype, device", TARGETS)
def test_the_stress_cases_of_the_stage_hold_their_defined_behaviour(model, backend, dtype, device):
    from swishbench.harness.stress import DYNAMIC_CASES, Target, run_case

    limits = np.broadcast_to(np.radians([-15.0, 15.0]), (4, 2, 2)).copy()
    for case in DYNAMIC_CASES:
        cell = run_case(case, Target(backend, device, dtype), model, {"rotations": None}, limits)
        assert cell["status"] == "ok" and cell["finite"] and cell["within_bounds"], cell
        assert cell["residual_max_mm"] > 0.0  # the stage did move the mesh


def test_a_stress_case_of_the_stage_is_skipped_without_a_model_or_a_stage(model):
    from swishbench.harness.stress import DYNAMIC_CASES, Target, run_case

    limits = np.broadcast_to(np.radians([-15.0, 15.0]), (4, 2, 2)).copy()
    stateless = dataclasses.replace(model, dynamics=None)
    cell = run_case(DYNAMIC_CASES[0], Target("numpy", "cpu", "float64"), stateless, {"rotations": None}, limits)
    assert cell["status"] == "skipped (no dynamics model)" and cell["agrees"]
    cell = run_case(DYNAMIC_CASES[0], Target("example", "cpu", "float32"), model, {"rotations": None}, limits)
    assert cell["status"] == "skipped (no dynamics stage)" and cell["agrees"]


def test_the_rollout_benchmark_writes_its_record(tmp_path):
    import json

    import conftest

    module = conftest.benchmark_module("dynamics_rollout")
    cfg_path = tmp_path / "tiny_dynamic.toml"
    cfg_path.write_text(conftest.TINY.read_text().replace("settle_frames = 6", "settle_frames = 30")
                        + "\n[dynamics]\nanimations = 4\nseconds = 0.3\ntest_fraction = 0.25\n"
                        + "\n[learn.dynamics]\niterations = 20\nhidden = [8]\n")
    out = tmp_path / "record.json"
    record = module.main(["--config", str(cfg_path), "--artifacts", str(tmp_path / "cache"), "--long", "2",
                          "--frames", "40", "--targets", "numpy:float64,numba:float32,example:float32",
                          "--skip-s", "0.1", "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["schema"] == "swishbench.dynamics_rollout/1" and written["machine"]["cpu_id"]
    figures = written["held_out"]["figures"]
    assert set(figures) == {"stateless", "dynamics", "linear"} and figures["stateless"]["ratio_to_stateless"] == 1.0
    targets = written["long"]["targets"]
    assert targets["numpy:float64"]["finite"] and len(targets["numba:float32"]["per_frame_mm"]) == 40
    assert "no stage 'dynamics'" in targets["example:float32"]["error"]  # a plugin without the stage, reported
    assert record["long"]["frames"] == 40 and out.with_suffix(".png").stat().st_size > 0


def test_the_runs_dynamic_accuracy_plays_the_held_out_animations_through_the_column(tmp_path):
    """`swishbench run`'s dynamic figure: the column's own frame over the bake's held-out
    dynamic animations. The numpy float64 column equals the learning report's figures (the
    reference rollout, an independent path through kernels/numpy_dynamics.rollout) on the
    same frames; numba float32 agrees to rounding; the report shows both rows."""
    from swishbench.harness.measure.accuracy import combine, dynamic_accuracy
    from swishbench.harness.report.run_report import accuracy_rows
    from swishbench.pipeline.bake.bakefile import bake_path
    from swishbench.pipeline.learn.dynamics import dynamic_set
    from swishbench.pipeline.learn.evaluate import evaluate_dynamics
    from swishbench.pipeline.learn.model import load_model
    from swishbench.pipeline.learn.train import train_asset

    cfg = tiny_config(protocol={"settle_frames": 30}, dynamics={"animations": 4, "seconds": 0.6, "test_fraction": 0.5},
                      learn={"dynamics": {"iterations": 30, "hidden": [8]}})
    report = train_asset(cfg, "default_body", tmp_path)
    model, bake = load_model(report["model"]), bake_path(tmp_path, "default_body")
    test = dynamic_set(bake, split=1)
    ref64 = dynamic_accuracy(model, test, {s: "numpy:cpu" for s in FRAME_STAGES}, {"numpy:cpu": "float64"}, {})
    skip = ref64["skip_frames"]
    assert ref64["animations"] == 2 and 0 < skip < ref64["frames"]
    want = evaluate_dynamics(model, bake, skip_frames=skip)
    assert ref64["rmse_mm"] == pytest.approx(want["dynamics"]["rmse_mm"], rel=1e-9)
    assert ref64["stateless_rmse_mm"] == pytest.approx(want["stateless"]["rmse_mm"], rel=1e-9)
    assert ref64["ratio"] == pytest.approx(want["ratio"], rel=1e-9)
    assert abs(ref64["ratio"] - 1.0) > 1e-3  # the stage moves the mesh: a column that skipped it would fail
    lo, hi = ref64["rmse_ci_mm"]
    assert lo <= ref64["rmse_mm"] <= hi
    f32 = dynamic_accuracy(model, test, {s: "numba:cpu" for s in FRAME_STAGES}, {"numba:cpu": "float32"}, {})
    assert f32["rmse_mm"] == pytest.approx(ref64["rmse_mm"], rel=1e-3, abs=1e-3)
    assert f32["rmse_mm"] != ref64["rmse_mm"]  # float32, not the float64 path again
    part = {"poses": 0, "source": np.zeros(0, int), "dynamic": f32}
    combined = combine([part])
    assert combined["dynamic"]["rmse_mm"] == f32["rmse_mm"] and "_sq" not in combined["dynamic"]
    rows = dict(accuracy_rows({"accuracy": combined}))
    label = f"dynamic: 2 held-out animations x {f32['frames'] - skip} frames, vertex RMSE (mm) [95% CI]"
    assert rows[label].startswith(f"{f32['rmse_mm']:.3g} [")
