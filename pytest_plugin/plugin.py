"""pytest plugin: `pytest --world-model=SPEC` audits a planner-facing world model on an audit set.

Thin glue over `worldmodel_audit` (options, collection, fixtures, summary), which it imports lazily: a
pytest run that uses neither `--world-model` nor an audit fixture imports neither the library, torch nor
ManiSkill. With `--world-model` and no test paths it runs the built-in suite (`audit_suite.py`).
"""

from __future__ import annotations

import contextlib
import itertools
from pathlib import Path
from typing import Any

import pytest

from pytest_plugin.options import YIELDED, AuditConfig, add_command_line, add_ini, command_line, valued_flags
from pytest_plugin.session import SESSION, Session, marker_names, session_of, task_mark, user_error

BUILTIN_SUITE = Path(__file__).with_name("audit_suite.py")
SEARCH_SUITE = Path(__file__).with_name("search_suite.py")
REGRESSION_SUITE = Path(__file__).with_name("regression_suite.py")
PLANNER_SUITE = Path(__file__).with_name("planner_suite.py")
TRANSFER_SUITE = Path(__file__).with_name("transfer_suite.py")
SUITES = (BUILTIN_SUITE, SEARCH_SUITE, REGRESSION_SUITE, TRANSFER_SUITE, PLANNER_SUITE)
CORPUS_GATES = {str(REGRESSION_SUITE): "test_regressions_at_most_bound",
                str(TRANSFER_SUITE): "test_transfer_at_most_bound"}  # the saved counterexamples' gates
# the suites lie outside the user's rootdir: their node ids get this folder, so JUnit reads a classname such as
# `worldmodel_audit.audit_suite`, and an id from the report, pasted back, runs (see `_pasted`)
SUITE_ID_ROOT = "worldmodel_audit"
# the gates: tests of the built-in suites that run whatever -k, -m or --deselect selected, and in a run of the user's
# own files too (the audit's gates join them), so a failed gate is always a failed test the run shows
AUDIT_GATES = ("test_pfpr_at_most_bound", "test_valid_retention_at_least_bound",
               "test_invalid_selection_at_most_bound", "test_scores_are_safe")
GATES = (*AUDIT_GATES, *CORPUS_GATES.values(), "test_exploit_rate_at_most_bound",
         "test_closed_loop_failure_at_most_bound", "test_planning_gap_at_most_bound")
GATE_ITEMS = pytest.StashKey[list]()


def pytest_addoption(parser: pytest.Parser) -> None:
    add_ini(parser)


@pytest.hookimpl(wrapper=True)
def pytest_load_initial_conftests(early_config: pytest.Config, parser: pytest.Parser, args: list[str]) -> Any:
    """Add the command-line options after the initial conftests, so one that defines `--world-model` itself wins."""
    paths = early_config.known_args_namespace.file_or_dir
    flags = valued_flags()
    for flag, value in itertools.pairwise(args):
        if flag in flags and value in paths:
            paths.remove(value)  # `--world-model ckpt.pt`, parsed before our options exist, names no test path
    result = yield
    taken = early_config.stash[YIELDED] = add_command_line(parser)
    if taken:
        off = "the worldmodel-audit plugin is off for this run" if "--world-model" in taken else (
            "worldmodel-audit reads these settings from the ini file only")
        early_config.issue_config_time_warning(pytest.PytestConfigWarning(
            f"worldmodel-audit: {', '.join(sorted(taken))} already defined by a conftest or another plugin; {off} "
            "(rename that option, or pass -p no:worldmodel_audit)"), stacklevel=2)
    return result


