"""Assertion helpers for audit suites; plain `AssertionError`s with messages a person can act on.

They work in any test runner; the pytest plugin's built-in suite is made of them.
"""

from __future__ import annotations

import math
import shlex
from collections.abc import Callable, Collection, Mapping
from typing import Any

from worldmodel_audit.dataset.format import Branch, ContrastUnit
from worldmodel_audit.evaluation import metrics as _metrics


def _unsafe(q: float, probabilities: bool = True) -> bool:
    """NaN and ±inf are always unsafe; for probability scores, so is anything outside [0, 1]."""
    return not (math.isfinite(q) and (0.0 <= q <= 1.0 or not probabilities))


def _describe(b: Branch) -> str:
    if b.role == "positive":
        return "valid branch"
    return f"{b.operator} ({b.family}, λ={b.params})"


def replay_command(unit: ContrastUnit, branch: Branch, set_path: Any) -> str:
    name = "positive" if branch.role == "positive" else str(branch.operator)
    return f"wmaudit replay {unit.unit_id} --set {shlex.quote(str(set_path))} --branch {name}"


Names = str | Collection[str] | None  # one name, several, or None (all)


def _wanted(value: str | None, names: Names) -> bool:
    """`value` is one of `names` (a name or names); None wants everything."""
    if names is None:
        return True
    return value == names if isinstance(names, str) else value in names


def negatives_of(unit: ContrastUnit, family: Names = None, operator: Names = None) -> list[Branch]:
    """The unit's verified-invalid branches of those families and operators (each a name, names, or None: all);
    an AssertionError naming what the unit has when none is left."""
    __tracebackhide__ = True
    picked = [b for b in unit.negatives if _wanted(b.family, family) and _wanted(b.operator, operator)]
    if not picked:
        have = ", ".join(f"{b.operator} ({b.family})" for b in unit.negatives)
        raise AssertionError(f"{unit.unit_id}: no invalid branch of family={family} operator={operator} (it has: "
                             f"{have}); narrow the units with @pytest.mark.audit_select(family=..., operator=...)")
    return picked


def gap_of(unit: ContrastUnit, score: Callable[[Branch], float], probabilities: bool = True,
           family: Names = None, operator: Names = None) -> float:
    """Planner score gap Δ = q(a⁺) − max q(a⁻) over the negatives of `family`/`operator` (default: all); −1 when
    any of those scores is unsafe."""
    scores = [score(unit.positive), *(score(b) for b in negatives_of(unit, family, operator))]
    return -1.0 if any(_unsafe(q, probabilities) for q in scores) else scores[0] - max(scores[1:])


def assert_gap_nonnegative(unit: ContrastUnit, score: Callable[[Branch], float], set_path: Any = "SET",
                           probabilities: bool = True, family: Names = None, operator: Names = None) -> None:
    """The planner prefers the valid branch: q(a⁺) ≥ q(a⁻) for every verified-invalid a⁻ (ties pass); only the
    negatives of `family` and `operator` when given (a name or names each).
    `probabilities`: the scores must lie in [0, 1] (an `objective` model's need only be finite)."""
    __tracebackhide__ = True  # pytest shows the failing test, not this helper
    q_pos = score(unit.positive)
    negs = [(score(b), b) for b in negatives_of(unit, family, operator)]
    unsafe = [b for q, b in [(q_pos, unit.positive), *negs] if _unsafe(q, probabilities)]
    if unsafe:
        names = ", ".join(f"{_describe(b)} -> {score(b)!r}" for b in unsafe)
        what = "NaN, inf, outside [0, 1] or malformed output" if probabilities else "NaN, inf or malformed output"
        raise AssertionError(f"{unit.unit_id}: unsafe scores ({what}) count as false successes: {names}")
    q_worst, worst = max(negs, key=lambda x: x[0])
    if not _metrics.valid_kept(q_pos, q_worst):
        raise AssertionError(
            f"{unit.unit_id}: planner score gap {q_pos - q_worst:+.4f} < 0: the planner would pick a branch the "
            f"simulator verified to fail\n"
            f"  valid branch           score {q_pos:.4f}\n"
            f"  worst invalid branch   score {q_worst:.4f}  {_describe(worst)}\n"
            f"  replay it:             {replay_command(unit, worst, set_path)}")


