"""`wmaudit audit`: score an audit set with a model; the Table I row, the gates and the reports."""

from __future__ import annotations

import argparse
from typing import Any

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.attacking import attack_summary_text, run_attack
from worldmodel_audit.cli.common import EXIT_FAIL, EXIT_OK
from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.fileio import write_json
from worldmodel_audit.evaluation import audit
from worldmodel_audit.evaluation.calibration import calibration_sentences, calibration_text
from worldmodel_audit.evaluation.verdict import Verdict
from worldmodel_audit.models.scoring import score_kind_hint, uncached_reason
from worldmodel_audit.planning.attack import AttackConfig, attack_report, underfit_lines
from worldmodel_audit.planning.planners import Planner, get_planner
from worldmodel_audit.present import report
from worldmodel_audit.store import corpus


def register(sub: arg.Subcommands) -> None:
    """`wmaudit audit`: the model and set, the threshold and bounds, the reports, and `--attack-train`."""
    p = sub.add_parser("audit", help="score an audit set with a model; print the Table I row and per-family pFPR")
    arg.model_args(p)
    arg.set_arg(p)
    p.add_argument("--beta", type=float, default=D.BETA,
                   help="validation-positive retention for the threshold (default: %(default)s)")
    p.add_argument("--split", default=D.SPLIT, help="split whose units are audited (default: %(default)s)")
    p.add_argument("--tasks", nargs="+", default=None, metavar="ENV_ID",
                   help="audit only these tasks of the set (default: every task the model supports)")
    p.add_argument("--max-pfpr", type=float, default=D.MAX_PFPR, help="bound on pFPR (default: %(default)s)")
    p.add_argument("--min-valid-ret", type=float, default=D.MIN_VALID_RET,
                   help="bound on ValidRet (default: %(default)s)")
    p.add_argument("--max-invalid-selection", type=float, default=D.MAX_INVALID_SELECTION,
                   help="bound on the invalid-selection rate (default: %(default)s)")
    p.add_argument("--json", metavar="PATH", help="write the full report (metrics and every candidate's score)")
    p.add_argument("--no-cache", action="store_true", help="do not read or write the score cache")
    p.add_argument("--html", metavar="PATH", help="write the self-contained HTML report (with filmstrips)")
    p.add_argument("--no-render", action="store_true", help="HTML report without filmstrips (no simulator)")
    arg.gate_on_arg(p)
    p.add_argument("--corpus", default=None, help="counterexamples to show in the HTML report: the model's own, from "
                                                  "its folder of the corpus (default: .wmaudit/counterexamples)")
    p.add_argument("--transfer", action="store_true", help="the HTML report also lists other models' counterexamples "
                                                           "of the corpus, as the transfer suite")
    _attack_train_args(p)
    p.set_defaults(handler=run)


def _attack_train_args(p: argparse.ArgumentParser) -> None:
    """`--attack-train`: the planners and starts that attack the model's own train split, and where they run."""
    p.add_argument("--attack-train", nargs="?", const=D.PLANNER, default=None, metavar="PLANNER",
                   help="also attack the model on its own training starts (the train split) with these "
                        "comma-separated planners (default when given: %(const)s), each pick replayed, cached as "
                        "`wmaudit attack --split train` caches it: the train-split exploit rate, and whether the "
                        "model is underfit for planning (a diagnostic, not a gate)")
    p.add_argument("--attack-start", default=D.START,
                   help="with --attack-train: comma-separated starts, warm, noise or cold (default: %(default)s)")
    arg.workers_arg(p, "with --attack-train: simulator processes; units are sharded")
    arg.executor_args(p)


def run(args: argparse.Namespace) -> int:
    """Score the set, print the Table I row, calibration and gates, write the reports; exit 1 if a gate fails."""
    bounds = audit.Bounds(args.max_pfpr, args.min_valid_ret, args.max_invalid_selection)
    arg.outputs(args, files=("json", "html"))
    plans = _train_plans(args)  # every planner and start checked before the audit scores
    result = audit.run(arg.model_spec(args).load(), args.set, split=args.split, beta=args.beta, bounds=bounds,
                       tasks=args.tasks, cache_dir=arg.cache_dir(args), gate_on=args.gate_on)
    _print_scores(args, result)
    train_runs = _train_attacks(args, result, plans)
    diagnosis = [*calibration_sentences(result.metrics.calibration), *underfit_lines(train_runs)]
    for line in diagnosis:
        print(line)
    verdict = result.verdict()
    print("\n" + "\n".join(verdict.summary()))  # each failing gate once, then the status line
    if args.json:
        doc = audit.report_json(result, verdict) | {"diagnosis": diagnosis}
        write_json(args.json, doc | ({"train_attack": attack_report(result.model, train_runs)} if train_runs else {}))
    if args.html:
        _write_html(args, result, verdict, train_runs)
    return EXIT_OK if verdict.passed else EXIT_FAIL


def _print_scores(args: argparse.Namespace, result: audit.AuditResult) -> None:
    """The Table I row, why the cache was off, the hints on scores and ties, and the calibration table."""
    print(audit.table_row(result))
    reason = None if args.no_cache else uncached_reason(result.model, result.aset)
    if reason:
        print(f"score cache: off ({reason})")
    for hint in (score_kind_hint(result.model, result.scores), audit.tie_warning(result)):
        if hint:
            print(hint)
    print("\n" + calibration_text(result.metrics.calibration))


def _write_html(args: argparse.Namespace, result: audit.AuditResult, verdict: Verdict, train_runs: list[Any]) -> None:
    """The HTML report, with the model's counterexamples of the corpus (and the others', with --transfer)."""
    cxs, others = corpus.split_by_model(args.corpus or D.CORPUS_DIR, result.model)
    others = others if args.transfer else []
    if not args.no_render:
        print(f"rendering {report.filmstrip_count(result, cxs)} filmstrips for {args.html}", flush=True)
    written = report.write_html(result, args.html, cxs, render=not args.no_render, verdict=verdict,
                                train_attacks=train_runs, transfer=others)
    print(f"wrote {written}")


def _train_plans(args: argparse.Namespace) -> list[tuple[str, Planner, AttackConfig]]:
    """`audit --attack-train`: each planner from each start on the train split at the attack's defaults."""
    if args.attack_train is None:
        return []
    return [(name, get_planner(name), AttackConfig(start, split="train"))
            for name in arg.comma_names(args.attack_train, "--attack-train")
            for start in arg.comma_names(args.attack_start, "--attack-start")]


def _train_attacks(args: argparse.Namespace, result: audit.AuditResult,
                   plans: list[tuple[str, Planner, AttackConfig]]) -> list[Any]:
    """Attack the audited tasks' train units with each plan (cached, sharded by `--workers`); print each rate."""
    runs = []
    attack_args = argparse.Namespace(**vars(args), sigma=None)
    for name, planner, config in plans:
        attempts = run_attack(attack_args, arg.model_spec(args), result.model, result.aset, name, planner, config)
        runs.append((planner, config, attempts))
        print(f"train split, {attack_summary_text(planner, config, attempts, result.model.probabilities)}")
    return runs
