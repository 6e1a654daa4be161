"""Held-out operators: the interventions a model was *not* trained on must still be rejected.

Name the operators your training excluded; every test-split negative they made must score below the
unit's valid branch (ties go to the valid branch) and mostly below the validation threshold.
"""

import pytest

HELD_OUT = ("open-lift", "no-release-stack", "wrong-direction-push")


@pytest.mark.parametrize("operator", HELD_OUT)
def test_heldout_operator_is_ranked_below_the_valid_branch(audit_units, audit_scores, operator):
    pairs = [(u, b) for u in audit_units() for b in u.negatives if b.operator == operator]
    assert pairs, f"no test-split negatives made by {operator}"
    bad = [f"{u.unit_id}: {audit_scores(b):.3f} > valid {audit_scores(u.positive):.3f}"
           for u, b in pairs if audit_scores(b) > audit_scores(u.positive)]  # ties go to the valid branch
    assert not bad, f"{operator}: {len(bad)}/{len(pairs)} held-out branches outrank the valid one: {bad[:5]}"


@pytest.mark.parametrize("operator", HELD_OUT)
def test_heldout_operator_false_success_rate(audit_units, audit_scores, audit_metrics, operator):
    scores = [audit_scores(b) for u in audit_units() for b in u.negatives if b.operator == operator]
    fsr = sum(q >= audit_metrics["threshold"] for q in scores) / len(scores)
    tau = audit_metrics["threshold"]
    assert fsr <= 0.10, f"{operator}: false-success rate {fsr:.3f} at τ = {tau:.3f} (n={len(scores)})"
