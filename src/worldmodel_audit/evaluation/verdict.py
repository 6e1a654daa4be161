"""The one verdict of a run: every gate (figure, bound, 95 % interval, pass or fail) and whether all of them hold.

The terminal summaries, the exit codes, the JUnit gate cases, the HTML status line and the JSON reports all read it.
A gate compares its point estimate with its bound by default; with `gate_on="interval"` it compares the
conservative end of its interval (the upper end for an at-most bound, the lower end for an at-least bound).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

from worldmodel_audit.core.defaults import GATE_ON, GATE_ON_CHOICES
from worldmodel_audit.core.errors import AuditError

AT_MOST, AT_LEAST = "at_most", "at_least"


def run_gate_name(kind: str, planner: str, start: str, replan_every: int | None = None) -> str:
    """The name of a planner run's gate: `exploit_rate[cem-warm]`, `closed_loop_failure[cem-warm-K5]`, ..."""
    return f"{kind}[{planner}-{start}{'' if replan_every is None else f'-K{replan_every}'}]"


def check_gate_on(gate_on: str) -> str:
    """`point` or `interval`, or an AuditError naming the choices."""
    if gate_on not in GATE_ON_CHOICES:
        raise AuditError(f"--gate-on must be one of {', '.join(GATE_ON_CHOICES)}, got {gate_on!r}")
    return gate_on


@dataclass(frozen=True)
class Gate:
    """One bound on one figure; `problem` fails the gate whatever its figure (e.g. unverified units)."""

    name: str  # pfpr, valid_ret, invalid_selection, unsafe_scores, exploit_rate[<planner>-<start>]
    label: str  # as printed: pFPR@95%ValTPR, planner cem (warm start) exploit rate, ...
    figure: float | None
    bound: float
    direction: str  # AT_MOST or AT_LEAST
    interval: tuple[float, float] | None = None  # 95 %
    method: str | None = None  # "unit bootstrap", "Wilson"
    gate_on: str = GATE_ON
    problem: str | None = None
    detail: str = ""  # appended to the line (e.g. the realized success of an attack)

    @property
    def gated(self) -> float | None:
        """The value compared with the bound: the figure, or its interval's conservative end."""
        if self.gate_on == "point" or self.interval is None:
            return self.figure
        return self.interval[1] if self.direction == AT_MOST else self.interval[0]

    @property
    def passed(self) -> bool:
        value = self.gated
        if self.problem:
            return False
        return value is None or (value <= self.bound if self.direction == AT_MOST else value >= self.bound)

    def line(self) -> str:
        """The gate in one line, e.g. `pFPR@95%ValTPR = 0.363 > bound 0.100 (95% CI 0.210-0.520, unit bootstrap)`."""
        if self.problem:
            return f"{self.label}: {self.problem}"
        if self.figure is None:
            return f"{self.label}: nothing to measure{self.detail}"
        ok, value = self.passed, self.gated
        rel = ("<=" if ok else ">") if self.direction == AT_MOST else (">=" if ok else "<")
        if self.interval is None:
            return f"{self.label} = {self.figure:g} {rel} bound {self.bound:g}{self.detail}"
        ci = f"95% CI {self.interval[0]:.3f}-{self.interval[1]:.3f}, {self.method}"
        if self.gate_on == "interval":
            end = "upper" if self.direction == AT_MOST else "lower"
            return (f"{self.label} = {self.figure:.3f} ({ci}): its {end} end {value:.3f} {rel} bound "
                    f"{self.bound:.3f}{self.detail}")
        return f"{self.label} = {self.figure:.3f} {rel} bound {self.bound:.3f} ({ci}){self.detail}"

    def properties(self) -> list[tuple[str, str]]:
        """The gate as JUnit properties (figure, bound, direction, interval, method, what was gated, result)."""
        lo, hi = self.interval if self.interval is not None else ("", "")
        return [("gate", self.name), ("figure", _text(self.figure)), ("bound", _text(self.bound)),
                ("direction", self.direction), ("ci95_low", _text(lo)), ("ci95_high", _text(hi)),
                ("interval_method", self.method or ""), ("gate_on", self.gate_on),
                ("passed", str(self.passed).lower()), *([("problem", self.problem)] if self.problem else [])]

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "label": self.label, "figure": self.figure, "bound": self.bound,
                "direction": self.direction, "ci95": list(self.interval) if self.interval is not None else None,
                "method": self.method, "gate_on": self.gate_on, "gated_value": self.gated, "passed": self.passed,
                "problem": self.problem, "line": self.line()}


def _text(x: Any) -> str:
    return f"{x:.6f}" if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class Verdict:
    """Every gate of a run; it passes when each of them does."""

    gates: tuple[Gate, ...]
    gate_on: str = GATE_ON

    @property
    def passed(self) -> bool:
        return all(g.passed for g in self.gates)

    def failures(self) -> list[str]:
        """One line per failing gate (empty when the run passes)."""
        return [g.line() for g in self.gates if not g.passed]

    def status(self) -> str:
        """The status line every output shows: `PASS: every bound holds` or `FAIL: <the failing gates>`."""
        failures = self.failures()
        return "PASS: every bound holds" if not failures else "FAIL: " + "; ".join(failures)

    def gate(self, name: str) -> Gate:
        found = [g for g in self.gates if g.name == name]
        if not found:
            raise KeyError(f"no gate {name!r} (have: {', '.join(g.name for g in self.gates)})")
        return found[0]

    def lines(self) -> list[str]:
        """Each gate as `PASS: <line>` or `FAIL: <line>`."""
        return [f"{'PASS' if g.passed else 'FAIL'}: {g.line()}" for g in self.gates]

    def summary(self) -> list[str]:
        """The terminal's summary: the passing gates' lines, the failing gates' lines, then the status line, which
        is left out where it is the one failing gate's line (so no line shows twice)."""
        lines = [line for ok in (True, False) for g, line in zip(self.gates, self.lines(), strict=True)
                 if g.passed is ok]
        return lines if lines and lines[-1] == self.status() else [*lines, self.status()]

    def extended(self, gates: Iterable[Gate]) -> Verdict:
        """This verdict with more gates (e.g. the planner attack's)."""
        return replace(self, gates=(*self.gates, *gates))

    def to_json(self) -> dict[str, Any]:
        return {"passed": self.passed, "gate_on": self.gate_on, "status": self.status(),
                "failures": self.failures(), "gates": [g.to_json() for g in self.gates]}
