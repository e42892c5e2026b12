"""The cloth model handed to the XPBD kernels: particles, coloured constraints, colliders.

Stretch constraints are the sim mesh's edges; bending constraints join the two vertices
opposite each interior edge (the "wing" distance, so every constraint is a distance
constraint with its own compliance and one kernel projects them all). Constraints are
graph-coloured (networkx greedy colouring of the constraint conflict graph): no two
constraints of a colour share a particle, so a colour is projected in parallel and the
Gauss-Seidel sweep is deterministic on every backend.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import trimesh

from swishbench.config import SolverConfig
from swishbench.pipeline.bake.colliders import RestColliders
from swishbench.pipeline.bake.garment import SimMesh


@dataclass(frozen=True)
class ClothModel:
    """Flat arrays for the solver kernels (float64 unless stated).

    rest (N, 3) [m]; inv_mass (N,) [1/kg], 0 for attached particles; pinned (Np,) int32
    particle ids; constraints (C, 2) int32 sorted by colour; rest_length (C,) [m];
    compliance (C,) [m/N]; colour_offsets (K+1,) int32 (colour k is rows
    offsets[k]:offsets[k+1]); capsule radii (Cc,) and box half extents (Cb, 3) [m].
    """

    rest: np.ndarray
    inv_mass: np.ndarray
    pinned: np.ndarray
    constraints: np.ndarray
    rest_length: np.ndarray
    compliance: np.ndarray
    colour_offsets: np.ndarray
    capsule_radii: np.ndarray
    box_half: np.ndarray
    n_stretch: int
    settings: SolverConfig = field(repr=False)

    @property
    def n_particles(self) -> int:
        return len(self.rest)

    @property
    def n_colours(self) -> int:
        return len(self.colour_offsets) - 1

    @property
    def dt(self) -> float:
        """Substep length [s]."""
        return 1.0 / (self.settings.fps * self.settings.substeps)


def colour_constraints(pairs: np.ndarray, n_particles: int) -> np.ndarray:
    """Colour of each constraint (C,) such that no two of a colour share a particle."""
    graph = nx.Graph()
    graph.add_nodes_from(range(len(pairs)))
    incident: list[list[int]] = [[] for _ in range(n_particles)]
    for c, (i, j) in enumerate(pairs):
        incident[i].append(c)
        incident[j].append(c)
    for group in incident:
        for a in range(len(group)):
            for b in range(a + 1, len(group)):
                graph.add_edge(group[a], group[b])
    colouring = nx.greedy_color(graph, strategy="largest_first")
    return np.array([colouring[c] for c in range(len(pairs))], dtype=np.int32)


def build_cloth_model(sim: SimMesh, colliders: RestColliders, settings: SolverConfig) -> ClothModel:
    mesh = trimesh.Trimesh(sim.rest, sim.faces, process=False)
    stretch = np.sort(mesh.edges_unique, axis=1)
    bend = np.sort(mesh.face_adjacency_unshared, axis=1)
    pairs = np.concatenate([stretch, bend]).astype(np.int32)
    compliance = np.concatenate(
        [np.full(len(stretch), settings.stretch_compliance), np.full(len(bend), settings.bend_compliance)]
    )
    colour = colour_constraints(pairs, len(sim.rest))
    # Stable sort keeps stretch before bend inside a colour: the order is part of the spec.
    order = np.argsort(colour, kind="stable")
    counts = np.bincount(colour)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    pairs, compliance = pairs[order], compliance[order]
    rest_length = np.linalg.norm(sim.rest[pairs[:, 0]] - sim.rest[pairs[:, 1]], axis=1)

    area = mesh.area_faces
    mass = np.zeros(len(sim.rest))
    for k in range(3):
        np.add.at(mass, sim.faces[:, k], settings.density * area / 3.0)
    inv_mass = np.where(sim.pinned, 0.0, 1.0 / np.maximum(mass, 1e-12))
    return ClothModel(
        rest=sim.rest.copy(), inv_mass=inv_mass, pinned=np.flatnonzero(sim.pinned).astype(np.int32),
        constraints=pairs, rest_length=rest_length, compliance=compliance, colour_offsets=offsets,
        capsule_radii=colliders.radii.copy(), box_half=colliders.box_half.copy(),
        n_stretch=int(len(stretch)), settings=settings,
    )
