"""`swishbench stress`: every backend and dtype through the inputs where numerics break.

Each case builds input rotations (and a drama factor, a decay, a player count) from the
model and, where it has one, the bake's held-out poses; every selected backend/dtype runs
it through a whole frame and is compared with the numpy float64 reference on the same
inputs, and with the baked ground truth where the case's poses are baked poses. The map,
case x backend/dtype: finite?, the largest deviation from float64 (positions [mm],
normals and textures [deg], weights relative), the error against the bake, and for the
cases that must be refused (norms outside the accepted tolerance, a model whose
activations leave the format's range) whether the backend refused them as the reference
does.

Defined behaviour at the discontinuities (identical on every backend, tested):
- the sign of a quaternion (q and -q are one rotation) is chosen on the host in float64,
  w > 0, at w = 0 (180 deg exactly) the first non-zero of x, y, z positive;
- a rotation of 180 deg and beyond is represented by its rotation vector on the w >= 0
  side (the log map is continuous below 180 deg; at 180 deg the canonical sign decides);
- the drama factor scales the rotation vector itself (never re-wrapped through a
  quaternion) and the network's input is clamped to the trained feature box: a joint
  pushed past what the model was trained on gets the prediction at the box's edge;
- the dynamics stage (its cases: ``dynamics_*``, every player dynamic, frames played in
  order) reads velocities past the trained ones at their limit, a jump over its teleport
  threshold as a restart (the player stands still in the new pose), and clamps its residual
  to the trained range (kernels/numpy_dynamics.py). Each frame's weights are compared with
  the numpy reference's, stepped alongside; a model without dynamics, or a backend without
  the stage, skips these cases and says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from swishbench.errors import SwishbenchError
from swishbench.harness.measure.dtype_bounds import BOUNDS, TEMPORAL_DRIFT_DEG, disagreements  # noqa: F401 (stress.BOUNDS)

@dataclass
class CaseInput:
    rotations: np.ndarray  # (P, 4, 4) float64, as given (not normalised)
    drama: float = 1.0
    decay: float = 0.0
    frames: list | None = None  # a sequence of rotation arrays, played in order (temporal cases)
    truth: np.ndarray | None = None  # rows of the eval set the poses are (for the ground truth)
    expect: str = "ok"  # "ok" or "reject"
    model: object | None = None  # a modified model for this case
    ordinary: bool = False  # inside the trained range: the per-dtype bounds apply
    discontinuity: bool = False  # at 180 deg: must land on the reference's side (weights within bound)
    dynamic: bool = False  # frames through the dynamics stage (every player dynamic), against the reference's


@dataclass(frozen=True)
class StressCase:
    name: str
    description: str
    build: Callable  # (model, eval_set, limits, rng) -> CaseInput


# ----------------------------------------------------------------------------- cases
def _quats(angles):
    from swishbench.rig import angles_to_quats

    return angles_to_quats(np.asarray(angles, dtype=np.float64))


def _corners(limits, scale: float):
    """Every joint at a limit at once: the 2^8 corners of the (twist, side) box, scaled."""
    lo, hi = limits[..., 0], limits[..., 1]
    bits = (np.arange(256)[:, None] >> np.arange(8)) & 1
    angles = np.where(bits.reshape(256, 4, 2) == 1, hi, lo) * scale
    return _quats(angles)


def _axis_turn(deg: float, dof: int, players: int = 8):
    """Every joint turned by ``deg`` about its twist (dof 0) or side (dof 1) axis, +- signs."""
    angles = np.zeros((players, 4, 2))
    signs = np.where(np.arange(players) % 2 == 0, 1.0, -1.0)
    angles[:, :, dof] = np.radians(deg) * signs[:, None]
    return _quats(angles)


def _test(eval_set, n=64):
    rows = np.arange(min(n, len(eval_set["rotations"])))
    return eval_set["rotations"][rows], rows


def _renorm(eval_set, delta):
    q, rows = _test(eval_set)
    factor = 1.0 + delta * np.where(np.arange(len(q)) % 2 == 0, 1.0, -1.0)
    return q * factor[:, None, None], rows


def _denormal(eval_set):
    q, rows = _test(eval_set)
    q = q.copy()
    tiny = np.float64(1e-310)  # a float64 denormal; 0 in float32 (itself a denormal range: 1e-40)
    q[:, :, 1:] += tiny * np.sign(q[:, :, 1:] + 0.5)
    ident = np.zeros((1, 4, 4))
    ident[..., 0] = 1.0
    ident[..., 1:] = 1e-320
    return np.concatenate([q, ident]), np.concatenate([rows, [-1]])


def _with_truth(rotations, rows):
    return CaseInput(rotations, truth=rows, ordinary=True)


def _scaled_model(model, factor: float):
    """The model with its first layer scaled so its activation bound is ``factor`` x float16's max."""
    import dataclasses

    from swishbench.backends.precision import FORMAT_MAX, activation_bound

    weights = [w.copy() for w in model.net_weights]
    biases = [b.copy() for b in model.net_biases]
    out = dataclasses.replace(model, net_weights=weights, net_biases=biases)
    target = factor * FORMAT_MAX["float16"]
    for _ in range(60):  # the bound grows monotonically with the first layer's scale
        b = activation_bound(out)
        if abs(b / target - 1.0) < 0.02:
            break
        s = (target / b) ** 0.5
        weights[0] *= s
        biases[0] *= s
    return out


