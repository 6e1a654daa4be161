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
    replay = search.simulator_replay(cx.sim_backend, control_mode=cx.control_mode)
    check = corpus.recheck(cx, audit_result.model, replay, threshold=threshold, images=images)
    if check.sim_success or not check.same_start:
        pytest.fail(f"{cx.test_id} is no longer a verified failure on replay (simulator success "
                    f"{check.sim_success}, same start {check.same_start}): the corpus came from another "
                    f"simulator or library version ({cx.versions.get('mani_skill')})", pytrace=False)
    bar = f"q(a+) = {check.score_valid:.4f}" if cx.mode == "planner" else f"tau = {threshold:.4f}"
    if check.still_false_success:
        pytest.fail(f"{cx.unit_id}: {cx.operator} λ = {cx.params} still scores q(a-) = {check.score_invalid:.4f} "
                    f">= {bar} ({cx.mode} mode), though the simulator fails it (found by {cx.found_by} on "
                    f"{cx.model['spec']}; replay: wmaudit replay <corpus>/{cx.filename})", pytrace=False)
