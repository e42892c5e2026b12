"""Dynamic ground truth: whole animations played at the protocol's frame rate.

The per-pose bake (:mod:`swishbench.pipeline.bake.simulate`) brings each pose to rest: it
holds what a stateless deformer can learn. Here the cloth carries its state from frame to
frame instead, so a loose part swings and lags behind the body: the motion a secondary-motion
model has to learn (Holden et al. 2019, learned in the PCA subspace).

- :func:`dynamic_animations`: smooth random animations inside the joint limits, sampled at
  the frame rate, with motion in a band of frequencies [Hz] (fast enough to excite the cloth).
- :func:`run_trajectories`: the first frame settled by the bake's own protocol, then every
  later frame one solver frame, the joints moving linearly from the previous frame's pose
  over its substeps; the same solver and damping as the bake, no settling between frames.
- :func:`trajectory_offsets`: each frame's in-game offsets in the rest frame, as the bake's.
- :func:`dynamic_poses`: a config's ``[dynamics]`` animations and their train/test split
  (whole animations), which the bake writes into its file's ``/dynamic`` group.
"""

from __future__ import annotations

import numpy as np

from swishbench.errors import SwishbenchError
from swishbench.pipeline.bake.simulate import game_offsets, run_protocol
from swishbench.rig import N_SPINE, sinusoid_animations


def dynamic_animations(limits, count: int, frames: int, fps: float, hz: tuple[float, float],
                       rng: np.random.Generator) -> np.ndarray:
    """``count`` animations of ``frames`` frames at ``fps`` (count, frames, 4, 2) [rad]:
    :func:`swishbench.rig.sinusoid_animations` with frequencies in ``hz`` over seconds, so
    they move at the chosen rates whatever the animation's length."""
    low, high = float(hz[0]), float(hz[1])
    if not (0.0 < low <= high) or frames < 2 or fps <= 0:
        raise SwishbenchError(f"dynamic animations: need 0 < hz[0] <= hz[1], >= 2 frames and fps > 0; got hz "
                              f"{hz}, {frames} frames, {fps} fps")
    return sinusoid_animations(limits, count, np.arange(frames) / fps, (low, high), rng)


def dynamic_poses(cfg, limits) -> tuple[np.ndarray, np.ndarray]:
    """The ``[dynamics]`` animations of ``cfg`` (A, T, 4, 2) [rad], T = seconds x fps frames,
    and their split (A,) uint8 (0 train, 1 test: ``test_fraction`` of the animations, whole),
    both drawn from ``dynamics.seed``."""
    d = cfg.dynamics
    frames = max(2, int(round(d.seconds * cfg.solver.fps)))
    rng = np.random.default_rng([d.seed, 36])
    angles = dynamic_animations(limits, d.animations, frames, cfg.solver.fps, d.hz, rng)
    split = np.zeros(d.animations, dtype=np.uint8)
    split[rng.permutation(d.animations)[:int(round(d.test_fraction * d.animations))]] = 1
    return angles, split


def run_trajectories(setup, solver, angles: np.ndarray, clock: dict | None = None,
                     progress=None) -> np.ndarray:
    """Sim positions (A, T, Nsim, 3) [m] of animations ``angles`` (A, T, 4, 2) played at the
    protocol's frame rate: frame 0 settled by :func:`run_protocol` (neutral to the first
    pose, then settled), each later frame one solver frame with the joints moving linearly
    from the previous frame's pose over its substeps, at the solver's base damping.
    ``clock``: run_protocol's split of the first frame's time (see there); ``progress(frames
    done, frames)`` after each frame."""
    angles = np.asarray(angles, dtype=np.float64)
    if angles.ndim != 4 or angles.shape[2:] != (N_SPINE, 2) or angles.shape[1] < 1:
        raise SwishbenchError(f"dynamic bake: animations must be (A, T >= 1, {N_SPINE}, 2) joint angles, "
                              f"got {angles.shape}")
    setup.limits.check(angles.reshape(-1, N_SPINE, 2), source="dynamic animations")
    count, frames = angles.shape[:2]
    x, v = run_protocol(setup, solver, angles[:, 0], clock=clock)
    out = np.empty((count, frames) + x.shape[1:])
    out[:, 0] = x
    n_sub = setup.config.solver.substeps
    frac = (np.arange(n_sub + 1) / n_sub)[:, None, None, None]  # kinematic states 0..S of a frame
    damping = setup.config.solver.damping
    solver.begin(x, v)
    try:
        for f in range(1, frames):
            moving = (1.0 - frac) * angles[None, :, f - 1] + frac * angles[None, :, f]  # (S + 1, A, 4, 2)
            solver.step(setup.kinematics(moving), damping)
            out[:, f] = solver.positions()
            if progress:
                progress(f + 1, frames)
    finally:
        solver.end()
    return out


def trajectory_offsets(setup, angles: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """In-game vertex offsets (A, T, N, 3) [m] in the rest frame of every frame of
    :func:`run_trajectories` (the bake's ``game/offsets`` definition, frame by frame)."""
    count, frames = angles.shape[:2]
    flat_angles = angles.reshape(count * frames, N_SPINE, 2)
    R, t = setup.transforms(flat_angles)
    _, offsets = game_offsets(setup, positions.reshape(count * frames, *positions.shape[2:]), R, t)
    return offsets.reshape(count, frames, *offsets.shape[1:])
