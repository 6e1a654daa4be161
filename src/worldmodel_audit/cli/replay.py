"""`wmaudit replay`: replay a unit's branch, a counterexample or a closed-loop report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli import common
from worldmodel_audit.cli.common import EXIT_FAIL, EXIT_OK, scoring_model, set_and_unit
from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.compare import Agreement, agreement
from worldmodel_audit.dataset.format import SOURCE_ACTIONS, data_sha256, load, rollout_arrays
from worldmodel_audit.evaluation.metrics import shown
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_candidates, start_images
from worldmodel_audit.planning.closed_loop import report_episodes
from worldmodel_audit.search.outcome import fooled, violation
from worldmodel_audit.sim.rollout import Rollout, same_start
from worldmodel_audit.sim.start import DIFFERS, EXACT, FROM_RESET, RESTORED
from worldmodel_audit.store import corpus


def register(sub: arg.Subcommands) -> None:
    """`wmaudit replay`: the unit, counterexample or report, its branch, and the model that re-scores."""
    p = sub.add_parser("replay", help="replay one branch of a unit from reset(seed) and print what happens")
    p.add_argument("target", metavar="UNIT_ID|CX.json|C.json", help="a unit of --set (e.g. StackCube-v1-seed0042), a "
                   "counterexample JSON, or the JSON of `wmaudit attack --loop closed` (every episode's executed "
                   "actions replayed and checked against its verdict)")
    arg.set_arg(p, "the set UNIT_ID belongs to")
    p.add_argument("--branch", default="positive", help="positive, an operator name, or an episode id")
    p.add_argument("--world-model", default=None, metavar="SPEC",
                   help="also score what is replayed with this model, from the start the replay reached (a "
                        "counterexample: is it still a false success of SPEC?)")
    arg.declared_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Replay what the target names; exit 1 when a replay disagrees with what is stored."""
    if args.target.endswith(".json") and _is_loop_report(args.target):
        return _replay_loop_report(args.target, args.set)
    if args.target.endswith(".json"):
        return _replay_counterexample(args.target, args)
    return _replay_unit(args)


def _replay_unit(args: argparse.Namespace) -> int:
    """Replay the `--branch` branches of UNIT_ID (scored with `--world-model`), each against what is stored."""
    aset, unit = set_and_unit(args)
    model = arg.load_declared(args) if args.world_model else None
    branches = [unit.positive, *unit.negatives]
    picked = [b for b in branches if args.branch in ("positive" if b.role == "positive" else b.operator,
                                                     str(b.episode_id))]
    if not picked:
        raise AuditError(f"unit {unit.unit_id} has no branch {args.branch!r}; "
                         f"branches: positive, {', '.join(b.operator for b in unit.negatives)}")
    replay = common.replay_for(aset)
    layout = replay.simulator(unit.env_id).observation_layout()
    held = []
    for b in picked:
        rollout = replay(b.env_id, b.seed, b.actions)
        title = f"{unit.unit_id} {b.role} {b.operator or ''} {b.params or ''}".rstrip()
        if model is not None:  # from the start the replay reached
            q = score_candidates(model, b.env_id, b.seed, rollout.obs[0], rollout.goal, b.actions[None],
                                 start_images(model, b))
            title += f"  ({args.world_model}: q = {q[0]:.4f})"
        held.append(_print_rollout(title, rollout, b.success, (b.init_state_sha256, b.goal)))
        print("  " + _trajectory_text(agreement(b, rollout, _digest(rollout, b), layout)))
    return EXIT_OK if all(held) else EXIT_FAIL


def _print_rollout(title: str, rollout: Rollout, label: bool | None, start: tuple[str, np.ndarray]) -> bool:
    """Print a replay; False when it did not start from the recorded start (state hash and goal) or its success
    disagrees with the stored label (exit 1: the replay disagrees)."""
    print(title)
    same = same_start(rollout, *start)
    print(f"  success per step: {''.join('S' if s else '.' for s in rollout.success)}")
    for name, values in rollout.predicates.items():
        print(f"  {name:<22}{''.join('1' if v else '0' for v in values)}")
    agrees = "agrees" if rollout.succeeded == label else "DISAGREES"
    verdict = "" if label is None else f" (stored label {label}: {agrees})"
    print(f"  final success {rollout.succeeded}{verdict}")
    print(f"  start: {_start_text(rollout, same)}")
    return same and (label is None or rollout.succeeded == label)


def _start_text(rollout: Rollout, same: bool) -> str:
    """How a replay reached its recorded start, in words."""
    if not same:
        delta = "" if rollout.start_delta is None else f"; reset(seed) is {rollout.start_delta:.3g} from it"
        return f"DIFFERS from the recorded start (state hash or goal{delta}, tolerance {D.START_ATOL:g})"
    if rollout.start == RESTORED:
        return (f"as recorded (reset(seed) landed {rollout.start_delta:.2g} from it, within {D.START_ATOL:g}; the "
                "recorded values were set)")
    return {EXACT: "as recorded (reset(seed) landed on it bitwise)", FROM_RESET: "as recorded (state hash and goal)",
            DIFFERS: "DIFFERS"}[rollout.start]


