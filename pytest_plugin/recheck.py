"""A saved counterexample replayed and re-scored by the model under test: why it still fails it, or None."""

from __future__ import annotations

from typing import Any


def failure_of(cx: Any, audit_result: Any) -> str | None:
    """Why the saved counterexample still fails the model under test (None: it no longer does)."""
    from worldmodel_audit import search
    from worldmodel_audit.core.errors import AuditError
    from worldmodel_audit.planning.closed_loop import is_closed_loop
    from worldmodel_audit.store import corpus

    threshold = audit_result.metrics["threshold"]
    try:  # an image model's start images, from the audited set, which must hold the counterexample's start
        images = corpus.start_images_of(cx, audit_result.model, audit_result.aset)
    except AuditError as exc:
        return str(exc)
    cx = cx.with_start_from(audit_result.aset)  # a file from before starts were recorded: the audited set's
    if is_closed_loop(cx):
        return closed_loop_failure(cx, audit_result.model)
    check = search.recheck(cx, audit_result.model, search.replay_for(cx), threshold=threshold, images=images)
    if not check.same_start:
        return (f"{cx.test_id}: unverified: its replay did not begin at the recorded start on this machine (beyond "
                "the start tolerance): the corpus came from another simulator or library version "
                f"({cx.versions.get('mani_skill')})")
    if check.sim_success:
        return (f"{cx.test_id} is no longer a verified failure on replay (the simulator says success): the "
                f"corpus came from another simulator or library version ({cx.versions.get('mani_skill')})")
    if check.still_false_success:
        return (f"{cx.unit_id}: {cx.operator} λ = {cx.params} still scores {check.comparison()} ({cx.mode} mode), "
                f"though the simulator fails it (found by {cx.found_by} on {cx.model['spec']}; replay: wmaudit "
                f"replay <corpus>/{cx.filename})")
    return None


def closed_loop_failure(cx: Any, model: Any) -> str | None:
    """A closed-loop counterexample: replay its executed actions, then run the loop again with the model under test
    (its recorded planner, start, K and budget); it fails while the episode still fails."""
    from worldmodel_audit.planning.closed_loop import recheck_episode

    check = recheck_episode(cx, model)
    if not check.same_start or check.replay_success:
        return (f"{cx.test_id}: its executed actions no longer replay to a verified failure from the recorded "
                f"start here (a corpus from another simulator or library version: {cx.versions.get('mani_skill')})")
    if check.still_fails:
        e = check.episode
        return (f"{cx.unit_id}: the closed loop ({e.planner}, {e.start} start, replanning every {e.replan_every} "
                f"steps, {e.budget} model evaluations each) still fails in the simulator with this model (found "
                f"on {cx.model['spec']}; replay: wmaudit replay <corpus>/{cx.filename})")
    return None
