"""`wmaudit show`: an audit set's Table II counts, or each task's layout."""

from __future__ import annotations

import argparse
import json

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_OK
from worldmodel_audit.dataset.format import AuditSet, load
from worldmodel_audit.dataset.summary import summary_json, summary_text
from worldmodel_audit.sim.pool import simulator_for
from worldmodel_audit.tasks import get_task


def register(sub: arg.Subcommands) -> None:
    """`wmaudit show`: the set, and how to print it."""
    p = sub.add_parser("show", help="print an audit set's Table II counts")
    arg.set_arg(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--layout", action="store_true",
                   help="print each task's observation, goal and action layout (what an adapter needs; simulates)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Print the set's counts (text or JSON), or each task's layout."""
    aset = load(args.set)
    if args.layout:
        print("\n\n".join(_layout_text(env_id, aset) for env_id in aset.env_ids))
        return EXIT_OK
    print(json.dumps(summary_json(aset), indent=1) if args.json else summary_text(aset))
    return EXIT_OK


def _layout_text(env_id: str, aset: AuditSet) -> str:
    """A task's Batch layout: the named slices of obs0, the goal and the action dimensions."""
    task, sim = get_task(env_id), simulator_for(env_id)
    parts = sim.observation_layout()
    width = max(stop for _, _, stop in parts)
    lines = [f"{env_id}  (horizon {task.horizon}, control {aset.control_mode_of(env_id)})",
             f"  obs0 float32[B, {width}]  (the reference models zero-pad it to the widest task's width)"]
    lines += [f"    [{lo:>2}:{hi:<2}] {name}" for name, lo, hi in parts]
    lines += [f"  goal float32[B, 3]  the initial position of {task.goal_body!r} (world frame, metres)",
              _actions_text(env_id, aset)]
    return "\n".join(lines)


def _actions_text(env_id: str, aset: AuditSet) -> str:
    """What a task's actions in the set are: the tasks' own end-effector deltas, or a converted set's."""
    task, bounds = get_task(env_id), aset.action_bounds(env_id)
    if bounds is None:
        return (f"  actions float32[B, {task.horizon}, {task.action_dim}]  in [-1, 1]: dx, dy, dz of the end-effector "
                "target (x 0.1 m, robot root frame), gripper (+1 open, -1 closed)")
    names, (low, high) = aset.action_names(env_id), bounds
    ranges = ", ".join(f"{n} [{lo:.3g}, {hi:.3g}]" for n, lo, hi in zip(names, low, high, strict=True))
    return f"  actions float32[B, {task.horizon}, {len(names)}]  ({aset.control_mode}): {ranges}"
