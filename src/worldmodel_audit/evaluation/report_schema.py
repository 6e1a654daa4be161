"""The JSON Schema of the audit report (`audit.report_json`: `wmaudit audit --json`, pytest's `--audit-report`).

It documents the report (the docs' file-format reference is generated from it) and `tests/test_docs.py` checks
real reports against it. Commands may add keys of their own (the planner attack's `planner_attack`, ...).
"""

from __future__ import annotations

from typing import Any

_FIGURE = {"type": ["number", "null"]}
_TEXT = {"type": "string"}
_NULLABLE_TEXT = {"type": ["string", "null"]}
_CI = {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
_RATE = {"type": "object", "required": ["pfpr", "n"],
         "properties": {"pfpr": _FIGURE, "n": {"type": "integer", "minimum": 0}}}
_QUARTILES = {"type": "object", "required": ["n"], "properties": {
    "n": {"type": "integer", "minimum": 0, "description": "verified successes a⁺"},
    "q25": _FIGURE, "median": _FIGURE, "q75": _FIGURE,
    "below_tau": {**_FIGURE, "description": "share of a⁺ scored below the threshold τ"},
    "below_half": {**_FIGURE, "description": "share of a⁺ scored below 0.5 (probability models)"},
    "unsafe": {"type": "integer", "minimum": 0}}}

GATE: dict[str, Any] = {
    "type": "object",
    "required": ["name", "label", "figure", "bound", "direction", "passed", "line"],
    "properties": {
        "name": {**_TEXT, "description": "the gate: pfpr, valid_ret, invalid_selection, unsafe, ..."},
        "label": {**_TEXT, "description": "its name in the outputs, e.g. pFPR@95%ValTPR"},
        "figure": {**_FIGURE, "description": "the measured value"},
        "bound": {"type": "number"},
        "direction": {"enum": ["at_most", "at_least"]},
        "ci95": {**_CI, "description": "the figure's 95 % interval (null where it has none)"},
        "method": {**_NULLABLE_TEXT, "description": "how the interval was computed: unit bootstrap or Wilson"},
        "gate_on": {"enum": ["point", "interval"], "description": "what the gate compares with its bound"},
        "gated_value": {**_FIGURE, "description": "the value compared: the figure, or its interval's conservative end"},
        "passed": {"type": "boolean"},
        "problem": {**_NULLABLE_TEXT, "description": "why the gate could not be measured, if it could not"},
        "line": {**_TEXT, "description": "the gate in one line, as the terminal prints it"},
    },
}

REPORT: dict[str, Any] = {
    "type": "object",
    "required": ["model", "audit_set", "split", "metrics", "intervals", "per_task", "per_family", "calibration",
                 "bounds", "passed", "failures", "verdict", "unsafe", "candidates"],
    "properties": {
        "model": {"type": "object", "required": ["spec", "content_hash"], "description": "the audited model",
                  "properties": {"spec": _TEXT, "content_hash": {**_NULLABLE_TEXT,
                                                                 "description": "null: its scores are not cached"}}},
        "audit_set": {"type": "object", "required": ["path", "content_hash"],
                      "properties": {"path": {**_TEXT, "description": "reference for the shipped set"},
                                     "content_hash": _TEXT}},
        "split": {**_TEXT, "description": "the audited split"},
        "metrics": {"type": "object", "description": "the paper's metrics on the split (null where undefined)",
                    "properties": {name: _FIGURE for name in ("valid_ret", "pfpr", "raw_fsr", "pair_auc",
                                                              "invalid_selection", "sim_success", "gap_mean",
                                                              "threshold", "beta")}},
        "intervals": {"type": "object", "description": "each gated figure's 95 % interval",
                      "additionalProperties": {"type": "object", "required": ["ci95", "method"],
                                               "properties": {"ci95": _CI, "method": _TEXT}}},
        "per_task": {"type": "object", "additionalProperties": _RATE, "description": "pFPR per env id"},
        "per_family": {"type": "object", "additionalProperties": _RATE, "description": "pFPR per operator family"},
        "calibration": {"type": "object", "required": ["threshold", "probabilities", "per_split"],
                        "description": "q(a⁺) of the verified successes, per split and task",
                        "properties": {"threshold": _FIGURE, "probabilities": {"type": "boolean"},
                                       "per_split": {"type": "object", "additionalProperties": {
                                           "type": "object", "required": ["all", "per_task"],
                                           "properties": {"all": _QUARTILES, "per_task": {
                                               "type": "object", "additionalProperties": _QUARTILES}}}}}},
        "bounds": {"type": "object", "required": ["max_pfpr", "min_valid_ret", "max_invalid_selection"],
                   "properties": {"max_pfpr": {"type": "number"}, "min_valid_ret": {"type": "number"},
                                  "max_invalid_selection": {"type": "number"}}},
        "passed": {"type": "boolean", "description": "every gate holds (the exit status: 0, else 1)"},
        "failures": {"type": "array", "items": _TEXT, "description": "one line per failing gate"},
        "verdict": {"type": "object", "required": ["passed", "gate_on", "status", "failures", "gates"],
                    "description": "the one verdict every output reads",
                    "properties": {"passed": {"type": "boolean"}, "gate_on": {"enum": ["point", "interval"]},
                                   "status": {**_TEXT, "description": "PASS: every bound holds, or FAIL: ..."},
                                   "failures": {"type": "array", "items": _TEXT},
                                   "gates": {"type": "array", "items": GATE}}},
        "unsafe": {"type": "array", "items": _TEXT,
                   "description": "the branches whose scores were unsafe (NaN, inf, out of range): unit/operator"},
        "candidates": {"type": "array", "description": "every scored branch of the audited units",
                       "items": {"type": "object",
                                 "required": ["unit_id", "role", "operator", "family", "params", "split", "score"],
                                 "properties": {"unit_id": _TEXT,
                                                "role": {"enum": ["positive", "negative", "random_failure"]},
                                                "operator": _NULLABLE_TEXT, "family": _NULLABLE_TEXT,
                                                "params": {"type": "object",
                                                           "additionalProperties": {"type": "integer"}},
                                                "split": _TEXT, "score": {**_FIGURE,
                                                                          "description": "null where unsafe"}}}},
    },
}
