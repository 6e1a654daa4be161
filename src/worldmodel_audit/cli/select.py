"""`wmaudit select`: choose training settings on the val split."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_OK
from worldmodel_audit.core.validation import check_seed
from worldmodel_audit.dataset.format import load


def register(sub: arg.Subcommands) -> None:
    """`wmaudit select`: the seed, workers, set and output."""
    p = sub.add_parser("select", help="choose training settings on the val split: train a declared grid, score "
                                      "each point on val only")
    p.add_argument("--seed", type=int, default=0, help="training seed of every grid point (default: 0)")
    arg.workers_arg(p, arg.TRAINERS, default=2)
    arg.set_arg(p)
    p.add_argument("--out", required=True, help="output dir for selection.json and selection.md")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Train the declared grid, score each point on val and write the selection."""
    from worldmodel_audit.evaluation import selection
    from worldmodel_audit.models import train as tr

    check_seed(args.seed)
    arg.outputs(args, folders=("out",))
    log = selection.select(load(args.set), tr.SELECTION_MODEL, tr.SELECTION_REGIME, tr.SELECTION_GRID,
                           seed=args.seed, workers=args.workers)
    print(selection.selection_markdown(log))
    print("wrote " + ", ".join(str(p) for p in selection.write_selection(log, args.out)))
    return EXIT_OK
