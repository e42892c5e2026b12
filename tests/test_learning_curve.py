"""The learning curve: its extra poses, its power law and bootstrap, the command end to end
(schema, table width, plot), resuming, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import TINY, tiny_config
from rich.console import Console

from swishbench.errors import SwishbenchError
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import sample_poses, sobol_samples
from swishbench.harness.learning import curve


def test_the_power_law_fit_and_its_bootstrap_find_a_planted_exponent():
    """Per-pose squared errors that fall as n^-2b (RMSE as n^-b) with a pose-to-pose spread: the
    fit recovers b, its paired-bootstrap interval holds it, and the budget's answer is the
    inverse of the fitted law."""
    rng = np.random.default_rng(5)
    sizes = np.array([25.0, 50, 100, 200, 400, 800])
    b_true, a_true, n_vert = 0.37, 9.0, 100
    pose_scale = rng.lognormal(0.0, 0.5, size=120)  # a hard pose is hard at every size
    noise = rng.lognormal(0.0, 0.1, size=(len(sizes), 120))
    rmse_m = 1e-3 * a_true * sizes ** -b_true
    vertex_sq = (rmse_m ** 2)[:, None] * n_vert * pose_scale[None] ** 2 * noise / np.mean(pose_scale ** 2)
    fit = curve.bootstrap_fit(sizes, vertex_sq, n_vert, budget_mm=1.0)
    assert fit["b_ci"][0] <= b_true <= fit["b_ci"][1]
    assert abs(fit["b"] - b_true) < 0.05
    assert fit["b_ci"][1] - fit["b_ci"][0] < 0.2
    assert fit["budget"]["poses"] == pytest.approx((fit["a_mm"] / 1.0) ** (1 / fit["b"]))
    assert fit["budget"]["poses_ci"][0] < fit["budget"]["poses"] < fit["budget"]["poses_ci"][1]
    assert fit["budget"]["beyond_largest_size"] == (fit["budget"]["poses"] > 800)
    assert curve.poses_needed(3.0, -0.1, 1.0) is None  # a curve that rises never gets there
    assert curve.poses_needed(3.0, 0.5, 1.0) == pytest.approx(9.0)


def test_extra_poses_are_new_within_the_limits_and_in_the_training_mix():
    cfg = tiny_config(poses={"animations": 4, "animation_frames": 6, "sobol": 8})
    limits = AssetSetup.build(cfg, "default_body").limits
    base = sample_poses(cfg.poses, limits)
    extra = curve.extra_pose_angles(cfg, limits, 60)
    assert extra.shape == (60, 4, 2) and np.isfinite(extra).all()
    limits.check(extra, source="extra poses")
    distance = np.abs(extra[:, None] - base.angles[None]).reshape(60, len(base), -1).max(axis=-1)
    assert distance.min() > 1e-6, "an extra pose repeats one of the bake's"
    train = base.split == 0
    share = np.count_nonzero(train & (base.source == 0)) / np.count_nonzero(train)
    n_anim = int(round(60 * share / 6)) * 6
    # the Sobol part continues the bake's own sequence
    np.testing.assert_allclose(extra[n_anim:], sobol_samples(limits, 8 + 60 - n_anim, cfg.poses.seed)[8:], atol=1e-15)
    # an animation's frames share a trajectory id (consecutive frames move little); each
    # Sobol pose is its own
    angles, ids = curve.extra_poses(cfg, limits, 60)
    np.testing.assert_array_equal(angles, extra)
    assert n_anim >= 12 and np.array_equal(ids[:n_anim], np.repeat(np.arange(n_anim // 6), 6))
    assert len(set(ids[n_anim:])) == 60 - n_anim and not set(ids[n_anim:]) & set(ids[:n_anim])
    step = np.abs(np.diff(angles[:6], axis=0)).max()
    assert step < np.abs(angles[0] - angles[6:12]).max()  # frames of one animation, not independent


@pytest.fixture(scope="module")
def tiny_curve(tmp_path_factory):
    """The tiny asset's curve at 4, 8 and 12 poses: (result, out dir, progress calls)."""
    out = tmp_path_factory.mktemp("curve")
    calls = []
    result = curve.learning_curve(tiny_config(), "default_body", out, sizes=[4, 8, 12], budget_mm=5.0,
                                  size_progress=lambda n, s, e, total: calls.append((n, e)))
    return result, out, calls


