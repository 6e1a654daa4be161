"""pytest plugin: `pytest --world-model=SPEC` audits a planner-facing world model on an audit set.

Thin glue over `worldmodel_audit` (options, collection, fixtures, summary), which it imports lazily: a
pytest run that uses neither `--world-model` nor an audit fixture imports neither the library, torch nor
ManiSkill. With `--world-model` and no test paths it runs the built-in suite (`audit_suite.py`).

This module is the registered entry point (`pytest11`); its hooks and fixtures live in the modules it names in
`pytest_plugins` (pytest registers them with it): `suites` (which built-in suites run, their node ids and gates),
`parametrize` (the tests' parameters), `fixtures` (for custom suites) and `summary` (the terminal summary, the
JSON and HTML reports).
"""

from __future__ import annotations

import itertools
from typing import Any

import pytest

from pytest_plugin import progress
from pytest_plugin.options import YIELDED, add_command_line, add_ini, valued_flags
from pytest_plugin.session import SESSION, Session, is_worker, marker_names, session_of

pytest_plugins = ["pytest_plugin.suites", "pytest_plugin.parametrize", "pytest_plugin.fixtures",
                  "pytest_plugin.summary"]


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
    # Imported here, once pytest has registered (and assertion-rewritten) the modules in `pytest_plugins`: importing
    # one of them before that makes pytest warn that it cannot rewrite it.
    from pytest_plugin.suites import GatesBack, pasted, with_suites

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
    config.args = with_suites(config, [pasted(arg) for arg in config.args])
    progress.register(config, session)  # under xdist: the controller's progress lines


def pytest_collection_finish(session: pytest.Session) -> None:
    """Score before the first test, saying so: a cold run is otherwise silent while the model scores every branch."""
    state = session_of(session.config)
    if not state.auditing or is_worker(session.config) or session.config.option.collectonly or not session.items:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        from worldmodel_audit.models.scoring import uncached_reason

        aset = state.audited_set()
        cached = state.cfg.cache_path() is not None and uncached_reason(state.model, aset) is None
        reporter.write_line(f"worldmodel-audit: scoring {len(aset.branches)} candidates with {state.cfg.world_model}"
                            + (" (cached scores are reused)" if cached else " (score cache off: see the summary)"))
    from worldmodel_audit.core.errors import ModelError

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
        from worldmodel_audit.core.errors import ModelError

        if not isinstance(exc, ModelError):
            raise
        state.broken_shown = True  # pytest prints it last, in its stop banner
        pytest.exit(state.mark_broken(exc), returncode=pytest.ExitCode.USAGE_ERROR)
