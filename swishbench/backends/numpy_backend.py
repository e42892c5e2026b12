"""numpy float64: the reference backend (the oracle)."""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Backend, ClothSolver
from swishbench.kernels import xpbd_numpy


class NumpyClothSolver(ClothSolver):
    def frame(self, x, v, kinematics, damping):
        steps = kinematics["pins"].shape[0] - 1
        for s in range(steps):
            before = {k: a[s] for k, a in kinematics.items()}
            after = {k: a[s + 1] for k, a in kinematics.items()}
            xpbd_numpy.substep(x, v, self.model, before, after, self.model.dt, damping)


class NumpyBackend(Backend):
    name = "numpy"

    @classmethod
    def framework_version(cls) -> str:
        return np.__version__

    def cloth_solver(self, model):
        return NumpyClothSolver(model)
