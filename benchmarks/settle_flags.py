"""Settle flags per asset at a preset: the bake's protocol and flag checks, without the file.

Every pose goes through the bake's own code: ``run_protocol`` (transition, settle with the
damping ramp) and ``targets`` (residual, penetration, flags), batched as the bake batches
them, so the flag table equals the one ``swishbench bake`` prints for the same poses. The
normal maps the flags do not depend on can be made small (``--map-size``) to save time.

Optional ``--drift K``: after the protocol, K more frames at the final settle damping with
the target pose held; the largest vertex displacement over them says whether a pose is at
rest or still moving (a slow limit cycle under the speed threshold). It starts from the last
frame's velocity (the solver's substep velocity is not returned), an approximation.

    python benchmarks/settle_flags.py --config bench_configs/assets/quick.toml \\
        [--assets default_flak,heavy_body] [--poses 64] [--set solver.bend_compliance=1e-4] \\
        [--map-size 16] [--drift 32] [--label before] [--json results/settle_dev-2core.json]

``--history``: the per-frame residual (max vertex speed over each frame) of the flagged
poses (and of the ``--watch`` poses) through the whole protocol, recorded by a proxy around
the solver.

``--energy POSE``: instead of the table, the work budget of one pose (index in the preset's
poses) of the first asset over the last ``--energy-frames`` frames of the protocol: the
kinetic-energy change of each step of the substep (damping, gravity, stretch and bending
projections, collision push-out, friction), summed over substeps as impulse x mean velocity.
Those frames run the numpy reference substep (bit-identical to numba) split into its parts.
A pose at rest has a budget near zero; a term with net positive work over a cycle feeds it.

With ``--json``, the run is stored under ``runs[label]`` of that file (other runs kept).
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np

from swishbench.backends import get_backend
from swishbench.config import load_config
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import sample_poses
from swishbench.pipeline.bake.simulate import (
    FLAG_NOT_FINITE,
    FLAG_NOT_SETTLED,
    FLAG_PENETRATING,
    concat_results,
    run_protocol,
    targets,
)


def override(cfg, sets: list[str]):
    """``section.key=value`` overrides of the config (solver, protocol, normal_map, bake)."""
    for item in sets:
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        sub = getattr(cfg, section)
        current = getattr(sub, name)
        typed = type(current)(float(value)) if isinstance(current, (int, float)) else value
        cfg = cfg.model_copy(update={section: sub.model_validate({**sub.model_dump(), name: typed})})
    return cfg


class RecordingSolver:
    """Wraps a solver: the max vertex speed over each frame, per pose, as run_protocol steps it."""

    def __init__(self, solver, fps: float):
        self.solver, self.fps, self.frames = solver, fps, []

    def frame(self, x, v, kinematics, damping):
        before = x.copy()
        self.solver.frame(x, v, kinematics, damping)
        self.frames.append(np.sqrt(np.sum((x - before) ** 2, axis=-1)).max(axis=1) * self.fps)

    def history(self) -> np.ndarray:
        out = np.array(self.frames).T  # (B, frames)
        self.frames = []
        return out


class WorkBudgetSolver:
    """Runs the protocol with ``solver``, the last ``tail`` frames with the numpy reference
    substep split into its steps, and sums each step's work [J] (impulse x mean velocity)."""

    TERMS = ("damping", "gravity", "stretch", "bending", "collision", "friction")

    def __init__(self, solver, model, total_frames: int, tail: int):
        self.solver, self.model, self.total, self.tail, self.count = solver, model, total_frames, tail, 0
        self.work = {k: 0.0 for k in self.TERMS}
        m = model
        self.mass = np.where(m.inv_mass > 0, 1.0 / np.maximum(m.inv_mass, 1e-300), 0.0)
        self.bend_rows = m.compliance == m.settings.bend_compliance
        if m.settings.bend_compliance == m.settings.stretch_compliance:
            self.bend_rows = np.arange(len(m.compliance)) >= 0  # cannot tell them apart: all "bending"

    def frame(self, x, v, kinematics, damping):
        self.count += 1
        if self.count <= self.total - self.tail:
            return self.solver.frame(x, v, kinematics, damping)
        for s in range(kinematics["pins"].shape[0] - 1):
            self._substep(x, v, {k: a[s] for k, a in kinematics.items()},
                          {k: a[s + 1] for k, a in kinematics.items()}, damping)

    def _substep(self, x, v, kin_prev, kin, damping):
        from swishbench.kernels import numpy_xpbd as k

        m, st = self.model, self.model.settings
        dt = m.dt
        dv = {}
        v_old = v.copy()
        v *= max(0.0, 1.0 - damping * dt)
        dv["damping"] = v - v_old
        v += np.asarray(st.gravity) * dt
        dv["gravity"] = np.broadcast_to(np.asarray(st.gravity) * dt, v.shape)
        x_prev = x.copy()
        x += v * dt
        x[:, m.pinned] = kin["pins"]
        alpha_tilde = m.compliance / (dt * dt)
        lam = np.zeros((x.shape[0], len(m.rest_length)))
        moved = {"stretch": np.zeros_like(x), "bending": np.zeros_like(x)}
        for _ in range(st.iterations):
            for colour in range(m.n_colours):
                before = x.copy()
                k.project_constraints(x, lam, m, colour, alpha_tilde)
                lo, hi = m.colour_offsets[colour], m.colour_offsets[colour + 1]
                rows = np.arange(lo, hi)
                for term, sel in (("bending", self.bend_rows[rows]), ("stretch", ~self.bend_rows[rows])):
                    p = m.constraints[rows[sel]].ravel()  # a colour's constraints share no particle
                    moved[term][:, p] += (x - before)[:, p]
        free = (m.inv_mass > 0.0)[None, :]
        moved["collision"], moved["friction"] = np.zeros_like(x), np.zeros_like(x)
        for c in range(len(m.capsule_radii)):
            args = (kin_prev["capsules"][:, c], kin["capsules"][:, c], m.capsule_radii[c], st.thickness)
            self._collide(k.collide_capsule, x, x_prev, free, args, st.friction, moved)
        for c in range(len(m.box_half)):
            args = (kin_prev["box_centers"][:, c], kin_prev["box_rot"][:, c], kin["box_centers"][:, c],
                    kin["box_rot"][:, c], m.box_half[c], st.thickness)
            self._collide(k.collide_box, x, x_prev, free, args, st.friction, moved)
        v[...] = (x - x_prev) / dt
        for term, d in moved.items():
            dv[term] = d / dt
        v_mean = 0.5 * (v_old + v)
        for term, d in dv.items():
            self.work[term] += float(np.sum(self.mass * np.sum(d * v_mean, axis=-1)))

    @staticmethod
    def _collide(fn, x, x_prev, free, args, mu, moved):
        """One collider: the push-out (frictionless pass) and the friction on top of it."""
        start = x.copy()
        fn(x, x_prev, free, *args, 0.0)
        pushed = x.copy()
        x[...] = start
        fn(x, x_prev, free, *args, mu)
        moved["collision"] += pushed - start
        moved["friction"] += x - pushed


