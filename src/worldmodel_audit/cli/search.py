"""`wmaudit search`: Hypothesis search for simulator-verified false successes."""

from __future__ import annotations

import argparse
from pathlib import Path

from worldmodel_audit import search
from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_FAIL, EXIT_OK
from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import check_writable_folder, write_json
from worldmodel_audit.core.validation import check_seed
from worldmodel_audit.dataset.format import AuditSet
from worldmodel_audit.evaluation import audit
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.scoring import default_cache_dir
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.store import corpus
from worldmodel_audit.tasks import get_task


def register(sub: arg.Subcommands) -> None:
    """`wmaudit search`: the model and set, the cases, budget, mode and where counterexamples go."""
    p = sub.add_parser("search", help="Hypothesis search for new simulator-verified false successes")
    arg.model_args(p)
    arg.set_arg(p)
    p.add_argument("--task", default=None, metavar="ENV_ID", help="only this task (default: all)")
    p.add_argument("--operator", default=None, help="only this operator (default: every applicable one)")
    p.add_argument("--budget", type=arg.positive_int, default=D.SEARCH_BUDGET,
                   help="simulator calls per (task, operator) (default: %(default)s)")
    p.add_argument("--mode", default=D.SEARCH_MODE, choices=D.SEARCH_MODES,
                   help="false success: q(a-) >= q(a+) (planner, default) or q(a-) >= tau_beta (threshold)")
    p.add_argument("--split", default=D.SPLIT, help="split whose units are the bases (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="Hypothesis seed")
    p.add_argument("--all", action="store_true", help="collect every false success within the budget "
                                                      "(default: stop at the first and shrink it)")
    p.add_argument("--corpus", default=None, help="save counterexamples here (default: .wmaudit/counterexamples)")
    p.add_argument("--no-save", action="store_true", help="do not write the corpus")
    p.add_argument("--json", metavar="PATH", help="also write every counterexample found to one JSON file")
    arg.workers_arg(p, "(task, operator) cases run in parallel")
    arg.executor_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Search every (task, operator) case; exit 1 when a false success (or an unverified replay) is found."""
    check_seed(args.seed)
    arg.outputs(args, files=("json",), folders=() if args.no_save else ("corpus",))
    if not args.no_save and not args.corpus:
        check_writable_folder(D.CORPUS_DIR, "the corpus")
    spec = arg.model_spec(args)
    result = audit.run(spec.load(), args.set, split=args.split if args.split != "val" else "test",
                       cache_dir=default_cache_dir())
    jobs = [(spec, str(result.aset.path),
             search.SearchConfig(op, task=env_id, split=args.split, budget=args.budget, mode=args.mode,
                                 threshold=result.metrics["threshold"], seed=args.seed, fail_fast=not args.all))
            for env_id, op in _search_pairs(result.aset, args.task, args.operator)]
    found, unverified = [], 0
    root = None if args.no_save else Path(args.corpus) if args.corpus else D.CORPUS_DIR
    with make_executor(args.executor, args.workers, args.ray_address) as ex:
        for out in ex.map(search.run_job, jobs):  # as cases finish; the corpus is written here, by one writer
            found += _report_case(out, root)
            unverified += out["unverified"]
    if args.json:
        write_json(args.json, {"counterexamples": [cx.to_json() for cx in found],
                               "metrics": {"false_successes": len(found), "unverified": unverified}})
    print(f"{len(found)} verified false success(es) found" + (f"; unverified: {unverified}" if unverified else ""))
    return EXIT_FAIL if found or unverified else EXIT_OK


def _report_case(out: dict, root: Path | None) -> list[corpus.Counterexample]:
    """Print a finished case and its false successes, each saved into the corpus at `root` (None: not saved)."""
    print(f"{out['env_id']} {out['operator']}: {out['sim_calls']} simulator calls, {out['vacuous']} still "
          f"succeeded, {len(out['counterexamples'])} false success(es)")
    if out["unverified"]:
        print(f"  unverified: {out['unverified']} replay(s) did not begin at their unit's recorded start")
    if out["skipped"]:
        print(f"  skipped {len(out['skipped'])} unit(s) with no end-effector plan, which operators edit: "
              f"{', '.join(sorted(out['skipped']))}")
    found = []
    for doc, text in zip(out["counterexamples"], out["described"], strict=True):
        cx = corpus.Counterexample.from_json(doc)
        found.append(cx)
        print(f"  {text}" + ("" if root is None else _saved_text(*corpus.save_for_model(cx, root))))
    return found


def _search_pairs(aset: AuditSet, task: str | None, operator: str | None) -> list[tuple[str, str]]:
    """The (task, operator) cases `--task` and `--operator` pick from the set; none is a usage error."""
    if task is not None:
        aset.check_tasks([task])  # a misspelled task is named with the set's, not an empty search
    pairs = [(env_id, name) for env_id in aset.env_ids for name in get_task(env_id).operators
             if (task is None or env_id == task) and (operator is None or name == operator)]
    if operator is not None:
        get_operator(operator)
    if not pairs:
        raise AuditError(f"no (task, operator) pair matches task={task} operator={operator} in {aset.path}")
    return pairs


def _saved_text(path: Path, written: bool) -> str:
    """Where a found counterexample went: its file, or the file of its unit and operator that is as small."""
    return f"  -> {path}" if written else f"  (kept {path}: as small or smaller)"
