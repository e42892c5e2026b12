"""torch: Swish's runtime stages on CPU or CUDA (float32, float16, bfloat16) and the XPBD
cloth step in float64, with optional CUDA-graph capture of the frame and torch.compile.

torch is imported only inside methods (and by the kernel modules
:mod:`swishbench.kernels.torch_runtime` / :mod:`swishbench.kernels.torch_xpbd`, which are
imported only when a runtime or solver is built), so ``import swishbench`` and backend
discovery stay free of torch.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from swishbench.backends.base import (
    ALLOCATION_NAMES,
    DYNAMICS,
    RUNTIME_STAGES,
    Backend,
    ClothSolver,
    Runtime,
    Timer,
    buffer_dtype,
    buffer_shapes,
    gpu_flush_bytes,
)
from swishbench.errors import SwishbenchError

#: Runtime options (``options`` of :meth:`TorchBackend.runtime`) and their meaning.
OPTIONS = {
    "cuda_graph": "capture the whole frame (inference -> deform -> select -> unpack) in a CUDA graph "
                  "and replay it in frame() (default: True; ignored on cpu, as warp does, since one options "
                  "dict is shared by every runtime of a benchmark run)",
    "compile": "wrap the stages with torch.compile: True (all four), False (default) or a list of stage "
               "names; the first call's compile time is reported by compile_seconds(), a failure by "
               "compile_errors (the stage then runs eager)",
    "deform_float32": "compute the deform stage (PCA decode, skinning, normals) in float32 and store its "
                      "outputs in the runtime dtype (default: True). False computes in float16/bfloat16 "
                      "throughout: world-space positions then carry ~1 mm (fp16) / ~8 mm (bf16) steps, and "
                      "normals of a ~4000-vertex mesh miss the conformance tolerance (fp16 max error 0.26 "
                      "vs 0.04; bf16 1.2 vs 0.15)",
    "warmup": "eager frames run on a side stream before the CUDA graph is captured (default: 2)",
    "fork": "cuda: the frame runs select + unpack on a second stream beside deform (both read only "
            "inference's weights), captured as one graph of two branches (default: False; needs all "
            "three stages in the layout, else ignored)",
    "triton": "run stages as our Triton kernels (kernels/triton_runtime.py: 5 launches a frame, float32 "
              "math, results stored in the runtime dtype) instead of torch ops: True (all four), False "
              "(default) or a list of stage names; cuda only (on the CPU under Triton's interpreter, "
              "TRITON_INTERPRET=1, for tests); not with compile on the same stage",
    "triton_tile": "the Triton deform's tile as 'VERTS:WARPS' (vertices a program of 16 players, and its "
                   "warps; default '8:1'; benchmarks/torch_triton_blocks.py measures the choices)",
}

# The constants each stage reads (keys of Constants.groups / TritonConstants.groups).
STAGE_OF_GROUP = {"mlp": "inference", "basis": "deform", "mesh": "deform", "keys": "select", "db": "unpack"}


def _stage_option(options, name: str) -> tuple[str, ...]:
    """A per-stage option (True: all four stages, False/None: none, or a list of names)."""
    value = options.get(name, False)
    if isinstance(value, (bool, type(None))):
        return RUNTIME_STAGES if value else ()
    stages = tuple(value)
    bad = sorted(set(stages) - set(RUNTIME_STAGES))
    if bad:
        raise SwishbenchError(f"torch runtime: option {name} names unknown stage(s) {', '.join(bad)}; "
                              f"stages: {', '.join(RUNTIME_STAGES)}")
    return stages


def _triton_kernels(device: str):
    """kernels/triton_runtime.py, or a clear error where Triton cannot run the kernels."""
    import os

    if device != "cuda" and os.environ.get("TRITON_INTERPRET", "0") != "1":
        raise SwishbenchError(f"torch runtime: option triton runs on cuda, not '{device}' (Triton compiles for the "
                              "GPU; on the CPU its interpreter runs the kernels with TRITON_INTERPRET=1, for tests)")
    try:
        from swishbench.kernels import triton_runtime
    except ImportError as e:
        raise SwishbenchError(f"torch runtime: option triton needs the triton package ({e}); torch's CUDA builds "
                              "bundle it, else pip install triton") from None
    return triton_runtime


class TorchCudaEventTimer(Timer):
    """torch's CUDA timer: device time between two ``torch.cuda.Event`` on the current
    stream [s].

    ``hold`` queues ``torch.cuda._sleep`` (a device spin of a calibrated number of cycles)
    so the start event fires while the GPU is busy; ``flush`` zeroes a buffer of
    :func:`~swishbench.backends.base.gpu_flush_bytes` (four times the device's L2, from
    torch's device properties) before a cold-cache sample."""

    kind = "events"
    min_sample_s = 2e-4  # an event pair costs a few us of device time: amortise it over >= 200 us
    _cycles_per_s: dict = {}  # per device, calibrated once per process
    _flush_buffers: dict = {}

    def __init__(self, synchronize, device):
        super().__init__(synchronize)
        import torch

        self._torch, self._device = torch, device
        self._begin = torch.cuda.Event(enable_timing=True)
        self._end = torch.cuda.Event(enable_timing=True)

    def start(self) -> None:
        self._begin.record()

    def end(self) -> None:
        self._end.record()

    def elapsed(self) -> float:
        self._end.synchronize()
        return self._begin.elapsed_time(self._end) / 1000.0

    def hold(self, seconds: float) -> None:
        torch, key = self._torch, str(self._device)
        if key not in self._cycles_per_s:
            cycles = 2_000_000
            torch.cuda.synchronize(self._device)
            self._begin.record()
            torch.cuda._sleep(cycles)
            self._end.record()
            self._cycles_per_s[key] = cycles / max(self.elapsed(), 1e-9)
        torch.cuda._sleep(max(1, int(seconds * self._cycles_per_s[key])))

    def flush(self) -> None:
        torch, key = self._torch, str(self._device)
        if key not in self._flush_buffers:
            l2 = getattr(torch.cuda.get_device_properties(self._device), "L2_cache_size", 0)
            self._flush_buffers[key] = torch.empty(gpu_flush_bytes(l2), dtype=torch.uint8, device=self._device)
        self._flush_buffers[key].zero_()


class PinnedUpload:
    """Host -> device copies of one buffer through a ring of pinned host buffers.

    The host casts into a free slot (one cast from whatever float dtype it has, never a
    float64 detour) and the copy is queued asynchronously on the current stream; an event
    per slot tells when its previous copy has left, so back-to-back frames never overwrite
    a slot still in flight. On the CPU device the cast goes straight into the buffer."""

    # Enough slots that a timed batch of back-to-back frames never waits for a slot (up
    # to 64, within 4 MiB of pinned memory per buffer).
    MAX_SLOTS, RING_BYTES = 64, 4 << 20

    def __init__(self, torch, target):
        self.torch, self.target = torch, target
        self.cuda = target.device.type == "cuda"
        host_dtype = torch.float32 if target.dtype == torch.bfloat16 else target.dtype  # numpy has no bfloat16
        slot_bytes = max(1, target.numel() * 4)
        n = max(2, min(self.MAX_SLOTS, self.RING_BYTES // slot_bytes))
        self.slots = ([torch.empty(tuple(target.shape), dtype=host_dtype, pin_memory=True) for _ in range(n)]
                      if self.cuda else [])
        self.views = [t.numpy() for t in self.slots]
        self.events = [None] * len(self.slots)
        self.next = 0
        self.direct = None if self.cuda or target.dtype == torch.bfloat16 else target.numpy()

    def __call__(self, host) -> None:
        if self.direct is not None:
            np.copyto(self.direct, host, casting="unsafe")
            return
        if not self.cuda:  # bfloat16 on the CPU: torch casts
            self.target.copy_(self.torch.from_numpy(np.ascontiguousarray(host, dtype=np.float32)))
            return
        i = self.next
        self.next = (i + 1) % len(self.slots)
        if self.events[i] is not None:
            self.events[i].synchronize()
        np.copyto(self.views[i], host, casting="unsafe")
        self.target.copy_(self.slots[i], non_blocking=True)
        if self.events[i] is None:
            self.events[i] = self.torch.cuda.Event()
        self.events[i].record()

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.slots)


# ----------------------------------------------------------------------------- cloth step
class TorchClothSolver(ClothSolver):
    """XPBD frame (float64) on a torch device: the substep of :mod:`numpy_xpbd`, vectorised
    over batch and colour; x, v are uploaded once per frame and stay on the device for
    all its substeps; from ``begin`` to ``end`` (the bake's protocol) they stay there
    between frames too."""

    def __init__(self, model, device: str = "cpu"):
        super().__init__(model, device)
        from swishbench.kernels import torch_xpbd

        self._kernels = torch_xpbd
        self._model = torch_xpbd.XPBDModel(model, device)
        self._tensors = None

    def _check(self, x, v):
        if x.shape != v.shape or x.ndim != 3 or x.shape[1:] != (self.model.n_particles, 3):
            raise SwishbenchError(f"torch cloth_step: x and v must have shape (B, {self.model.n_particles}, 3), "
                                  f"got {x.shape} and {v.shape}")

    def frame(self, x, v, kinematics, damping):
        self.begin(x, v)
        self.step(kinematics, damping)
        self.end()

    def begin(self, x, v):
        self._check(x, v)
        import torch

        self._state = (x, v)
        self._tensors = tuple(torch.tensor(np.asarray(a, dtype=np.float64), device=self._model.device) for a in (x, v))

    def step(self, kinematics, damping):
        self._kernels.frame_on_device(*self._tensors, self._model, kinematics, float(damping))

    def positions(self):
        return self._tensors[0].cpu().numpy().copy()

    def end(self):
        x, v = self._state
        x[...] = self._tensors[0].cpu().numpy()
        v[...] = self._tensors[1].cpu().numpy()
        self._tensors = None
        return x, v


# ----------------------------------------------------------------------------- runtime
class TorchRuntime(Runtime):
    """Persistent device tensors for every buffer; stages from :mod:`torch_runtime`.

    Buffers (runtime dtype unless noted): rotations (P, 4, 4), weights (P, K),
    offsets/positions/normals (P, N, 3), index (P,) int64, textures (P, H, W, 2). They are
    never reallocated, so a captured CUDA graph stays valid across :meth:`set_rotations`
    and :meth:`write`. ``compile_errors`` maps a stage whose torch.compile failed to the
    error (that stage then runs eager); ``graph_error`` says why CUDA-graph capture failed
    ("" if it did not; frames then run eager).
    """

    OPTIONS = OPTIONS

    def __init__(self, backend, model, device, dtype, players, drama=1.0, decay=0.0, options=None, layout=None):
        super().__init__(backend, model, device, dtype, players, drama, decay, options, layout)
        import torch

        from swishbench.kernels import torch_runtime as kern

        if self.layout.runs("inference"):  # the MLP runs in the runtime dtype: it must not overflow
            from swishbench.backends.precision import check_range

            check_range(model, dtype, f"torch {device} {dtype} runtime")
        cuda = device == "cuda"
        self.use_graph = bool(self.options.get("cuda_graph", True)) and cuda
        self.triton_stages = tuple(s for s in _stage_option(self.options, "triton") if self.layout.runs(s))
        self.compiled_stages = _stage_option(self.options, "compile")
        both = sorted(set(self.triton_stages) & set(self.compiled_stages))
        if both:
            raise SwishbenchError(f"torch runtime: stage(s) {', '.join(both)} named by both options triton and compile; "
                                  "a stage runs either our Triton kernels or torch.compile's")
        self.use_compile = bool(self.compiled_stages)
        self._warmup = max(1, int(self.options.get("warmup", 2)))
        # fork: select + unpack on a second stream beside deform (both only need inference's
        # weights), so the frame's graph has two branches; cuda only, needs all three stages.
        self.fork = bool(self.options.get("fork", False)) and cuda and all(
            self.layout.runs(s) for s in ("deform", "select", "unpack"))
        self._side = None
        self._torch, self._kern = torch, kern
        self.torch_device = torch.device(device)
        self.torch_dtype = kern.TORCH_DTYPES[dtype]
        self.deform_float32 = bool(self.options.get("deform_float32", True))
        deform_dtype = torch.float32 if self.deform_float32 and self.torch_dtype.itemsize < 4 else None
        lay = self.layout
        torch_stages = [s for s in lay.stages if s not in self.triton_stages]
        # The torch stages' constants, only where a stage runs torch ops.
        self.const = c = kern.upload(model, device, self.torch_dtype, deform_dtype) if torch_stages else None
        self.tconst = tc = None
        if self.triton_stages:
            tk = _triton_kernels(device)
            centre, edge_scale = kern.local_frame(model, torch.float32)  # the kernels deform in float32
            try:
                tile = tk.deform_tile(self.options.get("triton_tile"))
            except ValueError as e:
                raise SwishbenchError(f"torch runtime: option {e}") from None
            self.tconst = tc = tk.upload(model, device, self.torch_dtype, centre, edge_scale, tile)
        n = len(model.rest)
        h, w = model.map_shape
        shapes = buffer_shapes(n, (h, w), model.components)
        storage = {"int": torch.int64, **kern.TORCH_DTYPES}
        self.buffers = {
            name: torch.zeros((p,) + shapes[name], dtype=storage[buffer_dtype(name, dtype, self.decay)], device=self.torch_device)
            for name, p in lay.buffers().items()
        }
        for key, t in self.buffers.items():
            self.allocations.record_per_player(key, kern.nbytes(t), len(t))
        for key, tensors in (c.groups().items() if c is not None else ()):
            if key in lay.constants():
                self.allocations.record(key, sum(kern.nbytes(t) for t in tensors))
        for key, tensors in (tc.groups().items() if tc is not None else ()):
            if key in lay.constants() and STAGE_OF_GROUP[key] in self.triton_stages:
                self.allocations.record(f"{ALLOCATION_NAMES[key]} (triton layout)", sum(kern.nbytes(t) for t in tensors))

        # Eager deform/unpack write their large temporaries into a preallocated workspace;
        # compiled stages get none (inductor plans its own buffers and fuses temporaries).
        eager = {s for s in ("deform", "unpack") if s in torch_stages and s not in self.compiled_stages}
        ws = kern.workspace(c, self.torch_device, lay.mesh if "deform" in eager else 0,
                            lay.normals if "unpack" in eager else 0) if eager else None
        if ws is not None:
            self.allocations.record("workspace", sum(kern.nbytes(t) for t in ws.values()))

        def ws_for(stage):
            return None if stage in self.compiled_stages else ws

        b = self.buffers
        mesh, tail = lay.span("deform"), lay.span("select")  # rows of rotations/weights the stages read
        self.dconst = None
        if lay.runs(DYNAMICS):
            self.dconst = kern.upload_dynamics(model.dynamics, device, self.torch_dtype, b["state"].dtype)
            self.allocations.record("dynamics", sum(kern.nbytes(t) for t in self.dconst.tensors()))
        dyn = lay.span(DYNAMICS)
        calls = {  # stage -> (kernel, its arguments); the tensors are (views of) the persistent ones
            "inference": lambda: (kern.inference, (b["weights"], b["rotations"], c, self.drama)),
            # eager on the CPU: a block of players at a time (the workspace holds one block)
            "deform": lambda: (kern.deform_blocks if ws_for("deform") else kern.deform,
                               (b["offsets"], b["positions"], b["normals"], b["weights"][mesh],
                                b["rotations"][mesh], c, ws_for("deform"))),
            "select": lambda: (kern.select, (b["index"], b["weights"][tail], c)),
            DYNAMICS: lambda: (kern.dynamics, (b["weights"][dyn], b["rotations"][dyn], b["state"], self.dconst)),
            "unpack": lambda: (kern.unpack_blocks if ws_for("unpack") else kern.unpack,
                               (b["textures"], b["index"], c, self.decay, ws_for("unpack"))),
        }
        if self.triton_stages:
            scratch = tk.inference_scratch(tc, players, self.torch_device) if "inference" in self.triton_stages else ()
            if scratch:
                self.allocations.record("workspace", sum(kern.nbytes(t) for t in scratch), stage="inference")
            triton_calls = {  # the same buffers, our Triton kernels
                "inference": lambda: (tk.inference, (b["weights"], b["rotations"], tc, self.drama, scratch)),
                "deform": lambda: (tk.deform, (b["offsets"], b["positions"], b["normals"], b["weights"][mesh],
                                               b["rotations"][mesh], tc)),
                "select": lambda: (tk.select, (b["index"], b["weights"][tail], tc)),
                "unpack": lambda: (tk.unpack, (b["textures"], b["index"], tc, self.decay)),
            }
            calls.update({stage: triton_calls[stage] for stage in self.triton_stages})
        self._calls = {stage: calls[stage]() for stage in lay.stages}
        self._triton_pending = set(self.triton_stages)
        self._compile_s = 0.0
        self.compile_errors: dict[str, str] = {}
        self._compiled: dict[str, Any] = {}
        self._compiled_once: set[str] = set()
        if self.use_compile:
            _raise_recompile_limit(torch)
            for stage in self.compiled_stages:
                if stage not in self._calls:
                    continue
                self._compiled[stage] = torch.compile(self._calls[stage][0], dynamic=False, fullgraph=True)
        self._graph = None
        self.graph_error = ""
        self._stage_graphs: dict[str, Any] = {}
        self._launch_counts: dict[str, int] = {}
        # Host -> device copies of the buffers a frame or a transfer uploads.
        self._uploads = {name: PinnedUpload(torch, t) for name, t in self.buffers.items()
                         if name in ("rotations", "weights", "index")}
        staging = sum(u.nbytes for u in self._uploads.values())
        if staging:
            self.allocations.record("pinned host staging (rotations, transfers)", staging)
        self._run_stage = self._stage_runner()  # a subclass's stage override, where it has one

    # -- data movement ---------------------------------------------------------------
    def set_rotations(self, rotations):
        # Checked into the runtime's float64 scratch (compiled where numba is installed),
        # then cast into the pinned staging of the asynchronous copy.
        q = self.checked_rotations(rotations, into=self.rotation_scratch())
        if "rotations" in self.buffers:
            self._uploads["rotations"](q)

    def upload(self, name, host):
        if name not in self._uploads:
            raise self.missing_buffer(name)
        value = np.asarray(host)
        if value.shape != tuple(self.buffers[name].shape):
            raise SwishbenchError(f"torch runtime: upload('{name}') needs shape {tuple(self.buffers[name].shape)}, "
                                  f"got {value.shape}")
        self._uploads[name](value)

    def _buffer(self, name):
        if name not in self.buffers:
            raise self.missing_buffer(name)
        return self.buffers[name]

    def read(self, name):
        t = self._buffer(name)
        dt = self._torch.int64 if name == "index" else self._torch.float64
        return t.detach().to(device="cpu", dtype=dt).numpy()

    def read_rows(self, name, start, stop):
        t = self._buffer(name)[start:stop]
        dt = self._torch.int64 if name == "index" else self._torch.float64
        return t.detach().to(device="cpu", dtype=dt).numpy()

    def write_rows(self, name, start, value):
        t = self._buffer(name)[start:start + len(value)]
        t.copy_(self._torch.as_tensor(np.asarray(value)).to(dtype=t.dtype))

    def write(self, name, value):
        t = self._buffer(name)
        value = np.asarray(value)
        try:
            value = np.broadcast_to(value, tuple(t.shape))
        except ValueError:
            raise SwishbenchError(f"torch runtime: cannot write shape {value.shape} into '{name}' "
                                  f"of shape {tuple(t.shape)}") from None
        host = np.array(value, dtype=np.int64 if name == "index" else np.float64, order="C")  # writable copy
        t.copy_(self._torch.from_numpy(host))

    def synchronize(self):
        if self.torch_device.type == "cuda":
            self._torch.cuda.synchronize(self.torch_device)

    def timer(self, step=None):
        if self.torch_device.type == "cuda":
            return TorchCudaEventTimer(self.synchronize, self.torch_device)
        return Timer(self.synchronize)

    # -- labels for the measurement ----------------------------------------------------
    def step_mode(self, step):
        if self.torch_device.type != "cuda":
            return "host"
        return "graph" if self.use_graph and self.graph_error == "" else "eager"

    def compute_precision(self):
        half = self.torch_dtype.itemsize < 4
        out = {s: self.dtype for s in self.layout.stages}
        if "deform" in out and half and self.deform_float32:
            out["deform"] = f"float32 ({self.dtype} storage)"
        for stage in self.triton_stages if half else ():  # our kernels' math is float32
            out[stage] = f"float32 ({self.dtype} {'activations' if stage == 'inference' else 'storage'}, triton)"
        return out

    def launches(self, stage):
        """Device operations (kernels, copies, memsets) one eager call of ``stage`` issues,
        counted once with torch.profiler (CUDA only)."""
        if self.torch_device.type != "cuda" or stage not in self._calls:
            return None
        if stage not in self._launch_counts:
            from torch.autograd import DeviceType
            from torch.profiler import ProfilerActivity, profile

            self.synchronize()
            with profile(activities=[ProfilerActivity.CUDA]) as prof:
                self._run_stage(stage)
                self.synchronize()
            self._launch_counts[stage] = sum(1 for e in prof.events() if e.device_type == DeviceType.CUDA)
        return self._launch_counts[stage]

    def stage_sequence(self):
        if not self.use_graph:
            return super().stage_sequence()
        return [(s, self._stage_graph_replay(s)) for s in self.layout.stages]

    def _stage_graph_replay(self, stage):
        """A callable replaying ``stage``'s own CUDA graph (captured on first call, after the
        frame's graph, whose capture warmed everything up)."""
        def run():
            if stage not in self._stage_graphs:
                self._capture_stage(stage)
            graph = self._stage_graphs.get(stage)
            if graph is None:
                self._run_stage(stage)
            else:
                graph.replay()

        return run

    def _capture_stage(self, stage):
        torch = self._torch
        if self._graph is None:
            self._capture()
        if self._graph is None:  # capture failed: the stage runs eager
            self._stage_graphs[stage] = None
            return
        torch.cuda.synchronize(self.torch_device)
        t0 = time.perf_counter()
        reserved = torch.cuda.memory_reserved(self.torch_device)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            self._run_stage(stage)
        torch.cuda.synchronize(self.torch_device)
        self.allocations.record("graph", max(0, torch.cuda.memory_reserved(self.torch_device) - reserved),
                                stage=stage)
        self._stage_graphs[stage] = graph
        self._compile_s += time.perf_counter() - t0

    # -- stages ----------------------------------------------------------------------
    def _run(self, stage):
        if stage not in self._calls:
            raise SwishbenchError(f"torch runtime: stage '{stage}' is not in this runtime's layout "
                                  f"(it runs {', '.join(self.layout.stages)})")
        fn, args = self._calls[stage]
        compiled = self._compiled.get(stage)
        if stage in self._triton_pending:  # first call: Triton compiles the stage's kernels
            self._triton_pending.discard(stage)
            try:
                fn(*args)
            except Exception as e:
                raise SwishbenchError(f"torch runtime: stage '{stage}': its Triton kernels failed on "
                                      f"{self.device} ({_first_line(e)}); drop '{stage}' from option triton to run "
                                      "it with torch ops") from e
            return
        if compiled is None:
            fn(*args)
            return
        if stage in self._compiled_once:
            compiled(*args)
            return
        # First compiled call: time it (it compiles), fall back to eager if compiling fails.
        self.synchronize()
        t0 = time.perf_counter()
        try:
            compiled(*args)
        except Exception as e:  # any compiler failure: report it, run the stage eager
            self.compile_errors[stage] = _first_line(e)
            self._compiled.pop(stage)
            fn(*args)
        self.synchronize()
        self._compile_s += time.perf_counter() - t0
        self._compiled_once.add(stage)

    # The stage methods are Runtime's defaults (self._run(stage)); the frame, the stage
    # graphs and the launch count run each stage through self._run_stage, which is _run
    # itself unless a subclass overrides a stage method (then that override).
    def _eager_frame(self):
        run = self._run_stage
        if not self.fork:
            for stage in self.layout.stages:
                run(stage)
            return
        torch = self._torch
        main = torch.cuda.current_stream(self.torch_device)
        if self._side is None:
            self._side = torch.cuda.Stream(device=self.torch_device)
        if self.layout.runs("inference"):
            run("inference")
        if self.layout.runs(DYNAMICS):  # select reads the weights dynamics changes
            run(DYNAMICS)
        self._side.wait_stream(main)
        with torch.cuda.stream(self._side):
            run("select")
            run("unpack")
        run("deform")
        main.wait_stream(self._side)

    def frame(self):
        if self.use_graph and self._graph is None:
            self._capture()
        if self._graph is None:
            self._eager_frame()
        else:
            self._graph.replay()

    def _capture(self):
        """Warm up on a side stream (cuBLAS handles, compilation), then capture one frame.

        The warm-up frames really run, so the one stateful buffer (textures, blended in
        place) is saved before and restored after: the first replay sees what the caller
        wrote. Inputs are the persistent buffers, so later set_rotations/write calls feed
        the graph. If capture fails, the error is kept in ``graph_error`` (and warned) and
        frames run eager.
        """
        torch = self._torch
        before = self._compile_s
        torch.cuda.synchronize(self.torch_device)
        t0 = time.perf_counter()
        # the stateful buffers: the textures (blended in place) and the dynamics state
        saved = {n: self.buffers[n].clone() for n in ("textures", "state") if n in self.buffers}
        try:
            side = torch.cuda.Stream(device=self.torch_device)
            side.wait_stream(torch.cuda.current_stream(self.torch_device))
            with torch.cuda.stream(side):
                for _ in range(self._warmup):
                    self._eager_frame()
            torch.cuda.current_stream(self.torch_device).wait_stream(side)
            torch.cuda.synchronize(self.torch_device)
            reserved = torch.cuda.memory_reserved(self.torch_device)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                self._eager_frame()
            torch.cuda.synchronize(self.torch_device)
            pool = max(0, torch.cuda.memory_reserved(self.torch_device) - reserved)
            self._graph = graph
            self.allocations.record("graph", pool, stage="frame")
        except Exception as e:  # capture failed: report it, run frames eager
            self.use_graph = False
            self.graph_error = _first_line(e)
            import warnings

            warnings.warn(f"torch runtime: CUDA graph capture failed, frames run eager: {self.graph_error}",
                          stacklevel=3)
        finally:
            for name, value in saved.items():
                self.buffers[name].copy_(value)
            del saved
            torch.cuda.synchronize(self.torch_device)
            self._compile_s = before + (time.perf_counter() - t0)

    def compile_seconds(self):
        return self._compile_s


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0] if text else ''}"


