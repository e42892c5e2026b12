"""The ``swishbench.run/1`` JSON schema (versioned; documented in the README).

A change that removes or renames a field, or changes its meaning, is a new version
(``swishbench.run/2``); adding optional fields is not. :func:`validate` is run on every
result before it is written.
"""

from __future__ import annotations

import json

SCHEMA_ID = "swishbench.run/1"

_num = {"type": "number"}
_num_or_null = {"type": ["number", "null"]}
_int = {"type": "integer", "minimum": 0}

ALLOCATION = {
    "type": "object",
    "required": ["name", "single_bytes", "count", "total_bytes"],
    "properties": {"name": {"type": "string"}, "single_bytes": _int, "count": _int, "total_bytes": _int},
}

STAGE = {
    "type": "object",
    "required": ["stage", "device", "players", "per_player_us", "median_us", "iqr_us", "p95_us"],
    "properties": {
        "stage": {"type": "string", "description": "inference, deform, select, unpack, a transfer, or frame"},
        "device": {"type": "string", "description": "backend:device the step ran on"},
        "players": {"type": "integer", "minimum": 1, "description": "players that use the stage"},
        "per_player_us": {**_num, "description": "median_us / players"},
        "median_us": _num, "iqr_us": _num, "p95_us": _num, "reps": _int,
        "thread_median_us": {**_num, "description": "calling thread's CPU time (the paper's dispatch cost)"},
        "thread_per_player_us": _num,
        "roofline": {"type": "object", "properties": {"bytes": _num, "flops": _num, "bandwidth_fraction": _num,
                                                      "compute_fraction": _num}},
    },
}

ACCURACY = {
    "type": ["object", "null"],
    "required": ["vertex_rmse_mm", "vertex_max_mm", "normal_mean_deg"],
    "properties": {
        "test_poses": _int, "vertex_rmse_mm": _num_or_null, "vertex_max_mm": _num_or_null,
        "normal_mean_deg": _num_or_null, "normal_max_deg": _num_or_null,
        "reference_deviation": {"type": "object"},
    },
}

BACKEND = {
    "type": "object",
    "required": ["name", "device", "stages", "allocations", "accuracy", "compile_s"],
    "properties": {
        "name": {"type": "string"}, "device": {"type": "string"},
        "placement": {"type": "object", "additionalProperties": {"type": "string"}},
        "precision": {"type": "object", "additionalProperties": {"type": "string"}},
        "stages": {"type": "array", "items": STAGE, "minItems": 1},
        "allocations": {"type": "array", "items": ALLOCATION},
        "accuracy": ACCURACY,
        "compile_s": {**_num, "description": "JIT, torch.compile and CUDA-graph capture seconds, never in stage times"},
        "warmup_s": _num,
        "memory_check": {"type": "array"},
    },
}

RUN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swishbench run result",
    "type": "object",
    "required": ["schema", "machine", "scene", "backends"],
    "properties": {
        "schema": {"const": SCHEMA_ID},
        "created": {"type": "string"},
        "machine": {"type": "object", "required": ["cpu", "python"],
                    "properties": {"cpu": {"type": "string"}, "gpu": {"type": ["array", "null"]},
                                   "python": {"type": "string"}}},
        "scene": {"type": "object", "required": ["name", "players", "assets"]},
        "artifacts": {"type": "array"},
        "memory_model": {"type": "object", "properties": {"rows": {"type": "array", "items": {
            "type": "object", "required": ["name", "single_bytes", "count", "total_bytes"]}}}},
        "backends": {"type": "array", "items": BACKEND, "minItems": 1},
        "sweep": {"type": "array", "items": {"type": "object", "required": ["players", "backends"],
                                             "properties": {"players": _int,
                                                            "backends": {"type": "array", "items": BACKEND}}}},
    },
}

PLAN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swishbench plan",
    "type": "object",
    "required": ["schema", "scene", "assets", "stages", "allocations"],
    "properties": {
        "schema": {"const": "swishbench.plan/1"},
        "assets": {"type": "array"},
        "stages": {"type": "array"},
        "allocations": {"type": "array", "items": ALLOCATION},
    },
}


def validate(result: dict, schema: dict = RUN_SCHEMA) -> None:
    """Raise ``jsonschema.ValidationError`` if ``result`` does not follow the schema."""
    import jsonschema

    jsonschema.validate(json.loads(json.dumps(result)), schema)
