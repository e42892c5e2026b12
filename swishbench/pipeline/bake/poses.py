"""Pose samples: procedural learning animations, Sobol samples of the limit box, a user file.

All sources are seeded and deterministic. A pose is (twist, side) per spine joint
(P, 4, 2) [rad]. Every pose belongs to a *trajectory*: the frames of one learning
animation share one, each Sobol or file pose is its own. The train/test split is drawn
once from the seed, by trajectory (``split = "trajectory"``, the default): an animation
is wholly train or wholly test, so no test frame has its neighbour frames among the
training poses (with a random split over poses, test frames lay a median 0.41
half-ranges from their nearest training pose, against 0.86 for Sobol poses).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import qmc

from swishbench.config import PoseConfig
from swishbench.errors import PoseError
from swishbench.rig import DOF_NAMES, N_SPINE, SPINE_JOINTS, JointLimits, learning_animations  # noqa: F401

SOURCE_ANIMATION, SOURCE_SOBOL, SOURCE_FILE = 0, 1, 2
FILE_COLUMNS = tuple(f"{j}_{d}_deg" for j in SPINE_JOINTS for d in DOF_NAMES)


@dataclass(frozen=True)
class PoseSet:
    angles: np.ndarray  # (P, 4, 2) [rad]
    source: np.ndarray  # (P,) uint8: 0 animation, 1 sobol, 2 file
    split: np.ndarray  # (P,) uint8: 0 train, 1 test
    trajectory: np.ndarray  # (P,) int32: trajectory id (an animation's frames share one)
    frame: np.ndarray  # (P,) int32: frame within the trajectory (0 for single poses)

    def __len__(self) -> int:
        return len(self.angles)


def sobol_samples(limits: JointLimits, count: int, seed: int) -> np.ndarray:
    if count == 0:
        return np.zeros((0, N_SPINE, 2))
    unit = qmc.Sobol(d=N_SPINE * 2, scramble=True, seed=seed).random(count)
    low, high = limits.low.ravel(), limits.high.ravel()
    return (low + unit * (high - low)).reshape(count, N_SPINE, 2)


def read_pose_file(path: str | Path, limits: JointLimits) -> np.ndarray:
    """CSV with a header naming the 8 columns ``spine_K_{twist,side}_deg`` (any order)."""
    path = Path(path)
    try:
        with open(path) as f:
            header = [h.strip() for h in f.readline().split(",")]
            rows = [line for line in f if line.strip() and not line.lstrip().startswith("#")]
    except OSError as e:
        raise PoseError(f"{path}: cannot read pose file ({e.strerror})") from None
    missing = [c for c in FILE_COLUMNS if c not in header]
    if missing:
        raise PoseError(f"{path}: missing columns {missing}; expected {list(FILE_COLUMNS)}")
    values = np.full((len(rows), len(header)), np.nan)
    for r, line in enumerate(rows):
        cells = line.split(",")
        if len(cells) != len(header):
            raise PoseError(f"{path}: line {r + 2} has {len(cells)} fields, header has {len(header)}")
        for c, cell in enumerate(cells):
            try:
                values[r, c] = float(cell)
            except ValueError:
                raise PoseError(f"{path}: line {r + 2}, column '{header[c]}': not a number: {cell.strip()!r}") from None
    cols = [header.index(c) for c in FILE_COLUMNS]
    angles = np.radians(values[:, cols]).reshape(-1, N_SPINE, 2)
    limits.check(angles, source=str(path))
    return angles


def sample_poses(cfg: PoseConfig, limits: JointLimits) -> PoseSet:
    rng = np.random.default_rng(cfg.seed)
    parts = [
        (learning_animations(limits, cfg.animations, cfg.animation_frames, rng), SOURCE_ANIMATION),
        (sobol_samples(limits, cfg.sobol, cfg.seed), SOURCE_SOBOL),
    ]
    if cfg.file:
        parts.append((read_pose_file(cfg.file, limits), SOURCE_FILE))
    angles = np.concatenate([a for a, _ in parts])
    source = np.concatenate([np.full(len(a), s, dtype=np.uint8) for a, s in parts])
    limits.check(angles, source="sampled poses")
    n_anim = cfg.animations * cfg.animation_frames
    trajectory = np.concatenate([np.repeat(np.arange(cfg.animations), cfg.animation_frames),
                                 cfg.animations + np.arange(len(angles) - n_anim)]).astype(np.int32)
    frame = np.concatenate([np.tile(np.arange(cfg.animation_frames), cfg.animations),
                            np.zeros(len(angles) - n_anim, dtype=np.int64)]).astype(np.int32)
    split = split_poses(cfg, source, trajectory)
    return PoseSet(angles, source, split, trajectory, frame)


def split_poses(cfg: PoseConfig, source: np.ndarray, trajectory: np.ndarray) -> np.ndarray:
    """0 train / 1 test per pose. ``trajectory``: ``test_fraction`` of the trajectories of
    each source (rounded; at least one of them stays for training) are test, whole.
    ``random``: ``test_fraction`` of all poses, drawn over poses (leaks neighbouring
    animation frames into both sides; kept to reproduce older bakes)."""
    split = np.zeros(len(source), dtype=np.uint8)
    rng = np.random.default_rng([cfg.seed, 1])
    if cfg.split == "random":
        n_test = int(round(cfg.test_fraction * len(source)))
        split[rng.permutation(len(source))[:n_test]] = 1
        return split
    for s in np.unique(source):
        ids = np.unique(trajectory[source == s])
        n_test = min(int(round(cfg.test_fraction * len(ids))), max(len(ids) - 1, 0))
        test_ids = rng.permutation(ids)[:n_test]
        split[np.isin(trajectory, test_ids) & (source == s)] = 1
    return split
