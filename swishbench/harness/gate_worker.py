"""The gate's measuring process: a scene built once, then rounds on demand.

`swishbench gate` keeps one worker alive per revision (``python -m swishbench gate-worker
SCENE``, each tree on its own ``PYTHONPATH``) and asks them for rounds in turn, A B B A
..., a fraction of a second each: interference on a shared machine comes in bursts of
seconds, so two rounds measured back to back see the same burst, and the ratio of each
pair cancels it (between separate processes, this machine's per-step medians differed by
13-29 %).

Protocol: one JSON object per line on stdout. The worker first prints ``{"ready": true,
"steps": [...], "machine": ..., "accuracy": {...}, "artifacts": [...]}``; then for each
line ``round`` on stdin it prints ``{"round": {"COLUMN|STEP": median_us, ...}, "quantiles":
{"COLUMN|STEP": [p10_us, p25_us]}, "tmeans": {"COLUMN|STEP": us}}`` (protocol 3; protocol 2
sent no tmeans). A round's **tmean** is the mean of its samples at or below their p95: it
sees a slowdown of one call in several, which the p25 does not (one call in five at 1.6x:
+9.5 %), and leaves out the rare sample a preemption made many times longer, which made a
round's plain mean too noisy to gate at 5 %;
``quit`` (or the end of stdin) ends it. Everything else goes to stderr.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

PROTOCOL = 3
QUANTILES = (0.1, 0.25)  # of each round's samples, beside the median (protocol 2)
TRIM = 0.95  # the tmean's upper cut, a quantile of the round's samples (protocol 3)


def serve(scene_path: Path, backends: list[str] | None, artifacts: Path | None, stdin=None, out=None) -> None:
    """Build the scene's columns, then answer commands from ``stdin`` on ``out``."""
    stdin, out = stdin or sys.stdin, out or sys.stdout

    def _emit(obj: dict) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    from swishbench.harness import session
    from swishbench.harness.measure.columns import measure_round, prepare_columns
    from swishbench.harness.scene.players import asset_players, pose_frames, stage_players
    from swishbench.harness.scene.spec import load_scene
    from swishbench.machine import machine_info

    scene, source = load_scene(scene_path)
    prepared = session.prepare(scene, source, backends, artifacts)
    arts = session.ensure_artifacts(prepared)
    data = session.load_scene_data(prepared, arts, {})
    players = asset_players(scene)
    pools = {ap.asset: pose_frames(ap, data.evals[ap.asset]["rotations"], data.limits, scene.measure.pose_frames,
                                   seed=i) for i, ap in enumerate(players)}
    columns = prepare_columns(prepared.specs, scene, players, data.models, pools)
    counts = stage_players(players)
    accuracy = {}
    if scene.measure.accuracy:
        from swishbench.harness.measure import accuracy as acc_mod

        for col in columns:
            parts = [session._accuracy(data, col, ap, scene.runtime.decay) for ap in players
                     if len(data.evals[ap.asset]["rotations"])]
            if parts:
                accuracy[col.name] = acc_mod.combine(parts)
    _emit({"ready": True, "protocol": PROTOCOL, "machine": machine_info(),
           "steps": [f"{c.name}|{s}" for c in columns for s in c.steps()],
           "players": {f"{c.name}|{s}": int(counts.get(s, scene.total_players)) for c in columns for s in c.steps()},
           "accuracy": accuracy, "artifacts": [a.as_dict() for a in arts.values()]})
    offset = 0
    for line in stdin:
        command = line.strip()
        if command == "quit":
            break
        if command != "round":
            _emit({"error": f"unknown command {command!r}"})
            continue
        medians, quantiles, tmeans = {}, {}, {}
        for col in columns:
            col.samples.clear()
            measure_round(col, offset, cold=False, latency=False)
            for step, samples in col.samples.items():
                median, *low = (float(v) for v in 1e6 * np.quantile(samples.device_s, (0.5, *QUANTILES)))
                medians[f"{col.name}|{step}"] = median
                quantiles[f"{col.name}|{step}"] = low
                tmeans[f"{col.name}|{step}"] = trimmed_mean_us(samples.device_s)
        offset += 1
        _emit({"round": medians, "quantiles": quantiles, "tmeans": tmeans})


def trimmed_mean_us(seconds) -> float:
    """The mean [us] of the samples at or below their TRIM quantile."""
    s = np.asarray(seconds, dtype=np.float64)
    return float(1e6 * np.mean(s[s <= np.quantile(s, TRIM)]))
