"""What the dynamics stage buys against the dynamic ground truth, and whether it holds over
1000 frames on every backend and dtype.

On the config's asset (default: the loose hem, whose dynamic bake holds the training and
held-out animations):

1. **Held-out animations** (the bake's split 1, whole): vertex RMSE of the stateless deformer
   and of stateless + dynamics, each animation rolled out from a cold start by the numpy
   reference, with 95 % bootstrap intervals over animations (the ratio's interval paired).
2. **The model's form** (``--arms``): the same training with the nonlinear part removed
   (``hidden = []``: a linear, damped-oscillator subspace model) beside the configured one.
3. **1000-frame rollouts**: ``--long`` new animations of ``--frames`` frames (a seed of their
   own, the config's frequency band) simulated dynamically by the bake's solver, then played
   by every backend and dtype through whole runtime frames (inference + dynamics); per frame
   the vertex RMSE against the simulation, frames 901-1000 against frames 1-100, NaN/inf.

Writes results/dynamics_rollout_<config>_<label>.json and a PNG of the per-frame error.

    python benchmarks/dynamics_rollout.py --label dev-zen5-2core [--config loose_hem.toml]
"""

from __future__ import annotations

import argparse
import json
import socket
import time
from pathlib import Path

import numpy as np

from swishbench.backends.base import Layout
from swishbench.config import load_config
from swishbench.harness.measure.accuracy import BOOTSTRAP_RESAMPLES
from swishbench.kernels import numpy_runtime as ref
from swishbench.pipeline.learn.evaluate import dynamic_frame_errors, frame_sq_errors
from swishbench.machine import machine_info

SCHEMA = "swishbench.dynamics_rollout/1"
TARGETS = ("numpy:float64", "numba:float64", "numba:float32", "torch:float32", "torch:float16", "torch:bfloat16",
           "warp:float64", "warp:float32", "warp:float16")


def rms_mm(sq: np.ndarray) -> float:
    return float(1e3 * np.sqrt(np.mean(sq)))


def bootstrap(per_anim_sq: dict[str, np.ndarray], seed: int = 0) -> dict:
    """RMSE [mm] of each arm with a 95 % interval over animations, and each arm's ratio to
    'stateless' with a paired one (the same resampled animations)."""
    rng = np.random.default_rng(seed)
    n = len(next(iter(per_anim_sq.values())))
    draws = [rng.integers(0, n, n) for _ in range(BOOTSTRAP_RESAMPLES)]
    out = {}
    for name, sq in per_anim_sq.items():
        boot = [rms_mm(sq[d]) for d in draws]
        ratio = [rms_mm(sq[d]) / rms_mm(per_anim_sq["stateless"][d]) for d in draws]
        out[name] = {"rmse_mm": rms_mm(sq), "rmse_ci_mm": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
                     "ratio_to_stateless": rms_mm(sq) / rms_mm(per_anim_sq["stateless"]),
                     "ratio_ci": [float(np.percentile(ratio, 2.5)), float(np.percentile(ratio, 97.5))]}
    return out


def held_out(model, test: dict, skip: int, arms: dict) -> dict:
    """Per arm (stateless, and each dynamics model of ``arms``) the per-animation mean squared
    error over the frames after ``skip`` (A,), and the per-frame RMSE [mm] (T,)."""
    sq = dynamic_frame_errors(model, test, arms)
    per_anim = {k: v[:, skip:].mean(axis=1) for k, v in sq.items()}
    return {"figures": bootstrap(per_anim), "per_frame_mm": {k: (1e3 * np.sqrt(v.mean(axis=0))).tolist()
                                                             for k, v in sq.items()},
            "per_animation_mm": {k: (1e3 * np.sqrt(v)).tolist() for k, v in per_anim.items()}}


