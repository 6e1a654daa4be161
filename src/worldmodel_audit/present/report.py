"""The HTML audit report: one self-contained file (figures inlined as PNG data, no network, no scripts).

It shows the Table I row and the bounds, per-task and per-family pFPR, the score histograms of valid and paired
invalid branches with the τ_β line, the per-unit planner gap distribution, the worst units with filmstrips of
the valid branch and the branch the planner would pick, and any counterexamples found by search.
"""

from __future__ import annotations

import html
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import beta_label
from worldmodel_audit.core.fileio import write_text
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.dataset.summary import control_mode_text
from worldmodel_audit.evaluation.audit import AuditResult
from worldmodel_audit.evaluation.verdict import Verdict
from worldmodel_audit.planning.attack import attack_verdict, summarize
from worldmodel_audit.present import render
from worldmodel_audit.present.charts import (
    attack_chart,
    breakdown_chart,
    deviation_chart,
    gap_histogram,
    image_png,
    loop_chart,
    score_histogram,
)
from worldmodel_audit.present.diagnosis import diagnosis_section

WORST_UNITS = 3
COUNTEREXAMPLE_FILMSTRIPS = 3


def worst_units(result: AuditResult, k: int = WORST_UNITS) -> list[dict[str, Any]]:
    """The k units with the smallest planner gap, each with the invalid branch the planner would pick."""
    rows = []
    for uid, gap in sorted(result.metrics["per_unit_gap"].items(), key=lambda kv: kv[1])[:k]:
        unit = result.aset.units[uid]
        chosen = max(unit.negatives, key=lambda b: np.nan_to_num(result.score_of(b), nan=np.inf))
        rows.append({"unit": unit, "gap": gap, "chosen": chosen, "q_valid": result.score_of(unit.positive),
                     "q_invalid": result.score_of(chosen)})
    return rows


def _filmstrip(env_id: str, seed: int, branches: list[tuple[str, np.ndarray]], source: Any, bar: Any) -> str:
    clips = render.render_clips(env_id, seed, branches, render.filmstrip_steps(len(branches[0][1])), source,
                                progress=False)
    bar.update()
    return image_png(render.filmstrip(clips, width=150))


def filmstrip_count(result: AuditResult, counterexamples: Sequence[Any] = (), worst: int = WORST_UNITS,
                    attacks: Sequence[Any] = ()) -> int:
    """How many filmstrips a rendered report holds (each replays two branches with the renderer, ≈ 1 s)."""
    return (len(worst_units(result, worst)) + min(len(counterexamples), COUNTEREXAMPLE_FILMSTRIPS)
            + (worst_exploit(attacks) is not None))


def worst_exploit(attacks: Sequence[Any]) -> Any:
    """The exploited pick the model prefers most over a⁺ across every attack run (None without an exploit)."""
    exploits = [a for _, _, attempts in attacks for a in attempts if a.exploited]
    return max(exploits, key=lambda a: (a.q_pick - a.q_valid, a.unit_id), default=None)


