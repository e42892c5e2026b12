"""numpy float64: the reference backend (the oracle)."""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Backend, ClothSolver, Runtime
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
    """A runtime whose buffers are host numpy arrays of ``self.np_dtype``."""

    np_dtype = np.float64

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        m, p, dt = self.model, self.players, self.np_dtype
        h, w = m.map_shape
        n = len(m.rest)
        self.buffers = {
            "rotations": np.zeros((p, 4, 4), dt),
            "weights": np.zeros((p, m.components), dt),
            "offsets": np.zeros((p, n, 3), dt),
            "positions": np.zeros((p, n, 3), dt),
            "normals": np.zeros((p, n, 3), dt),
            "index": np.zeros(p, np.int64),
            "textures": np.zeros((p, h, w, 2), dt),
        }
        for key, arr in self.buffers.items():
            self.allocations.record_per_player(key, arr.nbytes, p)
        track = self.allocations.record
        track("db", m.vq_codebook.nbytes + m.vq_indices.nbytes)
        track("keys", m.db_keys.size * np.dtype(dt).itemsize)
        track("basis", (m.pca_basis.size + m.pca_mean.size) * np.dtype(dt).itemsize)
        track("mlp", sum(a.size for a in m.net_weights + m.net_biases) * np.dtype(dt).itemsize)
        track("mesh", m.rest.nbytes + m.faces.nbytes + m.weld.nbytes + m.skin_weights.nbytes)

    def set_rotations(self, rotations):
        self.buffers["rotations"][...] = ref.validate_rotations(rotations, stage="set_rotations")

    def read(self, name):
        return self.buffers[name].copy()

    def write(self, name, value):
        self.buffers[name][...] = value


class NumpyRuntime(HostRuntime):
    """The reference stages, straight from :mod:`swishbench.kernels.runtime_numpy`."""

    def inference(self):
        b = self.buffers
        b["weights"][...] = ref.inference(b["rotations"], self.model, self.drama)

    def deform(self):
        b, m = self.buffers, self.model
        b["offsets"][...] = ref.decode_offsets(b["weights"], m)
        pos, nrm = ref.deform(b["weights"], b["rotations"], m, offsets=b["offsets"])
        b["positions"][...], b["normals"][...] = pos, nrm

    def select(self):
        self.buffers["index"][...] = ref.select(self.buffers["weights"], self.model.db_keys)

    def unpack(self):
        b = self.buffers
        b["textures"][...] = ref.unpack(b["index"], self.model, b["textures"], self.decay)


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
