"""The end of a run (the controller under xdist, or the only process): the terminal summary, the session's exit
status, the JSON and HTML reports."""

from __future__ import annotations

import contextlib
from typing import Any

import pytest

from pytest_plugin.options import AuditConfig
from pytest_plugin.session import Session, is_worker, session_of


def _final_result(config: pytest.Config) -> tuple[Any, str | None]:
    from worldmodel_audit.core.errors import ModelError

    try:
        return session_of(config).result(), None
    except (pytest.fail.Exception, ModelError) as exc:
        return None, str(exc)


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    state = session_of(config)
    if not state.auditing or is_worker(config):
        return
    cfg = state.cfg
    from worldmodel_audit.evaluation.audit import table_row, tie_warning
    from worldmodel_audit.models.scoring import score_kind_hint, uncached_reason

    terminalreporter.section("worldmodel-audit")
    result, error = (None, None) if state.broken else _final_result(config)  # xdist: the controller scores here
    if state.broken:  # shown once: at the end of the run (ERROR, or the stop banner), else here
        terminalreporter.write_line("the model is broken (see the error below): a usage error, not a failed audit"
                                    if state.broken_shown else state.broken)
        return
    if error:
        terminalreporter.write_line(error)
        return
    terminalreporter.write_line(table_row(result))
    reason = uncached_reason(result.model, result.aset) if cfg.cache_path() else None
    if reason:
        terminalreporter.write_line(f"score cache: off ({reason})")
    for hint in (score_kind_hint(result.model, result.scores), tie_warning(result)):
        if hint:
            terminalreporter.write_line(hint)
    for line in _diagnosis_lines(config, result):
        terminalreporter.write_line(line)
    verdict = state.verdict()
    for line in verdict.summary():
        terminalreporter.write_line(line)
    if not verdict.passed and not cfg.report_only:
        terminalreporter.write_line("the gates run whatever -k, -m or node ids selected (they cover the whole "
                                    "split); --audit-report-only turns gating off")
    _corpus_summary(terminalreporter, state)
    stats = state.search_stats
    if stats:
        calls, vacuous, found = (sum(s[k] for s in stats) for k in ("sim_calls", "vacuous", "found"))
        unverified = sum(s.get("unverified", 0) for s in stats)
        terminalreporter.write_line(
            f"search: {len(stats)} (task, operator) cases, {calls} simulator calls, {vacuous} candidates still "
            f"succeeded (not negatives), {found} verified false successes; corpus {cfg.corpus_path()}")
        if unverified:
            terminalreporter.write_line(f"search: unverified: {unverified} replays did not begin at their unit's "
                                        "recorded start")


def _diagnosis_lines(config: pytest.Config, result: Any) -> list[str]:
    """q(a⁺) calibration per split and task, and the sentences diagnosing a model underfit on its training starts
    (train-split runs of --audit-planner included)."""
    from worldmodel_audit.evaluation.calibration import TRAIN, calibration_sentences, calibration_text
    from worldmodel_audit.planning.attack import underfit_lines

    cal, cfg = result.metrics.calibration, session_of(config).cfg
    runs = list(_attack_runs(config).values()) if cfg.split == TRAIN else []  # --audit-split train --audit-planner
    return [calibration_text(cal), *calibration_sentences(cal), *underfit_lines(runs, cfg.max_exploit_rate)]


def _corpus_summary(terminalreporter: Any, state: Session) -> None:
    """What the saved counterexamples were to this run: the model's own (regression tests, or its planner attack's),
    other models' (the transfer suite, or left alone)."""
    from worldmodel_audit.store import corpus

    own, others = state.corpus_split()
    if not own and not others:
        return
    owned = sum(state.owned_by_attack(cx) for cx in own)
    line = (f"counterexamples: {len(own) - owned} of this model's are regression tests "
            f"({corpus.model_folder(state.cfg.corpus_path(), state.model)})")
    line += f", {owned} more are its planner attack's tests" if owned else ""
    line += (f"; {len(others)} of other models are the transfer suite" if state.cfg.transfer else
             f"; {len(others)} of other models are not replayed (--audit-transfer replays them)") if others else ""
    terminalreporter.write_line(line)


def _attack_runs(config: pytest.Config) -> dict[tuple[str, str], Any]:
    """The planner attacks over the whole split (none without --audit-planner); computed once, cached on disk."""
    state = session_of(config)
    if not state.cfg.planners:
        return {}
    try:
        return state.attack_runs()
    except pytest.fail.Exception:
        return {}  # the failing attack tests say why


def pytest_sessionfinish(session: pytest.Session) -> None:
    config = session.config
    state = session_of(config)
    if not state.auditing or is_worker(config):
        return
    cfg = state.cfg
    if config.option.collectonly:
        return
    if state.broken:
        session.exitstatus = pytest.ExitCode.USAGE_ERROR
        return
    result, _ = _final_result(config)  # a failed audit has no result and no report; the summary says why
    if state.broken:  # found only now (under xdist the controller scores last)
        session.exitstatus = pytest.ExitCode.USAGE_ERROR
        return
    verdict = state.verdict() if result is not None else None
    failed = verdict is None or not verdict.passed
    if failed and not cfg.report_only and session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED  # a gate that did not run (-x) fails the session too
    if result is None or not (cfg.report or cfg.html):
        return
    if cfg.report:
        from worldmodel_audit.core.fileio import write_json
        from worldmodel_audit.evaluation.audit import report_json
        from worldmodel_audit.evaluation.verdict import Verdict
        from worldmodel_audit.planning.attack import attack_report

        doc = report_json(result, verdict)
        if cfg.planners:  # the attack's raw figures beside the Table I row, with its own gates of the verdict
            attack_gates = Verdict(tuple(g for g in verdict.gates if g.name.startswith("exploit_rate")), cfg.gate_on)
            doc["planner_attack"] = attack_report(result.model, list(_attack_runs(config).values()), attack_gates)
        loops = _loop_docs(config)
        if loops:
            doc["closed_loop"] = loops
        write_json(cfg.report, doc)
    if cfg.html:
        _write_html(config, result, cfg, verdict)


def _loop_docs(config: pytest.Config) -> list[dict[str, Any]]:
    """The closed-loop and planning-gap figures of the report (none when they could not run: their tests say why)."""
    try:
        return session_of(config).loop_docs()
    except pytest.fail.Exception:
        return []


def _write_html(config: pytest.Config, result: Any, cfg: AuditConfig, verdict: Any) -> None:
    """Write the HTML report, saying so first: its filmstrips replay and render (about a second each)."""
    from worldmodel_audit.present import report
    from worldmodel_audit.store import corpus

    cxs, _ = corpus.split_by_model(cfg.corpus_path(), result.model)  # this model's, this run's saved ones too
    attacks = list(_attack_runs(config).values())
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write("\n")  # the last test's progress line is still open
        reporter.write_line(f"worldmodel-audit: writing the HTML report {cfg.html} " + (
            f"(rendering {report.filmstrip_count(result, cxs, attacks=attacks)} filmstrips)" if cfg.render
            else "(no filmstrips: --audit-no-render)"))
    capture = config.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
        report.write_html(result, cfg.html, cxs, cfg.render, attacks=attacks, verdict=verdict,  # its progress bar
                          loops=_loop_docs(config), transfer=session_of(config).transfer_counterexamples())  # shows