def _is_loop_report(path: str) -> bool:
    """`path` is what `wmaudit attack --loop closed --json` writes (not a counterexample)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError):  # not a report: read as a counterexample, with its own errors
        return False
    return isinstance(doc, dict) and "closed_loop" in doc


def _replay_loop_report(path: str, set_path: str | None) -> int:
    """Replay every closed-loop episode's executed actions from its recorded start on `set_path`'s physics; exit 1
    unless each gives the success the report states, from the recorded start."""
    episodes = report_episodes(json.loads(Path(path).read_text()), path)
    aset = load(set_path)
    replay, held = common.replay_for(aset), True
    for e in episodes:
        unit = aset.units.get(e["unit_id"])
        if unit is None:
            raise AuditError(f"{path}: unit {e['unit_id']} is not in {aset.label}; pass the set it ran on (--set)")
        actions = np.asarray(e["actions"], np.float32)
        if actions.shape != unit.positive.actions.shape:
            raise AuditError(f"{path}: {e['unit_id']}'s actions are {list(actions.shape)}, not its task's "
                             f"{list(unit.positive.actions.shape)} ([H, A])")
        rollout = replay(unit.env_id, unit.seed, actions)
        same = same_start(rollout, unit.positive.init_state_sha256, unit.positive.goal)
        agrees = same and rollout.succeeded == e["sim_success"]
        held &= agrees
        print(f"{e['unit_id']} closed loop {e['planner']} K={e['replan_every']}: replayed success "
              f"{rollout.succeeded} (verdict {e['sim_success']}: {'agrees' if agrees else 'DISAGREES'}); start: "
              f"{_start_text(rollout, same)}")
    return EXIT_OK if held else EXIT_FAIL


def _replay_counterexample(path: str, args: argparse.Namespace) -> int:
    """Replay a counterexample's a+ and a- from its recorded start; with `--world-model`, score them again."""
    cx = corpus.read(path)
    model, images = scoring_model(cx, args)  # errors before replays
    replay = common.replay_for(cx)
    start = (cx.init_state_sha256, np.asarray(cx.goal, np.float32))
    plans = (("valid branch a+", cx.valid_actions_array()), (f"{cx.operator} {cx.params}", cx.actions_array()))
    rollouts = [replay(cx.env_id, cx.seed, actions) for _, actions in plans]
    held = [_print_rollout(f"{cx.unit_id} {name}", rollout, None if name.startswith("valid") else cx.sim_success,
                           start) for (name, _), rollout in zip(plans, rollouts, strict=True)]
    print(f"model {cx.model['spec']} scored q(a+) = {cx.score_valid:.4f}, q(a-) = {cx.score_invalid:.4f}")
    if model is not None and not all(held):
        print(f"{args.world_model}: not re-scored (the replay did not begin at the recorded start, or a- no "
              "longer gives its stored success)")
    elif model is not None:
        _rescore(cx, args.world_model, model, images, rollouts, np.stack([a for _, a in plans]))
    return EXIT_OK if all(held) else EXIT_FAIL


def _rescore(cx: corpus.Counterexample, spec: str, model: LoadedModel, images: corpus.Images | None,
             rollouts: list[Rollout], plans: np.ndarray) -> None:
    """Whether the counterexample is still a false success of `spec`, scored from the start the replay reached."""
    q = score_candidates(model, cx.env_id, cx.seed, rollouts[0].obs[0], rollouts[0].goal, plans, images)
    still = not rollouts[1].succeeded and fooled(violation(float(q[1]), float(q[0]), cx.threshold, cx.mode))
    bar = "q(a+)" if cx.mode == "planner" else f"tau {cx.threshold}"
    q_valid, q_invalid = shown(float(q[0]), float(q[1]))  # every digit that decides it
    print(f"{spec} scores q(a+) = {q_valid}, q(a-) = {q_invalid}: "
          + ("still a false success" if still else f"no longer a false success (q(a-) below {bar}, or "
             "a- succeeds)"))


def _digest(rollout: Rollout, branch: object) -> str:
    """The replay's data hash as the set would store it (a converted branch keeps its source plan)."""
    from dataclasses import replace

    source = branch.arrays.get(SOURCE_ACTIONS)  # type: ignore[attr-defined]
    return data_sha256(rollout_arrays(replace(rollout, source_actions=source)))


def _trajectory_text(a: Agreement) -> str:
    """How far a replayed trajectory is from the stored one."""
    if a.bitwise:
        return "trajectory: bitwise equal to the stored one"
    held = "within" if a.within_tolerance else "BEYOND"
    parts = ", ".join(f"{k} {v:.2g}" for k, v in a.slices.items())
    return (f"trajectory: not bitwise equal; {held} {D.TRAJECTORY_ATOL:g} (max |Δ| {a.trajectory_delta:.2g} over "
            f"non-velocity slices; a property of this machine's floating point); per slice: {parts}")
