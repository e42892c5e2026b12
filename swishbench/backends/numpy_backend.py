"""numpy float64: the reference backend (the oracle)."""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Backend, ClothSolver, Runtime
from swishbench.errors import SwishbenchError
from swishbench.kernels import runtime_numpy as ref
from swishbench.kernels import xpbd_numpy


class NumpyClothSolver(ClothSolver):
    def frame(self, x, v, kinematics, damping):
        steps = kinematics["pins"].shape[0] - 1
        for s in range(steps):
            before = {k: a[s] for k, a in kinematics.items()}
            after = {k: a[s + 1] for k, a in kinematics.items()}
            xpbd_numpy.substep(x, v, self.model, before, after, self.model.dt, damping)


class HostRuntime(Runtime):
    """A runtime whose buffers are host numpy arrays of ``self.np_dtype``: those its
    layout needs, each for the players that use it."""

    np_dtype = np.float64

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        m, dt = self.model, self.np_dtype
        h, w = m.map_shape
        n = len(m.rest)
        shapes = {"rotations": (4, 4), "weights": (m.components,), "offsets": (n, 3), "positions": (n, 3),
                  "normals": (n, 3), "index": (), "textures": (h, w, 2)}
        self.buffers = {name: np.zeros((p,) + shapes[name], np.int64 if name == "index" else dt)
                        for name, p in self.layout.buffers().items()}
        for key, arr in self.buffers.items():
            self.allocations.record_per_player(key, arr.nbytes, len(arr))
        size = np.dtype(dt).itemsize
        constants = {
            "db": lambda: m.vq_codebook.nbytes + m.vq_indices.nbytes,
            "keys": lambda: m.db_keys.size * size,
            "basis": lambda: (m.pca_basis.size + m.pca_mean.size) * size,
            "mlp": lambda: sum(a.size for a in m.net_weights + m.net_biases) * size,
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
        q = ref.validate_rotations(rotations, stage="set_rotations")
        if q.shape[0] != self.players:
            raise SwishbenchError(f"set_rotations: rotations are for {q.shape[0]} players, the runtime has {self.players}")
        if "rotations" in self.buffers:
            self.buffers["rotations"][...] = q

    def read(self, name):
        return self.buffer(name).copy()

    def write(self, name, value):
        self.buffer(name)[...] = value

    def host_view(self, name):
        return self.buffer(name)

    def upload(self, name, host):
        np.copyto(self.buffer(name), host, casting="unsafe")  # one cast, no float64 detour

    def inputs(self, stage):
        """The rows of rotations and weights that ``stage`` reads (views)."""
        span = self.layout.span(stage)
        return self.buffer("rotations")[span] if stage != "select" else None, self.buffer("weights")[span]


class NumpyRuntime(HostRuntime):
    """The reference stages, straight from :mod:`swishbench.kernels.runtime_numpy`."""

    def inference(self):
        b = self.buffers
        self.buffer("weights")[...] = ref.inference(b["rotations"], self.model, self.drama)

    def deform(self):
        b, m = self.buffers, self.model
        rotations, weights = self.inputs("deform")
        self.buffer("offsets")[...] = ref.decode_offsets(weights, m)
        pos, nrm = ref.deform(weights, rotations, m, offsets=b["offsets"])
        b["positions"][...], b["normals"][...] = pos, nrm

    def select(self):
        self.buffer("index")[...] = ref.select(self.inputs("select")[1], self.model.db_keys)

    def unpack(self):
        b = self.buffers
        self.buffer("textures")[...] = ref.unpack(b["index"], self.model, b["textures"], self.decay)


class NumpyBackend(Backend):
    name = "numpy"
    dtypes = ("float64",)
    notes = "float64 reference (the oracle)"

    @classmethod
    def framework_version(cls) -> str:
        return np.__version__

    def cloth_solver(self, model, device="cpu"):
        self.require("cloth_step", device)
        return NumpyClothSolver(model, device)

    def runtime(self, model, device="cpu", dtype="float64", players=1, **kwargs):
        self.require("inference", device, dtype)
        return NumpyRuntime(self, model, device, dtype, players, **kwargs)
