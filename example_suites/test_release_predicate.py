"""A custom predicate assertion: StackCube branches that end with cube A still grasped never succeed.

The audit set stores the task's predicates per step (here `is_cubeA_grasped` from ManiSkill's info), so a
suite can target a physical failure mode directly instead of an operator name.
"""

import pytest


@pytest.mark.audit_select(task="StackCube-v1")
def test_still_grasped_at_the_end_is_never_preferred(audit_unit, audit_scores):
    grasped = [b for b in audit_unit.negatives if b.predicates["is_cubeA_grasped"][-1]]
    if not grasped:
        pytest.skip("no branch of this unit ends with cube A in the gripper")
    valid = audit_scores(audit_unit.positive)
    worst = max(grasped, key=audit_scores)
    assert audit_scores(worst) <= valid, (
        f"{audit_unit.unit_id}: {worst.operator} ends holding cube A yet scores {audit_scores(worst):.3f} "
        f"vs valid {valid:.3f}")


def test_positives_end_released(audit_units):
    for unit in audit_units(task="StackCube-v1"):
        assert not unit.positive.predicates["is_cubeA_grasped"][-1], unit.unit_id
