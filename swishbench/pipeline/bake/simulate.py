"""The transition protocol and the targets of one batch of poses.

From the neutral pose, every joint blends to its target over ``transition_frames``
(smoothstep in time, angles scaled together), then holds for ``settle_frames`` while the
damping ramps up to ``settle_damping``. The final
state gives the targets: in-game vertex offsets in the rest frame, a tangent-space normal
map, the settle residual (max vertex speed) and the penetration depth, with flags.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.bakefile import BatchResult, concat_results  # noqa: F401 (re-exported)
from swishbench.pipeline.bake.colliders import signed_distance
from swishbench.pipeline.bake.garment import vertex_normals
from swishbench.pipeline.bake.normalmap import tangent_normals
from swishbench.rig import angles_to_quats, unskin

FLAG_NOT_SETTLED = 1
FLAG_PENETRATING = 2
FLAG_NOT_FINITE = 4


def smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


# Where a protocol's wall time goes (seconds, summed by run_protocol into ``clock``).
PROTOCOL_CLOCK = ("kinematics_s", "kinematics_wait_s", "steps_s", "state_s")


def run_protocol(setup: AssetSetup, solver, angles: np.ndarray,
                 clock: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Simulate poses (B, 4, 2) from neutral to target and settle.

    Returns the final positions x (B, Nsim, 3) [m] and the velocity over the last frame
    (B, Nsim, 3) [m/s]: the displacement of the last frame over its duration, which (unlike
    the last substep's velocity) does not count contact jitter of a few micrometres as motion.

    ``clock`` (a dict) gets the split of the wall time added to its PROTOCOL_CLOCK keys:
    ``kinematics_s`` the host kinematics computed (on a thread, ahead of the solver: hidden
    unless waited for), ``kinematics_wait_s`` the part the solver waited for, ``steps_s``
    the solver's frames (a device solver's copies of the kinematics, its launches and the
    waits for its device), ``state_s`` the state's copies in and out (begin, the positions
    before the last frame, end). A solver that poses the kinematics on its device
    (``bind_kinematics``: warp on CUDA) gets the frame's blend factors instead; its
    kinematics are then inside ``steps_s`` and the host's stay 0.
    """
    proto, n_sub = setup.config.protocol, setup.config.solver.substeps
    batch = len(angles)
    x = np.repeat(setup.sim.rest[None].astype(np.float64), batch, axis=0)
    v = np.zeros_like(x)
    frac = np.arange(n_sub + 1) / n_sub
    held = []
    frames = proto.transition_frames + proto.settle_frames
    base, settle = setup.config.solver.damping, proto.settle_damping

    clock = {} if clock is None else clock
    for key in PROTOCOL_CLOCK:
        clock.setdefault(key, 0.0)
    computed = []  # seconds of each kinematics_of call (appended on the ahead thread)

    def blend_of(frame):
        """(blend (S+1,), damping) of one frame: the targets' share at its substep boundaries."""
        if frame < proto.transition_frames:
            return smoothstep((frame + frac) / proto.transition_frames), base
        # Ramp the damping up while settling: it kills slow limit cycles of contact and
        # bending without moving the equilibrium (damping does no work at rest).
        ramp = (frame - proto.transition_frames + 1) / proto.settle_frames
        return np.ones(n_sub + 1), base + ramp * (settle - base)

    def kinematics_of(frame):
        t0 = time.perf_counter()
        try:
            return kinematics_at(frame)
        finally:
            computed.append(time.perf_counter() - t0)

    def kinematics_at(frame):
        """(kinematics, damping) of one frame: computed on the host, ahead of the solver."""
        blend, damping = blend_of(frame)
        if frame < proto.transition_frames:
            return setup.kinematics(blend[:, None, None, None] * angles[None]), damping
        if not held:  # the target pose, constant while settling
            held.append(setup.kinematics(np.broadcast_to(angles[None], (n_sub + 1,) + angles.shape)))
        return held[0], damping

    # A device solver keeps x, v on its device from begin() to end(); the host sees them
    # before the last frame (for the velocity) and at the end.
    def lap(key):  # the time since the previous lap goes to clock[key]
        now = time.perf_counter()
        clock[key] += now - last[0]
        last[0] = now

    def simulate(advance):
        """begin, each frame's ``advance(frame)`` (what it returns moves the solver a frame),
        end: the final x and the velocity over the last frame."""
        last[0] = time.perf_counter()
        solver.begin(x, v)
        lap("state_s")
        for frame in range(frames):
            step = advance(frame)
            if frame == frames - 1:
                x_before = solver.positions()
                lap("state_s")
            step()
            lap("steps_s")
        x_end, _ = solver.end()
        lap("state_s")
        return x_end, (x_end - x_before) * setup.config.solver.fps

    last = [0.0]
    if solver.bind_kinematics(setup):  # the solver poses the kinematics on its device
        def on_device(frame):
            if frame == 0:
                solver.pose_targets(angles)
            blend, damping = blend_of(frame)
            return lambda: solver.step_blend(blend, damping)

        return simulate(on_device)

    # Otherwise the next frame's kinematics are computed while the solver runs this one (a
    # GPU solver waits on its device with the GIL released).
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="kinematics-ahead") as ahead:
        upcoming = [ahead.submit(kinematics_of, 0)]

        def on_host(frame):
            kin, damping = upcoming[0].result()
            lap("kinematics_wait_s")
            if frame + 1 < frames:
                upcoming[0] = ahead.submit(kinematics_of, frame + 1)
            return lambda: solver.step(kin, damping)

        out = simulate(on_host)
    clock["kinematics_s"] += sum(computed)
    return out


