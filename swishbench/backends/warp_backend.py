"""NVIDIA Warp: Swish's runtime stages and the XPBD cloth step as Warp kernels, on the
CPU device or CUDA.

Warp is imported only when the backend is used (kernels live in
:mod:`swishbench.kernels.warp_runtime` and :mod:`swishbench.kernels.warp_xpbd`, which
only this module imports). A runtime allocates every buffer as a persistent
``wp.array`` in its constructor and launches pre-recorded kernel commands in its stage
methods; on CUDA it also captures the whole frame in a CUDA graph (option
``cuda_graph``); on both devices the dense layers and the PCA decode run as tiled
GEMMs (option ``tiles``: ``wp.tile_matmul`` over blocks of players).
"""

from __future__ import annotations

import importlib
import threading
import time
import warnings

import numpy as np

from swishbench.backends.base import (
    DYNAMICS,
    Backend,
    ClothSolver,
    Runtime,
    Timer,
    buffer_dtype,
    buffer_shapes,
    gpu_flush_bytes,
)
from swishbench.errors import SwishbenchError

RUNTIME_OPTIONS = ("cuda_graph", "tiles", "fused", "fork", "upload_in_graph")
# upload_in_graph: pinned slots on the shared ring, one captured frame graph each (a set of
# buffers sent); the host may run GRAPH_UPLOAD_SLOTS - EVENT_GROUP frames ahead of the device
# before it waits for a slot (a held harness sample issues far fewer).
GRAPH_UPLOAD_SLOTS = 32
UPLOADED = ("rotations", "weights", "index")  # host -> device every frame: poses, and transfers between placements


_WARP_INIT = threading.Lock()  # a bake loads its solver on a thread beside the main one


def _warp():
    """Import and initialise warp quietly (once, whichever thread asks first)."""
    import warp as wp

    if not getattr(_warp, "ready", False):
        with _WARP_INIT:
            if not getattr(_warp, "ready", False):
                wp.config.quiet = True  # Warp < 1.10
                if hasattr(wp, "LOG_WARNING"):
                    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
                wp.init()
                _warp.ready = True
    return wp


def _load(wp, module, device, block_dim=None) -> float:
    """Load (compile if not cached) a Warp module on ``device``; seconds it took."""
    t0 = time.perf_counter()
    wp.load_module(module, device=device, block_dim=block_dim)
    return time.perf_counter() - t0


def _spin_kernel(wp):
    """A one-thread device busy-wait of ``n`` dependent multiply-adds (the timer's hold)."""
    if not hasattr(_spin_kernel, "kernel"):
        @wp.kernel(enable_backward=False, module="unique")
        def spin(n: int, sink: wp.array(dtype=wp.float32)):
            acc = sink[0]
            for _i in range(n):
                acc = acc * wp.float32(0.9999) + wp.float32(1.0)
            sink[0] = acc

        _spin_kernel.kernel = spin
    return _spin_kernel.kernel


CU_DEVICE_ATTRIBUTE_L2_CACHE_SIZE = 38  # cuda.h's CUdevice_attribute (numba.cuda.cudadrv.enums has it too)


def cuda_l2_bytes(ordinal: int) -> int | None:
    """The L2 cache size [bytes] of CUDA device ``ordinal``, from the CUDA driver (warp's
    Device does not report it); None where the driver cannot be asked."""
    import ctypes
    import sys

    try:
        cuda = ctypes.CDLL("nvcuda.dll" if sys.platform == "win32" else "libcuda.so.1")
        dev, value = ctypes.c_int(), ctypes.c_int()
        if (cuda.cuInit(0) != 0 or cuda.cuDeviceGet(ctypes.byref(dev), int(ordinal)) != 0
                or cuda.cuDeviceGetAttribute(ctypes.byref(value), CU_DEVICE_ATTRIBUTE_L2_CACHE_SIZE, dev) != 0):
            return None
    except (OSError, AttributeError):  # no driver library, or one without these entry points
        return None
    return value.value or None


