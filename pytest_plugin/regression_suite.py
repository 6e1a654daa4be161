"""Regression tests: every saved counterexample of the model under test, replayed and re-scored by it (no search).

`test_counterexample[<id>]` fails while its counterexample still fools the model; `test_regressions_at_most_bound`
is the verdict's `regressions` gate (how many of them still fail, of how many), run whatever -k selected. A saved
planner pick that this run's own planner attack retries (same planner, start, settings and loop) is that attack's
test, not one here (`Session.owned_by_attack`), so one exploit fails one test.
"""

from __future__ import annotations

import pytest

from pytest_plugin.session import check_gate, gate, session_of


def test_counterexample(audit_counterexample, audit_config, request) -> None:
    message = session_of(request.config).recheck_failure(audit_counterexample)
    with gate(audit_config):
        if message:
            pytest.fail(message, pytrace=False)


def test_regressions_at_most_bound(audit_config, request) -> None:
    check_gate(session_of(request.config).regression_gate(), audit_config, request)
