"""Everything fixed about one asset's bake: rig, colliders, meshes, cloth model, texel maps."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property, partial

import numpy as np

from swishbench import kernels
from swishbench.config import Config, resolve_asset
from swishbench.pipeline.bake.cloth import ClothModel, build_cloth_model
from swishbench.pipeline.bake.colliders import ColliderRig, PosedColliders, RestColliders, nearest_rotations, push_out
from swishbench.pipeline.bake.garment import GameMesh, SimMesh, build_sim_mesh, load_user_mesh, tube_mesh
from swishbench.pipeline.bake.normalmap import UVRasterizer
from swishbench.rig import JointLimits, Skeleton, angles_to_quats, skin, skin_weights

KINEMATICS_CHUNK = 256  # poses per kinematics task


def _pool() -> ThreadPoolExecutor:
    if not hasattr(_pool, "executor"):
        try:
            cores = len(os.sched_getaffinity(0))
        except AttributeError:
            cores = os.cpu_count() or 1
        _pool.executor = ThreadPoolExecutor(max_workers=max(1, min(16, cores)), thread_name_prefix="kinematics")
    return _pool.executor


def joint_limits(cfg: Config) -> JointLimits:
    """The rig's joint limits (what pose sampling needs, without building the cloth)."""
    rig = cfg.rig
    twist = rig.twist_deg if not isinstance(rig.twist_deg, list) else [list(p) for p in rig.twist_deg]
    side = rig.side_deg if not isinstance(rig.side_deg, list) else [list(p) for p in rig.side_deg]
    return JointLimits.from_degrees(twist, side)


