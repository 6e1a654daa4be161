"""Interventions T_k(a⁺, λ) on stored base units, and which units an operator can edit."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import AuditSet, ContrastUnit
from worldmodel_audit.interventions import Operator, get_operator
from worldmodel_audit.tasks import get_task
from worldmodel_audit.tasks.plan import Plan


def as_operator(operator: Operator | str) -> Operator:
    """An operator given by name or as itself."""
    return get_operator(operator) if isinstance(operator, str) else operator


def plan_problem(unit: ContrastUnit) -> str | None:
    """Why operators cannot edit the unit (None when they can): operators are defined on end-effector plans with
    phase boundaries, which a planner's pick kept as a positive (a `mined` success) lacks, and so does a converted
    unit that kept no end-effector source plan."""
    if not unit.positive.phases:
        return f"unit {unit.unit_id} has no phase annotations; operators cannot be applied to it"
    if unit.positive.plan_actions.shape[-1] != get_task(unit.env_id).action_dim:
        return (f"unit {unit.unit_id} holds no plan in {get_task(unit.env_id).control_mode}, which operators edit "
                "(only converted units keep theirs)")
    return None


def unit_plan(unit: ContrastUnit) -> Plan:
    """The positive branch's plan in the task's own control mode (a converted set keeps its end-effector source)
    with the expert's phase boundaries (stored in the audit set): what operators edit."""
    problem = plan_problem(unit)
    if problem:
        raise AuditError(problem)
    return Plan.from_json(unit.positive.plan_actions, unit.positive.phases)


@dataclass(frozen=True, eq=False)
class Intervention:
    """T_k(a⁺, λ) on one base unit: the operator, its parameters and the resulting invalid candidate a⁻."""

    unit: ContrastUnit
    operator: Operator
    params: dict[str, int]

    @cached_property
    def actions(self) -> np.ndarray:
        """T_k(a⁺, λ) in the task's own control mode (the end-effector plan; a converted set's replay converts it)."""
        pos = self.unit.positive
        return self.operator.apply(unit_plan(self.unit), self.params, pos.obs[0], pos.goal)

    @property
    def key(self) -> tuple[str, str, tuple[tuple[str, int], ...]]:
        return self.unit.unit_id, self.operator.name, tuple(sorted(self.params.items()))

    @property
    def size(self) -> float:
        return self.operator.size(self.params)

    def __repr__(self) -> str:
        return f"Intervention({self.unit.unit_id!r}, {self.operator.name!r}, {self.params})"

    def _repr_pretty_(self, printer: Any, cycle: bool) -> None:
        """How Hypothesis prints a falsifying example (its pretty printer would otherwise expand every field)."""
        printer.text(repr(self))


def _operator_serves(op: Operator, env_id: str) -> bool:
    """The task lists the operator (`Task.operators` is the one record of which operators apply where)."""
    return op.name in get_task(env_id).operators


def skipped_units(aset: AuditSet, operator: Operator | str, task: str | None = None,
                  split: str | None = None) -> dict[str, str]:
    """Units of the operator's tasks that no operator can edit (no end-effector plan with phases): unit id -> why."""
    op = as_operator(operator)
    units = sorted(aset.select(split=split, task=task), key=lambda u: u.unit_id)
    problems = {u.unit_id: plan_problem(u) for u in units if _operator_serves(op, u.env_id)}
    return {unit_id: problem for unit_id, problem in problems.items() if problem}


def applicable_units(aset: AuditSet, operator: Operator | str | None = None, task: str | None = None,
                     split: str | None = None, family: str | None = None) -> list[ContrastUnit]:
    """Units (sorted by id) whose task the operator applies to and whose plan has the phases it edits (units with
    no end-effector plan are left out: `skipped_units` says why)."""
    op = as_operator(operator) if operator is not None else None
    units = []
    for u in sorted(aset.select(split=split, task=task), key=lambda u: u.unit_id):
        if op is not None and (not _operator_serves(op, u.env_id) or plan_problem(u)
                               or not op.applies_to(unit_plan(u))):
            continue
        if family is not None and op is None and family not in u.families:
            continue
        units.append(u)
    return units
