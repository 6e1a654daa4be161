"""The assertion helpers and the Hypothesis strategies select branches by family and operator."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings

import worldmodel_audit as wma
from worldmodel_audit.evaluation.assertions import assert_gap_nonnegative, assert_pfpr_at_most, gap_of, pfpr_of
from worldmodel_audit.search import strategies as wst


@pytest.fixture(scope="module")
def aset() -> wma.AuditSet:
    return wma.load_audit_set()


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> wma.AuditResult:
    return wma.audit("reference:rssm-lite-pairwise-rank", cache_dir=Path(tmp_path_factory.mktemp("cache")))


def _grasp_unit(aset: wma.AuditSet) -> wma.ContrastUnit:
    return next(u for u in aset.select(split="test", task="StackCube-v1", family="grasp_timing")
                if len(u.families) > 1)


def test_the_gap_helper_checks_only_the_family_or_operator_asked_for(aset: wma.AuditSet) -> None:
    unit = _grasp_unit(aset)

    def score(branch: wma.Branch) -> float:  # right about grasp timing, wrong about everything else
        return 0.5 if branch.role == "positive" else 0.1 if branch.family == "grasp_timing" else 0.9

    with pytest.raises(AssertionError, match=r"planner score gap -0\.4000"):
        assert_gap_nonnegative(unit, score)
    assert_gap_nonnegative(unit, score, family="grasp_timing")
    assert_gap_nonnegative(unit, score, operator="open-lift")
    assert_gap_nonnegative(unit, score, operator=["open-lift"])
    with pytest.raises(AssertionError, match="planner score gap"):
        assert_gap_nonnegative(unit, score, family=["grasp_timing", "release_support"])
    assert gap_of(unit, score, family="grasp_timing") == pytest.approx(0.4)
    assert gap_of(unit, score) == pytest.approx(-0.4)
    with pytest.raises(AssertionError, match=r"no invalid branch of family=push_magnitude .*it has: open-lift"):
        assert_gap_nonnegative(unit, score, family="push_magnitude")


def test_pfpr_by_operator_and_by_family_agree_with_the_audit(result: wma.AuditResult) -> None:
    m = result.metrics
    for family, row in m.per_family.items():
        assert pfpr_of(result, family=family) == (pytest.approx(row["pfpr"]), row["n"])
    short, n = pfpr_of(result, operator="push-short")
    assert n == sum(b.operator == "push-short" for u in result.units for b in u.negatives) and 0 <= short <= 1
    assert_pfpr_at_most(result, short, operator="push-short")
    with pytest.raises(AssertionError, match=r"pFPR\[operator=push-short\]@95%ValTPR = .* over \d+ paired"):
        assert_pfpr_at_most(result, short - 0.01, operator="push-short")
    with pytest.raises(AssertionError, match="needs the audit result"):
        assert_pfpr_at_most(m, 1.0, operator="push-short")
    both, _ = pfpr_of(result, family="contact", task="PushCube-v1")
    assert_pfpr_at_most(result, both, family="contact", task="PushCube-v1")
    assert_pfpr_at_most(result, m.pfpr)  # the result stands in for its metrics


def test_the_strategies_draw_one_family(aset: wma.AuditSet) -> None:
    drawn = set()

    @settings(max_examples=15, deadline=None, database=None)
    @given(wst.interventions(aset, family="release_support"))
    def draw(iv: wst.Intervention) -> None:
        assert iv.operator.family == "release_support"
        drawn.add(iv.operator.name)

    draw()
    assert drawn and drawn <= {"early-release", "no-release-stack", "unstable-release"}
    with pytest.raises(wma.AuditError, match="not grasp_timing"):
        wst.interventions(aset, "push-short", family="grasp_timing")
