"""`wmaudit attack --loop closed` and `--oracle`: MPC episodes, the oracle and the planning gap."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.attacking import (
    checked_units,
    finish,
    print_attack_summary,
    print_underfit,
    run_attack,
    serial,
    sharded,
    split_units,
)
from worldmodel_audit.dataset.format import AuditSet
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.planning.attack import UNVERIFIED, AttackConfig, attack_verdict
from worldmodel_audit.planning.closed_loop import (
    Episode,
    LoopConfig,
    LoopJob,
    check_closed_loop,
    closed_loop,
    closed_loop_gate,
    closed_loop_sharded,
    planning_gap_gate,
    run_doc,
    summarize_episodes,
    to_counterexample,
    with_gap,
)
from worldmodel_audit.planning.oracle import SCORER, OracleJob, oracle, oracle_config, oracle_planner, oracle_sharded
from worldmodel_audit.planning.planners import Planner
from worldmodel_audit.store import corpus


def attack_loops(args: argparse.Namespace, spec: ModelSpec, model: LoadedModel, aset: AuditSet,
                 plans: list[tuple[str, Planner, AttackConfig]]) -> int:
    """`attack --loop closed` (and/or `--oracle`): each planner and start open loop, then in closed loop, the
    oracle's ceiling and the planning gap; a failing closed-loop episode is the verdict (exit 1)."""
    closed = args.loop == "closed"
    loop = LoopConfig(args.replan_every, args.replan_budget) if closed else None
    if closed:
        check_closed_loop(model)
    searched = [plan for plan in plans if plan[2].start != "warm"]  # from a+ the ceiling is 1: nothing to search
    oracles = _oracle_runs(args, aset, searched) if args.oracle else {}
    runs, docs, failing, gates = [], [], [], []
    for name, planner, config in plans:
        attempts = run_attack(args, spec, model, aset, name, planner, config)
        runs.append((planner, config, attempts))
        print_attack_summary(planner, config, attempts, model.probabilities)
        model_success = {a.unit_id: a.sim_success for a in attempts if a.verified}
        episodes = _episodes(args, spec, model, aset, name, planner, config, loop) if loop is not None else []
        doc = run_doc(planner, config, attempts, loop, episodes)
        if loop is not None:
            _print_episodes(planner, config, loop, episodes)
            model_success = {e.unit_id: e.sim_success for e in episodes if e.verified}
            failing += [(planner, config, e) for e in episodes if e.outcome != "succeeds"]
            gates.append(closed_loop_gate(planner.name, config.start, loop.replan_every, episodes,
                                          args.max_closed_loop_failure, args.gate_on))
        if args.oracle:
            doc = with_gap(doc, config.start, oracles.get(name, []), model_success, SCORER)
            gates += _gap_gate(args, planner, config, doc["planning_gap"])
        docs.append(doc)
    print_underfit(runs, args.max_exploit_rate)
    saved = sum(corpus.save_for_model(to_counterexample(e, aset.units[e.unit_id], model, aset, p, c), args.corpus)[1]
                for p, c, e in failing if e.outcome == "fails") if args.corpus else 0
    if saved:
        print(f"saved {saved} closed-loop counterexample(s) to {args.corpus}")
    verdict = attack_verdict(runs, args.max_exploit_rate, args.gate_on).extended(gates)  # exit, JSON and HTML
    return finish(args, model, aset, runs, verdict, loops=docs)


def _gap_gate(args: argparse.Namespace, planner: Planner, config: AttackConfig, gap: dict) -> list:
    """Print a run's planning gap; its gate, when `--max-planning-gap` bounds it."""
    what = f"planning gap ({args.loop} loop, {planner.name} {config.start})"
    print(f"{what}: no unit verified by both the oracle and the model\n" if gap["value"] is None else
          f"{what}: oracle {gap['oracle_success']:.3f} - model {gap['model_success']:.3f} = {gap['value']:.3f} "
          f"(paired 95% CI {gap['ci95'][0]:.3f}-{gap['ci95'][1]:.3f}) over {gap['n']} units\n")
    if args.max_planning_gap is None:
        return []
    return [planning_gap_gate(planner.name, config.start, gap, args.max_planning_gap, args.gate_on)]


def _mean(flags: object) -> float | None:
    """The share of true flags (None: no flags)."""
    values = [float(v) for v in flags]  # type: ignore[attr-defined]
    return sum(values) / len(values) if values else None


def _episodes(args: argparse.Namespace, spec: ModelSpec, model: LoadedModel, aset: AuditSet, name: str,
              planner: Planner, config: AttackConfig, loop: LoopConfig) -> list[Episode]:
    """One planner's closed-loop episodes from one start: in this process, or sharded over the units."""
    cache = arg.cache_dir(args)
    if serial(args):
        return closed_loop(model, aset, planner, config, loop, cache_dir=cache)
    units = checked_units(model, aset, planner, config)
    return sharded(args, closed_loop_sharded, [LoopJob(spec, str(aset.path), name, args.sigma, config, loop,
                                                        u.unit_id, str(cache) if cache else None) for u in units])


def _oracle_runs(args: argparse.Namespace, aset: AuditSet, plans: list[tuple[str, Planner, AttackConfig]]) -> dict:
    """The oracle of each planner named (cold start, `--oracle-budget` plans a unit), from the per-set cache."""
    cache = arg.cache_dir(args)
    config = oracle_config(args.split, args.seed, args.oracle_budget)
    out = {}
    for name, planner, _ in plans:
        if name in out:
            continue
        units = split_units(aset, args.split)
        if serial(args):
            out[name] = oracle(aset, oracle_planner(planner), config, units, cache_dir=cache)
        else:
            out[name] = sharded(args, oracle_sharded, [OracleJob(str(aset.path), name, args.sigma, config, u.unit_id,
                                                                  str(cache) if cache else None) for u in units])
        runs = out[name]
        print(f"oracle {planner.name} (simulator as the scorer, {SCORER}; cold start, {args.oracle_budget} plans a "
              f"unit): success {_mean(r.sim_success for r in runs):.3f} over {len(runs)} units, "
              f"{sum(r.sim_steps for r in runs)} simulator steps\n")
    return out


def _print_episodes(planner: Planner, config: AttackConfig, loop: LoopConfig, episodes: list[Episode]) -> None:
    """Each episode's outcome, then the run's success rate and cost."""
    words = {"succeeds": "the episode succeeds in the simulator", "fails": "FAILS in the simulator",
             UNVERIFIED: "UNVERIFIED (its replay did not start from the recorded start, or gave another success)"}
    for e in episodes:
        print(f"{e.unit_id}: closed loop {e.planner} K={e.replan_every}: {words[e.outcome]} ({e.replans} replans, "
              f"{e.evaluated} model evaluations)")
    m = summarize_episodes(episodes)["metrics"]
    rate = m["closed_loop_success"]
    shown = "no verified unit" if rate["value"] is None else (
        f"success {rate['value']:.3f} (95% CI {rate['ci95'][0]:.3f}-{rate['ci95'][1]:.3f})")
    print(f"\n{planner.name} {config.start} closed loop K={loop.replan_every}: {shown} over "
          f"{rate['covers']}; cost: {m['model_evaluations']} model evaluations ({m['replans']} replans, budget "
          f"{loop.budget} per replanning step), {m['sim_steps']} simulator steps (episodes and their replays)\n")