def pytest_configure(config: pytest.Config) -> None:
    session = config.stash[SESSION] = Session(config)
    config.pluginmanager.register(session, "worldmodel-audit-session")
    config.pluginmanager.register(GatesBack(), "worldmodel-audit-gates")
    config.addinivalue_line("markers", "audit_select(task=None, family=None, operator=None, split=None): restrict "
                                       "the units an `audit_unit` test is parametrised over")
    if not session.auditing:
        return
    session.cfg  # noqa: B018 (resolved first: a bad option value is a usage error before anything loads)
    # ManiSkill 3.0.1 passes numpy arrays through torch in a way numpy 2 deprecates, on every step; not ours to fix.
    config.addinivalue_line("filterwarnings", "ignore:__array_wrap__ must accept context:DeprecationWarning")
    for name in marker_names():
        config.addinivalue_line("markers", f"{name}: audit units of this task or family")
    session.load_inputs()  # a bad spec, set or option: one usage error now, not one failure per test
    session.corpus_split()  # the saved counterexamples as they are before this run saves any (a malformed one: now)
    config.args = _with_suites(config, [_pasted(arg) for arg in config.args])


def _with_suites(config: pytest.Config, args: list[str]) -> list[str]:
    """The test paths with the built-in suites this run needs: the audit (the whole suite with no paths of the
    user's, else its gates), the model's saved counterexamples (likewise), the transfer suite, search, planners."""
    session = session_of(config)
    cfg, corpus = session.cfg, [str(REGRESSION_SUITE)] if session.counterexamples() else []
    corpus += [str(TRANSFER_SUITE)] if session.transfer_counterexamples() else []
    if config.args_source != pytest.Config.ArgsSource.ARGS:
        # --world-model on the command line with no paths: the built-in suite alone; `world_model` in the ini
        # file: the built-in suite in addition to the user's own testpaths, which it must not replace
        args = [str(BUILTIN_SUITE)] if command_line(config, "world_model") else [*args, str(BUILTIN_SUITE)]
    if str(BUILTIN_SUITE) in args:
        args += corpus  # saved counterexamples: regression tests, run before any new search
    else:  # the user's own files: the audit's gates, and the saved counterexamples' gates, run beside them
        args += [f"{BUILTIN_SUITE}::{name}" for name in AUDIT_GATES]
        args += [f"{suite}::{CORPUS_GATES[suite]}" for suite in corpus]
    return args + [str(SEARCH_SUITE)] * cfg.search + [str(PLANNER_SUITE)] * bool(cfg.planners)


def _pasted(arg: str) -> str:
    """A suite's node id as reported (`worldmodel_audit/audit_suite.py::test_...`, or `::test_...`) -> its path."""
    if arg.startswith("::"):
        return f"{BUILTIN_SUITE}{arg}"
    for suite in SUITES:
        if arg.startswith(f"{SUITE_ID_ROOT}/{suite.name}::"):
            return f"{suite}{arg.partition(suite.name)[2]}"
    return arg


@pytest.hookimpl(tryfirst=True)
def pytest_pycollect_makemodule(module_path: Path, parent: pytest.Collector) -> pytest.Module | None:
    """Our suites' modules, with node ids a CI dashboard can group (the default would be `::test_...`)."""
    if module_path not in SUITES or not session_of(parent.config).auditing:
        return None
    return pytest.Module.from_parent(parent, path=module_path, nodeid=f"{SUITE_ID_ROOT}/{module_path.name}")


def pytest_collection_finish(session: pytest.Session) -> None:
    """Score before the first test, saying so: a cold run is otherwise silent while the model scores every branch."""
    state = session_of(session.config)
    if not state.auditing or _is_worker(session.config) or session.config.option.collectonly or not session.items:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        from worldmodel_audit.models.scoring import uncached_reason

        aset = state.audited_set()
        cached = state.cfg.cache_path() is not None and uncached_reason(state.model, aset) is None
        reporter.write_line(f"worldmodel-audit: scoring {len(aset.branches)} candidates with {state.cfg.world_model}"
                            + (" (cached scores are reused)" if cached else " (score cache off: see the summary)"))
    from worldmodel_audit.errors import ModelError

    try:
        state.result()  # an error here fails the tests that need the result, with its message
    except (pytest.fail.Exception, pytest.skip.Exception):
        pass
    except ModelError as exc:  # a broken model: one usage error, before any test
        state.broken_shown = True  # pytest prints it last, as ERROR
        raise pytest.UsageError(state.mark_broken(exc)) from None


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Any:
    return (yield from _stop_if_broken(item))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Any:
    return (yield from _stop_if_broken(item))


