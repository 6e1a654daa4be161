"""Hypothesis strategies over intervention parameters λ and base contrast units, for custom search suites.

Every parameter is an integer on its grid with 0 inside its bounds, so Hypothesis shrinks each one toward
λ = 0, the identity: a shrunk counterexample is the smallest intervention that still shows the failure.

    from hypothesis import given
    from worldmodel_audit import strategies as wst

    @given(wst.interventions(audit_set, "no-release-stack"))
    def test_release_is_predicted(iv): ...
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from hypothesis import strategies as st

from worldmodel_audit.audit_set import AuditSet, ContrastUnit
from worldmodel_audit.errors import AuditError
from worldmodel_audit.operators import Operator, get_operator
from worldmodel_audit.plan import Plan


def _operator(operator: Operator | str) -> Operator:
    return get_operator(operator) if isinstance(operator, str) else operator


def unit_plan(unit: ContrastUnit) -> Plan:
    """The positive branch's actions with the expert's phase boundaries (stored in the audit set)."""
    phases = unit.positive.meta.get("phases")
    if not phases:
        raise AuditError(f"unit {unit.unit_id} has no phase annotations; operators cannot be applied to it")
    return Plan.from_json(unit.positive.actions, phases)


@dataclass(frozen=True, eq=False)
class Intervention:
    """T_k(a⁺, λ) on one base unit: the operator, its parameters and the resulting invalid candidate a⁻."""

    unit: ContrastUnit
    operator: Operator
    params: dict[str, int]

    @cached_property
    def actions(self) -> np.ndarray:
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


def operator_params(operator: Operator | str, nonzero: bool = False) -> st.SearchStrategy[dict[str, int]]:
    """λ for one operator: each parameter an integer in its bounds, shrinking toward 0 (the identity).

    With `nonzero`, λ = 0 is excluded (it reproduces the valid branch and can never be a negative): it is
    mapped to one grid step of the first parameter.
    """
    op = _operator(operator)
    strategy = st.fixed_dictionaries({p.name: st.integers(p.low, p.high) for p in op.params})
    if not nonzero:
        return strategy
    first = op.params[0]
    step = {first.name: 1 if first.high > 0 else -1}
    # λ = 0 becomes the smallest step of the first parameter (no filter: nothing is rejected, and shrinking
    # still ends at the smallest nonzero intervention).
    return strategy.map(lambda lam: lam if any(lam.values()) else {**lam, **step})


def _operator_serves(op: Operator, env_id: str) -> bool:
    """The operator is declared for the task, or the task (perhaps a registered one) lists it."""
    from worldmodel_audit.tasks import get_task

    return env_id in op.tasks or op.name in get_task(env_id).operators


def applicable_units(aset: AuditSet, operator: Operator | str | None = None, task: str | None = None,
                     split: str | None = None, family: str | None = None) -> list[ContrastUnit]:
    """Units (sorted by id) whose task the operator applies to and whose plan has the phases it edits."""
    op = _operator(operator) if operator is not None else None
    units = []
    for u in sorted(aset.select(split=split, task=task), key=lambda u: u.unit_id):
        if op is not None and (not _operator_serves(op, u.env_id) or not op.applies_to(unit_plan(u))):
            continue
        if family is not None and op is None and family not in u.families:
            continue
        units.append(u)
    return units


def base_units(aset: AuditSet, task: str | None = None, split: str | None = None, family: str | None = None,
               operator: Operator | str | None = None) -> st.SearchStrategy[ContrastUnit]:
    """A base contrast unit, filtered by task, split, family (units with a verified negative of that family)
    and operator applicability; shrinks toward the first unit id."""
    units = applicable_units(aset, operator, task, split, family)
    if not units:
        raise AuditError(f"no units in {aset.path} for task={task} split={split} family={family} operator={operator}")
    return st.sampled_from(units)


def interventions(aset: AuditSet, operator: Operator | str, task: str | None = None, split: str | None = "test",
                  nonzero: bool = True) -> st.SearchStrategy[Intervention]:
    """An intervention T_k(a⁺, λ) of one operator on a base unit of the split (default: test)."""
    op = _operator(operator)
    pairs = st.tuples(base_units(aset, task, split, operator=op), operator_params(op, nonzero=nonzero))
    return pairs.map(lambda pair: Intervention(pair[0], op, pair[1]))
