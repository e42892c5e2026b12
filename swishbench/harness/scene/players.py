"""A scene's players per asset: their order in the runtime (so each stage works on one
contiguous range), the runtime :class:`Layout`, and the input poses they play."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swishbench.backends.base import Layout
from swishbench.errors import SwishbenchError
from swishbench.harness.scene.spec import PlayerGroup, Scene

# Mesh-only players first, full players in the middle, normals-only last: deform then
# reads rows [0, mesh) and select/unpack rows [players - normals, players). The dynamic
# players (mesh-only or full) meet in the middle, mesh-only last and full first, so the
# dynamics stage reads one contiguous range too.
_ORDER = {("mesh_only", False): 0, ("mesh_only", True): 1, ("full", True): 2, ("full", False): 3,
          ("normals_only", False): 4}


def _order(g: PlayerGroup) -> int:
    return _ORDER[(g.features, g.dynamics)]


@dataclass(frozen=True)
class AssetPlayers:
    asset: str
    groups: tuple[PlayerGroup, ...]  # in runtime order
    layout: Layout

    @property
    def count(self) -> int:
        return self.layout.players

    def group_rows(self) -> list[tuple[PlayerGroup, slice]]:
        out, row = [], 0
        for g in self.groups:
            out.append((g, slice(row, row + g.size)))
            row += g.size
        return out


def asset_players(scene: Scene) -> list[AssetPlayers]:
    out = []
    for asset in scene.assets():
        groups = tuple(sorted(scene.groups_of(asset), key=_order))
        n = sum(g.size for g in groups)
        mesh = sum(g.size for g in groups if g.features != "normals_only")
        normals = sum(g.size for g in groups if g.features != "mesh_only")
        dynamic = sum(g.size for g in groups if g.dynamics)
        start = sum(g.size for g in groups if _order(g) < _ORDER[("mesh_only", True)])
        out.append(AssetPlayers(asset, groups, Layout(n, mesh, normals, dynamic=dynamic, dynamic_start=start)))
    return out


def stage_players(players: list[AssetPlayers]) -> dict[str, int]:
    """Players that use each stage, over the scene (per-player cost divides by these)."""
    from swishbench.backends.base import FRAME_STAGES

    counts = {s: sum(a.layout.count(s) for a in players if a.layout.runs(s)) for s in FRAME_STAGES}
    if not counts["dynamics"]:  # a scene without dynamic players has no such stage
        del counts["dynamics"]
    return counts


def pose_frames(ap: AssetPlayers, test_rotations: np.ndarray, limits, frames: int, seed: int) -> list[np.ndarray]:
    """``frames`` arrays (players, 4, 4) of input rotations, one per timed repetition (they
    rotate between frames so that no stage times a cached answer).

    ``test``: player i at frame f plays test pose (7 i + f) mod n_test; ``animation``: each
    player follows its own smooth procedural trajectory inside the joint limits.
    """
    from swishbench.rig import angles_to_quats, learning_animations

    out = np.zeros((frames, ap.count, 4, 4))
    rng = np.random.default_rng(seed)
    for g, rows in ap.group_rows():
        n = rows.stop - rows.start
        if g.poses == "test":
            if len(test_rotations) == 0:
                raise SwishbenchError(f"asset '{ap.asset}': its bake has no clean test poses for players.poses = 'test'; "
                                      "use poses = 'animation' or bake more poses")
            idx = (7 * np.arange(n)[None, :] + np.arange(frames)[:, None]) % len(test_rotations)
            out[:, rows] = test_rotations[idx]
        else:
            angles = learning_animations(limits, n, frames, rng).reshape(n, frames, 4, 2)
            out[:, rows] = angles_to_quats(np.swapaxes(angles, 0, 1))
    return list(out)


def drama_of(ap: AssetPlayers, scene: Scene) -> float:
    """One drama factor per runtime: the groups of an asset must agree (a runtime applies one)."""
    values = {g.drama if g.drama is not None else scene.runtime.drama for g in ap.groups}
    if len(values) > 1:
        raise SwishbenchError(f"asset '{ap.asset}': its player groups use different drama factors {sorted(values)}; "
                              "one runtime per asset applies one factor")
    return values.pop()