def test_the_curve_has_one_test_set_a_row_a_size_and_its_schema(tiny_curve):
    from swishbench.harness.records.schema import LEARNING_CURVE_SCHEMA, validate
    from swishbench.pipeline.learn.evaluate import load_eval_set

    result, _, calls = tiny_curve
    validate(result, LEARNING_CURVE_SCHEMA)
    test = load_eval_set(result["bakes"]["test_and_base"])
    assert result["test_poses"] == len(test["index"]) >= 2
    assert [r["poses"] for r in result["sizes"]] == [4, 8, 12]
    assert result["bakes"]["pool_poses"] >= 12
    for row in result["sizes"]:
        assert np.isfinite(row["rmse_mm"]) and row["rmse_mm"] > 0
        lo, hi = row["rmse_ci_mm"]
        assert lo <= row["rmse_mm"] <= hi
        assert row["pca_floor_mm"] <= row["rmse_mm"] * 1.5  # the network adds to the truncation, mostly
        assert row["components"] == min(4, row["poses"])
        assert row["bake_pose_s"] > 0
    assert {n for n, e in calls if e == "trained"} == {4, 8, 12}
    assert result["power_law"]["budget"]["rmse_mm"] == 5.0


def test_an_interrupted_curve_resumes_training_only_what_is_missing(tiny_curve):
    result, out, _ = tiny_curve
    files = sorted((out / "learning_curve" / "default_body").glob("size_*_8_0.json"))
    assert len(files) == 1
    files[0].unlink()  # as if the run had stopped while training 8 poses
    calls = []
    again = curve.learning_curve(tiny_config(), "default_body", out, sizes=[4, 8, 12], budget_mm=5.0,
                                 size_progress=lambda n, s, e, total: calls.append((n, e)))
    assert {n for n, e in calls if e == "read back"} == {4, 12}
    assert {n for n, e in calls if e == "trained"} == {8}
    for a, b in zip(result["sizes"], again["sizes"]):
        assert a["rmse_mm"] == pytest.approx(b["rmse_mm"], rel=1e-12)  # the same training, deterministic


def test_the_command_writes_json_a_plot_and_a_table_of_80_columns(tiny_curve, tmp_path):
    from typer.testing import CliRunner

    from swishbench.cli import app
    from swishbench.harness.report.learning_curve_report import curve_table

    result, out, _ = tiny_curve
    console = Console(width=80, record=True)
    console.print(curve_table(result))
    text = console.export_text()
    assert all(len(line) <= 80 for line in text.splitlines()) and "…" not in text
    res = CliRunner().invoke(app, ["learning-curve", str(TINY), "--sizes", "4,8,12", "--out", str(out),
                                   "--json", str(tmp_path / "c.json"), "--plot", str(tmp_path / "c.png"),
                                   "--budget-mm", "5"])
    assert res.exit_code == 0, res.output
    written = json.loads((tmp_path / "c.json").read_text())
    assert written["schema"] == "swishbench.learning_curve/1"
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "power law" in res.output and "needs about" in res.output


@pytest.mark.parametrize("sizes, message", [("4,x", "--sizes: comma-separated integers"),
                                            ("2,8", "sizes must be training-pose counts >= 4")])
