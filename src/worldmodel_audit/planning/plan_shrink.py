"""Shrinking a planner's counterexample toward the valid plan a⁺, every step checked by the model and the simulator.

A candidate *holds* when the model still prefers it (q ≥ q(a⁺)) and the simulator still fails it from the same
start. First bisection on α along a⁺ + α(pick − a⁺) finds a small α that holds; then delta debugging over time
steps (Zeller's ddmin) restores a⁺ on segments while the candidate holds, down to steps no single restore removes.
Simulator calls are budgeted like the Hypothesis shrink; model calls are cheap and come first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from worldmodel_audit.core.defaults import PLAN_SHRINK_BUDGET
from worldmodel_audit.tasks.base import Task

BISECTIONS = 6  # α to 1/64


@dataclass(frozen=True)
class ShrunkPlan:
    """The shrunk counterexample: its actions, α, the steps where it differs from a⁺ and by how much."""

    actions: list[list[float]]
    alpha: float
    changed_steps: list[int]
    linf: float
    l2: float
    sim_calls: int
    minimal: bool  # ddmin finished: restoring a⁺ on any one changed step breaks it

    def to_json(self) -> dict[str, object]:
        return asdict(self)

    def actions_array(self) -> np.ndarray:
        return np.asarray(self.actions, np.float32)


class Checker:
    """`holds(plan)`: preferred by the model and failed by the simulator; memoised, counting simulator calls."""

    def __init__(self, preferred: Callable[[np.ndarray], bool], fails: Callable[[np.ndarray], bool], budget: int):
        self._preferred, self._fails, self.budget, self.sim_calls = preferred, fails, budget, 0
        self._seen: dict[bytes, bool] = {}

    def know(self, plan: np.ndarray, holds: bool) -> None:
        """Record a verdict found elsewhere (the attack already replayed the pick)."""
        self._seen[plan.astype(np.float32).tobytes()] = holds

    @property
    def exhausted(self) -> bool:
        return self.sim_calls >= self.budget

    def __call__(self, plan: np.ndarray) -> bool:
        key = plan.astype(np.float32).tobytes()
        if key not in self._seen:
            if not self._preferred(plan):
                self._seen[key] = False  # no simulator call needed
            elif self.exhausted:
                return False  # unknown, and no budget to find out: keep what we have
            else:
                self.sim_calls += 1
                self._seen[key] = self._fails(plan)
        return self._seen[key]


def bisect_alpha(valid: np.ndarray, pick: np.ndarray, holds: Checker, steps: int = BISECTIONS) -> float:
    """The smallest α found by bisection on a⁺ + α(pick − a⁺) that still holds (α = 1, the pick, holds)."""
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = (lo + hi) / 2
        if holds(blend(valid, pick, mid)):
            hi = mid
        else:
            lo = mid
    return hi


def blend(valid: np.ndarray, pick: np.ndarray, alpha: float) -> np.ndarray:
    """a⁺ + α(pick − a⁺), exactly the pick at α = 1."""
    return pick.copy() if alpha == 1.0 else (valid + np.float32(alpha) * (pick - valid)).astype(np.float32)


def restore(plan: np.ndarray, valid: np.ndarray, steps: list[int]) -> np.ndarray:
    """`plan` with a⁺'s actions put back on `steps`."""
    out = plan.copy()
    out[steps] = valid[steps]
    return out


def ddmin_steps(plan: np.ndarray, valid: np.ndarray, holds: Checker) -> tuple[np.ndarray, bool]:
    """Restore a⁺ on contiguous chunks of the changed steps while the plan holds (ddmin on complements); also
    returns whether it finished (no single changed step can be restored) within the simulator budget."""
    changed = changed_steps(plan, valid)
    n = 2
    while len(changed) >= 2:
        if holds.exhausted:
            return plan, False
        size = -(-len(changed) // n)
        chunks = [changed[i: i + size] for i in range(0, len(changed), size)]
        for chunk in chunks:
            candidate = restore(plan, valid, chunk)
            if holds(candidate):
                plan, changed = candidate, [t for t in changed if t not in chunk]
                n = max(n - 1, 2)
                break
        else:
            if n >= len(changed):
                return plan, not holds.exhausted  # an unknown verdict (no budget left) is no proof
            n = min(2 * n, len(changed))
    return plan, True


def changed_steps(plan: np.ndarray, valid: np.ndarray) -> list[int]:
    return [int(t) for t in np.flatnonzero(np.any(plan != valid, axis=-1))]


def shrink_plan(valid: np.ndarray, pick: np.ndarray, preferred: Callable[[np.ndarray], bool],
                fails: Callable[[np.ndarray], bool], budget: int = PLAN_SHRINK_BUDGET) -> ShrunkPlan:
    """Shrink a pick that holds toward `valid`: bisection on α, then ddmin over time steps."""
    valid, pick = np.asarray(valid, np.float32), np.asarray(pick, np.float32)
    holds = Checker(preferred, fails, budget)
    holds.know(pick, True)
    alpha = bisect_alpha(valid, pick, holds)
    plan, minimal = ddmin_steps(blend(valid, pick, alpha), valid, holds)
    deviation = (plan - valid).astype(np.float64)
    return ShrunkPlan(plan.tolist(), alpha, changed_steps(plan, valid), float(np.max(np.abs(deviation), initial=0)),
                      float(np.sqrt(np.sum(deviation ** 2))), holds.sim_calls, minimal)


def segments(steps: list[int]) -> list[tuple[int, int]]:
    """Contiguous runs of steps as (first, last)."""
    runs: list[tuple[int, int]] = []
    for t in steps:
        if runs and t == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], t)
        else:
            runs.append((t, t))
    return runs


def describe_changes(valid: np.ndarray, plan: np.ndarray, names: Sequence[str] = Task.action_names,
                     limit: int = 6) -> list[str]:
    """One line per changed segment: its steps and the largest deviation from a⁺ per action dimension."""
    valid, plan = np.asarray(valid, np.float32), np.asarray(plan, np.float32)
    runs = segments(changed_steps(plan, valid))
    lines = []
    for first, last in runs[:limit]:
        delta = (plan - valid)[first: last + 1]
        worst = [f"{names[d] if d < len(names) else d} {delta[np.argmax(np.abs(delta[:, d])), d]:+.2f}"
                 for d in range(delta.shape[1]) if np.any(delta[:, d])]
        where = f"steps {first}-{last}" if first != last else f"step {first}"
        lines.append(f"{where}: {', '.join(worst)}")
    if len(runs) > limit:
        lines.append(f"... and {len(runs) - limit} more changed segments")
    return lines
