"""The harness: scenes allocate only what their players use, the madden21 memory model
matches the paper, bad specs fail before any work, and `swishbench run` writes a JSON
that validates, Markdown and plots."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from swishbench.backends.placement import build_runtime
from swishbench.cli import app
from swishbench.harness.measure import memory_model, roofline
from swishbench.harness.records.schema import PLAN_SCHEMA, RUN_SCHEMA, validate
from swishbench.harness.scene.players import asset_players
from swishbench.harness.scene.spec import load_scene, parse_scene
from swishbench.testing import random_model

TINY = Path(__file__).parent / "data" / "tiny.toml"
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def mixed_scene(backends="auto"):
    return parse_scene({
        "backends": backends,
        "scene": {"assets_config": str(TINY)},
        "players": [{"asset": "default_body", "features": "mesh_only", "count": 3},
                    {"asset": "default_body", "features": "full", "count": 4},
                    {"asset": "default_body", "features": "normals_only", "count": 2}],
    })


@pytest.mark.parametrize("placement", ["numpy:cpu", "numba:cpu", "torch:cpu", "warp:cpu",
                                       {"inference": "numba:cpu", "deform": "numpy:cpu", "select": "numpy:cpu",
                                        "unpack": "numba:cpu"}])
def test_feature_sets_allocate_exactly_the_buffers_they_need(placement):
    scene = mixed_scene()
    model = random_model("tiny", seed=3)
    (ap,) = asset_players(scene)
    assert (ap.count, ap.layout.mesh, ap.layout.normals) == (9, 7, 6)
    dtype = "float64" if placement == "numpy:cpu" else "float32"
    dtypes = dtype if isinstance(placement, str) else {"numba:cpu": "float32", "numpy:cpu": "float64"}
    rt = build_runtime(model, placement, ap.count, dtype=dtypes, layout=ap.layout)
    tracked = [{"name": a.name, "single_bytes": a.single_bytes, "count": a.count, "total_bytes": a.total_bytes}
               for a in rt.allocations.entries]
    by_name = {}
    for a in tracked:
        name = a["name"].split(" [")[0]
        by_name.setdefault(name, []).append(a)
    h, w = model.map_shape
    n = len(model.rest)
    if isinstance(placement, str):  # one backend: the per-player buffers, exactly
        rows = memory_model.memory_model(scene, {"default_body": memory_model.AssetDims.from_model(model)}, precision=dtype,
                                   texture_format="native", major_only=False)
        check = memory_model.check_tracked([r for r in rows if r.key != "db"], tracked)
        assert all(c["match"] for c in check), check
        size = 8 if dtype == "float64" else 4
        (tex,) = by_name["Normal output (per player)"]
        assert (tex["count"], tex["single_bytes"]) == (6, h * w * 2 * size)
        (off,) = by_name["Vertex offsets (per player)"]
        assert (off["count"], off["single_bytes"]) == (7, n * 3 * size)
    else:  # mixed: the numpy part has no textures, the numba part holds them (unpack runs there)
        tex = [a for a in tracked if a["name"].startswith("Normal output")]
        assert [(a["name"], a["count"]) for a in tex] == [("Normal output (per player) [numba:cpu]", 6)]
        off = [a for a in tracked if a["name"].startswith("Vertex offsets")]
        assert [(a["name"], a["count"]) for a in off] == [("Vertex offsets (per player) [numpy:cpu]", 7)]


def test_a_mesh_only_scene_has_no_normal_map_stage_or_buffer():
    scene = parse_scene({"scene": {"assets_config": str(TINY)},
                         "players": [{"asset": "default_body", "features": "mesh_only", "count": 5}]})
    (ap,) = asset_players(scene)
    rt = build_runtime(random_model("tiny"), "numba:cpu", ap.count, layout=ap.layout)
    assert [s for s, _ in rt.stage_sequence()] == ["inference", "deform"]
    names = {a.name for a in rt.allocations.entries}
    assert not any(n.startswith(("Normal output", "Normal map DB")) for n in names), names
    rows = memory_model.memory_model(scene, {"default_body": memory_model.AssetDims.from_model(random_model("tiny"))})
    assert [r.key for r in rows] == ["offsets"]


# The paper prints one or two significant digits (12K x 90 = 1.05M is printed as "1M"),
# so every figure of the model must be within 6 % of the printed one.
PAPER_TOLERANCE = 0.06


def test_madden21_memory_model_matches_the_paper():
    scene, path = load_scene("madden21.toml")
    from swishbench.harness.scene.spec import assets_config

    rows = {r.key: r for r in memory_model.memory_model(scene, assets_config(scene, path))}
    assert list(rows) == ["db", "textures", "offsets"]
    for key, (single, count, total) in memory_model.PAPER_ALLOCATIONS.items():
        r = rows[key]
        assert r.count == count, key
        assert abs(r.single_bytes / single - 1) <= PAPER_TOLERANCE, (key, r.single_bytes, single)
        assert abs(r.total_bytes / total - 1) <= PAPER_TOLERANCE, (key, r.total_bytes, total)
    total = memory_model.total_bytes(list(rows.values()))
    assert abs(total / memory_model.PAPER_TOTAL - 1) <= PAPER_TOLERANCE


def test_players_sweep_keeps_the_feature_mix():
    scene = mixed_scene().with_players(93)
    assert scene.total_players == 93
    assert [g.size for g in scene.players] == [31, 41, 21]
    one = mixed_scene().with_players(1)
    assert one.total_players == 1 and len(one.players) == 1


# ----------------------------------------------------------------------------- bad specs
def _write(tmp_path, text):
    p = tmp_path / "scene.toml"
    p.write_text(text.replace("TINY", str(TINY)))
    return p


GOOD = '''
[scene]
assets_config = "TINY"
[[players]]
asset = "default_body"
count = 2
'''


@pytest.mark.parametrize("text, key, allowed", [
    (GOOD + "[runtime]\nprecison = 'float32'\n", "runtime.precison", "precision"),
    (GOOD + "[runtime]\ndecay = 'high'\n", "runtime.decay", "valid number"),
    (GOOD + "[runtime]\ndecay = 1.5\n", "runtime.decay", "less than 1"),
    (GOOD.replace('count = 2', 'count = 2\nfeatures = "all"'), "players.0.features", "'full', 'mesh_only'"),
    ('backends = [{ placement = "cuda_magic:cpu" }]\n' + GOOD, "unknown backend 'cuda_magic'", "known backends"),
    ('backends = [{ placement = "numba:cuda" }]\n' + GOOD, "backends.0.placement", "available devices: cpu"),
    ('backends = [{ placement = "numba:cpu", precision = "float16" }]\n' + GOOD, "backends.0.placement",
     "supported dtypes: float64, float32"),
    (GOOD.replace('"default_body"', '"no_such_asset"'), "players.asset", "known assets"),
    ('backends = [{ placement = "numba:cpu", options = { numba = { bogus = 1 } } }]\n' + GOOD,
     "backends.0.options.numba': unknown option(s) bogus", "known options: threads, serial"),
    ('backends = [{ placement = "numba:cpu", overlap = true }]\n' + GOOD, "backends.0.overlap'",
     "overlap needs inference alone on a CPU placement (here inference = 'numba:cpu', shared with deform"),
    ('backends = [{ label = "numba, 2 threads", placement = "numba:cpu" }]\n' + GOOD, "backends.0.label",
     "no comma"),
    ('backends = [{ placement = "numba:cpu", options = { torch = { compile = true } } }]\n' + GOOD,
     "backends.0.options.torch': the column places no stage on backend 'torch'", "it uses numba"),
])
def test_bad_specs_fail_before_any_work_naming_the_key(tmp_path, text, key, allowed):
    cache = tmp_path / "cache"
    result = CliRunner().invoke(app, ["run", str(_write(tmp_path, text)), "--artifacts", str(cache)])
    message = ANSI.sub("", result.output + str(result.exception or ""))
    message = " ".join(message.split())
    assert result.exit_code != 0
    assert key in message and allowed in message, message
    assert not cache.exists()  # nothing was baked, trained or written


# ----------------------------------------------------------------------------- a whole run
SCENE = '''
backends = [
  { placement = "numpy:cpu" },
  { label = "numba then numpy", placement = { inference = "numba:cpu", rest = "numpy:cpu" }, precision = { "numba:cpu" = "float32", "numpy:cpu" = "float64" } },
  { label = "overlapped", placement = { inference = "numba:cpu", rest = "numpy:cpu" }, precision = { "numba:cpu" = "float32", "numpy:cpu" = "float64" }, overlap = true },
]
[scene]
name = "tiny"
assets_config = "TINY"
[[players]]
asset = "default_body"
features = "full"
count = 2
[[players]]
asset = "default_body"
features = "mesh_only"
count = 1
[[players]]
asset = "default_body"
features = "normals_only"
count = 1
poses = "animation"
[measure]
warmup = 1
rounds = 2
min_time_s = 0.001
min_reps = 2
max_reps = 6
'''


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    scene = _write(tmp, SCENE)
    runner = CliRunner()
    args = ["run", str(scene), "--artifacts", str(tmp / "cache"), "--json", str(tmp / "run.json"),
            "--markdown", str(tmp / "run.md"), "--plot", str(tmp / "plots"), "--players", "1,4"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output + repr(first.exception)
    second = runner.invoke(app, args)
    assert second.exit_code == 0, second.output
    return tmp, first.output, second.output


def test_run_writes_json_that_validates_markdown_and_plots(tiny_run):
    tmp, output, _ = tiny_run
    result = json.loads((tmp / "run.json").read_text())
    validate(result, RUN_SCHEMA)
    assert result["schema"] == "swishbench.run/2"
    assert result["machine"]["git"] is None or len(result["machine"]["git"]["commit"]) == 40
    assert "thread_pools" in result["machine"] and result["rates"]
    for a in result["artifacts"]:
        assert len(a["bake_sha256"]) == 64 and len(a["model_sha256"]) == 64
    names = [b["name"] for b in result["backends"]]
    assert names == ["numpy:cpu", "numba then numpy", "overlapped"]
    for b in result["backends"]:
        stages = {s["stage"]: s for s in b["stages"]}
        assert stages["deform"]["players"] == 3 and stages["unpack"]["players"] == 3
        assert stages["inference"]["players"] == 4
        assert list(stages)[0] == "upload" and list(stages)[-1] == "frame"
        for s in stages.values():
            assert s["median_us"] > 0 and s["per_player_us"] == pytest.approx(s["median_us"] / s["players"])
            # every sample is kept, and the statistics are those of the samples
            assert len(s["samples_us"]["device"]) == s["reps"] == len(s["samples_us"]["thread"])
            # samples are kept to 0.1 ns (SAMPLE_DIGITS), so their median may differ by half of that
            assert s["median_us"] == pytest.approx(float(np.median(s["samples_us"]["device"])), rel=1e-6, abs=5e-5)
            assert (s["mode"], s["timer"]) == ("host", "wall")
        roof = stages["deform"]["roofline"]  # valid iff no fraction exceeds the measured peak, and said where not
        over = [k for k in ("bandwidth_fraction", "compute_fraction") if (roof[k] or 0.0) > roofline.OVER_PEAK_ALLOWANCE]
        assert roof["valid"] is (not over) and ("invalid" in roof) is bool(over)
        assert all(c["match"] for c in b["memory_check"]), b["memory_check"]
        work = [stages[s]["roofline"]["bytes"] for s in ("inference", "deform", "select", "unpack")]
        assert stages["frame"]["roofline"]["bytes"] == pytest.approx(sum(work)) and min(work) > 0
        assert b["accuracy"]["vertex_rmse_mm"] > 0 and b["accuracy"]["normal_mean_deg"] >= 0
    mixed = {s["stage"] for s in result["backends"][1]["stages"]}
    assert "transfer weights numba:cpu -> numpy:cpu" in mixed
    overlapped = result["backends"][2]
    assert "transfer rotations+weights numba:cpu -> numpy:cpu" in {s["stage"] for s in overlapped["stages"]}
    sides = overlapped["overlap"]
    frame = next(s for s in overlapped["stages"] if s["stage"] == "frame")
    assert sides["frame_us"] == frame["median_us"] and sides["host_us"] > 0 and sides["device_us"] > 0
    assert sides["host_steps"] == ["upload", "inference", "transfer rotations+weights numba:cpu -> numpy:cpu"]
    assert sides["device_steps"] == ["deform", "select", "unpack"]
    rows = {r["stage"]: r["median_us"] for r in overlapped["stages"]}
    assert sides["host_us"] == pytest.approx(sum(rows[s] for s in sides["host_steps"]))
    assert "overlapped: the device frame N under the host inference of N+1" in overlapped["notes"]
    assert result["backends"][1]["overlap"] is None
    # the same kernels: the overlap changes when outputs appear, not what they are
    assert overlapped["accuracy"]["vertex_rmse_mm"] == result["backends"][1]["accuracy"]["vertex_rmse_mm"]
    assert [p["players"] for p in result["sweep"]] == [1, 4]
    fits = {(f["backend"], f["stage"]): f for f in result["cost_fit"]}
    assert fits[("numpy:cpu", "frame")]["points"] == 2
    md = (tmp / "run.md").read_text()
    assert "| Stage | Device | Mode | Timer | Per Player (us)" in md and "| Major Allocations | Single Alloc | Count | Total Alloc |" in md
    for png in ("stages.png", "players.png"):
        assert (tmp / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plain = " ".join(ANSI.sub("", output).split())
    assert "Per Player (us)" in plain and "Major Allocations" in plain


def test_second_run_rebakes_nothing_and_says_so(tiny_run):
    _, first, second = tiny_run
    assert "baked and trained now" in " ".join(first.split())
    assert "cached: nothing re-baked or re-trained" in " ".join(second.split())


def test_plan_shows_cached_assets_and_validates(tiny_run):
    tmp, _, _ = tiny_run
    out = tmp / "plan.json"
    result = CliRunner().invoke(app, ["plan", str(tmp / "scene.toml"), "--artifacts", str(tmp / "cache"),
                                      "--json", str(out)])
    assert result.exit_code == 0, result.output
    plan = json.loads(out.read_text())
    validate(plan, PLAN_SCHEMA)
    (asset,) = plan["assets"]
    assert (asset["bake"], asset["model"]) == ("cached", "cached")
    assert asset["mesh_players"] == 3 and asset["normal_players"] == 3


def test_a_cached_scene_runs_without_the_bake_phase(tiny_run):
    """With its artifacts cached, a run needs only the bake file and the model file: none of
    the bake phase's code (the job, the asset set-up, garment, colliders, cloth, simulation,
    pose sampling, normal-map generation) is imported; the joint limits of the animated
    players come from the bake file (/rig/limits)."""
    import subprocess
    import sys

    tmp, _, _ = tiny_run
    code = ("import sys\nfrom swishbench.cli import main\nsys.argv = ['swishbench', 'run', sys.argv[1], '--artifacts', "
            "sys.argv[2], '--players', '1']\ntry:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "print('MODULES', ' '.join(sorted(m for m in sys.modules if m.startswith('swishbench.pipeline'))))\n")
    env = {**__import__("os").environ, "SWISHBENCH_SKIP_RATES": "1", "COLUMNS": "200"}
    out = subprocess.run([sys.executable, "-c", code, str(tmp / "scene.toml"), str(tmp / "cache")], capture_output=True,
                         text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    loaded = next(line for line in out.stdout.splitlines() if line.startswith("MODULES")).split()[1:]
    allowed = {"swishbench.pipeline", "swishbench.pipeline.bake", "swishbench.pipeline.bake.bakefile",
               "swishbench.pipeline.learn", "swishbench.pipeline.learn.model", "swishbench.pipeline.learn.evaluate"}
    assert set(loaded) <= allowed, f"bake-phase modules imported by a cached run: {sorted(set(loaded) - allowed)}"
