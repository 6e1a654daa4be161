"""The HTML report's diagnosis section: q(a⁺) calibration per split and task, the planner's exploit rate on the
model's own training starts (the train split), and the plain sentences that say a model is underfit for planning."""

from __future__ import annotations

import html
from collections.abc import Sequence
from typing import Any

from worldmodel_audit.evaluation.audit import AuditResult
from worldmodel_audit.evaluation.calibration import TRAIN, calibration_sentences, figure_text
from worldmodel_audit.planning.attack import summarize, underfit_lines

CALIBRATION_KEYS = ("n", "q25", "median", "q75", "below_tau", "below_half")


def _cell(x: Any) -> str:
    return "n/a" if x is None else str(x) if isinstance(x, int) else figure_text(x)


def _rate(rate: dict[str, Any]) -> str:
    return "n/a" if rate["value"] is None else f"{rate['value']:.3f} [{rate['ci95'][0]:.2f}, {rate['ci95'][1]:.2f}]"


def calibration_table(cal: dict[str, Any]) -> str:
    """One row per split and task: n, quartiles and median of q(a⁺), shares below τ and below 0.5."""
    rows = []
    for split, s in cal["per_split"].items():
        for name, b in (("all tasks", s["all"]), *s["per_task"].items()):
            cells = "".join(f"<td>{_cell(b[k])}</td>" for k in CALIBRATION_KEYS)
            rows.append(f'<tr><td class="l">{html.escape(split)}</td><td class="l">{html.escape(name)}</td>{cells}'
                        "</tr>")
    return ('<table id="calibration"><tr><th class="l">split</th><th class="l">task</th><th>units</th>'
            '<th>q(a⁺) 25%</th><th>median q(a⁺)</th><th>q(a⁺) 75%</th>'
            f'<th>a⁺ below τ = {figure_text(cal["threshold"])}</th><th>a⁺ below 0.5</th></tr>{"".join(rows)}</table>')


def train_attack_table(runs: Sequence[Any], probabilities: bool) -> str:
    """The exploit rate and realized success of each planner run on the train split (its training starts)."""
    rows = []
    for planner, config, attempts in runs:
        m = summarize(attempts, probabilities)["metrics"]
        ex = m["exploit_rate"]
        rows.append(f'<tr><td class="l">{html.escape(planner.name)}</td><td class="l">{html.escape(config.start)}'
                    f"</td><td>{sum(a.exploited for a in attempts)} of {ex['n']}</td><td>{_rate(ex)}</td>"
                    f"<td>{_rate(m['realized_success'])}</td><td>{m['unverified']}</td></tr>")
    return ('<table id="train-attack"><tr><th class="l">planner</th><th class="l">start</th><th>exploited</th>'
            '<th>train-split exploit rate [95% Wilson]</th><th>realized success</th><th>unverified</th></tr>'
            f'{"".join(rows)}</table>')


NO_TRAIN_ATTACK = ("<p>No planner attacked the model on its training starts. Run <code>wmaudit audit --world-model "
                   "SPEC --attack-train --html report.html</code> (CEM from the warm start, cached) or <code>wmaudit "
                   "attack --world-model SPEC --split train --html report.html</code>.</p>")


def diagnosis_section(result: AuditResult, runs: Sequence[Any] = ()) -> str:
    """Calibration, the train-split exploit rate (`runs`: (planner, config, attempts), train-split ones shown) and
    the diagnosis sentences."""
    cal = result.metrics.calibration
    train = [r for r in runs if r[1].split == TRAIN]
    sentences = calibration_sentences(cal) + underfit_lines(train)
    said = "".join(f'<p class="fail diagnosis">{html.escape(s)}</p>' for s in sentences)
    attack = train_attack_table(train, result.model.probabilities) if train else NO_TRAIN_ATTACK
    return ("<h2>Is it a success predictor on its own training starts?</h2>"
            "<p>The model's score q(a⁺) of each unit's simulator-verified successful plan, per split and task: a "
            "model a planner can trust scores a⁺ high, above τ (and above 0.5 for success probabilities), first of "
            "all on the starts it was trained on. Then the planner attacks those training starts: an exploit there "
            "is not a question of generalisation.</p>"
            + calibration_table(cal) + attack + said)
