"""Bake throughput of swishbench's XPBD cloth step against Newton's SolverXPBD, one device, one call.

Both sides simulate the same garment for B poses at once (B worlds): the same particles,
masses and rest shape, the same stretch and bending distance constraints, the pinned ring
following the skinned body, the body's capsules (and boxes) as moving colliders with
friction, the same substeps and solver iterations, through the first frames of the bake's
transition protocol (kinematics computed on the host before the clock, for both sides).
Figure of merit: pose x sim-vertex x substep per second. Compilation and model building are
excluded from the clock and reported apart; every known difference between the two sides is
listed in the JSON ("differences"). Writes results/bake_vs_newton_<host>_<device>.json.

    python benchmarks/bake_vs_newton.py [--device cuda] [--worlds 256] [--frames 140] [--sides swishbench,newton,numba]

Sides: ``swishbench`` (the warp solver's recorded frame on device-resident state, the
like-for-like figure; also ``swishbench_frame``, the same solver through ``frame()`` with
host copies of x and v every frame, as the bake ran before its state stayed on the device;
``--frame-side off`` leaves it out), ``swishbench_f32`` (the same solver's
kernels in float32, device-resident: the figure at Newton's precision), ``newton`` (SolverXPBD, float32),
``numba`` (CPU only: the numba solver on one thread and on all of numba's threads).
"""

from __future__ import annotations

import argparse
import json
import socket
import time
from pathlib import Path

import numpy as np
import warp as wp

import swishbench
from swishbench.backends import get_backend
from swishbench.backends.base import ClothSolver
from swishbench.config import load_config
from swishbench.machine import machine_info
from swishbench.pipeline.bake.asset import AssetSetup
from swishbench.pipeline.bake.poses import sample_poses
from swishbench.pipeline.bake.simulate import run_protocol

SCHEMA = "swishbench.bake_vs_newton/1"
SIDES = ("swishbench", "swishbench_f32", "newton", "numba")
# Newton's XPBD projects all springs at once (Jacobi: corrections summed atomically, no
# averaging), which diverges once a spring's compliance/dt^2 falls below a few times the inverse
# masses it joins. In "stable" mode every spring's compliance is raised to this factor times
# (largest particle valence x largest inverse mass x dt^2): the cloth stayed bounded down to
# 0.25 and diverged at 0.1 (quick garment, 70 frames); 0.5 keeps a factor of 2 of margin.
NEWTON_STABLE_FACTOR = 0.5
# Beyond this displacement from rest [m] a side's cloth is reported as diverged.
DIVERGED_M = 1.0


