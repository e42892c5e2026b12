"""numpy float64: the reference backend (the oracle)."""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Backend, ClothSolver, HostRuntime, row_blocks  # noqa: F401 (HostRuntime: once imported from here)
from swishbench.kernels import numpy_dynamics as ref_dynamics
from swishbench.kernels import numpy_runtime as ref
from swishbench.kernels import numpy_xpbd


class NumpyClothSolver(ClothSolver):
    def frame(self, x, v, kinematics, damping):
        steps = kinematics["pins"].shape[0] - 1
        for s in range(steps):
            before = {k: a[s] for k, a in kinematics.items()}
            after = {k: a[s + 1] for k, a in kinematics.items()}
            numpy_xpbd.substep(x, v, self.model, before, after, self.model.dt, damping)


ROWS = 512  # players a reference call sees at once: its float64 temporaries stay ~100 MB at any count


class NumpyRuntime(HostRuntime):
    """The reference stages, straight from :mod:`swishbench.kernels.numpy_runtime`, called
    on ``ROWS`` players at a time (each player's result is independent of the others; a
    whole 16384-player frame at once would hold gigabytes of per-vertex temporaries)."""

    OPTIONS = ()  # none

    def inference(self):
        b, out = self.buffers, self.buffer("weights")
        for r in row_blocks(len(out), ROWS):
            out[r] = ref.inference(b["rotations"][r], self.model, self.drama)

    def dynamics(self):
        rotations, weights, state = self.dynamics_rows()
        for r in row_blocks(len(weights), ROWS):
            weights[r], state[r] = ref_dynamics.dynamics(rotations[r], weights[r], state[r], self.model.dynamics)

    def deform(self):
        b, m = self.buffers, self.model
        rotations, weights = self.inputs("deform")
        offsets = self.buffer("offsets")
        for r in row_blocks(len(weights), ROWS):
            offsets[r] = ref.decode_offsets(weights[r], m)
            b["positions"][r], b["normals"][r] = ref.deform(weights[r], rotations[r], m, offsets=offsets[r])

    def select(self):
        out, weights = self.buffer("index"), self.inputs("select")[1]
        for r in row_blocks(len(weights), ROWS):
            out[r] = ref.select(weights[r], self.model.db_keys)

    def unpack(self):
        b, out = self.buffers, self.buffer("textures")
        for r in row_blocks(len(out), ROWS):
            out[r] = ref.unpack(b["index"][r], self.model, out[r], self.decay)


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


