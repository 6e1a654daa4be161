"""Operators are pure, λ = 0 is the identity, and parameter spaces are well formed."""

from __future__ import annotations

import numpy as np
import pytest

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.interventions import FAMILIES, Param, get_operator
from worldmodel_audit.interventions.operators import BUILTIN_OPERATORS
from worldmodel_audit.tasks import all_tasks
from worldmodel_audit.tasks.plan import Plan


def plan_for(env_id: str) -> Plan:
    """A synthetic plan with the task's phases, 50 steps, varied actions."""
    task = all_tasks()[env_id]
    rng = np.random.default_rng(0)
    labels = [task.phases[min(t * len(task.phases) // task.horizon, len(task.phases) - 1)]
              for t in range(task.horizon)]
    actions = rng.uniform(-0.5, 0.5, (task.horizon, 4)).astype(np.float32)
    actions[:, 3] = np.where(np.arange(task.horizon) % 2, 1.0, -1.0)  # any gripper edit shows
    return Plan.from_labels(actions, labels)


CASES = [(env_id, name) for env_id, task in all_tasks().items() for name in task.operators]


@pytest.mark.parametrize(("env_id", "name"), CASES)
def test_zero_lambda_is_identity(env_id: str, name: str) -> None:
    op = get_operator(name)
    plan = plan_for(env_id)
    out = op.apply(plan, op.identity())
    np.testing.assert_array_equal(out, plan.actions)
    assert op.size(op.identity()) == 0.0


@pytest.mark.parametrize(("env_id", "name"), CASES)
def test_build_grid_changes_actions_and_keeps_the_plan(env_id: str, name: str) -> None:
    op = get_operator(name)
    plan = plan_for(env_id)
    before = plan.actions.copy()
    for params in op.build_grid:
        out = op.apply(plan, params)
        assert out.shape == plan.actions.shape and out.dtype == np.float32
        assert np.all(np.abs(out) <= 1.0)
        assert not np.array_equal(out, plan.actions), f"{name} {params} changed nothing"
        assert 0 < op.size(params) <= np.sqrt(len(op.params))
    np.testing.assert_array_equal(plan.actions, before)


def test_size_grows_with_lambda() -> None:
    op = get_operator("goal-shift")
    sizes = [op.size({"dx_mm": v, "dy_mm": 0}) for v in (0, 10, 50, 200)]
    assert sizes == sorted(sizes) and sizes[-1] == 1.0


def test_parameters_are_validated() -> None:
    op = get_operator("open-lift")
    with pytest.raises(AuditError, match="outside"):
        op.apply(plan_for("PickCube-v1"), {"open_steps": 51})
    with pytest.raises(AuditError, match="expected parameters"):
        op.apply(plan_for("PickCube-v1"), {"steps": 3})
    with pytest.raises(AuditError, match="outside"):
        op.validate({"open_steps": 2.5})
    with pytest.raises(ValueError, match="contain 0"):
        Param("x", 1, 5, "mm")


def test_all_seven_families_and_named_operators_are_covered() -> None:
    assert {op.family for op in BUILTIN_OPERATORS} == set(FAMILIES)
    for name in ("open-lift", "no-release-stack", "wrong-direction-push", "unstable-release"):
        assert name in {op.name for op in BUILTIN_OPERATORS}
    for task in all_tasks().values():
        for name in task.operators:
            assert get_operator(name).name == name  # every operator a task lists is registered


def test_unknown_operator_is_a_clear_error() -> None:
    with pytest.raises(AuditError, match="unknown operator 'nope'"):
        get_operator("nope")


def test_open_lift_keeps_gripper_open_from_the_grasp() -> None:
    plan = plan_for("PickCube-v1")
    grasp = plan.phase("grasp").start
    out = get_operator("open-lift").apply(plan, {"open_steps": 3})
    assert np.all(out[grasp:grasp + 3, 3] == 1.0)
    np.testing.assert_array_equal(out[grasp + 3:], plan.actions[grasp + 3:])
    np.testing.assert_array_equal(out[:grasp], plan.actions[:grasp])


def test_wrong_direction_push_reverses_the_push() -> None:
    plan = plan_for("PushCube-v1")
    start = plan.phase("push").start
    out = get_operator("wrong-direction-push").apply(plan, {"angle_deg": 180})
    np.testing.assert_allclose(out[start:, :2], np.clip(-plan.actions[start:, :2], -1, 1), atol=1e-6)
    np.testing.assert_array_equal(out[:start], plan.actions[:start])