def log(msg: str) -> None:
    print(f"[bake_vs_newton] {msg}", flush=True)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="production.toml")
    ap.add_argument("--asset", default=None, help="default: the config's first asset")
    ap.add_argument("--worlds", type=int, default=None, help="poses simulated at once (default: the config's bake.batch)")
    ap.add_argument("--frames", type=int, default=None, help="timed frames (default: 140 on CUDA, 4 on CPU); "
                    "frames past the protocol hold its last frame's kinematics")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per side, best counts (default: 3 on CUDA, 1 on CPU)")
    ap.add_argument("--device", default="cpu", help="warp device: cpu or cuda[:N]")
    ap.add_argument("--sides", default=",".join(SIDES), help=f"comma-separated subset of {','.join(SIDES)}")
    ap.add_argument("--newton-stiffness", choices=("stable", "same"), default="stable",
                    help="same: swishbench's compliances (Newton's Jacobi XPBD diverges); stable: raised to its bound")
    ap.add_argument("--newton-graph", choices=("on", "off"), default="on",
                    help="off: Newton's frame runs eagerly (Python launches) instead of as a captured graph")
    ap.add_argument("--frame-side", choices=("on", "off"), default="on",
                    help="off: no swishbench_frame beside swishbench (the bake curve's large sizes)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cuda = args.device.startswith("cuda")
    args.frames = args.frames or (140 if cuda else 4)
    args.repeats = args.repeats or (3 if cuda else 1)
    args.sides = [s.strip() for s in args.sides.split(",") if s.strip()]
    unknown = set(args.sides) - set(SIDES)
    if unknown:
        ap.error(f"unknown sides {sorted(unknown)}; choose from {', '.join(SIDES)}")
    return args


def init_warp() -> None:
    wp.config.quiet = True
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    wp.init()


# ----------------------------------------------------------------------------- kinematics
class _Enough(Exception):
    """Stops run_protocol once the frames we need are recorded."""


class _KinematicsRecorder(ClothSolver):
    """A 'solver' that keeps each frame's kinematics and damping: the protocol's own
    sequence (transition blend, held target, damping ramp) without re-deriving it here."""

    def __init__(self, model, frames: int):
        super().__init__(model)
        self.frames, self.limit = [], frames

    def frame(self, x, v, kinematics, damping):
        self.frames.append((kinematics, damping))
        if len(self.frames) == self.limit:
            raise _Enough


def protocol_kinematics(setup: AssetSetup, angles: np.ndarray, frames: int) -> list:
    """[(kinematics, damping)] of the protocol's first ``frames`` frames (at most all of them)."""
    total = setup.config.protocol.transition_frames + setup.config.protocol.settle_frames
    recorder = _KinematicsRecorder(setup.model, min(frames, total))
    try:
        run_protocol(setup, recorder, angles)
    except _Enough:
        pass
    return recorder.frames


def damping_factor(model, damping: float) -> float:
    """The per-substep velocity factor every swishbench solver applies for ``damping`` [1/s]."""
    return max(0.0, 1.0 - damping * model.dt)


def capsule_stretch(setup: AssetSetup, kin: list) -> float:
    """Largest relative change of a skinned capsule's length over the frames (Newton's are rigid)."""
    rest = np.linalg.norm(setup.colliders.capsules[:, 1] - setup.colliders.capsules[:, 0], axis=-1)
    if not len(rest):
        return 0.0
    worst = 0.0
    for k, _ in kin:
        caps = k["capsules"]
        length = np.linalg.norm(caps[..., 1, :] - caps[..., 0, :], axis=-1)
        worst = max(worst, float(np.max(np.abs(length / rest - 1.0))))
    return worst


# ----------------------------------------------------------------------------- sides
class Side:
    """One solver under test: ``prepare`` (build, compile, warm up), then timed ``run``s."""

    name = ""
    label = ""
    precision = ""
    graph = ""

    def __init__(self, setup: AssetSetup, kin: list, device: str):
        self.setup, self.kin, self.device = setup, kin, device
        self.batch = kin[0][0]["pins"].shape[1]
        self.build_s = 0.0
        self.warmup_s = 0.0

    def kin_at(self, frame: int):
        return self.kin[min(frame, len(self.kin) - 1)]

    def rest_batch(self) -> np.ndarray:
        return np.repeat(self.setup.sim.rest[None].astype(np.float64), self.batch, axis=0)

    def prepare(self) -> None:
        raise NotImplementedError

    def reset(self) -> None:
        raise NotImplementedError

    def run(self, frames: int) -> None:
        """Advance ``frames`` frames and wait for the device."""
        raise NotImplementedError

    def positions(self) -> np.ndarray:
        raise NotImplementedError

    def info(self) -> dict:
        return {}


class SwishbenchWarp(Side):
    """swishbench's WarpClothSolver. ``resident``: as the bake runs its protocol
    (``begin``, ``step`` a frame, ``end``: x and v stay on the device, only each frame's
    kinematics are uploaded), as the Newton side runs; otherwise through ``frame()``, which
    copies x and v host<->device every frame."""

    def __init__(self, setup, kin, device, resident: bool, precision: str = "float64"):
        super().__init__(setup, kin, device)
        self.resident, self.solver_precision = resident, precision
        self.precision = {"float64": "f64", "float32": "f32"}[precision]
        self.name = ("swishbench" if resident else "swishbench_frame") + ("_f32" if precision == "float32" else "")
        self.label = ("WarpClothSolver begin/step/end (device-resident x, v, as the bake)" if resident
                      else "WarpClothSolver.frame() (host x, v every frame)") + f", {precision}"

    def prepare(self):
        t0 = time.perf_counter()
        self.solver = get_backend("warp").cloth_solver(self.setup.model, self.device, precision=self.solver_precision)
        self.build_s = time.perf_counter() - t0 - self.solver.compile_seconds
        self.reset_host()
        kin, damping = self.kin_at(0)
        self.solver.frame(self.x, self.v, kin, damping)  # allocates, records, captures (CUDA)
        self.solver.frame(self.x, self.v, kin, damping)  # first replay of the graph
        self.warmup_s = time.perf_counter() - t0 - self.build_s
        self.graph = "CUDA graph" if self.solver._graph is not None else "none (recorded launches)"

    def reset_host(self):
        self.x = self.rest_batch()
        self.v = np.zeros_like(self.x)

    def reset(self):
        self.reset_host()

    def run(self, frames):
        s = self.solver
        if not self.resident:
            for f in range(frames):
                kin, damping = self.kin_at(f)
                s.frame(self.x, self.v, kin, damping)  # ends with a download: synchronised
            return
        s.begin(self.x, self.v)
        for f in range(frames):
            s.step(*self.kin_at(f))
        wp.synchronize_device(s._dev)  # the one download of a protocol (end()) is left out

    def positions(self):
        if self.resident:
            self.solver.end()
        return self.x


class NumbaSide(Side):
    """swishbench's numba solver (CPU, one pose per thread) on ``threads`` numba threads."""

    precision = "f64"
    graph = "none (numba loop)"

    def __init__(self, setup, kin, threads: int):
        super().__init__(setup, kin, "cpu")
        self.threads = threads
        self.name = f"numba_{threads}thread" + ("s" if threads > 1 else "")
        self.label = f"NumbaClothSolver, {threads} thread" + ("s" if threads > 1 else "")

    def prepare(self):
        t0 = time.perf_counter()
        self.solver = get_backend("numba").cloth_solver(self.setup.model)
        self.build_s = time.perf_counter() - t0
        self.reset()
        self.run(1)  # compiles or loads numba's cache
        self.warmup_s = time.perf_counter() - t0 - self.build_s

    def reset(self):
        self.x = self.rest_batch()
        self.v = np.zeros_like(self.x)

    def run(self, frames):
        import numba

        before = numba.get_num_threads()
        numba.set_num_threads(self.threads)
        try:
            for f in range(frames):
                kin, damping = self.kin_at(f)
                self.solver.frame(self.x, self.v, kin, damping)
        finally:
            numba.set_num_threads(before)

    def positions(self):
        return self.x


# ----------------------------------------------------------------------------- Newton
@wp.kernel
def drive_particles(
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    pin_slot: wp.array(dtype=wp.int32),
    pins: wp.array2d(dtype=wp.vec3),
    step: int,
    per_world: int,
    pins_per_world: int,
    damp: wp.array(dtype=float),
    inv_dt: float,
):
    """What swishbench's integrate_pin does beyond Newton's integrator, before it runs: damp
    the velocity; put a pinned (massless) particle on its pin with the pin's velocity, so
    Newton's integration (x += v dt, no gravity without mass) ends it on pins[step]."""
    tid = wp.tid()
    slot = pin_slot[tid % per_world]
    if slot >= 0:
        k = (tid // per_world) * pins_per_world + slot
        start = pins[step - 1, k]
        q[tid] = start
        qd[tid] = (pins[step, k] - start) * inv_dt
    else:
        qd[tid] = qd[tid] * damp[0]


@wp.func
def capsule_pose(a: wp.vec3, b: wp.vec3):
    """A Newton capsule (axis +z) from skinned end points: centre and rotation of the axis."""
    return wp.transform((a + b) * 0.5, wp.quat_between_vectors(wp.vec3(0.0, 0.0, 1.0), wp.normalize(b - a)))


@wp.func
def pose_velocity(x0: wp.transform, x1: wp.transform, inv_dt: float):
    """(linear, angular) velocity taking x0 to x1 in one substep (small-angle rotation): the
    collider motion Newton's contact friction is taken against."""
    dq = wp.transform_get_rotation(x1) * wp.quat_inverse(wp.transform_get_rotation(x0))
    w = wp.vec3(dq[0], dq[1], dq[2]) * (2.0 * inv_dt)
    if dq[3] < 0.0:
        w = -w
    v = (wp.transform_get_translation(x1) - wp.transform_get_translation(x0)) * inv_dt
    return wp.spatial_vector(v, w)


@wp.kernel
def drive_colliders(
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    caps: wp.array2d(dtype=wp.vec3),
    box_c: wp.array2d(dtype=wp.vec3),
    box_r: wp.array2d(dtype=wp.mat33),
    step: int,
    n_caps: int,
    n_boxes: int,
    inv_dt: float,
):
    """Pose each world's kinematic collider bodies (capsules, then boxes) at kinematic state
    ``step`` from the same skinned kinematics swishbench uploads, with their substep velocity."""
    tid = wp.tid()
    world = tid // (n_caps + n_boxes)
    k = tid % (n_caps + n_boxes)
    x0 = wp.transform_identity()
    x1 = wp.transform_identity()
    if k < n_caps:
        c = 2 * (world * n_caps + k)
        x0 = capsule_pose(caps[step - 1, c], caps[step - 1, c + 1])
        x1 = capsule_pose(caps[step, c], caps[step, c + 1])
    else:
        j = world * n_boxes + k - n_caps
        x0 = wp.transform(box_c[step - 1, j], wp.quat_from_matrix(box_r[step - 1, j]))
        x1 = wp.transform(box_c[step, j], wp.quat_from_matrix(box_r[step, j]))
    body_q[tid] = x1
    body_qd[tid] = pose_velocity(x0, x1, inv_dt)


def newton_compliance(model, mode: str) -> tuple[np.ndarray, float]:
    """Spring compliances for Newton [m/N] and the floor applied (0 in "same" mode)."""
    if mode == "same":
        return model.compliance.copy(), 0.0
    valence = np.bincount(np.asarray(model.constraints).ravel(), minlength=model.n_particles).max()
    floor = NEWTON_STABLE_FACTOR * valence * float(np.max(model.inv_mass)) * model.dt ** 2
    return np.maximum(model.compliance, floor), floor


def newton_world(setup: AssetSetup, compliance: np.ndarray):
    """One pose's world: the garment's particles and springs, the colliders as kinematic bodies."""
    import newton

    m, s = setup.model, setup.model.settings
    world = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=tuple(s.gravity))
    free = m.inv_mass > 0
    mass = np.where(free, 1.0 / np.where(free, m.inv_mass, 1.0), 0.0)  # mass 0: kinematic (pinned)
    # Radius 0: Newton's XPBD runs particle-particle contacts whenever particles have a radius
    # (swishbench has no self-collision); the collision thickness goes onto the shapes instead.
    world.add_particles(pos=[tuple(p) for p in m.rest], vel=[(0.0, 0.0, 0.0)] * m.n_particles,
                        mass=mass.tolist(), radius=[0.0] * m.n_particles)
    for (i, j), c in zip(np.asarray(m.constraints).tolist(), compliance.tolist()):
        world.add_spring(i, j, 1.0 / max(c, 1e-30), 0.0, 0.0)  # XPBD: alpha = 1 / ke
    cfg = newton.ModelBuilder.ShapeConfig(mu=s.friction, density=0.0, has_shape_collision=False)
    rest = setup.colliders
    for (a, b), r in zip(rest.capsules, rest.radii):
        axis = (b - a) / np.linalg.norm(b - a)
        pose = wp.transform(wp.vec3(*((a + b) / 2)), wp.quat_between_vectors(wp.vec3(0.0, 0.0, 1.0), wp.vec3(*axis)))
        body = world.add_link(xform=pose, is_kinematic=True)
        world.add_shape_capsule(body, radius=float(r + s.thickness), half_height=float(np.linalg.norm(b - a) / 2),
                                cfg=cfg)
    for c, h in zip(rest.box_centers, rest.box_half):
        body = world.add_link(xform=wp.transform(wp.vec3(*c), wp.quat_identity()), is_kinematic=True)
        hx, hy, hz = (float(e + s.thickness) for e in h)
        world.add_shape_box(body, hx=hx, hy=hy, hz=hz, cfg=cfg)
    return world


class NewtonXPBD(Side):
    """Newton's SolverXPBD with its CollisionPipeline, B replicated worlds, frame captured in a graph."""

    name = "newton"
    label = "newton SolverXPBD + CollisionPipeline"
    precision = "f32"

    def __init__(self, setup, kin, device, stiffness: str, use_graph: bool = True):
        super().__init__(setup, kin, device)
        self.stiffness, self.use_graph = stiffness, use_graph

    def prepare(self):
        import newton

        m, s = self.setup.model, self.setup.model.settings
        t0 = time.perf_counter()
        self.compliance, self.compliance_floor = newton_compliance(m, self.stiffness)
        builder = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=tuple(s.gravity))
        builder.replicate(newton_world(self.setup, self.compliance), self.batch)
        self.model = builder.finalize(device=self.device)
        self.model.soft_contact_mu = s.friction  # contact friction: mean of this and the shape's mu
        self.solver = newton.solvers.SolverXPBD(self.model, iterations=s.iterations, soft_contact_relaxation=1.0)
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.state_0, self.state_1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.allocate_kinematics()
        self.build_s = time.perf_counter() - t0
        self.upload(0)
        self.simulate()  # compiles Newton's kernels on this device
        self.graph_obj = self.capture()
        self.replay()
        wp.synchronize_device(self.device)
        self.warmup_s = time.perf_counter() - t0 - self.build_s

    def allocate_kinematics(self):
        m, dev, k = self.setup.model, self.device, self.kin[0][0]
        steps = k["pins"].shape[0]
        slot = np.full(m.n_particles, -1, dtype=np.int32)
        slot[np.asarray(m.pinned)] = np.arange(len(m.pinned), dtype=np.int32)
        self.pin_slot = wp.array(slot, dtype=wp.int32, device=dev)
        self.n_caps, self.n_boxes = len(m.capsule_radii), len(m.box_half)
        self.pins = wp.zeros((steps, self.batch * len(m.pinned)), dtype=wp.vec3, device=dev)
        self.caps = wp.zeros((steps, self.batch * self.n_caps * 2), dtype=wp.vec3, device=dev)
        self.box_c = wp.zeros((steps, self.batch * self.n_boxes), dtype=wp.vec3, device=dev)
        self.box_r = wp.zeros((steps, self.batch * self.n_boxes), dtype=wp.mat33, device=dev)
        self.damp = wp.zeros(1, dtype=float, device=dev)
        # Host copies in Newton's float32 layout, made before the clock (swishbench's are float64).
        self.host = [self.newton_kinematics(kin, damping) for kin, damping in self.kin]

    def newton_kinematics(self, kin: dict, damping: float) -> dict:
        steps = kin["pins"].shape[0]
        f32 = np.float32
        return {
            "pins": np.ascontiguousarray(kin["pins"], dtype=f32).reshape(steps, -1, 3),
            "caps": np.ascontiguousarray(kin["capsules"], dtype=f32).reshape(steps, -1, 3),
            "box_c": np.ascontiguousarray(kin["box_centers"], dtype=f32).reshape(steps, -1, 3),
            "box_r": np.ascontiguousarray(kin["box_rot"], dtype=f32).reshape(steps, -1, 3, 3),
            "damp": np.array([damping_factor(self.setup.model, damping)], dtype=f32),
        }

    def upload(self, frame: int):
        host = self.host[min(frame, len(self.host) - 1)]
        for name in ("pins", "caps", "box_c", "box_r", "damp"):
            arr = getattr(self, name)
            if arr.size:
                arr.assign(host[name])

    def simulate(self):
        """One frame: per substep, drive pins, damping and colliders, collide, step."""
        m = self.setup.model
        substeps, dt = m.settings.substeps, m.dt
        n, colliders = m.n_particles, self.n_caps + self.n_boxes
        s0, s1 = self.state_0, self.state_1
        for step in range(1, substeps + 1):
            wp.launch(drive_particles, dim=self.batch * n, device=self.device,
                      inputs=[s0.particle_q, s0.particle_qd, self.pin_slot, self.pins, step, n, len(m.pinned),
                              self.damp, 1.0 / dt])
            if colliders:
                wp.launch(drive_colliders, dim=self.batch * colliders, device=self.device,
                          inputs=[s0.body_q, s0.body_qd, self.caps, self.box_c, self.box_r, step, self.n_caps,
                                  self.n_boxes, 1.0 / dt])
            self.pipeline.collide(s0, self.contacts)
            self.solver.step(s0, s1, self.control, self.contacts, dt)
            s0, s1 = s1, s0
        if s0 is not self.state_0:  # odd substeps: a replayed graph must end where it starts
            for name in ("particle_q", "particle_qd", "body_q", "body_qd"):
                wp.copy(getattr(self.state_0, name), getattr(s0, name))

    def capture(self):
        """The frame as a graph (CUDA; CPU where warp can capture there), else None (eager)."""
        if not self.use_graph:
            self.graph = "none (eager)"
            return None
        try:
            with wp.ScopedCapture(device=self.device) as capture:
                self.simulate()
        except Exception as e:  # a warp that cannot capture on this device: eager frames
            log(f"newton: no graph on {self.device} ({type(e).__name__}: {e}); frames run eagerly")
            self.graph = "none (eager)"
            return None
        self.graph = "CUDA graph" if wp.get_device(self.device).is_cuda else "CPU graph"
        return capture.graph

    def replay(self):
        if self.graph_obj is not None:
            wp.capture_launch(self.graph_obj)
        else:
            self.simulate()

    def reset(self):
        for state in (self.state_0, self.state_1):
            state.particle_q.assign(self.model.particle_q)
            state.particle_qd.zero_()

    def run(self, frames):
        for f in range(frames):
            self.upload(f)
            self.replay()
        wp.synchronize_device(self.device)

    def positions(self):
        return self.state_0.particle_q.numpy().reshape(self.batch, -1, 3).astype(np.float64)

    def info(self):
        return {"springs_per_world": int(self.model.spring_count // self.batch),
                "shapes_per_world": int(self.model.shape_count // self.batch),
                "compliance_floor_m_per_n": self.compliance_floor,
                "stiffness_mode": self.stiffness,
                "soft_contact_candidates": int(self.contacts.soft_contact_max),
                "soft_contacts_last_substep": int(self.contacts.soft_contact_count.numpy()[0])}


# ----------------------------------------------------------------------------- measuring
def make_sides(names, setup, kin, args) -> list[Side]:
    sides = []
    if "swishbench" in names:
        sides.append(SwishbenchWarp(setup, kin, args.device, resident=True))
        if args.frame_side == "on":
            sides.append(SwishbenchWarp(setup, kin, args.device, resident=False))
    if "swishbench_f32" in names:
        sides.append(SwishbenchWarp(setup, kin, args.device, resident=True, precision="float32"))
    if "newton" in names:
        sides.append(NewtonXPBD(setup, kin, args.device, args.newton_stiffness, args.newton_graph == "on"))
    if "numba" in names:
        if wp.get_device(args.device).is_cuda:
            log("numba runs on the CPU only: skipped for a CUDA device")
        else:
            import numba

            sides += [NumbaSide(setup, kin, t) for t in sorted({1, numba.config.NUMBA_NUM_THREADS})]
    return sides


def final_state(side: Side) -> dict:
    x = side.positions()
    finite = bool(np.isfinite(x).all())
    moved = np.linalg.norm(x - side.setup.sim.rest[None], axis=-1) if finite else np.array([np.inf])
    return {"finite": finite, "max_displacement_m": float(moved.max()), "mean_displacement_m": float(moved.mean()),
            "diverged": (not finite) or float(moved.max()) > DIVERGED_M}


def measure(side: Side, frames: int, repeats: int, work: float) -> dict:
    log(f"{side.name}: building and warming up")
    side.prepare()
    log(f"{side.name}: build {side.build_s:.2f} s, warm-up {side.warmup_s:.2f} s ({side.graph}); "
        f"timing {repeats} x {frames} frames")
    walls = []
    for _ in range(repeats):
        side.reset()
        t0 = time.perf_counter()
        side.run(frames)
        walls.append(time.perf_counter() - t0)
    state = final_state(side)
    row = {"side": side.name, "label": side.label, "precision": side.precision, "graph": side.graph,
           "build_s": side.build_s, "warmup_s": side.warmup_s, "wall_s": min(walls), "wall_s_all": walls,
           "throughput_pose_vertex_substep_per_s": work / min(walls), "final_state": state, **side.info()}
    log(f"{side.name}: {row['throughput_pose_vertex_substep_per_s']:.3g} pose*vertex*substep/s "
        f"(best of {repeats}: {min(walls):.3f} s)" + ("  DIVERGED" if state["diverged"] else ""))
    return row


def ratios(rows: list[dict]) -> dict:
    by = {r["side"]: r["throughput_pose_vertex_substep_per_s"] for r in rows}
    if "newton" not in by:
        return {}
    return {f"{name}_over_newton": value / by["newton"] for name, value in by.items() if name != "newton"}


# ----------------------------------------------------------------------------- reporting
def differences(setup: AssetSetup, rows: list[dict], kin: list) -> list[str]:
    m = setup.model
    newton_row = next((r for r in rows if r["side"] == "newton"), None)
    out = [
        "precision: swishbench's solvers are float64 ('swishbench_f32': the same kernels in float32); Newton's "
        "XPBD kernels are float32",
        f"constraint solve: swishbench sweeps the {len(m.constraints)} distance constraints Gauss-Seidel over "
        f"{m.n_colours} graph colours (one launch per colour and iteration); Newton projects all springs in one "
        "launch per iteration (Jacobi: corrections summed with atomics, applied once per iteration)",
        "collisions: swishbench pushes each particle out of every collider after the constraint sweep (brute force "
        "per particle); Newton runs CollisionPipeline.collide every substep (shape AABBs, broad phase, one soft-"
        "contact candidate per particle x shape of the world, 0.01 m gap) and solves the contacts inside each "
        "iteration, Jacobi with the springs (soft_contact_relaxation 1.0, a full projection as swishbench's)",
        "friction: both Coulomb at position level (mu x penetration) against the collider's motion: swishbench "
        "the contact point's motion over the substep, Newton the kinematic body's velocity (finite difference, "
        "small-angle rotation)",
        "pins and damping: swishbench's integrate kernel does both; Newton has neither (massless particles keep "
        "their velocity), so a benchmark kernel per substep damps velocities and puts pinned particles on their "
        "pins (B x N threads), and another poses the collider bodies (B x colliders threads); both count in "
        "Newton's time",
        "self-contact: neither side (Newton's particles have radius 0, which turns its particle-particle "
        "contacts off; the collision thickness is added to the shapes instead)",
        "rigid path: Newton's colliders are kinematic bodies, so its XPBD also integrates/copies them and "
        "launches its rigid-contact kernels (shape-shape collision is off: no rigid contacts)",
        "kinematics: computed on the host before the clock for both sides, converted to each side's layout "
        "(float64 / float32) before the clock, uploaded every frame inside the clock by both",
        "host copies: 'swishbench' and 'newton' keep x, v on the device, as the bake does; 'swishbench_frame' is "
        "swishbench's frame() API, copying x and v to and from the host every frame",
    ]
    if len(m.capsule_radii):
        out.append(f"capsules: Newton's are rigid at their rest length (posed from the skinned end points' "
                   f"midpoint and axis); swishbench's skinned end points change a capsule's length by up to "
                   f"{100 * capsule_stretch(setup, kin):.2f} % over the simulated frames")
    if len(m.box_half):
        out.append("boxes: Newton's are inflated by the collision thickness (sharp edges); swishbench keeps "
                   "the thickness as a rounded offset")
    if newton_row is not None:
        floor = newton_row["compliance_floor_m_per_n"]
        if floor > 0:
            raised = int(np.sum(m.compliance < floor))
            out.append(f"stiffness: Newton's Jacobi XPBD diverges at swishbench's compliances (stretch "
                       f"{m.settings.stretch_compliance:g}, bend {m.settings.bend_compliance:g} m/N) with these "
                       f"particles (the lightest {1e6 / np.max(m.inv_mass):.1f} mg); {raised} of {len(m.compliance)} "
                       f"springs get compliance {floor:.3g} m/N instead ({NEWTON_STABLE_FACTOR:g} x largest valence "
                       "x largest inverse mass x dt^2; bounded from 0.25 x, diverged at 0.1 x); the work per spring "
                       "is the same (--newton-stiffness same runs the original values)")
        else:
            out.append("stiffness: Newton runs swishbench's compliances (--newton-stiffness same)")
        if newton_row["final_state"]["diverged"]:
            out.append("Newton's cloth diverged in this run (see its final_state)")
    return out


def print_table(rows: list[dict], title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    by = {r["side"]: r["throughput_pose_vertex_substep_per_s"] for r in rows}
    table = Table(title=title)
    for col in ("side", "dtype", "graph", "warm-up s", "wall s", "pose*vert*substep/s", "vs newton"):
        table.add_column(col, justify="left" if col in ("side", "dtype", "graph") else "right")
    for r in rows:
        rel = f"{r['throughput_pose_vertex_substep_per_s'] / by['newton']:.2f}x" if "newton" in by else "-"
        table.add_row(r["side"], r["precision"], r["graph"], f"{r['warmup_s']:.2f}", f"{r['wall_s']:.3f}",
                      f"{r['throughput_pose_vertex_substep_per_s']:.3g}",
                      rel + (" diverged" if r["final_state"]["diverged"] else ""))
    Console(width=120).print(table)


def versions() -> dict:
    import importlib.metadata as md

    out = {"warp": wp.__version__, "swishbench": swishbench.__version__}
    for dist in ("newton", "numba"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = None
    return out


def default_out(device: str) -> Path:
    tag = device.replace(":", "")
    return Path(__file__).resolve().parents[1] / "results" / f"bake_vs_newton_{socket.gethostname()}_{tag}.json"


def main(argv=None) -> dict:
    args = parse_args(argv)
    init_warp()
    cfg = load_config(args.config)
    asset = args.asset or cfg.asset_names()[0]
    log(f"building {asset} from {args.config}")
    setup = AssetSetup.build(cfg, asset)
    m = setup.model
    worlds = args.worlds or cfg.bake.batch
    angles = sample_poses(cfg.poses, setup.limits).angles
    angles = np.resize(angles, (worlds,) + angles.shape[1:])  # tiles the poses if the set is smaller
    log(f"{worlds} worlds x {m.n_particles} particles, {m.settings.substeps} substeps x {m.settings.iterations} "
        f"iteration(s), {args.frames} frames on {args.device}; host kinematics of the protocol")
    kin = protocol_kinematics(setup, angles, args.frames)
    work = float(worlds) * m.n_particles * m.settings.substeps * args.frames
    rows = [measure(side, args.frames, args.repeats, work) for side in make_sides(args.sides, setup, kin, args)]
    result = {
        "schema": SCHEMA,
        "machine": machine_info(),
        "device": {"requested": args.device, "name": wp.get_device(args.device).name,
                   "is_cuda": wp.get_device(args.device).is_cuda},
        "versions": versions(),
        "config": args.config, "asset": asset,
        "particles_per_world": m.n_particles, "worlds": worlds, "substeps": m.settings.substeps,
        "iterations": m.settings.iterations, "frames": args.frames, "repeats": args.repeats,
        "protocol_frames_used": len(kin),
        "constraints_per_world": {"stretch": m.n_stretch, "bend": len(m.constraints) - m.n_stretch,
                                  "colours": m.n_colours},
        "pinned_per_world": len(m.pinned),
        "colliders_per_world": {"capsules": len(m.capsule_radii), "boxes": len(m.box_half)},
        "figure_of_merit": "pose x sim-vertex x substep per second, best of repeats",
        "sides": rows,
        "ratios": ratios(rows),
        "differences": differences(setup, rows, kin),
    }
    if "swishbench_over_newton" in result["ratios"]:
        result["ratio_swishbench_over_newton"] = result["ratios"]["swishbench_over_newton"]
    print_table(rows, f"XPBD cloth: {worlds} worlds x {m.n_particles} particles, {args.frames} frames x "
                      f"{m.settings.substeps} substeps x {m.settings.iterations} iteration(s), "
                      f"{result['device']['name']}")
    for name, value in result["ratios"].items():
        log(f"{name}: {value:.2f}x")
    out = Path(args.out) if args.out else default_out(args.device)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    log(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