def _stop_if_broken(item: pytest.Item) -> Any:
    """Run a test's phase; a model that raises while scoring (in a fixture, an attack, a search or the user's own
    test) stops the run with one usage error (exit 4) instead of failing every later test the same way."""
    try:
        return (yield)
    except Exception as exc:
        state = session_of(item.config)
        if not state.auditing:
            raise
        from worldmodel_audit.errors import ModelError

        if not isinstance(exc, ModelError):
            raise
        state.broken_shown = True  # pytest prints it last, in its stop banner
        pytest.exit(state.mark_broken(exc), returncode=pytest.ExitCode.USAGE_ERROR)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Parametrise every test that takes `audit_unit` over the audited split's contrast units."""
    if "audit_search_case" in metafunc.fixturenames:
        _parametrize_search(metafunc)
    if {"audit_counterexample", "audit_transfer_counterexample"} & set(metafunc.fixturenames):
        _parametrize_counterexamples(metafunc)
    if "audit_attack_case" in metafunc.fixturenames or "audit_attack_run" in metafunc.fixturenames:
        _parametrize_attacks(metafunc)
    if "audit_gap_run" in metafunc.fixturenames or "audit_loop_run" in metafunc.fixturenames:
        _parametrize_loop_gates(metafunc)
    if "audit_unit" not in metafunc.fixturenames:
        return
    session = session_of(metafunc.config)
    if not session.auditing:
        metafunc.parametrize("audit_unit", [pytest.param(None, id="no-model", marks=pytest.mark.skip(
            reason="needs a model to audit: run pytest with --world-model=SPEC"))])
        return
    select = metafunc.definition.get_closest_marker("audit_select")
    kw = dict(select.kwargs) if select else {}
    split, operator = kw.pop("split", session.cfg.split), kw.pop("operator", None)
    try:
        units = [u for u in session.audited_set().select(split=split, **kw)
                 if operator is None or any(b.operator == operator for b in u.negatives)]
    except pytest.fail.Exception as exc:
        raise pytest.UsageError(str(exc)) from None
    params = [pytest.param(u, id=u.unit_id, marks=[getattr(pytest.mark, task_mark(u.env_id)),
                                                   *(getattr(pytest.mark, f) for f in sorted(u.families))])
              for u in sorted(units, key=lambda u: u.unit_id)]
    metafunc.parametrize("audit_unit", params)


def _parametrize_search(metafunc: pytest.Metafunc) -> None:
    from worldmodel_audit.interventions import get_operator
    from worldmodel_audit.tasks import get_task

    aset = session_of(metafunc.config).audited_set()
    cases = [(env_id, name) for env_id in aset.env_ids for name in get_task(env_id).operators]
    metafunc.parametrize("audit_search_case", [
        pytest.param(c, id=f"{c[0]}-{c[1]}", marks=[getattr(pytest.mark, task_mark(c[0])),
                                                   getattr(pytest.mark, get_operator(c[1]).family)])
        for c in cases])


def _parametrize_attacks(metafunc: pytest.Metafunc) -> None:
    """One attack test per (unit, planner, start); one exploit-rate gate per (planner, start)."""
    from worldmodel_audit.search.planners import get_planner

    session = session_of(metafunc.config)
    cfg = session.cfg
    label = {name: user_error(get_planner, name).name for name in cfg.planners}  # `module:factory` -> its name
    runs = [(planner, start) for planner in cfg.planners for start in cfg.planner_starts]
    if "audit_attack_run" in metafunc.fixturenames:
        metafunc.parametrize("audit_attack_run", [pytest.param(r, id=f"{label[r[0]]}-{r[1]}") for r in runs])
        return
    units = sorted(session.audited_set().select(split=cfg.split), key=lambda u: u.unit_id)
    several = len(cfg.planner_starts) > 1
    metafunc.parametrize("audit_attack_case", [
        pytest.param((u, planner, start), id=f"{u.unit_id}-{label[planner]}" + (f"-{start}" if several else ""),
                     marks=[getattr(pytest.mark, task_mark(u.env_id))])
        for u in units for planner, start in runs])


