"""The backend contract: what a compute backend provides to the pipeline.

A backend is a small class whose framework is imported only when the backend is used
(never at module import of :mod:`swishbench`). It provides

- the **cloth solver step** used by the bake (:meth:`Backend.cloth_solver`), and
- a **runtime** (:meth:`Backend.runtime`): Swish's four stages on one device and dtype,
  over a fixed number of players, with every buffer it allocates tracked by name.

Arrays cross the contract as numpy arrays on the host; inside a runtime they live on its
device ("device arrays" below are whatever the framework uses). Stage names are the same
on every backend: ``cloth_step``, ``inference``, ``deform``, ``select``, ``unpack``, and
``dynamics`` (the secondary-motion stage, between inference and deform, for the players that
opt in; kernels/numpy_dynamics.py).
"""

from __future__ import annotations

import functools
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from swishbench.backends.aligned import Arena
from swishbench.errors import PoseError, SwishbenchError
from swishbench.kernels.numpy_dynamics import state_width
from swishbench.kernels.numpy_runtime import UNIT_NORM2, validate_rotations
from swishbench.rig import SPINE_JOINTS

STAGES = ("cloth_step", "inference", "dynamics", "deform", "select", "unpack")
# Swish's four stages: every runtime has them, and a placement places them.
RUNTIME_STAGES = ("inference", "deform", "select", "unpack")
# The secondary-motion stage: it adds the dynamic residual to the weights of the players that
# opt in (Layout.dynamic), after inference and before anything reads the weights; it runs
# where inference runs. A runtime of a backend without it is built only for layouts without it.
DYNAMICS = "dynamics"
FRAME_STAGES = ("inference", DYNAMICS, "deform", "select", "unpack")  # a frame's order
DTYPES = ("float64", "float32", "float16", "bfloat16")
# The names every runtime gives its buffers, so the harness can line backends up; the
# first three are the paper's Major Allocations.
ALLOCATION_NAMES = {
    "db": "Normal map DB (VQ codebook + indices)",
    "textures": "Normal output (per player)",
    "offsets": "Vertex offsets (per player)",
    "positions": "Skinned positions (per player)",
    "normals": "Vertex normals (per player)",
    "rotations": "Rotations (per player)",
    "weights": "PCA weights (per player)",
    "index": "Selected map index (per player)",
    "state": "Dynamics state (per dynamic player)",
    "dynamics": "Dynamics model weights + normalisation",
    "basis": "PCA mean + basis",
    "mlp": "SwishNet weights + normalisation",
    "keys": "Normal map DB keys",
    "mesh": "Mesh constants (rest, faces, weld, skin weights)",
    "workspace": "Workspace (stage temporaries)",
    "graph": "CUDA graph private pool",
}


# Buffers whose values need float32 whatever the runtime dtype (float16 and bfloat16
# runtimes store them wider): world-space positions near 1.3 m (the spacing of float16
# there is ~1 mm, of bfloat16 ~8 mm: measured 0.51 / 4.0 mm from float64 at every pose) and
# the input rotations (a bfloat16 quaternion is ~0.2 deg off, compounding over 4 joints).
# Everything else fits its dtype: rest-frame offsets (mm to cm), unit normals, weights,
# textures in [-1, 1].
# The dynamics state holds the last frames' features, whose differences are the bones'
# velocities: in float16 a feature near 1 rad is 0.5 mrad coarse, 0.03 rad/s at 60 fps, so
# it is kept in float32 too.
WIDE_BUFFERS = ("rotations", "positions", "state")
HALF_DTYPES = ("float16", "bfloat16")
# The temporal filter's state is the texture itself: each frame adds (1 - decay) x the
# change. Stored in a half type, an increment below half a unit in the last place of the
# texels (|x| in [0.5, 1)) is rounded away and the texture freezes short of its target
# (measured over 1000 frames at decay 0.999: 0.86 deg off in float16, 7.2 deg in
# bfloat16). So a half runtime keeps its textures in float32 when the filter cannot
# resolve one step of the RG8 codebook: (1 - decay) x 2/255 < half an ulp.
CODEBOOK_STEP = 2.0 / 255.0
HALF_ULP_BELOW_ONE = {"float16": 2.0 ** -12, "bfloat16": 2.0 ** -9}


def filter_resolves(dtype: str, decay: float) -> bool:
    """Whether textures of ``dtype`` can carry the temporal filter at ``decay``."""
    return decay == 0.0 or (1.0 - decay) * CODEBOOK_STEP >= HALF_ULP_BELOW_ONE.get(dtype, 0.0)


def buffer_shapes(vertices: int, map_shape: tuple[int, int], components: int) -> dict[str, tuple[int, ...]]:
    """One player's shape of each per-player buffer (the contract's names): every backend
    allocates these, and the memory model counts them."""
    h, w = map_shape
    return {"rotations": (4, 4), "weights": (components,), "offsets": (vertices, 3), "positions": (vertices, 3),
            "normals": (vertices, 3), "index": (), "textures": (h, w, 2), "state": (state_width(components),)}


