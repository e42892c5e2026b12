"""How far the dynamic ground truth lies from the quasi-static one: the motion a
secondary-motion model has to learn.

The config's ``[dynamics]`` animations (``--animations``, ``--seconds``, ``--hz`` override
them) are played at the frame rate with the cloth's state carried between frames
(pipeline/bake/dynamic.py), and every ``--every``-th frame is baked again quasi-statically by
the bake's own per-pose protocol (from neutral to the frame's pose, settled). Per frame the
in-game vertex offsets (rest frame, as the bake's ``game/offsets``) of both are compared:
the RMS over vertices, then over the frames after the first ``--skip-s`` seconds (frame 0
starts settled, so the motion builds up) and over the animations [mm], with a 95 % bootstrap
interval over animations, per animation, for the held-out animations alone, and the
largest vertex error. Writes results/dynamic_vs_static_<config>_<label>.json.

    python benchmarks/dynamic_vs_static.py --label dev-zen5-2core [--config quick.toml]
"""

from __future__ import annotations

import argparse
import json
import socket
import time
from pathlib import Path

import numpy as np

from swishbench.config import load_config
from swishbench.harness.measure.accuracy import BOOTSTRAP_RESAMPLES
from swishbench.machine import machine_info
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.dynamic import dynamic_poses, run_trajectories, trajectory_offsets
from swishbench.pipeline.bake.job import batch_ranges, build_solver
from swishbench.pipeline.bake.simulate import game_offsets, run_protocol

SCHEMA = "swishbench.dynamic_vs_static/1"


def static_offsets(setup, solver, angles: np.ndarray, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static offsets (P, N, 3) [m] of poses (P, 4, 2), each baked by the protocol,
    and which settled as the bake requires (finite, last frame's speed <= settle_speed) (P,)."""
    out, good = [], []
    for lo, hi in batch_ranges(len(angles), batch):
        x, v = run_protocol(setup, solver, angles[lo:hi])
        R, t = setup.transforms(angles[lo:hi])
        out.append(game_offsets(setup, x, R, t)[1])
        speed = np.sqrt(np.sum(v * v, axis=-1)).max(axis=1)
        good.append(np.isfinite(x).all(axis=(1, 2)) & (speed <= setup.config.protocol.settle_speed))
    return np.concatenate(out), np.concatenate(good)


def summary(per_frame_sq: np.ndarray, animations: np.ndarray, seed: int = 0) -> dict:
    """RMS [mm] over the frames of the given animations' mean squared errors (A', F), with a
    95 % bootstrap interval over animations."""
    rows = per_frame_sq[animations]
    rms = lambda r: float(1e3 * np.sqrt(np.nanmean(rows[r])))  # noqa: E731
    rng = np.random.default_rng(seed)
    boot = [rms(rng.integers(0, len(rows), len(rows))) for _ in range(BOOTSTRAP_RESAMPLES)]
    return {"animations": int(len(rows)), "rms_mm": rms(np.arange(len(rows))),
            "rms_ci_mm": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quick.toml")
    ap.add_argument("--asset", default=None)
    ap.add_argument("--animations", type=int, default=None, help="default: the config's [dynamics], else 8")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--hz", default=None, help="LOW,HIGH")
    ap.add_argument("--every", type=int, default=4, help="frames between two quasi-static bakes")
    ap.add_argument("--skip-s", type=float, default=0.5, help="seconds of each animation left out (build-up)")
    ap.add_argument("--label", default=socket.gethostname())
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    d = cfg.dynamics
    update = {"animations": args.animations if args.animations is not None else (d.animations or 8)}
    if args.seconds is not None:
        update["seconds"] = args.seconds
    if args.hz:
        update["hz"] = tuple(float(v) for v in args.hz.split(","))
    cfg = cfg.model_copy(update={"dynamics": d.model_copy(update=update)})
    asset = args.asset or cfg.asset_names()[0]
    setup = AssetSetup.build(cfg, asset)
    angles, split = dynamic_poses(cfg, setup.limits)
    solver = build_solver(setup, cfg.bake.backend, cfg.bake.device, cfg.bake.precision)
    t0 = time.perf_counter()
    x = run_trajectories(setup, solver, angles)
    dynamic = trajectory_offsets(setup, angles, x)
    t_dynamic = time.perf_counter() - t0
    frames = np.arange(int(round(args.skip_s * cfg.solver.fps)), angles.shape[1], args.every)
    if len(frames) == 0:
        raise SystemExit(f"--skip-s {args.skip_s} leaves no frame of {angles.shape[1]}")
    poses = angles[:, frames].reshape(-1, *angles.shape[2:])
    t0 = time.perf_counter()
    static, settled = static_offsets(setup, solver, poses, cfg.bake.batch)
    t_static = time.perf_counter() - t0
    static = static.reshape(len(angles), len(frames), *static.shape[1:])
    settled = settled.reshape(len(angles), len(frames))
    if not np.isfinite(dynamic).all():
        raise SystemExit("a dynamic frame is not finite: the comparison would hide it")
    if settled.mean() < 0.9:
        raise SystemExit(f"{int((~settled).sum())} of {settled.size} quasi-static poses did not settle: no reference")
    dist = np.linalg.norm(dynamic[:, frames] - static, axis=-1)  # (A, F, N) [m]
    dist = np.where(settled[..., None], dist, np.nan)  # a pose the bake would flag is left out
    per_frame_sq = np.nanmean(dist * dist, axis=-1)  # (A, F)
    every = np.arange(len(angles))
    record = {
        "schema": SCHEMA, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": machine_info(),
        "config": args.config, "asset": asset, "dynamics": cfg.dynamics.model_dump(mode="json"),
        "fps": cfg.solver.fps, "frames": int(angles.shape[1]), "compared_frames": frames.tolist(),
        "backend": cfg.bake.solver_label,
        "all": summary(per_frame_sq, every), "held_out": summary(per_frame_sq, np.flatnonzero(split == 1))
        if (split == 1).any() else None,
        "per_animation_rms_mm": (1e3 * np.sqrt(np.nanmean(per_frame_sq, axis=1))).tolist(),
        "per_frame_rms_mm": (1e3 * np.sqrt(np.nanmean(per_frame_sq, axis=0))).tolist(),
        "max_mm": float(1e3 * np.nanmax(dist)), "split": split.tolist(),
        "unsettled_static_poses": int((~settled).sum()),
        "dynamic_s": t_dynamic, "static_s": t_static, "static_poses": int(len(poses)),
    }
    a = record["all"]
    print(f"{asset}: dynamic against quasi-static, {a['animations']} animations x {len(frames)} frames: "
          f"RMS {a['rms_mm']:.2f} mm [{a['rms_ci_mm'][0]:.2f}, {a['rms_ci_mm'][1]:.2f}], max {record['max_mm']:.1f} mm "
          f"(dynamic {t_dynamic:.0f} s, quasi-static {t_static:.0f} s)")
    out = Path(args.out or f"results/dynamic_vs_static_{Path(args.config).stem}_{args.label}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    print(f"wrote {out}")
    return record


if __name__ == "__main__":
    main()
