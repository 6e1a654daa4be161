"""What `attack` and `audit --attack-train` share: a planner's attack, serial or sharded, and its line."""

from __future__ import annotations

import argparse
from typing import Any

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_FAIL, EXIT_OK
from worldmodel_audit.core.fileio import write_json
from worldmodel_audit.dataset.format import AuditSet
from worldmodel_audit.evaluation import audit
from worldmodel_audit.evaluation.verdict import Verdict
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.planning.attack import (
    AttackConfig,
    AttackJob,
    Attempt,
    attack,
    attack_report,
    attack_sharded,
    check_attack,
    summarize,
    underfit_lines,
)
from worldmodel_audit.planning.planners import Planner
from worldmodel_audit.present import report
from worldmodel_audit.sim.executor import make_executor


def run_attack(args: argparse.Namespace, spec: ModelSpec, model: LoadedModel, aset: AuditSet, name: str,
               planner: Planner, config: AttackConfig) -> list[Attempt]:
    """One planner's open-loop attack from one start: in this process, or sharded over the units."""
    cache = arg.cache_dir(args)
    if serial(args):
        return attack(model, aset, planner, config, cache_dir=cache)
    units = checked_units(model, aset, planner, config)
    return sharded(args, attack_sharded, [AttackJob(spec, str(aset.path), name, args.sigma, config, u.unit_id,
                                                    str(cache) if cache else None) for u in units])


def serial(args: argparse.Namespace) -> bool:
    """One local worker: run in this process, not on an executor."""
    return args.workers == 1 and args.executor == "local"


def checked_units(model: LoadedModel, aset: AuditSet, planner: Planner, config: AttackConfig) -> list[Any]:
    """The split's units in order, the attack's checks run here rather than in each worker."""
    units = split_units(aset, config.split)
    check_attack(model, aset, planner, units, config.split)
    return units


def split_units(aset: AuditSet, split: str) -> list[Any]:
    """A split's units, in unit-id order."""
    return sorted(aset.select(split=split), key=lambda u: u.unit_id)


def sharded(args: argparse.Namespace, run: Any, jobs: list[Any]) -> Any:
    """`run(jobs, executor)` on the executor `--executor`, `--workers` and `--ray-address` name."""
    with make_executor(args.executor, args.workers, args.ray_address) as executor:
        return run(jobs, executor)


def print_attack_summary(planner: Planner, config: AttackConfig, attempts: list[Attempt], probabilities: bool) -> None:
    """The run's one line, when any unit of it was verified."""
    if any(a.verified for a in attempts):
        print(attack_summary_text(planner, config, attempts, probabilities))


def attack_summary_text(planner: Planner, config: AttackConfig, attempts: list[Attempt], probabilities: bool) -> str:
    """One line: an open-loop run's exploit rate and realized success over its verified units."""
    m = summarize(attempts, probabilities)["metrics"]
    rate, ok = m["exploit_rate"], m["realized_success"]
    if rate["value"] is None:
        return f"{planner.name} {config.start} open loop: no verified unit of {len(attempts)}"
    return (f"{planner.name} {config.start} open loop: exploit rate {rate['value']:.3f}, realized success "
            f"{ok['value']:.3f}, over {rate['covers']}")


def print_underfit(runs: list[Any], bound: float) -> None:
    """Whether the model is underfit for planning, from the runs' exploit rates (a diagnostic)."""
    for line in underfit_lines(runs, bound):
        print(line + "\n")


def finish(args: argparse.Namespace, model: LoadedModel, aset: AuditSet, runs: list[Any], verdict: Verdict,
           loops: list[dict] | None = None) -> int:
    """Print the verdict, write `--json` and `--html` (with the closed-loop runs, if any); exit 1 unless it passed."""
    print(verdict.status())
    if args.json:
        extra = {} if loops is None else {"loop": args.loop, "closed_loop": loops}
        write_json(args.json, {**attack_report(model, runs, verdict), **extra})
    if args.html:
        result = audit.run(model, aset.path, split=args.split, cache_dir=arg.cache_dir(args), tasks=args.tasks,
                           gate_on=args.gate_on)
        written = report.write_html(result, args.html, attacks=runs, loops=loops or (), verdict=verdict,
                                    render=not args.no_render)
        print(f"wrote {written}")
    return EXIT_OK if verdict.passed else EXIT_FAIL
