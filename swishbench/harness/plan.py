"""`swishbench plan`: what a scene requires, without running it.

The assets to bake and train (and which are already cached), the stages that will run
per asset with the players that use them, the backend columns, and the allocation table
of the scene's memory model (the same ``allocations`` rows as a run's JSON).
"""

from __future__ import annotations

from rich.console import Group
from rich.table import Table

from swishbench.harness.measure import memory_model
from swishbench.harness.report.run_report import memory_table
from swishbench.harness.scene import artifacts
from swishbench.harness.scene.players import asset_players, stage_players


def make_plan(prepared) -> dict:
    scene, cfg = prepared.scene, prepared.cfg
    assets, dims = [], {}
    for ap in asset_players(scene):
        found = artifacts.locate(cfg, ap.asset, prepared.root)
        dims[ap.asset] = memory_model.AssetDims.from_config(cfg, artifacts.game_vertices(cfg, found))
        assets.append({"asset": ap.asset, "players": ap.count, "mesh_players": ap.layout.mesh,
                       "normal_players": ap.layout.normals, "stages": list(ap.layout.stages),
                       "bake": "cached" if found.bake_cached else "to bake",
                       "model": "cached" if found.model_cached else "to train",
                       "directory": str(found.directory)})
    counts = stage_players(asset_players(scene))
    rows = memory_model.memory_model(scene, dims)
    return {
        "schema": "swishbench.plan/1",
        "scene": {"name": scene.scene.name, "source": str(prepared.source), "players": scene.total_players},
        "assets": assets,
        "stages": [{"stage": s, "players": n} for s, n in counts.items() if n > 0],
        "backends": [{"name": b.name, "placement": b.stage_placement(), "status": backend_status(b, prepared)}
                     for b in prepared.specs],
        "allocations": [{k: r.as_dict()[k] for k in ("name", "single_bytes", "count", "total_bytes")} for r in rows],
        "memory_model": {"rows": [r.as_dict() for r in rows], "total_bytes": memory_model.total_bytes(rows),
                         "texture_format": scene.runtime.textures.format, "precision": scene.runtime.precision},
        "artifacts": str(prepared.root),
    }


def backend_status(spec, prepared) -> str:
    """'ready', or why this machine cannot run the column."""
    from swishbench.errors import ConfigError
    from swishbench.harness.session import validate_backends

    try:
        validate_backends([spec], prepared.scene, prepared.source)
    except ConfigError as e:
        return "not here: " + str(e).split("): ", 1)[-1]
    return "ready"


def plan_renderable(plan: dict):
    t = Table(title=f"Plan: {plan['scene']['name']} ({plan['scene']['players']} players)", title_justify="left")
    for h in ("asset", "players", "mesh / normal maps", "stages", "bake", "model"):
        t.add_column(h)
    for a in plan["assets"]:
        t.add_row(a["asset"], str(a["players"]), f"{a['mesh_players']} / {a['normal_players']}", ", ".join(a["stages"]),
                  a["bake"], a["model"])
    b = Table(title="Backends", title_justify="left")
    b.add_column("column")
    b.add_column("placement")
    b.add_column("on this machine")
    for col in plan["backends"]:
        b.add_row(col["name"], ", ".join(f"{s}@{w}" for s, w in col["placement"].items()), col["status"])
    return Group(t, b, memory_table(plan))
