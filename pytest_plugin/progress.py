"""Progress under xdist (`-n`): the workers' output is captured, so the controller says what runs, from the reports
it gets: a line when a phase of the built-in suites starts, at most one every PERIOD seconds while phases run, and
one when a phase ends, with its counts. A run without xdist shows pytest's own output only."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import pytest

PERIOD = 10.0  # seconds between progress lines while a phase runs
PREFIX = "worldmodel-audit: "
# (suite file, test function) -> (phase, what one of its tests is): the per-case tests; the gates are left out
PHASES = {
    ("regression_suite.py", "test_counterexample"): ("regressions", "counterexamples"),
    ("transfer_suite.py", "test_transfer_counterexample"): ("transfer", "counterexamples"),
    ("audit_suite.py", "test_planner_gap"): ("audit", "units"),
    ("search_suite.py", "test_search"): ("search", "cases"),
    ("planner_suite.py", "test_planner_attack"): ("planner attack", "starts"),
}


def phase_of(nodeid: str) -> tuple[str, str] | None:
    """The phase of a built-in suite's test and what its tests count (None: a gate, or a test of the user's)."""
    path, _, name = nodeid.partition("::")
    return PHASES.get((path.rsplit("/", 1)[-1], name.split("[", 1)[0]))


@dataclass
class Phase:
    """One phase's counts: its tests, those finished (and failed), and when its first test started."""

    name: str
    unit: str
    total: int
    done: int = 0
    failed: set[str] = field(default_factory=set)
    started: float | None = None

    def count(self) -> str:
        return f"{self.name}: {self.done}/{self.total} {self.unit}"


def elapsed(seconds: float) -> str:
    """`42 s`, `3m05s`."""
    return f"{seconds:.0f} s" if seconds < 60 else f"{int(seconds // 60)}m{int(seconds % 60):02d}s"


class XdistProgress:
    """The controller's progress lines, counted from the workers' collection and test reports."""

    def __init__(self, write: Callable[[str], None], scoring: Callable[[int], str],
                 clock: Callable[[], float] = time.monotonic, names: dict[str, str] | None = None):
        self.write, self.scoring, self.clock = write, scoring, clock
        self.names = names or {}  # a phase's name in this run (the planner attack in closed loop)
        self.phases: dict[str, Phase] = {}
        self.workers = 0
        self.begun: float | None = None  # the first test's start: the workers score before it
        self.scored = False
        self.last = 0.0

    @pytest.hookimpl(optionalhook=True)
    def pytest_xdist_node_collection_finished(self, node: Any, ids: Sequence[str]) -> None:
        """Each worker collects the same tests: count each phase's once."""
        self.workers += 1
        if self.phases:
            return
        for nodeid in ids:
            found = phase_of(nodeid)
            if found:
                name = self.names.get(found[0], found[0])
                self.phases.setdefault(name, Phase(name, found[1], 0)).total += 1

    def pytest_runtest_logstart(self, nodeid: str, location: Any) -> None:
        """The first test: the workers score first; a phase's first test: the phase starts (said once scored)."""
        now = self.clock()
        if self.begun is None:
            self.begun = now
            self._line(self.scoring(self.workers))
        phase = self._phase(nodeid)
        if phase is not None and phase.started is None:
            phase.started = now
            if self.scored:
                self._start(phase)

    @pytest.hookimpl(trylast=True)
    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        """Count a test when its teardown is reported (a failure in any of its phases counts it failed)."""
        phase = self._phase(report.nodeid)
        if phase is not None and report.failed:
            phase.failed.add(report.nodeid)
        if report.when != "teardown":
            return
        now = self.clock()
        if not self.scored:
            self._scored(now)
        if phase is None:
            return
        phase.done += 1
        if phase.done == phase.total:
            failed = f", {len(phase.failed)} failed" if phase.failed else ""
            self._line(f"{phase.count()} in {elapsed(now - (phase.started or now))}{failed}")
        elif now - self.last >= PERIOD:
            running = [p for p in self.phases.values() if p.started is not None and p.done < p.total]
            self._line("; ".join(f"{p.count()} ({elapsed(now - (p.started or now))})" for p in running))

    def _scored(self, now: float) -> None:
        """The first test finished, so the workers have scored: how long it took (when it took a while), then the
        phases that started meanwhile."""
        self.scored = True
        if self.begun is not None and now - self.begun >= 1:
            self._line(f"scoring: done in {elapsed(now - self.begun)}")
        for phase in self.phases.values():
            if phase.started is not None:
                phase.started = now  # its time counted from here, not from before the scoring
                self._start(phase)

    def _start(self, phase: Phase) -> None:
        self._line(f"{phase.name}: {phase.total} {phase.unit} on {self.workers} workers")

    def _phase(self, nodeid: str) -> Phase | None:
        found = phase_of(nodeid)
        return self.phases.get(self.names.get(found[0], found[0])) if found else None

    def _line(self, text: str) -> None:
        self.last = self.clock()
        self.write(PREFIX + text)


def register(config: pytest.Config, state: Any) -> None:
    """Under xdist, in the controller: the progress lines (nothing in a run without -n, nor in the workers)."""
    if getattr(config.option, "dist", "no") == "no" or hasattr(config, "workerinput"):
        return

    def write(line: str) -> None:
        reporter = config.pluginmanager.get_plugin("terminalreporter")  # registered after this plugin's configure
        if reporter is None:
            return
        if reporter._tw.width_of_current_line:  # a line of progress dots is open
            reporter._tw.line()
        reporter.write_line(line)

    def scoring(workers: int) -> str:
        from worldmodel_audit.models.scoring import uncached_reason

        aset, cfg = state.audited_set(), state.cfg
        cached = cfg.cache_path() is not None and uncached_reason(state.model, aset) is None
        return (f"scoring: each of the {workers} workers scores {len(aset.branches)} candidates with "
                f"{cfg.world_model} before its first test" + (" (cached scores are reused)" if cached else ""))

    names = {"planner attack": "closed loop"} if state.cfg.loop == "closed" else {}
    config.pluginmanager.register(XdistProgress(write, scoring, names=names), "worldmodel-audit-progress")
