"""`wmaudit convert`: convert a set to another control mode."""

from __future__ import annotations

import argparse
import json
import time

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_OK
from worldmodel_audit.core import defaults as D
from worldmodel_audit.dataset.convert import convert
from worldmodel_audit.dataset.format import load
from worldmodel_audit.dataset.summary import summary_text


def register(sub: arg.Subcommands) -> None:
    """`wmaudit convert`: the set, the target control mode, the output and workers."""
    p = sub.add_parser("convert", help="convert a set to another control mode, every branch replayed there; keep "
                                       "those whose label and start are unchanged")
    arg.set_arg(p, "the set to convert")
    p.add_argument("--control-mode", required=True, choices=D.CONVERSION_MODES, help="the target control mode")
    p.add_argument("--out", required=True, help="output directory (an empty folder or an audit set of ours)")
    arg.workers_arg(p)
    p.add_argument("--json", action="store_true", help="print the conversion record as one JSON object")
    arg.executor_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Convert the set and print what was kept, per family."""
    aset, start = load(args.set), time.perf_counter()
    out, _ = convert(aset, args.control_mode, args.out, workers=args.workers, executor=args.executor,
                     address=args.ray_address)
    converted = load(out)
    record = converted.manifest["conversion"]
    if args.json:
        print(json.dumps({"path": converted.label, "seconds": round(time.perf_counter() - start, 1), **record},
                         indent=1))
        return EXIT_OK
    b = record["branches"]
    print(f"converted {aset.label} to {args.control_mode} in {time.perf_counter() - start:.1f} s: kept {b['kept']} "
          f"of {b['replayed']} branches ({b['kept'] / b['replayed']:.1%}), labels agree {b['label_agreement']:.1%}, "
          f"kept trajectories within {b['trajectory_atol']:g} of the source's: {b['within_tolerance']} "
          f"({b['bitwise']} bitwise)")
    for group, row in record["per_family"].items():
        print(f"  {group:<26} kept {row['kept']:>4}/{row['replayed']:<4} label agreement "
              f"{row['label_agreement']:.1%}  within tolerance {row['within_tolerance']}  bitwise {row['bitwise']}")
    print(f"\nwrote {out}\n\n{summary_text(converted)}")
    return EXIT_OK