class WarpCudaEventTimer(Timer):
    """warp's CUDA timer: device time between two ``wp.Event`` recorded on the runtime's
    stream [s].

    ``hold`` launches a calibrated one-thread spin kernel so the start event fires while
    the GPU is busy; ``flush`` zeroes a buffer of
    :func:`~swishbench.backends.base.gpu_flush_bytes` (four times the device's L2, read
    from the CUDA driver: :func:`cuda_l2_bytes`) before a cold-cache sample."""

    kind = "events"
    min_sample_s = 2e-4  # amortise the event pair's own cost over >= 200 us of device work
    _iters_per_s: dict = {}
    _state: dict = {}  # per device: spin sink and flush buffer

    def __init__(self, wp, device):
        super().__init__(lambda: wp.synchronize_device(device))
        self._wp, self._device, self._stream = wp, device, wp.get_stream(device)
        self._begin = wp.Event(device, enable_timing=True)
        self._end = wp.Event(device, enable_timing=True)

    def start(self) -> None:
        self._stream.record_event(self._begin)

    def end(self) -> None:
        self._stream.record_event(self._end)

    def elapsed(self) -> float:
        return self._wp.get_event_elapsed_time(self._begin, self._end, synchronize=True) / 1000.0

    def _device_state(self):
        key = str(self._device)
        if key not in self._state:
            wp = self._wp
            flush_bytes = gpu_flush_bytes(cuda_l2_bytes(self._device.ordinal))
            self._state[key] = {"sink": wp.ones(1, dtype=wp.float32, device=self._device),
                                "flush": wp.empty(flush_bytes // 4, dtype=wp.float32, device=self._device)}
        return self._state[key]

    def hold(self, seconds: float) -> None:
        wp, key, sink = self._wp, str(self._device), self._device_state()["sink"]
        kernel = _spin_kernel(wp)
        if key not in self._iters_per_s:
            n = 200_000
            wp.launch(kernel, dim=1, inputs=[10, sink], device=self._device)  # load the module
            wp.synchronize_device(self._device)
            self.start()
            wp.launch(kernel, dim=1, inputs=[n, sink], device=self._device)
            self.end()
            self._iters_per_s[key] = n / max(self.elapsed(), 1e-9)
        wp.launch(kernel, dim=1, inputs=[max(1, int(seconds * self._iters_per_s[key])), sink], device=self._device)

    def flush(self) -> None:
        self._device_state()["flush"].zero_()


class SlotRing:
    """Which slot of a ring of pinned host buffers is free: slots in order, in groups of
    ``group``. Entering a group records an event after the work queued so far (the
    previous group's copies) and waits for the event recorded when this group was last
    left, so a frame pays an event record and wait once a group (each ~1 us of the issuing
    thread on the H200 host), not every frame. A group none of whose slots was copied
    (staged, never sent) needs neither. One ring can serve several buffers' slots (the
    frame graphs' uploads: every buffer a frame sends sits at the frame's slot)."""

    def __init__(self, wp, device, n: int, group: int):
        if group < 1 or n < 2 * group or n % group:
            raise ValueError(f"slot ring: {n} slots must be a whole number (>= 2) of groups of {group}")
        self.wp, self.device, self.n, self.group = wp, device, n, group
        groups = n // group
        self.events = [None] * groups  # an event a group
        self.sent = [False] * groups  # a copy from one of the group's slots queued since it was entered
        self.marked = [False] * groups  # the group's event marks copies not yet waited for
        self.next = 0

    def claim(self) -> int:
        """The next slot, free to fill."""
        i = self.next
        self.next = (i + 1) % self.n
        if i % self.group == 0:  # entering group g: mark the previous group's copies, wait for g's
            g = i // self.group
            prev = (g - 1) % len(self.events)
            if self.sent[prev]:
                if self.events[prev] is None:
                    self.events[prev] = self.wp.Event(self.device)
                self.device.stream.record_event(self.events[prev])
                self.sent[prev], self.marked[prev] = False, True
            if self.marked[g]:
                self.wp.synchronize_event(self.events[g])
                self.marked[g] = False
        return i

    def sent_slot(self, i: int) -> None:
        """A copy from slot i was queued (a copy call, or a graph that copies it)."""
        self.sent[i // self.group] = True


class PinnedUpload:
    """Host -> device copies of one warp array through a ring of pinned host arrays
    (:class:`SlotRing`: its own, or one shared with other buffers); on the CPU device the
    host casts straight into the array's memory."""

    # An own ring (a buffer copied apart): enough slots that a timed batch of back-to-back
    # frames never waits for one (up to 64, within 4 MiB of pinned memory per buffer;
    # the host may run the slots less a group ahead of the device).
    MAX_SLOTS, RING_BYTES = 64, 4 << 20
    EVENT_GROUP = 8  # slots a ring event covers (a ring holds a whole number of groups)

    def __init__(self, wp, target, raw: bool = True, ring: SlotRing | None = None):
        self.wp, self.target = wp, target
        self.cuda = target.device.is_cuda
        if ring is None and self.cuda:
            n = max(2, min(self.MAX_SLOTS, self.RING_BYTES // max(1, target.capacity)))
            group = min(self.EVENT_GROUP, n // 2)
            ring = SlotRing(wp, target.device, n - n % group, group)
        self.ring = ring
        self.slots = ([wp.empty(target.shape, dtype=target.dtype, device="cpu", pinned=True)
                       for _ in range(ring.n)] if self.cuda else [])
        self.views = [a.numpy() for a in self.slots]
        self.direct = None if self.cuda else target.numpy()
        # wp.copy checks shapes, devices, strides and capture state on every call (generic
        # work, the same every frame here); a ring slot and the target are fixed, contiguous
        # and of one size, so the copy can go straight to warp's native memcpy once they
        # were checked here (falls back to wp.copy where this warp has no such entry).
        self.memcpy_h2d = _native_h2d(wp) if (self.cuda and raw) else None
        self.nbytes_copy = target.capacity

    def __call__(self, host) -> None:
        if self.direct is not None:
            np.copyto(self.direct, host, casting="unsafe")
            return
        i = self.ring.claim()
        np.copyto(self.views[i], host, casting="unsafe")
        self.copy(i)

    def copy(self, i: int) -> None:
        """Queue slot i's copy into the target on the current stream (recorded into a graph
        while capturing)."""
        device = self.target.device
        stream = device.stream
        if self.memcpy_h2d is None or stream.is_capturing:
            self.wp.copy(self.target, self.slots[i])
        elif not self.memcpy_h2d(device.context, self.target.ptr, self.slots[i].ptr, self.nbytes_copy,
                                 stream.cuda_stream):
            raise RuntimeError(f"warp runtime: host-to-device copy of {self.nbytes_copy} bytes failed on {device}")
        if not stream.is_capturing:
            self.ring.sent_slot(i)

    @property
    def nbytes(self) -> int:
        return sum(a.capacity for a in self.slots)


def _native_h2d(wp):
    """warp's native asynchronous host-to-device memcpy (context, dst, src, bytes, stream) ->
    bool, what wp.copy calls after its checks; None where this warp version names it otherwise."""
    for where in ("_src.context", "context"):
        try:
            runtime = importlib.import_module(f"warp.{where}").runtime
        except (ImportError, AttributeError):
            continue
        core = getattr(runtime, "core", None)
        for name in ("wp_memcpy_h2d", "memcpy_h2d"):
            if hasattr(core, name):
                return getattr(core, name)
    return None


def _free_memory(device) -> int | None:
    """The device's free memory [bytes] (cudaMemGetInfo), if warp reports it."""
    value = getattr(device, "free_memory", None)
    return int(value) if isinstance(value, (int, float)) else None


# ----------------------------------------------------------------------------- runtime
class WarpRuntime(Runtime):
    """Swish's four stages as Warp kernels over persistent device buffers.

    Buffers hold the runtime dtype (float16 buffers compute in float32); mesh constants
    stay in compute precision. Options:

    - ``cuda_graph`` (default True; CUDA only): :meth:`frame` runs eagerly on its first
      call (the warm-up), captures its launches in a CUDA graph, and replays it after.
    - ``tiles`` (default True): the dense layers and the PCA decode run as tiled GEMMs
      (``wp.tile_matmul`` over blocks of TILE_M players). False runs one thread per
      output element. Tiles also pay on Warp's CPU device, where the tile GEMM's fixed
      loop sizes compile to vectorised code (PCA decode of the 4k mesh at 93 players:
      about 66 ms per element vs 5 ms tiled, one core).
    - ``fused`` (default False): the fused launch plan (kernels/warp_fused.py).
    - ``fork`` (default False; fused, CUDA only): the fused frame as its dependency graph
      on two streams (deform beside select + unpack, both after inference), so that the
      captured graph runs them concurrently; elsewhere the frame runs in order.
    - ``upload_in_graph`` (default True; with a CUDA graph): once the frame graph exists
      (after the first :meth:`frame`), the host-to-device copies of a frame (the
      rotations; a placement's transfers: weights, index) are the frame graph's first
      nodes, one graph per slot of a shared pinned ring (GRAPH_UPLOAD_SLOTS) and set of
      buffers sent, so that a frame issues one graph launch and no copy call:
      ``set_rotations`` and ``upload`` only stage on the host, and :meth:`frame` copies and
      runs them. Anything else that needs them on the device (a stage alone, a read, a
      write, synchronize, :meth:`send_staged`) copies what is staged first. The harness's
      upload row then times the host's part (check and cast); the copy is in the frame.
    """

    OPTIONS = RUNTIME_OPTIONS

    def __init__(self, backend, model, device="cpu", dtype="float32", players=1, drama=1.0, decay=0.0,
                 options=None, layout=None):
        super().__init__(backend, model, device, dtype, players, drama, decay, options, layout)
        wp = _warp()
        from swishbench.kernels import warp_runtime as kr

        if model.activation not in kr.ACTIVATIONS or model.activation == "linear":
            raise ValueError(f"unknown activation '{model.activation}'; choose elu, relu, gelu, tanh or silu")
        if self.layout.runs("inference"):  # hidden activations compute in C; the weights are stored in S
            from swishbench.backends.precision import check_range

            check_range(model, dtype, f"warp {device} {dtype} runtime", hidden=False)
        self._wp, self._kr = wp, kr
        self._dev = wp.get_device(device)
        self.cuda_graph = bool(self.options.get("cuda_graph", True)) and self._dev.is_cuda
        self.tiles = bool(self.options.get("tiles", True))
        self.fused = bool(self.options.get("fused", False))
        if self.options.get("fork") and not self.fused:
            raise SwishbenchError("warp runtime: option fork needs fused = true (it forks the fused plan's frame)")
        self._side = wp.Stream(self._dev) if self.options.get("fork") and self._dev.is_cuda else None
        self._k = kr.runtime_kernels(dtype)
        self._compile = 0.0
        self._graph = None
        self.upload_in_graph = bool(self.options.get("upload_in_graph", True)) and self.cuda_graph
        self._slot_graphs: dict = {}  # upload_in_graph: buffers sent (frozenset) -> the frame graph of each slot
        self._frame_slot, self._staged = None, set()  # upload_in_graph: this frame's slot, buffers staged there

        self.buffers = self._allocate_buffers()
        self._frame_plan = None  # fused: the frame's launches (select and unpack merged)
        self._steps = self._init_fused() if self.fused else self._init_launches()
        self._stage_graphs: dict = {}
        self._uploads = self._init_uploads()
        self._overrides = self.stage_overrides()  # once: the frame asks every call
        self._run_stage = self._stage_runner()  # a subclass's stage override, where it has one

    def _allocate_buffers(self) -> dict:
        """The per-player buffers (the contract's names) that the layout needs, recorded."""
        wp, m = self._wp, self.model
        shapes = buffer_shapes(len(m.rest), m.map_shape, m.components)
        storage = {"int": wp.int32, self.dtype: self._k.S, "float32": wp.float32}  # backends.base.buffer_dtype
        buffers = {name: wp.zeros((p,) + shapes[name], dtype=storage[buffer_dtype(name, self.dtype, self.decay)],
                                  device=self._dev)
                   for name, p in self.layout.buffers().items()}
        for key, arr in buffers.items():
            self.allocations.record_per_player(key, arr.capacity, arr.shape[0])
        return buffers

    def _init_uploads(self) -> dict:
        """Host -> device copies through pinned staging: rotations every frame, and the
        buffers a transfer between placements writes (weights, index)."""
        # upload_in_graph: one ring for all of them, so that a frame's buffers share its slot.
        self._ring = SlotRing(self._wp, self._dev, GRAPH_UPLOAD_SLOTS, PinnedUpload.EVENT_GROUP) \
            if self.upload_in_graph else None
        uploads = {name: PinnedUpload(self._wp, arr, ring=self._ring)
                   for name, arr in self.buffers.items() if name in UPLOADED}
        staging = sum(u.nbytes for u in uploads.values())
        if staging:
            self.allocations.record("pinned host staging (rotations, transfers)", staging)
        return uploads

    def _init_launches(self):
        """Upload the model's constants, allocate the stages' scratch, compile, and record
        the launches of every stage (the 13-launch plan: kernels/warp_runtime.py)."""
        wp, k, kr, m, lay, dev = self._wp, self._k, self._kr, self.model, self.layout, self._dev
        S, C = k.S, k.C

        def const(a, dt=S):
            return wp.array(np.ascontiguousarray(a), dtype=dt, device=dev)

        # -- model constants, uploaded once ------------------------------------------
        feat = {f"feature_{name}": const(getattr(m, f"feature_{name}"), C) for name in ("min", "max", "mean", "std")}
        self._wt = [const(W.T) for W in m.net_weights]  # (in, out): coalesced over outputs
        self._bias = [const(bias) for bias in m.net_biases]
        basis, mean, keys = const(m.pca_basis), const(m.pca_mean), const(m.db_keys)
        codebook = wp.array(np.ascontiguousarray(m.vq_codebook, dtype=np.uint8), dtype=wp.uint8, device=dev)
        codes = np.ascontiguousarray(m.vq_indices)
        code_bytes = codes.dtype.itemsize
        if code_bytes not in (1, 2):
            raise SwishbenchError(f"warp runtime: VQ indices must be uint8 or uint16, got {codes.dtype}")
        codes_raw = wp.array(codes.astype(codes.dtype.newbyteorder("<")).view(np.uint8).ravel(),
                             dtype=wp.uint8, device=dev)
        weld = np.asarray(m.weld, dtype=np.int32)
        mesh = {
            "rest": const(m.rest, C), "skin_weights": const(m.skin_weights, C),
            "heights": const(m.joint_heights, C), "faces": const(m.faces, wp.int32), "weld": const(weld, wp.int32),
        }
        sizes = {"db": codebook.capacity + codes_raw.capacity, "keys": keys.capacity,
                 "basis": basis.capacity + mean.capacity,
                 "mlp": sum(a.capacity for a in self._wt + self._bias + list(feat.values())),
                 "mesh": sum(a.capacity for a in mesh.values())}
        for key, size in sizes.items():
            if key in lay.constants():
                self.allocations.record(key, size)
        self._const = dict(feat, basis=basis, pca_mean=mean, keys=keys, codebook=codebook, codes=codes_raw, **mesh)

        # -- scratch, per stage for the players it works on -----------------------------
        self._scratch, per_player = {}, self.allocations.record_per_player
        if lay.runs("inference"):
            p = lay.count("inference")
            widths = [W.shape[0] for W in m.net_weights]
            z = wp.zeros((p, m.net_weights[0].shape[1]), dtype=C, device=dev)
            hidden = [wp.zeros((p, width), dtype=C, device=dev) for width in widths[:-1]]
            per_player("workspace", z.capacity + sum(a.capacity for a in hidden), p, stage="inference")
            self._scratch.update(z=z, hidden=hidden)
        if lay.runs("deform"):
            p = lay.count("deform")
            R = wp.zeros((p, kr.N_JOINTS), dtype=k.M33, device=dev)
            t = wp.zeros((p, kr.N_JOINTS), dtype=k.V3, device=dev)
            accum = wp.zeros((p, int(weld.max()) + 1), dtype=k.V3, device=dev)  # normal sums by weld id
            per_player("workspace", R.capacity + t.capacity + accum.capacity, p, stage="deform")
            self._scratch.update(R=R, t=t, accum=accum)
        if lay.runs("select"):
            p = lay.count("select")
            dist = wp.zeros((p, len(m.db_keys)), dtype=C, device=dev)  # squared distances to the keys
            per_player("workspace", dist.capacity, p, stage="select")
            self._scratch.update(key_distances=dist)
        if lay.runs(DYNAMICS):
            self._init_dynamics(const)

        # -- compile (or load from the kernel cache) -----------------------------------
        self._compile += _load(wp, k.module, dev)
        if self.tiles:
            try:
                self._tile = self._tile_kernels()
            except Exception as e:  # a tile kernel that does not build on this device/toolkit
                warnings.warn(f"warp runtime: tiled kernels unavailable ({type(e).__name__}: {e}); "
                              "using per-element kernels", RuntimeWarning, stacklevel=2)
                self.tiles = False

        # -- recorded launches ---------------------------------------------------------
        return {stage: self._record(stage) for stage in lay.stages}

    def _init_fused(self):
        """The fused plan (kernels/warp_fused.py: 5 launches a frame); it uploads the model's
        constants in its own layouts, recorded here."""
        from swishbench.kernels.warp_fused import FusedPlan

        dynamics = self._init_dynamics_launches() if self.layout.runs(DYNAMICS) else None
        plan = FusedPlan(self._wp, self._dev, self.dtype, self.model, self.layout, self.buffers, drama=self.drama,
                         decay=self.decay, dynamics=dynamics)
        self._compile += plan.compile_seconds
        for key, size in plan.allocations.items():
            if key in plan.per_player:
                self.allocations.record_per_player(key, size, plan.per_player[key])
            else:
                self.allocations.record(key, size)
        self._plan = plan
        self._frame_plan = plan.frame
        return dict(plan.stages)

    def _init_dynamics_launches(self):
        """The dynamics stage's per-stage launches for the fused plan (which has no kernel of
        its own for it): its constants and scratch, the runtime kernels' module loaded."""
        wp, dev = self._wp, self._dev
        self._scratch = {}
        self._init_dynamics(lambda a, dt=self._k.S: wp.array(np.ascontiguousarray(a), dtype=dt, device=dev))
        self._compile += _load(wp, self._k.module, dev)
        return self._record(DYNAMICS)

    def _init_dynamics(self, const):
        """The dynamics model's constants (network in S, normalisation in C) and scratch."""
        wp, k, d, dev, p = self._wp, self._k, self.model.dynamics, self._dev, self.layout.dynamic
        C = k.C
        self._dyn = {"wt": [const(W.T) for W in d.net_weights], "bias": [const(b) for b in d.net_biases],
                     "skip_t": const(d.skip_weight.T), "skip_b": const(d.skip_bias),
                     **{n: const(getattr(d, n), C) for n in ("velocity_std", "feature_mean", "feature_std",
                                                             "feature_min", "feature_max", "velocity_limit",
                                                             "residual_limit")}}
        self.allocations.record("dynamics", sum(a.capacity for v in self._dyn.values()
                                                for a in (v if isinstance(v, list) else [v])))
        x = wp.zeros((p, d.skip_weight.shape[1]), dtype=C, device=dev)
        feat = wp.zeros((p, 12), dtype=C, device=dev)
        cold = wp.zeros(p, dtype=wp.int32, device=dev)
        hidden = [wp.zeros((p, W.shape[0]), dtype=C, device=dev) for W in d.net_weights[:-1]]
        self.allocations.record_per_player("workspace", x.capacity + feat.capacity + cold.capacity
                                           + sum(a.capacity for a in hidden), p, stage=DYNAMICS)
        self._scratch.update(dyn_x=x, dyn_feat=feat, dyn_cold=cold, dyn_hidden=hidden)

    # -- kernels and launch commands ---------------------------------------------------
    def _tile_kernels(self):
        kr, dt = self._kr, self.dtype
        kernels = {
            "hidden": kr.tile_dense_kernel(dt, False, False),
            "output": kr.tile_dense_kernel(dt, False, True),
            "decode": kr.tile_dense_kernel(dt, True, True),
        }
        block = kr.TILE_THREADS if self._dev.is_cuda else 1
        for kern in {id(v): v for v in kernels.values()}.values():
            self._compile += _load(self._wp, kern.module, self._dev, block_dim=block)
        return kernels

    def _launch(self, kernel, dim, inputs):
        return self._wp.launch(kernel, dim=dim, inputs=inputs, device=self._dev, record_cmd=True).launch

    def _launch_tiled(self, kernel, rows, cols, inputs):
        cmd = self._wp.launch_tiled(kernel, dim=self._kr.tile_grid(rows, cols), inputs=inputs, device=self._dev,
                                    block_dim=self._kr.TILE_THREADS, record_cmd=True)
        return cmd.launch

    def _record(self, stage):
        """The launches of ``stage``, each a closure with its arguments bound: the stage's
        players and its rows of the shared inputs (weights, rotations), then the
        stage's own recorder below."""
        p, span = self.layout.count(stage), self.layout.span(stage)
        b = dict(self.buffers)
        if stage in ("deform", "select", DYNAMICS):
            b["weights"] = b["weights"][span]
        if stage in ("deform", DYNAMICS):
            b["rotations"] = b["rotations"][span]
        if stage not in ("inference", "deform", "select", "unpack", DYNAMICS):
            raise ValueError(stage)
        return getattr(self, f"_record_{stage}")(b, p)

    def _record_inference(self, b, p):
        k, kr, m, c, s, C = self._k, self._kr, self.model, self._const, self._scratch, self._k.C
        features = [c["feature_min"], c["feature_max"], c["feature_mean"], c["feature_std"]]
        steps = [self._launch(k.features, p, [b["rotations"], C(self.drama), int(self.drama != 1.0), *features,
                                              s["z"]])]
        x = s["z"]
        last = len(self._wt) - 1
        for layer, (wt, bias) in enumerate(zip(self._wt, self._bias)):
            out = b["weights"] if layer == last else s["hidden"][layer]
            width = wt.shape[1]
            if self.tiles:
                kern = self._tile["output" if layer == last else "hidden"]
                code, scale = (0, m.weight_scale) if layer == last else (kr.ACTIVATIONS[m.activation], 1.0)
                steps.append(self._launch_tiled(kern, p, width, [x, wt, bias.reshape((1, width)), out, code,
                                                                 C(scale)]))
            elif layer == last:
                steps.append(self._launch(k.dense_output, (p, width), [x, wt, bias, out, C(m.weight_scale)]))
            else:
                steps.append(self._launch(k.dense_hidden, (p, width), [x, wt, bias, out, kr.ACTIVATIONS[m.activation]]))
            x = out
        return steps

    def _record_dynamics(self, b, p):
        k, kr, d, s, C = self._k, self._kr, self.model.dynamics, self._scratch, self._k.C
        dc = self._dyn
        comps = d.components
        steps = [self._launch(k.dynamics_input, p, [
            b["rotations"], b["state"], comps, C(d.fps), C(d.residual_scale), dc["velocity_std"], dc["feature_mean"],
            dc["feature_std"], dc["feature_min"], dc["feature_max"], dc["velocity_limit"], C(d.teleport_rad), s["dyn_x"], s["dyn_feat"], s["dyn_cold"]])]
        x = s["dyn_x"]
        for wt, bias, out in zip(dc["wt"][:-1], dc["bias"][:-1], s["dyn_hidden"]):
            steps.append(self._launch(k.dense_hidden, out.shape, [x, wt, bias, out, kr.ACTIVATIONS[d.activation]]))
            x = out
        steps.append(self._launch(k.dynamics_output, (p, comps), [
            x, dc["wt"][-1], dc["bias"][-1], s["dyn_x"], dc["skip_t"], dc["skip_b"], C(d.residual_scale),
            dc["residual_limit"], s["dyn_feat"], s["dyn_cold"], b["weights"], b["state"]]))
        return steps

    def _record_deform(self, b, p):
        k, m, c, s, C = self._k, self.model, self._const, self._scratch, self._k.C
        n = len(m.rest)
        flat = b["offsets"].reshape((p, 3 * n))
        if self.tiles:
            mean = c["pca_mean"].reshape((1, 3 * n))
            decode = self._launch_tiled(self._tile["decode"], p, 3 * n, [b["weights"], c["basis"], mean, flat, 0,
                                                                         C(1.0)])
        else:
            decode = self._launch(k.decode, (p, 3 * n), [b["weights"], c["basis"], c["pca_mean"], flat])
        return [
            decode,
            self._launch(k.forward_kinematics, p, [b["rotations"], c["heights"], s["R"], s["t"]]),
            self._launch(k.skin, (p, n), [b["offsets"], c["rest"], c["skin_weights"], s["R"], s["t"],
                                          b["positions"]]),
            s["accum"].zero_,
            self._launch(k.face_normals, (p, len(m.faces)), [b["positions"], c["faces"], c["weld"], s["accum"]]),
            self._launch(k.vertex_normals, (p, n), [s["accum"], c["weld"], b["normals"]]),
        ]

    def _record_select(self, b, p):
        k, c, dist = self._k, self._const, self._scratch["key_distances"]
        return [self._launch(k.key_distances, dist.shape, [b["weights"], c["keys"], dist]),
                self._launch(k.nearest_key, p, [dist, b["index"]])]

    def _record_unpack(self, b, p):
        k, m, c = self._k, self.model, self._const
        h, w = m.map_shape
        codes = np.asarray(m.vq_indices)
        span = 1 if self._dev.is_cuda else w  # texels a thread: one on CUDA, a row on CPU
        kernel = k.unpack_for(b["textures"].dtype)
        if kernel is not k.unpack:
            self._compile += _load(self._wp, kernel.module, self._dev)
        return [self._launch(kernel, (p, h, -(-w // span)), [
            b["index"], c["codebook"], c["codes"], codes.dtype.itemsize, codes.shape[0], codes.shape[1],
            codes.shape[2], b["textures"], self._k.C(self.decay), span])]

    def _run(self, stage):
        self._flush()
        if stage not in self._steps:
            raise SwishbenchError(f"warp runtime: stage '{stage}' is not in this runtime's layout "
                                  f"(it runs {', '.join(self.layout.stages)})")
        for step in self._steps[stage]:
            step()

    # -- data movement -----------------------------------------------------------------
    def set_rotations(self, rotations):
        if "rotations" not in self.buffers:
            self.checked_rotations(rotations, into=self.rotation_scratch())  # validated all the same
            return
        if self._staging():
            # Checked and cast straight into the frame's pinned slot (the compiled check
            # writes the slot's dtype: the same rounding as a cast of its float64 result).
            view = self._slot_view("rotations")
            q = self.checked_rotations(rotations, into=view)  # a refused pose raises here, staging nothing
            if q is not view:  # the reference's path (an edge case, or no numba)
                np.copyto(view, q, casting="unsafe")
            self._staged.add("rotations")
            return
        # Checked into the runtime's float64 scratch (compiled where numba is installed),
        # then cast into the pinned staging of the asynchronous copy.
        self._uploads["rotations"](self.checked_rotations(rotations, into=self.rotation_scratch()))

    def upload(self, name, host):
        if name not in self._uploads:
            raise self.missing_buffer(name)
        value = np.asarray(host)
        if value.shape != tuple(self.buffers[name].shape):
            raise SwishbenchError(f"warp runtime: upload('{name}') needs shape {self.buffers[name].shape}, "
                                  f"got {value.shape}")
        if self._staging():
            np.copyto(self._slot_view(name), value, casting="unsafe")
            self._staged.add(name)
            return
        self._uploads[name](value)

    # upload_in_graph: once the frame graph exists, set_rotations and upload only stage
    # their buffers at the frame's slot of the shared ring; frame() sends them with the
    # graph of that slot and buffer set, anything eager first copies them (_flush).
    def _staging(self) -> bool:
        return self._graph is not None and self.upload_in_graph

    def _slot_view(self, name):
        """Buffer ``name``'s host view at the frame's slot (claimed on the frame's first
        staging); the caller adds ``name`` to what is staged once it is filled."""
        if self._frame_slot is None:
            self._frame_slot = self._ring.claim()
        return self._uploads[name].views[self._frame_slot]

    def send_staged(self):
        self._flush()

    def _flush(self):
        """Copy what is staged for the frame graph now (eager work is about to read it)."""
        if self._staged:
            for name in sorted(self._staged):
                self._uploads[name].copy(self._frame_slot)
            self._frame_slot, self._staged = None, set()

    def _buffer(self, name):
        if name not in self.buffers:
            raise self.missing_buffer(name)
        return self.buffers[name]

    def read(self, name):
        self._flush()
        value = self._buffer(name).numpy()
        return value.astype(np.int64 if name == "index" else np.float64)

    def read_rows(self, name, start, stop):
        self._flush()
        value = self._buffer(name)[start:stop].numpy()
        return value.astype(np.int64 if name == "index" else np.float64)

    def write(self, name, value):
        self._flush()
        arr = self._buffer(name)
        host = np.asarray(value)
        if host.shape != arr.shape:
            raise SwishbenchError(f"warp runtime: write('{name}') needs shape {arr.shape}, got {host.shape}")
        arr.assign(np.ascontiguousarray(host, dtype=self._wp.dtype_to_numpy(arr.dtype)))

    def write_rows(self, name, start, value):
        self._flush()
        arr = self._buffer(name)
        host = np.asarray(value)
        if host.shape[1:] != arr.shape[1:] or not 0 <= start <= start + len(host) <= arr.shape[0]:
            raise SwishbenchError(f"warp runtime: write_rows('{name}', {start}) needs rows within 0..{arr.shape[0]} "
                                  f"of shape {arr.shape[1:]}, got {host.shape}")
        arr[start:start + len(host)].assign(np.ascontiguousarray(host, dtype=self._wp.dtype_to_numpy(arr.dtype)))

    def synchronize(self):
        self._flush()
        self._wp.synchronize_device(self._dev)

    def timer(self, step=None):
        if self._dev.is_cuda:
            return WarpCudaEventTimer(self._wp, self._dev)
        return Timer(self.synchronize)

    # -- labels for the measurement ----------------------------------------------------
    def step_mode(self, step):
        if not self._dev.is_cuda:
            return "host"
        return "graph" if self.cuda_graph else "eager"

    def launches(self, stage):
        if stage in self._overrides:  # a subclass's own stage: its launches are its own
            return None
        return len(self._steps[stage]) if stage in self._steps else None

    def compute_precision(self):
        c = "float32 (float16 storage)" if self.dtype == "float16" else self.dtype
        return {s: c for s in self.layout.stages}

    def stage_sequence(self):
        if not self.cuda_graph:
            return super().stage_sequence()
        return [(s, self._stage_graph_replay(s)) for s in self.layout.stages]

    def _stage_graph_replay(self, stage):
        """A callable replaying ``stage``'s own CUDA graph (captured on its first call)."""
        def run():
            self._flush()
            if stage not in self._stage_graphs:
                self._stage_graphs[stage] = self._capture(lambda: self._run_stage(stage), stage)
            graph = self._stage_graphs[stage]
            if graph is None:
                self._run_stage(stage)
            else:
                self._wp.capture_launch(graph)

        return run

    def _capture(self, launches, stage):
        """Capture ``launches()`` in a CUDA graph; its memory (the device's free memory
        before and after) is recorded as the graph pool. None if capture fails."""
        wp = self._wp
        wp.synchronize_device(self._dev)
        t0 = time.perf_counter()
        free = _free_memory(self._dev)
        try:
            with wp.ScopedCapture(device=self._dev, force_module_load=False) as capture:
                launches()
            graph = capture.graph
            after = _free_memory(self._dev)
            self.allocations.record("graph", max(0, free - after) if free is not None and after is not None else 0,
                                    stage=stage)
        except Exception as e:
            warnings.warn(f"warp runtime: CUDA graph capture failed ({type(e).__name__}: {e}); "
                          "frames run eagerly", RuntimeWarning, stacklevel=3)
            self.cuda_graph = False
            graph = None
        self._compile += time.perf_counter() - t0
        return graph

    def compile_seconds(self):
        return self._compile

    # -- stages (the stage methods: Runtime's defaults, which call _run) -------------------
    def _frame_steps(self):
        if self._overrides:  # a subclass's stage override: every stage through its method
            self._stages_in_turn(self._run_stage)
            return
        if self._side is not None:  # fused, forked: deform beside select + unpack
            self._plan.run_frame_forked(self._side)
            return
        if self._frame_plan is not None:  # fused: the plan's launches in frame order
            for _, launches in self._frame_plan:
                for launch in launches:
                    launch()
            return
        for stage in self.layout.stages:
            self._run(stage)

    def _stages_in_turn(self, run):
        """The frame's stages, each by ``run(stage)``; forked as the fused plan's
        run_frame_forked (deform beside select + unpack on the side stream) where fork is on."""
        lay = self.layout
        if self._side is None:
            for stage in lay.stages:
                run(stage)
            return
        wp = self._wp
        main = wp.get_stream(self._dev)
        if lay.runs("inference"):
            run("inference")
        if lay.runs(DYNAMICS):  # select reads the weights dynamics changes
            run(DYNAMICS)
        self._side.wait_stream(main)
        with wp.ScopedStream(self._side, sync_enter=False):
            for stage in ("select", "unpack"):
                if lay.runs(stage):
                    run(stage)
        if lay.runs("deform"):
            run("deform")
        main.wait_stream(self._side)

    def frame(self):
        if self._graph is not None:
            if not self._staged:  # nothing new staged: the frame's kernels alone
                self._wp.capture_launch(self._graph)
                return
            # Taken before any capture: the eager steps being captured must not flush them.
            sent, slot = frozenset(self._staged), self._frame_slot  # a dict key without sorting, every frame
            self._frame_slot, self._staged = None, set()
            graphs = self._slot_graphs.get(sent) or self._capture_slot_graphs(sent)
            if graphs is None:  # capture failed (warned): copy apart from now on
                self.upload_in_graph = False
                for name in sent:
                    self._uploads[name].copy(slot)
                self._wp.capture_launch(self._graph)
                return
            self._wp.capture_launch(graphs[slot])
            self._ring.sent_slot(slot)
            return
        self._flush()
        self._frame_steps()  # eager (the first frame is also the graph's warm-up)
        if self.cuda_graph:
            self._graph = self._capture(self._frame_steps, "frame")

    def _capture_slot_graphs(self, sent):
        """The frame graph of every slot for buffers ``sent``: their copies from that slot,
        then the frame's launches (captured once a set of buffers, on its first frame)."""
        def issue(i):
            for name in sorted(sent):
                self._uploads[name].copy(i)
            self._frame_steps()

        graphs = []
        for i in range(self._ring.n):
            graph = self._capture(lambda i=i: issue(i), "frame")
            if graph is None:  # warned once by _capture
                return None
            graphs.append(graph)
        self._slot_graphs[sent] = graphs
        return graphs


# ----------------------------------------------------------------------------- bake
class WarpClothSolver(ClothSolver):
    """The XPBD frame as Warp kernels (same order of operations as numba), in float64 or,
    with ``precision="float32"``, the same kernels in float32
    (:mod:`swishbench.kernels.warp_xpbd_float32`: Newton's precision, for a comparison at
    equal work; its state differs from float64's by float32 rounding).

    Device buffers are sized by the batch of the first frame (and re-made when the batch
    or the kinematics' shapes change). A simulation (``begin``, ``step`` a frame, ``end``:
    how the bake runs its protocol) uploads x, v once, then each frame its kinematic
    sequences, launches every substep, and downloads x, v at the end; ``frame`` is one
    such step with its upload and download. On CUDA the frame's
    launches are captured in a CUDA graph after the first frame of a shape (option
    ``cuda_graph``, default True).
    """

    precisions = ("float64", "float32")

    def __init__(self, model, device="cpu", cuda_graph=True, precision="float64", device_kinematics=None):
        super().__init__(model, device)
        if precision not in self.precisions:
            raise SwishbenchError(f"warp cloth solver: precision {precision!r} is not one of {self.precisions}")
        wp = _warp()
        if precision == "float32":
            from swishbench.kernels import warp_xpbd_float32

            kx = warp_xpbd_float32.load()
        else:
            from swishbench.kernels import warp_xpbd as kx

        self._wp, self._kx = wp, kx
        self.precision = precision
        self._S, self._np = (wp.float32, np.float32) if precision == "float32" else (wp.float64, np.float64)
        self._dev = wp.get_device(device)
        self.cuda_graph = bool(cuda_graph) and self._dev.is_cuda
        # The protocol's kinematics on the device (default on CUDA, where the host's would
        # make the solver wait; on the CPU device warp runs them on one thread).
        self.on_device_kinematics = self._dev.is_cuda if device_kinematics is None else bool(device_kinematics)
        self._rig = None  # the bound rig and colliders (bind_kinematics)
        self.compile_seconds = _load(wp, kx.integrate_pin.module, self._dev)
        m, dev = model, self._dev
        slot = np.full(m.n_particles, -1, dtype=np.int32)
        slot[np.asarray(m.pinned, dtype=np.int64)] = np.arange(len(m.pinned), dtype=np.int32)
        dt = m.dt

        def const(a, dtype=self._S):
            return wp.array(np.ascontiguousarray(a, dtype=None if dtype is wp.int32 else self._np), dtype=dtype,
                            device=dev)

        self._const = {
            "inv_mass": const(m.inv_mass), "pin_slot": const(slot, wp.int32),
            "constraints": const(np.asarray(m.constraints).reshape(-1, 2), wp.int32),
            "rest_length": const(m.rest_length), "alpha_tilde": const(m.compliance / (dt * dt)),
            "capsule_radii": const(m.capsule_radii), "box_half": const(np.asarray(m.box_half).reshape(-1, 3)),
        }
        self._damping = wp.zeros(1, dtype=self._S, device=dev)
        self._shape_key = None
        self._host_state, self._resident = None, False  # begin() .. end()
        self._graph = None

    def _allocate(self, key):
        wp, dev = self._wp, self._dev
        (bsz, n), pins, caps, boxc, boxr, on_device = key
        S = self._S
        self._x = wp.zeros((bsz, n, 3), dtype=S, device=dev)
        self._v = wp.zeros((bsz, n, 3), dtype=S, device=dev)
        self._xp = wp.zeros((bsz, n, 3), dtype=S, device=dev)
        self._lam = wp.zeros((bsz, max(len(self.model.rest_length), 1)), dtype=S, device=dev)
        self._kin = {
            "pins": wp.zeros(pins, dtype=S, device=dev),
            "capsules": wp.zeros(caps, dtype=S, device=dev),
            "box_centers": wp.zeros(boxc, dtype=S, device=dev),
            "box_rot": wp.zeros(boxr, dtype=S, device=dev),
        }
        self._steps = self._record(bsz, n, pins[0] - 1)
        if on_device:
            self._blend = wp.zeros(pins[0], dtype=S, device=dev)
            self._targets = wp.zeros((bsz, 8), dtype=S, device=dev)
            self._steps[:0] = self._record_kinematics(bsz, pins[0])
        self._shape_key, self._graph = key, None

    def _record_kinematics(self, bsz, states):
        """The launches that pose a frame's S+1 kinematic states on the device."""
        wp, kx, c, k, r = self._wp, self._kx, self._const, self._kin, self._rig
        return [wp.launch(kx.pose_kinematics, dim=(states, bsz, r["points"].shape[0]), inputs=[
                    self._targets, self._blend, r["heights"], r["points"], r["weights"], r["n_pins"],
                    r["n_cap_points"], k["pins"], k["capsules"], k["box_centers"], k["box_rot"]],
                    device=self._dev, record_cmd=True).launch,
                wp.launch(kx.push_out_pins, dim=(states, bsz, r["n_pins"]), inputs=[
                    k["pins"], c["capsule_radii"], k["capsules"], c["box_half"], k["box_centers"], k["box_rot"],
                    self._S(self.model.settings.thickness)], device=self._dev, record_cmd=True).launch]

    def _record(self, bsz, n, substeps):
        wp, kx, c, m, dev = self._wp, self._kx, self._const, self.model, self._dev
        s = m.settings
        real = self._S  # the solver's scalar type (float64 unless precision="float32")
        dt = m.dt
        g = [real(a) for a in s.gravity]
        k = self._kin
        steps = []

        def launch(kernel, dim, inputs):
            steps.append(wp.launch(kernel, dim=dim, inputs=inputs, device=dev, record_cmd=True).launch)

        offsets = np.asarray(m.colour_offsets)
        for step in range(1, substeps + 1):
            launch(kx.integrate_pin, (bsz, n), [self._x, self._v, self._xp, c["pin_slot"], k["pins"], step,
                                                self._damping, real(dt), *g])
            for it in range(s.iterations):
                for colour in range(m.n_colours):
                    lo, hi = int(offsets[colour]), int(offsets[colour + 1])
                    if hi > lo:
                        launch(kx.project_colour, (bsz, hi - lo), [
                            self._x, self._lam, c["inv_mass"], c["constraints"], c["rest_length"],
                            c["alpha_tilde"], int(it == 0), lo])
            launch(kx.collide_velocity, (bsz, n), [
                self._x, self._v, self._xp, c["inv_mass"], c["capsule_radii"], k["capsules"], c["box_half"],
                k["box_centers"], k["box_rot"], step, real(dt), real(s.thickness), real(s.friction)])
        return steps

    def frame(self, x, v, kinematics, damping):
        self.begin(x, v)
        self.step(kinematics, damping)
        self.end()

    # x, v stay on the device from begin() to end(): a frame uploads only its kinematics
    # (at 256 poses of the production garment, x and v are 48 MB each way a frame).
    def begin(self, x, v):
        self._host_state, self._resident = (x, v), False

    def step(self, kinematics, damping):
        kin = self._kinematics(kinematics)
        self._prepare((*(kin[name].shape for name in ("pins", "capsules", "box_centers", "box_rot")), False))
        for name, arr in self._kin.items():
            if arr.size:
                arr.assign(np.ascontiguousarray(kin[name], dtype=self._np))
        self._damping.assign(np.array([max(0.0, 1.0 - damping * self.model.dt)], dtype=self._np))
        self._launch()

    def _prepare(self, shapes):
        """Buffers for the begun state and the kinematics' ``shapes`` (their graph too);
        the state on the device."""
        key = (self._host_state[0].shape[:2], *shapes)
        if key != self._shape_key:
            self._download()  # a new shape re-makes the buffers: the state goes through the host
            self._allocate(key)
        if not self._resident:
            x, v = self._host_state
            self._x.assign(np.ascontiguousarray(x, dtype=self._np))
            self._v.assign(np.ascontiguousarray(v, dtype=self._np))
            self._resident = True

    # The protocol's kinematics on the device (ClothSolver.bind_kinematics): the host
    # uploads the batch's target poses once and a frame's S+1 blend factors.
    def bind_kinematics(self, setup) -> bool:
        if not self.on_device_kinematics:
            return False
        if setup.model is not self.model:  # its colliders would not be the model's
            raise SwishbenchError(f"warp cloth solver: asset {setup.name!r}'s kinematics bound to another "
                                  f"asset's cloth model; build the solver from this asset's setup")
        if self._rig is None or self._rig["setup"] is not setup:
            heights, pin_rest, pin_w, cap_rest, cap_w, box_rest, box_w = setup._kinematics_constants
            wp, S = self._wp, self._S

            def const(a):
                return wp.array(np.ascontiguousarray(a, dtype=self._np), dtype=S, device=self._dev)

            self._rig = {"setup": setup, "heights": const(heights),
                         "points": const(np.concatenate([pin_rest, cap_rest, box_rest]).reshape(-1, 3)),
                         "weights": const(np.concatenate([pin_w, cap_w, box_w]).reshape(-1, pin_w.shape[1])),
                         "n_pins": len(pin_rest), "n_cap_points": len(cap_rest), "n_boxes": len(box_rest)}
            self._shape_key = None  # the graph reads the rig's buffers: record it again
        return True

    def pose_targets(self, angles):
        self._poses = np.ascontiguousarray(np.asarray(angles, dtype=self._np).reshape(len(angles), 8))
        self._poses_sent = False

    def step_blend(self, blend, damping):
        r, bsz, states = self._rig, len(self._poses), len(blend)
        self._prepare(((states, bsz, r["n_pins"], 3), (states, bsz, r["n_cap_points"] // 2, 6),
                       (states, bsz, r["n_boxes"], 3), (states, bsz, r["n_boxes"], 9), True))
        if not self._poses_sent:  # the batch's targets, once (the graph reads the buffer)
            self._targets.assign(self._poses)
            self._poses_sent = True
        self._blend.assign(np.ascontiguousarray(blend, dtype=self._np))
        self._damping.assign(np.array([max(0.0, 1.0 - damping * self.model.dt)], dtype=self._np))
        self._launch()

    def positions(self):
        return self._x.numpy().astype(np.float64) if self._resident else self._host_state[0].copy()

    def end(self):
        self._download()
        return self._host_state

    def _download(self):
        if self._resident:
            x, v = self._host_state
            x[...] = self._x.numpy()
            v[...] = self._v.numpy()
            self._resident = False

    @staticmethod
    def _kinematics(kinematics) -> dict:
        kin = {name: np.asarray(kinematics[name], dtype=np.float64)
               for name in ("pins", "capsules", "box_centers", "box_rot")}
        kin["capsules"] = kin["capsules"].reshape(kin["capsules"].shape[:3] + (6,))
        kin["box_rot"] = kin["box_rot"].reshape(kin["box_rot"].shape[:3] + (9,))
        return kin

    def _launch(self):
        """The frame's substeps: the graph's replay, or the launches (captured on CUDA after
        the first frame of a shape; replays read the same buffers)."""
        wp = self._wp
        if self._graph is not None:
            wp.capture_launch(self._graph)
            return
        for step in self._steps:
            step()
        if self.cuda_graph:
            try:
                with wp.ScopedCapture(device=self._dev, force_module_load=False) as capture:
                    for step in self._steps:
                        step()
                self._graph = capture.graph
            except Exception as e:
                warnings.warn(f"warp cloth solver: CUDA graph capture failed ({type(e).__name__}: {e}); "
                              "frames run eagerly", RuntimeWarning, stacklevel=3)
                self.cuda_graph = False


# ----------------------------------------------------------------------------- backend
class WarpBackend(Backend):
    name = "warp"
    dtypes = ("float64", "float32", "float16")
    notes = ("NVIDIA Warp kernels. Warp's CPU device runs kernels on one thread (timings there are "
             "single-core); dense layers and PCA decode use wp.tile_matmul, CUDA frames replay a CUDA graph. "
             "float16 buffers compute in float32; the cloth step is float64, or float32 with bake.precision.")
    runtime_class = WarpRuntime
    cloth_precisions = WarpClothSolver.precisions  # bake.precision this backend's cloth_solver takes
    xfail: dict = {}

    @classmethod
    def framework_version(cls) -> str:
        import warp

        return warp.__version__

    def devices(self) -> tuple[str, ...]:
        wp = _warp()
        return ("cpu", "cuda") if wp.get_cuda_device_count() > 0 else ("cpu",)

    def cloth_solver(self, model, device="cpu", precision="float64"):
        self.require("cloth_step", device)
        return WarpClothSolver(model, device, precision=precision)

    def prepare_cloth_solver(self, device="cpu", precision="float64"):
        # warp's initialisation (on CUDA, its context) and the solver module's load: the part of
        # the solver's load that does not need the model.
        self.require("cloth_step", device)
        wp = _warp()
        if precision == "float32":
            from swishbench.kernels import warp_xpbd_float32

            kx = warp_xpbd_float32.load()
        else:
            from swishbench.kernels import warp_xpbd as kx
        _load(wp, kx.integrate_pin.module, wp.get_device(device))