def _raise_recompile_limit(torch, limit: int = 64) -> None:
    """Every (model size, players, dtype) is one compiled graph of the same stage function;
    dynamo's default limit of 8 per function would silently fall back to eager."""
    cfg = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(cfg, name) and getattr(cfg, name) < limit:
            setattr(cfg, name, limit)


# ----------------------------------------------------------------------------- backend
class TorchBackend(Backend):
    name = "torch"
    dtypes = ("float32", "float16", "bfloat16")
    notes = (
        "torch eager; options: cuda_graph (whole frame captured and replayed; default on cuda), "
        "compile (torch.compile per stage), deform_float32 (mixed-precision deform), triton (our Triton kernels "
        "for the stages, 5 launches a frame, cuda). Compute dtype = "
        "storage dtype, rotations included. GEMMs via torch.addmm/mm (cuBLAS on GPU): MLP, PCA decode, "
        "skin-weight blend, key distances. Deform runs vertex-major (N, 3, P) in a frame centred on the "
        "rest bounding box; normals by a padded face-incidence gather per weld id (deterministic, no "
        "atomics). Eager temporaries preallocated. cloth_step: float64 XPBD, colours vectorised over batch"
    )
    # Known conformance failures: none with the default options (see OPTIONS["deform_float32"]).
    runtime_class = TorchRuntime
    xfail: dict = {}

    @classmethod
    def framework_version(cls) -> str:
        import torch

        return str(torch.__version__)

    def devices(self):
        import torch

        return ("cpu", "cuda") if torch.cuda.is_available() else ("cpu",)

    def cloth_solver(self, model, device="cpu"):
        self.require("cloth_step", device)
        return TorchClothSolver(model, device)

