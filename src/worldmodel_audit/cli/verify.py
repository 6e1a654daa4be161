"""`wmaudit verify`: replay every branch of a set and check it."""

from __future__ import annotations

import argparse
import json
import time

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_FAIL, EXIT_OK
from worldmodel_audit.core import defaults as D
from worldmodel_audit.dataset.format import load
from worldmodel_audit.dataset.verify import summary_lines, verify


def register(sub: arg.Subcommands) -> None:
    """`wmaudit verify`: the set, workers, fragility draws and how to print."""
    p = sub.add_parser("verify", help="replay every branch from its recorded start and check starts, obs0, goals, "
                                      "splits and labels (trajectories are reported)")
    arg.set_arg(p)
    arg.workers_arg(p)
    p.add_argument("--fragility-draws", type=arg.nonnegative_int, default=D.FRAGILITY_DRAWS,
                   help="replays of each branch from its start moved by a few ulps; a label that flips is fragile "
                        f"(default {D.FRAGILITY_DRAWS}; 0 skips the check and says so)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    arg.executor_args(p)
    arg.num_envs_arg(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Replay every branch and check it; exit 1 when a check fails."""
    aset = load(args.set, stamp_cache=None)  # every trajectory rehashed, whatever a stamp says
    start = time.perf_counter()
    result = verify(aset, workers=args.workers, executor=args.executor, address=args.ray_address,
                    num_envs=args.num_envs, fragility_draws=args.fragility_draws)
    report = {"path": aset.label, "sim_backend": aset.sim_backend, **result.to_json(),
              "seconds": round(time.perf_counter() - start, 1)}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"{result.total} branches of {aset.label} replayed on {aset.sim_backend} physics in "
              f"{report['seconds']} s: {'every check holds' if result.ok else 'CHECKS FAIL'}")
        for line in summary_lines(result):
            print(line)
    return EXIT_OK if result.ok else EXIT_FAIL
