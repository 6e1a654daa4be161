"""The built-in audit suite: `pytest --world-model=SPEC` with no test paths runs this file.

One test per contrast unit of the audited split (planner score gap ≥ 0), plus aggregate gates computed from
the complete score set, so `-k`, `-x` and xdist scheduling never change them.
"""

from __future__ import annotations

from worldmodel_audit.evaluation.assertions import (
    assert_gap_nonnegative,
    assert_invalid_selection_at_most,
    assert_pfpr_at_most,
    assert_valid_retention_at_least,
)


def test_planner_gap(audit_unit, audit_scores, audit_config) -> None:
    assert_gap_nonnegative(audit_unit, audit_scores, audit_config.set_label())


def test_pfpr_at_most_bound(audit_metrics, audit_config) -> None:
    assert_pfpr_at_most(audit_metrics, audit_config.max_pfpr)


def test_valid_retention_at_least_bound(audit_metrics, audit_config) -> None:
    assert_valid_retention_at_least(audit_metrics, audit_config.min_valid_ret)


def test_invalid_selection_at_most_bound(audit_metrics, audit_config) -> None:
    assert_invalid_selection_at_most(audit_metrics, audit_config.max_invalid_selection)


def test_scores_are_safe(audit_result) -> None:
    unsafe = audit_result.metrics["unsafe"]
    assert not unsafe, f"{len(unsafe)} candidates got NaN, inf, out-of-range or malformed scores: {unsafe[:20]}"