def buffer_dtype(name: str, dtype: str, decay: float = 0.0) -> str:
    """The storage dtype of per-player buffer ``name`` in a runtime of ``dtype`` and
    temporal-filter ``decay``."""
    if name == "index":
        return "int"
    if dtype in HALF_DTYPES and (name in WIDE_BUFFERS or (name == "textures" and not filter_resolves(dtype, decay))):
        return "float32"
    return dtype


@functools.cache
def compiled_normaliser():
    """numba's compiled rotation check (kernels/numba_rotations.py) if numba is installed,
    else None: runtimes of any backend use it for the per-frame host check. Loaded on the
    first frame, never at ``import swishbench``."""
    try:
        from swishbench.kernels.numba_rotations import normalise_rotations
    except ImportError:
        return None
    return normalise_rotations


class CapabilityError(SwishbenchError):
    """A backend was asked for a device, dtype or stage it does not have."""


# ----------------------------------------------------------------------------- bake
class ClothSolver(ABC):
    """Advances a batch of independent pose simulations of one cloth model."""

    def __init__(self, model, device: str = "cpu"):
        self.model = model
        self.device = device

    @abstractmethod
    def frame(self, x: np.ndarray, v: np.ndarray, kinematics: Mapping[str, np.ndarray], damping: float) -> None:
        """Advance x, v (B, N, 3) float64 host arrays in place by one frame, damping
        velocities at ``damping`` [1/s].

        ``kinematics`` holds the kinematic state at the S+1 substep boundaries of the
        frame (S = model.settings.substeps): ``pins`` (S+1, B, Np, 3), ``capsules``
        (S+1, B, Cc, 2, 3), ``box_centers`` (S+1, B, Cb, 3), ``box_rot`` (S+1, B, Cb, 3, 3).
        """

    # A simulation of many frames: ``begin(x, v)``, ``step(kinematics, damping)`` per frame,
    # ``end()``. Here each step is a frame() on the host arrays; a device solver overrides
    # them to keep x, v on its device between frames (one upload, one download a protocol).
    def begin(self, x: np.ndarray, v: np.ndarray) -> None:
        """Start a simulation from x, v (B, N, 3) float64 host arrays (advanced in place)."""
        self._state = (x, v)

    def step(self, kinematics: Mapping[str, np.ndarray], damping: float) -> None:
        """Advance the simulation begun by :meth:`begin` by one frame (as :meth:`frame`)."""
        self.frame(*self._state, kinematics, damping)

    # The protocol's kinematics computed by the solver on its device (run_protocol asks
    # bind_kinematics first): pose_targets(angles (B, 4, 2)) after begin(), then
    # step_blend(blend (S+1,), damping) a frame, whose kinematic state at substep boundary
    # s is that of the poses angles * blend[s] (AssetSetup.kinematics, pins pushed out).
    def bind_kinematics(self, setup) -> bool:
        """Whether this solver poses the kinematics itself, bound to ``setup``'s rig and
        colliders (False: the host computes each frame's, and :meth:`step` takes them)."""
        return False

    def pose_targets(self, angles: np.ndarray) -> None:
        raise NotImplementedError(f"{type(self).__name__} does not pose kinematics on its device")

    def step_blend(self, blend: np.ndarray, damping: float) -> None:
        raise NotImplementedError(f"{type(self).__name__} does not pose kinematics on its device")

    def positions(self) -> np.ndarray:
        """A host copy of the current positions (B, N, 3)."""
        return self._state[0].copy()

    def end(self) -> tuple[np.ndarray, np.ndarray]:
        """Finish: the host arrays given to :meth:`begin`, holding the final x, v."""
        return self._state


# ----------------------------------------------------------------------------- runtime
@dataclass
class Allocation:
    """One tracked buffer (or a group of equal buffers): ``count`` x ``single_bytes``."""

    name: str
    single_bytes: int
    count: int = 1
    stage: str = ""

    @property
    def total_bytes(self) -> int:
        return self.single_bytes * self.count


