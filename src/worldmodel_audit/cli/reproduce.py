"""`wmaudit reproduce`: the paper's Table I, Fig. 1 and held-out runs."""

from __future__ import annotations

import argparse
import sys
import time

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_INTERRUPTED, EXIT_OK
from worldmodel_audit.core import defaults as D


def register(sub: arg.Subcommands) -> None:
    """`wmaudit reproduce`: the seeds, quick mode, workers, set and output."""
    p = sub.add_parser("reproduce", help="train 2 models x 4 regimes x N seeds, audit each: Table I, Fig. 1, held-out")
    p.add_argument("--seeds", type=arg.positive_int, default=D.REPRODUCE_SEEDS,
                   help="seeds per model and regime (default: %(default)s)")
    p.add_argument("--quick", action="store_true",
                   help=f"one seed, {D.REPRODUCE_QUICK_STEPS} steps per run: a pipeline check")
    arg.workers_arg(p, arg.TRAINERS, default=2)
    arg.set_arg(p)
    p.add_argument("--out", required=True, help="output dir (finished runs in OUT/runs are reused on re-run)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Train and audit every run (finished ones reused), print the tables; exit 130 on Ctrl-C."""
    from worldmodel_audit.present import reproduce as rp  # torch: only when this command runs

    arg.outputs(args, folders=("out",))
    start = time.perf_counter()
    try:
        result = rp.reproduce(args.out, seeds=args.seeds, quick=args.quick, workers=args.workers, set_path=args.set)
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished runs are kept in {args.out}/runs; re-run the same command to resume",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    print(rp.table1_markdown(result["table"]))
    print(rp.heldout_markdown(result["heldout"]))
    print(rp.planner_vs_audit_markdown(result["planner_vs_audit"]))
    print(f"{len(result['runs'])} runs in {time.perf_counter() - start:.0f} s; wrote table1.md, table1.json, "
          f"heldout.md, heldout.json, planner_vs_audit.md, planner_vs_audit.json and fig1.png to {args.out}")
    return EXIT_OK
