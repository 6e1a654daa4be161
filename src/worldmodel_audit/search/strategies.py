"""Hypothesis strategies over intervention parameters λ and base contrast units, for custom search suites.

Every parameter is an integer on its grid with 0 inside its bounds, so Hypothesis shrinks each one toward
λ = 0, the identity: a shrunk counterexample is the smallest intervention that still shows the failure.

    from hypothesis import given
    from worldmodel_audit.search import strategies as wst

    @given(wst.interventions(audit_set, "no-release-stack"))
    def test_release_is_predicted(iv): ...
"""

from __future__ import annotations

from hypothesis import strategies as st

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import AuditSet, ContrastUnit
from worldmodel_audit.interventions import Operator
from worldmodel_audit.interventions.registry import all_operators
from worldmodel_audit.search.intervention import Intervention, applicable_units, as_operator

__all__ = ["Intervention", "applicable_units", "base_units", "interventions", "operator_params"]


def operator_params(operator: Operator | str, nonzero: bool = False) -> st.SearchStrategy[dict[str, int]]:
    """λ for one operator: each parameter an integer in its bounds, shrinking toward 0 (the identity).

    With `nonzero`, λ = 0 is excluded (it reproduces the valid branch and can never be a negative): it is
    mapped to one grid step of the first parameter.
    """
    op = as_operator(operator)
    strategy = st.fixed_dictionaries({p.name: st.integers(p.low, p.high) for p in op.params})
    if not nonzero:
        return strategy
    first = op.params[0]
    step = {first.name: 1 if first.high > 0 else -1}
    # λ = 0 becomes the smallest step of the first parameter (no filter: nothing is rejected, and shrinking
    # still ends at the smallest nonzero intervention).
    return strategy.map(lambda lam: lam if any(lam.values()) else {**lam, **step})


def base_units(aset: AuditSet, task: str | None = None, split: str | None = None, family: str | None = None,
               operator: Operator | str | None = None) -> st.SearchStrategy[ContrastUnit]:
    """A base contrast unit, filtered by task, split, family (units with a verified negative of that family)
    and operator applicability; shrinks toward the first unit id."""
    units = applicable_units(aset, operator, task, split, family)
    if not units:
        raise AuditError(f"no units in {aset.path} for task={task} split={split} family={family} operator={operator}")
    return st.sampled_from(units)


def interventions(aset: AuditSet, operator: Operator | str | None = None, task: str | None = None,
                  split: str | None = "test", nonzero: bool = True,
                  family: str | None = None) -> st.SearchStrategy[Intervention]:
    """An intervention T_k(a⁺, λ) on a base unit of the split (default: test): of one operator, or of any operator
    of `family` (default: any operator) that applies to a unit of the set."""
    ops = [as_operator(operator)] if operator is not None else [
        op for op in all_operators().values() if family is None or op.family == family]
    if family is not None and any(op.family != family for op in ops):
        raise AuditError(f"operator {ops[0].name} is of family {ops[0].family}, not {family}")
    per_op = [st.tuples(st.sampled_from(units), operator_params(op, nonzero=nonzero)).map(
        lambda pair, op=op: Intervention(pair[0], op, pair[1]))
        for op in ops if (units := applicable_units(aset, op, task, split))]
    if not per_op:
        raise AuditError(f"no units in {aset.path} for task={task} split={split} family={family} operator={operator}")
    return per_op[0] if len(per_op) == 1 else st.one_of(per_op)
