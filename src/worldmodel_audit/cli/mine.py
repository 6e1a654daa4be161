"""`wmaudit mine`: label where the planners go (a mined set, resumable)."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_INTERRUPTED, EXIT_OK, _resumable
from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.fileio import write_json
from worldmodel_audit.core.validation import check_seed
from worldmodel_audit.dataset.format import load
from worldmodel_audit.dataset.summary import summary_text


def register(sub: arg.Subcommands) -> None:
    """`wmaudit mine`: the model, planners, starts, fresh seeds, labels, output and workers."""
    p = sub.add_parser("mine", help="label where the planners go: fresh starts, planners against the model, the "
                                    "simulator's label on each pick and its runners-up (a mined set, resumable)")
    arg.model_args(p)
    arg.set_arg(p, "the audit set the model is audited on, whose val/test units are never mined (the shipped "
                   "set's never are)")
    p.add_argument("--planner", default=",".join(D.MINE_PLANNERS),
                   help="comma-separated planners (cem, mppi, shooting, grad) (default: %(default)s)")
    p.add_argument("--start", default=",".join(D.MINE_STARTS),
                   help="comma-separated starts: warm, cold, noise (default: %(default)s)")
    arg.fresh_seed_args(p, D.MINE_FIRST_SEED)
    p.add_argument("--bases-per-task", type=arg.positive_int, default=D.MINE_BASES_PER_TASK,
                   help="fresh bases per task (default: %(default)s)")
    p.add_argument("--labels", type=arg.positive_int, default=D.MINE_LABELS,
                   help="labels per (base, planner, start): the pick and the next-best distinct candidates "
                        "(default: %(default)s)")
    p.add_argument("--budget", type=arg.positive_int, default=D.ATTACK_BUDGET,
                   help="model evaluations per planner run (default: %(default)s)")
    p.add_argument("--seed", type=arg.nonnegative_int, default=0, help="the planners' rng seed (default: 0)")
    p.add_argument("--exclude", action="append", default=[], metavar="SET",
                   help="a set none of whose seeds or starts may be mined (repeatable)")
    arg.workers_arg(p)
    p.add_argument("--json", metavar="PATH", help="write the run's summary here")
    p.add_argument("--out", required=True, help="the mined set's folder")
    arg.executor_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Mine (or resume) the set, print its counts and the run's yield; exit 130 on Ctrl-C."""
    from worldmodel_audit.engine.labeling import MineConfig, Miner

    check_seed(args.seed)
    check_seed(args.first_seed, "--first-seed")
    arg.outputs(args, files=("json",), folders=("out",))
    config = MineConfig(tuple(args.tasks), tuple(arg.comma_names(args.planner, "--planner")),
                        tuple(arg.comma_names(args.start, "--start")), args.first_seed,
                        args.bases_per_task, args.labels, args.budget, seed=args.seed)
    miner = Miner(arg.model_spec(args), config, args.out, args.workers, args.executor, args.ray_address,
                  exclude=[load(path) for path in args.exclude],
                  audit_set=load(args.set) if args.set is not None else None)
    done = _resumable(miner, "seeds")
    if done is None:
        return EXIT_INTERRUPTED
    print(summary_text(load(done.path)))
    refused = ", ".join(f"{k} {v}" for k, v in sorted(done.refused.items())) or "none"
    print(f"\nmined {done.labels} labels from {done.bases} fresh bases in {done.seconds:.1f} s: "
          f"{done.failures} failures (negatives of their base's unit; {done.exploits} exploits: failures the model "
          f"scores at least as high as a+), {done.labels - done.failures} successes (a unit each); "
          f"{done.exploits_per_sim_call:.3f} exploits per simulator label; bases refused: {refused}; "
          f"{done.skipped_seeds} held-out seed(s) skipped; {done.jobs_run} seeds mined now, {done.jobs_reused} "
          f"reused\nwrote {done.path} (wmaudit show --set {done.path}; train on it with wmaudit train --mined, or "
          f"read it into your own loop with wma.train_arrays({str(done.path)!r}, split='mined'))")
    if args.json:
        write_json(args.json, done.to_json())
    return EXIT_OK
