"""numpy float64: the reference backend (the oracle)."""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Backend, ClothSolver, HostRuntime  # noqa: F401 (HostRuntime: once imported from here)
from swishbench.kernels import numpy_runtime as ref
from swishbench.kernels import numpy_xpbd


class NumpyClothSolver(ClothSolver):
    def frame(self, x, v, kinematics, damping):
        steps = kinematics["pins"].shape[0] - 1
        for s in range(steps):
            before = {k: a[s] for k, a in kinematics.items()}
            after = {k: a[s + 1] for k, a in kinematics.items()}
            numpy_xpbd.substep(x, v, self.model, before, after, self.model.dt, damping)


class NumpyRuntime(HostRuntime):
    """The reference stages, straight from :mod:`swishbench.kernels.numpy_runtime`."""

    OPTIONS = ()  # none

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
    runtime_class = NumpyRuntime
    default_dtype = "float64"

    @classmethod
    def framework_version(cls) -> str:
        return np.__version__

    def cloth_solver(self, model, device="cpu"):
        self.require("cloth_step", device)
        return NumpyClothSolver(model, device)