def _temporal(eval_set, decay, frames=1000, players=4):
    q = eval_set["rotations"]
    order = np.arange(len(q))
    seq = [q[order[(f + 7 * np.arange(players)) % len(q)]] for f in range(frames)]
    return CaseInput(seq[0], decay=decay, frames=seq)


# ----------------------------------------------------------------------------- dynamics cases
# A rollout of the recurrent stage accumulates its rounding over the frames of a case, the
# network being contracting (bounded by the residual clamp): the weights may drift this many
# times a single frame's bound from the reference stepped alongside.
DYNAMIC_DRIFT = 4.0


def _fps(m) -> float:
    return m.dynamics.fps if getattr(m, "dynamics", None) is not None else 60.0


def _frames_of(angles) -> list:
    """Rotations per frame of animations ``angles`` (P, T, 4, 2): a list of T arrays (P, 4, 4)."""
    return list(_quats(np.swapaxes(angles, 0, 1)))


def _dynamic_turn(m, lim, players=8):
    """Every joint's twist from one limit to the other in 0.1 s, then held for 1 s: the
    widest turn the rig has, at a rate past the trained ones."""
    fps = _fps(m)
    ramp = np.clip(np.arange(int(1.1 * fps)) / (0.1 * fps), 0.0, 1.0)
    lo, hi = lim[:, 0, 0], lim[:, 0, 1]
    sign = np.where(np.arange(players) % 2 == 0, 1.0, -1.0)
    angles = np.zeros((players, len(ramp), 4, 2))
    start = np.where(sign[:, None] > 0, lo, hi)
    end = np.where(sign[:, None] > 0, hi, lo)
    angles[..., 0] = start[:, None] + ramp[None, :, None] * (end - start)[:, None]
    return CaseInput(np.zeros((players, 4, 4)), frames=_frames_of(angles), dynamic=True)


def _dynamic_animation(m, lim, rng, players, seconds, speed=1.0):
    """Smooth animations inside the limits at 1-3 Hz, played ``speed`` times faster."""
    from swishbench.rig import JointLimits, sinusoid_animations

    fps = _fps(m)
    t = np.arange(int(seconds * fps)) / fps
    angles = sinusoid_animations(JointLimits(np.asarray(lim)), players, speed * t, (1.0, 3.0), rng)
    return CaseInput(np.zeros((players, 4, 4)), frames=_frames_of(angles), dynamic=True)


def _dynamic_teleport(m, lim, rng, players=8):
    """Each player holds a pose for 0.5 s, jumps to another in one frame, holds it 0.5 s."""
    n = int(0.5 * _fps(m))
    a = lim[..., 0] + rng.random((players, 4, 2)) * (lim[..., 1] - lim[..., 0])
    b = lim[..., 0] + rng.random((players, 4, 2)) * (lim[..., 1] - lim[..., 0])
    angles = np.concatenate([np.repeat(a[:, None], n, 1), np.repeat(b[:, None], n, 1)], axis=1)
    return CaseInput(np.zeros((players, 4, 4)), frames=_frames_of(angles), dynamic=True)


