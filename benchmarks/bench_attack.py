"""The planner attack's speed and yield, measured side by side in one process.

    python benchmarks/bench_attack.py [--part all|speed|scoring|yield] [--json PATH]

speed:   CEM 6 x 128 warm on the shipped set's 21 test units with reference:rssm-lite-pairwise-rank, every pick
         replayed: a naive loop (score, then replay the pick and a⁺) against `attack()` (serial), and the sharded
         attack on a 2-process pool (start-up included).
scoring: RSSM-lite candidates scored per second (2 torch threads), the full forward (every head, every step)
         against the scoring path (success head only), at the batch sizes the planners use.
yield:   verified exploits found per simulator call, at equal simulator budgets, by each planner (one replay per
         unit) against the Hypothesis operator search (`wmaudit search`), on both shipped models.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from worldmodel_audit import search
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.scoring import candidate_batch, score_candidates
from worldmodel_audit.models.spec import ModelSpec, load_model
from worldmodel_audit.planning.attack import AttackConfig, AttackJob, attack, attack_sharded, unit_rng
from worldmodel_audit.planning.planners import CEM, get_planner
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.replay import replay_for
from worldmodel_audit.tasks import get_task

MODELS = ("reference:rssm-lite-pairwise-rank", "reference:rssm-lite-success-only")


def naive_attack(model, aset, units) -> float:
    """One process, no batching tricks beyond a planner iteration: score, then replay the pick and a⁺."""
    replay, planner = replay_for(aset), CEM()
    t0 = time.perf_counter()
    for u in units:
        pos = u.positive

        def score(c, u=u, pos=pos):
            return score_candidates(model, u.env_id, u.seed, pos.obs[0], pos.goal, c)

        pick = planner.plan(score, pos.actions, 769, unit_rng(AttackConfig(), u)).pick
        replay(u.env_id, u.seed, pick)
        replay(u.env_id, u.seed, pos.actions)
    return time.perf_counter() - t0


def speed(aset) -> dict:
    spec = MODELS[0]
    model = load_model(spec)
    units = sorted(aset.select(split="test"), key=lambda u: u.unit_id)
    replay_for(aset)(units[0].env_id, units[0].seed, units[0].positive.actions)  # warm: ManiSkill import
    for env_id in aset.env_ids:  # and one env per task, as every method below reuses them
        u = next(x for x in units if x.env_id == env_id)
        replay_for(aset)(u.env_id, u.seed, u.positive.actions)
    naive = naive_attack(model, aset, units)
    t0 = time.perf_counter()
    serial = attack(model, aset, CEM(), AttackConfig(), progress=False)
    ours = time.perf_counter() - t0
    jobs = [AttackJob(ModelSpec(spec), str(aset.path), "cem", None, AttackConfig(), u.unit_id) for u in units]
    t0 = time.perf_counter()
    with make_executor("local", 2) as executor:
        sharded = attack_sharded(jobs, executor, progress=False)
    pool = time.perf_counter() - t0
    assert [a.to_json() for a in sharded] == [a.to_json() for a in serial], "sharding changed the result"
    return {"units": len(units), "naive_s": round(naive, 2), "attack_serial_s": round(ours, 2),
            "attack_2_workers_s": round(pool, 2), "naive_over_serial": round(naive / ours, 2),
            "naive_over_2_workers": round(naive / pool, 2),
            "exploit_rate": sum(a.exploited for a in serial) / len(serial)}


def scoring(aset) -> dict:
    torch.set_num_threads(2)
    model = load_model(MODELS[0]).model
    unit = aset.select(split="test")[0]
    rows = {}
    for k in (128, 512, 2048):
        rng = np.random.default_rng(0)
        acts = np.clip(unit.positive.actions + 0.1 * rng.standard_normal((k, *unit.positive.actions.shape)), -1, 1)
        tensors = model.batch_tensors(candidate_batch(unit.env_id, unit.seed, unit.positive.obs[0],
                                                      unit.positive.goal, acts.astype(np.float32)))
        rates = {}
        with torch.no_grad():
            for name, fn in (("forward", lambda t=tensors: model(*t)["success_logit"]),
                             ("scoring_path", lambda t=tensors: model.success_logit(*t))):
                fn()
                n, t0 = 0, time.perf_counter()
                while time.perf_counter() - t0 < 2.0:
                    fn()
                    n += 1
                rates[name] = k * n / (time.perf_counter() - t0)
        rows[k] = {"forward_per_s": round(rates["forward"]), "scoring_path_per_s": round(rates["scoring_path"]),
                   "speedup": round(rates["scoring_path"] / rates["forward"], 2)}
    return rows


def yield_per_call(aset) -> dict:
    units = sorted(aset.select(split="test"), key=lambda u: u.unit_id)
    out = {}
    for spec in MODELS:
        model = load_model(spec)
        row = {}
        for name in ("cem", "mppi", "shooting", "grad"):
            attempts = attack(model, aset, get_planner(name), AttackConfig(), progress=False)
            row[name] = {"sim_calls": len(attempts), "exploits": sum(a.exploited for a in attempts)}
        cases = [(env_id, op) for env_id in aset.env_ids for op in get_task(env_id).operators]
        # the planners' budget (one replay per unit), then six times as many calls for the search
        for per_case in (max(1, round(len(units) / len(cases))), 6):
            found = calls = 0
            for env_id, op in cases:
                res = search.search(model, aset, search.SearchConfig(op, task=env_id, budget=per_case,
                                                                     fail_fast=False))
                found, calls = found + len({(e.intervention.unit.unit_id, str(e.intervention.params))
                                            for e in res.found}), calls + res.sim_calls
            row[f"operator_search_{per_case}_per_case"] = {
                "sim_calls": calls, "exploits": found, "cases": len(cases),
                "families": sorted({get_operator(op).family for _, op in cases})}
        for r in row.values():
            r["exploits_per_call"] = round(r["exploits"] / max(r["sim_calls"], 1), 3)
        out[spec] = row
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--part", default="all", choices=("all", "speed", "scoring", "yield"))
    p.add_argument("--json", default=None)
    args = p.parse_args()
    aset = fmt.load(fmt.REFERENCE_SET)
    results = {}
    for part, fn in (("scoring", scoring), ("speed", speed), ("yield", yield_per_call)):
        if args.part in ("all", part):
            results[part] = fn(aset)
            print(part, json.dumps(results[part], indent=1), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
