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

from worldmodel_audit.dataset.format import AuditSet, ContrastUnit
from worldmodel_audit.errors import AuditError
from worldmodel_audit.interventions import Operator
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


def interventions(aset: AuditSet, operator: Operator | str, task: str | None = None, split: str | None = "test",
                  nonzero: bool = True) -> st.SearchStrategy[Intervention]:
    """An intervention T_k(a⁺, λ) of one operator on a base unit of the split (default: test)."""
    op = as_operator(operator)
    pairs = st.tuples(base_units(aset, task, split, operator=op), operator_params(op, nonzero=nonzero))
    return pairs.map(lambda pair: Intervention(pair[0], op, pair[1]))
