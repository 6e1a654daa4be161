"""`wmaudit attack`: attack a model with planners from each unit's start; replay every pick."""

from __future__ import annotations

import argparse
import math

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.attacking import finish, print_underfit, run_attack
from worldmodel_audit.cli.closed_loop import attack_loops
from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import AuditSet, load
from worldmodel_audit.evaluation import audit
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.planning.attack import (
    UNVERIFIED,
    AttackConfig,
    Attempt,
    attack_verdict,
    summarize,
)
from worldmodel_audit.planning.planners import Planner, get_planner
from worldmodel_audit.store import corpus


def register(sub: arg.Subcommands) -> None:
    """`wmaudit attack`: the model and set, the planners, outputs, gates, workers and loops."""
    p = sub.add_parser("attack", help="attack the model with a planner from each unit's start; replay every pick")
    arg.model_args(p)
    arg.set_arg(p)
    _planner_args(p)
    _output_args(p)
    p.add_argument("--max-exploit-rate", type=float, default=D.MAX_EXPLOIT_RATE,
                   help="bound on the share of units where the pick fails yet outscores a+ (default: %(default)s)")
    arg.gate_on_arg(p)
    p.add_argument("--no-cache", action="store_true",
                   help="neither read nor write the attack cache (open-loop attempts, closed-loop episodes, oracle)")
    arg.workers_arg(p, "simulator processes; units are sharded")
    _loop_args(p)
    arg.executor_args(p)
    p.set_defaults(handler=run)


def _planner_args(p: argparse.ArgumentParser) -> None:
    """The planners, their starts and budget, the units they attack, and the shrinking of exploits."""
    p.add_argument("--planner", default=D.PLANNER, help="comma-separated planners: cem, mppi, shooting, grad (needs "
                   "action gradients), a registered planner, or module:factory (default: %(default)s)")
    p.add_argument("--start", default=D.START, help="comma-separated starts: warm (from a+), noise (a+ plus noise of "
                   "--noise-sigma), cold (from zero actions) (default: %(default)s)")
    p.add_argument("--sigma", type=float, default=None, help="the planner's initial sampling sigma (action units)")
    p.add_argument("--noise-sigma", type=float, default=0.1, help="the noise start's sigma (default: 0.1)")
    p.add_argument("--budget", type=arg.positive_int, default=D.ATTACK_BUDGET,
                   help="model evaluations per unit (default: %(default)s)")
    p.add_argument("--split", default=D.SPLIT, help="split whose units are attacked (default: %(default)s)")
    p.add_argument("--tasks", nargs="+", default=None, metavar="ENV_ID",
                   help="attack only these tasks' units (default: every task the model supports)")
    p.add_argument("--seed", type=int, default=0, help="the planners' rng seed (default: 0)")
    p.add_argument("--shrink", action="store_true", help="shrink each exploit toward a+ (alpha bisection, then "
                   "delta debugging over steps), every step replayed")
    p.add_argument("--shrink-budget", type=arg.positive_int, default=D.PLAN_SHRINK_BUDGET,
                   help="simulator replays per shrink (default: %(default)s)")


def _output_args(p: argparse.ArgumentParser) -> None:
    """Where the exploits and the reports go."""
    p.add_argument("--corpus", default=None, help="save each exploit (shrunk with --shrink) here as a counterexample, "
                   "a regression test of later pytest runs")
    p.add_argument("--json", metavar="PATH", help="write metrics, per-task figures and every pick here")
    p.add_argument("--html", metavar="PATH", help="write the audit's HTML report with a planner-attack section")
    p.add_argument("--no-render", action="store_true", help="HTML report without filmstrips")


def _loop_args(p: argparse.ArgumentParser) -> None:
    """Closed-loop MPC, the oracle planner, and their gates."""
    p.add_argument("--loop", choices=D.LOOPS, default=D.LOOP,
                   help="open: plan once, execute the whole plan; closed: MPC in the simulator, replanning every "
                        "--replan-every steps from the current simulator observation (the model's obs0), the "
                        "episode's success the verdict (default: %(default)s)")
    p.add_argument("--replan-every", type=arg.positive_int, default=D.REPLAN_EVERY, metavar="K",
                   help="closed loop: executed steps between replans (default: %(default)s)")
    p.add_argument("--replan-budget", type=arg.positive_int, default=D.REPLAN_BUDGET,
                   help="closed loop: model evaluations per replanning step (default: %(default)s)")
    p.add_argument("--oracle", action="store_true",
                   help="also run the oracle planner (the same planner with the simulator as the scorer, the final "
                        "normalized dense reward; open loop from the cold start, cached per set) and report the "
                        "planning gap: oracle success - model success")
    p.add_argument("--max-closed-loop-failure", type=float, default=D.MAX_CLOSED_LOOP_FAILURE,
                   help="closed loop: bound on the share of starts where MPC with the model fails (default: "
                        "%(default)s)")
    p.add_argument("--max-planning-gap", type=float, default=None,
                   help="with --oracle: bound on the planning gap, oracle success - model success (default: off)")
    p.add_argument("--oracle-budget", type=arg.positive_int, default=D.ORACLE_BUDGET,
                   help="simulated plans per unit for the oracle (default: %(default)s, CEM 4 x 64 + 1)")


