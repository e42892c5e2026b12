"""How far a backend of each dtype may stray from the float64 reference at ordinary poses
(the stress map's defined behaviour), and the cells of a stress result that break it."""

from __future__ import annotations

# Bounds a backend must stay within (max over a case's players) at ordinary poses, per
# dtype (docs/reference/tolerances.md is generated from them; checked by tests/test_stress.py on every CPU backend).
BOUNDS = {
    "float64": {"positions_mm": 1e-6, "normals_deg": 1e-5, "textures_deg": 1e-6, "weights_rel": 1e-9},
    "float32": {"positions_mm": 2e-3, "normals_deg": 0.05, "textures_deg": 1e-3, "weights_rel": 2e-4},
    "float16": {"positions_mm": 0.05, "normals_deg": 0.2, "textures_deg": 0.1, "weights_rel": 3e-2},
    "bfloat16": {"positions_mm": 0.3, "normals_deg": 1.5, "textures_deg": 0.8, "weights_rel": 1e-1},
}
# The temporal filter accumulates one rounding per frame: over 1000 frames at decay 0.999
# the texture may drift by this much more (deg) than a single frame's bound.
# (Half runtimes keep the texture in float32 at such a decay: backends.base.filter_resolves;
# before that, float16 drifted 0.86 deg and bfloat16 7.2 deg.)
TEMPORAL_DRIFT_DEG = {"float64": 1e-6, "float32": 0.01, "float16": 0.01, "bfloat16": 0.01}


def disagreements(result: dict) -> list[dict]:
    """Cells that break the defined behaviour: not finite where the reference is, a refused
    input accepted (or the reverse), or outside the per-dtype bounds at ordinary poses."""
    return [c for c in result["cells"] if not c.get("agrees", True) or c.get("within_bounds") is False]


