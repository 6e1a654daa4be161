"""JSON Schemas of the audit set's documents: the manifest and each task's trajectory JSON."""

from __future__ import annotations

from typing import Any

from worldmodel_audit.core.defaults import MAX_SEED, OBS_KINDS, OBS_MODES

SHA256 = {"type": "string", "pattern": "^[0-9a-f]{64}$"}
NAME = {"type": "string", "minLength": 1, "pattern": r"^[^/\\]+$"}  # file and unit names: no path separators
COUNT = {"type": "integer", "minimum": 0}
PARAMS = {"type": "object", "additionalProperties": {"type": "integer"}}

# The optional start images (dataset/observations.py): per task a file, its cameras and every image's sha256.
OBSERVATIONS: dict[str, Any] = {
    "type": "object",
    "required": ["obs_mode", "files"],
    "properties": {
        "obs_mode": {"enum": list(OBS_MODES)},
        "files": {"type": "object", "additionalProperties": {
            "type": "object",
            "required": ["h5", "cameras", "height", "width", "images"],
            "properties": {
                "h5": NAME,
                "cameras": {"type": "array", "minItems": 1, "items": NAME},
                "height": COUNT,
                "width": COUNT,
                "images": {"type": "object", "propertyNames": {"pattern": "^[0-9]+$"},
                           "additionalProperties": {"type": "object", "minProperties": 1,
                                                    "propertyNames": {"enum": list(OBS_KINDS["rgbd"])},
                                                    "additionalProperties": SHA256}},
            },
        }},
    },
}

MANIFEST: dict[str, Any] = {
    "type": "object",
    "required": ["schema", "files", "content_hash", "counts"],
    "properties": {
        "schema": {"type": "integer"},
        "content_hash": SHA256,
        "counts": {"type": "object", "additionalProperties": COUNT},
        "files": {
            "type": "object",
            "minProperties": 1,
            "additionalProperties": {
                "type": "object",
                "required": ["h5", "json", "episodes"],
                "properties": {"h5": NAME, "json": NAME, "episodes": COUNT},
            },
        },
        "build": {"type": "object"},
        "found": {"type": "object"},
        "mined": {"type": "object"},
        "conversion": {"type": "object", "required": ["control_mode", "source"],
                       "properties": {"control_mode": {"type": "string"}, "source": {"type": "object"},
                                      "action_bounds": {"type": "object"}}},
        "observations": OBSERVATIONS,
    },
}

EPISODE: dict[str, Any] = {
    "type": "object",
    "required": ["episode_id", "episode_seed", "unit_id", "role", "operator", "family", "params", "split", "success",
                 "init_state_sha256", "goal", "data_sha256"],
    "properties": {
        "episode_id": COUNT,
        "episode_seed": {"type": "integer", "minimum": 0, "maximum": MAX_SEED},
        "unit_id": NAME,
        "role": {"enum": ["positive", "negative", "random_failure"]},
        "operator": {"type": ["string", "null"]},
        "family": {"type": ["string", "null"]},
        "params": PARAMS,
        "split": {"enum": ["train", "val", "test", "found", "mined"]},
        "success": {"type": "boolean"},
        "init_state_sha256": SHA256,
        "data_sha256": SHA256,
        "goal": {"type": "array", "items": {"type": "number"}},
        "phases": {"type": ["array", "null"], "items": {
            "type": "object", "required": ["name", "start", "stop"],
            "properties": {"name": {"type": "string"}, "start": COUNT, "stop": COUNT}}},
    },
}

TRAJECTORY: dict[str, Any] = {
    "type": "object",
    "required": ["env_info", "episodes"],
    "properties": {
        "env_info": {"type": "object", "required": ["env_id", "env_kwargs"],
                     "properties": {"env_id": {"type": "string"}, "env_kwargs": {"type": "object"}}},
        "episodes": {"type": "array", "items": EPISODE},
    },
}
