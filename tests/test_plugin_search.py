"""`pytest --audit-search`: search tests, the corpus they write, and the regression tests later runs make of it."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import requires_sim

TOYS = Path(__file__).with_name("toy_models.py")
pytest_plugins = ["pytester"]
pytestmark = [requires_sim, pytest.mark.sim, pytest.mark.slow]


def run(pytester: pytest.Pytester, factory: str, *args: str) -> pytest.RunResult:
    return pytester.runpytest_subprocess(f"--world-model={TOYS}:{factory}", "-p", "no:cacheprovider",
                                         "--audit-corpus", "corpus", *args)


def test_search_finds_saves_and_later_runs_replay_the_counterexample(pytester: pytest.Pytester) -> None:
    result = run(pytester, "planted", "--audit-search", "--audit-search-budget", "8", "-k",
                 "search and PickCube-v1-open-lift")
    result.stdout.fnmatch_lines(["*FAILED*test_search[[]PickCube-v1-open-lift[]]*"])
    result.stdout.fnmatch_lines(["*verified false success after * simulator calls*",
                                 "*PickCube-v1-seed*open-lift λ = {'open_steps': *} *yet the simulator says "
                                 "success = False*", "*saved: corpus/*.json", "*replay: wmaudit replay corpus/*",
                                 "*bisect: wmaudit shrink corpus/*"])
    result.stdout.fnmatch_lines(["*search: 1 (task, operator) cases, * simulator calls*verified false successes*"])
    saved = sorted((pytester.path / "corpus").glob("*/*.json"))  # in the model's folder of the corpus
    assert saved
    # A later run replays the corpus first, as regression tests, without searching.
    again = run(pytester, "planted", "-k", "counterexample or pfpr", "-v")
    lines = [line for line in again.stdout.lines if line.startswith("worldmodel_audit/")]
    assert lines and "test_counterexample[" in lines[0]
    assert sum("test_counterexample[" in line and "FAILED" in line for line in lines) == len(saved)
    again.stdout.fnmatch_lines(["*still scores q(a-) = 0.9900 >= q(a+) = 0.5000 (planner mode)*"])
    assert "test_search[" not in again.stdout.str()
    assert any("test_pfpr_at_most_bound" in line for line in lines[len(saved):])  # the gates after the corpus
    fixed = run(pytester, "oracle", "-k", "counterexample", "--audit-transfer")  # another model's: the transfer suite
    fixed.assert_outcomes(passed=len(saved) + 4 + 1)  # and the audit's four gates and the transfer gate