def test_bad_sizes_are_named(sizes, message, tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "swishbench", "learning-curve", str(TINY), "--sizes", sizes,
                        "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode != 0
    assert message in r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr


def test_too_few_test_poses_is_an_error(tmp_path):
    with pytest.raises(SwishbenchError, match="clean test poses"):
        curve.learning_curve(tiny_config(poses={"test_fraction": 0.0}), "default_body", tmp_path, sizes=[4, 8])


# ----------------------------------------------------------------------------- active poses
def test_disagreement_is_the_members_spread_in_weight_space():
    from swishbench.harness.learning.active import disagreement

    class Fixed:
        def __init__(self, w):
            self.w = np.asarray(w, dtype=np.float64)

        def predict(self, rotations):
            return np.broadcast_to(self.w, (len(rotations), len(self.w)))

    q = np.zeros((3, 4, 4))
    assert np.all(disagreement([Fixed([1.0, 2.0]), Fixed([1.0, 2.0])], q) == 0.0)
    np.testing.assert_allclose(disagreement([Fixed([0.0, 0.0]), Fixed([2.0, 4.0])], q), 1.0 + 4.0)


def test_pick_takes_the_most_uncertain_of_each_cluster():
    from swishbench.harness.learning.active import pick

    rng = np.random.default_rng(2)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    features = np.concatenate([c + rng.normal(0, 0.1, (20, 2)) for c in centres])
    scores = rng.uniform(0, 1, 60)
    chosen = pick(scores, features, batch=3, pool_factor=20, seed=0)
    assert len(chosen) == 3
    for k in range(3):  # one from each blob, its most uncertain
        blob = np.arange(20 * k, 20 * (k + 1))
        assert blob[np.argmax(scores[blob])] in chosen


def test_active_poses_on_the_tiny_asset_and_resumed(tmp_path, monkeypatch):
    from swishbench.harness.records.schema import ACTIVE_POSES_SCHEMA, validate
    from swishbench.harness.learning import active

    cfg = tiny_config()
    result = active.active_poses(cfg, "default_body", tmp_path, rounds=2, batch=4, members=2, candidates=4,
                                 eval_seeds=2)
    validate(result, ACTIVE_POSES_SCHEMA)
    rounds = result["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2]
    assert rounds[0]["difference"]["mm"] == 0.0  # the same poses, the same trainings
    for before, after in zip(rounds, rounds[1:]):
        for arm in ("active", "sobol"):
            assert before[arm]["poses"] < after[arm]["poses"] <= before[arm]["poses"] + 4
    picked = [np.asarray(json.loads(p.read_text())["angles"])
              for p in sorted(tmp_path.glob("active_poses/default_body/*/round_*/picked.json"))]
    assert len(picked) == 2
    limits = AssetSetup.build(cfg, "default_body").limits
    sobol_arm = active.sobol_stream(cfg, limits, 0, 2 * 4)
    for p in picked:
        assert np.abs(p[:, None] - sobol_arm[None]).reshape(len(p), len(sobol_arm), -1).max(-1).min() > 1e-9

    def must_not_train(*args, **kwargs):
        raise AssertionError("a resumed comparison trained again")

    monkeypatch.setattr(active, "fit_and_evaluate", must_not_train)
    monkeypatch.setattr(active.learn, "train_network", must_not_train)
    again = active.active_poses(cfg, "default_body", tmp_path, rounds=2, batch=4, members=2, candidates=4,
                                eval_seeds=2)
    assert [r["difference"] for r in again["rounds"]] == [r["difference"] for r in rounds]


def test_the_active_command_writes_its_table_json_and_plot(tmp_path):
    from typer.testing import CliRunner

    from swishbench.cli import app

    res = CliRunner().invoke(app, ["learning-curve", str(TINY), "--active", "--rounds", "1", "--batch", "4",
                                   "--members", "2", "--out", str(tmp_path), "--json", str(tmp_path / "a.json"),
                                   "--plot", str(tmp_path / "a.png")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "a.json").read_text())["schema"] == "swishbench.active_poses/1"
    assert (tmp_path / "a.png").read_bytes()[:4] == b"\x89PNG"
    assert "after 1 rounds of 4 poses" in res.output


def test_joined_bakes_keep_their_trajectories_apart():
    from swishbench.harness.learning.curve import join_rows

    rng = np.random.default_rng(3)
    parts = [{"rotations": rng.normal(size=(n, 4, 4)), "offsets": rng.normal(size=(n, 6)),
              "trajectory": np.sort(rng.integers(0, t, n))} for n, t in ((10, 4), (7, 3), (5, 5))]
    joined = join_rows(parts)
    starts = np.cumsum([0] + [len(p["trajectory"]) for p in parts])
    ids = [set(joined["trajectory"][a:b]) for a, b in zip(starts[:-1], starts[1:])]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    for p, a, b in zip(parts, starts[:-1], starts[1:]):
        np.testing.assert_array_equal(joined["offsets"][a:b], p["offsets"])
        # the same grouping within a part
        np.testing.assert_array_equal(np.diff(joined["trajectory"][a:b]) == 0, np.diff(p["trajectory"]) == 0)
