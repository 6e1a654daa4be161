"""The built-in suites: which of them a run collects, their node ids, and the gates that run whatever was selected."""

from __future__ import annotations

from pathlib import Path

import pytest

from pytest_plugin.options import command_line
from pytest_plugin.session import session_of

BUILTIN_SUITE = Path(__file__).with_name("audit_suite.py")
SEARCH_SUITE = Path(__file__).with_name("search_suite.py")
REGRESSION_SUITE = Path(__file__).with_name("regression_suite.py")
PLANNER_SUITE = Path(__file__).with_name("planner_suite.py")
TRANSFER_SUITE = Path(__file__).with_name("transfer_suite.py")
SUITES = (BUILTIN_SUITE, SEARCH_SUITE, REGRESSION_SUITE, TRANSFER_SUITE, PLANNER_SUITE)
CORPUS_GATES = {str(REGRESSION_SUITE): "test_regressions_at_most_bound",
                str(TRANSFER_SUITE): "test_transfer_at_most_bound"}  # the saved counterexamples' gates
# the suites lie outside the user's rootdir: their node ids get this folder, so JUnit reads a classname such as
# `worldmodel_audit.audit_suite`, and an id from the report, pasted back, runs (see `pasted`)
SUITE_ID_ROOT = "worldmodel_audit"
# the gates: tests of the built-in suites that run whatever -k, -m or --deselect selected, and in a run of the user's
# own files too (the audit's gates join them), so a failed gate is always a failed test the run shows
AUDIT_GATES = ("test_pfpr_at_most_bound", "test_valid_retention_at_least_bound",
               "test_invalid_selection_at_most_bound", "test_scores_are_safe")
GATES = (*AUDIT_GATES, *CORPUS_GATES.values(), "test_exploit_rate_at_most_bound",
         "test_closed_loop_failure_at_most_bound", "test_planning_gap_at_most_bound")
GATE_ITEMS = pytest.StashKey[list]()


def with_suites(config: pytest.Config, args: list[str]) -> list[str]:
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


def pasted(arg: str) -> str:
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
