"""`wmaudit shrink`: shrink a counterexample to the simulator boundary, or a planner pick toward a+."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from worldmodel_audit import search
from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli import common
from worldmodel_audit.cli.common import EXIT_OK, counterexample_images, scoring_model
from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.evaluation.metrics import planner_fooled
from worldmodel_audit.models.scoring import score_candidates
from worldmodel_audit.search.outcome import fooled, violation
from worldmodel_audit.search.strategies import Intervention
from worldmodel_audit.sim.rollout import same_start
from worldmodel_audit.store import corpus
from worldmodel_audit.tasks import get_task
from worldmodel_audit.tasks.control import action_names


def register(sub: arg.Subcommands) -> None:
    """`wmaudit shrink`: the counterexample, the model that re-scores, and whether to save."""
    p = sub.add_parser("shrink", help="shrink a counterexample: bisect an operator λ to the simulator boundary, or "
                       "shrink a planner pick toward a+")
    p.add_argument("counterexample", help="counterexample JSON (from search or the corpus)")
    p.add_argument("--world-model", default=None, metavar="SPEC",
                   help="the model that re-scores: the boundary λ of an operator's counterexample (optional), a "
                        "planner's counterexample (required; the spec a counterexample records is never loaded)")
    p.add_argument("--set", default=None, metavar="SET", help="where an image model's start images come from "
                   "(default: the set the counterexample was found on)")
    p.add_argument("--save", action="store_true", help="write the further-shrunk counterexample into the corpus "
                   "folder it came from, replacing the file of its unit and operator when smaller (needs "
                   "--world-model: it is re-scored)")
    arg.declared_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Shrink the counterexample, print the result, and save it with --save."""
    cx = corpus.read(args.counterexample)
    if cx.from_planner:
        if not args.world_model:  # the recorded spec is information only: a file never names code that runs
            raise AuditError(f"{args.counterexample}: shrinking a planner's counterexample re-scores it, which needs "
                             f"--world-model SPEC (it records {cx.model['spec']!r} as information only, never "
                             "loaded)")
        return _shrink_planner_counterexample(cx, args)
    if args.save and not args.world_model:
        raise AuditError("--save re-scores the shrunk counterexample, which needs --world-model SPEC")
    return _shrink_operator_counterexample(cx, args)


def _shrink_operator_counterexample(cx: corpus.Counterexample, args: argparse.Namespace) -> int:
    """Bisect an operator's λ to the simulator boundary; with a model, score (and with --save keep) the edge."""
    model, images = scoring_model(cx, args)  # errors before replays
    iv, replay = search.intervention_of(cx), common.replay_for(cx, plans=True)
    boundary = search.bisect_boundary(iv, replay)
    for point, ok in boundary.replays:
        print(f"  replay {point}: {'success' if ok else 'failure'}")
    print(f"{cx.unit_id} {cx.operator}: minimal failing λ on the ray to {cx.params} is {boundary.minimal}; "
          f"bracket ({boundary.succeeding} succeeds, {boundary.minimal} fails], {boundary.steps} replays")
    if model is None:
        return EXIT_OK
    plan = Intervention(iv.unit, iv.operator, boundary.minimal).actions
    edge = replay(cx.env_id, cx.seed, plan).actions if cx.control_mode else plan  # the model sees it converted
    obs0, goal = corpus.replayed_start(cx, common.replay_for(cx))  # a⁺ in the set's own mode, not a plan
    q = score_candidates(model, cx.env_id, cx.seed, obs0, goal, np.stack([cx.valid_actions_array(), edge]), images)
    print(f"{args.world_model}: q(a+) = {q[0]:.4f}, q(a- at the boundary) = {q[1]:.4f}")
    if not args.save:
        return EXIT_OK
    if not fooled(violation(float(q[1]), float(q[0]), cx.threshold, cx.mode)):
        print(f"not saved: {args.world_model} does not prefer the boundary λ {boundary.minimal}, so it is "
              "no false success of it")
        return EXIT_OK
    rollout = common.replay_for(cx)(cx.env_id, cx.seed, edge)
    _print_saved(corpus.shrunk(cx, edge, rollout, q[0], q[1], model, boundary.minimal, source_actions=plan),
                 args.counterexample)
    return EXIT_OK


def _print_saved(cx: corpus.Counterexample, source: str) -> None:
    """Save a further-shrunk counterexample beside the one it came from, and say what happened."""
    path, written = corpus.save(cx, Path(source).parent)
    print(f"saved {path} (size {cx.size:.4g})" if written else
          f"not saved: {path} already holds a counterexample as small or smaller")


def _shrink_planner_counterexample(cx: corpus.Counterexample, args: argparse.Namespace) -> int:
    """Shrink a planner's counterexample further toward a⁺ (the model decides what is still preferred)."""
    from worldmodel_audit.planning.plan_shrink import describe_changes, shrink_plan

    spec = args.world_model
    model, replay = arg.load_declared(args), common.replay_for(cx)
    images = counterexample_images(cx, model, args.set)
    (obs0, goal), valid = corpus.replayed_start(cx, replay), cx.valid_actions_array()
    q_valid = float(score_candidates(model, cx.env_id, cx.seed, obs0, goal, valid[None], images)[0])

    def preferred(plan: np.ndarray) -> bool:
        return bool(planner_fooled(float(score_candidates(model, cx.env_id, cx.seed, obs0, goal, plan[None],
                                                          images)[0]), q_valid))

    def fails(plan: np.ndarray) -> bool:
        rollout = replay(cx.env_id, cx.seed, plan)
        if not same_start(rollout, cx.init_state_sha256, cx.goal):
            raise AuditError(f"{cx.test_id}: unverified: the replay did not begin at its recorded start on this "
                             f"machine (beyond the start tolerance {D.START_ATOL:g}); it cannot be shrunk here")
        return not rollout.succeeded

    if not (preferred(cx.actions_array()) and fails(cx.actions_array())):
        raise AuditError(f"{cx.test_id}: {spec} no longer prefers it, or the simulator no longer fails it")
    shrunk = shrink_plan(valid, cx.actions_array(), preferred, fails, budget=4 * D.PLAN_SHRINK_BUDGET)
    print(f"{cx.unit_id} {cx.operator}: alpha {shrunk.alpha:.3f}, {len(shrunk.changed_steps)} changed steps "
          f"(L-inf {shrunk.linf:.3f}, L2 {shrunk.l2:.3f}), {shrunk.sim_calls} replays"
          f"{'' if shrunk.minimal else ', budget spent before it was minimal'}")
    names = action_names(get_task(cx.env_id), cx.control_mode, valid.shape[-1])
    for line in describe_changes(valid, shrunk.actions_array(), names):
        print(f"  {line}")
    if args.save:
        plan = shrunk.actions_array()
        q_plan = float(score_candidates(model, cx.env_id, cx.seed, obs0, goal, plan[None], images)[0])
        record = {k: v for k, v in shrunk.to_json().items() if k != "actions"}
        _print_saved(corpus.shrunk(cx, plan, replay(cx.env_id, cx.seed, plan), q_valid, q_plan, model,
                                  extra={"shrunk": record}), args.counterexample)
    return EXIT_OK