DYNAMIC_CASES = [
    StressCase("dynamics_turn", "dynamics: every joint's twist limit to limit in 0.1 s, then held 1 s",
               lambda m, e, lim, rng: _dynamic_turn(m, lim)),
    StressCase("dynamics_speed_10x", "dynamics: a 1-3 Hz animation played 10x faster for 2 s",
               lambda m, e, lim, rng: _dynamic_animation(m, lim, rng, 8, 2.0, speed=10.0)),
    StressCase("dynamics_teleport", "dynamics: a jump between two poses in one frame (a restart)",
               lambda m, e, lim, rng: _dynamic_teleport(m, lim, rng)),
    StressCase("dynamics_1000", "dynamics: 1000 frames of a 1-3 Hz animation (the rollout's drift)",
               lambda m, e, lim, rng: _dynamic_animation(m, lim, rng, 4, 1000 / _fps(m))),
]


CASES = [
    StressCase("limits", "every joint at its limit at once (the 256 corners)",
               lambda m, e, lim, rng: CaseInput(_corners(lim, 1.0))),
    StressCase("limits_x2", "2x the joint limits, every joint at once", lambda m, e, lim, rng: CaseInput(_corners(lim, 2))),
    StressCase("limits_x3", "3x the joint limits", lambda m, e, lim, rng: CaseInput(_corners(lim, 3))),
    StressCase("limits_x10", "10x the joint limits (past 90 deg)", lambda m, e, lim, rng: CaseInput(_corners(lim, 10))),
    *[StressCase(f"{kind}_{deg}", f"{kind} of {deg} deg at every joint, both signs",
                 (lambda d, k: lambda m, e, lim, rng: CaseInput(_axis_turn(d, k), discontinuity=d == 180))(deg, dof))
      for kind, dof in (("twist", 0), ("bend", 1)) for deg in (90, 180, 270)],
    StressCase("negative_w", "test poses given as -q (the same rotations)",
               lambda m, e, lim, rng: CaseInput(-_test(e)[0], truth=_test(e)[1], ordinary=True)),
    StressCase("norm_inside", "test poses with |q| = 1 +- 0.9e-3 (accepted, normalised)",
               lambda m, e, lim, rng: _with_truth(*_renorm(e, 0.9e-3))),
    StressCase("norm_outside", "test poses with |q| = 1 +- 1.1e-3 (refused)",
               lambda m, e, lim, rng: CaseInput(_renorm(e, 1.1e-3)[0], expect="reject")),
    StressCase("denormal", "components of denormal size (1e-310, and 1e-320 about identity)",
               lambda m, e, lim, rng: _with_truth(*_denormal(e))),
    *[StressCase(f"drama_{d:g}", f"test poses at drama factor {d:g}",
                 (lambda dd: lambda m, e, lim, rng: CaseInput(_test(e)[0], drama=dd, truth=_test(e)[1] if dd == 1 else None,
                                                              ordinary=dd == 1))(d))
      for d in (0.0, 1.0, 3.0, 10.0)],
    StressCase("decay_0.999", "decay 0.999 over 1000 frames of animation (the filter's accumulated rounding)",
               lambda m, e, lim, rng: _temporal(e, 0.999)),
    StressCase("players_1", "one player", lambda m, e, lim, rng: CaseInput(_test(e, 1)[0], truth=_test(e, 1)[1],
                                                                         ordinary=True)),
    StressCase("players_16384", "16384 players (test poses repeated)",
               lambda m, e, lim, rng: CaseInput(np.resize(_test(e)[0], (16384, 4, 4)),
                                                truth=np.resize(_test(e)[1], 16384), ordinary=True)),
    StressCase("range_half", "a model whose activations reach 50% of float16's largest value",
               lambda m, e, lim, rng: CaseInput(_test(e, 16)[0], model=_scaled_model(m, 0.5))),
    StressCase("range_over", "a model whose activations can reach 4x float16's largest value (float16 refuses)",
               lambda m, e, lim, rng: CaseInput(_test(e, 16)[0], model=_scaled_model(m, 4.0))),
    *DYNAMIC_CASES,
]
CASE_NAMES = [c.name for c in CASES]


# ----------------------------------------------------------------------------- running
@dataclass
class Target:
    backend: str
    device: str
    dtype: str

    @property
    def label(self) -> str:
        return f"{self.backend}:{self.device}:{self.dtype}"