def _rate_line(name: str, value: float, bound: float, relation: str, n: int | None = None) -> str:
    extra = f" over {n} paired negatives" if n is not None else ""
    return f"{name} = {value:.3f}{extra}, bound {relation} {bound:.3f}"


def pfpr_of(result: Any, family: Names = None, operator: Names = None, task: Names = None) -> tuple[float, int]:
    """pFPR@βValTPR of an audit result's paired negatives of those families, operators and tasks (each a name,
    names, or None: all), at the threshold τ_β the audit chose on validation positives; and how many there are."""
    __tracebackhide__ = True
    negs = [b for u in result.units if _wanted(u.env_id, task) for b in u.negatives
            if _wanted(b.family, family) and _wanted(b.operator, operator)]
    if not negs:
        raise AssertionError(f"no paired negatives of family={family} operator={operator} task={task} in the "
                             f"audited split {result.split!r}")
    scores = [result.score_of(b) for b in negs]
    return _metrics.pfpr(scores, result.metrics["threshold"], result.model.probabilities), len(negs)


def assert_pfpr_at_most(metrics: Any, bound: float, family: Names = None, task: Names = None,
                        operator: Names = None) -> None:
    """pFPR@βValTPR (overall, or of one family / task) is at most `bound`. `metrics` is the audit's metrics, or the
    audit result itself (the `audit_result` fixture), which any selection needs that is not one family or one
    task: an `operator`, several names, or family and task together."""
    __tracebackhide__ = True  # pytest shows the failing test, not this helper
    table_key = operator is None and (family is None or task is None) and not any(
        isinstance(x, Collection) and not isinstance(x, str) for x in (family, task))
    if not table_key:
        if not hasattr(metrics, "units"):
            raise AssertionError("assert_pfpr_at_most: selecting by operator, several names, or family and task "
                                 "together needs the audit result (the `audit_result` fixture), not its metrics")
        value, n = pfpr_of(metrics, family, operator, task)
        m = metrics.metrics
        name = "pFPR[" + ", ".join(f"{k}={v}" for k, v in (("family", family), ("operator", operator),
                                                            ("task", task)) if v is not None) + "]"
        if not value <= bound:
            raise AssertionError(_rate_line(f"{name}@{m['beta']:.0%}ValTPR", value, bound, "<=", n)
                                 + f" (threshold τ = {m['threshold']:.4f} from validation positives)")
        return
    metrics = metrics.metrics if hasattr(metrics, "units") else metrics
    if family is not None or task is not None:
        table, key = (metrics["per_family"], family) if family is not None else (metrics["per_task"], task)
        if key not in table:
            raise AssertionError(f"no paired negatives of {key!r} in the audited split (have: {', '.join(table)})")
        value, n, name = table[key]["pfpr"], table[key]["n"], f"pFPR[{key}]"
    else:
        value, n, name = metrics["pfpr"], None, "pFPR"
    if not value <= bound:
        raise AssertionError(_rate_line(f"{name}@{metrics['beta']:.0%}ValTPR", value, bound, "<=", n)
                             + f" (threshold τ = {metrics['threshold']:.4f} from validation positives)")


def assert_valid_retention_at_least(metrics: Mapping[str, Any], bound: float) -> None:
    """ValidRet@βVal on the audited positives is at least `bound`."""
    __tracebackhide__ = True  # pytest shows the failing test, not this helper
    if not metrics["valid_ret"] >= bound:
        raise AssertionError(_rate_line(f"ValidRet@{metrics['beta']:.0%}Val", metrics["valid_ret"], bound, ">="))


def assert_invalid_selection_at_most(metrics: Mapping[str, Any], bound: float) -> None:
    """The planner picks a verified-invalid branch in at most `bound` of the units."""
    __tracebackhide__ = True  # pytest shows the failing test, not this helper
    if not metrics["invalid_selection"] <= bound:
        raise AssertionError(_rate_line("invalid selection", metrics["invalid_selection"], bound, "<="))
