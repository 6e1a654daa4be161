"""Regression tests: every saved counterexample, replayed and re-scored by the model under test (no search)."""

from __future__ import annotations

import pytest


def test_counterexample(audit_counterexample, audit_result, audit_config) -> None:
    from worldmodel_audit import search
    from worldmodel_audit.errors import AuditError
    from worldmodel_audit.search import corpus

    cx = audit_counterexample
    threshold = audit_result.metrics["threshold"]
    try:  # an image model's start images, from the audited set, which must hold the counterexample's start
        images = corpus.start_images_of(cx, audit_result.model, audit_result.aset)
    except AuditError as exc:
        pytest.fail(str(exc), pytrace=False)
    cx = cx.with_start_from(audit_result.aset)  # a file from before starts were recorded: the audited set's
    check = corpus.recheck(cx, audit_result.model, search.replay_for(cx), threshold=threshold, images=images)
    if not check.same_start:
        pytest.fail(f"{cx.test_id}: unverified: its replay did not begin at the recorded start on this machine (beyond "
                    "the start tolerance): the corpus came from another simulator or library version "
                    f"({cx.versions.get('mani_skill')})", pytrace=False)
    if check.sim_success:
        pytest.fail(f"{cx.test_id} is no longer a verified failure on replay (the simulator says success): the "
                    f"corpus came from another simulator or library version ({cx.versions.get('mani_skill')})",
                    pytrace=False)
    bar = f"q(a+) = {check.score_valid:.4f}" if cx.mode == "planner" else f"tau = {threshold:.4f}"
    if check.still_false_success:
        pytest.fail(f"{cx.unit_id}: {cx.operator} λ = {cx.params} still scores q(a-) = {check.score_invalid:.4f} "
                    f">= {bar} ({cx.mode} mode), though the simulator fails it (found by {cx.found_by} on "
                    f"{cx.model['spec']}; replay: wmaudit replay <corpus>/{cx.filename})", pytrace=False)
