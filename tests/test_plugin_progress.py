"""The controller's progress lines under xdist (`pytest_plugin.progress`), fed the reports xdist hands it, on a
clock of the test's own: a line per phase start and end with its counts, at most one every PERIOD seconds between.
End to end under `-n 2`: tests/test_plugin.py (the audit phase) and tests/test_plugin_planner.py (the attack)."""

from __future__ import annotations

from types import SimpleNamespace

from pytest_plugin.progress import PERIOD, XdistProgress, elapsed, phase_of

ATTACK = "worldmodel_audit/planner_suite.py::test_planner_attack[PushCube-v1-seed{:04d}-cem]"
GAP = "worldmodel_audit/audit_suite.py::test_planner_gap[PushCube-v1-seed{:04d}]"
GATES = ["worldmodel_audit/audit_suite.py::test_pfpr_at_most_bound",
         "worldmodel_audit/planner_suite.py::test_exploit_rate_at_most_bound[cem-warm]"]


class Run:
    """A progress plugin on a clock the test moves, and the lines it wrote."""

    def __init__(self, ids: list[str], names: dict[str, str] | None = None):
        self.now, self.lines = 100.0, []
        self.progress = XdistProgress(self.lines.append, lambda n: f"scoring in {n} workers", lambda: self.now,
                                      names)
        for node in ("gw0", "gw1"):
            self.progress.pytest_xdist_node_collection_finished(node, ids)

    def test(self, nodeid: str, seconds: float, failed: bool = False) -> None:
        self.progress.pytest_runtest_logstart(nodeid, ("", 0, ""))
        self.now += seconds
        for when in ("setup", "call", "teardown"):
            outcome = "failed" if failed and when == "call" else "passed"
            self.progress.pytest_runtest_logreport(SimpleNamespace(nodeid=nodeid, when=when,
                                                                   failed=outcome == "failed"))

    def new(self) -> list[str]:
        out, self.lines[:] = list(self.lines), []
        return [line.removeprefix("worldmodel-audit: ") for line in out]


def test_each_phase_gets_a_start_and_an_end_line_with_its_counts_and_progress_at_most_every_period() -> None:
    gaps, attacks = [GAP.format(i) for i in range(3)], [ATTACK.format(i) for i in range(21)]
    run = Run([*gaps, *GATES, *attacks])
    run.test(gaps[0], 30)  # the first test: the workers scored before it
    assert run.new() == ["scoring in 2 workers", "scoring: done in 30 s", "audit: 3 units on 2 workers"]
    for nodeid in [*gaps[1:], *GATES]:
        run.test(nodeid, 0.1)
    assert run.new() == ["audit: 3/3 units in 0 s"]  # the gates are no phase
    for i, nodeid in enumerate(attacks):
        run.test(nodeid, 4, failed=i < 2)
    lines = run.new()
    assert lines[0] == "planner attack: 21 starts on 2 workers" and lines[-1] == "planner attack: 21/21 starts in " \
        "1m24s, 2 failed"
    assert lines[1:-1] == [f"planner attack: {n}/21 starts ({elapsed(4 * n)})" for n in range(3, 21, 3)]  # 12 s apart


def test_a_phase_that_starts_during_the_scoring_is_announced_once_scored_and_timed_from_then() -> None:
    run = Run([ATTACK.format(0), ATTACK.format(1)], names={"planner attack": "closed loop"})
    run.progress.pytest_runtest_logstart(ATTACK.format(1), ("", 0, ""))  # the other worker, still scoring
    run.test(ATTACK.format(0), 0.5)  # cached scores: no line for the scoring's end
    run.now += PERIOD / 2
    run.test(ATTACK.format(1), 0)
    assert run.new() == ["scoring in 2 workers", "closed loop: 2 starts on 2 workers", "closed loop: 2/2 starts in 5 s"]


def test_only_the_built_in_suites_per_case_tests_are_phases() -> None:
    assert phase_of(GAP.format(1)) == ("audit", "units")
    assert phase_of("worldmodel_audit/search_suite.py::test_search[PickCube-v1-open-lift]") == ("search", "cases")
    assert phase_of(GATES[1]) is None and phase_of("tests/test_mine.py::test_planner_gap[x]") is None
    assert [elapsed(s) for s in (0.4, 59.4, 61, 3725)] == ["0 s", "59 s", "1m01s", "62m05s"]