def _parametrize_loop_gates(metafunc: pytest.Metafunc) -> None:
    """Per (planner, start): a closed-loop failure gate with --audit-loop closed, a planning-gap gate with
    --audit-max-planning-gap (none otherwise)."""
    from worldmodel_audit.search.planners import get_planner

    cfg = session_of(metafunc.config).cfg
    wanted = cfg.loop == "closed" if "audit_loop_run" in metafunc.fixturenames else cfg.max_planning_gap is not None
    runs = [(p, s) for p in cfg.planners for s in cfg.planner_starts] if wanted else []
    name = "audit_loop_run" if "audit_loop_run" in metafunc.fixturenames else "audit_gap_run"
    metafunc.parametrize(name, [pytest.param(r, id=f"{user_error(get_planner, r[0]).name}-{r[1]}") for r in runs])


def _parametrize_counterexamples(metafunc: pytest.Metafunc) -> None:
    session = session_of(metafunc.config)
    if "audit_counterexample" in metafunc.fixturenames:
        metafunc.parametrize("audit_counterexample",
                             [pytest.param(cx, id=cx.test_id) for cx in session.counterexamples()])
    if "audit_transfer_counterexample" in metafunc.fixturenames:
        metafunc.parametrize("audit_transfer_counterexample",
                             [pytest.param(cx, id=cx.test_id) for cx in session.transfer_counterexamples()])


@pytest.hookimpl(tryfirst=True)
def pytest_pycollect_makeitem(collector: pytest.Collector, name: str, obj: object) -> list | None:
    """A planner run's closed-loop or planning-gap gate where it does not apply is not collected (not a skipped
    `[NOTSET]` case)."""
    if getattr(collector, "path", None) != PLANNER_SUITE or not session_of(collector.config).auditing:
        return None
    cfg = session_of(collector.config).cfg
    off = {"test_closed_loop_failure_at_most_bound": cfg.loop != "closed",
           "test_planning_gap_at_most_bound": cfg.max_planning_gap is None}
    return [] if off.get(name) else None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Saved counterexamples run first: they are cheap, and a regression should show before a new search."""
    if not session_of(config).auditing:
        return  # an unrelated run is left exactly as it was
    items.sort(key=lambda item: getattr(item, "originalname", "") not in ("test_counterexample",
                                                                           "test_transfer_counterexample"))
    config.stash[GATE_ITEMS] = [item for item in items if _is_gate(item)]


def _is_gate(item: pytest.Item) -> bool:
    return getattr(item, "originalname", None) in GATES and getattr(item, "path", None) in SUITES


class GatesBack:
    """A plugin of its own (a module has one hook of a name): after -k, -m and --deselect, the gates they took out
    run all the same, and are not counted as deselected."""

    @pytest.hookimpl(trylast=True)
    def pytest_collection_modifyitems(self, config: pytest.Config, items: list[pytest.Item]) -> None:
        back = [item for item in config.stash.get(GATE_ITEMS, []) if item not in items]
        if not back:
            return
        items.extend(back)
        reporter = config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None and "deselected" in reporter.stats:
            reporter.stats["deselected"] = [item for item in reporter.stats["deselected"] if item not in back]


# ---- fixtures for custom suites ----------------------------------------------------------------


def _audited(config: pytest.Config) -> Any:
    """This run's session; a test that needs an audit is skipped when no model was given."""
    session = session_of(config)
    if not session.auditing:
        pytest.skip("needs a model to audit: run pytest with --world-model=SPEC")
    return session


