"""numba: compiled CPU kernels, parallel over poses, cached compilation."""

from __future__ import annotations

import numpy as np

from swishbench.backends.base import Backend, ClothSolver


class NumbaClothSolver(ClothSolver):
    def __init__(self, model, device="cpu"):
        super().__init__(model, device)
        from swishbench.kernels import xpbd_numba

        self._frame = xpbd_numba.frame
        s = model.settings
        dt = model.dt
        self._args = (
            np.ascontiguousarray(model.inv_mass), model.pinned, model.constraints, model.rest_length,
            model.compliance / (dt * dt), model.colour_offsets, model.capsule_radii,
            np.ascontiguousarray(model.box_half).reshape(-1, 3),
        )
        self._gravity = np.asarray(s.gravity, dtype=np.float64)

    def frame(self, x, v, kinematics, damping):
        k, s, dt = kinematics, self.model.settings, self.model.dt
        self._frame(x, v, *self._args, k["pins"], k["capsules"], k["box_centers"], k["box_rot"],
                    dt, max(0.0, 1.0 - damping * dt), self._gravity, s.iterations, s.thickness, s.friction)


class NumbaBackend(Backend):
    name = "numba"
    dtypes = ("float64",)

    @classmethod
    def framework_version(cls) -> str:
        import numba

        return numba.__version__

    def cloth_solver(self, model, device="cpu"):
        self.require("cloth_step", device)
        return NumbaClothSolver(model)
