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
    if closed_loop_failure(cx, audit_result.model):
        return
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


def closed_loop_failure(cx, model) -> bool:
    """A closed-loop counterexample: replay its executed actions, then run the loop again with the model under test
    (its recorded planner, start, K and budget); it fails while the episode still fails. False: not one."""
    from pytest_plugin.session import user_error
    from worldmodel_audit.search.closed_loop import is_closed_loop, recheck_episode

    if not is_closed_loop(cx):
        return False
    check = user_error(recheck_episode, cx, model)
    if not check.same_start or check.replay_success:
        pytest.fail(f"{cx.test_id}: its executed actions no longer replay to a verified failure from the recorded "
                    f"start here (a corpus from another simulator or library version: "
                    f"{cx.versions.get('mani_skill')})", pytrace=False)
    if check.still_fails:
        e = check.episode
        pytest.fail(f"{cx.unit_id}: the closed loop ({e.planner}, {e.start} start, replanning every {e.replan_every} "
                    f"steps, {e.budget} model evaluations each) still fails in the simulator with this model (found "
                    f"on {cx.model['spec']}; replay: wmaudit replay <corpus>/{cx.filename})", pytrace=False)
    return True
