"""Tools for testing backends: random models and the conformance suite (see
:mod:`swishbench.testing.conformance`). Importing this needs pytest only for
:func:`conformance_params`."""

from swishbench.testing.conformance import TOLERANCES, Case, check_stage, conformance_cases, conformance_params
from swishbench.testing.models import random_model, random_rotations, random_textures

__all__ = ["TOLERANCES", "Case", "check_stage", "conformance_cases", "conformance_params",
           "random_model", "random_rotations", "random_textures"]
