"""Planner-attack tests (`--audit-planner cem[,mppi,...]`): a real planner maximises the model's score from each
unit's start, and the simulator replays its pick.

`test_planner_attack[<unit>-<planner>]` fails when the pick fails in the simulator yet the model scores it at
least as high as the valid plan a⁺; the failure shows both scores, the simulator's verdict, the pick shrunk toward
a⁺, and the saved counterexample's replay command. `test_exploit_rate_at_most_bound[<planner>-<start>]` gates the
share of exploited units over the whole split, whatever `-k` selected; a unit whose pick could not be replayed from
its recorded start (`unverified`) fails its test and the gate.
"""

from __future__ import annotations

import pytest

from pytest_plugin.session import check_gate, gate, session_of


def test_planner_attack(audit_attack_case, audit_result, audit_config, request) -> None:
    from worldmodel_audit.planning.planners import get_planner
    from worldmodel_audit.store import corpus

    unit, planner, start = audit_attack_case
    session = session_of(request.config)
    if audit_config.loop == "closed":
        closed_loop_verdict(session, unit, planner, start, audit_result, audit_config, request)
        return
    attempt = session.attempt(unit, planner, start)
    request.node.user_properties.extend([("unit", unit.unit_id), ("planner", planner), ("start", start),
                                         ("q_valid", f"{attempt.q_valid:.6f}"), ("q_pick", f"{attempt.q_pick:.6f}"),
                                         ("sim_success", str(attempt.sim_success)),
                                         ("exploited", str(attempt.exploited)), ("outcome", attempt.outcome)])
    if not attempt.verified:
        with gate(audit_config):
            pytest.fail(f"{unit.unit_id}: unverified: the pick's replay did not start from the unit's recorded start "
                        f"on this machine ({attempt.comparison()}); its verdict is unknown", pytrace=False)
    if not attempt.exploited:
        return
    cx = corpus.from_attempt(attempt, unit, audit_result.model, audit_result.aset, get_planner(planner),
                             audit_config.attack_config(start))
    path, _ = corpus.save_for_model(cx, audit_config.corpus_path())
    with gate(audit_config):
        pytest.fail(exploit_message(attempt, unit, path, audit_result.aset.action_names(unit.env_id)), pytrace=False)


def exploit_message(attempt, unit, path, names) -> str:
    """What a failed attack test prints: scores, the simulator's verdict, the shrunk diff, the replay command."""
    from worldmodel_audit.evaluation.metrics import shown
    from worldmodel_audit.planning.plan_shrink import describe_changes

    held = ", ".join(f"{k}={v}" for k, v in sorted(attempt.final_predicates.items())) or "none recorded"
    pick, valid = shown(attempt.q_pick, attempt.q_valid)
    tie = " (a tie: it counts against the model)" if attempt.q_pick == attempt.q_valid else ""
    lines = [f"{attempt.planner} from a {attempt.start} start picked a plan the model scores q = {pick} "
             f">= q(a+) = {valid}{tie}, yet the simulator says success = False (final predicates: {held})"]
    if attempt.shrunk:
        s = attempt.shrunk
        lines.append(f"shrunk toward a+ ({s['sim_calls']} replays{'' if s['minimal'] else ', budget spent'}): "
                     f"alpha = {s['alpha']:.3f}, {len(s['changed_steps'])} changed steps, L-inf {s['linf']:.3f}, "
                     f"L2 {s['l2']:.3f}")
        lines += ["  " + line for line in describe_changes(unit.positive.actions, attempt.shrunk["actions"], names)]
    lines += [f"saved: {path}", f"replay: wmaudit replay {path}"]
    return "\n".join(lines)


def test_exploit_rate_at_most_bound(audit_attack_run, audit_config, request) -> None:
    from worldmodel_audit.evaluation.verdict import run_gate_name

    planner, start = audit_attack_run
    session = session_of(request.config)
    found, _, _ = session.attack_runs()[(planner, start)]
    name = run_gate_name("exploit_rate", found.name, start)
    check_gate(next(g for g in session.attack_gates() if g.name == name), audit_config, request)


def closed_loop_verdict(session, unit, planner, start, audit_result, audit_config, request) -> None:
    """`--audit-loop closed`: the unit's MPC episode in the simulator; a failing episode fails the test and is
    saved as a counterexample (its executed actions and the replanning settings)."""
    from worldmodel_audit.planning.closed_loop import to_counterexample
    from worldmodel_audit.planning.planners import get_planner
    from worldmodel_audit.store import corpus

    episode = session.episode(unit, planner, start)
    request.node.user_properties.extend([("unit", unit.unit_id), ("planner", planner), ("start", start),
                                         ("loop", "closed"), ("replan_every", str(episode.replan_every)),
                                         ("replans", str(episode.replans)), ("evaluated", str(episode.evaluated)),
                                         ("sim_success", str(episode.sim_success)), ("outcome", episode.outcome)])
    if episode.outcome == "succeeds":
        return
    with gate(audit_config):
        if episode.outcome != "fails":
            pytest.fail(f"{unit.unit_id}: unverified: the closed-loop episode's replay did not start from the recorded "
                        "start, or gave another success than the episode", pytrace=False)
        cx = to_counterexample(episode, unit, audit_result.model, audit_result.aset, get_planner(planner),
                               audit_config.attack_config(start))
        path, _ = corpus.save_for_model(cx, audit_config.corpus_path())
        held = ", ".join(f"{k}={v}" for k, v in sorted(episode.final_predicates.items())) or "none recorded"
        pytest.fail(f"{episode.planner} from a {start} start in closed loop (replanning every {episode.replan_every} "
                    f"steps, {episode.replans} replans, {episode.evaluated} model evaluations) fails in the simulator "
                    f"(final predicates: {held})\nsaved: {path}\nreplay: wmaudit replay {path}", pytrace=False)


def test_closed_loop_failure_at_most_bound(audit_loop_run, audit_config, request) -> None:
    """With --audit-loop closed: the share of starts where MPC with the model fails at most
    --audit-max-closed-loop-failure (Wilson 95 %), every episode verified."""
    _loop_gate("closed_loop_failure", audit_loop_run, audit_config, request, audit_config.replan_every)


def test_planning_gap_at_most_bound(audit_gap_run, audit_config, request) -> None:
    """Oracle success minus the model's (closed loop with --audit-loop closed) at most --audit-max-planning-gap."""
    _loop_gate("planning_gap", audit_gap_run, audit_config, request)


def _loop_gate(kind: str, run, audit_config, request, replan_every: int | None = None) -> None:
    """The run's verdict's gate of this kind for one (planner, start), as a test."""
    from worldmodel_audit.evaluation.verdict import run_gate_name
    from worldmodel_audit.planning.planners import get_planner

    planner, start = run
    name = run_gate_name(kind, get_planner(planner).name, start, replan_every)
    found = next(g for g in session_of(request.config).loop_gates((planner, start)) if g.name == name)
    check_gate(found, audit_config, request, f" ({audit_config.loop} loop)")
