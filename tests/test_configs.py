"""The shipped specs in bench_configs/: one folder per kind (scenes/, assets/, gate/),
found by their names alone; the paths from before the split load for one release with a
warning; the gate finds a tree's accepted regressions in either layout."""

import os
import re
import shutil
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

from swishbench.cli.options import accepted_default
from swishbench.config import (
    ACCEPTED_REGRESSIONS,
    MOVED,
    MovedSpecWarning,
    accepted_regressions_path,
    load_config,
    presets_dir,
    resolve_spec,
)
from swishbench.errors import ConfigError
from swishbench.harness.scene.spec import assets_config, assets_config_path, load_scene, parse_scene, resolve_path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "bench_configs"
SCENES = sorted(p.name for p in (SHIPPED / "scenes").glob("*.toml"))
CONFIGS = sorted(p.name for p in (SHIPPED / "assets").glob("*.toml") if p.name != "assets.toml")
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "300"}


def swishbench(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "swishbench", *map(str, args)], capture_output=True, text=True,
                          env=ENV, cwd=cwd, timeout=300)


def moved_message(old, new):
    return f"{old} moved to {new}; the old path stops loading in the next release"


# ----------------------------------------------------------------------------- the layout
def test_each_kind_of_file_in_its_folder():
    """Scenes have players, asset configs a [bake] table, assets.toml the presets; nothing
    is left in bench_configs/ itself; the table of moved names is the shipped files."""
    assert presets_dir() == SHIPPED
    assert sorted(p.name for p in SHIPPED.iterdir()) == ["assets", "gate", "scenes"]
    for name in SCENES:
        assert "players" in tomllib.loads((SHIPPED / "scenes" / name).read_text()), name
    for name in CONFIGS:
        assert "bake" in tomllib.loads((SHIPPED / "assets" / name).read_text()), name
    presets = tomllib.loads((SHIPPED / "assets" / "assets.toml").read_text())
    assert "bake" not in presets and {"bodies", "equipment", "assets"} <= set(presets)
    assert [p.name for p in (SHIPPED / "gate").iterdir()] == [ACCEPTED_REGRESSIONS]
    layout = {p.name: p.parent.name for p in SHIPPED.glob("*/*.toml")}
    # every file that lay in bench_configs/ before the split is in the table, in its folder;
    # files shipped since (gate_reference.toml) never had an old path
    since_split = {"gate_reference.toml", "loose_hem.toml", "cpu93_dynamics.toml"}
    assert MOVED == {name: folder for name, folder in layout.items() if name not in since_split}
    assert since_split <= set(layout)


