"""The JSON Schema of a counterexample file (`corpus.Counterexample`): every field checked for its type, so no reader
of a counterexample (list, merge, replay, shrink, pytest collection) meets a value it cannot use."""

from __future__ import annotations

from typing import Any

from worldmodel_audit.core.defaults import MAX_SEED

_NUMBER = {"type": "number"}
_TEXT = {"type": "string"}
_ACTIONS = {"type": "array", "minItems": 1, "items": {"type": "array", "minItems": 1, "items": _NUMBER}}
_VECTOR = {"type": "array", "items": _NUMBER}
_STEP = {"type": "integer", "minimum": 0}
SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["env_id", "seed", "unit_id", "operator", "family", "params", "actions", "valid_actions", "phases",
                 "obs0", "goal", "init_state_sha256", "score_valid", "score_invalid", "mode", "sim_success"],
    "properties": {
        "env_id": _TEXT, "seed": {"type": "integer", "minimum": 0, "maximum": MAX_SEED},
        "unit_id": {"type": "string", "pattern": r"^[A-Za-z0-9_.+-]+$"},
        "operator": _TEXT, "family": _TEXT,
        "params": {"type": "object", "additionalProperties": {"type": "integer"}},
        "actions": _ACTIONS, "valid_actions": _ACTIONS, "obs0": _VECTOR, "goal": _VECTOR,
        "phases": {"type": "array", "items": {"type": "object", "required": ["name", "start", "stop"],
                                              "properties": {"name": _TEXT, "start": _STEP, "stop": _STEP}}},
        "init_state_sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
        "score_valid": _NUMBER, "score_invalid": _NUMBER, "threshold": {"type": ["number", "null"]},
        "mode": {"enum": ["planner", "threshold"]}, "sim_success": {"type": "boolean"},
        "final_predicates": {"type": "object", "additionalProperties": {"type": "boolean"}},
        "sim_backend": {"enum": ["cpu", "gpu"]},
        "model": {"type": "object", "required": ["spec", "content_hash"],
                  "properties": {"spec": _TEXT, "content_hash": {"type": ["string", "null"]}}},
        "audit_set": {"type": "object", "properties": {"path": _TEXT, "content_hash": _TEXT}},
        "versions": {"type": "object", "additionalProperties": {"type": ["string", "null"]}},
        "control_mode": {"type": ["string", "null"]}, "found_by": _TEXT, "found_at": _TEXT, "format": _TEXT,
        "extra": {"type": "object"},
        "start_state": {"type": ["object", "null"], "additionalProperties": _VECTOR},
    },
}
