"""`wmaudit`: build, show and verify audit sets."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

from worldmodel_audit.errors import AuditError

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def _parser() -> argparse.ArgumentParser:
    from worldmodel_audit.audit_set import REFERENCE_SET
    from worldmodel_audit.build import DEFAULT_TASKS

    p = argparse.ArgumentParser(prog="wmaudit", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("build", help="build a simulator-verified audit set (resumable)")
    b.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), metavar="ENV_ID")
    b.add_argument("--bases-per-task", type=_positive_int, default=50)
    b.add_argument("--first-seed", type=int, default=0)
    b.add_argument("--random-failures-per-task", type=int, default=None,
                   help="train-only random failures per task (default: one per base)")
    b.add_argument("--workers", type=_positive_int, default=1, help="simulator processes (one env each)")
    b.add_argument("--sim-backend", default="cpu", choices=("auto", "cpu", "gpu"),
                   help="physics backend (default cpu, the reference set's; auto uses the GPU where present)")
    b.add_argument("--out", default="audit-set", help="output directory (default: ./audit-set)")

    s = sub.add_parser("show", help="print an audit set's Table II counts")
    s.add_argument("set", nargs="?", default=str(REFERENCE_SET), help="audit set dir (default: the shipped one)")
    s.add_argument("--json", action="store_true", help="print one JSON object")

    v = sub.add_parser("verify", help="replay every branch and report label agreement")
    v.add_argument("set", nargs="?", default=str(REFERENCE_SET))
    v.add_argument("--workers", type=_positive_int, default=1)
    v.add_argument("--json", action="store_true")
    return p


def _cmd_build(args: argparse.Namespace) -> int:
    from worldmodel_audit.build import BuildConfig, Builder
    from worldmodel_audit.sim import resolve_sim_backend
    from worldmodel_audit.summary import summary_text

    config = BuildConfig(tasks=tuple(args.tasks), bases_per_task=args.bases_per_task, first_seed=args.first_seed,
                         random_failures_per_task=args.random_failures_per_task,
                         sim_backend=resolve_sim_backend(args.sim_backend))
    builder = Builder(config, args.out, workers=args.workers)
    try:
        out = builder.run()
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished units are kept in {builder.partial}; re-run the same command to resume",
              file=sys.stderr)
        return 130
    st = builder.stats
    from worldmodel_audit.audit_set import load

    print(summary_text(load(out)))
    print(f"\n{st.jobs_run} jobs run, {st.jobs_reused} reused; {st.steps} simulator steps in {st.seconds:.1f} s "
          f"({st.steps_per_second:.0f} steps/s, {args.workers} worker(s))")
    return EXIT_OK


def _cmd_show(args: argparse.Namespace) -> int:
    from worldmodel_audit.audit_set import load
    from worldmodel_audit.summary import summary_json, summary_text

    aset = load(args.set)
    print(json.dumps(summary_json(aset), indent=1) if args.json else summary_text(aset))
    return EXIT_OK


def _cmd_verify(args: argparse.Namespace) -> int:
    from worldmodel_audit.audit_set import load
    from worldmodel_audit.verify import verify

    aset = load(args.set)
    start = time.perf_counter()
    result = verify(aset, workers=args.workers)
    report = {"path": str(aset.path), "branches": result.total, "label_agreement": result.label_agreement,
              "data_agreement": result.data_agreement, "disagreements": result.disagreements,
              "seconds": round(time.perf_counter() - start, 1)}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"{result.total} branches replayed in {report['seconds']} s: labels agree {result.label_agreement:.1%}, "
              f"trajectories bitwise equal {result.data_agreement:.1%}")
        for d in result.disagreements[:20]:
            print(f"  disagrees: {d}")
    return EXIT_OK if result.label_agree == result.total else EXIT_FAIL


COMMANDS = {"build": _cmd_build, "show": _cmd_show, "verify": _cmd_verify}


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except AuditError as exc:
        print(f"wmaudit {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
