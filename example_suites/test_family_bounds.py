"""Per-family pFPR bounds: a release/support regression must not hide behind a good overall pFPR."""

import pytest

from worldmodel_audit.evaluation.assertions import assert_pfpr_at_most
from worldmodel_audit.interventions import FAMILIES

# Tighter where a false success is most costly on the robot (the object falls or is carried away).
BOUNDS = {family: 0.10 for family in FAMILIES} | {"release_support": 0.05, "grasp_timing": 0.05}


@pytest.mark.parametrize("family", sorted(BOUNDS))
def test_family_pfpr(audit_metrics, family):
    assert_pfpr_at_most(audit_metrics, BOUNDS[family], family=family)


@pytest.mark.parametrize("task", ["PickCube-v1", "StackCube-v1", "PushCube-v1"])
def test_task_pfpr(audit_metrics, task):
    assert_pfpr_at_most(audit_metrics, 0.10, task=task)
