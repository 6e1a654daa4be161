"""The built-in audit suite: `pytest --world-model=SPEC` with no test paths runs this file.

One test per contrast unit of the audited split (planner score gap ≥ 0), plus aggregate gates computed from
the complete score set, so `-k`, `-x` and xdist scheduling never change them (and a failed gate fails the session
even when `-k` deselected it). Each gap test carries JUnit properties a CI dashboard can read.
"""

from __future__ import annotations

import math

from pytest_plugin.session import gate
from worldmodel_audit.evaluation.assertions import (
    assert_gap_nonnegative,
    assert_invalid_selection_at_most,
    assert_pfpr_at_most,
    assert_valid_retention_at_least,
)


def _gap_properties(unit, score) -> list[tuple[str, str]]:
    """unit, task, gap, q(a⁺) and the worst invalid branch (operator, family, λ, q(a⁻)) as JUnit properties."""
    q_valid = score(unit.positive)
    worst = max(unit.negatives, key=lambda b: score(b) if math.isfinite(score(b)) else math.inf)
    return [("unit", unit.unit_id), ("task", unit.env_id), ("gap", f"{q_valid - score(worst):.6f}"),
            ("q_valid", f"{q_valid:.6f}"), ("worst_operator", str(worst.operator)),
            ("family", str(worst.family)), ("params", str(worst.params)), ("q_invalid", f"{score(worst):.6f}")]


def test_planner_gap(audit_unit, audit_scores, audit_config, world_model, request) -> None:
    request.node.user_properties.extend(_gap_properties(audit_unit, audit_scores))  # no record_property warning
    with gate(audit_config):
        assert_gap_nonnegative(audit_unit, audit_scores, audit_config.set_label(), world_model.probabilities)


def test_pfpr_at_most_bound(audit_metrics, audit_config) -> None:
    with gate(audit_config):
        assert_pfpr_at_most(audit_metrics, audit_config.max_pfpr)


def test_valid_retention_at_least_bound(audit_metrics, audit_config) -> None:
    with gate(audit_config):
        assert_valid_retention_at_least(audit_metrics, audit_config.min_valid_ret)


def test_invalid_selection_at_most_bound(audit_metrics, audit_config) -> None:
    with gate(audit_config):
        assert_invalid_selection_at_most(audit_metrics, audit_config.max_invalid_selection)


def test_scores_are_safe(audit_result, audit_config) -> None:
    unsafe = audit_result.metrics["unsafe"]
    with gate(audit_config):
        assert not unsafe, f"{len(unsafe)} candidates got NaN, inf, out-of-range or malformed scores: {unsafe[:20]}"