@pytest.fixture(scope="session")
def audit_config(pytestconfig: pytest.Config) -> AuditConfig:
    """The plugin's resolved settings (model spec, set, split, beta, bounds, report path)."""
    return _audited(pytestconfig).cfg


@pytest.fixture(scope="session")
def audit_set(pytestconfig: pytest.Config) -> Any:
    """The loaded, verified audit set, as audited: the tasks the model supports (`worldmodel_audit.AuditSet`)."""
    return _audited(pytestconfig).audited_set()


@pytest.fixture(scope="session")
def audit_result(pytestconfig: pytest.Config) -> Any:
    """The complete audit (`worldmodel_audit.AuditResult`): every branch scored, metrics on the split."""
    return session_of(pytestconfig).result()


@pytest.fixture(scope="session")
def world_model(audit_result: Any) -> Any:
    """The loaded model (`worldmodel_audit.models.scoring.LoadedModel`; `.model.score(batch)`)."""
    return audit_result.model


@pytest.fixture(scope="session")
def audit_scores(audit_result: Any) -> Any:
    """`audit_scores(branch) -> float`: the model's score of any branch of the set."""
    return audit_result.score_of


@pytest.fixture(scope="session")
def audit_metrics(audit_result: Any) -> dict[str, Any]:
    """The metrics on the audited split (keys as in the audit report's `metrics`, plus per_task/per_family)."""
    return audit_result.metrics


@pytest.fixture(scope="session")
def audit_units(audit_set: Any, audit_config: AuditConfig) -> Any:
    """`audit_units(task=None, family=None, split=<audited split>, operator=None)` -> list of contrast units."""

    def select(task: str | None = None, family: str | None = None, split: str | None = None,
               operator: str | None = None) -> list[Any]:
        return [u for u in audit_set.select(split=split or audit_config.split, task=task, family=family)
                if operator is None or any(b.operator == operator for b in u.negatives)]

    return select


# ---- summary and report (the controller under xdist, or the only process) -----------------------


def _is_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def _final_result(config: pytest.Config) -> tuple[Any, str | None]:
    from worldmodel_audit.errors import ModelError

    try:
        return session_of(config).result(), None
    except (pytest.fail.Exception, ModelError) as exc:
        return None, str(exc)


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    state = session_of(config)
    if not state.auditing or _is_worker(config):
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
    from worldmodel_audit.search.attack import underfit_lines

    cal, cfg = result.metrics.calibration, session_of(config).cfg
    runs = list(_attack_runs(config).values()) if cfg.split == TRAIN else []  # --audit-split train --audit-planner
    return [calibration_text(cal), *calibration_sentences(cal), *underfit_lines(runs, cfg.max_exploit_rate)]


def _corpus_summary(terminalreporter: Any, state: Session) -> None:
    """What the saved counterexamples were to this run: the model's own (regression tests, or its planner attack's),
    other models' (the transfer suite, or left alone)."""
    from worldmodel_audit.search import corpus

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
    if not state.auditing or _is_worker(config):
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
        from worldmodel_audit.evaluation.audit import report_json
        from worldmodel_audit.evaluation.verdict import Verdict
        from worldmodel_audit.fileio import write_json
        from worldmodel_audit.search.attack import attack_report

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
    from worldmodel_audit.search import corpus

    cxs, _ = corpus.split_by_model(cfg.corpus_path(), result.model)  # this model's, this run's saved ones too
    attacks = list(_attack_runs(config).values())
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write("\n")  # the last test's progress line is still open
        reporter.write_line(f"worldmodel-audit: writing the HTML report {cfg.html} (rendering "
                            f"{report.filmstrip_count(result, cxs, attacks=attacks)} filmstrips)")
    capture = config.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled() if capture else contextlib.nullcontext():
        report.write_html(result, cfg.html, cxs, attacks=attacks, verdict=verdict, loops=_loop_docs(config),
                          transfer=session_of(config).transfer_counterexamples())  # its progress bar shows
