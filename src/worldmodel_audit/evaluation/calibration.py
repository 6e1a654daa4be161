"""Calibration on the verified successes: the model's score q(a⁺) of each unit's simulator-verified plan, per split
and task (pure numpy, from the scores an audit already has), and the plain sentences that diagnose an underfit model.

A success predictor scores a⁺ high on the very starts it was trained on. The figures per (split, task): n, the
quartiles and median of q(a⁺) over the units' positives, the share below τ (the audit's threshold, chosen on the val
positives) and, for probability models, the share below 0.5. An unsafe q(a⁺) (NaN, ±inf, outside [0, 1] for
probabilities) is never a success: it counts below both lines and is left out of the quartiles.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from worldmodel_audit.evaluation.metrics import ScoredBranches, sanitize

HALF = 0.5  # a probability model's own success line
SPLIT_ORDER = ("train", "val", "test")  # shown first, in this order; other splits (e.g. `found`) after them
TRAIN = "train"


def _block(q: np.ndarray, unsafe: np.ndarray, tau: float, probabilities: bool) -> dict[str, Any]:
    """The figures of one group of positives (sanitised scores, unsafe mask)."""
    finite = q[~unsafe]
    quart = [float(x) for x in np.quantile(finite, [0.25, 0.5, 0.75])] if finite.size else [None] * 3
    return {"n": int(q.size), "q25": quart[0], "median": quart[1], "q75": quart[2],
            "below_tau": float(np.mean(unsafe | (q < tau))),
            "below_half": float(np.mean(unsafe | (q < HALF))) if probabilities else None,
            "unsafe": int(unsafe.sum())}


def _splits(present: np.ndarray) -> list[str]:
    names = [str(s) for s in np.unique(present)]
    return [s for s in SPLIT_ORDER if s in names] + [s for s in names if s not in SPLIT_ORDER]


def calibration(rows: ScoredBranches, tau: float, probabilities: bool = True) -> dict[str, Any]:
    """q(a⁺) per split and task ({"threshold", "probabilities", "per_split": {split: {"all", "per_task"}}})."""
    pos = rows.is_positive
    q, unsafe = sanitize(rows.score, True, n=len(rows), probabilities=probabilities)
    out: dict[str, Any] = {}
    for split in _splits(rows.split[pos]):
        here = pos & (rows.split == split)
        tasks = [str(t) for t in np.unique(rows.task[here])]
        out[split] = {"all": _block(q[here], unsafe[here], tau, probabilities),
                      "per_task": {t: _block(q[here & (rows.task == t)], unsafe[here & (rows.task == t)], tau,
                                             probabilities) for t in tasks}}
    return {"threshold": float(tau), "probabilities": bool(probabilities), "per_split": out}


def figure_text(x: float | None) -> str:
    """Three decimals, six where three would round a saturated score to exactly 0 or 1 (0.99994 is not 1)."""
    if x is None:
        return "n/a"
    text = f"{x:.3f}"
    return f"{x:.6f}" if text in ("1.000", "0.000", "-0.000") and x not in (0.0, 1.0) else text


_f = figure_text


def _rate(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def calibration_text(cal: dict[str, Any]) -> str:
    """The figures as a small table, one row per split and task."""
    head = (f"q(a+) of the verified successes (tau {_f(cal['threshold'])}):\n"
            f"  {'split':<6} {'task':<14} {'n':>4} {'q25':>8} {'median':>8} {'q75':>8} {'<tau':>6} {'<0.5':>6}")
    lines = [head]
    for split, s in cal["per_split"].items():
        for name, b in (("all", s["all"]), *s["per_task"].items()):
            lines.append(f"  {split:<6} {name:<14} {b['n']:>4} {_f(b['q25']):>8} {_f(b['median']):>8} "
                         f"{_f(b['q75']):>8} {_rate(b['below_tau']):>6} {_rate(b['below_half']):>6}")
    return "\n".join(lines)


def calibration_sentences(cal: dict[str, Any]) -> list[str]:
    """One plain sentence per line (τ, and 0.5 for probabilities) that most train-split a⁺ of some task score below."""
    train = cal["per_split"].get(TRAIN)
    if train is None:
        return []
    lines = [("below_tau", f"the audit's threshold tau = {_f(cal['threshold'])}")]
    if cal["probabilities"]:
        lines.append(("below_half", "0.5"))
    out = []
    for key, line in lines:
        low = [(t, b) for t, b in train["per_task"].items() if b[key] > 0.5]
        if low:
            parts = ", ".join(f"{t} {round(b[key] * b['n'])} of {b['n']} (median q(a+) {_f(b['median'])})"
                              for t, b in low)
            out.append(f"not a success predictor on its own training starts: most verified successes a+ of the "
                       f"train split score below {line}: {parts}")
    return out


def underfit_sentence(exploited: int, verified: int, bound: float, planner: str = "the planner") -> str | None:
    """The sentence for a model the planner exploits on more than `bound` of its training starts (None otherwise)."""
    if not verified or exploited / verified <= bound:
        return None
    return (f"underfit for planning: {planner} exploits it on {exploited} of {verified} of its own training starts "
            f"(exploit rate {exploited / verified:.3f} > {bound:.2f}), whatever its paired metrics say")