def _angle_deg(a, b):
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-300)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


CHUNK = 256  # players compared at a time: the float64 truth of 16384 players at once is gigabytes


def _chunks(p: int) -> list[tuple[int, int]]:
    from swishbench.backends.base import row_blocks

    return [(r.start, r.stop) for r in row_blocks(p, CHUNK)]


def _worst(a: float, b: float) -> float:
    """The larger, where a NaN (a non-finite output) stays NaN, as one array's max would."""
    return a if a != a else b if b != b else max(a, b)


def _first_maps(ref, q, m, drama):
    """The reference's maps of poses ``q`` as their own first frame (float32: what a runtime stores)."""
    first = np.zeros((len(q), *m.map_shape, 2))
    return ref.unpack(ref.select(ref.inference(q, m, drama), m.db_keys), m, first, 0.0).astype(np.float32)


def _compare(rt, ref, m, last, first_poses, inp, ref_tex, eval_set, angular_error_deg) -> dict:
    """The runtime's outputs against the float64 reference, a chunk of players at a time
    (the maxima and means are over every player)."""
    p = len(last)
    diff = scale = pos = nrm = tex = 0.0
    agree, finite = 0, True
    sq, counted, normal_sum = 0.0, 0, 0.0
    for s, e in _chunks(p):
        w_ref = ref.inference(last[s:e], m, inp.drama)
        pos_ref, nrm_ref = ref.deform(w_ref, last[s:e], m)
        got = {k: rt.read_rows(k, s, e) for k in ("weights", "positions", "normals", "index", "textures")}
        finite = finite and all(np.isfinite(v).all() for k, v in got.items() if k != "index")
        want_tex = ref_tex[s:e] if ref_tex is not None else ref.unpack(
            got["index"], m, _first_maps(ref, first_poses[s:e], m, inp.drama).astype(np.float64), inp.decay)
        with np.errstate(invalid="ignore"):
            diff = _worst(diff, float(np.abs(got["weights"] - w_ref).max()))
            pos = _worst(pos, float(1e3 * np.linalg.norm(got["positions"] - pos_ref, axis=-1).max()))
            nrm = _worst(nrm, float(_angle_deg(got["normals"], nrm_ref).max()))
            tex = _worst(tex, float(angular_error_deg(got["textures"], want_tex).max()))
        scale = _worst(scale, float(np.abs(w_ref).max()))
        agree += int(np.sum(got["index"] == ref.select(w_ref, m.db_keys)))
        if inp.truth is not None and eval_set is not None and "positions" in eval_set:
            rows = np.asarray(inp.truth)[s:e]
            ok = rows >= 0
            d = np.linalg.norm(got["positions"][ok] - eval_set["positions"][rows[ok]], axis=-1)
            sq += float(np.sum(d ** 2))
            counted += int(d.size)
            normal_sum += float(angular_error_deg(got["textures"][ok], eval_set["maps"][rows[ok]]).mean()) * int(ok.sum())
    out = {"status": "ok" if finite else "not finite", "finite": bool(finite), "agrees": bool(finite),
           "weights_rel": diff / max(scale, 1e-30), "positions_mm": pos, "normals_deg": nrm, "textures_deg": tex,
           "select_agreement": agree / p}
    if inp.truth is not None and eval_set is not None and "positions" in eval_set and counted:
        truth_players = int(np.sum(np.asarray(inp.truth) >= 0))
        out["truth_vertex_rmse_mm"] = float(1e3 * np.sqrt(sq / counted))
        out["truth_normal_mean_deg"] = normal_sum / max(truth_players, 1)
    return out


