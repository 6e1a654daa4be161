"""Search tests (`--audit-search`): one Hypothesis search per (task, operator) for new verified false successes.

A failure shows the shrunk λ, both scores and the simulator's verdict, saves the counterexample to the corpus,
and prints the commands that replay and bisect it. Later runs replay the corpus first (`regression_suite.py`).
"""

from __future__ import annotations

import json
import zlib

import pytest

from pytest_plugin.session import SEARCH_STATS, gate


def test_search(audit_search_case, audit_result, audit_config, request) -> None:
    from worldmodel_audit import search
    from worldmodel_audit.store import corpus

    env_id, operator = audit_search_case
    config = search.SearchConfig(operator, task=env_id, split=audit_config.split, budget=audit_config.search_budget,
                                 mode=audit_config.search_mode, threshold=audit_result.metrics["threshold"],
                                 seed=zlib.crc32(f"{env_id}/{operator}".encode()))
    res = search.search(audit_result.model, audit_result.aset, config)
    saved = [corpus.save_for_model(corpus.from_evaluation(ev, audit_result.model, audit_result.aset),
                                   audit_config.corpus_path())[0] for ev in res.found]
    stats = {"case": f"{env_id}-{operator}", "sim_calls": res.sim_calls, "vacuous": res.vacuous,
             "found": len(res.found), "unverified": res.unverified}
    request.node.user_properties.append((SEARCH_STATS, json.dumps(stats)))  # JSON, as JUnit properties are text
    with gate(audit_config):  # --audit-report-only: a report, not a failure
        _fail_on(res, saved)


def _fail_on(res, saved) -> None:
    """Fail on unverified replays, or on a verified false success (shown shrunk, with its saved file)."""
    from worldmodel_audit import search

    if res.unverified:
        pytest.fail(f"{res.unverified} of {res.sim_calls} replays did not begin at their unit's recorded start on "
                    "this machine (unverified): the search cannot judge those candidates", pytrace=False)
    if res.shrunk is not None:
        path = saved[0]
        pytest.fail(f"verified false success after {res.sim_calls} simulator calls "
                    f"({res.vacuous} candidates still succeeded):\n  {search.describe(res.shrunk)}\n"
                    f"  saved: {path}\n  replay: wmaudit replay {path}\n  bisect: wmaudit shrink {path}",
                    pytrace=False)
