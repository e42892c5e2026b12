"""The bake's own floor: how far the same test poses land when reached by another path.

A learned model cannot be closer to the truth than the truth is to itself. The bake's
answer for a pose depends a little on how the cloth got there (friction and contact hold
it where the transition left it), so the test poses of a config are baked again with
slower transitions (``transition_frames`` x 1.5 and x 2, the settle phase unchanged), and
each pose's in-game vertex positions are compared with the default path's: the RMS over
vertices and poses [mm] with a 95 % bootstrap interval over poses, and the largest error.
The default path baked again from the pose file (degrees round-tripped) is the control.
Poses flagged by either bake are left out. Writes results/bake_floor_<config>_<label>.json.

    python benchmarks/bake_floor.py --label dev-zen5-2core [--config quick.toml]
"""

from __future__ import annotations

import argparse
import json
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from swishbench.config import load_config
from swishbench.harness.measure.accuracy import BOOTSTRAP_RESAMPLES
from swishbench.machine import machine_info
from swishbench.pipeline.bake.asset import joint_limits
from swishbench.pipeline.bake.bakefile import open_bake
from swishbench.pipeline.bake.job import bake_asset
from swishbench.pipeline.bake.poses import sample_poses
from swishbench.harness.learning.curve import extra_config, write_pose_file


def game_positions(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(in-game vertex positions (P, N, 3) [m], clean (P,)) of a bake."""
    with open_bake(path) as f:
        sim_index = f["game/sim_index"][()]
        return f["sim/positions"][()][:, sim_index].astype(np.float64), f["sim/flags"][()] == 0


def compare(a: np.ndarray, b: np.ndarray, keep: np.ndarray, seed: int = 0) -> dict:
    d = np.linalg.norm(a[keep] - b[keep], axis=-1)  # (P, N) [m]
    per_pose = np.mean(d * d, axis=1)
    rms = lambda rows: float(1e3 * np.sqrt(per_pose[rows].mean()))  # noqa: E731
    rng = np.random.default_rng(seed)
    boot = [rms(rng.integers(0, len(per_pose), len(per_pose))) for _ in range(BOOTSTRAP_RESAMPLES)]
    return {"poses": int(keep.sum()), "rms_mm": rms(np.arange(len(per_pose))),
            "rms_ci_mm": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
            "max_mm": float(1e3 * d.max())}


def table(record: dict) -> str:
    """The record as the learning guide's Markdown table (generated, tested)."""
    lines = ["| transition frames | against | poses | RMS mm [95 %] | max mm |", "|---:|---|---:|---:|---:|"]
    for r in record["rows"]:
        lines.append(f"| {r['transition_frames']} | {r['against']} | {r['poses']} | {r['rms_mm']:.2f} "
                     f"[{r['rms_ci_mm'][0]:.2f}, {r['rms_ci_mm'][1]:.2f}] | {r['max_mm']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="quick.toml")
    ap.add_argument("--label", default=socket.gethostname())
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    asset = cfg.asset_names()[0]
    limits = joint_limits(cfg)
    poses = sample_poses(cfg.poses, limits)
    test = poses.split == 1
    base_frames = cfg.protocol.transition_frames
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="swishbench-bake-floor-") as tmp:
        tmp = Path(tmp)
        pose_file = tmp / "test_poses.csv"
        write_pose_file(pose_file, poses.angles[test])
        baked = {}
        for frames in (base_frames, int(round(base_frames * 1.5)), 2 * base_frames):
            c = extra_config(cfg, pose_file)
            c = c.model_copy(update={"protocol": c.protocol.model_copy(update={"transition_frames": frames})})
            report = bake_asset(c, asset, tmp / f"transition_{frames}")
            baked[frames] = game_positions(report.path)
            print(f"transition {frames} frames: {report.poses} poses in {report.wall_s:.1f} s")
        control_bake = bake_asset(cfg, asset, tmp / "config")
        control, control_clean = game_positions(control_bake.path)
    reference, ref_clean = baked[base_frames]
    rows = [{"transition_frames": base_frames, "against": "the config's own bake (the pose file's round trip)",
             **compare(reference, control[test], ref_clean & control_clean[test])}]
    for frames, (x, clean) in baked.items():
        if frames != base_frames:
            rows.append({"transition_frames": frames, "against": f"the default path ({base_frames} frames)",
                         **compare(x, reference, clean & ref_clean)})
    for r in rows:
        print(f"{r['transition_frames']:>3} frames vs {r['against']}: RMS {r['rms_mm']:.3f} mm "
              f"[{r['rms_ci_mm'][0]:.3f}, {r['rms_ci_mm'][1]:.3f}], max {r['max_mm']:.2f} mm ({r['poses']} poses)")
    result = {"schema": "swishbench.bake_floor/1", "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "machine": machine_info(), "config": args.config, "asset": asset,
              "settle_frames": cfg.protocol.settle_frames, "test_poses": int(test.sum()), "rows": rows,
              "wall_s": time.perf_counter() - t0}
    name = Path(args.config).stem
    out = Path(args.out or Path(__file__).parents[1] / "results" / f"bake_floor_{name}_{args.label}.json")
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
