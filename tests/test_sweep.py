"""The speed/accuracy trade: sweep axes validated before any work, Pareto fronts on
hand-made points, budget queries (including one nothing meets), a sweep through the CLI
whose JSON validates, and accuracy that falls as K falls on a real small bake."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from swishbench.cli import app
from swishbench.errors import ConfigError
from swishbench.harness.records.schema import SWEEP_SCHEMA, validate
from swishbench.harness.scene.sweep_spec import parse_table, parse_vary
from swishbench.harness.stats import pareto

TINY = Path(__file__).parent / "data" / "tiny.toml"

SCENE = f'''
backends = [{{ placement = "numpy:cpu" }}, {{ placement = "numba:cpu" }}]
[scene]
name = "tiny-sweep"
assets_config = "ASSETS"
[[players]]
asset = "default_body"
features = "full"
count = 3
[runtime]
decay = 0.25
[measure]
warmup = 1
rounds = 1
min_time_s = 0.001
min_reps = 2
max_reps = 4
[sweep]
mode = "grid"
[sweep.vary]
components = [1, 2, 4]
precision = ["float64", "float32"]
'''


# ----------------------------------------------------------------------------- Pareto
P = [{"id": i, "c": c, "e": e} for i, (c, e) in enumerate([(1, 5), (2, 3), (3, 3), (2, 3), (4, 1), (5, 2), (0.5, None)])]


def test_pareto_front_drops_dominated_keeps_ties_and_ignores_missing_values():
    on = pareto.pareto_front(P, lambda p: p["c"], lambda p: p["e"])
    assert [p["id"] for p, flag in zip(P, on) if flag] == [0, 1, 3, 4]  # 2 and 5 dominated; 1 and 3 tie
    assert pareto.pareto_front(P[:1], lambda p: p["c"], lambda p: p["e"]) == [True]  # a single point
    assert pareto.pareto_front([], lambda p: p["c"], lambda p: p["e"]) == []


def test_budget_queries_pick_the_fastest_and_the_most_accurate_or_nothing():
    cost, err = (lambda p: p["c"]), (lambda p: p["e"])
    assert pareto.fastest_within(P, cost, err, 3.0)["id"] == 1  # cost 2 (ties with 3: smaller error, then first)
    assert pareto.most_accurate_within(P, cost, err, 3.5)["id"] == 1
    assert pareto.fastest_within(P, cost, err, 0.5) is None
    assert pareto.most_accurate_within(P, cost, err, 0.1) is None


# ----------------------------------------------------------------------------- spec
@pytest.mark.parametrize("table, key", [
    ({"vary": {"kay": [1, 2]}}, "sweep.vary.kay"),
    ({"vary": {"components": [0]}}, "sweep.vary.components[0]"),
    ({"vary": {"precision": ["float8"]}}, "sweep.vary.precision[0]"),
    ({"vary": {"texture": ["64"]}}, "sweep.vary.texture[0]"),
    ({"mode": "grid", "vary": {}}, "sweep.vary"),
    ({"mode": "points", "points": [{"decay": 1.0}]}, "sweep.points[0].decay"),
    ({"vary": {"decay": [0.1]}, "colour": 1}, "sweep.colour"),
])
def test_bad_sweep_axes_name_the_file_and_key(table, key):
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_table(table, "scene.toml")


def test_vary_options_parse_and_validate():
    spec = parse_vary(["components=8,16", "precision=float16"], parse_table({"vary": {"decay": [0.0, 0.5]}}, "s"))
    assert spec.points()[0] == {"decay": 0.0, "components": 8, "precision": "float16"} and len(spec.points()) == 4
    for bad in ("components", "components=", "speed=1", "components=8,x"):
        with pytest.raises(ConfigError, match="--vary"):
            parse_vary([bad], None)


def test_an_unknown_axis_in_a_scene_fails_on_load_before_any_work(tmp_path):
    scene = tmp_path / "bad.toml"
    scene.write_text(SCENE.replace("ASSETS", str(TINY)).replace("components = [1, 2, 4]", "kay = [1]"))
    result = CliRunner().invoke(app, ["sweep", str(scene), "--artifacts", str(tmp_path / "cache")])
    assert result.exit_code != 0 and "sweep.vary.kay" in " ".join(result.output.split()) + repr(result.exception)
    assert not (tmp_path / "cache").exists()


# ----------------------------------------------------------------------------- through the CLI
@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    # the tiny asset with more poses (a network of K = 4 needs more than 12 to learn from)
    assets = tmp / "assets.toml"
    assets.write_text(TINY.read_text().replace("animations = 1", "animations = 3").replace("sobol = 8", "sobol = 40"))
    scene = tmp / "scene.toml"
    scene.write_text(SCENE.replace("ASSETS", str(assets)))
    args = ["sweep", str(scene), "--artifacts", str(tmp / "cache"), "--budget-mm", "1000", "--budget-us", "1e-6",
            "--json", str(tmp / "sweep.json"), "--markdown", str(tmp / "sweep.md"), "--plot", str(tmp / "plots")]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output + repr(first.exception)
    second = CliRunner().invoke(app, args[:4])
    assert second.exit_code == 0, second.output
    return tmp, first.output, second.output


def test_sweep_writes_json_that_validates_with_fronts_and_budgets(tiny_sweep):
    tmp, output, _ = tiny_sweep
    result = json.loads((tmp / "sweep.json").read_text())
    validate(result, SWEEP_SCHEMA)
    assert len(result["points"]) == 6
    numpy_rows = [r for r in result["rows"] if r["backend"] == "numpy:cpu"]
    assert sum(1 for r in numpy_rows if r.get("skipped")) == 3  # numpy has no float32
    measured = [r for r in result["rows"] if not r.get("skipped")]
    assert all(r["frame_per_player_us"] > 0 and r["memory_bytes"] > 0 for r in measured)
    assert all(set(r["pareto"]) == {"cost_vertex", "cost_normal", "memory_normal"} for r in measured)
    assert result["fronts"]["numba:cpu"]["cost_vertex"]  # every column has a front
    answers = {(b["backend"], b["query"]): b["point"] for b in result["budgets"]}
    assert answers[("numba:cpu", "most accurate within")] is None  # nothing meets 1e-6 us a player
    assert answers[("numba:cpu", "fastest within")] is not None
    text = " ".join(output.split())
    assert "no point meets it" in text and text.index("Budget answers") < text.index("Front marks")  # answers first
    for png in ("cost_vertex.png", "memory_normal.png", "cost_normal.png"):
        assert (tmp / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "## Budget answers" in (tmp / "sweep.md").read_text()


def test_a_repeated_sweep_trains_nothing_and_says_so(tiny_sweep):
    _, first, second = tiny_sweep
    assert "trained now" in first
    assert "0 trained now" in " ".join(second.split()) and "(nothing re-trained)" in second


def test_accuracy_falls_as_k_falls(tiny_sweep):
    """On a real (tiny) bake: the PCA truncation can only lose detail as K falls; SwishNet's
    error follows within a tolerance (the network's own error adds noise)."""
    tmp, _, _ = tiny_sweep
    result = json.loads((tmp / "sweep.json").read_text())
    rows = sorted((r for r in result["rows"] if r["backend"] == "numpy:cpu" and not r.get("skipped")),
                  key=lambda r: r["values"]["components"])
    rmse = [r["vertex_rmse_mm"] for r in rows]
    floor = [r["model"]["pca_truncation_rmse_mm"] for r in rows]
    explained = [r["model"]["explained_variance"] for r in rows]
    assert explained == sorted(explained)  # more components explain more
    assert all(more < fewer for fewer, more in zip(floor, floor[1:])), floor  # nested bases: strictly
    for fewer, more in zip(rmse, rmse[1:]):  # the network follows, within its own noise
        assert more <= fewer * 1.15, rmse
    assert rmse[-1] < rmse[0] and all(r >= f for r, f in zip(rmse, floor))


@pytest.mark.parametrize("name", sorted(p.name for p in (Path(__file__).parents[1] / "bench_configs" / "scenes").glob("*.toml")
                                        if "[scene]" in p.read_text()))
def test_every_shipped_scene_and_its_sweep_load(name):
    """A shipped scene (and its [sweep] table) validates on any machine, GPU columns included."""
    from swishbench.harness.scene.spec import load_scene
    from swishbench.harness.scene.sweep_spec import load_sweep_table, parse_table

    scene, path = load_scene(name)
    assert scene.players, f"{name}: no players"
    table = load_sweep_table(path)
    spec = parse_table(table, path)
    assert (spec is None) == (table is None), f"{name}: [sweep] table not parsed"