@dataclass
class AssetSetup:
    name: str
    config: Config
    skeleton: Skeleton
    limits: JointLimits
    colliders: RestColliders
    collider_rig: ColliderRig
    game: GameMesh
    sim: SimMesh
    model: ClothModel
    game_weights: np.ndarray  # (N, 5) skin weights of the in-game mesh
    sim_weights: np.ndarray  # (Nsim, 5)

    @classmethod
    def build(cls, cfg: Config, name: str) -> "AssetSetup":
        rig = cfg.rig
        skeleton = Skeleton(np.asarray(rig.joint_heights, dtype=np.float64), float(rig.top))
        limits = joint_limits(cfg)
        body, equipment = resolve_asset(cfg, name)
        colliders = RestColliders.build(skeleton, body, equipment)
        game = load_user_mesh(cfg.garment.mesh) if cfg.garment.mesh else tube_mesh(cfg.garment, colliders)
        sim = build_sim_mesh(game, cfg.garment)
        model = build_cloth_model(sim, colliders, cfg.solver)
        sharp = rig.skin_sharpness
        return cls(
            name=name, config=cfg, skeleton=skeleton, limits=limits, colliders=colliders,
            collider_rig=ColliderRig(colliders, skeleton, sharp), game=game, sim=sim, model=model,
            game_weights=skin_weights(game.rest[:, 1], skeleton, sharp),
            sim_weights=skin_weights(sim.rest[:, 1], skeleton, sharp),
        )

    # ------------------------------------------------------------------ kinematics
    def transforms(self, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Skinning transforms (..., 5, 3, 3), (..., 5, 3) of poses (..., 4, 2) [rad]."""
        return self.skeleton.world_transforms(angles_to_quats(angles))

    def kinematics(self, angles: np.ndarray) -> dict[str, np.ndarray]:
        """Kinematic state for poses (S, B, 4, 2): pins and posed colliders with leading (S, B).

        The S x B poses are split over a thread pool, each chunk one compiled ``nogil`` pass
        (kernels/numba_kinematics.py) where numba is installed, else numpy (which releases
        the GIL only inside its operations): on a GPU bake this host work would otherwise
        outlast the solver.
        """
        lead = angles.shape[:2]
        flat = angles.reshape(-1, *angles.shape[2:])
        compiled = kernels.compiled("numba_kinematics")
        one = self._kinematics_flat if compiled is None else partial(self._kinematics_compiled, compiled)
        chunks = [flat[i:i + KINEMATICS_CHUNK] for i in range(0, len(flat), KINEMATICS_CHUNK)]
        parts = list(_pool().map(one, chunks)) if len(chunks) > 1 else [one(flat)]
        return {k: np.ascontiguousarray(np.concatenate([p[k] for p in parts]).reshape(*lead, *parts[0][k].shape[1:]))
                for k in parts[0]}

    def _kinematics_flat(self, angles: np.ndarray) -> dict[str, np.ndarray]:
        """The kinematics of poses (P, 4, 2) in numpy: the reference of the compiled path."""
        R, t = self.transforms(angles)
        pinned = self.model.pinned
        pins = skin(self.sim.rest[pinned], self.sim_weights[pinned], R, t)
        posed = self.collider_rig.pose(R, t)
        # Skinning can pull the attached ring into a bending body; lift it out first so
        # the kinematic particles never sit inside a collider.
        push_out(pins, self.colliders, posed, self.config.solver.thickness)
        return {"pins": pins, "capsules": posed.capsules, "box_centers": posed.box_centers, "box_rot": posed.box_rot}

    @cached_property
    def _kinematics_constants(self) -> tuple[np.ndarray, ...]:
        """The compiled kinematics' inputs that never change: joint heights, the pins' rest
        positions and weights, the capsule end points' and box centres' and their weights."""
        pinned, rig, rest = self.model.pinned, self.collider_rig, self.colliders
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        return (f64(self.skeleton.joint_heights), f64(self.sim.rest[pinned]), f64(self.sim_weights[pinned]),
                f64(rest.capsules.reshape(-1, 3)), f64(rig._cap_w), f64(rest.box_centers), f64(rig._box_w))

    def _kinematics_compiled(self, k, angles: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`_kinematics_flat` as one compiled pass over the poses (the box rotations,
        the polar factor of the blended matrices, by numpy's SVD as ColliderRig.pose; the
        push-out the same call as there)."""
        angles = np.ascontiguousarray(angles, dtype=np.float64)
        n, rest = len(angles), self.colliders
        heights, pin_rest, pin_w, cap_rest, cap_w, box_rest, box_w = self._kinematics_constants
        pins = np.empty((n, len(pin_rest), 3))
        caps = np.empty((n, len(cap_rest), 3))
        centers = np.empty((n, len(box_rest), 3))
        blend = np.empty((n, len(box_rest), 3, 3))
        k.pose_kinematics(angles, heights, pin_rest, pin_w, cap_rest, cap_w, box_rest, box_w, pins, caps, centers, blend)
        rot = nearest_rotations(blend)
        caps = caps.reshape(n, -1, 2, 3)
        posed = PosedColliders(caps, centers, rot)
        push_out(pins, rest, posed, self.config.solver.thickness)  # numba_xpbd.push_out: serial, nogil
        return {"pins": pins, "capsules": caps, "box_centers": centers, "box_rot": rot}

    # ------------------------------------------------------------------ normal maps
    @cached_property
    def fine_raster(self) -> UVRasterizer:
        nm = self.config.normal_map
        return UVRasterizer(self.sim.fine_uv, self.sim.fine_faces, nm.height, nm.width)

    @cached_property
    def uv_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """Metres of rest in-game surface per unit of u and of v, per texel (H, W)."""
        g = self.game
        p = g.rest[g.faces]
        uv = g.uv[g.faces]
        dp = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], -1)  # (F, 3, 2)
        duv = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], -1)  # (F, 2, 2)
        ok = np.abs(np.linalg.det(duv)) > 1e-14
        jac = np.zeros((len(g.faces), 3, 2))
        jac[ok] = dp[ok] @ np.linalg.inv(duv[ok])  # dP/d(u, v)
        su, sv = np.linalg.norm(jac[..., 0], axis=-1), np.linalg.norm(jac[..., 1], axis=-1)
        # Per-vertex means of the faces around each vertex, interpolated over the UV layout.
        counts = np.zeros(len(g.rest))
        acc = np.zeros((len(g.rest), 2))
        for k in range(3):
            np.add.at(acc, g.faces[ok, k], np.stack([su[ok], sv[ok]], -1))
            np.add.at(counts, g.faces[ok, k], 1.0)
        per_vertex = acc / np.maximum(counts, 1.0)[:, None]
        nm = self.config.normal_map
        raster = UVRasterizer(g.uv, g.faces, nm.height, nm.width)
        scale = raster.interpolate(per_vertex.T)
        return np.maximum(scale[0], 1e-6), np.maximum(scale[1], 1e-6)