@pytest.mark.parametrize("name", SCENES)
def test_every_shipped_scene_loads_by_name_with_its_asset_config(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene, path = load_scene(name)
        assert path == SHIPPED / "scenes" / name
        assert assets_config_path(scene, path).parent == SHIPPED / "assets"  # the tree's own asset config
        cfg = assets_config(scene, path)
    assert set(scene.assets()) <= set(cfg.assets)
    # its [sweep] table too (as tests/test_sweep.py's check of every shipped scene, whose
    # glob of bench_configs/*.toml finds none since the split)
    from swishbench.harness.scene.sweep_spec import load_sweep_table, parse_table

    table = load_sweep_table(path)
    assert (parse_table(table, path) is None) == (table is None), f"{name}: [sweep] table not parsed"


@pytest.mark.parametrize("name", CONFIGS)
def test_every_shipped_asset_config_loads_by_name(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cfg = load_config(name)
    assert cfg.asset_names()


def test_bare_names_and_new_paths_resolve_without_a_warning(monkeypatch):
    monkeypatch.chdir(ROOT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_scene()[1] == SHIPPED / "scenes" / "default_scene.toml"
        assert resolve_path("gate.toml") == SHIPPED / "scenes" / "gate.toml"  # `swishbench gate gate.toml`
        assert resolve_spec("quick.toml", "assets") == SHIPPED / "assets" / "quick.toml"
        assert resolve_spec("scenes/madden21.toml", "scenes") == SHIPPED / "scenes" / "madden21.toml"
        assert resolve_path("bench_configs/scenes/madden21.toml") == Path("bench_configs/scenes/madden21.toml")
        assert load_config("bench_configs/assets/quick.toml") == load_config("quick.toml")


def test_a_file_in_the_current_directory_comes_before_a_shipped_name(tmp_path, monkeypatch):
    text = re.sub(r"(?m)^batch = \d+", "batch = 7", (SHIPPED / "assets" / "quick.toml").read_text(), count=1)
    (tmp_path / "quick.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    assert load_config("quick.toml").bake.batch == 7


# ----------------------------------------------------------------------------- old paths
@pytest.mark.parametrize("relative", [True, False], ids=["from-the-checkout", "absolute"])
def test_an_old_scene_path_loads_the_new_file_with_a_warning(relative, monkeypatch):
    monkeypatch.chdir(ROOT)
    old = Path("bench_configs/madden21.toml") if relative else SHIPPED / "madden21.toml"
    new = old.parent / "scenes" / "madden21.toml"
    assert not old.exists()
    with pytest.warns(MovedSpecWarning, match=moved_message(old, new)) as record:
        scene, path = load_scene(old)
    assert len(record) == 1 and issubclass(record[0].category, FutureWarning)  # shown by default
    assert Path(record[0].filename) == Path(__file__)  # it names the caller's line, not ours
    assert path == new and path.resolve() == SHIPPED / "scenes" / "madden21.toml"
    assert scene == load_scene("madden21.toml")[0]
    assert assets_config(scene, path) == assets_config(*load_scene("madden21.toml"))


@pytest.mark.parametrize("name", ["quick.toml", "gate_assets.toml"])
def test_an_old_asset_config_path_loads_the_new_file_with_a_warning(name, monkeypatch):
    monkeypatch.chdir(ROOT)
    old, new = Path("bench_configs") / name, Path("bench_configs/assets") / name
    with pytest.warns(MovedSpecWarning, match=moved_message(old, new)):
        cfg = load_config(old)
    assert cfg == load_config(name) and cfg.hash() == load_config(name).hash()


def test_an_old_path_into_another_tree_gets_that_trees_file(tmp_path):
    """As the installed package's copy (site-packages/swishbench/bench_configs/quick.toml)
    or another checkout: the old path gives the same tree's file at its new place, and a
    scene there reads the asset config of its own tree."""
    tree = tmp_path / "swishbench" / "bench_configs"
    (tree / "assets").mkdir(parents=True)
    (tree / "scenes").mkdir()
    quick = re.sub(r"(?m)^batch = \d+", "batch = 5", (SHIPPED / "assets" / "quick.toml").read_text(), count=1)
    (tree / "assets" / "quick.toml").write_text(quick)
    shutil.copy(SHIPPED / "scenes" / "one_player.toml", tree / "scenes" / "one_player.toml")
    with pytest.warns(MovedSpecWarning, match=moved_message(tree / "quick.toml", tree / "assets" / "quick.toml")):
        assert load_config(tree / "quick.toml").bake.batch == 5
    with pytest.warns(MovedSpecWarning, match="one_player.toml moved to"):
        scene, path = load_scene(tree / "one_player.toml")
    assert path == tree / "scenes" / "one_player.toml"
    assert assets_config_path(scene, path) == tree / "assets" / "quick.toml"
    assert assets_config(scene, path).bake.batch == 5


def test_the_cli_shows_the_warning_for_an_old_path():
    """On the command line the warning reaches stderr under Python's default filters."""
    result = swishbench("bake", "bench_configs/quick.toml", "--asset", "ghost", "--out", "unused")
    message = " ".join(result.stderr.split())
    assert result.returncode == 2 and "--asset: unknown asset 'ghost'" in message  # the config loaded
    assert "MovedSpecWarning: " + moved_message("bench_configs/quick.toml", "bench_configs/assets/quick.toml") in message
    result = swishbench("plan", "bench_configs/madden21.toml")
    assert result.returncode == 0, result.stderr
    assert moved_message("bench_configs/madden21.toml", "bench_configs/scenes/madden21.toml") in result.stderr
    result = swishbench("plan", "madden21.toml")
    assert result.returncode == 0 and "MovedSpecWarning" not in result.stderr


# ----------------------------------------------------------------------------- bad names
def test_an_unknown_name_names_the_file_and_the_shipped_ones(monkeypatch):
    monkeypatch.chdir(ROOT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an unknown file is no moved one
        for path in ("nope.toml", "bench_configs/nope.toml"):
            with pytest.raises(ConfigError) as e:
                load_config(path)
            message = str(e.value)
            assert message.startswith(f"{path}: no such config file")
            assert str(SHIPPED / "assets") in message and "quick.toml" in message and "production.toml" in message
            with pytest.raises(ConfigError) as e:
                load_scene(path)
            message = str(e.value)
            assert message.startswith(f"{path}: no such scene file")
            assert str(SHIPPED / "scenes") in message and "madden21.toml" in message and "gate.toml" in message


def test_a_scene_with_an_unknown_asset_config_names_the_scene_the_key_and_the_shipped_configs(tmp_path):
    scene = parse_scene({"scene": {"assets_config": "nope.toml"}, "players": [{"asset": "default_body", "count": 1}]})
    with pytest.raises(ConfigError) as e:
        assets_config(scene, tmp_path / "scene.toml")
    message = str(e.value)
    assert message.startswith(f"{tmp_path / 'scene.toml'}: key 'scene.assets_config': no config file 'nope.toml'")
    assert "quick.toml" in message and str(SHIPPED / "assets") in message


# ----------------------------------------------------------------------------- accepted regressions
def test_accepted_regressions_of_a_tree_in_either_layout(tmp_path):
    """The gate reads a base revision's accepted regressions from its worktree, which may
    be older than the split."""
    new_tree, old_tree, both, none = (tmp_path / n for n in ("new", "old", "both", "none"))
    (new_tree / "bench_configs" / "gate").mkdir(parents=True)
    (new_tree / "bench_configs" / "gate" / ACCEPTED_REGRESSIONS).write_text("accepted = []\n")
    (old_tree / "bench_configs").mkdir(parents=True)
    (old_tree / "bench_configs" / ACCEPTED_REGRESSIONS).write_text("accepted = []\n")
    shutil.copytree(new_tree, both)
    shutil.copy(old_tree / "bench_configs" / ACCEPTED_REGRESSIONS, both / "bench_configs")
    none.mkdir()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an older tree is as committed: nothing to warn about
        assert accepted_regressions_path(new_tree) == new_tree / "bench_configs" / "gate" / ACCEPTED_REGRESSIONS
        assert accepted_regressions_path(old_tree) == old_tree / "bench_configs" / ACCEPTED_REGRESSIONS
        assert accepted_regressions_path(both) == both / "bench_configs" / "gate" / ACCEPTED_REGRESSIONS
        assert accepted_regressions_path(none) == none / "bench_configs" / "gate" / ACCEPTED_REGRESSIONS
        assert accepted_regressions_path(ROOT) == SHIPPED / "gate" / ACCEPTED_REGRESSIONS


def test_the_shipped_accepted_regressions_are_found_and_valid():
    from swishbench.harness.stats.compare import load_accepted

    assert accepted_default() == SHIPPED / "gate" / ACCEPTED_REGRESSIONS and accepted_default().is_file()
    assert load_accepted(accepted_default()) == []