def run_case(case: StressCase, target: Target, model, eval_set, limits, seed: int = 0) -> dict:
    """One cell of the map."""
    from swishbench.backends import get_backend
    from swishbench.errors import NumericRangeError
    from swishbench.kernels import numpy_runtime as ref
    from swishbench.kernels.numpy_mesh import angular_error_deg

    inp = case.build(model, eval_set, limits, np.random.default_rng(seed))
    m = inp.model or model
    if inp.dynamic:
        return run_dynamic_case(case, target, m, inp)
    q = inp.rotations
    p = len(q)
    out = {"case": case.name, "target": target.label, "players": p}
    t0 = time.perf_counter()
    try:
        ref.validate_rotations(q)
        ref_refuses = False
    except SwishbenchError:
        ref_refuses = True
    try:
        rt = get_backend(target.backend).runtime(m, target.device, target.dtype, p, drama=inp.drama, decay=inp.decay)
        if not ref_refuses:  # the filter starts from the first frame's own map, written a chunk at a time
            for s, e in _chunks(p):
                rt.write_rows("textures", s, _first_maps(ref, q[s:e], m, inp.drama))
        else:
            rt.write("textures", np.zeros((p, *m.map_shape, 2), np.float32))
        frames = inp.frames or [q]
        ref_tex = None
        if inp.frames:  # few players: the reference follows the backend's own selection, whole
            ref_tex = _first_maps(ref, q, m, inp.drama)
        for rot in frames:
            rt.set_rotations(rot)
            rt.frame()
            if inp.frames:  # follow the backend's own selection (a near-tie may pick another map)
                rt.synchronize()
                ref_tex = ref.unpack(rt.read("index"), m, ref_tex, inp.decay)
        rt.synchronize()
    except NumericRangeError as e:  # a defined refusal: the model could overflow this format
        out.update(status="refused (range)", message=str(e), agrees=True, seconds=time.perf_counter() - t0)
        return out
    except SwishbenchError as e:
        out.update(status="refused" if ref_refuses else "error", message=str(e), agrees=ref_refuses,
                   seconds=time.perf_counter() - t0)
        return out
    if ref_refuses:
        out.update(status="accepted a refused input", agrees=False, seconds=time.perf_counter() - t0)
        return out
    out.update(_compare(rt, ref, m, frames[-1], q, inp, ref_tex, eval_set, angular_error_deg))
    out.update(ordinary=inp.ordinary, seconds=time.perf_counter() - t0)
    del rt
    if inp.ordinary or inp.discontinuity:
        keys = BOUNDS[target.dtype] if inp.ordinary else {"weights_rel": BOUNDS[target.dtype]["weights_rel"]}
        over = [k for k, b in keys.items() if out[k] > b]
        out["within_bounds"] = not over
        if over:
            out["over_bounds"] = over
    if inp.frames:
        out["within_bounds"] = out["textures_deg"] <= TEMPORAL_DRIFT_DEG[target.dtype] + BOUNDS[target.dtype]["textures_deg"]
    return out


def run_dynamic_case(case: StressCase, target: Target, m, inp: CaseInput) -> dict:
    """A dynamics case: every frame through the stage (every player dynamic, a cold start),
    its weights against the numpy reference's stepped alongside; the last frame's mesh too."""
    from swishbench.backends import get_backend
    from swishbench.backends.base import DYNAMICS, Layout
    from swishbench.kernels import numpy_runtime as ref

    p = len(inp.frames[0])
    out = {"case": case.name, "target": target.label, "players": p, "frames": len(inp.frames)}
    backend = get_backend(target.backend)
    if m.dynamics is None:
        out.update(status="skipped (no dynamics model)", agrees=True, seconds=0.0)
        return out
    if DYNAMICS not in backend.stages:
        out.update(status="skipped (no dynamics stage)", agrees=True, seconds=0.0)
        return out
    t0 = time.perf_counter()
    lay = Layout(p, p, 0, stages=("inference", DYNAMICS), dynamic=p)
    rt = backend.runtime(m, target.device, target.dtype, p, layout=lay)
    oracle = get_backend("numpy").runtime(m, "cpu", "float64", p, layout=lay)
    worst, scale, finite, swing = 0.0, 0.0, True, 0.0
    basis = m.pca_basis.reshape(m.components, -1, 3)
    for rot in inp.frames:
        for r in (rt, oracle):
            r.set_rotations(rot)
            r.frame()
        rt.synchronize()
        got, want = rt.read("weights"), oracle.read("weights")
        finite = finite and bool(np.isfinite(got).all())
        worst = _worst(worst, float(np.abs(got - want).max()))
        scale = max(scale, float(np.abs(want).max()))
        residual = np.nan_to_num(got) - ref.inference(rot, m)  # the backend's secondary motion, as displacements
        swing = max(swing, float(np.linalg.norm(np.einsum("pk,kvc->pvc", residual, basis), axis=-1).max()))
    last = inp.frames[-1]
    pos_ref, nrm_ref = ref.deform(want, last, m)
    pos, nrm = ref.deform(np.nan_to_num(got), last, m)
    rel = worst / max(scale, 1e-30)
    out.update(status="ok" if finite else "not finite", finite=finite, agrees=finite, weights_rel=rel,
               positions_mm=float(1e3 * np.linalg.norm(pos - pos_ref, axis=-1).max()),
               normals_deg=float(_angle_deg(nrm, nrm_ref).max()), textures_deg=0.0, select_agreement=1.0,
               residual_max_mm=1e3 * swing,
               within_bounds=bool(finite and rel <= DYNAMIC_DRIFT * BOUNDS[target.dtype]["weights_rel"]),
               seconds=time.perf_counter() - t0)
    if not out["within_bounds"]:
        out["over_bounds"] = ["weights_rel"]
    return out