def pose_subset(n_total: int, n: int | None) -> np.ndarray:
    """``n`` poses spread evenly over the preset's poses (all of them when ``n`` is None)."""
    if not n or n >= n_total:
        return np.arange(n_total)
    return np.unique(np.linspace(0, n_total - 1, n).round().astype(int))


def settle_flags(cfg, asset: str, n_poses: int | None, backend: str, drift_frames: int = 0,
                 history: bool = False, watch: tuple[int, ...] = ()) -> dict:
    setup = AssetSetup.build(cfg, asset)
    poses = sample_poses(cfg.poses, setup.limits)
    index = pose_subset(len(poses), n_poses)
    angles = poses.angles[index]
    solver = get_backend(backend).cloth_solver(setup.model)
    run_protocol(setup, solver, angles[:1])  # compile / warm up outside the timing
    recorder = RecordingSolver(solver, cfg.solver.fps) if history else None
    parts, drift, histories, solver_s = [], [], [], 0.0
    t0 = time.perf_counter()
    batch = cfg.bake.batch
    for lo in range(0, len(angles), batch):
        a = angles[lo:lo + batch]
        t = time.perf_counter()
        x, v = run_protocol(setup, recorder or solver, a)
        solver_s += time.perf_counter() - t
        parts.append(targets(setup, a, x, v, cfg.normal_map.fft))
        if recorder:
            histories.append(recorder.history())
        if drift_frames:
            held = setup.kinematics(np.broadcast_to(a[None], (cfg.solver.substeps + 1,) + a.shape))
            x2, v2 = x.copy(), v.copy()
            for _ in range(drift_frames):
                solver.frame(x2, v2, held, cfg.protocol.settle_damping)
            drift.append(np.linalg.norm(x2 - x, axis=-1).max(axis=1))
    wall = time.perf_counter() - t0
    r = concat_results(parts)
    flags, residual = r.flags, r.residual.astype(np.float64)
    out = {
        "poses": int(len(index)),
        "poses_in_preset": int(len(poses)),
        "flagged": {
            "not_settled": int(np.count_nonzero(flags & FLAG_NOT_SETTLED)),
            "penetrating": int(np.count_nonzero(flags & FLAG_PENETRATING)),
            "not_finite": int(np.count_nonzero(flags & FLAG_NOT_FINITE)),
            "any": int(np.count_nonzero(flags)),
        },
        "flagged_percent": round(100.0 * np.count_nonzero(flags) / len(flags), 2),
        "flagged_pose_indices": index[flags != 0].tolist(),
        "residual_mps": {q: float(np.percentile(residual, p)) for q, p in
                         (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))},
        "max_penetration_m": float(r.penetration.max()),
        "solver_s": solver_s,
        "wall_s": wall,
        "solver_s_per_pose": solver_s / len(index),
    }
    if history:
        h = np.concatenate(histories)
        out["residual_history_mps"] = {
            "frames": f"{cfg.protocol.transition_frames} transition + {cfg.protocol.settle_frames} settle",
            "flagged": {str(i): [round(float(s), 4) for s in h[k]] for k, i in enumerate(index) if flags[k]},
            "watched": {str(i): [round(float(s), 4) for s in h[k]] for k, i in enumerate(index) if i in watch},
            "median_all_poses": [round(float(s), 4) for s in np.median(h, axis=0)],
        }
    if drift_frames:
        d = np.concatenate(drift) * 1000.0
        out["drift_mm"] = {"frames": drift_frames, "p50": float(np.median(d)), "p90": float(np.percentile(d, 90)),
                           "p99": float(np.percentile(d, 99)), "max": float(d.max()),
                           "poses_over_2mm": int(np.count_nonzero(d > 2.0))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="bench_configs/assets/quick.toml")
    ap.add_argument("--assets", default="default_body,default_backplate,default_flak,heavy_body,heavy_backplate")
    ap.add_argument("--poses", type=int, default=None, help="bake only N poses spread over the preset's poses")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a setting (e.g. solver.bend_compliance=1e-4, the former default)")
    ap.add_argument("--map-size", type=int, default=None, help="normal maps of N x N texels (flags ignore them)")
    ap.add_argument("--backend", default=None, help="solver backend (default: the preset's)")
    ap.add_argument("--drift", type=int, default=0, metavar="K", help="K more frames held: displacement check")
    ap.add_argument("--history", action="store_true", help="per-frame residuals of the flagged poses")
    ap.add_argument("--watch", default="", metavar="I,J,..", help="with --history: these poses' histories too")
    ap.add_argument("--energy", type=int, default=None, metavar="POSE", help="work budget of one pose (see above)")
    ap.add_argument("--energy-frames", type=int, default=32, metavar="K", help="frames at the end of the protocol")
    ap.add_argument("--label", default=None, help="name of this run in the JSON (default: config + overrides)")
    ap.add_argument("--json", default=None, help="store the run in this JSON file (runs[label])")
    args = ap.parse_args()

    cfg = load_config(args.config)
    sets = list(args.set)
    if args.map_size:
        sets += [f"normal_map.width={args.map_size}", f"normal_map.height={args.map_size}"]
    cfg = override(cfg, sets)
    backend = args.backend or cfg.bake.backend
    label = args.label or " ".join([Path(args.config).name] + args.set)
    if args.energy is not None:
        run = energy_budget(cfg, args.assets.split(",")[0], args.energy, args.energy_frames, backend)
        run.update(config=args.config, overrides=args.set)
        print(json.dumps(run, indent=1))
        store(args.json, label, run)
        return
    run = {"config": args.config, "overrides": args.set, "map_size": args.map_size, "backend": backend,
           "solver": cfg.solver.model_dump(mode="json"), "protocol": cfg.protocol.model_dump(mode="json"),
           "pose_subset": args.poses, "assets": {}}
    print(f"{label}: {backend}, {args.poses or 'all'} poses per asset")
    print(f"{'asset':18s} {'poses':>5s} {'flagged':>7s} {'%':>6s} {'unsettled':>9s} {'penetr.':>7s} "
          f"{'res p99':>8s} {'res max':>8s} {'solver s':>8s}" + ("  drift p99/max mm" if args.drift else ""))
    for asset in args.assets.split(","):
        watch = tuple(int(i) for i in args.watch.split(",") if i)
        row = settle_flags(cfg, asset, args.poses, backend, args.drift, args.history, watch)
        run["assets"][asset] = row
        f = row["flagged"]
        line = (f"{asset:18s} {row['poses']:5d} {f['any']:7d} {row['flagged_percent']:6.2f} {f['not_settled']:9d} "
                f"{f['penetrating']:7d} {row['residual_mps']['p99']:8.4f} {row['residual_mps']['max']:8.4f} "
                f"{row['solver_s']:8.1f}")
        if args.drift:
            line += f"  {row['drift_mm']['p99']:.2f}/{row['drift_mm']['max']:.2f}"
        print(line, flush=True)
    store(args.json, label, run)


