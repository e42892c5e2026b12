"""The ``swishbench.run/2`` JSON schema (versioned; docs/reference/schemas.md is generated from it).

A change that removes or renames a field, or changes its meaning, is a new version; adding
optional fields is not. :func:`validate` is run on every result before it is written.

Version 2 (this one) keeps every raw sample of every step (``samples_us``), labels each
row with how it ran and was timed (``mode``, ``timer``), adds the process CPU time, the
host-bound latency and cold-cache samples, the per-column device memory, the machine
rates the rooflines used, the fixed/marginal cost fit of a player sweep and the
provenance (git commit). Its "device" time of a GPU step is measured with the queue full
(version 1's included the host's launch latency), and its ``frame`` step includes the
upload of the frame's rotations on every column. Version 1 files are still read by
:mod:`swishbench.harness.records.reader` (no raw samples).
"""

from __future__ import annotations

import json

SCHEMA_ID = "swishbench.run/2"
READABLE = ("swishbench.run/1", "swishbench.run/2")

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
        "mode": {"enum": ["host", "eager", "graph", "host + graph", "host + eager", "graph + host", "eager + host"],
                 "description": "CPU code, device launches one by one, or one CUDA-graph replay"},
        "timer": {"enum": ["wall", "cuda-events"], "description": "what timed the device samples"},
        "launches": {"type": ["integer", "null"], "description": "device launches (CPU: parallel regions) a call"},
        "inner": {"type": "integer", "minimum": 1, "description": "back-to-back calls per sample"},
        "hold_us": {**_num, "description": "device busy-wait queued before each sample (GPU)"},
        "thread_median_us": {**_num, "description": "issuing thread's CPU time, the wait excluded (dispatch)"},
        "thread_per_player_us": _num,
        "process_median_us": {**_num, "description": "CPU time of every thread of the process"},
        "process_per_player_us": _num,
        "latency_median_us": {**_num, "description": "host wall time from an idle device to the end (GPU)"},
        "cold_median_us": {**_num, "description": "device time after a cache flush"},
        "samples_us": {"type": "object", "description": "every sample [us] per kind",
                       "properties": {k: {"type": "array", "items": _num}
                                      for k in ("device", "thread", "process", "latency", "cold")},
                       "additionalProperties": False},
        "roofline": {"type": "object", "properties": {
            "bytes": _num, "flops": _num, "bandwidth_fraction": _num, "compute_fraction": _num_or_null,
            "working_set": {"enum": ["cache", "llc", "dram"]}, "valid": {"type": "boolean"}, "floor_us": _num,
            "launches": _int, "rates": {"type": "string", "description": "key of the run's rates"}}},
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
        "compute_precision": {"type": "object", "additionalProperties": {"type": "string"}},
        "device_memory": {"type": ["object", "null"], "description": "the column's own device memory [bytes]",
                          "additionalProperties": {"type": "integer"}},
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
        "rates": {"type": "object", "description": "machine rates the rooflines compare with, by key"},
        "cost_fit": {"type": "array", "items": {"type": "object", "required": ["backend", "stage", "fixed_us",
                                                                              "per_player_us", "r2"]}},
        "provenance": {"type": "object"},
        "sweep": {"type": "array", "items": {"type": "object", "required": ["players", "backends"],
                                             "properties": {"players": _int,
                                                            "backends": {"type": "array", "items": BACKEND}}}},
    },
}

SWEEP_ROW = {
    "type": "object",
    "required": ["point", "values", "backend"],
    "properties": {
        "point": _int, "values": {"type": "object"}, "backend": {"type": "string"},
        "skipped": {"type": "string", "description": "why the column sat this point out"},
        "precision": {"type": "object", "additionalProperties": {"type": "string"}},
        "players": _int,
        "frame_per_player_us": _num, "frame_iqr_per_player_us": _num,
        "stages": {"type": "object", "additionalProperties": {
            "type": "object", "required": ["per_player_us"],
            "properties": {"per_player_us": _num, "iqr_per_player_us": _num}}},
        "memory_bytes": _int, "memory": {"type": "object", "additionalProperties": _int},
        "vertex_rmse_mm": _num_or_null, "vertex_max_mm": _num_or_null, "normal_mean_deg": _num_or_null,
        "normal_max_deg": _num_or_null, "reference_vertex_max_mm": _num_or_null,
        "reference_normal_mean_deg": _num_or_null,
        "model": {"type": "object", "required": ["explained_variance", "vq_ratio_vs_bc5", "cached"]},
        "pareto": {"type": "object", "additionalProperties": {"type": "boolean"}},
    },
}