@dataclass
class AllocationTracker:
    """Every buffer a runtime allocates is recorded here, with a name and its bytes."""

    entries: list[Allocation] = field(default_factory=list)

    def record(self, key: str, single_bytes: int, count: int = 1, stage: str = "") -> None:
        """Record buffer ``key`` (a key of ALLOCATION_NAMES, or a free-form name)."""
        self.entries.append(Allocation(ALLOCATION_NAMES.get(key, key), int(single_bytes), int(count), stage))

    def record_per_player(self, key: str, array_nbytes: int, players: int, stage: str = "") -> None:
        """A (P, ...) buffer: recorded as ``players`` allocations of one player's slice."""
        self.record(key, array_nbytes // players, players, stage)

    @property
    def total_bytes(self) -> int:
        return sum(a.total_bytes for a in self.entries)


@dataclass(frozen=True)
class Layout:
    """Which of a runtime's players use which stage, and which stages it runs.

    Players are ordered so that every stage works on one contiguous range: the first
    ``mesh`` players need mesh deformation, the last ``normals`` need normal maps (a
    "full" player is in both ranges, so ``mesh + normals >= players``). Inference runs
    for all. ``dynamic`` players from ``dynamic_start`` (inside the mesh range) run the
    ``dynamics`` stage (default none). A stage with no players does not run, and a buffer
    no stage of ``stages`` writes or reads is not allocated: a runtime models only what its
    players use. Mixed placements give each part the stages it runs (``stages``).
    """

    players: int
    mesh: int
    normals: int
    stages: tuple[str, ...] = FRAME_STAGES
    dynamic: int = 0
    dynamic_start: int = 0

    @classmethod
    def full(cls, players: int) -> "Layout":
        return cls(players, players, players)

    def __post_init__(self):
        p, m, n = self.players, self.mesh, self.normals
        if p < 1:
            raise SwishbenchError(f"runtime: players must be >= 1, got {p}")
        if not (0 <= m <= p and 0 <= n <= p and m + n >= p):
            raise SwishbenchError(f"runtime layout: mesh players ({m}) and normal-map players ({n}) must each be "
                                  f"in [0, {p}] and together cover all {p} players")
        d, d0 = self.dynamic, self.dynamic_start
        if not (d >= 0 and d0 >= 0 and d0 + d <= m):
            raise SwishbenchError(f"runtime layout: the {d} dynamic players from row {d0} must lie among the {m} mesh "
                                  "players (dynamics changes the mesh; a normals-only player has none)")
        bad = [s for s in self.stages if s not in FRAME_STAGES]
        if bad:
            raise SwishbenchError(f"runtime layout: unknown stage(s) {', '.join(bad)}; stages: {', '.join(FRAME_STAGES)}")
        # Stages without players are dropped; the order is always the frame's.
        object.__setattr__(self, "stages", tuple(s for s in FRAME_STAGES if s in self.stages and self.count(s) > 0))

    def count(self, stage: str) -> int:
        """Players a stage works on."""
        return {"inference": self.players, "deform": self.mesh, DYNAMICS: self.dynamic}.get(stage, self.normals)

    def span(self, stage: str) -> slice:
        """The players (rows of ``rotations``/``weights``) a stage reads."""
        if stage == "deform":
            return slice(0, self.mesh)
        if stage == DYNAMICS:
            return slice(self.dynamic_start, self.dynamic_start + self.dynamic)
        if stage in ("select", "unpack"):
            return slice(self.players - self.normals, self.players)
        return slice(0, self.players)

    def runs(self, stage: str) -> bool:
        return stage in self.stages

    def buffers(self) -> dict[str, int]:
        """Buffer name -> players it holds, for the buffers this layout needs."""
        runs = self.runs
        need = {
            "rotations": (runs("inference") or runs("deform") or runs(DYNAMICS), self.players),
            "weights": (runs("inference") or runs("deform") or runs("select") or runs(DYNAMICS), self.players),
            "offsets": (runs("deform"), self.mesh),
            "positions": (runs("deform"), self.mesh),
            "normals": (runs("deform"), self.mesh),
            "index": (runs("select") or runs("unpack"), self.normals),
            "textures": (runs("unpack"), self.normals),
            "state": (runs(DYNAMICS), self.dynamic),
        }
        return {name: count for name, (needed, count) in need.items() if needed}

    def constants(self) -> set[str]:
        """The model's constant groups this layout needs (keys of ALLOCATION_NAMES)."""
        groups = {"inference": ("mlp",), "deform": ("basis", "mesh"), "select": ("keys",), "unpack": ("db",),
                  DYNAMICS: ("dynamics",)}
        return {g for s in self.stages for g in groups[s]}


# A GPU timer's cold-cache flush rewrites four times the device's L2 (as triton's
# do_bench), every GPU timer by the same rule (torch's and warp's read the same L2 size:
# 60 MiB on an H200). Only where the L2 size cannot be read: 256 MiB, four times a 64 MiB
# L2 (the fallback torch's timer had).
FLUSH_L2_MULTIPLE = 4
FLUSH_BYTES_L2_UNKNOWN = 256 << 20


def row_blocks(players: int, size: int) -> list[slice]:
    """The rows ``0:players`` in blocks of at most ``size``: what a stage or a check works on at
    once to keep its temporaries bounded (each player's result does not depend on the others)."""
    return [slice(s, min(players, s + size)) for s in range(0, players, size)]


def gpu_flush_bytes(l2_bytes: int | None) -> int:
    """Bytes a GPU timer's :meth:`Timer.flush` rewrites for a device of ``l2_bytes`` of L2
    (None or 0: unknown)."""
    return FLUSH_L2_MULTIPLE * int(l2_bytes) if l2_bytes else FLUSH_BYTES_L2_UNKNOWN


def _no_wait() -> None:
    """A synchronise with nothing to wait for."""


class Timer:
    """Times one sample of a step on a runtime's device.

    ``start()`` and ``end()`` mark the sample; ``elapsed()`` returns its seconds (waiting for
    the device if it must). ``stop()`` is ``end()`` then ``elapsed()``. The calling thread's
    CPU time between ``start()`` and ``end()`` is the *issue* cost of the step: on a CPU
    runtime that is the work itself, on a GPU runtime ``end()`` only records an event, so
    the wait for the device is never in it.

    This base class is a host wall clock (``clock``, default ``time.perf_counter``) read
    after a device synchronise (``kind = "wall"``), right for CPU runtimes. GPU runtimes
    subclass it with device events (``kind = "events"``) and implement :meth:`hold` (queue
    device work ahead of the start marker, so the device is busy when the sample starts and
    the host's launch time does not count) and :meth:`flush` (evict the device cache before
    a cold-cache sample). ``min_sample_s``:
    the shortest sample the timer resolves without its own overhead mattering; the harness
    batches back-to-back calls of a step into one sample until it lasts that long.
    """

    kind = "wall"
    min_sample_s = 0.0
    flush_bytes = 8 << 20  # a CPU cold-cache sample first rewrites this much memory (past L1/L2)

    def __init__(self, synchronize: Callable[[], None] | None = None,
                 clock: Callable[[], float] = time.perf_counter):
        # ``synchronize``: waits for the runtime's device (None: nothing to wait for, e.g. a
        # host-only step); ``clock``: the wall clock read at the marks (tests inject a fake one).
        self._sync = synchronize or _no_wait
        self._clock = clock
        self._t0 = self._t1 = 0.0
        self._flush_buffer = None

    def start(self) -> None:
        self._sync()
        self._t0 = self._clock()

    def end(self) -> None:
        self._sync()
        self._t1 = self._clock()

    def elapsed(self) -> float:
        return self._t1 - self._t0

    def stop(self) -> float:
        self.end()
        return self.elapsed()

    def hold(self, seconds: float) -> None:
        """Keep the device busy for about ``seconds`` before the next sample (no-op on CPU)."""

    def flush(self) -> None:
        """Evict caches before a cold-cache sample (CPU: rewrite ``flush_bytes`` of memory)."""
        if self._flush_buffer is None:
            self._flush_buffer = np.empty(self.flush_bytes // 8)
        self._flush_buffer.fill(1.0)


class Runtime(ABC):
    """Swish's runtime stages for ``players`` players of one model, on one device/dtype.

    Construction uploads the model's constants and allocates the buffers its
    :class:`Layout` needs (all of them by default), recording each in
    :attr:`allocations`. The stages read and write the runtime's own device buffers
    (Pm = layout.mesh players, the first ones; Pn = layout.normals players, the last ones):

    - :meth:`set_rotations` copies host rotations (P, 4, 4) into the input buffer;
    - :meth:`inference` fills ``weights`` (P, K) from ``rotations``;
    - :meth:`deform` fills ``offsets``, ``positions`` and ``normals`` (Pm, N, 3) from the
      first Pm rows of ``weights`` and ``rotations``;
    - :meth:`select` fills ``index`` (Pn,) from the last Pn rows of ``weights``;
    - :meth:`unpack` blends the selected maps into ``textures`` (Pn, H, W, 2) in place.

    :meth:`read` returns any buffer as a host numpy array; :meth:`poison` fills every output
    buffer with NaN (index with -1) so that unwritten elements show in tests.

    A runtime writes the four stage methods, or one ``_run(stage)`` that the methods'
    defaults call. A subclass (a plugin reusing a built-in runtime) may override any stage
    method: its :meth:`frame` and :meth:`stage_sequence` steps then run the override (see
    :meth:`stage_overrides`). Where a frame replays a CUDA graph, the override is captured
    like the stage it replaces: its device work replays, host work inside it ran only
    while capturing (run with ``cuda_graph = false`` to time host work).
    """

    OUTPUTS = ("weights", "positions", "normals", "index", "textures")

    #: The options this runtime accepts (a mapping name -> meaning, or names); a key outside
    #: them is refused at construction, naming the known ones. None: not checked.
    OPTIONS: Mapping[str, str] | tuple[str, ...] | None = None

    def __init__(self, backend: "Backend", model, device: str, dtype: str, players: int,
                 drama: float = 1.0, decay: float = 0.0, options: Mapping[str, Any] | None = None,
                 layout: Layout | None = None):
        if players < 1:
            raise SwishbenchError(f"runtime: players must be >= 1, got {players}")
        layout = layout or Layout.full(players)
        if layout.players != players:
            raise SwishbenchError(f"runtime: the layout is for {layout.players} players, the runtime has {players}")
        self.layout = layout
        if not 0.0 <= decay < 1.0:
            raise SwishbenchError(f"runtime: temporal-filter decay must be in [0, 1), got {decay}")
        self.backend, self.model, self.device, self.dtype = backend, model, device, dtype
        self.players, self.drama, self.decay = players, float(drama), float(decay)
        if not (np.isfinite(self.drama) and self.drama >= 0.0):  # one check, one error, every backend
            raise PoseError(f"drama factor must be finite and >= 0, got {self.drama}")
        self.options = dict(options or {})
        problem = self.unknown_options(self.options)
        if problem:
            raise SwishbenchError(f"{getattr(backend, 'name', type(self).__name__)} runtime: {problem}")
        if layout.runs(DYNAMICS) and getattr(model, "dynamics", None) is None:
            raise SwishbenchError(f"runtime: {layout.dynamic} players run the dynamics stage, but the model of asset "
                                  f"'{getattr(model, 'asset', '?')}' has no dynamics model (it is learned from a bake "
                                  "with [dynamics] animations > 0)")
        cls = type(self)
        if cls._run is Runtime._run:  # no _run: every stage method the layout runs must be the runtime's own
            missing = [s for s in layout.stages if s not in cls.stage_overrides()]
            if missing:
                raise TypeError(f"{cls.__name__} implements neither {missing[0]}() nor _run(stage)")
        self.allocations = AllocationTracker()

    @classmethod
    def unknown_options(cls, options: Mapping[str, Any]) -> str | None:
        """What is wrong with ``options`` against :attr:`OPTIONS` ("unknown option(s) ...;
        known options: ..."), or None; a scene's options are checked by this too, when it loads."""
        if cls.OPTIONS is None:
            return None
        unknown = sorted(set(options) - set(cls.OPTIONS))
        if not unknown:
            return None
        return f"unknown option(s) {', '.join(unknown)}; known options: {', '.join(cls.OPTIONS) or 'none'}"

    # -- data movement ---------------------------------------------------------------
    def checked_rotations(self, rotations, into: np.ndarray | None = None) -> np.ndarray:
        """``set_rotations``' input, validated by the reference (a :class:`PoseError` naming
        the player and joint, or the player count) and normalised: float64 (P, 4, 4).

        ``into`` (an array of this runtime's rotations shape: its own buffer, or
        :meth:`rotation_scratch`): the common case (float64 input of that shape, every norm
        within the tolerance, w != 0) is checked and normalised into it in one compiled call
        where numba is installed (the reference's result bit for bit, ~2 us instead of ~15
        at 93 players), and ``into`` is returned. A float32 ``into`` (a GPU runtime's pinned
        staging) receives the float64 result rounded as a cast would round it. Anything else
        leaves ``into`` unwritten and takes the reference's path."""
        if (into is not None and isinstance(rotations, np.ndarray) and rotations.dtype == np.float64
                and rotations.shape == into.shape and into.shape[0] == self.players):
            normalise = compiled_normaliser()
            if normalise is not None and normalise(rotations, into, *UNIT_NORM2):
                return into
        q = validate_rotations(rotations, stage="set_rotations")
        if q.shape[0] != self.players:
            raise PoseError(f"set_rotations: rotations are for {q.shape[0]} players, the runtime has {self.players}")
        return q

    def rotation_scratch(self) -> np.ndarray:
        """A float64 array of this runtime's rotations shape for ``checked_rotations(into=)``
        (a runtime that casts the rotations on their way to its device); the caller copies
        it before the next frame."""
        if getattr(self, "_checked", None) is None:
            self._checked = np.empty((self.players, len(SPINE_JOINTS), 4))
        return self._checked

    @abstractmethod
    def set_rotations(self, rotations: np.ndarray) -> None:
        """Copy host rotations (P, 4, 4) to the device input buffer (validated on the host)."""

    @abstractmethod
    def read(self, name: str) -> np.ndarray:
        """A host copy of buffer ``name`` (one of OUTPUTS or ``rotations``), on every
        backend in one dtype: float64 (int64 for ``index``), whatever the storage (bfloat16
        has no numpy dtype, and tests compare against the float64 reference)."""

    @abstractmethod
    def write(self, name: str, value: np.ndarray) -> None:
        """Overwrite buffer ``name`` from a host array (tests feed stages their inputs)."""

    def read_rows(self, name: str, start: int, stop: int) -> np.ndarray:
        """:meth:`read` of players ``start:stop`` only: a check of 16384 players in bounded
        memory. This default reads the whole buffer; a runtime overrides it to copy the rows alone."""
        return self.read(name)[start:stop]

    def write_rows(self, name: str, start: int, value: np.ndarray) -> None:
        """:meth:`write` of players ``start:start + len(value)`` only. This default reads,
        changes and writes the whole buffer; a runtime overrides it to write the rows alone."""
        whole = self.read(name)
        whole[start:start + len(value)] = value
        self.write(name, whole)

    def has_buffer(self, name: str) -> bool:
        return name in self.layout.buffers()

    def missing_buffer(self, name: str) -> SwishbenchError:
        """The error for a buffer this runtime does not have (not in its layout, or unknown)."""
        have = ", ".join(self.layout.buffers())
        return SwishbenchError(f"{self.backend.name} runtime: no buffer '{name}' (stages {', '.join(self.layout.stages)} "
                               f"need only: {have})")

    def poison(self) -> None:
        for name in self.OUTPUTS:
            if not self.has_buffer(name):
                continue
            value = self.read(name)
            self.write(name, np.full_like(value, -1 if value.dtype.kind in "iu" else np.nan))

    def synchronize(self) -> None:
        """Wait for the device (no-op on CPU backends)."""

    def timer(self, step: str | None = None) -> Timer:
        """The timer of ``step``'s samples (a host wall clock after a synchronise here; GPU
        runtimes return device events)."""
        return Timer(self.synchronize)

    # -- stages ----------------------------------------------------------------------
    # Each stage method defaults to ``self._run(stage)``: a runtime that runs its stages by
    # name defines ``_run`` once; one that writes each stage defines the four methods. A
    # subclass of either may override any stage method, and that override is what the
    # runtime's frame and timed steps run (see :meth:`stage_overrides`).
    def inference(self) -> None:
        """Fill ``weights`` from ``rotations``."""
        self._run("inference")

    def dynamics(self) -> None:
        """Add the dynamic residual to the ``weights`` of the dynamic players, advancing their
        ``state`` (kernels/numpy_dynamics.py)."""
        self._run(DYNAMICS)

    def deform(self) -> None:
        """Fill ``offsets``, ``positions`` and ``normals`` of the mesh players."""
        self._run("deform")

    def select(self) -> None:
        """Fill ``index`` of the normal-map players."""
        self._run("select")

    def unpack(self) -> None:
        """Blend the selected maps into ``textures`` in place."""
        self._run("unpack")

    def _run(self, stage: str) -> None:
        """Run ``stage`` by name (for the stage methods' defaults); a runtime that defines
        every stage method itself needs none."""
        raise NotImplementedError(f"{type(self).__name__} implements neither {stage}() nor _run(stage)")

    @classmethod
    def stage_overrides(cls) -> tuple[str, ...]:
        """The stage methods (of FRAME_STAGES) ``cls`` or a base below :class:`Runtime`
        defines instead of the default ``_run(stage)`` dispatch.

        A runtime with fast paths that run its stages without their methods (numba's
        pre-bound kernels and one-call frame, CUDA graphs, a fused frame) routes these
        stages through their methods instead, so that a subclass's override is what its
        frame and its :meth:`stage_sequence` steps run, and timed; the stages not
        overridden keep the fast paths."""
        return tuple(s for s in FRAME_STAGES if getattr(cls, s) is not getattr(Runtime, s))

    def _stage_runner(self) -> Callable[[str], None]:
        """``run(stage)`` for a frame's eager steps: ``self._run`` itself where no stage
        method is overridden (the fast path, no extra call), else the stage method (an
        override, or the default that calls ``_run``)."""
        if not self.stage_overrides():
            return self._run
        return lambda stage: getattr(self, stage)()

    def reset_dynamics(self, start: int = 0, stop: int | None = None) -> None:
        """Mark dynamic players ``start:stop`` (rows of ``state``: player ``dynamic_start + i``)
        cold: their next frame restarts their history as if they had stood still in that
        pose (a player who appears mid-game, or respawns). A new runtime starts all cold."""
        if not self.has_buffer("state"):
            raise self.missing_buffer("state")
        stop = self.layout.dynamic if stop is None else stop
        if not 0 <= start <= stop <= self.layout.dynamic:
            raise SwishbenchError(f"reset_dynamics: rows {start}:{stop} are outside the {self.layout.dynamic} "
                                  "dynamic players")
        if stop > start:
            width = state_width(self.model.components)
            self.write_rows("state", start, np.zeros((stop - start, width)))

    def frame(self) -> None:
        """The whole runtime frame: inference -> dynamics -> deform -> select -> unpack (the
        layout's stages)."""
        for _, run in self.stage_sequence():
            run()

    def stage_sequence(self) -> list[tuple[str, Any]]:
        """The frame as (name, callable) steps, in order: what a harness times one by one.

        A GPU runtime that replays its frame as a CUDA graph returns each stage as the replay
        of that stage's own graph, so stage times and the frame's are measured alike
        (:meth:`step_mode` says which); the stage methods themselves stay eager."""
        return [(s, getattr(self, s)) for s in self.layout.stages]

    def compile_seconds(self) -> float:
        """Seconds spent compiling (JIT, torch.compile, graph capture) so far."""
        return 0.0

    # -- what a measurement needs to label its figures ----------------------------------
    def step_mode(self, step: str) -> str:
        """How :meth:`stage_sequence` runs ``step`` (a stage or ``frame``): ``host`` (CPU
        code), ``eager`` (device launches issued one by one) or ``graph`` (one CUDA-graph
        replay). Host runtimes are ``host``."""
        return "host"

    def launches(self, stage: str) -> int | None:
        """Device launches (kernels, copies, memsets; CPU: parallel regions) that one call of
        ``stage`` issues, for the launch-latency floor; None if the runtime cannot tell."""
        return None

    def compute_precision(self) -> dict[str, str]:
        """The arithmetic precision of each stage, which may differ from the storage dtype
        (e.g. float16 buffers computed in float32). Default: the runtime dtype."""
        return {s: self.dtype for s in self.layout.stages}

    def host_view(self, name: str) -> np.ndarray | None:
        """Buffer ``name`` itself (no copy) when it lives in host memory, else None. A
        transfer to another placement reads it in place, in its own dtype."""
        return None

    def upload(self, name: str, host: np.ndarray) -> None:
        """Copy a host array of any float dtype into buffer ``name`` (a transfer between
        placements). GPU runtimes stage it in pinned memory in their own dtype and copy it
        asynchronously; the default is :meth:`write`."""
        self.write(name, host)

    def send_staged(self) -> None:
        """Copy to the device now what :meth:`upload` and :meth:`set_rotations` staged for
        the next frame (a runtime whose frame graph does those copies itself, e.g. warp's
        ``upload_in_graph``; for the others, and by default, nothing is staged)."""


class Backend(ABC):
    """A compute backend. Subclasses set the class attributes and import lazily.

    A backend with runtime stages names its :class:`Runtime` subclass in
    ``runtime_class`` (and the options it takes in that class's ``OPTIONS``); the template
    :meth:`runtime` then does the checks every backend needs, in one place. The errors of
    the contract: :class:`CapabilityError` for what the backend cannot do (a stage, device,
    dtype, or a model it cannot run: :meth:`check_model`), raised before anything is
    built; :class:`~swishbench.errors.PoseError` for bad rotations or a bad drama factor
    (the base :class:`Runtime` checks both); :class:`~swishbench.errors.SwishbenchError`
    for bad arguments (players, layout, decay, unknown options). ``xfail`` maps a
    conformance case ``(stage, device, dtype)`` to the reason it is a known failure of
    this backend (:mod:`swishbench.testing.conformance` marks those cases xfail with the
    reason, so they are reported, not hidden). :meth:`Runtime.read` returns float64 (int64
    for ``index``) on every backend.
    """

    name: str = ""
    dtypes: tuple[str, ...] = ("float64",)
    stages: tuple[str, ...] = STAGES
    notes: str = ""
    runtime_class: type[Runtime] | None = None
    default_dtype: str = "float32"
    xfail: dict[tuple[str, str, str], str] = {}

    @classmethod
    @abstractmethod
    def framework_version(cls) -> str:
        """Version of the framework; raises (ImportError or anything) if unusable."""

    def devices(self) -> tuple[str, ...]:
        """Devices usable now, e.g. ("cpu",) or ("cpu", "cuda")."""
        return ("cpu",)

    def require(self, stage: str, device: str, dtype: str | None = None) -> None:
        """Raise :class:`CapabilityError` naming backend, stage and capability if missing."""
        if stage not in self.stages:
            raise CapabilityError(f"backend '{self.name}' has no stage '{stage}'; it implements {', '.join(self.stages)}")
        if device not in self.devices():
            raise CapabilityError(
                f"backend '{self.name}', stage '{stage}': device '{device}' is not available; "
                f"available devices: {', '.join(self.devices())}"
            )
        if dtype is not None and dtype not in self.dtypes:
            raise CapabilityError(
                f"backend '{self.name}', stage '{stage}': dtype '{dtype}' is not supported; "
                f"supported dtypes: {', '.join(self.dtypes)}"
            )

    # The precisions ``cloth_solver(..., precision=...)`` takes beyond its float64 default
    # (config key bake.precision); a backend that lists only float64 is never passed one.
    cloth_precisions: tuple[str, ...] = ("float64",)

    def cloth_solver(self, model, device: str = "cpu") -> ClothSolver:
        """A solver for ``model`` (a :class:`swishbench.pipeline.bake.cloth.ClothModel`)."""
        raise CapabilityError(f"backend '{self.name}' has no stage 'cloth_step'")

    def prepare_cloth_solver(self, device: str = "cpu", precision: str = "float64") -> None:
        """Load what :meth:`cloth_solver` needs that is not the model's (the framework's runtime,
        its kernels), so that a bake can do it on another thread while it builds the asset.
        Called at most once before :meth:`cloth_solver`; optional. Default: nothing."""

    def runtime(self, model, device: str = "cpu", dtype: str | None = None, players: int = 1, drama: float = 1.0,
                decay: float = 0.0, options: Mapping[str, Any] | None = None, layout: Layout | None = None) -> Runtime:
        """A :class:`Runtime` of ``model`` (a :class:`swishbench.pipeline.learn.model.SwishModel`)
        for ``players`` players (``layout``: which of them run which stage; default all).

        The template: every stage the layout runs is required on ``device`` in ``dtype``
        (default :attr:`default_dtype`), the model is checked (:meth:`check_model`), then
        :attr:`runtime_class` is built, which checks options, drama and decay."""
        if self.runtime_class is None:
            raise CapabilityError(f"backend '{self.name}' has no runtime stages")
        dtype = dtype or self.default_dtype
        layout = layout or Layout.full(players)
        for stage in layout.stages:
            self.require(stage, device, dtype)
        self.check_model(model)
        return self.runtime_class(self, model, device, dtype, players, drama=drama, decay=decay, options=options,
                                  layout=layout)

    def check_model(self, model) -> None:
        """Raise :class:`CapabilityError` for a model this backend cannot run (e.g. an
        activation it has no kernel for), before the runtime is built. Default: any."""

    def prepare(self, model, device: str = "cpu", dtype: str = "float32", players: int = 1, **kwargs) -> float:
        """Compile, ahead of :meth:`runtime` with the same arguments, what that runtime will
        run; returns the seconds spent. The harness calls it before it traces host memory
        (tracemalloc makes a JIT's allocation-heavy compile ~3x slower). Default: nothing."""
        return 0.0


class HostRuntime(Runtime):
    """The base of a CPU runtime: its buffers are host numpy arrays of ``self.np_dtype``
    (those its layout needs, each for the players that use it), allocations recorded
    under the contract's names, ``set_rotations`` validated by the reference
    (:func:`swishbench.kernels.numpy_runtime.validate_rotations`: a ``PoseError`` naming
    player and joint), ``read`` in float64 as on every backend. A subclass writes the stages
    (``inference``, ``deform``, ``select``, ``unpack``) in place into ``self.buffers``."""

    np_dtype = np.float64

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        m, dt = self.model, self.np_dtype
        shapes = buffer_shapes(len(m.rest), m.map_shape, m.components)
        self._arena = Arena()  # every process of this code lays its arrays out alike (backends.aligned)
        self.buffers = {name: self._arena.zeros((p,) + shapes[name], np.int64 if name == "index" else dt)
                        for name, p in self.layout.buffers().items()}
        for key, arr in self.buffers.items():
            self.allocations.record_per_player(key, arr.nbytes, len(arr))
        size = np.dtype(dt).itemsize
        constants = {
            "db": lambda: m.vq_codebook.nbytes + m.vq_indices.nbytes,
            "keys": lambda: m.db_keys.size * size,
            "basis": lambda: (m.pca_basis.size + m.pca_mean.size) * size,
            "mlp": lambda: sum(a.size for a in m.net_weights + m.net_biases) * size,
            "dynamics": lambda: m.dynamics.parameter_count() * size,
            "mesh": lambda: m.rest.nbytes + m.faces.nbytes + m.weld.nbytes + m.skin_weights.nbytes,
        }
        for key in constants:  # in a fixed order
            if key in self.layout.constants():
                self.allocations.record(key, constants[key]())

    def buffer(self, name):
        if name not in self.buffers:
            raise self.missing_buffer(name)
        return self.buffers[name]

    def set_rotations(self, rotations):
        q = self.checked_rotations(rotations)
        if "rotations" in self.buffers:
            self.buffers["rotations"][...] = q

    def read(self, name):
        return self.buffer(name).astype(np.int64 if name == "index" else np.float64)  # a copy

    def write(self, name, value):
        self.buffer(name)[...] = value

    def read_rows(self, name, start, stop):
        return self.buffer(name)[start:stop].astype(np.int64 if name == "index" else np.float64)

    def write_rows(self, name, start, value):
        self.buffer(name)[start:start + len(value)] = value

    def host_view(self, name):
        return self.buffer(name)

    def upload(self, name, host):
        np.copyto(self.buffer(name), host, casting="unsafe")  # one cast, no float64 detour

    def inputs(self, stage):
        """The rows of rotations and weights that ``stage`` reads (views)."""
        span = self.layout.span(stage)
        return self.buffer("rotations")[span] if stage != "select" else None, self.buffer("weights")[span]

    def dynamics_rows(self):
        """What the dynamics stage reads and writes: the dynamic players' rotations and
        weights (views), and the state."""
        rotations, weights = self.inputs(DYNAMICS)
        return rotations, weights, self.buffer("state")
