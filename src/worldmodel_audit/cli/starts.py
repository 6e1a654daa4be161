"""`wmaudit starts`: fresh training starts at scale (a mined set of bases alone, resumable)."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_INTERRUPTED, EXIT_OK, _resumable
from worldmodel_audit.core import defaults as D
from worldmodel_audit.dataset.format import load


def register(sub: arg.Subcommands) -> None:
    """`wmaudit starts`: tasks, fresh seeds, how many, output and workers."""
    p = sub.add_parser("starts", help="fresh training starts: the expert's a+ from new seeds, admitted by one replay, "
                                      "no model and no operator branches (a mined set of bases, resumable)")
    arg.set_arg(p, "an audit set whose val/test units are never used (the shipped set's never are)")
    arg.fresh_seed_args(p, D.STARTS_FIRST_SEED)
    p.add_argument("--per-task", type=arg.positive_int, default=D.STARTS_PER_TASK,
                   help="admitted starts per task (default: %(default)s)")
    p.add_argument("--fragility-draws", type=arg.nonnegative_int, default=D.STARTS_FRAGILITY_DRAWS,
                   help="perturbed-start replays each a+ must also pass (default: %(default)s)")
    p.add_argument("--exclude", action="append", default=[], metavar="SET",
                   help="a set none of whose seeds or starts may be used (repeatable)")
    arg.workers_arg(p)
    p.add_argument("--out", required=True, help="the set's folder (train on it with wmaudit train --mined)")
    arg.executor_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Generate (or resume) the starts, print what was admitted; exit 130 on Ctrl-C."""
    from worldmodel_audit.core.validation import check_seed
    from worldmodel_audit.engine.labeling import MineConfig, Miner

    check_seed(args.first_seed, "--first-seed")
    arg.outputs(args, folders=("out",))
    config = MineConfig(tuple(args.tasks), (), (), args.first_seed, args.per_task,
                        fragility_draws=args.fragility_draws)
    miner = Miner(None, config, args.out, args.workers, args.executor, args.ray_address,
                  exclude=[load(path) for path in args.exclude],
                  audit_set=load(args.set) if args.set is not None else None)
    done = _resumable(miner, "seeds")
    if done is None:
        return EXIT_INTERRUPTED
    refused = ", ".join(f"{k} {v}" for k, v in sorted(done.refused.items())) or "none"
    print(f"{done.bases} training starts ({args.per_task} per task) in {done.seconds:.1f} s; refused: {refused}; "
          f"{done.skipped_seeds} held-out seed(s) skipped; {done.jobs_run} seeds run now, {done.jobs_reused} reused\n"
          f"wrote {done.path} (train on it with wmaudit train --mined {done.path})")
    return EXIT_OK
