"""The backend contract: what a compute backend provides to the pipeline.

A backend is a small class whose framework is imported only when the backend is used.
This issue defines the cloth solver step used by the bake; the runtime stages join the
same contract later. Arrays cross the contract as numpy float64 in the solver's units
(positions [m], velocities [m/s]).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Mapping

import numpy as np


class ClothSolver(ABC):
    """Advances a batch of independent pose simulations of one cloth model."""

    def __init__(self, model):
        self.model = model

    @abstractmethod
    def frame(self, x: np.ndarray, v: np.ndarray, kinematics: Mapping[str, np.ndarray], damping: float) -> None:
        """Advance x, v (B, N, 3) in place by one frame, damping velocities at ``damping`` [1/s].

        ``kinematics`` holds the kinematic state at the S+1 substep boundaries of the
        frame (S = model.settings.substeps): ``pins`` (S+1, B, Np, 3), ``capsules``
        (S+1, B, Cc, 2, 3), ``box_centers`` (S+1, B, Cb, 3), ``box_rot`` (S+1, B, Cb, 3, 3).
        """


class Backend(ABC):
    """A compute backend. Subclasses set ``name`` and import their framework lazily."""

    name: str = ""
    devices: tuple[str, ...] = ("cpu",)
    dtypes: tuple[str, ...] = ("float64",)
    stages: tuple[str, ...] = ("cloth_step",)

    @classmethod
    @abstractmethod
    def framework_version(cls) -> str:
        """Version of the framework; raises ImportError (or any error) if unusable."""

    @abstractmethod
    def cloth_solver(self, model) -> ClothSolver:
        """A solver for ``model`` (a :class:`swishbench.pipeline.cloth.ClothModel`)."""