def long_animations(cfg, setup, count: int, frames: int, seed: int):
    """``count`` new animations of ``frames`` frames simulated dynamically: rotations
    (A, T, 4, 4) and rest-frame offsets (A, T, N, 3) [m]."""
    from swishbench.pipeline.bake.dynamic import dynamic_animations, run_trajectories, trajectory_offsets
    from swishbench.pipeline.bake.job import build_solver
    from swishbench.rig import angles_to_quats

    angles = dynamic_animations(setup.limits, count, frames, cfg.solver.fps, cfg.dynamics.hz,
                                np.random.default_rng([seed, 36, 1000]))
    solver = build_solver(setup, cfg.bake.backend, cfg.bake.device, cfg.bake.precision)
    x = run_trajectories(setup, solver, angles)
    return angles_to_quats(angles), trajectory_offsets(setup, angles, x)


def play(model, target: str, rotations: np.ndarray) -> np.ndarray:
    """Weights (T, P, K) of whole runtime frames (inference + dynamics) of every player's
    animation (P = animations), from a cold start."""
    from swishbench.backends import get_backend

    backend, dtype = target.split(":")
    p, t = rotations.shape[:2]
    rt = get_backend(backend).runtime(model, "cpu", dtype, p, layout=Layout(p, p, 0, stages=("inference", "dynamics"),
                                                                             dynamic=p))
    out = np.empty((t, p, model.components))
    for i in range(t):
        rt.set_rotations(rotations[:, i])
        rt.frame()
        out[i] = rt.read("weights")
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="loose_hem.toml")
    ap.add_argument("--asset", default=None)
    ap.add_argument("--artifacts", default=None, help="bakes and models cache (default: the scenes' cache)")
    ap.add_argument("--skip-s", type=float, default=0.5, help="seconds of each held-out animation left out (build-up)")
    ap.add_argument("--long", type=int, default=4, help="1000-frame animations")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--arms", default="linear", help="'linear' (also train the damped-oscillator form), or ''")
    ap.add_argument("--label", default=socket.gethostname())
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    from swishbench.harness.scene import artifacts
    from swishbench.pipeline.bake.asset import AssetSetup
    from swishbench.pipeline.learn.dynamics import dynamic_set, fit_dynamics
    from swishbench.pipeline.learn.fit import fit_pca
    from swishbench.pipeline.learn.model import load_model
    from swishbench.pipeline.learn.train import _training_set

    cfg = load_config(args.config)
    asset = args.asset or cfg.asset_names()[0]
    root = Path(args.artifacts) if args.artifacts else artifacts.default_root()
    art = artifacts.ensure(cfg, asset, root)
    model = load_model(art.model)
    if model.dynamics is None:
        raise SystemExit(f"{args.config}: the model of {asset} has no dynamics stage (its bake has no [dynamics] "
                         "training animations)")
    test = dynamic_set(art.bake, split=1)
    if test is None:
        raise SystemExit(f"{art.bake}: no held-out dynamic animation")
    arms = {"dynamics": model.dynamics}
    arm_s = {}
    if "linear" in args.arms.split(","):  # the same training, the nonlinear part removed
        from swishbench.pipeline.learn.dynamics import pca_rows

        train = dynamic_set(art.bake, split=0)
        data = _training_set(art.bake)
        rows, weights = pca_rows(data["offsets"], train, cfg.learn.dynamics)
        pca = fit_pca(rows, cfg.learn.components, weights)
        if not np.allclose(np.abs(pca.basis @ model.pca_basis.T), np.eye(len(pca.basis)), atol=1e-6):
            raise SystemExit("the model's basis is not the one its bake gives: retrain it")
        t0 = time.perf_counter()
        lin_cfg = cfg.learn.dynamics.model_copy(update={"hidden": []})
        arms["linear"], _ = fit_dynamics(model.predict, lambda o: (o - model.pca_mean) @ model.pca_basis.T, train, lin_cfg)
        arm_s["linear"] = time.perf_counter() - t0
    skip = int(round(args.skip_s * test["fps"]))
    t0 = time.perf_counter()
    heldout = held_out(model, test, skip, arms)
    heldout_s = time.perf_counter() - t0

    setup = AssetSetup.build(cfg, asset)
    t0 = time.perf_counter()
    long_q, long_truth = long_animations(cfg, setup, args.long, args.frames, cfg.dynamics.seed)
    bake_s = time.perf_counter() - t0
    stateless = np.stack([ref.inference(long_q[a], model) for a in range(args.long)], axis=1)  # (T, A, K)
    targets = {}
    for target in [t for t in args.targets.split(",") if t]:
        t0 = time.perf_counter()
        try:
            w = play(model, target, long_q)
        except Exception as e:  # a backend missing here is reported, not fatal
            targets[target] = {"error": f"{type(e).__name__}: {e}"}
            continue
        finite = bool(np.isfinite(w).all())
        sq = np.stack([frame_sq_errors(model, long_q[a], np.nan_to_num(w[:, a]), long_truth[a])
                       for a in range(args.long)])  # (A, T)
        per_frame = np.sqrt(sq.mean(axis=0))
        early, late = float(np.sqrt(np.mean(per_frame[:100] ** 2))), float(np.sqrt(np.mean(per_frame[-100:] ** 2)))
        targets[target] = {"finite": finite, "rmse_mm": rms_mm(sq[:, skip:]), "first_100_mm": 1e3 * early,
                           "last_100_mm": 1e3 * late, "late_over_early": late / early,
                           "per_frame_mm": (1e3 * per_frame).tolist(), "seconds": time.perf_counter() - t0}
    sq0 = np.stack([frame_sq_errors(model, long_q[a], stateless[:, a], long_truth[a]) for a in range(args.long)])
    pf0 = np.sqrt(sq0.mean(axis=0))
    long_stateless = {"rmse_mm": rms_mm(sq0[:, skip:]), "first_100_mm": float(1e3 * np.sqrt(np.mean(pf0[:100] ** 2))),
                      "last_100_mm": float(1e3 * np.sqrt(np.mean(pf0[-100:] ** 2))), "per_frame_mm": (1e3 * pf0).tolist()}
    record = {
        "schema": SCHEMA, "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": machine_info(),
        "config": args.config, "asset": asset, "artifacts": art.as_dict(),
        "dynamics_learn": cfg.learn.dynamics.model_dump(mode="json"), "parameters": model.dynamics.parameter_count(),
        "fps": test["fps"], "skip_frames": skip,
        "held_out": {"animations": int(len(test["index"])), "frames": int(test["rotations"].shape[1]), **heldout,
                     "seconds": heldout_s, "arm_train_s": arm_s},
        "long": {"animations": args.long, "frames": args.frames, "bake_s": bake_s, "stateless": long_stateless,
                 "targets": targets},
    }
    out = Path(args.out or f"results/dynamics_rollout_{Path(args.config).stem}_{args.label}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    _plot(record, out.with_suffix(".png"))
    f = record["held_out"]["figures"]
    print(f"{asset}: held-out ({record['held_out']['animations']} animations): stateless {f['stateless']['rmse_mm']:.2f} "
          f"mm, + dynamics {f['dynamics']['rmse_mm']:.2f} mm (ratio {f['dynamics']['ratio_to_stateless']:.3f} "
          f"[{f['dynamics']['ratio_ci'][0]:.3f}, {f['dynamics']['ratio_ci'][1]:.3f}])"
          + (f", linear {f['linear']['rmse_mm']:.2f} mm" if "linear" in f else ""))
    for name, t in targets.items():
        print(f"  {name}: " + (t["error"] if "error" in t else
                               f"rollout {t['rmse_mm']:.2f} mm, frames 901-1000 / 1-100 = {t['late_over_early']:.3f}, "
                               f"finite {t['finite']}"))
    print(f"wrote {out}")
    return record


def _plot(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    fps = record["fps"]
    for name, curve in record["held_out"]["per_frame_mm"].items():
        a.plot(np.arange(len(curve)) / fps, curve, label=name)
    a.set(title=f"held-out animations ({record['held_out']['animations']}), mean over animations",
          xlabel="s", ylabel="vertex RMSE (mm)")
    a.legend()
    long = record["long"]
    b.plot(long["stateless"]["per_frame_mm"], color="0.6", label="stateless")
    for name, t in long["targets"].items():
        if "per_frame_mm" in t:
            b.plot(t["per_frame_mm"], lw=0.8, label=name)
    b.set(title=f"{long['frames']}-frame rollouts ({long['animations']} animations)", xlabel="frame",
          ylabel="vertex RMSE (mm)")
    b.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