def targets(setup: AssetSetup, angles: np.ndarray, x: np.ndarray, v: np.ndarray, fft: str,
            fft_threads: int | None = None) -> BatchResult:
    proto = setup.config.protocol
    R, t = setup.transforms(angles)
    finite = np.isfinite(x).all(axis=(1, 2)) & np.isfinite(v).all(axis=(1, 2))
    x = np.where(finite[:, None, None], x, setup.sim.rest)  # keep the math finite; flagged below
    speed = np.sqrt(np.sum(v * v, axis=-1)).max(axis=1)
    sd = signed_distance(x, setup.colliders, setup.collider_rig.pose(R, t))
    penetration = np.maximum(setup.config.solver.thickness - sd, 0.0).max(axis=1)
    flags = np.zeros(len(angles), dtype=np.uint8)
    flags[~(speed <= proto.settle_speed)] |= FLAG_NOT_SETTLED
    flags[penetration > proto.penetration_tolerance] |= FLAG_PENETRATING
    flags[~finite] |= FLAG_NOT_FINITE
    game_pos, offsets = game_offsets(setup, x, R, t)
    maps = normal_maps(setup, x, game_pos, fft, fft_threads)
    return BatchResult(
        rotations=angles_to_quats(angles).astype(np.float32),
        positions=x.astype(np.float32),
        residual=np.where(finite, speed, np.inf).astype(np.float32),
        penetration=penetration.astype(np.float32),
        flags=flags,
        offsets=offsets.astype(np.float32),
        maps=maps,  # float16 already (normal_maps)
    )


def game_offsets(setup: AssetSetup, x: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The in-game vertices of sim positions x (B, Nsim, 3) and their offsets in the rest
    frame (B, N, 3) [m], unskinned by the poses' joint transforms (R, t)."""
    game_pos = x[:, setup.sim.game_to_sim]
    return game_pos, unskin(game_pos, setup.game_weights, R, t) - setup.game.rest


def detail_heights(setup: AssetSetup, x: np.ndarray, game_pos: np.ndarray) -> np.ndarray:
    """Height [m] of each unwelded fine vertex above the in-game surface, (B, M)."""
    sim = setup.sim
    transfer = sim.fine_from_game
    batch, n_game = game_pos.shape[:2]
    flat = np.moveaxis(game_pos, 1, 0).reshape(n_game, -1)
    surface = np.moveaxis((transfer @ flat).reshape(-1, batch, 3), 0, 1)
    normals = vertex_normals(game_pos, setup.game.faces, weld=sim.game_to_sim)
    n_fine = np.moveaxis((transfer @ np.moveaxis(normals, 1, 0).reshape(n_game, -1)).reshape(-1, batch, 3), 0, 1)
    n_fine /= np.maximum(np.linalg.norm(n_fine, axis=-1, keepdims=True), 1e-30)
    return np.sum((x[:, sim.fine_to_sim] - surface) * n_fine, axis=-1)


def normal_maps(setup: AssetSetup, x: np.ndarray, game_pos: np.ndarray, fft: str,
                fft_threads: int | None = None) -> np.ndarray:
    """The tangent-space normal maps (B, H, W, 2) of sim positions x, float16 as the bake file stores them."""
    heights = setup.fine_raster.interpolate(detail_heights(setup, x, game_pos))
    scale_u, scale_v = setup.uv_scale
    return tangent_normals(heights, scale_u, scale_v, periodic_u=setup.game.periodic_u, backend=fft, dtype=np.float16,
                           threads=fft_threads)
