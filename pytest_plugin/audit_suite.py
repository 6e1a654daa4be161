"""The built-in audit suite: `pytest --world-model=SPEC` with no test paths runs this file.

One test per contrast unit of the audited split (planner score gap ≥ 0), plus aggregate gates computed from
the complete score set, so `-k`, `-x` and xdist scheduling never change them. The gates are the run's verdict
(`AuditResult.verdict()`); they run whatever `-k` or `-m` selected, and beside a user's own test files. Each test
carries JUnit properties a CI dashboard can read (a gate: its figure, bound, 95 % interval and what was gated).
"""

from __future__ import annotations

import math

from pytest_plugin.session import check_gate, gate
from worldmodel_audit.evaluation.assertions import assert_gap_nonnegative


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


def test_pfpr_at_most_bound(audit_result, audit_config, request) -> None:
    check_gate(audit_result.verdict().gate("pfpr"), audit_config, request)


def test_valid_retention_at_least_bound(audit_result, audit_config, request) -> None:
    check_gate(audit_result.verdict().gate("valid_ret"), audit_config, request)


def test_invalid_selection_at_most_bound(audit_result, audit_config, request) -> None:
    check_gate(audit_result.verdict().gate("invalid_selection"), audit_config, request)


def test_scores_are_safe(audit_result, audit_config, request) -> None:
    unsafe = audit_result.metrics["unsafe"]
    check_gate(audit_result.verdict().gate("unsafe_scores"), audit_config, request, f": {unsafe[:20]}" * bool(unsafe))