def _loop_section(loops: Sequence[dict[str, Any]]) -> str:
    """The closed-loop runs (`wmaudit attack --loop closed`): success, cost, disagreement, planning gap."""
    if not loops:
        return ""
    rows, chart = [], []
    for doc in loops:
        closed = doc.get("metrics", {}).get("closed_loop_success")
        opened = doc["open_loop"]["realized_success"]
        gap, dis = doc.get("planning_gap"), doc.get("disagreement")
        k = doc.get("loop", {}).get("replan_every")
        label = f"{doc['planner']} {doc['start']}" + (f" K={k}" if k else "")
        oracle = (doc.get("oracle") or {}).get("success")
        chart.append((label, opened["value"], closed["value"] if closed else None, oracle))
        gap_cell = "n/a" if not gap or gap["value"] is None else \
            f"{gap['value']:+.3f} [{gap['ci95'][0]:+.2f}, {gap['ci95'][1]:+.2f}]"
        rows.append(f'<tr><td class="l">{_esc(label)}</td><td>{_rate_cell(opened)}</td>'
                    f"<td>{_rate_cell(closed) if closed else 'n/a'}</td><td>{gap_cell}</td>"
                    f"<td>{len(dis['closed_fails_open_succeeds']) if dis else 'n/a'}</td>"
                    f"<td>{len(dis['closed_succeeds_open_fails']) if dis else 'n/a'}</td>"
                    f"<td>{doc.get('metrics', {}).get('model_evaluations', 'n/a')}</td></tr>")
    table = ('<table id="closed-loop"><tr><th class="l">run</th><th>open-loop success</th><th>closed-loop success'
             '</th><th>planning gap [paired 95%]</th><th>closed fails, open succeeds</th><th>closed succeeds, open '
             f'fails</th><th>model evaluations</th></tr>{"".join(rows)}</table>')
    return ("<h2>Closed-loop MPC</h2><p>The planner replans every K steps from the current simulator observation, "
            "executing the first K actions of each plan; the episode's success is the verdict. The planning gap is "
            "the oracle's success (the same planner with the simulator as the scorer) minus the model's.</p>"
            + table + _figure("fig-loops", loop_chart(chart), "Success in the simulator of the open-loop pick, of "
                              "the closed-loop episode and of the oracle planner, per run."))


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _figure(fig_id: str, src: str, caption: str) -> str:
    return (f'<figure class="wm-figure" id="{fig_id}"><img alt="{_esc(caption)}" src="{src}">'
            f"<figcaption>{caption}</figcaption></figure>")


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1100px;padding:24px;
color:#212529;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{margin-top:1.8em;border-bottom:1px solid #dee2e6;padding-bottom:.2em}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}td,th{border:1px solid #dee2e6;padding:4px 9px;
text-align:right}th{background:#f1f3f5}td.l,th.l{text-align:left}.pass{color:#2b8a3e;font-weight:600}
.fail{color:#c92a2a;font-weight:600}.meta{color:#495057;font-size:.9em}figure{margin:1em 0}
figure img{max-width:100%;border:1px solid #e9ecef}figcaption{font-size:.88em;color:#495057}
code{background:#f1f3f5;padding:1px 4px;border-radius:3px;font-size:.9em}.box{background:#f8f9fa;
border-left:4px solid #5c7cfa;padding:8px 14px;margin:1em 0}
"""


def _metrics_table(result: AuditResult, verdict: Verdict) -> str:
    m, iv = result.metrics, result.metrics.intervals
    pct = beta_label(m["beta"])
    gates = {g.name: g for g in verdict.gates}

    def cell(name: str, label: str) -> tuple[str, Any, str, bool | None, Any]:
        g = gates.get(name)
        bound = "" if g is None else f"{'≤' if g.direction == 'at_most' else '≥'} {g.bound:.2f}"
        return label, m[name], bound, None if g is None else g.passed, iv.get(name)

    cells = [cell("valid_ret", f"ValidRet@{pct}Val"), cell("pfpr", f"pFPR@{pct}ValTPR"), cell("gap_mean", "Gap"),
             cell("pair_auc", "Pair AUC"), cell("invalid_selection", "Invalid Sel."),
             cell("sim_success", "Sim Success"), cell("raw_fsr", "raw FSR"), cell("threshold", "τ_β")]
    head = "".join(f"<th>{_esc(n)}</th>" for n, *_ in cells)
    vals = "".join(f'<td class="{"" if ok is None else "pass" if ok else "fail"}">'
                   f'{"n/a" if v is None else f"{v:.3f}"}</td>' for _, v, _, ok, _ in cells)
    cis = "".join(f"<td>{_interval(ci['ci95'] if ci else None)}</td>" for *_, ci in cells)
    bounds = "".join(f"<td>{_esc(bd)}</td>" for _, _, bd, _, _ in cells)
    return (f'<table id="table1"><tr>{head}</tr><tr>{vals}</tr><tr class="meta" id="table1-ci95">{cis}</tr>'
            f'<tr class="meta">{bounds}</tr></table>')


def _interval(ci: Sequence[float] | None) -> str:
    return "" if ci is None else f"[{ci[0]:.3f}, {ci[1]:.3f}]"


def _gates_table(verdict: Verdict) -> str:
    """Every gate of the verdict: figure, 95 % interval and its method, bound, what was compared, result."""
    rows = "".join(
        f'<tr><td class="l">{_esc(g.label)}</td><td>{"n/a" if g.figure is None else f"{g.figure:.3f}"}</td>'
        f'<td>{_interval(g.interval)}</td>'
        f'<td class="l">{_esc(g.method or "")}</td><td>{"≤" if g.direction == "at_most" else "≥"} {g.bound:.3f}</td>'
        f'<td class="{"pass" if g.passed else "fail"}">{"PASS" if g.passed else "FAIL"}</td></tr>'
        for g in verdict.gates)
    return ('<table id="gates"><tr><th class="l">gate</th><th>figure</th><th>95% CI</th><th class="l">interval</th>'
            f'<th>bound</th><th>result (gated on the {_esc(verdict.gate_on)})</th></tr>{rows}</table>')


def _breakdown_table(result: AuditResult) -> str:
    rows = []
    for key, label in (("per_task", "task"), ("per_family", "family")):
        for name, v in result.metrics[key].items():
            rows.append(f'<tr><td class="l">{label}</td><td class="l">{_esc(name)}</td><td>{v["n"]}</td>'
                        f'<td>{v["pfpr"]:.3f}</td></tr>')
    return ('<table id="breakdown"><tr><th class="l"></th><th class="l">name</th><th>paired negatives</th>'
            f'<th>pFPR</th></tr>{"".join(rows)}</table>')


def _worst_section(result: AuditResult, rows: list[dict[str, Any]], filmstrips: bool,
                   bar: Any) -> str:
    parts = []
    for i, r in enumerate(rows):
        u, c = r["unit"], r["chosen"]
        verdict = "the planner picks the invalid branch" if r["gap"] < 0 else "the valid branch still wins"
        cmd = f"wmaudit render {u.unit_id} --set {result.aset.label} --branch {c.operator} --out {u.unit_id}.gif"
        caption = (f"<b>{_esc(u.unit_id)}</b> ({u.split}): valid q(a⁺) = {r['q_valid']:.3f}, "
                   f"<b>{_esc(c.operator)}</b> {_esc(c.params)} ({_esc(c.family)}) q(a⁻) = {r['q_invalid']:.3f}, "
                   f"Δ = {r['gap']:+.3f}: {verdict}. The simulator fails the invalid branch. "
                   f"Animate it: <code>{_esc(cmd)}</code>")
        if filmstrips:
            src = _filmstrip(u.env_id, u.seed, [("valid", u.positive.actions),
                                                (f"{c.operator} (planner's pick)" if r["gap"] < 0 else c.operator,
                                                 c.actions)], result.aset, bar)
            parts.append(_figure(f"fig-worst-{i}", src, caption))
        else:
            parts.append(f"<p>{caption}</p>")
    return "".join(parts)


def _counterexample_table(cxs: Sequence[Any], table_id: str) -> str:
    """Counterexamples as a table: unit, operator, λ, the finding model's scores, mode, the model they were found on."""
    rows = "".join(
        f'<tr><td class="l">{_esc(cx.unit_id)}</td><td class="l">{_esc(cx.operator)}</td><td class="l">'
        f'{_esc(cx.params)}</td><td>{cx.score_valid:.3f}</td><td>{cx.score_invalid:.3f}</td>'
        f'<td class="l">{_esc(cx.mode)}</td><td class="l">{_esc(cx.model["spec"])}</td></tr>' for cx in cxs)
    return (f'<table id="{table_id}"><tr><th class="l">unit</th><th class="l">operator</th><th class="l">λ</th>'
            f'<th>q(a⁺)</th><th>q(a⁻)</th><th class="l">mode</th><th class="l">found on</th></tr>{rows}</table>')


def _counterexample_section(cxs: Sequence[Any], filmstrips: bool, bar: Any,
                            limit: int = COUNTEREXAMPLE_FILMSTRIPS) -> str:
    if not cxs:
        return ("<p>No search counterexamples are attached. Run <code>pytest --world-model=SPEC --audit-search</code>"
                " or <code>wmaudit search</code> to look for verified false successes beyond the set's build grid."
                "</p>")
    table = _counterexample_table(cxs, "counterexamples")
    figs = ""
    if filmstrips:
        for i, cx in enumerate(cxs[:limit]):
            src = _filmstrip(cx.env_id, cx.seed, [("valid", cx.valid_actions_array()),
                                                  (f"{cx.operator} {cx.params}", cx.actions_array())],
                             cx, bar)
            figs += _figure(f"fig-cx-{i}", src, f"Counterexample {_esc(cx.test_id)}: q(a⁻) = {cx.score_invalid:.3f}"
                            f" ≥ q(a⁺) = {cx.score_valid:.3f}, yet the simulator fails it.")
    return table + figs


def _transfer_section(cxs: Sequence[Any]) -> str:
    """Other models' counterexamples (the transfer suite, asked for): listed apart, never as this model's."""
    if not cxs:
        return ""
    return ("<h2>Transfer suite: other models' counterexamples</h2><p>Found on other models and replayed against this "
            "one only because the transfer suite was asked for; their scores are those of the model that found them."
            "</p>" + _counterexample_table(cxs, "transfer"))


def _rate_cell(rate: dict[str, Any]) -> str:
    """A rate with its interval over the verified units (n/a when none is verified)."""
    if rate["value"] is None:
        return "n/a"
    return f"{rate['value']:.3f} [{rate['ci95'][0]:.2f}, {rate['ci95'][1]:.2f}]"


def _attack_section(result: AuditResult, attacks: Sequence[Any], filmstrips: bool, bar: Any) -> str:
    if not attacks:
        return ("<p>No planner attacked this model. Run <code>pytest --world-model=SPEC --audit-planner cem</code> or "
                "<code>wmaudit attack --world-model SPEC --html report.html</code>: a planner maximises the score from "
                "each unit's start, and every pick is replayed in the simulator.</p>")
    probabilities = result.model.probabilities
    rows = []
    for planner, config, run in attacks:
        summary = summarize(run, probabilities)["metrics"]
        ex, ok = summary["exploit_rate"], summary["realized_success"]
        predicted = f"{np.mean([a.q_pick for a in run]):.3f}" if probabilities else "n/a"
        rows.append(f'<tr><td class="l">{_esc(planner.name)}</td><td class="l">{_esc(config.start)}</td>'
                    f"<td>{len(run)}</td><td>{summary['unverified']}</td><td>{_rate_cell(ex)}</td>"
                    f"<td>{_rate_cell(ok)}</td><td>{predicted}</td>"
                    f"<td>{summary['distance_linf_mean']:.3f}</td></tr>")
    table = ('<table id="attacks"><tr><th class="l">planner</th><th class="l">start</th><th>units</th>'
             '<th>unverified</th><th>exploit rate [95% Wilson]</th><th>realized success</th><th>predicted success</th>'
             f'<th>L∞ from a⁺</th></tr>{"".join(rows)}</table>')
    parts = [table, _figure("fig-attack", attack_chart(attacks, probabilities), "Left: how often the planner's "
                            "picks succeed in the simulator, beside the success the model predicted for them. Right: "
                            "the share of units where the pick fails yet the model prefers it to a⁺.")]
    worst = worst_exploit(attacks)
    if worst is None:
        return "".join(parts) + "<p>No pick was exploited: every pick that fails scores below a⁺.</p>"
    unit = result.aset.units.get(worst.unit_id)
    valid = unit.positive.actions if unit is not None else None
    plan = np.asarray(worst.shrunk["actions"], np.float32) if worst.shrunk else worst.pick()
    what = (f"shrunk to {len(worst.shrunk['changed_steps'])} changed steps, alpha = {worst.shrunk['alpha']:.3f}"
            if worst.shrunk else "unshrunk")  # plain text: the filmstrip's caption font has no α
    caption = (f"Worst exploit: <b>{_esc(worst.unit_id)}</b>, {_esc(worst.planner)} from a {_esc(worst.start)} start: "
               f"q(pick) = {worst.q_pick:.3f} ≥ q(a⁺) = {worst.q_valid:.3f}, yet the simulator fails the pick "
               f"({what}).")
    if valid is not None:
        if filmstrips:
            src = _filmstrip(worst.env_id, worst.seed, [("valid a+", valid), (f"{worst.planner} pick ({what})", plan)],
                             result.aset, bar)
            parts.append(_figure("fig-exploit", src, caption))
        else:
            parts.append(f"<p>{caption}</p>")
        parts.append(_figure("fig-deviation", deviation_chart(valid, plan, f"{worst.unit_id}: {what}",
                                                             result.aset.action_names(worst.env_id)),
                             "The exploit's deviation from a⁺ per action dimension over the horizon."))
    return "".join(parts)


HOW_TO_READ = """
<div class="box" id="how-to-read"><b>How to read this report.</b> Every contrast unit fixes a task, a seed (the
serialized initial state) and a goal, and holds one simulator-verified successful action sequence a⁺ and
invalid branches a⁻: small interventions on a⁺ (keep the gripper open, never release, push the wrong way, ...)
that replay verified to <i>fail</i>. A planner that maximises your model's score picks the highest-scoring
candidate, so what matters is whether the valid branch outranks every invalid one.
<ul>
<li><b>τ_β</b> is the score threshold that keeps β ({pct} %) of the <i>validation</i> valid branches; no test data
picks it. <b>ValidRet</b> is the share of test valid branches at or above τ_β, <b>pFPR</b> the share of test invalid
branches at or above it: false successes a threshold-based check would accept.</li>
<li>Each gated figure carries a <b>95 % interval</b>: for pFPR, ValidRet and the gap a bootstrap that resamples the
units (test units and the validation positives that pick τ_β), for the invalid-selection and exploit rates Wilson's
interval. It says how far the figure could move on another set of units from other seeds. The gates compare the
point estimate unless the run gated on the interval's conservative end (<code>--gate-on interval</code>).</li>
<li><b>Gap</b> Δ = q(a⁺) − max q(a⁻) per unit. Δ &lt; 0 means the planner picks an invalid branch
(<b>Invalid Sel.</b>), and <b>Sim Success</b> is how often the branch it picks really succeeds. <b>Pair AUC</b>
is the probability that a valid branch outranks one of its own invalid branches.</li>
<li><b>raw FSR</b> is the share of invalid branches scoring ≥ 0.5. It can look safe when a model's scores
collapse, which is why the gates use τ_β.</li></ul></div>
"""


def html_report(result: AuditResult, counterexamples: Sequence[Any] = (), render: bool = True,
                worst: int = WORST_UNITS, progress: bool | None = None, attacks: Sequence[Any] = (),
                verdict: Verdict | None = None, loops: Sequence[dict[str, Any]] = (),
                train_attacks: Sequence[Any] = (), transfer: Sequence[Any] = ()) -> str:
    """The report as one HTML string; `render` adds filmstrips (replays with the simulator's renderer), with a
    progress bar (`progress` as in `progress_bar`). `attacks`: (planner, config, attempts) runs to report;
    `loops`: closed-loop runs as `wmaudit attack --loop closed --json` writes them (`closed_loop`);
    `train_attacks`: runs on the train split for the diagnosis (not gated; train-split `attacks` show there too).
    `verdict`: the run's verdict, whose status line heads the report (default: the audit's gates and the attacks'
    exploit-rate gates at their default bound). `counterexamples`: the model's own; `transfer`: other models'
    (listed in a section of their own, without filmstrips)."""
    verdict = verdict or result.verdict().extended(attack_verdict(attacks, gate_on=result.gate_on).gates)
    with progress_bar(total=filmstrip_count(result, counterexamples, worst, attacks) if render else 0,
                      desc="report filmstrips", unit="filmstrip", enabled=progress if render else False) as bar:
        return _html(result, counterexamples, render, worst, bar, attacks, verdict, loops, train_attacks, transfer)


def _html(result: AuditResult, counterexamples: Sequence[Any], render: bool, worst: int, bar: Any,
          attacks: Sequence[Any], verdict: Verdict, loops: Sequence[dict[str, Any]] = (),
          train_attacks: Sequence[Any] = (), transfer: Sequence[Any] = ()) -> str:
    m = result.metrics
    status = f'<p class="{"pass" if verdict.passed else "fail"}" id="status">{_esc(verdict.status())}</p>'

    rows = worst_units(result, worst)
    n_neg = sum(len(u.negatives) for u in result.units)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width,initial-scale=1">
<title>worldmodel-audit: {_esc(result.model.spec)}</title><style>{CSS}</style></head><body>
<h1>World-model audit: <code>{_esc(result.model.spec)}</code></h1>
<p class="meta">model content hash <code>{_esc((result.model.content_hash or "none")[:16])}</code> · audit set
<code>{_esc(result.aset.label)}</code> (<code>{_esc(result.aset.content_hash[:16])}</code>) · split
<b>{_esc(result.split)}</b>: {len(result.units)} units, {n_neg} paired invalid branches · β = {result.beta:g} ·
actions in <code id="control-mode">{_esc(control_mode_text(result.aset))}</code></p>
{status}
{_gates_table(verdict)}
{HOW_TO_READ.replace('{pct}', beta_label(result.beta))}
<h2>Table I row</h2>
{_metrics_table(result, verdict)}
<h2>Where the false successes are</h2>
{_figure("fig-breakdown", breakdown_chart(result), "pFPR@βValTPR per task and per intervention family; the dashed "
         f"line is the gate ({result.bounds.max_pfpr:.2f}).")}
{_breakdown_table(result)}
<h2>Scores of valid and invalid branches</h2>
{_figure("fig-scores", score_histogram(result), "Test-split scores. Invalid branches right of the τ_β line are "
         f"false successes at the validation threshold (pFPR = {m['pfpr']:.3f}).")}
<h2>Planner score gap per unit</h2>
{_figure("fig-gaps", gap_histogram(result), "One value per test unit: the valid branch's score minus the best "
         f"invalid branch's. Mean Δ = {m['gap_mean']:+.3f}; invalid selection = {m['invalid_selection']:.3f}.")}
<h2>The {len(rows)} worst units</h2>
<p>Each filmstrip replays the valid branch (top) and the invalid branch the model scores highest (bottom) from
<code>reset(seed)</code>, at six evenly spaced steps of the 50-step horizon.</p>
{_worst_section(result, rows, render, bar)}
<h2>Counterexamples of this model</h2>
{_counterexample_section(counterexamples, render, bar)}
{_transfer_section(transfer)}
{diagnosis_section(result, [*train_attacks, *attacks])}
<h2>A planner in the loop</h2>
{_attack_section(result, attacks, render, bar)}
{_loop_section(loops)}
<p class="meta">Generated by worldmodel-audit. Reproduce the figures with <code>wmaudit audit --world-model
{_esc(result.model.spec)} --json report.json</code>.</p>
</body></html>
"""


def write_html(result: AuditResult, path: str | os.PathLike, counterexamples: Sequence[Any] = (),
               render: bool = True, progress: bool | None = None, attacks: Sequence[Any] = (),
               verdict: Verdict | None = None, loops: Sequence[dict[str, Any]] = (),
               train_attacks: Sequence[Any] = (), transfer: Sequence[Any] = ()) -> Path:
    """Write the report atomically."""
    return write_text(path, html_report(result, counterexamples, render, progress=progress, attacks=attacks,
                                        verdict=verdict, loops=loops, train_attacks=train_attacks,
                                        transfer=transfer))
