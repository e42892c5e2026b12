"""numba: compiled CPU kernels, parallel over poses, cached compilation."""

from __future__ import annotations

import functools
import time

import numpy as np

from swishbench.backends.base import DYNAMICS, RUNTIME_STAGES, Backend, ClothSolver, HostRuntime, compiled_normaliser
from swishbench.errors import SwishbenchError
from swishbench.kernels import numpy_runtime as ref

# The reference's accepted squared norms: |norm - 1| <= UNIT_TOLERANCE.


class NumbaClothSolver(ClothSolver):
    """Two kernels of the same bits: poses as SIMD lanes (numba_xpbd_lanes, groups of
    LANES poses, a group per thread) where a batch fills the threads with groups, else one
    pose per thread (numba_xpbd). A protocol on the lanes keeps its state in their layout
    from begin() to end(); each step lays out only the frame's kinematics."""

    KERNELS = ("auto", "lanes", "serial")

    def __init__(self, model, device="cpu", kernel: str = "auto"):
        super().__init__(model, device)
        from swishbench.kernels import numba_xpbd, numba_xpbd_lanes

        if kernel not in self.KERNELS:
            raise SwishbenchError(f"numba cloth solver: kernel must be one of {', '.join(self.KERNELS)}, "
                                  f"got {kernel!r}")
        self.kernel = kernel

        self._lanes = numba_xpbd_lanes
        self._serial = numba_xpbd.frame
        dt = model.dt
        self._args = (
            np.ascontiguousarray(model.inv_mass), model.pinned, model.constraints, model.rest_length,
            model.compliance / (dt * dt), model.colour_offsets, model.capsule_radii,
            np.ascontiguousarray(model.box_half).reshape(-1, 3),
        )
        self._gravity = np.asarray(model.settings.gravity, dtype=np.float64)

    def kernel_for(self, batch: int) -> str:
        """'lanes' or 'serial': the kernel a batch of ``batch`` poses runs on. Auto: the one
        of less work per thread, a lane costing LANE_COST of a serial pose."""
        import numba

        if self.kernel != "auto":
            return self.kernel
        threads = numba.get_num_threads()
        groups = -(-batch // self._lanes.LANES)
        lane_work = -(-groups // threads) * self._lanes.LANES * self._lanes.LANE_COST
        return "lanes" if lane_work < -(-batch // threads) else "serial"

    def _run(self, kernel, x, v, kinematics, damping):
        k, s, dt = kinematics, self.model.settings, self.model.dt
        kin = (k["pins"], k["capsules"], k["box_centers"], k["box_rot"])
        if kernel == "lanes":
            kin = tuple(self._lanes.to_lanes(a, 1) for a in kin)
        run = self._lanes.frame if kernel == "lanes" else self._serial
        run(x, v, *self._args, *kin, dt, max(0.0, 1.0 - damping * dt), self._gravity,
            s.iterations, s.thickness, s.friction)

    def frame(self, x, v, kinematics, damping):
        if self.kernel_for(len(x)) == "serial":
            return self._run("serial", x, v, kinematics, damping)
        xl, vl = self._lanes.to_lanes(x, 0), self._lanes.to_lanes(v, 0)
        self._run("lanes", xl, vl, kinematics, damping)
        x[...] = self._lanes.from_lanes(xl, 0, len(x))
        v[...] = self._lanes.from_lanes(vl, 0, len(v))

    def begin(self, x, v):
        self._state = (x, v)
        self._kernel = self.kernel_for(len(x))
        lanes = self._kernel == "lanes"
        self._work = (self._lanes.to_lanes(x, 0), self._lanes.to_lanes(v, 0)) if lanes else self._state

    def step(self, kinematics, damping):
        self._run(self._kernel, *self._work, kinematics, damping)

    def positions(self):
        if self._kernel == "serial":
            return self._state[0].copy()
        return self._lanes.from_lanes(self._work[0], 0, len(self._state[0]))

    def end(self):
        x, v = self._state
        if self._kernel == "lanes":
            x[...] = self._lanes.from_lanes(self._work[0], 0, len(x))
            v[...] = self._lanes.from_lanes(self._work[1], 0, len(v))
        del self._work
        return x, v


#: Runtime options (``options`` of :meth:`NumbaBackend.runtime`) and their meaning.
OPTIONS = {
    "threads": "numba threads the stages run on (default: numba's setting, NUMBA_NUM_THREADS); results "
               "do not depend on it",
    "serial": "'auto' (default): where every kernel's work is small (SERIAL_BELOW_FLOPS) all run on the "
              "calling thread, without waking the pool; else only the tiny ones (SERIAL_BELOW_FLOPS_WOKEN) do; "
              "true: every kernel there; false: every kernel parallel; or a list of kernel names; results do "
              "not depend on it",
    "inference_block": "players per inference block, whose activations share one pass over the network "
                       "weights (default: up to 16, a multiple of the thread count of blocks); given, "
                       "inference runs this block kernel, not lanes; results do not depend on it",
    "lanes": "'auto' (default): inference and the deform take blocks of 16 players as SIMD lanes "
             "(numba_runtime.inference_lanes, deform_lanes) where their kernels are parallel and they have "
             "16 players or more; true / false: always / never where parallel; or a list of those stages "
             "('inference', 'deform'); results do not depend on it",
}


# The one-call frame's kernels, in its order (numba_runtime.frame_serial), and all of them.
FRAME_KERNELS = ("inference", "pca_decode", "skin_normals", "select", "unpack")
KERNELS = (*FRAME_KERNELS, "dynamics")
KERNEL_STAGE = {"inference": "inference", "pca_decode": "deform", "skin_normals": "deform", "select": "select",
                "unpack": "unpack", "dynamics": DYNAMICS}


def layout_kernels(layout) -> list[str]:
    """The kernels of the stages ``layout`` runs (before lanes replace any)."""
    return [k for k in KERNELS if layout.runs(KERNEL_STAGE[k])]


def kernel_flops(model, layout, name: str) -> float:
    """Arithmetic of one call of a kernel over the players it runs on (the size that picks
    serial or parallel; roughly the roofline's counts)."""
    n, n_faces = len(model.rest), len(model.faces)
    per_player = {
        "inference": 2.0 * sum(w.size for w in model.net_weights),
        "pca_decode": 2.0 * model.pca_basis.size,
        "skin_normals": 141.0 * n + 30.0 * n_faces,
        "select": 3.0 * model.db_keys.size,
        "unpack": 3.0 * 2 * model.map_shape[0] * model.map_shape[1],
        "dynamics": 2.0 * model.dynamics.parameter_count() if getattr(model, "dynamics", None) else 0.0,
    }[name]
    players = {"inference": layout.players, "pca_decode": layout.mesh, "skin_normals": layout.mesh,
               "select": layout.normals, "unpack": layout.normals, "dynamics": layout.dynamic}[name]
    return per_player * players


def serial_kernels(model, layout, serial, below_flops: float, below_flops_woken: float = 0.0) -> list[str]:
    """The kernels option ``serial`` puts on the calling thread: 'auto', true (all), false
    (none), or a list of kernel names.

    'auto': where every kernel is under ``below_flops``, all of them (the frame never wakes
    the pool); else the frame wakes the pool for its big kernels anyway, and only those
    under ``below_flops_woken`` stay serial (a woken pool's region costs ~1.5 us, not the
    50-80 us of a wake-up)."""
    used = layout_kernels(layout)
    if serial == "auto":
        flops = {k: kernel_flops(model, layout, k) for k in used}
        if all(f < below_flops for f in flops.values()):
            return used
        return [k for k, f in flops.items() if f < below_flops_woken]
    if serial is True or serial is False:
        return used if serial else []
    if isinstance(serial, (list, tuple)) and set(serial) <= set(KERNELS):
        return list(serial)
    raise SwishbenchError(f"numba runtime: option serial must be 'auto', true, false or a list of kernels "
                          f"({', '.join(KERNELS)}), got {serial!r}")


def decode_split(cols: int, players: int, n_threads: int, max_tile: int, lanes: int = 16) -> tuple[int, int]:
    """pca_decode's tasks: (tile of columns, player chunks) for ``n_threads``.

    Tiles of at most ``max_tile`` columns (the basis tile stays in cache over a task's
    players), of equal width (a multiple of ``lanes``), and a number of tasks (tiles x
    player chunks) that is a multiple of the thread count, so no thread waits on another's
    extra task: with 2 threads and 3075 columns, 1024-column tiles made 4 tasks, the last of
    3 columns, and one thread did twice the work (decode 2.85 against 1.75 us per player at
    93 players on the dev VM). A player's offsets do not depend on the split.
    """
    n_tiles = -(-cols // max_tile)
    chunks = max(1, min(players, -(-n_threads // n_tiles)))
    tasks = -(-(n_tiles * chunks) // n_threads) * n_threads
    n_tiles = max(n_tiles, -(-tasks // chunks))
    tile = min(cols, -(-(-(-cols // n_tiles)) // lanes) * lanes)
    return tile, chunks


LANES_KERNELS = {"inference": "inference", "deform": "skin_normals"}  # stage -> kernel whose serial choice it follows


def lanes_stages(lanes, serial, layout, width: int) -> frozenset[str]:
    """Option lanes: the stages that run their players as SIMD lanes of ``width``
    (numba_runtime.inference_lanes, deform_lanes), given the kernels that run serially and
    the layout's players. lanes: 'auto' (stages with a full block of players), true, false,
    or a list of the stages that take lanes."""
    stages = set(LANES_KERNELS)
    if isinstance(lanes, (list, tuple)):
        if not set(lanes) <= stages:
            raise SwishbenchError(f"numba runtime: option lanes lists stages of {sorted(stages)} only, got {lanes!r}")
        wanted = set(lanes)
    elif lanes in ("auto", True, False):
        # auto: from one full block. Deform per player on 2 dev-VM threads, per-player kernels
        # -> lanes: 8 players 16.2 -> 16.4 us, 16 (one block, one thread busy) 13.3 -> 9.8, 19
        # 9.2 -> 8.3, 24 12.6 -> 7.2, 32 16.4 -> 7.3, 93 9.2 -> 5.2
        size = {"inference": layout.players, "deform": layout.mesh}
        wanted = set() if lanes is False else {s for s in stages if lanes is True or size[s] >= width}
    else:
        raise SwishbenchError(f"numba runtime: option lanes must be 'auto', true, false or a list of stages "
                              f"({', '.join(sorted(stages))}), got {lanes!r}")
    return frozenset(s for s in wanted if LANES_KERNELS[s] not in serial)


def lane_chunks(players: int, n_threads: int, width: int) -> int:
    """Chunks of a lanes kernel's scratch: one a thread, at most one a block of players."""
    return min(-(-players // width), n_threads)


def _in_turn(calls):
    """One call that makes ``calls`` one after the other."""
    def run():
        for call in calls:
            call()

    return run


class NumbaRuntime(HostRuntime):
    """Swish's runtime stages as numba kernels (:mod:`swishbench.kernels.numba_runtime`),
    on host buffers of float64 or float32, parallel over players.

    Compilation (or loading numba's on-disk cache) happens in the constructor: each kernel
    is called once on a one-player dummy problem of the same types, and that time is what
    :meth:`compile_seconds` reports (per kernel in :attr:`compile_times`); the stages then
    run compiled from their first call.

    Options: see :data:`OPTIONS` (unknown keys are an error, as in the torch and warp
    runtimes).

    A subclass may override any stage method (a plugin: plugins/swishbench-subclass-example):
    :meth:`stage_sequence` then hands out the override for that stage (the pre-bound
    kernels for the others) and :meth:`frame` runs those steps in turn, not the one-call
    frame (which would run numba's stage).
    """

    OPTIONS = OPTIONS

    # A kernel doing less than this runs on the calling thread (option serial='auto'): about
    # 100 us of serial work at the ~20 GFLOP/s these kernels reach on one core, less than a
    # parallel region gains where waking the pool costs 50-80 us (2-core VM and a 16-core
    # host, OMP_WAIT_POLICY=PASSIVE; benchmarks/wait_policy.py).
    SERIAL_BELOW_FLOPS = 2e6
    # Once a kernel of the frame is parallel (the pool is woken once a frame anyway), a kernel
    # doing less than this stays serial: ~8 us of serial work, against a woken pool's ~1.5 us
    # region. On the dev VM (Zen 5, 2 threads, frame per player, us; before: every kernel
    # under SERIAL_BELOW_FLOPS serial): 12 players 7.36 -> 6.76, 16 7.81 -> 7.22, 24
    # 6.07 -> 5.27, 32 5.26 -> 4.27 (inference 1.01 -> 0.34 us a player), 48 5.51 -> 5.19.
    SERIAL_BELOW_FLOPS_WOKEN = 2e5
    INFERENCE_BLOCK = 16  # players whose activations share one pass over the weights
    PCA_TILE_BYTES = 4096  # of a basis row per decode task: 1024 float32 or 512 float64 columns

    def __init__(self, backend, model, device, dtype, players, drama=1.0, decay=0.0, options=None, layout=None):
        self.np_dtype = np.dtype(dtype).type
        super().__init__(backend, model, device, dtype, players, drama=drama, decay=decay, options=options,
                         layout=layout)
        from swishbench.kernels import numba_runtime as kernels

        self._k = kernels
        self._normalise = compiled_normaliser()
        m, dt = self.model, self.np_dtype
        threads = self.options.get("threads")
        if threads is not None and not (isinstance(threads, int) and 1 <= threads <= kernels.max_threads()):
            raise SwishbenchError(f"numba runtime: option threads must be an integer in "
                                  f"[1, {kernels.max_threads()}], got {threads!r}")
        self._threads = threads
        serial = set(serial_kernels(m, self.layout, self.options.get("serial", "auto"), self.SERIAL_BELOW_FLOPS,
                                    self.SERIAL_BELOW_FLOPS_WOKEN))
        self._serial = frozenset(serial)
        self._kernels = {name: pair[1] if name in serial else pair[0] for name, pair in kernels.SERIAL.items()}
        self._stage_kernels = dict(self.STAGE_KERNELS)  # inference's and the deform's may take lanes
        self._lanes = lanes_stages(self.options.get("lanes", "auto"), self._serial, self.layout, kernels.LANES)
        n_threads = threads or kernels.thread_count()
        runs = self.layout.runs

        # inference: transposed weights (in, out) in the runtime dtype; features in float64
        widths = [m.net_weights[0].shape[1]] + [w.shape[0] for w in m.net_weights]
        if widths[0] != 12:
            raise SwishbenchError(f"numba runtime: the network must take 12 features, got {widths[0]}")
        self._wts = tuple(self._arena.copy(w.T, dt) for w in m.net_weights)
        self._biases = tuple(self._arena.copy(bias, dt) for bias in m.net_biases)
        self._feat = tuple(self._arena.copy(a, np.float64) for a in
                           (m.feature_min, m.feature_max, m.feature_mean, m.feature_std))
        self._act = kernels.activation_code(m.activation)
        if runs("inference"):
            self._setup_inference(n_threads)
        if runs("deform"):
            self._setup_deform(n_threads)
        if runs("select"):
            self._keys = self._arena.copy(m.db_keys, dt)
        if runs("unpack"):
            self._setup_unpack()
        if runs(DYNAMICS):
            self._setup_dynamics()
        # A small full batch (every kernel serial, every player every stage) runs its frame
        # as one compiled call (numba_runtime.frame_serial): the same kernels, one dispatch.
        # Not for a subclass that overrides a stage method: frame_serial would run numba's
        # stage, not the override; its frame runs stage by stage (Runtime.stage_overrides).
        lay = self.layout
        overrides = self.stage_overrides()
        self._one_call_frame = (self._serial.issuperset(FRAME_KERNELS) and lay.mesh == lay.normals == self.players
                                and set(lay.stages) == set(RUNTIME_STAGES) and not overrides)
        self._frame_args = None
        self.compile_times: dict[str, float] = {}
        self._warm_up()
        b, stages = self.buffers, self.layout.stages
        kernel_calls = self._bind_kernels(
            b.get("rotations"), b.get("weights"), getattr(self, "_scratch", None), getattr(self, "_z", None),
            self.inputs("deform") if "deform" in stages else None, getattr(self, "_offsets_flat", None),
            b.get("offsets"), b.get("positions"), b.get("normals"), getattr(self, "_deform_scratch", None),
            self.inputs("select")[1] if "select" in stages else None, b.get("index"),
            getattr(self, "_textures_rows", None),
            self.dynamics_rows() + (self._dyn_scratch, self._dyn_features) if DYNAMICS in stages else None)
        self._stage_calls = self._stage_callables(kernel_calls)
        if self._one_call_frame:
            self._frame_args = self._k.frame_args(*self._frame_arguments(kernel_calls))
            self._kernel_stage_calls = self._stage_calls  # each kernel with its arguments (tests compare)
            self._stage_calls = self._frame_stage_callables(self._frame_args, self._stage_calls)
        # The timed steps: each stage's pre-bound call, or the subclass's override of its method.
        self._steps = [(s, getattr(self, s) if s in overrides else self._stage_calls[s]) for s in stages]

    def _setup_inference(self, n_threads):
        p, dt = self.players, self.np_dtype
        widths = [self._wts[0].shape[0]] + [w.shape[1] for w in self._wts]
        if self.options.get("inference_block") is None and "inference" in self._lanes:
            # players as SIMD lanes: one (chunks, width, LANES) array per layer boundary
            lanes = self._k.LANES
            chunks = lane_chunks(p, n_threads, lanes)
            self._kernels["inference_lanes"] = self._k.inference_lanes
            self._stage_kernels["inference"] = ("inference_lanes",)
            self._scratch = tuple(self._arena.zeros((chunks, w, lanes), dt) for w in widths)
            self._z = self._arena.zeros((chunks, 12))
            self.allocations.record("inference scratch (per thread)",
                                    sum(a[0].nbytes for a in self._scratch) + self._z[0].nbytes, chunks, "inference")
            return
        block = self.options.get("inference_block")
        if block is None:  # at most INFERENCE_BLOCK players, a multiple of n_threads blocks
            block = -(-p // (n_threads * -(-p // (n_threads * self.INFERENCE_BLOCK))))
        elif not (isinstance(block, int) and block >= 1):
            raise SwishbenchError(f"numba runtime: option inference_block must be an integer >= 1, got {block!r}")
        n_blocks = -(-p // block)
        self._scratch = self._arena.zeros((n_blocks, 2, block, max(widths)), dt)
        self._z = self._arena.zeros((n_blocks, 12))
        self.allocations.record("inference scratch (per block of players)", self._scratch[0].nbytes + self._z[0].nbytes,
                                n_blocks, "inference")

    def _setup_deform(self, n_threads):
        """PCA, skinning and normals in the runtime dtype; the FK in float64."""
        m, dt, track = self.model, self.np_dtype, self.allocations.record
        p = self.layout.mesh
        self._offsets_flat = self.buffers["offsets"].reshape(p, -1)
        self._mean = self._arena.copy(m.pca_mean, dt)
        self._basis = self._arena.copy(m.pca_basis, dt)
        self._rest_t = self._arena.copy(np.asarray(m.rest, dt).T)
        self._skin_t = self._arena.copy(np.asarray(m.skin_weights, dt).T)
        self._heights = self._arena.copy(m.joint_heights, np.float64)
        if self._heights.shape != (5,) or self._skin_t.shape[0] != 5:
            raise SwishbenchError("numba runtime: the rig must be the 5-joint spine chain (pelvis + 4 spine joints)")
        # Unsigned indices: numba wraps a negative signed index around (a branch per
        # access), which keeps the gathers from vectorising; unsigned ones have no such path.
        faces = np.asarray(m.faces, np.uint32)
        self._weld = self._arena.copy(m.weld, np.uint32)
        n, n_ids = len(m.rest), int(self._weld.max()) + 1
        self._faces_t = self._arena.copy(faces.T)  # (3, F): one corner a row
        self._weld_t = self._arena.copy(self._weld[faces].T)  # the corners' weld ids, likewise
        track("mesh faces and their corners' weld ids", self._faces_t.nbytes + self._weld_t.nbytes, 1, "deform")
        track("mesh transposed rest positions and skin weights", self._rest_t.nbytes + self._skin_t.nbytes, 1, "deform")
        self._tile, self._player_chunks = decode_split(self._basis.shape[1], p, n_threads,
                                                       self.PCA_TILE_BYTES // np.dtype(dt).itemsize)
        if "deform" in self._lanes:
            lanes, k = self._k.LANES, self._basis.shape[0]
            self._kernels["deform_lanes"] = self._k.deform_lanes
            self._stage_kernels["deform"] = ("deform_lanes",)
            chunks = lane_chunks(p, n_threads, lanes)
            self._deform_scratch = (self._arena.zeros((chunks, k, lanes), dt), self._arena.zeros((chunks, n, 3, lanes), dt),
                                    self._arena.zeros((chunks, 3, 5, 4, lanes), dt), self._arena.zeros((chunks, 3, n, lanes), dt),
                                    self._arena.zeros((chunks, 3, n_ids, lanes), dt), self._arena.zeros((chunks, 5, 3, 3)),
                                    self._arena.zeros((chunks, 5, 3)))
        else:
            chunks = min(p, n_threads)
            self._deform_scratch = (self._arena.zeros((chunks, 3, n), dt), self._arena.zeros((chunks, 3, n), dt),
                                    self._arena.zeros((chunks, n_ids, 4), dt), self._arena.zeros((chunks, 5, 3, 3)),
                                    self._arena.zeros((chunks, 5, 3)))
        track("deform scratch (per thread)", sum(a[0].nbytes for a in self._deform_scratch), chunks, "deform")

    def _setup_dynamics(self):
        """The recurrent model in the runtime dtype, transposed (in, out); a scratch row set per
        dynamic player."""
        d, dt = self.model.dynamics, self.np_dtype
        self._dyn_wts = tuple(self._arena.copy(w.T, dt) for w in d.net_weights)
        self._dyn_biases = tuple(self._arena.copy(b, dt) for b in d.net_biases)
        self._dyn_skip = (self._arena.copy(d.skip_weight.T, dt), self._arena.copy(d.skip_bias, dt))
        self._dyn_norm = tuple(self._arena.copy(getattr(d, n), np.float64) for n in
                               ("velocity_std", "feature_mean", "feature_std", "feature_min", "feature_max",
                                "velocity_limit"))
        self._dyn_rlim = self._arena.copy(d.residual_limit, dt)
        width = max([d.skip_weight.shape[1], d.components] + [w.shape[0] for w in d.net_weights])
        self._dyn_scratch = self._arena.zeros((self.layout.dynamic, 3, 1, width), dt)
        self._dyn_features = self._arena.zeros((self.layout.dynamic, 12), np.float64)
        self.allocations.record("dynamics scratch (per dynamic player)",
                                self._dyn_scratch[0].nbytes + self._dyn_features[0].nbytes, self.layout.dynamic, DYNAMICS)

    def _setup_unpack(self):
        m, dt = self.model, self.np_dtype
        codes, bh, bw = m.vq_codebook.shape[:3]  # dequantised exactly as the reference, then rounded
        self._decoded = self._arena.copy(ref.dequantize(m.vq_codebook).reshape(codes, bh, 2 * bw), dt)
        self._vq_indices = self._arena.copy(m.vq_indices)
        self._textures_rows = self.buffers["textures"].reshape(self.layout.normals, m.map_shape[0], -1)
        self.allocations.record("VQ codebook, dequantised", self._decoded.nbytes, 1, "unpack")

    # -- kernels with their arguments ------------------------------------------------
    def _threaded(self, run, *kernels):
        if self._threads is None or self._serial.issuperset(kernels):
            return run()
        from numba import get_num_threads, set_num_threads

        before = get_num_threads()
        set_num_threads(self._threads)
        try:
            return run()
        finally:
            set_num_threads(before)

    def _bind_kernels(self, rotations, weights, scratch, z, deform_inputs, offsets_flat, offsets, positions, normals,
                      deform_scratch, select_weights, index, texture_rows, dynamics_inputs=None) -> dict:
        """The kernels of the layout's stages as callables with their arguments bound, on the
        runtime's buffers or (warm-up) on one dummy player's: kernel name -> functools.partial.
        ``deform_inputs``: the (rotations, weights) rows the deform reads; ``select_weights``:
        those select reads; ``dynamics_inputs``: the dynamics stage's (rotations, weights,
        state, scratch, features)."""
        k, stages, calls = self._kernels, self.layout.stages, {}
        if DYNAMICS in stages:
            d = self.model.dynamics
            rot, w, state, scratch_d, features_d = dynamics_inputs
            calls["dynamics"] = functools.partial(
                k["dynamics"], rot, w, state, float(d.fps), float(d.residual_scale), *self._dyn_norm,
                self._dyn_rlim, float(d.teleport_rad), *self._dyn_skip, self._dyn_wts, self._dyn_biases,
                self._k.activation_code(d.activation), scratch_d, features_d)
        if "inference" in stages:
            name = self._stage_kernels["inference"][0]
            calls[name] = functools.partial(
                k[name], rotations, weights, self.drama, *self._feat, self._wts, self._biases, self._act,
                float(self.model.weight_scale), scratch, z)
        if "deform_lanes" in self._stage_kernels.get("deform", ()):
            rot, w = deform_inputs
            calls["deform_lanes"] = functools.partial(
                k["deform_lanes"], rot, w, self._mean, self._basis, offsets, self._rest_t, self._skin_t, self._heights,
                self._faces_t, self._weld_t, self._weld, positions, normals, *deform_scratch)
        elif "deform" in stages:
            rot, w = deform_inputs
            calls["pca_decode"] = functools.partial(k["pca_decode"], w, self._mean, self._basis, offsets_flat,
                                                    self._tile, min(self._player_chunks, len(w)))
            calls["skin_normals"] = functools.partial(
                k["skin_normals"], rot, offsets, self._rest_t, self._skin_t, self._heights, self._faces_t,
                self._weld_t, self._weld, positions, normals, *deform_scratch)
        if "select" in stages:
            calls["select"] = functools.partial(k["select"], select_weights, self._keys, index)
        if "unpack" in stages:
            calls["unpack"] = functools.partial(k["unpack"], index, self._decoded, self._vq_indices, self.decay,
                                                texture_rows)
        return calls

    def _stage_callables(self, kernel_calls: dict) -> dict:
        """Each stage of the layout as one call of its bound kernels (at one player a stage is
        ~2 us of work, and gathering its ~15 arguments anew each call cost ~0.7 us more on the
        dev VM), unpack's index checked, in the pool size of option threads."""
        calls = {}
        for stage in self.layout.stages:
            kernels = [kernel_calls[name] for name in self._stage_kernels[stage]]
            if stage == "unpack":
                call = self._checked_unpack(kernels[0])
            elif len(kernels) == 1:
                call = kernels[0]
            else:
                call = _in_turn(kernels)
            if not (self._threads is None or self._serial.issuperset(self._stage_kernels[stage])):
                call = functools.partial(self._threaded, call, *self._stage_kernels[stage])
            calls[stage] = call
        return calls

    # Stages whose one-call batch is called through stage_serial: dispatching the FrameArgs
    # costs ~0.8 us a call on the dev VM (Zen 5), against ~0.08 us an array argument, so it
    # pays for inference (13 arguments: 2.57 -> 2.36 us at one player) and deform (15:
    # 11.8 -> 11.3), not for select (3: 0.48 -> 0.83) or unpack (5: 1.34 -> 1.62).
    STRUCT_STAGES = ("inference", "deform")

    def _frame_stage_callables(self, frame_args, kernel_stage_calls: dict) -> dict:
        """The one-call frame's batch, stage by stage: STRUCT_STAGES as
        numba_runtime.stage_serial on its FrameArgs (one argument to dispatch), the others
        as their kernels with their arguments."""
        k = self._k
        calls = dict(kernel_stage_calls)
        for stage in self.STRUCT_STAGES:
            calls[stage] = functools.partial(k.stage_serial, frame_args, k.FRAME_STAGES.index(stage))
        return calls

    def _checked_unpack(self, unpack):
        def run():
            self._check_unpack(unpack(), unpack.args[0])

        return run

    def _check_unpack(self, bad: int, index) -> None:
        if bad >= 0:
            raise SwishbenchError(f"unpack: player {bad}: map index {index[bad]} is outside the database "
                                  f"[0, {len(self._vq_indices) - 1}]")

    def _frame_arguments(self, kernel_calls: dict) -> tuple:
        """frame_serial's inputs (numba_runtime.FRAME_FIELDS, for frame_args): the bound
        kernels' arguments in stage order, each after the first without its leading array
        (the rotations or weights or index the previous one took)."""
        first, *rest = FRAME_KERNELS  # stage order
        args = kernel_calls[first].args + sum((kernel_calls[name].args[1:] for name in rest), ())
        assert len(args) == len(self._k.FRAME_FIELDS), "frame_serial's fields and the kernels' arguments differ"
        return args

    def frame(self):
        if self._frame_args is None:
            return super().frame()
        self._check_unpack(self._k.frame_serial(self._frame_args), self.buffers["index"])

    def _warm_up(self):
        """Compile (or load from numba's cache) each kernel: one call on one dummy player."""
        m, dt = self.model, self.np_dtype
        rot = np.zeros((1, 4, 4), dt)
        rot[:, :, 0] = 1.0
        weights = np.zeros((1, m.components), dt)
        offsets = np.zeros((1, len(m.rest), 3), dt)
        textures = np.zeros((1,) + tuple(m.map_shape) + (2,), dt)
        scratch = getattr(self, "_scratch", None)
        if isinstance(scratch, tuple):  # inference_lanes: one array per layer boundary
            scratch = tuple(a[:1] for a in scratch)
        elif scratch is not None:
            scratch = np.zeros((1,) + scratch.shape[1:], dt)
        deform_scratch = tuple(a[:1] for a in self._deform_scratch) if hasattr(self, "_deform_scratch") else None
        kernel_calls = self._bind_kernels(rot, weights, scratch, np.zeros((1, 12)), (rot, weights),
                                          offsets.reshape(1, -1), offsets, np.zeros_like(offsets),
                                          np.zeros_like(offsets), deform_scratch, weights, np.zeros(1, np.int64),
                                          textures.reshape(1, textures.shape[1], -1),
                                          self._dummy_dynamics(rot, weights))
        for stage, call in self._stage_callables(kernel_calls).items():
            t0 = time.perf_counter()
            call()
            self.compile_times[stage] = time.perf_counter() - t0
        if self._one_call_frame:  # frame_serial and stage_serial, reported as the frame's
            t0 = time.perf_counter()
            dummy = self._k.frame_args(*self._frame_arguments(kernel_calls))
            self._k.frame_serial(dummy)
            self._k.stage_serial(dummy, 0)
            self.compile_times["frame"] = time.perf_counter() - t0

    def _dummy_dynamics(self, rot, weights):
        """The dynamics stage's inputs for one dummy player (warm-up), or None."""
        if not self.layout.runs(DYNAMICS):
            return None
        from swishbench.kernels.numpy_dynamics import state_width

        return (rot, weights, np.zeros((1, state_width(self.model.components)), self.np_dtype),
                self._dyn_scratch[:1].copy(), self._dyn_features[:1].copy())

    def set_rotations(self, rotations):
        # The common case (float64, this runtime's shape, every quaternion near unit, w != 0)
        # checked straight into the rotations buffer in one compiled call (the kernel of
        # Runtime.checked_rotations, called here directly: this is the whole upload of a CPU
        # frame, and the gate saw the extra call layer cost 9 % of it); anything else
        # through the reference's validation.
        buf = self.buffers.get("rotations")
        if (buf is not None and isinstance(rotations, np.ndarray) and rotations.dtype == np.float64
                and rotations.shape == buf.shape and self._normalise(rotations, buf, *ref.UNIT_NORM2)):
            return
        super().set_rotations(rotations)

    def compile_seconds(self) -> float:
        return float(sum(self.compile_times.values()))

    STAGE_KERNELS = {"inference": ("inference",), "deform": ("pca_decode", "skin_normals"), "select": ("select",),
                     "unpack": ("unpack",), DYNAMICS: ("dynamics",)}

    def stage_kernels(self, stage) -> tuple[str, ...]:
        """The kernels a stage runs, in order (the deform: pca_decode and skin_normals, or
        deform_lanes; see option lanes)."""
        return self._stage_kernels[stage]

    def serial_kernels(self) -> list[str]:
        """The kernels this runtime runs on the calling thread (see option serial)."""
        return [k for k in self._kernels if k in self._serial]

    def launches(self, stage):
        """Parallel regions (prange kernels not run serially) a stage runs: each wakes the pool
        (None for a stage a subclass overrides: what it runs is its own)."""
        if not self.layout.runs(stage) or stage not in self.STAGE_KERNELS or stage in self.stage_overrides():
            return None
        serial = self._serial
        return sum(k not in serial for k in self._stage_kernels[stage])

    def compute_precision(self):
        dt = self.dtype
        out = {s: dt for s in self.layout.stages}
        if "deform" in out and dt != "float64":  # see numba_runtime.skin_normals: the FK in float64
            out["deform"] = f"{dt} PCA decode, skinning, normals; float64 FK"
        if "inference" in out and dt != "float64":
            out["inference"] = f"{dt} network; float64 features"
        if DYNAMICS in out and dt != "float64":
            out[DYNAMICS] = f"{dt} network; float64 features and velocities"
        return out

    # -- stages (the stage methods: Runtime's defaults, which call _run) -----------------
    def _run(self, stage):
        call = self._stage_calls.get(stage)
        if call is None:  # not in this layout: the buffer it would write is missing
            raise self.missing_buffer({"inference": "weights", "deform": "positions", "select": "index",
                                       "unpack": "textures", DYNAMICS: "state"}[stage])
        call()

    def stage_sequence(self):
        return list(self._steps)


class NumbaBackend(Backend):
    name = "numba"
    dtypes = ("float64", "float32")
    notes = ("compiled CPU kernels, parallel over players, cached; float32/float64 (numba has no float16 "
             "on CPU); options: " + ", ".join(OPTIONS))
    runtime_class = NumbaRuntime

    @classmethod
    def framework_version(cls) -> str:
        import numba

        return numba.__version__

    def cloth_solver(self, model, device="cpu"):
        self.require("cloth_step", device)
        return NumbaClothSolver(model)

    def prepare(self, model, device="cpu", dtype="float32", players=1, drama=1.0, decay=0.0, options=None,
                layout=None):
        """Compile the kernels a runtime of these arguments picks, on a one-player runtime
        that picks the same (serial or parallel) kernels; numba keeps them for the real one."""
        from swishbench.backends.base import Layout

        self.require("inference", device, dtype)
        lay = layout or Layout.full(players)
        opts = dict(options or {})
        # The backend's own runtime class: a subclass's runtime (a plugin) may take options
        # of its own, which numba's would refuse.
        cls = self.runtime_class
        opts["serial"] = serial_kernels(model, lay, opts.get("serial", "auto"), cls.SERIAL_BELOW_FLOPS,
                                        cls.SERIAL_BELOW_FLOPS_WOKEN)
        from swishbench.kernels.numba_runtime import LANES

        opts["lanes"] = sorted(lanes_stages(opts.get("lanes", "auto"), opts["serial"], lay, LANES))
        mesh = int(lay.mesh > 0)
        small = Layout(1, mesh, int(lay.normals > 0), dynamic=int(lay.dynamic > 0 and mesh))
        return cls(self, model, device, dtype, 1, drama=drama, decay=decay, options=opts,
                   layout=small).compile_seconds()