def targets_for(specs: list[str] | None, devices=("cpu",)) -> list[Target]:
    """``backend:device:dtype`` strings, or every available backend x device x dtype."""
    from swishbench.backends.registry import get_backend, list_backends

    if specs:
        out = []
        for s in specs:
            parts = s.split(":")
            if len(parts) != 3:
                raise SwishbenchError(f"--backends: {s!r} must be backend:device:dtype, e.g. numba:cpu:float32")
            backend, device, dtype = parts
            get_backend(backend).require("inference", device, dtype)
            out.append(Target(backend, device, dtype))
        return out
    out = []
    for info in list_backends():
        if not info.available or "inference" not in info.stages:
            continue
        for device in info.devices:
            if device in devices:
                out += [Target(info.name, device, dt) for dt in info.dtypes]
    return out


def run_stress(model, eval_set, limits, targets: list[Target], cases=None, progress=None) -> dict:
    from swishbench.harness.measure import process_memory

    cases = [c for c in CASES if cases is None or c.name in cases]
    cells = []
    total = len(cases) * len(targets)
    for i, case in enumerate(cases):
        for j, target in enumerate(targets):
            process_memory.release()  # each runtime freed before the next: the peak is one cell's
            with process_memory.PeakSampler() as sampled:
                cells.append(run_case(case, target, model, eval_set, limits, seed=i))
            cells[-1]["rss_peak_bytes"] = sampled.peak_bytes  # this cell's (sampled), the process's floor included
            if progress:
                progress(i * len(targets) + j + 1, total, case.name, target.label)
    return {"cases": [{"name": c.name, "description": c.description} for c in cases],
            "targets": [t.label for t in targets], "cells": cells, "bounds": BOUNDS,
            "temporal_drift_deg": TEMPORAL_DRIFT_DEG,
            # the process's own peak (a sample can read a page more than the kernel's count)
            "rss_peak_bytes": max([process_memory.rss_peak_bytes() or 0, *(c["rss_peak_bytes"] or 0 for c in cells)])
            or None}


def load_target(path_or_scene, root=None):
    """(model, eval set, joint limits [rad] (4, 2, 2), description) from a model file (no
    ground truth; synthetic limits of +-15 deg) or a scene (its first asset's cached or
    freshly made model and bake)."""
    from pathlib import Path

    from swishbench.pipeline.learn.model import load_model

    path = Path(path_or_scene) if path_or_scene else None
    if path is not None and path.suffix == ".h5":
        model = load_model(path)
        limits = np.broadcast_to(np.radians([-15.0, 15.0]), (4, 2, 2)).copy()
        rng = np.random.default_rng(0)
        from swishbench.testing import random_rotations

        q = random_rotations(64, rng)
        return model, {"rotations": q}, limits, f"model {path} (no bake: no ground truth)"
    from swishbench.harness import session
    from swishbench.harness.scene import artifacts
    from swishbench.harness.scene.spec import load_scene
    from swishbench.pipeline.bake.bakefile import open_bake
    from swishbench.pipeline.learn.evaluate import load_eval_set

    scene, source = load_scene(path)
    prepared = session.prepare(scene, source, None, root, check_backends=False)
    asset = scene.assets()[0]
    art = artifacts.ensure(prepared.cfg, asset, prepared.root)
    with open_bake(art.bake) as f:
        limits = f["rig/limits"][()]
    return load_model(art.model), load_eval_set(art.bake), limits, f"scene {source}, asset {asset}"