SWEEP_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swishbench sweep result",
    "type": "object",
    "required": ["schema", "machine", "scene", "axes", "points", "rows", "fronts", "budgets", "models"],
    "properties": {
        "schema": {"const": "swishbench.sweep/1"},
        "axes": {"type": "array", "items": {"type": "string"}},
        "mode": {"enum": ["grid", "points"]},
        "points": {"type": "array", "items": {"type": "object"}, "minItems": 1},
        "rows": {"type": "array", "items": SWEEP_ROW},
        "fronts": {"type": "object", "additionalProperties": {
            "type": "object", "additionalProperties": {"type": "array", "items": _int}}},
        "budgets": {"type": "array", "items": {"type": "object", "required": ["backend", "query", "budget", "point"],
                                               "properties": {"point": {"type": ["integer", "null"]}}}},
        "models": {"type": "object", "required": ["trained", "cached"]},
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

_ci_pair = {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 2, "maxItems": 2,
            "description": "95 % percentile bootstrap interval [low, high]; null where the resamples do not give it"}

LEARNING_CURVE_ROW = {
    "type": "object",
    "required": ["poses", "components", "rmse_mm", "rmse_ci_mm", "max_mm", "by_source", "pca_floor_mm",
                 "bake_pose_s", "epochs", "train_s"],
    "properties": {
        "poses": {**_int, "description": "training poses (the first n of one seeded order of the pool: nested)"},
        "components": {**_int, "description": "PCA basis size K (the config's, capped at the poses)"},
        "from_extra_bake": {**_int, "description": "of them, poses from the curve's extra bake"},
        "rmse_mm": {**_num, "description": "held-out vertex RMSE [mm], skinned in-game positions against the bake's"},
        "rmse_ci_mm": _ci_pair,
        "max_mm": {**_num, "description": "largest vertex error over the test poses [mm]"},
        "by_source": {"type": "object", "description": "rmse_mm, rmse_ci_mm, max_mm, poses per pose source"},
        "pca_floor_mm": {**_num, "description": "RMSE of the test offsets projected on this size's basis [mm]"},
        "pca_floor_ci_mm": _ci_pair,
        "bake_pose_s": {**_num, "description": "seconds to bake this many poses on the machine that ran it"},
        "production_bake_pose_s": {**_num, "description": "the same for the production config's assets, estimated"},
        "epochs": {"type": "array", "items": _int, "description": "epochs run, one per seed"},
        "train_s": {"type": "array", "items": _num, "description": "training seconds, one per seed"},
        "rmse_seeds_mm": {"type": "array", "items": _num, "description": "RMSE per seed (seeds > 1)"},
    },
}

LEARNING_CURVE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swishbench learning curve",
    "type": "object",
    "required": ["schema", "machine", "date", "asset", "bakes", "test_poses", "test_by_source", "seeds", "sizes",
                 "power_law", "bake_cost"],
    "properties": {
        "schema": {"const": "swishbench.learning_curve/1"},
        "asset": {"type": "string"},
        "bakes": {"type": "object", "required": ["test_and_base", "extra", "pool_poses"],
                  "description": "the asset's bake (test set and first training poses), the extra training bake"},
        "test_poses": {**_int, "description": "held-out poses, the same for every size"},
        "test_by_source": {"type": "object", "additionalProperties": _int},
        "seeds": {"type": "integer", "minimum": 1},
        "sizes": {"type": "array", "items": LEARNING_CURVE_ROW, "minItems": 1},
        "power_law": {"type": ["object", "null"], "required": ["a_mm", "b", "a_ci_mm", "b_ci"],
                      "description": "rmse_mm = a_mm * poses ** -b, least squares in log-log; intervals from a "
                                     "paired bootstrap over the test poses; budget: the poses it needs",
                      "properties": {"a_mm": _num, "b": _num, "a_ci_mm": _ci_pair, "b_ci": _ci_pair,
                                     "budget": {"type": "object", "required": ["rmse_mm", "poses", "poses_ci"],
                                                "properties": {"rmse_mm": _num, "poses": _num_or_null,
                                                               "poses_ci": _ci_pair}}}},
        "bake_cost": {"type": "object", "required": ["seconds", "how"],
                      "properties": {"seconds": {**_num, "description": "seconds a pose on this machine"},
                                     "how": {"type": "string"}, "production": {"type": ["object", "null"]}}},
    },
}

_ARM = {"type": "object", "required": ["poses", "rmse_mm", "rmse_ci_mm", "by_source", "rmse_seeds_mm"],
        "properties": {"poses": _int, "rmse_mm": _num, "rmse_ci_mm": _ci_pair,
                       "rmse_seeds_mm": {"type": "array", "items": _num,
                                         "description": "RMSE of each training seed (the figure averages their errors)"}}}

ACTIVE_POSES_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swishbench active poses against Sobol poses",
    "type": "object",
    "required": ["schema", "machine", "date", "asset", "settings", "test_poses", "rounds"],
    "properties": {
        "schema": {"const": "swishbench.active_poses/1"},
        "settings": {"type": "object", "required": ["rounds", "batch", "members", "candidates", "eval_seeds"]},
        "test_poses": _int,
        "rounds": {"type": "array", "minItems": 1, "items": {
            "type": "object", "required": ["round", "active", "sobol", "difference"],
            "properties": {"round": _int, "active": _ARM, "sobol": _ARM,
                           "difference": {"type": "object", "required": ["mm", "ci_mm"],
                                          "description": "RMSE active - Sobol [mm], paired bootstrap over the test poses",
                                          "properties": {"mm": _num, "ci_mm": _ci_pair}}}}},
    },
}


def validate(result: dict, schema: dict = RUN_SCHEMA) -> None:
    """Raise ``jsonschema.ValidationError`` if ``result`` does not follow the schema."""
    import jsonschema

    jsonschema.validate(json.loads(json.dumps(result)), schema)