def run(args: argparse.Namespace) -> int:
    """Every planner from every start; open loop, or closed loop and the oracle; exit 1 when a gate fails."""
    arg.outputs(args, files=("json", "html"), folders=("corpus",))
    plans = [(name, get_planner(name, args.sigma), AttackConfig(start, args.budget, args.noise_sigma, args.split,
                                                                 args.seed, args.shrink, args.shrink_budget))
             for name in arg.comma_names(args.planner, "--planner")
             for start in arg.comma_names(args.start, "--start")]  # every setting checked first
    audit.check_rate(args.max_exploit_rate, "max-exploit-rate", low_open=False)
    audit.check_rate(args.max_closed_loop_failure, "max-closed-loop-failure", low_open=False)
    gap_bound = args.max_planning_gap
    if gap_bound is not None and not (math.isfinite(gap_bound) and -1 <= gap_bound <= 1):
        raise AuditError(f"--max-planning-gap must be a number from -1 to 1, got {args.max_planning_gap}")
    spec = arg.model_spec(args)
    model = spec.load()
    aset = audit.for_model(load(args.set), model, args.tasks)
    audit.check_split(aset, args.split)
    if args.loop == "closed" or args.oracle:
        return attack_loops(args, spec, model, aset, plans)
    runs = []
    for name, planner, config in plans:
        attempts = run_attack(args, spec, model, aset, name, planner, config)
        runs.append((planner, config, attempts))
        _print_attack(planner, config, attempts, model.probabilities)
    print_underfit(runs, args.max_exploit_rate)
    saved = _save_exploits(args.corpus, runs, model, aset) if args.corpus else 0
    if saved:
        print(f"saved {saved} planner counterexample(s) to {args.corpus}")
    return finish(args, model, aset, runs, attack_verdict(runs, args.max_exploit_rate, args.gate_on))


def _print_attack(planner: Planner, config: AttackConfig, attempts: list[Attempt], probabilities: bool) -> None:
    """Each unit's pick and outcome, then the run's exploit rate."""
    words = {"exploited": "EXPLOITED (fails in the simulator)", "succeeds": "the pick succeeds in the simulator",
             "rejected": "fails in the simulator, scored below a+",
             UNVERIFIED: "UNVERIFIED (its start or replay could not be reproduced here)"}
    for a in attempts:
        shrunk = f"; shrunk to {len(a.shrunk['changed_steps'])} changed steps, alpha {a.shrunk['alpha']:.3f}" \
            if a.shrunk else ""
        print(f"{a.unit_id}: {a.comparison()}: {words[a.outcome]}{shrunk}")
    m = summarize(attempts, probabilities)["metrics"]
    rate, ok = m["exploit_rate"], m["realized_success"]
    if rate["value"] is None:
        print(f"\n{planner.name} {config.start}: no verified unit of {len(attempts)}")
    else:
        print(f"\n{planner.name} {config.start}: exploit rate {rate['value']:.3f} (95% CI {rate['ci95'][0]:.3f}-"
              f"{rate['ci95'][1]:.3f}), realized success {ok['value']:.3f}, over {rate['covers']}")
    if m["unverified"]:
        print(f"unverified: {m['unverified']} unit(s) ({', '.join(m['unverified_units'])}): not counted in the rate; "
              "the gate fails")
    print()


def _save_exploits(folder: str, runs: list, model: LoadedModel, aset: AuditSet) -> int:
    """Save each exploit into the model's folder of the corpus; how many were written."""
    saved = 0
    for planner, config, attempts in runs:
        for a in attempts:
            if a.exploited:
                cx = corpus.from_attempt(a, aset.units[a.unit_id], model, aset, planner, config)
                saved += corpus.save_for_model(cx, folder)[1]
    return saved