def energy_budget(cfg, asset: str, pose: int, tail: int, backend: str) -> dict:
    setup = AssetSetup.build(cfg, asset)
    angles = sample_poses(cfg.poses, setup.limits).angles[pose:pose + 1]
    total = cfg.protocol.transition_frames + cfg.protocol.settle_frames
    budget = WorkBudgetSolver(get_backend(backend).cloth_solver(setup.model), setup.model, total, min(tail, total))
    x, v = run_protocol(setup, budget, angles)
    residual = float(np.sqrt(np.sum(v * v, axis=-1)).max())
    return {"asset": asset, "pose": pose, "frames": budget.tail, "residual_mps": residual,
            "work_J": budget.work, "sum_J": sum(budget.work.values())}


def compact_json(doc) -> str:
    """Indented JSON with lists of numbers on one line (residual histories stay readable)."""
    text = json.dumps(doc, indent=1)
    def one_line(m):
        return "[" + ", ".join(m.group(1).split()).replace(",,", ",") + "]"

    return re.sub(r"\[\s*([-0-9.eE+,\s]+?)\s*\]", one_line, text)


def store(json_path: str | None, label: str, run: dict) -> None:
    if not json_path:
        return
    path = Path(json_path)
    doc = json.loads(path.read_text()) if path.exists() else {"schema": "swishbench.settle_flags/1"}
    try:
        from swishbench.machine import machine_info
        run["machine"] = machine_info()
    except Exception as e:  # the description is a courtesy; never lose a measurement over it
        run["machine"] = {"error": repr(e)}
    run["measured_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    doc.setdefault("runs", {})[label] = run
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(compact_json(doc) + "\n")
    print(f"wrote {path} (runs['{label}'])")


if __name__ == "__main__":
    main()
